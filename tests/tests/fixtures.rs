//! Shared fixtures: those of the crate's library (Python, data sets, the SPEC reference and
//! comparisons with it), and random test parameters.

pub use integration_tests::*;

/// A small deterministic generator for test parameters.
pub struct Lcg(pub u64);

impl Lcg {
    /// Uniform in `lo..=hi`.
    pub fn range(&mut self, lo: u64, hi: u64) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        lo + (self.0 >> 33) % (hi - lo + 1)
    }
}
