"""MAVLink connection URLs spelled as MAVSDK spells them, parsed into an :class:`Endpoint`
(``udpin://``, ``udpout://``, ``tcpout://``, ``serial://``; the legacy ``udp://`` and ``tcp://`` too).
Every malformed URL is one ``ValueError`` that says what is wrong and shows the accepted forms."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Literal

__all__ = ["DEFAULT_SERIAL_BAUD", "Address", "Endpoint", "Scheme", "parse_url"]

Scheme = Literal["udpin", "udpout", "tcpout", "serial"]
Address = tuple[Any, ...]
"""A socket address as asyncio reports it (``(host, port)`` or the IPv6 4-tuple)."""

DEFAULT_SERIAL_BAUD: Final = 57600
_ALIASES: Final[dict[str, Scheme]] = {
    "udpin": "udpin",
    "udp": "udpin",  # MAVSDK's legacy spelling of udpin
    "udpout": "udpout",
    "tcpout": "tcpout",
    "tcp": "tcpout",  # MAVSDK's legacy spelling of tcpout
    "serial": "serial",
}
_EXAMPLES: Final = (
    "udpin://0.0.0.0:14540, udpout://127.0.0.1:14580, tcpout://127.0.0.1:5760, serial:///dev/ttyACM0:921600"
)


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed connection URL."""

    scheme: Scheme
    host: str = ""
    port: int = 0
    path: str = ""
    baudrate: int = 0

    @property
    def datagram(self) -> bool:
        """True when message boundaries are preserved (UDP)."""
        return self.scheme in ("udpin", "udpout")

    @property
    def url(self) -> str:
        if self.scheme == "serial":
            return f"serial://{self.path}:{self.baudrate}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"

    def __str__(self) -> str:
        return self.url


def _bad(url: str, reason: str) -> ValueError:
    return ValueError(f"bad MAVLink connection URL {url!r}: {reason} (examples: {_EXAMPLES})")


def _parse_port(url: str, text: str, *, allow_zero: bool) -> int:
    if not text.isdigit():
        raise _bad(url, f"port {text!r} is not a number")
    port = int(text)
    low = 0 if allow_zero else 1
    if not low <= port <= 65535:
        raise _bad(url, f"port {port} out of range {low}..65535")
    return port


def parse_url(url: str) -> Endpoint:
    """Parse a MAVSDK-style connection URL; raises ``ValueError`` that says what is wrong."""
    if not isinstance(url, str):
        raise TypeError(f"connection URL must be a str, got {type(url).__name__}")
    text = url.strip()
    if "://" not in text:
        raise _bad(url, "missing '<scheme>://'")
    raw_scheme, rest = text.split("://", 1)
    scheme = _ALIASES.get(raw_scheme.lower())
    if scheme is None:
        raise _bad(url, f"unknown scheme {raw_scheme!r}; use udpin, udpout, tcpout or serial")
    if scheme == "serial":
        return _parse_serial(url, rest)
    if not rest:
        raise _bad(url, "missing host:port")
    if rest.startswith("["):
        close = rest.find("]")
        if close < 0:
            raise _bad(url, "unterminated '[' in IPv6 address")
        host, tail = rest[1:close], rest[close + 1 :]
        if not tail.startswith(":"):
            raise _bad(url, "missing ':port' after IPv6 address")
        port_text = tail[1:]
    else:
        if ":" not in rest:
            raise _bad(url, "missing ':port'")
        host, port_text = rest.rsplit(":", 1)
        if ":" in host:
            raise _bad(url, "IPv6 addresses must be written in brackets, e.g. udpin://[::]:14540")
    if "/" in port_text or "?" in port_text:
        raise _bad(url, f"unexpected path or query after the port: {port_text!r}")
    port = _parse_port(url, port_text, allow_zero=scheme == "udpin")
    if scheme == "udpin":
        host = host or "0.0.0.0"
    elif not host:
        raise _bad(url, f"{scheme} needs a host")
    if any(c.isspace() for c in host):
        raise _bad(url, f"host {host!r} contains whitespace")
    return Endpoint(scheme=scheme, host=host, port=port)


def _parse_serial(url: str, rest: str) -> Endpoint:
    if not rest:
        raise _bad(url, "missing serial device path")
    path, baud = rest, DEFAULT_SERIAL_BAUD
    head, sep, tail = rest.rpartition(":")
    if sep and "/" not in tail and "\\" not in tail:
        if not tail.isdigit():
            raise _bad(url, f"baud rate {tail!r} is not a number")
        path, baud = head, int(tail)
        if baud <= 0:
            raise _bad(url, f"baud rate must be positive, got {baud}")
    if not path:
        raise _bad(url, "missing serial device path")
    return Endpoint(scheme="serial", path=path, baudrate=baud)
