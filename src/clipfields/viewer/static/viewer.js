// clipfields web viewer: the run's coloured point cloud (three.js + OrbitControls); a query
// colours every point by its score, marks the best point, outlines the best object's 3D box and
// marks the look-at goal; a query the memory says is not in the scene is shown as "not found"
// (no goal is planned for it). On open the camera frames the scene's bounding box; a panel lists
// the scene's objects (GET /viewer/objects: label, point count, the capture it was last seen in)
// and marks what the latest update changed (moved, new, gone: a gone one at its last place);
// clicking one outlines it and frames it ("scene" frames the whole scene again).
//
// State for tests and scripts: window.clipfieldsViewer (status, pointCount, scoredCount, query,
// best, found, object, goal, scoreRange, error, objects (the listed rows, in list order),
// update, selected, project(xyz) -> normalised device coordinates [x, y, z]) and body data
// attributes data-status / data-points / data-scored / data-found / data-objects /
// data-selected. Token: #token=... in the URL fragment (sent as a bearer header, never as a
// URL).
import * as THREE from "./three.bundle.min.js";

const BASE = new URL("..", location.href); // the server's root, wherever the page is mounted
const params = new URLSearchParams(location.hash.slice(1));
const token = params.get("token");
const authHeaders = token ? { Authorization: `Bearer ${token}` } : {};

// A perceptually ordered rainbow ("turbo"-like): low scores blue, high scores red.
const STOPS = [
  [0.0, [48, 18, 59]], [0.125, [70, 107, 227]], [0.25, [41, 187, 236]],
  [0.375, [49, 242, 153]], [0.5, [163, 253, 61]], [0.625, [237, 208, 58]],
  [0.75, [251, 128, 34]], [0.875, [208, 47, 5]], [1.0, [122, 4, 3]],
];

function colormap(t) {
  if (!Number.isFinite(t)) return [110, 110, 110];
  t = Math.min(1, Math.max(0, t));
  for (let i = 1; i < STOPS.length; i++) {
    const [t1, c1] = STOPS[i];
    if (t <= t1) {
      const [t0, c0] = STOPS[i - 1];
      const a = (t - t0) / (t1 - t0);
      return c0.map((v, k) => Math.round(v + a * (c1[k] - v)));
    }
  }
  return STOPS[STOPS.length - 1][1];
}

const state = {
  status: "loading", pointCount: 0, scoredCount: 0, query: null, mode: null,
  best: null, found: null, object: null, goal: null, scoreRange: null, error: null,
  stops: STOPS, colormap, objects: [], update: null, selected: null,
};
window.clipfieldsViewer = state;

const $ = (id) => document.getElementById(id);
function setStatus(s) { state.status = s; document.body.dataset.status = s; }
function message(text, isError = false) {
  $("message").textContent = text;
  $("message").className = isError ? "error" : "";
  if (isError) state.error = text;
}

