//! The conformance suite every [`RetrievalBackend`] must pass.
//!
//! Each case builds a memory, asks the backend under test, and checks its answer against the
//! plain definition ([`naive_top_k`], every entry scored in f64). Backend f32 scores must be
//! within [`F32_SCORE_TOLERANCE`] of the exact ones, the raw ranking may differ only among
//! entries whose exact scores lie that close, and after [`rescore`] of the
//! [`candidates_for`]`(k)` candidates the answer must equal the definition exactly.
//!
//! The CPU backend runs it for every instruction set in its unit tests; the GPU backend runs
//! it on lavapipe in CI.

use std::ops::Range;
use std::sync::Arc;

use super::{
    candidates_for, exact_top_k, naive_top_k, rescore, Hit, Neighbour, RetrievalBackend, Scope,
};
use crate::memory::{BuildOptions, Dtype, Memory};
use crate::synthetic::{self, Spec};

/// Largest allowed difference between a backend's f32 score and the exact score.
pub const F32_SCORE_TOLERANCE: f64 = 1e-5;

/// Makes the backend under test for a memory.
pub type Factory<'a> = dyn FnMut(Arc<Memory>) -> Box<dyn RetrievalBackend> + 'a;

/// One memory configuration of the suite.
#[derive(Debug, Clone)]
pub struct Case {
    /// A label for failure messages.
    pub name: String,
    /// The trajectories.
    pub spec: Spec,
    /// Storage.
    pub dtype: Dtype,
    /// Shard size (small values exercise shard boundaries).
    pub shard_entries: Option<u32>,
}

/// The standard cases: f32 and f16, odd widths, small shards, duplicated steps (exact ties).
pub fn standard_cases() -> Vec<Case> {
    let mut cases = Vec::new();
    for dtype in [Dtype::F32, Dtype::F16] {
        cases.push(Case {
            name: format!("{dtype} d=64 one shard"),
            spec: Spec {
                trajectories: 6,
                steps: 80,
                jitter: 20,
                dim: 64,
                seed: 7,
                ..Spec::default()
            },
            dtype,
            shard_entries: None,
        });
        cases.push(Case {
            name: format!("{dtype} d=37 shards of 50"),
            spec: Spec {
                trajectories: 5,
                steps: 70,
                jitter: 10,
                dim: 37,
                views: 2,
                seed: 11,
                ..Spec::default()
            },
            dtype,
            shard_entries: Some(50),
        });
        cases.push(Case {
            name: format!("{dtype} duplicated steps (ties), shards of 64"),
            spec: Spec {
                trajectories: 4,
                steps: 30,
                dim: 48,
                repeat: 3,
                noise: 0.05,
                seed: 13,
                ..Spec::default()
            },
            dtype,
            shard_entries: Some(64),
        });
        cases.push(Case {
            name: format!("{dtype} d=1024 c=3 large scan"),
            spec: Spec {
                trajectories: 4,
                steps: 5200,
                dim: 1024,
                views: 3,
                seed: 17,
                ..Spec::default()
            },
            dtype,
            shard_entries: Some(8192),
        });
    }
    cases
}

/// Builds the memory of a case (`H_r = 5`).
pub fn build(case: &Case) -> Arc<Memory> {
    let trajectories = synthetic::trajectories(&case.spec);
    Arc::new(
        Memory::build(
            &trajectories,
            BuildOptions {
                chunk_steps: 5,
                dtype: case.dtype,
                shard_entries: case.shard_entries,
                // f16 memories carry the compact tier (CPU backends scan it when pruning).
                compact: case.dtype == Dtype::F16,
            },
        )
        .expect("case memory builds"),
    )
}

/// Queries near the memory: steps of trajectories generated like the memory's but not in it,
/// plus exact copies of stored steps (so the best score is a tie among duplicates, or 1).
pub fn queries(case: &Case, memory: &Memory, n: usize) -> (Vec<f32>, Vec<f64>) {
    let (c, d) = (memory.views(), memory.dim());
    let mut q32 = Vec::with_capacity(n * c * d);
    let mut q64 = Vec::with_capacity(n * c * d);
    let mut row = vec![0f64; d];
    for j in 0..n {
        if j % 3 == 2 {
            // A stored entry, exactly.
            let e = ((j as u64 * 7919) % memory.len() as u64) as u32;
            for v in 0..c {
                memory.embedding_f64(e, v, &mut row);
                let norm = row.iter().map(|x| x * x).sum::<f64>().sqrt();
                for x in &row {
                    q64.push(x / norm);
                    q32.push((x / norm) as f32);
                }
            }
        } else {
            let t = synthetic::trajectory(&case.spec, 10_000 + j);
            let step = (j * 13) % t.steps;
            for v in 0..c {
                let x = &t.embeddings[(step * c + v) * d..(step * c + v + 1) * d];
                let norm = x.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt();
                for y in x {
                    q64.push(*y as f64 / norm);
                    q32.push((*y as f64 / norm) as f32);
                }
            }
        }
    }
    (q32, q64)
}

