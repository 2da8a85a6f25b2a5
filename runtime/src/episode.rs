//! The intervention loop (the paper's Stage I): one episode of a deployed policy on a rig, with
//! the monitor handing control to the operator and back, everything recorded.
//!
//! # Timing
//! The control thread runs one rig cycle per period (`runtime.rig_hz`, 200 Hz): advance the
//! environment to the cycle's time, read the operator, start a policy step when one is due,
//! collect finished proposals, submit this cycle's policy target, `Rig::cycle`. Policy steps
//! are `1 / policy_action_hz` apart (30 Hz); step `s` starts at the first cycle at or after
//! `t0 + s / policy_action_hz`. At each step the cameras are read and the step recorded
//! (`runtime.capture = "on_demand"`: the cameras are read only at the steps that request a
//! proposal or an evaluation, and the frames recorded there).
//! Between two actions the rig either interpolates from `a_k` toward `a_{k+1}` or holds `a_k`
//! (`runtime.between_actions`; interpolation by default, since a 30 Hz staircase at 200 Hz
//! makes the followers jerk at every action).
//!
//! # Proposals and evaluations (SPEC section 6, live)
//! Under policy authority a proposal is requested every `actions_per_chunk` steps and at every
//! evaluation step; the first evaluation is at step `round(warmup_s * policy_action_hz)` of the
//! episode, the next `stride` steps after the step of the last one (`stride_pol` or `stride_op`
//! of the authority after its decision). Under operator authority a background proposal is
//! requested at every evaluation step. At most one proposal is in flight. An evaluation due
//! while one is in flight waits for it; the request then carries the observation of the step
//! at which it is sent, so evaluations are never made on stale observations, and the steps
//! passed over are counted as skipped evaluations (on a policy faster than a stride nothing
//! is skipped and the live schedule is exactly the SPEC's).
//!
//! # Late proposals
//! A proposal computed from the observation of step `t` that arrives at step `t' > t` is
//! aligned by time: its action 0 belongs to step `t`, so actions `0..t'-t` are skipped and
//! execution continues at action `t' - t` (Diffusion Policy's real-robot runner does the same);
//! the skipped count is recorded with the evaluation. An evaluation that arrives late still
//! decides on the proposal it scored: if it hands control to the operator, that happens when
//! it arrives (the chunk it scored is never executed); its step stays the observation's step,
//! which is what the window update counts from. A proposal whose whole chunk has passed by the
//! time it arrives, or a chunk that runs out before the next arrives, is a fault.
//!
//! # Authority
//! Every change goes through the rig (`Rig::set_authority`, bumpless). On every return to the
//! policy the queue is flushed, the adapter reset, a fresh observation taken, and the
//! followers hold where they are until the first chunk computed from it arrives. The
//! operator can take over or hand back at any time; e-stop latches and ends the episode. Any
//! fault (stale camera, rig fault, adapter error or NaN, late proposal, monitor error,
//! recorder failure) hands authority to the operator, which holds the followers where they are
//! (they track the leaders, which the rig kept aligned under policy authority). A decision the
//! worker made before such a forced change is recorded but not applied (`applied = false`):
//! each forced change starts a new authority epoch.

use crate::config::{Between, Capture, ChunkMode, DeployConfig, Start};
use crate::inference::{Done, Job, Request, Worker, ACTION_DIM};
use crate::record::*;
use crate::recorder::Recorder;
use crate::status::{Status, StatusDisplay};
use engine::monitor::{Mode, Thresholds};
use robot::camera::Frame;
use robot::environment::{Environment, WorldEvent};
use robot::operator::{OperatorCommand, OperatorInput, OperatorView, Outcome};
use robot::rig::{Authority, QueueMode, Rig, RigState};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What the loop drives for one episode.
pub struct Parts<'a> {
    /// The world: clock, pacing, cameras, checker.
    pub env: &'a mut dyn Environment,
    /// The rig.
    pub rig: &'a mut dyn Rig,
    /// The operator's commands.
    pub operator: &'a mut dyn OperatorInput,
}

/// A deployed policy with its monitor, as the loop needs it.
pub struct Deployed {
    /// The worker that owns the adapter and the monitor.
    pub worker: Worker,
    /// Identity of the policy package.
    pub policy: Identity,
    /// Identity of the memory.
    pub memory: Identity,
    /// The thresholds in force.
    pub thresholds: Option<Thresholds>,
    /// Who decides the changes of authority, as recorded in `/episode/start` (the monitor
    /// unless [`Deployed::with_switching`] says otherwise; the caller that turned the monitor's
    /// switching off says who decides instead).
    pub switching: crate::record::Switching,
}

impl Deployed {
    /// The same deployment, recorded as switched by `switching`.
    pub fn with_switching(mut self, switching: crate::record::Switching) -> Self {
        self.switching = switching;
        self
    }

