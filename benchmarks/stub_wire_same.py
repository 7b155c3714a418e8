"""Are the stub's datagrams the same bytes in two source trees? (a telemetry change that must not change the wire)

Flies N vehicles in process in each tree (``_fly`` of tests/test_stub_wire.py: one vehicle armed and
climbing, one never ready, the rest on the ground; sockets replaced by sinks) for TICKS world ticks,
one frame per datagram and ``--coalesce-datagrams``, and compares every link's datagrams. The other
tree is run with ``PYTHONPATH`` set to it (e.g. ``git archive <commit> | tar -x -C /tmp/old``).

    python benchmarks/stub_wire_same.py --against /tmp/old --n 6 40 --ticks 600
"""

from __future__ import annotations

import argparse
import hashlib
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

_CHILD = """
import pickle, sys
import pytest
sys.path.insert(0, ".")
from tests import test_stub_wire as t
mp = pytest.MonkeyPatch()
out = {mode: t._fly(mode, mp, n=int(sys.argv[2]), ticks=int(sys.argv[3])) for mode in ("single", "coalesce")}
mp.undo()
with open(sys.argv[1], "wb") as f:
    pickle.dump(out, f)
"""


def _datagrams(tree: Path, n: int, ticks: int, out: Path) -> dict[str, list[list[bytes]]]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    subprocess.run([sys.executable, "-c", _CHILD, str(out), str(n), str(ticks)], cwd=tree, env=env, check=True,
                   timeout=600)
    with open(out, "rb") as f:
        got: dict[str, list[list[bytes]]] = pickle.load(f)
    return got


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--against", type=Path, required=True, help="the other source tree")
    p.add_argument("--n", type=int, nargs="+", default=[6, 40])
    p.add_argument("--ticks", type=int, default=600)
    args = p.parse_args()
    here = Path(__file__).resolve().parent.parent
    same_all = True
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.n:
            a = _datagrams(here, n, args.ticks, Path(tmp) / "a.pkl")
            b = _datagrams(args.against.resolve(), n, args.ticks, Path(tmp) / "b.pkl")
            for mode in a:
                same = a[mode] == b[mode]
                same_all &= same
                count = sum(len(x) for x in a[mode])
                digest = hashlib.sha256(b"".join(d for link in a[mode] for d in link)).hexdigest()[:16]
                print(f"N={n:3d} {mode:8s}: {count} datagrams, sha256 {digest}: "
                      f"{'the same' if same else 'DIFFERENT'} in {args.against}")
    sys.exit(0 if same_all else 1)


if __name__ == "__main__":
    main()
