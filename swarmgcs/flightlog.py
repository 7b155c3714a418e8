"""Crash-safe flight log: an MCAP file of JSON messages with JSON-schema channels (Foxglove-ready).

Every run writes ``runs/<time>-<mission>/flight.mcap``. Each topic is one MCAP channel
(``message_encoding = "json"``) with a JSON Schema (``schema encoding = "jsonschema"``) registered
on the topic's first record, so Foxglove Studio plots and inspects every field.

Record schemas (what the ground station writes; every position/velocity is in the mission ENU
frame, metres, m/s; ``t_s`` is the run clock in seconds — sim time in simulated runs, Unix time in
live runs; it is stored as the MCAP ``log_time``, the wall clock of the ``write`` call as
``publish_time``). Fields marked * are required; extra fields are allowed everywhere.

``/run/meta`` — once, first, at the start of the run::

    {"mission"*: str, "P"*: [[float]] (dim×dim), "c"*: float, "alpha"*: float, "dim"*: 2|3,
     "vehicles"*: [int], "beta": float, "gamma": float, "control_rate_hz": float,
     "setpoint_mode": str, "target_kind": str, "start_unix_s": float}

``/vehicle/<id>/telemetry`` — each control tick (what the ground station believes)::

    {"pos_enu_m"*: [x, y, z], "vel_enu_m_s"*: [vx, vy, vz], "s": float|null (zᵀPz on the
     estimated target), "mode": str, "armed": bool, "mission_state": str, "link_age_s": float,
     "battery": float|null (remaining fraction 0..1)}

``/vehicle/<id>/setpoint`` — each setpoint sent::

    {"vel_enu_m_s"*: [3], "acc_enu_m_s2": [3], "pos_enu_m": [3]|null, "setpoint_mode": str,
     "limited": bool}

``/vehicle/<id>/monitor`` — live invariants::

    {"s"*: float, "dist_target_m": float, "min_separation_m": float, "distancing_ok": bool,
     "containment_ok": bool}

``/vehicle/<id>/estimate`` — the vehicle's target estimate::

    {"target_pos_enu_m"*: [3], "target_vel_enu_m_s": [3], "target_acc_enu_m_s2": [3]}

``/vehicle/<id>/truth`` and ``/target/truth`` — simulator ground truth, when there is one::

    {"pos_enu_m"*: [3], "vel_enu_m_s": [3]}

``/events`` — violations, failsafes, mode changes, operator commands::

    {"kind"*: str, "vehicle": int|null, "text": str, ...}

``/sensing/<id>/target``, ``/sensing/<id>/neighbors``, any other topic: a JSON object
(a permissive schema is registered).

Crash safety: a writer thread closes the current MCAP chunk and flushes it to the OS every
``flush_interval_s`` (0.25 s), so a process killed with SIGKILL loses at most the last
``flush_interval_s`` + one drain period (~0.3 s) of records; the summary section (indexes,
statistics) exists only after a clean :meth:`FlightLog.close`. The reader streams records from the
start and never needs the summary: it stops cleanly at a torn tail.

Cost on the caller: :meth:`FlightLog.write` encodes the dict to JSON (msgspec, a snapshot — the
caller may reuse the dict), frames the complete MCAP message record and appends that one ``bytes``
to a bounded deque (~1–2 µs per telemetry record; no object the garbage collector tracks stays
queued). The writer thread never holds the GIL for long: per batch of up to 512 records it only
reads each record's channel id and time (for the message indexes), then joins the batch and
compresses it into the open chunk's zstd frame; zstd, ``crc32`` and ``write()`` release the GIL.
(The ``mcap`` package's ``Writer.add_message`` costs several µs of pure Python per record; on the
writer thread that meant ~0.1 s/s of GIL-holding Python at 100 vehicles, and the event loop waited
up to the 5 ms switch interval for the GIL after every wake-up: 15 ms p99 tick jitter.)
The summary (schemas, channels, statistics, chunk indexes) is written with ``mcap.records``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import re
import struct
import sys
import tempfile
import threading
import time
import zlib
from array import array
from collections import deque
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import msgspec
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, ChunkIndex, DataEnd, Header, Schema, Statistics, SummaryOffset

__all__ = [
    "FlightLog",
    "FlightLogReader",
    "FlightLogStats",
    "RawMessage",
    "jsonable",
    "read_flightlog",
    "schema_for_topic",
    "write_summary_json",
]

_log = logging.getLogger(__name__)

_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER = 0x01
_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_DATA_END = 0x0F
_REC_HDR = struct.Struct("<BQ")
_MSG_HDR = struct.Struct("<HIQQ")
_MAX_T_S = 1.8e10  # u64 nanoseconds


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, set | frozenset | tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


# ---------------------------------------------------------------------------------------------
# JSON schemas per topic
# ---------------------------------------------------------------------------------------------

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_VEC3_OR_NULL = {"type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3}


def _obj(title: str, props: dict[str, Any], required: Sequence[str]) -> dict[str, Any]:
    return {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(required),
        "additionalProperties": True,
    }


_SCHEMAS: dict[str, dict[str, Any]] = {
    "swarmgcs.RunMeta": _obj(
        "swarmgcs.RunMeta",
        {
            "mission": {"type": "string"},
            "P": {"type": "array", "items": {"type": "array", "items": _NUM}},
            "c": _NUM,
            "alpha": _NUM,
            "dim": {"type": "integer", "enum": [2, 3]},
            "vehicles": {"type": "array", "items": {"type": "integer"}},
            "beta": _NUM,
            "gamma": _NUM,
            "control_rate_hz": _NUM,
            "setpoint_mode": {"type": "string"},
            "target_kind": {"type": "string"},
            "start_unix_s": _NUM,
        },
        ["mission", "P", "c", "alpha", "dim", "vehicles"],
    ),
    "swarmgcs.VehicleTelemetry": _obj(
        "swarmgcs.VehicleTelemetry",
        {
            "pos_enu_m": _VEC3,
            "vel_enu_m_s": _VEC3,
            "s": _NUM_OR_NULL,
            "mode": {"type": "string"},
            "armed": {"type": "boolean"},
            "mission_state": {"type": "string"},
            "link_age_s": _NUM,
            "battery": _NUM_OR_NULL,
        },
        ["pos_enu_m", "vel_enu_m_s"],
    ),
    "swarmgcs.Setpoint": _obj(
        "swarmgcs.Setpoint",
        {
            "vel_enu_m_s": _VEC3,
            "acc_enu_m_s2": _VEC3,
            "pos_enu_m": _VEC3_OR_NULL,
            "setpoint_mode": {"type": "string"},
            "limited": {"type": "boolean"},
        },
        ["vel_enu_m_s"],
    ),
    "swarmgcs.Monitor": _obj(
        "swarmgcs.Monitor",
        {
            "s": _NUM,
            "dist_target_m": _NUM,
            "min_separation_m": _NUM_OR_NULL,
            "distancing_ok": {"type": "boolean"},
            "containment_ok": {"type": "boolean"},
        },
        ["s"],
    ),
    "swarmgcs.TargetEstimate": _obj(
        "swarmgcs.TargetEstimate",
        {"target_pos_enu_m": _VEC3, "target_vel_enu_m_s": _VEC3, "target_acc_enu_m_s2": _VEC3},
        ["target_pos_enu_m"],
    ),
    "swarmgcs.Truth": _obj("swarmgcs.Truth", {"pos_enu_m": _VEC3, "vel_enu_m_s": _VEC3}, ["pos_enu_m"]),
    "swarmgcs.Event": _obj(
        "swarmgcs.Event",
        {"kind": {"type": "string"}, "vehicle": {"type": ["integer", "null"]}, "text": {"type": "string"}},
        ["kind"],
    ),
    "swarmgcs.Any": _obj("swarmgcs.Any", {}, []),
}

_TOPIC_SCHEMA: list[tuple[re.Pattern[str], str]] = [
    (re.compile(r"^/run/meta$"), "swarmgcs.RunMeta"),
    (re.compile(r"^/vehicle/[^/]+/telemetry$"), "swarmgcs.VehicleTelemetry"),
    (re.compile(r"^/vehicle/[^/]+/setpoint$"), "swarmgcs.Setpoint"),
    (re.compile(r"^/vehicle/[^/]+/monitor$"), "swarmgcs.Monitor"),
    (re.compile(r"^/vehicle/[^/]+/estimate$"), "swarmgcs.TargetEstimate"),
    (re.compile(r"^/(vehicle/[^/]+|target)/truth$"), "swarmgcs.Truth"),
    (re.compile(r"^/events$"), "swarmgcs.Event"),
]


def schema_for_topic(topic: str) -> tuple[str, dict[str, Any]]:
    """(schema name, JSON Schema) registered for ``topic`` (``swarmgcs.Any`` when unknown)."""
    for pat, name in _TOPIC_SCHEMA:
        if pat.match(topic):
            return name, _SCHEMAS[name]
    return "swarmgcs.Any", _SCHEMAS["swarmgcs.Any"]


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------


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
        self._enc = msgspec.json.Encoder(enc_hook=_enc_hook)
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
            f.write(_MAGIC + _record(Header(profile="", library="swarmgcs")))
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
        if not 0.0 <= t_s < _MAX_T_S:  # also rejects NaN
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
            q.append(prefix + _MSG_REC.pack(_OP_MESSAGE, 22 + len(data), cid, 0, int(t_s * 1e9), time.time_ns()) + data)
        else:
            q.append(_MSG_REC.pack(_OP_MESSAGE, 22 + len(data), cid, 0, int(t_s * 1e9), time.time_ns()) + data)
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
                while rec[moff] != _OP_MESSAGE:  # a schema/channel record in front of a first message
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
                    _CHUNK_HEAD.pack(_OP_CHUNK, body_len, t_min, t_max, usize, crc)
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
            (_OP_SCHEMA, b"".join(self._schema_recs)),
            (_OP_CHANNEL, b"".join(self._channel_recs)),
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
        footer_head = struct.pack("<BQQQ", _OP_FOOTER, 8 + 8 + 4, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(footer_head, zlib.crc32(summary))
        f.write(data_end + bytes(summary) + footer_head + _U32.pack(summary_crc) + _MAGIC)
        f.flush()


# ---------------------------------------------------------------------------------------------
# Reader (streaming: needs no summary, stops cleanly at a torn tail)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One undecoded record: topic, run-clock time (s), JSON bytes."""

    topic: str
    t_s: float
    data: bytes


