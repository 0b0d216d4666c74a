// End-to-end tests of `runcast view` in Debian's Chromium, driven by playwright-core.
// Run with ./run.sh (installs chromium and the pinned playwright-core) or `npm test`.
// RUNCAST_BIN overrides the binary (default: target/release/runcast, else target/debug/runcast
// under CARGO_TARGET_DIR or the repository's target/).

import { test, before, after } from 'node:test';
import assert from 'node:assert/strict';
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';

const here = path.dirname(fileURLToPath(import.meta.url));
const root = path.resolve(here, '..');
const artifacts = path.join(here, 'artifacts');
fs.mkdirSync(artifacts, { recursive: true });
const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';

function binary() {
  if (process.env.RUNCAST_BIN) return process.env.RUNCAST_BIN;
  const target = process.env.CARGO_TARGET_DIR || path.join(root, 'target');
  for (const p of ['release', 'debug'].map((k) => path.join(target, k, 'runcast'))) {
    if (fs.existsSync(p)) return p;
  }
  throw new Error(`no runcast binary under ${target}: run cargo build --release first`);
}

// Starts `runcast view` on a free port and resolves with the URL it prints.
function startServer(args) {
  const proc = spawn(binary(), ['view', ...args, '--port', '0'], { stdio: ['ignore', 'pipe', 'pipe'] });
  let err = '';
  proc.stderr.on('data', (d) => { err += d; });
  return new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error(`runcast view printed no URL in 120 s: ${err}`)), 120000);
    let out = '';
    proc.stdout.on('data', (d) => {
      out += d;
      const m = out.match(/(http:\/\/127\.0\.0\.1:\d+\/\?token=[0-9a-f]+)/);
      if (m) { clearTimeout(timer); resolve({ proc, url: m[1] }); }
    });
    proc.on('exit', (code) => { clearTimeout(timer); reject(new Error(`runcast view exited (${code}): ${err}`)); });
  });
}

async function launch() {
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), 'runcast-e2e-'));
  const ctx = await chromium.launchPersistentContext(dir, {
    executablePath: CHROMIUM,
    headless: true,
    acceptDownloads: true,
    viewport: { width: 1400, height: 860 },
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  return { ctx, dir };
}

// Waits until the page shows a full frame of the latest edit it sent.
async function settled(page, timeout = 60000) {
  await page.waitForFunction(() => {
    const r = window.runcast;
    return r && r.lastFrame && !r.lastFrame.preview && r.lastFrame.version === r.version && r.version > 0;
  }, null, { timeout, polling: 10 });
}

async function frameDigest(page) {
  return page.evaluate(() => {
    const c = document.getElementById('frame');
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    let h = 2166136261 >>> 0, lit = 0;
    for (let i = 0; i < d.length; i += 4) {
      if (d[i] | d[i + 1] | d[i + 2]) lit++;
      h = Math.imul(h ^ (d[i] + 3 * d[i + 1] + 7 * d[i + 2]), 16777619) >>> 0;
    }
    return { hash: h, lit, w: c.width, h: c.height };
  });
}

// The RGBA bytes of the frame shown.
async function framePixels(page) {
  return page.evaluate(() => {
    const c = document.getElementById('frame');
    return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data);
  });
}

// The page position of opacity point i.
async function pointPos(page, i) {
  return page.evaluate((i) => {
    const e = window.runcast.editor;
    const r = e.cv.getBoundingClientRect();
    const p = e.tf.opacity[i];
    return { x: r.left + e.xToPx(p[0], r.width), y: r.top + e.aToY(p[1], r.height), n: e.tf.opacity.length };
  }, i);
}

// Lowers TF B's last opacity point with the keyboard (one step of B's), the pointer then off
// the plots.
async function lowerLastOfB(page) {
  const q = await page.evaluate(() => {
    const e = window.runcast.editor2;
    const r = e.cv.getBoundingClientRect();
    const p = e.tf.opacity[e.tf.opacity.length - 1];
    return { x: r.left + e.xToPx(p[0], r.width), y: r.top + e.aToY(p[1], r.height) };
  });
  await page.mouse.move(q.x, q.y);
  await page.keyboard.press('ArrowDown');
  await page.waitForTimeout(700);
  await page.mouse.move(5, 5);
  await settled(page);
}

let server, browser, page;

before(async () => {
  server = await startServer(['phantom:shepp-logan:96']);
  browser = await launch();
  page = browser.ctx.pages()[0] || await browser.ctx.newPage();
  page.on('pageerror', (e) => console.error('page error:', e.message));
});

after(async () => {
  if (browser) { await browser.ctx.close(); fs.rmSync(browser.dir, { recursive: true, force: true }); }
  if (server) server.proc.kill();
});

test('page loads and shows a frame', async () => {
  await page.goto(server.url);
  await settled(page);
  const d = await frameDigest(page);
  assert.equal(d.w, 512);
  assert.ok(d.lit > 1000, `frame is (nearly) empty: ${d.lit} lit pixels`);
  const errors = await page.evaluate(() => window.runcast.errors);
  assert.deepEqual(errors, []);
  await page.screenshot({ path: path.join(artifacts, 'loaded.png') });
});

test('dragging an opacity point changes the image', async () => {
  await settled(page);
  const before = await frameDigest(page);
  const last = (await pointPos(page, 0)).n - 1;
  const p = await pointPos(page, last);
  await page.mouse.move(p.x, p.y);
  await page.mouse.down();
  for (let k = 1; k <= 8; k++) await page.mouse.move(p.x - 4 * k, p.y + 12 * k);
  await page.mouse.up();
  await settled(page);
  const after = await frameDigest(page);
  assert.notEqual(after.hash, before.hash, 'image did not change');
  await page.screenshot({ path: path.join(artifacts, 'dragged-point.png') });
});

test('undo and redo step through TF edits, and Delete removes the point under the pointer', async () => {
  await settled(page);
  const tfNow = () => page.evaluate(() => JSON.stringify(window.runcast.forWire()));
  const before = await tfNow();
  const n = (await pointPos(page, 0)).n;
  const p = await pointPos(page, n - 1);
  await page.mouse.move(p.x, p.y);
  await page.mouse.down();
  for (let k = 1; k <= 6; k++) await page.mouse.move(p.x - 3 * k, p.y + 10 * k);
  await page.mouse.up();
  await settled(page);
  const dragged = await tfNow();
  assert.notEqual(dragged, before);
  await page.waitForTimeout(700); // the drag's step ends
  await page.click('#undo');
  await settled(page);
  assert.equal(await tfNow(), before, 'undo did not bring back the TF before the drag');
  await page.keyboard.press('Control+Shift+Z');
  await settled(page);
  assert.equal(await tfNow(), dragged, 'redo did not bring back the dragged TF');
  const q = await pointPos(page, n - 1);
  await page.mouse.move(q.x, q.y);
  await page.keyboard.press('Delete');
  await settled(page);
  assert.equal((await pointPos(page, 0)).n, n - 1, 'Delete did not remove the point');
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.equal(await tfNow(), dragged, 'undo did not bring back the deleted point');
  // Arrow keys nudge the point under the pointer up.
  const r = await pointPos(page, n - 1);
  await page.mouse.move(r.x, r.y);
  const a0 = await page.evaluate((i) => window.runcast.tf.opacity[i][1], n - 1);
  await page.keyboard.press('ArrowUp');
  await page.keyboard.press('ArrowUp');
  await settled(page);
  const a1 = await page.evaluate((i) => window.runcast.tf.opacity[i][1], n - 1);
  assert.ok(Math.abs(a1 - Math.min(1, a0 + 0.02)) < 1e-9, `nudged from ${a0} to ${a1}`);
  // On the log axis a nudge is a step of the axis: near zero a small one, not a tenfold jump.
  await page.check('#logopacity');
  await page.evaluate((i) => { const e = window.runcast.editor; e.tf.opacity[i][1] = 0.001; e.draw(); }, n - 1);
  const s = await pointPos(page, n - 1);
  await page.mouse.move(s.x, s.y);
  await page.keyboard.press('ArrowUp');
  await settled(page);
  const low = await page.evaluate((i) => window.runcast.tf.opacity[i][1], n - 1);
  // A hundredth of the axis up from 0.001 is 0.00152 (a step of opacity would give 0.011).
  assert.ok(low > 0.0014 && low < 0.0016, `log nudge from 0.001 went to ${low}`);
  await page.keyboard.press('ArrowDown');
  await settled(page);
  const back = await page.evaluate((i) => window.runcast.tf.opacity[i][1], n - 1);
  assert.ok(Math.abs(back - 0.001) < 2e-6, `log nudge down came back to ${back}`);
  await page.uncheck('#logopacity');
  await page.keyboard.press('Control+Z');
  await page.keyboard.press('Control+Z');
  await settled(page);
});

