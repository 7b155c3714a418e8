"""The live page and Foxglove live during a real ``swarmgcs start`` flight (issue 17).

One quickstart flight (4 simulated F450s on sitl_stub, tests/conftest.py::e2e_mission) with
``--view 127.0.0.1:PORT --foxglove PORT``; its capture phase is long enough (settle hold beyond
the duration) for every test here to watch it. In file order:

1. the WebSocket protocol (aiohttp client): hello + snapshot schema; a command without the token
   (or with a wrong one) is refused with the reason; malformed / unknown-vehicle commands refused;
2. Foxglove: a client of the SDK's WebSocket server (subprotocol ``foxglove.sdk.v1``; the protocol of
   ``foxglove.websocket.v1``) gets the flight log's channels advertised with their JSON Schemas,
   and messages that satisfy them, and the live ``/scene`` (foxglove.SceneUpdate);
3. the page in a real browser (Playwright driving Debian's chromium): N markers that move, the
   three ellipses around the target, N table rows, events; a screenshot saved in the run folder and
   checked for content; "land uav1" refused without the token, done with it (ack shown, uav1 lands);
4. the run's summary records the page's command as an operator event.
"""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import signal
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from conftest import N_VEHICLES, SPEED, Flight, e2e_mission, flying
from gcs_e2e_util import free_tcp_port

from swarmgcs.flightlog import schema_for_topic

pytestmark = [pytest.mark.e2e, pytest.mark.network]

aiohttp = pytest.importorskip("aiohttp")

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
CAPTURE_RGB = (0x8E, 0x24, 0xAA)  # STATE_COLOURS.CAPTURE in swarmgcs/liveview/static/app.js
SNAPSHOT_KEYS = {"type", "seq", "t_s", "target", "vehicles", "events_total", "events", "violations"}
VEHICLE_KEYS = {"id", "name", "state", "mode", "armed", "link_age_s", "battery", "pos_enu_m", "heading_rad", "s",
                "dist_m"}  # fmt: skip


@dataclass
class ViewFlight:
    flight: Flight
    url: str  # http://host:port/
    token: str
    foxglove_port: int

    @property
    def ws_url(self) -> str:
        return self.url.replace("http://", "ws://") + "ws"


@pytest.fixture(scope="module")
def view_flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ViewFlight]:
    work = tmp_path_factory.mktemp("liveview")
    # settle hold beyond the duration: the capture phase lasts --duration, longer than the tests need
    # however slow the machine (the last test ends the flight with a Ctrl-C: every vehicle lands)
    mission = e2e_mission(work / "m.toml",
                          control={"settle_hold_s": 900.0, "duration_s": 1000.0, "end_on_capture": False})
    port, fport = free_tcp_port(), free_tcp_port()
    with flying(mission, work / "runs", "--duration", "900", "--view", f"127.0.0.1:{port}",
                "--foxglove", str(fport)) as fl:  # fmt: skip
        m = fl.child.wait_line(r"live view: (http://\S+/)\?token=(\S+)", 60.0)
        assert m is not None, f"no live view URL printed\n{fl.child.tail()}"
        assert fl.child.wait_line(rf"foxglove: ws://127\.0\.0\.1:{fport}", 10.0) is not None, fl.child.tail()
        yield ViewFlight(fl, m.group(1), m.group(2), fport)


async def _next(ws: Any, kind: str, timeout_s: float = 10.0) -> dict[str, Any]:
    async with asyncio.timeout(timeout_s):
        while True:
            msg = await ws.receive_json()
            if msg.get("type") == kind:
                return dict(msg)


async def _wait_all_capture(ws: Any, timeout_s: float) -> dict[str, Any]:
    async with asyncio.timeout(timeout_s):
        while True:
            snap = await _next(ws, "snapshot")
            if snap["target"] is not None and all(v["state"] == "CAPTURE" for v in snap["vehicles"]):
                return snap


