//! The adaptation round's training manifest (the paper's Policy Adaptation section):
//!
//! ```text
//! D(k+1) = D(k) ∪ ΔD(k)
//! p(k+1) = lambda_mix · p_D(k) + (1 - lambda_mix) · p_ΔD(k)
//! ```
//!
//! where `p_D` samples uniformly over the valid `H`-step training examples of collection `D`.
//! With `N_old` examples in `D(k)` and `N_new` in `ΔD(k)`, every example of `D(k)` gets the
//! per-sample weight `lambda_mix / N_old` and every example of `ΔD(k)` gets
//! `(1 - lambda_mix) / N_new`: the weights sum to 1, those of `D(k)` to exactly `lambda_mix`,
//! and within each collection sampling stays uniform, so a weighted sampler over all examples
//! (PyTorch's `WeightedRandomSampler`) draws from `p(k+1)`. The paper uses
//! `lambda_mix = 2/3` (old and new data sampled 2:1). If `ΔD(k)` is empty, `D(k)` keeps all
//! the weight.
//!
//! Valid examples of a trajectory of `T` steps: [`Examples::EveryStep`] (`T`: every step
//! starts an example and the chunk is padded past the end, as LeRobot's datasets pad with
//! `action_is_pad`; the default, because intervention segments are often shorter than `H`)
//! or [`Examples::FullWindows`] (`max(T - H + 1, 0)`: only full `H`-step chunks).

use crate::recording::{Kind, Recording, RecordingError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The paper's mixing weight of the previous collection.
pub const LAMBDA_MIX: f64 = 2.0 / 3.0;

/// Which examples of a trajectory are valid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "rule")]
pub enum Examples {
    /// Every step (chunks padded past the end).
    EveryStep,
    /// Only steps with a full `horizon`-step chunk after them.
    FullWindows {
        /// `H`.
        horizon: u64,
    },
}

impl Examples {
    /// Valid examples of a trajectory of `steps` steps.
    pub fn count(self, steps: u64) -> u64 {
        match self {
            Examples::EveryStep => steps,
            Examples::FullWindows { horizon } => (steps + 1).saturating_sub(horizon.max(1)),
        }
    }
}

/// Which collection a trajectory belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Set {
    /// `D(k)`.
    Previous,
    /// `ΔD(k)`.
    New,
}

/// One trajectory of the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entry {
    /// The recording.
    pub path: PathBuf,
    /// `D(k)` or `ΔD(k)`.
    pub set: Set,
    /// Demonstration, rollout or segment.
    pub kind: Kind,
    /// Task label.
    pub task: String,
    /// Recorded steps `T`.
    pub steps: u64,
    /// Valid examples.
    pub examples: u64,
    /// Sampling weight of each of its examples.
    pub sample_weight: f64,
    /// `examples * sample_weight`: the probability that a draw comes from this trajectory.
    pub weight: f64,
}

/// Totals of one collection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Totals {
    /// Trajectories.
    pub trajectories: u64,
    /// Steps.
    pub steps: u64,
    /// Valid examples.
    pub examples: u64,
    /// Summed weight (`lambda_mix` for `D(k)`).
    pub weight: f64,
}

/// The next round's training manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// `k + 1`.
    pub round: u64,
    /// `lambda_mix`.
    pub lambda_mix: f64,
    /// Which examples count.
    pub examples: Examples,
    /// `D(k+1)`: `D(k)` then `ΔD(k)`, in argument order.
    pub trajectories: Vec<Entry>,
    /// `D(k)`.
    pub previous: Totals,
    /// `ΔD(k)`.
    pub new: Totals,
}

/// Why a plan could not be made.
#[derive(Debug, thiserror::Error)]
pub enum AdaptError {
    /// A recording could not be read.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// A manifest could not be read.
    #[error("{path}: {reason}")]
    Manifest {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
    /// Bad arguments.
    #[error("{0}")]
    Invalid(String),
}

/// A trajectory to plan with (what [`plan`] needs of a recording).
#[derive(Debug, Clone, PartialEq)]
pub struct Item {
    /// The recording.
    pub path: PathBuf,
    /// Its kind.
    pub kind: Kind,
    /// Its task.
    pub task: String,
    /// Its steps.
    pub steps: u64,
}

impl Item {
    /// Reads what the plan needs from a recording.
    pub fn read(path: &Path) -> Result<Item, RecordingError> {
        let rec = Recording::open(path)?;
        Ok(Item {
            path: path.to_path_buf(),
            kind: rec.kind(),
            task: rec.start.setup.task.clone(),
            steps: rec.steps.len() as u64,
        })
    }
}

/// A weight such as `--lambda-mix`'s: a number or a fraction `A/B`, within [0, 1].
pub fn parse_fraction(s: &str) -> Result<f64, String> {
    let v = match s.split_once('/') {
        Some((a, b)) => {
            let a: f64 = a
                .trim()
                .parse()
                .map_err(|_| format!("{s:?} is not a fraction"))?;
            let b: f64 = b
                .trim()
                .parse()
                .map_err(|_| format!("{s:?} is not a fraction"))?;
            a / b
        }
        None => s.parse().map_err(|_| format!("{s:?} is not a number"))?,
    };
    if !(0.0..=1.0).contains(&v) {
        return Err(format!("{s} is outside [0, 1]"));
    }
    Ok(v)
}

impl Manifest {
    /// Reads a manifest written by [`Manifest::to_json`].
    pub fn load(path: &Path) -> Result<Manifest, AdaptError> {
        let bad = |reason: String| AdaptError::Manifest {
            path: path.display().to_string(),
            reason,
        };
        let bytes = fileio::read_input(path).map_err(|e| bad(e.to_string()))?;
        Self::parse(&bytes, &path.display().to_string())
    }

