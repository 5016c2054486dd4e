// Operator screen of a running cell: live status over server-sent events (/api/events),
// commands as POST /api/<command>, the state-machine diagram drawn from /api/machine.
"use strict";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
// Grid places (column, row) of the states: the pick cycle runs clockwise around rows 0 and 2.
const PLACES = {
  idle: [0, 1], homing: [1, 1], capturing: [2, 0], detecting: [3, 0], selecting: [4, 0],
  approaching: [5, 0], grasping: [5, 2], lifting: [4, 2], placing: [3, 2], retreating: [2, 2],
  done: [4, 1], fault: [0, 3], estopped: [1, 3], paused: [3, 3],
};
const CELL_W = 150, CELL_H = 76, BOX_W = 96, BOX_H = 30, PAD = 16;
const BENDS = [0, 30, -30, 55, -55, 85, -85];  // tried in turn until an edge clears every box
// Drawn as a legend instead of edges: they join (almost) every state.
const LEGEND_TRIGGERS = ["fail", "estop", "pause", "resume"];

let pictureCycle = null;

function pct(x) { return x === null || x === undefined ? "—" : `${Math.round(x * 100)} %`; }

function render(st) {
  $("system").textContent = st.system || "cdrgp cell";
  const state = $("state");
  state.textContent = st.state + (st.paused_from ? ` (at ${st.paused_from})` : "");
  state.dataset.state = st.state;
  $("cycle").textContent = st.cycle;
  $("picked").textContent = st.objects_picked;
  $("attempts").textContent = st.attempts;
  $("success").textContent = pct(st.success_rate);
  $("pending").textContent = st.pending && st.pending.length ? st.pending.join(", ") : "—";
  $("reason").textContent = st.end_reason || "—";
  $("arm-state").textContent = st.arm ? st.arm.state + (st.arm.message ? `: ${st.arm.message}` : "") : "—";
  $("token-row").hidden = !st.token_required;
  document.querySelectorAll("#diagram g.state").forEach((g) => {
    g.classList.toggle("current", g.dataset.state === st.state);
    g.classList.toggle("held", g.dataset.state === st.paused_from);
  });
  document.body.dataset.state = st.state;
  if (st.picture_cycle !== null && st.picture_cycle !== pictureCycle) {
    pictureCycle = st.picture_cycle;
    const img = $("picture");
    img.src = `/api/detection.png?cycle=${pictureCycle}`;
    img.hidden = false;
    $("no-picture").hidden = true;
  }
}

async function send(command) {
  const headers = {};
  const token = $("token").value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  const msg = $("message");
  try {
    const r = await fetch(`/api/${command}`, { method: "POST", headers });
    const body = await r.json();
    if (r.ok) {
      render(body);
      msg.textContent = `${command}: accepted`;
      msg.className = "ok";
    } else {
      msg.textContent = body.error || `${command}: HTTP ${r.status}`;
      msg.className = "";
    }
  } catch (err) {
    msg.textContent = `${command}: no answer from the cell (${err})`;
    msg.className = "";
  }
}

function el(name, attrs, text) {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== undefined) node.textContent = text;
  return node;
}

function centre(state) {
  const [c, r] = PLACES[state];
  return [PAD + c * CELL_W + BOX_W / 2, PAD + r * CELL_H + BOX_H / 2];
}

// Where the segment from the centre of a box towards (dx, dy) leaves the box.
function border(x, y, dx, dy) {
  const s = Math.min(Math.abs((BOX_W / 2 + 4) / (dx || 1e-9)), Math.abs((BOX_H / 2 + 4) / (dy || 1e-9)));
  return [x + dx * s, y + dy * s];
}

function hitsBox(px, py, skip) {
  return Object.keys(PLACES).some((s) => {
    if (skip.includes(s)) return false;
    const [x, y] = centre(s);
    return Math.abs(px - x) < BOX_W / 2 + 6 && Math.abs(py - y) < BOX_H / 2 + 6;
  });
}