# ------------------------------------------------------------------------------ 1. websocket
@pytest.mark.timeout(240)
def test_websocket_snapshots_and_command_auth(view_flight: ViewFlight) -> None:
    async def main() -> None:
        async with aiohttp.ClientSession() as http:
            for path in ("", "app.js", "style.css"):  # the page's assets come from the package
                async with http.get(view_flight.url + path) as r:
                    assert r.status == 200, path
                    assert len(await r.read()) > 500
            async with http.ws_connect(view_flight.ws_url) as ws:  # no token: read-only
                hello = await _next(ws, "hello")
                assert hello["authorised"] is False
                assert hello["vehicles"] == [f"uav{i}" for i in range(N_VEHICLES)]
                lv = hello["levels"]
                assert lv["distancing"] == 1.0 < lv["balance"] < lv["containment"]
                axes = [hello["ellipses"][k]["a_m"] for k in ("distancing", "balance", "containment")]
                assert axes == sorted(axes) and axes[0] > 0  # nested ellipses, growing with s
                snap = await _wait_all_capture(ws, 150.0)
                assert snap.keys() >= SNAPSHOT_KEYS
                assert [v["name"] for v in snap["vehicles"]] == hello["vehicles"]
                for v in snap["vehicles"]:
                    assert v.keys() >= VEHICLE_KEYS
                    assert len(v["pos_enu_m"]) == 3 and v["mode"].upper() == "OFFBOARD" and v["armed"] is True
                    assert v["s"] is not None and v["s"] > 1.0  # outside the distancing ellipse
                    assert v["dist_m"] > 0.0
                seqs = [snap["seq"]]
                for _ in range(5):
                    seqs.append((await _next(ws, "snapshot"))["seq"])
                assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
                assert snap["events_total"] > 0 and snap["events"][-1]["i"] == snap["events_total"] - 1

                await ws.send_json({"type": "command", "id": "ro-1", "action": "land", "vehicles": [1]})
                ack = await _next(ws, "ack")
                assert ack["id"] == "ro-1" and ack["ok"] is False and "token" in ack["reason"]
            async with http.ws_connect(view_flight.ws_url + "?token=wrong") as ws:
                assert (await _next(ws, "hello"))["authorised"] is False
                await ws.send_json({"type": "command", "id": "ro-2", "action": "hold", "vehicles": "all"})
                ack = await _next(ws, "ack")
                assert ack["ok"] is False and "token" in ack["reason"]
            async with http.ws_connect(f"{view_flight.ws_url}?token={view_flight.token}") as ws:
                assert (await _next(ws, "hello"))["authorised"] is True
                bad = [
                    ({"type": "command", "id": "b1", "action": "fly", "vehicles": [0]}, "invalid"),
                    ({"type": "command", "id": "b2", "action": "land", "vehicles": [99]}, "unknown vehicle"),
                    ({"type": "command", "id": "b3", "action": "land", "vehicles": []}, "non-empty"),
                    ({"type": "command", "action": "land", "vehicles": [0]}, "'id'"),
                ]
                for body, why in bad:
                    await ws.send_json(body)
                    ack = await _next(ws, "ack")
                    assert ack["ok"] is False and why in ack["reason"], (body, ack)
                await ws.send_str("{not json")
                assert "malformed" in (await _next(ws, "ack"))["reason"]
                # every vehicle is still in capture: no refused command did anything
                snap = await _next(ws, "snapshot")
                assert all(v["state"] == "CAPTURE" for v in snap["vehicles"]), snap["vehicles"]

    asyncio.run(main())


