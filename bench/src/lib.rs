//! Engine benchmarks shared by the criterion benches in `benches/` and `autointervene bench`.
//!
//! Every figure is reported against its physical limit measured in the same run: single
//! queries against this machine's streaming read bandwidth, batched calibration against faer's
//! GEMM rate, the policy-mode query against its 1 ms budget, loading against 1 s.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use engine::config::MonitorConfig;
use engine::memory::{BuildOptions, Dtype, Memory, PlannedTrajectory};
use engine::monitor::{HandoffMonitor as _, Mode, ModeThresholds, Monitor, Thresholds};
use engine::retrieval::{
    candidates_for, open_backend, BackendChoice, CpuOptions, RetrievalBackend, Scope,
};
use engine::synthetic::Rng;
use engine::trajectory::{Trajectory, TrajectoryMeta};
use engine::Query;
use serde::Serialize;

/// Options of `autointervene bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchOptions {
    /// Memory sizes (entries) for the single-query benchmarks.
    #[arg(long, value_delimiter = ',', default_value = "50000,1000000")]
    pub entries: Vec<usize>,
    /// Embedding storage types to benchmark.
    #[arg(long, value_delimiter = ',', default_value = "f16,f32", value_parser = parse_dtype)]
    pub dtypes: Vec<Dtype>,
    /// Camera views `C`.
    #[arg(long, default_value_t = 3)]
    pub views: usize,
    /// Embedding width `D`.
    #[arg(long, default_value_t = 1024)]
    pub dim: usize,
    /// Timed repetitions per single-query case (the median is reported).
    #[arg(long, default_value_t = 15)]
    pub repeats: usize,
    /// Queries of the batched calibration case.
    #[arg(long, default_value_t = 1000)]
    pub batch_queries: usize,
    /// Entries of the batched calibration case.
    #[arg(long, default_value_t = 50_000)]
    pub batch_entries: usize,
    /// CPU threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Retrieval backend to time: auto, gpu or cpu.
    #[arg(long, default_value = "cpu", value_parser = parse_backend)]
    pub backend: BackendChoice,
    /// Directory for the memory file of the load benchmark (needs room for the largest memory).
    #[arg(long)]
    pub scratch: Option<PathBuf>,
    /// Skip the load benchmark (it writes the largest f16 memory to disk).
    #[arg(long)]
    pub no_load: bool,
    /// Skip the certified-pruning comparison (f16 only: random and pooled-feature memories of
    /// every size, pruned with warm starts against a full scan, interleaved).
    #[arg(long = "no-pruning", action = clap::ArgAction::SetFalse)]
    pub pruning: bool,
    /// Also write the report as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn parse_dtype(s: &str) -> std::result::Result<Dtype, String> {
    s.parse()
}
fn parse_backend(s: &str) -> std::result::Result<BackendChoice, String> {
    s.parse()
}

/// What the benchmarks ran on.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    /// CPU model.
    pub cpu: String,
    /// Logical cores.
    pub cores: usize,
    /// Threads used.
    pub threads: usize,
    /// Local date and time of the run.
    pub date: String,
    /// Retrieval backend name.
    pub backend: String,
}

/// One benchmark result.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// What was timed.
    pub case: String,
    /// Median time in milliseconds.
    pub median_ms: f64,
    /// Fastest run in milliseconds.
    pub min_ms: f64,
    /// Achieved rate (GB/s or GFLOP/s, see `unit`).
    pub rate: f64,
    /// Unit of `rate` and `limit`.
    pub unit: String,
    /// The limit the rate is compared with.
    pub limit: f64,
    /// `rate / limit` (or `limit_ms / median_ms` for time budgets).
    pub ratio: f64,
    /// The target ratio of issue 2.
    pub target: String,
    /// Whether the target is met.
    pub meets_target: bool,
}

/// A whole benchmark run.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The machine.
    pub machine: Machine,
    /// Measured streaming read bandwidth, GB/s (all threads).
    pub read_bandwidth_gbs: f64,
    /// Measured faer f32 GEMM rate, GFLOP/s (all threads).
    pub gemm_gflops: f64,
    /// Results.
    pub rows: Vec<Row>,
}

