//! Baseline tests: hand-computed thresholds and switching sequences, learning on synthetic
//! data against stated bounds, a naive f64 reference for RND's scores, determinism, files.

use super::lazydagger::{safety_threshold, LazyDaggerFit, LazyDaggerSettings};
use super::mlp::{Linear, Mlp};
use super::rnd::{RndFit, RndSettings};
use super::*;
use crate::config::ScheduleConfig;
use crate::memory::{BuildOptions, Dtype, Memory};
use crate::synthetic::{self, Rng, Spec};
use crate::trajectory::TrajectoryMeta;

fn traj(
    name: &str,
    c: usize,
    d: usize,
    a: usize,
    emb: Vec<f32>,
    actions: Vec<f32>,
    proposals: Option<(usize, Vec<f32>)>,
) -> Trajectory {
    let steps = actions.len() / a;
    Trajectory::from_parts(
        name,
        TrajectoryMeta::default(),
        steps,
        c,
        d,
        a,
        emb,
        Some(actions),
        proposals,
    )
    .unwrap()
}

/// A LazyDAgger whose classifier is `P(safe) = sigmoid(10 * x_0)` on a C = 1, D = 2
/// observation, A = 1, safety threshold 1 (cut-out below 0.25).
fn crafted_lazydagger(start: Mode) -> LazyDagger {
    let classifier = Mlp {
        layers: vec![Linear {
            inputs: 2,
            outputs: 1,
            weight: vec![10.0, 0.0],
            bias: vec![0.0],
        }],
    };
    let fit = LazyDaggerFit {
        settings: LazyDaggerSettings::default(),
        views: 1,
        dim: 2,
        action_dim: 1,
        low: vec![0.0],
        high: vec![1.0],
        safety_threshold: 1.0,
        samples: 0,
        unsafe_fraction: 0.0,
        train_accuracy: 1.0,
        input: None,
        classifier,
    };
    LazyDagger::new(fit, start)
}

#[test]
fn standardizer_matches_hand_computed_statistics() {
    // Rows [1, 2], [3, 2]: mean [2, 2], population std [1, 0 -> 1 (constant dimension)].
    let st = Standardizer::fit(&[1.0, 2.0, 3.0, 2.0], 2, None);
    assert_eq!(
        (st.mean.clone(), st.std.clone()),
        (vec![2.0, 2.0], vec![1.0, 1.0])
    );
    let mut out = [0.0; 4];
    st.apply(&[5.0, 2.0, -4.0, 3.5], &mut out);
    assert_eq!(out, [3.0, 0.0, -6.0, 1.5]);
    let clipped = Standardizer {
        clip: Some(2.0),
        ..st
    };
    clipped.apply(&[5.0, 2.0, -4.0, 3.5], &mut out);
    assert_eq!(out, [2.0, 0.0, -2.0, 1.5]);
    // Rows [0], [4]: std 2.
    let st = Standardizer::fit(&[0.0, 4.0], 1, None);
    assert_eq!((st.mean[0], st.std[0]), (2.0, 2.0));
}

#[test]
fn safety_threshold_is_tau_sup_times_the_sum_of_squared_ranges() {
    // Ranges 2, 0.5, 1: 4 + 0.25 + 1 = 5.25; x 0.008 = 0.042.
    let t = safety_threshold(&[-1.0, 0.0, 2.0], &[1.0, 0.5, 3.0], 0.008);
    assert!((t - 0.042).abs() < 1e-15, "{t}");
}

