//! Handoff metrics from a recording's ground truth (the paper's controlled handoff protocol,
//! its Q4 section): cut-in and cut-out recall and precision on perturbed rollouts and the
//! false-trigger rate on nominal ones.
//!
//! For direction d in {cut-in, cut-out}, with V_d valid transitions, M_d missed opportunities
//! and E_d extra transitions summed over the perturbed rollouts,
//! Recall_d = V_d / (V_d + M_d) and Precision_d = V_d / (V_d + E_d); an empty denominator is
//! N/A (`None`). The rules per perturbed rollout, from the world's events (`perturbation`,
//! `failure_visible`, `recovered`) and the recorded authority changes:
//!
//! * a **transition** is an authority change decided by whoever switches in the method under
//!   test: causes `monitor` (a monitor) and `operator` (the operator's own take-over or
//!   hand-back, the "Human" baseline); `fault` and `episode_start` are not transitions;
//! * the **valid cut-in** is the first cut-in from the perturbation until `grace` (3 s) after
//!   the failure became visible (until the end of the episode when it never did); without
//!   one, the opportunity was **missed** if the failure became visible or the episode did
//!   not succeed (a perturbation the policy absorbed offers none); every other cut-in is
//!   **extra**;
//! * a valid cut-out must follow a valid cut-in: the **valid cut-out** is the first cut-out
//!   after the valid cut-in and at or after the `recovered` event; with a valid cut-in and no
//!   valid cut-out the cut-out was **missed** (cut-out recall is conditioned on valid
//!   cut-ins); every other cut-out (premature, before the recovery, or later ones) is
//!   **extra** (cut-out precision counts every attempted hand-back);
//! * a **nominal** rollout is a false trigger when it holds at least one cut-in (counted once
//!   however many).

use crate::record::AuthorityRecord;
use robot::environment::WorldEvent;
use robot::rig::Authority;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// The paper's grace after a failure becomes visible within which a cut-in is valid.
pub const GRACE: Duration = Duration::from_secs(3);

/// Valid, missed and extra transitions of one direction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// Valid transitions.
    pub valid: u64,
    /// Missed opportunities.
    pub missed: u64,
    /// Extra transitions.
    pub extra: u64,
}

impl Counts {
    /// `V / (V + M)`, `None` for an empty denominator.
    pub fn recall(&self) -> Option<f64> {
        ratio(self.valid, self.valid + self.missed)
    }

    /// `V / (V + E)`, `None` for an empty denominator.
    pub fn precision(&self) -> Option<f64> {
        ratio(self.valid, self.valid + self.extra)
    }

    fn add(&mut self, o: Counts) {
        self.valid += o.valid;
        self.missed += o.missed;
        self.extra += o.extra;
    }
}

fn ratio(a: u64, b: u64) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

/// One rollout's handoff tally.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RolloutHandoff {
    /// Whether the world perturbed this rollout.
    pub perturbed: bool,
    /// Cut-ins (policy to operator).
    pub cut_in: Counts,
    /// Cut-outs (operator to policy).
    pub cut_out: Counts,
    /// Cut-ins of any kind (a nominal rollout with one is a false trigger).
    pub cut_ins: u64,
}

fn is_transition(a: &AuthorityRecord) -> bool {
    a.cause == "monitor" || a.cause == "operator"
}

fn first_event(world: &[WorldEvent], kind: &str) -> Option<Duration> {
    world.iter().find(|e| e.kind == kind).map(|e| e.time)
}

/// The tally of one rollout from its authority changes, its world events, when it ended and
/// whether it succeeded (see the module docs for the rules).
pub fn rollout(
    authority: &[AuthorityRecord],
    world: &[WorldEvent],
    end: Duration,
    succeeded: bool,
    grace: Duration,
) -> RolloutHandoff {
    let ins: Vec<&AuthorityRecord> = authority
        .iter()
        .filter(|a| is_transition(a) && a.to == Authority::Operator)
        .collect();
    let outs: Vec<&AuthorityRecord> = authority
        .iter()
        .filter(|a| is_transition(a) && a.to == Authority::Policy)
        .collect();
    let mut r = RolloutHandoff {
        cut_ins: ins.len() as u64,
        ..RolloutHandoff::default()
    };
    let Some(t_p) = first_event(world, "perturbation") else {
        return r;
    };
    r.perturbed = true;
    let visible = first_event(world, "failure_visible");
    let window_end = visible.map_or(end, |t| t + grace);
    let valid_in = ins
        .iter()
        .position(|a| a.time >= t_p && a.time <= window_end);
    match valid_in {
        Some(_) => r.cut_in.valid = 1,
        None if visible.is_some() || !succeeded => r.cut_in.missed = 1,
        None => {}
    }
    r.cut_in.extra = ins.len() as u64 - r.cut_in.valid;
    let Some(i) = valid_in else {
        r.cut_out.extra = outs.len() as u64;
        return r;
    };
    let t_in = ins[i].time;
    let recovered = first_event(world, "recovered");
    let valid_out =
        recovered.and_then(|t_r| outs.iter().position(|a| a.time > t_in && a.time >= t_r));
    match valid_out {
        Some(_) => r.cut_out.valid = 1,
        None => r.cut_out.missed = 1,
    }
    r.cut_out.extra = outs.len() as u64 - r.cut_out.valid;
    r
}