impl Report {
    /// A Markdown table of the results.
    pub fn table(&self) -> String {
        let mut s = format!(
            "machine: {} ({} cores, {} threads), backend {}, {}\nread bandwidth {:.1} GB/s, faer f32 GEMM {:.1} GFLOP/s\n\n",
            self.machine.cpu,
            self.machine.cores,
            self.machine.threads,
            self.machine.backend,
            self.machine.date,
            self.read_bandwidth_gbs,
            self.gemm_gflops
        );
        s.push_str("| case | median | min | rate | limit | ratio | target | met |\n|---|---|---|---|---|---|---|---|\n");
        for r in &self.rows {
            s.push_str(&format!(
                "| {} | {:.3} ms | {:.3} ms | {:.2} {} | {:.2} {} | {:.2} | {} | {} |\n",
                r.case,
                r.median_ms,
                r.min_ms,
                r.rate,
                r.unit,
                r.limit,
                r.unit,
                r.ratio,
                r.target,
                if r.meets_target { "yes" } else { "no" }
            ));
        }
        s
    }
}

/// Median and minimum of durations, in milliseconds.
pub fn median_min_ms(times: &mut [Duration]) -> (f64, f64) {
    times.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    (ms(times[times.len() / 2]), ms(times[0]))
}

/// Streaming read bandwidth with `threads` threads over a `bytes`-byte buffer, GB/s (best of
/// several passes, so it is the achievable peak the scans are compared with). Each thread
/// sums its part with the widest loads the CPU has (AVX-512 or AVX2), four accumulators deep,
/// so the probe is limited by memory, not by instructions.
pub fn read_bandwidth(bytes: usize, threads: usize) -> f64 {
    use rayon::prelude::*;
    let words = bytes / 8;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    let buf: Vec<u64> = pool.install(|| (0..words).into_par_iter().map(|i| i as u64).collect());
    let chunk = words.div_ceil(threads * 8).max(32);
    let mut best = 0f64;
    for _ in 0..8 {
        let t = Instant::now();
        let x = pool.install(|| {
            buf.par_chunks(chunk)
                .map(sum_words)
                .reduce(|| 0, u64::wrapping_add)
        });
        let dt = t.elapsed().as_secs_f64();
        std::hint::black_box(x);
        best = best.max(bytes as f64 / dt / 1e9);
    }
    best
}

fn sum_words(words: &[u64]) -> u64 {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F is present (checked above); the kernel reads only `words`.
            return unsafe { sum_avx512(words) };
        }
        if is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked above); the kernel reads only `words`.
            return unsafe { sum_avx2(words) };
        }
    }
    words.iter().fold(0u64, |a, b| a.wrapping_add(*b))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sum_avx512(words: &[u64]) -> u64 {
    use std::arch::x86_64::*;
    let (mut a0, mut a1, mut a2, mut a3) = (
        _mm512_setzero_si512(),
        _mm512_setzero_si512(),
        _mm512_setzero_si512(),
        _mm512_setzero_si512(),
    );
    let mut blocks = words.chunks_exact(32);
    for b in &mut blocks {
        let p = b.as_ptr() as *const __m512i;
        a0 = _mm512_add_epi64(a0, _mm512_loadu_si512(p));
        a1 = _mm512_add_epi64(a1, _mm512_loadu_si512(p.add(1)));
        a2 = _mm512_add_epi64(a2, _mm512_loadu_si512(p.add(2)));
        a3 = _mm512_add_epi64(a3, _mm512_loadu_si512(p.add(3)));
    }
    let s = _mm512_add_epi64(_mm512_add_epi64(a0, a1), _mm512_add_epi64(a2, a3));
    let tail = blocks
        .remainder()
        .iter()
        .fold(0u64, |a, b| a.wrapping_add(*b));
    (_mm512_reduce_add_epi64(s) as u64).wrapping_add(tail)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sum_avx2(words: &[u64]) -> u64 {
    use std::arch::x86_64::*;
    let (mut a0, mut a1, mut a2, mut a3) = (
        _mm256_setzero_si256(),
        _mm256_setzero_si256(),
        _mm256_setzero_si256(),
        _mm256_setzero_si256(),
    );
    let mut blocks = words.chunks_exact(16);
    for b in &mut blocks {
        let p = b.as_ptr() as *const __m256i;
        a0 = _mm256_add_epi64(a0, _mm256_loadu_si256(p));
        a1 = _mm256_add_epi64(a1, _mm256_loadu_si256(p.add(1)));
        a2 = _mm256_add_epi64(a2, _mm256_loadu_si256(p.add(2)));
        a3 = _mm256_add_epi64(a3, _mm256_loadu_si256(p.add(3)));
    }
    let s = _mm256_add_epi64(_mm256_add_epi64(a0, a1), _mm256_add_epi64(a2, a3));
    let mut lanes = [0u64; 4];
    _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, s);
    let tail = blocks
        .remainder()
        .iter()
        .fold(0u64, |a, b| a.wrapping_add(*b));
    lanes.iter().fold(tail, |a, b| a.wrapping_add(*b))
}

