//! The rig on the virtual bus with simulated arms that answer like the firmware: connecting,
//! authority switching (bumpless, queue flushed), force reflection, every fault path ending in
//! hold-and-operator, and the safety limits. Expectations are measured at the simulated arms,
//! i.e. from what actually went over the bus, against limits computed by hand from the
//! configuration.

use robot::clock::Clock;
use robot::protocol::*;
use robot::rig::*;
use robot::safety::{FaultKind, SafetyConfig};
use robot::sim_arm::SimBimanual;
use std::sync::Arc;
use std::time::Duration;

const DT: Duration = Duration::from_millis(5);
/// The per-cycle bound the default SafetyConfig allows at 200 Hz: min(0.01 rad, 1.5 rad/s x
/// 5 ms) = 0.0075 rad, plus the wire's quantisation (0.001° = 1.75e-5 rad) on both ends.
const STEP: f64 = 0.0075 + 2.0 * 1.75e-5;

struct Bench {
    sim: SimBimanual,
    rig: PiperRig,
    /// Largest per-cycle change of the target each arm received, `[side][follower, leader]`.
    max_step: [[f64; 2]; 2],
    last_target: [[Option<[f64; 6]>; 2]; 2],
    watch_leader: bool,
}

impl Bench {
    fn new(fw: FirmwareVersion, cfg: RigConfig) -> Self {
        Self::with_sim(SimBimanual::new(fw), cfg)
    }

    fn with_sim(mut sim: SimBimanual, cfg: RigConfig) -> Self {
        let (l, r) = sim.take_host_ports().unwrap();
        let clock: Arc<dyn Clock> = Arc::new(sim.clock.clone());
        let rig = PiperRig::new(cfg, Box::new(l), Box::new(r), clock);
        Bench {
            sim,
            rig,
            max_step: [[0.0; 2]; 2],
            last_target: [[None; 2]; 2],
            watch_leader: false,
        }
    }

    /// One control period: the arms run to now, then the rig cycles; then measure what each
    /// arm was told.
    fn tick(&mut self) -> RigState {
        self.sim.step(DT);
        let st = self.rig.cycle().clone();
        for s in 0..2 {
            for a in 0..2 {
                let arm = &self.sim.arms[s][a];
                let st = arm.state();
                let position_mode =
                    st.enabled && st.teach == TeachCtrl::Off && st.mit_flag != MitFlag::Mit;
                if a == 1 && !self.watch_leader || !position_mode {
                    self.last_target[s][a] = None;
                    continue;
                }
                if let Some(prev) = self.last_target[s][a] {
                    for j in 0..6 {
                        let d = (st.target[j] - prev[j]).abs();
                        self.max_step[s][a] = self.max_step[s][a].max(d);
                    }
                }
                self.last_target[s][a] = Some(st.target);
            }
        }
        st
    }

    fn run(&mut self, n: usize) -> RigState {
        let mut st = self.tick();
        for _ in 1..n {
            st = self.tick();
        }
        st
    }

    fn until_ready(&mut self) {
        for _ in 0..400 {
            if self.tick().ready {
                return;
            }
        }
        panic!("rig not ready after 2 s: {:?}", self.rig.take_faults());
    }

    fn follower_q(&self, side: usize) -> [f64; 6] {
        self.sim.arms[side][0].state().q
    }
}

fn action(left: [f64; 6], lg: f64, right: [f64; 6], rg: f64) -> [f32; 14] {
    let mut a = [0.0f32; 14];
    for j in 0..6 {
        a[j] = left[j] as f32;
        a[7 + j] = right[j] as f32;
    }
    a[6] = lg as f32;
    a[13] = rg as f32;
    a
}

fn fw186() -> FirmwareVersion {
    FirmwareVersion::new(1, 8, 6)
}

