//! The live status line: authority, `s` and `r_bar` against their thresholds, the persistence
//! counter, inference latency, and a bell on every cut-in, so that the operator hears the
//! monitor ask for help without watching the screen.

use crate::record::EpisodeEnd;
use robot::rig::Authority;
use std::io::Write;
use std::time::{Duration, Instant};

/// What the status line shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Status {
    /// Time since the episode started.
    pub time: Duration,
    /// Policy step.
    pub step: u64,
    /// Who is in control.
    pub authority: Authority,
    /// `s` of the last evaluation.
    pub visual_support: Option<f64>,
    /// `r_bar` of the last evaluation.
    pub smoothed_risk: Option<f64>,
    /// `theta_s` of the current mode.
    pub threshold_support: Option<f64>,
    /// `theta_r` of the current mode.
    pub threshold_risk: Option<f64>,
    /// The persistence counter.
    pub counter: usize,
    /// The last proposal's inference latency.
    pub latency: Option<Duration>,
    /// Faults so far.
    pub faults: u64,
}

/// Where the status goes.
pub trait StatusDisplay {
    /// Called every control cycle; implementations throttle.
    fn show(&mut self, status: &Status);
    /// Authority changed (`cause`: `monitor`, `operator`, `fault`, ...).
    fn switched(&mut self, to: Authority, cause: &str);
    /// The episode ended.
    fn finish(&mut self, end: &EpisodeEnd);
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:.digits$}"))
}

impl Status {
    /// The line, without a terminal's control characters.
    pub fn line(&self) -> String {
        let who = match self.authority {
            Authority::Policy => "POLICY  ",
            Authority::Operator => "OPERATOR",
        };
        format!(
            "{who} t={:6.2}s step={:5}  s={}/{}  r_bar={}/{}  c={}  latency={}  faults={}",
            self.time.as_secs_f64(),
            self.step,
            opt(self.visual_support, 3),
            opt(self.threshold_support, 3),
            opt(self.smoothed_risk, 2),
            opt(self.threshold_risk, 2),
            self.counter,
            self.latency
                .map_or_else(|| "-".into(), |l| format!("{:.0}ms", l.as_secs_f64() * 1e3)),
            self.faults
        )
    }
}

/// The status line on a terminal (stderr), redrawn at most 10 times a second, with a bell on
/// every cut-in by the monitor or a fault.
#[derive(Debug)]
pub struct TerminalStatus {
    last: Option<Instant>,
    interval: Duration,
}

impl Default for TerminalStatus {
    fn default() -> Self {
        TerminalStatus {
            last: None,
            interval: Duration::from_millis(100),
        }
    }
}

impl StatusDisplay for TerminalStatus {
    fn show(&mut self, status: &Status) {
        if self.last.is_some_and(|t| t.elapsed() < self.interval) {
            return;
        }
        self.last = Some(Instant::now());
        let mut err = std::io::stderr().lock();
        let _ = write!(err, "\r\x1b[2K{}", status.line());
        let _ = err.flush();
    }

    fn switched(&mut self, to: Authority, cause: &str) {
        let mut err = std::io::stderr().lock();
        let bell = if to == Authority::Operator && cause != "operator" && cause != "episode_start" {
            "\x07"
        } else {
            ""
        };
        let _ = writeln!(err, "\r\x1b[2K{bell}-> {to:?} ({cause})");
        self.last = None;
    }

    fn finish(&mut self, end: &EpisodeEnd) {
        let _ = writeln!(
            std::io::stderr(),
            "\r\x1b[2Kepisode {} ended: {:?} ({}) after {} steps, {} cut-ins, {} cut-outs, {} faults",
            end.episode,
            end.outcome,
            end.judged_by,
            end.steps,
            end.stats.cut_ins,
            end.stats.cut_outs,
            end.stats.faults
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_shows_scores_against_thresholds() {
        let s = Status {
            time: Duration::from_millis(1500),
            step: 45,
            authority: Authority::Policy,
            visual_support: Some(0.91234),
            smoothed_risk: Some(1.5),
            threshold_support: Some(0.85),
            threshold_risk: Some(2.25),
            counter: 1,
            latency: Some(Duration::from_millis(180)),
            faults: 0,
        };
        let l = s.line();
        assert!(l.starts_with("POLICY"), "{l}");
        assert!(l.contains("s=0.912/0.850"), "{l}");
        assert!(l.contains("r_bar=1.50/2.25"), "{l}");
        assert!(l.contains("c=1") && l.contains("latency=180ms"), "{l}");
    }
}
