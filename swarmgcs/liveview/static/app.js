// swarmgcs live view: one WebSocket (/ws), a hello then snapshots; SVG map in the mission frame
// (ENU x east, y north), the fleet table, the event stream, operator commands (need ?token=).
"use strict";
const STATE_COLOURS = {
  WAIT_LINK: "#b0bec5", PREFLIGHT: "#90a4ae", ARM: "#4dd0e1", TAKEOFF: "#00acc1", PRESTREAM: "#0097a7",
  OFFBOARD: "#00838f", CAPTURE: "#8e24aa", HOLD: "#fbc02d", END: "#6d4c41", DONE: "#9e9e9e",
  LOST: "#000000", FAILSAFE: "#e65100", FAILED: "#b71c1c",
};
const TRAIL_POINTS = 40;
const PATH_POINTS = 3000;
const SVGNS = "http://www.w3.org/2000/svg";
const params = new URLSearchParams(location.search);
const token = params.get("token") || "";
const $ = (id) => document.getElementById(id);
let hello = null;
let lastSnap = null;
let eventsSeen = -1;
let view = null; // {cx, cy, k}
const trails = new Map(); // name -> [[x, y]]
const targetPath = [];
const markers = new Map(); // name -> {g, circle, line, text, trail}
const rows = new Map(); // name -> {tr, cells}
let cmdSeq = 0;