    /// A policy under a monitor over `memory` (whose trajectory names the recorded references
    /// use), started on its worker thread, with the identities to record.
    pub fn new(
        adapter: Box<dyn policy_adapters::PolicyAdapter>,
        monitor: Box<dyn engine::monitor::HandoffMonitor>,
        memory: &engine::memory::Memory,
        thresholds: Option<Thresholds>,
        policy: Identity,
        memory_id: Identity,
    ) -> Deployed {
        let names = memory
            .trajectories()
            .iter()
            .map(|t| t.name.clone())
            .collect();
        let shape = (memory.views(), memory.chunk_steps(), memory.action_dim());
        Deployed {
            worker: Worker::spawn(adapter, monitor, names, thresholds, shape),
            policy,
            memory: memory_id,
            thresholds,
            switching: crate::record::Switching::Monitor,
        }
    }

    /// As [`Deployed::new`], identified by the package directory and the memory file's
    /// content hashes ([`crate::identity`]).
    pub fn from_files(
        adapter: Box<dyn policy_adapters::PolicyAdapter>,
        monitor: Box<dyn engine::monitor::HandoffMonitor>,
        memory: &engine::memory::Memory,
        thresholds: Option<Thresholds>,
        package_dir: &std::path::Path,
        memory_file: &std::path::Path,
    ) -> std::io::Result<Deployed> {
        let policy = crate::identity::package(package_dir)?;
        let memory_id = crate::identity::memory(memory_file)?;
        Ok(Self::new(
            adapter, monitor, memory, thresholds, policy, memory_id,
        ))
    }
}

/// Why an episode could not run.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The environment failed to reset.
    #[error(transparent)]
    Environment(#[from] robot::environment::EnvironmentError),
    /// The rig did not become ready.
    #[error("the rig was not ready within {0:?}")]
    NotReady(Duration),
    /// The recording failed.
    #[error(transparent)]
    Record(#[from] RecordError),
}

/// The result of one episode: its end record (with the loop's own tallies).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    /// The end record as written.
    pub end: EpisodeEnd,
    /// Wall-clock start of each step (real time only), for timing analysis.
    pub step_wall_times: Vec<Duration>,
}

/// The loop: configuration, an optional deployed policy (none: the operator alone, as when
/// recording demonstrations), the recorder and a status display.
pub struct Loop {
    cfg: DeployConfig,
    deployed: Option<Deployed>,
    recorder: Recorder,
    status: Option<Box<dyn StatusDisplay>>,
    next_id: u64,
}

#[derive(Clone)]
struct Chunk {
    id: u64,
    step: u64,
    actions: Vec<[f32; ACTION_DIM]>,
}

/// `chunk_mode = "ensemble"`: the action for `step` of the chunks that cover it (oldest
/// first), chunk `i` weighted `exp(-decay * i)`; `None` when none covers it.
fn ensembled(chunks: &[Chunk], step: u64, decay: f64) -> Option<[f32; ACTION_DIM]> {
    let mut sum = [0.0f64; ACTION_DIM];
    let mut total = 0.0f64;
    let covering = chunks
        .iter()
        .filter(|c| step >= c.step && step - c.step < c.actions.len() as u64);
    for (i, c) in covering.enumerate() {
        let w = (-decay * i as f64).exp();
        let a = &c.actions[(step - c.step) as usize];
        for (s, v) in sum.iter_mut().zip(a) {
            *s += w * f64::from(*v);
        }
        total += w;
    }
    (total > 0.0).then(|| std::array::from_fn(|i| (sum[i] / total) as f32))
}

struct InFlight {
    id: u64,
    step: u64,
    evaluate: bool,
    /// Simulated time: the answer, held until `deliver_at`.
    held: Option<(Duration, Done)>,
}

struct Episode {
    index: u64,
    t0: Duration,
    hz: f64,
    step: Option<u64>,
    recorded: Option<u64>,
    authority: Authority,
    epoch: u64,
    chunk: Option<Chunk>,
    pending: Option<Chunk>,
    /// `chunk_mode = "ensemble"`: the chunks still running, oldest first (`chunk` is the
    /// newest).
    ensemble: Vec<Chunk>,
    hold: Option<[f32; ACTION_DIM]>,
    in_flight: Option<InFlight>,
    next_eval: Option<u64>,
    next_chunk: u64,
    frames: Arc<Vec<Frame>>,
    /// The step of the last capture (`frames`).
    captured: Option<u64>,
    step_action: [f32; ACTION_DIM],
    stats: EpisodeStats,
    last_eval: Option<(Option<f64>, Option<f64>, usize)>,
    last_latency: Option<Duration>,
    end: Option<(Outcome, &'static str)>,
    step_wall: Vec<Duration>,
    wall0: Instant,
    commands: Vec<OperatorCommand>,
    world: Vec<WorldEvent>,
    /// Hand-backs to the policy by the monitor or the operator (complete handoff cycles).
    handbacks: u64,
}

/// The first step whose authority is still open: the current step when its row has not been
/// written yet (it began this cycle), else the next one.
fn next_step(ep: &Episode) -> u64 {
    ep.recorded.map_or(0, |s| s + 1)
}

fn mode_of(a: Authority) -> Mode {
    match a {
        Authority::Policy => Mode::Policy,
        Authority::Operator => Mode::Operator,
    }
}

fn authority_of(m: Mode) -> Authority {
    match m {
        Mode::Policy => Authority::Policy,
        Mode::Operator => Authority::Operator,
    }
}

impl Loop {
    /// A loop over `sink`, with `deployed` proposing (or none).
    pub fn new(
        cfg: DeployConfig,
        deployed: Option<Deployed>,
        sink: Box<dyn RecordSink>,
        simulated: bool,
    ) -> Loop {
        let recorder = Recorder::spawn(sink, cfg.runtime.recorder_queue, simulated);
        Loop {
            cfg,
            deployed,
            recorder,
            status: None,
            next_id: 0,
        }
    }

