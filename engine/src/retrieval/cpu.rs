//! The CPU retrieval backend.
//!
//! Single queries (and small batches): the scope is cut into tasks of at most
//! [`TASK_ENTRIES`] entries inside one shard; rayon runs the tasks on the backend's own thread
//! pool (scopes under [`CpuOptions::parallel_min_bytes`] run on the calling thread); each task scores blocks of [`SUB_ENTRIES`] rows view by view with SIMD kernels
//! (f32 and f16 storage, runtime CPU-feature dispatch) and keeps a bounded top-K per query;
//! the per-task selections are merged at the end. Buffers live in the backend and are reused,
//! so a query allocates nothing once the backend is warm.
//!
//! Certified pruning (single queries and small batches, on by default): `s = min_v s_v`, so
//! a row whose score on one view is below the current `k`-th best can never be selected. Each
//! block is scored on the query's most selective view first (views ordered by a sample of the
//! scope), the other views only for the rows still at or above the threshold: the larger of the
//! task's own `k`-th best, the best `k`-th any task has published (an atomic shared by the
//! parallel tasks) and the caller's floor ([`RetrievalBackend::top_k_above`]). A row's score
//! does not depend on how it is scored, so the answer is the exhaustive scan's, bit for bit.
//!
//! The compact tier ([`crate::compact`], when the memory holds one and pruning is on): the lead
//! view of each block is first scored from its int8 codes, whose per-row bound caps the f32
//! score the exact kernel would give; rows whose cap is below the threshold are dropped
//! without reading their f16/f32 rows, the rest are scored exactly as before. The cap is a
//! proven upper bound, so the answer is again the full scan's, bit for bit.
//!
//! Large batches (calibration): per view a faer matrix product `Q_v X_v^T` over entry tiles,
//! then the elementwise minimum over views and a top-K per query.

use std::ops::Range;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;

use faer::{Accum, MatMut, MatRef, Par};
use half::f16;
use rayon::prelude::*;

use super::simd::{prefetch, score_rows_f16, score_rows_f32, Combine, Isa};
use super::{Hit, RetrievalBackend, RetrievalError, Scope, TopK};
use crate::compact::{self, CompactIsa, QueryBound};
use crate::memory::{Memory, ViewRows};
use crate::prefix::{self, PrefixQuery, PrefixTier};

/// Entries per parallel task: small enough that 50,000 entries make ~50 tasks (even load on
/// every thread), large enough that a task reads 2-4 MB per view in one sequential stream.
pub const TASK_ENTRIES: u32 = 1024;
/// Rows scored per view before their minimum is offered to the selection (256 rows are a
/// 0.5-1 MB run per view at D = 1024; shorter runs, such as 64, measured ~10% slower here).
pub const SUB_ENTRIES: usize = 256;
/// Default of [`CpuOptions::parallel_min_bytes`]. A pool worker that has gone to sleep takes
/// 0.1-0.2 ms to wake on the project's VM (measured: `install` + `join` after an idle 10 ms),
/// and a monitor evaluating at 5 Hz with policy inference in between always finds its workers
/// asleep. Phase-local windows (16 x 40 entries: 3.9 MB f16, 7.9 MB f32 at C = 3, D = 1024)
/// measured 0.46 / 0.62 ms from DRAM on the calling thread against 0.79 / 1.0 ms on two woken
/// workers, so scopes below 16 MiB stay on the calling thread; whole-memory scans (300 MB at
/// 50,000 entries) are memory-bound and two threads halve them.
pub const PARALLEL_MIN_BYTES: usize = 16 << 20;
/// Rows sampled per query to order the views of a pruned scan.
pub const ORDER_SAMPLE: usize = 64;
/// Scopes of at least this many entries have their views ordered for pruning.
pub const PRUNE_ORDER_MIN_ENTRIES: usize = 4096;
/// Entries per GEMM tile.
const GEMM_TILE: u32 = 2048;
/// Queries per GEMM tile.
const GEMM_QUERY_TILE: usize = 512;

/// Options of the CPU backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuOptions {
    /// Worker threads; 0 means one per available core.
    pub threads: usize,
    /// Force an instruction set (tests, benchmarks); `None` picks the best available.
    pub isa: Option<Isa>,
    /// Batches of at least this many queries use the GEMM path.
    pub gemm_min_queries: usize,
    /// Scans that score fewer bytes of embeddings than this (entries x views x width x element
    /// size x queries) run on the calling thread, even with a pool (see [`PARALLEL_MIN_BYTES`]; lower it on machines where waking a worker is
    /// cheap, 0 always uses the pool).
    pub parallel_min_bytes: usize,
    /// Certified pruning of single-query scans (see the module docs): an entry whose score on
    /// one view is already below the current `k`-th best (or the caller's floor) is not scored
    /// on the other views. The answer is the exhaustive scan's, bit for bit; `false` scores
    /// every view of every entry (the full-scan reference of the benchmarks).
    pub prune: bool,
    /// With pruning, scan the lead view's compact int8 tier first when the memory holds one
    /// ([`crate::memory::BuildOptions::compact`]); the answer is the same either way.
    pub compact: bool,
    /// Force the compact tier's kernel (tests, benchmarks); `None` picks the best available.
    pub compact_isa: Option<CompactIsa>,
    /// With pruning, derive the rotated-prefix tier ([`crate::prefix`]) when the backend opens
    /// a memory of at least `prefix_min_entries` entries and `D >= prefix_min_dim`, and scan it
    /// before the lead view's int8 codes or rows in scopes of at least `prefix_min_entries`
    /// entries; the answer is the same either way.
    pub prefix: bool,
    /// See `prefix` (default [`prefix::MIN_ENTRIES`]).
    pub prefix_min_entries: usize,
    /// See `prefix` (default [`prefix::MIN_DIM`]).
    pub prefix_min_dim: usize,
}

impl Default for CpuOptions {
    fn default() -> Self {
        Self {
            threads: 0,
            isa: None,
            gemm_min_queries: 64,
            parallel_min_bytes: PARALLEL_MIN_BYTES,
            prune: true,
            compact: true,
            compact_isa: None,
            prefix: true,
            prefix_min_entries: prefix::MIN_ENTRIES,
            prefix_min_dim: prefix::MIN_DIM,
        }
    }
}

/// A contiguous run of entries inside one shard, and the selection it feeds.
#[derive(Debug, Clone, Copy)]
struct Task {
    shard: u32,
    start: u32,
    end: u32,
    group: u32,
}

