//! Criterion benchmarks of the GPU backend (issue 3), the cases of `engine_retrieval.rs`: one
//! global top-K at N = 50,000 and 1,000,000 entries, C = 3, D = 1024, f16 and f32, and the
//! batched calibration retrieval of 1,000 queries against 50,000 entries. Throughput is in
//! bytes (scans) or multiply-adds (batch). Needs a wgpu adapter; the table with ratios to the
//! card's copy bandwidth is `benches/gpu_table.rs` (`bench/gpu.sh`).
//!
//! `AUTOINTERVENE_BENCH_LARGE=0` skips the 1M-entry cases.

use std::sync::Arc;

use bench::{synthetic_memory, synthetic_query};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use engine::memory::Dtype;
use engine::retrieval::gpu::{GpuBackend, GpuOptions};
use engine::retrieval::{candidates_for, RetrievalBackend as _, Scope};

fn global_top_k(c: &mut Criterion) {
    let large = std::env::var("AUTOINTERVENE_BENCH_LARGE").map_or(true, |v| v != "0");
    let sizes: &[usize] = if large {
        &[50_000, 1_000_000]
    } else {
        &[50_000]
    };
    let mut group = c.benchmark_group("gpu_global_top_k");
    group.sample_size(10);
    for &dtype in &[Dtype::F16, Dtype::F32] {
        for &n in sizes {
            let memory = Arc::new(synthetic_memory(n, 3, 1024, dtype, 42).expect("memory"));
            group.throughput(Throughput::Bytes((n * 3 * 1024 * dtype.size()) as u64));
            let mut b = GpuBackend::new(memory.clone(), GpuOptions::default()).expect("gpu");
            let q = synthetic_query(&memory, 9);
            let mut out = Vec::new();
            group.bench_function(format!("{dtype}/{n}"), |bch| {
                bch.iter(|| {
                    b.top_k(q.embeddings_f32(), Scope::All, candidates_for(16), &mut out)
                        .expect("top_k")
                })
            });
        }
    }
    group.finish();
}

fn batched(c: &mut Criterion) {
    let (nq, n) = (1_000usize, 50_000usize);
    let memory = Arc::new(synthetic_memory(n, 3, 1024, Dtype::F16, 43).expect("memory"));
    let mut b = GpuBackend::new(memory.clone(), GpuOptions::default()).expect("gpu");
    let mut queries = Vec::new();
    for i in 0..nq {
        queries.extend_from_slice(synthetic_query(&memory, 5000 + i as u64).embeddings_f32());
    }
    let mut group = c.benchmark_group("gpu_batched");
    group.sample_size(10);
    group.throughput(Throughput::Elements((nq * n * 3 * 1024) as u64));
    let mut out = Vec::new();
    group.bench_function(format!("f16/{nq}x{n}"), |bch| {
        bch.iter(|| {
            b.top_k(&queries, Scope::All, candidates_for(16), &mut out)
                .expect("batched top_k")
        })
    });
    group.finish();
}

criterion_group!(benches, global_top_k, batched);
criterion_main!(benches);
