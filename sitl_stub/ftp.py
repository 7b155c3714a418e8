"""MAVLink FTP (FILE_TRANSFER_PROTOCOL, msg 110) served the way PX4 v1.16 serves it.

A line-by-line model of PX4's ``src/modules/mavlink/mavlink_ftp.cpp`` (class ``MavlinkFTP``), one
server per MAVLink link, over a small read-only in-memory file system (:class:`VirtualFs`) instead
of PX4's working directory:

- the 251-byte payload is ``seq u16, session u8, opcode u8, size u8, req_opcode u8,
  burst_complete u8, padding u8, offset u32, data[239]``;
- one session (id 0); a second OpenFileRO is NAKed ``NoSessionsAvailable``; a session idle for 10 s
  is closed;
- a request whose ``seq + 1`` equals the last small reply's ``seq`` gets that reply again (lost-ACK
  resend), as PX4 does for replies of at most 4 data bytes that are not ``NoSessionsAvailable``;
- every reply is the request's payload with ``seq + 1``, ``req_opcode`` = the request's opcode and
  opcode ACK (128) or NAK (129); a NAK carries the error code in ``data[0]`` (and errno in
  ``data[1]`` for ``FailErrno``); PX4's quirks are kept: the errno is remembered across requests
  (an earlier ``EEXIST`` turns any later NAK into ``FileExists``, an earlier ``ENOENT`` turns a
  later ``FailErrno`` into ``FileNotFound``), CalcFileCRC32 of a missing file reports the previous
  errno, BurstReadFile checks the session with ``&&`` (session 0 with no open file starts a burst
  that ends at once with a NAK);
- BurstReadFile answers with a stream of ACKs of 239 data bytes (no immediate reply), each seq one
  higher, ``burst_complete`` = 1 on the packet that passes 35 000 bytes of the burst, and a NAK
  ``EOF`` when the offset reaches the end of the file;
- ListDirectory entries are ``'F' name '\\t' size '\\0'``, ``'D' name '\\0'``, and ``'S' '\\0'`` for
  ``.``, ``..`` and anything that is neither a file nor a directory (PX4 SITL's ``etc`` is a
  symlink, listed as ``S``); entries that do not fit end the reply; an offset past the last entry
  is NAK ``EOF``; a path that is not a directory is NAK ``FileNotFound``.

PX4 v1.16 has no virtual files: ``@PARAM/param.pck`` (ArduPilot's parameter pack) does not exist
there, so opening it is NAK ``FileNotFound`` at once (PX4's ``open()`` of ``./@PARAM/param.pck``
fails with ENOENT), and clients such as MAVProxy fall back to PARAM_REQUEST_LIST. The file system
is read-only: the write operations (CreateFile, WriteFile, OpenFileWO, RemoveFile, Rename,
TruncateFile, CreateDirectory, RemoveDirectory) are NAKed ``FailErrno`` with EROFS where PX4 would
write to its disk.
"""

from __future__ import annotations

import posixpath
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

__all__ = [
    "MAX_DATA",
    "PAYLOAD_LEN",
    "ErrorCode",
    "FtpServer",
    "Opcode",
    "VirtualFs",
    "crc32_px4",
    "pack_payload",
    "unpack_payload",
]

PAYLOAD_LEN = 251
_HDR = struct.Struct("<HBBBBBBI")
MAX_DATA = PAYLOAD_LEN - _HDR.size  # 239, PX4's kMaxDataLength
_BURST_CHUNK_BYTES = 35000  # PX4: "perform transfers in 35K chunks"
_SESSION_IDLE_S = 10.0

# errno values (Linux), as PX4 SITL reports them in data[1]
ENOENT, EBADF, EEXIST, ENOTDIR, EISDIR, EROFS = 2, 9, 17, 20, 21, 30


