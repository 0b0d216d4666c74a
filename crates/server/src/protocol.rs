//! The WebSocket protocol: client messages (JSON text), their validation, and the binary frame
//! header. Everything here treats its input as hostile: unknown fields, NaN, huge sizes and too
//! many control points are errors, never panics.
//!
//! Client → server (each carries a `version`, one counter per page that every change increments):
//! - `{"type":"tf", "version":N, "tf":{...runcast TF JSON...}}`
//! - `{"type":"tf2", "version":N, "tf":{...}}`: TF B of the merge and intermix modes
//! - `{"type":"settings", "version":N, ...ViewSettings fields}`
//! - `{"type":"camera", "version":N, "camera":{...runcast Camera JSON...}, "interactive":bool}`
//!   (`interactive` while dragging: preview only; false on release: rebuild). The camera's
//!   width/height are ignored; the image size is a setting.
//! - `{"type":"import", "format":"slicer"|"paraview"|"runcast", "text":"..."}`
//! - `{"type":"ping", "id":N}`
//!
//! Server → client: text `hello`, `taken` (the worker has taken the changes up to `version`
//! and renders them), `progress`, `built`, `frame` (stats of the frame just sent),
//! `imported`, `pong`, `error`; binary frames with [`FrameHeader`] then pixels.

use crate::source::{BuildSettings, Encoder, FrameSettings, Smoothing, Strategy};
pub use runcast::modes::{Level, LocalMode, MAX_LEVELS, Window};
use runcast::{Camera, Lighting, TransferFunction};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Largest client message accepted (larger ones get an error reply).
pub const MAX_MESSAGE: usize = 1 << 20;

/// The page's rendering mode: DVR (with or without shading) or a compositing mode of
/// [`runcast::modes`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    #[default]
    Dvr,
    Shaded,
    Mip,
    Minip,
    Average,
    Xray,
    Merge,
    Intermix,
    #[serde(rename = "two-level")]
    TwoLevel,
}

impl Mode {
    /// The modes' names, as the page and `runcast view --mode` give them.
    pub const NAMES: [&'static str; 9] = [
        "dvr",
        "shaded",
        "mip",
        "minip",
        "average",
        "xray",
        "merge",
        "intermix",
        "two-level",
    ];

    /// The mode of a name of [`Mode::NAMES`].
    pub fn parse(name: &str) -> Option<Mode> {
        serde_json::from_value(serde_json::Value::String(name.to_string())).ok()
    }
}

/// The page's settings, sent whole on every change.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViewSettings {
    pub mode: Mode,
    pub ambient: f32,
    pub diffuse: f32,
    pub specular: f32,
    pub shininess: f32,
    /// Camera-space light direction; `null` is a headlight.
    pub light: Option<[f32; 3]>,
    pub error_threshold: u32,
    pub encoder: Encoder,
    pub smoothing: Smoothing,
    pub width: u32,
    pub height: u32,
    pub strategy: Strategy,
    /// Send frames as PNG instead of raw RGBA (for remote use).
    pub png: bool,
    /// The page can apply [`KIND_RGBA_RECT`] frames: after a full raw frame of the same size,
    /// only the rectangle of pixels that changed is sent.
    pub partial_frames: bool,
    /// Background colour the frame is composited over, 0..1.
    pub background: [f32; 3],
    /// MIP and MinIP: weight the colour by the TF's opacity ("attenuated MIP").
    pub attenuated: bool,
    /// Average: grey window in data units; `null` is the whole data range.
    pub window: Option<Window>,
    /// Merge: `null` adds the two images with clamp, `w` blends `(1 − w)·A + w·B`.
    pub merge_weight: Option<f32>,
    /// Two-level: value ranges (data units, inclusive) and the local mode of each.
    pub levels: Vec<Level>,
}

impl Default for ViewSettings {
    fn default() -> Self {
        let l = Lighting::default();
        ViewSettings {
            mode: Mode::Dvr,
            ambient: l.ambient,
            diffuse: l.diffuse,
            specular: l.specular,
            shininess: l.shininess,
            light: None,
            // The paper's working threshold. Against lossless runs `runcast bench` measures
            // 71-73 dB PSNR for it on the 16-bit CT head, 54 dB on the 8-bit bonsai and neghip
            // under semi-transparent TFs, and 32-36 dB under their opaque ones, where a
            // surface shows every step of the error.
            error_threshold: 5,
            encoder: Encoder::Greedy,
            smoothing: Smoothing::None,
            width: 512,
            height: 512,
            strategy: Strategy::Exact,
            png: false,
            partial_frames: false,
            background: [0.0, 0.0, 0.0],
            attenuated: false,
            window: None,
            merge_weight: None,
            levels: Vec::new(),
        }
    }
}