#[test]
fn fit_takes_the_ranges_from_the_demonstrated_actions() {
    // A = 2; actions span [-1, 3] and [0.5, 1.0]: threshold 0.008 * (16 + 0.25) = 0.13.
    let actions = vec![0.0, 0.5, 3.0, 1.0, -1.0, 0.7, 1.0, 0.6];
    // Proposals (H' = 1): discrepancies 0, 0.01, 1.0, 0.04 + 0.01 -> labels 1, 1, 0, 1.
    let proposals = vec![0.0, 0.5, 3.1, 1.0, 0.0, 0.7, 1.2, 0.5];
    let emb: Vec<f32> = (0..4).flat_map(|i| [1.0, i as f32]).collect();
    let t = traj("ranges", 1, 2, 2, emb, actions, Some((1, proposals)));
    let d = super::lazydagger::discrepancies(std::slice::from_ref(&t)).unwrap();
    for (got, want) in d.iter().zip([0.0, 0.01, 1.0, 0.05]) {
        assert!((got - want).abs() < 1e-6, "{d:?}");
    }
    let settings = LazyDaggerSettings {
        steps: 5,
        hidden: vec![4],
        ..Default::default()
    };
    let fit = LazyDaggerFit::fit(&[t], &settings).unwrap();
    assert_eq!(fit.low, vec![-1.0, 0.5]);
    assert_eq!(fit.high, vec![3.0, 1.0]);
    assert!((fit.safety_threshold - 0.13).abs() < 1e-7);
    assert_eq!(fit.samples, 4);
    assert!((fit.unsafe_fraction - 0.25).abs() < 1e-12);
}

#[test]
fn lazydagger_switches_with_asymmetric_thresholds() {
    let mut m = crafted_lazydagger(Mode::Policy);
    // Observation (x0, x1) -> normalised; first action of the chunk, then a second action
    // that must not matter.
    let mut q = Query::with_shape(1, 2, 2, 1);
    let mut eval = |m: &mut LazyDagger, x0: f32, a_pi: f32, step: u64| {
        let x1 = (1.0 - x0 * x0).sqrt();
        q.set(&[x0, x1], &[a_pi, 100.0]).unwrap();
        m.evaluate(&q, step).unwrap().clone()
    };
    let sig = |z: f64| 1.0 / (1.0 + (-z).exp());

    // Safe (P = sigmoid(6)): the policy keeps control.
    let e = eval(&mut m, 0.6, 0.0, 0);
    assert_eq!(
        (e.authority, e.switched, e.accepted),
        (Mode::Policy, false, true)
    );
    let s = e.scores.unwrap();
    assert!((s.visual_support - sig(6.0)).abs() < 1e-6);
    assert!((s.action_risk - (1.0 - sig(6.0))).abs() < 1e-6);
    // P(safe) = sigmoid(-1) < 0.5: cut-in at once.
    let e = eval(&mut m, -0.1, 0.0, 1);
    assert_eq!(
        (e.mode, e.authority, e.switched),
        (Mode::Policy, Mode::Operator, true)
    );
    // Operator mode, no operator action told yet: nothing to compare, stay (empty).
    let e = eval(&mut m, 0.6, 0.0, 2);
    assert_eq!(
        (e.authority, e.reason, e.switched),
        (Mode::Operator, Reason::Empty, false)
    );
    // a_op = 0, a_pi = 0.6: d = 0.36 >= 0.25 * 1: stay, risk = d / thr.
    m.observe_operator_action(3, &[0.0]);
    let e = eval(&mut m, 0.6, 0.6, 3);
    assert_eq!((e.authority, e.accepted), (Mode::Operator, false));
    assert!((e.scores.unwrap().action_risk - 0.36).abs() < 1e-6);
    assert_eq!(e.smoothed_risk.map(|r| (r * 1e6).round()), Some(360000.0));
    // The classifier says safe (0.9975) but d = 0.64: the operator keeps control (the
    // classifier is not the exit test).
    m.observe_operator_action(4, &[0.0]);
    let e = eval(&mut m, 0.6, 0.8, 4);
    assert_eq!(e.authority, Mode::Operator);
    // d = 0.25 exactly: not below tau_auto * thr, stay.
    m.observe_operator_action(5, &[0.5]);
    let e = eval(&mut m, 0.6, 1.0, 5);
    assert_eq!((e.authority, e.switched), (Mode::Operator, false));
    // d = 0.49^2 = 0.2401 < 0.25 (the action of step 5 serves step 6: lag 1), even though
    // the classifier now says unsafe: cut-out.
    let e = eval(&mut m, -0.5, 0.99, 6);
    assert_eq!(
        (e.mode, e.authority, e.switched, e.accepted),
        (Mode::Operator, Mode::Policy, true, true)
    );
    // Under policy authority the classifier decides again: unsafe -> straight back.
    let e = eval(&mut m, -0.5, 0.99, 7);
    assert_eq!((e.authority, e.switched), (Mode::Operator, true));
    // An operator action two steps old is too old for the default lag of 1.
    m.observe_operator_action(8, &[0.0]);
    let e = eval(&mut m, 0.6, 0.0, 10);
    assert_eq!((e.authority, e.reason), (Mode::Operator, Reason::Empty));
    // A wrong-sized action is refused and leaves none (fail safe).
    m.observe_operator_action(11, &[0.0, 0.0]);
    let e = eval(&mut m, 0.6, 0.0, 11);
    assert_eq!((e.authority, e.reason), (Mode::Operator, Reason::Empty));
    // A forced release: policy in control, no switch recorded until it decides.
    m.force_authority(Mode::Policy);
    assert_eq!(m.authority(), Mode::Policy);
    let e = eval(&mut m, 0.6, 0.0, 12);
    assert_eq!((e.authority, e.switched), (Mode::Policy, false));
    // With switching off (calibration, --forced) decisions are made but authority stays.
    m.set_switching(false);
    let e = eval(&mut m, -0.6, 0.0, 13);
    assert_eq!(
        (e.accepted, e.authority, e.switched),
        (false, Mode::Policy, false)
    );
}

