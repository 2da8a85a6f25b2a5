//! Diffusion noise schedules and the DDPM / DDIM reverse steps, as Diffusion Policy runs them
//! through `diffusers`' `DDPMScheduler` and `DDIMScheduler` (the same beta schedules, timestep
//! spacings, prediction types, clipping and variance choices, with the same defaults).
//!
//! Coefficients are computed in f64 and applied to f32 samples.

use serde::Deserialize;

/// How `beta_t` grows over the `T` training timesteps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// `linspace(beta_start, beta_end, T)`.
    Linear,
    /// `linspace(sqrt(beta_start), sqrt(beta_end), T)^2`.
    ScaledLinear,
    /// The cosine schedule of Nichol and Dhariwal (GLIDE), `beta` capped at 0.999: Diffusion
    /// Policy's default.
    #[serde(rename = "squaredcos_cap_v2")]
    SquaredcosCapV2,
    /// GeoDiff's `sigmoid(linspace(-6, 6, T)) * (beta_end - beta_start) + beta_start`.
    Sigmoid,
}

/// What the denoiser predicts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    /// The added noise `epsilon` (Diffusion Policy's default).
    Epsilon,
    /// The clean sample `x_0` directly.
    Sample,
    /// The velocity `v = sqrt(alpha_bar) * eps - sqrt(1 - alpha_bar) * x_0`.
    VPrediction,
}

/// How inference timesteps are spread over the training timesteps (`diffusers`'
/// `timestep_spacing`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimestepSpacing {
    /// `arange(0, n) * (T // n) + steps_offset`, descending (the default).
    Leading,
    /// `round(arange(T, 0, -T / n)) - 1`.
    Trailing,
    /// `round(linspace(0, T - 1, n))`, descending.
    Linspace,
}

/// DDPM's posterior variance choice (`variance_type`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VarianceType {
    /// `beta~_t = (1 - alpha_bar_prev) / (1 - alpha_bar_t) * beta_t` (the default).
    FixedSmall,
    /// Same variance as `fixed_small`, taken through a log (kept for config compatibility).
    FixedSmallLog,
    /// `beta_t`.
    FixedLarge,
}

/// The cumulative products `alpha_bar_t = prod_{s<=t} (1 - beta_s)` for `t` in `0..T`.
pub fn alphas_cumprod(
    schedule: BetaSchedule,
    t_train: usize,
    beta_start: f64,
    beta_end: f64,
) -> Vec<f64> {
    let n = t_train;
    let lin = |a: f64, b: f64, i: usize| {
        if n == 1 {
            a
        } else {
            a + (b - a) * i as f64 / (n - 1) as f64
        }
    };
    let betas: Vec<f64> = match schedule {
        BetaSchedule::Linear => (0..n).map(|i| lin(beta_start, beta_end, i)).collect(),
        BetaSchedule::ScaledLinear => (0..n)
            .map(|i| lin(beta_start.sqrt(), beta_end.sqrt(), i).powi(2))
            .collect(),
        BetaSchedule::SquaredcosCapV2 => {
            let alpha_bar = |t: f64| {
                ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                    .cos()
                    .powi(2)
            };
            (0..n)
                .map(|i| {
                    let t1 = i as f64 / n as f64;
                    let t2 = (i + 1) as f64 / n as f64;
                    (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999)
                })
                .collect()
        }
        BetaSchedule::Sigmoid => (0..n)
            .map(|i| {
                let x = lin(-6.0, 6.0, i);
                1.0 / (1.0 + (-x).exp()) * (beta_end - beta_start) + beta_start
            })
            .collect(),
    };
    let mut acc = 1.0;
    betas
        .iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc
        })
        .collect()
}

/// The descending inference timesteps for `n` steps over `t_train` training steps.
pub fn inference_timesteps(
    spacing: TimestepSpacing,
    t_train: usize,
    n: usize,
    steps_offset: usize,
) -> Vec<usize> {
    match spacing {
        TimestepSpacing::Leading => {
            let ratio = t_train / n;
            (0..n).rev().map(|i| i * ratio + steps_offset).collect()
        }
        TimestepSpacing::Trailing => {
            let ratio = t_train as f64 / n as f64;
            // numpy's arange(T, 0, -ratio): start + i * step while above the stop.
            (0..)
                .map(|i| t_train as f64 - i as f64 * ratio)
                .take_while(|&x| x > 0.0)
                .map(|x| (round_half_even(x) as usize).saturating_sub(1))
                .collect()
        }
        TimestepSpacing::Linspace => (0..n)
            .rev()
            .map(|i| {
                let x = if n == 1 {
                    0.0
                } else {
                    (t_train - 1) as f64 * i as f64 / (n - 1) as f64
                };
                round_half_even(x) as usize
            })
            .collect(),
    }
}

/// numpy's `round`: halves go to the even neighbour.
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 && r % 2.0 != 0.0 {
        r - x.signum()
    } else {
        r
    }
}

/// `x_0` and `epsilon` implied by one model output, per prediction type.
#[inline]
fn split(prediction: PredictionType, x: f32, out: f32, sqrt_ab: f64, sqrt_1mab: f64) -> (f64, f64) {
    let (x, out) = (f64::from(x), f64::from(out));
    match prediction {
        PredictionType::Epsilon => ((x - sqrt_1mab * out) / sqrt_ab, out),
        PredictionType::Sample => (out, (x - sqrt_ab * out) / sqrt_1mab),
        PredictionType::VPrediction => {
            (sqrt_ab * x - sqrt_1mab * out, sqrt_ab * out + sqrt_1mab * x)
        }
    }
}

