//! Evaluation metrics over many episodes: success rates with 95 % Wilson score intervals (the
//! paper's main table reports success over 25 rollouts per round).

use serde::{Deserialize, Serialize};

/// The normal quantile of a two-sided 95 % interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval of `successes` in `n` trials at normal quantile `z`; `(0, 1)` for
/// `n = 0`. Unlike the normal approximation it stays inside [0, 1] and is not degenerate at 0
/// or n successes.
pub fn wilson(successes: u64, n: u64, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let n_f = n as f64;
    let p = successes.min(n) as f64 / n_f;
    let z2 = z * z;
    let denom = 1.0 + z2 / n_f;
    let centre = (p + z2 / (2.0 * n_f)) / denom;
    let half = z * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt() / denom;
    // The interval holds p; rounding can put an end a hair past it (0/3 gave a lower end of
    // 5.6e-17 above the rate 0), which consumers rightly reject.
    ((centre - half).clamp(0.0, p), (centre + half).clamp(p, 1.0))
}

/// A success rate with its 95 % Wilson interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    /// Successful episodes.
    pub successes: u64,
    /// Episodes.
    pub episodes: u64,
    /// `successes / episodes` (0 for no episodes).
    pub rate: f64,
    /// Lower end of the 95 % Wilson interval.
    pub low: f64,
    /// Upper end of the 95 % Wilson interval.
    pub high: f64,
}

impl Rate {
    /// `successes` of `episodes`.
    pub fn new(successes: u64, episodes: u64) -> Rate {
        let (low, high) = wilson(successes, episodes, Z95);
        Rate {
            successes,
            episodes,
            rate: if episodes == 0 {
                0.0
            } else {
                successes as f64 / episodes as f64
            },
            low,
            high,
        }
    }
}

impl std::fmt::Display for Rate {
    /// `"0.45 [0.26, 0.66] (9/20)"`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.2} [{:.2}, {:.2}] ({}/{})",
            self.rate, self.low, self.high, self.successes, self.episodes
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 5e-5
    }

    #[test]
    fn wilson_intervals_hold_the_rate_exactly_at_the_ends() {
        // 0 successes: the lower end is 0, not a rounding error above it (0/3 was 5.6e-17,
        // and the report refused the row); n of n: the upper end is 1.
        for n in 1..=300u64 {
            for k in 0..=n {
                let r = Rate::new(k, n);
                assert!(
                    0.0 <= r.low && r.low <= r.rate && r.rate <= r.high && r.high <= 1.0,
                    "{k}/{n}: {r:?}"
                );
            }
            assert_eq!(Rate::new(0, n).low, 0.0, "0/{n}");
            assert_eq!(Rate::new(n, n).high, 1.0, "{n}/{n}");
        }
    }

    #[test]
    fn wilson_matches_hand_computed_intervals() {
        // 5/10: centre (0.5 + z²/20) / (1 + z²/10) = 0.5; half-width
        // z sqrt(0.025 + z²/400) / (1 + z²/10) = 0.26340.
        let (lo, hi) = wilson(5, 10, Z95);
        assert!(close(lo, 0.23659) && close(hi, 0.76341), "{lo} {hi}");
        // 0/20: [0, (z²/20) / (1 + z²/20)] = [0, 0.16113].
        let (lo, hi) = wilson(0, 20, Z95);
        assert!(lo == 0.0 && close(hi, 0.16113), "{lo} {hi}");
        // 20/20 mirrors it.
        let (lo, hi) = wilson(20, 20, Z95);
        assert!(close(lo, 1.0 - 0.16113) && hi == 1.0, "{lo} {hi}");
        // 9/25 (the paper's resolution): p = 0.36, [0.20248, 0.55482].
        let (lo, hi) = wilson(9, 25, Z95);
        assert!(close(lo, 0.20248) && close(hi, 0.55482), "{lo} {hi}");
        assert_eq!(wilson(0, 0, Z95), (0.0, 1.0));
    }

    #[test]
    fn a_rate_shows_its_interval() {
        let r = Rate::new(9, 20);
        assert_eq!(r.to_string(), "0.45 [0.26, 0.66] (9/20)");
        assert_eq!(Rate::new(0, 0).rate, 0.0);
    }
}