#[test]
fn replay_gives_lazydagger_the_recorded_operator_actions() {
    // Proposals equal to the demonstrated actions: under operator authority the first
    // evaluation (step 0) compares the proposal with the recorded action (d = 0): cut-out.
    let spec = Spec {
        trajectories: 1,
        steps: 40,
        views: 1,
        dim: 2,
        action_dim: 1,
        horizon: 4,
        ..Spec::default()
    };
    let mut t = synthetic::trajectories(&spec).remove(0);
    let actions = t.actions.clone().unwrap();
    let (h, p) = t.proposals.as_mut().unwrap();
    for (s, a) in actions.iter().enumerate() {
        p[s * *h] = *a;
    }
    let memory = Memory::build(
        std::slice::from_ref(&t),
        BuildOptions {
            chunk_steps: 4,
            dtype: Dtype::F32,
            shard_entries: None,
            compact: false,
        },
    )
    .unwrap();
    let mut m = crafted_lazydagger(Mode::Operator);
    let mut q = Query::with_shape(1, 2, 4, 1);
    let mut events = Vec::new();
    crate::replay::replay(
        &mut m,
        &memory,
        &t,
        &ScheduleConfig::default(),
        Mode::Operator,
        &mut q,
        &mut |e| events.push(e.clone()),
    )
    .unwrap();
    assert_eq!(events[0].mode, Mode::Operator);
    assert!(
        events[0].switched && events[0].authority == Mode::Policy,
        "{:?}",
        events[0]
    );
    assert!(events[0].scores.as_ref().unwrap().action_risk < 1e-12);
}

