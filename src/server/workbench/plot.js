// Drawing helpers of the workbench: SVG elements, the speed colour scale, the profiles.
// Pure functions of their arguments: no state, no requests.

// the SVG namespace: a name, never fetched
const NS = "http://www.w3.org/2000/svg";

export function el(name, attrs = {}, parent = null) {
  const node = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

export function clear(node) {
  while (node.firstChild) node.removeChild(node.firstChild);
}

// Viridis, five stops: slow is dark blue, fast is yellow.
const STOPS = [
  [68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37],
];

export function speedColour(t) {
  const x = Math.min(1, Math.max(0, t)) * (STOPS.length - 1);
  const i = Math.min(STOPS.length - 2, Math.floor(x));
  const f = x - i;
  const c = STOPS[i].map((a, k) => Math.round(a + (STOPS[i + 1][k] - a) * f));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

// "M x y L x y ..." of world points (y up) in SVG coordinates (y down).
export function polyline(xs, ys, closed = false) {
  const parts = [];
  for (let i = 0; i < xs.length; i++) {
    parts.push(`${i ? "L" : "M"}${xs[i].toFixed(2)} ${(-ys[i]).toFixed(2)}`);
  }
  if (closed && xs.length) parts.push("Z");
  return parts.join("");
}

export function pairsPolyline(pairs, closed = false) {
  return polyline(pairs.map((p) => p[0]), pairs.map((p) => p[1]), closed);
}

// The line's segments binned by speed into `bins` paths: [{d, colour}].
export function speedSegments(path, vmin, vmax, closed, bins = 16) {
  const out = Array.from({ length: bins }, () => []);
  const n = path.x_m.length;
  const span = Math.max(vmax - vmin, 1e-9);
  const last = closed ? n : n - 1;
  for (let i = 0; i < last; i++) {
    const j = (i + 1) % n;
    const v = 0.5 * (path.vx_mps[i] + path.vx_mps[j]);
    const b = Math.min(bins - 1, Math.max(0, Math.floor(((v - vmin) / span) * bins)));
    out[b].push(`M${path.x_m[i].toFixed(2)} ${(-path.y_m[i]).toFixed(2)}L${path.x_m[j].toFixed(2)} ${(-path.y_m[j]).toFixed(2)}`);
  }
  return out.map((segs, b) => ({ d: segs.join(""), colour: speedColour((b + 0.5) / bins) }));
}

// Nice round ticks over [lo, hi].
export function ticks(lo, hi, count = 5) {
  const span = hi - lo;
  if (!(span > 0)) return [lo];
  const raw = span / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + 1e-9; t += step) out.push(+t.toPrecision(12));
  return out;
}

export const PANELS = [
  { key: "vx_mps", label: "speed (m/s)", digits: 1 },
  { key: "kappa_radpm", label: "curvature κ (rad/m)", digits: 4 },
  { key: "ax_mps2", label: "long. accel a_x (m/s²)", digits: 2 },
];

// Draw the stacked profiles of `lines` ([{name, path, colour, width}]) into `svg`; returns the
// geometry needed to map a pointer back to s: {x0, x1, smax, toS(px), toX(s), panels}.
export function drawProfiles(svg, lines, selection) {
  clear(svg);
  const width = svg.clientWidth || 900;
  const height = svg.clientHeight || 330;
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  const left = 70, right = 12, top = 6, gap = 18, bottom = 26;
  const ph = (height - top - bottom - gap * (PANELS.length - 1)) / PANELS.length;
  const smax = Math.max(...lines.map((l) => l.path.s_m[l.path.s_m.length - 1] || 0), 1);
  const toX = (s) => left + (s / smax) * (width - left - right);
  const toS = (px) => ((px - left) / (width - left - right)) * smax;
  const panels = [];
  if (selection) {
    const [a, b] = [selection.s_start_m, selection.s_end_m];
    const spans = a <= b ? [[a, b]] : [[a, smax], [0, b]];
    for (const [p, q] of spans) {
      el("rect", { x: toX(p), y: top, width: Math.max(1, toX(q) - toX(p)), height: height - top - bottom, class: "selection" }, svg);
    }
  }
  PANELS.forEach((panel, k) => {
    const y0 = top + k * (ph + gap);
    let lo = Infinity, hi = -Infinity;
    for (const l of lines) for (const v of l.path[panel.key]) { if (v < lo) lo = v; if (v > hi) hi = v; }
    if (!(hi > lo)) { lo -= 1; hi += 1; }
    const pad = 0.05 * (hi - lo);
    lo -= pad; hi += pad;
    const toY = (v) => y0 + ph - ((v - lo) / (hi - lo)) * ph;
    el("rect", { x: left, y: y0, width: width - left - right, height: ph, class: "panel" }, svg);
    for (const t of ticks(lo, hi, 3)) {
      el("line", { x1: left, x2: width - right, y1: toY(t), y2: toY(t), class: "grid" }, svg);
      el("text", { x: left - 4, y: toY(t) + 4, class: "tick", "text-anchor": "end" }, svg).textContent = String(Number(t.toPrecision(3)));
    }
    el("text", { x: left + 6, y: y0 + 13, class: "panel-label" }, svg).textContent = panel.label;
    for (const l of lines) {
      const pts = [];
      const s = l.path.s_m, v = l.path[panel.key];
      for (let i = 0; i < s.length; i++) pts.push(`${i ? "L" : "M"}${toX(s[i]).toFixed(1)} ${toY(v[i]).toFixed(1)}`);
      el("path", { d: pts.join(""), class: `trace ${l.cls}`, stroke: l.colour, "stroke-width": l.width || 1.4, fill: "none" }, svg);
    }
    panels.push({ y0, ph, toY });
  });
  for (const t of ticks(0, smax, 8)) {
    el("text", { x: toX(t), y: height - 8, class: "tick", "text-anchor": "middle" }, svg).textContent = `${t}`;
  }
  el("text", { x: width - right, y: height - 8, class: "tick", "text-anchor": "end" }, svg).textContent = "s (m)";
  const cursor = el("line", { x1: 0, x2: 0, y1: top, y2: height - bottom, class: "cursor", visibility: "hidden" }, svg);
  return { toS, toX, smax, cursor, panels, top, bottom, height };
}

// The index of the station of `path` nearest s (binary search on s_m).
export function stationAtS(path, s) {
  const a = path.s_m;
  let lo = 0, hi = a.length - 1;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (a[mid] <= s) lo = mid; else hi = mid;
  }
  return Math.abs(a[hi] - s) < Math.abs(a[lo] - s) ? hi : lo;
}

// The index of the station of `path` nearest the point (x, y).
export function stationNear(path, x, y) {
  let best = 0, bestD = Infinity;
  for (let i = 0; i < path.x_m.length; i++) {
    const dx = path.x_m[i] - x, dy = path.y_m[i] - y;
    const d = dx * dx + dy * dy;
    if (d < bestD) { bestD = d; best = i; }
  }
  return best;
}
