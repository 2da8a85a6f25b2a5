//! Baseline handoff monitors behind [`HandoffMonitor`]: LazyDAgger (Hoque et al. 2021) and
//! RND-DAgger (Biré et al., ICLR 2025), for the handoff benchmark against AutoIntervene.
//!
//! Both read the observation the way AutoIntervene's monitor does: the [`Query`]'s `C` view
//! embeddings, each L2-normalised by [`Query::set`], concatenated (`[C * D]`). The query holds
//! no robot state (neither do the trajectory files the baselines are fitted on), so unlike the
//! originals' low-dimensional observations, the observation here is the policy's visual
//! embedding alone. The trained networks are small ReLU MLPs ([`mlp`]) trained with Adam in
//! f32, deterministic for a seed, saved with their settings in one safetensors file
//! ([`Baseline::save`]/[`open`]).
//!
//! | | cut-in (to the operator) | cut-out (back to the policy) |
//! |---|---|---|
//! | [`LazyDagger`] | `classify(o_t) < 0.5` | `‖a_π(o_t) − a_op‖² < tau_auto · safety_threshold` |
//! | [`RndDagger`] | `m_t > lambda` | `m_t <= lambda` at `W_rec` consecutive evaluations |
//!
//! **What an [`Evaluation`] holds for a baseline.** Baselines fill the same fields the
//! runtime records for AutoIntervene, with the same directions (support: accept when
//! `>=` its threshold; risk: accept when `<=`), and [`Baseline::thresholds`] gives the
//! thresholds in that reading, for the recorded threshold columns:
//!
//! | field | LazyDAgger | RND-DAgger |
//! |---|---|---|
//! | `scores.visual_support` | `P(safe | o_t)`, the classifier's output | `-m_t` (negated novelty) |
//! | `scores.action_risk` | policy mode: `1 - P(safe)`; operator mode: `‖a_π − a_op‖² / safety_threshold` | `m_t` |
//! | `smoothed_risk` | = `action_risk` (no smoothing) | = `m_t` (no smoothing; the dwell is the counter) |
//! | `scores.group`, `references`, `group_means` | `0`, empty, empty | `0`, empty, empty |
//! | `counter` | 0 (switches are immediate) | operator mode: consecutive `m_t <= lambda` |
//! | `reason` | `accepted` / `rejected`; `empty` when no operator action is known in operator mode | `accepted` / `rejected` |
//!
//! **The operator's action.** LazyDAgger's cut-out compares the policy's background proposal
//! with what the operator executes. A [`Query`] carries no executed actions, so the monitor is
//! told them through [`HandoffMonitor::observe_operator_action`] (a trait method with a no-op
//! default: AutoIntervene's monitor ignores it). [`crate::replay::replay`] calls it with the
//! recorded action of each step evaluated under operator authority; the live loop must call it
//! with the operator's executed actions (see the method's docs).

pub mod lazydagger;
pub mod mlp;
pub mod rnd;

#[cfg(test)]
mod tests;

use std::collections::HashMap;
use std::path::Path;

use safetensors::{Dtype as StDtype, SafeTensors};

use crate::monitor::{Evaluation, HandoffMonitor, Mode, MonitorError, Reason, Thresholds};
use crate::query::Query;
use crate::scoring::Scores;
use crate::trajectory::Trajectory;

pub use lazydagger::{LazyDagger, LazyDaggerFit, LazyDaggerSettings};
pub use mlp::{Mlp, Standardizer};
pub use rnd::{RndDagger, RndFit, RndSettings};

/// The `format` of a baseline file (in its [`META_KEY`] metadata).
pub const FORMAT: &str = "autointervene-baseline/1";

/// Which baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BaselineKind {
    /// LazyDAgger: a learned safety classifier, asymmetric thresholds.
    LazyDagger,
    /// RND-DAgger: random network distillation novelty with an expert dwell.
    Rnd,
}

impl BaselineKind {
    /// The names the command line and the files use.
    pub const NAMES: [&'static str; 2] = ["lazydagger", "rnd"];

    /// `lazydagger` or `rnd`.
    pub fn as_str(self) -> &'static str {
        match self {
            BaselineKind::LazyDagger => "lazydagger",
            BaselineKind::Rnd => "rnd",
        }
    }
}

