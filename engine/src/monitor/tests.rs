//! Hand-computed scenarios of SPEC.md sections 3-5 on memories small enough to follow on paper.
//!
//! Every entry is one view of width 2 at an angle, so `s_t(m) = cos(angle_q - angle_m)`; actions
//! have one dimension with known standard deviation.

use super::*;
use crate::config::{ActionGroup, MonitorConfig};
use crate::memory::{BuildOptions, Dtype};
use crate::retrieval::{CpuBackend, CpuOptions};
use crate::trajectory::{Trajectory, TrajectoryMeta};

fn deg(x: f64) -> f64 {
    x.to_radians()
}

/// A trajectory whose step `u` looks at `angles[u]` degrees and commands `actions[u]`.
fn traj(name: &str, angles: &[f64], actions: &[f32], task: Option<&str>) -> Trajectory {
    let emb: Vec<f32> = angles
        .iter()
        .flat_map(|a| [deg(*a).cos() as f32, deg(*a).sin() as f32])
        .collect();
    Trajectory::from_parts(
        name,
        TrajectoryMeta {
            task: task.map(String::from),
            ..TrajectoryMeta::default()
        },
        angles.len(),
        1,
        2,
        1,
        emb,
        Some(actions.to_vec()),
        None,
    )
    .unwrap()
}

fn config(k: usize, m: usize, w: usize, j: usize, b: usize, u_win: usize) -> MonitorConfig {
    MonitorConfig {
        views: 1,
        chunk_steps: 1,
        k,
        j,
        b,
        m,
        w,
        l_pol: 2,
        l_op: 2,
        u_win,
        groups: vec![ActionGroup {
            name: "arm".into(),
            dims: [0, 1],
        }],
    }
}

fn monitor(
    ts: &[Trajectory],
    cfg: &MonitorConfig,
    thresholds: Option<Thresholds>,
    start: Mode,
) -> Monitor {
    let memory = Arc::new(
        Memory::build(
            ts,
            BuildOptions {
                chunk_steps: 1,
                dtype: Dtype::F32,
                shard_entries: None,
                compact: false,
            },
        )
        .unwrap(),
    );
    let backend = CpuBackend::new(
        memory,
        CpuOptions {
            threads: 1,
            ..CpuOptions::default()
        },
    )
    .unwrap();
    Monitor::new(Box::new(backend), cfg, thresholds, start).unwrap()
}

fn query(angle: f64, action: f32) -> Query {
    Query::new(
        &[deg(angle).cos() as f32, deg(angle).sin() as f32],
        &[action],
        1,
        2,
        1,
        1,
    )
    .unwrap()
}

fn thresholds(s_pol: f64, r_pol: f64, s_op: f64, r_op: f64) -> Thresholds {
    Thresholds {
        policy: ModeThresholds {
            visual_support: s_pol,
            action_risk: r_pol,
            samples: 1,
        },
        operator: ModeThresholds {
            visual_support: s_op,
            action_risk: r_op,
            samples: 1,
        },
    }
}

/// Embeddings are stored as f32, so similarities carry ~1e-7 of rounding.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-6
}

/// Trajectory `a`: angles 0, 10, ..., 50 degrees, actions 0..5 (population std sqrt(35/12)).
fn trajectory_a() -> Trajectory {
    traj(
        "a",
        &[0.0, 10.0, 20.0, 30.0, 40.0, 50.0],
        &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0],
        None,
    )
}

