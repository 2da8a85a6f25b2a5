//! The method's steps as typed functions: the expert demonstrations, the adaptation round's
//! manifest, the intervention segments, the memory and the calibration through a policy
//! package's encoder. The command line's `sim demos`, `adapt plan`, `segments extract`,
//! `memory build` and `calibrate` parse their options into these structs and call these
//! functions, and so do `sim demo`'s stages ([`crate::demo`]); training is
//! [`training::train`] and an evaluation [`crate::rollouts::evaluate`].
//!
//! Every function checks its inputs before it writes, and writes its output whole or not at
//! all.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context as _, Result};
use engine::memory::{BuildOptions, Dtype, Memory, MemorySummary};
use engine::monitor::{Mode, Monitor, Thresholds};
use engine::retrieval::{open_backend, BackendChoice, CpuOptions};
use engine::trajectory::{Role, Trajectory};
use engine::Config;
use runtime::adapt::{Examples, Item, Manifest};
use runtime::config::DeployConfig;
use runtime::recording::encode::Keep;
use runtime::recording::{expand_paths, Recording};
use runtime::segments::{ExtractOptions, Extracted, Extraction};
use sim::SimConfig;

use crate::demos::DemoSet;
use crate::CALIBRATION_EPISODES;

/// Writes `bytes` to `path` whole or not at all (`fileio`: a temporary beside it, then a
/// rename; only a regular file is replaced).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    fileio::write_atomic(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Expert demonstrations (`sim demos`): a training set `out/train` (episodes `first`,
/// `first + 1`, ...) and a calibration set `out/calibration` (episodes from
/// [`CALIBRATION_EPISODES`]: other layouts).
#[derive(Debug, Clone)]
pub struct Demonstrations {
    /// The scene (task, seed, camera size; its perturbation applies to every episode).
    pub scene: SimConfig,
    /// Deployment config (`[runtime]` rates and time limit; `runtime.start` is forced to the
    /// operator). `None`: the paper's values with the task's time limit.
    pub config: Option<PathBuf>,
    /// Successful training demonstrations to keep.
    pub train: u64,
    /// First episode index of the training set.
    pub first_episode: u64,
    /// Successful calibration demonstrations to keep.
    pub calibration: u64,
    /// Episodes per set to try at most (`None`: three times the number wanted).
    pub max_attempts: Option<u64>,
    /// Episodes recorded at once.
    pub jobs: usize,
    /// The output folder.
    pub out: PathBuf,
}

/// One recorded set of [`Demonstrations`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedSet {
    /// `train` or `calibration`.
    pub name: &'static str,
    /// Its folder.
    pub dir: PathBuf,
    /// Demonstrations kept.
    pub kept: u64,
    /// Episodes tried.
    pub tried: u64,
}

/// Records `d`'s sets; `progress(set, kept, wanted)` after each success. An error when a set
/// has fewer successes than wanted within its attempts.
pub fn record_demonstrations(
    d: &Demonstrations,
    progress: &(dyn Fn(&str, u64, u64) + Sync),
) -> Result<Vec<RecordedSet>> {
    d.scene.check().map_err(anyhow::Error::msg)?;
    let mut cfg = match &d.config {
        Some(p) => DeployConfig::load(p)?,
        None => {
            let mut c = DeployConfig::parse("", "defaults")?;
            c.runtime.time_limit_s = d.scene.task.time_limit_s();
            c
        }
    };
    cfg.runtime.start = runtime::config::Start::Operator;
    let mut out = Vec::new();
    for (name, wanted, first) in [
        ("train", d.train, d.first_episode),
        ("calibration", d.calibration, CALIBRATION_EPISODES),
    ] {
        if wanted == 0 {
            continue;
        }
        let dir = d.out.join(name);
        let set = DemoSet {
            name,
            dir: &dir,
            wanted,
            first,
            attempts: d.max_attempts.unwrap_or(3 * wanted),
        };
        let (kept, tried) =
            crate::demos::record(&d.scene, &cfg, &set, d.jobs, &|n| progress(name, n, wanted))?;
        if kept < wanted {
            bail!("{name}: only {kept} of {wanted} demonstrations succeeded in {tried} episodes");
        }
        out.push(RecordedSet {
            name,
            dir,
            kept,
            tried,
        });
    }
    Ok(out)
}

