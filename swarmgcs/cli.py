"""The ``swarmgcs`` command line.

Exit status: 0 success; 1 the mission ran but did not capture / had a violation / lost or failed a
vehicle; 2 bad input (mission file, arguments); 3 a runtime failure of the ground station (the
simulator did not start or died, an internal error, an output that could not be written); 130 a
second Ctrl-C (docs/safety.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from typing import Any

from swarmgcs.config import ConfigError, check_flight, load_mission
from swarmgcs.flightlog import jsonable

EXIT_OK = 0
EXIT_NOT_CAPTURED = 1
EXIT_BAD_INPUT = 2
EXIT_RUNTIME = 3


def _err(msg: str) -> None:
    print(f"swarmgcs: error: {msg}", file=sys.stderr)




# --------------------------------------------------------------------------------------- check
def cmd_check(args: argparse.Namespace) -> int:
    from swarmgcs.capture import balance_level, containment_margin, semi_axes_m
    from swarmgcs.target_source import resolve_source

    mission = load_mission(args.mission)
    check_flight(mission, str(args.mission))
    target_source = resolve_source(mission)
    cap = mission.capture
    P = cap.P_array
    n = mission.fleet.count
    axes = semi_axes_m(P)
    s_star = balance_level(cap.alpha)
    # Neighbour repulsion: at most σ per neighbour inside r_v; two neighbours is the typical ring case.
    nb = min(n - 1, 2)
    est = containment_margin(P, cap.alpha, cap.gamma, cap.mass_kg, cap.c, cap.b_v, cap.b_a)
    full = containment_margin(
        P, cap.alpha, cap.gamma, cap.mass_kg, cap.c, cap.b_v, cap.b_a, cap.beta * cap.repulsion.sigma * nb
    )
    derived: dict[str, Any] = {
        "mission": mission.name,
        "dim": cap.dim,
        "vehicles": n,
        "distancing_semi_axes_m": [round(float(a), 4) for a in axes],
        "balance_s_star": s_star,
        "balance_semi_axes_m": [round(float(a), 4) for a in semi_axes_m(P, s_star)],
        "containment_c": cap.c,
        "containment_s_max": cap.c**2,
        "containment_semi_axes_m": [round(float(a), 4) for a in semi_axes_m(P, cap.c**2)],
        "b_v_m_s": cap.b_v,
        "b_a_m_s2": cap.b_a,
        "disturbance_estimates_N": est.disturbance_N,
        "resting_band_s_estimates": [est.s_inner, est.s_outer],
        "c_required_estimates": est.c_required,
        "disturbance_with_neighbors_N": full.disturbance_N,
        "resting_band_s_with_neighbors": [full.s_inner, full.s_outer],
        "c_required_with_neighbors": full.c_required,
        "margin_ok": est.ok,
        "margin_ok_with_neighbors": full.ok,
        "target_source": target_source,
    }
    if args.json:
        print(json.dumps(jsonable(derived)))
        return EXIT_OK
    print(f"{mission.name}: OK ({args.mission})")
    print(f"  dimension d              {cap.dim}, {n} vehicles")
    print(f"  target source            {target_source}" + ("" if mission.target.source != "auto" else " (auto)"))
    if mission.fleet.positions_enu_m is not None:
        import numpy as np

        from swarmgcs.preflight import MIN_HOME_SPACING_M, close_homes

        homes = {f"uav{i}": np.asarray(p, dtype=float) for i, p in enumerate(mission.fleet.positions_enu_m)}
        for a, b, d in close_homes(homes):
            print(f"  warning: {a} and {b} take off {d:.1f} m apart "
                  f"(< {MIN_HOME_SPACING_M:g} m, fleet.positions_enu_m)")
    print(f"  distancing semi-axes     {', '.join(f'{a:.3f}' for a in axes)} m   (s = zᵀPz = 1)")
    print(f"  balance ellipsoid        s* = 1 + 1/α = {s_star:.4f}")
    print(f"  containment              c = {cap.c:g}  (s ≤ c² = {cap.c**2:.4f})")
    print(f"  estimate bounds          b_v = {cap.b_v:g} m/s, b_a = {cap.b_a:g} m/s²")
    print(
        f"  quasi-static rest band   s ∈ [{est.s_inner:.4f}, {est.s_outer:.4f}] from estimate errors "
        f"(δ = {est.disturbance_N:.3g} N) -> needs c > {est.c_required:.4f}: "
        + ("margin OK" if est.ok else "NO MARGIN")
    )
    print(
        f"  worst case, {nb} neighbour(s) pushing radially (β·σ each): s ∈ [{full.s_inner:.4f}, "
        f"{full.s_outer:.4f}] (δ = {full.disturbance_N:.3g} N) -> needs c > {full.c_required:.4f}: "
        + ("margin OK" if full.ok else "no margin in this worst case (neighbours usually spread along the ring)")
    )
    return EXIT_OK


# ----------------------------------------------------------------------------------------- sim
def cmd_sim(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    mission = load_mission(args.mission)
    errors = args.errors or mission.estimation.errors
    if args.runs < 1:
        raise ConfigError("--runs must be >= 1")
    seeds = [args.seed + k for k in range(args.runs)]
    results: list[Any] = []
    if mission.sim.model == "quadrotor":
        from swarmgcs.sim import run_mission_quadrotor

        run_one: Callable[[list[int]], list[Any]] = lambda chunk: [  # noqa: E731
            run_mission_quadrotor(mission, seed=s, errors=errors) for s in chunk
        ]
        chunk_size = 1
    else:
        from swarmgcs.sim import run_batch

        run_one = lambda chunk: run_batch(mission, chunk, errors=errors)  # noqa: E731
        chunk_size = 10
    chunks = [seeds[i : i + chunk_size] for i in range(0, len(seeds), chunk_size)]
    show = len(chunks) > 1 and not args.json and sys.stderr.isatty()
    with Progress(transient=True, disable=not show) as prog:
        task = prog.add_task(f"sim {mission.name}", total=len(seeds))
        for chunk in chunks:
            results.extend(run_one(chunk))
            prog.advance(task, len(chunk))
    ok = all(r.captured and r.distancing_violations == 0 for r in results)
    if args.runs == 1:
        out: dict[str, Any] = {"mission": mission.name, "model": mission.sim.model, "errors": errors}
        out.update(results[0].summary())
    else:
        from swarmgcs.sim import summarize_runs

        out = summarize_runs(mission, results, errors)
    if args.json:
        print(json.dumps(jsonable(out)))
    else:
        for k, v in jsonable(out).items():
            if isinstance(v, float):
                v = round(v, 4)
            elif isinstance(v, list) and v and isinstance(v[0], float):
                v = [round(x, 4) for x in v]
            elif isinstance(v, dict):
                v = {kk: (round(vv, 4) if isinstance(vv, float) else vv) for kk, vv in v.items()}
            print(f"{k:34s} {v}")
    return EXIT_OK if ok else EXIT_NOT_CAPTURED


# --------------------------------------------------------------------------------------- start
def _run_options(args: argparse.Namespace, path: Any, **extra: Any) -> Any:
    """The RunOptions every flying command shares (``start`` and ``agent``), plus ``extra``."""
    from pathlib import Path

    from swarmgcs.supervisor import RunOptions

    return RunOptions(
        mission_path=path,
        duration_s=args.duration,
        json_out=args.json,
        runs_dir=Path(args.runs_dir),
        live=False if args.no_live else None,
        view=_view_address(args),
        foxglove_port=getattr(args, "foxglove", None),
        **extra,
    )


def _view_address(args: argparse.Namespace) -> tuple[str, int] | None:
    """``--view [HOST:PORT]`` / ``--no-view``; by default on for interactive runs (stdout a terminal)."""
    given = getattr(args, "view", None)
    if getattr(args, "no_view", True):
        return None
    if given is None and not (sys.stdout.isatty() and not args.json):
        return None
    from swarmgcs.liveview import parse_hostport  # aiohttp: only when there is a page to serve

    if given and ":" not in given and not given.isdigit() and not _is_host(given):
        # `start --view compare_circle6` would otherwise take the mission's name for a host name
        raise ConfigError(f"--view {given!r}: expected HOST:PORT, :PORT or PORT (give the mission before --view)")
    try:
        return parse_hostport(given)
    except ValueError as err:
        raise ConfigError(f"--view {err}") from None


def _is_host(text: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(text)
    except ValueError:
        return text == "localhost"
    return True


def cmd_start(args: argparse.Namespace) -> int:
    from pathlib import Path

    from swarmgcs.config import resolve_mission_path

    path = resolve_mission_path(args.mission)
    mission = load_mission(path)
    check_flight(mission, str(path), args.duration)
    from swarmgcs.target_source import resolve_source

    resolve_source(mission)
    _ensure_key(mission)
    if args.agents:
        from swarmgcs.agents import run_agents

        return run_agents(mission, path, Path(args.runs_dir), args.duration, args.json)
    from swarmgcs.supervisor import run_mission  # after the checks: a refused file exits without it

    return run_mission(mission, _run_options(args, path, flight_log=not args.no_log))


def _ensure_key(mission: Any) -> None:
    """``[security] create_key``: make the mission's missing key files at first use (mode 0600)."""
    from pathlib import Path

    from swarmgcs.config import vehicle_key_files
    from swarmgcs.mavlink.keys import new_key_file

    if not mission.security.create_key:
        return
    for f in dict.fromkeys(f for f in vehicle_key_files(mission) if f is not None):
        if not Path(f).expanduser().exists():
            p = new_key_file(f)
            print(f"swarmgcs: new MAVLink signing key {p} (mode 0600)", file=sys.stderr)


