//! The simulated rig end to end: the expert completes the task, episodes are bit-identical for
//! a seed, perturbations log their ground truth, cameras render the scene.

#![allow(clippy::needless_range_loop)]

use robot::camera::Frame;
use robot::environment::Environment;
use robot::operator::Outcome;
use robot::rig::Rig;
use sim::run::run_episode;
use sim::*;
use std::time::Duration;

fn cfg(task: TaskKind, render: bool) -> SimConfig {
    let mut c = SimConfig::new(task);
    c.render = render;
    c.width = 160;
    c.height = 120;
    c
}

#[test]
fn the_expert_completes_a_nominal_transfer_and_the_rig_reports_the_physics() {
    let (mut env, mut rig) = build(&cfg(TaskKind::Transfer, false)).unwrap();
    assert!(rig.state().ready, "rig ready after build");
    let setup = env.reset(0).unwrap();
    assert_eq!(setup.task, "potato_transfer");
    let mut ex = env.expert(ExpertMode::Demo);
    let r = run_episode(&mut env, &mut rig, &mut ex, Duration::from_secs(60), false);
    assert_eq!(r.outcome, Outcome::Success, "{:?}", r.events);
    let names: Vec<String> = r
        .events
        .iter()
        .filter(|e| e.kind == "subtask")
        .map(|e| e.detail["name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, ["pick", "handover", "place"]);
    // The rig's follower state is MuJoCo's joint state (through the firmware's feedback).
    let shared = env.shared();
    let sh = shared.borrow();
    for side in 0..2 {
        let (q, w) = sh.world.arm_q(side);
        for j in 0..6 {
            let fb = rig.state().positions[side * 7 + j] as f64;
            assert!(
                (fb - q[j]).abs() < 0.01,
                "side {side} joint {j}: rig {fb} physics {}",
                q[j]
            );
        }
        assert!((rig.state().positions[side * 7 + 6] as f64 - w).abs() < 0.005);
    }
}

#[test]
fn an_episode_is_bit_identical_for_a_seed() {
    let run = || {
        let mut c = cfg(TaskKind::Transfer, false);
        c.seed = 7;
        let (mut env, mut rig) = build(&c).unwrap();
        env.reset(3).unwrap();
        let mut ex = env.expert(ExpertMode::Demo);
        let r = run_episode(&mut env, &mut rig, &mut ex, Duration::from_secs(8), false);
        let sh = env.shared();
        let qpos: Vec<u64> = sh
            .borrow()
            .world
            .data
            .qpos()
            .iter()
            .map(|v| v.to_bits())
            .collect();
        (r.trace, qpos)
    };
    let (a, qa) = run();
    let (b, qb) = run();
    assert!(a.len() > 200);
    assert_eq!(a, b);
    assert_eq!(qa, qb);
}

#[test]
fn a_box_shift_moves_the_bin_5_cm_when_the_handover_completes() {
    let mut c = cfg(TaskKind::Transfer, false);
    c.perturbation = PerturbationPlan::Always(PerturbationKind::BoxShift);
    let (mut env, mut rig) = build(&c).unwrap();
    env.reset(0).unwrap();
    let mut ex = env.expert(ExpertMode::Demo);
    let r = run_episode(&mut env, &mut rig, &mut ex, Duration::from_secs(60), false);
    let p = r
        .events
        .iter()
        .find(|e| e.kind == "perturbation")
        .expect("applied");
    let from: Vec<f64> = serde_json::from_value(p.detail["from"].clone()).unwrap();
    let to: Vec<f64> = serde_json::from_value(p.detail["to"].clone()).unwrap();
    let d = ((to[0] - from[0]).powi(2) + (to[1] - from[1]).powi(2)).sqrt();
    assert!((d - 0.05).abs() < 1e-9, "{d}");
    let handover = r
        .events
        .iter()
        .find(|e| e.detail["name"] == "handover")
        .unwrap();
    assert_eq!(p.time, handover.time, "applied when the handover completes");
    // The expert re-plans from the bin's new pose: no visible failure, task done.
    assert_eq!(r.outcome, Outcome::Success, "{:?}", r.events);
    assert!(!r.events.iter().any(|e| e.kind == "failure_visible"));
}

#[test]
fn a_knock_out_becomes_visible_and_the_expert_recovers() {
    let mut c = cfg(TaskKind::Transfer, false);
    c.perturbation = PerturbationPlan::Always(PerturbationKind::KnockOut);
    let (mut env, mut rig) = build(&c).unwrap();
    env.reset(1).unwrap();
    let mut ex = env.expert(ExpertMode::Demo);
    let r = run_episode(&mut env, &mut rig, &mut ex, Duration::from_secs(60), false);
    let t = |k: &str| r.events.iter().find(|e| e.kind == k).map(|e| e.time);
    let (a, f, rec) = (
        t("perturbation").unwrap(),
        t("failure_visible").unwrap(),
        t("recovered").unwrap(),
    );
    assert!(a <= f && f < rec, "{a:?} {f:?} {rec:?}");
    assert_eq!(r.outcome, Outcome::Success, "{:?}", r.events);
}

#[test]
fn cameras_render_the_scene() {
    let (mut env, _rig) = build(&cfg(TaskKind::Transfer, true)).unwrap();
    env.reset(0).unwrap();
    let mut frames = vec![Frame::default(); 3];
    let now = env.clock().now();
    env.cameras().capture(now, &mut frames).unwrap();
    assert_eq!(
        env.cameras().names(),
        ["overhead", "left_wrist", "right_wrist"]
    );
    for f in &frames {
        f.check().unwrap();
        assert_eq!((f.width, f.height), (160, 120));
        assert_eq!(f.time, now);
        // Not a blank image: many distinct colours.
        let mut seen = std::collections::HashSet::new();
        for px in f.rgb.chunks(3) {
            seen.insert([px[0] / 8, px[1] / 8, px[2] / 8]);
        }
        assert!(seen.len() > 8, "{} colours", seen.len());
    }
    assert_ne!(frames[0].rgb, frames[1].rgb);
    assert_ne!(frames[1].rgb, frames[2].rgb);
    // The overhead view looks across the table from behind the arms: the blue bin (left
    // arm's side, world +y) is in the left half of the image.
    let f = &frames[0];
    let blue = |p: &[u8]| p[2] as i32 > p[0] as i32 + 40 && p[2] as i32 > p[1] as i32 + 10;
    let (mut l, mut r) = (0, 0);
    for y in 0..f.height {
        for x in 0..f.width {
            let i = (y * f.width + x) * 3;
            if blue(&f.rgb[i..i + 3]) {
                if x < f.width / 2 {
                    l += 1
                } else {
                    r += 1
                }
            }
        }
    }
    assert!(l > 20 && l > 5 * r, "bin pixels left {l} right {r}");
}
