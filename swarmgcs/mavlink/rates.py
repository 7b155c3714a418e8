"""What the ground station reads of a vehicle's MAVLink, and the stream rates it asks for.

PX4's onboard link (14540+i) streams ~400 messages/s per vehicle (docs/px4.md); the ground station
turns 14 message types into state or protocol (``USED_MESSAGE_IDS``). With ``[mavlink] streams =
"used"`` (the default) it

- asks each vehicle, once its first HEARTBEAT is in, for the streams it reads at the rates it needs
  and stops the others (:func:`stream_plan`, sent by :func:`request_streams` with
  MAV_CMD_SET_MESSAGE_INTERVAL, as QGroundControl and MAVSDK set rates): a background task per
  vehicle, every try bounded, a refusal (FAILED, UNSUPPORTED: PX4 fails unknown streams) or a
  vehicle that never answers logged once and never in the way of preflight or flight;
- skips undecoded every frame whose message id it does not read (``MavlinkCodec.decode(...,
  wanted=...)``), whatever the vehicle still sends.

``streams = "all"`` leaves the vehicle's streams as they are and decodes every frame.

Rates are in the vehicle's time (PX4 lockstep SITL and the bundled simulator count intervals in
simulated time), so they do not depend on the simulator's speed factor.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Final

from swarmgcs.mavlink.codec import mavlink2
from swarmgcs.mavlink.commands import CommandError, CommandPolicy, CommandTimeout, LinkClosed, result_name

if TYPE_CHECKING:
    from swarmgcs.mavlink.vehicle import VehicleLink

__all__ = [
    "STOPPED_STREAMS",
    "STREAMS_CHOICES",
    "USED_MESSAGE_IDS",
    "message_ids",
    "request_streams",
    "stream_plan",
]

_log = logging.getLogger("swarmgcs.mavlink.link")

STREAMS_CHOICES: Final = ("used", "all")
"""``[mavlink] streams``: ask for (and decode) only what is used, or leave PX4's streams alone."""

m = mavlink2
USED_MESSAGE_IDS: Final[frozenset[int]] = frozenset({
    m.MAVLINK_MSG_ID_HEARTBEAT,  # link, mode, armed (swarmgcs/mavlink/vehicle_telemetry.py)
    m.MAVLINK_MSG_ID_SYS_STATUS,  # pre-arm health, battery fallback
    m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,  # landed state
    m.MAVLINK_MSG_ID_LOCAL_POSITION_NED,  # the control loop's position and velocity
    m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,  # state.global_position (gated)
    m.MAVLINK_MSG_ID_ATTITUDE,  # the live view's heading (swarmgcs/liveview/snapshot.py)
    m.MAVLINK_MSG_ID_GPS_RAW_INT,  # 3D fix before arming
    m.MAVLINK_MSG_ID_HOME_POSITION,  # home, the take-off altitude
    m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,  # the vehicle's local frame
    m.MAVLINK_MSG_ID_BATTERY_STATUS,  # battery
    m.MAVLINK_MSG_ID_STATUSTEXT,  # console, preflight report
    m.MAVLINK_MSG_ID_AUTOPILOT_VERSION,  # capabilities
    m.MAVLINK_MSG_ID_COMMAND_ACK,  # the command protocol
    m.MAVLINK_MSG_ID_PARAM_VALUE,  # param_get / param_set
})
"""Every message id the ground station reads from a vehicle link (state handlers, the command and
parameter protocols). A subscription or ``request_message`` adds its own ids while it lasts."""

STOPPED_STREAMS: Final[tuple[int, ...]] = (
    m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,  # 50 Hz on PX4's onboard link
    m.MAVLINK_MSG_ID_HIGHRES_IMU,  # 50 Hz
    m.MAVLINK_MSG_ID_ODOMETRY,  # 30 Hz
    m.MAVLINK_MSG_ID_ALTITUDE,  # 10 Hz
    m.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    m.MAVLINK_MSG_ID_DISTANCE_SENSOR,
    m.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    m.MAVLINK_MSG_ID_TIMESYNC,
    m.MAVLINK_MSG_ID_VFR_HUD,
    m.MAVLINK_MSG_ID_ESTIMATOR_STATUS,  # 1 Hz
    m.MAVLINK_MSG_ID_OPEN_DRONE_ID_LOCATION,
    m.MAVLINK_MSG_ID_OPEN_DRONE_ID_SYSTEM,
    m.MAVLINK_MSG_ID_PING,
    m.MAVLINK_MSG_ID_SCALED_PRESSURE,
    m.MAVLINK_MSG_ID_SYSTEM_TIME,
    m.MAVLINK_MSG_ID_VIBRATION,  # 0.5 Hz
)
"""PX4 v1.16's onboard-link streams nothing on the ground station reads (docs/px4.md), each of which
PX4 v1.16 SITL stops when asked (measured). MISSION_CURRENT (1 Hz) is not among them: PX4 answers
FAILED for it. It, PX4's CURRENT_MODE, LINK_NODE_STATUS, TIME_ESTIMATE_TO_TARGET and EVENT (not in
pymavlink's dialect) are left running and skipped undecoded."""

