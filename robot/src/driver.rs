//! The arm driver: one CAN bus with one or two PiPER arms on it (a follower on the base IDs
//! and, for the rig, a leader on offset IDs).
//!
//! It connects (reads the firmware version over 0x4AF and the configured joint limits over
//! 0x472/0x473), enables with confirmation (0x471 repeated until every driver reports enabled),
//! sets modes, streams joint and gripper targets at a fixed rate through each arm's
//! [`SafetyFilter`], and keeps a timestamped state of each arm. Faults (stale feedback, arm or
//! driver errors, transport errors, timeouts) are collected as data for the caller.
//!
//! Everything is driven by [`ArmDriver::poll`] and [`ArmDriver::flush`], called once per control
//! cycle; nothing blocks. On a shared bus the un-offset set commands and queries (0x470..0x47F,
//! 0x4AF) reach both arms and both answer: the firmware must agree and the joint limits used are
//! the intersection of both arms' replies.

use crate::frame::CanFrame;
use crate::protocol::*;
use crate::safety::*;
use crate::sim_arm::PIPER_JOINT_LIMITS;
use crate::transport::{CanTransport, TransportError};
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Which arm of a leader-follower pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArmRole {
    /// The arm that does the task.
    Follower,
    /// The arm the operator holds.
    Leader,
}

/// One arm on the bus and the IDs it uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmSpec {
    /// A label (`left/follower`).
    pub name: String,
    /// Its role.
    pub role: ArmRole,
    /// Bank of its control IDs (0x470 B2).
    pub ctrl_bank: Bank,
    /// Bank of its feedback IDs (0x470 B1).
    pub feedback_bank: Bank,
    /// Whether its joint drivers' 0x251..0x266 frames are its own on this bus (torques,
    /// enable bits). At most one arm per bus can have them, since those IDs do not shift.
    pub driver_feedback: bool,
}

/// Driver timing and behaviour.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriverConfig {
    /// The arms on this bus (1 or 2).
    pub arms: Vec<ArmSpec>,
    /// Feedback older than this is a fault (issue 5: 100 ms default).
    pub stale_after: Duration,
    /// Give up connecting (firmware and limits) after this long.
    pub connect_timeout: Duration,
    /// Resend a query that got no answer after this long.
    pub query_retry: Duration,
    /// Give up enabling after this long.
    pub enable_timeout: Duration,
    /// Resend 0x471 enable this often until confirmed.
    pub enable_retry: Duration,
    /// Control period: targets are streamed once per period (5 ms = 200 Hz, as AgileX demos).
    pub command_period: Duration,
    /// Resend the mode frame 0x151 this often (AgileX demos send it every cycle; once per
    /// 100 ms keeps it fresh at a fifth of the bus load).
    pub mode_refresh: Duration,
    /// 0x151 B2 speed percent in position mode.
    pub speed_percent: u8,
    /// Use the 0xAD "high-follow" loop for position targets (faster, less smooth).
    pub high_follow: bool,
    /// Gripper effort sent with targets, N·m.
    pub gripper_effort_nm: f64,
    /// Gripper stroke (0x47D B1: 70 or 100 mm), the upper limit of gripper targets, m.
    pub gripper_stroke_m: f64,
    /// Safety parameters (per-arm limits come from the arm).
    pub safety: SafetyConfig,
    /// The documented joint-limit table intersected with the arm's configured limits.
    pub joint_table: [(f64, f64); 6],
}

impl DriverConfig {
    /// A bus with one follower on base IDs (a single arm, `piper status`).
    pub fn single(name: &str) -> Self {
        Self::with_arms(vec![ArmSpec {
            name: name.to_string(),
            role: ArmRole::Follower,
            ctrl_bank: Bank::Base,
            feedback_bank: Bank::Base,
            driver_feedback: true,
        }])
    }

    /// A bus with the given arms and default timing.
    pub fn with_arms(arms: Vec<ArmSpec>) -> Self {
        DriverConfig {
            arms,
            stale_after: Duration::from_millis(100),
            connect_timeout: Duration::from_secs(2),
            query_retry: Duration::from_millis(250),
            enable_timeout: Duration::from_secs(3),
            enable_retry: Duration::from_millis(100),
            command_period: Duration::from_millis(5),
            mode_refresh: Duration::from_millis(100),
            speed_percent: 100,
            high_follow: false,
            gripper_effort_nm: 1.0,
            gripper_stroke_m: 0.07,
            safety: SafetyConfig::default(),
            joint_table: PIPER_JOINT_LIMITS,
        }
    }
}