/// Exact-scan CPU backend (see the module docs).
pub struct CpuBackend {
    memory: Arc<Memory>,
    isa: Isa,
    threads: usize,
    pool: Option<rayon::ThreadPool>,
    gemm_min_queries: usize,
    parallel_min_bytes: usize,
    prune: bool,
    /// The compact tier's kernel when pruned scans use the tier.
    compact: Option<CompactIsa>,
    /// Per query and view: the query's unsigned codes (`padded_dim(D)` each).
    qcodes: Vec<u8>,
    /// Per query and view: the query's bound terms.
    qbounds: Vec<QueryBound>,
    /// The kernel of the int8 products (compact and prefix tiers).
    tier_isa: CompactIsa,
    /// The rotated-prefix tier of `memory`, when built (see [`CpuOptions::prefix`]).
    prefix: Option<PrefixTier>,
    /// `(prefix, min entries, min dim)` of the options, to rebuild the tier on `sync`.
    prefix_rule: (bool, usize, usize),
    /// Per query: the prefix codes of its lead view ([`prefix::WIDTH`] each).
    pcodes: Vec<u8>,
    /// Per query: the prefix bound terms of its lead view.
    pqueries: Vec<PrefixQuery>,
    /// Prefix rows (codes + record) scored by the last call.
    prefix_scored: AtomicU64,
    tasks: Vec<Task>,
    partial: Vec<TopK>,
    merged: TopK,
    /// Per query: the views in scan order (the most selective first).
    order: Vec<usize>,
    /// Per query: the best `k`-th score any task has reached (an ordered f32 key): every
    /// task prunes against it.
    bounds: Vec<AtomicU32>,
    /// Per query: the caller's floor.
    floors: Vec<f32>,
    /// Per view: the sample's (rows at or above the floor, sum of scores), for the order.
    keys: Vec<(f64, f64)>,
    /// Rows (entry x view) scored by the last call.
    rows_scored: AtomicU64,
    /// Compact rows (codes + record) scored by the last call.
    compact_scored: AtomicU64,
    /// Bytes scored by every call.
    bytes_total: u64,
}

