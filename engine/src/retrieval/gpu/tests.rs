//! The GPU backend against the conformance suite (the f64 definition) and the CPU backend,
//! on whatever adapter is present (Mesa's lavapipe in CI).
//!
//! Without any adapter these tests are skipped with a message, unless
//! `AUTOINTERVENE_REQUIRE_GPU=1` (set by `scripts/test-env.sh`, so CI fails instead).

use std::sync::Arc;

use super::*;
use crate::memory::{BuildOptions, Memory};
use crate::retrieval::conformance::{self, Case};
use crate::retrieval::{candidates_for, rescore, CpuBackend, CpuOptions, Neighbour};
use crate::synthetic::{self, Spec};

/// Whether an adapter exists; panics when none does and one is required.
fn have_gpu() -> bool {
    if !list_adapters().is_empty() {
        return true;
    }
    if std::env::var("AUTOINTERVENE_REQUIRE_GPU").is_ok_and(|v| v == "1") {
        panic!(
            "AUTOINTERVENE_REQUIRE_GPU=1 but wgpu finds no adapter (install mesa-vulkan-drivers)"
        );
    }
    eprintln!("no wgpu adapter: GPU backend test skipped");
    false
}

fn gpu(memory: Arc<Memory>, options: &GpuOptions) -> Box<dyn RetrievalBackend> {
    Box::new(GpuBackend::new(memory, options.clone()).expect("gpu backend opens"))
}

/// Forced tiny chunks (several buffers and bindings per memory), tiny tasks (many candidate
/// lists, so the merge runs as a tree) and a small score matrix (several column and query
/// blocks on the batched path). `features` turns `shader-f16` and subgroups on or off
/// together, so the two tiny suites cover both scan kernels and both f16 loaders.
fn tiny(features: bool) -> GpuOptions {
    GpuOptions {
        shader_f16: features,
        subgroups: features,
        max_chunk_bytes: Some(64 * 1024),
        task_entries: Some(3),
        score_matrix_bytes: 64 * 64 * 4 * 3,
        ..GpuOptions::default()
    }
}

#[test]
fn conformance_default_options() {
    if !have_gpu() {
        return;
    }
    let options = GpuOptions::default();
    conformance::run_small(&mut |m| gpu(m, &options), 64);
}

/// The whole suite, its d = 1024 cases included: about 2 minutes on lavapipe with 2 cores,
/// so not in CI (`cargo test -p engine -- --ignored conformance_full`); on a hardware GPU it
/// takes seconds. [`agrees_with_the_cpu_backend`] covers d = 1024 in CI.
#[test]
#[ignore]
fn conformance_full() {
    if !have_gpu() {
        return;
    }
    // Chunks of 4 MiB: the d = 1024 cases need more than tiny()'s 64 KiB for 64 entries.
    let small = GpuOptions {
        max_chunk_bytes: Some(4 << 20),
        ..tiny(false)
    };
    for options in [small, GpuOptions::default()] {
        conformance::run_all(&mut |m| gpu(m, &options));
    }
}

/// Issue 33: near-tied memories in both modes against the f64 definition, 3 more seeds (the
/// conformance runs above hold one each), with default and tiny chunks (segments spanning
/// dispatches). Every widening of a near-tied pool is a dispatch and a read-back, which costs
/// lavapipe milliseconds: over 10 minutes with 2 cores, so not in CI (`cargo test -p engine
/// --release -- --ignored near_ties_in_both`); a hardware GPU takes seconds.
#[test]
#[ignore]
fn near_ties_in_both_modes_equal_the_f64_definition() {
    if !have_gpu() {
        return;
    }
    for options in [GpuOptions::default(), tiny(false)] {
        conformance::run_policy_near_ties(
            &mut |m| gpu(m, &options),
            &conformance::NEAR_TIE_SPREADS,
            3,
        );
    }
}

#[test]
fn conformance_tiny_chunks_native_f16_subgroups() {
    if !have_gpu() {
        return;
    }
    let options = tiny(true);
    conformance::run_small(&mut |m| gpu(m, &options), 64);
}

