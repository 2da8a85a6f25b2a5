//! The AgileX PiPER CAN protocol as typed messages (piper_protocol.md, piper_sdk 0.6.2).
//!
//! [`Message`] has one variant per frame kind; [`encode`] and [`decode`] translate between a
//! message (physical units) and a [`CanFrame`] (the wire's integers, big-endian, standard 11-bit
//! ID, DLC 8, zero padding). Rules that differ from piper_sdk, on purpose:
//!
//! * decoding checks the frame: a 29-bit ID, an RTR frame, a DLC other than 8, an unknown ID or
//!   a bad MIT checksum are errors, where piper_sdk accepts them;
//! * unknown enumeration bytes are kept (`Unknown(raw)`), not mapped to a lossy `UNKNOWN`;
//! * encoding never wraps: MIT fields are clamped into the quantiser's range (the range *is* the
//!   field), every other out-of-range value, unknown enumeration byte or non-finite number is
//!   refused with an [`EncodeError`] naming the field.
//!
//! ```
//! use robot::protocol::{decode, encode, Bank, Message, MitFormat, JointPair, JointPairAngles};
//! let msg = Message::JointTargets(JointPairAngles {
//!     pair: JointPair::J1J2,
//!     first_rad: 10.0_f64.to_radians(),
//!     second_rad: 20.0_f64.to_radians(),
//! });
//! let frame = encode(&msg, Bank::Base, MitFormat::Legacy).unwrap();
//! assert_eq!(frame.id(), 0x155);
//! assert_eq!(frame.data(), &[0x00, 0x00, 0x27, 0x10, 0x00, 0x00, 0x4E, 0x20]);
//! let back = decode(&frame, MitFormat::Legacy).unwrap();
//! assert_eq!(back.message, msg);
//! ```

pub mod enums;
pub mod firmware;
pub mod messages;
pub mod mit;

pub use enums::*;
pub use firmware::{FirmwareError, FirmwareVersion};
pub use messages::*;
pub use mit::MitFormat;

use crate::frame::CanFrame;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Every frame kind of the protocol, host -> arm and arm -> host.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Message {
    // ---- host -> arm (0x150..0x15F may be offset to 0x16x / 0x17x) ----
    /// 0x150.
    MotionCtrl1(MotionCtrl1),
    /// 0x151 (also emitted by a leader arm).
    ModeCtrl(ModeCtrl),
    /// 0x152.
    EndPoseTargetXy(EndPoseXy),
    /// 0x153.
    EndPoseTargetZRx(EndPoseZRx),
    /// 0x154.
    EndPoseTargetRyRz(EndPoseRyRz),
    /// 0x155..0x157 (also emitted by a leader arm).
    JointTargets(JointPairAngles),
    /// 0x158.
    MoveCIndex(MoveCIndex),
    /// 0x159 (also emitted by a leader arm).
    GripperCtrl(GripperCtrl),
    /// 0x15A..0x15F.
    MitCtrl(MitCtrl),
    // ---- host -> arm, never offset ----
    /// 0x191.
    LeaderHome(LeaderHome),
    /// 0x470.
    LinkageConfig(LinkageConfig),
    /// 0x471.
    MotorEnable(MotorEnable),
    /// 0x472.
    QueryJointLimits(QueryJointLimits),
    /// 0x474.
    SetJointLimits(JointLimits),
    /// 0x475.
    JointConfig(JointConfig),
    /// 0x477.
    ParamRequest(ParamRequest),
    /// 0x479.
    SetEndLimits(EndLimits),
    /// 0x47A.
    SetCollisionLevels(CollisionLevels),
    /// 0x47D.
    SetGripperParams(GripperParams),
    /// 0x4AF `01 00 00 00 00 00 00 00`.
    FirmwareQuery,
    // ---- arm -> host (0x2A1..0x2A8 may be offset to 0x2Bx / 0x2Cx) ----
    /// 0x2A1.
    ArmStatus(ArmStatus),
    /// 0x2A2.
    EndPoseXy(EndPoseXy),
    /// 0x2A3.
    EndPoseZRx(EndPoseZRx),
    /// 0x2A4.
    EndPoseRyRz(EndPoseRyRz),
    /// 0x2A5..0x2A7.
    JointFeedback(JointPairAngles),
    /// 0x2A8.
    GripperFeedback(GripperFeedback),
    // ---- arm -> host, never offset ----
    /// 0x251..0x256.
    DriverHighSpeed(DriverHighSpeed),
    /// 0x261..0x266.
    DriverLowSpeed(DriverLowSpeed),
    /// 0x473.
    JointLimitsReply(JointLimits),
    /// 0x476.
    SetAck(SetAck),
    /// 0x478.
    EndLimitsReply(EndLimits),
    /// 0x47B.
    CollisionLevelsReply(CollisionLevels),
    /// 0x47C.
    MaxAccReply(MaxAccReply),
    /// 0x47E.
    GripperParamsReply(GripperParams),
    /// 0x481..0x486.
    EndVelAcc(EndVelAcc),
    /// 0x4AF from the arm.
    FirmwareChunk(FirmwareChunk),
}

/// Which ID block a message uses: the base IDs, or the block shifted by 0x10 or 0x20 through
/// 0x470's offsets. Only control frames 0x150..0x15F and feedback 0x2A1..0x2A8 shift.
///
/// piper_sdk 0.6.2 decodes no offset ID. That the MIT frames 0x15A..0x15F shift with the rest of
/// the control block is this crate's reading of "control 0x15x -> 0x16x" and is unverified on
/// hardware.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Bank {
    /// No offset.
    #[default]
    Base,
    /// +0x10.
    X10,
    /// +0x20.
    X20,
}

impl Bank {
    /// The ID shift.
    pub fn offset(self) -> u16 {
        match self {
            Bank::Base => 0,
            Bank::X10 => 0x10,
            Bank::X20 => 0x20,
        }
    }

    /// The bank 0x470 selects with this offset byte.
    pub fn from_offset(o: IdOffset) -> Option<Bank> {
        match o {
            IdOffset::None => Some(Bank::Base),
            IdOffset::X10 => Some(Bank::X10),
            IdOffset::X20 => Some(Bank::X20),
            IdOffset::Unknown(_) => None,
        }
    }
}

