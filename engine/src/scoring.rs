//! Action-risk scoring of the `K` visual neighbours (SPEC.md section 3, steps 3-6).
//!
//! For each group `g` and neighbour `m`:
//! `d_g(m) = sqrt( sum over the H_r steps and g's dims of ((A_t - A_m) / sigma)^2 )`.
//! `P_g` = the `M` neighbours with the smallest `d_g` (ties by entry order);
//! `g*` = the group with the largest mean of `d_g` over `P_g` (ties to the lower index);
//! risk `r` = that mean; support `s` = mean of `s_t(m)` over `P_{g*}`;
//! references = `P_{g*}` in ascending `d_{g*}`.

use std::ops::Range;

use crate::memory::Memory;
use crate::retrieval::Neighbour;

/// One reference entry of an evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// Entry index.
    pub entry: u32,
    /// Trajectory index `i`.
    pub trajectory: usize,
    /// Start step `u`.
    pub u: u64,
    /// `s_t(m)`.
    pub similarity: f64,
    /// `d_{g*}(m)`.
    pub distance: f64,
}

/// The scores of one evaluation.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scores {
    /// Visual support `s`.
    pub visual_support: f64,
    /// Action risk `r` (unsmoothed).
    pub action_risk: f64,
    /// `g*`, the index of the least-supported group.
    pub group: usize,
    /// `P_{g*}`, ascending `d_{g*}`.
    pub references: Vec<Reference>,
    /// `mean_g` of every group (for diagnostics and ablations).
    pub group_means: Vec<f64>,
}

/// Scores neighbours; holds the group layout, `1/sigma` and reusable buffers.
#[derive(Debug, Clone)]
pub struct Scorer {
    groups: Vec<Range<usize>>,
    m: usize,
    inv_sigma: Vec<f64>,
    distances: Vec<(f64, u32, usize)>,
}

impl Scorer {
    /// A scorer for `groups` (dimension ranges, already checked against `A`), `M`, and the
    /// memory's `sigma`.
    pub fn new(groups: Vec<Range<usize>>, m: usize, sigma: &[f64]) -> Self {
        Self {
            groups,
            m,
            inv_sigma: sigma.iter().map(|s| 1.0 / s).collect(),
            distances: Vec::new(),
        }
    }

    /// `d_g(m)` for one group between the query chunk and an entry's chunk (both `[H_r][A]`).
    pub fn distance(&self, group: usize, query: &[f64], entry: &[f32], action_dim: usize) -> f64 {
        let g = &self.groups[group];
        let mut sum = 0.0;
        for (qrow, erow) in query
            .chunks_exact(action_dim)
            .zip(entry.chunks_exact(action_dim))
        {
            for k in g.clone() {
                let z = (qrow[k] - erow[k] as f64) * self.inv_sigma[k];
                sum += z * z;
            }
        }
        sum.sqrt()
    }

