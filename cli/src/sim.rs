//! `autointervene sim`: the simulated bimanual PiPER rig (the `sim` crate) — renders of the
//! scene, expert demonstrations recorded by the intervention loop, and rollouts of a policy
//! package under a monitor. Wiring only: the world, the tasks and the expert are `sim`, the loop
//! and the recordings are `runtime`.

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use engine::retrieval::BackendChoice;
use evaluation::open::{open_worker, MonitorKind, WorkerSpec};
use evaluation::rollouts::{run_rollouts, Evaluation, Flow};
use evaluation::{EvalIdentity, EVAL_EPISODES};
use robot::camera::Frame;
use robot::environment::Environment as _;
use sim::{ExpertMode, PerturbationKind, PerturbationPlan, SimConfig, TaskKind};
use std::path::PathBuf;
use std::time::Duration;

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
    /// Episodes to run.
    #[arg(long, default_value_t = 25)]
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
    #[arg(long, default_value = "autointervene", value_parser = parse_monitor)]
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
    #[arg(long, default_value = "cpu", value_parser = parse_backend)]
    pub backend: BackendChoice,
    /// CPU retrieval threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub retrieval_threads: usize,
}

fn parse_backend(s: &str) -> Result<BackendChoice, String> {
    s.parse()
}

fn parse_task(s: &str) -> Result<TaskKind, String> {
    TaskKind::from_name(s).ok_or_else(|| {
        let names: Vec<&str> = TaskKind::ALL.iter().map(|t| t.name()).collect();
        format!("unknown task {s:?} (one of {})", names.join(", "))
    })
}

/// A perturbation plan, as the command line names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PerturbationArg(pub PerturbationPlan);

impl PerturbationArg {
    /// The plan's name: `none`, `random` or the perturbation's.
    pub fn name(&self) -> &'static str {
        self.0.name()
    }
}

fn parse_perturbation(s: &str) -> Result<PerturbationArg, String> {
    match s {
        "none" => return Ok(PerturbationArg(PerturbationPlan::None)),
        "random" => return Ok(PerturbationArg(PerturbationPlan::Random)),
        _ => {}
    }
    PerturbationKind::from_name(s)
        .map(|p| PerturbationArg(PerturbationPlan::Always(p)))
        .ok_or_else(|| {
            format!(
                "unknown perturbation {s:?} (none, random, box_shift, lowered_object, knock_out)"
            )
        })
}

/// The scene: task, seeds, perturbation, camera size.
#[derive(Debug, Clone, Args)]
pub struct SceneArgs {
    /// Task: potato_transfer (transfer), plant_sorting, lidded_box_packing (lidded_box).
    #[arg(long, value_parser = parse_task)]
    pub task: TaskKind,
    /// Base seed (episode e of seed s lays out and perturbs the scene from a seed derived from
    /// both).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Perturbation of every episode: none, box_shift, lowered_object, knock_out; or random
    /// (per episode, one of the task's perturbations or none, with equal probability, drawn
    /// from the episode's seed).
    #[arg(long, value_parser = parse_perturbation, default_value = "none")]
    pub perturbation: PerturbationArg,
    /// Camera image width, pixels.
    #[arg(long, default_value_t = 320)]
    pub width: usize,
    /// Camera image height, pixels.
    #[arg(long, default_value_t = 240)]
    pub height: usize,
}

impl SceneArgs {
    fn config(&self) -> SimConfig {
        let mut c = SimConfig::new(self.task);
        c.seed = self.seed;
        c.perturbation = self.perturbation.0;
        c.width = self.width;
        c.height = self.height;
        c
    }

    fn check(&self) -> Result<()> {
        if let PerturbationPlan::Always(p) = self.perturbation.0 {
            if !self.task.perturbations().contains(&p) {
                bail!("task {} has no perturbation {}", self.task.name(), p.name());
            }
        }
        Ok(())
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
    // On a terminal, a bar of the demonstrations kept so far; elsewhere the log's line per
    // episode.
    let bar = evaluation::progress::bar(0, "{prefix} [{bar:30}] {pos}/{len} (ETA {eta})");
    let task = a.scene.task.name();
    let sets = evaluation::stages::record_demonstrations(
        &evaluation::stages::Demonstrations {
            scene: a.scene.config(),
            config: a.config,
            train: a.episodes,
            first_episode: a.first_episode,
            calibration: a.calibration,
            max_attempts: a.max_attempts,
            jobs: a.jobs,
            out: a.out,
        },
        &|set, kept, wanted| {
            bar.set_prefix(format!("{task} {set}"));
            bar.set_length(wanted);
            bar.set_position(kept);
        },
    )?;
    bar.finish_and_clear();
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

fn monitor_name(m: MonitorKind) -> String {
    m.name().to_string()
}

fn parse_monitor(s: &str) -> Result<MonitorKind, String> {
    MonitorKind::from_name(s).ok_or_else(|| {
        format!("unknown monitor {s:?} (none, autointervene, lazydagger, rnd, human)")
    })
}

fn rollout(a: RolloutArgs) -> Result<()> {
    a.scene.check()?;
    run_rollouts(
        &a.scene.config(),
        &monitor_name(a.deploy.monitor),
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
    a.scene.check()?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let ev = Evaluation {
        scene: a.scene.config(),
        identity: EvalIdentity {
            task: a.scene.task.name().to_string(),
            plan: a.scene.perturbation.name().to_string(),
            monitor: monitor_name(a.deploy.monitor),
            policy: a.deploy.policy.display().to_string(),
            seed: a.scene.seed,
            first_episode: a.first_episode,
        },
        out: a.deploy.out.clone(),
        episodes: a.episodes,
        until: a.until,
        jobs: a.jobs,
    };
    let summary = evaluation::progress::evaluate_shown(&ev, &a.deploy.spec())?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

fn render(a: RenderArgs) -> Result<()> {
    a.scene.check()?;
    let names = sim::camera::CAMERA_NAMES;
    let pick = match &a.camera {
        None => None,
        Some(c) => Some(
            names
                .iter()
                .position(|n| n == c)
                .with_context(|| format!("unknown camera {c:?} (one of {})", names.join(", ")))?,
        ),
    };
    let cfg = a.scene.config();
    let (mut env, mut rig) = sim::build(&cfg).context("building the simulated rig")?;
    let setup = env.reset(a.episode).context("laying out the episode")?;
    let mut reached = 0;
    if a.step > 0 {
        let mut expert = env.expert(ExpertMode::Demo);
        let limit = Duration::from_secs_f64(a.step as f64 / 30.0);
        let r = sim::run::run_episode(&mut env, &mut rig, &mut expert, limit, false);
        reached = r.trace.len() as u64;
        if r.duration + Duration::from_millis(40) < limit {
            tracing::warn!(
                "the episode ended ({:?}) at step {reached}, before step {}",
                r.outcome,
                a.step
            );
        }
    }
    let mut frames = vec![Frame::default(); names.len()];
    let now = env.clock().now();
    env.cameras().capture(now, &mut frames)?;
    let (w, h, rgb) = match pick {
        Some(k) => {
            let f = &frames[k];
            (f.width, f.height, f.rgb.clone())
        }
        None => sim::snapshot::side_by_side(&frames)?,
    };
    let bytes = sim::snapshot::png(w, h, &rgb)?;
    evaluation::stages::write_atomic(&a.out, &bytes)?;
    tracing::info!(
        "{}: {} {w}x{h} at step {reached} of episode {} ({})",
        a.out.display(),
        pick.map_or("overhead | left_wrist | right_wrist", |k| names[k]),
        a.episode,
        setup.detail
    );
    Ok(())
}
