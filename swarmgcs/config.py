"""Mission configuration: strict TOML, validated at load.

Every table forbids unknown keys, values are type-checked without silent string coercion, and
every error names the file and the full key path (``capture.P``, ``vehicles[2].url``). Every
number is finite and bounded; :func:`semantic_errors` then refuses what type-checks but cannot be
flown safely (altitudes, the flight volume, hold times, names that would be wildcards or too long);
:func:`check_flight` adds ``--duration`` and the spawn placement (``check`` and ``start`` alike).
Those semantic, cross-field checks live in ``swarmgcs/config_checks.py``; this module parses.
Files over 1 MiB and nesting too deep for the parser are one clear error.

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
from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_validator

from swarmgcs.config_checks import check_flight, check_initial_positions, semantic_errors, takeoff_gate_error
from swarmgcs.config_links import AllowedSenders, Mqtt, MqttTls, Security, Zenoh, ZenohTls
from swarmgcs.config_types import (
    AirframeStr,
    ConfigError,
    Coord,
    Dist,
    DistNN,
    Dur,
    DurNN,
    Fin,
    Gain,
    GainNN,
    NameStr,
    PosVec3,
    VelVec3,
    Window,
)
from swarmgcs.config_types import StrictModel as _Strict

__all__ = [
    "AllowedSenders",
    "Capture",
    "ConfigError",
    "Control",
    "Estimation",
    "Fleet",
    "FleetGroup",
    "LinkFault",
    "Mission",
    "Mqtt",
    "MqttTls",
    "Origin",
    "Repulsion",
    "Sensing",
    "Sim",
    "Sitl",
    "Target",
    "Vehicle",
    "Zenoh",
    "ZenohTls",
    "bundled_mission_dir",
    "check_flight",
    "format_loc",
    "load_mission",
    "mission_from_dict",
    "resolve_mission_path",
    "semantic_errors",
    "spawn_positions_enu_m",
    "takeoff_gate_error",
    "vehicle_key_files",
    "vehicle_urls",
]

MAX_MISSION_BYTES = 1 << 20  # a mission file is a few kB; anything above 1 MiB is refused unread
MAX_VEHICLES = 1000  # what sitl_stub flies (sitl-stub --vehicles 1..1000)
SEMI_AXIS_MIN_M, SEMI_AXIS_MAX_M = 0.1, 1e4  # distancing ellipsoid
_MAX_ERROR_LINES = 10


class Origin(_Strict):
    """Geodetic origin of the mission ENU frame (default: PX4's SITL home)."""

    lat_deg: Annotated[float, Field(ge=-90.0, le=90.0)] = 47.397742
    lon_deg: Annotated[float, Field(ge=-180.0, le=180.0)] = 8.545594
    alt_m: Annotated[float, Field(ge=-500.0, le=9000.0, allow_inf_nan=False)] = 488.0


class Repulsion(_Strict):
    """Inter-agent repulsion g of eq. 5 (bounded: g(r)·r ≤ sigma, zero for r ≥ r_v)."""

    kind: Literal["quadratic", "linear"] = "quadratic"
    sigma: Gain = 1.0
    r_v_m: Annotated[float, Field(gt=0.0, le=1e3, allow_inf_nan=False)] = 1.0


class Capture(_Strict):
    """Parameters of the capture law (paper eq. 4-5)."""

    dim: Literal[2, 3] = 3
    alpha: Gain = 11.57
    beta: GainNN = 1.0
    gamma: Gain = 10.0
    # validated also when defaulted (a 3x3 default with dim = 2 is an error, not a crash)
    P: list[list[Fin]] = Field(
        default_factory=lambda: [[1 / 16, 0.0, 0.0], [0.0, 1 / 9, 0.0], [0.0, 0.0, 1 / 4]], validate_default=True
    )
    c: Annotated[float, Field(gt=1.0, le=100.0, allow_inf_nan=False)] = 1.5
    b_v: Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)] = 0.0  # m/s
    b_a: Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)] = 0.0  # m/s²
    mass_kg: Annotated[float, Field(ge=0.01, le=1e4, allow_inf_nan=False)] = 1.0
    gain: Gain = 1.0
    barrier_eps: Annotated[float, Field(gt=0.0, lt=0.5)] = 1e-3
    closing_rate_s: DurNN = 0.5  # s⁻¹; chosen by benchmarks/guard_montecarlo.py (docs/capture.md)
    closing_margin_m: DistNN = 0.3
    # damped barrier (docs/capture.md): the vehicles' velocity-tracking time constant τ (s; 0: off) and
    # the gain on the shortfall of their measured closing speed below the guard's floor
    closing_lag_s: Annotated[float, Field(ge=0.0, le=10.0, allow_inf_nan=False)] = 0.8
    closing_lag_gain: Annotated[float, Field(ge=0.0, le=10.0, allow_inf_nan=False)] = 1.0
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
        # semi-axes 1/sqrt(eigenvalue) of the distancing ellipsoid within [0.1 m, 10 km]
        lo, hi = 1.0 / SEMI_AXIS_MAX_M**2, 1.0 / SEMI_AXIS_MIN_M**2
        if eig.min() < lo or eig.max() > hi:
            axes = ", ".join(f"{a:.4g}" for a in 1.0 / np.sqrt(eig))
            raise ValueError(
                f"P's distancing semi-axes ({axes} m) must lie within [{SEMI_AXIS_MIN_M:g} m, {SEMI_AXIS_MAX_M:g} m] "
                f"(eigenvalues within [{lo:.4g}, {hi:.4g}])"
            )
        return P

    @property
    def P_array(self) -> np.ndarray:
        return np.asarray(self.P, dtype=float)


