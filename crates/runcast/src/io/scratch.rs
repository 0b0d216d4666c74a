//! Scratch files for the readers' tests, each in a temporary directory of its own that is
//! removed when the test is done with it.

use std::path::{Path, PathBuf};

/// A path in a fresh temporary directory: the directory itself ([`dir`]) or a file in it
/// ([`file`]). Dropping it removes the directory and everything in it.
pub(super) struct Scratch {
    path: PathBuf,
    _dir: tempfile::TempDir,
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

/// A fresh, empty directory.
pub(super) fn dir() -> Scratch {
    let d = tempfile::Builder::new()
        .prefix("runcast-test-")
        .tempdir()
        .expect("creating a temporary directory");
    Scratch {
        path: d.path().to_path_buf(),
        _dir: d,
    }
}

/// The path of a file called `name` in a fresh directory (the file is not created).
pub(super) fn file(name: &str) -> Scratch {
    let d = dir();
    Scratch {
        path: d.path.join(name),
        _dir: d._dir,
    }
}
