//! The intervention loop on the in-process bus: simulated PiPER firmware arms under the real
//! driver, safety layer and rig; rendered cameras; the scripted policy; the real monitor over a
//! memory of reference demonstrations. Expectations come from the SPEC's schedule worked by
//! hand, from what went over the bus, and from the loop's own tallies against its records.

use engine::memory::Memory;
use engine::monitor::{Mode, ModeThresholds, Monitor, Thresholds};
use engine::retrieval::{CpuBackend, CpuOptions};
use robot::operator::{OperatorCommand, OperatorInput, ScriptedOperator, SilentOperator};
use robot::rig::{Authority, PiperRig};
use runtime::config::DeployConfig;
use runtime::episode::{EpisodeSummary, Loop, Parts};
use runtime::record::*;
use runtime::testkit::{self, BenchEnvironment, Knobs};
use std::sync::Arc;
use std::time::Duration;

const HORIZON: usize = 20;

fn memory() -> Arc<Memory> {
    testkit::memory()
}

fn config(extra: &str) -> DeployConfig {
    testkit::config(extra)
}

struct Run {
    records: Vec<Record>,
    summary: EpisodeSummary,
}

fn run(
    cfg: DeployConfig,
    thresholds: Thresholds,
    knobs: Knobs,
    operator: &mut dyn OperatorInput,
    setup: impl FnOnce(&mut BenchEnvironment, &mut PiperRig),
) -> Run {
    let sink = MemorySink::default();
    let summary = run_into(
        cfg,
        thresholds,
        knobs,
        operator,
        setup,
        Box::new(sink.clone()),
    );
    let records = sink.records.lock().unwrap().clone();
    Run { records, summary }
}

fn run_into(
    cfg: DeployConfig,
    thresholds: Thresholds,
    knobs: Knobs,
    operator: &mut dyn OperatorInput,
    setup: impl FnOnce(&mut BenchEnvironment, &mut PiperRig),
    sink: Box<dyn RecordSink>,
) -> EpisodeSummary {
    let deployed = testkit::deployed(&cfg, memory(), thresholds, knobs, HORIZON);
    let (mut env, mut rig) = BenchEnvironment::new();
    setup(&mut env, &mut rig);
    let mut lp = Loop::new(cfg, Some(deployed), sink, true);
    let mut parts = Parts {
        env: &mut env,
        rig: &mut rig,
        operator,
    };
    let summary = lp.run_episode(&mut parts, 0).unwrap();
    lp.finish().unwrap();
    summary
}

/// Policy mode accepts everything, operator mode nothing: once the operator has control it
/// keeps it (fault tests).
fn sticky() -> Thresholds {
    let always = ModeThresholds {
        visual_support: -1.0,
        action_risk: 1e9,
        samples: 0,
    };
    let never = ModeThresholds {
        visual_support: 2.0,
        action_risk: -1.0,
        samples: 0,
    };
    Thresholds {
        policy: always,
        operator: never,
    }
}

fn loose() -> Thresholds {
    let t = ModeThresholds {
        visual_support: -1.0,
        action_risk: 1e9,
        samples: 0,
    };
    Thresholds {
        policy: t,
        operator: t,
    }
}

/// The records of one kind, in order.
fn pick<'a, T: ?Sized>(r: &'a Run, f: impl Fn(&'a Record) -> Option<&'a T>) -> Vec<&'a T> {
    r.records.iter().filter_map(f).collect()
}

fn evaluations(r: &Run) -> Vec<&EvaluationRecord> {
    pick(r, |r| match r {
        Record::Evaluation(e) => Some(&**e),
        _ => None,
    })
}

fn steps(r: &Run) -> Vec<&StepRecord> {
    pick(r, |r| match r {
        Record::Step(s) => Some(s),
        _ => None,
    })
}

fn proposals(r: &Run) -> Vec<&ProposalRecord> {
    pick(r, |r| match r {
        Record::Proposal(p) => Some(&**p),
        _ => None,
    })
}

fn faults(r: &Run) -> Vec<&FaultRecord> {
    pick(r, |r| match r {
        Record::Fault(f) => Some(f),
        _ => None,
    })
}

fn authority_changes(r: &Run) -> Vec<(u64, Authority, String)> {
    r.records
        .iter()
        .filter_map(|r| match r {
            Record::Authority(a) if !a.cause.starts_with("episode_") => {
                Some((a.step, a.to, a.cause.clone()))
            }
            _ => None,
        })
        .collect()
}

fn commands(r: &Run) -> Vec<&CommandRecord> {
    pick(r, |r| match r {
        Record::Command(c) => Some(c),
        _ => None,
    })
}

/// The per-cycle bound of the default safety config at 200 Hz (min(0.01 rad, 1.5 rad/s x
/// 5 ms) = 0.0075 rad) plus the wire's quantisation on both ends.
const STEP_LIMIT: f32 = 0.0075 + 2.0 * 1.75e-5;

/// Largest change of any follower joint target between consecutive cycles.
fn largest_target_step(r: &Run) -> f32 {
    commands(r)
        .windows(2)
        .map(|w| {
            (0..14)
                .filter(|i| i % 7 != 6)
                .map(|i| (w[1].targets[i] - w[0].targets[i]).abs())
                .fold(0.0, f32::max)
        })
        .fold(0.0, f32::max)
}

/// Operator input that also turns the policy's knobs at episode times.
struct Script {
    at: Vec<(Duration, Box<dyn FnMut()>)>,
    commands: ScriptedOperator,
}

impl OperatorInput for Script {
    fn poll(&mut self, view: &robot::operator::OperatorView, out: &mut Vec<OperatorCommand>) {
        self.at.retain_mut(|(t, f)| {
            if view.episode_time >= *t {
                f();
                false
            } else {
                true
            }
        });
        self.commands.poll(view, out);
    }
}

