//! The safety layer every motion command passes through, and faults as data.
//!
//! [`SafetyFilter`] turns a desired joint-and-gripper target into a [`SafeTarget`], the only
//! type the driver will stream to a motor, by applying in order: joint limits (the arm's
//! configured limits read back over 0x473, intersected with the documented table, minus a
//! margin), the per-cycle step limit, and the velocity limit over the time since the previous
//! command. A non-finite value is refused, never passed on. [`SafeTarget`] has no public
//! constructor, so no caller can reach a motor around the filter.

use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Tunable safety parameters of one arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SafetyConfig {
    /// Largest change of any joint target between two consecutive commands, rad.
    pub max_step_rad: f64,
    /// Largest joint target velocity, rad/s (also capped by the arm's configured max speed).
    pub max_velocity_rad_s: f64,
    /// Distance kept from each configured joint limit, rad.
    pub limit_margin_rad: f64,
    /// Largest change of the gripper target between two commands, m.
    pub gripper_max_step_m: f64,
}

impl Default for SafetyConfig {
    /// 0.01 rad per 5 ms cycle (2 rad/s at 200 Hz), 1.5 rad/s, 0.02 rad margin, 2 mm per cycle.
    fn default() -> Self {
        SafetyConfig {
            max_step_rad: 0.01,
            max_velocity_rad_s: 1.5,
            limit_margin_rad: 0.02,
            gripper_max_step_m: 0.002,
        }
    }
}

/// The limits in force for one arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SafetyLimits {
    /// Allowed range of each joint target, rad.
    pub joints: [(f64, f64); 6],
    /// Per-cycle step limit of each joint, rad.
    pub max_step: [f64; 6],
    /// Velocity limit of each joint, rad/s.
    pub max_velocity: [f64; 6],
    /// Allowed gripper width, m.
    pub gripper: (f64, f64),
    /// Per-cycle gripper step limit, m.
    pub gripper_max_step: f64,
}

impl SafetyLimits {
    /// Limits from the arm's configured joint limits and max speeds (as read back over 0x473),
    /// intersected with `table` (the documented limits), shrunk by the margin.
    pub fn new(
        cfg: &SafetyConfig,
        configured: &[(f64, f64); 6],
        max_speed: &[f64; 6],
        table: &[(f64, f64); 6],
        gripper_stroke_m: f64,
    ) -> Self {
        let mut joints = [(0.0, 0.0); 6];
        let mut max_velocity = [0.0; 6];
        for j in 0..6 {
            let lo = configured[j].0.max(table[j].0) + cfg.limit_margin_rad;
            let hi = configured[j].1.min(table[j].1) - cfg.limit_margin_rad;
            // A range that closes up (bad limits read back) allows nothing but its midpoint.
            joints[j] = if lo <= hi {
                (lo, hi)
            } else {
                let m = 0.5 * (lo + hi);
                (m, m)
            };
            max_velocity[j] = cfg.max_velocity_rad_s.min(max_speed[j].max(0.0));
        }
        SafetyLimits {
            joints,
            max_step: [cfg.max_step_rad; 6],
            max_velocity,
            gripper: (0.0, gripper_stroke_m.max(0.0)),
            gripper_max_step: cfg.gripper_max_step_m,
        }
    }
}

/// A joint-and-gripper target as a caller wants it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmTarget {
    /// Joint angles, rad.
    pub joints: [f64; 6],
    /// Gripper width, m.
    pub gripper_m: f64,
}

/// A target that has passed the safety filter: the only thing the driver streams to motors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeTarget {
    joints: [f64; 6],
    gripper_m: f64,
    time: Duration,
}

impl SafeTarget {
    /// Joint angles, rad.
    pub fn joints(&self) -> &[f64; 6] {
        &self.joints
    }
    /// Gripper width, m.
    pub fn gripper_m(&self) -> f64 {
        self.gripper_m
    }
    /// When the filter produced it.
    pub fn time(&self) -> Duration {
        self.time
    }
}

/// What the filter changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct FilterReport {
    /// Some joint or the gripper was outside its range and was clamped to it.
    pub clamped_to_limits: bool,
    /// Some joint or the gripper moved by less than asked because of the step or velocity limit.
    pub rate_limited: bool,
}

/// Why a target was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SafetyError {
    /// NaN or infinity in a target.
    #[error("{what} is {value}, not a finite number")]
    NonFinite {
        /// `joint N` or `gripper`.
        what: String,
        /// The value.
        value: f64,
    },
    /// No reference position yet (no feedback received since the arm connected).
    #[error("no measured position to limit the first step against")]
    NoReference,
}

/// Applies [`SafetyLimits`] to every target of one arm, remembering the last target sent.
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    limits: SafetyLimits,
    period: Duration,
    last: Option<SafeTarget>,
}