/// faer's f32 GEMM rate on this machine with `threads` threads, GFLOP/s (best of several).
pub fn gemm_rate(threads: usize) -> f64 {
    use faer::{Accum, Mat, Par};
    let (m, n, k) = (1024usize, 4096usize, 1024usize);
    let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 17) as f32 * 0.01);
    let b = Mat::<f32>::from_fn(k, n, |i, j| ((i * 5 + j * 11) % 13) as f32 * 0.01);
    let mut c = Mat::<f32>::zeros(m, n);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    let par = if threads > 1 {
        Par::rayon(threads)
    } else {
        Par::Seq
    };
    let mut best = 0f64;
    for _ in 0..5 {
        let t = Instant::now();
        pool.install(|| {
            faer::linalg::matmul::matmul(
                c.as_mut(),
                Accum::Replace,
                a.as_ref(),
                b.as_ref(),
                1.0f32,
                par,
            )
        });
        let dt = t.elapsed().as_secs_f64();
        best = best.max(2.0 * (m * n * k) as f64 / dt / 1e9);
    }
    std::hint::black_box(&c);
    best
}

/// A synthetic memory of about `entries` entries (random unit views, smooth actions, H_r = 40,
/// A = 14, trajectories of 1,000 steps), built one trajectory at a time.
pub fn synthetic_memory(
    entries: usize,
    views: usize,
    dim: usize,
    dtype: Dtype,
    seed: u64,
) -> Result<Memory> {
    synthetic_memory_with(entries, views, dim, dtype, seed, false)
}

/// [`synthetic_memory`], with the compact int8 tier when `compact`.
pub fn synthetic_memory_with(
    entries: usize,
    views: usize,
    dim: usize,
    dtype: Dtype,
    seed: u64,
    compact: bool,
) -> Result<Memory> {
    lazy_memory(entries, views, dim, dtype, compact, |i, steps| {
        let mut rng = Rng::new(seed.wrapping_add(i as u64 * 7_919));
        let mut emb = Vec::with_capacity(steps * views * dim);
        for _ in 0..steps * views * dim / 2 {
            let r = rng.next_u64();
            emb.push(((r & 0xFFFF_FFFF) as u32 as f32 / u32::MAX as f32) - 0.5);
            emb.push(((r >> 32) as u32 as f32 / u32::MAX as f32) - 0.5);
        }
        if emb.len() < steps * views * dim {
            emb.push(0.25);
        }
        emb
    })
}

/// Like [`synthetic_memory`] with embeddings shaped like a CNN's pooled features along
/// demonstrations ([`engine::synthetic::pooled_features`]: all non-negative, same-phase frames
/// of other demonstrations at cosine ~0.96, consecutive frames ~0.99, any two ~0.8): the
/// realistic data of the pruning benchmark.
pub fn pooled_memory(
    entries: usize,
    views: usize,
    dim: usize,
    dtype: Dtype,
    seed: u64,
    compact: bool,
) -> Result<Memory> {
    lazy_memory(entries, views, dim, dtype, compact, |i, steps| {
        engine::synthetic::pooled_features(seed, views, dim, i as u64, steps)
    })
}

/// Steps of every synthetic trajectory.
pub const TRAJECTORY_STEPS: usize = 1000;

fn lazy_memory(
    entries: usize,
    views: usize,
    dim: usize,
    dtype: Dtype,
    compact: bool,
    embeddings: impl Fn(usize, usize) -> Vec<f32> + Sync,
) -> Result<Memory> {
    let h = 40usize;
    let a = 14usize;
    let per = TRAJECTORY_STEPS;
    let per_entries = per - h + 1;
    let n_traj = entries.div_ceil(per_entries).max(1);
    let last_steps = entries - (n_traj - 1) * per_entries + h - 1;
    let shapes: Vec<PlannedTrajectory> = (0..n_traj)
        .map(|i| PlannedTrajectory {
            name: format!("bench_{i:05}"),
            meta: TrajectoryMeta::default(),
            steps: if i + 1 == n_traj { last_steps } else { per },
            views,
            dim,
            action_dim: a,
        })
        .collect();
    let make = |i: usize| {
        let steps = shapes[i].steps;
        let emb = embeddings(i, steps);
        let actions: Vec<f32> = (0..steps * a)
            .map(|k| ((k / a) as f32 * 0.01 + (k % a) as f32).sin())
            .collect();
        Trajectory::from_parts(
            &shapes[i].name,
            TrajectoryMeta::default(),
            steps,
            views,
            dim,
            a,
            emb,
            Some(actions),
            None,
        )
        .expect("synthetic trajectory")
    };
    Ok(Memory::build_lazy(
        &shapes,
        make,
        BuildOptions {
            chunk_steps: h,
            dtype,
            shard_entries: None,
            compact,
        },
    )?)
}