/// A decoded frame: the message and the ID bank it came on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decoded {
    /// The ID bank (base unless 0x470 offsets are in use).
    pub bank: Bank,
    /// The message.
    #[serde(flatten)]
    pub message: Message,
}

/// Why a frame is not a valid PiPER message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// PiPER uses 11-bit standard IDs only.
    #[error("id 0x{id:X} is a 29-bit extended id; PiPER uses 11-bit standard ids only")]
    ExtendedId {
        /// The identifier.
        id: u32,
    },
    /// PiPER sends no remote frames.
    #[error("id 0x{id:03X} is a remote (RTR) frame; PiPER sends data frames only")]
    Remote {
        /// The identifier.
        id: u32,
    },
    /// Every PiPER frame has 8 data bytes.
    #[error("id 0x{id:03X} has {found} data bytes; PiPER frames have 8")]
    WrongLength {
        /// The identifier.
        id: u32,
        /// The DLC found.
        found: usize,
    },
    /// An identifier the protocol does not define.
    #[error("id 0x{id:03X} is not a PiPER message")]
    UnknownId {
        /// The identifier.
        id: u32,
    },
    /// An identifier the protocol declares but whose payload is undocumented (0x121 light
    /// control, 0x422 CAN-upgrade silent mode).
    #[error("id 0x{id:03X} ({name}) has no documented payload")]
    Undocumented {
        /// The identifier.
        id: u32,
        /// What the ID is declared as.
        name: &'static str,
    },
    /// The low nibble of B7 of a legacy MIT frame is not the XOR of B0..B6.
    #[error("MIT frame id 0x{id:03X} has checksum 0x{found:X}, expected 0x{expected:X}")]
    BadChecksum {
        /// The identifier.
        id: u32,
        /// The checksum computed from B0..B6.
        expected: u8,
        /// The checksum in the frame.
        found: u8,
    },
    /// A fixed-pattern frame (0x191) whose bytes match none of the documented patterns.
    #[error("id 0x{id:03X} bytes {data:02X?} match no documented pattern")]
    UnknownPattern {
        /// The identifier.
        id: u32,
        /// The payload.
        data: [u8; 8],
    },
}

/// Why a message cannot be put on the wire.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EncodeError {
    /// NaN or infinity.
    #[error("{field} is {value}, not a finite number")]
    NotFinite {
        /// The field.
        field: &'static str,
        /// The value given.
        value: f64,
    },
    /// The value does not fit the field's wire range (or the range the protocol allows).
    #[error("{field} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// The field.
        field: &'static str,
        /// The value given (physical units).
        value: f64,
        /// Smallest allowed value (physical units).
        min: f64,
        /// Largest allowed value (physical units).
        max: f64,
    },
    /// A byte value the field does not allow (an unknown enumeration byte in a command, or one
    /// of the values the protocol lists but forbids sending).
    #[error("{field} = 0x{raw:02X} is not allowed; allowed: {allowed}")]
    NotAllowed {
        /// The field.
        field: &'static str,
        /// The byte given.
        raw: u8,
        /// The allowed values, in words.
        allowed: &'static str,
    },
    /// The message's ID block does not shift.
    #[error("{message} has a fixed id; it cannot be sent in bank {bank:?}")]
    NoOffset {
        /// The message kind.
        message: &'static str,
        /// The bank asked for.
        bank: Bank,
    },
}

// ---------------------------------------------------------------- ID map

/// 0x150: MotionCtrl_1.
pub const ID_MOTION_CTRL_1: u16 = 0x150;
/// 0x151: MotionCtrl_2 / ModeCtrl.
pub const ID_MODE_CTRL: u16 = 0x151;
/// 0x152: end pose target X/Y.
pub const ID_END_POSE_XY: u16 = 0x152;
/// 0x155: joint target J1/J2 (0x156, 0x157 follow).
pub const ID_JOINT_TARGET_12: u16 = 0x155;
/// 0x158: MOVE_C index.
pub const ID_MOVE_C: u16 = 0x158;
/// 0x159: gripper control.
pub const ID_GRIPPER_CTRL: u16 = 0x159;
/// 0x15A: MIT control J1 (J6 = 0x15F).
pub const ID_MIT_J1: u16 = 0x15A;
/// 0x191: leader home request.
pub const ID_LEADER_HOME: u16 = 0x191;
/// 0x2A1: arm status.
pub const ID_ARM_STATUS: u16 = 0x2A1;
/// 0x2A5: joint feedback J1/J2.
pub const ID_JOINT_FEEDBACK_12: u16 = 0x2A5;
/// 0x2A8: gripper feedback.
pub const ID_GRIPPER_FEEDBACK: u16 = 0x2A8;
/// 0x251: high-speed driver feedback, motor 1.
pub const ID_DRIVER_HIGH_1: u16 = 0x251;
/// 0x261: low-speed driver feedback, motor 1.
pub const ID_DRIVER_LOW_1: u16 = 0x261;
/// 0x470: linkage configuration.
pub const ID_LINKAGE_CONFIG: u16 = 0x470;
/// 0x471: motor enable.
pub const ID_MOTOR_ENABLE: u16 = 0x471;
/// 0x472: joint limit query.
pub const ID_QUERY_LIMITS: u16 = 0x472;
/// 0x473: joint limit reply.
pub const ID_LIMITS_REPLY: u16 = 0x473;
/// 0x474: joint limit set.
pub const ID_SET_LIMITS: u16 = 0x474;
/// 0x475: joint config.
pub const ID_JOINT_CONFIG: u16 = 0x475;
/// 0x476: set-command acknowledgement.
pub const ID_SET_ACK: u16 = 0x476;
/// 0x477: parameter query / settings.
pub const ID_PARAM_REQUEST: u16 = 0x477;
/// 0x478: end limits reply.
pub const ID_END_LIMITS_REPLY: u16 = 0x478;
/// 0x479: end limits set.
pub const ID_SET_END_LIMITS: u16 = 0x479;
/// 0x47A: collision level set.
pub const ID_SET_COLLISION: u16 = 0x47A;
/// 0x47B: collision level reply.
pub const ID_COLLISION_REPLY: u16 = 0x47B;
/// 0x47C: max acceleration reply.
pub const ID_MAX_ACC_REPLY: u16 = 0x47C;
/// 0x47D: gripper params set.
pub const ID_SET_GRIPPER_PARAMS: u16 = 0x47D;
/// 0x47E: gripper params reply.
pub const ID_GRIPPER_PARAMS_REPLY: u16 = 0x47E;
/// 0x481: end vel/acc, joint 1.
pub const ID_END_VEL_ACC_1: u16 = 0x481;
/// 0x4AF: firmware request and reply.
pub const ID_FIRMWARE: u16 = 0x4AF;
/// The request payload on 0x4AF.
pub const FIRMWARE_REQUEST: [u8; 8] = [0x01, 0, 0, 0, 0, 0, 0, 0];
/// The "leave unchanged" sentinel of 16-bit fields.
pub const UNCHANGED: u16 = 0x7FFF;

