"""UVDAR-like relative sensing: per-vehicle target and neighbour measurements, and their Zenoh publisher.

The real system (paper §III-B, §IV-B; UVDAR, ref. [13]: Walter et al., RA-L 4(3) 2019) is an
onboard UV camera per UAV that sees blinking UV LED markers on the other UAVs. It measures a
*bearing* from the marker's pixel position and a *distance* from the apparent size of the marker
constellation, so distance is far noisier than bearing, and it loses markers ("shortages").
This module simulates only what the capture law consumes: the target's and the neighbours'
relative positions, world-aligned, with that error structure. It is pure and vectorised over
vehicles (:func:`sense`); :class:`SensingPublisher` puts the frames on Zenoh.

Parameters and where their defaults come from:

- ``max_range_m = 15``: maximum distance of reliable detection, paper §III-B citing [13]; the
  UVDAR pose calculator (ctu-mrs/uvdar_core, ``pose_calculator.cpp``) uses the same
  ``UVDAR_RANGE 15.0``. Beyond it the target is not detected.
- ``neighbor_radius_m = 4``: the detection radius of the paper's MRS runs (§IV-B).
- ``bearing_noise_rad = 0.01``: 1-σ per perpendicular axis. Derived, not quoted: uvdar_core models
  a 2 px marker-centroid σ (``QPIX 2``); with a fisheye camera of ≈ 750 px over ≈ 180° (UVDAR's
  mvBlueFOX-class camera, assumed) a pixel subtends ≈ 4 mrad, so 2 px ≈ 8-10 mrad.
- ``range_noise_frac = 0.05``: σ_range = frac · r (floored at ``range_noise_min_m``). Range comes
  from the marker spacing b seen at angle ≈ b/r, so geometrically σ_range ∝ r²·σ_θ/b; a
  proportional model calibrated at the capture ring (6-9 m: σ ≈ 0.3-0.45 m, i.e. 30-45 × the
  bearing's tangential error there) keeps "range noisier than bearing" at every distance without
  overstating the error at short range. The value is an engineering choice, not a figure of [13].
- ``rate_hz = 10``: UVDAR's blink-decoding output rate is of this order (its filter republishes at
  20 Hz, ``DEFAULT_OUTPUT_FRAMERATE`` in uvdar_core ``filter.cpp``); 10 Hz is the issue's figure.
- ``dropout_prob``: each detection (target, each neighbour) is missed independently with this
  probability (a lost marker frame). A missed target is published as ``valid = False``.
- ``outages_s`` (all vehicles) and ``vehicle_outages_s`` (per vehicle): windows [t0, t1) of sim time
  in which the sensor is silent (the paper's "UVDAR shortages", Fig. 7): nothing is published.
- ``occlusion``: the target is hidden from vehicle i when another vehicle's body (radius
  ``occluder_radius_m``) lies on the line of sight in front of the target, i.e. inside the cone of
  half-angle atan(radius / distance) around it.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from swarmgcs import schema
from swarmgcs.bus import zenoh_config

if TYPE_CHECKING:
    from swarmgcs.config import Sensing

__all__ = [
    "Detection",
    "SensingPublisher",
    "SensorFrame",
    "SensorParams",
    "noisy_relative",
    "random_outages",
    "sense",
]

log = logging.getLogger("sitl_stub.sensing")

Window = tuple[float, float]


class Detection(enum.IntEnum):
    """Why a target detection is (not) valid, per vehicle and frame."""

    DETECTED = 0
    OUT_OF_RANGE = 1
    OCCLUDED = 2
    DROPOUT = 3
    OUTAGE = 4


@dataclass(frozen=True, slots=True)
class SensorParams:
    """UVDAR-like sensor parameters (sources in the module docstring)."""

    rate_hz: float = 10.0  # Hz, measurement rate
    max_range_m: float = 15.0  # m, reliable target detection range
    neighbor_radius_m: float = 4.0  # m, neighbour detection radius
    range_noise_frac: float = 0.05  # σ_range / range (-)
    range_noise_min_m: float = 0.02  # m, floor of σ_range
    bearing_noise_rad: float = 0.01  # rad, 1-σ on each axis perpendicular to the line of sight
    dropout_prob: float = 0.0  # probability that one detection is missed
    outages_s: tuple[Window, ...] = ()  # s, [t0, t1) windows silencing every vehicle
    vehicle_outages_s: tuple[tuple[Window, ...], ...] = ()  # s, per-vehicle windows (index = vehicle id)
    occlusion: bool = False
    occluder_radius_m: float = 0.3  # m, body radius of a vehicle that blocks the line of sight

    def __post_init__(self) -> None:
        for name in ("rate_hz", "max_range_m", "neighbor_radius_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        for name in ("range_noise_frac", "range_noise_min_m", "bearing_noise_rad", "occluder_radius_m"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise ValueError(f"{name} must be finite and >= 0")
        if not 0.0 <= self.dropout_prob <= 1.0:
            raise ValueError("dropout_prob must be in [0, 1]")

    @classmethod
    def from_config(
        cls, cfg: Sensing, *, vehicle_outages_s: Sequence[Sequence[Window]] = (), **overrides: Any
    ) -> SensorParams:
        """From the mission's ``[sensing]`` table (fields missing from the table keep their defaults)."""
        fields: dict[str, Any] = {
            "rate_hz": cfg.rate_hz,
            "max_range_m": cfg.max_range_m,
            "neighbor_radius_m": cfg.neighbor_radius_m,
            "range_noise_frac": cfg.range_noise_frac,
            "bearing_noise_rad": cfg.bearing_noise_rad,
            "dropout_prob": cfg.dropout_prob,
            "outages_s": tuple((float(w[0]), float(w[1])) for w in cfg.outages_s),
            "occlusion": cfg.occlusion,
            "vehicle_outages_s": tuple(tuple((float(a), float(b)) for a, b in ws) for ws in vehicle_outages_s),
        }
        for name in ("range_noise_min_m", "occluder_radius_m"):
            if hasattr(cfg, name):
                fields[name] = getattr(cfg, name)
        fields.update(overrides)
        return cls(**fields)