/// Timings of the same queries through a pruning and a full-scan CPU backend.
#[derive(Debug, Clone)]
pub struct PruningTiming {
    /// Per query, pruned (certified pruning, warm start) with the rotated-prefix tier
    /// (`engine::prefix`, derived when the backend opens the memory) and the compact tier.
    pub prefixed: Vec<Duration>,
    /// Mean bytes read per query with the prefix tier (prefix rows, compact rows, rows).
    pub prefixed_bytes: f64,
    /// Per query, pruned (certified pruning, warm start) with the memory's compact tier.
    pub tiered: Vec<Duration>,
    /// Mean bytes read per query (full-precision rows and compact rows), pruned with the tier.
    pub tiered_bytes: f64,
    /// Per query, pruned (certified pruning, warm start) without the compact tier.
    pub pruned: Vec<Duration>,
    /// Per query, every view of every entry scored.
    pub full: Vec<Duration>,
    /// Mean bytes of embeddings read per query, pruned.
    pub pruned_bytes: f64,
    /// Mean bytes read per query, full scan.
    pub full_bytes: f64,
    /// Evaluations with a warm-start floor, and how many of those dropped it.
    pub floored: u64,
    /// See `floored`.
    pub dropped: u64,
}

/// Times `repeats` operator-mode evaluations of `queries(i)` through a pruning CPU backend
/// that scans the rotated-prefix tier and the memory's compact tier first, one with the compact
/// tier only, one with neither, and a full-scan one
/// (interleaved query by query, so all see the same machine state), after one untimed
/// warm-up query each; checks that all decide the same. (Without a tier in the memory the
/// first two are the same search.)
pub fn time_pruning(
    memory: &Arc<Memory>,
    threads: usize,
    repeats: usize,
    queries: impl Fn(usize) -> Query,
) -> Result<PruningTiming> {
    let make = |prune: bool, compact: bool, prefix: bool| -> Result<Monitor> {
        let backend = engine::retrieval::CpuBackend::new(
            memory.clone(),
            CpuOptions {
                threads,
                prune,
                compact,
                prefix,
                ..CpuOptions::default()
            },
        )?;
        let mut m = Monitor::new(
            Box::new(backend),
            &monitor_config(memory),
            Some(permissive()),
            Mode::Operator,
        )?;
        m.set_switching(false);
        Ok(m)
    };
    let (mut prefixed, mut tiered, mut pruned, mut full) = (
        make(true, true, true)?,
        make(true, true, false)?,
        make(true, false, false)?,
        make(false, false, false)?,
    );
    let mut out = PruningTiming {
        prefixed: Vec::with_capacity(repeats),
        prefixed_bytes: 0.0,
        tiered: Vec::with_capacity(repeats),
        tiered_bytes: 0.0,
        pruned: Vec::with_capacity(repeats),
        full: Vec::with_capacity(repeats),
        pruned_bytes: 0.0,
        full_bytes: 0.0,
        floored: 0,
        dropped: 0,
    };
    let bytes = |m: &Monitor| m.backend().bytes_scored().unwrap_or(0);
    let (mut bx, mut bt, mut bp, mut bf) = (0, 0, 0, 0);
    for i in 0..repeats + 1 {
        let q = queries(i);
        if i == 1 {
            (bx, bt, bp, bf) = (
                bytes(&prefixed),
                bytes(&tiered),
                bytes(&pruned),
                bytes(&full),
            );
        }
        let t = Instant::now();
        let x = prefixed.evaluate(&q, i as u64)?.clone();
        let tx = t.elapsed();
        let t = Instant::now();
        let c = tiered.evaluate(&q, i as u64)?.clone();
        let tt = t.elapsed();
        let t = Instant::now();
        let a = pruned.evaluate(&q, i as u64)?.clone();
        let tp = t.elapsed();
        let t = Instant::now();
        let b = full.evaluate(&q, i as u64)?.clone();
        let tf = t.elapsed();
        anyhow::ensure!(
            a == b && c == b && x == b,
            "query {i}: the pruned and the full scan decided differently"
        );
        if i > 0 {
            out.prefixed.push(tx);
            out.tiered.push(tt);
            out.pruned.push(tp);
            out.full.push(tf);
        }
    }
    out.prefixed_bytes = (bytes(&prefixed) - bx) as f64 / repeats as f64;
    out.tiered_bytes = (bytes(&tiered) - bt) as f64 / repeats as f64;
    out.pruned_bytes = (bytes(&pruned) - bp) as f64 / repeats as f64;
    out.full_bytes = (bytes(&full) - bf) as f64 / repeats as f64;
    let w = pruned.warm_start();
    (out.floored, out.dropped) = (w.floored, w.dropped);
    Ok(out)
}