    /// Scores the neighbours `N` (any order) of a query chunk `A_t` (`[H_r][A]`) into `out`.
    /// Returns `false` (and leaves `out` untouched) when `N` is empty.
    pub fn score(
        &mut self,
        memory: &Memory,
        query: &[f64],
        neighbours: &[Neighbour],
        out: &mut Scores,
    ) -> bool {
        if neighbours.is_empty() {
            return false;
        }
        let a = memory.action_dim();
        let take = self.m.min(neighbours.len());
        out.group_means.clear();
        let mut best: Option<(usize, f64)> = None;
        for g in 0..self.groups.len() {
            self.distances.clear();
            for (idx, n) in neighbours.iter().enumerate() {
                let d = self.distance(g, query, memory.entry_actions(n.entry), a);
                self.distances.push((d, n.entry, idx));
            }
            self.distances
                .sort_unstable_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            let mean = self.distances[..take].iter().map(|x| x.0).sum::<f64>() / take as f64;
            out.group_means.push(mean);
            if best.is_none_or(|(_, m)| mean > m) {
                best = Some((g, mean));
            }
        }
        let (g, mean) = best.expect("at least one group");
        // Recompute P_{g*} (the loop above left the last group's order in the buffer).
        self.distances.clear();
        for (idx, n) in neighbours.iter().enumerate() {
            let d = self.distance(g, query, memory.entry_actions(n.entry), a);
            self.distances.push((d, n.entry, idx));
        }
        self.distances
            .sort_unstable_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        out.references.clear();
        let mut support = 0.0;
        for &(d, entry, idx) in &self.distances[..take] {
            let (trajectory, u) = memory.locate(entry);
            let similarity = neighbours[idx].score;
            support += similarity;
            out.references.push(Reference {
                entry,
                trajectory,
                u,
                similarity,
                distance: d,
            });
        }
        out.visual_support = support / take as f64;
        out.action_risk = mean;
        out.group = g;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::{BuildOptions, Dtype};
    use crate::trajectory::{Trajectory, TrajectoryMeta};

    /// One trajectory, C = 1, D = 1, A = 2, H_r = 1: 5 entries with actions
    /// (0,0) (1,0) (2,0) (0,3) (0,-1) -> sigma = (std of 0,1,2,0,0; std of 0,0,0,3,-1).
    fn memory() -> Memory {
        let actions = vec![0.0, 0.0, 1.0, 0.0, 2.0, 0.0, 0.0, 3.0, 0.0, -1.0];
        let t = Trajectory::from_parts(
            "t",
            TrajectoryMeta::default(),
            5,
            1,
            1,
            2,
            vec![1.0; 5],
            Some(actions),
            None,
        )
        .unwrap();
        Memory::build(
            &[t],
            BuildOptions {
                chunk_steps: 1,
                dtype: Dtype::F32,
                shard_entries: None,
                compact: false,
            },
        )
        .unwrap()
    }

    #[test]
    fn hand_computed_risk_support_and_group() {
        let m = memory();
        // sigma_0: values 0,1,2,0,0 mean 0.6 var (0.36+0.16+1.96+0.36+0.36)/5 = 0.64 -> 0.8
        // sigma_1: values 0,0,0,3,-1 mean 0.4 var (0.16*3+6.76+1.96)/5 = 1.84 -> sqrt(1.84)
        let s1 = 1.84f64.sqrt();
        assert!((m.sigma()[0] - 0.8).abs() < 1e-12 && (m.sigma()[1] - s1).abs() < 1e-12);
        let mut scorer = Scorer::new(vec![0..1, 1..2], 2, m.sigma());
        let neighbours: Vec<Neighbour> = [(0u32, 0.9), (1, 0.8), (2, 0.7), (3, 0.6), (4, 0.5)]
            .iter()
            .map(|&(entry, score)| Neighbour { entry, score })
            .collect();
        let query = [1.0, 0.0];
        let mut out = Scores::default();
        assert!(scorer.score(&m, &query, &neighbours, &mut out));
        // Group 0: |1 - (0,1,2,0,0)| / 0.8 = 1.25, 0, 1.25, 1.25, 1.25 -> P = {1 (0), 0 (1.25)}
        //          (ties at 1.25 by entry order: 0 before 2, 3, 4) -> mean 0.625.
        // Group 1: |0 - (0,0,0,3,-1)| / s1 = 0,0,0,3/s1,1/s1 -> P = {0, 1} -> mean 0.
        assert_eq!(out.group, 0);
        assert!((out.action_risk - 0.625).abs() < 1e-12);
        assert_eq!(out.group_means.len(), 2);
        assert!(out.group_means[1].abs() < 1e-12);
        let refs: Vec<u32> = out.references.iter().map(|r| r.entry).collect();
        assert_eq!(refs, vec![1, 0]);
        assert!((out.visual_support - (0.8 + 0.9) / 2.0).abs() < 1e-12);
        assert!((out.references[1].distance - 1.25).abs() < 1e-12);
        assert_eq!((out.references[0].trajectory, out.references[0].u), (0, 1));
    }

    #[test]
    fn ties_between_groups_go_to_the_lower_index_and_small_n_uses_all() {
        let m = memory();
        let mut scorer = Scorer::new(vec![0..2, 0..2], 3, m.sigma());
        let neighbours = [
            Neighbour {
                entry: 3,
                score: 0.4,
            },
            Neighbour {
                entry: 4,
                score: 0.2,
            },
        ];
        let mut out = Scores::default();
        assert!(scorer.score(&m, &[0.0, 1.0], &neighbours, &mut out));
        assert_eq!(out.group, 0);
        // |N| = 2 < M = 3: the mean is over both.
        assert_eq!(out.references.len(), 2);
        assert!((out.visual_support - 0.3).abs() < 1e-12);
        let s1 = 1.84f64.sqrt();
        let d3 = (2.0 / s1).abs();
        let d4 = (2.0 / s1).abs();
        assert!((out.action_risk - (d3 + d4) / 2.0).abs() < 1e-12);
        // Equal distances: entry order.
        assert_eq!(out.references[0].entry, 3);
        assert!(!scorer.score(&m, &[0.0, 1.0], &[], &mut out));
    }

    #[test]
    fn distance_spans_every_step_and_dimension_of_the_group() {
        let t = Trajectory::from_parts(
            "t",
            TrajectoryMeta::default(),
            3,
            1,
            1,
            3,
            vec![1.0; 3],
            Some(vec![0.0, 0.0, 0.0, 2.0, 4.0, 6.0, 4.0, 8.0, 12.0]),
            None,
        )
        .unwrap();
        let m = Memory::build(
            &[t],
            BuildOptions {
                chunk_steps: 2,
                dtype: Dtype::F32,
                shard_entries: None,
                compact: false,
            },
        )
        .unwrap();
        // sigma = population std of (0,2,4), (0,4,8), (0,6,12) = sqrt(8/3) * (1, 2, 3).
        let base = (8.0f64 / 3.0).sqrt();
        let scorer = Scorer::new(vec![0..3, 1..3], 1, m.sigma());
        let q = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        // Entry 0 = rows (0,0,0), (2,4,6); group [1,3): dims 1 and 2 of both rows.
        let want = (((1.0 / (2.0 * base)).powi(2) + (1.0 / (3.0 * base)).powi(2))
            + ((-3.0 / (2.0 * base)).powi(2) + (-5.0 / (3.0 * base)).powi(2)))
        .sqrt();
        assert!((scorer.distance(1, &q, m.entry_actions(0), 3) - want).abs() < 1e-12);
    }
}
