//! `autointervene sim`: the simulated bimanual PiPER rig (the `sim` crate) — renders of the
//! scene, expert demonstrations recorded by the intervention loop, and rollouts of a policy
//! package under a monitor. Wiring only: the world, the tasks and the expert are `sim`, the loop
//! and the recordings are `runtime`.

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand, ValueEnum};
use engine::retrieval::BackendChoice;
use evaluation::{
    read_results, summarize, until_prefix, write_results, EvalIdentity, RolloutResult,
    CALIBRATION_EPISODES, DEMO_PREFIX, EVAL_EPISODES, ROLLOUT_PREFIX,
};
use policy_adapters::LoadOptions;
use robot::camera::Frame;
use robot::environment::Environment as _;
use robot::operator::Outcome;
use runtime::config::{DeployConfig, Start};
use runtime::episode::Deployed;
use runtime::episode::{Loop, Parts};
use runtime::recording::{McapSink, WriterOptions};
use sim::HumanDelays;
use sim::{ExpertMode, PerturbationKind, PerturbationPlan, SimConfig, TaskKind};
use std::io::Write as _;
use std::path::{Path, PathBuf};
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

/// Who decides the handoffs in a rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MonitorKind {
    /// The policy alone (unassisted success): the monitor only scores and nobody takes over;
    /// a fault holds the arms until the time limit.
    None,
    /// The AutoIntervene monitor (support and risk against the calibrated thresholds; see
    /// --ablation).
    Autointervene,
    /// LazyDAgger (a fitted `baseline fit --kind lazydagger` file in --baseline).
    Lazydagger,
    /// RND-DAgger (a fitted `baseline fit --kind rnd` file in --baseline; --dwell sets W_rec).
    Rnd,
    /// The paper's "Human" baseline: the monitor only scores; the observing expert switches.
    Human,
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
    /// Who decides the handoffs.
    #[arg(long, value_enum, default_value = "autointervene")]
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
    #[arg(long, default_value_t = 0.8)]
    pub reaction_s: f64,
    /// Human baseline: seconds from the recovery (and the end of the expert's current skill)
    /// to the hand-back.
    #[arg(long, default_value_t = 1.5)]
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
        match self.0 {
            PerturbationPlan::None => "none",
            PerturbationPlan::Random => "random",
            PerturbationPlan::Always(p) => p.name(),
        }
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

fn deploy_config(path: Option<&Path>) -> Result<DeployConfig> {
    Ok(match path {
        Some(p) => DeployConfig::load(p)?,
        None => DeployConfig::parse("", "defaults")?,
    })
}

fn demos(a: DemosArgs) -> Result<()> {
    a.scene.check()?;
    let mut cfg = deploy_config(a.config.as_deref())?;
    cfg.runtime.start = Start::Operator;
    if a.config.is_none() {
        cfg.runtime.time_limit_s = a.scene.task.time_limit_s();
    }
    let jobs = a.jobs.max(1);
    for (set, wanted, first) in [
        ("train", a.episodes, a.first_episode),
        ("calibration", a.calibration, CALIBRATION_EPISODES),
    ] {
        if wanted == 0 {
            continue;
        }
        let dir = a.out.join(set);
        let attempts = a.max_attempts.unwrap_or(3 * wanted);
        let (kept, tried) = record_demos(&a.scene, &cfg, &dir, set, wanted, first, attempts, jobs)?;
        if kept < wanted {
            bail!("{set}: only {kept} of {wanted} demonstrations succeeded in {tried} episodes");
        }
        println!(
            "{}: {kept} demonstrations ({tried} episodes)",
            dir.display()
        );
    }
    Ok(())
}