class Target(_Strict):
    """The target's trajectory in the mission ENU frame."""

    kind: Literal["static", "line", "circle", "hypotrochoid", "waypoints"] = "static"
    pos_enu_m: PosVec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    vel_enu_m_s: VelVec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    radius_m: Dist = 10.0
    omega_rad_s: Annotated[float, Field(ge=-10.0, le=10.0, allow_inf_nan=False)] = 0.1
    # hypotrochoid (paper §IV-C): x = a1 cos(w1 t) + a2 cos(w2 t), y = a1 sin(w1 t) + a2 sin(w2 t)
    amp1_m: Coord = 10.0
    omega1_rad_s: Annotated[float, Field(ge=-10.0, le=10.0, allow_inf_nan=False)] = 0.08
    amp2_m: Coord = 10.0
    omega2_rad_s: Annotated[float, Field(ge=-10.0, le=10.0, allow_inf_nan=False)] = 0.053
    waypoints_enu_m: Annotated[list[PosVec3], Field(max_length=10000)] = Field(default_factory=list)
    speed_m_s: Annotated[float, Field(gt=0.0, le=100.0, allow_inf_nan=False)] = 1.0
    start_time_s: DurNN = 0.0
    ramp_s: DurNN = 0.0  # ease-in of the motion after start_time_s (swarmgcs/scenario/targets.py)
    body_radius_m: Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)] = 0.3
    # where the ground station takes the target from (swarmgcs/target_source.py, docs/targets.md):
    # "mission" runs this trajectory itself, "zenoh" hears <prefix>/<name>/target/truth, "mavlink" a
    # MAVLink system on ``url``, "sensing" each vehicle's relative sensing; "auto" picks one
    source: Literal["auto", "mission", "zenoh", "mavlink", "sensing"] = "auto"
    clock: Literal["capture", "start"] = "capture"  # "mission": t = 0 when the capture phase starts, or at start
    url: Annotated[str, Field(max_length=300)] | None = None  # "mavlink": where the target's messages arrive
    sysid: Annotated[int, Field(ge=1, le=255)] | None = None  # "mavlink": the sender's system id
    message: Literal["position", "follow_target", "adsb"] = "position"
    icao_address: Annotated[int, Field(ge=0, le=0xFFFFFF)] | None = None  # message = "adsb"

    @model_validator(mode="after")
    def _check(self) -> Target:
        if self.kind == "waypoints" and len(self.waypoints_enu_m) < 2:
            raise ValueError("kind = 'waypoints' needs at least 2 waypoints_enu_m")
        if self.source == "mavlink":
            if self.url is None:
                raise ValueError("source = 'mavlink' needs url (e.g. udpin://0.0.0.0:14560)")
            Vehicle._url(self.url)
            if self.message == "position" and self.sysid is None:
                raise ValueError("source = 'mavlink' with message = 'position' needs sysid (the target's system id)")
            if self.message == "adsb" and self.icao_address is None:
                raise ValueError("message = 'adsb' needs icao_address (the target's 24-bit ICAO address)")
        elif self.url is not None or self.sysid is not None or self.icao_address is not None:
            raise ValueError("url, sysid and icao_address are for source = 'mavlink' only")
        return self


