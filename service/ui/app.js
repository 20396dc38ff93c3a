// The rpr map page: the map's entries on a canvas, a scan's answers on top, live metrics.
// Plain JS, no build step, nothing fetched from elsewhere. Talks to the API of the service
// that served it, or to the one named by ?api=http://host:port (that one must allow this
// page's origin: RPR_CORS_ORIGINS).
"use strict";

const API = (new URLSearchParams(location.search).get("api") || "").replace(/\/$/, "");
const PALETTE = ["#4cc2ff", "#f58518", "#54a24b", "#e45756", "#b279a2", "#eeca3b", "#72b7b2", "#ff9da6",
  "#9d755d", "#bab0ac"];
const BG = [20, 23, 28];
const FORMAT_OF_EXT = { bin: "kitti", npy: "npy", pcd: "pcd", ply: "ply" };
const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------- state
const map = {
  indexId: null, n: 0, id: new Int32Array(0), x: new Float64Array(0), y: new Float64Array(0),
  yaw: new Float32Array(0), run: new Uint16Array(0), runs: [], hidden: new Set(),
  bbox: null, grid: null,
};
const view = { cx: 0, cy: 0, scale: 1 }; // world centre (m) and CSS pixels per metre
let answer = null; // the last /localize answer
let selected = null; // {index, cloud}
const stats = { draws: 0, lastDrawMs: 0, pointsMs: 0, loadMs: 0 };
// for tests and the console: the state, and drawing now (not at the next frame)
window.rprDash = { map, view, stats, get answer() { return answer; }, drawNow: () => draw(), toScreen: (x, y) => toScreen(x, y) };

const canvas = $("map");
const ctx = canvas.getContext("2d");
let image = null, pixels = null; // the points layer, written pixel by pixel
let runColours = []; // per run: [css colour, packed RGBA]

// ---------------------------------------------------------------- helpers
function api(path, init) { return fetch(API + path, init); }

async function json(path, init) {
  const r = await api(path, init);
  const body = await r.json().catch(() => null);
  if (!r.ok) {
    const e = new Error(body && body.error ? body.error.message : `${r.status} ${r.statusText}`);
    e.code = body && body.error ? body.error.code : String(r.status);
    throw e;
  }
  return body;
}

function esc(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}
const fmt = (v, d = 1) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));

function colourOf(i) {
  if (i < PALETTE.length) return PALETTE[i];
  return `hsl(${(i * 137.508) % 360} 65% 60%)`; // golden-angle hues past the palette
}

function packColour(css) {
  const c = document.createElement("canvas").getContext("2d");
  c.fillStyle = css; c.fillRect(0, 0, 1, 1);
  const [r, g, b] = c.getImageData(0, 0, 1, 1).data;
  return (255 << 24) | (b << 16) | (g << 8) | r; // ImageData bytes are RGBA: little-endian ABGR
}

// ---------------------------------------------------------------- view transform
function toScreen(x, y) {
  return [(x - view.cx) * view.scale + canvas.clientWidth / 2, canvas.clientHeight / 2 - (y - view.cy) * view.scale];
}
function toWorld(sx, sy) {
  return [(sx - canvas.clientWidth / 2) / view.scale + view.cx, (canvas.clientHeight / 2 - sy) / view.scale + view.cy];
}

function fit(xmin, ymin, xmax, ymax, minSpan = 40) {
  const w = Math.max(xmax - xmin, minSpan), h = Math.max(ymax - ymin, minSpan);
  view.cx = (xmin + xmax) / 2; view.cy = (ymin + ymax) / 2;
  view.scale = Math.min(canvas.clientWidth / (w * 1.1), canvas.clientHeight / (h * 1.1));
  redraw();
}
function fitMap() {
  if (map.bbox) fit(map.bbox[0], map.bbox[1], map.bbox[2], map.bbox[3]);
}

function zoomAt(sx, sy, factor) {
  const [wx, wy] = toWorld(sx, sy);
  view.scale = Math.min(Math.max(view.scale * factor, 1e-4), 2000);
  // keep the world point under the cursor where it was
  view.cx = wx - (sx - canvas.clientWidth / 2) / view.scale;
  view.cy = wy + (canvas.clientHeight / 2 - sy) / view.scale;
  redraw();
}

// ---------------------------------------------------------------- drawing
let pending = false;
function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; draw(); });
}