#[test]
fn conformance_tiny_chunks_packed_f16_workgroup_reduction() {
    if !have_gpu() {
        return;
    }
    let options = tiny(false);
    conformance::run_small(&mut |m| gpu(m, &options), 64);
}

#[test]
fn f16_formats_follow_the_options_and_the_adapter() {
    if !have_gpu() {
        return;
    }
    let case = &conformance::standard_cases()[4];
    assert_eq!(case.dtype, Dtype::F16);
    let memory = conformance::build(case);
    let packed = GpuBackend::new(memory.clone(), tiny(false)).unwrap();
    assert_eq!(packed.row_format(), RowFormat::F16Packed);
    assert!(!packed.uses_subgroups());
    let native = GpuBackend::new(memory.clone(), tiny(true)).unwrap();
    // Chunks of 64 KiB hold 64 * (64 KiB / (3 views x 48 x 2 B)) / 64 entries.
    let (chunks, rows) = native.chunks();
    assert!(chunks > 1, "tiny chunks: {chunks} chunk(s) of {rows}");
    let f32_memory = conformance::build(&conformance::standard_cases()[0]);
    let f32_backend = GpuBackend::new(f32_memory, tiny(true)).unwrap();
    assert_eq!(f32_backend.row_format(), RowFormat::F32);
    // Native f16 exactly when the adapter has the feature.
    let adapter_has_f16 = native.row_format() == RowFormat::F16;
    eprintln!(
        "adapter {}: shader-f16 {}",
        native.adapter(),
        if adapter_has_f16 {
            "used"
        } else {
            "absent, packed loader"
        }
    );
}

/// A memory of 1024-wide, 3-view entries in several chunks, big enough for many tasks.
fn wide_memory(dtype: Dtype) -> (Case, Arc<Memory>) {
    let case = Case {
        name: format!("{dtype} d=1024 c=3"),
        spec: Spec {
            trajectories: 3,
            steps: 400,
            jitter: 30,
            dim: 1024,
            views: 3,
            seed: 23,
            ..Spec::default()
        },
        dtype,
        shard_entries: Some(500),
    };
    let m = conformance::build(&case);
    (case, m)
}

/// GPU and CPU answers agree: the same entries after exact rescoring, scores within 1e-5 of
/// each other, for single queries, small and large batches, the whole memory and subsets.
#[test]
fn agrees_with_the_cpu_backend() {
    if !have_gpu() {
        return;
    }
    for dtype in [Dtype::F32, Dtype::F16] {
        let (case, memory) = wide_memory(dtype);
        let options = GpuOptions {
            max_chunk_bytes: Some(3 * 1024 * 2 * 256 * dtype.size() as u64),
            ..GpuOptions::default()
        };
        let mut g = GpuBackend::new(memory.clone(), options).unwrap();
        assert!(g.chunks().0 > 1);
        let mut c = CpuBackend::new(memory.clone(), CpuOptions::default()).unwrap();
        let (q32, q64) = conformance::queries(&case, &memory, 70);
        let cd = memory.views() * memory.dim();
        let n = memory.len() as u32;
        let windows: Vec<Range<u32>> = memory
            .trajectories()
            .iter()
            .map(|t| {
                let r = t.entry_range();
                r.start + 100..r.start + 140
            })
            .collect();
        let straddling = vec![7..n / 2 + 3, n / 2 + 10..n - 1];
        for k in [16usize, 40] {
            let kc = candidates_for(k);
            for nq in [1usize, 5, 70] {
                for ranges in [None, Some(&windows), Some(&straddling)] {
                    let scope = match ranges {
                        None => Scope::All,
                        Some(r) => Scope::Ranges(r),
                    };
                    let (mut a, mut b) = (Vec::new(), Vec::new());
                    g.top_k(&q32[..nq * cd], scope, kc, &mut a).unwrap();
                    c.top_k(&q32[..nq * cd], scope, kc, &mut b).unwrap();
                    assert_eq!(a.len(), nq);
                    for q in 0..nq {
                        let what = format!(
                            "{} k={k} nq={nq} {:?} q{q}",
                            case.name,
                            ranges.map(|r| r.len())
                        );
                        assert_eq!(a[q].len(), b[q].len(), "{what}: hit counts");
                        for h in &a[q] {
                            if let Some(o) = b[q].iter().find(|o| o.entry == h.entry) {
                                assert!(
                                    (h.score - o.score).abs() <= 1e-5,
                                    "{what}: entry {} gpu {} cpu {}",
                                    h.entry,
                                    h.score,
                                    o.score
                                );
                            }
                        }
                        let q64 = &q64[q * cd..(q + 1) * cd];
                        let (mut ra, mut rb): (Vec<Neighbour>, Vec<Neighbour>) =
                            (Vec::new(), Vec::new());
                        let mut row = Vec::new();
                        rescore(&memory, q64, &a[q], k, &mut row, &mut ra);
                        rescore(&memory, q64, &b[q], k, &mut row, &mut rb);
                        let ea: Vec<u32> = ra.iter().map(|n| n.entry).collect();
                        let eb: Vec<u32> = rb.iter().map(|n| n.entry).collect();
                        assert_eq!(ea, eb, "{what}: rescored top-{k}");
                    }
                }
            }
        }
    }
}