/// Checks one backend answer against the definition. Panics with a description on failure.
///
/// `want` is [`naive_top_k`] of the same query and scope with `candidates_for(k)` entries.
pub fn check_answer(
    memory: &Memory,
    query64: &[f64],
    scope: Scope<'_>,
    k: usize,
    raw: &[Hit],
    want: &[Neighbour],
    what: &str,
) {
    let expected_len = scope.count(memory.len()).min(candidates_for(k));
    assert_eq!(
        raw.len(),
        expected_len,
        "{what}: backend returned {} hits, expected {expected_len}",
        raw.len()
    );
    // Sorted, in scope, scores accurate.
    let (c, d) = (memory.views(), memory.dim());
    let mut row = vec![0f64; d];
    for w in raw.windows(2) {
        assert!(
            !w[1].better_than(&w[0]),
            "{what}: hits out of order: {:?}",
            &w
        );
    }
    for h in raw {
        let inside = match scope {
            Scope::All => (h.entry as usize) < memory.len(),
            Scope::Ranges(r) => r.iter().any(|r| r.contains(&h.entry)),
        };
        assert!(inside, "{what}: entry {} is outside the scope", h.entry);
        let exact = super::exact_score(memory, query64, h.entry, c, d, &mut row);
        assert!(
            (h.score as f64 - exact).abs() <= F32_SCORE_TOLERANCE,
            "{what}: entry {} score {} vs exact {exact}",
            h.entry,
            h.score
        );
    }
    // The raw ranking may differ from the exact one only among near-ties.
    if let Some(last) = raw.last() {
        for w in want.iter().take(raw.len()) {
            if !raw.iter().any(|h| h.entry == w.entry) {
                assert!(
                    (w.score - last.score as f64).abs() <= 2.0 * F32_SCORE_TOLERANCE,
                    "{what}: exact top entry {} (score {}) missing, last returned score {}",
                    w.entry,
                    w.score,
                    last.score
                );
            }
        }
    }
    // After exact rescoring the answer is the definition's.
    let mut refined: Vec<Neighbour> = Vec::new();
    let mut buf = Vec::new();
    rescore(memory, query64, raw, k, &mut buf, &mut refined);
    let want_k: Vec<Neighbour> = want.iter().take(k).copied().collect();
    let got: Vec<u32> = refined.iter().map(|n| n.entry).collect();
    let exp: Vec<u32> = want_k.iter().map(|n| n.entry).collect();
    assert_eq!(
        got, exp,
        "{what}: rescored top-{k} differs from the definition"
    );
}

/// Scopes used per case: windows inside trajectories, ranges across shard boundaries, a tiny
/// scope smaller than `k`.
pub fn scopes(memory: &Memory) -> Vec<(String, Vec<Range<u32>>)> {
    let n = memory.len() as u32;
    let t = memory.trajectories();
    let mut out = vec![
        ("first trajectory".to_string(), vec![t[0].entry_range()]),
        (
            "windows".to_string(),
            t.iter()
                .map(|t| {
                    let r = t.entry_range();
                    let s = r.start + (r.end - r.start) / 3;
                    s..(s + 40).min(r.end)
                })
                .collect(),
        ),
        (
            "tiny".to_string(),
            std::iter::once(n / 2..n / 2 + 3).collect(),
        ),
        ("straddling".to_string(), vec![1..n / 3, n / 2..n - 1]),
    ];
    for (_, r) in &mut out {
        super::normalize_ranges(r);
    }
    out
}

/// Runs every standard case against backends made by `factory`.
pub fn run_all(factory: &mut Factory<'_>) {
    for case in standard_cases() {
        run_case(&case, factory);
    }
    run_near_ties(factory);
    run_floors(factory);
    run_policy_near_ties(factory, &NEAR_TIE_SPREADS, 2);
}

/// The spreads of [`run_policy_near_ties`]'s memories (issue 33).
pub const NEAR_TIE_SPREADS: [f32; 3] = [1e-5, 1e-6, 1e-7];

/// Runs the standard cases below `max_dim` (the fast ones) against backends made by `factory`.
pub fn run_small(factory: &mut Factory<'_>, max_dim: usize) {
    for case in standard_cases()
        .into_iter()
        .filter(|c| c.spec.dim <= max_dim)
    {
        run_case(&case, factory);
    }
    run_near_ties(factory);
    run_floors(factory);
    run_policy_near_ties(factory, &[1e-6], 1);
}

