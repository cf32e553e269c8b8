//! The reduction of Monte Carlo trials, and its parts for sharded runs.
//!
//! Trials are summed in fixed blocks (their length depends on the number
//! of trials only, [`block_len`]), each block from zero in trial order, and
//! the blocks are then added up in block order. A shard (`--shard I/N`)
//! runs whole blocks and keeps each block's sums apart in an [`McPart`];
//! [`merge`] adds the blocks of all shards in block order, which are the
//! very floating-point operations the single process does, so the merged
//! report equals the single run's bit for bit whatever `N`. A part holds
//! every float as its IEEE-754 bits (a JSON integer): decimal text would
//! lose NaN and need an exactly rounding parser.

use crate::base::diagnostic::{Diagnostic, Kind};
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// The most blocks a run is cut into: bounds the size of the parts.
pub const MAX_BLOCKS: usize = 256;

/// What a part file says it is ([`McPart::format`]).
pub const PART_FORMAT: &str = "calc mc part";

/// The version of the part format; [`merge`] refuses others.
pub const PART_VERSION: u32 = 2;

/// Trials per block: `trials / MAX_BLOCKS` rounded up, so a run has at
/// most [`MAX_BLOCKS`] blocks. It depends on nothing but `trials`, so
/// every shard cuts the run the same way.
pub fn block_len(trials: usize) -> usize {
    trials.div_ceil(MAX_BLOCKS).max(1)
}

/// The trials of block `b` (0-based trial indices; trial `k` uses noise
/// stream `k + 1`).
pub fn block_trials(trials: usize, b: usize) -> Range<usize> {
    let l = block_len(trials);
    (b * l).min(trials)..((b + 1) * l).min(trials)
}

/// The number of blocks of a run of `trials`.
pub fn n_blocks(trials: usize) -> usize {
    trials.div_ceil(block_len(trials))
}

/// One shard of a run: `index` from 0 to `count - 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole run as one shard.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// A checked shard: `count` at least 1, `index` below it.
    pub fn new(index: usize, count: usize) -> Result<Shard, String> {
        if count == 0 {
            Err("the number of shards must be at least 1".into())
        } else if index >= count {
            Err(format!("shard {index} of {count}: the index counts from 0 and must be below {count}"))
        } else {
            Ok(Shard { index, count })
        }
    }

    /// `I/N`, as the command line writes it.
    pub fn parse(text: &str) -> Result<Shard, String> {
        let bad = || format!("`{text}`: expected I/N, the shard index from 0 and the number of shards (`0/4`)");
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let i = i.trim().parse::<usize>().map_err(|_| bad())?;
        let n = n.trim().parse::<usize>().map_err(|_| bad())?;
        Shard::new(i, n)
    }

    /// The blocks this shard runs: a contiguous share of the `n` blocks.
    pub fn blocks(&self, n: usize) -> Range<usize> {
        // In u128: a part read from a file may hold any count.
        let at = |i: usize| (i as u128 * n as u128 / self.count.max(1) as u128) as usize;
        at(self.index)..at(self.index.saturating_add(1))
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// f64 as its bits, so that a part reads back exactly (NaN included).
mod bits {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(x.to_bits())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        u64::deserialize(d).map(f64::from_bits)
    }

    pub mod opt {
        use serde::{Deserialize, Deserializer, Serializer};

        pub fn serialize<S: Serializer>(x: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
            match x {
                Some(v) => s.serialize_some(&v.to_bits()),
                None => s.serialize_none(),
            }
        }

        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
            Option::<u64>::deserialize(d).map(|o| o.map(f64::from_bits))
        }
    }
}

/// What the statistics of one estimated unknown need from the noise-free
/// run, fixed before any trial (every shard computes the same).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamPlan {
    pub stage: String,
    pub name: String,
    pub unit: String,
    /// SI per display unit.
    #[serde(with = "bits")]
    pub scale: f64,
    #[serde(with = "bits::opt")]
    pub truth: Option<f64>,
    /// The noise-free estimate.
    #[serde(with = "bits")]
    pub target: f64,
    /// The noise-free run's sigma (the Cramer-Rao bound as declared).
    #[serde(with = "bits::opt")]
    pub crlb: Option<f64>,
    /// The same without what `consider` carried in, where it carried any.
    #[serde(with = "bits::opt")]
    pub crlb_own: Option<f64>,
    /// Every considered parameter of the stage has a declared prior.
    pub declared: bool,
}