// A quadratic curve from box `a` to box `b`, bent sideways just enough to miss other boxes.
function route(a, b, minBend) {
  const [x1, y1] = centre(a), [x2, y2] = centre(b);
  const len = Math.hypot(x2 - x1, y2 - y1), nx = -(y2 - y1) / len, ny = (x2 - x1) / len;
  const bends = minBend ? [minBend] : BENDS;
  let best = null;
  for (const bend of bends) {
    const cx = (x1 + x2) / 2 + nx * bend * 2, cy = (y1 + y2) / 2 + ny * bend * 2;
    let hits = 0;
    for (let t = 0.05; t < 0.96; t += 0.05) {
      const px = (1 - t) ** 2 * x1 + 2 * (1 - t) * t * cx + t * t * x2;
      const py = (1 - t) ** 2 * y1 + 2 * (1 - t) * t * cy + t * t * y2;
      if (hitsBox(px, py, [a, b])) hits++;
    }
    if (best === null || hits < best.hits) best = { cx, cy, hits };
    if (hits === 0) break;
  }
  const [sx, sy] = border(x1, y1, best.cx - x1, best.cy - y1);
  const [ex, ey] = border(x2, y2, best.cx - x2, best.cy - y2);
  return { d: `M ${sx} ${sy} Q ${best.cx} ${best.cy} ${ex} ${ey}`,
           mx: (sx + 2 * best.cx + ex) / 4, my: (sy + 2 * best.cy + ey) / 4 };
}

function drawDiagram(machine) {
  const svg = $("diagram");
  // unknown states (a newer server) go on an extra row
  let extra = 0;
  for (const s of machine.states) if (!(s in PLACES)) PLACES[s] = [extra++, 4];
  const rows = Math.max(...Object.values(PLACES).map((p) => p[1])) + 1;
  const cols = Math.max(...Object.values(PLACES).map((p) => p[0])) + 1;
  svg.setAttribute("viewBox", `0 0 ${PAD * 2 + (cols - 1) * CELL_W + BOX_W} ${PAD * 2 + (rows - 1) * CELL_H + BOX_H}`);
  const defs = el("defs", {});
  const marker = el("marker", { id: "arrow", viewBox: "0 0 10 10", refX: 9, refY: 5, markerWidth: 7,
                               markerHeight: 7, orient: "auto-start-reverse" });
  marker.appendChild(el("path", { d: "M 0 0 L 10 5 L 0 10 z", fill: "#6b7782" }));
  defs.appendChild(marker);
  svg.appendChild(defs);
  const edges = machine.transitions.filter((t) => t.source !== "*" && !LEGEND_TRIGGERS.includes(t.trigger));
  const seen = new Set(edges.map((t) => `${t.source}>${t.dest}`));
  for (const t of edges) {
    // an edge with a twin in the other direction bends away from it
    const r = route(t.source, t.dest, seen.has(`${t.dest}>${t.source}`) ? 7 : 0);
    svg.appendChild(el("path", { d: r.d, "marker-end": "url(#arrow)" }));
    svg.appendChild(el("text", { x: r.mx, y: r.my - 7, class: "edge" }, t.trigger));
  }
  for (const s of machine.states) {
    const [x, y] = centre(s);
    const g = el("g", { class: "state", "data-state": s, id: `node-${s}` });
    g.appendChild(el("rect", { x: x - BOX_W / 2, y: y - BOX_H / 2, width: BOX_W, height: BOX_H }));
    g.appendChild(el("text", { x, y }, s));
    svg.appendChild(g);
  }
  $("legend").textContent =
    "Not drawn: fail (any state → fault), estop (any state → estopped), " +
    `pause (${machine.pausable.join(", ")} → paused, at the next step), resume (paused → where it paused).`;
}

function listen() {
  const source = new EventSource("/api/events");
  source.onopen = () => { $("link").textContent = "live"; $("link").className = "link up"; };
  source.onmessage = (e) => render(JSON.parse(e.data));
  // EventSource reconnects by itself; say so meanwhile
  source.onerror = () => { $("link").textContent = "reconnecting…"; $("link").className = "link down"; };
}

async function main() {
  document.querySelectorAll("button[data-command]").forEach((b) =>
    b.addEventListener("click", () => send(b.dataset.command)));
  drawDiagram(await (await fetch("/api/machine")).json());
  listen();
}

main();
