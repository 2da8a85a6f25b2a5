//! A bench rig for running the intervention loop without hardware or the MuJoCo simulator: the
//! simulated PiPER firmware arms of `robot::sim_arm` on the in-process bus (real driver, real
//! safety layer, real rig), cameras that render images from the followers' joints, and a
//! scripted closed-loop policy with a tiny real encoder. Tests, benchmarks (the loop's timing
//! with a 200 ms policy) and dry runs of `deploy` use it.
//!
//! The world is a reference motion: joint 0 of each arm sweeps monotonically over the episode
//! while the other joints oscillate, so every pose has one phase. The scripted policy
//! estimates its phase from the measured joints (nearest reference pose) and proposes the next
//! `H` reference targets; knobs make it go wrong on purpose (a bias on one arm, NaN, errors,
//! slowness), the way a learned policy goes wrong under shift.

use crate::inference::ACTION_DIM;
use engine::trajectory::{Source, Trajectory, TrajectoryMeta};
use policy_adapters::{Observation, Pixels, PolicyAdapter, PolicyError, Proposal};
use robot::camera::{CameraError, CameraSource, Frame};
use robot::clock::{Clock, ManualClock};
use robot::environment::{Environment, EnvironmentError, EpisodeSetup, WorldEvent};
use robot::operator::Outcome;
use robot::protocol::FirmwareVersion;
use robot::rig::{PiperRig, RigConfig};
use robot::sim_arm::SimBimanual;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Camera image width of the bench cameras.
pub const WIDTH: usize = 32;
/// Camera image height of the bench cameras.
pub const HEIGHT: usize = 24;
/// Cameras: overhead (both arms), left wrist, right wrist.
pub const CAMERAS: [&str; 3] = ["overhead", "left_wrist", "right_wrist"];
/// Embedding size of the scripted encoder: a 4 x 4 grid of block means per colour channel.
pub const DIM: usize = 48;

/// The followers' starting pose (`SimArmConfig::follower`), per arm.
pub const HOME: [f32; 7] = [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.035];

/// The reference motion at time `t` seconds (both arms, 14 values), `speed` scaling time.
pub fn reference(t: f64, speed: f64) -> [f32; ACTION_DIM] {
    let t = t * speed;
    let mut a = [0.0f32; ACTION_DIM];
    for side in 0..2 {
        let o = side * 7;
        let sign = if side == 0 { 1.0 } else { -1.0 };
        a[o..o + 7].copy_from_slice(&HOME);
        a[o] += (sign * 0.04 * t) as f32;
        a[o + 1] += (0.25 * (0.9 * t).sin()) as f32;
        a[o + 2] -= (0.2 * (0.7 * t + side as f64).sin() - 0.2 * (side as f64).sin()) as f32;
        a[o + 4] += (0.15 * (1.1 * t).sin()) as f32;
        a[o + 6] = (0.035 + 0.02 * (0.8 * t).sin()) as f32;
    }
    a
}

/// Renders camera `c` for the followers at `q` (14 positions) into `rgb` (`HEIGHT x WIDTH x 3`).
pub fn render(c: usize, q: &[f32], rgb: &mut Vec<u8>) {
    rgb.clear();
    let (a, b) = match c {
        0 => (q[1] + q[8], q[0] - q[7]),
        1 => (q[1] + 2.0 * q[2], q[0] + q[4]),
        _ => (q[8] + 2.0 * q[9], q[7] + q[11]),
    };
    let grip = if c == 2 { q[13] } else { q[6] };
    for y in 0..HEIGHT {
        for x in 0..WIDTH {
            for ch in 0..3 {
                let v = 128.0
                    + 55.0 * (0.35 * x as f32 + 3.0 * a + ch as f32).sin()
                    + 45.0 * (0.45 * y as f32 + 4.0 * b - ch as f32).cos()
                    + 300.0 * (grip - 0.035) * (ch as f32 - 1.0);
                rgb.push(v.clamp(0.0, 255.0) as u8);
            }
        }
    }
}

