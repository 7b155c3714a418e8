"""Authenticated Zenoh on real loopback sessions: mutual TLS and user/password (Zenoh's own
transport features, configured by swarmgcs/bus.py ``zenoh_config`` from a mission's ``[zenoh]``),
and the ``sender`` check of every truth / agent-state key ([zenoh] allowed_senders).

The genuine simulator publishes the target at x = k (k = 0, 1, 2, ...); forgers publish it at
x = 1000 + k. The ground station's target (a :class:`swarmgcs.bus.TruthCache`, what the control
loop reads) is sampled throughout: it must never hold a forged position. Certificates are made
in the test (tests/conftest.py ``make_pki``), never committed.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import Pki

from swarmgcs import schema
from swarmgcs.bus import TruthCache, ZenohBus, zenoh_config
from swarmgcs.config import ConfigError, Zenoh, mission_from_dict
from swarmgcs.inputs import PeerStates

pytestmark = pytest.mark.network
PREFIX = "sec/m"
FORGED_X = 1000.0


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _tls(p: Pki, name: str, **more: Any) -> Zenoh:
    return Zenoh.model_validate({"tls": {"root_ca": str(p.ca), "cert": str(p.cert(name)), "key": str(p.key(name))},
                                 **more})


def _target(k: int, sender: str = "sitl_stub", dx: float = 0.0) -> bytes:
    return schema.encode(schema.TargetTruth(t_s=0.01 * k, sender=sender, pos_enu_m=(dx + k, 0.0, 5.0),
                                            vel_enu_m_s=(0.0, 0.0, 0.0), acc_enu_m_s2=(0.0, 0.0, 0.0)))


def _wait(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


@contextmanager
def _session(listen: list[str], connect: list[str], security: Zenoh | None,
             mode: str = "peer") -> Iterator[zenoh.Session]:
    s = zenoh.open(zenoh_config(listen, connect, mode=mode, security=security))
    try:
        yield s
    finally:
        s.close()


def _fly_target(truth: TruthCache, genuine: Any, forgers: list[Any], n: int = 150) -> list[float]:
    """Publish n genuine samples (and, between them, forged ones from every forger) while reading
    the ground station's target after each: the x of every value it held."""
    seen: list[float] = []
    for k in range(1, n + 1):
        for f, sender in forgers:
            f.put(_target(k, sender, FORGED_X))
        genuine.put(_target(k))
        deadline = time.monotonic() + 0.05
        while time.monotonic() < deadline:
            v = truth.target.value
            if v is not None:
                seen.append(v.pos_enu_m[0])
                if v.pos_enu_m[0] >= k:
                    break
            time.sleep(0.002)
    return seen


@contextmanager
def _ground_station(sim_ep: str, security: Zenoh, gcs_ep: str) -> Iterator[tuple[ZenohBus, TruthCache]]:
    with ZenohBus([gcs_ep], [sim_ep], security=security) as bus:
        yield bus, TruthCache(bus, PREFIX, 1)


def test_mutual_tls_keeps_out_publishers_without_a_certificate_of_the_ca(pki: Pki, rogue_pki: Pki) -> None:
    sim_ep, gcs_ep = f"tls/127.0.0.1:{_port()}", f"tls/127.0.0.1:{_port()}"
    key = schema.key_target_truth(PREFIX)
    with ExitStack() as st:
        sim = st.enter_context(_session([sim_ep], [], _tls(pki, "sitl")))
        bus, truth = st.enter_context(_ground_station(sim_ep, _tls(pki, "gcs"), gcs_ep))
        # forgers: a certificate of another CA (claiming to be the simulator), and plain TCP to the
        # same ports; both dial the simulator's and the ground station's listeners
        rogue = st.enter_context(_session([], [sim_ep, gcs_ep], _tls(rogue_pki, "sitl")))
        plain = st.enter_context(_session([], [sim_ep.replace("tls/", "tcp/"), gcs_ep.replace("tls/", "tcp/")],
                                          None))
        pub = sim.declare_publisher(key)
        _wait(lambda: bool(sim.info.peers_zid()), 10.0, "the ground station's TLS link to the simulator")
        forgers = [(rogue.declare_publisher(key), "sitl_stub"), (plain.declare_publisher(key), "sitl_stub")]
        seen = _fly_target(truth, pub, forgers)
        assert seen, "no genuine target sample reached the ground station"
        assert max(seen) >= 140  # the genuine stream got through
        assert all(x < FORGED_X for x in seen), "the ground station held a forged target"
        assert rogue.info.peers_zid() == [] and plain.info.peers_zid() == []
        assert len(sim.info.peers_zid()) == 1 and len(bus.session.info.peers_zid()) == 1
        assert truth.target.rejects.total() == 0  # nothing forged even arrived


