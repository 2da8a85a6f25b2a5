//! The manifest's sampling distribution `p(k+1)` as a sampler: every training example has the
//! manifest's per-example weight (`lambda_mix / N_old` for `D(k)`, `(1 - lambda_mix) / N_new`
//! for `ΔD(k)`), and each draw picks example `i` with probability `w_i / sum(w)`, with
//! replacement (PyTorch's `WeightedRandomSampler(weights, replacement=True)`).
//!
//! Bits come from ChaCha8 seeded by the training seed (portable, so a seed gives the same
//! batches on every machine); a draw is one 53-bit uniform `u` in `[0, 1)` and the first
//! example whose cumulative weight exceeds `u * total` (binary search).

use rand_chacha::rand_core::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A seeded weighted sampler with replacement.
#[derive(Clone, Debug)]
pub struct WeightedSampler {
    cumulative: Vec<f64>,
    rng: ChaCha8Rng,
}

impl WeightedSampler {
    /// A sampler over `weights` (non-negative, finite, not all zero), seeded by `seed`.
    pub fn new(weights: &[f64], seed: u64) -> Result<WeightedSampler, String> {
        if let Some(i) = weights.iter().position(|w| !(w.is_finite() && *w >= 0.0)) {
            return Err(format!(
                "sampling weight {i} is {} (weights must be finite and >= 0)",
                weights[i]
            ));
        }
        let mut total = 0.0;
        let cumulative: Vec<f64> = weights
            .iter()
            .map(|w| {
                total += w;
                total
            })
            .collect();
        if total <= 0.0 {
            return Err("every sampling weight is zero".into());
        }
        Ok(WeightedSampler {
            cumulative,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// Number of examples.
    pub fn len(&self) -> usize {
        self.cumulative.len()
    }

    /// Whether there are no examples (never true for a constructed sampler).
    pub fn is_empty(&self) -> bool {
        self.cumulative.is_empty()
    }

    /// One draw: an example index.
    pub fn draw(&mut self) -> usize {
        let total = *self.cumulative.last().expect("non-empty");
        let u = (self.rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
        let x = u * total;
        // First index whose cumulative weight exceeds x; zero-weight examples are never picked
        // (their cumulative weight equals the previous one's).
        self.cumulative
            .partition_point(|&c| c <= x)
            .min(self.cumulative.len() - 1)
    }

    /// `n` draws.
    pub fn draw_n(&mut self, n: usize) -> Vec<usize> {
        (0..n).map(|_| self.draw()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_weights_are_never_drawn_and_bad_weights_refused() {
        let mut s = WeightedSampler::new(&[0.0, 1.0, 0.0, 3.0, 0.0], 1).unwrap();
        let mut counts = [0usize; 5];
        for _ in 0..20_000 {
            counts[s.draw()] += 1;
        }
        assert_eq!((counts[0], counts[2], counts[4]), (0, 0, 0), "{counts:?}");
        // 1 : 3 within 4 standard deviations of the binomial (sd = sqrt(n p q) ~ 61).
        assert!(
            (counts[3] as f64 - 15_000.0).abs() < 4.0 * 61.3,
            "{counts:?}"
        );
        assert!(WeightedSampler::new(&[0.0, 0.0], 0).is_err());
        assert!(WeightedSampler::new(&[1.0, f64::NAN], 0)
            .unwrap_err()
            .contains("weight 1"));
        assert!(WeightedSampler::new(&[1.0, -1.0], 0).is_err());
    }

    #[test]
    fn a_seed_reproduces_the_draws() {
        let w = [0.2, 0.5, 0.3];
        let a = WeightedSampler::new(&w, 9).unwrap().draw_n(100);
        let b = WeightedSampler::new(&w, 9).unwrap().draw_n(100);
        let c = WeightedSampler::new(&w, 10).unwrap().draw_n(100);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
