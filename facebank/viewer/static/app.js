// facebank viewer: the character's GLB is loaded once and blended on the GPU (morphTargetInfluences);
// the server sends only weights per frame. /api/looks says how to draw the bank's parts (eyes, teeth,
// mouth; facebank.looks); the eyes turn with the gaze weights here. ?view=front|side|left frames the
// camera (screenshots). Positions on the wire are in model units (hello.units);
// hello.scale (metres per unit) brings them into the GLB's metres.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);

// everything a test or a benchmark may read (window.facebank)
const S = {
  hello: null, names: [], weights: null, lo: null, hi: null, gains: null, mask: null,
  markers: null, targetIndex: [], framesReceived: 0, framesApplied: 0, renders: 0, lastSolveUs: 0,
  timeline: null, frame: 0, playing: false, dragging: -1, ready: false, error: null, fps: 0,
  renderedApplied: 0, feedIndex: null, webgl: null, looks: null,
};
let resolveReady;
const ready = new Promise((r) => { resolveReady = r; });
window.facebank = { state: S, ready, screenOf, send, render: () => requestRender(), setWeightsLocal, timeRender };

let renderer, scene, camera, controls, mesh, faceRoot, maskPoints, maskLines, markerPoints;
let morphMeshes = [], eyePivots = [], gaze = null;  // the face and its eyes (drawn apart when they turn)
let ws = null;
let needRender = true;
const bench = params.has('bench');

function status(text) { $('status').textContent = text; }

// ---------------------------------------------------------------- wire
function send(msg) {
  if (ws && ws.readyState === 1) { ws.send(JSON.stringify(msg)); return Promise.resolve(null); }
  return fetch('/api/message', { method: 'POST', headers: { 'Content-Type': 'application/json' },
                                 body: JSON.stringify(msg) })
    .then((r) => r.json()).then((m) => { onMessage(m); if (m && m.frame) onMessage(m.frame); return m; });
}

function connect(url) {
  try { ws = new WebSocket(url); } catch (e) { ws = null; return; }
  ws.onmessage = (ev) => { try { onMessage(JSON.parse(ev.data)); } catch (e) { console.error(e); } };
  ws.onclose = () => { status('feed closed; retrying…'); setTimeout(() => connect(url), 1000); };
}

function onMessage(m) {
  if (!m || typeof m !== 'object') return;
  switch (m.type) {
    case 'hello': {
      // a live server's hello may name its outputs in another order (or more of them): map by name
      const same = !m.names || m.names.join() === S.names.join();
      S.feedIndex = same ? null : m.names.map((n) => S.names.indexOf(n));
      const byName = (v, old) => S.names.map((n, j) => {
        const i = same ? j : m.names.indexOf(n); return i >= 0 && v[i] != null ? Number(v[i]) : old[j];
      });
      if (m.lo) S.lo = byName(m.lo, S.lo);
      if (m.hi) S.hi = byName(m.hi, S.hi);
      if (m.gains && same) S.gains = m.gains;
      updateBounds(); break;
    }
    case 'frame':
      S.framesReceived++;
      if (S.dragging >= 0 && m.mask == null) break;
      applyFrame(m); break;
    case 'bounds': S.lo = m.lo; S.hi = m.hi; updateBounds(); break;
    case 'gains': S.gains = m.gains; break;
    case 'keys': showKeys(m.keys); break;
    case 'drag_strength': showStrength(m.value); break;
    case 'saved': $('saved').textContent = `${m.what} saved: ${m.path}`; break;
    case 'poses':
      $('saved').textContent = m.path ? `poses saved: ${m.path}` : '';
      reloadTimeline(); break;
    case 'state': break;
    case 'error': $('saved').textContent = `error: ${m.message}`; console.warn(m.message); break;
  }
}

// ---------------------------------------------------------------- pose
function setWeightsLocal(w) {
  S.weights = Float64Array.from(w, (x) => (x == null ? 0 : x));
  for (const m of morphMeshes) {
    const inf = m.morphTargetInfluences;
    for (let i = 0; i < S.names.length; i++) { const t = S.targetIndex[i]; if (t >= 0) inf[t] = S.weights[i]; }
  }
  turnEyes();
  scheduleBars();
  requestRender();
}

// the panel's bars follow at most ~15 times a second: DOM layout each frame would cost the 3D view
let barsDue = false;
function scheduleBars() {
  if (barsDue) return;
  barsDue = true;
  setTimeout(() => { barsDue = false; updateBars(); }, 66);
}

