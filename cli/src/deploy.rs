//! `autointervene deploy`: the intervention loop on a rig (wiring only; the loop is
//! `runtime::episode`).

use crate::engine_cmds::RetrievalArgs;
use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};
use robot::clock::{Clock, MonotonicClock};
use robot::environment::{Environment, Hardware};
use robot::operator::{OperatorInput, SilentOperator};
use robot::rig::{PiperRig, Rig, RigConfig};
use runtime::config::DeployConfig;
use runtime::episode::{Deployed, Loop, Parts};
use runtime::recording::{McapSink, WriterOptions};
use std::io::IsTerminal as _;
use std::path::PathBuf;
use std::sync::Arc;

/// Which rig to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RigKind {
    /// Two AgileX PiPER leader-follower pairs on two SocketCAN interfaces, V4L2 cameras.
    Piper,
    /// The bench rig: simulated PiPER firmware arms on the in-process bus and rendered test
    /// cameras (a dry run of the whole loop without hardware).
    Bench,
}

/// `autointervene deploy`
#[derive(Debug, Args)]
pub struct DeployArgs {
    /// Deployment config: the engine's tables ([monitor], [schedule], [calibration]) and a
    /// [runtime] table (rates, chunk handling, time limit, episodes; see ARCHITECTURE.md).
    #[arg(long, value_name = "CFG")]
    pub config: PathBuf,
    /// The policy package (policy.toml and its networks).
    #[arg(long, value_name = "PKG")]
    pub policy: PathBuf,
    /// The visual-action memory built with this policy's encoder.
    #[arg(long, value_name = "MEM")]
    pub memory: PathBuf,
    /// Thresholds JSON from `calibrate`.
    #[arg(long, value_name = "THRESH.json")]
    pub thresholds: PathBuf,
    /// Directory for the recordings (one MCAP file per episode).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Prefix of the recordings' file names.
    #[arg(long, default_value = "episode")]
    pub prefix: String,
    /// Which rig.
    #[arg(long, value_enum, default_value = "piper")]
    pub rig: RigKind,
    /// SocketCAN interface of the left side's bus (piper rig).
    #[arg(long, default_value = "can_left")]
    pub left_can: String,
    /// SocketCAN interface of the right side's bus (piper rig).
    #[arg(long, default_value = "can_right")]
    pub right_can: String,
    /// Camera list (TOML: `[[camera]]` tables with name, device, width, height, fps and
    /// format; in the policy package's camera order) for the piper rig.
    #[arg(long, value_name = "CAMERAS.toml")]
    pub cameras: Option<PathBuf>,
    /// Task label of the episodes (restricts nothing; recorded).
    #[arg(long, default_value = "task")]
    pub task_label: String,
    /// Episodes to run instead of `runtime.episodes`.
    #[arg(long)]
    pub episodes: Option<u64>,
    #[command(flatten)]
    pub retrieval: RetrievalArgs,
    #[command(flatten)]
    pub policy_runtime: DeployRuntimeArgs,
}

/// The policy runtime overrides of `policy propose|bench`, with the intra-op threads named
/// `--policy-threads`: `--threads` is the retrieval's here (clap refuses two arguments of one
/// name, which a debug build checks at start).
#[derive(Debug, clap::Args)]
pub struct DeployRuntimeArgs {
    /// Runtime instead of the package's `runtime.kind`: `ort` or `tch`.
    #[arg(long, value_parser = crate::policy::parse_runtime)]
    runtime: Option<policy_adapters::RuntimeKind>,
    /// Device instead of `runtime.device`: `cpu`, `cuda` or `cuda:N`.
    #[arg(long, value_parser = crate::policy::parse_device)]
    device: Option<policy_adapters::Device>,
    /// The policy runtime's intra-op threads instead of `runtime.threads` (0: its default).
    #[arg(long)]
    policy_threads: Option<usize>,
    /// Noise seed instead of `sampler.seed`.
    #[arg(long)]
    seed: Option<u64>,
}

