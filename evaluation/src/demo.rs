//! `autointervene sim demo`: the whole method on the simulated rig. Every stage is a typed
//! call ([`Work`]): the demonstrations, an adaptation round's manifest, the memory and the
//! calibration through the new policy's encoder ([`crate::stages`]), a training
//! ([`training::train`]), an evaluation or a collection ([`crate::rollouts::evaluate`]) and
//! the segments of a collection; each writes its output into the demo's folder and, when it
//! finishes, a completion record (one JSON line in `DIR/stages.jsonl`: stage, kind, output,
//! seconds). A stage whose output exists is not run again, so an interrupted demo resumes
//! where it stopped.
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

use std::cell::RefCell;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _, Result};
use runtime::metrics::Rate;
use serde::{Deserialize, Serialize};
use sim::{PerturbationPlan, SimConfig, TaskKind};
use training::{Backbone, HeadKind, NetworkSize, TrainOptions};

use crate::open::{MonitorKind, WorkerSpec};
use crate::rollouts::Evaluation;
use crate::stages::{self, write_atomic};
use crate::EvalSummary;

/// What `sim demo` runs: the command line's options, unresolved (`None`: the default, which
/// depends on `quick` and the backbone; [`Plan::new`] resolves them).
#[derive(Debug, Clone, Default)]
pub struct DemoOptions {
    /// The tasks, one after the other.
    pub tasks: Vec<TaskKind>,
    /// The policy head: act, diffusion or flow_matching.
    pub head: String,
    /// Adaptation rounds after the initial policy.
    pub rounds: u32,
    /// Unassisted evaluation rollouts per policy.
    pub episodes: Option<u64>,
    /// Successful rollouts with an intervention retained per round.
    pub collect: Option<u64>,
    /// The most collection rollouts per round.
    pub max_collect: Option<u64>,
    /// Training demonstrations (D(0)).
    pub demos: Option<u64>,
    /// Calibration demonstrations.
    pub calibration: Option<u64>,
    /// Additional full demonstrations for "Additional Full Data".
    pub extra: Option<u64>,
    /// Optimiser steps of a policy trained from scratch.
    pub steps: Option<u64>,
    /// Optimiser steps of a round's fine-tuning.
    pub finetune_steps: Option<u64>,
    /// The observation backbone's name.
    pub backbone: Option<String>,
    /// The pretrained backbone's token stride.
    pub token_stride: Option<u64>,
    /// Network input size HxW.
    pub image: Option<String>,
    /// Transformer width.
    pub d_model: Option<u64>,
    /// Transformer feed-forward width.
    pub ff: Option<u64>,
    /// Transformer blocks per stack.
    pub layers: Option<u64>,
    /// Training image shift, pixels.
    pub augment_shift: Option<u64>,
    /// Peak learning rate of every training.
    pub lr: Option<f64>,
    /// Camera size WxH.
    pub cameras: Option<String>,
    /// Leave out the "Human" baseline.
    pub no_human: bool,
    /// Leave out "Additional Full Data".
    pub no_additional: bool,
    /// Train "Additional Full Data" from scratch.
    pub additional_from_scratch: bool,
    /// Episode time limit, seconds.
    pub time_limit_s: Option<f64>,
    /// Time limit of the unassisted evaluations, seconds.
    pub eval_time_limit_s: Option<f64>,
    /// Toy sizes of every stage.
    pub quick: bool,
    /// Evaluation episodes run at once (`None`: one per core).
    pub jobs: Option<usize>,
    /// Base seed of layouts, perturbations and training.
    pub seed: u64,
    /// Deployment config (`None`: [`DEFAULT_CONFIG`] with the task's time limit).
    pub config: Option<PathBuf>,
    /// The output folder.
    pub out: PathBuf,
    /// The command line, for the results and the report.
    pub command: String,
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
pub struct Plan {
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
    /// Resolves `a`'s defaults and checks the sizes.
    pub fn new(a: &DemoOptions) -> Result<Plan> {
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
            Some(b) => Backbone::parse(b).with_context(|| {
                format!("--backbone {b:?}: expected efficientnet-lite0 or small-cnn")
            })?,
            None => Backbone::EfficientnetLite0,
        };
        let small = backbone == Backbone::SmallCnn;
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
    pub plan: Plan,
    /// The rows.
    pub rows: Vec<Row>,
}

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

/// One stage's work, typed: what it reads, what it writes, how it is sized in the estimate of
/// the time left.
pub enum Work<'a> {
    /// Expert demonstrations.
    Demos(&'a stages::Demonstrations),
    /// An adaptation round's manifest.
    Plan(&'a stages::RoundPlan),
    /// A training.
    Train(&'a TrainOptions),
    /// A memory through the new policy's encoder.
    Memory(&'a stages::MemoryBuild),
    /// Thresholds through the new policy's encoder.
    Calibrate(&'a stages::Calibration),
    /// An evaluation (or, with `until`, a collection) of what the spec deploys.
    Eval(&'a Evaluation, &'a WorkerSpec),
    /// The segments of a collection.
    Segments(&'a stages::SegmentCut),
}

impl Work<'_> {
    /// Its kind, in the log and the completion record.
    pub fn kind(&self) -> &'static str {
        match self {
            Work::Demos(_) => "demos",
            Work::Plan(_) => "plan",
            Work::Train(_) => "train",
            Work::Memory(_) => "memory",
            Work::Calibrate(_) => "calibrate",
            Work::Eval(e, _) if e.until.is_some() => "collect",
            Work::Eval(..) => "eval",
            Work::Segments(_) => "segments",
        }
    }

    /// The kind and size of the stage in the estimate of the time left.
    fn cost(&self) -> (Cost, f64) {
        match self {
            Work::Train(o) => (Cost::TrainSteps, o.steps as f64),
            Work::Eval(e, _) if e.until.is_some() => (Cost::Collection, 1.0),
            Work::Eval(e, _) => (Cost::EvalEpisodes, e.episodes as f64),
            Work::Demos(d) => (Cost::DemoEpisodes, (d.train + d.calibration) as f64),
            _ => (Cost::Short, 1.0),
        }
    }

    /// What it does, in one line of the log.
    fn describe(&self) -> String {
        match self {
            Work::Demos(d) => format!(
                "{} + {} demonstrations from episode {} into {}",
                d.train,
                d.calibration,
                d.first_episode,
                d.out.display()
            ),
            Work::Plan(p) => format!("manifest {}", p.out.display()),
            Work::Train(o) => format!(
                "{} over {}, {} steps{} into {}",
                o.head,
                o.backbone,
                o.steps,
                match &o.init {
                    Some(i) => format!(" from {}", i.display()),
                    None => String::new(),
                },
                o.out.display()
            ),
            Work::Memory(m) => format!("memory {}", m.out.display()),
            Work::Calibrate(c) => format!("thresholds {}", c.out.display()),
            Work::Eval(e, s) => format!(
                "{} episodes{} of {} under {} into {}",
                e.episodes,
                match e.until {
                    Some(k) => format!(" (until {k} succeed with an intervention)"),
                    None => String::new(),
                },
                s.policy.display(),
                s.monitor.name(),
                e.out.display()
            ),
            Work::Segments(c) => format!("segments into {}", c.out.display()),
        }
    }

    /// Runs it.
    pub fn run(&self) -> Result<()> {
        match self {
            Work::Demos(d) => {
                let bar = crate::progress::bar(0, "{prefix} [{bar:30}] {pos}/{len} (ETA {eta})");
                stages::record_demonstrations(d, &|set, kept, wanted| {
                    bar.set_prefix(set.to_string());
                    bar.set_length(wanted);
                    bar.set_position(kept);
                })?;
                bar.finish_and_clear();
            }
            Work::Plan(p) => {
                stages::plan_round(p)?;
            }
            Work::Train(o) => {
                crate::progress::train(o)?;
            }
            Work::Memory(m) => {
                stages::build_memory(m, &mut |_, _| {})?;
            }
            Work::Calibrate(c) => {
                stages::calibrate(c, &mut |_, _| {})?;
            }
            Work::Eval(e, s) => {
                crate::progress::evaluate_shown(e, s)?;
            }
            Work::Segments(c) => {
                stages::extract_segments(c, &mut |_| Ok(()))?;
            }
        }
        Ok(())
    }
}

/// Where the run is: stages started so far, the plan's count, when the run began, the
/// estimate of the time left, and the folder of the completion records.
struct Runner {
    seen: usize,
    planned: usize,
    start: std::time::Instant,
    progress: Progress,
    out: PathBuf,
    /// The whole run's bar on a terminal: stages done of the plan's, the estimate of the time
    /// left.
    bar: indicatif::ProgressBar,
}

/// One finished stage, a line of `DIR/stages.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Completed {
    /// The stage's name (task and step).
    pub stage: String,
    /// Its kind ([`Work::kind`]).
    pub kind: String,
    /// What marks it done: its output, relative to the demo's folder.
    pub output: String,
    /// Seconds it ran.
    pub seconds: f64,
}

impl Runner {
    /// Runs `work` unless `done` exists, with the run's progress in the log (one line at its
    /// start and one at its end, with its duration and the estimate of the time left), and
    /// appends its completion record.
    fn stage(&mut self, task: TaskKind, name: &str, done: &Path, work: Work<'_>) -> Result<()> {
        self.seen += 1;
        let (k, n) = (self.seen, self.planned.max(self.seen));
        let (cost, units) = work.cost();
        self.bar.set_length(n as u64);
        self.bar.set_position(k as u64 - 1);
        self.bar.set_message(format!("[{name}]"));
        if done.exists() {
            self.progress.skipped[cost.index()] += units;
            self.bar.set_position(k as u64);
            tracing::info!(
                "stage {k} of {n}: [{name}] done earlier ({})",
                done.display()
            );
            return Ok(());
        }
        tracing::info!(
            "stage {k} of {n}: [{name}] (run time {}) {}: {}",
            minutes(self.start.elapsed()),
            work.kind(),
            work.describe()
        );
        let t = std::time::Instant::now();
        work.run().with_context(|| format!("stage {name}"))?;
        let seconds = t.elapsed().as_secs_f64();
        self.progress.ran[cost.index()] += units;
        self.progress.seconds[cost.index()] += seconds;
        self.bar.set_position(k as u64);
        self.bar.set_message(self.progress.eta());
        tracing::info!(
            "stage {k} of {n}: [{name}] finished in {} (run time {}, {})",
            minutes(t.elapsed()),
            minutes(self.start.elapsed()),
            self.progress.eta()
        );
        let record = Completed {
            stage: format!("{}: {name}", task.name()),
            kind: work.kind().into(),
            output: done
                .strip_prefix(&self.out)
                .unwrap_or(done)
                .display()
                .to_string(),
            seconds,
        };
        let path = self.out.join("stages.jsonl");
        let mut line = serde_json::to_string(&record)?;
        line.push('\n');
        // One write per line: a record is whole or absent.
        std::io::Write::write_all(
            &mut std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))?,
            line.as_bytes(),
        )
        .with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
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
    /// Episodes of the evaluations and collections run at once.
    jobs: usize,
    runner: &'a RefCell<Runner>,
}

impl Task<'_> {
    fn stage(&self, name: &str, done: &Path, work: Work<'_>) -> Result<()> {
        self.runner.borrow_mut().stage(self.task, name, done, work)
    }

    fn scene(&self, perturbation: PerturbationPlan) -> SimConfig {
        let mut c = SimConfig::new(self.task);
        c.seed = self.plan.seed;
        c.perturbation = perturbation;
        c.width = self.plan.width;
        c.height = self.plan.height;
        c
    }

    /// Demonstrations into `dir` (train and calibration), marked done by `dir/DONE`.
    fn demos(&self, name: &str, dir: &Path, train: u64, cal: u64, first: u64) -> Result<()> {
        let done = dir.join("DONE");
        if !done.exists() && dir.exists() {
            // An interrupted recording: the expert is deterministic, so it is recorded anew.
            std::fs::remove_dir_all(dir)
                .with_context(|| format!("removing the incomplete {}", dir.display()))?;
        }
        let d = stages::Demonstrations {
            scene: self.scene(PerturbationPlan::None),
            config: Some(self.deploy.clone()),
            train,
            first_episode: first,
            calibration: cal,
            max_attempts: None,
            jobs: self.jobs,
            out: dir.to_path_buf(),
        };
        self.stage(name, &done, Work::Demos(&d))?;
        if !done.exists() {
            std::fs::write(&done, b"")?;
        }
        Ok(())
    }

    /// A round's manifest `out`: D(k) from `previous` and `base`, the new `segments`.
    fn manifest(
        &self,
        name: &str,
        out: &Path,
        previous: Option<&Path>,
        base: &[PathBuf],
        segments: Option<&Path>,
    ) -> Result<()> {
        let mut p = stages::RoundPlan::new(out.to_path_buf());
        p.previous = previous.map(Path::to_path_buf);
        p.base = base.to_vec();
        p.segments = segments.map(Path::to_path_buf).into_iter().collect();
        self.stage(name, out, Work::Plan(&p))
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
        let head = HeadKind::parse(&p.head).with_context(|| {
            format!("unknown head {:?} (act, diffusion, flow_matching)", p.head)
        })?;
        let mut o = TrainOptions::new(head, manifest.to_path_buf(), pkg.clone());
        o.seed = p.seed;
        o.image = parse_image(&p.image)?;
        o.augment_shift = p.augment_shift as usize;
        // The stages run one at a time, so the cores are the training's alone.
        o.spin_wait = true;
        o.steps = steps.unwrap_or(if init.is_some() {
            p.finetune_steps
        } else {
            p.steps
        }) as usize;
        o.lr = p.lr;
        match init {
            Some(i) => o.init = Some(i.to_path_buf()),
            None => {
                o.token_stride = p.token_stride.map(|t| t as usize);
                o.backbone = Backbone::parse(&p.backbone)
                    .with_context(|| format!("unknown backbone {:?}", p.backbone))?;
                o.size = NetworkSize {
                    d_model: p.d_model as usize,
                    ff: p.ff as usize,
                    layers: p.layers as usize,
                    ..NetworkSize::default()
                };
            }
        }
        self.stage(&format!("{name} train"), &pkg, Work::Train(&o))?;
        let mem = dir.join("memory.aimem");
        let m = stages::MemoryBuild {
            config: self.engine.clone(),
            package: Some(pkg.clone()),
            inputs: memory_inputs.to_vec(),
            dtype: engine::memory::Dtype::F32,
            shard_entries: None,
            compact: false,
            out: mem.clone(),
        };
        self.stage(&format!("{name} memory"), &mem, Work::Memory(&m))?;
        let th = dir.join("thresholds.json");
        let c = stages::Calibration {
            config: self.engine.clone(),
            memory: mem,
            retrieval: stages::Retrieval {
                backend: engine::retrieval::BackendChoice::Cpu,
                ..stages::Retrieval::default()
            },
            policy: Some(pkg),
            inputs: vec![self.dir.join("demos/calibration")],
            out: th.clone(),
        };
        self.stage(&format!("{name} calibrate"), &th, Work::Calibrate(&c))?;
        self.rollouts(
            &format!("{name} eval"),
            dir,
            "eval",
            MonitorKind::None,
            None,
        )
    }

    /// An evaluation of `dir`'s policy into `dir/sub` (a collection with `until`).
    fn rollouts(
        &self,
        name: &str,
        dir: &Path,
        sub: &str,
        monitor: MonitorKind,
        until: Option<u64>,
    ) -> Result<()> {
        let p = self.plan;
        let out = dir.join(sub);
        let policy = dir.join("policy");
        let spec = WorkerSpec::new(
            policy.clone(),
            dir.join("memory.aimem"),
            dir.join("thresholds.json"),
            // The evaluations count outcomes and keep no frames for anything after them, so
            // their cameras render only for the proposals (the same rollouts, several times
            // faster); the collections feed segments, training and the memory, which need
            // every frame of the operator's steps (and no others).
            if until.is_some() {
                self.collect.clone()
            } else {
                self.eval.clone()
            },
            monitor,
        );
        let (episodes, first_episode) = match until {
            // Collection layouts differ from the evaluation ones.
            Some(_) => (p.max_collect, crate::EVAL_EPISODES + 100_000),
            None => (p.episodes, crate::EVAL_EPISODES),
        };
        let scene = self.scene(PerturbationPlan::Random);
        let ev = Evaluation {
            until,
            jobs: self.jobs,
            ..Evaluation::new(
                scene,
                monitor.name(),
                &policy,
                first_episode,
                episodes,
                out.clone(),
            )
        };
        // The evaluation resumes by itself; its summary marks it complete.
        self.stage(name, &out.join("summary.json"), Work::Eval(&ev, &spec))
    }

    /// Collects with `monitor` from `dir`'s policy and cuts the segments into `segs`.
    fn collect(&self, name: &str, dir: &Path, monitor: MonitorKind, segs: &Path) -> Result<()> {
        let sub = format!("collect-{}", monitor.name());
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
        let c = stages::SegmentCut {
            out: segs.to_path_buf(),
            recordings: vec![dir.join(&sub)],
            min_steps: 1,
        };
        self.stage(&format!("{name} segments"), &done, Work::Segments(&c))?;
        if !done.exists() {
            std::fs::create_dir_all(segs)?;
            std::fs::write(&done, b"")?;
        }
        Ok(())
    }

    fn row(&self, method: &str, round: &str, dir: &Path, control_data_s: f64) -> Result<Row> {
        let sum = EvalSummary::load(&dir.join("eval/summary.json"))?;
        Ok(Row {
            task: self.task.name().into(),
            method: method.into(),
            round: round.into(),
            success: sum.success,
            by_perturbation: sum.by_perturbation,
            control_data_s,
            policy: dir.join("policy").display().to_string(),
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
        self.manifest("R0 plan", &m0, None, std::slice::from_ref(&train), None)?;
        self.policy("R0", &r0, &m0, None, None, std::slice::from_ref(&train))?;
        rows.push(self.row("Initial", "R0", &r0, demo_s)?);

        let mut methods = vec![(MonitorKind::Autointervene, "AutoIntervene")];
        if p.human {
            methods.push((MonitorKind::Human, "Human"));
        }
        for (monitor, label) in methods {
            let mut prev = r0.clone();
            let mut manifest = m0.clone();
            let mut memory_inputs = vec![train.clone()];
            let mut segments: Vec<PathBuf> = Vec::new();
            for k in 1..=p.rounds {
                let name = format!("{label} R{k}");
                let segs = prev.join(format!("segments-{}", monitor.name()));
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
                let dir = d.join(format!("{}-r{k}", monitor.name()));
                std::fs::create_dir_all(&dir)?;
                let m = dir.join("manifest.json");
                self.manifest(
                    &format!("{name} plan"),
                    &m,
                    Some(&manifest),
                    &[],
                    have.then_some(segs.as_path()),
                )?;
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
            let inputs = [train.clone(), extra_train.clone()];
            self.manifest("Additional Full Data plan", &m, None, &inputs, None)?;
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

/// `HxW` as (height, width) (`train --image`, `sim demo --image`).
pub fn parse_image(s: &str) -> Result<(usize, usize)> {
    s.split_once('x')
        .and_then(|(h, w)| Some((h.parse().ok()?, w.parse().ok()?)))
        .filter(|&(h, w)| h > 0 && w > 0)
        .with_context(|| format!("image size {s:?}: expected HxW, e.g. 96x128"))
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

/// Runs `sim demo`: every task of `a`, one after the other, into `a.out`; returns the rows.
pub fn run(a: &DemoOptions) -> Result<Vec<Row>> {
    let plan = Plan::new(a)?;
    if a.tasks.is_empty() {
        bail!("no task to run");
    }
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
        Err(_) => write_atomic(&plan_path, plan_json.as_bytes())?,
    }
    let runner = RefCell::new(Runner {
        seen: 0,
        planned: planned_stages(&plan) * a.tasks.len(),
        start: std::time::Instant::now(),
        progress: Progress::plan(&plan, a.tasks.len()),
        out: a.out.clone(),
        bar: crate::progress::bar(
            (planned_stages(&plan) * a.tasks.len()) as u64,
            "sim demo [{bar:30}] {pos}/{len} stages, {elapsed} {msg}",
        ),
    });
    let mut rows = Vec::new();
    for &task in &a.tasks {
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
            write_atomic(&engine_cfg, toml::to_string(&table)?.as_bytes())?;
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
            write_atomic(&deploy_cfg, toml::to_string(&table)?.as_bytes())?;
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
            write_atomic(&path, toml::to_string(&table)?.as_bytes())?;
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
            runner: &runner,
        };
        rows.extend(t.run()?);
        write_results(a, &plan, &rows)?;
    }
    runner.borrow().bar.finish_and_clear();
    Ok(rows)
}

/// The report's collection rows, from the recordings: per task, intervention method and round
/// `k`, the assisted rollouts of round `k - 1`'s policy whose segments trained round `k`
/// (`r0/collect-M` for R1, `M-r{k-1}/collect-M` after), with their success and operator time.
fn collection_rows(
    out: &Path,
    plan: &Plan,
    rows: &[Row],
) -> Result<Vec<crate::report::SuccessRow>> {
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
                let row = crate::report::SuccessRow::from_recordings(
                    label,
                    &format!("R{k}"),
                    &plan.head,
                    crate::report::Condition::Mixed,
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

fn write_results(a: &DemoOptions, plan: &Plan, rows: &[Row]) -> Result<()> {
    let command = a.command.clone();
    let results = Results {
        command: command.clone(),
        plan: plan.clone(),
        rows: rows.to_vec(),
    };
    write_atomic(
        &a.out.join("results.json"),
        serde_json::to_string_pretty(&results)?.as_bytes(),
    )?;
    let md = format!(
        "# AutoIntervene on the simulated rig\n\nCommand: `{command}`\n\nSuccess over unassisted \
         rollouts on the deployment distribution (per episode one of the task's perturbations \
         or none, equally likely, drawn from the seed), with 95% Wilson intervals.\n\n{}",
        markdown(rows)
    );
    write_atomic(&a.out.join("results.md"), md.as_bytes())?;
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
        crate::report::choose_rollout(&collections).unwrap_or(None)
    };
    let report = crate::report::Report {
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
            .map(|r| crate::report::SuccessRow {
                method: r.method.clone(),
                round: if r.round == "-" {
                    "R0".into()
                } else {
                    r.round.clone()
                },
                head: plan.head.clone(),
                task: r.task.clone(),
                condition: crate::report::Condition::Mixed,
                success: r.success,
                operator_time_fraction: r.operator_fraction,
                operator_time_s: r.operator_s,
                control_data_s: Some(r.control_data_s),
                by_perturbation: r.by_perturbation.clone(),
            })
            .collect(),
        collections: collection_rows(&a.out, plan, rows)?,
        rollouts: rollout
            .map(|path| crate::report::RolloutRef { path, label: None })
            .into_iter()
            .collect(),
        ..Default::default()
    };
    crate::report::write_html(&report, &a.out.join("report.html")).context("writing the report")?;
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
        let mut o = TrainOptions::new(HeadKind::Act, "m".into(), "p".into());
        o.steps = 8000;
        assert_eq!(Work::Train(&o).cost(), (Cost::TrainSteps, 8000.0));
        let mut ev = Evaluation {
            scene: SimConfig::new(TaskKind::Transfer),
            identity: crate::EvalIdentity {
                task: "potato_transfer".into(),
                plan: "random".into(),
                monitor: "none".into(),
                policy: "p".into(),
                seed: 0,
                first_episode: 0,
            },
            out: "e".into(),
            episodes: 25,
            until: None,
            jobs: 2,
        };
        let spec = WorkerSpec::new(
            "p".into(),
            "m".into(),
            "t".into(),
            "c".into(),
            MonitorKind::None,
        );
        assert_eq!(Work::Eval(&ev, &spec).cost(), (Cost::EvalEpisodes, 25.0));
        ev.until = Some(2);
        assert_eq!(Work::Eval(&ev, &spec).cost(), (Cost::Collection, 1.0));
        assert_eq!(Work::Eval(&ev, &spec).kind(), "collect");
        let d = stages::Demonstrations {
            scene: SimConfig::new(TaskKind::Transfer),
            config: None,
            train: 30,
            first_episode: 0,
            calibration: 6,
            max_attempts: None,
            jobs: 1,
            out: "d".into(),
        };
        assert_eq!(Work::Demos(&d).cost(), (Cost::DemoEpisodes, 36.0));
        let m = stages::RoundPlan::new("m.json".into());
        assert_eq!(Work::Plan(&m).cost(), (Cost::Short, 1.0));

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
