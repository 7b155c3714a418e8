"""A flight whose links are authenticated: ``swarmgcs start`` of the quickstart mission with
``[zenoh] tls`` and user/password, and ``[mqtt]`` over TLS with a password to a Mosquitto started
by the test (a certificate made in the test, the ACL of docs/telemetry.md). The bundled simulator
(its child) gets the same Zenoh credentials (sitl-stub --zenoh-auth-from-mission) and listens on
``tls/``. Mid-flight, a holder of a valid certificate and password publishes ``target/truth`` 40 m
off under its own ``sender``, a node with a certificate of another CA tries to connect, the
read-only dashboard account sends ``land`` and the operator a ``resume``: the fleet captures the
genuine target without landing, only the operator's command is acknowledged, and summary.json
``security`` reports the authenticated links and the rejected samples.

Run under the flight lock: ``flock /tmp/swarmgcs-e2e.lock pytest -q tests/test_security_e2e.py``.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh
from conftest import (
    COMPLETE_TABLES,
    DASH_PASS,
    DASH_USER,
    Broker,
    MqttRecorder,
    Pki,
    e2e_mission,
    flying,
    mqtt_acl,
    needs_mosquitto,
    topic_json,
    unique_prefix,
)

from swarmgcs import schema
from swarmgcs.bus import zenoh_config
from swarmgcs.config import Zenoh

pytestmark = [pytest.mark.e2e, pytest.mark.network, needs_mosquitto]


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
    topic_prefix = unique_prefix()
    broker = Broker(tmp_path / "broker", tls=pki, acl=mqtt_acl(topic_prefix))
    broker.start()
    try:
        _fly(pki, rogue_pki, tmp_path, zt, broker, topic_prefix)
    finally:
        broker.stop()


def _fly(pki: Pki, rogue_pki: Pki, tmp_path: Path, zt: dict[str, object], broker: Broker, topic_prefix: str) -> None:
    mqtt = broker.config(topic_prefix=topic_prefix)
    mission = e2e_mission(tmp_path / "mission.toml", zenoh=zt, mqtt=mqtt,
                          control={**COMPLETE_TABLES["control"], "duration_s": 40.0,
                                   "altitude_m": 3.0})  # flown low: a shorter climb and landing
    prefix = "swarm/quickstart"
    cmd, ack = f"{topic_prefix}/quickstart/cmd", f"{topic_prefix}/quickstart/cmd/ack"
    with flying(mission, tmp_path / "runs") as fl, \
            MqttRecorder(broker.port, f"{topic_prefix}/#", ca=pki.ca) as op, \
            MqttRecorder(broker.port, f"{topic_prefix}/#", username=DASH_USER, password=DASH_PASS,
                         ca=pki.ca) as dash:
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
            # the dashboard may read but not command; the operator's command is taken (and
            # refused by the mission logic: nothing is on hold), proving the path works
            dash.publish(cmd, b'{"id": "dash-land", "action": "land", "vehicles": "all"}')
            mark = op.count()
            op.publish(cmd, b'{"id": "op-resume", "action": "resume", "vehicles": [0]}')
            got = op.wait_for(topic_json(ack, lambda b: b.get("id") == "op-resume"), 10.0, since=mark)
            assert got is not None, fl.child.tail()
            assert got.json()["ok"] is False and "not on hold" in got.json()["reason"]
            assert any(m.topic.endswith("/vehicle/0/state") for m in dash.snapshot())  # the dashboard reads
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
    acks = [m.json().get("id") for m in op.snapshot() if m.topic == ack]
    assert "dash-land" not in acks and "op-resume" in acks
    assert summary["mqtt"]["commands_expired"] == 0
    # only the operator's command reached the mission logic (events are kept per run)
    assert [e.get("id") for e in summary["events"] if e.get("kind") == "operator"] == ["op-resume"]
    assert summary["security"]["mqtt"] == {"tls": True, "client_cert": False, "password": True}