// ---------------------------------------------------------------- unit helpers

const MDEG_PER_RAD: f64 = 180_000.0 / PI;
const DECIDEG_PER_RAD: f64 = 1800.0 / PI;

fn finite(field: &'static str, v: f64) -> Result<f64, EncodeError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(EncodeError::NotFinite { field, value: v })
    }
}

/// Round `v * scale` into [lo, hi] or refuse; the error reports the range in physical units.
fn scaled(field: &'static str, v: f64, scale: f64, lo: i64, hi: i64) -> Result<i64, EncodeError> {
    let v = finite(field, v)?;
    let raw = (v * scale).round();
    if raw < lo as f64 || raw > hi as f64 {
        return Err(EncodeError::OutOfRange {
            field,
            value: v,
            min: lo as f64 / scale,
            max: hi as f64 / scale,
        });
    }
    Ok(raw as i64)
}

fn i32_field(field: &'static str, v: f64, scale: f64) -> Result<[u8; 4], EncodeError> {
    Ok((scaled(field, v, scale, i32::MIN.into(), i32::MAX.into())? as i32).to_be_bytes())
}

fn mdeg(field: &'static str, rad: f64) -> Result<[u8; 4], EncodeError> {
    i32_field(field, rad, MDEG_PER_RAD)
}

fn um(field: &'static str, m: f64) -> Result<[u8; 4], EncodeError> {
    i32_field(field, m, 1e6)
}

/// A u16 field with 0x7FFF meaning "unchanged": `None` -> 0x7FFF, values in [0, max_raw].
fn opt_u16(
    field: &'static str,
    v: Option<f64>,
    scale: f64,
    max_raw: i64,
) -> Result<[u8; 2], EncodeError> {
    match v {
        None => Ok(UNCHANGED.to_be_bytes()),
        Some(v) => Ok((scaled(field, v, scale, 0, max_raw)? as u16).to_be_bytes()),
    }
}

fn opt_decideg(field: &'static str, v: Option<f64>) -> Result<[u8; 2], EncodeError> {
    match v {
        None => Ok(UNCHANGED.to_be_bytes()),
        Some(v) => {
            Ok((scaled(field, v, DECIDEG_PER_RAD, i16::MIN.into(), 0x7FFE)? as i16).to_be_bytes())
        }
    }
}

fn known<E: Copy>(
    field: &'static str,
    v: E,
    raw: u8,
    is_known: bool,
    allowed: &'static str,
) -> Result<u8, EncodeError> {
    let _ = v;
    if is_known {
        Ok(raw)
    } else {
        Err(EncodeError::NotAllowed {
            field,
            raw,
            allowed,
        })
    }
}

macro_rules! cmd_enum {
    ($field:literal, $v:expr, $allowed:literal) => {
        known($field, $v, $v.to_u8(), $v.is_known(), $allowed)?
    };
}

fn allowed_u8(
    field: &'static str,
    raw: u8,
    ok: bool,
    allowed: &'static str,
) -> Result<u8, EncodeError> {
    if ok {
        Ok(raw)
    } else {
        Err(EncodeError::NotAllowed {
            field,
            raw,
            allowed,
        })
    }
}

fn be_i32(b: &[u8]) -> i32 {
    i32::from_be_bytes([b[0], b[1], b[2], b[3]])
}
fn be_i16(b: &[u8]) -> i16 {
    i16::from_be_bytes([b[0], b[1]])
}
fn be_u16(b: &[u8]) -> u16 {
    u16::from_be_bytes([b[0], b[1]])
}
fn opt_from_u16(raw: u16, scale: f64) -> Option<f64> {
    (raw != UNCHANGED).then(|| f64::from(raw) / scale)
}
fn opt_from_decideg(raw: i16) -> Option<f64> {
    (raw as u16 != UNCHANGED).then(|| f64::from(raw) / DECIDEG_PER_RAD)
}
fn rad_from_mdeg(raw: i32) -> f64 {
    f64::from(raw) / MDEG_PER_RAD
}
fn m_from_um(raw: i32) -> f64 {
    f64::from(raw) / 1e6
}

fn pair_of(a: [u8; 4], b: [u8; 4]) -> [u8; 8] {
    [a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]]
}

// Payload layouts that a command and its feedback share (0x152..0x157 and 0x2A2..0x2A7).
impl EndPoseXy {
    fn payload(&self) -> Result<[u8; 8], EncodeError> {
        Ok(pair_of(um("x_m", self.x_m)?, um("y_m", self.y_m)?))
    }
    fn from_payload(b: &[u8; 8]) -> Self {
        Self {
            x_m: m_from_um(be_i32(&b[0..4])),
            y_m: m_from_um(be_i32(&b[4..8])),
        }
    }
}

impl EndPoseZRx {
    fn payload(&self) -> Result<[u8; 8], EncodeError> {
        Ok(pair_of(um("z_m", self.z_m)?, mdeg("rx_rad", self.rx_rad)?))
    }
    fn from_payload(b: &[u8; 8]) -> Self {
        Self {
            z_m: m_from_um(be_i32(&b[0..4])),
            rx_rad: rad_from_mdeg(be_i32(&b[4..8])),
        }
    }
}

