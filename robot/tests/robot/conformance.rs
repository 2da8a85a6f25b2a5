//! Conformance against AgileX's piper_sdk 0.6.2 itself: robot/scripts/piper_sdk_vectors.py
//! drives piper_sdk's encoder (public API, fake transport) and parser, and these tests check
//! robot's codec both ways on every message both implement.
//!
//! TX: from the arguments of each piper_sdk call (raw integers) the test builds the typed
//! message by hand (0.001° -> rad as `raw * π / 180000`, 0.001 mm -> m as `raw / 1e6`, ...),
//! encodes it and expects piper_sdk's exact frames; then decodes piper_sdk's frames and expects
//! the same message back. RX: decodes the frames piper_sdk parsed and compares every field with
//! the integers piper_sdk read.

use super::fixtures::{assert_json_close, hex, sdk_vectors};
use robot::protocol::*;
use robot::CanFrame;
use serde_json::Value;
use std::f64::consts::PI;

fn rad(mdeg: i64) -> f64 {
    mdeg as f64 * PI / 180_000.0
}
fn decirad(d: i64) -> Option<f64> {
    (d != 0x7FFF).then(|| d as f64 * PI / 1800.0)
}
fn opt(raw: i64, scale: f64) -> Option<f64> {
    (raw != 0x7FFF).then(|| raw as f64 / scale)
}
fn u8a(v: &Value) -> u8 {
    v.as_u64().unwrap() as u8
}
fn ia(v: &Value) -> i64 {
    v.as_i64().unwrap()
}

