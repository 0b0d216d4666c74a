// The transfer-function editor: histogram behind an opacity curve, colour stops below.
// Opacity: click to add, drag to move, double-click or right-click to remove.
// Colour: click a stop for the colour picker, drag to move, click the bar to add,
// double-click or right-click to remove; with the bar focused (and the pointer not on an
// opacity point), [ and ] pick a stop, Left and Right move it, Enter picks its colour, Insert
// adds one and Delete removes it. Wheel zooms the value window, shift-drag pans it.

import { interpColor, interpOpacity, rgbToHex, hexToRgb } from './tfmodel.js';

const PAD = { l: 40, r: 10, t: 8, b: 20 };
const HIT = 8;
const K = 100; // log opacity scale: y = ln(1 + K a) / ln(1 + K)

export class TFEditor {
  constructor(canvas, colorCanvas, picker, onChange) {
    this.cv = canvas;
    this.cc = colorCanvas;
    this.picker = picker;
    this.onChange = onChange;
    this.tf = null;
    this.hist = null;
    this.range = [0, 1];
    this.view = [0, 1];
    this.logHist = true;
    this.logOpacity = false;
    this.drag = null;
    this.hover = -1;
    this.cursor = null;
    // The pointer over the opacity plot ([px, py, w, h], null when elsewhere), the point last
    // pressed, added or nudged (the keyboard's, with the plot focused), and the point a run of
    // arrow-key nudges moves until the pointer moves.
    this.pointer = null;
    this.selected = -1;
    this.keyPoint = -1;
    // Whether the plot was focused from the keyboard (Tab, or [ and ] since): a mouse press
    // focuses it too, and must not leave the keys acting where the pointer no longer is.
    this.keyFocus = false;
    this.pressed = false;
    // The colour stop the keys act on while the colour bar has the focus.
    this.stop = -1;
    // Tells a screen reader what the keys picked or changed (set by the page).
    this.say = () => {};
    this.huOffset = 0;
    this.bindOpacity();
    this.bindColor();
    new ResizeObserver(() => this.draw()).observe(canvas);
  }

  setVolume(vol, hist) {
    this.hist = hist;
    // The values the data holds; the histogram's bins may reach a little past the maximum.
    const [lo, hi] = vol.value_range;
    this.range = [lo, hi > lo ? hi : lo + 1];
    this.view = [...this.range];
    this.huOffset = vol.hu_offset;
    this.hounsfield = vol.hounsfield;
    this.ct = !!vol.ct;
    this.integer = vol.scalar_type !== 'float32';
  }

  // A TF from elsewhere (undo, a preset, a file): the points the keys and the highlight were on
  // may be gone or moved, so the highlight is found again under the pointer.
  setTF(tf) {
    // The keys' colour stop is the one at the same value in the new TF (an undo of another
    // stop's removal keeps it in hand), else none: not whichever stop now has its index. A
    // screen reader hears which stop that is.
    const held = this.tf && this.stop >= 0 ? this.tf.color[this.stop] : null;
    this.stop = held ? tf.color.findIndex((q) => q[0] === held[0]) : -1;
    this.tf = tf;
    this.selected = -1;
    this.keyPoint = -1;
    if (document.activeElement === this.cc) {
      this.say(this.stop >= 0 ? this.stopText(this.stop) : 'no colour stop picked: [ and ] pick one');
    }
    this.hover = this.pointer ? this.hitOpacity(...this.pointer) : -1;
    this.draw();
  }

  // The opacity point the keys act on: the one being nudged while the pointer stays put, else
  // the one under the pointer, else, with the plot focused by the keyboard, the selected one.
  keyTarget() {
    if (!this.tf) return -1;
    const n = this.tf.opacity.length;
    if (this.keyPoint >= 0 && this.keyPoint < n) return this.keyPoint;
    const hit = this.pointer ? this.hitOpacity(...this.pointer) : -1;
    if (hit >= 0) return hit;
    return this.keyFocused() && this.selected < n ? this.selected : -1;
  }

  keyFocused() { return this.keyFocus && document.activeElement === this.cv; }

  // Keyboard selection of the previous (-1) or next (+1) opacity point.
  select(d) {
    if (!this.tf) return;
    const n = this.tf.opacity.length;
    // A selection left by the mouse does not count: the keyboard starts from an end.
    if (!this.keyFocus) this.selected = -1;
    this.selected = this.selected < 0 ? (d > 0 ? 0 : n - 1) : Math.min(n - 1, Math.max(0, this.selected + d));
    this.keyPoint = -1;
    this.keyFocus = true;
    this.say(this.pointText(this.selected));
    this.drawOpacity();
  }

