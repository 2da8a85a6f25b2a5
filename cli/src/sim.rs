//! `autointervene sim`: the simulated bimanual PiPER rig (the `sim` crate) — renders of the
//! scene, expert demonstrations recorded by the intervention loop, and rollouts of a policy
//! package under a monitor. Wiring only: the world, the tasks and the expert are `sim`, the loop
//! and the recordings are `runtime`.

use anyhow::Result;
use clap::{Args, Subcommand};
use engine::retrieval::BackendChoice;
use evaluation::open::{open_worker, MonitorKind, WorkerSpec};
use evaluation::rollouts::{run_rollouts, Evaluation, Flow};
use evaluation::EVAL_EPISODES;
use sim::{PerturbationPlan, SimConfig, TaskKind};
use std::path::PathBuf;

/// `autointervene sim ...`
#[derive(Debug, Subcommand)]
pub enum SimCmd {
    /// Render the three cameras (or one) of a simulated episode at a step, to PNG. The scripted
    /// expert runs the episode up to the step.
    Render(RenderArgs),
    /// Record expert demonstrations with the intervention loop (operator authority throughout,
    /// the scripted expert in Demo mode, no policy): one MCAP recording per successful episode
    /// in DIR/train and DIR/calibration; unsuccessful episodes are deleted and replaced.
    Demos(DemosArgs),
    /// One episode of a policy package on the simulated rig under a monitor, recorded to MCAP:
    /// the AutoIntervene monitor (the scripted expert, in Operator mode, takes the leaders
    /// whenever the monitor or a fault gives it authority) or the "Human" baseline (monitor
    /// switching off; the expert as an observer takes over a reaction delay after a failure
    /// becomes visible and hands back a delay after the state is recovered).
    Rollout(Box<RolloutArgs>),
    /// Many episodes of a policy package on the simulated rig (episodes FIRST..FIRST+N of the
    /// seed, the same layouts for every policy and monitor), one MCAP recording each; prints
    /// and writes the success rate with its 95% Wilson interval and the operator-control time.
    /// Resumable: episodes already in DIR/episodes.jsonl are not run again.
    Eval(Box<EvalArgs>),
    /// The whole method on the simulated rig: demonstrations, the initial policy, memory and
    /// calibration, deployment under perturbations with AutoIntervene (and the "Human"
    /// observer), the retained intervention segments, adaptation rounds (lambda_mix = 2/3, the
    /// memory rebuilt with each round's encoder, recalibration), "Additional Full Data", and
    /// unassisted success per round with 95% Wilson intervals. Resumable from its folder.
    Demo(Box<crate::sim_demo::DemoArgs>),
    /// The paper's controlled handoff benchmark: every monitor (AutoIntervene, its ablations,
    /// LazyDAgger, RND-DAgger with W_rec 5 and 30, the Human observer) on the same perturbed
    /// and nominal episodes; cut-in and cut-out recall and precision and the false-trigger rate
    /// from the simulator's ground truth (handoff.json, handoff.md, report.html).
    Handoff(Box<crate::sim_handoff::HandoffArgs>),
}

/// `sim rollout`
#[derive(Debug, Args)]
pub struct RolloutArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Episode index (with the seed, it picks the layout and the perturbation's draw).
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    #[command(flatten)]
    pub deploy: PolicyArgs,
}

/// `sim eval`
#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Episodes to run (at least 1).
    #[arg(long, default_value_t = 25, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// First episode index (the default keeps clear of the demonstrations' layouts: training
    /// 0.., calibration 100000..).
    #[arg(long, default_value_t = EVAL_EPISODES)]
    pub first_episode: u64,
    /// Stop once this many episodes have succeeded with time under operator authority
    /// (collecting a round's intervention data: the paper keeps five successful rollouts per
    /// round; whoever switched, the monitor or the Human observer); `--episodes` is then the
    /// most to run.
    #[arg(long, value_name = "K")]
    pub until: Option<u64>,
    /// Episodes run at once, each worker with its own simulator, policy and monitor (the
    /// cores shared out between their inference and retrieval threads). Every episode's result
    /// is the same as in a run of one at a time (the policy's noise is seeded per episode);
    /// with `--until`, episodes past the K-th success in episode order that a worker had
    /// started are dropped, so the result is that of a run of one at a time too.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    #[command(flatten)]
    pub deploy: PolicyArgs,
}