/// The handoff table's row of one method.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HandoffMetrics {
    /// Perturbed rollouts.
    pub perturbed: u64,
    /// Nominal rollouts.
    pub nominal: u64,
    /// Cut-in tallies summed over the perturbed rollouts.
    pub cut_in: Counts,
    /// Cut-out tallies summed over the perturbed rollouts.
    pub cut_out: Counts,
    /// Cut-in recall (`None`: N/A).
    pub cut_in_recall: Option<f64>,
    /// Cut-in precision.
    pub cut_in_precision: Option<f64>,
    /// Cut-out recall.
    pub cut_out_recall: Option<f64>,
    /// Cut-out precision.
    pub cut_out_precision: Option<f64>,
    /// Nominal rollouts with at least one cut-in, as a fraction (`None` without nominal
    /// rollouts).
    pub false_trigger_rate: Option<f64>,
}

/// Sums the perturbed rollouts' tallies and counts the nominal rollouts' false triggers.
pub fn aggregate(perturbed: &[RolloutHandoff], nominal: &[RolloutHandoff]) -> HandoffMetrics {
    let mut m = HandoffMetrics {
        perturbed: perturbed.len() as u64,
        nominal: nominal.len() as u64,
        ..HandoffMetrics::default()
    };
    for r in perturbed {
        m.cut_in.add(r.cut_in);
        m.cut_out.add(r.cut_out);
    }
    m.cut_in_recall = m.cut_in.recall();
    m.cut_in_precision = m.cut_in.precision();
    m.cut_out_recall = m.cut_out.recall();
    m.cut_out_precision = m.cut_out.precision();
    let triggered = nominal.iter().filter(|r| r.cut_ins > 0).count() as u64;
    m.false_trigger_rate = ratio(triggered, nominal.len() as u64);
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(t: f64) -> Duration {
        Duration::from_secs_f64(t)
    }

    fn sw(t: f64, to: Authority, cause: &str) -> AuthorityRecord {
        AuthorityRecord {
            time: s(t),
            step: (t * 30.0) as u64,
            to,
            cause: cause.into(),
        }
    }

    fn ev(t: f64, kind: &str) -> WorldEvent {
        WorldEvent {
            time: s(t),
            kind: kind.into(),
            detail: serde_json::Value::Null,
        }
    }

    use Authority::{Operator as Op, Policy as Pol};

    #[test]
    fn a_clean_handoff_is_one_valid_cut_in_and_one_valid_cut_out() {
        let world = [
            ev(5.0, "perturbation"),
            ev(8.0, "failure_visible"),
            ev(14.0, "recovered"),
        ];
        let auth = [
            sw(0.0, Pol, "episode_start"),
            sw(9.0, Op, "monitor"),
            sw(15.0, Pol, "monitor"),
        ];
        let r = rollout(&auth, &world, s(30.0), true, GRACE);
        assert!(r.perturbed);
        let one = Counts {
            valid: 1,
            missed: 0,
            extra: 0,
        };
        assert_eq!((r.cut_in, r.cut_out), (one, one));
    }

    #[test]
    fn late_early_and_repeated_switches_count_as_missed_and_extra() {
        let world = [
            ev(5.0, "perturbation"),
            ev(8.0, "failure_visible"),
            ev(14.0, "recovered"),
        ];
        // A cut-in before the perturbation (extra), one 3.5 s after the visible failure
        // (outside the 3 s grace: extra, and the opportunity missed), a cut-out (extra: no
        // valid cut-in to follow).
        let auth = [
            sw(2.0, Op, "monitor"),
            sw(3.0, Pol, "monitor"),
            sw(11.5, Op, "monitor"),
            sw(16.0, Pol, "monitor"),
        ];
        let r = rollout(&auth, &world, s(30.0), false, GRACE);
        assert_eq!(
            r.cut_in,
            Counts {
                valid: 0,
                missed: 1,
                extra: 2
            }
        );
        assert_eq!(
            r.cut_out,
            Counts {
                valid: 0,
                missed: 0,
                extra: 2
            }
        );
        // A valid cut-in at the perturbation itself, a premature hand-back before the
        // recovery (extra), the cut-in that follows it (extra), the valid cut-out after the
        // recovery, and a fault's switch (not a transition).
        let auth = [
            sw(5.0, Op, "monitor"),
            sw(10.0, Pol, "monitor"),
            sw(10.5, Op, "monitor"),
            sw(14.0, Pol, "monitor"),
            sw(20.0, Op, "fault"),
        ];
        let r = rollout(&auth, &world, s(30.0), true, GRACE);
        assert_eq!(
            r.cut_in,
            Counts {
                valid: 1,
                missed: 0,
                extra: 1
            }
        );
        assert_eq!(
            r.cut_out,
            Counts {
                valid: 1,
                missed: 0,
                extra: 1
            }
        );
        // A valid cut-in that never hands back: the cut-out is missed.
        let r = rollout(&[sw(9.0, Op, "operator")], &world, s(30.0), true, GRACE);
        assert_eq!(r.cut_out.missed, 1);
        assert_eq!(r.cut_in.valid, 1, "the Human's own take-over counts");
    }

    #[test]
    fn an_absorbed_perturbation_offers_no_opportunity() {
        let world = [ev(5.0, "perturbation")];
        let r = rollout(&[], &world, s(30.0), true, GRACE);
        assert_eq!(r.cut_in, Counts::default());
        // ... unless the episode failed.
        let r = rollout(&[], &world, s(30.0), false, GRACE);
        assert_eq!(r.cut_in.missed, 1);
        // Without a visible failure any cut-in after the perturbation is valid.
        let r = rollout(&[sw(25.0, Op, "monitor")], &world, s(30.0), false, GRACE);
        assert_eq!(r.cut_in.valid, 1);
    }

    #[test]
    fn the_table_sums_rollouts_and_reports_empty_denominators_as_na() {
        let world = [
            ev(5.0, "perturbation"),
            ev(8.0, "failure_visible"),
            ev(14.0, "recovered"),
        ];
        let good = rollout(
            &[sw(9.0, Op, "monitor"), sw(15.0, Pol, "monitor")],
            &world,
            s(30.0),
            true,
            GRACE,
        );
        let stuck = rollout(&[sw(9.0, Op, "monitor")], &world, s(30.0), true, GRACE);
        let missed = rollout(&[], &world, s(30.0), false, GRACE);
        let nominal_quiet = rollout(&[], &[], s(20.0), true, GRACE);
        let nominal_twice = rollout(
            &[
                sw(3.0, Op, "monitor"),
                sw(4.0, Pol, "monitor"),
                sw(6.0, Op, "monitor"),
            ],
            &[],
            s(20.0),
            true,
            GRACE,
        );
        assert!(!nominal_twice.perturbed);
        let m = aggregate(
            &[good, stuck, missed],
            &[nominal_quiet, nominal_twice, nominal_quiet, nominal_quiet],
        );
        // Cut-in: V 2, M 1, E 0 -> recall 2/3, precision 1. Cut-out: V 1, M 1, E 0.
        assert_eq!(m.cut_in_recall, Some(2.0 / 3.0));
        assert_eq!(m.cut_in_precision, Some(1.0));
        assert_eq!(m.cut_out_recall, Some(0.5));
        assert_eq!(m.cut_out_precision, Some(1.0));
        // One of four nominal rollouts triggered (twice: counted once).
        assert_eq!(m.false_trigger_rate, Some(0.25));
        // Nothing switched on the perturbed rollouts: precision is N/A.
        let m = aggregate(&[missed], &[]);
        assert_eq!(m.cut_in_recall, Some(0.0));
        assert_eq!(m.cut_in_precision, None);
        assert_eq!(m.cut_out_recall, None);
        assert_eq!(m.false_trigger_rate, None);
    }
}