/// A demonstration the memory does not hold (pooled features of trajectory `1_000_000` of
/// [`TRAJECTORY_STEPS`] steps), `[T][C][D]`, for [`pooled_stream_query`].
pub fn pooled_stream(memory: &Memory, seed: u64) -> Vec<f32> {
    engine::synthetic::pooled_features(
        seed,
        memory.views(),
        memory.dim(),
        1_000_000,
        TRAJECTORY_STEPS,
    )
}

/// Query `i` of a 30 Hz stream along `stream` ([`pooled_stream`]), from its step 300 on.
pub fn pooled_stream_query(memory: &Memory, stream: &[f32], i: usize) -> Query {
    let (c, d, h, a) = (
        memory.views(),
        memory.dim(),
        memory.chunk_steps(),
        memory.action_dim(),
    );
    let t = (300 + i) % (stream.len() / (c * d));
    let emb = &stream[t * c * d..(t + 1) * c * d];
    let chunk: Vec<f32> = memory.entry_actions(t as u32).to_vec();
    debug_assert_eq!(chunk.len(), h * a);
    Query::new(emb, &chunk, c, d, h, a).expect("valid query")
}

/// A query like the memory's data (random unit views, a chunk near the actions).
pub fn synthetic_query(memory: &Memory, seed: u64) -> Query {
    let (c, d, h, a) = (
        memory.views(),
        memory.dim(),
        memory.chunk_steps(),
        memory.action_dim(),
    );
    let mut rng = Rng::new(seed);
    let emb: Vec<f32> = (0..c * d).map(|_| rng.symmetric()).collect();
    let chunk: Vec<f32> = memory
        .entry_actions(0)
        .iter()
        .map(|x| x + 0.1 * rng.symmetric())
        .collect();
    debug_assert_eq!(chunk.len(), h * a);
    Query::new(&emb, &chunk, c, d, h, a).expect("valid query")
}

fn monitor_config(memory: &Memory) -> MonitorConfig {
    MonitorConfig {
        views: memory.views(),
        chunk_steps: memory.chunk_steps(),
        ..MonitorConfig::default()
    }
}

fn open(
    choice: BackendChoice,
    memory: Arc<Memory>,
    threads: usize,
) -> Result<Box<dyn RetrievalBackend>> {
    open_with(choice, memory, threads, true)
}

fn open_with(
    choice: BackendChoice,
    memory: Arc<Memory>,
    threads: usize,
    prune: bool,
) -> Result<Box<dyn RetrievalBackend>> {
    Ok(open_backend(
        choice,
        memory,
        CpuOptions {
            threads,
            prune,
            ..CpuOptions::default()
        },
    )?
    .backend)
}

/// Thresholds that accept everything (the benchmarks time work, not decisions).
pub fn permissive() -> Thresholds {
    let m = ModeThresholds {
        visual_support: -2.0,
        action_risk: f64::MAX,
        samples: 0,
    };
    Thresholds {
        policy: m,
        operator: m,
    }
}

/// Times `repeats` global (operator-mode) evaluations: retrieval over every entry + scoring,
/// every view of every entry scored (a CPU backend without pruning: the full scan whose
/// bandwidth the report compares; [`time_pruning`] times pruning against it).
pub fn time_global_query(
    memory: &Arc<Memory>,
    choice: BackendChoice,
    threads: usize,
    repeats: usize,
) -> Result<Vec<Duration>> {
    let backend = open_with(choice, memory.clone(), threads, false)?;
    let mut monitor = Monitor::new(
        backend,
        &monitor_config(memory),
        Some(permissive()),
        Mode::Operator,
    )?;
    monitor.set_switching(false);
    let mut times = Vec::with_capacity(repeats);
    for i in 0..repeats + 1 {
        let q = synthetic_query(memory, 1000 + i as u64);
        let t = Instant::now();
        let e = monitor.evaluate(&q, i as u64)?;
        std::hint::black_box(e);
        if i > 0 {
            times.push(t.elapsed());
        }
    }
    Ok(times)
}