  // Adds an opacity point on the curve halfway between point `i` and the next (from the last
  // point, the one before; with none picked, the window's middle), and picks it: the
  // keyboard's way to add one.
  insertOpacity(i, e) {
    if (!this.tf) return;
    const o = this.tf.opacity, n = o.length;
    const [v0, v1] = this.view;
    let from = v0, to = v1;
    if (i >= 0 && i < n - 1) [from, to] = [o[i][0], o[i + 1][0]];
    else if (i > 0) [from, to] = [o[i - 1][0], o[i][0]];
    else if (i === 0) [from, to] = [o[0][0], o[0][0] < (v0 + v1) / 2 ? v1 : v0];
    // Within what a drag allows: the data, and half its span past either end.
    const span = this.range[1] - this.range[0];
    let x = Math.min(this.range[1] + span / 2, Math.max(this.range[0] - span / 2, (from + to) / 2));
    if (this.integer) x = Math.round(x);
    if (o.some((q) => q[0] === x)) {
      this.say('no room for a point there: move one apart first');
      if (this.onRefused) this.onRefused('no room for an opacity point there: move one apart first');
      return;
    }
    const p = [x, +interpOpacity(this.tf, x).toFixed(4)];
    o.push(p);
    o.sort((u, v) => u[0] - v[0]);
    this.selected = o.indexOf(p);
    this.keyPoint = -1;
    this.keyFocus = true;
    this.say(`added ${this.pointText(this.selected)}`);
    this.changed(e);
  }

  pointText(i) {
    const o = this.tf.opacity, p = o[i];
    return p ? `opacity point ${i + 1} of ${o.length} at ${fmt(p[0])}, opacity ${p[1].toFixed(3)}` : '';
  }

  // The data's range, out to the TF's own points (a preset's may lie past the data), so that
  // every point can be seen and dragged.
  bounds() {
    let [a, b] = this.range;
    for (const p of this.tf ? [...this.tf.opacity, ...this.tf.color] : []) {
      if (Number.isFinite(p[0])) { a = Math.min(a, p[0]); b = Math.max(b, p[0]); }
    }
    return [a, b];
  }

  // The window Reset zoom shows: the data, and the TF's points up to half the data's span
  // beyond it (an HU preset on other data would otherwise shrink the data to a sliver).
  fullView() {
    const [a, b] = this.bounds(), [lo, hi] = this.range, span = hi - lo;
    const pad = 0.02 * span;
    const v = [Math.max(lo - span / 2, Math.min(lo, a - pad)), Math.min(hi + span / 2, Math.max(hi, b + pad))];
    // Whole values on integer data: a window of -65.44 … 4160.44 reads as noise.
    return this.integer ? [Math.floor(v[0]), Math.ceil(v[1])] : v;
  }

  // A value picked with the pointer, to the finest step a pixel can show (whole units on
  // integer data), and an opacity to four digits: what is saved stays readable.
  snapX(x, w) {
    const perPx = (this.view[1] - this.view[0]) / Math.max(1, w - PAD.l - PAD.r);
    let q = 10 ** Math.floor(Math.log10(perPx));
    if (this.integer) q = Math.max(1, q);
    return Number.isFinite(q) && q > 0 ? +(Math.round(x / q) * q).toPrecision(12) : x;
  }

  setView(lo, hi) {
    const [a, b] = this.bounds();
    const span = this.range[1] - this.range[0];
    lo = Math.max(a - 0.05 * span, lo);
    hi = Math.min(b + 0.05 * span, hi);
    if (hi - lo < span * 1e-3) return false;
    this.view = [lo, hi];
    this.draw();
    if (this.onView) this.onView();
    return true;
  }

  // Geometry ---------------------------------------------------------------------------------
  size(cv) {
    const dpr = window.devicePixelRatio || 1;
    const w = cv.clientWidth, h = cv.clientHeight;
    if (cv.width !== Math.round(w * dpr) || cv.height !== Math.round(h * dpr)) {
      cv.width = Math.round(w * dpr);
      cv.height = Math.round(h * dpr);
    }
    const ctx = cv.getContext('2d');
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return { ctx, w, h };
  }
  xToPx(x, w) { return PAD.l + (x - this.view[0]) / (this.view[1] - this.view[0]) * (w - PAD.l - PAD.r); }
  pxToX(px, w) { return this.view[0] + (px - PAD.l) / (w - PAD.l - PAD.r) * (this.view[1] - this.view[0]); }
  aToY(a, h) {
    const t = this.logOpacity ? Math.log1p(K * a) / Math.log1p(K) : a;
    return PAD.t + (1 - t) * (h - PAD.t - PAD.b);
  }
  yToA(y, h) {
    const t = Math.min(1, Math.max(0, 1 - (y - PAD.t) / (h - PAD.t - PAD.b)));
    return +(this.logOpacity ? Math.expm1(t * Math.log1p(K)) / K : t).toPrecision(4);
  }
  pos(ev, cv) {
    const r = cv.getBoundingClientRect();
    return [ev.clientX - r.left, ev.clientY - r.top, r.width, r.height];
  }
  clampX(x) { return Math.min(this.range[1], Math.max(this.range[0], x)); }

  // Drawing ----------------------------------------------------------------------------------
  draw() {
    if (!this.tf || !this.hist) return;
    this.drawOpacity();
    this.drawColor();
  }

