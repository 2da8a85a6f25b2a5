//! `autointervene sim demo`: the whole method on the simulated rig, one command. Wiring only:
//! every stage is one of the command line's own commands (`sim demos`, `adapt plan`, `train`,
//! `memory build --policy`, `calibrate --policy`, `sim eval`, `segments extract`), parsed and
//! run in this process, each writing its output into the demo's folder; a stage whose output
//! exists is not run again, so an interrupted demo resumes where it stopped.
//!
//! Per task (DIR/TASK):
//! * `demos/` — 30 training and 6 calibration demonstrations of the scripted expert (nominal
//!   layouts); `extra-demos/` — 10 more (other layouts) for "Additional Full Data";
//! * `r0/` — Initial: manifest, policy (trained from scratch), memory (its encoder over the
//!   training demonstrations), thresholds (its encoder over the calibration set), `eval/`
//!   (unassisted success on the deployment distribution: per episode one of the task's
//!   perturbations or none), `collect-autointervene/` and `collect-human/` (rollouts under
//!   the monitor or the "Human" observer until five succeed with an intervention) and their
//!   `segments-*`;
//! * `autointervene-rK/`, `human-rK/` — round K of each intervention method: the manifest
//!   D(K) = D(K-1) + segments with lambda_mix = 2/3, the policy fine-tuned from round K-1's,
//!   the memory rebuilt with the new encoder over the demonstrations and every retained
//!   segment, recalibration on the fixed calibration set, evaluation, and (before the last
//!   round) the next collection;
//! * `additional-full-data/` — the initial policy fine-tuned on the 40 demonstrations for as
//!   many steps as the intervention rounds together (`--additional-from-scratch`: trained
//!   from scratch as Initial);
//! * `results.json`, `results.md` — the table: success with 95% Wilson intervals and the
//!   recorded control-data time (demonstrations for Initial and Additional Full Data, the
//!   cumulative retained operator-control time for the intervention methods).

use anyhow::{bail, Context as _, Result};
use clap::Args;
use runtime::metrics::Rate;
use serde::{Deserialize, Serialize};
use sim::TaskKind;
use std::path::{Path, PathBuf};

/// `sim demo`
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Task (default potato_transfer); see --all-tasks.
    #[arg(long, default_value = "potato_transfer")]
    pub task: String,
    /// Every task, one after the other (overrides --task).
    #[arg(long)]
    pub all_tasks: bool,
    /// The policy head: act, diffusion or flow_matching.
    #[arg(long, default_value = "act")]
    pub head: String,
    /// Adaptation rounds after the initial policy (2: R0..R2; 3 adds R3).
    #[arg(long, default_value_t = 2)]
    pub rounds: u32,
    /// Unassisted evaluation rollouts per policy.
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Successful rollouts with an intervention retained per round.
    #[arg(long)]
    pub collect: Option<u64>,
    /// The most collection rollouts per round.
    #[arg(long)]
    pub max_collect: Option<u64>,
    /// Training demonstrations (D(0)).
    #[arg(long)]
    pub demos: Option<u64>,
    /// Calibration demonstrations (D_cal).
    #[arg(long)]
    pub calibration: Option<u64>,
    /// Additional full demonstrations for the "Additional Full Data" baseline.
    #[arg(long)]
    pub extra: Option<u64>,
    /// Optimiser steps of a policy trained from scratch (default 8000; 4000 with the small
    /// CNN).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Optimiser steps of a round's fine-tuning.
    #[arg(long)]
    pub finetune_steps: Option<u64>,
    /// The policies' observation backbone (`train --backbone`): efficientnet-lite0
    /// (ImageNet-pretrained, frozen, the default) or small-cnn (trained from scratch).
    #[arg(long)]
    pub backbone: Option<String>,
    /// With the pretrained backbone: the stride of the map the policies' tokens come from
    /// (`train --token-stride`, 16 or 32).
    #[arg(long)]
    pub token_stride: Option<u64>,
    /// Network input size HxW (default 96x128, the cameras' own size; 48x64 with the small
    /// CNN).
    #[arg(long)]
    pub image: Option<String>,
    /// Transformer width of the networks trained from scratch (`train --d-model`; default 128,
    /// 64 with the small CNN).
    #[arg(long)]
    pub d_model: Option<u64>,
    /// Their transformer feed-forward width (`train --ff`; default 512, 256 with the small CNN).
    #[arg(long)]
    pub ff: Option<u64>,
    /// Their transformer blocks per stack (`train --layers`; default 1).
    #[arg(long)]
    pub layers: Option<u64>,
    /// Random image shift of the training augmentation, pixels (default 2; the small CNN only:
    /// the pretrained backbone's maps are cached, so its runs have none).
    #[arg(long)]
    pub augment_shift: Option<u64>,
    /// Peak learning rate of every training, from scratch and fine-tuning (`train --lr`;
    /// default 1e-3: the 160 k-parameter ACT at 3e-4, ACT's own default, ended 4000 steps at
    /// a training loss of 0.111 and succeeded in 4 of 80 nominal episodes; at 1e-3, 0.075 and
    /// 11 of 80).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Camera size WxH of the simulated cameras (default 128x96).
    #[arg(long)]
    pub cameras: Option<String>,
    /// Leave out the "Human" baseline.
    #[arg(long)]
    pub no_human: bool,
    /// Leave out "Additional Full Data".
    #[arg(long)]
    pub no_additional: bool,
    /// Train "Additional Full Data" from scratch for --steps (as Initial) instead of
    /// fine-tuning the initial policy on the 40 demonstrations for as many steps as the
    /// intervention rounds together.
    #[arg(long)]
    pub additional_from_scratch: bool,
    /// Episode time limit, seconds (default: the task's, 60 s Transfer, 90 s the others).
    #[arg(long)]
    pub time_limit_s: Option<f64>,
    /// Time limit of the unassisted evaluations, seconds (default: the task's, 30 s for
    /// Transfer, whose unassisted successes took 11-17 s, 22 of 23 in four earlier evaluation
    /// sets, one 36 s, while a failure runs to the limit; 90 s, the episode's, for Plant
    /// Sorting and Lidded Box Packing, whose expert runs take 40 s and more; never more than
    /// the episode's limit. The collections, where the operator's recoveries take longer,
    /// keep the episode time limit).
    #[arg(long)]
    pub eval_time_limit_s: Option<f64>,
    /// A few-minute run of every stage at toy sizes (CI): 3+2 demonstrations, 1 extra, 48x64
    /// cameras, 24x32 network input, 40 training steps, 2 evaluation rollouts, 30 s episodes,
    /// one round.
    #[arg(long)]
    pub quick: bool,
    /// Evaluation episodes run at once (`sim eval --jobs`; default: one per core). Results do
    /// not depend on it (each episode gets a fresh rig and its own noise seed), so it is not
    /// part of the plan and may change when resuming.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Base seed of layouts, perturbations and training.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Deployment config (the engine's tables and [runtime]); default: the paper's values
    /// (`examples/sim.toml`, embedded) with the task's time limit.
    #[arg(long, value_name = "CFG")]
    pub config: Option<PathBuf>,
    /// The output folder (resumed when it holds an earlier run's stages).
    #[arg(long, value_name = "DIR", default_value = "out/sim-demo")]
    pub out: PathBuf,
}

