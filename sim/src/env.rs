//! The simulated world behind `robot::environment::Environment`, and the rig over it.
//!
//! [`build`] makes a [`SimEnv`] and a [`SimRig`]: a `robot::rig::PiperRig` over two in-process
//! buses, each with a physics-driven follower (its joints and gripper are MuJoCo bodies; its
//! firmware, `robot::sim_arm::SimArm` in physics mode, turns targets into motor torques and
//! answers with the physics' state) and a kinematic leader moved by an
//! `robot::sim_arm::OperatorHand`. Time is a manual clock that only [`SimEnv`]'s `advance`
//! moves: per 5 ms cycle the firmware takes the frames the rig sent, five 1 ms physics steps
//! run, the clock moves, and the firmware streams its feedback. Everything is single-threaded
//! and seeded, so an episode is bit-identical for a seed.
//!
//! `reset` brings the arms home through the rig itself (under operator authority, the reset
//! hand moves the leaders home and the followers track them through the safety filter), then
//! lays out the task for the episode's seed and lets it settle; the episode starts at the
//! clock time `reset` returns at.

use crate::camera::Cameras;
use crate::kin;
use crate::mjcf;
use crate::task::{PerturbationKind, TaskKind, TaskState};
use crate::world::World;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use robot::camera::{CameraError, CameraSource, Frame};
use robot::clock::{Clock, ManualClock};
use robot::environment::{EnvironmentError, EpisodeSetup, WorldEvent};
use robot::operator::Outcome;
use robot::protocol::FirmwareVersion;
use robot::rig::{Authority, PiperRig, QueueMode, Rig, RigConfig, RigError, RigState};
use robot::safety::Fault;
use robot::sim_arm::{MotorModel, OperatorHand, SimArm, SimArmConfig};
use robot::transport::bus::VirtualBus;
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;
use std::time::Duration;

/// Control period of the rig (200 Hz).
pub const CYCLE: Duration = Duration::from_millis(5);

/// Which perturbations episodes get.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "mode", content = "kind")]
pub enum PerturbationPlan {
    /// None (nominal starts).
    None,
    /// This one in every episode.
    Always(PerturbationKind),
    /// One of the task's perturbations drawn per episode from the seed, or none, with equal
    /// probability.
    Random,
}

impl PerturbationPlan {
    /// The plan's name, as the command line and the results name it: `none`, `random` or the
    /// perturbation's.
    pub fn name(&self) -> &'static str {
        match self {
            PerturbationPlan::None => "none",
            PerturbationPlan::Random => "random",
            PerturbationPlan::Always(p) => p.name(),
        }
    }
}

impl SimConfig {
    /// Whether the task has the plan's perturbation (`random` draws among the task's own).
    pub fn check(&self) -> Result<(), String> {
        match self.perturbation {
            PerturbationPlan::Always(p) if !self.task.perturbations().contains(&p) => Err(format!(
                "task {} has no perturbation {}",
                self.task.name(),
                p.name()
            )),
            _ => Ok(()),
        }
    }
}

impl std::str::FromStr for PerturbationPlan {
    type Err = String;

    /// `none`, `random` or a perturbation's name.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(PerturbationPlan::None),
            "random" => Ok(PerturbationPlan::Random),
            _ => PerturbationKind::from_name(s)
                .map(PerturbationPlan::Always)
                .ok_or_else(|| {
                    format!(
                        "unknown perturbation {s:?} (none, random, box_shift, lowered_object, \
                         knock_out)"
                    )
                }),
        }
    }
}

/// How the simulated rig is set up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// The task.
    pub task: TaskKind,
    /// Base seed; episode `e` uses a seed derived from it and `e`.
    pub seed: u64,
    /// Perturbations.
    pub perturbation: PerturbationPlan,
    /// Camera image width (default 320).
    pub width: usize,
    /// Camera image height (default 240).
    pub height: usize,
    /// Render cameras at all (off: `cameras()` delivers black frames; physics-only runs).
    pub render: bool,
    /// Main-controller firmware of the simulated arms.
    pub firmware: FirmwareVersion,
}