function fitMask(w) {
  // P0 + A w, model units (K, 3)
  const P0 = S.hello.bound_points, A = S.hello.bound_deltas, n = w.length;
  return P0.map((p, k) => {
    const out = [p[0], p[1], p[2]];
    for (let d = 0; d < 3; d++) { const row = A[k][d]; let s = 0; for (let j = 0; j < n; j++) s += row[j] * w[j]; out[d] += s; }
    return out;
  });
}

function applyFrame(m) {
  if (m.weights && S.feedIndex && !m.mask) {
    const w = Array.from(S.weights);
    S.feedIndex.forEach((j, i) => { if (j >= 0) w[j] = m.weights[i]; });
    setWeightsLocal(w);
  } else if (m.weights) setWeightsLocal(m.weights);
  S.mask = m.mask || fitMask(S.weights);
  S.markers = m.markers || null;
  if (m.solve_us != null) S.lastSolveUs = m.solve_us;
  if (m.head && faceRoot) {
    const h = m.head, s = S.hello.scale;
    faceRoot.matrix.set(h[0], h[1], h[2], h[3] * s, h[4], h[5], h[6], h[7] * s,
                        h[8], h[9], h[10], h[11] * s, h[12], h[13], h[14], h[15]);
    faceRoot.matrixWorldNeedsUpdate = true;
  }
  if (m.frame != null && S.timeline && !S.playing) setTimelineFrame(m.frame, false);
  updateOverlay();
  S.framesApplied++;
}

// ---------------------------------------------------------------- scene
function toScene(p, out) { const s = S.hello.scale; return out.set(p[0] * s, p[1] * s, p[2] * s); }

function updateOverlay() {
  if (!maskPoints || !S.mask) return;
  const pos = maskPoints.geometry.attributes.position, v = new THREE.Vector3();
  S.mask.forEach((p, k) => { toScene(p, v); pos.setXYZ(k, v.x, v.y, v.z); });
  pos.needsUpdate = true;
  const lp = maskLines.geometry.attributes.position, E = S.hello.mask_edges;
  for (let e = 0; e < E.length; e++) {
    const a = S.mask[E[e][0]], b = S.mask[E[e][1]], s = S.hello.scale;
    lp.setXYZ(2 * e, a[0] * s, a[1] * s, a[2] * s); lp.setXYZ(2 * e + 1, b[0] * s, b[1] * s, b[2] * s);
  }
  lp.needsUpdate = true;
  const mp = markerPoints.geometry.attributes.position;
  let shown = 0;
  if (S.markers) S.markers.forEach((p, k) => {
    if (p && p[0] != null && k < mp.count) { toScene(p, v); mp.setXYZ(shown++, v.x, v.y, v.z); }
  });
  markerPoints.geometry.setDrawRange(0, shown);
  mp.needsUpdate = true;
  requestRender();
}

function requestRender() { needRender = true; }

// one render, waited for to the last pixel (a 1-pixel readback): the GPU's (or SwiftShader's) time, ms
function timeRender(n = 10) {
  const gl = renderer.getContext(), px = new Uint8Array(4), t0 = performance.now();
  for (let i = 0; i < n; i++) {
    if (mesh) mesh.morphTargetInfluences[i % mesh.morphTargetInfluences.length] += 1e-3;
    renderer.render(scene, camera);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
  }
  return (performance.now() - t0) / n;
}

function makeOverlay(K, E) {
  const pg = new THREE.BufferGeometry();
  pg.setAttribute('position', new THREE.BufferAttribute(new Float32Array(K * 3), 3));
  maskPoints = new THREE.Points(pg, new THREE.PointsMaterial({ color: 0x4fd1ff, size: 7, sizeAttenuation: false,
                                                               depthTest: false, transparent: true }));
  const lg = new THREE.BufferGeometry();
  lg.setAttribute('position', new THREE.BufferAttribute(new Float32Array(Math.max(1, E) * 6), 3));
  maskLines = new THREE.LineSegments(lg, new THREE.LineBasicMaterial({ color: 0x4fd1ff, transparent: true,
                                                                       opacity: 0.45, depthTest: false }));
  const mg = new THREE.BufferGeometry();
  mg.setAttribute('position', new THREE.BufferAttribute(new Float32Array(K * 3), 3));
  markerPoints = new THREE.Points(mg, new THREE.PointsMaterial({ color: 0xff5f7a, size: 5, sizeAttenuation: false,
                                                                 depthTest: false, transparent: true }));
  for (const o of [maskLines, maskPoints, markerPoints]) { o.renderOrder = 10; o.frustumCulled = false; faceRoot.add(o); }
}

