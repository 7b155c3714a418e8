"""The autopilot seam: what a vehicle link needs to know about the firmware on the other end.

A :class:`~swarmgcs.mavlink.vehicle.VehicleLink` picks its :class:`Autopilot` from the
``autopilot`` field (MAV_AUTOPILOT) of the vehicle's first HEARTBEAT, with :func:`autopilot_for`.
Everything firmware-specific the link does — decoding ``custom_mode`` into a flight mode, reading
the armed flag, the DO_SET_MODE parameters of a mode — goes through it. PX4
(``swarmgcs/mavlink/px4.py``) is the one implementation; another firmware (an ArduPilot dialect)
is one new module with a class like :class:`~swarmgcs.mavlink.px4.Px4Autopilot` and one entry in
``_BY_MAV_AUTOPILOT``.
"""

from __future__ import annotations

from typing import Final, Protocol

from swarmgcs.mavlink.px4 import PX4, Px4Mode

__all__ = ["MAV_AUTOPILOT_PX4", "Autopilot", "autopilot_for"]

MAV_AUTOPILOT_PX4: Final = 12


class Autopilot(Protocol):
    """Firmware-specific behaviour of a vehicle link."""

    name: str

    def decode_mode(self, custom_mode: int) -> Px4Mode | None:
        """The flight mode a HEARTBEAT's ``custom_mode`` says, None if unknown."""
        ...

    def mode_name(self, custom_mode: int) -> str:
        """A human name for ``custom_mode`` (also for unknown values)."""
        ...

    def is_armed(self, base_mode: int) -> bool:
        """The armed flag from a HEARTBEAT's ``base_mode``."""
        ...

    def set_mode_params(self, mode: Px4Mode) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE param1.. for ``mode``."""
        ...


_BY_MAV_AUTOPILOT: Final[dict[int, Autopilot]] = {MAV_AUTOPILOT_PX4: PX4}


def autopilot_for(mav_autopilot: int) -> Autopilot:
    """The implementation for a HEARTBEAT's MAV_AUTOPILOT; PX4 for any other value (the only
    firmware this ground station flies; a vehicle that is not PX4 fails its mode checks visibly)."""
    return _BY_MAV_AUTOPILOT.get(mav_autopilot, PX4)