impl CpuBackend {
    /// A backend over `memory`.
    pub fn new(memory: Arc<Memory>, options: CpuOptions) -> Result<Self, RetrievalError> {
        let isa = match options.isa {
            Some(isa) if !isa.available() => {
                return Err(RetrievalError::Backend {
                    backend: "cpu".into(),
                    message: format!("this CPU does not support {isa}"),
                })
            }
            Some(isa) => isa,
            None => Isa::detect(),
        };
        let compact = match options.compact_isa {
            Some(isa) if !isa.available() => {
                return Err(RetrievalError::Backend {
                    backend: "cpu".into(),
                    message: format!("this CPU does not support {isa}"),
                })
            }
            Some(isa) => isa,
            None => CompactIsa::detect(),
        };
        let threads = if options.threads == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        } else {
            options.threads
        };
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("retrieval-{i}"))
                    .build()
                    .map_err(|e| RetrievalError::Backend {
                        backend: "cpu".into(),
                        message: format!("cannot start {threads} threads: {e}"),
                    })?,
            )
        } else {
            None
        };
        let prefix_rule = (
            options.prune && options.prefix,
            options.prefix_min_entries,
            options.prefix_min_dim,
        );
        let prefix = Self::build_prefix(&memory, prefix_rule, threads, pool.as_ref());
        Ok(Self {
            memory,
            isa,
            threads,
            pool,
            gemm_min_queries: options.gemm_min_queries.max(1),
            parallel_min_bytes: options.parallel_min_bytes,
            prune: options.prune,
            compact: (options.prune && options.compact).then_some(compact),
            qcodes: Vec::new(),
            qbounds: Vec::new(),
            tier_isa: compact,
            prefix,
            prefix_rule,
            pcodes: Vec::new(),
            pqueries: Vec::new(),
            prefix_scored: AtomicU64::new(0),
            tasks: Vec::new(),
            partial: Vec::new(),
            merged: TopK::new(0),
            order: Vec::new(),
            bounds: Vec::new(),
            floors: Vec::new(),
            keys: Vec::new(),
            rows_scored: AtomicU64::new(0),
            compact_scored: AtomicU64::new(0),
            bytes_total: 0,
        })
    }

    /// The prefix tier of `memory` under `rule` (see [`CpuOptions::prefix`]).
    fn build_prefix(
        memory: &Memory,
        (on, min_entries, min_dim): (bool, usize, usize),
        threads: usize,
        pool: Option<&rayon::ThreadPool>,
    ) -> Option<PrefixTier> {
        if !on || memory.len() < min_entries.max(1) || memory.dim() < min_dim {
            return None;
        }
        let t = std::time::Instant::now();
        let build = || PrefixTier::build(memory, threads);
        let tier = match pool {
            Some(p) => p.install(build),
            None => build(),
        };
        tracing::debug!(
            entries = memory.len(),
            seconds = t.elapsed().as_secs_f64(),
            "built the rotated-prefix tier"
        );
        Some(tier)
    }

    /// Rows the last search read from each tier: `(prefix rows, compact rows, full-precision
    /// rows)` (entry x view each).
    pub fn last_rows_read(&self) -> (u64, u64, u64) {
        (
            self.prefix_scored.load(Ordering::Relaxed),
            self.compact_scored.load(Ordering::Relaxed),
            self.rows_scored.load(Ordering::Relaxed),
        )
    }

    /// Whether pruned scans use the rotated-prefix tier.
    pub fn has_prefix(&self) -> bool {
        self.prefix.is_some()
    }

    /// The instruction set in use.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Worker threads.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Bytes of embeddings the last search read (rows scored x `D` x element size, plus the
    /// compact rows read (codes and record); the GEMM path reads every row of the scope).
    pub fn last_bytes_scored(&self) -> u64 {
        self.rows_scored.load(Ordering::Relaxed)
            * (self.memory.dim() * self.memory.dtype().size()) as u64
            + self.compact_scored.load(Ordering::Relaxed) * self.compact_row_bytes()
            + self.prefix_scored.load(Ordering::Relaxed)
                * self.prefix.as_ref().map_or(0, |p| p.row_bytes() as u64)
    }

    /// Bytes of one compact row: codes and record.
    fn compact_row_bytes(&self) -> u64 {
        (compact::padded_dim(self.memory.dim()) + std::mem::size_of::<compact::RowBound>()) as u64
    }

    /// The kernel of the compact tier, when pruned scans of this memory use it.
    pub fn compact_isa(&self) -> Option<CompactIsa> {
        self.compact.filter(|_| self.memory.has_compact())
    }

    /// Per query, the view order of a pruned scan: ascending by the query's mean score over a
    /// sample of [`ORDER_SAMPLE`] rows of the scope (with a floor: by how many sampled rows
    /// reach it), so the view that settles the most entries goes first. Small scopes (under
    /// [`PRUNE_ORDER_MIN_ENTRIES`]) keep the stored order: sampling would cost more than it saves.
    fn order_views(&mut self, queries: &[f32], nq: usize, entries: usize) {
        let (c, d) = (self.memory.views(), self.memory.dim());
        self.order.clear();
        for q in 0..nq {
            let base = self.order.len();
            self.order.extend(0..c);
            if !self.prune || c < 2 || entries < PRUNE_ORDER_MIN_ENTRIES {
                continue;
            }
            let qv = &queries[q * c * d..(q + 1) * c * d];
            let floor = self.floors[q];
            // A buffer of the backend: a warm search allocates nothing.
            let mut key = std::mem::take(&mut self.keys);
            key.clear();
            key.resize(c, (0.0, 0.0));
            let mut sample = [0f32; 1];
            let n = ORDER_SAMPLE.min(entries);
            for i in 0..n {
                let at = i * entries / n;
                let Some((task, offset)) = locate(&self.tasks, at) else {
                    break;
                };
                let shard = task.shard as usize;
                let row = (task.start - self.memory.shard_range(shard).start) as usize + offset;
                for (v, kv) in key.iter_mut().enumerate() {
                    score_view(
                        &self.memory,
                        self.isa,
                        shard,
                        v,
                        &qv[v * d..(v + 1) * d],
                        row,
                        &mut sample,
                        Combine::Set,
                    );
                    kv.0 += (sample[0] >= floor) as u8 as f64;
                    kv.1 += sample[0] as f64;
                }
            }
            let order = &mut self.order[base..base + c];
            order.sort_unstable_by(|&a, &b| {
                key[a].partial_cmp(&key[b]).expect("finite").then(a.cmp(&b))
            });
            self.keys = key;
        }
    }

    fn check(&self, queries: &[f32], ranges: &[Range<u32>]) -> Result<usize, RetrievalError> {
        super::check_request(&self.memory, queries, ranges)
    }

    /// Cuts `ranges` (each tagged with a group) into tasks inside shards.
    fn plan(&mut self, ranges: impl Iterator<Item = (u32, Range<u32>)>, max: u32) {
        let shard = self.memory.shard_entries() as u32;
        self.tasks.clear();
        for (group, r) in ranges {
            let mut start = r.start;
            while start < r.end {
                let s = start / shard;
                let shard_end = (s + 1).saturating_mul(shard);
                let end = r.end.min(shard_end).min(start.saturating_add(max));
                self.tasks.push(Task {
                    shard: s,
                    start,
                    end,
                    group,
                });
                start = end;
            }
        }
    }

    /// Runs the planned tasks for `nq` queries; `partial[t * nq + q]` receives task `t`'s
    /// selection for query `q`. `shared`: one selection per query across tasks (a top-k
    /// search; per-segment searches select per task group), so tasks prune against each
    /// other's `k`-th best.
    fn scan(&mut self, queries: &[f32], nq: usize, k: usize, floor: f32, shared: bool) {
        let n_tasks = self.tasks.len();
        if self.partial.len() < n_tasks * nq {
            self.partial.resize_with(n_tasks * nq, TopK::default);
        }
        for t in &mut self.partial[..n_tasks * nq] {
            t.reset(k);
        }
        let entries: usize = self.tasks.iter().map(|t| (t.end - t.start) as usize).sum();
        self.floors.clear();
        self.floors.resize(nq, floor);
        self.bounds
            .resize_with(nq.max(self.bounds.len()), || AtomicU32::new(0));
        for b in &self.bounds[..nq] {
            b.store(order_key(floor), Ordering::Relaxed);
        }
        self.order_views(queries, nq, entries);
        self.rows_scored.store(0, Ordering::Relaxed);
        self.compact_scored.store(0, Ordering::Relaxed);
        let tier = self.compact_isa();
        let (c, d) = (self.memory.views(), self.memory.dim());
        let width = compact::padded_dim(d);
        if tier.is_some() {
            // Buffers of the backend: a warm search allocates nothing.
            self.qcodes.resize(nq * c * width, 0);
            self.qbounds.resize(nq * c, QueryBound::default());
            for (i, (codes, b)) in self
                .qcodes
                .chunks_exact_mut(width)
                .zip(self.qbounds.iter_mut())
                .take(nq * c)
                .enumerate()
            {
                *b = compact::quantize_query(&queries[i * d..(i + 1) * d], codes);
            }
        }
        self.prefix_scored.store(0, Ordering::Relaxed);
        if self.prefix.is_some() {
            self.pcodes.resize(nq * prefix::WIDTH, 0);
            self.pqueries.clear();
            self.pqueries.resize(nq, PrefixQuery::default());
        }
        // Scopes under `prefix_min_entries` (phase-local windows) skip the tier: projecting
        // the query would cost more than the prefix saves.
        if let Some(tier) = self
            .prefix
            .as_ref()
            .filter(|_| entries >= self.prefix_rule.1)
        {
            for (qi, (codes, pq)) in self
                .pcodes
                .chunks_exact_mut(prefix::WIDTH)
                .zip(self.pqueries.iter_mut())
                .take(nq)
                .enumerate()
            {
                let v0 = self.order[qi * c];
                let qv = &queries[(qi * c + v0) * d..(qi * c + v0 + 1) * d];
                *pq = tier.query(v0, qv, codes);
            }
        }
        let memory = &*self.memory;
        let plan = ScanPlan {
            isa: self.isa,
            prefix: self.prefix.as_ref().map(|tier| PrefixPlan {
                isa: self.tier_isa,
                tier,
                codes: &self.pcodes,
                queries: &self.pqueries,
                gamma: prefix::scan_gamma(d),
                rows: &self.prefix_scored,
            }),
            compact: tier.map(|isa| CompactPlan {
                isa,
                codes: &self.qcodes,
                bounds: &self.qbounds,
                width,
                gamma: compact::f32_dot_gamma(d),
                rows: &self.compact_scored,
            }),
            prune: self.prune,
            order: &self.order,
            bounds: shared.then_some(&self.bounds[..nq]),
            floors: &self.floors,
            rows: &self.rows_scored,
        };
        let tasks = &self.tasks;
        let partial = &mut self.partial[..n_tasks * nq];
        // Bytes scored: every query reads every row of the scope once (before pruning).
        let bytes = entries * memory.views() * memory.dim() * memory.dtype().size() * nq;
        let run =
            |(task, tops): (&Task, &mut [TopK])| scan_task(memory, &plan, queries, task, tops);
        match &self.pool {
            Some(pool) if bytes >= self.parallel_min_bytes && n_tasks > 1 => pool.install(|| {
                tasks
                    .par_iter()
                    .zip(partial.par_chunks_mut(nq))
                    .for_each(run)
            }),
            _ => tasks.iter().zip(partial.chunks_mut(nq)).for_each(run),
        }
    }

    /// Merges the partial selections of every task of `group` for query `q` into `out`.
    fn merge_into(&mut self, group: u32, q: usize, nq: usize, k: usize, out: &mut Vec<Hit>) {
        self.merged.reset(k);
        for (t, task) in self.tasks.iter().enumerate() {
            if task.group == group {
                self.merged.merge(&self.partial[t * nq + q]);
            }
        }
        out.clear();
        out.extend_from_slice(self.merged.hits());
    }

    fn top_k_gemm(&mut self, queries: &[f32], nq: usize, k: usize, out: &mut [Vec<Hit>]) {
        let memory = &*self.memory;
        let (c, d) = (memory.views(), memory.dim());
        let tasks = &self.tasks;
        let work = |acc: Option<GemmWorker>, task: &Task| {
            let mut w = acc.unwrap_or_else(|| GemmWorker::new(nq, k));
            w.process(memory, queries, nq, c, d, task);
            Some(w)
        };
        let reduce = |a: Option<GemmWorker>, b: Option<GemmWorker>| match (a, b) {
            (Some(mut a), Some(b)) => {
                for (x, y) in a.tops.iter_mut().zip(&b.tops) {
                    x.merge(y);
                }
                Some(a)
            }
            (a, None) => a,
            (None, b) => b,
        };
        let result = match &self.pool {
            Some(pool) => {
                pool.install(|| tasks.par_iter().fold(|| None, work).reduce(|| None, reduce))
            }
            None => tasks.iter().fold(None, work),
        };
        for (q, o) in out.iter_mut().enumerate() {
            o.clear();
            if let Some(w) = &result {
                o.extend_from_slice(w.tops[q].hits());
            }
        }
    }
}