#[test]
fn operator_mode_scores_smoothing_counters_and_return_to_policy() {
    let ts = [trajectory_a()];
    let sigma = (35.0f64 / 12.0).sqrt();
    // K = 2, M = 1, W = 2; operator thresholds: s >= cos(6 deg), r_bar <= 0.4.
    let th = thresholds(0.0, 0.0, deg(6.0).cos(), 0.4);
    let mut mon = monitor(&ts, &config(2, 1, 2, 16, 40, 6), Some(th), Mode::Operator);

    // Query at 12 deg proposing 1.2: neighbours 10 (s = cos 2) and 20 (s = cos 8).
    // d = |1.2 - 1| / sigma and |1.2 - 2| / sigma -> P = {u = 1}; r = 0.2 / sigma.
    let e = mon.evaluate(&query(12.0, 1.2), 0).unwrap().clone();
    let s = e.scores.as_ref().unwrap();
    assert!(close(s.visual_support, deg(2.0).cos()));
    assert!(close(s.action_risk, 0.2 / sigma));
    assert_eq!(
        s.references
            .iter()
            .map(|r| (r.trajectory, r.u))
            .collect::<Vec<_>>(),
        vec![(0, 1)]
    );
    assert!(close(e.smoothed_risk.unwrap(), 0.2 / sigma));
    assert_eq!(
        (e.reason, e.counter, e.authority),
        (Reason::Accepted, 1, Mode::Operator)
    );

    // Query at 45 deg proposing 0: neighbours 40 and 50 (both s = cos 5): tie on s, K = 2
    // takes both; d = 4/sigma and 5/sigma -> P = {u = 4}, r = 4/sigma; r_bar = (0.2 + 4)/2/sigma.
    let e = mon.evaluate(&query(45.0, 0.0), 1).unwrap().clone();
    let s = e.scores.as_ref().unwrap();
    assert!(close(s.visual_support, deg(5.0).cos()));
    assert!(close(s.action_risk, 4.0 / sigma));
    assert!(close(e.smoothed_risk.unwrap(), 4.2 / 2.0 / sigma));
    // s passes but r_bar fails: rejected, the acceptance counter resets.
    assert_eq!(
        (e.reason, e.counter, e.authority),
        (Reason::Rejected, 0, Mode::Operator)
    );

    // Two accepted in a row: r_bar is the mean of the last W = 2 risks.
    let e = mon.evaluate(&query(30.0, 3.0), 2).unwrap().clone();
    assert!(close(e.smoothed_risk.unwrap(), (4.0 / sigma + 0.0) / 2.0));
    assert_eq!(e.reason, Reason::Rejected, "r_bar = 2/sigma > 0.4");
    let e = mon.evaluate(&query(30.0, 3.0), 3).unwrap().clone();
    assert!(close(e.smoothed_risk.unwrap(), 0.0));
    assert_eq!(
        (e.reason, e.counter, e.authority),
        (Reason::Accepted, 1, Mode::Operator)
    );
    let e = mon.evaluate(&query(30.0, 3.0), 4).unwrap().clone();
    // L_op = 2 consecutive acceptances: authority returns to the policy, counter 0.
    assert_eq!(
        (e.reason, e.counter, e.authority, e.switched),
        (Reason::Accepted, 0, Mode::Policy, true)
    );
    assert_eq!(mon.authority(), Mode::Policy);
    assert!(
        mon.windows().is_none(),
        "windows are initialised at the next policy evaluation"
    );
}

