//! The deployment configuration: the engine's tables (`[monitor]`, `[schedule]`,
//! `[calibration]`, SPEC section 8) plus a `[runtime]` table for the loop itself. Every key has
//! the paper's value as its default; unknown keys and out-of-range values are errors that name
//! the key.

use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;

/// How the rig's 200 Hz cycles fill the time between two 30 Hz policy actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Between {
    /// Linear interpolation from action `k` toward action `k + 1` over the step (smooth; the
    /// follower reaches `a_k` at the start of step `k`, as a 30 Hz controller would).
    Interpolate,
    /// Hold action `k` for the whole step (a staircase at 30 Hz).
    Hold,
}

/// How a new chunk meets the one being executed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChunkMode {
    /// The new chunk replaces the old one as soon as it arrives (receding horizon).
    Replace,
    /// The new chunk waits until the old one has executed `actions_per_chunk` actions.
    Append,
    /// ACT's temporal ensembling: every step executes the weighted mean of the actions that
    /// all chunks still running propose for it, the chunk `i`-th oldest among them weighted
    /// `exp(-ensemble_decay * i)` (older proposals count more, as in ACT). A new chunk joins
    /// as soon as it arrives.
    Ensemble,
}

/// When the cameras are captured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Capture {
    /// At every policy step; the recording holds every step's frames (what `memory build`,
    /// `segments extract`, training and the LeRobot export need).
    EveryStep,
    /// Only at the steps where a frame is used: a proposal or a monitor evaluation. The
    /// recording holds the frames of those steps, and each `/step` row's `frame_seq` names
    /// the capture in force. For evaluations that only count outcomes: a simulated camera
    /// renders at every capture, and rendering is most of a rollout's time there; the rollout
    /// itself is the same either way (a frame is taken from the state of its step).
    OnDemand,
    /// As `on_demand`, and at every step under operator authority: the recording holds the
    /// frames of every step of its operator intervals, which is what `segments extract` needs
    /// from a collection (the steps under the policy are not trained on).
    OperatorSteps,
}

/// Who is in control when an episode starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Start {
    /// The policy (deployment).
    Policy,
    /// The operator (demonstrations; a policy then only proposes in the background).
    Operator,
}

/// The `[runtime]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Rig control rate (teleoperation rate; the paper's 200 Hz).
    pub rig_hz: f64,
    /// Actions of a chunk executed before the next proposal is requested (under policy
    /// authority a proposal is also requested at every evaluation step).
    pub actions_per_chunk: u64,
    /// How a new chunk meets the current one.
    pub chunk_mode: ChunkMode,
    /// `chunk_mode = "ensemble"`: the weights' decay per chunk (ACT's `m`, 0.01; 0 weights
    /// every chunk alike).
    pub ensemble_decay: f64,
    /// What the rig does between two policy actions.
    pub between_actions: Between,
    /// When the cameras are captured.
    pub capture: Capture,
    /// Who starts each episode.
    pub start: Start,
    /// Episode time limit, s (the episode ends as `timeout`).
    pub time_limit_s: f64,
    /// A camera frame older than this (s) is a fault.
    pub camera_stale_s: f64,
    /// Longest wait for the rig to become ready at an episode start, s.
    pub ready_timeout_s: f64,
    /// Inference latency modelled under simulated time, s (the proposal computed from the
    /// observation at `t` is delivered at `t + latency` on the simulated clock, so runs are
    /// reproducible). Ignored on real time, where latency is measured.
    pub simulated_latency_s: f64,
    /// Records the recorder queue holds before it drops (real time only; simulated runs wait
    /// for the recorder, so their recordings are always complete).
    pub recorder_queue: usize,
    /// Record the 200 Hz command stream (`/command`).
    pub record_commands: bool,
    /// Episodes to run (`deploy`).
    pub episodes: u64,
    /// End the episode (as `failure`, judged by `handoff_cycles`) after this many complete
    /// handoff cycles, i.e. hand-backs to the policy by the monitor or the operator (the
    /// paper's handoff protocol stops at five); 0: no limit.
    pub max_handoff_cycles: u64,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            rig_hz: 200.0,
            actions_per_chunk: 6,
            chunk_mode: ChunkMode::Replace,
            ensemble_decay: 0.01,
            between_actions: Between::Interpolate,
            capture: Capture::EveryStep,
            start: Start::Policy,
            time_limit_s: 60.0,
            camera_stale_s: 0.2,
            ready_timeout_s: 2.0,
            simulated_latency_s: 0.0,
            recorder_queue: 4096,
            record_commands: true,
            episodes: 1,
            max_handoff_cycles: 0,
        }
    }
}