/// Evicts the caches: reads a buffer larger than any last-level cache.
pub struct CacheFlusher(Vec<u64>);

impl CacheFlusher {
    /// A 256 MiB buffer.
    pub fn new() -> Self {
        Self((0..(256usize << 20) / 8).map(|i| i as u64).collect())
    }
    /// Reads the whole buffer.
    pub fn flush(&self) {
        let x = self.0.iter().step_by(8).fold(0u64, |a, b| a ^ b);
        std::hint::black_box(x);
    }
}

impl Default for CacheFlusher {
    fn default() -> Self {
        Self::new()
    }
}

/// Times policy-mode evaluations inside `J = 16` windows of `B = 40` (the windows are
/// initialised first, untimed; then evaluations every 6 steps, window updates included),
/// back to back (warm caches).
pub fn time_policy_query(
    memory: &Arc<Memory>,
    choice: BackendChoice,
    threads: usize,
    repeats: usize,
) -> Result<Vec<Duration>> {
    time_policy_query_with(memory, choice, threads, repeats, false)
}

/// [`time_policy_query`], with `cold`: the caches are flushed before each evaluation, as the
/// policy's own inference between two 5 Hz evaluations would.
pub fn time_policy_query_with(
    memory: &Arc<Memory>,
    choice: BackendChoice,
    threads: usize,
    repeats: usize,
    cold: bool,
) -> Result<Vec<Duration>> {
    let flusher = cold.then(CacheFlusher::new);
    let backend = open(choice, memory.clone(), threads)?;
    let mut monitor = Monitor::new(
        backend,
        &monitor_config(memory),
        Some(permissive()),
        Mode::Policy,
    )?;
    monitor.set_switching(false);
    let q = synthetic_query(memory, 77);
    monitor.evaluate(&q, 0)?;
    let mut times = Vec::with_capacity(repeats);
    for i in 1..=repeats {
        if let Some(f) = &flusher {
            f.flush();
        }
        let t = Instant::now();
        let e = monitor.evaluate(&q, 6 * i as u64)?;
        std::hint::black_box(e);
        times.push(t.elapsed());
    }
    Ok(times)
}

