"""Mission-file fuzzing: ``swarmgcs check`` and ``start`` on a mutation corpus never crash or hang.

The corpus (tests/data/missions_fuzz, written by tests/data/make_mission_corpus.py from every
bundled mission) labels each file by construction: ``bad`` must exit 2 with one clear message,
``ok`` must exit 0, ``any`` either. Every file is checked in one child process (in-process
``main()``, each file bounded by a 20 s alarm); a sample also as its own ``swarmgcs check`` /
``swarmgcs start`` process; a few ``ok`` files are flown on the bundled simulator with
``--duration 5`` and must end with every vehicle on the ground, disarmed.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
from conftest import free_port_offset
from gcs_e2e_util import SWARMGCS, dump_toml, finish_run, gcs_with_truth, stub_ports, wait_ports_free

DATA = Path(__file__).parent / "data"
CORPUS = DATA / "missions_fuzz"
INDEX: dict[str, dict[str, str]] = json.loads((CORPUS / "INDEX.json").read_text())
EXPECT = {"ok": (0,), "bad": (2,), "any": (0, 2)}
HANG_S = 20  # no file may take longer than this to check

# One child checks every file in-process: main() per file, stdout/stderr captured, an alarm per
# file; it prints one JSON line per file: the exit status, or the exception that escaped.
_BATCH = r"""
import contextlib, io, json, signal, sys, traceback
from swarmgcs.cli import main

class Hang(BaseException):
    pass

def on_alarm(signum, frame):
    raise Hang()

signal.signal(signal.SIGALRM, on_alarm)
for path in sys.argv[2:]:
    out, err = io.StringIO(), io.StringIO()
    res = {"file": path}
    signal.alarm(int(sys.argv[1]))
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main(["check", path])
    except SystemExit as e:
        res["code"] = e.code
    except Hang:
        res["hang"] = True
    except BaseException:
        res["traceback"] = traceback.format_exc()[-2000:]
    finally:
        signal.alarm(0)
    res["stderr"] = err.getvalue()[-2000:]
    print(json.dumps(res), flush=True)
"""


def test_corpus_is_large_and_matches_its_generator(tmp_path: Path) -> None:
    """≥ 200 files; the committed corpus is what the script writes (it is reproducible)."""
    assert len(INDEX) >= 200
    assert sum(1 for v in INDEX.values() if v["expect"] == "bad") >= 150
    assert sum(1 for v in INDEX.values() if v["expect"] == "ok") >= 30
    spec = importlib.util.spec_from_file_location("make_mission_corpus", DATA / "make_mission_corpus.py")
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    gen.main(tmp_path / "c")
    fresh = sorted(p.name for p in (tmp_path / "c").iterdir())
    assert fresh == sorted(p.name for p in CORPUS.iterdir())
    for name in fresh:
        assert (tmp_path / "c" / name).read_bytes() == (CORPUS / name).read_bytes(), name


def test_check_every_file_exit_code_no_traceback_no_hang() -> None:
    files = [str(CORPUS / name) for name in INDEX]
    r = subprocess.run([sys.executable, "-c", _BATCH, str(HANG_S), *files], capture_output=True, text=True,
                       timeout=HANG_S * 10 + 2 * len(files), check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    results = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(results) == len(files)
    wrong: list[str] = []
    for res in results:
        name = Path(res["file"]).name
        meta = INDEX[name]
        what = f"{name} ({meta['mutation']}, expect {meta['expect']})"
        if res.get("hang"):
            wrong.append(f"{what}: no answer within {HANG_S} s")
        elif "traceback" in res:
            wrong.append(f"{what}: exception escaped:\n{res['traceback']}")
        elif res["code"] not in EXPECT[meta["expect"]]:
            wrong.append(f"{what}: exit {res['code']}: {res['stderr'][:300]}")
        elif res["code"] == 2:
            # one clear message per problem, naming the file, never a traceback
            err = res["stderr"]
            assert "Traceback" not in err and err.startswith("swarmgcs: error: "), what
            assert res["file"] in err or "--duration" in err, (what, err)
            assert len(err.splitlines()) <= 11, (what, err)
    assert not wrong, "\n".join(wrong)


def _sample(label: str, k: int) -> list[str]:
    names = [n for n, v in INDEX.items() if v["expect"] == label]
    return names[:: max(1, len(names) // k)][:k]


SAMPLE = _sample("bad", 2) + _sample("ok", 1) + _sample("any", 1) + ["hostile_06.toml"]  # 5000 nested [


@pytest.mark.parametrize("name", SAMPLE)
def test_check_subprocess_sample(name: str) -> None:
    """The real command, its own process: bounded, exit code as labelled, no traceback."""
    r = subprocess.run([*SWARMGCS, "check", str(CORPUS / name)], capture_output=True, text=True, timeout=HANG_S,
                       check=False)
    assert r.returncode in EXPECT[INDEX[name]["expect"]], (name, INDEX[name], r.stderr)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr


@pytest.mark.parametrize("name", _sample("bad", 3))
def test_start_refuses_bad_files_before_flying(name: str, tmp_path: Path) -> None:
    r = subprocess.run([*SWARMGCS, "start", str(CORPUS / name), "--duration", "5", "--no-live",
                        "--runs-dir", str(tmp_path / "runs")], capture_output=True, text=True, timeout=HANG_S,
                       check=False)
    assert r.returncode == 2, (name, INDEX[name], r.stderr[-2000:])
    assert "Traceback" not in r.stderr and r.stderr.startswith("swarmgcs: error: "), r.stderr
    assert not (tmp_path / "runs").exists()  # no run folder, no simulator


def test_huge_file_refused_unread(tmp_path: Path) -> None:
    """A multi-MB mission file (not committed): one line, exit 2, for check and start."""
    big = tmp_path / "big.toml"
    with big.open("w") as fh:
        fh.write((CORPUS.parent.parent.parent / "config" / "missions" / "quickstart.toml").read_text())
        fh.write("# " + "x" * (8 << 20) + "\n")
    for cmd in (["check"], ["start", "--runs-dir", str(tmp_path / "runs")]):
        r = subprocess.run([*SWARMGCS, cmd[0], str(big), *cmd[1:]], capture_output=True, text=True, timeout=HANG_S,
                           check=False)
        assert r.returncode == 2 and "larger than 1024 KiB" in r.stderr and "Traceback" not in r.stderr, r.stderr


# ------------------------------------------------------------------------- valid files fly safely
FLY = ["quickstart_14.toml", "compare_flower3_13.toml", "sensing_flower3_14.toml"]


def _landed_and_disarmed(latest: dict[int, Any], n: int) -> bool:
    return len(latest) == n and all(v.on_ground and not v.armed for v in latest.values())


@pytest.mark.parametrize("name", FLY)
def test_valid_file_flies_and_lands(name: str, tmp_path: Path) -> None:
    """An ``ok`` corpus file (its own speed factor, α, seed, altitude) flown with --duration 5 on the
    bundled simulator (own port offset): exit 0 or 1 (captured or not in 5 s), no traceback, and
    the simulator's truth shows every vehicle on the ground and disarmed at the end."""
    _flies_and_lands(name, tmp_path)


