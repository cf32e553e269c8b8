//! `calc analyze` finds the reference model's structural facts by itself
//! (model-notes sections 5 and 8), and its Cramer-Rao bounds agree with a
//! case derived by hand; Monte Carlo results do not depend on threads.

mod common;
use calc::out::report::AnalysisReport;
use calc::study::analysis::{At, analyze_stage};
use calc::study::montecarlo::{McOptions, monte_carlo};

fn analysis(m: &calc::Model, stage: &str) -> AnalysisReport {
    let a = analyze_stage(m, m.stage(stage).unwrap(), At::Truth).expect("analyses");
    AnalysisReport::new(m, &a)
}

#[test]
fn coarse_stage_theta10_trades_against_a_common_beta_change() {
    let m = common::reference();
    let a = analysis(&m, "coarse");
    assert_eq!((a.rank, a.unknowns), (14, 14));
    // theta0[1] is held as the gauge; freeing it would lose a direction:
    // (beta_xz, beta_yz, theta10) = (1, 1, -1) (reference-numbers coarse15).
    assert_eq!(a.held_unobservable.len(), 1, "{:?}", a.held_unobservable);
    assert_eq!(a.held_unobservable[0].text, "beta[xz] + beta[yz] - theta0[1]");
    // K2 could be estimated in this stage (rank 17 of 18 in model-notes section 5).
    assert_eq!(a.estimable_if_freed, vec!["K2[x]", "K2[y]", "K2[z]"]);
}

#[test]
fn fine_stage_is_blind_to_offsets_and_rigid_rotations() {
    let m = common::reference();
    let a = analysis(&m, "fine");
    assert_eq!((a.rank, a.unknowns), (12, 15));
    let texts: Vec<&str> = a.unobservable.iter().map(|u| u.text.as_str()).collect();
    assert_eq!(texts, vec!["beta[xz] + beta[yz]", "beta[xy] + beta[zy]", "beta[yx] + beta[zx]"]);
    assert_eq!(a.blind, vec!["theta0[1]", "theta0[2]", "theta0[3]"]);
    // The scale factors, biases and K2 stay determined.
    for p in &a.params {
        assert_eq!(p.crlb.is_some(), !p.name.starts_with("beta"), "{}", p.name);
    }
}