impl SafetyFilter {
    /// A filter for commands sent every `period` (the dt of the velocity limit is capped at two
    /// periods so that a pause does not allow a jump).
    pub fn new(limits: SafetyLimits, period: Duration) -> Self {
        SafetyFilter {
            limits,
            period,
            last: None,
        }
    }

    /// The limits in force.
    pub fn limits(&self) -> &SafetyLimits {
        &self.limits
    }

    /// Replace the limits (after reading the arm's configuration); keeps the reference.
    pub fn set_limits(&mut self, limits: SafetyLimits) {
        self.limits = limits;
    }

    /// Start the step limit from a measured position (on connect and whenever the arm has not
    /// been position-commanded, e.g. after compliant or drag-teach mode).
    pub fn reset_reference(&mut self, joints: [f64; 6], gripper_m: f64, now: Duration) {
        self.last = Some(SafeTarget {
            joints,
            gripper_m,
            time: now,
        });
    }

    /// The last target that passed.
    pub fn last(&self) -> Option<&SafeTarget> {
        self.last.as_ref()
    }

    /// Filter a target at time `now`.
    // Joints index four parallel arrays (limits, steps, velocities, last target).
    #[allow(clippy::needless_range_loop)]
    pub fn filter(
        &mut self,
        want: &ArmTarget,
        now: Duration,
    ) -> Result<(SafeTarget, FilterReport), SafetyError> {
        for (j, v) in want.joints.iter().enumerate() {
            if !v.is_finite() {
                return Err(SafetyError::NonFinite {
                    what: format!("joint {}", j + 1),
                    value: *v,
                });
            }
        }
        if !want.gripper_m.is_finite() {
            return Err(SafetyError::NonFinite {
                what: "gripper".into(),
                value: want.gripper_m,
            });
        }
        let last = self.last.ok_or(SafetyError::NoReference)?;
        let dt = now
            .saturating_sub(last.time)
            .min(2 * self.period)
            .as_secs_f64();
        let l = &self.limits;
        let mut rep = FilterReport::default();
        let mut out = [0.0; 6];
        for j in 0..6 {
            let (lo, hi) = l.joints[j];
            let c = want.joints[j].clamp(lo, hi);
            rep.clamped_to_limits |= c != want.joints[j];
            let bound = l.max_step[j].min(l.max_velocity[j] * dt);
            let d = (c - last.joints[j]).clamp(-bound, bound);
            rep.rate_limited |= last.joints[j] + d != c;
            // The reference itself may lie outside the limits (an arm left there by hand):
            // the step still moves it toward the range, never further out.
            out[j] = last.joints[j] + d;
        }
        let (glo, ghi) = l.gripper;
        let g = want.gripper_m.clamp(glo, ghi);
        rep.clamped_to_limits |= g != want.gripper_m;
        let gd = (g - last.gripper_m).clamp(-l.gripper_max_step, l.gripper_max_step);
        rep.rate_limited |= last.gripper_m + gd != g;
        let t = SafeTarget {
            joints: out,
            gripper_m: last.gripper_m + gd,
            time: now,
        };
        self.last = Some(t);
        Ok((t, rep))
    }

    /// Hold: the last target again, stamped now (or `None` before any reference).
    pub fn hold(&mut self, now: Duration) -> Option<SafeTarget> {
        let mut t = self.last?;
        t.time = now;
        self.last = Some(t);
        Some(t)
    }
}

/// Fires when nothing fresh has arrived for longer than its timeout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Watchdog {
    timeout: Duration,
    last: Option<Duration>,
}

impl Watchdog {
    /// A watchdog that has been fed at `now`.
    pub fn new(timeout: Duration, now: Duration) -> Self {
        Watchdog {
            timeout,
            last: Some(now),
        }
    }
    /// Something fresh arrived.
    pub fn feed(&mut self, now: Duration) {
        self.last = Some(now);
    }
    /// How long since the last feed, if longer than the timeout.
    pub fn expired(&self, now: Duration) -> Option<Duration> {
        let age = now.saturating_sub(self.last?);
        (age > self.timeout).then_some(age)
    }
    /// The timeout.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }
}

/// What went wrong. Faults are data: the rig reports them in its state and hands authority to
/// the operator while holding position.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum FaultKind {
    /// No feedback from an arm for longer than the stale limit.
    FeedbackStale {
        /// Time since the last frame.
        #[serde(with = "crate::secs")]
        age: Duration,
    },
    /// No firmware reply (0x4AF) within the connect timeout.
    NoFirmwareReply,
    /// The firmware reply could not be read, or two arms disagree.
    FirmwareUnreadable {
        /// Why.
        reason: String,
    },
    /// Enabling was not confirmed by the drivers within the timeout.
    EnableTimeout,
    /// The arm reports a status other than normal (0x2A1 B1).
    ArmStatus {
        /// The status.
        status: crate::protocol::ArmStatusCode,
        /// err_code (limit / communication bits).
        err_code: u16,
    },
    /// A joint driver reports an error (0x261.. B5).
    DriverError {
        /// Motor 1..=6.
        motor: u8,
        /// The status byte.
        status: u8,
    },
    /// The transport failed.
    Transport {
        /// The error.
        message: String,
    },
    /// No fresh policy command under policy authority for longer than the command timeout.
    PolicyStale {
        /// Time since the last command.
        #[serde(with = "crate::secs")]
        age: Duration,
    },
    /// A command that the safety filter refused (non-finite values, wrong size).
    InvalidCommand {
        /// Why.
        reason: String,
    },
    /// An e-stop was requested.
    EmergencyStop,
}

