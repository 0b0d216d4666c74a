// runcast view: one WebSocket, a versioned stream of edits out, frames tagged with the version
// they show back. The server renders the latest state only, so the page sends every edit.

import { TFEditor } from './tfeditor.js';
import { toDataUnits, cleanName, clone, forWire, store, load, hexToRgb, rgbToHex } from './tfmodel.js';

const $ = (id) => document.getElementById(id);
const token = new URLSearchParams(location.search).get('token') || '';

// Everything a test or a curious user may want to read.
const state = window.runcast = {
  version: 0, hello: null, tf: null, tf2: null, camera: null, settings: null,
  frames: 0, fullFrames: 0, previews: 0, lastFrame: null, latencies: [], errors: [],
  presets: [], imported: [],
};
const sentAt = new Map(); // version -> input time (performance.now clock)
let ws = null;
let storeKey = 'runcast.tf';

const editor = new TFEditor($('tf'), $('colors'), $('picker'), (t) => { edited(histA); sendTF(t); persist(); });
const editor2 = new TFEditor($('tf2'), $('colors2'), $('picker2'), (t) => { edited(histB); sendTF2(t); persist(); });
// The plots' windows are kept with the page's work.
editor.onView = editor2.onView = () => { if (state.hello) persist(); };
// What the keys picked or changed, for screen readers.
editor.say = editor2.say = (m) => { $('announce').textContent = m; };
state.editor = editor;
state.editor2 = editor2;
state.forWire = () => forWire(state.tf);

function log(msg, err = false) {
  const d = document.createElement('div');
  d.textContent = `${new Date().toLocaleTimeString()}  ${msg}`;
  if (err) {
    d.className = 'err';
    state.errors.push(msg);
    // Also in the status line under the image, where it is seen, for a while.
    const st = $('st-error');
    st.textContent = msg;
    clearTimeout(log.timer);
    log.timer = setTimeout(() => { st.textContent = ''; }, 15000);
  }
  $('messages').prepend(d);
  while ($('messages').childNodes.length > 40) $('messages').lastChild.remove();
}

function send(msg, t = performance.now()) {
  if (!ws || ws.readyState !== WebSocket.OPEN) return;
  if ('version' in msg) sentAt.set(msg.version, t);
  ws.send(JSON.stringify(msg));
}

function next() { return ++state.version; }

// TF edits keep at most one message in flight: until the server has taken the last one from
// its mailbox (a "taken" message, sent when it starts rendering it) or answered it (a frame or
// an error), newer edits only mark their TF dirty (keeping the earliest input time for the
// latency), and the latest state goes out then. So the server always has the next edit waiting
// while it renders, and never more than one.
let inflight = 0; // version of the unanswered TF message, 0 when none
let inflightTimer = 0;
const dirty = new Map(); // 'tf' | 'tf2' -> earliest input time
function sendEdit(type, t = performance.now()) {
  if (inflight) {
    if (!dirty.has(type)) dirty.set(type, t);
    return;
  }
  const version = next();
  send({ type, version, tf: forWire(type === 'tf' ? state.tf : state.tf2) }, t);
  inflight = version;
  clearTimeout(inflightTimer);
  inflightTimer = setTimeout(() => answered(version), 500); // never wait forever
}
function answered(version) {
  if (!inflight || version < inflight) return;
  inflight = 0;
  clearTimeout(inflightTimer);
  const pending = [...dirty];
  dirty.clear();
  for (const [type, t] of pending) {
    if (inflight) dirty.set(type, t);
    else sendEdit(type, t);
  }
}
function sendTF(t) { sendEdit('tf', t); }
function sendTF2(t) { sendEdit('tf2', t); }

let persistTimer = 0;
const MAX_IMPORTED = 256;
function persist() {
  clearTimeout(persistTimer);
  persistTimer = setTimeout(flushPersist, 200);
}
// Also when the page goes (a reload, a closed tab): the last edit must not be lost with it.
function flushPersist() {
  if (!persistTimer) return;
  clearTimeout(persistTimer);
  persistTimer = 0;
  const ok = store(storeKey, {
    tf: state.tf, tf2: state.tf2, settings: state.settings, camera: state.camera, server: state.server,
    ui: { logHist: editor.logHist, logOpacity: editor.logOpacity, views: [editor.view, editor2.view] },
  });
  if (!ok && !flushPersist.warned) {
    flushPersist.warned = true;
    log('the browser refused to keep this page\'s work (storage full or blocked): save the TF to a file', true);
  }
  storeHistory();
}

// The undo history is this tab's (sessionStorage): a reload keeps it, a new tab starts its
// own. Past 2 MB (200 steps of large TFs) it is not kept, as the browser's quota is shared.
const historyKey = () => `${storeKey}:history`;
function storeHistory() {
  const strip = (e) => ({ tf: e.tf, coef: e.coef || null, set: e.set || null, joint: e.joint || 0 });
  const h = {
    a: { past: histA.past.map(strip), future: histA.future.map(strip) },
    b: { past: histB.past.map(strip), future: histB.future.map(strip) },
    done: done.map((x) => x.which), undone: undone.map((x) => x.which),
  };
  try {
    const text = JSON.stringify(h);
    if (text.length > 2e6) sessionStorage.removeItem(historyKey());
    else sessionStorage.setItem(historyKey(), text);
  } catch { /* blocked or full: the history lasts until the page closes */ }
}
// Puts back the stored history where it holds together (its counts match its timeline; it is
// written with the TFs shown, and read only where those are the ones restored); else none.
function restoreHistory() {
  let h = null;
  try { h = JSON.parse(sessionStorage.getItem(historyKey()) || 'null'); } catch { return; }
  if (!h || typeof h !== 'object') return;
  const steps = (l) => Array.isArray(l) && l.length <= 200 && l.every((e) => e && isTF(e.tf)
    && (e.coef === null || typeof e.coef === 'object') && (e.set === null || typeof e.set === 'object')
    && Number.isInteger(e.joint));
  const whiches = (l) => Array.isArray(l) && l.every((w) => w === 'tf' || w === 'tf2');
  if (!h.a || !h.b || ![h.a.past, h.a.future, h.b.past, h.b.future].every(steps) || !whiches(h.done) || !whiches(h.undone)) return;
  const count = (l, w) => l.filter((x) => x === w).length;
  if (count(h.done, 'tf') !== h.a.past.length || count(h.done, 'tf2') !== h.b.past.length
    || count(h.undone, 'tf') !== h.a.future.length || count(h.undone, 'tf2') !== h.b.future.length) return;
  const of = (w) => (w === 'tf' ? histA : histB);
  // Each TF as a loaded one is made (points sorted, a missing colour list empty).
  const v = state.hello.volume;
  const norm = (l) => l.map((e) => ({ ...e, tf: toDataUnits(e.tf, v) }));
  histA.past = norm(h.a.past); histA.future = norm(h.a.future);
  histB.past = norm(h.b.past); histB.future = norm(h.b.future);
  done.length = 0; undone.length = 0;
  done.push(...h.done.map(of));
  undone.push(...h.undone.map(of));
  joints = Math.max(0, ...[...h.a.past, ...h.a.future, ...h.b.past, ...h.b.future].map((e) => e.joint));
}
window.addEventListener('pagehide', flushPersist);
document.addEventListener('visibilitychange', () => { if (document.visibilityState === 'hidden') flushPersist(); });

// Settings --------------------------------------------------------------------------------------
// What readSettings found wrong in the fields, reported by sendSettings once (not again with
// every other change while the field stays wrong), and taken off the status line when mended.
let problems = [], reported = [];
function readSettings() {
  problems = [];
  const f = $('settings').elements;
  const num = (n, d) => { const v = parseFloat(f[n].value); return Number.isFinite(v) ? v : d; };
  const d = state.hello.settings;
  const size = parseInt(f.size.value, 10) || 512;
  const prev = state.settings || d;
  // Fields the server would refuse are brought into range (and shown so), or keep their last
  // good value with a message: one bad field must not hold back every other setting.
  // What is sent is what the field shows.
  const clamped = (n, lo, hi, dflt) => {
    const v = r3(Math.min(hi, Math.max(lo, num(n, dflt))));
    if (String(v) !== f[n].value) f[n].value = String(v);
    return v;
  };
  let light = null;
  f.light.setCustomValidity('');
  if (!f.headlight.checked) {
    const v = f.light.value.split(',').map((x) => (x.trim() === '' ? NaN : Number(x)));
    if (v.length === 3 && v.every(Number.isFinite) && v.some((x) => x !== 0)) light = v;
    else {
      light = prev.light || null;
      f.light.setCustomValidity('three numbers x,y,z, not all zero');
      problems.push(light
        ? 'light x,y,z needs three numbers, not all zero; the last light is kept'
        : 'light x,y,z needs three numbers, not all zero; the headlight is used until then');
    }
  }
  // A whole number of domain units: the field shows the one sent.
  const threshold = Math.round(clamped('error_threshold', 0, 64, d.error_threshold));
  if (String(threshold) !== f.error_threshold.value) f.error_threshold.value = String(threshold);
  const weight = f.merge_weight.value.trim();
  let mergeWeight = optNum(weight);
  if (weight !== '' && mergeWeight === null) {
    problems.push('merge weight must be a number within 0..1 (blank adds the two images); the images are added');
    f.merge_weight.value = '';
  } else if (mergeWeight !== null && (mergeWeight < 0 || mergeWeight > 1)) {
    // Like the other fields: out of range is brought to the nearest end.
    mergeWeight = Math.min(1, Math.max(0, mergeWeight));
    problems.push(`merge weight must be within 0..1; ${mergeWeight} is used`);
    f.merge_weight.value = String(mergeWeight);
  }
  if (f.win_width.value.trim() !== '' && optNum(f.win_width.value, (x) => x > 0) === null) {
    problems.push('window width must be positive; the whole value range is shown');
    f.win_width.value = '';
  }
  return {
    mode: f.mode.value, strategy: f.strategy.value,
    width: size, height: size,
    error_threshold: threshold,
    encoder: f.encoder.value, smoothing: f.smoothing.value,
    ambient: clamped('ambient', 0, 4, d.ambient), diffuse: clamped('diffuse', 0, 4, d.diffuse),
    specular: clamped('specular', 0, 4, d.specular), shininess: clamped('shininess', 0, 1000, d.shininess),
    light, png: f.png.checked, partial_frames: true, background: hexToRgb(f.background.value),
    attenuated: f.attenuated.checked,
    merge_weight: mergeWeight,
    window: readWindow(f),
    levels: readLevels(),
  };
}

