//! A model written in code: fit a two-parameter line and ask the library
//! what the data cannot determine.
//!
//! ```text
//! cargo run --example fit_from_text
//! ```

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
    let model: calc::Model = MODEL.parse().unwrap_or_else(|e| panic!("{e}"));
    // Simulated from the model's own `simulate` block.
    let opts = calc::Options { keep_rows: true, ..calc::Options::default() };
    let results = calc::run(&model, &opts).unwrap_or_else(|e| panic!("{e}"));
    print!("{}", results.report().render());
    let drift = results.stage("drift").expect("the stage ran");
    let b1 = drift.estimate("b1").expect("b1 is estimated");
    println!("b1 = {:.2} +- {:.2} {}", b1.value, b1.sigma.unwrap_or(f64::NAN), b1.unit);
    // The rows the stage saw, as an integrator could log them.
    let rows = drift.rows().expect("kept");
    println!("{} rows, first: {} -> {:?}", rows.rows.len(), rows.labels[0], &rows.rows[0].data);
}