function resize() {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w; canvas.height = h;
    image = ctx.createImageData(w, h);
    pixels = new Uint32Array(image.data.buffer);
  }
}

function drawPoints() {
  // Every entry as a few pixels written straight into an ImageData: 100k entries cost a few
  // milliseconds, where one canvas path call each would cost tens.
  const W = canvas.width, H = canvas.height, dpr = W / canvas.clientWidth;
  pixels.fill((255 << 24) | (BG[2] << 16) | (BG[1] << 8) | BG[0]);
  const s = view.scale * dpr, ox = W / 2 - view.cx * s, oy = H / 2 + view.cy * s;
  const r = Math.round(Math.min(Math.max(view.scale * 1.5, 1), 3) * dpr * 0.75); // dot radius, px
  const packed = runColours.map((c) => c[1]);
  const { x, y, run, n } = map;
  let visible = 0;
  for (let i = 0; i < n; i++) {
    if (map.hidden.size && map.hidden.has(run[i])) continue;
    const px = (x[i] * s + ox) | 0, py = (oy - y[i] * s) | 0;
    if (px < r || py < r || px >= W - r || py >= H - r) continue;
    visible++;
    const c = packed[run[i]];
    for (let dy = -r; dy <= r; dy++) {
      const row = (py + dy) * W + px;
      for (let dx = -r; dx <= r; dx++) pixels[row + dx] = c;
    }
  }
  ctx.putImageData(image, 0, 0);
  return visible;
}

function drawHeadings(visible) {
  // Close up, each entry shows its heading: a tick 8 m long, drawn to scale.
  if (visible > 4000 || view.scale < 0.6) return;
  const [x0, y1] = toWorld(0, 0), [x1, y0] = toWorld(canvas.clientWidth, canvas.clientHeight);
  ctx.lineWidth = 1;
  for (let k = 0; k < runColours.length; k++) {
    if (map.hidden.has(k)) continue;
    ctx.strokeStyle = runColours[k][0];
    ctx.beginPath();
    for (let i = 0; i < map.n; i++) {
      if (map.run[i] !== k || Number.isNaN(map.yaw[i])) continue;
      const x = map.x[i], y = map.y[i];
      if (x < x0 || x > x1 || y < y0 || y > y1) continue;
      const [sx, sy] = toScreen(x, y);
      ctx.moveTo(sx, sy);
      ctx.lineTo(sx + Math.cos(map.yaw[i]) * 8 * view.scale, sy - Math.sin(map.yaw[i]) * 8 * view.scale);
    }
    ctx.stroke();
  }
}

function drawScaleBar() {
  const target = 120 / view.scale; // metres in ~120 px
  const p = 10 ** Math.floor(Math.log10(target));
  const len = [1, 2, 5, 10].map((m) => m * p).filter((m) => m <= target).pop() || p;
  const px = len * view.scale, x = 14, y = canvas.clientHeight - 16;
  ctx.strokeStyle = "#dfe3ea"; ctx.fillStyle = "#dfe3ea"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(x, y - 5); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 5); ctx.stroke();
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillText(len >= 1000 ? `${len / 1000} km` : `${len} m`, x + 4, y - 6);
}

function drawArrow(x, y, yaw, colour, size) {
  const [sx, sy] = toScreen(x, y);
  const c = Math.cos(yaw), s = -Math.sin(yaw); // screen y points down
  ctx.fillStyle = colour; ctx.strokeStyle = "#000"; ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.moveTo(sx + c * size, sy + s * size);
  ctx.lineTo(sx - c * size * 0.6 - s * size * 0.55, sy - s * size * 0.6 + c * size * 0.55);
  ctx.lineTo(sx - c * size * 0.3, sy - s * size * 0.3);
  ctx.lineTo(sx - c * size * 0.6 + s * size * 0.55, sy - s * size * 0.6 - c * size * 0.55);
  ctx.closePath(); ctx.fill(); ctx.stroke();
}

