//! Writing output files so that nothing the user had is lost: the new
//! content goes to a temporary file beside the target, is flushed to disk,
//! and only then renamed over the target. A failure at any point leaves
//! the old file as it was and removes the temporary.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically (see the module doc).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, bytes, |_| Ok(()))
}

/// [`write_atomic`] with a hook run after the temporary file is complete
/// and before the rename: tests inject a failure there.
pub fn write_atomic_with(
    path: &Path,
    bytes: &[u8],
    before_rename: impl FnOnce(&Path) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let tmp = temporary_beside(path);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        before_rename(&tmp)?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// `.NAME.PID.tmp` in the target's folder (the same file system, so the
/// rename is atomic).
fn temporary_beside(path: &Path) -> PathBuf {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dir.join(format!(".{name}.{}.tmp", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("calc-output-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    }

    #[test]
    fn replaces_the_file() {
        let dir = scratch("replace");
        let p = dir.join("cal.json");
        std::fs::write(&p, "old").unwrap();
        write_atomic(&p, b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        assert_eq!(entries(&dir), ["cal.json"]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_failure_before_the_rename_keeps_the_old_file() {
        let dir = scratch("fail");
        let p = dir.join("cal.json");
        std::fs::write(&p, "old").unwrap();
        let mut seen = None;
        let r = write_atomic_with(&p, b"new", |tmp| {
            // The temporary is complete when the hook runs.
            seen = Some(std::fs::read_to_string(tmp).unwrap());
            Err(std::io::Error::other("injected"))
        });
        assert_eq!(r.unwrap_err().to_string(), "injected");
        assert_eq!(seen.as_deref(), Some("new"));
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "old");
        assert_eq!(entries(&dir), ["cal.json"], "the temporary file is removed");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_missing_folder_is_an_error_and_writes_nothing() {
        let dir = scratch("missing");
        let p = dir.join("no/such/folder/cal.json");
        assert!(write_atomic(&p, b"new").is_err());
        assert!(entries(&dir).is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
