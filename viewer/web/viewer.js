// rhpipe's blendshape viewer: the GLBs `rhpipe view` exported, driven by sliders, side by side
// per method, as a grid of identities, or playing an animated GLB. One WebGL renderer draws
// every cell with a scissor (a page gets ~16 WebGL contexts). `manifest.json`, written
// beside this file, lists the vocabulary, methods, identities, targets and animations.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const manifest = await (await fetch('manifest.json')).json();
const params = new URLSearchParams(location.search);
const $ = (id) => document.getElementById(id);
const targets = manifest.vocabulary.targets;

const canvas = $('view');
// preserveDrawingBuffer: screenshots (and tests) read the canvas after it was drawn.
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(1);
renderer.setScissorTest(true);
const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 100);
camera.position.set(0, 0, 2.6);
const controls = new OrbitControls(camera, canvas);
controls.addEventListener('change', () => requestRender());

const loader = new GLTFLoader();
const loads = []; // {url, ms, bytes}: what `rhpipe bench view` reports
const loaded = new Map(); // url -> Promise<gltf>
function load(url) {
  if (!loaded.has(url)) {
    const start = performance.now();
    loaded.set(url, loader.loadAsync(url).then((gltf) => {
      displayColours(gltf.scene);
      const entry = performance.getEntriesByName(new URL(url, location.href).href).pop();
      loads.push({ url, ms: performance.now() - start, bytes: entry ? entry.encodedBodySize || entry.transferSize : null });
      return gltf;
    }));
  }
  return loaded.get(url);
}

// rhpipe's meshes carry colours as its renderer draws them (display values, like the
// texture's sRGB texels: the contact sheets), while three.js reads glTF's COLOR_0 as linear;
// converting them here makes vertex-coloured heads look as they do in the report.
function displayColours(scene) {
  scene.traverse((o) => {
    const colours = o.isMesh && o.geometry.attributes.color;
    if (!colours || o.geometry.userData.displayColours) return;
    const c = new THREE.Color();
    for (let i = 0; i < colours.count; i++) {
      c.setRGB(colours.getX(i), colours.getY(i), colours.getZ(i), THREE.SRGBColorSpace);
      colours.setXYZ(i, c.r, c.g, c.b);
    }
    o.geometry.userData.displayColours = true;
  });
}

const state = {
  mode: params.get('mode') || 'compare',
  identity: params.get('identity') || manifest.identities[0]?.id,
  method: params.get('method') || manifest.methods[0],
  animation: params.get('animation') || manifest.animations[0]?.name || '',
  weights: Object.fromEntries(targets.map((t) => [t, 0])),
  selected: null, // the expression whose target reconstruction the compare row shows
  cellCount: Number(params.get('cells')) || 0, // grid: repeat identities up to this many cells
  time: Number(params.get('t')) || 0,
  playing: false,
  speed: 1,
};
for (const pair of (params.get('weights') || '').split(',').filter(Boolean)) {
  const [name, value] = pair.split(':');
  if (name in state.weights) state.weights[name] = Number(value);
}
if (params.get('preset')) applyPreset(params.get('preset'));

let cells = []; // {scene, root, meshes, label, url, mixer, clip}

function lights(scene) {
  scene.add(new THREE.HemisphereLight(0xffffff, 0x666666, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 2.2);
  sun.position.set(1, 2, 3);
  scene.add(sun);
}

let shown = new Set(); // the glTF scenes already in a cell of this layout

async function makeCell(url, label, withAnimation = false) {
  const gltf = await load(url);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xffffff);
  lights(scene);
  // A file shown twice (a grid with more cells than identities) gets a copy: an object has
  // one parent. Geometry and materials are shared; morph weights are the copy's own.
  const root = shown.has(gltf.scene) ? gltf.scene.clone() : gltf.scene;
  shown.add(gltf.scene);
  scene.add(root);
  const meshes = [];
  root.traverse((o) => { if (o.isMesh) meshes.push(o); });
  const cell = { scene, root, meshes, label, url, mixer: null, clip: null };
  if (withAnimation && gltf.animations.length) {
    cell.mixer = new THREE.AnimationMixer(root);
    cell.clip = gltf.animations[0];
    cell.mixer.clipAction(cell.clip).play();
  }
  return cell;
}

function identityEntry(id) {
  return manifest.identities.find((i) => i.id === id) || manifest.identities[0];
}

async function buildCells() {
  const entry = identityEntry(state.identity);
  let wanted;
  if (state.mode === 'grid') {
    const withMethod = manifest.identities.filter((i) => i.methods[state.method]);
    const count = state.cellCount || withMethod.length;
    wanted = Array.from({ length: count }, (_, k) => {
      const i = withMethod[k % withMethod.length];
      return [i.methods[state.method], `${i.id} · ${state.method}`, false];
    });
  } else if (state.mode === 'playback') {
    const chosen = state.animation === 'all' ? manifest.animations : manifest.animations.filter((a) => a.name === state.animation);
    wanted = chosen.map((a) => [a.file, a.name, true]);
  } else {
    wanted = manifest.methods.filter((m) => entry.methods[m]).map((m) => [entry.methods[m], `${entry.id} · ${m}`, false]);
    const expression = state.selected || manifest.vocabulary.neutral;
    if (entry.targets[expression]) wanted.push([entry.targets[expression], `${entry.id} · target: ${expression}`, false]);
  }
  shown = new Set();
  wanted.forEach(([url]) => load(url)); // fetch in parallel, build in order
  const made = [];
  for (const [url, label, animated] of wanted) made.push(await makeCell(url, label, animated));
  cells = made;
  applyWeights();
  seek(state.time);
  layoutLabels();
  render();
}

