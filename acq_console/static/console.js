// The operator console: state and live samples from /api/events, commands to /api/*.
"use strict";

const $ = (id) => document.getElementById(id);
const HISTORY = 150;          // samples kept per plotted stream
const PLOTTED = 6;            // lines per plot
const COLORS = ["#2454c5", "#c0262d", "#1a7f37", "#b35900", "#7b3fb5", "#0e7c86"];
const rows = new Map();       // client id -> {tr, cells, canvases: Map(stream -> canvas)}
const history = new Map();    // "client/stream" -> [[values...], ...]
const dirty = new Set();
let lastState = null;
let pictureStreams = new Set();  // a camera's streams: live thumbnails (JPEG), not plots

function fmtTime(ns) {
  if (!ns) return "-";
  const d = new Date(ns / 1e6);
  return d.toLocaleTimeString([], {hour12: false}) + "." + String(d.getMilliseconds()).padStart(3, "0");
}
function fmtBytes(n) {
  if (n === null || n === undefined) return "?";
  const units = ["B", "KB", "MB", "GB", "TB"];
  let i = 0;
  while (n >= 1000 && i < units.length - 1) { n /= 1000; i++; }
  return n.toFixed(i ? 1 : 0) + " " + units[i];
}
function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}

// -- state ----------------------------------------------------------------------------------
function renderState(st) {
  lastState = st;
  pictureStreams = new Set(st.picture_streams || []);
  $("session").textContent = st.session || "-";
  $("coordinator").textContent = st.coordinator_error ? "not answering" : "ok";
  $("coordinator").className = st.coordinator_error ? "bad" : "";
  renderRun(st.run);
  renderClients(st.clients || {});
  renderRuns(st.runs || []);
  renderEvents(st.events || []);
  $("stop").disabled = !st.run;
  $("start").disabled = !!st.run;
}

function renderRun(run) {
  const line = $("run-line"), warn = $("run-warnings");
  warn.replaceChildren();
  if (!run) { line.textContent = "no run in progress"; return; }
  line.replaceChildren(
    el("b", "", `run ${run.number}${run.name ? " '" + run.name + "'" : ""} `),
    el("span", "", `${run.state}, start ${fmtTime(run.scheduled_start_ns)} — verdict `),
    el("span", "verdict-" + run.verdict, run.verdict));
  for (const r of run.reasons || []) warn.appendChild(el("li", "", r));
}

function clientRow(cid) {
  let row = rows.get(cid);
  if (row) return row;
  const tr = el("tr");
  tr.dataset.client = cid;
  const names = ["id", "device", "state", "rates", "drops", "errors", "clock", "identity", "disk", "live"];
  const cells = {};
  for (const n of names) {
    const td = el("td", ["drops", "errors", "clock", "disk"].includes(n) ? "num" : (n === "identity" ? "identity" : ""));
    if (n === "live") td.className = "live";
    cells[n] = td;
    tr.appendChild(td);
  }
  cells.id.textContent = cid;
  row = {tr, cells, canvases: new Map()};
  rows.set(cid, row);
  const body = document.querySelector("#clients tbody");
  const after = [...rows.keys()].sort().indexOf(cid);
  body.insertBefore(tr, body.children[after] || null);
  return row;
}

function renderClients(clients) {
  const ids = Object.keys(clients).sort();
  $("client-count").textContent = `(${ids.length})`;
  for (const [cid, row] of rows) if (!(cid in clients)) { row.tr.remove(); rows.delete(cid); }
  for (const cid of ids) {
    const c = clients[cid], s = c.status || {}, row = clientRow(cid), k = row.cells;
    const state = c.state === "lost" ? "lost" : (s.state || c.state || "?");
    k.device.textContent = c.device || s.device || "?";
    k.state.textContent = state + (s.device_state && s.device_state !== "streaming" && s.device_state !== "open" ? ` (device ${s.device_state})` : "");
    k.state.className = "state-" + state;
    k.rates.textContent = Object.entries(s.rates || {}).map(([n, v]) => `${n.split("/")[1]} ${Math.round(v)} Hz`).join(", ") || "-";
    k.drops.textContent = s.dropped ?? 0;
    k.drops.classList.toggle("bad", (s.dropped || 0) > 0);
    k.errors.textContent = s.parse_errors ?? 0;
    k.errors.classList.toggle("warn", (s.parse_errors || 0) > 0);
    const clk = s.clock;
    k.clock.textContent = clk ? `${(clk.offset_ns / 1e6).toFixed(3)} ms ± ${(clk.error_ns / 1e6).toFixed(3)}` : "?";
    const info = s.device_info || {};
    k.identity.textContent = Object.entries(info).map(([a, b]) => `${a} ${b}`).join(", ") || "-";
    k.identity.title = k.identity.textContent;
    k.disk.textContent = fmtBytes(s.disk_free);
    for (const stream of s.streams || []) liveCanvas(row, stream);
  }
}

