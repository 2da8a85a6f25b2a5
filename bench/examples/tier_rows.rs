//! Rows read per tier by the 50,000-entry pooled-feature query (`autointervene bench`'s
//! pruning case) without the monitor: prefix rows, int8 rows and full-precision rows per query,
//! for the prefix tier on and off.
//! `cargo run --release -p bench --example tier_rows -- [N [QUERIES]]`.
use bench::{pooled_memory, pooled_stream, pooled_stream_query};
use engine::retrieval::{RetrievalBackend, Scope};
use engine::Dtype;
use engine::{CpuBackend, CpuOptions};
use std::sync::Arc;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).map_or(Ok(50_000), |s| s.parse())?;
    let queries: usize = args.get(2).map_or(Ok(50), |s| s.parse())?;
    let memory = Arc::new(pooled_memory(n, 3, 1024, Dtype::F16, 42, true)?);
    let stream = pooled_stream(&memory, 42);
    for prefix in [true, false] {
        let mut b = CpuBackend::new(
            memory.clone(),
            CpuOptions {
                prefix,
                ..CpuOptions::default()
            },
        )?;
        let (mut p, mut c, mut f) = (0u64, 0u64, 0u64);
        let mut out = Vec::new();
        for i in 0..queries {
            let q = pooled_stream_query(&memory, &stream, i);
            b.top_k(q.embeddings_f32(), Scope::All, 40, &mut out)?;
            let (a, bb, cc) = b.last_rows_read();
            (p, c, f) = (p + a, c + bb, f + cc);
        }
        let k = queries as f64;
        println!(
            "prefix {prefix}: per query {:.0} prefix rows, {:.0} int8 rows, {:.0} full rows",
            p as f64 / k,
            c as f64 / k,
            f as f64 / k
        );
    }
    Ok(())
}