/// An f32 mapped to a `u32` whose unsigned order is the float order (finite values and
/// infinities), so a shared bound can rise with `fetch_max`.
fn order_key(x: f32) -> u32 {
    let b = x.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// The inverse of [`order_key`].
fn from_order_key(k: u32) -> f32 {
    if k & 0x8000_0000 != 0 {
        f32::from_bits(k & 0x7FFF_FFFF)
    } else {
        f32::from_bits(!k)
    }
}

/// The task holding the `at`-th entry of the plan, and the offset in it.
fn locate(tasks: &[Task], mut at: usize) -> Option<(&Task, usize)> {
    for t in tasks {
        let n = (t.end - t.start) as usize;
        if at < n {
            return Some((t, at));
        }
        at -= n;
    }
    None
}

/// What every task of one scan shares.
struct ScanPlan<'a> {
    isa: Isa,
    /// The prefix tier's first pass over the lead view.
    prefix: Option<PrefixPlan<'a>>,
    /// The compact tier's first pass over the lead view.
    compact: Option<CompactPlan<'a>>,
    prune: bool,
    order: &'a [usize],
    bounds: Option<&'a [AtomicU32]>,
    floors: &'a [f32],
    rows: &'a AtomicU64,
}

/// The projected queries of a scan over the prefix tier.
struct PrefixPlan<'a> {
    isa: CompactIsa,
    tier: &'a PrefixTier,
    /// `[query][WIDTH]` unsigned codes of each query's lead view.
    codes: &'a [u8],
    /// `[query]` bound terms.
    queries: &'a [PrefixQuery],
    /// [`prefix::scan_gamma`] of `D`.
    gamma: f64,
    rows: &'a AtomicU64,
}

/// The quantised queries of a scan over the compact tier.
struct CompactPlan<'a> {
    isa: CompactIsa,
    /// `[query][view][width]` unsigned codes.
    codes: &'a [u8],
    /// `[query][view]` bound terms.
    bounds: &'a [QueryBound],
    width: usize,
    /// [`compact::f32_dot_gamma`] of `D`.
    gamma: f64,
    rows: &'a AtomicU64,
}

/// Scores `out.len()` rows of view `v` of `shard`, from row `row0` of the shard, against `qv`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn score_view(
    memory: &Memory,
    isa: Isa,
    shard: usize,
    v: usize,
    qv: &[f32],
    row0: usize,
    out: &mut [f32],
    combine: Combine,
) {
    let d = qv.len();
    let n = out.len();
    match memory.block(shard, v) {
        ViewRows::F32(rows) => {
            score_rows_f32(isa, qv, &rows[row0 * d..(row0 + n) * d], out, combine)
        }
        ViewRows::F16(rows) => {
            score_rows_f16(isa, qv, &rows[row0 * d..(row0 + n) * d], out, combine)
        }
    }
}

/// One block of `n` rows of a shard, from row `row0`.
struct Rows<'a> {
    memory: &'a Memory,
    isa: Isa,
    shard: usize,
    row0: usize,
    n: usize,
}

impl Rows<'_> {
    /// Scores view `v` of the `alive` rows (offsets in the block) into `scores`: the whole
    /// block in one run when `all` or at least half are alive, else one row at a time.
    /// Returns the rows scored.
    #[inline]
    fn score(
        &self,
        v: usize,
        qv: &[f32],
        alive: &[u16],
        all: bool,
        scores: &mut [f32],
        combine: Combine,
    ) -> u64 {
        let (memory, isa, shard, row0, n) = (self.memory, self.isa, self.shard, self.row0, self.n);
        if all || 2 * alive.len() >= n {
            score_view(memory, isa, shard, v, qv, row0, &mut scores[..n], combine);
            n as u64
        } else {
            let block = memory.block(shard, v);
            let (d, size) = (qv.len(), memory.dtype().size());
            for (j, &r) in alive.iter().enumerate() {
                // The next survivor's row, while this one is scored.
                if let Some(&next) = alive.get(j + 1) {
                    let at = (row0 + next as usize) * d;
                    prefetch(block.bytes()[at * size..].as_ptr(), d * size);
                }
                let r = r as usize;
                score_view(
                    memory,
                    isa,
                    shard,
                    v,
                    qv,
                    row0 + r,
                    &mut scores[r..r + 1],
                    combine,
                );
            }
            alive.len() as u64
        }
    }
}

/// Keeps, in order, the first `m` alive rows whose score is at least `threshold`; returns how
/// many.
fn retain_at_or_above(alive: &mut [u16], m: usize, scores: &[f32], threshold: f32) -> usize {
    let mut kept = 0;
    for i in 0..m {
        let r = alive[i];
        alive[kept] = r;
        kept += (scores[r as usize] >= threshold) as usize;
    }
    kept
}