/// Runs one case: single queries over all entries and over subsets, a batch (small and large
/// enough for a GEMM path), per-segment selection, and `sync` to an appended memory.
pub fn run_case(case: &Case, factory: &mut Factory<'_>) {
    let memory = build(case);
    let mut backend = factory(memory.clone());
    let (c, d) = (memory.views(), memory.dim());
    let n_queries = if d >= 1024 { 4 } else { 9 };
    let (q32, q64) = queries(case, &memory, n_queries);
    let mut out = Vec::new();
    // The definition's answers, computed once per (memory, query, scope, k).
    let mut memo: std::collections::HashMap<(usize, usize, String, usize), Vec<Neighbour>> =
        Default::default();
    let mut want =
        |m: &Memory, j: usize, label: &str, scope: Scope<'_>, k: usize| -> Vec<Neighbour> {
            memo.entry((m.len(), j, label.to_string(), k))
                .or_insert_with(|| {
                    naive_top_k(
                        m,
                        &q64[j * c * d..(j + 1) * c * d],
                        scope,
                        candidates_for(k),
                    )
                })
                .clone()
        };
    for k in [1usize, 16] {
        let kc = candidates_for(k);
        for j in 0..n_queries {
            let (qa, qb) = (
                &q32[j * c * d..(j + 1) * c * d],
                &q64[j * c * d..(j + 1) * c * d],
            );
            backend.top_k(qa, Scope::All, kc, &mut out).expect("top_k");
            let w = want(&memory, j, "all", Scope::All, k);
            check_answer(
                &memory,
                qb,
                Scope::All,
                k,
                &out[0],
                &w,
                &format!("{} k={k} q{j} all", case.name),
            );
            for (label, ranges) in scopes(&memory) {
                let scope = Scope::Ranges(&ranges);
                backend
                    .top_k(qa, scope, kc, &mut out)
                    .expect("top_k subset");
                let w = want(&memory, j, &label, scope, k);
                check_answer(
                    &memory,
                    qb,
                    scope,
                    k,
                    &out[0],
                    &w,
                    &format!("{} k={k} q{j} {label}", case.name),
                );
            }
        }
        // Batches: small (scan path) and large (GEMM path where a backend has one).
        for &nb in &[3usize, 70] {
            let reps: Vec<usize> = (0..nb).map(|i| i % n_queries).collect();
            let batch32: Vec<f32> = reps
                .iter()
                .flat_map(|&j| q32[j * c * d..(j + 1) * c * d].iter().copied())
                .collect();
            for (label, ranges) in [
                ("all", None),
                ("straddling", Some(scopes(&memory)[3].1.clone())),
            ] {
                let scope = match &ranges {
                    None => Scope::All,
                    Some(r) => Scope::Ranges(r),
                };
                backend
                    .top_k(&batch32, scope, kc, &mut out)
                    .expect("batched top_k");
                assert_eq!(out.len(), nb, "{}: batch result count", case.name);
                for (i, &j) in reps.iter().enumerate() {
                    let w = want(&memory, j, label, scope, k);
                    check_answer(
                        &memory,
                        &q64[j * c * d..(j + 1) * c * d],
                        scope,
                        k,
                        &out[i],
                        &w,
                        &format!("{} k={k} batch {nb} {label} #{i}", case.name),
                    );
                }
            }
        }
        // Per-segment selection over every trajectory.
        let segments: Vec<Range<u32>> = memory
            .trajectories()
            .iter()
            .map(|t| t.entry_range())
            .collect();
        for j in 0..n_queries.min(3) {
            backend
                .top_k_per_segment(&q32[j * c * d..(j + 1) * c * d], &segments, kc, &mut out)
                .expect("per segment");
            assert_eq!(out.len(), segments.len());
            for (s, seg) in segments.iter().enumerate() {
                let ranges = [seg.clone()];
                let w = want(
                    &memory,
                    j,
                    &format!("segment {s}"),
                    Scope::Ranges(&ranges),
                    k,
                );
                check_answer(
                    &memory,
                    &q64[j * c * d..(j + 1) * c * d],
                    Scope::Ranges(&ranges),
                    k,
                    &out[s],
                    &w,
                    &format!("{} k={k} segment {s} q{j}", case.name),
                );
            }
        }
    }
    // Appended memory: the backend follows with `sync` and sees the new entries.
    let extra = synthetic::trajectories(&Spec {
        trajectories: 2,
        seed: case.spec.seed + 100,
        ..case.spec.clone()
    });
    let grown = Arc::new(memory.append(&extra).expect("append"));
    backend.sync(grown.clone()).expect("sync");
    let tail: Vec<Range<u32>> = std::iter::once(memory.len() as u32..grown.len() as u32).collect();
    for j in 0..2 {
        let (qa, qb) = (
            &q32[j * c * d..(j + 1) * c * d],
            &q64[j * c * d..(j + 1) * c * d],
        );
        backend
            .top_k(qa, Scope::All, candidates_for(16), &mut out)
            .expect("top_k after sync");
        let w = want(&grown, j, "all", Scope::All, 16);
        check_answer(
            &grown,
            qb,
            Scope::All,
            16,
            &out[0],
            &w,
            &format!("{} after sync, all", case.name),
        );
        backend
            .top_k(qa, Scope::Ranges(&tail), candidates_for(16), &mut out)
            .expect("tail");
        let w = want(&grown, j, "tail", Scope::Ranges(&tail), 16);
        check_answer(
            &grown,
            qb,
            Scope::Ranges(&tail),
            16,
            &out[0],
            &w,
            &format!("{} after sync, new entries", case.name),
        );
    }
    // Bad input is an error, not a panic.
    assert!(backend
        .top_k(&q32[..c * d - 1], Scope::All, 4, &mut out)
        .is_err());
    let past: Vec<Range<u32>> = std::iter::once(0..grown.len() as u32 + 1).collect();
    assert!(backend
        .top_k(&q32[..c * d], Scope::Ranges(&past), 4, &mut out)
        .is_err());
}

