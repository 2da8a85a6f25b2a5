//! `autointervene baseline fit`: the learned parts of the baseline handoff monitors
//! (`engine::baselines`): LazyDAgger's safety classifier, RND-DAgger's predictor.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use engine::baselines::{
    Baseline, BaselineKind, LazyDaggerFit, LazyDaggerSettings, RndFit, RndSettings,
};
use engine::trajectory::{expand_paths, Role, Trajectory};
use engine::Config;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use runtime::recording::encode::Keep;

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
    #[arg(long, value_parser = parse_kind)]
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

fn parse_kind(s: &str) -> Result<BaselineKind, String> {
    s.parse()
}

/// Runs a `baseline` subcommand.
pub fn run(cmd: BaselineCmd) -> Result<()> {
    match cmd {
        BaselineCmd::Fit(a) => fit(*a),
    }
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    if std::io::stderr().is_terminal() {
        pb.set_style(
            ProgressStyle::with_template(
                "{msg} [{bar:30}] {pos}/{len} steps ({per_sec}, ETA {eta})",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        pb.set_message(what.to_string());
    } else {
        pb.set_draw_target(ProgressDrawTarget::hidden());
    }
    pb
}

fn fit(a: FitArgs) -> Result<()> {
    let config = Config::load(&a.config)?;
    let role = match a.kind {
        // Only the first proposed action is compared.
        BaselineKind::LazyDagger => Role::Query { chunk_steps: 1 },
        BaselineKind::Rnd => Role::Memory,
    };
    let loaded = match &a.policy {
        Some(package) => {
            let keep = match a.kind {
                BaselineKind::LazyDagger => Keep::Proposals,
                BaselineKind::Rnd => Keep::Memory,
            };
            let progress = bar(0, "encoding");
            let t = evaluation::stages::encode_recordings(
                package,
                &a.trajectories,
                keep,
                &mut |done, total| {
                    progress.set_length(total as u64);
                    progress.set_position(done as u64);
                },
            )?;
            progress.finish_and_clear();
            t
        }
        None => {
            let paths = expand_paths(&a.trajectories)?;
            let mut out = Vec::with_capacity(paths.len());
            for p in &paths {
                out.push(Trajectory::load(p, role)?);
            }
            out
        }
    };
    let mut trajectories = Vec::with_capacity(loaded.len());
    for t in loaded {
        let p = &t.path;
        if t.views != config.monitor.views {
            bail!(
                "{}: C = {} views but {} sets monitor.views = {}",
                p.display(),
                t.views,
                a.config.display(),
                config.monitor.views
            );
        }
        if a.kind == BaselineKind::LazyDagger {
            config.check_action_dim(t.action_dim, &a.config.display().to_string())?;
        }
        trajectories.push(t);
    }
    let origin = || format!("fitting {} on {} trajectories", a.kind, trajectories.len());
    let baseline = match a.kind {
        BaselineKind::LazyDagger => {
            let s = LazyDaggerSettings {
                tau_sup: a.tau_sup,
                tau_auto: a.tau_auto,
                hidden: a
                    .hidden
                    .clone()
                    .unwrap_or_else(|| LazyDaggerSettings::default().hidden),
                steps: a.steps.unwrap_or(LazyDaggerSettings::default().steps),
                batch: a.batch,
                lr: a.lr,
                seed: a.seed,
                standardize: a
                    .standardize
                    .unwrap_or(LazyDaggerSettings::default().standardize),
                max_action_lag: a.max_action_lag,
            };
            let pb = bar(s.steps as u64, "lazydagger classifier");
            let f = LazyDaggerFit::fit_with_progress(&trajectories, &s, &mut |step, loss| {
                if step % 25 == 0 {
                    pb.set_position(step as u64);
                    pb.set_message(format!("lazydagger classifier (BCE {loss:.4})"));
                }
            })
            .with_context(origin)?;
            pb.finish_and_clear();
            tracing::info!(
                "lazydagger: {} steps, safety threshold {:.6} (tau_sup {} x sum of squared ranges), {:.1}% unsafe, training accuracy {:.1}%",
                f.samples,
                f.safety_threshold,
                s.tau_sup,
                100.0 * f.unsafe_fraction,
                100.0 * f.train_accuracy
            );
            if f.unsafe_fraction == 0.0 || f.unsafe_fraction == 1.0 {
                tracing::warn!(
                    "every training step has the same label: the classifier cannot separate anything (use demonstrations the policy was not trained on, or another tau_sup)"
                );
            }
            Baseline::LazyDagger(f)
        }
        BaselineKind::Rnd => {
            let s = RndSettings {
                hidden: a
                    .hidden
                    .clone()
                    .unwrap_or_else(|| RndSettings::default().hidden),
                out_dim: a.out_dim,
                steps: a.steps.unwrap_or(RndSettings::default().steps),
                batch: a.batch,
                lr: a.lr,
                seed: a.seed,
                standardize: a.standardize.unwrap_or(RndSettings::default().standardize),
                lambda_multiple: a.lambda_multiple,
                dwell: a.dwell,
            };
            let pb = bar(s.steps as u64, "rnd predictor");
            let f = RndFit::fit_with_progress(&trajectories, &s, &mut |step, loss| {
                if step % 25 == 0 {
                    pb.set_position(step as u64);
                    pb.set_message(format!("rnd predictor (mean m {loss:.3e})"));
                }
            })
            .with_context(origin)?;
            pb.finish_and_clear();
            tracing::info!(
                "rnd: {} steps, mean training score {:.6e}, lambda {:.6e} ({} x), W_rec {}",
                f.samples,
                f.mean_score,
                f.lambda(),
                s.lambda_multiple,
                s.dwell
            );
            Baseline::Rnd(f)
        }
    };
    baseline.save(&a.out)?;
    tracing::info!("wrote {}", a.out.display());
    Ok(())
}