impl std::fmt::Display for BaselineKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for BaselineKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "lazydagger" => Ok(BaselineKind::LazyDagger),
            "rnd" => Ok(BaselineKind::Rnd),
            _ => Err(format!(
                "unknown baseline `{s}` (known: {})",
                BaselineKind::NAMES.join(", ")
            )),
        }
    }
}

/// Errors of fitting, saving and opening baselines.
#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    /// A baseline file that cannot be used.
    #[error("baseline file {path}: {message}")]
    File {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// Settings out of range.
    #[error("baseline settings: {0}")]
    Settings(String),
    /// Training data that cannot be used.
    #[error("training data: {0}")]
    Data(String),
}

fn file_error(path: &Path, message: impl Into<String>) -> BaselineError {
    BaselineError::File {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// A fitted baseline of either kind.
#[derive(Debug, Clone)]
pub enum Baseline {
    /// LazyDAgger.
    LazyDagger(LazyDaggerFit),
    /// RND-DAgger.
    Rnd(RndFit),
}

impl Baseline {
    /// Its kind.
    pub fn kind(&self) -> BaselineKind {
        match self {
            Baseline::LazyDagger(_) => BaselineKind::LazyDagger,
            Baseline::Rnd(_) => BaselineKind::Rnd,
        }
    }

    /// The thresholds of [`Evaluation`]'s fields in this baseline's reading (see the module
    /// docs), for the runtime's recorded threshold columns.
    pub fn thresholds(&self) -> Thresholds {
        match self {
            Baseline::LazyDagger(f) => f.thresholds(),
            Baseline::Rnd(f) => f.thresholds(),
        }
    }

    /// The monitor, starting with `start` in control.
    pub fn into_monitor(self, start: Mode) -> Box<dyn HandoffMonitor> {
        match self {
            Baseline::LazyDagger(f) => Box::new(LazyDagger::new(f, start)),
            Baseline::Rnd(f) => Box::new(RndDagger::new(f, start)),
        }
    }

    /// Writes the baseline to `path` whole or not at all (temp + rename).
    pub fn save(&self, path: &Path) -> Result<(), BaselineError> {
        match self {
            Baseline::LazyDagger(f) => f.save(path),
            Baseline::Rnd(f) => f.save(path),
        }
    }

    /// Reads and validates a baseline file of any kind.
    pub fn load(path: &Path) -> Result<Self, BaselineError> {
        let file = NetworkFile::read(path)?;
        match file.kind {
            BaselineKind::LazyDagger => Ok(Baseline::LazyDagger(LazyDaggerFit::from_file(file)?)),
            BaselineKind::Rnd => Ok(Baseline::Rnd(RndFit::from_file(file)?)),
        }
    }
}

/// Changes applied when a fitted baseline is opened (the dwell and `lambda`'s multiple are
/// deployment settings: one fit serves `W_rec = 5` and `W_rec = 30`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpenOptions {
    /// Who controls the robot at the start.
    pub start: Mode,
    /// RND-DAgger: `W_rec`, instead of the file's.
    pub dwell: Option<usize>,
    /// RND-DAgger: `lambda = multiple x mean training score`, instead of the file's multiple.
    pub lambda_multiple: Option<f64>,
    /// LazyDAgger: how many steps the operator's latest action may lag an evaluation,
    /// instead of the file's `max_action_lag`.
    pub max_action_lag: Option<u64>,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions {
            start: Mode::Policy,
            dwell: None,
            lambda_multiple: None,
            max_action_lag: None,
        }
    }
}

/// Opens a fitted baseline file as a monitor, for `deploy` / `sim rollout --monitor KIND`.
/// The file's kind must be `kind` (a clear error otherwise); `options` may override RND's
/// dwell and `lambda` multiple and LazyDAgger's action lag (an option of the other kind is
/// refused).
pub fn open(
    kind: BaselineKind,
    path: &Path,
    options: &OpenOptions,
) -> Result<Box<dyn HandoffMonitor>, BaselineError> {
    Ok(open_baseline(kind, path, options)?.into_monitor(options.start))
}

