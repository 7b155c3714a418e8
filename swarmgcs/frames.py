"""Frames: the mission ENU frame, each vehicle's PX4 local NED frame, and geodetic (pymap3d).

The mission frame is ENU (x east, y north, z up) at the mission's geodetic origin. PX4 reports
LOCAL_POSITION_NED relative to *its own* EKF origin (GPS_GLOBAL_ORIGIN; in SITL, each vehicle's
spawn point). Two local tangent frames are related by a rigid transform of ECEF, so the map
vehicle-NED → mission-ENU is exactly affine: p_enu = R · p_ned + t. ``LocalFrame`` computes R and t
once with pymap3d (from the vehicle origin and three unit points), and then maps positions,
velocities and setpoints with two numpy operations, both ways. Velocities and accelerations use R
only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pymap3d

__all__ = ["FrameStack", "Geodetic", "LocalFrame", "enu_to_ned", "ned_to_enu"]

_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED <-> ENU (its own inverse)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """Same origin, same tangent plane: (n, e, d) -> (e, n, -d)."""
    return np.asarray(v, dtype=float) @ _SWAP.T


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """Same origin, same tangent plane: (e, n, u) -> (n, e, -u)."""
    return np.asarray(v, dtype=float) @ _SWAP.T


@dataclass(frozen=True)
class Geodetic:
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class LocalFrame:
    """A vehicle's local NED frame (origin ``vehicle_origin``) expressed in the mission ENU frame."""

    R_ned_to_enu: np.ndarray  # (3, 3)
    t_enu_m: np.ndarray  # (3,), the vehicle origin in mission ENU

    @classmethod
    def from_origins(cls, vehicle_origin: Geodetic, mission_origin: Geodetic) -> LocalFrame:
        v, m = vehicle_origin, mission_origin
        pts_ned = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        lat, lon, alt = pymap3d.ned2geodetic(
            pts_ned[:, 0], pts_ned[:, 1], pts_ned[:, 2], v.lat_deg, v.lon_deg, v.alt_m
        )
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, m.lat_deg, m.lon_deg, m.alt_m)
        enu = np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=1)
        t = enu[0]
        R = (enu[1:] - t).T  # columns: images of the NED unit vectors
        # Orthonormalise (removes the tiny numerical error of the 1 m differences).
        uu, _, vt = np.linalg.svd(R)
        return cls(R_ned_to_enu=uu @ vt, t_enu_m=t)

    @classmethod
    def identity(cls) -> LocalFrame:
        """Vehicle origin = mission origin."""
        return cls(R_ned_to_enu=_SWAP.copy(), t_enu_m=np.zeros(3))

    def pos_to_enu(self, pos_ned_m: np.ndarray) -> np.ndarray:
        return np.asarray(pos_ned_m, dtype=float) @ self.R_ned_to_enu.T + self.t_enu_m

    def pos_to_ned(self, pos_enu_m: np.ndarray) -> np.ndarray:
        return (np.asarray(pos_enu_m, dtype=float) - self.t_enu_m) @ self.R_ned_to_enu

    def vec_to_enu(self, vec_ned: np.ndarray) -> np.ndarray:
        return np.asarray(vec_ned, dtype=float) @ self.R_ned_to_enu.T

    def vec_to_ned(self, vec_enu: np.ndarray) -> np.ndarray:
        return np.asarray(vec_enu, dtype=float) @ self.R_ned_to_enu



class FrameStack:
    """Several vehicles' frames, row k = ``frames[k]``: each one's :meth:`LocalFrame.vec_to_ned`
    and :meth:`LocalFrame.pos_to_ned` in one numpy operation (the control tick's setpoints)."""

    def __init__(self, frames: Sequence[LocalFrame]) -> None:
        self.frames = frames
        self.R_ned_to_enu = np.stack([f.R_ned_to_enu for f in frames])  # (k, 3, 3)

    def same(self, frames: Sequence[LocalFrame]) -> bool:
        """Whether ``frames`` are this stack's frames, in order (the same objects)."""
        return len(frames) == len(self.frames) and all(a is b for a, b in zip(frames, self.frames, strict=True))

    @cached_property
    def t_enu_m(self) -> np.ndarray:
        return np.stack([f.t_enu_m for f in self.frames])  # (k, 3)

    def vecs_to_ned(self, vec_enu: np.ndarray) -> np.ndarray:
        """``vec_enu`` (k, 3), or (k, m, 3) for m vectors per vehicle, in each vehicle's NED frame."""
        v = np.asarray(vec_enu, dtype=float)
        if v.ndim == 2:
            return (v[:, None, :] @ self.R_ned_to_enu)[:, 0]
        return v @ self.R_ned_to_enu

    def points_to_ned(self, pos_enu_m: np.ndarray) -> np.ndarray:
        """``pos_enu_m`` (k, 3) in each vehicle's NED frame."""
        return self.vecs_to_ned(np.asarray(pos_enu_m, dtype=float) - self.t_enu_m)
