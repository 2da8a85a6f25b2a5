//! Per-mode thresholds from held-out demonstrations (SPEC.md section 7).
//!
//! For each mode `beta`: replay every calibration trajectory starting in `beta` with switching
//! disabled, collect `s` and `r_bar` of every evaluation whose reason is neither `empty` nor
//! `exhausted`, then `theta_s = Q(S, alpha_s)` and `theta_r = Q(R, 1 - alpha_r)` with `Q` the
//! linear-interpolation empirical quantile (numpy's default, Hyndman-Fan type 7).
//!
//! Operator-mode replays never change their retrieval set (always global) and, with switching
//! disabled, evaluate at fixed steps, so their retrievals are batched through the backend's
//! batch path (GEMM on the CPU) before the sequential part (smoothing) runs.

use crate::config::Config;
use crate::monitor::{
    HandoffMonitor, Mode, ModeThresholds, Monitor, MonitorError, Reason, Thresholds,
};
use crate::replay::{check_trajectory, fixed_schedule, replay, ReplayError};
use crate::retrieval::{candidates_for, Hit};
use crate::trajectory::Trajectory;

/// Queries per batched retrieval.
const BATCH: usize = 1024;

/// Errors of calibration.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// A replay failed.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// The monitor failed.
    #[error(transparent)]
    Monitor(#[from] MonitorError),
    /// A mode produced no usable evaluation.
    #[error("no {mode}-mode evaluation was scored (all empty, exhausted, or the trajectories are shorter than the warm-up): cannot calibrate")]
    NoSamples {
        /// The mode.
        mode: Mode,
    },
    /// No calibration trajectories.
    #[error("no calibration trajectories given")]
    NoTrajectories,
}

/// The empirical `p`-quantile with linear interpolation, computed as numpy's
/// `quantile(..., method="linear")` does (including its interpolation formula). Sorts `values`.
/// `None` when `values` is empty.
pub fn quantile(values: &mut [f64], p: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    // numpy: virtual index = n*p + (alpha + p*(1 - alpha - beta)) - 1 with alpha = beta = 1,
    // evaluated in that order so the rounding matches.
    let (alpha, beta) = (1.0f64, 1.0f64);
    let virtual_index = n as f64 * p + (alpha + p * (1.0 - alpha - beta)) - 1.0;
    let lo = virtual_index.floor();
    let gamma = virtual_index - lo;
    let lo_i = (lo.max(0.0) as usize).min(n - 1);
    let hi_i = (lo_i + 1).min(n - 1);
    let (a, b) = if virtual_index < 0.0 {
        (values[0], values[0])
    } else if lo_i == n - 1 {
        (values[n - 1], values[n - 1])
    } else {
        (values[lo_i], values[hi_i])
    };
    let diff = b - a;
    Some(if gamma >= 0.5 {
        b - diff * (1.0 - gamma)
    } else {
        a + diff * gamma
    })
}

/// The collected scores of one mode.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModeSamples {
    /// Visual support `s` of every usable evaluation.
    pub visual_support: Vec<f64>,
    /// Smoothed action risk `r_bar` of every usable evaluation.
    pub action_risk: Vec<f64>,
}

