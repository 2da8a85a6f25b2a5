//! Opening what a rollout deploys: a policy package under its monitor over a memory (shared
//! with `deploy` on a rig), and for the simulated rig the whole [`Worker`] of a rollout or an
//! evaluation from a [`WorkerSpec`] (the files, the monitor and who switches).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context as _, Result};
use engine::memory::Memory;
use engine::monitor::{Mode, Monitor, Thresholds};
use engine::retrieval::{open_backend, BackendChoice, CpuOptions};
use policy_adapters::{LoadOptions, Policy, PolicyAdapter as _};
use runtime::config::DeployConfig;
use runtime::episode::Deployed;
use sim::{ExpertMode, HumanDelays};

use crate::rollouts::Worker;

/// Who decides the handoffs in a rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MonitorKind {
    /// The policy alone (unassisted success): the monitor only scores and nobody takes over;
    /// a fault holds the arms until the time limit.
    None,
    /// The AutoIntervene monitor (support and risk against the calibrated thresholds).
    Autointervene,
    /// LazyDAgger (a fitted baseline file).
    Lazydagger,
    /// RND-DAgger (a fitted baseline file).
    Rnd,
    /// The paper's "Human" baseline: the monitor only scores; the observing expert switches.
    Human,
}

impl MonitorKind {
    /// Every kind, in the order above.
    pub const ALL: [MonitorKind; 5] = [
        MonitorKind::None,
        MonitorKind::Autointervene,
        MonitorKind::Lazydagger,
        MonitorKind::Rnd,
        MonitorKind::Human,
    ];

    /// The kind of a [`MonitorKind::name`].
    pub fn from_name(name: &str) -> Option<MonitorKind> {
        MonitorKind::ALL.into_iter().find(|m| m.name() == name)
    }

    /// The name the results carry (and the command line takes).
    pub fn name(self) -> &'static str {
        match self {
            MonitorKind::None => "none",
            MonitorKind::Autointervene => "autointervene",
            MonitorKind::Lazydagger => "lazydagger",
            MonitorKind::Rnd => "rnd",
            MonitorKind::Human => "human",
        }
    }
}

impl std::str::FromStr for MonitorKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        MonitorKind::from_name(s).ok_or_else(|| {
            format!("unknown monitor {s:?} (none, autointervene, lazydagger, rnd, human)")
        })
    }
}

/// What a worker of a simulated rollout or evaluation deploys (`sim rollout` / `sim eval`'s
/// options of the same names).
#[derive(Debug, Clone)]
pub struct WorkerSpec {
    /// The policy package.
    pub policy: PathBuf,
    /// The visual-action memory built with the policy's encoder.
    pub memory: PathBuf,
    /// The calibrated thresholds.
    pub thresholds: PathBuf,
    /// The deployment configuration (the engine's tables and `[runtime]`).
    pub config: PathBuf,
    /// Who decides the handoffs.
    pub monitor: MonitorKind,
    /// The AutoIntervene ablation (`full`, `no_visual_support`, `no_action_risk`,
    /// `no_window_updates`).
    pub ablation: String,
    /// LazyDAgger / RND-DAgger: the fitted baseline file.
    pub baseline: Option<PathBuf>,
    /// RND-DAgger: W_rec (default: the file's).
    pub dwell: Option<usize>,
    /// Human baseline: seconds from a failure becoming visible to the take-over.
    pub reaction_s: f64,
    /// Human baseline: seconds from the recovery to the hand-back.
    pub handback_s: f64,
    /// The retrieval backend.
    pub backend: BackendChoice,
    /// CPU retrieval threads (0: one per core, or the worker's share).
    pub retrieval_threads: usize,
}

/// The Human baseline's default reaction, seconds from a failure becoming visible to the
/// take-over (`--reaction-s`).
pub const HUMAN_REACTION_S: f64 = 0.8;

/// The Human baseline's default seconds from the recovery to the hand-back (`--handback-s`).
pub const HUMAN_HANDBACK_S: f64 = 1.5;