// Mode parameters -----------------------------------------------------------------------------
// Blank or invalid fields fall back to the mode's default, so the page never sends NaN.
function optNum(text, ok = () => true) {
  if (String(text).trim() === '') return null;
  const v = Number(text);
  return Number.isFinite(v) && ok(v) ? v : null;
}
function readWindow(f) {
  const c = optNum(f.win_center.value), w = optNum(f.win_width.value, (x) => x > 0);
  return c === null || w === null ? null : { center: c, width: w };
}
const LOCAL_MODES = ['dvr', 'mip', 'xray', 'average'];
function readLevels() {
  const max = state.hello ? state.hello.limits.max_levels || 64 : 64;
  const out = [];
  for (const row of $('levels').querySelectorAll('.level')) {
    const lo = row.querySelector('.lmin'), hi = row.querySelector('.lmax');
    const a = optNum(lo.value), b = optNum(hi.value);
    if (a === null || b === null) {
      problems.push('a value range with a blank or non-numeric end is left out until it has both');
      continue;
    }
    // A range typed backwards is turned round where it is shown too.
    if (a > b) { lo.value = String(b); hi.value = String(a); }
    out.push({ min: Math.min(a, b), max: Math.max(a, b), mode: row.querySelector('.lmode').value });
  }
  return out.slice(0, max);
}
function addLevelRow(l) {
  const row = document.createElement('div');
  row.className = 'level';
  const num = (cls, v, title) => {
    const i = document.createElement('input');
    i.type = 'number'; i.step = 'any'; i.className = cls; i.title = title; i.value = +Number(v).toPrecision(12);
    return i;
  };
  const sel = document.createElement('select');
  sel.className = 'lmode';
  for (const m of LOCAL_MODES) sel.add(new Option(m, m));
  sel.value = LOCAL_MODES.includes(l.mode) ? l.mode : 'dvr';
  const del = document.createElement('button');
  del.type = 'button'; del.textContent = '×'; del.title = 'Remove this range';
  del.addEventListener('click', () => { row.remove(); sendSettings(); });
  row.append(num('lmin', l.min, 'from (inclusive)'), num('lmax', l.max, 'to (inclusive)'), sel, del);
  $('levels').append(row);
}
function writeLevels(levels) {
  $('levels').replaceChildren();
  for (const l of Array.isArray(levels) ? levels : []) {
    if (l && typeof l === 'object' && finite(l.min) && finite(l.max)) addLevelRow(l);
  }
}
// A new range splits the last one in two, so that it covers values the data has (the last
// range usually reaches the top of the data: a range above it would hold nothing).
$('addlevel').addEventListener('click', () => {
  const [lo, hi] = state.hello.volume.value_range;
  const rows = $('levels').querySelectorAll('.level');
  const last = rows[rows.length - 1];
  const a = last ? optNum(last.querySelector('.lmin').value) : null;
  const b = last ? optNum(last.querySelector('.lmax').value) : null;
  const mid = a !== null && b !== null ? +(a + (b - a) / 2).toPrecision(12) : NaN;
  if (a !== null && b !== null && !(mid > a && mid < b)) {
    log('the last range is too narrow to split', true);
    return;
  }
  if (a !== null && b !== null && b > a) {
    last.querySelector('.lmax').value = String(mid);
    const mode = last.querySelector('.lmode').value;
    const other = LOCAL_MODES[(LOCAL_MODES.indexOf(mode) + 1) % LOCAL_MODES.length];
    addLevelRow({ min: mid, max: b, mode: other });
  } else {
    addLevelRow({ min: lo + 0.3 * (hi - lo), max: hi, mode: 'xray' });
  }
  sendSettings();
});
// Modes that do not use the TF as DVR does say so by the TF's plots.
const TF_NOTES = {
  average: 'average: the mean value along each ray through the grey window (Rendering); the TF is not used',
  minip: 'MinIP: the TF colour of the smallest value along each ray, where the TF gives it any opacity (attenuated: weighted by it); around a scan that value is air, which most TFs leave transparent',
  mip: 'MIP: the TF colour of the largest value along each ray, where the TF gives it any opacity (attenuated: weighted by it)',
  xray: 'X-ray: the TF opacity as attenuation along each ray, drawn white; the TF colour is not used',
};
function showModeOptions() {
  const m = $('settings').elements.mode.value;
  const note = TF_NOTES[m];
  $('tfunused').textContent = note || '';
  $('tfunused').classList.toggle('hidden', !note);
  for (const id of ['tf', 'colors', 'tf2', 'colors2']) $(id).classList.toggle('unused', m === 'average');
  $('colors').classList.toggle('unused', m === 'average' || m === 'xray');
  for (const el of document.querySelectorAll('.mode-opt')) el.classList.toggle('hidden', !el.dataset.modes.split(' ').includes(m));
  if (m === 'merge' || m === 'intermix') $('tf2box').open = true;
}

function writeSettings(s) {
  const f = $('settings').elements;
  f.mode.value = s.mode; f.strategy.value = s.strategy;
  if (![...f.size.options].some((o) => o.value === String(s.width))) f.size.add(new Option(String(s.width)));
  f.size.value = String(s.width);
  f.error_threshold.value = s.error_threshold;
  f.encoder.value = s.encoder; f.smoothing.value = s.smoothing;
  f.ambient.value = r3(s.ambient); f.diffuse.value = r3(s.diffuse); f.specular.value = r3(s.specular);
  f.shininess.value = r3(s.shininess);
  f.headlight.checked = !s.light;
  f.light.disabled = f.headlight.checked;
  if (s.light) f.light.value = s.light.map((x) => +Number(x).toPrecision(6)).join(',');
  f.png.checked = !!s.png;
  f.background.value = rgbToHex(s.background || [0, 0, 0]);
  f.attenuated.checked = !!s.attenuated;
  f.merge_weight.value = s.merge_weight == null ? '' : s.merge_weight;
  f.win_center.value = s.window ? s.window.center : '';
  f.win_width.value = s.window ? s.window.width : '';
  writeLevels(s.levels);
  showModeOptions();
}

// `remember`: false when the page only brings the server to what it restored, so that opening or
// reloading a tab does not make its state the latest of the volume's (which a new tab starts from).
function sendSettings(t, remember = true) {
  const f = $('settings').elements;
  // Two-level without ranges is plain DVR: entering it starts from a useful pair (low values
  // X-ray, high MIP). Once there, removing every range is the user's choice.
  const entering = f.mode.value === 'two-level' && state.settings && state.settings.mode !== 'two-level';
  if (entering && !$('levels').querySelector('.level')) {
    const [lo, hi] = state.hello.volume.value_range, r = hi - lo;
    addLevelRow({ min: lo + 0.2 * r, max: lo + 0.4 * r, mode: 'xray' });
    addLevelRow({ min: lo + 0.4 * r, max: hi, mode: 'mip' });
  }
  showModeOptions();
  state.settings = readSettings();
  for (const p of problems) if (!reported.includes(p)) log(p, true);
  if (reported.includes($('st-error').textContent) && !problems.includes($('st-error').textContent)) {
    $('st-error').textContent = '';
  }
  reported = problems;
  const c = $('frame');
  if (c.width !== state.settings.width) { c.width = state.settings.width; c.height = state.settings.height; }
  send({ type: 'settings', version: next(), ...state.settings }, t);
  if (remember) persist();
}

$('settings').addEventListener('change', (e) => sendSettings(e.timeStamp));
$('settings').addEventListener('submit', (e) => e.preventDefault());

// Presets, files ------------------------------------------------------------------------------
function fillPresets() {
  const sel = $('presets');
  sel.replaceChildren(new Option('Presets…', ''));
  const group = (label, list, prefix, keep = () => true) => {
    const g = document.createElement('optgroup');
    g.label = label;
    list.forEach((p, i) => { if (keep(p)) g.append(new Option(p.name || `#${i + 1}`, `${prefix}${i}`)); });
    if (g.children.length) sel.append(g);
  };
  // Presets in HU mean nothing on a volume that is not a CT: apart, and said so.
  const ct = !!(state.hello && state.hello.volume.ct);
  const hu = (p) => p.units === 'hu' && !ct;
  group('Built-in', state.presets, 'b', (p) => !hu(p));
  group('In HU, for CT (not this volume)', state.presets, 'b', hu);
  group('Imported', state.imported, 'i');
  // TF B picks from the same lists.
  $('presets2').replaceChildren(...[...sel.childNodes].map((n) => n.cloneNode(true)));
  $('presets2').options[0].text = 'Presets for B…';
}