/// Sums of one unknown over the good trials of a block (or of blocks).
/// Every statistic is a mean about a point known before the trials (zero,
/// the noise-free run's error, its estimate), so plain sums are exact
/// where Welford's update would be needed for a mean about the sample
/// mean. They start at -0.0, as `Iterator::sum` does, so that adding the
/// first block to an empty total is exact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sums {
    /// Every good trial had a truth for this unknown.
    pub all_truths: bool,
    /// Every good trial had a target of its own (`Options::targets`).
    pub all_targets: bool,
    /// Squared distance from each trial's own target.
    #[serde(with = "bits")]
    pub about_own2: f64,
    #[serde(with = "bits")]
    pub sigma: f64,
    #[serde(with = "bits")]
    pub error: f64,
    #[serde(with = "bits")]
    pub error2: f64,
    #[serde(with = "bits")]
    pub error2_about: f64,
    #[serde(with = "bits")]
    pub about_target2: f64,
}

impl Default for Sums {
    fn default() -> Sums {
        Sums {
            all_truths: true,
            all_targets: true,
            about_own2: -0.0,
            sigma: -0.0,
            error: -0.0,
            error2: -0.0,
            error2_about: -0.0,
            about_target2: -0.0,
        }
    }
}

impl Sums {
    /// Adds one good trial's estimate `value`, its `sigma`, the trial's
    /// truth and own target.
    pub fn add(&mut self, plan: &ParamPlan, value: f64, sigma: f64, truth: Option<f64>, own: Option<f64>) {
        self.sigma += sigma;
        self.about_target2 += (value - plan.target) * (value - plan.target);
        match own {
            Some(t) => self.about_own2 += (value - t) * (value - t),
            None => self.all_targets = false,
        }
        match (truth, plan.truth) {
            (Some(tr), Some(t)) => {
                let e = value - tr;
                let offset = plan.target - t;
                self.error += e;
                self.error2 += e * e;
                self.error2_about += (e - offset) * (e - offset);
            }
            _ => self.all_truths = false,
        }
    }

    /// Adds the sums of a later block.
    fn combine(&mut self, b: &Sums) {
        self.all_truths &= b.all_truths;
        self.all_targets &= b.all_targets;
        self.about_own2 += b.about_own2;
        self.sigma += b.sigma;
        self.error += b.error;
        self.error2 += b.error2;
        self.error2_about += b.error2_about;
        self.about_target2 += b.about_target2;
    }
}

/// The normalised estimation error squared of one stage, `e' P^-1 e` with
/// `e` the error of its estimates against the truth and `P` the trial's
/// covariance, summed over the trials that have both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NeesSums {
    #[serde(with = "bits")]
    pub sum: f64,
    pub trials: usize,
    /// The stage's estimated unknowns.
    pub dof: usize,
}

impl Default for NeesSums {
    fn default() -> NeesSums {
        NeesSums { sum: -0.0, trials: 0, dof: 0 }
    }
}

impl NeesSums {
    pub fn add(&mut self, nees: f64, dof: usize) {
        self.sum += nees;
        self.trials += 1;
        self.dof = dof;
    }

    fn combine(&mut self, b: &NeesSums) {
        self.sum += b.sum;
        self.trials += b.trials;
        self.dof = self.dof.max(b.dof);
    }
}

/// Whether a stage's covariance holds over the trials, jointly: the mean
/// NEES is the number of its unknowns if it does, and the sum over
/// `trials` is chi-square on `trials * parameters` degrees of freedom.
#[derive(Debug, Clone, Serialize)]
pub struct StageNees {
    pub stage: String,
    pub parameters: usize,
    pub trials: usize,
    pub mean: f64,
    pub chi2: f64,
    pub dof: usize,
    /// Two-sided: the chance of a sum this far from its mean, either way.
    pub p: f64,
}

/// One block's trials reduced: counts, and sums per unknown in the order
/// of [`McPart::params`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Block {
    pub index: usize,
    /// Trials in which every stage converged and fitted.
    pub good: usize,
    /// Trials that stopped at a stage that fits poorly.
    pub poor_fit: usize,
    pub sums: Vec<Sums>,
    /// Per stage, in the order of [`McPart::stages`].
    pub nees: Vec<NeesSums>,
}

