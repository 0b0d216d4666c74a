//! Replays every saved fuzz input through the same harness code the fuzzer runs
//! (`fuzz/src/harness.rs`, included here), as ordinary tests:
//!
//! - `fuzz/regressions/TARGET/*`: minimised inputs that once crashed, hung or over-allocated;
//! - `fuzz/corpus-seeds/TARGET/*`: the small valid seed files.
//!
//! A panic in any of them fails the test with the file names and messages. See `fuzz/README.md`.

#[path = "../../fuzz/src/harness.rs"]
#[allow(dead_code)]
mod harness;

use std::path::{Path, PathBuf};

fn fuzz_dir(sub: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz")
        .join(sub)
}

/// Runs every file under `root/TARGET/` through its target; returns how many ran.
fn replay(root: &Path) -> usize {
    let Ok(dirs) = std::fs::read_dir(root) else {
        return 0;
    };
    let mut failures = Vec::new();
    let mut count = 0;
    for dir in dirs.map(|d| d.expect("reading fuzz directory").path()) {
        if !dir.is_dir() {
            continue;
        }
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        let Some(&(_, target)) = harness::TARGETS.iter().find(|(t, _)| *t == name) else {
            panic!("{}: no fuzz target named {name}", dir.display());
        };
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|f| f.unwrap().path())
            .filter(|p| p.is_file())
            .collect();
        files.sort();
        for f in files {
            let data = std::fs::read(&f).unwrap();
            count += 1;
            if let Err(e) = std::panic::catch_unwind(|| target(&data)) {
                let msg = e
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                failures.push(format!("{}: {msg}", f.display()));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} fuzz input(s) panic:\n{}",
        failures.len(),
        failures.join("\n")
    );
    count
}

#[test]
fn fuzz_regressions_replay() {
    let n = replay(&fuzz_dir("regressions"));
    // The inputs are in the repository: none found means they were lost, not that all passed.
    assert!(n > 0, "no fuzz regression inputs under fuzz/regressions");
    eprintln!("replayed {n} fuzz regression input(s)");
}

#[test]
fn fuzz_corpus_seeds_replay() {
    let n = replay(&fuzz_dir("corpus-seeds"));
    assert!(n > 0, "no seed files found under fuzz/corpus-seeds");
}
