"""PX4 parameters and the MAVLink parameter protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET).

The parameter set is PX4 v1.16's, as PX4 SITL reports it for the SIH quadrotor: names, types and
defaults in ``sitl_stub/data/px4_params_v1_16.json``, generated from PX4's own parameter definitions
by ``sitl_stub/data/gen_params.py`` (the file names its source commit and the command that
regenerates it). The index order is alphabetical, like PX4's generated parameter table.

PX4 uses *bytewise* encoding on the wire: an INT32 parameter travels in PARAM_VALUE.param_value as
the float whose four bytes are the int (MAV_SYS_ID = 1 arrives as 1.4e-45 with param_type 6);
REAL32 parameters are plain floats (type 9). PARAM_SET is echoed with a PARAM_VALUE carrying the
new value; an unknown name gets no PARAM_VALUE (a STATUSTEXT instead), and a PARAM_SET whose type
does not match the parameter's is refused the same way (PX4 ``mavlink_parameters.cpp``).

Values are per vehicle. :data:`SIMULATED` lists the parameters the stub's behaviour reads; the
others are stored and reported only.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum
from functools import cache
from importlib import resources
from typing import Any

__all__ = [
    "SIMULATED",
    "ParamSpec",
    "ParamStore",
    "ParamType",
    "decode_bytewise",
    "encode_bytewise",
    "param_table",
]


class ParamType(IntEnum):
    """MAV_PARAM_TYPE values PX4 uses."""

    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter: PX4 name, wire type and default (PX4 SITL's, SIH quadrotor)."""

    name: str
    type: ParamType
    default: float


# What the stub's behaviour reads (sitl_stub.commander and its navigator/failsafe, sitl_stub.app,
# sitl_stub.endpoint and its offboard/param_protocol).
SIMULATED: dict[str, str] = {
    "BAT1_CAPACITY": "battery capacity [mAh]; <= 0 (PX4's -1, unknown) simulates 5000 mAh",
    "BAT1_N_CELLS": "number of battery cells",
    "COM_DISARM_LAND": "auto-disarm this long after landing is detected [s]; <= 0 disables",
    "COM_DISARM_PRFLT": "auto-disarm this long after arming if no takeoff follows [s]; <= 0 disables",
    "COM_OBL_RC_ACT": "offboard-loss action: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold, "
                      "6 Terminate, 7 Disarm",
    "COM_OF_LOSS_T": "offboard signal timeout [s]",
    "MAV_FWDEXTSP": "forward external setpoint messages (SET_POSITION_TARGET_*): 0 off, 1 on",
    "MAV_SYS_ID": "system id (set per vehicle at boot; a change takes effect after reboot on PX4)",
    "MIS_TAKEOFF_ALT": "default takeoff altitude above home [m] (NAV_TAKEOFF with NaN param7)",
    "MPC_ACC_HOR_MAX": "maximum horizontal acceleration [m/s^2]",
    "MPC_LAND_ALT1": "below this height above home the landing descent slows down [m]",
    "MPC_LAND_ALT2": "below this height above home the descent is MPC_LAND_SPEED [m]",
    "MPC_LAND_SPEED": "final landing descent speed [m/s]",
    "MPC_TILTMAX_AIR": "maximum tilt in air [deg]",
    "MPC_TKO_SPEED": "takeoff climb speed [m/s]",
    "MPC_XY_CRUISE": "horizontal speed in auto modes (RTL, reposition) [m/s]",
    "MPC_XY_VEL_MAX": "maximum horizontal velocity [m/s]",
    "MPC_Z_VEL_MAX_DN": "maximum descent velocity [m/s]",
    "MPC_Z_VEL_MAX_UP": "maximum climb velocity [m/s]",
    "RTL_CONE_ANG": "half angle of the RTL return-altitude cone [deg]; 0 = always RTL_RETURN_ALT",
    "RTL_DESCEND_ALT": "RTL loiter/descend altitude above home [m]",
    "RTL_RETURN_ALT": "RTL return altitude above home [m]",
    "SIM_BAT_MIN_PCT": "simulated battery does not drain below this [%]",
}

_TABLE_FILE = "px4_params_v1_16.json"


@cache
def _doc() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(resources.files("sitl_stub.data").joinpath(_TABLE_FILE).read_text())
    return doc


@cache
def volatile_names() -> frozenset[str]:
    """Parameters PX4 marks volatile (left out of PX4's parameter hash)."""
    return frozenset(_doc().get("volatile", ()))


