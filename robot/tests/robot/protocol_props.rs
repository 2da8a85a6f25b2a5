//! Property tests of the codec: round trips over the valid ranges in both directions, and bad
//! frames that must be refused with the right error.

use proptest::prelude::*;
use robot::protocol::*;
use robot::CanFrame;
use std::f64::consts::PI;

/// Bytes that carry meaning for each ID; the rest is padding the encoder writes as zero.
fn meaningful_mask(base: u16) -> [bool; 8] {
    let n = match base {
        0x158 => 1,
        0x471 | 0x472 => 2,
        0x47C => 3,
        0x191 => 3,
        0x470 => 4,
        0x477 => 5,
        0x151 => 6,
        0x47A | 0x47B => 6,
        0x47D | 0x47E => 3,
        0x473 | 0x474 => 7,
        0x475 => 6,
        0x476 => 3,
        _ => 8,
    };
    let mut m = [false; 8];
    m[..n].iter_mut().for_each(|b| *b = true);
    m
}

const IDS: &[u16] = &[
    0x150, 0x151, 0x152, 0x153, 0x154, 0x155, 0x156, 0x157, 0x158, 0x159, 0x15A, 0x15B, 0x15C,
    0x15D, 0x15E, 0x15F, 0x191, 0x2A1, 0x2A2, 0x2A3, 0x2A4, 0x2A5, 0x2A6, 0x2A7, 0x2A8, 0x251,
    0x252, 0x253, 0x254, 0x255, 0x256, 0x261, 0x262, 0x263, 0x264, 0x265, 0x266, 0x470, 0x471,
    0x472, 0x473, 0x474, 0x475, 0x476, 0x477, 0x478, 0x479, 0x47A, 0x47B, 0x47C, 0x47D, 0x47E,
    0x481, 0x482, 0x483, 0x484, 0x485, 0x486, 0x4AF,
];