function applyWeights() {
  for (const cell of cells) {
    if (cell.mixer) continue; // an animation drives its own weights
    for (const mesh of cell.meshes) {
      if (!mesh.morphTargetDictionary) continue;
      for (const [name, w] of Object.entries(state.weights)) {
        const index = mesh.morphTargetDictionary[name];
        if (index !== undefined) mesh.morphTargetInfluences[index] = w;
      }
    }
  }
  for (const t of targets) {
    const slider = $(`w-${t}`);
    if (slider) { slider.value = state.weights[t]; slider.nextElementSibling.value = state.weights[t].toFixed(2); }
  }
}

function grid(count) {
  const columns = Math.max(1, Math.ceil(Math.sqrt(count)));
  return [columns, Math.max(1, Math.ceil(count / columns))];
}

// Cell k's rectangle in canvas pixels, origin top-left: [x, y, width, height].
function rect(k) {
  const width = canvas.clientWidth, height = canvas.clientHeight;
  const [columns, rows] = state.mode === 'compare' ? [cells.length, 1] : grid(cells.length);
  const w = Math.floor(width / columns), h = Math.floor(height / rows);
  return [(k % columns) * w, Math.floor(k / columns) * h, w, h];
}

function layoutLabels() {
  const box = $('labels');
  box.replaceChildren(...cells.map((cell, k) => {
    const [x, y] = rect(k);
    const div = document.createElement('div');
    div.textContent = cell.label;
    div.style.left = `${x + 4}px`;
    div.style.top = `${y + 4}px`;
    return div;
  }));
}

// The camera for a w x h cell: 30° of view across its narrower side, so the unit-extent
// canonical head fits a tall cell as well as a wide one.
function fit(w, h) {
  camera.aspect = w / h;
  const half = Math.tan(THREE.MathUtils.degToRad(15));
  camera.fov = THREE.MathUtils.radToDeg(2 * Math.atan(camera.aspect >= 1 ? half : half / camera.aspect));
  camera.updateProjectionMatrix();
}

function render() {
  const width = canvas.clientWidth, height = canvas.clientHeight;
  if (canvas.width !== width || canvas.height !== height) renderer.setSize(width, height, false);
  renderer.setScissor(0, 0, width, height);
  renderer.setViewport(0, 0, width, height);
  renderer.setClearColor(0xffffff);
  renderer.clear();
  cells.forEach((cell, k) => {
    const [x, y, w, h] = rect(k);
    const bottom = height - y - h; // WebGL's origin is bottom-left
    renderer.setViewport(x, bottom, w, h);
    renderer.setScissor(x, bottom, w, h);
    fit(w, h);
    renderer.render(cell.scene, camera);
  });
}

let pending = false;
function requestRender() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; render(); });
}

function duration() {
  return Math.max(0, ...cells.filter((c) => c.clip).map((c) => c.clip.duration));
}

function seek(t) {
  state.time = Math.min(Math.max(0, t), duration());
  for (const cell of cells) if (cell.mixer) cell.mixer.setTime(state.time);
  $('scrub').max = duration() || 1;
  $('scrub').value = state.time;
  $('clock').textContent = `${state.time.toFixed(2)} s`;
}

let last = null;
function tick(now) {
  if (!state.playing) { last = null; return; }
  if (last !== null) {
    let t = state.time + ((now - last) / 1000) * state.speed;
    if (t > duration()) t = 0;
    seek(t);
    render();
  }
  last = now;
  requestAnimationFrame(tick);
}

function applyPreset(name) {
  for (const t of targets) state.weights[t] = 0;
  if (name in state.weights) state.weights[name] = 1;
  state.selected = name in state.weights ? name : null;
}

function screenshot() {
  render();
  return canvas.toDataURL('image/png');
}