/// Where the driver is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Waiting for the firmware reply.
    QueryFirmware,
    /// Waiting for the joint-limit replies.
    QueryLimits,
    /// Connected, motors not (confirmed) enabled.
    Disabled,
    /// Enable sent, waiting for confirmation.
    Enabling,
    /// Enabled and confirmed.
    Enabled,
    /// E-stopped; needs [`ArmDriver::resume`] and enabling.
    EStopped,
    /// Connecting failed (see the faults).
    Failed,
}

/// How an arm is being driven.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum ArmMode {
    /// Nothing is streamed.
    Passive,
    /// Joint and gripper targets through the safety filter (0x151 `01 01 ..`, 0x155..0x159).
    Position,
    /// Backdrivable: MIT with kp = 0, the given damping and a feed-forward torque per joint
    /// (0x151 `01 04|06 00 AD`, 0x15A..0x15F). Needs MIT-capable firmware.
    Compliant {
        /// MIT kd.
        kd: f64,
    },
    /// The firmware's drag-teach mode (0x150 B2 = 0x01), gravity compensated.
    DragTeach,
}

/// The measured state of one arm, each part with the time its latest frame arrived.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ArmFeedback {
    /// Joint angles (0x2A5..0x2A7), rad.
    pub joints: [f64; 6],
    /// Arrival time of each joint pair.
    #[serde(with = "crate::secs::opt_array")]
    pub joints_time: [Option<Duration>; 3],
    /// Joint torques from the drivers' current (0x251..0x256, firmware factor applied), N·m.
    pub torques: [f64; 6],
    /// Joint speeds (0x251..0x256), rad/s.
    pub speeds: [f64; 6],
    /// Arrival time of the last high-speed driver frame.
    #[serde(with = "crate::secs::opt")]
    pub torques_time: Option<Duration>,
    /// Driver enabled bits (0x261..0x266 B5 bit 6).
    pub motors_enabled: [bool; 6],
    /// Arrival time of the last low-speed driver frame.
    #[serde(with = "crate::secs::opt")]
    pub motors_time: Option<Duration>,
    /// Gripper width (0x2A8), m.
    pub gripper_m: f64,
    /// Gripper effort, N·m.
    pub gripper_effort_nm: f64,
    /// Gripper driver enabled.
    pub gripper_enabled: bool,
    /// Arrival time of the last gripper frame.
    #[serde(with = "crate::secs::opt")]
    pub gripper_time: Option<Duration>,
    /// Flange pose (0x2A2..0x2A4): x, y, z (m), rx, ry, rz (rad).
    pub end_pose: [f64; 6],
    /// The last 0x2A1.
    pub status: Option<ArmStatus>,
    /// Arrival time of the last status frame.
    #[serde(with = "crate::secs::opt")]
    pub status_time: Option<Duration>,
    /// Arrival time of the last feedback frame of any kind.
    #[serde(with = "crate::secs::opt")]
    pub last_frame: Option<Duration>,
}

impl ArmFeedback {
    /// The oldest of the three joint-pair times (when the full joint vector was last complete).
    pub fn joints_complete_time(&self) -> Option<Duration> {
        let mut t = None::<Duration>;
        for p in self.joints_time {
            let p = p?;
            t = Some(t.map_or(p, |t: Duration| t.min(p)));
        }
        t
    }
}

/// Why a driver call was refused.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    /// The transport failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// MIT-based control asked of firmware that does not have it, has it with flipped signs
    /// (< V1.7-3), or is not known yet.
    #[error("MIT control is not available on firmware {}", .firmware.map_or("unknown".to_string(), |f| f.to_string()))]
    MitUnsupported {
        /// The firmware, if read.
        firmware: Option<FirmwareVersion>,
    },
    /// No arm with that index on this bus.
    #[error("no arm {index} on bus {bus} (it has {count})")]
    NoSuchArm {
        /// The bus.
        bus: String,
        /// The index asked for.
        index: usize,
        /// How many arms it has.
        count: usize,
    },
    /// A target the safety filter refused.
    #[error("{arm}: {cause}")]
    Safety {
        /// The arm.
        arm: String,
        /// Why.
        cause: SafetyError,
    },
    /// A message the driver built could not be encoded (a value out of the wire's range).
    #[error(transparent)]
    Encode(#[from] EncodeError),
    /// A command that needs a connected, enabled arm.
    #[error("bus {bus} is {phase:?}, not enabled")]
    NotEnabled {
        /// The bus.
        bus: String,
        /// Its phase.
        phase: Phase,
    },
}

