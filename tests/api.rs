//! The named library API (`calc::load`, `str::parse`, `calc::Rows`,
//! `calc::run`, estimates and covariances by name), used as an integrator
//! would, including the mistakes one makes.

use calc::base::source::Sources;
use calc::engine::datafile::{read_csv, write_csv};
use std::path::Path;

fn reference() -> calc::Model {
    calc::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/space_stable_18pos.cal")).expect("the model checks")
}

/// A one-parameter model whose answer is known in closed form: `y = k g + b`
/// (one 1 Hz sample per 1 s dwell: a row has the noise of one sample)
/// at k = +1 and -1 gives b as the mean of the two readings.
const BIAS: &str = "param b = 0 m/s^2 show mg\n\
    control k : 1\n\
    measure y : m/s^2 = k * 9.8 m/s^2 + b noise 1 mg at 1 Hz\n\
    schedule s (k) dwell 1 s { \"up\": (1)  \"down\": (-1) }\n\
    stage fit on s { observe y  estimate b }\n";

#[test]
fn a_model_from_text_runs_on_rows_by_column_name() {
    let model: calc::Model = BIAS.parse().expect("checks");
    let mut rows = calc::Rows::new(&model, "fit").unwrap();
    // Readings with a 3 mg bias (first principles: b = mean of the two).
    rows.push("up", &[("y", 9.8 + 3e-3 * 9.80665)]).unwrap();
    rows.push("down", &[("y", -9.8 + 3e-3 * 9.80665)]).unwrap();
    let results = calc::run(&model, &calc::Options::default().with_data(rows)).unwrap();
    assert!(results.ok());
    let fit = results.stage("fit").unwrap();
    let b = fit.estimate("b").unwrap();
    assert_eq!(b.unit, "mg");
    assert!((b.value - 3.0).abs() < 1e-9, "{b:?}");
    // Least squares of two readings of 1 mg noise each: sigma 1/sqrt(2) mg.
    assert!((b.sigma.unwrap() - 0.5f64.sqrt()).abs() < 1e-9, "{b:?}");
    assert!((b.value_si - 3e-3 * 9.80665).abs() < 1e-12);
    let c = fit.covariance().unwrap();
    assert_eq!(c.names(), ["b"]);
    assert!((c.get("b", "b").unwrap() - b.sigma_si.unwrap().powi(2)).abs() < 1e-18);
}

#[test]
fn errors_say_what_is_wrong_and_what_was_meant() {
    // A model error renders as calc check does: file, line, caret.
    let err = "param b = 0 m/s^2\nmeasure y : m/s^2 = 2 * bb\n".parse::<calc::Model>().unwrap_err();
    let text = err.to_string();
    assert!(text.contains("<string>:2:") && text.contains("bb") && text.contains('^'), "{text}");
    assert!(!err.diagnostics().is_empty() && !err.is_data_error());
    // A missing file is one error, not a panic.
    let err = calc::load("no/such/model.cal").unwrap_err();
    assert!(err.to_string().contains("cannot read"), "{err}");

    let model: calc::Model = BIAS.parse().unwrap();
    let unknown_stage = calc::Rows::new(&model, "fitt").unwrap_err().to_string();
    assert!(unknown_stage.contains("no stage named `fitt`") && unknown_stage.contains("did you mean `fit`?"));
    let mut rows = calc::Rows::new(&model, "fit").unwrap();
    let wrong_column = rows.push("up", &[("yy", 9.8)]).unwrap_err();
    let text = wrong_column.to_string();
    assert!(text.contains("no column `yy`") && text.contains("did you mean `y`?") && text.contains("leaves out `y`"));
    assert!(wrong_column.is_data_error());
    assert!(rows.push("upp", &[("y", 9.8)]).unwrap_err().to_string().contains("did you mean `up`?"));
    assert!(rows.push("up", &[("y", f64::NAN)]).unwrap_err().to_string().contains("not a finite number"));
    assert!(rows.push("up", &[("y", 1.0), ("sigma y", 0.0)]).unwrap_err().to_string().contains("positive"));
    assert!(rows.push_at(0.0, &[("y", 1.0)]).unwrap_err().to_string().contains("push(label, values)"));
    // Nothing was pushed: a stage needs at least as many values as unknowns.
    let too_few = calc::run(&model, &calc::Options::default().with_data(rows)).unwrap_err().to_string();
    assert!(too_few.contains("too few rows"), "{too_few}");

    let results = calc::run(&model, &calc::Options::default()).unwrap();
    let not_run = results.stage("fi").unwrap_err().to_string();
    assert!(not_run.contains("did you mean `fit`?"), "{not_run}");
    let fit = results.stage("fit").unwrap();
    assert!(fit.estimate("c").unwrap_err().to_string().contains("no parameter named `c`"));
    assert!(calc::run(&model, &calc::Options::default().until("nope")).is_err());
}