class Estimation(_Strict):
    """Target velocity/acceleration estimate errors (bounded by capture.b_v, b_a).

    ``truth``: the ground station takes the target from ``target/truth`` and adds these errors
    (the paper's MATLAB assumption). ``sensing``: the estimate comes from relative sensing.
    """

    source: Literal["truth", "sensing"] = "truth"
    errors: Literal["none", "random", "adversarial_in", "adversarial_out"] = "random"
    error_tau_s: Dur = 2.0
    # Kalman filter of the target (estimation.source = "sensing"); see swarmgcs/estimation.py
    jerk_psd: Annotated[float, Field(gt=0.0, le=1e3, allow_inf_nan=False)] = 2e-4  # m²/s⁵
    own_pos_sigma_m: Annotated[float, Field(gt=0.0, le=100.0, allow_inf_nan=False)] = 0.05
    bound_confidence: Annotated[float, Field(gt=0.5, lt=1.0)] = 0.99
    settle_s: DurNN = 10.0
    gate_prob: Annotated[float, Field(gt=0.5, lt=1.0)] = 0.9999
    init_vel_sigma_m_s: Annotated[float, Field(gt=0.0, le=100.0, allow_inf_nan=False)] = 3.0
    init_acc_sigma_m_s2: Annotated[float, Field(gt=0.0, le=100.0, allow_inf_nan=False)] = 1.0


class Sensing(_Strict):
    """UVDAR-like relative sensing (simulated by sitl_stub, consumed by the ground station)."""

    neighbors: Literal["telemetry", "sensing"] = "telemetry"
    rate_hz: Annotated[float, Field(gt=0.0, le=1000.0, allow_inf_nan=False)] = 10.0
    max_range_m: Dist = 15.0
    neighbor_radius_m: Dist = 4.0
    range_noise_frac: Annotated[float, Field(ge=0.0, le=10.0, allow_inf_nan=False)] = 0.05
    bearing_noise_rad: Annotated[float, Field(ge=0.0, le=3.2, allow_inf_nan=False)] = 0.01
    dropout_prob: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0
    outages_s: Annotated[list[Window], Field(max_length=10000)] = Field(default_factory=list)
    occlusion: bool = False
    coast_s: Annotated[float, Field(gt=0.0, le=1e3, allow_inf_nan=False)] = 1.5
    stale_s: Annotated[float, Field(gt=0.0, le=1e3, allow_inf_nan=False)] = 0.5
    future_s: Annotated[float, Field(gt=0.0, le=10.0, allow_inf_nan=False)] = 0.25  # tolerated timestamp lead
    queue_size: Annotated[int, Field(ge=1, le=100000)] = 16  # per vehicle, drop-oldest
    range_noise_min_m: Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)] = 0.02  # range sigma floor
    occluder_radius_m: Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)] = 0.3  # F450 body
    random_outage_s: DurNN = 0.0  # one random "shortage" of this length per vehicle (0: none)
    random_outage_window_s: Window = Field(default_factory=lambda: [20.0, 60.0])