/// What `autointervene piper status` prints: the bus, its firmware and phase, and each arm's
/// measured state and limits.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StatusReport {
    /// The bus (interface) name.
    pub bus: String,
    /// Driver phase.
    pub phase: Phase,
    /// Firmware version, if read.
    pub firmware: Option<String>,
    /// Whether MIT-based control is available on this firmware.
    pub mit_usable: bool,
    /// Frames received.
    pub frames_in: u64,
    /// Frames received that are not valid PiPER messages.
    pub frames_undecodable: u64,
    /// Frames sent (queries only, for a status read).
    pub frames_out: u64,
    /// Per arm.
    pub arms: Vec<ArmReport>,
}

/// One arm in a [`StatusReport`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArmReport {
    /// The arm's name.
    pub name: String,
    /// Feedback older than the stale limit.
    pub stale: bool,
    /// Measured state.
    pub feedback: ArmFeedback,
    /// Safety limits in force (from the arm's 0x473 replies and the documented table).
    pub limits: SafetyLimits,
}

struct Slot {
    spec: ArmSpec,
    fb: ArmFeedback,
    mode: ArmMode,
    mode_sent: Option<Duration>,
    filter: SafetyFilter,
    target: Option<SafeTarget>,
    feedforward: [f64; 6],
    stale: bool,
    last_status: Option<(ArmStatusCode, u16)>,
    driver_errors: [u8; 6],
}

/// One bus and its arms. See the module docs.
pub struct ArmDriver {
    transport: Box<dyn CanTransport>,
    cfg: DriverConfig,
    slots: Vec<Slot>,
    phase: Phase,
    started: Option<Duration>,
    query_sent: Option<Duration>,
    blob: Vec<u8>,
    firmware: Option<FirmwareVersion>,
    limits: [Option<JointLimits>; 6],
    enable_since: Option<Duration>,
    enable_sent: Option<Duration>,
    last_flush: Option<Duration>,
    faults: Vec<Fault>,
    frames_in: u64,
    frames_out: u64,
    undecodable: u64,
}

impl ArmDriver {
    /// A driver for the arms of `cfg` on `transport`. Nothing is sent until [`ArmDriver::poll`].
    pub fn new(transport: Box<dyn CanTransport>, cfg: DriverConfig) -> Self {
        let limits = SafetyLimits::new(
            &cfg.safety,
            &cfg.joint_table,
            &[0.0; 6],
            &cfg.joint_table,
            0.0,
        );
        let slots = cfg
            .arms
            .iter()
            .map(|spec| Slot {
                spec: spec.clone(),
                fb: ArmFeedback::default(),
                mode: ArmMode::Passive,
                mode_sent: None,
                filter: SafetyFilter::new(limits, cfg.command_period),
                target: None,
                feedforward: [0.0; 6],
                stale: false,
                last_status: None,
                driver_errors: [0; 6],
            })
            .collect();
        ArmDriver {
            transport,
            cfg,
            slots,
            phase: Phase::QueryFirmware,
            started: None,
            query_sent: None,
            blob: Vec::new(),
            firmware: None,
            limits: [None; 6],
            enable_since: None,
            enable_sent: None,
            last_flush: None,
            faults: Vec::new(),
            frames_in: 0,
            frames_out: 0,
            undecodable: 0,
        }
    }

    /// The bus name.
    pub fn name(&self) -> &str {
        self.transport.name()
    }

    /// The phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The firmware version, once read.
    pub fn firmware(&self) -> Option<FirmwareVersion> {
        self.firmware
    }

    /// Whether MIT-based control (compliant mode, force reflection) is available.
    pub fn mit_usable(&self) -> bool {
        self.firmware.is_some_and(|f| f.mit_usable())
    }

    /// The number of arms on the bus.
    pub fn arm_count(&self) -> usize {
        self.slots.len()
    }

    /// The spec of arm `i`.
    pub fn spec(&self, i: usize) -> Option<&ArmSpec> {
        self.slots.get(i).map(|s| &s.spec)
    }

    /// The measured state of arm `i`.
    pub fn feedback(&self, i: usize) -> Option<&ArmFeedback> {
        self.slots.get(i).map(|s| &s.fb)
    }

    /// The mode of arm `i`.
    pub fn mode(&self, i: usize) -> Option<ArmMode> {
        self.slots.get(i).map(|s| s.mode)
    }

