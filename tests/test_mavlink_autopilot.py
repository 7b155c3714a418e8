"""The autopilot seam (swarmgcs/mavlink/autopilot.py): the firmware is chosen from HEARTBEAT.autopilot."""

from __future__ import annotations

from swarmgcs.mavlink import Autopilot, Px4Mode, autopilot_for
from swarmgcs.mavlink.px4 import PX4, Px4Autopilot


def test_px4_is_chosen_for_mav_autopilot_px4_and_as_the_fallback() -> None:
    assert autopilot_for(12) is PX4 and autopilot_for(3) is PX4  # 3 = ArduPilot: not implemented yet
    ap: Autopilot = Px4Autopilot()
    assert ap.decode_mode(Px4Mode.OFFBOARD.custom_mode) is Px4Mode.OFFBOARD
    assert ap.decode_mode(0x7F000000) is None
    assert ap.is_armed(157) and not ap.is_armed(29)
    assert ap.set_mode_params(Px4Mode.AUTO_LAND) == (1.0, 4.0, 6.0)
    assert ap.mode_name(Px4Mode.AUTO_LOITER.custom_mode) == "Hold"
