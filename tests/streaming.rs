//! Time series stream: the memory a run needs does not grow with the number
//! of samples. A counting allocator records the peak of live heap bytes
//! while the same model runs with 10 times more samples. Recordings are
//! read as streams too: what stays is the columns they feed, not the text.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// The tests share the allocator's counters: one measures at a time.
static SERIAL: Mutex<()> = Mutex::new(());

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static A: Counting = Counting;

const MODEL: &str = "
control phase : 1
param a = 0 show ppm
param b[c, s] = 0 show ppm
measure y : 1 = a + b[c] * cos(phase) + b[s] * sin(phase) noise 10 ppm at 1 Hz
stage fit over t in 0 s .. SPAN step 1 s {
  control phase = 1e-3 rad/s * t
  observe y
  estimate a, b
  solve kalman
}
stage again over t in 0 s .. SPAN step 1 s {
  control phase = 1e-3 rad/s * t
  observe y
  estimate a, b
  solve lsq
}
simulate {
  truth a = 5 ppm
  truth b = [1, -2] ppm
}
";

/// Peak live heap bytes during a run with `n` samples per stage (every
/// pass simulated again if `stream`), and its result.
fn peak_of(n: usize, stream: bool) -> (usize, calc::engine::pipeline::RunResult) {
    let text = MODEL.replace("SPAN", &format!("{} s", n - 1));
    let l = calc::lang::loader::load_str("stream.cal", &text, std::path::Path::new("."));
    let m = l.result.expect("checks");
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let opts = calc::engine::pipeline::Options { stream_series: stream, ..Default::default() };
    let r = calc::engine::pipeline::run(&m, &opts).expect("runs");
    assert!(r.ok());
    assert_eq!(r.stages[0].n_rows, n);
    (PEAK.load(Ordering::Relaxed) - base, r)
}

fn peak(n: usize) -> usize {
    peak_of(n, true).0
}

#[test]
fn memory_does_not_grow_with_the_sample_count() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // A first run pays for one-time allocations (thread pools, caches).
    peak(2_000);
    let small = peak(20_000);
    let large = peak(200_000);
    // A stored time series would need at least 200000 x 8 bytes more.
    eprintln!("peak live heap: {small} B for 20 000 samples, {large} B for 200 000");
    assert!(large < small + 100_000, "peak {small} B for 20 000 samples, {large} B for 200 000");
}

/// By default a series that fits in `KEPT_BYTES` keeps its first pass's
/// samples for the later passes: the same results to the bit as
/// simulating every pass again, for the memory of the samples (one
/// component of 8 bytes each) and no more; a longer series is simulated on
/// every pass, in the memory of a short one.
#[test]
fn a_series_kept_for_later_passes_gives_the_streamed_results_in_bounded_memory() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    peak(2_000);
    let n = 200_000;
    let (streamed, a) = peak_of(n, true);
    let (kept, b) = peak_of(n, false);
    for (x, y) in a.stages.iter().zip(&b.stages) {
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x.values), bits(&y.values), "stage {}", x.stage);
        let cov = |s: &calc::engine::pipeline::StageResult| s.report().covariance.clone().map(|c| bits(&c));
        assert_eq!(cov(x), cov(y), "stage {}", x.stage);
    }
    eprintln!("peak live heap for {n} samples: {streamed} B streamed, {kept} B kept");
    // The samples' 8 bytes each, give or take what is live at the two
    // peaks besides them.
    assert!(kept > streamed + 7 * n, "kept {kept} B, streamed {streamed} B");
    assert!(kept < streamed + 8 * n + 200_000, "kept {kept} B, streamed {streamed} B");
    let long = calc::engine::data::KEPT_BYTES / 8 + 1;
    let (over, _) = peak_of(long, false);
    let small = peak(20_000);
    assert!(over < small + 100_000, "{over} B for {long} samples, {small} B for 20 000 streamed");
}