#[test]
fn connects_reads_firmware_and_enables_with_confirmation() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    b.run(2); // the frames of the last cycle reach the arms in the next step
    for s in 0..2 {
        let d = b.rig.driver(s).unwrap();
        assert_eq!(d.firmware(), Some(fw186()));
        assert!(b.sim.arms[s][0].state().enabled && b.sim.arms[s][1].state().enabled);
    }
    assert!(b.rig.take_faults().is_empty());
    let st = b.rig.state();
    assert_eq!(
        st.authority,
        Authority::Operator,
        "a rig starts under operator authority"
    );
    // Leaders backdrivable in drag-teach (no force reflection configured).
    assert_eq!(b.sim.arms[0][1].state().teach, TeachCtrl::StartRecord);
    // The state is the followers' measured joints, 28 values.
    let obs = st.observation();
    let q = b.follower_q(1);
    for j in 0..6 {
        assert!((f64::from(obs[7 + j]) - q[j]).abs() < 1e-3);
    }
    assert_eq!(obs.len(), 28);
}

#[test]
fn operator_authority_follower_tracks_its_leader_within_the_step_limit() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    let pose = [0.6, 1.2, -1.0, 0.4, -0.5, 1.0];
    b.sim.arms[0][1].hand().grab(pose, 0.04);
    b.run(600);
    let q = b.follower_q(0);
    for j in 0..6 {
        assert!(
            (q[j] - pose[j]).abs() < 2e-3,
            "joint {j}: {} vs {}",
            q[j],
            pose[j]
        );
    }
    assert!((b.sim.arms[0][0].state().gripper - 0.04).abs() < 1e-3);
    assert!(
        b.max_step[0][0] <= STEP,
        "follower step {} > {STEP}",
        b.max_step[0][0]
    );
    // The right side's leader was not moved: its follower stays put.
    assert!(b.max_step[1][0] <= STEP);
}

#[test]
fn policy_commands_go_to_followers_and_leaders_alike() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    b.rig.set_authority(Authority::Policy).unwrap();
    b.watch_leader = true;
    let goal_l = [0.3, 1.0, -0.8, 0.2, 0.4, -0.5];
    let goal_r = [-0.3, 0.9, -0.6, -0.2, -0.4, 0.5];
    for _ in 0..400 {
        b.rig
            .submit_policy(&[action(goal_l, 0.03, goal_r, 0.05)], QueueMode::Append)
            .unwrap();
        b.tick();
    }
    for (s, goal) in [(0, goal_l), (1, goal_r)] {
        for a in 0..2 {
            let st = b.sim.arms[s][a].state();
            for j in 0..6 {
                assert!(
                    (st.q[j] - goal[j]).abs() < 2e-3,
                    "side {s} arm {a} joint {j}"
                );
            }
            assert!(
                b.max_step[s][a] <= STEP,
                "side {s} arm {a}: {}",
                b.max_step[s][a]
            );
        }
    }
    assert!((b.sim.arms[1][1].state().gripper - 0.05).abs() < 1e-3);
}

