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

/// One `policy bench` result: the package, how it ran, on what, and its latency. JSON keys in
/// alphabetical order (as `policy bench --json` has always printed them).
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchRow {
    /// The package's device.
    pub device: String,
    /// The head, as [`crate::Policy::describe`] names it.
    pub head: String,
    /// `[cameras, height, width]` of the observation.
    pub image: [usize; 3],
    /// Timed proposals.
    pub iterations: usize,
    /// Slowest, ms.
    pub max_ms: f64,
    /// Mean, ms.
    pub mean_ms: f64,
    /// Median, ms.
    pub median_ms: f64,
    /// Fastest, ms.
    pub min_ms: f64,
    /// 99th percentile (nearest rank), ms.
    pub p99_ms: f64,
    /// The package directory (or policy.toml) as given.
    pub package: std::path::PathBuf,
    /// `ort` or `tch`.
    pub runtime: String,
    /// Intra-op threads.
    pub threads: usize,
}

impl BenchRow {
    /// The row of `policy` (loaded from `package`) timed on an observation of `image`.
    pub fn new(
        package: &std::path::Path,
        policy: &crate::Policy,
        image: [usize; 3],
        stats: &LatencyStats,
    ) -> Self {
        let rt = policy.runtime();
        BenchRow {
            device: rt.device.to_string(),
            head: policy.describe(),
            image,
            iterations: stats.iterations,
            max_ms: stats.max_ms,
            mean_ms: stats.mean_ms,
            median_ms: stats.median_ms,
            min_ms: stats.min_ms,
            p99_ms: stats.p99_ms,
            package: package.to_path_buf(),
            runtime: rt.kind.name().to_string(),
            threads: rt.threads,
        }
    }

    /// A Markdown table of this row (header, rule, row; no trailing newline).
    pub fn table(&self) -> String {
        let [c, h, w] = self.image;
        format!(
            "| head | runtime | device | images | iterations | median ms | p99 ms | mean ms | min ms | max ms |\n\
             |---|---|---|---|---|---|---|---|---|---|\n\
             | {} | {} | {} | {c}x3x{h}x{w} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            self.head,
            self.runtime,
            self.device,
            self.iterations,
            self.median_ms,
            self.p99_ms,
            self.mean_ms,
            self.min_ms,
            self.max_ms
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_prints_as_one_markdown_table_row_of_three_decimals() {
        let row = BenchRow {
            device: "cpu".into(),
            head: "act".into(),
            image: [3, 96, 128],
            iterations: 10,
            max_ms: 9.0,
            mean_ms: 4.25,
            median_ms: 4.0,
            min_ms: 1.0,
            p99_ms: 8.5,
            package: "pkg".into(),
            runtime: "ort".into(),
            threads: 2,
        };
        let t = row.table();
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(
            lines[2],
            "| act | ort | cpu | 3x3x96x128 | 10 | 4.000 | 8.500 | 4.250 | 1.000 | 9.000 |"
        );
        let json = serde_json::to_string(&row).unwrap();
        assert!(
            json.starts_with(r#"{"device":"cpu","head":"act","image":[3,96,128],"#),
            "{json}"
        );
    }

    #[test]
    fn nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&v, 0.99), 99.0);
        assert_eq!(percentile(&[3.0], 0.99), 3.0);
    }
}
