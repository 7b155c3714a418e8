"""Frame conversions: round trips below 1 mm, against pymap3d's geodetic path."""

from __future__ import annotations

import numpy as np
import pymap3d
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmgcs.frames import FrameStack, Geodetic, LocalFrame, enu_to_ned, ned_to_enu

HOME = Geodetic(47.397742, 8.545594, 488.0)


def test_ned_enu_swap() -> None:
    assert np.allclose(ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.allclose(enu_to_ned(ned_to_enu([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])


def test_identity_frame_matches_swap() -> None:
    f = LocalFrame.from_origins(HOME, HOME)
    assert np.allclose(f.t_enu_m, 0.0, atol=1e-6)
    assert np.allclose(f.pos_to_enu([3.0, 4.0, -5.0]), [4.0, 3.0, 5.0], atol=1e-6)


@given(
    de=st.floats(-2000, 2000), dn=st.floats(-2000, 2000), du=st.floats(-50, 50),
    p=arrays(float, 3, elements=st.floats(-500, 500)),
)
@settings(max_examples=100, deadline=None)
def test_vehicle_frame_round_trip_and_geodetic_agreement(de: float, dn: float, du: float, p: np.ndarray) -> None:
    lat, lon, alt = pymap3d.enu2geodetic(de, dn, du, HOME.lat_deg, HOME.lon_deg, HOME.alt_m)
    veh = Geodetic(float(lat), float(lon), float(alt))
    f = LocalFrame.from_origins(veh, HOME)
    assert np.allclose(f.t_enu_m, [de, dn, du], atol=1e-3)
    enu = f.pos_to_enu(p)
    # the same point through geodetic coordinates
    la, lo, al = pymap3d.ned2geodetic(p[0], p[1], p[2], veh.lat_deg, veh.lon_deg, veh.alt_m)
    ref = np.array(pymap3d.geodetic2enu(la, lo, al, HOME.lat_deg, HOME.lon_deg, HOME.alt_m), dtype=float)
    assert np.linalg.norm(enu - ref) < 1e-3
    assert np.linalg.norm(f.pos_to_ned(enu) - p) < 1e-3
    v = np.array([1.0, -2.0, 0.5])
    assert np.allclose(f.vec_to_ned(f.vec_to_enu(v)), v, atol=1e-9)


def test_fleet_conversions_match_each_vehicles_frame() -> None:
    """FrameStack (the control tick's one-operation form) agrees with each frame's own
    vec_to_ned / pos_to_ned, row by row."""
    rng = np.random.default_rng(7)
    frames = [LocalFrame.from_origins(Geodetic(HOME.lat_deg + 0.01 * k, HOME.lon_deg - 0.02 * k, HOME.alt_m + k), HOME)
              for k in range(5)]
    vel, acc, pos = (rng.normal(size=(5, 3)) * 10 for _ in range(3))
    fs = FrameStack(frames)
    assert fs.same(list(frames)) and not fs.same(frames[:4]) and not fs.same(frames[::-1])
    both = fs.vecs_to_ned(np.stack([vel, acc], axis=1))
    pts = fs.points_to_ned(pos)
    for k, f in enumerate(frames):
        assert np.allclose(both[k, 0], f.vec_to_ned(vel[k]), atol=1e-12)
        assert np.allclose(both[k, 1], f.vec_to_ned(acc[k]), atol=1e-12)
        assert np.allclose(fs.vecs_to_ned(vel)[k], f.vec_to_ned(vel[k]), atol=1e-12)
        assert np.allclose(pts[k], f.pos_to_ned(pos[k]), atol=1e-9)
