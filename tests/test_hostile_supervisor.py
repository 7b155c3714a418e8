"""The ground station never abandons its vehicles and always writes its verdict (issue 14).

Flights on the bundled simulator (sitl_stub, a child of the ground station as in ``swarmgcs
start``), judged on the simulator's own ground truth (Zenoh ``<prefix>/uav/<id>/truth``):

- **crash containment**: an exception is injected (monkeypatch, in-process) into each task of a
  flying ground station during the capture — the capture loop, the monitor, the UI, one vehicle's
  mission, the MAVLink receive path. Every vehicle is sent its safe command (land; hold where
  ``end_action = "hold"``), the console says one line and no traceback (the traceback is in
  gcs.log), summary.json names the task, the phase and the error, exit status 3;
- **recovery**: the simulator is stopped (SIGSTOP) for 3 s mid-capture: every vehicle is LOST,
  heard again, re-attached and landed (truth: on the ground, disarmed); the simulator SIGKILLed
  mid-capture: the console names its death, summary.json states it, exit status 3;
- **outputs that cannot kill a flight**: read-only runs folder, a file as ``--runs-dir``, a 1 MB
  tmpfs that fills up (root only), a mission name too long for a file name: one line each, the
  flight lands, the verdict on the console (and ``--json`` on stdout), exit status 3;
- **two SIGINTs within 1 s are one**: the landing still happens.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import HAVE_MOSQUITTO, free_port_offset, unique_prefix
from gcs_e2e_util import (
    SWARMGCS,
    TruthRecorder,
    bundled,
    finish_run,
    gcs_with_truth,
    stub_zenoh_from_ready,
    write_mission,
)

from swarmgcs import schema
from swarmgcs.config import load_mission
from swarmgcs.mission import VehicleMission
from swarmgcs.sitlproc import SitlProcess
from swarmgcs.supervisor import RunOptions, Supervisor, run_mission

pytestmark = [pytest.mark.e2e, pytest.mark.network]

SPEED = float(os.environ.get("SWARMGCS_E2E_SPEED", "2"))
ALTITUDE_M = 3.0
N = 2
# GPS fix / pre-arm OK 2 s after boot instead of PX4 SITL's 11 s ([sitl] ready_delay_s): what these
# flights test starts in the capture, and 9 sim seconds of waiting are 4.5 s of every flight at 2×
READY_DELAY_S = 2.0


def _mission(tmp_path: Path, name: str, n: int = N, **control: Any) -> Path:
    """The quickstart cut down to n vehicles, flown low, with a capture phase that outlasts the faults."""
    q = bundled("quickstart")
    fleet = {**q["fleet"], "count": n, "positions_enu_m": q["fleet"]["positions_enu_m"][:n]}
    ctl = {**q["control"], "altitude_m": ALTITUDE_M, "settle_hold_s": 30.0, "duration_s": 60.0, **control}
    if "settle_hold_s" not in control:  # the hold must be shorter than the capture phase (checked at load)
        ctl["settle_hold_s"] = min(30.0, ctl["duration_s"] / 2)
    m = {**q, "name": name, "fleet": fleet, "control": ctl,
         "sitl": {"airframe": "f450", "speed": SPEED, "port_offset": free_port_offset(n),
                  "ready_delay_s": READY_DELAY_S}}
    return write_mission(tmp_path / f"{name}.toml", m)


def load_toml(path: Path) -> dict[str, Any]:
    import tomllib

    return tomllib.loads(path.read_text())


def _landed_disarmed(latest: dict[int, schema.VehicleTruth], n: int = N) -> bool:
    return len(latest) == n and all(v.on_ground and not v.armed for v in latest.values())


# ------------------------------------------------------------------------- in-process flights
class InProcessFlight:
    """``run_mission`` in this process (so a fault can be injected), its simulator's truth recorded."""

    def __init__(self, path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        self.path = path
        self.runs = tmp_path / "runs"
        self.recs: list[TruthRecorder] = []
        orig_enter = SitlProcess.__aenter__
        recs = self.recs

        async def enter(sitl: SitlProcess) -> SitlProcess:
            out = await orig_enter(sitl)
            zp = stub_zenoh_from_ready(sitl.ready_line)
            assert zp is not None, sitl.ready_line
            recs.append(TruthRecorder(prefix=zp[1], connect=zp[0]).__enter__())
            return out

        monkeypatch.setattr(SitlProcess, "__aenter__", enter)

    def run(self, capsys: pytest.CaptureFixture[str]) -> tuple[int, dict[str, Any], Path, str, str]:
        try:
            code = run_mission(load_mission(self.path), RunOptions(mission_path=self.path, runs_dir=self.runs,
                                                                   live=False))
        finally:
            for r in self.recs:
                r.__exit__()
        out, err = capsys.readouterr()
        dirs = [d for d in self.runs.iterdir() if d.is_dir()]
        assert len(dirs) == 1, dirs
        return code, json.loads((dirs[0] / "summary.json").read_text()), dirs[0], out, err

    @property
    def truth(self) -> TruthRecorder:
        assert len(self.recs) == 1
        return self.recs[0]


def _capturing_for(sup: Supervisor, sim_s: float) -> bool:
    return sup.capture_started is not None and sup.sim_now() - sup.capture_started >= sim_s


def _inject_capture(mp: pytest.MonkeyPatch) -> None:
    orig = Supervisor._share_states

    def share(self: Supervisor, sim_t: float) -> None:
        if _capturing_for(self, 1.0):
            raise RuntimeError("injected fault in the capture loop")
        orig(self, sim_t)

    mp.setattr(Supervisor, "_share_states", share)


def _inject_monitor(mp: pytest.MonkeyPatch) -> None:
    orig = Supervisor._audit_estimates

    def audit(self: Supervisor) -> None:
        if _capturing_for(self, 1.0):
            raise KeyError("injected fault in the monitor")
        orig(self)

    mp.setattr(Supervisor, "_audit_estimates", audit)


def _inject_ui(mp: pytest.MonkeyPatch) -> None:
    from swarmgcs.supervisor import _wait_event

    async def ui(self: Supervisor, live: bool) -> None:
        while not _capturing_for(self, 1.0):  # the UI's refresh period
            if await _wait_event(self.missions_done, 0.05):
                return
        raise ValueError("injected fault in the UI")

    mp.setattr(Supervisor, "ui_loop", ui)


def _inject_mission(mp: pytest.MonkeyPatch) -> None:
    orig = VehicleMission._watch_capture

    async def watch(self: VehicleMission) -> None:
        if self.index != 0:
            return await orig(self)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self.ctx.wall(2.0)):
                await self.ctx.capture_over.wait()
        raise AttributeError("injected fault in uav0's mission")

    mp.setattr(VehicleMission, "_watch_capture", watch)


