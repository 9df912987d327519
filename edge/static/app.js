// edge viewer: edge/info → topics and topologies; MQTT over WebSockets → corrected SKEL/1
// frames; three.js → every body in 3-D, joints coloured by state, with an optional raw overlay.
//
// Everything is served by the appliance itself (vendor/ is built by scripts/build-viewer), and the
// broker is ws://<this page's host>:<ws_port from /config.json>, so the page needs no setup.
//
// The overlay's data-* attributes (data-bodies, data-rate, data-tracked, …) mirror what is drawn,
// for tests and for anyone curious; tests/test_viewer.py reads them from headless Chromium.

import * as THREE from './vendor/three.min.js';
import mqtt from './vendor/mqtt.min.js';
import { countStates, indexTopologies, parse, topicPattern, LETTERS } from './skel.js';

// Colours as in the paper's figures: tracked white, fitted blue, estimated red, inferred grey.
const STATE_COLOR = ['#000000', '#8b93a1', '#ffffff', '#3b82f6', '#ef4444']; // by code N I T F E
const RAW_COLOR = ['#000000', '#b45309', '#f59e0b', '#f59e0b', '#f59e0b'];
const BONE_COLOR = '#9ca3af';
const STALE_MS = 1000; // a stream silent this long is no longer drawn
const RATE_WINDOW_MS = 2000; // rates are measured over this window
const OVERLAY_MS = 250; // DOM overlay refresh period
const BESIDE_GAP = 0.8; // "beside": the raw bodies go this far right of the corrected ones, m
const JOINT_R = 0.03, BONE_R = 0.012, RAW_SCALE = 0.6; // m

const overlay = document.getElementById('overlay');
const $ = (id) => document.getElementById(id);

// ---- streams -----------------------------------------------------------------------------

/** Arrival times over the last RATE_WINDOW_MS and the newest payload of one topic. */
class Stream {
  constructor() {
    this.arrivals = [];
    this.text = null;
    this.dirty = false;
    this.frames = 0;
    this.frame = null; // the newest parsed frame (parsed lazily, once per render)
  }

  push(text, now) {
    this.text = text;
    this.dirty = true;
    this.frames++;
    this.arrivals.push(now);
    while (this.arrivals.length && now - this.arrivals[0] > RATE_WINDOW_MS) this.arrivals.shift();
  }

  /** Messages per second over the window: (n − 1) intervals over their span. */
  rate(now) {
    const a = this.arrivals;
    while (a.length && now - a[0] > RATE_WINDOW_MS) a.shift();
    if (a.length < 2) return 0;
    return ((a.length - 1) * 1000) / (a[a.length - 1] - a[0]);
  }

  age(now) {
    return this.arrivals.length ? now - this.arrivals[this.arrivals.length - 1] : Infinity;
  }

  latest(topologies) {
    if (this.dirty && !state.paused) {
      this.dirty = false;
      this.frame = parse(this.text, topologies) || this.frame;
    }
    return this.frame;
  }
}

const state = {
  cfg: null,
  info: null,
  topologies: {},
  patterns: null, // {corrected: RegExp, raw: RegExp}
  subscribed: new Set(),
  sensors: new Map(), // name → {corrected: Stream, raw: Stream}
  status: null,
  connected: false,
  raw: false,
  beside: false,
  paused: false, // keep drawing the frames shown, ignore newer ones (rates still update)
  floor: null, // display floor height in camera space, m (the lowest foot, smoothed)
};

function sensor(name) {
  let s = state.sensors.get(name);
  if (!s) {
    s = { corrected: new Stream(), raw: new Stream() };
    state.sensors.set(name, s);
  }
  return s;
}

// ---- MQTT --------------------------------------------------------------------------------

const decoder = new TextDecoder();
let client = null;

function setSubscriptions(wanted) {
  if (!client || !state.connected) return;
  for (const t of state.subscribed) {
    if (!wanted.has(t)) client.unsubscribe(t);
  }
  const add = [...wanted].filter((t) => !state.subscribed.has(t));
  if (add.length) client.subscribe(add, { qos: 0 });
  state.subscribed = new Set(wanted);
}

function wantedTopics() {
  const want = new Set([state.cfg.info_topic]);
  const topics = state.info && state.info.topics;
  if (topics) {
    if (topics.status) want.add(topics.status);
    want.add(topics.corrected);
    if (state.raw && topics.raw) want.add(topics.raw);
  }
  return want;
}