def test_valid_transport_but_a_sender_not_allowed_is_rejected_and_counted(pki: Pki) -> None:
    sim_ep, gcs_ep = f"tls/127.0.0.1:{_port()}", f"tls/127.0.0.1:{_port()}"
    key = schema.key_target_truth(PREFIX)
    with ExitStack() as st:
        sim = st.enter_context(_session([sim_ep], [], _tls(pki, "sitl")))
        bus, truth = st.enter_context(_ground_station(sim_ep, _tls(pki, "gcs"), gcs_ep))
        # a holder of a certificate of the CA (a compromised or misconfigured node) that publishes
        # the target under its own name
        forger = st.enter_context(_session([], [gcs_ep], _tls(pki, "forger")))
        pub = sim.declare_publisher(key)
        _wait(lambda: len(bus.session.info.peers_zid()) == 2, 10.0, "both TLS links to the ground station")
        seen = _fly_target(truth, pub, [(forger.declare_publisher(key), "forger")])
        assert seen and max(seen) >= 140
        assert all(x < FORGED_X for x in seen), "the ground station held a forged target"
        assert truth.target.rejects.sender > 0
        assert truth.rejected_by_sender() == {key: {"forger": truth.target.rejects.sender}}
        assert truth.rejected_by_reason()["sender"] == truth.target.rejects.sender


def test_agent_state_only_from_the_agent_flying_that_vehicle(pki: Pki) -> None:
    hub_ep = f"tls/127.0.0.1:{_port()}"
    with ExitStack() as st:
        hub = st.enter_context(_session([hub_ep], [], _tls(pki, "agent")))
        bus = st.enter_context(ZenohBus([], [hub_ep], security=_tls(pki, "gcs")))
        peers = PeerStates(bus, PREFIX, 3, owned=[0], sender="agent-0")
        st.callback(peers.close)
        pub = hub.declare_publisher(schema.key_agent_state(PREFIX, 1))
        _wait(lambda: bool(bus.session.info.peers_zid()), 10.0, "the TLS link to the hub")

        def state(sender: str, x: float, t: float) -> bytes:
            return schema.encode(schema.AgentState(t_s=t, sender=sender, id=1, pos_enu_m=(x, 0.0, 5.0),
                                                   vel_enu_m_s=(0.0, 0.0, 0.0), phase="capture"))

        box = peers.peers[1]

        def judged() -> int:
            _ = box.value
            return box.received + box.rejects.total()

        for k, sender in enumerate(("agent-1", "agent-0", "agent-2-3", "agent-0-1", "sitl_stub")):
            before = judged()
            deadline = time.monotonic() + 10.0
            while judged() == before:  # the first one waits for the link's subscriber declaration
                assert time.monotonic() < deadline, "sample never judged"
                pub.put(state(sender, 10.0 * (k + 1), 0.1 * (k + 1)))
                time.sleep(0.02)
        assert box.received >= 2  # agent-1 and agent-0-1 fly vehicle 1
        assert box.rejects.sender >= 3
        assert set(peers.rejected_by_sender()[box.key]) == {"agent-0", "agent-2-3", "sitl_stub"}
        v = box.value
        assert v is not None and v.sender == "agent-0-1"


def _users(tmp: Path, text: str) -> Path:
    p = tmp / f"users-{abs(hash(text))}.txt"
    p.write_text(text)
    p.chmod(0o600)
    return p


