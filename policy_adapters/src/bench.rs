//! Latency of whole proposals (preprocessing, every network call, sampling, postprocessing), as
//! `autointervene policy bench` reports it.

use std::time::Instant;

use crate::adapter::PolicyAdapter;
use crate::error::Result;
use crate::observation::Observation;

/// Latency statistics over a run of proposals, in milliseconds.
#[derive(Clone, Debug, PartialEq)]
pub struct LatencyStats {
    /// Timed proposals.
    pub iterations: usize,
    /// Median.
    pub median_ms: f64,
    /// 99th percentile (nearest rank).
    pub p99_ms: f64,
    /// Mean.
    pub mean_ms: f64,
    /// Fastest.
    pub min_ms: f64,
    /// Slowest.
    pub max_ms: f64,
}

/// Nearest-rank percentile `q` in `[0, 1]` of sorted `v` (non-empty).
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Times `iterations` proposals on `observation` after `warmup` untimed ones.
pub fn measure(
    adapter: &mut dyn PolicyAdapter,
    observation: &Observation<'_>,
    warmup: usize,
    iterations: usize,
) -> Result<LatencyStats> {
    for _ in 0..warmup {
        adapter.propose(observation)?;
    }
    let mut ms = Vec::with_capacity(iterations.max(1));
    for _ in 0..iterations.max(1) {
        let start = Instant::now();
        adapter.propose(observation)?;
        ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    Ok(LatencyStats {
        iterations: ms.len(),
        median_ms: percentile(&ms, 0.5),
        p99_ms: percentile(&ms, 0.99),
        mean_ms: ms.iter().sum::<f64>() / ms.len() as f64,
        min_ms: ms[0],
        max_ms: ms[ms.len() - 1],
    })
}

#[cfg(test)]
mod tests {
    use super::percentile;

    #[test]
    fn nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&v, 0.99), 99.0);
        assert_eq!(percentile(&[3.0], 0.99), 3.0);
    }
}
