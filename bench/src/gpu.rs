//! GPU backend benchmarks (issue 3): the same cases as the CPU benchmark on the wgpu backend,
//! each beside the CPU backend's figure on the same machine, against the card's measured
//! copy bandwidth. Used by `benches/gpu_table.rs` (the table `bench/gpu.sh` prints) and
//! `benches/gpu_retrieval.rs` (criterion).

use std::fmt::Write as _;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use engine::config::MonitorConfig;
use engine::memory::{Dtype, Memory};
use engine::monitor::{HandoffMonitor as _, Mode, Monitor};
use engine::retrieval::gpu::{copy_bandwidth, GpuBackend, GpuOptions};
use engine::retrieval::{
    candidates_for, BackendChoice, CpuBackend, CpuOptions, RetrievalBackend, Scope,
};

use crate::{median_min_ms, read_bandwidth, synthetic_memory, synthetic_query, time_policy_query};

/// What the GPU table runs (`benches/gpu_table.rs` parses these from `--key value` flags).
#[derive(Debug, Clone)]
pub struct GpuBenchOptions {
    /// Memory sizes of the single-query cases.
    pub entries: Vec<usize>,
    /// Storage types.
    pub dtypes: Vec<Dtype>,
    /// `C`.
    pub views: usize,
    /// `D`.
    pub dim: usize,
    /// Timed repetitions of each single-query case (median reported).
    pub repeats: usize,
    /// Batched cases: (queries, entries).
    pub batches: Vec<(usize, usize)>,
    /// Also time the CPU backend on every case.
    pub cpu: bool,
    /// CPU threads (0: all cores).
    pub threads: usize,
    /// GPU backend options (adapter, trusted kernels, ...).
    pub gpu: GpuOptions,
}

impl Default for GpuBenchOptions {
    fn default() -> Self {
        Self {
            entries: vec![50_000, 1_000_000],
            dtypes: vec![Dtype::F16, Dtype::F32],
            views: 3,
            dim: 1024,
            repeats: 15,
            batches: vec![(1_000, 50_000), (10_000, 50_000)],
            cpu: true,
            threads: 0,
            gpu: GpuOptions {
                allow_software: true,
                ..GpuOptions::default()
            },
        }
    }
}

impl GpuBenchOptions {
    /// Parses `--entries 50000,1000000 --dtypes f16,f32 --views 3 --dim 1024 --repeats 15
    /// --batches 1000x50000,10000x50000 --no-cpu --threads 0 --adapter NAME --trusted
    /// --software`; unknown flags (cargo's `--bench`) are ignored.
    pub fn parse(args: impl IntoIterator<Item = String>) -> Result<Self> {
        let mut o = Self::default();
        let mut it = args.into_iter();
        let list = |v: Option<String>, what: &str| -> Result<Vec<String>> {
            Ok(v.with_context(|| format!("{what} needs a value"))?
                .split(',')
                .map(str::to_string)
                .collect())
        };
        while let Some(a) = it.next() {
            match a.as_str() {
                "--entries" => {
                    o.entries = list(it.next(), "--entries")?
                        .iter()
                        .map(|s| s.parse().context("--entries"))
                        .collect::<Result<_>>()?
                }
                "--dtypes" => {
                    o.dtypes = list(it.next(), "--dtypes")?
                        .iter()
                        .map(|s| s.parse::<Dtype>().map_err(anyhow::Error::msg))
                        .collect::<Result<_>>()?
                }
                "--views" => o.views = it.next().context("--views")?.parse()?,
                "--dim" => o.dim = it.next().context("--dim")?.parse()?,
                "--repeats" => o.repeats = it.next().context("--repeats")?.parse()?,
                "--threads" => o.threads = it.next().context("--threads")?.parse()?,
                "--batches" => {
                    o.batches = list(it.next(), "--batches")?
                        .iter()
                        .filter(|s| !s.is_empty())
                        .map(|s| {
                            let (q, n) = s.split_once('x').context("--batches takes QxN")?;
                            Ok((q.parse()?, n.parse()?))
                        })
                        .collect::<Result<_>>()?
                }
                "--no-cpu" => o.cpu = false,
                "--adapter" => o.gpu.adapter = Some(it.next().context("--adapter")?),
                "--trusted" => o.gpu.trusted_shaders = true,
                _ => {}
            }
        }
        anyhow::ensure!(o.repeats > 0, "--repeats must be positive");
        Ok(o)
    }
}

