//! A minimal closed loop for the simulator's own tests, benchmarks and the render command:
//! per 5 ms cycle `env.advance`, `rig.cycle`, `operator.poll` (authority switches applied to
//! the rig), cameras captured at 30 Hz if asked. The runtime's intervention loop (policy,
//! monitor, recorder) is the real one; this one runs the expert alone.

use crate::env::CYCLE;
use robot::camera::Frame;
use robot::environment::{Environment, WorldEvent};
use robot::operator::{OperatorCommand, OperatorInput, OperatorView, Outcome};
use robot::rig::{Authority, Rig};
use std::time::Duration;

/// What a run of [`run_episode`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRun {
    /// How it ended.
    pub outcome: Outcome,
    /// Episode length (rig time).
    pub duration: Duration,
    /// Ground-truth events.
    pub events: Vec<WorldEvent>,
    /// Operator commands with their rig times.
    pub commands: Vec<(Duration, OperatorCommand)>,
    /// The followers' 14 positions at every 30 Hz step (a trace for determinism checks).
    pub trace: Vec<[f32; 14]>,
    /// Camera captures made.
    pub frames: u64,
}

/// Run one episode (after `env.reset`) with `operator` until it ends it, the checker reports
/// an outcome and the operator has ended (demo mode) or `limit` passes. With
/// `capture`, the cameras are captured at every 30 Hz step.
pub fn run_episode(
    env: &mut dyn Environment,
    rig: &mut dyn Rig,
    operator: &mut dyn OperatorInput,
    limit: Duration,
    capture: bool,
) -> EpisodeRun {
    let clock = env.clock();
    let start = clock.now();
    let mut events = Vec::new();
    let mut commands = Vec::new();
    let mut trace = Vec::new();
    let mut cmds = Vec::new();
    let mut frames = vec![Frame::default(); env.cameras().names().len()];
    let mut n_frames = 0;
    let mut step = 0u64;
    let mut cycle = 0u64;
    let outcome = loop {
        env.advance(CYCLE);
        let state = rig.cycle().clone();
        let now = clock.now();
        let episode_time = now.saturating_sub(start);
        // 30 Hz steps on the 200 Hz cycle: step k starts at the first cycle at or after k/30 s.
        let due = Duration::from_secs_f64(step as f64 / 30.0);
        if episode_time >= due {
            trace.push(state.positions);
            if capture && env.cameras().capture(now, &mut frames).is_ok() {
                n_frames += 1;
            }
            step += 1;
        }
        cmds.clear();
        let view = OperatorView {
            time: now,
            episode_time,
            authority: rig.authority(),
            step,
        };
        operator.poll(&view, &mut cmds);
        let mut end = None;
        for c in &cmds {
            commands.push((episode_time, *c));
            match c {
                OperatorCommand::TakeOver => {
                    let _ = rig.set_authority(Authority::Operator);
                }
                OperatorCommand::HandBack => {
                    let _ = rig.set_authority(Authority::Policy);
                }
                OperatorCommand::EStop => {
                    let _ = rig.emergency_stop();
                    end = Some(Outcome::Aborted);
                }
                OperatorCommand::End { outcome } => end = Some(*outcome),
            }
        }
        env.take_events(&mut events);
        cycle += 1;
        if let Some(o) = end {
            break o;
        }
        if episode_time >= limit {
            break env.outcome().unwrap_or(Outcome::Timeout);
        }
    };
    let _ = cycle;
    EpisodeRun {
        outcome,
        duration: clock.now().saturating_sub(start),
        events,
        commands,
        trace,
        frames: n_frames,
    }
}