fn script(at: Vec<(f64, Box<dyn FnMut()>)>, commands: Vec<(f64, OperatorCommand)>) -> Script {
    Script {
        at: at
            .into_iter()
            .map(|(t, f)| (Duration::from_secs_f64(t), f))
            .collect(),
        commands: ScriptedOperator::new(
            commands
                .into_iter()
                .map(|(t, c)| (Duration::from_secs_f64(t), c))
                .collect(),
        ),
    }
}

/// Thresholds calibrated (SPEC section 7) on two held-out demonstrations at other speeds.
fn calibrated(cfg: &DeployConfig) -> Thresholds {
    let memory = memory();
    let backend = CpuBackend::new(memory, CpuOptions::default()).unwrap();
    let mut monitor =
        Monitor::new(Box::new(backend), &cfg.engine.monitor, None, Mode::Policy).unwrap();
    let cal: Vec<_> = [0.95, 1.05]
        .iter()
        .enumerate()
        .map(|(i, &s)| testkit::demonstration(&format!("cal{i}"), 300, s, HORIZON))
        .collect();
    engine::calibration::calibrate(&mut monitor, &cfg.engine, &cal, &mut |_, _| {}).unwrap()
}

#[test]
fn policy_mode_follows_the_specs_schedule() {
    // 6 s at 30 Hz: steps 0..=180. Warm-up round(1.0 * 30) = 30, stride_pol = round(30 / 5)
    // = 6: evaluations at 30, 36, ..., 180; chunks every 6 steps from step 0.
    let cfg = config("[runtime]\ntime_limit_s = 6.0\n");
    let r = run(
        cfg,
        loose(),
        Knobs::default(),
        &mut SilentOperator,
        |_, _| {},
    );
    let frames: Vec<u64> = evaluations(&r).iter().map(|e| e.frame).collect();
    assert_eq!(frames, (30..=180).step_by(6).collect::<Vec<_>>());
    let asked: Vec<u64> = proposals(&r).iter().map(|p| p.step).collect();
    assert_eq!(asked, (0..=180).step_by(6).collect::<Vec<_>>());
    assert!(proposals(&r).iter().all(|p| !p.background));
    assert!(evaluations(&r)
        .iter()
        .all(|e| e.accepted && e.mode == Mode::Policy));
    // The last was still in flight when the episode ended: recorded, not acted on.
    let ev = evaluations(&r);
    assert!(ev[..ev.len() - 1].iter().all(|e| e.applied));
    // One step record per step, each under the policy, each executing an action of a chunk.
    let st = steps(&r);
    assert_eq!(
        st.iter().map(|s| s.step).collect::<Vec<_>>(),
        (0..st.len() as u64).collect::<Vec<_>>()
    );
    assert!(st.iter().all(|s| s.authority == Authority::Policy));
    assert!(
        st.iter().skip(1).all(|s| s.proposal.is_some()),
        "step 0 holds until its chunk"
    );
    // The loop's tally is what it recorded.
    let end = &r.summary.end;
    assert_eq!(end.stats.evaluations, frames.len() as u64);
    assert_eq!(end.stats.proposals, asked.len() as u64);
    assert_eq!(end.steps, st.len() as u64);
    assert_eq!(end.outcome, robot::operator::Outcome::Timeout);
    assert_eq!(commands(&r).len() as u64, end.stats.cycles);
    // Executed actions come from the chunk of the right step: action k of the chunk computed
    // at step t is executed at step t + k.
    for s in st.iter().skip(1) {
        let p = proposals(&r)
            .into_iter()
            .find(|p| Some(p.id) == s.proposal)
            .unwrap();
        let k = (s.step - p.step) as usize;
        assert!(k < 6, "a chunk is replaced every 6 steps");
        assert_eq!(s.action, p.actions[k * 14..(k + 1) * 14].to_vec());
    }
    assert!(largest_target_step(&r) <= STEP_LIMIT);
}

/// `chunk_mode = "append"` with `actions_per_chunk = 12`: the monitor still evaluates on the
/// SPEC's 5 Hz schedule (a proposal every 6 steps), but a newer proposal waits until the chunk
/// in force has run 12 actions; in `replace` mode (the test above) each runs 6. The policies
/// trained on the simulator need this (BENCHMARKS.md, training: ACT 0/20 replaced, 10/20
/// appended).
#[test]
fn append_mode_runs_actions_per_chunk_actions_while_evaluating_at_5_hz() {
    let cfg = config(
        "[runtime]
time_limit_s = 6.0
actions_per_chunk = 12
chunk_mode = \"append\"\n",
    );
    let r = run(
        cfg,
        loose(),
        Knobs::default(),
        &mut SilentOperator,
        |_, _| {},
    );
    let frames: Vec<u64> = evaluations(&r).iter().map(|e| e.frame).collect();
    assert_eq!(frames, (30..=180).step_by(6).collect::<Vec<_>>());
    let st = steps(&r);
    assert!(st.iter().skip(1).all(|s| s.proposal.is_some()));
    // Every executed action is action (step - t) of the chunk computed at t, as in replace mode.
    let mut runs: Vec<(u64, usize)> = Vec::new();
    for s in st.iter().skip(1) {
        let p = proposals(&r)
            .into_iter()
            .find(|p| Some(p.id) == s.proposal)
            .unwrap();
        let k = (s.step - p.step) as usize;
        assert!(k < HORIZON, "action {k} of a {HORIZON}-action chunk");
        // Each chunk is the newest proposal there was when it took over (at most one
        // evaluation stride older than the 12 actions it runs).
        assert!(
            k < 12 + 6,
            "step {} runs a chunk of step {}",
            s.step,
            p.step
        );
        assert_eq!(s.action, p.actions[k * 14..(k + 1) * 14].to_vec());
        match runs.last_mut() {
            Some((id, n)) if *id == p.id => *n += 1,
            _ => runs.push((p.id, 1)),
        }
    }
    // Chunks take over every 12 steps (the first and the last run may be shorter), not at
    // every 6-step evaluation.
    let inner = &runs[1..runs.len() - 1];
    assert!(!inner.is_empty());
    assert!(
        inner.iter().all(|&(_, n)| n == 12),
        "runs of one chunk: {:?}",
        runs.iter().map(|r| r.1).collect::<Vec<_>>()
    );
}