/// Adversarial near-ties (issue 13): 300 near-duplicate entries (a robot standing still: unit
/// rows a few f32 ulps apart) among 200 others, so far more than `candidates_for(k) - k` entries
/// score within the f32 scan's rounding of the k-th. The backend's f32 pool of
/// `candidates_for(k)` then provably misses true neighbours (checked with a plain f32 scan
/// here), and [`exact_top_k`] must still return exactly the f64 definition's top k, over the
/// whole memory and over a range, in f32 and f16 storage (where they round to exact ties).
pub fn run_near_ties(factory: &mut Factory<'_>) {
    use crate::trajectory::{Trajectory, TrajectoryMeta};
    let (c, d, n_dup, n_far) = (2usize, 64usize, 300usize, 200usize);
    let mut rng = synthetic::Rng::new(0xA11CE);
    let unit = |v: &mut [f32]| {
        let n = v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x = (*x as f64 / n) as f32);
    };
    let mut base = vec![0f32; c * d];
    base.iter_mut().for_each(|x| *x = rng.symmetric());
    for v in base.chunks_mut(d) {
        unit(v);
    }
    let steps = n_dup + n_far;
    let mut emb = Vec::with_capacity(steps * c * d);
    for t in 0..steps {
        let mut e: Vec<f32> = if t < n_dup {
            // A few ulps (about 1e-8 at these magnitudes) around the base.
            base.iter().map(|x| x + 3e-8 * rng.symmetric()).collect()
        } else {
            (0..c * d).map(|_| rng.symmetric()).collect()
        };
        for v in e.chunks_mut(d) {
            unit(v);
        }
        emb.extend_from_slice(&e);
    }
    let actions: Vec<f32> = (0..steps).map(|t| t as f32).collect();
    let traj = Trajectory::from_parts(
        "near_ties",
        TrajectoryMeta::default(),
        steps,
        c,
        d,
        1,
        emb,
        Some(actions),
        None,
    )
    .expect("near-tie trajectory");
    let mut q64: Vec<f64> = base
        .iter()
        .map(|x| *x as f64 + 1e-9 * rng.symmetric() as f64)
        .collect();
    for v in q64.chunks_mut(d) {
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x /= n);
    }
    let q32: Vec<f32> = q64.iter().map(|x| *x as f32).collect();
    let k = 16;
    let near: Vec<Range<u32>> = std::iter::once(0..n_dup as u32 + 50).collect();
    for dtype in [Dtype::F32, Dtype::F16] {
        let memory = Arc::new(
            Memory::build(
                std::slice::from_ref(&traj),
                BuildOptions {
                    chunk_steps: 1,
                    dtype,
                    shard_entries: Some(128),
                    compact: dtype == Dtype::F16,
                },
            )
            .expect("near-tie memory"),
        );
        // The case is adversarial: a plain f32 scan's best candidates_for(k) miss some of the
        // true top k.
        let want = naive_top_k(&memory, &q64, Scope::All, k);
        let mut row = vec![0f64; d];
        let mut f32_scores: Vec<(f32, u32)> = (0..memory.len() as u32)
            .map(|e| {
                let mut s = f32::INFINITY;
                for v in 0..c {
                    memory.embedding_f64(e, v, &mut row);
                    let dot: f32 = row
                        .iter()
                        .zip(&q32[v * d..(v + 1) * d])
                        .map(|(a, b)| *a as f32 * b)
                        .sum();
                    s = s.min(dot);
                }
                (s, e)
            })
            .collect();
        f32_scores.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let pool: std::collections::HashSet<u32> = f32_scores[..candidates_for(k)]
            .iter()
            .map(|p| p.1)
            .collect();
        // (In f16 the near-duplicates round to one row: exact ties, which the pool must be
        // widened for too, since the entry index breaks them.)
        assert!(
            dtype == Dtype::F16 || want.iter().any(|w| !pool.contains(&w.entry)),
            "{dtype}: the near-tie case is not adversarial for an f32 pool"
        );
        let mut backend = factory(memory.clone());
        for (label, scope) in [("all", Scope::All), ("range", Scope::Ranges(&near))] {
            let want = naive_top_k(&memory, &q64, scope, k);
            let mut hits = Vec::new();
            backend
                .top_k(&q32, scope, candidates_for(k), &mut hits)
                .expect("top_k");
            let mut out = Vec::new();
            let mut row = Vec::new();
            let pool = exact_top_k(
                backend.as_mut(),
                &q32,
                &q64,
                scope,
                k,
                candidates_for(k),
                f32::NEG_INFINITY,
                usize::MAX,
                &mut hits,
                &mut row,
                &mut out,
            )
            .expect("exact_top_k")
            .pool;
            assert_eq!(
                out,
                want,
                "{} {dtype} near ties, {label}: exact_top_k (pool {pool}) differs from the definition",
                backend.name()
            );
            assert!(
                pool > candidates_for(k),
                "{label}: the pool was not widened"
            );
        }
    }
}