function drawOverlays() {
  ctx.setTransform(canvas.width / canvas.clientWidth, 0, 0, canvas.height / canvas.clientHeight, 0, 0);
  if (selected && selected.cloud) {
    ctx.fillStyle = "rgba(236,239,244,.8)";
    const pts = selected.cloud.points;
    for (let i = 0; i < pts.length; i++) {
      const [sx, sy] = toScreen(pts[i][0], pts[i][1]);
      ctx.fillRect(sx - 1, sy - 1, 2, 2);
    }
  }
  if (selected) {
    const [sx, sy] = toScreen(map.x[selected.index], map.y[selected.index]);
    ctx.strokeStyle = "#fff"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(sx, sy, 9, 0, 2 * Math.PI); ctx.stroke();
  }
  if (answer) {
    ctx.font = "bold 11px system-ui, sans-serif"; ctx.textBaseline = "middle";
    for (let i = answer.matches.length - 1; i >= 0; i--) { // the best one on top
      const m = answer.matches[i];
      const [sx, sy] = toScreen(m.position.x, m.position.y);
      const best = m.id === answer.answer.submap_id;
      ctx.lineWidth = best ? 3 : 1.5;
      ctx.strokeStyle = best ? "#ffffff" : "rgba(255,255,255,.75)";
      ctx.fillStyle = best ? "rgba(76,194,255,.35)" : "rgba(255,255,255,.12)";
      ctx.beginPath(); ctx.arc(sx, sy, best ? 13 : 9, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
      ctx.fillStyle = "#fff";
      ctx.fillText(String(m.rank), sx + (best ? 16 : 12), sy);
    }
    const pose = poseOf(answer);
    if (pose) drawArrow(pose.x, pose.y, pose.yaw, "#3ecf8e", 14);
  }
  drawScaleBar();
  ctx.setTransform(1, 0, 0, 1, 0, 0);
}

function draw() {
  if (!image) resize();
  const t0 = performance.now();
  const visible = drawPoints();
  const t1 = performance.now();
  ctx.setTransform(canvas.width / canvas.clientWidth, 0, 0, canvas.height / canvas.clientHeight, 0, 0);
  drawHeadings(visible);
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  drawOverlays();
  stats.pointsMs = t1 - t0;
  stats.lastDrawMs = performance.now() - t0;
  stats.draws++;
  $("draw-info").textContent = `${visible.toLocaleString()} of ${map.n.toLocaleString()} entries · ${stats.lastDrawMs.toFixed(1)} ms`;
}

// ---------------------------------------------------------------- nearest entry (hover, click)
function buildGrid() {
  // A uniform grid of ~4 entries a cell, as counting-sorted index lists.
  if (!map.n) { map.grid = null; return; }
  const [x0, y0, x1, y1] = map.bbox;
  const cell = Math.max(Math.sqrt(((x1 - x0) * (y1 - y0) || 1) / map.n) * 2, 0.5);
  const nx = Math.floor((x1 - x0) / cell) + 1, ny = Math.floor((y1 - y0) / cell) + 1;
  const cellOf = new Int32Array(map.n), start = new Int32Array(nx * ny + 1);
  for (let i = 0; i < map.n; i++) {
    const c = Math.floor((map.y[i] - y0) / cell) * nx + Math.floor((map.x[i] - x0) / cell);
    cellOf[i] = c; start[c + 1]++;
  }
  for (let c = 0; c < nx * ny; c++) start[c + 1] += start[c];
  const fill = start.slice(0, nx * ny), order = new Int32Array(map.n);
  for (let i = 0; i < map.n; i++) order[fill[cellOf[i]]++] = i;
  map.grid = { x0, y0, cell, nx, ny, start, order };
}

function nearest(wx, wy, radius) {
  const g = map.grid;
  if (!g) return -1;
  let best = -1, bestD = radius * radius;
  const cx0 = Math.max(0, Math.floor((wx - radius - g.x0) / g.cell)), cx1 = Math.min(g.nx - 1, Math.floor((wx + radius - g.x0) / g.cell));
  const cy0 = Math.max(0, Math.floor((wy - radius - g.y0) / g.cell)), cy1 = Math.min(g.ny - 1, Math.floor((wy + radius - g.y0) / g.cell));
  for (let cy = cy0; cy <= cy1; cy++) {
    for (let cx = cx0; cx <= cx1; cx++) {
      const c = cy * g.nx + cx;
      for (let k = g.start[c]; k < g.start[c + 1]; k++) {
        const i = g.order[k];
        if (map.hidden.has(map.run[i])) continue;
        const d = (map.x[i] - wx) ** 2 + (map.y[i] - wy) ** 2;
        if (d < bestD) { bestD = d; best = i; }
      }
    }
  }
  return best;
}

// ---------------------------------------------------------------- loading the map
async function loadMap() {
  const t0 = performance.now();
  const info = await json("/index");
  const count = info.count;
  $("index-summary").textContent = `${count.toLocaleString()} entries · ${info.kind} · index ${info.index_id.slice(0, 12)}`;
  const id = new Int32Array(count), x = new Float64Array(count), y = new Float64Array(count);
  const yaw = new Float32Array(count), run = new Uint16Array(count);
  let n = 0, cursor = null, runs = [];
  do {
    const q = new URLSearchParams({ format: "columns", limit: "100000" });
    if (cursor) q.set("cursor", cursor);
    const page = await json(`/submaps?${q}`);
    runs = page.runs;
    for (let i = 0; i < page.id.length && n < count; i++, n++) {
      id[n] = page.id[i]; x[n] = page.x[i]; y[n] = page.y[i];
      yaw[n] = page.yaw[i] === null ? NaN : page.yaw[i]; run[n] = page.run[i];
    }
    cursor = page.next_cursor;
    $("draw-info").textContent = `loading ${n.toLocaleString()} / ${count.toLocaleString()}`;
  } while (cursor);
  Object.assign(map, { n, id, x, y, yaw, run, runs, indexId: info.index_id });
  if (n) {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    for (let i = 0; i < n; i++) {
      x0 = Math.min(x0, x[i]); x1 = Math.max(x1, x[i]); y0 = Math.min(y0, y[i]); y1 = Math.max(y1, y[i]);
    }
    map.bbox = [x0, y0, x1, y1];
  }
  runColours = runs.map((_, i) => [colourOf(i), packColour(colourOf(i))]);
  buildGrid();
  stats.loadMs = performance.now() - t0;
  legend();
  resize();
  fitMap();
  canvas.dataset.state = "ready";
  canvas.dataset.entries = String(n);
}

function legend() {
  const counts = new Array(map.runs.length).fill(0);
  for (let i = 0; i < map.n; i++) counts[map.run[i]]++;
  $("legend").innerHTML = map.runs.map((name, i) =>
    `<li data-run="${i}" class="${map.hidden.has(i) ? "off" : ""}"><span class="dot" style="background:${runColours[i][0]}"></span>` +
    `${esc(name)} <span class="muted">${counts[i].toLocaleString()}</span></li>`).join("");
}

$("legend").addEventListener("click", (ev) => {
  const li = ev.target.closest("li");
  if (!li) return;
  const k = Number(li.dataset.run);
  if (map.hidden.has(k)) map.hidden.delete(k); else map.hidden.add(k);
  legend(); redraw();
});

// ---------------------------------------------------------------- localising a scan
function poseOf(res) {
  // The verified pose, where the answer has one, as {x, y, z, yaw}; accepts a pose with a
  // position and orientation, or a 4x4 matrix.
  const p = res.answer && res.answer.pose !== undefined ? res.answer.pose : res.pose;
  if (!p) return null;
  if (p.position) {
    let yaw = p.orientation && p.orientation.yaw;
    if ((yaw === null || yaw === undefined) && p.matrix) yaw = Math.atan2(p.matrix[1][0], p.matrix[0][0]);
    return { x: p.position.x, y: p.position.y, z: p.position.z, yaw: yaw || 0 };
  }
  const m = p.matrix || p;
  if (Array.isArray(m) && m.length === 4 && Array.isArray(m[0])) {
    return { x: m[0][3], y: m[1][3], z: m[2][3], yaw: Math.atan2(m[1][0], m[0][0]) };
  }
  return null;
}

function field(res, name) {
  if (res.answer && res.answer[name] !== undefined) return res.answer[name];
  return res[name];
}

function formatFor(file) {
  const chosen = $("scan-format").value;
  if (chosen !== "auto") return chosen;
  const ext = (file.name.split(".").pop() || "").toLowerCase();
  return FORMAT_OF_EXT[ext] || null;
}

async function localize(file) {
  const box = $("result");
  const format = formatFor(file);
  if (!format) {
    box.dataset.state = "error";
    box.dataset.file = file.name;
    box.innerHTML = `<p><span class="badge error">error</span> ${esc(file.name)}: cannot tell its format from the extension; choose one above</p>`;
    return;
  }
  const k = Math.min(Math.max(parseInt($("top-k").value, 10) || 5, 1), 100);
  box.dataset.state = "sending";
  box.dataset.file = file.name;
  box.innerHTML = `<p class="muted">localising ${esc(file.name)} (${format}, ${(file.size / 1024).toFixed(0)} KB)…</p>`;
  try {
    const res = await json(`/localize?format=${encodeURIComponent(format)}&top_k=${k}`, {
      method: "POST", body: file, headers: { "content-type": "application/octet-stream" },
    });
    answer = res;
    showAnswer(res, file.name);
    if (res.index_id !== map.indexId) { // an admin reload swapped the index since the page loaded
      box.insertAdjacentHTML("afterbegin", `<p class="badge ambiguous">the service now serves index ${esc(res.index_id.slice(0, 12))}: reload the page to see its map</p>`);
    }
    box.dataset.state = "done";
    focusAnswer(res);
  } catch (e) {
    box.dataset.state = "error";
    box.innerHTML = `<p><span class="badge error">${esc(e.code || "error")}</span> ${esc(e.message)}</p>`;
  }
}

function showAnswer(res, name) {
  const status = field(res, "status") || "unverified";
  const conf = field(res, "confidence"), fitness = field(res, "fitness"), inliers = field(res, "inliers");
  const pose = poseOf(res);
  const best = res.matches[0];
  const slot = new Map(map.runs.map((r, i) => [r, i]));
  const t = res.timings_ms;
  const stages = [["parse", "#72b7b2"], ["preprocess", "#54a24b"], ["queue", "#bab0ac"], ["encode", "#4cc2ff"],
    ["search", "#eeca3b"], ["verify", "#b279a2"]].filter(([k]) => t[k] !== undefined);
  const sum = stages.reduce((a, [k]) => a + t[k], 0) || 1;
  const rows = res.matches.map((m) => {
    const k = slot.get(m.run);
    const dot = k === undefined ? "" : `<span class="dot" style="background:${runColours[k][0]}"></span>`;
    const dist = Math.hypot(m.position.x - best.position.x, m.position.y - best.position.y);
    const check = m.check ? ` title="inliers ${m.check.inliers}, fitness ${fmt(m.check.fitness, 2)}, confidence ${fmt(m.check.confidence, 2)}"` : "";
    return `<tr data-id="${m.id}"${check}><td>${m.rank}</td><td>${m.id}</td><td>${dot}${esc(m.run)}</td>` +
      `<td>${fmt(m.score, 3)}</td><td>${fmt(dist, 0)}</td></tr>`;
  }).join("");
  $("result").innerHTML = `
    <p><span class="badge ${esc(status)}" id="status-badge">${esc(status)}</span>
       ${conf !== null && conf !== undefined ? `confidence <b>${fmt(conf * 100, 0)}%</b>` : ""}
       <span class="muted small">${esc(name)} · ${res.points.toLocaleString()} points</span></p>
    <dl class="kv">
      <dt>best</dt><dd>entry ${res.answer.submap_id} · score ${fmt(res.answer.score, 3)} · (${fmt(res.answer.position.x)}, ${fmt(res.answer.position.y)})</dd>
      ${pose ? `<dt>pose</dt><dd id="pose">x ${fmt(pose.x, 2)} · y ${fmt(pose.y, 2)} · z ${fmt(pose.z, 2)} · yaw ${fmt(pose.yaw * 180 / Math.PI, 1)}°</dd>` : ""}
      ${fitness !== null && fitness !== undefined ? `<dt>fitness</dt><dd>${fmt(fitness, 3)}</dd>` : ""}
      ${inliers !== null && inliers !== undefined ? `<dt>inliers</dt><dd>${inliers}</dd>` : ""}
    </dl>
    <table id="matches"><thead><tr><th>#</th><th>entry</th><th>run</th><th>score</th><th>m from best</th></tr></thead>
    <tbody>${rows}</tbody></table>
    <div class="timings" title="time per stage">${stages.map(([k, c]) =>
      `<span style="width:${(100 * t[k] / sum).toFixed(2)}%;background:${c}" title="${k} ${fmt(t[k])} ms"></span>`).join("")}</div>
    <p class="small muted" id="timings">${stages.map(([k]) => `${k} ${fmt(t[k])}`).join(" · ")} · <b>total ${fmt(t.total)} ms</b></p>`;
}

function focusAnswer(res) {
  const xs = res.matches.map((m) => m.position.x), ys = res.matches.map((m) => m.position.y);
  const pose = poseOf(res);
  if (pose) { xs.push(pose.x); ys.push(pose.y); }
  fit(Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys), 150);
}

