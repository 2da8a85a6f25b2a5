//! The loop's timing on real time: the bench rig's simulated firmware arms each on their own
//! thread over the in-process bus (on the monotonic clock), the scripted policy taking a
//! configurable wall time per proposal on the inference thread, and the loop pacing itself
//! with absolute deadlines. What it measures is the command stream the rig sees: the period
//! between consecutive 30 Hz policy steps and between 200 Hz rig cycles, and how many steps
//! started later than one rig period after their deadline. `autointervene bench --loop-timing`
//! prints it.

use crate::episode::{Loop, Parts};
use crate::record::{Record, RecordError, RecordSink};
use crate::testkit::{self, BenchCameras, Knobs};
use engine::monitor::{ModeThresholds, Thresholds};
use robot::clock::{Clock, MonotonicClock};
use robot::environment::Hardware;
use robot::operator::SilentOperator;
use robot::protocol::FirmwareVersion;
use robot::rig::{PiperRig, RigConfig};
use robot::sim_arm::{SimArm, SimArmConfig, SimArmThread};
use robot::transport::bus::VirtualBus;
use serde::Serialize;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Percentiles of a set of durations, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    /// Samples.
    pub n: usize,
    /// Median.
    pub p50_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest.
    pub max_ms: f64,
}

impl Spread {
    /// Type-7 percentiles of `v` (seconds).
    pub fn of(v: &mut [f64]) -> Spread {
        v.sort_by(f64::total_cmp);
        let q =
            |p: f64| engine::calibration::quantile(&mut v.to_vec(), p).unwrap_or(f64::NAN) * 1e3;
        Spread {
            n: v.len(),
            p50_ms: q(0.5),
            p99_ms: q(0.99),
            max_ms: v.last().copied().unwrap_or(f64::NAN) * 1e3,
        }
    }
}

/// The loop's measured timing.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopTiming {
    /// Wall time of one proposal (the scripted policy's sleep).
    pub policy_latency_ms: f64,
    /// Seconds run.
    pub seconds: f64,
    /// Period between consecutive policy steps (nominal 1/30 s).
    pub step_period: Spread,
    /// How far each step's start was from its exact time on the 30 Hz grid (absolute).
    pub step_lateness: Spread,
    /// Steps that started more than one rig period after their deadline.
    pub deadline_misses: u64,
    /// Period between consecutive rig cycles (nominal 5 ms), from the command stream's times.
    pub cycle_period: Spread,
    /// Rig cycles the pacing missed entirely.
    pub missed_cycles: u64,
    /// Proposals made, evaluations made, and faults.
    pub proposals: u64,
    /// Evaluations.
    pub evaluations: u64,
    /// Faults (a healthy run has none).
    pub faults: u64,
    /// Measured inference latency of the proposals (wall), for reference.
    pub inference: Spread,
    /// Median number of chunk actions skipped on arrival (latency-aware alignment).
    pub late_steps_median: f64,
}

/// Keeps only what timing needs from the records (cycle times, proposal latencies).
#[derive(Default, Clone)]
struct TimingSink {
    cycles: Arc<Mutex<Vec<f64>>>,
    latencies: Arc<Mutex<Vec<f64>>>,
    late_steps: Arc<Mutex<Vec<f64>>>,
}

impl RecordSink for TimingSink {
    fn write(&mut self, r: &Record) -> Result<(), RecordError> {
        match r {
            Record::Command(c) => self
                .cycles
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(c.time.as_secs_f64()),
            Record::Proposal(p) => self
                .latencies
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(p.latency.as_secs_f64()),
            Record::Evaluation(e) => self
                .late_steps
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(e.late_steps as f64),
            _ => {}
        }
        Ok(())
    }
    fn close(&mut self) -> Result<(), RecordError> {
        Ok(())
    }
}