test('choosing a preset changes the image', async () => {
  const before = await frameDigest(page);
  await page.selectOption('#presets', { label: 'neghip' });
  await settled(page);
  const after = await frameDigest(page);
  assert.notEqual(after.hash, before.hash);
  assert.equal(await page.evaluate(() => window.runcast.tf.name), 'neghip');
  await page.screenshot({ path: path.join(artifacts, 'preset.png') });
});

test('the arrow keys walk the preset menu, which keeps the pointer\'s point as it was', async () => {
  await settled(page);
  // The pointer resting on a point must not take the menu's keys.
  const q = await pointPos(page, 1);
  await page.mouse.move(q.x, q.y);
  const names = await page.evaluate(() => [...document.querySelectorAll('#presets option')].map((o) => o.text));
  await page.focus('#presets');
  const at = names.indexOf(await page.evaluate(() => window.runcast.tf.name));
  const seen = [];
  for (let k = 0; k < 2; k++) {
    await page.keyboard.press('ArrowDown');
    await settled(page);
    seen.push(await page.evaluate(() => window.runcast.tf.name));
  }
  assert.deepEqual(seen, names.slice(at + 1, at + 3), 'the arrows did not walk the menu');
  assert.equal(await page.evaluate(() => document.getElementById('presets').selectedOptions[0].text), seen[1]);
  await page.mouse.move(5, 5);
  // An edit puts the menu back to its prompt, so that the preset can be chosen again.
  await page.focus('#tf');
  await page.keyboard.press(']');
  await page.keyboard.press('ArrowUp');
  await settled(page);
  assert.equal(await page.evaluate(() => document.getElementById('presets').value), '');
});

test('an orbit drag shows a preview, then a full frame', async () => {
  await settled(page);
  const before = await frameDigest(page);
  const box = await page.locator('#frame').boundingBox();
  const cx = box.x + box.width / 2, cy = box.y + box.height / 2;
  const previews0 = await page.evaluate(() => window.runcast.previews);
  await page.mouse.move(cx, cy);
  await page.mouse.down();
  for (let k = 1; k <= 10; k++) await page.mouse.move(cx + 8 * k, cy + 3 * k);
  await page.waitForFunction(() => window.runcast.lastFrame.preview, null, { timeout: 30000, polling: 10 });
  assert.equal(await page.locator('#frame').getAttribute('data-kind'), 'preview');
  await page.screenshot({ path: path.join(artifacts, 'orbit-preview.png') });
  await page.mouse.up();
  await settled(page);
  const s = await page.evaluate(() => ({ previews: window.runcast.previews, cam: window.runcast.camera, last: window.runcast.lastFrame }));
  assert.ok(s.previews > previews0);
  assert.ok(Math.abs(s.cam.azimuth) > 10, `azimuth ${s.cam.azimuth}`);
  assert.equal(s.last.width, 512);
  assert.notEqual((await frameDigest(page)).hash, before.hash);
  await page.screenshot({ path: path.join(artifacts, 'orbit-full.png') });
});

test('a saved TF loads back identical, and survives a reload', async () => {
  await settled(page);
  const wire = await page.evaluate(() => window.runcast.forWire());
  const [download] = await Promise.all([page.waitForEvent('download'), page.click('#save')]);
  const file = path.join(artifacts, 'saved-tf.json');
  await download.saveAs(file);
  // The TF as the page has it, with the shading coefficients set now.
  const saved = JSON.parse(fs.readFileSync(file, 'utf8'));
  const st = await page.evaluate(() => window.runcast.settings);
  const shading = { ambient: st.ambient, diffuse: st.diffuse, specular: st.specular, shininess: st.shininess };
  assert.deepEqual(saved, { ...wire, shading });
  // Change the TF, then load the file back.
  await page.selectOption('#presets', { label: 'grey' });
  await settled(page);
  assert.notDeepEqual(await page.evaluate(() => window.runcast.forWire()), saved);
  const [chooser] = await Promise.all([page.waitForEvent('filechooser'), page.click('#load')]);
  await chooser.setFiles(file);
  await page.waitForFunction((n) => window.runcast.tf.name === n, saved.name, { timeout: 30000 });
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.forWire()), saved);
  await page.reload();
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.forWire()), saved, 'reload lost the TF');
});

test('two tabs on one volume keep their own work across reloads', async () => {
  await settled(page);
  const tfOf = (p) => p.evaluate(() => JSON.stringify(window.runcast.forWire()));
  const mine = await tfOf(page);
  const other = await browser.ctx.newPage();
  await other.goto(server.url);
  await settled(other);
  await other.selectOption('#presets', { label: mine.includes('"grey"') ? 'neghip' : 'grey' });
  await settled(other);
  assert.notEqual(await tfOf(other), mine);
  await other.waitForTimeout(500); // the other tab has stored its TF
  await page.reload();
  await settled(page);
  assert.equal(await tfOf(page), mine, 'the other tab\'s TF came back in this one');
  await other.close();
});

test('a dropped connection connects again and keeps the TF', async () => {
  await settled(page);
  const tfOf = () => page.evaluate(() => JSON.stringify(window.runcast.forWire()));
  const mine = await tfOf();
  await page.evaluate(() => window.runcast.socket().close());
  await page.waitForFunction(() => document.getElementById('conn').textContent === 'disconnected');
  await page.waitForFunction(() => document.getElementById('conn').textContent === 'connected', null, { timeout: 20000 });
  await settled(page);
  assert.equal(await tfOf(), mine, 'the TF changed across the reconnection');
  // Edits reach the new session.
  const before = await frameDigest(page);
  await page.selectOption('#presets', { label: mine.includes('"grey"') ? 'neghip' : 'grey' });
  await settled(page);
  assert.notEqual((await frameDigest(page)).hash, before.hash, 'an edit after reconnecting changed nothing');
  // The drop's message is expected; the tests after this one expect none.
  await page.evaluate(() => { window.runcast.errors.length = 0; });
});

test('imports a 3D Slicer preset through the server', async () => {
  const xml = path.join(artifacts, 'presets.xml');
  fs.writeFileSync(xml, `<?xml version="1.0"?><VolumeProperties>
    <VolumeProperty name="Test-Slicer" shade="1" ambient="0.1" diffuse="0.9" specular="0.2" specularPower="10"
      scalarOpacity="8 0 0 60 0 120 0.4 255 0.8" colorTransfer="8 0 0.2 0.4 1 255 1 0.8 0.3"/></VolumeProperties>`);
  const [chooser] = await Promise.all([page.waitForEvent('filechooser'), page.click('#import')]);
  await chooser.setFiles(xml);
  await page.waitForFunction(() => window.runcast.tf.name === 'Test-Slicer', null, { timeout: 30000 });
  await settled(page);
  const labels = await page.locator('#presets optgroup[label=Imported] option').allTextContents();
  assert.deepEqual(labels, ['Test-Slicer']);
  await page.screenshot({ path: path.join(artifacts, 'imported.png') });
});

test('switching to MIP changes the image', async () => {
  await settled(page);
  const before = await frameDigest(page);
  await page.selectOption('select[name=mode]', 'mip');
  await settled(page);
  const after = await frameDigest(page);
  assert.notEqual(after.hash, before.hash, 'MIP looks like DVR');
  assert.ok(after.lit > 1000, `MIP frame is (nearly) empty: ${after.lit} lit pixels`);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
  await page.screenshot({ path: path.join(artifacts, 'mip.png') });
  await page.selectOption('select[name=mode]', 'dvr');
  await settled(page);
  assert.equal((await frameDigest(page)).hash, before.hash, 'back to DVR is the first image');
});

