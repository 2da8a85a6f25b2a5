//! Visual-neighbour retrieval (SPEC.md section 3, steps 1-2).
//!
//! `s_t(m) = min_c dot(e_t^(c), e^(c))` over L2-normalised views; the `K` entries with the
//! largest `s_t`, ties by entry order.
//!
//! Retrieval runs in two stages so that every backend gives the same answer:
//!
//! 1. A [`RetrievalBackend`] scans the memory in f32 (CPU SIMD, wgpu, ...) and returns a
//!    candidate list somewhat larger than needed ([`candidates_for`]).
//! 2. [`rescore`] recomputes the candidates' scores in f64 from the stored vectors and ranks
//!    them exactly by (score descending, entry ascending).
//!
//! f32 accumulation errs by ~1e-6 on unit vectors; the extra candidates absorb that, so the
//! final ranking matches a float64 evaluation of the SPEC even among near-ties, and a CPU and a
//! GPU backend (whose f32 sums differ in rounding) agree exactly.

pub mod conformance;
pub mod cpu;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod select;
mod simd;
mod topk;

use std::ops::Range;
use std::sync::Arc;

pub use cpu::{CpuBackend, CpuOptions};
#[cfg(feature = "gpu")]
pub use gpu::{GpuBackend, GpuOptions};
pub use select::{open_backend, BackendChoice, Selected};
pub use simd::Isa;
pub use topk::TopK;

use crate::memory::Memory;

/// One retrieved entry with its f32 scan score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Entry index in the memory.
    pub entry: u32,
    /// `s_t(m)` as the backend computed it (f32).
    pub score: f32,
}

impl Hit {
    /// Ordering of the SPEC: larger score first, ties to the smaller entry index.
    #[inline]
    pub fn better_than(&self, other: &Hit) -> bool {
        self.score > other.score || (self.score == other.score && self.entry < other.entry)
    }
}

/// One neighbour after exact rescoring.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Entry index.
    pub entry: u32,
    /// `s_t(m)` in f64 from the stored vectors.
    pub score: f64,
}

/// Which entries a search covers: all, or sorted, disjoint entry ranges.
#[derive(Debug, Clone, Copy)]
pub enum Scope<'a> {
    /// Every entry of the memory.
    All,
    /// The union of these ranges (sorted by start, disjoint).
    Ranges(&'a [Range<u32>]),
}

impl Scope<'_> {
    /// Number of entries covered in a memory of `len` entries.
    pub fn count(&self, len: usize) -> usize {
        match self {
            Scope::All => len,
            Scope::Ranges(r) => r.iter().map(|r| (r.end - r.start) as usize).sum(),
        }
    }
}

/// Sorts and merges ranges into the canonical form of [`Scope::Ranges`], in place (no
/// allocation: it runs on every policy-mode evaluation).
pub fn normalize_ranges(ranges: &mut Vec<Range<u32>>) {
    ranges.retain(|r| r.start < r.end);
    ranges.sort_unstable_by_key(|r| r.start);
    let mut kept = 0;
    for i in 0..ranges.len() {
        let r = ranges[i].clone();
        if kept > 0 && r.start <= ranges[kept - 1].end {
            ranges[kept - 1].end = ranges[kept - 1].end.max(r.end);
        } else {
            ranges[kept] = r;
            kept += 1;
        }
    }
    ranges.truncate(kept);
}

/// Errors of a retrieval backend.
#[derive(Debug, thiserror::Error)]
pub enum RetrievalError {
    /// A query of the wrong size.
    #[error("query holds {found} values, expected {expected} (C x D)")]
    QueryShape {
        /// Values found.
        found: usize,
        /// `C * D`.
        expected: usize,
    },
    /// A scope range past the end of the memory.
    #[error("scope range {start}..{end} exceeds the memory's {len} entries")]
    ScopeOutOfBounds {
        /// Range start.
        start: u32,
        /// Range end.
        end: u32,
        /// Entries in the memory.
        len: usize,
    },
    /// A backend-specific failure (device lost, out of memory, ...).
    #[error("{backend} backend: {message}")]
    Backend {
        /// Which backend.
        backend: String,
        /// What failed.
        message: String,
    },
}