/// The scripted encoder: per camera, the mean of each colour channel over a 4 x 4 grid of
/// blocks, centred on 128 (`[C, 3, H, W]` planar u8 in, `[C, 48]` out).
pub fn encode(pixels: &[u8], cameras: usize, h: usize, w: usize, out: &mut [f32]) {
    for c in 0..cameras {
        for ch in 0..3 {
            let plane = &pixels[(c * 3 + ch) * h * w..][..h * w];
            for by in 0..4 {
                for bx in 0..4 {
                    let (y0, y1) = (by * h / 4, (by + 1) * h / 4);
                    let (x0, x1) = (bx * w / 4, (bx + 1) * w / 4);
                    let mut s = 0.0f64;
                    for y in y0..y1 {
                        for x in x0..x1 {
                            s += f64::from(plane[y * w + x]);
                        }
                    }
                    let n = ((y1 - y0) * (x1 - x0)).max(1) as f64;
                    out[c * DIM + ch * 16 + by * 4 + bx] = (s / n - 128.0) as f32;
                }
            }
        }
    }
}

/// The bench environment: four simulated arms on a manual clock and the rendered cameras.
pub struct BenchEnvironment {
    sim: SimBimanual,
    cameras: BenchCameras,
    /// The checker's verdict at an episode time, if wanted.
    pub outcome_at: Option<(Duration, Outcome)>,
    /// Ground-truth events to report at episode times.
    pub events: Vec<(Duration, String)>,
    /// Episode start (set at reset).
    t_reset: Duration,
}

/// The rendered cameras of [`BenchEnvironment`].
pub struct BenchCameras {
    names: Vec<String>,
    q: [f32; 14],
    now: Duration,
    seq: u64,
    /// Cameras that stop delivering (their frames stay old), for fault tests.
    pub frozen: Arc<Mutex<Vec<bool>>>,
}

impl CameraSource for BenchCameras {
    fn names(&self) -> &[String] {
        &self.names
    }

    fn capture(&mut self, now: Duration, out: &mut [Frame]) -> Result<(), CameraError> {
        let frozen = self
            .frozen
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        self.seq += 1;
        for (c, f) in out.iter_mut().enumerate() {
            if frozen.get(c).copied().unwrap_or(false) && !f.rgb.is_empty() {
                continue;
            }
            f.width = WIDTH;
            f.height = HEIGHT;
            f.time = now.min(self.now);
            f.seq = self.seq;
            render(c, &self.q, &mut f.rgb);
        }
        Ok(())
    }
}

impl BenchCameras {
    /// Cameras that render the home pose (for rigs whose joints they cannot see, such as
    /// arms on their own threads): the images are fixed, their timestamps and `seq` real.
    pub fn new() -> Self {
        let mut q = [0.0; 14];
        q[..7].copy_from_slice(&HOME);
        q[7..].copy_from_slice(&HOME);
        BenchCameras {
            names: CAMERAS.iter().map(|s| s.to_string()).collect(),
            q,
            now: Duration::MAX,
            seq: 0,
            frozen: Arc::new(Mutex::new(vec![false; 3])),
        }
    }
}

impl Default for BenchCameras {
    fn default() -> Self {
        Self::new()
    }
}

impl BenchEnvironment {
    /// The environment and a rig over its buses (firmware V1.8-6, default rig settings).
    pub fn new() -> (BenchEnvironment, PiperRig) {
        // The leaders start 0.05 rad off the followers on joint 0; the rig aligns the followers
        // with them while it comes up under operator authority.
        let mut sim = SimBimanual::new(FirmwareVersion::new(1, 8, 6));
        let (l, r) = sim.take_host_ports().expect("fresh ports");
        let clock: Arc<dyn Clock> = Arc::new(sim.clock.clone());
        let rig = PiperRig::new(RigConfig::default(), Box::new(l), Box::new(r), clock);
        let env = BenchEnvironment {
            sim,
            cameras: BenchCameras::new(),
            outcome_at: None,
            events: Vec::new(),
            t_reset: Duration::ZERO,
        };
        (env, rig)
    }