/// Rows built by name mean exactly what the same data file means: the data
/// file `calc simulate` writes for the coarse stage, read back, equals the
/// rows pushed from its cells, bit for bit (controls, values and sigmas).
#[test]
fn rows_equal_the_data_file_they_mirror() {
    let model = reference();
    let coarse = model.stage("coarse").unwrap();
    let sim =
        calc::run(&model, &calc::Options { keep_rows: true, ..calc::Options::default() }.until("coarse")).unwrap();
    let table = sim.stage("coarse").unwrap().rows().unwrap().clone();
    let csv = write_csv(&model, &model.stages[coarse], std::slice::from_ref(&table));
    let dir = std::env::temp_dir().join(format!("calc-api-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("coarse.csv");
    std::fs::write(&path, &csv).unwrap();
    let from_file = read_csv(&model, coarse, &mut Sources::new(), &path, &mut Vec::new()).expect("reads").remove(0);

    let mut rows = calc::Rows::new(&model, "coarse").unwrap();
    let mut lines = csv.lines();
    let header: Vec<String> =
        lines.next().unwrap().split(',').map(|h| h.split(" (").next().unwrap().to_string()).collect();
    for line in lines {
        let cells: Vec<&str> = line.split(',').collect();
        // Values from the file are in the column's unit; the channel's unit
        // here is SI (m/s^2) and the controls' is rad, so cells are SI.
        let values: Vec<(&str, f64)> =
            header.iter().zip(&cells).skip(1).map(|(h, c)| (h.as_str(), c.parse().unwrap())).collect();
        rows.push(cells[0], &values).unwrap();
    }
    let from_rows = calc::run(
        &model,
        &calc::Options { keep_rows: true, ..calc::Options::default() }.until("coarse").with_data(rows),
    )
    .unwrap();
    let pushed = from_rows.stage("coarse").unwrap().rows().unwrap();
    assert_eq!(pushed.labels, from_file.labels);
    for (a, b) in pushed.rows.iter().zip(&from_file.rows) {
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.controls), bits(&b.controls));
        assert_eq!(bits(&a.data), bits(&b.data));
        assert_eq!(bits(&a.sigma), bits(&b.sigma));
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The named covariance is the pipeline's covariance, addressed by name.
#[test]
fn estimates_and_covariance_by_name_match_the_pipeline() {
    let model = reference();
    let results = calc::run(&model, &calc::Options::default().until("fine")).unwrap();
    let fine = results.stage("fine").unwrap();
    let raw = results.raw().stages.iter().find(|r| model.stages[r.stage].name == "fine").unwrap();
    let c = fine.covariance().expect("fine has a covariance");
    let names = fine.estimated();
    assert_eq!(c.names().len(), names.len());
    let cov = raw.covariance.as_ref().unwrap();
    for (i, a) in names.iter().enumerate() {
        for (j, b) in names.iter().enumerate() {
            assert_eq!(c.get(a, b).unwrap().to_bits(), cov[(i, j)].to_bits());
        }
        let e = fine.estimate(a).unwrap();
        assert_eq!(e.value_si.to_bits(), raw.values[model.slot(a).unwrap()].to_bits());
        assert_eq!(e.sigma_si.unwrap().to_bits(), cov[(i, i)].sqrt().to_bits());
    }
    let r = c.correlation(names[0], names[1]).unwrap();
    assert!(r.abs() <= 1.0);
    // A parameter the stage holds is a value, not an estimate.
    let held = model.slots.iter().map(|s| s.name.as_str()).find(|s| !names.contains(s)).unwrap();
    assert!(fine.estimate(held).unwrap_err().to_string().contains("does not estimate"));
    assert!(fine.value(held).is_ok());
}

/// Old Mac line ends (CR alone): a comment ends at its line, so both stages
/// are there (issue 14: a comment ran to the end of the file, and the model
/// checked "ok" with one stage), and errors are counted on the right line.
#[test]
fn lone_carriage_returns_end_lines() {
    let text = BIAS.replace('\n', " # a comment\r") + "stage again on s { observe y  estimate b }\r";
    let model: calc::Model = text.parse().expect("checks");
    assert_eq!(model.stages.len(), 2);
    let err = "param b = 0 m/s^2\r\rmeasure y : m/s^2 = 2 * bb\r".parse::<calc::Model>().unwrap_err();
    assert!(err.to_string().contains("<string>:3:"), "{err}");
}
