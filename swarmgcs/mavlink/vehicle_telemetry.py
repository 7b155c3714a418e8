"""The telemetry a vehicle link keeps: one handler per MAVLink message type that becomes state
(HEARTBEAT, SYS_STATUS, positions, attitude, GPS, home and origin, battery, STATUSTEXT,
AUTOPILOT_VERSION), each turning one already-gated message into its typed record
(``swarmgcs/mavlink/types.py``). :class:`~swarmgcs.mavlink.vehicle.VehicleLink` routes each
message here (``HANDLERS``) after the address pin and the plausibility gate."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

from swarmgcs.mavlink.autopilot import Autopilot, autopilot_for
from swarmgcs.mavlink.types import (
    _UINT16_MAX,
    Attitude,
    Battery,
    GlobalPosition,
    GpsGlobalOrigin,
    GpsRaw,
    Heartbeat,
    HomePosition,
    LandedState,
    LocalPositionNed,
    MavMessage,
    StatusText,
    SysStatus,
)

if TYPE_CHECKING:
    from swarmgcs.mavlink.connection import MavlinkConnection

__all__ = ["HANDLERS", "VehicleTelemetry"]

_log = logging.getLogger("swarmgcs.mavlink.link")


class VehicleTelemetry:
    """The newest telemetry record of each handled type, for one vehicle (the module docstring)."""

    name: str
    autopilot: Autopilot
    _conn: MavlinkConnection

    def __init__(self) -> None:
        self._hb: Heartbeat | None = None
        self._hb_count = 0
        self._landed = LandedState.UNDEFINED
        self._local: LocalPositionNed | None = None
        self._global: GlobalPosition | None = None
        self._attitude: Attitude | None = None
        self._sys_status: SysStatus | None = None
        self._gps: GpsRaw | None = None
        self._home: HomePosition | None = None
        self._origin: GpsGlobalOrigin | None = None
        self._battery: Battery | None = None
        self._statustext: StatusText | None = None
        self.autopilot_version: MavMessage | None = None

    # Telemetry handlers: (self, msg, rx_t_s). Listed in HANDLERS below.
    def _on_heartbeat(self, m: MavMessage, t: float) -> None:
        prev = self._hb
        if prev is None:  # the firmware is known from the first heartbeat on (the gate pins its identity)
            self.autopilot = autopilot_for(int(m.autopilot))
        ap = self.autopilot
        hb = Heartbeat(
            mav_type=int(m.type),
            autopilot=int(m.autopilot),
            base_mode=int(m.base_mode),
            custom_mode=int(m.custom_mode),
            system_status=int(m.system_status),
            mode=ap.decode_mode(int(m.custom_mode)),
            armed=ap.is_armed(int(m.base_mode)),
            rx_t_s=t,
        )
        self._hb = hb
        self._hb_count += 1
        if prev is None:
            _log.info("%s: first heartbeat, mode %s, armed %s", self.name, hb.mode_name, hb.armed)
        elif prev.custom_mode != hb.custom_mode or prev.armed != hb.armed:
            _log.info("%s: mode %s → %s, armed %s → %s", self.name, prev.mode_name, hb.mode_name, prev.armed, hb.armed)
        self._conn._notify()

    def _on_sys_status(self, m: MavMessage, t: float) -> None:
        voltage = None if int(m.voltage_battery) == _UINT16_MAX else int(m.voltage_battery) / 1000.0
        current = None if int(m.current_battery) < 0 else int(m.current_battery) / 100.0
        remaining = None if int(m.battery_remaining) < 0 else int(m.battery_remaining)
        self._sys_status = SysStatus(
            sensors_present=int(m.onboard_control_sensors_present),
            sensors_enabled=int(m.onboard_control_sensors_enabled),
            sensors_health=int(m.onboard_control_sensors_health),
            load_pct=int(m.load) / 10.0,
            voltage_v=voltage,
            current_a=current,
            remaining_pct=remaining,
            rx_t_s=t,
        )
        if self._battery is None or self._battery.source == "SYS_STATUS":
            self._battery = Battery(voltage, current, remaining, "SYS_STATUS", t)

    def _on_extended_sys_state(self, m: MavMessage, t: float) -> None:
        value = int(m.landed_state)
        if value != 0:  # 0 = undefined: keep the previous value (MAVSDK)
            try:
                self._landed = LandedState(value)
            except ValueError:
                _log.debug("%s: unknown landed_state %d", self.name, value)

    def _on_local_position_ned(self, m: MavMessage, t: float) -> None:
        self._local = LocalPositionNed(
            time_boot_ms=int(m.time_boot_ms),
            pos_ned_m=(float(m.x), float(m.y), float(m.z)),
            vel_ned_m_s=(float(m.vx), float(m.vy), float(m.vz)),
            rx_t_s=t,
        )

    def _on_global_position_int(self, m: MavMessage, t: float) -> None:
        hdg = int(m.hdg)
        self._global = GlobalPosition(
            time_boot_ms=int(m.time_boot_ms),
            lat_deg=int(m.lat) * 1e-7,
            lon_deg=int(m.lon) * 1e-7,
            alt_amsl_m=int(m.alt) / 1000.0,
            rel_alt_m=int(m.relative_alt) / 1000.0,
            vel_ned_m_s=(int(m.vx) / 100.0, int(m.vy) / 100.0, int(m.vz) / 100.0),
            heading_deg=None if hdg == _UINT16_MAX else hdg / 100.0,
            rx_t_s=t,
        )

    def _on_attitude(self, m: MavMessage, t: float) -> None:
        self._attitude = Attitude(
            time_boot_ms=int(m.time_boot_ms),
            roll_rad=float(m.roll),
            pitch_rad=float(m.pitch),
            yaw_rad=float(m.yaw),
            rates_rad_s=(float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed)),
            rx_t_s=t,
        )

    def _on_gps_raw_int(self, m: MavMessage, t: float) -> None:
        sats = int(m.satellites_visible)
        eph = int(m.eph)
        self._gps = GpsRaw(
            time_usec=int(m.time_usec),
            fix_type=int(m.fix_type),
            satellites=None if sats == 255 else sats,
            lat_deg=int(m.lat) * 1e-7,
            lon_deg=int(m.lon) * 1e-7,
            alt_amsl_m=int(m.alt) / 1000.0,
            hdop=None if eph == _UINT16_MAX else eph / 100.0,
            rx_t_s=t,
        )

    def _on_home_position(self, m: MavMessage, t: float) -> None:
        self._home = HomePosition(
            lat_deg=int(m.latitude) * 1e-7,
            lon_deg=int(m.longitude) * 1e-7,
            alt_amsl_m=int(m.altitude) / 1000.0,
            pos_ned_m=(float(m.x), float(m.y), float(m.z)),
            rx_t_s=t,
        )

    def _on_gps_global_origin(self, m: MavMessage, t: float) -> None:
        self._origin = GpsGlobalOrigin(
            lat_deg=int(m.latitude) * 1e-7,
            lon_deg=int(m.longitude) * 1e-7,
            alt_amsl_m=int(m.altitude) / 1000.0,
            rx_t_s=t,
        )

    def _on_battery_status(self, m: MavMessage, t: float) -> None:
        if int(m.id) != 0 and self._battery is not None and self._battery.source == "BATTERY_STATUS":
            return  # track battery 0 only once it is known
        cells = [*m.voltages, *getattr(m, "voltages_ext", ())]
        total_mv = 0
        for i, mv in enumerate(cells):
            if mv == _UINT16_MAX or (i >= 10 and mv == 0):
                break
            total_mv += int(mv)
        current = int(m.current_battery)
        remaining = int(m.battery_remaining)
        self._battery = Battery(
            voltage_v=total_mv / 1000.0 if total_mv > 0 else None,
            current_a=None if current < 0 else current / 100.0,
            remaining_pct=None if remaining < 0 else remaining,
            source="BATTERY_STATUS",
            rx_t_s=t,
        )

    def _on_statustext(self, m: MavMessage, t: float) -> None:
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
        self._statustext = StatusText(severity=int(m.severity), text=text.rstrip("\x00"), rx_t_s=t)
        _log.info("%s: STATUSTEXT[%d] %s", self.name, self._statustext.severity, self._statustext.text)

    def _on_autopilot_version(self, m: MavMessage, t: float) -> None:
        self.autopilot_version = m



Handler = Callable[[VehicleTelemetry, MavMessage, float], None]
HANDLERS: Final[dict[str, Handler]] = {
    "HEARTBEAT": VehicleTelemetry._on_heartbeat,
    "SYS_STATUS": VehicleTelemetry._on_sys_status,
    "EXTENDED_SYS_STATE": VehicleTelemetry._on_extended_sys_state,
    "LOCAL_POSITION_NED": VehicleTelemetry._on_local_position_ned,
    "GLOBAL_POSITION_INT": VehicleTelemetry._on_global_position_int,
    "ATTITUDE": VehicleTelemetry._on_attitude,
    "GPS_RAW_INT": VehicleTelemetry._on_gps_raw_int,
    "HOME_POSITION": VehicleTelemetry._on_home_position,
    "GPS_GLOBAL_ORIGIN": VehicleTelemetry._on_gps_global_origin,
    "BATTERY_STATUS": VehicleTelemetry._on_battery_status,
    "STATUSTEXT": VehicleTelemetry._on_statustext,
    "AUTOPILOT_VERSION": VehicleTelemetry._on_autopilot_version,
}
"""Telemetry handled into state. Everything else is only counted (``message_counts``) and offered
to subscriptions: e.g. ATTITUDE_QUATERNION, HIGHRES_IMU, ODOMETRY, TIMESYNC, PING, VFR_HUD,
POSITION_TARGET_LOCAL_NED, PARAM_VALUE (matched by param_get/param_set), COMMAND_ACK (routed to
the command protocol), and PX4's EVENT (410, UNKNOWN_410 in this dialect)."""