# ------------------------------------------------------------------------------- 2. foxglove
def _check_schema(schema: dict[str, Any], msg: dict[str, Any]) -> None:
    """The subset of JSON Schema the flight log's schemas use: required keys and value types."""
    assert isinstance(msg, dict)
    for key in schema["required"]:
        assert key in msg, (schema["title"], key, msg)
    types = {"number": (int, float), "integer": (int,), "string": (str,), "boolean": (bool,), "array": (list,),
             "null": (type(None),), "object": (dict,)}  # fmt: skip
    for key, prop in schema["properties"].items():
        if key in msg and "type" in prop:
            allowed = prop["type"] if isinstance(prop["type"], list) else [prop["type"]]
            ok = any(isinstance(msg[key], types[t]) and not (t == "number" and isinstance(msg[key], bool))
                     for t in allowed)  # fmt: skip
            assert ok, (schema["title"], key, msg[key])
            if isinstance(msg[key], list) and "minItems" in prop:
                assert prop["minItems"] <= len(msg[key]) <= prop["maxItems"]


@pytest.mark.timeout(120)
def test_foxglove_channels_and_messages(view_flight: ViewFlight) -> None:
    wanted = {f"/vehicle/{i}/telemetry" for i in range(N_VEHICLES)} | {"/target/truth", "/vehicle/0/setpoint"}
    scene = "/scene"

    async def main() -> tuple[dict[str, Any], dict[str, list[dict[str, Any]]]]:
        channels: dict[int, dict[str, Any]] = {}
        got: dict[str, list[dict[str, Any]]] = {}
        async with aiohttp.ClientSession() as http, http.ws_connect(
            f"ws://127.0.0.1:{view_flight.foxglove_port}", protocols=("foxglove.sdk.v1", "foxglove.websocket.v1")
        ) as ws:
            assert ws.protocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
            subscribed: set[int] = set()
            async with asyncio.timeout(30.0):
                while not ({*wanted, scene} <= {t for t, ms in got.items() if len(ms) >= 3}):
                    msg = await ws.receive()
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        body = json.loads(msg.data)
                        if body.get("op") == "advertise":
                            for ch in body["channels"]:
                                channels[ch["id"]] = ch
                            new = [{"id": cid, "channelId": cid} for cid in channels if cid not in subscribed]
                            subscribed |= {s["id"] for s in new}
                            if new:
                                await ws.send_json({"op": "subscribe", "subscriptions": new})
                    elif msg.type == aiohttp.WSMsgType.BINARY:
                        data = msg.data
                        assert data[0] == 0x01  # messageData
                        sub_id, _log_time_ns = struct.unpack_from("<IQ", data, 1)
                        ch = channels[sub_id]
                        if ch["encoding"] == "json":
                            got.setdefault(ch["topic"], []).append(json.loads(data[13:]))
                        else:  # /scene: foxglove.SceneUpdate (protobuf), live only
                            got.setdefault(ch["topic"], []).append({"bytes": len(data) - 13})
                    else:
                        raise AssertionError(f"foxglove socket: {msg.type} {msg.data}")
        return {ch["topic"]: ch for ch in channels.values()}, got

    channels, got = asyncio.run(main())
    for topic in wanted:
        ch = channels[topic]
        name, schema = schema_for_topic(topic)
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema" and ch["schemaName"] == name
        assert json.loads(ch["schema"]) == schema  # the flight log's own schema (swarmgcs/flightlog/schemas.py)
        for m in got[topic]:
            _check_schema(schema, m)
    assert channels[scene]["schemaName"] == "foxglove.SceneUpdate" and all(m["bytes"] > 100 for m in got[scene])
    states = {m["mission_state"] for i in range(N_VEHICLES) for m in got[f"/vehicle/{i}/telemetry"]}
    assert "CAPTURE" in states
    print(f"foxglove: {len(channels)} channels advertised, messages per wanted topic: "
          f"{ {t: len(got[t]) for t in sorted(wanted)} }")  # fmt: skip


# -------------------------------------------------------------------------------- 3. browser
def _browser() -> Any:
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (pip) is not installed")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no browser: {CHROMIUM} missing (apt-get install -y chromium, as .ci/run does)")
    return sync_api