    /// The safety limits in force for arm `i`.
    pub fn limits(&self, i: usize) -> Option<&SafetyLimits> {
        self.slots.get(i).map(|s| s.filter.limits())
    }

    /// The last target streamed to arm `i` (after the safety filter).
    pub fn target(&self, i: usize) -> Option<&SafeTarget> {
        self.slots.get(i).and_then(|s| s.target.as_ref())
    }

    /// Whether arm `i`'s feedback is currently older than the stale limit.
    pub fn is_stale(&self, i: usize) -> bool {
        self.slots.get(i).is_none_or(|s| s.stale)
    }

    /// Frames received, sent, and received-but-undecodable so far.
    pub fn counters(&self) -> (u64, u64, u64) {
        (self.frames_in, self.frames_out, self.undecodable)
    }

    /// A snapshot for display.
    pub fn status_report(&self) -> StatusReport {
        StatusReport {
            bus: self.transport.name().to_string(),
            phase: self.phase,
            firmware: self.firmware.map(|f| f.to_string()),
            mit_usable: self.mit_usable(),
            frames_in: self.frames_in,
            frames_undecodable: self.undecodable,
            frames_out: self.frames_out,
            arms: self
                .slots
                .iter()
                .map(|s| ArmReport {
                    name: s.spec.name.clone(),
                    stale: s.stale,
                    feedback: s.fb.clone(),
                    limits: *s.filter.limits(),
                })
                .collect(),
        }
    }

    /// Polls for `duration` on `clock` every 5 ms, sending only what the connection sequence
    /// sends (the firmware and limit queries; nothing is enabled or moved), then returns the
    /// status and the faults seen: what `autointervene piper status` prints.
    pub fn listen(
        &mut self,
        clock: &dyn crate::clock::Clock,
        duration: Duration,
    ) -> (StatusReport, Vec<Fault>) {
        let end = clock.now() + duration;
        let mut ticker = crate::clock::Ticker::new(Duration::from_millis(5));
        while clock.now() < end {
            self.poll(clock.now());
            ticker.wait();
        }
        (self.status_report(), self.take_faults())
    }

    /// Faults since the last call.
    pub fn take_faults(&mut self) -> Vec<Fault> {
        std::mem::take(&mut self.faults)
    }

    fn fault(&mut self, now: Duration, source: String, kind: FaultKind) {
        tracing::warn!(source = %source, ?kind, "fault");
        self.faults.push(Fault {
            time: now,
            source,
            kind,
        });
    }

    fn slot(&mut self, i: usize) -> Result<&mut Slot, DriverError> {
        let (bus, count) = (self.transport.name().to_string(), self.slots.len());
        self.slots.get_mut(i).ok_or(DriverError::NoSuchArm {
            bus,
            index: i,
            count,
        })
    }

    fn send(&mut self, msg: &Message, bank: Bank) -> Result<(), DriverError> {
        let fmt = self.firmware.map(|f| f.mit_format()).unwrap_or_default();
        // Messages are built from filtered targets and decoded feedback; a value that still
        // does not fit (a feedback position beyond int32 0.001°) is refused, not sent.
        let frame: CanFrame = encode(msg, bank, fmt)?;
        self.frames_out += 1;
        self.transport.send(&frame)?;
        Ok(())
    }

    /// Receive everything waiting, update the state, run the connect and enable sequences, and
    /// check for stale feedback. Call once per control cycle.
    pub fn poll(&mut self, now: Duration) {
        let started = *self.started.get_or_insert(now);
        loop {
            match self.transport.try_recv() {
                Ok(Some(f)) => {
                    self.frames_in += 1;
                    self.on_frame(f.time, &f.frame);
                }
                Ok(None) => break,
                Err(e) => {
                    let src = self.transport.name().to_string();
                    self.fault(
                        now,
                        src,
                        FaultKind::Transport {
                            message: e.to_string(),
                        },
                    );
                    break;
                }
            }
        }
        if let Err(e) = self.run_phase(now, started) {
            let src = self.transport.name().to_string();
            self.fault(
                now,
                src,
                FaultKind::Transport {
                    message: e.to_string(),
                },
            );
        }
        self.check_stale(now, started);
    }

