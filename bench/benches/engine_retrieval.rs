//! Criterion benchmarks of the engine (issue 2): one global query (retrieval + scoring) at
//! N = 50,000 and 1,000,000 entries, C = 3, D = 1024, f16 and f32; a policy-mode query
//! (J = 16 windows of B = 40); batched calibration retrieval of 1,000 queries against 50,000
//! entries; certified pruning with warm starts against the full scan on random and
//! pooled-feature memories (issue 13). Throughput is reported in bytes (scans) or elements (batch) so criterion prints
//! GB/s; `autointervene bench` prints the same cases against the measured limits.
//!
//! `AUTOINTERVENE_BENCH_LARGE=0` skips the 1M-entry cases (they need ~20 GB of RAM for f32).

use std::sync::Arc;

use bench::{permissive, synthetic_memory, synthetic_query};
use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use engine::config::MonitorConfig;
use engine::memory::Dtype;
use engine::monitor::{HandoffMonitor as _, Mode, Monitor};
use engine::retrieval::{candidates_for, CpuBackend, CpuOptions, RetrievalBackend as _, Scope};

fn monitor(memory: &Arc<engine::Memory>, start: Mode) -> Monitor {
    monitor_with(memory, start, true)
}

fn monitor_with(memory: &Arc<engine::Memory>, start: Mode, prune: bool) -> Monitor {
    monitor_tiered(memory, start, prune, true, true)
}

/// `compact`: use the memory's int8 tier (when it has one) in pruned scans; `prefix`: derive and
/// use the rotated-prefix tier (`engine::prefix`).
fn monitor_tiered(
    memory: &Arc<engine::Memory>,
    start: Mode,
    prune: bool,
    compact: bool,
    prefix: bool,
) -> Monitor {
    let options = CpuOptions {
        prune,
        compact,
        prefix,
        ..CpuOptions::default()
    };
    let backend = CpuBackend::new(memory.clone(), options).expect("backend");
    let cfg = MonitorConfig {
        views: memory.views(),
        chunk_steps: memory.chunk_steps(),
        ..MonitorConfig::default()
    };
    let mut m = Monitor::new(Box::new(backend), &cfg, Some(permissive()), start).expect("monitor");
    m.set_switching(false);
    m
}

/// Memory sizes of the global-query cases: 50,000 and 1,000,000 entries, or 50,000 alone with
/// `AUTOINTERVENE_BENCH_LARGE=0`.
fn sizes() -> &'static [usize] {
    let large = std::env::var("AUTOINTERVENE_BENCH_LARGE")
        .map(|v| v != "0")
        .unwrap_or(true);
    if large {
        &[50_000, 1_000_000]
    } else {
        &[50_000]
    }
}

fn global_query(c: &mut Criterion) {
    let sizes = sizes();
    let mut group = c.benchmark_group("global_query");
    group.sample_size(10);
    for &dtype in &[Dtype::F16, Dtype::F32] {
        for &n in sizes {
            let memory = Arc::new(synthetic_memory(n, 3, 1024, dtype, 42).expect("memory"));
            group.throughput(Throughput::Bytes(
                (memory.len() * 3 * 1024 * dtype.size()) as u64,
            ));
            // The full scan (every view of every entry): the bandwidth-bound reference.
            let mut mon = monitor_with(&memory, Mode::Operator, false);
            let q = synthetic_query(&memory, 9);
            let mut step = 0u64;
            group.bench_function(format!("{dtype}/N={n}"), |b| {
                b.iter(|| {
                    step += 1;
                    mon.evaluate(&q, step).expect("evaluate").accepted
                })
            });
        }
    }
    group.finish();
}

