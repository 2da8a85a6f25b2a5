//! The tasks: their objects (MJCF), the randomised start layout, the subtask checker on the
//! physics state, and the perturbations with their ground truth (applied, failure visible,
//! recovered).
//!
//! Everything here reads the simulator state only; nothing asks who is in control, so a
//! policy, the scripted expert and a replay are judged alike.

use crate::world::{BodyIds, World, WorldError};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use robot::environment::WorldEvent;
use robot::operator::Outcome;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::time::Duration;

/// The tasks of the simulated rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    /// Potato Transfer: the right arm picks the potato and hands it over to the left arm
    /// through the middle of the table; the left places it in the bin.
    Transfer,
    /// Plant Sorting: three plant pots (green, red, blue) into their matching tray slots.
    PlantSorting,
    /// Lidded Box Packing: the left arm opens the box's hinged lid by its handle, each arm puts
    /// one block in the box, the left closes the lid.
    LiddedBox,
}

impl TaskKind {
    /// Every task.
    pub const ALL: [TaskKind; 3] = [
        TaskKind::Transfer,
        TaskKind::PlantSorting,
        TaskKind::LiddedBox,
    ];

    /// The task's name (the memory's task label).
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Transfer => "potato_transfer",
            TaskKind::PlantSorting => "plant_sorting",
            TaskKind::LiddedBox => "lidded_box_packing",
        }
    }

    /// The task of a name.
    pub fn from_name(s: &str) -> Option<TaskKind> {
        Self::ALL.into_iter().find(|t| {
            t.name() == s
                || format!("{t:?}").eq_ignore_ascii_case(s)
                || (*t == TaskKind::LiddedBox && s == "lidded_box")
        })
    }

    /// Subtask names, in order.
    pub fn subtasks(self) -> &'static [&'static str] {
        match self {
            TaskKind::Transfer => &["pick", "handover", "place"],
            TaskKind::PlantSorting => &["green_in_slot", "red_in_slot", "blue_in_slot"],
            TaskKind::LiddedBox => &["open_lid", "place_first", "place_second", "close_lid"],
        }
    }

    /// A time limit for an episode of this task, s: room for the scripted expert's nominal
    /// run and a recovery (the expert's 30 demonstrations of seed 0 at 128x96 took 13.6-22.4 s
    /// on Transfer, median 15.8, and 39.3-50.3 s on Lidded Box Packing, median 42.5).
    pub fn time_limit_s(self) -> f64 {
        match self {
            TaskKind::Transfer => 60.0,
            TaskKind::PlantSorting => 90.0,
            TaskKind::LiddedBox => 90.0,
        }
    }

    /// The time limit of an unassisted evaluation, s: about twice the expert's median run
    /// (a policy that has not finished by then has stalled; a failure runs to the limit, so
    /// this is most of an evaluation's cost). Transfer: 30 s (unassisted successes took
    /// 11-17 s); the others keep the episode's limit, their expert runs taking 40 s and more.
    pub fn eval_time_limit_s(self) -> f64 {
        match self {
            TaskKind::Transfer => 30.0,
            TaskKind::PlantSorting | TaskKind::LiddedBox => self.time_limit_s(),
        }
    }

    /// The perturbations this task supports.
    pub fn perturbations(self) -> &'static [PerturbationKind] {
        match self {
            TaskKind::Transfer => &[
                PerturbationKind::BoxShift,
                PerturbationKind::LoweredObject,
                PerturbationKind::KnockOut,
            ],
            TaskKind::PlantSorting | TaskKind::LiddedBox => &[
                PerturbationKind::BoxShift,
                PerturbationKind::LoweredObject,
                PerturbationKind::KnockOut,
            ],
        }
    }
}

impl std::str::FromStr for TaskKind {
    type Err = String;

    /// [`TaskKind::from_name`], with an error that lists the names.
    fn from_str(s: &str) -> Result<Self, String> {
        TaskKind::from_name(s).ok_or_else(|| {
            let names: Vec<&str> = TaskKind::ALL.iter().map(|t| t.name()).collect();
            format!("unknown task {s:?} (one of {})", names.join(", "))
        })
    }
}

/// A perturbation of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PerturbationKind {
    /// The paper's 5 cm box translation, mid-task (the bin before the place; the tray before
    /// the second pot; the lidded box sideways while its lid is being opened, as in the
    /// paper's Q4 protocol).
    BoxShift,
    /// The object to grasp is lower than nominal but looks the same from above (same
    /// footprint and top): the nominal grasp closes above it.
    LoweredObject,
    /// The carried object is knocked out of the gripper onto the table.
    KnockOut,
}

impl PerturbationKind {
    /// The name used in configs and events.
    pub fn name(self) -> &'static str {
        match self {
            PerturbationKind::BoxShift => "box_shift",
            PerturbationKind::LoweredObject => "lowered_object",
            PerturbationKind::KnockOut => "knock_out",
        }
    }

    /// The perturbation of a name.
    pub fn from_name(s: &str) -> Option<PerturbationKind> {
        [
            PerturbationKind::BoxShift,
            PerturbationKind::LoweredObject,
            PerturbationKind::KnockOut,
        ]
        .into_iter()
        .find(|p| p.name() == s)
    }
}

impl std::str::FromStr for PerturbationKind {
    type Err = String;

    /// [`PerturbationKind::from_name`], with an error that lists the names.
    fn from_str(s: &str) -> Result<Self, String> {
        PerturbationKind::from_name(s).ok_or_else(|| {
            format!("unknown perturbation {s:?} (box_shift, lowered_object, knock_out)")
        })
    }
}