$("result").addEventListener("click", (ev) => {
  const tr = ev.target.closest("tr[data-id]");
  if (tr) select(Number(tr.dataset.id), true);
});

// ---------------------------------------------------------------- one entry
function indexOfId(id) {
  // ids ascend (the listing is in id order): binary search
  let lo = 0, hi = map.n - 1;
  while (lo <= hi) {
    const mid = (lo + hi) >> 1;
    if (map.id[mid] === id) return mid;
    if (map.id[mid] < id) lo = mid + 1; else hi = mid - 1;
  }
  return -1;
}

async function select(id, centre) {
  const i = indexOfId(id);
  if (i < 0) return;
  selected = { index: i, cloud: null };
  if (centre) { view.cx = map.x[i]; view.cy = map.y[i]; view.scale = Math.max(view.scale, 4); }
  redraw();
  $("entry-panel").hidden = false;
  $("entry-id").textContent = `#${id}`;
  $("entry-cloud").textContent = "loading its points…";
  try {
    const s = await json(`/submaps/${id}`);
    $("entry-fields").innerHTML = [["run", s.run], ["timestamp", s.timestamp], ["x, y, z", `${fmt(s.position.x, 2)}, ${fmt(s.position.y, 2)}, ${fmt(s.position.z, 2)}`],
      ["yaw", s.orientation.yaw === null ? "–" : `${fmt(s.orientation.yaw * 180 / Math.PI, 1)}°`], ["source", s.source]]
      .map(([k, v]) => `<dt>${k}</dt><dd>${esc(v)}</dd>`).join("");
  } catch (e) {
    $("entry-fields").innerHTML = `<dt>error</dt><dd>${esc(e.message)}</dd>`;
  }
  try {
    const cloud = await json(`/submaps/${id}/cloud?frame=map&max_points=3000`);
    if (selected && selected.index === i) {
      selected.cloud = cloud;
      $("entry-cloud").textContent = `${cloud.points.length.toLocaleString()} of ${cloud.stored_points.toLocaleString()} stored points drawn` +
        (cloud.metric ? "" : " (benchmark form: nominal scale)");
      redraw();
    }
  } catch (e) {
    $("entry-cloud").textContent = e.message;
  }
}