fn bank_for(base: u16, pick: u8) -> Bank {
    let shifts = matches!(base, 0x150..=0x15F | 0x2A1..=0x2A8);
    match (shifts, pick % 3) {
        (true, 1) => Bank::X10,
        (true, 2) => Bank::X20,
        _ => Bank::Base,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4000, .. ProptestConfig::default() })]

    /// bytes -> message -> bytes is the identity for every frame that decodes to a message the
    /// encoder accepts; a message it refuses is one with a byte commands may not carry.
    #[test]
    fn bytes_message_bytes(idx in 0..IDS.len(), raw in any::<[u8; 8]>(), pick in any::<u8>(), v188 in any::<bool>()) {
        let base = IDS[idx];
        let mask = meaningful_mask(base);
        let mut data = raw;
        for (b, keep) in data.iter_mut().zip(mask) { if !keep { *b = 0; } }
        let fmt = if v188 { MitFormat::V188 } else { MitFormat::Legacy };
        if (0x15A..=0x15F).contains(&base) && fmt == MitFormat::Legacy {
            data[7] = (data[7] & 0xF0) | ((data[0] ^ data[1] ^ data[2] ^ data[3] ^ data[4] ^ data[5] ^ data[6]) & 0x0F);
        }
        let bank = bank_for(base, pick);
        let id = u32::from(base + bank.offset());
        let frame = CanFrame::new(id, &data).unwrap();
        match decode(&frame, fmt) {
            Ok(d) => {
                prop_assert_eq!(d.bank, bank);
                match encode(&d.message, d.bank, fmt) {
                    Ok(f) => prop_assert_eq!(f, frame),
                    Err(EncodeError::NotAllowed { .. } | EncodeError::OutOfRange { .. }) => {
                        // Only commands refuse, and only for bytes outside their allowed sets.
                        prop_assert!(base < 0x251 || (0x470..=0x47D).contains(&base) || base == 0x4AF, "{:?}", d);
                    }
                    Err(e) => prop_assert!(false, "{:?} -> {}", d, e),
                }
                // The JSON form round-trips too (what `piper decode | piper encode` relies on).
                let json = serde_json::to_string(&d).unwrap();
                let back: Decoded = serde_json::from_str(&json).unwrap();
                prop_assert_eq!(back, d);
            }
            Err(DecodeError::UnknownPattern { .. }) => prop_assert_eq!(base, 0x191),
            Err(e) => prop_assert!(false, "0x{:X} {:02X?}: {}", id, data, e),
        }
    }

    /// physical -> bytes -> physical within half a wire unit, for the angle and length fields.
    #[test]
    fn joint_and_pose_values_round_trip(q in prop::array::uniform6(-3.2f64..3.2), x in -1.0f64..1.0, w in 0.0f64..0.1, e in 0.0f64..5.0) {
        for m in joint_targets(&q).iter().chain(joint_feedback(&q).iter()) {
            let f = encode(m, Bank::Base, MitFormat::Legacy).unwrap();
            let d = decode(&f, MitFormat::Legacy).unwrap().message;
            let (Message::JointTargets(a) | Message::JointFeedback(a)) = d else { panic!() };
            let i = a.pair.index();
            let half = 0.5 * PI / 180_000.0 + 1e-15;
            prop_assert!((a.first_rad - q[2 * i]).abs() <= half);
            prop_assert!((a.second_rad - q[2 * i + 1]).abs() <= half);
        }
        let m = Message::EndPoseTargetXy(EndPoseXy { x_m: x, y_m: -x });
        let Message::EndPoseTargetXy(p) = decode(&encode(&m, Bank::Base, MitFormat::Legacy).unwrap(), MitFormat::Legacy).unwrap().message else { panic!() };
        prop_assert!((p.x_m - x).abs() <= 0.5e-6 + 1e-15 && (p.y_m + x).abs() <= 0.5e-6 + 1e-15);
        let g = Message::GripperCtrl(GripperCtrl { width_m: w, effort_nm: e, code: GripperCode::Enable, set_zero: AeFlag::No });
        let Message::GripperCtrl(gd) = decode(&encode(&g, Bank::Base, MitFormat::Legacy).unwrap(), MitFormat::Legacy).unwrap().message else { panic!() };
        prop_assert!((gd.width_m - w).abs() <= 0.5e-6 + 1e-15 && (gd.effort_nm - e).abs() <= 0.5e-3 + 1e-12);
    }

    /// MIT: encode clamps, never wraps; the decoded value is within one code of the clamped input.
    #[test]
    fn mit_round_trip_clamps(p in -20.0f64..20.0, v in -60.0f64..60.0, kp in -50.0f64..600.0, kd in -8.0f64..8.0, t in -30.0f64..30.0, joint in 1u8..=6, v188 in any::<bool>()) {
        let fmt = if v188 { MitFormat::V188 } else { MitFormat::Legacy };
        let m = Message::MitCtrl(MitCtrl { joint, pos_rad: p, vel_rad_s: v, kp, kd, torque_nm: t });
        let f = encode(&m, Bank::Base, fmt).unwrap();
        prop_assert_eq!(f.id(), 0x159 + u32::from(joint));
        let Message::MitCtrl(c) = decode(&f, fmt).unwrap().message else { panic!() };
        let tq = fmt.torque();
        for (got, want, lo, hi, bits) in [
            (c.pos_rad, p, -12.5, 12.5, 16), (c.vel_rad_s, v, -45.0, 45.0, 12), (c.kp, kp, 0.0, 500.0, 12),
            (c.kd, kd, -5.0, 5.0, 12), (c.torque_nm, t, tq.min, tq.max, tq.bits),
        ] {
            let q = (hi - lo) / f64::from((1u32 << bits) - 1);
            let want = want.clamp(lo, hi);
            prop_assert!((got - want).abs() <= q, "{} vs {}", got, want);
            prop_assert!(got >= lo && got <= hi);
        }
    }

    /// No byte string panics the decoder, whatever its ID, length or flags.
    #[test]
    fn decoder_never_panics(id in 0u32..0x800, len in 0usize..=8, raw in any::<[u8; 8]>(), ext in any::<bool>()) {
        let f = CanFrame::with_flags(id, ext, false, &raw[..len]).unwrap();
        let _ = decode(&f, MitFormat::Legacy);
        let _ = decode(&f, MitFormat::V188);
    }
}