#[test]
fn switching_is_bumpless_both_ways_and_flushes_the_queue() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    b.rig.set_authority(Authority::Policy).unwrap();
    b.watch_leader = true;
    let far = [1.5, 2.0, -2.0, 1.0, 0.8, 1.5];
    for _ in 0..100 {
        b.rig
            .submit_policy(&[action(far, 0.0, far, 0.0)], QueueMode::Append)
            .unwrap();
        b.tick();
    }
    // Mid-motion, a chunk is queued and the operator takes over with the leader held far away.
    let stale_goal = [-1.5, 0.2, -0.2, -1.0, -0.8, -1.5];
    let queued = b
        .rig
        .submit_policy(
            &vec![action(stale_goal, 0.0, stale_goal, 0.0); 50],
            QueueMode::Replace,
        )
        .unwrap();
    assert_eq!(queued, 50);
    b.rig.set_authority(Authority::Operator).unwrap();
    b.watch_leader = false;
    let pose = [0.0, 0.8, -0.4, 0.0, 0.0, 0.0];
    b.sim.arms[0][1].hand().grab(pose, 0.0);
    let st = b.run(400);
    assert_eq!(st.queued, 0, "queue dropped when the operator took over");
    assert_eq!(
        b.rig
            .submit_policy(
                &[action(stale_goal, 0.0, stale_goal, 0.0)],
                QueueMode::Append
            )
            .unwrap(),
        0,
        "no queuing under operator authority"
    );
    b.sim.arms[0][1].hand().release();
    let before = b.follower_q(0);
    // Back to the policy: the first command is where the follower is, then a new goal.
    b.rig.set_authority(Authority::Policy).unwrap();
    b.watch_leader = true;
    let goal = [0.2, 1.0, -0.5, 0.1, 0.1, 0.1];
    for _ in 0..300 {
        b.rig
            .submit_policy(&[action(goal, 0.0, goal, 0.0)], QueueMode::Append)
            .unwrap();
        let st = b.tick();
        assert_eq!(st.authority, Authority::Policy, "{:?}", st.faults);
    }
    // The stale chunk never ran: the follower never went toward it.
    for j in 0..6 {
        assert!((b.follower_q(0)[j] - goal[j]).abs() < 2e-3);
        assert!((before[j] - pose[j]).abs() < 2e-3);
    }
    for s in 0..2 {
        for a in 0..2 {
            assert!(
                b.max_step[s][a] <= STEP,
                "side {s} arm {a}: {} > {STEP}",
                b.max_step[s][a]
            );
        }
    }
}

#[test]
fn policy_silence_ends_in_hold_and_operator() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    b.rig.set_authority(Authority::Policy).unwrap();
    let goal = [0.1, 0.7, -0.6, 0.0, 0.3, 0.0];
    b.rig
        .submit_policy(&vec![action(goal, 0.0, goal, 0.0); 10], QueueMode::Append)
        .unwrap();
    let t0 = b.sim.clock.now();
    let mut fault_at = None;
    for _ in 0..60 {
        let st = b.tick();
        if let Some(f) = st
            .faults
            .iter()
            .find(|f| matches!(f.kind, FaultKind::PolicyStale { .. }))
        {
            fault_at = Some(f.time);
            assert_eq!(st.authority, Authority::Operator);
            break;
        }
    }
    // 10 actions last 50 ms, then the 100 ms watchdog: the fault comes 150..160 ms in.
    let at = fault_at.expect("PolicyStale fault") - t0;
    assert!(
        at >= Duration::from_millis(150) && at <= Duration::from_millis(160),
        "{at:?}"
    );
    // Hold: the followers stay where they were, the leaders (now backdrivable) too.
    let q = b.follower_q(0);
    b.run(100);
    for j in 0..6 {
        assert!((b.follower_q(0)[j] - q[j]).abs() < 5e-3);
    }
    assert!(b
        .rig
        .take_faults()
        .iter()
        .any(|f| matches!(f.kind, FaultKind::PolicyStale { .. })));
}

#[test]
fn stale_follower_feedback_ends_in_hold_and_operator() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    b.rig.set_authority(Authority::Policy).unwrap();
    let goal = [0.4, 1.0, -0.6, 0.0, 0.3, 0.0];
    for _ in 0..20 {
        b.rig
            .submit_policy(&[action(goal, 0.0, goal, 0.0)], QueueMode::Append)
            .unwrap();
        b.tick();
    }
    // Pull the right follower's cable.
    b.sim.arms[1][0].set_connected(false);
    let t0 = b.sim.clock.now();
    let mut got = None;
    for _ in 0..60 {
        b.rig
            .submit_policy(&[action(goal, 0.0, goal, 0.0)], QueueMode::Append)
            .unwrap();
        let st = b.tick();
        if let Some(f) = st
            .faults
            .iter()
            .find(|f| matches!(f.kind, FaultKind::FeedbackStale { .. }))
        {
            got = Some((f.clone(), st.authority));
            break;
        }
    }
    let (f, auth) = got.expect("FeedbackStale fault");
    assert_eq!(f.source, "right/follower");
    assert_eq!(auth, Authority::Operator);
    let after = f.time - t0;
    assert!(
        after > Duration::from_millis(100) && after <= Duration::from_millis(110),
        "{after:?}"
    );
    assert!(
        b.rig.set_authority(Authority::Policy).is_err(),
        "no policy while feedback is stale"
    );
    // The left side keeps working under the operator; the right follower's target is held.
    let held = b
        .rig
        .driver(1)
        .unwrap()
        .target(0)
        .map(|t| *t.joints())
        .unwrap();
    b.run(50);
    assert_eq!(
        b.rig.driver(1).unwrap().target(0).map(|t| *t.joints()),
        Some(held)
    );
    // Plug it back: it is fresh again and the policy may take over.
    b.sim.arms[1][0].set_connected(true);
    b.run(10);
    b.rig.set_authority(Authority::Policy).unwrap();
}

