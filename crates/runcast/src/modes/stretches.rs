//! Two-level rays cut into their stretches once, for TF changes to composite.
//!
//! Which samples form a stretch, and in which local mode, depends on the ranges alone, not on
//! the TF; so do a MIP stretch's largest value and an average stretch's mean. For one set of
//! ranges every ray is walked once into a list of stretches: a MIP or average stretch as the
//! one value whose TF entry it takes, a DVR or X-ray stretch as its samples' LUT indices. A TF
//! change then looks up one entry per MIP or average stretch, and classifies the samples of
//! the others without finding their ranges, stepping through POLYs or reading the run bytes
//! again. The image is the walk's ([`render_two_level`]) to the bit.

use super::*;
use glam::Vec4;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

/// One stretch: its mode and, for MIP and average, the LUT index of its value, or for DVR and
/// X-ray, how many of the samples it takes. Adjacent DVR stretches are one: DVR composites
/// straight into the ray, and a ray that reaches the early-termination opacity stops at that
/// sample either way.
#[derive(Clone, Copy)]
struct Item {
    mode: LocalMode,
    x: u32,
}

/// Every ray's stretches for one set of ranges, row by row: rows are found in parallel and
/// kept as they are, not copied into one array (which would hold twice their memory while
/// it is made).
pub(super) struct Stretches {
    pub(super) levels: Vec<Level>,
    rows: Vec<Row>,
    width: usize,
}

/// One row's stretches.
#[derive(Default)]
struct Row {
    items: Vec<Item>,
    /// The LUT indices of the samples of DVR and X-ray stretches, ray after ray.
    samples: Vec<u16>,
    /// Per pixel, and one past the last: where its items and its samples start.
    item_at: Vec<u32>,
    sample_at: Vec<u32>,
}

impl Row {
    fn bytes(&self) -> usize {
        self.items.capacity() * std::mem::size_of::<Item>()
            + self.samples.capacity() * 2
            + (self.item_at.capacity() + self.sample_at.capacity()) * 4
    }
}

/// The stretch being found.
struct Open {
    id: u8,
    mode: LocalMode,
    max: i32,
    sum: i64,
    n: u32,
}

impl Open {
    fn close(&self, dmin: i32, dmax: i32, items: &mut Vec<Item>) {
        let x = match self.mode {
            LocalMode::Dvr | LocalMode::Xray => self.n,
            LocalMode::Mip => (self.max - dmin) as u32,
            LocalMode::Average => {
                let m = (self.sum as f64 / self.n.max(1) as f64).round() as i32;
                (m.clamp(dmin, dmax) - dmin) as u32
            }
        };
        if self.n > 0 {
            items.push(Item { mode: self.mode, x });
        }
    }
}

/// What looking for the stretches came to.
pub(super) enum Found {
    Built(Stretches),
    /// They would take more than the room given (or the domain has more values than 16-bit
    /// indices hold).
    NoRoom,
    /// The memory shared with other caches had no room for them now; it may later.
    NoSharedRoom,
    /// Asked to stop before they were all found.
    Stopped,
}

/// Blocks of rows the stretches are found in, so that finding them can stop between them.
const BLOCKS: usize = 16;