    /// Shows a live status line while running.
    pub fn set_status(&mut self, status: Box<dyn StatusDisplay>) {
        self.status = Some(status);
    }

    /// The configuration.
    pub fn config(&self) -> &DeployConfig {
        &self.cfg
    }

    /// Closes the recorder, writing whatever is left.
    pub fn finish(self) -> Result<(), RecordError> {
        let Loop { recorder, .. } = self;
        recorder.finish()
    }

    /// Between episodes on a real rig: cycles the rig under operator authority (the followers
    /// track the leaders, so the operator can reset the scene) until the operator hands control
    /// back, which starts the next episode (`true`), or ends the run with an end or an e-stop
    /// (`false`). Nothing is recorded.
    pub fn wait_for_start(&mut self, parts: &mut Parts<'_>) -> bool {
        let clock = parts.env.clock();
        let period = self.cfg.runtime.rig_period();
        let t0 = clock.now();
        if parts.rig.authority() != Authority::Operator {
            let _ = parts.rig.set_authority(Authority::Operator);
        }
        let mut cmds = Vec::new();
        loop {
            parts.env.advance(period);
            parts.rig.cycle();
            let now = clock.now();
            let view = OperatorView {
                time: now,
                episode_time: now.saturating_sub(t0),
                authority: Authority::Operator,
                step: 0,
            };
            parts.operator.poll(&view, &mut cmds);
            for c in cmds.drain(..) {
                match c {
                    OperatorCommand::HandBack => return true,
                    OperatorCommand::EStop => {
                        let _ = parts.rig.emergency_stop();
                        return false;
                    }
                    OperatorCommand::End { .. } => return false,
                    OperatorCommand::TakeOver => {}
                }
            }
        }
    }