/// [`open`], returning the fitted baseline itself (for its [`Baseline::thresholds`]).
pub fn open_baseline(
    kind: BaselineKind,
    path: &Path,
    options: &OpenOptions,
) -> Result<Baseline, BaselineError> {
    let mut b = Baseline::load(path)?;
    if b.kind() != kind {
        return Err(file_error(
            path,
            format!("holds a {} baseline, not {kind}", b.kind()),
        ));
    }
    match &mut b {
        Baseline::Rnd(f) => {
            if options.max_action_lag.is_some() {
                return Err(BaselineError::Settings(
                    "max_action_lag is a LazyDAgger setting; RND-DAgger compares no actions".into(),
                ));
            }
            if let Some(w) = options.dwell {
                f.settings.dwell = w;
            }
            if let Some(k) = options.lambda_multiple {
                f.settings.lambda_multiple = k;
            }
            f.settings.validate()?;
        }
        Baseline::LazyDagger(f) => {
            if options.dwell.is_some() || options.lambda_multiple.is_some() {
                return Err(BaselineError::Settings(
                    "the dwell and lambda multiple are RND-DAgger settings; LazyDAgger has neither"
                        .into(),
                ));
            }
            if let Some(lag) = options.max_action_lag {
                f.settings.max_action_lag = lag;
            }
        }
    }
    Ok(b)
}

/// The observation of every step of `trajectories`, `[N][C * D]`, normalised exactly as a
/// [`Query`] normalises it (through [`Query::set`]).
pub fn observations(
    trajectories: &[Trajectory],
) -> Result<(usize, usize, Vec<f32>), BaselineError> {
    let first = trajectories
        .first()
        .ok_or_else(|| BaselineError::Data("no trajectories".into()))?;
    let (c, d) = (first.views, first.dim);
    let mut query = Query::with_shape(c, d, 1, 1);
    let mut out = Vec::new();
    for t in trajectories {
        if (t.views, t.dim) != (c, d) {
            return Err(BaselineError::Data(format!(
                "{}: (C, D) = ({}, {}) but {} has ({c}, {d})",
                t.path.display(),
                t.views,
                t.dim,
                first.path.display()
            )));
        }
        for step in 0..t.steps {
            query.set(t.step_embeddings(step), &[0.0]).map_err(|e| {
                BaselineError::Data(format!("{}: step {step}: {e}", t.path.display()))
            })?;
            out.extend_from_slice(query.embeddings_f32());
        }
    }
    if out.is_empty() {
        return Err(BaselineError::Data("the trajectories have no steps".into()));
    }
    Ok((c, d, out))
}

/// Checks that a query has the observation shape `(C, D)` a baseline was fitted on (and the
/// action dimension `A`, where it compares actions).
fn check_shape(
    query: &Query,
    views: usize,
    dim: usize,
    action_dim: Option<usize>,
) -> Result<(), MonitorError> {
    let (c, d, _, a) = query.shape();
    if (c, d) != (views, dim) || action_dim.is_some_and(|x| x != a) {
        return Err(MonitorError::Mismatch(format!(
            "query shape (C, D, A) = ({c}, {d}, {a}) but the baseline was fitted on ({views}, {dim}, {})",
            action_dim.map_or("any".to_string(), |x| x.to_string())
        )));
    }
    Ok(())
}

/// The authority bookkeeping every baseline shares with [`crate::monitor::Monitor`]:
/// the authority, whether switching is on (`--forced`, calibration), and the last evaluation.
#[derive(Debug, Clone)]
struct Authority {
    authority: Mode,
    switching: bool,
    last: Evaluation,
}

impl Authority {
    fn new(start: Mode) -> Self {
        Self {
            authority: start,
            switching: true,
            last: Evaluation {
                step: 0,
                mode: start,
                scores: None,
                smoothed_risk: None,
                accepted: false,
                reason: Reason::Empty,
                counter: 0,
                authority: start,
                switched: false,
                windows_initialised: false,
                windows_updated: false,
            },
        }
    }

    /// Records an evaluation in `mode`: `support`/`risk` (None: nothing scored), the
    /// decision, the counter after it, and whether the rule asks for a switch.
    #[allow(clippy::too_many_arguments)]
    fn record(
        &mut self,
        step: u64,
        mode: Mode,
        scores: Option<(f64, f64)>,
        accepted: bool,
        counter: usize,
        wants_switch: bool,
    ) -> (&Evaluation, bool) {
        let switched = wants_switch && self.switching;
        if switched {
            self.authority = mode.other();
        }
        let reason = match (scores.is_some(), accepted) {
            (false, _) => Reason::Empty,
            (true, true) => Reason::Accepted,
            (true, false) => Reason::Rejected,
        };
        self.last = Evaluation {
            step,
            mode,
            scores: scores.map(|(s, r)| Scores {
                visual_support: s,
                action_risk: r,
                group: 0,
                references: Vec::new(),
                group_means: Vec::new(),
            }),
            smoothed_risk: scores.map(|(_, r)| r),
            accepted,
            reason,
            counter: if switched { 0 } else { counter },
            authority: self.authority,
            switched,
            windows_initialised: false,
            windows_updated: false,
        };
        (&self.last, switched)
    }
}