  drawOpacity() {
    const { ctx, w, h } = this.size(this.cv);
    ctx.clearRect(0, 0, w, h);
    // The histogram layer changes only with the size, window, scale and colours: an opacity
    // drag redraws the curve over a cached copy.
    const dpr = window.devicePixelRatio || 1;
    const key = `${w}x${h}@${dpr}|${this.view}|${this.logHist}|${JSON.stringify(this.tf.color)}`;
    if (this.histKey !== key || this.histOf !== this.hist) {
      const oc = this.histCanvas || (this.histCanvas = document.createElement('canvas'));
      oc.width = this.cv.width;
      oc.height = this.cv.height;
      const hc = oc.getContext('2d');
      hc.setTransform(dpr, 0, 0, dpr, 0, 0);
      this.drawHistogram(hc, w, h);
      this.histKey = key;
      this.histOf = this.hist;
    }
    ctx.save();
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.drawImage(this.histCanvas, 0, 0);
    ctx.restore();
    this.drawCurve(ctx, w, h);
    if (this.onDraw) this.onDraw();
  }

  // The opacity point typed values go to: the one the keys act on, else the last one clicked.
  typedPoint() {
    if (!this.tf) return -1;
    const k = this.keyTarget();
    return k >= 0 ? k : (this.selected >= 0 && this.selected < this.tf.opacity.length ? this.selected : -1);
  }

  // Sets opacity point i to value x and opacity a (either null: kept), between its
  // neighbours and within 0..1, as a drag would.
  setPoint(i, x, a, e) {
    const o = this.tf.opacity, p = o[i];
    if (!p) return;
    // The end points go no further than half the data's span past it (what Reset zoom shows).
    const span = this.range[1] - this.range[0];
    const lo = i > 0 ? o[i - 1][0] : this.range[0] - 0.5 * span;
    const hi = i < o.length - 1 ? o[i + 1][0] : this.range[1] + 0.5 * span;
    const q = [x === null ? p[0] : Math.min(hi, Math.max(lo, x)), a === null ? p[1] : Math.min(1, Math.max(0, a))];
    this.selected = i;
    if (q[0] === p[0] && q[1] === p[1]) { this.draw(); return; }
    o[i] = q;
    this.say(this.pointText(i));
    this.changed(e);
  }

  drawHistogram(ctx, w, h) {
    ctx.fillStyle = '#15181d';
    ctx.fillRect(PAD.l, PAD.t, w - PAD.l - PAD.r, h - PAD.t - PAD.b);
    // Histogram, coloured by the TF colour at each bin.
    const c = this.hist.counts, n = c.length;
    const h0 = this.hist.data_min, bw = (this.hist.data_max - h0) / n;
    let max = 1;
    for (let i = 0; i < n; i++) max = Math.max(max, c[i]);
    const ph = h - PAD.t - PAD.b;
    // Bars on whole device pixels in opaque colours (the old translucent ones over the
    // background): bars of fractional width overlapped or left gaps, a comb that read as
    // empty bins.
    const bg = [21, 24, 29], dpr = window.devicePixelRatio || 1;
    for (let i = 0; i < n; i++) {
      if (c[i] === 0) continue;
      const x0 = Math.round(this.xToPx(h0 + i * bw, w) * dpr) / dpr, x1 = Math.round(this.xToPx(h0 + (i + 1) * bw, w) * dpr) / dpr;
      if (x1 < PAD.l || x0 > w - PAD.r) continue;
      const v = this.logHist ? Math.log1p(c[i]) / Math.log1p(max) : c[i] / max;
      const rgb = interpColor(this.tf, h0 + (i + 0.5) * bw);
      ctx.fillStyle = `rgb(${rgb.map((q, k) => Math.round(0.75 * (60 + q * 90) + 0.25 * bg[k])).join(',')})`;
      const l = Math.max(PAD.l, x0), r = Math.min(w - PAD.r, Math.max(x1, x0 + 1 / dpr));
      ctx.fillRect(l, PAD.t + ph * (1 - v), r - l, ph * v);
    }
  }

