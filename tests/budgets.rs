//! Resource budgets (language.md section 19, issue 14): expressions stay
//! DAGs through inlining and substitution, and what is too large is a
//! located error at checking, never a hang or an abort.
//!
//! The models are built here, at sizes the reproductions used
//! (N = 45 doubling functions, N = 40 chained controls), where expanding
//! them as trees takes 2^45 and 2^40 nodes. The assertions are on what
//! checking and compilation produce (sizes, errors, where they point),
//! never on time.

use calc::base::diagnostic::Diagnostic;
use calc::engine::data::channel_tape;
use calc::lang::ir::MAX_EXPR_SIZE;
use calc::lang::ir::interp::{Counter, Interp};
use calc::lang::loader::load_str;
use calc::lang::model::Model;
use std::path::Path;

fn load(text: &str) -> Result<Model, Vec<Diagnostic>> {
    load_str("budget.cal", text, Path::new(".")).result
}

/// The one error of a model that must fail, with the text it points at.
fn error_at(text: &str) -> (Diagnostic, &str) {
    let diags = load(text).expect_err("the model must not check");
    assert_eq!(diags.len(), 1, "one error: {diags:#?}");
    let d = diags.into_iter().next().unwrap();
    let span = d.primary.as_ref().expect("the error is located").span;
    let at = &text[span.start as usize..span.end as usize];
    (d, at)
}

const SCHEDULE: &str = "schedule pts (u) dwell 1 s { 1: 0  2: 1  3: 2 }
stage fit on pts {
  CONTROLS
  observe y
  estimate a
}
simulate {
  truth a = 1
}
";

/// `f0(x) = x * a`, `fi(x) = f(i-1)(x) + f(i-1)(x)`: as a tree `fN(u)` has
/// 2^N leaves, as a DAG one node per level.
fn doubling_functions(n: usize) -> String {
    let mut s = String::from("control u : 1\nparam a = 0\nfn f0(x) = x * a\n");
    for i in 1..=n {
        s += &format!("fn f{i}(x) = f{}(x) + f{}(x)\n", i - 1, i - 1);
    }
    s += &format!("measure y : 1 = f{n}(u) + a noise 1 at 1 Hz\n");
    s + &SCHEDULE.replace("CONTROLS", "")
}

/// `c0 = u`, `ci = c(i-1) + c(i-1)`, `y = a * cN`.
fn doubling_controls(n: usize) -> String {
    let mut s = String::from("control u : 1\n");
    for i in 0..=n {
        s += &format!("control c{i} : 1\n");
    }
    s += &format!("param a = 0\nmeasure y : 1 = a * c{n} + a noise 1 at 1 Hz\n");
    let defs: Vec<String> = (1..=n).map(|i| format!("c{i} = c{} + c{}", i - 1, i - 1)).collect();
    s + &SCHEDULE.replace("CONTROLS", &format!("control c0 = u, {}", defs.join(", ")))
}

#[test]
fn forty_five_doubling_functions_check_and_compile_as_a_dag() {
    let n = 45;
    let model = load(&doubling_functions(n)).expect("the model checks");
    // One addition per level, the product in f0 and the measure's `+ a`.
    let tape = channel_tape(&model, &model.stages[0], &model.simulate.truth, &[]).expect("a tape");
    assert!(tape.n_ops() <= n + 2, "{} operations", tape.n_ops());
    // Evaluating the measure costs its DAG: each fi is called once, with
    // the same argument each time. A level is 5 nodes (the sum, two calls,
    // two arguments), each counted with its one element: 10 steps, and
    // 464 in all for N = 45, where a tree would be 2^45.
    let mut counter = Counter::default();
    let mut it = Interp::new(&mut counter, model.env());
    it.eval(model.channels[0].model.as_ref().expect("a model")).expect("evaluates");
    assert!(it.work() <= 11 * n as u64, "work {}", it.work());
}

#[test]
fn forty_doubling_controls_stay_shared() {
    let n = 40;
    let model = load(&doubling_controls(n)).expect("the model checks");
    let stage = &model.stages[0];
    assert_eq!(stage.controls.len(), n + 1);
    // Every definition is one shared node holding the earlier ones once.
    let (_, last) = stage.controls.last().unwrap();
    let mut counter = Counter::default();
    let mut it = Interp::new(&mut counter, model.env());
    it.eval(last).expect("evaluates");
    // A level is a shared node, a sum and two reads of the shared node
    // below, each with its one element: at most 10 steps.
    assert!(it.work() <= 10 * n as u64 + 10, "work {}", it.work());
    // y = a * (2^40 u) + a: a product, a scaling per level, an addition.
    let tape = channel_tape(&model, stage, &[0.5], &[0.0; 64]).expect("a tape");
    assert!(tape.n_ops() <= n + 3, "{} operations", tape.n_ops());
    // And the run still means what the tree meant: y = a (2^40 u + 1).
    let mut regs = Vec::new();
    let mut out = [0.0];
    let inputs: Vec<f64> = tape.inputs.iter().map(|_| 3.0).collect();
    tape.eval_f64(&inputs, &mut regs, &mut out);
    assert_eq!(out[0], 0.5 * (2f64.powi(40) * 3.0 + 1.0));
}

#[test]
fn a_genuinely_exponential_expression_is_a_located_error() {
    // f(i)(x) = f(i-1)(x + a) + f(i-1)(x * a): every call has a new
    // argument, so fN(u) has 2^N distinct calls, a DAG as large as the tree.
    let mut s = String::from("control u : 1\nparam a = 0\nfn f0(x) = x * a\n");
    for i in 1..=40 {
        s += &format!("fn f{i}(x) = f{}(x + a) + f{}(x * a)\n", i - 1, i - 1);
    }
    s += "measure y : 1 = f40(u) noise 1 at 1 Hz\n";
    let (d, at) = error_at(&s);
    assert_eq!(at, "f40(u)");
    assert!(d.message.contains("too large after inlining"), "{}", d.message);
    assert!(d.message.contains(&MAX_EXPR_SIZE.to_string()), "{}", d.message);
}