    /// Parses the bytes of a manifest; `origin` names it in errors.
    pub fn parse(bytes: &[u8], origin: &str) -> Result<Manifest, AdaptError> {
        let bad = |reason: String| AdaptError::Manifest {
            path: origin.to_string(),
            reason,
        };
        let m: Manifest =
            serde_json::from_slice(bytes).map_err(|e| bad(fileio::shorten(&e.to_string())))?;
        if !(0.0..=1.0).contains(&m.lambda_mix) {
            return Err(bad(format!(
                "lambda_mix = {} is outside [0, 1]",
                m.lambda_mix
            )));
        }
        Ok(m)
    }

    /// Pretty JSON with a final newline.
    pub fn to_json(&self) -> Vec<u8> {
        let mut v = serde_json::to_vec_pretty(self).expect("manifests serialise");
        v.push(b'\n');
        v
    }

    /// The trajectories of `D(k+1)` as items (the `previous` of the next round).
    pub fn items(&self) -> Vec<Item> {
        self.trajectories
            .iter()
            .map(|e| Item {
                path: e.path.clone(),
                kind: e.kind,
                task: e.task.clone(),
                steps: e.steps,
            })
            .collect()
    }
}

/// The manifest of round `round` from `D(k)` = `previous` and `ΔD(k)` = `new` (which must be
/// intervention segments).
pub fn plan(
    round: u64,
    previous: &[Item],
    new: &[Item],
    lambda_mix: f64,
    examples: Examples,
) -> Result<Manifest, AdaptError> {
    if !(0.0..=1.0).contains(&lambda_mix) || !lambda_mix.is_finite() {
        return Err(AdaptError::Invalid(format!(
            "lambda_mix = {lambda_mix} is outside [0, 1]"
        )));
    }
    if let Some(i) = new.iter().find(|i| i.kind != Kind::Segment) {
        return Err(AdaptError::Invalid(format!(
            "{}: a {:?} recording among the new segments (ΔD holds intervention segments only)",
            i.path.display(),
            i.kind
        )));
    }
    let count = |items: &[Item]| items.iter().map(|i| examples.count(i.steps)).sum::<u64>();
    let (n_old, n_new) = (count(previous), count(new));
    if n_old == 0 {
        return Err(AdaptError::Invalid(
            "D(k) has no valid training example".into(),
        ));
    }
    // Weight per collection; an empty ΔD leaves everything to D(k).
    let (w_old, w_new) = if n_new == 0 {
        (1.0, 0.0)
    } else {
        (lambda_mix, 1.0 - lambda_mix)
    };
    let mut trajectories = Vec::new();
    let mut totals = |items: &[Item], set: Set, total_weight: f64, n: u64| {
        let per = if n == 0 { 0.0 } else { total_weight / n as f64 };
        let mut t = Totals {
            trajectories: 0,
            steps: 0,
            examples: 0,
            weight: 0.0,
        };
        for i in items {
            let e = examples.count(i.steps);
            t.trajectories += 1;
            t.steps += i.steps;
            t.examples += e;
            t.weight += e as f64 * per;
            trajectories.push(Entry {
                path: i.path.clone(),
                set,
                kind: i.kind,
                task: i.task.clone(),
                steps: i.steps,
                examples: e,
                sample_weight: if e == 0 { 0.0 } else { per },
                weight: e as f64 * per,
            });
        }
        t
    };
    let previous = totals(previous, Set::Previous, w_old, n_old);
    let new = totals(new, Set::New, w_new, n_new);
    Ok(Manifest {
        round,
        lambda_mix,
        examples,
        trajectories,
        previous,
        new,
    })
}

#[cfg(test)]
mod fraction_tests {
    use super::parse_fraction;

    #[test]
    fn numbers_and_fractions_within_zero_and_one() {
        assert_eq!(parse_fraction("2/3"), Ok(2.0 / 3.0));
        assert_eq!(parse_fraction(" 1 / 4"), Ok(0.25));
        assert_eq!(parse_fraction("0.5"), Ok(0.5));
        assert_eq!(parse_fraction("1"), Ok(1.0));
        assert_eq!(
            parse_fraction("3/2"),
            Err("3/2 is outside [0, 1]".to_string())
        );
        assert_eq!(
            parse_fraction("a/3"),
            Err("\"a/3\" is not a fraction".to_string())
        );
        assert_eq!(
            parse_fraction("x"),
            Err("\"x\" is not a number".to_string())
        );
    }
}