/// Scores one task for every query.
///
/// Per block of [`SUB_ENTRIES`] rows and query: the first view of the query's order for every
/// row; with pruning, only the rows still at or above the threshold (the larger of the task's
/// own `k`-th best, the best any task has published, and the caller's floor) are scored on the
/// next view, one row at a time when fewer than half survive (contiguously otherwise), and so
/// on. `s = min_v s_v <= s_v`, and per-row scores are the same whichever way a row is scored,
/// so a pruned row could never have entered the selection: the answer is the full scan's.
fn scan_task(
    memory: &Memory,
    plan: &ScanPlan<'_>,
    queries: &[f32],
    task: &Task,
    tops: &mut [TopK],
) {
    let (c, d) = (memory.views(), memory.dim());
    let shard = task.shard as usize;
    let base = memory.shard_range(shard).start;
    let mut scores = [0f32; SUB_ENTRIES];
    let mut alive = [0u16; SUB_ENTRIES];
    let mut raw = [0i32; SUB_ENTRIES];
    let mut scored = 0u64;
    let mut compact_scored = 0u64;
    let mut prefix_scored = 0u64;
    let mut start = task.start;
    while start < task.end {
        let n = ((task.end - start) as usize).min(SUB_ENTRIES);
        let row0 = (start - base) as usize;
        for (qi, top) in tops.iter_mut().enumerate() {
            let q = &queries[qi * c * d..(qi + 1) * c * d];
            let order = &plan.order[qi * c..(qi + 1) * c];
            let bound = || {
                let mut t = top.threshold().max(plan.floors[qi]);
                if let Some(b) = plan.bounds {
                    t = t.max(from_order_key(b[qi].load(Ordering::Relaxed)));
                }
                t
            };
            let v0 = order[0];
            let mut threshold = bound();
            let mut m = 0;
            // Filters of the lead view before its rows are read: the prefix tier's caps, then
            // the compact tier's. Each cap is a proven upper bound on the row's f32 score.
            let mut filtered = false;
            let pre = plan
                .prefix
                .as_ref()
                .filter(|pp| threshold > f32::NEG_INFINITY && pp.queries[qi].selective);
            if let Some(pp) = pre {
                let block = pp.tier.block(shard, v0);
                let w = prefix::WIDTH;
                prefix::dots(
                    pp.isa,
                    &pp.codes[qi * w..(qi + 1) * w],
                    block,
                    row0,
                    &mut raw[..n],
                );
                prefix_scored += n as u64;
                let (pq, t) = (&pp.queries[qi], threshold as f64);
                for (r, (&x, rec)) in raw[..n]
                    .iter()
                    .zip(&block.records[row0..row0 + n])
                    .enumerate()
                {
                    alive[m] = r as u16;
                    m += (prefix::upper_bound(x, rec, pq, pp.gamma) >= t) as usize;
                }
                filtered = true;
            }
            let tier = plan
                .compact
                .as_ref()
                .filter(|_| threshold > f32::NEG_INFINITY)
                .and_then(|cp| Some((cp, memory.compact_block(shard, v0)?)));
            if let Some((cp, rows)) = tier {
                // Caps from the int8 codes: only rows that could reach the threshold are
                // read at full precision.
                let w = cp.width;
                let i = qi * c + v0;
                let qc = &cp.codes[i * w..(i + 1) * w];
                let (qb, t) = (&cp.bounds[i], threshold as f64);
                if filtered {
                    // The prefix's survivors, row by row.
                    let mut kept = 0;
                    for j in 0..m {
                        let r = alive[j] as usize;
                        let at = row0 + r;
                        if j + 1 < m {
                            let next = (row0 + alive[j + 1] as usize) * w;
                            prefetch(rows.codes[next..].as_ptr() as *const u8, w);
                        }
                        compact::dots(
                            cp.isa,
                            qc,
                            &rows.codes[at * w..(at + 1) * w],
                            &mut raw[r..r + 1],
                        );
                        alive[kept] = r as u16;
                        kept += (compact::upper_bound(raw[r], &rows.records[at], qb, cp.gamma) >= t)
                            as usize;
                    }
                    compact_scored += m as u64;
                    m = kept;
                } else {
                    compact::dots(
                        cp.isa,
                        qc,
                        &rows.codes[row0 * w..(row0 + n) * w],
                        &mut raw[..n],
                    );
                    compact_scored += n as u64;
                    for (r, (&x, rec)) in raw[..n]
                        .iter()
                        .zip(&rows.records[row0..row0 + n])
                        .enumerate()
                    {
                        alive[m] = r as u16;
                        m += (compact::upper_bound(x, rec, qb, cp.gamma) >= t) as usize;
                    }
                }
                filtered = true;
            }
            if filtered {
                let qv = &q[v0 * d..(v0 + 1) * d];
                let rows = Rows {
                    memory,
                    isa: plan.isa,
                    shard,
                    row0,
                    n,
                };
                scored += rows.score(v0, qv, &alive[..m], false, &mut scores, Combine::Set);
                threshold = bound();
                m = retain_at_or_above(&mut alive, m, &scores, threshold);
            } else {
                score_view(
                    memory,
                    plan.isa,
                    shard,
                    v0,
                    &q[v0 * d..(v0 + 1) * d],
                    row0,
                    &mut scores[..n],
                    Combine::Set,
                );
                scored += n as u64;
                threshold = bound();
                for (r, &s) in scores[..n].iter().enumerate() {
                    alive[m] = r as u16;
                    m += (s >= threshold) as usize;
                }
            }
            for &v in &order[1..] {
                if m == 0 && plan.prune {
                    break;
                }
                let qv = &q[v * d..(v + 1) * d];
                let rows = Rows {
                    memory,
                    isa: plan.isa,
                    shard,
                    row0,
                    n,
                };
                scored += rows.score(v, qv, &alive[..m], !plan.prune, &mut scores, Combine::Min);
                threshold = bound();
                m = retain_at_or_above(&mut alive, m, &scores, threshold);
            }
            for &r in &alive[..m] {
                let s = scores[r as usize];
                if s >= threshold {
                    top.push(start + r as u32, s);
                    threshold = threshold.max(top.threshold());
                }
            }
            if let Some(b) = plan.bounds {
                let t = top.threshold();
                if t > f32::NEG_INFINITY {
                    b[qi].fetch_max(order_key(t), Ordering::Relaxed);
                }
            }
        }
        start += n as u32;
    }
    plan.rows.fetch_add(scored, Ordering::Relaxed);
    if let Some(cp) = &plan.compact {
        cp.rows.fetch_add(compact_scored, Ordering::Relaxed);
    }
    if let Some(pp) = &plan.prefix {
        pp.rows.fetch_add(prefix_scored, Ordering::Relaxed);
    }
}

/// Per-thread state of the GEMM path.
struct GemmWorker {
    tops: Vec<TopK>,
    widened: Vec<f32>,
    product: Vec<f32>,
    minimum: Vec<f32>,
}

impl GemmWorker {
    fn new(nq: usize, k: usize) -> Self {
        Self {
            tops: (0..nq).map(|_| TopK::new(k)).collect(),
            widened: Vec::new(),
            product: Vec::new(),
            minimum: Vec::new(),
        }
    }

    fn process(
        &mut self,
        memory: &Memory,
        queries: &[f32],
        nq: usize,
        c: usize,
        d: usize,
        task: &Task,
    ) {
        let shard = task.shard as usize;
        let base = memory.shard_range(shard).start;
        let n = (task.end - task.start) as usize;
        let row0 = (task.start - base) as usize;
        // Rows of every view as f32 (f16 storage is widened once per tile, not per query tile).
        let f16_storage = matches!(memory.block(shard, 0), ViewRows::F16(_));
        if f16_storage {
            use half::slice::HalfFloatSliceExt as _;
            self.widened.resize(c * n * d, 0.0);
            for v in 0..c {
                if let ViewRows::F16(rows) = memory.block(shard, v) {
                    let src: &[f16] = &rows[row0 * d..(row0 + n) * d];
                    src.convert_to_f32_slice(&mut self.widened[v * n * d..(v + 1) * n * d]);
                }
            }
        }
        let mut q0 = 0;
        while q0 < nq {
            let nqt = (nq - q0).min(GEMM_QUERY_TILE);
            self.product.resize(nqt * n, 0.0);
            self.minimum.resize(nqt * n, 0.0);
            for v in 0..c {
                let x: &[f32] = if f16_storage {
                    &self.widened[v * n * d..(v + 1) * n * d]
                } else {
                    match memory.block(shard, v) {
                        ViewRows::F32(rows) => &rows[row0 * d..(row0 + n) * d],
                        ViewRows::F16(_) => unreachable!("dtype is uniform"),
                    }
                };
                let lhs = MatRef::from_row_major_slice_with_stride(
                    &queries[q0 * c * d + v * d..],
                    nqt,
                    d,
                    c * d,
                );
                let rhs = MatRef::from_row_major_slice(x, n, d).transpose();
                let dst = if v == 0 {
                    &mut self.minimum
                } else {
                    &mut self.product
                };
                let dst = MatMut::from_row_major_slice_mut(&mut dst[..nqt * n], nqt, n);
                faer::linalg::matmul::matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
                if v > 0 {
                    for (m, p) in self.minimum.iter_mut().zip(&self.product) {
                        *m = m.min(*p);
                    }
                }
            }
            for qi in 0..nqt {
                let top = &mut self.tops[q0 + qi];
                let mut threshold = top.threshold();
                for (r, &s) in self.minimum[qi * n..(qi + 1) * n].iter().enumerate() {
                    if s >= threshold {
                        top.push(task.start + r as u32, s);
                        threshold = top.threshold();
                    }
                }
            }
            q0 += nqt;
        }
    }
}

impl RetrievalBackend for CpuBackend {
    fn name(&self) -> String {
        format!("cpu-{}x{}", self.isa, self.threads)
    }

    fn memory(&self) -> &Arc<Memory> {
        &self.memory
    }

    fn top_k(
        &mut self,
        queries: &[f32],
        scope: Scope<'_>,
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        self.top_k_above(queries, scope, k, f32::NEG_INFINITY, out)
    }