/// The paper's monitor, schedule and calibration for the simulated rig.
pub const DEFAULT_CONFIG: &str = include_str!("../../examples/sim.toml");

fn old_backbone() -> String {
    "small-cnn".into()
}
fn old_shift() -> u64 {
    4
}
fn old_d_model() -> u64 {
    128
}
fn old_ff() -> u64 {
    512
}
fn old_layers() -> u64 {
    2
}

/// Resolved sizes.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Plan {
    head: String,
    rounds: u32,
    episodes: u64,
    collect: u64,
    max_collect: u64,
    demos: u64,
    calibration: u64,
    extra: u64,
    steps: u64,
    finetune_steps: u64,
    image: String,
    /// The observation backbone (plans written before it existed: the small CNN).
    #[serde(default = "old_backbone")]
    backbone: String,
    /// The pretrained backbone's token stride (`None`: train's default).
    #[serde(default)]
    token_stride: Option<u64>,
    /// Training augmentation shift (pixels); plans written before it existed used 4.
    #[serde(default = "old_shift")]
    augment_shift: u64,
    /// Transformer sizes of the networks trained from scratch; plans written before these
    /// existed used 128, 512 and 2 blocks.
    #[serde(default = "old_d_model")]
    d_model: u64,
    #[serde(default = "old_ff")]
    ff: u64,
    #[serde(default = "old_layers")]
    layers: u64,
    /// Peak learning rate of every training (plans written before it existed: the head's
    /// default, 3e-4 for ACT).
    #[serde(default)]
    lr: Option<f64>,
    width: usize,
    height: usize,
    seed: u64,
    human: bool,
    additional: bool,
    /// Episode time limit, seconds (default: the task's).
    time_limit_s: Option<f64>,
    /// The unassisted evaluations' time limit as given (`None`: each task's,
    /// `TaskKind::eval_time_limit_s`, within the episode's limit; until 2026-12-24 the
    /// default was 30 s for every task, which no Lidded Box Packing run fits in).
    #[serde(default)]
    eval_time_limit_s: Option<f64>,
    /// Additional Full Data fine-tunes the initial policy on the 40 demonstrations for the
    /// intervention rounds' steps together (`rounds * finetune_steps`), the training budget
    /// of the last intervention round on top of R0; plans written before it existed trained
    /// it from scratch for `steps`.
    #[serde(default)]
    additional_finetune: bool,
}

impl Plan {
    fn new(a: &DemoArgs) -> Result<Plan> {
        let q = a.quick;
        let pick =
            |v: Option<u64>, quick: u64, full: u64| v.unwrap_or(if q { quick } else { full });
        let cameras = a
            .cameras
            .clone()
            .unwrap_or_else(|| if q { "64x48" } else { "128x96" }.into());
        let (w, h) = cameras
            .split_once('x')
            .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
            .with_context(|| format!("--cameras {cameras:?}: expected WxH, e.g. 320x240"))?;
        let backbone = match &a.backbone {
            Some(b) => training::Backbone::parse(b).with_context(|| {
                format!("--backbone {b:?}: expected efficientnet-lite0 or small-cnn")
            })?,
            None => training::Backbone::EfficientnetLite0,
        };
        let small = backbone == training::Backbone::SmallCnn;
        let p = Plan {
            head: a.head.clone(),
            rounds: if q && a.rounds == 2 { 1 } else { a.rounds },
            episodes: pick(a.episodes, 2, 25),
            collect: pick(a.collect, 1, 5),
            max_collect: pick(a.max_collect, 3, 20),
            demos: pick(a.demos, 3, 30),
            calibration: pick(a.calibration, 2, 6),
            extra: pick(a.extra, 1, 10),
            // The pretrained backbone's default (2026-12-24, docs/results.md "A pretrained,
            // frozen encoder"): 96x128 input, tokens from the stride-32 map, an 802 k-value
            // ACT head (d_model 128, feed-forward 512, one encoder and one decoder block) for
            // 8000 steps, 600 per round: 9 of 40 nominal successes on the development
            // episodes, against 2 of 20 for the old 160 k head at 4000 steps and 4 of 40 for it
            // at 20000; two blocks each gave 13 of 40 at twice the training time. The small
            // CNN keeps its sizes (48x64, d_model 64, ff 256, 4000 steps): the 30-minute
            // default until 2026-12-24.
            steps: pick(a.steps, 40, if small { 4000 } else { 8000 }),
            finetune_steps: pick(a.finetune_steps, 20, 600),
            image: a.image.clone().unwrap_or_else(|| {
                match (q, small) {
                    (true, true) => "24x32",
                    (true, false) => "48x64",
                    (false, true) => "48x64",
                    (false, false) => "96x128",
                }
                .into()
            }),
            backbone: backbone.name().into(),
            token_stride: a.token_stride,
            augment_shift: pick(a.augment_shift, 1, 2),
            d_model: pick(a.d_model, 32, if small { 64 } else { 128 }),
            ff: pick(a.ff, 64, if small { 256 } else { 512 }),
            layers: pick(a.layers, 1, 1),
            lr: Some(a.lr.unwrap_or(1e-3)),
            width: w,
            height: h,
            seed: a.seed,
            human: !a.no_human,
            additional: !a.no_additional,
            time_limit_s: a.time_limit_s.or(if q { Some(30.0) } else { None }),
            // None: each task's own (`TaskKind::eval_time_limit_s`, within the episode's).
            eval_time_limit_s: a.eval_time_limit_s,
            additional_finetune: !a.additional_from_scratch,
        };
        if let Some(lr) = p.lr {
            if !(lr.is_finite() && lr > 0.0) {
                bail!("--lr {lr}: must be a positive number");
            }
        }
        if let Some(t) = p.eval_time_limit_s {
            if !(t.is_finite() && t > 0.0) {
                bail!("--eval-time-limit-s {t}: must be a positive number of seconds");
            }
        }
        if p.rounds == 0 {
            bail!("--rounds must be at least 1");
        }
        if p.episodes == 0 || p.demos == 0 || p.calibration == 0 {
            bail!("--episodes, --demos and --calibration must be at least 1");
        }
        Ok(p)
    }
}

