//! The scene's MJCF, written here from the PiPER's published kinematics (the modified-DH table
//! of [`crate::kin`]), the documented joint limits and gripper stroke, with primitive geometry
//! and approximated masses: two arms on a table, ALOHA-like, three cameras, and the task's
//! objects. No third-party model or mesh is used.
//!
//! Frames: world x points away from the operator across the table, z up, the table top is
//! z = 0. The left arm's base is at `(0, +ARM_Y, 0)`, the right arm's at `(0, -ARM_Y, 0)`, both
//! facing +x.
//!
//! Collision classes: the arms (links, palm, fingers) collide with the world and the objects
//! but not with each other or their bases (contype 2, conaffinity 0); the table, the fixtures
//! and the objects collide with everything (contype 1, conaffinity 3).

use crate::kin::{Pose, DH_A, DH_ALPHA, DH_D, DH_THETA, TCP_OFFSET};
use robot::sim_arm::PIPER_JOINT_LIMITS;
use std::fmt::Write;

/// Lateral offset of each arm base from the table's centre line, m.
pub const ARM_Y: f64 = 0.28;
/// Physics time step, s (five per 5 ms rig cycle).
pub const TIMESTEP: f64 = 0.001;
/// Gripper stroke (the PiPER's 70 mm gripper), m of width.
pub const GRIPPER_STROKE: f64 = 0.07;
/// Largest offscreen image the model allows.
pub const MAX_IMAGE: (usize, usize) = (640, 480);

/// Base of arm `side` (0 = left, 1 = right) in the world.
pub fn base_pose(side: usize) -> Pose {
    let y = if side == 0 { ARM_Y } else { -ARM_Y };
    Pose::trans([0.0, y, 0.0])
}

fn v3(v: [f64; 3]) -> String {
    format!("{:.6} {:.6} {:.6}", v[0], v[1], v[2])
}

fn quat(p: &Pose) -> String {
    let q = p.quat();
    format!("{:.9} {:.9} {:.9} {:.9}", q[0], q[1], q[2], q[3])
}

/// Next body's position in link `i`'s frame (`i` = 0..5 for links 1..6 → 2..6).
fn next_origin(i: usize) -> [f64; 3] {
    [
        DH_A[i],
        -DH_ALPHA[i].sin() * DH_D[i],
        DH_ALPHA[i].cos() * DH_D[i],
    ]
}

/// Armature (reflected motor inertia) per joint, kg·m².
const ARMATURE: [f64; 6] = [0.05, 0.05, 0.04, 0.01, 0.01, 0.01];

