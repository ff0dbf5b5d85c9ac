// The raceline workbench: load a track, optimize, look, drag control points, re-optimize a
// section, compare, export. Every number shown comes from the service's REST API; the form
// is built from its OpenAPI document. `window.workbench` exposes the state for the browser
// test (tests/browser/workbench.py).
import {
  el, clear, speedSegments, speedColour, polyline, pairsPolyline, drawProfiles,
  stationAtS, stationNear,
} from "./plot.js";

const $ = (id) => document.getElementById(id);

// Parts every optimize asks for: the default ones plus the two sent only on request.
const OPTIMIZE_INCLUDE = "metrics,path,reference,reference_path,solver,spline,timings_ms,track," +
  "max_track_limit_violation_m,min_edge_distance_m,max_custom_limit_violation_m,track_limit_excursions";
const EVALUATE_INCLUDE = "metrics,path,max_track_limit_violation_m,min_edge_distance_m,track_limit_excursions";
// Fields with their own controls, not form inputs.
const NOT_IN_FORM = new Set(["section", "limits", "initial_spline", "include"]);
const DRAG_DEBOUNCE_MS = 60;
const NUDGE_M = 0.25;

const state = {
  schema: null,        // components.schemas of /openapi.json
  trackName: null,
  track: null,         // the service's `track` part: {closed, points, left_edge, right_edge}
  pendingTrack: null,  // what the next optimize sends as `track` (a JSON text or an object)
  result: null,        // the last optimize document
  spline: null,        // the current spline (a copy of result.spline, possibly edited)
  edited: false,
  edit: null,          // the evaluate document of the edited spline
  compare: null,       // {name, doc}
  section: null,       // {s_start_m, s_end_m} along the current line
  limits: [],          // [{from: [x, y], to: [x, y], left_m, right_m}]
  selected: null,      // index of the selected control point
  busy: 0,
  errors: [],          // every unexpected failure (the browser test fails on any)
  timings: { load_to_line_ms: [], drag_to_lap_ms: [] },
  requests: 0,
};
window.workbench = state;

// ---- requests ------------------------------------------------------------------------------

class ServiceError extends Error {
  constructor(status, error) {
    super(error.message);
    this.status = status;
    this.code = error.code;
    this.field = error.field;
  }
}

async function call(url, body, { signal, raw = false } = {}) {
  state.requests++;
  const init = body === undefined ? { signal } : {
    method: "POST",
    headers: { "content-type": "application/json" },
    body: typeof body === "string" ? body : JSON.stringify(body),
    signal,
  };
  const response = await fetch(url, init);
  if (!response.ok) {
    let error = { code: "http_" + response.status, message: response.statusText, field: null };
    try { error = (await response.json()).error || error; } catch (_) { /* not JSON */ }
    throw new ServiceError(response.status, error);
  }
  return raw ? response : response.json();
}

function showError(e) {
  if (e.name === "AbortError") return;
  const box = $("error");
  box.hidden = false;
  box.querySelector(".field").textContent = e.field || "";
  box.querySelector(".message").textContent = e.message;
  for (const input of document.querySelectorAll("#params input, #params select")) {
    input.classList.toggle("invalid", !!e.field && input.dataset.field === e.field);
  }
  if (!(e instanceof ServiceError)) state.errors.push(String(e && e.stack || e));
  setStatus("error");
}

function clearError() {
  $("error").hidden = true;
  for (const input of document.querySelectorAll("#params .invalid")) input.classList.remove("invalid");
}

function setStatus(text) { $("status").textContent = text; }

// ---- the form, from the API's schema -------------------------------------------------------

function buildForm(schemas) {
  for (const [section, schemaName] of [["vehicle", "Vehicle"], ["options", "Options"]]) {
    const fieldset = $(`${section}-fields`);
    const props = schemas[schemaName].properties;
    for (const [name, prop] of Object.entries(props)) {
      if (NOT_IN_FORM.has(name)) continue;
      const id = `f-${section}-${name}`;
      const wrap = document.createElement("div");
      wrap.className = "field";
      const label = document.createElement("label");
      label.htmlFor = id;
      const unit = prop["x-unit"] ? ` (${prop["x-unit"]})` : "";
      label.textContent = `${name}${unit}`;
      let input;
      if (prop.enum) {
        input = document.createElement("select");
        for (const v of prop.enum) {
          const o = document.createElement("option");
          o.value = v; o.textContent = v;
          input.appendChild(o);
        }
        input.value = prop.default ?? prop.enum[0];
      } else {
        input = document.createElement("input");
        input.type = "number";
        input.step = "any";
        if (prop.default !== undefined) input.value = prop.default;
        else input.placeholder = "auto";
      }
      input.id = id;
      input.dataset.section = section;
      input.dataset.name = name;
      input.dataset.field = `${section}.${name}`;
      input.dataset.type = prop.type || "string";
      input.dataset.default = prop.default ?? "";
      input.title = prop.description || "";
      wrap.append(label, input);
      fieldset.appendChild(wrap);
    }
  }
}

// {vehicle, options} from the form: every filled field, as typed (the service checks them).
function formValues() {
  const out = { vehicle: {}, options: {} };
  for (const input of document.querySelectorAll("#params input, #params select")) {
    const raw = input.value.trim();
    if (raw === "") continue;
    const type = input.dataset.type;
    let value = raw;
    if (type === "number" || type === "integer") {
      value = Number(raw);
      if (!Number.isFinite(value)) value = raw; // let the service name the bad value
    }
    out[input.dataset.section][input.dataset.name] = value;
  }
  return out;
}

// ---- loading and optimizing ----------------------------------------------------------------