#[test]
fn rnd_replays_a_trajectory_on_the_schedule() {
    // Trained on the very trajectory it replays, RND under policy authority stays below
    // lambda on most evaluations; under operator authority it hands back after W_rec
    // consecutive low ones at the operator rate (every step at 30 Hz), not before.
    let spec = Spec {
        trajectories: 1,
        steps: 90,
        views: 2,
        dim: 8,
        horizon: 4,
        ..Spec::default()
    };
    let t = synthetic::trajectories(&spec).remove(0);
    let settings = RndSettings {
        hidden: vec![32],
        out_dim: 8,
        steps: 300,
        batch: 32,
        dwell: 5,
        ..Default::default()
    };
    let fit = RndFit::fit(std::slice::from_ref(&t), &settings).unwrap();
    let memory = Memory::build(
        std::slice::from_ref(&t),
        BuildOptions {
            chunk_steps: 4,
            dtype: Dtype::F32,
            shard_entries: None,
            compact: false,
        },
    )
    .unwrap();
    let mut m = RndDagger::new(fit, Mode::Operator);
    m.set_switching(true);
    let mut q = Query::with_shape(2, 8, 4, 14);
    let mut events = Vec::new();
    crate::replay::replay(
        &mut m,
        &memory,
        &t,
        &ScheduleConfig::default(),
        Mode::Operator,
        &mut q,
        &mut |e| events.push(e.clone()),
    )
    .unwrap();
    // The first switch back is at the first evaluation that completes 5 consecutive lows.
    let lambda = m.fit().lambda();
    let mut run = 0;
    let mut expected = None;
    for (i, e) in events.iter().enumerate() {
        let s = e.scores.as_ref().unwrap().action_risk;
        run = if s <= lambda { run + 1 } else { 0 };
        if run == 5 {
            expected = Some(i);
            break;
        }
    }
    let first = events.iter().position(|e| e.switched);
    assert_eq!(first, expected);
    let i = first.expect("hands back within the trajectory");
    assert_eq!(
        events[i].step, i as u64,
        "operator evaluations are every step"
    );
    assert!(events[..i].iter().all(|e| e.authority == Mode::Operator));
}

fn rnd_with_lambda(mean: f64, dwell: usize) -> RndDagger {
    let mut rng = Rng::new(0);
    let net = Mlp::new(&[2, 1, 1], &mut rng);
    let fit = RndFit {
        settings: RndSettings {
            dwell,
            ..Default::default()
        },
        views: 1,
        dim: 2,
        mean_score: mean,
        samples: 1,
        input: None,
        target: net.clone(),
        predictor: net,
    };
    RndDagger::new(fit, Mode::Policy)
}

#[test]
fn rnd_hands_back_after_exactly_w_consecutive_low_scores() {
    for w in [1usize, 5, 30] {
        // mean 1, multiple 2: lambda = 2.
        let mut m = rnd_with_lambda(1.0, w);
        assert!((m.fit().lambda() - 2.0).abs() < 1e-15);
        let mut step = 0u64;
        let mut d = |m: &mut RndDagger, x: f64| {
            step += 1;
            m.decide(x, step).clone()
        };
        // m = lambda is not above it: the policy keeps control.
        let e = d(&mut m, 2.0);
        assert_eq!(
            (e.authority, e.accepted, e.switched),
            (Mode::Policy, true, false)
        );
        assert_eq!(e.scores.as_ref().unwrap().action_risk, 2.0);
        assert_eq!(e.scores.as_ref().unwrap().visual_support, -2.0);
        // One value above lambda: the expert takes control at once.
        let e = d(&mut m, 2.0001);
        assert_eq!((e.authority, e.switched), (Mode::Operator, true));
        // w - 1 low values, then a high one: the count starts again.
        for i in 1..w {
            let e = d(&mut m, 0.5);
            assert_eq!((e.authority, e.counter), (Mode::Operator, i));
        }
        let e = d(&mut m, 3.0);
        assert_eq!(
            (e.authority, e.counter, e.accepted),
            (Mode::Operator, 0, false)
        );
        // Now w low values: the policy resumes at exactly the w-th.
        for i in 1..w {
            let e = d(&mut m, 2.0);
            assert_eq!(
                (e.authority, e.switched, e.counter),
                (Mode::Operator, false, i)
            );
        }
        let e = d(&mut m, 1.0);
        assert_eq!(
            (e.mode, e.authority, e.switched, e.counter),
            (Mode::Operator, Mode::Policy, true, 0),
            "W_rec = {w}"
        );
        // A forced takeover starts the dwell count from zero.
        m.force_authority(Mode::Operator);
        if w > 1 {
            let e = d(&mut m, 1.0);
            assert_eq!((e.authority, e.counter), (Mode::Operator, 1));
        }
    }
}