function applyInfo(info) {
  if (!info || !info.topics || !info.topologies) return;
  state.info = info;
  state.topologies = indexTopologies(info.topologies);
  state.patterns = {
    corrected: topicPattern(info.topics.corrected),
    raw: info.topics.raw ? topicPattern(info.topics.raw) : null,
  };
  for (const s of state.sensors.values()) {
    s.corrected.dirty = s.corrected.text !== null;
    s.raw.dirty = s.raw.text !== null;
  }
  $('version').textContent = `${info.version || ''} · ${info.format || ''} · ${info.rate || '?'} Hz`;
  overlay.dataset.info = 'true';
  showMessage('');
  setSubscriptions(wantedTopics());
}

function onMessage(topic, payload) {
  const now = performance.now();
  if (topic === state.cfg.info_topic) {
    try {
      applyInfo(JSON.parse(decoder.decode(payload)));
    } catch (err) {
      console.warn('edge viewer: bad edge/info', err);
    }
    return;
  }
  const topics = state.info && state.info.topics;
  if (!topics) return;
  if (topic === topics.status) {
    try {
      state.status = JSON.parse(decoder.decode(payload));
    } catch {
      state.status = null;
    }
    return;
  }
  let m = state.patterns.raw && topic.match(state.patterns.raw);
  if (m) {
    if (state.raw) sensor(m[1] || topic).raw.push(decoder.decode(payload), now);
    return;
  }
  m = topic.match(state.patterns.corrected);
  if (m) sensor(m[1] || topic).corrected.push(decoder.decode(payload), now);
}

async function connect() {
  try {
    const res = await fetch('config.json', { cache: 'no-store' });
    state.cfg = await res.json();
  } catch (err) {
    showMessage(`cannot read /config.json from the appliance (${err})`);
    return;
  }
  if (!state.cfg.ws_port) {
    showMessage('MQTT over WebSockets is off on the appliance (broker.ws_port = 0).');
    return;
  }
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  const url = `${scheme}://${location.hostname}:${state.cfg.ws_port}${state.cfg.ws_path || '/mqtt'}`;
  const id = 'edge-viewer-' + Math.random().toString(16).slice(2, 10);
  client = mqtt.connect(url, {
    clientId: id, protocolVersion: 4, clean: true, keepalive: 30, reconnectPeriod: 2000,
    connectTimeout: 5000, resubscribe: false,
  });
  client.on('connect', () => {
    state.connected = true;
    state.subscribed = new Set();
    setSubscriptions(wantedTopics());
    showMessage(state.info ? '' : 'connected; waiting for edge/info…');
  });
  client.on('close', () => {
    state.connected = false;
  });
  client.on('error', (err) => showMessage(`MQTT: ${err.message || err}`));
  client.on('message', onMessage);
}

function showMessage(text) {
  const el = $('message');
  el.textContent = text;
  el.hidden = !text;
}

// ---- the scene ---------------------------------------------------------------------------

let renderer = null, scene = null, camera = null, controls = null, hud = null, grid = null;
const sphere = new THREE.SphereGeometry(1, 12, 8);
const cylinder = new THREE.CylinderGeometry(1, 1, 1, 8, 1, true);
const jointMaterial = new THREE.MeshBasicMaterial({ color: '#ffffff' });
const boneMaterial = new THREE.MeshLambertMaterial({ color: BONE_COLOR });
const rawJointMaterial = new THREE.MeshBasicMaterial({ color: '#ffffff', transparent: true,
                                                       opacity: 0.85 });
const rawBoneMaterial = new THREE.MeshBasicMaterial({ color: RAW_COLOR[2], transparent: true,
                                                      opacity: 0.6 });

/** One drawn body: instanced joint spheres and bone cylinders, reused frame after frame. */
class BodyView {
  constructor(topo, raw) {
    this.topo = topo;
    this.raw = raw;
    const J = topo.joints.length, B = topo.bones.length;
    this.joints = new THREE.InstancedMesh(sphere, raw ? rawJointMaterial : jointMaterial, J);
    this.bones = new THREE.InstancedMesh(cylinder, raw ? rawBoneMaterial : boneMaterial, B);
    this.joints.frustumCulled = this.bones.frustumCulled = false;
    this.joints.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    this.bones.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    this.group = new THREE.Group();
    this.group.add(this.joints, this.bones);
    this.pos = new Float32Array(J * 3);
    this.lastState = new Int16Array(J).fill(-1);
  }

