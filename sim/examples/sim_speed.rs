//! Sim speed: physics steps/s, rendered frames/s (three 320x240 cameras), real-time factor of
//! a demo episode with and without camera capture at 30 Hz. `cargo run --release -p sim
//! --example sim_speed`.
use robot::camera::Frame;
use robot::environment::Environment;
use sim::*;
use std::time::{Duration, Instant};
fn main() {
    let cfg = SimConfig::new(TaskKind::Transfer);
    let (mut env, mut rig) = build(&cfg).unwrap();
    env.reset(0).unwrap();
    // Physics alone (both followers holding).
    let sh = env.shared();
    let t0 = Instant::now();
    let n = 20_000;
    {
        let mut s = sh.borrow_mut();
        for _ in 0..n / 5 {
            s.advance(Duration::from_millis(5));
        }
    }
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "physics + firmware: {:.0} steps/s ({:.1} x real time)",
        n as f64 / dt,
        n as f64 * 0.001 / dt
    );
    let mut frames = vec![Frame::default(); 3];
    let t0 = Instant::now();
    let k = 300;
    for _ in 0..k {
        let now = env.clock().now();
        env.cameras().capture(now, &mut frames).unwrap();
    }
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "render: {:.1} captures/s of 3 cameras ({:.1} frames/s, {:.2} ms/frame)",
        k as f64 / dt,
        3.0 * k as f64 / dt,
        1000.0 * dt / (3.0 * k as f64)
    );
    for capture in [false, true] {
        env.reset(1).unwrap();
        let mut ex = env.expert(ExpertMode::Demo);
        let t0 = Instant::now();
        let r = sim::run::run_episode(
            &mut env,
            &mut rig,
            &mut ex,
            Duration::from_secs(60),
            capture,
        );
        let dt = t0.elapsed().as_secs_f64();
        println!("demo episode (capture {capture}): {:?}, {:.1} s simulated in {:.2} s: real-time factor {:.1}, {} captures", r.outcome, r.duration.as_secs_f64(), dt, r.duration.as_secs_f64() / dt, r.frames);
    }
}