/// What one shard of a Monte Carlo run found: the file of `calc mc
/// --shard I/N --out PART.json`, merged by `calc mc merge`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct McPart {
    /// [`PART_FORMAT`].
    pub format: String,
    /// [`PART_VERSION`].
    pub version: u32,
    pub model: String,
    /// SHA-256 of the texts of the model's files and overrides, in order.
    pub fingerprint: String,
    pub seed: u64,
    pub trials: usize,
    /// The stages run, in order.
    pub stages: Vec<String>,
    /// [`block_len`] of `trials`.
    pub block_trials: usize,
    pub shard: Shard,
    pub params: Vec<ParamPlan>,
    /// The shard's blocks, in order ([`Shard::blocks`]).
    pub blocks: Vec<Block>,
}

/// The statistics of one estimated unknown.
#[derive(Debug, Clone, Serialize)]
pub struct McParam {
    pub stage: String,
    pub name: String,
    pub unit: String,
    /// All SI.
    pub truth: Option<f64>,
    /// The noise-free estimate.
    pub target: f64,
    /// Cramer-Rao bound (1-sigma) of the stage as declared.
    pub crlb: Option<f64>,
    /// Mean error against the truth.
    pub bias: Option<f64>,
    /// RMS error against the truth.
    pub rms: Option<f64>,
    pub mean_sigma: f64,
    /// CRLB^2 / mean squared error against the truth.
    pub efficiency: Option<f64>,
    /// CRLB^2 / mean squared error about the target, the CRLB without what
    /// `consider` carried in (held at the target's values).
    pub efficiency_about_target: Option<f64>,
    /// What "about target" is about: `noise_free`, the noise-free run's
    /// estimate, or `given_earlier`, each trial's own (this stage run
    /// again without noise on the trial's earlier estimates), compared
    /// with the stage's covariance before `consider`.
    pub target_kind: TargetKind,
    /// Display-unit scale (SI per display unit).
    pub scale: f64,
}

/// The reference of "about target" (see [`McParam::target_kind`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetKind {
    NoiseFree,
    GivenEarlier,
}

/// The result of `calc mc`.
#[derive(Debug, Clone, Serialize)]
pub struct McReport {
    pub model: String,
    pub trials: usize,
    /// Trials in which some stage did not converge (left out of the
    /// statistics).
    pub failed: usize,
    /// Trials that stopped at a stage whose fit the noise model rejects
    /// (`poor_fit`; left out of the statistics, not counted in `failed`).
    /// With a right noise model, about `p_min` per stage and trial.
    pub poor_fit: usize,
    pub params: Vec<McParam>,
    /// Per stage with a truth for every estimate: the joint test of its
    /// covariance.
    pub consistency: Vec<StageNees>,
}

impl McPart {
    /// A part read back from its JSON text.
    pub fn from_json(text: &str) -> Result<McPart, Diagnostic> {
        let part: McPart = serde_json::from_str(text)
            .map_err(|e| Diagnostic::error(Kind::Data, format!("not a part of a `calc mc --shard` run: {e}")))?;
        if part.format != PART_FORMAT || part.version != PART_VERSION {
            return Err(Diagnostic::error(
                Kind::Data,
                format!(
                    "a part of format `{}` version {}; this calc reads `{PART_FORMAT}` version {PART_VERSION}",
                    part.format, part.version
                ),
            ));
        }
        Ok(part)
    }
}

fn data_error(message: String) -> Diagnostic {
    Diagnostic::error(Kind::Data, message)
}