    fn on_frame(&mut self, t: Duration, frame: &CanFrame) {
        let fmt = self.firmware.map(|f| f.mit_format()).unwrap_or_default();
        let d = match decode(frame, fmt) {
            Ok(d) => d,
            Err(_) => {
                self.undecodable += 1;
                return;
            }
        };
        let fw = self.firmware;
        match d.message {
            Message::FirmwareChunk(c) => self.blob.extend_from_slice(&c.bytes),
            Message::JointLimitsReply(l) if (1..=6).contains(&l.motor) => {
                let i = usize::from(l.motor - 1);
                // Both arms of a shared bus answer: keep the tighter limits.
                let merged = match self.limits[i] {
                    None => l,
                    Some(p) => JointLimits {
                        motor: l.motor,
                        max_angle_rad: min_opt(p.max_angle_rad, l.max_angle_rad),
                        min_angle_rad: max_opt(p.min_angle_rad, l.min_angle_rad),
                        max_speed_rad_s: min_opt(p.max_speed_rad_s, l.max_speed_rad_s),
                    },
                };
                self.limits[i] = Some(merged);
            }
            Message::DriverHighSpeed(h) => {
                if let Some(s) = self.slots.iter_mut().find(|s| s.spec.driver_feedback) {
                    let j = usize::from(h.motor - 1);
                    let k = fw.map_or(1.0, |f| f.feedback_torque_factor(h.motor));
                    s.fb.torques[j] = h.effort_nm() * k;
                    s.fb.speeds[j] = h.speed_rad_s;
                    s.fb.torques_time = Some(t);
                }
            }
            Message::DriverLowSpeed(l) => {
                if let Some(s) = self.slots.iter_mut().find(|s| s.spec.driver_feedback) {
                    let j = usize::from(l.motor - 1);
                    s.fb.motors_enabled[j] = l.enabled();
                    s.fb.motors_time = Some(t);
                    s.driver_errors[j] = if l.has_error() { l.status } else { 0 };
                }
            }
            ref m => {
                let Some(s) = self
                    .slots
                    .iter_mut()
                    .find(|s| s.spec.feedback_bank == d.bank)
                else {
                    return;
                };
                let fb = &mut s.fb;
                match m {
                    Message::ArmStatus(a) => {
                        fb.status = Some(*a);
                        fb.status_time = Some(t);
                    }
                    Message::JointFeedback(j) => {
                        let i = j.pair.index();
                        fb.joints[2 * i] = j.first_rad;
                        fb.joints[2 * i + 1] = j.second_rad;
                        fb.joints_time[i] = Some(t);
                    }
                    Message::GripperFeedback(g) => {
                        fb.gripper_m = g.width_m;
                        fb.gripper_effort_nm = g.effort_nm;
                        fb.gripper_enabled = g.enabled();
                        fb.gripper_time = Some(t);
                    }
                    Message::EndPoseXy(p) => {
                        fb.end_pose[0] = p.x_m;
                        fb.end_pose[1] = p.y_m;
                    }
                    Message::EndPoseZRx(p) => {
                        fb.end_pose[2] = p.z_m;
                        fb.end_pose[3] = p.rx_rad;
                    }
                    Message::EndPoseRyRz(p) => {
                        fb.end_pose[4] = p.ry_rad;
                        fb.end_pose[5] = p.rz_rad;
                    }
                    _ => return,
                }
                fb.last_frame = Some(t);
            }
        }
    }