  drawCurve(ctx, w, h) {
    const ph = h - PAD.t - PAD.b;
    // Grid and axes.
    ctx.strokeStyle = '#2c313a';
    ctx.lineWidth = 1;
    ctx.fillStyle = '#8b93a1';
    ctx.font = '10px system-ui, sans-serif';
    ctx.textAlign = 'right';
    ctx.textBaseline = 'middle';
    for (const a of this.logOpacity ? [0, 0.01, 0.05, 0.2, 0.5, 1] : [0, 0.25, 0.5, 0.75, 1]) {
      const y = this.aToY(a, h);
      ctx.beginPath(); ctx.moveTo(PAD.l, y + 0.5); ctx.lineTo(w - PAD.r, y + 0.5); ctx.stroke();
      ctx.fillText(String(a), PAD.l - 4, y);
    }
    ctx.textAlign = 'center';
    ctx.textBaseline = 'top';
    for (const x of ticks(this.view[0], this.view[1], Math.max(2, Math.floor(w / 70)))) {
      const px = this.xToPx(x, w);
      ctx.beginPath(); ctx.moveTo(px + 0.5, PAD.t); ctx.lineTo(px + 0.5, h - PAD.b); ctx.stroke();
      // Kept whole inside the plot's width (the last label was cut at the edge).
      const label = fmt(x), half = ctx.measureText(label).width / 2;
      ctx.fillText(label, Math.min(w - half - 1, Math.max(half + 1, px)), h - PAD.b + 4);
    }
    // What the axis counts: a CT's values are CT numbers (HU + offset) unless stored as HU.
    const unit = this.hounsfield ? 'HU' : this.ct ? (this.huOffset ? `CT numbers (HU + ${this.huOffset})` : 'HU') : 'data values';
    ctx.textAlign = 'left';
    ctx.fillStyle = '#6f7785';
    ctx.fillText(unit, PAD.l + 4, PAD.t + 4);
    // Opacity curve, filled under with the TF colours.
    const o = this.tf.opacity;
    const y0 = this.aToY(0, h);
    const grad = ctx.createLinearGradient(PAD.l, 0, w - PAD.r, 0);
    for (let i = 0; i <= 16; i++) {
      const x = this.view[0] + i / 16 * (this.view[1] - this.view[0]);
      grad.addColorStop(i / 16, rgbToHex(interpColor(this.tf, x)) + '55');
    }
    ctx.save();
    ctx.beginPath(); ctx.rect(PAD.l, PAD.t, w - PAD.l - PAD.r, ph); ctx.clip();
    const pts = [[this.range[0] - 1e9, o[0][1]], ...o, [this.range[1] + 1e9, o[o.length - 1][1]]];
    const path = new Path2D();
    // Sample between points so the log scale draws the true (linear-in-opacity) segments.
    path.moveTo(this.xToPx(pts[0][0], w), y0);
    for (let i = 0; i < pts.length; i++) {
      if (i > 0 && this.logOpacity) {
        const [a, b] = [pts[i - 1], pts[i]];
        const pa = Math.max(PAD.l - 2, this.xToPx(a[0], w)), pb = Math.min(w, this.xToPx(b[0], w));
        for (let s = 1; s < 24 && pb > pa; s++) {
          const px = pa + (pb - pa) * s / 24, x = this.pxToX(px, w);
          path.lineTo(px, this.aToY(interpOpacity(this.tf, x), h));
        }
      }
      path.lineTo(this.xToPx(pts[i][0], w), this.aToY(pts[i][1], h));
    }
    path.lineTo(this.xToPx(pts[pts.length - 1][0], w), y0);
    path.closePath();
    ctx.fillStyle = grad;
    ctx.fill(path);
    ctx.strokeStyle = '#e8ecf2';
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    let first = true;
    for (let i = 0; i < pts.length; i++) {
      if (i > 0 && this.logOpacity) {
        const [a, b] = [pts[i - 1], pts[i]];
        const pa = Math.max(PAD.l - 2, this.xToPx(a[0], w)), pb = Math.min(w, this.xToPx(b[0], w));
        for (let s = 1; s < 24 && pb > pa; s++) {
          const px = pa + (pb - pa) * s / 24;
          ctx.lineTo(px, this.aToY(interpOpacity(this.tf, this.pxToX(px, w)), h));
        }
      }
      const X = this.xToPx(pts[i][0], w), Y = this.aToY(pts[i][1], h);
      if (first) { ctx.moveTo(X, Y); first = false; } else ctx.lineTo(X, Y);
    }
    ctx.stroke();
    ctx.restore();
    // Control points.
    o.forEach((p, i) => {
      const X = this.xToPx(p[0], w), Y = this.aToY(p[1], h);
      if (X < PAD.l - HIT || X > w - PAD.r + HIT) return;
      ctx.beginPath();
      const focused = i === this.selected && this.keyFocused();
      const lit = i === this.hover || focused || (this.drag && this.drag.kind === 'o' && this.drag.i === i);
      ctx.arc(X, Y, lit ? 6 : 4.5, 0, 2 * Math.PI);
      ctx.fillStyle = rgbToHex(interpColor(this.tf, p[0]));
      ctx.fill();
      ctx.lineWidth = 1.5;
      ctx.strokeStyle = i === this.hover || focused ? '#ffb347' : '#f4f6f9';
      ctx.stroke();
    });
    // Cursor read-out.
    if (this.cursor) {
      const [x, a] = this.cursor;
      let t = `value ${fmt(x)}`;
      if (this.hounsfield) t += ' HU';
      else if (this.ct && this.huOffset) t += ` (${fmt(x - this.huOffset)} HU)`;
      // The TF's own opacity there, and where the pointer would put a point.
      t += `  TF opacity ${interpOpacity(this.tf, x).toFixed(3)}  pointer ${a.toFixed(3)}`;
      ctx.textAlign = 'right';
      ctx.textBaseline = 'top';
      // On a dark plate: points and the curve pass under it.
      const tw = ctx.measureText(t).width;
      ctx.fillStyle = 'rgba(21, 24, 29, 0.8)';
      ctx.fillRect(w - PAD.r - tw - 8, PAD.t + 1, tw + 8, 15);
      ctx.fillStyle = '#c9d1dc';
      ctx.fillText(t, w - PAD.r - 4, PAD.t + 4);
    }
  }

