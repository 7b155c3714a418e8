"""Mission configuration: strict TOML, validated at load.

Every table forbids unknown keys, values are type-checked without silent string coercion, and
every error names the file and the full key path (``capture.P``, ``vehicles[2].url``).

Frames: every position/velocity in a mission file is in the mission ENU frame (x east, y north,
z up, metres) whose origin is ``[origin]``.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

__all__ = [
    "Capture",
    "ConfigError",
    "Control",
    "Estimation",
    "Fleet",
    "FleetGroup",
    "LinkFault",
    "Mission",
    "Mqtt",
    "Origin",
    "Repulsion",
    "Sensing",
    "Sim",
    "Sitl",
    "Target",
    "Vehicle",
    "Zenoh",
    "bundled_mission_dir",
    "format_loc",
    "load_mission",
    "mission_from_dict",
    "resolve_mission_path",
    "spawn_positions_enu_m",
    "vehicle_urls",
]

PosF = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegF = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Fin = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[Fin], Field(min_length=3, max_length=3)]


class ConfigError(Exception):
    """A mission file is missing, unreadable, not TOML, or fails validation.

    ``str(err)`` is the one message shown to the user (no traceback).
    """


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Origin(_Strict):
    """Geodetic origin of the mission ENU frame (default: PX4's SITL home)."""

    lat_deg: Annotated[float, Field(ge=-90.0, le=90.0)] = 47.397742
    lon_deg: Annotated[float, Field(ge=-180.0, le=180.0)] = 8.545594
    alt_m: Fin = 488.0


class Repulsion(_Strict):
    """Inter-agent repulsion g of eq. 5 (bounded: g(r)·r ≤ sigma, zero for r ≥ r_v)."""

    kind: Literal["quadratic", "linear"] = "quadratic"
    sigma: PosF = 1.0
    r_v_m: PosF = 1.0


class Capture(_Strict):
    """Parameters of the capture law (paper eq. 4-5)."""

    dim: Literal[2, 3] = 3
    alpha: PosF = 11.57
    beta: NonNegF = 1.0
    gamma: PosF = 10.0
    P: list[list[Fin]] = Field(default_factory=lambda: [[1 / 16, 0.0, 0.0], [0.0, 1 / 9, 0.0], [0.0, 0.0, 1 / 4]])
    c: Annotated[float, Field(gt=1.0, allow_inf_nan=False)] = 1.5
    b_v: NonNegF = 0.0
    b_a: NonNegF = 0.0
    mass_kg: PosF = 1.0
    gain: PosF = 1.0
    barrier_eps: Annotated[float, Field(gt=0.0, lt=0.5)] = 1e-3
    closing_rate_s: NonNegF = 2.0
    closing_margin_m: NonNegF = 0.0
    repulsion: Repulsion = Field(default_factory=Repulsion)

    @field_validator("P")
    @classmethod
    def _check_P(cls, P: list[list[float]], info: ValidationInfo) -> list[list[float]]:
        d = info.data.get("dim", 3)
        if len(P) != d or any(len(row) != d for row in P):
            raise ValueError(f"P must be a {d}x{d} matrix for dim = {d}")
        arr = np.asarray(P, dtype=float)
        if not np.allclose(arr, arr.T, rtol=1e-9, atol=1e-12):
            raise ValueError("P must be symmetric")
        eig = np.linalg.eigvalsh(arr)
        if eig.min() <= 0.0:
            raise ValueError(f"P must be positive definite (smallest eigenvalue {eig.min():.4g})")
        return P

    @property
    def P_array(self) -> np.ndarray:
        return np.asarray(self.P, dtype=float)


class Target(_Strict):
    """The target's trajectory in the mission ENU frame."""

    kind: Literal["static", "line", "circle", "hypotrochoid", "waypoints"] = "static"
    pos_enu_m: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    vel_enu_m_s: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    radius_m: PosF = 10.0
    omega_rad_s: Fin = 0.1
    # hypotrochoid (paper §IV-C): x = a1 cos(w1 t) + a2 cos(w2 t), y = a1 sin(w1 t) + a2 sin(w2 t)
    amp1_m: Fin = 10.0
    omega1_rad_s: Fin = 0.08
    amp2_m: Fin = 10.0
    omega2_rad_s: Fin = 0.053
    waypoints_enu_m: list[Vec3] = Field(default_factory=list)
    speed_m_s: PosF = 1.0
    start_time_s: NonNegF = 0.0
    ramp_s: NonNegF = 0.0  # ease-in of the motion after start_time_s (swarmgcs/capture/targets.py)
    body_radius_m: NonNegF = 0.3

    @model_validator(mode="after")
    def _check(self) -> Target:
        if self.kind == "waypoints" and len(self.waypoints_enu_m) < 2:
            raise ValueError("kind = 'waypoints' needs at least 2 waypoints_enu_m")
        return self


class Estimation(_Strict):
    """Target velocity/acceleration estimate errors (bounded by capture.b_v, b_a).

    ``truth``: the ground station takes the target from ``target/truth`` and adds these errors
    (the paper's MATLAB assumption). ``sensing``: the estimate comes from relative sensing.
    """

    source: Literal["truth", "sensing"] = "truth"
    errors: Literal["none", "random", "adversarial_in", "adversarial_out"] = "random"
    error_tau_s: PosF = 2.0
    # Kalman filter of the target (estimation.source = "sensing"); see swarmgcs/estimation.py
    jerk_psd: PosF = 2e-4  # m²/s⁵
    own_pos_sigma_m: PosF = 0.05
    bound_confidence: Annotated[float, Field(gt=0.5, lt=1.0)] = 0.99
    settle_s: NonNegF = 10.0
    gate_prob: Annotated[float, Field(gt=0.5, lt=1.0)] = 0.9999
    init_vel_sigma_m_s: PosF = 3.0
    init_acc_sigma_m_s2: PosF = 1.0


class Sensing(_Strict):
    """UVDAR-like relative sensing (simulated by sitl_stub, consumed by the ground station)."""

    neighbors: Literal["telemetry", "sensing"] = "telemetry"
    rate_hz: PosF = 10.0
    max_range_m: PosF = 15.0
    neighbor_radius_m: PosF = 4.0
    range_noise_frac: NonNegF = 0.05
    bearing_noise_rad: NonNegF = 0.01
    dropout_prob: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0
    outages_s: list[Annotated[list[NonNegF], Field(min_length=2, max_length=2)]] = Field(default_factory=list)
    occlusion: bool = False
    coast_s: PosF = 1.5
    stale_s: PosF = 0.5
    future_s: PosF = 0.25  # tolerated timestamp lead
    queue_size: Annotated[int, Field(ge=1, le=100000)] = 16  # per vehicle, drop-oldest
    range_noise_min_m: NonNegF = 0.02  # floor of the range sigma
    occluder_radius_m: NonNegF = 0.3  # F450 body
    random_outage_s: NonNegF = 0.0  # one random "shortage" of this length per vehicle (0: none)
    random_outage_window_s: Annotated[list[NonNegF], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [20.0, 60.0]
    )


class FleetGroup(_Strict):
    """A group of vehicles placed at random in its own box (e.g. the paper's split start)."""

    count: Annotated[int, Field(ge=1)]
    box_min_enu_m: Vec3
    box_max_enu_m: Vec3


class Fleet(_Strict):
    """How many vehicles and where they start (mission ENU).

    Either explicit ``positions_enu_m`` or a random box: positions drawn uniformly in
    ``[box_min_enu_m, box_max_enu_m]`` with at least ``min_spacing_m`` between vehicles and
    outside the distancing ellipsoid of the target's initial position.
    """

    count: Annotated[int, Field(ge=1, le=2000)] = 4
    positions_enu_m: list[Vec3] | None = None
    box_min_enu_m: Vec3 = Field(default_factory=lambda: [-15.0, -15.0, 0.0])
    box_max_enu_m: Vec3 = Field(default_factory=lambda: [15.0, 15.0, 0.0])
    groups: list[FleetGroup] = Field(default_factory=list)
    min_spacing_m: NonNegF = 2.0
    seed: Annotated[int, Field(ge=0)] = 0

    @model_validator(mode="after")
    def _check(self) -> Fleet:
        if self.positions_enu_m is not None and len(self.positions_enu_m) != self.count:
            raise ValueError(f"positions_enu_m has {len(self.positions_enu_m)} entries, count is {self.count}")
        boxes = [(self.box_min_enu_m, self.box_max_enu_m)] + [(g.box_min_enu_m, g.box_max_enu_m) for g in self.groups]
        if any(lo > hi for bmin, bmax in boxes for lo, hi in zip(bmin, bmax, strict=True)):
            raise ValueError("box_min_enu_m must be <= box_max_enu_m on every axis")
        if self.groups and sum(g.count for g in self.groups) != self.count:
            raise ValueError(f"groups hold {sum(g.count for g in self.groups)} vehicles, count is {self.count}")
        return self


class Sim(_Strict):
    """Offline batch simulation (``swarmgcs sim``)."""

    model: Literal["double_integrator", "quadrotor"] = "double_integrator"
    duration_s: PosF = 60.0
    dt_s: Annotated[float, Field(gt=0.0, le=0.1)] = 0.005
    airframe: str = "crazyflie2"
    pd_eq20: bool = True
    settle_hold_s: NonNegF = 5.0
    speed_max_m_s: PosF = 1e3


class Control(_Strict):
    """Ground-station control loop."""

    rate_hz: Annotated[float, Field(gt=0.0, le=500.0)] = 50.0
    # "feedback" by default: in the end-to-end flights (docs/results.md) the reference mode let
    # vehicles lag into the distancing ellipsoid with the paper's α = 11.57 (its law sees the
    # reference state, not the vehicle), the feedback mode did not.
    setpoint_mode: Literal["reference", "feedback"] = "feedback"
    max_speed_m_s: PosF = 5.0
    max_accel_m_s2: PosF = 4.0
    feedback_tau_s: PosF = 0.3
    reanchor_gain: NonNegF = 0.5
    altitude_m: Fin | None = None
    takeoff_alt_m: PosF = 2.5
    duration_s: PosF = 60.0  # the capture phase lasts this long (sim s)
    settle_hold_s: NonNegF = 5.0
    end_on_capture: bool = False  # end the capture phase early, once captured and held for settle_hold_s
    end_action: Literal["hold", "land"] = "land"
    ready_timeout_s: PosF = 60.0
    # PX4 sends HEARTBEAT at 1 Hz: 3 s (MAVSDK's heartbeat timeout, PX4_FACTS §4) lets one heartbeat
    # be lost or late without ending that vehicle's mission; 2 s did not (a stub stall of ~1 s
    # marked 27 of 100 vehicles LOST in benchmarks/gcs_scale.py)
    link_timeout_s: PosF = 3.0
    geofence_radius_m: PosF = 500.0


class LinkFault(_Strict):
    """Per-vehicle link faults simulated by sitl_stub."""

    vehicle: Annotated[int, Field(ge=0)]
    loss_pct: Annotated[float, Field(ge=0.0, le=100.0)] = 0.0
    delay_ms: NonNegF = 0.0
    outages_s: list[Annotated[list[NonNegF], Field(min_length=2, max_length=2)]] = Field(default_factory=list)


class Sitl(_Strict):
    """Start sitl_stub as a child process (absent: connect to the given vehicle URLs)."""

    airframe: str = "f450"
    speed: Annotated[float, Field(gt=0.0, le=100.0)] = 1.0
    port_offset: Annotated[int, Field(ge=0, le=10000)] = 0
    signing_key_hex: str | None = None
    faults: list[LinkFault] = Field(default_factory=list)

    @field_validator("signing_key_hex")
    @classmethod
    def _hex(cls, v: str | None) -> str | None:
        if v is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", v):
            raise ValueError("signing_key_hex must be 64 hex digits (32 bytes)")
        return v


_URL_RE = re.compile(r"^(udpin|udpout|tcpout)://[^:/\s]+:\d{1,5}$|^serial://[^:\s]+(:\d+)?$")


class Vehicle(_Strict):
    """One vehicle's MAVLink connection."""

    url: str
    sysid: Annotated[int, Field(ge=1, le=254)] | None = None

    @field_validator("url")
    @classmethod
    def _url(cls, v: str) -> str:
        if not _URL_RE.match(v):
            raise ValueError(
                f"bad connection URL {v!r}; expected udpin://HOST:PORT, udpout://HOST:PORT, "
                "tcpout://HOST:PORT or serial:///dev/ttyX:BAUD"
            )
        port = v.rsplit(":", 1)[-1]
        if not v.startswith("serial") and not 0 < int(port) < 65536:
            raise ValueError(f"port {port} out of range 1..65535")
        return v


class Zenoh(_Strict):
    """Zenoh session (default: loopback peer, multicast scouting off)."""

    prefix: str = "swarm"
    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False


class Mqtt(_Strict):
    """MQTT telemetry out / operator commands in."""

    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 1883
    username: str | None = None
    password: str | None = None
    tls: bool = False
    ca_file: str | None = None
    state_rate_hz: Annotated[float, Field(gt=0.0, le=50.0)] = 5.0
    queue_size: Annotated[int, Field(ge=1)] = 1000
    topic_prefix: str = "swarmgcs"


class Mission(_Strict):
    """A whole mission file."""

    name: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")]
    description: str = ""
    origin: Origin = Field(default_factory=Origin)
    capture: Capture = Field(default_factory=Capture)
    target: Target = Field(default_factory=Target)
    estimation: Estimation = Field(default_factory=Estimation)
    sensing: Sensing = Field(default_factory=Sensing)
    fleet: Fleet = Field(default_factory=Fleet)
    sim: Sim = Field(default_factory=Sim)
    control: Control = Field(default_factory=Control)
    vehicles: list[Vehicle] = Field(default_factory=list)
    sitl: Sitl | None = None
    zenoh: Zenoh = Field(default_factory=Zenoh)
    mqtt: Mqtt | None = None

    @model_validator(mode="after")
    def _check(self) -> Mission:
        if self.vehicles and len(self.vehicles) != self.fleet.count:
            raise ValueError(f"{len(self.vehicles)} [[vehicles]] entries but fleet.count = {self.fleet.count}")
        if not self.vehicles and self.sitl is None:
            # Not an error for `sim`; `start` checks it (see vehicle_urls()).
            pass
        return self


def format_loc(loc: Sequence[int | str]) -> str:
    """('vehicles', 2, 'url') -> 'vehicles[2].url'."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _format_validation(path: str, err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = [p for p in e["loc"] if not (isinstance(p, str) and p.startswith("function-"))]
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        inp = e.get("input")
        shown = ""
        if e["type"] != "extra_forbidden" and e["type"] != "missing" and not isinstance(inp, dict | list):
            shown = f" (got {inp!r})"
        lines.append(f"{path}: {format_loc(loc)}: {msg}{shown}")
    return "\n".join(lines)


def mission_from_dict(data: dict[str, Any], source: str = "<mission>") -> Mission:
    """Validate an already-parsed mission table; ``source`` names it in errors."""
    try:
        mission = Mission.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation(source, err)) from None
    _check_initial_positions(mission, source)
    return mission


def bundled_mission_dir() -> Path:
    """config/missions, found both in a checkout and in the installed package."""
    here = Path(__file__).resolve().parent
    for cand in (here / "data" / "missions", here.parent / "config" / "missions"):
        if cand.is_dir():
            return cand
    return here / "data" / "missions"


def resolve_mission_path(name_or_path: str | Path) -> Path:
    """A path as given, else a bundled mission by name (``quickstart`` or ``quickstart.toml``)."""
    p = Path(name_or_path)
    if p.exists():
        return p
    stem = p.name if p.suffix == ".toml" else p.name + ".toml"
    cand = bundled_mission_dir() / stem
    if str(p.parent) in ("", ".") and cand.exists():
        return cand
    return p


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file. Raises ConfigError with one user-facing message."""
    p = resolve_mission_path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such mission file") from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot read: {err.strerror}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: TOML syntax error: {err}") from None
    return mission_from_dict(data, str(p))