    fn run_phase(&mut self, now: Duration, started: Duration) -> Result<(), DriverError> {
        let retry = |sent: Option<Duration>, every: Duration| sent.is_none_or(|s| now >= s + every);
        match self.phase {
            Phase::QueryFirmware => {
                if !self.blob.is_empty()
                    && self
                        .query_sent
                        .is_some_and(|s| now >= s + Duration::from_millis(50))
                {
                    match FirmwareVersion::from_reply(&self.blob) {
                        Ok(v) => {
                            tracing::debug!(bus = %self.transport.name(), firmware = %v, "firmware");
                            self.firmware = Some(v);
                            self.phase = Phase::QueryLimits;
                            self.query_sent = None;
                            return self.run_phase(now, started);
                        }
                        Err(FirmwareError::NoMarker { .. }) => {}
                        Err(e) => {
                            let src = self.transport.name().to_string();
                            self.fault(
                                now,
                                src,
                                FaultKind::FirmwareUnreadable {
                                    reason: e.to_string(),
                                },
                            );
                            self.phase = Phase::Failed;
                            return Ok(());
                        }
                    }
                }
                if now >= started + self.cfg.connect_timeout {
                    let src = self.transport.name().to_string();
                    self.fault(now, src, FaultKind::NoFirmwareReply);
                    self.phase = Phase::Failed;
                } else if retry(self.query_sent, self.cfg.query_retry) {
                    self.blob.clear();
                    self.query_sent = Some(now);
                    self.send(&Message::FirmwareQuery, Bank::Base)?;
                }
            }
            Phase::QueryLimits => {
                if self.limits.iter().all(Option::is_some) {
                    self.apply_limits(now);
                    self.phase = Phase::Disabled;
                } else if now >= started + self.cfg.connect_timeout {
                    // Without read-back limits, the documented table alone (with margin) is used.
                    tracing::warn!(bus = %self.transport.name(), "no joint-limit replies; using the documented table");
                    self.apply_limits(now);
                    self.phase = Phase::Disabled;
                } else if retry(self.query_sent, self.cfg.query_retry) {
                    self.query_sent = Some(now);
                    for m in 1..=6u8 {
                        if self.limits[usize::from(m - 1)].is_none() {
                            let q = Message::QueryJointLimits(QueryJointLimits {
                                motor: m,
                                what: LimitQuery::AngleAndSpeed,
                            });
                            self.send(&q, Bank::Base)?;
                        }
                    }
                }
            }
            Phase::Enabling => {
                let since = self.enable_since.unwrap_or(now);
                if self.enable_confirmed() {
                    self.phase = Phase::Enabled;
                    for s in &mut self.slots {
                        s.filter.reset_reference(s.fb.joints, s.fb.gripper_m, now);
                        s.target = None;
                        s.mode_sent = None;
                    }
                } else if now >= since + self.cfg.enable_timeout {
                    let src = self.transport.name().to_string();
                    self.fault(now, src, FaultKind::EnableTimeout);
                    self.phase = Phase::Disabled;
                } else if retry(self.enable_sent, self.cfg.enable_retry) {
                    self.enable_sent = Some(now);
                    self.send(
                        &Message::MotorEnable(MotorEnable {
                            motor: 7,
                            enable: EnableFlag::Enable,
                        }),
                        Bank::Base,
                    )?;
                }
            }
            Phase::Enabled => {
                // The joint drivers report disabled again (a reset, a power loss). The gripper
                // is not checked here: compliant mode disables it on purpose.
                let dropped = self.slots.iter().any(|s| {
                    s.spec.driver_feedback
                        && s.fb.motors_time.is_some()
                        && !s.fb.motors_enabled.iter().all(|&e| e)
                });
                if dropped {
                    let src = self.transport.name().to_string();
                    self.fault(now, src, FaultKind::EnableTimeout);
                    self.phase = Phase::Disabled;
                }
            }
            Phase::Disabled | Phase::EStopped | Phase::Failed => {}
        }
        Ok(())
    }

    fn apply_limits(&mut self, now: Duration) {
        let mut configured = self.cfg.joint_table;
        let mut speed = [3.0; 6];
        for (i, l) in self.limits.iter().enumerate() {
            if let Some(l) = l {
                configured[i] = (
                    l.min_angle_rad.unwrap_or(configured[i].0),
                    l.max_angle_rad.unwrap_or(configured[i].1),
                );
                if let Some(s) = l.max_speed_rad_s {
                    speed[i] = s;
                }
            }
        }
        for s in &mut self.slots {
            let lim = SafetyLimits::new(
                &self.cfg.safety,
                &configured,
                &speed,
                &self.cfg.joint_table,
                self.cfg.gripper_stroke_m,
            );
            s.filter.set_limits(lim);
            s.filter.reset_reference(s.fb.joints, s.fb.gripper_m, now);
        }
    }

    fn enable_confirmed(&self) -> bool {
        self.slots.iter().all(|s| {
            let motors = !s.spec.driver_feedback || s.fb.motors_enabled.iter().all(|&e| e);
            motors && s.fb.gripper_enabled
        })
    }

    fn check_stale(&mut self, now: Duration, started: Duration) {
        let limit = self.cfg.stale_after;
        let mut faults = Vec::new();
        for s in &mut self.slots {
            let last = s.fb.joints_complete_time();
            let age = now.saturating_sub(last.unwrap_or(started));
            let stale = age > limit;
            if stale && !s.stale {
                faults.push((s.spec.name.clone(), FaultKind::FeedbackStale { age }));
            }
            s.stale = stale;
            if let Some(st) = s.fb.status {
                let cur = (st.status, st.err_code);
                // Teach record / execute / pause are states, not errors.
                let benign = matches!(
                    st.status,
                    ArmStatusCode::Normal
                        | ArmStatusCode::TeachRecord
                        | ArmStatusCode::TeachExecute
                        | ArmStatusCode::TeachPause
                );
                let bad = !benign || st.err_code != 0;
                if bad && s.last_status != Some(cur) {
                    faults.push((
                        s.spec.name.clone(),
                        FaultKind::ArmStatus {
                            status: st.status,
                            err_code: st.err_code,
                        },
                    ));
                }
                s.last_status = Some(cur);
            }
            for (m, e) in s.driver_errors.iter_mut().enumerate() {
                if *e != 0 {
                    faults.push((
                        s.spec.name.clone(),
                        FaultKind::DriverError {
                            motor: m as u8 + 1,
                            status: *e,
                        },
                    ));
                    *e = 0;
                }
            }
        }
        for (src, k) in faults {
            self.fault(now, src, k);
        }
    }