fn arm(out: &mut String, side: usize) {
    let n = ["l", "r"][side];
    let color = ["0.82 0.82 0.86 1", "0.78 0.80 0.84 1"][side];
    let b = base_pose(side);
    let _ = writeln!(out, r#"<body name="{n}_base" pos="{}">"#, v3(b.p));
    let _ = writeln!(
        out,
        r#"  <geom name="{n}_base_g" class="arm" type="cylinder" size="0.055 0.035" pos="0 0 0.035" rgba="0.2 0.2 0.22 1"/>"#
    );
    for (depth, i) in (1..).zip(0..6) {
        let pre = Pose::rot_x(DH_ALPHA[i])
            .mul(&Pose::trans([DH_A[i], 0.0, 0.0]))
            .mul(&Pose::rot_z(DH_THETA[i]))
            .mul(&Pose::trans([0.0, 0.0, DH_D[i]]));
        let ind = "  ".repeat(depth);
        let _ = writeln!(
            out,
            r#"{ind}<body name="{n}_link{}" pos="{}" quat="{}">"#,
            i + 1,
            v3(pre.p),
            quat(&pre)
        );
        let (lo, hi) = PIPER_JOINT_LIMITS[i];
        let _ = writeln!(
            out,
            r#"{ind}  <joint name="{n}_j{}" type="hinge" axis="0 0 1" range="{lo:.6} {hi:.6}" armature="{}" damping="0.05" frictionloss="0.02"/>"#,
            i + 1,
            ARMATURE[i]
        );
        match i {
            0 => {
                let _ = writeln!(
                    out,
                    r#"{ind}  <geom class="arm" type="cylinder" fromto="0 0 -0.06 0 0 0.03" size="0.042" rgba="{color}"/>"#
                );
            }
            5 => gripper(out, n, &ind),
            _ => {
                let to = next_origin(i + 1);
                let r = [0.0, 0.032, 0.027, 0.028, 0.025][i];
                if to.iter().map(|v| v * v).sum::<f64>() > 1e-6 {
                    let _ = writeln!(
                        out,
                        r#"{ind}  <geom class="arm" type="capsule" fromto="0 0 0 {}" size="{r}" rgba="{color}"/>"#,
                        v3(to)
                    );
                } else {
                    let _ = writeln!(
                        out,
                        r#"{ind}  <geom class="arm" type="sphere" size="{r}" rgba="{color}"/>"#
                    );
                }
            }
        }
    }
    for d in (0..=6).rev() {
        let _ = writeln!(out, "{}</body>", "  ".repeat(d));
    }
}

fn gripper(out: &mut String, n: &str, ind: &str) {
    let s = GRIPPER_STROKE / 2.0;
    // The wrist camera sits on the outer side of each gripper (flange +x is world +y at finger
    // yaw 0): +x on the left arm, -x on the right, looking past the fingers.
    let (cx, axes) = if n == "l" {
        (1.0, "0 1 0 0.94 0 0.342")
    } else {
        (-1.0, "0 -1 0 -0.94 0 0.342")
    };
    let (cam, housing) = (0.05 * cx, 0.038 * cx);
    let _ = write!(
        out,
        r#"{ind}  <geom name="{n}_palm" class="arm" type="box" pos="0 0 0.03" size="0.022 0.046 0.025" rgba="0.15 0.15 0.17 1"/>
{ind}  <site name="{n}_tcp" pos="0 0 {TCP_OFFSET}" size="0.004" rgba="1 0 0 0" group="4"/>
{ind}  <camera name="{n}_wrist" pos="{cam} 0 0.0" xyaxes="{axes}" fovy="80"/>
{ind}  <geom class="arm" type="box" pos="{housing} 0 0.0" size="0.014 0.016 0.012" rgba="0.1 0.1 0.1 1"/>
{ind}  <body name="{n}_finger1" pos="0 0 0.055">
{ind}    <joint name="{n}_f1" type="slide" axis="0 1 0" range="0 {s:.4}" armature="0.01" damping="0.5"/>
{ind}    <geom name="{n}_f1_g" class="finger" type="box" pos="0 0.005 0.03" size="0.011 0.005 0.03"/>
{ind}  </body>
{ind}  <body name="{n}_finger2" pos="0 0 0.055">
{ind}    <joint name="{n}_f2" type="slide" axis="0 -1 0" range="0 {s:.4}" armature="0.01" damping="0.5"/>
{ind}    <geom name="{n}_f2_g" class="finger" type="box" pos="0 -0.005 0.03" size="0.011 0.005 0.03"/>
{ind}  </body>
"#
    );
}

/// The whole scene with `objects` (MJCF bodies in the world body) and `extra` (top-level
/// elements, e.g. equality constraints of the task).
pub fn scene(objects: &str, extra: &str) -> String {
    let mut s = String::new();
    let (w, h) = MAX_IMAGE;
    let _ = write!(
        s,
        r#"<mujoco model="autointervene_piper_bimanual">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10" gravity="0 0 -9.81"/>
  <size memory="16M"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="{w}" offheight="{h}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="tabletex" type="2d" builtin="checker" rgb1="0.62 0.52 0.40" rgb2="0.58 0.48 0.37" width="64" height="64"/>
    <material name="table" texture="tabletex" texrepeat="10 10"/>
    <texture name="floortex" type="2d" builtin="flat" rgb1="0.3 0.32 0.35" width="8" height="8"/>
    <material name="floor" texture="floortex"/>
  </asset>
  <default>
    <default class="arm">
      <geom contype="2" conaffinity="0" density="1000" friction="1 0.005 0.0001"/>
    </default>
    <default class="finger">
      <geom contype="2" conaffinity="0" density="1500" friction="1.5 0.01 0.0002" condim="4" solref="0.004 1" rgba="0.25 0.25 0.28 1"/>
    </default>
    <default class="object">
      <geom contype="1" conaffinity="3" condim="4" friction="1 0.005 0.0001" solref="0.004 1"/>
    </default>
    <default class="fixture">
      <geom contype="1" conaffinity="3" condim="3" friction="0.8 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <light name="top" pos="0.25 0 1.4" dir="0 0 -1" diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1" directional="true"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor" contype="0" conaffinity="0"/>
    <geom name="table" class="fixture" type="box" pos="0.25 0 -0.02" size="0.45 0.65 0.02" material="table"/>
    <camera name="overhead" pos="-0.22 0 0.72" xyaxes="0 -1 0 0.77 0 0.64" fovy="58"/>
"#
    );
    arm(&mut s, 0);
    arm(&mut s, 1);
    s.push_str(objects);
    s.push_str("  </worldbody>\n  <equality>\n");
    for n in ["l", "r"] {
        let _ = writeln!(
            s,
            r#"    <joint joint1="{n}_f2" joint2="{n}_f1" polycoef="0 1 0 0 0" solref="0.005 1"/>"#
        );
    }
    s.push_str("  </equality>\n  <actuator>\n");
    for n in ["l", "r"] {
        for j in 1..=6 {
            let _ = writeln!(s, r#"    <motor name="{n}_m{j}" joint="{n}_j{j}"/>"#);
        }
        let _ = writeln!(s, r#"    <motor name="{n}_mf1" joint="{n}_f1"/>"#);
        let _ = writeln!(s, r#"    <motor name="{n}_mf2" joint="{n}_f2"/>"#);
    }
    s.push_str("  </actuator>\n");
    s.push_str(extra);
    s.push_str("</mujoco>\n");
    s
}
