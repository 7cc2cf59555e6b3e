// The annotation page: a run's camera views synchronised on one time, its timeline, labels made with keys.
// Every instant is an integer count of nanoseconds from the run's scheduled start (coordinator clock).
"use strict";

const $ = (id) => document.getElementById(id);
const COLORS = ["#2454c5", "#c0262d", "#1a7f37", "#b35900", "#7b3fb5", "#0e7c86", "#8a6d00", "#b8326b"];
const LANE = {axis: 18, signal: 30, notes: 20, annotator: 18};
const FALLBACK_STEP_NS = 33333333;  // a step without camera views: a 30 frame/s video's period
const S = {session: null, keys: new Map(), run: null, t: 0, playing: false, last: 0, pending: null,
           views: [], ticks: [], labels: [], waiters: []};

function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}
function say(text, error) { $("message").textContent = text; $("message").className = error ? "error" : ""; }
function secs(ns, digits = 3) { return (ns / 1e9).toFixed(digits); }
function colour(name) {
  let h = 0;
  for (const c of name) h = (h * 31 + c.charCodeAt(0)) >>> 0;
  return COLORS[h % COLORS.length];
}
// "12.345678901" -> 12345678901 exactly (no floating-point product)
function parseSeconds(text) {
  const m = /^\s*(-?)(\d*)(?:\.(\d{0,9})\d*)?\s*$/.exec(text);
  if (!m || (m[2] === "" && (m[3] || "") === "")) return null;
  const ns = Number(m[2] || "0") * 1e9 + Number(((m[3] || "") + "000000000").slice(0, 9));
  return m[1] ? -ns : ns;
}
// the index of the last element of sorted `arr` at or before `t` (-1: none)
function lastAtOrBefore(arr, t) {
  let lo = 0, hi = arr.length;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (arr[mid] <= t) lo = mid + 1; else hi = mid; }
  return lo - 1;
}
async function getJSON(url, init) {
  const r = await fetch(url, init);
  const doc = await r.json().catch(() => ({error: `${r.status} ${r.statusText}`}));
  if (!r.ok) throw new Error(doc.error || r.statusText);
  return doc;
}

// -- session and runs -----------------------------------------------------------------------
async function start() {
  const doc = await getJSON("/api/session");
  S.session = doc;
  $("session").textContent = doc.session;
  $("annotator").value = doc.annotator || localStorage.getItem("handle-annotator") || "";
  $("annotator").addEventListener("change", () => localStorage.setItem("handle-annotator", $("annotator").value.trim()));
  for (const e of doc.dictionary) S.keys.set(e.key, e);
  renderDictionary();
  for (const r of doc.runs) {
    const o = el("option", "", `${r.number}${r.name && r.name !== "run-" + String(r.number).padStart(3, "0") ? " " + r.name : ""}`
      + ` (${r.cameras.length} camera${r.cameras.length === 1 ? "" : "s"})`);
    o.value = r.number;
    $("run").appendChild(o);
  }
  const asked = Number(new URLSearchParams(location.search).get("run"));
  if (doc.runs.some((r) => r.number === asked)) $("run").value = asked;
  $("run").addEventListener("change", () => openRun(Number($("run").value)));
  if (doc.runs.length) await openRun(Number($("run").value));
}

async function openRun(number) {
  stop();
  S.pending = null;
  const run = await getJSON(`/api/run/${number}`);
  S.run = run;
  S.labels = run.labels;
  $("views").replaceChildren();
  S.views = run.views.map((v, k) => makeView(v, k));
  S.ticks = [...new Set(run.views.flatMap((v) => v.t))].sort((a, b) => a - b);
  $("no-views").hidden = run.views.length > 0;
  const problems = $("problems");
  problems.replaceChildren(...run.problems.map((p) => el("li", "", p)));
  renderLabels();
  refreshAgreement();
  document.body.dataset.run = number;
  await seek(Math.max(0, run.span[0]));
}

function makeView(v, k) {
  const fig = el("figure", "view");
  fig.dataset.view = k;
  const caption = el("figcaption", "", `${v.client} ${v.stream}`);
  let img = null;
  if (v.refused) {
    fig.appendChild(el("div", "refused", `${v.client} ${v.stream}: ${v.refused}`));
  } else {
    img = el("img");
    img.alt = `${v.client} ${v.stream}`;
    img.addEventListener("load", () => drawn(view));
    img.addEventListener("error", () => { say(`${v.client} ${v.stream}: frame ${img.dataset.loading} did not load`, true); drawn(view); });
    fig.appendChild(img);
  }
  fig.appendChild(caption);
  $("views").appendChild(fig);
  const view = {...v, index: k, img, caption, want: -2, shown: -2};
  return view;
}

