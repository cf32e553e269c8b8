//! Run one stage of the reference model on your own measurements.
//!
//! An integrator's view of the library: load a model (overriding one of its
//! constants), hand a stage the rows your acquisition system recorded, run
//! it, and read the estimates and their covariance.
//!
//! ```text
//! cargo run --example own_data
//! ```

use calc::engine::data::{ChannelLayout, Row, Table};
use calc::engine::pipeline::{self, Options};
use std::path::Path;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // `--set coarse_dwell=30 s`, from code.
    let loaded =
        calc::load_with(&root.join("models/space_stable_18pos.cal"), &[("coarse_dwell".into(), "30 s".into())]);
    let model = match loaded.result {
        Ok(m) => m,
        Err(diags) => {
            eprint!("{}", calc::base::diagnostic::render_all(&diags, &loaded.sources));
            std::process::exit(1);
        }
    };
    let coarse = model.stage("coarse").expect("the model has a coarse stage");

    // Your measurements: one averaged row per schedule position. Here they
    // are made up from the schedule (a level triad seeing only gravity along
    // z_p, plus a 1 mg bias on x); in practice they come from the hardware.
    let schedule = match &model.stages[coarse].source {
        calc::lang::model::StageSource::Schedule { schedule, .. } => &model.schedules[*schedule],
        _ => unreachable!("the coarse stage runs on a schedule"),
    };
    let layout = ChannelLayout::new(&model);
    let mut table = Table::default();
    for pos in &schedule.rows {
        let (t1, t2, t3) = (pos.values[0], pos.values[1], pos.values[2]);
        // f^p = rz(t1) rx(t2) ry(t3) [0, 0, -g], written out.
        let g = 9.8;
        let f3 = [g * t3.sin(), 0.0, -g * t3.cos()];
        let f2 = [f3[0], t2.cos() * f3[1] + t2.sin() * f3[2], -t2.sin() * f3[1] + t2.cos() * f3[2]];
        let f1 = [t1.cos() * f2[0] + t1.sin() * f2[1], -t1.sin() * f2[0] + t1.cos() * f2[1], f2[2]];
        let mut row = Row {
            controls: vec![f64::NAN; model.controls.len()],
            time: 0.0,
            data: vec![f64::NAN; layout.width],
            sigma: vec![1e-5; layout.width],
        };
        row.controls[..3].copy_from_slice(&pos.values);
        row.data[..3].copy_from_slice(&[f1[0] + 9.80665e-3, f1[1], f1[2]]);
        table.labels.push(pos.label.clone());
        table.rows.push(row);
    }

    let mut opts = Options { last: Some(coarse), ..Options::default() };
    opts.data.insert(coarse, vec![table]);
    let result = pipeline::run(&model, &opts).expect("the stage runs");
    let stage = &result.stages[coarse];
    println!("status: {}", stage.status.name());
    for slot in &stage.free {
        let info = &model.slots[*slot];
        let unit = &model.groups[info.group].show;
        let sigma = stage.sigma(*slot).map(|s| format!("{:.3}", s / unit.scale)).unwrap_or_else(|| "-".into());
        println!("{:10} {:>10.3} +- {sigma} {}", info.name, stage.values[*slot] / unit.scale, unit.text);
    }
    // The full covariance of the estimated parameters, SI, row-major.
    if let Some(c) = &stage.covariance {
        let n = stage.free.len();
        let corr = c[3] / (c[3 * n + 3] * c[0]).sqrt();
        println!(
            "correlation of {} and {}: {corr:.3}",
            model.slots[stage.free[0]].name, model.slots[stage.free[3]].name
        );
    }
}
