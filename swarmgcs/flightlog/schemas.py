"""JSON Schemas of the flight log's topics (one per channel; Foxglove reads them)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_VEC3_OR_NULL = {"type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3}


def _obj(title: str, props: dict[str, Any], required: Sequence[str]) -> dict[str, Any]:
    return {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(required),
        "additionalProperties": True,
    }


_SCHEMAS: dict[str, dict[str, Any]] = {
    "swarmgcs.RunMeta": _obj(
        "swarmgcs.RunMeta",
        {
            "mission": {"type": "string"},
            "P": {"type": "array", "items": {"type": "array", "items": _NUM}},
            "c": _NUM,
            "alpha": _NUM,
            "dim": {"type": "integer", "enum": [2, 3]},
            "vehicles": {"type": "array", "items": {"type": "integer"}},
            "beta": _NUM,
            "gamma": _NUM,
            "control_rate_hz": _NUM,
            "setpoint_mode": {"type": "string"},
            "target_kind": {"type": "string"},
            "start_unix_s": _NUM,
        },
        ["mission", "P", "c", "alpha", "dim", "vehicles"],
    ),
    "swarmgcs.VehicleTelemetry": _obj(
        "swarmgcs.VehicleTelemetry",
        {
            "pos_enu_m": _VEC3,
            "vel_enu_m_s": _VEC3,
            "s": _NUM_OR_NULL,
            "mode": {"type": "string"},
            "armed": {"type": "boolean"},
            "mission_state": {"type": "string"},
            "link_age_s": _NUM,
            "battery": _NUM_OR_NULL,
        },
        ["pos_enu_m", "vel_enu_m_s"],
    ),
    "swarmgcs.Setpoint": _obj(
        "swarmgcs.Setpoint",
        {
            "vel_enu_m_s": _VEC3,
            "acc_enu_m_s2": _VEC3,
            "pos_enu_m": _VEC3_OR_NULL,
            "setpoint_mode": {"type": "string"},
            "limited": {"type": "boolean"},
        },
        ["vel_enu_m_s"],
    ),
    "swarmgcs.Monitor": _obj(
        "swarmgcs.Monitor",
        {
            "s": _NUM,
            "dist_target_m": _NUM,
            "min_separation_m": _NUM_OR_NULL,
            "distancing_ok": {"type": "boolean"},
            "containment_ok": {"type": "boolean"},
        },
        ["s"],
    ),
    "swarmgcs.TargetEstimate": _obj(
        "swarmgcs.TargetEstimate",
        {"target_pos_enu_m": _VEC3, "target_vel_enu_m_s": _VEC3, "target_acc_enu_m_s2": _VEC3},
        ["target_pos_enu_m"],
    ),
    "swarmgcs.Truth": _obj("swarmgcs.Truth", {"pos_enu_m": _VEC3, "vel_enu_m_s": _VEC3}, ["pos_enu_m"]),
    "swarmgcs.Event": _obj(
        "swarmgcs.Event",
        {"kind": {"type": "string"}, "vehicle": {"type": ["integer", "null"]}, "text": {"type": "string"}},
        ["kind"],
    ),
    "swarmgcs.Any": _obj("swarmgcs.Any", {}, []),
}

_TOPIC_SCHEMA: list[tuple[re.Pattern[str], str]] = [
    (re.compile(r"^/run/meta$"), "swarmgcs.RunMeta"),
    (re.compile(r"^/vehicle/[^/]+/telemetry$"), "swarmgcs.VehicleTelemetry"),
    (re.compile(r"^/vehicle/[^/]+/setpoint$"), "swarmgcs.Setpoint"),
    (re.compile(r"^/vehicle/[^/]+/monitor$"), "swarmgcs.Monitor"),
    (re.compile(r"^/vehicle/[^/]+/estimate$"), "swarmgcs.TargetEstimate"),
    (re.compile(r"^/(vehicle/[^/]+|target)/truth$"), "swarmgcs.Truth"),
    (re.compile(r"^/events$"), "swarmgcs.Event"),
]


def schema_for_topic(topic: str) -> tuple[str, dict[str, Any]]:
    """(schema name, JSON Schema) registered for ``topic`` (``swarmgcs.Any`` when unknown)."""
    for pat, name in _TOPIC_SCHEMA:
        if pat.match(topic):
            return name, _SCHEMAS[name]
    return "swarmgcs.Any", _SCHEMAS["swarmgcs.Any"]

