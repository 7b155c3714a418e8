"""MAVLink 2 signing keys on disk and the persistent signing timestamp.

A key file holds exactly the 32 raw bytes of the secret key (binary, no text, no newline);
``swarmgcs keys new PATH`` writes one with mode 0600. The key is never printed or logged: only
the path is.

The signing timestamp (10 µs units since 2015-01-01) must never go back on a link, or the
vehicle rejects the ground station's frames as replays. It is kept next to the key file, in
``<key file>.timestamp`` (decimal text): at start the ground station signs from
``max(wall clock, stored + 1)`` and stores that value at once, and at the end stores the last
timestamp it used. So a clock set back between two runs does not put the timestamp behind.
"""

from __future__ import annotations

import logging
import os
import secrets
import stat
import time
from pathlib import Path

__all__ = [
    "KEY_BYTES",
    "KeyFileError",
    "SigningTimestamp",
    "new_key_file",
    "read_key_file",
    "signing_timestamp_now",
]

_log = logging.getLogger(__name__)

KEY_BYTES = 32
_SIGNING_EPOCH_UNIX_S = 1420070400


class KeyFileError(ValueError):
    """A key file that cannot be used (the message names the path, never the key)."""


def signing_timestamp_now() -> int:
    """The MAVLink 2 signing timestamp of the wall clock now (10 µs since 2015-01-01)."""
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)


def read_key_file(path: str | Path) -> tuple[bytes, str | None]:
    """(key, warning): the 32-byte key in ``path``; ``warning`` if others may read the file."""
    p = Path(path).expanduser()
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"{p}: not a regular file")
        if st.st_size != KEY_BYTES:
            raise KeyFileError(
                f"{p}: a key file holds exactly {KEY_BYTES} raw bytes, this one has {st.st_size} "
                "(make one with `swarmgcs keys new PATH`)"
            )
        key = p.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"{p}: no such key file (make one with `swarmgcs keys new {p}`)") from None
    except OSError as err:
        raise KeyFileError(f"{p}: cannot read: {err.strerror or err}") from None
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{p}: changed while read")
    warning = None
    if st.st_mode & 0o077:
        warning = f"{p}: mode {stat.S_IMODE(st.st_mode):04o}: others may read the key (chmod 600 {p})"
    return key, warning


def new_key_file(path: str | Path) -> Path:
    """Write a random 32-byte key to ``path`` with mode 0600; refuses to overwrite (FileExistsError)."""
    p = Path(path).expanduser()
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, secrets.token_bytes(KEY_BYTES))
        os.fsync(fd)
    finally:
        os.close(fd)
    return p


class SigningTimestamp:
    """The persistent, monotonic signing timestamp kept in ``<key file>.timestamp``."""

    def __init__(self, key_path: str | Path) -> None:
        kp = Path(key_path).expanduser()
        self.path = kp.with_name(kp.name + ".timestamp")

    def stored(self) -> int:
        """The last timestamp stored (0 if none or unreadable)."""
        try:
            return max(0, int(self.path.read_text().strip()))
        except (OSError, ValueError):
            return 0

    def start(self) -> int:
        """The first timestamp of this run: never behind the stored one nor the wall clock; stored at once."""
        ts = max(signing_timestamp_now(), self.stored() + 1)
        self.save(ts)
        return ts

    def save(self, ts: int) -> None:
        """Store ``ts`` unless a later one is stored already (atomic replace)."""
        ts = max(int(ts), self.stored())
        tmp = self.path.with_name(self.path.name + f".{os.getpid()}.tmp")
        try:
            tmp.write_text(f"{ts}\n")
            os.replace(tmp, self.path)
        except OSError as err:
            _log.warning("%s: cannot store the signing timestamp: %s", self.path, err)
