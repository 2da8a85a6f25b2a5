//! Replay of recorded steps through the monitor (SPEC.md section 6) and the JSON event of
//! each evaluation (SPEC.md section 9).
//!
//! One recorded step is one executed action at `policy_action_hz`. Starting in policy mode the
//! first evaluation is at step `round(warmup_s * policy_action_hz)`; in operator mode at step
//! 0. An evaluation at step `t` decides who executes step `t`; the next one is at
//! `t + stride` of the mode after the decision.

use serde::Serialize;

use crate::config::ScheduleConfig;
use crate::memory::Memory;
use crate::monitor::{Evaluation, HandoffMonitor, Mode, MonitorError};
use crate::query::Query;
use crate::trajectory::Trajectory;

/// One line of `autointervene replay`, field for field as SPEC.md section 9 lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Event {
    /// The step `t`.
    pub frame: u64,
    /// Mode of the evaluation.
    pub mode: Mode,
    /// `s`.
    pub visual_support: Option<f64>,
    /// `r`.
    pub action_risk: Option<f64>,
    /// `r_bar`.
    pub action_risk_smoothed: Option<f64>,
    /// `g*` (0-based group index).
    pub group: Option<usize>,
    /// `P_{g*}` as `[trajectory_name, u]`, ascending `d_{g*}`.
    pub references: Vec<(String, u64)>,
    /// Accepted or not.
    pub accepted: bool,
    /// `accepted`, `rejected`, `empty` or `exhausted`.
    pub reason: &'static str,
    /// The counter after the decision.
    pub counter: usize,
    /// Authority after the decision.
    pub authority: Mode,
}

impl Event {
    /// The event of an evaluation (trajectory names from the memory).
    pub fn new(e: &Evaluation, memory: &Memory) -> Self {
        let names = memory.trajectories();
        Self {
            frame: e.step,
            mode: e.mode,
            visual_support: e.scores.as_ref().map(|s| s.visual_support),
            action_risk: e.scores.as_ref().map(|s| s.action_risk),
            action_risk_smoothed: e.smoothed_risk,
            group: e.scores.as_ref().map(|s| s.group),
            references: e
                .scores
                .as_ref()
                .map(|s| {
                    s.references
                        .iter()
                        .map(|r| (names[r.trajectory].name.clone(), r.u))
                        .collect()
                })
                .unwrap_or_default(),
            accepted: e.accepted,
            reason: e.reason.as_str(),
            counter: e.counter,
            authority: e.authority,
        }
    }
}

/// Errors of a replay.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The trajectory does not fit the memory.
    #[error("{path}: {message}")]
    Mismatch {
        /// The trajectory file.
        path: String,
        /// What does not fit.
        message: String,
    },
    /// The monitor failed.
    #[error("{path}: step {step}: {source}")]
    Monitor {
        /// The trajectory file.
        path: String,
        /// The step.
        step: u64,
        /// The failure.
        source: MonitorError,
    },
}

/// The steps at which a replay starting in `start` would evaluate if authority never changed
/// (used to batch operator-mode calibration).
pub fn fixed_schedule(schedule: &ScheduleConfig, start: Mode, steps: u64) -> Vec<u64> {
    let (first, stride) = match start {
        Mode::Policy => (schedule.warmup_steps(), schedule.stride_policy()),
        Mode::Operator => (0, schedule.stride_operator()),
    };
    (first..steps).step_by(stride.max(1) as usize).collect()
}

/// Checks that a query trajectory fits the memory.
pub fn check_trajectory(t: &Trajectory, memory: &Memory) -> Result<(), ReplayError> {
    let mismatch = |message: String| ReplayError::Mismatch {
        path: t.path.display().to_string(),
        message,
    };
    if t.views != memory.views() || t.dim != memory.dim() || t.action_dim != memory.action_dim() {
        return Err(mismatch(format!(
            "(C, D, A) = ({}, {}, {}) but the memory has ({}, {}, {})",
            t.views,
            t.dim,
            t.action_dim,
            memory.views(),
            memory.dim(),
            memory.action_dim()
        )));
    }
    match &t.proposals {
        Some((h, _)) if *h >= memory.chunk_steps() => Ok(()),
        Some((h, _)) => Err(mismatch(format!(
            "proposals have H' = {h} < H_r = {}",
            memory.chunk_steps()
        ))),
        None => Err(mismatch("no proposals".into())),
    }
}

/// Replays a trajectory from a fresh episode start in `start`; `sink` sees every evaluation
/// in step order.
pub fn replay(
    monitor: &mut dyn HandoffMonitor,
    memory: &Memory,
    trajectory: &Trajectory,
    schedule: &ScheduleConfig,
    start: Mode,
    query: &mut Query,
    sink: &mut dyn FnMut(&Evaluation),
) -> Result<(), ReplayError> {
    check_trajectory(trajectory, memory)?;
    monitor.reset(start);
    let path = trajectory.path.display().to_string();
    let steps = trajectory.steps as u64;
    let mut t = match start {
        Mode::Policy => schedule.warmup_steps(),
        Mode::Operator => 0,
    };
    while t < steps {
        let chunk = trajectory.proposal(t as usize).expect("checked");
        query
            .set(trajectory.step_embeddings(t as usize), chunk)
            .map_err(|e| ReplayError::Monitor {
                path: path.clone(),
                step: t,
                source: e.into(),
            })?;
        // The recorded action of a step under operator authority is the operator's (used by
        // monitors that compare it with the background proposal, such as LazyDAgger).
        if monitor.authority() == Mode::Operator {
            if let Some(actions) = &trajectory.actions {
                let a = trajectory.action_dim;
                let i = t as usize;
                monitor.observe_operator_action(t, &actions[i * a..(i + 1) * a]);
            }
        }
        let e = monitor
            .evaluate(query, t)
            .map_err(|source| ReplayError::Monitor {
                path: path.clone(),
                step: t,
                source,
            })?;
        sink(e);
        let stride = match e.authority {
            Mode::Policy => schedule.stride_policy(),
            Mode::Operator => schedule.stride_operator(),
        };
        t += stride;
    }
    Ok(())
}