impl RuntimeConfig {
    /// The rig's control period.
    pub fn rig_period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.rig_hz)
    }

    fn validate(&self, origin: &str, action_hz: f64) -> Result<(), ConfigError> {
        let bad = |key: &str, value: String, reason: &str| ConfigError::Invalid {
            path: origin.to_string(),
            key: format!("runtime.{key}"),
            value,
            reason: reason.to_string(),
        };
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(bad(key, v.to_string(), "must be a positive number"))
            }
        };
        positive("rig_hz", self.rig_hz)?;
        positive("time_limit_s", self.time_limit_s)?;
        positive("camera_stale_s", self.camera_stale_s)?;
        positive("ready_timeout_s", self.ready_timeout_s)?;
        if self.rig_hz < action_hz {
            return Err(bad(
                "rig_hz",
                self.rig_hz.to_string(),
                &format!("must be at least schedule.policy_action_hz ({action_hz})"),
            ));
        }
        if !(self.simulated_latency_s.is_finite() && self.simulated_latency_s >= 0.0) {
            return Err(bad(
                "simulated_latency_s",
                self.simulated_latency_s.to_string(),
                "must be >= 0",
            ));
        }
        if self.actions_per_chunk == 0 {
            return Err(bad("actions_per_chunk", "0".into(), "must be at least 1"));
        }
        if !(self.ensemble_decay.is_finite() && self.ensemble_decay >= 0.0) {
            return Err(bad(
                "ensemble_decay",
                self.ensemble_decay.to_string(),
                "must be finite and >= 0",
            ));
        }
        if self.recorder_queue == 0 {
            return Err(bad("recorder_queue", "0".into(), "must be at least 1"));
        }
        Ok(())
    }
}

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The engine's tables.
    #[error(transparent)]
    Engine(#[from] engine::config::ConfigError),
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Not TOML, or a key of the wrong type or unknown.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message.
        message: String,
    },
    /// A value out of range.
    #[error("{path}: `{key}` = {value}: {reason}")]
    Invalid {
        /// The file.
        path: String,
        /// Dotted key.
        key: String,
        /// The value found.
        value: String,
        /// What is allowed.
        reason: String,
    },
}

/// The whole deployment configuration.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DeployConfig {
    /// `[monitor]`, `[schedule]`, `[calibration]`.
    pub engine: engine::config::Config,
    /// `[runtime]`.
    pub runtime: RuntimeConfig,
}

impl DeployConfig {
    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = fileio::read_input_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text; `origin` names the source in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let parse_err = |e: &dyn std::fmt::Display| ConfigError::Parse {
            path: origin.to_string(),
            message: fileio::shorten(e.to_string().trim_end()),
        };
        let mut table: toml::Table = toml::from_str(text).map_err(|e| parse_err(&e))?;
        let runtime: RuntimeConfig = match table.remove("runtime") {
            Some(v) => v.try_into().map_err(|e| parse_err(&e))?,
            None => RuntimeConfig::default(),
        };
        let rest = toml::to_string(&table).map_err(|e| parse_err(&e))?;
        let engine = engine::config::Config::parse(&rest, origin)?;
        runtime.validate(origin, engine.schedule.policy_action_hz)?;
        Ok(DeployConfig { engine, runtime })
    }

    /// The configuration as TOML text (recorded in every episode).
    pub fn to_toml(&self) -> String {
        let mut table = toml::Table::try_from(&self.engine).unwrap_or_default();
        if let Ok(v) = toml::Value::try_from(&self.runtime) {
            table.insert("runtime".into(), v);
        }
        toml::to_string(&table).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let c = DeployConfig::parse("", "t").unwrap();
        assert_eq!(c.runtime.rig_hz, 200.0);
        assert_eq!(c.runtime.actions_per_chunk, 6);
        assert_eq!(c.engine.schedule.policy_eval_hz, 5.0);
        assert_eq!(c.engine.monitor.k, 16);
    }

    #[test]
    fn both_sets_of_tables_parse_and_round_trip() {
        let c = DeployConfig::parse(
            "[monitor]\nk = 8\n[runtime]\nrig_hz = 100.0\nbetween_actions = \"hold\"\n",
            "t",
        )
        .unwrap();
        assert_eq!(c.engine.monitor.k, 8);
        assert_eq!(c.runtime.rig_hz, 100.0);
        assert_eq!(c.runtime.between_actions, Between::Hold);
        assert_eq!(DeployConfig::parse(&c.to_toml(), "again").unwrap(), c);
    }

    #[test]
    fn bad_keys_and_values_are_named() {
        let e = DeployConfig::parse("[runtime]\nrig_hz = 10.0\n", "f.toml").unwrap_err();
        assert!(e.to_string().contains("runtime.rig_hz"), "{e}");
        let e = DeployConfig::parse("[runtime]\nbogus = 1\n", "f.toml").unwrap_err();
        assert!(e.to_string().contains("bogus"), "{e}");
        let e = DeployConfig::parse("[monitor]\nk = 0\n", "f.toml").unwrap_err();
        assert!(e.to_string().contains("monitor.k"), "{e}");
        let e = DeployConfig::parse("[runtime]\nactions_per_chunk = 0\n", "f.toml").unwrap_err();
        assert!(e.to_string().contains("actions_per_chunk"), "{e}");
        for bad in ["-0.5", "nan", "inf"] {
            let text = format!("[runtime]\nchunk_mode = \"ensemble\"\nensemble_decay = {bad}\n");
            let e = DeployConfig::parse(&text, "f.toml").unwrap_err();
            assert!(e.to_string().contains("runtime.ensemble_decay"), "{e}");
        }
        let ok = DeployConfig::parse("[runtime]\nchunk_mode = \"ensemble\"\n", "f.toml").unwrap();
        assert_eq!(ok.runtime.chunk_mode, ChunkMode::Ensemble);
        assert_eq!(ok.runtime.ensemble_decay, 0.01);
    }
}