/// Collects the samples of one mode over the calibration trajectories.
pub fn collect(
    monitor: &mut Monitor,
    config: &Config,
    trajectories: &[Trajectory],
    mode: Mode,
    progress: &mut dyn FnMut(usize),
) -> Result<ModeSamples, CalibrationError> {
    monitor.set_switching(false);
    let memory = monitor.memory().clone();
    let mut samples = ModeSamples::default();
    let mut query = monitor.new_query();
    let mut keep = |e: &crate::monitor::Evaluation| {
        if !matches!(e.reason, Reason::Empty | Reason::Exhausted) {
            if let (Some(s), Some(r)) = (&e.scores, e.smoothed_risk) {
                samples.visual_support.push(s.visual_support);
                samples.action_risk.push(r);
            }
        }
    };
    match mode {
        Mode::Policy => {
            for (i, t) in trajectories.iter().enumerate() {
                replay(
                    monitor,
                    &memory,
                    t,
                    &config.schedule,
                    Mode::Policy,
                    &mut query,
                    &mut keep,
                )?;
                progress(i + 1);
            }
        }
        Mode::Operator => {
            let (c, d) = (memory.views(), memory.dim());
            let k = candidates_for(config.monitor.k);
            let mut hits: Vec<Vec<Hit>> = Vec::new();
            let mut batch: Vec<f32> = Vec::with_capacity(BATCH * c * d);
            for (i, t) in trajectories.iter().enumerate() {
                check_trajectory(t, &memory)?;
                let steps = fixed_schedule(&config.schedule, Mode::Operator, t.steps as u64);
                monitor.reset(Mode::Operator);
                for chunk in steps.chunks(BATCH) {
                    batch.clear();
                    for &s in chunk {
                        query
                            .set(
                                t.step_embeddings(s as usize),
                                t.proposal(s as usize).expect("checked"),
                            )
                            .map_err(|e| ReplayError::Monitor {
                                path: t.path.display().to_string(),
                                step: s,
                                source: e.into(),
                            })?;
                        batch.extend_from_slice(query.embeddings_f32());
                    }
                    monitor.batch_candidates(&batch, k, &mut hits)?;
                    for (j, &s) in chunk.iter().enumerate() {
                        query
                            .set(
                                t.step_embeddings(s as usize),
                                t.proposal(s as usize).expect("checked"),
                            )
                            .map_err(MonitorError::from)?;
                        let e = monitor.evaluate_with_candidates(&query, s, &hits[j])?;
                        keep(e);
                    }
                }
                progress(i + 1);
            }
        }
    }
    Ok(samples)
}

/// Calibrates both modes. The monitor's thresholds are ignored while collecting and switching
/// is disabled; both are restored to "no thresholds, switching off" afterwards.
pub fn calibrate(
    monitor: &mut Monitor,
    config: &Config,
    trajectories: &[Trajectory],
    progress: &mut dyn FnMut(Mode, usize),
) -> Result<Thresholds, CalibrationError> {
    if trajectories.is_empty() {
        return Err(CalibrationError::NoTrajectories);
    }
    monitor.set_thresholds(None);
    let cal = &config.calibration;
    let mut out = [None, None];
    for (slot, (mode, alpha_s, alpha_r)) in [
        (Mode::Policy, cal.alpha_s_pol, cal.alpha_r_pol),
        (Mode::Operator, cal.alpha_s_op, cal.alpha_r_op),
    ]
    .into_iter()
    .enumerate()
    {
        let mut samples = collect(monitor, config, trajectories, mode, &mut |i| {
            progress(mode, i)
        })?;
        let n = samples.visual_support.len();
        let s = quantile(&mut samples.visual_support, alpha_s)
            .ok_or(CalibrationError::NoSamples { mode })?;
        let r = quantile(&mut samples.action_risk, 1.0 - alpha_r)
            .ok_or(CalibrationError::NoSamples { mode })?;
        out[slot] = Some(ModeThresholds {
            visual_support: s,
            action_risk: r,
            samples: n,
        });
    }
    Ok(Thresholds {
        policy: out[0].expect("computed"),
        operator: out[1].expect("computed"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantile_matches_numpy_linear() {
        // numpy.quantile([1, 2, 3, 4], [0, 0.05, 0.3, 0.5, 0.7, 0.95, 1]) =
        // [1.0, 1.15, 1.9, 2.5, 3.1, 3.85, 4.0]
        let v = [3.0, 1.0, 4.0, 2.0];
        for (p, want) in [
            (0.0, 1.0),
            (0.05, 1.15),
            (0.3, 1.9),
            (0.5, 2.5),
            (0.7, 3.1),
            (0.95, 3.85),
            (1.0, 4.0),
        ] {
            let got = quantile(&mut v.clone(), p).unwrap();
            assert!((got - want).abs() < 1e-12, "p={p}: {got} vs {want}");
        }
        assert_eq!(quantile(&mut [7.5], 0.3), Some(7.5));
        assert_eq!(quantile(&mut [], 0.3), None);
        // numpy.quantile([0.1, 0.7, 0.2, 0.9, 0.5], 0.05) = 0.12
        let got = quantile(&mut [0.1, 0.7, 0.2, 0.9, 0.5], 0.05).unwrap();
        assert!((got - 0.12).abs() < 1e-12, "{got}");
    }
}
