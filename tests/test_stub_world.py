"""sitl_stub.world.Frames: the geodetic conversion the telemetry uses is pymap3d's, bit for bit."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from sitl_stub.world import Frames, GeoOrigin


@pytest.mark.parametrize(
    "origin",
    [GeoOrigin(), GeoOrigin(-33.9, 151.2, 20.0), GeoOrigin(89.9999, 10.0, 0.0), GeoOrigin(0.0, 0.0, 0.0),
     GeoOrigin(90.0, 0.0, 0.0)],
    ids=["px4-home", "south-east", "near-pole", "null-island", "pole"],
)
def test_world_to_geodetic_is_pymap3d_ned2geodetic_bit_for_bit(origin: GeoOrigin) -> None:
    """Random world-NED points from centimetres to 100 km, 1 to 200 at a time, and the spawn points:
    the same (lat, lon, alt) as pymap3d.ned2geodetic to the last bit, including at and near a pole
    (where pymap3d's special cases apply)."""
    rng = np.random.default_rng(7)
    frames = Frames(origin, np.zeros((3, 3)))
    for n in (1, 6, 200):
        for scale_m in (0.01, 1e3, 1e5):
            pos = rng.normal(size=(n, 3)) * scale_m
            got = frames.world_to_geodetic(pos)
            want = pymap3d.ned2geodetic(pos[:, 0], pos[:, 1], pos[:, 2], origin.lat_deg, origin.lon_deg, origin.alt_m)
            for g, w in zip(got, want, strict=True):
                np.testing.assert_array_equal(g, np.atleast_1d(w))
    lat, _, alt = frames.world_to_geodetic(np.zeros((2, 3)))
    np.testing.assert_allclose(lat, origin.lat_deg, atol=1e-9)
    np.testing.assert_allclose(alt, origin.alt_m, atol=1e-6)
