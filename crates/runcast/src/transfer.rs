//! Transfer functions: piecewise-linear opacity and colour over data values, and their
//! rasterisation to a lookup table over the integer domain.

use crate::error::{Error, Result};
use crate::shading::Lighting;
use crate::volume::{Domain, Volume};

/// Units of a transfer function's x coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Units {
    /// The volume's own values (HU for a CT in HU).
    #[default]
    Data,
    /// Hounsfield units; shifted by 1024 on unsigned CT data stored as CT numbers.
    Hu,
    /// 0..1 over the volume's value range.
    Relative,
}

/// Most control points a transfer function may have, per curve.
pub const MAX_POINTS: usize = 4096;

/// The largest TF file read: far more than 4096 points take.
pub const MAX_TF_BYTES: u64 = 16 << 20;

/// A 1D transfer function in the style of ParaView's editor. JSON format in `docs/formats.md`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransferFunction {
    #[serde(default, deserialize_with = "name")]
    pub name: String,
    #[serde(default, deserialize_with = "units")]
    pub units: Units,
    /// `[value, opacity]`, opacity in 0..1.
    #[serde(deserialize_with = "points::<_, 2>")]
    pub opacity: Vec<[f64; 2]>,
    /// `[value, r, g, b]`, components in 0..1. Empty means white.
    #[serde(default, deserialize_with = "points::<_, 4>")]
    pub color: Vec<[f64; 4]>,
    /// Shading coefficients suggested by the preset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shading: Option<Lighting>,
}

/// A name, with `null` read as none (as `shading: null` is).
fn name<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<String, D::Error> {
    use serde::Deserialize;
    Ok(Option::<String>::deserialize(d)?.unwrap_or_default())
}

/// The units by name; anything else is named as such (serde's own message for a number
/// here, "expected value", said nothing of units).
fn units<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Units, D::Error> {
    use serde::Deserialize;
    match serde_json::Value::deserialize(d)? {
        // "HU" is how the unit is written everywhere else.
        serde_json::Value::String(s) if s.eq_ignore_ascii_case("data") => Ok(Units::Data),
        serde_json::Value::String(s) if s.eq_ignore_ascii_case("hu") => Ok(Units::Hu),
        serde_json::Value::String(s) if s.eq_ignore_ascii_case("relative") => Ok(Units::Relative),
        other => Err(serde::de::Error::custom(format!(
            "units are \"data\", \"hu\" or \"relative\", not {other}"
        ))),
    }
}

/// Control points of `N` numbers each, read as lists so that a point of the wrong length is
/// named as such (a fixed-size array with one number too many reads as "trailing characters").
fn points<'de, D: serde::Deserializer<'de>, const N: usize>(
    d: D,
) -> std::result::Result<Vec<[f64; N]>, D::Error> {
    let what = if N == 2 {
        "[value, opacity]"
    } else {
        "[value, r, g, b]"
    };
    let lists: Vec<Vec<f64>> = serde::Deserialize::deserialize(d)?;
    lists
        .into_iter()
        .enumerate()
        .map(|(i, p)| {
            <[f64; N]>::try_from(p.as_slice()).map_err(|_| {
                serde::de::Error::custom(format!(
                    "point {} has {} numbers: a point is {what}",
                    i + 1,
                    p.len()
                ))
            })
        })
        .collect()
}

