//! PiPER kinematics for the scene and the expert: the modified-DH chain of
//! `robot::kinematics` (piper_sdk's table) as full transforms, the gripper's tool point, and a
//! damped-least-squares inverse kinematics within the documented joint limits.

use robot::sim_arm::PIPER_JOINT_LIMITS;
use std::f64::consts::PI;

/// Modified DH parameters, piper_sdk's table (`dh_is_offset = 1`): `a` (m).
pub const DH_A: [f64; 6] = [0.0, 0.0, 0.28503, -0.02198, 0.0, 0.0];
/// `alpha` (rad).
pub const DH_ALPHA: [f64; 6] = [0.0, -PI / 2.0, 0.0, PI / 2.0, -PI / 2.0, PI / 2.0];
/// Joint-angle offsets (rad).
pub const DH_THETA: [f64; 6] = [
    0.0,
    -PI * 172.22 / 180.0,
    -102.78 / 180.0 * PI,
    0.0,
    0.0,
    0.0,
];
/// `d` (m).
pub const DH_D: [f64; 6] = [0.123, 0.0, 0.0, 0.25075, 0.0, 0.091];

/// Distance from the flange to the grasp point between the fingers, along the flange z, m.
pub const TCP_OFFSET: f64 = 0.095;

/// A rigid transform: rotation (row-major 3x3) and translation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation, `r[i][j]`.
    pub r: [[f64; 3]; 3],
    /// Translation, m.
    pub p: [f64; 3],
}

impl Pose {
    /// The identity.
    pub const IDENTITY: Pose = Pose {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        p: [0.0; 3],
    };

    /// `self * other`.
    pub fn mul(&self, o: &Pose) -> Pose {
        let mut r = [[0.0; 3]; 3];
        let mut p = self.p;
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] = (0..3).map(|k| self.r[i][k] * o.r[k][j]).sum();
            }
            p[i] += (0..3).map(|k| self.r[i][k] * o.p[k]).sum::<f64>();
        }
        Pose { r, p }
    }

    /// Apply to a point.
    pub fn apply(&self, x: [f64; 3]) -> [f64; 3] {
        let mut o = self.p;
        for (i, v) in o.iter_mut().enumerate() {
            *v += (0..3).map(|k| self.r[i][k] * x[k]).sum::<f64>();
        }
        o
    }

    /// Column `j` of the rotation (the frame's axis `j` in the parent frame).
    pub fn axis(&self, j: usize) -> [f64; 3] {
        [self.r[0][j], self.r[1][j], self.r[2][j]]
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Pose {
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = self.r[j][i];
            }
        }
        let mut p = [0.0; 3];
        for (i, v) in p.iter_mut().enumerate() {
            *v = -(0..3).map(|k| r[i][k] * self.p[k]).sum::<f64>();
        }
        Pose { r, p }
    }

    /// Rotation about x.
    pub fn rot_x(a: f64) -> Pose {
        let (s, c) = a.sin_cos();
        Pose {
            r: [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
            p: [0.0; 3],
        }
    }

    /// Rotation about z.
    pub fn rot_z(a: f64) -> Pose {
        let (s, c) = a.sin_cos();
        Pose {
            r: [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
            p: [0.0; 3],
        }
    }

    /// A pure translation.
    pub fn trans(p: [f64; 3]) -> Pose {
        Pose {
            p,
            ..Pose::IDENTITY
        }
    }

    /// Unit quaternion `[w, x, y, z]` of the rotation.
    pub fn quat(&self) -> [f64; 4] {
        let r = &self.r;
        let t = r[0][0] + r[1][1] + r[2][2];
        let q = if t > 0.0 {
            let s = (t + 1.0).sqrt() * 2.0;
            [
                0.25 * s,
                (r[2][1] - r[1][2]) / s,
                (r[0][2] - r[2][0]) / s,
                (r[1][0] - r[0][1]) / s,
            ]
        } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
            let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
            [
                (r[2][1] - r[1][2]) / s,
                0.25 * s,
                (r[0][1] + r[1][0]) / s,
                (r[0][2] + r[2][0]) / s,
            ]
        } else if r[1][1] > r[2][2] {
            let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
            [
                (r[0][2] - r[2][0]) / s,
                (r[0][1] + r[1][0]) / s,
                0.25 * s,
                (r[1][2] + r[2][1]) / s,
            ]
        } else {
            let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
            [
                (r[1][0] - r[0][1]) / s,
                (r[0][2] + r[2][0]) / s,
                (r[1][2] + r[2][1]) / s,
                0.25 * s,
            ]
        };
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        q.map(|v| v / n)
    }
}