# ---------------------------------------------------------------------------------------- keys
def cmd_keys_new(args: argparse.Namespace) -> int:
    from swarmgcs.mavlink.keys import new_key_file

    try:
        p = new_key_file(args.path)
    except FileExistsError:
        raise ConfigError(f"{args.path}: exists; not overwritten (a vehicle may hold that key)") from None
    except OSError as err:
        raise ConfigError(f"{args.path}: cannot write: {err.strerror or err}") from None
    print(f"{p}: new 32-byte MAVLink signing key, mode 0600")
    return EXIT_OK


def cmd_keys_provision(args: argparse.Namespace) -> int:
    import asyncio

    from swarmgcs.config import resolve_mission_path, vehicle_key_files, vehicle_urls
    from swarmgcs.mavlink.keys import KeyFileError, SigningTimestamp, read_key_file
    from swarmgcs.mavlink.provision import provision_vehicle

    path = resolve_mission_path(args.mission)
    mission = load_mission(path)
    files = vehicle_key_files(mission)
    if all(f is None for f in files):
        raise ConfigError(f"{path}: security.mavlink_key_file: not set, nor any vehicles[i].mavlink_key_file "
                          "(the key to provision)")
    _ensure_key(mission)
    current: list[tuple[bytes, SigningTimestamp]] = []
    for cf in args.current_key:
        try:
            ck, warning = read_key_file(cf)
        except KeyFileError as err:
            raise ConfigError(f"--current-key: {err}") from None
        if warning:
            _err(f"warning: {warning}")
        current.append((ck, SigningTimestamp(cf)))
    keys: dict[str, bytes] = {}
    for i, f in enumerate(files):
        if f is None or f in keys:
            continue
        own = bool(mission.vehicles) and mission.vehicles[i].mavlink_key_file is not None
        try:
            keys[f], warning = read_key_file(f)
        except KeyFileError as err:
            raise ConfigError(f"{path}: {f'vehicles[{i}]' if own else 'security'}.mavlink_key_file: {err}") from None
        if warning:
            _err(f"warning: {warning}")
    urls = vehicle_urls(mission)
    failed = 0
    for i, url in enumerate(urls):
        given = mission.vehicles[i].sysid if mission.vehicles else None
        sysid = given if given is not None else i + 1
        f = files[i]
        if f is None:
            print(f"uav{i} (sysid {sysid}, {url}): skipped: no key (its link is not signed)")
            continue
        res = asyncio.run(provision_vehicle(url, sysid, keys[f], SigningTimestamp(f), timeout_s=args.timeout,
                                            current_keys=current))
        failed += not res.ok
        print(f"uav{i} (sysid {sysid}, {url}): {'ok' if res.ok else 'FAILED'}: {res.detail} [{f}]")
    return EXIT_OK if failed == 0 else 1


