"""World NED -> geodetic for every vehicle of a tick, bit for bit pymap3d's ``ned2geodetic``, cheaper.

pymap3d 3.2's ``ned2geodetic`` (``enu2ecef`` then You's (2000) non-iterative ``ecef2geodetic``)
costs 150-220 µs per call at 6 vehicles on the shared 2-core machine (boolean indexing for the
singular cases, ``isclose``, the origin's ECEF recomputed every call), this 45 µs (at 200
vehicles 190-270 against 70-90 µs); the streams need it every tick. This is
the same float64 arithmetic, operation for operation and in the same order, with the origin's
terms computed once (by pymap3d itself) and the singular cases (on the polar axis, at the centre,
near a pole, inside the ellipsoid) handed to pymap3d whole: the result is identical to the bit
(tests/test_stub_wire.py compares the two on random positions, near and far).
"""

from __future__ import annotations

import functools

import numpy as np
import pymap3d
from pymap3d.ellipsoid import Ellipsoid

__all__ = ["NedToGeodetic", "ned_to_geodetic"]

_min = np.minimum.reduce
_max = np.maximum.reduce


class NedToGeodetic:
    """``pymap3d.ned2geodetic(n, e, d, lat0, lon0, h0)`` (WGS 84, degrees) for arrays of points."""

    def __init__(self, lat0_deg: float, lon0_deg: float, h0_m: float) -> None:
        self.origin = (lat0_deg, lon0_deg, h0_m)
        ell = Ellipsoid.from_name("wgs84")
        self.a = ell.semimajor_axis
        self.b = ell.semiminor_axis
        x0, y0, z0 = pymap3d.geodetic2ecef(lat0_deg, lon0_deg, h0_m, ell, deg=True)
        self.x0, self.y0, self.z0 = x0, y0, z0
        # pymap3d.enu2uvw's terms, the same NumPy scalar operations
        lat0 = np.radians(lat0_deg)
        lon0 = np.radians(lon0_deg)
        self.cos_lat0, self.sin_lat0 = np.cos(lat0), np.sin(lat0)
        self.cos_lon0, self.sin_lon0 = np.cos(lon0), np.sin(lon0)
        self.E = np.sqrt(self.a**2 - self.b**2)
        self.E2 = self.E**2
        self.a_over_b = self.a / self.b
        self.lim_pi2 = np.pi / 2 - np.finfo(np.float64).eps
        self.a2 = self.a**2
        self.b2 = self.b**2

    def __call__(self, n: np.ndarray, e: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lat_deg, lon_deg, alt_m) of the NED points (n, e, d) (1-D float64 arrays, metres)."""
        if n.size == 0:
            return np.empty(0), np.empty(0), np.empty(0)
        up = -d
        # enu2uvw
        t = self.cos_lat0 * up - self.sin_lat0 * n
        w = self.sin_lat0 * up + self.cos_lat0 * n
        u_ = self.cos_lon0 * t - self.sin_lon0 * e
        v_ = self.sin_lon0 * t + self.cos_lon0 * e
        # enu2ecef
        x = self.x0 + u_
        y = self.y0 + v_
        z = self.z0 + w
        # ecef2geodetic (You 2000), the regular case of pymap3d's code
        a, b, E, E2 = self.a, self.b, self.E, self.E2
        r = np.sqrt(x**2 + y**2 + z**2)
        r2_E2 = r**2 - E2
        u = np.sqrt(0.5 * r2_E2 + 0.5 * np.hypot(r2_E2, 2 * E * z))
        hxy = np.hypot(x, y)
        huE = np.hypot(u, E)
        u_min = _min(u)
        if not (u_min > 1e-7 and _min(hxy) > 1e-7):
            return self._pymap3d(n, e, d)  # isclose(u, 0) | isclose(hxy, 0): pymap3d's special cases
        beta = np.arctan(huE / u * z / hxy)
        sin_b = np.sin(beta)
        cos_b = np.cos(beta)
        beta += ((b * u - a * huE + E2) * sin_b) / (a * huE * 1 / cos_b - E2 * cos_b)
        if not _max(np.abs(beta)) < self.lim_pi2:
            return self._pymap3d(n, e, d)
        lat = np.arctan(self.a_over_b * np.tan(beta))
        lon = np.arctan2(y, x)
        alt = np.hypot(z - b * np.sin(beta), hxy - a * np.cos(beta))
        # u is the semi-minor axis of the confocal ellipsoid through the point: a metre or more above
        # the reference ellipsoid (u > b + 1), no point is inside it and pymap3d's test is all False
        if not u_min > b + 1.0:
            inside = x**2 / self.a2 + y**2 / self.a2 + z**2 / self.b2 < 1
            if inside.any():
                alt[inside] = -alt[inside]
        return np.degrees(lat), np.degrees(lon), alt

    def _pymap3d(self, n: np.ndarray, e: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *self.origin)
        return np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(alt)


@functools.lru_cache(maxsize=8)
def _converter(lat0_deg: float, lon0_deg: float, h0_m: float) -> NedToGeodetic:
    return NedToGeodetic(lat0_deg, lon0_deg, h0_m)


def ned_to_geodetic(pos_ned_m: np.ndarray, lat0_deg: float, lon0_deg: float,
                    h0_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg, alt_m), each (N,), of the (N, 3) NED positions from the origin."""
    p = np.asarray(pos_ned_m, dtype=np.float64)
    return _converter(lat0_deg, lon0_deg, h0_m)(p[:, 0], p[:, 1], p[:, 2])