  update(body, floor, dx) {
    const { joints, bones, pos, topo } = this;
    const J = topo.joints.length;
    const r = JOINT_R * (this.raw ? RAW_SCALE : 1);
    const m = _m, q = _q, v = _v, s = _s;
    for (let j = 0; j < J; j++) {
      // Kinect camera space → display: turn 180° about y to face the person, floor at y = 0.
      pos[3 * j] = -body.xyz[3 * j] + dx;
      pos[3 * j + 1] = body.xyz[3 * j + 1] - floor;
      pos[3 * j + 2] = -body.xyz[3 * j + 2];
      const code = body.state[j];
      v.set(pos[3 * j], pos[3 * j + 1], pos[3 * j + 2]);
      s.setScalar(code === 0 ? 0 : r); // N: not drawn
      m.compose(v, _q0, s);
      joints.setMatrixAt(j, m);
      if (code !== this.lastState[j]) {
        joints.setColorAt(j, _c.set((this.raw ? RAW_COLOR : STATE_COLOR)[code]));
        this.lastState[j] = code;
      }
    }
    topo.bones.forEach(([p, c], b) => {
      const visible = body.state[p] !== 0 && body.state[c] !== 0;
      _a.fromArray(pos, 3 * p);
      _b.fromArray(pos, 3 * c);
      const len = _a.distanceTo(_b);
      if (!visible || len < 1e-6) {
        s.setScalar(0);
        m.compose(_a, _q0, s);
      } else {
        v.addVectors(_a, _b).multiplyScalar(0.5);
        q.setFromUnitVectors(_up, _d.subVectors(_b, _a).divideScalar(len));
        const br = BONE_R * (this.raw ? RAW_SCALE : 1);
        s.set(br, len, br);
        m.compose(v, q, s);
      }
      bones.setMatrixAt(b, m);
    });
    joints.instanceMatrix.needsUpdate = true;
    bones.instanceMatrix.needsUpdate = true;
    if (joints.instanceColor) joints.instanceColor.needsUpdate = true;
  }

  dispose() {
    this.joints.dispose();
    this.bones.dispose();
  }
}

const _m = new THREE.Matrix4(), _q = new THREE.Quaternion(), _q0 = new THREE.Quaternion();
const _v = new THREE.Vector3(), _s = new THREE.Vector3(), _a = new THREE.Vector3();
const _b = new THREE.Vector3(), _d = new THREE.Vector3(), _up = new THREE.Vector3(0, 1, 0);
const _c = new THREE.Color();

const views = new Map(); // "<c|r>/<sensor>/<body id>" → BodyView

function initScene() {
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true });
  } catch (err) {
    overlay.dataset.webgl = 'unavailable';
    showMessage(`WebGL is not available here (${err.message || err}); the overlay still updates.`);
    return false;
  }
  overlay.dataset.webgl = 'ok';
  renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
  renderer.setSize(window.innerWidth, window.innerHeight);
  renderer.xr.enabled = true;
  renderer.xr.setReferenceSpaceType('local-floor');
  $('scene').appendChild(renderer.domElement);

  scene = new THREE.Scene();
  scene.background = new THREE.Color('#0f1115');
  scene.add(new THREE.HemisphereLight('#ffffff', '#374151', 2.2));
  const sun = new THREE.DirectionalLight('#ffffff', 1.2);
  sun.position.set(2, 4, 3);
  scene.add(sun);

  // The floor grid around where people stand (1–4.5 m from the sensor), and the sensor itself.
  grid = new THREE.GridHelper(8, 16, '#4b5563', '#1f2937');
  grid.position.set(0, 0, -2.5);
  scene.add(grid);
  const kinect = new THREE.Mesh(new THREE.BoxGeometry(0.25, 0.07, 0.07),
                                new THREE.MeshLambertMaterial({ color: '#374151' }));
  kinect.name = 'sensor';
  scene.add(kinect);

  camera = new THREE.PerspectiveCamera(60, window.innerWidth / window.innerHeight, 0.05, 50);
  camera.position.set(0.9, 1.9, 1.4);
  controls = new THREE.OrbitControls(camera, renderer.domElement);
  controls.target.set(0.2, 0.9, -2.7);
  controls.enableDamping = true;
  controls.update();

  hud = makeHud();
  scene.add(hud.mesh);

  window.addEventListener('resize', () => {
    camera.aspect = window.innerWidth / window.innerHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(window.innerWidth, window.innerHeight);
  });
  return true;
}

