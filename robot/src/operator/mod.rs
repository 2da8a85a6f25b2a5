//! The operator's commands to the intervention loop: take over or hand back at any time
//! (manual override), e-stop, and the end of an episode with its label. A keyboard on a
//! terminal, a script in tests, and the simulator's scripted operator all implement
//! [`OperatorInput`]. The terminal keyboard is [`keyboard::KeyboardOperator`].

pub mod keyboard;

pub use keyboard::KeyboardOperator;

use crate::rig::Authority;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The task was completed.
    Success,
    /// The task failed (the operator's or the checker's judgement).
    Failure,
    /// The episode ran out of time.
    Timeout,
    /// The loop was stopped by a fault it could not recover from, or by the user.
    Aborted,
}

impl Outcome {
    /// Whether the episode counts as successful.
    pub fn is_success(self) -> bool {
        self == Outcome::Success
    }
}

/// One command of the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "command")]
pub enum OperatorCommand {
    /// Take control now (manual cut-in).
    TakeOver,
    /// Give control back to the policy now (manual cut-out).
    HandBack,
    /// Stop every arm (latched; the episode ends as aborted).
    EStop,
    /// End the episode with this outcome.
    End {
        /// The label.
        outcome: Outcome,
    },
}

/// What the operator can see when polled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorView {
    /// Rig time.
    pub time: Duration,
    /// Time since the episode started.
    pub episode_time: Duration,
    /// Who is in control.
    pub authority: Authority,
    /// The current 30 Hz step of the episode.
    pub step: u64,
}

/// A source of operator commands, polled by the control thread every control cycle. It must
/// not block.
pub trait OperatorInput {
    /// Commands issued since the last poll, oldest first (usually none).
    fn poll(&mut self, view: &OperatorView, out: &mut Vec<OperatorCommand>);
}

/// Commands at given episode times (tests, scripted runs).
#[derive(Debug, Clone, Default)]
pub struct ScriptedOperator {
    script: Vec<(Duration, OperatorCommand)>,
    next: usize,
}

impl ScriptedOperator {
    /// Commands at episode times; they are issued in time order.
    pub fn new(mut script: Vec<(Duration, OperatorCommand)>) -> Self {
        script.sort_by_key(|(t, _)| *t);
        ScriptedOperator { script, next: 0 }
    }

    /// Start the script again (a new episode).
    pub fn rewind(&mut self) {
        self.next = 0;
    }
}

impl OperatorInput for ScriptedOperator {
    fn poll(&mut self, view: &OperatorView, out: &mut Vec<OperatorCommand>) {
        while let Some((t, c)) = self.script.get(self.next) {
            if *t > view.episode_time {
                break;
            }
            out.push(*c);
            self.next += 1;
        }
    }
}

/// An operator that never says anything.
#[derive(Debug, Clone, Copy, Default)]
pub struct SilentOperator;

impl OperatorInput for SilentOperator {
    fn poll(&mut self, _view: &OperatorView, _out: &mut Vec<OperatorCommand>) {}
}