impl TransferFunction {
    pub fn from_json(s: &str) -> Result<Self> {
        let tf: TransferFunction =
            crate::io::json_object(s, "a TF").map_err(Error::TransferFunction)?;
        tf.validate()?;
        Ok(tf)
    }
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a transfer function always serialises")
    }

    /// Checks the points' count and ranges. (Points need not be sorted: the rasteriser sorts
    /// a copy, stably, so that equal values keep their order and make a step.)
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::TransferFunction(m));
        if self.opacity.is_empty() {
            return bad("needs at least one opacity point".into());
        }
        if self.opacity.len() > MAX_POINTS || self.color.len() > MAX_POINTS {
            return bad(format!("at most {MAX_POINTS} points per curve"));
        }
        // Far past any data, and small enough that spans between points and the mapping of
        // relative units to data values stay finite.
        let max_x = match self.units {
            Units::Relative => 1e6,
            _ => 1e300,
        };
        let xs = self.opacity.iter().map(|p| p[0]);
        if let Some(x) = xs
            .chain(self.color.iter().map(|p| p[0]))
            .find(|x| x.abs() > max_x)
        {
            return bad(format!("control point value {x:e} is beyond ±{max_x:e}"));
        }
        for p in &self.opacity {
            if !p[0].is_finite() || !(0.0..=1.0).contains(&p[1]) {
                return bad(format!(
                    "opacity point {p:?} needs a finite value and an opacity in 0..1"
                ));
            }
        }
        for p in &self.color {
            if !p[0].is_finite() || p[1..].iter().any(|c| !(0.0..=1.0).contains(c)) {
                return bad(format!(
                    "colour point {p:?} needs a finite value and components in 0..1"
                ));
            }
        }
        if let Some(l) = &self.shading {
            l.validate()
                .map_err(|e| Error::TransferFunction(e.to_string()))?;
        }
        Ok(())
    }

    fn sorted(&self) -> (Vec<[f64; 2]>, Vec<[f64; 4]>) {
        let mut o = self.opacity.clone();
        o.sort_by(|a, b| a[0].total_cmp(&b[0]));
        let mut c = self.color.clone();
        c.sort_by(|a, b| a[0].total_cmp(&b[0]));
        if c.is_empty() {
            c.push([0.0, 1.0, 1.0, 1.0]);
        }
        (o, c)
    }

    /// Opacity and colour at a data value (before opacity correction).
    pub fn eval(&self, x: f64) -> [f64; 4] {
        let (o, c) = self.sorted();
        let a = interp(&o, x, |p| [p[1]])[0];
        let rgb = interp(&c, x, |p| [p[1], p[2], p[3]]);
        [rgb[0], rgb[1], rgb[2], a]
    }

    /// Moves every x into the volume's data units.
    fn to_data_units(
        &self,
        vol_range: (f64, f64),
        hu_offset: f64,
    ) -> (Vec<[f64; 2]>, Vec<[f64; 4]>) {
        let (mut o, mut c) = self.sorted();
        let map = |x: f64| match self.units {
            Units::Data => x,
            Units::Hu => x + hu_offset,
            Units::Relative => vol_range.0 + x * (vol_range.1 - vol_range.0),
        };
        o.iter_mut().for_each(|p| p[0] = map(p[0]));
        c.iter_mut().for_each(|p| p[0] = map(p[0]));
        (o, c)
    }
}

fn interp<const N: usize, P>(pts: &[P], x: f64, val: impl Fn(&P) -> [f64; N]) -> [f64; N]
where
    P: std::ops::Index<usize, Output = f64>,
{
    let i = pts.partition_point(|p| p[0] <= x);
    if i == 0 {
        return val(&pts[0]);
    }
    if i == pts.len() {
        return val(&pts[pts.len() - 1]);
    }
    let (a, b) = (&pts[i - 1], &pts[i]);
    let w = if b[0] > a[0] {
        (x - a[0]) / (b[0] - a[0])
    } else {
        1.0
    };
    let (va, vb) = (val(a), val(b));
    std::array::from_fn(|k| va[k] + (vb[k] - va[k]) * w)
}

/// A transfer function rasterised over a volume's integer domain: premultiplied RGBA with
/// opacity corrected for the sampling step.
#[derive(Clone, Debug, PartialEq)]
pub struct Lut {
    pub domain: Domain,
    /// Indexed by `value - domain.min`.
    pub entries: Vec<[f32; 4]>,
}

