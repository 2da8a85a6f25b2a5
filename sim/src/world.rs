//! The MuJoCo model and data of the scene, with the arms' and objects' indices, and one
//! physics step in which the simulated firmware of each follower drives its motors.

use crate::kin::Pose;
use mujoco_rs::prelude::*;
use robot::sim_arm::{PhysicsSample, SimArm};
use std::sync::Arc;

/// Why the world could not be built.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// MuJoCo refused the model.
    #[error("MuJoCo model: {0}")]
    Model(String),
    /// The model lacks an element the simulator needs.
    #[error("MuJoCo model has no {kind} named {name:?}")]
    Missing {
        /// Element kind.
        kind: &'static str,
        /// Name.
        name: String,
    },
}

/// Indices of one arm in the model.
#[derive(Debug, Clone)]
pub struct ArmIds {
    /// qpos address of joints 1..6.
    pub qpos: [usize; 6],
    /// qvel address of joints 1..6.
    pub dof: [usize; 6],
    /// qpos addresses of the two finger slides.
    pub finger_qpos: [usize; 2],
    /// qvel addresses of the two finger slides.
    pub finger_dof: [usize; 2],
    /// Actuators of joints 1..6.
    pub act: [usize; 6],
    /// Actuators of the two fingers.
    pub finger_act: [usize; 2],
    /// The finger geoms.
    pub finger_geoms: [usize; 2],
    /// Every geom of the arm (links, palm, fingers).
    pub geoms: Vec<usize>,
    /// The grasp-point site.
    pub tcp_site: usize,
}

/// A free-floating (or hinged) body of the task, by name.
#[derive(Debug, Clone)]
pub struct BodyIds {
    /// Body id.
    pub body: usize,
    /// qpos address of its free joint (7 values), if it has one.
    pub qpos: Option<usize>,
    /// qvel address of its free joint (6 values), if it has one.
    pub dof: Option<usize>,
    /// Its geoms.
    pub geoms: Vec<usize>,
}

/// The scene's physics.
pub struct World {
    /// The model.
    pub model: Arc<MjModel>,
    /// The state.
    pub data: MjData<Arc<MjModel>>,
    /// Left and right arm.
    pub arms: [ArmIds; 2],
    /// Physics steps taken since the last reset.
    pub steps: u64,
}

fn id(
    model: &MjModel,
    kind: MjtObjBase,
    label: &'static str,
    name: &str,
) -> Result<usize, WorldError> {
    model.name_to_id(kind, name).ok_or(WorldError::Missing {
        kind: label,
        name: name.to_string(),
    })
}

impl World {
    /// Compile `xml` (from [`mjcf::scene`]).
    pub fn new(xml: &str) -> Result<World, WorldError> {
        let model = Arc::new(
            MjModel::from_xml_string(xml).map_err(|e| WorldError::Model(format!("{e:?}")))?,
        );
        let arms = [Self::arm_ids(&model, "l")?, Self::arm_ids(&model, "r")?];
        let mut data = MjData::new(model.clone());
        data.forward();
        Ok(World {
            model,
            data,
            arms,
            steps: 0,
        })
    }

    fn arm_ids(m: &MjModel, n: &str) -> Result<ArmIds, WorldError> {
        let jnt = |name: String| id(m, MjtObjBase::mjOBJ_JOINT, "joint", &name);
        let mut ids = ArmIds {
            qpos: [0; 6],
            dof: [0; 6],
            finger_qpos: [0; 2],
            finger_dof: [0; 2],
            act: [0; 6],
            finger_act: [0; 2],
            finger_geoms: [0; 2],
            geoms: Vec::new(),
            tcp_site: id(m, MjtObjBase::mjOBJ_SITE, "site", &format!("{n}_tcp"))?,
        };
        for j in 0..6 {
            let jid = jnt(format!("{n}_j{}", j + 1))?;
            ids.qpos[j] = m.jnt_qposadr()[jid] as usize;
            ids.dof[j] = m.jnt_dofadr()[jid] as usize;
            ids.act[j] = id(
                m,
                MjtObjBase::mjOBJ_ACTUATOR,
                "actuator",
                &format!("{n}_m{}", j + 1),
            )?;
        }
        for f in 0..2 {
            let jid = jnt(format!("{n}_f{}", f + 1))?;
            ids.finger_qpos[f] = m.jnt_qposadr()[jid] as usize;
            ids.finger_dof[f] = m.jnt_dofadr()[jid] as usize;
            ids.finger_act[f] = id(
                m,
                MjtObjBase::mjOBJ_ACTUATOR,
                "actuator",
                &format!("{n}_mf{}", f + 1),
            )?;
            ids.finger_geoms[f] = id(
                m,
                MjtObjBase::mjOBJ_GEOM,
                "geom",
                &format!("{n}_f{}_g", f + 1),
            )?;
        }
        let base = id(m, MjtObjBase::mjOBJ_BODY, "body", &format!("{n}_base"))?;
        let parents = m.body_parentid();
        for g in 0..m.ffi().ngeom as usize {
            let mut b = m.geom_bodyid()[g] as usize;
            while b != 0 {
                if b == base {
                    ids.geoms.push(g);
                    break;
                }
                b = parents[b] as usize;
            }
        }
        Ok(ids)
    }