impl EndPoseRyRz {
    fn payload(&self) -> Result<[u8; 8], EncodeError> {
        Ok(pair_of(
            mdeg("ry_rad", self.ry_rad)?,
            mdeg("rz_rad", self.rz_rad)?,
        ))
    }
    fn from_payload(b: &[u8; 8]) -> Self {
        Self {
            ry_rad: rad_from_mdeg(be_i32(&b[0..4])),
            rz_rad: rad_from_mdeg(be_i32(&b[4..8])),
        }
    }
}

impl JointPairAngles {
    fn payload(&self) -> Result<[u8; 8], EncodeError> {
        Ok(pair_of(
            mdeg("first_rad", self.first_rad)?,
            mdeg("second_rad", self.second_rad)?,
        ))
    }
    fn from_payload(pair: JointPair, b: &[u8; 8]) -> Self {
        Self {
            pair,
            first_rad: rad_from_mdeg(be_i32(&b[0..4])),
            second_rad: rad_from_mdeg(be_i32(&b[4..8])),
        }
    }
}

fn motor_1_6(field: &'static str, m: u8) -> Result<u8, EncodeError> {
    allowed_u8(field, m, (1..=6).contains(&m), "1..=6")
}

// ---------------------------------------------------------------- encode

/// Encode a message as the frame it is on the wire, in the given ID bank. `mit` selects the MIT
/// frame layout (see [`FirmwareVersion::mit_format`]); other messages ignore it.
pub fn encode(msg: &Message, bank: Bank, mit: MitFormat) -> Result<CanFrame, EncodeError> {
    let (base, data) = encode_base(msg, mit)?;
    let shifts = matches!(base, 0x150..=0x15F | 0x2A1..=0x2A8);
    if bank != Bank::Base && !shifts {
        return Err(EncodeError::NoOffset {
            message: msg.kind(),
            bank,
        });
    }
    Ok(CanFrame::std8(base + bank.offset(), data))
}