def test_user_password_a_wrong_password_cannot_connect(tmp_path: Path) -> None:
    sim_ep, gcs_ep = f"tcp/127.0.0.1:{_port()}", f"tcp/127.0.0.1:{_port()}"
    users = _users(tmp_path, "gcs:s3cret-gcs\nforger:whatever\n")
    # the simulator accepts the users in the dictionary; the ground station accepts only the simulator
    sim_sec = Zenoh.model_validate({"user": "sitl", "password": "s3cret-sitl", "users_file": str(users)})
    pw = tmp_path / "gcs.pass"
    pw.write_text("s3cret-gcs\n")
    gcs_sec = Zenoh.model_validate({"user": "gcs", "password_file": str(pw),
                                    "users_file": str(_users(tmp_path, "sitl:s3cret-sitl\n"))})
    key = schema.key_target_truth(PREFIX)
    with ExitStack() as st:
        sim = st.enter_context(_session([sim_ep], [], sim_sec))
        _bus, truth = st.enter_context(_ground_station(sim_ep, gcs_sec, gcs_ep))
        wrong = st.enter_context(_session([], [sim_ep, gcs_ep], Zenoh.model_validate(
            {"user": "gcs", "password": "guess"})))
        anon = st.enter_context(_session([], [sim_ep, gcs_ep], None))
        pub = sim.declare_publisher(key)
        _wait(lambda: bool(sim.info.peers_zid()), 10.0, "the ground station's authenticated link")
        seen = _fly_target(truth, pub, [(wrong.declare_publisher(key), "sitl_stub"),
                                        (anon.declare_publisher(key), "sitl_stub")])
        assert seen and max(seen) >= 140
        assert all(x < FORGED_X for x in seen), "the ground station held a forged target"
        assert wrong.info.peers_zid() == [] and anon.info.peers_zid() == []
        assert len(sim.info.peers_zid()) == 1


# ------------------------------------------------------------------------------------ config
def _mission(zenoh_table: dict[str, Any], source: str = "<mission>") -> Any:
    return mission_from_dict({"name": "sec", "zenoh": zenoh_table}, source)


def test_config_names_the_key_and_the_problem(pki: Pki, tmp_path: Path) -> None:
    files = {"root_ca": str(pki.ca), "cert": str(pki.cert("gcs")), "key": str(pki.key("gcs"))}
    cases = [
        ({"tls": {**files, "key": str(tmp_path / "missing.key")}}, "zenoh.tls.key: no such file"),
        ({"tls": files, "connect": ["tcp/127.0.0.1:7447"]}, "connect[0]"),
        ({"tls": files, "listen": ["tls/127.0.0.1:0", "tcp/127.0.0.1:0"]}, "listen[1]"),
        ({"password": "x"}, "password needs user"),
        ({"user": "gcs"}, "user needs password or password_file"),
        ({"user": "gcs", "password": "x", "password_file": str(pki.ca)}, "not both"),
        ({"user": "a:b", "password": "x"}, "zenoh.user"),
        ({"tls": files, "multicast_scouting": True}, "multicast_scouting must be off"),
        ({"allowed_senders": {"target_truth": []}}, "zenoh.allowed_senders.target_truth"),
        ({"allowed_senders": {"target_truth": ["*"]}}, "zenoh.allowed_senders.target_truth[0]"),
        ({"allowed_senders": {"uav_truth": ["x"]}}, "zenoh.allowed_senders.uav_truth: unknown key"),
    ]
    empty = tmp_path / "empty.pass"
    empty.write_text("\n")
    cases.append(({"user": "gcs", "password_file": str(empty)}, "first line (the password) is empty"))
    for table, expect in cases:
        with pytest.raises(ConfigError) as err:
            _mission(table)
        assert expect in str(err.value), (table, str(err.value))


