//! Writing output files so that nothing the user had is lost: the new
//! content goes to a temporary file beside the target, is flushed to disk,
//! and only then renamed over the target; the folder is flushed after the
//! rename. A failure at any point leaves the old file as it was and
//! removes the temporary.
//!
//! The temporary is created exclusively (`O_CREAT | O_EXCL`) under a name
//! that changes with every call: a file or symbolic link planted at a
//! temporary's name is never written through, another name is tried.
//!
//! A rewritten file keeps its permission bits (the temporary gets them
//! before it is renamed). Temporaries of the same target left by a process
//! that was killed are removed when the target is next written: only names
//! of this module's scheme (`.NAME.PID.STAMP.K.tmp`, see `stale`), and
//! only if their process is gone or they are older than [`STALE_AFTER`].

use std::fs::{File, OpenOptions};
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
    remove_stale(path);
    let (tmp, mut f) = create_exclusive(candidates(path))?;
    let result = (|| {
        // A file that is replaced keeps its permissions (an executable
        // script, a private 0600 file), set before the content is written.
        if let Ok(m) = std::fs::metadata(path) {
            f.set_permissions(m.permissions())?;
        }
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        before_rename(&tmp)?;
        std::fs::rename(&tmp, path)?;
        // The rename is durable once the folder's entry is on disk.
        File::open(folder(path))?.sync_all()
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// The target's folder (the temporaries go there: the same file system, so
/// the rename is atomic).
fn folder(path: &Path) -> PathBuf {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Names to try for the temporary of `path`: `.NAME.PID.STAMP.K.tmp`, the
/// stamp from the clock and a per-process counter, so that no two calls
/// (and no two processes) start from the same name.
fn candidates(path: &Path) -> impl Iterator<Item = PathBuf> {
    use std::sync::atomic::{AtomicU64, Ordering};
    static CALLS: AtomicU64 = AtomicU64::new(0);
    let dir = folder(path);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    let stamp = nanos ^ CALLS.fetch_add(1, Ordering::Relaxed).rotate_left(40);
    let pid = std::process::id();
    (0..64u32).map(move |k| dir.join(format!(".{name}.{pid}.{stamp:x}.{k}.tmp")))
}

/// How old a temporary of a live process must be to count as left behind:
/// no write of calc takes an hour between creating its temporary and
/// renaming it.
pub const STALE_AFTER: std::time::Duration = std::time::Duration::from_secs(3600);

/// Whether `entry` (a file name in the target's folder) is a temporary of
/// `target`'s under this module's naming scheme, `.NAME.PID.STAMP.K.tmp`
/// (PID decimal, STAMP hexadecimal, K decimal), and if so its process id.
fn ours(entry: &str, target: &str) -> Option<u32> {
    let rest = entry.strip_prefix('.')?.strip_prefix(target)?.strip_prefix('.')?.strip_suffix(".tmp")?;
    let mut parts = rest.split('.');
    let (pid, stamp, k) = (parts.next()?, parts.next()?, parts.next()?);
    let digits = |s: &str, hex: bool| {
        !s.is_empty() && s.chars().all(|c| if hex { c.is_ascii_hexdigit() } else { c.is_ascii_digit() })
    };
    if parts.next().is_some() || !digits(pid, false) || !digits(stamp, true) || !digits(k, false) {
        return None;
    }
    pid.parse().ok()
}

/// Whether a temporary of process `pid`, last modified `age` ago, was left
/// behind: older than [`STALE_AFTER`], or of a process that is no longer
/// running (known where `/proc` lists processes; never this process's own,
/// which may be writing it now).
fn stale(pid: u32, age: std::time::Duration) -> bool {
    if age >= STALE_AFTER {
        return true;
    }
    let proc_listed = Path::new("/proc/self").exists();
    pid != std::process::id() && proc_listed && !Path::new(&format!("/proc/{pid}")).exists()
}

/// Removes the stale temporaries of `path` (see [`stale`]); symbolic links
/// and anything not a regular file are left alone, and every failure is
/// ignored (the write does not depend on it).
fn remove_stale(path: &Path) {
    let Some(target) = path.file_name().and_then(|n| n.to_str()) else { return };
    let Ok(entries) = std::fs::read_dir(folder(path)) else { return };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(pid) = name.to_str().and_then(|n| ours(n, target)) else { continue };
        let Ok(m) = std::fs::symlink_metadata(e.path()) else { continue };
        let age = m.modified().ok().and_then(|t| t.elapsed().ok()).unwrap_or_default();
        if m.file_type().is_file() && stale(pid, age) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Creates the first candidate that does not exist yet, exclusively (a
/// symbolic link at a name counts as existing and is not followed).
fn create_exclusive(names: impl Iterator<Item = PathBuf>) -> std::io::Result<(PathBuf, File)> {
    for tmp in names {
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => return Ok((tmp, f)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    Err(std::io::Error::new(std::io::ErrorKind::AlreadyExists, "every temporary name beside the target is taken"))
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

    /// A symbolic link planted at a temporary's name (issue 14: the write
    /// went through it to another file) is left alone: the next name is
    /// used, and the link's target is untouched.
    #[cfg(unix)]
    #[test]
    fn a_planted_link_is_not_written_through() {
        let dir = scratch("link");
        let victim = dir.join("victim.txt");
        std::fs::write(&victim, "precious").unwrap();
        let planted = dir.join(".cal.json.planted.tmp");
        std::os::unix::fs::symlink(&victim, &planted).unwrap();
        let next = dir.join(".cal.json.next.tmp");
        let (tmp, mut f) = create_exclusive([planted.clone(), next.clone()].into_iter()).unwrap();
        assert_eq!(tmp, next);
        f.write_all(b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        // And the names of two calls differ, so none is predictable from the
        // process id alone.
        let p = dir.join("cal.json");
        assert_ne!(candidates(&p).next(), candidates(&p).next());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn only_our_own_names_count_as_temporaries() {
        let p = Path::new("/x/cal.json");
        let made = candidates(p).next().unwrap();
        let name = made.file_name().unwrap().to_str().unwrap();
        assert_eq!(ours(name, "cal.json"), Some(std::process::id()));
        assert_eq!(ours(".cal.json.123.ab12.0.tmp", "cal.json"), Some(123));
        for other in [
            ".cal.json.x.ab12.0.tmp",
            ".cal.json.123.zz.0.tmp",
            ".cal.json.123.ab12.tmp",
            ".cal.json.123.ab12.0.1.tmp",
            "cal.json.123.ab12.0.tmp",
            ".cal.json.123.ab12.0.tmp~",
        ] {
            assert_eq!(ours(other, "cal.json"), None, "{other}");
        }
        assert_eq!(ours(".cal.json.123.ab12.0.tmp", "cal"), None, "another target's");
    }

    #[test]
    fn stale_temporaries_are_removed_and_others_kept() {
        let dir = scratch("stale");
        let p = dir.join("cal.json");
        // A process id that is not running: past the kernel's largest
        // (pid_max is at most 2^22 on Linux).
        let dead = 4_194_305u32;
        let own = std::process::id();
        let dead_tmp = format!(".cal.json.{dead}.1f.0.tmp");
        let live_tmp = format!(".cal.json.{own}.2f.0.tmp");
        let other_target = format!(".m.cal.{dead}.3f.0.tmp");
        let foreign = ".cal.json.mine.tmp";
        for n in [dead_tmp.as_str(), live_tmp.as_str(), other_target.as_str(), foreign] {
            std::fs::write(dir.join(n), "left").unwrap();
        }
        write_atomic(&p, b"new").unwrap();
        let mut want = vec![foreign.to_string(), other_target.clone(), live_tmp.clone(), "cal.json".to_string()];
        want.sort();
        assert_eq!(entries(&dir), want, "the dead process's temporary of cal.json is gone, nothing else");
        // Of this (live) process, a temporary is removed once an hour old.
        assert!(!stale(own, STALE_AFTER - std::time::Duration::from_secs(1)));
        assert!(stale(own, STALE_AFTER));
        assert!(stale(dead, std::time::Duration::ZERO));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[cfg(unix)]
    #[test]
    fn a_rewritten_file_keeps_its_permissions() {
        use std::os::unix::fs::PermissionsExt;
        let dir = scratch("mode");
        for mode in [0o600, 0o755, 0o640] {
            let p = dir.join(format!("f{mode:o}"));
            std::fs::write(&p, "old").unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
            write_atomic(&p, b"new").unwrap();
            assert_eq!(std::fs::metadata(&p).unwrap().permissions().mode() & 0o7777, mode);
            assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        }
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
