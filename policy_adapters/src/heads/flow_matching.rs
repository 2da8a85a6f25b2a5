//! Flow Matching (Lipman et al. 2023; the action expert of pi0-style policies): the chunk is
//! transported from Gaussian noise at `t = 0` to actions at `t = 1` by integrating a learned
//! velocity field `v(x, t | cond)` with a fixed number of steps of size `1 / N`.
//!
//! Networks: `encoder` (see [`super::encoder`]) and `velocity`, with inputs `sample`
//! `[1, H, A]`, `time` `[1]` f32 (`t * time_scale`), `cond` `[1, cond_dim]` (in that order), and
//! output `velocity` `[1, H, A]`.
//!
//! Integrators, with `h = 1 / N` and `t_k = k h`:
//! - Euler: `x += h v(x, t_k)`;
//! - midpoint: `x += h v(x + h/2 v(x, t_k), t_k + h/2)`;
//! - Heun: `x_e = x + h v1`, `x += h/2 (v1 + v(x_e, t_k + h))` with `v1 = v(x, t_k)`.
//!
//! Noise: one `H * A` draw per proposal, for `x(0)`.

use serde::Deserialize;

use crate::error::Result;
use crate::network::{BoundNetwork, DType, TensorData};
use crate::noise::NoiseRng;

use super::encoder::Encoder;
use super::{Head, HeadContext, HeadInput, HeadOutput};

/// The ODE integrator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Integrator {
    /// Explicit Euler: one velocity evaluation per step.
    Euler,
    /// Explicit midpoint (RK2): two evaluations per step.
    Midpoint,
    /// Heun (trapezoidal RK2): two evaluations per step.
    Heun,
}

fn d_time_scale() -> f32 {
    1.0
}

/// `[sampler]` settings.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FlowSettings {
    integrator: Integrator,
    num_steps: usize,
    cond_dim: usize,
    #[serde(default = "d_time_scale")]
    time_scale: f32,
    #[serde(default)]
    seed: u64,
}

/// The Flow Matching head.
#[derive(Debug)]
pub struct FlowMatching {
    encoder: Encoder,
    velocity: BoundNetwork,
    integrator: Integrator,
    num_steps: usize,
    time_scale: f32,
    seed: u64,
    rng: NoiseRng,
    x: Vec<f32>,
    probe: Vec<f32>,
    v1: Vec<f32>,
    v2: Vec<f32>,
}

impl FlowMatching {
    fn velocity(
        net: &mut BoundNetwork,
        x: &[f32],
        t: f32,
        cond: &[f32],
        out: &mut Vec<f32>,
    ) -> Result<()> {
        net.run(
            &[
                TensorData::F32(x),
                TensorData::F32(&[t]),
                TensorData::F32(cond),
            ],
            &mut [out],
        )
    }
}

impl Head for FlowMatching {
    fn build(ctx: &mut HeadContext<'_>) -> Result<FlowMatching> {
        let s: FlowSettings = ctx.sampler()?;
        if s.num_steps == 0 {
            return Err(ctx.invalid_sampler("num_steps", "must be positive"));
        }
        if !(s.time_scale.is_finite() && s.time_scale > 0.0) {
            return Err(ctx.invalid_sampler("time_scale", "must be positive and finite"));
        }
        if s.cond_dim == 0 {
            return Err(ctx.invalid_sampler("cond_dim", "must be positive"));
        }
        let encoder = Encoder::build(ctx, s.cond_dim)?;
        let chunk = ctx.chunk_shape();
        let velocity = ctx.network(
            "velocity",
            &[
                ("sample", DType::F32, chunk.clone()),
                ("time", DType::F32, vec![1]),
                ("cond", DType::F32, vec![1, s.cond_dim]),
            ],
            &[("velocity", chunk.clone())],
        )?;
        let len = chunk.iter().product();
        Ok(FlowMatching {
            encoder,
            velocity,
            integrator: s.integrator,
            num_steps: s.num_steps,
            time_scale: s.time_scale,
            seed: s.seed,
            rng: NoiseRng::new(s.seed),
            x: vec![0.0; len],
            probe: vec![0.0; len],
            v1: Vec::with_capacity(len),
            v2: Vec::with_capacity(len),
        })
    }

    fn embed(&mut self, input: HeadInput<'_>, out: &mut HeadOutput) -> Result<()> {
        self.encoder.run(input, &mut out.embeddings)
    }

    fn propose(&mut self, input: HeadInput<'_>, out: &mut HeadOutput) -> Result<()> {
        self.encoder.run(input, &mut out.embeddings)?;
        let cond = &self.encoder.cond;
        self.rng.fill_standard_normal(&mut self.x);
        let h = 1.0 / self.num_steps as f32;
        let scale = self.time_scale;
        for k in 0..self.num_steps {
            let t = k as f32 * h;
            Self::velocity(&mut self.velocity, &self.x, t * scale, cond, &mut self.v1)?;
            match self.integrator {
                Integrator::Euler => {
                    for (x, v) in self.x.iter_mut().zip(&self.v1) {
                        *x += h * v;
                    }
                }
                Integrator::Midpoint => {
                    for ((p, x), v) in self.probe.iter_mut().zip(&self.x).zip(&self.v1) {
                        *p = x + 0.5 * h * v;
                    }
                    let tm = (t + 0.5 * h) * scale;
                    Self::velocity(&mut self.velocity, &self.probe, tm, cond, &mut self.v2)?;
                    for (x, v) in self.x.iter_mut().zip(&self.v2) {
                        *x += h * v;
                    }
                }
                Integrator::Heun => {
                    for ((p, x), v) in self.probe.iter_mut().zip(&self.x).zip(&self.v1) {
                        *p = x + h * v;
                    }
                    let te = (t + h) * scale;
                    Self::velocity(&mut self.velocity, &self.probe, te, cond, &mut self.v2)?;
                    for ((x, a), b) in self.x.iter_mut().zip(&self.v1).zip(&self.v2) {
                        *x += 0.5 * h * (a + b);
                    }
                }
            }
        }
        out.actions.clear();
        out.actions.extend_from_slice(&self.x);
        Ok(())
    }

    fn reseed(&mut self, seed: Option<u64>) {
        self.rng = NoiseRng::new(seed.unwrap_or(self.seed));
    }

    fn reseed_episode(&mut self, seed: Option<u64>, episode: u64) {
        let base = seed.unwrap_or(self.seed);
        self.rng = NoiseRng::new(crate::noise::episode_seed(base, episode));
    }

    fn describe(&self) -> String {
        let name = match self.integrator {
            Integrator::Euler => "euler",
            Integrator::Midpoint => "midpoint",
            Integrator::Heun => "heun",
        };
        format!("flow_matching {name} {} steps", self.num_steps)
    }
}
