//! The bimanual leader-follower rig of the paper (ALOHA-style): two sides, each one CAN bus
//! with a follower arm (base IDs) and a leader arm (IDs shifted by 0x10 through 0x470, so both
//! can share the bus), behind the [`Rig`] trait that the runtime drives.
//!
//! * **Policy authority**: each cycle the next action of the policy queue goes, through the
//!   safety filter, to the follower *and* the leader of each side, so the leaders stay aligned
//!   with the followers.
//! * **Operator authority**: the leaders are made backdrivable (the firmware's drag-teach mode,
//!   or with force reflection MIT with kp = 0), and each follower tracks its leader's measured
//!   joints through the same safety filter.
//! * **Force reflection** (TriPilot-FF style, optional): under operator authority the
//!   follower's measured joint torques go back to the leader as MIT feed-forward torque,
//!   `clamp(gain_j * tau_j, -cap_j, cap_j)`, only on firmware whose MIT mode the crate drives.
//! * **Switching** is bumpless: every target passes the per-cycle step limit relative to the
//!   last target streamed (or the measured position when an arm enters position mode), and the
//!   policy queue is flushed on every return to policy.
//! * **Faults** (stale feedback from any arm, stale policy commands, arm or driver errors,
//!   transport errors, e-stop) end in hold-and-operator: the authority goes to the operator,
//!   arms without fresh feedback hold their last target, and the fault is reported as data.
//!
//! The 28-dim state is `[positions; 14] ++ [torques; 14]`, per side (left, then right) six
//! follower joints (rad / N·m) and the gripper (m / N·m). Commands are `[f32; 14]` in the same
//! order and units.

use crate::clock::Clock;
use crate::driver::*;
use crate::protocol::Bank;
use crate::safety::*;
use crate::transport::CanTransport;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

/// Who moves the followers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Authority {
    /// The policy's action queue.
    Policy,
    /// The human on the leader arms.
    Operator,
}

/// How submitted policy actions join the queue.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueueMode {
    /// After what is queued.
    Append,
    /// Instead of what is queued (a new chunk supersedes the old one).
    Replace,
}

/// The rig's state after a cycle: plain data for the runtime and the recorder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigState {
    /// When the cycle ran, on the rig's clock.
    #[serde(with = "crate::secs")]
    pub time: Duration,
    /// Who is in control.
    pub authority: Authority,
    /// Follower joint and gripper positions (rad, m), left then right.
    pub positions: [f32; 14],
    /// Follower joint torques and gripper effort (N·m), left then right.
    pub torques: [f32; 14],
    /// Leader joint and gripper positions, left then right.
    pub leader_positions: [f32; 14],
    /// The targets streamed to the followers this cycle (after the safety filter).
    pub follower_targets: [f32; 14],
    /// When each side's follower joint vector was last complete (left, right).
    #[serde(with = "crate::secs::opt_array")]
    pub feedback_time: [Option<Duration>; 2],
    /// Every arm connected, enabled, and with fresh feedback.
    pub ready: bool,
    /// An e-stop is latched.
    pub estopped: bool,
    /// Force reflection is running on both sides.
    pub force_reflection: bool,
    /// Policy actions waiting.
    pub queued: usize,
    /// Faults raised in this cycle.
    pub faults: Vec<Fault>,
}

impl RigState {
    /// The policy's 28-dim observation: 14 positions then 14 torques.
    pub fn observation(&self) -> [f32; 28] {
        let mut o = [0.0; 28];
        o[..14].copy_from_slice(&self.positions);
        o[14..].copy_from_slice(&self.torques);
        o
    }
}

/// Why a rig call was refused.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    /// A driver call failed.
    #[error(transparent)]
    Driver(#[from] DriverError),
    /// The rig cannot take policy authority now.
    #[error("rig not ready for policy authority: {reason}")]
    NotReady {
        /// Why.
        reason: String,
    },
    /// An e-stop is latched; call `resume`.
    #[error("e-stop is latched")]
    EStopped,
    /// A policy action with a non-finite value.
    #[error("policy action {index} has {value} at dimension {dim}")]
    InvalidAction {
        /// Index within the submitted slice.
        index: usize,
        /// Dimension 0..14.
        dim: usize,
        /// The value.
        value: f32,
    },
    /// The policy queue would exceed its limit.
    #[error("policy queue would hold {len} actions; the limit is {limit}")]
    QueueFull {
        /// Length it would reach.
        len: usize,
        /// The limit.
        limit: usize,
    },
}

