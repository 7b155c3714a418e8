"""``swarmgcs keys provision MISSION``: give every vehicle of a mission its signing key (SETUP_SIGNING).

Per vehicle: if it already answers signed with the key, nothing to do; else its heartbeat is
awaited on an unsigned connection, and an armed vehicle is refused (PX4 ignores SETUP_SIGNING while
armed); SETUP_SIGNING (key, timestamp) goes to it, unsigned (PX4 and sitl_stub accept it unsigned on
a vehicle without a key, and only signed with the current key afterwards); then a signed
heartbeat from it within the timeout confirms that the key took. The key is never printed.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass

from swarmgcs.mavlink.codec import mavlink2
from swarmgcs.mavlink.connection import MavlinkConnection
from swarmgcs.mavlink.keys import SigningTimestamp
from swarmgcs.mavlink.types import WaitTimeout

__all__ = ["ProvisionResult", "provision_vehicle"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ProvisionResult:
    ok: bool
    detail: str


async def _signed_reply(url: str, sysid: int, key: bytes, stamp: SigningTimestamp, timeout_s: float) -> bool:
    async with MavlinkConnection(url, sysids=[sysid], signing_key=key, signing_timestamp=stamp.start(),
                                 heartbeat_hz=1.0) as conn:
        try:
            await conn.wait_vehicle(sysid, timeout_s=timeout_s)
            return True
        except WaitTimeout:
            return False
        finally:
            stamp.save(conn.codec.signing_timestamp)


async def provision_vehicle(url: str, sysid: int, key: bytes, stamp: SigningTimestamp, *,
                            timeout_s: float = 5.0) -> ProvisionResult:
    """Provision one vehicle (see the module docstring)."""
    if await _signed_reply(url, sysid, key, stamp, timeout_s):
        return ProvisionResult(True, "already signs with this key")
    async with MavlinkConnection(url, sysids=[sysid], heartbeat_hz=1.0) as conn:
        try:
            v = await conn.wait_vehicle(sysid, timeout_s=timeout_s)
        except WaitTimeout:
            return ProvisionResult(False, f"no heartbeat from sysid {sysid} within {timeout_s} s")
        if v.state.armed:
            return ProvisionResult(False, "armed: refused (a vehicle takes a new key only on the ground, disarmed)")
        msg = mavlink2.MAVLink_setup_signing_message(sysid, conn.autopilot_component_id, key, stamp.start())
        with contextlib.suppress(Exception):
            conn.send_message(msg, v.address)
    if await _signed_reply(url, sysid, key, stamp, timeout_s):
        return ProvisionResult(True, "key set (signed heartbeat received)")
    return ProvisionResult(False, "sent SETUP_SIGNING but no signed reply: does it hold another key?")