// The controls.
function controlsUi() {
  $('run').textContent = manifest.run;
  for (const [id, values] of [['identity', manifest.identities.map((i) => i.id)], ['method', manifest.methods],
    ['animation', [...manifest.animations.map((a) => a.name), ...(manifest.animations.length > 1 ? ['all'] : [])]]]) {
    $(id).replaceChildren(...values.map((v) => new Option(v, v)));
  }
  $('preset').append(...targets.map((t) => new Option(`${t} at 1`, t)));
  $('sliders').replaceChildren(...targets.map((t) => {
    const label = document.createElement('label');
    label.innerHTML = `<span>${t}</span><input type="range" id="w-${t}" min="0" max="1" step="0.01"><output></output>`;
    label.querySelector('input').addEventListener('input', (e) => {
      state.weights[t] = Number(e.target.value);
      const reselected = state.selected !== t;
      state.selected = t;
      $('preset').value = '';
      applyWeights();
      // The compare row shows the moved expression's target reconstruction.
      if (state.mode === 'compare' && reselected) buildCells(); else requestRender();
    });
    return label;
  }));
  $('mode').value = state.mode;
  $('identity').value = state.identity;
  $('method').value = state.method;
  $('animation').value = state.animation;
  const show = () => {
    $('identity-field').hidden = state.mode !== 'compare';
    $('method-field').hidden = state.mode !== 'grid';
    $('weights-field').hidden = state.mode === 'playback';
    $('playback-field').hidden = state.mode !== 'playback';
  };
  show();
  $('mode').onchange = (e) => { state.mode = e.target.value; show(); buildCells(); };
  $('identity').onchange = (e) => { state.identity = e.target.value; buildCells(); };
  $('method').onchange = (e) => { state.method = e.target.value; buildCells(); };
  $('animation').onchange = (e) => { state.animation = e.target.value; buildCells(); };
  $('preset').onchange = (e) => { applyPreset(e.target.value); applyWeights(); buildCells(); };
  $('reset').onclick = () => { applyPreset(''); applyWeights(); buildCells(); };
  $('play').onclick = () => {
    state.playing = !state.playing;
    $('play').textContent = state.playing ? 'Pause' : 'Play';
    if (state.playing) requestAnimationFrame(tick);
  };
  $('scrub').oninput = (e) => { seek(Number(e.target.value)); render(); };
  $('speed').onchange = (e) => { state.speed = Number(e.target.value); };
  $('shot').onclick = () => {
    const a = document.createElement('a');
    a.href = screenshot();
    a.download = `rhpipe-${state.mode}-${state.identity}.png`;
    a.click();
  };
  addEventListener('resize', () => { layoutLabels(); requestRender(); });
}

controlsUi();
const started = performance.now();
await buildCells();
const firstFrameMs = performance.now() - started;

// What tests and `rhpipe bench view` drive (the page's own state, no private copies).
window.rhpipe = {
  manifest,
  sliders: () => [...document.querySelectorAll('#sliders input')].map((s) => s.id.slice(2)),
  async show(options) { Object.assign(state, options); $('mode').value = state.mode; await buildCells(); },
  // A preset as the dropdown applies it (its target reconstruction in the compare row).
  async preset(name) { applyPreset(name); applyWeights(); await buildCells(); },
  setWeights(weights) {
    for (const t of targets) state.weights[t] = weights[t] || 0;
    applyWeights();
    render();
  },
  cells: () => cells.map((c, k) => ({ label: c.label, url: c.url, rect: rect(k) })),
  influences: () => cells.map((c) => c.meshes.map((m) => (m.morphTargetInfluences ? [...m.morphTargetInfluences] : []))),
  // Cell k's first mesh's vertices as three.js computes them (morph targets applied).
  positions(k) {
    const mesh = cells[k].meshes[0];
    const v = new THREE.Vector3();
    const out = new Float32Array(mesh.geometry.attributes.position.count * 3);
    for (let i = 0; i < out.length / 3; i++) {
      mesh.getVertexPosition(i, v);
      out[3 * i] = v.x; out[3 * i + 1] = v.y; out[3 * i + 2] = v.z;
    }
    return [...out];
  },
  // The canvas-pixel bounding box of cell k's vertices carrying semantic label `label`
  // (the `_LABEL` attribute rhpipe writes), as drawn.
  labelBox(k, label) {
    const cell = cells[k];
    const mesh = cell.meshes[0];
    const labels = mesh.geometry.attributes._label;
    const [x, y, w, h] = rect(k);
    fit(w, h);
    const v = new THREE.Vector3();
    const box = [Infinity, Infinity, -Infinity, -Infinity];
    for (let i = 0; labels && i < labels.count; i++) {
      if (labels.getX(i) !== label) continue;
      mesh.getVertexPosition(i, v);
      mesh.localToWorld(v).project(camera);
      const px = x + ((v.x + 1) / 2) * w, py = y + ((1 - v.y) / 2) * h;
      box[0] = Math.min(box[0], px); box[1] = Math.min(box[1], py);
      box[2] = Math.max(box[2], px); box[3] = Math.max(box[3], py);
    }
    return box;
  },
  duration,
  seek(t) { seek(t); render(); },
  screenshot,
  render,
  // Mean milliseconds of `frames` synchronous renders (the GPU finishes each: readPixels).
  frameTime(frames) {
    const gl = renderer.getContext();
    const pixel = new Uint8Array(4);
    const start = performance.now();
    for (let i = 0; i < frames; i++) {
      render();
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
    }
    return (performance.now() - start) / frames;
  },
  timings: () => ({ loads, firstFrameMs }),
};
if (params.get('screenshot') === '1') {
  const a = document.createElement('a');
  a.href = screenshot();
  a.download = `rhpipe-${state.mode}-${state.identity}.png`;
  document.body.append(a);
  a.click();
}
document.body.dataset.ready = 'true';
