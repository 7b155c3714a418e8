"""Hosts in network namespaces for the multi-host tests (tests/test_multihost.py, issue 18).

One namespace, the *ground side*, holds the Zenoh router, the simulator (which also stands for each
vehicle's autopilot link) and a relay; each agent gets a namespace of its own, linked to the ground
side by one veth pair on a /24 of its own (``10.77.<k>.1`` ground side, ``10.77.<k>.2`` agent side,
k = agent index + 1). The ground side does not forward packets (a new namespace starts with
``ip_forward = 0``), so the agents cannot reach each other: everything they share goes through the
router, as on a field network with a router on the ground-station laptop.

- :class:`Network` creates the namespaces and veth pairs and deletes them on the way out, also
  when the test fails; namespaces left by a dead test process are deleted on the next start.
  Nothing outside the namespaces it creates is touched (no address, route or interface of the
  host's own namespace).
- ``python tests/netns_util.py router ENDPOINT...``: a Zenoh session in ``router`` mode (the same
  runtime as ``zenohd``, which this machine does not have), listening on ENDPOINTs until its stdin
  closes or it is killed.
- ``python tests/netns_util.py relay --link NAME=LISTEN=TARGET ...``: a userspace TCP relay, one
  listener per link, because this kernel has no netem. Per link: a one-way delay (each direction),
  a loss rate and an outage switch, changed at run time by commands on stdin (:class:`RelayProc`).

What the relay emulates on a TCP link, and what it does not:

- *delay*: every byte is forwarded ``delay_ms`` after it was read (each direction; the round trip
  is twice that), in order.
- *loss*: TCP never shows a lost segment to the application, it retransmits it and holds
  everything behind it until the retransmission arrives. The relay does that: each 1448-byte
  segment of what it reads is "lost" with probability ``loss_pct`` / 100, and then the data is
  released only after ``rto_ms`` more (200 ms: Linux's minimum retransmission timeout; a lost
  segment followed by others may be recovered sooner by fast retransmit, so this errs on the slow
  side), with everything read after it queued behind it. Zenoh sees bursts of delay, never a gap
  in the byte stream. Not emulated: congestion-window reduction after a loss, bandwidth limits,
  reordering, corruption, and loss of the MAVLink datagrams (the autopilot link is not relayed).
- *outage* (``down``): nothing is forwarded in either direction and new connections are accepted
  but not served, as when a radio link drops and TCP keeps retransmitting; ``up`` delivers what
  was held. If an outage outlasts Zenoh's lease (10 s), Zenoh itself closes the session.
- a *router restart* is a real one (the router process is killed): the relay's upstream
  connections are refused or reset, and the relay closes the agent's side, as the router's host
  would.

Every wait here is bounded; the processes are started and stopped by the test that owns them.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

NS_PREFIX = "swgmh"  # every namespace this module creates: swgmh<pid>g (ground side), swgmh<pid>a<k>
SUBNET = "10.77"  # private addresses only, inside the namespaces
_IP_TIMEOUT_S = 15.0
SEGMENT_BYTES = 1448  # the TCP payload per segment on a 1500-byte MTU with timestamps


# ------------------------------------------------------------------------------ availability
def netns_unavailable() -> str | None:
    """Why the multi-host tests cannot run here (a skip reason), or None."""
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root (ip netns add, veth pairs)"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"{NS_PREFIX}{os.getpid()}p"
    try:
        _ip("netns", "add", probe)
    except (subprocess.SubprocessError, OSError) as err:
        return f"`ip netns add` does not work here: {_why(err)}"
    try:
        _ip("link", "add", "swgprobe0", "type", "veth", "peer", "name", "swgprobe1", ns=probe)
    except (subprocess.SubprocessError, OSError) as err:
        return f"cannot create a veth pair in a namespace: {_why(err)}"
    finally:
        with contextlib.suppress(subprocess.SubprocessError, OSError):
            _ip("netns", "del", probe)
    return None


def _why(err: BaseException) -> str:
    if isinstance(err, subprocess.CalledProcessError):
        return (err.stderr or "").strip() or f"exit {err.returncode}"
    return str(err)


def _ip(*args: str, ns: str | None = None) -> str:
    argv = ["ip", *(["-n", ns] if ns else []), *args]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=_IP_TIMEOUT_S, check=True)
    return r.stdout


def our_namespaces() -> list[str]:
    """The namespaces on this machine whose name this module gives (any test process's)."""
    try:
        out = _ip("netns", "list")
    except (subprocess.SubprocessError, OSError):
        return []
    names = [line.split()[0] for line in out.splitlines() if line.strip()]
    return [n for n in names if re.fullmatch(rf"{NS_PREFIX}\d+[gap]\d*", n)]


def delete_namespace(ns: str) -> None:
    """Kill what still runs in ``ns`` (processes this module's user started there), then delete it."""
    with contextlib.suppress(subprocess.SubprocessError, OSError):
        for pid in _ip("netns", "pids", ns).split():
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)
    with contextlib.suppress(subprocess.SubprocessError, OSError):
        _ip("netns", "del", ns)