impl Stretches {
    /// The stretches of every ray of `runs` for `levels`, within `room` bytes, asking `stop`
    /// between blocks of rows whether to give up, and `shared` whether the memory shared
    /// with other caches leaves room for the bytes found so far (so that those count them as
    /// they grow, a block at a time).
    pub(super) fn build(
        runs: &RunImage,
        levels: &[Level],
        room: u64,
        shared: &dyn Fn(u64) -> bool,
        stop: &dyn Fn() -> bool,
    ) -> Result<Found> {
        Mode::TwoLevel {
            levels: levels.to_vec(),
        }
        .validate()?;
        let d = runs.domain;
        if d.len() > 1 << 16 {
            return Ok(Found::NoRoom);
        }
        let ids = level_ids(d, levels);
        let mode_of = |id: u8| levels.get(id as usize).map_or(LocalMode::Dvr, |l| l.mode);
        let (w, h) = (runs.width as usize, runs.height as usize);
        let used = AtomicU64::new(0);
        let find = |y: usize| -> Option<Row> {
            let mut row = Row::default();
            row.item_at.reserve_exact(w + 1);
            row.sample_at.reserve_exact(w + 1);
            for x in 0..w {
                row.item_at.push(u32::try_from(row.items.len()).ok()?);
                row.sample_at.push(u32::try_from(row.samples.len()).ok()?);
                let mut open = Open {
                    id: OUTSIDE,
                    mode: LocalMode::Dvr,
                    max: i32::MIN,
                    sum: 0,
                    n: 0,
                };
                let mut items = std::mem::take(&mut row.items);
                let mut samples = std::mem::take(&mut row.samples);
                walk(
                    runs.density.get(y * w + x),
                    runs.value_width,
                    d.min,
                    d.max,
                    |v| {
                        let k = (v - d.min) as usize;
                        let id = ids[k];
                        if id != open.id {
                            let mode = mode_of(id);
                            if !(mode == LocalMode::Dvr && open.mode == LocalMode::Dvr) {
                                open.close(d.min, d.max, &mut items);
                                open.mode = mode;
                                open.max = i32::MIN;
                                open.sum = 0;
                                open.n = 0;
                            }
                            open.id = id;
                        }
                        match open.mode {
                            LocalMode::Dvr | LocalMode::Xray => samples.push(k as u16),
                            LocalMode::Mip => open.max = open.max.max(v),
                            LocalMode::Average => open.sum += v as i64,
                        }
                        open.n += 1;
                        true
                    },
                );
                open.close(d.min, d.max, &mut items);
                row.items = items;
                row.samples = samples;
            }
            row.item_at.push(u32::try_from(row.items.len()).ok()?);
            row.sample_at.push(u32::try_from(row.samples.len()).ok()?);
            // Counted as held: what the vectors' growth left spare is given back first.
            row.items.shrink_to_fit();
            row.samples.shrink_to_fit();
            let bytes = row.bytes() as u64;
            (used.fetch_add(bytes, Relaxed) + bytes <= room).then_some(row)
        };
        let mut rows = Vec::with_capacity(h);
        for block in (0..h).collect::<Vec<_>>().chunks(h.div_ceil(BLOCKS).max(1)) {
            if stop() {
                return Ok(Found::Stopped);
            }
            let found: Vec<Option<Row>> = block.par_iter().map(|&y| find(y)).collect();
            let Some(found) = found.into_iter().collect::<Option<Vec<Row>>>() else {
                return Ok(Found::NoRoom);
            };
            rows.extend(found);
            if !shared(used.load(Relaxed)) {
                return Ok(Found::NoSharedRoom);
            }
        }
        Ok(Found::Built(Stretches {
            levels: levels.to_vec(),
            rows,
            width: w,
        }))
    }

    pub(super) fn bytes(&self) -> usize {
        self.rows.iter().map(Row::bytes).sum::<usize>()
            + self.rows.capacity() * std::mem::size_of::<Row>()
    }

    /// The two-level image under `lut`, which must be of the domain the stretches were found
    /// in.
    pub(super) fn render(&self, runs: &RunImage, lut: &Lut) -> Result<Image> {
        check_domain(runs, lut)?;
        if self.width != runs.width as usize || self.rows.len() != runs.height as usize {
            return Err(Error::Invalid(
                "two-level stretches do not match their run image".into(),
            ));
        }
        let ert = runs.options.settings.ert;
        let xray: Vec<Vec4> = xray_terms(lut).into_iter().map(Vec4::from).collect();
        let entries = &lut.entries[..];
        let w = self.width.max(1);
        Ok(per_pixel(runs.width, runs.height, |i| {
            let mut acc = Accum::default();
            let Some(row) = self.rows.get(i / w) else {
                return acc.rgba();
            };
            let x = i % w;
            let span = |at: &[u32]| {
                at.get(x)
                    .zip(at.get(x + 1))
                    .map_or(0..0, |(&a, &b)| a as usize..b as usize)
            };
            let mut s = span(&row.sample_at).start;
            for it in row.items.get(span(&row.item_at)).unwrap_or(&[]) {
                let n = it.x as usize;
                match it.mode {
                    LocalMode::Dvr => {
                        for &k in row.samples.get(s..s + n).unwrap_or(&[]) {
                            let e = entries[k as usize];
                            if e[3] > 0.0 {
                                acc.add(e);
                                if acc.alpha() >= ert {
                                    return acc.rgba();
                                }
                            }
                        }
                        s += n;
                        continue;
                    }
                    LocalMode::Xray => {
                        let mut x = Vec4::ZERO;
                        for &k in row.samples.get(s..s + n).unwrap_or(&[]) {
                            x += xray[k as usize];
                        }
                        s += n;
                        if let Some(e) = xray_stretch(x.to_array()) {
                            acc.add(e);
                        }
                    }
                    LocalMode::Mip | LocalMode::Average => {
                        if let Some(&e) = entries.get(n) {
                            acc.add(e);
                        }
                    }
                }
                if acc.alpha() >= ert {
                    break;
                }
            }
            acc.rgba()
        }))
    }
}