/// One row of the results table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    /// Task name.
    pub task: String,
    /// `Initial`, `AutoIntervene`, `Human`, `Additional Full Data`.
    pub method: String,
    /// `R0`, `R1`, ... (Additional Full Data: `-`).
    pub round: String,
    /// Unassisted success on the deployment distribution.
    pub success: Rate,
    /// Success per drawn perturbation.
    pub by_perturbation: std::collections::BTreeMap<String, Rate>,
    /// Recorded control-data time, seconds: the demonstrations' for Initial and Additional
    /// Full Data; the cumulative retained operator-control time for the intervention methods.
    pub control_data_s: f64,
    /// The evaluated policy package.
    pub policy: String,
    /// Mean fraction of steps under operator authority in the evaluation (0 for unassisted
    /// rollouts but for faults).
    pub operator_fraction: f64,
    /// Mean seconds under operator authority per evaluation rollout.
    pub operator_s: f64,
}

/// DIR/results.json.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Results {
    /// The command line that made it.
    pub command: String,
    /// Sizes and seeds.
    plan: Plan,
    /// The rows.
    pub rows: Vec<Row>,
}

/// Where the run is: stages started so far, the plan's count, when the run began, and the
/// estimate of the time left.
static STAGES_SEEN: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static STAGES_PLANNED: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static RUN_START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
static PROGRESS: std::sync::Mutex<Progress> = std::sync::Mutex::new(Progress::new());

/// The stages a plan runs per task: demonstrations and their manifest; R0's training, memory,
/// calibration and evaluation; per round and method a collection, its segments, an adaptation
/// plan and the same four; Additional Full Data's demonstrations, manifest and four.
fn planned_stages(p: &Plan) -> usize {
    let methods = 1 + usize::from(p.human);
    2 + 4 + methods * p.rounds as usize * 7 + if p.additional { 6 } else { 0 }
}

/// What a stage costs in the estimate of the time left: training steps, evaluation episodes,
/// demonstration episodes, or (collections, whose length depends on when they reach enough
/// successes, and the short stages) one unit per stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cost {
    TrainSteps,
    EvalEpisodes,
    DemoEpisodes,
    Collection,
    Short,
}

impl Cost {
    const ALL: [Cost; 5] = [
        Cost::TrainSteps,
        Cost::EvalEpisodes,
        Cost::DemoEpisodes,
        Cost::Collection,
        Cost::Short,
    ];

    /// The kind and size of the stage whose command is `argv`.
    fn of(argv: &[String]) -> (Cost, f64) {
        let value = |flag: &str| {
            argv.iter()
                .position(|a| a == flag)
                .and_then(|i| argv.get(i + 1))
                .and_then(|v| v.parse::<f64>().ok())
                .unwrap_or(0.0)
        };
        match (
            argv.first().map(String::as_str),
            argv.get(1).map(String::as_str),
        ) {
            (Some("train"), _) => (Cost::TrainSteps, value("--steps")),
            (Some("sim"), Some("eval")) if argv.iter().any(|a| a == "--until") => {
                (Cost::Collection, 1.0)
            }
            (Some("sim"), Some("eval")) => (Cost::EvalEpisodes, value("--episodes")),
            (Some("sim"), Some("demos")) => (
                Cost::DemoEpisodes,
                value("--episodes") + value("--calibration"),
            ),
            _ => (Cost::Short, 1.0),
        }
    }

    /// Its slot in [`Progress`]'s arrays (the order of [`Cost::ALL`]).
    fn index(self) -> usize {
        self as usize
    }
}

/// The run's planned sizes per [`Cost`], what has run (with its seconds) and what was found
/// done earlier; the time left is each kind's units still to run at the seconds per unit
/// measured in this run.
struct Progress {
    planned: [f64; 5],
    ran: [f64; 5],
    seconds: [f64; 5],
    skipped: [f64; 5],
}

impl Progress {
    const fn new() -> Progress {
        Progress {
            planned: [0.0; 5],
            ran: [0.0; 5],
            seconds: [0.0; 5],
            skipped: [0.0; 5],
        }
    }

    /// The sizes of `tasks` runs of `p`, stage by stage as [`Task::run`] runs them.
    fn plan(p: &Plan, tasks: usize) -> Progress {
        let methods = 1 + u64::from(p.human);
        let rounds = u64::from(p.rounds);
        let policies = 1 + methods * rounds + u64::from(p.additional);
        let additional_steps = match (p.additional, p.additional_finetune) {
            (false, _) => 0,
            (true, true) => rounds * p.finetune_steps,
            (true, false) => p.steps,
        };
        let train = p.steps + methods * rounds * p.finetune_steps + additional_steps;
        let demos = p.demos + p.calibration + if p.additional { p.extra } else { 0 };
        let collections = methods * rounds;
        let stages = planned_stages(p) as u64;
        let short = stages - policies * 2 - collections - 1 - u64::from(p.additional);
        let mut out = Progress::new();
        for (cost, units) in [
            (Cost::TrainSteps, train),
            (Cost::EvalEpisodes, policies * p.episodes),
            (Cost::DemoEpisodes, demos),
            (Cost::Collection, collections),
            (Cost::Short, short),
        ] {
            out.planned[cost.index()] = (units * tasks as u64) as f64;
        }
        out
    }

