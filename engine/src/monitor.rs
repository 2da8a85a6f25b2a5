//! The AutoIntervene monitor: one [`Monitor::evaluate`] call per query runs retrieval (global
//! or phase-local), scoring, risk smoothing, the acceptance test and the bidirectional
//! authority selector (SPEC.md sections 3-5).
//!
//! Decision (mode `beta`): accepted iff `s >= theta_s^beta` and `r_bar <= theta_r^beta` and
//! the reason is neither `empty` nor `exhausted`.
//! Policy mode: accepted -> `c = 0`, otherwise `c += 1`; `c >= L_pol` -> operator.
//! Operator mode: accepted -> `c += 1`, otherwise `c = 0`; `c >= L_op` -> policy.
//! On a switch: `c = 0`, the risk history empties, the windows are dropped.

use std::collections::VecDeque;
use std::ops::Range;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::config::MonitorConfig;
use crate::memory::Memory;
use crate::query::{Query, QueryError};
use crate::retrieval::{
    candidates_for, exact_top_k, Hit, Neighbour, RetrievalBackend, RetrievalError, Scope,
};
use crate::scoring::{Scorer, Scores};
use crate::windows::{TrajectoryMatch, Windows};

/// Who controls the robot (`beta`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The policy (`pol`): phase-local retrieval.
    Policy,
    /// The operator (`op`): global retrieval over background proposals.
    Operator,
}

impl Mode {
    /// `policy` or `operator`.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Policy => "policy",
            Mode::Operator => "operator",
        }
    }
    /// The other mode.
    pub fn other(self) -> Mode {
        match self {
            Mode::Policy => Mode::Operator,
            Mode::Operator => Mode::Policy,
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "policy" => Ok(Mode::Policy),
            "operator" => Ok(Mode::Operator),
            _ => Err(format!("unknown mode {s:?}, expected policy or operator")),
        }
    }
}

/// Why an evaluation was (not) accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reason {
    /// Both thresholds met.
    Accepted,
    /// A threshold missed (or no thresholds: calibration).
    Rejected,
    /// The retrieval set was empty: no scores.
    Empty,
    /// Every phase-local window is at its trajectory's end (scored, but a rejection).
    Exhausted,
}

impl Reason {
    /// The SPEC's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::Accepted => "accepted",
            Reason::Rejected => "rejected",
            Reason::Empty => "empty",
            Reason::Exhausted => "exhausted",
        }
    }
}

/// The thresholds of one mode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeThresholds {
    /// `theta_s^beta`: the lower visual-support threshold.
    pub visual_support: f64,
    /// `theta_r^beta`: the upper action-risk threshold.
    pub action_risk: f64,
    /// Calibration samples behind them.
    pub samples: usize,
}

/// Thresholds of both modes (the `calibrate` output).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    /// Under policy control.
    pub policy: ModeThresholds,
    /// Under operator control.
    pub operator: ModeThresholds,
}

impl Thresholds {
    /// The thresholds of a mode.
    pub fn of(&self, mode: Mode) -> &ModeThresholds {
        match mode {
            Mode::Policy => &self.policy,
            Mode::Operator => &self.operator,
        }
    }