impl SimConfig {
    /// Defaults for `task`: seed 0, nominal, 320x240 cameras, firmware S-V1.8-6.
    pub fn new(task: TaskKind) -> SimConfig {
        SimConfig {
            task,
            seed: 0,
            perturbation: PerturbationPlan::None,
            width: 320,
            height: 240,
            render: true,
            firmware: FirmwareVersion::new(1, 8, 6),
        }
    }
}

/// Why the simulator failed.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The physics model.
    #[error(transparent)]
    World(#[from] crate::world::WorldError),
    /// The cameras.
    #[error(transparent)]
    Camera(#[from] CameraError),
    /// The rig did not come up or could not be homed.
    #[error("simulated rig: {0}")]
    Rig(String),
}

/// The home pose's grasp points (world), for left and right.
pub const HOME_TCP: [[f64; 3]; 2] = [[0.27, 0.17, 0.14], [0.27, -0.17, 0.14]];

/// Finger yaw at home: fingers closing along world x.
pub const HOME_YAW: f64 = 0.0;

/// Home joints of arm `side` (IK of [`HOME_TCP`]).
pub fn home_joints(side: usize) -> [f64; 6] {
    let base = mjcf::base_pose(side);
    let rel = base.inverse().apply(HOME_TCP[side]);
    let seed = [rel[1].atan2(rel[0]), 1.2, -1.0, 0.0, 0.8, 0.0];
    let mut best = None;
    for tilt in [0.0, 0.2, 0.4, 0.6] {
        let want = kin::Pose {
            r: kin::tilted_down(HOME_YAW, tilt, [rel[0], rel[1]]),
            p: rel,
        };
        let s = kin::ik_robust(&want, &seed);
        if s.ok() {
            return s.q;
        }
        best.get_or_insert(s.q);
    }
    best.unwrap_or(seed)
}

/// Everything the environment, the rig handle and the expert share.
pub struct Shared {
    /// The physics.
    pub world: World,
    /// `[side]` physics-driven followers.
    pub followers: [SimArm; 2],
    /// `[side]` kinematic leaders.
    pub leaders: [SimArm; 2],
    /// The leaders' hands (the operator's, or the reset's).
    pub hands: [OperatorHand; 2],
    /// The rig clock.
    pub clock: ManualClock,
    /// The task.
    pub task: Option<TaskState>,
    /// Events not yet taken.
    pub pending: Vec<WorldEvent>,
    /// Every event of the episode (the observer reads these).
    pub log: Vec<WorldEvent>,
    /// When the episode started (rig time).
    pub episode_start: Duration,
    /// The episode's seed.
    pub episode_seed: u64,
    /// The configuration.
    pub cfg: SimConfig,
}

impl Shared {
    /// One rig cycle of `period`: firmware ingests commands, physics steps, the clock moves,
    /// firmware streams feedback, the task checks the state.
    pub fn advance(&mut self, period: Duration) {
        let now = self.clock.now();
        for a in self.followers.iter_mut().chain(self.leaders.iter_mut()) {
            a.step(now);
        }
        let dt = self.world.timestep();
        let n = ((period.as_secs_f64() / dt).round() as u64).max(1);
        for _ in 0..n {
            let [f0, f1] = &mut self.followers;
            self.world.step(&mut [f0, f1], |_| {});
        }
        self.clock.advance(period);
        let now = self.clock.now();
        for a in self.followers.iter_mut().chain(self.leaders.iter_mut()) {
            a.step(now);
        }
        if let Some(t) = &mut self.task {
            let before = self.pending.len();
            if t.update(&mut self.world, now, &mut self.pending) {
                self.world.data.forward();
            }
            self.log.extend_from_slice(&self.pending[before..]);
        }
    }
}

/// The simulated world (see the module docs).
pub struct SimEnv {
    shared: Rc<RefCell<Shared>>,
    rig: Rc<RefCell<PiperRig>>,
    cameras: SimCameras,
}

/// The cameras as a `CameraSource` over the shared world.
pub struct SimCameras {
    shared: Rc<RefCell<Shared>>,
    cams: Option<Cameras>,
    names: Vec<String>,
    size: (usize, usize),
}

impl CameraSource for SimCameras {
    fn names(&self) -> &[String] {
        &self.names
    }
    fn capture(&mut self, now: Duration, out: &mut [Frame]) -> Result<(), CameraError> {
        let mut sh = self.shared.borrow_mut();
        let t = sh.clock.now().min(now);
        match &mut self.cams {
            Some(c) => c.render(&mut sh.world, t, out),
            None => {
                for f in out.iter_mut() {
                    if f.width != self.size.0 || f.height != self.size.1 {
                        *f = Frame::black(self.size.0, self.size.1);
                    }
                    f.time = t;
                    f.seq += 1;
                }
                Ok(())
            }
        }
    }
}

impl SimCameras {
    /// Render one camera (index into [`crate::camera::CAMERA_NAMES`]) now.
    pub fn render_one(&mut self, k: usize) -> Result<Frame, CameraError> {
        let mut sh = self.shared.borrow_mut();
        let t = sh.clock.now();
        let mut f = Frame::default();
        match &mut self.cams {
            Some(c) => c.render_one(&mut sh.world, k, t, &mut f)?,
            None => f = Frame::black(self.size.0, self.size.1),
        }
        Ok(f)
    }
}

/// The rig the runtime drives: the `PiperRig` over the simulated buses, shared with the
/// environment (whose `reset` homes the arms through it).
pub struct SimRig {
    rig: Rc<RefCell<PiperRig>>,
    state: RigState,
}

impl Rig for SimRig {
    fn cycle(&mut self) -> &RigState {
        self.state = self.rig.borrow_mut().cycle().clone();
        &self.state
    }
    fn state(&self) -> &RigState {
        &self.state
    }
    fn authority(&self) -> Authority {
        self.rig.borrow().authority()
    }
    fn set_authority(&mut self, to: Authority) -> Result<(), RigError> {
        self.rig.borrow_mut().set_authority(to)
    }
    fn submit_policy(&mut self, actions: &[[f32; 14]], mode: QueueMode) -> Result<usize, RigError> {
        self.rig.borrow_mut().submit_policy(actions, mode)
    }
    fn flush_policy_queue(&mut self) {
        self.rig.borrow_mut().flush_policy_queue()
    }
    fn emergency_stop(&mut self) -> Result<(), RigError> {
        self.rig.borrow_mut().emergency_stop()
    }
    fn resume(&mut self) -> Result<(), RigError> {
        self.rig.borrow_mut().resume()
    }
    fn take_faults(&mut self) -> Vec<Fault> {
        self.rig.borrow_mut().take_faults()
    }
}

/// Build the simulated rig: the environment and a rig that is connected, enabled, at home and
/// under operator authority. Call `reset` before the first episode.
pub fn build(cfg: &SimConfig) -> Result<(SimEnv, SimRig), SimError> {
    let xml = mjcf::scene(&crate::task::objects_xml(cfg.task), "");
    let mut world = World::new(&xml)?;
    let clock = ManualClock::new();
    let homes = [home_joints(0), home_joints(1)];
    let mut followers = Vec::new();
    let mut leaders = Vec::new();
    let mut hosts = Vec::new();
    for (side, name) in ["left", "right"].into_iter().enumerate() {
        let bus = VirtualBus::new(Arc::new(clock.clone()));
        let mut f = SimArmConfig::follower(&format!("{name}/follower"), cfg.firmware);
        f.initial_joints = homes[side];
        f.physics = Some(MotorModel::default());
        f.gripper_stroke_m = mjcf::GRIPPER_STROKE;
        let mut l = SimArmConfig::rig_leader(&format!("{name}/leader"), cfg.firmware);
        l.initial_joints = homes[side];
        followers.push(SimArm::new(f, bus.port("follower")));
        leaders.push(SimArm::new(l, bus.port("leader")));
        hosts.push(bus.port("host"));
        world.set_arm_q(side, &homes[side], 0.0);
    }
    world.data.forward();
    let hands = [leaders[0].hand(), leaders[1].hand()];
    let right_host = hosts.pop().expect("two buses");
    let left_host = hosts.pop().expect("two buses");
    let rig = PiperRig::new(
        RigConfig::default(),
        Box::new(left_host),
        Box::new(right_host),
        Arc::new(clock.clone()),
    );
    let [f0, f1]: [SimArm; 2] = followers.try_into().ok().expect("two followers");
    let [l0, l1]: [SimArm; 2] = leaders.try_into().ok().expect("two leaders");
    let shared = Rc::new(RefCell::new(Shared {
        world,
        followers: [f0, f1],
        leaders: [l0, l1],
        hands,
        clock,
        task: None,
        pending: Vec::new(),
        log: Vec::new(),
        episode_start: Duration::ZERO,
        episode_seed: cfg.seed,
        cfg: cfg.clone(),
    }));
    let rig = Rc::new(RefCell::new(rig));
    let cams = if cfg.render {
        Some(Cameras::new(&shared.borrow().world, cfg.width, cfg.height)?)
    } else {
        None
    };
    let mut env = SimEnv {
        cameras: SimCameras {
            shared: shared.clone(),
            cams,
            names: crate::camera::CAMERA_NAMES
                .iter()
                .map(|s| s.to_string())
                .collect(),
            size: (cfg.width, cfg.height),
        },
        shared,
        rig: rig.clone(),
    };
    env.power_up()?;
    let state = rig.borrow().state().clone();
    Ok((env, SimRig { rig, state }))
}

impl SimEnv {
    /// Shared state (the expert and tests read the world through it).
    pub fn shared(&self) -> Rc<RefCell<Shared>> {
        self.shared.clone()
    }

    /// The simulator's cameras (also as `CameraSource` through `cameras()`).
    pub fn sim_cameras(&mut self) -> &mut SimCameras {
        &mut self.cameras
    }

    /// The perturbation of the episode laid out by the last `reset` (a `Random` plan's draw),
    /// if any.
    pub fn perturbation(&self) -> Option<PerturbationKind> {
        self.shared
            .borrow()
            .task
            .as_ref()
            .and_then(|t| t.perturbation.as_ref().map(|p| p.kind))
    }

    fn cycle(&mut self) -> RigState {
        self.shared.borrow_mut().advance(CYCLE);
        self.rig.borrow_mut().cycle().clone()
    }

    /// Power the arms on and connect the rig. The physics holds still until both followers
    /// report enabled (the arms rest on their stands until then).
    fn power_up(&mut self) -> Result<(), SimError> {
        for _ in 0..2000 {
            {
                let mut guard = self.shared.borrow_mut();
                let sh = &mut *guard;
                let now = sh.clock.now();
                let powered = sh.followers.iter().all(|f| f.state().enabled);
                if powered {
                    drop(guard);
                    let s = self.cycle();
                    if s.ready {
                        return Ok(());
                    }
                    continue;
                }
                for a in sh.followers.iter_mut().chain(sh.leaders.iter_mut()) {
                    a.step(now);
                }
                sh.clock.advance(CYCLE);
                let now = sh.clock.now();
                for a in sh.followers.iter_mut().chain(sh.leaders.iter_mut()) {
                    a.step(now);
                }
            }
            self.rig.borrow_mut().cycle();
        }
        Err(SimError::Rig("the rig did not become ready in 10 s".into()))
    }

    /// Bring both arms home through the rig (operator authority; the reset hand moves the
    /// leaders along a joint-space ramp and the followers track them), grippers open.
    fn home(&mut self) -> Result<(), SimError> {
        let _ = self.rig.borrow_mut().set_authority(Authority::Operator);
        let (start, hands) = {
            let sh = self.shared.borrow();
            let start = [0, 1].map(|s| {
                let st = sh.leaders[s].state();
                (st.q, st.gripper)
            });
            (start, sh.hands.clone())
        };
        let homes = [home_joints(0), home_joints(1)];
        let dist = (0..2)
            .flat_map(|s| (0..6).map(move |j| (s, j)))
            .map(|(s, j)| (homes[s][j] - start[s].0[j]).abs())
            .fold(0.0f64, f64::max);
        let dur = (dist / 0.8).max(0.3);
        let n = (dur / CYCLE.as_secs_f64()).ceil() as usize;
        let open = 0.06;
        // Every episode starts from the same state whatever the last one left: joints home,
        // both grippers (leader and follower) open. A gripper opens at 0.1 m/s, slower than a
        // short joint ramp (the first reset's arms are home already), so wait for it too.
        let mut homed = false;
        for k in 0..=n + 600 {
            let a = (k as f64 / n as f64).min(1.0);
            let s = a * a * (3.0 - 2.0 * a);
            for side in 0..2 {
                let mut q = [0.0; 6];
                for j in 0..6 {
                    q[j] = start[side].0[j] + s * (homes[side][j] - start[side].0[j]);
                }
                let g = start[side].1 + (open - start[side].1) * (k as f64 / 40.0).min(1.0);
                hands[side].grab(q, g);
            }
            let st = self.cycle();
            if k > n.max(40) {
                let sh = self.shared.borrow();
                let near = (0..2).all(|side| {
                    let (q, _) = sh.world.arm_q(side);
                    let open_now = [
                        sh.leaders[side].state().gripper,
                        st.positions[7 * side + 6] as f64,
                    ]
                    .iter()
                    .all(|g| (g - open).abs() < 0.001);
                    open_now
                        && q.iter()
                            .zip(&homes[side])
                            .all(|(a, b)| (a - b).abs() < 0.01)
                });
                if near && st.ready {
                    homed = true;
                    break;
                }
            }
        }
        for h in &hands {
            h.release();
        }
        if !homed {
            return Err(SimError::Rig(
                "the arms did not reach home with open grippers in time".into(),
            ));
        }
        Ok(())
    }
}

/// SplitMix64: the episode seed from the base seed and the episode index.
pub fn episode_seed(base: u64, episode: u64) -> u64 {
    let mut z = base
        ^ episode
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(0x6A09_E667_F3BC_C909);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl robot::environment::Environment for SimEnv {
    fn clock(&self) -> Arc<dyn Clock> {
        Arc::new(self.shared.borrow().clock.clone())
    }

    fn simulated(&self) -> bool {
        true
    }

    fn advance(&mut self, period: Duration) -> u64 {
        self.shared.borrow_mut().advance(period);
        0
    }

    fn cameras(&mut self) -> &mut dyn CameraSource {
        &mut self.cameras
    }

    fn reset(&mut self, episode: u64) -> Result<EpisodeSetup, EnvironmentError> {
        let err = |e: String| EnvironmentError::World(e);
        self.shared.borrow_mut().task = None;
        self.home().map_err(|e| err(e.to_string()))?;
        let cfg = self.shared.borrow().cfg.clone();
        let seed = episode_seed(cfg.seed, episode);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let perturbation = match cfg.perturbation {
            PerturbationPlan::None => None,
            PerturbationPlan::Always(k) => Some(k),
            PerturbationPlan::Random => {
                use rand::RngExt;
                let ks = cfg.task.perturbations();
                let i = rng.random_range(0..=ks.len());
                ks.get(i).copied()
            }
        };
        let (task, detail) = {
            let mut sh = self.shared.borrow_mut();
            let r = TaskState::reset(cfg.task, &mut sh.world, &mut rng, perturbation)
                .map_err(|e| err(e.to_string()))?;
            sh.episode_seed = seed;
            r
        };
        // Settle the objects (the arms hold home); the task starts checking afterwards.
        for _ in 0..60 {
            self.cycle();
        }
        let mut sh = self.shared.borrow_mut();
        sh.task = Some(task);
        sh.pending.clear();
        sh.log.clear();
        sh.episode_start = sh.clock.now();
        Ok(EpisodeSetup {
            task: cfg.task.name().to_string(),
            seed: Some(seed),
            detail: serde_json::json!({"episode": episode, "scene": detail}),
        })
    }

    fn outcome(&mut self) -> Option<Outcome> {
        self.shared.borrow().task.as_ref().and_then(|t| t.outcome)
    }

    fn take_events(&mut self, out: &mut Vec<WorldEvent>) {
        out.append(&mut self.shared.borrow_mut().pending);
    }
}
