//! Throughput of the compact tier's integer kernels (`engine::compact::dots`) on one query
//! against N rows of 1,024 codes, from DRAM (N = 50,000: 52 MB, beyond the last-level cache)
//! or from cache (N = 256), on T threads in blocks of 256 rows as the CPU backend scans them.
//!
//! `cargo run --release -p engine --example dots_speed -- [N] [T]` (defaults 50000 2).

use engine::compact::{dots, CompactIsa};
use rayon::prelude::*;
use std::time::Instant;

fn main() {
    let dp = 1024;
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().map_or(50_000, |s| s.parse().expect("N"));
    let threads: usize = args.next().map_or(2, |s| s.parse().expect("T"));
    let q: Vec<u8> = (0..dp).map(|i| (i * 37 % 255 + 1) as u8).collect();
    let rows: Vec<i8> = (0..dp * n)
        .map(|i| ((i * 91 % 255) as i32 - 127) as i8)
        .collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    let isas = CompactIsa::all_available();
    let mut times = vec![Vec::new(); isas.len()];
    let reps = if n > 1000 { 41 } else { 2001 };
    for _ in 0..reps {
        for (k, &isa) in isas.iter().enumerate() {
            let t = Instant::now();
            pool.install(|| {
                rows.par_chunks(256 * dp).for_each(|blk| {
                    let mut out = [0i32; 256];
                    let m = blk.len() / dp;
                    dots(isa, &q, blk, &mut out[..m]);
                    std::hint::black_box(&out);
                })
            });
            times[k].push(t.elapsed().as_secs_f64());
        }
    }
    println!("{n} rows x {dp} codes, {threads} threads, median of {reps}:");
    for (k, isa) in isas.iter().enumerate() {
        times[k].sort_by(|a, b| a.total_cmp(b));
        let t = times[k][reps / 2];
        let gbs = (dp * n) as f64 / t / 1e9;
        println!("  {isa}: {:.3} ms ({gbs:.1} GB/s)", t * 1e3);
    }
}