#[test]
fn bad_frames_are_named_errors() {
    let ok = [0u8; 8];
    // Wrong length (piper_sdk accepts a 2-byte 0x2A1 and reads the rest as zero).
    let f = CanFrame::new(0x2A1, &[0x01, 0x00]).unwrap();
    assert_eq!(
        decode(&f, MitFormat::Legacy),
        Err(DecodeError::WrongLength {
            id: 0x2A1,
            found: 2
        })
    );
    // Extended id with a PiPER number (piper_sdk accepts it).
    let f = CanFrame::with_flags(0x2A5, true, false, &ok).unwrap();
    assert_eq!(
        decode(&f, MitFormat::Legacy),
        Err(DecodeError::ExtendedId { id: 0x2A5 })
    );
    let f = CanFrame::with_flags(0x2A5, false, true, &ok).unwrap();
    assert_eq!(
        decode(&f, MitFormat::Legacy),
        Err(DecodeError::Remote { id: 0x2A5 })
    );
    // Unknown ids: an offset id outside the shifted blocks, the field-capture 0x190, 0x3A1.
    for id in [0x2B9, 0x190, 0x3A1, 0x487] {
        let f = CanFrame::new(id, &ok).unwrap();
        assert_eq!(
            decode(&f, MitFormat::Legacy),
            Err(DecodeError::UnknownId { id })
        );
    }
    let f = CanFrame::new(0x121, &ok).unwrap();
    assert!(matches!(
        decode(&f, MitFormat::Legacy),
        Err(DecodeError::Undocumented { id: 0x121, .. })
    ));
    // Bad MIT checksum: reference vector 6 with the low nibble of B7 changed from 9 to 8.
    let f = CanFrame::new(0x15A, &[0x85, 0x1E, 0x7F, 0xF0, 0x51, 0x94, 0x78, 0xF8]).unwrap();
    assert_eq!(
        decode(&f, MitFormat::Legacy),
        Err(DecodeError::BadChecksum {
            id: 0x15A,
            expected: 9,
            found: 8
        })
    );
    // The same bytes are a valid frame in the S-V1.8-8 layout, which has no checksum.
    assert!(decode(&f, MitFormat::V188).is_ok());
    // The error text names the id and what is wrong.
    let e = decode(&CanFrame::new(0x2A8, &[0; 7]).unwrap(), MitFormat::Legacy).unwrap_err();
    assert_eq!(
        e.to_string(),
        "id 0x2A8 has 7 data bytes; PiPER frames have 8"
    );
}

#[test]
fn encoder_refuses_out_of_range_and_non_finite_values() {
    let j = |v: f64| {
        encode(
            &Message::JointTargets(JointPairAngles {
                pair: JointPair::J1J2,
                first_rad: v,
                second_rad: 0.0,
            }),
            Bank::Base,
            MitFormat::Legacy,
        )
    };
    // int32 0.001° holds ±2147483.647°; 40000 rad is about 2.29e6° and does not fit.
    assert!(matches!(
        j(40_000.0),
        Err(EncodeError::OutOfRange {
            field: "first_rad",
            ..
        })
    ));
    assert!(matches!(
        j(f64::NAN),
        Err(EncodeError::NotFinite {
            field: "first_rad",
            ..
        })
    ));
    let mode = |c: u8, m: u8, s: u8| {
        encode(
            &Message::ModeCtrl(ModeCtrl::can(
                MoveMode::from_u8(m),
                s,
                MitFlag::PositionVelocity,
            ))
            .with_ctrl(c),
            Bank::Base,
            MitFormat::Legacy,
        )
    };
    assert!(mode(1, 1, 100).is_ok());
    assert!(matches!(
        mode(1, 1, 101),
        Err(EncodeError::OutOfRange {
            field: "speed_percent",
            ..
        })
    ));
    assert!(matches!(
        mode(2, 1, 50),
        Err(EncodeError::NotAllowed {
            field: "ctrl_mode",
            raw: 2,
            ..
        })
    ));
    assert!(matches!(
        mode(1, 0xFF, 50),
        Err(EncodeError::NotAllowed {
            field: "move_mode",
            raw: 0xFF,
            ..
        })
    ));
    // 0x2A1 is not shifted by the control offset; 0x471 is never shifted.
    assert!(matches!(
        encode(
            &Message::MotorEnable(MotorEnable {
                motor: 7,
                enable: EnableFlag::Enable
            }),
            Bank::X10,
            MitFormat::Legacy
        ),
        Err(EncodeError::NoOffset { .. })
    ));
}

trait WithCtrl {
    fn with_ctrl(self, c: u8) -> Self;
}
impl WithCtrl for Message {
    fn with_ctrl(self, c: u8) -> Self {
        match self {
            Message::ModeCtrl(mut m) => {
                m.ctrl_mode = CtrlMode::from_u8(c);
                Message::ModeCtrl(m)
            }
            other => other,
        }
    }
}