    fn top_k_above(
        &mut self,
        queries: &[f32],
        scope: Scope<'_>,
        k: usize,
        floor: f32,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        let ranges: &[Range<u32>] = match scope {
            Scope::All => &[],
            Scope::Ranges(r) => r,
        };
        let nq = self.check(queries, ranges)?;
        out.resize_with(nq, Vec::new);
        let all = 0..self.memory.len() as u32;
        let gemm = nq >= self.gemm_min_queries;
        let max = if gemm { GEMM_TILE } else { TASK_ENTRIES };
        match scope {
            Scope::All => self.plan(std::iter::once((0, all)), max),
            Scope::Ranges(r) => self.plan(r.iter().map(|r| (0, r.clone())), max),
        }
        if gemm {
            // The batch path scores every row (and ignores the floor, as the contract allows).
            let rows = self
                .tasks
                .iter()
                .map(|t| (t.end - t.start) as u64)
                .sum::<u64>();
            self.rows_scored
                .store(rows * (self.memory.views() * nq) as u64, Ordering::Relaxed);
            self.compact_scored.store(0, Ordering::Relaxed);
            self.prefix_scored.store(0, Ordering::Relaxed);
            self.bytes_total += self.last_bytes_scored();
            self.top_k_gemm(queries, nq, k, out);
            return Ok(());
        }
        let floor = if floor.is_nan() {
            f32::NEG_INFINITY
        } else {
            floor
        };
        self.scan(queries, nq, k, floor, true);
        self.bytes_total += self.last_bytes_scored();
        for (q, o) in out.iter_mut().enumerate() {
            self.merge_into(0, q, nq, k, o);
        }
        Ok(())
    }

    fn top_k_per_segment(
        &mut self,
        query: &[f32],
        segments: &[Range<u32>],
        k: usize,
        out: &mut Vec<Vec<Hit>>,
    ) -> Result<(), RetrievalError> {
        let nq = self.check(query, segments)?;
        if nq != 1 {
            return Err(RetrievalError::QueryShape {
                found: query.len(),
                expected: self.memory.views() * self.memory.dim(),
            });
        }
        self.plan(
            segments
                .iter()
                .enumerate()
                .map(|(g, r)| (g as u32, r.clone())),
            TASK_ENTRIES,
        );
        self.scan(query, 1, k, f32::NEG_INFINITY, false);
        self.bytes_total += self.last_bytes_scored();
        out.resize_with(segments.len(), Vec::new);
        // Tasks of one segment are consecutive: merge runs in one pass.
        for o in out.iter_mut() {
            o.clear();
        }
        let mut t = 0;
        while t < self.tasks.len() {
            let g = self.tasks[t].group;
            self.merged.reset(k);
            while t < self.tasks.len() && self.tasks[t].group == g {
                self.merged.merge(&self.partial[t]);
                t += 1;
            }
            out[g as usize].extend_from_slice(self.merged.hits());
        }
        Ok(())
    }

    fn bytes_scored(&self) -> Option<u64> {
        Some(self.bytes_total)
    }

    fn sync(&mut self, memory: Arc<Memory>) -> Result<(), RetrievalError> {
        if memory.views() != self.memory.views() || memory.dim() != self.memory.dim() {
            return Err(RetrievalError::Backend {
                backend: "cpu".into(),
                message: "sync needs a memory with the same C and D".into(),
            });
        }
        if !Arc::ptr_eq(&memory, &self.memory) {
            self.prefix =
                Self::build_prefix(&memory, self.prefix_rule, self.threads, self.pool.as_ref());
        }
        self.memory = memory;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::{BuildOptions, Dtype};
    use crate::retrieval::{candidates_for, conformance, naive_top_k, normalize_ranges};
    use crate::synthetic::{self, Spec};
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

        /// Random memories (sizes, widths, shard sizes, storage), random scopes and k: the
        /// backend's answer, after exact rescoring, is the definition's.
        #[test]
        fn random_memories_match_the_naive_definition(
            trajectories in 1usize..6,
            steps in 3usize..60,
            views in 1usize..4,
            dim in 1usize..80,
            shard in 1u32..200,
            f16 in any::<bool>(),
            k in 1usize..20,
            threads in 1usize..3,
            seed in any::<u64>(),
            cuts in proptest::collection::vec(0.0f64..1.0, 0..6),
        ) {
            let spec = Spec { trajectories, steps, jitter: steps / 2, views, dim, seed, ..Spec::default() };
            let ts = synthetic::trajectories(&spec);
            let dtype = if f16 { Dtype::F16 } else { Dtype::F32 };
            let memory = Arc::new(Memory::build(&ts, BuildOptions { chunk_steps: 2, dtype, shard_entries: Some(shard), compact: false }).unwrap());
            let n = memory.len() as u32;
            let mut ranges: Vec<Range<u32>> = cuts
                .chunks(2)
                .filter(|c| c.len() == 2)
                .map(|c| {
                    let (a, b) = ((c[0] * n as f64) as u32, (c[1] * n as f64) as u32);
                    a.min(b)..a.max(b)
                })
                .collect();
            normalize_ranges(&mut ranges);
            let mut backend = CpuBackend::new(memory.clone(), CpuOptions { threads, parallel_min_bytes: 0, ..CpuOptions::default() }).unwrap();
            let (q32, q64) = synthetic::unit_queries(2, views, dim, seed ^ 0xABCD);
            let cd = views * dim;
            let mut out = Vec::new();
            for j in 0..2 {
                for scope in [Scope::All, Scope::Ranges(&ranges)] {
                    backend.top_k(&q32[j * cd..(j + 1) * cd], scope, candidates_for(k), &mut out).unwrap();
                    let want = naive_top_k(&memory, &q64[j * cd..(j + 1) * cd], scope, candidates_for(k));
                    conformance::check_answer(&memory, &q64[j * cd..(j + 1) * cd], scope, k, &out[0], &want, "proptest");
                }
            }
        }
    }

    /// Trajectories of pooled-feature embeddings ([`synthetic::pooled_features`]).
    fn pooled(
        n: usize,
        steps: usize,
        views: usize,
        dim: usize,
    ) -> Vec<crate::trajectory::Trajectory> {
        (0..n)
            .map(|i| {
                crate::trajectory::Trajectory::from_parts(
                    &format!("demo_{i}"),
                    Default::default(),
                    steps,
                    views,
                    dim,
                    1,
                    synthetic::pooled_features(3, views, dim, i as u64, steps),
                    Some((0..steps).map(|t| t as f32).collect()),
                    None,
                )
                .unwrap()
            })
            .collect()
    }

    /// L2-normalised copies of `[n][C][D]` rows.
    fn normalised(x: &[f32], d: usize) -> Vec<f32> {
        let mut out = x.to_vec();
        for v in out.chunks_mut(d) {
            let n = v.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
            v.iter_mut().for_each(|a| *a = (*a as f64 / n) as f32);
        }
        out
    }