class FleetGroup(_Strict):
    """A group of vehicles placed at random in its own box (e.g. the paper's split start)."""

    count: Annotated[int, Field(ge=1, le=MAX_VEHICLES)]
    box_min_enu_m: PosVec3
    box_max_enu_m: PosVec3


class Fleet(_Strict):
    """How many vehicles and where they start (mission ENU).

    Either explicit ``positions_enu_m`` or a random box: positions drawn uniformly in
    ``[box_min_enu_m, box_max_enu_m]`` with at least ``min_spacing_m`` between vehicles and
    outside the distancing ellipsoid of the target's initial position.
    """

    count: Annotated[int, Field(ge=1, le=MAX_VEHICLES)] = 4
    positions_enu_m: Annotated[list[PosVec3], Field(max_length=MAX_VEHICLES)] | None = None
    box_min_enu_m: PosVec3 = Field(default_factory=lambda: [-15.0, -15.0, 0.0])
    box_max_enu_m: PosVec3 = Field(default_factory=lambda: [15.0, 15.0, 0.0])
    groups: Annotated[list[FleetGroup], Field(max_length=MAX_VEHICLES)] = Field(default_factory=list)
    min_spacing_m: Annotated[float, Field(ge=0.0, le=1e3, allow_inf_nan=False)] = 2.0
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0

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
    duration_s: Dur = 60.0
    dt_s: Annotated[float, Field(ge=1e-5, le=0.1)] = 0.005
    airframe: AirframeStr = "crazyflie2"
    pd_eq20: bool = True
    settle_hold_s: DurNN = 5.0
    speed_max_m_s: Annotated[float, Field(gt=0.0, le=1e4, allow_inf_nan=False)] = 1e3


class Control(_Strict):
    """Ground-station control loop."""

    # at least 5 Hz: PX4 leaves offboard below 2 Hz of setpoints (COM_OF_LOSS_T)
    rate_hz: Annotated[float, Field(ge=5.0, le=500.0)] = 50.0
    # "feedback" by default: in the end-to-end flights (docs/results.md) the reference mode let
    # vehicles lag into the distancing ellipsoid with the paper's α = 11.57 (its law sees the
    # reference state, not the vehicle), the feedback mode did not.
    setpoint_mode: Literal["reference", "feedback"] = "feedback"
    max_speed_m_s: Annotated[float, Field(gt=0.0, le=20.0, allow_inf_nan=False)] = 5.0
    max_accel_m_s2: Annotated[float, Field(gt=0.0, le=20.0, allow_inf_nan=False)] = 4.0
    feedback_tau_s: Annotated[float, Field(ge=0.01, le=100.0, allow_inf_nan=False)] = 0.3
    reanchor_gain: Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)] = 0.5
    # mission ENU z of a planar capture, in (takeoff_alt_m, geofence_ceiling_m] (checked at load)
    altitude_m: Fin | None = None
    takeoff_alt_m: Annotated[float, Field(gt=0.0, le=1e3, allow_inf_nan=False)] = 2.5
    duration_s: Dur = 60.0  # the capture phase lasts this long (sim s)
    settle_hold_s: DurNN = 5.0  # shorter than duration_s (checked at load)
    end_on_capture: bool = False  # end the capture phase early, once captured and held for settle_hold_s
    end_action: Literal["hold", "land"] = "land"
    # a vehicle LOST during the capture and heard again within the re-attach window (still armed, in
    # the air, the capture phase not over): "land" it, or "resume" its capture (docs/safety.md)
    on_reattach: Literal["land", "resume"] = "land"
    ready_timeout_s: Annotated[float, Field(gt=0.0, le=3600.0, allow_inf_nan=False)] = 60.0
    # PX4 sends HEARTBEAT at 1 Hz: 3 s (MAVSDK's heartbeat timeout) lets one heartbeat
    # be lost or late without ending that vehicle's mission; 2 s did not (a stub stall of ~1 s
    # marked 27 of 100 vehicles LOST in benchmarks/gcs_scale.py)
    link_timeout_s: Annotated[float, Field(ge=0.5, le=60.0, allow_inf_nan=False)] = 3.0
    # the flight volume: the target's path, the spawn points and the containment ellipsoid around
    # the target stay within this radius of the origin and below this ceiling (checked at load)
    geofence_radius_m: Dist = 1000.0
    geofence_ceiling_m: Annotated[float, Field(gt=0.0, le=1e4, allow_inf_nan=False)] = 120.0