fn monitor(backend: Box<dyn RetrievalBackend>, start: Mode) -> Result<Monitor> {
    let memory = backend.memory().clone();
    let cfg = MonitorConfig {
        views: memory.views(),
        chunk_steps: memory.chunk_steps(),
        ..MonitorConfig::default()
    };
    let mut m = Monitor::new(backend, &cfg, Some(crate::permissive()), start)?;
    m.set_switching(false);
    Ok(m)
}

/// Median milliseconds of `repeats` calls of `f` after one untimed warm-up call.
fn time(repeats: usize, mut f: impl FnMut(usize) -> Result<()>) -> Result<f64> {
    f(0)?;
    let mut times: Vec<Duration> = Vec::with_capacity(repeats);
    for i in 1..=repeats {
        let t = Instant::now();
        f(i)?;
        times.push(t.elapsed());
    }
    Ok(median_min_ms(&mut times).0)
}

/// Timings of one backend on one memory.
struct Single {
    top_k_ms: f64,
    host_ms: f64,
    evaluate_ms: f64,
    policy_ms: f64,
}

/// `top_k` alone on `backend`, then full operator-mode evaluations through a monitor over it;
/// the policy-mode case opens its own backend through `open_backend(choice)`.
fn single(
    mut backend: Box<dyn RetrievalBackend>,
    choice: BackendChoice,
    threads: usize,
    repeats: usize,
) -> Result<Single> {
    let memory = backend.memory().clone();
    let qs: Vec<_> = (0..repeats + 1)
        .map(|i| synthetic_query(&memory, 1000 + i as u64))
        .collect();
    let mut out = Vec::new();
    let mut hits = vec![Vec::new(); repeats + 1];
    let top_k_ms = time(repeats, |i| {
        backend.top_k(
            qs[i].embeddings_f32(),
            Scope::All,
            candidates_for(16),
            &mut out,
        )?;
        hits[i] = std::mem::take(&mut out[0]);
        Ok(())
    })?;
    let mut mon = monitor(backend, Mode::Operator)?;
    let host_ms = time(repeats, |i| {
        std::hint::black_box(mon.evaluate_with_candidates(&qs[i], i as u64, &hits[i])?);
        Ok(())
    })?;
    let evaluate_ms = time(repeats, |i| {
        std::hint::black_box(mon.evaluate(&qs[i], i as u64)?);
        Ok(())
    })?;
    drop(mon);
    let mut policy = time_policy_query(&memory, choice, threads, repeats)?;
    let policy_ms = median_min_ms(&mut policy).0;
    Ok(Single {
        top_k_ms,
        host_ms,
        evaluate_ms,
        policy_ms,
    })
}