/// Records the demonstrations of one set into `dir` on `jobs` workers: episodes `first`,
/// `first + 1`, ... (at most `attempts` of them) until `wanted` have succeeded. The kept set is
/// the first `wanted` successes in episode order, the one a single worker keeps: workers take
/// the next episode nobody has started while fewer than `wanted` have succeeded, and successes
/// past the `wanted`-th (finished by a worker that had started before the count was reached)
/// are deleted with the failures. Returns (kept, episodes counted in that order).
#[allow(clippy::too_many_arguments)]
fn record_demos(
    scene: &SceneArgs,
    cfg: &DeployConfig,
    dir: &Path,
    set: &str,
    wanted: u64,
    first: u64,
    attempts: u64,
    jobs: usize,
) -> Result<(u64, u64)> {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::sync::Mutex;
    let next = AtomicU64::new(0);
    let stop = AtomicBool::new(false);
    // (episode offset, success) of every finished episode.
    let done: Mutex<Vec<(u64, bool)>> = Mutex::new(Vec::new());
    let successes = AtomicU64::new(0);
    // On a terminal, a bar of the demonstrations kept so far; elsewhere the log's line per
    // episode.
    let bar = indicatif::ProgressBar::new(wanted);
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} (ETA {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("{} {set}", scene.task.name()));
    let worker = || -> Result<()> {
        let sink = McapSink::new(dir, DEMO_PREFIX, WriterOptions::default())?;
        let mut lp = Loop::new(cfg.clone(), None, Box::new(sink), true);
        let r = (|| -> Result<()> {
            loop {
                if stop.load(Ordering::SeqCst) || successes.load(Ordering::SeqCst) >= wanted {
                    return Ok(());
                }
                let k = next.fetch_add(1, Ordering::SeqCst);
                if k >= attempts {
                    return Ok(());
                }
                let index = first + k;
                // A fresh rig per episode (see `run_rollouts`).
                let (mut env, mut rig) =
                    sim::build(&scene.config()).context("building the simulated rig")?;
                let mut expert = env.expert(ExpertMode::Demo);
                let mut parts = Parts {
                    env: &mut env,
                    rig: &mut rig,
                    operator: &mut expert,
                };
                let s = lp.run_episode(&mut parts, index)?;
                let ok = s.end.outcome == Outcome::Success;
                if ok {
                    let n = successes.fetch_add(1, Ordering::SeqCst) + 1;
                    bar.set_position(n.min(wanted));
                    tracing::info!(
                        "{set}: episode {index} succeeded ({} steps; {n} so far)",
                        s.end.steps
                    );
                } else {
                    tracing::warn!(
                        "{set}: episode {index} ended {:?} ({}); not kept",
                        s.end.outcome,
                        s.end.judged_by
                    );
                }
                done.lock().expect("not poisoned").push((k, ok));
            }
        })();
        if r.is_err() {
            stop.store(true, Ordering::SeqCst);
        }
        let f = lp.finish().map_err(anyhow::Error::from);
        r.and(f)
    };
    let results: Vec<Result<()>> = if jobs == 1 {
        vec![worker()]
    } else {
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..jobs)
                .map(|j| {
                    std::thread::Builder::new()
                        .name(format!("demos-{j}"))
                        .spawn_scoped(scope, worker)
                })
                .collect::<std::io::Result<_>>()?;
            Ok::<_, anyhow::Error>(
                handles
                    .into_iter()
                    .enumerate()
                    .map(|(j, h)| {
                        h.join().unwrap_or_else(|_| {
                            Err(anyhow::anyhow!("demonstration worker {j} panicked"))
                        })
                    })
                    .collect(),
            )
        })?
    };
    bar.finish_and_clear();
    for r in results {
        r?;
    }
    let mut done = done.into_inner().expect("not poisoned");
    done.sort_unstable();
    let (mut kept, mut tried) = (0, 0);
    for (k, ok) in done {
        let path = dir.join(format!("{DEMO_PREFIX}-{:06}.mcap", first + k));
        if ok && kept < wanted {
            kept += 1;
            tried = k + 1;
            tracing::info!("{set} {kept}/{wanted}: {}", path.display());
        } else {
            if kept < wanted {
                tried = k + 1;
            }
            std::fs::remove_file(&path)
                .with_context(|| format!("removing the unkept demonstration {}", path.display()))?;
        }
    }
    Ok((kept, tried))
}

