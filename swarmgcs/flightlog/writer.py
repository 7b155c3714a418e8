"""The crash-safe MCAP writer (:class:`FlightLog`); the format is described in ``swarmgcs.flightlog``."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import struct
import sys
import threading
import time
import zlib
from array import array
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import msgspec
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, ChunkIndex, DataEnd, Header, Schema, Statistics, SummaryOffset

from swarmgcs.flightlog._format import (
    MAGIC,
    MAX_T_S,
    OP_CHANNEL,
    OP_CHUNK,
    OP_FOOTER,
    OP_MESSAGE,
    OP_SCHEMA,
    enc_hook,
)
from swarmgcs.flightlog.schemas import schema_for_topic

_log = logging.getLogger("swarmgcs.flightlog")


_MSG_REC = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log_time, publish_time
_MSG_KEY = struct.Struct("<HIQ")  # channel id, sequence, log_time (at offset 9 of a message record)
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, start, end, uncompressed size, crc
_INDEX_HEAD = struct.Struct("<BQHI")  # MESSAGE_INDEX opcode, record length, channel id, array bytes
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_OP_MESSAGE_INDEX = 0x07
_BATCH = 512  # records framed per slice of the writer thread (bounds how long it holds the GIL: ~0.2 ms)
_MAX_CHUNK_BYTES = 8 << 20  # a chunk is also closed when this much uncompressed data is pending
_BIG_ENDIAN = sys.byteorder == "big"


@dataclass(frozen=True, slots=True)
class FlightLogStats:
    """Counters of a :class:`FlightLog` (a snapshot)."""

    written: int  # records handed to the MCAP writer
    queued: int  # records waiting for the writer thread
    dropped: int  # records refused because the queue was full or the writer failed
    rejected: int  # records refused as invalid (bad t_s, not JSON-encodable)
    flushes: int  # chunks closed and flushed
    bytes_written: int  # bytes in the file so far (as of the last flush)
    max_flush_ms: float  # slowest chunk close + flush on the writer thread
    error: str | None  # the writer thread's fatal I/O error, if any


def _record(rec: Schema | Channel | Header | DataEnd | SummaryOffset | Statistics | ChunkIndex) -> bytes:
    b = RecordBuilder()
    rec.write(b)
    out: bytes = b.end()
    return out


class _Compressor:
    """Streaming compression of one chunk's records (one zstd or lz4 frame per chunk).

    The codecs' C calls release the GIL, so the event loop runs while a batch is compressed.
    """

    def __init__(self, kind: Literal["zstd", "lz4", "none"], level: int) -> None:
        self.kind = kind
        self.name = "" if kind == "none" else kind
        self._level = level
        self._zstd: Any = None
        self._obj: Any = None
        if kind == "zstd":
            import zstandard

            self._zstd = zstandard.ZstdCompressor(level=level)

    def begin(self) -> list[bytes]:
        if self.kind == "zstd":
            self._obj = self._zstd.compressobj()
            return []
        if self.kind == "lz4":
            import importlib

            self._obj = importlib.import_module("lz4.frame").LZ4FrameCompressor(
                compression_level=self._level, content_checksum=False
            )
            return [self._obj.begin()]
        return []

    def compress(self, data: bytes) -> bytes:
        if self.kind == "none":
            return data
        out: bytes = self._obj.compress(data)
        return out

    def finish(self) -> bytes:
        if self.kind == "none":
            return b""
        out: bytes = self._obj.flush()
        self._obj = None
        return out


class FlightLog:
    """MCAP recorder. ``with FlightLog(path) as log: log.write("/events", t_s, {...})``.

    :meth:`write` never blocks and never raises: it returns False when a record is refused
    (queue full → counted in ``dropped``; bad ``t_s`` or an un-encodable message → ``rejected``).
    Call it from one thread (the event loop's). It encodes the message and frames the whole
    MCAP message record (one ``bytes``, not tracked by the garbage collector) into a bounded
    queue. A writer thread named ``flightlog-writer`` takes the queue in batches: joins them,
    compresses the batch into the current chunk's frame (C calls that release the GIL) and at each
    flush writes the chunk, its message indexes and flushes the file; per record it only reads
    the channel id and time. :meth:`close` (or :meth:`aclose` from async code) drains the queue,
    writes the MCAP summary (schemas, channels, statistics, chunk indexes) and joins the thread.

    Args:
        path: the ``.mcap`` file to create (parent directories are created).
        flush_interval_s: how often the current chunk is closed and flushed to the OS; bounds
            what a SIGKILL loses.
        queue_size: bound of the record queue between the caller and the writer thread.
        fsync_interval_s: how often the file is fsync'ed (guards against power loss; SIGKILL
            does not need it); ``None`` for never (close still fsyncs).
        compression: chunk compression.
        compression_level: zstd level (1..22; 3 is zstd's default) or lz4 frame level.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        flush_interval_s: float = 0.25,
        queue_size: int = 200_000,
        fsync_interval_s: float | None = 5.0,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
        compression_level: int = 3,
    ) -> None:
        if not flush_interval_s > 0.0:
            raise ValueError("flush_interval_s must be > 0")
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"unknown compression {compression!r}")
        self.path = Path(path)
        self._flush_interval_s = flush_interval_s
        self._poll_s = min(0.05, flush_interval_s / 2.0)
        self._queue_size = queue_size
        self._fsync_interval_s = fsync_interval_s
        self._compression: Literal["zstd", "lz4", "none"] = compression
        self._compression_level = compression_level
        self._q: deque[bytes] = deque()
        self._enc = msgspec.json.Encoder(enc_hook=enc_hook)
        # channels and schemas are registered by write() (the caller's thread); the records go
        # into the data stream in front of the channel's first message, and into the summary
        self._cids: dict[str, int] = {}
        self._sids: dict[str, int] = {}
        self._schema_recs: list[bytes] = []
        self._channel_recs: list[bytes] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._file: IO[bytes] | None = None
        self._closed = False
        self._written = 0
        self._dropped = 0
        self._rejected = 0
        self._flushes = 0
        self._bytes = 0
        self._max_flush_s = 0.0
        self._error: str | None = None
        self._last_drop_log = -math.inf

    # -- lifecycle --------------------------------------------------------------------------

    def open(self) -> FlightLog:
        """Create the file, write the MCAP header and start the writer thread (raises OSError)."""
        if self._thread is not None or self._closed:
            raise RuntimeError("FlightLog.open() called twice")
        comp = _Compressor(self._compression, self._compression_level)  # raises if the codec is missing
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "wb", buffering=1 << 20)  # noqa: SIM115 - owned by the writer thread
        try:
            f.write(MAGIC + _record(Header(profile="", library="swarmgcs")))
            f.flush()
        except BaseException:
            f.close()
            raise
        self._file = f
        self._thread = threading.Thread(target=self._run, args=(f, comp), name="flightlog-writer", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 30.0) -> None:
        """Drain, write the summary, fsync and close. Idempotent; blocks up to ``timeout_s``."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                _log.error("flight log %s: writer thread did not finish in %.1f s", self.path, timeout_s)

    async def aclose(self, timeout_s: float = 30.0) -> None:
        """:meth:`close` from async code, off the event loop."""
        import asyncio

        await asyncio.to_thread(self.close, timeout_s)

    def __enter__(self) -> FlightLog:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- hot path ---------------------------------------------------------------------------

    def write(self, topic: str, t_s: float, msg: Mapping[str, Any]) -> bool:
        """Queue one record; True if accepted. Never blocks, never raises."""
        if self._closed or self._error is not None:
            self._dropped += 1
            return False
        if not 0.0 <= t_s < MAX_T_S:  # also rejects NaN
            self._reject(topic, f"t_s {t_s!r} out of range")
            return False
        try:
            data = self._enc.encode(msg)
        except (TypeError, ValueError, OverflowError) as err:
            self._reject(topic, str(err))
            return False
        q = self._q
        if len(q) >= self._queue_size:
            self._dropped += 1
            now = time.monotonic()
            if now - self._last_drop_log > 5.0:
                self._last_drop_log = now
                _log.warning("flight log %s: queue full, %d records dropped so far", self.path, self._dropped)
            return False
        cid = self._cids.get(topic)
        if cid is None:  # the channel's (and maybe the schema's) record go just before its first message
            cid, prefix = self._register(topic)
            q.append(prefix + _MSG_REC.pack(OP_MESSAGE, 22 + len(data), cid, 0, int(t_s * 1e9), time.time_ns()) + data)
        else:
            q.append(_MSG_REC.pack(OP_MESSAGE, 22 + len(data), cid, 0, int(t_s * 1e9), time.time_ns()) + data)
        return True

    def _register(self, topic: str) -> tuple[int, bytes]:
        """Assign ``topic`` a channel (and its schema one if new): (channel id, their records)."""
        name, schema = schema_for_topic(topic)
        prefix = b""
        sid = self._sids.get(name)
        if sid is None:
            sid = self._sids[name] = len(self._sids) + 1
            prefix = _record(Schema(id=sid, name=name, encoding="jsonschema", data=msgspec.json.encode(schema)))
            self._schema_recs.append(prefix)
        cid = self._cids[topic] = len(self._cids) + 1
        crec = _record(Channel(id=cid, topic=topic, message_encoding="json", metadata={}, schema_id=sid))
        self._channel_recs.append(crec)
        return cid, prefix + crec

    def write_meta(
        self,
        t_s: float,
        *,
        mission: str,
        P: Sequence[Sequence[float]] | np.ndarray,
        c: float,
        alpha: float,
        dim: int,
        vehicles: Sequence[int],
        **extra: Any,
    ) -> bool:
        """Write the ``/run/meta`` record (once, before anything else)."""
        meta: dict[str, Any] = {
            "mission": mission,
            "P": np.asarray(P, dtype=float).tolist(),
            "c": float(c),
            "alpha": float(alpha),
            "dim": int(dim),
            "vehicles": [int(v) for v in vehicles],
            "start_unix_s": time.time(),
        }
        meta.update(extra)
        return self.write("/run/meta", t_s, meta)

    @property
    def stats(self) -> FlightLogStats:
        return FlightLogStats(
            written=self._written,
            queued=len(self._q),
            dropped=self._dropped,
            rejected=self._rejected,
            flushes=self._flushes,
            bytes_written=self._bytes,
            max_flush_ms=self._max_flush_s * 1e3,
            error=self._error,
        )

    def _reject(self, topic: str, why: str) -> None:
        self._rejected += 1
        if self._rejected <= 10 or self._rejected % 1000 == 0:
            _log.warning("flight log: record on %s rejected (%s); %d rejected so far", topic, why, self._rejected)

    # -- writer thread ----------------------------------------------------------------------

    def _run(self, f: IO[bytes], comp: _Compressor) -> None:
        q = self._q
        pos = f.tell()  # file offset of the next byte written
        chunk_indexes: list[ChunkIndex] = []
        counts: dict[int, int] = {}
        t_first = t_last = -1
        # the open chunk
        pieces: list[bytes] = comp.begin()  # compressed output so far
        index: dict[int, array[int]] = {}  # channel id -> [log_time, offset, log_time, offset, ...]
        usize = 0  # uncompressed bytes
        crc = 0
        t_min = t_max = -1
        next_flush = time.monotonic() + self._flush_interval_s
        next_fsync = time.monotonic() + self._fsync_interval_s if self._fsync_interval_s is not None else math.inf

        def take(batch: list[bytes]) -> None:
            """Add a batch of framed records to the open chunk (the only per-record Python)."""
            nonlocal usize, crc, t_min, t_max
            unpack = _MSG_KEY.unpack_from
            off = usize
            lo, hi = t_min, t_max
            for rec in batch:
                moff = 0
                while rec[moff] != OP_MESSAGE:  # a schema/channel record in front of a first message
                    moff += 9 + _U64.unpack_from(rec, moff + 1)[0]
                cid, _seq, t = unpack(rec, moff + 9)
                ix = index.get(cid)
                if ix is None:
                    ix = index[cid] = array("Q")
                ix.append(t)
                ix.append(off + moff)
                if lo < 0 or t < lo:
                    lo = t
                hi = max(hi, t)
                off += len(rec)
            t_min, t_max = lo, hi
            blob = b"".join(batch)
            crc = zlib.crc32(blob, crc)
            out = comp.compress(blob)
            if out:
                pieces.append(out)
            usize = off
            self._written += len(batch)

        def flush_chunk() -> None:
            """Write the open chunk and its message indexes, flush the file, start a new chunk."""
            nonlocal pos, pieces, index, usize, crc, t_min, t_max, t_first, t_last
            t0 = time.perf_counter()
            if index:
                tail = comp.finish()
                if tail:
                    pieces.append(tail)
                csize = sum(len(p) for p in pieces)
                name = comp.name.encode()
                body_len = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + csize
                start = pos
                f.write(
                    _CHUNK_HEAD.pack(OP_CHUNK, body_len, t_min, t_max, usize, crc)
                    + _U32.pack(len(name))
                    + name
                    + _U64.pack(csize)
                )
                for p in pieces:
                    f.write(p)
                pos += 9 + body_len
                offsets: dict[int, int] = {}
                ipos = pos
                for cid, ix in index.items():
                    if _BIG_ENDIAN:
                        ix.byteswap()
                    raw = ix.tobytes()
                    f.write(_INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + len(raw), cid, len(raw)) + raw)
                    offsets[cid] = ipos
                    ipos += 15 + len(raw)
                    counts[cid] = counts.get(cid, 0) + len(ix) // 2
                chunk_indexes.append(
                    ChunkIndex(
                        message_start_time=t_min,
                        message_end_time=t_max,
                        chunk_start_offset=start,
                        chunk_length=9 + body_len,
                        message_index_offsets=offsets,
                        message_index_length=ipos - pos,
                        compression=comp.name,
                        compressed_size=csize,
                        uncompressed_size=usize,
                    )
                )
                pos = ipos
                t_first = t_min if t_first < 0 else min(t_first, t_min)
                t_last = max(t_last, t_max)
                pieces, index, usize, crc, t_min, t_max = comp.begin(), {}, 0, 0, -1, -1
            f.flush()
            self._max_flush_s = max(self._max_flush_s, time.perf_counter() - t0)
            self._flushes += 1
            self._bytes = pos

        try:
            while True:
                stopping = self._stop.wait(self._poll_s)
                while q and self._error is None:
                    n = min(len(q), _BATCH)
                    popleft = q.popleft
                    take([popleft() for _ in range(n)])
                    if usize >= _MAX_CHUNK_BYTES or (usize and time.monotonic() >= next_flush):
                        flush_chunk()
                        next_flush = time.monotonic() + self._flush_interval_s
                if stopping:
                    break
                now = time.monotonic()
                if now >= next_flush:
                    if index:
                        flush_chunk()
                    next_flush = now + self._flush_interval_s
                if now >= next_fsync:
                    os.fsync(f.fileno())
                    next_fsync = now + (self._fsync_interval_s or math.inf)
            if index:
                flush_chunk()
            self._finish(f, pos, chunk_indexes, counts, t_first, t_last)
            self._bytes = f.tell()
            os.fsync(f.fileno())
        except Exception as err:  # disk full, I/O error: record, stop writing, keep the caller safe
            self._error = f"{type(err).__name__}: {err}"
            _log.error("flight log %s: writer failed: %s", self.path, self._error)
            self._dropped += len(q)
            q.clear()
        finally:
            with contextlib.suppress(OSError):
                f.close()

    def _finish(
        self,
        f: IO[bytes],
        pos: int,
        chunk_indexes: list[ChunkIndex],
        counts: dict[int, int],
        t_first: int,
        t_last: int,
    ) -> None:
        """Data end, then the summary (what indexed readers such as Foxglove use), footer, magic."""
        data_end = _record(DataEnd(data_section_crc=0))
        summary_start = pos + len(data_end)
        groups: list[tuple[int, bytes]] = [
            (OP_SCHEMA, b"".join(self._schema_recs)),
            (OP_CHANNEL, b"".join(self._channel_recs)),
            (
                0x0B,  # STATISTICS
                _record(
                    Statistics(
                        message_count=sum(counts.values()),
                        schema_count=len(self._schema_recs),
                        channel_count=len(self._channel_recs),
                        attachment_count=0,
                        metadata_count=0,
                        chunk_count=len(chunk_indexes),
                        message_start_time=max(t_first, 0),
                        message_end_time=max(t_last, 0),
                        channel_message_counts=dict(counts),
                    )
                ),
            ),
            (0x08, b"".join(_record(ci) for ci in chunk_indexes)),  # CHUNK_INDEX
        ]
        summary = bytearray()
        offsets = bytearray()
        for op, data in groups:
            offsets += _record(
                SummaryOffset(group_opcode=op, group_start=summary_start + len(summary), group_length=len(data))
            )
            summary += data
        summary_offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = struct.pack("<BQQQ", OP_FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
        f.write(data_end + bytes(summary) + footer_head + _U32.pack(summary_crc) + MAGIC)
        f.flush()