// -- time -------------------------------------------------------------------------------------
// Show instant t in every view; resolves when every view has drawn its frame for t.
function seek(t) {
  if (!S.run) return Promise.resolve();
  S.t = Math.min(Math.max(Math.round(t), S.run.span[0]), S.run.span[1]);
  for (const v of S.views) {
    const i = lastAtOrBefore(v.t, S.t);
    if (i === v.want || !v.img) continue;
    v.want = i;
    if (i < 0) {
      v.img.removeAttribute("src");
      v.img.style.visibility = "hidden";
      v.shown = i;
      caption(v);
      continue;
    }
    v.img.dataset.loading = i;
    v.img.src = `/api/run/${S.run.number}/frame?view=${v.index}&i=${i}`;
  }
  showTime();
  const done = new Promise((resolve) => S.waiters.push(resolve));
  settle();
  return done;
}

function drawn(v) {
  const i = Number(v.img.dataset.loading);
  v.img.decode().catch(() => null).then(() => {
    if (Number(v.img.dataset.loading) !== i) return;  // a later seek replaced it meanwhile
    v.shown = i;
    v.img.dataset.index = i;
    v.img.style.visibility = "visible";
    caption(v);
    settle();
  });
}

function settle() {
  if (S.views.every((v) => !v.img || v.shown === v.want)) {
    const ws = S.waiters;
    S.waiters = [];
    for (const w of ws) w();
  }
}

function caption(v) {
  v.caption.textContent = v.shown < 0 ? `${v.client} ${v.stream} · no frame yet`
    : `${v.client} ${v.stream} · frame ${v.shown + 1}/${v.t.length} at ${secs(v.t[v.shown])} s`;
}

function showTime() {
  $("clock").textContent = `${secs(S.t)} s of ${secs(S.run.span[1] - S.run.span[0], 1)} s`;
  if (document.activeElement !== $("time")) $("time").value = secs(S.t, 6);
  drawTimeline();
}

function step(dir) {
  if (!S.ticks.length) return seek(S.t + dir * FALLBACK_STEP_NS);
  const j = lastAtOrBefore(S.ticks, S.t);
  const k = Math.min(Math.max(j + dir, 0), S.ticks.length - 1);
  return seek(S.ticks[k]);
}

function play() {
  if (S.playing) return stop();
  if (S.t >= S.run.span[1]) S.t = S.run.span[0];
  S.playing = true;
  S.last = performance.now();
  $("play").textContent = "Pause";
  requestAnimationFrame(tick);
}
function stop() {
  S.playing = false;
  $("play").textContent = "Play";
}
function tick(now) {
  if (!S.playing) return;
  const dt = (now - S.last) * 1e6 * Number($("speed").value);
  S.last = now;
  seek(S.t + dt);
  if (S.t >= S.run.span[1]) return stop();
  requestAnimationFrame(tick);
}

// -- labels -------------------------------------------------------------------------------------
async function onKey(entry) {
  const annotator = $("annotator").value.trim();
  if (!annotator) { say("who labels? type your name in the annotator field first", true); $("annotator").focus(); return; }
  if (entry.kind === "instant") return store(entry, S.t, S.t, annotator);
  const p = S.pending;
  if (p && p.entry.key === entry.key) {
    if (p.start === S.t) { say(`${entry.name}: the interval is empty; move the time, then press ${entry.key} again`, true); return; }
    S.pending = null;
    renderDictionary();
    return store(entry, p.start, S.t, annotator);
  }
  if (p) { // another interval key: the pending one ends here and the new one starts here
    if (p.start !== S.t) store(p.entry, p.start, S.t, annotator);
  }
  S.pending = {entry, start: S.t};
  renderDictionary();
  drawTimeline();
  say(`${entry.name} from ${secs(S.t)} s: press ${entry.key} again at its end (Esc cancels)`);
}