/** In VR the DOM overlay is invisible: the same numbers on a small panel in the scene. */
function makeHud() {
  const canvas = document.createElement('canvas');
  canvas.width = 512;
  canvas.height = 192;
  const texture = new THREE.CanvasTexture(canvas);
  texture.colorSpace = THREE.SRGBColorSpace;
  const mesh = new THREE.Mesh(new THREE.PlaneGeometry(0.6, 0.225),
                              new THREE.MeshBasicMaterial({ map: texture, transparent: true }));
  mesh.position.set(-0.9, 1.5, -1.6);
  mesh.rotation.y = 0.5;
  mesh.visible = false;
  return {
    mesh,
    draw(lines) {
      const g = canvas.getContext('2d');
      g.clearRect(0, 0, canvas.width, canvas.height);
      g.fillStyle = 'rgba(17,20,27,0.8)';
      g.fillRect(0, 0, canvas.width, canvas.height);
      g.fillStyle = '#e5e7eb';
      g.font = '28px system-ui, sans-serif';
      lines.slice(0, 5).forEach((line, k) => g.fillText(line, 16, 40 + 34 * k));
      texture.needsUpdate = true;
    },
  };
}

// ---- one display frame -------------------------------------------------------------------

let lastOverlay = 0;
let framed = false; // the camera was aimed at the first bodies

/** The lowest joint of the corrected bodies (camera-space y), tracking down fast and up slowly. */
function updateFloor(bodies) {
  let low = Infinity;
  for (const b of bodies) {
    for (let j = 0; j < b.state.length; j++) {
      if (b.state[j] !== 0) low = Math.min(low, b.xyz[3 * j + 1]);
    }
  }
  if (!Number.isFinite(low)) return;
  const f = state.floor;
  // floor ← floor + k (low − floor), k = 0.5 going down, 0.01 going up (a jump is not the floor)
  state.floor = f === null ? low : f + (low < f ? 0.5 : 0.01) * (low - f);
}

function tick() {
  const now = performance.now();
  const used = new Set();
  const drawn = []; // corrected bodies drawn this frame
  const raws = []; // raw bodies drawn this frame (raw overlay on)
  const rows = [];
  for (const [name, s] of [...state.sensors.entries()].sort()) {
    const live = s.corrected.age(now) < STALE_MS;
    const frame = live ? s.corrected.latest(state.topologies) : null;
    const bodies = frame ? frame.bodies.filter((b) => !b.lost) : [];
    rows.push({ name, s, frame, bodies, live });
    drawn.push(...bodies.map((b) => ({ name, frame, body: b })));
    if (state.raw && s.raw.age(now) < STALE_MS) {
      const rf = s.raw.latest(state.topologies);
      for (const b of rf ? rf.bodies : []) {
        if (!b.lost) raws.push({ name, frame: rf, body: b });
      }
    }
  }
  updateFloor(drawn.map((d) => d.body));
  if (!framed && drawn.length && controls) frame(drawn);
  for (const d of drawn) draw(`c/${d.name}/${d.body.id}`, d.frame.topo, d.body, false, used, 0);
  const dx = state.beside ? besideOffset(drawn, raws) : 0;
  for (const d of raws) draw(`r/${d.name}/${d.body.id}`, d.frame.topo, d.body, true, used, dx);
  for (const [key, view] of views) {
    if (!used.has(key)) {
      if (scene) scene.remove(view.group);
      view.dispose();
      views.delete(key);
    }
  }
  if (now - lastOverlay >= OVERLAY_MS) {
    lastOverlay = now;
    updateOverlay(now, rows, drawn, raws.length);
  }
  if (renderer) {
    controls.update();
    renderer.render(scene, camera);
  }
}

