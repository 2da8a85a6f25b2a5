//! Diffusion Policy (Chi et al. 2023): the chunk is denoised from Gaussian noise by a
//! conditional denoiser, with DDPM or DDIM reverse steps exactly as `diffusers`' schedulers take
//! them (see [`crate::schedule`]).
//!
//! Networks: `encoder` (see [`super::encoder`]) and `denoiser`, with inputs `sample`
//! `[1, H, A]`, `timestep` `[1]` (i64 by default, as Diffusion Policy's UNet takes it; f32 with
//! `timestep_dtype = "f32"`), `cond` `[1, cond_dim]` (in that order), and output `prediction`
//! `[1, H, A]` (epsilon, sample, or v, per `prediction_type`).
//!
//! Noise order, for reproducing a proposal elsewhere: one `H * A` draw for `x_T`, then one per
//! step that adds noise (DDPM: steps with `t > 0`; DDIM: every step when `eta > 0`).

use serde::Deserialize;

use crate::error::Result;
use crate::network::{BoundNetwork, DType, TensorData};
use crate::noise::NoiseRng;
use crate::schedule::{
    alphas_cumprod, ddim_step, ddpm_step, inference_timesteps, BetaSchedule, PredictionType,
    StepSettings, TimestepSpacing, VarianceType,
};

use super::encoder::Encoder;
use super::{Head, HeadContext, HeadInput, HeadOutput};

/// Which reverse process.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scheduler {
    /// Ancestral DDPM sampling (LeRobot's default).
    Ddpm,
    /// DDIM (deterministic at `eta = 0`; Diffusion Policy's real-robot default).
    Ddim,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
enum TimestepDType {
    I64,
    F32,
}

fn d_train() -> usize {
    100
}
fn d_schedule() -> BetaSchedule {
    BetaSchedule::SquaredcosCapV2
}
fn d_beta_start() -> f64 {
    1e-4
}
fn d_beta_end() -> f64 {
    0.02
}
fn d_prediction() -> PredictionType {
    PredictionType::Epsilon
}
fn d_true() -> bool {
    true
}
fn d_one() -> f64 {
    1.0
}
fn d_variance() -> VarianceType {
    VarianceType::FixedSmall
}
fn d_spacing() -> TimestepSpacing {
    TimestepSpacing::Leading
}
fn d_tdtype() -> TimestepDType {
    TimestepDType::I64
}

/// `[sampler]` settings, with `diffusers`' names and Diffusion Policy's defaults.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DiffusionSettings {
    scheduler: Scheduler,
    cond_dim: usize,
    #[serde(default = "d_train")]
    num_train_timesteps: usize,
    #[serde(default)]
    num_inference_steps: Option<usize>,
    #[serde(default = "d_schedule")]
    beta_schedule: BetaSchedule,
    #[serde(default = "d_beta_start")]
    beta_start: f64,
    #[serde(default = "d_beta_end")]
    beta_end: f64,
    #[serde(default = "d_prediction")]
    prediction_type: PredictionType,
    #[serde(default = "d_true")]
    clip_sample: bool,
    #[serde(default = "d_one")]
    clip_sample_range: f64,
    #[serde(default = "d_variance")]
    variance_type: VarianceType,
    #[serde(default)]
    eta: f64,
    #[serde(default = "d_true")]
    set_alpha_to_one: bool,
    #[serde(default)]
    steps_offset: usize,
    #[serde(default = "d_spacing")]
    timestep_spacing: TimestepSpacing,
    #[serde(default = "d_tdtype")]
    timestep_dtype: TimestepDType,
    #[serde(default)]
    seed: u64,
}

/// One precomputed reverse step.
#[derive(Clone, Copy, Debug)]
struct Step {
    t: usize,
    ab_t: f64,
    ab_prev: f64,
    noisy: bool,
}

/// The Diffusion Policy head.
#[derive(Debug)]
pub struct Diffusion {
    encoder: Encoder,
    denoiser: BoundNetwork,
    scheduler: Scheduler,
    settings: StepSettings,
    variance: VarianceType,
    eta: f64,
    steps: Vec<Step>,
    timestep_f32: bool,
    seed: u64,
    rng: NoiseRng,
    sample: Vec<f32>,
    prediction: Vec<f32>,
    noise: Vec<f32>,
}