function glRenderer() {
  try {
    const gl = document.createElement('canvas').getContext('webgl2');
    const ext = gl.getExtension('WEBGL_debug_renderer_info');
    return String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
  } catch (e) { return ''; }
}

async function setupScene() {
  const canvas = $('view');
  // multisampling costs software WebGL (SwiftShader, headless browsers) half its frame rate: off
  // there unless ?aa; ?noaa turns it off anywhere
  const soft = /swiftshader|llvmpipe|software/i.test(glRenderer());
  const aa = params.has('aa') || (!soft && !params.has('noaa'));
  renderer = new THREE.WebGLRenderer({ canvas, antialias: aa, preserveDrawingBuffer: params.has('pdb') });
  S.renderer = `${glRenderer()}${aa ? ' (antialiased)' : ''}`;
  renderer.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
  scene = new THREE.Scene();
  scene.background = new THREE.Color(0x15171c);
  camera = new THREE.PerspectiveCamera(28, 1, 0.005, 20);
  scene.add(new THREE.HemisphereLight(0xf4f1ea, 0x30343c, 1.6));
  const key = new THREE.DirectionalLight(0xffffff, 2.2); key.position.set(0.6, 0.8, 1.2); scene.add(key);
  const rim = new THREE.DirectionalLight(0x9fb7ff, 0.8); rim.position.set(-1.0, 0.4, -0.8); scene.add(rim);
  faceRoot = new THREE.Group(); faceRoot.matrixAutoUpdate = false; scene.add(faceRoot);

  const [gltf, looks] = await Promise.all([
    new GLTFLoader().loadAsync(S.hello.glb || '/character.glb'),
    S.hello.looks ? fetch(S.hello.looks).then((r) => r.json()).catch(() => null) : null]);
  gltf.scene.traverse((o) => { if (o.isMesh && o.morphTargetInfluences && !mesh) mesh = o; });
  if (!mesh) gltf.scene.traverse((o) => { if (o.isMesh && !mesh) mesh = o; });
  faceRoot.add(gltf.scene);
  if (mesh) {
    // software WebGL spends most of a frame in the PBR fragment shader: Lambert skin there
    const cheap = params.has('lambert') || (soft && !params.has('pbr'));
    let drawn = false;
    if (looks && looks.type === 'looks') {
      try { applyLooks(looks, cheap); drawn = true; } catch (e) { console.warn('looks not applied:', e); }
    }
    if (!drawn) {
      const m = mesh.material;
      if (cheap) mesh.material = new THREE.MeshLambertMaterial({ color: m.color ? m.color.clone() : 0xcc9e8a });
      mesh.material.side = THREE.DoubleSide;
    }
    morphMeshes = [mesh, ...eyePivots.map((p) => p.children[0])];
    const dict = mesh.morphTargetDictionary || {};
    S.targetIndex = S.names.map((n, i) => (n in dict ? dict[n] : (mesh.morphTargetInfluences && i < mesh.morphTargetInfluences.length ? i : -1)));
    mesh.frustumCulled = false;
  }
  const box = new THREE.Box3().setFromObject(gltf.scene), c = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3()).length();
  // ?view=front|side (from the character's right)|left; default a little off the front
  const dir = { front: [0, 0.05, 1], side: [-1, 0.05, 0], left: [1, 0.05, 0] }[params.get('view')] || [0.16, 0.05, 1];
  const d = new THREE.Vector3(...dir).normalize().multiplyScalar(size * 1.62);
  camera.position.set(c.x + d.x, c.y + d.y, c.z + d.z);
  controls = new OrbitControls(camera, canvas);
  controls.target.copy(c); controls.update();
  controls.addEventListener('change', requestRender);
  makeOverlay(S.hello.markers.length, S.hello.mask_edges.length);
  new ResizeObserver(resize).observe(canvas);
  resize();
}