/// `chunk_mode = "ensemble"` (ACT's temporal ensembling): every executed action is the
/// weighted mean, worked here in f64 from the recorded proposals, of what every chunk
/// computed so far and still covering the step proposes for it, the `i`-th oldest weighted
/// `exp(-0.5 i)`. Proposals come every 6 steps (the 5 Hz evaluations) and cover 20 steps, so
/// most steps mix three or four chunks.
#[test]
fn ensemble_mode_executes_the_weighted_mean_of_the_chunks_covering_each_step() {
    let cfg = config(
        "[runtime]
time_limit_s = 4.0
chunk_mode = \"ensemble\"
ensemble_decay = 0.5\n",
    );
    // A policy whose proposals differ from one to the next: a bias on the first joint that
    // grows by 0.01 rad every 0.2 s from 1 s on (one step of it per proposal).
    let knobs = Knobs::default();
    let at: Vec<(f64, Box<dyn FnMut()>)> = (0..10)
        .map(|i| {
            let k = knobs.clone();
            let f: Box<dyn FnMut()> =
                Box::new(move || k.set(|s| s.bias[0] = 0.01 * (i + 1) as f32));
            (1.0 + 0.2 * i as f64, f)
        })
        .collect();
    let mut op = script(at, vec![]);
    let r = run(cfg, loose(), knobs, &mut op, |_, _| {});
    let props = proposals(&r);
    let st = steps(&r);
    let mut mixed = 0;
    for s in st.iter().skip(1) {
        // The chunks there were at this step (computed at or before it), oldest first.
        let covering: Vec<_> = props
            .iter()
            .filter(|p| p.step <= s.step && s.step - p.step < HORIZON as u64)
            .collect();
        assert!(!covering.is_empty(), "step {}", s.step);
        // The step names the newest chunk.
        assert_eq!(s.proposal, Some(covering.last().unwrap().id));
        let mut want = [0.0f64; 14];
        let mut total = 0.0;
        for (i, p) in covering.iter().enumerate() {
            let w = (-0.5 * i as f64).exp();
            let k = (s.step - p.step) as usize;
            for (d, v) in want.iter_mut().enumerate() {
                *v += w * f64::from(p.actions[k * 14 + d]);
            }
            total += w;
        }
        for (d, v) in want.iter().enumerate() {
            let got = f64::from(s.action[d]);
            assert!(
                (got - v / total).abs() < 1e-5,
                "step {} dim {d}: {got} against {}",
                s.step,
                v / total
            );
        }
        // Steps where the chunks disagree, so the mean is not any one of them.
        let k0 = (s.step - covering[0].step) as usize;
        let newest = covering.last().unwrap();
        let kn = (s.step - newest.step) as usize;
        if covering.len() >= 3
            && (0..14).any(|d| {
                (covering[0].actions[k0 * 14 + d] - newest.actions[kn * 14 + d]).abs() > 1e-4
            })
        {
            mixed += 1;
        }
    }
    assert!(
        mixed > 20,
        "only {mixed} steps mix three or more differing chunks"
    );
}

#[test]
fn operator_mode_evaluates_background_proposals_every_step() {
    // stride_op = round(30 / 30) = 1, first evaluation at step 0; nothing the policy proposes
    // reaches the rig.
    let cfg = config("[runtime]\ntime_limit_s = 2.0\nstart = \"operator\"\n");
    let r = run(
        cfg,
        loose(),
        Knobs::default(),
        &mut SilentOperator,
        |_, _| {},
    );
    let frames: Vec<u64> = evaluations(&r).iter().map(|e| e.frame).collect();
    // Loose thresholds accept every proposal: after L_op = 2 accepted evaluations (steps 0
    // and 1) authority returns to the policy, which then evaluates at 1 + 6, 13, ...
    assert_eq!(&frames[..2], &[0, 1]);
    // Without latency the deciding evaluation at step 1 already hands step 1 to the policy.
    assert!(proposals(&r)[..2].iter().all(|p| p.background));
    let e1 = evaluations(&r)[1];
    assert!(e1.switched && e1.authority == Mode::Policy);
    assert_eq!(&frames[2..], &(7..=60).step_by(6).collect::<Vec<_>>()[..]);
    assert_eq!(
        authority_changes(&r),
        vec![(1, Authority::Policy, "monitor".to_string())]
    );
    // No command was submitted under the operator.
    let cmds = commands(&r);
    let first_policy = cmds
        .iter()
        .position(|c| c.authority == Authority::Policy)
        .unwrap();
    assert!(cmds[..first_policy].iter().all(|c| c.submitted.is_none()));
}

#[test]
fn operator_mode_waits_with_rejected_background_proposals() {
    // Thresholds that reject everything keep the operator in control; every step is evaluated.
    let cfg = config("[runtime]\ntime_limit_s = 1.0\nstart = \"operator\"\n");
    let never = ModeThresholds {
        visual_support: 2.0,
        action_risk: -1.0,
        samples: 0,
    };
    let th = Thresholds {
        policy: never,
        operator: never,
    };
    let r = run(cfg, th, Knobs::default(), &mut SilentOperator, |_, _| {});
    let frames: Vec<u64> = evaluations(&r).iter().map(|e| e.frame).collect();
    assert_eq!(frames, (0..=30).collect::<Vec<_>>());
    assert!(evaluations(&r)
        .iter()
        .all(|e| !e.accepted && e.counter == 0));
    assert!(steps(&r).iter().all(|s| s.authority == Authority::Operator));
    assert_eq!(r.summary.end.stats.operator_steps, steps(&r).len() as u64);
}