/// A retrieval backend: top-K by f32 minimum cross-view cosine over all entries or a subset,
/// for one query or a batch.
///
/// Queries are L2-normalised, laid out `[n][C][D]` f32. Results are best first by
/// (score descending, entry ascending). A backend owns whatever it needs of the memory (the
/// CPU backend reads the mapped file; a GPU backend keeps the blocks resident on the device).
///
/// To add a backend, implement this trait in one file and run
/// [`conformance::run_all`] against it.
///
/// ```
/// use std::sync::Arc;
/// use engine::memory::{BuildOptions, Dtype, Memory};
/// use engine::retrieval::{CpuBackend, CpuOptions, RetrievalBackend, Scope};
/// use engine::synthetic::{self, Spec};
///
/// let spec = Spec { trajectories: 3, steps: 40, views: 2, dim: 16, ..Spec::default() };
/// let opts = BuildOptions { chunk_steps: 5, dtype: Dtype::F16, shard_entries: None, compact: false };
/// let memory = Arc::new(Memory::build(&synthetic::trajectories(&spec), opts)?);
/// let mut backend = CpuBackend::new(memory.clone(), CpuOptions::default())?;
///
/// // Two queries at once: the stored (normalised) views of entries 7 and 50.
/// let (c, d) = (memory.views(), memory.dim());
/// let mut queries = Vec::new();
/// for entry in [7usize, 50] {
///     for v in 0..c {
///         let engine::memory::ViewRows::F16(rows) = memory.block(0, v) else { unreachable!() };
///         queries.extend(rows[entry * d..(entry + 1) * d].iter().map(|x| x.to_f32()));
///     }
/// }
/// let mut out = Vec::new();
/// backend.top_k(&queries, Scope::All, 3, &mut out)?;
/// assert_eq!(out.len(), 2);
/// assert_eq!((out[0][0].entry, out[1][0].entry), (7, 50)); // each finds itself first
/// assert!(out[0][0].score > 0.999 && out[0][0].score >= out[0][1].score);
///
/// // A subset: entries 0..20 only.
/// backend.top_k(&queries[..c * d], Scope::Ranges(&[0..20]), 3, &mut out)?;
/// assert!(out[0].iter().all(|h| h.entry < 20));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub trait RetrievalBackend: Send {
    /// A short name for logs and benchmark tables (`cpu-avx512`, `gpu-...`).
    fn name(&self) -> String;

    /// The memory this backend searches.
    fn memory(&self) -> &Arc<Memory>;

    /// The largest `k` a search may ask for (unbounded unless the backend says otherwise).
    fn max_k(&self) -> usize {
        usize::MAX
    }

    /// For each of the `n` queries, the `k` best entries of `scope` into `out[i]` (best first;
    /// fewer when the scope is smaller). `out` is resized to `n`; its vectors are reused.
    fn top_k(
        &mut self,
        queries: &[f32],
        scope: Scope<'_>,
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError>;

    /// Like [`RetrievalBackend::top_k`], with a floor known to the caller (certified pruning):
    /// `out[i]` holds, best first, the `k` best entries among those of f32 score `>= floor`,
    /// and may hold entries scoring below `floor` after them (up to `k` in all). A backend that
    /// does not prune answers as `top_k` (the default), which meets this contract.
    ///
    /// Entries below `floor` need not be scored on every view: `s = min_v s_v <= s_v`, so one
    /// view under the floor settles it. [`exact_top_k`] uses the floor to warm-start a scan
    /// from the previous evaluation's `K`-th score, and falls back to an unfloored scan when
    /// the floor was too optimistic.
    fn top_k_above(
        &mut self,
        queries: &[f32],
        scope: Scope<'_>,
        k: usize,
        floor: f32,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        let _ = floor;
        self.top_k(queries, scope, k, out)
    }

    /// For one query and each segment (entry range), the `k` best entries of that segment into
    /// `out[j]` (best first). Used to find each trajectory's best match when phase-local
    /// windows are (re)initialised.
    fn top_k_per_segment(
        &mut self,
        query: &[f32],
        segments: &[Range<u32>],
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError>;

    /// Bytes of embeddings read by every search since the backend was made (rows scored x
    /// `D` x element size), where the backend counts them (`None` otherwise): what pruning
    /// saves, in the benchmarks.
    fn bytes_scored(&self) -> Option<u64> {
        None
    }

    /// Switches to a memory that extends the current one (appended trajectories): the first
    /// `memory().len()` entries are unchanged, so a device-resident backend uploads only the rest.
    fn sync(&mut self, memory: Arc<Memory>) -> Result<(), RetrievalError>;
}

/// Checks a request against a memory: queries a whole number of `C x D` vectors, every range
/// inside the memory. Returns the number of queries. Shared by every backend.
pub fn check_request(
    memory: &Memory,
    queries: &[f32],
    ranges: &[Range<u32>],
) -> Result<usize, RetrievalError> {
    let cd = memory.views() * memory.dim();
    if queries.is_empty() || !queries.len().is_multiple_of(cd) {
        return Err(RetrievalError::QueryShape {
            found: queries.len(),
            expected: cd,
        });
    }
    let len = memory.len();
    if let Some(r) = ranges
        .iter()
        .find(|r| r.end as usize > len || r.start > r.end)
    {
        return Err(RetrievalError::ScopeOutOfBounds {
            start: r.start,
            end: r.end,
            len,
        });
    }
    Ok(queries.len() / cd)
}

/// How many f32 candidates to request so that f64 rescoring can rank `k` exactly: `2k`, at
/// least `k + 16`.
pub fn candidates_for(k: usize) -> usize {
    (2 * k).max(k + 16)
}

/// A rigorous bound on `|s_f32 - s_f64|` for any entry of a memory of dimension `d`: how far
/// the score a backend's f32 scan reports can lie from the exact score of the same stored row.
///
/// Both scores read the same stored values (f16 storage is widened exactly), so the difference
/// comes from (a) the query rounded to f32 (each component within a relative `u = 2^-24` of
/// the f64 query: at most `u * sum |q_i r_i|`) and (b) the f32 dot product, in any summation
/// order, fused or not (at most `gamma_d * sum |q_i r_i|`, `gamma_d = d u / (1 - d u)`;
/// Higham, *Accuracy and Stability of Numerical Algorithms*, 3.1). With unit `q` and stored
/// rows of norm at most `1 + 2^-10` (a unit row rounded to f16), `sum |q_i r_i| <= 1 + 2^-10`
/// by Cauchy-Schwarz. A minimum over views moves no score by more than its views' bounds.
pub fn scan_error_bound(d: usize) -> f64 {
    let u = f64::powi(2.0, -24);
    let n = d as f64 + 1.0;
    let gamma = n * u / (1.0 - n * u);
    (u + gamma) * (1.0 + 1.0 / 1024.0)
}

/// After [`rescore`] of a backend's answer to a request for `requested` candidates with a
/// floor (`pool`, best first by f32 score; see [`RetrievalBackend::top_k_above`], `-inf` for
/// none) into `best` (the exact top `k`): whether they are provably the exact top `k` of a
/// scope of `scope_len` entries. True when the pool is the whole scope, or when no entry left
/// out can reach the `k`-th exact score: every one scored at most `max(floor, last pool
/// score)` in f32 (just `floor` when the pool came back short), so its exact score is below
/// that plus [`scan_error_bound`]. (An exact tie with the `k`-th is not proof: the entry index
/// breaks it, so the pool must grow.) A floored pool with fewer than `k` entries proves
/// nothing.
pub fn pool_is_exact(
    pool: &[Hit],
    requested: usize,
    floor: f32,
    best: &[Neighbour],
    k: usize,
    scope_len: usize,
    d: usize,
) -> bool {
    if pool.len() >= scope_len || k == 0 {
        return true;
    }
    let floored = floor > f32::NEG_INFINITY;
    if best.len() < k {
        // Short of k: the scope ran out, unless a floor cut the pool short.
        return !floored;
    }
    // Without a floor every entry left out scored at most the pool's last; with one, a short
    // pool holds every entry at or above the floor.
    let last = pool.last().map_or(f64::NEG_INFINITY, |h| h.score as f64);
    let left_out = if floored && pool.len() < requested {
        floor as f64
    } else {
        last.max(floor as f64)
    };
    left_out + scan_error_bound(d) < best[k - 1].score
}

/// What [`exact_top_k`] took to prove its answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExactSearch {
    /// The candidate pool of the final, proven search.
    pub pool: usize,
    /// Whether a floor was given and had to be dropped (too optimistic: a second scan).
    pub floor_dropped: bool,
}