class Opcode(IntEnum):
    NONE = 0
    TERMINATE_SESSION = 1
    RESET_SESSIONS = 2
    LIST_DIRECTORY = 3
    OPEN_FILE_RO = 4
    READ_FILE = 5
    CREATE_FILE = 6
    WRITE_FILE = 7
    REMOVE_FILE = 8
    CREATE_DIRECTORY = 9
    REMOVE_DIRECTORY = 10
    OPEN_FILE_WO = 11
    TRUNCATE_FILE = 12
    RENAME = 13
    CALC_FILE_CRC32 = 14
    BURST_READ_FILE = 15
    ACK = 128
    NAK = 129


class ErrorCode(IntEnum):
    NONE = 0
    FAIL = 1
    FAIL_ERRNO = 2
    INVALID_DATA_SIZE = 3
    INVALID_SESSION = 4
    NO_SESSIONS_AVAILABLE = 5
    EOF = 6
    UNKNOWN_COMMAND = 7
    FILE_EXISTS = 8
    FILE_PROTECTED = 9
    FILE_NOT_FOUND = 10


_WRITE_OPS = frozenset({
    Opcode.CREATE_FILE, Opcode.WRITE_FILE, Opcode.REMOVE_FILE, Opcode.CREATE_DIRECTORY,
    Opcode.REMOVE_DIRECTORY, Opcode.OPEN_FILE_WO, Opcode.TRUNCATE_FILE, Opcode.RENAME,
})


def crc32_px4(data: bytes) -> int:
    """PX4's ``crc32part(data, len, 0)``: the reflected 0xEDB88320 table, initial 0, no final xor."""
    return zlib.crc32(data, 0xFFFFFFFF) ^ 0xFFFFFFFF


@dataclass
class Payload:
    """The decoded FTP payload (the header fields and the full 239-byte data area)."""

    seq: int = 0
    session: int = 0
    opcode: int = 0
    size: int = 0
    req_opcode: int = 0
    burst_complete: int = 0
    padding: int = 0
    offset: int = 0
    data: bytearray = field(default_factory=lambda: bytearray(MAX_DATA))

    def data_cstring(self) -> str:
        """PX4's ``_data_as_cstring``: NUL-terminate at ``size`` (or at the last byte) and read up to the NUL."""
        end = self.size if self.size < MAX_DATA else MAX_DATA - 1
        raw = bytes(self.data[:end])
        return raw.split(b"\x00", 1)[0].decode("utf-8", "surrogateescape")


def unpack_payload(raw: bytes | bytearray | list[int]) -> Payload:
    b = bytes(raw)[:PAYLOAD_LEN].ljust(PAYLOAD_LEN, b"\x00")
    seq, session, opcode, size, req, burst, pad, offset = _HDR.unpack_from(b)
    return Payload(seq, session, opcode, size, req, burst, pad, offset, bytearray(b[_HDR.size:]))


def pack_payload(p: Payload) -> bytes:
    return _HDR.pack(p.seq & 0xFFFF, p.session & 0xFF, p.opcode & 0xFF, p.size & 0xFF, p.req_opcode & 0xFF,
                     p.burst_complete & 0xFF, p.padding & 0xFF, p.offset & 0xFFFFFFFF) + bytes(p.data[:MAX_DATA])