/// Certified pruning and warm starts (issue 13): on pooled-feature memories (f32 and f16,
/// shards of 700), a stream of queries along a demonstration the memory does not hold, each
/// searched through [`exact_top_k`] with floors a warm start could give (none, well below,
/// just below and at the `k`-th exact score, too optimistic above it, above every score).
/// The answer is always the definition's; a floor above the `k`-th score must be dropped (the
/// scan repeated without it), one well below it must not.
pub fn run_floors(factory: &mut Factory<'_>) {
    use crate::trajectory::{Trajectory, TrajectoryMeta};
    let (c, d, steps) = (3usize, 40usize, 300usize);
    let ts: Vec<Trajectory> = (0..8)
        .map(|i| {
            Trajectory::from_parts(
                &format!("demo_{i}"),
                TrajectoryMeta::default(),
                steps,
                c,
                d,
                1,
                synthetic::pooled_features(17, c, d, i, steps),
                Some((0..steps).map(|t| t as f32).collect()),
                None,
            )
            .expect("pooled trajectory")
        })
        .collect();
    let stream = synthetic::pooled_features(17, c, d, 1000, steps);
    let k = 16;
    for dtype in [Dtype::F32, Dtype::F16] {
        let memory = Arc::new(
            Memory::build(
                &ts,
                BuildOptions {
                    chunk_steps: 1,
                    dtype,
                    shard_entries: Some(700),
                    compact: dtype == Dtype::F16,
                },
            )
            .expect("pooled memory"),
        );
        let mut backend = factory(memory.clone());
        let tail: Vec<Range<u32>> = std::iter::once(100..1900).collect();
        for step in (0..steps).step_by(23) {
            let mut q64: Vec<f64> = stream[step * c * d..(step + 1) * c * d]
                .iter()
                .map(|x| *x as f64)
                .collect();
            for v in q64.chunks_mut(d) {
                let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                v.iter_mut().for_each(|x| *x /= n);
            }
            let q32: Vec<f32> = q64.iter().map(|x| *x as f32).collect();
            for (label, scope) in [("all", Scope::All), ("range", Scope::Ranges(&tail))] {
                let want = naive_top_k(&memory, &q64, scope, k);
                let kth = want[k - 1].score;
                for (what, floor, dropped) in [
                    ("none", f64::NEG_INFINITY, Some(false)),
                    ("well below", kth - 0.05, Some(false)),
                    ("just below", kth - 1e-4, None),
                    ("at", kth, None),
                    ("above", kth + 0.01, Some(true)),
                    ("above all", 2.0, Some(true)),
                ] {
                    let floor = floor as f32;
                    let mut hits = Vec::new();
                    backend
                        .top_k_above(&q32, scope, candidates_for(k), floor, &mut hits)
                        .expect("top_k_above");
                    let (mut out, mut row) = (Vec::new(), Vec::new());
                    let search = exact_top_k(
                        backend.as_mut(),
                        &q32,
                        &q64,
                        scope,
                        k,
                        candidates_for(k),
                        floor,
                        usize::MAX,
                        &mut hits,
                        &mut row,
                        &mut out,
                    )
                    .expect("exact_top_k");
                    assert_eq!(
                        out,
                        want,
                        "{} {dtype} step {step} {label}, floor {what}: differs from the definition",
                        backend.name()
                    );
                    if let Some(d) = dropped {
                        assert_eq!(
                            search.floor_dropped,
                            d,
                            "{} {dtype} step {step} {label}, floor {what}",
                            backend.name()
                        );
                    }
                }
            }
        }
    }
}

/// One evaluation of [`reference_replay`]: what the SPEC's definitions give in f64.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceEvaluation {
    /// The evaluated step.
    pub step: u64,
    /// References `P_{g*}`, entries in ascending `d_{g*}` (ties by entry order).
    pub references: Vec<u32>,
    /// Visual support `s`.
    pub support: f64,
    /// Smoothed action risk `r_bar`.
    pub smoothed_risk: f64,
    /// Every window at its trajectory's final valid start (`exhausted`: not a calibration sample).
    pub exhausted: bool,
}

