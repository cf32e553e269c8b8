//! Helpers shared by the integration tests.
#![allow(dead_code)]

use calc::Model;
use calc::engine::data::noise_free_rows;
use calc::engine::jacobian::{JacobianTable, stage_jacobian};
use std::path::{Path, PathBuf};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Loads a model relative to the crate root; panics with the rendered
/// diagnostics if it does not check.
pub fn model(rel: &str) -> Model {
    let loaded = calc::lang::loader::load(&root().join(rel));
    match loaded.result {
        Ok(m) => m,
        Err(d) => panic!("{rel} does not check:\n{}", calc::base::diagnostic::render_all(&d, &loaded.sources)),
    }
}

pub fn reference() -> Model {
    model("models/space_stable_18pos.cal")
}

/// The Jacobian of a stage at the truth, data simulated noise-free at the
/// truth, with respect to `free` (names) or the stage's own unknowns.
pub fn jacobian_at_truth(m: &Model, stage: &str, free: Option<&[&str]>, times: Option<&[f64]>) -> JacobianTable {
    let si = m.stage(stage).unwrap_or_else(|| panic!("no stage {stage}"));
    let truth = m.truth_values();
    let rows = noise_free_rows(m, &m.stages[si], &truth, times).expect("rows");
    let free: Option<Vec<usize>> =
        free.map(|f| f.iter().map(|n| m.slot(n).unwrap_or_else(|| panic!("no slot {n}"))).collect());
    stage_jacobian(m, si, &truth, free.as_deref(), &rows).expect("jacobian")
}

/// Every parameter slot of the model-level groups named.
pub fn slots_of(m: &Model, groups: &[&str]) -> Vec<String> {
    groups
        .iter()
        .flat_map(|g| {
            let grp = m.group(g).unwrap_or_else(|| panic!("no group {g}"));
            (grp.first..grp.first + grp.len).map(|s| m.slots[s].name.clone()).collect::<Vec<_>>()
        })
        .collect()
}

/// Singular values (descending) of a row-major matrix.
pub fn singular_values(rows: usize, cols: usize, data: &[f64]) -> Vec<f64> {
    let m = nalgebra::DMatrix::from_row_slice(rows, cols, data);
    let mut s: Vec<f64> = m.svd(false, false).singular_values.iter().copied().collect();
    s.sort_by(|a, b| b.partial_cmp(a).unwrap());
    s
}

/// Right singular vectors (columns of V) of a row-major matrix, sorted by
/// descending singular value.
pub fn right_singular_vectors(rows: usize, cols: usize, data: &[f64]) -> (Vec<f64>, Vec<Vec<f64>>) {
    let m = nalgebra::DMatrix::from_row_slice(rows, cols, data);
    let svd = m.svd(false, true);
    let vt = svd.v_t.expect("v_t");
    let mut idx: Vec<usize> = (0..svd.singular_values.len()).collect();
    idx.sort_by(|a, b| svd.singular_values[*b].partial_cmp(&svd.singular_values[*a]).unwrap());
    let s = idx.iter().map(|i| svd.singular_values[*i]).collect();
    let v = idx.iter().map(|i| (0..cols).map(|c| vt[(*i, c)]).collect()).collect();
    (s, v)
}

/// Formats a Jacobian for a snapshot: 9 significant digits, entries below
/// 1e-12 of their column's largest magnitude printed as 0 (they are
/// rounding noise whose last digits differ between libm versions).
pub fn snapshot_text(t: &JacobianTable) -> String {
    let mut colmax = vec![0.0f64; t.n_cols()];
    for r in 0..t.n_rows() {
        for (c, m) in colmax.iter_mut().enumerate() {
            *m = m.max(t.get(r, c).abs());
        }
    }
    let mut out = format!("stage {}: {} rows x {} columns\ncolumns:", t.stage, t.n_rows(), t.n_cols());
    for (c, u) in t.columns.iter().zip(&t.column_units) {
        out.push_str(&format!(" {c} [{u}]"));
    }
    out.push('\n');
    for r in 0..t.n_rows() {
        out.push_str(&format!("{} [{}]:", t.rows[r], t.row_units[r]));
        for (c, m) in colmax.iter().enumerate() {
            let v = t.get(r, c);
            if v.abs() <= 1e-12 * m {
                out.push_str(" 0");
            } else {
                out.push_str(&format!(" {v:.8e}"));
            }
        }
        out.push('\n');
    }
    out
}

pub fn path(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// Runs the built `calc` binary in the crate root.
pub fn calc(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_calc")).args(args).current_dir(root()).output().expect("calc runs")
}

/// A command's standard output, as text.
pub fn stdout(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A command's standard error, as text.
pub fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A file in a temporary folder of this test process, removed on drop.
pub struct Scratch(PathBuf);

impl Scratch {
    pub fn new(name: &str, text: &str) -> Scratch {
        let dir = std::env::temp_dir().join(format!("calc-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        Scratch(p)
    }

    pub fn path(&self) -> &str {
        self.0.to_str().unwrap()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// The transition `[A B]` and the whitened observations' `H` of a
/// state-space stage at `z`, for the step last read: `(x, [A B], r, H)`.
pub fn linearise(ss: &mut calc::engine::statespace::StateSpace, z: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    use calc::engine::solve::ekf::System;
    let ns = ss.n_states();
    let n = z.len();
    let (mut x, mut phi, mut q) = (vec![0.0; ns], vec![0.0; ns * n], vec![0.0; ns]);
    ss.propagate(z, &mut x, &mut phi, &mut q).unwrap();
    let (mut r, mut h, mut g) = (Vec::new(), Vec::new(), Vec::new());
    ss.observe(z, false, &mut r, &mut h, &mut g).unwrap();
    (x, phi, r, h)
}