    /// Runs episode `index` to its end and returns its summary once its recording is written.
    pub fn run_episode(
        &mut self,
        parts: &mut Parts<'_>,
        index: u64,
    ) -> Result<EpisodeSummary, RuntimeError> {
        let setup = parts.env.reset(index)?;
        let clock = parts.env.clock();
        let simulated = parts.env.simulated();
        let period = self.cfg.runtime.rig_period();
        let cameras = parts.env.cameras().names().to_vec();

        // Bring the rig up under operator authority.
        let ready_deadline =
            clock.now() + Duration::from_secs_f64(self.cfg.runtime.ready_timeout_s);
        loop {
            parts.env.advance(period);
            let st = parts.rig.cycle();
            if st.ready {
                break;
            }
            if clock.now() >= ready_deadline {
                return Err(RuntimeError::NotReady(Duration::from_secs_f64(
                    self.cfg.runtime.ready_timeout_s,
                )));
            }
        }
        parts.rig.take_faults();
        if parts.rig.authority() != Authority::Operator {
            let _ = parts.rig.set_authority(Authority::Operator);
        }

        let start = match (self.cfg.runtime.start, &self.deployed) {
            (Start::Policy, Some(_)) => Authority::Policy,
            _ => Authority::Operator,
        };
        // Step 0 starts at the first cycle of the episode.
        let t0 = clock.now() + period;
        let mut ep = Episode {
            index,
            t0,
            hz: self.cfg.engine.schedule.policy_action_hz,
            step: None,
            recorded: None,
            authority: Authority::Operator,
            epoch: 0,
            chunk: None,
            pending: None,
            ensemble: Vec::new(),
            hold: None,
            in_flight: None,
            next_eval: None,
            next_chunk: 0,
            frames: Arc::new(vec![Frame::default(); cameras.len()]),
            captured: None,
            step_action: [0.0; ACTION_DIM],
            stats: EpisodeStats::default(),
            last_eval: None,
            last_latency: None,
            end: None,
            step_wall: Vec::new(),
            wall0: Instant::now(),
            commands: Vec::new(),
            world: Vec::new(),
            handbacks: 0,
        };
        let d = self.deployed.as_ref();
        self.recorder
            .send(Record::EpisodeStart(Box::new(EpisodeStart {
                episode: index,
                time: t0,
                setup,
                start,
                policy: d.map(|d| d.policy.clone()),
                memory: d.map(|d| d.memory.clone()),
                thresholds: d.and_then(|d| d.thresholds),
                config: self.cfg.to_toml(),
                cameras,
                action_hz: ep.hz,
                rig_hz: self.cfg.runtime.rig_hz,
                switching: Some(d.map_or(crate::record::Switching::Operator, |d| d.switching)),
            })));
        if let Some(d) = &self.deployed {
            if d.worker
                .send(Job::NewEpisode(mode_of(start), index))
                .is_err()
            {
                self.fault(
                    &mut ep,
                    t0,
                    "policy",
                    "worker_gone",
                    "the inference worker stopped".into(),
                );
            }
        }
        if start == Authority::Policy {
            let state = parts.rig.state().clone();
            // Stamped with the episode's first cycle, as `/episode/start` is (it comes first).
            self.hand_to_policy(parts.rig, &mut ep, &state, t0, "episode_start", false);
            if ep.authority == Authority::Policy {
                ep.next_eval = Some(self.cfg.engine.schedule.warmup_steps());
            }
        } else {
            // An operator start is recorded too, so that who is in control at any time is the
            // last `/authority` at or before it.
            self.record_authority(&mut ep, t0, Authority::Operator, "episode_start");
            if self.deployed.is_some() {
                ep.next_eval = Some(0);
            }
        }

        let limit = Duration::from_secs_f64(self.cfg.runtime.time_limit_s);
        while ep.end.is_none() {
            ep.stats.missed_cycles += parts.env.advance(period);
            let now = clock.now();
            let state = parts.rig.state().clone();
            self.rig_faults(parts.rig, &mut ep, now);
            self.operator(parts, &mut ep, now);
            if ep.end.is_some() {
                break;
            }
            // Step `s` starts at the cycle nearest its time `t0 + s / hz` (the 200 Hz grid
            // does not divide 30 Hz: starts are up to half a cycle early or late).
            let half = 0.5 * ep.hz / self.cfg.runtime.rig_hz;
            let step =
                ((now.saturating_sub(ep.t0)).as_secs_f64() * ep.hz + half + 1e-9).floor() as u64;
            // Normally one step at a time; after missed cycles every step in between is
            // still started and recorded, so that a recording has one row per step. A step's
            // row is written after this cycle's proposals were requested and collected, so
            // that a chunk computed from the step's own observation (no latency) executes
            // from that step, as SPEC section 6 has it.
            let first = ep.step.map_or(0, |s| s + 1);
            for s in first..=step {
                self.begin_step(parts, &mut ep, s, now);
                if s < step {
                    self.capture_operator_step(parts, &mut ep, now);
                    self.record_step(parts.rig, &mut ep, now, &state);
                }
            }
            self.collect(parts.rig, &mut ep, now, &state, simulated);
            self.request(parts, &mut ep, now, &state, simulated);
            self.collect(parts.rig, &mut ep, now, &state, simulated);
            if step >= first {
                self.capture_operator_step(parts, &mut ep, now);
                self.record_step(parts.rig, &mut ep, now, &state);
            }
            let submitted = self.submit(parts.rig, &mut ep, now);
            let st = parts.rig.cycle();
            ep.stats.cycles += 1;
            if self.cfg.runtime.record_commands {
                self.recorder.send(Record::Command(CommandRecord {
                    time: st.time,
                    authority: st.authority,
                    submitted: submitted.map(|a| a.to_vec()),
                    targets: st.follower_targets.to_vec(),
                }));
            }
            parts.env.take_events(&mut ep.world);
            for mut e in ep.world.drain(..) {
                // An event of the episode's setup (a perturbation placed while the rig came
                // up) is recorded at the episode's start: nothing precedes `/episode/start`.
                e.time = e.time.max(ep.t0);
                self.recorder.send(Record::World(e));
            }
            if ep.end.is_none() {
                if let Some(o) = parts.env.outcome() {
                    ep.end = Some((o, "checker"));
                } else if now.saturating_sub(ep.t0) >= limit {
                    ep.end = Some((Outcome::Timeout, "time_limit"));
                } else if self.cfg.runtime.max_handoff_cycles > 0
                    && ep.handbacks >= self.cfg.runtime.max_handoff_cycles
                {
                    ep.end = Some((Outcome::Failure, "handoff_cycles"));
                }
            }
            if self.recorder.failed() && ep.end.is_none() {
                self.fault(
                    &mut ep,
                    now,
                    "recorder",
                    "recorder_failed",
                    "the recording failed".into(),
                );
                self.force_operator(parts.rig, &mut ep, now, "fault");
                ep.end = Some((Outcome::Aborted, "fault"));
            }
            self.show_status(&ep, now);
        }

        // Hold: the operator keeps the arms at the end of every episode.
        let now = clock.now();
        if ep.authority == Authority::Policy {
            self.force_operator(parts.rig, &mut ep, now, "episode_end");
        }
        // A proposal still in flight is answered and recorded before the episode closes.
        if let (Some(d), Some(f)) = (&self.deployed, ep.in_flight.take()) {
            let done = match f.held {
                Some((_, done)) => Some(done),
                None => d.worker.wait_done().ok(),
            };
            if let Some(done) = done {
                self.record_done(&mut ep, done, now, false);
            }
        }
        let (outcome, judged_by) = ep.end.unwrap_or((Outcome::Aborted, "fault"));
        ep.stats.steps = ep.step.map_or(0, |s| s + 1);
        ep.stats.dropped_records = self.recorder.dropped();
        let end = EpisodeEnd {
            episode: ep.index,
            time: now,
            steps: ep.stats.steps,
            outcome,
            judged_by: judged_by.to_string(),
            stats: ep.stats.clone(),
        };
        self.recorder
            .send(Record::EpisodeEnd(Box::new(end.clone())));
        self.recorder.flush()?;
        if let Some(s) = &mut self.status {
            s.finish(&end);
        }
        Ok(EpisodeSummary {
            end,
            step_wall_times: ep.step_wall,
        })
    }