/// The policy, its memory and monitor, and who switches: what a rollout deploys.
#[derive(Debug, Args)]
pub struct PolicyArgs {
    /// The policy package (policy.toml and its networks); its cameras are the sim's three, in
    /// the order overhead, left_wrist, right_wrist.
    #[arg(long, value_name = "PKG")]
    pub policy: PathBuf,
    /// The visual-action memory built with this policy's encoder.
    #[arg(long, value_name = "MEM")]
    pub memory: PathBuf,
    /// Thresholds JSON from `calibrate`.
    #[arg(long, value_name = "THRESH.json")]
    pub thresholds: PathBuf,
    /// Deployment config: the engine's tables and [runtime].
    #[arg(long, value_name = "CFG")]
    pub config: PathBuf,
    /// Directory for the recordings (`rollout-EPISODE.mcap`).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Who decides the handoffs: `none` (the policy alone, for unassisted success: the
    /// monitor only scores and nobody takes over; a fault holds the arms until the time
    /// limit), `autointervene` (support and risk against the calibrated thresholds; see
    /// --ablation), `lazydagger` (a fitted `baseline fit --kind lazydagger` file in
    /// --baseline), `rnd` (RND-DAgger: a fitted `baseline fit --kind rnd` file in --baseline;
    /// --dwell sets W_rec) or `human` (the paper's "Human" baseline: the monitor only scores;
    /// the observing expert switches).
    #[arg(long, default_value = "autointervene")]
    pub monitor: MonitorKind,
    /// AutoIntervene without one of its parts: full, no_visual_support, no_action_risk,
    /// no_window_updates (the paper's ablations).
    #[arg(long, default_value = "full")]
    pub ablation: String,
    /// LazyDAgger / RND-DAgger: the fitted baseline file (`autointervene baseline fit`).
    #[arg(long, value_name = "FILE")]
    pub baseline: Option<PathBuf>,
    /// RND-DAgger: W_rec, consecutive low-novelty evaluations before the hand-back (default:
    /// the file's).
    #[arg(long)]
    pub dwell: Option<usize>,
    /// Human baseline: seconds from a failure becoming visible to the take-over.
    #[arg(long, default_value_t = evaluation::open::HUMAN_REACTION_S)]
    pub reaction_s: f64,
    /// Human baseline: seconds from the recovery (and the end of the expert's current skill)
    /// to the hand-back.
    #[arg(long, default_value_t = evaluation::open::HUMAN_HANDBACK_S)]
    pub handback_s: f64,
    /// Retrieval backend: `auto`, `gpu` or `cpu`.
    #[arg(long, default_value = "cpu")]
    pub backend: BackendChoice,
    /// CPU retrieval threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub retrieval_threads: usize,
}

/// The scene: task, seeds, perturbation, camera size.
#[derive(Debug, Clone, Args)]
pub struct SceneArgs {
    /// Task: potato_transfer (transfer), plant_sorting, lidded_box_packing (lidded_box).
    #[arg(long)]
    pub task: TaskKind,
    /// Base seed (episode e of seed s lays out and perturbs the scene from a seed derived from
    /// both).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Perturbation of every episode: none, box_shift, lowered_object, knock_out; or random
    /// (per episode, one of the task's perturbations or none, with equal probability, drawn
    /// from the episode's seed).
    #[arg(long, default_value = "none")]
    pub perturbation: PerturbationPlan,
    /// Camera image width, pixels.
    #[arg(long, default_value_t = 320)]
    pub width: usize,
    /// Camera image height, pixels.
    #[arg(long, default_value_t = 240)]
    pub height: usize,
}

impl SceneArgs {
    fn config(&self) -> Result<SimConfig> {
        let mut c = SimConfig::new(self.task);
        c.seed = self.seed;
        c.perturbation = self.perturbation;
        c.width = self.width;
        c.height = self.height;
        c.check().map_err(anyhow::Error::msg)?;
        Ok(c)
    }
}

/// `sim render`
#[derive(Debug, Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Episode index (with the seed, it picks the layout).
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// The 30 Hz step to render (0: the start of the episode).
    #[arg(long, default_value_t = 0)]
    pub step: u64,
    /// One camera (overhead, left_wrist, right_wrist) instead of all three side by side.
    #[arg(long)]
    pub camera: Option<String>,
    /// The PNG file to write.
    #[arg(long, value_name = "PNG")]
    pub out: PathBuf,
}