fn encode_base(msg: &Message, mit: MitFormat) -> Result<(u16, [u8; 8]), EncodeError> {
    use Message as M;
    Ok(match msg {
        M::MotionCtrl1(m) => {
            let e = cmd_enum!("emergency_stop", m.emergency_stop, "none, stop, resume");
            let t = cmd_enum!("track_ctrl", m.track_ctrl, "0x00..=0x08");
            let g = cmd_enum!("drag_teach", m.drag_teach, "0x00..=0x07");
            let n = m.name_index.to_be_bytes();
            let c = m.crc16.to_be_bytes();
            (
                ID_MOTION_CTRL_1,
                [e, t, g, m.trajectory_index, n[0], n[1], c[0], c[1]],
            )
        }
        M::ModeCtrl(m) => {
            let c = m.ctrl_mode.to_u8();
            allowed_u8(
                "ctrl_mode",
                c,
                matches!(c, 0x00 | 0x01 | 0x03 | 0x04 | 0x07),
                "standby, can, ethernet, wifi, offline_trajectory",
            )?;
            let mv = cmd_enum!("move_mode", m.move_mode, "0x00..=0x06");
            if m.speed_percent > 100 {
                return Err(EncodeError::OutOfRange {
                    field: "speed_percent",
                    value: f64::from(m.speed_percent),
                    min: 0.0,
                    max: 100.0,
                });
            }
            let f = cmd_enum!("mit_mode", m.mit_mode, "0x00, 0xAD, 0xFF");
            let i = cmd_enum!("installation", m.installation, "0x00..=0x03");
            (
                ID_MODE_CTRL,
                [c, mv, m.speed_percent, f, m.residence_time_s, i, 0, 0],
            )
        }
        M::EndPoseTargetXy(p) => (ID_END_POSE_XY, p.payload()?),
        M::EndPoseTargetZRx(p) => (ID_END_POSE_XY + 1, p.payload()?),
        M::EndPoseTargetRyRz(p) => (ID_END_POSE_XY + 2, p.payload()?),
        M::JointTargets(j) => (ID_JOINT_TARGET_12 + j.pair.index() as u16, j.payload()?),
        M::MoveCIndex(m) => (
            ID_MOVE_C,
            [
                cmd_enum!("point", m.point, "0x00..=0x03"),
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            ],
        ),
        M::GripperCtrl(g) => {
            let w = um("width_m", g.width_m)?;
            let e = (scaled("effort_nm", g.effort_nm, 1000.0, 0, 5000)? as u16).to_be_bytes();
            let c = cmd_enum!("code", g.code, "0x00..=0x03");
            let z = cmd_enum!("set_zero", g.set_zero, "0x00, 0xAE");
            (ID_GRIPPER_CTRL, [w[0], w[1], w[2], w[3], e[0], e[1], c, z])
        }
        M::MitCtrl(c) => {
            motor_1_6("joint", c.joint)?;
            let raw = mit::MitRaw {
                p: mit::POS.encode(finite("pos_rad", c.pos_rad)?),
                v: mit::VEL.encode(finite("vel_rad_s", c.vel_rad_s)?),
                kp: mit::KP.encode(finite("kp", c.kp)?),
                kd: mit::KD.encode(finite("kd", c.kd)?),
                t: mit.torque().encode(finite("torque_nm", c.torque_nm)?),
            };
            (ID_MIT_J1 + u16::from(c.joint - 1), mit::pack(raw, mit))
        }
        M::LeaderHome(h) => {
            let b = match h.mode {
                LeaderHomeMode::RestoreDrag => [0x01, 0x00, 0x00],
                LeaderHomeMode::LeaderToHome => [0x01, 0x01, 0x01],
                LeaderHomeMode::BothToHome => [0x01, 0x00, 0x01],
            };
            (ID_LEADER_HOME, [b[0], b[1], b[2], 0, 0, 0, 0, 0])
        }
        M::LinkageConfig(l) => (
            ID_LINKAGE_CONFIG,
            [
                cmd_enum!("role", l.role, "0x00, 0xFA, 0xFC"),
                cmd_enum!("feedback_offset", l.feedback_offset, "0x00, 0x10, 0x20"),
                cmd_enum!("ctrl_offset", l.ctrl_offset, "0x00, 0x10, 0x20"),
                cmd_enum!("linkage_offset", l.linkage_offset, "0x00, 0x10, 0x20"),
                0,
                0,
                0,
                0,
            ],
        ),
        M::MotorEnable(e) => {
            let m = allowed_u8(
                "motor",
                e.motor,
                matches!(e.motor, 1..=7 | 0xFF),
                "1..=6, 7 (all), 0xFF",
            )?;
            (
                ID_MOTOR_ENABLE,
                [
                    m,
                    cmd_enum!("enable", e.enable, "0x01, 0x02"),
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                ],
            )
        }
        M::QueryJointLimits(q) => {
            let m = allowed_u8("motor", q.motor, (1..=7).contains(&q.motor), "1..=7")?;
            (
                ID_QUERY_LIMITS,
                [m, cmd_enum!("what", q.what, "0x01, 0x02"), 0, 0, 0, 0, 0, 0],
            )
        }
        M::SetJointLimits(l) => {
            let m = motor_1_6("motor", l.motor)?;
            let hi = opt_decideg("max_angle_rad", l.max_angle_rad)?;
            let lo = opt_decideg("min_angle_rad", l.min_angle_rad)?;
            let s = opt_u16("max_speed_rad_s", l.max_speed_rad_s, 1000.0, 3000)?;
            (
                ID_SET_LIMITS,
                [m, hi[0], hi[1], lo[0], lo[1], s[0], s[1], 0],
            )
        }
        M::JointConfig(c) => {
            let m = allowed_u8("motor", c.motor, (1..=7).contains(&c.motor), "1..=7")?;
            let a = opt_u16("max_acc_rad_s2", c.max_acc_rad_s2, 100.0, 0x7FFE)?;
            (
                ID_JOINT_CONFIG,
                [
                    m,
                    cmd_enum!("set_zero", c.set_zero, "0x00, 0xAE"),
                    cmd_enum!("apply_max_acc", c.apply_max_acc, "0x00, 0xAE"),
                    a[0],
                    a[1],
                    cmd_enum!("clear_error", c.clear_error, "0x00, 0xAE"),
                    0,
                    0,
                ],
            )
        }
        M::ParamRequest(p) => (
            ID_PARAM_REQUEST,
            [
                cmd_enum!("query", p.query, "0x00..=0x04"),
                cmd_enum!("reset", p.reset, "0x00..=0x02"),
                cmd_enum!("feedback_48x", p.feedback_48x, "0x00..=0x02"),
                cmd_enum!("apply_end_load", p.apply_end_load, "0x00, 0xAE"),
                cmd_enum!("end_load", p.end_load, "0x00..=0x03"),
                0,
                0,
                0,
            ],
        ),
        M::SetEndLimits(l) => (ID_SET_END_LIMITS, end_limits_bytes(l)?),
        M::SetCollisionLevels(c) => {
            let mut b = [0u8; 8];
            for (i, &l) in c.levels.iter().enumerate() {
                if l > 8 {
                    return Err(EncodeError::OutOfRange {
                        field: "levels",
                        value: f64::from(l),
                        min: 0.0,
                        max: 8.0,
                    });
                }
                b[i] = l;
            }
            (ID_SET_COLLISION, b)
        }
        M::SetGripperParams(g) => {
            allowed_u8(
                "teaching_range_percent",
                g.teaching_range_percent,
                (100..=200).contains(&g.teaching_range_percent),
                "100..=200",
            )?;
            allowed_u8(
                "max_range_mm",
                g.max_range_mm,
                matches!(g.max_range_mm, 0 | 70 | 100),
                "0, 70, 100",
            )?;
            allowed_u8(
                "teaching_friction",
                g.teaching_friction,
                (1..=10).contains(&g.teaching_friction),
                "1..=10",
            )?;
            (
                ID_SET_GRIPPER_PARAMS,
                [
                    g.teaching_range_percent,
                    g.max_range_mm,
                    g.teaching_friction,
                    0,
                    0,
                    0,
                    0,
                    0,
                ],
            )
        }
        M::FirmwareQuery => (ID_FIRMWARE, FIRMWARE_REQUEST),
        // Feedback: the simulator and log re-encoding use these; every field is data, so the
        // only refusals are values that do not fit.
        M::ArmStatus(s) => {
            let e = s.err_code.to_be_bytes();
            (
                ID_ARM_STATUS,
                [
                    s.ctrl_mode.to_u8(),
                    s.status.to_u8(),
                    s.move_mode.to_u8(),
                    s.teach.to_u8(),
                    s.motion.to_u8(),
                    s.trajectory_point,
                    e[0],
                    e[1],
                ],
            )
        }
        M::EndPoseXy(p) => (0x2A2, p.payload()?),
        M::EndPoseZRx(p) => (0x2A3, p.payload()?),
        M::EndPoseRyRz(p) => (0x2A4, p.payload()?),
        M::JointFeedback(j) => (ID_JOINT_FEEDBACK_12 + j.pair.index() as u16, j.payload()?),
        M::GripperFeedback(g) => {
            let w = um("width_m", g.width_m)?;
            let e = (scaled(
                "effort_nm",
                g.effort_nm,
                1000.0,
                i16::MIN.into(),
                i16::MAX.into(),
            )? as i16)
                .to_be_bytes();
            (
                ID_GRIPPER_FEEDBACK,
                [w[0], w[1], w[2], w[3], e[0], e[1], g.status, g.mode],
            )
        }
        M::DriverHighSpeed(d) => {
            let m = motor_1_6("motor", d.motor)?;
            let s = (scaled(
                "speed_rad_s",
                d.speed_rad_s,
                1000.0,
                i16::MIN.into(),
                i16::MAX.into(),
            )? as i16)
                .to_be_bytes();
            let c = (scaled(
                "current_a",
                d.current_a,
                1000.0,
                i16::MIN.into(),
                i16::MAX.into(),
            )? as i16)
                .to_be_bytes();
            let p = i32_field("position_rad", d.position_rad, 1000.0)?;
            (
                ID_DRIVER_HIGH_1 + u16::from(m - 1),
                [s[0], s[1], c[0], c[1], p[0], p[1], p[2], p[3]],
            )
        }
        M::DriverLowSpeed(d) => {
            let m = motor_1_6("motor", d.motor)?;
            let v =
                (scaled("voltage_v", d.voltage_v, 10.0, 0, u16::MAX.into())? as u16).to_be_bytes();
            let t = d.driver_temp_c.to_be_bytes();
            let b = (scaled("bus_current_a", d.bus_current_a, 1000.0, 0, u16::MAX.into())? as u16)
                .to_be_bytes();
            (
                ID_DRIVER_LOW_1 + u16::from(m - 1),
                [
                    v[0],
                    v[1],
                    t[0],
                    t[1],
                    d.motor_temp_c as u8,
                    d.status,
                    b[0],
                    b[1],
                ],
            )
        }
        M::JointLimitsReply(l) => {
            let hi = opt_decideg("max_angle_rad", l.max_angle_rad)?;
            let lo = opt_decideg("min_angle_rad", l.min_angle_rad)?;
            let s = opt_u16("max_speed_rad_s", l.max_speed_rad_s, 1000.0, 0x7FFE)?;
            (
                ID_LIMITS_REPLY,
                [l.motor, hi[0], hi[1], lo[0], lo[1], s[0], s[1], 0],
            )
        }
        M::SetAck(a) => (
            ID_SET_ACK,
            [
                a.instruction_index,
                a.zero_ok,
                a.trajectory_index,
                0,
                0,
                0,
                0,
                0,
            ],
        ),
        M::EndLimitsReply(l) => (ID_END_LIMITS_REPLY, end_limits_bytes(l)?),
        M::CollisionLevelsReply(c) => {
            let l = c.levels;
            (
                ID_COLLISION_REPLY,
                [l[0], l[1], l[2], l[3], l[4], l[5], 0, 0],
            )
        }
        M::MaxAccReply(a) => {
            let v = (scaled(
                "max_acc_rad_s2",
                a.max_acc_rad_s2,
                100.0,
                0,
                u16::MAX.into(),
            )? as u16)
                .to_be_bytes();
            (ID_MAX_ACC_REPLY, [a.motor, v[0], v[1], 0, 0, 0, 0, 0])
        }
        M::GripperParamsReply(g) => (
            ID_GRIPPER_PARAMS_REPLY,
            [
                g.teaching_range_percent,
                g.max_range_mm,
                g.teaching_friction,
                0,
                0,
                0,
                0,
                0,
            ],
        ),
        M::EndVelAcc(e) => {
            let j = motor_1_6("joint", e.joint)?;
            let f = |field, v| -> Result<[u8; 2], EncodeError> {
                Ok((scaled(field, v, 1000.0, 0, u16::MAX.into())? as u16).to_be_bytes())
            };
            let a = f("linear_vel_m_s", e.linear_vel_m_s)?;
            let b = f("angular_vel_rad_s", e.angular_vel_rad_s)?;
            let c = f("linear_acc_m_s2", e.linear_acc_m_s2)?;
            let d = f("angular_acc_rad_s2", e.angular_acc_rad_s2)?;
            (
                ID_END_VEL_ACC_1 + u16::from(j - 1),
                [a[0], a[1], b[0], b[1], c[0], c[1], d[0], d[1]],
            )
        }
        M::FirmwareChunk(c) => (ID_FIRMWARE, c.bytes),
    })
}

