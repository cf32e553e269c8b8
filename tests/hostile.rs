//! Small hostile files through the binary, under a memory limit (issue
//! 14): a gzip bomb of newlines as a data file and as a recording, a
//! recording that is a link to `/dev/zero`, a data file whose pass number
//! is 1e15. Each must end with its error, read from a file at most a few
//! megabytes in, where holding what the file expands to would need
//! gigabytes. The limit is on the address space (`prlimit --as`): an
//! allocation past it aborts the process, which is the failure these
//! catch. Time is not asserted; the figures (under 0.1 s each) are in
//! docs/security.md.
//!
//! calc runs in a temporary folder of its own, never in the repository.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The address space calc may use: the binary, its threads' stacks and
/// what it reads. 100 MB is the bound.
const LIMIT: u64 = 100_000_000;

/// A fresh folder for one test.
fn folder(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("calc-hostile-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs calc under the memory limit in `dir`.
fn calc_limited(dir: &Path, args: &[&str]) -> Output {
    let prlimit = ["/usr/bin/prlimit", "/bin/prlimit"].into_iter().find(|p| Path::new(p).exists());
    let mut cmd = match prlimit {
        Some(p) => {
            let mut c = Command::new(p);
            c.arg(format!("--as={LIMIT}")).arg("--").arg(env!("CARGO_BIN_EXE_calc"));
            c
        }
        // Without prlimit the errors are still checked, not the memory.
        None => Command::new(env!("CARGO_BIN_EXE_calc")),
    };
    cmd.args(args).current_dir(dir).output().expect("calc runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A time series of one channel, for data files.
const SERIES: &str = "control u : 1
param a = 0
measure y : 1 = a * u + a noise 1 at 1 Hz
stage fit over t in 0 s .. 10 s step 1 s {
  control u = 1e-6 rad/s * t
  observe y
  estimate a
}
simulate {
  truth a = 1
}
";

/// A recording of two columns without a header.
const RECORDING: &str = "measure y : 1
recording r \"rec.txt\" {
  columns a, b
  rate 100 Hz
  data y = b
}
";

/// `head` followed by 2^30 newlines, gzip-compressed (about 1 MB).
fn newline_bomb(path: &Path, head: &str) {
    let file = std::fs::File::create(path).unwrap();
    let mut gz = flate2::write::GzEncoder::new(std::io::BufWriter::new(file), flate2::Compression::fast());
    gz.write_all(head.as_bytes()).unwrap();
    let chunk = vec![b'\n'; 1 << 20];
    for _ in 0..1024 {
        gz.write_all(&chunk).unwrap();
    }
    gz.finish().unwrap().flush().unwrap();
}

#[test]
fn a_gzip_bomb_of_newlines_is_refused_as_a_data_file_and_a_recording() {
    let dir = folder("bomb");
    std::fs::write(dir.join("m.cal"), SERIES).unwrap();
    std::fs::write(dir.join("r.cal"), RECORDING).unwrap();
    newline_bomb(&dir.join("bomb.csv.gz"), "t (s),y (1)\n");
    newline_bomb(&dir.join("rec.txt.gz"), "");
    assert!(std::fs::metadata(dir.join("bomb.csv.gz")).unwrap().len() < 8 << 20);

    let o = calc_limited(&dir, &["run", "m.cal", "--data", "fit=bomb.csv.gz"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("cannot read data file `bomb.csv.gz`: lines 2 to 1000002 are blank or comment"), "{err}");

    let o = calc_limited(&dir, &["noise", "r.cal", "--recording", "r=rec.txt.gz"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("from rec.txt.gz: lines 1 to 1000001 are blank"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_link_to_dev_zero_is_refused_at_its_first_line() {
    let dir = folder("zero");
    std::fs::write(dir.join("m.cal"), SERIES).unwrap();
    std::fs::write(dir.join("r.cal"), RECORDING).unwrap();
    std::os::unix::fs::symlink("/dev/zero", dir.join("zero.txt")).unwrap();
    for args in [&["noise", "r.cal", "--recording", "r=zero.txt"][..], &["run", "m.cal", "--data", "fit=zero.txt"]] {
        let o = calc_limited(&dir, args);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains("zero.txt") && err.contains("line 1 is longer than 1 MiB"), "{args:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_pass_number_of_1e15_is_refused_before_any_table_is_made() {
    let dir = folder("pass");
    std::fs::write(dir.join("m.cal"), SERIES).unwrap();
    std::fs::write(dir.join("pass.csv"), "t (s),y (1),pass\n0,1,1e15\n").unwrap();
    let o = calc_limited(&dir, &["run", "m.cal", "--data", "fit=pass.csv"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("pass 1e15 is beyond the 1 pass(es) of stage `fit`"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_data_file_wrong_on_every_line_stops_after_its_first_errors() {
    // 1,000,000 rows of two empty fields where three are expected: each
    // is an error, and each error of a file this large reads it again to
    // show its line. The first 100 are reported.
    let dir = folder("errors");
    std::fs::write(dir.join("m.cal"), SERIES).unwrap();
    let mut text = String::from("t (s),y (1),sigma y (1)\n");
    text.push_str(&",\n".repeat(1_000_000));
    std::fs::write(dir.join("bad.csv"), text).unwrap();
    let o = calc_limited(&dir, &["run", "m.cal", "--data", "fit=bad.csv"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.matches("2 values, expected 3").count(), 100, "{err}");
    assert!(err.contains("reading stopped after 100 errors"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