/// What a rasterisation needs to know about the volume.
#[derive(Clone, Copy, Debug)]
pub struct LutContext {
    pub domain: Domain,
    pub value_range: (f64, f64),
    pub hu_offset: f64,
    /// Sampling step over the reference step (one voxel of the smallest spacing).
    pub step_ratio: f32,
}

impl LutContext {
    pub fn new(vol: &Volume, step_ratio: f32) -> Self {
        LutContext {
            domain: vol.domain(),
            value_range: vol.value_range(),
            hu_offset: vol.hu_offset(),
            step_ratio,
        }
    }
}

impl Lut {
    pub fn new(tf: &TransferFunction, ctx: &LutContext) -> Self {
        let (o, c) = tf.to_data_units(ctx.value_range, ctx.hu_offset);
        let d = ctx.domain;
        let exp = ctx.step_ratio as f64;
        let entries = (d.min..=d.max)
            .map(|q| {
                let x = d.to_data(q as f64);
                let a = interp(&o, x, |p| [p[1]])[0].clamp(0.0, 1.0);
                let rgb = interp(&c, x, |p| [p[1], p[2], p[3]]);
                let a = if exp == 1.0 {
                    a
                } else {
                    1.0 - (1.0 - a).powf(exp)
                };
                [
                    (rgb[0] * a) as f32,
                    (rgb[1] * a) as f32,
                    (rgb[2] * a) as f32,
                    a as f32,
                ]
            })
            .collect();
        Lut { domain: d, entries }
    }

    #[inline(always)]
    pub fn get(&self, q: i32) -> [f32; 4] {
        self.entries[(q - self.domain.min) as usize]
    }

    /// The smallest value range `lo..=hi` (domain units) outside which `self` and `other` agree.
    pub fn changed_range(&self, other: &Lut) -> Option<(i32, i32)> {
        if self.domain != other.domain {
            return Some((self.domain.min, self.domain.max));
        }
        let first = self
            .entries
            .iter()
            .zip(&other.entries)
            .position(|(a, b)| a != b)?;
        let last = self
            .entries
            .iter()
            .zip(&other.entries)
            .rposition(|(a, b)| a != b)?;
        Some((
            self.domain.min + first as i32,
            self.domain.min + last as i32,
        ))
    }

    /// Prefix counts of non-transparent entries: a value interval is empty in O(1).
    pub fn visible_prefix(&self) -> Vec<u32> {
        let mut acc = 0u32;
        let mut v = Vec::with_capacity(self.entries.len() + 1);
        v.push(0);
        for e in &self.entries {
            acc += (e[3] > 0.0) as u32;
            v.push(acc);
        }
        v
    }
}

/// Names of the built-in presets.
pub const PRESETS: &[&str] = &[
    "grey",
    "ct-bone",
    "ct-skin-bone",
    "ct-soft",
    "mr-default",
    "neghip",
    "bonsai",
    "shepp-logan",
];

/// The preset a mistyped name was likely meant for: the same but for case and `_` or ` `
/// for `-`, or within two edits of it.
fn nearest_preset(name: &str) -> Option<&'static str> {
    let norm = name.to_ascii_lowercase().replace(['_', ' '], "-");
    let edits = |a: &str, b: &str| {
        let b: Vec<char> = b.chars().collect();
        let mut row: Vec<usize> = (0..=b.len()).collect();
        for (i, ca) in a.chars().enumerate() {
            let mut prev = row[0];
            row[0] = i + 1;
            for j in 0..b.len() {
                let cur = row[j + 1];
                row[j + 1] = (prev + usize::from(ca != b[j]))
                    .min(row[j] + 1)
                    .min(cur + 1);
                prev = cur;
            }
        }
        row[b.len()]
    };
    if norm.len() > 40 {
        return None;
    }
    PRESETS
        .iter()
        .map(|p| (edits(&norm, p), *p))
        .filter(|&(d, _)| d <= 2)
        .min()
        .map(|(_, p)| p)
}