/// The exact top `k` of `scope` into `out`: [`rescore`] of the backend's answer to a request
/// for `n` candidates above `floor` (already in `hits[0]`; `-inf`: no floor), then, while
/// [`pool_is_exact`] cannot show them exact, a search without the floor (it was too
/// optimistic), then for twice as many (more than `n - k` entries within the scan's rounding
/// of the `k`-th: near-duplicate frames), up to the whole scope (or the backend's limit,
/// `max_pool`).
#[allow(clippy::too_many_arguments)]
pub fn exact_top_k(
    backend: &mut dyn RetrievalBackend,
    query_f32: &[f32],
    query_f64: &[f64],
    scope: Scope<'_>,
    k: usize,
    mut n: usize,
    mut floor: f32,
    max_pool: usize,
    hits: &mut Vec<Vec<Hit>>,
    row: &mut Vec<f64>,
    out: &mut Vec<Neighbour>,
) -> Result<ExactSearch, RetrievalError> {
    let memory = backend.memory().clone();
    let scope_len = scope.count(memory.len());
    let max_pool = max_pool.min(backend.max_k());
    let mut floor_dropped = false;
    loop {
        rescore(&memory, query_f64, &hits[0], k, row, out);
        if pool_is_exact(&hits[0], n, floor, out, k, scope_len, memory.dim()) {
            return Ok(ExactSearch {
                pool: n,
                floor_dropped,
            });
        }
        if floor > f32::NEG_INFINITY {
            floor = f32::NEG_INFINITY;
            floor_dropped = true;
        } else if n >= max_pool {
            // The backend cannot return a larger pool: score the scope exactly (rare: more
            // than max_pool - k entries within the scan's rounding of the k-th).
            *out = naive_top_k(&memory, query_f64, scope, k);
            return Ok(ExactSearch {
                pool: scope_len,
                floor_dropped,
            });
        } else {
            n = (n * 2).min(scope_len).min(max_pool);
        }
        backend.top_k(query_f32, scope, n, hits)?;
    }
}

