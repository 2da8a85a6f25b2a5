//! RND-DAgger (Biré, Kobanda, Denoyer, Portelas; ICLR 2025, arXiv:2411.01894).
//!
//! - Novelty `m_t = ‖f_targ(s_t) − f_pred(s_t)‖²`: `f_targ` is a frozen, randomly initialised
//!   MLP; `f_pred` (same widths, its own initialisation) is trained by Adam to reproduce it
//!   (loss: the batch mean of `m`) on the training data's observations.
//! - `lambda = lambda_multiple x` the mean of `m` over the training observations after training
//!   (`lambda_multiple = 2`, the reimplementation's `lambda_threshold = 2.0`).
//! - The expert takes control when `m_t > lambda` (one evaluation suffices); it keeps control
//!   until `m_t <= lambda` at `W_rec` consecutive evaluations ("minimal expert time",
//!   `min_demo_time = 5`; the benchmark also runs 30), a high value starting the count again.
//!   The original counts environment steps; here the count is of evaluations, at the operator
//!   evaluation rate of the schedule.
//! - RND is state-only: no action comparison. The state is the normalised visual embedding
//!   (see [`super`]); the optional historic context (stacked past observations) is not
//!   implemented (the reimplementation's default length is 0).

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

/// RND-DAgger's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RndSettings {
    /// Hidden widths of the target and the predictor.
    pub hidden: Vec<usize>,
    /// Output width (the RND embedding).
    pub out_dim: usize,
    /// Adam steps of the predictor.
    pub steps: usize,
    /// Batch size (drawn with replacement).
    pub batch: usize,
    /// Learning rate.
    pub lr: f64,
    /// Seed of both initialisations and the batches.
    pub seed: u64,
    /// Standardise each input dimension by the training observations' mean and standard
    /// deviation and clip to `[-5, 5]`, as RND's observation normalisation (Burda et al.).
    /// Off by default: on L2-normalised embeddings it made held-out in-distribution steps
    /// cross `lambda` far more often (the simulator's ACT embeddings: 77 % of the held-out
    /// demonstrations' steps instead of 8 %; synthetic checks likewise), the predictor fitting
    /// standardised noise.
    pub standardize: bool,
    /// `lambda = lambda_multiple x mean training score`.
    pub lambda_multiple: f64,
    /// `W_rec`: consecutive evaluations with `m_t <= lambda` before the policy resumes.
    pub dwell: usize,
}

impl Default for RndSettings {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            out_dim: 64,
            steps: 2000,
            batch: 100,
            lr: 1e-3,
            seed: 0,
            standardize: false,
            lambda_multiple: 2.0,
            dwell: 5,
        }
    }
}

impl RndSettings {
    /// Checks every value, naming the one out of range.
    pub fn validate(&self) -> Result<(), BaselineError> {
        check_hidden("hidden", &self.hidden)?;
        if self.out_dim == 0 || self.out_dim > 65536 {
            return Err(BaselineError::Settings(format!(
                "out_dim = {} must be in 1..=65536",
                self.out_dim
            )));
        }
        if !(self.lambda_multiple.is_finite() && self.lambda_multiple > 0.0) {
            return Err(BaselineError::Settings(format!(
                "lambda_multiple = {} must be a positive number",
                self.lambda_multiple
            )));
        }
        if self.dwell == 0 || self.dwell > 1 << 20 {
            return Err(BaselineError::Settings(format!(
                "dwell (W_rec) = {} must be in 1..=2^20",
                self.dwell
            )));
        }
        check_training(self.steps, self.batch, self.lr)
    }

    fn sizes(&self, inputs: usize) -> Vec<usize> {
        let mut s = vec![inputs];
        s.extend(&self.hidden);
        s.push(self.out_dim);
        s
    }
}

/// The clip bound of RND's standardised observations.
const CLIP: f32 = 5.0;

/// `‖a − b‖²` in f64.
fn squared(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let d = (*x - *y) as f64;
            d * d
        })
        .sum()
}

/// The mean of `m` over `scores` (the training scores): `lambda / lambda_multiple`.
pub fn mean_score(scores: &[f64]) -> f64 {
    scores.iter().sum::<f64>() / scores.len() as f64
}