#[test]
fn policy_mode_windows_initialise_update_exhaust_and_hand_over() {
    // Trajectory b ties with itself at 15 and 25 deg around a 20 deg query: its best entry is
    // the smaller u. J = 1 keeps only trajectory a (exact match, s = 1).
    let b = traj(
        "b",
        &[5.0, 15.0, 25.0, 35.0],
        &[10.0, 11.0, 12.0, 13.0],
        None,
    );
    let ts = [trajectory_a(), b];
    // K = 2, M = 1, W = 5, J = 1, B = 2, U_win = 2.
    let th = thresholds(deg(11.0).cos(), 10.0, 0.0, 0.0);
    let mut mon = monitor(&ts, &config(2, 1, 5, 1, 2, 2), Some(th), Mode::Policy);

    let e = mon.evaluate(&query(20.0, 3.0), 30).unwrap().clone();
    assert!(e.windows_initialised && !e.windows_updated);
    let w = mon.windows().unwrap().windows().to_vec();
    assert_eq!(w.len(), 1);
    assert_eq!((w[0].trajectory, w[0].u, w[0].last), (0, 2, 5));
    // R = {a2, a3}: s = 1 and cos 10; proposal 3 matches a3 exactly -> P = {a3}.
    let s = e.scores.as_ref().unwrap();
    assert!(close(s.visual_support, deg(10.0).cos()));
    assert!(close(s.action_risk, 0.0));
    assert_eq!(s.references[0].u, 3);
    assert_eq!((e.reason, e.counter), (Reason::Accepted, 0));

    // One step later (1 < U_win actions): scored, no update.
    let e = mon.evaluate(&query(30.0, 3.0), 31).unwrap().clone();
    assert!(!e.windows_updated);
    assert_eq!(mon.windows().unwrap().windows()[0].u, 2);
    // Two actions since the initialisation: the window moves to the reference, u = 3.
    let e = mon.evaluate(&query(30.0, 3.0), 32).unwrap().clone();
    assert!(e.windows_updated);
    assert_eq!(mon.windows().unwrap().windows()[0].u, 3);
    // A reference at the window's start leaves it in place (R = {a3, a4}; proposal 3 -> a3).
    let e = mon.evaluate(&query(35.0, 3.0), 34).unwrap().clone();
    assert!(e.windows_updated);
    assert_eq!(mon.windows().unwrap().windows()[0].u, 3);
    // Proposal 5 at 45 deg: R = {a3, a4} (B = 2), P = {a4}; the window advances to 4.
    let e = mon.evaluate(&query(45.0, 5.0), 36).unwrap().clone();
    assert_eq!(e.scores.as_ref().unwrap().references[0].u, 4);
    assert_eq!(mon.windows().unwrap().windows()[0].u, 4);
    // Then to 5 = last.
    let e = mon.evaluate(&query(50.0, 5.0), 38).unwrap().clone();
    assert_eq!(e.reason, Reason::Accepted);
    assert_eq!(mon.windows().unwrap().windows()[0].u, 5);
    // Exhausted: still scored and reported, but a rejection; L_pol = 2 hands over.
    let e = mon.evaluate(&query(50.0, 5.0), 40).unwrap().clone();
    assert_eq!(
        (e.reason, e.counter, e.authority),
        (Reason::Exhausted, 1, Mode::Policy)
    );
    assert!(e.scores.is_some() && e.smoothed_risk.is_some());
    let e = mon.evaluate(&query(50.0, 5.0), 42).unwrap().clone();
    assert_eq!(
        (e.reason, e.counter, e.authority, e.switched),
        (Reason::Exhausted, 0, Mode::Operator, true)
    );
    assert!(mon.windows().is_none());
}

#[test]
fn policy_rejections_hand_over_and_history_restarts() {
    let ts = [trajectory_a()];
    let sigma = (35.0f64 / 12.0).sqrt();
    // W = 3; policy accepts r_bar <= 1/sigma.
    let th = thresholds(0.0, 1.0 / sigma + 1e-12, 0.0, 100.0);
    let mut mon = monitor(&ts, &config(2, 1, 3, 1, 6, 6), Some(th), Mode::Policy);
    // The window covers all of a; a 0 deg query's neighbours are a0 (action 0) and a1 (1).
    // Proposal -3 picks a0 at d = 3/sigma; proposal 0 picks a0 at d = 0.
    // Risks 0, 3/sigma (r_bar 1.5/sigma: reject, c = 1), 0 (r_bar 1/sigma: accept, c = 0),
    // 3/sigma (r_bar 2/sigma: reject, c = 1), 3/sigma (r_bar 2/sigma: reject, c = 2 -> operator).
    let seq = [
        (0.0, 0.0),
        (0.0, -3.0),
        (0.0, 0.0),
        (0.0, -3.0),
        (0.0, -3.0),
    ];
    let mut got = Vec::new();
    for (i, (angle, action)) in seq.iter().enumerate() {
        let e = mon
            .evaluate(&query(*angle, *action), i as u64)
            .unwrap()
            .clone();
        got.push((
            e.reason,
            e.counter,
            e.authority,
            (e.smoothed_risk.unwrap() * sigma * 1e6).round() / 1e6,
        ));
    }
    assert_eq!(
        got,
        vec![
            (Reason::Accepted, 0, Mode::Policy, 0.0),
            (Reason::Rejected, 1, Mode::Policy, 1.5),
            (Reason::Accepted, 0, Mode::Policy, 1.0),
            (Reason::Rejected, 1, Mode::Policy, 2.0),
            (Reason::Rejected, 0, Mode::Operator, 2.0),
        ]
    );
    // The operator interval starts with an empty history: r_bar = r.
    let e = mon.evaluate(&query(0.0, 0.0), 5).unwrap().clone();
    assert_eq!(e.mode, Mode::Operator);
    assert!(close(
        e.smoothed_risk.unwrap(),
        e.scores.unwrap().action_risk
    ));
}

