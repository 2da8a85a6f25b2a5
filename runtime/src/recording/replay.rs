//! Offline replay of a recording through a monitor: the recorded proposals at the recorded
//! evaluation steps, so that thresholds and monitor settings can be tried on real rollouts.
//!
//! Each `/evaluation` of the recording, in order, is evaluated again at its step (`frame`: the
//! observation step of its proposal) with the query built from its `/proposal` (embeddings and
//! the chunk's first `H_r` actions). A recording has proposals only where the loop made them,
//! so the schedule is the recording's, not SPEC section 6's. With `follow` (the default of
//! `autointervene replay`) the monitor is put into each evaluation's recorded mode before it is
//! evaluated (`force_authority`, as the loop did for switches the monitor did not make:
//! operator overrides, faults, or the recorded thresholds' decisions), so every evaluation
//! scores what the loop scored, in its retrieval scope; without it the replayed monitor's own
//! decisions set the mode (its proposals stay the recorded ones, made under the recorded
//! authority).

use super::Recording;
use crate::record::EvaluationRecord;
use engine::memory::Memory;
use engine::monitor::{Evaluation, HandoffMonitor, Mode};
use engine::query::Query;
use engine::replay::ReplayError;
use std::collections::HashMap;

/// Checks that the recording's proposals fit the memory (`C`, `D`, `A`, `H >= H_r`).
pub fn check(rec: &Recording, memory: &Memory) -> Result<(), ReplayError> {
    let mismatch = |message: String| ReplayError::Mismatch {
        path: rec.path.display().to_string(),
        message,
    };
    if rec.evaluations.is_empty() {
        return Err(mismatch(
            "the recording has no evaluations to replay".into(),
        ));
    }
    for p in &rec.proposals {
        if p.views != memory.views() || p.dim != memory.dim() || p.action_dim != memory.action_dim()
        {
            return Err(mismatch(format!(
                "proposal {}: (C, D, A) = ({}, {}, {}) but the memory has ({}, {}, {})",
                p.id,
                p.views,
                p.dim,
                p.action_dim,
                memory.views(),
                memory.dim(),
                memory.action_dim()
            )));
        }
        if p.horizon < memory.chunk_steps() {
            return Err(mismatch(format!(
                "proposal {}: H = {} < H_r = {}",
                p.id,
                p.horizon,
                memory.chunk_steps()
            )));
        }
    }
    Ok(())
}

/// Replays `rec` from a fresh episode start in `start` (see the module docs); `sink` sees each
/// recorded evaluation with the replayed one, in order.
pub fn replay(
    monitor: &mut dyn HandoffMonitor,
    memory: &Memory,
    rec: &Recording,
    start: Mode,
    follow: bool,
    query: &mut Query,
    sink: &mut dyn FnMut(&EvaluationRecord, &Evaluation),
) -> Result<(), ReplayError> {
    check(rec, memory)?;
    let path = rec.path.display().to_string();
    let by_id: HashMap<u64, usize> = rec
        .proposals
        .iter()
        .enumerate()
        .map(|(i, p)| (p.id, i))
        .collect();
    monitor.reset(start);
    // The operator's executed actions reach the monitor as they did live: each operator
    // step's action once its row is recorded, so the evaluation of step t sees those of the
    // steps before t (LazyDAgger's cut-out compares them with the background proposal).
    let mut fed = 0;
    for e in &rec.evaluations {
        while let Some(s) = rec.steps.get(fed).filter(|s| s.step < e.frame) {
            if s.authority == robot::rig::Authority::Operator {
                monitor.observe_operator_action(s.step, &s.action);
            }
            fed += 1;
        }
        let Some(&i) = by_id.get(&e.proposal) else {
            return Err(ReplayError::Mismatch {
                path,
                message: format!(
                    "evaluation of step {} scored proposal {}, which the recording does not hold",
                    e.frame, e.proposal
                ),
            });
        };
        let p = &rec.proposals[i];
        query
            .set(&p.embeddings, &p.actions)
            .map_err(|err| ReplayError::Monitor {
                path: path.clone(),
                step: e.frame,
                source: err.into(),
            })?;
        if follow && monitor.authority() != e.mode {
            monitor.force_authority(e.mode);
        }
        let out = monitor
            .evaluate(query, e.frame)
            .map_err(|source| ReplayError::Monitor {
                path: path.clone(),
                step: e.frame,
                source,
            })?;
        sink(e, out);
    }
    Ok(())
}