    fn fault(
        &mut self,
        ep: &mut Episode,
        now: Duration,
        source: &str,
        kind: &str,
        message: String,
    ) {
        tracing::warn!(source, kind, "{message}");
        ep.stats.faults += 1;
        self.recorder.send(Record::Fault(FaultRecord {
            time: now,
            step: ep.step.unwrap_or(0),
            source: source.to_string(),
            kind: kind.to_string(),
            message,
        }));
    }

    fn record_authority(&mut self, ep: &mut Episode, now: Duration, to: Authority, cause: &str) {
        if to == Authority::Policy && (cause == "monitor" || cause == "operator") {
            ep.handbacks += 1;
        }
        self.recorder.send(Record::Authority(AuthorityRecord {
            time: now,
            step: next_step(ep),
            to,
            cause: cause.to_string(),
        }));
        if let Some(s) = &mut self.status {
            s.switched(to, cause);
        }
    }

    /// Any fault or the operator: control to the operator now, a new epoch.
    fn force_operator(&mut self, rig: &mut dyn Rig, ep: &mut Episode, now: Duration, cause: &str) {
        self.hand_to_operator(rig, ep, now, cause, true);
    }

    /// Control to the operator. `forced`: not the monitor's own decision, so it is told, a new
    /// authority epoch begins and the operator's evaluations start with the next step (after
    /// the monitor's own cut-in, the schedule follows its decision instead).
    fn hand_to_operator(
        &mut self,
        rig: &mut dyn Rig,
        ep: &mut Episode,
        now: Duration,
        cause: &str,
        forced: bool,
    ) {
        if rig.authority() != Authority::Operator {
            if let Err(e) = rig.set_authority(Authority::Operator) {
                // Refusing the operator is not possible for a working rig; an e-stop is the
                // safe answer to a rig that does.
                self.fault(ep, now, "rig", "set_authority", e.to_string());
                let _ = rig.emergency_stop();
            }
        }
        ep.chunk = None;
        ep.pending = None;
        ep.ensemble.clear();
        ep.hold = None;
        if ep.authority != Authority::Operator {
            ep.authority = Authority::Operator;
            self.record_authority(ep, now, Authority::Operator, cause);
        }
        if forced {
            ep.epoch += 1;
            if let Some(d) = &self.deployed {
                let _ = d.worker.send(Job::Force(Mode::Operator));
                ep.next_eval = Some(next_step(ep));
            }
        }
    }

    /// Control to the policy: flush, reset the adapter, hold until a fresh chunk arrives.
    /// `forced`: the monitor did not decide it (the operator did), so it is told.
    /// `now` is the time of the cycle that decided it (the state may be the previous cycle's:
    /// the record is stamped with its cause's time, never before it).
    fn hand_to_policy(
        &mut self,
        rig: &mut dyn Rig,
        ep: &mut Episode,
        state: &RigState,
        now: Duration,
        cause: &str,
        forced: bool,
    ) {
        let Some(d) = &self.deployed else { return };
        if let Err(e) = rig.set_authority(Authority::Policy) {
            let msg = e.to_string();
            let _ = d;
            self.fault(ep, now, "rig", "not_ready", msg);
            self.force_operator(rig, ep, now, "fault");
            return;
        }
        rig.flush_policy_queue();
        let d = self.deployed.as_ref().expect("checked");
        if forced {
            let _ = d.worker.send(Job::Force(Mode::Policy));
        }
        let _ = d.worker.send(Job::ResetAdapter);
        ep.chunk = None;
        ep.pending = None;
        ep.ensemble.clear();
        ep.hold = Some(state.positions);
        if forced {
            // As after the monitor's own switch: the next evaluation one stride after the
            // first step the policy executes.
            ep.epoch += 1;
            let stride = self.cfg.engine.schedule.stride_policy();
            ep.next_eval = Some(next_step(ep) + stride);
        }
        // The fresh observation is taken at the next step.
        ep.next_chunk = next_step(ep);
        ep.authority = Authority::Policy;
        self.record_authority(ep, now, Authority::Policy, cause);
    }

    fn rig_faults(&mut self, rig: &mut dyn Rig, ep: &mut Episode, now: Duration) {
        let faults = rig.take_faults();
        let any = !faults.is_empty();
        for f in faults {
            let kind = serde_json::to_value(&f.kind)
                .ok()
                .and_then(|v| v.get("kind").and_then(|k| k.as_str()).map(str::to_string))
                .unwrap_or_else(|| "rig_fault".into());
            self.fault(ep, f.time, &f.source, &kind, format!("{:?}", f.kind));
        }
        if (any || rig.authority() == Authority::Operator) && ep.authority == Authority::Policy {
            self.force_operator(rig, ep, now, "fault");
        }
    }