def test_config_relative_files_are_found_beside_the_mission(pki: Pki, tmp_path: Path) -> None:
    import shutil

    d = tmp_path / "field"
    (d / "pki").mkdir(parents=True)
    for src, name in ((pki.ca, "ca.crt"), (pki.cert("gcs"), "gcs.crt"), (pki.key("gcs"), "gcs.key")):
        shutil.copy(src, d / "pki" / name)
    m = _mission({"tls": {"root_ca": "pki/ca.crt", "cert": "pki/gcs.crt", "key": "pki/gcs.key"},
                  "connect": ["tls/127.0.0.1:7447"]}, str(d / "m.toml"))
    assert m.zenoh.tls.root_ca == str((d / "pki" / "ca.crt").resolve())
    assert m.zenoh.authenticated
    assert m.zenoh.allowed_senders.target_truth == ["sitl_stub"]


# ------------------------------------------------------------------------------------ router ACL
DOCS_ZENOH = Path(__file__).resolve().parent.parent / "docs" / "zenoh.md"


def _router_config_from_docs() -> str:
    text = DOCS_ZENOH.read_text()
    marker = text.index("tests/test_security_zenoh.py reads the json5 block below")
    start = text.index("```json5\n", marker) + len("```json5\n")
    return text[start:text.index("```", start)]


def test_the_documented_router_acl_lets_each_identity_publish_only_its_keys(tmp_path: Path) -> None:
    from conftest import make_pki

    p = make_pki(tmp_path / "pki", ("router", "sitl", "gcs", "forger", "agent-0", "agent-1"))
    conf = zenoh.Config.from_json5(_router_config_from_docs())
    ep = f"tls/127.0.0.1:{_port()}"
    conf.insert_json5("listen/endpoints", f'["{ep}"]')
    for k, v in (("root_ca_certificate", p.ca), ("listen_certificate", p.cert("router")),
                 ("listen_private_key", p.key("router"))):
        conf.insert_json5(f"transport/link/tls/{k}", f'"{v}"')
    prefix = "swarm/m"
    key = schema.key_target_truth(prefix)

    def agent_state(vid: int, sender: str) -> bytes:
        return schema.encode(schema.AgentState(t_s=0.0, sender=sender, id=vid, pos_enu_m=(0.0, 0.0, 5.0),
                                               vel_enu_m_s=(0.0, 0.0, 0.0), phase="capture"))

    with ExitStack() as st:
        router = zenoh.open(conf)
        st.callback(router.close)
        bus = st.enter_context(ZenohBus([], [ep], mode="client", security=_tls(p, "gcs")))
        truth = TruthCache(bus, prefix, 2)
        states: list[str] = []
        bus.subscribe(f"{prefix}/uav/*/state", lambda s: states.append(str(s.key_expr)))
        nodes = {name: st.enter_context(_session([], [ep], _tls(p, name), mode="client"))
                 for name in ("sitl", "forger", "agent-1")}
        genuine = nodes["sitl"].declare_publisher(key)
        # the forger (a certificate of the CA, no policy) and agent-1 claim to be the simulator;
        # agent-1 also writes vehicle 0's state under vehicle 0's agent name
        forgers = [(nodes["forger"].declare_publisher(key), "sitl_stub"),
                   (nodes["agent-1"].declare_publisher(key), "sitl_stub")]
        own = nodes["agent-1"].declare_publisher(schema.key_agent_state(prefix, 1))
        other = nodes["agent-1"].declare_publisher(schema.key_agent_state(prefix, 0))

        def genuine_arrived() -> bool:
            genuine.put(_target(0))
            return truth.target.value is not None

        _wait(genuine_arrived, 10.0, "the genuine target through the router")
        seen = _fly_target(truth, genuine, forgers, n=100)
        for _ in range(20):
            other.put(agent_state(0, "agent-0"))
            own.put(agent_state(1, "agent-1"))
        _wait(lambda: len(states) >= 20, 10.0, "agent-1's own states through the router")
        assert seen and max(seen) >= 90
        assert all(x < FORGED_X for x in seen), "a forged target passed the router"
        assert truth.target.rejects.total() == 0  # stopped by the router, not by the sender check
        assert set(states) == {schema.key_agent_state(prefix, 1)}


def test_config_a_password_with_the_bundled_simulator_needs_users_file() -> None:
    with pytest.raises(ConfigError) as err:
        mission_from_dict({"name": "sec", "sitl": {}, "zenoh": {"user": "gcs", "password": "x"}})
    assert "zenoh.users_file" in str(err.value)