/// A policy under its monitor, ready for the loop, and the expert's role beside it.
struct Prepared {
    deployed: Deployed,
    mode: Option<ExpertMode>,
}

fn prepare(a: &PolicyArgs) -> Result<(DeployConfig, Prepared)> {
    prepare_with(a, None)
}

/// [`prepare`] with `threads` for the policy's inference and (unless `--retrieval-threads`
/// says otherwise) the CPU retrieval, for one of several parallel workers.
fn prepare_with(a: &PolicyArgs, threads: Option<usize>) -> Result<(DeployConfig, Prepared)> {
    let cfg = deploy_config(Some(&a.config))?;
    for (name, v) in [
        ("--reaction-s", a.reaction_s),
        ("--handback-s", a.handback_s),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{name} {v}: must be a number of seconds >= 0");
        }
    }
    let opened = crate::deploy::open_policy_under_monitor(
        &cfg,
        &a.memory,
        &a.thresholds,
        a.backend,
        match (a.retrieval_threads, threads) {
            (0, Some(t)) => t,
            (n, _) => n,
        },
        None,
        &a.policy,
        &LoadOptions {
            threads,
            ..LoadOptions::default()
        },
    )?;
    let (policy, mut monitor, memory, mut thresholds) = (
        opened.policy,
        opened.monitor,
        opened.memory,
        opened.thresholds,
    );
    let ablation = engine::monitor::Ablation::parse(&a.ablation)
        .map_err(|e| anyhow::anyhow!("--ablation: {e}"))?;
    if ablation != engine::monitor::Ablation::default() && a.monitor != MonitorKind::Autointervene {
        bail!("--ablation applies to --monitor autointervene only");
    }
    monitor.set_ablation(ablation);
    let baseline_kind = match a.monitor {
        MonitorKind::Lazydagger => Some(engine::baselines::BaselineKind::LazyDagger),
        MonitorKind::Rnd => Some(engine::baselines::BaselineKind::Rnd),
        _ => None,
    };
    if baseline_kind.is_none() && (a.baseline.is_some() || a.dwell.is_some()) {
        bail!("--baseline and --dwell apply to --monitor lazydagger or rnd only");
    }
    let (mode, monitor): (Option<ExpertMode>, Box<dyn engine::monitor::HandoffMonitor>) =
        match a.monitor {
            MonitorKind::Autointervene => (Some(ExpertMode::Operator), Box::new(monitor)),
            MonitorKind::Human => {
                monitor.set_switching(false);
                let delays = HumanDelays {
                    reaction: Duration::from_secs_f64(a.reaction_s),
                    handback: Duration::from_secs_f64(a.handback_s),
                };
                (Some(ExpertMode::Human(delays)), Box::new(monitor))
            }
            MonitorKind::None => {
                monitor.set_switching(false);
                (None, Box::new(monitor))
            }
            MonitorKind::Lazydagger | MonitorKind::Rnd => {
                let kind = baseline_kind.expect("a baseline kind");
                let path = a
                    .baseline
                    .as_deref()
                    .with_context(|| format!("--monitor {kind} needs --baseline FILE"))?;
                let options = engine::baselines::OpenOptions {
                    dwell: a.dwell,
                    ..engine::baselines::OpenOptions::default()
                };
                let b = engine::baselines::open_baseline(kind, path, &options)
                    .with_context(|| format!("opening the baseline {}", path.display()))?;
                // The recorded thresholds are the baseline's, in its reading.
                thresholds = b.thresholds();
                (Some(ExpertMode::Operator), b.into_monitor(options.start))
            }
        };
    let cameras = policy.config().cameras.clone();
    let sim_cameras = sim::camera::CAMERA_NAMES;
    if cameras.len() != sim_cameras.len() {
        bail!(
            "the policy sees {} cameras {cameras:?}; the simulated rig has {} ({})",
            cameras.len(),
            sim_cameras.len(),
            sim_cameras.join(", ")
        );
    }
    let deployed = Deployed::from_files(
        Box::new(policy),
        monitor,
        &memory,
        Some(thresholds),
        &a.policy,
        &a.memory,
    )
    .with_context(|| format!("reading {} and {}", a.policy.display(), a.memory.display()))?
    .with_switching(match a.monitor {
        MonitorKind::Human => runtime::record::Switching::Operator,
        MonitorKind::None => runtime::record::Switching::Off,
        _ => runtime::record::Switching::Monitor,
    });
    Ok((cfg, Prepared { deployed, mode }))
}