test('settings out of range are brought into range and do not hold back the others', async () => {
  await settled(page);
  const dvr = await frameDigest(page);
  const pixels = await framePixels(page);
  await page.selectOption('select[name=mode]', 'shaded');
  await settled(page);
  await page.fill('input[name=ambient]', '5');
  await page.press('input[name=ambient]', 'Tab');
  await settled(page);
  assert.equal(await page.inputValue('input[name=ambient]'), '4');
  await page.selectOption('select[name=mode]', 'mip');
  await settled(page);
  assert.notEqual((await frameDigest(page)).hash, dvr.hash, 'the mode did not change');
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
  await page.selectOption('select[name=mode]', 'dvr');
  await settled(page);
  // Rebuilt after the shaded view: the same image within rounding.
  assert.equal(await pixelsOff(page, pixels, false), 0, 'back to DVR is not the first image');
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

// Pixels of the frame shown that differ by more than 2 in a channel from `d0` (RGBA bytes of
// an earlier frame), or from `d0` turned by 180° about its centre.
async function pixelsOff(page, d0, turned) {
  return page.evaluate(([d0, turned]) => {
    const c = document.getElementById('frame');
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4) {
      const j = turned ? d.length - 4 - i : i;
      if ([0, 1, 2].some((k) => Math.abs(d[i + k] - d0[j + k]) > 2)) n++;
    }
    return n;
  }, [d0, turned]);
}

test('Flip view turns the image upside down, and back', async () => {
  await settled(page);
  const before = await frameDigest(page);
  const pixels = await framePixels(page);
  // A rebuilt cache may round differently from one that has served edits: a few off by one.
  const few = before.w * before.h / 1000;
  await page.click('#flipview');
  await settled(page);
  assert.notEqual((await frameDigest(page)).hash, before.hash, 'the flipped view is the same image');
  // Up reversed turns the image by 180° about the view direction.
  const turned = await pixelsOff(page, pixels, true);
  assert.ok(turned <= few, `${turned} pixels are not the first view turned over`);
  await page.click('#flipview');
  await settled(page);
  const back = await pixelsOff(page, pixels, false);
  assert.ok(back <= few, `${back} pixels differ after flipping twice`);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

test('the up menu turns the view about another axis, and follows Flip view', async () => {
  await settled(page);
  const cam0 = await page.evaluate(() => JSON.parse(JSON.stringify(window.runcast.camera)));
  const axis0 = cam0.up.map(Math.sign).join(',');
  assert.equal(await page.inputValue('#upaxis'), axis0);
  const pixels = await framePixels(page);
  const before = await frameDigest(page);
  const other = axis0 === '0,1,0' ? '1,0,0' : '0,1,0';
  await page.selectOption('#upaxis', other);
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.camera.up), other.split(',').map(Number));
  assert.notEqual((await frameDigest(page)).hash, before.hash, 'another up axis shows the same image');
  await page.click('#flipview');
  await settled(page);
  assert.equal(await page.inputValue('#upaxis'), other.split(',').map((x) => String(-Number(x) || 0)).join(','));
  // Back to the first view.
  await page.evaluate((c) => { Object.assign(window.runcast.camera, c); }, cam0);
  await page.selectOption('#upaxis', axis0);
  await settled(page);
  const off = await pixelsOff(page, pixels, false);
  assert.ok(off <= before.w * before.h / 1000, `${off} pixels differ from the first view`);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

test('the name field renames the TF: Save names the file after it, and Undo takes it back', async () => {
  await settled(page);
  const name0 = await page.evaluate(() => window.runcast.tf.name || '');
  await page.fill('#tfname', '  my phantom  ');
  await page.press('#tfname', 'Tab');
  await settled(page);
  assert.equal(await page.inputValue('#tfname'), 'my phantom');
  assert.equal(await page.evaluate(() => window.runcast.forWire().name), 'my phantom');
  const [download] = await Promise.all([page.waitForEvent('download'), page.click('#save')]);
  assert.equal(download.suggestedFilename(), 'my_phantom.json');
  await page.click('#undo');
  await settled(page);
  assert.equal(await page.inputValue('#tfname'), name0);
  assert.equal(await page.evaluate(() => window.runcast.forWire().name), name0);
  // Long names are cut at 100 whole characters: an emoji at the cut goes whole or not at all.
  await page.evaluate(() => { document.getElementById('tfname').removeAttribute('maxlength'); });
  await page.fill('#tfname', `${'a'.repeat(99)}\u{1F9B4}bc`);
  await page.press('#tfname', 'Tab');
  await settled(page);
  const cut = await page.evaluate(() => window.runcast.forWire().name);
  assert.equal(Array.from(cut).length, 100);
  assert.ok(cut.endsWith('\u{1F9B4}'), JSON.stringify(cut.slice(-4)));
  await page.click('#undo');
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

test('Reset zoom shows every point of the TF; a start typed past the end slides the window, and a blank is refused aloud', async () => {
  await settled(page);
  const [lo, hi] = await page.evaluate(() => window.runcast.editor.range);
  const far = hi + 0.3 * (hi - lo);
  const file = path.join(artifacts, 'past-the-data.json');
  fs.writeFileSync(file, JSON.stringify({ name: 'past the data', opacity: [[lo, 0], [far, 0.8]], color: [] }));
  const [chooser] = await Promise.all([page.waitForEvent('filechooser'), page.click('#load')]);
  await chooser.setFiles(file);
  await page.waitForFunction(() => window.runcast.tf.name === 'past the data', null, { timeout: 30000 });
  await settled(page);
  await page.click('#resetview');
  const view = await page.evaluate(() => window.runcast.editor.view);
  assert.ok(view[0] <= lo && view[1] >= far, `window ${view} leaves out a point at ${far}`);
  // A start typed past the end slides the window, keeping its width.
  const q = (hi - lo) / 4;
  await page.fill('#vlo', String(lo));
  await page.press('#vlo', 'Tab');
  await page.fill('#vhi', String(lo + q));
  await page.press('#vhi', 'Tab');
  await page.fill('#vlo', String(lo + 2 * q));
  await page.press('#vlo', 'Tab');
  const slid = await page.evaluate(() => window.runcast.editor.view);
  assert.ok(Math.abs(slid[0] - (lo + 2 * q)) < 1e-6 * q && Math.abs(slid[1] - (lo + 3 * q)) < 1e-6 * q, `window ${slid}`);
  // A field that is not a number is refused aloud.
  await page.fill('#vlo', '');
  await page.press('#vlo', 'Tab');
  assert.deepEqual(await page.evaluate(() => window.runcast.editor.view), slid);
  const errors = await page.evaluate(() => window.runcast.errors.splice(0));
  assert.equal(errors.length, 1, JSON.stringify(errors));
  assert.match(errors[0], /first below the second/);
  await page.click('#undo');
  await settled(page);
  await page.click('#resetview');
});

test('a clicked point takes typed values, within its neighbours, and Undo takes them back', async () => {
  await settled(page);
  const tf0 = await page.evaluate(() => JSON.stringify(window.runcast.tf.opacity));
  const n = (await pointPos(page, 0)).n;
  assert.ok(n >= 3, `the TF has ${n} points`);
  const q = await pointPos(page, 1);
  await page.mouse.click(q.x, q.y);
  await page.mouse.move(5, 5);
  assert.equal(await page.textContent('#ptn'), `2 of ${n}`);
  const [x0, x2] = await page.evaluate(() => [window.runcast.tf.opacity[0][0], window.runcast.tf.opacity[2][0]]);
  const before = await frameDigest(page);
  await page.fill('#pta', '0.5');
  await page.press('#pta', 'Enter');
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.tf.opacity[1][1]), 0.5);
  assert.notEqual((await frameDigest(page)).hash, before.hash, 'a typed opacity left the image as it was');
  // Past the next point: held at it, as a drag would be.
  await page.fill('#ptx', String(x2 + 1000));
  await page.press('#ptx', 'Enter');
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.tf.opacity[1][0]), x2);
  assert.equal(await page.inputValue('#ptx'), String(+x2.toPrecision(6)));
  // And says so.
  const said = await page.evaluate(() => window.runcast.errors.splice(0));
  assert.equal(said.length, 1, JSON.stringify(said));
  assert.match(said[0], /would pass a neighbouring point: it stopped at/);
  const mid = (x0 + x2) / 2;
  await page.fill('#ptx', String(mid));
  await page.press('#ptx', 'Enter');
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.tf.opacity[1][0]), mid);
  for (let k = 0; k < 3; k++) {
    await page.click('#undo');
    await settled(page);
  }
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.tf.opacity)), tf0);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

