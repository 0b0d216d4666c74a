//! End-to-end tests of the `runcast` binary and the library on real and analytic volumes.
//! Tests that need `../shared/data` skip with a message where it is absent (scripts/test-all
//! says so up front); `RUNCAST_REQUIRE_SHARED_DATA=1` makes its absence a failure instead.

mod cli;
mod docs;
mod fuzz_regressions;
mod golden;
mod malformed;
mod real_data;

use std::path::{Path, PathBuf};

pub fn shared_data(name: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data")
        .join(name);
    if p.exists() {
        Some(p)
    } else if std::env::var("RUNCAST_REQUIRE_SHARED_DATA").is_ok_and(|v| v == "1") {
        panic!(
            "{} not found, and RUNCAST_REQUIRE_SHARED_DATA asks for the shared data",
            p.display()
        );
    } else {
        // (Shown with --nocapture; scripts/test-all says so before the tests run.)
        eprintln!("skipping: {} not found (shared data absent)", p.display());
        None
    }
}

/// A path in a temporary directory of its own, removed with the directory when dropped.
pub struct Tmp {
    path: PathBuf,
    _dir: tempfile::TempDir,
}

impl std::ops::Deref for Tmp {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for Tmp {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

/// The path `name` (not created) in a fresh temporary directory.
pub fn tmp(name: &str) -> Tmp {
    let d = tempfile::Builder::new()
        .prefix("runcast-it-")
        .tempdir()
        .expect("temp dir");
    Tmp {
        path: d.path().join(name),
        _dir: d,
    }
}