#[test]
fn late_proposals_are_aligned_by_time() {
    // Proposals take 0.1 s (3 steps) of simulated time: the chunk computed at step t arrives
    // at t + 3 and its actions 0..3 are skipped; every executed action is the one the chunk
    // planned for that step.
    let cfg = config("[runtime]\ntime_limit_s = 3.0\nsimulated_latency_s = 0.1\n");
    let r = run(
        cfg,
        loose(),
        Knobs::default(),
        &mut SilentOperator,
        |_, _| {},
    );
    let e = evaluations(&r);
    assert!(!e.is_empty());
    assert!(
        e[..e.len() - 1].iter().all(|e| e.late_steps == 3),
        "{:?}",
        e.iter().map(|e| e.late_steps).collect::<Vec<_>>()
    );
    let p = proposals(&r);
    for p in &p[..p.len() - 1] {
        assert!(
            (p.latency.as_secs_f64() - 0.1).abs() < 0.006,
            "{:?}",
            p.latency
        );
    }
    let st = steps(&r);
    // Steps 0..3 hold (no chunk yet); afterwards every step runs action (step - t) of its chunk.
    assert!(st[..3].iter().all(|s| s.proposal.is_none()));
    for s in &st[3..] {
        let p = proposals(&r)
            .into_iter()
            .find(|p| Some(p.id) == s.proposal)
            .unwrap();
        let k = (s.step - p.step) as usize;
        assert!((3..9).contains(&k), "action {k} of its chunk");
        assert_eq!(s.action, p.actions[k * 14..(k + 1) * 14].to_vec());
    }
    assert_eq!(r.summary.end.stats.faults, 0);
}

#[test]
fn a_proposal_later_than_its_chunk_is_a_fault() {
    // 20 actions at 30 Hz last 0.67 s; a 0.8 s proposal arrives after they passed.
    let cfg = config("[runtime]\ntime_limit_s = 3.0\nsimulated_latency_s = 0.8\n");
    let r = run(
        cfg,
        sticky(),
        Knobs::default(),
        &mut SilentOperator,
        |_, _| {},
    );
    let f = faults(&r);
    assert_eq!(f[0].kind, "late_proposal", "{f:?}");
    assert_operator_holds_after_fault(&r);
}

/// After the first fault: authority is the operator's for the rest of the episode, the policy
/// submits nothing, and the followers' targets never step more than the safety limit.
fn assert_operator_holds_after_fault(r: &Run) {
    let f = faults(r)[0];
    let changes = authority_changes(r);
    let last = changes.last().unwrap();
    assert_eq!(
        (last.1, last.2.as_str()),
        (Authority::Operator, "fault"),
        "{changes:?}"
    );
    for s in steps(r).iter().filter(|s| s.step > f.step) {
        assert_eq!(s.authority, Authority::Operator, "step {}", s.step);
    }
    for c in commands(r).iter().filter(|c| c.time > f.time) {
        assert!(c.submitted.is_none());
    }
    assert!(
        largest_target_step(r) <= STEP_LIMIT,
        "{}",
        largest_target_step(r)
    );
    // The followers hold: once the operator has them, their targets stay where they were
    // (the leaders, aligned with them under policy authority, are not moved).
    let after: Vec<_> = commands(r)
        .into_iter()
        .filter(|c| c.time > f.time + Duration::from_millis(100))
        .collect();
    if let (Some(a), Some(b)) = (after.first(), after.last()) {
        for i in (0..14).filter(|i| i % 7 != 6) {
            assert!(
                (a.targets[i] - b.targets[i]).abs() < 0.02,
                "joint {i} moved under hold"
            );
        }
    }
}

#[test]
fn adapter_errors_and_nan_hand_over_and_hold() {
    for (kind, set) in [
        (
            "adapter_error",
            Box::new(|k: &mut testkit::KnobState| k.fail = true)
                as Box<dyn Fn(&mut testkit::KnobState)>,
        ),
        (
            "non_finite",
            Box::new(|k: &mut testkit::KnobState| k.nan = true),
        ),
    ] {
        let cfg = config("[runtime]\ntime_limit_s = 3.0\n");
        let knobs = Knobs::default();
        let k2 = knobs.clone();
        let mut op = script(vec![(1.5, Box::new(move || k2.set(|k| set(k))))], vec![]);
        let r = run(cfg, sticky(), knobs, &mut op, |_, _| {});
        let f = faults(&r);
        assert_eq!(f[0].kind, kind, "{f:?}");
        assert_eq!(f[0].source, "policy");
        assert_operator_holds_after_fault(&r);
    }
}

#[test]
fn a_stale_camera_hands_over_and_holds() {
    let cfg = config("[runtime]\ntime_limit_s = 3.0\n");
    let mut op = SilentOperator;
    let r = run(cfg, sticky(), Knobs::default(), &mut op, |env, _| {
        env.freeze_camera(1)
    });
    let f = faults(&r);
    assert_eq!(
        (f[0].source.as_str(), f[0].kind.as_str()),
        ("camera", "camera_stale"),
        "{f:?}"
    );
    // Frozen at its first frame (t0): stale once older than 0.2 s, i.e. at step 7 (0.233 s).
    assert_eq!(f[0].step, 7);
    assert_operator_holds_after_fault(&r);
}

#[test]
fn a_pulled_cable_hands_over_and_holds() {
    // The left follower stops answering at 1.5 s: the rig's stale-feedback fault (100 ms).
    let cfg = config("[runtime]\ntime_limit_s = 3.0\n");
    let knobs = Knobs::default();
    let r = run_with_env_script(cfg, knobs, 1.5, |env| {
        env.sim().arms[0][0].set_connected(false)
    });
    let f = faults(&r);
    assert_eq!(f[0].kind, "feedback_stale", "{f:?}");
    assert_operator_holds_after_fault(&r);
}