#[test]
fn stale_leader_under_operator_holds_the_follower() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    b.sim.arms[0][1]
        .hand()
        .grab([0.3, 0.8, -0.5, 0.0, 0.3, 0.0], 0.0);
    b.run(20);
    b.sim.arms[0][1].set_connected(false);
    let st = b.run(30);
    assert_eq!(st.authority, Authority::Operator);
    let faults = b.rig.take_faults();
    assert!(faults
        .iter()
        .any(|f| f.source == "left/leader" && matches!(f.kind, FaultKind::FeedbackStale { .. })));
    let held = b
        .rig
        .driver(0)
        .unwrap()
        .target(0)
        .map(|t| *t.joints())
        .unwrap();
    b.run(100);
    assert_eq!(
        b.rig.driver(0).unwrap().target(0).map(|t| *t.joints()),
        Some(held),
        "follower held while its leader is silent"
    );
    for j in 0..6 {
        assert!((b.follower_q(0)[j] - held[j]).abs() < 1e-4);
    }
}

#[test]
fn emergency_stop_latches_and_resume_re_enables() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    b.rig.set_authority(Authority::Policy).unwrap();
    b.rig.emergency_stop().unwrap();
    b.run(2);
    for s in 0..2 {
        for a in 0..2 {
            assert_eq!(
                b.sim.arms[s][a].state().status,
                ArmStatusCode::EmergencyStop,
                "side {s} arm {a}"
            );
        }
    }
    assert_eq!(b.rig.authority(), Authority::Operator);
    assert!(matches!(
        b.rig.set_authority(Authority::Policy),
        Err(RigError::EStopped)
    ));
    assert_eq!(
        b.rig
            .submit_policy(&[[0.0; 14]], QueueMode::Append)
            .unwrap(),
        0
    );
    assert!(b
        .rig
        .take_faults()
        .iter()
        .any(|f| f.kind == FaultKind::EmergencyStop));
    b.rig.resume().unwrap();
    b.until_ready();
    assert_eq!(b.sim.arms[0][0].state().status, ArmStatusCode::Normal);
    b.rig.set_authority(Authority::Policy).unwrap();
}

#[test]
fn bad_policy_actions_are_refused() {
    let mut b = Bench::new(fw186(), RigConfig::default());
    b.until_ready();
    b.rig.set_authority(Authority::Policy).unwrap();
    let mut a = [0.5f32; 14];
    a[9] = f32::NAN;
    assert!(matches!(
        b.rig.submit_policy(&[[0.5; 14], a], QueueMode::Append),
        Err(RigError::InvalidAction {
            index: 1,
            dim: 9,
            ..
        })
    ));
    assert_eq!(
        b.rig.cycle().queued,
        0,
        "nothing of a refused batch is queued"
    );
}