function applyTF2(tf, t) {
  huNote(tf);
  $('presets2').value = '';
  newStep(histB);
  state.tf2 = toDataUnits(tf, state.hello.volume);
  editor2.setTF(state.tf2);
  showAll(editor2);
  sendTF2(t);
  persist();
  settleHistory(histB);
  showHistory();
}
$('presets2').addEventListener('change', (e) => {
  const v = e.target.value;
  if (!v) return;
  const tf = (v[0] === 'b' ? state.presets : state.imported)[parseInt(v.slice(1), 10)];
  if (tf) applyTF2(clone(tf), e.timeStamp);
  // The menu keeps showing it (the arrow keys walk the presets from there) until an edit.
  e.target.value = v;
});
$('copyab').addEventListener('click', (e) => applyTF2(clone(state.tf), e.timeStamp));
// Swapping is how TF B is saved to a file or edited with TF A's tools: a step of each TF,
// undone and redone as one.
$('swapab').addEventListener('click', (e) => {
  const a = clone(state.tf), b = clone(state.tf2);
  joint = ++joints;
  try {
    applyTF2(a, e.timeStamp);
    applyTF(b, e.timeStamp, false);
  } finally {
    joint = 0;
  }
});

// Undo and redo ---------------------------------------------------------------------------------
// TF A and TF B each keep their steps, and one timeline says in which order they were made, so
// Undo walks back through both as they were edited. A step is one gesture: from a press on the
// TF's plots to its release (a click, a drag), or edits without a press (the colour picker, the
// keys) until GESTURE_MS pass without one. `stable` is the TF as the last step left it: what the
// next step is undone to. A step that set the shading coefficients (a preset, a file) keeps
// those it replaced and those it set, and only such a step puts them back, those the user has
// not changed since: the coefficients are settings, which undo otherwise leaves alone.
const GESTURE_MS = 600;
function makeHistory(which, ed) {
  return { which, ed, past: [], future: [], stable: null, open: false, pressed: false, timer: 0 };
}
const histA = makeHistory('tf', editor), histB = makeHistory('tf2', editor2);
const done = [], undone = []; // the histories of the steps, oldest first
// While `joint` is set, the steps made share it, and undo and redo take them together.
let joint = 0, joints = 0;
state.timeline = () => ({ done: done.map((h) => h.which), undone: undone.map((h) => h.which) });
const tfOf = (h) => (h.which === 'tf' ? state.tf : state.tf2);
function coefficients() {
  const s = state.settings;
  return s ? { ambient: s.ambient, diffuse: s.diffuse, specular: s.specular, shininess: s.shininess, light: s.light } : null;
}
const snapshot = (h, coef = false) => ({ tf: clone(tfOf(h)), coef: coef ? coefficients() : null });
// What the latest step cleared to redo, so that a step taken back at once (a double-click's
// first click) can give it back.
let cleared = null;
function pushStep(h, entry) {
  const e = joint ? { ...entry, joint } : entry;
  h.past.push(e);
  done.push(h);
  if (h.past.length > 200) dropOldest(h);
  cleared = { entry: e, a: histA.future, b: histB.future, undone: undone.slice() };
  histA.future = []; histB.future = []; undone.length = 0;
  return e;
}
// Forgets h's oldest step, with every step made before it (the other TF's: they could not be
// undone without it) and, if it was half of a swap, the other half.
function dropOldest(h) {
  const i = done.indexOf(h);
  if (i < 0) return;
  let cut = i + 1;
  const first = h.past[0], o = h === histA ? histB : histA;
  const next = done[cut] === o ? o.past[done.slice(0, cut).filter((x) => x === o).length] : null;
  if (first && first.joint && next && next.joint === first.joint) cut += 1;
  for (const x of done.splice(0, cut)) x.past.shift();
}
// The preset menu of a TF shows the preset chosen until the TF changes otherwise.
const presetMenu = (h) => $(h === histA ? 'presets' : 'presets2');
function edited(h) {
  presetMenu(h).value = '';
  if (!h.open && h.stable) pushStep(h, h.stable);
  h.open = true;
  clearTimeout(h.timer);
  if (!h.pressed) h.timer = setTimeout(() => settleHistory(h), GESTURE_MS);
  showHistory();
}
function settleHistory(h = histA) {
  clearTimeout(h.timer);
  h.open = false;
  if (tfOf(h)) h.stable = snapshot(h);
}
// A whole new TF (a preset, a file, a copy) is a step of its own.
function newStep(h, coef = false) {
  if (!tfOf(h)) return null;
  settleHistory(h);
  return pushStep(h, coef ? { ...h.stable, coef: coefficients() } : h.stable);
}
for (const h of [histA, histB]) {
  for (const c of [h.ed.cv, h.ed.cc]) {
    // Capturing, so that the step starts before the editor handles the press.
    c.addEventListener('pointerdown', () => { settleHistory(h); h.pressed = true; }, { capture: true });
    const release = () => { h.pressed = false; settleHistory(h); };
    c.addEventListener('pointerup', release);
    c.addEventListener('pointercancel', release);
  }
}
// What a step changed: one TF, or both (a swap).
const tfLabel = (h, s) => (s && s.joint ? 'TF A and TF B' : h === histA ? 'TF A' : 'TF B');
function showHistory() {
  const u = done[done.length - 1], r = undone[undone.length - 1];
  const us = u && u.past[u.past.length - 1], rs = r && r.future[r.future.length - 1];
  $('undo').disabled = !u;
  $('redo').disabled = !r;
  $('undo').title = u ? `Undo the last edit, of ${tfLabel(u, us)} (Ctrl+Z)` : 'Undo (Ctrl+Z)';
  $('redo').title = r ? `Redo the edit of ${tfLabel(r, rs)} (Ctrl+Shift+Z or Ctrl+Y)` : 'Redo (Ctrl+Shift+Z or Ctrl+Y)';
}
// The coefficients a step that set them (`set`, from `coef`) goes back to: those still as it
// set them; any the user changed since stay as they are.
function restored(s, c) {
  if (!s.set) return s.coef;
  const same = (a, b) => JSON.stringify(a) === JSON.stringify(b);
  return Object.fromEntries(Object.keys(c).map((k) => [k, same(c[k], s.set[k]) ? s.coef[k] : c[k]]));
}
function step(h, from, to) {
  settleHistory(h);
  const s = from.pop();
  if (!s) return;
  const c = coefficients();
  const put = s.coef && c ? restored(s, c) : null;
  // Stepping back the other way restores what this step changed, from what it puts.
  to.push({ tf: clone(tfOf(h)), coef: put ? c : null, set: put, joint: s.joint || 0 });
  const tf = clone(s.tf);
  presetMenu(h).value = '';
  if (h.which === 'tf') state.tf = tf; else state.tf2 = tf;
  h.ed.setTF(tf);
  sendEdit(h.which);
  if (put && JSON.stringify(put) !== JSON.stringify(c)) writeCoefficients(put);
  persist();
  h.stable = snapshot(h);
  showTFName();
}
// Not in the middle of a drag: its point may not be in the TF it would step to.
const busy = () => editor.drag || editor2.drag;
// Moves the latest step of the timeline `from` to `to`: back through the TF's past (undo), or
// forward through its future (redo).
function travel(from, to, back) {
  if (!from.length || busy()) return;
  // The steps of one joint gesture (a swap) go together.
  let joined = 0;
  for (;;) {
    const h = from[from.length - 1];
    const s = h && (back ? h.past : h.future).at(-1);
    if (!s && !joined) from.pop(); // a history left without steps: nothing to walk
    if (!s || (joined && s.joint !== joined)) break;
    from.pop();
    if (back) step(h, h.past, h.future); else step(h, h.future, h.past);
    to.push(h);
    joined = s.joint || 0;
    if (!joined) break;
  }
  showHistory();
}
const undo = () => travel(done, undone, true);
const redo = () => travel(undone, done, false);
// A double-click on empty plot space: its first click's point goes, with its step, and what
// there was to redo comes back. False where that step is not the latest (the editor then
// removes the point as a step of its own).
for (const h of [histA, histB]) {
  h.ed.onCancelAdd = () => {
    settleHistory(h);
    if (done[done.length - 1] !== h || busy()) return false;
    const last = h.past[h.past.length - 1], c = cleared;
    undo();
    const r = undone.pop();
    if (r) r.future.pop();
    // What was there to redo before the click, back.
    if (c && c.entry === last) {
      histA.future = c.a; histB.future = c.b;
      undone.length = 0; undone.push(...c.undone);
    }
    showHistory();
    return true;
  };
}
$('undo').addEventListener('click', undo);
$('redo').addEventListener('click', redo);
// The editor whose opacity points the keys act on: the one with a point under the pointer,
// else the one whose plot is focused, else the one under the pointer. (A focused colour bar
// takes the keys unless the pointer is on a point.)
function keyEditor() {
  for (const ed of [editor, editor2]) if (ed.pointer && ed.keyTarget() >= 0) return ed;
  for (const ed of [editor, editor2]) if (document.activeElement === ed.cv) return ed;
  for (const ed of [editor, editor2]) if (ed.pointer) return ed;
  return null;
}
document.addEventListener('keydown', (e) => {
  // Fields that edit text keep their own keys; a menu or a checkbox does not.
  const t = e.target;
  const typing = t instanceof HTMLTextAreaElement
    || (t instanceof HTMLInputElement && !['checkbox', 'radio', 'button', 'color', 'file'].includes(t.type));
  if (typing) return;
  // A focused menu keeps its keys (its arrows choose), and a focused control its Space and
  // Enter, though the pointer rests on a point.
  if (t instanceof HTMLSelectElement) return;
  if ((e.key === ' ' || e.key === 'Enter') && (t instanceof HTMLInputElement || t instanceof HTMLButtonElement)) return;
  const mod = e.ctrlKey || e.metaKey;
  if (mod && e.key.toLowerCase() === 'z') { e.preventDefault(); (e.shiftKey ? redo : undo)(); return; }
  if (mod && e.key.toLowerCase() === 'y') { e.preventDefault(); redo(); return; }
  const ed = keyEditor();
  // An opacity point under the pointer takes the keys; else a focused colour bar.
  const bar = [editor, editor2].find((x) => document.activeElement === x.cc);
  if (bar && !mod && !e.altKey && !(ed && ed.pointer && ed.keyTarget() >= 0)) {
    if (bar.colorKey(e)) e.preventDefault();
    return;
  }
  if (!ed || mod) return;
  if ((e.key === '[' || e.key === ']') && document.activeElement === ed.cv) {
    e.preventDefault();
    ed.select(e.key === ']' ? 1 : -1);
    return;
  }
  if ((e.key === 'Insert' || e.key === '+') && document.activeElement === ed.cv && !ed.drag) {
    e.preventDefault();
    ed.insertOpacity(ed.keyTarget(), e);
    return;
  }
  const i = ed.keyTarget();
  if (i < 0) return;
  if (e.key === 'Delete' || e.key === 'Backspace') {
    e.preventDefault();
    ed.removeOpacity(i, e);
  } else if (e.key.startsWith('Arrow') && !ed.drag) {
    // Arrows nudge the point: a hundredth of the window or of the opacity (Shift: a thousandth).
    e.preventDefault();
    const f = e.shiftKey ? 0.001 : 0.01;
    const dx = { ArrowLeft: -1, ArrowRight: 1 }[e.key] || 0, dy = { ArrowDown: -1, ArrowUp: 1 }[e.key] || 0;
    ed.nudge(i, dx * f * (ed.view[1] - ed.view[0]), dy * f, e);
  }
});