/// SPEC.md sections 2-7 written out plainly in f64 for a replay with switching disabled, as an
/// independent reference for the monitor: every entry of the scope scored from the stored
/// vectors, sorted, windows kept as `(trajectory, u)` pairs, sigma from `demos` (the memory's
/// trajectories, in order). No backend, no pruning, no shared code with the monitor.
pub fn reference_replay(
    memory: &Memory,
    demos: &[crate::trajectory::Trajectory],
    trajectory: &crate::trajectory::Trajectory,
    config: &crate::config::Config,
    start: crate::monitor::Mode,
) -> Vec<ReferenceEvaluation> {
    use crate::monitor::Mode;
    let mc = &config.monitor;
    let (c, d, h, a) = (
        memory.views(),
        memory.dim(),
        mc.chunk_steps,
        trajectory.action_dim,
    );
    // Entries (i, u) in order, and sigma over every step of every trajectory.
    let mut entries: Vec<(usize, usize)> = Vec::new();
    let mut last = Vec::new();
    for (i, t) in demos.iter().enumerate() {
        for u in 0..=(t.steps - h) {
            entries.push((i, u));
        }
        last.push(t.steps - h);
    }
    assert_eq!(entries.len(), memory.len(), "reference entries");
    let mut sigma = vec![0f64; a];
    for (k, s) in sigma.iter_mut().enumerate() {
        let xs: Vec<f64> = demos
            .iter()
            .flat_map(|t| {
                let acts = t.actions.as_ref().expect("actions");
                (0..t.steps).map(move |u| acts[u * a + k] as f64)
            })
            .collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        *s = if var.sqrt() < 1e-6 { 1.0 } else { var.sqrt() };
    }
    let mut row = vec![0f64; d];
    let score = |q: &[f64], e: u32, row: &mut Vec<f64>| -> f64 {
        (0..c)
            .map(|v| {
                memory.embedding_f64(e, v, row);
                row.iter()
                    .zip(&q[v * d..(v + 1) * d])
                    .map(|(x, y)| x * y)
                    .sum::<f64>()
            })
            .fold(f64::INFINITY, f64::min)
    };
    let (first, stride) = match start {
        Mode::Policy => (
            (config.schedule.warmup_s * config.schedule.policy_action_hz).round_ties_even() as u64,
            (config.schedule.policy_action_hz / config.schedule.policy_eval_hz).round_ties_even()
                as u64,
        ),
        Mode::Operator => (
            0,
            (config.schedule.policy_action_hz / config.schedule.operator_eval_hz).round_ties_even()
                as u64,
        ),
    };
    let mut windows: Option<(Vec<(usize, usize)>, u64)> = None;
    let mut history: Vec<f64> = Vec::new();
    let mut out = Vec::new();
    let mut t = first;
    while t < trajectory.steps as u64 {
        let emb = trajectory.step_embeddings(t as usize);
        let mut q = vec![0f64; c * d];
        for v in 0..c {
            let x = &emb[v * d..(v + 1) * d];
            let n = x.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt();
            for k in 0..d {
                q[v * d + k] = x[k] as f64 / n;
            }
        }
        let all: Vec<f64> = (0..entries.len() as u32)
            .map(|e| score(&q, e, &mut row))
            .collect();
        // The retrieval set R.
        let scope: Vec<u32> = match start {
            Mode::Operator => (0..entries.len() as u32).collect(),
            Mode::Policy => {
                if windows.is_none() {
                    let mut best: Vec<(usize, usize, f64)> = Vec::new();
                    for (e, &(i, u)) in entries.iter().enumerate() {
                        match best.last_mut() {
                            Some(b) if b.0 == i => {
                                if all[e] > b.2 {
                                    *b = (i, u, all[e]);
                                }
                            }
                            _ => best.push((i, u, all[e])),
                        }
                    }
                    best.sort_by(|x, y| y.2.total_cmp(&x.2).then(x.0.cmp(&y.0)));
                    best.truncate(mc.j);
                    windows = Some((best.iter().map(|b| (b.0, b.1)).collect(), t));
                }
                let (w, _) = windows.as_ref().expect("set");
                (0..entries.len() as u32)
                    .filter(|&e| {
                        let (i, u) = entries[e as usize];
                        w.iter()
                            .any(|&(wi, wu)| wi == i && u >= wu && u < wu + mc.b)
                    })
                    .collect()
            }
        };
        let mut n: Vec<u32> = scope;
        n.sort_by(|&x, &y| all[y as usize].total_cmp(&all[x as usize]).then(x.cmp(&y)));
        n.truncate(mc.k);
        let prop = trajectory.proposal(t as usize).expect("proposals");
        // Per group: P_g and mean_g.
        let mut best_group: Option<(f64, Vec<u32>)> = None;
        for g in &mc.groups {
            let mut dist: Vec<(f64, u32)> = n
                .iter()
                .map(|&e| {
                    let (i, u) = entries[e as usize];
                    let acts = demos[i].actions.as_ref().expect("actions");
                    let mut sum = 0f64;
                    for s in 0..h {
                        for k in g.dims[0]..g.dims[1] {
                            let x =
                                (prop[s * a + k] as f64 - acts[(u + s) * a + k] as f64) / sigma[k];
                            sum += x * x;
                        }
                    }
                    (sum.sqrt(), e)
                })
                .collect();
            dist.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            dist.truncate(mc.m);
            let mean = dist.iter().map(|x| x.0).sum::<f64>() / dist.len() as f64;
            if best_group.as_ref().is_none_or(|b| mean > b.0) {
                best_group = Some((mean, dist.iter().map(|x| x.1).collect()));
            }
        }
        let (risk, references) = best_group.expect("groups");
        let support =
            references.iter().map(|&e| all[e as usize]).sum::<f64>() / references.len() as f64;
        history.push(risk);
        let tail = &history[history.len().saturating_sub(mc.w)..];
        let smoothed_risk = tail.iter().sum::<f64>() / tail.len() as f64;
        let mut exhausted = false;
        if let Some((w, since)) = windows.as_mut() {
            exhausted = w.iter().all(|&(i, u)| u == last[i]);
            if t - *since >= mc.u_win as u64 {
                for (wi, wu) in w.iter_mut() {
                    for &e in &references {
                        let (i, u) = entries[e as usize];
                        if i == *wi {
                            *wu = (*wu).max(u);
                        }
                    }
                }
                *since = t;
            }
        }
        out.push(ReferenceEvaluation {
            step: t,
            references,
            support,
            smoothed_risk,
            exhausted,
        });
        t += stride;
    }
    out
}