impl ViewSettings {
    pub fn validate(&self, max_side: u32) -> Result<(), String> {
        if !(16..=max_side).contains(&self.width) || !(16..=max_side).contains(&self.height) {
            return Err(format!(
                "image size {}x{} must be within 16 to {max_side} per side",
                self.width, self.height
            ));
        }
        if self.error_threshold > 64 {
            return Err(format!(
                "error_threshold {} must be within 0..=64",
                self.error_threshold
            ));
        }
        if self.background.iter().any(|c| !(0.0..=1.0).contains(c)) {
            return Err("background components must be within 0..1".into());
        }
        if self.levels.len() > MAX_LEVELS {
            return Err(format!("at most {MAX_LEVELS} two-level ranges"));
        }
        // Parameters are checked whatever the mode, so a bad one never waits for a mode switch.
        for m in [
            self.composite_for(Mode::Average),
            self.composite_for(Mode::Merge),
            self.composite_for(Mode::TwoLevel),
        ] {
            m.validate().map_err(|e| e.to_string())?;
        }
        self.lighting().validate().map_err(|e| e.to_string())
    }

    pub fn lighting(&self) -> Lighting {
        Lighting {
            ambient: self.ambient,
            diffuse: self.diffuse,
            specular: self.specular,
            shininess: self.shininess,
            light: self.light,
        }
    }

    pub fn build(&self, max_bytes: usize) -> BuildSettings {
        let shaded = self.mode == Mode::Shaded;
        BuildSettings {
            shaded,
            // Unshaded caches do not depend on the light: keep them equal so a light change in
            // DVR mode does not rebuild.
            light: if shaded { self.light } else { None },
            shininess: if shaded { self.shininess } else { 0.0 },
            error_threshold: self.error_threshold,
            encoder: self.encoder,
            smoothing: self.smoothing,
            max_bytes,
        }
    }

    /// The compositing mode and its parameters (DVR for both DVR and shaded).
    pub fn composite(&self) -> runcast::modes::Mode {
        self.composite_for(self.mode)
    }

    fn composite_for(&self, mode: Mode) -> runcast::modes::Mode {
        use runcast::modes::Mode as M;
        match mode {
            Mode::Dvr | Mode::Shaded => M::Dvr,
            Mode::Mip => M::Mip {
                attenuated: self.attenuated,
            },
            Mode::Minip => M::MinIp {
                attenuated: self.attenuated,
            },
            Mode::Average => M::Average {
                window: self.window,
            },
            Mode::Xray => M::Xray,
            Mode::Merge => M::Merge {
                weight: self.merge_weight,
            },
            Mode::Intermix => M::Intermix,
            Mode::TwoLevel => M::TwoLevel {
                levels: self.levels.clone(),
            },
        }
    }