/// Runs the bench rig on real time for `seconds` with proposals taking `latency` and returns
/// the measured timing.
pub fn loop_timing(
    latency: Duration,
    seconds: f64,
) -> Result<LoopTiming, crate::episode::RuntimeError> {
    const HORIZON: usize = 20;
    let clock = Arc::new(MonotonicClock::new());
    let dyn_clock: Arc<dyn Clock> = clock.clone();
    let fw = FirmwareVersion::new(1, 8, 6);
    let mut threads: Vec<SimArmThread> = Vec::new();
    let mut hosts = Vec::new();
    for side in ["left", "right"] {
        let bus = VirtualBus::new(dyn_clock.clone());
        let f = SimArmConfig::follower(&format!("{side}/follower"), fw);
        let l = SimArmConfig::rig_leader(&format!("{side}/leader"), fw);
        threads.push(
            SimArm::new(f, bus.port("follower")).spawn(dyn_clock.clone(), Duration::from_millis(1)),
        );
        threads.push(
            SimArm::new(l, bus.port("leader")).spawn(dyn_clock.clone(), Duration::from_millis(1)),
        );
        hosts.push(bus.port("host"));
    }
    let right = hosts.pop().expect("two buses");
    let left = hosts.pop().expect("two buses");
    let mut rig = PiperRig::new(
        RigConfig::default(),
        Box::new(left),
        Box::new(right),
        dyn_clock.clone(),
    );
    let cameras = BenchCameras::new();
    let mut env = Hardware::new(clock.clone(), cameras, "bench");

    let mut cfg = testkit::config("");
    cfg.runtime.time_limit_s = seconds;
    cfg.runtime.camera_stale_s = 1.0;
    // Accept everything: the measurement is of timing, not of decisions.
    let all = ModeThresholds {
        visual_support: -1.0,
        action_risk: f64::MAX,
        samples: 0,
    };
    let th = Thresholds {
        policy: all,
        operator: all,
    };
    let knobs = Knobs::default();
    knobs.set(|k| k.sleep = latency);
    let deployed = testkit::deployed(&cfg, testkit::memory(), th, knobs, HORIZON);
    let sink = TimingSink::default();
    let mut lp = Loop::new(cfg, Some(deployed), Box::new(sink.clone()), false);
    let mut op = SilentOperator;
    let mut parts = Parts {
        env: &mut env,
        rig: &mut rig,
        operator: &mut op,
    };
    let summary = lp.run_episode(&mut parts, 0)?;
    lp.finish()?;
    drop(threads);

    let walls: Vec<f64> = summary
        .step_wall_times
        .iter()
        .map(|d| d.as_secs_f64())
        .collect();
    let mut periods: Vec<f64> = walls.windows(2).map(|w| w[1] - w[0]).collect();
    let period = 1.0 / 30.0;
    let w0 = walls.first().copied().unwrap_or(0.0);
    // Against the exact 30 Hz grid (steps start at the nearest 200 Hz cycle, so up to 2.5 ms
    // either side is the grid, not lateness); a miss is a step more than a cycle late.
    let offsets: Vec<f64> = walls
        .iter()
        .enumerate()
        .map(|(s, w)| w - w0 - s as f64 * period)
        .collect();
    let misses = offsets.iter().filter(|&&l| l > 0.005).count() as u64;
    let mut late: Vec<f64> = offsets.iter().map(|l| l.abs()).collect();
    let cycles = sink
        .cycles
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .clone();
    let mut cycle_periods: Vec<f64> = cycles.windows(2).map(|w| w[1] - w[0]).collect();
    let mut lat = sink
        .latencies
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .clone();
    let s = &summary.end.stats;
    Ok(LoopTiming {
        policy_latency_ms: latency.as_secs_f64() * 1e3,
        seconds,
        step_period: Spread::of(&mut periods),
        step_lateness: Spread::of(&mut late),
        deadline_misses: misses,
        cycle_period: Spread::of(&mut cycle_periods),
        missed_cycles: s.missed_cycles,
        proposals: s.proposals,
        evaluations: s.evaluations,
        faults: s.faults,
        inference: Spread::of(&mut lat),
        late_steps_median: {
            let mut v = sink
                .late_steps
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone();
            engine::calibration::quantile(&mut v, 0.5).unwrap_or(f64::NAN)
        },
    })
}

impl LoopTiming {
    /// The report as a table.
    pub fn table(&self) -> String {
        let row = |name: &str, s: &Spread, nominal: f64| {
            format!(
                "{name:<24} {:>7} {:>9.2} {:>9.2} {:>9.2}   nominal {nominal:.2} ms\n",
                s.n, s.p50_ms, s.p99_ms, s.max_ms
            )
        };
        let mut t = format!(
            "intervention loop on the bench rig, real time, {:.0} s, policy proposals of {:.0} ms\n",
            self.seconds, self.policy_latency_ms
        );
        t += &format!(
            "{:<24} {:>7} {:>9} {:>9} {:>9}\n",
            "", "n", "p50 ms", "p99 ms", "max ms"
        );
        t += &row("30 Hz step period", &self.step_period, 1e3 / 30.0);
        t += &row("|step start - grid|", &self.step_lateness, 0.0);
        t += &row("200 Hz cycle period", &self.cycle_period, 5.0);
        t += &row("inference latency", &self.inference, self.policy_latency_ms);
        t += &format!(
            "deadline misses (a step > 5 ms late): {} of {} steps; cycles missed: {}; proposals {}, evaluations {}, faults {}\n",
            self.deadline_misses, self.step_lateness.n, self.missed_cycles, self.proposals, self.evaluations, self.faults
        );
        t += &format!(
            "chunk actions skipped on arrival (median): {}\n",
            self.late_steps_median
        );
        t
    }
}