/// The typed messages a piper_sdk API call stands for, or None for a call we do not map.
fn messages_for(api: &str, a: &[Value]) -> Option<Vec<Message>> {
    let arg = |i: usize, default: i64| a.get(i).map(ia).unwrap_or(default);
    let m = match api {
        "MotionCtrl_1" => vec![Message::MotionCtrl1(MotionCtrl1 {
            emergency_stop: EStopCmd::from_u8(arg(0, 0) as u8),
            track_ctrl: TrackCtrl::from_u8(arg(1, 0) as u8),
            drag_teach: TeachCtrl::from_u8(arg(2, 0) as u8),
            trajectory_index: 0,
            name_index: 0,
            crc16: 0,
        })],
        "EmergencyStop" => vec![Message::MotionCtrl1(MotionCtrl1::estop(EStopCmd::from_u8(
            arg(0, 0) as u8,
        )))],
        "ResetPiper" => vec![Message::MotionCtrl1(MotionCtrl1::estop(EStopCmd::Resume))],
        "MotionCtrl_2" => vec![Message::ModeCtrl(ModeCtrl {
            ctrl_mode: CtrlMode::from_u8(arg(0, 1) as u8),
            move_mode: MoveMode::from_u8(arg(1, 1) as u8),
            speed_percent: arg(2, 50) as u8,
            mit_mode: MitFlag::from_u8(arg(3, 0) as u8),
            residence_time_s: arg(4, 0) as u8,
            installation: InstallPos::from_u8(arg(5, 0) as u8),
        })],
        "EndPoseCtrl" => vec![
            Message::EndPoseTargetXy(EndPoseXy {
                x_m: arg(0, 0) as f64 / 1e6,
                y_m: arg(1, 0) as f64 / 1e6,
            }),
            Message::EndPoseTargetZRx(EndPoseZRx {
                z_m: arg(2, 0) as f64 / 1e6,
                rx_rad: rad(arg(3, 0)),
            }),
            Message::EndPoseTargetRyRz(EndPoseRyRz {
                ry_rad: rad(arg(4, 0)),
                rz_rad: rad(arg(5, 0)),
            }),
        ],
        "JointCtrl" => {
            let q: Vec<f64> = (0..6).map(|i| rad(arg(i, 0))).collect();
            joint_targets(&[q[0], q[1], q[2], q[3], q[4], q[5]]).to_vec()
        }
        "MoveCAxisUpdateCtrl" => vec![Message::MoveCIndex(MoveCIndex {
            point: MoveCPoint::from_u8(arg(0, 0) as u8),
        })],
        "GripperCtrl" => vec![Message::GripperCtrl(GripperCtrl {
            width_m: arg(0, 0) as f64 / 1e6,
            effort_nm: arg(1, 0) as f64 / 1000.0,
            code: GripperCode::from_u8(arg(2, 0) as u8),
            set_zero: AeFlag::from_u8(arg(3, 0) as u8),
        })],
        "JointMitCtrl" => vec![Message::MitCtrl(MitCtrl {
            joint: arg(0, 1) as u8,
            pos_rad: a[1].as_f64().unwrap(),
            vel_rad_s: a[2].as_f64().unwrap(),
            kp: a[3].as_f64().unwrap(),
            kd: a[4].as_f64().unwrap(),
            torque_nm: a[5].as_f64().unwrap(),
        })],
        "EnableArm" | "DisableArm" => vec![Message::MotorEnable(MotorEnable {
            motor: arg(0, 7) as u8,
            enable: if api == "EnableArm" {
                EnableFlag::Enable
            } else {
                EnableFlag::Disable
            },
        })],
        "MasterSlaveConfig" => vec![Message::LinkageConfig(LinkageConfig {
            role: LinkageRole::from_u8(arg(0, 0) as u8),
            feedback_offset: IdOffset::from_u8(arg(1, 0) as u8),
            ctrl_offset: IdOffset::from_u8(arg(2, 0) as u8),
            linkage_offset: IdOffset::from_u8(arg(3, 0) as u8),
        })],
        "SearchMotorMaxAngleSpdAccLimit" => vec![Message::QueryJointLimits(QueryJointLimits {
            motor: arg(0, 1) as u8,
            what: LimitQuery::from_u8(arg(1, 1) as u8),
        })],
        "MotorAngleLimitMaxSpdSet" => vec![Message::SetJointLimits(JointLimits {
            motor: arg(0, 1) as u8,
            max_angle_rad: decirad(arg(1, 0x7FFF)),
            min_angle_rad: decirad(arg(2, 0x7FFF)),
            max_speed_rad_s: opt(arg(3, 0x7FFF), 1000.0),
        })],
        "MotorMaxSpdSet" => vec![Message::SetJointLimits(JointLimits {
            motor: arg(0, 6) as u8,
            max_angle_rad: None,
            min_angle_rad: None,
            max_speed_rad_s: opt(arg(1, 3000), 1000.0),
        })],
        "JointConfig" => vec![Message::JointConfig(JointConfig {
            motor: arg(0, 7) as u8,
            set_zero: AeFlag::from_u8(arg(1, 0) as u8),
            apply_max_acc: AeFlag::from_u8(arg(2, 0) as u8),
            max_acc_rad_s2: opt(arg(3, 500), 100.0),
            clear_error: AeFlag::from_u8(arg(4, 0) as u8),
        })],
        "JointMaxAccConfig" => vec![Message::JointConfig(JointConfig {
            motor: arg(0, 6) as u8,
            set_zero: AeFlag::No,
            apply_max_acc: AeFlag::Yes,
            max_acc_rad_s2: opt(arg(1, 500), 100.0),
            clear_error: AeFlag::No,
        })],
        "ArmParamEnquiryAndConfig" => vec![Message::ParamRequest(ParamRequest {
            query: ParamQuery::from_u8(arg(0, 0) as u8),
            reset: ParamReset::from_u8(arg(1, 0) as u8),
            feedback_48x: Feedback48x::from_u8(arg(2, 0) as u8),
            apply_end_load: AeFlag::from_u8(arg(3, 0) as u8),
            end_load: EndLoad::from_u8(arg(4, 3) as u8),
        })],
        "EndSpdAndAccParamSet" => vec![Message::SetEndLimits(EndLimits {
            linear_vel_m_s: opt(arg(0, 0), 1000.0),
            angular_vel_rad_s: opt(arg(1, 0), 1000.0),
            linear_acc_m_s2: opt(arg(2, 0), 1000.0),
            angular_acc_rad_s2: opt(arg(3, 0), 1000.0),
        })],
        "CrashProtectionConfig" => {
            let l: Vec<u8> = (0..6).map(|i| arg(i, 0) as u8).collect();
            vec![Message::SetCollisionLevels(CollisionLevels {
                levels: [l[0], l[1], l[2], l[3], l[4], l[5]],
            })]
        }
        "GripperTeachingPendantParamConfig" => vec![Message::SetGripperParams(GripperParams {
            teaching_range_percent: arg(0, 100) as u8,
            max_range_mm: arg(1, 70) as u8,
            teaching_friction: arg(2, 1) as u8,
        })],
        "SearchPiperFirmwareVersion" => vec![Message::FirmwareQuery],
        "ReqMasterArmMoveToHome" => vec![Message::LeaderHome(LeaderHome {
            mode: match arg(0, 0) {
                0 => LeaderHomeMode::RestoreDrag,
                1 => LeaderHomeMode::LeaderToHome,
                _ => LeaderHomeMode::BothToHome,
            },
        })],
        _ => return None,
    };
    Some(m)
}