class VirtualFs:
    """A read-only tree of files (bytes, or a callable producing them when opened) and directories.

    Paths are POSIX, relative to the vehicle's root (PX4 SITL's instance directory); ``links``
    are entries that are neither files nor directories (listed as ``S``, as PX4 lists symlinks).
    """

    def __init__(self) -> None:
        self._files: dict[str, bytes | Callable[[], bytes]] = {}
        self._dirs: dict[str, list[str]] = {"": []}
        self._other: set[str] = set()
        self._as_link: set[str] = set()  # directories reached through a symlink: listed as "S"
        self._order: dict[str, list[str]] = {}

    @staticmethod
    def norm(path: str) -> str:
        p = posixpath.normpath("/" + path).lstrip("/")
        return "" if p == "." else p

    def _add_parent(self, path: str) -> None:
        parent, name = posixpath.split(path)
        if parent not in self._dirs:
            self.add_dir(parent)
        if name not in self._dirs[parent]:
            self._dirs[parent].append(name)

    def add_dir(self, path: str, *, listed_as_link: bool = False) -> None:
        path = self.norm(path)
        if listed_as_link:
            self._as_link.add(path)
        if path in self._dirs:
            return
        self._dirs[path] = []
        self._add_parent(path)

    def set_order(self, path: str, names: list[str]) -> None:
        """readdir order of a directory, ``.`` and ``..`` included (names not given follow)."""
        self._order[self.norm(path)] = list(names)

    def add_file(self, path: str, content: bytes | Callable[[], bytes]) -> None:
        path = self.norm(path)
        self._files[path] = content
        self._add_parent(path)

    def add_other(self, path: str) -> None:
        path = self.norm(path)
        self._other.add(path)
        self._add_parent(path)

    def is_dir(self, path: str) -> bool:
        return self.norm(path) in self._dirs

    def read(self, path: str) -> bytes | None:
        c = self._files.get(self.norm(path))
        if c is None:
            return None
        return c() if callable(c) else c

    def size(self, path: str) -> int | None:
        c = self._files.get(self.norm(path))
        if c is None:
            return None
        return len(c() if callable(c) else c)

    def entries(self, path: str) -> list[tuple[str, str, int]] | None:
        """(kind, name, size) in readdir order, ``.`` and ``..`` first; None if not a directory."""
        d = self.norm(path)
        names = self._dirs.get(d)
        if names is None:
            return None
        order = self._order.get(d)
        if order is None:
            order = [".", "..", *names]
        else:
            order = [*order, *(n for n in names if n not in order)]
        out: list[tuple[str, str, int]] = []
        for name in order:
            full = posixpath.join(d, name) if d else name
            if name in (".", "..") or full in self._as_link:
                out.append(("S", name, 0))
            elif full in self._dirs:
                out.append(("D", name, 0))
            elif full in self._files:
                out.append(("F", name, self.size(full) or 0))
            else:
                out.append(("S", name, 0))
        return out


_DIR_STAT_SIZE = 4096  # st_size of a directory on Linux: what PX4 records when a directory is "opened"