/// Naive f64 MLP forward from the definition (ReLU between layers).
fn naive_forward(mlp: &Mlp, x: &[f64]) -> Vec<f64> {
    let mut a = x.to_vec();
    for (l, layer) in mlp.layers.iter().enumerate() {
        a = (0..layer.outputs)
            .map(|o| {
                let s = layer.bias[o] as f64
                    + (0..layer.inputs)
                        .map(|i| layer.weight[o * layer.inputs + i] as f64 * a[i])
                        .sum::<f64>();
                if l + 1 < mlp.layers.len() {
                    s.max(0.0)
                } else {
                    s
                }
            })
            .collect();
    }
    a
}

fn naive_normalised(step: &[f32], c: usize, d: usize) -> Vec<f64> {
    let mut out = Vec::new();
    for v in 0..c {
        let x: Vec<f64> = step[v * d..(v + 1) * d].iter().map(|x| *x as f64).collect();
        let n = x.iter().map(|y| y * y).sum::<f64>().sqrt();
        out.extend(x.iter().map(|y| y / n));
    }
    out
}

#[test]
fn rnd_lambda_is_twice_the_mean_training_score_of_a_naive_reference() {
    // Three steps of C = 2, D = 2 (hand-written), small networks.
    let emb = vec![
        1.0, 0.0, 0.0, 2.0, //
        3.0, 4.0, 1.0, 1.0, //
        -1.0, 2.0, 5.0, -1.0,
    ];
    let t = traj("tiny", 2, 2, 1, emb.clone(), vec![0.0, 0.0, 0.0], None);
    let settings = RndSettings {
        hidden: vec![5],
        out_dim: 3,
        steps: 20,
        batch: 2,
        standardize: true,
        ..Default::default()
    };
    let fit = RndFit::fit(&[t], &settings).unwrap();
    // RND's observation normalisation by hand: per-dimension mean and population standard
    // deviation of the three normalised rows, then clipped to [-5, 5].
    let rows: Vec<Vec<f64>> = (0..3)
        .map(|s| naive_normalised(&emb[s * 4..(s + 1) * 4], 2, 2))
        .collect();
    let mean: Vec<f64> = (0..4)
        .map(|k| rows.iter().map(|r| r[k]).sum::<f64>() / 3.0)
        .collect();
    let sd: Vec<f64> = (0..4)
        .map(|k| (rows.iter().map(|r| (r[k] - mean[k]).powi(2)).sum::<f64>() / 3.0).sqrt())
        .collect();
    let scores: Vec<f64> = (0..3)
        .map(|s| {
            let x: Vec<f64> = (0..4)
                .map(|k| ((rows[s][k] - mean[k]) / sd[k]).clamp(-5.0, 5.0))
                .collect();
            let a = naive_forward(&fit.target, &x);
            let b = naive_forward(&fit.predictor, &x);
            a.iter()
                .zip(&b)
                .map(|(p, q)| (p - q) * (p - q))
                .sum::<f64>()
        })
        .collect();
    let mean = (scores[0] + scores[1] + scores[2]) / 3.0;
    assert!(
        (fit.mean_score - mean).abs() < 1e-5 * (1.0 + mean),
        "{} vs {mean}",
        fit.mean_score
    );
    assert!((fit.lambda() - 2.0 * mean).abs() < 2e-5 * (1.0 + mean));
    assert_eq!(fit.samples, 3);
    assert_eq!(fit.thresholds().policy.action_risk, fit.lambda());
}

/// C = 2, D = 16 trajectories whose steps come from cluster `a` (proposal = action + small
/// noise: safe) or cluster `b` (proposal off by 1 in every dimension: unsafe).
fn clustered(seed: u64, n_traj: usize, steps: usize) -> Vec<Trajectory> {
    let (c, d, a) = (2, 16, 3);
    let mut centres = Rng::new(99);
    let ca: Vec<f32> = (0..c * d).map(|_| centres.symmetric()).collect();
    let cb: Vec<f32> = (0..c * d).map(|_| centres.symmetric()).collect();
    let mut rng = Rng::new(seed);
    (0..n_traj)
        .map(|i| {
            let (mut emb, mut act, mut prop) = (Vec::new(), Vec::new(), Vec::new());
            for s in 0..steps {
                let unsafe_step = rng.below(3) == 0;
                let centre = if unsafe_step { &cb } else { &ca };
                emb.extend(centre.iter().map(|x| x + 0.3 * rng.symmetric()));
                for k in 0..a {
                    let x = ((s as f32) * 0.1 + k as f32).sin();
                    act.push(x);
                    prop.push(if unsafe_step {
                        x + 1.0
                    } else {
                        x + 0.02 * rng.symmetric()
                    });
                }
            }
            traj(&format!("c{i}"), c, d, a, emb, act, Some((1, prop)))
        })
        .collect()
}

