//! Bounded top-K selection ordered by (score descending, entry ascending).

use super::Hit;

/// The `k` best hits seen so far, kept sorted best-first.
///
/// `k` is small (16-64), so a sorted array with insertion beats a binary heap: almost every
/// candidate is rejected by one comparison against the current worst, and an accepted one
/// shifts at most `k` elements. The buffer keeps its capacity across `reset`, so reuse does
/// not allocate.
#[derive(Debug, Clone, Default)]
pub struct TopK {
    k: usize,
    hits: Vec<Hit>,
}

impl TopK {
    /// An empty selection of capacity `k`.
    pub fn new(k: usize) -> Self {
        Self {
            k,
            hits: Vec::with_capacity(k),
        }
    }

    /// Empties the selection and sets its capacity, keeping the allocation. Buffers grow to at
    /// least 64 at once, so a buffer reused for different `k` (per-trajectory searches use a
    /// small one) does not reallocate on the hot path later.
    pub fn reset(&mut self, k: usize) {
        self.k = k;
        self.hits.clear();
        if self.hits.capacity() < k {
            self.hits.reserve_exact(k.max(64));
        }
    }

    /// The selection, best first.
    pub fn hits(&self) -> &[Hit] {
        &self.hits
    }

    /// Whether a candidate would enter the selection.
    #[inline]
    pub fn admits(&self, entry: u32, score: f32) -> bool {
        if self.hits.len() < self.k {
            return true;
        }
        if self.k == 0 {
            return false;
        }
        let worst = self.hits[self.k - 1];
        score > worst.score || (score == worst.score && entry < worst.entry)
    }

    /// The score a candidate must beat once the selection is full (`-inf` before).
    #[inline]
    pub fn threshold(&self) -> f32 {
        if self.hits.len() < self.k || self.k == 0 {
            f32::NEG_INFINITY
        } else {
            self.hits[self.k - 1].score
        }
    }

    /// Offers a candidate.
    #[inline]
    pub fn push(&mut self, entry: u32, score: f32) {
        if !self.admits(entry, score) {
            return;
        }
        let hit = Hit { entry, score };
        if self.hits.len() == self.k {
            self.hits.pop();
        }
        let mut i = self.hits.len();
        while i > 0 && hit.better_than(&self.hits[i - 1]) {
            i -= 1;
        }
        self.hits.insert(i, hit);
    }

    /// Offers every hit of another selection.
    pub fn merge(&mut self, other: &TopK) {
        for h in &other.hits {
            self.push(h.entry, h.score);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_best_with_entry_tie_break() {
        let mut t = TopK::new(3);
        for (e, s) in [(5, 0.5), (1, 0.9), (2, 0.5), (3, 0.7), (0, 0.5), (4, 0.1)] {
            t.push(e, s);
        }
        let got: Vec<(u32, f32)> = t.hits().iter().map(|h| (h.entry, h.score)).collect();
        assert_eq!(got, vec![(1, 0.9), (3, 0.7), (0, 0.5)]);
        assert_eq!(t.threshold(), 0.5);
        assert!(!t.admits(2, 0.5));
        assert!(t.admits(0, 0.6));
    }

    #[test]
    fn zero_capacity_admits_nothing() {
        let mut t = TopK::new(0);
        t.push(0, 1.0);
        assert!(t.hits().is_empty());
    }
}