impl DeployRuntimeArgs {
    fn options(&self) -> policy_adapters::LoadOptions {
        policy_adapters::LoadOptions {
            runtime: self.runtime,
            device: self.device,
            threads: self.policy_threads,
            seed: self.seed,
            spin: false,
        }
    }
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraList {
    #[cfg_attr(not(target_os = "linux"), allow(dead_code))]
    camera: Vec<robot::camera::v4l2::V4l2Config>,
}

/// Runs `deploy`.
pub fn run(args: DeployArgs) -> Result<()> {
    let mut cfg = DeployConfig::load(&args.config)?;
    if let Some(n) = args.episodes {
        cfg.runtime.episodes = n;
    }
    let opened = evaluation::open::open_policy_under_monitor(
        &cfg,
        &args.memory,
        &args.thresholds,
        args.retrieval.backend,
        args.retrieval.threads,
        args.retrieval.task.as_deref(),
        &args.policy,
        &args.policy_runtime.options(),
    )?;
    let (policy, monitor, memory, thresholds) = (
        opened.policy,
        opened.monitor,
        opened.memory,
        opened.thresholds,
    );
    let cameras = policy.config().cameras.clone();
    let deployed = Deployed::from_files(
        Box::new(policy),
        Box::new(monitor),
        &memory,
        Some(thresholds),
        &args.policy,
        &args.memory,
    )
    .with_context(|| {
        format!(
            "reading {} and {}",
            args.policy.display(),
            args.memory.display()
        )
    })?;
    let sink = McapSink::new(&args.out, &args.prefix, WriterOptions::default())?;

    match args.rig {
        RigKind::Bench => {
            let (mut env, mut rig) = runtime::testkit::BenchEnvironment::new();
            let mut lp = Loop::new(cfg, Some(deployed), Box::new(sink), true);
            let mut op = SilentOperator;
            episodes(&mut lp, &mut env, &mut rig, &mut op, false)?;
            lp.finish()?;
        }
        RigKind::Piper => {
            let clock = Arc::new(MonotonicClock::new());
            let dyn_clock: Arc<dyn Clock> = clock.clone();
            let list = args
                .cameras
                .as_ref()
                .context("--cameras is required with --rig piper")?;
            let text = fileio::read_input_to_string(list)
                .with_context(|| format!("reading {}", list.display()))?;
            let list: CameraList =
                toml::from_str(&text).with_context(|| format!("parsing {}", list.display()))?;
            let names: Vec<&str> = list.camera.iter().map(|c| c.name.as_str()).collect();
            if names != cameras.iter().map(String::as_str).collect::<Vec<_>>() {
                bail!("cameras {names:?} do not match the policy's cameras {cameras:?} (same names, same order)");
            }
            if !std::io::stdin().is_terminal() {
                bail!("deploy on a real rig needs the operator's keyboard: run it in a terminal");
            }
            #[cfg(target_os = "linux")]
            {
                let cams = robot::camera::v4l2::V4l2Cameras::open(&list.camera, dyn_clock.clone())?;
                let left = robot::transport::socketcan::SocketCanTransport::open(
                    &args.left_can,
                    dyn_clock.clone(),
                )?;
                let right = robot::transport::socketcan::SocketCanTransport::open(
                    &args.right_can,
                    dyn_clock.clone(),
                )?;
                let mut rig = PiperRig::new(
                    RigConfig::default(),
                    Box::new(left),
                    Box::new(right),
                    dyn_clock,
                );
                let mut env = Hardware::new(clock, cams, &args.task_label);
                let mut op = robot::operator::KeyboardOperator::terminal()?;
                eprintln!("{}", robot::operator::KeyboardOperator::help());
                let mut lp = Loop::new(cfg, Some(deployed), Box::new(sink), false);
                lp.set_status(Box::new(runtime::status::TerminalStatus::default()));
                episodes(&mut lp, &mut env, &mut rig, &mut op, true)?;
                lp.finish()?;
            }
            #[cfg(not(target_os = "linux"))]
            {
                let _ = (clock, dyn_clock, deployed, sink);
                bail!("the piper rig needs Linux (SocketCAN and V4L2)");
            }
        }
    }
    Ok(())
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