    /// Reads a thresholds JSON file and checks every number is finite.
    pub fn load(path: &std::path::Path) -> Result<Self, MonitorError> {
        let text = fileio::read_input_to_string(path).map_err(|e| MonitorError::Thresholds {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses thresholds JSON (the text of a file `origin` names in errors) and checks every
    /// number is finite.
    pub fn parse(text: &str, origin: &str) -> Result<Self, MonitorError> {
        let t: Thresholds = serde_json::from_str(text).map_err(|e| MonitorError::Thresholds {
            path: origin.to_string(),
            message: fileio::shorten(&e.to_string()),
        })?;
        for (mode, m) in [("policy", t.policy), ("operator", t.operator)] {
            if !m.visual_support.is_finite() || !m.action_risk.is_finite() {
                return Err(MonitorError::Thresholds {
                    path: origin.to_string(),
                    message: format!("{mode} thresholds must be finite numbers"),
                });
            }
        }
        Ok(t)
    }
}

/// Errors of the monitor.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    /// The configuration does not fit the memory.
    #[error("config does not fit the memory: {0}")]
    Mismatch(String),
    /// A refused query.
    #[error(transparent)]
    Query(#[from] QueryError),
    /// The retrieval backend failed.
    #[error(transparent)]
    Retrieval(#[from] RetrievalError),
    /// A task label with no entries.
    #[error("task {task:?} has no entries in the memory (tasks: {known})")]
    UnknownTask {
        /// The requested task.
        task: String,
        /// The tasks the memory has.
        known: String,
    },
    /// A thresholds file that cannot be used.
    #[error("thresholds {path}: {message}")]
    Thresholds {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// Precomputed neighbours were given where the retrieval set is not global.
    #[error("precomputed candidates apply only to operator-mode (global) evaluations")]
    NotGlobal,
}

/// The result of one evaluation. Baseline monitors fill the same fields in their own reading
/// (`crate::baselines` has the table).
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// The step `t` this evaluation decides.
    pub step: u64,
    /// The mode it was evaluated in.
    pub mode: Mode,
    /// Scores, unless the retrieval set was empty.
    pub scores: Option<Scores>,
    /// `r_bar`, when scored.
    pub smoothed_risk: Option<f64>,
    /// Whether the proposal was accepted.
    pub accepted: bool,
    /// Why.
    pub reason: Reason,
    /// The persistence counter after the decision.
    pub counter: usize,
    /// Authority after the decision.
    pub authority: Mode,
    /// Whether authority changed at this evaluation.
    pub switched: bool,
    /// Whether the phase-local windows were (re)initialised at this evaluation.
    pub windows_initialised: bool,
    /// Whether the windows were advanced by the update rule at this evaluation.
    pub windows_updated: bool,
}

/// Which parts of the method are in force: the paper's ablations leave out the visual-support
/// test, the action-risk test, or the phase-local window updates. Everything else (retrieval,
/// scores, smoothing, counters, switching) is the monitor's own, so an ablation differs from
/// the full method in exactly the part it names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ablation {
    /// Accept only if `s >= theta_s`.
    pub visual_support: bool,
    /// Accept only if `r_bar <= theta_r`.
    pub action_risk: bool,
    /// Advance the windows every `U_win` executed actions (SPEC section 4).
    pub window_updates: bool,
}

impl Default for Ablation {
    /// The full method.
    fn default() -> Self {
        Ablation {
            visual_support: true,
            action_risk: true,
            window_updates: true,
        }
    }
}

impl Ablation {
    /// The names the command line takes.
    pub const NAMES: [&'static str; 4] = [
        "full",
        "no_visual_support",
        "no_action_risk",
        "no_window_updates",
    ];

    /// The variant of a name in [`Ablation::NAMES`].
    pub fn parse(name: &str) -> Result<Self, String> {
        let full = Ablation::default();
        match name {
            "full" => Ok(full),
            "no_visual_support" => Ok(Ablation {
                visual_support: false,
                ..full
            }),
            "no_action_risk" => Ok(Ablation {
                action_risk: false,
                ..full
            }),
            "no_window_updates" => Ok(Ablation {
                window_updates: false,
                ..full
            }),
            _ => Err(format!(
                "unknown ablation `{name}` (known: {})",
                Ablation::NAMES.join(", ")
            )),
        }
    }
}

/// A handoff monitor: a query in, a decision and the authority out. AutoIntervene's
/// [`Monitor`] implements it; baselines and ablations implement it too (reusing the parts).
pub trait HandoffMonitor: Send {
    /// Evaluates the query that decides step `step` (steps count executed actions).
    fn evaluate(&mut self, query: &Query, step: u64) -> Result<&Evaluation, MonitorError>;
    /// Who controls the robot now.
    fn authority(&self) -> Mode;
    /// Starts a new episode with `start` in control.
    fn reset(&mut self, start: Mode);
    /// Forces authority (an operator's manual takeover or release); behaves like a switch.
    fn force_authority(&mut self, mode: Mode);
    /// Tells the monitor the operator's action executed at step `step` (`[A]`, robot units),
    /// for monitors whose cut-out compares the policy's background proposal with what the
    /// operator does (LazyDAgger, `crate::baselines`). Call it for steps executed under
    /// operator authority, before the evaluation that should use it (an evaluation at step
    /// `t` takes the latest action of a step `s <= t`, within the monitor's lag limit).
    /// [`crate::replay::replay`] calls it with each evaluated step's recorded action. The
    /// default ignores it (AutoIntervene's monitor has no use for it).
    fn observe_operator_action(&mut self, step: u64, action: &[f32]) {
        let _ = (step, action);
    }
}

/// Candidates asked per trajectory when windows are (re)initialised: the first pool of each
/// trajectory's exact best entry (widened where it cannot be shown exact).
const PER_TRAJECTORY_CANDIDATES: usize = 4;

/// The warm start of consecutive operator-mode (global) retrievals (temporal coherence at
/// 30 Hz): the scan's floor is the previous evaluation's exact `K`-th score less a margin, so
/// a pruning backend skips from the first row what a cold scan skips only once its selection
/// has filled. The floor is a hint: [`exact_top_k`] proves the answer or scans again without
/// it, so answers never depend on it. The margin doubles after a dropped floor and shrinks by
/// a tenth after a floor that held, within [`WarmStart::MIN_MARGIN`, 2].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarmStart {
    /// The exact `K`-th score of the last global retrieval, while the run of them goes on.
    pub kth: Option<f64>,
    /// Current margin below `kth`.
    pub margin: f64,
    /// Global retrievals that had a floor.
    pub floored: u64,
    /// Of those, the ones whose floor was too optimistic (scanned again without it).
    pub dropped: u64,
}

impl WarmStart {
    /// The smallest margin.
    pub const MIN_MARGIN: f64 = 0.01;

    fn new() -> Self {
        Self {
            kth: None,
            margin: 0.05,
            floored: 0,
            dropped: 0,
        }
    }

    /// The floor for the next scan (`-inf` without a previous score), rounded down to f32.
    fn floor(&self) -> f32 {
        match self.kth {
            None => f32::NEG_INFINITY,
            Some(s) => {
                let f = s - self.margin;
                let r = f as f32;
                if r as f64 > f {
                    r.next_down()
                } else {
                    r
                }
            }
        }
    }

    fn record(&mut self, floor: f32, search: crate::retrieval::ExactSearch, kth: Option<f64>) {
        if floor > f32::NEG_INFINITY {
            self.floored += 1;
            if search.floor_dropped {
                self.dropped += 1;
                self.margin = (self.margin * 2.0).min(2.0);
            } else {
                self.margin = (self.margin * 0.9).max(Self::MIN_MARGIN);
            }
        }
        self.kth = kth;
    }
}

/// The AutoIntervene monitor (see the module docs).
///
/// One `evaluate` per scheduled step: retrieval (phase-local windows under policy authority,
/// the whole memory under operator authority), scoring, smoothing, the decision and the
/// authority after it.
///
/// ```
/// use std::sync::Arc;
/// use engine::config::MonitorConfig;
/// use engine::memory::{BuildOptions, Dtype, Memory};
/// use engine::monitor::{HandoffMonitor, Mode, ModeThresholds, Monitor, Thresholds};
/// use engine::query::Query;
/// use engine::retrieval::{CpuBackend, CpuOptions};
/// use engine::synthetic::{self, Spec};
///
/// // Four demonstrations of 60 steps, C = 3 views of D = 32, A = 14 (synthetic).
/// let spec = Spec::default();
/// let demos = synthetic::trajectories(&spec);
/// let memory = Arc::new(Memory::build(
///     &demos,
///     BuildOptions { chunk_steps: 10, dtype: Dtype::F32, shard_entries: None, compact: false },
/// )?);
/// let config = MonitorConfig { views: 3, chunk_steps: 10, k: 4, m: 2, j: 2, b: 8, ..MonitorConfig::default() };
/// let accept = ModeThresholds { visual_support: 0.5, action_risk: 5.0, samples: 0 };
/// let thresholds = Thresholds { policy: accept, operator: accept };
/// let backend = CpuBackend::new(memory.clone(), CpuOptions::default())?;
/// let mut monitor = Monitor::new(Box::new(backend), &config, Some(thresholds), Mode::Policy)?;
///
/// // A proposal that replays a demonstration: what the policy sees, and the actions taken.
/// let demo = &demos[0];
/// let actions = demo.actions.as_ref().unwrap();
/// let mut query = Query::with_shape(3, 32, 10, 14);
/// query.set(demo.step_embeddings(20), &actions[20 * 14..30 * 14])?;
/// let e = monitor.evaluate(&query, 20)?;
/// assert!(e.accepted);
/// assert_eq!(e.authority, Mode::Policy);
/// let scores = e.scores.as_ref().unwrap();
/// // The memory holds this very step: it is a reference, at similarity 1 and distance 0.
/// let exact = scores.references.iter().find(|r| (r.trajectory, r.u) == (0, 20)).unwrap();
/// assert!(exact.similarity > 0.999_999 && exact.distance < 1e-9);
/// assert!(scores.visual_support > 0.5 && scores.action_risk < 5.0);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct Monitor {
    memory: Arc<Memory>,
    backend: Box<dyn RetrievalBackend>,
    config: MonitorConfig,
    thresholds: Option<Thresholds>,
    switching: bool,
    ablation: Ablation,
    authority: Mode,
    counter: usize,
    history: VecDeque<f64>,
    windows: Option<Windows>,
    /// Entries the monitor may use (one task's), or all.
    restrict: Option<Vec<Range<u32>>>,
    /// Trajectories in scope, as entry ranges (for window initialisation).
    segments: Vec<Range<u32>>,
    segment_trajectory: Vec<usize>,
    scorer: Scorer,
    hits: Vec<Vec<Hit>>,
    segment_hits: Vec<Vec<Hit>>,
    neighbours: Vec<Neighbour>,
    matches: Vec<TrajectoryMatch>,
    ranges: Vec<Range<u32>>,
    row: Vec<f64>,
    warm: WarmStart,
    last: Evaluation,
}

impl std::fmt::Debug for Monitor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Monitor")
            .field("backend", &self.backend.name())
            .field("authority", &self.authority)
            .field("counter", &self.counter)
            .field("windows", &self.windows)
            .finish_non_exhaustive()
    }
}

