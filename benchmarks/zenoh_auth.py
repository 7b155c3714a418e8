"""What authenticated Zenoh costs on loopback: link set-up time and put -> subscriber latency for
plain TCP, mutual TLS, and mutual TLS + user/password; and the ground station's per-sample cost of
the ``sender`` check (swarmgcs/bus.py ``Latest.on_sample``).

    python benchmarks/zenoh_auth.py [--samples 2000] [--rate-hz 200]

Two sessions in one process (listener publishes, the other subscribes with a callback that stamps
arrival); certificates are made in a temporary folder (tests/conftest.py ``make_pki``, needs the
``cryptography`` package of the test extra). Prints one line per configuration.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import struct
import sys
import tempfile
import threading
import time
import timeit
from pathlib import Path
from typing import Any

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from swarmgcs import schema
from swarmgcs.bus import Latest, zenoh_config
from swarmgcs.config import Zenoh


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _measure(scheme: str, pub_sec: Zenoh | None, sub_sec: Zenoh | None, n: int, rate_hz: float) -> str:
    ep = f"{scheme}/127.0.0.1:{_port()}"
    pub_s = zenoh.open(zenoh_config([ep], [], security=pub_sec))
    t0 = time.perf_counter()
    sub_s = zenoh.open(zenoh_config([], [ep], security=sub_sec))
    deadline = time.monotonic() + 10.0
    while not pub_s.info.peers_zid():
        if time.monotonic() > deadline:
            raise SystemExit(f"{scheme}: no link")
        time.sleep(0.001)
    setup_ms = (time.perf_counter() - t0) * 1e3
    lat: list[float] = []
    done = threading.Event()

    def on(sample: Any) -> None:
        (t_sent,) = struct.unpack("<d", sample.payload.to_bytes()[:8])
        lat.append(time.perf_counter() - t_sent)
        if len(lat) >= n:
            done.set()

    sub = sub_s.declare_subscriber("bench/auth", on)
    pub = pub_s.declare_publisher("bench/auth")
    pad = b"x" * 200  # about a TargetTruth's JSON size
    while not lat:  # until the subscription has reached the publisher
        pub.put(struct.pack("<d", time.perf_counter()) + pad)
        time.sleep(0.01)
    lat.clear()
    period = 1.0 / rate_hz
    nxt = time.perf_counter()
    for _ in range(n):
        pub.put(struct.pack("<d", time.perf_counter()) + pad)
        nxt += period
        time.sleep(max(0.0, nxt - time.perf_counter()))
    done.wait(10.0)
    sub.undeclare()
    sub_s.close()
    pub_s.close()
    ms = sorted(x * 1e3 for x in lat)
    p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
    return (f"link set-up {setup_ms:7.1f} ms   latency p50 {statistics.median(ms):.3f} ms  p99 {p99:.3f} ms  "
            f"({len(ms)} samples at {rate_hz:g} Hz)")


def _sender_check_us() -> tuple[float, float]:
    payload = schema.encode(schema.TargetTruth(t_s=1.0, sender="sitl_stub", pos_enu_m=(1.0, 2.0, 3.0),
                                               vel_enu_m_s=(0.0, 0.0, 0.0), acc_enu_m_s2=(0.0, 0.0, 0.0)))

    class _S:
        class payload:
            @staticmethod
            def to_bytes() -> bytes:
                return payload

    out = []
    for allow in (None, frozenset({"sitl_stub"}).__contains__):
        box: Latest[schema.TargetTruth] = Latest("k", schema.TargetTruth, allow=allow)
        n = 20000
        out.append(timeit.timeit(lambda b=box: b.on_sample(_S), number=n) / n * 1e6)
    return out[0], out[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--rate-hz", type=float, default=200.0)
    a = ap.parse_args()
    from conftest import make_pki

    with tempfile.TemporaryDirectory() as d:
        p = make_pki(Path(d) / "pki", ("sitl", "gcs"))
        users = Path(d) / "users.txt"
        users.write_text("gcs:bench-secret\n")

        def tls(name: str, **kw: Any) -> Zenoh:
            return Zenoh.model_validate({"tls": {"root_ca": str(p.ca), "cert": str(p.cert(name)),
                                                 "key": str(p.key(name))}, **kw})

        cases = [
            ("tcp", "tcp", None, None),
            ("mutual TLS", "tls", tls("sitl"), tls("gcs")),
            ("mutual TLS + user/password", "tls", tls("sitl", users_file=str(users)),
             tls("gcs", user="gcs", password="bench-secret")),
        ]
        for label, scheme, ps, ss in cases:
            print(f"{label:28s} {_measure(scheme, ps, ss, a.samples, a.rate_hz)}", flush=True)
    plain, checked = _sender_check_us()
    print(f"Latest.on_sample: {plain:.2f} us without a sender check, {checked:.2f} us with one")


if __name__ == "__main__":
    main()