    fn operator(&mut self, parts: &mut Parts<'_>, ep: &mut Episode, now: Duration) {
        let view = OperatorView {
            time: now,
            episode_time: now.saturating_sub(ep.t0),
            authority: ep.authority,
            step: ep.step.unwrap_or(0),
        };
        let mut cmds = std::mem::take(&mut ep.commands);
        parts.operator.poll(&view, &mut cmds);
        for c in cmds.drain(..) {
            self.recorder.send(Record::Operator(OperatorRecord {
                time: now,
                step: ep.step.unwrap_or(0),
                command: c,
            }));
            match c {
                OperatorCommand::TakeOver => {
                    if ep.authority == Authority::Policy {
                        self.force_operator(parts.rig, ep, now, "operator");
                    }
                }
                OperatorCommand::HandBack => {
                    if ep.authority == Authority::Operator && self.deployed.is_some() {
                        let state = parts.rig.state().clone();
                        self.hand_to_policy(parts.rig, ep, &state, now, "operator", true);
                    }
                }
                OperatorCommand::EStop => {
                    if let Err(e) = parts.rig.emergency_stop() {
                        self.fault(ep, now, "rig", "estop", e.to_string());
                    }
                    self.force_operator(parts.rig, ep, now, "operator");
                    ep.end = Some((Outcome::Aborted, "operator"));
                }
                OperatorCommand::End { outcome } => {
                    ep.end.get_or_insert((outcome, "operator"));
                }
            }
        }
        ep.commands = cmds;
    }

    fn begin_step(&mut self, parts: &mut Parts<'_>, ep: &mut Episode, step: u64, now: Duration) {
        ep.step = Some(step);
        if !parts.env.simulated() {
            ep.step_wall.push(ep.wall0.elapsed());
        }
        if self.cfg.runtime.capture == Capture::EveryStep {
            self.capture(parts, ep, now);
        }
    }

    /// With `capture = "operator_steps"`: the frames of a step recorded under operator
    /// authority, if nothing captured them yet (taken from the state of the step, as at its
    /// start: nothing has moved since it began).
    fn capture_operator_step(&mut self, parts: &mut Parts<'_>, ep: &mut Episode, now: Duration) {
        if self.cfg.runtime.capture == Capture::OperatorSteps
            && ep.authority == Authority::Operator
            && ep.captured != ep.step
        {
            self.capture(parts, ep, now);
        }
    }

    /// Reads the cameras for the current step and records the frames (a failed or stale
    /// capture is a fault, which hands control to the operator).
    fn capture(&mut self, parts: &mut Parts<'_>, ep: &mut Episode, now: Duration) {
        let step = ep.step.expect("a step has begun");
        ep.captured = Some(step);
        let frames = Arc::make_mut(&mut ep.frames);
        if let Err(e) = parts.env.cameras().capture(now, frames) {
            self.fault(ep, now, "camera", "camera_error", e.to_string());
            if ep.authority == Authority::Policy {
                self.force_operator(parts.rig, ep, now, "fault");
            }
        } else {
            let stale = Duration::from_secs_f64(self.cfg.runtime.camera_stale_s);
            let old = ep
                .frames
                .iter()
                .enumerate()
                .find(|(_, f)| now.saturating_sub(f.time) > stale || f.rgb.is_empty());
            if let Some((c, f)) = old {
                let msg = format!(
                    "camera {c}: newest frame is {:.0} ms old (limit {:.0} ms)",
                    now.saturating_sub(f.time).as_secs_f64() * 1e3,
                    stale.as_secs_f64() * 1e3
                );
                self.fault(ep, now, "camera", "camera_stale", msg);
                if ep.authority == Authority::Policy {
                    self.force_operator(parts.rig, ep, now, "fault");
                }
            }
        }
        self.recorder.send(Record::Frames(FrameSet {
            step,
            frames: ep.frames.clone(),
        }));
    }

    /// The chunk in force for the current step, its action, and the step's record.
    fn record_step(
        &mut self,
        rig: &mut dyn Rig,
        ep: &mut Episode,
        now: Duration,
        state: &RigState,
    ) {
        let step = ep.step.expect("a step has begun");
        if ep.authority == Authority::Policy {
            let n = self.cfg.runtime.actions_per_chunk;
            if ep.pending.is_some() && ep.chunk.as_ref().is_none_or(|c| step >= c.step + n) {
                ep.chunk = ep.pending.take();
            }
            if let Some(c) = &ep.chunk {
                if step - c.step >= c.actions.len() as u64 {
                    let msg = format!(
                        "the chunk of step {} ({} actions) ran out at step {step} before the next proposal arrived",
                        c.step,
                        c.actions.len()
                    );
                    self.fault(ep, now, "policy", "late_proposal", msg);
                    self.force_operator(rig, ep, now, "fault");
                }
            }
        }
        let mut ensemble = None;
        if self.cfg.runtime.chunk_mode == ChunkMode::Ensemble {
            // Chunks that ended before this step never cover a later one.
            ep.ensemble
                .retain(|c| c.step + c.actions.len() as u64 > step);
            ensemble = ensembled(&ep.ensemble, step, self.cfg.runtime.ensemble_decay);
        }
        let (action, proposal) = match (ep.authority, &ep.chunk, &ep.hold) {
            (Authority::Policy, Some(c), _) => (
                ensemble.unwrap_or(c.actions[(step - c.step) as usize]),
                Some(c.id),
            ),
            (Authority::Policy, None, Some(h)) => (*h, None),
            _ => (state.leader_positions, None),
        };
        ep.step_action = action;
        ep.recorded = Some(step);
        if ep.authority == Authority::Operator {
            ep.stats.operator_steps += 1;
            if let Some(d) = &self.deployed {
                // A stopped worker is noticed (and faulted) by the next request.
                let _ = d.worker.send(Job::OperatorAction { step, action });
            }
        }
        self.recorder.send(Record::Step(StepRecord {
            step,
            time: now,
            authority: ep.authority,
            state: state.observation().to_vec(),
            action: action.to_vec(),
            leader: state.leader_positions.to_vec(),
            frame_seq: ep.frames.iter().map(|f| f.seq).collect(),
            proposal,
        }));
    }

