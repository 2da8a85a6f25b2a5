//! Profiling harness for the 50,000-entry pooled-feature query with the int8 tier (the case
//! of `autointervene bench`'s pruning table): builds the memory, then runs operator-mode
//! evaluations along the 30 Hz stream, each after reading a 256 MB buffer (so the memory
//! comes from DRAM, as it does in the bench, where the full scan runs between), and prints
//! the median. Run under `perf record` to see where a query's time goes:
//! `cargo run --release -p bench --example tier_profile -- 50000 400 [THREADS [no-tier|tier
//! [no-prefix]]]`.
use bench::{permissive, pooled_memory, pooled_stream, pooled_stream_query};
use engine::config::MonitorConfig;
use engine::Dtype;
use engine::{CpuBackend, CpuOptions};
use engine::{HandoffMonitor, Mode, Monitor};
use std::sync::Arc;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).map_or(Ok(50_000), |s| s.parse())?;
    let repeats: usize = args.get(2).map_or(Ok(200), |s| s.parse())?;
    let threads: usize = args.get(3).map_or(Ok(0), |s| s.parse())?;
    let compact = args.get(4).is_none_or(|s| s != "no-tier");
    let prefix = args.get(5).is_none_or(|s| s != "no-prefix");
    let memory = Arc::new(pooled_memory(n, 3, 1024, Dtype::F16, 42, true)?);
    let stream = pooled_stream(&memory, 42);
    let opened = Instant::now();
    let backend = CpuBackend::new(
        memory.clone(),
        CpuOptions {
            threads,
            prune: true,
            compact,
            prefix,
            ..CpuOptions::default()
        },
    )?;
    eprintln!(
        "backend opened in {:.2} s (prefix tier: {})",
        opened.elapsed().as_secs_f64(),
        backend.has_prefix()
    );
    let config = MonitorConfig {
        views: memory.views(),
        chunk_steps: memory.chunk_steps(),
        ..MonitorConfig::default()
    };
    let mut monitor = Monitor::new(
        Box::new(backend),
        &config,
        Some(permissive()),
        Mode::Operator,
    )?;
    monitor.set_switching(false);
    let mut evict = vec![1u64; 32 << 20];
    let mut times = Vec::with_capacity(repeats);
    let mut sink = 0u64;
    for i in 0..repeats + 1 {
        for x in evict.iter_mut().step_by(8) {
            *x = x.wrapping_add(1);
            sink = sink.wrapping_add(*x);
        }
        let q = pooled_stream_query(&memory, &stream, i);
        let t = Instant::now();
        monitor.evaluate(&q, i as u64)?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(f64::total_cmp);
    println!(
        "n {n} tier {compact} prefix {prefix}: median {:.3} ms, min {:.3} ms, p90 {:.3} ms ({sink})",
        times[times.len() / 2],
        times[0],
        times[times.len() * 9 / 10]
    );
    Ok(())
}
