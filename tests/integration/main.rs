//! End-to-end tests of the `runcast` binary and the library on real and analytic volumes.
//! Tests that need `../shared/data` skip with a message where it is absent.

mod cli;
mod fuzz_regressions;
mod golden;
mod malformed;
mod real_data;

use std::path::PathBuf;

pub fn shared_data(name: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data")
        .join(name);
    if p.exists() {
        Some(p)
    } else {
        eprintln!("skipping: {} not found (shared data absent)", p.display());
        None
    }
}

pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("runcast-it-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("temp dir");
    d.join(name)
}