TopicFilter = Callable[[str], bool] | Collection[str] | None


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import importlib

        out: bytes = importlib.import_module("lz4.frame").decompress(data)
        return out
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _prefixed_str(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, off)
    off += 4
    if off + n > len(buf):
        raise ValueError("string past end of record")
    return buf[off : off + n].decode("utf-8"), off + n


class FlightLogReader:
    """Stream the messages of a flight log in file order, complete or torn.

    Iterate :meth:`messages`; afterwards ``complete`` says whether the end of the data section
    was reached (a clean close), ``truncated`` whether the file ended before it (a crash, or
    still being written) and ``error`` why reading stopped early if the tail was not merely torn
    (a torn tail is not an error).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.complete = False
        self.truncated = False
        self.error: str | None = None
        self.bytes_read = 0
        self.bytes_total = 0
        self.schemas: dict[str, str] = {}  # topic -> schema name

    def messages(
        self,
        topics: TopicFilter = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> Iterator[RawMessage]:
        """Yield :class:`RawMessage` for topics accepted by ``topics`` (a set or predicate).

        ``progress(bytes_read, bytes_total)`` is called after every chunk.
        """
        if topics is None:
            want: Callable[[str], bool] = lambda _t: True  # noqa: E731
        elif callable(topics):
            want = topics
        else:
            wanted = frozenset(topics)
            want = wanted.__contains__
        schema_names: dict[int, str] = {}
        channel_topic: dict[int, str] = {}
        channel_wanted: dict[int, bool] = {}
        self.bytes_total = self.path.stat().st_size
        with open(self.path, "rb") as f:
            if f.read(8) != _MAGIC:
                self.truncated = True
                self.error = "not an MCAP file (bad or missing magic)"
                return
            self.bytes_read = 8
            while True:
                hdr = f.read(9)
                if len(hdr) < 9:
                    self.truncated = True
                    return
                op, length = _REC_HDR.unpack(hdr)
                if length > self.bytes_total:
                    self.truncated = True
                    self.error = f"record length {length} exceeds file size (corrupt tail)"
                    return
                body = f.read(length)
                if len(body) < length:
                    self.truncated = True  # torn tail: the record being written when it stopped
                    return
                self.bytes_read += 9 + length
                try:
                    if op == _OP_CHUNK:
                        yield from self._chunk(body, schema_names, channel_topic, channel_wanted, want)
                        if progress is not None:
                            progress(self.bytes_read, self.bytes_total)
                    elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE):
                        yield from self._records(
                            bytes([op]) + hdr[1:] + body, schema_names, channel_topic, channel_wanted, want
                        )
                    elif op in (_OP_DATA_END, _OP_FOOTER):
                        self.complete = True
                        if progress is not None:
                            progress(self.bytes_total, self.bytes_total)
                        return
                except (ValueError, struct.error, UnicodeDecodeError) as err:
                    self.truncated = True
                    self.error = f"corrupt record at byte {self.bytes_read - 9 - length}: {err}"
                    return
                except Exception as err:  # zstandard.ZstdError, lz4 errors
                    self.truncated = True
                    self.error = f"corrupt chunk at byte {self.bytes_read - 9 - length}: {err}"
                    return

    def _chunk(
        self,
        body: bytes,
        schema_names: dict[int, str],
        channel_topic: dict[int, str],
        channel_wanted: dict[int, bool],
        want: Callable[[str], bool],
    ) -> Iterator[RawMessage]:
        _start, _end, size, crc = struct.unpack_from("<QQQI", body, 0)
        comp, off = _prefixed_str(body, 28)
        (n,) = struct.unpack_from("<Q", body, off)
        off += 8
        if off + n > len(body):
            raise ValueError("chunk data past end of record")
        data = _decompress(comp, body[off : off + n], size)
        if len(data) != size:
            raise ValueError(f"chunk decompressed to {len(data)} bytes, expected {size}")
        if crc != 0 and zlib.crc32(data) != crc:
            raise ValueError("chunk CRC mismatch")
        yield from self._records(data, schema_names, channel_topic, channel_wanted, want)

    def _records(
        self,
        data: bytes,
        schema_names: dict[int, str],
        channel_topic: dict[int, str],
        channel_wanted: dict[int, bool],
        want: Callable[[str], bool],
    ) -> Iterator[RawMessage]:
        off = 0
        end = len(data)
        mv = memoryview(data)
        unpack_rec = _REC_HDR.unpack_from
        unpack_msg = _MSG_HDR.unpack_from
        while off < end:
            op, length = unpack_rec(data, off)
            body_off = off + 9
            off = body_off + length
            if off > end:
                raise ValueError("record past end of chunk")
            if op == _OP_MESSAGE:
                cid, _seq, log_ns, _pub_ns = unpack_msg(data, body_off)
                if channel_wanted.get(cid):
                    yield RawMessage(channel_topic[cid], log_ns * 1e-9, bytes(mv[body_off + 22 : off]))
            elif op == _OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", data, body_off)
                topic, _ = _prefixed_str(data, body_off + 4)
                channel_topic[cid] = topic
                channel_wanted[cid] = bool(want(topic))
                self.schemas[topic] = schema_names.get(sid, "")
            elif op == _OP_SCHEMA:
                (sid,) = struct.unpack_from("<H", data, body_off)
                name, _ = _prefixed_str(data, body_off + 2)
                schema_names[sid] = name


def read_flightlog(
    path: str | os.PathLike[str],
    topics: TopicFilter = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """All records of a flight log (complete or torn), ``{topic: [(t_s, msg), ...]}`` in file order."""
    reader = FlightLogReader(path)
    dec = msgspec.json.Decoder(dict[str, Any])
    out: dict[str, list[tuple[float, dict[str, Any]]]] = {}
    for m in reader.messages(topics, progress):
        try:
            msg = dec.decode(m.data)
        except msgspec.DecodeError:
            _log.warning("flight log %s: undecodable record on %s skipped", path, m.topic)
            continue
        out.setdefault(m.topic, []).append((m.t_s, msg))
    if reader.error:
        _log.warning("flight log %s: read stopped early: %s", path, reader.error)
    return out


# ---------------------------------------------------------------------------------------------
# summary.json
# ---------------------------------------------------------------------------------------------


def write_summary_json(run_dir: str | os.PathLike[str], summary: Mapping[str, Any]) -> Path:
    """Write ``run_dir/summary.json`` atomically (temp file + fsync + os.replace + dir fsync).

    numpy scalars/arrays are converted; NaN and ±inf become ``null`` (JSON has neither).
    Readers see either the old file or the new one, never a partial one.
    """
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    data = msgspec.json.format(msgspec.json.encode(jsonable(summary), enc_hook=_enc_hook), indent=2) + b"\n"
    dst = run / "summary.json"
    fd, tmp = tempfile.mkstemp(prefix=".summary.", suffix=".json.tmp", dir=run)
    try:
        with io.FileIO(fd, "wb", closefd=True) as fh:
            fh.write(data)
            os.fsync(fh.fileno())
        os.replace(tmp, dst)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # directory fsync (not supported everywhere)
        dfd = os.open(run, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return dst


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy values made Python values and NaN/±inf made None (JSON has neither)."""
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [jsonable(v) for v in obj]
    return obj
