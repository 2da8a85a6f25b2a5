//! LazyDAgger (Hoque et al. 2021, arXiv:2104.00053), after `ryanhoque/thriftydagger`'s
//! `thrifty/algos/lazydagger.py` (function `lazy`) and `thrifty/algos/core.py`.
//!
//! - `safety_threshold = tau_sup * sum over action dims of (high - low)^2` (`tau_sup = 0.008`).
//!   The original takes `high`/`low` from the environment's action space; here they are the
//!   per-dimension minimum and maximum of the demonstrated actions the baseline is fitted on.
//! - The safety classifier `pi_safe` (the original's `MLPClassifier`: hidden widths
//!   `(128, 128)`, ReLU, sigmoid output, BCE, Adam with `lr = 1e-3`, batches of 100 drawn with
//!   replacement, `bc_epochs * grad_steps = 5 * 500` steps) predicts whether
//!   `‖a_π(o) − a_sup‖² < safety_threshold`. Its targets: for each demonstrated step, the
//!   policy's proposal recorded at that step against the demonstrated action.
//! - Cut-in (to the operator) when `classify(o_t) < 0.5`; cut-out (back to the policy) when
//!   `‖a_π(o_t) − a_op‖² < tau_auto * safety_threshold` (`tau_auto = 0.25`), `a_π(o_t)` being
//!   the background proposal evaluated during operator control and `a_op` the operator's
//!   executed action. The classifier is not consulted for the cut-out (as in `lazy()`).
//!
//! **Which action is compared: the first action of the chunk.** The original's policy is
//! single-step: `a_π(o)` is the one action it would execute at `o`, compared with the
//! supervisor's action at the same `o`. An action-chunking policy's counterpart is the first
//! action of its chunk (what it would execute at `o_t`); the chunk mean over `H_r` would compare
//! the operator's action at `t` with actions meant for later steps, and the threshold
//! (`tau_sup * sum of range^2`) is the size of one action's squared error. The live loop also
//! knows only the operator's actions up to now: comparing `H_r` future steps would delay every
//! cut-out by `H_r` steps. Training labels use the same pair (`proposals[t][0]` against
//! `actions[t]`), so the classifier learns exactly the quantity the cut-out tests.
//!
//! Where this differs from the original: the observation is the normalised visual embedding
//! (the query holds no state; see [`super`]), standardised per dimension by default
//! ([`LazyDaggerSettings::standardize`] has the measurement that decided it); the policy is not trained here, so its
//! discrepancies come from the proposals recorded in the trajectories (fit on demonstrations
//! the policy was not trained on, such as the calibration set, to give the classifier the
//! unsafe examples the original's 30 % held-out share gives it); the original executes the
//! expert's action at the step where it switches back and the robot's from the next step,
//! while here the evaluation at `t` decides who executes `t` (as every monitor's does); no
//! noise is injected into the operator's actions.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::mlp::{Adam, Grads, Mlp, Standardizer, Trace};
use super::{
    check_hidden, check_shape, check_training, observations, save_file, Authority, BaselineError,
    BaselineKind, NetworkFile,
};
use crate::monitor::{Evaluation, HandoffMonitor, Mode, ModeThresholds, MonitorError, Thresholds};
use crate::query::Query;
use crate::synthetic::Rng;
use crate::trajectory::Trajectory;

/// LazyDAgger's settings (defaults: the original's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LazyDaggerSettings {
    /// `tau_sup`: the safety threshold's fraction of the squared action range.
    pub tau_sup: f64,
    /// `tau_auto`: the cut-out threshold's fraction of the safety threshold.
    pub tau_auto: f64,
    /// Hidden widths of the classifier.
    pub hidden: Vec<usize>,
    /// Adam steps.
    pub steps: usize,
    /// Batch size (drawn with replacement).
    pub batch: usize,
    /// Learning rate.
    pub lr: f64,
    /// Seed of the initialisation and the batches.
    pub seed: u64,
    /// Standardise each input dimension by the training observations' mean and standard
    /// deviation before the classifier. Not in the original (its low-dimensional states have
    /// commensurate scales), but on by default: on the simulator's ACT embeddings (3 x 64,
    /// about 2-7 % unsafe steps) the unstandardised classifier learned the majority class and
    /// caught none of the held-out unsafe steps (0/31, 0/23), the standardised one 10/31 and
    /// 14/23 (with 48 and 0 false alarms in about 1000 safe steps).
    pub standardize: bool,
    /// The operator action of step `s` serves an evaluation at step `t` if
    /// `0 <= t - s <= max_action_lag` (the live loop learns the operator's action of a step
    /// after that step's observation was sent to the policy, so it can be one step behind).
    pub max_action_lag: u64,
}

