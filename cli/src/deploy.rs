//! `autointervene deploy`: the intervention loop on a rig (wiring only; the deployment is
//! `evaluation::deploy`, the loop `runtime::episode`).

use crate::engine_cmds::RetrievalArgs;
use anyhow::{Context as _, Result};
use clap::{Args, ValueEnum};
use evaluation::deploy::{deploy, Deployment, RigChoice};
use std::path::PathBuf;

/// Which rig to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RigKind {
    /// Two AgileX PiPER leader-follower pairs on two SocketCAN interfaces, V4L2 cameras.
    Piper,
    /// The bench rig: simulated PiPER firmware arms on the in-process bus and rendered test
    /// cameras (a dry run of the whole loop without hardware).
    Bench,
}

/// `autointervene deploy`
#[derive(Debug, Args)]
pub struct DeployArgs {
    /// Deployment config: the engine's tables ([monitor], [schedule], [calibration]) and a
    /// [runtime] table (rates, chunk handling, time limit, episodes; see ARCHITECTURE.md).
    #[arg(long, value_name = "CFG")]
    pub config: PathBuf,
    /// The policy package (policy.toml and its networks).
    #[arg(long, value_name = "PKG")]
    pub policy: PathBuf,
    /// The visual-action memory built with this policy's encoder.
    #[arg(long, value_name = "MEM")]
    pub memory: PathBuf,
    /// Thresholds JSON from `calibrate`.
    #[arg(long, value_name = "THRESH.json")]
    pub thresholds: PathBuf,
    /// Directory for the recordings (one MCAP file per episode).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Prefix of the recordings' file names.
    #[arg(long, default_value = "episode")]
    pub prefix: String,
    /// Which rig.
    #[arg(long, value_enum, default_value = "piper")]
    pub rig: RigKind,
    /// SocketCAN interface of the left side's bus (piper rig).
    #[arg(long, default_value = "can_left")]
    pub left_can: String,
    /// SocketCAN interface of the right side's bus (piper rig).
    #[arg(long, default_value = "can_right")]
    pub right_can: String,
    /// Camera list (TOML: `[[camera]]` tables with name, device, width, height, fps and
    /// format; in the policy package's camera order) for the piper rig.
    #[arg(long, value_name = "CAMERAS.toml")]
    pub cameras: Option<PathBuf>,
    /// Task label of the episodes (restricts nothing; recorded).
    #[arg(long, default_value = "task")]
    pub task_label: String,
    /// Episodes to run instead of `runtime.episodes`.
    #[arg(long)]
    pub episodes: Option<u64>,
    #[command(flatten)]
    pub retrieval: RetrievalArgs,
    #[command(flatten)]
    pub policy_runtime: DeployRuntimeArgs,
}

/// The policy runtime overrides of `policy propose|bench`, with the intra-op threads named
/// `--policy-threads`: `--threads` is the retrieval's here (clap refuses two arguments of one
/// name, which a debug build checks at start).
#[derive(Debug, clap::Args)]
pub struct DeployRuntimeArgs {
    /// Runtime instead of the package's `runtime.kind`: `ort` or `tch`.
    #[arg(long)]
    runtime: Option<policy_adapters::RuntimeKind>,
    /// Device instead of `runtime.device`: `cpu`, `cuda` or `cuda:N`.
    #[arg(long)]
    device: Option<policy_adapters::Device>,
    /// The policy runtime's intra-op threads instead of `runtime.threads` (0: its default).
    #[arg(long)]
    policy_threads: Option<usize>,
    /// Noise seed instead of `sampler.seed`.
    #[arg(long)]
    seed: Option<u64>,
}

impl DeployRuntimeArgs {
    fn options(&self) -> policy_adapters::LoadOptions {
        policy_adapters::LoadOptions {
            runtime: self.runtime,
            device: self.device,
            threads: self.policy_threads,
            seed: self.seed,
            spin: false,
        }
    }
}

/// Runs `deploy`.
pub fn run(args: DeployArgs) -> Result<()> {
    let rig = match args.rig {
        RigKind::Bench => RigChoice::Bench,
        RigKind::Piper => RigChoice::Piper {
            left_can: args.left_can,
            right_can: args.right_can,
            cameras: args
                .cameras
                .context("--cameras is required with --rig piper")?,
        },
    };
    deploy(&Deployment {
        config: args.config,
        policy: args.policy,
        load: args.policy_runtime.options(),
        memory: args.memory,
        thresholds: args.thresholds,
        retrieval: args.retrieval.retrieval(),
        out: args.out,
        prefix: args.prefix,
        rig,
        task_label: args.task_label,
        episodes: args.episodes,
    })
}