def _inject_mavlink_receive(mp: pytest.MonkeyPatch) -> None:
    """The MAVLink receive path (telemetry in) raises once the capture runs: outside the per-message
    handler guard, so the connection's own task dies."""
    from swarmgcs.mavlink.codec import MavlinkCodec

    armed = {"on": False}
    orig_share = Supervisor._share_states
    orig_decode = MavlinkCodec.decode

    def share(self: Supervisor, sim_t: float) -> None:
        armed["on"] = armed["on"] or _capturing_for(self, 1.0)
        orig_share(self, sim_t)

    def decode(self: MavlinkCodec, data: bytes, *, datagram: bool = True) -> list[Any]:
        if armed["on"]:
            raise MemoryError("injected fault in the MAVLink receive path")
        return orig_decode(self, data, datagram=datagram)

    mp.setattr(Supervisor, "_share_states", share)
    mp.setattr(MavlinkCodec, "decode", decode)


INJECTIONS: dict[str, tuple[Callable[[pytest.MonkeyPatch], None], str, str]] = {
    # case: (injector, task named in summary.json, error text)
    "capture": (_inject_capture, "fleet.capture", "RuntimeError: injected fault in the capture loop"),
    "monitor": (_inject_monitor, "fleet.monitor", "KeyError: 'injected fault in the monitor'"),
    "ui": (_inject_ui, "fleet.ui", "ValueError: injected fault in the UI"),
    "mission": (_inject_mission, "uav0.mission", "AttributeError: injected fault in uav0's mission"),
    "mavlink_receive": (_inject_mavlink_receive, "fleet", "MemoryError: injected fault in the MAVLink receive path"),
}


# The fleet's monitor and UI tasks die through the same containment as its capture loop (one task
# group, the same handler): one flight each in the soak run, the capture loop's in the default suite.
_SOAK_INJECTIONS = ("monitor", "ui")


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.soak) if c in _SOAK_INJECTIONS else c
                                  for c in INJECTIONS])
