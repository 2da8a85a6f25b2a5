//! What the intervention loop records: one [`Record`] per thing that happened, in time order.
//! The recorder thread hands them to a [`RecordSink`] (the MCAP writer of
//! [`crate::recording`]); the recording is the single source of truth from which segments,
//! exports, replays and metrics are computed.
//!
//! Times are rig-clock seconds since the clock's epoch; `step` is the 30 Hz policy step of the
//! episode (SPEC section 6: one step = one executed action at `policy_action_hz`).

use engine::monitor::Mode;
use robot::camera::Frame;
use robot::environment::{EpisodeSetup, WorldEvent};
use robot::operator::{OperatorCommand, Outcome};
use robot::rig::Authority;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;

/// Identities and settings of an episode, written first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStart {
    /// Episode index within the run (0-based).
    pub episode: u64,
    /// Rig time at the start.
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// What the environment said about it (task, seed, perturbation plan).
    pub setup: EpisodeSetup,
    /// Who starts in control.
    pub start: Authority,
    /// The policy package: path and a content hash (`None` for operator-only recordings
    /// such as demonstrations).
    pub policy: Option<Identity>,
    /// The memory file: path and its header checksum.
    pub memory: Option<Identity>,
    /// The thresholds in force.
    pub thresholds: Option<engine::monitor::Thresholds>,
    /// The whole runtime configuration, as TOML text.
    pub config: String,
    /// Camera names, in order.
    pub cameras: Vec<String>,
    /// `policy_action_hz`.
    pub action_hz: f64,
    /// Rig cycle rate.
    pub rig_hz: f64,
    /// Who decides the changes of authority (`None` in recordings made before it was recorded).
    #[serde(default)]
    pub switching: Option<Switching>,
}

/// Who decides the changes of authority in an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Switching {
    /// The monitor's decisions switch authority (the operator may still take over).
    #[default]
    Monitor,
    /// The monitor's switching is off: the operator (or a simulated observer) takes over and
    /// hands back by command, and the monitor's evaluations are recorded only. Demonstrations
    /// and the Human baseline.
    Operator,
    /// The monitor's switching is off and nobody intervenes: an unassisted evaluation.
    Off,
}

/// A file and its content hash.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Identity {
    /// Path as given.
    pub path: String,
    /// Hex xxh3-64 of the identifying bytes.
    pub hash: String,
}

/// The camera frames taken at one policy step (one image per camera, in camera order).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSet {
    /// Policy step.
    pub step: u64,
    /// The frames (shared with the inference request that uses them).
    pub frames: Arc<Vec<Frame>>,
}

/// One policy step (30 Hz): the trajectory row. `action` is what the authority commanded for
/// this step: the policy's chunk action, or under operator authority the leaders' joints (the
/// teleoperation command, as ALOHA records it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Policy step.
    pub step: u64,
    /// Rig time.
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// Who executed this step.
    pub authority: Authority,
    /// The 28-dim observation (14 follower positions, 14 torques).
    pub state: Vec<f32>,
    /// The 14-dim action executed at this step.
    pub action: Vec<f32>,
    /// The leaders' 14 positions.
    pub leader: Vec<f32>,
    /// `seq` of each camera's frame at this step.
    pub frame_seq: Vec<u64>,
    /// Id of the proposal whose chunk supplied `action` (policy authority only).
    pub proposal: Option<u64>,
}

/// One rig cycle's command stream (200 Hz): the targets after the safety filter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandRecord {
    /// Rig time.
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// Who was in control.
    pub authority: Authority,
    /// What the runtime submitted to the rig this cycle (policy authority), before safety.
    pub submitted: Option<Vec<f32>>,
    /// The followers' targets streamed this cycle (after the safety filter).
    pub targets: Vec<f32>,
}

/// One proposal of the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProposalRecord {
    /// Run-unique id.
    pub id: u64,
    /// The step whose observation it was computed from (the chunk's action 0 is for this step).
    pub step: u64,
    /// When the observation was taken (rig time).
    #[serde(with = "robot::secs")]
    pub observed: Duration,
    /// When the proposal became available (rig time).
    #[serde(with = "robot::secs")]
    pub ready: Duration,
    /// Inference wall time (measured; in simulated time the modelled latency).
    #[serde(with = "robot::secs")]
    pub latency: Duration,
    /// Made under operator authority (not executed).
    pub background: bool,
    /// Views `C` and embedding size `D`.
    pub views: usize,
    /// `D`.
    pub dim: usize,
    /// `[C * D]` embeddings.
    pub embeddings: Vec<f32>,
    /// Chunk length `H`.
    pub horizon: usize,
    /// Action size `A`.
    pub action_dim: usize,
    /// `[H * A]` chunk in robot units.
    pub actions: Vec<f32>,
}

