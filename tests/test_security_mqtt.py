"""MQTT over TLS with passwords and a Mosquitto ACL, against a real broker started by the test
with a certificate made in the test (tests/conftest.py ``make_pki``, ``Broker(tls=..., acl=...)``).

The ACL is the one docs/telemetry.md documents: the ground station's account publishes its
telemetry and reads ``cmd``; operators may publish ``cmd``; dashboards only read.
"""

from __future__ import annotations

import asyncio
import json
import ssl
from collections.abc import Iterator
from pathlib import Path

import aiomqtt
import pytest
from conftest import DASH_PASS, DASH_USER, PREFIX, Broker, Pki, mqtt_acl, needs_mosquitto

from swarmgcs.config import ConfigError, mission_from_dict
from swarmgcs.telemetry import Telemetry

pytestmark = [pytest.mark.network, needs_mosquitto]

# docs/telemetry.md "Authorisation" (with the test's topic prefix)
ACL = mqtt_acl(PREFIX)


@pytest.fixture(scope="module")
def tls_broker(pki: Pki, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Broker]:
    b = Broker(tmp_path_factory.mktemp("tls-broker"), tls=pki, acl=ACL)
    b.start()
    try:
        yield b
    finally:
        b.stop()


def test_telemetry_over_tls_and_commands_only_from_the_operator(tls_broker: Broker) -> None:
    name = "tlsm"

    async def main() -> None:
        async with tls_broker.operator() as op, tls_broker.operator(
            username=DASH_USER, password=DASH_PASS
        ) as dash:
            await op.subscribe(f"{PREFIX}/{name}/#", qos=1)
            async with Telemetry(tls_broker.config(), name, [0, 1]) as tm:
                async with asyncio.timeout(10):
                    await tm.wait_connected()
                tm.publish_state(0, {"t_s": 1.0, "mode": "OFFBOARD"})
                # the dashboard's command is dropped by the broker's ACL; then the operator's
                await dash.publish(f"{PREFIX}/{name}/cmd", json.dumps({"id": "dash-1", "action": "land",
                                                                       "vehicles": "all"}), qos=1)
                # a dashboard cannot forge telemetry either
                await dash.publish(f"{PREFIX}/{name}/vehicle/0/state", b'{"forged": true}', qos=1)
                await op.publish(f"{PREFIX}/{name}/cmd", json.dumps({"id": "op-1", "action": "hold",
                                                                     "vehicles": [1]}), qos=1)
                cmd = await asyncio.wait_for(tm.commands.get(), 10)
                assert (cmd.id, cmd.action, cmd.vehicles) == ("op-1", "hold", (1,))
                tm.ack("op-1", True, "holding")
                seen: list[aiomqtt.Message] = []
                async with asyncio.timeout(10):
                    async for m in op.messages:
                        seen.append(m)
                        if m.topic.value.endswith("/cmd/ack"):
                            break
                ack = json.loads(bytes(m.payload))  # type: ignore[arg-type]
                assert (ack["id"], ack["ok"]) == ("op-1", True)
                assert tm.commands.empty()  # "dash-1" never reached the ground station
                assert tm.stats.commands_accepted == 1 and tm.stats.commands_rejected == 0
                states = [json.loads(bytes(x.payload)) for x in seen  # type: ignore[arg-type]
                          if x.topic.value.endswith("/vehicle/0/state")]
                assert states and all("forged" not in s for s in states)
                assert any(x.topic.value.endswith("/status") for x in seen)  # the GCS's own topics pass

    asyncio.run(main())


def test_a_client_that_does_not_trust_the_broker_is_refused_before_login(
    tls_broker: Broker, rogue_pki: Pki
) -> None:
    async def main() -> None:
        ctx = ssl.create_default_context(cafile=str(rogue_pki.ca))
        with pytest.raises(aiomqtt.MqttError):
            async with aiomqtt.Client("127.0.0.1", tls_broker.port, username="operator", password="op-secret",
                                      tls_context=ctx, timeout=5.0):
                pass
        with pytest.raises(aiomqtt.MqttError):  # plain MQTT to the TLS listener
            async with aiomqtt.Client("127.0.0.1", tls_broker.port, username="operator", password="op-secret",
                                      timeout=3.0):
                pass

    asyncio.run(main())


def test_mqtt_tls_config(pki: Pki, tmp_path: Path) -> None:
    ok = mission_from_dict({"name": "m", "mqtt": {"tls": {"ca": str(pki.ca), "cert": str(pki.cert("gcs")),
                                                          "key": str(pki.key("gcs"))}}})
    assert ok.mqtt is not None and not isinstance(ok.mqtt.tls, bool) and ok.mqtt.tls.cert is not None
    for table, expect in (
        ({"tls": {"ca": str(tmp_path / "nope.crt")}}, "mqtt.tls.ca: no such file"),
        ({"tls": {"cert": str(pki.cert("gcs"))}}, "cert and key go together"),
        ({"tls": {"ca": str(pki.ca), "crt": "x"}}, "mqtt.tls.crt: unknown key"),
    ):
        with pytest.raises(ConfigError) as err:
            mission_from_dict({"name": "m", "mqtt": table})
        assert expect in str(err.value), str(err.value)
