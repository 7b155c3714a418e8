"""Asyncio byte transports for MAVLink connection URLs spelled as MAVSDK spells them.

- ``udpin://0.0.0.0:14540``  bind; learn remotes from received datagrams; reply to them.
- ``udpout://host:port``     send to a fixed remote (the socket is connected to it).
- ``tcpout://host:port``     TCP client.
- ``serial:///dev/ttyACM0:921600`` (or ``serial://COM3:57600``; baud rate optional, 57600).

Transports own sockets and nothing else: bytes in, bytes out. Received data lands in a bounded
queue (oldest dropped and counted when full); ``send`` never blocks (data is dropped and counted
when the peer is unknown or the write buffer is over its limit). Serial ports use the event
loop's ``add_reader``/``add_writer`` on the pyserial file descriptor (no thread); where the loop
cannot watch file descriptors (Windows), a reader thread feeds the queue via
``call_soon_threadsafe``.

URL parsing is ``swarmgcs/mavlink/urls.py``; the serial transport ``swarmgcs/mavlink/serial_transport.py``.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import contextlib
import logging
import socket
from dataclasses import dataclass
from typing import Any, Final

from swarmgcs.mavlink.urls import Address, Endpoint, Scheme, parse_url

__all__ = [
    "Address",
    "Endpoint",
    "Scheme",
    "TcpTransport",
    "Transport",
    "TransportClosed",
    "TransportStats",
    "UdpInTransport",
    "UdpOutTransport",
    "open_transport",
    "parse_url",
]

_log = logging.getLogger(__name__)


class TransportClosed(ConnectionError):
    """The transport is closed (by us, or by EOF / a device error)."""


@dataclass(frozen=True, slots=True)
class TransportStats:
    rx_packets: int
    rx_bytes: int
    rx_dropped: int
    tx_packets: int
    tx_bytes: int
    tx_dropped: int
    errors: int


class Transport(abc.ABC):
    """Bytes in (bounded queue), bytes out (never blocks)."""

    def __init__(self, endpoint: Endpoint, *, rx_queue_size: int = 4096, tx_buffer_limit: int = 1 << 20) -> None:
        if rx_queue_size < 1:
            raise ValueError("rx_queue_size must be >= 1")
        self.endpoint = endpoint
        self._rxq: collections.deque[tuple[bytes, Address | None]] = collections.deque()
        self._rx_queue_size = rx_queue_size
        self._tx_buffer_limit = tx_buffer_limit
        self._readable = asyncio.Event()
        self._wake: asyncio.TimerHandle | None = None
        self._closed = False
        self._close_reason = "closed"
        self._rx_packets = self._rx_bytes = self._rx_dropped = 0
        self._tx_packets = self._tx_bytes = self._tx_dropped = 0
        self._errors = 0

    @property
    def datagram(self) -> bool:
        return self.endpoint.datagram

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def close_reason(self) -> str:
        return self._close_reason

    @property
    def local_address(self) -> Address | None:
        return None

    @property
    def stats(self) -> TransportStats:
        return TransportStats(
            rx_packets=self._rx_packets,
            rx_bytes=self._rx_bytes,
            rx_dropped=self._rx_dropped,
            tx_packets=self._tx_packets,
            tx_bytes=self._tx_bytes,
            tx_dropped=self._tx_dropped,
            errors=self._errors,
        )

    # -- receive side -------------------------------------------------------------------------
    def _feed(self, data: bytes, addr: Address | None) -> None:
        """Called on the event-loop thread with received bytes."""
        if self._closed or not data:
            return
        if len(self._rxq) >= self._rx_queue_size:
            self._rxq.popleft()
            self._rx_dropped += 1
        self._rxq.append((bytes(data), addr))
        self._rx_packets += 1
        self._rx_bytes += len(data)
        self._readable.set()

    async def recv_batch(self, max_items: int = 256, timeout_s: float = 1.0) -> list[tuple[bytes, Address | None]]:
        """Up to ``max_items`` received chunks; ``[]`` if nothing came (after at most ``timeout_s``).

        Raises :class:`TransportClosed` once the transport is closed and the queue is drained.
        """
        if not self._rxq:
            if self._closed:
                raise TransportClosed(self._close_reason)
            self._readable.clear()
            # Bounded by one wake-up timer shared by successive waits (one per timeout_s, not one per
            # datagram: asyncio.timeout per wait was ~40 % of this wait's cost): it wakes this wait
            # at or before its own deadline, so [] may come early, never late.
            loop = asyncio.get_running_loop()
            deadline = loop.time() + timeout_s
            if self._wake is None or self._wake.when() > deadline:
                if self._wake is not None:
                    self._wake.cancel()
                self._wake = loop.call_at(deadline, self._wake_up)
            await self._readable.wait()
            if not self._rxq:
                if self._closed:
                    raise TransportClosed(self._close_reason)
                return []
        n = min(max_items, len(self._rxq))
        return [self._rxq.popleft() for _ in range(n)]

    def _wake_up(self) -> None:
        self._wake = None
        self._readable.set()

    # -- send side ----------------------------------------------------------------------------
    @abc.abstractmethod
    def send(self, data: bytes, addr: Address | None = None) -> bool:
        """Queue ``data`` for sending; False if it was dropped. Raises TransportClosed if closed."""

    def _count_tx(self, n: int) -> None:
        self._tx_packets += 1
        self._tx_bytes += n

    def _drop_tx(self) -> bool:
        self._tx_dropped += 1
        return False

    def _check_open(self) -> None:
        if self._closed:
            raise TransportClosed(self._close_reason)

    # -- close --------------------------------------------------------------------------------
    def _mark_closed(self, reason: str) -> None:
        if not self._closed:
            self._closed = True
            self._close_reason = reason
            _log.debug("%s closed: %s", self.endpoint, reason)
        if self._wake is not None:
            self._wake.cancel()
            self._wake = None
        self._readable.set()

    @abc.abstractmethod
    async def aclose(self) -> None:
        """Close the socket/device; idempotent."""


_MAX_REMOTES: Final = 64


async def _resolve(host: str, port: int) -> tuple[int, Address]:
    """Resolve a UDP host, preferring IPv4 (PX4 SITL binds and sends on IPv4 only)."""
    infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    if not infos:
        raise OSError(f"cannot resolve {host!r}")
    family, _type, _proto, _name, sockaddr = next((i for i in infos if i[0] == socket.AF_INET), infos[0])
    return int(family), tuple(sockaddr)


UDP_RCVBUF_BYTES: Final = 4 * 1024 * 1024
"""Receive buffer asked for on UDP sockets. Linux's default (212 kB) holds ~280 small MAVLink
datagrams; one port shared by 91 PX4 instances (every instance > 9 sends to 14549) delivers
~5000 datagrams/s, so a 100 ms pause of the event loop (a control tick, a GC pass) overflows
the default and the kernel drops whole heartbeats. 4 MB holds > 2 s of that traffic."""


def _grow_rcvbuf(sock: socket.socket | None, want: int, endpoint: Endpoint) -> int:
    """Enlarge ``sock``'s receive buffer towards ``want`` bytes; return what the kernel granted.

    ``SO_RCVBUF`` is capped by ``net.core.rmem_max``; a privileged process can pass the cap with
    ``SO_RCVBUFFORCE``. A buffer below ``want`` is logged once with the sysctl to raise.
    """
    if sock is None:
        return 0
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
    # Linux reports twice the requested value (book-keeping overhead included).
    granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    if granted < want and force is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, force, want)
        granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    if granted < want:
        _log.warning(
            "%s: UDP receive buffer is %d bytes (asked %d); bursts from many vehicles on this port may be "
            "dropped by the kernel: raise it with `sysctl -w net.core.rmem_max=%d`",
            endpoint,
            granted,
            want,
            want,
        )
    return int(granted)


UDP_READ_BATCH: Final = 256
"""Datagrams read per readiness callback. asyncio's datagram transport reads one per event-loop
iteration; one shared port carrying ~5 000 datagrams/s then costs ~5 000 loop iterations (an
``epoll_wait`` and a GIL release/re-acquire each) per second, and a loop that also runs control
ticks and foreign-thread callbacks (Zenoh) falls behind the kernel's buffer (issue 5)."""