#[test]
fn switching_disabled_counts_without_switching() {
    let ts = [trajectory_a()];
    let th = thresholds(2.0, 0.0, 0.0, 0.0); // policy can never accept
    let mut mon = monitor(&ts, &config(2, 1, 3, 1, 6, 6), Some(th), Mode::Policy);
    mon.set_switching(false);
    for i in 0..4u64 {
        let e = mon.evaluate(&query(10.0, 1.0), i * 6).unwrap();
        assert_eq!((e.counter, e.authority), (i as usize + 1, Mode::Policy));
    }
    // Without thresholds (calibration) nothing is accepted.
    mon.set_thresholds(None);
    assert_eq!(
        mon.evaluate(&query(10.0, 1.0), 30).unwrap().reason,
        Reason::Rejected
    );
}

#[test]
fn task_restriction_limits_retrieval_to_that_task() {
    let a = traj("a", &[0.0, 10.0, 20.0], &[0.0, 1.0, 2.0], Some("pick"));
    let b = traj("b", &[20.0, 30.0, 40.0], &[5.0, 6.0, 7.0], Some("place"));
    let th = thresholds(0.0, 100.0, 0.0, 100.0);
    let mut mon = monitor(
        &[a, b],
        &config(1, 1, 1, 16, 40, 6),
        Some(th),
        Mode::Operator,
    );
    // Unrestricted, a 35 deg query finds b.
    let e = mon.evaluate(&query(35.0, 0.0), 0).unwrap().clone();
    assert_eq!(e.scores.unwrap().references[0].trajectory, 1);
    mon.restrict_to_task("pick").unwrap();
    let e = mon.evaluate(&query(35.0, 0.0), 1).unwrap().clone();
    let r = e.scores.unwrap().references[0];
    assert_eq!((r.trajectory, r.u), (0, 2));
    // Policy mode: windows come from the task's trajectories only.
    mon.force_authority(Mode::Policy);
    mon.evaluate(&query(35.0, 0.0), 2).unwrap();
    assert!(mon
        .windows()
        .unwrap()
        .windows()
        .iter()
        .all(|w| w.trajectory == 0));
    let err = mon.restrict_to_task("sweep").unwrap_err();
    assert!(
        err.to_string().contains("sweep") && err.to_string().contains("pick"),
        "{err}"
    );
}

#[test]
fn config_must_fit_the_memory_and_queries_must_fit_the_config() {
    let ts = [trajectory_a()];
    let memory = Arc::new(
        Memory::build(
            &ts,
            BuildOptions {
                chunk_steps: 1,
                dtype: Dtype::F32,
                shard_entries: None,
                compact: false,
            },
        )
        .unwrap(),
    );
    let mk = || {
        Box::new(CpuBackend::new(memory.clone(), CpuOptions::default()).unwrap())
            as Box<dyn RetrievalBackend>
    };
    let mut cfg = config(2, 1, 1, 1, 1, 1);
    cfg.views = 3;
    assert!(Monitor::new(mk(), &cfg, None, Mode::Policy)
        .unwrap_err()
        .to_string()
        .contains("views"));
    let mut cfg = config(2, 1, 1, 1, 1, 1);
    cfg.chunk_steps = 40;
    assert!(Monitor::new(mk(), &cfg, None, Mode::Policy)
        .unwrap_err()
        .to_string()
        .contains("H_r"));
    let mut cfg = config(2, 1, 1, 1, 1, 1);
    cfg.groups[0].dims = [0, 7];
    assert!(Monitor::new(mk(), &cfg, None, Mode::Policy)
        .unwrap_err()
        .to_string()
        .contains("A = 1"));
    let mut mon = Monitor::new(mk(), &config(2, 1, 1, 1, 1, 1), None, Mode::Policy).unwrap();
    let wrong = Query::new(&[1.0, 0.0, 0.0], &[0.0], 1, 3, 1, 1).unwrap();
    assert!(mon.evaluate(&wrong, 0).is_err());
}