/// Potato half extents: 11 cm long (along its y), 3.5 cm wide, 6 cm high. The lowered twin
/// is 1.4 cm high: a grasp at the nominal height (fingertips about 2 cm above the table)
/// closes above it.
pub const POTATO: [f64; 3] = [0.0175, 0.055, 0.03];
/// Half-height of the lowered twin.
pub const POTATO_LOW_HZ: f64 = 0.007;
/// Bin: inner half-extents (x, y), wall height, wall thickness.
pub const BIN: (f64, f64, f64, f64) = (0.055, 0.08, 0.05, 0.008);
/// Pots: half-width (square footprint), half-height; lowered twin half-height.
pub const POT: (f64, f64, f64) = (0.0175, 0.03, 0.007);
/// Tray: slot inner half-size, wall height, wall thickness; slots along y.
pub const TRAY: (f64, f64, f64) = (0.032, 0.03, 0.006);
/// Slot centres along the tray's y, m.
pub const TRAY_SLOTS: [f64; 3] = [-0.075, 0.0, 0.075];
/// Where parked objects wait (below the table, out of every camera's view).
pub const PARK: [f64; 3] = [0.25, 0.0, -0.6];
/// Lidded box: inner half-extents (x, y), wall height, wall thickness.
pub const LBOX: (f64, f64, f64, f64) = (0.045, 0.065, 0.075, 0.008);
/// Lid plate half-thickness.
pub const LID_HT: f64 = 0.004;
/// The lid's hinge range (rad): closed at 0, resting open against its stop at the top.
pub const LID_RANGE: (f64, f64) = (0.0, 1.75);
/// Lid angle above which the lid counts as open, below which as closed.
pub const LID_OPEN: f64 = 1.4;
/// Lid angle below which the lid counts as closed.
pub const LID_CLOSED: f64 = 0.08;
/// Handle post on the lid: radius, half-length, distance of its axis from the lid's front edge.
pub const LID_POST: (f64, f64, f64) = (0.008, 0.02, 0.018);
/// Blocks of the lidded box: half extents; lowered twin half-height.
pub const BLOCK: (f64, f64, f64) = (0.016, 0.016, 0.028);
/// Lowered block half-height (1.2 cm high: the nominal grasp, fingertips 1.4 cm above the table,
/// closes above it).
pub const BLOCK_LOW_HZ: f64 = 0.006;
/// Where the two blocks go, along the box's y.
pub const LBOX_SLOTS: [f64; 2] = [-0.03, 0.03];
const BLOCK_NAMES: [&str; 2] = ["block_a", "block_b"];
const BLOCK_COLORS: [&str; 2] = ["0.85 0.6 0.15 1", "0.55 0.25 0.65 1"];

/// The lid's hinge in the box frame (the back top edge).
pub fn lid_hinge() -> [f64; 3] {
    let (hx, _, h, t) = LBOX;
    [hx + t, 0.0, h]
}

/// The handle post's grasp point in the lid frame at angle 0 (the lid frame's axes are the
/// box's; origin at the hinge): on the post's axis, above its middle, so that closed fingers
/// stay clear of the plate.
pub fn lid_grasp_local() -> [f64; 3] {
    let (hx, _, _, t) = LBOX;
    let (_, hl, edge) = LID_POST;
    [-(2.0 * (hx + t)) + edge, 0.0, 2.0 * LID_HT + hl + 0.01]
}

/// A point `p` of the lid frame (at angle 0) turned by the lid angle `angle` about the hinge
/// (the box frame's +y; positive opens), in the box frame.
pub fn lid_point(p: [f64; 3], angle: f64) -> [f64; 3] {
    let h = lid_hinge();
    let (s, c) = angle.sin_cos();
    [
        h[0] + p[0] * c + p[2] * s,
        h[1] + p[1],
        h[2] - p[0] * s + p[2] * c,
    ]
}

const POT_COLORS: [&str; 3] = ["0.2 0.65 0.25 1", "0.8 0.2 0.15 1", "0.2 0.35 0.8 1"];
const POT_NAMES: [&str; 3] = ["green", "red", "blue"];

fn open_box(
    out: &mut String,
    name: &str,
    hx: f64,
    hy: f64,
    wall_h: f64,
    t: f64,
    color: &str,
    mass: f64,
) {
    use std::fmt::Write;
    let hz = wall_h / 2.0;
    let m = mass / 5.0;
    let _ = write!(
        out,
        r#"    <body name="{name}" pos="{p0} {p1} 0">
      <freejoint/>
      <geom class="fixture" type="box" pos="0 0 {b}" size="{bx} {by} {b}" rgba="{color}" mass="{m}"/>
      <geom class="fixture" type="box" pos="{wx} 0 {hz}" size="{t2} {by} {hz}" rgba="{color}" mass="{m}"/>
      <geom class="fixture" type="box" pos="-{wx} 0 {hz}" size="{t2} {by} {hz}" rgba="{color}" mass="{m}"/>
      <geom class="fixture" type="box" pos="0 {wy} {hz}" size="{bx} {t2} {hz}" rgba="{color}" mass="{m}"/>
      <geom class="fixture" type="box" pos="0 -{wy} {hz}" size="{bx} {t2} {hz}" rgba="{color}" mass="{m}"/>
    </body>
"#,
        p0 = PARK[0],
        p1 = PARK[1] + 0.5,
        b = t / 2.0,
        bx = hx + t,
        by = hy + t,
        wx = hx + t / 2.0,
        wy = hy + t / 2.0,
        t2 = t / 2.0,
    );
}

