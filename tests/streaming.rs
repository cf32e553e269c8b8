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

/// Peak live heap bytes during a run with `n` samples per stage.
fn peak(n: usize) -> usize {
    let text = MODEL.replace("SPAN", &format!("{} s", n - 1));
    let l = calc::lang::loader::load_str("stream.cal", &text, std::path::Path::new("."));
    let m = l.result.expect("checks");
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let r = calc::engine::pipeline::run(&m, &calc::engine::pipeline::Options::default()).expect("runs");
    assert!(r.ok());
    assert_eq!(r.stages[0].n_rows, n);
    PEAK.load(Ordering::Relaxed) - base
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
