//! Fuzz harnesses for runcast. The code under test lives in [`harness`], which uses only the
//! public API of the `runcast` crate and `std`, so the main workspace's regression test
//! (`tests/integration/fuzz_regressions.rs`) includes the very same file with `#[path]` and
//! replays `fuzz/regressions/` and `fuzz/corpus-seeds/` through it.

pub mod harness;