impl Monitor {
    /// A monitor over the backend's memory. `thresholds` may be `None` (calibration: nothing is
    /// accepted). Checks that the config fits the memory (`C`, `H_r`, groups within `A`).
    pub fn new(
        backend: Box<dyn RetrievalBackend>,
        config: &MonitorConfig,
        thresholds: Option<Thresholds>,
        start: Mode,
    ) -> Result<Self, MonitorError> {
        let memory = backend.memory().clone();
        if config.views != memory.views() {
            return Err(MonitorError::Mismatch(format!(
                "monitor.views = {} but the memory has C = {}",
                config.views,
                memory.views()
            )));
        }
        if config.chunk_steps != memory.chunk_steps() {
            return Err(MonitorError::Mismatch(format!(
                "monitor.chunk_steps = {} but the memory was built with H_r = {}",
                config.chunk_steps,
                memory.chunk_steps()
            )));
        }
        for g in &config.groups {
            if g.dims[1] > memory.action_dim() || g.dims[0] >= g.dims[1] {
                return Err(MonitorError::Mismatch(format!(
                    "group {:?} dims {:?} do not fit A = {}",
                    g.name,
                    g.dims,
                    memory.action_dim()
                )));
            }
        }
        let scorer = Scorer::new(
            config.groups.iter().map(|g| g.range()).collect(),
            config.m,
            memory.sigma(),
        );
        let mut m = Self {
            memory,
            backend,
            config: config.clone(),
            thresholds,
            switching: true,
            ablation: Ablation::default(),
            authority: start,
            counter: 0,
            history: VecDeque::with_capacity(config.w + 1),
            windows: None,
            restrict: None,
            segments: Vec::new(),
            segment_trajectory: Vec::new(),
            scorer,
            hits: Vec::new(),
            segment_hits: Vec::new(),
            neighbours: Vec::new(),
            matches: Vec::new(),
            ranges: Vec::new(),
            row: Vec::new(),
            warm: WarmStart::new(),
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
        };
        m.set_segments();
        Ok(m)
    }