fn lidded_box(out: &mut String) {
    use std::fmt::Write;
    let (hx, hy, h, t) = LBOX;
    let color = "0.45 0.32 0.22 1";
    let m = 0.12;
    let hz = h / 2.0;
    let (bx, by) = (hx + t, hy + t);
    let hinge = lid_hinge();
    let (r, hl, edge) = LID_POST;
    let _ = write!(
        out,
        r#"    <body name="lbox" pos="{p0} {p1} 0">
      <freejoint/>
      <geom class="fixture" type="box" pos="0 0 {b}" size="{bx} {by} {b}" rgba="{color}" mass="{m}"/>
      <geom class="fixture" type="box" pos="{wx} 0 {hz}" size="{t2} {by} {hz}" rgba="{color}" mass="{m}"/>
      <geom class="fixture" type="box" pos="-{wx} 0 {hz}" size="{t2} {by} {hz}" rgba="{color}" mass="{m}"/>
      <geom class="fixture" type="box" pos="0 {wy} {hz}" size="{bx} {t2} {hz}" rgba="{color}" mass="{m}"/>
      <geom class="fixture" type="box" pos="0 -{wy} {hz}" size="{bx} {t2} {hz}" rgba="{color}" mass="{m}"/>
      <body name="lid" pos="{h0} 0 {h2}">
        <joint name="lid_hinge" type="hinge" axis="0 1 0" range="{lo} {hi}" damping="0.01"/>
        <geom class="fixture" type="box" pos="-{bx} 0 {lt}" size="{bx} {by} {lt}" rgba="0.55 0.4 0.28 1" mass="0.08"/>
        <geom class="fixture" type="cylinder" pos="{px} 0 {pz}" size="{r} {hl}" rgba="0.15 0.15 0.15 1" mass="0.01" condim="3" priority="1"/>
      </body>
    </body>
"#,
        p0 = PARK[0],
        p1 = PARK[1] + 0.5,
        b = t / 2.0,
        wx = hx + t / 2.0,
        wy = hy + t / 2.0,
        t2 = t / 2.0,
        h0 = hinge[0],
        h2 = hinge[2],
        lo = LID_RANGE.0,
        hi = LID_RANGE.1,
        lt = LID_HT,
        px = -(2.0 * bx) + edge,
        pz = 2.0 * LID_HT + hl,
    );
}

fn tray(out: &mut String) {
    use std::fmt::Write;
    let (s, h, t) = TRAY;
    let hx = s + t;
    let hy = TRAY_SLOTS[2] + s + t;
    let _ = writeln!(
        out,
        r#"    <body name="tray" pos="{} {} 0">
      <freejoint/>
      <geom class="fixture" type="box" pos="0 0 {b}" size="{hx} {hy} {b}" rgba="0.55 0.55 0.5 1" mass="0.15"/>
      <geom class="fixture" type="box" pos="{wx} 0 {hz}" size="{t2} {hy} {hz}" rgba="0.55 0.55 0.5 1" mass="0.1"/>
      <geom class="fixture" type="box" pos="-{wx} 0 {hz}" size="{t2} {hy} {hz}" rgba="0.55 0.55 0.5 1" mass="0.1"/>"#,
        PARK[0],
        PARK[1] - 0.5,
        b = t / 2.0,
        wx = s + t / 2.0,
        hz = h / 2.0,
        t2 = t / 2.0,
    );
    // Dividers between and around the slots, and a coloured mark at each slot's floor.
    for k in 0..4 {
        let y = if k < 3 {
            TRAY_SLOTS[k] - s - t / 2.0
        } else {
            TRAY_SLOTS[2] + s + t / 2.0
        };
        let _ = writeln!(
            out,
            r#"      <geom class="fixture" type="box" pos="0 {y:.4} {hz}" size="{hx} {t2} {hz}" rgba="0.55 0.55 0.5 1" mass="0.05"/>"#,
            hz = h / 2.0,
            t2 = t / 2.0
        );
    }
    for k in 0..3 {
        let _ = writeln!(
            out,
            r#"      <geom type="box" pos="0 {:.4} {:.4}" size="{:.4} {:.4} 0.0005" rgba="{}" contype="0" conaffinity="0" mass="0.001"/>"#,
            TRAY_SLOTS[k],
            t + 0.0005,
            s * 0.7,
            s * 0.7,
            POT_COLORS[k]
        );
    }
    out.push_str("    </body>\n");
}

fn free_box(
    out: &mut String,
    name: &str,
    half: [f64; 3],
    color: &str,
    mass: f64,
    top: Option<&str>,
) {
    use std::fmt::Write;
    let _ = writeln!(
        out,
        r#"    <body name="{name}" pos="{} {} {}">
      <freejoint/>
      <geom name="{name}_g" class="object" type="box" size="{} {} {}" rgba="{color}" mass="{mass}"/>"#,
        PARK[0], PARK[1], PARK[2], half[0], half[1], half[2]
    );
    if let Some(c) = top {
        let _ = writeln!(
            out,
            r#"      <geom type="box" pos="0 0 {:.4}" size="{:.4} {:.4} 0.001" rgba="{c}" contype="0" conaffinity="0" mass="0.0001"/>"#,
            half[2],
            half[0] * 0.6,
            half[1] * 0.8
        );
    }
    out.push_str("    </body>\n");
}

