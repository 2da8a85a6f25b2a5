//! PiPER forward kinematics (modified DH, the table piper_sdk uses for firmware >= S-V1.6-3,
//! `dh_is_offset = 1`), used by the simulated arm to report its end pose (0x2A2..0x2A4) as the
//! firmware does.

use std::f64::consts::PI;

const A: [f64; 6] = [0.0, 0.0, 285.03, -21.98, 0.0, 0.0];
const ALPHA: [f64; 6] = [0.0, -PI / 2.0, 0.0, PI / 2.0, -PI / 2.0, PI / 2.0];
const THETA: [f64; 6] = [
    0.0,
    -PI * 172.22 / 180.0,
    -102.78 / 180.0 * PI,
    0.0,
    0.0,
    0.0,
];
const D: [f64; 6] = [123.0, 0.0, 0.0, 250.75, 0.0, 91.0];

type M4 = [[f64; 4]; 4];

fn link(alpha: f64, a: f64, theta: f64, d: f64) -> M4 {
    let (sa, ca) = alpha.sin_cos();
    let (st, ct) = theta.sin_cos();
    [
        [ct, -st, 0.0, a],
        [st * ca, ct * ca, -sa, -sa * d],
        [st * sa, ct * sa, ca, ca * d],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

fn mul(x: &M4, y: &M4) -> M4 {
    let mut o = [[0.0; 4]; 4];
    for (i, row) in o.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| x[i][k] * y[k][j]).sum();
        }
    }
    o
}

/// Flange pose for joint angles `q` (rad): `[x, y, z]` in metres and `[rx, ry, rz]` in radians
/// (extrinsic XYZ, `R = Rz(rz) Ry(ry) Rx(rx)`).
pub fn forward(q: &[f64; 6]) -> ([f64; 3], [f64; 3]) {
    let mut t = link(ALPHA[0], A[0], q[0] + THETA[0], D[0]);
    for i in 1..6 {
        t = mul(&t, &link(ALPHA[i], A[i], q[i] + THETA[i], D[i]));
    }
    let pos = [t[0][3] / 1000.0, t[1][3] / 1000.0, t[2][3] / 1000.0];
    let r20 = t[2][0];
    let rpy = if r20 < -1.0 + 1e-4 {
        [t[0][1].atan2(t[1][1]), PI / 2.0, 0.0]
    } else if r20 > 1.0 - 1e-4 {
        [-t[0][1].atan2(t[1][1]), -PI / 2.0, 0.0]
    } else {
        let b = (-r20).atan2((t[0][0] * t[0][0] + t[1][0] * t[1][0]).sqrt());
        let c = b.cos();
        [
            (t[2][1] / c).atan2(t[2][2] / c),
            b,
            (t[1][0] / c).atan2(t[0][0] / c),
        ]
    };
    (pos, rpy)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_pose_is_piper_sdks_init_pos() {
        // piper_sdk's C_PiperForwardKinematics(dh_is_offset=1).init_pos:
        // [56.128 mm, 0, 213.266 mm, 0°, 85°, 0°].
        let (p, r) = forward(&[0.0; 6]);
        assert!((p[0] - 0.056128).abs() < 1e-6, "{p:?}");
        assert!(p[1].abs() < 1e-9);
        assert!((p[2] - 0.213266).abs() < 1e-6, "{p:?}");
        assert!(r[0].abs() < 1e-9 && r[2].abs() < 1e-9);
        assert!((r[1] - 85f64.to_radians()).abs() < 1e-9, "{r:?}");
    }
}