test('a value typed for a point goes to that point, though a click adds another before it', async () => {
  await settled(page);
  const tf0 = await page.evaluate(() => JSON.stringify(window.runcast.tf.opacity));
  const q = await pointPos(page, 2);
  await page.mouse.click(q.x, q.y);
  await page.mouse.move(5, 5);
  const p2 = await page.evaluate(() => window.runcast.tf.opacity[2].slice());
  const p1 = await page.evaluate(() => window.runcast.tf.opacity[1].slice());
  await page.fill('#pta', '0.77');
  // A click on the plot left of the point adds one there, then the field's change comes.
  const box = await page.locator('#tf').boundingBox();
  const at = await page.evaluate(([a, b]) => {
    const e = window.runcast.editor, r = e.cv.getBoundingClientRect();
    return { x: r.left + e.xToPx((a + b) / 2, r.width), y: r.top + e.aToY(0.02, r.height) };
  }, [p1[0], p2[0]]);
  assert.ok(at.x > box.x && at.x < box.x + box.width);
  await page.mouse.click(at.x, at.y);
  await page.mouse.move(5, 5);
  await settled(page);
  const now = await page.evaluate(() => window.runcast.tf.opacity);
  const moved = now.find((p) => p[0] === p2[0]);
  assert.ok(moved, `the point at ${p2[0]} is gone: ${JSON.stringify(now)}`);
  assert.equal(moved[1], 0.77, `the typed opacity went elsewhere: ${JSON.stringify(now)}`);
  assert.deepEqual(now.find((p) => p[0] === p1[0]), p1, 'the point before it changed');
  for (let k = 0; k < 4 && await page.evaluate(() => JSON.stringify(window.runcast.tf.opacity)) !== tf0; k++) {
    await page.click('#undo');
    await settled(page);
  }
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.tf.opacity)), tf0);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

test('the frame stays square and the page fits in narrow windows', async () => {
  await settled(page);
  // A long error in the status line is cut short, not a wider page.
  await page.evaluate(() => { document.getElementById('st-error').textContent = 'a long error '.repeat(40); });
  try {
    for (const [w, h] of [[1024, 768], [800, 600], [600, 900], [400, 800]]) {
      await page.setViewportSize({ width: w, height: h });
      // The layout follows the new size within a few frames; on a busy machine, more.
      await page.waitForFunction((w) => document.documentElement.scrollWidth <= w, w, { timeout: 5000 }).catch(() => {});
      await page.waitForTimeout(100);
      const box = await page.locator('#frame').boundingBox();
      assert.ok(Math.abs(box.width - box.height) <= 1, `${w}x${h}: the frame is ${box.width}x${box.height}`);
      assert.ok(box.width >= 200, `${w}x${h}: the frame is only ${box.width} px wide`);
      const wide = await page.evaluate(() => document.documentElement.scrollWidth);
      assert.ok(wide <= w, `${w}x${h}: the page is ${wide} px wide`);
      const panel = await page.evaluate(() => { const e = document.getElementById('panel'); return [e.scrollWidth, e.clientWidth]; });
      assert.ok(panel[0] <= panel[1], `${w}x${h}: the panel's content is ${panel[0]} px in ${panel[1]}`);
      // The image and the opacity plot are on screen together, beside each other down to
      // 700 px; below, the image stays at the top while the page scrolls to the plot.
      const plot = await page.locator('#tf').boundingBox();
      if (w > 700) {
        assert.ok(plot.x >= box.x + box.width && plot.y + plot.height <= h, `${w}x${h}: the plot is at ${JSON.stringify(plot)}`);
      } else {
        await page.evaluate(() => {
          const vp = document.getElementById('viewport').getBoundingClientRect().height;
          window.scrollTo(0, document.getElementById('tf').getBoundingClientRect().top + scrollY - vp - 4);
        });
        await page.waitForTimeout(100);
        const [f, t] = await page.evaluate(() => ['frame', 'tf'].map((id) => document.getElementById(id).getBoundingClientRect().toJSON()));
        assert.ok(f.top >= 0 && f.bottom <= t.top && t.bottom <= h, `${w}x${h}: frame ${JSON.stringify(f)}, plot ${JSON.stringify(t)}`);
        await page.evaluate(() => window.scrollTo(0, 0));
      }
    }
    await page.screenshot({ path: path.join(artifacts, 'narrow.png') });
  } finally {
    await page.evaluate(() => { document.getElementById('st-error').textContent = ''; });
    await page.setViewportSize({ width: 1400, height: 860 });
  }
});

test('keys act only on the point under the pointer after an undo moves it away', async () => {
  await settled(page);
  const n = (await pointPos(page, 0)).n;
  const p = await pointPos(page, n - 1);
  await page.mouse.move(p.x, p.y);
  await page.mouse.down();
  for (let k = 1; k <= 6; k++) await page.mouse.move(p.x - 10 * k, p.y + 10 * k);
  await page.mouse.up();
  await settled(page);
  await page.waitForTimeout(700); // the drag's step ends
  // Undo puts the point back, away from the pointer, which has not moved.
  await page.keyboard.press('Control+Z');
  await settled(page);
  const tf = await page.evaluate(() => JSON.stringify(window.runcast.forWire()));
  await page.keyboard.press('Delete');
  await page.keyboard.press('ArrowUp');
  await page.waitForTimeout(300);
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.forWire())), tf,
    'a key changed a point the pointer is not over');
  await page.mouse.move(5, 5);
});

test('undo and Delete act on TF B after an edit of B, and leave A alone', async () => {
  await settled(page);
  await page.evaluate(() => { document.getElementById('tf2box').open = true; });
  const a = await page.evaluate(() => JSON.stringify(window.runcast.tf));
  const b0 = await page.evaluate(() => JSON.stringify(window.runcast.tf2));
  const nB = await page.evaluate(() => window.runcast.tf2.opacity.length);
  // Delete over a point of B, then undo.
  const q = await page.evaluate(() => {
    const e = window.runcast.editor2;
    const r = e.cv.getBoundingClientRect();
    const i = e.tf.opacity.length - 1, p = e.tf.opacity[i];
    return { x: r.left + e.xToPx(p[0], r.width), y: r.top + e.aToY(p[1], r.height) };
  });
  await page.mouse.move(q.x, q.y);
  await page.keyboard.press('Delete');
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.tf2.opacity.length), nB - 1, 'Delete over B removed nothing');
  await page.mouse.move(5, 5);
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.tf2)), b0, 'undo did not bring B back');
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.tf)), a, 'undo changed A');
  // A copy of A into B is a step of B's too.
  await page.click('#copyab');
  await settled(page);
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.tf2)), b0, 'undo did not take back the copy');
});