/// Reads a baseline file's networks and settings (shared by both kinds).
#[derive(Debug)]
pub(crate) struct NetworkFile {
    path: std::path::PathBuf,
    kind: BaselineKind,
    settings: serde_json::Value,
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

/// The safetensors metadata key of a baseline file. One key, holding a JSON object
/// (`format`, `kind`, `settings`): safetensors writes its metadata map in hash order, so a
/// single entry is what keeps a seed's file byte-identical.
pub const META_KEY: &str = "autointervene_baseline";

/// The JSON under [`META_KEY`].
#[derive(Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: String,
    kind: String,
    settings: serde_json::Value,
}

impl NetworkFile {
    fn read(path: &Path) -> Result<Self, BaselineError> {
        use std::io::Read;
        let mut bytes = Vec::new();
        fileio::open_input(path)
            .and_then(|mut f| f.read_to_end(&mut bytes))
            .map_err(|e| file_error(path, e.to_string()))?;
        let not_safetensors = |e: safetensors::SafeTensorError| {
            file_error(
                path,
                format!(
                    "not a safetensors file: {}",
                    fileio::shorten(&e.to_string())
                ),
            )
        };
        let st = SafeTensors::deserialize(&bytes).map_err(not_safetensors)?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(not_safetensors)?;
        let meta = header.metadata().clone().unwrap_or_default();
        let text = meta.get(META_KEY).ok_or_else(|| {
            file_error(
                path,
                format!("metadata has no `{META_KEY}` entry (not a baseline file)"),
            )
        })?;
        let header: Header = serde_json::from_str(text)
            .map_err(|e| file_error(path, format!("metadata `{META_KEY}`: {e}")))?;
        if header.format != FORMAT {
            return Err(file_error(
                path,
                format!("format is {:?}, expected {FORMAT:?}", header.format),
            ));
        }
        let kind: BaselineKind = header
            .kind
            .parse()
            .map_err(|e: String| file_error(path, format!("metadata `kind`: {e}")))?;
        let settings = header.settings;
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != StDtype::F32 {
                return Err(file_error(
                    path,
                    format!("tensor {name} is {:?}, expected F32", view.dtype()),
                ));
            }
            let values: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(file_error(
                    path,
                    format!("tensor {name} holds a non-finite value at flat index {i}"),
                ));
            }
            tensors.insert(name, (view.shape().to_vec(), values));
        }
        Ok(Self {
            path: path.to_path_buf(),
            kind,
            settings,
            tensors,
        })
    }

    fn error(&self, message: impl Into<String>) -> BaselineError {
        file_error(&self.path, message)
    }

    /// Parses the settings JSON.
    fn settings<T: serde::de::DeserializeOwned>(&self) -> Result<T, BaselineError> {
        serde_json::from_value(self.settings.clone())
            .map_err(|e| self.error(format!("metadata `settings`: {e}")))
    }

    /// The input standardisation of width `width` (`input.mean`, `input.std`), when
    /// `present`; the file must hold it exactly then.
    fn input(
        &self,
        present: bool,
        width: usize,
        clip: Option<f32>,
    ) -> Result<Option<Standardizer>, BaselineError> {
        let names = ["input.mean", "input.std"];
        if !present {
            if let Some(n) = names.iter().find(|n| self.tensors.contains_key(**n)) {
                return Err(self.error(format!(
                    "tensor {n} exists but the settings say standardize = false"
                )));
            }
            return Ok(None);
        }
        let take = |name: &str| -> Result<Vec<f32>, BaselineError> {
            let (s, v) = self.tensors.get(name).ok_or_else(|| {
                self.error(format!(
                    "tensor {name} is missing (the settings say standardize = true)"
                ))
            })?;
            if *s != [width] {
                return Err(
                    self.error(format!("tensor {name} has shape {s:?}, expected [{width}]"))
                );
            }
            Ok(v.clone())
        };
        let mean = take(names[0])?;
        let std = take(names[1])?;
        if let Some(i) = std.iter().position(|v| *v <= 0.0) {
            return Err(self.error(format!(
                "tensor input.std holds {} at index {i}; every value must be positive",
                std[i]
            )));
        }
        Ok(Some(Standardizer { mean, std, clip }))
    }

    /// The network saved under `prefix`, with layer widths `sizes`.
    fn network(&self, prefix: &str, sizes: &[usize]) -> Result<Mlp, BaselineError> {
        let mut layers = Vec::new();
        for (l, w) in sizes.windows(2).enumerate() {
            let (i, o) = (w[0], w[1]);
            let take = |suffix: &str, shape: Vec<usize>| -> Result<Vec<f32>, BaselineError> {
                let name = format!("{prefix}.{l}.{suffix}");
                let (s, v) = self
                    .tensors
                    .get(&name)
                    .ok_or_else(|| self.error(format!("tensor {name} is missing")))?;
                if *s != shape {
                    return Err(self.error(format!(
                        "tensor {name} has shape {s:?}, expected {shape:?} (layer widths {sizes:?})"
                    )));
                }
                Ok(v.clone())
            };
            layers.push(mlp::Linear {
                inputs: i,
                outputs: o,
                weight: take("weight", vec![o, i])?,
                bias: take("bias", vec![o])?,
            });
        }
        let extra = format!("{prefix}.{}.weight", sizes.len() - 1);
        if self.tensors.contains_key(&extra) {
            return Err(self.error(format!(
                "tensor {extra} exists but the settings give {} layers",
                sizes.len() - 1
            )));
        }
        Ok(Mlp { layers })
    }
}