  drawColor() {
    const { ctx, w, h } = this.size(this.cc);
    ctx.clearRect(0, 0, w, h);
    const barH = h - 12;
    const n = Math.max(2, Math.round(w - PAD.l - PAD.r));
    for (let i = 0; i < n; i++) {
      const x = this.pxToX(PAD.l + i, w);
      ctx.fillStyle = rgbToHex(interpColor(this.tf, x));
      ctx.fillRect(PAD.l + i, 0, 1.5, barH);
    }
    ctx.strokeStyle = '#3a3f48';
    ctx.strokeRect(PAD.l + 0.5, 0.5, w - PAD.l - PAD.r - 1, barH - 1);
    this.tf.color.forEach((p, i) => {
      const X = this.xToPx(p[0], w);
      if (X < PAD.l - HIT || X > w - PAD.r + HIT) return;
      ctx.beginPath();
      ctx.moveTo(X, barH - 5); ctx.lineTo(X - 6, h - 1); ctx.lineTo(X + 6, h - 1); ctx.closePath();
      ctx.fillStyle = rgbToHex(p.slice(1));
      ctx.fill();
      // The stop in hand (the keys' and the typed fields'): orange while the bar has the keys.
      const keyed = i === this.stop && document.activeElement === this.cc;
      ctx.lineWidth = i === this.stop ? 2 : 1.2;
      ctx.strokeStyle = keyed || (this.drag && this.drag.kind === 'c' && this.drag.i === i) ? '#ffb347' : '#f4f6f9';
      ctx.stroke();
    });
    if (this.onColorDraw) this.onColorDraw();
  }

  // Interaction ------------------------------------------------------------------------------
  hitOpacity(px, py, w, h) {
    let best = -1, bd = HIT * HIT;
    this.tf.opacity.forEach((p, i) => {
      const dx = this.xToPx(p[0], w) - px, dy = this.aToY(p[1], h) - py;
      if (dx * dx + dy * dy <= bd) { bd = dx * dx + dy * dy; best = i; }
    });
    return best;
  }