function trackBody(pending) {
  // a JSON file's text goes to the service as it is, so its own parser reports any error
  const closed = !$("open-segment").checked;
  if (pending.json !== undefined) {
    return { text: pending.json, closed };
  }
  if (pending.csv !== undefined) return { value: { csv: pending.csv, closed } };
  return { value: { points: pending.points, closed } };
}

function optimizeRequest(extraOptions = {}) {
  const { vehicle, options } = formValues();
  Object.assign(options, extraOptions, { include: OPTIMIZE_INCLUDE });
  const t = trackBody(state.pendingTrack);
  if (t.text !== undefined) {
    // splice the file's JSON in unparsed; `closed` from the checkbox overrides the file's
    const tail = JSON.stringify({ vehicle, options });
    return `{"track":${spliceClosed(t.text, t.closed)},${tail.slice(1)}`;
  }
  return { track: t.value, vehicle, options };
}

function spliceClosed(text, closed) {
  try {
    const parsed = JSON.parse(text);
    if (parsed && typeof parsed === "object" && !Array.isArray(parsed)) {
      if (!("closed" in parsed)) parsed.closed = closed;
      return JSON.stringify(parsed);
    }
  } catch (_) { /* the service reports it */ }
  return text;
}

async function optimize(extraOptions = {}, { started = performance.now(), keepView = true } = {}) {
  if (!state.pendingTrack) return;
  clearError();
  setStatus("optimizing…");
  state.busy++;
  try {
    const body = optimizeRequest(extraOptions);
    state.lastOptimizeRequest = body;
    const doc = await call("/v1/optimize", body);
    state.result = doc;
    state.track = doc.track;
    // from now on send the checked points (a file's text was only for the first answer)
    state.pendingTrack = { points: doc.track.points };
    state.spline = structuredClone(doc.spline);
    state.edited = false;
    state.edit = null;
    state.selected = null;
    drawAll({ fit: !keepView });
    state.timings.load_to_line_ms.push(performance.now() - started);
    setStatus(`optimized: lap ${doc.metrics.lap_time_s.toFixed(3)} s, ${doc.solver.status.replace(/_/g, " ")}`);
    enableControls(true);
    return doc;
  } catch (e) {
    showError(e);
    return null;
  } finally {
    state.busy--;
  }
}