impl Default for LazyDaggerSettings {
    fn default() -> Self {
        Self {
            tau_sup: 0.008,
            tau_auto: 0.25,
            hidden: vec![128, 128],
            steps: 2500,
            batch: 100,
            lr: 1e-3,
            seed: 0,
            standardize: true,
            max_action_lag: 1,
        }
    }
}

impl LazyDaggerSettings {
    /// Checks every value, naming the one out of range.
    pub fn validate(&self) -> Result<(), BaselineError> {
        for (name, v) in [("tau_sup", self.tau_sup), ("tau_auto", self.tau_auto)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(BaselineError::Settings(format!(
                    "{name} = {v} must be a positive number"
                )));
            }
        }
        check_hidden("hidden", &self.hidden)?;
        check_training(self.steps, self.batch, self.lr)
    }
}

/// `tau_sup * sum_k (high_k - low_k)^2`: the original's `safety_threshold`.
pub fn safety_threshold(low: &[f64], high: &[f64], tau_sup: f64) -> f64 {
    tau_sup
        * low
            .iter()
            .zip(high)
            .map(|(l, h)| (h - l) * (h - l))
            .sum::<f64>()
}

/// `sum_k (a_k - b_k)^2` (the original's `sum((a - a_expert) ** 2)`), in f64.
pub fn squared_distance(a: &[f64], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = x - *y as f64;
            d * d
        })
        .sum()
}

/// Per-step discrepancy `‖proposals[t][0] − actions[t]‖²` of every step of the trajectories,
/// in order.
pub fn discrepancies(trajectories: &[Trajectory]) -> Result<Vec<f64>, BaselineError> {
    let mut out = Vec::new();
    for t in trajectories {
        let name = t.path.display();
        let actions = t
            .actions
            .as_ref()
            .ok_or_else(|| BaselineError::Data(format!("{name}: no actions")))?;
        if t.proposals.is_none() {
            return Err(BaselineError::Data(format!("{name}: no proposals")));
        }
        let a = t.action_dim;
        for step in 0..t.steps {
            let first: Vec<f64> = t.proposal(step).expect("checked")[..a]
                .iter()
                .map(|v| *v as f64)
                .collect();
            out.push(squared_distance(&first, &actions[step * a..(step + 1) * a]));
        }
    }
    Ok(out)
}

/// A fitted LazyDAgger: the classifier and what its thresholds came from.
#[derive(Debug, Clone, PartialEq)]
pub struct LazyDaggerFit {
    /// The settings it was fitted with.
    pub settings: LazyDaggerSettings,
    /// `C`.
    pub views: usize,
    /// `D`.
    pub dim: usize,
    /// `A`.
    pub action_dim: usize,
    /// Per-dimension minimum of the demonstrated actions.
    pub low: Vec<f64>,
    /// Per-dimension maximum of the demonstrated actions.
    pub high: Vec<f64>,
    /// `tau_sup * sum (high - low)^2`.
    pub safety_threshold: f64,
    /// Training samples (steps).
    pub samples: usize,
    /// Share of training steps labelled unsafe (the original prints it; SafeDAgger had ~20 %).
    pub unsafe_fraction: f64,
    /// Share of training steps the classifier labels correctly (at 0.5).
    pub train_accuracy: f64,
    /// The classifier's input standardisation (`settings.standardize`).
    pub input: Option<Standardizer>,
    /// `pi_safe`: `[C * D] -> hidden -> 1` logit.
    pub classifier: Mlp,
}

/// What the file's `settings` metadata holds.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Stored {
    settings: LazyDaggerSettings,
    views: usize,
    dim: usize,
    action_dim: usize,
    low: Vec<f64>,
    high: Vec<f64>,
    safety_threshold: f64,
    samples: usize,
    unsafe_fraction: f64,
    train_accuracy: f64,
}

