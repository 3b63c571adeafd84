// clipfields web viewer: the run's coloured point cloud (three.js + OrbitControls); a query
// colours every point by its score, marks the best point, outlines the best object's 3D box and
// marks the look-at goal; a query the memory says is not in the scene is shown as "not found"
// (no goal is planned for it).
//
// State for tests and scripts: window.clipfieldsViewer (status, pointCount, scoredCount, query,
// best, found, object, goal, scoreRange, error) and body data attributes data-status /
// data-points / data-scored / data-found. Token: #token=... in the URL fragment (sent as a
// bearer header, never as a URL).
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
  stops: STOPS, colormap,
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

let cloud = null, rgbColors = null, heatColors = null, diag = 1, center = new THREE.Vector3();
const markers = new THREE.Group();
scene.add(markers);

let sceneUp = null; // the server's estimate of the world's up vector (/info "up"), if any

function fitCamera(up) {
  const axes = { "-y": [0, -1, 0], "+y": [0, 1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1] };
  const u = new THREE.Vector3(...(up === "auto" ? sceneUp || [0, -1, 0] : axes[up])).normalize();
  camera.up.copy(u);
  // Look from a raised oblique viewpoint; the side direction is any axis not parallel to up.
  const side = Math.abs(u.x) < 0.9 ? new THREE.Vector3(1, 0, 0) : new THREE.Vector3(0, 1, 0);
  const fwd = new THREE.Vector3().crossVectors(u, side).normalize();
  const dist = (0.5 * diag) / Math.tan((camera.fov * Math.PI) / 360) * 1.1;
  const dir = fwd.multiplyScalar(0.8).add(side.multiplyScalar(0.6)).add(u.clone().multiplyScalar(0.7));
  camera.position.copy(center).add(dir.normalize().multiplyScalar(dist));
  camera.near = diag / 1000;
  camera.far = diag * 20;
  camera.updateProjectionMatrix();
  controls.target.copy(center);
  controls.update();
  requestRender();
}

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
  const box = geom.boundingBox;
  box.getCenter(center);
  diag = Math.max(box.getSize(new THREE.Vector3()).length(), 1e-3);
  const mat = new THREE.PointsMaterial({ size: diag / 250, vertexColors: true, sizeAttenuation: true });
  cloud = new THREE.Points(geom, mat);
  scene.add(cloud);
  fitCamera($("up").value);
  state.pointCount = n;
  document.body.dataset.points = String(n);
  message(`${n.toLocaleString()} points (of ${info.point_count.toLocaleString()})`);
  requestRender();
  await drawn();
  setStatus("ready");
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
$("up").addEventListener("change", () => cloud && fitCamera($("up").value));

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