/// A fitted RND-DAgger: both networks and the training scores' mean.
#[derive(Debug, Clone, PartialEq)]
pub struct RndFit {
    /// The settings (the dwell and the multiple may be changed before use).
    pub settings: RndSettings,
    /// `C`.
    pub views: usize,
    /// `D`.
    pub dim: usize,
    /// Mean `m` over the training observations after training.
    pub mean_score: f64,
    /// Training samples (steps).
    pub samples: usize,
    /// The input standardisation of both networks (`settings.standardize`).
    pub input: Option<Standardizer>,
    /// `f_targ` (frozen).
    pub target: Mlp,
    /// `f_pred`.
    pub predictor: Mlp,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Stored {
    settings: RndSettings,
    views: usize,
    dim: usize,
    mean_score: f64,
    samples: usize,
}

impl RndFit {
    /// Fits the predictor on the observations of `trajectories` (see the module docs).
    pub fn fit(trajectories: &[Trajectory], settings: &RndSettings) -> Result<Self, BaselineError> {
        Self::fit_with_progress(trajectories, settings, &mut |_, _| {})
    }

    /// [`RndFit::fit`], calling `progress(step, batch mean m)` after every Adam step.
    pub fn fit_with_progress(
        trajectories: &[Trajectory],
        settings: &RndSettings,
        progress: &mut dyn FnMut(usize, f64),
    ) -> Result<Self, BaselineError> {
        settings.validate()?;
        let (views, dim, mut x) = observations(trajectories)?;
        let width = views * dim;
        let n = x.len() / width;
        let input = settings
            .standardize
            .then(|| Standardizer::fit(&x, width, Some(CLIP)));
        if let Some(st) = &input {
            let raw = x.clone();
            st.apply(&raw, &mut x);
        }
        let sizes = settings.sizes(width);
        let target = Mlp::new(&sizes, &mut Rng::new(settings.seed));
        let mut predictor = Mlp::new(&sizes, &mut Rng::new(settings.seed ^ 0x0DD5_EED0_F00D_0001));
        let out = settings.out_dim;
        let mut trace = Trace::default();
        // The frozen target's outputs, once.
        let mut y = Vec::with_capacity(n * out);
        for rows in x.chunks(1024 * width) {
            target.forward(rows, rows.len() / width, &mut trace);
            y.extend_from_slice(trace.output());
        }
        let mut sampler = Rng::new(settings.seed ^ 0x5A5A_0002_BA5E_11E5);
        let mut adam = Adam::new(&predictor, settings.lr as f32);
        let mut grads = Grads::default();
        let b = settings.batch;
        let mut xb = vec![0.0f32; b * width];
        let mut yb = vec![0.0f32; b * out];
        let mut grad = vec![0.0f32; b * out];
        for step in 0..settings.steps {
            for r in 0..b {
                let i = sampler.below(n as u64) as usize;
                xb[r * width..(r + 1) * width].copy_from_slice(&x[i * width..(i + 1) * width]);
                yb[r * out..(r + 1) * out].copy_from_slice(&y[i * out..(i + 1) * out]);
            }
            predictor.forward(&xb, b, &mut trace);
            // d (mean over the batch of ‖p − t‖²) / dp = 2 (p − t) / b.
            let mut loss = 0.0f64;
            for ((g, p), t) in grad.iter_mut().zip(trace.output()).zip(&yb) {
                let e = p - t;
                loss += (e as f64) * (e as f64);
                *g = 2.0 * e / b as f32;
            }
            predictor.backward(&trace, &grad, b, &mut grads);
            adam.step(&mut predictor, &grads);
            progress(step + 1, loss / b as f64);
        }
        if !predictor.is_finite() {
            return Err(BaselineError::Data(
                "training diverged (non-finite predictor weights); lower lr".into(),
            ));
        }
        let mut scores = Vec::with_capacity(n);
        for (rows, targets) in x.chunks(1024 * width).zip(y.chunks(1024 * out)) {
            predictor.forward(rows, rows.len() / width, &mut trace);
            scores.extend(
                trace
                    .output()
                    .chunks_exact(out)
                    .zip(targets.chunks_exact(out))
                    .map(|(p, t)| squared(p, t)),
            );
        }
        Ok(Self {
            settings: settings.clone(),
            views,
            dim,
            // f32 precision: the value goes through the JSON settings and must load equal.
            mean_score: mean_score(&scores) as f32 as f64,
            samples: n,
            input,
            target,
            predictor,
        })
    }

    /// `m = ‖f_targ(s) − f_pred(s)‖²` of one observation (`[C * D]`, normalised as a query's).
    pub fn score(&self, observation: &[f32], trace: &mut Trace) -> f64 {
        self.score_with(observation, trace, &mut Trace::default())
    }

    /// [`RndFit::score`] with both networks' buffers given (no allocation once they are
    /// grown).
    pub fn score_with(
        &self,
        observation: &[f32],
        target: &mut Trace,
        predictor: &mut Trace,
    ) -> f64 {
        let input = self.input.as_ref();
        self.target.forward_with(observation, 1, input, target);
        self.predictor
            .forward_with(observation, 1, input, predictor);
        squared(predictor.output(), target.output())
    }