fn end_limits_bytes(l: &EndLimits) -> Result<[u8; 8], EncodeError> {
    let a = opt_u16("linear_vel_m_s", l.linear_vel_m_s, 1000.0, 0x7FFE)?;
    let b = opt_u16("angular_vel_rad_s", l.angular_vel_rad_s, 1000.0, 0x7FFE)?;
    let c = opt_u16("linear_acc_m_s2", l.linear_acc_m_s2, 1000.0, 0x7FFE)?;
    let d = opt_u16("angular_acc_rad_s2", l.angular_acc_rad_s2, 1000.0, 0x7FFE)?;
    Ok([a[0], a[1], b[0], b[1], c[0], c[1], d[0], d[1]])
}

// ---------------------------------------------------------------- decode

/// Decode one frame. `mit` selects the MIT frame layout for 0x15A..0x15F (and their offsets).
pub fn decode(frame: &CanFrame, mit: MitFormat) -> Result<Decoded, DecodeError> {
    let id = frame.id();
    if frame.is_extended() {
        return Err(DecodeError::ExtendedId { id });
    }
    if frame.is_remote() {
        return Err(DecodeError::Remote { id });
    }
    match id {
        0x121 => {
            return Err(DecodeError::Undocumented {
                id,
                name: "light control",
            })
        }
        0x422 => {
            return Err(DecodeError::Undocumented {
                id,
                name: "CAN upgrade silent mode",
            })
        }
        _ => {}
    }
    let (bank, base) = match id {
        0x150..=0x15F | 0x2A1..=0x2A8 => (Bank::Base, id as u16),
        0x160..=0x16F | 0x2B1..=0x2B8 => (Bank::X10, id as u16 - 0x10),
        0x170..=0x17F | 0x2C1..=0x2C8 => (Bank::X20, id as u16 - 0x20),
        _ if id <= 0x7FF => (Bank::Base, id as u16),
        _ => return Err(DecodeError::UnknownId { id }),
    };
    if !is_known_base(base) {
        return Err(DecodeError::UnknownId { id });
    }
    if frame.len() != 8 {
        return Err(DecodeError::WrongLength {
            id,
            found: frame.len(),
        });
    }
    let b = frame.data8();
    let message = decode_base(id, base, &b, mit)?;
    Ok(Decoded { bank, message })
}

fn is_known_base(id: u16) -> bool {
    matches!(
        id,
        0x150..=0x15F
            | 0x191
            | 0x2A1..=0x2A8
            | 0x251..=0x256
            | 0x261..=0x266
            | 0x470..=0x47E
            | 0x481..=0x486
            | 0x4AF
    )
}