// the bank's parts (``facebank.looks``): the triangles sorted into one group per kind, each with its
// material; the eyes, where they turn with the gaze, as meshes of their own on a pivot at their centre
function applyLooks(L, cheap) {
  S.looks = L;
  const geom = mesh.geometry, idx = geom.index.array, V = geom.attributes.position.count, s = S.hello.scale;
  const partOf = new Int32Array(idx.length / 3);
  let t = 0;
  for (const [p, n] of L.runs) { partOf.fill(p, t, t + n); t += n; }
  const eyeOf = new Int8Array(V).fill(-1);
  if (L.gaze) L.eyes.forEach((e, j) => { for (const v of e.vertices) eyeOf[v] = j; });
  // every vertex's colour (linear, 0-255): the eyes' iris and pupil, the mouth darker inside
  const colors = Uint8Array.from(atob(L.colors), (ch) => ch.charCodeAt(0));
  geom.setAttribute('color', new THREE.BufferAttribute(colors, 3, true));
  const mats = {};
  const material = (kind) => {
    if (mats[kind]) return mats[kind];
    const p = L.parts.find((q) => q.kind === kind);
    const base = { color: 0xffffff, vertexColors: true, side: THREE.DoubleSide };
    // software WebGL: Lambert skin (most of the pixels); the few pixels of eyes and teeth keep a highlight
    mats[kind] = !cheap ? new THREE.MeshStandardMaterial({ ...base, roughness: p.roughness, metalness: 0 })
      : kind === 'skin' || p.specular === 0 ? new THREE.MeshLambertMaterial(base)
        : new THREE.MeshPhongMaterial({ ...base, shininess: 2 / Math.max(0.02, p.roughness ** 4) - 2,
                                        specular: new THREE.Color(p.specular, p.specular, p.specular) });
    return mats[kind];
  };
  // triangles by kind (hidden ones dropped); an eye's own triangles go to its mesh
  const kinds = [...new Set(L.parts.map((p) => p.kind))].filter((k) => k !== 'hidden');
  const lists = Object.fromEntries(kinds.map((k) => [k, []]));
  const eyeLists = L.eyes.map(() => []);
  for (let f = 0; f < partOf.length; f++) {
    const kind = L.parts[partOf[f]].kind;
    if (kind === 'hidden') continue;
    const e = eyeOf[idx[3 * f]];
    (kind === 'eye' && e >= 0 ? eyeLists[e] : lists[kind]).push(f);
  }
  const order = new idx.constructor(idx.length), used = [];
  let o = 0;
  for (const k of kinds) {
    if (!lists[k].length) continue;
    geom.addGroup(o, 3 * lists[k].length, used.length); used.push(material(k));
    for (const f of lists[k]) { order[o++] = idx[3 * f]; order[o++] = idx[3 * f + 1]; order[o++] = idx[3 * f + 2]; }
  }
  geom.setIndex(new THREE.BufferAttribute(order.slice(0, o), 1));
  mesh.material = used;
  eyePivots = [];
  eyeLists.forEach((list, j) => {
    if (!list.length) return;
    const g = new THREE.BufferGeometry(), tri = new idx.constructor(3 * list.length);
    list.forEach((f, i) => tri.set(idx.subarray(3 * f, 3 * f + 3), 3 * i));
    for (const [k, a] of Object.entries(geom.attributes)) g.setAttribute(k, a);
    g.morphAttributes = geom.morphAttributes; g.morphTargetsRelative = geom.morphTargetsRelative;
    g.setIndex(new THREE.BufferAttribute(tri, 1));
    // the loader's bounds (computed here, three.js would sum every morph target's reach)
    g.boundingBox = geom.boundingBox; g.boundingSphere = geom.boundingSphere;
    const em = new THREE.Mesh(g, material('eye')), c = L.eyes[j].centre;
    em.frustumCulled = false;
    const pivot = new THREE.Group();
    pivot.position.set(c[0] * s, c[1] * s, c[2] * s); em.position.set(-c[0] * s, -c[1] * s, -c[2] * s);
    pivot.rotation.order = 'YXZ'; pivot.userData.side = L.eyes[j].side;
    pivot.add(em); mesh.add(pivot); eyePivots.push(pivot);
  });
  gaze = L.gaze;
}

function turnEyes() {
  // yaw, pitch per eye = w @ gaze (radians, +yaw toward the character's left, +pitch up): R_y(yaw) R_x(-pitch)
  if (!gaze || !S.weights) return;
  const a = [0, 0, 0, 0];
  for (let i = 0; i < S.weights.length; i++) { const w = S.weights[i]; if (w) for (let k = 0; k < 4; k++) a[k] += w * gaze[i][k]; }
  S.eyeAngles = a;
  for (const p of eyePivots) { const j = p.userData.side === 'left' ? 0 : 2; p.rotation.set(-a[j + 1], a[j], 0); }
}

// WebGL 2 (three.js's need) or why not: a headless browser without a GPU gets none unless told to use
// its software one
function webglMissing() {
  try {
    const c = document.createElement('canvas');
    return c.getContext('webgl2') ? '' : 'this browser gives the page no WebGL 2 context';
  } catch (e) { return String(e); }
}

function showNoWebGL(why) {
  S.webgl = false;
  const box = $('nogl');
  box.querySelector('.why').textContent = why;
  box.hidden = false;
  status('no WebGL: the 3D view cannot draw');
}