    /// Seconds left, once every kind with units left has been timed in this run.
    fn left(&self) -> Option<f64> {
        let mut total = 0.0;
        for i in 0..5 {
            let todo = (self.planned[i] - self.ran[i] - self.skipped[i]).max(0.0);
            if todo == 0.0 {
                continue;
            }
            if self.ran[i] == 0.0 {
                return None;
            }
            total += todo * self.seconds[i] / self.ran[i];
        }
        Some(total)
    }

    /// "ETA m:ss", or what the estimate still waits for.
    fn eta(&self) -> String {
        match self.left() {
            Some(s) => format!("ETA {}", minutes(std::time::Duration::from_secs_f64(s))),
            None => {
                let waits: Vec<&str> = Cost::ALL
                    .iter()
                    .filter(|c| {
                        let i = c.index();
                        self.ran[i] == 0.0 && self.planned[i] - self.skipped[i] > 0.0
                    })
                    .map(|c| match c {
                        Cost::TrainSteps => "a training",
                        Cost::EvalEpisodes => "an evaluation",
                        Cost::DemoEpisodes => "the demonstrations",
                        Cost::Collection => "a collection",
                        Cost::Short => "a short stage",
                    })
                    .collect();
                format!("ETA once {} has run", waits.join(" and "))
            }
        }
    }
}

fn minutes(d: std::time::Duration) -> String {
    let s = d.as_secs();
    format!("{}:{:02}", s / 60, s % 60)
}

/// Runs one stage's command unless `done` exists, with the run's progress in the log (one line
/// at its start and one at its end, with its duration and the estimate of the time left).
fn stage(name: &str, done: &Path, argv: Vec<String>) -> Result<()> {
    use std::sync::atomic::Ordering;
    let k = STAGES_SEEN.fetch_add(1, Ordering::Relaxed) + 1;
    let n = STAGES_PLANNED.load(Ordering::Relaxed).max(k);
    let start = *RUN_START.get_or_init(std::time::Instant::now);
    let (cost, units) = Cost::of(&argv);
    let progress = || {
        PROGRESS
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    };
    if done.exists() {
        progress().skipped[cost.index()] += units;
        tracing::info!(
            "stage {k} of {n}: [{name}] done earlier ({})",
            done.display()
        );
        return Ok(());
    }
    tracing::info!(
        "stage {k} of {n}: [{name}] (run time {}) autointervene {}",
        minutes(start.elapsed()),
        argv.join(" ")
    );
    let t = std::time::Instant::now();
    crate::dispatch(&argv).with_context(|| format!("stage {name}"))?;
    let eta = {
        let mut p = progress();
        p.ran[cost.index()] += units;
        p.seconds[cost.index()] += t.elapsed().as_secs_f64();
        p.eta()
    };
    tracing::info!(
        "stage {k} of {n}: [{name}] finished in {} (run time {}, {eta})",
        minutes(t.elapsed()),
        minutes(start.elapsed())
    );
    Ok(())
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Seconds of recorded steps in the recordings under `dirs` (30 Hz steps).
fn recorded_seconds(dirs: &[PathBuf]) -> Result<f64> {
    let mut steps = 0u64;
    for p in runtime::recording::expand_paths(dirs)? {
        let rec = runtime::recording::Recording::open(&p)?;
        steps += rec.steps.len() as u64;
    }
    Ok(steps as f64 / 30.0)
}

struct Task<'a> {
    plan: &'a Plan,
    task: TaskKind,
    dir: PathBuf,
    /// The engine's tables (memory, calibrate).
    engine: PathBuf,
    /// The engine's tables and [runtime] (demonstrations, collections).
    deploy: PathBuf,
    /// `deploy` with the cameras captured on demand and the evaluations' time limit (the
    /// unassisted evaluations).
    eval: PathBuf,
    /// `deploy` with the cameras captured at the operator's steps and on demand (the
    /// collections).
    collect: PathBuf,
    /// `sim eval --jobs` of the evaluations and collections.
    jobs: usize,
}