    /// Restricts retrieval to the entries of trajectories labelled `task` (a multi-task memory
    /// serving one task).
    pub fn restrict_to_task(&mut self, task: &str) -> Result<(), MonitorError> {
        let ranges = self.memory.task_ranges(task);
        if ranges.is_empty() {
            let mut known: Vec<String> = self
                .memory
                .summary()
                .tasks
                .into_iter()
                .map(|(t, _)| t.unwrap_or_else(|| "<none>".into()))
                .collect();
            known.dedup();
            return Err(MonitorError::UnknownTask {
                task: task.to_string(),
                known: known.join(", "),
            });
        }
        let mut ranges = ranges;
        crate::retrieval::normalize_ranges(&mut ranges);
        self.restrict = Some(ranges);
        self.set_segments();
        self.windows = None;
        self.warm.kth = None;
        Ok(())
    }

    fn set_segments(&mut self) {
        self.segments.clear();
        self.segment_trajectory.clear();
        for (i, t) in self.memory.trajectories().iter().enumerate() {
            let r = t.entry_range();
            let inside = match &self.restrict {
                None => true,
                Some(rs) => rs.iter().any(|x| x.start <= r.start && r.end <= x.end),
            };
            if inside {
                self.segments.push(r);
                self.segment_trajectory.push(i);
            }
        }
    }