function resize() {
  const canvas = $('view'), w = canvas.clientWidth, h = canvas.clientHeight;
  if (!w || !h || !renderer) return;
  renderer.setSize(w, h, false);
  camera.aspect = w / h; camera.updateProjectionMatrix();
  requestRender();
}

let fpsCount = 0, fpsT0 = performance.now();
function loop() {
  requestAnimationFrame(loop);
  if (bench) benchStep();
  if (S.playing) playStep();
  if (!needRender) return;
  needRender = false;
  renderer.render(scene, camera);
  S.renders++; fpsCount++; S.renderedApplied = S.framesApplied;
  const now = performance.now();
  if (now - fpsT0 >= 1000) {
    S.fps = fpsCount * 1000 / (now - fpsT0); fpsCount = 0; fpsT0 = now;
    status(`${S.fps.toFixed(0)} fps · ${S.framesReceived} frames · solve ${S.lastSolveUs.toFixed(0)} µs`);
  }
}

// bench mode (?bench): new weights every animation frame, rendered; S.fps is what the page holds
let benchT = 0;
function benchStep() {
  benchT += 1;
  const w = S.names.map((_, i) => 0.5 + 0.5 * Math.sin(benchT * 0.05 + i));
  setWeightsLocal(w);
  S.mask = fitMask(S.weights); updateOverlay();
}

// ---------------------------------------------------------------- mask dragging
function screenOf(k) {
  // CSS pixel position of mask point k in the page (for tests and picking)
  const v = toScene(S.mask[k], new THREE.Vector3());
  faceRoot.updateMatrixWorld(); v.applyMatrix4(faceRoot.matrixWorld).project(camera);
  const r = $('view').getBoundingClientRect();
  return { x: r.left + (v.x + 1) / 2 * r.width, y: r.top + (1 - v.y) / 2 * r.height, z: v.z };
}

function setupDrag() {
  const canvas = $('view'), ray = new THREE.Raycaster(), plane = new THREE.Plane(), hit = new THREE.Vector3();
  let pending = null, inflight = false, view = null;
  const flush = () => {
    if (!pending || inflight) return;
    const msg = pending; pending = null; inflight = true;
    Promise.resolve(send(msg)).finally(() => { inflight = false; requestAnimationFrame(flush); });
  };
  const toModel = (ev) => {
    const r = canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2((ev.clientX - r.left) / r.width * 2 - 1, -((ev.clientY - r.top) / r.height) * 2 + 1);
    ray.setFromCamera(ndc, camera);
    if (!ray.ray.intersectPlane(plane, hit)) return null;
    const inv = faceRoot.matrixWorld.clone().invert(), p = hit.clone().applyMatrix4(inv), s = S.hello.scale;
    return [p.x / s, p.y / s, p.z / s];
  };
  canvas.addEventListener('pointerdown', (ev) => {
    if (ev.button !== 0 || !S.mask) return;
    let best = -1, bd = 14 * 14;
    for (let k = 0; k < S.mask.length; k++) {
      const q = screenOf(k), d = (q.x - ev.clientX) ** 2 + (q.y - ev.clientY) ** 2;
      if (d < bd) { bd = d; best = k; }
    }
    if (best < 0) return;
    S.dragging = best; controls.enabled = false; canvas.setPointerCapture(ev.pointerId);
    const p = toScene(S.mask[best], new THREE.Vector3()).applyMatrix4(faceRoot.matrixWorld);
    plane.setFromNormalAndCoplanarPoint(camera.getWorldDirection(new THREE.Vector3()), p);
    // the viewing direction in model space: the server fits the dragged point in the plane facing it
    const dir = camera.getWorldDirection(new THREE.Vector3()).transformDirection(faceRoot.matrixWorld.clone().invert());
    view = [dir.x, dir.y, dir.z];
    ev.preventDefault(); ev.stopPropagation();
  }, { capture: true });
  canvas.addEventListener('pointermove', (ev) => {
    if (S.dragging < 0) return;
    const p = toModel(ev); if (!p) return;
    S.mask[S.dragging] = p; updateOverlay();
    pending = { type: 'mask', index: S.dragging, position: p, view }; flush();
  });
  const end = (ev) => {
    if (S.dragging < 0) return;
    const p = toModel(ev) || S.mask[S.dragging], k = S.dragging;
    S.dragging = -1; controls.enabled = true;
    pending = null;
    const go = () => (inflight ? setTimeout(go, 10) : send({ type: 'mask', index: k, position: p, release: true, view }));
    go();
  };
  canvas.addEventListener('pointerup', end);
  canvas.addEventListener('pointercancel', end);
}