impl Task<'_> {
    fn scene(&self) -> Vec<String> {
        vec![
            "--task".into(),
            self.task.name().into(),
            "--seed".into(),
            self.plan.seed.to_string(),
            "--width".into(),
            self.plan.width.to_string(),
            "--height".into(),
            self.plan.height.to_string(),
        ]
    }

    /// Demonstrations into `dir` (train and calibration), marked done by `dir/DONE`.
    fn demos(&self, name: &str, dir: &Path, train: u64, cal: u64, first: u64) -> Result<()> {
        let done = dir.join("DONE");
        if !done.exists() && dir.exists() {
            // An interrupted recording: the expert is deterministic, so it is recorded anew.
            std::fs::remove_dir_all(dir)
                .with_context(|| format!("removing the incomplete {}", dir.display()))?;
        }
        let mut argv = vec!["sim".into(), "demos".into()];
        argv.extend(self.scene());
        argv.extend([
            "--episodes".into(),
            train.to_string(),
            "--first-episode".into(),
            first.to_string(),
            "--calibration".into(),
            cal.to_string(),
            "--config".into(),
            s(&self.deploy),
            "--out".into(),
            s(dir),
            "--jobs".into(),
            self.jobs.to_string(),
        ]);
        stage(name, &done, argv)?;
        if !done.exists() {
            std::fs::write(&done, b"")?;
        }
        Ok(())
    }

    /// Train (from scratch for `steps`, or from `init` for `finetune_steps`, unless `steps`
    /// says otherwise), memory, calibration, evaluation in `dir`.
    fn policy(
        &self,
        name: &str,
        dir: &Path,
        manifest: &Path,
        init: Option<&Path>,
        steps: Option<u64>,
        memory_inputs: &[PathBuf],
    ) -> Result<()> {
        let p = self.plan;
        let pkg = dir.join("policy");
        let mut argv: Vec<String> = vec![
            "train".into(),
            "--head".into(),
            p.head.clone(),
            "--manifest".into(),
            s(manifest),
            "--out".into(),
            s(&pkg),
            "--seed".into(),
            p.seed.to_string(),
            "--image".into(),
            p.image.clone(),
            "--augment-shift".into(),
            p.augment_shift.to_string(),
            // The stages run one at a time, so the cores are the training's alone.
            "--spin-wait".into(),
            "--steps".into(),
            steps
                .unwrap_or(if init.is_some() {
                    p.finetune_steps
                } else {
                    p.steps
                })
                .to_string(),
        ];
        if let Some(lr) = p.lr {
            argv.extend(["--lr".into(), lr.to_string()]);
        }
        if let (None, Some(t)) = (init, p.token_stride) {
            argv.extend(["--token-stride".into(), t.to_string()]);
        }
        match init {
            Some(i) => argv.extend(["--init".into(), s(i)]),
            None => argv.extend([
                "--backbone".into(),
                p.backbone.clone(),
                "--d-model".into(),
                p.d_model.to_string(),
                "--ff".into(),
                p.ff.to_string(),
                "--layers".into(),
                p.layers.to_string(),
            ]),
        }
        stage(&format!("{name} train"), &pkg, argv)?;
        let mem = dir.join("memory.aimem");
        let mut argv: Vec<String> = vec![
            "memory".into(),
            "build".into(),
            "--config".into(),
            s(&self.engine),
            "--policy".into(),
            s(&pkg),
            "--out".into(),
            s(&mem),
        ];
        argv.extend(memory_inputs.iter().map(|p| s(p)));
        stage(&format!("{name} memory"), &mem, argv)?;
        let th = dir.join("thresholds.json");
        stage(
            &format!("{name} calibrate"),
            &th,
            vec![
                "calibrate".into(),
                "--backend".into(),
                "cpu".into(),
                "--config".into(),
                s(&self.engine),
                "--policy".into(),
                s(&pkg),
                "--memory".into(),
                s(&mem),
                "--out".into(),
                s(&th),
                s(&self.dir.join("demos/calibration")),
            ],
        )?;
        self.rollouts(&format!("{name} eval"), dir, "eval", "none", None)
    }

    /// `sim eval` of `dir`'s policy into `dir/sub`.
    fn rollouts(
        &self,
        name: &str,
        dir: &Path,
        sub: &str,
        monitor: &str,
        until: Option<u64>,
    ) -> Result<()> {
        let p = self.plan;
        let out = dir.join(sub);
        let mut argv = vec!["sim".into(), "eval".into()];
        argv.extend(self.scene());
        argv.extend([
            "--perturbation".into(),
            "random".into(),
            "--policy".into(),
            s(&dir.join("policy")),
            "--memory".into(),
            s(&dir.join("memory.aimem")),
            "--thresholds".into(),
            s(&dir.join("thresholds.json")),
            "--config".into(),
            // The evaluations count outcomes and keep no frames for anything after them, so
            // their cameras render only for the proposals (the same rollouts, several times
            // faster); the collections feed segments, training and the memory, which need
            // every frame of the operator's steps (and no others).
            s(if until.is_some() {
                &self.collect
            } else {
                &self.eval
            }),
            "--monitor".into(),
            monitor.into(),
            "--out".into(),
            s(&out),
        ]);
        match until {
            Some(k) => argv.extend([
                "--episodes".into(),
                p.max_collect.to_string(),
                "--until".into(),
                k.to_string(),
                // Collection layouts differ from the evaluation ones.
                "--first-episode".into(),
                (evaluation::EVAL_EPISODES + 100_000).to_string(),
            ]),
            None => argv.extend(["--episodes".into(), p.episodes.to_string()]),
        }
        argv.extend(["--jobs".into(), self.jobs.to_string()]);
        // `sim eval` resumes by itself; its summary marks it complete.
        stage(name, &out.join("summary.json"), argv)
    }

    /// Collects with `monitor` from `dir`'s policy and cuts the segments into `segs`.
    fn collect(&self, name: &str, dir: &Path, monitor: &str, segs: &Path) -> Result<()> {
        let sub = format!("collect-{monitor}");
        self.rollouts(
            &format!("{name} collect"),
            dir,
            &sub,
            monitor,
            Some(self.plan.collect),
        )?;
        let done = segs.join("DONE");
        if !done.exists() && segs.exists() {
            std::fs::remove_dir_all(segs)?;
        }
        stage(
            &format!("{name} segments"),
            &done,
            vec![
                "segments".into(),
                "extract".into(),
                "--out".into(),
                s(segs),
                s(&dir.join(&sub)),
            ],
        )?;
        if !done.exists() {
            std::fs::create_dir_all(segs)?;
            std::fs::write(&done, b"")?;
        }
        Ok(())
    }

    fn row(&self, method: &str, round: &str, dir: &Path, control_data_s: f64) -> Result<Row> {
        let sum = evaluation::EvalSummary::load(&dir.join("eval/summary.json"))?;
        Ok(Row {
            task: self.task.name().into(),
            method: method.into(),
            round: round.into(),
            success: sum.success,
            by_perturbation: sum.by_perturbation,
            control_data_s,
            policy: s(&dir.join("policy")),
            operator_fraction: sum.operator_fraction,
            operator_s: sum.operator_s,
        })
    }

    fn run(&self) -> Result<Vec<Row>> {
        let p = self.plan;
        let d = &self.dir;
        let demos = d.join("demos");
        self.demos("demos", &demos, p.demos, p.calibration, 0)?;
        let train = demos.join("train");
        let demo_s = recorded_seconds(std::slice::from_ref(&train))?;
        let mut rows = Vec::new();

        // R0: the initial policy.
        let r0 = d.join("r0");
        std::fs::create_dir_all(&r0)?;
        let m0 = r0.join("manifest.json");
        stage(
            "R0 plan",
            &m0,
            vec![
                "adapt".into(),
                "plan".into(),
                "--out".into(),
                s(&m0),
                "--base".into(),
                s(&train),
            ],
        )?;
        self.policy("R0", &r0, &m0, None, None, std::slice::from_ref(&train))?;
        rows.push(self.row("Initial", "R0", &r0, demo_s)?);

        let mut methods = vec![("autointervene", "AutoIntervene")];
        if p.human {
            methods.push(("human", "Human"));
        }
        for (monitor, label) in methods {
            let mut prev = r0.clone();
            let mut manifest = m0.clone();
            let mut memory_inputs = vec![train.clone()];
            let mut segments: Vec<PathBuf> = Vec::new();
            for k in 1..=p.rounds {
                let name = format!("{label} R{k}");
                let segs = prev.join(format!("segments-{monitor}"));
                self.collect(&format!("{label} R{}", k - 1), &prev, monitor, &segs)?;
                let have = runtime::recording::expand_paths(std::slice::from_ref(&segs))
                    .is_ok_and(|v| !v.is_empty());
                if have {
                    segments.push(segs.clone());
                    memory_inputs.push(segs.clone());
                } else {
                    tracing::warn!(
                        "{label} R{}: no successful rollout with an intervention in {} \
                         rollouts: round {k} trains on the previous round's data alone",
                        k - 1,
                        p.max_collect
                    );
                }
                let dir = d.join(format!("{monitor}-r{k}"));
                std::fs::create_dir_all(&dir)?;
                let m = dir.join("manifest.json");
                let mut argv: Vec<String> = vec![
                    "adapt".into(),
                    "plan".into(),
                    "--out".into(),
                    s(&m),
                    "--previous".into(),
                    s(&manifest),
                ];
                if have {
                    argv.extend(["--segments".into(), s(&segs)]);
                }
                stage(&format!("{name} plan"), &m, argv)?;
                self.policy(
                    &name,
                    &dir,
                    &m,
                    Some(&prev.join("policy")),
                    None,
                    &memory_inputs,
                )?;
                rows.push(self.row(label, &format!("R{k}"), &dir, recorded_seconds(&segments)?)?);
                prev = dir;
                manifest = m;
            }
        }

        if p.additional {
            let extra = d.join("extra-demos");
            self.demos("extra demos", &extra, p.extra, 0, 300_000)?;
            let dir = d.join("additional-full-data");
            std::fs::create_dir_all(&dir)?;
            let m = dir.join("manifest.json");
            let extra_train = extra.join("train");
            stage(
                "Additional Full Data plan",
                &m,
                vec![
                    "adapt".into(),
                    "plan".into(),
                    "--out".into(),
                    s(&m),
                    "--base".into(),
                    s(&train),
                    s(&extra_train),
                ],
            )?;
            let inputs = [train.clone(), extra_train.clone()];
            let r0_policy = r0.join("policy");
            let (init, steps) = if p.additional_finetune {
                (
                    Some(r0_policy.as_path()),
                    Some(u64::from(p.rounds) * p.finetune_steps),
                )
            } else {
                (None, None)
            };
            self.policy("Additional Full Data", &dir, &m, init, steps, &inputs)?;
            rows.push(self.row(
                "Additional Full Data",
                "-",
                &dir,
                recorded_seconds(&inputs)?,
            )?);
        }
        Ok(rows)
    }
}

