// Drives `rhpipe view`'s page in headless Chromium (Debian's `chromium`, WebGL on
// SwiftShader) through puppeteer-core, for the viewer's test and `rhpipe bench view`.
//
//   node viewer/browser/drive.js check URL PLAN.json   -> observations as JSON on stdout
//   node viewer/browser/drive.js shots URL DIR         -> DIR/<preset>.png: weights 0, each preset, a grid, the page
//   node viewer/browser/drive.js bench URL             -> timings as JSON on stdout
//
// `check` only observes (what the page shows, which pixels changed, the positions three.js
// computes); the Rust test decides what is right. PLAN.json: {"method": M, "regions":
// {"eye": 1, ...}, "moves": {"raise_eyebrows": "eye", ...}, "margin": PX, "weights": {...}}.
// Environment: RHPIPE_CHROMIUM (default /usr/bin/chromium), RHPIPE_TOOLS (npm's prefix,
// default the checkout's .tools).
'use strict';
const fs = require('fs');
const path = require('path');

const tools = process.env.RHPIPE_TOOLS || path.join(__dirname, '..', '..', '.tools');
const puppeteer = require(path.join(tools, 'node_modules', 'puppeteer-core'));

const CHROMIUM_FLAGS = [
  '--no-sandbox',
  '--headless=new',
  '--use-gl=angle',
  '--use-angle=swiftshader',
  '--enable-unsafe-swiftshader',
  '--ignore-gpu-blocklist',
];

async function open(url, problems, viewport = { width: 1400, height: 800 }) {
  const browser = await puppeteer.launch({
    executablePath: process.env.RHPIPE_CHROMIUM || '/usr/bin/chromium',
    args: CHROMIUM_FLAGS,
    defaultViewport: viewport,
  });
  const page = await browser.newPage();
  page.on('console', (m) => { if (m.type() === 'error') problems.push(`console: ${m.text()}`); });
  page.on('pageerror', (e) => problems.push(`page error: ${e.message}`));
  page.on('requestfailed', (r) => problems.push(`request failed: ${r.url()} (${r.failure()?.errorText})`));
  page.on('response', (r) => { if (r.status() >= 400) problems.push(`HTTP ${r.status()}: ${r.url()}`); });
  await page.goto(url, { waitUntil: 'load' });
  await page.waitForFunction(() => document.body.dataset.ready === 'true', { timeout: 120000 });
  return { browser, page };
}

// The canvas as RGBA pixels (decoded in the page: no image library on this side).
async function pixels(page) {
  return page.evaluate(async () => {
    const url = window.rhpipe.screenshot();
    const image = new Image();
    image.src = url;
    await image.decode();
    const c = document.createElement('canvas');
    c.width = image.width; c.height = image.height;
    const g = c.getContext('2d');
    g.drawImage(image, 0, 0);
    return { width: c.width, height: c.height, data: Array.from(g.getImageData(0, 0, c.width, c.height).data) };
  });
}

// Changed pixels of cell `rect` between two frames, inside and outside `box` (grown by
// `margin` px, the antialiasing and shading fringe).
function changed(a, b, rect, box, margin) {
  let inside = 0, outside = 0;
  const [x0, y0, w, h] = rect;
  for (let y = y0; y < y0 + h; y++) {
    for (let x = x0; x < x0 + w; x++) {
      const i = 4 * (y * a.width + x);
      let d = 0;
      for (let c = 0; c < 3; c++) d = Math.max(d, Math.abs(a.data[i + c] - b.data[i + c]));
      if (d <= 2) continue;
      const within = x >= box[0] - margin && x <= box[2] + margin && y >= box[1] - margin && y <= box[3] + margin;
      if (within) inside++; else outside++;
    }
  }
  return { inside, outside };
}

const same = (a, b) => a.data.length === b.data.length && a.data.every((v, i) => v === b.data[i]);