    /// A task body by name.
    pub fn body(&self, name: &str) -> Result<BodyIds, WorldError> {
        let m = &*self.model;
        let body = id(m, MjtObjBase::mjOBJ_BODY, "body", name)?;
        let jnt = m.body_jntadr()[body];
        let (qpos, dof) = if jnt >= 0 && m.jnt_type()[jnt as usize] == MjtJoint::mjJNT_FREE {
            (
                Some(m.jnt_qposadr()[jnt as usize] as usize),
                Some(m.jnt_dofadr()[jnt as usize] as usize),
            )
        } else {
            (None, None)
        };
        let geoms = (0..m.ffi().ngeom as usize)
            .filter(|&g| m.geom_bodyid()[g] as usize == body)
            .collect();
        Ok(BodyIds {
            body,
            qpos,
            dof,
            geoms,
        })
    }

    /// A joint's qpos address by name.
    pub fn joint_qpos(&self, name: &str) -> Result<usize, WorldError> {
        let j = id(&self.model, MjtObjBase::mjOBJ_JOINT, "joint", name)?;
        Ok(self.model.jnt_qposadr()[j] as usize)
    }

    /// A joint's qvel address by name.
    pub fn joint_dof(&self, name: &str) -> Result<usize, WorldError> {
        let j = id(&self.model, MjtObjBase::mjOBJ_JOINT, "joint", name)?;
        Ok(self.model.jnt_dofadr()[j] as usize)
    }

    /// Simulation time, s.
    pub fn time(&self) -> f64 {
        self.data.time()
    }

    /// Arm `side`'s joints (rad) and gripper width (m).
    pub fn arm_q(&self, side: usize) -> ([f64; 6], f64) {
        let a = &self.arms[side];
        let qp = self.data.qpos();
        let q = a.qpos.map(|i| qp[i]);
        (q, qp[a.finger_qpos[0]] + qp[a.finger_qpos[1]])
    }

    /// Place arm `side` at joints `q` and gripper width `w`, at rest.
    pub fn set_arm_q(&mut self, side: usize, q: &[f64; 6], w: f64) {
        let a = self.arms[side].clone();
        let qp = self.data.qpos_mut();
        for j in 0..6 {
            qp[a.qpos[j]] = q[j];
        }
        qp[a.finger_qpos[0]] = w / 2.0;
        qp[a.finger_qpos[1]] = w / 2.0;
        let qv = self.data.qvel_mut();
        for d in a.dof.iter().chain(&a.finger_dof) {
            qv[*d] = 0.0;
        }
    }

