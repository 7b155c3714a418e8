"""PX4's parameter protocol on a vehicle's links: PARAM_REQUEST_LIST / _READ / PARAM_SET, _HASH_CHECK.

Owns the wire side of ``sitl_stub.params.ParamStore``: values and indices on the wire, the
``_HASH_CHECK`` value (UINT32, index -1) sent first on a list so that a ground station can use its
cache (and stop the list with it when MAV_HASH_CHK_EN = 1), the paced list (``send_params_step``,
a few PARAM_VALUEs per world tick; a new request restarts it), and the PARAM_SET echo on every
link. Handlers take the vehicle endpoint they serve.
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.wire import COMPID

if TYPE_CHECKING:
    from sitl_stub.endpoint import VehicleEndpoint
    from sitl_stub.link import Link, LinkKind

__all__ = ["on_param_request_list", "on_param_request_read", "on_param_set", "send_params_step"]

_PARAMS_PER_TICK = 4
_HASH_PARAM = "_HASH_CHECK"
_MAV_PARAM_TYPE_UINT32 = 5


def _param_target_ok(ep: VehicleEndpoint, msg: mavlink2.MAVLink_message) -> bool:
    return bool(msg.target_system == ep.sysid and msg.target_component in (COMPID, 0))


def _param_value(ep: VehicleEndpoint, name: str) -> mavlink2.MAVLink_message:
    value, ptype = ep.params.wire_value(name)
    return mavlink2.MAVLink_param_value_message(name.encode(), value, ptype, ep.params.count,
                                                ep.params.index(name))


def _hash_value(ep: VehicleEndpoint) -> mavlink2.MAVLink_message:
    """PX4's ``_HASH_CHECK`` PARAM_VALUE: UINT32 hash, index -1 (65535 on the wire)."""
    h = ep.params.hash_check()
    value = struct.unpack("<f", struct.pack("<I", h))[0]
    return mavlink2.MAVLink_param_value_message(_HASH_PARAM.encode(), value, _MAV_PARAM_TYPE_UINT32,
                                                ep.params.count, 65535)


def on_param_request_list(ep: VehicleEndpoint, msg: mavlink2.MAVLink_message, link: Link) -> None:
    if _param_target_ok(ep, msg):
        # PX4: the hash first, so that a ground station can use its cache; a restart skips it
        link.param_cursor = -1 if link.param_cursor is None else 0
        ep.hub.param_senders.add((ep.index, link.kind))


def on_param_request_read(ep: VehicleEndpoint, msg: mavlink2.MAVLink_message, link: Link) -> None:
    if not _param_target_ok(ep, msg):
        return
    name: str | None
    if msg.param_index >= 0:
        name = ep.params.name_at(msg.param_index)
    else:
        raw = msg.param_id
        name = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")
        if name == _HASH_PARAM:
            link.send(_hash_value(ep))
            return
        if ep.params.spec(name) is None:
            name = None
    if name is not None:
        link.send(_param_value(ep, name))


def on_param_set(ep: VehicleEndpoint, msg: mavlink2.MAVLink_message, link: Link) -> None:
    if not _param_target_ok(ep, msg):
        return
    raw = msg.param_id
    name = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")
    if name == _HASH_PARAM:  # the ground station's cache matches: stop the list (MAV_HASH_CHK_EN)
        if ep.params.get_int("MAV_HASH_CHK_EN") == 1:
            link.param_cursor = None
        return
    err = ep.params.handle_set(name, float(msg.param_value), int(msg.param_type))
    if err is not None:
        ep.statustext(3, err)
        return
    # echoed on every link, like PX4's parameter update broadcast
    pv = _param_value(ep, name)
    for lk in ep.links.values():
        lk.send(pv)


def send_params_step(ep: VehicleEndpoint, kind: LinkKind) -> bool:
    """Send the next paced PARAM_VALUEs of a PARAM_REQUEST_LIST; False when done."""
    link = ep.links[kind]
    cur = link.param_cursor
    if cur is None:
        return False
    if cur == -1:
        link.send(_hash_value(ep))
        cur = 0
    for _ in range(_PARAMS_PER_TICK):
        name = ep.params.name_at(cur)
        if name is None:
            link.param_cursor = None
            return False
        link.send(_param_value(ep, name))
        cur += 1
    link.param_cursor = cur
    return True
