//! Simulated PiPER arms behind the in-process bus, answering like the firmware as
//! piper_protocol.md describes it, so the driver and the rig are tested against something that
//! behaves like the arm and not like the code under test. The `sim` crate reuses these.
//!
//! What is modelled, with its source:
//! * feedback streams at the documented total of about 3040 frames/s per arm (§7): 200 Hz for
//!   each of 0x2A1..0x2A8 and 0x251..0x256, 40 Hz for 0x261..0x266 (the split that matches the
//!   total; per-ID rates are undocumented);
//! * 0x4AF: the 11-frame, 88-byte information blob in pyAgxArm's layout (§4.11);
//! * 0x472 -> 0x473 / 0x47C, 0x477 -> 0x478 / 0x47B / 0x47E, 0x474 / 0x475 -> 0x476 ack;
//! * 0x471 enable (after a short delay, reported in 0x261.. B5 bit 6 and 0x2A8 B6 bit 6);
//! * 0x150 e-stop (damped stop, status 0x01) and resume (= reset: motors off, errors cleared);
//! * 0x151 modes; 0x155..0x157 joint targets in MOVE_J (refused with status 0x04 and the
//!   err_code limit bit when outside the configured limits); 0x159 gripper; 0x15A..0x15F MIT
//!   in MIT mode, decoded in the firmware's own layout (a bad checksum is ignored);
//! * 0x470 ID offsets: control 0x15x -> 0x16x/0x17x, feedback 0x2Ax -> 0x2Bx/0x2Cx;
//! * a leader (0x470 B0 = 0xFA) streams no feedback and emits 0x151 / 0x155..0x157 / 0x159 at
//!   200 Hz from where the operator's hand puts it (§5);
//! * an [`OperatorHand`] that moves the arm when it is compliant (leader, drag-teach, MIT with
//!   low stiffness, disabled) and cannot move it against a position loop.
//!
//! Not modelled: gravity (a disabled arm does not drop), the controller's trajectory planner
//! (joint targets are tracked by a rate-limited first-order loop), bus arbitration.

use crate::clock::Clock;
use crate::frame::TimedFrame;
use crate::kinematics;
use crate::protocol::*;
use crate::transport::{bus::BusPort, CanTransport};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Rates at which the simulated firmware streams its feedback.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackRates {
    /// 0x2A1..0x2A8, each.
    pub main_hz: f64,
    /// 0x251..0x256, each.
    pub high_speed_hz: f64,
    /// 0x261..0x266, each.
    pub low_speed_hz: f64,
}

impl Default for FeedbackRates {
    fn default() -> Self {
        FeedbackRates {
            main_hz: 200.0,
            high_speed_hz: 200.0,
            low_speed_hz: 40.0,
        }
    }
}

/// The documented standard-PiPER joint limits, piper_protocol.md §3.4: J1 ±150°, J2 0..180°,
/// J3 -170..0°, J4 ±100°, J5 ±70°, J6 ±120° (in rad).
pub const PIPER_JOINT_LIMITS: [(f64, f64); 6] = [
    ((-150.0f64).to_radians(), 150.0f64.to_radians()),
    (0.0, 180.0f64.to_radians()),
    ((-170.0f64).to_radians(), 0.0),
    ((-100.0f64).to_radians(), 100.0f64.to_radians()),
    ((-70.0f64).to_radians(), 70.0f64.to_radians()),
    ((-120.0f64).to_radians(), 120.0f64.to_radians()),
];

/// How a simulated arm is built and what its flash holds.
#[derive(Debug, Clone)]
pub struct SimArmConfig {
    /// A label.
    pub name: String,
    /// Main-controller firmware.
    pub firmware: FirmwareVersion,
    /// Role and ID offsets as stored by 0x470.
    pub linkage: LinkageConfig,
    /// Starting joint angles, rad.
    pub initial_joints: [f64; 6],
    /// Configured angle limits (reported on 0x473), rad.
    pub joint_limits: [(f64, f64); 6],
    /// Configured max joint speed (0x473), rad/s.
    pub max_speed: [f64; 6],
    /// Configured max joint acceleration (0x47C), rad/s².
    pub max_acc: [f64; 6],
    /// Gripper stroke (0x47D B1), m.
    pub gripper_stroke_m: f64,
    /// Feedback rates.
    pub rates: FeedbackRates,
    /// Time from 0x471 enable to the drivers reporting enabled.
    pub enable_delay: Duration,
    /// Whether the joint drivers' 0x251..0x266 frames reach the bus. These IDs have no offset
    /// (can_id.py shifts only 0x2A1..0x2A8), so on a bus shared by two motion-output arms they
    /// would collide; the rig's leader is configured without them.
    pub driver_feedback: bool,
    /// Torque each joint needs to hold still (stands in for gravity load), N·m.
    pub holding_torque: [f64; 6],
    /// Physics-driven (the `sim` crate): the joints and the gripper are bodies of a physics
    /// engine, stepped by [`SimArm::motor_step`]; the firmware's servo law turns its targets
    /// into motor torques and reports the physics' state. Off: the built-in kinematic model.
    pub physics: Option<MotorModel>,
}

/// The motors and servo law of a physics-driven arm (see [`SimArmConfig::physics`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorModel {
    /// Position-loop stiffness per joint, N·m/rad.
    pub kp: [f64; 6],
    /// Position-loop damping per joint, N·m·s/rad.
    pub kd: [f64; 6],
    /// Largest motor torque per joint, N·m.
    pub torque_limit: [f64; 6],
    /// Damping of the e-stop's controlled sink, N·m·s/rad.
    pub estop_damping: f64,
    /// Gripper position-loop stiffness, N/m of width.
    pub gripper_kp: f64,
    /// Gripper damping, N·s/m.
    pub gripper_kd: f64,
    /// Largest gripper (finger) force, N.
    pub gripper_force_limit: f64,
}