/// `v` at f32 precision (values that go through the JSON settings: equal after loading).
fn f32_exact(v: f64) -> f64 {
    v as f32 as f64
}

fn sigmoid(z: f32) -> f64 {
    1.0 / (1.0 + (-(z as f64)).exp())
}

impl LazyDaggerFit {
    /// Fits the classifier on demonstrations with recorded proposals (see the module docs).
    pub fn fit(
        trajectories: &[Trajectory],
        settings: &LazyDaggerSettings,
    ) -> Result<Self, BaselineError> {
        Self::fit_with_progress(trajectories, settings, &mut |_, _| {})
    }

    /// [`LazyDaggerFit::fit`], calling `progress(step, batch BCE loss)` after every Adam step.
    pub fn fit_with_progress(
        trajectories: &[Trajectory],
        settings: &LazyDaggerSettings,
        progress: &mut dyn FnMut(usize, f64),
    ) -> Result<Self, BaselineError> {
        settings.validate()?;
        let first = trajectories
            .first()
            .ok_or_else(|| BaselineError::Data("no trajectories".into()))?;
        let a = first.action_dim;
        if a == 0 {
            return Err(BaselineError::Data(format!(
                "{}: no actions",
                first.path.display()
            )));
        }
        if let Some(t) = trajectories.iter().find(|t| t.action_dim != a) {
            return Err(BaselineError::Data(format!(
                "{}: A = {} but {} has A = {a}",
                t.path.display(),
                t.action_dim,
                first.path.display()
            )));
        }
        let disc = discrepancies(trajectories)?;
        let mut low = vec![f64::INFINITY; a];
        let mut high = vec![f64::NEG_INFINITY; a];
        for t in trajectories {
            for row in t.actions.as_ref().expect("checked").chunks_exact(a) {
                for k in 0..a {
                    low[k] = low[k].min(row[k] as f64);
                    high[k] = high[k].max(row[k] as f64);
                }
            }
        }
        let threshold = safety_threshold(&low, &high, settings.tau_sup);
        // Stored through JSON: kept to f32 precision so that a loaded file is the same fit.
        if threshold.is_nan() || threshold <= 0.0 {
            return Err(BaselineError::Data(
                "the demonstrated actions do not vary in any dimension: the safety threshold \
                 (tau_sup x sum of squared ranges) is 0"
                    .into(),
            ));
        }
        let (views, dim, mut x) = observations(trajectories)?;
        let width = views * dim;
        let n = disc.len();
        let input = settings
            .standardize
            .then(|| Standardizer::fit(&x, width, None));
        if let Some(st) = &input {
            let raw = x.clone();
            st.apply(&raw, &mut x);
        }
        debug_assert_eq!(x.len(), n * width);
        let y: Vec<f32> = disc
            .iter()
            .map(|d| if *d < threshold { 1.0 } else { 0.0 })
            .collect();
        let unsafe_fraction = y.iter().filter(|v| **v == 0.0).count() as f64 / n as f64;

        let mut sizes = vec![width];
        sizes.extend(&settings.hidden);
        sizes.push(1);
        let mut init = Rng::new(settings.seed);
        let mut classifier = Mlp::new(&sizes, &mut init);
        let mut sampler = Rng::new(settings.seed ^ 0x5A5A_0001_BA5E_11E5);
        let mut adam = Adam::new(&classifier, settings.lr as f32);
        let (mut trace, mut grads) = (Trace::default(), Grads::default());
        let b = settings.batch;
        let mut xb = vec![0.0f32; b * width];
        let mut yb = vec![0.0f32; b];
        let mut grad = vec![0.0f32; b];
        for step in 0..settings.steps {
            for r in 0..b {
                let i = sampler.below(n as u64) as usize;
                xb[r * width..(r + 1) * width].copy_from_slice(&x[i * width..(i + 1) * width]);
                yb[r] = y[i];
            }
            classifier.forward(&xb, b, &mut trace);
            // d BCE(sigmoid(z), y) / dz, averaged over the batch; the loss with PyTorch's
            // BCELoss clamp of log at -100.
            let mut loss = 0.0;
            for ((g, z), t) in grad.iter_mut().zip(trace.output()).zip(&yb) {
                let p = sigmoid(*z);
                let t = *t as f64;
                loss -= t * p.ln().max(-100.0) + (1.0 - t) * (1.0 - p).ln().max(-100.0);
                *g = ((p - t) / b as f64) as f32;
            }
            classifier.backward(&trace, &grad, b, &mut grads);
            adam.step(&mut classifier, &grads);
            progress(step + 1, loss / b as f64);
        }
        if !classifier.is_finite() {
            return Err(BaselineError::Data(
                "training diverged (non-finite classifier weights); lower lr".into(),
            ));
        }
        let mut correct = 0usize;
        for (rows, labels) in x.chunks(1024 * width).zip(y.chunks(1024)) {
            classifier.forward(rows, labels.len(), &mut trace);
            correct += trace
                .output()
                .iter()
                .zip(labels)
                .filter(|(z, t)| (sigmoid(**z) >= 0.5) == (**t == 1.0))
                .count();
        }
        Ok(Self {
            settings: settings.clone(),
            views,
            dim,
            action_dim: a,
            low,
            high,
            safety_threshold: threshold,
            samples: n,
            unsafe_fraction: f32_exact(unsafe_fraction),
            train_accuracy: f32_exact(correct as f64 / n as f64),
            input,
            classifier,
        })
    }