function renderRuns(runs) {
  const body = document.querySelector("#runs tbody");
  body.replaceChildren();
  for (const r of [...runs].reverse()) {
    const tr = el("tr");
    tr.dataset.run = r.number;
    tr.append(el("td", "num", r.number), el("td", "", r.name || ""), el("td", "", r.state),
      el("td", "", fmtTime(r.scheduled_start_ns)), el("td", "verdict verdict-" + r.verdict, r.verdict),
      el("td", "", (r.reasons || []).join("; ")), el("td", "", (r.notes || []).map((n) => n.text).join(" | ")));
    body.appendChild(tr);
  }
  if (!runs.length) body.appendChild(el("tr")).appendChild(el("td", "dim", "no runs yet")).colSpan = 7;
}

function renderEvents(events) {
  const list = $("events");
  list.replaceChildren();
  for (const e of [...events].reverse().slice(0, 100)) {
    const li = el("li", e.level);
    li.append(el("time", "", fmtTime(e.t_ns)), document.createTextNode(e.text));
    list.appendChild(li);
  }
}

// -- live -----------------------------------------------------------------------------------
function liveCanvas(row, stream) {
  let c = row.canvases.get(stream);
  if (c) return c;
  const picture = pictureStreams.has(stream);
  c = el(picture ? "img" : "canvas", picture ? "thumb" : "");
  if (picture) c.alt = stream;
  else { c.width = 120; c.height = 40; }
  c.title = stream;
  c.dataset.stream = stream;
  row.canvases.set(stream, c);
  row.cells.live.appendChild(c);
  return c;
}

function onLive(batch) {
  for (const s of batch) {
    const key = s.c + "/" + s.s;
    if (s.img || s.jpg) { history.set(key, s); }
    else {
      let h = history.get(key);
      if (!h) { h = []; history.set(key, h); }
      h.push(s.v);
      if (h.length > HISTORY) h.splice(0, h.length - HISTORY);
    }
    dirty.add(key);
  }
}

function drawImage(canvas, img) {
  const ctx = canvas.getContext("2d");
  const cw = canvas.width, ch = canvas.height;
  const scale = Math.min(cw / img.w, ch / img.h);
  const ox = (cw - img.w * scale) / 2, oy = (ch - img.h * scale) / 2;
  ctx.clearRect(0, 0, cw, ch);
  for (let y = 0; y < img.h; y++) for (let x = 0; x < img.w; x++) {
    const v = img.d[y * img.w + x];
    // white (no pressure) to dark red (the top of the raw range)
    ctx.fillStyle = `rgb(${255 - Math.round(v * 0.4)},${255 - Math.round(v * 0.92)},${255 - Math.round(v * 0.88)})`;
    ctx.fillRect(ox + x * scale, oy + y * scale, Math.ceil(scale), Math.ceil(scale));
  }
}

function plotChannels(rowsOfValues) {
  // the first PLOTTED channels that have a value (a pose's inactive stations are null)
  const first = rowsOfValues[rowsOfValues.length - 1];
  const out = [];
  for (let i = 0; i < first.length && out.length < PLOTTED; i++) if (first[i] !== null) out.push(i);
  return out;
}