#[test]
fn an_exponential_constant_is_a_located_error() {
    // The same growth in a constant, which checking folds to a number:
    // 2^40 distinct calls with different values.
    let mut s = String::from("fn f0(x) = x * 2\n");
    for i in 1..=40 {
        s += &format!("fn f{i}(x) = f{}(x + 1) + f{}(x * 3)\n", i - 1, i - 1);
    }
    s += "const k = f40(1.5)\nparam a = k\n";
    let (d, at) = error_at(&s);
    assert_eq!(at, "f40(1.5)");
    assert!(d.message.contains("too large after inlining"), "{}", d.message);
}

#[test]
fn an_expression_just_within_the_budget_checks() {
    // 2^12 distinct calls: about 40,000 steps, well inside the budget: the
    // limit is on the size, not on the use of functions.
    let mut s = String::from("control u : 1\nparam a = 0\nfn f0(x) = x * a\n");
    for i in 1..=12 {
        s += &format!("fn f{i}(x) = f{}(x + a) + f{}(x * a)\n", i - 1, i - 1);
    }
    s += "measure y : 1 = f12(u) noise 1 at 1 Hz\n";
    load(&s).expect("checks");
}

#[test]
fn ten_groups_of_ten_thousand_unknowns_stop_at_their_declarations() {
    // The reproduction: 10 x 10,000 unknowns ran 78 s and aborted.
    let text: String = (0..10).map(|g| format!("param p{g}[1..10000] = 0\n")).collect();
    let diags = load(&text).expect_err("too many unknowns");
    assert_eq!(diags.len(), 10, "{diags:#?}");
    for (g, d) in diags.iter().enumerate() {
        assert!(d.message.contains("too many unknowns"), "{}", d.message);
        let span = d.primary.as_ref().expect("located").span;
        assert_eq!(&text[span.start as usize..span.end as usize], format!("p{g}"));
    }
}

#[test]
fn the_group_that_passes_the_unknowns_limit_is_the_error() {
    // 4 x 1,000 = 4,000 unknowns fit under 4,096; the fifth group does not.
    let text: String = (0..5).map(|g| format!("param p{g}[1..1000] = 0\n")).collect();
    let (d, at) = error_at(&text);
    assert_eq!(at, "p4");
    assert_eq!(d.primary.unwrap().message, "1000 more, after 4000");
}

#[test]
fn kept_samples_are_counted_before_they_are_made() {
    // 1e6 h at 1 kHz would be 3.6e12 rows.
    let text = "control u : 1
param a = 0
measure y : 1 = a * u + a noise 1 at 1 kHz
schedule pts (u) dwell 1e6 h { 1: 0  2: 1 }
stage fit on pts {
  observe y
  estimate a
}
simulate {
  truth a = 1
  samples kept
}
";
    let model = load(text).expect("checks");
    let err = calc::engine::pipeline::Runner::new(&model)
        .run(&calc::engine::pipeline::Options::default())
        .expect_err("too many samples");
    assert!(err.message.contains("would keep 7200000000000 samples"), "{}", err.message);
    let span = err.primary.expect("located").span;
    assert!(text[span.start as usize..].starts_with("stage fit"));
}

#[test]
fn rows_kept_for_simulate_and_plot_are_bounded_before_the_solve() {
    // A time series of 1,000,001 samples: `calc run` streams it, `calc
    // simulate` and `calc plot` (keep_rows) refuse it before solving.
    let text = "control u : 1
param a = 0
measure y : 1 = a * u + a noise 1 at 1 Hz
stage fit over t in 0 s .. 1000000 s step 1 s {
  control u = 1e-6 rad/s * t
  observe y
  estimate a
  solve kalman
}
simulate {
  truth a = 1
}
";
    let model = load(text).expect("checks");
    let opts = calc::engine::pipeline::Options { keep_rows: true, ..Default::default() };
    let err = calc::engine::pipeline::Runner::new(&model).run(&opts).expect_err("too many rows");
    assert!(err.message.contains("1000001 rows, more than the 1000000"), "{}", err.message);
    assert!(err.primary.is_some());
}

#[test]
fn a_data_file_stops_at_the_row_beyond_the_limit() {
    // 1,000,001 rows of a time series: the last one is the error, at its
    // line (the issue's 2,000,000 rows took 1.06 GB; 10,000,000 aborted).
    let text = "control u : 1
param a = 0
measure y : 1 = a * u + a noise 1 at 1 Hz
stage fit over t in 0 s .. 10 s step 1 s {
  control u = 1e-6 rad/s * t
  observe y
  estimate a
}
";
    let model = load(text).expect("checks");
    let mut csv = String::from("t (s),y (1)\n");
    for i in 0..1_000_001 {
        csv += &format!("{i},1\n");
    }
    let mut sources = calc::base::source::Sources::new();
    let id = sources.add("d.csv", "d.csv", &csv);
    let diags = calc::engine::datafile::parse_csv(&model, 0, &mut sources, id, &csv, &mut Vec::new())
        .expect_err("too many rows");
    assert_eq!(diags.len(), 1, "{diags:#?}");
    assert!(diags[0].message.contains("more than 1000000 rows"), "{}", diags[0].message);
    let span = diags[0].primary.as_ref().expect("located").span;
    // Line 1 is the header: the row beyond the limit is on line 1,000,002.
    assert!(csv[span.start as usize..].starts_with("1000000,1\n"));
}
