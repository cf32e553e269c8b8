//! Files a model names and files calc writes (issue 14): recordings,
//! interval files and a calibration file's model are confined as imports
//! are, and a diagnostic never shows a line of a file elsewhere; imports of
//! FIFOs, devices and folders, and import chains past the depth limit, are
//! located errors.

mod common;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A scratch folder (canonical), removed when dropped.
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("calc-files-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d.canonicalize().unwrap())
    }
    fn path(&self, rel: &str) -> PathBuf {
        self.0.join(rel)
    }
    fn write(&self, rel: &str, text: &str) -> PathBuf {
        let p = self.0.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, text).unwrap();
        p
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// calc run in `dir`.
fn calc_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_calc")).args(args).current_dir(dir).output().expect("calc runs")
}

fn err(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A line no real file holds: a file that must never be shown.
const SECRET: &str = "secret-line-that-must-not-be-shown";

/// imucal's Ferraris model with its recording at `path`, in `dir/m`.
fn ferraris_in(dir: &Dir, path: &str) -> PathBuf {
    let text = std::fs::read_to_string(common::root().join("models/peers/imucal_ferraris.cal")).unwrap();
    let from = "\"../../tests/data/imucal_ferraris/annotated_session.csv\"";
    assert!(text.contains(from), "the peer model names its recording as {from}");
    dir.write("m/model.cal", &text.replace(from, &format!("\"{path}\"")))
}

fn session() -> String {
    std::fs::read_to_string(common::root().join("tests/data/imucal_ferraris/annotated_session.csv")).unwrap()
}

#[test]
fn a_recording_outside_the_models_folder_is_refused_unless_named_on_the_command_line() {
    let dir = Dir::new("rec-outside");
    // A file outside the model's folder, which is not a recording at all.
    dir.write("secret.csv", &format!("{SECRET}\n{SECRET}\n"));
    ferraris_in(&dir, "../secret.csv");
    let o = calc_in(&dir.0, &["run", "m/model.cal"]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("recording `session`: `") && e.contains("is outside the model's folder"), "{e}");
    assert!(e.contains("m/model.cal:21:19"), "located at the path in the model: {e}");
    assert!(e.contains("--recording session=FILE"), "{e}");
    assert!(!e.contains(SECRET), "a file outside the folder is never shown: {e}");
    // Named on the command line, a file outside is read.
    dir.write("session.csv", &session());
    let o = calc_in(&dir.0, &["run", "m/model.cal", "--recording", "session=session.csv"]);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    // So does calc noise.
    let o = calc_in(&dir.0, &["noise", "m/model.cal"]);
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("is outside the model's folder"), "{}", err(&o));
}

#[test]
fn a_link_inside_the_folder_to_a_file_outside_is_refused() {
    let dir = Dir::new("rec-link");
    dir.write("secret.csv", &format!("{SECRET}\n"));
    ferraris_in(&dir, "passwd.csv");
    std::os::unix::fs::symlink(dir.path("secret.csv"), dir.path("m/passwd.csv")).unwrap();
    let o = calc_in(&dir.0, &["run", "m/model.cal"]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("is outside the model's folder"), "{e}");
    assert!(!e.contains(SECRET), "{e}");
    // The same with an absolute path.
    ferraris_in(&dir, &dir.path("secret.csv").display().to_string());
    let o = calc_in(&dir.0, &["run", "m/model.cal"]);
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(!err(&o).contains(SECRET), "{}", err(&o));
}

#[test]
fn a_marker_file_lets_a_project_keep_its_data_in_a_sibling_folder() {
    let dir = Dir::new("rec-marker");
    dir.write("data/session.csv", &session());
    ferraris_in(&dir, "../data/session.csv");
    let o = calc_in(&dir.0, &["run", "m/model.cal"]);
    assert_eq!(o.status.code(), Some(2), "without the marker: {}", err(&o));
    dir.write(calc::base::paths::DATA_ROOT_MARKER, "");
    let o = calc_in(&dir.0, &["run", "m/model.cal"]);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    // Imports stay confined to the root model's folder all the same.
    dir.write("lib.cal", "const k = 1\n");
    dir.write("m/imports.cal", "import \"../lib.cal\"\n");
    let o = calc_in(&dir.0, &["check", "m/imports.cal"]);
    assert_eq!(o.status.code(), Some(1), "{}", err(&o));
    assert!(err(&o).contains("`../lib.cal` is outside the model's folder"), "{}", err(&o));
}

