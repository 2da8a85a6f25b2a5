//! Synthetic trajectories and queries for tests and benchmarks.
//!
//! The generator mimics the structure that matters to retrieval: each trajectory walks
//! smoothly through a shared set of task phases, so consecutive steps are similar, different
//! trajectories pass through similar states, and the views of one step are correlated.

use crate::trajectory::{Trajectory, TrajectoryMeta};

/// A small, fast, seedable generator (SplitMix64); not for cryptography.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `[-1, 1)`.
    pub fn symmetric(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    /// Uniform in `[0, n)`.
    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n.max(1)
    }
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct Spec {
    /// Number of trajectories.
    pub trajectories: usize,
    /// Steps per trajectory (each gets `steps - jitter ..= steps`).
    pub steps: usize,
    /// Random reduction of each trajectory's length.
    pub jitter: usize,
    /// `C`.
    pub views: usize,
    /// `D`.
    pub dim: usize,
    /// `A`.
    pub action_dim: usize,
    /// Proposal horizon `H'` (0: no proposals).
    pub horizon: usize,
    /// Noise relative to the phase signal (0: trajectories coincide).
    pub noise: f32,
    /// Repeat each step this many times (exact duplicate embeddings, to exercise ties).
    pub repeat: usize,
    /// Seed.
    pub seed: u64,
}

impl Default for Spec {
    fn default() -> Self {
        Self {
            trajectories: 4,
            steps: 60,
            jitter: 0,
            views: 3,
            dim: 32,
            action_dim: 14,
            horizon: 0,
            noise: 0.3,
            repeat: 1,
            seed: 1,
        }
    }
}

/// Generates trajectories named `traj_0000`, `traj_0001`, ...
pub fn trajectories(spec: &Spec) -> Vec<Trajectory> {
    (0..spec.trajectories)
        .map(|i| trajectory(spec, i))
        .collect()
}

/// Generates trajectory `i` of a spec (trajectories are independent, so this streams).
pub fn trajectory(spec: &Spec, i: usize) -> Trajectory {
    let (c, d, a) = (spec.views, spec.dim, spec.action_dim);
    // Phase anchors shared by all trajectories of a seed.
    let mut anchor_rng = Rng::new(spec.seed);
    let phases = 8;
    let anchors: Vec<f32> = (0..phases * c * d)
        .map(|_| anchor_rng.symmetric())
        .collect();
    let mut rng = Rng::new(spec.seed.wrapping_mul(1_000_003).wrapping_add(i as u64 + 1));
    let base_steps = spec.steps - rng.below(spec.jitter as u64 + 1) as usize;
    let steps = base_steps * spec.repeat.max(1);
    let mut embeddings = Vec::with_capacity(steps * c * d);
    let mut actions = Vec::with_capacity(steps * a);
    let offset = rng.symmetric() * 0.5;
    for t in 0..base_steps {
        let phase = (t as f32 / base_steps.max(1) as f32) * (phases - 1) as f32;
        let p0 = (phase.floor() as usize).min(phases - 2);
        let w = phase - p0 as f32;
        let mut step = Vec::with_capacity(c * d);
        for k in 0..c * d {
            let sig = anchors[p0 * c * d + k] * (1.0 - w) + anchors[(p0 + 1) * c * d + k] * w;
            step.push(sig + spec.noise * rng.symmetric());
        }
        let mut act = Vec::with_capacity(a);
        for j in 0..a {
            act.push((phase * 0.4 + j as f32 * 0.7).sin() + offset + 0.05 * rng.symmetric());
        }
        for _ in 0..spec.repeat.max(1) {
            embeddings.extend_from_slice(&step);
            actions.extend_from_slice(&act);
        }
    }
    let proposals = (spec.horizon > 0).then(|| {
        let h = spec.horizon;
        let mut p = Vec::with_capacity(steps * h * a);
        for t in 0..steps {
            for s in 0..h {
                let src = (t + s).min(steps - 1);
                for j in 0..a {
                    p.push(actions[src * a + j] + 0.05 * rng.symmetric());
                }
            }
        }
        (h, p)
    });
    Trajectory::from_parts(
        &format!("traj_{i:04}"),
        TrajectoryMeta::default(),
        steps,
        c,
        d,
        a,
        embeddings,
        Some(actions),
        proposals,
    )
    .expect("synthetic trajectories are valid")
}

/// `n` random L2-normalised queries, `[n][C][D]`, in f32 and f64.
pub fn unit_queries(n: usize, views: usize, dim: usize, seed: u64) -> (Vec<f32>, Vec<f64>) {
    let mut rng = Rng::new(seed);
    let mut q32 = Vec::with_capacity(n * views * dim);
    let mut q64 = Vec::with_capacity(n * views * dim);
    for _ in 0..n * views {
        let v: Vec<f64> = (0..dim).map(|_| rng.symmetric() as f64).collect();
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        for x in v {
            q64.push(x / norm);
            q32.push((x / norm) as f32);
        }
    }
    (q32, q64)
}

/// Embeddings shaped like a CNN's pooled features along demonstrations, `[steps][C][D]`
/// (not normalised): the "realistic" data of the retrieval benchmarks, where the
/// neighbour structure of real memories matters (pruning).
///
/// Pooled ReLU features are all non-negative and share a large common component, so any two
/// frames of a task are similar (cosine ~0.8), frames of the same phase in another
/// demonstration more so (~0.96) and consecutive frames most (~0.99). The generator builds
/// each view as `max(0, mu + phase(t) + scene + noise)`: `mu` in `[0.5, 1.5]` per component
/// (shared by the seed), `phase(t)` the linear interpolation between 12 anchors of
/// amplitude 0.9 along the trajectory (shared by the seed), `scene` a per-trajectory offset
/// of amplitude 0.35 (lighting, object placement) and `noise` per step of amplitude 0.15, each
/// uniform. `trajectory` selects the scene and noise; the same arguments give the same values.
pub fn pooled_features(
    seed: u64,
    views: usize,
    dim: usize,
    trajectory: u64,
    steps: usize,
) -> Vec<f32> {
    const ANCHORS: usize = 12;
    let cd = views * dim;
    let mut shared = Rng::new(seed ^ 0x9E37_79B9_7F4A_7C15);
    let mu: Vec<f32> = (0..cd).map(|_| 1.0 + 0.5 * shared.symmetric()).collect();
    let anchors: Vec<f32> = (0..ANCHORS * cd)
        .map(|_| 0.9 * shared.symmetric())
        .collect();
    let mut rng = Rng::new(seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ trajectory.wrapping_add(1));
    let scene: Vec<f32> = (0..cd).map(|_| 0.35 * rng.symmetric()).collect();
    let mut out = Vec::with_capacity(steps * cd);
    for t in 0..steps {
        let phase = t as f32 / (steps.max(2) - 1) as f32 * (ANCHORS - 1) as f32;
        let p0 = (phase.floor() as usize).min(ANCHORS - 2);
        let w = phase - p0 as f32;
        for k in 0..cd {
            let a = anchors[p0 * cd + k] * (1.0 - w) + anchors[(p0 + 1) * cd + k] * w;
            out.push((mu[k] + a + scene[k] + 0.15 * rng.symmetric()).max(0.0));
        }
    }
    out
}
