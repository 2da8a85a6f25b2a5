//! `autointervene policy ...`: run and benchmark policy packages (issue 4). Wiring only; the
//! heads, runtimes, file formats and timing live in `policy_adapters`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use policy_adapters::bench::{measure, BenchRow};
use policy_adapters::io::{read_observation, read_observations, write_proposal};
use policy_adapters::{Device, LoadOptions, Policy, PolicyAdapter, RuntimeKind};

/// Policy commands.
#[derive(Debug, Subcommand)]
pub enum PolicyCmd {
    /// Propose embeddings and an action chunk for one observation (or the last of a sequence).
    Propose(ProposeArgs),
    /// Time whole proposals (preprocessing, every network call, sampling): median and p99.
    Bench(BenchArgs),
}

/// Runtime overrides shared by both commands.
#[derive(Debug, Args)]
pub struct RuntimeArgs {
    /// Runtime instead of the package's `runtime.kind`: `ort` or `tch`.
    #[arg(long)]
    runtime: Option<RuntimeKind>,
    /// Device instead of `runtime.device`: `cpu`, `cuda` or `cuda:N`.
    #[arg(long)]
    device: Option<Device>,
    /// Intra-op threads instead of `runtime.threads` (0: the runtime's default).
    #[arg(long)]
    threads: Option<usize>,
    /// Noise seed instead of `sampler.seed`.
    #[arg(long)]
    seed: Option<u64>,
}

/// `policy propose`.
#[derive(Debug, Args)]
pub struct ProposeArgs {
    /// Package directory (or its policy.toml).
    #[arg(long)]
    policy: PathBuf,
    /// safetensors with `images` [C, 3, H, W] (u8, or f32 on [0, 1]) and `state` [28] f32; or a
    /// sequence, `images` [T, C, 3, H, W] and `state` [T, 28], proposed on in order (a package
    /// with `n_obs_steps > 1` sees the history) of which the last proposal is written.
    #[arg(long)]
    observation: PathBuf,
    /// safetensors to write: `embeddings` [C, D] and `actions` [H, A].
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    runtime: RuntimeArgs,
}

/// `policy bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Package directory (or its policy.toml).
    #[arg(long)]
    policy: PathBuf,
    /// Observation to propose on; default: synthetic images at the network's input size and
    /// the state at its normalisation centre.
    #[arg(long)]
    observation: Option<PathBuf>,
    /// Timed proposals.
    #[arg(long, default_value_t = 100)]
    iterations: usize,
    /// Untimed proposals first.
    #[arg(long, default_value_t = 5)]
    warmup: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    runtime: RuntimeArgs,
}

impl RuntimeArgs {
    pub(crate) fn options(&self) -> LoadOptions {
        LoadOptions {
            runtime: self.runtime,
            device: self.device,
            threads: self.threads,
            seed: self.seed,
            spin: false,
        }
    }
}

/// Runs a policy command.
pub fn run(cmd: PolicyCmd) -> anyhow::Result<()> {
    match cmd {
        PolicyCmd::Propose(args) => propose(args),
        PolicyCmd::Bench(args) => bench(args),
    }
}

fn load(path: &std::path::Path, args: &RuntimeArgs) -> anyhow::Result<Policy> {
    Policy::load(path, &args.options())
        .with_context(|| format!("loading policy package {}", path.display()))
}

fn propose(args: ProposeArgs) -> anyhow::Result<()> {
    let mut policy = load(&args.policy, &args.runtime)?;
    let observations = read_observations(&args.observation)?;
    let head = policy.describe();
    let runtime = policy.runtime().kind;
    // Errors about an observation name its file (and which one of a sequence).
    let n = observations.len();
    let proposal = policy.propose_sequence(&observations).map_err(|(k, e)| {
        let which = match n {
            1 => String::new(),
            _ => format!(": observation {} of {n}", k + 1),
        };
        anyhow::Error::new(*e).context(format!("{}{which}", args.observation.display()))
    })?;
    write_proposal(&args.out, proposal)?;
    tracing::info!(
        head = %head,
        runtime = %runtime,
        views = proposal.views(),
        embedding_dim = proposal.embedding_dim(),
        horizon = proposal.horizon(),
        action_dim = proposal.action_dim(),
        "wrote {}",
        args.out.display()
    );
    Ok(())
}

fn bench(args: BenchArgs) -> anyhow::Result<()> {
    let mut policy = load(&args.policy, &args.runtime)?;
    let obs = match &args.observation {
        Some(path) => read_observation(path)?,
        None => policy.synthetic_observation(),
    };
    let stats = measure(&mut policy, &obs.view(), args.warmup, args.iterations).with_context(
        || match &args.observation {
            Some(p) => p.display().to_string(),
            None => "the package's synthetic observation".to_string(),
        },
    )?;
    let row = BenchRow::new(
        &args.policy,
        &policy,
        [obs.cameras, obs.height, obs.width],
        &stats,
    );
    if args.json {
        println!("{}", serde_json::to_string(&row)?);
    } else {
        println!("{}", row.table());
    }
    Ok(())
}