/// Times the batched retrieval of calibration: `n` queries against the whole memory.
pub fn time_batch(
    memory: &Arc<Memory>,
    choice: BackendChoice,
    threads: usize,
    n: usize,
    repeats: usize,
) -> Result<Vec<Duration>> {
    let mut backend = open(choice, memory.clone(), threads)?;
    let (c, d) = (memory.views(), memory.dim());
    let mut queries = Vec::with_capacity(n * c * d);
    for i in 0..n {
        queries.extend_from_slice(synthetic_query(memory, 5000 + i as u64).embeddings_f32());
    }
    let mut out = Vec::new();
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t = Instant::now();
        backend.top_k(&queries, Scope::All, candidates_for(16), &mut out)?;
        times.push(t.elapsed());
        std::hint::black_box(&out);
    }
    Ok(times)
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|x| x.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// Runs every benchmark of issue 2 and returns the report.
pub fn run(opts: &BenchOptions) -> Result<Report> {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let threads = if opts.threads == 0 {
        cores
    } else {
        opts.threads
    };
    let date = std::process::Command::new("date")
        .arg("+%Y-%m-%d %H:%M %Z")
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default();
    tracing::info!("measuring read bandwidth and GEMM rate ({threads} threads)");
    let bw = read_bandwidth(2 << 30, threads);
    let gemm = gemm_rate(threads);
    let mut rows = Vec::new();
    let mut backend_name = String::new();
    let largest = opts.entries.iter().copied().max().unwrap_or(0);
    for &dtype in &opts.dtypes {
        for &n in &opts.entries {
            tracing::info!("building a synthetic {dtype} memory of {n} entries");
            let memory = Arc::new(synthetic_memory(n, opts.views, opts.dim, dtype, 42)?);
            if backend_name.is_empty() {
                backend_name = open(opts.backend, memory.clone(), threads)?.name();
            }
            let bytes = (memory.len() * memory.views() * memory.dim() * dtype.size()) as f64;
            tracing::info!("timing global queries");
            let mut t = time_global_query(&memory, opts.backend, threads, opts.repeats)?;
            let (median, min) = median_min_ms(&mut t);
            let rate = bytes / (median / 1e3) / 1e9;
            let ratio = rate / bw;
            let target = if dtype == Dtype::F16 {
                ">= 0.70 of read bandwidth"
            } else {
                "(f16 target only)"
            };
            rows.push(Row {
                case: format!(
                    "global query, N={}, C={}, D={}, {dtype}",
                    memory.len(),
                    opts.views,
                    opts.dim
                ),
                median_ms: median,
                min_ms: min,
                rate,
                unit: "GB/s".into(),
                limit: bw,
                ratio,
                target: target.into(),
                meets_target: dtype != Dtype::F16 || ratio >= 0.7,
            });
            if n == *opts.entries.iter().min().expect("entries") {
                for cold in [false, true] {
                    tracing::info!(
                        "timing policy-mode queries ({} caches)",
                        if cold { "cold" } else { "warm" }
                    );
                    let mut t = time_policy_query_with(
                        &memory,
                        opts.backend,
                        threads,
                        opts.repeats.max(50) * 4,
                        cold,
                    )?;
                    let (median, min) = median_min_ms(&mut t);
                    rows.push(Row {
                        case: format!(
                            "policy-mode query, J=16 x B=40, N={}, {dtype}, {} caches",
                            memory.len(),
                            if cold { "cold" } else { "warm" }
                        ),
                        median_ms: median,
                        min_ms: min,
                        rate: 1.0 / median,
                        unit: "1/ms".into(),
                        limit: 1.0,
                        ratio: 1.0 / median,
                        target: "< 1 ms (ratio > 1)".into(),
                        meets_target: median < 1.0,
                    });
                }
            }
            if n == largest && dtype == Dtype::F16 && !opts.no_load {
                let dir = opts.scratch.clone().unwrap_or_else(std::env::temp_dir);
                let path = dir.join(format!("autointervene-bench-{}.aimem", std::process::id()));
                tracing::info!("writing {} for the load benchmark", path.display());
                memory
                    .save(&path)
                    .with_context(|| format!("cannot write {}", path.display()))?;
                let mut times = Vec::new();
                for _ in 0..3 {
                    let t = Instant::now();
                    let m = Memory::open(&path)?;
                    times.push(t.elapsed());
                    std::hint::black_box(m.len());
                }
                std::fs::remove_file(&path).ok();
                let (median, min) = median_min_ms(&mut times);
                let file_bytes = memory.byte_len() as f64;
                rows.push(Row {
                    case: format!(
                        "open + verify memory file, N={}, {dtype} ({:.2} GB)",
                        memory.len(),
                        file_bytes / 1e9
                    ),
                    median_ms: median,
                    min_ms: min,
                    rate: file_bytes / (median / 1e3) / 1e9,
                    unit: "GB/s".into(),
                    limit: bw,
                    ratio: 1000.0 / median,
                    target: "< 1 s (ratio > 1)".into(),
                    meets_target: median < 1000.0,
                });
            }
            if opts.pruning && dtype == Dtype::F16 {
                drop(memory);
                tracing::info!("building the random-view {dtype} memory of {n} entries again, with the compact tier");
                let memory = Arc::new(synthetic_memory_with(
                    n, opts.views, opts.dim, dtype, 42, true,
                )?);
                tracing::info!("timing certified pruning on random views");
                let t = time_pruning(&memory, threads, opts.repeats, |i| {
                    synthetic_query(&memory, 1000 + i as u64)
                })?;
                rows.extend(pruning_rows(&t, "random views", &memory, dtype, bw, false));
                drop(memory);
                tracing::info!(
                    "building a pooled-feature {dtype} memory of {n} entries with the compact tier"
                );
                let memory = Arc::new(pooled_memory(n, opts.views, opts.dim, dtype, 42, true)?);
                let stream = pooled_stream(&memory, 42);
                tracing::info!("timing certified pruning on pooled features");
                let t = time_pruning(&memory, threads, opts.repeats, |i| {
                    pooled_stream_query(&memory, &stream, i)
                })?;
                rows.extend(pruning_rows(
                    &t,
                    "pooled features",
                    &memory,
                    dtype,
                    bw,
                    true,
                ));
            }
        }
        tracing::info!(
            "timing batched calibration ({} x {})",
            opts.batch_queries,
            opts.batch_entries
        );
        let memory = Arc::new(synthetic_memory(
            opts.batch_entries,
            opts.views,
            opts.dim,
            dtype,
            43,
        )?);
        let mut t = time_batch(&memory, opts.backend, threads, opts.batch_queries, 3)?;
        let (median, min) = median_min_ms(&mut t);
        let flops = 2.0 * (opts.batch_queries * memory.len() * opts.views * opts.dim) as f64;
        let rate = flops / (median / 1e3) / 1e9;
        rows.push(Row {
            case: format!(
                "batched calibration, {} queries x N={}, {dtype}",
                opts.batch_queries,
                memory.len()
            ),
            median_ms: median,
            min_ms: min,
            rate,
            unit: "GFLOP/s".into(),
            limit: gemm,
            ratio: rate / gemm,
            target: ">= 0.50 of GEMM rate".into(),
            meets_target: rate / gemm >= 0.5,
        });
    }
    Ok(Report {
        machine: Machine {
            cpu: cpu_model(),
            cores,
            threads,
            date,
            backend: backend_name,
        },
        read_bandwidth_gbs: bw,
        gemm_gflops: gemm,
        rows,
    })
}
#[cfg(feature = "gpu")]
pub mod gpu;

