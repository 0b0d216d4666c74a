//! Writing output files so that a failed write never costs the user the file that was there.

use crate::error::{Error, Result};
use std::path::Path;

/// Writes `bytes` to a temporary file beside `path`, syncs it and renames it over `path`, so
/// that a failed write never leaves half a file. A symbolic link is written through: the file
/// it points to is replaced and the link kept. A path that is neither a file nor a link (a
/// device such as `/dev/null`, a named pipe) is written directly, as a shell redirection
/// would: renaming over it would put a file in its place.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    // Metadata follows links the way opening does, `/dev/stdout`'s too. A path under `/dev`
    // or `/proc` (`/dev/stdout` redirected to a file) is written as a shell redirection would,
    // into what it opens: a rename would replace the file, not write to the open descriptor.
    let path = &match std::fs::metadata(path) {
        Ok(m) if (!m.is_file() && !m.is_dir()) || (super::shell_path(path) && m.is_file()) => {
            return std::fs::OpenOptions::new()
                .write(true)
                .truncate(m.is_file())
                .open(path)
                .and_then(|mut f| f.write_all(bytes).and_then(|()| f.flush()))
                .map_err(|e| Error::io(path, e));
        }
        Ok(m) if m.is_file() => std::fs::canonicalize(path).map_err(|e| Error::io(path, e))?,
        // Missing, or a link to a file not made yet.
        _ => link_target(path)?,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| Error::Invalid(format!("{} is not a file name", path.display())))?;
    // A file written over keeps its permissions (a private image stays private), and a
    // read-only one is not replaced.
    let existing = std::fs::metadata(path).ok().map(|m| m.permissions());
    if existing.as_ref().is_some_and(|p| p.readonly()) {
        return Err(Error::Invalid(format!(
            "{} is read-only: not written over",
            path.display()
        )));
    }
    let mut tmp = std::path::PathBuf::new();
    let res = (|| {
        let mut f = create_temp(dir, &name.to_string_lossy(), &mut tmp)?;
        if let Some(p) = existing {
            f.set_permissions(p)?;
        }
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = res {
        if !tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&tmp);
        }
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// A new file beside the output, under a name no one can have planted a link at: it is
/// created only if nothing is there (O_EXCL, which does not follow a link), under a name
/// that changes on every try.
fn create_temp(
    dir: &Path,
    name: &str,
    tmp: &mut std::path::PathBuf,
) -> std::io::Result<std::fs::File> {
    use std::hash::{BuildHasher, Hasher};
    for _ in 0..100 {
        // The standard library's hasher keys are random per process and per hasher.
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u32(std::process::id());
        *tmp = dir.join(format!(".{name}.{:016x}.tmp", h.finish()));
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&*tmp)
        {
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => {
                tmp.clear();
                return Err(e);
            }
            Ok(f) => return Ok(f),
        }
    }
    tmp.clear();
    Err(std::io::Error::new(
        std::io::ErrorKind::AlreadyExists,
        "no free name for a temporary file beside it",
    ))
}

/// The path a chain of symbolic links at `path` ends at (`path` itself if it is no link; the
/// end may not exist yet).
fn link_target(path: &Path) -> Result<std::path::PathBuf> {
    let mut p = path.to_path_buf();
    // As many links as the kernel follows before it gives up (ELOOP).
    for _ in 0..40 {
        match std::fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => {
                let to = std::fs::read_link(&p).map_err(|e| Error::io(&p, e))?;
                p = match p.parent() {
                    Some(dir) if to.is_relative() => dir.join(to),
                    _ => to,
                };
            }
            _ => return Ok(p),
        }
    }
    Err(Error::Invalid(format!(
        "{} is a loop of symbolic links",
        path.display()
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An image written over keeps the file's permissions; a read-only file is left alone.
    /// (Root may write over read-only files, so only the permissions are checked there.)
    #[cfg(unix)]
    #[test]
    fn files_written_over_keep_their_permissions() {
        use std::os::unix::fs::PermissionsExt;
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("private.png");
        std::fs::write(&file, b"old").unwrap();
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
        write_atomic(&file, b"new").unwrap();
        let mode = std::fs::metadata(&file).unwrap().permissions().mode() & 0o777;
        assert_eq!(
            (mode, std::fs::read(&file).unwrap()),
            (0o600, b"new".to_vec())
        );
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o444)).unwrap();
        let e = write_atomic(&file, b"newer").unwrap_err();
        assert!(e.to_string().contains("read-only"), "{e}");
        assert_eq!(std::fs::read(&file).unwrap(), b"new");
    }

    /// A link planted where the temporary file would go is neither written through nor left
    /// in the output's place.
    #[cfg(unix)]
    #[test]
    fn a_planted_link_is_not_followed() {
        let d = tempfile::tempdir().unwrap();
        let victim = d.path().join("victim.txt");
        std::fs::write(&victim, b"precious").unwrap();
        let out = d.path().join("out.png");
        std::os::unix::fs::symlink(
            &victim,
            d.path()
                .join(format!(".out.png.{}.tmp", std::process::id())),
        )
        .unwrap();
        write_atomic(&out, b"image").unwrap();
        assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
        assert!(
            !std::fs::symlink_metadata(&out)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert_eq!(std::fs::read(&out).unwrap(), b"image");
        // No temporary file is left behind.
        let left: Vec<_> = std::fs::read_dir(d.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp") && !n.contains(&std::process::id().to_string()))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }

    #[cfg(unix)]
    #[test]
    fn writes_go_through_links_and_into_devices() {
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("a.png");
        std::fs::write(&file, b"old").unwrap();
        let link = d.path().join("link.png");
        std::os::unix::fs::symlink("a.png", &link).unwrap();
        write_atomic(&link, b"new").unwrap();
        assert!(
            std::fs::symlink_metadata(&link)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert_eq!(std::fs::read(&file).unwrap(), b"new");
        // A dangling link makes its target.
        let dangling = d.path().join("dangling.png");
        std::os::unix::fs::symlink("made.png", &dangling).unwrap();
        write_atomic(&dangling, b"x").unwrap();
        assert_eq!(std::fs::read(d.path().join("made.png")).unwrap(), b"x");
        // A loop is an error, not a hang.
        let (p, q) = (d.path().join("p"), d.path().join("q"));
        std::os::unix::fs::symlink("q", &p).unwrap();
        std::os::unix::fs::symlink("p", &q).unwrap();
        assert!(write_atomic(&p, b"x").is_err());
        // A named pipe stays a pipe, and what is written comes out of it. (A pipe, not
        // /dev/null: a broken version of this test must not replace a system device.)
        let fifo = d.path().join("pipe.png");
        if std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .is_ok_and(|s| s.success())
        {
            // Read on a thread, waited for with a timeout: a write that misses the pipe
            // leaves the reader waiting, and the test must fail, not hang.
            let (tx, rx) = std::sync::mpsc::channel();
            {
                let fifo = fifo.clone();
                std::thread::spawn(move || tx.send(std::fs::read(fifo).unwrap()));
            }
            write_atomic(&fifo, b"through").unwrap();
            let got = rx.recv_timeout(std::time::Duration::from_secs(20));
            assert_eq!(got.as_deref(), Ok(&b"through"[..]));
            use std::os::unix::fs::FileTypeExt;
            assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo());
        }
    }
}