/// One fault: when, where, what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fault {
    /// When it was detected, on the rig's clock.
    #[serde(with = "crate::secs")]
    pub time: Duration,
    /// Which arm or bus (`left/follower`, `right`, `rig`).
    pub source: String,
    /// What.
    #[serde(flatten)]
    pub kind: FaultKind,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filter() -> SafetyFilter {
        let cfg = SafetyConfig::default();
        let lim = SafetyLimits::new(&cfg, &[(-1.0, 1.0); 6], &[3.0; 6], &[(-2.0, 0.5); 6], 0.07);
        let mut f = SafetyFilter::new(lim, Duration::from_millis(5));
        f.reset_reference([0.0; 6], 0.0, Duration::ZERO);
        f
    }

    #[test]
    fn limits_intersect_and_keep_the_margin() {
        let f = filter();
        assert_eq!(f.limits().joints[0], (-1.0 + 0.02, 0.5 - 0.02));
        assert_eq!(f.limits().max_velocity[0], 1.5);
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn step_velocity_and_range_by_hand() {
        let mut f = filter();
        // 5 ms later: bound = min(0.01, 1.5 * 0.005 = 0.0075).
        let (t, r) = f
            .filter(
                &ArmTarget {
                    joints: [0.4, -0.4, 0.001, 0.0, 0.0, 0.0],
                    gripper_m: 0.05,
                },
                Duration::from_millis(5),
            )
            .unwrap();
        assert!((t.joints()[0] - 0.0075).abs() < 1e-12);
        assert!((t.joints()[1] + 0.0075).abs() < 1e-12);
        assert_eq!(t.joints()[2], 0.001);
        assert!((t.gripper_m() - 0.002).abs() < 1e-12);
        assert!(r.rate_limited && !r.clamped_to_limits);
        // After a long pause dt is capped at two periods: bound = min(0.01, 0.015) = 0.01.
        let (t, _) = f
            .filter(
                &ArmTarget {
                    joints: [9.0; 6],
                    gripper_m: 1.0,
                },
                Duration::from_secs(10),
            )
            .unwrap();
        assert!((t.joints()[0] - 0.0175).abs() < 1e-12);
        // Converges onto the clamped limit 0.48, never beyond it.
        let mut now = Duration::from_secs(10);
        let mut last = *t.joints();
        for _ in 0..200 {
            now += Duration::from_millis(5);
            let (t, _) = f
                .filter(
                    &ArmTarget {
                        joints: [9.0; 6],
                        gripper_m: 1.0,
                    },
                    now,
                )
                .unwrap();
            for j in 0..6 {
                assert!((t.joints()[j] - last[j]).abs() <= 0.0075 + 1e-12);
                assert!(t.joints()[j] <= 0.48 + 1e-12);
            }
            last = *t.joints();
        }
        assert!((last[0] - 0.48).abs() < 1e-12);
    }

    #[test]
    fn refuses_non_finite_targets_and_targets_without_reference() {
        let mut f = filter();
        let mut bad = ArmTarget {
            joints: [0.0; 6],
            gripper_m: 0.0,
        };
        bad.joints[3] = f64::NAN;
        assert!(matches!(
            f.filter(&bad, Duration::from_millis(5)),
            Err(SafetyError::NonFinite { .. })
        ));
        let cfg = SafetyConfig::default();
        let lim = SafetyLimits::new(&cfg, &[(-1.0, 1.0); 6], &[3.0; 6], &[(-1.0, 1.0); 6], 0.07);
        let mut fresh = SafetyFilter::new(lim, Duration::from_millis(5));
        assert_eq!(
            fresh.filter(
                &ArmTarget {
                    joints: [0.0; 6],
                    gripper_m: 0.0
                },
                Duration::ZERO
            ),
            Err(SafetyError::NoReference)
        );
    }

    #[test]
    fn watchdog_fires_after_its_timeout() {
        let mut w = Watchdog::new(Duration::from_millis(100), Duration::ZERO);
        assert_eq!(w.expired(Duration::from_millis(100)), None);
        assert_eq!(
            w.expired(Duration::from_millis(101)),
            Some(Duration::from_millis(101))
        );
        w.feed(Duration::from_millis(101));
        assert_eq!(w.expired(Duration::from_millis(150)), None);
    }
}
