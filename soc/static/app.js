// SAFE-TAXI SOC console: one page, live over a WebSocket. No external code.
"use strict";
const SVG = "http://www.w3.org/2000/svg";
const COLORS = ["#4fc3f7", "#81c784", "#ffb74d", "#e57373", "#ba68c8", "#fff176", "#4db6ac", "#f06292"];
let MAP = null, USER = null, WS = null, LAST = null, frames = [], retry = 0, U = 1;
const colorOf = {};
const $ = (id) => document.getElementById(id);

function el(tag, attrs, parent) {
  const e = document.createElementNS(SVG, tag);
  for (const k in attrs || {}) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}
function h(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const k in attrs || {}) e.setAttribute(k, attrs[k]);
  if (text !== undefined) e.textContent = text;
  return e;
}
function fmt(v, d) { return (v === null || v === undefined) ? "–" : Number(v).toFixed(d); }
function utc(t) { return t ? new Date(t * 1000).toISOString().substring(11, 23) : "–"; }

// ------------------------------------------------------------------ login
// Every POST: a JSON body and the session's CSRF token (from the login answer or /api/me).
let CSRF = "";
async function api(path, opts) {
  const o = Object.assign({credentials: "same-origin"}, opts || {});
  o.headers = {"Content-Type": "application/json", "X-CSRF-Token": CSRF};
  if (o.method === "POST" && o.body === undefined) o.body = "{}";
  const r = await fetch(path, o);
  let body = null;
  try { body = await r.json(); } catch (e) { body = null; }
  return {status: r.status, body};
}
function showLogin(msg) {
  $("login").classList.remove("hidden");
  $("login-error").textContent = msg || "";
}
async function start() {
  const r = await api("/api/me");
  if (r.status !== 200) { showLogin(); return; }
  setUser(r.body);
  connect();
}
function setUser(u) {
  USER = u;
  CSRF = u.csrf || "";
  $("user").textContent = `${u.username} (${u.role})`;
  document.body.classList.toggle("viewer", u.role !== "operator");
  $("login").classList.add("hidden");
}
$("login-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const r = await api("/api/login", {method: "POST", body: JSON.stringify({username: $("username").value, password: $("password").value})});
  if (r.status !== 200) { showLogin((r.body && r.body.error) || "login failed"); return; }
  $("password").value = "";
  setUser(r.body);
  connect();
});
$("logout").addEventListener("click", async () => {
  await api("/api/logout", {method: "POST"});
  if (WS) WS.close();
  showLogin("logged out");
});
$("hold-all").addEventListener("click", () => send("/api/hold-all"));
$("reroute-button").addEventListener("click", () =>
  send(`/api/aircraft/${encodeURIComponent($("reroute-aircraft").value)}/reroute`, {to: $("reroute-to").value}));

async function send(path, body) {
  $("command-error").textContent = "";
  const r = await api(path, {method: "POST", body: body === undefined ? undefined : JSON.stringify(body)});
  if (r.status !== 200) $("command-error").textContent = `${r.status}: ${(r.body && r.body.error) || "refused"}`;
  return r;
}

// -------------------------------------------------------------- websocket
function connect() {
  if (WS && WS.readyState <= 1) return;
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  WS = new WebSocket(`${proto}//${location.host}/ws`);
  WS.onopen = () => { retry = 0; setLink(true); };
  WS.onclose = (ev) => {
    setLink(false);
    if (ev.code === 4001 || !USER) { showLogin("session ended"); return; }
    retry = Math.min(retry + 1, 10);
    setTimeout(() => api("/api/me").then((r) => r.status === 200 ? connect() : showLogin()), 300 * retry);
  };
  WS.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "map") { MAP = m.map; drawMap(); }
    else if (m.type === "state") { LAST = m.state; frames.push(performance.now()); update(m.state); }
    else if (m.type === "audit") addAudit(m.row, true);
    else if (m.type === "audit_init") { $("audit").tBodies[0].innerHTML = ""; m.rows.slice().reverse().forEach((r) => addAudit(r, true)); }
  };
}
function setLink(ok) {
  const s = $("link-status");
  s.textContent = ok ? "live" : "offline";
  s.className = "pill " + (ok ? "ok" : "bad");
}
setInterval(() => {
  const now = performance.now();
  frames = frames.filter((t) => now - t < 2000);
  $("rate").textContent = `${(frames.length / 2).toFixed(1)} Hz`;
}, 500);

