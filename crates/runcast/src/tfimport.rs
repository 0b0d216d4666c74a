//! Imports transfer functions written by other tools: 3D Slicer `presets.xml` volume properties
//! and ParaView colour-map JSON.
//!
//! Both parsers take untrusted text (a user's upload in the browser editor): they bound the input
//! size and the number of results, check every count and range, and return an error instead of
//! panicking.

use crate::error::{Error, Result};
use crate::shading::Lighting;
use crate::transfer::{MAX_POINTS, TransferFunction, Units};
use quick_xml::events::Event;

/// Largest input either importer reads.
pub const MAX_INPUT: usize = 16 << 20;
/// Most transfer functions one file may hold.
pub const MAX_PRESETS: usize = 1024;

fn err(m: impl Into<String>) -> Error {
    Error::TransferFunction(m.into())
}

/// Parses every `VolumeProperty` element of a 3D Slicer `presets.xml` (or an MRML scene).
///
/// `scalarOpacity` and `colorTransfer` are lists whose first number is the count of numbers that
/// follow: `x a` pairs and `x r g b` quadruples. Slicer applies them to the volume's values, which
/// for CT are Hounsfield units, so presets named `CT…` get [`Units::Hu`] and others
/// [`Units::Data`]. `ambient`, `diffuse`, `specular` and `specularPower` become the suggested
/// [`Lighting`] unless `shade="0"`.
pub fn from_slicer_presets(xml: &str) -> Result<Vec<TransferFunction>> {
    if xml.len() > MAX_INPUT {
        return Err(err("Slicer presets: input is larger than 16 MiB"));
    }
    let mut reader = quick_xml::Reader::from_str(xml);
    let mut out = Vec::new();
    loop {
        let ev = reader
            .read_event()
            .map_err(|e| err(format!("Slicer presets: XML error: {e}")))?;
        match ev {
            Event::Start(e) | Event::Empty(e) if e.local_name().as_ref() == "VolumeProperty" => {
                if out.len() >= MAX_PRESETS {
                    return Err(err(format!(
                        "Slicer presets: more than {MAX_PRESETS} entries"
                    )));
                }
                let mut attrs = Vec::new();
                for a in e.attributes() {
                    let a = a.map_err(|e| err(format!("Slicer presets: bad attribute: {e}")))?;
                    let v = a
                        .normalized_value(quick_xml::XmlVersion::Implicit1_0)
                        .map_err(|e| err(format!("Slicer presets: bad attribute value: {e}")))?;
                    attrs.push((a.key.local_name().as_ref().to_string(), v.into_owned()));
                }
                let n = out.len() + 1;
                let tf = slicer_property(&attrs).map_err(|e| match e {
                    Error::TransferFunction(m) => err(format!("Slicer preset #{n}: {m}")),
                    other => other,
                })?;
                out.push(tf);
            }
            Event::Eof => break,
            _ => {}
        }
    }
    if out.is_empty() {
        return Err(err("Slicer presets: no VolumeProperty element found"));
    }
    Ok(out)
}

fn slicer_property(attrs: &[(String, String)]) -> Result<TransferFunction> {
    let get = |k: &str| attrs.iter().find(|(n, _)| n == k).map(|(_, v)| v.as_str());
    let name = get("name").unwrap_or("slicer").trim().to_string();
    let opacity_list = counted_list(
        get("scalarOpacity").ok_or_else(|| err("missing scalarOpacity"))?,
        2,
        "scalarOpacity",
    )?;
    let color_list = match get("colorTransfer") {
        Some(s) => counted_list(s, 4, "colorTransfer")?,
        None => Vec::new(),
    };
    let opacity: Vec<[f64; 2]> = opacity_list.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
    let color: Vec<[f64; 4]> = color_list
        .chunks_exact(4)
        .map(|c| [c[0], c[1], c[2], c[3]])
        .collect();
    let coef = |k: &str, default: f32| -> Result<f32> {
        match get(k) {
            None => Ok(default),
            Some(s) => s
                .trim()
                .parse::<f32>()
                .map_err(|_| err(format!("{k}='{s}' is not a number"))),
        }
    };
    let shade = get("shade").map(|s| s.trim() != "0").unwrap_or(true);
    let d = Lighting::default();
    let shading = if shade {
        Some(Lighting {
            ambient: coef("ambient", d.ambient)?,
            diffuse: coef("diffuse", d.diffuse)?,
            specular: coef("specular", d.specular)?,
            shininess: coef("specularPower", d.shininess)?,
            light: None,
        })
    } else {
        None
    };
    let units = if name.to_ascii_uppercase().starts_with("CT") {
        Units::Hu
    } else {
        Units::Data
    };
    let tf = TransferFunction {
        name,
        units,
        opacity,
        color,
        shading,
    };
    tf.validate()?;
    Ok(tf)
}