    /// Starts a proposal when one is due and none is in flight.
    fn request(
        &mut self,
        parts: &mut Parts<'_>,
        ep: &mut Episode,
        now: Duration,
        state: &RigState,
        simulated: bool,
    ) {
        if self.deployed.is_none() {
            return;
        }
        let Some(step) = ep.step else { return };
        if ep.in_flight.is_some() {
            return;
        }
        let due = |ep: &Episode| {
            let due_eval = ep.next_eval.is_some_and(|e| step >= e);
            let due_chunk = ep.authority == Authority::Policy && step >= ep.next_chunk;
            (due_eval, due_eval || due_chunk)
        };
        if !due(ep).1 {
            return;
        }
        // Captured on demand: now, from the state of this step (nothing has moved since it
        // began). A failed capture hands control to the operator, as at the step's start.
        if ep.captured != Some(step) {
            self.capture(parts, ep, now);
        }
        let (due_eval, any) = due(ep);
        if !any {
            return;
        }
        let Some(d) = &self.deployed else { return };
        if let (true, Some(e)) = (due_eval, ep.next_eval) {
            let stride = match ep.authority {
                Authority::Policy => self.cfg.engine.schedule.stride_policy(),
                Authority::Operator => self.cfg.engine.schedule.stride_operator(),
            }
            .max(1);
            ep.stats.skipped_evaluations += (step - e) / stride;
        }
        let id = self.next_id;
        self.next_id += 1;
        let req = Request {
            id,
            epoch: ep.epoch,
            step,
            observed: now,
            frames: ep.frames.clone(),
            state: state.observation(),
            evaluate: due_eval,
            background: ep.authority == Authority::Operator,
        };
        if ep.authority == Authority::Policy {
            ep.next_chunk = step + self.cfg.runtime.actions_per_chunk;
        }
        if d.worker.send(Job::Propose(Box::new(req))).is_err() {
            self.fault(
                ep,
                now,
                "policy",
                "worker_gone",
                "the inference worker stopped".into(),
            );
            self.deployed = None;
            return;
        }
        let held = if simulated {
            match d.worker.wait_done() {
                Ok(done) => {
                    let at = now + Duration::from_secs_f64(self.cfg.runtime.simulated_latency_s);
                    Some((at, done))
                }
                Err(_) => None,
            }
        } else {
            None
        };
        ep.in_flight = Some(InFlight {
            id,
            step,
            evaluate: due_eval,
            held,
        });
    }

    /// Takes a finished proposal, if one is due, and acts on it.
    fn collect(
        &mut self,
        rig: &mut dyn Rig,
        ep: &mut Episode,
        now: Duration,
        state: &RigState,
        simulated: bool,
    ) {
        let Some(d) = &self.deployed else { return };
        let Some(f) = &mut ep.in_flight else { return };
        let done = if simulated {
            match &f.held {
                Some((at, _)) if *at <= now => f.held.take().map(|(_, d)| d),
                Some(_) => None,
                None => {
                    ep.in_flight = None;
                    self.fault(
                        ep,
                        now,
                        "policy",
                        "worker_gone",
                        "the inference worker stopped".into(),
                    );
                    self.force_operator(rig, ep, now, "fault");
                    return;
                }
            }
        } else {
            match d.worker.try_done() {
                Ok(x) => x,
                Err(_) => {
                    ep.in_flight = None;
                    self.fault(
                        ep,
                        now,
                        "policy",
                        "worker_gone",
                        "the inference worker stopped".into(),
                    );
                    self.force_operator(rig, ep, now, "fault");
                    self.deployed = None;
                    return;
                }
            }
        };
        let Some(done) = done else { return };
        debug_assert_eq!(done.id, f.id);
        let _ = (f.step, f.evaluate);
        ep.in_flight = None;
        let current = ep.epoch == done.epoch;
        let step = done.step;
        let Some((evaluation, chunk)) = self.record_done(ep, done, now, current) else {
            if current {
                self.force_operator(rig, ep, now, "fault");
            }
            return;
        };
        if !current {
            return;
        }
        let now_step = ep.step.unwrap_or(step);
        let late = now_step.saturating_sub(step);
        if let Some(e) = evaluation {
            let after = authority_of(e.authority);
            let stride = match after {
                Authority::Policy => self.cfg.engine.schedule.stride_policy(),
                Authority::Operator => self.cfg.engine.schedule.stride_operator(),
            };
            ep.next_eval = Some(step + stride);
            ep.last_eval = Some((e.visual_support, e.action_risk_smoothed, e.counter));
            if e.switched {
                match after {
                    Authority::Operator => {
                        ep.stats.cut_ins += 1;
                        self.hand_to_operator(rig, ep, now, "monitor", false);
                        return;
                    }
                    Authority::Policy => {
                        ep.stats.cut_outs += 1;
                        self.hand_to_policy(rig, ep, state, now, "monitor", false);
                        return;
                    }
                }
            }
        }
        if ep.authority != Authority::Policy {
            return;
        }
        let c = chunk;
        if late >= c.actions.len() as u64 {
            let msg = format!(
                "the proposal of step {step} arrived at step {now_step}, after its {} actions had passed",
                c.actions.len()
            );
            self.fault(ep, now, "policy", "late_proposal", msg);
            self.force_operator(rig, ep, now, "fault");
            return;
        }
        match (self.cfg.runtime.chunk_mode, &ep.chunk) {
            (ChunkMode::Append, Some(_)) => ep.pending = Some(c),
            (ChunkMode::Ensemble, _) => {
                ep.ensemble.push(c.clone());
                ep.chunk = Some(c);
                ep.hold = None;
            }
            _ => {
                ep.chunk = Some(c);
                ep.hold = None;
            }
        }
    }