/// As `run`, with `at_time(env)` called once when the episode reaches `t` seconds.
fn run_with_env_script(
    cfg: DeployConfig,
    knobs: Knobs,
    t: f64,
    at_time: impl FnOnce(&mut BenchEnvironment) + 'static,
) -> Run {
    struct Timed<F: FnOnce(&mut BenchEnvironment)> {
        env: BenchEnvironment,
        at: Duration,
        t0: Option<Duration>,
        f: Option<F>,
    }
    impl<F: FnOnce(&mut BenchEnvironment)> robot::environment::Environment for Timed<F> {
        fn clock(&self) -> Arc<dyn robot::clock::Clock> {
            self.env.clock()
        }
        fn simulated(&self) -> bool {
            true
        }
        fn advance(&mut self, p: Duration) -> u64 {
            let n = self.env.advance(p);
            let now = self.env.manual_clock().now();
            if let (Some(t0), true) = (self.t0, self.f.is_some()) {
                if now >= t0 + self.at {
                    (self.f.take().unwrap())(&mut self.env);
                }
            }
            n
        }
        fn cameras(&mut self) -> &mut dyn robot::camera::CameraSource {
            self.env.cameras()
        }
        fn reset(
            &mut self,
            e: u64,
        ) -> Result<robot::environment::EpisodeSetup, robot::environment::EnvironmentError>
        {
            let r = self.env.reset(e);
            self.t0 = Some(self.env.manual_clock().now());
            r
        }
        fn outcome(&mut self) -> Option<robot::operator::Outcome> {
            self.env.outcome()
        }
        fn take_events(&mut self, out: &mut Vec<robot::environment::WorldEvent>) {
            self.env.take_events(out)
        }
    }
    use robot::clock::Clock;
    let deployed = testkit::deployed(&cfg, memory(), sticky(), knobs, HORIZON);
    let sink = MemorySink::default();
    let (env, mut rig) = BenchEnvironment::new();
    let mut env = Timed {
        env,
        at: Duration::from_secs_f64(t),
        t0: None,
        f: Some(at_time),
    };
    let mut lp = Loop::new(cfg, Some(deployed), Box::new(sink.clone()), true);
    let mut op = SilentOperator;
    let mut parts = Parts {
        env: &mut env,
        rig: &mut rig,
        operator: &mut op,
    };
    let summary = lp.run_episode(&mut parts, 0).unwrap();
    lp.finish().unwrap();
    let records = sink.records.lock().unwrap().clone();
    Run { records, summary }
}

/// The drift scenario (see the test below) with `runtime` added to its [runtime] table: the
/// run, its calibrated thresholds and the policy's knobs.
fn drift(runtime: &str) -> (Run, Thresholds, Knobs) {
    let cfg = config(&format!("[runtime]\ntime_limit_s = 8.0\n{runtime}"));
    let th = calibrated(&cfg);
    let knobs = Knobs::default();
    let hands = Arc::new(std::sync::Mutex::new(Vec::new()));
    let mut op = recovering(&knobs, hands.clone());
    let r = run(cfg, th, knobs.clone(), &mut op, |env, _| {
        *hands.lock().unwrap() = (0..2).map(|s| env.sim().arms[s][1].hand()).collect();
    });
    (r, th, knobs)
}

#[test]
fn the_monitor_cuts_in_on_a_drifting_policy_and_out_after_the_operator_recovers() {
    // Calibrated thresholds. At 3 s the policy starts proposing the left arm 0.15 rad off its
    // demonstrations on joint 2; at 5 s it is back to normal. The monitor must cut in after
    // L_pol = 2 rejected evaluations. The operator then pulls both leaders back onto the
    // demonstrated pose of 3 s (the followers track them), and lets go when the policy has
    // control again (from 4 s on it carries on with the task at the demonstrated pace); the
    // monitor cuts out after L_op = 2 accepted background evaluations.
    let (r, th, knobs) = drift("");
    let ev = evaluations(&r);
    let changes = authority_changes(&r);
    assert_eq!(changes.len(), 2, "{changes:?}\nthresholds {th:?}");
    let (cut_in, cut_out) = (&changes[0], &changes[1]);
    assert_eq!(
        (cut_in.1, cut_in.2.as_str()),
        (Authority::Operator, "monitor")
    );
    assert_eq!(
        (cut_out.1, cut_out.2.as_str()),
        (Authority::Policy, "monitor")
    );
    // The cut-in: the first two policy evaluations at or after step 90 are rejected (the bias
    // is in every chunk computed from then on), the second one switches, and the operator
    // executes from that step on.
    let rejected: Vec<_> = ev
        .iter()
        .filter(|e| e.mode == Mode::Policy && !e.accepted)
        .collect();
    assert_eq!(
        rejected[0].frame,
        90,
        "{:?}",
        ev.iter().map(|e| (e.frame, e.accepted)).collect::<Vec<_>>()
    );
    assert_eq!(rejected[1].frame, 96);
    assert!(rejected[1].switched);
    assert_eq!(cut_in.0, 96);
    assert!(
        ev.iter().filter(|e| e.frame < 90).all(|e| e.accepted),
        "no false alarm before the drift"
    );
    // Under the operator: background evaluations every step from 97; rejected while the bias
    // lasts (to step 150); the hand-back needs two accepted ones in a row.
    let op_evals: Vec<_> = ev.iter().filter(|e| e.mode == Mode::Operator).collect();
    assert_eq!(op_evals[0].frame, 97);
    assert!(op_evals.windows(2).all(|w| w[1].frame == w[0].frame + 1));
    assert!(op_evals
        .iter()
        .filter(|e| e.frame < 150)
        .all(|e| !e.accepted));
    let back = op_evals.iter().find(|e| e.switched).unwrap();
    let prev = op_evals.iter().find(|e| e.frame == back.frame - 1).unwrap();
    assert!(back.accepted && prev.accepted && back.frame >= 151);
    assert_eq!(cut_out.0, back.frame);
    assert_eq!(r.summary.end.stats.cut_ins, 1);
    assert_eq!(r.summary.end.stats.cut_outs, 1);
    // On return: the adapter was reset (episode start + return), the followers held until the
    // first chunk computed after the return arrived, and the policy is accepted again.
    assert_eq!(knobs.get().resets, 2 + 1);
    let st = steps(&r);
    let ret = st.iter().position(|s| s.step == cut_out.0).unwrap();
    assert!(st[ret].proposal.is_none(), "the first policy step holds");
    let fresh = proposals(&r)
        .into_iter()
        .find(|p| p.id > back.proposal)
        .unwrap();
    assert!(!fresh.background && fresh.step >= cut_out.0);
    assert!(st[ret + 1..]
        .iter()
        .all(|s| s.proposal.is_none_or(|id| id >= fresh.id)));
    assert!(ev
        .iter()
        .filter(|e| e.frame > back.frame)
        .all(|e| e.accepted && e.mode == Mode::Policy));
    assert!(largest_target_step(&r) <= STEP_LIMIT);
}