/// A whitespace-separated list of numbers whose first is the count of the rest, which must be a
/// multiple of `group`.
fn counted_list(s: &str, group: usize, what: &str) -> Result<Vec<f64>> {
    let mut it = s.split_ascii_whitespace();
    let count = it.next().ok_or_else(|| err(format!("{what} is empty")))?;
    let count: usize = count
        .parse::<f64>()
        .ok()
        .filter(|c| c.fract() == 0.0 && *c >= 0.0 && *c <= (MAX_POINTS * group) as f64)
        .map(|c| c as usize)
        .ok_or_else(|| {
            err(format!(
                "{what}: count '{count}' must be a whole number up to {}",
                MAX_POINTS * group
            ))
        })?;
    if count == 0 || !count.is_multiple_of(group) {
        return Err(err(format!(
            "{what}: count {count} is not a positive multiple of {group}"
        )));
    }
    let mut v = Vec::with_capacity(count);
    for tok in it {
        if v.len() == count {
            return Err(err(format!("{what}: more numbers than its count {count}")));
        }
        let x: f64 = tok
            .parse()
            .map_err(|_| err(format!("{what}: '{tok}' is not a number")))?;
        if !x.is_finite() {
            return Err(err(format!("{what}: '{tok}' is not finite")));
        }
        v.push(x);
    }
    if v.len() != count {
        return Err(err(format!(
            "{what}: count says {count} numbers but {} follow",
            v.len()
        )));
    }
    Ok(v)
}

/// Parses a ParaView colour-map JSON file: an array of presets (or one preset object) with
/// `Name`, `RGBPoints` (`x r g b` …) and optionally `Points` (`x opacity midpoint sharpness` …).
///
/// ParaView's own presets span -1..1 or 0..1 and are rescaled to the data range when applied:
/// points that all lie within -1..1 are mapped to [`Units::Relative`] over the range they span.
/// Points beyond it are a TF made for some data (exported from ParaView's colour map editor,
/// say, in a CT's HU) and are kept as they are, in [`Units::Data`]. Without `Points` the
/// opacity is ParaView's
/// default linear ramp. Entries without `RGBPoints` (indexed or annotation-only maps) are skipped;
/// a file with none is an error.
pub fn from_paraview_json(s: &str) -> Result<Vec<TransferFunction>> {
    if s.len() > MAX_INPUT {
        return Err(err("ParaView colour map: input is larger than 16 MiB"));
    }
    let v: serde_json::Value =
        serde_json::from_str(s).map_err(|e| err(format!("ParaView colour map: {e}")))?;
    let entries: Vec<&serde_json::Value> = match &v {
        serde_json::Value::Array(a) => a.iter().collect(),
        o @ serde_json::Value::Object(_) => vec![o],
        _ => {
            return Err(err(
                "ParaView colour map: expected an array of presets or one preset object",
            ));
        }
    };
    if entries.len() > MAX_PRESETS {
        return Err(err(format!(
            "ParaView colour map: more than {MAX_PRESETS} presets"
        )));
    }
    let mut out = Vec::new();
    for (i, e) in entries.iter().enumerate() {
        let Some(obj) = e.as_object() else {
            return Err(err(format!(
                "ParaView colour map #{}: not an object",
                i + 1
            )));
        };
        if !obj.contains_key("RGBPoints") {
            continue;
        }
        let name = obj
            .get("Name")
            .and_then(|n| n.as_str())
            .unwrap_or("paraview")
            .to_string();
        let tf = paraview_entry(obj, name.clone()).map_err(|e| match e {
            Error::TransferFunction(m) => err(format!("ParaView colour map '{name}': {m}")),
            other => other,
        })?;
        out.push(tf);
    }
    if out.is_empty() {
        return Err(err("ParaView colour map: no entry with RGBPoints"));
    }
    Ok(out)
}