class LinkFault(_Strict):
    """Per-vehicle link faults simulated by sitl_stub."""

    vehicle: Annotated[int, Field(ge=0, lt=MAX_VEHICLES)]
    loss_pct: Annotated[float, Field(ge=0.0, le=100.0)] = 0.0
    delay_ms: Annotated[float, Field(ge=0.0, le=1e5, allow_inf_nan=False)] = 0.0
    outages_s: Annotated[list[Window], Field(max_length=10000)] = Field(default_factory=list)


class Sitl(_Strict):
    """Start sitl_stub as a child process (absent: connect to the given vehicle URLs)."""

    airframe: AirframeStr = "f450"
    speed: Annotated[float, Field(gt=0.0, le=100.0)] = 1.0
    port_offset: Annotated[int, Field(ge=0, le=10000)] = 0
    signing_key_hex: str | None = None
    faults: Annotated[list[LinkFault], Field(max_length=MAX_VEHICLES)] = Field(default_factory=list)
    # sim seconds from boot to GPS fix / pre-arm OK (sitl-stub --ready-delay); None: the stub's 11 s, as PX4 SITL
    ready_delay_s: Annotated[float, Field(ge=0.0, le=600.0)] | None = None

    @field_validator("signing_key_hex")
    @classmethod
    def _hex(cls, v: str | None) -> str | None:
        if v is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", v):
            raise ValueError("signing_key_hex must be 64 hex digits (32 bytes)")
        return v


class Mavlink(_Strict):
    """What the ground station asks of (and reads from) the vehicles' MAVLink (docs/px4.md)."""

    # "used": after a vehicle's first heartbeat, SET_MESSAGE_INTERVAL for the streams it reads at the
    # rates it needs, the others stopped, and frames it does not read skipped undecoded
    # (swarmgcs/mavlink/rates.py); "all": PX4's streams left as they are, every frame decoded
    streams: Literal["used", "all"] = "used"


_URL_RE = re.compile(r"^(udpin|udpout|tcpout)://[^:/\s]+:\d{1,5}$|^serial://[^:\s]+(:\d+)?$")


class Vehicle(_Strict):
    """One vehicle's MAVLink connection."""

    url: Annotated[str, Field(max_length=300)]
    sysid: Annotated[int, Field(ge=1, le=254)] | None = None
    # this vehicle's own MAVLink 2 signing key (a 32-byte file, as [security] mavlink_key_file, which
    # it overrides); vehicles that share a url share one link, so they must share its key
    mavlink_key_file: Annotated[str, Field(min_length=1, max_length=1000)] | None = None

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