fn decode_base(id: u32, base: u16, b: &[u8; 8], mit: MitFormat) -> Result<Message, DecodeError> {
    use Message as M;
    let pair =
        |start: u16| JointPair::from_index(usize::from(base - start)).unwrap_or(JointPair::J1J2);
    Ok(match base {
        0x150 => M::MotionCtrl1(MotionCtrl1 {
            emergency_stop: EStopCmd::from_u8(b[0]),
            track_ctrl: TrackCtrl::from_u8(b[1]),
            drag_teach: TeachCtrl::from_u8(b[2]),
            trajectory_index: b[3],
            name_index: be_u16(&b[4..6]),
            crc16: be_u16(&b[6..8]),
        }),
        0x151 => M::ModeCtrl(ModeCtrl {
            ctrl_mode: CtrlMode::from_u8(b[0]),
            move_mode: MoveMode::from_u8(b[1]),
            speed_percent: b[2],
            mit_mode: MitFlag::from_u8(b[3]),
            residence_time_s: b[4],
            installation: InstallPos::from_u8(b[5]),
        }),
        0x152 => M::EndPoseTargetXy(EndPoseXy::from_payload(b)),
        0x153 => M::EndPoseTargetZRx(EndPoseZRx::from_payload(b)),
        0x154 => M::EndPoseTargetRyRz(EndPoseRyRz::from_payload(b)),
        0x155..=0x157 => M::JointTargets(JointPairAngles::from_payload(pair(0x155), b)),
        0x158 => M::MoveCIndex(MoveCIndex {
            point: MoveCPoint::from_u8(b[0]),
        }),
        0x159 => M::GripperCtrl(GripperCtrl {
            width_m: m_from_um(be_i32(&b[0..4])),
            effort_nm: f64::from(be_u16(&b[4..6])) / 1000.0,
            code: GripperCode::from_u8(b[6]),
            set_zero: AeFlag::from_u8(b[7]),
        }),
        0x15A..=0x15F => {
            let (raw, crc) = mit::unpack(b, mit);
            if let Some((found, expected)) = crc {
                if found != expected {
                    return Err(DecodeError::BadChecksum {
                        id,
                        expected,
                        found,
                    });
                }
            }
            M::MitCtrl(MitCtrl {
                joint: (base - 0x159) as u8,
                pos_rad: mit::POS.decode(raw.p),
                vel_rad_s: mit::VEL.decode(raw.v),
                kp: mit::KP.decode(raw.kp),
                kd: mit::KD.decode(raw.kd),
                torque_nm: mit.torque().decode(raw.t),
            })
        }
        0x191 => {
            let mode = match [b[0], b[1], b[2]] {
                [0x01, 0x00, 0x00] => LeaderHomeMode::RestoreDrag,
                [0x01, 0x01, 0x01] => LeaderHomeMode::LeaderToHome,
                [0x01, 0x00, 0x01] => LeaderHomeMode::BothToHome,
                _ => return Err(DecodeError::UnknownPattern { id, data: *b }),
            };
            M::LeaderHome(LeaderHome { mode })
        }
        0x2A1 => M::ArmStatus(ArmStatus {
            ctrl_mode: CtrlMode::from_u8(b[0]),
            status: ArmStatusCode::from_u8(b[1]),
            move_mode: MoveMode::from_u8(b[2]),
            teach: TeachCtrl::from_u8(b[3]),
            motion: MotionStatus::from_u8(b[4]),
            trajectory_point: b[5],
            err_code: be_u16(&b[6..8]),
        }),
        0x2A2 => M::EndPoseXy(EndPoseXy::from_payload(b)),
        0x2A3 => M::EndPoseZRx(EndPoseZRx::from_payload(b)),
        0x2A4 => M::EndPoseRyRz(EndPoseRyRz::from_payload(b)),
        0x2A5..=0x2A7 => M::JointFeedback(JointPairAngles::from_payload(pair(0x2A5), b)),
        0x2A8 => M::GripperFeedback(GripperFeedback {
            width_m: m_from_um(be_i32(&b[0..4])),
            effort_nm: f64::from(be_i16(&b[4..6])) / 1000.0,
            status: b[6],
            mode: b[7],
        }),
        0x251..=0x256 => M::DriverHighSpeed(DriverHighSpeed {
            motor: (base - 0x250) as u8,
            speed_rad_s: f64::from(be_i16(&b[0..2])) / 1000.0,
            current_a: f64::from(be_i16(&b[2..4])) / 1000.0,
            position_rad: f64::from(be_i32(&b[4..8])) / 1000.0,
        }),
        0x261..=0x266 => M::DriverLowSpeed(DriverLowSpeed {
            motor: (base - 0x260) as u8,
            voltage_v: f64::from(be_u16(&b[0..2])) / 10.0,
            driver_temp_c: be_i16(&b[2..4]),
            motor_temp_c: b[4] as i8,
            status: b[5],
            bus_current_a: f64::from(be_u16(&b[6..8])) / 1000.0,
        }),
        0x470 => M::LinkageConfig(LinkageConfig {
            role: LinkageRole::from_u8(b[0]),
            feedback_offset: IdOffset::from_u8(b[1]),
            ctrl_offset: IdOffset::from_u8(b[2]),
            linkage_offset: IdOffset::from_u8(b[3]),
        }),
        0x471 => M::MotorEnable(MotorEnable {
            motor: b[0],
            enable: EnableFlag::from_u8(b[1]),
        }),
        0x472 => M::QueryJointLimits(QueryJointLimits {
            motor: b[0],
            what: LimitQuery::from_u8(b[1]),
        }),
        0x473 | 0x474 => {
            let l = JointLimits {
                motor: b[0],
                max_angle_rad: opt_from_decideg(be_i16(&b[1..3])),
                min_angle_rad: opt_from_decideg(be_i16(&b[3..5])),
                max_speed_rad_s: opt_from_u16(be_u16(&b[5..7]), 1000.0),
            };
            if base == 0x473 {
                M::JointLimitsReply(l)
            } else {
                M::SetJointLimits(l)
            }
        }
        0x475 => M::JointConfig(JointConfig {
            motor: b[0],
            set_zero: AeFlag::from_u8(b[1]),
            apply_max_acc: AeFlag::from_u8(b[2]),
            max_acc_rad_s2: opt_from_u16(be_u16(&b[3..5]), 100.0),
            clear_error: AeFlag::from_u8(b[5]),
        }),
        0x476 => M::SetAck(SetAck {
            instruction_index: b[0],
            zero_ok: b[1],
            trajectory_index: b[2],
        }),
        0x477 => M::ParamRequest(ParamRequest {
            query: ParamQuery::from_u8(b[0]),
            reset: ParamReset::from_u8(b[1]),
            feedback_48x: Feedback48x::from_u8(b[2]),
            apply_end_load: AeFlag::from_u8(b[3]),
            end_load: EndLoad::from_u8(b[4]),
        }),
        0x478 | 0x479 => {
            let l = EndLimits {
                linear_vel_m_s: opt_from_u16(be_u16(&b[0..2]), 1000.0),
                angular_vel_rad_s: opt_from_u16(be_u16(&b[2..4]), 1000.0),
                linear_acc_m_s2: opt_from_u16(be_u16(&b[4..6]), 1000.0),
                angular_acc_rad_s2: opt_from_u16(be_u16(&b[6..8]), 1000.0),
            };
            if base == 0x478 {
                M::EndLimitsReply(l)
            } else {
                M::SetEndLimits(l)
            }
        }
        0x47A | 0x47B => {
            let c = CollisionLevels {
                levels: [b[0], b[1], b[2], b[3], b[4], b[5]],
            };
            if base == 0x47A {
                M::SetCollisionLevels(c)
            } else {
                M::CollisionLevelsReply(c)
            }
        }
        0x47C => M::MaxAccReply(MaxAccReply {
            motor: b[0],
            max_acc_rad_s2: f64::from(be_u16(&b[1..3])) / 100.0,
        }),
        0x47D | 0x47E => {
            let g = GripperParams {
                teaching_range_percent: b[0],
                max_range_mm: b[1],
                teaching_friction: b[2],
            };
            if base == 0x47D {
                M::SetGripperParams(g)
            } else {
                M::GripperParamsReply(g)
            }
        }
        0x481..=0x486 => M::EndVelAcc(EndVelAcc {
            joint: (base - 0x480) as u8,
            linear_vel_m_s: f64::from(be_u16(&b[0..2])) / 1000.0,
            angular_vel_rad_s: f64::from(be_u16(&b[2..4])) / 1000.0,
            linear_acc_m_s2: f64::from(be_u16(&b[4..6])) / 1000.0,
            angular_acc_rad_s2: f64::from(be_u16(&b[6..8])) / 1000.0,
        }),
        0x4AF => {
            if *b == FIRMWARE_REQUEST {
                M::FirmwareQuery
            } else {
                M::FirmwareChunk(FirmwareChunk { bytes: *b })
            }
        }
        _ => return Err(DecodeError::UnknownId { id }),
    })
}

