// The transfer function as the page edits it: always in the volume's data units, points sorted.
// Conversion from the units presets are written in (hu, relative) happens once, on load.

export function toDataUnits(tf, vol) {
  const [lo, hi] = vol.value_range;
  const map = tf.units === 'hu' ? (x) => x + vol.hu_offset
    : tf.units === 'relative' ? (x) => lo + x * (hi - lo)
    : (x) => x;
  const opacity = (tf.opacity || []).map((p) => [map(p[0]), p[1]]);
  const color = (tf.color || []).map((p) => [map(p[0]), p[1], p[2], p[3]]);
  const out = { name: cleanName(tf.name), units: 'data', opacity, color };
  // A relative TF is saved relative again, so that it still fits volumes of other ranges.
  if (tf.units === 'relative' || tf.saveAs === 'relative') out.saveAs = 'relative';
  if (tf.shading) out.shading = cleanShading(tf.shading);
  return normalise(out);
}

// A TF's shading as written: the server's copy comes back in single precision (0.7 as
// 0.699999988) and with `light: null` for a headlight.
function cleanShading(s) {
  const r = (x) => +Number(x).toPrecision(6);
  const out = {};
  for (const k of ['ambient', 'diffuse', 'specular', 'shininess']) if (Number.isFinite(s[k])) out[k] = r(s[k]);
  if (Array.isArray(s.light)) out.light = s.light.map(r);
  return out;
}

// A TF's name as the page keeps it: text, at most 100 characters (whole ones: an emoji is not
// cut in half), without the lone halves of surrogate pairs that JSON cannot carry.
export function cleanName(name) {
  const s = typeof name === 'string' ? name : '';
  return Array.from(s.replace(/\p{Surrogate}/gu, '').trim()).slice(0, 100).join('');
}

export function normalise(tf) {
  tf.opacity.sort((a, b) => a[0] - b[0]);
  tf.color.sort((a, b) => a[0] - b[0]);
  if (tf.opacity.length === 0) tf.opacity.push([0, 0]);
  return tf;
}

export function clone(tf) {
  return JSON.parse(JSON.stringify(tf));
}

export function interpColor(tf, x) {
  const c = tf.color;
  if (c.length === 0) return [1, 1, 1];
  if (x <= c[0][0]) return c[0].slice(1);
  for (let i = 1; i < c.length; i++) {
    if (x <= c[i][0]) {
      const a = c[i - 1], b = c[i];
      const w = b[0] > a[0] ? (x - a[0]) / (b[0] - a[0]) : 1;
      return [1, 2, 3].map((k) => a[k] + (b[k] - a[k]) * w);
    }
  }
  return c[c.length - 1].slice(1);
}

export function interpOpacity(tf, x) {
  const o = tf.opacity;
  if (x <= o[0][0]) return o[0][1];
  for (let i = 1; i < o.length; i++) {
    if (x <= o[i][0]) {
      const a = o[i - 1], b = o[i];
      const w = b[0] > a[0] ? (x - a[0]) / (b[0] - a[0]) : 1;
      return a[1] + (b[1] - a[1]) * w;
    }
  }
  return o[o.length - 1][1];
}

// What the server accepts: finite numbers, components clamped to 0..1.
export function forWire(tf) {
  const c01 = (v) => Math.min(1, Math.max(0, Number.isFinite(v) ? v : 0));
  const out = {
    name: tf.name || '',
    units: 'data',
    opacity: tf.opacity.map((p) => [p[0], c01(p[1])]),
    color: tf.color.map((p) => [p[0], c01(p[1]), c01(p[2]), c01(p[3])]),
  };
  if (tf.shading) out.shading = tf.shading;
  return out;
}

export function hexToRgb(hex) {
  const n = parseInt(hex.slice(1), 16);
  return [(n >> 16 & 255) / 255, (n >> 8 & 255) / 255, (n & 255) / 255];
}

export function rgbToHex(rgb) {
  return '#' + rgb.map((c) => Math.round(Math.min(1, Math.max(0, c)) * 255).toString(16).padStart(2, '0')).join('');
}

// Stored per volume, so a reload or a closed tab loses no design work: each tab's own copy
// (sessionStorage) restores that tab on a reload, and the latest from any tab (localStorage)
// starts a new one, so two tabs on one volume do not take each other's work on a reload.
// False when the browser refused (its quota, or privacy settings).
export function store(key, value) {
  const s = JSON.stringify(value);
  let ok = true;
  for (const st of [sessionStorage, localStorage]) {
    try { st.setItem(key, s); } catch { ok = false; }
  }
  return ok;
}

export function load(key) {
  for (const st of [sessionStorage, localStorage]) {
    try {
      const s = st.getItem(key);
      if (s) return JSON.parse(s);
    } catch { /* unreadable: try the next */ }
  }
  return null;
}