#[test]
fn an_interval_file_outside_the_models_folder_is_refused() {
    let dir = Dir::new("iv-outside");
    let peers = common::root().join("models/peers");
    let text = std::fs::read_to_string(peers.join("mpu6050_tedaldi.cal")).unwrap();
    let data = "../../tests/data/mpu6050_tedaldi/";
    assert!(text.matches(data).count() == 2, "the peer model names its recording and intervals in {data}");
    std::fs::create_dir_all(dir.path("m")).unwrap();
    std::fs::copy(
        common::root().join("tests/data/mpu6050_tedaldi/example_data_calibration.csv"),
        dir.path("m/example_data_calibration.csv"),
    )
    .unwrap();
    std::fs::copy(peers.join("mpu6050_init.csv"), dir.path("m/mpu6050_init.csv")).unwrap();
    dir.write("expected_static_intervals.csv", &format!("{SECRET}\n"));
    let text = text
        .replace(&format!("{data}example_data_calibration.csv"), "example_data_calibration.csv")
        .replace(&format!("{data}expected_static_intervals.csv"), "../expected_static_intervals.csv");
    dir.write("m/model.cal", &text);
    let o = calc_in(&dir.0, &["run", "m/model.cal"]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("the intervals of `poses`: `") && e.contains("is outside the model's folder"), "{e}");
    assert!(e.contains("m/model.cal:38:"), "located at the path: {e}");
    assert!(!e.contains(SECRET), "{e}");
}

#[test]
fn a_calibration_files_model_must_be_a_cal_file_inside_its_folder_or_the_current_one() {
    let dir = Dir::new("cal-model");
    let session = dir.write("m/session.csv", &session());
    ferraris_in(&dir, "session.csv");
    let o = calc_in(&dir.0, &["run", "m/model.cal", "--save", "cal.json"]);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    let cal = std::fs::read_to_string(dir.path("cal.json")).unwrap();
    let named = "\"file\": \"m/model.cal\"";
    assert!(cal.contains(named), "the calibration file names its model as {named}: {cal}");
    dir.write("secret.cal", &format!("{SECRET}\n"));
    let outside = dir.path("secret.cal").display().to_string();
    for (file, why) in [
        ("/etc/passwd", "which is not a `.cal` file"),
        ("../secret.cal", "which is outside the current folder and the calibration file's folder"),
        (outside.as_str(), "which is outside the current folder and the calibration file's folder"),
    ] {
        let bad = cal.replace(named, &format!("\"file\": {file:?}"));
        let p = dir.write("m/bad.json", &bad);
        // The calibration file in `m/`, run from there: `../secret.cal`
        // is there, but outside both folders.
        let o = calc_in(&dir.path("m"), &["apply", p.to_str().unwrap(), session.to_str().unwrap()]);
        let e = err(&o);
        assert_eq!(o.status.code(), Some(64), "{file}: {e}");
        assert!(e.contains(why) && e.contains("pass --model FILE"), "{file}: {e}");
        assert!(!e.contains(SECRET) && !e.contains("root:"), "{file}: {e}");
    }
    // The model inside the calibration file's folder is found as saved.
    let o = calc_in(&dir.0, &["apply", "cal.json", "m/session.csv"]);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    // With --model, the model given is used.
    let o = calc_in(&dir.0, &["apply", "cal.json", "m/session.csv", "--model", "m/model.cal"]);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
}

