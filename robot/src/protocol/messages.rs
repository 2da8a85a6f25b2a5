//! The PiPER messages, one struct per CAN frame, in physical units.
//!
//! Angles are radians, lengths metres, torques N·m, velocities rad/s or m/s. The wire's integer
//! units (0.001°, 0.001 mm, 0.1°, ...) exist only inside [`super::encode`] and
//! [`super::decode`]. Fields the protocol encodes as "0x7FFF = leave unchanged" are `Option`s.

use super::enums::*;
use serde::{Deserialize, Serialize};

/// Which pair of joints a three-frame joint message carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointPair {
    /// Joints 1 and 2 (0x155 / 0x2A5).
    J1J2,
    /// Joints 3 and 4 (0x156 / 0x2A6).
    J3J4,
    /// Joints 5 and 6 (0x157 / 0x2A7).
    J5J6,
}

impl JointPair {
    /// The three pairs in wire order.
    pub const ALL: [JointPair; 3] = [JointPair::J1J2, JointPair::J3J4, JointPair::J5J6];

    /// Zero-based index (0, 1, 2) of the pair; its joints are `2i` and `2i+1` (zero-based).
    pub fn index(self) -> usize {
        match self {
            JointPair::J1J2 => 0,
            JointPair::J3J4 => 1,
            JointPair::J5J6 => 2,
        }
    }

    /// The pair for a zero-based index 0..3.
    pub fn from_index(i: usize) -> Option<Self> {
        JointPair::ALL.get(i).copied()
    }
}

/// 0x150: e-stop / resume, offline trajectory and drag-teach control.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotionCtrl1 {
    /// B0: quick e-stop (damped sink) or resume.
    pub emergency_stop: EStopCmd,
    /// B1: offline trajectory control.
    pub track_ctrl: TrackCtrl,
    /// B2: drag-teach control.
    pub drag_teach: TeachCtrl,
    /// B3: trajectory point index (piper_sdk always sends 0).
    #[serde(default)]
    pub trajectory_index: u8,
    /// B4..B5: trajectory package name index (piper_sdk always sends 0).
    #[serde(default)]
    pub name_index: u16,
    /// B6..B7: crc16 field (algorithm undocumented; piper_sdk always sends 0).
    #[serde(default)]
    pub crc16: u16,
}

impl MotionCtrl1 {
    /// Only B0 set, as piper_sdk's `EmergencyStop(x)` sends it.
    pub fn estop(cmd: EStopCmd) -> Self {
        MotionCtrl1 {
            emergency_stop: cmd,
            track_ctrl: TrackCtrl::Off,
            drag_teach: TeachCtrl::Off,
            trajectory_index: 0,
            name_index: 0,
            crc16: 0,
        }
    }
}

/// 0x151: control mode, move mode, speed, MIT flag, dwell time, installation position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModeCtrl {
    /// B0: control source.
    pub ctrl_mode: CtrlMode,
    /// B1: move mode.
    pub move_mode: MoveMode,
    /// B2: speed, percent of maximum (0..=100).
    pub speed_percent: u8,
    /// B3: position-velocity or MIT loop.
    pub mit_mode: MitFlag,
    /// B4: offline-trajectory dwell per point, s (255 = end trajectory).
    #[serde(default)]
    pub residence_time_s: u8,
    /// B5: installation position.
    #[serde(default = "install_no_change")]
    pub installation: InstallPos,
}

fn install_no_change() -> InstallPos {
    InstallPos::NoChange
}

impl ModeCtrl {
    /// CAN control in the given move mode, speed and loop, as piper_sdk's `ModeCtrl` sends it.
    pub fn can(move_mode: MoveMode, speed_percent: u8, mit_mode: MitFlag) -> Self {
        ModeCtrl {
            ctrl_mode: CtrlMode::Can,
            move_mode,
            speed_percent,
            mit_mode,
            residence_time_s: 0,
            installation: InstallPos::NoChange,
        }
    }
}

/// 0x152 (target) / 0x2A2 (feedback): flange X and Y, m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EndPoseXy {
    /// X, m (wire: int32, 0.001 mm).
    pub x_m: f64,
    /// Y, m.
    pub y_m: f64,
}

/// 0x153 / 0x2A3: flange Z (m) and roll RX (rad).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EndPoseZRx {
    /// Z, m.
    pub z_m: f64,
    /// RX, rad (wire: int32, 0.001°).
    pub rx_rad: f64,
}

