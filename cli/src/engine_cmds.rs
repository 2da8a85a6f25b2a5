//! Engine commands: `memory`, `calibrate`, `replay`, `bench` (SPEC.md section 9).
//!
//! Parsing and wiring only: every computation is an `engine` (or `bench`) call.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::{Args, Subcommand};
use engine::memory::{Dtype, Memory};
use engine::monitor::Mode;
use engine::retrieval::BackendChoice;
use indicatif::ProgressBar;

/// `autointervene memory ...`
#[derive(Debug, Subcommand)]
pub enum MemoryCmd {
    /// Build a memory file from demonstration trajectories (SPEC.md section 2).
    ///
    /// Each TRAJ is a *.safetensors file or a directory (all its *.safetensors, sorted by name);
    /// arguments keep their order, which is the entry order. Trajectories shorter than H_r
    /// contribute nothing (a warning). Any bad input is an error and nothing is written.
    Build {
        /// TOML config; `monitor.views` and `monitor.chunk_steps` (H_r) shape the memory.
        #[arg(long, value_name = "CFG")]
        config: PathBuf,
        /// The memory file to write (whole or not at all).
        #[arg(long, value_name = "MEM")]
        out: PathBuf,
        /// Embedding storage: f32 (exact) or f16 (half the bytes, scores within 1e-3).
        #[arg(long, default_value = "f32")]
        dtype: Dtype,
        /// Entries per shard (default 2^18, capped so a shard's view block stays under 1 GiB).
        #[arg(long, value_name = "N")]
        shard_entries: Option<u32>,
        /// Also store the compact int8 tier (one byte per component and 16 bytes per row and
        /// view: +50% over f16), which pruned CPU searches scan first; the answers are the
        /// same with or without it.
        #[arg(long)]
        compact_tier: bool,
        /// Re-encode recordings with this policy package's encoder: the inputs are then
        /// recordings (.mcap files or directories) of demonstrations and intervention segments,
        /// each recorded step's frames and state proposed on by the package (its embeddings),
        /// with the recorded actions.
        #[arg(long, value_name = "PKG")]
        policy: Option<PathBuf>,
        /// Trajectory files or directories (recordings with --policy).
        #[arg(required = true, value_name = "TRAJ")]
        trajectories: Vec<PathBuf>,
    },
    /// Append trajectories (e.g. intervention segments) to a memory without rebuilding it.
    Append {
        /// The memory to extend.
        #[arg(long, value_name = "MEM")]
        memory: PathBuf,
        /// Where to write the extended memory (default: replace MEM atomically).
        #[arg(long, value_name = "OUT")]
        out: Option<PathBuf>,
        /// Trajectory files or directories.
        #[arg(required = true, value_name = "TRAJ")]
        trajectories: Vec<PathBuf>,
    },
    /// Print what a memory file holds (verifies every checksum).
    Info {
        /// The memory file.
        #[arg(value_name = "MEM")]
        memory: PathBuf,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

/// Options shared by the commands that retrieve.
#[derive(Debug, Args)]
pub struct RetrievalArgs {
    /// Retrieval backend: `auto` (a hardware GPU when present, else the CPU), `gpu` or `cpu`.
    #[arg(long, default_value = "auto")]
    pub backend: BackendChoice,
    /// CPU worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Restrict retrieval to the entries of trajectories with this task label. The
    /// normalisation sigma stays the whole memory's, so a task-restricted monitor can score
    /// differently from a memory built from that task alone.
    #[arg(long)]
    pub task: Option<String>,
}

/// `autointervene calibrate`
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// TOML config (monitor, schedule and calibration sections).
    #[arg(long, value_name = "CFG")]
    pub config: PathBuf,
    /// The memory file (calibration trajectories must not be part of it).
    #[arg(long, value_name = "MEM")]
    pub memory: PathBuf,
    /// Where to write the thresholds JSON (whole or not at all).
    #[arg(long, value_name = "THRESH.json")]
    pub out: PathBuf,
    #[command(flatten)]
    pub retrieval: RetrievalArgs,
    /// Recompute the calibration proposals with this policy package: the inputs are then
    /// held-out demonstration recordings (.mcap files or directories), re-encoded and proposed
    /// on step by step.
    #[arg(long, value_name = "PKG")]
    pub policy: Option<PathBuf>,
    /// Held-out calibration trajectories (files or directories) with `proposals` (recordings
    /// with --policy).
    #[arg(required = true, value_name = "CAL")]
    pub trajectories: Vec<PathBuf>,
}

/// `autointervene replay`
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// TOML config.
    #[arg(long, value_name = "CFG")]
    pub config: PathBuf,
    /// The memory file.
    #[arg(long, value_name = "MEM")]
    pub memory: PathBuf,
    /// Thresholds from `autointervene calibrate`.
    #[arg(long, value_name = "THRESH.json")]
    pub thresholds: PathBuf,
    /// Who controls the robot at the first recorded step (required for a trajectory file; a
    /// recording's default is the authority it started with).
    #[arg(long)]
    pub start: Option<Mode>,
    /// Disable authority switching (counters still count).
    #[arg(long)]
    pub forced: bool,
    /// Recordings only: let the replayed decisions set the mode of the next evaluation instead
    /// of putting the monitor into each evaluation's recorded mode.
    #[arg(long)]
    pub free: bool,
    #[command(flatten)]
    pub retrieval: RetrievalArgs,
    /// What to replay: a trajectory file (with `embeddings` and `proposals`), replayed on the
    /// SPEC's schedule, or a recording (`.mcap`, docs/recording.md), whose recorded proposals
    /// are evaluated at the recorded evaluation steps.
    #[arg(value_name = "QUERY")]
    pub trajectory: PathBuf,
}