/// The results as a Markdown table.
pub fn markdown(rows: &[Row]) -> String {
    let mut out = String::from(
        "| task | method | round | success [95% Wilson] | by perturbation | control data (s) |\n\
         | --- | --- | --- | --- | --- | --- |\n",
    );
    for r in rows {
        let by: Vec<String> = r
            .by_perturbation
            .iter()
            .map(|(k, v)| format!("{k} {}/{}", v.successes, v.episodes))
            .collect();
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.1} |\n",
            r.task,
            r.method,
            r.round,
            r.success,
            by.join(", "),
            r.control_data_s
        ));
    }
    out
}

/// Runs `sim demo`.
pub fn run(a: DemoArgs) -> Result<()> {
    let plan = Plan::new(&a)?;
    let tasks: Vec<TaskKind> = if a.all_tasks {
        TaskKind::ALL.to_vec()
    } else {
        vec![TaskKind::from_name(&a.task).with_context(|| {
            let names: Vec<&str> = TaskKind::ALL.iter().map(|t| t.name()).collect();
            format!("unknown task {:?} (one of {})", a.task, names.join(", "))
        })?]
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    // The plan is part of the folder: resuming with other sizes would mix runs.
    let plan_path = a.out.join("plan.json");
    let plan_json = serde_json::to_string_pretty(&plan)?;
    match fileio::read_input_to_string(&plan_path) {
        Ok(old) if old != plan_json => bail!(
            "{} was made with other settings ({}); use another --out or the same settings",
            a.out.display(),
            plan_path.display()
        ),
        Ok(_) => tracing::info!("resuming {}", a.out.display()),
        Err(_) => crate::stage2::write_atomic(&plan_path, plan_json.as_bytes())?,
    }
    STAGES_PLANNED.store(
        planned_stages(&plan) * tasks.len(),
        std::sync::atomic::Ordering::Relaxed,
    );
    *PROGRESS
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner) = Progress::plan(&plan, tasks.len());
    RUN_START.get_or_init(std::time::Instant::now);
    let mut rows = Vec::new();
    for task in tasks {
        let dir = a.out.join(task.name());
        std::fs::create_dir_all(&dir)?;
        let (engine_cfg, deploy_cfg) = (dir.join("engine.toml"), dir.join("deploy.toml"));
        if !deploy_cfg.exists() {
            // The engine's commands (memory, calibrate) take the engine's tables only; the
            // rollouts take them with [runtime].
            let mut table: toml::Table = match &a.config {
                Some(p) => {
                    let text = fileio::read_input_to_string(p)
                        .with_context(|| format!("reading {}", p.display()))?;
                    text.parse()
                        .with_context(|| format!("{}: not TOML", p.display()))?
                }
                None => DEFAULT_CONFIG
                    .parse()
                    .context("the embedded examples/sim.toml")?,
            };
            let mut rt = match table.remove("runtime") {
                Some(toml::Value::Table(t)) => t,
                Some(_) => bail!("[runtime] must be a table"),
                None => toml::Table::new(),
            };
            crate::stage2::write_atomic(&engine_cfg, toml::to_string(&table)?.as_bytes())?;
            if a.config.is_none() {
                // Half the 40-step chunk per proposal (Diffusion Policy's 8 of 16), appended:
                // the newest proposal waits until the chunk in force has run 20 actions. In
                // the default "replace" mode every 5 Hz evaluation's proposal takes over when
                // it arrives, so only 6 actions of each chunk ever run, whatever
                // actions_per_chunk says; the policies trained here then stop for good where
                // the expert pauses: the chunk there holds still (or ramps the gripper) for
                // about 10 steps and moves after, so each 6-action prefix ends about where it
                // began and the next proposal repeats it. ACT at 8000 steps: 0/20 nominal
                // replaced, 10/20 appended (BENCHMARKS.md, training).
                rt.insert("actions_per_chunk".into(), toml::Value::Integer(20));
                rt.insert("chunk_mode".into(), toml::Value::String("append".into()));
            }
            if let Some(t) = plan.time_limit_s {
                rt.insert("time_limit_s".into(), toml::Value::Float(t));
            } else if a.config.is_none() {
                rt.insert(
                    "time_limit_s".into(),
                    toml::Value::Float(task.time_limit_s()),
                );
            }
            table.insert("runtime".into(), toml::Value::Table(rt));
            crate::stage2::write_atomic(&deploy_cfg, toml::to_string(&table)?.as_bytes())?;
        }
        // Written every time from deploy.toml (an output folder of an earlier version has none).
        let derived = |name: &str, capture: &str, limit: Option<f64>| -> Result<PathBuf> {
            let path = dir.join(name);
            let mut table: toml::Table = fileio::read_input_to_string(&deploy_cfg)
                .with_context(|| format!("reading {}", deploy_cfg.display()))?
                .parse()
                .with_context(|| format!("{}: not TOML", deploy_cfg.display()))?;
            match table
                .entry("runtime")
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            {
                toml::Value::Table(rt) => {
                    rt.insert("capture".into(), toml::Value::String(capture.into()));
                    if let Some(t) = limit {
                        rt.insert("time_limit_s".into(), toml::Value::Float(t));
                    }
                }
                _ => bail!("{}: [runtime] must be a table", deploy_cfg.display()),
            }
            crate::stage2::write_atomic(&path, toml::to_string(&table)?.as_bytes())?;
            Ok(path)
        };
        let eval_cfg = derived("eval.toml", "on_demand", Some(eval_limit(&plan, task)))?;
        let collect_cfg = derived("collect.toml", "operator_steps", None)?;
        let t = Task {
            plan: &plan,
            task,
            dir,
            engine: engine_cfg,
            deploy: deploy_cfg,
            eval: eval_cfg,
            collect: collect_cfg,
            jobs: a
                .jobs
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
        };
        rows.extend(t.run()?);
        write_results(&a, &plan, &rows)?;
    }
    println!("{}", markdown(&rows));
    Ok(())
}

