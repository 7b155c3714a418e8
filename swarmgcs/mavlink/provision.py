"""``swarmgcs keys provision MISSION``: give every vehicle of a mission its signing key (SETUP_SIGNING).

Per vehicle, as PX4 takes a key (its mavlink_sign_control; docs/security.md "Keys"):

1. if the vehicle already answers signed with the mission's key, there is nothing to do;
2. else, if it answers signed with one of the *current* keys given (``--current-key``, key
   rotation), SETUP_SIGNING with the new key goes to it **signed with that current key** (a vehicle
   that holds a key takes a new one only from a frame signed with the key it holds);
3. else its heartbeat is awaited on an unsigned connection and SETUP_SIGNING goes unsigned (a
   vehicle without a key takes the first one unsigned).

An armed vehicle is refused in steps 2 and 3 (PX4 ignores SETUP_SIGNING while armed: a key is
changed on the ground only). Then a heartbeat signed with the new key, within the timeout,
confirms that the key took. The key is never printed; only paths are.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass

from swarmgcs.mavlink.codec import mavlink2
from swarmgcs.mavlink.connection import MavlinkConnection
from swarmgcs.mavlink.keys import SigningTimestamp
from swarmgcs.mavlink.types import WaitTimeout

__all__ = ["ProvisionResult", "provision_vehicle"]

_log = logging.getLogger(__name__)

# The provisioning tool's own signing link id: a replay stream apart from a flying ground station's
# (link ids 0, 1, ... per connection; the vehicle keeps one timestamp per (link id, sysid, compid)).
LINK_ID = 255
_ARMED = "armed: refused (a vehicle takes a new key only on the ground, disarmed)"


@dataclass(frozen=True, slots=True)
class ProvisionResult:
    ok: bool
    detail: str


async def _signed_reply(url: str, sysid: int, key: bytes, stamp: SigningTimestamp, timeout_s: float) -> bool:
    async with MavlinkConnection(url, sysids=[sysid], signing_key=key, signing_timestamp=stamp.start(),
                                 signing_link_id=LINK_ID, heartbeat_hz=1.0) as conn:
        try:
            await conn.wait_vehicle(sysid, timeout_s=timeout_s)
            return True
        except WaitTimeout:
            return False
        finally:
            stamp.save(conn.codec.signing_timestamp)


async def _send_setup_signing(url: str, sysid: int, key: bytes, stamp: SigningTimestamp, timeout_s: float,
                              signer: tuple[bytes, SigningTimestamp] | None) -> ProvisionResult | None:
    """SETUP_SIGNING(key) to ``sysid``, signed with ``signer``'s key (or unsigned); a result if it was not sent."""
    old_key, old_stamp = signer if signer is not None else (None, None)
    async with MavlinkConnection(url, sysids=[sysid], heartbeat_hz=1.0, signing_key=old_key, signing_link_id=LINK_ID,
                                 signing_timestamp=old_stamp.start() if old_stamp is not None else None) as conn:
        try:
            try:
                v = await conn.wait_vehicle(sysid, timeout_s=timeout_s)
            except WaitTimeout:
                return ProvisionResult(False, f"no heartbeat from sysid {sysid} within {timeout_s} s")
            if v.state.armed:
                return ProvisionResult(False, _ARMED)
            msg = mavlink2.MAVLink_setup_signing_message(sysid, conn.autopilot_component_id, key, stamp.start())
            with contextlib.suppress(Exception):
                conn.send_message(msg, v.address)
        finally:
            if old_stamp is not None:
                old_stamp.save(conn.codec.signing_timestamp)
    return None


async def provision_vehicle(url: str, sysid: int, key: bytes, stamp: SigningTimestamp, *,
                            timeout_s: float = 5.0,
                            current_keys: Sequence[tuple[bytes, SigningTimestamp]] = ()) -> ProvisionResult:
    """Provision one vehicle (see the module docstring). ``current_keys``: (key, its timestamp) the
    vehicle may hold now (key rotation); tried in order."""
    if await _signed_reply(url, sysid, key, stamp, timeout_s):
        return ProvisionResult(True, "already signs with this key")
    signer: tuple[bytes, SigningTimestamp] | None = None
    for k, (old, old_stamp) in enumerate(current_keys):
        if old != key and await _signed_reply(url, sysid, old, old_stamp, timeout_s):
            signer = (old, old_stamp)
            _log.info("sysid %d signs with current key %d: SETUP_SIGNING signed with it", sysid, k)
            break
    refused = await _send_setup_signing(url, sysid, key, stamp, timeout_s, signer)
    if refused is not None:
        return refused
    if await _signed_reply(url, sysid, key, stamp, timeout_s):
        how = "rotated from the current key" if signer is not None else "key set"
        return ProvisionResult(True, f"{how} (signed heartbeat received)")
    if signer is not None:
        return ProvisionResult(False, "sent SETUP_SIGNING signed with its current key, but no reply signed "
                                      "with the new key")
    return ProvisionResult(False, "sent SETUP_SIGNING but no signed reply: does it hold another key? "
                                  "(give it with --current-key PATH)")