async function api(path, body, binary = false) {
  const init = { headers: { ...authHeaders } };
  if (body !== undefined) {
    init.method = "POST";
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const r = await fetch(new URL(path, BASE), init);
  if (!r.ok) {
    let detail = `${r.status} ${r.statusText}`;
    try {
      const j = await r.json();
      if (j.detail) detail = typeof j.detail === "string" ? j.detail : JSON.stringify(j.detail);
    } catch (e) { /* not JSON */ }
    throw new Error(`${path}: ${detail}`);
  }
  return binary ? r.arrayBuffer() : r.json();
}

function readHeader(buf, magic) {
  const dv = new DataView(buf);
  const m = String.fromCharCode(dv.getUint8(0), dv.getUint8(1), dv.getUint8(2), dv.getUint8(3));
  if (m !== magic || dv.getUint32(4, true) !== 1) throw new Error(`bad ${magic} payload`);
  return dv.getUint32(8, true);
}

// ---- three.js scene
const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
// Colours are sent as sRGB bytes and drawn as they are (no linear->sRGB conversion), so the
// screen shows exactly the scene's colours and the colormap's.
renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
renderer.setSize(window.innerWidth, window.innerHeight);
$("view").appendChild(renderer.domElement);
const scene = new THREE.Scene();
// sRGB bytes -> a colour drawn exactly as given (the renderer does no colour conversion).
const rgb = (r, g, b) => new THREE.Color().setRGB(r / 255, g / 255, b / 255, THREE.LinearSRGBColorSpace);
scene.background = rgb(30, 30, 30);
const camera = new THREE.PerspectiveCamera(55, window.innerWidth / window.innerHeight, 0.01, 1000);
const controls = new THREE.OrbitControls(camera, renderer.domElement);

// Draw on demand (camera moved, colours or markers changed), not every frame: a software
// WebGL renderer or a laptop on battery should not spin a core on a still picture.
let frameQueued = false;
function requestRender() {
  if (frameQueued) return;
  frameQueued = true;
  requestAnimationFrame(() => {
    frameQueued = false;
    renderer.render(scene, camera);
    state.frames = (state.frames || 0) + 1;
  });
}
controls.addEventListener("change", requestRender);
// Resolves once the frame queued now has been drawn (status changes wait for it, so a
// screenshot taken on "ready"/"scored" shows what the status says).
const drawn = () => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)));

let cloud = null, rgbColors = null, heatColors = null, diag = 1;
let sceneBox = null; // the cloud's bounding box
let viewBox = null, viewMargin = 1.05; // what the camera frames now: the scene or an object
const markers = new THREE.Group(); // the query's answer
const highlight = new THREE.Group(); // the object selected in the list
scene.add(markers, highlight);

let sceneUp = null; // the server's estimate of the world's up vector (/info "up"), if any

// Frame `box` (a THREE.Box3, metres): look at its centre from a raised oblique viewpoint, far
// enough that its bounding sphere (so each of its corners) fits the narrower field of view,
// `margin` times that distance.
function frameBox(box, margin = 1.05) {
  const axes = { "-y": [0, -1, 0], "+y": [0, 1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1] };
  const up = $("up").value;
  const u = new THREE.Vector3(...(up === "auto" ? sceneUp || [0, -1, 0] : axes[up])).normalize();
  camera.up.copy(u);
  viewBox = box.clone();
  viewMargin = margin;
  const center = box.getCenter(new THREE.Vector3());
  const size = Math.max(box.getSize(new THREE.Vector3()).length(), 1e-3);
  // the side direction is any axis not parallel to up
  const side = Math.abs(u.x) < 0.9 ? new THREE.Vector3(1, 0, 0) : new THREE.Vector3(0, 1, 0);
  const fwd = new THREE.Vector3().crossVectors(u, side).normalize();
  const vfov = (camera.fov * Math.PI) / 180;
  const hfov = 2 * Math.atan(Math.tan(vfov / 2) * camera.aspect);
  const dist = ((0.5 * size) / Math.sin(Math.min(vfov, hfov) / 2)) * margin;
  const dir = fwd.multiplyScalar(0.8).add(side.multiplyScalar(0.6)).add(u.clone().multiplyScalar(0.7));
  camera.position.copy(center).add(dir.normalize().multiplyScalar(dist));
  camera.near = Math.min(size, diag) / 1000;
  camera.far = (dist + diag) * 4;
  camera.updateProjectionMatrix();
  controls.target.copy(center);
  controls.update();
  requestRender();
}

// Where a world point lands on the screen: normalised device coordinates [x, y, z] (x, y in
// [-1, 1] inside the canvas; z in [-1, 1] between the near and far planes).
state.project = (p) => {
  camera.updateMatrixWorld();
  const v = new THREE.Vector3(...p).project(camera);
  return [v.x, v.y, v.z];
};

