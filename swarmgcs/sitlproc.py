"""Run the bundled simulator (sitl_stub) as a child process of the ground station.

The child gets the mission file, its own Zenoh listen port (free, on 127.0.0.1) and its log file
in the run folder. It never outlives the ground station: on Linux the kernel sends it SIGKILL if
its parent dies (PR_SET_PDEATHSIG), and a normal exit sends SIGTERM and, after a grace period,
SIGKILL.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import signal
import socket
import sys
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING

if TYPE_CHECKING:
    from swarmgcs.config import Zenoh

__all__ = ["SitlError", "SitlProcess", "exit_text", "free_tcp_port", "signal_on_parent_death"]

_PR_SET_PDEATHSIG = 1


class SitlError(RuntimeError):
    """The simulator did not start (its log tail is in the message)."""


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def signal_on_parent_death(sig: int) -> Callable[[], None]:
    """A ``preexec_fn`` (Linux): the kernel sends the child ``sig`` when its parent dies."""

    def preexec() -> None:  # runs in the child between fork and exec
        try:
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, sig)
        except OSError:
            pass

    return preexec


_die_with_parent = signal_on_parent_death(signal.SIGKILL)


def exit_text(returncode: int) -> str:
    """How a child ended, from its return code: ``signal 9`` (killed by a signal) or ``status 1``."""
    return f"signal {-returncode}" if returncode < 0 else f"status {returncode}"


class SitlProcess:
    """``async with SitlProcess(...) as sitl:`` starts the stub and waits for its ready line."""

    def __init__(
        self,
        mission_path: Path,
        log_path: Path,
        *,
        zenoh_port: int | None = None,
        extra_args: list[str] | None = None,
        ready_timeout_s: float = 30.0,
        zenoh: Zenoh | None = None,
    ) -> None:
        # zenoh: the mission's [zenoh]; with TLS the child listens on tls/, and with TLS or
        # user/password it uses the mission's credentials (sitl-stub --zenoh-auth-from-mission)
        self._scheme = "tls" if zenoh is not None and zenoh.tls is not None else "tcp"
        auth = ["--zenoh-auth-from-mission"] if zenoh is not None and zenoh.authenticated else []
        self.mission_path = mission_path
        self.log_path = log_path
        self.zenoh_port = zenoh_port or free_tcp_port()
        self.extra_args = [*auth, *(extra_args or [])]
        self.ready_timeout_s = ready_timeout_s
        self.ready_line = ""
        self._proc: asyncio.subprocess.Process | None = None
        self._log: IO[bytes] | None = None

    @property
    def zenoh_endpoint(self) -> str:
        return f"{self._scheme}/127.0.0.1:{self.zenoh_port}"

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    async def __aenter__(self) -> SitlProcess:
        args = [
            sys.executable,
            "-m",
            "sitl_stub",
            "--mission",
            str(self.mission_path),
            "--zenoh-listen",
            self.zenoh_endpoint,
            "--log-level",
            "INFO",
            *self.extra_args,
        ]
        log = self.log_path.open("wb")
        self._log = log
        self._proc = await asyncio.create_subprocess_exec(
            *args,
            stdout=asyncio.subprocess.PIPE,
            stderr=log,
            stdin=asyncio.subprocess.DEVNULL,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            start_new_session=True,  # our Ctrl-C is ours to handle: the child is stopped by us
        )
        try:
            async with asyncio.timeout(self.ready_timeout_s):
                assert self._proc.stdout is not None
                while True:
                    raw = await self._proc.stdout.readline()
                    if not raw:
                        await self._proc.wait()
                        raise SitlError(f"sitl_stub exited with status {self._proc.returncode}: {self._tail()}")
                    line = raw.decode(errors="replace").strip()
                    if "ready" in line:
                        self.ready_line = line
                        break
        except TimeoutError:
            await self._stop()
            raise SitlError(f"sitl_stub not ready within {self.ready_timeout_s} s: {self._tail()}") from None
        except BaseException:
            await self._stop()
            raise
        return self

    async def wait_exit(self) -> int:
        """Wait until the child exits, for any reason; its return code (negative: the signal)."""
        assert self._proc is not None, "not started"
        return await self._proc.wait()

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await asyncio.shield(self._stop())

    async def _stop(self) -> None:
        proc = self._proc
        if proc is not None and proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            try:
                async with asyncio.timeout(5.0):
                    await proc.wait()
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
                await proc.wait()
        if self._log is not None:
            self._log.close()
            self._log = None

    def _tail(self) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return "(no log)"
        return " | ".join(text[-5:]) if text else "(empty log)"