// The light's direction is used only without the headlight: its field says so.
$('settings').elements.headlight.addEventListener('change', (e) => {
  $('settings').elements.light.disabled = e.target.checked;
});
function writeCoefficients(c) {
  const f = $('settings').elements;
  f.ambient.value = r3(c.ambient); f.diffuse.value = r3(c.diffuse);
  f.specular.value = r3(c.specular); f.shininess.value = r3(c.shininess);
  f.headlight.checked = !c.light;
  f.light.disabled = f.headlight.checked;
  if (c.light) f.light.value = c.light.map((x) => +Number(x).toPrecision(6)).join(',');
  sendSettings();
}

// `shading`: whether the TF's shading block sets the coefficients (a preset, a file), or not
// (a swap of A and B).
// HU mean tissue on a CT only; elsewhere the values are taken as the volume's own.
function huNote(tf) {
  const v = state.hello.volume;
  if (tf.units === 'hu' && !v.ct) {
    const how = v.hu_offset ? `its HU are taken as CT numbers, ${v.hu_offset} higher` : 'its values are read as the volume\'s own';
    log(`note: ${tf.name || 'this TF'} is in Hounsfield units, and this volume is not a CT: ${how}`);
  }
}
function applyTF(tf, t, shading = true) {
  huNote(tf);
  $('presets').value = '';
  const made = newStep(histA, shading && !!tf.shading);
  state.tf = toDataUnits(tf, state.hello.volume);
  // A TF's shading fills the coefficients and the light (none: the headlight); the mode
  // stays the user's choice.
  if (shading && tf.shading) {
    const d = state.hello.settings, sh = tf.shading;
    const pick = (k) => (Number.isFinite(sh[k]) ? sh[k] : d[k]);
    writeCoefficients({
      ambient: pick('ambient'), diffuse: pick('diffuse'), specular: pick('specular'),
      shininess: pick('shininess'), light: Array.isArray(sh.light) ? sh.light : null,
    });
    // What the step set, as the fields read it back: undo puts back only what still holds it.
    if (made && made.coef) made.set = coefficients();
  }
  editor.setTF(state.tf);
  showAll(editor);
  sendTF(t);
  persist();
  settleHistory(histA);
  showHistory();
  showTFName();
}
// A TF chosen or loaded with fewer than two of its opacity points in the plot's window
// (another volume's preset, a window zoomed elsewhere) widens it as Reset zoom does; a window
// that shows the TF is left as the user set it.
function showAll(ed) {
  const [lo, hi] = ed.view;
  const inView = ed.tf.opacity.filter((p) => p[0] >= lo && p[0] <= hi).length;
  if (inView < Math.min(2, ed.tf.opacity.length)) {
    ed.setView(...ed.fullView());
    if (ed === editor) syncWindow();
  }
}
// The TF's name, where its preset menu resets to its prompt.
function showTFName() {
  $('tfname').value = state.tf && state.tf.name ? state.tf.name : '';
}
// A TF renamed: an edit like any other (Undo takes the name back), and Save names its file
// after it.
$('tfname').addEventListener('change', (e) => {
  if (!state.tf) return;
  const name = cleanName($('tfname').value);
  $('tfname').value = name;
  if (name === (state.tf.name || '')) return;
  settleHistory(histA);
  edited(histA);
  state.tf.name = name;
  sendTF(e.timeStamp);
  persist();
  settleHistory(histA);
  showHistory();
});

$('presets').addEventListener('change', (e) => {
  const v = e.target.value;
  if (!v) return;
  const list = v[0] === 'b' ? state.presets : state.imported;
  const tf = list[parseInt(v.slice(1), 10)];
  if (tf) applyTF(clone(tf), e.timeStamp);
  // The menu keeps showing it (the arrow keys walk the presets from there); an edit puts it
  // back to its prompt, so that the same preset can be chosen again.
  e.target.value = v;
});