impl Default for MotorModel {
    /// Gains for a PiPER-sized arm with reflected motor inertia: J1..J3 stiffer than the
    /// wrist; torque limits near the PiPER's rated joint torques.
    fn default() -> Self {
        MotorModel {
            kp: [120.0, 160.0, 120.0, 30.0, 30.0, 15.0],
            kd: [6.0, 8.0, 6.0, 1.2, 1.2, 0.6],
            torque_limit: [20.0, 30.0, 20.0, 8.0, 8.0, 8.0],
            estop_damping: 6.0,
            gripper_kp: 600.0,
            gripper_kd: 8.0,
            gripper_force_limit: 20.0,
        }
    }
}

/// What the physics measures of a physics-driven arm before a step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PhysicsSample {
    /// Joint angles, rad.
    pub q: [f64; 6],
    /// Joint velocities, rad/s.
    pub qd: [f64; 6],
    /// Torque that holds the arm against gravity (and velocity-dependent forces) now, N·m.
    pub bias: [f64; 6],
    /// Gripper width, m.
    pub gripper_m: f64,
    /// Gripper opening speed, m/s.
    pub gripper_speed: f64,
}

/// What the motors of a physics-driven arm apply over the next physics step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotorCommand {
    /// Joint torques, N·m.
    pub torque: [f64; 6],
    /// Gripper force, N (positive opens).
    pub gripper_force: f64,
}

impl SimArmConfig {
    /// A standard PiPER follower on base IDs.
    pub fn follower(name: &str, firmware: FirmwareVersion) -> Self {
        SimArmConfig {
            name: name.to_string(),
            firmware,
            linkage: LinkageConfig {
                role: LinkageRole::Follower,
                feedback_offset: IdOffset::None,
                ctrl_offset: IdOffset::None,
                linkage_offset: IdOffset::None,
            },
            initial_joints: [0.0, 0.5, -0.5, 0.0, 0.3, 0.0],
            joint_limits: PIPER_JOINT_LIMITS,
            max_speed: [3.0; 6],
            max_acc: [5.0; 6],
            gripper_stroke_m: 0.07,
            rates: FeedbackRates::default(),
            enable_delay: Duration::from_millis(30),
            driver_feedback: true,
            holding_torque: [0.0, 2.0, 1.0, 0.1, 0.2, 0.0],
            physics: None,
        }
    }

    /// The rig's leader: a motion-output arm whose feedback and control IDs are shifted by 0x10
    /// (0x470 `FC 10 10 10`), without driver feedback on the shared bus.
    pub fn rig_leader(name: &str, firmware: FirmwareVersion) -> Self {
        let mut c = Self::follower(name, firmware);
        c.linkage = LinkageConfig {
            role: LinkageRole::Follower,
            feedback_offset: IdOffset::X10,
            ctrl_offset: IdOffset::X10,
            linkage_offset: IdOffset::X10,
        };
        c.driver_feedback = false;
        c
    }
}

/// The operator's hand on an arm: where it pulls the joints and the gripper. Clones share it.
#[derive(Debug, Clone, Default)]
pub struct OperatorHand {
    inner: Arc<Mutex<Option<HandPose>>>,
}

/// Where the hand pulls: joint angles (rad) and gripper width (m).
type HandPose = ([f64; 6], f64);