test('a loaded TF brings back its light, and the view survives a reload', async () => {
  await settled(page);
  await page.selectOption('select[name=mode]', 'shaded');
  await page.uncheck('input[name=headlight]');
  await page.fill('input[name=light]', '1,0,0');
  await page.locator('input[name=light]').dispatchEvent('change');
  await settled(page);
  const [download] = await Promise.all([page.waitForEvent('download'), page.click('#save')]);
  const file = path.join(artifacts, 'lit-tf.json');
  await download.saveAs(file);
  await page.check('input[name=headlight]');
  await settled(page);
  const [chooser] = await Promise.all([page.waitForEvent('filechooser'), page.click('#load')]);
  await chooser.setFiles(file);
  await page.waitForFunction(() => window.runcast.settings && window.runcast.settings.light, null, { timeout: 30000 });
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.settings.light), [1, 0, 0]);
  await page.selectOption('select[name=mode]', 'dvr');
  // Orbit and flip, then reload: the same view comes back.
  await page.evaluate(() => { Object.assign(window.runcast.camera, { azimuth: 40, elevation: 20, zoom: 1.5 }); });
  await page.click('#flipview');
  await settled(page);
  const cam = await page.evaluate(() => window.runcast.camera);
  const shown = await frameDigest(page);
  // The plot's window too.
  const win = await page.evaluate(() => {
    const e = window.runcast.editor, [lo, hi] = e.view;
    e.setView(lo + (hi - lo) / 8, hi - (hi - lo) / 4);
    return e.view.slice();
  });
  await page.waitForTimeout(400); // stored
  await page.reload();
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.camera), cam, 'the reload lost the view');
  assert.deepEqual(await page.evaluate(() => window.runcast.editor.view), win, 'the reload lost the plot\'s window');
  assert.equal((await frameDigest(page)).hash, shown.hash, 'the reloaded view shows another image');
  assert.deepEqual(await page.evaluate(() => window.runcast.imported.map((t) => t.name)), ['Test-Slicer'],
    'the reload lost the imported presets');
});

test('Copy command gives a runcast render command that draws the frame shown', async () => {
  await settled(page);
  await page.selectOption('select[name=mode]', 'shaded');
  await page.check('#persp');
  await page.fill('#fov', '40');
  await page.locator('#fov').dispatchEvent('change');
  await page.evaluate(() => { Object.assign(window.runcast.camera, { azimuth: -25, elevation: 12.5, zoom: 1.3 }); });
  await page.click('#flipview');
  await settled(page);
  // (Flip view turns the view over, and the angles with it.)
  const cam = await page.evaluate(() => window.runcast.camera);
  assert.equal(await page.textContent('#camnums'),
    `az ${cam.azimuth.toFixed(1)}° · el ${cam.elevation.toFixed(1)}° · zoom 1.30`);
  await page.click('#command');
  const c = await page.evaluate(() => window.runcast.renderCommand());
  assert.ok(c.text.startsWith('runcast render phantom:shepp-logan:96 --shade --lazy-shading --tf '), c.text);
  assert.ok(c.args.includes('--perspective') && c.args.includes('40'), c.text);
  const logged = await page.textContent('#messages');
  assert.ok(logged.includes(c.text), 'the command is not in the messages');
  // The TF as Save TF writes it, beside the command's image.
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), 'runcast-cmd-'));
  const [download] = await Promise.all([page.waitForEvent('download'), page.click('#save')]);
  await download.saveAs(path.join(dir, c.files[0]));
  const { execFileSync } = await import('node:child_process');
  execFileSync(binary(), ['render', ...c.args], { cwd: dir, stdio: 'pipe' });
  const png = fs.readFileSync(path.join(dir, c.args[c.args.indexOf('-o') + 1]));
  const diff = await page.evaluate(async (b64) => {
    const img = new Image();
    img.src = `data:image/png;base64,${b64}`;
    await img.decode();
    const fr = document.getElementById('frame');
    const cv = document.createElement('canvas');
    cv.width = img.width; cv.height = img.height;
    const g = cv.getContext('2d');
    g.drawImage(img, 0, 0);
    const a = g.getImageData(0, 0, cv.width, cv.height).data;
    const b = fr.getContext('2d').getImageData(0, 0, fr.width, fr.height).data;
    if (a.length !== b.length) return { size: [img.width, img.height, fr.width, fr.height] };
    let max = 0, lit = 0;
    for (let i = 0; i < a.length; i += 4) {
      for (let k = 0; k < 3; k++) max = Math.max(max, Math.abs(a[i + k] - b[i + k]));
      if (b[i] | b[i + 1] | b[i + 2]) lit++;
    }
    return { max, lit };
  }, png.toString('base64'));
  fs.rmSync(dir, { recursive: true, force: true });
  assert.ok(!diff.size, `sizes differ: ${JSON.stringify(diff.size)}`);
  assert.ok(diff.lit > 1000, `the frame is (nearly) empty: ${diff.lit}`);
  // The page's exact cache has been through edits, the command's is new: each within 1/255
  // of decoding, so within a level of each other.
  assert.ok(diff.max <= 1, `the command draws another image (off by up to ${diff.max})`);
  // Back to where the other tests expect the page.
  await page.uncheck('#persp');
  await page.click('#flipview');
  await page.selectOption('select[name=mode]', 'dvr');
  await page.click('#resetcamera');
  await settled(page);
});

test('the keyboard adds opacity points, and orbits and zooms the focused image', async () => {
  await settled(page);
  const before = await page.evaluate(() => window.runcast.tf.opacity.map((p) => p.slice()));
  await page.mouse.move(5, 5);
  await page.focus('#tf');
  await page.keyboard.press(']');
  await page.keyboard.press('Insert');
  await settled(page);
  const after = await page.evaluate(() => window.runcast.tf.opacity);
  assert.equal(after.length, before.length + 1);
  // Halfway between the first point and the second, on the curve.
  const added = after[1];
  assert.equal(added[0], Math.round((before[0][0] + before[1][0]) / 2));
  assert.equal(await page.evaluate(() => window.runcast.editor.selected), 1);
  await page.click('#undo');
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.tf.opacity), before);
  const cam = await page.evaluate(() => ({ ...window.runcast.camera }));
  await page.focus('#frame');
  await page.keyboard.press('ArrowRight');
  await page.keyboard.press('ArrowUp');
  await page.keyboard.press('+');
  await page.waitForTimeout(400);
  await settled(page);
  const now = await page.evaluate(() => window.runcast.camera);
  assert.ok(Math.abs(now.azimuth - (cam.azimuth + 5)) < 1e-6 && Math.abs(now.elevation - (cam.elevation + 5)) < 1e-6, JSON.stringify(now));
  assert.ok(Math.abs(now.zoom - cam.zoom * 1.1) < 1e-6, JSON.stringify(now));
  // The TF's points did not move with the arrows.
  assert.deepEqual(await page.evaluate(() => window.runcast.tf.opacity), before);
  await page.click('#resetcamera');
  await settled(page);
});

test('a relative TF is saved relative, with its points as they were', async () => {
  await settled(page);
  await page.selectOption('#presets', { label: 'mr-default' });
  await settled(page);
  const preset = await page.evaluate(() => window.runcast.presets.find((t) => t.name === 'mr-default'));
  assert.equal(preset.units, 'relative');
  const [download] = await Promise.all([page.waitForEvent('download'), page.click('#save')]);
  const file = path.join(artifacts, 'relative-tf.json');
  await download.saveAs(file);
  const saved = JSON.parse(fs.readFileSync(file, 'utf8'));
  assert.equal(saved.units, 'relative');
  const near = (a, b) => a.length === b.length && a.every((p, i) => p.every((x, k) => Math.abs(x - b[i][k]) < 1e-9));
  assert.ok(near(saved.opacity, preset.opacity), JSON.stringify(saved.opacity));
  assert.ok(near(saved.color, preset.color), JSON.stringify(saved.color));
  await page.click('#undo');
  await settled(page);
});