fn paraview_entry(
    obj: &serde_json::Map<String, serde_json::Value>,
    name: String,
) -> Result<TransferFunction> {
    let rgb = number_list(obj.get("RGBPoints"), 4, "RGBPoints")?;
    let pts = match obj.get("Points") {
        None | Some(serde_json::Value::Null) => None,
        p => Some(number_list(p, 4, "Points")?),
    };
    let xs = rgb
        .iter()
        .step_by(4)
        .chain(pts.iter().flat_map(|p| p.iter().step_by(4)));
    let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
        (lo.min(x), hi.max(x))
    });
    // A normalised preset, rescaled as ParaView applies it; else data values, kept.
    // (A single point has no span to keep: rescaled too.)
    let normalised = (lo >= -1.0 && hi <= 1.0) || hi <= lo;
    let rel = |x: f64| {
        if !normalised {
            x
        } else if hi > lo {
            (x - lo) / (hi - lo)
        } else {
            0.0
        }
    };
    let color = rgb
        .chunks_exact(4)
        .map(|c| [rel(c[0]), c[1], c[2], c[3]])
        .collect();
    let opacity = match pts {
        Some(p) => p.chunks_exact(4).map(|c| [rel(c[0]), c[1]]).collect(),
        None if normalised => vec![[0.0, 0.0], [1.0, 1.0]],
        None => vec![[lo, 0.0], [hi, 1.0]],
    };
    let tf = TransferFunction {
        name,
        units: if normalised {
            Units::Relative
        } else {
            Units::Data
        },
        opacity,
        color,
        shading: None,
    };
    tf.validate()?;
    Ok(tf)
}