/// The next adaptation round's manifest (`adapt plan`): D(k+1) = D(k) + the new segments,
/// with the sampling weights of `runtime::adapt`.
#[derive(Debug, Clone)]
pub struct RoundPlan {
    /// The manifest to write.
    pub out: PathBuf,
    /// The previous round's manifest (its trajectories are D(k)).
    pub previous: Option<PathBuf>,
    /// Recordings that form D(k) (with `previous`: added to it).
    pub base: Vec<PathBuf>,
    /// The new intervention segments.
    pub segments: Vec<PathBuf>,
    /// Sampling weight of D(k).
    pub lambda_mix: f64,
    /// What counts as an example.
    pub examples: Examples,
}

impl RoundPlan {
    /// A plan of the paper's weights (`lambda_mix` 2/3, every step an example).
    pub fn new(out: PathBuf) -> RoundPlan {
        RoundPlan {
            out,
            previous: None,
            base: Vec::new(),
            segments: Vec::new(),
            lambda_mix: 2.0 / 3.0,
            examples: Examples::EveryStep,
        }
    }
}

/// Writes `p.out` and returns it.
pub fn plan_round(p: &RoundPlan) -> Result<Manifest> {
    let (round, mut old) = match &p.previous {
        Some(prev) => {
            let m = Manifest::load(prev)?;
            (m.round + 1, m.items())
        }
        None => (1, Vec::new()),
    };
    if p.previous.is_none() && p.base.is_empty() {
        bail!("D(k) is empty: give a previous manifest or base recordings");
    }
    if !p.base.is_empty() {
        for path in expand_paths(&p.base)? {
            old.push(Item::read(&path)?);
        }
    }
    let mut new = Vec::new();
    if !p.segments.is_empty() {
        for path in expand_paths(&p.segments)? {
            new.push(Item::read(&path)?);
        }
    }
    let m = runtime::adapt::plan(round, &old, &new, p.lambda_mix, p.examples)?;
    write_atomic(&p.out, &m.to_json())?;
    tracing::info!(
        "wrote {} (round {}): D(k) {} trajectories, {} examples, weight {:.6}; new {} segments, {} examples, weight {:.6}",
        p.out.display(),
        m.round,
        m.previous.trajectories,
        m.previous.examples,
        m.previous.weight,
        m.new.trajectories,
        m.new.examples,
        m.new.weight
    );
    Ok(m)
}

/// The operator-controlled intervals of successful rollouts, cut into segment recordings
/// (`segments extract`).
#[derive(Debug, Clone)]
pub struct SegmentCut {
    /// The folder of the segment recordings (created if missing; files are never replaced).
    pub out: PathBuf,
    /// Rollout recordings (files or folders).
    pub recordings: Vec<PathBuf>,
    /// Intervals shorter than this many steps are left out.
    pub min_steps: u64,
}

/// What [`extract_segments`] wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SegmentTally {
    /// Segments written.
    pub segments: usize,
    /// Their steps.
    pub steps: u64,
    /// Recordings read.
    pub recordings: usize,
}

/// Cuts `c.recordings`' segments into `c.out`; `on_segment` for each one written.
pub fn extract_segments(
    c: &SegmentCut,
    on_segment: &mut dyn FnMut(&Extracted) -> Result<()>,
) -> Result<SegmentTally> {
    let paths = expand_paths(&c.recordings)?;
    let mut tally = SegmentTally {
        segments: 0,
        steps: 0,
        recordings: paths.len(),
    };
    let options = ExtractOptions {
        min_steps: c.min_steps,
    };
    for path in &paths {
        let rec = Recording::open(path)?;
        match runtime::segments::extract(&rec, &c.out, &options)? {
            Extraction::Skipped(why) => {
                tracing::info!("{}: no segments: {why}", path.display());
            }
            Extraction::Segments(segs) => {
                for s in segs {
                    tally.segments += 1;
                    tally.steps += s.info.end_step - s.info.first_step;
                    on_segment(&s)?;
                }
            }
        }
    }
    tracing::info!(
        "wrote {} segments ({} steps) from {} recordings into {}",
        tally.segments,
        tally.steps,
        tally.recordings,
        c.out.display()
    );
    Ok(tally)
}