#[test]
fn the_operator_can_take_over_and_hand_back_at_any_time() {
    let cfg = config("[runtime]\ntime_limit_s = 4.0\n");
    let never = ModeThresholds {
        visual_support: 2.0,
        action_risk: -1.0,
        samples: 0,
    };
    let always = ModeThresholds {
        visual_support: -1.0,
        action_risk: 1e9,
        samples: 0,
    };
    // The monitor would never give control back (operator thresholds reject everything), so
    // the hand-back at 2.5 s is the operator's alone.
    let th = Thresholds {
        policy: always,
        operator: never,
    };
    let knobs = Knobs::default();
    let mut op = script(
        vec![],
        vec![
            (1.5, OperatorCommand::TakeOver),
            (2.5, OperatorCommand::HandBack),
            (
                3.5,
                OperatorCommand::End {
                    outcome: robot::operator::Outcome::Success,
                },
            ),
        ],
    );
    let r = run(cfg, th, knobs.clone(), &mut op, |_, _| {});
    let changes = authority_changes(&r);
    assert_eq!(
        changes
            .iter()
            .map(|c| (c.1, c.2.as_str()))
            .collect::<Vec<_>>(),
        vec![
            (Authority::Operator, "operator"),
            (Authority::Policy, "operator")
        ]
    );
    // Take-over at 1.5 s, the start of step 45: the operator executes step 45 on; the
    // hand-back at 2.5 s (step 75) resets the adapter and evaluates a policy-mode proposal
    // stride_pol = 6 steps later (windows re-initialised there).
    assert_eq!(changes[0].0, 45);
    assert_eq!(changes[1].0, 75);
    let ev = evaluations(&r);
    let after: Vec<_> = ev.iter().filter(|e| e.frame > 75).collect();
    assert_eq!(after[0].frame, 81);
    assert_eq!(after[0].mode, Mode::Policy);
    assert_eq!(knobs.get().resets, 2 + 1);
    assert_eq!(r.summary.end.outcome, robot::operator::Outcome::Success);
    assert_eq!(r.summary.end.judged_by, "operator");
    // Operator inputs are recorded.
    let n_ops = r
        .records
        .iter()
        .filter(|r| matches!(r, Record::Operator(_)))
        .count();
    assert_eq!(n_ops, 3);
}

#[test]
fn e_stop_latches_and_ends_the_episode() {
    let cfg = config("[runtime]\ntime_limit_s = 4.0\n");
    let mut op = script(vec![], vec![(1.0, OperatorCommand::EStop)]);
    let r = run(cfg, loose(), Knobs::default(), &mut op, |_, _| {});
    assert_eq!(r.summary.end.outcome, robot::operator::Outcome::Aborted);
    assert!(r.summary.end.time < Duration::from_millis(1100) + Duration::from_secs(1));
    assert!(steps(&r).last().unwrap().step <= 31);
}

/// The drift scenario's operator: turns a 0.15 rad bias on the policy's left joint 2 on at 3 s
/// and off at 5 s; whenever it has control after 3 s it pulls both leaders back onto the
/// demonstrated pose of 3 s and from 4 s on carries on along the task at the demonstrated
/// pace; it lets go whenever the policy has control.
struct Recovering {
    script: Script,
    hands: Arc<std::sync::Mutex<Vec<robot::sim_arm::OperatorHand>>>,
}

impl OperatorInput for Recovering {
    fn poll(&mut self, view: &robot::operator::OperatorView, out: &mut Vec<OperatorCommand>) {
        let hands = self.hands.lock().unwrap();
        let resume = (view.episode_time.as_secs_f64() - 4.0).max(0.0);
        let target = testkit::reference(3.0 + resume, 1.0);
        for (side, hand) in hands.iter().enumerate() {
            if view.authority == Authority::Operator && view.episode_time > Duration::from_secs(3) {
                let o = side * 7;
                let q = std::array::from_fn(|j| f64::from(target[o + j]));
                hand.grab(q, f64::from(target[o + 6]));
            } else {
                hand.release();
            }
        }
        self.script.poll(view, out);
    }
}

fn recovering(
    knobs: &Knobs,
    hands: Arc<std::sync::Mutex<Vec<robot::sim_arm::OperatorHand>>>,
) -> Recovering {
    let (k1, k2) = (knobs.clone(), knobs.clone());
    Recovering {
        script: script(
            vec![
                (3.0, Box::new(move || k1.set(|k| k.bias[2] = 0.15))),
                (5.0, Box::new(move || k2.set(|k| k.bias[2] = 0.0))),
            ],
            vec![],
        ),
        hands,
    }
}