impl Head for Diffusion {
    fn build(ctx: &mut HeadContext<'_>) -> Result<Diffusion> {
        let s: DiffusionSettings = ctx.sampler()?;
        let t_train = s.num_train_timesteps;
        if t_train == 0 {
            return Err(ctx.invalid_sampler("num_train_timesteps", "must be positive"));
        }
        let n = s.num_inference_steps.unwrap_or(t_train);
        if n == 0 || n > t_train {
            return Err(ctx.invalid_sampler(
                "num_inference_steps",
                format!("{n} must be between 1 and num_train_timesteps = {t_train}"),
            ));
        }
        if !(s.beta_start > 0.0 && s.beta_end >= s.beta_start && s.beta_end < 1.0) {
            return Err(ctx.invalid_sampler(
                "beta_start",
                format!(
                    "need 0 < beta_start <= beta_end < 1, got {} and {}",
                    s.beta_start, s.beta_end
                ),
            ));
        }
        if !(s.clip_sample_range > 0.0 && s.clip_sample_range.is_finite()) {
            return Err(ctx.invalid_sampler("clip_sample_range", "must be positive and finite"));
        }
        if !(0.0..=1.0).contains(&s.eta) {
            return Err(ctx.invalid_sampler("eta", format!("{} is outside [0, 1]", s.eta)));
        }
        if s.scheduler == Scheduler::Ddpm && s.eta != 0.0 {
            return Err(ctx.invalid_sampler("eta", "applies to DDIM only"));
        }
        if s.cond_dim == 0 {
            return Err(ctx.invalid_sampler("cond_dim", "must be positive"));
        }
        let ab = alphas_cumprod(s.beta_schedule, t_train, s.beta_start, s.beta_end);
        let ts = inference_timesteps(s.timestep_spacing, t_train, n, s.steps_offset);
        if let Some(&bad) = ts.iter().find(|&&t| t >= t_train) {
            return Err(ctx.invalid_sampler(
                "steps_offset",
                format!("makes timestep {bad}, past num_train_timesteps = {t_train}"),
            ));
        }
        let final_ab = if s.set_alpha_to_one { 1.0 } else { ab[0] };
        let steps = ts
            .iter()
            .enumerate()
            .map(|(i, &t)| match s.scheduler {
                Scheduler::Ddpm => Step {
                    t,
                    ab_t: ab[t],
                    ab_prev: ts.get(i + 1).map_or(1.0, |&p| ab[p]),
                    noisy: t > 0,
                },
                Scheduler::Ddim => {
                    let prev = t as isize - (t_train / n) as isize;
                    Step {
                        t,
                        ab_t: ab[t],
                        ab_prev: if prev >= 0 {
                            ab[prev as usize]
                        } else {
                            final_ab
                        },
                        noisy: s.eta > 0.0,
                    }
                }
            })
            .collect();
        let encoder = Encoder::build(ctx, s.cond_dim)?;
        let chunk = ctx.chunk_shape();
        let tdtype = match s.timestep_dtype {
            TimestepDType::I64 => DType::I64,
            TimestepDType::F32 => DType::F32,
        };
        let denoiser = ctx.network(
            "denoiser",
            &[
                ("sample", DType::F32, chunk.clone()),
                ("timestep", tdtype, vec![1]),
                ("cond", DType::F32, vec![1, s.cond_dim]),
            ],
            &[("prediction", chunk.clone())],
        )?;
        let len = chunk.iter().product();
        Ok(Diffusion {
            encoder,
            denoiser,
            scheduler: s.scheduler,
            settings: StepSettings {
                prediction: s.prediction_type,
                clip: s.clip_sample.then_some(s.clip_sample_range),
            },
            variance: s.variance_type,
            eta: s.eta,
            steps,
            timestep_f32: tdtype == DType::F32,
            seed: s.seed,
            rng: NoiseRng::new(s.seed),
            sample: vec![0.0; len],
            prediction: Vec::with_capacity(len),
            noise: vec![0.0; len],
        })
    }

    fn embed(&mut self, input: HeadInput<'_>, out: &mut HeadOutput) -> Result<()> {
        self.encoder.run(input, &mut out.embeddings)
    }

    fn propose(&mut self, input: HeadInput<'_>, out: &mut HeadOutput) -> Result<()> {
        self.encoder.run(input, &mut out.embeddings)?;
        self.rng.fill_standard_normal(&mut self.sample);
        for step in &self.steps {
            let t_i = [step.t as i64];
            let t_f = [step.t as f32];
            let timestep = if self.timestep_f32 {
                TensorData::F32(&t_f)
            } else {
                TensorData::I64(&t_i)
            };
            self.denoiser.run(
                &[
                    TensorData::F32(&self.sample),
                    timestep,
                    TensorData::F32(&self.encoder.cond),
                ],
                &mut [&mut self.prediction],
            )?;
            let noise = if step.noisy {
                self.rng.fill_standard_normal(&mut self.noise);
                Some(self.noise.as_slice())
            } else {
                None
            };
            match self.scheduler {
                Scheduler::Ddpm => ddpm_step(
                    self.settings,
                    self.variance,
                    step.ab_t,
                    step.ab_prev,
                    &self.prediction,
                    &mut self.sample,
                    noise,
                ),
                Scheduler::Ddim => ddim_step(
                    self.settings,
                    self.eta,
                    step.ab_t,
                    step.ab_prev,
                    &self.prediction,
                    &mut self.sample,
                    noise,
                ),
            }
        }
        out.actions.clear();
        out.actions.extend_from_slice(&self.sample);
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
        let name = match self.scheduler {
            Scheduler::Ddpm => "ddpm",
            Scheduler::Ddim => "ddim",
        };
        format!("diffusion {name} {} steps", self.steps.len())
    }
}