async function loadTrackFile(file) {
  const started = performance.now();
  const text = await file.text();
  const name = file.name || "track";
  state.trackName = name;
  $("track-name").textContent = name;
  const looksJson = /^\s*[{[]/.test(text);
  state.pendingTrack = looksJson ? { json: text } : { csv: text };
  state.compare = null;
  $("compare-name").textContent = "";
  state.limits = [];
  state.section = null;
  renderLimits();
  const doc = await optimize({}, { started, keepView: false });
  if (!doc) {
    // a refused file leaves the previous track (if any) in place
    state.pendingTrack = state.track ? { points: state.track.points } : null;
  }
}

async function loadDemo() {
  const started = performance.now();
  clearError();
  setStatus("loading the demo circuit…");
  try {
    // the built-in demo's checked points, from the service
    const demo = await call("/v1/optimize?include=track");
    state.trackName = "demo circuit";
    $("track-name").textContent = "demo circuit";
    state.pendingTrack = { points: demo.track.points };
    state.compare = null;
    state.limits = [];
    state.section = null;
    renderLimits();
    await optimize({}, { started, keepView: false });
  } catch (e) {
    showError(e);
  }
}

// The current line: the edited spline's evaluation if there are edits, else the optimized.
function currentPath() {
  return state.edited && state.edit ? state.edit.path : state.result && state.result.path;
}

// A stretch given by two points → s along `path` (the nearest stations).
function stretchOn(path, from, to) {
  return {
    s_start_m: path.s_m[stationNear(path, from[0], from[1])],
    s_end_m: path.s_m[stationNear(path, to[0], to[1])],
  };
}

function limitsOn(path) {
  return state.limits.map((l) => ({ ...stretchOn(path, l.from, l.to), left_m: l.left_m, right_m: l.right_m }));
}

async function runFullOptimize() {
  // a whole-lap optimize starts from the centre-line fit: limits are along the reference line
  const extra = {};
  if (state.limits.length && state.result) extra.limits = limitsOn(state.result.reference_path);
  await optimize(extra);
}

async function reoptimizeSection() {
  const section = readSection();
  if (!section || !state.spline) return;
  const base = currentPath();
  const extra = { section, initial_spline: state.spline };
  if (state.limits.length) extra.limits = limitsOn(base);
  const before = state.spline.control_points.map((p) => p.slice());
  const doc = await optimize(extra);
  if (doc) {
    state.lastSection = { section, before, after: doc.spline.control_points };
    state.section = null;
    writeSection(null);
  }
}

// ---- edits: drag → evaluate (debounced, stale requests cancelled) --------------------------

let evalTimer = null;
let evalAbort = null;
let evalSeq = 0;

function scheduleEvaluate(immediate, dragEnded = null) {
  clearTimeout(evalTimer);
  const go = () => evaluateEdit(dragEnded);
  if (immediate) go(); else evalTimer = setTimeout(go, DRAG_DEBOUNCE_MS);
}

async function evaluateEdit(dragEnded) {
  if (evalAbort) evalAbort.abort();
  const abort = new AbortController();
  evalAbort = abort;
  const seq = ++evalSeq;
  const { vehicle, options } = formValues();
  // the track by its hash (a few hundred bytes instead of the points); if the server no
  // longer holds it (unknown_track), once more with the points
  const body = {
    spline: state.spline,
    track: { hash: state.result.track_hash },
    vehicle,
    options: { include: EVALUATE_INCLUDE },
  };
  if (options.step_m !== undefined) body.options.step_m = options.step_m;
  setStatus("evaluating the edit…");
  try {
    let doc;
    try {
      doc = await call("/v1/evaluate", body, { signal: abort.signal });
    } catch (e) {
      if (!(e instanceof ServiceError && e.code === "unknown_track")) throw e;
      body.track = { points: state.track.points, closed: state.track.closed };
      doc = await call("/v1/evaluate", body, { signal: abort.signal });
    }
    state.lastEvaluateRequest = body;
    if (seq !== evalSeq) return;
    state.edit = doc;
    drawAll({});
    if (dragEnded !== null) state.timings.drag_to_lap_ms.push(performance.now() - dragEnded);
    setStatus("edit evaluated");
  } catch (e) {
    if (e.name !== "AbortError") showError(e);
  }
}

function moveControlPoint(i, x, y) {
  state.spline.control_points[i] = [x, y];
  state.edited = true;
  $("reset-edits").disabled = false;
  const h = mapLayers.handles.children[i];
  if (h) { h.setAttribute("cx", x); h.setAttribute("cy", -y); }
  drawControlPolygon();
}

// ---- the map -------------------------------------------------------------------------------

const map = $("map");
const view = { cx: 0, cy: 0, w: 1000 }; // world centre and width shown
state.view = view;
let mapLayers = null;

function mapSetup() {
  clear(map);
  const world = el("g", { id: "world" }, map);
  mapLayers = {
    surface: el("path", { class: "surface" }, world),
    left: el("path", { class: "edge" }, world),
    right: el("path", { class: "edge" }, world),
    limits: el("g", { class: "limits" }, world),
    selection: el("path", { class: "selected-section" }, world),
    centre: el("path", { class: "centre" }, world),
    reference: el("path", { class: "reference" }, world),
    compare: el("path", { class: "compare" }, world),
    line: el("g", { class: "line" }, world),
    edited: el("g", { class: "edited" }, world),
    excursions: el("g", { class: "excursions" }, world),
    start: el("g", { class: "start" }, world),
    polygon: el("path", { class: "polygon" }, world),
    handles: el("g", { class: "handles" }, world),
    hover: el("g", { class: "hover" }, world),
  };
}

function applyView() {
  const W = map.clientWidth || 800, H = map.clientHeight || 500;
  const h = view.w * (H / W);
  map.setAttribute("viewBox", `${view.cx - view.w / 2} ${-view.cy - h / 2} ${view.w} ${h}`);
  const px = view.w / W; // world metres per screen pixel
  map.style.setProperty("--px", px);
  // small handles on a whole-lap view, larger ones once a corner fills the screen
  const r = px > 1 ? 1.8 : 5;
  mapLayers.handles.classList.toggle("far", px > 1);
  for (const c of mapLayers.handles.children) c.setAttribute("r", (c.classList.contains("selected") ? r + 2.5 : r) * px);
  for (const c of mapLayers.hover.children) if (c.tagName === "circle") c.setAttribute("r", 5 * px);
  for (const c of mapLayers.start.querySelectorAll("[data-scale]")) c.setAttribute("transform", c.dataset.base + ` scale(${px})`);
}

function fitView() {
  if (!state.track) return;
  const xs = [], ys = [];
  for (const e of [state.track.left_edge, state.track.right_edge]) for (const p of e) { xs.push(p[0]); ys.push(p[1]); }
  const [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  const [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  const W = map.clientWidth || 800, H = map.clientHeight || 500;
  view.cx = (x0 + x1) / 2;
  view.cy = (y0 + y1) / 2;
  view.w = 1.06 * Math.max(x1 - x0, (y1 - y0) * (W / H));
  applyView();
}

function zoomAt(factor, sx, sy) {
  // keep the world point under screen (sx, sy) fixed
  const W = map.clientWidth || 800, H = map.clientHeight || 500;
  const [wx, wy] = screenToWorld(sx, sy);
  view.w = Math.min(Math.max(view.w / factor, 2), 1e6);
  const h = view.w * (H / W);
  view.cx = wx - (sx / W - 0.5) * view.w;
  view.cy = wy + (sy / H - 0.5) * h;
  applyView();
}

function screenToWorld(sx, sy) {
  const W = map.clientWidth || 800, H = map.clientHeight || 500;
  const h = view.w * (H / W);
  return [view.cx + (sx / W - 0.5) * view.w, view.cy - (sy / H - 0.5) * h];
}

function drawTrack() {
  const t = state.track;
  const L = mapLayers;
  L.left.setAttribute("d", pairsPolyline(t.left_edge, t.closed));
  L.right.setAttribute("d", pairsPolyline(t.right_edge, t.closed));
  // the surface: left edge forward, right edge back
  const ring = t.left_edge.concat(t.right_edge.slice().reverse());
  L.surface.setAttribute("d", t.closed
    ? pairsPolyline(t.left_edge, true) + pairsPolyline(t.right_edge.slice().reverse(), true)
    : pairsPolyline(ring, true));
  L.surface.setAttribute("fill-rule", "evenodd");
  L.centre.setAttribute("d", polyline(t.points.map((p) => p.x_m), t.points.map((p) => p.y_m), t.closed));
}

function drawStart(path) {
  const L = mapLayers.start;
  clear(L);
  if (!path || path.x_m.length < 2) return;
  const [x, y] = [path.x_m[0], -path.y_m[0]];
  const [dx, dy] = [path.x_m[1] - path.x_m[0], -(path.y_m[1] - path.y_m[0])];
  const a = (Math.atan2(dy, dx) * 180) / Math.PI;
  const base = `translate(${x} ${y}) rotate(${a})`;
  // start line across the track and an arrow along the driving direction, in screen pixels
  const g = el("g", { "data-scale": "1", "data-base": base, transform: base }, L);
  g.dataset.base = base;
  el("line", { x1: 0, y1: -16, x2: 0, y2: 16, class: "start-line" }, g);
  el("path", { d: "M6 -5 L22 0 L6 5 Z", class: "direction" }, g);
  el("title", {}, g).textContent = "start line; the arrow points the driving direction";
}

function drawLine(layer, path, vmin, vmax, closed, width) {
  clear(layer);
  for (const seg of speedSegments(path, vmin, vmax, closed)) {
    if (seg.d) el("path", { d: seg.d, stroke: seg.colour, "stroke-width": width, class: "speed" }, layer);
  }
}

function drawExcursions(doc, path) {
  const L = mapLayers.excursions;
  clear(L);
  if (!doc || !doc.track_limit_excursions) return;
  for (const e of doc.track_limit_excursions) {
    const i0 = stationAtS(path, e.s_start_m), i1 = stationAtS(path, e.s_end_m);
    const idx = [];
    if (i0 <= i1) for (let i = i0; i <= i1; i++) idx.push(i);
    else { for (let i = i0; i < path.s_m.length; i++) idx.push(i); for (let i = 0; i <= i1; i++) idx.push(i); }
    if (idx.length === 1) idx.push(Math.min(idx[0] + 1, path.s_m.length - 1));
    const d = polyline(idx.map((i) => path.x_m[i]), idx.map((i) => path.y_m[i]));
    const p = el("path", { d, class: "excursion" }, L);
    el("title", {}, p).textContent = `outside the limits by up to ${(e.max_excess_m * 100).toFixed(1)} cm, s ${e.s_start_m.toFixed(0)}–${e.s_end_m.toFixed(0)} m`;
  }
}

function drawControlPolygon() {
  const cps = state.spline ? state.spline.control_points : [];
  mapLayers.polygon.setAttribute("d", pairsPolyline(cps, state.spline && state.spline.periodic));
}

function drawHandles() {
  const L = mapLayers.handles;
  clear(L);
  if (!state.spline || !$("show-handles").checked) return;
  state.spline.control_points.forEach((p, i) => {
    const c = el("circle", { cx: p[0], cy: -p[1], r: 4, class: "handle", "data-index": i }, L);
    if (i === state.selected) c.classList.add("selected");
    el("title", {}, c).textContent = `control point ${i}`;
  });
  drawControlPolygon();
}

function drawLimits() {
  const L = mapLayers.limits;
  clear(L);
  const ref = state.result && state.result.reference_path;
  if (!ref) return;
  for (const l of state.limits) {
    const st = stretchOn(ref, l.from, l.to);
    const i0 = stationAtS(ref, st.s_start_m), i1 = stationAtS(ref, st.s_end_m);
    const idx = [];
    if (i0 <= i1) for (let i = i0; i <= i1; i++) idx.push(i);
    else { for (let i = i0; i < ref.s_m.length; i++) idx.push(i); for (let i = 0; i <= i1; i++) idx.push(i); }
    for (const off of [l.left_m, l.right_m]) {
      // offsets from the centre line along its left normal (TUM heading: 0 = north)
      const xs = idx.map((i) => ref.x_m[i] - ref.n_m[i] * -Math.cos(ref.psi_rad[i]) + off * -Math.cos(ref.psi_rad[i]));
      const ys = idx.map((i) => ref.y_m[i] - ref.n_m[i] * -Math.sin(ref.psi_rad[i]) + off * -Math.sin(ref.psi_rad[i]));
      el("path", { d: polyline(xs, ys), class: "custom-limit" }, L);
    }
  }
}

function drawLegend(vmin, vmax) {
  const legend = $("legend");
  const stops = [0, 0.25, 0.5, 0.75, 1].map((t) => `${speedColour(t)} ${t * 100}%`).join(",");
  legend.innerHTML = "";
  const bar = document.createElement("div");
  bar.className = "bar";
  bar.style.background = `linear-gradient(to right, ${stops})`;
  const lo = document.createElement("span"); lo.textContent = `${vmin.toFixed(0)} m/s`;
  const hi = document.createElement("span"); hi.textContent = `${vmax.toFixed(0)} m/s`;
  const items = document.createElement("div");
  items.className = "keys";
  items.innerHTML = '<span class="k-edge">track edges</span><span class="k-ref">reference (centre-line fit)</span>' +
    '<span class="k-cmp">compared line</span><span class="k-exc">outside the limits</span><span class="k-start">start, direction</span>';
  const title = document.createElement("strong"); title.textContent = "speed";
  legend.append(title, lo, bar, hi, items);
}

// ---- profiles, hover -----------------------------------------------------------------------

let profileGeom = null;

function profileLines() {
  const lines = [];
  if (state.result) {
    lines.push({ name: "reference", path: state.result.reference_path, colour: "#9a9a9a", cls: "reference", width: 1.2 });
    lines.push({ name: "optimized", path: state.result.path, colour: "#1f5fd6", cls: "optimized", width: 1.6 });
  }
  if (state.edited && state.edit) lines.push({ name: "edited", path: state.edit.path, colour: "#e8590c", cls: "edited", width: 1.6 });
  if (state.compare) lines.push({ name: state.compare.name, path: state.compare.doc.path, colour: "#9c36b5", cls: "compare", width: 1.3 });
  return lines;
}

// The selected section along the current line, on the map.
function drawSelection() {
  const cur = currentPath();
  if (!cur || !state.section) { mapLayers.selection.setAttribute("d", ""); return; }
  const i0 = stationAtS(cur, state.section.s_start_m), i1 = stationAtS(cur, state.section.s_end_m);
  const idx = [];
  for (let i = Math.min(i0, i1); i <= Math.max(i0, i1); i++) idx.push(i);
  mapLayers.selection.setAttribute("d", polyline(idx.map((i) => cur.x_m[i]), idx.map((i) => cur.y_m[i])));
}

function drawProfile() {
  drawSelection();
  const lines = profileLines();
  if (!lines.length) return;
  profileGeom = drawProfiles($("profile"), lines, state.section);
  profileGeom.lines = lines;
}

function showHover(i) {
  // station i of the current line; every other line's station nearest to it in position
  const cur = currentPath();
  if (!cur) return;
  const x = cur.x_m[i], y = cur.y_m[i];
  const rows = [];
  const L = mapLayers.hover;
  clear(L);
  const px = view.w / (map.clientWidth || 800);
  for (const line of profileLines()) {
    const p = line.path;
    const j = p === cur ? i : stationNear(p, x, y);
    rows.push(`<tr class="${line.cls}"><th>${escapeHtml(line.name)}</th><td>${p.s_m[j].toFixed(1)}</td><td>${p.vx_mps[j].toFixed(2)}</td><td>${p.kappa_radpm[j].toFixed(5)}</td><td>${p.ax_mps2[j].toFixed(2)}</td></tr>`);
    el("circle", { cx: p.x_m[j], cy: -p.y_m[j], r: 5 * px, fill: line.colour, class: "hover-dot" }, L);
  }
  $("readout").innerHTML = `<table><thead><tr><th></th><th>s (m)</th><th>v (m/s)</th><th>κ (rad/m)</th><th>a_x (m/s²)</th></tr></thead><tbody>${rows.join("")}</tbody></table>`;
  if (profileGeom) {
    const sx = profileGeom.toX(cur.s_m[i]);
    profileGeom.cursor.setAttribute("x1", sx);
    profileGeom.cursor.setAttribute("x2", sx);
    profileGeom.cursor.setAttribute("visibility", "visible");
  }
}

// ---- tables --------------------------------------------------------------------------------

const METRIC_ROWS = [
  ["lap_time_s", "lap time (s)", 3], ["length_m", "length (m)", 1], ["avg_speed_mps", "avg speed (m/s)", 2],
  ["max_speed_mps", "max speed (m/s)", 2], ["min_speed_mps", "min speed (m/s)", 2],
  ["max_lat_accel_mps2", "max lateral accel (m/s²)", 2], ["max_accel_mps2", "max accel (m/s²)", 2],
  ["max_brake_mps2", "max brake (m/s²)", 2], ["kappa_sq_integral", "∫κ² ds (rad²/m)", 5],
  ["max_abs_kappa_radpm", "max |κ| (rad/m)", 5],
];

function drawTables() {
  const doc = state.result;
  if (!doc) return;
  const cols = [["optimized", doc.metrics], ["reference", doc.reference.metrics]];
  if (state.edited && state.edit) cols.push(["edited", state.edit.metrics]);
  if (state.compare) cols.push([state.compare.name, state.compare.doc.metrics]);
  const body = $("metrics-table").querySelector("tbody");
  const head = `<tr><th>metric</th>${cols.map(([n]) => `<th>${escapeHtml(n)}</th>`).join("")}<th>change</th></tr>`;
  const rows = METRIC_ROWS.map(([k, label, d]) => {
    const a = doc.metrics[k], b = doc.reference.metrics[k];
    const change = b ? `${(((a - b) / Math.abs(b)) * 100).toFixed(1)}%` : "";
    return `<tr data-metric="${k}"><th>${label}</th>${cols.map(([, m]) => `<td>${m[k].toFixed(d)}</td>`).join("")}<td>${change}</td></tr>`;
  });
  body.innerHTML = head + rows.join("");
  const s = doc.solver;
  $("solver-report").textContent = [
    `status        ${s.status}${s.excess_m !== undefined ? ` (excess ${s.excess_m.toFixed(3)} m)` : ""}`,
    `objective     ${s.objective}`,
    `iterations    ${s.iterations} (${s.qp_count} QPs)`,
    `variables     ${s.variables}, ${s.constraints} of ${s.candidate_constraints} limit rows`,
    `∫κ² ds        ${s.objective_history.map((v) => v.toFixed(5)).join(" → ")}`,
    s.lap_time_history_s.length ? `lap time      ${s.lap_time_history_s.map((v) => v.toFixed(3)).join(" → ")} s` : null,
    (s.lap_time_starts || []).length ? `starts        ${s.lap_time_starts.map((t) => `${t.control_points} control points ${t.lap_time_s.toFixed(3)} s (${t.fine_lap_time_s.toFixed(3)} s finer)${t.chosen ? " (chosen)" : ""}`).join(", ")}` : null,
    (s.lap_time_starts_left_out || []).length ? `left out      ${s.lap_time_starts_left_out.map((t) => `${t.control_points} control points (${t.error})`).join(", ")}` : null,
    s.lap_time_refine ? `refine        ${s.lap_time_refine.control_points} control points ${s.lap_time_refine.lap_time_s.toFixed(3)} s${s.lap_time_refine.chosen ? " (answers)" : " (the start's own line answers)"}` : null,
    s.lap_time_refine_left_out ? `refine        left out at ${s.lap_time_refine_left_out.control_points} control points (${s.lap_time_refine_left_out.error}: ${s.lap_time_refine_left_out.message})` : null,
    `track limits  max violation ${doc.max_track_limit_violation_m.toFixed(3)} m, min edge distance ${doc.min_edge_distance_m.toFixed(3)} m`,
    `timings       fit ${doc.timings_ms.fit.toFixed(1)} ms, qp ${doc.timings_ms.qp.toFixed(1)} ms, qss ${doc.timings_ms.qss.toFixed(1)} ms, total ${doc.timings_ms.total.toFixed(1)} ms`,
  ].filter(Boolean).join("\n");
  const lap = $("lap-time");
  lap.textContent = `${doc.metrics.lap_time_s.toFixed(3)} s`;
  lap.dataset.lapTimeS = String(doc.metrics.lap_time_s);
  // the edit summary
  if (state.edited && state.edit) {
    const e = state.edit;
    $("edit-lap-time").textContent = `${e.metrics.lap_time_s.toFixed(3)} s`;
    $("edit-lap-time").dataset.lapTimeS = String(e.metrics.lap_time_s);
    const delta = e.metrics.lap_time_s - doc.metrics.lap_time_s;
    $("edit-delta").textContent = `${delta >= 0 ? "+" : ""}${delta.toFixed(3)} s`;
    const ex = e.track_limit_excursions || [];
    $("edit-limits").textContent = ex.length
      ? `outside at ${ex.length} stretch${ex.length > 1 ? "es" : ""}, up to ${(Math.max(...ex.map((x) => x.max_excess_m)) * 100).toFixed(1)} cm`
      : `inside (min edge distance ${e.min_edge_distance_m.toFixed(2)} m)`;
    $("edit-limits").classList.toggle("bad", ex.length > 0);
  } else {
    for (const id of ["edit-lap-time", "edit-delta", "edit-limits"]) { $(id).textContent = "–"; delete $(id).dataset.lapTimeS; }
    $("edit-limits").classList.remove("bad");
  }
}

function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

// ---- everything ----------------------------------------------------------------------------

function drawAll({ fit = false }) {
  if (!state.result) return;
  if (fit || !mapLayers.left.getAttribute("d")) {
    drawTrack();
    fitView();
  } else {
    drawTrack();
  }
  const doc = state.result;
  const paths = [doc.path];
  if (state.edited && state.edit) paths.push(state.edit.path);
  let vmin = Infinity, vmax = -Infinity;
  for (const p of paths) for (const v of p.vx_mps) { vmin = Math.min(vmin, v); vmax = Math.max(vmax, v); }
  const closed = state.track.closed;
  mapLayers.reference.setAttribute("d", polyline(doc.reference_path.x_m, doc.reference_path.y_m, closed));
  drawLine(mapLayers.line, doc.path, vmin, vmax, closed, 4);
  mapLayers.line.classList.toggle("faded", state.edited && !!state.edit);
  if (state.edited && state.edit) drawLine(mapLayers.edited, state.edit.path, vmin, vmax, closed, 4);
  else clear(mapLayers.edited);
  const cmp = state.compare;
  mapLayers.compare.setAttribute("d", cmp ? polyline(cmp.doc.path.x_m, cmp.doc.path.y_m, true) : "");
  drawExcursions(state.edited && state.edit ? state.edit : doc, currentPath());
  drawStart(doc.path);
  drawLimits();
  drawHandles();
  drawLegend(vmin, vmax);
  drawProfile();
  drawTables();
  applyView();
}

function enableControls(on) {
  for (const id of ["optimize-button", "reoptimize-button", "add-limit", "compare-file",
    "export-json", "export-csv", "export-spline", "export-map-svg", "export-profile-svg"]) {
    $(id).disabled = !on;
  }
}

// ---- section, limits -----------------------------------------------------------------------

function readSection() {
  const a = parseFloat($("section-start").value), b = parseFloat($("section-end").value);
  if (!Number.isFinite(a) || !Number.isFinite(b)) {
    showError(new ServiceError(0, { message: "select a stretch on the profiles, or type where it starts and ends", field: "options.section" }));
    return null;
  }
  return { s_start_m: a, s_end_m: b };
}

function writeSection(sec) {
  $("section-start").value = sec ? sec.s_start_m.toFixed(1) : "";
  $("section-end").value = sec ? sec.s_end_m.toFixed(1) : "";
}

function addLimit() {
  const sec = readSection();
  const path = currentPath();
  if (!sec || !path) return;
  const i0 = stationAtS(path, sec.s_start_m), i1 = stationAtS(path, sec.s_end_m);
  state.limits.push({
    from: [path.x_m[i0], path.y_m[i0]],
    to: [path.x_m[i1], path.y_m[i1]],
    left_m: parseFloat($("limit-left").value),
    right_m: parseFloat($("limit-right").value),
    label: `${sec.s_start_m.toFixed(0)}–${sec.s_end_m.toFixed(0)} m`,
  });
  renderLimits();
  drawLimits();
}

function renderLimits() {
  const list = $("limits-list");
  list.innerHTML = "";
  state.limits.forEach((l, k) => {
    const li = document.createElement("li");
    li.textContent = `${l.label}: [${l.right_m}, ${l.left_m}] m `;
    const b = document.createElement("button");
    b.type = "button";
    b.textContent = "remove";
    b.setAttribute("aria-label", `remove the limit over ${l.label}`);
    b.onclick = () => { state.limits.splice(k, 1); renderLimits(); drawLimits(); };
    li.appendChild(b);
    list.appendChild(li);
  });
}

// ---- compare, export -----------------------------------------------------------------------

async function loadCompare(file) {
  const text = await file.text();
  clearError();
  try {
    const { vehicle, options } = formValues();
    const body = { line: { csv: text }, track: { points: state.track.points, closed: state.track.closed }, vehicle, options: { include: EVALUATE_INCLUDE } };
    if (options.step_m !== undefined) body.options.step_m = options.step_m;
    const doc = await call("/v1/evaluate", body);
    state.compare = { name: file.name || "compared line", doc };
    $("compare-name").textContent = state.compare.name;
    drawAll({});
  } catch (e) {
    showError(e);
  }
}

function download(name, type, data) {
  const url = URL.createObjectURL(new Blob([data], { type }));
  const a = document.createElement("a");
  a.href = url;
  a.download = name;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}

function baseName() {
  return (state.trackName || "track").replace(/\.[a-z]+$/i, "").replace(/[^A-Za-z0-9_-]+/g, "_");
}

// The current line's request (the optimized one, or the edited spline's evaluation).
function currentRequest() {
  if (state.edited && state.lastEvaluateRequest) return ["/v1/evaluate", state.lastEvaluateRequest];
  return ["/v1/optimize", state.lastOptimizeRequest];
}

async function exportAs(kind) {
  try {
    const name = baseName();
    if (kind === "json") {
      download(`${name}-result.json`, "application/json", JSON.stringify(state.edited && state.edit ? state.edit : state.result, null, 1));
    } else if (kind === "spline") {
      download(`${name}-spline.json`, "application/json", JSON.stringify(state.spline, null, 1));
    } else if (kind === "csv") {
      const [url, body] = currentRequest();
      const r = await call(`${url}?format=csv`, body, { raw: true });
      download(`${name}-raceline.csv`, "text/csv", await r.text());
    } else {
      // the service's pictures are of the optimized line (edits export as CSV and JSON)
      const view = kind === "map-svg" ? "map" : "profile";
      const r = await call(`/v1/optimize?format=svg&view=${view}`, state.lastOptimizeRequest, { raw: true });
      download(`${name}-${view}.svg`, "image/svg+xml", await r.text());
    }
  } catch (e) {
    showError(e);
  }
}

// ---- wiring --------------------------------------------------------------------------------

function wire() {
  $("track-file").addEventListener("change", (ev) => { const f = ev.target.files[0]; if (f) loadTrackFile(f); ev.target.value = ""; });
  $("demo-button").addEventListener("click", loadDemo);
  $("optimize-button").addEventListener("click", runFullOptimize);
  $("reoptimize-button").addEventListener("click", reoptimizeSection);
  $("add-limit").addEventListener("click", addLimit);
  $("error-close").addEventListener("click", clearError);
  $("compare-file").addEventListener("change", (ev) => { const f = ev.target.files[0]; if (f) loadCompare(f); ev.target.value = ""; });
  $("fit-button").addEventListener("click", fitView);
  $("zoom-in").addEventListener("click", () => zoomAt(1.5, map.clientWidth / 2, map.clientHeight / 2));
  $("zoom-out").addEventListener("click", () => zoomAt(1 / 1.5, map.clientWidth / 2, map.clientHeight / 2));
  $("show-handles").addEventListener("change", drawHandles);
  $("open-segment").addEventListener("change", () => { if (state.pendingTrack) runFullOptimize(); });
  $("reset-edits").addEventListener("click", () => {
    state.spline = structuredClone(state.result.spline);
    state.edited = false; state.edit = null; $("reset-edits").disabled = true;
    drawAll({});
  });
  for (const kind of ["json", "csv", "spline", "map-svg", "profile-svg"]) {
    $(`export-${kind}`).addEventListener("click", () => exportAs(kind));
  }
  for (const id of ["section-start", "section-end"]) {
    $(id).addEventListener("change", () => {
      const a = parseFloat($("section-start").value), b = parseFloat($("section-end").value);
      state.section = Number.isFinite(a) && Number.isFinite(b) ? { s_start_m: a, s_end_m: b } : null;
      drawProfile();
    });
  }

  // drag and drop of a track file anywhere on the page
  const drop = $("loader");
  for (const t of [document.body]) {
    t.addEventListener("dragover", (ev) => { ev.preventDefault(); drop.classList.add("over"); });
    t.addEventListener("dragleave", () => drop.classList.remove("over"));
    t.addEventListener("drop", (ev) => {
      ev.preventDefault();
      drop.classList.remove("over");
      const f = ev.dataTransfer.files[0];
      if (f) loadTrackFile(f);
    });
  }

  // map: wheel zoom, drag pan or drag a handle, pinch zoom
  map.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const r = map.getBoundingClientRect();
    zoomAt(Math.exp(-ev.deltaY * 0.0015), ev.clientX - r.left, ev.clientY - r.top);
  }, { passive: false });
  const pointers = new Map();
  let drag = null;
  map.addEventListener("pointerdown", (ev) => {
    map.setPointerCapture(ev.pointerId);
    const r = map.getBoundingClientRect();
    pointers.set(ev.pointerId, [ev.clientX - r.left, ev.clientY - r.top]);
    const target = ev.target;
    if (pointers.size === 1 && target.classList && target.classList.contains("handle")) {
      const i = Number(target.dataset.index);
      state.selected = i;
      for (const c of mapLayers.handles.children) c.classList.toggle("selected", c === target);
      drag = { kind: "handle", i };
      applyView();
    } else if (pointers.size === 1 && ev.shiftKey && currentPath()) {
      // Shift+drag along the line selects a section on the map
      const [wx, wy] = screenToWorld(...pointers.get(ev.pointerId));
      drag = { kind: "select", from: stationNear(currentPath(), wx, wy) };
    } else if (pointers.size === 1) {
      drag = { kind: "pan", last: pointers.get(ev.pointerId) };
    } else if (pointers.size === 2) {
      const [a, b] = [...pointers.values()];
      drag = { kind: "pinch", dist: Math.hypot(a[0] - b[0], a[1] - b[1]) };
    }
  });
  map.addEventListener("pointermove", (ev) => {
    const r = map.getBoundingClientRect();
    const p = [ev.clientX - r.left, ev.clientY - r.top];
    if (pointers.has(ev.pointerId)) pointers.set(ev.pointerId, p);
    if (drag && drag.kind === "handle") {
      const [wx, wy] = screenToWorld(p[0], p[1]);
      moveControlPoint(drag.i, wx, wy);
      scheduleEvaluate(false);
    } else if (drag && drag.kind === "select") {
      const cur = currentPath();
      const [wx, wy] = screenToWorld(p[0], p[1]);
      const to = stationNear(cur, wx, wy);
      const [a, b] = [cur.s_m[Math.min(drag.from, to)], cur.s_m[Math.max(drag.from, to)]];
      state.section = { s_start_m: a, s_end_m: b };
      writeSection(state.section);
      drawProfile();
      showHover(to);
    } else if (drag && drag.kind === "pan") {
      const W = map.clientWidth || 800;
      const k = view.w / W;
      view.cx -= (p[0] - drag.last[0]) * k;
      view.cy += (p[1] - drag.last[1]) * k;
      drag.last = p;
      applyView();
    } else if (drag && drag.kind === "pinch" && pointers.size === 2) {
      const [a, b] = [...pointers.values()];
      const dist = Math.hypot(a[0] - b[0], a[1] - b[1]);
      if (drag.dist > 0) zoomAt(dist / drag.dist, (a[0] + b[0]) / 2, (a[1] + b[1]) / 2);
      drag.dist = dist;
    } else if (!drag) {
      const cur = currentPath();
      if (cur) { const [wx, wy] = screenToWorld(p[0], p[1]); showHover(stationNear(cur, wx, wy)); }
    }
  });
  const end = (ev) => {
    pointers.delete(ev.pointerId);
    if (drag && drag.kind === "handle") scheduleEvaluate(true, performance.now());
    if (pointers.size === 0) drag = null;
  };
  map.addEventListener("pointerup", end);
  map.addEventListener("pointercancel", end);

  // map: keyboard
  map.addEventListener("keydown", (ev) => {
    const W = map.clientWidth || 800, H = map.clientHeight || 500;
    const step = view.w * 0.1;
    const n = state.spline ? state.spline.control_points.length : 0;
    if (ev.key === "+" || ev.key === "=") zoomAt(1.25, W / 2, H / 2);
    else if (ev.key === "-") zoomAt(0.8, W / 2, H / 2);
    else if (ev.key === "f") fitView();
    else if ((ev.key === "[" || ev.key === "]") && n) {
      state.selected = state.selected === null ? 0 : (state.selected + (ev.key === "]" ? 1 : n - 1)) % n;
      drawHandles();
      const [x, y] = state.spline.control_points[state.selected];
      view.cx = x; view.cy = y;
      applyView();
    } else if (ev.key.startsWith("Arrow") && ev.shiftKey && state.selected !== null) {
      const [x, y] = state.spline.control_points[state.selected];
      const d = { ArrowLeft: [-NUDGE_M, 0], ArrowRight: [NUDGE_M, 0], ArrowUp: [0, NUDGE_M], ArrowDown: [0, -NUDGE_M] }[ev.key];
      moveControlPoint(state.selected, x + d[0], y + d[1]);
      scheduleEvaluate(false, performance.now());
    } else if (ev.key === "ArrowLeft") { view.cx -= step; applyView(); }
    else if (ev.key === "ArrowRight") { view.cx += step; applyView(); }
    else if (ev.key === "ArrowUp") { view.cy += step; applyView(); }
    else if (ev.key === "ArrowDown") { view.cy -= step; applyView(); }
    else return;
    ev.preventDefault();
  });

  // profiles: hover and range selection
  const profile = $("profile");
  let brush = null;
  const sAt = (ev) => {
    const r = profile.getBoundingClientRect();
    return Math.min(Math.max(profileGeom.toS(ev.clientX - r.left), 0), profileGeom.smax);
  };
  profile.addEventListener("pointerdown", (ev) => {
    if (!profileGeom) return;
    profile.setPointerCapture(ev.pointerId);
    brush = { from: sAt(ev) };
  });
  profile.addEventListener("pointermove", (ev) => {
    if (!profileGeom) return;
    const s = sAt(ev);
    const cur = currentPath();
    if (brush) {
      state.section = { s_start_m: Math.min(brush.from, s), s_end_m: Math.max(brush.from, s) };
      writeSection(state.section);
      drawProfile();
    }
    if (cur) showHover(stationAtS(cur, s));
  });
  profile.addEventListener("pointerup", () => { brush = null; });

  window.addEventListener("resize", () => { if (state.result) { applyView(); drawProfile(); } });
  window.addEventListener("error", (ev) => state.errors.push(String(ev.message)));
  window.addEventListener("unhandledrejection", (ev) => state.errors.push(String(ev.reason)));
}

async function main() {
  mapSetup();
  wire();
  try {
    const doc = await call("/openapi.json");
    state.schema = doc.components.schemas;
    buildForm(state.schema);
    setStatus("ready: load a track or the demo circuit");
  } catch (e) {
    showError(e);
  }
}

main();