/// Two stages on one noise stream (`simulate { stream fit }`) with the same
/// sensor model and grid read the same samples: the first keeps them (it
/// would stream them, reading them once) and the second reads them instead
/// of simulating them again. The results are those of simulating both, to
/// the bit, and the memory that of one copy of the samples.
#[test]
fn stages_on_one_stream_simulate_it_once() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let n = 200_000;
    let text = MODEL
        .replace("SPAN", &format!("{} s", n - 1))
        .replace("  solve lsq\n", "  solve lsq\n  simulate { stream fit }\n");
    let l = calc::lang::loader::load_str("shared.cal", &text, std::path::Path::new("."));
    let m = l.result.expect("checks");
    // A runner that has run once, as in Monte Carlo: it knows that its
    // stages are affine and read their samples once. Measured on a fork
    // of it (its compiled problems, none of the vectors it keeps for its
    // next run's samples), so that the peak counts the samples' memory.
    let mut runner = calc::engine::pipeline::Runner::new(&m);
    let mut measure = |stream: bool| {
        let opts = calc::engine::pipeline::Options { stream_series: stream, ..Default::default() };
        runner.run(&opts).expect("runs");
        let mut fork = runner.fork();
        let base = LIVE.load(Ordering::Relaxed);
        PEAK.store(base, Ordering::Relaxed);
        let r = fork.run(&opts).expect("runs");
        assert!(r.ok());
        (PEAK.load(Ordering::Relaxed) - base, r)
    };
    let (streamed, a) = measure(true);
    let (shared, b) = measure(false);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (x, y) in a.stages.iter().zip(&b.stages) {
        assert_eq!(bits(&x.values), bits(&y.values), "stage {}", x.stage);
        assert_eq!(x.verdict().chi2.to_bits(), y.verdict().chi2.to_bits(), "stage {}", x.stage);
    }
    // With noise-free targets (as in Monte Carlo), the targets read the
    // noisy run's values before their noise: the same targets as
    // simulating them again.
    let mut targets = |stream: bool| {
        let opts = calc::engine::pipeline::Options { stream_series: stream, targets: vec![0, 1], ..Default::default() };
        runner.run(&opts).expect("runs")
    };
    let (a, b) = (targets(true), targets(false));
    for (x, y) in a.stages.iter().zip(&b.stages) {
        assert_eq!(bits(&x.values), bits(&y.values), "stage {}", x.stage);
        let (tx, ty) = (x.target.as_ref().expect("a target"), y.target.as_ref().expect("a target"));
        assert_eq!(bits(tx), bits(ty), "stage {}'s target", x.stage);
    }
    // The same stream: both stages estimate from the same samples, so
    // their estimates agree (a Kalman filter without process noise and
    // least squares give the same solution to rounding).
    for (x, y) in b.stages[0].values.iter().zip(&b.stages[1].values) {
        assert!((x - y).abs() <= 1e-12, "{x} vs {y}");
    }
    eprintln!("peak live heap for {n} samples: {streamed} B streamed, {shared} B shared");
    // What is shared is what determines the samples: the sensor model
    // with its truth, the stream, the noise and the grid.
    use calc::base::noise::Stream;
    use calc::engine::data::{SimSpec, SimulatedSeries};
    let key = |stage: &str, truth: f64, stream: u64, noisy: bool| {
        let mut spec = SimSpec {
            truth: m.simulate.truth.clone(),
            stream: Stream { seed: 1, stage: stream, trial: 0, pass: 0 },
            offsets: vec![0.0; m.controls.len()],
            noisy,
        };
        spec.truth[0] = truth;
        SimulatedSeries::new(&m, m.stage(stage).map(|s| &m.stages[s]).expect("stage"), &spec).expect("series").key()
    };
    let t = m.simulate.truth[0];
    assert!(key("fit", t, 0, true) == key("again", t, 0, true), "the same samples");
    assert!(key("fit", t, 0, true) != key("again", t + 1e-9, 0, true), "another truth");
    assert!(key("fit", t, 0, true) != key("again", t, 1, true), "another stream");
    assert!(key("fit", t, 0, true) != key("again", t, 0, false), "without noise");
    assert!(shared > streamed + 7 * n, "shared {shared} B, streamed {streamed} B: the first stage kept nothing");
    assert!(shared < streamed + 8 * n + 200_000, "shared {shared} B, streamed {streamed} B: more than one copy");
}