#[test]
fn ablations_leave_out_exactly_the_part_they_name() {
    let ts = [trajectory_a()];
    let sigma = (35.0f64 / 12.0).sqrt();
    // Query at 45 deg proposing 0: s = cos 5 deg (K = 2: u = 4 and 5), r = 4 / sigma (M = 1).
    // Thresholds: s >= cos 3 deg fails; r_bar <= 3 / sigma fails too.
    let th = thresholds(0.0, 0.0, deg(3.0).cos(), 3.0 / sigma);
    let cfg = config(2, 1, 1, 16, 40, 6);
    let decide = |a: Ablation, q: &Query| {
        let mut mon = monitor(&ts, &cfg, Some(th), Mode::Operator);
        mon.set_ablation(a);
        mon.evaluate(q, 0).unwrap().reason
    };
    let full = Ablation::default();
    let no_s = Ablation::parse("no_visual_support").unwrap();
    let no_r = Ablation::parse("no_action_risk").unwrap();
    let both_fail = query(45.0, 0.0);
    assert_eq!(decide(full, &both_fail), Reason::Rejected);
    assert_eq!(decide(no_s, &both_fail), Reason::Rejected, "r still fails");
    assert_eq!(decide(no_r, &both_fail), Reason::Rejected, "s still fails");
    // Proposing 4 at 45 deg: r = 0 passes, s = cos 5 deg fails: only the ablation without the
    // visual-support test accepts.
    let s_fails = query(45.0, 4.0);
    assert_eq!(decide(full, &s_fails), Reason::Rejected);
    assert_eq!(decide(no_s, &s_fails), Reason::Accepted);
    assert_eq!(decide(no_r, &s_fails), Reason::Rejected);
    // Proposing 0 at 40 deg: s = 1 passes, r = 4 / sigma fails: only the ablation without the
    // action-risk test accepts.
    let r_fails = query(40.0, 0.0);
    assert_eq!(decide(full, &r_fails), Reason::Rejected);
    assert_eq!(decide(no_s, &r_fails), Reason::Rejected);
    assert_eq!(decide(no_r, &r_fails), Reason::Accepted);
    assert!(Ablation::parse("bogus")
        .unwrap_err()
        .contains("no_window_updates"));
}

#[test]
fn without_window_updates_the_windows_stay_where_they_were_initialised() {
    // Policy mode, J = 1 window of B = 2 on trajectory a; U_win = 1. Queries walk along a:
    // with updates the window follows the references, without it stays at its start.
    let ts = [trajectory_a()];
    let th = thresholds(-1.0, 1e9, -1.0, 1e9);
    let cfg = config(1, 1, 1, 1, 2, 1);
    for (updates, expect_last) in [(true, 3), (false, 0)] {
        let mut mon = monitor(&ts, &cfg, Some(th), Mode::Policy);
        mon.set_ablation(Ablation {
            window_updates: updates,
            ..Ablation::default()
        });
        let mut any_update = false;
        for (step, angle) in [0.0, 10.0, 20.0, 30.0].iter().enumerate() {
            let e = mon
                .evaluate(&query(*angle, step as f32), step as u64)
                .unwrap();
            any_update |= e.windows_updated;
        }
        assert_eq!(any_update, updates);
        let w = mon.windows().unwrap();
        assert_eq!(w.windows()[0].u, expect_last, "updates = {updates}");
    }
}