# --------------------------------------------------------------------------------------- agent
def cmd_agent(args: argparse.Namespace) -> int:
    import re

    from swarmgcs.config import resolve_mission_path
    from swarmgcs.mavlink import parse_url
    from swarmgcs.supervisor import run_mission

    path = resolve_mission_path(args.mission)
    mission = load_mission(path)
    n = mission.fleet.count
    if not 0 <= args.id < n:
        raise ConfigError(f"--id {args.id}: the mission's fleet has vehicles 0..{n - 1}")
    try:
        parse_url(args.vehicle)
    except ValueError as err:
        raise ConfigError(f"--vehicle: {err}") from None
    for ep in args.zenoh_connect:
        if not re.fullmatch(r"(tcp|udp|tls|quic|ws)/[^\s]+:\d{1,5}", ep):
            raise ConfigError(f"--zenoh-connect {ep!r}: expected an endpoint like tcp/127.0.0.1:7447")
    check_flight(mission, str(path), args.duration)
    opts = _run_options(
        args, path, owned=(args.id,), vehicle_urls={args.id: args.vehicle}, zenoh_connect=tuple(args.zenoh_connect)
    )
    return run_mission(mission, opts)


# -------------------------------------------------------------------------------------- report
def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from swarmgcs.report import ReportError, make_report

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir}: no such run folder")
    try:
        paths = make_report(run_dir, Path(args.out) if args.out else None)
    except ReportError as err:
        _err(str(err))
        return EXIT_RUNTIME
    for p in paths:
        print(p)
    return EXIT_OK