/** Once, when the first bodies appear: aim the desktop camera at them from 3 m. */
function frame(drawn) {
  framed = true;
  let x = 0, z = 0, n = 0;
  for (const { body } of drawn) {
    for (let j = 0; j < body.state.length; j++) {
      if (!body.state[j]) continue;
      x -= body.xyz[3 * j]; // display x = −x
      z -= body.xyz[3 * j + 2]; // display z = −z
      n++;
    }
  }
  if (!n) return;
  controls.target.set(x / n, 0.9, z / n);
  grid.position.set(x / n, 0, z / n);
  camera.position.set(x / n + 0.8, 1.6, z / n + 3.0);
  controls.update();
}

/** Display x shift that puts every raw body to the right of every corrected one. */
function besideOffset(drawn, raws) {
  // display x = −camera x: the corrected group's right edge is −min(x), the raw's left is −max(x)
  let cMin = Infinity, rMax = -Infinity;
  for (const d of drawn) cMin = Math.min(cMin, minX(d.body));
  for (const d of raws) rMax = Math.max(rMax, maxX(d.body));
  if (!Number.isFinite(cMin) || !Number.isFinite(rMax)) return BESIDE_GAP;
  return rMax - cMin + BESIDE_GAP;
}

function minX(body) {
  let v = Infinity;
  for (let j = 0; j < body.state.length; j++) if (body.state[j]) v = Math.min(v, body.xyz[3 * j]);
  return v;
}

function maxX(body) {
  let v = -Infinity;
  for (let j = 0; j < body.state.length; j++) if (body.state[j]) v = Math.max(v, body.xyz[3 * j]);
  return v;
}

function draw(key, topoName, body, raw, used, dx) {
  used.add(key);
  if (!scene) return;
  const topo = state.topologies[topoName];
  let view = views.get(key);
  if (!view || view.topo !== topo) {
    if (view) {
      scene.remove(view.group);
      view.dispose();
    }
    view = new BodyView(topo, raw);
    views.set(key, view);
    scene.add(view.group);
  }
  view.update(body, state.floor || 0, dx);
}

function updateOverlay(now, rows, drawn, rawBodies) {
  const counts = countStates(drawn.map((d) => d.body));
  let total = 0;
  const tbody = $('sensors').tBodies[0];
  const hudLines = [];
  rows.forEach((row, k) => {
    const rate = row.s.corrected.rate(now);
    const age = row.s.corrected.age(now);
    if (row.live) total += rate;
    let tr = tbody.rows[k];
    if (!tr) {
      tr = tbody.insertRow();
      for (let c = 0; c < 4; c++) tr.insertCell();
    }
    const inHz = state.status && state.status.sensors && state.status.sensors[row.name];
    tr.dataset.sensor = row.name;
    tr.dataset.rate = rate.toFixed(1);
    tr.dataset.bodies = String(row.bodies.length);
    tr.dataset.age = Number.isFinite(age) ? age.toFixed(0) : '';
    tr.dataset.seq = row.frame ? String(row.frame.seq) : '';
    tr.className = row.live ? '' : 'stale';
    tr.cells[0].textContent = row.name;
    tr.cells[1].textContent = `${rate.toFixed(1)} Hz`;
    tr.cells[1].title = inHz ? `raw in: ${inHz.in_hz} Hz` : '';
    tr.cells[2].textContent = String(row.bodies.length);
    tr.cells[3].textContent = Number.isFinite(age) ? formatAge(age) : '–';
    hudLines.push(`${row.name}: ${rate.toFixed(1)} Hz, ${row.bodies.length} bodies, ` +
                  (Number.isFinite(age) ? formatAge(age) : '–'));
  });
  while (tbody.rows.length > rows.length) tbody.deleteRow(-1);

  const d = overlay.dataset;
  d.connected = String(state.connected);
  d.bodies = String(drawn.length);
  d.rate = total.toFixed(1);
  d.frames = String(rows.reduce((n, r) => n + r.s.corrected.frames, 0));
  d.views = String(views.size); // body views in the scene (corrected + raw)
  d.raw = state.raw ? 'on' : 'off';
  d.rawBodies = String(state.raw ? rawBodies : 0);
  d.tracked = String(counts.T);
  d.inferred = String(counts.I);
  d.fitted = String(counts.F);
  d.estimated = String(counts.E);
  for (const key of ['tracked', 'inferred', 'fitted', 'estimated']) $(`n-${key}`).textContent = d[key];

  const online = state.status ? state.status.online !== false : true;
  $('link').textContent = !state.connected ? 'offline' : !online ? 'daemon offline' : 'live';
  if (hud) {
    hud.mesh.visible = renderer.xr.isPresenting;
    if (hud.mesh.visible) {
      hud.draw([`edge · ${drawn.length} bodies · ${total.toFixed(1)} Hz`, ...hudLines,
                `T ${counts.T}  I ${counts.I}  F ${counts.F}  E ${counts.E}`]);
    }
  }
}