fn monitor_name(m: MonitorKind) -> String {
    format!("{m:?}").to_lowercase()
}

/// Runs episodes `episodes` of `scene` with `prep`, recording into `out`; `done` is called
/// after each with its result. Every episode gets a freshly built rig (physics, simulated
/// firmware, host rig, clock from zero) and expert: the reset between episodes drives the arms
/// home only to within its tolerance, so on a reused rig an episode started from where the
/// previous one left the arms, and its result depended on which episodes ran before it (in a
/// resumed or parallel evaluation, not the same).
fn run_rollouts(
    scene: &SceneArgs,
    cfg: DeployConfig,
    prep: Prepared,
    monitor: MonitorKind,
    out: &Path,
    episodes: impl IntoIterator<Item = u64>,
    mut done: impl FnMut(&RolloutResult) -> Result<Flow>,
) -> Result<()> {
    let sink = McapSink::new(out, ROLLOUT_PREFIX, WriterOptions::default())?;
    let mut silent = robot::operator::SilentOperator;
    let mut lp = Loop::new(cfg, Some(prep.deployed), Box::new(sink), true);
    for episode in episodes {
        let t = std::time::Instant::now();
        let (mut env, mut rig) =
            sim::build(&scene.config()).context("building the simulated rig")?;
        let mut expert = prep.mode.map(|m| env.expert(m));
        let operator: &mut dyn robot::operator::OperatorInput = match expert.as_mut() {
            Some(e) => e,
            None => &mut silent,
        };
        let mut parts = Parts {
            env: &mut env,
            rig: &mut rig,
            operator,
        };
        let s = lp.run_episode(&mut parts, episode)?;
        let st = &s.end.stats;
        let r = RolloutResult {
            recording: out
                .join(format!("{ROLLOUT_PREFIX}-{episode:06}.mcap"))
                .display()
                .to_string(),
            task: scene.task.name().to_string(),
            episode,
            plan: scene.perturbation.name().to_string(),
            perturbation: env.perturbation().map(|p| p.name().to_string()),
            monitor: monitor_name(monitor),
            outcome: s.end.outcome,
            judged_by: s.end.judged_by.clone(),
            steps: s.end.steps,
            operator_steps: st.operator_steps,
            cut_ins: st.cut_ins,
            cut_outs: st.cut_outs,
            faults: st.faults,
            wall_s: t.elapsed().as_secs_f64(),
        };
        if done(&r)? == Flow::Stop {
            break;
        }
    }
    lp.finish()?;
    Ok(())
}

/// Whether [`run_rollouts`] goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flow {
    Continue,
    Stop,
}