/// Recomputes `s_t` of each candidate in f64 from the stored vectors and keeps the `k` best by
/// (score descending, entry ascending). `query` is `[C][D]` f64, L2-normalised.
pub fn rescore(
    memory: &Memory,
    query: &[f64],
    hits: &[Hit],
    k: usize,
    row: &mut Vec<f64>,
    out: &mut Vec<Neighbour>,
) {
    let (c, d) = (memory.views(), memory.dim());
    row.resize(d, 0.0);
    out.clear();
    for h in hits {
        out.push(Neighbour {
            entry: h.entry,
            score: exact_score(memory, query, h.entry, c, d, row),
        });
    }
    // Entries are unique, so the unstable (allocation-free) sort is deterministic.
    out.sort_unstable_by(|a, b| b.score.total_cmp(&a.score).then(a.entry.cmp(&b.entry)));
    out.truncate(k);
}

/// `s_t(m)` in f64 for one entry.
pub fn exact_score(
    memory: &Memory,
    query: &[f64],
    entry: u32,
    c: usize,
    d: usize,
    row: &mut [f64],
) -> f64 {
    let mut s = f64::INFINITY;
    for v in 0..c {
        memory.embedding_f64(entry, v, row);
        let dot: f64 = row
            .iter()
            .zip(&query[v * d..(v + 1) * d])
            .map(|(a, b)| a * b)
            .sum();
        s = s.min(dot);
    }
    s
}

