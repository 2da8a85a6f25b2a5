//! The experiment layer: what an evaluation over simulated episodes produces and reads back.
//!
//! It holds the results of rollouts and their summary (`sim eval`'s `episodes.jsonl` and
//! `summary.json`), with the episode ranges and file names the experiments share, and
//! ([`rollouts`]) the rollouts on the simulated rig and the resumable, parallel evaluation
//! over episodes that `sim eval` runs; the commands of `autointervene sim` and the Python
//! package read and write them through here.

use std::path::Path;

pub mod demo;
pub mod demos;
pub mod deploy;
pub mod handoff;
pub mod open;
pub mod progress;
pub mod report;
pub mod rollouts;
pub mod stages;

use anyhow::{bail, Context as _, Result};
use robot::operator::Outcome;
use serde::{Deserialize, Serialize};

/// First episode index of the calibration set.
pub const CALIBRATION_EPISODES: u64 = 100_000;

/// First episode index of `sim eval`.
pub const EVAL_EPISODES: u64 = 200_000;

/// File-name prefix of rollout recordings.
pub const ROLLOUT_PREFIX: &str = "rollout";

/// File-name prefix of demonstration recordings.
pub const DEMO_PREFIX: &str = "demo";

/// One rollout's result, as `sim rollout` prints it and `sim eval` lists it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RolloutResult {
    /// The recording.
    pub recording: String,
    /// Task name.
    pub task: String,
    /// Episode index.
    pub episode: u64,
    /// The perturbation plan (`none`, `random` or a perturbation).
    pub plan: String,
    /// The episode's perturbation, if any (a `random` plan's draw).
    pub perturbation: Option<String>,
    /// Who switched.
    pub monitor: String,
    /// How it ended.
    pub outcome: Outcome,
    /// Who judged it.
    pub judged_by: String,
    /// Steps executed (30 Hz).
    pub steps: u64,
    /// Steps under operator authority.
    pub operator_steps: u64,
    /// Cut-ins by the monitor.
    pub cut_ins: u64,
    /// Cut-outs by the monitor.
    pub cut_outs: u64,
    /// Faults.
    pub faults: u64,
    /// Wall-clock seconds the episode took.
    pub wall_s: f64,
}

impl RolloutResult {
    /// Whether the episode succeeded with time under operator authority: the data a round
    /// keeps, whoever switched (the monitor's cut-in, the Human observer's takeover, a fault's
    /// hold), since the operator intervals are what `segments extract` cuts.
    pub fn intervened_success(&self) -> bool {
        self.outcome == Outcome::Success && self.operator_steps > 0
    }
}

/// `sim eval`'s summary (DIR/summary.json).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Task name.
    pub task: String,
    /// The perturbation plan (`none`, `random` or a perturbation).
    pub plan: String,
    /// Who switched.
    pub monitor: String,
    /// The policy package.
    pub policy: String,
    /// Base seed.
    pub seed: u64,
    /// Episode indices run, first..=last.
    pub episodes: [u64; 2],
    /// Success with its 95% Wilson interval.
    pub success: runtime::metrics::Rate,
    /// Success per drawn perturbation (`none` for nominal episodes).
    pub by_perturbation: std::collections::BTreeMap<String, runtime::metrics::Rate>,
    /// Successful episodes with time under operator authority (what a round's data keeps).
    pub successful_with_intervention: u64,
    /// Mean fraction of steps under operator authority.
    pub operator_fraction: f64,
    /// Mean seconds under operator authority per episode (steps at 30 Hz).
    pub operator_s: f64,
    /// Mean cut-ins per episode.
    pub cut_ins: f64,
    /// Episodes that ended in a fault.
    pub faulted: u64,
    /// Wall-clock seconds of the episodes run (this invocation and earlier ones).
    pub wall_s: f64,
}

impl EvalSummary {
    /// Reads DIR/summary.json. The rates are recomputed from their counts, not taken as
    /// stored: summaries written before the rounding fix in `runtime::metrics::wilson` hold a
    /// lower end just above 0 for 0 successes, which the reports refuse.
    pub fn load(path: &Path) -> Result<EvalSummary> {
        let text = fileio::read_input_to_string(path)
            .with_context(|| format!("reading {}", path.display()))?;
        let mut sum: EvalSummary =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let fresh =
            |r: &runtime::metrics::Rate| runtime::metrics::Rate::new(r.successes, r.episodes);
        sum.success = fresh(&sum.success);
        for r in sum.by_perturbation.values_mut() {
            *r = fresh(r);
        }
        Ok(sum)
    }
}

/// Reads a results list (JSON lines, one [`RolloutResult`] each); a missing file is an empty
/// list, and a last line cut short by an interruption is dropped (its episode runs again).
pub fn read_results(path: &Path) -> Result<Vec<RolloutResult>> {
    let text = match fileio::read_input_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        // A line cut short by an interruption is the last one; it is run again.
        match serde_json::from_str::<RolloutResult>(line) {
            Ok(r) => out.push(r),
            Err(e) if n + 1 == text.lines().count() => {
                tracing::warn!("{}: ignoring an incomplete last line ({e})", path.display())
            }
            Err(e) => bail!("{} line {}: {e}", path.display(), n + 1),
        }
    }
    Ok(out)
}

/// What an evaluation was: the fields of its summary that its results do not hold.
#[derive(Debug, Clone)]
pub struct EvalIdentity {
    /// Task name.
    pub task: String,
    /// The perturbation plan (`none`, `random` or a perturbation).
    pub plan: String,
    /// Who switched.
    pub monitor: String,
    /// The policy package, as given.
    pub policy: String,
    /// Base seed.
    pub seed: u64,
    /// The first episode asked for (the summary's range where no episode has run).
    pub first_episode: u64,
}

