"""``swarmgcs start --agents``: the fleet flown as one ``swarmgcs agent`` process per vehicle.

Each agent is what would run on a vehicle's companion computer: one vehicle's mission and capture
law, its target and neighbours from Zenoh (relative sensing, or the other agents' shared
``uav/<id>/state``), no central process in the loop. This launcher only starts the simulator
(when the mission has ``[sitl]``) and the agents, forwards Ctrl-C / SIGTERM to them (each lands its
own vehicle), waits for them, and merges their summaries into the run folder's ``summary.json``.

Agents die with the launcher (PR_SET_PDEATHSIG: SIGTERM, so an orphaned agent still lands its
vehicle); the simulator dies with it too (SIGKILL, as in a single-process run).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any

from swarmgcs.config import Mission, vehicle_urls
from swarmgcs.console import say, verdict
from swarmgcs.flightlog import jsonable, write_summary_json
from swarmgcs.mission import END_TIMEOUT_S
from swarmgcs.rundir import make_run_dir
from swarmgcs.sitlproc import SitlError, SitlProcess, signal_on_parent_death

__all__ = ["merge_summaries", "run_agents"]

log = logging.getLogger("swarmgcs.agents")
_term_with_parent = signal_on_parent_death(signal.SIGTERM)  # an orphaned agent still lands its vehicle


def merge_summaries(name: str, parts: dict[int, dict[str, Any] | None], codes: dict[int, int]) -> dict[str, Any]:
    """One fleet summary from the agents' own (each judged its vehicle on truth)."""
    ok = [p for p in parts.values() if p is not None]
    missing = sorted(i for i, p in parts.items() if p is None)

    def values(key: str) -> list[Any]:
        return [p[key] for p in ok if p.get(key) is not None]

    settle = values("settle_time_s")
    min_s = values("min_ellipsoidal_distance")
    final_s: dict[str, Any] = {}
    vehicles: dict[str, Any] = {}
    for p in ok:
        final_s.update(p.get("final_ellipsoidal_distance") or {})
        vehicles.update(p.get("vehicles") or {})
    judged = {p.get("judged_on") for p in ok}
    out: dict[str, Any] = {
        "mission": name,
        "agents": len(parts),
        "agent_exit_codes": {f"uav{i}": c for i, c in sorted(codes.items())},
        "agents_without_summary": missing,
        "judged_on": judged.pop() if len(judged) == 1 else sorted(str(j) for j in judged),
        "captured": bool(ok) and not missing and all(bool(p.get("captured")) for p in ok),
        "settle_time_s": max(settle) if settle and len(settle) == len(ok) else None,
        "distancing_violations": int(sum(int(p.get("distancing_violations") or 0) for p in ok)),
        "min_ellipsoidal_distance": min(min_s) if min_s else None,
        "final_ellipsoidal_distance": final_s,
        "vehicles_lost": int(sum(int(p.get("vehicles_lost") or 0) for p in ok)) + len(missing),
        "vehicles_failed": int(sum(int(p.get("vehicles_failed") or 0) for p in ok)),
        "vehicles": vehicles,
        "loop_jitter_ms_p99": max(values("loop_jitter_ms_p99"), default=None),
        "estimation": {f"uav{i}": p.get("estimation") for i, p in sorted(parts.items()) if p is not None},
        "agent_run_dirs": {f"uav{i}": p.get("run_dir") for i, p in sorted(parts.items()) if p is not None},
    }
    ends = values("capture_end_s")
    out["capture_end_s"] = min(ends) if ends else None  # the first agent to leave the ring
    flights = [p["flight"] for p in ok if isinstance(p.get("flight"), dict)]
    fmin = [f["min_ellipsoidal_distance"] for f in flights if f.get("min_ellipsoidal_distance") is not None]
    out["flight"] = {  # each agent judged its own vehicle from take-off to disarm
        "judged_on": sorted({str(f.get("judged_on")) for f in flights}),
        "min_ellipsoidal_distance": min(fmin) if fmin else None,
        "distancing_violations": int(sum(int(f.get("distancing_violations") or 0) for f in flights)),
    }
    out["success"] = bool(
        out["captured"] and out["distancing_violations"] == 0 and out["flight"]["distancing_violations"] == 0
        and len(flights) == len(ok) and not missing and all(c == 0 for c in codes.values())
    )
    return out