#[test]
fn lazydagger_classifier_separates_an_unsafe_cluster() {
    let train = clustered(1, 4, 60);
    let settings = LazyDaggerSettings {
        hidden: vec![32, 32],
        steps: 300,
        batch: 64,
        ..Default::default()
    };
    let fit = LazyDaggerFit::fit(&train, &settings).unwrap();
    assert!(
        fit.unsafe_fraction > 0.2 && fit.unsafe_fraction < 0.5,
        "{}",
        fit.unsafe_fraction
    );
    // Held-out steps of both clusters: labels from their own discrepancies.
    let test = clustered(2, 2, 60);
    let disc = super::lazydagger::discrepancies(&test).unwrap();
    let (_, _, x) = observations(&test).unwrap();
    let mut trace = Default::default();
    let correct = disc
        .iter()
        .enumerate()
        .filter(|(i, d)| {
            let p = fit.classify(&x[i * 32..(i + 1) * 32], &mut trace);
            (p >= 0.5) == (**d < fit.safety_threshold)
        })
        .count();
    let accuracy = correct as f64 / disc.len() as f64;
    assert!(accuracy >= 0.95, "held-out accuracy {accuracy}");
    assert!(fit.train_accuracy >= 0.95, "{}", fit.train_accuracy);
}

#[test]
fn rnd_scores_out_of_distribution_embeddings_higher() {
    let spec = Spec {
        trajectories: 6,
        steps: 60,
        views: 2,
        dim: 16,
        seed: 5,
        ..Spec::default()
    };
    let all = synthetic::trajectories(&spec);
    let (train, held_out) = all.split_at(4);
    let settings = RndSettings {
        hidden: vec![64],
        out_dim: 16,
        steps: 400,
        batch: 64,
        ..Default::default()
    };
    let fit = RndFit::fit(train, &settings).unwrap();
    let mut trace = Default::default();
    let (_, _, x) = observations(held_out).unwrap();
    let inside: Vec<f64> = x.chunks(32).map(|o| fit.score(o, &mut trace)).collect();
    let (ood, _) = synthetic::unit_queries(120, 2, 16, 77);
    let outside: Vec<f64> = ood.chunks(32).map(|o| fit.score(o, &mut trace)).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let lambda = fit.lambda();
    let frac_above = |v: &[f64]| v.iter().filter(|m| **m > lambda).count() as f64 / v.len() as f64;
    assert!(
        mean(&outside) > 3.0 * mean(&inside),
        "{} vs {}",
        mean(&outside),
        mean(&inside)
    );
    assert!(frac_above(&outside) >= 0.9, "{}", frac_above(&outside));
    let (_, _, xt) = observations(train).unwrap();
    let trained: Vec<f64> = xt.chunks(32).map(|o| fit.score(o, &mut trace)).collect();
    // Training observations sit well below lambda; held-out demonstrations of the same phases
    // (fresh noise) score higher than the training ones (here about 1 in 4 above lambda: the
    // rule's false triggers), random directions all above it.
    assert!(frac_above(&trained) <= 0.1, "{}", frac_above(&trained));
    assert!(frac_above(&inside) <= 0.35, "{}", frac_above(&inside));
    // Through the monitor: an OOD query takes control from the policy.
    let mut m = RndDagger::new(fit, Mode::Policy);
    let q = Query::new(&ood[..32], &[0.0], 2, 16, 1, 1).unwrap();
    let e = m.evaluate(&q, 0).unwrap();
    assert_eq!(e.authority, Mode::Operator);
}