def _positions(page: Any) -> dict[str, tuple[float, float]]:
    out = page.eval_on_selector_all(
        "#vehicles g.veh", "gs => gs.filter(g => g.style.display !== 'none' && g.dataset.x !== undefined)"
        ".map(g => [g.dataset.name, Number(g.dataset.x), Number(g.dataset.y)])",
    )
    return {n: (x, y) for n, x, y in out}


@pytest.mark.timeout(240)
def test_page_in_a_browser(view_flight: ViewFlight) -> None:
    sync_api = _browser()
    names = [f"uav{i}" for i in range(N_VEHICLES)]
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 800})
            page.goto(view_flight.url, timeout=30_000)  # without the token: read-only
            page.wait_for_function(
                "n => document.querySelectorAll('#vehicles g.veh[data-state=CAPTURE]').length === n", arg=N_VEHICLES,
                timeout=120_000,
            )  # fmt: skip
            assert page.text_content("#auth") == "read-only (no token)"
            # N markers that move (each one's ENU position changes between two snapshots)
            before = _positions(page)
            assert sorted(before) == names
            seq0 = int(page.get_attribute("body", "data-seq") or 0)
            page.wait_for_function(f"Number(document.body.dataset.seq) >= {seq0 + 15}", timeout=30_000)
            after = _positions(page)
            moved = [n for n in names if before[n] != after[n]]
            assert moved == names, (before, after)
            # the three ellipses, drawn around the target
            # read in one evaluation, so that no update of the page falls between the target and its ellipses
            geo = page.evaluate(
                "() => Object.fromEntries(['target', 'ell-distancing', 'ell-balance', 'ell-containment'].map(id => "
                "[id, ['cx', 'cy', 'rx'].map(a => Number(document.getElementById(id).getAttribute(a)))]))"
            )
            tx, ty = geo["target"][0], geo["target"][1]
            rx = {}
            for name in ("distancing", "balance", "containment"):
                cx, cy, rx[name] = geo[f"ell-{name}"]
                assert (cx, cy) == (pytest.approx(tx), pytest.approx(ty)), geo
            assert 0 < rx["distancing"] < rx["balance"] < rx["containment"]
            assert page.is_visible("#ell-containment")
            # the table: one row per vehicle, in capture, with s and distance
            rows = page.locator("#rows tr")
            assert rows.count() == N_VEHICLES
            for i in range(N_VEHICLES):
                r = page.locator(f"#rows tr[data-name=uav{i}]")
                assert r.locator(".c-state").text_content() == "CAPTURE"
                assert (r.locator(".c-mode").text_content() or "").upper() == "OFFBOARD"
                assert float(r.locator(".c-s").text_content() or "nan") > 1.0
            # events as they happen
            kinds = page.eval_on_selector_all("#events li", "ls => ls.map(l => l.dataset.kind)")
            assert "capture_started" in kinds and "phase" in kinds
            # a screenshot in the run folder, with content
            shot = view_flight.flight.run_dir() / "liveview.png"
            page.screenshot(path=str(shot))
            _check_screenshot(shot)

            # "land uav1" without the token: refused, the reason shown
            page.click("#land-uav1")
            page.wait_for_selector("#ack.refused", timeout=10_000)
            assert "read-only" in (page.text_content("#ack") or "")
            assert page.locator("#rows tr[data-name=uav1] .c-state").text_content() == "CAPTURE"

            # with the token: done, the ack shown, uav1 lands, the others fly on
            page.goto(f"{view_flight.url}?token={view_flight.token}", timeout=30_000)
            page.wait_for_function("document.body.dataset.authorised === '1'", timeout=10_000)
            page.wait_for_selector("#rows tr[data-name=uav1]", timeout=10_000)
            page.click("#land-uav1")
            page.wait_for_selector("#ack.ok", timeout=30_000)
            ack = page.text_content("#ack") or ""
            assert re.search(r"ack view-\S+: land uav1 done", ack), ack
            page.wait_for_function(
                "['END', 'DONE'].includes(document.querySelector('#rows tr[data-name=uav1] .c-state').textContent)",
                timeout=30_000,
            )
            page.wait_for_function(
                "[...document.querySelectorAll('#events li')].some(l => l.dataset.kind === 'operator' "
                "&& l.textContent.includes('source=view') && l.textContent.includes('ok=true'))",
                timeout=10_000,
            )
            for i in (0, 2, 3):
                assert page.locator(f"#rows tr[data-name=uav{i}] .c-state").text_content() == "CAPTURE"
        finally:
            browser.close()