// ---------------------------------------------------------------- panel
let bars = [];
function buildPanel() {
  const box = $('exprs'); box.textContent = '';
  bars = S.names.map((name, j) => {
    const row = document.createElement('div'); row.className = 'expr'; row.dataset.name = name;
    row.innerHTML = `<span class="name" title="${name}">${name}</span><div class="bar"><div class="lim"></div><div class="fill"></div></div>` +
      `<span class="val">0.00</span><input class="lo" type="range" min="-1" max="2" step="0.01" title="lo">` +
      `<input class="hi" type="range" min="-1" max="2" step="0.01" title="hi">`;
    const lo = row.querySelector('.lo'), hi = row.querySelector('.hi'), bar = row.querySelector('.bar');
    lo.value = S.lo[j]; hi.value = S.hi[j];
    const bounds = () => {
      let a = parseFloat(lo.value), b = parseFloat(hi.value);
      if (a > b) { if (document.activeElement === lo) b = a; else a = b; lo.value = a; hi.value = b; }
      send({ type: 'bounds', index: j, lo: a, hi: b });
    };
    lo.addEventListener('input', bounds); hi.addEventListener('input', bounds);
    const poke = (ev) => {
      const r = bar.getBoundingClientRect(), v = Math.min(1, Math.max(0, (ev.clientX - r.left) / r.width));
      send({ type: 'weights', weights: { [name]: v } });
    };
    bar.addEventListener('pointerdown', (ev) => { poke(ev); bar.setPointerCapture(ev.pointerId); bar.onpointermove = poke; });
    bar.addEventListener('pointerup', () => { bar.onpointermove = null; });
    box.appendChild(row);
    return { fill: row.querySelector('.fill'), val: row.querySelector('.val'), lim: row.querySelector('.lim'), lo, hi };
  });
  const gbox = $('gains'); gbox.textContent = '';
  S.hello.markers.forEach((name, k) => {
    const row = document.createElement('div'); row.className = 'gain';
    const g = S.gains ? S.gains[k][0] : 1;
    row.innerHTML = `<span class="name" title="${name}">${name}</span><input type="range" min="0" max="3" step="0.05" value="${g}"><span class="val">${Number(g).toFixed(2)}</span>`;
    const inp = row.querySelector('input'), val = row.querySelector('.val');
    inp.addEventListener('input', () => { val.textContent = Number(inp.value).toFixed(2); send({ type: 'gain', marker: k, gain: parseFloat(inp.value) }); });
    gbox.appendChild(row);
  });
  updateBounds();
  const keyTime = () => { const t = $('keytime').value; return t === '' ? null : parseFloat(t); };
  $('addkey').onclick = () => send({ type: 'key', time: keyTime(), kind: 'weights' });
  $('addmaskkey').onclick = () => send({ type: 'key', time: keyTime(), kind: 'mask' });
  // drag strength on a log scale, 1 to 100
  $('strength').addEventListener('input', () => {
    const v = 10 ** parseFloat($('strength').value); showStrength(v, true); send({ type: 'drag_strength', value: v });
  });
  $('exportkeys').onclick = () => send({ type: 'export' });
  $('save').onclick = () => send({ type: 'save' });
  $('reset').onclick = () => send({ type: 'weights', weights: Object.fromEntries(S.names.map((n, j) => [n, S.hello.rest ? S.hello.rest[j] : 0])) });
}

function updateBars() {
  if (!bars.length || !S.weights) return;
  for (let j = 0; j < bars.length; j++) {
    const w = S.weights[j];
    bars[j].fill.style.width = `${Math.max(0, Math.min(1, w)) * 100}%`;
    bars[j].val.textContent = w.toFixed(2);
  }
}

function updateBounds() {
  if (!bars.length) return;
  for (let j = 0; j < bars.length; j++) {
    const b = bars[j], lo = S.lo[j], hi = S.hi[j];
    if (document.activeElement !== b.lo) b.lo.value = lo;
    if (document.activeElement !== b.hi) b.hi.value = hi;
    const a = Math.max(0, Math.min(1, lo)), c = Math.max(0, Math.min(1, hi));
    b.lim.style.left = `${a * 100}%`; b.lim.style.width = `${Math.max(0, c - a) * 100}%`;
  }
}

function showStrength(v, fromSlider) {
  S.dragStrength = v;
  $('strengthval').textContent = v >= 10 ? v.toFixed(0) : v.toFixed(1);
  if (!fromSlider && document.activeElement !== $('strength')) $('strength').value = Math.log10(v);
}