/// `autointervene bench`
#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub options: bench::BenchOptions,
    /// Instead of retrieval: time the intervention loop's command stream on real time (the
    /// bench rig's simulated arms on their own threads and a scripted policy of a set proposal
    /// latency): step and cycle periods (p50, p99), deadline misses.
    #[arg(long)]
    pub loop_timing: bool,
    /// Wall time of each proposal in the loop-timing benchmark.
    #[arg(long, default_value_t = 200)]
    pub policy_latency_ms: u64,
    /// Seconds the loop-timing benchmark runs.
    #[arg(long, default_value_t = 20.0)]
    pub loop_seconds: f64,
}

/// A bar named `what` (drawn on a terminal only).
fn bar(len: usize, what: &str) -> ProgressBar {
    let b = evaluation::progress::bar(len as u64, "{msg:>12} [{bar:30}] {pos}/{len} ({eta})");
    b.set_message(what.to_string());
    b
}

/// `progress(done, total)` drawn on `bar`.
fn show(bar: &ProgressBar) -> impl FnMut(usize, usize) + '_ {
    |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    }
}

pub fn memory(cmd: MemoryCmd) -> Result<()> {
    match cmd {
        MemoryCmd::Build {
            config,
            out,
            dtype,
            shard_entries,
            compact_tier: compact,
            policy,
            trajectories: inputs,
        } => {
            let progress = bar(
                0,
                if policy.is_some() {
                    "encoding"
                } else {
                    "building"
                },
            );
            evaluation::stages::build_memory(
                &evaluation::stages::MemoryBuild {
                    config,
                    package: policy,
                    inputs,
                    dtype,
                    shard_entries,
                    compact,
                    out,
                },
                &mut show(&progress),
            )?;
            progress.finish_and_clear();
            Ok(())
        }
        MemoryCmd::Append {
            memory,
            out,
            trajectories,
        } => {
            let progress = bar(0, "appending");
            evaluation::stages::append_memory(
                &memory,
                &trajectories,
                out.as_deref(),
                &mut show(&progress),
            )?;
            progress.finish_and_clear();
            Ok(())
        }
        MemoryCmd::Info { memory, json } => {
            let m = Memory::open(&memory)?;
            let s = m.summary();
            let mut stdout = std::io::stdout().lock();
            if json {
                serde_json::to_writer(&mut stdout, &s)?;
                writeln!(stdout)?;
            } else {
                write!(stdout, "{}", s.text(&memory))?;
            }
            Ok(())
        }
    }
}

impl RetrievalArgs {
    pub(crate) fn retrieval(&self) -> evaluation::stages::Retrieval {
        evaluation::stages::Retrieval {
            backend: self.backend,
            threads: self.threads,
            task: self.task.clone(),
        }
    }
}

pub fn calibrate(args: CalibrateArgs) -> Result<()> {
    let progress = bar(0, "calibrating");
    evaluation::stages::calibrate(
        &evaluation::stages::Calibration {
            config: args.config,
            memory: args.memory,
            retrieval: args.retrieval.retrieval(),
            policy: args.policy,
            inputs: args.trajectories,
            out: args.out,
        },
        &mut show(&progress),
    )?;
    progress.finish_and_clear();
    Ok(())
}

pub fn replay(args: ReplayArgs) -> Result<()> {
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    evaluation::stages::replay(
        &evaluation::stages::Replay {
            config: args.config,
            memory: args.memory,
            thresholds: args.thresholds,
            retrieval: args.retrieval.retrieval(),
            start: args.start,
            forced: args.forced,
            free: args.free,
            input: args.trajectory,
        },
        &mut |event| {
            let line = serde_json::to_string(event).expect("events serialise");
            writeln!(out, "{line}")
        },
    )?;
    out.flush().context("cannot write to stdout")?;
    Ok(())
}

pub fn bench(args: BenchArgs) -> Result<()> {
    let json = if args.loop_timing {
        let t = runtime::timing::loop_timing(
            std::time::Duration::from_millis(args.policy_latency_ms),
            args.loop_seconds,
        )?;
        println!("{}", t.table());
        serde_json::to_vec_pretty(&t)?
    } else {
        let report = bench::run(&args.options)?;
        println!("{}", report.table());
        serde_json::to_vec_pretty(&report)?
    };
    if let Some(path) = &args.options.json {
        evaluation::stages::write_atomic(path, &[json.as_slice(), b"\n"].concat())?;
    }
    Ok(())
}