def _check_initial_positions(mission: Mission, source: str) -> None:
    pos = mission.fleet.positions_enu_m
    if pos is None:
        return
    d = mission.capture.dim
    P = mission.capture.P_array
    tgt = np.asarray(mission.target.pos_enu_m[:d])
    if mission.target.kind == "hypotrochoid":
        tgt = np.array([mission.target.amp1_m + mission.target.amp2_m, 0.0, mission.target.pos_enu_m[2]])[:d]
    for i, p in enumerate(pos):
        z = np.asarray(p[:d]) - tgt
        if d == 3 and mission.sim.model == "double_integrator" and float(z @ P @ z) <= 1.0:
            raise ConfigError(
                f"{source}: fleet.positions_enu_m[{i}]: starts inside the distancing ellipsoid "
                f"(s = {float(z @ P @ z):.3f} <= 1)"
            )
    pts = np.asarray(pos)
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            if np.linalg.norm(pts[i] - pts[j]) < 1e-6:
                raise ConfigError(f"{source}: fleet.positions_enu_m[{j}]: same position as [{i}]")


def spawn_positions_enu_m(mission: Mission, rng: np.random.Generator | None = None) -> np.ndarray:
    """Initial (spawn) positions of the fleet in mission ENU, shape (count, 3).

    Random boxes are sampled with rejection: at least ``min_spacing_m`` apart (relaxed by 10 %
    after many failed tries, so dense boxes still terminate) and outside the target's
    distancing ellipsoid at t = 0 (checked in the capture dimension).
    """
    f = mission.fleet
    if f.positions_enu_m is not None:
        return np.asarray(f.positions_enu_m, dtype=float)
    if rng is None:
        rng = np.random.default_rng(f.seed)
    if f.groups:
        boxes = [(g.box_min_enu_m, g.box_max_enu_m) for g in f.groups for _ in range(g.count)]
    else:
        boxes = [(f.box_min_enu_m, f.box_max_enu_m)] * f.count
    from swarmgcs.capture.targets import target_state

    d = mission.capture.dim
    tgt0 = target_state(mission.target, 0.0)[0]
    P = mission.capture.P_array
    out: list[np.ndarray] = []
    spacing = f.min_spacing_m
    tries = 0
    while len(out) < f.count:
        lo = np.asarray(boxes[len(out)][0], dtype=float)
        hi = np.asarray(boxes[len(out)][1], dtype=float)
        cand = lo + (hi - lo) * rng.random(3)
        z = (cand - tgt0)[:d]
        if d == 2:
            ok_target = float(z @ P @ z) > 1.05
        else:
            ok_target = float(z @ P @ z) > 1.05 or cand[2] < 0.5 <= tgt0[2]
        ok_spacing = all(np.linalg.norm(cand[:2] - o[:2]) >= spacing for o in out)
        if ok_target and ok_spacing:
            out.append(cand)
            continue
        tries += 1
        if tries > 2000:
            spacing *= 0.9
            tries = 0
            if spacing < 1e-3:
                raise ConfigError("fleet: cannot place vehicles in the box (box too small for count)")
    return np.vstack(out)


def vehicle_urls(mission: Mission) -> list[str]:
    """Connection URL per vehicle: explicit [[vehicles]], else the PX4 SITL onboard ports of [sitl]."""
    if mission.vehicles:
        return [v.url for v in mission.vehicles]
    if mission.sitl is not None:
        off = mission.sitl.port_offset
        # PX4 SITL instance i sends its onboard link to 14540+i, and every instance above 9 to
        # 14549: those vehicles share one link, demultiplexed by sysid.
        return [f"udpin://127.0.0.1:{14540 + off + min(i, 9)}" for i in range(mission.fleet.count)]
    raise ConfigError(f"mission {mission.name!r}: no [[vehicles]] URLs and no [sitl] table: nothing to fly")
