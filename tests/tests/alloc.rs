//! The hot path allocates nothing: once a monitor is warm, `Monitor::evaluate` (retrieval on the
//! CPU backend's thread pool, exact rescoring, scoring, smoothing, decision) makes no heap
//! allocation, in operator mode (global) and in policy mode between window initialisations.
//! This binary counts every allocation of the process with its own global allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use engine::config::MonitorConfig;
use engine::memory::{BuildOptions, Dtype, Memory};
use engine::monitor::{HandoffMonitor as _, Mode, ModeThresholds, Monitor, Thresholds};
use engine::retrieval::{CpuBackend, CpuOptions};
use engine::synthetic::{self, Spec};
use engine::Query;

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which System shares.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: as for `alloc` and `dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn warm_evaluations_allocate_nothing() {
    let spec = Spec {
        trajectories: 24,
        steps: 1200,
        dim: 256,
        views: 3,
        horizon: 40,
        seed: 3,
        ..Spec::default()
    };
    let ts = synthetic::trajectories(&spec);
    // Every monitor (and its backend's worker threads) lives to the end of the test: a pool
    // dropped after one case winds its threads down while the next case is measured, and the
    // counter is process-wide (seen in CI under load: 4 allocations in the f16 policy case).
    let mut keep = Vec::new();
    for dtype in [Dtype::F32, Dtype::F16] {
        let memory = Arc::new(
            Memory::build(
                &ts,
                BuildOptions {
                    chunk_steps: 40,
                    dtype,
                    shard_entries: Some(8192),
                    // f16 with the compact tier: its query codes live in the backend too.
                    compact: dtype == Dtype::F16,
                },
            )
            .unwrap(),
        );
        assert!(
            memory.len() > 16 * 1024,
            "large enough for the parallel scan path"
        );
        let cfg = MonitorConfig {
            views: 3,
            chunk_steps: 40,
            ..MonitorConfig::default()
        };
        let m = ModeThresholds {
            visual_support: -2.0,
            action_risk: f64::MAX,
            samples: 0,
        };
        let th = Thresholds {
            policy: m,
            operator: m,
        };
        let query_trajectory = synthetic::trajectory(&spec, 99);
        let mut query = Query::with_shape(3, 256, 40, 14);
        for start in [Mode::Operator, Mode::Policy] {
            let backend = CpuBackend::new(
                memory.clone(),
                CpuOptions {
                    threads: 2,
                    ..CpuOptions::default()
                },
            )
            .unwrap();
            let mut monitor = Monitor::new(Box::new(backend), &cfg, Some(th), start).unwrap();
            monitor.set_switching(false);
            let run = |monitor: &mut Monitor, query: &mut Query, t: usize| {
                query
                    .set(
                        query_trajectory.step_embeddings(t),
                        query_trajectory.proposal(t).unwrap(),
                    )
                    .unwrap();
                monitor.evaluate(query, t as u64).unwrap().accepted
            };
            // Warm-up: buffers reach their working sizes (and the windows are initialised).
            for t in 0..5 {
                run(&mut monitor, &mut query, t * 6);
            }
            let before = ALLOCATIONS.load(Ordering::SeqCst);
            for t in 5..40 {
                std::hint::black_box(run(&mut monitor, &mut query, t * 6));
            }
            let after = ALLOCATIONS.load(Ordering::SeqCst);
            assert_eq!(
                after - before,
                0,
                "{dtype} {start}: {} allocations in 35 warm evaluations",
                after - before
            );
            keep.push(monitor);
        }
    }
}