    /// Enable every motor on the bus (0x471 `07 02`, which reaches every arm on it) and confirm
    /// it from the drivers' feedback. Progresses in [`ArmDriver::poll`].
    pub fn enable(&mut self, now: Duration) {
        if matches!(self.phase, Phase::Disabled | Phase::Enabled) {
            self.phase = Phase::Enabling;
            self.enable_since = Some(now);
            self.enable_sent = None;
        }
    }

    /// Whether connected, enabled and every arm's feedback fresh.
    pub fn is_ready(&self) -> bool {
        self.phase == Phase::Enabled && self.slots.iter().all(|s| !s.stale)
    }

    /// Switch arm `i` to `mode`. Entering position mode starts the step limit from the measured
    /// position, so that the switch is bumpless.
    pub fn set_mode(&mut self, i: usize, mode: ArmMode, now: Duration) -> Result<(), DriverError> {
        if matches!(mode, ArmMode::Compliant { .. }) && !self.mit_usable() {
            return Err(DriverError::MitUnsupported {
                firmware: self.firmware,
            });
        }
        let bank = self.slot(i)?.spec.ctrl_bank;
        let old = self.slot(i)?.mode;
        if old == mode {
            return Ok(());
        }
        if old == ArmMode::DragTeach {
            let end = MotionCtrl1 {
                drag_teach: TeachCtrl::EndRecord,
                ..MotionCtrl1::estop(EStopCmd::None)
            };
            self.send(&Message::MotionCtrl1(end), bank)?;
        }
        if mode == ArmMode::DragTeach {
            let start = MotionCtrl1 {
                drag_teach: TeachCtrl::StartRecord,
                ..MotionCtrl1::estop(EStopCmd::None)
            };
            self.send(&Message::MotionCtrl1(start), bank)?;
        }
        let s = self.slot(i)?;
        if mode == ArmMode::Position && old != ArmMode::Position {
            s.filter.reset_reference(s.fb.joints, s.fb.gripper_m, now);
            s.target = None;
        }
        s.mode = mode;
        s.mode_sent = None;
        s.feedforward = [0.0; 6];
        Ok(())
    }

    /// Give arm `i` a new joint-and-gripper target. It goes through the arm's safety filter;
    /// what passes is streamed from the next [`ArmDriver::flush`] on. Only in position mode.
    pub fn command(
        &mut self,
        i: usize,
        want: &ArmTarget,
        now: Duration,
    ) -> Result<FilterReport, DriverError> {
        let s = self.slot(i)?;
        let (t, rep) = s
            .filter
            .filter(want, now)
            .map_err(|cause| DriverError::Safety {
                arm: s.spec.name.clone(),
                cause,
            })?;
        s.target = Some(t);
        Ok(rep)
    }

    /// Hold arm `i` where it was last commanded (or, if never commanded in position mode, where
    /// it is), switching it to position mode.
    pub fn hold(&mut self, i: usize, now: Duration) -> Result<(), DriverError> {
        if self.slot(i)?.mode != ArmMode::Position {
            self.set_mode(i, ArmMode::Position, now)?;
        }
        let s = self.slot(i)?;
        s.target = s.filter.hold(now);
        Ok(())
    }

    /// Feed-forward torque for arm `i` in compliant mode, N·m per joint (the firmware's torque
    /// scaling is applied when the frames are built; the MIT field range clamps it).
    pub fn set_feedforward(&mut self, i: usize, torque: [f64; 6]) -> Result<(), DriverError> {
        let s = self.slot(i)?;
        s.feedforward = torque.map(|t| if t.is_finite() { t } else { 0.0 });
        Ok(())
    }