/// Settings shared by both reverse steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepSettings {
    /// What the model predicts.
    pub prediction: PredictionType,
    /// Clip the predicted `x_0` to `[-range, range]`; `None` leaves it.
    pub clip: Option<f64>,
}

/// One DDPM reverse step (Ho et al. eq. 7, as `DDPMScheduler.step`), in place on `sample`.
///
/// `ab_t` and `ab_prev` are `alpha_bar` at the current and previous timestep (1 past the end).
/// `noise` is used (and must be given) when `add_noise`, i.e. when `t > 0`.
#[allow(clippy::too_many_arguments)]
pub fn ddpm_step(
    settings: StepSettings,
    variance: VarianceType,
    ab_t: f64,
    ab_prev: f64,
    model_output: &[f32],
    sample: &mut [f32],
    noise: Option<&[f32]>,
) {
    let beta_prod_t = 1.0 - ab_t;
    let beta_prod_prev = 1.0 - ab_prev;
    let current_alpha = ab_t / ab_prev;
    let current_beta = 1.0 - current_alpha;
    let c_x0 = ab_prev.sqrt() * current_beta / beta_prod_t;
    let c_xt = current_alpha.sqrt() * beta_prod_prev / beta_prod_t;
    let std = match variance {
        VarianceType::FixedSmall | VarianceType::FixedSmallLog => (beta_prod_prev / beta_prod_t
            * current_beta)
            .max(1e-20)
            .sqrt(),
        VarianceType::FixedLarge => current_beta.sqrt(),
    };
    let (sqrt_ab, sqrt_1mab) = (ab_t.sqrt(), beta_prod_t.sqrt());
    for (i, (x, &out)) in sample.iter_mut().zip(model_output).enumerate() {
        let (mut x0, _) = split(settings.prediction, *x, out, sqrt_ab, sqrt_1mab);
        if let Some(r) = settings.clip {
            x0 = x0.clamp(-r, r);
        }
        let mut prev = c_x0 * x0 + c_xt * f64::from(*x);
        if let Some(noise) = noise {
            prev += std * f64::from(noise[i]);
        }
        *x = prev as f32;
    }
}

/// One DDIM reverse step (Song et al. eq. 12, as `DDIMScheduler.step` with
/// `use_clipped_model_output=False`), in place on `sample`. `noise` is used when `eta > 0`.
pub fn ddim_step(
    settings: StepSettings,
    eta: f64,
    ab_t: f64,
    ab_prev: f64,
    model_output: &[f32],
    sample: &mut [f32],
    noise: Option<&[f32]>,
) {
    let beta_prod_t = 1.0 - ab_t;
    let beta_prod_prev = 1.0 - ab_prev;
    let variance = (beta_prod_prev / beta_prod_t) * (1.0 - ab_t / ab_prev);
    let std = eta * variance.sqrt();
    let dir = (1.0 - ab_prev - std * std).max(0.0).sqrt();
    let (sqrt_ab, sqrt_1mab) = (ab_t.sqrt(), beta_prod_t.sqrt());
    for (i, (x, &out)) in sample.iter_mut().zip(model_output).enumerate() {
        let (mut x0, eps) = split(settings.prediction, *x, out, sqrt_ab, sqrt_1mab);
        if let Some(r) = settings.clip {
            x0 = x0.clamp(-r, r);
        }
        let mut prev = ab_prev.sqrt() * x0 + dir * eps;
        if let Some(noise) = noise {
            prev += std * f64::from(noise[i]);
        }
        *x = prev as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leading_spacing_matches_diffusers() {
        assert_eq!(
            inference_timesteps(TimestepSpacing::Leading, 100, 10, 0),
            vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        );
        assert_eq!(
            inference_timesteps(TimestepSpacing::Leading, 100, 100, 0).len(),
            100
        );
    }

    #[test]
    fn trailing_and_linspace_spacing_match_numpy() {
        // np.round(np.arange(100, 0, -100 / 3)) - 1 = [99, 66, 32]
        assert_eq!(
            inference_timesteps(TimestepSpacing::Trailing, 100, 3, 0),
            vec![99, 66, 32]
        );
        // np.linspace(0, 99, 4).round()[::-1] = [99, 66, 33, 0]
        assert_eq!(
            inference_timesteps(TimestepSpacing::Linspace, 100, 4, 0),
            vec![99, 66, 33, 0]
        );
    }

    #[test]
    fn cumprod_is_decreasing_and_in_unit_interval() {
        for s in [
            BetaSchedule::Linear,
            BetaSchedule::ScaledLinear,
            BetaSchedule::SquaredcosCapV2,
            BetaSchedule::Sigmoid,
        ] {
            let ab = alphas_cumprod(s, 100, 1e-4, 0.02);
            assert!(ab.windows(2).all(|w| w[1] < w[0]), "{s:?}");
            assert!(ab.iter().all(|&a| a > 0.0 && a < 1.0), "{s:?}");
        }
    }
}