  bindOpacity() {
    const cv = this.cv;
    cv.addEventListener('contextmenu', (e) => e.preventDefault());
    cv.addEventListener('pointerdown', (e) => {
      this.pressed = true;
      this.keyFocus = false;
      if (!this.tf) return;
      const [px, py, w, h] = this.pos(e, cv);
      cv.setPointerCapture(e.pointerId);
      if (e.shiftKey || e.button === 1) {
        this.drag = { kind: 'pan', x0: px, view: [...this.view], w };
        return;
      }
      const i = this.hitOpacity(px, py, w, h);
      if (e.button === 2) {
        if (i >= 0) this.removeOpacity(i, e);
        return;
      }
      if (i >= 0) {
        this.drag = { kind: 'o', i, moved: false };
        this.selected = i;
      } else if (px >= PAD.l && px <= w - PAD.r && py >= PAD.t && py <= h - PAD.b) {
        // Click to add (in the plot, not its axis labels): the new point is dragged straight away.
        const p = [this.clampX(this.snapX(this.pxToX(px, w), w)), this.yToA(py, h)];
        // A double-click here takes this point away again with its step (see dblclick).
        this.justAdded = { p, t: e.timeStamp };
        this.tf.opacity.push(p);
        this.tf.opacity.sort((a, b) => a[0] - b[0]);
        this.drag = { kind: 'o', i: this.tf.opacity.indexOf(p), moved: true };
        this.selected = this.drag.i;
        this.changed(e);
      }
    });
    const dragTo = (e) => {
      const [px, py, w, h] = this.pos(e, cv);
      const d = this.drag, o = this.tf.opacity;
      // Points keep their order: a point moves between its neighbours.
      const [a, b] = this.bounds();
      const lo = d.i > 0 ? o[d.i - 1][0] : a;
      const hi = d.i < o.length - 1 ? o[d.i + 1][0] : b;
      const p = [Math.min(hi, Math.max(lo, this.snapX(this.pxToX(px, w), w))), this.yToA(py, h)];
      if (p[0] === o[d.i][0] && p[1] === o[d.i][1]) return; // a raw update already sent it
      o[d.i] = p;
      d.moved = true;
      this.changed(e);
    };
    // Raw pointer updates are not held back to the next animation frame like pointermove:
    // an opacity drag goes to the server as soon as the pointer moves.
    cv.addEventListener('pointerrawupdate', (e) => {
      if (this.tf && this.drag && this.drag.kind === 'o') dragTo(e);
    });
    cv.addEventListener('pointermove', (e) => {
      if (!this.tf) return;
      const [px, py, w, h] = this.pos(e, cv);
      this.cursor = [this.pxToX(px, w), this.yToA(py, h)];
      this.pointer = [px, py, w, h];
      this.keyPoint = -1;
      const d = this.drag;
      if (d && d.kind === 'pan') {
        const dx = (px - d.x0) / (d.w - PAD.l - PAD.r) * (d.view[1] - d.view[0]);
        this.setView(d.view[0] - dx, d.view[1] - dx);
        return;
      }
      if (d && d.kind === 'o') {
        dragTo(e);
        return;
      }
      const hv = this.hitOpacity(px, py, w, h);
      cv.style.cursor = hv >= 0 ? 'grab' : 'crosshair';
      this.hover = hv;
      this.drawOpacity();
    });
    const end = (e) => {
      this.pressed = false;
      this.drag = null;
      try { cv.releasePointerCapture(e.pointerId); } catch { /* not captured */ }
      this.drawOpacity();
    };
    cv.addEventListener('pointerup', end);
    cv.addEventListener('pointercancel', end);
    cv.addEventListener('pointerleave', () => {
      this.cursor = null; this.pointer = null; this.hover = -1; this.keyPoint = -1; this.drawOpacity();
    });
    cv.addEventListener('focus', () => { this.keyFocus = !this.pressed; this.drawOpacity(); });
    cv.addEventListener('blur', () => { this.keyFocus = false; this.drawOpacity(); });
    cv.addEventListener('dblclick', (e) => {
      const [px, py, w, h] = this.pos(e, cv);
      const i = this.hitOpacity(px, py, w, h);
      if (i < 0) return;
      // The double-click's first click added this point: the page takes back that step
      // instead of making a second one that removes it.
      const a = this.justAdded;
      this.justAdded = null;
      if (a && this.tf.opacity[i] === a.p && e.timeStamp - a.t < 1000 && this.onCancelAdd && this.onCancelAdd()) {
        return;
      }
      this.removeOpacity(i, e);
    });
    const zoom = (e) => {
      e.preventDefault();
      const [px, , w] = this.pos(e, e.currentTarget);
      const x = this.pxToX(px, w);
      const f = Math.exp(e.deltaY * 0.0015);
      this.setView(x - (x - this.view[0]) * f, x + (this.view[1] - x) * f);
    };
    cv.addEventListener('wheel', zoom, { passive: false });
    this.cc.addEventListener('wheel', zoom, { passive: false });
  }

  // Moves opacity point i by dx in value and da in opacity, between its neighbours. On the
  // log opacity axis da is a step of the axis, as a drag's is: fine near zero, where a step of
  // opacity would jump tenfold.
  nudge(i, dx, da, e) {
    const o = this.tf.opacity, p = o[i];
    if (!p) return;
    const [a, b] = this.bounds();
    const lo = i > 0 ? o[i - 1][0] : a, hi = i < o.length - 1 ? o[i + 1][0] : b;
    const L = Math.log1p(K);
    const up = this.logOpacity
      ? +(Math.expm1(Math.min(1, Math.max(0, Math.log1p(K * p[1]) / L + da)) * L) / K).toPrecision(4)
      : roundTo(p[1] + da, da);
    const q = [Math.min(hi, Math.max(lo, nudged(p[0], dx, this.integer))), Math.min(1, Math.max(0, up))];
    this.keyPoint = i;
    this.selected = i;
    if (q[0] === p[0] && q[1] === p[1]) return;
    o[i] = q;
    this.say(this.pointText(i));
    this.changed(e);
  }

  removeOpacity(i, e) {
    if (this.tf.opacity.length <= 1) return;
    this.tf.opacity.splice(i, 1);
    this.hover = -1;
    this.keyPoint = -1;
    this.selected = Math.min(i, this.tf.opacity.length - 1);
    this.changed(e);
    this.say(`removed; ${this.pointText(this.selected)}`);
  }

  hitColor(px, w) {
    let best = -1, bd = HIT;
    this.tf.color.forEach((p, i) => {
      const d = Math.abs(this.xToPx(p[0], w) - px);
      if (d <= bd) { bd = d; best = i; }
    });
    return best;
  }