/// The task's bodies as MJCF (every object exists in every episode; unused twins are parked
/// below the table).
pub fn objects_xml(kind: TaskKind) -> String {
    let mut s = String::new();
    match kind {
        TaskKind::Transfer => {
            let c = "0.72 0.55 0.32 1";
            let top = Some("0.6 0.45 0.25 1");
            free_box(&mut s, "potato", POTATO, c, 0.06, top);
            free_box(
                &mut s,
                "potato_low",
                [POTATO[0], POTATO[1], POTATO_LOW_HZ],
                c,
                0.04,
                top,
            );
            let (hx, hy, h, t) = BIN;
            open_box(&mut s, "bin", hx, hy, h, t, "0.3 0.45 0.6 1", 0.4);
        }
        TaskKind::PlantSorting => {
            for k in 0..3 {
                let top = Some("0.35 0.25 0.15 1");
                free_box(
                    &mut s,
                    POT_NAMES[k],
                    [POT.0, POT.0, POT.1],
                    POT_COLORS[k],
                    0.05,
                    top,
                );
                free_box(
                    &mut s,
                    &format!("{}_low", POT_NAMES[k]),
                    [POT.0, POT.0, POT.2],
                    POT_COLORS[k],
                    0.03,
                    top,
                );
            }
            tray(&mut s);
        }
        TaskKind::LiddedBox => {
            for k in 0..2 {
                let top = Some("0.3 0.3 0.3 1");
                free_box(
                    &mut s,
                    BLOCK_NAMES[k],
                    [BLOCK.0, BLOCK.1, BLOCK.2],
                    BLOCK_COLORS[k],
                    0.05,
                    top,
                );
                free_box(
                    &mut s,
                    &format!("{}_low", BLOCK_NAMES[k]),
                    [BLOCK.0, BLOCK.1, BLOCK_LOW_HZ],
                    BLOCK_COLORS[k],
                    0.03,
                    top,
                );
            }
            lidded_box(&mut s);
        }
    }
    s
}

/// The lid of the lidded box.
#[derive(Debug, Clone)]
pub struct Lid {
    /// The lid's body (plate and handle post).
    pub ids: BodyIds,
    /// qpos address of its hinge.
    pub qpos: usize,
    /// qvel address of its hinge.
    pub dof: usize,
}

/// A perturbation's plan and ground truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Perturbation {
    /// What.
    pub kind: PerturbationKind,
    /// Which object it targets (the carried or lowered object; the container for a shift).
    pub object: String,
    /// Displacement of a box shift, m.
    pub shift: [f64; 2],
    /// When it was applied (rig time).
    #[serde(with = "robot::secs::opt")]
    pub applied: Option<Duration>,
    /// When the resulting failure became visible.
    #[serde(with = "robot::secs::opt")]
    pub failure_visible: Option<Duration>,
    /// When the state was recovered.
    #[serde(with = "robot::secs::opt")]
    pub recovered: Option<Duration>,
    /// Where the object (or container) would have been without it (for the failure check).
    nominal: [f64; 3],
}

/// An object of the task and the place it goes.
#[derive(Debug, Clone)]
pub struct Item {
    /// Name (the active body: nominal or lowered twin).
    pub name: String,
    /// Bodies.
    pub ids: BodyIds,
    /// Half extents (x, y, z) of the active body.
    pub half: [f64; 3],
}

/// The running task: layout, subtask state, perturbation, verdict.
pub struct TaskState {
    /// Which task.
    pub kind: TaskKind,
    /// The items to move, in task order.
    pub items: Vec<Item>,
    /// The container (bin or tray).
    pub container: BodyIds,
    /// Completion time of each subtask (rig time).
    pub done: Vec<Option<Duration>>,
    /// The perturbation, if the episode has one.
    pub perturbation: Option<Perturbation>,
    /// The checker's verdict.
    pub outcome: Option<Outcome>,
    /// The lid (Lidded Box Packing).
    pub lid: Option<Lid>,
    held_by: Vec<Option<usize>>,
    /// Per item: held by an arm since the box shift (only a carried item can miss the box).
    carried_since_shift: Vec<bool>,
    right_held: bool,
    held_since: Option<Duration>,
    parked: Vec<BodyIds>,
}

/// Seeded layout noise in `[-a, a]`.
fn jitter(rng: &mut ChaCha8Rng, a: f64) -> f64 {
    rng.random_range(-a..=a)
}