let fileMode = 'import';
$('save').addEventListener('click', () => {
  const tf = forWire(state.tf);
  // In HU on CT, so that the file means the same on a CT stored as HU and one stored as
  // unsigned CT numbers; with the shading now set, which loading it sets again.
  // A relative TF (a preset or file in relative units) stays relative. Values are written to
  // 10 significant digits: the conversions leave float noise (50.800000000000004).
  const v = state.hello.volume;
  const [lo, hi] = v.value_range;
  const tidy = (x) => +x.toPrecision(10);
  const to = state.tf.saveAs === 'relative' && hi > lo ? ['relative', (x) => (x - lo) / (hi - lo)]
    : v.ct ? ['hu', (x) => x - v.hu_offset] : ['data', (x) => x];
  const at = (p) => [tidy(to[1](p[0])), ...p.slice(1)];
  Object.assign(tf, { units: to[0], opacity: tf.opacity.map(at), color: tf.color.map(at) });
  const st = state.settings;
  if (st) {
    tf.shading = { ambient: st.ambient, diffuse: st.diffuse, specular: st.specular, shininess: st.shininess };
    if (st.light) tf.shading.light = st.light.map((x) => +Number(x).toPrecision(6));
  }
  // A point per line: innermost arrays of numbers on one line each (a string holds no raw
  // line break, so none is touched).
  const text = JSON.stringify(tf, null, 2).replace(/\[\n\s+([^[\]{}"]*?)\n\s*\]/g, (m, inner) => `[${inner.split(/,\s*/).join(', ')}]`);
  download(new Blob([text], { type: 'application/json' }), `${slug(tf.name || 'transfer-function')}.json`);
});
$('load').addEventListener('click', () => { fileMode = 'load'; $('file').click(); });
$('import').addEventListener('click', () => { fileMode = 'import'; $('file').click(); });
$('file').addEventListener('change', async (e) => {
  const file = e.target.files[0];
  e.target.value = '';
  if (!file) return;
  if (file.size > state.hello.limits.max_message - 4096) { log(`${file.name}: too large`, true); return; }
  const text = await file.text();
  let format = 'runcast';
  if (text.trimStart().startsWith('<')) format = 'slicer';
  else {
    try {
      const j = JSON.parse(text);
      // ParaView's colour maps: a preset object, or an array of them (a runcast TF is an
      // object without RGBPoints; an array of anything else is refused as a runcast file).
      const pv = (x) => !!x && typeof x === 'object' && 'RGBPoints' in x;
      if (pv(j) || (Array.isArray(j) && j.some(pv))) format = 'paraview';
    } catch { /* the server reports the error */ }
  }
  pendingImport = { name: file.name, format, load: fileMode === 'load' || format === 'runcast' };
  send({ type: 'import', format, text });
});
let pendingImport = null;

// The `runcast render` command that draws the frame shown: the server's options for it, the
// volume's arguments, and the files Save TF writes (TF B's as Save TF would after a swap).
const shellWord = (w) => (/^[\p{L}\p{N}_./:,+@%^-][\p{L}\p{N}_./:,=+@%^-]*$/u.test(w) ? w : `'${w.replace(/'/g, "'\\''")}'`);
function renderCommand() {
  const c = state.command;
  if (!c || !state.hello) return null;
  const a = slug(state.tf.name || 'transfer-function');
  let b = slug(state.tf2.name || 'transfer-function');
  // Two TFs of one name: one file where they are the same, else B's is renamed.
  const twin = b === a && JSON.stringify(forWire(state.tf)) !== JSON.stringify(forWire(state.tf2));
  if (twin) b = `${b}-b`;
  const fill = { '{tf}': `${a}.json`, '{tf2}': `${b}.json`, '{png}': `${a}.png` };
  const args = [...(state.hello.volume.args || [state.hello.volume.name]), ...c.args.map((x) => fill[x] || x)];
  return { args, twin, version: c.version, text: ['runcast', 'render', ...args].map(shellWord).join(' '), files: c.args.includes('{tf2}') ? [fill['{tf}'], fill['{tf2}']] : c.args.includes('{tf}') ? [fill['{tf}']] : [] };
}
state.renderCommand = renderCommand;
$('command').addEventListener('click', async () => {
  const c = renderCommand();
  if (!c) { log('no frame yet: the command comes with the first full frame', true); return; }
  if (c.version !== state.version || !state.lastFrame || state.lastFrame.preview) {
    log('the image is not yet of the latest edit: Copy command once its frame is shown', true);
    return;
  }
  const files = [...new Set(c.files)];
  const how = files.length > 1
    ? ` It reads ${files.join(' and ')}: Save TF writes the first, and TF B's after Swap A ↔ B${c.twin ? ` (save it as ${files[1]})` : ''}.`
    : files.length ? ` It reads ${files[0]}: Save TF writes it.` : '';
  log(`the command for this frame (run it beside the TF files): ${c.text}${how}`);
  // Logged first: a browser may hold the clipboard behind a prompt.
  try { await navigator.clipboard.writeText(c.text); log('copied to the clipboard'); } catch { /* not allowed here */ }
});

$('png').addEventListener('click', () => {
  $('frame').toBlob((b) => b && download(b, `runcast-${slug(state.tf.name || 'frame')}.png`), 'image/png');
});

function download(blob, name) {
  const a = document.createElement('a');
  a.href = URL.createObjectURL(blob);
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 5000);
}
// A file name from a TF's name: letters and digits of any script kept, the rest one '_'.
// No leading '.', '_' or '-': a hidden file, or a name the command would read as an option.
const slug = (s) => Array.from(s.replace(/[^\p{L}\p{M}\p{N}._-]+/gu, '_').replace(/^[._-]+/, '')).slice(0, 60).join('') || 'transfer-function';

// Editor view controls ------------------------------------------------------------------------
$('loghist').addEventListener('change', (e) => {
  editor.logHist = editor2.logHist = e.target.checked; editor.draw(); editor2.draw(); persist();
});
$('logopacity').addEventListener('change', (e) => {
  editor.logOpacity = editor2.logOpacity = e.target.checked; editor.draw(); editor2.draw(); persist();
});
$('resetview').addEventListener('click', () => { editor.setView(...editor.fullView()); syncWindow(); });
// Typed values for the opacity point in hand, of the TF whose plot was last pressed. The
// point is held by reference: a click that adds or removes points while a value is being
// typed moves the indices, not the point the value is for.
let pointEditor = editor, typed = null;
for (const [ed, id] of [[editor, 'tf'], [editor2, 'tf2']]) {
  // Pressed, or focused for [ and ].
  for (const ev of ['pointerdown', 'focus']) {
    $(id).addEventListener(ev, () => { pointEditor = ed; }, { capture: true });
  }
}
function showPoint() {
  if (document.activeElement === $('ptx') || document.activeElement === $('pta')) return;
  const ed = pointEditor, i = ed.typedPoint();
  const p = i >= 0 ? ed.tf.opacity[i] : null;
  typed = p ? { ed, p } : null;
  for (const id of ['ptx', 'pta']) $(id).disabled = !p;
  $('ptx').value = p ? +p[0].toPrecision(6) : '';
  $('pta').value = p ? +p[1].toPrecision(4) : '';
  const which = ed === editor2 ? 'B ' : '';
  $('ptn').textContent = p ? `${which}${i + 1} of ${ed.tf.opacity.length}` : 'click a point';
  $('ptunit').textContent = unitText(p);
}
// On a CT stored as unsigned CT numbers the fields' values are not HU: the HU beside them.
function unitText(p) {
  const v = state.hello && state.hello.volume;
  return !v || !v.ct ? '' : v.hu_offset && !v.hounsfield
    ? (p ? `= ${+(p[0] - v.hu_offset).toPrecision(6)} HU` : 'CT numbers') : 'HU';
}
editor.onDraw = () => { if (pointEditor === editor) showPoint(); };
editor.onRefused = editor2.onRefused = (m) => log(m, true);
editor2.onDraw = () => { if (pointEditor === editor2) showPoint(); };

// Typed values for the colour stop in hand (the one last clicked, added or picked with [ and
// ]), of the TF whose bar was last pressed; held by reference, as the point is.
let stopEditor = editor, typedStop = null;
for (const [ed, id] of [[editor, 'colors'], [editor2, 'colors2']]) {
  for (const ev of ['pointerdown', 'focus']) {
    $(id).addEventListener(ev, () => { stopEditor = ed; }, { capture: true });
  }
}
function showStop() {
  if (document.activeElement === $('csx') || document.activeElement === $('csh')) return;
  const ed = stopEditor, c = ed.tf ? ed.tf.color : [];
  const i = ed.stop >= 0 && ed.stop < c.length ? ed.stop : -1;
  const p = i >= 0 ? c[i] : null;
  typedStop = p ? { ed, p } : null;
  for (const id of ['csx', 'csh']) $(id).disabled = !p;
  $('csx').value = p ? +p[0].toPrecision(6) : '';
  $('csh').value = p ? rgbToHex(p.slice(1)) : '';
  $('csw').style.background = p ? rgbToHex(p.slice(1)) : 'transparent';
  $('csn').textContent = p ? `${ed === editor2 ? 'B ' : ''}${i + 1} of ${c.length}` : 'click a stop';
  $('csunit').textContent = unitText(p);
}
editor.onColorDraw = () => { if (stopEditor === editor) showStop(); };
// Typed values go to TF A again once TF B's box is closed: not to a TF out of sight.
$('tf2box').addEventListener('toggle', () => {
  if ($('tf2box').open) return;
  if (pointEditor === editor2) { pointEditor = editor; showPoint(); }
  if (stopEditor === editor2) { stopEditor = editor; showStop(); }
});
editor2.onColorDraw = () => { if (stopEditor === editor2) showStop(); };
// #rrggbb from six hexadecimal digits or three (#fff), with or without '#'; else null.
function hexColour(text) {
  const m = /^#?([0-9a-fA-F]{3}|[0-9a-fA-F]{6})$/.exec(text);
  if (!m) return null;
  const d = m[1].length === 3 ? [...m[1]].map((c) => c + c).join('') : m[1];
  return `#${d.toLowerCase()}`;
}
for (const id of ['csx', 'csh']) {
  // A value left refused shows the stop's own again once the field is left.
  $(id).addEventListener('blur', () => setTimeout(showStop, 0));
  $(id).addEventListener('change', (e) => {
    const t = typedStop, i = t ? t.ed.tf.color.indexOf(t.p) : -1;
    if (!t) return;
    const text = $(id).value.trim();
    const v = parseFloat(text);
    const hex = hexColour(text);
    let applied = false;
    // A drag of this very stop would take it straight back (a drag of another, begun by the
    // click that ended the typing, leaves it be).
    const d = t.ed.drag;
    if (d && d.kind === 'c' && d.i === i) {
      log('the stop is being dragged: type its value once the drag is over', true);
    } else if (i < 0) {
      log('the colour stop this value was typed for has moved or gone; type it again', true);
    } else if (id === 'csx' && !Number.isFinite(v)) {
      log('the colour stop\'s value needs a number; it stays as it was', true);
    } else if (id === 'csh' && !hex) {
      log(`colour "${text.slice(0, 40)}" is not of the form #rrggbb (six hexadecimal digits, or three); it stays as it was`, true);
    } else {
      const h = t.ed === editor2 ? histB : histA;
      settleHistory(h);
      const got = t.ed.setStop(i, id === 'csx' ? v : null, id === 'csh' ? hexToRgb(hex) : null, e);
      settleHistory(h);
      showHistory();
      applied = true;
      if (got && id === 'csx' && got[0] !== v) {
        const c = t.ed.tf.color, last = c.length - 1;
        const past = (i === 0 && v < got[0]) || (i === last && v > got[0]);
        log(past
          ? `value ${v} is beyond what the plot takes (half the data's span past it): the stop went to ${+got[0].toPrecision(6)}`
          : `value ${v} would pass a neighbouring colour stop: it stopped at ${+got[0].toPrecision(6)} (stops keep their order; move the neighbour first, or add a stop there)`, true);
      }
    }
    if (applied && document.activeElement === $(id)) t.ed.cc.focus();
    showStop();
  });
}
for (const id of ['ptx', 'pta']) {
  $(id).addEventListener('blur', () => setTimeout(showPoint, 0));
  $(id).addEventListener('change', (e) => {
    const v = parseFloat($(id).value);
    const t = typed, i = t ? t.ed.tf.opacity.indexOf(t.p) : -1;
    if (!t) return;
    let applied = false;
    const d = t.ed.drag;
    if (d && d.kind === 'o' && d.i === i) {
      log('the point is being dragged: type its value once the drag is over', true);
    } else if (i < 0) {
      log('the point this value was typed for has moved or gone; type it again', true);
    } else if (!Number.isFinite(v)) {
      log(`the point's ${id === 'ptx' ? 'value' : 'opacity'} needs a number; it stays as it was`, true);
    } else {
      // Each typed value is a step of its own, not part of a gesture before or after it.
      const h = t.ed === editor2 ? histB : histA;
      settleHistory(h);
      t.ed.setPoint(i, id === 'ptx' ? v : null, id === 'pta' ? v : null, e);
      settleHistory(h);
      showHistory();
      applied = true;
      // Points keep their order, and opacities stay in 0..1: say where a typed value stopped.
      const got = t.ed.tf.opacity[i];
      const last = t.ed.tf.opacity.length - 1;
      const past = (i === 0 && v < got[0]) || (i === last && v > got[0]);
      if (got && id === 'ptx' && got[0] !== v && past) {
        log(`value ${v} is beyond what the plot takes (half the data's span past it): it stopped at ${+got[0].toPrecision(6)}`, true);
      } else if (got && id === 'ptx' && got[0] !== v) {
        log(`value ${v} would pass a neighbouring point: it stopped at ${+got[0].toPrecision(6)} (points keep their order; move the neighbour first, or add a point there)`, true);
      } else if (got && id === 'pta' && got[1] !== v) {
        log(`opacity ${v} is outside 0..1: it stopped at ${got[1]}`, true);
      }
    }
    // After Enter, back to the plot the point is on, so that the keys go on from it (the
    // field shows the value it took once it is not focused); a change made by leaving the
    // field (Tab, a click) leaves the focus where it went. A value refused stays to be
    // put right.
    if (applied && document.activeElement === $(id)) t.ed.cv.focus();
    showPoint();
  });
}
for (const id of ['vlo', 'vhi']) {
  $(id).addEventListener('change', () => {
    let lo = parseFloat($('vlo').value), hi = parseFloat($('vhi').value);
    // A start typed past the end (or an end before the start) moves the window, keeping its
    // width: typing a new start is how one slides it up.
    const width = editor.view[1] - editor.view[0];
    if (Number.isFinite(lo) && Number.isFinite(hi) && hi <= lo) {
      if (id === 'vlo') hi = lo + width; else lo = hi - width;
    }
    if (!(Number.isFinite(lo) && Number.isFinite(hi) && hi > lo)) {
      log('the window needs two numbers, the first below the second; it stays as it was', true);
    } else if (!editor.setView(lo, hi)) {
      log('the window must span at least a thousandth of the data\'s range and meet the data or the TF\'s points; it stays as it was', true);
    }
    syncWindow();
  });
}
function syncWindow() {
  $('vlo').value = +editor.view[0].toPrecision(6);
  $('vhi').value = +editor.view[1].toPrecision(6);
}
$('tf').addEventListener('wheel', () => requestAnimationFrame(syncWindow));
// Shift-drag pans the plot: the window fields follow.
$('tf').addEventListener('pointermove', () => {
  if (editor.drag && editor.drag.kind === 'pan') requestAnimationFrame(syncWindow);
});
$('colors').addEventListener('wheel', () => requestAnimationFrame(syncWindow));

// Camera --------------------------------------------------------------------------------------
const frame = $('frame');
let orbit = null;
let wheelTimer = 0;
function sendCamera(interactive, t, remember = true) {
  showUp();
  send({ type: 'camera', version: next(), camera: state.camera, interactive }, t);
  if (!interactive && remember) persist();
}
frame.addEventListener('pointerdown', (e) => {
  if (e.button !== 0) return;
  frame.setPointerCapture(e.pointerId);
  orbit = { x: e.clientX, y: e.clientY, az: state.camera.azimuth, el: state.camera.elevation, moved: false };
});
frame.addEventListener('pointermove', (e) => {
  if (!orbit) return;
  const dx = e.clientX - orbit.x, dy = e.clientY - orbit.y;
  if (!orbit.moved && Math.hypot(dx, dy) < 2) return;
  orbit.moved = true;
  state.camera.azimuth = ((orbit.az - dx * 0.5) % 360 + 540) % 360 - 180;
  state.camera.elevation = Math.max(-89, Math.min(89, orbit.el + dy * 0.5));
  sendCamera(true, e.timeStamp);
});
// The keyboard orbits the focused image too: arrows turn it by 5° (Shift: 1°), + and -
// zoom; previews while keys repeat, the full frame once they stop.
let keyOrbitTimer = 0;
frame.addEventListener('keydown', (e) => {
  if (!state.camera || e.ctrlKey || e.metaKey || e.altKey) return;
  const c = state.camera, d = e.shiftKey ? 1 : 5;
  const turn = { ArrowLeft: [-d, 0], ArrowRight: [d, 0], ArrowUp: [0, d], ArrowDown: [0, -d] }[e.key];
  if (turn) {
    c.azimuth = ((c.azimuth + turn[0]) % 360 + 540) % 360 - 180;
    c.elevation = Math.max(-89, Math.min(89, c.elevation + turn[1]));
  } else if (e.key === '+' || e.key === '=' || e.key === '-') {
    c.zoom = Math.max(0.1, Math.min(50, c.zoom * (e.key === '-' ? 1 / 1.1 : 1.1)));
  } else {
    return;
  }
  // The page's keys for TF points do not act on this one.
  e.preventDefault();
  e.stopPropagation();
  sendCamera(true, e.timeStamp);
  clearTimeout(keyOrbitTimer);
  keyOrbitTimer = setTimeout(() => sendCamera(false), 300);
});
const release = (e) => {
  if (!orbit) return;
  const moved = orbit.moved;
  orbit = null;
  if (moved) sendCamera(false, e.timeStamp);
};
// Some volumes store their first slice at the top (the UNC CT head): the same view, up reversed.
// Reversing up alone would move the eye to the mirror of its place when the view is above or
// beside the front (the orbit's reference turns with up); negating the azimuth and elevation
// keeps it where it is, so the image turns by 180° whatever the orbit.
$('flipview').addEventListener('click', (e) => {
  const c = state.camera;
  c.up = c.up.map((x) => (x === 0 ? 0 : -x));
  c.azimuth = c.azimuth === 0 ? 0 : -c.azimuth;
  c.elevation = c.elevation === 0 ? 0 : -c.elevation;
  sendCamera(false, e.timeStamp);
});
// The up axis menu shows the camera's up where it is an axis of the volume.
function showUp() {
  const c = state.camera;
  const u = c && c.up;
  const axis = Array.isArray(u) && u.filter((x) => x !== 0).length === 1;
  $('upaxis').value = axis ? u.map((x) => Math.sign(x)).join(',') : '';
  if (!c) return;
  const persp = c.projection === 'perspective';
  $('persp').checked = persp;
  $('fov').disabled = !persp;
  if (document.activeElement !== $('fov')) $('fov').value = String(+(c.fov || 30).toFixed(2));
  const deg = (x) => `${(+x).toFixed(1)}°`;
  $('camnums').textContent = `az ${deg(c.azimuth)} · el ${deg(c.elevation)} · zoom ${(+c.zoom).toFixed(2)}`;
}
$('persp').addEventListener('change', (e) => {
  if (!state.camera) return;
  state.camera.projection = e.target.checked ? 'perspective' : 'orthographic';
  if (!Number.isFinite(state.camera.fov)) state.camera.fov = 30;
  sendCamera(false, e.timeStamp);
});
$('fov').addEventListener('change', (e) => {
  const f = parseFloat(e.target.value);
  if (!state.camera) return;
  if (!(f >= 0.5 && f <= 170)) {
    log(`field of view ${e.target.value || '(empty)'}: give 0.5 to 170 degrees`, true);
    e.target.value = String(state.camera.fov || 30);
    return;
  }
  state.camera.fov = f;
  sendCamera(false, e.timeStamp);
});
$('upaxis').addEventListener('change', (e) => {
  const v = $('upaxis').value;
  if (!v || !state.camera) return;
  state.camera.up = v.split(',').map(Number);
  sendCamera(false, e.timeStamp);
});
// The view runcast view started with.
$('resetcamera').addEventListener('click', (e) => {
  if (!state.server) return;
  state.camera = clone(state.server.camera);
  sendCamera(false, e.timeStamp);
});
frame.addEventListener('pointerup', release);
frame.addEventListener('pointercancel', release);
frame.addEventListener('wheel', (e) => {
  e.preventDefault();
  state.camera.zoom = Math.min(50, Math.max(0.1, state.camera.zoom * Math.exp(-e.deltaY * 0.001)));
  sendCamera(true, e.timeStamp);
  clearTimeout(wheelTimer);
  wheelTimer = setTimeout(() => sendCamera(false), 250);
}, { passive: false });

// Frames --------------------------------------------------------------------------------------
// The frame is marked when it is not of the page's latest state: an edit the server has not
// answered for a second (a stalled or busy server), or edits made while offline.
function markStale() {
  const f = state.lastFrame;
  const behind = !!f && state.version > Math.max(f.version, state.errorVersion || 0);
  const offline = !ws || ws.readyState !== WebSocket.OPEN;
  const t = sentAt.get(state.version);
  const late = behind && (offline || (t !== undefined && performance.now() - t > 1000));
  const b = $('stale');
  b.classList.toggle('hidden', !late);
  if (late) b.textContent = offline ? 'offline: this image is of an earlier state' : 'waiting for the server…';
  frame.classList.toggle('stale', late);
}
setInterval(markStale, 250);
const scratch = document.createElement('canvas');
async function paint(buf) {
  const received = performance.now();
  const dv = new DataView(buf);
  if (buf.byteLength < 16) return;
  const version = dv.getUint32(0, true), w = dv.getUint32(4, true), h = dv.getUint32(8, true);
  const kind = dv.getUint8(12), preview = (dv.getUint8(13) & 1) === 1;
  // Before lastFrame moves: a flushed edit bumps the version, so the page is not "settled".
  answered(version);
  const ctx = frame.getContext('2d');
  const full = [state.settings ? state.settings.width : w, state.settings ? state.settings.height : h];
  if (frame.width !== full[0] || frame.height !== full[1]) { frame.width = full[0]; frame.height = full[1]; }
  let src;
  if (kind === 1) {
    src = await createImageBitmap(new Blob([new Uint8Array(buf, 16)], { type: 'image/png' }));
  } else if (kind === 2) {
    // Only the rectangle that changed, over the full frame shown before it.
    if (buf.byteLength !== 20 + w * h * 4) return;
    const x0 = dv.getUint16(16, true), y0 = dv.getUint16(18, true);
    if (w > 0 && h > 0) ctx.putImageData(new ImageData(new Uint8ClampedArray(buf, 20), w, h), x0, y0);
  } else {
    if (buf.byteLength !== 16 + w * h * 4) return;
    const img = new ImageData(new Uint8ClampedArray(buf, 16), w, h);
    if (w === frame.width && h === frame.height) {
      ctx.putImageData(img, 0, 0);
    } else {
      scratch.width = w; scratch.height = h;
      scratch.getContext('2d').putImageData(img, 0, 0);
      src = scratch;
    }
  }
  if (src) {
    ctx.imageSmoothingEnabled = true;
    ctx.imageSmoothingQuality = 'high';
    ctx.drawImage(src, 0, 0, frame.width, frame.height);
  }
  state.frames++;
  if (preview) state.previews++; else state.fullFrames++;
  // A rectangle updates the full frame: the frame shown keeps the canvas size.
  const [fw, fh] = kind === 2 ? [frame.width, frame.height] : [w, h];
  state.lastFrame = { version, width: fw, height: fh, preview };
  frame.dataset.version = String(version);
  frame.dataset.kind = preview ? 'preview' : 'full';
  $('badge').classList.toggle('hidden', !preview);
  // Latency: from the input event of this version to the frame being on screen.
  const t0 = sentAt.get(version);
  // A preview leaves its version's input time for the sharp frame that follows it.
  for (const v of sentAt.keys()) if (v < version || (v === version && !preview)) sentAt.delete(v);
  if (t0 !== undefined) {
    const drawn = performance.now();
    requestAnimationFrame(() => {
      const ms = performance.now() - t0;
      // Where the time went: until the frame arrived, until it was drawn, until painted.
      state.latencies.push({ version, ms, preview, received: received - t0, drawn: drawn - t0 });
      if (state.latencies.length > 1000) state.latencies.shift();
      $('st-latency').textContent = `latency ${ms.toFixed(0)} ms${preview ? ' (preview)' : ''}`;
    });
  }
  $('st-frame').textContent = `${fw}×${fh}${preview ? ' preview' : ''} · v${version}`;
}

const r3 = (x) => +Number(x).toFixed(3);
const mib = (b) => `${(b / 1048576).toFixed(b < 10485760 ? 1 : 0)} MiB`;

function onText(m) {
  switch (m.type) {
    case 'hello': return onHello(m);
    case 'taken': answered(m.version); return;
    case 'frame':
      if (state.latencies.length && state.latencies[state.latencies.length - 1].version === m.version) {
        Object.assign(state.latencies[state.latencies.length - 1], { render_ms: m.render_ms, server_ms: m.server_ms });
      }
      if (!m.preview) {
        if (Array.isArray(m.command)) state.command = { version: m.version, args: m.command };
        $('st-render').textContent = `render ${m.render_ms.toFixed(1)} ms (${m.strategy || (state.settings && state.settings.mode) || '?'})`;
        if (m.cache_bytes != null) $('st-mem').textContent = `memory ${mib(m.cache_bytes)}`;
      } else {
        $('st-render').textContent = `preview ${m.render_ms.toFixed(1)} ms`;
      }
      // A note stands for every frame that has it: logged when it first appears.
      if (m.note && m.note !== state.lastNote) log(m.note);
      state.lastNote = m.note || null;
      return;
    case 'progress': {
      $('progress').classList.remove('hidden');
      $('progressbar').style.width = `${(m.fraction * 100).toFixed(1)}%`;
      $('progresstext').textContent = `building run image ${(m.fraction * 100).toFixed(0)}%`;
      return;
    }
    case 'built': {
      $('progress').classList.add('hidden');
      const s = m.stats;
      $('st-build').textContent = `build ${s.build_ms.toFixed(0)} ms`;
      $('st-ratio').textContent = `ratio ${s.compression.toFixed(1)}×`;
      $('st-mem').textContent = `memory ${mib(s.bytes)}`;
      return;
    }
    case 'imported': {
      const tfs = m.tfs || [];
      const imp = pendingImport || { name: 'file', load: false };
      pendingImport = null;
      // A file read well takes the last error off the status line.
      clearTimeout(log.timer);
      $('st-error').textContent = '';
      // Normalised presets (ParaView's own, within -1..1) are stretched over the volume's
      // range, as ParaView applies them; other points are kept as data values.
      const rel = tfs.filter((t) => t.units === 'relative').length;
      const kept = tfs.length - rel;
      const how = imp.format !== 'paraview' ? ''
        : rel && !kept ? ' (normalised, so stretched over the volume\'s range as ParaView does)'
          : !rel ? ' (their values kept as this volume\'s own; a map in HU on a CT of unsigned CT numbers sits 1024 low)'
            : ` (${rel} normalised, stretched over the volume's range; ${kept} kept as this volume's own values)`;
      if (!imp.load) {
        addImported(tfs);
        fillPresets();
        log(`imported ${tfs.length} transfer function${tfs.length === 1 ? '' : 's'} from ${imp.name}${how}`);
      } else {
        log(`loaded ${imp.name}${how}`);
      }
      if (tfs[0]) applyTF(tfs[0]);
      return;
    }
    case 'error':
      if (m.version != null) answered(m.version);
      // An error is the server's answer to its version: the image is not waiting for one.
      if (m.version != null) state.errorVersion = Math.max(state.errorVersion || 0, m.version);
      $('progress').classList.add('hidden');
      if (pendingImport && m.message.startsWith('import')) {
        const as = { runcast: 'a runcast TF', slicer: '3D Slicer presets', paraview: 'a ParaView colour map' }[pendingImport.format] || 'a TF';
        const why = m.message.replace(/^import: /, '');
        log(`${pendingImport.name} could not be ${pendingImport.load ? 'loaded' : 'imported'} as ${as}: ${why}`, true);
        pendingImport = null;
      } else {
        log(m.message, true);
      }
      return;
    default: return;
  }
}

// Stored state is the browser's, written by this page, but it may be from an older page or
// damaged: each part is checked before use, and a part that fails is left out.
const finite = (x) => typeof x === 'number' && Number.isFinite(x);
const isPoints = (a, n) => Array.isArray(a) && a.length > 0 && a.length <= 4096
  && a.every((p) => Array.isArray(p) && p.length === n && p.every(finite));
const isTF = (t) => !!t && typeof t === 'object' && isPoints(t.opacity, 2)
  && (t.color === undefined || (Array.isArray(t.color) && (t.color.length === 0 || isPoints(t.color, 4))));
function goodCamera(c) {
  return !!c && typeof c === 'object' && ['azimuth', 'elevation', 'zoom'].every((k) => finite(c[k]))
    && c.zoom >= 0.1 && c.zoom <= 50 && Math.abs(c.elevation) <= 89
    && Array.isArray(c.up) && c.up.length === 3 && c.up.every(finite) && Math.hypot(...c.up) > 1e-6;
}
const same = (a, b) => JSON.stringify(a) === JSON.stringify(b);

function onHello(h) {
  try {
    hello(h);
  } catch (e) {
    // Whatever the stored state holds, the page must come up: from the server's state.
    log(`the stored state could not be used (${e.message}); started from the server's`, true);
    try { sessionStorage.removeItem(storeKey); localStorage.removeItem(storeKey); } catch { /* blocked */ }
    hello(h, true);
  }
}

function hello(h, fresh = false) {
  // Work is kept per volume: its file's full path (the same file named another way finds it),
  // and its dimensions.
  const keyOf = (vol) => `runcast.v1:${(Array.isArray(vol.args) && vol.args[0]) || vol.name}:${vol.dims.join('x')}`;
  const again = !fresh && !!state.hello && storeKey === keyOf(h.volume);
  state.hello = h;
  state.presets = h.presets;
  const v = h.volume;
  storeKey = keyOf(v);
  $('volinfo').textContent = `${v.name} · ${v.dims.join('×')} ${v.scalar_type} · values ${v.value_range[0]} … ${v.value_range[1]}`;
  // A reconnection keeps the plots' value windows.
  const views = again ? [editor.view, editor2.view] : null;
  editor.setVolume(v, h.histogram);
  editor2.setVolume(v, h.histogram);
  if (views) { editor.view = views[0]; editor2.view = views[1]; }
  syncWindow();
  // Image sizes the server takes: the menu's, larger ones up to its limit (--max-size), and
  // the size it started with.
  const maxSide = h.limits.max_side || 2048;
  const sizes = $('settings').elements.size;
  for (const o of [...sizes.options]) if (parseInt(o.value, 10) > maxSide) o.remove();
  const have = () => [...sizes.options].map((o) => parseInt(o.value, 10));
  for (const n of [1536, 2048, 3072, 4096, 6144, 8192, h.settings.width]) {
    if (n <= maxSide && !have().includes(n)) {
      const o = document.createElement('option');
      o.textContent = String(n);
      const after = [...sizes.options].find((x) => parseInt(x.value, 10) > n);
      sizes.insertBefore(o, after || null);
    }
  }
  // A reconnection goes on from what this page shows, not from storage (which another tab
  // may have written since).
  let saved = again
    ? clone({ tf: state.tf, tf2: state.tf2, settings: state.settings, camera: state.camera, server: state.server })
    : (fresh ? null : load(storeKey));
  if (!saved || typeof saved !== 'object') saved = {};
  // The page before kept imports in the state itself: moved to their own entry once.
  if (Array.isArray(saved.imported) && loadImported().length === 0) addImported(saved.imported.filter(isTF));
  const imported = loadImported();
  state.imported = imported.filter(isTF).slice(-MAX_IMPORTED);
  fillPresets();
  const ui = saved.ui || {};
  if (typeof ui.logHist === 'boolean') { editor.logHist = editor2.logHist = ui.logHist; $('loghist').checked = ui.logHist; }
  if (typeof ui.logOpacity === 'boolean') { editor.logOpacity = editor2.logOpacity = ui.logOpacity; $('logopacity').checked = ui.logOpacity; }
  // What the server was started with wins over what is stored when it differs from what it was
  // started with when that was stored (runcast view was given another --tf or view): the stored
  // TF is then a step back in Undo.
  const server = saved.server || {};
  const serverCam = { ...h.camera }; delete serverCam.width; delete serverCam.height;
  const keepTF = isTF(saved.tf) && (!server.tf || same(server.tf, h.tf));
  const keepCam = goodCamera(saved.camera) && (!server.camera || same(server.camera, serverCam));
  const keepTF2 = isTF(saved.tf2) && (!server.tf2 || same(server.tf2, h.tf2));
  const hasSettings = !!saved.settings && typeof saved.settings === 'object';
  const keepSettings = hasSettings && (!server.settings || same(server.settings, h.settings));
  state.server = { tf: h.tf, tf2: h.tf2, settings: h.settings, camera: serverCam };
  state.camera = { ...serverCam };
  if (keepCam) {
    for (const k of ['azimuth', 'elevation', 'zoom', 'up']) state.camera[k] = saved.camera[k];
    const sc = saved.camera;
    if (['orthographic', 'perspective'].includes(sc.projection)) state.camera.projection = sc.projection;
    if (finite(sc.fov) && sc.fov >= 0.5 && sc.fov <= 170) state.camera.fov = sc.fov;
  }
  // Settings: the stored ones over the server's, the size within its limit. Without stored
  // ones, the starting TF's shading sets the coefficients, as choosing it would.
  let settings = { ...h.settings };
  if (keepSettings) settings = { ...settings, ...saved.settings };
  if ((!keepSettings || !keepTF) && h.tf.shading) {
    for (const k of ['ambient', 'diffuse', 'specular', 'shininess']) if (finite(h.tf.shading[k])) settings[k] = h.tf.shading[k];
    if (Array.isArray(h.tf.shading.light)) settings.light = h.tf.shading.light;
  }
  for (const k of ['width', 'height']) {
    settings[k] = Math.min(maxSide, Math.max(16, parseInt(settings[k], 10) || 512));
  }
  // Damaged settings (a mode no menu has, ranges that are not a list) fall back to the
  // server's.
  const f = $('settings').elements;
  try {
    writeSettings(settings);
    if (!['mode', 'strategy', 'encoder', 'smoothing', 'size'].every((k) => f[k].value)) throw new Error('menu');
  } catch {
    writeSettings(h.settings);
  }
  state.settings = readSettings();
  state.tf = toDataUnits(keepTF ? saved.tf : h.tf, v);
  editor.setTF(state.tf);
  // The window starts over the data and the TF's points (a preset's may lie past the data).
  if (!again) { editor.setView(...editor.fullView()); syncWindow(); }
  // A reload keeps the plots' windows (each within what the plot allows).
  const goodView = (w) => Array.isArray(w) && w.length === 2 && w.every(finite) && w[0] < w[1];
  const storedViews = Array.isArray(ui.views) ? ui.views : [];
  showTFName();
  showUp();
  state.tf2 = toDataUnits(keepTF2 ? saved.tf2 : (h.tf2 || h.tf), v);
  editor2.setTF(state.tf2);
  if (!again) editor2.setView(...editor2.fullView());
  if (!again && keepTF && goodView(storedViews[0])) { editor.setView(...storedViews[0]); syncWindow(); }
  if (!again && keepTF2 && goodView(storedViews[1])) editor2.setView(...storedViews[1]);
  settleHistory(histA);
  settleHistory(histB);
  // A reload of this tab keeps its undo history, where the TFs it leads to are the ones
  // shown (a reconnection keeps the page's own).
  if (!again && keepTF && keepTF2) restoreHistory();
  if (isTF(saved.tf) && !keepTF) {
    // Undo brings back the stored TF.
    histA.past.push({ tf: toDataUnits(saved.tf, v), coef: null });
    done.push(histA);
  }
  showHistory();
  // The server starts from its defaults; bring it to what this page shows.
  inflight = 0; dirty.clear();
  sendSettings(undefined, false);
  if (keepCam) sendCamera(false, undefined, false);
  sendTF();
  sendTF2();
  if (again) log('connected again: the page\'s TF, settings and view were sent to the server');
  else if (isTF(saved.tf) && !keepTF) log(`started with ${h.tf.name || 'the TF'} runcast view was given; Undo brings back the last session's`);
  else log(keepTF ? 'restored the transfer function from the last session' : `started with ${h.tf.name || 'the default TF'}`);
  if (!again && !keepCam && v.oriented === false && !/^phantom:/.test(v.name)) {
    log('the file gives no orientation: it is drawn in index order (+z up). If it stands on its head or its side, Flip view and the up menu turn it');
  }
  const yieldedCam = !again && goodCamera(saved.camera) && !keepCam;
  if (yieldedCam) {
    log('started from the view runcast view was given (its camera options), not the last session\'s');
  }
  const yieldedSettings = !again && hasSettings && !keepSettings;
  if (yieldedSettings) {
    log('started with the settings runcast view was given (mode, size, run options), not the last session\'s');
  }
  const yieldedTF2 = !again && isTF(saved.tf2) && !keepTF2;
  if (yieldedTF2) log('started with the TF B runcast view was given (--tf2), not the last session\'s');
  // What the server now starts with is stored, so that a reload does not yield (and say so)
  // again.
  if (!again && (yieldedCam || yieldedSettings || yieldedTF2 || (isTF(saved.tf) && !keepTF))) persist();
}

// Imported presets are kept apart from each tab's state, for every tab of the volume: a tab
// that saves its own state must not take back another tab's imports. Read again before each
// change, so that two tabs' imports add up.
const importedKey = () => `${storeKey}:imported`;
function loadImported() {
  try {
    const a = JSON.parse(localStorage.getItem(importedKey()) || '[]');
    return Array.isArray(a) ? a : [];
  } catch {
    return [];
  }
}
function addImported(tfs) {
  // A TF imported again replaces its earlier copy (same content), which would show twice.
  const fresh = new Set(tfs.map((t) => JSON.stringify(t)));
  const kept = loadImported().filter((t) => isTF(t) && !fresh.has(JSON.stringify(t)));
  const all = [...kept, ...tfs].slice(-MAX_IMPORTED);
  state.imported = all;
  try {
    localStorage.setItem(importedKey(), JSON.stringify(all));
  } catch (e) {
    log(`the imported presets could not be kept in the browser (${e.name}); they last until this page is closed`, true);
  }
}

// After a drop (a laptop that slept, a server that closed a silent page) the page connects
// again by itself, waiting 1, 2, 4 … 30 s between tries, and its hello restores what it had
// from storage. A restarted server has a new token and refuses it: then only its new URL helps.
let retries = 0;
state.socket = () => ws;
function connect() {
  const proto = location.protocol === 'https:' ? 'wss' : 'ws';
  ws = new WebSocket(`${proto}://${location.host}/ws?token=${encodeURIComponent(token)}`);
  ws.binaryType = 'arraybuffer';
  ws.onopen = () => {
    $('conn').textContent = 'connected';
    $('conn').classList.add('ok');
    if (retries > 0) log('connected again');
    retries = 0;
  };
  ws.onclose = () => {
    $('conn').textContent = state.tokenRefused ? 'new server' : 'disconnected';
    $('conn').classList.remove('ok');
    flushPersist();
    if (retries === 0) {
      log('connection closed: connecting again. If runcast view was restarted, open the URL it ' +
        'printed; this page\'s TF, settings and view are kept in the browser for this port.', true);
    }
    // A server that answers but refuses the token was restarted: say so once.
    if (retries > 0 && !state.tokenRefused) {
      // Only the server's answer on the token itself (a page turned away for other reasons,
      // as one too many, is not told its server was restarted).
      fetch(`/ws?token=${encodeURIComponent(token)}`).then(async (r) => {
        const why = r.status === 403 ? await r.text() : '';
        if (why.includes('token') && !state.tokenRefused) {
          state.tokenRefused = true;
          $('conn').textContent = 'new server';
          log('runcast view was restarted and no longer takes this page\'s token: open the URL it printed ' +
            '(on this port, this page\'s work comes back there)', true);
        }
      }).catch(() => { /* not up yet */ });
    }
    setTimeout(connect, state.tokenRefused ? 30000 : Math.min(30000, 1000 * 2 ** retries++));
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === 'string') {
      try { onText(JSON.parse(ev.data)); } catch (e) { log(`bad message: ${e}`, true); }
    } else {
      paint(ev.data);
    }
  };
}

connect();