test('a reload keeps the tab\'s undo history', async () => {
  await settled(page);
  const tf = () => page.evaluate(() => JSON.stringify(window.runcast.tf.opacity));
  const t0 = await tf();
  await page.selectOption('#presets', { label: 'grey' });
  await settled(page);
  const t1 = await tf();
  await page.selectOption('#presets', { label: 'neghip' });
  await settled(page);
  const t2 = await tf();
  assert.ok(t0 !== t1 && t1 !== t2);
  await page.waitForTimeout(400); // stored
  await page.reload();
  await settled(page);
  assert.equal(await tf(), t2);
  assert.ok(!(await page.locator('#undo').isDisabled()), 'the reload lost the undo history');
  await page.click('#undo');
  await settled(page);
  assert.equal(await tf(), t1);
  await page.click('#undo');
  await settled(page);
  assert.equal(await tf(), t0);
  await page.click('#redo');
  await settled(page);
  assert.equal(await tf(), t1);
  await page.click('#undo');
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

test('a double-click on empty plot space leaves the TF and its history as they were', async () => {
  await settled(page);
  const before = await page.evaluate(() => [JSON.stringify(window.runcast.tf.opacity), window.runcast.timeline()]);
  // Between the first two points, well above the curve.
  const at = await page.evaluate(() => {
    const e = window.runcast.editor, r = e.cv.getBoundingClientRect(), o = e.tf.opacity;
    return { x: r.left + e.xToPx((o[0][0] + o[1][0]) / 2, r.width), y: r.top + e.aToY(0.97, r.height) };
  });
  await page.mouse.dblclick(at.x, at.y);
  await page.mouse.move(5, 5);
  await page.waitForTimeout(300);
  await settled(page);
  const after = await page.evaluate(() => [JSON.stringify(window.runcast.tf.opacity), window.runcast.timeline()]);
  assert.deepEqual(after, before);
});

test('a double-click on empty colour-bar space leaves the stops and their history as they were', async () => {
  await settled(page);
  const before = await page.evaluate(() => [JSON.stringify(window.runcast.tf.color), window.runcast.timeline()]);
  // Between the first two stops.
  const at = await page.evaluate(() => {
    const e = window.runcast.editor, r = e.cc.getBoundingClientRect(), c = e.tf.color;
    return { x: r.left + e.xToPx((c[0][0] + c[1][0]) / 2, r.width), y: r.top + r.height / 3 };
  });
  await page.evaluate(() => { document.getElementById('picker').click = () => {}; });
  await page.mouse.dblclick(at.x, at.y);
  await page.mouse.move(5, 5);
  await page.waitForTimeout(600);
  await settled(page);
  await page.evaluate(() => { delete document.getElementById('picker').click; });
  const after = await page.evaluate(() => [JSON.stringify(window.runcast.tf.color), window.runcast.timeline()]);
  assert.deepEqual(after, before);
});

test('the image is marked while the server has not answered the latest edit', async () => {
  await settled(page);
  assert.ok(await page.locator('#stale').isHidden());
  // The edits go nowhere, as to a stalled server.
  await page.evaluate(() => { const ws = window.runcast.socket(); ws.realSend = ws.send; ws.send = () => {}; });
  await page.selectOption('#presets', { label: 'grey' });
  await page.waitForFunction(() => !document.getElementById('stale').classList.contains('hidden'), null, { timeout: 5000 });
  assert.match(await page.textContent('#stale'), /waiting for the server/);
  assert.ok(await page.evaluate(() => document.getElementById('frame').classList.contains('stale')));
  await page.evaluate(() => { const ws = window.runcast.socket(); ws.send = ws.realSend; });
  await page.click('#undo');
  await settled(page);
  await page.waitForFunction(() => document.getElementById('stale').classList.contains('hidden'), null, { timeout: 5000 });
  assert.ok(!(await page.evaluate(() => document.getElementById('frame').classList.contains('stale'))));
});

test('Add range splits the last range instead of adding an empty one', async () => {
  await settled(page);
  await page.selectOption('select[name=mode]', 'two-level');
  await settled(page);
  const before = await page.evaluate(() => window.runcast.settings.levels);
  await page.click('#addlevel');
  await settled(page);
  const after = await page.evaluate(() => window.runcast.settings.levels);
  assert.equal(after.length, before.length + 1);
  const last = before[before.length - 1];
  const [x, y] = after.slice(-2);
  assert.equal(x.min, last.min);
  assert.equal(y.max, last.max);
  assert.ok(x.max === y.min && y.min > last.min && y.min < last.max, JSON.stringify(after));
  await page.selectOption('select[name=mode]', 'dvr');
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

test('keys act on a clicked point only while the pointer is over it; Tab and ] select one', async () => {
  await settled(page);
  await page.selectOption('select[name=mode]', 'dvr');
  const n = (await pointPos(page, 0)).n;
  const p = await pointPos(page, n - 1);
  await page.mouse.move(p.x, p.y);
  await page.mouse.down();
  await page.mouse.move(p.x - 4, p.y + 4);
  await page.mouse.up();
  await settled(page);
  // The press focused the plot; away from it, the keys leave the TF alone.
  const box = await page.locator('#frame').boundingBox();
  await page.mouse.move(box.x + 10, box.y + 10);
  const tf = await page.evaluate(() => JSON.stringify(window.runcast.forWire()));
  await page.keyboard.press('ArrowDown');
  await page.keyboard.press('Delete');
  await page.waitForTimeout(300);
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.forWire())), tf, 'keys acted off the plot');
  // Focused from the keyboard, ] picks the first point and Delete removes it, with the
  // pointer resting over an empty part of the plot.
  const r = await page.locator('#tf').boundingBox();
  await page.mouse.move(r.x + r.width / 2, r.y + 6);
  await page.focus('#tf');
  await page.keyboard.press(']');
  await page.keyboard.press(']');
  await page.keyboard.press('Delete');
  await settled(page);
  assert.equal((await pointPos(page, 0)).n, n - 1, 'Delete did not remove the selected point');
  await page.keyboard.press('Control+Z');
  await settled(page);
  await page.mouse.move(box.x + 10, box.y + 10);
});

test('undo walks back through both TFs in order and leaves the shading settings alone', async () => {
  await settled(page);
  await page.evaluate(() => { document.getElementById('tf2box').open = true; });
  const get = () => page.evaluate(() => ({ a: JSON.stringify(window.runcast.tf), b: JSON.stringify(window.runcast.tf2) }));
  const start = await get();
  await page.selectOption('select[name=mode]', 'shaded');
  await settled(page);
  // An edit of A, a change of ambient, an edit of B.
  const p = await pointPos(page, 1);
  await page.mouse.move(p.x, p.y);
  await page.keyboard.press('ArrowUp');
  await page.waitForTimeout(700);
  await page.fill('input[name=ambient]', '1.5');
  await page.locator('input[name=ambient]').dispatchEvent('change');
  // The field keeps the arrow keys while it has the focus.
  await page.evaluate(() => document.activeElement.blur());
  await lowerLastOfB(page);
  const edited = await get();
  assert.ok(edited.a !== start.a && edited.b !== start.b, JSON.stringify(await page.evaluate(() => window.runcast.timeline())));
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.equal((await get()).b, start.b, 'the first undo did not take back the edit of B');
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.deepEqual(await get(), start, 'the second undo did not take back the edit of A');
  assert.equal(await page.evaluate(() => window.runcast.settings.ambient), 1.5, 'undo reverted the ambient setting');
  await page.selectOption('select[name=mode]', 'dvr');
  await settled(page);
});

test('the colour stops can be edited from the keyboard', async () => {
  await settled(page);
  const tf = () => page.evaluate(() => JSON.parse(JSON.stringify(window.runcast.tf)));
  const steps = () => page.evaluate(() => window.runcast.timeline().done.length);
  const start = await tf();
  // With the pointer on an opacity point, the keys act on the point, even with the bar focused.
  const p = await pointPos(page, 1);
  await page.mouse.move(p.x, p.y);
  await page.focus('#colors');
  await page.keyboard.press('Delete');
  await settled(page);
  let now = await tf();
  assert.equal(now.opacity.length, start.opacity.length - 1, 'Delete over an opacity point did not remove it');
  assert.deepEqual(now.color, start.color);
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.deepEqual(await tf(), start);
  // Off the points, the focused bar takes them.
  await page.mouse.move(5, 5);
  await page.keyboard.press(']');
  await page.keyboard.press(']');
  assert.match(await page.locator('#announce').textContent(), /colour stop 2 of/);
  await page.keyboard.press('ArrowLeft');
  await settled(page);
  now = await tf();
  assert.deepEqual(now.opacity, start.opacity, 'a key on the colour bar moved an opacity point');
  assert.ok(now.color[1][0] < start.color[1][0], `the second stop did not move left: ${JSON.stringify(now.color)}`);
  // Keys that change nothing make no undo step.
  const n = await steps();
  await page.keyboard.press('ArrowUp');
  await settled(page);
  assert.equal(await steps(), n, 'ArrowUp made a step');
  assert.deepEqual((await tf()).color, now.color);
  // Insert on the last stop adds one between it and the one before.
  const m = now.color.length;
  for (let k = 0; k < m; k++) await page.keyboard.press(']');
  await page.keyboard.press('Insert');
  await settled(page);
  const ins = await tf();
  assert.equal(ins.color.length, m + 1, 'Insert added no stop');
  assert.ok(ins.color[m - 1][0] > ins.color[m - 2][0] && ins.color[m - 1][0] < ins.color[m][0],
    `the new stop is not between the last two: ${JSON.stringify(ins.color)}`);
  // Enter opens the picker for the stop; what is picked colours it. The browser's own colour
  // chooser is not opened: it opens at its own pace and took the next keys when it came up
  // late (a flaky run under load), so the picker's click is counted instead.
  await page.evaluate(() => {
    const k = document.getElementById('picker');
    window.pickerOpened = 0;
    k.click = () => { window.pickerOpened += 1; };
  });
  await page.keyboard.press('Enter');
  assert.equal(await page.evaluate(() => window.pickerOpened), 1, 'Enter did not open the picker');
  await page.evaluate(() => {
    const k = document.getElementById('picker');
    delete k.click;
    k.value = '#ff0000';
    k.dispatchEvent(new Event('input'));
  });
  await page.focus('#colors');
  await settled(page);
  now = await tf();
  assert.ok(now.color[m - 1][1] === 1 && now.color[m - 1][2] === 0 && now.color[m - 1][3] === 0,
    `the new stop is not red: ${JSON.stringify(now.color)}`);
  await page.keyboard.press('Delete');
  await settled(page);
  now = await tf();
  assert.equal(now.color.length, m, 'Delete removed no stop');
  assert.ok(!now.color.some((c) => c[1] === 1 && c[2] === 0 && c[3] === 0), 'Delete removed another stop');
  // The stop in hand is the next one, in the typed fields too.
  assert.equal(await page.textContent('#csn'), `${m} of ${m}`);
  // Undo takes the keyboard's edits back, the first of them last.
  for (let k = 0; k < 8 && JSON.stringify(await tf()) !== JSON.stringify(start); k++) {
    await page.keyboard.press('Control+Z');
    await settled(page);
  }
  assert.deepEqual(await tf(), start, 'undo did not bring the stops back');
  await page.evaluate(() => document.activeElement.blur());
});

test('the stop in hand takes a typed value and colour, within its neighbours, and Undo takes them back', async () => {
  await settled(page);
  // A TF of four stops.
  await page.selectOption('#presets', { label: 'neghip' });
  await settled(page);
  await page.mouse.move(5, 5);
  const start = await page.evaluate(() => JSON.stringify(window.runcast.tf.color));
  const c0 = JSON.parse(start);
  assert.ok(c0.length >= 3, `the TF has ${c0.length} colour stops`);
  await page.focus('#colors');
  // The second stop, from wherever the keys' stop was.
  for (let k = 0; k < c0.length; k++) await page.keyboard.press('[');
  await page.keyboard.press(']');
  assert.equal(await page.textContent('#csn'), `2 of ${c0.length}`);
  assert.equal(await page.inputValue('#csx'), String(+c0[1][0].toPrecision(6)));
  const before = await frameDigest(page);
  await page.fill('#csh', '#00ff00');
  await page.press('#csh', 'Enter');
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.tf.color[1].slice(1)), [0, 1, 0]);
  assert.notEqual((await frameDigest(page)).hash, before.hash, 'a typed colour left the image as it was');
  // Enter gives the keys back to the bar.
  assert.equal(await page.evaluate(() => document.activeElement.id), 'colors');
  // Past the next stop: held at it, and said so.
  const x2 = c0[2][0];
  await page.fill('#csx', String(x2 + 1e5));
  await page.press('#csx', 'Enter');
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.tf.color[1][0]), x2);
  let said = await page.evaluate(() => window.runcast.errors.splice(0));
  assert.equal(said.length, 1, JSON.stringify(said));
  assert.match(said[0], /would pass a neighbouring colour stop: it stopped at/);
  // A colour that is not #rrggbb is refused aloud, and changes nothing.
  const steps = await page.evaluate(() => window.runcast.timeline().done.length);
  await page.fill('#csh', 'green');
  await page.press('#csh', 'Enter');
  said = await page.evaluate(() => window.runcast.errors.splice(0));
  assert.match(said.join('\n'), /not of the form #rrggbb/);
  assert.equal(await page.evaluate(() => document.activeElement.id), 'csh', 'a refused colour took the focus away');
  assert.equal(await page.evaluate(() => window.runcast.timeline().done.length), steps);
  // Leaving a refused colour shows the stop's own again.
  await page.focus('#colors');
  await page.waitForFunction(() => document.getElementById('csh').value === '#00ff00', null, { timeout: 5000 });
  const mid = (c0[0][0] + x2) / 2;
  await page.fill('#csx', String(mid));
  await page.press('#csx', 'Enter');
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.tf.color[1][0]), mid);
  for (let k = 0; k < 3; k++) {
    await page.click('#undo');
    await settled(page);
  }
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.tf.color)), start);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
  await page.evaluate(() => document.activeElement.blur());
});

