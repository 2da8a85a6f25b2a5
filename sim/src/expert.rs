//! The scripted expert: a human-like operator on the leader arms.
//!
//! It is reactive: whenever its current skill (a short list of Cartesian moves of both
//! grasp points) is finished, it looks at the simulator state (who holds what, where the
//! objects and the container are now, which subtasks are done) and plans the next skill
//! from there, so it completes the task from any recoverable state: after a box shift it
//! places into the box where it is now, after a missed grasp it grasps again at the object's
//! real height, after a knock-out it picks the object up from the table. Each move is a
//! minimum-jerk interpolation of the grasp point (position, finger yaw, tilt) solved by
//! inverse kinematics on the PiPER model every 5 ms cycle; the joints go to the leader arms
//! through the operator's hand, and the rig makes the followers track the leaders.
//! Human-like variation (seeded per episode): an episode speed factor, per-move duration
//! noise, pauses, approach heights and grasp offsets.
//!
//! Modes ([`ExpertMode`]):
//! * `Demo`: in control all episode; ends it with `End { Success }` when the checker reports
//!   success and the arms are home (`End { Failure }` when the checker says unrecoverable).
//! * `Operator`: acts whenever it has authority (the monitor cuts in), never switches itself.
//! * `Human`: the paper's "Human" baseline: watches the policy, takes over a reaction delay
//!   after a failure becomes visible, and hands back a delay after the state is recovered
//!   and its current skill is finished (humans hand back late, as the paper notes).
//!
//! Under policy authority the expert lets go of the leaders (the rig keeps them aligned
//! with the followers).

use crate::env::{Shared, SimEnv, HOME_TCP, HOME_YAW};
use crate::kin::{self, Pose};
use crate::mjcf;
use crate::task::{TaskKind, TaskState};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robot::operator::{OperatorCommand, OperatorInput, OperatorView, Outcome};
use robot::rig::Authority;
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::collections::VecDeque;
use std::f64::consts::PI;
use std::rc::Rc;
use std::time::Duration;

/// Delays of the "Human" observer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HumanDelays {
    /// From a failure becoming visible to the take-over (default 0.8 s: a visual reaction
    /// plus reaching for the leaders).
    #[serde(with = "robot::secs")]
    pub reaction: Duration,
    /// From the state being recovered (and the current skill finished) to the hand-back
    /// (default 1.5 s: humans make sure before they let go).
    #[serde(with = "robot::secs")]
    pub handback: Duration,
}

impl Default for HumanDelays {
    fn default() -> Self {
        HumanDelays {
            reaction: Duration::from_millis(800),
            handback: Duration::from_millis(1500),
        }
    }
}

/// How the expert behaves (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExpertMode {
    /// Demonstrations: in control all episode.
    Demo,
    /// The operator of an intervention loop: acts whenever it has authority.
    Operator,
    /// The "Human" baseline observer.
    Human(HumanDelays),
}

/// A grasp-point target: position (world), finger yaw, tilt, gripper width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Position, m.
    pub p: [f64; 3],
    /// Finger closing direction, rad from +x.
    pub yaw: f64,
    /// Tilt away from vertical, rad.
    pub tilt: f64,
    /// Gripper width, m.
    pub grip: f64,
}

/// One move of both arms.
#[derive(Debug, Clone, Copy)]
struct Move {
    to: [Option<Waypoint>; 2],
    duration: f64,
    pause: f64,
    /// This arm must hold the lid throughout (a lid arc); if it lets go, the skill is dropped
    /// and the expert re-plans from the state.
    hold_lid: Option<usize>,
}

/// The scripted expert (see the module docs).
pub struct Expert {
    shared: Rc<RefCell<Shared>>,
    mode: ExpertMode,
    rng: ChaCha8Rng,
    episode_start: Option<Duration>,
    speed: f64,
    active: bool,
    cur: [Waypoint; 2],
    q: [[f64; 6]; 2],
    skill: VecDeque<Move>,
    from: [Waypoint; 2],
    move_start: Duration,
    move_end: Duration,
    current_duration: f64,
    ended: bool,
    hold_lid: Option<usize>,
    took_over: bool,
    last_failure: Option<Duration>,
}