/// A rig: state, commands, authority transfer. The runtime calls [`Rig::cycle`] once per
/// control period and never reaches a motor any other way.
pub trait Rig {
    /// Run one control cycle: read feedback, run the watchdogs, apply the authority's targets
    /// through the safety layer, stream them, and return the state.
    fn cycle(&mut self) -> &RigState;
    /// The state of the last cycle.
    fn state(&self) -> &RigState;
    /// Who is in control.
    fn authority(&self) -> Authority;
    /// Hand control to the policy (flushing its queue) or to the operator.
    fn set_authority(&mut self, to: Authority) -> Result<(), RigError>;
    /// Queue policy actions (`[f32; 14]`, see the module docs). Under operator authority they
    /// are dropped (the queue is flushed on return to policy anyway); returns how many were
    /// queued.
    fn submit_policy(&mut self, actions: &[[f32; 14]], mode: QueueMode) -> Result<usize, RigError>;
    /// Drop every queued policy action.
    fn flush_policy_queue(&mut self);
    /// E-stop every arm, latch it, and give authority to the operator.
    fn emergency_stop(&mut self) -> Result<(), RigError>;
    /// Release the e-stop (a reset: the motors lose power, support the arms) and re-enable.
    fn resume(&mut self) -> Result<(), RigError>;
    /// Every fault since the last call.
    fn take_faults(&mut self) -> Vec<Fault>;
}

/// Force-reflection parameters (per joint).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ForceReflection {
    /// Gain from follower torque to leader feed-forward torque.
    pub gain: [f64; 6],
    /// Largest feed-forward torque, N·m.
    pub cap: [f64; 6],
    /// Leader MIT damping while it is backdrivable.
    pub kd: f64,
}

/// Rig configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigConfig {
    /// Timing and safety of the drivers (their `arms` are set by the rig).
    pub driver: DriverConfig,
    /// ID bank of the leaders (their 0x470 feedback and control offsets).
    pub leader_bank: Bank,
    /// No fresh policy command for this long under policy authority is a fault.
    pub command_timeout: Duration,
    /// Force reflection, if wanted.
    pub force_reflection: Option<ForceReflection>,
    /// The policy queue's limit.
    pub queue_limit: usize,
    /// Enable the arms as soon as they are connected (and again after `resume`).
    pub auto_enable: bool,
}

impl Default for RigConfig {
    fn default() -> Self {
        RigConfig {
            driver: DriverConfig::with_arms(Vec::new()),
            leader_bank: Bank::X10,
            command_timeout: Duration::from_millis(100),
            force_reflection: None,
            queue_limit: 4096,
            auto_enable: true,
        }
    }
}

const FOLLOWER: usize = 0;
const LEADER: usize = 1;
const SIDES: [&str; 2] = ["left", "right"];

/// The PiPER bimanual rig: four arms on two buses, real or simulated.
pub struct PiperRig {
    sides: [ArmDriver; 2],
    clock: Arc<dyn Clock>,
    cfg: RigConfig,
    authority: Authority,
    queue: VecDeque<[f32; 14]>,
    policy_watchdog: Watchdog,
    last_action: Option<[f32; 14]>,
    estopped: bool,
    configured: [bool; 2],
    state: RigState,
    faults: Vec<Fault>,
}

impl PiperRig {
    /// A rig over the left and right buses. It starts under operator authority and connects,
    /// enables and configures its arms over the first cycles.
    pub fn new(
        cfg: RigConfig,
        left: Box<dyn CanTransport>,
        right: Box<dyn CanTransport>,
        clock: Arc<dyn Clock>,
    ) -> Self {
        let make = |side: &str, t: Box<dyn CanTransport>| {
            let mut d = cfg.driver.clone();
            d.arms = vec![
                ArmSpec {
                    name: format!("{side}/follower"),
                    role: ArmRole::Follower,
                    ctrl_bank: Bank::Base,
                    feedback_bank: Bank::Base,
                    driver_feedback: true,
                },
                ArmSpec {
                    name: format!("{side}/leader"),
                    role: ArmRole::Leader,
                    ctrl_bank: cfg.leader_bank,
                    feedback_bank: cfg.leader_bank,
                    driver_feedback: false,
                },
            ];
            ArmDriver::new(t, d)
        };
        let now = clock.now();
        PiperRig {
            sides: [make("left", left), make("right", right)],
            authority: Authority::Operator,
            queue: VecDeque::new(),
            policy_watchdog: Watchdog::new(cfg.command_timeout, now),
            last_action: None,
            estopped: false,
            configured: [false; 2],
            state: RigState {
                time: now,
                authority: Authority::Operator,
                positions: [0.0; 14],
                torques: [0.0; 14],
                leader_positions: [0.0; 14],
                follower_targets: [0.0; 14],
                feedback_time: [None; 2],
                ready: false,
                estopped: false,
                force_reflection: false,
                queued: 0,
                faults: Vec::new(),
            },
            faults: Vec::new(),
            cfg,
            clock,
        }
    }

