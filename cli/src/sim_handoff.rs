//! `autointervene sim handoff`: the paper's controlled handoff protocol on the simulated rig
//! ([`evaluation::handoff`] runs it).

use anyhow::Result;
use clap::Args;
use sim::{PerturbationKind, TaskKind};
use std::path::PathBuf;

/// `sim handoff`
#[derive(Debug, Args)]
pub struct HandoffArgs {
    /// Task.
    #[arg(long, default_value = "lidded_box_packing")]
    pub task: TaskKind,
    /// The perturbation of the perturbed rollouts.
    #[arg(long, default_value = "box_shift")]
    pub perturbation: PerturbationKind,
    /// Rollouts per method and condition.
    #[arg(long, default_value_t = 10)]
    pub rollouts: u64,
    /// Base seed (the same episodes for every method).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// First episode index.
    #[arg(long, default_value_t = 400_000)]
    pub first_episode: u64,
    /// Camera width.
    #[arg(long, default_value_t = 320)]
    pub width: usize,
    /// Camera height.
    #[arg(long, default_value_t = 240)]
    pub height: usize,
    /// The policy package.
    #[arg(long, value_name = "PKG")]
    pub policy: PathBuf,
    /// Its memory.
    #[arg(long, value_name = "MEM")]
    pub memory: PathBuf,
    /// Its thresholds.
    #[arg(long, value_name = "THRESH.json")]
    pub thresholds: PathBuf,
    /// Deployment config (engine tables and [runtime]); the protocol sets time_limit_s = 60
    /// and max_handoff_cycles = 5 unless the file sets them, and capture = "on_demand" (the
    /// metrics read the authority and the world events only) unless it sets capture.
    #[arg(long, value_name = "CFG")]
    pub config: PathBuf,
    /// A fitted LazyDAgger (`baseline fit --kind lazydagger`); without it LazyDAgger is left
    /// out.
    #[arg(long, value_name = "FILE")]
    pub lazydagger: Option<PathBuf>,
    /// A fitted RND-DAgger (`baseline fit --kind rnd`), run with W_rec = 5 and 30; without it
    /// RND-DAgger is left out.
    #[arg(long, value_name = "FILE")]
    pub rnd: Option<PathBuf>,
    /// Leave out the "Human" observer.
    #[arg(long)]
    pub no_human: bool,
    /// Also AutoIntervene with and without window updates under the lowered object.
    #[arg(long)]
    pub window_ablation: bool,
    /// The output folder (resumable).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Rollouts run at once (`sim eval --jobs`; default: one per core); results do not
    /// depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
}

/// Runs `sim handoff`.
pub fn run(a: HandoffArgs) -> Result<()> {
    let rows = evaluation::handoff::run(&evaluation::handoff::HandoffOptions {
        task: a.task,
        perturbation: a.perturbation,
        rollouts: a.rollouts,
        seed: a.seed,
        first_episode: a.first_episode,
        width: a.width,
        height: a.height,
        policy: a.policy,
        memory: a.memory,
        thresholds: a.thresholds,
        config: a.config,
        lazydagger: a.lazydagger,
        rnd: a.rnd,
        no_human: a.no_human,
        window_ablation: a.window_ablation,
        out: a.out,
        jobs: a.jobs,
        command: evaluation::progress::command_line(),
    })?;
    println!(
        "{}\n{}",
        evaluation::handoff::markdown(&rows),
        evaluation::handoff::success_markdown(&rows)
    );
    Ok(())
}