/// The plain definition, for tests: every entry of `scope` scored in f64, sorted, first `k`.
pub fn naive_top_k(memory: &Memory, query: &[f64], scope: Scope<'_>, k: usize) -> Vec<Neighbour> {
    let (c, d) = (memory.views(), memory.dim());
    let mut row = vec![0f64; d];
    let entries: Vec<u32> = match scope {
        Scope::All => (0..memory.len() as u32).collect(),
        Scope::Ranges(r) => r.iter().flat_map(|r| r.clone()).collect(),
    };
    let mut all: Vec<Neighbour> = entries
        .into_iter()
        .map(|e| Neighbour {
            entry: e,
            score: exact_score(memory, query, e, c, d, &mut row),
        })
        .collect();
    all.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.entry.cmp(&b.entry)));
    all.truncate(k);
    all
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hits(scores: &[f32]) -> Vec<Hit> {
        scores
            .iter()
            .enumerate()
            .map(|(i, &score)| Hit {
                entry: i as u32,
                score,
            })
            .collect()
    }

    fn best(scores: &[f64]) -> Vec<Neighbour> {
        scores
            .iter()
            .enumerate()
            .map(|(i, &score)| Neighbour {
                entry: i as u32,
                score,
            })
            .collect()
    }

    /// Hand-worked cases of the proof rule: the K-th exact score must clear what was left out
    /// (the pool's last f32 score, or the floor) by more than the scan's error bound.
    #[test]
    fn pools_are_proven_exact_by_hand_worked_cases() {
        let d = 64;
        let e = scan_error_bound(d);
        // (2^-24 + 65 u / (1 - 65 u)) (1 + 2^-10) = 3.94e-6.
        assert!(e > 3.93e-6 && e < 3.95e-6, "bound {e}");
        let ninf = f32::NEG_INFINITY;
        // k = 2 of a pool of 4 requested: the 2nd exact score 0.9 clears the last (0.5).
        let pool = hits(&[0.95, 0.9, 0.6, 0.5]);
        assert!(pool_is_exact(
            &pool,
            4,
            ninf,
            &best(&[0.95, 0.9]),
            2,
            100,
            d
        ));
        // The 2nd exact score within the bound of the last: not proven.
        let pool = hits(&[0.95, 0.9, 0.9, 0.9]);
        assert!(!pool_is_exact(
            &pool,
            4,
            ninf,
            &best(&[0.95, 0.9]),
            2,
            100,
            d
        ));
        // An exact tie with the last is no proof (the entry index decides).
        let pool = hits(&[0.95, 0.5, 0.5, 0.5]);
        assert!(!pool_is_exact(
            &pool,
            4,
            ninf,
            &best(&[0.95, 0.5]),
            2,
            100,
            d
        ));
        // The whole scope: always exact, whatever the scores.
        assert!(pool_is_exact(&pool, 4, ninf, &best(&[0.95, 0.5]), 2, 4, d));
        // A short pool without a floor: the scope ran out.
        let pool = hits(&[0.95]);
        assert!(pool_is_exact(&pool, 4, ninf, &best(&[0.95]), 2, 100, d));
        // A floor of 0.8: a short pool holds everything at or above it; the 2nd exact score
        // 0.85 clears 0.8 + bound, 0.8000001 does not.
        let pool = hits(&[0.95, 0.85]);
        assert!(pool_is_exact(
            &pool,
            4,
            0.8,
            &best(&[0.95, 0.85]),
            2,
            100,
            d
        ));
        assert!(!pool_is_exact(
            &pool,
            4,
            0.8,
            &best(&[0.95, 0.800_000_1]),
            2,
            100,
            d
        ));
        // A floor that left fewer than k entries proves nothing.
        let pool = hits(&[0.95]);
        assert!(!pool_is_exact(&pool, 4, 0.8, &best(&[0.95]), 2, 100, d));
        // A full pool with a floor: the larger of the two is what was left out.
        let pool = hits(&[0.95, 0.9, 0.85, 0.7]);
        assert!(!pool_is_exact(
            &pool,
            4,
            0.9,
            &best(&[0.95, 0.9]),
            2,
            100,
            d
        ));
        assert!(pool_is_exact(&pool, 4, 0.6, &best(&[0.95, 0.9]), 2, 100, d));
    }
}