def _check_screenshot(path: Path) -> None:
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(path).convert("RGB")).astype(np.int16)
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert float(img.std()) > 10.0, "screenshot is blank"
    capture = np.all(np.abs(img - np.array(CAPTURE_RGB)) <= 12, axis=-1)
    assert int(capture.sum()) > 50 * N_VEHICLES, "no vehicle markers (CAPTURE colour) in the screenshot"
    for rgb in ((0xD3, 0x2F, 0x2F), (0x15, 0x65, 0xC0)):  # distancing, containment ellipse strokes
        assert int(np.all(np.abs(img - np.array(rgb)) <= 20, axis=-1).sum()) > 100, rgb


# ---------------------------------------------------------------------------------- 4. the end
@pytest.mark.timeout(300)
def test_run_records_the_page_command(view_flight: ViewFlight) -> None:
    t0 = time.monotonic()
    view_flight.flight.child.proc.send_signal(signal.SIGINT)  # the operator's Ctrl-C: every vehicle lands
    code, summary = view_flight.flight.finish(timeout_s=180.0 / min(SPEED, 1.0))
    assert code == 1, view_flight.flight.child.tail()  # interrupted (docs/safety.md)
    ops = [e for e in summary["events"] if e["kind"] == "operator" and e.get("source") == "view"]
    assert [(e["action"], e["vehicles"], e["ok"]) for e in ops] == [("land", [1], True)], ops
    assert summary["vehicles"]["uav1"]["final_phase"] == "DONE"
    assert (view_flight.flight.run_dir() / "liveview.png").is_file()
    # watching and commanding from the page disturbed nothing else: no distancing violation
    assert summary["distancing_violations"] == 0, summary
    print(f"exit {code}, finished {time.monotonic() - t0:.0f} s after the tests; "
          f"min s {summary['min_ellipsoidal_distance']}, captured {summary['captured']}")


# ------------------------------------------------------------------------------ pure helpers
def test_ellipse_axes_lie_on_the_level_set() -> None:
    import numpy as np

    from swarmgcs.liveview.snapshot import ellipse_axes, levels

    P = np.array([[0.3, 0.1, 0.0], [0.1, 0.15, 0.02], [0.0, 0.02, 0.5]])  # 3-D: the x–y section is used
    for s in levels(alpha=0.8, c=1.6).values():
        e = ellipse_axes(P, s)
        for axis, rot in ((e["a_m"], e["rot_rad"]), (e["b_m"], e["rot_rad"] + np.pi / 2)):
            z = axis * np.array([np.cos(rot), np.sin(rot)])
            assert z @ P[:2, :2] @ z == pytest.approx(s, rel=1e-9)
        assert e["a_m"] >= e["b_m"]


def test_parse_hostport() -> None:
    from swarmgcs.liveview import parse_hostport

    assert parse_hostport(None) == ("127.0.0.1", 8765)
    assert parse_hostport("") == ("127.0.0.1", 8765)
    assert parse_hostport("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_hostport(":9001") == ("127.0.0.1", 9001)
    assert parse_hostport("9002") == ("127.0.0.1", 9002)
    assert parse_hostport("localhost") == ("localhost", 8765)
    assert parse_hostport("[::1]:8000") == ("::1", 8000)
    for bad in ("host:port", "1.2.3.4:70000"):
        with pytest.raises(ValueError):
            parse_hostport(bad)