    /// `pi_safe(o)`: the probability that the policy's action at `o` is safe (`[C * D]`,
    /// normalised as a query's).
    pub fn classify(&self, observation: &[f32], trace: &mut Trace) -> f64 {
        self.classifier
            .forward_with(observation, 1, self.input.as_ref(), trace);
        sigmoid(trace.output()[0])
    }

    /// The thresholds in the reading of [`super`]'s table: policy mode accepts while
    /// `P(safe) >= 0.5` (`1 - P(safe) <= 0.5`); operator mode accepts (and cuts out) when the
    /// normalised discrepancy is below `tau_auto` (strictly, as the original's `<`; the
    /// recorded column says `<=`).
    pub fn thresholds(&self) -> Thresholds {
        Thresholds {
            policy: ModeThresholds {
                visual_support: 0.5,
                action_risk: 0.5,
                samples: self.samples,
            },
            operator: ModeThresholds {
                visual_support: 0.0,
                action_risk: self.settings.tau_auto,
                samples: self.samples,
            },
        }
    }

    /// Writes the fitted baseline (safetensors: the classifier's layers, settings in the
    /// metadata), whole or not at all.
    pub fn save(&self, path: &Path) -> Result<(), BaselineError> {
        let stored = Stored {
            settings: self.settings.clone(),
            views: self.views,
            dim: self.dim,
            action_dim: self.action_dim,
            low: self.low.clone(),
            high: self.high.clone(),
            safety_threshold: self.safety_threshold,
            samples: self.samples,
            unsafe_fraction: self.unsafe_fraction,
            train_accuracy: self.train_accuracy,
        };
        save_file(
            path,
            BaselineKind::LazyDagger,
            &stored,
            &[("classifier", &self.classifier)],
            self.input.as_ref(),
        )
    }

    pub(crate) fn from_file(file: NetworkFile) -> Result<Self, BaselineError> {
        let s: Stored = file.settings()?;
        s.settings
            .validate()
            .map_err(|e| file.error(e.to_string()))?;
        if s.views == 0 || s.dim == 0 || s.action_dim == 0 {
            return Err(file.error(format!(
                "(C, D, A) = ({}, {}, {}) must all be at least 1",
                s.views, s.dim, s.action_dim
            )));
        }
        if s.low.len() != s.action_dim || s.high.len() != s.action_dim {
            return Err(file.error(format!(
                "low/high have {}/{} values, expected A = {}",
                s.low.len(),
                s.high.len(),
                s.action_dim
            )));
        }
        let low: Vec<f64> = s.low.iter().map(|v| f32_exact(*v)).collect();
        let high: Vec<f64> = s.high.iter().map(|v| f32_exact(*v)).collect();
        // Recomputed (the stored value is for reading), so a loaded fit decides exactly as the
        // fitted one did.
        let threshold = safety_threshold(&low, &high, s.settings.tau_sup);
        if !(threshold.is_finite() && threshold > 0.0)
            || (threshold - s.safety_threshold).abs() > 1e-9 * threshold
        {
            return Err(file.error(format!(
                "safety_threshold = {} does not match tau_sup x sum of squared ranges = {threshold}",
                s.safety_threshold
            )));
        }
        let mut sizes = vec![s.views * s.dim];
        sizes.extend(&s.settings.hidden);
        sizes.push(1);
        let classifier = file.network("classifier", &sizes)?;
        let input = file.input(s.settings.standardize, s.views * s.dim, None)?;
        Ok(Self {
            settings: s.settings,
            views: s.views,
            dim: s.dim,
            action_dim: s.action_dim,
            low,
            high,
            safety_threshold: threshold,
            samples: s.samples,
            unsafe_fraction: f32_exact(s.unsafe_fraction),
            train_accuracy: f32_exact(s.train_accuracy),
            input,
            classifier,
        })
    }
}