const OPEN: f64 = 0.062;
const CLOSED: f64 = 0.0;
/// Where the right arm puts the potato down for the left (the table's middle).
const HANDOVER: [f64; 2] = [0.36, 0.0];

fn wrap_pi2(a: f64) -> f64 {
    // The gripper is symmetric: yaw modulo π, in (-π/2, π/2].
    let mut a = a % PI;
    if a > PI / 2.0 {
        a -= PI;
    }
    if a <= -PI / 2.0 {
        a += PI;
    }
    a
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

impl SimEnv {
    /// The scripted expert over this rig (defined here so that the world, `env`, does not
    /// look up at its operator).
    pub fn expert(&self, mode: ExpertMode) -> Expert {
        Expert::new(self.shared(), mode)
    }
}

impl Expert {
    /// An expert over the shared world.
    pub fn new(shared: Rc<RefCell<Shared>>, mode: ExpertMode) -> Expert {
        let w = Waypoint {
            p: [0.0; 3],
            yaw: 0.0,
            tilt: 0.0,
            grip: OPEN,
        };
        Expert {
            shared,
            mode,
            rng: ChaCha8Rng::seed_from_u64(0),
            episode_start: None,
            speed: 1.0,
            active: false,
            cur: [w; 2],
            q: [[0.0; 6]; 2],
            skill: VecDeque::new(),
            from: [w; 2],
            move_start: Duration::ZERO,
            move_end: Duration::ZERO,
            current_duration: 0.0,
            ended: false,
            hold_lid: None,
            took_over: false,
            last_failure: None,
        }
    }

    /// The mode.
    pub fn mode(&self) -> ExpertMode {
        self.mode
    }

    fn release(&mut self, sh: &Shared) {
        if self.active {
            for h in &sh.hands {
                h.release();
            }
        }
        self.active = false;
        self.skill.clear();
    }

    /// Take the leaders where they are (the followers' grasp points, from the physics).
    fn grab(&mut self, sh: &Shared, now: Duration) {
        for side in 0..2 {
            let t = sh.world.tcp(side);
            let y = t.axis(1);
            let z = t.axis(2);
            let (_, w) = sh.world.arm_q(side);
            self.cur[side] = Waypoint {
                p: t.p,
                yaw: wrap_pi2(y[1].atan2(y[0])),
                tilt: (-z[2]).clamp(-1.0, 1.0).acos(),
                grip: w,
            };
            self.q[side] = sh.leaders[side].state().q;
        }
        self.from = self.cur;
        self.skill.clear();
        self.move_start = now;
        self.move_end = now;
        self.active = true;
    }

    fn jit(&mut self, a: f64) -> f64 {
        self.rng.random_range(-a..=a)
    }

    fn pause(&mut self) -> f64 {
        self.rng.random_range(0.08..0.3)
    }

    /// A move of both arms taking the longer arm's time at `v` m/s.
    fn mv(&mut self, to: [Option<Waypoint>; 2], v: f64) -> Move {
        let mut d = 0.0f64;
        for side in 0..2 {
            if let Some(w) = to[side] {
                let last = self.planned_end(side);
                d = d.max(dist(last.p, w.p) + 0.05 * (w.yaw - last.yaw).abs());
            }
        }
        let noise = self.rng.random_range(0.9..1.1);
        let duration = (d / (v * self.speed) * noise).max(0.35);
        let pause = self.pause();
        let m = Move {
            to,
            duration,
            pause,
            hold_lid: None,
        };
        self.push(m);
        m
    }

    fn push(&mut self, m: Move) {
        self.skill.push_back(m);
    }

    /// Where arm `side` will be after the planned moves.
    fn planned_end(&self, side: usize) -> Waypoint {
        self.skill
            .iter()
            .rev()
            .find_map(|m| m.to[side])
            .unwrap_or(self.cur[side])
    }

    /// A gripper-only move (close or open) of `side`.
    fn grip(&mut self, side: usize, width: f64) {
        if std::env::var_os("SIM_EXPERT_DEBUG").is_some() {
            eprintln!(
                "   grip side {side} -> {width} planned {:?}",
                self.planned_end(side)
            );
        }
        let mut w = self.planned_end(side);
        w.grip = width;
        let mut to = [None, None];
        to[side] = Some(w);
        let pause = self.rng.random_range(0.25..0.4);
        self.push(Move {
            to,
            duration: 0.35,
            pause,
            hold_lid: None,
        });
    }

    /// A waypoint with finger yaw `yaw` (modulo π: the fingers are symmetric) at the
    /// smallest reachable tilt; while the arm holds something (closed before and after) it
    /// keeps the tilt it grasped with where it can, so that the object does not turn in the
    /// grip.
    fn at(&self, side: usize, p: [f64; 3], yaw: f64, grip: f64) -> Waypoint {
        let last = self.planned_end(side);
        let y0 = wrap_pi2(yaw);
        // Both finger yaws that grasp alike, the one nearer the current wrist first.
        let y1 = if y0 > 0.0 { y0 - PI } else { y0 + PI };
        let (ya, yb) = if (y0 - last.yaw).abs() <= (y1 - last.yaw).abs() {
            (y0, y1)
        } else {
            (y1, y0)
        };
        if grip < 0.01 && last.grip < 0.01 && reachable(side, p, last.yaw, last.tilt) {
            // Holding: keep the grasp's orientation where possible.
            return Waypoint {
                p,
                yaw: last.yaw,
                tilt: last.tilt,
                grip,
            };
        }
        for t in TILTS {
            for y in [ya, yb] {
                if reachable(side, p, y, t) {
                    return Waypoint {
                        p,
                        yaw: y,
                        tilt: t,
                        grip,
                    };
                }
            }
        }
        Waypoint {
            p,
            yaw: ya,
            tilt: 0.6,
            grip,
        }
    }

    fn home_wp(&self, side: usize) -> Waypoint {
        self.at(side, HOME_TCP[side], HOME_YAW, OPEN)
    }

    fn at_home(&self, side: usize) -> bool {
        dist(self.cur[side].p, HOME_TCP[side]) < 0.01
    }

    /// Pick the object `i` with arm `side`: above, down, close, lift.
    fn plan_pick(&mut self, sh: &Shared, task: &TaskState, i: usize, side: usize) {
        let it = &task.items[i];
        let o = sh.world.body_pose(it.ids.body);
        let (top, narrow, long_dir, long_half) = footprint(&o, it.half);
        let obj_yaw = narrow[1].atan2(narrow[0]);
        // Grasp across the object's narrow side, at the half nearer the picking arm when it
        // is long, at its real height.
        let long = long_half > 0.04;
        let toward = if side == 1 { -1.0 } else { 1.0 };
        let sgn = if long_dir[1] * toward >= 0.0 {
            1.0
        } else {
            -1.0
        };
        let off = if long {
            0.028 + self.jit(0.004)
        } else {
            self.jit(0.003)
        };
        let gz = (top - 0.022 + self.jit(0.003)).max(0.022);
        let g = [
            o.p[0] + sgn * long_dir[0] * off,
            o.p[1] + sgn * long_dir[1] * off,
            gz,
        ];
        let yaw = obj_yaw + self.jit(0.06);
        let above = self.rng.random_range(0.06..0.1);
        let mut a = [None, None];
        a[side] = Some(self.at(side, [g[0], g[1], top + above], yaw, OPEN));
        self.mv(a, 0.22);
        let mut b = [None, None];
        b[side] = Some(self.at(side, g, yaw, OPEN));
        self.mv(b, 0.1);
        self.grip(side, CLOSED);
        let mut c = [None, None];
        c[side] = Some(self.at(side, [g[0], g[1], gz + 0.12], yaw, CLOSED));
        self.mv(c, 0.12);
    }

    /// Put the object held by `side` so that its centre is at `target` (xy) resting at
    /// `floor` (z of the surface), then open and retreat.
    fn plan_place(
        &mut self,
        sh: &Shared,
        task: &TaskState,
        i: usize,
        side: usize,
        target: [f64; 2],
        floor: f64,
        clear: f64,
        yaw: Option<f64>,
    ) {
        let it = &task.items[i];
        let o = sh.world.body_pose(it.ids.body).p;
        let t = sh.world.tcp(side).p;
        // The object's centre and bottom relative to the grasp point.
        let rel = [o[0] - t[0], o[1] - t[1], o[2] - t[2]];
        let bottom = rel[2] - it.half[2];
        let yaw = yaw.unwrap_or(self.cur[side].yaw);
        let x = target[0] - rel[0] + self.jit(0.004);
        let y = target[1] - rel[1] + self.jit(0.004);
        let high = clear - bottom + self.rng.random_range(0.03..0.05);
        let mut a = [None, None];
        a[side] = Some(self.at(side, [x, y, high], yaw, CLOSED));
        self.mv(a, 0.2);
        let low = floor + 0.012 - bottom;
        let mut b = [None, None];
        b[side] = Some(self.at(side, [x, y, low], yaw, CLOSED));
        self.mv(b, 0.08);
        self.grip(side, OPEN);
        let mut c = [None, None];
        c[side] = Some(self.at(side, [x, y, high], yaw, OPEN));
        self.mv(c, 0.15);
    }

    fn plan_home(&mut self, sides: &[usize]) {
        let mut to = [None, None];
        for &s in sides {
            if !self.at_home(s) || self.planned_end(s) != self.home_wp(s) {
                to[s] = Some(self.home_wp(s));
            }
        }
        if to.iter().any(|t| t.is_some()) {
            self.mv(to, 0.22);
        }
    }

    /// Plan the next skill from the state (see the module docs).
    fn plan(&mut self, sh: &Shared) {
        let Some(task) = sh.task.as_ref() else {
            return;
        };
        if task.outcome.is_some() {
            self.plan_home(&[0, 1]);
            return;
        }
        if std::env::var_os("SIM_EXPERT_DEBUG").is_some() {
            let it = &task.items[0];
            eprintln!(
                "plan t={:.2} held=[{} {}] obj={:?} objz={:?} objy={:?} tcp={:?} {:?} done={:?}",
                robot::clock::Clock::now(&sh.clock).as_secs_f64(),
                sh.world.holds(0, &it.ids),
                sh.world.holds(1, &it.ids),
                sh.world.body_pose(it.ids.body).p,
                sh.world.body_pose(it.ids.body).axis(2),
                sh.world.body_pose(it.ids.body).axis(1),
                sh.world.tcp(0).p,
                sh.world.tcp(1).p,
                task.done
            );
        }
        if std::env::var_os("SIM_EXPERT_DEBUG").is_some() {
            for c in sh.world.data.contact() {
                let (g1, g2) = (c.geom1 as usize, c.geom2 as usize);
                if sh.world.arms[0].geoms.contains(&g1) || sh.world.arms[0].geoms.contains(&g2) {
                    let b = sh.world.model.geom_bodyid();
                    eprintln!(
                        "   left contact geoms {g1}(body {}) {g2}(body {}) dist {:.4}",
                        b[g1], b[g2], c.dist
                    );
                }
            }
        }
        match task.kind {
            TaskKind::Transfer => self.plan_transfer(sh, task),
            TaskKind::PlantSorting => self.plan_sorting(sh, task),
            TaskKind::LiddedBox => self.plan_lidded(sh, task),
        }
    }

    fn plan_transfer(&mut self, sh: &Shared, task: &TaskState) {
        let it = &task.items[0];
        let o = sh.world.body_pose(it.ids.body);
        let held = [sh.world.holds(0, &it.ids), sh.world.holds(1, &it.ids)];
        let (bin, _) = task.place_target(&sh.world, 0);
        let (_, _, wall, t) = crate::task::BIN;
        match held {
            [_, true] => {
                // The right hands over through the middle of the table.
                self.plan_home(&[0]);
                let h = [HANDOVER[0] + self.jit(0.01), HANDOVER[1] + self.jit(0.01)];
                self.plan_place(sh, task, 0, 1, h, 0.0, 0.02, None);
                self.plan_home(&[1]);
            }
            [true, false] => {
                if task.done[1].is_none() && task.done[0].is_none() {
                    // The left picked it before the right did: back to the right's side.
                    self.plan_place(sh, task, 0, 0, [0.34, -0.12], 0.0, 0.02, None);
                } else {
                    self.plan_home(&[1]);
                    self.plan_place(sh, task, 0, 0, [bin[0], bin[1]], t, wall + t, None);
                }
                self.plan_home(&[0, 1]);
            }
            [false, false] => {
                if task.in_place(&sh.world, 0) {
                    self.plan_home(&[0, 1]);
                    return;
                }
                for s in 0..2 {
                    if self.cur[s].grip < 0.05 {
                        self.grip(s, OPEN);
                    }
                }
                // Before the pick the right takes it (the left only where the right cannot
                // reach); after it the left does, unless it lies on the right's side.
                let side = if task.done[0].is_none() {
                    if o.p[1] < 0.06 {
                        1
                    } else {
                        0
                    }
                } else if o.p[1] > -0.07 {
                    0
                } else {
                    1
                };
                let other = 1 - side;
                if !self.at_home(other) {
                    self.plan_home(&[other]);
                }
                self.plan_pick(sh, task, 0, side);
            }
        }
    }

    fn plan_sorting(&mut self, sh: &Shared, task: &TaskState) {
        let Some(i) = task.current_item() else {
            self.plan_home(&[0, 1]);
            return;
        };
        let it = &task.items[i];
        let o = sh.world.body_pose(it.ids.body).p;
        let holder = (0..2).find(|&s| sh.world.holds(s, &it.ids));
        let (slot, tray_yaw) = task.place_target(&sh.world, i);
        let (_, wall, t) = crate::task::TRAY;
        match holder {
            Some(side) => {
                let other = 1 - side;
                self.plan_home(&[other]);
                self.plan_place(
                    sh,
                    task,
                    i,
                    side,
                    [slot[0], slot[1]],
                    t,
                    wall + t,
                    Some(tray_yaw + PI / 2.0),
                );
                self.plan_home(&[side]);
            }
            None => {
                if task.in_place(&sh.world, i) {
                    // The checker marks it on the next update.
                    return;
                }
                for s in 0..2 {
                    if self.cur[s].grip < 0.05 {
                        self.grip(s, OPEN);
                    }
                }
                let side = if o[1] < -0.02 { 1 } else { 0 };
                let other = 1 - side;
                if !self.at_home(other) {
                    self.plan_home(&[other]);
                }
                self.plan_pick(sh, task, i, side);
            }
        }
    }

    /// Turn the lid with arm `side` from its angle `from` to `to`: above the handle, down,
    /// close on it, along the handle's arc about the hinge in steps, open, up, home.
    fn plan_lid(&mut self, sh: &Shared, task: &TaskState, side: usize, from: f64, to: f64) {
        let Some(lid) = task.lid.as_ref() else {
            return;
        };
        let boxp = sh.world.body_pose(task.container.body);
        let yaw = boxp.r[1][0].atan2(boxp.r[0][0]) + PI / 2.0;
        let local = crate::task::lid_grasp_local();
        let p0 = sh.world.body_pose(lid.ids.body).apply(local);
        let above = self.rng.random_range(0.06..0.08);
        // An open lid stands between the arm and its handle: over its top edge first.
        let (hx, _, _, t) = crate::task::LBOX;
        let edge = [-(2.0 * (hx + t)), 0.0, 2.0 * crate::task::LID_HT];
        let over = |a: f64| {
            let e = boxp.apply(crate::task::lid_point(edge, a));
            [e[0], e[1], e[2] + 0.05]
        };
        if from > 0.8 {
            let mut v = [None, None];
            v[side] = Some(self.at(side, over(from), yaw, OPEN));
            self.mv(v, 0.22);
        }
        let mut a = [None, None];
        a[side] = Some(self.at(side, [p0[0], p0[1], p0[2] + above], yaw, OPEN));
        self.mv(a, 0.22);
        let mut b = [None, None];
        b[side] = Some(self.at(side, p0, yaw, OPEN));
        self.mv(b, 0.08);
        self.grip(side, CLOSED);
        let n = ((to - from).abs() / 0.15).ceil().max(1.0) as usize;
        let mut last = p0;
        for k in 1..=n {
            let angle = from + (to - from) * k as f64 / n as f64;
            last = boxp.apply(crate::task::lid_point(local, angle));
            let mut c = [None, None];
            c[side] = Some(self.at(side, last, yaw, CLOSED));
            self.mv(c, 0.07);
            if let Some(m) = self.skill.back_mut() {
                m.hold_lid = Some(side);
            }
        }
        self.grip(side, OPEN);
        let mut d = [None, None];
        d[side] = Some(self.at(side, [last[0], last[1], last[2] + 0.06], yaw, OPEN));
        self.mv(d, 0.15);
        if to > 0.8 {
            let mut v = [None, None];
            v[side] = Some(self.at(side, over(to), yaw, OPEN));
            self.mv(v, 0.15);
        }
        self.plan_home(&[side]);
    }

    fn plan_lidded(&mut self, sh: &Shared, task: &TaskState) {
        use crate::task::{LBOX, LID_CLOSED, LID_OPEN, LID_RANGE};
        let angle = task.lid_angle(&sh.world).unwrap_or(0.0);
        let open_all = |ex: &mut Expert| {
            for s in 0..2 {
                if ex.cur[s].grip < 0.05 {
                    ex.grip(s, OPEN);
                }
            }
        };
        let item = task.current_item();
        // The lid's arm: the left, unless the box stands well on the right's side.
        let lid_side = if sh.world.body_pose(task.container.body).p[1] < -0.025 {
            1
        } else {
            0
        };
        if task.done[0].is_none() || (item.is_some() && angle < 1.2) {
            if angle > LID_OPEN {
                // Open; the checker marks it at its next update.
                self.plan_home(&[0, 1]);
                return;
            }
            let holder = item.and_then(|i| (0..2).find(|&s| sh.world.holds(s, &task.items[i].ids)));
            if holder.is_none() {
                open_all(self);
                self.plan_home(&[1 - lid_side]);
                self.plan_lid(sh, task, lid_side, angle, LID_RANGE.1 - 0.05);
                return;
            }
        }
        if let Some(i) = item {
            let it = &task.items[i];
            let o = sh.world.body_pose(it.ids.body).p;
            let holder = (0..2).find(|&s| sh.world.holds(s, &it.ids));
            let (slot, box_yaw) = task.place_target(&sh.world, i);
            let (_, _, wall, t) = LBOX;
            match holder {
                Some(side) => {
                    self.plan_home(&[1 - side]);
                    self.plan_place(
                        sh,
                        task,
                        i,
                        side,
                        [slot[0], slot[1]],
                        t,
                        wall + t,
                        Some(box_yaw + PI / 2.0),
                    );
                    self.plan_home(&[side]);
                }
                None => {
                    if task.in_place(&sh.world, i) {
                        return;
                    }
                    open_all(self);
                    let side = if o[1] < 0.0 { 1 } else { 0 };
                    if !self.at_home(1 - side) {
                        self.plan_home(&[1 - side]);
                    }
                    self.plan_pick(sh, task, i, side);
                }
            }
            return;
        }
        if angle > LID_CLOSED {
            open_all(self);
            self.plan_home(&[1 - lid_side]);
            self.plan_lid(sh, task, lid_side, angle, 0.0);
        } else {
            self.plan_home(&[0, 1]);
        }
    }

    /// Advance the current move to `now` and put the hands where it says.
    fn act(&mut self, sh: &Shared, now: Duration) {
        if now >= self.move_end {
            self.from = self.cur;
            self.hold_lid = None;
            if let Some(m) = self.skill.pop_front() {
                self.hold_lid = m.hold_lid;
                for side in 0..2 {
                    if let Some(w) = m.to[side] {
                        self.cur[side] = w;
                    }
                }
                self.move_start = now;
                self.current_duration = m.duration;
                self.move_end = now + Duration::from_secs_f64(m.duration + m.pause);
            } else {
                self.current_duration = 0.0;
            }
        }
        let t = now.saturating_sub(self.move_start).as_secs_f64();
        let a = if self.current_duration > 0.0 {
            (t / self.current_duration).min(1.0)
        } else {
            1.0
        };
        let s = a * a * a * (10.0 + a * (-15.0 + 6.0 * a));
        for side in 0..2 {
            let f = self.from[side];
            let c = self.cur[side];
            let p = [0, 1, 2].map(|i| f.p[i] + s * (c.p[i] - f.p[i]));
            let yaw = f.yaw + s * (c.yaw - f.yaw);
            let tilt = f.tilt + s * (c.tilt - f.tilt);
            let grip = f.grip + a * (c.grip - f.grip);
            let base = mjcf::base_pose(side);
            let rel = base.inverse().apply(p);
            let want = Pose {
                r: kin::tilted_down(yaw, tilt, [rel[0], rel[1]]),
                p: rel,
            };
            if std::env::var_os("SIM_EXPERT_DEBUG").is_some()
                && c.grip < 0.01
                && f.grip > 0.05
                && a < 0.02
            {
                let t = sh.world.tcp(side);
                eprintln!("   closing side {side}: tcp {:?} y {:?} z {:?}; want {:?} yaw {:.2} tilt {:.2}", t.p, t.axis(1), t.axis(2), c.p, c.yaw, c.tilt);
            }
            let mut sol = kin::ik(&want, &self.q[side], 30);
            if !sol.ok() {
                sol = kin::ik_robust(&want, &self.q[side]);
            }
            if sol.pos_err < 0.01 && sol.rot_err < 0.1 {
                self.q[side] = sol.q;
            } else if std::env::var_os("SIM_EXPERT_DEBUG").is_some() {
                eprintln!("ik miss side {side} p={p:?} yaw={yaw:.2} tilt={tilt:.2}: {sol:?}");
            }
            sh.hands[side].grab(self.q[side], grip.clamp(0.0, mjcf::GRIPPER_STROKE));
        }
    }
}

/// An object's top height, its narrow and long horizontal directions (unit, xy) and the long
/// half extent, from its pose and half extents (whichever way it lies).
fn footprint(o: &Pose, half: [f64; 3]) -> (f64, [f64; 2], [f64; 2], f64) {
    let top = o.p[2] + (0..3).map(|k| o.r[2][k].abs() * half[k]).sum::<f64>();
    let up = (0..3)
        .max_by(|&a, &b| o.r[2][a].abs().total_cmp(&o.r[2][b].abs()))
        .unwrap_or(2);
    let mut hor: Vec<usize> = (0..3).filter(|&k| k != up).collect();
    hor.sort_by(|&a, &b| half[a].total_cmp(&half[b]));
    let dir = |k: usize| {
        let v = [o.r[0][k], o.r[1][k]];
        let n = (v[0] * v[0] + v[1] * v[1]).sqrt().max(1e-9);
        [v[0] / n, v[1] / n]
    };
    (top, dir(hor[0]), dir(hor[1]), half[hor[1]])
}

/// Whether arm `side` reaches `p` with finger yaw `yaw` at `tilt`.
fn reachable(side: usize, p: [f64; 3], yaw: f64, tilt: f64) -> bool {
    let base = mjcf::base_pose(side);
    let rel = base.inverse().apply(p);
    let seed = [rel[1].atan2(rel[0]), 1.2, -1.0, 0.0, 0.8, 0.0];
    let want = Pose {
        r: kin::tilted_down(yaw, tilt, [rel[0], rel[1]]),
        p: rel,
    };
    kin::ik_robust(&want, &seed).ok()
}

/// Tilts the expert tries, smallest first.
const TILTS: [f64; 5] = [0.0, 0.15, 0.3, 0.45, 0.6];

impl OperatorInput for Expert {
    fn poll(&mut self, view: &OperatorView, out: &mut Vec<OperatorCommand>) {
        let shared = self.shared.clone();
        let sh = shared.borrow();
        let now = view.time;
        if self.episode_start != Some(sh.episode_start) {
            self.episode_start = Some(sh.episode_start);
            self.rng = ChaCha8Rng::seed_from_u64(sh.episode_seed ^ 0x005E_EDE4_BE47_u64);
            self.speed = self.rng.random_range(0.85..1.15);
            self.ended = false;
            self.took_over = false;
            self.last_failure = None;
            self.release(&sh);
        }
        if self.ended {
            return;
        }
        let outcome = sh.task.as_ref().and_then(|t| t.outcome);
        match self.mode {
            ExpertMode::Demo => {
                if view.authority == Authority::Policy {
                    self.release(&sh);
                    return;
                }
            }
            ExpertMode::Operator => {
                if view.authority == Authority::Policy {
                    self.release(&sh);
                    return;
                }
            }
            ExpertMode::Human(d) => {
                let failure = sh
                    .log
                    .iter()
                    .filter(|e| e.kind == "failure_visible")
                    .map(|e| e.time)
                    .next_back();
                if view.authority == Authority::Policy {
                    self.release(&sh);
                    if let Some(f) = failure {
                        if self.last_failure != Some(f) && now >= f + d.reaction {
                            self.last_failure = Some(f);
                            self.took_over = true;
                            out.push(OperatorCommand::TakeOver);
                        }
                    }
                    return;
                }
                let recovered = sh
                    .task
                    .as_ref()
                    .and_then(|t| t.perturbation.as_ref())
                    .and_then(|p| p.recovered);
                if self.took_over && self.active && self.skill.is_empty() && now >= self.move_end {
                    if let Some(r) = recovered {
                        if now >= r + d.handback && outcome.is_none() {
                            self.took_over = false;
                            out.push(OperatorCommand::HandBack);
                            self.release(&sh);
                            return;
                        }
                    }
                }
            }
        }
        if !self.active {
            self.grab(&sh, now);
        }
        if let (Some(side), Some(task)) = (self.hold_lid, sh.task.as_ref()) {
            if task.lid_holder(&sh.world) != Some(side) {
                // The handle slipped out (or the box moved away): re-plan from here.
                self.grab(&sh, now);
                self.hold_lid = None;
            }
        }
        if self.skill.is_empty() && now >= self.move_end {
            if self.mode == ExpertMode::Demo {
                if let Some(o) = outcome {
                    if self.at_home(0) && self.at_home(1) {
                        self.ended = true;
                        let outcome = if o == Outcome::Success {
                            Outcome::Success
                        } else {
                            Outcome::Failure
                        };
                        out.push(OperatorCommand::End { outcome });
                        return;
                    }
                }
            }
            self.plan(&sh);
        }
        self.act(&sh, now);
    }
}