/// The summary of `results` (in episode order) of the evaluation `id`.
pub fn summarize(id: &EvalIdentity, results: &[RolloutResult]) -> EvalSummary {
    let n = results.len().max(1) as f64;
    let successes = results
        .iter()
        .filter(|r| r.outcome == Outcome::Success)
        .count() as u64;
    EvalSummary {
        task: id.task.clone(),
        plan: id.plan.clone(),
        monitor: id.monitor.clone(),
        policy: id.policy.clone(),
        seed: id.seed,
        episodes: [
            results.first().map_or(id.first_episode, |r| r.episode),
            results.last().map_or(id.first_episode, |r| r.episode),
        ],
        success: runtime::metrics::Rate::new(successes, results.len() as u64),
        by_perturbation: {
            let mut m = std::collections::BTreeMap::<String, (u64, u64)>::new();
            for r in results {
                let e = m
                    .entry(r.perturbation.clone().unwrap_or_else(|| "none".into()))
                    .or_default();
                e.0 += u64::from(r.outcome == Outcome::Success);
                e.1 += 1;
            }
            m.into_iter()
                .map(|(k, (s, n))| (k, runtime::metrics::Rate::new(s, n)))
                .collect()
        },
        successful_with_intervention: results.iter().filter(|r| r.intervened_success()).count()
            as u64,
        operator_fraction: results
            .iter()
            .map(|r| r.operator_steps as f64 / r.steps.max(1) as f64)
            .sum::<f64>()
            / n,
        operator_s: results
            .iter()
            .map(|r| r.operator_steps as f64 / 30.0)
            .sum::<f64>()
            / n,
        cut_ins: results.iter().map(|r| r.cut_ins as f64).sum::<f64>() / n,
        faulted: results.iter().filter(|r| r.judged_by == "fault").count() as u64,
        wall_s: results.iter().map(|r| r.wall_s).sum(),
    }
}

/// The last episode of the shortest prefix of `wanted` whose episodes have all run (are in
/// `results`) and hold `k` successes with at least one intervention; `None` while there is
/// no such prefix.
pub fn until_prefix(wanted: &[u64], results: &[RolloutResult], k: u64) -> Option<u64> {
    let mut n = 0;
    for e in wanted {
        let r = results.iter().find(|r| r.episode == *e)?;
        n += u64::from(r.intervened_success());
        if n >= k {
            return Some(*e);
        }
    }
    None
}

/// Writes `results` as `list`'s JSON lines, whole or not at all.
pub fn write_results(list: &Path, results: &[RolloutResult]) -> Result<()> {
    let mut body = String::new();
    for r in results {
        body.push_str(&serde_json::to_string(r)?);
        body.push('\n');
    }
    fileio::write_atomic(list, body.as_bytes())
        .with_context(|| format!("cannot write {}", list.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(episode: u64, outcome: Outcome, cut_ins: u64) -> RolloutResult {
        RolloutResult {
            recording: format!("rollout-{episode:06}.mcap"),
            task: "transfer".into(),
            episode,
            plan: "random".into(),
            perturbation: None,
            monitor: "autointervene".into(),
            outcome,
            judged_by: "checker".into(),
            steps: 100,
            operator_steps: 10 * cut_ins,
            cut_ins,
            cut_outs: 0,
            faults: 0,
            wall_s: 1.0,
        }
    }

    /// `--until` counts in episode order, over episodes that have all run: a success finished
    /// early by a parallel worker does not count while an earlier episode is still running.
    #[test]
    fn until_counts_the_shortest_complete_prefix_in_episode_order() {
        use Outcome::*;
        let wanted: Vec<u64> = (10..20).collect();
        // Episodes 10, 11, 13 and 14 done (in completion order), 12 still running: 13 and 14
        // succeeded with an intervention, 11 without one, 10 failed.
        let mut rs = vec![
            result(11, Success, 0),
            result(13, Success, 2),
            result(10, Failure, 1),
            result(14, Success, 1),
        ];
        assert_eq!(until_prefix(&wanted, &rs, 1), None);
        rs.push(result(12, Timeout, 3));
        assert_eq!(until_prefix(&wanted, &rs, 1), Some(13));
        assert_eq!(until_prefix(&wanted, &rs, 2), Some(14));
        assert_eq!(until_prefix(&wanted, &rs, 3), None);
        // A success with operator time but no cut-in by the monitor (the Human observer took
        // over) counts; one without operator time does not.
        let mut human = rs.clone();
        human.retain(|r| r.episode != 13);
        human.push(RolloutResult {
            cut_ins: 0,
            ..result(13, Success, 1)
        });
        assert_eq!(until_prefix(&wanted, &human, 1), Some(13));
        human.retain(|r| r.episode != 13);
        human.push(RolloutResult {
            operator_steps: 0,
            ..result(13, Success, 1)
        });
        assert_eq!(until_prefix(&wanted, &human, 1), Some(14));
        // A success in episode 12 makes it the first counted one.
        rs.retain(|r| r.episode != 12);
        rs.push(result(12, Success, 1));
        assert_eq!(until_prefix(&wanted, &rs, 1), Some(12));
        assert_eq!(until_prefix(&wanted, &rs, 3), Some(14));
        // Results outside `wanted` never count.
        assert_eq!(until_prefix(&wanted[..2], &rs, 1), None);
    }
}