function el(tag, attrs, parent) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function fmt(x, nd) { return x === null || x === undefined ? "–" : Number(x).toFixed(nd); }

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/ws?token=${encodeURIComponent(token)}`);
  window.swarmgcsSocket = ws;
  ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "ok"; };
  ws.onclose = () => {
    $("conn").textContent = "disconnected (retrying)"; $("conn").className = "bad";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "hello") onHello(msg);
    else if (msg.type === "snapshot") onSnapshot(msg);
    else if (msg.type === "ack") onAck(msg);
  };
}

function onHello(h) {
  hello = h;
  $("mission").textContent = `${h.mission} (${h.vehicles.length} vehicles, d = ${h.dim})`;
  $("auth").textContent = h.authorised ? "commands enabled" : "read-only (no token)";
  $("auth").className = h.authorised ? "ok" : "bad";
  document.body.dataset.authorised = h.authorised ? "1" : "0";
}

function onAck(a) {
  const box = $("ack");
  const what = a.action ? `${a.action} ${a.vehicles && a.vehicles.length ? a.vehicles.map((v) => "uav" + v).join(",") : ""}` : "";
  box.className = a.ok ? "ok" : "refused";
  box.dataset.id = a.id || "";
  box.textContent = a.ok ? `ack ${a.id}: ${what} done` : `refused ${a.id || ""}: ${a.reason}`;
}

function send(action, vehicles) {
  const ws = window.swarmgcsSocket;
  const id = `view-${Date.now().toString(36)}-${cmdSeq++}`;
  const box = $("ack");
  box.className = ""; box.dataset.id = id; box.textContent = `sent ${id}: ${action} ${vehicles === "all" ? "all" : "uav" + vehicles[0]}…`;
  if (!ws || ws.readyState !== 1) { box.className = "refused"; box.textContent = "refused: not connected"; return; }
  ws.send(JSON.stringify({ type: "command", id, action, vehicles }));
}

document.addEventListener("click", (ev) => {
  const b = ev.target.closest("button[data-action]");
  if (!b) return;
  const v = b.dataset.vehicles;
  send(b.dataset.action, v === "all" ? "all" : [Number(v)]);
});

function fitView(snap, W, H) {
  const pts = [];
  for (const v of snap.vehicles) if (v.pos_enu_m) pts.push(v.pos_enu_m);
  let r = 0;
  if (snap.target) {
    pts.push(snap.target.pos_enu_m);
    if (hello) { const e = hello.ellipses.containment; r = Math.max(e.a_m, e.b_m); }
  }
  if (!pts.length) return;
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const p of pts) { x0 = Math.min(x0, p[0]); x1 = Math.max(x1, p[0]); y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]); }
  if (snap.target) {
    const t = snap.target.pos_enu_m;
    x0 = Math.min(x0, t[0] - r); x1 = Math.max(x1, t[0] + r); y0 = Math.min(y0, t[1] - r); y1 = Math.max(y1, t[1] + r);
  }
  const span = Math.max(x1 - x0, y1 - y0, 4) * 1.15;
  const want = { cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, k: Math.min(W, H) / span };
  if (!view) { view = want; return; }
  const a = 0.15; // smooth the camera
  view = { cx: view.cx + a * (want.cx - view.cx), cy: view.cy + a * (want.cy - view.cy), k: view.k + a * (want.k - view.k) };
}

function sx(x, W) { return (x - view.cx) * view.k + W / 2; }
function sy(y, H) { return H / 2 - (y - view.cy) * view.k; }

function drawMap(snap) {
  const svg = $("map");
  const W = svg.clientWidth || 800, H = svg.clientHeight || 600;
  fitView(snap, W, H);
  if (!view) return;
  // target, its path, the three ellipses (planar sections of P through the target)
  if (snap.target) {
    const t = snap.target.pos_enu_m;
    const last = targetPath[targetPath.length - 1];
    if (!last || Math.hypot(t[0] - last[0], t[1] - last[1]) > 0.05) targetPath.push([t[0], t[1]]);
    if (targetPath.length > PATH_POINTS) targetPath.splice(0, targetPath.length - PATH_POINTS);
    const cx = sx(t[0], W), cy = sy(t[1], H);
    const tg = $("target"); tg.setAttribute("cx", cx); tg.setAttribute("cy", cy);
    for (const name of ["distancing", "balance", "containment"]) {
      const e = hello.ellipses[name];
      const node = $("ell-" + name);
      node.setAttribute("cx", cx); node.setAttribute("cy", cy);
      node.setAttribute("rx", e.a_m * view.k); node.setAttribute("ry", e.b_m * view.k);
      node.setAttribute("transform", `rotate(${(-e.rot_rad * 180) / Math.PI} ${cx} ${cy})`);
      node.dataset.s = hello.levels[name];
    }
    $("ellipses").style.display = "";
  } else {
    $("ellipses").style.display = "none";
  }
  $("target-path").setAttribute("points", targetPath.map((p) => `${sx(p[0], W).toFixed(1)},${sy(p[1], H).toFixed(1)}`).join(" "));
  // vehicles: marker, heading, label, short trail
  for (const v of snap.vehicles) {
    let m = markers.get(v.name);
    if (!m) {
      const g = el("g", { class: "veh", "data-name": v.name }, $("vehicles"));
      m = {
        g,
        trail: el("polyline", { class: "trail", "data-name": v.name, points: "" }, $("trails")),
        circle: el("circle", { r: 7 }, g),
        line: el("line", { x1: 0, y1: 0, x2: 14, y2: 0 }, g),
        text: el("text", { x: 9, y: -9 }, g),
      };
      m.text.textContent = v.name;
      markers.set(v.name, m);
    }
    const colour = STATE_COLOURS[v.state] || "#607d8b";
    m.circle.setAttribute("fill", colour);
    m.trail.setAttribute("stroke", colour);
    m.g.dataset.state = v.state;
    if (!v.pos_enu_m) { m.g.style.display = "none"; continue; }
    m.g.style.display = "";
    const p = v.pos_enu_m;
    let tr = trails.get(v.name);
    if (!tr) { tr = []; trails.set(v.name, tr); }
    const last = tr[tr.length - 1];
    if (!last || Math.hypot(p[0] - last[0], p[1] - last[1]) > 0.02) tr.push([p[0], p[1]]);
    if (tr.length > TRAIL_POINTS) tr.shift();
    const x = sx(p[0], W), y = sy(p[1], H);
    m.g.setAttribute("transform", `translate(${x.toFixed(1)},${y.toFixed(1)})`);
    m.g.dataset.x = p[0]; m.g.dataset.y = p[1];
    if (v.heading_rad !== null) {
      m.line.style.display = "";
      m.line.setAttribute("x2", (14 * Math.cos(v.heading_rad)).toFixed(1));
      m.line.setAttribute("y2", (-14 * Math.sin(v.heading_rad)).toFixed(1));
    } else m.line.style.display = "none";
    m.trail.setAttribute("points", tr.map((q) => `${sx(q[0], W).toFixed(1)},${sy(q[1], H).toFixed(1)}`).join(" "));
  }
  $("scale").textContent = `${(100 / view.k).toFixed(2)} m per 100 px`;
}

function drawTable(snap) {
  const body = $("rows");
  for (const v of snap.vehicles) {
    let r = rows.get(v.name);
    if (!r) {
      const tr = document.createElement("tr");
      tr.dataset.name = v.name;
      const cells = {};
      for (const k of ["name", "state", "mode", "armed", "link", "s", "dist", "battery"]) {
        const td = document.createElement("td"); td.className = "c-" + k;
        if (["link", "s", "dist", "battery"].includes(k)) td.classList.add("num");
        tr.appendChild(td); cells[k] = td;
      }
      const td = document.createElement("td");
      for (const a of ["hold", "land", "resume"]) {
        const b = document.createElement("button");
        b.dataset.action = a; b.dataset.vehicles = String(v.id); b.id = `${a}-${v.name}`;
        b.textContent = a; b.title = `${a} ${v.name}`;
        td.appendChild(b);
      }
      tr.appendChild(td);
      body.appendChild(tr);
      r = { tr, cells };
      rows.set(v.name, r);
      cells.name.textContent = v.name;
    }
    const c = r.cells;
    c.state.textContent = v.state; c.state.style.color = STATE_COLOURS[v.state] || "";
    c.mode.textContent = v.mode || "–";
    c.armed.textContent = v.armed ? "yes" : "no";
    c.link.textContent = fmt(v.link_age_s, 1);
    c.s.textContent = fmt(v.s, 3);
    c.dist.textContent = fmt(v.dist_m, 1);
    c.battery.textContent = v.battery === null ? "–" : `${Math.round(v.battery * 100)} %`;
  }
}

function drawEvents(snap) {
  const list = $("events");
  for (const e of snap.events) {
    if (e.i <= eventsSeen) continue;
    eventsSeen = e.i;
    const li = document.createElement("li");
    li.dataset.kind = e.kind;
    const who = e.vehicle !== undefined && e.vehicle !== null && e.vehicle >= 0 ? ` uav${e.vehicle}` : "";
    const rest = Object.entries(e).filter(([k]) => !["i", "t_s", "kind", "vehicle"].includes(k))
      .map(([k, v]) => `${k}=${typeof v === "object" ? JSON.stringify(v) : v}`).join(" ");
    li.textContent = `[${fmt(e.t_s, 1)} s] ${e.kind}${who} ${rest}`;
    list.insertBefore(li, list.firstChild);
    while (list.children.length > 300) list.removeChild(list.lastChild);
  }
}

function onSnapshot(snap) {
  lastSnap = snap;
  window.swarmgcsLast = snap;
  if (!hello) return;
  $("clock").textContent = `t = ${fmt(snap.t_s, 1)} s`;
  const capture = snap.vehicles.filter((v) => v.state === "CAPTURE").length;
  $("summary").textContent = `capture ${capture}/${snap.vehicles.length} · violations ${snap.violations}` +
    (snap.settle_time_s !== null ? ` · settled ${fmt(snap.settle_time_s, 1)} s` : "");
  drawMap(snap);
  drawTable(snap);
  drawEvents(snap);
  document.body.dataset.seq = snap.seq;
}

window.addEventListener("resize", () => { if (lastSnap) drawMap(lastSnap); });
connect();