function formatAge(ms) {
  return ms < 1000 ? `${ms.toFixed(0)} ms` : `${(ms / 1000).toFixed(1)} s`;
}

// ---- controls: raw overlay and VR --------------------------------------------------------

function initControls() {
  const rawToggle = $('raw-toggle');
  const beside = $('raw-beside');
  rawToggle.addEventListener('change', () => {
    state.raw = rawToggle.checked;
    if (!state.raw) for (const s of state.sensors.values()) s.raw = new Stream();
    setSubscriptions(wantedTopics());
  });
  beside.addEventListener('change', () => {
    state.beside = beside.checked;
  });
  const pause = $('pause');
  pause.addEventListener('change', () => {
    state.paused = pause.checked;
    overlay.dataset.paused = String(state.paused);
  });
  state.raw = rawToggle.checked;
  state.beside = beside.checked;
  state.paused = pause.checked;
  initVr($('vr-button'));
}

function initVr(button) {
  const unsupported = (why, label) => {
    button.disabled = true;
    button.textContent = label;
    button.title = why;
    button.dataset.state = 'unsupported';
  };
  if (!renderer) return unsupported('WebGL is not available', 'VR unavailable');
  if (!('xr' in navigator)) {
    if (!window.isSecureContext) {
      return unsupported('WebXR needs a secure origin: https, localhost, or the browser\'s ' +
                         '"insecure origins treated as secure" setting (docs/viewer.md)',
                         'VR needs a secure origin');
    }
    return unsupported('this browser has no WebXR', 'VR not supported');
  }
  navigator.xr.isSessionSupported('immersive-vr').then((ok) => {
    if (!ok) return unsupported('no immersive-vr session on this device', 'VR not supported');
    button.disabled = false;
    button.textContent = 'Enter VR';
    button.dataset.state = 'ready';
    let session = null;
    button.addEventListener('click', async () => {
      if (session) return session.end();
      session = await navigator.xr.requestSession('immersive-vr', {
        optionalFeatures: ['local-floor', 'bounded-floor'],
      });
      session.addEventListener('end', () => {
        session = null;
        button.textContent = 'Enter VR';
        button.dataset.state = 'ready';
      });
      await renderer.xr.setSession(session);
      button.textContent = 'Exit VR';
      button.dataset.state = 'presenting';
    });
  }, () => unsupported('WebXR session check failed', 'VR not supported'));
}

// ---- start -------------------------------------------------------------------------------

if (initScene()) {
  renderer.setAnimationLoop(tick); // also drives the XR frame loop
} else {
  setInterval(tick, 1000 / 60);
}
initControls();
connect();

/** For tests and the console: the display positions of one joint of every drawn body. */
window.edgeViewer = {
  snapshot(joint = 'SpineBase') {
    const out = [];
    for (const [key, view] of views) {
      const j = view.topo.index.get(joint);
      if (j !== undefined) out.push({ key, xyz: Array.from(view.pos.slice(3 * j, 3 * j + 3)) });
    }
    return out;
  },
  /** Joints drawn per colour (#rrggbb) in the corrected (or raw) views, read off the meshes. */
  colorCounts(raw = false) {
    const out = {};
    for (const view of views.values()) {
      if (view.raw !== raw || !view.joints.instanceColor) continue;
      for (let j = 0; j < view.lastState.length; j++) {
        if (view.lastState[j] <= 0) continue; // N joints are not drawn
        const hex = '#' + view.joints.getColorAt(j, _c).getHexString();
        out[hex] = (out[hex] || 0) + 1;
      }
    }
    return out;
  },
  colors: { state: Object.fromEntries([...LETTERS].map((l, k) => [l, STATE_COLOR[k]])),
            raw: Object.fromEntries([...LETTERS].map((l, k) => [l, RAW_COLOR[k]])) },
};
