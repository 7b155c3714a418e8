"""Streaming flight-log reader: needs no summary section, stops cleanly at a torn tail."""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from swarmgcs.flightlog._format import (
    MAGIC,
    MSG_HDR,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_MESSAGE,
    OP_SCHEMA,
    REC_HDR,
)

_log = logging.getLogger("swarmgcs.flightlog")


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
            if f.read(8) != MAGIC:
                self.truncated = True
                self.error = "not an MCAP file (bad or missing magic)"
                return
            self.bytes_read = 8
            while True:
                hdr = f.read(9)
                if len(hdr) < 9:
                    self.truncated = True
                    return
                op, length = REC_HDR.unpack(hdr)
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
                    if op == OP_CHUNK:
                        yield from self._chunk(body, schema_names, channel_topic, channel_wanted, want)
                        if progress is not None:
                            progress(self.bytes_read, self.bytes_total)
                    elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                        yield from self._records(
                            bytes([op]) + hdr[1:] + body, schema_names, channel_topic, channel_wanted, want
                        )
                    elif op in (OP_DATA_END, OP_FOOTER):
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
        unpack_rec = REC_HDR.unpack_from
        unpack_msg = MSG_HDR.unpack_from
        while off < end:
            op, length = unpack_rec(data, off)
            body_off = off + 9
            off = body_off + length
            if off > end:
                raise ValueError("record past end of chunk")
            if op == OP_MESSAGE:
                cid, _seq, log_ns, _pub_ns = unpack_msg(data, body_off)
                if channel_wanted.get(cid):
                    yield RawMessage(channel_topic[cid], log_ns * 1e-9, bytes(mv[body_off + 22 : off]))
            elif op == OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", data, body_off)
                topic, _ = _prefixed_str(data, body_off + 4)
                channel_topic[cid] = topic
                channel_wanted[cid] = bool(want(topic))
                self.schemas[topic] = schema_names.get(sid, "")
            elif op == OP_SCHEMA:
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

