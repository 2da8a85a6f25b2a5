//! `autointervene baseline fit`: the learned parts of the baseline handoff monitors
//! (`engine::baselines`): LazyDAgger's safety classifier, RND-DAgger's predictor.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use engine::baselines::{BaselineKind, LazyDaggerSettings, RndSettings};
use evaluation::stages::{BaselineFit, BaselineSettings};

/// `baseline` subcommands.
#[derive(Debug, Subcommand)]
pub enum BaselineCmd {
    /// Fit a baseline monitor on demonstrations and write it (one safetensors file with its
    /// settings). LazyDAgger needs the policy's recorded proposals in the trajectories (its
    /// labels are the proposal's first action against the demonstrated action); RND-DAgger
    /// reads embeddings only.
    Fit(Box<FitArgs>),
}

/// Arguments of `baseline fit`.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// lazydagger or rnd.
    #[arg(long)]
    kind: BaselineKind,
    /// The engine configuration (its monitor.views and action groups are checked against the
    /// trajectories).
    #[arg(long)]
    config: PathBuf,
    /// The baseline file to write (replaced whole).
    #[arg(long)]
    out: PathBuf,
    /// Trajectory files or directories of them (safetensors), or with --policy recordings
    /// (MCAP files or directories). For LazyDAgger use demonstrations the policy was not
    /// trained on where possible (its unsafe examples).
    #[arg(required = true)]
    trajectories: Vec<PathBuf>,
    /// Re-encode recordings (demonstrations, intervention segments; successful ones) with this
    /// policy package, as `calibrate --policy` does: embeddings and, for LazyDAgger, the
    /// proposals the policy makes at every recorded step.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Seed of the initialisation and the batches.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Adam steps (default: lazydagger 2500 = the original's 5 x 500, rnd 2000).
    #[arg(long)]
    steps: Option<usize>,
    /// Batch size (drawn with replacement).
    #[arg(long, default_value_t = 100)]
    batch: usize,
    /// Learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Hidden widths, comma-separated (default: lazydagger 128,128 as the original; rnd
    /// 256,256).
    #[arg(long, value_delimiter = ',')]
    hidden: Option<Vec<usize>>,
    /// Standardise each input dimension by the training mean and standard deviation (RND
    /// also clips to [-5, 5], as RND's observation normalisation). Default: true for
    /// lazydagger, false for rnd (engine::baselines documents the measurements behind both).
    #[arg(long)]
    standardize: Option<bool>,
    /// LazyDAgger: tau_sup (safety threshold = tau_sup x sum of squared action ranges).
    #[arg(long, default_value_t = 0.008)]
    tau_sup: f64,
    /// LazyDAgger: tau_auto (cut-out below tau_auto x safety threshold).
    #[arg(long, default_value_t = 0.25)]
    tau_auto: f64,
    /// LazyDAgger: how many steps the operator's latest action may lag the evaluation.
    #[arg(long, default_value_t = 1)]
    max_action_lag: u64,
    /// RND: output width of the target and predictor.
    #[arg(long, default_value_t = 64)]
    out_dim: usize,
    /// RND: lambda = this x the mean training score (can be changed when opened).
    #[arg(long, default_value_t = 2.0)]
    lambda_multiple: f64,
    /// RND: W_rec, consecutive low scores before the policy resumes (can be changed when
    /// opened; the benchmark runs 5 and 30).
    #[arg(long, default_value_t = 5)]
    dwell: usize,
}

/// Runs a `baseline` subcommand.
pub fn run(cmd: BaselineCmd) -> Result<()> {
    match cmd {
        BaselineCmd::Fit(a) => fit(*a),
    }
}

fn fit(a: FitArgs) -> Result<()> {
    let settings = match a.kind {
        BaselineKind::LazyDagger => {
            let d = LazyDaggerSettings::default();
            BaselineSettings::LazyDagger(LazyDaggerSettings {
                tau_sup: a.tau_sup,
                tau_auto: a.tau_auto,
                hidden: a.hidden.clone().unwrap_or(d.hidden),
                steps: a.steps.unwrap_or(d.steps),
                batch: a.batch,
                lr: a.lr,
                seed: a.seed,
                standardize: a.standardize.unwrap_or(d.standardize),
                max_action_lag: a.max_action_lag,
            })
        }
        BaselineKind::Rnd => {
            let d = RndSettings::default();
            BaselineSettings::Rnd(RndSettings {
                hidden: a.hidden.clone().unwrap_or(d.hidden),
                out_dim: a.out_dim,
                steps: a.steps.unwrap_or(d.steps),
                batch: a.batch,
                lr: a.lr,
                seed: a.seed,
                standardize: a.standardize.unwrap_or(d.standardize),
                lambda_multiple: a.lambda_multiple,
                dwell: a.dwell,
            })
        }
    };
    let pb = evaluation::progress::bar(
        0,
        "{msg} [{bar:30}] {pos}/{len} steps ({per_sec}, ETA {eta})",
    );
    let kind = a.kind;
    evaluation::stages::fit_baseline(
        &BaselineFit {
            config: a.config,
            inputs: a.trajectories,
            policy: a.policy,
            settings,
            out: a.out,
        },
        &mut |step, steps, loss| {
            pb.set_length(steps as u64);
            pb.set_position(step as u64);
            pb.set_message(match kind {
                BaselineKind::LazyDagger => format!("lazydagger classifier (BCE {loss:.4})"),
                BaselineKind::Rnd => format!("rnd predictor (mean m {loss:.3e})"),
            });
        },
    )?;
    pb.finish_and_clear();
    Ok(())
}