function showKeys(keys) {
  const box = $('keys'); box.textContent = '';
  S.keys = keys;
  keys.forEach((k, i) => {
    const el = document.createElement('span'); el.className = k.kind === 'mask' ? 'key mask' : 'key';
    el.textContent = `${k.kind === 'mask' ? '◇ ' : ''}${k.time.toFixed(2)} s`;
    el.title = `${k.kind === 'mask' ? 'mask key (positions, re-solved every frame)' : 'pose key (weights)'}; click to delete`;
    el.onclick = () => send({ type: 'delete_key', index: i });
    box.appendChild(el);
  });
}

// ---------------------------------------------------------------- timeline
const palette = (j, n) => `hsl(${(j * 360 / Math.max(1, n)) | 0}, 70%, 60%)`;

async function fetchTimeline() {
  const tl = await (await fetch(S.hello.timeline.url || '/api/timeline')).json();
  return tl.type === 'timeline' ? tl : null;
}

function showPoses(tl) {
  // the posed frames (click: go there; right-click: delete) and the frames the tool suggests posing
  $('posing').hidden = !tl.poses;
  const frameButton = (f, cls, title) => {
    const el = document.createElement('span'); el.className = cls; el.textContent = `${f}`; el.title = title;
    el.onclick = () => setTimelineFrame(f, true);
    return el;
  };
  const box = $('poses'); box.textContent = '';
  for (const p of tl.poses || []) {
    const el = frameButton(p.frame, 'key pose', `pose on frame ${p.frame}: ${Object.keys(p.weights).join(', ')}`);
    el.oncontextmenu = (ev) => { ev.preventDefault(); send({ type: 'delete_pose', frame: p.frame }); };
    box.appendChild(el);
  }
  const sug = $('topose'); sug.textContent = '';
  for (const f of tl.to_pose || []) sug.appendChild(frameButton(f, 'key', `frame ${f}: go there`));
}

async function reloadTimeline() {
  if (!S.hello.timeline) return;
  const tl = await fetchTimeline(); if (!tl) return;
  S.timeline = tl; showPoses(tl); setTimelineFrame(S.frame, false);
}

async function setupTimeline() {
  if (!S.hello.timeline) return;
  const tl = await fetchTimeline();
  if (!tl) return;
  S.timeline = tl;
  showPoses(tl);
  $('savepose').onclick = () => send({ type: 'save_pose', frame: S.frame });
  $('timeline').hidden = false;
  const scrub = $('scrub'); scrub.max = tl.times.length - 1;
  scrub.addEventListener('input', () => setTimelineFrame(parseInt(scrub.value, 10), true));
  const cv = $('curves');
  const pick = (ev) => { const r = cv.getBoundingClientRect(); setTimelineFrame(Math.round((ev.clientX - r.left) / r.width * (tl.times.length - 1)), true); };
  cv.addEventListener('pointerdown', (ev) => { pick(ev); cv.setPointerCapture(ev.pointerId); cv.onpointermove = pick; });
  cv.addEventListener('pointerup', () => { cv.onpointermove = null; });
  $('play').onclick = togglePlay;
  window.addEventListener('keydown', (ev) => { if (ev.code === 'Space' && ev.target === document.body) { ev.preventDefault(); togglePlay(); } });
  new ResizeObserver(drawCurves).observe(cv);
  drawCurves();
  setTimelineFrame(0, false);
  resize();
}