impl Message {
    /// The message kind's name (its JSON `type`).
    pub fn kind(&self) -> &'static str {
        use Message as M;
        match self {
            M::MotionCtrl1(_) => "motion_ctrl1",
            M::ModeCtrl(_) => "mode_ctrl",
            M::EndPoseTargetXy(_) => "end_pose_target_xy",
            M::EndPoseTargetZRx(_) => "end_pose_target_z_rx",
            M::EndPoseTargetRyRz(_) => "end_pose_target_ry_rz",
            M::JointTargets(_) => "joint_targets",
            M::MoveCIndex(_) => "move_c_index",
            M::GripperCtrl(_) => "gripper_ctrl",
            M::MitCtrl(_) => "mit_ctrl",
            M::LeaderHome(_) => "leader_home",
            M::LinkageConfig(_) => "linkage_config",
            M::MotorEnable(_) => "motor_enable",
            M::QueryJointLimits(_) => "query_joint_limits",
            M::SetJointLimits(_) => "set_joint_limits",
            M::JointConfig(_) => "joint_config",
            M::ParamRequest(_) => "param_request",
            M::SetEndLimits(_) => "set_end_limits",
            M::SetCollisionLevels(_) => "set_collision_levels",
            M::SetGripperParams(_) => "set_gripper_params",
            M::FirmwareQuery => "firmware_query",
            M::ArmStatus(_) => "arm_status",
            M::EndPoseXy(_) => "end_pose_xy",
            M::EndPoseZRx(_) => "end_pose_z_rx",
            M::EndPoseRyRz(_) => "end_pose_ry_rz",
            M::JointFeedback(_) => "joint_feedback",
            M::GripperFeedback(_) => "gripper_feedback",
            M::DriverHighSpeed(_) => "driver_high_speed",
            M::DriverLowSpeed(_) => "driver_low_speed",
            M::JointLimitsReply(_) => "joint_limits_reply",
            M::SetAck(_) => "set_ack",
            M::EndLimitsReply(_) => "end_limits_reply",
            M::CollisionLevelsReply(_) => "collision_levels_reply",
            M::MaxAccReply(_) => "max_acc_reply",
            M::GripperParamsReply(_) => "gripper_params_reply",
            M::EndVelAcc(_) => "end_vel_acc",
            M::FirmwareChunk(_) => "firmware_chunk",
        }
    }
}

/// The three 0x155..0x157 messages for a six-joint target, in wire order.
pub fn joint_targets(q: &[f64; 6]) -> [Message; 3] {
    JointPair::ALL.map(|pair| {
        let i = pair.index();
        Message::JointTargets(JointPairAngles {
            pair,
            first_rad: q[2 * i],
            second_rad: q[2 * i + 1],
        })
    })
}

/// The three 0x2A5..0x2A7 messages for six measured joint angles, in wire order.
pub fn joint_feedback(q: &[f64; 6]) -> [Message; 3] {
    JointPair::ALL.map(|pair| {
        let i = pair.index();
        Message::JointFeedback(JointPairAngles {
            pair,
            first_rad: q[2 * i],
            second_rad: q[2 * i + 1],
        })
    })
}