fn number_list(v: Option<&serde_json::Value>, group: usize, what: &str) -> Result<Vec<f64>> {
    let a = v
        .and_then(|v| v.as_array())
        .ok_or_else(|| err(format!("{what} must be an array of numbers")))?;
    if a.is_empty() || a.len() % group != 0 {
        return Err(err(format!(
            "{what} has {} numbers, not a positive multiple of {group}",
            a.len()
        )));
    }
    if a.len() > MAX_POINTS * group {
        return Err(err(format!("{what}: at most {MAX_POINTS} points")));
    }
    a.iter()
        .map(|x| {
            x.as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| err(format!("{what}: {x} is not a finite number")))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const SLICER: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<VolumeProperties>
  <VolumeProperty name="CT-AAA" interpolation="1" shade="1" ambient="0.1" diffuse="0.9" specular="0.2"
    specularPower="10" scalarOpacity="12 -3024 0 143.556 0 166.222 0.686275 214.389 0.696078 419.736 0.833333 3071 0.803922"
    gradientOpacity="4 0 1 255 1"
    colorTransfer="8 -3024 0 0 0 3071 1 1 1" effectiveRange="143.556 419.736"/>
  <VolumeProperty name="MR-Default" shade="0" scalarOpacity="4 0 0 20 1" colorTransfer="4 0 0.5 0.5 0.5"/>
</VolumeProperties>"#;

    #[test]
    fn slicer_presets() {
        let tfs = from_slicer_presets(SLICER).unwrap();
        assert_eq!(tfs.len(), 2);
        let t = &tfs[0];
        assert_eq!(t.name, "CT-AAA");
        assert_eq!(t.units, Units::Hu);
        assert_eq!(t.opacity.len(), 6);
        assert_eq!(t.opacity[2], [166.222, 0.686275]);
        assert_eq!(
            t.color,
            vec![[-3024.0, 0.0, 0.0, 0.0], [3071.0, 1.0, 1.0, 1.0]]
        );
        let l = t.shading.as_ref().unwrap();
        assert_eq!(
            (l.ambient, l.diffuse, l.specular, l.shininess),
            (0.1, 0.9, 0.2, 10.0)
        );
        assert_eq!(tfs[1].units, Units::Data);
        assert!(tfs[1].shading.is_none());
        assert_eq!(tfs[1].color, vec![[0.0, 0.5, 0.5, 0.5]]);
    }

    #[test]
    fn slicer_rejects_malformed() {
        let one = |attrs: &str| {
            from_slicer_presets(&format!(
                "<VolumeProperties><VolumeProperty {attrs}/></VolumeProperties>"
            ))
        };
        assert!(
            one(r#"name="a" scalarOpacity="4 0 0 1""#).is_err(),
            "count larger than list"
        );
        assert!(
            one(r#"name="a" scalarOpacity="2 0 0 1 1""#).is_err(),
            "count smaller than list"
        );
        assert!(
            one(r#"name="a" scalarOpacity="3 0 0 1""#).is_err(),
            "odd count"
        );
        assert!(
            one(r#"name="a" scalarOpacity="2 0 2""#).is_err(),
            "opacity out of range"
        );
        assert!(one(r#"name="a" scalarOpacity="2 nan 0""#).is_err());
        assert!(one(r#"name="a" scalarOpacity="-2 0 0""#).is_err());
        assert!(one(r#"name="a" scalarOpacity="99999999999999999999 0 0""#).is_err());
        assert!(one(r#"name="a" scalarOpacity="2 0 0" colorTransfer="4 0 1 1""#).is_err());
        assert!(one(r#"name="a" scalarOpacity="2 0 0" ambient="x""#).is_err());
        assert!(one(r#"name="a""#).is_err(), "no opacity");
        assert!(from_slicer_presets("<VolumeProperties></VolumeProperties>").is_err());
        assert!(from_slicer_presets("<VolumeProperty name=\"a").is_err());
        assert!(from_slicer_presets("").is_err());
        assert!(from_slicer_presets("\u{0}\u{ffff}<<<>>>&&&").is_err());
        assert!(
            one(r#"name="a" scalarOpacity="2 0 0" scalarOpacity="2 0 0""#).is_err(),
            "duplicate attribute"
        );
    }

    #[test]
    fn paraview_json() {
        let s = r#"[{"ColorSpace":"Diverging","Name":"Cool to Warm","NanColor":[1,1,0],
            "RGBPoints":[-1,0.23,0.299,0.754, 1,0.706,0.016,0.15]},
            {"Name":"indexed","IndexedColors":[1,0,0]},
            {"Name":"with opacity","RGBPoints":[0,0,0,0, 100,1,1,1],"Points":[0,0,0.5,0, 50,0.2,0.5,0, 100,1,0.5,0]}]"#;
        let tfs = from_paraview_json(s).unwrap();
        assert_eq!(tfs.len(), 2);
        assert_eq!(tfs[0].name, "Cool to Warm");
        assert_eq!(tfs[0].units, Units::Relative);
        assert_eq!(tfs[0].color[0], [0.0, 0.23, 0.299, 0.754]);
        assert_eq!(tfs[0].color[1][0], 1.0);
        assert_eq!(tfs[0].opacity, vec![[0.0, 0.0], [1.0, 1.0]]);
        // Beyond -1..1: a TF of some data's values, kept as they are.
        assert_eq!(tfs[1].units, Units::Data);
        assert_eq!(tfs[1].opacity, vec![[0.0, 0.0], [50.0, 0.2], [100.0, 1.0]]);
        assert_eq!(tfs[1].color[1], [100.0, 1.0, 1.0, 1.0]);
        let hu = from_paraview_json(
            r#"{"Name":"bone","RGBPoints":[-1000,0,0,0, 2000,1,1,1],"Points":[200,0,0.5,0, 400,0.8,0.5,0]}"#,
        )
        .unwrap();
        assert_eq!(hu[0].units, Units::Data);
        assert_eq!(hu[0].opacity, vec![[200.0, 0.0], [400.0, 0.8]]);
        let ramp = from_paraview_json(r#"{"Name":"r","RGBPoints":[10,0,0,0, 30,1,1,1]}"#).unwrap();
        assert_eq!(ramp[0].opacity, vec![[10.0, 0.0], [30.0, 1.0]]);
        let single = from_paraview_json(r#"{"Name":"x","RGBPoints":[5,1,0,0]}"#).unwrap();
        assert_eq!(single[0].color, vec![[0.0, 1.0, 0.0, 0.0]]);
    }

    #[test]
    fn paraview_rejects_malformed() {
        for s in [
            "",
            "[",
            "3",
            "[3]",
            "[]",
            r#"[{"Name":"x"}]"#,
            r#"[{"RGBPoints":[0,1,1]}]"#,
            r#"[{"RGBPoints":[0,1,1,2]}]"#,
            r#"[{"RGBPoints":"0 1 1 1"}]"#,
            r#"[{"RGBPoints":[0,1,1,"a"]}]"#,
            r#"[{"RGBPoints":[0,1,1,1],"Points":[0,3,0.5,0]}]"#,
            r#"[{"RGBPoints":[0,1,1,1],"Points":[0,1]}]"#,
            r#"[{"RGBPoints":[1e999,1,1,1]}]"#,
        ] {
            assert!(from_paraview_json(s).is_err(), "{s}");
        }
        let huge = format!(
            "[{{\"RGBPoints\":[{}]}}]",
            vec!["0,0,0,0"; MAX_POINTS + 1].join(",")
        );
        assert!(from_paraview_json(&huge).is_err());
    }
}