    /// The rotated-prefix tier is certified too: pooled features and random vectors, D = 48
    /// (the prefix spans every component) and 256 (a 64-component prefix and the tail bound),
    /// f16 and f32, with and without the int8 tier, every kernel, one and two threads, k from 1
    /// to 40, whole memory and ranges, floors: the hits are the full scan's, bit for bit. On
    /// pooled features at D = 256 the prefix settles most rows (fewer bytes than the int8 tier
    /// alone reads).
    #[test]
    fn pruned_scans_with_the_prefix_tier_return_the_full_scans_hits() {
        let (views, steps) = (3, 300);
        for dim in [48, 256] {
            for realistic in [true, false] {
                let ts = if realistic {
                    pooled(8, steps, views, dim)
                } else {
                    synthetic::trajectories(&Spec {
                        trajectories: 8,
                        steps,
                        views,
                        dim,
                        noise: 1.0,
                        seed: 23,
                        ..Spec::default()
                    })
                };
                let queries = if realistic {
                    normalised(&synthetic::pooled_features(3, views, dim, 77, steps), dim)
                } else {
                    synthetic::unit_queries(steps, views, dim, 6).0
                };
                for (dtype, compact) in
                    [(Dtype::F16, true), (Dtype::F32, false), (Dtype::F16, false)]
                {
                    let memory = Arc::new(
                        Memory::build(
                            &ts,
                            BuildOptions {
                                chunk_steps: 4,
                                dtype,
                                shard_entries: Some(700),
                                compact,
                            },
                        )
                        .unwrap(),
                    );
                    let opts = |threads, compact_isa, prefix| CpuOptions {
                        threads,
                        parallel_min_bytes: 0,
                        compact_isa,
                        prefix,
                        prefix_min_entries: 0,
                        prefix_min_dim: 0,
                        ..CpuOptions::default()
                    };
                    let mut full = CpuBackend::new(
                        memory.clone(),
                        CpuOptions {
                            threads: 1,
                            prune: false,
                            ..CpuOptions::default()
                        },
                    )
                    .unwrap();
                    let mut without =
                        CpuBackend::new(memory.clone(), opts(1, None, false)).unwrap();
                    assert!(!without.has_prefix());
                    let mut configs = vec![(1, None), (2, None)];
                    configs.extend(
                        CompactIsa::all_available()
                            .into_iter()
                            .map(|i| (1, Some(i))),
                    );
                    for (threads, isa) in configs {
                        let mut pruned =
                            CpuBackend::new(memory.clone(), opts(threads, isa, true)).unwrap();
                        assert!(pruned.has_prefix());
                        let ranges = [50..700u32, 900..1500];
                        let (mut want, mut got) = (Vec::new(), Vec::new());
                        let (mut bytes_with, mut bytes_without, mut prefix_rows) =
                            (0u64, 0u64, 0u64);
                        let cd = views * dim;
                        for step in (0..steps).step_by(29) {
                            let q = &queries[step * cd..(step + 1) * cd];
                            for k in [1, 16, 40] {
                                for scope in [Scope::All, Scope::Ranges(&ranges)] {
                                    full.top_k(q, scope, k, &mut want).unwrap();
                                    pruned.top_k(q, scope, k, &mut got).unwrap();
                                    let at = format!("D={dim} realistic={realistic} {dtype} compact={compact} {isa:?} threads={threads} step {step} k={k}");
                                    assert_eq!(got, want, "{at}");
                                    if matches!(scope, Scope::All) {
                                        bytes_with += pruned.last_bytes_scored();
                                        prefix_rows += pruned.prefix_scored.load(Ordering::Relaxed);
                                        without.top_k(q, scope, k, &mut got).unwrap();
                                        assert_eq!(got, want, "{at} (no prefix)");
                                        bytes_without += without.last_bytes_scored();
                                    }
                                    let kth = want[0].last().unwrap().score;
                                    for floor in [kth - 0.05, kth - 1e-6, kth, kth + 1e-4] {
                                        pruned.top_k_above(q, scope, k, floor, &mut got).unwrap();
                                        let above: Vec<Hit> = want[0]
                                            .iter()
                                            .copied()
                                            .filter(|h| h.score >= floor)
                                            .collect();
                                        assert_eq!(got[0], above, "{at} floor {floor}");
                                    }
                                }
                                full.top_k_per_segment(q, &[0..400, 400..1200], k, &mut want)
                                    .unwrap();
                                pruned
                                    .top_k_per_segment(q, &[0..400, 400..1200], k, &mut got)
                                    .unwrap();
                                assert_eq!(
                                    got, want,
                                    "per segment D={dim} realistic={realistic} k={k}"
                                );
                            }
                        }
                        if realistic {
                            assert!(
                                prefix_rows > 0,
                                "D={dim} {isa:?}: the prefix tier was not read"
                            );
                        }
                        if realistic && dim == 256 {
                            // A small memory (2,400 entries, the first blocks of each task
                            // unpruned): the bench measures the large ones.
                            assert!(
                                (bytes_with as f64) < 0.85 * bytes_without as f64,
                                "D={dim} {dtype} compact={compact}: {bytes_with} bytes with the prefix, {bytes_without} without"
                            );
                        }
                    }
                }
            }
        }
    }

