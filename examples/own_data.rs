//! Run one stage of the reference model on your own measurements.
//!
//! An integrator's view of the library: load a model (overriding one of its
//! constants), hand a stage the rows your acquisition system recorded, by
//! column name, run it, and read the estimates and their covariance by
//! parameter name.
//!
//! ```text
//! cargo run --example own_data
//! ```

use std::path::Path;

fn main() {
    if let Err(e) = run() {
        eprintln!("{e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), calc::Error> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // `--set coarse_dwell=30 s`, from code.
    let loaded = calc::lang::loader::load_with(
        &root.join("models/space_stable_18pos.cal"),
        &[("coarse_dwell".into(), "30 s".into())],
    );
    let model = match loaded.result {
        Ok(m) => m,
        Err(diags) => {
            eprint!("{}", calc::base::diagnostic::render_all(&diags, &loaded.sources));
            std::process::exit(1);
        }
    };

    // Your measurements: one averaged row per schedule position, by the
    // column names of the stage's data file (`calc simulate` writes them),
    // in SI. Here they are made up from the schedule's table angles (a level
    // triad seeing only gravity along z_p, plus a 1 mg bias on x); in
    // practice they come from the hardware. Controls a row leaves out come
    // from its position, sigmas from the declared noise.
    let mut rows = calc::Rows::new(&model, "coarse")?;
    for pos in rows.positions().to_vec() {
        let angle = |name| pos.control(name).expect("the schedule sets the table angles");
        let (t1, t2, t3) = (angle("t1"), angle("t2"), angle("t3"));
        // f^p = rz(t1) rx(t2) ry(t3) [0, 0, -g], written out.
        let g = 9.8;
        let f3 = [g * t3.sin(), 0.0, -g * t3.cos()];
        let f2 = [f3[0], t2.cos() * f3[1] + t2.sin() * f3[2], -t2.sin() * f3[1] + t2.cos() * f3[2]];
        let f1 = [t1.cos() * f2[0] + t1.sin() * f2[1], -t1.sin() * f2[0] + t1.cos() * f2[1], f2[2]];
        rows.push(&pos.label, &[("N[x]", f1[0] + 9.80665e-3), ("N[y]", f1[1]), ("N[z]", f1[2])])?;
    }

    let results = calc::run(&model, &calc::Options::default().until("coarse").with_data(rows))?;
    let coarse = results.stage("coarse")?;
    println!("status: {}", coarse.status().name());
    for e in coarse.estimates() {
        let sigma = e.sigma.map(|s| format!("{s:.3}")).unwrap_or_else(|| "-".into());
        println!("{:10} {:>10.3} +- {sigma} {}", e.name, e.value, e.unit);
    }
    if let Some(c) = coarse.covariance() {
        let (a, b) = (&c.names()[0], &c.names()[3]);
        println!("correlation of {a} and {b}: {:.3}", c.correlation(a, b)?);
    }
    Ok(())
}
