//! candump logs: a fixture made by robot/scripts/make_candump_fixture.py from piper_sdk's own
//! encoder and python-can's log writer decodes line by line as expected (bad frames as the
//! named errors), and a bus recorded with `CandumpWriter` replays into a driver that ends in
//! the same state as the live one.

use super::fixtures::crate_path;
use robot::clock::{Clock, ManualClock};
use robot::driver::{ArmDriver, DriverConfig, Phase};
use robot::protocol::*;
use robot::sim_arm::{SimArm, SimArmConfig};
use robot::transport::bus::VirtualBus;
use robot::transport::candump::{CandumpReader, CandumpReplay, CandumpWriter, LogRecord};
use robot::transport::CanTransport;
use serde_json::Value;
use std::f64::consts::PI;
use std::sync::Arc;
use std::time::Duration;

#[test]
fn fixture_log_decodes_as_piper_sdk_encoded_it() {
    let log = crate_path("tests/fixtures/piper_bus.log");
    let expected: Vec<Value> = serde_json::from_str(
        &std::fs::read_to_string(crate_path("tests/fixtures/piper_bus.expected.json")).unwrap(),
    )
    .unwrap();
    let recs: Vec<LogRecord> = CandumpReader::open(&log)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(recs.len(), expected.len());
    let mut errors = 0;
    for (i, (r, e)) in recs.iter().zip(&expected).enumerate() {
        let want = e["expect"].as_str().unwrap();
        let got = decode(&r.frame, MitFormat::Legacy);
        let ctx = format!("line {}: {}", i + 1, r.to_line());
        match (want, &got) {
            ("wrong_length", Err(DecodeError::WrongLength { found: 2, .. }))
            | ("extended_id", Err(DecodeError::ExtendedId { .. }))
            | ("unknown_id", Err(DecodeError::UnknownId { id: 0x190 }))
            | ("bad_checksum", Err(DecodeError::BadChecksum { .. }))
            | ("undocumented", Err(DecodeError::Undocumented { id: 0x121, .. })) => errors += 1,
            (kind, Ok(d)) => {
                assert_eq!(d.message.kind(), kind, "{ctx}");
                if let (Some(f), Message::JointFeedback(j)) = (e.get("fields"), &d.message) {
                    let rad = |k: &str| f[k].as_i64().unwrap() as f64 * PI / 180_000.0;
                    assert!((j.first_rad - rad("first_mdeg")).abs() < 1e-12, "{ctx}");
                    assert!((j.second_rad - rad("second_mdeg")).abs() < 1e-12, "{ctx}");
                }
                if r.frame.id() == 0x2B5 {
                    assert_eq!(d.bank, Bank::X10, "{ctx}: the leader's shifted feedback");
                }
            }
            _ => panic!("{ctx}: expected {want}, got {got:?}"),
        }
    }
    assert_eq!(errors, 5);
    // The firmware blob in the log reads as the version the script put there.
    let blob: Vec<u8> = recs
        .iter()
        .filter_map(|r| match decode(&r.frame, MitFormat::Legacy) {
            Ok(Decoded {
                message: Message::FirmwareChunk(c),
                ..
            }) => Some(c.bytes),
            _ => None,
        })
        .flatten()
        .collect();
    assert_eq!(
        FirmwareVersion::from_reply(&blob).unwrap(),
        FirmwareVersion::new(1, 8, 6)
    );
    assert_eq!(recs.last().unwrap().iface, "can_right");
}

#[test]
fn fixture_is_what_the_committed_script_makes() {
    let dir = tempfile::tempdir().unwrap();
    let py = super::fixtures::python();
    let out = std::process::Command::new(&py)
        .arg(crate_path("scripts/make_candump_fixture.py"))
        .arg(dir.path())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {py}: {e}; run scripts/test.sh"));
    assert!(
        out.status.success(),
        "make_candump_fixture.py failed: {} (needs piper-sdk and python-can: run scripts/test.sh)",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in ["piper_bus.log", "piper_bus.expected.json"] {
        let made = std::fs::read(dir.path().join(f)).unwrap();
        let committed = std::fs::read(crate_path(&format!("tests/fixtures/{f}"))).unwrap();
        assert!(
            made == committed,
            "{f} differs from what the script makes now"
        );
    }
}

#[test]
fn recorded_bus_replays_into_the_same_driver_state() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("live.log");
    let clock = ManualClock::new();
    let bus = VirtualBus::new(Arc::new(clock.clone()));
    let mut arm = SimArm::new(
        SimArmConfig::follower("arm", FirmwareVersion::new(1, 8, 6)),
        bus.port("arm"),
    );
    let mut recorder = bus.port("candump");
    let mut live = ArmDriver::new(Box::new(bus.port("host")), DriverConfig::single("arm"));
    let mut w = CandumpWriter::create(&path).unwrap();
    let epoch = Duration::from_secs(1_765_650_000);
    for k in 0..200 {
        clock.advance(Duration::from_millis(5));
        arm.step(clock.now());
        live.poll(clock.now());
        if k == 20 {
            live.enable(clock.now());
        }
        while let Some(f) = recorder.try_recv().unwrap() {
            w.write(&LogRecord {
                time: epoch + f.time,
                iface: "can0".into(),
                frame: f.frame,
            })
            .unwrap();
        }
    }
    w.finish().unwrap();
    assert_eq!(live.phase(), Phase::Enabled);

    // Replay at the recorded pace: a fresh driver sees only the log, and ends where the live
    // one did.
    let rclock = ManualClock::new();
    let replay = CandumpReplay::open(&path, Some("can0"))
        .unwrap()
        .paced(Arc::new(rclock.clone()));
    let mut fresh = ArmDriver::new(Box::new(replay), DriverConfig::single("arm"));
    for _ in 0..200 {
        rclock.advance(Duration::from_millis(5));
        fresh.poll(epoch + rclock.now());
    }
    assert_eq!(fresh.firmware(), live.firmware());
    assert_eq!(
        fresh.phase(),
        Phase::Disabled,
        "it connected; enabling is the caller's call"
    );
    let (a, b) = (live.feedback(0).unwrap(), fresh.feedback(0).unwrap());
    assert_eq!(a.joints, b.joints);
    assert_eq!(a.torques, b.torques);
    assert_eq!(a.motors_enabled, [true; 6]);
    assert_eq!(b.motors_enabled, [true; 6]);
    assert_eq!(
        b.joints_complete_time().unwrap(),
        epoch + a.joints_complete_time().unwrap()
    );
}
