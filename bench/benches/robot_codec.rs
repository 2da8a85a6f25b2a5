//! Criterion benchmarks of the PiPER CAN codec (issue 5): encode and decode throughput of the
//! frames a rig streams every cycle, and decoding one second of one arm's feedback (the
//! documented ~3040 frames). Throughput is in frames, so criterion prints frames/s; the limit
//! to compare with is a 1 Mbit/s classic CAN bus, about 8,000-9,000 8-byte standard frames/s.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use robot::clock::ManualClock;
use robot::protocol::*;
use robot::sim_arm::{SimArm, SimArmConfig};
use robot::transport::bus::VirtualBus;
use robot::transport::CanTransport;
use robot::CanFrame;
use std::hint::black_box;
use std::sync::Arc;
use std::time::Duration;

/// One control cycle of one arm as the driver streams it: 0x151, 0x155..0x157, 0x159.
fn cycle_messages() -> Vec<Message> {
    let mut v = vec![Message::ModeCtrl(ModeCtrl::can(
        MoveMode::J,
        100,
        MitFlag::PositionVelocity,
    ))];
    v.extend(joint_targets(&[0.1, 1.2, -0.8, 0.3, -0.4, 1.0]));
    v.push(Message::GripperCtrl(GripperCtrl {
        width_m: 0.035,
        effort_nm: 1.0,
        code: GripperCode::Enable,
        set_zero: AeFlag::No,
    }));
    v
}

fn mit_messages() -> Vec<Message> {
    (1..=6)
        .map(|j| {
            Message::MitCtrl(MitCtrl {
                joint: j,
                pos_rad: 0.1 * f64::from(j),
                vel_rad_s: 0.0,
                kp: 0.0,
                kd: 0.4,
                torque_nm: -1.5 + 0.5 * f64::from(j),
            })
        })
        .collect()
}

/// One second of a simulated arm's feedback, as it appears on the bus.
fn feedback_second() -> Vec<CanFrame> {
    let clock = ManualClock::new();
    let bus = VirtualBus::new(Arc::new(clock.clone()));
    let mut arm = SimArm::new(
        SimArmConfig::follower("bench", FirmwareVersion::new(1, 8, 6)),
        bus.port("arm"),
    );
    let mut host = bus.port("host");
    for _ in 0..1000 {
        clock.advance(Duration::from_millis(1));
        arm.step(robot::clock::Clock::now(&clock));
    }
    let mut frames = Vec::new();
    while let Ok(Some(f)) = host.try_recv() {
        frames.push(f.frame);
    }
    frames
}

fn codec(c: &mut Criterion) {
    let mut g = c.benchmark_group("robot_codec");
    let cyc = cycle_messages();
    g.throughput(Throughput::Elements(cyc.len() as u64));
    g.bench_function("encode_position_cycle_5_frames", |b| {
        b.iter(|| {
            for m in &cyc {
                black_box(encode(black_box(m), Bank::Base, MitFormat::Legacy).unwrap());
            }
        })
    });
    let mit = mit_messages();
    g.throughput(Throughput::Elements(mit.len() as u64));
    g.bench_function("encode_mit_6_frames", |b| {
        b.iter(|| {
            for m in &mit {
                black_box(encode(black_box(m), Bank::Base, MitFormat::Legacy).unwrap());
            }
        })
    });
    let mit_frames: Vec<CanFrame> = mit
        .iter()
        .map(|m| encode(m, Bank::Base, MitFormat::Legacy).unwrap())
        .collect();
    g.bench_function("decode_mit_6_frames", |b| {
        b.iter(|| {
            for f in &mit_frames {
                black_box(decode(black_box(f), MitFormat::Legacy).unwrap());
            }
        })
    });
    let fb = feedback_second();
    g.throughput(Throughput::Elements(fb.len() as u64));
    g.bench_function("decode_one_arm_second_of_feedback", |b| {
        b.iter(|| {
            for f in &fb {
                black_box(decode(black_box(f), MitFormat::Legacy).unwrap());
            }
        })
    });
    g.finish();
}

criterion_group!(benches, codec);
criterion_main!(benches);