// -------------------------------------------------------------------- map
let gWorld = null, gLabels = null, gDyn = null;
function drawMap() {
  const svg = $("map");
  svg.innerHTML = "";
  const [x0, x1, y0, y1] = MAP.bounds;
  svg.setAttribute("viewBox", `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`);
  $("map-name").textContent = MAP.name;
  // drawn to scale: one unit U of marker size per 20 m of map (1 on a lab floor), so that a
  // full-size airfield's markers, lines and labels stay visible
  U = Math.max(1, Math.max(x1 - x0, y1 - y0) / 20);
  svg.style.setProperty("--u", U);
  gWorld = el("g", {transform: "scale(1,-1)"}, svg);
  const line = (pts) => pts.map((p) => p.join(",")).join(" ");
  for (const ring of MAP.aprons || []) el("polygon", {class: "apron", points: line(ring)}, gWorld);
  for (const r of MAP.runways || []) el("polyline", {class: "runway", "data-testid": `runway-${r.id}`, points: line(r.points)}, gWorld);
  for (const t of MAP.taxiways) {
    const pts = line(t.points);
    el("polyline", {class: "taxiway", points: pts}, gWorld);
    el("polyline", {class: "taxiway-centre", points: pts}, gWorld);
  }
  for (const x of MAP.intersections) el("circle", {class: "zone", cx: x.center[0], cy: x.center[1], r: x.radius}, gWorld);
  const mark = (cls, id, p) => el("rect", {class: cls, "data-testid": `${cls}-${id}`, x: p[0] - 0.15 * U, y: p[1] - 0.15 * U, width: 0.3 * U, height: 0.3 * U}, gWorld);
  for (const hp of MAP.holding_points || []) mark("holding", hp.id, hp.position);
  for (const st of MAP.stands || []) mark("stand", st.id, st.position);
  for (const o of MAP.obstacles) el("circle", {class: "obstacle", "data-testid": `obstacle-${o.id}`, cx: o.position[0], cy: o.position[1], r: o.radius}, gWorld);
  gDyn = el("g", {}, gWorld);
  gLabels = el("g", {}, svg);
  for (const x of MAP.intersections) { const t = el("text", {x: x.center[0] + x.radius * 0.7, y: -(x.center[1] + x.radius * 0.8)}, gLabels); t.textContent = x.id; }
  for (const o of MAP.obstacles) { const t = el("text", {x: o.position[0] + 0.25, y: -o.position[1]}, gLabels); t.textContent = o.id; }
  if (MAP.stands && MAP.stands.length) {  // a map from a layout: name the taxiways, stands and holding positions
    for (const tw of MAP.taxiways) {
      const p = tw.points[Math.floor(tw.points.length / 2)], q = tw.points[Math.max(0, Math.floor(tw.points.length / 2) - 1)];
      const t = el("text", {class: "tw-label", x: (p[0] + q[0]) / 2 + 0.2 * U, y: -(p[1] + q[1]) / 2}, gLabels); t.textContent = tw.id;
    }
    for (const sp of [...MAP.stands, ...(MAP.holding_points || [])]) {
      const t = el("text", {class: "hp-label", x: sp.position[0] + 0.25 * U, y: -sp.position[1] + 0.3 * U}, gLabels); t.textContent = sp.id;
    }
    for (const r of MAP.runways || []) {
      const ends = r.id.includes("/") ? r.id.split("/") : [r.id, r.id];
      [r.points[0], r.points[r.points.length - 1]].forEach((p, i) => { const t = el("text", {x: p[0], y: -p[1] - 0.4 * U}, gLabels); t.textContent = ends[i]; });
    }
  }
  Object.keys(MAP.routes).forEach((id, i) => { colorOf[id] = COLORS[i % COLORS.length]; });
  // a layout: the operator reroutes an aircraft to a stand or holding position (built once, not per update)
  const layout = Boolean(MAP.stands && MAP.stands.length);
  $("reroute").classList.toggle("hidden", !layout);
  if (layout) {
    const fill = (sel, ids) => { sel.innerHTML = ""; for (const id of ids) sel.appendChild(h("option", {value: id}, id)); };
    fill($("reroute-aircraft"), Object.keys(MAP.routes));
    fill($("reroute-to"), [...(MAP.holding_points || []), ...MAP.stands].map((p) => p.id));
  }
}
function update(s) {
  if (!MAP) return;
  drawAircraft(s);
  drawTracked(s);
  drawQueue(s);
  drawHealth(s);
  drawAlerts(s);
  drawSchedule(s);
}
function drawAircraft(s) {
  gDyn.innerHTML = "";
  for (const l of Array.from(gLabels.querySelectorAll(".ac-label, .tr-label"))) l.remove();
  for (const a of s.aircraft) {
    const c = colorOf[a.id] || "#fff";
    const route = a.route || MAP.routes[a.id];
    if (route) el("polyline", {class: "route", stroke: c, "stroke-dasharray": a.route ? "" : "0.1 0.1", points: route.map((p) => p.join(",")).join(" ")}, gDyn);
    if (a.trail && a.trail.length > 1) el("polyline", {class: "trail", stroke: c, points: a.trail.map((p) => p.join(",")).join(" ")}, gDyn);
    if (!a.position) continue;
    const deg = (a.heading || 0) * 180 / Math.PI;
    const cleared = a.cleared;
    const g = el("g", {class: `aircraft-marker state-${a.state_name}`, id: `ac-${a.id}`, "data-testid": `marker-${a.id}`,
      "data-x": a.position[0].toFixed(3), "data-y": a.position[1].toFixed(3), "data-state": a.state_name,
      "data-next-hold": (cleared && cleared.next_hold) || "",
      transform: `translate(${a.position[0]},${a.position[1]}) rotate(${deg}) scale(${U})`}, gDyn);
    el("polygon", {class: "aircraft-body", points: "0.32,0 -0.2,0.2 -0.1,0 -0.2,-0.2", fill: c}, g);
    const t = el("text", {class: "ac-label", x: a.position[0] + 0.3 * U, y: -a.position[1] - 0.25 * U}, gLabels);
    // the cleared route (its taxiways) and the next holding point on it, as a tower says it
    t.textContent = `${a.id} ${a.state_name}` + (cleared ? ` via ${cleared.taxiways.join(" ")}` : "") + (cleared && cleared.next_hold ? ` hold ${cleared.next_hold}` : "");
  }
}
// the obstacles the aircraft track live (ADSB_VEHICLE), unlike the map's planned ones:
// a hollow diamond at the reported position, the velocity as a 1 s vector
function drawTracked(s) {
  for (const o of s.tracked || []) {
    const [x, y] = o.position;
    const g = el("g", {class: "tracked", "data-testid": `tracked-${o.id}`, "data-x": x.toFixed(3), "data-y": y.toFixed(3),
      "data-callsign": o.callsign}, gDyn);
    el("polygon", {class: "tracked-body", points: `${x + 0.18},${y} ${x},${y + 0.18} ${x - 0.18},${y} ${x},${y - 0.18}`}, g);
    if (o.velocity) el("line", {class: "tracked-velocity", x1: x, y1: y, x2: x + o.velocity[0], y2: y + o.velocity[1]}, g);
    const t = el("text", {class: "tr-label", x: x + 0.22, y: -y + 0.3}, gLabels);
    t.textContent = `${o.callsign} (${o.seen_by.join(",")}, ${fmt(o.age_s, 1)} s)`;
  }
}