/// 0x154 / 0x2A4: flange pitch RY and yaw RZ, rad (extrinsic XYZ Euler angles).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EndPoseRyRz {
    /// RY, rad.
    pub ry_rad: f64,
    /// RZ, rad.
    pub rz_rad: f64,
}

/// 0x155..0x157 (target, also what a leader arm emits) / 0x2A5..0x2A7 (feedback): two joint
/// angles, rad.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointPairAngles {
    /// Which two joints.
    pub pair: JointPair,
    /// The lower-numbered joint, rad (wire: int32, 0.001°).
    pub first_rad: f64,
    /// The higher-numbered joint, rad.
    pub second_rad: f64,
}

/// 0x158: which MOVE_C point the preceding end pose was.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MoveCIndex {
    /// B0.
    pub point: MoveCPoint,
}

/// 0x159: gripper target (also what a leader arm emits).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GripperCtrl {
    /// Opening width, m (wire: int32, 0.001 mm; may be negative).
    pub width_m: f64,
    /// Effort, N·m as piper_sdk labels it (wire: u16, 0.001 units, 0..=5000).
    pub effort_nm: f64,
    /// B6: enable / disable / clear error.
    pub code: GripperCode,
    /// B7: 0xAE sets the current position as gripper zero.
    #[serde(default = "ae_no")]
    pub set_zero: AeFlag,
}

fn ae_no() -> AeFlag {
    AeFlag::No
}

/// 0x15A..0x15F: one joint's MIT command, `T = kp (p - θ) + kd (v - θ̇) + t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MitCtrl {
    /// Joint 1..=6 (the ID is 0x159 + joint).
    pub joint: u8,
    /// Position reference, rad, clamped to [-12.5, 12.5].
    pub pos_rad: f64,
    /// Velocity reference, rad/s, clamped to [-45, 45].
    pub vel_rad_s: f64,
    /// Stiffness, clamped to [0, 500].
    pub kp: f64,
    /// Damping, clamped to [-5, 5].
    pub kd: f64,
    /// Feed-forward torque field, N·m, clamped to [-8, 8] (legacy) or [-16, 16] (>= S-V1.8-8).
    pub torque_nm: f64,
}

/// 0x191: leader-arm "move to home" request (firmware >= V1.7-4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LeaderHomeMode {
    /// `01 00 00`: restore leader/follower (drag) mode.
    RestoreDrag,
    /// `01 01 01`: the leader moves to home.
    LeaderToHome,
    /// `01 00 01`: leader and follower move to home together.
    BothToHome,
}

/// 0x191 message.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LeaderHome {
    /// Which of the three documented requests.
    pub mode: LeaderHomeMode,
}

/// 0x470: leader/follower role and ID offsets. Neither this frame nor its receiver is offset:
/// every arm on the bus obeys it, so configure one arm at a time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinkageConfig {
    /// B0: teaching-input (leader) or motion-output (follower) arm.
    pub role: LinkageRole,
    /// B1: feedback 0x2A1..0x2A8 moved to 0x2B1.. / 0x2C1...
    pub feedback_offset: IdOffset,
    /// B2: this arm listens to control 0x150..0x15F at 0x160.. / 0x170...
    pub ctrl_offset: IdOffset,
    /// B3: a leader sends its control frames to 0x160.. / 0x170...
    pub linkage_offset: IdOffset,
}

/// 0x471: enable or disable motor(s). Disabling cuts power: the arm drops.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotorEnable {
    /// 1..=6 one joint, 7 all (what every AgileX SDK sends), 0xFF also accepted by piper_sdk.
    pub motor: u8,
    /// B1.
    pub enable: EnableFlag,
}

/// 0x472: ask for joint limits and max speed (reply 0x473) or max acceleration (reply 0x47C).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QueryJointLimits {
    /// 1..=6 (7 accepted by piper_sdk's validator).
    pub motor: u8,
    /// B1.
    pub what: LimitQuery,
}

/// 0x474 (set) and 0x473 (reply): joint angle limits and max speed. `None` is the wire's
/// 0x7FFF "leave unchanged".
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointLimits {
    /// Joint 1..=6.
    pub motor: u8,
    /// Upper angle limit, rad (wire: int16, 0.1°).
    pub max_angle_rad: Option<f64>,
    /// Lower angle limit, rad (wire: int16, 0.1°).
    pub min_angle_rad: Option<f64>,
    /// Max joint speed, rad/s (wire: u16, 0.001 rad/s per piper_sdk; 0..=3 rad/s for a set).
    pub max_speed_rad_s: Option<f64>,
}

