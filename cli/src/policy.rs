//! `autointervene policy ...`: run and benchmark policy packages (issue 4). Wiring only; the
//! heads, runtimes, file formats and timing live in `policy_adapters`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use policy_adapters::bench::measure;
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
    #[arg(long, value_parser = parse_runtime)]
    runtime: Option<RuntimeKind>,
    /// Device instead of `runtime.device`: `cpu`, `cuda` or `cuda:N`.
    #[arg(long, value_parser = parse_device)]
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

pub(crate) fn parse_runtime(s: &str) -> Result<RuntimeKind, String> {
    RuntimeKind::parse(s).ok_or_else(|| format!("`{s}` is not `ort` or `tch`"))
}

pub(crate) fn parse_device(s: &str) -> Result<Device, String> {
    Device::parse(s).ok_or_else(|| format!("`{s}` is not `cpu`, `cuda` or `cuda:N`"))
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
    let (last, history) = observations.split_last().expect("at least one observation");
    let n = observations.len();
    // Errors about an observation name its file (and which one of a sequence).
    let which = |k: usize| {
        if n == 1 {
            args.observation.display().to_string()
        } else {
            format!(
                "{}: observation {} of {n}",
                args.observation.display(),
                k + 1
            )
        }
    };
    for (k, obs) in history.iter().enumerate() {
        policy.propose(&obs.view()).with_context(|| which(k))?;
    }
    let proposal = policy.propose(&last.view()).with_context(|| which(n - 1))?;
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
    let rt = policy.runtime();
    if args.json {
        let row = serde_json::json!({
            "package": args.policy,
            "head": policy.describe(),
            "runtime": rt.kind.name(),
            "device": rt.device.to_string(),
            "threads": rt.threads,
            "image": [obs.cameras, obs.height, obs.width],
            "iterations": stats.iterations,
            "median_ms": stats.median_ms,
            "p99_ms": stats.p99_ms,
            "mean_ms": stats.mean_ms,
            "min_ms": stats.min_ms,
            "max_ms": stats.max_ms,
        });
        println!("{row}");
    } else {
        println!(
            "| head | runtime | device | images | iterations | median ms | p99 ms | mean ms | min ms | max ms |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|");
        println!(
            "| {} | {} | {} | {}x3x{}x{} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            policy.describe(),
            rt.kind,
            rt.device,
            obs.cameras,
            obs.height,
            obs.width,
            stats.iterations,
            stats.median_ms,
            stats.p99_ms,
            stats.mean_ms,
            stats.min_ms,
            stats.max_ms
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Top {
        #[command(subcommand)]
        cmd: PolicyCmd,
    }

    #[test]
    fn parses_both_commands_and_rejects_bad_runtime_or_device() {
        let t = Top::try_parse_from([
            "policy",
            "propose",
            "--policy",
            "pkg",
            "--observation",
            "obs.safetensors",
            "--out",
            "out.safetensors",
            "--runtime",
            "tch",
            "--device",
            "cuda:1",
            "--seed",
            "3",
        ])
        .unwrap();
        match t.cmd {
            PolicyCmd::Propose(a) => {
                let o = a.runtime.options();
                assert_eq!(o.runtime, Some(RuntimeKind::Tch));
                assert_eq!(o.device, Some(Device::Cuda(1)));
                assert_eq!(o.seed, Some(3));
            }
            other => panic!("{other:?}"),
        }
        let t = Top::try_parse_from(["policy", "bench", "--policy", "pkg", "--iterations", "7"])
            .unwrap();
        assert!(matches!(
            t.cmd,
            PolicyCmd::Bench(BenchArgs {
                iterations: 7,
                warmup: 5,
                ..
            })
        ));
        assert!(
            Top::try_parse_from(["policy", "bench", "--policy", "p", "--runtime", "onnx"]).is_err()
        );
        assert!(
            Top::try_parse_from(["policy", "bench", "--policy", "p", "--device", "gpu"]).is_err()
        );
    }
}
