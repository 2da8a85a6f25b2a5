//! `autointervene sim`: the simulated bimanual PiPER rig (the `sim` crate) — renders of the
//! scene, expert demonstrations recorded by the intervention loop, and rollouts of a policy
//! package under a monitor. Wiring only: the world, the tasks and the expert are `sim`, the loop
//! and the recordings are `runtime`.

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use robot::camera::Frame;
use robot::environment::Environment as _;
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

/// Runs `sim ...`.
pub fn run(cmd: SimCmd) -> Result<()> {
    match cmd {
        SimCmd::Render(a) => render(a),
    }
}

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
