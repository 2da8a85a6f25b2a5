//! Seeded Gaussian noise for the sampling heads: one stream per adapter, so that a given seed
//! and call sequence reproduce the same chunks on every machine and runtime.
//!
//! ChaCha8 supplies the bits (portable and reproducible across platforms); the Box-Muller
//! transform turns each pair of uniforms into a pair of standard normals. A fill of `n` values
//! draws `ceil(n / 2)` pairs and drops the spare of an odd `n`, so the stream position depends
//! only on the sequence of fill lengths.

use rand_chacha::rand_core::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The seed of episode `episode`'s noise stream for an adapter seeded with `seed`: SplitMix64's
/// finaliser of `seed + (episode + 1) * golden`, so neighbouring episodes (and seeds) get
/// unrelated streams, and no episode's stream is the plain `seed` stream.
pub fn episode_seed(seed: u64, episode: u64) -> u64 {
    let mut z = seed.wrapping_add(episode.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A reproducible stream of standard normal f32 values.
#[derive(Clone, Debug)]
pub struct NoiseRng {
    rng: ChaCha8Rng,
}

impl NoiseRng {
    /// A stream starting from `seed`.
    pub fn new(seed: u64) -> NoiseRng {
        NoiseRng {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// A uniform f64 in `[0, 1)` with 53 random bits.
    fn uniform(&mut self) -> f64 {
        (self.rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Fills `out` with independent `N(0, 1)` draws.
    pub fn fill_standard_normal(&mut self, out: &mut [f32]) {
        for pair in out.chunks_mut(2) {
            // 1 - u lies in (0, 1], so the logarithm is finite.
            let r = (-2.0 * (1.0 - self.uniform()).ln()).sqrt();
            let theta = std::f64::consts::TAU * self.uniform();
            pair[0] = (r * theta.cos()) as f32;
            if let Some(second) = pair.get_mut(1) {
                *second = (r * theta.sin()) as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream() {
        let (mut a, mut b) = (NoiseRng::new(7), NoiseRng::new(7));
        let (mut x, mut y) = (vec![0.0; 33], vec![0.0; 33]);
        a.fill_standard_normal(&mut x);
        b.fill_standard_normal(&mut y);
        assert_eq!(x, y);
        let mut c = NoiseRng::new(8);
        c.fill_standard_normal(&mut y);
        assert_ne!(x, y);
    }

    #[test]
    fn episode_seeds_are_splitmix64() {
        // SplitMix64 from state 0: its first output is 0xE220A8397B1DCDAF (Steele et al.'s
        // reference sequence), the seed of episode 0 of seed 0; episode 1 is its second.
        assert_eq!(episode_seed(0, 0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(episode_seed(0, 1), 0x6E78_9E6A_A1B9_65F4);
        assert_ne!(episode_seed(1, 0), episode_seed(0, 0));
    }

    #[test]
    fn moments_are_standard_normal() {
        let mut rng = NoiseRng::new(1);
        let mut x = vec![0.0f32; 200_000];
        rng.fill_standard_normal(&mut x);
        let n = x.len() as f64;
        let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = x
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / n;
        let kurt = x
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(4))
            .sum::<f64>()
            / n
            / var.powi(2);
        // Standard errors: mean ~0.0022, variance ~0.0032, kurtosis ~0.011.
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.015, "variance {var}");
        assert!((kurt - 3.0).abs() < 0.06, "kurtosis {kurt}");
    }
}