/// Writes networks and settings as one safetensors file (temp + rename).
fn save_file(
    path: &Path,
    kind: BaselineKind,
    settings: &impl serde::Serialize,
    networks: &[(&str, &Mlp)],
    input: Option<&Standardizer>,
) -> Result<(), BaselineError> {
    use safetensors::tensor::TensorView;
    let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (prefix, net) in networks {
        for (l, layer) in net.layers.iter().enumerate() {
            let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
            buffers.push((
                format!("{prefix}.{l}.weight"),
                vec![layer.outputs, layer.inputs],
                bytes(&layer.weight),
            ));
            buffers.push((
                format!("{prefix}.{l}.bias"),
                vec![layer.outputs],
                bytes(&layer.bias),
            ));
        }
    }
    if let Some(st) = input {
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        buffers.push(("input.mean".into(), vec![st.mean.len()], bytes(&st.mean)));
        buffers.push(("input.std".into(), vec![st.std.len()], bytes(&st.std)));
    }
    let bad = |e: safetensors::SafeTensorError| file_error(path, e.to_string());
    let mut views = Vec::new();
    for (name, shape, bytes) in &buffers {
        views.push((
            name.clone(),
            TensorView::new(StDtype::F32, shape.clone(), bytes).map_err(bad)?,
        ));
    }
    let header = Header {
        format: FORMAT.to_string(),
        kind: kind.as_str().to_string(),
        settings: serde_json::to_value(settings).map_err(|e| file_error(path, e.to_string()))?,
    };
    let mut meta = HashMap::new();
    meta.insert(
        META_KEY.to_string(),
        serde_json::to_string(&header).map_err(|e| file_error(path, e.to_string()))?,
    );
    let bytes = safetensors::serialize(views, Some(meta)).map_err(bad)?;
    fileio::write_atomic(path, &bytes).map_err(|e| file_error(path, e.to_string()))
}

/// Checks a list of hidden widths.
fn check_hidden(name: &str, hidden: &[usize]) -> Result<(), BaselineError> {
    if hidden.is_empty() || hidden.iter().any(|h| *h == 0 || *h > 65536) {
        return Err(BaselineError::Settings(format!(
            "{name} = {hidden:?}: give at least one hidden width, each in 1..=65536"
        )));
    }
    Ok(())
}

/// Checks the optimiser settings shared by both kinds.
fn check_training(steps: usize, batch: usize, lr: f64) -> Result<(), BaselineError> {
    if steps == 0 || batch == 0 || batch > 1 << 20 {
        return Err(BaselineError::Settings(format!(
            "steps = {steps} and batch = {batch} must be at least 1 (batch at most 2^20)"
        )));
    }
    if !(lr.is_finite() && lr > 0.0) {
        return Err(BaselineError::Settings(format!(
            "lr = {lr} must be a positive number"
        )));
    }
    Ok(())
}