/// The LazyDAgger monitor (see the module docs).
#[derive(Debug)]
pub struct LazyDagger {
    fit: LazyDaggerFit,
    auth: Authority,
    trace: Trace,
    /// The latest operator action told: `(step, action)`.
    operator_action: Option<(u64, Vec<f32>)>,
    first_action: Vec<f64>,
}

impl LazyDagger {
    /// A monitor from a fitted classifier, `start` in control.
    pub fn new(fit: LazyDaggerFit, start: Mode) -> Self {
        let a = fit.action_dim;
        Self {
            fit,
            auth: Authority::new(start),
            trace: Trace::default(),
            operator_action: None,
            first_action: vec![0.0; a],
        }
    }

    /// The fitted classifier and thresholds.
    pub fn fit(&self) -> &LazyDaggerFit {
        &self.fit
    }

    /// Enables or disables authority switching (`--forced`, calibration); decisions are
    /// still made and recorded.
    pub fn set_switching(&mut self, on: bool) {
        self.auth.switching = on;
    }

    /// The last evaluation.
    pub fn last(&self) -> &Evaluation {
        &self.auth.last
    }
}

impl HandoffMonitor for LazyDagger {
    fn evaluate(&mut self, query: &Query, step: u64) -> Result<&Evaluation, MonitorError> {
        let f = &self.fit;
        check_shape(query, f.views, f.dim, Some(f.action_dim))?;
        let p_safe = f.classify(query.embeddings_f32(), &mut self.trace);
        let mode = self.auth.authority;
        let (scores, accepted, wants_switch) = match mode {
            Mode::Policy => {
                let safe = p_safe >= 0.5;
                (Some((p_safe, 1.0 - p_safe)), safe, !safe)
            }
            Mode::Operator => {
                let lag = f.settings.max_action_lag;
                match &self.operator_action {
                    Some((s, a)) if *s <= step && step - *s <= lag => {
                        self.first_action
                            .copy_from_slice(&query.actions()[..f.action_dim]);
                        let d = squared_distance(&self.first_action, a);
                        let back = d < f.settings.tau_auto * f.safety_threshold;
                        (Some((p_safe, d / f.safety_threshold)), back, back)
                    }
                    // No operator action to compare with: stay with the operator.
                    _ => (None, false, false),
                }
            }
        };
        Ok(self
            .auth
            .record(step, mode, scores, accepted, 0, wants_switch)
            .0)
    }

    fn authority(&self) -> Mode {
        self.auth.authority
    }

    fn reset(&mut self, start: Mode) {
        self.auth.authority = start;
        self.operator_action = None;
    }

    fn force_authority(&mut self, mode: Mode) {
        self.auth.authority = mode;
    }

    fn observe_operator_action(&mut self, step: u64, action: &[f32]) {
        if action.len() != self.fit.action_dim || action.iter().any(|v| !v.is_finite()) {
            // Not comparable: keep none, so that no cut-out rests on it (fail safe).
            tracing::warn!(
                step,
                len = action.len(),
                "LazyDAgger: ignoring an operator action of the wrong size or with a non-finite value"
            );
            self.operator_action = None;
            return;
        }
        match &mut self.operator_action {
            Some((s, a)) if *s <= step => {
                *s = step;
                a.copy_from_slice(action);
            }
            Some(_) => {}
            None => self.operator_action = Some((step, action.to_vec())),
        }
    }
}