    /// The `runcast render` options that draw what a frame of these settings shows from
    /// `cam` (whose size is the settings'), to follow the volume's own arguments. `{tf}` and
    /// `{tf2}` stand for the files TF A and TF B are saved to, `{png}` for the image: the
    /// page fills them in. Shaded frames are lazily shaded, as the page's are. A frame drawn
    /// by sampling the volume (`direct`) is drawn so again, without run options.
    pub fn render_args(&self, cam: &Camera, direct: bool) -> Vec<String> {
        let name = |v: serde_json::Value| v.as_str().unwrap_or_default().to_string();
        let three = |v: [f32; 3]| format!("{},{},{}", v[0], v[1], v[2]);
        let mut a: Vec<String> = Vec::new();
        let mut flag = |k: &str, v: String| {
            a.push(k.to_string());
            a.push(v);
        };
        let mode = self.composite();
        // Average shows a grey window of the values, through no TF.
        if !matches!(mode, runcast::modes::Mode::Average { .. }) {
            flag("--tf", "{tf}".into());
        }
        if mode.needs_two() {
            flag("--tf2", "{tf2}".into());
        }
        flag("--size", format!("{}x{}", self.width, self.height));
        flag("--azimuth", cam.azimuth.to_string());
        flag("--elevation", cam.elevation.to_string());
        flag("--zoom", cam.zoom.to_string());
        flag("--up", three(cam.up));
        if cam.projection == runcast::Projection::Perspective {
            flag("--perspective", cam.fov.to_string());
        }
        let strategy = match self.mode {
            _ if direct => "direct".into(),
            Mode::Dvr | Mode::Shaded => {
                name(serde_json::to_value(self.strategy).unwrap_or_default())
            }
            _ => "exact".into(),
        };
        // Samples keep every sample as sampled (and smoothed): the options that shape runs do
        // not apply, and `render` refuses them.
        let runs = !direct && strategy != "samples";
        flag("--strategy", strategy);
        if mode != runcast::modes::Mode::Dvr {
            flag(
                "--mode-params",
                serde_json::to_string(&mode).unwrap_or_default(),
            );
        }
        if runs {
            flag("--threshold", self.error_threshold.to_string());
        }
        if runs && self.encoder != Encoder::Greedy {
            flag(
                "--encoder",
                name(serde_json::to_value(self.encoder).unwrap_or_default()),
            );
        }
        if !direct && self.smoothing != Smoothing::None {
            flag(
                "--smooth",
                name(serde_json::to_value(self.smoothing).unwrap_or_default()),
            );
        }
        if self.mode == Mode::Shaded {
            flag("--ambient", self.ambient.to_string());
            flag("--diffuse", self.diffuse.to_string());
            flag("--specular", self.specular.to_string());
            flag("--shininess", self.shininess.to_string());
            if let Some(l) = self.light {
                flag("--light", three(l));
            }
        }
        if self.background != [0.0; 3] {
            flag("--background", three(self.background));
        }
        flag("-o", "{png}".into());
        if self.mode == Mode::Shaded {
            let lazy = (!direct).then(|| "--lazy-shading".to_string());
            a.splice(0..0, std::iter::once("--shade".to_string()).chain(lazy));
        }
        a
    }

