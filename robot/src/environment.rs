//! The world around the rig, as the intervention loop sees it: what moves time forward between
//! control cycles, the cameras, the task checker and ground-truth events. On hardware time
//! passes by itself (the loop sleeps to its deadline), the cameras are devices and the operator
//! judges success; in the simulator, `advance` steps the physics and the simulated firmware on
//! a manual clock, and the task reports its own subtasks and perturbations. The runtime drives
//! both through [`Environment`].

use crate::camera::CameraSource;
use crate::clock::{Clock, MonotonicClock, Ticker};
use crate::operator::Outcome;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;

/// Something that happened in the world, with its time (subtask completed, perturbation
/// applied, failure visible, state recovered). Recorded as ground truth; the simulator's
/// evaluation reads these back from the recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldEvent {
    /// Rig time.
    #[serde(with = "crate::secs")]
    pub time: Duration,
    /// What kind (`subtask`, `perturbation`, `failure_visible`, `recovered`, ...).
    pub kind: String,
    /// Free-form details (names, poses).
    pub detail: serde_json::Value,
}

/// What an episode is about, from [`Environment::reset`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct EpisodeSetup {
    /// Task name (the memory's task label).
    pub task: String,
    /// Seed of the episode, if the world has one.
    pub seed: Option<u64>,
    /// Free-form description (perturbation plan, scene).
    pub detail: serde_json::Value,
}

/// Why the environment failed.
#[derive(Debug, thiserror::Error)]
pub enum EnvironmentError {
    /// Anything the world reports.
    #[error("environment: {0}")]
    World(String),
}

/// The world around the rig (see the module docs).
pub trait Environment {
    /// The clock every part of the loop reads.
    fn clock(&self) -> Arc<dyn Clock>;
    /// Whether time is simulated (a manual clock that only `advance` moves): the loop then
    /// models inference latency instead of measuring it, so that runs are reproducible.
    fn simulated(&self) -> bool;
    /// Move to the start of the next control cycle of length `period`: hardware sleeps to the
    /// deadline, the simulator steps. Returns how many whole cycles were missed (hardware).
    fn advance(&mut self, period: Duration) -> u64;
    /// The cameras.
    fn cameras(&mut self) -> &mut dyn CameraSource;
    /// Prepare a new episode (the simulator resets the scene; hardware has the operator do it).
    fn reset(&mut self, episode: u64) -> Result<EpisodeSetup, EnvironmentError>;
    /// The task checker's verdict, if it has one now (`None` on hardware: the operator says).
    fn outcome(&mut self) -> Option<Outcome>;
    /// Ground-truth events since the last call.
    fn take_events(&mut self, out: &mut Vec<WorldEvent>);
}

/// A real rig's world: the monotonic clock, a ticker for absolute deadlines, and cameras.
pub struct Hardware<C: CameraSource> {
    clock: Arc<MonotonicClock>,
    ticker: Option<Ticker>,
    cameras: C,
    task: String,
}

impl<C: CameraSource> Hardware<C> {
    /// Real time on `clock` (the one the rig and the cameras use) with these cameras, for
    /// `task`.
    pub fn new(clock: Arc<MonotonicClock>, cameras: C, task: &str) -> Self {
        Hardware {
            clock,
            ticker: None,
            cameras,
            task: task.to_string(),
        }
    }
}

impl<C: CameraSource> Environment for Hardware<C> {
    fn clock(&self) -> Arc<dyn Clock> {
        self.clock.clone()
    }
    fn simulated(&self) -> bool {
        false
    }
    fn advance(&mut self, period: Duration) -> u64 {
        self.ticker
            .get_or_insert_with(|| Ticker::new(period))
            .wait()
    }
    fn cameras(&mut self) -> &mut dyn CameraSource {
        &mut self.cameras
    }
    fn reset(&mut self, _episode: u64) -> Result<EpisodeSetup, EnvironmentError> {
        Ok(EpisodeSetup {
            task: self.task.clone(),
            seed: None,
            detail: serde_json::Value::Null,
        })
    }
    fn outcome(&mut self) -> Option<Outcome> {
        None
    }
    fn take_events(&mut self, _out: &mut Vec<WorldEvent>) {}
}