# ---------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarmgcs", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    c = sub.add_parser("check", help="validate a mission file and print derived quantities")
    c.add_argument("mission", help="mission TOML file (or a bundled mission name)")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=cmd_check)

    s = sub.add_parser("sim", help="offline swarm simulation (no MAVLink)")
    s.add_argument("mission", help="mission TOML file (or a bundled mission name)")
    s.add_argument("--runs", type=int, default=1, help="number of seeds (distribution printed when > 1)")
    s.add_argument("--seed", type=int, default=0, help="first seed")
    s.add_argument(
        "--errors",
        choices=["none", "random", "adversarial_in", "adversarial_out"],
        help="override estimation.errors",
    )
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_sim)

    st = sub.add_parser("start", help="fly a mission (default: the bundled quickstart on the bundled simulator)")
    st.add_argument("mission", nargs="?", default="quickstart", help="mission TOML file or bundled name")
    st.add_argument("--duration", type=float, default=None, help="capture phase length in seconds (max)")
    st.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    st.add_argument("--runs-dir", default="runs", help="where run folders are created (default ./runs)")
    st.add_argument("--no-live", action="store_true", help="plain progress lines instead of the live view")
    st.add_argument("--agents", action="store_true",
                    help="one `swarmgcs agent` process per vehicle (decentralised) instead of one process")
    st.add_argument(
        "--no-log", action="store_true", help="write no flight.mcap (for measurements; `report` needs the log)"
    )
    st.add_argument("--view", nargs="?", const="", default=None, metavar="HOST:PORT",
                    help="live page in a browser (default 127.0.0.1:8765; on by default when stdout is a terminal)")
    st.add_argument("--no-view", action="store_true", help="no live page")
    st.add_argument("--foxglove", nargs="?", const=8766, default=None, type=int, metavar="PORT",
                    help="stream the flight log's channels to Foxglove (WebSocket on 127.0.0.1, default port 8766)")
    st.set_defaults(func=cmd_start)

    ag = sub.add_parser("agent", help="one vehicle's capture task alone (decentralised: one per companion computer)")
    ag.add_argument("mission", help="mission TOML file or bundled name (the same file for every agent)")
    ag.add_argument("--vehicle", required=True, metavar="URL", help="this vehicle's MAVLink URL, e.g. udpin://0.0.0.0:14540")
    ag.add_argument("--id", type=int, required=True, metavar="K", help="this vehicle's index in the fleet (0..N-1)")
    ag.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to (router, simulator, peers), e.g. tcp/127.0.0.1:7447")
    ag.add_argument("--duration", type=float, default=None, help="capture phase length in seconds (max)")
    ag.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    ag.add_argument("--runs-dir", default="runs", help="where the run folder is created (default ./runs)")
    ag.add_argument("--no-live", action="store_true", help="plain progress lines instead of the live view")
    ag.set_defaults(func=cmd_agent)

    ks = sub.add_parser("keys", help="MAVLink 2 signing keys")
    ksub = ks.add_subparsers(dest="keys_command", required=True, metavar="KEYS_COMMAND")
    kn = ksub.add_parser("new", help="write a random 32-byte key file (mode 0600; never overwrites)")
    kn.add_argument("path", help="the key file to create")
    kn.set_defaults(func=cmd_keys_new)
    kp = ksub.add_parser("provision", help="send each vehicle its key (SETUP_SIGNING; refused while armed)")
    kp.add_argument("mission", help="mission TOML file or bundled name ([security] / [[vehicles]] mavlink_key_file)")
    kp.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for each vehicle (default 5)")
    kp.add_argument("--current-key", action="append", default=[], metavar="PATH",
                    help="key rotation: a key the vehicles may hold now (repeatable); SETUP_SIGNING to a "
                         "vehicle that signs with it is signed with it")
    kp.set_defaults(func=cmd_keys_provision)

    rp = sub.add_parser("report", help="paper-style figures and a text summary of a run folder")
    rp.add_argument("run_dir", help="a run folder (runs/<time>-<mission>)")
    rp.add_argument("--out", default=None, help="output folder (default RUN_DIR/report)")
    rp.set_defaults(func=cmd_report)
    return p


def main(argv: Sequence[str] | None = None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args))
    except ConfigError as err:
        _err(str(err))
        code = EXIT_BAD_INPUT
    except KeyboardInterrupt:
        _err("interrupted")
        code = 130
    raise SystemExit(code)