async def _agent(
    i: int, url: str, mission_path: Path, run_dir: Path, zenoh: list[str], duration_s: float | None
) -> tuple[int, dict[str, Any] | None]:
    argv = [sys.executable, "-m", "swarmgcs", "agent", "--vehicle", url, "--id", str(i), str(mission_path),
            "--runs-dir", str(run_dir / f"uav{i}"), "--json", "--no-live"]
    for ep in zenoh:
        argv += ["--zenoh-connect", ep]
    if duration_s is not None:
        argv += ["--duration", str(duration_s)]
    err_path = run_dir / f"agent{i}.log"
    with err_path.open("wb") as err:
        proc = await asyncio.create_subprocess_exec(
            *argv, stdout=asyncio.subprocess.PIPE, stderr=err, stdin=asyncio.subprocess.DEVNULL,
            preexec_fn=_term_with_parent if sys.platform.startswith("linux") else None,
            start_new_session=True,  # Ctrl-C reaches the launcher, which forwards it as SIGTERM
        )
        try:
            out, _ = await proc.communicate()
        except asyncio.CancelledError:
            # stop: the agent lands its vehicle (bounded by END_TIMEOUT_S), then we stop waiting
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            try:
                async with asyncio.timeout(END_TIMEOUT_S + 10.0):
                    await asyncio.shield(proc.wait())
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    proc.kill()
            raise
    code = proc.returncode if proc.returncode is not None else 3
    summary = None
    for line in reversed(out.decode(errors="replace").splitlines()):
        if line.startswith("{"):
            with contextlib.suppress(json.JSONDecodeError):
                summary = json.loads(line)
            break
    return code, summary


async def _run(mission: Mission, mission_path: Path, run_dir: Path, duration_s: float | None,
               json_out: bool) -> tuple[int, dict[str, Any]]:
    urls = vehicle_urls(mission)
    n = mission.fleet.count
    loop = asyncio.get_running_loop()
    main = asyncio.current_task()
    assert main is not None
    stopping: list[str] = []

    def on_signal(name: str) -> None:
        if stopping:
            if name == "SIGINT":  # a second Ctrl-C: out now (the agents still land: SIGTERM on our death)
                say("swarmgcs: exiting now")
                os._exit(130)
            return
        stopping.append(name)
        main.cancel()
        say(f"\nswarmgcs: {name}: every agent lands its vehicle (again to exit at once)")

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        loop.add_signal_handler(sig, on_signal, sig.name)
    parts: dict[int, dict[str, Any] | None] = {}
    codes: dict[int, int] = {}
    code = 0
    try:
        async with contextlib.AsyncExitStack() as stack:
            zenoh: list[str] = []
            if mission.sitl is not None:
                sitl = await stack.enter_async_context(SitlProcess(mission_path, run_dir / "sitl.log"))
                zenoh.append(sitl.zenoh_endpoint)
                if not json_out:
                    say(f"swarmgcs: simulator up ({sitl.ready_line})")
            if not json_out:
                say(f"swarmgcs: {n} agents, one process per vehicle (logs: {run_dir}/agent<i>.log)")
            tasks: dict[int, asyncio.Task[tuple[int, dict[str, Any] | None]]] = {}
            try:
                async with asyncio.TaskGroup() as tg:
                    for i in range(n):
                        tasks[i] = tg.create_task(
                            _agent(i, urls[i], mission_path, run_dir, zenoh, duration_s), name=f"agent{i}"
                        )
            except asyncio.CancelledError:
                if not stopping:
                    raise
                main.uncancel()  # our own stop (the signal handler cancelled us): go on to the summary
            for i, t in tasks.items():
                if t.done() and not t.cancelled() and t.exception() is None:
                    codes[i], parts[i] = t.result()
                else:
                    codes[i], parts[i] = 3, None
    except SitlError as err:
        say(f"swarmgcs: error: {err}")
        code = 3
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            loop.remove_signal_handler(sig)
    summary = merge_summaries(mission.name, parts or {i: None for i in range(n)}, codes or {i: 3 for i in range(n)})
    summary["run_dir"] = str(run_dir)
    summary["interrupted"] = bool(stopping)
    write_summary_json(run_dir, jsonable(summary))
    if code == 0:
        code = 0 if summary["success"] else 1
    return code, summary


def run_agents(mission: Mission, mission_path: Path, runs_dir: Path, duration_s: float | None, json_out: bool) -> int:
    """Fly the mission as one agent process per vehicle; print the outcome; return the exit status."""
    run_dir = make_run_dir(runs_dir, f"{mission.name}-agents")
    code, summary = asyncio.run(_run(mission, mission_path, run_dir, duration_s, json_out))
    if json_out:
        say(json.dumps(jsonable(summary)), err=False)
    else:
        label = f"{summary['mission']} ({summary['agents']} agents)"
        say(f"{verdict(summary, label)}, agent exit codes {list(summary['agent_exit_codes'].values())}", err=False)
        say(f"swarmgcs: run folder: {run_dir}", err=False)
    return code