/// The TF a volume starts with when none is given, in `runcast render` and `runcast view`
/// alike: the preset made for it where its source is named after one (neghip, bonsai, the
/// Shepp-Logan phantom) and its values are 8-bit ones as the preset's are, skin and bone on
/// a volume in HU, the MR preset on an MR (marked so by its file, or named T1, T2, FLAIR, PD
/// or MR(I)), skin and bone on other CT-like data ([`Volume::looks_like_ct`]), and otherwise
/// a grey ramp over the values above the background (see [`background_ramp`]).
pub fn default_for(vol: &Volume, source: &str) -> TransferFunction {
    let file = std::path::Path::new(source)
        .file_name()
        .map_or(String::new(), |s| s.to_string_lossy().to_ascii_lowercase());
    let words: Vec<&str> = file
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect();
    let mr_named = words.iter().any(|w| {
        matches!(
            *w,
            "t1" | "t1w" | "t2" | "t2w" | "flair" | "pd" | "pdw" | "mr" | "mri"
        )
    });
    let (lo, hi) = vol.value_range();
    let eight_bit = lo >= 0.0 && (64.0..=255.0).contains(&hi);
    let name = if let Some(p) = ["neghip", "bonsai", "shepp-logan"]
        .into_iter()
        .find(|p| eight_bit && file.contains(p))
    {
        p
    } else if vol.hounsfield {
        "ct-skin-bone"
    } else if vol.is_mr() || mr_named {
        "mr-default"
    } else if vol.looks_like_ct() {
        "ct-skin-bone"
    } else {
        return background_ramp(vol).unwrap_or_else(|| preset("grey").expect("a preset"));
    };
    preset(name).expect("a preset")
}

/// A grey ramp from just above the volume's background to its brightest thousandth: where
/// the most common values are in the lowest quarter (air around a scan), the ramp starts
/// where their counts fall below a fiftieth of the peak's, so the background's noise does not
/// fog the image as a ramp over the whole range does. None where the data has no such
/// background.
pub fn background_ramp(vol: &Volume) -> Option<TransferFunction> {
    let h = vol.histogram(256);
    let c = &h.counts;
    let n = c.len();
    let total: u64 = c.iter().sum();
    let (peak, &top) = c
        .iter()
        .enumerate()
        .max_by_key(|&(i, &k)| (k, std::cmp::Reverse(i)))?;
    let (lo, hi) = vol.value_range();
    if n < 8 || total == 0 || peak > n / 4 || lo >= hi {
        return None;
    }
    let lo = (peak + 1..n).find(|&i| c[i] < top / 50)?;
    let mut above = 0;
    let hi = (0..n)
        .rev()
        .find(|&i| {
            above += c[i];
            above > total / 1000
        })
        .unwrap_or(n - 1)
        .max(lo + 2);
    if hi >= n {
        return None;
    }
    let x = |b: usize| h.data_min + b as f64 * (h.data_max - h.data_min) / n as f64;
    let (a, b) = (x(lo), x(hi + 1));
    Some(TransferFunction {
        name: "grey-ramp".into(),
        units: Units::Data,
        opacity: vec![[a, 0.0], [b, 0.6]],
        color: vec![[a, 0.2, 0.2, 0.2], [b, 1.0, 1.0, 1.0]],
        shading: None,
    })
}