/// A noisy series asked to keep its noise-free values hands them over
/// under the noise-free series' key, equal bit for bit to what that series
/// simulates (the noise is added to them).
#[test]
fn a_noisy_series_keeps_the_noise_free_values_it_adds_noise_to() {
    use calc::base::noise::Stream;
    use calc::engine::data::{Row, RowSource, SimSpec, SimulatedSeries};
    let text = MODEL.replace("SPAN", "999 s");
    let l = calc::lang::loader::load_str("clean.cal", &text, std::path::Path::new("."));
    let m = l.result.expect("checks");
    let stage = &m.stages[0];
    let spec = |noisy: bool| SimSpec {
        truth: m.simulate.truth.clone(),
        stream: Stream { seed: 7, stage: 0, trial: 3, pass: 0 },
        offsets: vec![0.0; m.controls.len()],
        noisy,
    };
    let read = |s: &mut SimulatedSeries| {
        let mut row = Row::default();
        (0..s.len())
            .flat_map(|k| {
                s.fill(k, &mut row);
                row.data.clone()
            })
            .collect::<Vec<f64>>()
    };
    let mut noisy = SimulatedSeries::new(&m, stage, &spec(true)).expect("series").streaming().keeping_clean();
    let mut clean = SimulatedSeries::new(&m, stage, &spec(false)).expect("series");
    let noisy_rows = read(&mut noisy);
    let clean_rows = read(&mut clean);
    assert_ne!(noisy_rows, clean_rows, "the noise is there");
    let kept = noisy.kept_series();
    assert_eq!(kept.len(), 1, "streamed: only the noise-free values are kept");
    let (key, values) = &kept[0];
    assert!(*key == clean.key() && !key.is_noisy());
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(values), bits(&clean_rows));
    // Read out of order, nothing is kept.
    let mut shuffled = SimulatedSeries::new(&m, stage, &spec(true)).expect("series").keeping_clean();
    let mut row = Row::default();
    shuffled.fill(5, &mut row);
    shuffled.fill(0, &mut row);
    assert!(shuffled.kept_series().is_empty());
}

/// A recording of 10 columns of which the model reads one, at 100 Hz.
const RECORDING: &str = "
measure y : 1
recording r PATH {
  columns a, b, c, d, e, f, g, h, i, j
  rate 100 Hz
  data y = c
}
";