async function store(entry, a, b, annotator) {
  try {
    const doc = await getJSON(`/api/run/${S.run.number}/labels`, {
      method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({key: entry.key, start: Math.min(a, b), end: Math.max(a, b), annotator})});
    S.labels.push(doc.label);
    renderLabels();
    refreshAgreement();
    const x = doc.label;
    say(`stored ${x.label} ${x.instant ? "at " + secs(x.start) : secs(x.start) + "–" + secs(x.end)} s by ${x.by} (label ${x.id})`);
  } catch (err) {
    say(`not stored: ${err.message}`, true);
  }
}

function renderDictionary() {
  const body = $("dictionary").querySelector("tbody");
  body.replaceChildren();
  for (const e of S.keys.values()) {
    const tr = el("tr", S.pending && S.pending.entry.key === e.key ? "pending" : "");
    tr.dataset.key = e.key;
    const kbd = el("td");
    kbd.appendChild(el("kbd", "", e.key));
    tr.append(kbd, el("td", "", e.name), el("td", "", e.kind), el("td", "dim", e.group || ""));
    tr.title = e.description || "";
    body.appendChild(tr);
  }
}

function renderLabels() {
  const body = $("labels").querySelector("tbody");
  const rows = [...S.labels].sort((x, y) => x.start - y.start || x.by.localeCompare(y.by) || x.id - y.id);
  body.replaceChildren(...rows.map((x) => {
    const tr = el("tr");
    tr.dataset.id = x.id;
    tr.append(el("td", "", x.by), el("td", "", x.label), el("td", "", secs(x.start, 6)),
              el("td", "", secs(x.end, 6)), el("td", "dim", x.note));
    return tr;
  }));
  $("label-count").textContent = `${rows.length}, by ${new Set(rows.map((x) => x.by)).size} annotator(s)`;
  drawTimeline();
}

async function refreshAgreement() {
  const body = $("agreement").querySelector("tbody");
  try {
    const doc = await getJSON(`/api/run/${S.run.number}/agreement`);
    $("agreement-grid").textContent = doc.grid_of ? `frame grid of ${doc.grid_of}` : "";
    body.replaceChildren(...doc.pairs.map((p) => {
      const tr = el("tr");
      const overlap = Object.entries(p.overlap).map(([k, v]) => `${k} ${v.toFixed(2)}`).join(", ");
      tr.append(el("td", "", `${p.a} / ${p.b}`), el("td", "", p.cells), el("td", "", p.observed.toFixed(3)),
                el("td", "", p.kappa === null ? "n/a" : p.kappa.toFixed(3)),
                el("td", "", `${p.instants_matched}/${p.instants}`), el("td", "", overlap));
      return tr;
    }));
    if (!doc.pairs.length) body.replaceChildren(el("tr", "dim", "two annotators' labels are needed"));
  } catch (err) {
    body.replaceChildren(el("tr", "bad", err.message));
  }
}

// -- timeline -----------------------------------------------------------------------------------
function annotators() { return [...new Set([...S.labels.map((x) => x.by), $("annotator").value.trim()].filter(Boolean))].sort(); }

function drawTimeline() {
  const c = $("timeline");
  if (!S.run) return;
  const who = annotators();
  const height = LANE.axis + S.run.signals.length * LANE.signal + LANE.notes + Math.max(1, who.length) * LANE.annotator + 4;
  const ratio = window.devicePixelRatio || 1;
  const w = c.clientWidth;
  if (c.height !== Math.round(height * ratio) || c.width !== Math.round(w * ratio)) {
    c.width = Math.round(w * ratio);
    c.height = Math.round(height * ratio);
    c.style.height = height + "px";
  }
  const g = c.getContext("2d");
  g.setTransform(ratio, 0, 0, ratio, 0, 0);
  g.clearRect(0, 0, w, height);
  g.font = "11px system-ui, sans-serif";
  const [lo, hi] = S.run.span, x = (t) => 4 + (t - lo) / Math.max(1, hi - lo) * (w - 8);
  let y = 0;
  g.fillStyle = "#6b7483";
  const every = niceStep((hi - lo) / 1e9 / 10);
  for (let s = Math.ceil(lo / 1e9 / every) * every; s * 1e9 <= hi; s += every) {
    g.fillRect(x(s * 1e9), 12, 1, 6);
    g.fillText(`${+s.toFixed(3)} s`, x(s * 1e9) + 2, 10);
  }
  y = LANE.axis;
  for (const [k, s] of S.run.signals.entries()) {
    drawSignal(g, s, x, y, LANE.signal - 4, COLORS[k % COLORS.length]);
    y += LANE.signal;
  }
  for (const [list, mark] of [[S.run.notes, "#b35900"], [S.run.markers, "#7b3fb5"]]) {
    for (const n of list) {
      g.fillStyle = mark;
      g.fillRect(x(n.t), LANE.axis, 1, y - LANE.axis + LANE.notes);
      g.fillText(n.text, x(n.t) + 3, y + 13);
    }
  }
  y += LANE.notes;
  for (const name of who) {
    drawAnnotator(g, name, x, y, LANE.annotator - 3);
    y += LANE.annotator;
  }
  g.fillStyle = "#c0262d";
  g.fillRect(x(S.t) - 0.5, 0, 2, height);
}

