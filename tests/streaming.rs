//! Time series stream: the memory a run needs does not grow with the number
//! of samples. A counting allocator records the peak of live heap bytes
//! while the same model runs with 10 times more samples.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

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
    // A first run pays for one-time allocations (thread pools, caches).
    peak(2_000);
    let small = peak(20_000);
    let large = peak(200_000);
    // A stored time series would need at least 200000 x 8 bytes more.
    eprintln!("peak live heap: {small} B for 20 000 samples, {large} B for 200 000");
    assert!(large < small + 100_000, "peak {small} B for 20 000 samples, {large} B for 200 000");
}