class FtpServer:
    """PX4's MavlinkFTP for one link. ``handle`` takes a request payload and returns the replies to send
    now; ``stream`` returns the burst packets due (call it from the link's send loop)."""

    def __init__(self, fs: VirtualFs) -> None:
        self.fs = fs
        self._open_path: str | None = None  # fd >= 0
        self._open_content: bytes | None = None  # None for a directory (reads fail with EISDIR)
        self._file_size = 0  # kept after the session closes, as PX4 keeps _session_info.file_size
        self._stream = False
        self._stream_offset = 0
        self._stream_seq = 0
        self._stream_target = (0, 0)
        self._stream_chunk = 0
        self._errno = 0
        self._last_reply: bytes | None = None
        self._last_activity_s = 0.0
        self.stats_requests = 0
        self.stats_naks = 0

    @property
    def session_open(self) -> bool:
        return self._open_path is not None

    @property
    def streaming(self) -> bool:
        return self._stream

    def _close(self) -> None:
        self._open_path = None
        self._open_content = None
        self._stream = False

    # -- requests
    def handle(self, raw: bytes | bytearray | list[int], src: tuple[int, int],
               t_s: float) -> list[tuple[bytes, int, int]]:
        """One FILE_TRANSFER_PROTOCOL request from ``src`` (sysid, compid): [(payload, target_sys, target_comp)]."""
        self.stats_requests += 1
        self._last_activity_s = t_s
        p = unpack_payload(raw)
        stream_send = False
        err = ErrorCode.NONE
        if p.size > MAX_DATA:
            err = ErrorCode.INVALID_DATA_SIZE
        else:
            last = self._last_reply
            if last is not None and ((p.seq + 1) & 0xFFFF) == (last[0] | (last[1] << 8)):
                return [(last, src[0], src[1])]  # the (n)ack got lost and the GCS resent the request
            op = p.opcode
            if op == Opcode.NONE:
                pass
            elif op == Opcode.TERMINATE_SESSION:
                err = self._terminate(p)
            elif op == Opcode.RESET_SESSIONS:
                if self._open_path is not None:
                    self._close()
                p.size = 0
            elif op == Opcode.LIST_DIRECTORY:
                err = self._list(p)
            elif op == Opcode.OPEN_FILE_RO:
                err = self._open(p)
            elif op == Opcode.READ_FILE:
                err = self._read(p)
            elif op == Opcode.BURST_READ_FILE:
                err = self._burst(p, src)
                stream_send = True
            elif op == Opcode.CALC_FILE_CRC32:
                err = self._crc(p)
            elif op in _WRITE_OPS:
                if op in (Opcode.WRITE_FILE,) and p.session != 0 and self._open_path is None:
                    err = ErrorCode.INVALID_SESSION
                elif op in (Opcode.CREATE_FILE, Opcode.OPEN_FILE_WO) and self._open_path is not None:
                    err = ErrorCode.NO_SESSIONS_AVAILABLE
                else:
                    self._errno = EROFS
                    err = ErrorCode.FAIL_ERRNO
            else:
                err = ErrorCode.UNKNOWN_COMMAND
        self._finish(p, err)
        self._last_reply = None
        if not stream_send or err != ErrorCode.NONE:
            return [(self._reply(p), src[0], src[1])]
        return []

    def _finish(self, p: Payload, err: ErrorCode) -> None:
        p.seq = (p.seq + 1) & 0xFFFF
        p.req_opcode = p.opcode
        if err == ErrorCode.NONE:
            p.opcode = Opcode.ACK
            return
        self.stats_naks += 1
        p.opcode = Opcode.NAK
        p.size = 1
        if self._errno == EEXIST:
            err = ErrorCode.FILE_EXISTS
        elif self._errno == ENOENT and err == ErrorCode.FAIL_ERRNO:
            err = ErrorCode.FILE_NOT_FOUND
        p.data[0] = int(err)
        if err == ErrorCode.FAIL_ERRNO:
            p.size = 2
            p.data[1] = self._errno & 0xFF

    def _reply(self, p: Payload) -> bytes:
        size = min(p.size, MAX_DATA)
        p.data[size:] = bytes(MAX_DATA - size)  # clear unused data (trims the MAVLink 2 frame)
        raw = pack_payload(p)
        if p.size <= 4 and p.data[0] != ErrorCode.NO_SESSIONS_AVAILABLE:
            self._last_reply = raw
        return raw

    def _terminate(self, p: Payload) -> ErrorCode:
        if p.session != 0 or self._open_path is None:
            return ErrorCode.INVALID_SESSION
        self._close()
        p.size = 0
        return ErrorCode.NONE

    def _list(self, p: Payload) -> ErrorCode:
        path = p.data_cstring()
        entries = self.fs.entries(path)
        if entries is None:
            self._errno = ENOTDIR if self.fs.size(path) is not None else ENOENT
            return ErrorCode.FILE_NOT_FOUND
        out = bytearray()
        err = ErrorCode.NONE
        rest = entries[p.offset:] if p.offset < len(entries) else []
        if not rest:
            err = ErrorCode.EOF
        for kind, name, size in rest:
            text = "" if kind == "S" else (f"{name}\t{size}" if kind == "F" else name)
            enc = text.encode("utf-8", "surrogateescape")[:255]
            if len(out) + len(enc) + 2 > MAX_DATA:
                break
            out += kind.encode() + enc + b"\x00"
        p.data[:len(out)] = out
        p.size = len(out)
        return err

    def _open(self, p: Payload) -> ErrorCode:
        if self._open_path is not None:
            return ErrorCode.NO_SESSIONS_AVAILABLE
        path = p.data_cstring()
        if self.fs.is_dir(path):
            self._open_path, self._open_content, size = self.fs.norm(path), None, _DIR_STAT_SIZE
        else:
            content = self.fs.read(path)
            if content is None:
                self._errno = ENOENT
                return ErrorCode.FAIL_ERRNO
            self._open_path, self._open_content, size = self.fs.norm(path), content, len(content)
        self._file_size = size
        self._stream = False
        p.session = 0
        p.size = 4
        p.data[:4] = struct.pack("<I", size)
        return ErrorCode.NONE

    def _read_at(self, offset: int, n: int, *, set_errno: bool = True) -> bytes | None:
        """lseek() + read() at ``offset`` in the open file; None when it fails (errno set only if
        ``set_errno``: PX4's burst stream reports the failure with whatever errno it had before)."""
        if self._open_path is None:
            if set_errno:
                self._errno = EBADF
            return None
        if self._open_content is None:
            if set_errno:
                self._errno = EISDIR
            return None
        return self._open_content[offset:offset + n]

    def _read(self, p: Payload) -> ErrorCode:
        if p.session != 0 or self._open_path is None:
            return ErrorCode.INVALID_SESSION
        if p.offset >= self._file_size:
            return ErrorCode.EOF
        chunk = self._read_at(p.offset, p.size)
        if chunk is None:
            return ErrorCode.FAIL_ERRNO
        p.data[:len(chunk)] = chunk
        p.size = len(chunk)
        return ErrorCode.NONE

    def _burst(self, p: Payload, src: tuple[int, int]) -> ErrorCode:
        if p.session != 0 and self._open_path is None:  # sic: PX4 tests with &&
            return ErrorCode.INVALID_SESSION
        self._stream = True
        self._stream_offset = p.offset
        self._stream_chunk = 0
        self._stream_seq = (p.seq + 1) & 0xFFFF
        self._stream_target = src
        return ErrorCode.NONE

    def _crc(self, p: Payload) -> ErrorCode:
        content = self.fs.read(p.data_cstring())
        if content is None:
            return ErrorCode.FAIL_ERRNO  # sic: PX4 does not update errno here
        p.size = 4
        p.data[:4] = struct.pack("<I", crc32_px4(content))
        return ErrorCode.NONE

    # -- burst stream and idle timeout
    def stream(self, t_s: float, max_packets: int) -> list[tuple[bytes, int, int]]:
        """Burst packets due now (at most ``max_packets``, the link's free transmit room); closes an idle session."""
        if self._open_path is not None and t_s - self._last_activity_s > _SESSION_IDLE_S:
            self._close()
            self._last_reply = None
        out: list[tuple[bytes, int, int]] = []
        while self._stream and len(out) < max_packets:
            p = Payload(seq=self._stream_seq, session=0, opcode=Opcode.ACK, req_opcode=Opcode.BURST_READ_FILE,
                        offset=self._stream_offset)
            self._stream_seq = (self._stream_seq + 1) & 0xFFFF
            err = ErrorCode.NONE
            chunk: bytes | None = None
            if self._stream_offset >= self._file_size:
                err = ErrorCode.EOF
            else:
                chunk = self._read_at(self._stream_offset, MAX_DATA, set_errno=False)
                if chunk is None:
                    err = ErrorCode.FAIL_ERRNO
            if err != ErrorCode.NONE or chunk is None:
                self.stats_naks += 1
                p.opcode = Opcode.NAK
                p.size = 1
                p.data[0] = int(err)
                if err == ErrorCode.FAIL_ERRNO:
                    p.size = 2
                    p.data[1] = self._errno & 0xFF
                self._stream = False
            else:
                p.data[:len(chunk)] = chunk
                p.size = len(chunk)
                self._stream_offset += len(chunk)
                self._stream_chunk += len(chunk)
                if len(out) + 1 >= max_packets and self._stream_chunk > _BURST_CHUNK_BYTES:
                    # the transmit buffer is full and the burst passed 35 kB: this one completes it
                    p.burst_complete = 1
                    self._stream = False
                    self._stream_chunk = 0
            out.append((self._reply(p), *self._stream_target))
        return out