    /// The driver of side 0 (left) or 1 (right), for inspection.
    pub fn driver(&self, side: usize) -> Option<&ArmDriver> {
        self.sides.get(side)
    }

    fn reflection_active(&self) -> bool {
        self.cfg.force_reflection.is_some() && self.sides.iter().all(|d| d.mit_usable())
    }

    fn operator_leader_mode(&self) -> ArmMode {
        match self.cfg.force_reflection {
            Some(f) if self.reflection_active() => ArmMode::Compliant { kd: f.kd },
            _ => ArmMode::DragTeach,
        }
    }

    fn fault(&mut self, now: Duration, source: &str, kind: FaultKind) {
        self.faults.push(Fault {
            time: now,
            source: source.to_string(),
            kind,
        });
    }

    /// Hand control to the operator after a fault: arms hold, the queue is dropped.
    fn fail_to_operator(&mut self, now: Duration) {
        if self.authority == Authority::Policy {
            tracing::warn!("fault under policy authority: holding, authority to operator");
        }
        self.hand_to_operator(now);
        for d in &mut self.sides {
            // Hold is best effort: a driver that cannot send has already reported a fault.
            let _ = d.hold(FOLLOWER, now);
        }
    }

    fn hand_to_operator(&mut self, now: Duration) {
        self.authority = Authority::Operator;
        self.queue.clear();
        let mode = self.operator_leader_mode();
        for (i, d) in self.sides.iter_mut().enumerate() {
            if self.configured[i] {
                if let Err(e) = d.set_mode(LEADER, mode, now) {
                    tracing::warn!("{}: leader mode: {e}", SIDES[i]);
                }
            }
        }
    }

    fn configure_side(&mut self, i: usize, now: Duration) -> Result<(), DriverError> {
        let mode = self.operator_leader_mode();
        let d = &mut self.sides[i];
        d.set_mode(FOLLOWER, ArmMode::Position, now)?;
        d.hold(FOLLOWER, now)?;
        match self.authority {
            Authority::Operator => d.set_mode(LEADER, mode, now)?,
            Authority::Policy => {
                d.set_mode(LEADER, ArmMode::Position, now)?;
                d.hold(LEADER, now)?;
            }
        }
        if self.cfg.force_reflection.is_some() && !d.mit_usable() {
            tracing::warn!(
                "{}: force reflection unavailable on firmware {:?}; leaders use drag-teach",
                SIDES[i],
                d.firmware()
            );
        }
        Ok(())
    }

    fn side_target(a: &[f32; 14], side: usize) -> ArmTarget {
        let o = side * 7;
        let mut joints = [0.0; 6];
        for (j, v) in joints.iter_mut().enumerate() {
            *v = f64::from(a[o + j]);
        }
        ArmTarget {
            joints,
            gripper_m: f64::from(a[o + 6]),
        }
    }

    fn build_state(&mut self, now: Duration, faults: Vec<Fault>) {
        let mut s = RigState {
            time: now,
            authority: self.authority,
            positions: [0.0; 14],
            torques: [0.0; 14],
            leader_positions: [0.0; 14],
            follower_targets: self.state.follower_targets,
            feedback_time: [None; 2],
            ready: self.sides.iter().all(|d| d.is_ready()) && !self.estopped,
            estopped: self.estopped,
            force_reflection: self.reflection_active() && self.authority == Authority::Operator,
            queued: self.queue.len(),
            faults,
        };
        for (i, d) in self.sides.iter().enumerate() {
            let o = i * 7;
            if let Some(f) = d.feedback(FOLLOWER) {
                for j in 0..6 {
                    s.positions[o + j] = f.joints[j] as f32;
                    s.torques[o + j] = f.torques[j] as f32;
                }
                s.positions[o + 6] = f.gripper_m as f32;
                s.torques[o + 6] = f.gripper_effort_nm as f32;
                s.feedback_time[i] = f.joints_complete_time();
            }
            if let Some(f) = d.feedback(LEADER) {
                for j in 0..6 {
                    s.leader_positions[o + j] = f.joints[j] as f32;
                }
                s.leader_positions[o + 6] = f.gripper_m as f32;
            }
            if let Some(t) = d.target(FOLLOWER) {
                for j in 0..6 {
                    s.follower_targets[o + j] = t.joints()[j] as f32;
                }
                s.follower_targets[o + 6] = t.gripper_m() as f32;
            }
        }
        self.state = s;
    }