function drawCurves() {
  const tl = S.timeline, cv = $('curves'); if (!tl) return;
  const w = cv.clientWidth, h = cv.clientHeight, dpr = window.devicePixelRatio || 1;
  cv.width = w * dpr; cv.height = h * dpr;
  const g = cv.getContext('2d'); g.scale(dpr, dpr);
  g.fillStyle = '#1a1d23'; g.fillRect(0, 0, w, h);
  const T = tl.times.length, n = S.names.length;
  let lo = 0, hi = 1;
  for (const row of tl.weights) for (const v of row) { if (v < lo) lo = v; if (v > hi) hi = v; }
  const y = (v) => h - 4 - (v - lo) / (hi - lo) * (h - 8), x = (t) => (T > 1 ? t / (T - 1) : 0) * w;
  g.strokeStyle = '#2a2e38'; g.beginPath(); g.moveTo(0, y(0)); g.lineTo(w, y(0)); g.moveTo(0, y(1)); g.lineTo(w, y(1)); g.stroke();
  const step = Math.max(1, Math.floor(T / (2 * w)));
  if (tl.before) {  // the curves before the last pose, where it changed them: dashed, under the new ones
    g.setLineDash([3, 3]); g.lineWidth = 1;
    for (let j = 0; j < n; j++) {
      let moved = 0; for (let t = 0; t < T; t++) moved = Math.max(moved, Math.abs(tl.before[t][j] - tl.weights[t][j]));
      if (moved < 0.01) continue;
      g.strokeStyle = '#8a8f99'; g.beginPath();
      for (let t = 0; t < T; t += step) { const X = x(t), Y = y(tl.before[t][j]); if (t === 0) g.moveTo(X, Y); else g.lineTo(X, Y); }
      g.stroke();
    }
    g.setLineDash([]);
  }
  for (let j = 0; j < n; j++) {
    let peak = 0; for (let t = 0; t < T; t++) peak = Math.max(peak, Math.abs(tl.weights[t][j]));
    if (peak < 0.02) continue;
    g.strokeStyle = palette(j, n); g.lineWidth = 1; g.beginPath();
    for (let t = 0; t < T; t += step) { const X = x(t), Y = y(tl.weights[t][j]); if (t === 0) g.moveTo(X, Y); else g.lineTo(X, Y); }
    g.stroke();
  }
  g.fillStyle = '#7fd1ff';
  for (const p of tl.poses || []) g.fillRect(x(p.frame) - 2, 0, 4, 6);  // posed frames
  g.strokeStyle = '#ffb347'; g.lineWidth = 1.5; g.beginPath(); g.moveTo(x(S.frame), 0); g.lineTo(x(S.frame), h); g.stroke();
}

let lastSeek = 0;
function setTimelineFrame(f, tellServer) {
  const tl = S.timeline; if (!tl) return;
  f = Math.max(0, Math.min(tl.times.length - 1, f | 0));
  S.frame = f;
  $('scrub').value = f;
  $('tlabel').textContent = `${f} / ${tl.times.length - 1} · ${tl.times[f].toFixed(2)} s`;
  if (tellServer) {
    setWeightsLocal(tl.weights[f]);
    S.mask = fitMask(S.weights); S.markers = tl.markers ? tl.markers[f] : null; updateOverlay();
    const now = performance.now();
    if (now - lastSeek > 50 && !S.playing) { lastSeek = now; send({ type: 'seek', frame: f }); }
  }
  drawCurves();
}

let playT0 = 0, playFrom = 0;
function togglePlay() {
  S.playing = !S.playing; $('play').textContent = S.playing ? '❚❚' : '▶';
  if (S.playing) { playT0 = performance.now(); playFrom = S.timeline.times[S.frame] || 0; if (S.frame >= S.timeline.times.length - 1) playFrom = S.timeline.times[0]; }
  else send({ type: 'seek', frame: S.frame });
}

function playStep() {
  const tl = S.timeline, t = playFrom + (performance.now() - playT0) / 1000;
  let f = S.frame; while (f < tl.times.length - 1 && tl.times[f + 1] <= t) f++;
  if (f >= tl.times.length - 1 && t > tl.times[tl.times.length - 1]) { togglePlay(); }
  setTimelineFrame(f, true);
}

// ---------------------------------------------------------------- start
async function main() {
  try {
    const hello = await (await fetch('/api/hello')).json();
    S.hello = hello; S.names = hello.names; S.lo = hello.lo; S.hi = hello.hi; S.gains = hello.gains;
    S.weights = Float64Array.from(hello.weights || hello.names.map(() => 0));
    S.mask = hello.mask || hello.bound_points;
    $('charname').textContent = `${hello.names.length} expressions · ${hello.markers.length} markers`;
    buildPanel();
    // without WebGL the page says so over the empty view; the panel, feed and timeline still work
    const why = webglMissing();
    S.webgl = !why;
    if (why) showNoWebGL(why);
    else {
      await setupScene();
      $('view').addEventListener('webglcontextlost', () => showNoWebGL('the WebGL context was lost (GPU reset or out of memory); reload the page'));
      setupDrag();
    }
    showKeys(hello.keys || []);
    if (hello.drag_strength) showStrength(hello.drag_strength);
    setWeightsLocal(S.weights); updateOverlay();
    await setupTimeline();
    if (hello.ws) connect(hello.ws);
    S.ready = S.webgl;
    if (S.webgl) { status('ready'); requestAnimationFrame(loop); }
    resolveReady(S.webgl);
  } catch (e) {
    S.error = String(e && e.stack || e); status(`error: ${e}`); console.error(e);
    if (/webgl/i.test(String(e))) showNoWebGL(String(e && e.message || e));
    resolveReady(false);
  }
}
main();
