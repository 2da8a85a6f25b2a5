//! One-byte enumerations of the PiPER protocol.
//!
//! Every enumeration keeps a byte it does not know as `Unknown(raw)` instead of mapping it to a
//! lossy placeholder the way piper_sdk's `UNKNOWN (0xFF)` does, so a decoded frame can always be
//! told apart from another and re-encoded byte for byte. In JSON a known value is its snake_case
//! name and an unknown one its number; either form is accepted on input.

use serde::de::{self, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;

macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        $name:ident { $( $(#[$vmeta:meta])* $variant:ident = $value:literal => $text:literal ),+ $(,)? }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name {
            $(
                $(#[$vmeta])*
                #[doc = concat!("`", $text, "`: wire byte ", stringify!($value), ".")]
                $variant,
            )+
            /// A byte the protocol description does not list; kept as received.
            Unknown(u8),
        }

        impl $name {
            /// The enumeration for a wire byte; bytes not listed become `Unknown(byte)`.
            pub fn from_u8(raw: u8) -> Self {
                match raw {
                    $( $value => $name::$variant, )+
                    other => $name::Unknown(other),
                }
            }

            /// The wire byte.
            pub fn to_u8(self) -> u8 {
                match self {
                    $( $name::$variant => $value, )+
                    $name::Unknown(raw) => raw,
                }
            }

            /// Whether the value is one the protocol description lists.
            pub fn is_known(self) -> bool {
                !matches!(self, $name::Unknown(_))
            }

            /// The name used in JSON, or `None` for an unknown byte.
            pub fn name(self) -> Option<&'static str> {
                match self {
                    $( $name::$variant => Some($text), )+
                    $name::Unknown(_) => None,
                }
            }

            fn from_name(text: &str) -> Option<Self> {
                match text {
                    $( $text => Some($name::$variant), )+
                    _ => None,
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                match self.name() {
                    Some(n) => write!(f, "{n}"),
                    None => write!(f, "unknown(0x{:02X})", self.to_u8()),
                }
            }
        }

        impl Serialize for $name {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                match self.name() {
                    Some(n) => s.serialize_str(n),
                    None => s.serialize_u8(self.to_u8()),
                }
            }
        }

        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                struct V;
                impl<'de> Visitor<'de> for V {
                    type Value = $name;
                    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                        write!(f, "one of {:?} or a byte 0..=255", [$($text),+])
                    }
                    fn visit_str<E: de::Error>(self, v: &str) -> Result<$name, E> {
                        $name::from_name(v).ok_or_else(|| {
                            E::custom(format!(
                                "unknown {} {:?}; expected one of {:?} or a byte",
                                stringify!($name), v, [$($text),+]
                            ))
                        })
                    }
                    fn visit_u64<E: de::Error>(self, v: u64) -> Result<$name, E> {
                        u8::try_from(v).map($name::from_u8).map_err(|_| {
                            E::custom(format!("{} byte {} is larger than 255", stringify!($name), v))
                        })
                    }
                    fn visit_i64<E: de::Error>(self, v: i64) -> Result<$name, E> {
                        u8::try_from(v).map($name::from_u8).map_err(|_| {
                            E::custom(format!("{} byte {} is not in 0..=255", stringify!($name), v))
                        })
                    }
                }
                d.deserialize_any(V)
            }
        }
    };
}

wire_enum! {
    /// 0x150 B0: quick e-stop or resume. Resume (0x02) has the same bytes as piper_sdk's
    /// `ResetPiper()`, which cuts motor power: support the arm first.
    EStopCmd { None = 0x00 => "none", Stop = 0x01 => "stop", Resume = 0x02 => "resume" }
}

wire_enum! {
    /// 0x150 B1: offline-trajectory control.
    TrackCtrl {
        Off = 0x00 => "off", Pause = 0x01 => "pause", Continue = 0x02 => "continue",
        ClearCurrent = 0x03 => "clear_current", ClearAll = 0x04 => "clear_all",
        GetCurrent = 0x05 => "get_current", Terminate = 0x06 => "terminate",
        Transfer = 0x07 => "transfer", TransferEnd = 0x08 => "transfer_end",
    }
}

wire_enum! {
    /// 0x150 B2 (drag-teach control) and 0x2A1 B3 (teach status) share these values.
    TeachCtrl {
        Off = 0x00 => "off", StartRecord = 0x01 => "start_record", EndRecord = 0x02 => "end_record",
        Replay = 0x03 => "replay", Pause = 0x04 => "pause", Continue = 0x05 => "continue",
        Terminate = 0x06 => "terminate", MoveToStart = 0x07 => "move_to_start",
    }
}

wire_enum! {
    /// 0x151 B0 (requested) and 0x2A1 B0 (reported) control mode. Only `standby`, `can`,
    /// `ethernet`, `wifi` and `offline_trajectory` may be requested.
    CtrlMode {
        Standby = 0x00 => "standby", Can = 0x01 => "can", Teach = 0x02 => "teach",
        Ethernet = 0x03 => "ethernet", Wifi = 0x04 => "wifi", Remote = 0x05 => "remote",
        LinkageTeachInput = 0x06 => "linkage_teach_input",
        OfflineTrajectory = 0x07 => "offline_trajectory",
    }
}