/// Many candidate lists per group: the merge runs as a tree of several levels.
#[test]
fn deep_merge_tree() {
    if !have_gpu() {
        return;
    }
    let case = Case {
        name: "deep merge".into(),
        spec: Spec {
            trajectories: 3,
            steps: 3000,
            dim: 16,
            views: 2,
            seed: 5,
            ..Spec::default()
        },
        dtype: Dtype::F32,
        shard_entries: None,
    };
    let memory = conformance::build(&case);
    // 1 entry per task: ~9000 lists, two intermediate merge levels (64 * 64 < 9000).
    let options = GpuOptions {
        task_entries: Some(1),
        ..GpuOptions::default()
    };
    let mut g = GpuBackend::new(memory.clone(), options).unwrap();
    let (q32, q64) = conformance::queries(&case, &memory, 2);
    let cd = memory.views() * memory.dim();
    let mut out = Vec::new();
    for j in 0..2 {
        g.top_k(&q32[j * cd..(j + 1) * cd], Scope::All, 32, &mut out)
            .unwrap();
        let want =
            crate::retrieval::naive_top_k(&memory, &q64[j * cd..(j + 1) * cd], Scope::All, 32);
        conformance::check_answer(
            &memory,
            &q64[j * cd..(j + 1) * cd],
            Scope::All,
            16,
            &out[0],
            &want,
            "deep merge",
        );
    }
}

/// `k` up to the device maximum works; above it is a clear error, not a panic.
#[test]
fn k_limits() {
    if !have_gpu() {
        return;
    }
    let case = &conformance::standard_cases()[0];
    let memory = conformance::build(case);
    let mut g = GpuBackend::new(memory.clone(), GpuOptions::default()).unwrap();
    let (q32, q64) = conformance::queries(case, &memory, 1);
    let mut out = Vec::new();
    g.top_k(&q32, Scope::All, MAX_K, &mut out).unwrap();
    assert_eq!(out[0].len(), MAX_K.min(memory.len()));
    // MAX_K = candidates_for(MAX_K / 2): the whole suite's check applies.
    assert_eq!(candidates_for(MAX_K / 2), MAX_K);
    let want = crate::retrieval::naive_top_k(&memory, &q64, Scope::All, MAX_K);
    conformance::check_answer(
        &memory,
        &q64,
        Scope::All,
        MAX_K / 2,
        &out[0],
        &want,
        "k = MAX_K",
    );
    let err = g.top_k(&q32, Scope::All, MAX_K + 1, &mut out).unwrap_err();
    assert!(err.to_string().contains("exceeds"), "{err}");
    g.top_k(&q32, Scope::All, 0, &mut out).unwrap();
    assert!(out[0].is_empty());
}