/// The fixed transform of DH link `i` (0-based) before its joint rotation: `RotX(alpha) *
/// TransX(a) * RotZ(theta_offset)`, then `TransZ(d)` after the joint (see [`link`]).
pub fn link(i: usize, q: f64) -> Pose {
    let a = Pose::rot_x(DH_ALPHA[i]).mul(&Pose::trans([DH_A[i], 0.0, 0.0]));
    a.mul(&Pose::rot_z(DH_THETA[i] + q))
        .mul(&Pose::trans([0.0, 0.0, DH_D[i]]))
}

/// Frames of links 1..6 relative to the arm base for joints `q`.
pub fn frames(q: &[f64; 6]) -> [Pose; 6] {
    let mut out = [Pose::IDENTITY; 6];
    let mut t = Pose::IDENTITY;
    for i in 0..6 {
        t = t.mul(&link(i, q[i]));
        out[i] = t;
    }
    out
}

/// Flange pose relative to the arm base.
pub fn flange(q: &[f64; 6]) -> Pose {
    frames(q)[5]
}

/// Grasp-point pose (flange moved by [`TCP_OFFSET`] along its z) relative to the base.
pub fn tcp(q: &[f64; 6]) -> Pose {
    flange(q).mul(&Pose::trans([0.0, 0.0, TCP_OFFSET]))
}

/// A grasp-point orientation pointing straight down with the fingers closing along the
/// horizontal direction at angle `yaw` (rad, from +x): flange z = -z, flange y = (cos, sin, 0).
pub fn down(yaw: f64) -> [[f64; 3]; 3] {
    let (s, c) = yaw.sin_cos();
    let y = [c, s, 0.0];
    let z = [0.0, 0.0, -1.0];
    // x = y × z
    let x = [
        y[1] * z[2] - y[2] * z[1],
        y[2] * z[0] - y[0] * z[2],
        y[0] * z[1] - y[1] * z[0],
    ];
    [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]
}