fn small_rnd(seed: u64) -> RndFit {
    let spec = Spec {
        trajectories: 2,
        steps: 20,
        views: 1,
        dim: 8,
        ..Spec::default()
    };
    let settings = RndSettings {
        hidden: vec![8],
        out_dim: 4,
        steps: 30,
        batch: 16,
        seed,
        standardize: true,
        ..Default::default()
    };
    RndFit::fit(&synthetic::trajectories(&spec), &settings).unwrap()
}

fn small_lazy(seed: u64) -> LazyDaggerFit {
    let settings = LazyDaggerSettings {
        hidden: vec![8],
        steps: 30,
        batch: 16,
        seed,
        ..Default::default()
    };
    LazyDaggerFit::fit(&clustered(3, 1, 30), &settings).unwrap()
}

#[test]
fn a_seed_reproduces_the_fit_and_another_does_not() {
    assert_eq!(small_rnd(4), small_rnd(4));
    assert_ne!(small_rnd(4).predictor, small_rnd(5).predictor);
    assert_eq!(small_lazy(4), small_lazy(4));
    assert_ne!(small_lazy(4).classifier, small_lazy(5).classifier);
}

#[test]
fn files_round_trip_and_open_as_monitors() {
    let dir = tempfile::tempdir().unwrap();
    let lazy = small_lazy(1);
    let rnd = small_rnd(1);
    let (pl, pr) = (
        dir.path().join("lazy.safetensors"),
        dir.path().join("rnd.safetensors"),
    );
    lazy.save(&pl).unwrap();
    rnd.save(&pr).unwrap();
    // The same fit writes the same bytes.
    let again = dir.path().join("again.safetensors");
    lazy.save(&again).unwrap();
    assert_eq!(std::fs::read(&pl).unwrap(), std::fs::read(&again).unwrap());
    match Baseline::load(&pl).unwrap() {
        Baseline::LazyDagger(f) => assert_eq!(f, lazy),
        other => panic!("{other:?}"),
    }
    match Baseline::load(&pr).unwrap() {
        Baseline::Rnd(f) => assert_eq!(f, rnd),
        other => panic!("{other:?}"),
    }
    // Options: the dwell and multiple replace the file's for RND only.
    let opts = OpenOptions {
        start: Mode::Operator,
        dwell: Some(30),
        lambda_multiple: Some(3.0),
        max_action_lag: None,
    };
    match open_baseline(BaselineKind::Rnd, &pr, &opts).unwrap() {
        Baseline::Rnd(f) => {
            assert_eq!(f.settings.dwell, 30);
            assert!((f.lambda() - 3.0 * rnd.mean_score).abs() < 1e-12);
        }
        other => panic!("{other:?}"),
    }
    let m = open(BaselineKind::Rnd, &pr, &opts).unwrap();
    assert_eq!(m.authority(), Mode::Operator);
    let open_err = |k, p: &Path, o: &OpenOptions| match open(k, p, o) {
        Ok(_) => panic!("{} opened as {k}", p.display()),
        Err(e) => e.to_string(),
    };
    let e = open_err(BaselineKind::LazyDagger, &pl, &opts);
    assert!(e.contains("RND-DAgger settings"), "{e}");
    let lag = OpenOptions {
        max_action_lag: Some(3),
        ..OpenOptions::default()
    };
    match open_baseline(BaselineKind::LazyDagger, &pl, &lag).unwrap() {
        Baseline::LazyDagger(f) => assert_eq!(f.settings.max_action_lag, 3),
        other => panic!("{other:?}"),
    }
    let e = open_err(BaselineKind::Rnd, &pr, &lag);
    assert!(e.contains("max_action_lag is a LazyDAgger setting"), "{e}");
    let e = open_err(BaselineKind::LazyDagger, &pr, &OpenOptions::default());
    assert!(
        e.contains("rnd.safetensors") && e.contains("holds a rnd baseline, not lazydagger"),
        "{e}"
    );
    let bad = OpenOptions {
        dwell: Some(0),
        ..OpenOptions::default()
    };
    let e = open_err(BaselineKind::Rnd, &pr, &bad);
    assert!(e.contains("dwell"), "{e}");
}