    // Sides are indexed in parallel arrays (drivers, names, configured flags).
    #[allow(clippy::needless_range_loop)]
    fn run_cycle(&mut self) {
        let now = self.clock.now();
        let before = self.faults.len();
        let mut driver_faults = Vec::new();
        for d in &mut self.sides {
            d.poll(now);
            driver_faults.extend(d.take_faults());
        }
        let had_fault = !driver_faults.is_empty();
        self.faults.extend(driver_faults);

        // Connect, enable, configure.
        for i in 0..2 {
            let phase = self.sides[i].phase();
            if phase == Phase::Disabled && !self.estopped && self.cfg.auto_enable {
                self.sides[i].enable(now);
                self.configured[i] = false;
            }
            if phase == Phase::Enabled && !self.configured[i] {
                match self.configure_side(i, now) {
                    Ok(()) => self.configured[i] = true,
                    Err(e) => self.fault(
                        now,
                        SIDES[i],
                        FaultKind::Transport {
                            message: e.to_string(),
                        },
                    ),
                }
            }
            if phase != Phase::Enabled {
                self.configured[i] = false;
            }
        }
        if had_fault {
            self.fail_to_operator(now);
        }

        match self.authority {
            Authority::Policy => self.policy_cycle(now),
            Authority::Operator => self.operator_cycle(now),
        }
        for i in 0..2 {
            if let Err(e) = self.sides[i].flush(now) {
                self.fault(
                    now,
                    SIDES[i],
                    FaultKind::Transport {
                        message: e.to_string(),
                    },
                );
            }
        }
        let new_faults = self.faults[before..].to_vec();
        self.build_state(now, new_faults);
    }

    #[allow(clippy::needless_range_loop)]
    fn policy_cycle(&mut self, now: Duration) {
        if let Some(a) = self.queue.pop_front() {
            self.policy_watchdog.feed(now);
            self.last_action = Some(a);
        } else if let Some(age) = self.policy_watchdog.expired(now) {
            self.fault(now, "rig", FaultKind::PolicyStale { age });
            self.fail_to_operator(now);
            return;
        }
        let Some(a) = self.last_action else {
            // Nothing from the policy yet: hold.
            for d in &mut self.sides {
                let _ = d.hold(FOLLOWER, now);
                let _ = d.hold(LEADER, now);
            }
            return;
        };
        let mut failed = None;
        for i in 0..2 {
            let t = Self::side_target(&a, i);
            for arm in [FOLLOWER, LEADER] {
                if self.sides[i].is_stale(arm) {
                    let _ = self.sides[i].hold(arm, now);
                    continue;
                }
                if let Err(e) = self.sides[i].command(arm, &t, now) {
                    failed = Some((i, e.to_string()));
                }
            }
        }
        if let Some((i, reason)) = failed {
            self.fault(now, SIDES[i], FaultKind::InvalidCommand { reason });
            self.fail_to_operator(now);
        }
    }