// ---------------------------------------------------------------- live metrics
const history = [];
async function pollLive() {
  if (document.hidden) return;
  try {
    const s = await json("/metrics/summary?window_s=10");
    const l = s.localize;
    $("live-rps").textContent = fmt(l.per_s, l.per_s < 1 ? 2 : 1);
    $("live-p50").textContent = fmt(l.latency_ms.p50, 0);
    $("live-p90").textContent = fmt(l.latency_ms.p90, 0);
    $("live-p99").textContent = fmt(l.latency_ms.p99, 0);
    $("live-window").textContent = `last ${fmt(s.window_s, 0)} s`;
    $("live-extra").textContent = `all routes ${fmt(s.requests.per_s, 1)} req/s · errors ${fmt(l.errors_per_s, 2)}/s · ` +
      `encode p50 ${fmt(s.encode_ms.p50, 0)} ms · queue ${fmt(s.queue_depth, 0)} · encoders busy ${fmt(s.encoders_busy, 0)}`;
    history.push(l.per_s);
    if (history.length > 90) history.shift();
    spark();
  } catch (e) {
    $("live-extra").textContent = `metrics unavailable: ${e.message}`;
  }
}

function spark() {
  const c = $("spark"), g = c.getContext("2d"), dpr = window.devicePixelRatio || 1;
  c.width = c.clientWidth * dpr; c.height = c.clientHeight * dpr;
  g.scale(dpr, dpr);
  const w = c.clientWidth, h = c.clientHeight, top = Math.max(1, ...history);
  g.strokeStyle = "#4cc2ff"; g.lineWidth = 1.5; g.beginPath();
  history.forEach((v, i) => {
    const x = w - (history.length - 1 - i) * (w / 89), y = h - 2 - (v / top) * (h - 6);
    if (i) g.lineTo(x, y); else g.moveTo(x, y);
  });
  g.stroke();
  g.fillStyle = "#8b94a3"; g.font = "10px system-ui"; g.fillText(`${fmt(top, 1)}/s`, 2, 10);
}