    /// Quick e-stop on every arm (0x150 `01` on each arm's control bank).
    pub fn emergency_stop(&mut self, now: Duration) -> Result<(), DriverError> {
        self.phase = Phase::EStopped;
        let banks: Vec<Bank> = self.slots.iter().map(|s| s.spec.ctrl_bank).collect();
        for b in banks {
            self.send(&Message::MotionCtrl1(MotionCtrl1::estop(EStopCmd::Stop)), b)?;
        }
        for s in &mut self.slots {
            s.target = None;
            s.mode = ArmMode::Passive;
        }
        let src = self.transport.name().to_string();
        self.fault(now, src, FaultKind::EmergencyStop);
        Ok(())
    }

    /// Leave e-stop (0x150 `02`, which is also piper_sdk's reset: the motors lose power, so the
    /// arm must be supported). The driver is then disabled and must be enabled again.
    pub fn resume(&mut self) -> Result<(), DriverError> {
        let banks: Vec<Bank> = self.slots.iter().map(|s| s.spec.ctrl_bank).collect();
        for b in banks {
            self.send(
                &Message::MotionCtrl1(MotionCtrl1::estop(EStopCmd::Resume)),
                b,
            )?;
        }
        if self.phase == Phase::EStopped {
            self.phase = Phase::Disabled;
        }
        Ok(())
    }

    /// Stream this cycle's frames: for each arm, by its mode, the mode frame when due and the
    /// targets. At most once per command period; only while enabled.
    pub fn flush(&mut self, now: Duration) -> Result<(), DriverError> {
        if self.phase != Phase::Enabled {
            return Ok(());
        }
        if self
            .last_flush
            .is_some_and(|l| now < l + self.cfg.command_period - Duration::from_micros(100))
        {
            return Ok(());
        }
        self.last_flush = Some(now);
        let fw = self.firmware;
        for i in 0..self.slots.len() {
            let (mode, bank, due, target, ff, joints, gripper) = {
                let s = &self.slots[i];
                let due = s.mode_sent.is_none_or(|t| now >= t + self.cfg.mode_refresh);
                (
                    s.mode,
                    s.spec.ctrl_bank,
                    due,
                    s.target,
                    s.feedforward,
                    s.fb.joints,
                    s.fb.gripper_m,
                )
            };
            match mode {
                ArmMode::Passive | ArmMode::DragTeach => {}
                ArmMode::Position => {
                    let Some(t) = target else { continue };
                    if due {
                        let flag = if self.cfg.high_follow {
                            MitFlag::Mit
                        } else {
                            MitFlag::PositionVelocity
                        };
                        self.send(
                            &Message::ModeCtrl(ModeCtrl::can(
                                MoveMode::J,
                                self.cfg.speed_percent,
                                flag,
                            )),
                            bank,
                        )?;
                        self.slots[i].mode_sent = Some(now);
                    }
                    for m in joint_targets(t.joints()) {
                        self.send(&m, bank)?;
                    }
                    let g = GripperCtrl {
                        width_m: t.gripper_m(),
                        effort_nm: self.cfg.gripper_effort_nm.clamp(0.0, 5.0),
                        code: GripperCode::Enable,
                        set_zero: AeFlag::No,
                    };
                    self.send(&Message::GripperCtrl(g), bank)?;
                }
                ArmMode::Compliant { kd } => {
                    let Some(fw) = fw else { continue };
                    if due {
                        self.send(
                            &Message::ModeCtrl(ModeCtrl::can(fw.mit_move_mode(), 0, MitFlag::Mit)),
                            bank,
                        )?;
                        // The operator moves the leader's gripper by hand.
                        let g = GripperCtrl {
                            width_m: gripper.max(0.0),
                            effort_nm: 0.0,
                            code: GripperCode::Disable,
                            set_zero: AeFlag::No,
                        };
                        self.send(&Message::GripperCtrl(g), bank)?;
                        self.slots[i].mode_sent = Some(now);
                    }
                    for j in 0..6u8 {
                        let ju = usize::from(j);
                        let m = MitCtrl {
                            joint: j + 1,
                            pos_rad: joints[ju],
                            vel_rad_s: 0.0,
                            kp: 0.0,
                            kd,
                            torque_nm: ff[ju] * fw.mit_torque_factor(j + 1),
                        };
                        self.send(&Message::MitCtrl(m), bank)?;
                    }
                }
            }
        }
        Ok(())
    }
}

fn min_opt(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(x), Some(y)) => Some(x.min(y)),
        (x, y) => x.or(y),
    }
}
fn max_opt(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(x), Some(y)) => Some(x.max(y)),
        (x, y) => x.or(y),
    }
}