    #[allow(clippy::needless_range_loop)]
    fn operator_cycle(&mut self, now: Duration) {
        let reflection = if self.reflection_active() {
            self.cfg.force_reflection
        } else {
            None
        };
        for i in 0..2 {
            let d = &mut self.sides[i];
            if !self.configured[i] {
                continue;
            }
            if d.is_stale(LEADER) || d.is_stale(FOLLOWER) {
                let _ = d.hold(FOLLOWER, now);
                if reflection.is_some() {
                    let _ = d.set_feedforward(LEADER, [0.0; 6]);
                }
                continue;
            }
            let Some(lead) = d.feedback(LEADER).cloned() else {
                continue;
            };
            let want = ArmTarget {
                joints: lead.joints,
                gripper_m: lead.gripper_m,
            };
            if let Err(e) = d.command(FOLLOWER, &want, now) {
                self.faults.push(Fault {
                    time: now,
                    source: SIDES[i].into(),
                    kind: FaultKind::InvalidCommand {
                        reason: e.to_string(),
                    },
                });
                let _ = d.hold(FOLLOWER, now);
                continue;
            }
            if let Some(fr) = reflection {
                let fresh = d
                    .feedback(FOLLOWER)
                    .and_then(|f| f.torques_time)
                    .is_some_and(|t| now.saturating_sub(t) <= self.cfg.driver.stale_after);
                let tau = d.feedback(FOLLOWER).map(|f| f.torques).unwrap_or([0.0; 6]);
                let mut ff = [0.0; 6];
                if fresh {
                    for j in 0..6 {
                        ff[j] = (fr.gain[j] * tau[j]).clamp(-fr.cap[j].abs(), fr.cap[j].abs());
                    }
                }
                let _ = d.set_feedforward(LEADER, ff);
            }
        }
    }
}

impl Rig for PiperRig {
    fn cycle(&mut self) -> &RigState {
        self.run_cycle();
        &self.state
    }

    fn state(&self) -> &RigState {
        &self.state
    }

    fn authority(&self) -> Authority {
        self.authority
    }

    fn set_authority(&mut self, to: Authority) -> Result<(), RigError> {
        let now = self.clock.now();
        match to {
            Authority::Operator => {
                self.hand_to_operator(now);
                Ok(())
            }
            Authority::Policy => {
                if self.estopped {
                    return Err(RigError::EStopped);
                }
                for (i, d) in self.sides.iter().enumerate() {
                    if !d.is_ready() || !self.configured[i] {
                        return Err(RigError::NotReady {
                            reason: format!(
                                "{} bus is {:?}{}",
                                SIDES[i],
                                d.phase(),
                                if d.is_ready() {
                                    ", not configured"
                                } else {
                                    " or has stale feedback"
                                }
                            ),
                        });
                    }
                }
                // Flush on every return to policy: stale actions from before the operator
                // took over must never run.
                self.queue.clear();
                self.last_action = None;
                self.policy_watchdog = Watchdog::new(self.cfg.command_timeout, now);
                for d in &mut self.sides {
                    d.set_mode(LEADER, ArmMode::Position, now)?;
                    d.hold(LEADER, now)?;
                    d.hold(FOLLOWER, now)?;
                }
                self.authority = Authority::Policy;
                Ok(())
            }
        }
    }

    fn submit_policy(&mut self, actions: &[[f32; 14]], mode: QueueMode) -> Result<usize, RigError> {
        for (index, a) in actions.iter().enumerate() {
            if let Some((dim, &value)) = a.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(RigError::InvalidAction { index, dim, value });
            }
        }
        if self.authority != Authority::Policy || self.estopped {
            return Ok(0);
        }
        let base = if mode == QueueMode::Replace {
            0
        } else {
            self.queue.len()
        };
        if base + actions.len() > self.cfg.queue_limit {
            return Err(RigError::QueueFull {
                len: base + actions.len(),
                limit: self.cfg.queue_limit,
            });
        }
        if mode == QueueMode::Replace {
            self.queue.clear();
        }
        self.queue.extend(actions.iter().copied());
        Ok(actions.len())
    }

    fn flush_policy_queue(&mut self) {
        self.queue.clear();
    }

    fn emergency_stop(&mut self) -> Result<(), RigError> {
        let now = self.clock.now();
        self.estopped = true;
        self.authority = Authority::Operator;
        self.queue.clear();
        self.last_action = None;
        let mut first_err = None;
        for d in &mut self.sides {
            // Try every bus even if one fails.
            if let Err(e) = d.emergency_stop(now) {
                first_err.get_or_insert(e);
            }
            self.faults.extend(d.take_faults());
        }
        self.configured = [false; 2];
        match first_err {
            Some(e) => Err(e.into()),
            None => Ok(()),
        }
    }

    fn resume(&mut self) -> Result<(), RigError> {
        for d in &mut self.sides {
            d.resume()?;
        }
        self.estopped = false;
        Ok(())
    }

    fn take_faults(&mut self) -> Vec<Fault> {
        std::mem::take(&mut self.faults)
    }
}