fn rollout(a: RolloutArgs) -> Result<()> {
    a.scene.check()?;
    let (cfg, prep) = prepare(&a.deploy)?;
    run_rollouts(
        &a.scene,
        cfg,
        prep,
        a.deploy.monitor,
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
    std::fs::create_dir_all(&a.deploy.out)
        .with_context(|| format!("creating {}", a.deploy.out.display()))?;
    let list = a.deploy.out.join("episodes.jsonl");
    let mut results = read_results(&list)?;
    let wanted: Vec<u64> = (a.first_episode..a.first_episode + a.episodes).collect();
    for r in &results {
        if r.task != a.scene.task.name()
            || r.plan != a.scene.perturbation.name()
            || r.monitor != monitor_name(a.deploy.monitor)
        {
            bail!(
                "{} holds episodes of another evaluation ({} / {} / {}); use another --out",
                list.display(),
                r.task,
                r.plan,
                r.monitor
            );
        }
    }
    results.retain(|r| wanted.contains(&r.episode));
    // Rewrite the list with only the complete, wanted lines (an interrupted run may have left
    // half a line).
    write_results(&list, &results)?;
    let todo: Vec<u64> = wanted
        .iter()
        .copied()
        .filter(|e| !results.iter().any(|r| r.episode == *e))
        .collect();
    // With `--until K`, the episodes that count are the shortest prefix of `wanted`, every one
    // of them run, that holds K successes with an intervention: what a run of one episode at a
    // time would keep, whatever order parallel workers finish in.
    let last_counted = |rs: &[RolloutResult]| until_prefix(&wanted, rs, a.until?);
    let enough = |rs: &[RolloutResult]| last_counted(rs).is_some();
    if !todo.is_empty() && !enough(&results) {
        if !results.is_empty() {
            tracing::info!(
                "resuming: {} of {} episodes already in {}",
                results.len(),
                wanted.len(),
                list.display()
            );
        }
        let bar = indicatif::ProgressBar::new(wanted.len() as u64);
        if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} {msg} (ETA {eta})",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_prefix(format!(
            "{} {}",
            a.scene.task.name(),
            a.scene.perturbation.name()
        ));
        bar.set_position(results.len() as u64);
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .open(&list)
            .with_context(|| format!("opening {}", list.display()))?;
        let mut record = |r: &RolloutResult| -> Result<Flow> {
            writeln!(file, "{}", serde_json::to_string(r)?)?;
            file.sync_data()?;
            results.push(r.clone());
            let ok = results
                .iter()
                .filter(|r| r.outcome == Outcome::Success)
                .count();
            bar.inc(1);
            bar.set_message(format!("{ok}/{} succeeded", results.len()));
            tracing::info!(
                "episode {}: {:?} ({}), {} steps, {} under the operator; {} of {} done, {ok} \
                 succeeded",
                r.episode,
                r.outcome,
                r.judged_by,
                r.steps,
                r.operator_steps,
                results.len(),
                wanted.len()
            );
            Ok(if enough(&results) {
                Flow::Stop
            } else {
                Flow::Continue
            })
        };
        let jobs = a.jobs.clamp(1, todo.len());
        if jobs == 1 {
            let (cfg, prep) = prepare(&a.deploy)?;
            run_rollouts(
                &a.scene,
                cfg,
                prep,
                a.deploy.monitor,
                &a.deploy.out,
                todo,
                &mut record,
            )?;
        } else {
            run_parallel(&a, &todo, jobs, &mut record)?;
        }
        bar.finish_and_clear();
    }
    if let Some(last) = last_counted(&results) {
        // Parallel workers may have run episodes past the K-th success; a run of one at a
        // time would not have, so they are dropped with their recordings (the segments are
        // cut from every recording in the folder).
        let beyond: Vec<RolloutResult> = results
            .iter()
            .filter(|r| r.episode > last)
            .cloned()
            .collect();
        if !beyond.is_empty() {
            results.retain(|r| r.episode <= last);
            write_results(&list, &results)?;
            for r in &beyond {
                match std::fs::remove_file(&r.recording) {
                    Ok(()) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => {
                        return Err(e).with_context(|| format!("removing {}", r.recording));
                    }
                }
            }
            tracing::info!(
                "--until {}: reached at episode {last}; dropped {} later episodes a parallel \
                 worker had run",
                a.until.unwrap_or(0),
                beyond.len()
            );
        }
    }
    results.sort_by_key(|r| r.episode);
    let summary = summarize(
        &EvalIdentity {
            task: a.scene.task.name().to_string(),
            plan: a.scene.perturbation.name().to_string(),
            monitor: monitor_name(a.deploy.monitor),
            policy: a.deploy.policy.display().to_string(),
            seed: a.scene.seed,
            first_episode: a.first_episode,
        },
        &results,
    );
    write_atomic(
        &a.deploy.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    println!("{}", serde_json::to_string(&summary)?);
    eprintln!(
        "{} {} ({}): success {}, operator time {:.1}% ({:.1} s per episode)",
        summary.task,
        summary.plan,
        summary.monitor,
        summary.success,
        100.0 * summary.operator_fraction,
        summary.operator_s
    );
    Ok(())
}