    /// `lambda = lambda_multiple x mean training score`.
    pub fn lambda(&self) -> f64 {
        self.settings.lambda_multiple * self.mean_score
    }

    /// The thresholds in the reading of [`super`]'s table: `-m >= -lambda` and `m <= lambda`
    /// in both modes.
    pub fn thresholds(&self) -> Thresholds {
        let l = self.lambda();
        let m = ModeThresholds {
            visual_support: -l,
            action_risk: l,
            samples: self.samples,
        };
        Thresholds {
            policy: m,
            operator: m,
        }
    }

    /// Writes the fitted baseline (safetensors: both networks, settings in the metadata),
    /// whole or not at all.
    pub fn save(&self, path: &Path) -> Result<(), BaselineError> {
        let stored = Stored {
            settings: self.settings.clone(),
            views: self.views,
            dim: self.dim,
            mean_score: self.mean_score,
            samples: self.samples,
        };
        save_file(
            path,
            BaselineKind::Rnd,
            &stored,
            &[("target", &self.target), ("predictor", &self.predictor)],
            self.input.as_ref(),
        )
    }

    pub(crate) fn from_file(file: NetworkFile) -> Result<Self, BaselineError> {
        let s: Stored = file.settings()?;
        s.settings
            .validate()
            .map_err(|e| file.error(e.to_string()))?;
        if s.views == 0 || s.dim == 0 {
            return Err(file.error(format!(
                "(C, D) = ({}, {}) must both be at least 1",
                s.views, s.dim
            )));
        }
        if !(s.mean_score.is_finite() && s.mean_score > 0.0) {
            return Err(file.error(format!(
                "mean_score = {} must be a positive number",
                s.mean_score
            )));
        }
        let sizes = s.settings.sizes(s.views * s.dim);
        let target = file.network("target", &sizes)?;
        let predictor = file.network("predictor", &sizes)?;
        let input = file.input(s.settings.standardize, s.views * s.dim, Some(CLIP))?;
        Ok(Self {
            settings: s.settings,
            views: s.views,
            dim: s.dim,
            mean_score: s.mean_score as f32 as f64,
            samples: s.samples,
            input,
            target,
            predictor,
        })
    }
}

/// The RND-DAgger monitor (see the module docs).
#[derive(Debug)]
pub struct RndDagger {
    fit: RndFit,
    auth: Authority,
    trace: Trace,
    trace_predictor: Trace,
    /// Consecutive operator-mode evaluations with `m_t <= lambda`.
    low_count: usize,
}

impl RndDagger {
    /// A monitor from a fitted RND, `start` in control.
    pub fn new(fit: RndFit, start: Mode) -> Self {
        Self {
            fit,
            auth: Authority::new(start),
            trace: Trace::default(),
            trace_predictor: Trace::default(),
            low_count: 0,
        }
    }

    /// The fitted networks and settings.
    pub fn fit(&self) -> &RndFit {
        &self.fit
    }

    /// Enables or disables authority switching (`--forced`, calibration); the dwell count
    /// still counts.
    pub fn set_switching(&mut self, on: bool) {
        self.auth.switching = on;
    }

    /// The last evaluation.
    pub fn last(&self) -> &Evaluation {
        &self.auth.last
    }

    /// The decision on a novelty `m` (the rule without the networks, for tests and replays
    /// of recorded scores).
    pub fn decide(&mut self, m: f64, step: u64) -> &Evaluation {
        let lambda = self.fit.lambda();
        let low = m <= lambda;
        let mode = self.auth.authority;
        let wants_switch = match mode {
            Mode::Policy => {
                self.low_count = 0;
                !low
            }
            Mode::Operator => {
                self.low_count = if low { self.low_count + 1 } else { 0 };
                self.low_count >= self.fit.settings.dwell
            }
        };
        let (e, switched) =
            self.auth
                .record(step, mode, Some((-m, m)), low, self.low_count, wants_switch);
        if switched {
            self.low_count = 0;
        }
        e
    }
}

impl HandoffMonitor for RndDagger {
    fn evaluate(&mut self, query: &Query, step: u64) -> Result<&Evaluation, MonitorError> {
        check_shape(query, self.fit.views, self.fit.dim, None)?;
        let m = self.fit.score_with(
            query.embeddings_f32(),
            &mut self.trace,
            &mut self.trace_predictor,
        );
        Ok(self.decide(m, step))
    }

    fn authority(&self) -> Mode {
        self.auth.authority
    }

    fn reset(&mut self, start: Mode) {
        self.auth.authority = start;
        self.low_count = 0;
    }

    fn force_authority(&mut self, mode: Mode) {
        if mode != self.auth.authority {
            self.auth.authority = mode;
            self.low_count = 0;
        }
    }
}