fn batch_ms(backend: &mut dyn RetrievalBackend, n: usize) -> Result<f64> {
    let memory = backend.memory().clone();
    let mut queries = Vec::new();
    for i in 0..n {
        queries.extend_from_slice(synthetic_query(&memory, 5000 + i as u64).embeddings_f32());
    }
    let mut out = Vec::new();
    let t = Instant::now();
    backend.top_k(&queries, Scope::All, candidates_for(16), &mut out)?;
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

fn cpu_backend(memory: &Arc<Memory>, threads: usize) -> Result<Box<dyn RetrievalBackend>> {
    Ok(Box::new(CpuBackend::new(
        memory.clone(),
        CpuOptions {
            threads,
            ..CpuOptions::default()
        },
    )?))
}

/// Runs every case and returns the report as Markdown (a header and one table).
pub fn run(o: &GpuBenchOptions) -> Result<String> {
    let mut s = String::new();
    let bw = copy_bandwidth(o.gpu.adapter.as_deref(), 1 << 30, 10)?;
    let threads = if o.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        o.threads
    };
    let host_bw = if o.cpu {
        read_bandwidth(1 << 30, threads)
    } else {
        0.0
    };
    writeln!(s, "adapter: {}", bw.adapter)?;
    writeln!(
        s,
        "device copy bandwidth: {:.1} GB/s ({} x {} MiB copies, read + write traffic)",
        bw.gbs,
        bw.copies,
        bw.bytes >> 20
    )?;
    if o.cpu {
        writeln!(
            s,
            "host read bandwidth: {host_bw:.1} GB/s ({threads} threads)"
        )?;
    }
    writeln!(s)?;
    writeln!(
        s,
        "| case | GPU median | GPU rate | GPU / copy bw | CPU median | CPU rate | target |"
    )?;
    writeln!(s, "|---|---|---|---|---|---|---|")?;
    let row = |s: &mut String,
               case: &str,
               g: f64,
               gr: String,
               ratio: String,
               c: Option<f64>,
               cr: String,
               target: &str| {
        let c = c.map_or("-".to_string(), |c| format!("{c:.3} ms"));
        writeln!(
            s,
            "| {case} | {g:.3} ms | {gr} | {ratio} | {c} | {cr} | {target} |"
        )
        .ok();
    };
    for &dtype in &o.dtypes {
        for &n in &o.entries {
            eprintln!("single-query cases: {n} entries, {dtype}");
            let memory = Arc::new(synthetic_memory(n, o.views, o.dim, dtype, 42)?);
            let bytes = (memory.len() * o.views * o.dim * dtype.size()) as f64;
            let t = Instant::now();
            let g = GpuBackend::new(memory.clone(), o.gpu.clone())?;
            let load = t.elapsed().as_secs_f64();
            let name = g.name();
            let gs = single(Box::new(g), BackendChoice::Gpu, o.threads, o.repeats)?;
            let cs = if o.cpu {
                Some(single(
                    cpu_backend(&memory, o.threads)?,
                    BackendChoice::Cpu,
                    o.threads,
                    o.repeats,
                )?)
            } else {
                None
            };
            let gbs = |ms: f64| bytes / (ms * 1e-3) / 1e9;
            let label = format!("{n} x {} x {} {dtype}", o.views, o.dim);
            let big = n >= 1_000_000 && dtype == Dtype::F16 && o.views == 3 && o.dim == 1024;
            row(
                &mut s,
                &format!("global top-K, {label} ({name})"),
                gs.top_k_ms,
                format!("{:.1} GB/s", gbs(gs.top_k_ms)),
                format!("{:.2}", gbs(gs.top_k_ms) / bw.gbs),
                cs.as_ref().map(|c| c.top_k_ms),
                cs.as_ref().map_or("-".into(), |c| {
                    format!(
                        "{:.1} GB/s ({:.2} of host bw)",
                        gbs(c.top_k_ms),
                        gbs(c.top_k_ms) / host_bw
                    )
                }),
                if big {
                    "<= 3 ms, >= 0.70 of copy bw"
                } else {
                    ""
                },
            );
            row(
                &mut s,
                &format!("host scoring of the candidates (f64 rescore, SPEC 3.3-3.6), {label}"),
                gs.host_ms,
                "".into(),
                "".into(),
                cs.as_ref().map(|c| c.host_ms),
                "".into(),
                "",
            );
            row(
                &mut s,
                &format!("global evaluation (top-K + host scoring), {label}"),
                gs.evaluate_ms,
                "".into(),
                "".into(),
                cs.as_ref().map(|c| c.evaluate_ms),
                "".into(),
                "",
            );
            row(
                &mut s,
                &format!("policy-mode evaluation (J = 16 windows of B = 40), {label}"),
                gs.policy_ms,
                "".into(),
                "".into(),
                cs.as_ref().map(|c| c.policy_ms),
                "".into(),
                "",
            );
            row(
                &mut s,
                &format!("load (upload to the device), {label}"),
                load * 1e3,
                format!("{:.1} GB/s", bytes / load / 1e9),
                "".into(),
                None,
                "".into(),
                "",
            );
        }
    }
    for &(nq, n) in &o.batches {
        eprintln!("batched case: {nq} queries x {n} entries");
        let dtype = o.dtypes.first().copied().unwrap_or(Dtype::F16);
        let memory = Arc::new(synthetic_memory(n, o.views, o.dim, dtype, 43)?);
        let flop = 2.0 * nq as f64 * n as f64 * (o.views * o.dim) as f64;
        let mut g = GpuBackend::new(memory.clone(), o.gpu.clone())?;
        batch_ms(&mut g, 64.min(nq))?;
        let gms = batch_ms(&mut g, nq)?;
        drop(g);
        let cms = if o.cpu {
            Some(batch_ms(cpu_backend(&memory, o.threads)?.as_mut(), nq)?)
        } else {
            None
        };
        let target = if nq >= 10_000 && n == 50_000 {
            "<= 1 s total"
        } else {
            ""
        };
        row(
            &mut s,
            &format!(
                "batched calibration, {nq} queries x {n} x {} x {} {dtype} (total)",
                o.views, o.dim
            ),
            gms,
            format!("{:.0} GFLOP/s", flop / (gms * 1e-3) / 1e9),
            "".into(),
            cms,
            cms.map_or("-".into(), |c| {
                format!("{:.0} GFLOP/s", flop / (c * 1e-3) / 1e9)
            }),
            target,
        );
    }
    Ok(s)
}