/// The report's collection rows, from the recordings: per task, intervention method and round
/// `k`, the assisted rollouts of round `k - 1`'s policy whose segments trained round `k`
/// (`r0/collect-M` for R1, `M-r{k-1}/collect-M` after), with their success and operator time.
fn collection_rows(
    out: &Path,
    plan: &Plan,
    rows: &[Row],
) -> Result<Vec<runtime::report::SuccessRow>> {
    let mut tasks: Vec<&str> = Vec::new();
    for r in rows {
        if !tasks.contains(&r.task.as_str()) {
            tasks.push(&r.task);
        }
    }
    let mut found = Vec::new();
    for task in tasks {
        for (monitor, label) in [("autointervene", "AutoIntervene"), ("human", "Human")] {
            for k in 1..=plan.rounds {
                let from = if k == 1 {
                    "r0".to_string()
                } else {
                    format!("{monitor}-r{}", k - 1)
                };
                let dir = out.join(task).join(from).join(format!("collect-{monitor}"));
                let have = runtime::recording::expand_paths(std::slice::from_ref(&dir))
                    .is_ok_and(|v| !v.is_empty());
                if !have {
                    continue;
                }
                let row = runtime::report::SuccessRow::from_recordings(
                    label,
                    &format!("R{k}"),
                    &plan.head,
                    runtime::report::Condition::Mixed,
                    std::slice::from_ref(&dir),
                )
                .with_context(|| format!("the collection in {}", dir.display()))?;
                found.push(row);
            }
        }
    }
    Ok(found)
}

/// The time limit of `task`'s unassisted evaluations: the plan's, else the task's own within
/// the episode's limit.
fn eval_limit(p: &Plan, task: TaskKind) -> f64 {
    let episode = p.time_limit_s.unwrap_or_else(|| task.time_limit_s());
    p.eval_time_limit_s
        .unwrap_or_else(|| task.eval_time_limit_s().min(episode))
}