function niceStep(s) {
  const p = Math.pow(10, Math.floor(Math.log10(Math.max(s, 1e-3))));
  return [1, 2, 5, 10].map((m) => m * p).find((m) => m >= s);
}

function drawSignal(g, s, x, y, h, col) {
  const vals = s.v.filter((v) => v !== null);
  const min = Math.min(...vals), max = Math.max(...vals), span = max - min || 1;
  g.strokeStyle = col;
  g.lineWidth = 1;
  g.beginPath();
  let up = true;
  s.t.forEach((t, i) => {
    if (s.v[i] === null) { up = true; return; }
    const py = y + h - (s.v[i] - min) / span * h;
    if (up) g.moveTo(x(t), py); else g.lineTo(x(t), py);
    up = false;
  });
  g.stroke();
  g.fillStyle = "#1d2430";
  g.fillText(`${s.client}: ${s.what}`, 6, y + 10);
}

function drawAnnotator(g, name, x, y, h) {
  g.fillStyle = "#6b7483";
  g.fillText(name, 6, y + h - 3);
  for (const lab of S.labels.filter((l) => l.by === name)) {
    g.fillStyle = colour(lab.label);
    if (lab.instant) { g.fillRect(x(lab.start) - 2, y, 4, h); continue; }
    g.fillRect(x(lab.start), y, Math.max(1, x(lab.end) - x(lab.start)), h);
    g.fillStyle = "#fff";
    if (x(lab.end) - x(lab.start) > 60) g.fillText(lab.label, x(lab.start) + 3, y + h - 4);
  }
  if (S.pending && name === $("annotator").value.trim()) {
    g.fillStyle = colour(S.pending.entry.name) + "66";
    const a = Math.min(S.pending.start, S.t), b = Math.max(S.pending.start, S.t);
    g.fillRect(x(a), y, Math.max(1, x(b) - x(a)), h);
  }
}

function timeAt(ev) {
  const r = $("timeline").getBoundingClientRect(), [lo, hi] = S.run.span;
  return lo + (ev.clientX - r.left - 4) / Math.max(1, r.width - 8) * (hi - lo);
}

// -- controls -------------------------------------------------------------------------------------
$("play").addEventListener("click", play);
$("back").addEventListener("click", () => { stop(); step(-1); });
$("forward").addEventListener("click", () => { stop(); step(1); });
$("transport").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const t = parseSeconds($("time").value);
  if (t === null) { say(`${$("time").value}: give a time in seconds, e.g. 2.5`, true); return; }
  stop();
  $("time").blur();
  seek(t);
});
$("timeline").addEventListener("mousedown", (ev) => {
  if (!S.run) return;
  stop();
  seek(timeAt(ev));
  const move = (e) => seek(timeAt(e));
  window.addEventListener("mousemove", move);
  window.addEventListener("mouseup", () => window.removeEventListener("mousemove", move), {once: true});
});
window.addEventListener("resize", drawTimeline);
document.addEventListener("keydown", (ev) => {
  if (ev.target.closest && ev.target.closest("input, select, textarea") || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  if (!S.run) return;
  if (ev.key === " ") { ev.preventDefault(); play(); return; }
  if (ev.key === "ArrowRight" || ev.key === "ArrowLeft") { ev.preventDefault(); stop(); step(ev.key === "ArrowRight" ? 1 : -1); return; }
  if (ev.key === "Escape") { if (S.pending) say(`${S.pending.entry.name} cancelled`); S.pending = null; renderDictionary(); drawTimeline(); return; }
  const entry = S.keys.get(ev.key);
  if (entry) { ev.preventDefault(); onKey(entry); }
});

window.annotate = {seek, step, state: S, ready: start().catch((err) => say(err.message, true))};