class Mission(_Strict):
    """A whole mission file."""

    name: NameStr
    description: Annotated[str, Field(max_length=10000)] = ""
    origin: Origin = Field(default_factory=Origin)
    capture: Capture = Field(default_factory=Capture)
    target: Target = Field(default_factory=Target)
    estimation: Estimation = Field(default_factory=Estimation)
    sensing: Sensing = Field(default_factory=Sensing)
    fleet: Fleet = Field(default_factory=Fleet)
    sim: Sim = Field(default_factory=Sim)
    control: Control = Field(default_factory=Control)
    vehicles: Annotated[list[Vehicle], Field(max_length=MAX_VEHICLES)] = Field(default_factory=list)
    mavlink: Mavlink = Field(default_factory=Mavlink)
    sitl: Sitl | None = None
    zenoh: Zenoh = Field(default_factory=Zenoh)
    mqtt: Mqtt | None = None
    security: Security = Field(default_factory=Security)

    @model_validator(mode="after")
    def _check(self) -> Mission:
        if self.vehicles and len(self.vehicles) != self.fleet.count:
            raise ValueError(f"{len(self.vehicles)} [[vehicles]] entries but fleet.count = {self.fleet.count}")
        if not self.vehicles and self.sitl is None:
            # Not an error for `sim`; `start` checks it (see vehicle_urls()).
            pass
        if self.sitl is not None and self.zenoh.user is not None and self.zenoh.users_file is None:
            raise ValueError("zenoh.users_file: the bundled simulator accepts the ground station's Zenoh link "
                             "only against a users_file holding its user:password")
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
            shown = repr(inp)
            shown = f" (got {shown[:60] + '...' if len(shown) > 64 else shown})"
        lines.append(f"{path}: {format_loc(loc)}: {msg}{shown}")
    if len(lines) > _MAX_ERROR_LINES:  # a file of 1000 bad entries: the first few say what is wrong
        lines = [*lines[:_MAX_ERROR_LINES], f"{path}: ... and {len(lines) - _MAX_ERROR_LINES} more errors"]
    return "\n".join(lines)


def mission_from_dict(data: dict[str, Any], source: str = "<mission>") -> Mission:
    """Validate an already-parsed mission table; ``source`` names it in errors."""
    try:
        base = Path(source).parent if source and not source.startswith("<") else None
        mission = Mission.model_validate(data, context={"base_dir": base})
    except ValidationError as err:
        raise ConfigError(_format_validation(source, err)) from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None
    errs = semantic_errors(mission)
    if errs:
        raise ConfigError("\n".join(f"{source}: {key}: {msg}" for key, msg in errs))
    check_initial_positions(mission, source)
    return mission


def vehicle_key_files(mission: Mission) -> list[str | None]:
    """The MAVLink 2 signing key file of each vehicle: its ``[[vehicles]] mavlink_key_file``, else
    ``[security] mavlink_key_file``, else None (that vehicle's link is not signed)."""
    default = mission.security.mavlink_key_file
    if not mission.vehicles:
        return [default] * mission.fleet.count
    return [v.mavlink_key_file if v.mavlink_key_file is not None else default for v in mission.vehicles]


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
        with p.open("rb") as fh:
            raw = fh.read(MAX_MISSION_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such mission file") from None
    except (OSError, ValueError) as err:  # ValueError: an embedded NUL in the path
        raise ConfigError(f"{p}: cannot read: {getattr(err, 'strerror', None) or err}") from None
    if len(raw) > MAX_MISSION_BYTES:
        raise ConfigError(f"{p}: larger than {MAX_MISSION_BYTES // 1024} KiB: not a mission file")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: TOML syntax error: {err}") from None
    except RecursionError:
        raise ConfigError(f"{p}: TOML nested too deeply") from None
    return mission_from_dict(data, str(p))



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
    from swarmgcs.scenario.targets import target_state

    d = mission.capture.dim
    tgt0 = target_state(mission.target, 0.0)[0]
    P = mission.capture.P_array
    out: list[np.ndarray] = []
    placed_xy = np.empty((f.count, 2))  # the accepted points' xy, for a vectorised spacing test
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
        ok_spacing = ok_target and bool(
            np.all(np.hypot(*(placed_xy[: len(out)] - cand[:2]).T) >= spacing)
        )
        if ok_spacing:
            placed_xy[len(out)] = cand[:2]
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