wire_enum! {
    /// 0x151 B1 (requested) and 0x2A1 B2 (reported) move mode. MIT is 0x04 up to firmware
    /// S-V1.8-7 and 0x06 from S-V1.8-8 on.
    MoveMode {
        P = 0x00 => "move_p", J = 0x01 => "move_j", L = 0x02 => "move_l", C = 0x03 => "move_c",
        Mit = 0x04 => "move_mit", Cpv = 0x05 => "move_cpv", MitV188 = 0x06 => "move_mit_v188",
    }
}

wire_enum! {
    /// 0x151 B3: position-velocity loop, MIT loop (0xAD; with `move_j` this is the leader's
    /// "high-follow" mode), or invalid.
    MitFlag { PositionVelocity = 0x00 => "position_velocity", Mit = 0xAD => "mit", Invalid = 0xFF => "invalid" }
}

wire_enum! {
    /// 0x151 B5: how the arm is mounted (firmware >= V1.5-2).
    InstallPos {
        NoChange = 0x00 => "no_change", Upright = 0x01 => "upright",
        SideLeft = 0x02 => "side_left", SideRight = 0x03 => "side_right",
    }
}

wire_enum! {
    /// 0x158 B0: which MOVE_C point the preceding end pose was.
    MoveCPoint { Invalid = 0x00 => "invalid", Start = 0x01 => "start", Middle = 0x02 => "middle", End = 0x03 => "end" }
}

wire_enum! {
    /// 0x159 B6: gripper enable state requested.
    GripperCode {
        Disable = 0x00 => "disable", Enable = 0x01 => "enable",
        DisableClearError = 0x02 => "disable_clear_error", EnableClearError = 0x03 => "enable_clear_error",
    }
}

wire_enum! {
    /// The protocol's "do it" byte: 0xAE applies the field, 0x00 leaves it.
    AeFlag { No = 0x00 => "no", Yes = 0xAE => "yes" }
}

wire_enum! {
    /// 0x470 B0: make the arm a teaching-input (leader) or motion-output (follower) arm.
    LinkageRole { NoChange = 0x00 => "no_change", Leader = 0xFA => "leader", Follower = 0xFC => "follower" }
}

wire_enum! {
    /// 0x470 B1..B3: shift a block of IDs by 0x10 or 0x20 so that several arms share a bus.
    IdOffset { None = 0x00 => "none", X10 = 0x10 => "x10", X20 = 0x20 => "x20" }
}

wire_enum! {
    /// 0x471 B1: disable (power off, the arm drops) or enable the motor(s).
    EnableFlag { Disable = 0x01 => "disable", Enable = 0x02 => "enable" }
}

wire_enum! {
    /// 0x472 B1: what to read back: angle limits and max speed (reply 0x473) or max acceleration
    /// (reply 0x47C).
    LimitQuery { AngleAndSpeed = 0x01 => "angle_and_speed", MaxAcc = 0x02 => "max_acc" }
}

wire_enum! {
    /// 0x477 B0: which parameter block to read back.
    ParamQuery {
        None = 0x00 => "none", EndVelAcc = 0x01 => "end_vel_acc", CollisionLevel = 0x02 => "collision_level",
        TrajectoryIndex = 0x03 => "trajectory_index", GripperParams = 0x04 => "gripper_params",
    }
}

wire_enum! {
    /// 0x477 B1: which parameter block to reset to factory defaults.
    ParamReset { None = 0x00 => "none", EndVelAcc = 0x01 => "end_vel_acc", JointLimits = 0x02 => "joint_limits" }
}

wire_enum! {
    /// 0x477 B2: switch the periodic 0x481..0x486 frames on or off (0x01 = on, as AgileX's
    /// CHANGELOG and pyAgxArm say; the English docstrings of piper_sdk 0.6.2 say the reverse).
    Feedback48x { NoChange = 0x00 => "no_change", Enable = 0x01 => "enable", Disable = 0x02 => "disable" }
}

wire_enum! {
    /// 0x477 B4: end-effector load setting.
    EndLoad { Empty = 0x00 => "empty", Half = 0x01 => "half", Full = 0x02 => "full", Invalid = 0x03 => "invalid" }
}

wire_enum! {
    /// 0x2A1 B1: arm status.
    ArmStatusCode {
        Normal = 0x00 => "normal", EmergencyStop = 0x01 => "emergency_stop", NoSolution = 0x02 => "no_solution",
        Singularity = 0x03 => "singularity", TargetAngleExceedsLimit = 0x04 => "target_angle_exceeds_limit",
        JointCommError = 0x05 => "joint_comm_error", JointBrakeNotReleased = 0x06 => "joint_brake_not_released",
        Collision = 0x07 => "collision", DragTeachOverSpeed = 0x08 => "drag_teach_over_speed",
        JointStatusAbnormal = 0x09 => "joint_status_abnormal", OtherError = 0x0A => "other_error",
        TeachRecord = 0x0B => "teach_record", TeachExecute = 0x0C => "teach_execute", TeachPause = 0x0D => "teach_pause",
        MainControllerOverTemp = 0x0E => "main_controller_over_temp", BrakeResistorOverTemp = 0x0F => "brake_resistor_over_temp",
    }
}

wire_enum! {
    /// 0x2A1 B4: whether the current target has been reached.
    MotionStatus { Reached = 0x00 => "reached", NotReached = 0x01 => "not_reached" }
}