/// 0x475: set joint zero, max acceleration, clear joint error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointConfig {
    /// 1..=6 one joint, 7 all.
    pub motor: u8,
    /// B1: store the current position as zero.
    pub set_zero: AeFlag,
    /// B2: apply B3..B4.
    pub apply_max_acc: AeFlag,
    /// B3..B4: max acceleration, rad/s² (wire: u16, 0.01 rad/s²; `None` = 0x7FFF). piper_sdk
    /// always writes this field, 5.0 (raw 500) by default, even when it is not applied.
    pub max_acc_rad_s2: Option<f64>,
    /// B5: clear the joint's error.
    pub clear_error: AeFlag,
}

/// 0x477: parameter query and settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ParamRequest {
    /// B0: block to read back.
    pub query: ParamQuery,
    /// B1: block to reset.
    pub reset: ParamReset,
    /// B2: periodic 0x481..0x486 frames on/off.
    pub feedback_48x: Feedback48x,
    /// B3: apply B4.
    pub apply_end_load: AeFlag,
    /// B4: end load (piper_sdk's default, sent with every query, is `invalid`).
    pub end_load: EndLoad,
}

/// 0x479 (set) and 0x478 (reply): end-effector velocity and acceleration limits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EndLimits {
    /// Max linear velocity, m/s (wire: u16, 0.001 m/s; `None` = 0x7FFF).
    pub linear_vel_m_s: Option<f64>,
    /// Max angular velocity, rad/s (0.001 rad/s).
    pub angular_vel_rad_s: Option<f64>,
    /// Max linear acceleration, m/s² (0.001 m/s²).
    pub linear_acc_m_s2: Option<f64>,
    /// Max angular acceleration, rad/s² (0.001 rad/s²).
    pub angular_acc_rad_s2: Option<f64>,
}

/// 0x47A (set) and 0x47B (reply): collision-protection level per joint, 0 (off) ..= 8.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CollisionLevels {
    /// J1..J6.
    pub levels: [u8; 6],
}

/// 0x47D (set) and 0x47E (reply): gripper / teach-pendant parameters (firmware >= V1.5-2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GripperParams {
    /// B0: leader gripper stroke scaling, percent (100..=200).
    pub teaching_range_percent: u8,
    /// B1: gripper stroke, mm (0 invalid, 70 or 100).
    pub max_range_mm: u8,
    /// B2: teach-pendant gripper friction 1..=10 (firmware >= V1.5-8).
    pub teaching_friction: u8,
}

/// 0x2A1: arm status.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArmStatus {
    /// B0: control source.
    pub ctrl_mode: CtrlMode,
    /// B1: status / error.
    pub status: ArmStatusCode,
    /// B2: move mode in force.
    pub move_mode: MoveMode,
    /// B3: teach state.
    pub teach: TeachCtrl,
    /// B4: target reached or not.
    pub motion: MotionStatus,
    /// B5: current offline-trajectory point.
    pub trajectory_point: u8,
    /// B6..B7: bits 8..13 joint n over its angle limit, bits 0..5 joint n communication error.
    pub err_code: u16,
}

impl ArmStatus {
    /// Whether joint `n` (1..=6) reports exceeding its angle limit.
    pub fn angle_limit_exceeded(&self, n: u8) -> bool {
        (1..=6).contains(&n) && self.err_code & (1 << (8 + n - 1)) != 0
    }

    /// Whether joint `n` (1..=6) reports a communication error.
    pub fn comm_error(&self, n: u8) -> bool {
        (1..=6).contains(&n) && self.err_code & (1 << (n - 1)) != 0
    }
}

/// 0x2A8: gripper feedback.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GripperFeedback {
    /// Opening width, m (wire: int32, 0.001 mm).
    pub width_m: f64,
    /// Effort, N·m (wire: int16, 0.001 units; small negatives are normal at rest).
    pub effort_nm: f64,
    /// B6 status bits (see [`GripperFeedback::enabled`] and friends).
    pub status: u8,
    /// B7: reserved in piper_sdk; pyAgxArm reads 0x01 as "B0..B3 is an angle".
    #[serde(default)]
    pub mode: u8,
}