/// `sim demos`
#[derive(Debug, Args)]
pub struct DemosArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Successful training demonstrations to keep (DIR/train, episodes FIRST, FIRST+1, ...).
    #[arg(long, default_value_t = 30)]
    pub episodes: u64,
    /// First episode index of the training set (another value gives other layouts, e.g. for
    /// additional demonstrations beside an earlier set).
    #[arg(long, default_value_t = 0)]
    pub first_episode: u64,
    /// Successful calibration demonstrations to keep (DIR/calibration, episodes
    /// 100000, 100001, ...: other layouts than the training ones).
    #[arg(long, default_value_t = 6)]
    pub calibration: u64,
    /// Deployment config ([runtime] rates and time limit; `runtime.start` is forced to
    /// `operator`). Default: the paper's values, with the task's time limit (60 s Transfer,
    /// 90 s Plant Sorting and Lidded Box Packing).
    #[arg(long, value_name = "CFG")]
    pub config: Option<PathBuf>,
    /// Give up after this many episodes per set without enough successes (default: three
    /// times the number wanted).
    #[arg(long)]
    pub max_attempts: Option<u64>,
    /// Episodes recorded at once (each worker its own simulator; the kept set is the same as
    /// with one).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// The output directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

/// Runs `sim ...`.
pub fn run(cmd: SimCmd) -> Result<()> {
    match cmd {
        SimCmd::Render(a) => render(a),
        SimCmd::Demos(a) => demos(a),
        SimCmd::Rollout(a) => rollout(*a),
        SimCmd::Eval(a) => eval(*a),
        SimCmd::Demo(a) => crate::sim_demo::run(*a),
        SimCmd::Handoff(a) => crate::sim_handoff::run(*a),
    }
}

fn demos(a: DemosArgs) -> Result<()> {
    let sets =
        evaluation::progress::record_demonstrations_shown(&evaluation::stages::Demonstrations {
            scene: a.scene.config()?,
            config: a.config,
            train: a.episodes,
            first_episode: a.first_episode,
            calibration: a.calibration,
            max_attempts: a.max_attempts,
            jobs: a.jobs,
            out: a.out,
        })?;
    for s in sets {
        println!(
            "{}: {} demonstrations ({} episodes)",
            s.dir.display(),
            s.kept,
            s.tried
        );
    }
    Ok(())
}

impl PolicyArgs {
    /// What a worker of this rollout or evaluation deploys.
    fn spec(&self) -> WorkerSpec {
        WorkerSpec {
            policy: self.policy.clone(),
            memory: self.memory.clone(),
            thresholds: self.thresholds.clone(),
            config: self.config.clone(),
            monitor: self.monitor,
            ablation: self.ablation.clone(),
            baseline: self.baseline.clone(),
            dwell: self.dwell,
            reaction_s: self.reaction_s,
            handback_s: self.handback_s,
            backend: self.backend,
            retrieval_threads: self.retrieval_threads,
        }
    }
}

fn rollout(a: RolloutArgs) -> Result<()> {
    run_rollouts(
        &a.scene.config()?,
        a.deploy.monitor.name(),
        open_worker(&a.deploy.spec(), None)?,
        &a.deploy.out,
        [a.episode],
        |r| {
            println!("{}", serde_json::to_string(r)?);
            Ok(Flow::Continue)
        },
    )
}

fn eval(a: EvalArgs) -> Result<()> {
    let ev = Evaluation {
        until: a.until,
        jobs: a.jobs,
        ..Evaluation::new(
            a.scene.config()?,
            a.deploy.monitor.name(),
            &a.deploy.policy,
            a.first_episode,
            a.episodes,
            a.deploy.out.clone(),
        )
    };
    let summary = evaluation::progress::evaluate_shown(&ev, &a.deploy.spec())?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

fn render(a: RenderArgs) -> Result<()> {
    let r =
        sim::snapshot::render_episode(&a.scene.config()?, a.episode, a.step, a.camera.as_deref())?;
    evaluation::stages::write_atomic(&a.out, &r.png)?;
    tracing::info!(
        "{}: {} {}x{} at step {} of episode {} ({})",
        a.out.display(),
        r.shows,
        r.width,
        r.height,
        r.step,
        a.episode,
        r.detail
    );
    Ok(())
}