#[test]
fn importing_a_fifo_a_device_or_a_folder_is_refused_without_opening_it() {
    let dir = Dir::new("import-fifo");
    let fifo = dir.path("pipe.cal");
    let made = Command::new("mkfifo").arg(&fifo).status().expect("mkfifo runs");
    assert!(made.success());
    std::fs::create_dir_all(dir.path("folder.cal")).unwrap();
    std::os::unix::fs::symlink("/dev/zero", dir.path("zero.cal")).unwrap();
    dir.write("m.cal", "import \"pipe.cal\"\nimport \"folder.cal\"\nconst k = 1\n");
    // A FIFO nobody writes to would block the read for ever: this returns
    // at all only because the file type is looked at first.
    let o = calc_in(&dir.0, &["check", "m.cal"]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("error[import]: `pipe.cal` is not a regular file (a FIFO)"), "{e}");
    assert!(e.contains("m.cal:1:1"), "{e}");
    assert!(e.contains("`folder.cal` is not a regular file (a folder)"), "{e}");
    assert!(e.contains("m.cal:2:1"), "{e}");
    // /dev/zero lies outside the folder: refused as such, before its type.
    dir.write("z.cal", "import \"zero.cal\"\n");
    let o = calc_in(&dir.0, &["check", "z.cal"]);
    assert_eq!(o.status.code(), Some(1), "{}", err(&o));
    assert!(err(&o).contains("`zero.cal` is outside the model's folder"), "{}", err(&o));
    // A device inside the folder (a link resolves out of it, so only the
    // root model can be one): named as the model, it is refused too.
    let o = calc_in(&dir.0, &["check", "/dev/null"]);
    assert_eq!(o.status.code(), Some(1), "{}", err(&o));
    assert!(err(&o).contains("`/dev/null` is not a regular file (a device)"), "{}", err(&o));
}

/// A chain of `n` files, `c0.cal` importing `c1.cal` ... the last declaring
/// a constant.
fn chain(dir: &Dir, n: usize) {
    for i in 0..n {
        let text = if i + 1 < n { format!("import \"c{}.cal\"\n", i + 1) } else { "const k = 1\n".to_string() };
        dir.write(&format!("c{i}.cal"), &text);
    }
}

#[test]
fn imports_nest_at_most_the_documented_depth() {
    let max = calc::lang::loader::MAX_IMPORT_DEPTH;
    assert_eq!(max, 64, "docs/security.md and docs/language.md say 64");
    let dir = Dir::new("import-depth");
    chain(&dir, max);
    let o = calc_in(&dir.0, &["check", "c0.cal"]);
    assert_eq!(o.status.code(), Some(0), "{max} files deep checks: {}", err(&o));
    chain(&dir, max + 1);
    let o = calc_in(&dir.0, &["check", "c0.cal"]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("error[import]: imports are nested more than 64 deep"), "{e}");
    assert!(e.contains(&format!("c{}.cal:1:1", max - 1)), "at the import of file {}: {e}", max + 1);
    assert_eq!(e.matches("error[").count(), 1, "one error, no false syntax error: {e}");
    // 5,000 deep (the reproduction, which gave a syntax error from
    // the parser's stack guard): the same one error.
    chain(&dir, 5000);
    let o = calc_in(&dir.0, &["check", "c0.cal"]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert_eq!(e.matches("error[").count(), 1, "{e}");
    assert!(e.contains("imports are nested more than 64 deep"), "{e}");
}

#[test]
fn calc_fmt_keeps_permissions_and_removes_its_own_stale_temporaries() {
    use std::os::unix::fs::PermissionsExt;
    let dir = Dir::new("fmt-mode");
    // A process id no process has: past Linux's largest pid_max (2^22).
    let dead = 4_194_305u32;
    let stale = format!(".b.cal.{dead}.5eed.0.tmp");
    dir.write(&stale, "half a file");
    let kept = ".b.cal.notours.tmp";
    dir.write(kept, "someone else's");
    for (name, mode) in [("a.cal", 0o600), ("b.cal", 0o755)] {
        let p = dir.write(name, "const   k=1\n");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
    }
    let o = calc_in(&dir.0, &["fmt", "a.cal", "b.cal"]);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    for (name, mode) in [("a.cal", 0o600), ("b.cal", 0o755)] {
        let p = dir.path(name);
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "const k = 1\n", "{name} was rewritten");
        assert_eq!(std::fs::metadata(&p).unwrap().permissions().mode() & 0o7777, mode, "{name}");
    }
    assert!(!dir.path(&stale).exists(), "the dead process's temporary of b.cal is removed");
    assert!(dir.path(kept).exists(), "a file of another name scheme is left alone");
}