test('undoing a preset puts back the coefficients it set, and keeps those changed since', async () => {
  await settled(page);
  await page.selectOption('select[name=mode]', 'shaded');
  await settled(page);
  const setField = async (name, v) => {
    await page.fill(`input[name=${name}]`, String(v));
    await page.locator(`input[name=${name}]`).dispatchEvent('change');
  };
  const coef = () => page.evaluate(() => {
    const s = window.runcast.settings;
    return { ambient: s.ambient, diffuse: s.diffuse, specular: s.specular, shininess: s.shininess };
  });
  for (const [k, v] of [['ambient', 0.3], ['diffuse', 0.6], ['specular', 0.4], ['shininess', 30]]) await setField(k, v);
  await settled(page);
  const tf = await page.evaluate(() => JSON.stringify(window.runcast.tf));
  await page.selectOption('#presets', { label: 'ct-bone' });
  await settled(page);
  assert.deepEqual(await coef(), { ambient: 0.2, diffuse: 0.8, specular: 0.3, shininess: 20 }, 'the preset set its shading');
  await setField('specular', 0.9);
  await page.evaluate(() => document.activeElement.blur());
  await settled(page);
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.tf)), tf, 'undo did not take back the preset');
  assert.deepEqual(await coef(), { ambient: 0.3, diffuse: 0.6, specular: 0.9, shininess: 30 },
    'undo put back what the preset set and kept the specular set since');
  await page.keyboard.press('Control+Shift+Z');
  await settled(page);
  assert.deepEqual(await coef(), { ambient: 0.2, diffuse: 0.8, specular: 0.9, shininess: 20 }, 'redo');
  await page.selectOption('select[name=mode]', 'dvr');
  await settled(page);
});

test('a swap of A and B is undone and redone as one step', async () => {
  await settled(page);
  await page.evaluate(() => { document.getElementById('tf2box').open = true; });
  const get = () => page.evaluate(() => ({ a: JSON.stringify(window.runcast.tf), b: JSON.stringify(window.runcast.tf2) }));
  const steps = () => page.evaluate(() => window.runcast.timeline().done.length);
  // B made to differ from A: its last point a little lower.
  await lowerLastOfB(page);
  const start = await get(), n = await steps();
  assert.notEqual(start.a, start.b, 'A and B are the same');
  await page.click('#swapab');
  await settled(page);
  const swapped = await get();
  assert.notEqual(swapped.a, start.a, 'the swap did not change A');
  assert.equal(await steps(), n + 2, 'a swap is a step of each TF');
  assert.match(await page.getAttribute('#undo', 'title'), /TF A and TF B/);
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.deepEqual(await get(), start, 'one undo did not take back the whole swap');
  assert.equal(await steps(), n);
  await page.keyboard.press('Control+Shift+Z');
  await settled(page);
  assert.deepEqual(await get(), swapped, 'one redo did not swap again');
  await page.keyboard.press('Control+Z');
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.notEqual((await get()).b, start.b, 'the second undo did not reach the edit of B');
});