#[test]
fn bad_files_are_named_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("b.safetensors");
    let err = |p: &Path| Baseline::load(p).unwrap_err().to_string();

    let e = err(&dir.path().join("missing.safetensors"));
    assert!(e.contains("missing.safetensors"), "{e}");
    let e = err(dir.path());
    assert!(e.contains("baseline file"), "{e}");

    std::fs::write(&p, b"not a tensor file at all").unwrap();
    let e = err(&p);
    assert!(
        e.contains("b.safetensors") && e.contains("not a safetensors file"),
        "{e}"
    );

    // A trajectory-like safetensors file without our metadata.
    let plain = safetensors::serialize(
        [(
            "x",
            safetensors::tensor::TensorView::new(StDtype::F32, vec![1], &[0u8; 4]).unwrap(),
        )],
        None,
    )
    .unwrap();
    std::fs::write(&p, plain).unwrap();
    assert!(
        err(&p).contains("metadata has no `autointervene_baseline` entry"),
        "{}",
        err(&p)
    );

    // Our file with a layer missing, a NaN weight, bad settings, a wrong kind.
    let lazy = small_lazy(1);
    let mut broken = lazy.clone();
    broken.classifier.layers.pop();
    broken.save(&p).unwrap();
    let e = err(&p);
    assert!(e.contains("tensor classifier.1.weight is missing"), "{e}");

    let mut nan = lazy.clone();
    nan.classifier.layers[0].weight[3] = f32::NAN;
    nan.save(&p).unwrap();
    let e = err(&p);
    assert!(
        e.contains("classifier.0.weight") && e.contains("non-finite"),
        "{e}"
    );

    let mut shape = lazy.clone();
    shape.settings.hidden = vec![9];
    shape.save(&p).unwrap();
    let e = err(&p);
    assert!(
        e.contains("classifier.0.weight has shape [8, 32], expected [9, 32]"),
        "{e}"
    );

    let mut unstandardized = small_rnd(1);
    unstandardized.input = None;
    unstandardized.save(&p).unwrap();
    let e = err(&p);
    assert!(e.contains("tensor input.mean is missing"), "{e}");

    let mut settings = lazy.clone();
    settings.settings.tau_auto = -1.0;
    settings.save(&p).unwrap();
    let e = err(&p);
    assert!(e.contains("tau_auto = -1"), "{e}");

    let mut meta = HashMap::new();
    meta.insert(
        META_KEY.to_string(),
        format!(r#"{{"format": "{FORMAT}", "kind": "thrifty", "settings": {{}}}}"#),
    );
    let bytes = safetensors::serialize(
        [(
            "x",
            safetensors::tensor::TensorView::new(StDtype::F32, vec![1], &[0u8; 4]).unwrap(),
        )],
        Some(meta),
    )
    .unwrap();
    std::fs::write(&p, bytes).unwrap();
    let e = err(&p);
    assert!(
        e.contains("metadata `kind`: unknown baseline `thrifty`"),
        "{e}"
    );
}

#[test]
fn queries_of_another_shape_are_refused() {
    let mut m = RndDagger::new(small_rnd(1), Mode::Policy);
    let q = Query::new(&[1.0; 16], &[0.0], 2, 8, 1, 1).unwrap();
    let e = m.evaluate(&q, 0).unwrap_err().to_string();
    assert!(
        e.contains("(C, D, A) = (2, 8, 1)") && e.contains("(1, 8, any)"),
        "{e}"
    );
    let mut l = crafted_lazydagger(Mode::Policy);
    let q = Query::new(&[1.0, 0.0], &[0.0, 0.0], 1, 2, 1, 2).unwrap();
    assert!(l.evaluate(&q, 0).is_err());
}