function drawPlot(canvas, h) {
  const ctx = canvas.getContext("2d");
  const cw = canvas.width, ch = canvas.height;
  ctx.clearRect(0, 0, cw, ch);
  if (!h.length) return;
  const chans = plotChannels(h);
  let lo = Infinity, hi = -Infinity;
  for (const v of h) for (const i of chans) if (v[i] !== null) { lo = Math.min(lo, v[i]); hi = Math.max(hi, v[i]); }
  if (!(hi > lo)) { hi = lo + 1; }
  chans.forEach((i, n) => {
    ctx.strokeStyle = COLORS[n % COLORS.length];
    ctx.lineWidth = 1;
    ctx.beginPath();
    h.forEach((v, k) => {
      const x = (k / (HISTORY - 1)) * cw, y = ch - 2 - ((v[i] - lo) / (hi - lo)) * (ch - 4);
      k ? ctx.lineTo(x, y) : ctx.moveTo(x, y);
    });
    ctx.stroke();
  });
}

function frame() {
  for (const key of dirty) {
    const cut = key.indexOf("/");
    const row = rows.get(key.slice(0, cut));
    if (!row) continue;
    const canvas = liveCanvas(row, key.slice(cut + 1));
    const h = history.get(key);
    if (h.jpg) { canvas.src = "data:image/jpeg;base64," + h.jpg; canvas.dataset.t = String(h.t); canvas.dataset.seq = String(h.q); }
    else if (h.img) drawImage(canvas, h.img); else drawPlot(canvas, h);
    canvas.dataset.samples = String((Number(canvas.dataset.samples) || 0) + 1);
  }
  dirty.clear();
  requestAnimationFrame(frame);
}

// -- commands -------------------------------------------------------------------------------
async function command(path, body, what) {
  const msg = $("message");
  msg.className = "";
  msg.textContent = what + " ...";
  document.querySelectorAll("button").forEach((b) => { b.dataset.was = b.disabled; b.disabled = true; });
  try {
    const res = await fetch(path, {method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)});
    const doc = await res.json();
    if (!res.ok || doc.ok === false) throw new Error(doc.error || res.statusText);
    msg.textContent = describe(path, doc);
    return doc;
  } catch (err) {
    msg.className = "error";
    msg.textContent = `${what} failed: ${err.message}`;
    return null;
  } finally {
    document.querySelectorAll("button").forEach((b) => { b.disabled = b.dataset.was === "true"; });
    if (lastState) { $("stop").disabled = !lastState.run; $("start").disabled = !!lastState.run; }
  }
}

function describe(path, r) {
  const clients = Object.entries(r.clients || {});
  const bad = clients.filter(([, c]) => c.error || c.ok === false || (c.closed && c.closed !== "clean"));
  const tail = bad.length ? ` — ${bad.length} client(s) failed: ` + bad.map(([id, c]) => `${id}: ${c.error || c.closed}`).join("; ") : "";
  if (path.endsWith("/start")) return `run ${r.run}${r.name ? " '" + r.name + "'" : ""} ${r.state}, start at ${fmtTime(r.at_ns)} on ${clients.length} client(s)${tail}`;
  if (path.endsWith("/stop")) return `run ${r.run} stopped at ${fmtTime(r.at_ns)}${tail}`;
  return `note added to ${r.run ? "run " + r.run : "the session"}`;
}

$("start-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  command("/api/run/start", {name: $("run-name").value.trim(), at: $("run-at").value.trim()}, "start");
});
$("stop").addEventListener("click", () => command("/api/run/stop", {at: $("run-at").value.trim()}, "stop"));
$("note-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const text = $("note-text").value.trim();
  if (!text) { $("message").textContent = "write the note first"; return; }
  if (await command("/api/note", {text}, "note")) $("note-text").value = "";
});

// -- events ---------------------------------------------------------------------------------
function connect() {
  const es = new EventSource("/api/events");
  es.addEventListener("open", () => { $("link").textContent = "live"; $("link").className = ""; });
  es.addEventListener("error", () => { $("link").textContent = "reconnecting"; $("link").className = "bad"; });
  es.addEventListener("state", (ev) => renderState(JSON.parse(ev.data)));
  es.addEventListener("live", (ev) => onLive(JSON.parse(ev.data)));
}
connect();
requestAnimationFrame(frame);