impl WorkerSpec {
    /// `policy` under `monitor` with the command line's defaults: the full AutoIntervene, no
    /// baseline file, the Human baseline's default timing, CPU retrieval on one thread per
    /// core (or the worker's share).
    pub fn new(
        policy: PathBuf,
        memory: PathBuf,
        thresholds: PathBuf,
        config: PathBuf,
        monitor: MonitorKind,
    ) -> WorkerSpec {
        WorkerSpec {
            policy,
            memory,
            thresholds,
            config,
            monitor,
            ablation: "full".into(),
            baseline: None,
            dwell: None,
            reaction_s: HUMAN_REACTION_S,
            handback_s: HUMAN_HANDBACK_S,
            backend: BackendChoice::Cpu,
            retrieval_threads: 0,
        }
    }
}

/// A policy package and the monitor over a memory, opened and checked against each other.
pub struct Opened {
    /// The policy package, reset.
    pub policy: Policy,
    /// The monitor, in policy mode, with the thresholds.
    pub monitor: Monitor,
    /// The memory.
    pub memory: Arc<Memory>,
    /// The calibrated thresholds.
    pub thresholds: Thresholds,
}

/// Opens the memory, the thresholds, the monitor (backend, optional task restriction) and the
/// policy package, and checks that the policy's cameras are the memory's views (shared by
/// `deploy` on a rig and every simulated rollout).
#[allow(clippy::too_many_arguments)]
pub fn open_policy_under_monitor(
    cfg: &DeployConfig,
    memory: &std::path::Path,
    thresholds: &std::path::Path,
    backend: engine::retrieval::BackendChoice,
    threads: usize,
    task: Option<&str>,
    package: &std::path::Path,
    options: &policy_adapters::LoadOptions,
) -> Result<Opened> {
    let thresholds = Thresholds::load(thresholds)?;
    let memory = Arc::new(Memory::open(memory)?);
    cfg.engine.check_action_dim(memory.action_dim(), "config")?;
    let selected = open_backend(
        backend,
        memory.clone(),
        CpuOptions {
            threads,
            ..CpuOptions::default()
        },
    )?;
    tracing::info!("retrieval: {}", selected.reason);
    let mut monitor = Monitor::new(
        selected.backend,
        &cfg.engine.monitor,
        Some(thresholds),
        Mode::Policy,
    )?;
    if let Some(task) = task {
        monitor.restrict_to_task(task)?;
    }
    let mut policy = Policy::load(package, options)
        .with_context(|| format!("loading the policy package {}", package.display()))?;
    policy.reset();
    let cameras = policy.config().cameras.len();
    if cameras != memory.views() {
        bail!(
            "the policy sees {cameras} cameras, the memory holds {} views",
            memory.views()
        );
    }
    Ok(Opened {
        policy,
        monitor,
        memory,
        thresholds,
    })
}

/// Opens what `a` deploys on one worker, with `threads` for the policy's inference and
/// (unless `a.retrieval_threads` says otherwise) the CPU retrieval (`None`: a lone worker):
/// the configuration, the policy package under its monitor over the memory (checked against
/// each other and the simulated rig's cameras) and the expert's mode.
pub fn open_worker(a: &WorkerSpec, threads: Option<usize>) -> Result<Worker> {
    let cfg = DeployConfig::load(&a.config)?;
    for (name, v) in [
        ("--reaction-s", a.reaction_s),
        ("--handback-s", a.handback_s),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{name} {v}: must be a number of seconds >= 0");
        }
    }
    let opened = open_policy_under_monitor(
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
    Ok(Worker {
        cfg,
        deployed,
        mode,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monitor_names_are_the_command_lines_and_read_back() {
        let names: Vec<&str> = MonitorKind::ALL.iter().map(|m| m.name()).collect();
        assert_eq!(
            names,
            ["none", "autointervene", "lazydagger", "rnd", "human"]
        );
        for m in MonitorKind::ALL {
            assert_eq!(MonitorKind::from_name(m.name()), Some(m));
        }
        assert_eq!(MonitorKind::from_name("Human"), None);
    }
}