/// Re-encodes recordings with a policy package (the memory's and the calibration's inputs):
/// demonstrations and intervention segments only, successful ones only (the others are left
/// out with a warning). `progress(done, total)` after each recording.
pub fn encode_recordings(
    package: &Path,
    inputs: &[PathBuf],
    keep: Keep,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<Trajectory>> {
    // Batch work, frame after frame: the runtime's workers may spin between frames.
    let options = policy_adapters::LoadOptions {
        spin: true,
        ..Default::default()
    };
    let mut policy = policy_adapters::Policy::load(package, &options)
        .with_context(|| format!("cannot load the policy package {}", package.display()))?;
    let cameras = policy.config().cameras.clone();
    // A frozen encoder embeds a frame alike in every package that shares it: reuse.
    let cache_key = match keep {
        Keep::Memory => training::run::encoder_key(package)?,
        Keep::Proposals => None,
    };
    let paths = expand_paths(inputs)?;
    let mut out = Vec::new();
    for (i, p) in paths.iter().enumerate() {
        let rec = Recording::open(p)?;
        match rec.kind() {
            runtime::recording::Kind::Rollout => bail!(
                "{}: a rollout; only demonstrations and intervention segments (autointervene segments extract) are encoded",
                p.display()
            ),
            _ if !rec.end.outcome.is_success() => {
                tracing::warn!(
                    "{}: ended {:?}, not in success: left out",
                    p.display(),
                    rec.end.outcome
                );
            }
            _ => out.push(match &cache_key {
                Some(k) => {
                    runtime::recording::encode::encode_cached(&rec, &mut policy, &cameras, k)?
                }
                None => runtime::recording::encode::encode(&rec, &mut policy, &cameras, keep)?,
            }),
        }
        progress(i + 1, paths.len());
    }
    if out.is_empty() {
        bail!("no successful recording to encode");
    }
    Ok(out)
}

/// A memory to build (`memory build`): from trajectory files, whose embeddings are stored in
/// them, or from recordings re-encoded by a policy package's encoder (`--policy`).
#[derive(Debug, Clone)]
pub struct MemoryBuild {
    /// The engine's config (`monitor.views`, `monitor.chunk_steps`).
    pub config: PathBuf,
    /// The policy package whose encoder embeds the recordings' frames; `None`: the inputs are
    /// `*.safetensors` trajectories.
    pub package: Option<PathBuf>,
    /// Recordings (demonstrations, intervention segments) or trajectories, files or folders,
    /// in entry order.
    pub inputs: Vec<PathBuf>,
    /// Embedding storage.
    pub dtype: Dtype,
    /// Entries per shard (`None`: the engine's default).
    pub shard_entries: Option<u32>,
    /// Also store the compact int8 tier.
    pub compact: bool,
    /// The memory file to write.
    pub out: PathBuf,
}

/// Builds the memory `m` says, checking the inputs against the config before anything is
/// written; `progress(done, total)` per input encoded or read.
pub fn build_memory(
    m: &MemoryBuild,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<MemorySummary> {
    let config = Config::load(&m.config)?;
    let options = BuildOptions {
        chunk_steps: config.monitor.chunk_steps,
        dtype: m.dtype,
        shard_entries: m.shard_entries,
        compact: m.compact,
    };
    let Some(package) = &m.package else {
        let paths = engine::trajectory::expand_paths(&m.inputs)?;
        // Every file must agree with the first on C (the build checks that); the first must
        // agree with the config.
        let (shape, _) = Trajectory::inspect(&paths[0], Role::Memory)?;
        if let Some(a) = shape.action_dim {
            // Groups beyond A would only fail later, at calibrate or replay.
            config.check_action_dim(a, &m.config.display().to_string())?;
        }
        if shape.views != config.monitor.views {
            bail!(
                "{}: C = {} views but monitor.views = {}; nothing written",
                paths[0].display(),
                shape.views,
                config.monitor.views
            );
        }
        let total = paths.len();
        let s = Memory::build_file(&paths, options, &m.out, &mut |n| progress(n, total))?;
        tracing::info!(
            "wrote {}: {} entries from {} trajectories ({} bytes)",
            m.out.display(),
            s.entries,
            s.trajectories,
            s.bytes
        );
        return Ok(s);
    };
    let encoded = encode_recordings(package, &m.inputs, Keep::Memory, progress)?;
    if let Some(t) = encoded.first() {
        if t.views != config.monitor.views {
            bail!(
                "{}: the package gives C = {} views but monitor.views = {}; nothing written",
                package.display(),
                t.views,
                config.monitor.views
            );
        }
    }
    let memory = Memory::build(&encoded, options)?;
    memory.save(&m.out)?;
    let s = memory.summary();
    tracing::info!(
        "wrote {}: {} entries from {} recordings re-encoded by {} ({} bytes)",
        m.out.display(),
        s.entries,
        encoded.len(),
        package.display(),
        s.bytes
    );
    Ok(s)
}

/// Writes `memory` followed by the trajectory files `inputs` to `out` (`None`: replaces
/// `memory` atomically); `progress(done, total)` per file read.
pub fn append_memory(
    memory: &Path,
    inputs: &[PathBuf],
    out: Option<&Path>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<MemorySummary> {
    let base = Memory::open(memory)?;
    let paths = engine::trajectory::expand_paths(inputs)?;
    let out = out.unwrap_or(memory);
    let total = paths.len();
    let s = base.append_file(&paths, out, &mut |n| progress(n, total))?;
    tracing::info!(
        "wrote {}: {} entries ({} new) from {} trajectories",
        out.display(),
        s.entries,
        s.entries - base.len() as u64,
        s.trajectories
    );
    Ok(s)
}

/// Where and how the retrieving steps search the memory.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Retrieval {
    /// The backend.
    pub backend: BackendChoice,
    /// CPU worker threads (0: one per core).
    pub threads: usize,
    /// Only the entries of trajectories with this task label.
    pub task: Option<String>,
}

/// Loads the config and the memory, checks them against each other and builds the monitor
/// (`calibrate`, `replay`).
pub fn open_monitor(
    config: &Path,
    memory: &Path,
    retrieval: &Retrieval,
    thresholds: Option<Thresholds>,
    start: Mode,
) -> Result<(Config, Arc<Memory>, Monitor)> {
    let (config_path, memory_path) = (config, memory);
    let config = Config::load(config_path)?;
    let memory = Arc::new(Memory::open(memory_path)?);
    config.check_memory(
        &config_path.display().to_string(),
        memory_path,
        memory.views(),
        memory.chunk_steps(),
        memory.action_dim(),
    )?;
    let selected = open_backend(
        retrieval.backend,
        memory.clone(),
        CpuOptions {
            threads: retrieval.threads,
            ..CpuOptions::default()
        },
    )?;
    tracing::info!("retrieval: {}", selected.reason);
    let mut monitor = Monitor::new(selected.backend, &config.monitor, thresholds, start)?;
    if let Some(task) = &retrieval.task {
        monitor.restrict_to_task(task)?;
    }
    Ok((config, memory, monitor))
}

/// Per-mode thresholds from held-out calibration trajectories (`calibrate`, SPEC section 7).
#[derive(Debug, Clone)]
pub struct Calibration {
    /// The engine's config (monitor, schedule and calibration sections).
    pub config: PathBuf,
    /// The memory (the calibration trajectories must not be part of it).
    pub memory: PathBuf,
    /// Its search.
    pub retrieval: Retrieval,
    /// Recompute the proposals with this package: the inputs are then held-out demonstration
    /// recordings, re-encoded and proposed on step by step.
    pub policy: Option<PathBuf>,
    /// Calibration trajectories with proposals (recordings with `policy`).
    pub inputs: Vec<PathBuf>,
    /// The thresholds JSON to write.
    pub out: PathBuf,
}

/// Calibrates and writes `c.out`; `progress(done, total)` over both modes' passes.
pub fn calibrate(c: &Calibration, progress: &mut dyn FnMut(usize, usize)) -> Result<Thresholds> {
    let (config, memory, mut monitor) =
        open_monitor(&c.config, &c.memory, &c.retrieval, None, Mode::Policy)?;
    let trajectories = match &c.policy {
        Some(package) => {
            let ts = encode_recordings(package, &c.inputs, Keep::Proposals, &mut |_, _| {})?;
            for t in &ts {
                engine::replay::check_trajectory(t, &memory)?;
            }
            ts
        }
        None => load_queries(&engine::trajectory::expand_paths(&c.inputs)?, &memory)?,
    };
    for t in &trajectories {
        if memory.trajectories().iter().any(|m| m.name == t.name) {
            tracing::warn!(
                "calibration trajectory {:?} has the name of a memory trajectory; calibration data must not be part of the memory",
                t.name
            );
        }
    }
    let n = trajectories.len();
    let thresholds =
        engine::calibration::calibrate(&mut monitor, &config, &trajectories, &mut |mode, i| {
            let done = match mode {
                Mode::Policy => i,
                Mode::Operator => n + i,
            };
            progress(done, 2 * n);
        })?;
    let mut json = serde_json::to_vec_pretty(&thresholds)?;
    json.push(b'\n');
    write_atomic(&c.out, &json)?;
    tracing::info!(
        "wrote {}: policy s >= {:.6}, r <= {:.6} ({} samples); operator s >= {:.6}, r <= {:.6} ({} samples)",
        c.out.display(),
        thresholds.policy.visual_support,
        thresholds.policy.action_risk,
        thresholds.policy.samples,
        thresholds.operator.visual_support,
        thresholds.operator.action_risk,
        thresholds.operator.samples
    );
    Ok(thresholds)
}

/// Query trajectories (with proposals) checked against `memory`.
pub fn load_queries(paths: &[PathBuf], memory: &Memory) -> Result<Vec<Trajectory>> {
    let role = Role::Query {
        chunk_steps: memory.chunk_steps(),
    };
    let mut out = Vec::with_capacity(paths.len());
    for p in paths {
        let t = Trajectory::load(p, role)?;
        engine::replay::check_trajectory(&t, memory)?;
        out.push(t);
    }
    Ok(out)
}

/// A baseline monitor's learned part to fit (`baseline fit`).
#[derive(Debug, Clone)]
pub enum BaselineSettings {
    /// LazyDAgger's safety classifier.
    LazyDagger(engine::baselines::LazyDaggerSettings),
    /// RND-DAgger's predictor.
    Rnd(engine::baselines::RndSettings),
}

/// `baseline fit`: a baseline's learned part, fitted on demonstrations.
#[derive(Debug, Clone)]
pub struct BaselineFit {
    /// The engine's config (`monitor.views`, the action groups).
    pub config: PathBuf,
    /// Trajectories (with `policy`: recordings, re-encoded by its encoder).
    pub inputs: Vec<PathBuf>,
    /// The policy package whose proposals (LazyDAgger) or embeddings (RND) are fitted.
    pub policy: Option<PathBuf>,
    /// Which baseline and its settings.
    pub settings: BaselineSettings,
    /// The baseline file to write.
    pub out: PathBuf,
}

/// Fits `f` and writes `f.out`; `progress(step, steps, loss)` every 25 optimiser steps.
pub fn fit_baseline(
    f: &BaselineFit,
    progress: &mut dyn FnMut(usize, usize, f64),
) -> Result<engine::baselines::Baseline> {
    use engine::baselines::{Baseline, BaselineKind, LazyDaggerFit, RndFit};
    let config = Config::load(&f.config)?;
    let kind = match f.settings {
        BaselineSettings::LazyDagger(_) => BaselineKind::LazyDagger,
        BaselineSettings::Rnd(_) => BaselineKind::Rnd,
    };
    let loaded = match &f.policy {
        Some(package) => {
            let keep = match kind {
                BaselineKind::LazyDagger => Keep::Proposals,
                BaselineKind::Rnd => Keep::Memory,
            };
            encode_recordings(package, &f.inputs, keep, &mut |_, _| {})?
        }
        None => {
            let role = match kind {
                // Only the first proposed action is compared.
                BaselineKind::LazyDagger => Role::Query { chunk_steps: 1 },
                BaselineKind::Rnd => Role::Memory,
            };
            let paths = engine::trajectory::expand_paths(&f.inputs)?;
            let mut out = Vec::with_capacity(paths.len());
            for p in &paths {
                out.push(Trajectory::load(p, role)?);
            }
            out
        }
    };
    for t in &loaded {
        if t.views != config.monitor.views {
            bail!(
                "{}: C = {} views but {} sets monitor.views = {}",
                t.path.display(),
                t.views,
                f.config.display(),
                config.monitor.views
            );
        }
        if kind == BaselineKind::LazyDagger {
            config.check_action_dim(t.action_dim, &f.config.display().to_string())?;
        }
    }
    let origin = || format!("fitting {kind} on {} trajectories", loaded.len());
    let baseline = match &f.settings {
        BaselineSettings::LazyDagger(s) => {
            let fit = LazyDaggerFit::fit_with_progress(&loaded, s, &mut |step, loss| {
                if step % 25 == 0 {
                    progress(step, s.steps, loss);
                }
            })
            .with_context(origin)?;
            tracing::info!(
                "lazydagger: {} steps, safety threshold {:.6} (tau_sup {} x sum of squared ranges), {:.1}% unsafe, training accuracy {:.1}%",
                fit.samples,
                fit.safety_threshold,
                s.tau_sup,
                100.0 * fit.unsafe_fraction,
                100.0 * fit.train_accuracy
            );
            if fit.unsafe_fraction == 0.0 || fit.unsafe_fraction == 1.0 {
                tracing::warn!(
                    "every training step has the same label: the classifier cannot separate anything (use demonstrations the policy was not trained on, or another tau_sup)"
                );
            }
            Baseline::LazyDagger(fit)
        }
        BaselineSettings::Rnd(s) => {
            let fit = RndFit::fit_with_progress(&loaded, s, &mut |step, loss| {
                if step % 25 == 0 {
                    progress(step, s.steps, loss);
                }
            })
            .with_context(origin)?;
            tracing::info!(
                "rnd: {} steps, mean training score {:.6e}, lambda {:.6e} ({} x), W_rec {}",
                fit.samples,
                fit.mean_score,
                fit.lambda(),
                s.lambda_multiple,
                s.dwell
            );
            Baseline::Rnd(fit)
        }
    };
    baseline.save(&f.out)?;
    tracing::info!("wrote {}", f.out.display());
    Ok(baseline)
}

/// `replay`: recorded proposals or a trajectory file through a fresh monitor.
#[derive(Debug, Clone)]
pub struct Replay {
    /// The engine's config.
    pub config: PathBuf,
    /// The memory.
    pub memory: PathBuf,
    /// The calibrated thresholds.
    pub thresholds: PathBuf,
    /// Its search.
    pub retrieval: Retrieval,
    /// Who controls at the first step (required for a trajectory file; a recording's default
    /// is the authority it started with).
    pub start: Option<Mode>,
    /// Switching off (the counters still count).
    pub forced: bool,
    /// Recordings only: the replayed decisions set the next evaluation's mode, instead of each
    /// evaluation's recorded mode.
    pub free: bool,
    /// A trajectory file (replayed on the SPEC's schedule) or a recording (`.mcap`, whose
    /// proposals are evaluated at its evaluation steps).
    pub input: PathBuf,
}

/// Whether `path` is an MCAP file (by its magic), i.e. a recording rather than a trajectory.
pub fn is_recording(path: &Path) -> bool {
    let mut magic = [0u8; 8];
    fileio::open_input(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
        .is_ok()
        && &magic == b"\x89MCAP0\r\n"
}

/// Replays `r`, one [`engine::replay::Event`] per evaluation to `on_event`; the first error
/// `on_event` returns ends the replay's output (the replay itself runs to its end).
pub fn replay(
    r: &Replay,
    on_event: &mut dyn FnMut(&engine::replay::Event) -> std::io::Result<()>,
) -> Result<()> {
    let recording = if is_recording(&r.input) {
        Some(Recording::open(&r.input)?)
    } else {
        None
    };
    let start = match (&recording, r.start) {
        (_, Some(s)) => s,
        (Some(rec), None) => match rec.start.start {
            robot::rig::Authority::Policy => Mode::Policy,
            robot::rig::Authority::Operator => Mode::Operator,
        },
        (None, None) => bail!(
            "{}: --start policy|operator is required to replay a trajectory file",
            r.input.display()
        ),
    };
    if r.free && recording.is_none() {
        bail!("--free applies to recordings only");
    }
    let thresholds = Thresholds::load(&r.thresholds)?;
    let (config, memory, mut monitor) =
        open_monitor(&r.config, &r.memory, &r.retrieval, Some(thresholds), start)?;
    monitor.set_switching(!r.forced);
    let mut query = monitor.new_query();
    let mut write_error: Option<std::io::Error> = None;
    let mut emit = |e: &engine::monitor::Evaluation| {
        if write_error.is_none() {
            if let Err(err) = on_event(&engine::replay::Event::new(e, &memory)) {
                write_error = Some(err);
            }
        }
    };
    match &recording {
        Some(rec) => runtime::recording::replay::replay(
            &mut monitor,
            &memory,
            rec,
            start,
            !r.free,
            &mut query,
            &mut |_, e| emit(e),
        )?,
        None => {
            let trajectory = load_queries(std::slice::from_ref(&r.input), &memory)?.remove(0);
            engine::replay::replay(
                &mut monitor,
                &memory,
                &trajectory,
                &config.schedule,
                start,
                &mut query,
                &mut |e| emit(e),
            )?;
        }
    }
    if let Some(err) = write_error {
        return Err(err).context("cannot write the replay's events");
    }
    Ok(())
}