    /// The manual clock.
    pub fn manual_clock(&self) -> ManualClock {
        self.sim.clock.clone()
    }

    /// The simulated arms (`[side][follower, leader]`).
    pub fn sim(&mut self) -> &mut SimBimanual {
        &mut self.sim
    }

    /// Freeze camera `c` (its frames go stale).
    pub fn freeze_camera(&self, c: usize) {
        self.cameras
            .frozen
            .lock()
            .unwrap_or_else(|p| p.into_inner())[c] = true;
    }

    /// The followers' measured joints and grippers (14).
    pub fn follower_positions(&self) -> [f32; 14] {
        let mut q = [0.0; 14];
        for side in 0..2 {
            let s = self.sim.arms[side][0].state();
            for j in 0..6 {
                q[side * 7 + j] = s.q[j] as f32;
            }
            q[side * 7 + 6] = s.gripper as f32;
        }
        q
    }
}

impl Environment for BenchEnvironment {
    fn clock(&self) -> Arc<dyn Clock> {
        Arc::new(self.sim.clock.clone())
    }
    fn simulated(&self) -> bool {
        true
    }
    fn advance(&mut self, period: Duration) -> u64 {
        self.sim.step(period);
        self.cameras.q = self.follower_positions();
        self.cameras.now = self.sim.clock.now();
        0
    }
    fn cameras(&mut self) -> &mut dyn CameraSource {
        &mut self.cameras
    }
    fn reset(&mut self, episode: u64) -> Result<EpisodeSetup, EnvironmentError> {
        self.t_reset = self.sim.clock.now();
        Ok(EpisodeSetup {
            task: "bench".into(),
            seed: Some(episode),
            detail: serde_json::Value::Null,
        })
    }
    fn outcome(&mut self) -> Option<Outcome> {
        let t = self.sim.clock.now().saturating_sub(self.t_reset);
        self.outcome_at.filter(|(at, _)| t >= *at).map(|(_, o)| o)
    }
    fn take_events(&mut self, out: &mut Vec<WorldEvent>) {
        let t = self.sim.clock.now().saturating_sub(self.t_reset);
        let now = self.sim.clock.now();
        self.events.retain(|(at, kind)| {
            if t >= *at {
                out.push(WorldEvent {
                    time: now,
                    kind: kind.clone(),
                    detail: serde_json::Value::Null,
                });
                false
            } else {
                true
            }
        });
    }
}

/// Knobs that make the scripted policy go wrong; clones share them.
#[derive(Debug, Clone, Default)]
pub struct Knobs {
    inner: Arc<Mutex<KnobState>>,
}

/// The knobs' values.
#[derive(Debug, Clone, Default)]
pub struct KnobState {
    /// Added to every proposed action (a policy that drifts off its demonstrations).
    pub bias: [f32; ACTION_DIM],
    /// Propose NaN.
    pub nan: bool,
    /// Fail with an error.
    pub fail: bool,
    /// Wall time each proposal takes (a slow network).
    pub sleep: Duration,
    /// Proposals made so far.
    pub proposals: u64,
    /// Resets received so far.
    pub resets: u64,
}