class _UdpTransportBase(Transport):
    """A non-blocking UDP socket read by ``loop.add_reader``: up to UDP_READ_BATCH datagrams per
    readiness callback; sends go straight to ``sendto`` (UDP: a full kernel buffer drops, counted)."""

    def __init__(self, endpoint: Endpoint, *, rcvbuf_bytes: int = UDP_RCVBUF_BYTES, **kwargs: Any) -> None:
        super().__init__(endpoint, **kwargs)
        self._sock: socket.socket | None = None
        self._connected = False
        self._rcvbuf_want = rcvbuf_bytes
        self.rcvbuf_bytes = 0
        """Receive buffer the kernel granted (0 until open)."""

    def _open_socket(self, family: int, *, bind: Address | None = None, connect: Address | None = None) -> None:
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            self.rcvbuf_bytes = _grow_rcvbuf(sock, self._rcvbuf_want, self.endpoint)
            if bind is not None:
                sock.bind(bind)
            if connect is not None:
                sock.connect(connect)
                self._connected = True
            asyncio.get_running_loop().add_reader(sock.fileno(), self._read_ready)
        except BaseException:
            sock.close()
            raise
        self._sock = sock

    def _read_ready(self) -> None:
        sock = self._sock
        if sock is None:
            return
        recvfrom = sock.recvfrom
        on_datagram = self._on_datagram
        for _ in range(UDP_READ_BATCH):
            try:
                data, addr = recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ECONNREFUSED after an ICMP port-unreachable on a connected socket
                self._errors += 1
                _log.debug("%s socket error: %r", self.endpoint, exc)
                return
            on_datagram(data, addr)

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        self._feed(data, addr)

    @property
    def local_address(self) -> Address | None:
        if self._sock is None:
            return None
        sockname: Address = self._sock.getsockname()
        return sockname

    def _sendto(self, data: bytes, addr: Address | None) -> bool:
        sock = self._sock
        if sock is None or self._closed:
            raise TransportClosed(self._close_reason)
        try:
            if self._connected or addr is None:
                sock.send(data)
            else:
                sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            return self._drop_tx()
        except OSError as exc:
            self._errors += 1
            _log.debug("%s sendto %s failed: %r", self.endpoint, addr, exc)
            return self._drop_tx()
        self._count_tx(len(data))
        return True

    async def aclose(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(sock.fileno())
            sock.close()
        self._mark_closed("closed")


class UdpInTransport(_UdpTransportBase):
    """Bound UDP socket; remotes are learned from received datagrams.

    ``send(data, addr)`` goes to ``addr``; ``send(data)`` goes to every remote heard within
    ``remote_timeout_s`` (MAVSDK forgets UDP remotes after 10 s of silence), or to the one
    heard last if all are stale.
    """

    def __init__(self, endpoint: Endpoint, *, remote_timeout_s: float = 10.0, **kwargs: Any) -> None:
        super().__init__(endpoint, **kwargs)
        self._remote_timeout_s = remote_timeout_s
        self._remotes: dict[Address, float] = {}
        self._last_remote: Address | None = None
        self._loop = asyncio.get_running_loop()
        self._next_prune = 0.0

    async def _open(self) -> None:
        try:
            family, sockaddr = await _resolve(self.endpoint.host, self.endpoint.port)
            self._open_socket(family, bind=sockaddr)
        except OSError as exc:
            raise ConnectionError(f"{self.endpoint}: cannot bind: {exc}") from exc

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        if addr != self._last_remote:
            if addr not in self._remotes:
                _log.info("%s: new remote %s", self.endpoint, addr)
            self._last_remote = addr
        now = self._loop.time()
        self._remotes[addr] = now
        # junk from many source ports: forget stale remotes, at most once a second (one port shared
        # by 91 PX4 instances has 91 live remotes: pruning per datagram would cost O(remotes) each)
        if len(self._remotes) > _MAX_REMOTES and now >= self._next_prune:
            self._next_prune = now + 1.0
            self._remotes = {a: t for a, t in self._remotes.items() if now - t <= self._remote_timeout_s}
        self._feed(data, addr)

    @property
    def remotes(self) -> tuple[Address, ...]:
        """Remotes heard within the remote timeout, most recent last."""
        now = self._loop.time()
        live = [(t, a) for a, t in self._remotes.items() if now - t <= self._remote_timeout_s]
        return tuple(a for _, a in sorted(live))

    def send(self, data: bytes, addr: Address | None = None) -> bool:
        self._check_open()
        if addr is not None:
            return self._sendto(data, addr)
        targets = self.remotes or ((self._last_remote,) if self._last_remote is not None else ())
        if not targets:
            return self._drop_tx()
        ok = True
        for target in targets:
            ok = self._sendto(data, target) and ok
        return ok


class UdpOutTransport(_UdpTransportBase):
    """UDP socket connected to a fixed remote; ``addr`` in ``send`` is ignored."""

    async def _open(self) -> None:
        try:
            family, sockaddr = await _resolve(self.endpoint.host, self.endpoint.port)
            self._open_socket(family, connect=sockaddr)
        except OSError as exc:
            raise ConnectionError(f"{self.endpoint}: cannot open: {exc}") from exc

    def send(self, data: bytes, addr: Address | None = None) -> bool:
        self._check_open()
        return self._sendto(data, None)


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, owner: TcpTransport) -> None:
        self._owner = owner

    def data_received(self, data: bytes) -> None:
        self._owner._feed(data, None)

    def eof_received(self) -> bool:
        self._owner._mark_closed("EOF from peer")
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        self._owner._mark_closed(f"connection lost ({exc!r})" if exc else "connection closed")


