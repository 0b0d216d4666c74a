// Takes the README screenshot: the CT head, skin and bone, shaded. Usage:
//   RUNCAST_BIN=... node screenshot.mjs [OUT.png]
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';

const here = path.dirname(fileURLToPath(import.meta.url));
const out = process.argv[2] || path.join(here, 'artifacts', 'readme.png');
const bin = path.resolve(process.env.RUNCAST_BIN || path.join(here, '..', 'target', 'release', 'runcast'));
// A relative path from the repository root, so the page header shows no machine path.
const root = path.resolve(here, '..');
const ct = '../shared/data/cthead.nhdr';
const proc = spawn(bin, ['view', ct, '--port', '0'], { cwd: root, stdio: ['ignore', 'pipe', 'inherit'] });
const url = await new Promise((resolve) => {
  let s = '';
  proc.stdout.on('data', (d) => { s += d; const m = s.match(/http:\S+/); if (m) resolve(m[0]); });
});
const dir = fs.mkdtempSync(path.join(os.tmpdir(), 'runcast-shot-'));
const ctx = await chromium.launchPersistentContext(dir, {
  executablePath: '/usr/bin/chromium', headless: true, viewport: { width: 1400, height: 860 },
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
const page = ctx.pages()[0] || await ctx.newPage();
const settled = () => page.waitForFunction(() => {
  const r = window.runcast;
  return r && r.lastFrame && !r.lastFrame.preview && r.lastFrame.version === r.version && r.version > 0;
}, null, { timeout: 120000 });
await page.goto(url);
await settled();
await page.selectOption('#presets', { label: 'ct-skin-bone' });
await page.selectOption('select[name=mode]', 'shaded');
await settled();
// The UNC head's first slice is the top of the head: upright with up = -z (as in the README).
await page.evaluate(() => { Object.assign(window.runcast.camera, { up: [0, 0, -1], azimuth: 30, elevation: 0, zoom: 1.25 }); });
const box = await page.locator('#frame').boundingBox();
await page.mouse.move(box.x + box.width / 2, box.y + box.height / 2);
await page.mouse.down();
for (let k = 1; k <= 10; k++) await page.mouse.move(box.x + box.width / 2 - 4 * k, box.y + box.height / 2 - 2 * k);
await page.mouse.up();
await settled();
await page.screenshot({ path: out });
console.log(`wrote ${out}`);
await ctx.close();
fs.rmSync(dir, { recursive: true, force: true });
proc.kill();