impl TaskState {
    /// Lay out a new episode of `kind` in `world` from `rng`, with an optional perturbation.
    pub fn reset(
        kind: TaskKind,
        world: &mut World,
        rng: &mut ChaCha8Rng,
        perturbation: Option<PerturbationKind>,
    ) -> Result<(TaskState, serde_json::Value), WorldError> {
        let mut items = Vec::new();
        let mut parked = Vec::new();
        let lowered = perturbation == Some(PerturbationKind::LoweredObject);
        let detail;
        let container;
        let mut lid = None;
        let mut pert = None;
        match kind {
            TaskKind::Transfer => {
                let (nom, low) = (world.body("potato")?, world.body("potato_low")?);
                let (ids, name, hz, other) = if lowered {
                    (low, "potato_low", POTATO_LOW_HZ, nom)
                } else {
                    (nom, "potato", POTATO[2], low)
                };
                world.place_free(&other, PARK, 0.0);
                parked.push(other);
                let p = [0.34 + jitter(rng, 0.03), -0.15 + jitter(rng, 0.03), hz];
                let yaw = jitter(rng, 0.25);
                world.place_free(&ids, p, yaw);
                items.push(Item {
                    name: name.into(),
                    ids,
                    half: [POTATO[0], POTATO[1], hz],
                });
                container = world.body("bin")?;
                let b = [0.33 + jitter(rng, 0.02), 0.19 + jitter(rng, 0.02), 0.0];
                world.place_free(&container, b, jitter(rng, 0.1));
                detail = json!({"potato": p, "potato_yaw": yaw, "bin": b});
            }
            TaskKind::PlantSorting => {
                // The tray in the middle, far side; the pots in front, right, middle, left.
                container = world.body("tray")?;
                let t = [0.42 + jitter(rng, 0.015), jitter(rng, 0.02), 0.0];
                world.place_free(&container, t, jitter(rng, 0.08));
                let lowered_k = 1;
                let mut pots = Vec::new();
                let ys = [-0.16, 0.0, 0.16];
                let mut order: Vec<usize> = vec![0, 1, 2];
                // Which pot stands where is drawn per episode.
                for i in (1..3).rev() {
                    let j = rng.random_range(0..=i);
                    order.swap(i, j);
                }
                for (slot_y, &k) in ys.iter().zip(&order) {
                    let (nom, low) = (
                        world.body(POT_NAMES[k])?,
                        world.body(&format!("{}_low", POT_NAMES[k]))?,
                    );
                    let use_low = lowered && k == order[lowered_k];
                    let (ids, name, hz, other) = if use_low {
                        (low, format!("{}_low", POT_NAMES[k]), POT.2, nom)
                    } else {
                        (nom, POT_NAMES[k].to_string(), POT.1, low)
                    };
                    world.place_free(&other, PARK, 0.0);
                    parked.push(other);
                    let p = [0.26 + jitter(rng, 0.02), slot_y + jitter(rng, 0.02), hz];
                    world.place_free(&ids, p, jitter(rng, 0.3));
                    pots.push((k, p));
                    items.push(Item {
                        name,
                        ids,
                        half: [POT.0, POT.0, hz],
                    });
                }
                // Task order: right-most first (the right arm), then middle, then left.
                items.reverse();
                pots.reverse();
                detail = json!({"tray": t, "pots": pots.iter().map(|(k, p)| json!({"pot": POT_NAMES[*k], "pos": p})).collect::<Vec<_>>()});
            }
            TaskKind::LiddedBox => {
                container = world.body("lbox")?;
                let b = [0.34 + jitter(rng, 0.015), jitter(rng, 0.02), 0.0];
                let byaw = jitter(rng, 0.08);
                world.place_free(&container, b, byaw);
                let (q, d) = (
                    world.joint_qpos("lid_hinge")?,
                    world.joint_dof("lid_hinge")?,
                );
                world.data.qpos_mut()[q] = 0.0;
                world.data.qvel_mut()[d] = 0.0;
                lid = Some(Lid {
                    ids: world.body("lid")?,
                    qpos: q,
                    dof: d,
                });
                // Block a on the right (the right arm's), block b on the left; one of them is
                // the lowered twin when the episode has that perturbation.
                let low_k = rng.random_range(0..2usize);
                let mut blocks = Vec::new();
                for (k, y) in [(0usize, -0.17), (1, 0.17)] {
                    let (nom, low) = (
                        world.body(BLOCK_NAMES[k])?,
                        world.body(&format!("{}_low", BLOCK_NAMES[k]))?,
                    );
                    let use_low = lowered && k == low_k;
                    let (ids, name, hz, other) = if use_low {
                        (low, format!("{}_low", BLOCK_NAMES[k]), BLOCK_LOW_HZ, nom)
                    } else {
                        (nom, BLOCK_NAMES[k].to_string(), BLOCK.2, low)
                    };
                    world.place_free(&other, PARK, 0.0);
                    parked.push(other);
                    let p = [0.25 + jitter(rng, 0.02), y + jitter(rng, 0.02), hz];
                    world.place_free(&ids, p, jitter(rng, 0.3));
                    blocks.push(json!({"block": name, "pos": p}));
                    items.push(Item {
                        name,
                        ids,
                        half: [BLOCK.0, BLOCK.1, hz],
                    });
                }
                detail = json!({"box": b, "box_yaw": byaw, "blocks": blocks});
            }
        }
        if let Some(kind_p) = perturbation {
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let along_x = rng.random_bool(0.5);
            // The lidded box moves sideways only: its handle is in the gripper when it moves,
            // and a shift along x would push the box into the fingers.
            let shift = if along_x && kind != TaskKind::LiddedBox {
                [0.05 * sign, 0.0]
            } else {
                [0.0, 0.05 * sign]
            };
            let object = match kind_p {
                PerturbationKind::BoxShift => match kind {
                    TaskKind::Transfer => "bin".to_string(),
                    TaskKind::PlantSorting => "tray".to_string(),
                    TaskKind::LiddedBox => "lbox".to_string(),
                },
                PerturbationKind::LoweredObject => match kind {
                    TaskKind::Transfer => items[0].name.clone(),
                    TaskKind::PlantSorting | TaskKind::LiddedBox => items
                        .iter()
                        .find(|i| i.name.ends_with("_low"))
                        .map(|i| i.name.clone())
                        .unwrap_or_default(),
                },
                PerturbationKind::KnockOut => match kind {
                    TaskKind::Transfer => items[0].name.clone(),
                    TaskKind::PlantSorting | TaskKind::LiddedBox => items[1].name.clone(),
                },
            };
            pert = Some(Perturbation {
                kind: kind_p,
                object,
                shift,
                applied: None,
                failure_visible: None,
                recovered: None,
                nominal: [0.0; 3],
            });
        }
        world.data.forward();
        let n = items.len();
        let plan = pert
            .as_ref()
            .map(|p| json!({"kind": p.kind.name(), "object": p.object, "shift": p.shift}));
        Ok((
            TaskState {
                kind,
                done: vec![None; kind.subtasks().len()],
                items,
                container,
                perturbation: pert,
                outcome: None,
                lid,
                held_by: vec![None; n],
                carried_since_shift: vec![false; n],
                right_held: false,
                held_since: None,
                parked,
            },
            json!({"layout": detail, "perturbation": plan}),
        ))
    }