// ------------------------------------------------------------------ queue
// The rows (and their buttons) are kept from one snapshot to the next and updated in place:
// rebuilt at 10 Hz, a button would be replaced under the operator's pointer and the click lost.
const COMMANDS = [["approve", "approve"], ["deny", "deny"], ["hold", "hold"], ["resume", ""], ["abort", "deny"]];
const queueRows = new Map();  // aircraft id -> {tr, cells, buttons, op}
function setText(e, t) { if (e.textContent !== t) e.textContent = t; }
function queueRow(id, op) {
  const old = queueRows.get(id);
  if (old && old.op === op) return old;
  if (old) old.tr.remove();
  const tr = h("tr", {"data-testid": `queue-${id}`});
  const cells = [{}, {}, {"data-testid": `status-${id}`}, {}].map((attrs) => tr.appendChild(h("td", attrs)));
  const td = tr.appendChild(h("td", {}));
  const buttons = {};
  if (op) {
    for (const [cmd, cls] of COMMANDS) {
      const b = h("button", {class: cls, "data-testid": `${cmd}-${id}`}, cmd[0].toUpperCase() + cmd.slice(1));
      b.addEventListener("click", () => send(`/api/aircraft/${encodeURIComponent(id)}/${cmd}`));
      buttons[cmd] = td.appendChild(b);
    }
  }
  const row = {tr, cells, buttons, op};
  queueRows.set(id, row);
  return row;
}
function drawQueue(s) {
  const tb = $("queue").tBodies[0];
  const op = Boolean(USER && USER.role === "operator");
  const seen = new Set();
  s.aircraft.forEach((a, i) => {
    const q = a.clearance;
    const row = queueRow(a.id, op);
    seen.add(a.id);
    setText(row.cells[0], `${a.id} (#${a.system_id})`);
    setText(row.cells[1], a.state_name);
    setText(row.cells[2], q ? `${q.status}${q.clearance_id !== null ? " #" + q.clearance_id : ""}` : "–");
    setText(row.cells[3], q && q.start ? utc(q.start) : "–");
    if (op) {
      row.buttons.approve.disabled = !(q && q.status === "pending");
      row.buttons.deny.disabled = !(q && ["requested", "uploading", "pending"].includes(q.status));
    }
    if (tb.children[i] !== row.tr) tb.insertBefore(row.tr, tb.children[i] || null);
  });
  for (const [id, row] of queueRows) {
    if (!seen.has(id)) { row.tr.remove(); queueRows.delete(id); }
  }
}
function drawHealth(s) {
  const tb = $("health").tBodies[0];
  tb.innerHTML = "";
  for (const a of s.aircraft) {
    const x = a.health;
    const tr = h("tr", {});
    tr.appendChild(h("td", {}, a.id));
    tr.appendChild(h("td", {class: x.link_ok ? "" : "error"}, x.link_age_s === null ? "never" : (x.link_ok ? "ok " : "LOST ") + fmt(x.link_age_s, 1) + " s"));
    tr.appendChild(h("td", {class: x.mocap_ok ? "" : "error"}, x.mocap_ok ? "ok" : "no"));
    tr.appendChild(h("td", {}, fmt(x.solve_ms, 2)));
    tr.appendChild(h("td", {}, fmt(x.min_h, 3)));
    tr.appendChild(h("td", {}, fmt(x.fallbacks, 0)));
    tr.appendChild(h("td", {}, `${fmt(x.sig_rej, 0)} / ${x.soc_rejected}`));
    tb.appendChild(tr);
  }
}
function drawAlerts(s) {
  const ul = $("alerts");
  ul.innerHTML = "";
  if (!s.alerts.length) ul.appendChild(h("li", {class: "none"}, "no alerts"));
  for (const a of s.alerts) ul.appendChild(h("li", {class: a.kind, "data-testid": `alert-${a.kind}-${a.aircraft}`}, `${utc(a.since)} ${a.kind} ${a.aircraft}: ${a.text}`));
}

