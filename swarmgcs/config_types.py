"""The value types of a mission file: bounded finite numbers, vectors, names, endpoints, files.

Each is an ``Annotated`` type whose bounds and validators pydantic applies at load, so a value
outside is refused with the key path (``swarmgcs.config``); :class:`StrictModel` is the base of
every table (unknown keys refused, no silent coercion, frozen); :class:`ConfigError` is the one
error the loader raises.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationInfo

__all__ = [
    "AirframeStr",
    "ConfigError",
    "Coord",
    "Dist",
    "DistNN",
    "Dur",
    "DurNN",
    "EndpointStr",
    "FileStr",
    "Fin",
    "Gain",
    "GainNN",
    "NameStr",
    "NonNegF",
    "PosF",
    "PosVec3",
    "PrefixStr",
    "SenderList",
    "SenderStr",
    "Speed",
    "StrictModel",
    "Vec3",
    "VelVec3",
    "Window",
]

PosF = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegF = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Fin = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[Fin], Field(min_length=3, max_length=3)]


# Bounds that keep every number physical (distances within 10 km of the origin, durations within
# ~28 h, gains within 1e4): a value outside is refused at load, never flown.
Dist = Annotated[float, Field(gt=0.0, le=1e4, allow_inf_nan=False)]  # m, > 0
DistNN = Annotated[float, Field(ge=0.0, le=1e4, allow_inf_nan=False)]  # m, >= 0
Coord = Annotated[float, Field(ge=-1e4, le=1e4, allow_inf_nan=False)]  # m, mission ENU
Dur = Annotated[float, Field(gt=0.0, le=1e5, allow_inf_nan=False)]  # s, > 0
DurNN = Annotated[float, Field(ge=0.0, le=1e5, allow_inf_nan=False)]  # s, >= 0
Gain = Annotated[float, Field(gt=0.0, le=1e4, allow_inf_nan=False)]
GainNN = Annotated[float, Field(ge=0.0, le=1e4, allow_inf_nan=False)]
Speed = Annotated[float, Field(ge=-100.0, le=100.0, allow_inf_nan=False)]  # m/s, a component
PosVec3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
VelVec3 = Annotated[list[Speed], Field(min_length=3, max_length=3)]
Window = Annotated[list[DurNN], Field(min_length=2, max_length=2)]
# A name in a key expression, topic or file name: no wildcards (Zenoh * $ ?, MQTT + #), no separators,
# short enough for a run-folder name ("<time>-<name>") on every file system.
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
# A key/topic prefix: such names joined by '/'.
_PREFIX_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*(/[A-Za-z0-9_-][A-Za-z0-9_.-]*)*")
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws)/[^\s]+:\d{1,5}")


def _name(v: str) -> str:
    if not _NAME_RE.fullmatch(v):
        raise ValueError(
            "must be 1-64 letters, digits, '_', '.' or '-', starting with a letter or digit "
            "(it names key expressions, topics and the run folder: no wildcards, no '/')"
        )
    return v


def _prefix(v: str) -> str:
    if len(v) > 100 or not _PREFIX_RE.fullmatch(v):
        raise ValueError(
            "must be names of letters, digits, '_', '.' or '-' joined by single '/' (at most 100 characters; "
            "no wildcards * $ ? # +, no empty, leading or trailing '/')"
        )
    return v


def _endpoint(v: str) -> str:
    if len(v) > 300 or not _ENDPOINT_RE.fullmatch(v):
        raise ValueError("expected an endpoint like tcp/127.0.0.1:7447")
    return v


NameStr = Annotated[str, AfterValidator(_name)]
PrefixStr = Annotated[str, AfterValidator(_prefix)]
EndpointStr = Annotated[str, AfterValidator(_endpoint)]
# An airframe: a bundled name or a path to a TOML file.
AirframeStr = Annotated[str, Field(min_length=1, max_length=1000, pattern=r"^[^\x00-\x1f]+$")]


class ConfigError(Exception):
    """A mission file is missing, unreadable, not TOML, or fails validation.

    ``str(err)`` is the one message shown to the user (no traceback).
    """


class StrictModel(BaseModel):
    """A mission table: unknown keys refused, types strict, values frozen."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


def _file(v: str, info: ValidationInfo) -> str:
    """A file that exists, relative to the mission file's folder (made absolute here, so the
    simulator child that loads the same file finds the same one)."""
    base = (info.context or {}).get("base_dir")
    p = Path(v).expanduser()
    if not p.is_absolute() and base is not None:
        p = Path(base) / p
    if not p.is_file():
        raise ValueError(f"no such file: {str(p)[:200]}")
    return str(p.resolve())


FileStr = Annotated[str, Field(min_length=1, max_length=1000, pattern=r"^[^\x00-\x1f]+$"), AfterValidator(_file)]
# who published a sample (schema ``sender``): a name, no wildcard
SenderStr = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:@-]+$")]
SenderList = Annotated[list[SenderStr], Field(min_length=1, max_length=1000)]
