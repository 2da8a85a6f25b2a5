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

/// Every episode starts from the same state whatever the last one left: joints home and both
/// grippers (leaders and followers) open at 6 cm. Before, `reset` did not wait for the grippers,
/// and a released leader gripper sprang back to a stale target: the first episode of a process
/// started closed, later demonstrations half open, later policy rollouts fully open.
#[test]
fn every_episode_starts_from_the_same_state_whatever_came_before() {
    let start = |env: &mut SimEnv, rig: &mut SimRig| {
        env.reset(2).unwrap();
        let s = rig.cycle().clone();
        (s.positions, s.leader_positions)
    };
    let (mut env, mut rig) = build(&cfg(TaskKind::Transfer, false)).unwrap();
    let fresh = start(&mut env, &mut rig);
    // Another process: episode 0 first, then the operator's hand closes both grippers and
    // lets go.
    let (mut env, mut rig) = build(&cfg(TaskKind::Transfer, false)).unwrap();
    env.reset(0).unwrap();
    let hands = env.shared().borrow().hands.clone();
    let q = [0, 1].map(|s| env.shared().borrow().leaders[s].state().q);
    for _ in 0..200 {
        for s in 0..2 {
            hands[s].grab(q[s], 0.0);
        }
        rig.cycle();
        env.advance(sim::env::CYCLE);
    }
    for h in &hands {
        h.release();
    }
    let closed = rig.cycle().positions;
    assert!(closed[6] < 0.01 && closed[13] < 0.01, "{closed:?}");
    let after = start(&mut env, &mut rig);
    for (name, a, b) in [("follower", fresh.0, after.0), ("leader", fresh.1, after.1)] {
        for side in 0..2 {
            let g = 7 * side + 6;
            assert!(
                (a[g] - 0.06).abs() < 1e-3,
                "fresh {name} gripper {side}: {}",
                a[g]
            );
            assert!(
                (b[g] - 0.06).abs() < 1e-3,
                "{name} gripper {side} after others: {}",
                b[g]
            );
        }
        for i in 0..14 {
            assert!(
                (a[i] - b[i]).abs() < 2e-3,
                "{name} dim {i}: {} vs {}",
                a[i],
                b[i]
            );
        }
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

/// What each rig of `episodes` renders at its start, built, rendered and dropped in turn.
fn start_frames(episodes: &[u64]) -> Vec<Vec<Vec<u8>>> {
    let mut out = Vec::new();
    for &e in episodes {
        let (mut env, _rig) = build(&cfg(TaskKind::Transfer, true)).unwrap();
        env.reset(e).unwrap();
        let mut frames = vec![Frame::default(); 3];
        for _ in 0..5 {
            let now = env.clock().now();
            env.cameras().capture(now, &mut frames).unwrap();
        }
        out.push(frames.into_iter().map(|f| f.rgb).collect());
    }
    out
}

#[test]
fn rigs_on_two_threads_render_what_one_thread_renders() {
    // Parallel rollouts build, render and drop their rigs' GL contexts on several threads at
    // once (camera.rs serialises the GL calls; Mesa's llvmpipe crashes without it).
    let (a, b) = ([0u64, 2, 4, 6], [1u64, 3, 5, 7]);
    let (ra, rb) = (start_frames(&a), start_frames(&b));
    let (pa, pb) = std::thread::scope(|s| {
        let ta = s.spawn(|| start_frames(&a));
        let tb = s.spawn(|| start_frames(&b));
        (ta.join().unwrap(), tb.join().unwrap())
    });
    assert!(ra == pa && rb == pb, "frames rendered in parallel differ");
    // Different episodes are different scenes: the comparison can fail.
    assert_ne!(ra[0], rb[0]);
}

fn times(events: &[robot::environment::WorldEvent], kind: &str) -> Vec<Duration> {
    events
        .iter()
        .filter(|e| e.kind == kind)
        .map(|e| e.time)
        .collect()
}

#[test]
fn the_expert_packs_the_lidded_box_after_a_shift_during_lid_opening() {
    let mut c = cfg(TaskKind::LiddedBox, false);
    c.perturbation = PerturbationPlan::Always(PerturbationKind::BoxShift);
    let (mut env, mut rig) = build(&c).unwrap();
    env.reset(0).unwrap();
    let shared = env.shared();
    let mut ex = env.expert(ExpertMode::Demo);
    let limit = Duration::from_secs_f64(TaskKind::LiddedBox.time_limit_s());
    let r = run_episode(&mut env, &mut rig, &mut ex, limit, false);
    assert_eq!(r.outcome, Outcome::Success, "{:?}", r.events);
    let names: Vec<&str> = r
        .events
        .iter()
        .filter(|e| e.kind == "subtask")
        .map(|e| e.detail["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["open_lid", "place_first", "place_second", "close_lid"]
    );
    // The shift: 5 cm sideways while the lid was being opened (before it was open); the lid
    // fell shut (visible), and opening it at the box's new place recovered.
    let p = r.events.iter().find(|e| e.kind == "perturbation").unwrap();
    let from: Vec<f64> = serde_json::from_value(p.detail["from"].clone()).unwrap();
    let to: Vec<f64> = serde_json::from_value(p.detail["to"].clone()).unwrap();
    assert!((from[0] - to[0]).abs() < 1e-12);
    assert!(((to[1] - from[1]).abs() - 0.05).abs() < 1e-9);
    let open = times(&r.events, "subtask")[0];
    let (a, f, rec) = (
        p.time,
        times(&r.events, "failure_visible")[0],
        times(&r.events, "recovered")[0],
    );
    assert!(
        a < f && f < rec && rec == open,
        "{a:?} {f:?} {rec:?} {open:?}"
    );
    // At the end: both blocks inside the box, under a closed lid.
    let sh = shared.borrow();
    let t = sh.task.as_ref().unwrap();
    assert!(t.lid_angle(&sh.world).unwrap() < sim::task::LID_CLOSED);
    assert!((0..2).all(|i| t.in_place(&sh.world, i)));
}

/// The nominal demonstration of episode `e` and its executed actions.
fn nominal_actions(task: TaskKind, e: u64) -> Vec<[f32; 14]> {
    let (mut env, mut rig) = build(&cfg(task, false)).unwrap();
    env.reset(e).unwrap();
    let mut ex = env.expert(ExpertMode::Demo);
    let limit = Duration::from_secs_f64(task.time_limit_s());
    let r = run_episode(&mut env, &mut rig, &mut ex, limit, false);
    assert_eq!(r.outcome, Outcome::Success);
    assert_eq!(r.actions.len(), r.trace.len());
    r.actions
}

#[test]
fn an_open_loop_replay_of_the_demonstration_succeeds_nominally_and_fails_on_a_lowered_potato() {
    use robot::operator::SilentOperator;
    let actions = nominal_actions(TaskKind::Transfer, 0);
    let replay = |p: Option<PerturbationKind>| {
        let mut c = cfg(TaskKind::Transfer, false);
        c.perturbation = p.map_or(PerturbationPlan::None, PerturbationPlan::Always);
        let (mut env, mut rig) = build(&c).unwrap();
        env.reset(0).unwrap();
        sim::run::replay_episode(
            &mut env,
            &mut rig,
            &mut SilentOperator,
            &actions,
            Duration::from_secs(40),
        )
    };
    let nominal = replay(None);
    assert_eq!(nominal.outcome, Outcome::Success, "{:?}", nominal.events);
    // Policy authority throughout (nothing took over); the executed actions are the replayed
    // ones, interpolated at the 5 ms cycle where a 30 Hz step began.
    assert!(nominal.commands.is_empty());
    for (k, (a, b)) in nominal.actions.iter().zip(&actions).enumerate().take(300) {
        let next = actions[(k + 1).min(actions.len() - 1)];
        for i in 0..14 {
            let (lo, hi) = (b[i].min(next[i]) - 1e-6, b[i].max(next[i]) + 1e-6);
            assert!(
                (lo..=hi).contains(&a[i]),
                "step {k} dim {i}: {} not in {lo}..{hi}",
                a[i]
            );
        }
    }
    let low = replay(Some(PerturbationKind::LoweredObject));
    assert_ne!(low.outcome, Outcome::Success);
    assert_eq!(
        times(&low.events, "failure_visible").len(),
        1,
        "{:?}",
        low.events
    );
    assert!(times(&low.events, "subtask").is_empty(), "{:?}", low.events);
}

#[test]
fn the_human_observer_takes_over_a_reaction_after_the_failure_shows_and_hands_back_late() {
    // The replay carries the potato into the knock-out; the observer (reaction 0.5 s,
    // hand-back 1 s) takes over when the potato lies on the table, picks it up again, and
    // hands back once it is lifted (recovered) and its skill is finished.
    // Episode 2: the knocked potato lands on the right arm's side. (In episode 1 it lands in the
    // middle of the table since the episodes start with open grippers; the observer then picks
    // it up with the left arm, which is the handover itself, and finishes the task without
    // handing back, which is right too but not what this test looks at.)
    let ep = 2;
    let actions = nominal_actions(TaskKind::Transfer, ep);
    let mut c = cfg(TaskKind::Transfer, false);
    c.perturbation = PerturbationPlan::Always(PerturbationKind::KnockOut);
    let (mut env, mut rig) = build(&c).unwrap();
    env.reset(ep).unwrap();
    let delays = HumanDelays {
        reaction: Duration::from_millis(500),
        handback: Duration::from_millis(1000),
    };
    let mut ex = env.expert(ExpertMode::Human(delays));
    let start = env.clock().now();
    let r = sim::run::replay_episode(
        &mut env,
        &mut rig,
        &mut ex,
        &actions,
        Duration::from_secs(40),
    );
    let f = times(&r.events, "failure_visible")[0];
    let rec = times(&r.events, "recovered")[0];
    let cmd = |c: robot::operator::OperatorCommand| {
        r.commands
            .iter()
            .find(|(_, x)| *x == c)
            .map(|(t, _)| start + *t)
            .unwrap_or_else(|| panic!("no {c:?} in {:?}", r.commands))
    };
    let take = cmd(robot::operator::OperatorCommand::TakeOver);
    // The first 5 ms cycle at or after the failure + reaction.
    assert!(take >= f + delays.reaction, "{take:?} {f:?}");
    assert!(
        take < f + delays.reaction + Duration::from_millis(6),
        "{take:?} {f:?}"
    );
    let back = cmd(robot::operator::OperatorCommand::HandBack);
    assert!(f < rec && rec < back, "{f:?} {rec:?} {back:?}");
    assert!(back >= rec + delays.handback, "{back:?} {rec:?}");
    // Before the take-over the followers executed the replay; in between, the leaders.
    let k_take = ((take - start).as_secs_f64() * 30.0) as usize;
    assert_eq!(r.actions[k_take - 2], actions[k_take - 2]);
    // Exactly one take-over and one hand-back (nothing else became visible).
    assert_eq!(r.commands.len(), 2, "{:?}", r.commands);
}