// --------------------------------------------------------------- schedule
function drawSchedule(s) {
  const tl = $("timeline"), gr = $("graph");
  tl.innerHTML = ""; gr.innerHTML = "";
  if (!s.schedule || !s.schedule.intersections.length) return;
  const sch = s.schedule, epoch = sch.epoch;
  const W = tl.clientWidth || 500, rowH = 16, left = 60;
  let rows = 0;
  for (const x of sch.intersections) rows += x.aircraft.length + 1;
  tl.setAttribute("viewBox", `0 0 ${W} ${rows * rowH + 24}`);
  tl.style.height = `${rows * rowH + 24}px`;
  let tmax = 1;
  for (const x of sch.intersections) tmax = Math.max(tmax, ...x.t_out, ...x.eta_out);
  const now = s.time - epoch;
  const X = (t) => left + (W - left - 10) * t / tmax;
  let y = 4;
  for (const x of sch.intersections) {
    const tt = el("text", {class: "tl-text", x: 2, y: y + 11}, tl); tt.textContent = x.id;
    y += rowH;
    x.aircraft.forEach((id, i) => {
      const t = el("text", {class: "tl-text", x: 8, y: y + 11}, tl); t.textContent = id;
      const c = colorOf[id] || "#fff";
      el("rect", {class: "tl-eta", stroke: c, x: X(x.eta_in[i]), y: y + 2, width: Math.max(1, X(x.eta_out[i]) - X(x.eta_in[i])), height: rowH - 5}, tl);
      el("rect", {class: "tl-res", fill: c, x: X(x.t_in[i]), y: y + 5, width: Math.max(1, X(x.t_out[i]) - X(x.t_in[i])), height: rowH - 11}, tl);
      y += rowH;
    });
  }
  el("line", {class: "tl-axis", x1: left, x2: W - 10, y1: y + 2, y2: y + 2}, tl);
  for (let t = 0; t <= tmax; t += Math.max(1, Math.round(tmax / 8))) {
    const lt = el("text", {class: "tl-text", x: X(t) - 4, y: y + 16}, tl); lt.textContent = `${t}s`;
  }
  if (now >= 0 && now <= tmax) el("line", {class: "tl-now", x1: X(now), x2: X(now), y1: 0, y2: y}, tl);
  // conflict graph of the first intersection (one per intersection side by side)
  const GW = gr.clientWidth || 400, n = sch.intersections.length, cw = GW / n;
  gr.setAttribute("viewBox", `0 0 ${GW} 170`);
  sch.intersections.forEach((x, k) => {
    const cx = cw * k + cw / 2, cy = 85, R = 60, pos = {};
    x.aircraft.forEach((id, i) => { const a = -Math.PI / 2 + 2 * Math.PI * i / x.aircraft.length; pos[id] = [cx + R * Math.cos(a), cy + R * Math.sin(a)]; });
    for (const [a, b] of x.conflict_edges) el("line", {class: "g-edge", x1: pos[a][0], y1: pos[a][1], x2: pos[b][0], y2: pos[b][1]}, gr);
    x.aircraft.forEach((id) => {
      el("circle", {class: "g-node", cx: pos[id][0], cy: pos[id][1], r: 13, fill: colorOf[id] || "#888"}, gr);
      const t = el("text", {class: "g-text", x: pos[id][0], y: pos[id][1] + 4}, gr);
      t.textContent = `${id}:${x.order.indexOf(id) + 1}`;
    });
    const lt = el("text", {class: "g-text", x: cx, y: 12}, gr); lt.textContent = `${x.id}: ${x.order.join(" → ")}`;
  });
}

// ------------------------------------------------------------------ audit
function addAudit(r, top) {
  const tb = $("audit").tBodies[0];
  if (tb.querySelector(`[data-id="${r.id}"]`)) return;
  const tr = h("tr", {"data-id": r.id, "data-kind": r.kind, "data-testid": `audit-${r.id}`});
  tr.appendChild(h("td", {}, r.id));
  tr.appendChild(h("td", {}, r.time_utc.substring(11, 23)));
  tr.appendChild(h("td", {}, r.kind));
  tr.appendChild(h("td", {}, r.operator));
  tr.appendChild(h("td", {}, r.aircraft));
  tr.appendChild(h("td", {class: "details"}, JSON.stringify(r.details)));
  if (top) tb.insertBefore(tr, tb.firstChild); else tb.appendChild(tr);
  while (tb.rows.length > 200) tb.deleteRow(tb.rows.length - 1);
}

start();