impl OperatorHand {
    /// Hold the arm and pull it toward `joints` (rad) and `gripper_m`.
    pub fn grab(&self, joints: [f64; 6], gripper_m: f64) {
        *self.inner.lock().unwrap_or_else(|p| p.into_inner()) = Some((joints, gripper_m));
    }
    /// Let go.
    pub fn release(&self) {
        *self.inner.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }
    fn get(&self) -> Option<HandPose> {
        *self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// External torque on the arm's joints (contact with the world), N·m. Clones share it.
#[derive(Debug, Clone, Default)]
pub struct ExternalTorque {
    inner: Arc<Mutex<[f64; 6]>>,
}

impl ExternalTorque {
    /// Set the torque the world applies to each joint.
    pub fn set(&self, t: [f64; 6]) {
        *self.inner.lock().unwrap_or_else(|p| p.into_inner()) = t;
    }
    fn get(&self) -> [f64; 6] {
        *self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[derive(Debug, Clone, Copy)]
struct MitCmd {
    p: f64,
    v: f64,
    kp: f64,
    kd: f64,
    t: f64,
}

/// Everything the firmware would know, readable by tests.
#[derive(Debug, Clone)]
pub struct SimArmState {
    /// Joint angles, rad.
    pub q: [f64; 6],
    /// Joint velocities, rad/s.
    pub qd: [f64; 6],
    /// Position-loop target, rad.
    pub target: [f64; 6],
    /// Gripper width, m.
    pub gripper: f64,
    /// Gripper target, m.
    pub gripper_target: f64,
    /// Motor torque each joint produces now, N·m.
    pub torque: [f64; 6],
    /// Motors enabled.
    pub enabled: bool,
    /// Gripper enabled.
    pub gripper_enabled: bool,
    /// Control mode (0x151 B0).
    pub ctrl_mode: CtrlMode,
    /// Move mode (0x151 B1).
    pub move_mode: MoveMode,
    /// Loop (0x151 B3).
    pub mit_flag: MitFlag,
    /// Speed percent (0x151 B2).
    pub speed_percent: u8,
    /// Arm status (0x2A1 B1).
    pub status: ArmStatusCode,
    /// Drag-teach state.
    pub teach: TeachCtrl,
    /// err_code (0x2A1 B6..B7).
    pub err_code: u16,
    /// Control frames received and acted on, per kind (for tests).
    pub joint_commands: u64,
    /// MIT frames received and acted on.
    pub mit_commands: u64,
    /// Last MIT torque field received per joint (after the firmware's own decoding), N·m.
    pub last_mit_torque: [f64; 6],
    /// MIT frames ignored for a bad checksum.
    pub bad_checksums: u64,
}

/// One simulated arm on a bus port. Call [`SimArm::step`] with the bus clock's time, or run it
/// on a thread with [`SimArm::spawn`].
pub struct SimArm {
    cfg: SimArmConfig,
    port: BusPort,
    st: SimArmState,
    mit: [Option<MitCmd>; 6],
    enable_at: Option<Duration>,
    last_t: Option<Duration>,
    next_main: Duration,
    next_high: Duration,
    next_low: Duration,
    hand: OperatorHand,
    external: ExternalTorque,
    max_acc: [f64; 6],
    gripper_param: GripperParams,
    end_limits: EndLimits,
    collision: [u8; 6],
    /// Physics mode: the firmware's planner output (rate-limited toward the target).
    setpoint: [f64; 6],
    gripper_setpoint: f64,
}

const INERTIA: f64 = 0.05;
const FRICTION: f64 = 0.3;
const POSITION_TAU: f64 = 0.02;
const POSITION_STIFFNESS: f64 = 40.0;
const HAND_STIFFNESS: f64 = 30.0;
const HAND_DAMPING: f64 = 2.0;
const HAND_SPEED: f64 = 2.0;

impl SimArm {
    /// Attach a simulated arm to `port`.
    pub fn new(cfg: SimArmConfig, port: BusPort) -> Self {
        let q = cfg.initial_joints;
        SimArm {
            st: SimArmState {
                q,
                qd: [0.0; 6],
                target: q,
                gripper: 0.0,
                gripper_target: 0.0,
                torque: cfg.holding_torque,
                enabled: false,
                gripper_enabled: false,
                ctrl_mode: CtrlMode::Standby,
                move_mode: MoveMode::J,
                mit_flag: MitFlag::PositionVelocity,
                speed_percent: 0,
                status: ArmStatusCode::Normal,
                teach: TeachCtrl::Off,
                err_code: 0,
                joint_commands: 0,
                mit_commands: 0,
                last_mit_torque: [0.0; 6],
                bad_checksums: 0,
            },
            mit: [None; 6],
            enable_at: None,
            last_t: None,
            next_main: Duration::ZERO,
            next_high: Duration::ZERO,
            next_low: Duration::ZERO,
            hand: OperatorHand::default(),
            external: ExternalTorque::default(),
            max_acc: cfg.max_acc,
            gripper_param: GripperParams {
                teaching_range_percent: 100,
                max_range_mm: (cfg.gripper_stroke_m * 1000.0).round() as u8,
                teaching_friction: 1,
            },
            end_limits: EndLimits {
                linear_vel_m_s: Some(0.5),
                angular_vel_rad_s: Some(1.0),
                linear_acc_m_s2: Some(0.8),
                angular_acc_rad_s2: Some(1.5),
            },
            collision: [1; 6],
            setpoint: q,
            gripper_setpoint: 0.0,
            cfg,
            port,
        }
    }

    /// The operator's hand on this arm.
    pub fn hand(&self) -> OperatorHand {
        self.hand.clone()
    }

    /// The world's torque on this arm.
    pub fn external_torque(&self) -> ExternalTorque {
        self.external.clone()
    }

    /// The firmware's view of the arm.
    pub fn state(&self) -> &SimArmState {
        &self.st
    }

    /// The configuration.
    pub fn config(&self) -> &SimArmConfig {
        &self.cfg
    }

    /// Physics mode ([`SimArmConfig::physics`]): one servo tick of `dt` seconds on the
    /// physics' measurement `s`. The firmware takes the measured state as its own (what its
    /// feedback reports), moves its planner setpoint toward the target at the configured speed
    /// and returns the motor torques for the next physics step: position mode is
    /// `bias + kp (setpoint - q) + kd (setpoint' - q')`, MIT mode the MIT law, drag-teach
    /// gravity compensation only, e-stop a damped sink, disabled motors nothing (the arm
    /// falls), each clamped to the torque limit. Without physics mode it returns zero torques
    /// and changes nothing.
    pub fn motor_step(&mut self, s: &PhysicsSample, dt: f64) -> MotorCommand {
        let Some(m) = self.cfg.physics else {
            return MotorCommand::default();
        };
        let st = &mut self.st;
        st.q = s.q;
        st.qd = s.qd;
        st.gripper = s.gripper_m.clamp(0.0, self.cfg.gripper_stroke_m);
        let estop = st.status == ArmStatusCode::EmergencyStop;
        let drag = st.teach == TeachCtrl::StartRecord;
        let leader = self.cfg.linkage.role == LinkageRole::Leader;
        let mit_mode = st.mit_flag == MitFlag::Mit
            && matches!(st.move_mode, MoveMode::Mit | MoveMode::MitV188);
        let mut out = MotorCommand::default();
        for j in 0..6 {
            let position = st.enabled && !estop && !leader && !drag;
            let tau = if !st.enabled {
                0.0
            } else if estop {
                -m.estop_damping * s.qd[j]
            } else if leader || drag {
                s.bias[j]
            } else if let (true, Some(c)) = (mit_mode, self.mit[j]) {
                let factor = 1.0 / self.cfg.firmware.mit_torque_factor(j as u8 + 1);
                c.kp * (c.p - s.q[j]) + c.kd * (c.v - s.qd[j]) + c.t * factor
            } else {
                let vmax = match st.mit_flag {
                    MitFlag::Mit => self.cfg.max_speed[j],
                    _ => self.cfg.max_speed[j] * f64::from(st.speed_percent.min(100)) / 100.0,
                };
                let step = (st.target[j] - self.setpoint[j]).clamp(-vmax * dt, vmax * dt);
                self.setpoint[j] += step;
                let v = if dt > 0.0 { step / dt } else { 0.0 };
                s.bias[j] + m.kp[j] * (self.setpoint[j] - s.q[j]) + m.kd[j] * (v - s.qd[j])
            };
            if !position || mit_mode {
                self.setpoint[j] = s.q[j];
                st.target[j] = s.q[j];
            }
            let lim = m.torque_limit[j].abs();
            out.torque[j] = if tau.is_finite() {
                tau.clamp(-lim, lim)
            } else {
                0.0
            };
            st.torque[j] = out.torque[j];
        }
        if st.gripper_enabled && !estop {
            let step = (st.gripper_target - self.gripper_setpoint).clamp(-0.1 * dt, 0.1 * dt);
            self.gripper_setpoint += step;
            let f = m.gripper_kp * (self.gripper_setpoint - s.gripper_m)
                - m.gripper_kd * s.gripper_speed;
            out.gripper_force = f.clamp(-m.gripper_force_limit, m.gripper_force_limit);
        } else {
            self.gripper_setpoint = st.gripper;
            st.gripper_target = st.gripper;
        }
        out
    }

    /// Plug the arm into or out of its bus (a cable fault).
    pub fn set_connected(&self, on: bool) {
        self.port.set_connected(on);
    }

    fn ctrl_bank(&self) -> Bank {
        Bank::from_offset(self.cfg.linkage.ctrl_offset).unwrap_or_default()
    }
    fn feedback_bank(&self) -> Bank {
        Bank::from_offset(self.cfg.linkage.feedback_offset).unwrap_or_default()
    }
    fn linkage_bank(&self) -> Bank {
        Bank::from_offset(self.cfg.linkage.linkage_offset).unwrap_or_default()
    }
    fn is_leader(&self) -> bool {
        self.cfg.linkage.role == LinkageRole::Leader
    }

    fn send(&mut self, msg: &Message, bank: Bank) {
        if let Ok(f) = encode(msg, bank, self.cfg.firmware.mit_format()) {
            // A port send only fails when the bus is gone; a firmware has no one to tell.
            let _ = self.port.send(&f);
        }
    }

    /// Advance the arm to time `now`: act on every frame received, integrate the joints, and
    /// emit the feedback that has come due.
    pub fn step(&mut self, now: Duration) {
        while let Ok(Some(f)) = self.port.try_recv() {
            self.on_frame(f);
        }
        if let Some(at) = self.enable_at {
            if now >= at {
                self.st.enabled = true;
                self.st.gripper_enabled = true;
                self.enable_at = None;
            }
        }
        let last = self.last_t.unwrap_or(now);
        let mut t = if self.cfg.physics.is_some() {
            now
        } else {
            last
        };
        let dt_max = Duration::from_micros(500);
        while t < now {
            let dt = (now - t).min(dt_max);
            self.integrate(dt.as_secs_f64());
            t += dt;
        }
        self.last_t = Some(now);
        self.emit(now);
    }

    fn integrate(&mut self, dt: f64) {
        let hand = self.hand.get();
        let ext = self.external.get();
        let st = &mut self.st;
        let drag = st.teach == TeachCtrl::StartRecord;
        let leader = self.cfg.linkage.role == LinkageRole::Leader;
        let mit_mode = st.mit_flag == MitFlag::Mit
            && matches!(st.move_mode, MoveMode::Mit | MoveMode::MitV188);
        for j in 0..6 {
            let estop = st.status == ArmStatusCode::EmergencyStop;
            if leader || drag || !st.enabled {
                // Compliant: the hand moves the joint, gravity compensated by the firmware.
                if let Some((hq, _)) = hand {
                    let err = hq[j] - st.q[j];
                    let v = (err / POSITION_TAU).clamp(-HAND_SPEED, HAND_SPEED);
                    st.qd[j] = v;
                    st.q[j] += v * dt;
                } else {
                    st.qd[j] = 0.0;
                }
                st.target[j] = st.q[j];
                st.torque[j] = if st.enabled || leader {
                    self.cfg.holding_torque[j]
                } else {
                    0.0
                };
                continue;
            }
            if estop {
                st.qd[j] *= (-dt / 0.05).exp();
                st.q[j] += st.qd[j] * dt;
                st.target[j] = st.q[j];
                st.torque[j] = self.cfg.holding_torque[j];
                continue;
            }
            if mit_mode {
                if let Some(m) = self.mit[j] {
                    let factor = 1.0 / self.cfg.firmware.mit_torque_factor(j as u8 + 1);
                    let tau = m.kp * (m.p - st.q[j]) + m.kd * (m.v - st.qd[j]) + m.t * factor;
                    let mut hand_tau = 0.0;
                    if let Some((hq, _)) = hand {
                        hand_tau = HAND_STIFFNESS * (hq[j] - st.q[j]) - HAND_DAMPING * st.qd[j];
                    }
                    let acc = (tau + hand_tau + ext[j] - FRICTION * st.qd[j]) / INERTIA;
                    st.qd[j] = (st.qd[j] + acc * dt).clamp(-10.0, 10.0);
                    st.q[j] += st.qd[j] * dt;
                    st.torque[j] = tau + self.cfg.holding_torque[j];
                }
                st.target[j] = st.q[j];
                continue;
            }
            // Position loop: rate-limited first-order tracking of the target; the motor
            // carries the holding torque, the external torque and a tracking term.
            let vmax = match st.mit_flag {
                MitFlag::Mit => self.cfg.max_speed[j],
                _ => self.cfg.max_speed[j] * f64::from(st.speed_percent.min(100)) / 100.0,
            };
            let err = st.target[j] - st.q[j];
            let v = (err / POSITION_TAU).clamp(-vmax, vmax);
            st.qd[j] = v;
            st.q[j] += v * dt;
            st.torque[j] =
                self.cfg.holding_torque[j] - ext[j] + POSITION_STIFFNESS * (st.target[j] - st.q[j]);
        }
        // Gripper.
        let st = &mut self.st;
        let compliant = leader || drag || !st.gripper_enabled;
        let gt = match hand {
            Some((_, g)) if compliant => g,
            // A compliant gripper nobody holds stays where it was left, as its joints do (it
            // used to spring back to its last commanded target when the hand let go).
            None if compliant => {
                st.gripper_target = st.gripper;
                st.gripper
            }
            _ => st.gripper_target,
        };
        if st.gripper_enabled || leader || drag {
            let e = gt - st.gripper;
            st.gripper += (e / POSITION_TAU).clamp(-0.1, 0.1) * dt;
            st.gripper = st.gripper.clamp(0.0, self.cfg.gripper_stroke_m);
        }
    }

    fn on_frame(&mut self, f: TimedFrame) {
        let Ok(d) = decode(&f.frame, self.cfg.firmware.mit_format()) else {
            if let Err(DecodeError::BadChecksum { .. }) =
                decode(&f.frame, self.cfg.firmware.mit_format())
            {
                self.st.bad_checksums += 1;
            }
            return;
        };
        let ctrl = (0x150..=0x17F).contains(&f.frame.id());
        if ctrl && d.bank != self.ctrl_bank() {
            return; // addressed to another arm
        }
        if self.is_leader() && ctrl {
            return; // a teaching-input arm ignores control commands
        }
        let fw = self.cfg.firmware;
        match d.message {
            Message::FirmwareQuery => {
                for chunk in firmware_blob(fw).chunks(8) {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(chunk);
                    self.send(
                        &Message::FirmwareChunk(FirmwareChunk { bytes: b }),
                        Bank::Base,
                    );
                }
            }
            Message::QueryJointLimits(q) => {
                let motors: Vec<u8> = if q.motor == 7 {
                    (1..=6).collect()
                } else {
                    vec![q.motor]
                };
                for m in motors.into_iter().filter(|m| (1..=6).contains(m)) {
                    let i = usize::from(m - 1);
                    let msg = match q.what {
                        LimitQuery::MaxAcc => Message::MaxAccReply(MaxAccReply {
                            motor: m,
                            max_acc_rad_s2: self.max_acc[i],
                        }),
                        _ => Message::JointLimitsReply(JointLimits {
                            motor: m,
                            max_angle_rad: Some(self.cfg.joint_limits[i].1),
                            min_angle_rad: Some(self.cfg.joint_limits[i].0),
                            max_speed_rad_s: Some(self.cfg.max_speed[i]),
                        }),
                    };
                    self.send(&msg, Bank::Base);
                }
            }
            Message::SetJointLimits(l) if (1..=6).contains(&l.motor) => {
                let i = usize::from(l.motor - 1);
                if let Some(v) = l.max_angle_rad {
                    self.cfg.joint_limits[i].1 = v;
                }
                if let Some(v) = l.min_angle_rad {
                    self.cfg.joint_limits[i].0 = v;
                }
                if let Some(v) = l.max_speed_rad_s {
                    self.cfg.max_speed[i] = v;
                }
                self.send(
                    &Message::SetAck(SetAck {
                        instruction_index: 0x74,
                        zero_ok: 0,
                        trajectory_index: 0,
                    }),
                    Bank::Base,
                );
            }
            Message::JointConfig(c) => {
                if c.apply_max_acc == AeFlag::Yes {
                    if let Some(a) = c.max_acc_rad_s2 {
                        for m in 1..=6u8 {
                            if c.motor == m || c.motor == 7 {
                                self.max_acc[usize::from(m - 1)] = a;
                            }
                        }
                    }
                }
                if c.clear_error == AeFlag::Yes {
                    self.st.err_code = 0;
                }
                let zero_ok = u8::from(c.set_zero == AeFlag::Yes && !self.st.enabled);
                self.send(
                    &Message::SetAck(SetAck {
                        instruction_index: 0x75,
                        zero_ok,
                        trajectory_index: 0,
                    }),
                    Bank::Base,
                );
            }
            Message::ParamRequest(p) => {
                let reply = match p.query {
                    ParamQuery::EndVelAcc => Some(Message::EndLimitsReply(self.end_limits)),
                    ParamQuery::CollisionLevel => {
                        Some(Message::CollisionLevelsReply(CollisionLevels {
                            levels: self.collision,
                        }))
                    }
                    ParamQuery::GripperParams if fw >= FirmwareVersion::new(1, 5, 2) => {
                        Some(Message::GripperParamsReply(self.gripper_param))
                    }
                    _ => None,
                };
                if let Some(r) = reply {
                    self.send(&r, Bank::Base);
                }
            }
            Message::SetEndLimits(l) => {
                let keep = |new: Option<f64>, old: Option<f64>| new.or(old);
                self.end_limits = EndLimits {
                    linear_vel_m_s: keep(l.linear_vel_m_s, self.end_limits.linear_vel_m_s),
                    angular_vel_rad_s: keep(l.angular_vel_rad_s, self.end_limits.angular_vel_rad_s),
                    linear_acc_m_s2: keep(l.linear_acc_m_s2, self.end_limits.linear_acc_m_s2),
                    angular_acc_rad_s2: keep(
                        l.angular_acc_rad_s2,
                        self.end_limits.angular_acc_rad_s2,
                    ),
                };
                self.send(
                    &Message::SetAck(SetAck {
                        instruction_index: 0x79,
                        zero_ok: 0,
                        trajectory_index: 0,
                    }),
                    Bank::Base,
                );
            }
            Message::SetCollisionLevels(c) => self.collision = c.levels,
            Message::SetGripperParams(g) => {
                self.gripper_param = g;
                if g.max_range_mm > 0 {
                    self.cfg.gripper_stroke_m = f64::from(g.max_range_mm) / 1000.0;
                }
            }
            Message::LinkageConfig(l) => {
                let merge = |new: IdOffset, old: IdOffset| {
                    if new == IdOffset::None {
                        IdOffset::None
                    } else {
                        if new.is_known() {
                            new
                        } else {
                            old
                        }
                    }
                };
                if l.role != LinkageRole::NoChange && l.role.is_known() {
                    self.cfg.linkage.role = l.role;
                }
                self.cfg.linkage.feedback_offset =
                    merge(l.feedback_offset, self.cfg.linkage.feedback_offset);
                self.cfg.linkage.ctrl_offset = merge(l.ctrl_offset, self.cfg.linkage.ctrl_offset);
                self.cfg.linkage.linkage_offset =
                    merge(l.linkage_offset, self.cfg.linkage.linkage_offset);
                self.st.ctrl_mode = CtrlMode::Standby;
            }
            Message::MotorEnable(e) => {
                let all = matches!(e.motor, 7 | 0xFF);
                match e.enable {
                    EnableFlag::Enable
                        if (all || (1..=6).contains(&e.motor))
                            && !self.st.enabled
                            && self.enable_at.is_none() =>
                    {
                        self.enable_at = Some(f.time + self.cfg.enable_delay);
                    }
                    EnableFlag::Disable => {
                        self.st.enabled = false;
                        self.st.gripper_enabled = false;
                        self.enable_at = None;
                    }
                    _ => {}
                }
            }
            Message::MotionCtrl1(m) => {
                match m.emergency_stop {
                    EStopCmd::Stop => self.st.status = ArmStatusCode::EmergencyStop,
                    EStopCmd::Resume => {
                        // Resume is ResetPiper: power off, errors and flags cleared.
                        self.st.status = ArmStatusCode::Normal;
                        self.st.err_code = 0;
                        self.st.enabled = false;
                        self.st.gripper_enabled = false;
                        self.st.ctrl_mode = CtrlMode::Standby;
                        self.st.teach = TeachCtrl::Off;
                        self.mit = [None; 6];
                    }
                    _ => {}
                }
                match m.drag_teach {
                    TeachCtrl::StartRecord => self.st.teach = TeachCtrl::StartRecord,
                    TeachCtrl::EndRecord => {
                        self.st.teach = TeachCtrl::Off;
                        self.st.target = self.st.q;
                    }
                    _ => {}
                }
            }
            Message::ModeCtrl(m) => {
                if m.ctrl_mode.is_known() {
                    self.st.ctrl_mode = m.ctrl_mode;
                }
                if m.move_mode.is_known() {
                    let was_position =
                        !matches!(self.st.move_mode, MoveMode::Mit | MoveMode::MitV188);
                    self.st.move_mode = m.move_mode;
                    if was_position != !matches!(m.move_mode, MoveMode::Mit | MoveMode::MitV188) {
                        self.st.target = self.st.q;
                        self.mit = [None; 6];
                    }
                }
                self.st.speed_percent = m.speed_percent;
                if m.mit_mode.is_known() {
                    self.st.mit_flag = m.mit_mode;
                }
            }
            Message::JointTargets(j) => {
                if self.st.ctrl_mode != CtrlMode::Can
                    || self.st.move_mode != MoveMode::J
                    || !self.st.enabled
                    || self.st.status == ArmStatusCode::EmergencyStop
                    || self.st.teach == TeachCtrl::StartRecord
                {
                    return;
                }
                let i = j.pair.index();
                let mut ok = true;
                for (k, v) in [(2 * i, j.first_rad), (2 * i + 1, j.second_rad)] {
                    let (lo, hi) = self.cfg.joint_limits[k];
                    if v < lo - 1e-6 || v > hi + 1e-6 {
                        self.st.status = ArmStatusCode::TargetAngleExceedsLimit;
                        self.st.err_code |= 1 << (8 + k);
                        ok = false;
                    }
                }
                if ok {
                    self.st.target[2 * i] = j.first_rad;
                    self.st.target[2 * i + 1] = j.second_rad;
                    self.st.joint_commands += 1;
                    if self.st.status == ArmStatusCode::TargetAngleExceedsLimit {
                        self.st.status = ArmStatusCode::Normal;
                    }
                }
            }
            Message::GripperCtrl(g) => {
                match g.code {
                    GripperCode::Enable | GripperCode::EnableClearError => {
                        self.st.gripper_enabled = self.st.enabled
                    }
                    GripperCode::Disable | GripperCode::DisableClearError => {
                        self.st.gripper_enabled = false
                    }
                    GripperCode::Unknown(_) => {}
                }
                if self.st.status != ArmStatusCode::EmergencyStop {
                    self.st.gripper_target = g.width_m.clamp(0.0, self.cfg.gripper_stroke_m);
                }
            }
            Message::MitCtrl(c) => {
                let mit_mode =
                    self.st.mit_flag == MitFlag::Mit && self.st.move_mode == fw.mit_move_mode();
                if !fw.supports_mit()
                    || !mit_mode
                    || !self.st.enabled
                    || self.st.status == ArmStatusCode::EmergencyStop
                {
                    return;
                }
                let j = usize::from(c.joint - 1);
                self.mit[j] = Some(MitCmd {
                    p: c.pos_rad,
                    v: c.vel_rad_s,
                    kp: c.kp,
                    kd: c.kd,
                    t: c.torque_nm,
                });
                self.st.last_mit_torque[j] = c.torque_nm;
                self.st.mit_commands += 1;
            }
            _ => {}
        }
    }

    fn emit(&mut self, now: Duration) {
        let rates = self.cfg.rates;
        let period = |hz: f64| Duration::from_secs_f64(1.0 / hz);
        if self.is_leader() {
            // A teaching-input arm streams its pose as control frames (to the follower).
            while now >= self.next_main {
                self.next_main += period(rates.main_hz);
                let bank = self.linkage_bank();
                self.send(
                    &Message::ModeCtrl(ModeCtrl::can(MoveMode::J, 100, MitFlag::Mit)),
                    bank,
                );
                for m in joint_targets(&self.st.q) {
                    self.send(&m, bank);
                }
                let g = Message::GripperCtrl(GripperCtrl {
                    width_m: self.st.gripper * f64::from(self.gripper_param.teaching_range_percent)
                        / 100.0,
                    effort_nm: 1.0,
                    code: GripperCode::Enable,
                    set_zero: AeFlag::No,
                });
                self.send(&g, bank);
            }
            return;
        }
        let fb = self.feedback_bank();
        while now >= self.next_main {
            self.next_main += period(rates.main_hz);
            let st = &self.st;
            let reached =
                st.q.iter()
                    .zip(&st.target)
                    .all(|(a, b)| (a - b).abs() < 0.01);
            let msgs = {
                let (p, r) = kinematics::forward(&st.q);
                let mut v = vec![Message::ArmStatus(ArmStatus {
                    ctrl_mode: st.ctrl_mode,
                    status: st.status,
                    move_mode: st.move_mode,
                    teach: st.teach,
                    motion: if reached {
                        MotionStatus::Reached
                    } else {
                        MotionStatus::NotReached
                    },
                    trajectory_point: 0,
                    err_code: st.err_code,
                })];
                v.push(Message::EndPoseXy(EndPoseXy {
                    x_m: p[0],
                    y_m: p[1],
                }));
                v.push(Message::EndPoseZRx(EndPoseZRx {
                    z_m: p[2],
                    rx_rad: r[0],
                }));
                v.push(Message::EndPoseRyRz(EndPoseRyRz {
                    ry_rad: r[1],
                    rz_rad: r[2],
                }));
                v.extend(joint_feedback(&st.q));
                let effort: f64 = if st.gripper_enabled { 0.2 } else { -0.012 };
                v.push(Message::GripperFeedback(GripperFeedback {
                    width_m: st.gripper,
                    effort_nm: effort,
                    status: if st.gripper_enabled { 0xC0 } else { 0x80 },
                    mode: 0,
                }));
                v
            };
            for m in &msgs {
                self.send(m, fb);
            }
        }
        if !self.cfg.driver_feedback {
            self.next_high = now;
            self.next_low = now;
            return;
        }
        while now >= self.next_high {
            self.next_high += period(rates.high_speed_hz);
            for j in 0..6u8 {
                let i = usize::from(j);
                // The drivers report phase current; torque = current * k (* 4 on J1..3 for
                // firmware <= S-V1.8-2), so invert that here.
                let k = EFFORT_PER_AMP[i] * self.cfg.firmware.feedback_torque_factor(j + 1);
                let m = Message::DriverHighSpeed(DriverHighSpeed {
                    motor: j + 1,
                    speed_rad_s: self.st.qd[i].clamp(-32.0, 32.0),
                    current_a: (self.st.torque[i] / k).clamp(-32.0, 32.0),
                    position_rad: self.st.q[i],
                });
                self.send(&m, Bank::Base);
            }
        }
        while now >= self.next_low {
            self.next_low += period(rates.low_speed_hz);
            for j in 0..6u8 {
                let m = Message::DriverLowSpeed(DriverLowSpeed {
                    motor: j + 1,
                    voltage_v: 24.0,
                    driver_temp_c: 35,
                    motor_temp_c: 30,
                    status: if self.st.enabled { 0x40 } else { 0x00 },
                    bus_current_a: 0.0,
                });
                self.send(&m, Bank::Base);
            }
        }
    }

    /// A follower arm of `firmware` on a fresh in-process bus, running on its own thread (1 ms
    /// steps) until the returned handle is dropped, and a port of that bus to talk to it: what
    /// `piper status --sim` connects to.
    pub fn on_own_bus(
        firmware: FirmwareVersion,
        clock: Arc<dyn Clock>,
    ) -> (crate::transport::bus::BusPort, SimArmThread) {
        let bus = crate::transport::bus::VirtualBus::new(clock.clone());
        let arm = SimArm::new(SimArmConfig::follower("sim", firmware), bus.port("sim-arm"));
        let thread = arm.spawn(clock, Duration::from_millis(1));
        (bus.port("sim"), thread)
    }

    /// Run the arm on its own thread, stepping every `period` on `clock`, until the returned
    /// handle is dropped.
    pub fn spawn(mut self, clock: Arc<dyn Clock>, period: Duration) -> SimArmThread {
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let s = stop.clone();
        let join = std::thread::spawn(move || {
            while !s.load(std::sync::atomic::Ordering::Relaxed) {
                self.step(clock.now());
                std::thread::sleep(period);
            }
        });
        SimArmThread {
            stop,
            join: Some(join),
        }
    }
}

/// A simulated arm running on a thread; dropping it stops the thread.
pub struct SimArmThread {
    stop: Arc<std::sync::atomic::AtomicBool>,
    join: Option<std::thread::JoinHandle<()>>,
}

impl Drop for SimArmThread {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

/// The 88-byte firmware information blob in pyAgxArm's layout: hardware version at `[0:8]`, node
/// type at `[32:38]`, software version at `[60:68]`, production date at `[68:74]`.
pub fn firmware_blob(fw: FirmwareVersion) -> [u8; 88] {
    let mut b = [0u8; 88];
    b[0..8].copy_from_slice(b"H-V1.2-1");
    b[16..18].copy_from_slice(b"01");
    b[32..38].copy_from_slice(b"ARM_MC");
    let s = fw.to_string();
    let n = s.len().min(8);
    b[60..60 + n].copy_from_slice(&s.as_bytes()[..n]);
    b[68..74].copy_from_slice(b"250925");
    b[76..78].copy_from_slice(b"01");
    b
}

/// The simulated bimanual rig: two buses (left, right), each with a follower on base IDs and a
/// leader on IDs offset by 0x10, all on one manual clock. The host side of each bus is handed
/// out once by [`SimBimanual::take_host_ports`].
pub struct SimBimanual {
    /// The shared clock.
    pub clock: crate::clock::ManualClock,
    /// `[side][0 = follower, 1 = leader]`.
    pub arms: [[SimArm; 2]; 2],
    host: [Option<BusPort>; 2],
}

impl SimBimanual {
    /// Four arms with the given firmware; the leaders start 0.05 rad away from the followers on
    /// joint 1, as two physical arms never start exactly aligned.
    pub fn new(firmware: FirmwareVersion) -> Self {
        Self::with(firmware, |_, _, _| {})
    }

    /// As [`SimBimanual::new`], with `tweak(side, is_leader, config)` applied to each arm's
    /// configuration first.
    pub fn with(
        firmware: FirmwareVersion,
        mut tweak: impl FnMut(usize, bool, &mut SimArmConfig),
    ) -> Self {
        let clock = crate::clock::ManualClock::new();
        let mk = |side: usize, tweak: &mut dyn FnMut(usize, bool, &mut SimArmConfig)| {
            let name = ["left", "right"][side];
            let bus = crate::transport::bus::VirtualBus::new(Arc::new(clock.clone()));
            let mut f = SimArmConfig::follower(&format!("{name}/follower"), firmware);
            let mut l = SimArmConfig::rig_leader(&format!("{name}/leader"), firmware);
            l.initial_joints[0] += 0.05;
            tweak(side, false, &mut f);
            tweak(side, true, &mut l);
            let arms = [
                SimArm::new(f, bus.port("follower")),
                SimArm::new(l, bus.port("leader")),
            ];
            (arms, bus.port("host"))
        };
        let (left, lh) = mk(0, &mut tweak);
        let (right, rh) = mk(1, &mut tweak);
        SimBimanual {
            clock,
            arms: [left, right],
            host: [Some(lh), Some(rh)],
        }
    }

    /// The host's ports on the left and right buses (once; later calls return `None`).
    pub fn take_host_ports(&mut self) -> Option<(BusPort, BusPort)> {
        Some((self.host[0].take()?, self.host[1].take()?))
    }

    /// Advance the clock by `dt` and step every arm.
    pub fn step(&mut self, dt: Duration) {
        self.clock.advance(dt);
        let now = self.clock.now();
        for side in &mut self.arms {
            for arm in side {
                arm.step(now);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;
    use crate::transport::bus::VirtualBus;

    fn rig() -> (ManualClock, VirtualBus, SimArm, BusPort) {
        let clock = ManualClock::new();
        let bus = VirtualBus::new(Arc::new(clock.clone()));
        let arm = SimArm::new(
            SimArmConfig::follower("f", FirmwareVersion::new(1, 8, 6)),
            bus.port("arm"),
        );
        let host = bus.port("host");
        (clock, bus, arm, host)
    }

    #[test]
    fn streams_about_3040_frames_per_second() {
        let (clock, _bus, mut arm, mut host) = rig();
        for _ in 0..1000 {
            clock.advance(Duration::from_millis(1));
            arm.step(clock.now());
        }
        let mut n = 0;
        while host.try_recv().unwrap().is_some() {
            n += 1;
        }
        // 14 ids x 200 Hz + 6 ids x 40 Hz over one second (plus the frames at t = 0).
        assert!((3040..=3040 + 20).contains(&n), "{n} frames in 1 s");
    }

    #[test]
    fn answers_the_firmware_query_with_a_blob_piper_sdk_would_parse() {
        let (clock, _bus, mut arm, mut host) = rig();
        host.send(&encode(&Message::FirmwareQuery, Bank::Base, MitFormat::Legacy).unwrap())
            .unwrap();
        arm.step(clock.now());
        let mut blob = Vec::new();
        while let Some(f) = host.try_recv().unwrap() {
            if f.frame.id() == 0x4AF {
                blob.extend_from_slice(f.frame.data());
            }
        }
        assert_eq!(blob.len(), 88);
        assert_eq!(
            FirmwareVersion::from_reply(&blob).unwrap(),
            FirmwareVersion::new(1, 8, 6)
        );
    }
}