#[test]
fn joint_limits_come_from_the_arm_and_are_never_exceeded() {
    // The left follower's flash holds a narrower J1 range than the documented table.
    let sim = SimBimanual::with(fw186(), |side, leader, c| {
        if side == 0 && !leader {
            c.joint_limits[0] = (-1.0, 1.0);
        }
    });
    let mut b = Bench::with_sim(sim, RigConfig::default());
    b.until_ready();
    let lim = b.rig.driver(0).unwrap().limits(0).unwrap().joints;
    let margin = SafetyConfig::default().limit_margin_rad;
    assert!(
        (lim[0].1 - (1.0 - margin)).abs() < 1e-3,
        "read back over 0x473: {lim:?}"
    );
    b.rig.set_authority(Authority::Policy).unwrap();
    let beyond = [3.0, 3.5, 0.5, 2.5, 2.0, 3.0];
    for _ in 0..800 {
        b.rig
            .submit_policy(&[action(beyond, 0.2, beyond, 0.2)], QueueMode::Append)
            .unwrap();
        b.tick();
    }
    let st = b.sim.arms[0][0].state();
    assert_eq!(
        st.status,
        ArmStatusCode::Normal,
        "no target ever exceeded the arm's limits"
    );
    assert!((st.q[0] - (1.0 - margin)).abs() < 2e-3, "{}", st.q[0]);
    assert!(st.q[1] <= std::f64::consts::PI - margin + 1e-3 && st.q[2] <= -margin + 1e-3);
    assert!(st.gripper <= 0.07 + 1e-6);
}

fn reflection_cfg() -> RigConfig {
    RigConfig {
        force_reflection: Some(ForceReflection {
            gain: [0.5; 6],
            cap: [2.0; 6],
            kd: 0.4,
        }),
        ..RigConfig::default()
    }
}

#[test]
fn force_reflection_feeds_follower_torque_to_the_leader() {
    for fw in [
        FirmwareVersion::new(1, 8, 6),
        FirmwareVersion::new(1, 8, 8),
        FirmwareVersion::new(1, 8, 2),
    ] {
        let mut b = Bench::new(fw, reflection_cfg());
        b.until_ready();
        let st = b.run(10);
        assert!(st.force_reflection, "{fw}");
        let leader = b.sim.arms[0][1].state();
        assert_eq!(
            leader.move_mode,
            fw.mit_move_mode(),
            "{fw}: MIT mode code on 0x161"
        );
        assert!(leader.mit_commands > 0);
        // Contact on the follower: the world pushes joints 2 and 5.
        b.sim.arms[0][0]
            .external_torque()
            .set([0.0, -3.0, 0.0, 0.0, 1.5, 0.0]);
        b.run(20);
        let tau = b.sim.arms[0][0].state().torque;
        let got = b.sim.arms[0][1].state().last_mit_torque;
        for j in 0..6u8 {
            let ju = usize::from(j);
            // Expected by hand: clamp(0.5 * tau, +-2), then the firmware's torque scaling, as
            // the simulated leader's firmware decoded it from the MIT frame.
            let want = (0.5 * tau[ju]).clamp(-2.0, 2.0) * fw.mit_torque_factor(j + 1);
            let q = 2.0 * fw.mit_format().torque().max / f64::from(fw.mit_format().torque().top());
            // Tolerance: one torque code, plus the follower torque moving during the one cycle
            // by which the reflected value lags.
            assert!(
                (got[ju] - want).abs() <= q + 0.03,
                "{fw} joint {}: {} vs {}",
                j + 1,
                got[ju],
                want
            );
        }
        assert!(
            tau[1] > 4.0 && got[1].abs() > 0.9 * 2.0 * fw.mit_torque_factor(2),
            "{fw}: the cap binds on J2"
        );
    }
}

#[test]
fn force_reflection_is_refused_on_firmware_without_usable_mit() {
    // V1.7-2 has MIT with flipped signs on J1, J2, J4, J6: the crate will not drive it.
    let mut b = Bench::new(FirmwareVersion::new(1, 7, 2), reflection_cfg());
    b.until_ready();
    let st = b.run(10);
    assert!(!st.force_reflection);
    let leader = b.sim.arms[0][1].state();
    assert_eq!(leader.mit_commands, 0, "no MIT frame reached a leader");
    assert_eq!(
        leader.teach,
        TeachCtrl::StartRecord,
        "leaders fall back to drag-teach"
    );
}
