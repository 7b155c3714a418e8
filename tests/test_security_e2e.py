"""A flight whose Zenoh links are mutually authenticated: ``swarmgcs start`` of the quickstart
mission with ``[zenoh] tls`` and user/password; the bundled simulator (its child) gets the same
credentials (sitl-stub --zenoh-auth-from-mission) and listens on ``tls/``. Mid-flight, a holder of
a valid certificate and password publishes ``target/truth`` 40 m off under its own ``sender``, and
a node with a certificate of another CA tries to connect: the fleet captures the genuine target,
and summary.json ``security`` reports the authenticated link and the rejected samples.

Run under the flight lock: ``flock /tmp/swarmgcs-e2e.lock pytest -q tests/test_security_e2e.py``.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh
from conftest import COMPLETE_TABLES, Pki, e2e_mission, flying

from swarmgcs import schema
from swarmgcs.bus import zenoh_config
from swarmgcs.config import Zenoh

pytestmark = [pytest.mark.e2e, pytest.mark.network]


def test_flight_over_mutual_tls_and_passwords_captures_and_rejects_forgers(
    pki: Pki, rogue_pki: Pki, tmp_path: Path
) -> None:
    users = tmp_path / "zenoh-users.txt"
    users.write_text("gcs:gcs-zenoh-secret\n")
    users.chmod(0o600)
    pw = tmp_path / "gcs.pass"
    pw.write_text("gcs-zenoh-secret\n")
    pw.chmod(0o600)
    zt = {
        "tls": {"root_ca": str(pki.ca), "cert": str(pki.cert("gcs")), "key": str(pki.key("gcs"))},
        "user": "gcs", "password_file": "gcs.pass", "users_file": "zenoh-users.txt",  # beside the mission
    }
    mission = e2e_mission(tmp_path / "mission.toml", zenoh=zt,
                          control={**COMPLETE_TABLES["control"], "duration_s": 40.0})
    prefix = "swarm/quickstart"
    with flying(mission, tmp_path / "runs") as fl:
        fl.wait_simulator()
        up = fl.child.wait_line(r"zenoh (tls/127\.0\.0\.1:\d+)", 1.0)
        assert up is not None, fl.child.tail()
        ep = up.group(1)
        # a node holding a certificate of the CA and a password (a compromised companion computer)
        forger_sec = Zenoh.model_validate({
            "tls": {"root_ca": str(pki.ca), "cert": str(pki.cert("forger")), "key": str(pki.key("forger"))},
            "user": "gcs", "password": "gcs-zenoh-secret"})
        rogue_sec = Zenoh.model_validate({
            "tls": {"root_ca": str(rogue_pki.ca), "cert": str(rogue_pki.cert("sitl")),
                    "key": str(rogue_pki.key("sitl"))}, "user": "gcs", "password": "gcs-zenoh-secret"})
        forger = zenoh.open(zenoh_config([], [ep], security=forger_sec))
        rogue = zenoh.open(zenoh_config([], [ep], security=rogue_sec))
        try:
            fpub = forger.declare_publisher(schema.key_target_truth(prefix))
            rpub = rogue.declare_publisher(schema.key_target_truth(prefix))
            fl.wait_all_capturing(90.0)
            # forge for a few seconds of the capture, stamped like the simulator (t_s far ahead
            # would be rejected as "future" instead: the sender check must do it on its own)
            deadline = time.monotonic() + 4.0
            k = 0
            while time.monotonic() < deadline:
                k += 1
                for pub, sender in ((fpub, "forger"), (rpub, "sitl_stub")):
                    pub.put(schema.encode(schema.TargetTruth(
                        t_s=0.0, sender=sender, pos_enu_m=(40.0, 0.0, 5.0), vel_enu_m_s=(0.0, 0.0, 0.0),
                        acc_enu_m_s2=(0.0, 0.0, 0.0))))
                time.sleep(0.05)  # 20 Hz, the simulator's truth rate
            assert rogue.info.peers_zid() == []
            assert forger.info.peers_zid() != []
        finally:
            forger.close()
            rogue.close()
        code, summary = fl.finish(180.0)
    assert code == 0, summary
    assert summary["captured"] and summary["distancing_violations"] == 0
    assert summary["judged_on"] == "truth"
    sec = summary["security"]["zenoh"]
    assert sec["tls"] and sec["usrpwd"] and sec["accepts_users"]
    rejected = sec["rejected_by_sender"].get(schema.key_target_truth(prefix), {})
    assert rejected.get("forger", 0) > 0, sec
    assert "sitl_stub" not in rejected  # the genuine simulator's samples all passed