/// The table rows of a pruning comparison: pruned with the prefix and compact tiers, with the
/// compact tier, and with neither.
fn pruning_rows(
    t: &PruningTiming,
    data: &str,
    memory: &Memory,
    dtype: Dtype,
    bw: f64,
    realistic: bool,
) -> [Row; 3] {
    [
        pruning_row(
            t,
            &t.prefixed,
            t.prefixed_bytes,
            "certified pruning + prefix tier + int8 tier + warm start",
            data,
            memory,
            dtype,
            bw,
            realistic,
        ),
        pruning_row(
            t,
            &t.tiered,
            t.tiered_bytes,
            "certified pruning + int8 tier + warm start",
            data,
            memory,
            dtype,
            bw,
            realistic,
        ),
        pruning_row(
            t,
            &t.pruned,
            t.pruned_bytes,
            "certified pruning + warm start",
            data,
            memory,
            dtype,
            bw,
            realistic,
        ),
    ]
}

/// The table row of a pruning comparison: the pruned median, bytes per query, and the ratio
/// of the full scan's median to it (the speed-up in the same run). Targets (issue 13): on
/// pooled features at least 3x the full scan (under 3 ms at 50,000 entries); on random views
/// never more than 5% slower.
#[allow(clippy::too_many_arguments)]
fn pruning_row(
    t: &PruningTiming,
    times: &[Duration],
    bytes: f64,
    method: &str,
    data: &str,
    memory: &Memory,
    dtype: Dtype,
    bw: f64,
    realistic: bool,
) -> Row {
    let (mut p, mut f) = (times.to_vec(), t.full.clone());
    let (median, min) = median_min_ms(&mut p);
    let (full_median, _) = median_min_ms(&mut f);
    let speedup = full_median / median;
    let floor_ms = t.full_bytes / (bw * 1e9) * 1e3;
    let (target, ratio, meets) = if realistic && memory.len() <= 100_000 {
        (
            "< 3 ms (ratio: 3 ms / median)".to_string(),
            3.0 / median,
            median < 3.0,
        )
    } else if realistic {
        (">= 3x the full scan".to_string(), speedup, speedup >= 3.0)
    } else {
        (
            ">= 0.95x the full scan".to_string(),
            speedup,
            speedup >= 0.95,
        )
    };
    Row {
        case: format!(
            "global query, {method}, {data}, N={}, C={}, D={}, {dtype}: \
             {:.1} of {:.1} MB read per query, full scan {full_median:.2} ms \
             (bandwidth floor {floor_ms:.2} ms), floor dropped {}/{}; rate: x full scan, limit: x \
             bandwidth floor",
            memory.len(),
            memory.views(),
            memory.dim(),
            bytes / 1e6,
            t.full_bytes / 1e6,
            t.dropped,
            t.floored,
        ),
        median_ms: median,
        min_ms: min,
        // rate: x over the full scan of the same run; limit: x over the full scan's bandwidth
        // floor (its bytes at the measured read bandwidth).
        rate: speedup,
        unit: "x".into(),
        limit: floor_ms / median,
        ratio,
        target,
        meets_target: meets,
    }
}