impl GripperFeedback {
    /// Bit 6: driver enabled.
    pub fn enabled(&self) -> bool {
        self.status & 0x40 != 0
    }
    /// Bit 7: homed (zeroed).
    pub fn homed(&self) -> bool {
        self.status & 0x80 != 0
    }
    /// Bits 0..5: any of low voltage, over-temperature, over-current, sensor or driver error.
    pub fn has_error(&self) -> bool {
        self.status & 0x3F != 0
    }
}

/// 0x251..0x256: joint driver high-speed feedback.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriverHighSpeed {
    /// Motor 1..=6 (ID - 0x250).
    pub motor: u8,
    /// Speed, rad/s (wire: int16, 0.001 rad/s).
    pub speed_rad_s: f64,
    /// Phase current, A (wire: int16, 0.001 A; signed as piper_sdk decodes it).
    pub current_a: f64,
    /// Position, rad (wire: int32, 0.001 rad).
    pub position_rad: f64,
}

/// piper_sdk's current-to-effort factors for motors 1..3 and 4..6 (0.001 N·m per 0.001 A).
pub const EFFORT_PER_AMP: [f64; 6] = [1.18125, 1.18125, 1.18125, 0.95844, 0.95844, 0.95844];

impl DriverHighSpeed {
    /// piper_sdk's derived "effort", N·m: current times 1.18125 (J1..3) or 0.95844 (J4..6).
    /// Firmware up to S-V1.8-2 needs a further x4 on J1..3
    /// ([`super::FirmwareVersion::feedback_torque_factor`]).
    pub fn effort_nm(&self) -> f64 {
        let k = EFFORT_PER_AMP[usize::from(self.motor.clamp(1, 6) - 1)];
        self.current_a * k
    }
}

/// 0x261..0x266: joint driver low-speed feedback.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriverLowSpeed {
    /// Motor 1..=6 (ID - 0x260).
    pub motor: u8,
    /// Driver supply voltage, V (wire: u16, 0.1 V).
    pub voltage_v: f64,
    /// Driver temperature, °C (int16).
    pub driver_temp_c: i16,
    /// Motor temperature, °C (int8).
    pub motor_temp_c: i8,
    /// B5 status bits (see [`DriverLowSpeed::enabled`]).
    pub status: u8,
    /// Bus current, A (wire: u16, 0.001 A; always 0 on motors without the sensor).
    pub bus_current_a: f64,
}

impl DriverLowSpeed {
    /// Bit 6: driver enabled.
    pub fn enabled(&self) -> bool {
        self.status & 0x40 != 0
    }
    /// Bit 4: collision protection triggered.
    pub fn collision(&self) -> bool {
        self.status & 0x10 != 0
    }
    /// Bit 7: stall protection triggered.
    pub fn stalled(&self) -> bool {
        self.status & 0x80 != 0
    }
    /// Bits 0..3 and 5: low voltage, over-temperature, over-current, driver error.
    pub fn has_error(&self) -> bool {
        self.status & 0x2F != 0
    }
}

/// 0x47C: max acceleration reply.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MaxAccReply {
    /// Joint 1..=6.
    pub motor: u8,
    /// Max acceleration, rad/s² (wire: u16, read as 0.01 rad/s² like 0x475).
    pub max_acc_rad_s2: f64,
}

/// 0x476: acknowledgement of a set command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SetAck {
    /// B0: low byte of the acknowledged ID (0x71, 0x74, 0x75, ...), or 0x50 for a trajectory point.
    pub instruction_index: u8,
    /// B1: 1 when a joint zero was stored.
    pub zero_ok: u8,
    /// B2: trajectory point index for 0x50 acknowledgements.
    #[serde(default)]
    pub trajectory_index: u8,
}

/// 0x481..0x486: periodic end velocity / acceleration frames (enabled with 0x477 B2 = 0x01).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EndVelAcc {
    /// Joint 1..=6 (ID - 0x480).
    pub joint: u8,
    /// m/s (u16, 0.001).
    pub linear_vel_m_s: f64,
    /// rad/s (u16, 0.001).
    pub angular_vel_rad_s: f64,
    /// m/s² (u16, 0.001).
    pub linear_acc_m_s2: f64,
    /// rad/s² (u16, 0.001).
    pub angular_acc_rad_s2: f64,
}

/// 0x4AF from the arm: one 8-byte chunk of the firmware information blob.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FirmwareChunk {
    /// The chunk's bytes.
    pub bytes: [u8; 8],
}
