"""Airframe parameters (physical model of paper eq. 8-14 and low-level gains of eq. 15-21).

An airframe is one TOML file, ``config/airframes/<name>.toml``, with the unit of every
parameter in its key name and its source in a comment. Loading is strict: an unknown key, a
missing key, a wrong type or a value outside its range raises :class:`AirframeError` with a
message that names the file and the full key path (``f450.toml: gains.vel_p_xy_per_s``).

``load_airframe("f450")`` looks for ``f450.toml`` in the source tree's ``config/airframes``
(``Path(swarmgcs.__file__).resolve().parent.parent / "config" / "airframes"``) and then in the
installed package data (``swarmgcs/data/airframes``, where ``swarmgcs/data`` is a link to
``../config``). Anything that contains a path separator or ends in ``.toml`` is taken as a path.

Frames: the body frame is FRD (x forward, y right, z down) and the world frame NED; see
``swarmgcs.scenario.dynamics`` for how the paper's z-up equations map onto them. Rotor numbering follows
the paper's Fig. 2: rotor 1 front, 2 left, 3 back, 4 right for ``configuration = "plus"``; for
``"x"`` the same four rotors are turned 45° clockwise (seen from above): 1 front-right,
2 front-left, 3 back-left, 4 back-right. Rotors 1 and 3 spin the opposite way to 2 and 4.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

__all__ = ["Airframe", "AirframeError", "Gains", "airframe_search_dirs", "load_airframe"]

Configuration = Literal["plus", "x"]


class AirframeError(ValueError):
    """An airframe file is missing or invalid; the message names the file and the key."""


@dataclass(frozen=True)
class Gains:
    """Low-level controller gains (swarmgcs.scenario.control).

    Attitude PD (paper eq. 18) is written on the closed-loop angular acceleration, so its gains
    are ω_n² and 2ζω_n of each axis: ``att_kp_per_s2`` [rad/s² per rad], ``att_kd_per_s``
    [rad/s² per rad/s], each ``(roll, pitch, yaw)``.

    Position / velocity loops follow PX4's multicopter position controller (MPC_*):
    ``pos_p_*_per_s`` [m/s per m], ``vel_p_*_per_s`` [m/s² per m/s], ``vel_i_*_per_s2``
    [m/s² per m], ``vel_d_*`` [m/s² per m/s²] (on the measured acceleration).
    ``thrust_min_frac`` / ``thrust_max_frac`` bound the collective thrust as a fraction of the
    maximum 4·k_F·ω_max² (MPC_THR_MIN / MPC_THR_MAX).
    """

    att_kp_per_s2: tuple[float, float, float]
    att_kd_per_s: tuple[float, float, float]
    pos_p_xy_per_s: float
    pos_p_z_per_s: float
    vel_p_xy_per_s: float
    vel_i_xy_per_s2: float
    vel_d_xy: float
    vel_p_z_per_s: float
    vel_i_z_per_s2: float
    vel_d_z: float
    vel_i_max_m_s2: float
    thrust_min_frac: float
    thrust_max_frac: float


@dataclass(frozen=True)
class Airframe:
    """Physical parameters of one quadrotor type (units in the field names).

    ``drag_N_s_m`` is a linear translational drag per world axis (north, east, down); it is not
    in the paper's eq. 8 (set it to 0 to fly eq. 8 exactly). ``rotor_inertia_kg_m2`` is J_r of
    eq. 17 (rotor + motor bell about the spin axis).
    """

    name: str
    source_file: str
    configuration: Configuration
    mass_kg: float
    arm_length_m: float
    inertia_kg_m2: tuple[float, float, float]
    rotor_inertia_kg_m2: float
    k_f_N_s2: float
    k_m_N_m_s2: float
    tau_motor_s: float
    rotor_speed_min_rad_s: float
    rotor_speed_max_rad_s: float
    drag_N_s_m: tuple[float, float, float]
    hard_landing_speed_m_s: float
    gains: Gains

    @property
    def kappa_m(self) -> float:
        """κ = k_M / k_F of eq. 21 [m]."""
        return self.k_m_N_m_s2 / self.k_f_N_s2

    @property
    def thrust_max_N(self) -> float:
        """Collective thrust with every rotor at rotor_speed_max_rad_s."""
        return 4.0 * self.k_f_N_s2 * self.rotor_speed_max_rad_s**2

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """ω_hover from m·g = 4·k_F·ω² (standard gravity)."""
        return math.sqrt(self.mass_kg * STANDARD_GRAVITY_M_S2 / (4.0 * self.k_f_N_s2))

    @property
    def thrust_to_weight(self) -> float:
        return self.thrust_max_N / (self.mass_kg * STANDARD_GRAVITY_M_S2)


STANDARD_GRAVITY_M_S2 = 9.80665

# Key -> (kind, constraint). kind: "float" | "vec3" | "str"; constraint: "pos" (> 0),
# "nonneg" (≥ 0), "frac" (0 < x ≤ 1), "frac0" (0 ≤ x < 1), or a tuple of allowed strings.
_TOP_KEYS: dict[str, tuple[str, Any]] = {
    "name": ("str", None),
    "configuration": ("str", ("plus", "x")),
    "mass_kg": ("float", "pos"),
    "arm_length_m": ("float", "pos"),
    "inertia_kg_m2": ("vec3", "pos"),
    "rotor_inertia_kg_m2": ("float", "pos"),
    "k_f_N_s2": ("float", "pos"),
    "k_m_N_m_s2": ("float", "pos"),
    "tau_motor_s": ("float", "pos"),
    "rotor_speed_min_rad_s": ("float", "nonneg"),
    "rotor_speed_max_rad_s": ("float", "pos"),
    "drag_N_s_m": ("vec3", "nonneg"),
    "hard_landing_speed_m_s": ("float", "pos"),
}
_GAIN_KEYS: dict[str, tuple[str, Any]] = {
    "att_kp_per_s2": ("vec3", "pos"),
    "att_kd_per_s": ("vec3", "pos"),
    "pos_p_xy_per_s": ("float", "pos"),
    "pos_p_z_per_s": ("float", "pos"),
    "vel_p_xy_per_s": ("float", "pos"),
    "vel_i_xy_per_s2": ("float", "nonneg"),
    "vel_d_xy": ("float", "nonneg"),
    "vel_p_z_per_s": ("float", "pos"),
    "vel_i_z_per_s2": ("float", "nonneg"),
    "vel_d_z": ("float", "nonneg"),
    "vel_i_max_m_s2": ("float", "pos"),
    "thrust_min_frac": ("float", "frac0"),
    "thrust_max_frac": ("float", "frac"),
}


def airframe_search_dirs() -> list[Path]:
    """Directories searched for ``<name>.toml``, in order."""
    import swarmgcs

    return [
        Path(swarmgcs.__file__).resolve().parent.parent / "config" / "airframes",
        Path(swarmgcs.__file__).parent / "data" / "airframes",
    ]


def _resolve(name_or_path: str) -> Path:
    if "/" in name_or_path or "\\" in name_or_path or name_or_path.endswith(".toml"):
        path = Path(name_or_path)
        if not path.is_file():
            raise AirframeError(f"{name_or_path}: airframe file not found")
        return path
    tried = []
    for d in airframe_search_dirs():
        cand = d / f"{name_or_path}.toml"
        tried.append(str(cand))
        if cand.is_file():
            return cand
    raise AirframeError(f"airframe {name_or_path!r} not found (looked for {', '.join(tried)})")


def _number(fname: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise AirframeError(f"{fname}: {key} must be a number, got {type(value).__name__} {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise AirframeError(f"{fname}: {key} must be finite, got {value!r}")
    return x


def _check(fname: str, key: str, x: float, constraint: Any) -> None:
    ok = {
        "pos": x > 0.0,
        "nonneg": x >= 0.0,
        "frac": 0.0 < x <= 1.0,
        "frac0": 0.0 <= x < 1.0,
    }[constraint]
    if not ok:
        what = {
            "pos": "> 0",
            "nonneg": ">= 0",
            "frac": "in (0, 1]",
            "frac0": "in [0, 1)",
        }[constraint]
        raise AirframeError(f"{fname}: {key} must be {what}, got {x!r}")


def _parse_table(fname: str, prefix: str, table: Mapping[str, Any], spec: dict[str, tuple[str, Any]]) -> dict[str, Any]:
    unknown = sorted(set(table) - set(spec))
    if unknown:
        raise AirframeError(f"{fname}: unknown key {prefix}{unknown[0]} (allowed: {', '.join(sorted(spec))})")
    missing = [k for k in spec if k not in table]
    if missing:
        raise AirframeError(f"{fname}: missing key {prefix}{missing[0]}")
    out: dict[str, Any] = {}
    for key, (kind, constraint) in spec.items():
        full = prefix + key
        value = table[key]
        if kind == "str":
            if not isinstance(value, str) or not value:
                raise AirframeError(f"{fname}: {full} must be a non-empty string, got {value!r}")
            if constraint is not None and value not in constraint:
                raise AirframeError(f"{fname}: {full} must be one of {', '.join(constraint)}, got {value!r}")
            out[key] = value
        elif kind == "float":
            x = _number(fname, full, value)
            _check(fname, full, x, constraint)
            out[key] = x
        else:  # vec3
            if not isinstance(value, list) or len(value) != 3:
                raise AirframeError(f"{fname}: {full} must be a list of 3 numbers, got {value!r}")
            vec = tuple(_number(fname, f"{full}[{i}]", v) for i, v in enumerate(value))
            for i, x in enumerate(vec):
                _check(fname, f"{full}[{i}]", x, constraint)
            out[key] = vec
    return out


def parse_airframe(data: Mapping[str, Any], fname: str) -> Airframe:
    """Validate an already-parsed TOML document (``fname`` is used in error messages)."""
    top = {k: v for k, v in data.items() if k != "gains"}
    if "gains" not in data:
        raise AirframeError(f"{fname}: missing table [gains]")
    if not isinstance(data["gains"], Mapping):
        raise AirframeError(f"{fname}: gains must be a table")
    values = _parse_table(fname, "", top, _TOP_KEYS)
    gains = Gains(**_parse_table(fname, "gains.", data["gains"], _GAIN_KEYS))
    if values["rotor_speed_min_rad_s"] >= values["rotor_speed_max_rad_s"]:
        raise AirframeError(f"{fname}: rotor_speed_min_rad_s must be < rotor_speed_max_rad_s")
    if gains.thrust_min_frac >= gains.thrust_max_frac:
        raise AirframeError(f"{fname}: gains.thrust_min_frac must be < gains.thrust_max_frac")
    af = Airframe(source_file=fname, gains=gains, **values)
    if af.thrust_max_N * gains.thrust_max_frac <= af.mass_kg * STANDARD_GRAVITY_M_S2:
        raise AirframeError(
            f"{fname}: rotor_speed_max_rad_s: maximum thrust {af.thrust_max_N:.4g} N "
            f"cannot lift the weight {af.mass_kg * STANDARD_GRAVITY_M_S2:.4g} N"
        )
    return af


def load_airframe(name_or_path: str) -> Airframe:
    """Load and validate an airframe by bare name (``"f450"``) or by path to a TOML file."""
    path = _resolve(name_or_path)
    fname = path.name
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise AirframeError(f"{fname}: invalid TOML: {exc}") from exc
    except OSError as exc:
        raise AirframeError(f"{fname}: cannot read: {exc}") from exc
    return parse_airframe(data, fname)