fn write_results(a: &DemoArgs, plan: &Plan, rows: &[Row]) -> Result<()> {
    let command = crate::stage2::command_line();
    let results = Results {
        command: command.clone(),
        plan: plan.clone(),
        rows: rows.to_vec(),
    };
    crate::stage2::write_atomic(
        &a.out.join("results.json"),
        serde_json::to_string_pretty(&results)?.as_bytes(),
    )?;
    let md = format!(
        "# AutoIntervene on the simulated rig\n\nCommand: `{command}`\n\nSuccess over unassisted \
         rollouts on the deployment distribution (per episode one of the task's perturbations \
         or none, equally likely, drawn from the seed), with 95% Wilson intervals.\n\n{}",
        markdown(rows)
    );
    crate::stage2::write_atomic(&a.out.join("results.md"), md.as_bytes())?;
    // The HTML report: the table and plots, and the timeline of the first collection rollout
    // with a whole handoff cycle.
    let collections: Vec<PathBuf> = rows
        .iter()
        .map(|r| a.out.join(&r.task).join("r0/collect-autointervene"))
        .filter(|d| d.is_dir())
        .collect();
    let rollout = if collections.is_empty() {
        None
    } else {
        runtime::report::choose_rollout(&collections).unwrap_or(None)
    };
    let report = runtime::report::Report {
        title: "AutoIntervene on the simulated rig".into(),
        command,
        seeds: vec![plan.seed],
        notes: vec![
            "Unassisted success on the deployment distribution (per episode one of the \
             task's perturbations or none, equally likely), 95% Wilson intervals."
                .into(),
        ],
        success: rows
            .iter()
            .map(|r| runtime::report::SuccessRow {
                method: r.method.clone(),
                round: if r.round == "-" {
                    "R0".into()
                } else {
                    r.round.clone()
                },
                head: plan.head.clone(),
                task: r.task.clone(),
                condition: runtime::report::Condition::Mixed,
                success: r.success,
                operator_time_fraction: r.operator_fraction,
                operator_time_s: r.operator_s,
                control_data_s: Some(r.control_data_s),
                by_perturbation: r.by_perturbation.clone(),
            })
            .collect(),
        collections: collection_rows(&a.out, plan, rows)?,
        rollouts: rollout
            .map(|path| runtime::report::RolloutRef { path, label: None })
            .into_iter()
            .collect(),
        ..Default::default()
    };
    runtime::report::write_html(&report, &a.out.join("report.html"))
        .context("writing the report")?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Plan {
        serde_json::from_value(serde_json::json!({
            "head": "act", "rounds": 2, "episodes": 25, "collect": 2, "max_collect": 12,
            "demos": 30, "calibration": 6, "extra": 10, "steps": 8000, "finetune_steps": 600,
            "image": "96x128", "width": 128, "height": 96, "seed": 0, "human": true,
            "additional": true, "additional_finetune": true
        }))
        .unwrap()
    }

    #[test]
    fn the_plan_counts_every_stage_and_its_size() {
        let p = plan();
        // Demonstrations + plan; R0's train, memory, calibrate, eval; 2 methods x 2 rounds of
        // collect, segments, plan and the four; extra demonstrations, plan and the four.
        assert_eq!(planned_stages(&p), 2 + 4 + 2 * 2 * 7 + 6);
        let g = Progress::plan(&p, 1);
        // Training steps: R0's 8000, four fine-tunes of 600, Additional Full Data's 2 x 600.
        assert_eq!(g.planned[Cost::TrainSteps.index()], 11_600.0);
        // Six evaluations of 25 episodes; 30 + 6 + 10 demonstrations; four collections.
        assert_eq!(g.planned[Cost::EvalEpisodes.index()], 150.0);
        assert_eq!(g.planned[Cost::DemoEpisodes.index()], 46.0);
        assert_eq!(g.planned[Cost::Collection.index()], 4.0);
        // The rest: R0's plan, memory, calibrate; per round segments, plan, memory,
        // calibrate; Additional Full Data's plan, memory, calibrate.
        assert_eq!(g.planned[Cost::Short.index()], (3 + 4 * 4 + 3) as f64);
        // Stage by stage: 2 of demonstrations, 6 trainings, 6 evaluations, the collections
        // and the short ones.
        let c = g.planned[Cost::Collection.index()] + g.planned[Cost::Short.index()];
        assert_eq!(2.0 + 6.0 + 6.0 + c, planned_stages(&p) as f64);
        assert_eq!(
            Progress::plan(&p, 3).planned[Cost::Collection.index()],
            12.0
        );
    }

    #[test]
    fn each_task_is_evaluated_within_its_own_time_limit() {
        let mut p = plan();
        // The defaults: Transfer's 30 s, Lidded Box Packing's and Plant Sorting's 90 s (their
        // expert runs take 40-50 s; 30 s, the default for every task until 2026-12-24, fits
        // none of them).
        assert_eq!(eval_limit(&p, TaskKind::Transfer), 30.0);
        assert_eq!(eval_limit(&p, TaskKind::LiddedBox), 90.0);
        assert_eq!(eval_limit(&p, TaskKind::PlantSorting), 90.0);
        // Never past the episode's limit (--quick's 30 s episodes).
        p.time_limit_s = Some(30.0);
        assert_eq!(eval_limit(&p, TaskKind::LiddedBox), 30.0);
        // --eval-time-limit-s wins.
        p.eval_time_limit_s = Some(45.0);
        assert_eq!(eval_limit(&p, TaskKind::Transfer), 45.0);
        assert_eq!(eval_limit(&p, TaskKind::LiddedBox), 45.0);
    }

    #[test]
    fn the_time_left_is_each_kind_still_to_run_at_its_measured_rate() {
        let argv = |s: &str| s.split(' ').map(String::from).collect::<Vec<_>>();
        assert_eq!(
            Cost::of(&argv("train --head act --steps 8000 --spin-wait")),
            (Cost::TrainSteps, 8000.0)
        );
        assert_eq!(
            Cost::of(&argv("sim eval --episodes 12 --until 2 --jobs 2")),
            (Cost::Collection, 1.0)
        );
        assert_eq!(
            Cost::of(&argv("sim eval --episodes 25 --jobs 2")),
            (Cost::EvalEpisodes, 25.0)
        );
        assert_eq!(
            Cost::of(&argv("sim demos --episodes 30 --calibration 6")),
            (Cost::DemoEpisodes, 36.0)
        );
        assert_eq!(Cost::of(&argv("memory build --out m")), (Cost::Short, 1.0));

        let mut g = Progress::plan(&plan(), 1);
        assert_eq!(g.left(), None);
        let mut ran = |c: Cost, units: f64, seconds: f64| {
            g.ran[c.index()] += units;
            g.seconds[c.index()] += seconds;
        };
        ran(Cost::DemoEpisodes, 36.0, 72.0);
        ran(Cost::Short, 1.0, 1.0);
        ran(Cost::TrainSteps, 8000.0, 800.0);
        ran(Cost::Short, 2.0, 2.0);
        ran(Cost::EvalEpisodes, 25.0, 50.0);
        assert_eq!(g.left(), None);
        assert_eq!(g.eta(), "ETA once a collection has run");
        g.ran[Cost::Collection.index()] += 1.0;
        g.seconds[Cost::Collection.index()] += 100.0;
        // 3600 steps at 0.1 s, 125 episodes at 2 s, 10 demonstrations at 2 s, 3 collections
        // at 100 s, 19 short stages at 1 s.
        assert_eq!(g.left(), Some(360.0 + 250.0 + 20.0 + 300.0 + 19.0));
        assert_eq!(g.eta(), "ETA 15:49");
        // What a resumed run finds done is not left to do.
        g.skipped[Cost::TrainSteps.index()] += 3600.0;
        assert_eq!(g.left(), Some(589.0));
    }
}