/// Peak live heap bytes while loading a recording of `n` samples, and the
/// file's size.
fn recording_peak(n: usize) -> (usize, usize) {
    let dir = std::env::temp_dir().join(format!("calc-streaming-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("rec{n}.txt"));
    let mut text = String::new();
    for k in 0..n {
        text.push_str(&format!("{k}.125 -1234.5 {k}.5 0.000123 98765.25 7.75 -0.5 33.0625 12345.5 -9.80665\n"));
    }
    std::fs::write(&path, &text).unwrap();
    let model = RECORDING.replace("PATH", &format!("{:?}", path.to_str().unwrap()));
    let l = calc::lang::loader::load_str("rec.cal", &model, std::path::Path::new("."));
    let m = l.result.expect("checks");
    let mut sources = calc::base::source::Sources::new();
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let s = calc::engine::recording::load(&m, 0, &path, &mut sources).expect("reads");
    let peak = PEAK.load(Ordering::Relaxed) - base;
    assert_eq!(s.len, n);
    // Sample 7's value of column `c` is 7.5, read as is (unit 1).
    assert_eq!(s.value(0, 0, 7), Some(7.5));
    assert!(sources.is_empty(), "a recording read without error is not kept as text");
    drop(s);
    let _ = std::fs::remove_file(&path);
    (peak, text.len())
}

#[test]
fn a_recording_keeps_its_columns_not_its_text() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    recording_peak(1_000);
    let (small, small_text) = recording_peak(20_000);
    let (large, large_text) = recording_peak(200_000);
    eprintln!("peak live heap: {small} B for a {small_text} B recording, {large} B for {large_text} B");
    // Kept per sample: column `c` and the time from the rate, 8 bytes
    // each, at most 3 times that while a vector grows (the old and the new
    // buffer): 48 bytes. A line of text is about 80 bytes, so holding the
    // text would cost at least that per sample.
    let per_sample = (large - small) / (200_000 - 20_000);
    let text_per_sample = (large_text - small_text) / (200_000 - 20_000);
    assert!(text_per_sample > 70, "{text_per_sample} B per line");
    assert!(per_sample <= 48, "{per_sample} B per sample kept (text: {text_per_sample} B per line)");
}

/// A schedule stage whose `repeat` adjusts control `u`, then a time series
/// of two passes that reads `u` moved by that offset.
const REPEATED: &str = "
control u : 1
param a = 0 show ppm
param e = 0
measure y : 1 = a + 1e-3 * sin(u + e) noise 10 ppm at 1 Hz
schedule pts (u) dwell 10 s { p1: 0  p2: 1  p3: 2  p4: 3 }
stage level on pts {
  observe y
  estimate a, e
  repeat at most 3 until abs(e) < 0.01 {
    adjust u by -e
  }
}
stage fit over t in 0 s .. SPAN step 1 s {
  control u = 2e-3 rad/s * t
  observe y
  estimate a
  solve lsq
  repeat at most 2 until abs(a) < 0 {
  }
}
simulate {
  truth a = 5 ppm
  truth e = 0.05
}
";

fn repeated(n: usize) -> calc::lang::model::Model {
    let text = REPEATED.replace("SPAN", &format!("{} s", n - 1));
    calc::lang::loader::load_str("repeated.cal", &text, std::path::Path::new(".")).result.expect("checks")
}

/// `calc simulate`'s CSV of stage `fit`, and its plots: (from the kept
/// rows, streamed from the series made again).
fn kept_and_streamed(m: &calc::lang::model::Model) -> ((String, String), (Vec<String>, Vec<String>)) {
    use calc::engine::pipeline::{Options, run};
    let si = m.stage("fit").unwrap();
    let stage = &m.stages[si];
    let kept = Options { last: Some(si), keep_rows: true, ..Options::default() };
    let r = run(m, &kept).expect("runs");
    assert_eq!(r.stages[0].passes.len(), 2, "the first stage adjusts u once");
    assert_eq!(r.stages[1].passes.len(), 2, "the series has two passes");
    let tables: Vec<calc::engine::data::Table> = r.stages[1].passes.iter().filter_map(|p| p.rows.clone()).collect();
    let csv_kept = calc::engine::datafile::write_csv(m, stage, &tables);
    let t = calc::study::residuals::stage_residuals(m, &r, si).expect("residuals");
    let svg_kept: Vec<String> = calc::out::plot::render(m, &t).expect("plots").into_iter().map(|s| s.text).collect();

    let streamed = Options { last: Some(si), ..Options::default() };
    let r = run(m, &streamed).expect("runs");
    assert!(r.stages[1].passes.iter().all(|p| p.rows.is_none()));
    let mut series = calc::engine::replay::passes(m, &r, si, &streamed).expect("replays").expect("a series");
    let mut csv = Vec::new();
    calc::engine::datafile::write_series(m, stage, &mut series, &mut csv).expect("writes");
    let mut last = series.pop().unwrap();
    let n = calc::engine::data::RowSource::len(&last);
    let mut reduced: Option<calc::out::decimate::Series> = None;
    calc::study::residuals::stream_residuals(m, &r, si, &mut last, &mut |chunk| {
        reduced.get_or_insert_with(|| calc::out::decimate::Series::new(chunk, n)).push(chunk);
    })
    .expect("residuals");
    let mut reduced = reduced.expect("rows");
    reduced.finish();
    let svg: Vec<String> =
        calc::out::plot::render_series(m, &reduced).expect("plots").into_iter().map(|s| s.text).collect();
    ((csv_kept, String::from_utf8(csv).unwrap()), (svg_kept, svg))
}

#[test]
fn simulate_and_plot_stream_what_they_wrote_of_the_kept_rows() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // 2,000 samples are drawn whole, 5,000 in buckets (more than 2 x 1,500):
    // the streamed series, made again from the run's result with the
    // offsets the first stage left, writes and draws byte for byte what the
    // kept rows did.
    for n in [2_000, 5_000] {
        let ((csv_kept, csv), (svg_kept, svg)) = kept_and_streamed(&repeated(n));
        assert_eq!(csv.lines().count(), 1 + 2 * n);
        assert!(csv == csv_kept, "the streamed CSV differs ({n} samples)");
        assert_eq!(svg.len(), 2);
        assert!(svg == svg_kept, "the streamed plots differ ({n} samples)");
    }
}

