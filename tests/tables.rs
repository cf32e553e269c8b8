//! Tabular input through the command line: data files, recordings and
//! interval files share one reader (`calc::base::table`), which accepts a
//! UTF-8 byte order mark, CRLF line ends and RFC 4180 quoted fields, and
//! locates errors in large files by line and column.

mod common;
use common::{calc, stderr, stdout};
use serde_json::Value;
use std::io::Write;
use std::path::PathBuf;
use std::process::Output;

/// A scratch folder, removed when dropped.
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("calc-tables-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
    fn write(&self, name: &str, bytes: &[u8]) -> String {
        let p = self.0.join(name);
        std::fs::write(&p, bytes).unwrap();
        p.to_str().unwrap().to_string()
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

const BOM: &str = "\u{feff}";
const REF: &str = "models/space_stable_18pos.cal";
const MPU: &str = "models/peers/mpu6050_tedaldi.cal";
const MPU_DATA: &str = "tests/data/mpu6050_tedaldi/example_data_calibration.csv";
const MPU_INTERVALS: &str = "tests/data/mpu6050_tedaldi/expected_static_intervals.csv";

/// Every field of a comma-separated line quoted.
fn quote_all(line: &str) -> String {
    line.split(',').map(|f| format!("\"{f}\"")).collect::<Vec<_>>().join(",")
}

fn crlf(text: &str) -> String {
    text.replace('\n', "\r\n")
}

/// The estimates of a JSON run report: (name, value, sigma) of every stage.
fn estimates(o: &Output) -> Vec<(String, Value, Value)> {
    assert_eq!(o.status.code(), Some(0), "{}", stderr(o));
    let v: Value = serde_json::from_str(&stdout(o)).unwrap();
    let mut out = Vec::new();
    for st in v["stages"].as_array().unwrap() {
        for p in st["params"].as_array().unwrap() {
            out.push((p["name"].to_string(), p["value_si"].clone(), p["sigma_si"].clone()));
        }
    }
    assert!(!out.is_empty());
    out
}

#[test]
fn a_data_file_with_bom_crlf_and_quotes_reads_as_the_plain_one() {
    let o = calc(&["simulate", REF, "--stage", "coarse"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let csv = stdout(&o);
    // The same text with a byte order mark, CRLF line ends, every header
    // name quoted and every field of the first data row quoted: the same
    // decimal strings, so bit for bit the same numbers.
    let mut lines: Vec<String> = csv.lines().map(str::to_string).collect();
    lines[0] = quote_all(&lines[0]);
    lines[1] = quote_all(&lines[1]);
    let dressed = format!("{BOM}{}", crlf(&(lines.join("\n") + "\n")));
    assert!(dressed.starts_with("\u{feff}\"pass\",\"label\",\"t1 (rad)\""), "{}", &dressed[..40]);
    let dir = Dir::new("data");
    let plain = dir.write("plain.csv", csv.as_bytes());
    let dressed = dir.write("dressed.csv", dressed.as_bytes());
    let run = |f: &str| calc(&["run", REF, "--stage", "coarse", "--format", "json", "--data", &format!("coarse={f}")]);
    assert_eq!(estimates(&run(&plain)), estimates(&run(&dressed)));
}

#[test]
fn a_bom_does_not_shift_the_columns_of_the_first_line() {
    let dir = Dir::new("bomcol");
    let f = dir.write("bom.csv", format!("{BOM}label,N[q] (m/s^2),N[y] (m/s^2),N[z] (m/s^2)\n1,0,0,0\n").as_bytes());
    let o = calc(&["run", REF, "--stage", "coarse", "--data", &format!("coarse={f}")]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    // `N[q]` is ignored with a warning (and a did-you-mean); the missing
    // `N[x]` is the error.
    assert!(e.contains("warning[data]: column `N[q]` is ignored"), "{e}");
    assert!(e.contains("did you mean `N[x]`?"), "{e}");
    assert!(e.contains("missing column `N[x]`"), "{e}");
    // `label,` is 6 characters: `N[q]` starts in column 7, the BOM is not
    // counted, and the line is shown without it.
    assert!(e.contains("bom.csv:1:7"), "{e}");
    assert!(e.contains("1 │ label,N[q]"), "{e}");
    // A quoted cell is located with its quotes: `"abc"` starts after `1,`.
    let f = dir.write("quoted.csv", b"label,N[x] (m/s^2),N[y] (m/s^2),N[z] (m/s^2)\r\n1,\"abc\",0,0\r\n");
    let o = calc(&["run", REF, "--stage", "coarse", "--data", &format!("coarse={f}")]);
    let e = stderr(&o);
    assert!(e.contains("`abc` is not a number"), "{e}");
    assert!(e.contains("quoted.csv:2:3"), "{e}");
    assert!(e.contains("  ^^^^^ expected a number"), "{e}");
}

/// The MPU-6050 model with its recording and interval file replaced.
fn mpu_model(dir: &Dir, recording: &str, intervals: &str) -> String {
    let text = std::fs::read_to_string(common::root().join(MPU)).unwrap();
    let text = text
        .replace("\"../../tests/data/mpu6050_tedaldi/example_data_calibration.csv\"", &format!("{recording:?}"))
        .replace("\"../../tests/data/mpu6050_tedaldi/expected_static_intervals.csv\"", &format!("{intervals:?}"))
        .replace("\"mpu6050_init.csv\"", "\"init.csv\"");
    // A copy beside the model: a model reads no file outside its folder.
    std::fs::copy(common::root().join("models/peers/mpu6050_init.csv"), dir.0.join("init.csv")).unwrap();
    assert!(text.contains(recording) && text.contains(intervals), "the model's paths changed");
    dir.write("mpu.cal", text.as_bytes())
}

#[test]
fn a_recording_and_interval_file_with_bom_crlf_and_quotes_read_as_the_plain_ones() {
    let dir = Dir::new("rec");
    let data = std::fs::read_to_string(common::root().join(MPU_DATA)).unwrap();
    let intervals = std::fs::read_to_string(common::root().join(MPU_INTERVALS)).unwrap();
    // The header is line 5 (after the 4 skipped lines): quote its names.
    let mut lines: Vec<String> = data.lines().map(str::to_string).collect();
    assert_eq!(lines[4], "ax,ay,az,gx,gy,gz");
    lines[4] = quote_all(&lines[4]);
    lines[5] = quote_all(&lines[5]);
    let rec = dir.write("rec.csv", format!("{BOM}{}", crlf(&(lines.join("\n") + "\n"))).as_bytes());
    let iv = dir.write("iv.csv", format!("{BOM}{}", crlf(&intervals)).as_bytes());
    let dressed = mpu_model(&dir, &rec, &iv);
    let a = calc(&["run", MPU, "--format", "json"]);
    let b = calc(&["run", &dressed, "--format", "json"]);
    assert_eq!(estimates(&a), estimates(&b));
}

#[test]
fn an_error_deep_in_a_large_recording_is_located() {
    let dir = Dir::new("large");
    // 4 lines that `skip 4` drops, the header, then 100 000 samples; with a
    // byte order mark and CRLF line ends.
    let n = 100_000;
    let bad = 76_543;
    let mut text =
        format!("{BOM}Fs,100\r\nLogging Type,0\r\nInitialization time,36.5\r\nWaiting time,3\r\nax,ay,az,gx,gy,gz\r\n");
    for k in 0..n {
        text.push_str(if k == bad { "1,2,x,4,5,6\r\n" } else { "1,2,3,4,5,6\r\n" });
    }
    let big = dir.write("big.csv", text.as_bytes());
    let o = calc(&["run", MPU, "--recording", &format!("mpu={big}")]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    // Sample k (from 0) is on line 4 + 1 + k + 1; `1,2,` is 4 characters,
    // so `x` is in column 5.
    let line = 4 + 1 + bad + 1;
    assert!(e.contains("`x` is not a measurement (column `az`)"), "{e}");
    assert!(e.contains(&format!("big.csv:{line}:5")), "{e}");
    assert!(e.contains(&format!("{line} │ 1,2,x,4,5,6")), "{e}");
    assert!(e.contains("^ expected a finite number"), "{e}");
    assert_eq!(e.matches("error[").count(), 1, "{e}");
}

#[test]
fn an_error_deep_in_a_large_gzip_whitespace_recording_is_located() {
    let dir = Dir::new("largegz");
    // imu_tk's recording layout: no header (`columns t, x, y, z`), fields
    // apart by runs of spaces, gzip-compressed.
    let n = 60_000;
    let bad = 54_321;
    let mut text = String::new();
    for k in 0..n {
        let y = if k == bad { "-" } else { "3.3e+04" };
        text.push_str(&format!("   {:.2}   3.3e+04   {y}   3.6e+04\n", k as f64 * 0.01));
    }
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    gz.write_all(text.as_bytes()).unwrap();
    let big = dir.write("big.txt.gz", &gz.finish().unwrap());
    let o = calc(&["run", "models/peers/imu_tk.cal", "--recording", &format!("xsens={big}")]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    // Sample k is on line k + 1. Its time is written `543.21` (6
    // characters): 3 spaces, the time, 3 spaces, `3.3e+04` (7), 3 spaces
    // put `y` in column 3 + 6 + 3 + 7 + 3 + 1 = 23.
    let line = bad + 1;
    assert!(e.contains("`-` is not a measurement (column `y`)"), "{e}");
    assert!(e.contains(&format!("big.txt.gz:{line}:23")), "{e}");
    assert_eq!(e.matches("error[").count(), 1, "{e}");
}

#[test]
fn a_recording_with_a_line_over_a_mebibyte_is_refused_before_it_is_held() {
    // What `/dev/zero` or a binary file looks like to a line reader: one
    // line without end. 2 MiB of digits here, past the 1 MiB limit.
    let dir = Dir::new("longline");
    let rec = dir.write("rec.csv", &vec![b'7'; 2 << 20]);
    let iv = dir.write("iv.csv", b"0, 1\n");
    let model = mpu_model(&dir, &rec, &iv);
    let o = calc(&["run", &model]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("line 1 is longer than 1 MiB: not a table"), "{}", stderr(&o));
}

#[test]
fn an_error_deep_in_a_large_recording_shows_its_line_and_number() {
    // Over the 1 MiB up to which a file is shown whole: the diagnostic reads
    // the lines around the error again, and numbers them as in the file.
    let dir = Dir::new("deep");
    let mut text = String::from("ax,ay,az,gx,gy,gz\n");
    for i in 0..120_000 {
        text.push_str(if i == 100_000 { "1,2,oops,4,5,6\n" } else { "1,2,3,4,5,6\n" });
    }
    assert!(text.len() > 1 << 20);
    let rec = dir.write("rec.csv", format!("a\nb\nc\nd\n{text}").as_bytes());
    let iv = dir.write("iv.csv", b"0, 1\n");
    let model = mpu_model(&dir, &rec, &iv);
    let o = calc(&["run", &model]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    // 4 skipped lines, the header, then 100,000 good rows: line 100,006.
    assert!(e.contains("rec.csv:100006:5"), "{e}");
    assert!(e.contains("100006 │ 1,2,oops,4,5,6"), "{e}");
}