/// Cases where robot deliberately differs from piper_sdk: it clamps MIT inputs (piper_sdk wraps
/// or raises) and refuses collision levels above 8 (piper_sdk sends them).
fn deliberate_divergence(api: &str, a: &[Value]) -> bool {
    match api {
        "JointMitCtrl" => {
            let f = |i: usize| a[i].as_f64().unwrap();
            !((-12.5..=12.5).contains(&f(1))
                && (-45.0..=45.0).contains(&f(2))
                && (0.0..=500.0).contains(&f(3))
                && (-5.0..=5.0).contains(&f(4))
                && (-8.0..=8.0).contains(&f(5)))
        }
        "CrashProtectionConfig" => a.iter().any(|v| ia(v) > 8),
        _ => false,
    }
}

fn frames_of(case: &Value) -> Vec<(u32, Vec<u8>)> {
    case["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f[0].as_u64().unwrap() as u32, hex(f[1].as_str().unwrap())))
        .collect()
}

#[test]
fn sdk_is_the_version_the_reference_describes() {
    let v = sdk_vectors()["sdk_version"].as_str().unwrap();
    assert!(v.contains("0.6.2"), "piper_sdk version {v}");
}

#[test]
fn encoder_matches_piper_sdk_byte_for_byte_and_decodes_its_frames() {
    let tx = sdk_vectors()["tx"].as_array().unwrap();
    let mut checked = std::collections::BTreeMap::<String, usize>::new();
    for case in tx {
        let api = case["api"].as_str().unwrap();
        let args = case["args"].as_array().unwrap();
        let msgs = messages_for(api, args).unwrap_or_else(|| panic!("unmapped API {api}"));
        let ours: Vec<Result<CanFrame, EncodeError>> = msgs
            .iter()
            .map(|m| encode(m, Bank::Base, MitFormat::Legacy))
            .collect();
        let ctx = format!("{api}{args:?}");
        if deliberate_divergence(api, args) {
            continue; // checked one by one in `deliberate_divergences_from_piper_sdk`
        }
        if case.get("error").is_some() {
            assert!(
                ours.iter().any(|r| r.is_err()),
                "{ctx}: piper_sdk refused ({}) but robot encoded {ours:?}",
                case["error"]
            );
            *checked.entry(format!("{api} (refused)")).or_default() += 1;
            continue;
        }
        let sdk = frames_of(case);
        assert_eq!(sdk.len(), msgs.len(), "{ctx}: frame count");
        for ((msg, ours), (id, data)) in msgs.iter().zip(&ours).zip(&sdk) {
            let f = ours
                .as_ref()
                .unwrap_or_else(|e| panic!("{ctx}: robot refused: {e}"));
            assert_eq!(
                (f.id(), f.data()),
                (*id, data.as_slice()),
                "{ctx}: robot's frame differs from piper_sdk's"
            );
            // The other way: piper_sdk's frame decodes to the message.
            let sdk_frame = CanFrame::new(*id, data).unwrap();
            let back = decode(&sdk_frame, MitFormat::Legacy)
                .unwrap_or_else(|e| panic!("{ctx}: piper_sdk frame does not decode: {e}"));
            assert_eq!(back.bank, Bank::Base);
            if let (Message::MitCtrl(got), Message::MitCtrl(want)) = (&back.message, msg) {
                // Quantised: within one code of the input, and re-encodes to the same bytes.
                let q = |span: f64, bits: u32| span / ((1u32 << bits) - 1) as f64;
                assert!((got.pos_rad - want.pos_rad).abs() <= q(25.0, 16), "{ctx} p");
                assert!(
                    (got.vel_rad_s - want.vel_rad_s).abs() <= q(90.0, 12),
                    "{ctx} v"
                );
                assert!((got.kp - want.kp).abs() <= q(500.0, 12), "{ctx} kp");
                assert!((got.kd - want.kd).abs() <= q(10.0, 12), "{ctx} kd");
                assert!(
                    (got.torque_nm - want.torque_nm).abs() <= q(16.0, 8),
                    "{ctx} t"
                );
                let again = encode(&back.message, Bank::Base, MitFormat::Legacy).unwrap();
                assert_eq!(again.data(), data.as_slice(), "{ctx}: MIT re-encode");
            } else {
                assert_json_close(
                    &serde_json::to_value(&back.message).unwrap(),
                    &serde_json::to_value(msg).unwrap(),
                    1e-12,
                    &ctx,
                );
            }
        }
        *checked.entry(api.to_string()).or_default() += 1;
    }
    // Every encoder piper_sdk has that the reference lists was exercised.
    for api in [
        "MotionCtrl_1",
        "EmergencyStop",
        "ResetPiper",
        "MotionCtrl_2",
        "EndPoseCtrl",
        "JointCtrl",
        "MoveCAxisUpdateCtrl",
        "GripperCtrl",
        "JointMitCtrl",
        "EnableArm",
        "DisableArm",
        "MasterSlaveConfig",
        "SearchMotorMaxAngleSpdAccLimit",
        "MotorAngleLimitMaxSpdSet",
        "MotorMaxSpdSet",
        "JointConfig",
        "JointMaxAccConfig",
        "ArmParamEnquiryAndConfig",
        "EndSpdAndAccParamSet",
        "CrashProtectionConfig",
        "GripperTeachingPendantParamConfig",
        "SearchPiperFirmwareVersion",
        "ReqMasterArmMoveToHome",
    ] {
        assert!(checked.contains_key(api), "no piper_sdk vector for {api}");
    }
}

#[test]
fn deliberate_divergences_from_piper_sdk() {
    let tx = sdk_vectors()["tx"].as_array().unwrap();
    let find = |api: &str, args: &str| -> &Value {
        tx.iter()
            .find(|c| c["api"] == api && serde_json::to_string(&c["args"]).unwrap() == args)
            .unwrap_or_else(|| panic!("no vector {api}{args}"))
    };
    let mit = |p: f64, v: f64, kp: f64, kd: f64, t: f64| {
        let m = Message::MitCtrl(MitCtrl {
            joint: 1,
            pos_rad: p,
            vel_rad_s: v,
            kp,
            kd,
            torque_nm: t,
        });
        let f = encode(&m, Bank::Base, MitFormat::Legacy).unwrap();
        match decode(&f, MitFormat::Legacy).unwrap().message {
            Message::MitCtrl(c) => (f, c),
            _ => unreachable!(),
        }
    };
    // t = 10 N·m: piper_sdk wraps to raw 0x1E (about -6.1 N·m); robot sends the +8 N·m limit.
    let sdk = frames_of(find("JointMitCtrl", "[1,0.0,0.0,10.0,0.8,10.0]"));
    assert_eq!(sdk[0].1, hex("7fff7ff0519471eb"));
    let (f, c) = mit(0.0, 0.0, 10.0, 0.8, 10.0);
    assert_ne!(f.data(), sdk[0].1.as_slice());
    assert_eq!(c.torque_nm, 8.0);
    // v = 50 rad/s: piper_sdk wraps to about -40; robot clamps to 45.
    let (_, c) = mit(0.0, 50.0, 10.0, 0.8, 0.0);
    assert_eq!(c.vel_rad_s, 45.0);
    // kp = -1: piper_sdk wraps to about 499; robot clamps to 0.
    let (_, c) = mit(0.0, 0.0, -1.0, 0.8, 0.0);
    assert_eq!(c.kp, 0.0);
    // p = 13: piper_sdk raises and sends nothing; robot clamps to 12.5.
    assert!(find("JointMitCtrl", "[1,13.0,0.0,10.0,0.8,0.0]")
        .get("error")
        .is_some());
    let (_, c) = mit(13.0, 0.0, 10.0, 0.8, 0.0);
    assert_eq!(c.pos_rad, 12.5);
    // Collision level 9: piper_sdk sends it unchecked; robot refuses (documented range 0..=8).
    assert!(find("CrashProtectionConfig", "[9,0,0,0,0,0]")
        .get("frames")
        .is_some());
    let r = encode(
        &Message::SetCollisionLevels(CollisionLevels {
            levels: [9, 0, 0, 0, 0, 0],
        }),
        Bank::Base,
        MitFormat::Legacy,
    );
    assert!(matches!(
        r,
        Err(EncodeError::OutOfRange {
            field: "levels",
            ..
        })
    ));
}

#[test]
fn decoder_reads_every_field_piper_sdk_reads() {
    let rx = sdk_vectors()["rx"].as_array().unwrap();
    let mut kinds = std::collections::BTreeSet::new();
    for case in rx {
        let id = case["id"].as_u64().unwrap() as u32;
        let data = hex(case["data"].as_str().unwrap());
        let f = &case["fields"];
        assert!(
            case["decoded"].as_bool().unwrap(),
            "piper_sdk decodes 0x{id:X}"
        );
        let frame = CanFrame::new(id, &data).unwrap();
        let d = decode(&frame, MitFormat::Legacy)
            .unwrap_or_else(|e| panic!("0x{id:X} {data:02X?}: {e}"));
        let ctx = format!("0x{id:X} {data:02X?}");
        let close = |ours: f64, sdk_raw: &Value, scale: f64| {
            let want = sdk_raw.as_f64().unwrap() / scale;
            assert!(
                (ours - want).abs() <= 1e-12 * want.abs().max(1.0),
                "{ctx}: {ours} vs piper_sdk {want}"
            );
        };
        // Lossless: our message re-encodes to the same bytes.
        let again = encode(&d.message, d.bank, MitFormat::Legacy)
            .unwrap_or_else(|e| panic!("{ctx}: re-encode: {e}"));
        assert_eq!(again.data(), data.as_slice(), "{ctx}: re-encode");
        kinds.insert(d.message.kind());
        let mdeg = 180_000.0 / PI;
        match &d.message {
            Message::ArmStatus(s) => {
                // piper_sdk maps unknown bytes to 0xFF; robot keeps them.
                let chk = |ours: u8, known: bool, sdk: &Value| {
                    if known {
                        assert_eq!(ours, u8a(sdk), "{ctx}")
                    } else {
                        assert_eq!(u8a(sdk), 0xFF, "{ctx}")
                    }
                };
                chk(s.ctrl_mode.to_u8(), s.ctrl_mode.is_known(), &f["ctrl_mode"]);
                chk(s.status.to_u8(), s.status.is_known(), &f["arm_status"]);
                chk(s.move_mode.to_u8(), s.move_mode.is_known(), &f["mode_feed"]);
                chk(s.teach.to_u8(), s.teach.is_known(), &f["teach_status"]);
                chk(s.motion.to_u8(), s.motion.is_known(), &f["motion_status"]);
                assert_eq!(s.trajectory_point, u8a(&f["trajectory_num"]), "{ctx}");
                assert_eq!(u64::from(s.err_code), f["err_code"].as_u64().unwrap());
            }
            Message::EndPoseXy(p) => {
                close(p.x_m, &f["a"], 1e6);
                close(p.y_m, &f["b"], 1e6);
            }
            Message::EndPoseZRx(p) => {
                close(p.z_m, &f["a"], 1e6);
                close(p.rx_rad, &f["b"], mdeg);
            }
            Message::EndPoseRyRz(p) => {
                close(p.ry_rad, &f["a"], mdeg);
                close(p.rz_rad, &f["b"], mdeg);
            }
            Message::JointFeedback(j) | Message::JointTargets(j) => {
                close(j.first_rad, &f["a"], mdeg);
                close(j.second_rad, &f["b"], mdeg);
            }
            Message::GripperFeedback(g) => {
                close(g.width_m, &f["angle"], 1e6);
                close(g.effort_nm, &f["effort"], 1000.0);
                assert_eq!(g.status, u8a(&f["status"]));
            }
            Message::DriverHighSpeed(h) => {
                assert_eq!(u32::from(h.motor), id - 0x250);
                close(h.speed_rad_s, &f["speed"], 1000.0);
                close(h.current_a, &f["current"], 1000.0);
                close(h.position_rad, &f["pos"], 1000.0);
                // piper_sdk's derived effort is in 0.001 N·m.
                let want = f["effort"].as_f64().unwrap() / 1000.0;
                assert!((h.effort_nm() - want).abs() < 1e-9, "{ctx} effort");
            }
            Message::DriverLowSpeed(l) => {
                close(l.voltage_v, &f["vol"], 10.0);
                assert_eq!(i64::from(l.driver_temp_c), ia(&f["foc_temp"]));
                assert_eq!(i64::from(l.motor_temp_c), ia(&f["motor_temp"]));
                assert_eq!(l.status, u8a(&f["status"]));
                close(l.bus_current_a, &f["bus_current"], 1000.0);
            }
            Message::JointLimitsReply(l) => {
                assert_eq!(l.motor, u8a(&f["motor"]));
                close(l.max_angle_rad.unwrap(), &f["max"], 1800.0 / PI);
                close(l.min_angle_rad.unwrap(), &f["min"], 1800.0 / PI);
                close(l.max_speed_rad_s.unwrap(), &f["spd"], 1000.0);
            }
            Message::MaxAccReply(a) => {
                assert_eq!(a.motor, u8a(&f["motor"]));
                close(a.max_acc_rad_s2, &f["acc"], 100.0);
            }
            Message::SetAck(a) => {
                assert_eq!(a.instruction_index, u8a(&f["index"]));
                assert_eq!(a.zero_ok, u8a(&f["zero_ok"]));
            }
            Message::EndLimitsReply(l) => {
                close(l.linear_vel_m_s.unwrap(), &f["lv"], 1000.0);
                close(l.angular_vel_rad_s.unwrap(), &f["av"], 1000.0);
                close(l.linear_acc_m_s2.unwrap(), &f["la"], 1000.0);
                close(l.angular_acc_rad_s2.unwrap(), &f["aa"], 1000.0);
            }
            Message::CollisionLevelsReply(c) => {
                let want: Vec<u8> = f["levels"].as_array().unwrap().iter().map(u8a).collect();
                assert_eq!(c.levels.to_vec(), want);
            }
            Message::GripperParamsReply(g) => {
                assert_eq!(g.teaching_range_percent, u8a(&f["range_per"]));
                assert_eq!(g.max_range_mm, u8a(&f["max_range"]));
                assert_eq!(g.teaching_friction, u8a(&f["friction"]));
            }
            Message::ModeCtrl(m) => {
                assert_eq!(m.ctrl_mode.to_u8(), u8a(&f["ctrl_mode"]));
                assert_eq!(m.move_mode.to_u8(), u8a(&f["move_mode"]));
                assert_eq!(m.speed_percent, u8a(&f["spd"]));
                assert_eq!(m.mit_mode.to_u8(), u8a(&f["mit_mode"]));
                assert_eq!(m.residence_time_s, u8a(&f["residence_time"]));
            }
            Message::GripperCtrl(g) => {
                close(g.width_m, &f["angle"], 1e6);
                close(g.effort_nm, &f["effort"], 1000.0);
                assert_eq!(g.code.to_u8(), u8a(&f["status"]));
                assert_eq!(g.set_zero.to_u8(), u8a(&f["set_zero"]));
            }
            Message::FirmwareChunk(c) => {
                assert_eq!(c.bytes.to_vec(), hex(f["firmware"].as_str().unwrap()));
            }
            other => panic!("{ctx}: unexpected {other:?}"),
        }
    }
    for k in [
        "arm_status",
        "end_pose_xy",
        "end_pose_z_rx",
        "end_pose_ry_rz",
        "joint_feedback",
        "joint_targets",
        "gripper_feedback",
        "driver_high_speed",
        "driver_low_speed",
        "joint_limits_reply",
        "max_acc_reply",
        "set_ack",
        "end_limits_reply",
        "collision_levels_reply",
        "gripper_params_reply",
        "mode_ctrl",
        "gripper_ctrl",
        "firmware_chunk",
    ] {
        assert!(kinds.contains(k), "no piper_sdk RX vector decoded as {k}");
    }
}