def remove_stale_namespaces() -> list[str]:
    """Delete the namespaces left by test processes that are gone (a killed run); returns them."""
    gone = []
    for ns in our_namespaces():
        m = re.fullmatch(rf"{NS_PREFIX}(\d+)[gap]\d*", ns)
        assert m is not None
        pid = int(m.group(1))
        try:
            os.kill(pid, 0)
            continue  # its test process is alive: not ours to delete
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        delete_namespace(ns)
        gone.append(ns)
    return gone


# ------------------------------------------------------------------------------ the network
@dataclass(frozen=True)
class Site:
    """One agent's host: its namespace, its address, and the ground side's address on its link."""

    index: int
    ns: str
    addr: str
    ground_addr: str


@dataclass
class Network:
    """The ground-side namespace and ``n_agents`` agent namespaces, each on its own veth link."""

    n_agents: int
    tag: str = field(default_factory=lambda: f"{NS_PREFIX}{os.getpid()}")
    ground: str = ""
    sites: list[Site] = field(default_factory=list)
    _made: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not 1 <= self.n_agents <= 200:
            raise ValueError(f"n_agents must be 1..200, got {self.n_agents}")
        self.ground = f"{self.tag}g"
        pid = self.tag[len(NS_PREFIX):]
        self.sites = [Site(k, f"{self.tag}a{k}", f"{SUBNET}.{k + 1}.2", f"{SUBNET}.{k + 1}.1")
                      for k in range(self.n_agents)]
        self._veth = [(f"sw{pid}g{k}", f"sw{pid}a{k}") for k in range(self.n_agents)]
        if any(len(a) > 15 or len(b) > 15 for a, b in self._veth):  # IFNAMSIZ
            raise ValueError(f"interface names too long for pid {pid}")

    def __enter__(self) -> Network:
        remove_stale_namespaces()
        try:
            self._create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def _create(self) -> None:
        for ns in (self.ground, *(s.ns for s in self.sites)):
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("link", "set", "lo", "up", ns=ns)
        for site, (g_if, a_if) in zip(self.sites, self._veth, strict=True):
            # both ends are created inside the ground namespace, then one is moved: the host's own
            # namespace never sees either
            _ip("link", "add", g_if, "type", "veth", "peer", "name", a_if, ns=self.ground)
            _ip("link", "set", a_if, "netns", site.ns, ns=self.ground)
            _ip("addr", "add", f"{site.ground_addr}/24", "dev", g_if, ns=self.ground)
            _ip("link", "set", g_if, "up", ns=self.ground)
            _ip("addr", "add", f"{site.addr}/24", "dev", a_if, ns=site.ns)
            _ip("link", "set", a_if, "up", ns=site.ns)

    def close(self) -> None:
        """Delete every namespace made (their veth ends go with them); safe to call twice."""
        for ns in reversed(self._made):
            delete_namespace(ns)
        self._made.clear()

    @staticmethod
    def exec_argv(ns: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside namespace ``ns``."""
        return ["ip", "netns", "exec", ns, *argv]


# --------------------------------------------------------------------------------- the relay
@dataclass
class LinkConf:
    name: str
    listen: str  # "HOST:PORT" or "unix:/path"
    target: str  # "HOST:PORT"
    delay_s: float = 0.0
    loss: float = 0.0  # per segment, 0..1
    up: asyncio.Event = field(default_factory=asyncio.Event)
    stats: dict[str, int] = field(default_factory=lambda: {
        "connections": 0, "refused": 0, "bytes": 0, "segments": 0, "lost_segments": 0, "held_by_outage": 0})


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


class _Relay:
    def __init__(self, links: list[LinkConf], rto_s: float, seed: int) -> None:
        self.links = {ln.name: ln for ln in links}
        self.rto_s = rto_s
        self.rng = random.Random(seed)
        self.conns: set[asyncio.Task[None]] = set()

    async def _pipe(self, ln: LinkConf, src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        """One direction: delay, emulated retransmission of lost segments, the outage gate; in order."""
        loop = asyncio.get_running_loop()
        q: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue()

        async def reader() -> None:
            last = 0.0
            try:
                while data := await src.read(65536):
                    segs = -(-len(data) // SEGMENT_BYTES)
                    lost = sum(self.rng.random() < ln.loss for _ in range(segs)) if ln.loss > 0 else 0
                    ln.stats["bytes"] += len(data)
                    ln.stats["segments"] += segs
                    ln.stats["lost_segments"] += lost
                    t = loop.time() + ln.delay_s + (self.rto_s if lost else 0.0)
                    last = max(t, last)  # TCP delivers in order: behind a retransmission, everything waits
                    q.put_nowait((last, data))
            except (ConnectionError, OSError):
                pass
            finally:
                q.put_nowait(None)

        rt = asyncio.create_task(reader())
        try:
            while (item := await q.get()) is not None:
                t, data = item
                if (wait := t - loop.time()) > 0:
                    await asyncio.sleep(wait)
                if not ln.up.is_set():
                    ln.stats["held_by_outage"] += 1
                    await ln.up.wait()
                dst.write(data)
                await dst.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            rt.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await rt
            dst.close()

    async def _serve(self, ln: LinkConf, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self.conns.add(task)
        ln.stats["connections"] += 1
        try:
            await ln.up.wait()  # an outage: the connection hangs, as a SYN would be retransmitted
            host, port = _hostport(ln.target)
            try:
                async with asyncio.timeout(5.0):
                    ur, uw = await asyncio.open_connection(host, port)
            except (OSError, TimeoutError):
                ln.stats["refused"] += 1  # the router is down: the agent's connection is reset too
                return
            a = asyncio.create_task(self._pipe(ln, r, uw))
            b = asyncio.create_task(self._pipe(ln, ur, w))
            await asyncio.wait({a, b}, return_when=asyncio.FIRST_COMPLETED)
            for t in (a, b):  # one side closed: close the other (FIN/RST passed on)
                t.cancel()
            for t in (a, b):
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            uw.close()
        finally:
            w.close()
            self.conns.discard(task)

    async def run(self) -> None:
        servers = []
        for ln in self.links.values():
            ln.up.set()

            def handler(r: asyncio.StreamReader, w: asyncio.StreamWriter, ln: LinkConf = ln) -> Any:
                return self._serve(ln, r, w)

            if ln.listen.startswith("unix:"):
                path = ln.listen[5:]
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(path)
                servers.append(await asyncio.start_unix_server(handler, path))
            else:
                host, port = _hostport(ln.listen)
                servers.append(await asyncio.start_server(handler, host, port, reuse_address=True))
        print("relay ready", flush=True)
        loop = asyncio.get_running_loop()
        stdin = asyncio.StreamReader()
        await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(stdin), sys.stdin)
        while line := (await stdin.readline()).decode().strip():
            print(self.command(line), flush=True)
        for s in servers:
            s.close()

    def command(self, line: str) -> str:
        """``down NAME|*``, ``up NAME|*``, ``set NAME|* delay_ms=X loss_pct=Y``, ``stats``: one reply line."""
        words = line.split()
        verb, which = words[0], (words[1] if len(words) > 1 else "*")
        if verb == "stats":
            return "stats " + json.dumps({n: ln.stats for n, ln in self.links.items()})
        chosen = list(self.links.values()) if which == "*" else [self.links[which]] if which in self.links else []
        if not chosen:
            return f"error: no link {which!r}"
        if verb == "down":
            for ln in chosen:
                ln.up.clear()
        elif verb == "up":
            for ln in chosen:
                ln.up.set()
        elif verb == "set":
            for kv in words[2:]:
                k, _, v = kv.partition("=")
                for ln in chosen:
                    if k == "delay_ms":
                        ln.delay_s = float(v) / 1000.0
                    elif k == "loss_pct":
                        ln.loss = float(v) / 100.0
                    else:
                        return f"error: unknown setting {k!r}"
        else:
            return f"error: unknown command {verb!r}"
        return f"ok {verb} {which}"


def _relay_main(argv: Sequence[str]) -> None:
    p = argparse.ArgumentParser(prog="netns_util.py relay")
    p.add_argument("--link", action="append", required=True, metavar="NAME=LISTEN=TARGET")
    p.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay, each direction")
    p.add_argument("--loss-pct", type=float, default=0.0, help="per 1448-byte segment")
    p.add_argument("--rto-ms", type=float, default=200.0, help="a lost segment's retransmission delay")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    links = []
    for spec in a.link:
        name, listen, target = spec.split("=")
        links.append(LinkConf(name, listen, target, a.delay_ms / 1000.0, a.loss_pct / 100.0))
    asyncio.run(_Relay(links, a.rto_ms / 1000.0, a.seed).run())


def _router_main(endpoints: Sequence[str]) -> None:
    import zenoh

    from swarmgcs.bus import zenoh_config

    with zenoh.open(zenoh_config(list(endpoints), [], mode="router")):
        print("router ready", flush=True)
        sys.stdin.read()  # until the test closes our stdin (or kills us)


# ---------------------------------------------------------------------- the test's handles
HERE = Path(__file__).resolve()


class Proc:
    """A helper process in a namespace, its stdout lines readable with a deadline."""

    def __init__(self, argv: Sequence[str], log: Path) -> None:
        self.argv = list(argv)
        self._log = log.open("ab")
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                     start_new_session=True)
        assert self.proc.stdout is not None
        os.set_blocking(self.proc.stdout.fileno(), False)
        self._buf = b""

    def line(self, timeout_s: float) -> str | None:
        """The next stdout line, None at the deadline or at exit."""
        import selectors

        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            while b"\n" not in self._buf:
                rem = deadline - time.monotonic()
                if rem <= 0 or not sel.select(rem):
                    return None
                chunk = self.proc.stdout.read()
                if not chunk:
                    return None
                self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode(errors="replace")

    def send(self, text: str, timeout_s: float = 10.0) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write((text + "\n").encode())
        self.proc.stdin.flush()
        reply = self.line(timeout_s)
        if reply is None or reply.startswith("error"):
            raise RuntimeError(f"{self.argv[:6]}: {text!r} -> {reply!r}")
        return reply

    def kill(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        """Close stdin (the router and the relay exit on it), then kill if still there after 5 s."""
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                assert self.proc.stdin is not None
                self.proc.stdin.close()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.kill()
        self._log.close()


def start_router(net: Network, endpoint: str, log: Path, timeout_s: float = 30.0) -> Proc:
    p = Proc(net.exec_argv(net.ground, [sys.executable, str(HERE), "router", endpoint]), log)
    if p.line(timeout_s) != "router ready":
        p.kill()
        raise RuntimeError(f"the router did not start in {timeout_s} s (log: {log})")
    return p


def start_relay(net: Network, links: Sequence[tuple[str, str, str]], log: Path, *, delay_ms: float = 0.0,
                loss_pct: float = 0.0, seed: int = 0, timeout_s: float = 30.0) -> Proc:
    argv = [sys.executable, str(HERE), "relay", "--delay-ms", str(delay_ms), "--loss-pct", str(loss_pct),
            "--seed", str(seed)]
    for name, listen, target in links:
        argv += ["--link", f"{name}={listen}={target}"]
    p = Proc(net.exec_argv(net.ground, argv), log)
    if p.line(timeout_s) != "relay ready":
        p.kill()
        raise RuntimeError(f"the relay did not start in {timeout_s} s (log: {log})")
    return p


def relay_stats(relay: Proc) -> dict[str, dict[str, int]]:
    reply = relay.send("stats")
    data: dict[str, dict[str, int]] = json.loads(reply.removeprefix("stats "))
    return data


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "relay":
        _relay_main(sys.argv[2:])
    elif len(sys.argv) >= 3 and sys.argv[1] == "router":
        _router_main(sys.argv[2:])
    else:
        sys.exit("usage: netns_util.py relay --link NAME=LISTEN=TARGET ... | router ENDPOINT...")