#[test]
fn thresholds_read_back_exactly_what_was_written() {
    // A value whose shortest representation serde_json's default (fast, approximate) float
    // parser reads 1 ulp off: found by the Python package's test comparing calibrate's result
    // with the file the command line wrote. Decisions compare against these numbers, so a
    // file must give back the calibrated thresholds bit for bit (serde_json's
    // `float_roundtrip`).
    let m = |s: f64, r: f64| ModeThresholds {
        visual_support: s,
        action_risk: r,
        samples: 1,
    };
    for s in [
        0.9825259261509993_f64,
        0.1 + 0.2,
        1.0 / 3.0,
        0.9712018536474268,
    ] {
        let t = Thresholds {
            policy: m(s, 4.722078886412559),
            operator: m(f64::from_bits(s.to_bits() + 1), 4.306454575384307),
        };
        let text = serde_json::to_string_pretty(&t).unwrap();
        let back = Thresholds::parse(&text, "t.json").unwrap();
        assert_eq!(back.policy.visual_support.to_bits(), s.to_bits(), "{text}");
        assert_eq!(back, t, "{text}");
    }
}

/// Warm-started global retrieval (issue 13): a 30 Hz stream of operator-mode evaluations along
/// a demonstration the memory does not hold (pooled features, 3 views). Every evaluation equals
/// that of a monitor whose backend scores every view of every entry, and its references come
/// from the definition's top K; the floor held along the stream, and a novel observation (a random
/// view: the K-th score falls from ~0.97 to ~0.2) made the floor too optimistic, which was
/// caught and searched again without it.
#[test]
fn warm_started_global_retrieval_is_exact_along_a_stream() {
    let (c, d, steps) = (3usize, 32usize, 240usize);
    let ts: Vec<Trajectory> = (0..6)
        .map(|i| {
            Trajectory::from_parts(
                &format!("demo_{i}"),
                TrajectoryMeta::default(),
                steps,
                c,
                d,
                1,
                crate::synthetic::pooled_features(4, c, d, i, steps),
                Some((0..steps).map(|t| (t as f32 * 0.05).sin()).collect()),
                None,
            )
            .unwrap()
        })
        .collect();
    let memory = Arc::new(
        Memory::build(
            &ts,
            BuildOptions {
                chunk_steps: 1,
                dtype: Dtype::F16,
                shard_entries: Some(500),
                compact: false,
            },
        )
        .unwrap(),
    );
    let cfg = MonitorConfig {
        views: c,
        ..config(16, 3, 5, 4, 10, 6)
    };
    let make = |prune: bool| {
        let backend = CpuBackend::new(
            memory.clone(),
            CpuOptions {
                threads: 2,
                parallel_min_bytes: 0,
                prune,
                ..CpuOptions::default()
            },
        )
        .unwrap();
        let mut m = Monitor::new(
            Box::new(backend),
            &cfg,
            Some(thresholds(-2.0, f64::MAX, -2.0, f64::MAX)),
            Mode::Operator,
        )
        .unwrap();
        m.set_switching(false);
        m
    };
    let (mut pruned, mut full) = (make(true), make(false));
    let stream = crate::synthetic::pooled_features(4, c, d, 77, steps);
    let mut rng = crate::synthetic::Rng::new(8);
    for t in 0..steps {
        let emb: Vec<f32> = if t == 150 {
            (0..c * d).map(|_| rng.symmetric()).collect()
        } else {
            stream[t * c * d..(t + 1) * c * d].to_vec()
        };
        let q = Query::new(&emb, &[(t as f32 * 0.05).sin()], c, d, 1, 1).unwrap();
        let a = pruned.evaluate(&q, t as u64).unwrap().clone();
        let b = full.evaluate(&q, t as u64).unwrap().clone();
        assert_eq!(a, b, "step {t}");
        let want = crate::retrieval::naive_top_k(&memory, q.embeddings_f64(), Scope::All, 16);
        // The references (P_g*, M of the K neighbours) come from the definition's top K.
        for r in &a.scores.as_ref().unwrap().references {
            let n = want.iter().find(|n| n.entry == r.entry);
            assert!(
                n.is_some_and(|n| n.score == r.similarity),
                "step {t}: reference {} is not among the definition's top K",
                r.entry
            );
        }
    }
    let w = pruned.warm_start();
    assert_eq!(
        w.floored,
        steps as u64 - 1,
        "every evaluation after the first had a floor"
    );
    assert!(
        w.dropped >= 1,
        "the novel observation's floor was not dropped"
    );
    assert!(
        w.dropped <= 3,
        "the floor failed {} times along a smooth stream",
        w.dropped
    );
}