test('stored state that does not fit this server, or is damaged, gives way to the server\'s', async () => {
  await settled(page);
  const key = await page.evaluate(() => Object.keys(localStorage).find((k) => k.startsWith('runcast.v1:') && !k.endsWith(':imported')));
  const edit = (f) => page.evaluate(([k, src]) => {
    for (const st of [localStorage, sessionStorage]) {
      const v = JSON.parse(st.getItem(k));
      // eslint-disable-next-line no-new-func
      new Function('v', src)(v);
      st.setItem(k, JSON.stringify(v));
    }
  }, [key, f]);
  // A size above the server's limit is brought within it. (After the page's last save: one
  // still pending would be written over the edit when the page unloads.)
  await page.waitForTimeout(400);
  await edit('v.settings.width = 4096; v.settings.height = 4096;');
  await page.reload();
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.settings.width), 2048);
  // The size menu offers what the server takes, up to its limit (2048 by default).
  const sizes = await page.evaluate(() => [...document.querySelector('select[name=size]').options].map((o) => Number(o.value)));
  assert.deepEqual(sizes, [256, 384, 512, 768, 1024, 1536, 2048]);
  assert.equal(await page.evaluate(() => document.querySelector('select[name=size]').value), '2048');
  await page.selectOption('select[name=size]', '512');
  await settled(page);
  // The server started with another TF than the stored one was made under: the server's wins,
  // and Undo brings back the stored one.
  const stored = await page.evaluate(() => JSON.stringify(window.runcast.tf));
  await page.waitForTimeout(400);
  await edit('v.server.tf = { name: "another", opacity: [[0, 0]] };');
  await page.reload();
  await settled(page);
  const hello = await page.evaluate(() => window.runcast.hello.tf.name);
  assert.equal(await page.evaluate(() => window.runcast.tf.name), hello);
  await page.keyboard.press('Control+Z');
  await settled(page);
  assert.equal(await page.evaluate(() => JSON.stringify(window.runcast.tf)), stored, 'Undo did not bring back the stored TF');
  // The same for the view, which the page says.
  await page.waitForTimeout(400);
  await edit('v.server.camera.azimuth += 33; v.camera.azimuth = 5;');
  await page.reload();
  await settled(page);
  assert.deepEqual(await page.evaluate(() => window.runcast.camera), await page.evaluate(() => window.runcast.server.camera));
  assert.match(await page.locator('#messages').textContent(), /view runcast view was given/);
  // Said once: the page stores what it started from, and a reload keeps it quietly.
  await page.waitForTimeout(400);
  await page.reload();
  await settled(page);
  assert.doesNotMatch(await page.locator('#messages').textContent(), /view runcast view was given/);
  // The same for the settings: the server's, when it started with others than the stored
  // ones were made under.
  await page.waitForTimeout(400);
  await edit('v.server.settings = { ...v.server.settings, mode: "mip" }; v.settings.mode = "average";');
  await page.reload();
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.settings.mode), await page.evaluate(() => window.runcast.hello.settings.mode));
  assert.match(await page.locator('#messages').textContent(), /settings runcast view was given/);
  // Damaged parts are left out; the page still renders.
  await page.waitForTimeout(400);
  await edit('v.tf.opacity = [null]; v.tf2.color = null; v.camera.up = [1e-50, 0, 0]; v.settings.mode = "bogus"; v.settings.levels = "abc";');
  await page.evaluate((k) => localStorage.setItem(`${k}:imported`, JSON.stringify([{ opacity: [[0, 1]], color: null }])), key);
  await page.reload();
  await settled(page);
  assert.equal(await page.evaluate(() => window.runcast.tf.name), hello);
  assert.deepEqual(await page.evaluate(() => window.runcast.camera.up), await page.evaluate(() => window.runcast.server.camera.up));
  assert.equal(await page.evaluate(() => window.runcast.settings.mode), 'dvr');
  assert.deepEqual(await page.evaluate(() => window.runcast.imported), []);
  assert.deepEqual(await page.evaluate(() => window.runcast.errors), []);
});

test('the page starts in the mode, size and run options runcast view was given', async () => {
  const own = await startServer(['phantom:shepp-logan:32', '--mode', 'shaded', '--size', '256',
    '--threshold', '2', '--smooth', 'median3', '--background', '0.2,0.2,0.2']);
  const b = await launch();
  try {
    const p = b.ctx.pages()[0] || await b.ctx.newPage();
    await p.goto(own.url);
    await settled(p);
    const s = await p.evaluate(() => window.runcast.settings);
    assert.equal(s.mode, 'shaded');
    assert.equal(s.width, 256);
    assert.equal(s.error_threshold, 2);
    assert.equal(s.smoothing, 'median3');
    assert.deepEqual(s.background, [0.2, 0.2, 0.2]);
    assert.equal(await p.evaluate(() => document.querySelector('select[name=mode]').value), 'shaded');
    assert.equal((await frameDigest(p)).w, 256);
  } finally {
    await b.ctx.close();
    own.proc.kill();
  }
});

test('median input-to-frame latency over 50 edits at 512x512 on the CT head', async (t) => {
  const ct = path.resolve(root, '../shared/data/cthead.nhdr');
  if (!fs.existsSync(ct)) {
    // As in the Rust tests: missing shared data is a skip, said so, unless asked for.
    assert.notEqual(process.env.RUNCAST_REQUIRE_SHARED_DATA, '1', `${ct} not found, and RUNCAST_REQUIRE_SHARED_DATA asks for it`);
    t.skip(`${ct} not found`);
    return;
  }
  const srv = await startServer([ct]);
  const p2 = await browser.ctx.newPage();
  try {
    await p2.goto(srv.url);
    await p2.evaluate(() => localStorage.clear());
    await p2.reload();
    await settled(p2, 120000);
    // Drag the skin opacity point up and down: each mouse move is one edit.
    const n = (await pointPos(p2, 0)).n;
    const idx = Math.min(3, n - 1);
    const start = await pointPos(p2, idx);
    await p2.mouse.move(start.x, start.y);
    await p2.mouse.down();
    const from = await p2.evaluate(() => window.runcast.latencies.length);
    for (let k = 1; k <= 50; k++) {
      const v0 = await p2.evaluate(() => window.runcast.version);
      await p2.mouse.move(start.x + (k % 5), start.y - 2 * (k % 20) - 1);
      await p2.waitForFunction((v) => window.runcast.version > v, v0, { timeout: 10000, polling: 5 }).catch(() => {});
      await settled(p2);
      await p2.waitForFunction((v) => window.runcast.latencies.some((l) => l.version >= v), v0 + 1, { timeout: 10000, polling: 5 });
    }
    await p2.mouse.up();
    const all = (await p2.evaluate((f) => window.runcast.latencies.slice(f), from)).filter((l) => !l.preview);
    const med = (k) => {
      const v = all.map((l) => l[k]).filter(Number.isFinite).sort((a, b) => a - b);
      return v.length ? v[Math.floor(v.length / 2)] : NaN;
    };
    const lat = all.map((l) => l.ms).sort((a, b) => a - b);
    const median = lat[Math.floor(lat.length / 2)];
    console.log(`# latency parts (medians): server render ${med('render_ms').toFixed(1)} ms (${med('server_ms').toFixed(1)} ms from mailbox to socket), frame received ${med('received').toFixed(1)} ms, drawn ${med('drawn').toFixed(1)} ms, painted ${median.toFixed(1)} ms after the input`);
    const status = await p2.locator('#status').innerText();
    console.log(`# latency: median input-to-painted-frame ${median.toFixed(1)} ms over ${lat.length} edits (512x512, cthead; min ${lat[0].toFixed(1)}, max ${lat[lat.length - 1].toFixed(1)})`);
    console.log(`# status: ${status.replace(/\s+/g, ' ')}`);
    assert.ok(lat.length >= 40, `only ${lat.length} measured frames`);
    await p2.screenshot({ path: path.join(artifacts, 'cthead.png') });
  } finally {
    await p2.close();
    srv.proc.kill();
  }
});
