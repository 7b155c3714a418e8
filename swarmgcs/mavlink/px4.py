"""PX4 flight modes on the wire: the HEARTBEAT ``custom_mode`` union and DO_SET_MODE parameters.

PX4 packs ``custom_mode`` as the C union ``{uint16 reserved; uint8 main_mode; uint8 sub_mode}``,
so ``custom_mode = main << 16 | sub << 24`` (PX4's px4_custom_mode.h; checked against a real PX4 v1.16).

Armed state comes from HEARTBEAT ``base_mode`` bit 128 (MAV_MODE_FLAG_SAFETY_ARMED) only, never
from the mode: after an automatic disarm PX4 shows the last user mode again (e.g. OFFBOARD while
disarmed, as a real PX4 v1.16 did).
"""

from __future__ import annotations

import enum

__all__ = [
    "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED",
    "MAV_MODE_FLAG_SAFETY_ARMED",
    "PX4",
    "Px4Autopilot",
    "Px4MainMode",
    "Px4Mode",
    "custom_mode_parts",
    "decode_custom_mode",
    "do_set_mode_params",
    "encode_custom_mode",
    "is_armed",
    "mode_name",
]

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128


class Px4MainMode(enum.IntEnum):
    """PX4_CUSTOM_MAIN_MODE_* (px4_custom_mode.h)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE_LEGACY = 8


class Px4Mode(enum.Enum):
    """A PX4 flight mode as the pair ``(main_mode, sub_mode)``; ``.label`` is the MAVSDK-style name."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    POSCTL_ORBIT = (3, 1)
    POSCTL_SLOW = (3, 2)
    AUTO_READY = (4, 1)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    AUTO_FOLLOW_TARGET = (4, 8)
    AUTO_PRECLAND = (4, 9)
    AUTO_VTOL_TAKEOFF = (4, 10)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)
    RATTITUDE_LEGACY = (8, 0)

    @property
    def main_mode(self) -> int:
        return self.value[0]

    @property
    def sub_mode(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """The HEARTBEAT ``custom_mode`` value PX4 reports for this mode."""
        return encode_custom_mode(self)

    @property
    def label(self) -> str:
        return _LABELS[self]

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode | None:
        return decode_custom_mode(custom_mode)


_LABELS: dict[Px4Mode, str] = {
    Px4Mode.MANUAL: "Manual",
    Px4Mode.ALTCTL: "Altitude",
    Px4Mode.POSCTL: "Position",
    Px4Mode.POSCTL_ORBIT: "Orbit",
    Px4Mode.POSCTL_SLOW: "Position slow",
    Px4Mode.AUTO_READY: "Ready",
    Px4Mode.AUTO_TAKEOFF: "Takeoff",
    Px4Mode.AUTO_LOITER: "Hold",
    Px4Mode.AUTO_MISSION: "Mission",
    Px4Mode.AUTO_RTL: "Return",
    Px4Mode.AUTO_LAND: "Land",
    Px4Mode.AUTO_FOLLOW_TARGET: "Follow me",
    Px4Mode.AUTO_PRECLAND: "Precision land",
    Px4Mode.AUTO_VTOL_TAKEOFF: "VTOL takeoff",
    Px4Mode.ACRO: "Acro",
    Px4Mode.OFFBOARD: "Offboard",
    Px4Mode.STABILIZED: "Stabilized",
    Px4Mode.RATTITUDE_LEGACY: "Rattitude",
}

_BY_PARTS: dict[tuple[int, int], Px4Mode] = {m.value: m for m in Px4Mode}


def encode_custom_mode(mode: Px4Mode) -> int:
    """``main << 16 | sub << 24``: e.g. AUTO_LOITER → 50593792, OFFBOARD → 393216."""
    main, sub = mode.value
    return (main << 16) | (sub << 24)


def custom_mode_parts(custom_mode: int) -> tuple[int, int]:
    """Split a HEARTBEAT ``custom_mode`` into ``(main_mode, sub_mode)``."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def decode_custom_mode(custom_mode: int) -> Px4Mode | None:
    """The mode for a HEARTBEAT ``custom_mode``, or None for a combination PX4 does not define."""
    return _BY_PARTS.get(custom_mode_parts(custom_mode))


def mode_name(custom_mode: int) -> str:
    """A human-readable name; unknown combinations read ``Unknown(main=…, sub=…)``."""
    mode = decode_custom_mode(custom_mode)
    if mode is not None:
        return mode.label
    main, sub = custom_mode_parts(custom_mode)
    return f"Unknown(main={main}, sub={sub})"


def is_armed(base_mode: int) -> bool:
    """Armed iff HEARTBEAT base_mode has MAV_MODE_FLAG_SAFETY_ARMED (128)."""
    return bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


def do_set_mode_params(mode: Px4Mode) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE (176) param1..3: custom-mode flag, main mode, sub mode.

    PX4 tests bit 0 of param1 (not equality), then reads param2/param3 as main/sub mode.
    """
    main, sub = mode.value
    return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)


class Px4Autopilot:
    """PX4 behind the autopilot seam (swarmgcs/mavlink/autopilot.py)."""

    name = "PX4"

    def decode_mode(self, custom_mode: int) -> Px4Mode | None:
        return decode_custom_mode(custom_mode)

    def mode_name(self, custom_mode: int) -> str:
        return mode_name(custom_mode)

    def is_armed(self, base_mode: int) -> bool:
        return is_armed(base_mode)

    def set_mode_params(self, mode: Px4Mode) -> tuple[float, ...]:
        return do_set_mode_params(mode)


PX4 = Px4Autopilot()
"""The PX4 implementation (stateless: one instance serves every vehicle)."""