def test_an_exception_in_any_task_lands_every_vehicle_and_writes_the_verdict(
    case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A fault injected in one task mid-capture: every vehicle lands, one console line, exit 3.
    The monitor and UI cases are soak (opt-in): the same fleet-task containment as the capture loop's."""
    inject, task, error = INJECTIONS[case]
    fl = InProcessFlight(_mission(tmp_path, f"crash_{case}"), tmp_path, monkeypatch)
    inject(monkeypatch)
    code, s, run_dir, out, err = fl.run(capsys)
    assert fl.truth.wait_for(_landed_disarmed, 5.0), fl.truth.latest()
    tracks = {i: fl.truth.of(i) for i in range(N)}
    ctx = f"exit {code}\nstdout {out}\nstderr {err}\nerror {s.get('error')}\nvehicles {s['vehicles']}"
    # the operator: one line naming the task and the error, no traceback; the verdict still printed
    lines = [ln for ln in err.splitlines() if "internal error" in ln]
    assert len(lines) == 1 and task in lines[0] and error in lines[0], ctx
    assert "Traceback" not in out + err, ctx
    assert any(ln.startswith("swarmgcs: crash_") and "NOT captured" in ln for ln in out.splitlines()), ctx
    # summary.json: the task, the phase it hit, the error; exit status 3
    assert s["error"]["task"] == task and s["error"]["error"] == error, ctx
    assert s["error"]["phase"] == "CAPTURE", ctx
    assert s["success"] is False and code == 3, ctx
    assert any(e["kind"] == "internal_error" for e in s["events"]), ctx
    # gcs.log has the traceback
    log = (run_dir / "gcs.log").read_text()
    assert "Traceback" in log and error.split(": ", 1)[1].strip("'") in log
    # truth: every vehicle flew OFFBOARD, then AUTO_LAND, and is on the ground, disarmed
    for i, tr in tracks.items():
        k = next(j for j, m in enumerate(tr) if m.mode == "OFFBOARD")
        after = {m.mode for m in tr[k:]}
        assert "AUTO_LAND" in after, f"uav{i}: modes after OFFBOARD {after}\n{ctx}"
        assert tr[-1].on_ground and not tr[-1].armed, tr[-1]
    print(f"{case}: exit {code}; {lines[0]}; phases {[v['final_phase'] for v in s['vehicles'].values()]}")


@pytest.mark.skipif(not HAVE_MOSQUITTO, reason="mosquitto is not installed")
def test_an_exception_in_the_operator_loop_lands_every_vehicle(
    broker: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The MQTT operator loop (``fleet.operator``, on when the mission has ``[mqtt]``) raises mid-capture."""
    from swarmgcs.supervisor import _wait_event

    path = _mission(tmp_path, "crash_operator")
    mqtt = broker.config(topic_prefix=unique_prefix()).model_dump(exclude_none=True)
    write_mission(path, load_toml(path), mqtt=mqtt)

    async def operator(self: Supervisor, tm: Any) -> None:
        while not _capturing_for(self, 1.0):
            if await _wait_event(self.missions_done, 0.05):
                return
        raise LookupError("injected fault in the operator loop")

    monkeypatch.setattr(Supervisor, "operator_loop", operator)
    fl = InProcessFlight(path, tmp_path, monkeypatch)
    code, s, _, out, err = fl.run(capsys)
    assert fl.truth.wait_for(_landed_disarmed, 5.0), fl.truth.latest()
    ctx = f"exit {code}\nstdout {out}\nstderr {err}"
    lines = [ln for ln in err.splitlines() if "internal error" in ln]
    assert len(lines) == 1 and "fleet.operator during CAPTURE: LookupError: injected" in lines[0], ctx
    assert "Traceback" not in out + err and code == 3 and s["error"]["task"] == "fleet.operator", ctx
    for i in range(N):
        assert any(m.mode == "AUTO_LAND" for m in fl.truth.of(i)), f"uav{i} not landed\n{ctx}"


def test_a_crash_with_end_action_hold_lands_them_before_the_simulator_child_stops(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``end_action = "hold"`` with a simulator child: the capture loop's crash holds every vehicle,
    and the child is not stopped under them: they are landed first, and the console says why."""
    fl = InProcessFlight(_mission(tmp_path, "crash_hold", end_action="hold"), tmp_path, monkeypatch)
    _inject_capture(monkeypatch)
    code, s, _, out, err = fl.run(capsys)
    assert fl.truth.wait_for(_landed_disarmed, 5.0), fl.truth.latest()
    ctx = f"exit {code}\nstdout {out}\nstderr {err}\nvehicles {s['vehicles']}"
    assert code == 3 and s["error"]["task"] == "fleet.capture", ctx
    assert any("holding every vehicle" in ln for ln in err.splitlines()), ctx
    assert any("uav0, uav1 still in the air: landing before stopping the simulator" in ln
               for ln in err.splitlines()), ctx
    assert any(e["kind"] == "land_before_stop" and e["vehicles"] == [0, 1] for e in s["events"]), ctx


def test_a_crash_with_end_action_hold_leaves_real_vehicles_holding(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``end_action = "hold"`` on vehicles the ground station did not start (PX4 on its own): the
    capture loop's crash puts every capturing vehicle in Hold, and they are left holding, in the air."""
    from gcs_e2e_util import external_stub, gcs_mission_for

    q = bundled("quickstart")
    base = {**q, "name": "crash_hold_ext",
            "fleet": {**q["fleet"], "count": N, "positions_enu_m": q["fleet"]["positions_enu_m"][:N]},
            "control": {**q["control"], "altitude_m": ALTITUDE_M, "settle_hold_s": 30.0, "end_action": "hold"}}
    offset = free_port_offset(N)
    stub_m = write_mission(tmp_path / "stub.toml", base, sitl={"airframe": "f450", "speed": 1.0,
                                                                "port_offset": offset})
    _inject_capture(monkeypatch)
    with external_stub(stub_m, offset, "--ready-delay", "1") as stub, \
            TruthRecorder(prefix=stub.prefix, connect=stub.zenoh_endpoint) as rec:
        path = gcs_mission_for(stub, tmp_path / "gcs.toml", base, N)
        code = run_mission(load_mission(path), RunOptions(mission_path=path, runs_dir=tmp_path / "runs",
                                                          live=False))
        out, err = capsys.readouterr()
        holding = rec.wait_for(lambda lt: len(lt) == N and all(v.mode == "AUTO_LOITER" for v in lt.values()), 5.0)
        latest = rec.latest()
    ctx = f"exit {code}\nstdout {out}\nstderr {err}\ntruth {latest}"
    assert code == 3 and any("holding every vehicle" in ln for ln in err.splitlines()), ctx
    assert holding and all(v.armed and not v.on_ground for v in latest.values()), ctx


# ---------------------------------------------------------------------------------- the simulator
def _sitl_pid(ch: Any) -> int:
    from gcs_e2e_util import child_pids

    pids = [p for p in child_pids(ch.pid) if b"sitl_stub" in Path(f"/proc/{p}/cmdline").read_bytes()]
    assert len(pids) == 1, pids
    return pids[0]


def _all_capture(n: int) -> str:
    return r"^\[\s*[\d.]+ s\] " + " ".join(rf"uav{i}:CAPTURE" for i in range(n)) + r"\s*$"


def _every_vehicle_reattached_and_done(r: Any) -> tuple[dict[str, Any], list[dict[str, Any]], str]:
    """The run's summary, its events other than phase changes and a context line for assertions,
    after checking that every vehicle was re-attached and ended DONE."""
    s = r.summary
    events = [e for e in s["events"] if e["kind"] != "phase"]
    ctx = f"exit {r.code}; {s['vehicles']}; stderr {r.stderr[-8:]}; events {events}"
    for i in range(N):
        v = s["vehicles"][f"uav{i}"]
        assert v["final_phase"] == "DONE" and v["reattached"] is True, ctx
    return s, events, ctx


def _stall_mid_capture(ch: Any) -> None:
    """Once every vehicle is in capture, stop the simulator (SIGSTOP) until the ground station's own
    progress line says every vehicle is LOST, then let it go on (SIGCONT).

    Every vehicle, not the first: the stub staggers the vehicles' heartbeats (up to 0.25 s of wall
    time apart at 2x), so a progress line can show one LOST while another's link is not timed out
    yet, and a vehicle heard again before its timeout is never LOST."""
    pid = _sitl_pid(ch)
    assert ch.wait_line(_all_capture(N), 90.0), ch.tail()
    os.kill(pid, signal.SIGSTOP)
    try:
        # LOST after link_timeout_wall_s (1.5 s), shown by the next progress line (1 s period): a
        # bound, generous for a loaded machine (the stall lasts as long as it takes)
        every_lost = r"^\[\s*[\d.]+ s\] " + " ".join(rf"uav{i}:LOST" for i in range(N)) + r"\s*$"
        assert ch.wait_line(every_lost, 15.0), ch.tail()
    finally:
        os.kill(pid, signal.SIGCONT)


# The stall is a stall of the stub (a slip in its account): without this mark every failure of these
# tests would be reported as "machine too slow" (tests/conftest.py), i.e. they could never fail.
@pytest.mark.slow_stub_expected
def test_simulator_stalled_3_s_vehicles_reattach_and_land(tmp_path: Path) -> None:
    """SIGSTOP of the simulator for 3 s mid-capture, then SIGCONT: every vehicle is LOST, heard again,
    re-attached and landed; truth: on the ground, disarmed; the simulator was never stopped under them."""
    path = _mission(tmp_path, "stall", link_timeout_s=2.0)
    with gcs_with_truth(path, tmp_path) as (ch, rec):
        _stall_mid_capture(ch)
        r = finish_run(ch, tmp_path, 120.0)
        assert rec.wait_for(_landed_disarmed, 5.0), rec.latest()
    s, _, ctx = _every_vehicle_reattached_and_done(r)
    for i in range(N):
        assert any(e["kind"] == "phase" and e["vehicle"] == i and e["to"] == "LOST" for e in s["events"]), ctx
    assert s["link_losses"] == {f"uav{i}": 1 for i in range(N)} and s["vehicles_reattached"] == N, ctx
    assert "Traceback" not in "\n".join(r.stderr), ctx
    assert any("re-attached 2" in ln for ln in r.stdout), ctx
    assert r.code == 1, ctx  # flown, vehicles lost for a while: not a success, no ground-station failure


@pytest.mark.soak
@pytest.mark.slow_stub_expected
def test_simulator_stalled_3_s_vehicles_resume_capture_when_the_mission_says_so(tmp_path: Path) -> None:
    """``control.on_reattach = "resume"``: the same 3 s stall mid-capture; every vehicle LOST, heard
    again and flown back into the capture (LOST → PRESTREAM → OFFBOARD → CAPTURE, event
    ``reattached`` with action resume), the capture phase goes on after it (not ended for want of
    capturing vehicles), then every vehicle lands; truth: on the ground, disarmed.

    Soak (opt-in): a second capture after the stall, ~55 s of wall time. The default suite flies the
    same stall with the default ``on_reattach = "land"`` (LOST, heard again, re-attached, landed)."""
    path = _mission(tmp_path, "resume", link_timeout_s=2.0, on_reattach="resume", duration_s=40.0)
    with gcs_with_truth(path, tmp_path) as (ch, rec):
        _stall_mid_capture(ch)
        assert ch.wait_line(_all_capture(N), 60.0), ch.tail()  # back in capture, all of them
        r = finish_run(ch, tmp_path, 150.0)
        assert rec.wait_for(_landed_disarmed, 5.0), rec.latest()
    s, events, ctx = _every_vehicle_reattached_and_done(r)
    for i in range(N):
        mine = [e for e in s["events"] if e["vehicle"] == i and e["kind"] == "phase"]
        to = [e["to"] for e in mine]
        k = to.index("LOST")
        assert to[k + 1 : k + 4] == ["PRESTREAM", "OFFBOARD", "CAPTURE"], (to, ctx)
        assert any(e["kind"] == "reattached" and e["vehicle"] == i and e["action"] == "resume" for e in events), ctx
    back = max(e["t_s"] for e in s["events"] if e["kind"] == "phase" and e["to"] == "CAPTURE")
    over = [e for e in events if e["kind"] == "capture_over"]
    assert len(over) == 1 and over[0]["t_s"] > back, ctx  # the capture went on after the resume
    assert s["link_losses"] == {f"uav{i}": 1 for i in range(N)} and s["vehicles_reattached"] == N, ctx
    assert "Traceback" not in "\n".join(r.stderr), ctx
    assert r.code in (0, 1), ctx


def test_simulator_killed_is_named_and_the_verdict_written(tmp_path: Path) -> None:
    """SIGKILL of the simulator child mid-capture: `swarmgcs: simulator exited (signal 9) at t = … s:
    vehicles lost`, every vehicle LOST, summary.json states it, exit status 3, within a bounded time."""
    path = _mission(tmp_path, "simkill")
    with gcs_with_truth(path, tmp_path) as (ch, _rec):
        pid = _sitl_pid(ch)
        assert ch.wait_line(_all_capture(N), 90.0), ch.tail()
        os.kill(pid, signal.SIGKILL)
        r = finish_run(ch, tmp_path, 30.0)
    s = r.summary
    ctx = f"exit {r.code}; {s['vehicles']}; stderr {r.stderr[-8:]}"
    assert any(re.fullmatch(r"swarmgcs: simulator exited \(signal 9\) at t = \d+\.\d s: vehicles lost", ln)
               for ln in r.stderr), ctx
    assert s["simulator_exit"]["how"] == "signal 9" and s["simulator_exit"]["returncode"] == -9, ctx
    assert all(v["final_phase"] == "LOST" for v in s["vehicles"].values()), ctx
    assert s["vehicles_lost"] == N and s["success"] is False, ctx
    assert "Traceback" not in "\n".join(r.stderr + r.stdout), ctx
    assert r.code == 3, ctx


# ---------------------------------------------------------------------------------------- outputs
def _run_cli(argv: list[str], cwd: Path, timeout_s: float = 150.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SWARMGCS, *argv], cwd=cwd, capture_output=True, text=True, timeout=timeout_s,
                          stdin=subprocess.DEVNULL, check=False)


def _json_verdict(stdout: str) -> dict[str, Any]:
    data = json.loads(stdout.strip().splitlines()[-1])
    assert isinstance(data, dict)
    return data


@contextlib.contextmanager
def _unwritable(tmp_path: Path, kind: str) -> Iterator[Path]:
    """A --runs-dir that cannot hold a run folder: a read-only folder (as root: a read-only tmpfs),
    a file, a path whose name is longer than a file name may be."""
    if kind == "file":
        f = tmp_path / "a_file"
        f.write_text("not a folder\n")
        yield f
    elif kind == "toolong":
        yield tmp_path / ("r" * 300)
    elif os.geteuid() == 0:
        d = tmp_path / "ro"
        d.mkdir()
        subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(d)], check=True)
        try:
            yield d
        finally:
            subprocess.run(["umount", str(d)], check=False)
    else:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o555)
        try:
            yield d
        finally:
            d.chmod(0o755)