def _table(name: str, key: str) -> bool:
    return key in tomllib.loads((CORPUS / name).read_text())


OK = sorted(k for k, v in INDEX.items() if v["expect"] == "ok")
# the files `start` flies on the bundled simulator; the others name real vehicles ([[vehicles]],
# e.g. px4_sitl: not flown here) or none at all (offline `swarmgcs sim` missions)
FLY_ALL = [k for k in OK if k not in FLY and _table(k, "sitl")]
OFFLINE = [k for k in OK if not _table(k, "sitl") and not _table(k, "vehicles")]


@pytest.mark.parametrize("name", OFFLINE)
def test_start_refuses_an_offline_mission_it_has_nothing_to_fly_with(name: str, tmp_path: Path) -> None:
    """An ``ok`` file with neither [sitl] nor [[vehicles]] (a `swarmgcs sim` mission): `start`
    says there is nothing to fly, exit 2, no traceback, no run folder, no simulator."""
    r = subprocess.run([*SWARMGCS, "start", str(CORPUS / name), "--duration", "5", "--no-live",
                        "--runs-dir", str(tmp_path / "runs")], capture_output=True, text=True, timeout=HANG_S,
                       check=False)  # fmt: skip
    assert r.returncode == 2 and "nothing to fly" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and r.stderr.startswith("swarmgcs: error: "), r.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.soak
@pytest.mark.parametrize("name", FLY_ALL)
def test_every_valid_file_flies_and_lands(name: str, tmp_path: Path) -> None:
    """Every other ``ok`` corpus file, as :func:`test_valid_file_flies_and_lands` (opt-in: ~20 s each)."""
    _flies_and_lands(name, tmp_path)


def _flies_and_lands(name: str, tmp_path: Path) -> None:
    assert INDEX[name]["expect"] == "ok"
    data = tomllib.loads((CORPUS / name).read_text())
    n = int(data["fleet"]["count"])
    offset = free_port_offset(n)
    # its own port offset, and GPS fix 2 s after boot ([sitl] ready_delay_s) instead of PX4 SITL's 11 s
    data["sitl"] = {**data["sitl"], "port_offset": offset, "ready_delay_s": 2.0}
    path = tmp_path / name
    path.write_text(dump_toml(data))
    if not wait_ports_free(stub_ports(offset, n), 60.0):
        pytest.fail(f"UDP ports of offset {offset} busy")
    with gcs_with_truth(path, tmp_path, "--duration", "5") as (ch, rec):
        r = finish_run(ch, tmp_path, 240.0)
        landed = _landed_and_disarmed(rec.latest(), n)
    err = "\n".join(r.stderr)
    assert "Traceback" not in err, err[-3000:]
    assert r.code in (0, 1), (r.code, err[-3000:])
    assert landed, f"not every vehicle on the ground and disarmed: {rec.latest()}\n{err[-2000:]}"
    assert r.summary["vehicles_failed"] == 0 and r.summary["vehicles_lost"] == 0, r.summary
    # the simulator's own samples are never taken for hostile ones (future / out-of-order stamps)
    assert r.summary["zenoh_rejected"] == 0, r.summary["zenoh_rejected_by_reason"]