  bindColor() {
    const cc = this.cc;
    cc.addEventListener('contextmenu', (e) => e.preventDefault());
    cc.addEventListener('pointerdown', (e) => {
      if (!this.tf) return;
      const [px, , w] = this.pos(e, cc);
      const i = this.hitColor(px, w);
      if (e.button === 2) {
        // As with a double click, the last stop stays: without stops the TF is all white.
        this.removeStop(i, e);
        return;
      }
      cc.setPointerCapture(e.pointerId);
      if (i >= 0) {
        this.drag = { kind: 'c', i, moved: false, x0: px };
        this.stop = i;
      } else if (px >= PAD.l && px <= w - PAD.r) {
        const x = this.clampX(this.snapX(this.pxToX(px, w), w));
        const p = [x, ...interpColor(this.tf, x).map((v) => Math.round(v * 1e4) / 1e4)];
        // A double-click here takes this stop away again with its step (see dblclick).
        this.justAddedStop = { p, t: e.timeStamp };
        this.tf.color.push(p);
        this.tf.color.sort((a, b) => a[0] - b[0]);
        this.drag = { kind: 'c', i: this.tf.color.indexOf(p), moved: false, x0: px };
        this.stop = this.drag.i;
        this.changed(e);
      }
    });
    cc.addEventListener('pointermove', (e) => {
      const d = this.drag;
      const [px, , w] = this.pos(e, cc);
      if (!d || d.kind !== 'c') {
        cc.style.cursor = this.tf && this.hitColor(px, w) >= 0 ? 'grab' : 'copy';
        return;
      }
      if (!d.moved && Math.abs(px - d.x0) < 3) return;
      const c = this.tf.color;
      const [a, b] = this.bounds();
      const lo = d.i > 0 ? c[d.i - 1][0] : a;
      const hi = d.i < c.length - 1 ? c[d.i + 1][0] : b;
      c[d.i][0] = Math.min(hi, Math.max(lo, this.snapX(this.pxToX(px, w), w)));
      d.moved = true;
      this.changed(e);
    });
    cc.addEventListener('pointerup', (e) => {
      const d = this.drag;
      this.drag = null;
      // A click picks a colour once it is not the first of a double click (which removes the
      // stop): the picker must not open for a stop that is going, or for the one after it.
      if (d && d.kind === 'c' && !d.moved) {
        const stop = this.tf.color[d.i];
        clearTimeout(this.pickTimer);
        // Longer than the usual double-click interval (up to 500 ms).
        this.pickTimer = setTimeout(() => this.pick(stop), 500);
      }
      this.drawColor();
    });
    cc.addEventListener('dblclick', (e) => {
      clearTimeout(this.pickTimer);
      const [px, , w] = this.pos(e, cc);
      const i = this.hitColor(px, w);
      // The double-click's first click added this stop: the page takes back that step
      // instead of making a second one that removes it, as on the opacity plot.
      const a = this.justAddedStop;
      this.justAddedStop = null;
      if (i >= 0 && a && this.tf.color[i] === a.p && e.timeStamp - a.t < 1000
        && this.onCancelAdd && this.onCancelAdd()) {
        if (this.stop >= this.tf.color.length) this.stop = -1;
        this.drawColor();
        return;
      }
      this.removeStop(i, e);
    });
    cc.addEventListener('focus', () => this.drawColor());
    cc.addEventListener('blur', () => this.drawColor());
  }

  // Removes colour stop i (not the last one left); the keys' stop follows its stop.
  removeStop(i, e) {
    const c = this.tf.color;
    if (i < 0 || i >= c.length || c.length <= 1) return;
    c.splice(i, 1);
    if (this.stop === i) this.stop = -1;
    else if (this.stop > i) this.stop -= 1;
    this.changed(e);
  }

  // Sets colour stop i to value x and colour rgb (0..1 each; either null: kept), between its
  // neighbours and within the plot's reach, as a drag would. Returns the stop as it is now.
  setStop(i, x, rgb, e) {
    const c = this.tf.color, p = c[i];
    if (!p) return null;
    const span = this.range[1] - this.range[0];
    const lo = i > 0 ? c[i - 1][0] : Math.min(this.bounds()[0], this.range[0] - 0.5 * span);
    const hi = i < c.length - 1 ? c[i + 1][0] : Math.max(this.bounds()[1], this.range[1] + 0.5 * span);
    const q = [x === null ? p[0] : Math.min(hi, Math.max(lo, x)), ...(rgb || p.slice(1))];
    // The stop in hand stays the caller's: a click on another stop, whose press came before
    // the field's change (on blur), has already taken it.
    if (q.every((v, k) => v === p[k])) { this.drawColor(); return p; }
    // The stop keeps its identity (the picker and the typed fields hold it by reference).
    for (let k = 0; k < 4; k++) p[k] = q[k];
    this.say(this.stopText(i));
    this.changed(e);
    return p;
  }

  stopText(i) {
    const c = this.tf.color, p = c[i];
    return `colour stop ${i + 1} of ${c.length} at ${fmt(p[0])}, ${rgbToHex(p.slice(1))}`;
  }