#[test]
fn the_recording_of_an_episode_reads_back_in_python_and_replays_to_the_same_decisions() {
    // The drift scenario (a cut-in and a cut-out), recorded to MCAP by the real writer.
    let cfg = config("[runtime]\ntime_limit_s = 8.0\n");
    let th = calibrated(&cfg);
    let knobs = Knobs::default();
    let hands = Arc::new(std::sync::Mutex::new(Vec::new()));
    let mut op = recovering(&knobs, hands.clone());
    let dir = tempfile::tempdir().unwrap();
    let sink = runtime::recording::McapSink::new(dir.path(), "ep", Default::default()).unwrap();
    let path = sink.path_of(0);
    let summary = run_into(
        cfg.clone(),
        th,
        knobs,
        &mut op,
        |env, _| *hands.lock().unwrap() = (0..2).map(|s| env.sim().arms[s][1].hand()).collect(),
        Box::new(sink),
    );
    let stats = &summary.end.stats;
    assert_eq!((stats.cut_ins, stats.cut_outs), (1, 1));

    // Python's mcap package: channels and counts against the loop's own tally.
    let out = integration_tests::run_ok(
        integration_tests::python()
            .arg(integration_tests::root().join("runtime/tests/read_recording.py"))
            .arg(&path),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["invalid"], serde_json::json!([]), "schema violations");
    // The documented contract (issue 32): time order of causes and effects (the cut-out is
    // stamped with its evaluation's cycle), one `/authority` per change and the start, the
    // causes, SPEC 5-6's counters and schedule.
    integration_tests::run_ok(
        integration_tests::python()
            .arg(integration_tests::root().join("scripts/analysis/check_recordings.py"))
            .arg(&path),
    );
    let count = |t: &str| v["channels"][t]["count"].as_u64().unwrap_or(0);
    assert_eq!(count("/step"), stats.steps);
    assert_eq!(count("/frames"), stats.steps);
    assert_eq!(count("/command"), stats.cycles);
    assert_eq!(count("/proposal"), stats.proposals);
    assert_eq!(count("/evaluation"), stats.evaluations);
    assert_eq!(count("/fault"), stats.faults);
    // The episode start's hand-over to the policy, the two monitor switches, and the hold at
    // the end (the operator keeps the arms between episodes).
    assert_eq!(count("/authority"), 4);
    for cam in testkit::CAMERAS {
        let t = format!("/camera/{cam}");
        assert_eq!(count(&t), stats.steps, "{t}");
        assert_eq!(
            v["images"][&t]["sizes"],
            serde_json::json!([[testkit::WIDTH, testkit::HEIGHT]])
        );
    }
    assert_eq!(v["episode_end"]["outcome"], "timeout");

    // The Rust reader, and `replay` of the recording: a fresh monitor over the same memory and
    // thresholds, fed the recorded proposals, makes the recorded decisions with the same scores.
    let rec = runtime::recording::Recording::open(&path).unwrap();
    assert_eq!(rec.evaluations.len() as u64, stats.evaluations);

    // The report's timeline (evaluation::report) of the recording: the shading intervals (from the
    // /step rows) are the policy up to the cut-in at step 96 (the drift test's hand-worked
    // step), the operator up to the monitor's cut-out, then the policy again; they change where
    // the loop's authority records say, within the step it took effect in; the operator's
    // steps are the loop's own tally.
    let tl = evaluation::report::timeline(&rec).unwrap();
    let switches: Vec<_> = tl
        .switches
        .iter()
        .map(|s| (s.to, s.cause.as_str()))
        .collect();
    assert_eq!(
        switches,
        vec![
            (Authority::Operator, "monitor"),
            (Authority::Policy, "monitor")
        ]
    );
    let back = tl.switches[1].step;
    let runs: Vec<_> = tl
        .intervals
        .iter()
        .map(|i| (i.authority, i.first_step, i.end_step))
        .collect();
    assert_eq!(
        runs,
        vec![
            (Authority::Policy, 0, 96),
            (Authority::Operator, 96, back),
            (Authority::Policy, back, stats.steps),
        ]
    );
    for (sw, i) in tl.switches.iter().zip(&tl.intervals[1..]) {
        assert_eq!(sw.step, i.first_step);
        assert!((sw.time - i.start).abs() < 1.0 / 30.0, "{sw:?} {i:?}");
    }
    assert_eq!(back - 96, stats.operator_steps);
    // The report page of this rollout (tests/report.rs renders one in Chromium): both plots,
    // and the three cameras' frames at each of the two switches.
    let page = dir.path().join("report.html");
    let report = evaluation::report::Report {
        title: "drift".into(),
        command: "cargo test".into(),
        seeds: vec![],
        notes: vec![],
        success: vec![],
        collections: vec![],
        handoff: None,
        rollouts: vec![evaluation::report::RolloutRef {
            path: path.clone(),
            label: None,
        }],
    };
    evaluation::report::write_html(&report, &page).unwrap();
    let html = std::fs::read_to_string(&page).unwrap();
    use evaluation::report::ids;
    for id in [ids::timeline_plot(0), ids::references_plot(0)] {
        assert!(html.contains(&format!("<svg id=\"{id}\"")), "{id}");
    }
    assert_eq!(html.matches("<figure id=").count(), 2);
    assert_eq!(html.matches("src=\"data:image/jpeg;base64,").count(), 6);
    // The thresholds this test calibrated, as the page states them.
    assert!(html.contains(&format!(
        "thresholds: policy theta_s {:.4}, theta_r {:.4}; operator theta_s {:.4}, theta_r {:.4}",
        th.policy.visual_support,
        th.policy.action_risk,
        th.operator.visual_support,
        th.operator.action_risk
    )));
    let memory = memory();
    let backend = CpuBackend::new(memory.clone(), CpuOptions::default()).unwrap();
    let log: ProbeLog = Arc::default();
    let mut monitor = Probe {
        inner: Monitor::new(
            Box::new(backend),
            &cfg.engine.monitor,
            Some(th),
            Mode::Policy,
        )
        .unwrap(),
        log: log.clone(),
    };
    let mut query = engine::query::Query::with_shape(3, testkit::DIM, 10, 14);
    let mut n = 0;
    runtime::recording::replay::replay(
        &mut monitor,
        &memory,
        &rec,
        Mode::Policy,
        true,
        &mut query,
        &mut |recorded, again| {
            n += 1;
            assert_eq!(recorded.frame, again.step);
            assert_eq!(recorded.accepted, again.accepted, "step {}", again.step);
            assert_eq!(recorded.authority, again.authority, "step {}", again.step);
            assert_eq!(recorded.counter, again.counter, "step {}", again.step);
            let s = again.scores.as_ref().unwrap();
            assert_eq!(recorded.visual_support, Some(s.visual_support));
            assert_eq!(recorded.action_risk, Some(s.action_risk));
            assert_eq!(recorded.action_risk_smoothed, again.smoothed_risk);
        },
    )
    .unwrap();
    assert_eq!(n, rec.evaluations.len());
    // The replay tells the monitor the operator's recorded actions as the loop did: every
    // operator step before the last evaluation, each before the evaluation of the next step.
    let log = log.lock().unwrap().clone();
    let last = rec.evaluations.last().unwrap().frame;
    let observed: Vec<(u64, Vec<f32>)> = log
        .iter()
        .filter(|e| e.0 == "observe")
        .map(|e| (e.1, e.2.clone()))
        .collect();
    let expected: Vec<(u64, Vec<f32>)> = rec
        .steps
        .iter()
        .filter(|s| s.authority == Authority::Operator && s.step < last)
        .map(|s| (s.step, s.action.clone()))
        .collect();
    assert!(!expected.is_empty());
    assert_eq!(observed, expected);
    for (i, e) in log.iter().enumerate() {
        if e.0 == "evaluate_operator" {
            assert!(log[..i].iter().any(|o| o.0 == "observe" && o.1 + 1 == e.1));
        }
    }
}

