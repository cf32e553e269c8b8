//! The samples a simulated time-series stage saw, made again after the run.
//!
//! A time-series stage whose data the run simulates never holds them: each
//! sample is computed when the solver reads it ([`SimulatedSeries`]). A
//! sample is a function of the truth, the noise stream (seed, stage,
//! trial, pass) and the control offsets its pass started from, all of
//! which the run and its result record. So `calc simulate` and `calc plot`
//! make them again here, one at a time, instead of keeping every row of the
//! run ([`Options::keep_rows`]): their memory does not grow with the
//! number of samples. A test compares the two, bit for bit.

use crate::base::diagnostic::Diagnostic;
use crate::base::noise::Stream;
use crate::engine::data::{SimSpec, SimulatedSeries};
use crate::engine::pipeline::{Options, RunResult};
use crate::lang::model::{Model, StageSource};

/// The series of every pass of stage `si` in `run`, which ran with `opts`;
/// `None` where the stage's rows are not a simulated time series (a
/// schedule, intervals of a recording, a data file in `opts`), or the stage
/// did not run.
pub fn passes(
    model: &Model,
    run: &RunResult,
    si: usize,
    opts: &Options,
) -> Result<Option<Vec<SimulatedSeries>>, Diagnostic> {
    let stage = &model.stages[si];
    // A state-space stage's samples depend on its simulated states: it
    // keeps them as it runs (they come in lockstep with the filter).
    if !matches!(stage.source, StageSource::Time { .. })
        || opts.data.contains_key(&si)
        || !stage.sets.is_empty()
        || stage.dynamics.is_some()
    {
        return Ok(None);
    }
    let Some(pos) = run.stages.iter().position(|r| r.stage == si) else { return Ok(None) };
    let sr = &run.stages[pos];
    // The offsets the stage started from: those the stage before it left.
    let mut offsets = match pos {
        0 => vec![0.0; model.controls.len()],
        _ => run.stages[pos - 1].offsets.clone(),
    };
    let seed = opts.seed.unwrap_or(model.simulate.seed);
    let mut out = Vec::with_capacity(sr.passes.len());
    for (p, pass) in sr.passes.iter().enumerate() {
        let spec = SimSpec {
            truth: model.simulate.truth.clone(),
            stream: Stream { seed, stage: stage.stream.unwrap_or(si) as u64, trial: opts.trial, pass: p as u64 },
            offsets: offsets.clone(),
            noisy: !opts.noise_free,
        };
        // Each is read once: nothing to keep.
        out.push(SimulatedSeries::new(model, stage, &spec)?.streaming());
        // A `repeat ... adjust` moves the controls for the next pass.
        for (c, amount) in &pass.adjust {
            offsets[*c] += amount;
        }
    }
    Ok(Some(out))
}
