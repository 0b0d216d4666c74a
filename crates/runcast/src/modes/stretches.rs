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

/// Every ray's stretches for one set of ranges.
pub(super) struct Stretches {
    pub(super) levels: Vec<Level>,
    items: Vec<Item>,
    /// The LUT indices of the samples of DVR and X-ray stretches, ray after ray.
    samples: Vec<u16>,
    /// Per pixel, and one past the last: where its items and its samples start.
    item_at: Vec<u64>,
    sample_at: Vec<u64>,
}

/// One row's stretches while they are found.
#[derive(Default)]
struct Row {
    items: Vec<Item>,
    samples: Vec<u16>,
    /// Per pixel: its items and samples.
    counts: Vec<(u32, u32)>,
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
    fn close(&self, dmin: i32, dmax: i32, row: &mut Row) {
        let x = match self.mode {
            LocalMode::Dvr | LocalMode::Xray => self.n,
            LocalMode::Mip => (self.max - dmin) as u32,
            LocalMode::Average => {
                let m = (self.sum as f64 / self.n.max(1) as f64).round() as i32;
                (m.clamp(dmin, dmax) - dmin) as u32
            }
        };
        if self.n > 0 {
            row.items.push(Item { mode: self.mode, x });
        }
    }
}

/// What looking for the stretches came to.
pub(super) enum Found {
    Built(Stretches),
    /// They would take more than the room given (or the domain has more values than 16-bit
    /// indices hold).
    NoRoom,
    /// Asked to stop before they were all found.
    Stopped,
}

/// Blocks of rows the stretches are found in, so that finding them can stop between them.
const BLOCKS: usize = 16;

impl Stretches {
    /// The stretches of every ray of `runs` for `levels`, within `room` bytes, asking `stop`
    /// between blocks of rows whether to give up.
    pub(super) fn build(
        runs: &RunImage,
        levels: &[Level],
        room: u64,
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
        let index_bytes = (w * h + 1) as u64 * 16;
        let used = AtomicU64::new(index_bytes);
        if index_bytes > room {
            return Ok(Found::NoRoom);
        }
        let find = |y: usize| {
            let mut row = Row::default();
            for x in 0..w {
                let (i0, s0) = (row.items.len(), row.samples.len());
                let mut open = Open {
                    id: OUTSIDE,
                    mode: LocalMode::Dvr,
                    max: i32::MIN,
                    sum: 0,
                    n: 0,
                };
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
                                open.close(d.min, d.max, &mut row);
                                open.mode = mode;
                                open.max = i32::MIN;
                                open.sum = 0;
                                open.n = 0;
                            }
                            open.id = id;
                        }
                        match open.mode {
                            LocalMode::Dvr | LocalMode::Xray => row.samples.push(k as u16),
                            LocalMode::Mip => open.max = open.max.max(v),
                            LocalMode::Average => open.sum += v as i64,
                        }
                        open.n += 1;
                        true
                    },
                );
                open.close(d.min, d.max, &mut row);
                row.counts.push((
                    (row.items.len() - i0) as u32,
                    (row.samples.len() - s0) as u32,
                ));
            }
            let bytes =
                (row.items.len() * std::mem::size_of::<Item>() + row.samples.len() * 2) as u64;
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
        }
        let (ni, ns) = rows
            .iter()
            .fold((0, 0), |(a, b), r| (a + r.items.len(), b + r.samples.len()));
        let mut s = Stretches {
            levels: levels.to_vec(),
            items: Vec::with_capacity(ni),
            samples: Vec::with_capacity(ns),
            item_at: Vec::with_capacity(w * h + 1),
            sample_at: Vec::with_capacity(w * h + 1),
        };
        let (mut ia, mut sa) = (0u64, 0u64);
        for r in rows {
            for &(a, b) in &r.counts {
                s.item_at.push(ia);
                s.sample_at.push(sa);
                ia += a as u64;
                sa += b as u64;
            }
            s.items.extend_from_slice(&r.items);
            s.samples.extend_from_slice(&r.samples);
        }
        s.item_at.push(ia);
        s.sample_at.push(sa);
        Ok(Found::Built(s))
    }

    pub(super) fn bytes(&self) -> usize {
        self.items.len() * std::mem::size_of::<Item>()
            + self.samples.len() * 2
            + (self.item_at.len() + self.sample_at.len()) * 8
    }

    /// The two-level image under `lut`, which must be of the domain the stretches were found
    /// in.
    pub(super) fn render(&self, runs: &RunImage, lut: &Lut) -> Result<Image> {
        check_domain(runs, lut)?;
        if self.item_at.len() != runs.pixel_count() + 1 {
            return Err(Error::Invalid(
                "two-level stretches do not match their run image".into(),
            ));
        }
        let ert = runs.options.settings.ert;
        let xray: Vec<Vec4> = xray_terms(lut).into_iter().map(Vec4::from).collect();
        let entries = &lut.entries[..];
        Ok(per_pixel(runs.width, runs.height, |i| {
            let mut acc = Accum::default();
            let (a, b) = (self.item_at[i] as usize, self.item_at[i + 1] as usize);
            let mut s = self.sample_at[i] as usize;
            for it in self.items.get(a..b).unwrap_or(&[]) {
                let n = it.x as usize;
                match it.mode {
                    LocalMode::Dvr => {
                        for &k in self.samples.get(s..s + n).unwrap_or(&[]) {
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
                        for &k in self.samples.get(s..s + n).unwrap_or(&[]) {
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