#[test]
fn crlb_of_a_line_fit_matches_the_closed_form() {
    // y = a + b u at u = 0..4 with sigma = 2 ppm per 1 Hz sample and 4 s per
    // point: sigma_row = 1 ppm. CRLB = sqrt(diag((H'H)^-1)) sigma_row with
    // H = [1 u]: var(a) = sum u^2 / det, var(b) = n / det, det = n sum u^2 - (sum u)^2.
    let text = "
control u : 1
param a = 0 show ppm
param b = 0 show ppm
measure y : 1 = a + b * u noise 2 ppm at 1 Hz
schedule pts (u) dwell 4 s { for k in 0..4 { \"{k}\": k } }
stage fit on pts {
  observe y
  estimate a, b
}";
    let l = calc::lang::loader::load_str("line.cal", text, &common::path("tests"));
    let m = l.result.unwrap_or_else(|d| panic!("{}", calc::base::diagnostic::render_all(&d, &l.sources)));
    let a = analysis(&m, "fit");
    let (n, su, suu): (f64, f64, f64) = (5.0, 10.0, 30.0);
    let det = n * suu - su * su;
    let want = [(suu / det).sqrt(), (n / det).sqrt()];
    for (p, w) in a.params.iter().zip(want) {
        let got = p.crlb.expect("determined");
        assert!((got - w).abs() < 1e-12, "{}: {got} vs {w}", p.name);
    }
    assert!(a.correlated.is_empty());
}

#[test]
fn monte_carlo_is_the_same_for_every_thread_count() {
    let m = common::reference();
    let run = |threads| {
        let opts =
            McOptions { trials: 24, seed: Some(5), threads: Some(threads), last: m.stage("coarse"), progress: None };
        serde_json::to_string(&monte_carlo(&m, &opts).expect("runs")).unwrap()
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

#[test]
fn device_level_estimators_reach_the_bound() {
    // 200 trials: the efficiency about the noise-free target is 1 within
    // the sampling error of a variance estimate (sd ~ sqrt(2/200) = 0.1),
    // so 0.7 is a 3-sigma lower limit. Against the truth, the fine stage's
    // scale factors, biases and K2 (a model with every error term) too.
    let m = common::reference();
    let opts = McOptions { trials: 200, seed: Some(11), threads: None, last: m.stage("fine"), progress: None };
    let r = monte_carlo(&m, &opts).expect("runs");
    assert_eq!(r.failed, 0);
    // The fine stage's installation angles take the coarse stage's K2
    // uncertainty (`consider`) through their prior, which the trials hold
    // at the same K2: about the target only their lower limit holds.
    // Against the truth every fine parameter reaches 0.8 (issue 13).
    for p in &r.params {
        let e = p.efficiency_about_target.expect("bounded");
        let carried = p.stage == "fine" && p.name.starts_with("beta");
        assert!(e > 0.7 && (carried || e < 1.4), "{} {}: efficiency about target {e}", p.stage, p.name);
        if p.stage == "fine" {
            let e = p.efficiency.expect("truth");
            assert!(e > 0.8, "{}: efficiency {e}", p.name);
        }
    }
}

#[test]
fn design_beats_or_matches_the_paper_schedule() {
    // The paper's 18 positions are among the candidates (gimbal steps of
    // 45 degrees); a D-optimal choice of 18 cannot do worse.
    let m = common::model("models/space_stable_design.cal");
    let si = m.stage("coarse").unwrap();
    let cand = m.schedules.iter().position(|s| s.name == "candidates").unwrap();
    let paper = [
        (0, 0, 0),
        (0, 1, 0),
        (0, 2, 0),
        (1, 2, 0),
        (2, 2, 0),
        (2, 1, 0),
        (2, 4, 0),
        (2, 4, -1),
        (2, 4, -2),
        (3, 4, -2),
        (4, 4, -2),
        (4, 4, -1),
        (4, 5, 0),
        (3, 6, 0),
        (2, 7, 0),
        (2, 0, -1),
        (1, 0, -2),
        (0, 0, -3),
    ];
    let set: Vec<usize> = paper
        .iter()
        .map(|(a, b, c)| {
            m.schedules[cand].rows.iter().position(|r| r.label == format!("{a}.{b}.{c}")).expect("a candidate")
        })
        .collect();
    let d = calc::study::design::design(&m, si, cand, 18).unwrap();
    let paper_score = calc::study::design::score(&m, si, cand, &set).unwrap();
    assert!(d.log_det >= paper_score - 1e-9, "{} < {}", d.log_det, paper_score);
    assert!(d.crlb.iter().all(|c| c.is_some()));
    // The text is a schedule calc accepts.
    let text = format!("control t1, t2, t3 : rad\n{}", d.text);
    let l = calc::lang::loader::load_str("designed.cal", &text, &common::path("tests"));
    assert!(l.result.is_ok(), "{}", calc::base::diagnostic::render_all(l.diagnostics(), &l.sources));
}

#[test]
fn a_stage_measuring_what_an_earlier_one_left_is_compared_with_each_trials_target() {
    // `second` estimates r = b - b_first, which changes from trial to
    // trial. About each trial's own target the spread is that of its own
    // data (first principles: sigma / sqrt(4)), so the efficiency is 1
    // within the sampling error of 400 trials (sd sqrt(2/400) = 0.07);
    // about one noise-free target it would be 0.5 (the first stage's error
    // has the same variance).
    let s = common::Scratch::new(
        "mc-targets.cal",
        "model \"targets\"
        control u : 1
        param b = 0
        measure y : 1 = b + 0 * u noise 0.1 at 1 Hz
        schedule pts (u) dwell 1 s { 1: 1  2: 2  3: 3  4: 4 }
        stage first on pts {
          observe y
          estimate b
        }
        stage second on pts from first {
          param r = 0
          observe left: y - b ~ r
          estimate r
        }
        simulate { truth b = 1 }",
    );
    let m = calc::load(s.path()).unwrap();
    let opts = McOptions { trials: 400, seed: Some(3), threads: None, last: None, progress: None };
    let r = monte_carlo(&m, &opts).expect("runs");
    use calc::study::montecarlo::TargetKind;
    let first = r.params.iter().find(|p| p.stage == "first").unwrap();
    assert_eq!(first.target_kind, TargetKind::NoiseFree);
    let second = r.params.iter().find(|p| p.stage == "second").unwrap();
    assert_eq!(second.target_kind, TargetKind::GivenEarlier);
    let e = second.efficiency_about_target.unwrap();
    assert!(e > 0.78 && e < 1.25, "efficiency about each trial's target {e}");
}

#[test]
fn the_rank_one_search_chooses_as_the_reference_search_does() {
    // `design` tries candidates by the determinant lemma, `design_reference`
    // by factoring each try again: the same steps, so the same rows, in
    // both stages of the paper's model and for several K. Where one row
    // leaves most of the subspace to the ridge (the fine stage at K = 1,
    // log det -223), factoring again rounds the candidates' scores at 2e-11
    // of their size, above the search's tie tolerance: there the two may
    // pick different rows, but of the same score to that rounding.
    let m = common::model("models/space_stable_design.cal");
    let cand = m.schedules.iter().position(|s| s.name == "candidates").unwrap();
    for stage in ["coarse", "fine"] {
        let si = m.stage(stage).unwrap();
        for k in [1, 5, 18, 40] {
            let fast = calc::study::design::design(&m, si, cand, k).unwrap();
            let slow = calc::study::design::design_reference(&m, si, cand, k).unwrap();
            let close = (fast.log_det - slow.log_det).abs() <= 1e-10 * slow.log_det.abs();
            assert!(close, "{stage}, K = {k}: log det {} against {}", fast.log_det, slow.log_det);
            if fast.labels != slow.labels {
                assert!(slow.log_det < -200.0, "{stage}, K = {k}: a different choice where scores are resolved");
                continue;
            }
            assert_eq!(fast.log_det, slow.log_det, "{stage}, K = {k}");
            assert_eq!(fast.text, slow.text, "{stage}, K = {k}");
        }
    }
}

#[test]
fn a_forked_runner_runs_as_a_new_one() {
    // Monte Carlo's workers are forks of the runner of the noise-free run
    // (its compiled problems, without recompiling): a trial on a fork is
    // that trial on a new runner, to the bit, consider and re-execution
    // included.
    use calc::engine::pipeline::{Options, Runner};
    let m = common::reference();
    let base = Options { seed: Some(3), last: m.stage("fine"), ..Options::default() };
    let mut first = Runner::new(&m);
    first.run(&Options { noise_free: true, ..base.clone() }).expect("runs");
    let trial = Options { trial: 7, ..base };
    let forked = first.fork().run(&trial).expect("runs");
    let new = Runner::new(&m).run(&trial).expect("runs");
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(forked.stages.len(), new.stages.len());
    for (a, b) in forked.stages.iter().zip(&new.stages) {
        assert_eq!(bits(&a.values), bits(&b.values), "stage {}", a.stage);
        let cov = |s: &calc::engine::pipeline::StageResult| bits(s.covariance.as_ref().expect("covariance").as_slice());
        assert_eq!(cov(a), cov(b), "stage {}", a.stage);
        assert_eq!(a.passes.len(), b.passes.len());
    }
}

#[test]
fn a_runner_that_ran_a_trial_runs_the_next_as_a_new_one() {
    // A runner keeps the vectors its series kept their samples in (and the
    // samples a later stage shares) for the next run to fill: the second
    // of two trials of the whole reference, noise-free targets included,
    // is that trial on a new runner, to the bit. At a 10 min step, so that
    // the system-level series are short but still kept whole.
    use calc::engine::pipeline::{Options, Runner};
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/space_stable_18pos.cal");
    let m = calc::lang::loader::load_with(&path, &[("dt".into(), "10 min".into())]).result.expect("loads");
    let targets: Vec<usize> = ["harmonics", "attitude"].iter().map(|s| m.stage(s).expect("stage")).collect();
    let trial = |k: u64| Options { seed: Some(5), trial: k, targets: targets.clone(), ..Options::default() };
    let mut used = Runner::new(&m);
    used.run(&trial(1)).expect("runs");
    let again = used.run(&trial(2)).expect("runs");
    let new = Runner::new(&m).run(&trial(2)).expect("runs");
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(again.stages.len(), m.stages.len());
    assert_eq!(again.stages.len(), new.stages.len());
    for (a, b) in again.stages.iter().zip(&new.stages) {
        assert_eq!(bits(&a.values), bits(&b.values), "stage {}", a.stage);
        assert_eq!(a.target.as_deref().map(bits), b.target.as_deref().map(bits), "stage {}", a.stage);
        let cov = |s: &calc::engine::pipeline::StageResult| s.covariance.as_ref().map(|c| bits(c.as_slice()));
        assert_eq!(cov(a), cov(b), "stage {}", a.stage);
    }
    assert!(targets.iter().all(|t| again.stages[*t].target.is_some()), "the system-level stages have targets");
}

#[test]
fn positions_simulated_into_a_used_table_are_those_of_a_new_one() {
    // A runner simulates each pass's positions into the vectors of an
    // earlier pass's table: whatever it held (more rows, other sizes,
    // other labels), the rows are those of a new table, to the bit.
    use calc::engine::data::{
        Row, SimSpec, SimTape, Table, channel_tape, simulate_schedule_into, simulate_schedule_with,
    };
    let m = common::reference();
    let si = m.stage("coarse").expect("stage");
    let stage = &m.stages[si];
    let offsets = vec![0.0; m.controls.len()];
    let spec = |trial: u64| SimSpec {
        truth: m.simulate.truth.clone(),
        stream: calc::base::noise::Stream { seed: 9, stage: si as u64, trial, pass: 0 },
        offsets: offsets.clone(),
        noisy: true,
    };
    let mut sim = SimTape::new(channel_tape(&m, stage, &m.simulate.truth, &offsets).expect("tape"));
    let want = simulate_schedule_with(&m, stage, &mut sim, &spec(1)).expect("simulates");
    let bits = |r: &Row| {
        let b = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        (b(&r.controls), r.time.to_bits(), b(&r.data), b(&r.sigma))
    };
    let junk = Row { controls: vec![7.0; 1], time: 3.0, data: vec![1.0; 40], sigma: vec![2.0; 2] };
    let used = [
        Table { labels: vec!["x".repeat(50); 30], rows: (0..30).map(|_| junk.clone()).collect() },
        Table { labels: vec!["y".into(); 2], rows: vec![junk.clone(), junk.clone()] },
        simulate_schedule_with(&m, stage, &mut sim, &spec(2)).expect("simulates"),
    ];
    for mut t in used {
        simulate_schedule_into(&m, stage, &mut sim, &spec(1), &mut t).expect("simulates");
        assert_eq!(t.labels, want.labels);
        assert_eq!(t.rows.iter().map(bits).collect::<Vec<_>>(), want.rows.iter().map(bits).collect::<Vec<_>>());
    }
}