@cache
def param_table() -> tuple[tuple[ParamSpec, ...], dict[str, int]]:
    """The PX4 parameter table (sorted by name) and each name's index."""
    doc = _doc()
    specs = tuple(ParamSpec(str(n), ParamType(int(t)), float(v)) for n, t, v in doc["params"])
    names = [s.name for s in specs]
    if names != sorted(names) or len(set(names)) != len(names):
        raise ValueError(f"{_TABLE_FILE}: names must be unique and sorted")
    index = {s.name: i for i, s in enumerate(specs)}
    missing = sorted(set(SIMULATED) - set(index))
    if missing:
        raise ValueError(f"{_TABLE_FILE}: simulated parameters missing: {missing}")
    return specs, index


_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")


def encode_bytewise(value: float, ptype: ParamType) -> float:
    """The float that goes into PARAM_VALUE/PARAM_SET.param_value for ``value`` of ``ptype``."""
    if ptype is ParamType.INT32:
        return float(_F32.unpack(_I32.pack(int(value)))[0])
    return float(_F32.unpack(_F32.pack(value))[0])


def decode_bytewise(wire: float, ptype: ParamType) -> float:
    """Inverse of :func:`encode_bytewise` (the int's value as a float for INT32)."""
    if ptype is ParamType.INT32:
        return float(_I32.unpack(_F32.pack(wire))[0])
    return float(_F32.unpack(_F32.pack(wire))[0])


class ParamStore:
    """One vehicle's parameter values, in PX4's index order, with change callbacks."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        specs, index = param_table()
        self._specs = specs
        self._index = index
        self._values: list[float] = [s.default for s in specs]
        self._listeners: list[Callable[[str, float], None]] = []
        for name, value in (overrides or {}).items():
            i = index.get(name)
            if i is None:
                raise KeyError(f"unknown parameter {name!r}")
            self._values[i] = self._coerce(specs[i], value)

    @staticmethod
    def _coerce(spec: ParamSpec, value: float) -> float:
        if spec.type is ParamType.INT32:
            return float(int(value))
        return float(_F32.unpack(_F32.pack(value))[0])  # REAL32 precision

    @property
    def count(self) -> int:
        return len(self._specs)

    def names(self) -> Iterable[str]:
        return (s.name for s in self._specs)

    def spec(self, name: str) -> ParamSpec | None:
        i = self._index.get(name)
        return None if i is None else self._specs[i]

    def index(self, name: str) -> int:
        return self._index[name]

    def name_at(self, index: int) -> str | None:
        return self._specs[index].name if 0 <= index < len(self._specs) else None

    def __getitem__(self, name: str) -> float:
        return self._values[self._index[name]]

    def get_int(self, name: str) -> int:
        return int(self._values[self._index[name]])

    def set(self, name: str, value: float) -> None:
        """Set a value (already decoded, not bytewise); notifies listeners on change."""
        if not math.isfinite(value):
            raise ValueError(f"{name}: non-finite value")
        i = self._index[name]
        new = self._coerce(self._specs[i], value)
        if new != self._values[i]:
            self._values[i] = new
            for cb in self._listeners:
                cb(name, new)

    def on_change(self, cb: Callable[[str, float], None]) -> None:
        self._listeners.append(cb)

    def wire_value(self, name: str) -> tuple[float, int]:
        """(param_value, param_type) for PARAM_VALUE."""
        i = self._index[name]
        spec = self._specs[i]
        return encode_bytewise(self._values[i], spec.type), int(spec.type)

    def hash_check(self) -> int:
        """PX4's ``param_hash_check()``: CRC32 (PX4's crc32part) over each non-volatile parameter's
        name and 4-byte value, in index order; sent as the UINT32 ``_HASH_CHECK``."""
        crc = 0
        skip = volatile_names()
        for spec, value in zip(self._specs, self._values, strict=True):
            if spec.name in skip:
                continue
            raw = _I32.pack(int(value)) if spec.type is ParamType.INT32 else _F32.pack(value)
            crc = zlib.crc32(raw, zlib.crc32(spec.name.encode(), crc ^ 0xFFFFFFFF)) ^ 0xFFFFFFFF
        return crc

    def handle_set(self, name: str, wire: float, wire_type: int) -> str | None:
        """Apply a PARAM_SET. Returns None on success, else the PX4 STATUSTEXT explaining the refusal."""
        spec = self.spec(name)
        if spec is None:
            return f"[pm] unknown param: {name}"
        if wire_type != int(spec.type):
            return f"[pm] param types mismatch param: {name}"
        value = decode_bytewise(wire, spec.type)
        if not math.isfinite(value):
            return f"[pm] invalid value for param: {name}"
        self.set(name, value)
        return None