    /// Records a finished request; returns its evaluation and chunk when it succeeded.
    fn record_done(
        &mut self,
        ep: &mut Episode,
        done: Done,
        now: Duration,
        applied: bool,
    ) -> Option<(Option<Box<EvaluationRecord>>, Chunk)> {
        let now_step = ep.step.unwrap_or(done.step);
        ep.last_latency = Some(done.latency);
        match done.result {
            Ok(mut out) => {
                ep.stats.proposals += 1;
                out.proposal.ready = now;
                out.proposal.latency =
                    if self.cfg.runtime.simulated_latency_s > 0.0 && now > done.observed {
                        now - done.observed
                    } else {
                        done.latency
                    };
                self.recorder.send(Record::Proposal(out.proposal));
                if let Some(e) = &mut out.evaluation {
                    ep.stats.evaluations += 1;
                    e.time = now;
                    e.applied = applied;
                    e.late_steps = now_step.saturating_sub(done.step);
                    self.recorder.send(Record::Evaluation(e.clone()));
                }
                let chunk = Chunk {
                    id: done.id,
                    step: done.step,
                    actions: out.chunk,
                };
                Some((out.evaluation, chunk))
            }
            Err(f) => {
                if applied {
                    self.fault(ep, now, f.source, f.kind, f.message);
                } else {
                    let msg = format!("{} (after a forced switch; not acted on)", f.message);
                    self.fault(ep, now, f.source, f.kind, msg);
                }
                None
            }
        }
    }

    /// This cycle's policy target (interpolated or held), submitted to the rig.
    fn submit(
        &mut self,
        rig: &mut dyn Rig,
        ep: &mut Episode,
        now: Duration,
    ) -> Option<[f32; ACTION_DIM]> {
        if ep.authority != Authority::Policy {
            return None;
        }
        let target = match (&ep.chunk, &ep.hold) {
            (Some(c), _) => {
                let x = now.saturating_sub(ep.t0).as_secs_f64() * ep.hz;
                let s = (x + 1e-9).floor() as u64;
                let k = (s.saturating_sub(c.step) as usize).min(c.actions.len() - 1);
                let (a, next) = if self.cfg.runtime.chunk_mode == ChunkMode::Ensemble {
                    // The ensemble of this step and of the next (the chunks cover a step
                    // from the step they were computed at; before that, the newest alone).
                    let decay = self.cfg.runtime.ensemble_decay;
                    let a = ensembled(&ep.ensemble, s, decay).unwrap_or(c.actions[k]);
                    (a, ensembled(&ep.ensemble, s + 1, decay))
                } else {
                    (c.actions[k], c.actions.get(k + 1).copied())
                };
                match (self.cfg.runtime.between_actions, next) {
                    (Between::Interpolate, Some(b)) => {
                        let f = ((x - s as f64).clamp(0.0, 1.0)) as f32;
                        std::array::from_fn(|i| a[i] + f * (b[i] - a[i]))
                    }
                    _ => a,
                }
            }
            (None, Some(h)) => *h,
            (None, None) => return None,
        };
        if let Err(e) = rig.submit_policy(&[target], QueueMode::Replace) {
            self.fault(ep, now, "rig", "submit", e.to_string());
            self.force_operator(rig, ep, now, "fault");
            return None;
        }
        Some(target)
    }

    fn show_status(&mut self, ep: &Episode, now: Duration) {
        let Some(s) = &mut self.status else { return };
        let mode = mode_of(ep.authority);
        let th = self
            .deployed
            .as_ref()
            .and_then(|d| d.thresholds)
            .map(|t| *t.of(mode));
        let (support, risk, counter) = ep.last_eval.unwrap_or((None, None, 0));
        s.show(&Status {
            time: now.saturating_sub(ep.t0),
            step: ep.step.unwrap_or(0),
            authority: ep.authority,
            visual_support: support,
            smoothed_risk: risk,
            threshold_support: th.map(|t| t.visual_support),
            threshold_risk: th.map(|t| t.action_risk),
            counter,
            latency: ep.last_latency,
            faults: ep.stats.faults,
        });
    }
}