/// Checks that `parts` (each with a name for messages, such as its file)
/// are the shards of one run, every shard once, each holding its own
/// blocks.
fn check(parts: &[(String, McPart)]) -> Result<(), Diagnostic> {
    let Some((name0, p0)) = parts.first() else {
        return Err(data_error("no parts to merge".into()));
    };
    for (name, p) in &parts[1..] {
        let differ = |what: &str, a: String, b: String| {
            Err(data_error(format!("`{name0}` and `{name}` are parts of different runs: {what} {a} and {b}")))
        };
        if p.fingerprint != p0.fingerprint || p.model != p0.model {
            let short = |f: &str| f.chars().take(12).collect::<String>();
            return differ(
                "models",
                format!("`{}` ({})", p0.model, short(&p0.fingerprint)),
                format!("`{}` ({})", p.model, short(&p.fingerprint)),
            );
        }
        if p.seed != p0.seed {
            return differ("seeds", p0.seed.to_string(), p.seed.to_string());
        }
        if p.trials != p0.trials {
            return differ("trial counts", p0.trials.to_string(), p.trials.to_string());
        }
        if p.stages != p0.stages {
            return differ("stages", p0.stages.join(","), p.stages.join(","));
        }
        if p.shard.count != p0.shard.count {
            return differ("shard counts", p0.shard.count.to_string(), p.shard.count.to_string());
        }
        if p.params != p0.params || p.block_trials != p0.block_trials {
            return Err(data_error(format!(
                "`{name0}` and `{name}` name the same model and seed but their noise-free runs differ (another calc?)"
            )));
        }
    }
    let count = p0.shard.count;
    let mut seen: std::collections::BTreeMap<usize, &str> = Default::default();
    for (name, p) in parts {
        if p.shard.index >= count {
            return Err(data_error(format!("`{name}`: shard {} is not below its count", p.shard)));
        }
        if let Some(first) = seen.insert(p.shard.index, name) {
            return Err(data_error(format!("shard {} is given twice: `{first}` and `{name}`", p.shard)));
        }
        let want: Vec<usize> = p.shard.blocks(n_blocks(p.trials)).collect();
        let have: Vec<usize> = p.blocks.iter().map(|b| b.index).collect();
        let counts_fit =
            |b: &Block| b.good.checked_add(b.poor_fit).is_some_and(|n| n <= block_trials(p.trials, b.index).len());
        if want != have || p.blocks.iter().any(|b| b.sums.len() != p.params.len() || !counts_fit(b)) {
            return Err(data_error(format!("`{name}` does not hold the blocks of shard {} (damaged?)", p.shard)));
        }
    }
    // The first few missing shards (the count may be anything a file says).
    let missing: Vec<String> =
        (0..count).filter(|i| !seen.contains_key(i)).take(8).map(|i| Shard { index: i, count }.to_string()).collect();
    if !missing.is_empty() {
        let s = if missing.len() == 1 { "" } else { "s" };
        let more = if count - seen.len() > missing.len() { ", ..." } else { "" };
        let msg = format!("shard{s} {}{more} missing: every shard of the run is needed", missing.join(", "));
        return Err(data_error(msg).with_help(format!("run `calc mc ... --shard I/{count} --out PART.json` for each")));
    }
    Ok(())
}

/// The report of the run the parts are the shards of: their blocks added
/// in block order, exactly as the single process adds them.
pub fn merge(parts: &[(String, McPart)]) -> Result<McReport, Diagnostic> {
    check(parts)?;
    let mut sorted: Vec<&McPart> = parts.iter().map(|(_, p)| p).collect();
    sorted.sort_by_key(|p| p.shard.index);
    let p0 = sorted[0];
    let mut total = vec![Sums::default(); p0.params.len()];
    let mut nees = vec![NeesSums::default(); p0.stages.len()];
    let (mut good, mut poor_fit) = (0, 0);
    for b in sorted.iter().flat_map(|p| &p.blocks) {
        good += b.good;
        poor_fit += b.poor_fit;
        for (t, s) in total.iter_mut().zip(&b.sums) {
            t.combine(s);
        }
        for (t, s) in nees.iter_mut().zip(&b.nees) {
            t.combine(s);
        }
    }
    let params = p0.params.iter().zip(&total).map(|(plan, acc)| finish(plan, acc, good)).collect();
    let consistency = p0
        .stages
        .iter()
        .zip(&nees)
        .filter(|(_, n)| n.trials > 0 && n.dof > 0)
        .map(|(stage, n)| {
            let dof = n.trials * n.dof;
            let (lo, hi) = (crate::base::special::chi2_cdf(n.sum, dof), crate::base::special::chi2_sf(n.sum, dof));
            StageNees {
                stage: stage.clone(),
                parameters: n.dof,
                trials: n.trials,
                mean: n.sum / n.trials as f64,
                chi2: n.sum,
                dof,
                p: (2.0 * lo.min(hi)).min(1.0),
            }
        })
        .collect();
    Ok(McReport {
        model: p0.model.clone(),
        trials: p0.trials,
        failed: p0.trials - good - poor_fit,
        poor_fit,
        params,
        consistency,
    })
}