/// Numpy's default quantile (linear between order statistics, Hyndman-Fan type 7).
fn quantile_type7(values: &[f64], p: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let h = (v.len() - 1) as f64 * p;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    v[lo] + (h - lo as f64) * (v[hi] - v[lo])
}

/// Near-ties in both modes (issue 33): 6 demonstrations of 120 steps whose `3 x 64` view
/// vectors are one vector plus noise of `spread` (a robot standing still: every entry within
/// f32 rounding of every other at 1e-6 and 1e-7), 2 calibration trajectories elsewhere in the
/// space with proposals, the paper's monitor (and `J = 3`, so that the choice of trajectories
/// matters; operator-mode evaluations at 10 Hz). Every replayed evaluation's references and scores, in policy and operator mode,
/// and the calibrated thresholds of both modes must equal [`reference_replay`]'s, in f32 and
/// f16 storage, for each spread and `seeds` seeds.
pub fn run_policy_near_ties(factory: &mut Factory<'_>, spreads: &[f32], seeds: u64) {
    use crate::calibration::calibrate;
    use crate::config::Config;
    use crate::monitor::{HandoffMonitor, Mode, Monitor, Reason};
    use crate::query::Query;
    use crate::replay::replay;
    use crate::trajectory::{Trajectory, TrajectoryMeta};
    let (c, d, a, steps, hp) = (3usize, 64usize, 14usize, 120usize, 40usize);
    let unit = |v: &mut [f32]| {
        let n = v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x = (*x as f64 / n) as f32);
    };
    for &spread in spreads {
        for seed in 0..seeds {
            let mut rng =
                synthetic::Rng::new(0x0033_0000 + seed * 7919 + (spread.to_bits() as u64));
            let mut base = vec![0f32; c * d];
            base.iter_mut().for_each(|x| *x = rng.symmetric());
            base.chunks_mut(d).for_each(unit);
            let mut other = vec![0f32; c * d];
            other.iter_mut().for_each(|x| *x = rng.symmetric());
            other.chunks_mut(d).for_each(unit);
            // Actions: a slow random walk per trajectory (the risk differs between entries).
            let walk = |rng: &mut synthetic::Rng| -> Vec<f32> {
                let mut x = vec![0f32; a];
                let mut out = Vec::with_capacity(steps * a);
                for _ in 0..steps {
                    x.iter_mut().for_each(|v| *v += 0.05 * rng.symmetric());
                    out.extend_from_slice(&x);
                }
                out
            };
            let make = |name: String,
                        around: &[f32],
                        noise: f32,
                        proposals: bool,
                        rng: &mut synthetic::Rng| {
                let mut emb = Vec::with_capacity(steps * c * d);
                for _ in 0..steps {
                    let mut e: Vec<f32> =
                        around.iter().map(|x| x + noise * rng.symmetric()).collect();
                    e.chunks_mut(d).for_each(unit);
                    emb.extend_from_slice(&e);
                }
                let actions = walk(rng);
                let props = proposals.then(|| {
                    let mut p = Vec::with_capacity(steps * hp * a);
                    for t in 0..steps {
                        for s in 0..hp {
                            let u = (t + s).min(steps - 1);
                            p.extend(
                                actions[u * a..(u + 1) * a]
                                    .iter()
                                    .map(|x| x + 0.02 * rng.symmetric()),
                            );
                        }
                    }
                    (hp, p)
                });
                Trajectory::from_parts(
                    &name,
                    TrajectoryMeta::default(),
                    steps,
                    c,
                    d,
                    a,
                    emb,
                    Some(actions),
                    props,
                )
                .expect("near-tie trajectory")
            };
            let demos: Vec<Trajectory> = (0..6)
                .map(|i| make(format!("demo-{i}"), &base, spread, false, &mut rng))
                .collect();
            let cal: Vec<Trajectory> = (0..2)
                .map(|i| make(format!("cal-{i}"), &other, 0.05, true, &mut rng))
                .collect();
            for dtype in [Dtype::F32, Dtype::F16] {
                let memory = Arc::new(
                    Memory::build(
                        &demos,
                        BuildOptions {
                            chunk_steps: hp,
                            dtype,
                            shard_entries: Some(128),
                            compact: dtype == Dtype::F16,
                        },
                    )
                    .expect("near-tie memory"),
                );
                for j in [16usize, 3] {
                    let mut config = Config::default();
                    config.monitor.j = j;
                    // Operator-mode evaluations at 10 Hz (every 3rd step) rather than 30: a
                    // near-tied global pool widens to the whole memory every time, which on a
                    // software GPU is several dispatches; a third of them checks as much.
                    config.schedule.operator_eval_hz = 10.0;
                    let label = format!("spread {spread:e}, seed {seed}, {dtype}, J = {j}");
                    let mut monitor =
                        Monitor::new(factory(memory.clone()), &config.monitor, None, Mode::Policy)
                            .expect("monitor");
                    let name = monitor.backend_name();
                    monitor.set_switching(false);
                    let mut query = Query::with_shape(c, d, hp, a);
                    let mut samples = [(Vec::new(), Vec::new()), (Vec::new(), Vec::new())];
                    for (slot, mode) in [Mode::Policy, Mode::Operator].into_iter().enumerate() {
                        for (ci, t) in cal.iter().enumerate() {
                            let want = reference_replay(&memory, &demos, t, &config, mode);
                            let mut got = Vec::new();
                            replay(
                                &mut monitor,
                                &memory,
                                t,
                                &config.schedule,
                                mode,
                                &mut query,
                                &mut |e| got.push(e.clone()),
                            )
                            .expect("replay");
                            assert_eq!(got.len(), want.len(), "{name} {label}: evaluations");
                            for (g, w) in got.iter().zip(&want) {
                                let s = g.scores.as_ref().expect("scored");
                                let refs: Vec<u32> = s.references.iter().map(|r| r.entry).collect();
                                let at = format!(
                                    "{name} {label}: {mode:?} replay of cal-{ci}, step {}",
                                    w.step
                                );
                                assert_eq!(g.step, w.step, "{at}");
                                assert_eq!(refs, w.references, "{at}: references");
                                assert!(
                                    (s.visual_support - w.support).abs() < 1e-12,
                                    "{at}: support {} vs {}",
                                    s.visual_support,
                                    w.support
                                );
                                let r = g.smoothed_risk.expect("smoothed");
                                assert!(
                                    (r - w.smoothed_risk).abs() < 1e-9,
                                    "{at}: smoothed risk {r} vs {}",
                                    w.smoothed_risk
                                );
                                assert_eq!(g.reason == Reason::Exhausted, w.exhausted, "{at}");
                                if !w.exhausted {
                                    samples[slot].0.push(w.support);
                                    samples[slot].1.push(w.smoothed_risk);
                                }
                            }
                        }
                        let _ = monitor.authority();
                    }
                    let th =
                        calibrate(&mut monitor, &config, &cal, &mut |_, _| {}).expect("calibrate");
                    let cc = &config.calibration;
                    for (slot, got, alpha_s, alpha_r) in [
                        (0, th.policy, cc.alpha_s_pol, cc.alpha_r_pol),
                        (1, th.operator, cc.alpha_s_op, cc.alpha_r_op),
                    ] {
                        let want_s = quantile_type7(&samples[slot].0, alpha_s);
                        let want_r = quantile_type7(&samples[slot].1, 1.0 - alpha_r);
                        assert!(
                            (got.visual_support - want_s).abs() < 1e-12
                                && (got.action_risk - want_r).abs() < 1e-9,
                            "{name} {label}: thresholds of mode {slot} ({}, {}) vs the f64 \
                             definition's ({want_s}, {want_r})",
                            got.visual_support,
                            got.action_risk
                        );
                    }
                }
            }
        }
    }
}