    /// Enables or disables authority switching (`--forced`, calibration). Counters still count.
    pub fn set_switching(&mut self, on: bool) {
        self.switching = on;
    }

    /// Leaves parts of the method out (the paper's ablations); the default is the full method.
    pub fn set_ablation(&mut self, ablation: Ablation) {
        self.ablation = ablation;
    }

    /// Sets or clears the thresholds (`None`: nothing is accepted, as during calibration).
    pub fn set_thresholds(&mut self, thresholds: Option<Thresholds>) {
        self.thresholds = thresholds;
    }

    /// Batched global retrieval for [`Monitor::evaluate_with_candidates`]: the `k` best
    /// candidates of each query (`[n][C][D]`, normalised) over the operator-mode scope.
    pub fn batch_candidates(
        &mut self,
        queries: &[f32],
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), MonitorError> {
        let scope = match &self.restrict {
            None => Scope::All,
            Some(r) => Scope::Ranges(r),
        };
        self.backend.top_k(queries, scope, k, out)?;
        Ok(())
    }

    /// The memory.
    pub fn memory(&self) -> &Arc<Memory> {
        &self.memory
    }

    /// The backend's name.
    pub fn backend_name(&self) -> String {
        self.backend.name()
    }

    /// The retrieval backend (its counters, for benchmarks).
    pub fn backend(&self) -> &dyn RetrievalBackend {
        self.backend.as_ref()
    }

    /// The current phase-local windows (policy mode, after initialisation).
    pub fn windows(&self) -> Option<&Windows> {
        self.windows.as_ref()
    }

    /// The monitor configuration.
    pub fn config(&self) -> &MonitorConfig {
        &self.config
    }

    /// An empty query of this monitor's shape.
    pub fn new_query(&self) -> Query {
        Query::with_shape(
            self.memory.views(),
            self.memory.dim(),
            self.memory.chunk_steps(),
            self.memory.action_dim(),
        )
    }

    fn check_query(&self, query: &Query) -> Result<(), MonitorError> {
        let want = (
            self.memory.views(),
            self.memory.dim(),
            self.memory.chunk_steps(),
            self.memory.action_dim(),
        );
        if query.shape() != want {
            return Err(MonitorError::Mismatch(format!(
                "query shape (C, D, H_r, A) = {:?} but the memory has {:?}",
                query.shape(),
                want
            )));
        }
        Ok(())
    }

