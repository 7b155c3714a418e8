"""What MAVLink 2 signing costs the ground station's MAVLink layer, per frame and per vehicle.

No simulator, no sockets: CPU time (``time.process_time``) of ``MavlinkCodec.decode`` on the frames a
vehicle sends at benchmarks/gcs_scale.py's trimmed stream rates (LOCAL_POSITION_NED 50 Hz,
GLOBAL_POSITION_INT 5 Hz, SYS_STATUS / EXTENDED_SYS_STATE 2 Hz, GPS_RAW_INT / HEARTBEAT 1 Hz,
HOME_POSITION / BATTERY_STATUS 0.5 Hz) and of ``MavlinkCodec.encode`` on what the ground station sends
(SET_POSITION_TARGET_LOCAL_NED 50 Hz, HEARTBEAT 1 Hz), unsigned and signed with one key (the
vehicle's frames signed by a pymavlink signer, checked by the codec). It isolates the cost of the
signatures from the load of a shared machine; the whole program's figures with signing on and
off come from ``benchmarks/gcs_scale.py --sides start,start-signed``.

Reproduce:  python benchmarks/signing_cost.py [--seconds 20]
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import secrets
import time
from collections.abc import Sequence
from typing import Any

from swarmgcs.mavlink.codec import MavlinkCodec, mavlink2
from swarmgcs.mavlink.keys import signing_timestamp_now

RX_HZ = {"LOCAL_POSITION_NED": 50.0, "GLOBAL_POSITION_INT": 5.0, "SYS_STATUS": 2.0, "EXTENDED_SYS_STATE": 2.0,
         "GPS_RAW_INT": 1.0, "HEARTBEAT": 1.0, "HOME_POSITION": 0.5, "BATTERY_STATUS": 0.5}
TX_HZ = {"SET_POSITION_TARGET_LOCAL_NED": 50.0, "HEARTBEAT": 1.0}


def _rx_message(name: str, k: int) -> Any:
    m = mavlink2
    return {
        "LOCAL_POSITION_NED": lambda: m.MAVLink_local_position_ned_message(k, 1.0 + k * 1e-3, 2.0, -5.0, 0.5, 0.1, 0.0),
        "GLOBAL_POSITION_INT": lambda: m.MAVLink_global_position_int_message(k, 473977420, 85455940, 493000, 5000,
                                                                             50, 10, 0, 9000),
        "SYS_STATUS": lambda: m.MAVLink_sys_status_message(0x2F, 0x2F, 0x2F, 500, 16000, 1200, 80, 0, 0, 0, 0, 0, 0),
        "EXTENDED_SYS_STATE": lambda: m.MAVLink_extended_sys_state_message(0, 2),
        "GPS_RAW_INT": lambda: m.MAVLink_gps_raw_int_message(k, 3, 473977420, 85455940, 493000, 100, 100, 50, 9000, 12),
        "HEARTBEAT": lambda: m.MAVLink_heartbeat_message(2, 12, 157, 393216, 4, 3),
        "HOME_POSITION": lambda: m.MAVLink_home_position_message(473977420, 85455940, 488000, 0, 0, 0,
                                                                 [1, 0, 0, 0], 0, 0, 0),
        "BATTERY_STATUS": lambda: m.MAVLink_battery_status_message(0, 1, 1, 2500, [4100] * 10, 1200, -1, -1, 80),
    }[name]()


def _tx_message(name: str) -> Any:
    if name == "HEARTBEAT":
        return mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    return mavlink2.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b110111000111, 0, 0, 0,
                                                                  1.0, 0.5, 0.0, 0, 0, 0, 0, 0)


def measure(seconds: float, signed: bool) -> dict[str, float]:
    """CPU µs per frame in and out, and % of one core per vehicle, for ``seconds`` of one vehicle's traffic."""
    key = secrets.token_bytes(32)
    vehicle = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = MavlinkCodec()
    if signed:
        s = vehicle.signing
        s.secret_key, s.sign_outgoing, s.link_id, s.timestamp = key, True, 0, signing_timestamp_now()
        gcs.enable_signing(key, link_id=0, accept_unsigned=lambda mid: mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT)
    frames = [bytes(_rx_message(name, k).pack(vehicle)) for name, hz in RX_HZ.items() for k in range(int(hz * seconds))]
    t = time.process_time()
    accepted = sum(len(gcs.decode(f)) for f in frames)
    rx_s = time.process_time() - t
    if accepted != len(frames):
        raise RuntimeError(f"{len(frames) - accepted} of {len(frames)} frames refused: {gcs.signing_rejected}")
    out = [_tx_message(name) for name, hz in TX_HZ.items() for _ in range(int(hz * seconds))]
    t = time.process_time()
    for msg in out:
        gcs.encode(msg)
    tx_s = time.process_time() - t
    return {"rx_us_per_frame": 1e6 * rx_s / len(frames), "tx_us_per_frame": 1e6 * tx_s / len(out),
            "pct_core_per_vehicle": 100.0 * (rx_s + tx_s) / seconds}


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of one vehicle's traffic per side")
    args = ap.parse_args(argv)
    res = {side: measure(args.seconds, side == "signed") for side in ("unsigned", "signed", "unsigned_again")}
    base = (res["unsigned"]["pct_core_per_vehicle"] + res["unsigned_again"]["pct_core_per_vehicle"]) / 2
    extra = res["signed"]["pct_core_per_vehicle"] - base
    for side, r in res.items():
        print(f"{side:15s} rx {r['rx_us_per_frame']:6.2f} µs/frame  tx {r['tx_us_per_frame']:6.2f} µs/frame  "
              f"{r['pct_core_per_vehicle']:.4f} % of a core per vehicle (codec only)")
    print(f"signing adds {extra:.4f} % of a core per vehicle to the codec ({100 * extra / base:.1f} % of its cost)")
    print(json.dumps({"benchmark": "signing_cost", "seconds": args.seconds, "results": res,
                      "signing_extra_pct_core_per_vehicle": extra}))


if __name__ == "__main__":
    main()