/// A built-in transfer function by name.
pub fn preset(name: &str) -> Result<TransferFunction> {
    let tf = |units, opacity: &[[f64; 2]], color: &[[f64; 4]], shading: Option<Lighting>| {
        TransferFunction {
            name: name.to_string(),
            units,
            opacity: opacity.to_vec(),
            color: color.to_vec(),
            shading,
        }
    };
    Ok(match name {
        "grey" => tf(
            Units::Relative,
            &[[0.0, 0.0], [1.0, 0.6]],
            &[[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]],
            None,
        ),
        "ct-bone" => tf(
            Units::Hu,
            &[
                [-1024.0, 0.0],
                [150.0, 0.0],
                [350.0, 0.35],
                [800.0, 0.9],
                [3071.0, 0.95],
            ],
            &[
                [-1024.0, 0.3, 0.1, 0.1],
                [150.0, 0.73, 0.25, 0.3],
                [350.0, 0.9, 0.82, 0.56],
                [1500.0, 1.0, 1.0, 0.95],
            ],
            Some(Lighting {
                ambient: 0.2,
                diffuse: 0.8,
                specular: 0.3,
                shininess: 20.0,
                light: None,
            }),
        ),
        "ct-skin-bone" => tf(
            Units::Hu,
            &[
                [-1024.0, 0.0],
                [-600.0, 0.0],
                [-450.0, 0.12],
                [-150.0, 0.12],
                [0.0, 0.0],
                [200.0, 0.0],
                [400.0, 0.8],
                [3071.0, 0.9],
            ],
            &[
                [-1024.0, 0.0, 0.0, 0.0],
                [-600.0, 0.85, 0.55, 0.42],
                [-150.0, 0.95, 0.7, 0.58],
                [200.0, 0.95, 0.9, 0.8],
                [3071.0, 1.0, 1.0, 1.0],
            ],
            Some(Lighting {
                ambient: 0.2,
                diffuse: 0.8,
                specular: 0.2,
                shininess: 16.0,
                light: None,
            }),
        ),
        "ct-soft" => tf(
            Units::Hu,
            &[
                [-1024.0, 0.0],
                [-200.0, 0.0],
                [0.0, 0.03],
                [100.0, 0.05],
                [300.0, 0.3],
                [3071.0, 0.5],
            ],
            &[
                [-200.0, 0.6, 0.3, 0.2],
                [40.0, 0.9, 0.55, 0.45],
                [300.0, 1.0, 0.95, 0.85],
            ],
            None,
        ),
        "mr-default" => tf(
            Units::Relative,
            &[[0.0, 0.0], [0.12, 0.0], [0.3, 0.08], [0.6, 0.3], [1.0, 0.6]],
            &[
                [0.0, 0.0, 0.0, 0.0],
                [0.2, 0.55, 0.35, 0.3],
                [0.5, 0.9, 0.75, 0.65],
                [1.0, 1.0, 1.0, 1.0],
            ],
            None,
        ),
        "neghip" => tf(
            Units::Data,
            &[
                [0.0, 0.0],
                [20.0, 0.0],
                [40.0, 0.05],
                [90.0, 0.1],
                [140.0, 0.6],
                [255.0, 0.9],
            ],
            &[
                [0.0, 0.1, 0.2, 0.9],
                [60.0, 0.2, 0.8, 0.4],
                [140.0, 1.0, 0.8, 0.1],
                [255.0, 1.0, 0.2, 0.1],
            ],
            None,
        ),
        "bonsai" => tf(
            Units::Data,
            &[
                [0.0, 0.0],
                [45.0, 0.0],
                [55.0, 0.1],
                [90.0, 0.2],
                [110.0, 0.8],
                [255.0, 0.9],
            ],
            &[
                [30.0, 0.2, 0.6, 0.15],
                [70.0, 0.35, 0.8, 0.2],
                [110.0, 0.55, 0.35, 0.15],
                [255.0, 0.9, 0.8, 0.6],
            ],
            None,
        ),
        // For `phantom:shepp-logan`: the brain faint blue with its ventricles dark, the
        // small ellipsoids (0.3: 76 or 77) orange, the skull (1.0) a thin shell. The skull's
        // edges ramp through the orange values too, in a voxel: the orange band is kept as
        // narrow as the ellipsoids' values, so that few edge samples land in it (rings).
        "shepp-logan" => tf(
            Units::Data,
            &[
                [0.0, 0.0],
                [20.0, 0.0],
                [51.0, 0.004],
                [60.0, 0.004],
                [68.0, 0.0],
                [74.0, 0.0],
                [76.0, 0.4],
                [77.0, 0.4],
                [79.0, 0.0],
                [200.0, 0.0],
                [255.0, 0.03],
            ],
            &[
                [0.0, 0.15, 0.25, 0.5],
                [51.0, 0.4, 0.55, 0.85],
                [64.0, 0.55, 0.65, 0.9],
                [76.0, 1.0, 0.55, 0.15],
                [86.0, 1.0, 0.8, 0.4],
                [200.0, 0.9, 0.9, 0.85],
                [255.0, 1.0, 1.0, 1.0],
            ],
            None,
        ),
        other => {
            return Err(Error::TransferFunction(format!(
                "unknown preset '{other}' (presets: {})",
                PRESETS.join(", ")
            )));
        }
    })
}