def random_outages(
    n_vehicles: int, duration_s: float, window_s: Window, rng: np.random.Generator
) -> tuple[tuple[Window, ...], ...]:
    """One outage of ``duration_s`` per vehicle, its start uniform in ``window_s`` (e.g. the issue's
    "one 3 s outage per vehicle")."""
    if duration_s <= 0:
        return tuple(() for _ in range(n_vehicles))
    lo, hi = window_s
    starts = lo + (max(hi - lo, 0.0)) * rng.random(n_vehicles)
    return tuple(((float(s), float(s) + duration_s),) for s in starts)


@dataclass(frozen=True)
class SensorFrame:
    """Every vehicle's measurements at one sim time (N vehicles)."""

    t_s: float
    active: np.ndarray  # (N,) bool: False in an outage (nothing is published for that vehicle)
    target_rel_m: np.ndarray  # (N, 3) measured target - own, ENU axes (zeros where not detected)
    target_valid: np.ndarray  # (N,) bool
    target_reason: np.ndarray  # (N,) int8, Detection codes
    range_sigma_m: np.ndarray  # (N,) σ_range the receiver is told (from the measured range)
    bearing_sigma_rad: float
    neighbor_rel_m: np.ndarray  # (N, N, 3) measured neighbour j - own i (valid where neighbor_mask)
    neighbor_mask: np.ndarray  # (N, N) bool


def _perp_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to the unit vectors ``u`` (..., 3) and to each other."""
    helper = np.zeros_like(u)
    use_x = np.abs(u[..., 2]) > 0.9
    helper[..., 2] = np.where(use_x, 0.0, 1.0)
    helper[..., 0] = np.where(use_x, 1.0, 0.0)
    e1 = np.cross(u, helper)
    e1 /= np.maximum(np.linalg.norm(e1, axis=-1, keepdims=True), 1e-12)
    e2 = np.cross(u, e1)
    return e1, e2


def noisy_relative(
    rel_m: np.ndarray,
    range_noise_frac: float,
    range_noise_min_m: float,
    bearing_noise_rad: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Spherical noise on relative positions (..., 3): (measured (..., 3), reported σ_range (...)).

    The range gets N(0, σ_r²) with σ_r = max(frac · r, floor); the direction is tilted by
    N(0, σ_b²) on each of two perpendicular axes. The σ_range reported to the receiver is computed
    from the *measured* range (the receiver does not know the true one).
    """
    rel = np.asarray(rel_m, dtype=float)
    r = np.linalg.norm(rel, axis=-1)
    u = rel / np.maximum(r, 1e-9)[..., None]
    e1, e2 = _perp_basis(u)
    n = rng.standard_normal((*r.shape, 3))
    sig_r = np.maximum(range_noise_frac * r, range_noise_min_m)
    r_meas = np.maximum(r + sig_r * n[..., 0], 1e-3)
    tilt = bearing_noise_rad * (n[..., 1, None] * e1 + n[..., 2, None] * e2)
    u_meas = u + tilt
    u_meas /= np.maximum(np.linalg.norm(u_meas, axis=-1, keepdims=True), 1e-12)
    meas = r_meas[..., None] * u_meas
    sig_reported = np.maximum(range_noise_frac * r_meas, range_noise_min_m)
    return meas, sig_reported


