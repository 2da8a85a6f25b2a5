//! `autointervene sim`: the simulated bimanual PiPER rig (the `sim` crate) — renders of the
//! scene, expert demonstrations recorded by the intervention loop, and rollouts of a policy
//! package under a monitor. Wiring only: the world, the tasks and the expert are `sim`, the loop
//! and the recordings are `runtime`.

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand, ValueEnum};
use engine::retrieval::BackendChoice;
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
}

/// Who decides the handoffs in a rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MonitorKind {
    /// The AutoIntervene monitor (support and risk against the calibrated thresholds).
    Autointervene,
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
    /// Directory for the recording (`rollout-EPISODE.mcap`).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Who decides the handoffs.
    #[arg(long, value_enum, default_value = "autointervene")]
    pub monitor: MonitorKind,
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

/// A perturbation or none, as the command line names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PerturbationArg(pub Option<PerturbationKind>);

fn parse_perturbation(s: &str) -> Result<PerturbationArg, String> {
    if s == "none" {
        return Ok(PerturbationArg(None));
    }
    PerturbationKind::from_name(s)
        .map(|p| PerturbationArg(Some(p)))
        .ok_or_else(|| {
            format!("unknown perturbation {s:?} (none, box_shift, lowered_object, knock_out)")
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
    /// Perturbation of every episode: none, box_shift, lowered_object, knock_out.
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
        c.perturbation = match self.perturbation.0 {
            Some(p) => PerturbationPlan::Always(p),
            None => PerturbationPlan::None,
        };
        c.width = self.width;
        c.height = self.height;
        c
    }

    fn check(&self) -> Result<()> {
        if let Some(p) = self.perturbation.0 {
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
    /// Successful training demonstrations to keep (DIR/train, episodes 0, 1, ...).
    #[arg(long, default_value_t = 30)]
    pub episodes: u64,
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
    /// The output directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

/// First episode index of the calibration set.
pub const CALIBRATION_EPISODES: u64 = 100_000;

/// Runs `sim ...`.
pub fn run(cmd: SimCmd) -> Result<()> {
    match cmd {
        SimCmd::Render(a) => render(a),
        SimCmd::Demos(a) => demos(a),
        SimCmd::Rollout(a) => rollout(*a),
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
    let (mut env, mut rig) = sim::build(&a.scene.config()).context("building the simulated rig")?;
    let mut expert = env.expert(ExpertMode::Demo);
    for (set, wanted, first) in [
        ("train", a.episodes, 0),
        ("calibration", a.calibration, CALIBRATION_EPISODES),
    ] {
        if wanted == 0 {
            continue;
        }
        let dir = a.out.join(set);
        let sink = McapSink::new(&dir, DEMO_PREFIX, WriterOptions::default())?;
        let mut lp = Loop::new(cfg.clone(), None, Box::new(sink), true);
        let attempts = a.max_attempts.unwrap_or(3 * wanted);
        let (mut kept, mut tried) = (0, 0);
        while kept < wanted {
            if tried >= attempts {
                lp.finish()?;
                bail!(
                    "{set}: only {kept} of {wanted} demonstrations succeeded in {tried} episodes"
                );
            }
            let index = first + tried;
            tried += 1;
            let mut parts = Parts {
                env: &mut env,
                rig: &mut rig,
                operator: &mut expert,
            };
            let s = lp.run_episode(&mut parts, index)?;
            let path = dir.join(format!("{DEMO_PREFIX}-{index:06}.mcap"));
            if s.end.outcome == Outcome::Success {
                kept += 1;
                tracing::info!(
                    "{set} {kept}/{wanted}: {} ({} steps)",
                    path.display(),
                    s.end.steps
                );
            } else {
                std::fs::remove_file(&path).with_context(|| {
                    format!("removing the failed demonstration {}", path.display())
                })?;
                tracing::warn!(
                    "{set}: episode {index} ended {:?} ({}); not kept",
                    s.end.outcome,
                    s.end.judged_by
                );
            }
        }
        lp.finish()?;
        println!(
            "{}: {kept} demonstrations ({tried} episodes)",
            dir.display()
        );
    }
    Ok(())
}

fn rollout(a: RolloutArgs) -> Result<()> {
    a.scene.check()?;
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
        a.retrieval_threads,
        None,
        &a.policy,
        &LoadOptions::default(),
    )?;
    let (policy, mut monitor, memory, thresholds) = (
        opened.policy,
        opened.monitor,
        opened.memory,
        opened.thresholds,
    );
    let mode = match a.monitor {
        MonitorKind::Autointervene => ExpertMode::Operator,
        MonitorKind::Human => {
            monitor.set_switching(false);
            ExpertMode::Human(HumanDelays {
                reaction: Duration::from_secs_f64(a.reaction_s),
                handback: Duration::from_secs_f64(a.handback_s),
            })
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
        Box::new(monitor),
        &memory,
        Some(thresholds),
        &a.policy,
        &a.memory,
    )
    .with_context(|| format!("reading {} and {}", a.policy.display(), a.memory.display()))?;
    let sink = McapSink::new(&a.out, ROLLOUT_PREFIX, WriterOptions::default())?;
    let (mut env, mut rig) = sim::build(&a.scene.config()).context("building the simulated rig")?;
    let mut expert = env.expert(mode);
    let mut lp = Loop::new(cfg, Some(deployed), Box::new(sink), true);
    let mut parts = Parts {
        env: &mut env,
        rig: &mut rig,
        operator: &mut expert,
    };
    let s = lp.run_episode(&mut parts, a.episode)?;
    lp.finish()?;
    let st = &s.end.stats;
    let path = a
        .out
        .join(format!("{ROLLOUT_PREFIX}-{:06}.mcap", a.episode));
    println!(
        "{}",
        serde_json::json!({
            "recording": path.display().to_string(),
            "task": a.scene.task.name(),
            "episode": a.episode,
            "perturbation": a.scene.perturbation.0.map(|p| p.name()),
            "monitor": format!("{:?}", a.monitor).to_lowercase(),
            "outcome": s.end.outcome,
            "judged_by": s.end.judged_by,
            "steps": s.end.steps,
            "operator_steps": st.operator_steps,
            "cut_ins": st.cut_ins,
            "cut_outs": st.cut_outs,
            "faults": st.faults,
        })
    );
    Ok(())
}

/// File-name prefix of rollout recordings.
pub const ROLLOUT_PREFIX: &str = "rollout";

/// File-name prefix of demonstration recordings.
pub const DEMO_PREFIX: &str = "demo";

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("cannot write in {}", dir.display()))?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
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