// ---------------------------------------------------------------- input
let drag = null;
canvas.addEventListener("pointerdown", (ev) => {
  drag = { x: ev.clientX, y: ev.clientY, cx: view.cx, cy: view.cy, moved: false };
  canvas.setPointerCapture(ev.pointerId);
  canvas.classList.add("dragging");
});
canvas.addEventListener("pointermove", (ev) => {
  const rect = canvas.getBoundingClientRect();
  const sx = ev.clientX - rect.left, sy = ev.clientY - rect.top;
  if (drag) {
    const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
    if (Math.abs(dx) + Math.abs(dy) > 3) drag.moved = true;
    view.cx = drag.cx - dx / view.scale; view.cy = drag.cy + dy / view.scale;
    redraw();
  }
  const [wx, wy] = toWorld(sx, sy);
  $("cursor-xy").textContent = `(${fmt(wx)}, ${fmt(wy)}) m ·`;
  const i = drag ? -1 : nearest(wx, wy, 8 / view.scale);
  const tip = $("tooltip");
  if (i < 0) { tip.hidden = true; return; }
  tip.hidden = false;
  tip.style.left = `${sx + 12}px`; tip.style.top = `${sy + 12}px`;
  tip.innerHTML = `entry <b>${map.id[i]}</b> · ${esc(map.runs[map.run[i]])}<br>(${fmt(map.x[i])}, ${fmt(map.y[i])})`;
});
canvas.addEventListener("pointerup", (ev) => {
  canvas.classList.remove("dragging");
  const wasClick = drag && !drag.moved;
  drag = null;
  if (!wasClick) return;
  const rect = canvas.getBoundingClientRect();
  const [wx, wy] = toWorld(ev.clientX - rect.left, ev.clientY - rect.top);
  const i = nearest(wx, wy, 8 / view.scale);
  if (i >= 0) select(map.id[i], false);
});
canvas.addEventListener("pointerleave", () => { $("tooltip").hidden = true; });
canvas.addEventListener("wheel", (ev) => {
  ev.preventDefault();
  const rect = canvas.getBoundingClientRect();
  zoomAt(ev.clientX - rect.left, ev.clientY - rect.top, Math.exp(-ev.deltaY * 0.0015));
}, { passive: false });
canvas.addEventListener("dblclick", (ev) => {
  const rect = canvas.getBoundingClientRect();
  zoomAt(ev.clientX - rect.left, ev.clientY - rect.top, 2);
});
$("zoom-in").onclick = () => zoomAt(canvas.clientWidth / 2, canvas.clientHeight / 2, 1.6);
$("zoom-out").onclick = () => zoomAt(canvas.clientWidth / 2, canvas.clientHeight / 2, 1 / 1.6);
$("zoom-fit").onclick = fitMap;
document.addEventListener("keydown", (ev) => {
  if (ev.target.closest("input, select")) return;
  if (ev.key === "+" || ev.key === "=") $("zoom-in").click();
  else if (ev.key === "-") $("zoom-out").click();
  else if (ev.key === "f" || ev.key === "F") fitMap();
});
window.addEventListener("resize", () => { resize(); redraw(); });

const drop = $("drop");
["dragenter", "dragover"].forEach((t) => drop.addEventListener(t, (ev) => { ev.preventDefault(); drop.classList.add("over"); }));
["dragleave", "drop"].forEach((t) => drop.addEventListener(t, () => drop.classList.remove("over")));
drop.addEventListener("drop", (ev) => {
  ev.preventDefault();
  if (ev.dataTransfer.files.length) localize(ev.dataTransfer.files[0]);
});
$("scan-file").addEventListener("change", (ev) => {
  if (ev.target.files.length) localize(ev.target.files[0]);
  ev.target.value = ""; // choosing the same file again sends it again
});

// ---------------------------------------------------------------- start
function start() {
  loadMap().catch((e) => { // e.g. 503 while the service is still loading: try again shortly
    canvas.dataset.state = "error";
    $("index-summary").textContent = `cannot load the map: ${e.message} (trying again)`;
    setTimeout(start, 3000);
  });
}
start();
pollLive();
setInterval(pollLive, 2000);
