//! The examples in `docs/formats.md` are what the program reads.

use std::path::Path;

/// The first fenced JSON block after `heading`.
fn json_after(doc: &str, heading: &str) -> String {
    let at = doc
        .find(heading)
        .unwrap_or_else(|| panic!("no '{heading}'"));
    let rest = &doc[at..];
    let start = rest.find("```json\n").expect("no JSON block") + "```json\n".len();
    let len = rest[start..].find("```").expect("unclosed block");
    rest[start..start + len].to_string()
}

fn formats() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/formats.md");
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn the_tf_example_is_the_preset_it_names() {
    let doc = formats();
    let tf = runcast::transfer::TransferFunction::from_json(&json_after(
        &doc,
        "## Transfer function JSON",
    ))
    .unwrap();
    assert_eq!(tf, runcast::transfer::preset(&tf.name).unwrap());
}

#[test]
fn the_camera_example_is_read() {
    let doc = formats();
    let cam: runcast::Camera = serde_json::from_str(&json_after(&doc, "## Camera JSON")).unwrap();
    cam.validate().unwrap();
    assert_eq!((cam.azimuth, cam.width), (30.0, 512));
}