/// Runs `todo` on `jobs` workers (each takes the next episode nobody has started), each with its own
/// simulator, policy and monitor and `cores / jobs` inference and retrieval threads; `record`
/// sees every result on the calling thread, in completion order. A failing worker stops the
/// others after their current episode, and its error is returned.
fn run_parallel(
    a: &EvalArgs,
    todo: &[u64],
    jobs: usize,
    record: &mut dyn FnMut(&RolloutResult) -> Result<Flow>,
) -> Result<()> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = (cores / jobs).max(1);
    tracing::info!("{jobs} workers, {threads} inference and retrieval threads each");
    let (tx, rx) = std::sync::mpsc::channel::<RolloutResult>();
    let stop = AtomicBool::new(false);
    let next = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        let workers: Vec<_> = (0..jobs)
            .map(|j| {
                let (tx, stop, next) = (tx.clone(), &stop, &next);
                // The next episode nobody has started, until `stop`.
                let mine = std::iter::from_fn(move || {
                    if stop.load(Ordering::Relaxed) {
                        return None;
                    }
                    todo.get(next.fetch_add(1, Ordering::Relaxed)).copied()
                });
                std::thread::Builder::new()
                    .name(format!("rollouts-{j}"))
                    .spawn_scoped(scope, move || -> Result<()> {
                        let run = || -> Result<()> {
                            let (cfg, prep) = prepare_with(&a.deploy, Some(threads))?;
                            run_rollouts(
                                &a.scene,
                                cfg,
                                prep,
                                a.deploy.monitor,
                                &a.deploy.out,
                                mine,
                                |r| {
                                    let gone = tx.send(r.clone()).is_err();
                                    Ok(if gone || stop.load(Ordering::Relaxed) {
                                        Flow::Stop
                                    } else {
                                        Flow::Continue
                                    })
                                },
                            )
                        };
                        let r = run();
                        if r.is_err() {
                            stop.store(true, Ordering::Relaxed);
                        }
                        r
                    })
            })
            .collect::<std::io::Result<_>>()?;
        drop(tx);
        let mut error = None;
        for r in rx {
            if error.is_some() {
                continue;
            }
            match record(&r) {
                Ok(Flow::Continue) => {}
                Ok(Flow::Stop) => stop.store(true, Ordering::Relaxed),
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    error = Some(e);
                }
            }
        }
        for (j, w) in workers.into_iter().enumerate() {
            let r = w
                .join()
                .unwrap_or_else(|_| Err(anyhow::anyhow!("rollout worker {j} panicked")));
            if let Err(e) = r {
                error.get_or_insert(e.context(format!("rollout worker {j}")));
            }
        }
        error.map_or(Ok(()), Err)
    })
}

/// Writes `bytes` to `path` whole or not at all (`fileio`: a temporary beside it, then a
/// rename; only a regular file is replaced).
fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    fileio::write_atomic(path, bytes).with_context(|| format!("cannot write {}", path.display()))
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
    write_atomic(&a.out, &bytes)?;
    tracing::info!(
        "{}: {} {w}x{h} at step {reached} of episode {} ({})",
        a.out.display(),
        pick.map_or("overhead | left_wrist | right_wrist", |k| names[k]),
        a.episode,
        setup.detail
    );
    Ok(())
}
