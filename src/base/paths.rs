//! Paths that a file names (imports, recordings, interval files, a
//! calibration file's model), confined to a folder: a hostile model must not
//! make calc read, and then show lines of, a file elsewhere (`/etc/passwd`).

use std::path::{Component, Path, PathBuf};

/// Why a path is not accepted.
#[derive(Debug)]
pub enum Refused {
    /// It leaves the folder, as written or once symbolic links are
    /// resolved.
    Outside,
    /// It cannot be resolved (it does not exist, or a folder on the way
    /// cannot be read).
    Io(std::io::Error),
}

/// `path` (absolute, or relative to the current folder) resolved, if it lies
/// inside `root` (a canonical folder): first as written, before the file
/// system is asked anything about it, then with symbolic links resolved,
/// so that neither `../x` nor a link inside the folder reaches out of it.
pub fn confine(root: &Path, path: &Path) -> Result<PathBuf, Refused> {
    let abs =
        if path.is_absolute() { path.to_path_buf() } else { std::env::current_dir().unwrap_or_default().join(path) };
    if !lexical(&abs).starts_with(root) {
        return Err(Refused::Outside);
    }
    let canon = path.canonicalize().map_err(Refused::Io)?;
    if !canon.starts_with(root) {
        return Err(Refused::Outside);
    }
    Ok(canon)
}

/// The file that marks a project's top folder: data files that models
/// name (recordings, interval files) may lie anywhere below it.
pub const DATA_ROOT_MARKER: &str = ".calcroot";

/// The folder data files named by a model in `model_dir` (canonical) must
/// lie in: the nearest folder from `model_dir` up holding a file
/// [`DATA_ROOT_MARKER`], or `model_dir` itself. A project keeps its models
/// and its recordings in sibling folders by marking their common parent;
/// a model from elsewhere reaches no further than its own folder.
pub fn data_root(model_dir: &Path) -> PathBuf {
    model_dir.ancestors().find(|d| d.join(DATA_ROOT_MARKER).is_file()).unwrap_or(model_dir).to_path_buf()
}

/// Resolves `.` and `..` without touching the file system.
fn lexical(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inside_outside_and_links() {
        let dir = std::env::temp_dir().join(format!("calc-paths-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("m/sub")).unwrap();
        std::fs::write(dir.join("m/sub/a.csv"), "x\n").unwrap();
        std::fs::write(dir.join("b.csv"), "x\n").unwrap();
        let root = dir.join("m").canonicalize().unwrap();
        assert_eq!(confine(&root, &root.join("sub/../sub/a.csv")).unwrap(), root.join("sub/a.csv"));
        assert!(matches!(confine(&root, &root.join("../b.csv")), Err(Refused::Outside)));
        assert!(matches!(confine(&root, Path::new("/etc/passwd")), Err(Refused::Outside)));
        assert!(matches!(confine(&root, &root.join("missing.csv")), Err(Refused::Io(_))));
        // A link inside the folder to a file outside it is refused too.
        std::os::unix::fs::symlink(dir.join("b.csv"), root.join("link.csv")).unwrap();
        assert!(matches!(confine(&root, &root.join("link.csv")), Err(Refused::Outside)));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_marker_widens_the_data_root_to_its_folder() {
        let dir = std::env::temp_dir().join(format!("calc-paths-root-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("project/models/peers")).unwrap();
        let dir = dir.canonicalize().unwrap();
        let models = dir.join("project/models/peers");
        assert_eq!(data_root(&models), models);
        std::fs::write(dir.join("project").join(DATA_ROOT_MARKER), "").unwrap();
        assert_eq!(data_root(&models), dir.join("project"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