    /// Pruning is certified: on pooled features (where it skips most rows) and on random
    /// vectors (where it can skip few), for both storages, one and two threads, the whole memory
    /// and ranges, k from 1 to 40 and floors below, at and above the k-th score, the pruned
    /// scan's hits are the full scan's (every view of every row scored), bit for bit: the k
    /// best, or, with a floor, those of them at or above it. Per-segment searches too. With
    /// the compact int8 tier (every kernel this CPU runs): the same hits, with fewer rows
    /// read at full precision.
    #[test]
    fn pruned_scans_return_the_full_scans_hits() {
        let (views, dim, steps) = (3, 48, 400);
        for (realistic, compact) in [(true, false), (false, false), (true, true), (false, true)] {
            let ts = if realistic {
                pooled(10, steps, views, dim)
            } else {
                let spec = Spec {
                    trajectories: 10,
                    steps,
                    views,
                    dim,
                    noise: 1.0,
                    seed: 21,
                    ..Spec::default()
                };
                synthetic::trajectories(&spec)
            };
            for dtype in [Dtype::F32, Dtype::F16] {
                let memory = Arc::new(
                    Memory::build(
                        &ts,
                        BuildOptions {
                            chunk_steps: 4,
                            dtype,
                            shard_entries: Some(1500),
                            compact,
                        },
                    )
                    .unwrap(),
                );
                let mut full = CpuBackend::new(
                    memory.clone(),
                    CpuOptions {
                        threads: 1,
                        prune: false,
                        ..CpuOptions::default()
                    },
                )
                .unwrap();
                let queries = if realistic {
                    let q = synthetic::pooled_features(3, views, dim, 99, steps);
                    normalised(&q, dim)
                } else {
                    synthetic::unit_queries(steps, views, dim, 5).0
                };
                let cd = views * dim;
                let ranges = [100..900u32, 1200..3300];
                let segments: Vec<Range<u32>> = memory
                    .trajectories()
                    .iter()
                    .map(|t| t.entry_range())
                    .collect();
                let mut configs = vec![(1, None), (2, None)];
                if compact {
                    configs.extend(
                        CompactIsa::all_available()
                            .into_iter()
                            .map(|i| (1, Some(i))),
                    );
                }
                for (threads, compact_isa) in configs {
                    let mut pruned = CpuBackend::new(
                        memory.clone(),
                        CpuOptions {
                            threads,
                            parallel_min_bytes: 0,
                            compact_isa,
                            ..CpuOptions::default()
                        },
                    )
                    .unwrap();
                    assert_eq!(pruned.compact_isa().is_some(), compact);
                    let mut untiered = CpuBackend::new(
                        memory.clone(),
                        CpuOptions {
                            threads: 1,
                            compact: false,
                            ..CpuOptions::default()
                        },
                    )
                    .unwrap();
                    let (mut want, mut got) = (Vec::new(), Vec::new());
                    let (mut bytes_full, mut bytes_pruned) = (0u64, 0u64);
                    let (mut full_rows, mut full_rows_untiered, mut compact_rows) = (0, 0, 0);
                    for step in (0..steps).step_by(37) {
                        let q = &queries[step * cd..(step + 1) * cd];
                        for k in [1, 16, 40] {
                            for scope in [Scope::All, Scope::Ranges(&ranges)] {
                                full.top_k(q, scope, k, &mut want).unwrap();
                                pruned.top_k(q, scope, k, &mut got).unwrap();
                                assert_eq!(got, want, "realistic={realistic} {dtype} threads={threads} step {step} k={k}");
                                if matches!(scope, Scope::All) {
                                    bytes_full += full.last_bytes_scored();
                                    bytes_pruned += pruned.last_bytes_scored();
                                    full_rows += pruned.rows_scored.load(Ordering::Relaxed);
                                    compact_rows += pruned.compact_scored.load(Ordering::Relaxed);
                                    untiered.top_k(q, scope, k, &mut got).unwrap();
                                    assert_eq!(got, want);
                                    full_rows_untiered +=
                                        untiered.rows_scored.load(Ordering::Relaxed);
                                }
                                let kth = want[0].last().unwrap().score;
                                for floor in [
                                    f32::NEG_INFINITY,
                                    kth - 0.05,
                                    kth - 1e-6,
                                    kth,
                                    kth + 1e-4,
                                    2.0,
                                ] {
                                    pruned.top_k_above(q, scope, k, floor, &mut got).unwrap();
                                    let above: Vec<Hit> = want[0]
                                        .iter()
                                        .copied()
                                        .filter(|h| h.score >= floor)
                                        .collect();
                                    assert_eq!(got[0], above, "realistic={realistic} {dtype} threads={threads} step {step} k={k} floor {floor}");
                                }
                            }
                            full.top_k_per_segment(q, &segments, k, &mut want).unwrap();
                            pruned.top_k_per_segment(q, &segments, k, &mut got).unwrap();
                            assert_eq!(
                                got, want,
                                "per segment: realistic={realistic} {dtype} step {step} k={k}"
                            );
                        }
                    }
                    // Bytes, not time: on pooled features most rows are settled by one view.
                    let ratio = bytes_pruned as f64 / bytes_full as f64;
                    assert!(
                        ratio <= 1.0,
                        "pruning read more than the full scan ({ratio})"
                    );
                    if realistic && !compact {
                        assert!(
                            ratio < 0.6,
                            "{dtype}: pruning read {ratio} of the full scan's bytes"
                        );
                    }
                    if compact {
                        // The tier was read, and it settled rows: fewer full-precision rows.
                        assert!(compact_rows > 0, "{compact_isa:?}: the tier was not used");
                        assert!(
                            full_rows < full_rows_untiered,
                            "realistic={realistic} {dtype} {compact_isa:?}: {full_rows} rows at full precision with the tier, {full_rows_untiered} without"
                        );
                    } else {
                        assert_eq!(compact_rows, 0);
                    }
                }
            }
        }
    }

    /// The shared bound's key orders floats as they compare.
    #[test]
    fn order_keys_sort_like_floats() {
        let xs = [
            f32::NEG_INFINITY,
            -2.0,
            -1e-30,
            -0.0,
            0.0,
            1e-30,
            0.5,
            1.0,
            f32::INFINITY,
        ];
        for w in xs.windows(2) {
            assert!(order_key(w[0]) <= order_key(w[1]), "{} {}", w[0], w[1]);
        }
        for x in xs {
            assert_eq!(from_order_key(order_key(x)).to_bits(), x.to_bits());
        }
    }

    /// f16 storage moves every exact score by at most 1e-3 (the bound for unit vectors is
    /// 2^-11 per view from rounding each element, plus f32 accumulation; min over views keeps it).
    #[test]
    fn f16_scores_stay_within_1e_3_of_f32() {
        let spec = Spec {
            trajectories: 3,
            steps: 200,
            dim: 1024,
            views: 3,
            seed: 5,
            ..Spec::default()
        };
        let ts = synthetic::trajectories(&spec);
        let build = |dtype| {
            Memory::build(
                &ts,
                BuildOptions {
                    chunk_steps: 4,
                    dtype,
                    shard_entries: None,
                    compact: false,
                },
            )
            .unwrap()
        };
        let (m32, m16) = (build(Dtype::F32), build(Dtype::F16));
        let (_, q64) = synthetic::unit_queries(4, 3, 1024, 99);
        let mut row = vec![0f64; 1024];
        let mut worst = 0f64;
        for j in 0..4 {
            let q = &q64[j * 3072..(j + 1) * 3072];
            for e in 0..m32.len() as u32 {
                let a = crate::retrieval::exact_score(&m32, q, e, 3, 1024, &mut row);
                let b = crate::retrieval::exact_score(&m16, q, e, 3, 1024, &mut row);
                worst = worst.max((a - b).abs());
            }
        }
        assert!(worst < 1e-3, "f16 moved a score by {worst}");
    }

    /// A single-threaded backend of instruction set `isa`.
    fn single_thread(m: Arc<Memory>, isa: Isa) -> Box<dyn RetrievalBackend> {
        let options = CpuOptions {
            threads: 1,
            isa: Some(isa),
            ..CpuOptions::default()
        };
        Box::new(CpuBackend::new(m, options).unwrap())
    }

    #[test]
    fn conformance_every_isa_single_thread() {
        for isa in Isa::all_available() {
            conformance::run_small(&mut |m| single_thread(m, isa), 64);
        }
    }

    /// The whole suite (near-ties, floors, duplicates included) with the rotated-prefix tier
    /// built for every memory, however small (this CPU's best int8 kernel; the kernels are
    /// compared with each other above).
    #[test]
    fn conformance_with_the_prefix_tier() {
        {
            let isa = CompactIsa::detect();
            conformance::run_all(&mut |m| {
                let b = CpuBackend::new(
                    m,
                    CpuOptions {
                        threads: 2,
                        parallel_min_bytes: 0,
                        compact_isa: Some(isa),
                        prefix_min_entries: 0,
                        prefix_min_dim: 0,
                        ..CpuOptions::default()
                    },
                )
                .unwrap();
                assert!(b.has_prefix());
                Box::new(b)
            });
        }
    }

    /// Issue 33: near-tied memories in both modes (window initialisation, the choice of
    /// trajectories, windowed and global top-K, calibration) against the f64 definition, over
    /// many seeds, for every instruction set.
    #[test]
    fn near_ties_in_both_modes_equal_the_f64_definition_over_many_seeds() {
        for isa in Isa::all_available() {
            conformance::run_policy_near_ties(
                &mut |m| single_thread(m, isa),
                &conformance::NEAR_TIE_SPREADS,
                6,
            );
        }
    }

    #[test]
    fn conformance_multi_thread() {
        conformance::run_all(&mut |m| {
            Box::new(
                CpuBackend::new(
                    m,
                    CpuOptions {
                        threads: 2,
                        parallel_min_bytes: 0,
                        ..CpuOptions::default()
                    },
                )
                .unwrap(),
            )
        });
    }
}
