//! A model written in code: fit a two-parameter line and ask the library
//! what the data cannot determine.
//!
//! ```text
//! cargo run --example fit_from_text
//! ```

use calc::engine::data::{RowSource, Table};
use calc::engine::pipeline::{self, Options};

const MODEL: &str = r#"
model "temperature drift of a bias"
control T : 1                      # temperature, in degrees above 20 C
param b0 = 0 m/s^2 show ug         # bias at 20 C
param b1 = 0 m/s^2 show ug         # drift per degree
measure y : m/s^2 = b0 + b1 * T noise 20 ug at 1 Hz
schedule temps (T) dwell 60 s { for k in 0..4 { "{k}": (10 * k - 20) } }
stage drift on temps {
  observe y
  estimate b0, b1
}
simulate {
  truth b0 = 150 ug
  truth b1 = -2 ug
  seed 7
}
"#;

fn main() {
    let loaded = calc::load_str("drift.cal", MODEL, std::path::Path::new("."));
    let model = loaded.result.unwrap_or_else(|d| panic!("{}", calc::base::diagnostic::render_all(&d, &loaded.sources)));
    // Simulated from the model's own `simulate` block.
    let result = pipeline::run(&model, &Options { keep_rows: true, ..Options::default() }).expect("runs");
    let report = calc::out::report::RunReport::new(&model, &result);
    print!("{}", report.render());
    // The rows the stage saw, as an integrator could log them.
    let rows: &Table = result.stages[0].passes[0].rows.as_ref().expect("kept");
    println!("{} rows, first: {} -> {:?}", rows.len(), rows.label(0), &rows.rows[0].data);
}