/// Peak live heap bytes while stage `fit` of [`REPEATED`] with `n` samples
/// runs, is made again, written as CSV and reduced for its plot.
fn stream_peak(n: usize) -> usize {
    use calc::engine::pipeline::{Options, run};
    let m = repeated(n);
    let si = m.stage("fit").unwrap();
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let opts = Options { last: Some(si), stream_series: true, ..Options::default() };
    let r = run(&m, &opts).expect("runs");
    let mut series = calc::engine::replay::passes(&m, &r, si, &opts).unwrap().unwrap();
    calc::engine::datafile::write_series(&m, &m.stages[si], &mut series, &mut std::io::sink()).unwrap();
    let mut last = series.pop().unwrap();
    let mut reduced = None;
    calc::study::residuals::stream_residuals(&m, &r, si, &mut last, &mut |chunk| {
        reduced.get_or_insert_with(|| calc::out::decimate::Series::new(chunk, n)).push(chunk);
    })
    .unwrap();
    let mut reduced = reduced.unwrap();
    reduced.finish();
    calc::out::plot::render_series(&m, &reduced).unwrap();
    PEAK.load(Ordering::Relaxed) - base
}

#[test]
fn simulate_and_plot_memory_does_not_grow_with_the_sample_count() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    stream_peak(2_000);
    let small = stream_peak(20_000);
    let large = stream_peak(200_000);
    // Kept rows cost hundreds of bytes each: 180,000 more would be tens of
    // megabytes. The reduction holds at most a few thousand points.
    eprintln!("peak live heap: {small} B for 20 000 samples, {large} B for 200 000");
    assert!(large < small + 200_000, "peak {small} B for 20 000 samples, {large} B for 200 000");
}

#[test]
fn simulate_and_plot_of_two_million_samples_run_in_100_mb() {
    // The figures: 922 MB and 727 MB for 2,000,000 samples, and a
    // refusal past 1,000,000. Under an address-space limit of 100 MB
    // (prlimit), in a folder of their own.
    let Some(prlimit) = ["/usr/bin/prlimit", "/bin/prlimit"].into_iter().find(|p| std::path::Path::new(p).exists())
    else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("calc-streaming-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("m.cal"), MODEL.replace("SPAN", "1999999 s")).unwrap();
    let calc = |args: &[&str], stdout: std::process::Stdio| {
        std::process::Command::new(prlimit)
            .arg("--as=100000000")
            .arg("--")
            .arg(env!("CARGO_BIN_EXE_calc"))
            .args(args)
            .current_dir(&dir)
            .stdout(stdout)
            .output()
            .expect("calc runs")
    };
    let csv = std::fs::File::create(dir.join("out.csv")).unwrap();
    let o = calc(&["simulate", "m.cal", "--stage", "fit"], csv.into());
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(dir.join("out.csv")).unwrap();
    assert_eq!(text.lines().count(), 2_000_001);
    assert!(text.starts_with("t (s),y (1),sigma y (1)\n0.0,"), "{}", &text[..80]);
    drop(text);
    let o = calc(&["plot", "m.cal", "--stage", "fit", "--out", "plots"], std::process::Stdio::piped());
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let svg = std::fs::read_to_string(dir.join("plots/fit_residuals.svg")).unwrap();
    assert!(svg.contains("2000000 samples") && svg.contains("min and max of each 1334 samples"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_reads_a_data_file_in_place() {
    // The run used to copy a data file's rows before solving on them (1
    // million rows of three columns: 462 MB, half of it the copy). Now
    // what it allocates beyond the rows it is given does not grow with
    // them: 200,000 rows are tens of megabytes, the run's own peak far less.
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let n = 200_000;
    let text = MODEL.replace("SPAN", &format!("{} s", n - 1));
    let m = calc::lang::loader::load_str("data.cal", &text, std::path::Path::new(".")).result.expect("checks");
    let si = m.stage("fit").unwrap();
    let r = calc::engine::pipeline::run(
        &m,
        &calc::engine::pipeline::Options { last: Some(si), keep_rows: true, ..Default::default() },
    )
    .expect("runs");
    let tables: Vec<calc::engine::data::Table> = r.stages[0].passes.iter().filter_map(|p| p.rows.clone()).collect();
    drop(r);
    let data: std::collections::HashMap<usize, Vec<calc::engine::data::Table>> = [(si, tables)].into();
    let opts = calc::engine::pipeline::Options { last: Some(si), data, ..Default::default() };
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let r = calc::engine::pipeline::run(&m, &opts).expect("runs");
    let peak = PEAK.load(Ordering::Relaxed) - base;
    assert_eq!(r.stages[0].n_rows, n);
    eprintln!("the run's peak beyond {n} rows of data: {peak} B");
    assert!(peak < 2_000_000, "the run allocated {peak} B beyond {n} rows");
}