    /// `tf2` is TF B, used by the merge and intermix modes only.
    pub fn frame(&self, tf2: Option<&TransferFunction>) -> FrameSettings {
        let mode = self.composite();
        FrameSettings {
            shading: (self.mode == Mode::Shaded).then(|| self.lighting()),
            strategy: self.strategy,
            tf2: tf2.filter(|_| mode.needs_two()).cloned(),
            mode,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImportFormat {
    Slicer,
    Paraview,
    Runcast,
}

/// A validated client message.
#[derive(Debug)]
pub enum ClientMsg {
    Tf {
        version: u32,
        tf: TransferFunction,
    },
    /// TF B of merge and intermix.
    Tf2 {
        version: u32,
        tf: TransferFunction,
    },
    Settings {
        version: u32,
        settings: ViewSettings,
    },
    Camera {
        version: u32,
        camera: Camera,
        interactive: bool,
    },
    Import {
        format: ImportFormat,
        text: String,
    },
    Ping {
        id: Value,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TfBody {
    version: u32,
    tf: TransferFunction,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraBody {
    version: u32,
    camera: Camera,
    #[serde(default)]
    interactive: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ImportBody {
    format: ImportFormat,
    text: String,
}

/// A parse failure, with the version of the message when it had one so the page can tell which
/// change was refused.
#[derive(Debug)]
pub struct ParseError {
    pub message: String,
    pub version: Option<u32>,
}

/// Parses and validates one text message.
pub fn parse(text: &str, max_side: u32) -> Result<ClientMsg, ParseError> {
    let perr = |message: String, version: Option<u32>| ParseError { message, version };
    if text.len() > MAX_MESSAGE {
        return Err(perr(
            format!(
                "message of {} bytes exceeds the limit of {MAX_MESSAGE}",
                text.len()
            ),
            None,
        ));
    }
    let mut v: Value =
        serde_json::from_str(text).map_err(|e| perr(format!("malformed JSON: {e}"), None))?;
    let Some(obj) = v.as_object_mut() else {
        return Err(perr("a message must be a JSON object".into(), None));
    };
    let version = obj
        .get("version")
        .and_then(Value::as_u64)
        .and_then(|v| u32::try_from(v).ok());
    let ty = match obj.remove("type") {
        Some(Value::String(s)) => s,
        _ => return Err(perr("message needs a string \"type\"".into(), version)),
    };
    let body = |what: &str, e: serde_json::Error| perr(format!("bad {what} message: {e}"), version);
    match ty.as_str() {
        "tf" | "tf2" => {
            let b: TfBody = serde_json::from_value(v).map_err(|e| body(&ty, e))?;
            b.tf.validate().map_err(|e| perr(e.to_string(), version))?;
            Ok(if ty == "tf" {
                ClientMsg::Tf {
                    version: b.version,
                    tf: b.tf,
                }
            } else {
                ClientMsg::Tf2 {
                    version: b.version,
                    tf: b.tf,
                }
            })
        }
        "settings" => {
            let version = obj
                .remove("version")
                .and_then(|v| v.as_u64())
                .and_then(|v| u32::try_from(v).ok());
            let Some(version) = version else {
                return Err(perr("settings needs a version (u32)".into(), None));
            };
            let s: ViewSettings = serde_json::from_value(v).map_err(|e| body("settings", e))?;
            s.validate(max_side).map_err(|m| perr(m, Some(version)))?;
            Ok(ClientMsg::Settings {
                version,
                settings: s,
            })
        }
        "camera" => {
            let b: CameraBody = serde_json::from_value(v).map_err(|e| body("camera", e))?;
            // Size comes from the settings; check the rest with a valid size.
            let mut c = b.camera;
            c.width = 16;
            c.height = 16;
            c.validate().map_err(|e| perr(e.to_string(), version))?;
            Ok(ClientMsg::Camera {
                version: b.version,
                camera: c,
                interactive: b.interactive,
            })
        }
        "import" => {
            let b: ImportBody = serde_json::from_value(v).map_err(|e| body("import", e))?;
            Ok(ClientMsg::Import {
                format: b.format,
                text: b.text,
            })
        }
        "ping" => {
            // The id is echoed: a number or a short string, not a document to copy back.
            let id = obj.remove("id").unwrap_or(Value::Null);
            let small = match &id {
                Value::Null | Value::Bool(_) | Value::Number(_) => true,
                Value::String(s) => s.len() <= 256,
                _ => false,
            };
            if !small {
                return Err(perr(
                    "a ping's id must be a number or a string of at most 256 bytes".into(),
                    version,
                ));
            }
            Ok(ClientMsg::Ping { id })
        }
        other => Err(perr(
            format!(
                "unknown message type '{}'",
                other.chars().take(40).collect::<String>()
            ),
            version,
        )),
    }
}

/// Pixel encoding of a binary frame.
pub const KIND_RGBA: u8 = 0;
pub const KIND_PNG: u8 = 1;
/// Raw RGBA of a rectangle of the previous frame: the payload starts with its left and top
/// (u16 LE each); the header's width and height are the rectangle's.
pub const KIND_RGBA_RECT: u8 = 2;
/// Flag: a reduced-resolution preview, not the full frame.
pub const FLAG_PREVIEW: u8 = 1;
pub const HEADER_LEN: usize = 16;

/// 16 bytes before the pixels: version u32 LE, width u32 LE, height u32 LE, kind u8, flags u8,
/// two reserved zero bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameHeader {
    pub version: u32,
    pub width: u32,
    pub height: u32,
    pub kind: u8,
    pub flags: u8,
}

impl FrameHeader {
    pub fn encode(&self, payload: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
        out.extend_from_slice(&self.version.to_le_bytes());
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.extend_from_slice(&[self.kind, self.flags, 0, 0]);
        out.extend_from_slice(payload);
        out
    }

    pub fn decode(b: &[u8]) -> Option<FrameHeader> {
        let u = |i: usize| Some(u32::from_le_bytes(b.get(i..i + 4)?.try_into().ok()?));
        Some(FrameHeader {
            version: u(0)?,
            width: u(4)?,
            height: u(8)?,
            kind: *b.get(12)?,
            flags: *b.get(13)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_mode_name_parses_to_its_mode() {
        for name in Mode::NAMES {
            let m = Mode::parse(name).expect(name);
            assert_eq!(serde_json::to_value(m).unwrap(), name);
        }
        assert_eq!(Mode::parse("bogus"), None);
        // The page's modes are the library's compositing modes and shaded DVR.
        let core: Vec<&str> = Mode::NAMES.into_iter().filter(|&n| n != "shaded").collect();
        assert_eq!(core, runcast::modes::Mode::NAMES);
        for name in core {
            let m = ViewSettings {
                mode: Mode::parse(name).expect(name),
                ..Default::default()
            }
            .composite();
            assert_eq!(m.name(), name);
        }
    }
    use serde_json::json;

    /// The command's options name each mode's TFs and parameters as `runcast render` reads
    /// them: its --mode-params JSON is the mode the frame was drawn in.
    #[test]
    fn render_args_follow_the_settings() {
        let cam = Camera {
            azimuth: -30.5,
            up: [0.0, 0.0, -1.0],
            projection: runcast::Projection::Perspective,
            fov: 40.0,
            ..Default::default()
        };
        let value = |a: &[String], k: &str| {
            a.iter()
                .position(|x| x == k)
                .and_then(|i| a.get(i + 1))
                .cloned()
        };
        let s = ViewSettings {
            width: 300,
            height: 200,
            mode: Mode::Shaded,
            light: Some([1.0, 0.0, 0.5]),
            encoder: Encoder::Knots,
            smoothing: Smoothing::Median3,
            background: [0.0, 0.5, 1.0],
            ..Default::default()
        };
        let a = s.render_args(&cam, false);
        assert_eq!(&a[..2], ["--shade", "--lazy-shading"]);
        for (k, v) in [
            ("--tf", "{tf}"),
            ("--size", "300x200"),
            ("--azimuth", "-30.5"),
            ("--up", "0,0,-1"),
            ("--perspective", "40"),
            ("--strategy", "exact"),
            ("--threshold", "5"),
            ("--encoder", "knots"),
            ("--smooth", "median3"),
            ("--light", "1,0,0.5"),
            ("--background", "0,0.5,1"),
            ("-o", "{png}"),
        ] {
            assert_eq!(value(&a, k).as_deref(), Some(v), "{k}: {a:?}");
        }
        assert!(value(&a, "--mode-params").is_none() && value(&a, "--tf2").is_none());
        // Drawn from the volume: drawn so again, without the options of a run image.
        let d = s.render_args(&cam, true);
        assert_eq!(value(&d, "--strategy").as_deref(), Some("direct"));
        assert_eq!(d[0], "--shade");
        for k in ["--lazy-shading", "--threshold", "--encoder", "--smooth"] {
            assert!(!d.iter().any(|x| x == k), "{k}: {d:?}");
        }
        // Samples: no options that shape runs, smoothing kept.
        let smp = ViewSettings {
            strategy: Strategy::Samples,
            ..s.clone()
        }
        .render_args(&cam, false);
        assert!(
            !smp.iter().any(|x| x == "--threshold" || x == "--encoder"),
            "{smp:?}"
        );
        assert_eq!(value(&smp, "--smooth").as_deref(), Some("median3"));
        for mode in [
            Mode::Mip,
            Mode::Average,
            Mode::Merge,
            Mode::Intermix,
            Mode::TwoLevel,
        ] {
            let s = ViewSettings {
                mode,
                strategy: Strategy::Table,
                merge_weight: Some(0.25),
                window: Some(runcast::modes::Window {
                    center: 100.0,
                    width: 50.0,
                }),
                levels: vec![runcast::modes::Level {
                    min: 0.0,
                    max: 80.0,
                    mode: runcast::modes::LocalMode::Xray,
                }],
                ..Default::default()
            };
            let a = s.render_args(&Camera::default(), false);
            let params = value(&a, "--mode-params").expect("mode params");
            assert_eq!(
                runcast::modes::Mode::from_json(&params).unwrap(),
                s.composite()
            );
            // The modes other than DVR draw from the run image's exact cache.
            assert_eq!(value(&a, "--strategy").as_deref(), Some("exact"));
            assert_eq!(
                value(&a, "--tf").is_some(),
                mode != Mode::Average,
                "{mode:?}"
            );
            assert_eq!(
                value(&a, "--tf2").is_some(),
                matches!(mode, Mode::Merge | Mode::Intermix),
                "{mode:?}"
            );
            assert!(!a.iter().any(|x| x == "--shade"));
        }
    }

    /// A TF message valid in all but its size is refused for its size alone: at
    /// the limit it parses.
    #[test]
    fn a_valid_message_over_the_size_limit_is_refused() {
        // Names are not length-limited, so the name pads the message to any size.
        let msg = |len: usize| {
            let head = r#"{"type":"tf","version":9,"tf":{"opacity":[[0,0],[1,1]],"name":""#;
            let tail = r#""}}"#;
            let name = "x".repeat(len - head.len() - tail.len());
            format!("{head}{name}{tail}")
        };
        let fits = msg(MAX_MESSAGE);
        assert_eq!(fits.len(), MAX_MESSAGE);
        assert!(matches!(
            parse(&fits, 2048),
            Ok(ClientMsg::Tf { version: 9, .. })
        ));
        let over = msg(MAX_MESSAGE + 1);
        let e = parse(&over, 2048).unwrap_err();
        assert_eq!(
            e.message,
            format!(
                "message of {} bytes exceeds the limit of {MAX_MESSAGE}",
                MAX_MESSAGE + 1
            )
        );
    }

    #[test]
    fn parses_and_rejects() {
        let ok = r#"{"type":"tf","version":3,"tf":{"opacity":[[0,0],[1,1]]}}"#;
        assert!(matches!(
            parse(ok, 2048),
            Ok(ClientMsg::Tf { version: 3, .. })
        ));
        let e = parse(
            r#"{"type":"tf","version":4,"tf":{"opacity":[[0,2]]}}"#,
            2048,
        )
        .unwrap_err();
        assert_eq!(e.version, Some(4));
        assert!(
            parse(
                r#"{"type":"tf","version":4,"tf":{"opacity":[[0,0]]},"x":1}"#,
                2048
            )
            .is_err()
        );
        assert!(parse(r#"{"type":"settings","version":1,"width":100000}"#, 2048).is_err());
        assert!(
            parse(
                r#"{"type":"settings","version":1,"width":512,"bogus":1}"#,
                2048
            )
            .is_err()
        );
        assert!(matches!(
            parse(r#"{"type":"settings","version":1,"mode":"shaded"}"#, 2048),
            Ok(ClientMsg::Settings { .. })
        ));
        for bad in [
            r#"{"type":"settings","version":1,"mode":"nope"}"#,
            r#"{"type":"settings","version":1,"mode":"merge","merge_weight":1.5}"#,
            r#"{"type":"settings","version":1,"merge_weight":-0.1}"#,
            r#"{"type":"settings","version":1,"window":{"center":0,"width":0}}"#,
            r#"{"type":"settings","version":1,"window":{"center":1e999,"width":1}}"#,
            r#"{"type":"settings","version":1,"levels":[{"min":5,"max":1,"mode":"mip"}]}"#,
            r#"{"type":"settings","version":1,"levels":[{"min":0,"max":1,"mode":"bogus"}]}"#,
            r#"{"type":"settings","version":1,"levels":[{"min":0,"max":1,"mode":"mip","x":1}]}"#,
            r#"{"type":"settings","version":1,"levels":[{"min":null,"max":1,"mode":"mip"}]}"#,
            r#"{"type":"tf2","version":2,"tf":{"opacity":[[0,2]]}}"#,
        ] {
            assert!(parse(bad, 2048).is_err(), "{bad}");
        }
        let many: Vec<_> = (0..=MAX_LEVELS)
            .map(|i| json!({"min": i, "max": i, "mode": "xray"}))
            .collect();
        let m = json!({"type": "settings", "version": 1, "levels": many}).to_string();
        assert!(parse(&m, 2048).is_err());
        let ok = r#"{"type":"settings","version":1,"mode":"two-level","levels":[{"min":0,"max":80,"mode":"xray"}],"merge_weight":0.5,"window":{"center":50,"width":100},"attenuated":true}"#;
        let Ok(ClientMsg::Settings { settings, .. }) = parse(ok, 2048) else {
            panic!("{ok}")
        };
        assert_eq!(settings.composite().name(), "two-level");
        assert!(matches!(
            parse(
                r#"{"type":"tf2","version":2,"tf":{"opacity":[[0,0],[1,1]]}}"#,
                2048
            ),
            Ok(ClientMsg::Tf2 { version: 2, .. })
        ));
        assert!(parse(r#"{"type":"camera","version":1,"camera":{"zoom":0}}"#, 2048).is_err());
        assert!(
            parse(
                r#"{"type":"camera","version":1,"camera":{"azimuth":10}}"#,
                2048
            )
            .is_ok()
        );
        assert!(parse(r#"{"type":"camera","version":-1,"camera":{}}"#, 2048).is_err());
        assert!(parse("[1]", 2048).is_err());
        assert!(parse("{", 2048).is_err());
        assert!(parse(r#"{"type":"nope"}"#, 2048).is_err());
        let h = FrameHeader {
            version: 7,
            width: 3,
            height: 2,
            kind: KIND_PNG,
            flags: FLAG_PREVIEW,
        };
        assert_eq!(FrameHeader::decode(&h.encode(&[1, 2])), Some(h));
        assert_eq!(FrameHeader::decode(&[0; 5]), None);
    }
}