impl Knobs {
    /// Change the knobs.
    pub fn set(&self, f: impl FnOnce(&mut KnobState)) {
        f(&mut self.inner.lock().unwrap_or_else(|p| p.into_inner()));
    }
    /// Read the knobs.
    pub fn get(&self) -> KnobState {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// The scripted closed-loop policy (see the module docs).
pub struct ScriptedPolicy {
    horizon: usize,
    table: Vec<[f32; ACTION_DIM]>,
    proposal: Proposal,
    knobs: Knobs,
}

impl ScriptedPolicy {
    /// A policy proposing `horizon` actions at 30 Hz along [`reference`] (speed 1), for
    /// episodes of up to `seconds`.
    pub fn new(horizon: usize, seconds: f64, knobs: Knobs) -> Self {
        let steps = (seconds * 30.0) as usize + horizon + 1;
        ScriptedPolicy {
            horizon,
            table: (0..steps)
                .map(|k| reference(k as f64 / 30.0, 1.0))
                .collect(),
            proposal: Proposal::zeros(CAMERAS.len(), DIM, horizon, ACTION_DIM),
            knobs,
        }
    }

    /// The reference step nearest to the measured joints `q` (14).
    pub fn phase(&self, q: &[f32]) -> usize {
        let d = |a: &[f32; ACTION_DIM]| -> f32 {
            (0..ACTION_DIM)
                .filter(|i| i % 7 != 6)
                .map(|i| (a[i] - q[i]).powi(2))
                .sum()
        };
        let last = self.table.len() - self.horizon - 1;
        (0..=last)
            .min_by(|&a, &b| d(&self.table[a]).total_cmp(&d(&self.table[b])))
            .unwrap_or(0)
    }
}

impl PolicyAdapter for ScriptedPolicy {
    fn propose(&mut self, obs: &Observation<'_>) -> policy_adapters::Result<&Proposal> {
        let k = {
            let mut k = self.knobs.inner.lock().unwrap_or_else(|p| p.into_inner());
            k.proposals += 1;
            k.clone()
        };
        if !k.sleep.is_zero() {
            std::thread::sleep(k.sleep);
        }
        if k.fail {
            return Err(PolicyError::Observation {
                reason: "scripted failure".into(),
            });
        }
        let Pixels::U8(px) = obs.pixels else {
            return Err(PolicyError::Observation {
                reason: "the scripted policy takes u8 pixels".into(),
            });
        };
        encode(
            px,
            obs.cameras,
            obs.height,
            obs.width,
            self.proposal.embeddings_mut(),
        );
        let p = self.phase(&obs.state[..14]);
        let h = self.horizon;
        let table = &self.table;
        for (i, a) in self
            .proposal
            .actions_mut()
            .chunks_exact_mut(ACTION_DIM)
            .enumerate()
        {
            let r = table[(p + 1 + i).min(table.len() - 1)];
            for d in 0..ACTION_DIM {
                a[d] = if k.nan { f32::NAN } else { r[d] + k.bias[d] };
            }
        }
        debug_assert_eq!(self.proposal.horizon(), h);
        Ok(&self.proposal)
    }

    fn reset(&mut self) {
        self.knobs.set(|k| k.resets += 1);
    }

    fn reseed(&mut self, _seed: Option<u64>) {}
}

/// A demonstration along the reference motion at `speed`, as the memory stores it: `steps`
/// steps at 30 Hz, embeddings from the rendered cameras at the reference pose, the reference
/// actions, and (for calibration) the scripted policy's proposals of `horizon` actions.
pub fn demonstration(name: &str, steps: usize, speed: f64, horizon: usize) -> Trajectory {
    let mut emb = Vec::with_capacity(steps * 3 * DIM);
    let mut actions = Vec::with_capacity(steps * ACTION_DIM);
    let mut proposals = Vec::with_capacity(steps * horizon * ACTION_DIM);
    let mut rgb = Vec::new();
    let mut planar = vec![0u8; 3 * 3 * HEIGHT * WIDTH];
    let mut e = vec![0.0f32; 3 * DIM];
    for t in 0..steps {
        let q = reference(t as f64 / 30.0, speed);
        for c in 0..3 {
            render(c, &q, &mut rgb);
            for ch in 0..3 {
                for (i, px) in rgb.iter().skip(ch).step_by(3).enumerate() {
                    planar[(c * 3 + ch) * HEIGHT * WIDTH + i] = *px;
                }
            }
        }
        encode(&planar, 3, HEIGHT, WIDTH, &mut e);
        emb.extend_from_slice(&e);
        actions.extend_from_slice(&reference((t + 1) as f64 / 30.0, speed));
        for k in 0..horizon {
            proposals.extend_from_slice(&reference((t + 1 + k) as f64 / 30.0, speed));
        }
    }
    Trajectory::from_parts(
        name,
        TrajectoryMeta {
            task: Some("bench".into()),
            source: Some(Source::Demo),
            success: Some(true),
        },
        steps,
        3,
        DIM,
        ACTION_DIM,
        emb,
        Some(actions),
        Some((horizon, proposals)),
    )
    .expect("a well-formed demonstration")
}

/// The bench monitor's configuration: the engine's defaults but for a small memory (`H_r` =
/// 10, K = 4, J = 3, B = 40, M = 2, W = 3), with `extra` TOML appended (e.g. a `[runtime]`
/// table).
pub fn config(extra: &str) -> crate::config::DeployConfig {
    let text = format!(
        "[monitor]\nviews = 3\nchunk_steps = 10\nk = 4\nj = 3\nb = 40\nm = 2\nw = 3\n{extra}"
    );
    crate::config::DeployConfig::parse(&text, "bench config").expect("a valid bench config")
}

/// A memory of three demonstrations of the reference motion (speeds 0.9, 1.0, 1.1; 330 steps
/// each) with `H_r` = 10.
pub fn memory() -> Arc<engine::memory::Memory> {
    use engine::memory::{BuildOptions, Dtype, Memory};
    let demos: Vec<_> = [0.9, 1.0, 1.1]
        .iter()
        .enumerate()
        .map(|(i, &s)| demonstration(&format!("demo{i}"), 330, s, 20))
        .collect();
    let opts = BuildOptions {
        chunk_steps: 10,
        dtype: Dtype::F32,
        shard_entries: None,
        compact: false,
    };
    Arc::new(Memory::build(&demos, opts).expect("a well-formed bench memory"))
}

/// The scripted policy (`horizon` actions, episodes up to `seconds`) under the AutoIntervene
/// monitor over `memory` with `thresholds`, on its worker thread, ready for the loop.
pub fn deployed(
    cfg: &crate::config::DeployConfig,
    memory: Arc<engine::memory::Memory>,
    thresholds: engine::monitor::Thresholds,
    knobs: Knobs,
    horizon: usize,
) -> crate::episode::Deployed {
    deployed_with(cfg, memory, thresholds, knobs, horizon, |m| Box::new(m))
}

/// [`deployed`], with the monitor handed to `wrap` first (a test's probe around it).
pub fn deployed_with(
    cfg: &crate::config::DeployConfig,
    memory: Arc<engine::memory::Memory>,
    thresholds: engine::monitor::Thresholds,
    knobs: Knobs,
    horizon: usize,
    wrap: impl FnOnce(engine::monitor::Monitor) -> Box<dyn engine::monitor::HandoffMonitor>,
) -> crate::episode::Deployed {
    use engine::monitor::{Mode, Monitor};
    use engine::retrieval::{CpuBackend, CpuOptions};
    let backend = CpuBackend::new(memory.clone(), CpuOptions::default()).expect("cpu backend");
    let monitor = Monitor::new(
        Box::new(backend),
        &cfg.engine.monitor,
        Some(thresholds),
        Mode::Policy,
    )
    .expect("a monitor over the bench memory");
    let policy = ScriptedPolicy::new(horizon, cfg.runtime.time_limit_s + 5.0, knobs);
    let id = |path: &str| crate::record::Identity {
        path: path.into(),
        hash: "-".into(),
    };
    crate::episode::Deployed::new(
        Box::new(policy),
        wrap(monitor),
        &memory,
        Some(thresholds),
        id("scripted"),
        id("bench"),
    )
}