async function loadCloud() {
  const info = await api("info");
  $("run").textContent = info.run || "run";
  if (vec3(info.up)) sceneUp = info.up;
  if (!info.visual) {
    for (const opt of $("mode").options) if (opt.value !== "semantic") opt.disabled = true;
  }
  const buf = await api("viewer/points", undefined, true);
  const n = readHeader(buf, "CFPC");
  const xyz = new Float32Array(buf, 16, 3 * n);
  rgbColors = new Uint8Array(buf, 16 + 12 * n, 3 * n);
  heatColors = new Uint8Array(3 * n);
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(xyz, 3));
  geom.setAttribute("color", new THREE.BufferAttribute(new Uint8Array(rgbColors), 3, true));
  geom.computeBoundingBox();
  sceneBox = geom.boundingBox.clone();
  diag = Math.max(sceneBox.getSize(new THREE.Vector3()).length(), 1e-3);
  const mat = new THREE.PointsMaterial({ size: diag / 250, vertexColors: true, sizeAttenuation: true });
  cloud = new THREE.Points(geom, mat);
  scene.add(cloud);
  frameBox(sceneBox);
  state.pointCount = n;
  document.body.dataset.points = String(n);
  message(`${n.toLocaleString()} points (of ${info.point_count.toLocaleString()})`);
  try {
    await loadObjects();
  } catch (e) {
    message(`no object list: ${e.message}`, true);
  }
  requestRender();
  await drawn();
  setStatus("ready");
}

// ---- the object list
const CHANGE_ORDER = { moved: 0, new: 1, gone: 2 };

function captureText(k) {
  if (k === null || k === undefined) return "";
  const c = (state.captures || [])[k];
  const t = c && c.time ? ` (${c.time.replace("T", " ").replace("+00:00", " UTC")})` : "";
  return `capture ${k}${t}`;
}

async function loadObjects() {
  const res = await api("viewer/objects");
  state.update = res.update;
  state.captures = res.captures;
  const rows = [
    ...res.objects.map((o) => ({ ...o, kind: "object" })),
    ...res.gone.map((g) => ({ ...g, kind: "gone", change: "gone", structure: false })),
  ];
  const rank = (o) => (o.change ? CHANGE_ORDER[o.change] : o.structure ? 4 : 3);
  rows.sort((a, b) => rank(a) - rank(b) || b.point_count - a.point_count);
  state.objects = rows;
  const list = $("objects");
  list.replaceChildren();
  rows.forEach((o, i) => {
    const li = document.createElement("li");
    li.dataset.index = String(i);
    li.dataset.change = o.change || "";
    if (o.structure) li.classList.add("structure");
    if (o.kind === "gone") li.classList.add("gone");
    const name = document.createElement("span");
    const label = document.createElement("span");
    label.className = "label";
    label.textContent = o.label;
    name.append(label);
    if (o.change) {
      const badge = document.createElement("span");
      badge.className = `change ${o.change}`;
      badge.textContent = o.change;
      name.append(badge);
    }
    const count = document.createElement("span");
    count.className = "count";
    count.textContent = o.point_count.toLocaleString();
    const seen = document.createElement("span");
    seen.className = "seen";
    seen.textContent = o.kind === "gone"
      ? `gone in ${captureText(o.gone_in)}; last seen in ${captureText(o.last_seen)}`
      : o.last_seen === null || o.last_seen === undefined ? "" : `last seen: ${captureText(o.last_seen)}`;
    li.append(name, count, seen);
    li.title = o.change === "moved" ? "moved here in the latest update" : "";
    li.addEventListener("click", () => selectObject(i));
    list.append(li);
  });
  $("objcount").textContent = `(${res.objects.length})`;
  const n = (c) => rows.filter((o) => o.change === c).length;
  $("update").textContent = res.update > 0
    ? `update ${res.update}: ${n("moved")} moved, ${n("new")} new, ${n("gone")} gone`
    : "no updates";
  document.body.dataset.objects = String(rows.length);
}

