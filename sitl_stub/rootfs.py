"""What a vehicle's MAVLink FTP shows: PX4 v1.16 SITL's instance directory, and the component metadata.

PX4 SITL serves FTP from its working directory ``build/px4_sitl_default/rootfs/<instance>``; listed
on PX4 v1.16.0 SITL (SIH quadrotor) it holds, in this readdir order::

    /            log/  .  dataman  ..  parameters_backup.bson  parameters.bson  etc@  test_data@  eeprom/
    /etc         extras/  .  init.d/  ..  init.d-posix/
    /etc/extras  actuators.json.xz  .  component_general.json.xz  all_events.json.xz  parameters.json.xz  ..

(``etc`` and ``test_data`` are symlinks, which PX4's ListDirectory reports as skipped entries). The
stub keeps that tree and order, with its own contents: ``dataman`` is PX4's 1 208 528-byte file of
zeros (no mission stored), ``parameters.bson`` a BSON document of the vehicle's parameters that differ
from the table's defaults (as PX4 saves them), ``etc/extras/component_general.json.xz`` PX4's general
metadata (format of ``src/lib/component_information/generate_component_general.py``) listing only the
parameter metadata ``parameters.json.xz``, generated from the parameter table. The events and actuator
metadata, ``init.d`` scripts and logs are not provided (empty directories, files absent).

REQUEST_MESSAGE(COMPONENT_METADATA, 397) is answered as PX4's ``streams/COMPONENT_METADATA.hpp`` does:
uri ``mftp://etc/extras/component_general.json.xz`` and file_crc = CRC32 (PX4's) of the uncompressed
general JSON; REQUEST_MESSAGE(COMPONENT_INFORMATION, 395, deprecated by MAVLink but still served by
PX4 v1.16, ``streams/COMPONENT_INFORMATION.hpp``) with the same uri and CRC as its general metadata and
no peripherals metadata. pymavlink's dialects define neither message, so both are built here (crc_extra
182 and 0, as in PX4's generated ``mavlink_msg_component_metadata.h`` / ``_information.h``).
"""

from __future__ import annotations

import json
import lzma
import struct
from functools import cache
from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.ftp import VirtualFs, crc32_px4
from sitl_stub.params import ParamStore, ParamType, param_table

__all__ = ["ComponentInformationMessage", "ComponentMetadataMessage", "component_general", "px4_sitl_rootfs"]

_DATAMAN_BYTES = 1208528
GENERAL_URI = "mftp://etc/extras/component_general.json.xz"


def _xz(obj: object) -> bytes:
    return lzma.compress(json.dumps(obj, sort_keys=True).encode(), preset=9)


@cache
def parameters_metadata_xz() -> bytes:
    """PX4's parameter metadata (``parameters.json`` schema, version 1) for the table, xz-compressed."""
    specs, _ = param_table()
    params = []
    for s in specs:
        is_int = s.type is ParamType.INT32
        params.append({"name": s.name, "type": "Int32" if is_int else "Float",
                       "default": int(s.default) if is_int else s.default,
                       "group": s.name.split("_", 1)[0], "category": "Standard", "shortDesc": s.name})
    return _xz({"version": 1, "parameters": params})


@cache
def component_general() -> tuple[bytes, int]:
    """(component_general.json.xz, CRC32 of the uncompressed JSON) as PX4 builds and reports them."""
    general = {"version": 1, "metadataTypes": [
        {"type": 1, "uri": "mftp://etc/extras/parameters.json.xz", "fileCrc": crc32_px4(parameters_metadata_xz())},
    ]}
    raw = json.dumps(general, sort_keys=True).encode()
    return lzma.compress(raw, preset=9), crc32_px4(raw)


def _bson(params: ParamStore) -> bytes:
    """PX4's parameters.bson: int32 (0x10) and double (0x01) elements of the non-default values."""
    specs, _ = param_table()
    body = b""
    for s in specs:
        v = params[s.name]
        if v == s.default:
            continue
        key = s.name.encode() + b"\x00"
        if s.type is ParamType.INT32:
            body += b"\x10" + key + struct.pack("<i", int(v))
        else:
            body += b"\x01" + key + struct.pack("<d", v)
    return struct.pack("<i", len(body) + 5) + body + b"\x00"