ATTITUDE_HZ: Final = 5.0
"""The live view's heading: it redraws at 10 Hz; a heading 0.2 s old is drawn a few degrees off."""
GLOBAL_POSITION_HZ: Final = 5.0
"""Only gated into state (nothing steers on it): PX4's rate on its GCS link."""
GPS_RAW_HZ: Final = 2.0
"""Read for the 3D fix before arming."""
MAX_STREAM_HZ: Final = 250.0
"""PX4 SITL's (and the bundled simulator's) 250 Hz loop: no stream runs faster."""


def stream_plan(control_rate_hz: float) -> tuple[tuple[int, float], ...]:
    """(message id, rate in Hz of vehicle time; 0 = stop) to ask a vehicle for: LOCAL_POSITION_NED
    at the control rate (one fresh position per tick; PX4 sends 30 Hz), ATTITUDE,
    GLOBAL_POSITION_INT and GPS_RAW_INT at what their readers need, :data:`STOPPED_STREAMS` off.
    SYS_STATUS, EXTENDED_SYS_STATE (5 Hz), HOME_POSITION and BATTERY_STATUS (0.5 Hz) keep PX4's
    rates; HEARTBEAT cannot be changed."""
    if not (math.isfinite(control_rate_hz) and control_rate_hz > 0):
        raise ValueError(f"control_rate_hz must be finite and > 0, got {control_rate_hz!r}")
    return (
        (m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, min(float(control_rate_hz), MAX_STREAM_HZ)),
        (m.MAVLINK_MSG_ID_ATTITUDE, ATTITUDE_HZ),
        (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, GLOBAL_POSITION_HZ),
        (m.MAVLINK_MSG_ID_GPS_RAW_INT, GPS_RAW_HZ),
        *((msg_id, 0.0) for msg_id in STOPPED_STREAMS),
    )


_NAME_TO_ID: Final[dict[str, int]] = {cls.msgname: int(msg_id) for msg_id, cls in mavlink2.mavlink_map.items()}


def message_ids(types: Sequence[str] | frozenset[str]) -> frozenset[int] | None:
    """The ids of message type names (``"ATTITUDE_QUATERNION"``, ``"UNKNOWN_410"``); None (every
    id) if one is not a name the dialect knows."""
    ids: set[int] = set()
    for name in types:
        if name in _NAME_TO_ID:
            ids.add(_NAME_TO_ID[name])
        elif name.startswith("UNKNOWN_") and name[8:].isdigit():
            ids.add(int(name[8:]))
        else:
            return None
    return frozenset(ids)


STREAM_POLICY: Final = CommandPolicy(timeout_s=0.5, retries=2, duplicate_ack_window_s=0.0)
"""Per SET_MESSAGE_INTERVAL: three tries of 0.5 s (wall time: link latency does not scale), the next
one sent as soon as this one is answered: PX4 ACKs SET_MESSAGE_INTERVAL once (only DO_SET_MODE
twice), so the quiet time kept for DO_SET_MODE's second ACK (50 ms, 21 × 50 ms of a plan) is not
waited; a late ACK of a retried try could at worst label the next command's result."""
GIVE_UP_AFTER_TIMEOUTS: Final = 2
"""Consecutive commands with no ACK at all after which a vehicle's stream setup stops."""


async def request_streams(
    link: VehicleLink, plan: Sequence[tuple[int, float]], *, policy: CommandPolicy = STREAM_POLICY
) -> dict[int, str]:
    """Send ``plan`` to ``link``'s autopilot, one SET_MESSAGE_INTERVAL after another; returns each
    id's result name (``ACCEPTED``, ``FAILED``, ``no ACK``…; ids not tried are absent). Never
    raises but for cancellation: refusals are logged once (one line per vehicle), a link that
    closes ends it, and after :data:`GIVE_UP_AFTER_TIMEOUTS` unanswered commands in a row the rest
    is not sent (the vehicle keeps its own streams: still correct, only dearer)."""
    results: dict[int, str] = {}
    timeouts = 0
    for msg_id, hz in plan:
        try:
            ack = await link.set_message_interval(msg_id, hz, policy=policy)
        except LinkClosed:
            break
        except CommandTimeout as err:
            results[msg_id] = result_name(err.result)
            timeouts += 1
            if timeouts >= GIVE_UP_AFTER_TIMEOUTS:
                break
            continue
        except CommandError as err:
            results[msg_id] = result_name(err.result)
            timeouts = 0
            continue
        results[msg_id] = result_name(ack.result)
        timeouts = 0
    refused = {k: v for k, v in results.items() if v != "ACCEPTED"}
    if refused or len(results) < len(plan):
        _log.warning(
            "%s: stream rates: %d of %d set; refused %s%s (the vehicle keeps those streams; frames "
            "nothing reads are skipped undecoded)",
            link.name, len(results) - len(refused), len(plan),
            ", ".join(f"{_name(k)}: {v}" for k, v in refused.items()) or "none",
            "; gave up (no ACK)" if len(results) < len(plan) else "",
        )
    else:
        _log.info("%s: stream rates set (%d SET_MESSAGE_INTERVAL accepted)", link.name, len(results))
    return results


def _name(msg_id: int) -> str:
    cls = mavlink2.mavlink_map.get(msg_id)
    return str(cls.msgname) if cls is not None else str(msg_id)