async function check(url, planFile) {
  const plan = JSON.parse(fs.readFileSync(planFile, 'utf8'));
  const problems = [];
  const { browser, page } = await open(url, problems);
  const out = { problems };
  const api = (f, ...args) => page.evaluate(f, ...args);
  out.sliders = await api(() => window.rhpipe.sliders());
  out.vocabulary = await api(() => window.rhpipe.manifest.vocabulary.targets);
  out.methods = await api(() => window.rhpipe.manifest.methods);

  // Compare mode, one identity: each planned slider against weights 0, in `plan.method`'s cell.
  await api(() => window.rhpipe.show({ mode: 'compare' }));
  out.cells = await api(() => window.rhpipe.cells());
  const k = out.cells.findIndex((c) => c.label.endsWith(`· ${plan.method}`));
  out.regions = {};
  for (const [target, region] of Object.entries(plan.moves)) {
    await api(() => window.rhpipe.setWeights({}));
    const rest = await pixels(page);
    await api((t) => window.rhpipe.setWeights({ [t]: 1 }), target);
    const moved = await pixels(page);
    // The region's box at the larger of the two poses.
    const boxes = [await api((k, l) => window.rhpipe.labelBox(k, l), k, plan.regions[region])];
    await api(() => window.rhpipe.setWeights({}));
    boxes.push(await api((k, l) => window.rhpipe.labelBox(k, l), k, plan.regions[region]));
    const box = [Math.min(boxes[0][0], boxes[1][0]), Math.min(boxes[0][1], boxes[1][1]),
      Math.max(boxes[0][2], boxes[1][2]), Math.max(boxes[0][3], boxes[1][3])];
    out.regions[target] = { region, box, ...changed(rest, moved, out.cells[k].rect, box, plan.margin ?? 3) };
  }

  // The positions three.js computes for the plan's weights.
  await api((w) => window.rhpipe.setWeights(w), plan.weights);
  out.positions = { cell: out.cells[k].label, values: await api((k) => window.rhpipe.positions(k), k) };

  // The method switch: the first and the last method of the grid show other files and pixels.
  const gridShot = async (method) => {
    await api((m) => window.rhpipe.show({ mode: 'grid', method: m }), method);
    await api((w) => window.rhpipe.setWeights(w), plan.weights);
    return { cells: await api(() => window.rhpipe.cells()), influences: await api(() => window.rhpipe.influences()), image: await pixels(page) };
  };
  const first = await gridShot(out.methods[0]);
  const last = await gridShot(out.methods[out.methods.length - 1]);
  out.grid = { cells: last.cells, influences: last.influences };
  out.methodSwitch = {
    before: first.cells.map((c) => c.url),
    after: last.cells.map((c) => c.url),
    samePixels: same(first.image, last.image),
  };

  // Playback: the first animation at t = 0 and t = T/2.
  out.playback = null;
  if ((await api(() => window.rhpipe.manifest.animations.length)) > 0) {
    await api(() => window.rhpipe.show({ mode: 'playback', time: 0 }));
    const duration = await api(() => window.rhpipe.duration());
    await api(() => window.rhpipe.seek(0));
    const start = await pixels(page);
    const startInfluences = await api(() => window.rhpipe.influences());
    await api((t) => window.rhpipe.seek(t), duration / 2);
    const middle = await pixels(page);
    out.playback = {
      duration,
      samePixels: same(start, middle),
      influencesAtStart: startInfluences,
      influencesAtHalf: await api(() => window.rhpipe.influences()),
    };
  }
  await browser.close();
  process.stdout.write(JSON.stringify(out));
}

async function shots(url, dir) {
  const problems = [];
  // Wide and low: a row of heads, little empty canvas.
  const { browser, page } = await open(url, problems, { width: 1500, height: 420 });
  fs.mkdirSync(dir, { recursive: true });
  const targets = await page.evaluate(() => window.rhpipe.manifest.vocabulary.targets);
  // The canvas with its cell labels (the page's `main`), as a person sees it.
  const save = async (name) => {
    await page.evaluate(() => window.rhpipe.render());
    await (await page.$('main')).screenshot({ path: path.join(dir, `${name}.png`) });
  };
  await page.evaluate(() => window.rhpipe.show({ mode: 'compare' }));
  await page.evaluate(() => window.rhpipe.preset(''));
  await save('weights-0');
  for (const t of targets) {
    await page.evaluate((t) => window.rhpipe.preset(t), t);
    await save(t);
  }
  // The grid of the last registration method (`reghead_fit` in the demo), smiling.
  await page.evaluate(() => {
    const methods = window.rhpipe.manifest.methods.filter((m) => m !== 'ground_truth');
    return window.rhpipe.show({ mode: 'grid', method: methods[methods.length - 1] });
  });
  await page.evaluate(() => window.rhpipe.setWeights({ close_m_smile: 1 }));
  await save('grid-close_m_smile');
  // The whole page, controls included, at a preset.
  await page.setViewport({ width: 1500, height: 800 });
  await page.evaluate(() => window.rhpipe.show({ mode: 'compare' }));
  await page.select('#preset', 'close_m_smile');
  await page.waitForFunction(() => window.rhpipe.cells().some((c) => c.label.endsWith('target: close_m_smile')));
  await page.evaluate(() => window.rhpipe.render());
  await page.screenshot({ path: path.join(dir, 'page.png') });
  await browser.close();
  if (problems.length) throw new Error(problems.join('\n'));
}

async function bench(url) {
  const problems = [];
  const started = Date.now();
  const { browser, page } = await open(url, problems);
  const pageReadyMs = Date.now() - started;
  const frames = {};
  // The grid of the last registration method (dense morph targets, unlike `identity`'s).
  const method = await page.evaluate(() => window.rhpipe.manifest.methods.filter((m) => m !== 'ground_truth').pop());
  for (const cells of [1, 4, 9, 16]) {
    await page.evaluate((n, m) => window.rhpipe.show({ mode: 'grid', cellCount: n, method: m }), cells, method);
    await page.evaluate(() => window.rhpipe.setWeights({ close_m_smile: 0.5, raise_eyebrows: 0.5 }));
    await page.evaluate(() => window.rhpipe.frameTime(3)); // warm-up: shader compilation
    frames[cells] = await page.evaluate(() => window.rhpipe.frameTime(20));
  }
  const timings = await page.evaluate(() => window.rhpipe.timings()); // every GLB the grids loaded
  const renderer = await page.evaluate(() => {
    const gl = document.createElement('canvas').getContext('webgl2');
    const info = gl && gl.getExtension('WEBGL_debug_renderer_info');
    return info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : 'unknown';
  });
  await browser.close();
  if (problems.length) throw new Error(problems.join('\n'));
  process.stdout.write(JSON.stringify({ pageReadyMs, firstFrameMs: timings.firstFrameMs, loads: timings.loads, gridMethod: method, frames, renderer }));
}

const [command, url, arg] = process.argv.slice(2);
const commands = { check: () => check(url, arg), shots: () => shots(url, arg), bench: () => bench(url) };
if (!commands[command] || !url) {
  process.stderr.write('usage: drive.js check URL PLAN.json | shots URL DIR | bench URL\n');
  process.exit(2);
}
commands[command]().catch((e) => { process.stderr.write(`${e.stack || e}\n`); process.exit(1); });