    /// Completed subtasks.
    pub fn completed(&self) -> usize {
        self.done.iter().filter(|d| d.is_some()).count()
    }

    /// Which arm holds item `i` (as of the last update).
    pub fn holder(&self, i: usize) -> Option<usize> {
        self.held_by[i]
    }

    /// Whether item `i` rests inside its place in the container.
    pub fn in_place(&self, world: &World, i: usize) -> bool {
        let it = &self.items[i];
        let c = world.body_pose(self.container.body);
        let p = world.body_pose(it.ids.body).p;
        let rel = c.inverse().apply(p);
        let resting = world.free_speed(&it.ids) < 0.05;
        match self.kind {
            TaskKind::Transfer => {
                let (hx, hy, h, t) = BIN;
                rel[0].abs() < hx && rel[1].abs() < hy && rel[2] < t + h && resting
            }
            TaskKind::PlantSorting => {
                let k = POT_NAMES
                    .iter()
                    .position(|n| it.name.starts_with(n))
                    .unwrap_or(0);
                let (s, h, t) = TRAY;
                (rel[0]).abs() < s
                    && (rel[1] - TRAY_SLOTS[k]).abs() < s
                    && rel[2] < t + h
                    && resting
            }
            TaskKind::LiddedBox => {
                let (hx, hy, h, t) = LBOX;
                rel[0].abs() < hx && rel[1].abs() < hy && rel[2] < t + h && resting
            }
        }
    }

    /// The lid's angle (rad; 0 closed), Lidded Box Packing only.
    pub fn lid_angle(&self, world: &World) -> Option<f64> {
        self.lid.as_ref().map(|l| world.data.qpos()[l.qpos])
    }

    /// Where item `i` goes (container frame target point in the world), and the container yaw.
    pub fn place_target(&self, world: &World, i: usize) -> ([f64; 3], f64) {
        let c = world.body_pose(self.container.body);
        let yaw = c.r[1][0].atan2(c.r[0][0]);
        let local = match self.kind {
            TaskKind::Transfer => [0.0, 0.0, 0.0],
            TaskKind::PlantSorting => {
                let k = POT_NAMES
                    .iter()
                    .position(|n| self.items[i].name.starts_with(n))
                    .unwrap_or(0);
                [0.0, TRAY_SLOTS[k], 0.0]
            }
            TaskKind::LiddedBox => [0.0, LBOX_SLOTS[i.min(1)], 0.0],
        };
        (c.apply(local), yaw)
    }

    fn event(out: &mut Vec<WorldEvent>, time: Duration, kind: &str, detail: serde_json::Value) {
        out.push(WorldEvent {
            time,
            kind: kind.into(),
            detail,
        });
    }

    /// Check the state after a physics advance at rig time `now`: subtasks, perturbation
    /// triggers and ground truth, the verdict. Events go to `out`. Returns whether `world`
    /// was changed (a perturbation was applied).
    pub fn update(&mut self, world: &mut World, now: Duration, out: &mut Vec<WorldEvent>) -> bool {
        if self.outcome.is_some() {
            return false;
        }
        for i in 0..self.items.len() {
            let ids = &self.items[i].ids;
            self.held_by[i] = (0..2).find(|&s| world.holds(s, ids));
        }
        let table_z = |w: &World, it: &Item| w.body_pose(it.ids.body).p[2] - it.half[2];
        // Subtasks.
        match self.kind {
            TaskKind::Transfer => {
                let it = &self.items[0];
                let lifted = table_z(world, it) > 0.03;
                if self.held_by[0] == Some(1) {
                    self.right_held = true;
                }
                if self.done[0].is_none() && self.held_by[0] == Some(1) && lifted {
                    self.done[0] = Some(now);
                    Self::event(out, now, "subtask", json!({"name": "pick", "index": 0}));
                }
                if self.done[0].is_some()
                    && self.done[1].is_none()
                    && self.held_by[0] == Some(0)
                    && lifted
                {
                    self.done[1] = Some(now);
                    Self::event(out, now, "subtask", json!({"name": "handover", "index": 1}));
                }
                if self.done[1].is_some()
                    && self.done[2].is_none()
                    && self.held_by[0].is_none()
                    && self.in_place(world, 0)
                {
                    self.done[2] = Some(now);
                    Self::event(out, now, "subtask", json!({"name": "place", "index": 2}));
                }
            }
            TaskKind::PlantSorting => {
                for i in 0..3 {
                    if self.done[i].is_none()
                        && self.held_by[i].is_none()
                        && self.in_place(world, i)
                    {
                        self.done[i] = Some(now);
                        let n = self.kind.subtasks()[i];
                        Self::event(out, now, "subtask", json!({"name": n, "index": i}));
                    }
                }
            }
            TaskKind::LiddedBox => {
                let angle = self.lid_angle(world).unwrap_or(0.0);
                if self.done[0].is_none() && angle > LID_OPEN {
                    self.done[0] = Some(now);
                    Self::event(out, now, "subtask", json!({"name": "open_lid", "index": 0}));
                }
                for i in 0..2 {
                    if self.done[0].is_some()
                        && self.done[i + 1].is_none()
                        && self.held_by[i].is_none()
                        && self.in_place(world, i)
                    {
                        self.done[i + 1] = Some(now);
                        let n = self.kind.subtasks()[i + 1];
                        Self::event(out, now, "subtask", json!({"name": n, "index": i + 1}));
                    }
                }
                if self.done[..3].iter().all(|d| d.is_some())
                    && self.done[3].is_none()
                    && angle < LID_CLOSED
                    && (0..2).all(|i| self.in_place(world, i))
                {
                    self.done[3] = Some(now);
                    Self::event(
                        out,
                        now,
                        "subtask",
                        json!({"name": "close_lid", "index": 3}),
                    );
                }
            }
        }
        let changed = self.perturb(world, now, out);
        if self.done.iter().all(|d| d.is_some()) {
            self.outcome = Some(Outcome::Success);
            Self::event(out, now, "success", json!({}));
        } else if let Some(why) = self.unrecoverable(world) {
            self.outcome = Some(Outcome::Failure);
            Self::event(out, now, "unrecoverable", json!({"reason": why}));
        }
        changed
    }