    /// (Re)initialises the windows from a global match of `query` over the trajectories in scope.
    fn initialise_windows(&mut self, query: &Query, step: u64) -> Result<(), MonitorError> {
        self.backend.top_k_per_segment(
            query.embeddings_f32(),
            &self.segments,
            PER_TRAJECTORY_CANDIDATES,
            &mut self.hits,
        )?;
        self.matches.clear();
        for s in 0..self.segments.len() {
            if self.hits[s].is_empty() {
                continue;
            }
            // Each trajectory's best entry, exactly: the f32 pool is rescored in f64 and
            // widened within this trajectory's entries until it provably holds the best (many
            // entries within the scan's rounding of each other: a robot standing still).
            self.segment_hits.resize_with(1, Vec::new);
            self.segment_hits[0].clear();
            self.segment_hits[0].extend_from_slice(&self.hits[s]);
            let segment = [self.segments[s].clone()];
            exact_top_k(
                self.backend.as_mut(),
                query.embeddings_f32(),
                query.embeddings_f64(),
                Scope::Ranges(&segment),
                1,
                PER_TRAJECTORY_CANDIDATES,
                f32::NEG_INFINITY,
                usize::MAX,
                &mut self.segment_hits,
                &mut self.row,
                &mut self.neighbours,
            )?;
            let best = self.neighbours[0];
            let (trajectory, u) = self.memory.locate(best.entry);
            debug_assert_eq!(trajectory, self.segment_trajectory[s]);
            self.matches.push(TrajectoryMatch {
                trajectory,
                u,
                score: best.score,
            });
        }
        self.windows = Some(Windows::initialise(
            &self.memory,
            &mut self.matches,
            self.config.j,
            self.config.b,
            step,
        ));
        Ok(())
    }

    /// Evaluates the query deciding step `step` with candidates the caller already retrieved
    /// over the whole scope (the batched calibration path). Operator mode only.
    pub fn evaluate_with_candidates(
        &mut self,
        query: &Query,
        step: u64,
        hits: &[Hit],
    ) -> Result<&Evaluation, MonitorError> {
        self.check_query(query)?;
        if self.authority != Mode::Operator {
            return Err(MonitorError::NotGlobal);
        }
        self.neighbours.clear();
        // The caller's pool, widened by a search of its own when it cannot be shown exact.
        self.hits.resize_with(1, Vec::new);
        self.hits[0].clear();
        self.hits[0].extend_from_slice(hits);
        let scope = match &self.restrict {
            None => Scope::All,
            Some(r) => Scope::Ranges(r),
        };
        exact_top_k(
            self.backend.as_mut(),
            query.embeddings_f32(),
            query.embeddings_f64(),
            scope,
            self.config.k,
            hits.len().max(candidates_for(self.config.k)),
            f32::NEG_INFINITY,
            usize::MAX,
            &mut self.hits,
            &mut self.row,
            &mut self.neighbours,
        )?;
        self.decide(query, step, false, false)
    }