async function selectObject(i) {
  const o = state.objects[i];
  if (!o || !vec3(o.box.min) || !vec3(o.box.max)) return;
  highlight.clear();
  const colour = o.kind === "gone" ? rgb(255, 90, 90) : rgb(0, 200, 255);
  const line = new THREE.Line(new THREE.BufferGeometry().setFromPoints(boxPath(o.box.min, o.box.max)),
    new THREE.LineBasicMaterial({ color: colour }));
  line.name = "selected";
  highlight.add(line);
  if (o.change === "moved" && vec3(o.moved_from)) { // where it stood: a dot and a line to here
    const from = new THREE.Mesh(new THREE.SphereGeometry(diag / 120, 12, 8),
      new THREE.MeshBasicMaterial({ color: rgb(255, 204, 51) }));
    from.position.set(...o.moved_from);
    from.name = "moved-from";
    highlight.add(from);
    highlight.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints(
      [new THREE.Vector3(...o.moved_from), new THREE.Vector3(...o.centroid)]),
      new THREE.LineBasicMaterial({ color: rgb(255, 204, 51) })));
  }
  for (const li of $("objects").children) li.classList.toggle("selected", li.dataset.index === String(i));
  frameBox(new THREE.Box3(new THREE.Vector3(...o.box.min), new THREE.Vector3(...o.box.max)), 1.6);
  state.selected = { index: i, label: o.label, change: o.change, kind: o.kind, box: o.box,
    highlight: highlight.children.map((c) => c.name).filter(Boolean) };
  await drawn();
  document.body.dataset.selected = String(i);
}

function frameScene() {
  highlight.clear();
  for (const li of $("objects").children) li.classList.remove("selected");
  state.selected = null;
  delete document.body.dataset.selected;
  if (sceneBox) frameBox(sceneBox);
}

function setColors(src) {
  const attr = cloud.geometry.getAttribute("color");
  attr.array.set(src);
  attr.needsUpdate = true;
  requestRender();
}

function vec3(v) {
  return Array.isArray(v) && v.length === 3 && v.every(Number.isFinite) ? v : null;
}

// The 12 edges of an axis-aligned box as one polyline (an Euler path, 3 edges drawn twice).
function boxPath(lo, hi) {
  const c = [0, 1, 2, 3, 4, 5, 6, 7].map((k) => new THREE.Vector3(
    k & 1 ? hi[0] : lo[0], k & 2 ? hi[1] : lo[1], k & 4 ? hi[2] : lo[2]));
  const order = [0, 1, 3, 2, 0, 4, 5, 1, 5, 7, 3, 7, 6, 2, 6, 4];
  return order.map((k) => c[k]);
}

function drawMarkers(best, goal, object) {
  markers.clear();
  const r = diag / 60;
  const box = object && object.box;
  if (box && vec3(box.min) && vec3(box.max)) {
    const geom = new THREE.BufferGeometry().setFromPoints(boxPath(box.min, box.max));
    const line = new THREE.Line(geom, new THREE.LineBasicMaterial({ color: rgb(255, 255, 0) }));
    line.name = "object";
    markers.add(line);
  }
  if (best) {
    const m = new THREE.Mesh(new THREE.SphereGeometry(r, 16, 12),
      new THREE.MeshBasicMaterial({ color: rgb(255, 0, 255) }));
    m.position.set(...best);
    m.name = "best";
    markers.add(m);
  }
  const pos = goal && vec3(goal.position);
  if (pos) {
    const g = new THREE.Mesh(new THREE.ConeGeometry(r, 3 * r, 16),
      new THREE.MeshBasicMaterial({ color: rgb(0, 255, 102) }));
    g.position.set(...pos);
    g.name = "goal";
    markers.add(g);
    const target = vec3(goal.target) || best;
    if (target) {
      const geom = new THREE.BufferGeometry().setFromPoints(
        [new THREE.Vector3(...pos), new THREE.Vector3(...target)]);
      markers.add(new THREE.Line(geom, new THREE.LineBasicMaterial({ color: rgb(0, 255, 102) })));
    }
  }
}