/// A lost device is an error on every later call, never a result.
#[test]
fn device_loss_is_an_error() {
    if !have_gpu() {
        return;
    }
    let case = &conformance::standard_cases()[0];
    let memory = conformance::build(case);
    let mut g = GpuBackend::new(memory.clone(), GpuOptions::default()).unwrap();
    let (q32, _) = conformance::queries(case, &memory, 1);
    let mut out = Vec::new();
    g.top_k(&q32, Scope::All, 8, &mut out).unwrap();
    g.lose_device();
    let err = g.top_k(&q32, Scope::All, 8, &mut out).unwrap_err();
    assert!(matches!(err, RetrievalError::Backend { .. }), "{err}");
    assert!(err.to_string().contains("lost"), "{err}");
    let segment = 0..10u32;
    let segments = [segment];
    assert!(g.top_k_per_segment(&q32, &segments, 4, &mut out).is_err());
    let grown = Arc::new(
        memory
            .append(&synthetic::trajectories(&Spec {
                trajectories: 1,
                seed: 99,
                ..case.spec.clone()
            }))
            .unwrap(),
    );
    assert!(g.sync(grown).is_err());
}

/// Appends that outgrow the last chunk re-create it; appends past it add chunks.
#[test]
fn sync_grows_chunks() {
    if !have_gpu() {
        return;
    }
    let spec = Spec {
        trajectories: 2,
        steps: 50,
        dim: 32,
        views: 2,
        seed: 3,
        ..Spec::default()
    };
    let opts = BuildOptions {
        chunk_steps: 5,
        dtype: Dtype::F16,
        shard_entries: Some(40),
        compact: false,
    };
    let mut memory = Arc::new(Memory::build(&synthetic::trajectories(&spec), opts).unwrap());
    // 2 views x 32 x 2 B = 128 B per entry: 256 entries per 32 KiB chunk.
    let options = GpuOptions {
        max_chunk_bytes: Some(32 * 1024),
        ..GpuOptions::default()
    };
    let mut g = GpuBackend::new(memory.clone(), options).unwrap();
    let mut out = Vec::new();
    for round in 0..6 {
        let extra = synthetic::trajectories(&Spec {
            trajectories: 1 + round,
            steps: 40 + 10 * round,
            seed: 50 + round as u64,
            ..spec.clone()
        });
        memory = Arc::new(memory.append(&extra).unwrap());
        g.sync(memory.clone()).unwrap();
        let case = Case {
            name: "sync".into(),
            spec: spec.clone(),
            dtype: Dtype::F16,
            shard_entries: Some(40),
        };
        let (q32, q64) = conformance::queries(&case, &memory, 2);
        let cd = memory.views() * memory.dim();
        for j in 0..2 {
            let q = &q32[j * cd..(j + 1) * cd];
            g.top_k(q, Scope::All, candidates_for(16), &mut out)
                .unwrap();
            let want = crate::retrieval::naive_top_k(
                &memory,
                &q64[j * cd..(j + 1) * cd],
                Scope::All,
                candidates_for(16),
            );
            conformance::check_answer(
                &memory,
                &q64[j * cd..(j + 1) * cd],
                Scope::All,
                16,
                &out[0],
                &want,
                &format!("sync round {round}"),
            );
        }
    }
    assert!(g.chunks().0 >= 2, "{:?}", g.chunks());
    // A memory that does not extend this one is refused.
    let other = Arc::new(
        Memory::build(
            &synthetic::trajectories(&Spec {
                dim: 16,
                ..spec.clone()
            }),
            opts,
        )
        .unwrap(),
    );
    assert!(g.sync(other).is_err());
}

/// Kernels compiled without runtime checks give the same answers (the checked build is what
/// the rest of the suite runs).
#[test]
fn trusted_kernels_match() {
    if !have_gpu() {
        return;
    }
    let options = GpuOptions {
        trusted_shaders: true,
        ..tiny(true)
    };
    let case = conformance::standard_cases()[1].clone();
    conformance::run_case(&case, &mut |m| gpu(m, &options));
}