class TcpTransport(Transport):
    """TCP client (``tcpout``)."""

    def __init__(self, endpoint: Endpoint, **kwargs: Any) -> None:
        super().__init__(endpoint, **kwargs)
        self._stransport: asyncio.Transport | None = None

    async def _open(self, connect_timeout_s: float) -> None:
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(connect_timeout_s):
                tr, _ = await loop.create_connection(
                    lambda: _StreamProtocol(self), self.endpoint.host, self.endpoint.port
                )
        except TimeoutError as exc:
            raise ConnectionError(f"{self.endpoint}: connect timed out after {connect_timeout_s} s") from exc
        except OSError as exc:
            raise ConnectionError(f"{self.endpoint}: cannot connect: {exc}") from exc
        self._stransport = tr

    @property
    def local_address(self) -> Address | None:
        if self._stransport is None:
            return None
        sockname: Address | None = self._stransport.get_extra_info("sockname")
        return sockname

    def send(self, data: bytes, addr: Address | None = None) -> bool:
        self._check_open()
        tr = self._stransport
        if tr is None or tr.is_closing():
            raise TransportClosed(self._close_reason)
        if tr.get_write_buffer_size() > self._tx_buffer_limit:
            return self._drop_tx()
        tr.write(data)
        self._count_tx(len(data))
        return True

    async def aclose(self) -> None:
        if self._stransport is not None:
            self._stransport.close()
        self._mark_closed("closed")


async def open_transport(
    endpoint: Endpoint | str,
    *,
    rx_queue_size: int = 4096,
    connect_timeout_s: float = 5.0,
    serial_thread: bool | None = None,
) -> Transport:
    """Open the transport for a URL or :class:`Endpoint`; raises ``ConnectionError`` on failure."""
    ep = parse_url(endpoint) if isinstance(endpoint, str) else endpoint
    transport: Transport
    if ep.scheme == "udpin":
        udpin = UdpInTransport(ep, rx_queue_size=rx_queue_size)
        await udpin._open()
        transport = udpin
    elif ep.scheme == "udpout":
        udpout = UdpOutTransport(ep, rx_queue_size=rx_queue_size)
        await udpout._open()
        transport = udpout
    elif ep.scheme == "tcpout":
        tcp = TcpTransport(ep, rx_queue_size=rx_queue_size)
        await tcp._open(connect_timeout_s)
        transport = tcp
    else:
        from swarmgcs.mavlink.serial_transport import SerialTransport

        ser = SerialTransport(ep, rx_queue_size=rx_queue_size, use_thread=serial_thread)
        ser._open()
        transport = ser
    return transport