async function runQuery(text, mode) {
  setStatus("querying");
  message(`searching for "${text}"…`);
  state.error = null;
  const [res, buf] = await Promise.all([
    api("query", { text, mode, top_k: 5 }),
    api("viewer/scores", { text, mode }, true),
  ]);
  const object = (res.objects && res.objects[0]) || null;
  let goal = null;
  if (res.found !== false) {
    try {
      goal = await api("goto", { text, mode });
    } catch (e) {
      message(`no look-at goal: ${e.message}`, true);
    }
  }
  const n = readHeader(buf, "CFSC");
  if (n !== state.pointCount) throw new Error(`got ${n} scores for ${state.pointCount} points`);
  const s = new Float32Array(buf, 16, n);
  let lo = Infinity, hi = -Infinity;
  for (const v of s) if (Number.isFinite(v)) { if (v < lo) lo = v; if (v > hi) hi = v; }
  const span = hi > lo ? hi - lo : 1;
  for (let i = 0; i < n; i++) {
    const c = colormap((s[i] - lo) / span);
    heatColors[3 * i] = c[0]; heatColors[3 * i + 1] = c[1]; heatColors[3 * i + 2] = c[2];
  }
  $("showrgb").checked = false;
  setColors(heatColors);
  drawMarkers(vec3(res.best), goal, res.found === false ? null : object);
  $("legend").style.display = "flex";
  state.markerNames = markers.children.map((c) => c.name).filter(Boolean);
  Object.assign(state, {
    query: text, mode, best: res.best, score: res.score, found: res.found, object, goal,
    scoreRange: [lo, hi], scoredCount: n,
  });
  document.body.dataset.scored = String(n);
  document.body.dataset.found = String(res.found);
  const fmt = (p) => p.map((v) => v.toFixed(3)).join(", ");
  const lines = [];
  if (res.found === false) {
    const ref = res.found_rule && res.found_rule.reference;
    lines.push(`NOT FOUND in this scene` + (ref ? ` (closer to "${ref}")` : ""));
    if (object) lines.push(`best guess  ${object.label}`);
  } else if (object) {
    lines.push(`object  ${object.label}  (${object.point_count} points)`);
  }
  lines.push(`best  [${fmt(res.best)}]  score ${res.score.toFixed(4)}`);
  if (goal && vec3(goal.position)) lines.push(`goal  [${fmt(goal.position)}]`);
  $("result").textContent = lines.join("\n");
  if (!state.error) message(`"${text}" (${mode}): scores ${lo.toFixed(3)} … ${hi.toFixed(3)}`);
  requestRender();
  await drawn();
  setStatus("scored");
}

$("form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const text = $("query").value.trim();
  if (!text || !cloud) return;
  runQuery(text, $("mode").value).catch((e) => { message(e.message, true); setStatus("error"); });
});
$("showrgb").addEventListener("change", () => {
  if (cloud) setColors($("showrgb").checked || !state.scoredCount ? rgbColors : heatColors);
});
$("up").addEventListener("change", () => cloud && frameBox(viewBox, viewMargin));
$("frameall").addEventListener("click", frameScene);

// Legend ramp.
{
  const ctx = $("ramp").getContext("2d");
  const img = ctx.createImageData(256, 1);
  for (let i = 0; i < 256; i++) {
    const c = colormap(i / 255);
    img.data.set([c[0], c[1], c[2], 255], 4 * i);
  }
  ctx.putImageData(img, 0, 0);
}

window.addEventListener("resize", () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
  requestRender();
});


loadCloud().catch((e) => { message(e.message, true); setStatus("error"); });