/// One evaluation of the monitor, with the fields of `replay`'s event (SPEC section 9) and
/// what the loop did with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationRecord {
    /// The proposal it scored.
    pub proposal: u64,
    /// The step it decides (the proposal's observation step).
    pub frame: u64,
    /// Rig time of the decision.
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// Mode it was evaluated in.
    pub mode: Mode,
    /// `s`.
    pub visual_support: Option<f64>,
    /// `r`.
    pub action_risk: Option<f64>,
    /// `r_bar`.
    pub action_risk_smoothed: Option<f64>,
    /// `g*`.
    pub group: Option<usize>,
    /// `P_{g*}` as `[trajectory_name, u]`.
    pub references: Vec<(String, u64)>,
    /// Accepted.
    pub accepted: bool,
    /// `accepted`, `rejected`, `empty`, `exhausted`.
    pub reason: String,
    /// Counter after the decision.
    pub counter: usize,
    /// Authority after the decision.
    pub authority: Mode,
    /// `theta_s` of the mode.
    pub threshold_support: Option<f64>,
    /// `theta_r` of the mode.
    pub threshold_risk: Option<f64>,
    /// Whether the decision switched authority.
    pub switched: bool,
    /// The loop applied the decision (false when authority was forced in between, so the
    /// decision was about a state that no longer held).
    pub applied: bool,
    /// Steps of the chunk already past when it arrived (skipped by latency-aware alignment).
    pub late_steps: u64,
}

/// A fault and what it caused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultRecord {
    /// Rig time.
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// Policy step.
    pub step: u64,
    /// Where (`rig`, `camera`, `policy`, `monitor`, `recorder`, or the rig fault's source).
    pub source: String,
    /// What (a short kind name).
    pub kind: String,
    /// The message.
    pub message: String,
}

/// An operator command as received.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperatorRecord {
    /// Rig time.
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// Policy step.
    pub step: u64,
    /// The command.
    pub command: OperatorCommand,
}

/// A change of authority.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AuthorityRecord {
    /// Rig time.
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// Policy step at which the new authority executes first.
    pub step: u64,
    /// The new authority.
    pub to: Authority,
    /// Why: `monitor`, `operator`, `fault`, `episode_start`.
    pub cause: String,
}

/// The end of an episode, written last.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEnd {
    /// Episode index.
    pub episode: u64,
    /// Rig time.
    #[serde(with = "robot::secs")]
    pub time: Duration,
    /// Steps executed.
    pub steps: u64,
    /// How it ended.
    pub outcome: Outcome,
    /// Who judged it (`operator`, `checker`, `time_limit`, `fault`).
    pub judged_by: String,
    /// Tallies.
    pub stats: EpisodeStats,
}

/// Counts and timings of an episode (also the loop's own tally that tests compare with the
/// recording).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// Rig cycles run.
    pub cycles: u64,
    /// Policy steps.
    pub steps: u64,
    /// Proposals computed.
    pub proposals: u64,
    /// Evaluations made.
    pub evaluations: u64,
    /// Scheduled evaluations skipped because inference was still busy (either mode).
    pub skipped_evaluations: u64,
    /// Steps executed under operator authority.
    pub operator_steps: u64,
    /// Cut-ins by the monitor.
    pub cut_ins: u64,
    /// Cut-outs by the monitor.
    pub cut_outs: u64,
    /// Faults.
    pub faults: u64,
    /// Records the recorder had to drop (its queue was full): a non-zero count marks the
    /// recording incomplete.
    pub dropped_records: u64,
    /// Cycles missed by the rig loop (hardware).
    pub missed_cycles: u64,
}

/// One record.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// First record of an episode.
    EpisodeStart(Box<EpisodeStart>),
    /// Camera frames of a step.
    Frames(FrameSet),
    /// The step's trajectory row.
    Step(StepRecord),
    /// A rig cycle's command stream.
    Command(CommandRecord),
    /// A proposal.
    Proposal(Box<ProposalRecord>),
    /// An evaluation.
    Evaluation(Box<EvaluationRecord>),
    /// A fault.
    Fault(FaultRecord),
    /// An operator command.
    Operator(OperatorRecord),
    /// A change of authority.
    Authority(AuthorityRecord),
    /// A ground-truth world event.
    World(WorldEvent),
    /// Last record of an episode.
    EpisodeEnd(Box<EpisodeEnd>),
}

/// Why recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// Filesystem trouble.
    #[error("recording {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Anything else (encoder, writer).
    #[error("recording {path}: {reason}")]
    Other {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// Where records go. One sink holds one episode at most at a time: `write` is called with an
/// `EpisodeStart`, then that episode's records, then its `EpisodeEnd`, after which the sink
/// finishes the episode's file (written whole or not at all).
pub trait RecordSink: Send {
    /// Store one record.
    fn write(&mut self, record: &Record) -> Result<(), RecordError>;
    /// Flush and close whatever is open (an episode cut short is finished as aborted).
    fn close(&mut self) -> Result<(), RecordError>;
}

/// A sink that keeps every record in memory (tests; tallies).
#[derive(Debug, Default, Clone)]
pub struct MemorySink {
    /// What was written.
    pub records: Arc<std::sync::Mutex<Vec<Record>>>,
}

impl RecordSink for MemorySink {
    fn write(&mut self, record: &Record) -> Result<(), RecordError> {
        self.records
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(record.clone());
        Ok(())
    }
    fn close(&mut self) -> Result<(), RecordError> {
        Ok(())
    }
}