    fn unrecoverable(&self, world: &World) -> Option<String> {
        for it in &self.items {
            let p = world.body_pose(it.ids.body).p;
            if p[2] < -0.05 || !(-0.15..0.68).contains(&p[0]) || p[1].abs() > 0.62 {
                return Some(format!("{} left the table", it.name));
            }
        }
        let c = world.body_pose(self.container.body);
        if c.r[2][2] < 0.8 {
            return Some("the container tipped over".into());
        }
        None
    }

    fn item_index(&self, name: &str) -> Option<usize> {
        self.items.iter().position(|i| i.name == name)
    }

    /// The item the next subtask is about (for perturbation triggers and the expert).
    pub fn current_item(&self) -> Option<usize> {
        match self.kind {
            TaskKind::Transfer => (self.done[2].is_none()).then_some(0),
            TaskKind::PlantSorting => (0..3).find(|&i| self.done[i].is_none()),
            TaskKind::LiddedBox => (0..2).find(|&i| self.done[i + 1].is_none()),
        }
    }

    /// Which arm holds the lid (by its handle or plate), Lidded Box Packing only.
    pub fn lid_holder(&self, world: &World) -> Option<usize> {
        let l = self.lid.as_ref()?;
        (0..2).find(|&s| world.holds(s, &l.ids))
    }

