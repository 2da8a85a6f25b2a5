//! Phase-local retrieval windows (SPEC.md section 4).
//!
//! At the first policy-mode evaluation after the policy takes control, `s_t` is computed over
//! every entry; each trajectory keeps its best entry (ties to smaller `u`); the `J`
//! trajectories whose kept entries score highest (ties to smaller trajectory index) each
//! contribute window `j = (i_j, u_j)` with entries `u_j ..= min(u_j + B - 1, last_{i_j})`.
//!
//! Update, after a policy-mode evaluation with scores, once at least `U_win` policy actions
//! were executed since the windows were initialised or last updated:
//! `u_j = max(u_j, every u of a reference on trajectory i_j)` (windows only move forward).
//!
//! Exhausted: every window has `u_j == last_{i_j}`.

use std::ops::Range;

use crate::memory::Memory;
use crate::scoring::Reference;

/// One window: a trajectory and the position of its first entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// Trajectory index `i_j`.
    pub trajectory: usize,
    /// `u_j`.
    pub u: u64,
    /// `last_{i_j}`.
    pub last: u64,
}

/// The `J` windows of the current policy control interval.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Windows {
    windows: Vec<Window>,
    b: u64,
    /// Step of the initialising evaluation or of the last update: actions executed since then
    /// are `step - since` (every step between ran under policy authority, or the windows
    /// would have been dropped by a switch).
    since: u64,
}

/// A trajectory's best entry as found at initialisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryMatch {
    /// Trajectory index.
    pub trajectory: usize,
    /// Start step `u` of its best entry.
    pub u: u64,
    /// `s_t` of that entry.
    pub score: f64,
}

impl Windows {
    /// Chooses the `J` best trajectories from each trajectory's best match (`matches` in any
    /// order, at most one per trajectory) and opens their windows at evaluation step `step`.
    pub fn initialise(
        memory: &Memory,
        matches: &mut [TrajectoryMatch],
        j: usize,
        b: usize,
        step: u64,
    ) -> Self {
        matches.sort_by(|x, y| {
            y.score
                .total_cmp(&x.score)
                .then(x.trajectory.cmp(&y.trajectory))
        });
        let windows = matches
            .iter()
            .take(j)
            .map(|m| Window {
                trajectory: m.trajectory,
                u: m.u,
                last: memory.trajectories()[m.trajectory].last(),
            })
            .collect();
        Self {
            windows,
            b: b as u64,
            since: step,
        }
    }

    /// The windows, in selection order (best match first).
    pub fn windows(&self) -> &[Window] {
        &self.windows
    }

    /// Whether there is no window (the scope had no trajectory).
    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// The retrieval set `R` as sorted, disjoint entry ranges.
    pub fn ranges(&self, memory: &Memory, out: &mut Vec<Range<u32>>) {
        out.clear();
        for w in &self.windows {
            let first = memory.trajectories()[w.trajectory].first_entry;
            let end = (w.u + self.b - 1).min(w.last);
            out.push((first + w.u) as u32..(first + end + 1) as u32);
        }
        crate::retrieval::normalize_ranges(out);
    }

    /// Every window sits at its trajectory's final valid start.
    pub fn exhausted(&self) -> bool {
        !self.windows.is_empty() && self.windows.iter().all(|w| w.u == w.last)
    }

    /// Applies the update rule after a scored policy-mode evaluation at `step`; returns whether
    /// the windows were updated (at least `u_win` actions since the last update).
    pub fn update(&mut self, references: &[Reference], step: u64, u_win: usize) -> bool {
        if step.saturating_sub(self.since) < u_win as u64 {
            return false;
        }
        for w in &mut self.windows {
            for r in references.iter().filter(|r| r.trajectory == w.trajectory) {
                w.u = w.u.max(r.u);
            }
        }
        self.since = step;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::{BuildOptions, Dtype};
    use crate::trajectory::{Trajectory, TrajectoryMeta};

    /// Trajectories of 10, 6 and 12 steps with H_r = 3: last = 7, 3, 9; first entries 0, 8, 12.
    fn memory() -> Memory {
        let ts: Vec<Trajectory> = [10usize, 6, 12]
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                Trajectory::from_parts(
                    &format!("t{i}"),
                    TrajectoryMeta::default(),
                    t,
                    1,
                    1,
                    1,
                    vec![1.0; t],
                    Some(vec![0.0; t]),
                    None,
                )
                .unwrap()
            })
            .collect();
        Memory::build(
            &ts,
            BuildOptions {
                chunk_steps: 3,
                dtype: Dtype::F32,
                shard_entries: None,
                compact: false,
            },
        )
        .unwrap()
    }

    fn m(trajectory: usize, u: u64, score: f64) -> TrajectoryMatch {
        TrajectoryMatch {
            trajectory,
            u,
            score,
        }
    }

    fn r(trajectory: usize, u: u64) -> Reference {
        Reference {
            entry: 0,
            trajectory,
            u,
            similarity: 0.0,
            distance: 0.0,
        }
    }

    #[test]
    fn selection_ranges_update_and_exhaustion_by_hand() {
        let mem = memory();
        // Trajectory 2 and 0 tie at 0.9: the smaller index goes first; J = 2 drops trajectory 1.
        let mut matches = vec![m(2, 8, 0.9), m(1, 1, 0.5), m(0, 6, 0.9)];
        let mut w = Windows::initialise(&mem, &mut matches, 2, 4, 30);
        assert_eq!(
            w.windows(),
            &[
                Window {
                    trajectory: 0,
                    u: 6,
                    last: 7
                },
                Window {
                    trajectory: 2,
                    u: 8,
                    last: 9
                }
            ]
        );
        let mut ranges = Vec::new();
        w.ranges(&mem, &mut ranges);
        // Trajectory 0: u 6..=min(9, 7) -> entries 6..8; trajectory 2: u 8..=9 -> 20..22.
        assert_eq!(ranges, vec![6..8, 20..22]);
        assert!(!w.exhausted());
        // Fewer than U_win = 6 actions since step 30: no update.
        assert!(!w.update(&[r(0, 7)], 35, 6));
        assert_eq!(w.windows()[0].u, 6);
        // Six actions: the update moves forward only, and only on the reference's trajectory.
        assert!(w.update(&[r(0, 7), r(0, 5), r(1, 3)], 36, 6));
        assert_eq!(w.windows()[0].u, 7);
        assert_eq!(w.windows()[1].u, 8);
        assert!(!w.exhausted());
        // The count restarts at 36.
        assert!(!w.update(&[r(2, 9)], 41, 6));
        assert!(w.update(&[r(2, 9)], 42, 6));
        assert!(w.exhausted());
        w.ranges(&mem, &mut ranges);
        assert_eq!(ranges, vec![7..8, 21..22]);
    }

    #[test]
    fn fewer_trajectories_than_j() {
        let mem = memory();
        let mut matches = vec![m(1, 3, 0.1)];
        let w = Windows::initialise(&mem, &mut matches, 16, 40, 0);
        assert_eq!(w.windows().len(), 1);
        // u = last already: exhausted from the start.
        assert!(w.exhausted());
        let mut ranges = Vec::new();
        w.ranges(&mem, &mut ranges);
        assert_eq!(ranges, vec![11..12]);
    }
}