def _in_windows(t_s: float, windows: Sequence[Window]) -> bool:
    return any(a <= t_s < b for a, b in windows)


def sense(
    t_s: float,
    pos_enu_m: np.ndarray,
    target_enu_m: np.ndarray,
    params: SensorParams,
    rng: np.random.Generator,
) -> SensorFrame:
    """One sensor frame for N vehicles at true positions ``pos_enu_m`` (N, 3) and the target (3,).

    The RNG is always drawn the same amount per frame (N·3 + N + N·N·3 + N·N normals/uniforms), so
    a seed gives one reproducible stream whatever is detected.
    """
    pos = np.asarray(pos_enu_m, dtype=float).reshape(-1, 3)
    tgt = np.asarray(target_enu_m, dtype=float).reshape(3)
    n = pos.shape[0]
    p = params
    # --- target
    rel_t = tgt[None, :] - pos  # (N, 3)
    r_t = np.linalg.norm(rel_t, axis=1)
    meas_t, sig_t = noisy_relative(rel_t, p.range_noise_frac, p.range_noise_min_m, p.bearing_noise_rad, rng)
    drop_t = rng.random(n) < p.dropout_prob
    reason = np.full(n, Detection.DETECTED, dtype=np.int8)
    reason[drop_t] = Detection.DROPOUT
    if p.occlusion and n > 1:
        occluded = _occluded(pos, rel_t, r_t, p.occluder_radius_m)
        reason[occluded] = Detection.OCCLUDED
    reason[r_t > p.max_range_m] = Detection.OUT_OF_RANGE
    # --- neighbours
    rel_n = pos[None, :, :] - pos[:, None, :]  # (N, N, 3): j - i
    d_n = np.linalg.norm(rel_n, axis=2)
    meas_n, _ = noisy_relative(rel_n, p.range_noise_frac, p.range_noise_min_m, p.bearing_noise_rad, rng)
    drop_n = rng.random((n, n)) < p.dropout_prob
    mask = (d_n <= min(p.neighbor_radius_m, p.max_range_m)) & ~drop_n
    np.fill_diagonal(mask, False)
    # --- outages: the whole sensor is silent
    active = np.ones(n, dtype=bool)
    if _in_windows(t_s, p.outages_s):
        active[:] = False
    for i, ws in enumerate(p.vehicle_outages_s[:n]):
        if _in_windows(t_s, ws):
            active[i] = False
    reason[~active] = Detection.OUTAGE
    mask &= active[:, None]
    valid = reason == Detection.DETECTED
    meas_t = np.where(valid[:, None], meas_t, 0.0)
    return SensorFrame(
        t_s=t_s,
        active=active,
        target_rel_m=meas_t,
        target_valid=valid,
        target_reason=reason,
        range_sigma_m=sig_t,
        bearing_sigma_rad=p.bearing_noise_rad,
        neighbor_rel_m=meas_n,
        neighbor_mask=mask,
    )


def _occluded(pos: np.ndarray, rel_t: np.ndarray, r_t: np.ndarray, radius_m: float) -> np.ndarray:
    """(N,) True where another vehicle's body lies on vehicle i's line of sight to the target."""
    u = rel_t / np.maximum(r_t, 1e-9)[:, None]  # (N, 3)
    rel = pos[None, :, :] - pos[:, None, :]  # (N, N, 3): j - i
    along = np.einsum("ijk,ik->ij", rel, u)  # distance of j along i's line of sight
    perp = np.linalg.norm(rel - along[..., None] * u[:, None, :], axis=2)
    blocks = (along > 0.0) & (along < r_t[:, None]) & (perp < radius_m)
    np.fill_diagonal(blocks, False)
    return np.asarray(blocks.any(axis=1))