  // A key for the focused colour bar; returns whether it was one of the bar's. Only keys
  // that change something make an edit (and an undo step).
  colorKey(e) {
    if (!this.tf) return false;
    const c = this.tf.color, n = c.length;
    if (this.stop >= n) this.stop = n - 1;
    const i = this.stop;
    const none = () => this.say('no colour stop picked: [ and ] pick one');
    if (e.key === '[' || e.key === ']') {
      const d = e.key === ']' ? 1 : -1;
      this.stop = i < 0 ? (d > 0 ? 0 : n - 1) : Math.min(n - 1, Math.max(0, i + d));
      this.say(this.stopText(this.stop));
      this.drawColor();
    } else if (e.key === 'ArrowLeft' || e.key === 'ArrowRight') {
      if (i < 0) { none(); return true; }
      // A hundredth of the window (Shift: a thousandth), between the neighbours.
      const dx = (e.key === 'ArrowRight' ? 1 : -1) * (e.shiftKey ? 0.001 : 0.01) * (this.view[1] - this.view[0]);
      const [a, b] = this.bounds();
      const lo = i > 0 ? c[i - 1][0] : a, hi = i < n - 1 ? c[i + 1][0] : b;
      const x = Math.min(hi, Math.max(lo, nudged(c[i][0], dx, this.integer)));
      if (x === c[i][0]) return true;
      c[i][0] = x;
      this.say(this.stopText(i));
      this.changed(e);
    } else if (e.key === 'ArrowUp' || e.key === 'ArrowDown') {
      // Nothing to move up or down; the page does not scroll under the bar either.
    } else if (e.key === 'Enter' || e.key === ' ') {
      if (i >= 0) this.pick(c[i]); else none();
    } else if (e.key === 'Delete' || e.key === 'Backspace') {
      // The last stop stays, as with the mouse.
      if (i < 0) { none(); return true; }
      if (n <= 1) return true;
      this.removeStop(i, e);
      this.stop = Math.min(i, n - 2);
      this.say(`removed; ${this.stopText(this.stop)}`);
      // removeStop drew the bar before the stop in hand moved on to the next one.
      this.drawColor();
    } else if (e.key === 'Insert' || e.key === '+') {
      // Halfway between the picked stop and the next (from the last stop, the one before; from
      // the only one, the far end of the window; with none picked, the window's middle), in
      // the colour the bar has there.
      const [v0, v1] = this.view;
      let from = v0, to = v1;
      if (i >= 0 && i < n - 1) [from, to] = [c[i][0], c[i + 1][0]];
      else if (i > 0) [from, to] = [c[i - 1][0], c[i][0]];
      else if (i === 0) [from, to] = [c[0][0], c[0][0] < (v0 + v1) / 2 ? v1 : v0];
      // On integer data a whole value, and the colour to four places, as a click makes them.
      const mid = this.clampX((from + to) / 2);
      const x = this.integer ? Math.round(mid) : mid;
      if (c.some((q) => q[0] === x)) {
        this.say('no room for a stop there: move one apart first');
        if (this.onRefused) this.onRefused('no room for a colour stop there: move one apart first');
        return true;
      }
      const p = [x, ...interpColor(this.tf, x).map((v) => Math.round(v * 1e4) / 1e4)];
      c.push(p);
      c.sort((u, v) => u[0] - v[0]);
      this.stop = c.indexOf(p);
      this.say(`added ${this.stopText(this.stop)}`);
      this.changed(e);
    } else {
      return false;
    }
    return true;
  }

  // Opens the colour picker for a stop (the array itself: indices move as stops come and go).
  pick(p) {
    if (!p || !this.tf.color.includes(p)) return;
    this.picker.value = rgbToHex(p.slice(1));
    this.picker.oninput = (ev) => {
      const q = this.tf.color.includes(p) ? p : null;
      if (!q) return;
      const rgb = hexToRgb(this.picker.value);
      q[1] = rgb[0]; q[2] = rgb[1]; q[3] = rgb[2];
      this.changed(ev);
    };
    this.picker.click();
  }

  changed(e) {
    // Send first: the redraw then overlaps the server's render.
    this.onChange(e ? e.timeStamp : performance.now());
    this.draw();
  }
}

// x to the power of ten just below a step's size (a nudge by a hundredth of 3272 lands on
// tens, not on 616.2588), and to whole units at least where `whole`.
function roundTo(x, step, whole = false) {
  if (!step) return x;
  let q = 10 ** Math.floor(Math.log10(Math.abs(step)));
  if (whole) q = Math.max(1, q);
  return Number.isFinite(q) && q > 0 ? +(Math.round(x / q) * q).toPrecision(12) : x;
}

// A nudge of a value: on integer data at least one whole unit, landing on whole units.
function nudged(x, dx, whole) {
  if (whole && dx) dx = Math.sign(dx) * Math.max(1, Math.abs(dx));
  return roundTo(x + dx, dx, whole);
}

function ticks(lo, hi, n) {
  const span = hi - lo;
  const step0 = span / n;
  const mag = Math.pow(10, Math.floor(Math.log10(step0)));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= step0) || mag * 10;
  const out = [];
  for (let x = Math.ceil(lo / step) * step; x <= hi + 1e-9; x += step) out.push(x);
  return out;
}

function fmt(x) {
  const a = Math.abs(x);
  if (a >= 1000 || a === 0) return String(Math.round(x));
  if (a >= 10) return x.toFixed(0);
  if (a >= 1) return x.toFixed(1);
  return x.toPrecision(2);
}