/// [`down`] tilted by `tilt` (rad) about the finger axis so that the approach direction leans
/// away from the arm's base (toward the horizontal direction `away`): the PiPER's J5 range
/// (±70°) cannot point the gripper straight down close to its base.
pub fn tilted_down(yaw: f64, tilt: f64, away: [f64; 2]) -> [[f64; 3]; 3] {
    let r0 = Pose {
        r: down(yaw),
        p: [0.0; 3],
    };
    let x0 = r0.axis(0);
    let sign = if x0[0] * away[0] + x0[1] * away[1] >= 0.0 {
        1.0
    } else {
        -1.0
    };
    let (s, c) = (sign * tilt).sin_cos();
    let ry = Pose {
        r: [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
        p: [0.0; 3],
    };
    r0.mul(&ry).r
}

#[allow(dead_code)]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Pose error (position, then rotation as a vector) from `cur` to `want`; the rotation part
/// is weighted by `w_rot` metres per radian.
fn error(cur: &Pose, want: &Pose, w_rot: f64) -> [f64; 6] {
    let mut e = [0.0; 6];
    for i in 0..3 {
        e[i] = want.p[i] - cur.p[i];
    }
    // Rotation vector of want · curᵀ (the log map; correct up to half a turn, where the
    // usual cross-product error vanishes).
    let mut re = [[0.0; 3]; 3];
    for (i, row) in re.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| want.r[i][k] * cur.r[j][k]).sum();
        }
    }
    let cos = ((re[0][0] + re[1][1] + re[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    let angle = cos.acos();
    let v = [
        re[2][1] - re[1][2],
        re[0][2] - re[2][0],
        re[1][0] - re[0][1],
    ];
    let r = if angle < 1e-6 {
        v.map(|x| 0.5 * x)
    } else if angle < PI - 1e-3 {
        let f = angle / (2.0 * angle.sin());
        v.map(|x| f * x)
    } else {
        // Near half a turn: the axis from the diagonal, signs from the largest component.
        let d = [0, 1, 2].map(|i| ((re[i][i] + 1.0) / 2.0).max(0.0).sqrt());
        let k = (0..3).max_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap_or(0);
        let mut axis = [0.0; 3];
        for i in 0..3 {
            axis[i] = if i == k {
                d[k]
            } else {
                (re[k][i] + re[i][k]) / (4.0 * d[k].max(1e-9))
            };
        }
        axis.map(|x| angle * x)
    };
    for i in 0..3 {
        e[3 + i] = w_rot * r[i];
    }
    e
}

/// Solve the 6x6 system `a x = b` (Gaussian elimination, partial pivoting).
fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> Option<[f64; 6]> {
    for c in 0..6 {
        let p = (c..6).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-12 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        for r in c + 1..6 {
            let f = a[r][c] / a[c][c];
            for k in c..6 {
                a[r][k] -= f * a[c][k];
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; 6];
    for c in (0..6).rev() {
        let s: f64 = (c + 1..6).map(|k| a[c][k] * x[k]).sum();
        x[c] = (b[c] - s) / a[c][c];
    }
    Some(x)
}

/// Joint range the IK keeps to: the documented limits shrunk by a margin (the rig's safety
/// filter keeps 0.02 rad).
pub fn ik_limits() -> [(f64, f64); 6] {
    PIPER_JOINT_LIMITS.map(|(lo, hi)| (lo + 0.04, hi - 0.04))
}

/// Result of [`ik`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    /// Joint angles, rad.
    pub q: [f64; 6],
    /// Remaining position error, m.
    pub pos_err: f64,
    /// Remaining orientation error, rad (approximately).
    pub rot_err: f64,
}

/// Inverse kinematics of the grasp point: joints near `seed` that put [`tcp`] at `want`
/// (relative to the base), by damped least squares on a numeric Jacobian, clamped to
/// [`ik_limits`]. Always returns the best joints found; check the errors.
pub fn ik(want: &Pose, seed: &[f64; 6], iterations: usize) -> IkSolution {
    let lim = ik_limits();
    let mut q = *seed;
    for (v, (lo, hi)) in q.iter_mut().zip(lim) {
        *v = v.clamp(lo, hi);
    }
    let w_rot = 0.15;
    let lambda2 = 1e-4;
    let mut cur = tcp(&q);
    let mut e = error(&cur, want, w_rot);
    for _ in 0..iterations {
        let n2: f64 = e.iter().map(|v| v * v).sum();
        if n2 < 1e-12 {
            break;
        }
        let h = 1e-6;
        let mut jac = [[0.0; 6]; 6]; // jac[row][joint]
        for j in 0..6 {
            let mut qh = q;
            qh[j] += h;
            let eh = error(&tcp(&qh), want, w_rot);
            for r in 0..6 {
                jac[r][j] = (e[r] - eh[r]) / h;
            }
        }
        // dq = J^T (J J^T + λ² I)^-1 e
        let mut jjt = [[0.0; 6]; 6];
        for r in 0..6 {
            for c in 0..6 {
                jjt[r][c] = (0..6).map(|k| jac[r][k] * jac[c][k]).sum();
            }
            jjt[r][r] += lambda2;
        }
        let Some(y) = solve6(jjt, e) else { break };
        let mut dq = [0.0; 6];
        for (j, d) in dq.iter_mut().enumerate() {
            *d = (0..6).map(|r| jac[r][j] * y[r]).sum();
        }
        let n = dq.iter().map(|v| v * v).sum::<f64>().sqrt();
        let scale = if n > 0.3 { 0.3 / n } else { 1.0 };
        for j in 0..6 {
            q[j] = (q[j] + dq[j] * scale).clamp(lim[j].0, lim[j].1);
        }
        cur = tcp(&q);
        e = error(&cur, want, w_rot);
    }
    let pos_err = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
    let rot_err = (e[3] * e[3] + e[4] * e[4] + e[5] * e[5]).sqrt() / w_rot;
    IkSolution {
        q,
        pos_err,
        rot_err,
    }
}

impl IkSolution {
    /// Position within 1 mm and orientation within about 1°.
    pub fn ok(&self) -> bool {
        self.pos_err < 1e-3 && self.rot_err < 0.02
    }
}

/// [`ik`] from `seed`, and if that does not converge, from canonical seeds pointing the arm at
/// the target; the best solution found.
pub fn ik_robust(want: &Pose, seed: &[f64; 6]) -> IkSolution {
    let first = ik(want, seed, 60);
    if first.ok() {
        return first;
    }
    let yaw = want.p[1].atan2(want.p[0]);
    let mut best = first;
    for s in [
        [yaw, 1.2, -1.0, 0.0, 0.8, 0.0],
        [yaw, 1.6, -1.6, 0.0, 1.0, 1.0],
        [yaw, 0.9, -0.6, 0.0, 0.6, -1.0],
    ] {
        let r = ik(want, &s, 200);
        if r.ok() {
            return r;
        }
        if r.pos_err + 0.1 * r.rot_err < best.pos_err + 0.1 * best.rot_err {
            best = r;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flange_matches_robot_kinematics() {
        // robot::kinematics::forward is piper_sdk's FK, checked there against the SDK.
        for q in [
            [0.0; 6],
            [0.3, 1.0, -1.2, 0.4, -0.5, 0.9],
            [-1.0, 2.0, -0.4, -1.2, 1.0, -1.5],
        ] {
            let f = flange(&q);
            let (p, rpy) = robot::kinematics::forward(&q);
            for i in 0..3 {
                assert!((f.p[i] - p[i]).abs() < 1e-9, "{q:?}: {:?} vs {p:?}", f.p);
            }
            // R = Rz(rz) Ry(ry) Rx(rx)
            let (sx, cx) = rpy[0].sin_cos();
            let (sy, cy) = rpy[1].sin_cos();
            let (sz, cz) = rpy[2].sin_cos();
            let r = [
                [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
                [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
                [-sy, cy * sx, cy * cx],
            ];
            for i in 0..3 {
                for j in 0..3 {
                    assert!((f.r[i][j] - r[i][j]).abs() < 1e-9, "{q:?}");
                }
            }
        }
    }

    #[test]
    fn ik_reaches_top_down_grasps_over_the_workspace() {
        let mut seed = [0.0, 1.2, -1.0, 0.0, 0.8, 0.0];
        // The task workspace relative to either base (see the scene layout).
        for x in [0.25, 0.32, 0.4, 0.45] {
            for y in [-0.3f64, -0.1, 0.0, 0.1, 0.3] {
                for (k, z) in [0.03, 0.09, 0.15].into_iter().enumerate() {
                    // Fingers closing across the reach direction, give or take 0.4 rad.
                    let yaw = y.atan2(x) + PI / 2.0 + 0.4 * (k as f64 - 1.0);
                    let mut s = None;
                    for tilt in [0.0, 0.3, 0.6] {
                        let want = Pose {
                            r: tilted_down(yaw, tilt, [x, y]),
                            p: [x, y, z],
                        };
                        let r = ik_robust(&want, &seed);
                        if r.ok() {
                            s = Some((r, want));
                            break;
                        }
                    }
                    let Some((s, want)) = s else {
                        panic!("{x} {y} {z}: no tilt reaches it");
                    };
                    let got = tcp(&s.q);
                    for i in 0..3 {
                        assert!((got.p[i] - want.p[i]).abs() < 1e-3);
                    }
                    for i in 0..3 {
                        for j in 0..3 {
                            assert!((got.r[i][j] - want.r[i][j]).abs() < 0.03, "{x} {y} {z}");
                        }
                    }
                    for (v, (lo, hi)) in s.q.iter().zip(PIPER_JOINT_LIMITS) {
                        assert!((lo..=hi).contains(v));
                    }
                    seed = s.q;
                }
            }
        }
    }

    #[test]
    fn quaternion_of_a_rotation_about_z() {
        let q = Pose::rot_z(1.0).quat();
        assert!((q[0] - 0.5f64.cos()).abs() < 1e-12 && (q[3] - 0.5f64.sin()).abs() < 1e-12);
    }
}