/// The statistics of one unknown from its sums over the `good` trials.
fn finish(plan: &ParamPlan, acc: &Sums, good: usize) -> McParam {
    let n = good.max(1) as f64;
    let given_earlier = acc.all_targets && good > 0;
    // About a target, the considered parameters hold the same values as in
    // the trial (its own target's rerun holds the trial's; every trial holds
    // a declared `prior`'s at the same value), so the spread is compared
    // with the stage's covariance without what `consider` carried in. Held
    // at each trial's earlier estimates, they move the spread about the
    // noise-free target, and the whole covariance stays.
    let own = match plan.crlb_own {
        Some(c) if given_earlier || plan.declared => Some(c),
        _ => plan.crlb,
    };
    let (bias, rms, efficiency) = match plan.truth {
        Some(_) if acc.all_truths && good > 0 => {
            let m = acc.error2 / n;
            (Some(acc.error / n), Some(m.sqrt()), plan.crlb.map(|c| c * c / m))
        }
        _ => (None, None, None),
    };
    // About the noise-free estimate: against each trial's own truth with
    // the noise-free run's error taken off, where there is one.
    let mt = if given_earlier {
        acc.about_own2
    } else if plan.truth.is_some() && acc.all_truths {
        acc.error2_about
    } else {
        acc.about_target2
    } / n;
    McParam {
        stage: plan.stage.clone(),
        name: plan.name.clone(),
        unit: plan.unit.clone(),
        truth: plan.truth,
        target: plan.target,
        crlb: plan.crlb,
        bias,
        rms,
        mean_sigma: acc.sigma / n,
        efficiency,
        efficiency_about_target: own.map(|c| c * c / mt),
        target_kind: if given_earlier { TargetKind::GivenEarlier } else { TargetKind::NoiseFree },
        scale: plan.scale,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_own_every_block_once_in_order() {
        for trials in [1, 7, 255, 256, 257, 1000, 100_000] {
            let n = n_blocks(trials);
            assert!(n <= MAX_BLOCKS);
            let covered: Vec<usize> = (0..n).flat_map(|b| block_trials(trials, b)).collect();
            assert_eq!(covered, (0..trials).collect::<Vec<_>>(), "{trials} trials");
            for count in [1, 2, 3, 4, 9, 300] {
                let owned: Vec<usize> = (0..count).flat_map(|i| Shard { index: i, count }.blocks(n)).collect();
                assert_eq!(owned, (0..n).collect::<Vec<_>>(), "{trials} trials, {count} shards");
            }
        }
    }

    #[test]
    fn hostile_parts_are_refused_without_panicking() {
        let mut part = McPart {
            format: PART_FORMAT.into(),
            version: PART_VERSION,
            model: "m".into(),
            fingerprint: "é".repeat(20),
            seed: 1,
            trials: usize::MAX,
            stages: vec![],
            block_trials: 1,
            shard: Shard { index: usize::MAX - 1, count: usize::MAX },
            params: vec![],
            blocks: vec![Block { index: 0, good: usize::MAX, poor_fit: usize::MAX, sums: vec![], nees: vec![] }],
        };
        assert!(merge(&[("a".into(), part.clone())]).is_err());
        part.shard = Shard { index: 0, count: 1 };
        part.trials = 3;
        assert!(merge(&[("a".into(), part.clone())]).is_err());
        let mut other = part.clone();
        other.fingerprint = "x".into();
        assert!(merge(&[("a".into(), part), ("b".into(), other)]).is_err());
    }

    #[test]
    fn shard_text() {
        assert_eq!(Shard::parse("2/4"), Ok(Shard { index: 2, count: 4 }));
        assert!(Shard::parse("4/4").is_err());
        assert!(Shard::parse("0/0").is_err());
        assert!(Shard::parse("1").is_err());
        assert!(Shard::parse("-1/3").is_err());
    }
}
