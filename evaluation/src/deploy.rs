//! `autointervene deploy`: a policy package under its monitor on a rig, the intervention loop
//! (`runtime::episode`) run for a number of episodes, each recorded to MCAP. The rigs are the
//! two AgileX PiPER leader-follower pairs on SocketCAN with V4L2 cameras, and the bench rig
//! (simulated PiPER firmware arms on the in-process bus, rendered test cameras): a dry run of
//! the whole loop without hardware.

use std::io::IsTerminal as _;
use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use robot::environment::Environment;
use robot::operator::{OperatorInput, SilentOperator};
use robot::rig::Rig;
use runtime::config::DeployConfig;
use runtime::episode::{Deployed, Loop, Parts};
use runtime::recording::{McapSink, WriterOptions};

use crate::stages::Retrieval;

/// Which rig to drive.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RigChoice {
    /// Two PiPER pairs: the left and right sides' SocketCAN interfaces, and the camera list
    /// (TOML: `[[camera]]` tables with name, device, width, height, fps and format, in the
    /// policy package's camera order).
    Piper {
        /// The left side's bus.
        left_can: String,
        /// The right side's bus.
        right_can: String,
        /// The camera list.
        cameras: PathBuf,
    },
    /// The bench rig.
    Bench,
}

/// What `deploy` runs.
#[derive(Debug, Clone)]
pub struct Deployment {
    /// Deployment config: the engine's tables and [runtime].
    pub config: PathBuf,
    /// The policy package.
    pub policy: PathBuf,
    /// The package's runtime overrides.
    pub load: policy_adapters::LoadOptions,
    /// The visual-action memory built with the package's encoder.
    pub memory: PathBuf,
    /// Thresholds JSON from `calibrate`.
    pub thresholds: PathBuf,
    /// Where and how retrieval searches the memory.
    pub retrieval: Retrieval,
    /// Directory for the recordings.
    pub out: PathBuf,
    /// Prefix of the recordings' file names.
    pub prefix: String,
    /// The rig.
    pub rig: RigChoice,
    /// Task label of the episodes (recorded).
    pub task_label: String,
    /// Episodes to run instead of `runtime.episodes`.
    pub episodes: Option<u64>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraList {
    #[cfg_attr(not(target_os = "linux"), allow(dead_code))]
    camera: Vec<robot::camera::v4l2::V4l2Config>,
}

/// Runs the episodes of `d`; on a real rig each waits for the operator's start key.
pub fn deploy(d: &Deployment) -> Result<()> {
    let mut cfg = DeployConfig::load(&d.config)?;
    if let Some(n) = d.episodes {
        cfg.runtime.episodes = n;
    }
    let opened = crate::open::open_policy_under_monitor(
        &cfg,
        &d.memory,
        &d.thresholds,
        d.retrieval.backend,
        d.retrieval.threads,
        d.retrieval.task.as_deref(),
        &d.policy,
        &d.load,
    )?;
    let cameras = opened.policy.config().cameras.clone();
    let deployed = Deployed::from_files(
        Box::new(opened.policy),
        Box::new(opened.monitor),
        &opened.memory,
        Some(opened.thresholds),
        &d.policy,
        &d.memory,
    )
    .with_context(|| format!("reading {} and {}", d.policy.display(), d.memory.display()))?;
    let sink = McapSink::new(&d.out, &d.prefix, WriterOptions::default())?;
    match &d.rig {
        RigChoice::Bench => {
            let (mut env, mut rig) = runtime::testkit::BenchEnvironment::new();
            let mut lp = Loop::new(cfg, Some(deployed), Box::new(sink), true);
            episodes(&mut lp, &mut env, &mut rig, &mut SilentOperator, false)?;
            lp.finish()?;
        }
        RigChoice::Piper {
            left_can,
            right_can,
            cameras: list_path,
        } => {
            let text = fileio::read_input_to_string(list_path)
                .with_context(|| format!("reading {}", list_path.display()))?;
            let list: CameraList = toml::from_str(&text)
                .with_context(|| format!("parsing {}", list_path.display()))?;
            let names: Vec<&str> = list.camera.iter().map(|c| c.name.as_str()).collect();
            if names != cameras.iter().map(String::as_str).collect::<Vec<_>>() {
                bail!("cameras {names:?} do not match the policy's cameras {cameras:?} (same names, same order)");
            }
            if !std::io::stdin().is_terminal() {
                bail!("deploy on a real rig needs the operator's keyboard: run it in a terminal");
            }
            piper(
                cfg,
                deployed,
                sink,
                &list,
                left_can,
                right_can,
                &d.task_label,
            )?;
        }
    }
    Ok(())
}

#[cfg(target_os = "linux")]
fn piper(
    cfg: DeployConfig,
    deployed: Deployed,
    sink: McapSink,
    list: &CameraList,
    left_can: &str,
    right_can: &str,
    task_label: &str,
) -> Result<()> {
    use robot::clock::{Clock, MonotonicClock};
    use robot::transport::socketcan::SocketCanTransport;
    use std::sync::Arc;
    let clock = Arc::new(MonotonicClock::new());
    let dyn_clock: Arc<dyn Clock> = clock.clone();
    let cams = robot::camera::v4l2::V4l2Cameras::open(&list.camera, dyn_clock.clone())?;
    let left = SocketCanTransport::open(left_can, dyn_clock.clone())?;
    let right = SocketCanTransport::open(right_can, dyn_clock.clone())?;
    let mut rig = robot::rig::PiperRig::new(
        robot::rig::RigConfig::default(),
        Box::new(left),
        Box::new(right),
        dyn_clock,
    );
    let mut env = robot::environment::Hardware::new(clock, cams, task_label);
    let mut op = robot::operator::KeyboardOperator::terminal()?;
    eprintln!("{}", robot::operator::KeyboardOperator::help());
    let mut lp = Loop::new(cfg, Some(deployed), Box::new(sink), false);
    lp.set_status(Box::new(runtime::status::TerminalStatus::default()));
    episodes(&mut lp, &mut env, &mut rig, &mut op, true)?;
    lp.finish()?;
    Ok(())
}

#[cfg(not(target_os = "linux"))]
fn piper(
    _: DeployConfig,
    _: Deployed,
    _: McapSink,
    _: &CameraList,
    _: &str,
    _: &str,
    _: &str,
) -> Result<()> {
    bail!("the piper rig needs Linux (SocketCAN and V4L2)");
}

fn episodes(
    lp: &mut Loop,
    env: &mut dyn Environment,
    rig: &mut dyn Rig,
    operator: &mut dyn OperatorInput,
    wait: bool,
) -> Result<()> {
    let n = lp.config().runtime.episodes;
    let mut parts = Parts { env, rig, operator };
    for i in 0..n {
        if wait {
            eprintln!("episode {i}: reset the scene, then press space to start (s/f/e to stop)");
            if !lp.wait_for_start(&mut parts) {
                break;
            }
        }
        let s = lp.run_episode(&mut parts, i)?;
        let st = &s.end.stats;
        eprintln!(
            "episode {i}: {:?} ({}) after {} steps; {} cut-ins, {} cut-outs, {} operator steps, {} faults",
            s.end.outcome, s.end.judged_by, s.end.steps, st.cut_ins, st.cut_outs, st.operator_steps, st.faults
        );
    }
    Ok(())
}
