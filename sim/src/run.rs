//! A minimal closed loop for the simulator's own tests, benchmarks and the render command:
//! per 5 ms cycle `env.advance`, `rig.cycle`, `operator.poll` (authority switches applied to
//! the rig), cameras captured at 30 Hz if asked. The runtime's intervention loop (policy,
//! monitor, recorder) is the real one; this one runs the expert alone, or an open-loop replay
//! of recorded actions watched by the expert ([`replay_episode`]).

use crate::env::CYCLE;
use robot::camera::Frame;
use robot::environment::{Environment, WorldEvent};
use robot::operator::{OperatorCommand, OperatorInput, OperatorView, Outcome};
use robot::rig::{Authority, QueueMode, Rig};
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
    /// The executed action at every 30 Hz step: the leaders' positions under operator
    /// authority, the replayed action under policy authority (what a policy trained on the
    /// episode would learn to output).
    pub actions: Vec<[f32; 14]>,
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
    run(env, rig, operator, None, limit, capture)
}

/// Run one episode (after `env.reset`) under an open-loop replay "policy": the rig is put
/// under policy authority and, whenever it has it, the followers are sent `actions[k]` of the
/// 30 Hz step `k` of the episode's clock (linearly interpolated between steps, as the runtime
/// does; the last action is held once they run out). `operator` watches and may take over and
/// hand back (the expert in Human mode); under operator authority it moves the leaders. Ends
/// when the checker reports an outcome, the operator ends it, or at `limit`.
pub fn replay_episode(
    env: &mut dyn Environment,
    rig: &mut dyn Rig,
    operator: &mut dyn OperatorInput,
    actions: &[[f32; 14]],
    limit: Duration,
) -> EpisodeRun {
    run(env, rig, operator, Some(actions), limit, false)
}

fn run(
    env: &mut dyn Environment,
    rig: &mut dyn Rig,
    operator: &mut dyn OperatorInput,
    replay: Option<&[[f32; 14]]>,
    limit: Duration,
    capture: bool,
) -> EpisodeRun {
    let clock = env.clock();
    let start = clock.now();
    let mut events = Vec::new();
    let mut commands = Vec::new();
    let mut trace = Vec::new();
    let mut actions = Vec::new();
    let target = |t: Duration| -> Option<[f32; 14]> {
        let a = replay.filter(|a| !a.is_empty())?;
        let x = t.as_secs_f64() * 30.0;
        let k = (x.floor() as usize).min(a.len() - 1);
        let f = (x - k as f64).clamp(0.0, 1.0) as f32;
        let b = a[(k + 1).min(a.len() - 1)];
        Some(std::array::from_fn(|i| a[k][i] + f * (b[i] - a[k][i])))
    };
    if let Some(a) = target(Duration::ZERO) {
        let _ = rig.submit_policy(&[a], QueueMode::Replace);
        let _ = rig.set_authority(Authority::Policy);
    }
    let mut cmds = Vec::new();
    let mut frames = vec![Frame::default(); env.cameras().names().len()];
    let mut n_frames = 0;
    let mut step = 0u64;
    let mut cycle = 0u64;
    let outcome = loop {
        env.advance(CYCLE);
        let now = clock.now();
        let episode_time = now.saturating_sub(start);
        let replayed = match target(episode_time) {
            Some(a) if rig.authority() == Authority::Policy => {
                let _ = rig.submit_policy(&[a], QueueMode::Replace);
                Some(a)
            }
            _ => None,
        };
        let state = rig.cycle().clone();
        // 30 Hz steps on the 200 Hz cycle: step k starts at the first cycle at or after k/30 s.
        let due = Duration::from_secs_f64(step as f64 / 30.0);
        if episode_time >= due {
            trace.push(state.positions);
            actions.push(replayed.unwrap_or(state.leader_positions));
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
                    if let Some(a) = target(episode_time) {
                        rig.flush_policy_queue();
                        let _ = rig.submit_policy(&[a], QueueMode::Replace);
                        let _ = rig.set_authority(Authority::Policy);
                    }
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
        if replay.is_some() {
            if let Some(o) = env.outcome() {
                break o;
            }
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
        actions,
        frames: n_frames,
    }
}