@pytest.mark.parametrize("kind", ["readonly", pytest.param("file", marks=pytest.mark.soak),
                                  pytest.param("toolong", marks=pytest.mark.soak)])
def test_a_runs_dir_that_cannot_be_written_is_one_line_and_the_flight_lands(kind: str, tmp_path: Path) -> None:
    """The run folder cannot be made: one line naming it and why, the run's files go to a temporary
    folder (named in the verdict), the flight lands, the verdict on stdout (--json), exit status 3.
    A file as --runs-dir and a name too long are soak (opt-in): the same fallback path as the
    read-only folder (issue 14's case, in the default suite), one ~20 s flight each."""
    if kind == "readonly" and os.geteuid() == 0 and shutil.which("mount") is None:
        pytest.skip("root writes into a read-only folder; no mount to make a read-only file system")
    path = _mission(tmp_path, f"runs_{kind}", duration_s=3.0)
    with _unwritable(tmp_path, kind) as runs:
        r = _run_cli(["start", str(path), "--no-live", "--json", "--runs-dir", str(runs)], tmp_path)
    ctx = f"exit {r.returncode}\nstdout {r.stdout[-2000:]}\nstderr {r.stderr[-3000:]}"
    lines = [ln for ln in r.stderr.splitlines() if "cannot write the run folder" in ln]
    assert len(lines) == 1 and str(runs) in lines[0], ctx
    assert "Traceback" not in r.stderr + r.stdout and "Logging error" not in r.stderr, ctx
    v = _json_verdict(r.stdout)
    assert all(x["final_phase"] == "DONE" for x in v["vehicles"].values()), ctx  # landed and disarmed
    assert [e["output"] for e in v["output_errors"]] == ["the run folder"], ctx
    fallback = Path(v["run_dir"])
    assert fallback.is_dir() and not fallback.is_relative_to(tmp_path) and (fallback / "summary.json").is_file(), ctx
    assert str(fallback) in lines[0], ctx
    shutil.rmtree(fallback, ignore_errors=True)
    assert r.returncode == 3, ctx


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("mount") is None, reason="mounting a tmpfs needs root")
def test_a_full_disk_is_one_line_per_output_and_the_verdict_is_printed(tmp_path: Path) -> None:
    """The runs folder on a 1 MB tmpfs filled to the last byte before the flight: gcs.log, flight.mcap and
    summary.json cannot be written: one line each, no `--- Logging error ---`, the flight lands, the
    verdict is on stdout (`--json`), exit status 3."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], check=True)
    try:
        runs = mnt / "runs"
        runs.mkdir()
        with contextlib.suppress(OSError), open(mnt / "filler", "wb") as f:  # fill the disk
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        with contextlib.suppress(OSError), open(mnt / "filler2", "wb") as f:  # and the last partial block
            while True:
                f.write(b"\0")
                f.flush()
        path = _mission(tmp_path, "fulldisk", duration_s=3.0)
        r = _run_cli(["start", str(path), "--no-live", "--json", "--runs-dir", str(runs)], tmp_path)
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    ctx = f"exit {r.returncode}\nstdout {r.stdout[-1500:]}\nstderr {r.stderr[-3000:]}"
    assert "Logging error" not in r.stderr and "Traceback" not in r.stderr + r.stdout, ctx
    v = _json_verdict(r.stdout)
    failed = {e["output"] for e in v["output_errors"]}
    assert "summary.json" in failed and v["summary_written"] is False, ctx
    for what in failed:
        assert sum(1 for ln in r.stderr.splitlines() if f"cannot write {what}:" in ln) == 1, ctx
    assert all("No space left on device" in e["error"] or "Errno 28" in e["error"] for e in v["output_errors"]
               if e["output"] != "the run folder"), ctx
    assert all(x["final_phase"] == "DONE" for x in v["vehicles"].values()), ctx
    assert r.returncode == 3, ctx


# ---------------------------------------------------------------------------------------- SIGINT
def test_two_sigints_within_a_second_count_as_one_and_the_vehicles_land(tmp_path: Path) -> None:
    """`timeout -s INT` (or a bouncing key) sends two SIGINTs milliseconds apart: the first lands every
    vehicle, the second is the same intent, not "exit at once": the landing completes."""
    path = _mission(tmp_path, "double_sigint")
    with gcs_with_truth(path, tmp_path) as (ch, rec):
        assert ch.wait_line(_all_capture(N), 90.0), ch.tail()
        ch.proc.send_signal(signal.SIGINT)
        ch.proc.send_signal(signal.SIGINT)
        r = finish_run(ch, tmp_path, 60.0)
        assert rec.wait_for(_landed_disarmed, 5.0), rec.latest()
    ctx = f"exit {r.code}; stderr {r.stderr[-6:]}"
    assert r.code == 1 and not any("exiting now" in ln for ln in r.stderr), ctx
    assert all(v["final_phase"] == "DONE" for v in r.summary["vehicles"].values()), ctx
    for i in range(N):
        assert any(m.mode == "AUTO_LAND" for m in rec.of(i)), f"uav{i} was not landed"


def test_a_second_sigint_after_the_landing_started_exits_at_once(tmp_path: Path) -> None:
    """A real second press (≥ 1 s later, the landing under way) still exits at once (status 130)."""
    path = _mission(tmp_path, "second_sigint")
    with gcs_with_truth(path, tmp_path) as (ch, rec):
        assert ch.wait_line(_all_capture(N), 90.0), ch.tail()
        ch.proc.send_signal(signal.SIGINT)
        assert ch.wait_line(r"SIGINT: landing every vehicle", 5.0), ch.tail()
        assert rec.wait_for(lambda lt: all(v.mode == "AUTO_LAND" for v in lt.values()), 10.0), rec.latest()
        assert ch.wait_exit(1.0) is None  # a person's second press comes over a second after the first
        ch.proc.send_signal(signal.SIGINT)
        code = ch.wait_exit(10.0)
    assert code == 130, ch.tail()