/// As [`load`], for `vol`: also `grey-ramp`, the ramp [`default_for`] makes from the volume
/// (`grey` where it has no background to start the ramp above).
pub fn load_for(name_or_path: &str, vol: &Volume) -> Result<TransferFunction> {
    if name_or_path == "grey-ramp" {
        return Ok(background_ramp(vol).unwrap_or_else(|| preset("grey").expect("a preset")));
    }
    load(name_or_path)
}

/// A preset name, a path to a JSON file, or the JSON itself (text starting with `{`).
pub fn load(name_or_path: &str) -> Result<TransferFunction> {
    if PRESETS.contains(&name_or_path) {
        return preset(name_or_path);
    }
    if name_or_path.trim_start().starts_with('{') {
        return TransferFunction::from_json(name_or_path).map_err(|e| match e {
            Error::TransferFunction(m) => Error::TransferFunction(format!("the TF given: {m}")),
            e => Error::TransferFunction(format!("the TF given: {e}")),
        });
    }
    let path = std::path::Path::new(name_or_path);
    std::fs::metadata(path).map_err(|e| {
        let near = nearest_preset(name_or_path)
            .map(|p| format!(" (did you mean the preset {p}?)"))
            .unwrap_or_default();
        Error::TransferFunction(format!(
            "'{name_or_path}' is neither a preset ({}) nor a readable file: {e}{near}",
            PRESETS.join(", ")
        ))
    })?;
    let s = crate::io::read_text(path, MAX_TF_BYTES)
        .map_err(|e| Error::TransferFunction(e.to_string()))?;
    TransferFunction::from_json(&s).map_err(|e| match e {
        Error::TransferFunction(m) => Error::TransferFunction(format!("{name_or_path}: {m}")),
        e => Error::TransferFunction(format!("{name_or_path}: {e}")),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_ramp_is_asked_for_by_the_name_info_gives_it() {
        let mut v = vec![0u8; 4096];
        for (i, x) in v.iter_mut().enumerate().skip(3000) {
            *x = (i % 200) as u8 + 40;
        }
        let vol = Volume::new([16, 16, 16], [1.0; 3], crate::volume::Scalars::U8(v)).unwrap();
        let ramp = load_for("grey-ramp", &vol).unwrap();
        assert_eq!(ramp.name, default_for(&vol, "scan.raw").name);
        assert_eq!(ramp.name, "grey-ramp");
        assert_eq!(load_for("grey", &vol).unwrap().name, "grey");
        assert!(load("grey-ramp").is_err(), "a ramp needs its volume");
    }

    #[test]
    fn a_volume_starts_with_the_preset_that_suits_it() {
        let u8s = |n| Volume::new([2, 1, 1], [1.0; 3], crate::volume::Scalars::U8(n)).unwrap();
        let ct = Volume::new(
            [2, 1, 1],
            [1.0; 3],
            crate::volume::Scalars::U16(vec![0, 3000]),
        )
        .unwrap();
        let name = |v: &Volume, f: &str| default_for(v, f).name;
        assert_eq!(
            name(&u8s(vec![0, 200]), "data/neghip_64x64x64_uint8.raw"),
            "neghip"
        );
        assert_eq!(name(&u8s(vec![0, 200]), "Bonsai.nrrd"), "bonsai");
        assert_eq!(
            name(&u8s(vec![0, 255]), "phantom:shepp-logan"),
            "shepp-logan"
        );
        assert_eq!(
            name(&u8s(vec![0, 9]), "data/colin27_t1.nii.gz"),
            "mr-default"
        );
        // Two values are no background to ramp over: the plain grey ramp.
        assert_eq!(name(&u8s(vec![0, 9]), "scan.raw"), "grey");
        assert_eq!(name(&ct, "cthead.nhdr"), "ct-skin-bone");
        let mr = u8s(vec![0, 9]).with_metadata("modality", "MR");
        assert_eq!(name(&mr, "series"), "mr-default");
        // Wide unsigned values make a CT, unless the file says MR.
        let mr = ct.clone().with_metadata("modality", "MET_MOD_MR");
        assert_eq!(name(&mr, "t1.mha"), "mr-default");
        assert!(!mr.looks_like_ct());
        // Real-world values (NIfTI) with no air far below zero: not a CT, and no offset.
        let mut nifti = ct.clone();
        nifti.real_world = true;
        assert!(!nifti.looks_like_ct());
        assert_eq!(nifti.hu_offset(), 0.0);
        let mut hu = Volume::new(
            [2, 1, 1],
            [1.0; 3],
            crate::volume::Scalars::I16(vec![-1000, 2000]),
        )
        .unwrap();
        hu.real_world = true;
        assert!(hu.looks_like_ct());
        // Most voxels dark, some bright: the ramp starts above the background.
        let mut v = vec![3u8; 900];
        v.extend((0..100).map(|i| 100 + i as u8));
        let scan = Volume::new([1000, 1, 1], [1.0; 3], crate::volume::Scalars::U8(v)).unwrap();
        let tf = default_for(&scan, "scan.raw");
        assert_eq!(tf.name, "grey-ramp");
        // A named preset's values are 8-bit: a float phantom in 0..1 is not drawn with it.
        let f = Volume::new(
            [2, 1, 1],
            [1.0; 3],
            crate::volume::Scalars::F32(vec![0.0, 1.0]),
        );
        assert_eq!(name(&f.unwrap(), "shepp-logan_2x1x1_float32.raw"), "grey");
        // An MR named so wins over the CT-like look of its 16-bit values.
        assert_eq!(name(&ct, "brain_t1_256x256x113_uint16.raw"), "mr-default");
        // Float data without values far below zero is no CT (a simulation's).
        let sim = Volume::new(
            [2, 1, 1],
            [1.0; 3],
            crate::volume::Scalars::F32(vec![0.0, 1e6]),
        );
        assert!(!sim.unwrap().looks_like_ct());
        // A flat volume has no background to ramp over.
        let flat = Volume::new(
            [2, 1, 1],
            [1.0; 3],
            crate::volume::Scalars::F32(vec![7.0, 7.0]),
        );
        assert!(background_ramp(&flat.unwrap()).is_none());
        assert!(
            tf.opacity[0][0] > 3.0 && tf.opacity[0][0] <= 100.0,
            "{:?}",
            tf.opacity
        );
        assert!(tf.opacity[1][0] > 190.0, "{:?}", tf.opacity);
    }

    fn ctx(min: i32, max: i32, ratio: f32) -> LutContext {
        LutContext {
            domain: Domain::identity(min, max),
            value_range: (min as f64, max as f64),
            hu_offset: 0.0,
            step_ratio: ratio,
        }
    }

    #[test]
    fn rasterises_piecewise_linear() {
        let tf = TransferFunction {
            name: String::new(),
            units: Units::Data,
            opacity: vec![[10.0, 0.0], [20.0, 1.0]],
            color: vec![[0.0, 1.0, 0.0, 0.0]],
            shading: None,
        };
        let lut = Lut::new(&tf, &ctx(0, 30, 1.0));
        assert_eq!(lut.get(5), [0.0; 4]);
        assert_eq!(lut.get(15), [0.5, 0.0, 0.0, 0.5]);
        assert_eq!(lut.get(25), [1.0, 0.0, 0.0, 1.0]);
        // Half the step: 1 - (1 - 0.5)^0.5
        let half = Lut::new(&tf, &ctx(0, 30, 0.5));
        assert!((half.get(15)[3] - (1.0 - 0.5f32.sqrt())).abs() < 1e-6);
        let mut tf2 = tf.clone();
        tf2.opacity[1] = [22.0, 1.0];
        let lut2 = Lut::new(&tf2, &ctx(0, 30, 1.0));
        assert_eq!(lut.changed_range(&lut2), Some((11, 21)));
        assert_eq!(lut.changed_range(&lut), None);
    }

    #[test]
    fn tfs_load_from_json_text_and_mistyped_presets_are_named() {
        let tf = load(r#" {"opacity": [[0, 0], [1, 1]], "units": "relative"}"#).unwrap();
        assert_eq!(tf.units, Units::Relative);
        let e = load(r#"{"opacity": 3}"#).unwrap_err().to_string();
        assert!(e.contains("the TF given"), "{e}");
        for typo in ["ct_bone", "CT-Bone", "ct-bnoe", "bonzai"] {
            let e = load(typo).unwrap_err().to_string();
            assert!(e.contains("did you mean the preset"), "{typo}: {e}");
        }
        assert_eq!(nearest_preset("ct_skin_bone"), Some("ct-skin-bone"));
        let e = load("no-such-tf-file.json").unwrap_err().to_string();
        assert!(!e.contains("did you mean"), "{e}");
    }

    #[test]
    fn json_and_presets() {
        for p in PRESETS {
            let tf = preset(p).unwrap();
            tf.validate().unwrap();
            assert_eq!(TransferFunction::from_json(&tf.to_json()).unwrap(), tf);
        }
        assert!(TransferFunction::from_json(r#"{"opacity": []}"#).is_err());
        assert!(TransferFunction::from_json(r#"{"opacity": [[0, 2]]}"#).is_err());
        assert!(TransferFunction::from_json(r#"{"opacity": [[0, 1]], "colour": []}"#).is_err());
        assert!(
            TransferFunction::from_json(r#"{"opacity": [[0, 1]], "color": [[0, 1, 1, 7]]}"#)
                .is_err()
        );
        assert!(TransferFunction::from_json("[").is_err());
        assert!(preset("nope").is_err());
        // Units are named; a name may be null.
        for (u, want) in [
            ("data", Units::Data),
            ("hu", Units::Hu),
            ("relative", Units::Relative),
        ] {
            let t =
                TransferFunction::from_json(&format!(r#"{{"units": "{u}", "opacity": [[0, 1]]}}"#));
            assert_eq!(t.unwrap().units, want);
        }
        // Units read in any case, as HU is written.
        let t = TransferFunction::from_json(r#"{"units": "HU", "opacity": [[0, 1]]}"#);
        assert_eq!(t.unwrap().units, Units::Hu);
        for bad in ["5", "null", "\"hounsfield\"", "[]"] {
            let e =
                TransferFunction::from_json(&format!(r#"{{"units": {bad}, "opacity": [[0, 1]]}}"#))
                    .unwrap_err()
                    .to_string();
            assert!(
                e.contains(r#"units are "data", "hu" or "relative""#),
                "{bad}: {e}"
            );
        }
        let t = TransferFunction::from_json(r#"{"name": null, "opacity": [[0, 1]]}"#).unwrap();
        assert_eq!(t.name, "");
    }

    #[test]
    fn hu_presets_shift_on_ct_numbers() {
        let tf = preset("ct-bone").unwrap();
        let mut c = ctx(0, 3000, 1.0);
        c.hu_offset = 1024.0;
        let lut = Lut::new(&tf, &c);
        assert_eq!(lut.get(1024 + 100)[3], 0.0);
        assert!(lut.get(1024 + 800)[3] > 0.8);
    }
}