/// What [`Probe`] saw: the call, its step, the action (for `observe`).
type ProbeLog = Arc<std::sync::Mutex<Vec<(&'static str, u64, Vec<f32>)>>>;

/// Delegates to the monitor and logs the calls a baseline relies on, in order.
struct Probe {
    inner: Monitor,
    log: ProbeLog,
}

impl engine::monitor::HandoffMonitor for Probe {
    fn evaluate(
        &mut self,
        query: &engine::query::Query,
        step: u64,
    ) -> Result<&engine::monitor::Evaluation, engine::monitor::MonitorError> {
        let mode = self.inner.authority();
        self.log.lock().unwrap().push((
            match mode {
                Mode::Policy => "evaluate_policy",
                Mode::Operator => "evaluate_operator",
            },
            step,
            Vec::new(),
        ));
        self.inner.evaluate(query, step)
    }
    fn authority(&self) -> Mode {
        self.inner.authority()
    }
    fn reset(&mut self, start: Mode) {
        self.inner.reset(start)
    }
    fn force_authority(&mut self, mode: Mode) {
        self.inner.force_authority(mode)
    }
    fn observe_operator_action(&mut self, step: u64, action: &[f32]) {
        self.log
            .lock()
            .unwrap()
            .push(("observe", step, action.to_vec()));
    }
}

#[test]
fn the_monitor_is_told_every_operator_action_before_the_next_evaluation() {
    // The drift scenario: under operator authority the loop tells the monitor each step's
    // executed action (LazyDAgger's cut-out compares the background proposal with it).
    let cfg = config("[runtime]\ntime_limit_s = 8.0\n");
    let th = calibrated(&cfg);
    let knobs = Knobs::default();
    let hands = Arc::new(std::sync::Mutex::new(Vec::new()));
    let mut op = recovering(&knobs, hands.clone());
    let log: ProbeLog = Arc::default();
    let probe_log = log.clone();
    let deployed = testkit::deployed_with(&cfg, memory(), th, knobs, HORIZON, move |m| {
        Box::new(Probe {
            inner: m,
            log: probe_log,
        })
    });
    let sink = MemorySink::default();
    let (mut env, mut rig) = BenchEnvironment::new();
    *hands.lock().unwrap() = (0..2).map(|s| env.sim().arms[s][1].hand()).collect();
    let mut lp = Loop::new(cfg, Some(deployed), Box::new(sink.clone()), true);
    let mut parts = Parts {
        env: &mut env,
        rig: &mut rig,
        operator: &mut op,
    };
    let summary = lp.run_episode(&mut parts, 0).unwrap();
    lp.finish().unwrap();
    let records = sink.records.lock().unwrap().clone();
    let r = Run { records, summary };
    assert_eq!(r.summary.end.stats.cut_ins, 1);
    let log = log.lock().unwrap().clone();
    let observed: Vec<(u64, Vec<f32>)> = log
        .iter()
        .filter(|e| e.0 == "observe")
        .map(|e| (e.1, e.2.clone()))
        .collect();
    // Exactly the operator-executed steps, with the actions the recording holds.
    let op_steps: Vec<(u64, Vec<f32>)> = steps(&r)
        .iter()
        .filter(|s| s.authority == Authority::Operator)
        .map(|s| (s.step, s.action.clone()))
        .collect();
    assert!(!op_steps.is_empty());
    assert_eq!(observed, op_steps);
    // An evaluation at step t decides who executes step t (SPEC section 6), so it is made
    // before step t's action exists: each background evaluation of step t comes after the
    // operator's action of step t - 1 (the first one, one step after the cut-in, included).
    for (i, e) in log.iter().enumerate() {
        if e.0 == "evaluate_operator" {
            assert!(
                log[..i].iter().any(|o| o.0 == "observe" && o.1 + 1 == e.1),
                "the evaluation of step {} before the action of step {}",
                e.1,
                e.1 - 1
            );
        }
    }
}

#[test]
fn an_episode_ends_after_the_configured_number_of_handoff_cycles() {
    // The drift scenario has one cut-in and one cut-out; with max_handoff_cycles = 1 the
    // episode ends at that hand-back, as a failure judged by `handoff_cycles`.
    let (r, _, _) = drift("max_handoff_cycles = 1\n");
    let changes = authority_changes(&r);
    assert_eq!(changes.len(), 2, "{changes:?}");
    assert_eq!(r.summary.end.judged_by, "handoff_cycles");
    assert_eq!(r.summary.end.outcome, robot::operator::Outcome::Failure);
    // It ends within a rig cycle of the hand-back, long before the 8 s limit (240 steps).
    let back = changes[1].0;
    assert!(
        r.summary.end.steps <= back + 1,
        "{} steps, hand-back at {back}",
        r.summary.end.steps
    );
}
