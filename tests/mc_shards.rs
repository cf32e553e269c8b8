//! Sharded Monte Carlo (docs/cli.md, `calc mc --shard`): the parts of any
//! number of shards merge to the single-process report bit for bit, and
//! parts of different runs, missing or repeated shards are refused.

mod common;

use calc::study::mc_reduce::{McPart, Shard};
use calc::study::montecarlo::{McOptions, merge, monte_carlo, run_part};
use common::{calc, stderr, stdout};
use std::path::PathBuf;

const MODEL: &str = "models/space_stable_18pos.cal";

/// A folder of this test's own, emptied first.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("calc-mc-shards-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes the parts of `count` shards with `calc mc --shard` and returns their paths.
fn parts(dir: &std::path::Path, extra: &[&str], count: usize) -> Vec<String> {
    (0..count)
        .map(|i| {
            let out = dir.join(format!("part{i}of{count}.json")).display().to_string();
            let shard = format!("{i}/{count}");
            let mut args = vec!["mc", MODEL];
            args.extend_from_slice(extra);
            args.extend_from_slice(&["--shard", &shard, "--out", &out]);
            let o = calc(&args);
            assert_eq!(o.status.code(), Some(0), "{args:?}: {}", stderr(&o));
            assert!(stdout(&o).is_empty(), "a shard writes its part, not a report");
            out
        })
        .collect()
}

fn merged(parts: &[String], format: &str) -> std::process::Output {
    let mut args = vec!["mc", "merge"];
    args.extend(parts.iter().map(String::as_str));
    args.extend_from_slice(&["--format", format]);
    calc(&args)
}

#[test]
fn cli_parts_merge_to_the_single_run_bit_for_bit() {
    let dir = scratch("cli");
    // 300 trials: blocks of 2 (at most 256 blocks), 150 of them; shard
    // counts that divide them, do not, and exceed them.
    let run = ["--trials", "300", "--stage", "coarse", "--seed", "7"];
    let mut single_args = vec!["mc", MODEL];
    single_args.extend_from_slice(&run);
    for format in ["json", "table"] {
        let mut a = single_args.clone();
        a.extend_from_slice(&["--format", format]);
        let single = calc(&a);
        assert_eq!(single.status.code(), Some(0), "{}", stderr(&single));
        for count in [1, 4, 7, 160] {
            let ps = parts(&dir, &run, count);
            let m = merged(&ps, format);
            assert_eq!(m.status.code(), Some(0), "{}", stderr(&m));
            assert_eq!(stdout(&m), stdout(&single), "{count} shards, {format}");
            // The order the parts are given in does not matter.
            let reversed: Vec<String> = ps.iter().rev().cloned().collect();
            assert_eq!(stdout(&merged(&reversed, format)), stdout(&single), "{count} shards reversed");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn every_stage_of_the_reference_model_merges_exactly() {
    // Every stage of the reference model, the later ones with per-trial targets: 6
    // trials (blocks of 1) over 4 shards of 1 or 2 trials each.
    let m = common::reference();
    let opts = McOptions { trials: 6, seed: Some(3), threads: None, last: None, progress: None };
    let single = serde_json::to_string(&monte_carlo(&m, &opts).expect("runs")).unwrap();
    let parts: Vec<(String, McPart)> = (0..4)
        .map(|i| {
            let part = run_part(&m, &opts, Shard::new(i, 4).unwrap()).expect("runs");
            // Through JSON, as the files carry it.
            let text = serde_json::to_string(&part).unwrap();
            (format!("part {i}"), McPart::from_json(&text).expect("reads back"))
        })
        .collect();
    assert_eq!(serde_json::to_string(&merge(&parts).expect("merges")).unwrap(), single);
}

#[test]
fn parts_of_different_runs_or_incomplete_sets_are_refused() {
    let dir = scratch("refuse");
    let base = ["--trials", "40", "--stage", "coarse"];
    let ps = parts(&dir, &base, 2);
    let refused = |files: &[String], want: &str| {
        let o = merged(files, "json");
        assert_eq!(o.status.code(), Some(2), "{files:?}");
        assert!(stdout(&o).is_empty());
        assert!(stderr(&o).contains(want), "{files:?}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"));
    };
    refused(&ps[..1], "shard 1/2 missing");
    refused(&[ps[0].clone(), ps[0].clone(), ps[1].clone()], "shard 0/2 is given twice");

    let other = scratch("refuse-other");
    let seeded = parts(&other, &["--trials", "40", "--stage", "coarse", "--seed", "99"], 2);
    refused(&[ps[0].clone(), seeded[1].clone()], "seeds");
    let more = parts(&other, &["--trials", "41", "--stage", "coarse"], 2);
    refused(&[ps[0].clone(), more[1].clone()], "trial counts");
    let three = parts(&other, &base, 3);
    refused(&[ps[0].clone(), three[1].clone()], "shard counts");
    let set = parts(&other, &["--trials", "40", "--stage", "coarse", "--set", "coarse_dwell=80 s"], 2);
    refused(&[ps[0].clone(), set[1].clone()], "parts of different runs: models");

    let junk = dir.join("junk.json");
    std::fs::write(&junk, "{\"format\": 1}").unwrap();
    refused(&[ps[0].clone(), junk.display().to_string()], "not a part of a `calc mc --shard` run");
    refused(&[ps[0].clone(), dir.join("absent.json").display().to_string()], "cannot read");

    // The command line: a shard needs a file, and an index below its count.
    let o = calc(&["mc", MODEL, "--trials", "4", "--shard", "0/2"]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    let out = dir.join("x.json").display().to_string();
    for bad in ["2/2", "0/0", "a/b", "1"] {
        let o = calc(&["mc", MODEL, "--trials", "4", "--shard", bad, "--out", &out]);
        assert_eq!(o.status.code(), Some(64), "--shard {bad}: {}", stderr(&o));
    }
    let o = calc(&["mc", MODEL, "--trials", "4", "--out", MODEL]);
    assert_eq!(o.status.code(), Some(64), "the model is not overwritten: {}", stderr(&o));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&other);
}
