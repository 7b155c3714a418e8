"""The serial MAVLink transport (``serial://DEVICE[:BAUD]``, pyserial): the device's file descriptor
watched by the event loop (``add_reader`` / ``add_writer``, no thread) where the loop can watch one,
else a reader thread feeding the receive queue through ``call_soon_threadsafe`` (Windows)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import sys
import threading
from typing import Any

from swarmgcs.mavlink.transport import Transport
from swarmgcs.mavlink.urls import Address, Endpoint

__all__ = ["SerialTransport"]

_log = logging.getLogger("swarmgcs.mavlink.transport")


class SerialTransport(Transport):
    """pyserial device. POSIX: non-blocking fd watched by the loop. Else: a reader thread."""

    def __init__(self, endpoint: Endpoint, *, use_thread: bool | None = None, **kwargs: Any) -> None:
        super().__init__(endpoint, **kwargs)
        self._loop = asyncio.get_running_loop()
        self._use_thread = sys.platform == "win32" if use_thread is None else use_thread
        self._serial: Any = None
        self._fd: int | None = None
        self._wbuf = bytearray()
        self._writer_active = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def _open(self) -> None:
        import serial  # pyserial

        ser = serial.Serial()
        ser.port = self.endpoint.path
        ser.baudrate = self.endpoint.baudrate
        ser.timeout = 0.05 if self._use_thread else 0
        ser.write_timeout = 0
        try:
            ser.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ConnectionError(f"{self.endpoint}: cannot open serial port: {exc}") from exc
        self._serial = ser
        if not self._use_thread:
            try:
                fd = ser.fileno()
                self._loop.add_reader(fd, self._on_readable)
            except (NotImplementedError, AttributeError, OSError):
                self._use_thread = True
                ser.timeout = 0.05
            else:
                self._fd = fd
                return
        self._thread = threading.Thread(target=self._reader_thread, name=f"{self.endpoint}.reader", daemon=True)
        self._thread.start()

    # -- POSIX, thread-free -------------------------------------------------------------------
    def _on_readable(self) -> None:
        assert self._fd is not None
        try:
            data = os.read(self._fd, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._errors += 1
            self._shutdown_fd(f"read error: {exc}")
            return
        if not data:
            self._shutdown_fd("device returned EOF")
            return
        self._feed(data, None)

    def _on_writable(self) -> None:
        assert self._fd is not None
        try:
            n = os.write(self._fd, self._wbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._errors += 1
            self._shutdown_fd(f"write error: {exc}")
            return
        del self._wbuf[:n]
        if not self._wbuf and self._writer_active:
            self._loop.remove_writer(self._fd)
            self._writer_active = False

    def _shutdown_fd(self, reason: str) -> None:
        if self._fd is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._fd)
            if self._writer_active:
                with contextlib.suppress(Exception):
                    self._loop.remove_writer(self._fd)
                self._writer_active = False
            self._fd = None
        self._mark_closed(reason)

    # -- thread fallback ----------------------------------------------------------------------
    def _reader_thread(self) -> None:
        ser = self._serial
        try:
            while not self._stop.is_set():
                data = ser.read(max(1, ser.in_waiting))
                if data:
                    self._loop.call_soon_threadsafe(self._feed, data, None)
        except Exception as exc:
            if not self._stop.is_set():
                with contextlib.suppress(RuntimeError):  # loop already closed
                    self._loop.call_soon_threadsafe(self._mark_closed, f"serial read error: {exc}")

    def send(self, data: bytes, addr: Address | None = None) -> bool:
        self._check_open()
        size = len(data)
        if self._fd is not None:
            if len(self._wbuf) + len(data) > self._tx_buffer_limit:
                return self._drop_tx()
            if not self._wbuf:
                try:
                    n = os.write(self._fd, data)
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError as exc:
                    self._errors += 1
                    self._shutdown_fd(f"write error: {exc}")
                    return self._drop_tx()
                data = data[n:]
            if data:
                self._wbuf += data
                if not self._writer_active:
                    self._loop.add_writer(self._fd, self._on_writable)
                    self._writer_active = True
            self._count_tx(size)
            return True
        try:
            self._serial.write(data)
        except Exception as exc:  # pyserial raises SerialTimeoutException when the buffer is full
            self._errors += 1
            _log.debug("%s write failed: %r", self.endpoint, exc)
            return self._drop_tx()
        self._count_tx(len(data))
        return True

    async def aclose(self) -> None:
        self._shutdown_fd("closed")
        self._stop.set()
        ser = self._serial
        if self._thread is not None:
            with contextlib.suppress(Exception):
                ser.cancel_read()
            await asyncio.to_thread(self._thread.join, 2.0)
            self._thread = None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()
        self._mark_closed("closed")