    /// The grasp point of arm `side` in the world (from the physics).
    pub fn tcp(&self, side: usize) -> Pose {
        let s = self.arms[side].tcp_site;
        let m = self.data.site_xmat()[s];
        Pose {
            r: [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]],
            p: self.data.site_xpos()[s],
        }
    }

    /// Pose of body `b` in the world.
    pub fn body_pose(&self, b: usize) -> Pose {
        let m = self.data.xmat()[b];
        Pose {
            r: [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]],
            p: self.data.xpos()[b],
        }
    }

    /// Place a free body at `p` with yaw `yaw` (rad), at rest.
    pub fn place_free(&mut self, b: &BodyIds, p: [f64; 3], yaw: f64) {
        if let (Some(q), Some(d)) = (b.qpos, b.dof) {
            let qp = self.data.qpos_mut();
            qp[q..q + 3].copy_from_slice(&p);
            let (s, c) = (yaw / 2.0).sin_cos();
            qp[q + 3..q + 7].copy_from_slice(&[c, 0.0, 0.0, s]);
            self.data.qvel_mut()[d..d + 6].fill(0.0);
        }
    }

    /// Move a free body by `d` (x, y) as it is, at rest.
    pub fn shift_free(&mut self, b: &BodyIds, d: [f64; 2]) {
        if let (Some(q), Some(v)) = (b.qpos, b.dof) {
            let qp = self.data.qpos_mut();
            qp[q] += d[0];
            qp[q + 1] += d[1];
            self.data.qvel_mut()[v..v + 6].fill(0.0);
        }
    }

    /// Linear speed of a free body, m/s.
    pub fn free_speed(&self, b: &BodyIds) -> f64 {
        b.dof.map_or(0.0, |d| {
            let v = &self.data.qvel()[d..d + 3];
            (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
        })
    }

    /// Whether any geom of `a` touches any geom of `b` now.
    pub fn touching(&self, a: &[usize], b: &[usize]) -> bool {
        self.data.contact().iter().any(|c| {
            let (g1, g2) = (c.geom1 as usize, c.geom2 as usize);
            (a.contains(&g1) && b.contains(&g2)) || (a.contains(&g2) && b.contains(&g1))
        })
    }

    /// Whether arm `side` holds body `b`: both fingers touch it.
    pub fn holds(&self, side: usize, b: &BodyIds) -> bool {
        let f = self.arms[side].finger_geoms;
        self.touching(&[f[0]], &b.geoms) && self.touching(&[f[1]], &b.geoms)
    }

    /// One physics step: each follower's firmware samples its joints and sets its motors,
    /// `before` may apply task forces, then MuJoCo integrates.
    pub fn step(
        &mut self,
        followers: &mut [&mut SimArm; 2],
        before: impl FnOnce(&mut MjData<Arc<MjModel>>),
    ) {
        let dt = self.model.opt().timestep;
        self.data.step1();
        for (side, arm) in followers.iter_mut().enumerate() {
            let a = &self.arms[side];
            let qp = self.data.qpos();
            let qv = self.data.qvel();
            let bias = self.data.qfrc_bias();
            let sample = PhysicsSample {
                q: a.qpos.map(|i| qp[i]),
                qd: a.dof.map(|i| qv[i]),
                bias: a.dof.map(|i| bias[i]),
                gripper_m: qp[a.finger_qpos[0]] + qp[a.finger_qpos[1]],
                gripper_speed: qv[a.finger_dof[0]] + qv[a.finger_dof[1]],
            };
            let cmd = arm.motor_step(&sample, dt);
            let (act, fact) = (a.act, a.finger_act);
            let ctrl = self.data.ctrl_mut();
            for j in 0..6 {
                ctrl[act[j]] = cmd.torque[j];
            }
            ctrl[fact[0]] = cmd.gripper_force;
            ctrl[fact[1]] = cmd.gripper_force;
        }
        before(&mut self.data);
        self.data.step2();
        self.steps += 1;
    }

    /// The physics time step, s.
    pub fn timestep(&self) -> f64 {
        self.model.opt().timestep
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kin;
    use crate::mjcf;

    #[test]
    fn the_models_grasp_point_is_the_dh_chains() {
        let mut w = World::new(&mjcf::scene("", "")).unwrap();
        let qs = [
            [0.3, 1.0, -1.2, 0.4, -0.5, 0.9],
            [-0.6, 1.8, -0.5, -1.0, 0.8, -1.4],
        ];
        for side in 0..2 {
            w.set_arm_q(side, &qs[side], 0.04);
        }
        w.data.forward();
        for side in 0..2 {
            let want = mjcf::base_pose(side).mul(&kin::tcp(&qs[side]));
            let got = w.tcp(side);
            for i in 0..3 {
                assert!(
                    (got.p[i] - want.p[i]).abs() < 1e-9,
                    "{side}: {:?} vs {:?}",
                    got.p,
                    want.p
                );
                for j in 0..3 {
                    assert!((got.r[i][j] - want.r[i][j]).abs() < 1e-9);
                }
            }
        }
    }
}