    fn perturb(&mut self, world: &mut World, now: Duration, out: &mut Vec<WorldEvent>) -> bool {
        let Some(mut p) = self.perturbation.clone() else {
            return false;
        };
        let mut changed = false;
        match p.kind {
            PerturbationKind::BoxShift => {
                // Transfer: once the handover is done (the bin is next). Sorting: once the first
                // pot is in its slot.
                let trigger = match self.kind {
                    TaskKind::Transfer => self.done[1].is_some(),
                    TaskKind::PlantSorting => self.done[0].is_some(),
                    // While the lid is being opened: held, a third of the way up.
                    TaskKind::LiddedBox => {
                        self.done[0].is_none()
                            && self.lid_angle(world).unwrap_or(0.0) > 0.5
                            && self.lid_holder(world).is_some()
                    }
                };
                if p.applied.is_none() && trigger {
                    let c = world.body_pose(self.container.body);
                    p.nominal = c.p;
                    let yaw = c.r[1][0].atan2(c.r[0][0]);
                    let to = [c.p[0] + p.shift[0], c.p[1] + p.shift[1], c.p[2]];
                    // What is already in the container moves with it (a slid tray keeps its
                    // pots); left behind, it would stand inside the moved walls.
                    let inside: Vec<usize> = (0..self.items.len())
                        .filter(|&i| self.held_by[i].is_none() && self.in_place(world, i))
                        .collect();
                    world.place_free(&self.container, to, yaw);
                    for i in inside {
                        world.shift_free(&self.items[i].ids, p.shift);
                    }
                    p.applied = Some(now);
                    changed = true;
                    Self::event(
                        out,
                        now,
                        "perturbation",
                        json!({"kind": p.kind.name(), "object": p.object, "from": c.p, "to": to}),
                    );
                } else if p.applied.is_some() && self.kind == TaskKind::LiddedBox {
                    // Visible: the handle left the fingers and the lid fell back shut.
                    let angle = self.lid_angle(world).unwrap_or(0.0);
                    if p.failure_visible.is_none()
                        && self.done[0].is_none()
                        && angle < 0.15
                        && self.lid_holder(world).is_none()
                    {
                        p.failure_visible = Some(now);
                        Self::event(
                            out,
                            now,
                            "failure_visible",
                            json!({"kind": p.kind.name(), "object": "lid", "angle": angle}),
                        );
                    }
                    if p.recovered.is_none() && self.done[0].is_some() {
                        p.recovered = Some(now);
                        Self::event(out, now, "recovered", json!({"kind": p.kind.name()}));
                    }
                } else if p.applied.is_some() {
                    // Visible: an object released and at rest outside its place near the
                    // nominal position (on a wall or the table).
                    if let Some(i) = self.current_item() {
                        if self.held_by[i].is_some() {
                            self.carried_since_shift[i] = true;
                        }
                        let it = &self.items[i];
                        let pos = world.body_pose(it.ids.body).p;
                        let near_nominal = ((pos[0] - p.nominal[0]).powi(2)
                            + (pos[1] - p.nominal[1]).powi(2))
                        .sqrt()
                            < 0.15;
                        let c = world.body_pose(self.container.body);
                        let rel = c.inverse().apply(pos);
                        let (hx, hy) = match self.kind {
                            TaskKind::Transfer => (BIN.0, BIN.1),
                            TaskKind::PlantSorting => (TRAY.0, TRAY_SLOTS[2] + TRAY.0),
                            TaskKind::LiddedBox => (LBOX.0, LBOX.1),
                        };
                        let outside = rel[0].abs() > hx || rel[1].abs() > hy;
                        if p.failure_visible.is_none()
                            && self.held_by[i].is_none()
                            && world.free_speed(&it.ids) < 0.05
                            && outside
                            && near_nominal
                            && self.carried_since_shift[i]
                            && self.done_before(i)
                        {
                            p.failure_visible = Some(now);
                            Self::event(
                                out,
                                now,
                                "failure_visible",
                                json!({"kind": p.kind.name(), "object": it.name, "at": pos}),
                            );
                        }
                    }
                    let target_sub = match self.kind {
                        TaskKind::Transfer => 2,
                        TaskKind::PlantSorting => 1,
                        TaskKind::LiddedBox => 0,
                    };
                    if p.recovered.is_none() && self.done[target_sub].is_some() {
                        p.recovered = Some(now);
                        Self::event(out, now, "recovered", json!({"kind": p.kind.name()}));
                    }
                }
            }
            PerturbationKind::LoweredObject => {
                let Some(i) = self.item_index(&p.object) else {
                    return false;
                };
                if p.applied.is_none() {
                    // In place from the start: the ground truth says so at the first update.
                    p.applied = Some(now);
                    Self::event(
                        out,
                        now,
                        "perturbation",
                        json!({"kind": p.kind.name(), "object": p.object, "half_height": self.items[i].half[2]}),
                    );
                }
                let it = &self.items[i];
                let op = world.body_pose(it.ids.body).p;
                for side in 0..2 {
                    let tcp = world.tcp(side).p;
                    let (_, w) = world.arm_q(side);
                    let near = ((tcp[0] - op[0]).powi(2) + (tcp[1] - op[1]).powi(2)).sqrt() < 0.04
                        && tcp[2] < op[2] + it.half[2] + 0.05;
                    if p.failure_visible.is_none()
                        && near
                        && w < 2.0 * it.half[0] - 0.006
                        && self.held_by[i].is_none()
                    {
                        p.failure_visible = Some(now);
                        Self::event(
                            out,
                            now,
                            "failure_visible",
                            json!({"kind": p.kind.name(), "object": it.name, "arm": side, "gripper": w}),
                        );
                    }
                }
                if p.recovered.is_none() && self.held_by[i].is_some() && op[2] - it.half[2] > 0.01 {
                    p.recovered = Some(now);
                    Self::event(out, now, "recovered", json!({"kind": p.kind.name()}));
                }
            }
            PerturbationKind::KnockOut => {
                let Some(i) = self.item_index(&p.object) else {
                    return false;
                };
                let it = self.items[i].clone();
                let op = world.body_pose(it.ids.body).p;
                let lifted = op[2] - it.half[2] > 0.05;
                if p.applied.is_none() {
                    match (self.held_by[i], lifted) {
                        (Some(side), true) => {
                            let since = *self.held_since.get_or_insert(now);
                            if now.saturating_sub(since) >= Duration::from_millis(300) {
                                // Knocked toward the table centre, 8 cm from below the gripper.
                                let tcp = world.tcp(side).p;
                                let dy = if tcp[1] > 0.0 { -0.08 } else { 0.08 };
                                let to = [tcp[0] - 0.03, tcp[1] + dy, it.half[2] + 0.002];
                                let o = world.body_pose(it.ids.body);
                                let yaw = o.r[1][0].atan2(o.r[0][0]);
                                world.place_free(&it.ids, to, yaw);
                                p.applied = Some(now);
                                p.nominal = op;
                                changed = true;
                                Self::event(
                                    out,
                                    now,
                                    "perturbation",
                                    json!({"kind": p.kind.name(), "object": it.name, "arm": side, "from": op, "to": to}),
                                );
                            }
                        }
                        _ => self.held_since = None,
                    }
                } else {
                    if p.failure_visible.is_none()
                        && self.held_by[i].is_none()
                        && !lifted
                        && world.free_speed(&it.ids) < 0.1
                    {
                        p.failure_visible = Some(now);
                        Self::event(
                            out,
                            now,
                            "failure_visible",
                            json!({"kind": p.kind.name(), "object": it.name, "at": op}),
                        );
                    }
                    if p.failure_visible.is_some()
                        && p.recovered.is_none()
                        && self.held_by[i].is_some()
                        && op[2] - it.half[2] > 0.03
                    {
                        p.recovered = Some(now);
                        Self::event(out, now, "recovered", json!({"kind": p.kind.name()}));
                    }
                }
            }
        }
        self.perturbation = Some(p);
        changed
    }

    /// Whether the subtasks before the one of item `i` are done (the item is being placed).
    fn done_before(&self, i: usize) -> bool {
        match self.kind {
            TaskKind::Transfer => self.done[1].is_some(),
            TaskKind::PlantSorting => (0..i).all(|k| self.done[k].is_some()),
            TaskKind::LiddedBox => {
                self.done[0].is_some() && (0..i).all(|k| self.done[k + 1].is_some())
            }
        }
    }

    /// The parked twins (for tests).
    pub fn parked(&self) -> &[BodyIds] {
        &self.parked
    }

    /// Whether the right arm has held the potato (Transfer).
    pub fn right_has_held(&self) -> bool {
        self.right_held
    }
}