/// Certified pruning with warm starts (issue 13) against the full scan, f16, on random views
/// and on pooled features along a 30 Hz stream (`bench::pooled_stream`): each iteration
/// evaluates the next query of the stream, so the warm start sees real temporal coherence.
/// Memories carry the compact int8 tier; `pruned+prefix+int8` scans the rotated-prefix tier and
/// then the int8 codes first, `pruned+int8` the int8 codes only, `pruned` neither.
fn pruned_global_query(c: &mut Criterion) {
    let sizes = sizes();
    let mut group = c.benchmark_group("pruned_global_query");
    group.sample_size(10);
    for &n in sizes {
        for pooled in [true, false] {
            let memory = Arc::new(if pooled {
                bench::pooled_memory(n, 3, 1024, Dtype::F16, 42, true).expect("memory")
            } else {
                bench::synthetic_memory_with(n, 3, 1024, Dtype::F16, 42, true).expect("memory")
            });
            let stream = bench::pooled_stream(&memory, 42);
            let data = if pooled { "pooled" } else { "random" };
            for (prune, compact, prefix, name) in [
                (true, true, true, "pruned+prefix+int8"),
                (true, true, false, "pruned+int8"),
                (true, false, false, "pruned"),
                (false, false, false, "full"),
            ] {
                let mut mon = monitor_tiered(&memory, Mode::Operator, prune, compact, prefix);
                let i = std::cell::Cell::new(0usize);
                group.bench_function(format!("{data}/{name}/N={n}"), |b| {
                    b.iter_batched(
                        || {
                            i.set(i.get() + 1);
                            if pooled {
                                bench::pooled_stream_query(&memory, &stream, i.get())
                            } else {
                                synthetic_query(&memory, 1000 + i.get() as u64)
                            }
                        },
                        |q| mon.evaluate(&q, i.get() as u64).expect("evaluate").accepted,
                        BatchSize::LargeInput,
                    )
                });
            }
        }
    }
    group.finish();
}

fn policy_query(c: &mut Criterion) {
    let mut group = c.benchmark_group("policy_query");
    let flusher = bench::CacheFlusher::new();
    for &dtype in &[Dtype::F16, Dtype::F32] {
        let memory = Arc::new(synthetic_memory(50_000, 3, 1024, dtype, 42).expect("memory"));
        group.throughput(Throughput::Bytes(
            (16 * 40 * 3 * 1024 * dtype.size()) as u64,
        ));
        let q = synthetic_query(&memory, 9);
        // Steady state: windows initialised once, then one evaluation every 6 steps.
        let mut mon = monitor(&memory, Mode::Policy);
        mon.evaluate(&q, 0).expect("initialise windows");
        let mut step = 0u64;
        group.bench_function(format!("{dtype}/J=16,B=40/warm"), |b| {
            b.iter(|| {
                step += 6;
                mon.evaluate(&q, step).expect("evaluate").accepted
            })
        });
        // The same with the caches flushed first (the policy's inference runs in between).
        group.bench_function(format!("{dtype}/J=16,B=40/cold"), |b| {
            b.iter_batched(
                || flusher.flush(),
                |()| {
                    step += 6;
                    mon.evaluate(&q, step).expect("evaluate").accepted
                },
                BatchSize::PerIteration,
            )
        });
    }
    group.finish();
}

fn batched_calibration(c: &mut Criterion) {
    let mut group = c.benchmark_group("batched_calibration");
    group.sample_size(10);
    for &dtype in &[Dtype::F16, Dtype::F32] {
        let memory = Arc::new(synthetic_memory(50_000, 3, 1024, dtype, 43).expect("memory"));
        let mut backend = CpuBackend::new(memory.clone(), CpuOptions::default()).expect("backend");
        let mut queries = Vec::new();
        for i in 0..1000 {
            queries.extend_from_slice(synthetic_query(&memory, 100 + i).embeddings_f32());
        }
        // Elements = multiply-adds, so criterion's elem/s is half the FLOP rate.
        group.throughput(Throughput::Elements(
            (1000 * memory.len() * 3 * 1024) as u64,
        ));
        let mut out = Vec::new();
        group.bench_function(format!("{dtype}/1000x50000"), |b| {
            b.iter(|| {
                backend
                    .top_k(&queries, Scope::All, candidates_for(16), &mut out)
                    .expect("batch");
                out.len()
            })
        });
    }
    group.finish();
}

criterion_group!(
    benches,
    global_query,
    pruned_global_query,
    policy_query,
    batched_calibration
);
criterion_main!(benches);