    /// The scope of an operator-mode evaluation, for callers batching global retrievals.
    pub fn global_scope(&self) -> Scope<'_> {
        match &self.restrict {
            None => Scope::All,
            Some(r) => Scope::Ranges(r),
        }
    }

    fn retrieve(&mut self, query: &Query, step: u64) -> Result<(bool, bool), MonitorError> {
        let k = self.config.k;
        let mut initialised = false;
        let mut exhausted = false;
        let mut floor = f32::NEG_INFINITY;
        match self.authority {
            Mode::Operator => {
                let scope = match &self.restrict {
                    None => Scope::All,
                    Some(r) => Scope::Ranges(r),
                };
                if scope.count(self.memory.len()) == 0 {
                    self.neighbours.clear();
                    return Ok((false, false));
                }
                floor = self.warm.floor();
                self.backend.top_k_above(
                    query.embeddings_f32(),
                    scope,
                    candidates_for(k),
                    floor,
                    &mut self.hits,
                )?;
            }
            Mode::Policy => {
                if self.windows.is_none() {
                    self.initialise_windows(query, step)?;
                    initialised = true;
                }
                let windows = self.windows.as_ref().expect("initialised above");
                windows.ranges(&self.memory, &mut self.ranges);
                exhausted = windows.exhausted();
                if self.ranges.is_empty() {
                    self.neighbours.clear();
                    return Ok((initialised, exhausted));
                }
                self.backend.top_k(
                    query.embeddings_f32(),
                    Scope::Ranges(&self.ranges),
                    candidates_for(k),
                    &mut self.hits,
                )?;
            }
        }
        // Exact neighbours: the f32 pool is rescored in f64 and widened until it provably
        // holds the true top k (near-duplicate entries within the scan's rounding; a warm
        // floor that was too optimistic).
        let scope = match self.authority {
            Mode::Operator => match &self.restrict {
                None => Scope::All,
                Some(r) => Scope::Ranges(r),
            },
            Mode::Policy => Scope::Ranges(&self.ranges),
        };
        let search = exact_top_k(
            self.backend.as_mut(),
            query.embeddings_f32(),
            query.embeddings_f64(),
            scope,
            k,
            candidates_for(k),
            floor,
            usize::MAX,
            &mut self.hits,
            &mut self.row,
            &mut self.neighbours,
        )?;
        if self.authority == Mode::Operator {
            let kth = (self.neighbours.len() >= k && k > 0).then(|| self.neighbours[k - 1].score);
            self.warm.record(floor, search, kth);
        }
        Ok((initialised, exhausted))
    }

    /// Scoring, window update, smoothing, decision and authority, given `self.neighbours`.
    fn decide(
        &mut self,
        query: &Query,
        step: u64,
        initialised: bool,
        exhausted: bool,
    ) -> Result<&Evaluation, MonitorError> {
        let mode = self.authority;
        let mut scores = self.last.scores.take().unwrap_or_default();
        let scored =
            self.scorer
                .score(&self.memory, query.actions(), &self.neighbours, &mut scores);
        let mut updated = false;
        if scored && mode == Mode::Policy && self.ablation.window_updates {
            if let Some(w) = self.windows.as_mut() {
                updated = w.update(&scores.references, step, self.config.u_win);
            }
        }
        let smoothed = if scored {
            self.history.push_back(scores.action_risk);
            while self.history.len() > self.config.w {
                self.history.pop_front();
            }
            Some(self.history.iter().sum::<f64>() / self.history.len() as f64)
        } else {
            None
        };
        let reason = if !scored {
            Reason::Empty
        } else if exhausted {
            Reason::Exhausted
        } else {
            match &self.thresholds {
                Some(t) => {
                    let th = t.of(mode);
                    let a = self.ablation;
                    let support_ok =
                        !a.visual_support || scores.visual_support >= th.visual_support;
                    let risk_ok = !a.action_risk || smoothed.expect("scored") <= th.action_risk;
                    if support_ok && risk_ok {
                        Reason::Accepted
                    } else {
                        Reason::Rejected
                    }
                }
                None => Reason::Rejected,
            }
        };
        let accepted = reason == Reason::Accepted;
        let mut switched = false;
        match mode {
            Mode::Policy => {
                self.counter = if accepted { 0 } else { self.counter + 1 };
                if self.switching && self.counter >= self.config.l_pol {
                    switched = true;
                }
            }
            Mode::Operator => {
                self.counter = if accepted { self.counter + 1 } else { 0 };
                if self.switching && self.counter >= self.config.l_op {
                    switched = true;
                }
            }
        }
        if switched {
            self.switch_to(mode.other());
        }
        self.last = Evaluation {
            step,
            mode,
            scores: scored.then_some(scores),
            smoothed_risk: smoothed,
            accepted,
            reason,
            counter: self.counter,
            authority: self.authority,
            switched,
            windows_initialised: initialised,
            windows_updated: updated,
        };
        Ok(&self.last)
    }

    fn switch_to(&mut self, mode: Mode) {
        self.authority = mode;
        self.counter = 0;
        self.history.clear();
        self.windows = None;
        self.warm.kth = None;
    }

    /// The warm start of global retrievals (how often its floor held).
    pub fn warm_start(&self) -> WarmStart {
        self.warm
    }

    /// The last evaluation.
    pub fn last(&self) -> &Evaluation {
        &self.last
    }
}

impl HandoffMonitor for Monitor {
    fn evaluate(&mut self, query: &Query, step: u64) -> Result<&Evaluation, MonitorError> {
        self.check_query(query)?;
        let (initialised, exhausted) = self.retrieve(query, step)?;
        self.decide(query, step, initialised, exhausted)
    }

    fn authority(&self) -> Mode {
        self.authority
    }

    fn reset(&mut self, start: Mode) {
        self.switch_to(start);
    }

    fn force_authority(&mut self, mode: Mode) {
        if mode != self.authority {
            self.switch_to(mode);
        }
    }
}

#[cfg(test)]
mod tests;