@dataclass
class PublisherStats:
    frames: int = 0  # sensor frames computed
    frame_msgs: int = 0  # uav/<id>/sense/frame messages put (one per active vehicle and frame)
    silent: int = 0  # vehicle-frames skipped in an outage
    put_errors: int = 0


class SensingPublisher:
    """Simulates the sensor at ``rate_hz`` and publishes ``uav/<id>/sense/frame`` (a
    :class:`swarmgcs.schema.SensedFrame`: the vehicle's target measurement and its neighbours in
    one message per vehicle and frame, docs/zenoh.md).

    Use as a context manager. Pass the stub's existing Zenoh ``session`` (shared with the truth
    publisher, so one set of listen endpoints serves both); without one it opens its own session
    (loopback peer, multicast scouting off, the explicit endpoints given).

    ``publish(t_s, truth_pos, target_pos)`` may be called on every physics tick: it computes and
    publishes a frame only at the first call in each sensing period (k = floor(t_s · rate_hz)), and
    returns that frame (None when not due).
    """

    def __init__(
        self,
        prefix: str,
        n_vehicles: int,
        params: SensorParams,
        *,
        session: zenoh.Session | None = None,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        mode: str = "peer",
        sender: str = "sitl_stub",
        seed: int = 0,
    ) -> None:
        self.prefix = prefix.rstrip("/")
        self.n = n_vehicles
        self.params = params
        self.sender = sender
        self.rng = np.random.default_rng(seed)
        self.stats = PublisherStats()
        self._shared = session
        self._own: zenoh.Session | None = None
        self._conf = None if session is not None else zenoh_config(listen, connect, mode=mode)
        self._pub: list[Any] = []
        self._last_k: int | None = None

    def __enter__(self) -> SensingPublisher:
        s = self._shared
        if s is None:
            assert self._conf is not None
            self._own = s = zenoh.open(self._conf)
        self._pub = [s.declare_publisher(schema.key_sense_frame(self.prefix, i)) for i in range(self.n)]
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        pubs, self._pub = self._pub, []
        for p in pubs:
            try:
                p.undeclare()
            except Exception:  # closing must not fail the shutdown
                log.debug("undeclare failed", exc_info=True)
        if self._own is not None:
            try:
                self._own.close()
            finally:
                self._own = None

    def due(self, t_s: float) -> bool:
        """True when ``t_s`` starts a new sensing period."""
        return math.floor(t_s * self.params.rate_hz + 1e-9) != self._last_k

    def publish(self, t_s: float, truth_pos: np.ndarray, target_pos: np.ndarray) -> SensorFrame | None:
        """Sense and publish one frame if due (see class doc); positions in mission ENU, metres."""
        k = math.floor(t_s * self.params.rate_hz + 1e-9)
        if k == self._last_k:
            return None
        self._last_k = k
        frame = sense(t_s, truth_pos, target_pos, self.params, self.rng)
        self.stats.frames += 1
        if not self._pub:
            return frame
        rel_t = frame.target_rel_m.tolist()
        sig = frame.range_sigma_m.tolist()
        valid = frame.target_valid.tolist()
        active = frame.active.tolist()
        rel_n = frame.neighbor_rel_m
        ii, jj = np.nonzero(frame.neighbor_mask)  # row-major: each vehicle's neighbours in id order
        nb_rel = rel_n[ii, jj].tolist()
        per: list[list[schema.Neighbor]] = [[] for _ in range(len(active))]
        for i, j, r in zip(ii.tolist(), jj.tolist(), nb_rel, strict=True):
            per[i].append(schema.Neighbor(id=j, rel_pos_enu_m=(r[0], r[1], r[2])))
        sb = frame.bearing_sigma_rad
        for i in range(min(self.n, len(active))):
            if not active[i]:
                self.stats.silent += 1
                continue
            r = rel_t[i]
            msg = schema.SensedFrame(t_s=t_s, sender=self.sender, id=i, rel_pos_enu_m=(r[0], r[1], r[2]),
                                     range_sigma_m=sig[i], bearing_sigma_rad=sb, valid=bool(valid[i]),
                                     neighbors=per[i])
            if self._put(self._pub[i], msg):
                self.stats.frame_msgs += 1
        return frame

    def _put(self, pub: Any, msg: schema.Message) -> bool:
        try:
            pub.put(schema.encode(msg))
            return True
        except Exception:  # a Zenoh hiccup must not stop the simulation
            self.stats.put_errors += 1
            log.warning("zenoh put failed", exc_info=True)
            return False