def px4_sitl_rootfs(params: ParamStore) -> VirtualFs:
    fs = VirtualFs()
    fs.add_dir("log")
    fs.add_file("dataman", lambda: bytes(_DATAMAN_BYTES))
    fs.add_file("parameters_backup.bson", lambda: _bson(params))
    fs.add_file("parameters.bson", lambda: _bson(params))
    fs.add_dir("etc", listed_as_link=True)
    fs.add_dir("test_data", listed_as_link=True)
    fs.add_dir("eeprom")
    fs.set_order("", ["log", ".", "dataman", "..", "parameters_backup.bson", "parameters.bson", "etc", "test_data",
                      "eeprom"])
    fs.add_dir("etc/extras")
    fs.add_dir("etc/init.d")
    fs.add_dir("etc/init.d-posix")
    fs.set_order("etc", ["extras", ".", "init.d", "..", "init.d-posix"])
    fs.add_file("etc/extras/component_general.json.xz", component_general()[0])
    fs.add_file("etc/extras/parameters.json.xz", parameters_metadata_xz())
    fs.set_order("etc/extras", ["component_general.json.xz", ".", "parameters.json.xz", ".."])
    return fs


class ComponentMetadataMessage(mavlink2.MAVLink_message):
    """COMPONENT_METADATA (397), which pymavlink's ``common`` dialect does not define (crc_extra 182)."""

    id = 397
    msgname = "COMPONENT_METADATA"
    fieldnames: ClassVar[list[str]] = ["time_boot_ms", "file_crc", "uri"]
    ordered_fieldnames: ClassVar[list[str]] = ["time_boot_ms", "file_crc", "uri"]
    crc_extra = 182
    unpacker = struct.Struct("<II100s")

    def __init__(self, time_boot_ms: int, file_crc: int, uri: bytes) -> None:
        mavlink2.MAVLink_message.__init__(self, ComponentMetadataMessage.id, ComponentMetadataMessage.msgname)
        self._fieldnames = ComponentMetadataMessage.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.time_boot_ms = time_boot_ms
        self.file_crc = file_crc
        self.uri = uri

    def pack(self, mav: mavlink2.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.time_boot_ms, self.file_crc, self.uri)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class ComponentInformationMessage(mavlink2.MAVLink_message):
    """COMPONENT_INFORMATION (395), deprecated by COMPONENT_METADATA, not in pymavlink's dialects (crc_extra 0).

    Wire order (fields by size): time_boot_ms, general_metadata_file_crc, peripherals_metadata_file_crc,
    general_metadata_uri[100], peripherals_metadata_uri[100].
    """

    id = 395
    msgname = "COMPONENT_INFORMATION"
    fieldnames: ClassVar[list[str]] = ["time_boot_ms", "general_metadata_file_crc", "general_metadata_uri",
                                       "peripherals_metadata_file_crc", "peripherals_metadata_uri"]
    ordered_fieldnames: ClassVar[list[str]] = ["time_boot_ms", "general_metadata_file_crc",
                                               "peripherals_metadata_file_crc", "general_metadata_uri",
                                               "peripherals_metadata_uri"]
    crc_extra = 0
    unpacker = struct.Struct("<III100s100s")

    def __init__(self, time_boot_ms: int, general_metadata_file_crc: int, general_metadata_uri: bytes,
                 peripherals_metadata_file_crc: int = 0, peripherals_metadata_uri: bytes = b"") -> None:
        mavlink2.MAVLink_message.__init__(self, ComponentInformationMessage.id, ComponentInformationMessage.msgname)
        self._fieldnames = ComponentInformationMessage.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.time_boot_ms = time_boot_ms
        self.general_metadata_file_crc = general_metadata_file_crc
        self.general_metadata_uri = general_metadata_uri
        self.peripherals_metadata_file_crc = peripherals_metadata_file_crc
        self.peripherals_metadata_uri = peripherals_metadata_uri

    def pack(self, mav: mavlink2.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.time_boot_ms, self.general_metadata_file_crc,
                                     self.peripherals_metadata_file_crc, self.general_metadata_uri,
                                     self.peripherals_metadata_uri)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)
