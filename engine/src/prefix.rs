//! The rotated-prefix tier: a few dozen bytes per row that rule most rows out before the int8
//! codes or the stored rows are read (issue 13, beyond the compact tier).
//!
//! Pooled CNN features concentrate their energy in few directions: a large common component,
//! a handful of task phases, the scenes of the demonstrations. Per view, the tier keeps a
//! basis `B` (`P x D`, `P` = [`WIDTH`] or `D` when smaller) of the top eigenvectors of the
//! memory's uncentred second-moment matrix (from a sample of rows), and per row the int8 codes
//! of `B x` with the compact tier's quantisation ([`crate::compact`]) plus a bound on the part
//! of `x` that `B` does not see. A query reads `P` bytes and a 24-byte record per row instead
//! of `D` bytes (the int8 tier) or `2 D` (f16 rows).
//!
//! # The bound
//!
//! Let `M = B^T B`. The basis is scaled until `sigma_max(B) <= 1` is certified (Gershgorin on
//! `B B^T`, evaluated in f64 with its rounding error), so `I - M` is positive semi-definite
//! whatever the eigensolver's accuracy, and by Cauchy-Schwarz in the semi-norm of `I - M`
//!
//! ```text
//! <x, q> = <B x, B q> + x^T (I - M) q <= <B x, B q> + t_x t_q,
//! t_x^2 = ||x||^2 - ||B x||^2 (>= 0), likewise t_q.
//! ```
//!
//! `B x` is computed by an f32 matrix product: each component lies within `gamma_D ||x||` of
//! the exact value (Higham 3.1, `||b_i|| <= 1`), so the computed `y` is within
//! `delta_x = sqrt(P) gamma_D ||x||` of `B x`. With `y ~ a q` (codes `q`, error `r_x`), the
//! row keeps `E_x >= r_x + delta_x >= ||B x - a q||`, `N_x >= ||B x||`, `t_x` (from an upper
//! bound on `||x||` and a lower bound on `||B x||`) and `n_x >= ||x||`; the query likewise
//! (its projection in f64, then rounded to f32 and quantised). Then
//!
//! ```text
//! <B x, B q> <= a b <q, p> + E_x N_q + N_x E_q + E_x E_q
//! ```
//!
//! as in the compact tier, and the f32 scan score of the row is within `gamma_{D+1} n_x n_q` of
//! `<x, q>`. [`upper_bound`] adds these: a row whose bound is below the scan's threshold would
//! have been dropped by the exhaustive scan, so skipping it changes nothing, and any basis
//! (even a poor one) gives the same answer; a good one only prunes more.
//!
//! The tier is derived from the stored rows when a CPU backend opens a memory (nothing is
//! stored in the file): one f32 product of the rows with `B^T`, plus an eigendecomposition of a
//! `D x D` matrix per view.

use bytemuck::{Pod, Zeroable};
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};
use rayon::prelude::*;

use crate::compact::{self, up_f32, CompactIsa, QueryBound};
use crate::memory::{Memory, ViewRows};

/// Components of the prefix (`P`) when `D` is larger.
pub const WIDTH: usize = 64;
/// Memories with smaller embeddings get no prefix tier by default (the int8 tier already
/// reads few bytes there).
pub const MIN_DIM: usize = 256;
/// Memories with fewer entries get no prefix tier by default (building it would cost more
/// than it saves).
pub const MIN_ENTRIES: usize = 4096;
/// Rows sampled per view for the basis.
const SAMPLE_ROWS: usize = 4096;
/// Rows projected per matrix product.
const PROJECT_ROWS: usize = 2048;
/// A query uses the tier only when `t_q` times the view's median `t_x` is at most this: above
/// it the bound is too loose to rule rows out (random views), and reading the prefix would only
/// add bytes. A choice of speed, not of correctness.
pub const MAX_TAIL_PRODUCT: f64 = 0.1;
/// A view whose sampled rows have a median `t_x` above this gets no prefix rows (random
/// views: the basis sees little of them, so no query could use the tier); its queries never
/// use the tier.
pub const MAX_MEDIAN_TAIL: f64 = 0.5;

/// Per-row record of the prefix tier (24 bytes, beside the `WIDTH` codes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct PrefixRecord {
    /// `a`: `B x` is `a * codes` up to `err`.
    pub scale: f32,
    /// `E_x >= ||B x - a q||`.
    pub err: f32,
    /// `N_x >= ||B x||`.
    pub norm: f32,
    /// `sum_i q_i`.
    pub code_sum: i32,
    /// `t_x >= sqrt(||x||^2 - ||B x||^2)`.
    pub tail: f32,
    /// `n_x >= ||x||`.
    pub full_norm: f32,
}

/// A query view's projection: its unsigned codes live beside it, this holds the bound terms.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PrefixQuery {
    /// `b`.
    pub scale: f64,
    /// `E_q`.
    pub err: f64,
    /// `N_q`.
    pub norm: f64,
    /// `t_q`.
    pub tail: f64,
    /// `n_q`.
    pub full_norm: f64,
    /// Whether the bound is tight enough to be worth reading (see [`MAX_TAIL_PRODUCT`]).
    pub selective: bool,
}

/// One `(shard, view)` block of the tier.
#[derive(Debug, Clone, Default)]
pub struct PrefixBlock {
    /// `[rows][WIDTH]` codes (zero padding past `P`).
    pub codes: Vec<i8>,
    /// Per row.
    pub records: Vec<PrefixRecord>,
}

/// The tier of one memory (see the module docs).
#[derive(Debug, Clone)]
pub struct PrefixTier {
    dim: usize,
    views: usize,
    p: usize,
    /// Per view: `B`, `[P][D]` row-major.
    bases: Vec<Vec<f32>>,
    /// Per view: the median of the rows' `t_x`.
    median_tail: Vec<f64>,
    /// Block `shard * views + view`.
    blocks: Vec<PrefixBlock>,
}

/// Unit roundoff of f64.
const U64: f64 = 1.0 / (1u64 << 53) as f64;

/// `gamma_n` of f64.
fn gamma64(n: usize) -> f64 {
    let n = n as f64;
    n * U64 / (1.0 - n * U64)
}

/// `gamma_n` of f32.
fn gamma32(n: usize) -> f64 {
    compact::f32_dot_gamma(n.saturating_sub(1))
}

/// Rows `r0..r0 + n` of `rows` (`D` wide), widened to f32 into `out`.
fn widen(rows: &ViewRows<'_>, d: usize, r0: usize, n: usize, out: &mut Vec<f32>) {
    out.clear();
    match rows {
        ViewRows::F32(x) => out.extend_from_slice(&x[r0 * d..(r0 + n) * d]),
        ViewRows::F16(x) => out.extend(x[r0 * d..(r0 + n) * d].iter().map(|v| v.to_f32())),
    }
}

/// `(shard, row in the shard)` of an entry.
pub(crate) fn shard_row(memory: &Memory, entry: u32) -> (usize, usize) {
    let shard = entry as usize / memory.shard_entries();
    (shard, (entry - memory.shard_range(shard).start) as usize)
}

/// The rows of a block.
fn block_rows(rows: &ViewRows<'_>, d: usize) -> usize {
    match rows {
        ViewRows::F32(x) => x.len() / d,
        ViewRows::F16(x) => x.len() / d,
    }
}

/// An upper bound on `sigma_max(B)^2` for `B` (`p x d`, f32 entries taken as exact): the
/// Gershgorin bound of `B B^T`, with the f64 rounding error of its entries.
pub fn sigma_max_sq_bound(basis: &[f32], p: usize, d: usize) -> f64 {
    let g = gamma64(d);
    let mut worst = 0f64;
    for i in 0..p {
        let bi = &basis[i * d..(i + 1) * d];
        let mut row = 0f64;
        for j in 0..p {
            let bj = &basis[j * d..(j + 1) * d];
            let (mut h, mut a) = (0f64, 0f64);
            for (&x, &y) in bi.iter().zip(bj) {
                let (x, y) = (x as f64, y as f64);
                h += x * y;
                a += (x * y).abs();
            }
            row += h.abs() + 2.0 * g * a;
        }
        worst = worst.max(row);
    }
    worst * (1.0 + 4.0 * gamma64(p))
}

/// The top-`p` eigenvectors of `G` (`d x d`, symmetric), scaled so that `sigma_max <= 1` is
/// certified; the first `p` coordinates when the eigensolver fails.
fn basis_from_gram(gram: &Mat<f64>, p: usize, d: usize) -> Vec<f32> {
    let mut basis = vec![0f32; p * d];
    match gram.self_adjoint_eigen(Side::Lower) {
        Ok(evd) => {
            let u = evd.U();
            // Eigenvalues ascend: the last `p` columns are the top ones.
            for i in 0..p {
                let col = d - 1 - i;
                for k in 0..d {
                    basis[i * d + k] = u[(k, col)] as f32;
                }
            }
        }
        Err(_) => {
            for i in 0..p {
                basis[i * d + i] = 1.0;
            }
        }
    }
    if basis.iter().any(|v| !v.is_finite()) {
        basis.fill(0.0);
        for i in 0..p {
            basis[i * d + i] = 1.0;
        }
    }
    for _ in 0..8 {
        let s = sigma_max_sq_bound(&basis, p, d);
        if s <= 1.0 {
            return basis;
        }
        let f = ((1.0 - 1e-6) / s.sqrt()) as f32;
        for v in &mut basis {
            *v *= f;
        }
    }
    // Not reached in practice (each pass shrinks by 1e-6 past the bound); a zero basis is
    // always valid (the bound is then the Cauchy-Schwarz bound on the whole row).
    basis.fill(0.0);
    basis
}

impl PrefixTier {
    /// Builds the tier of `memory` (see the module docs); `threads` for the matrix products.
    pub fn build(memory: &Memory, threads: usize) -> PrefixTier {
        let (c, d) = (memory.views(), memory.dim());
        let p = WIDTH.min(d);
        let par = if threads > 1 {
            Par::rayon(threads)
        } else {
            Par::Seq
        };
        let entries = memory.len();
        let mut bases = Vec::with_capacity(c);
        let mut median_tail = Vec::with_capacity(c);
        let mut blocks = vec![PrefixBlock::default(); memory.shards() * c];
        let mut buf = Vec::new();
        for v in 0..c {
            // The basis: the uncentred second moment of a strided sample of rows.
            let s = SAMPLE_ROWS.min(entries).max(1);
            let mut sample = Vec::with_capacity(s * d);
            for i in 0..s.min(entries) {
                let (shard, row) = shard_row(memory, (i * entries / s) as u32);
                widen(&memory.block(shard, v), d, row, 1, &mut buf);
                sample.extend_from_slice(&buf);
            }
            let rows = sample.len() / d;
            let mut gram32 = Mat::<f32>::zeros(d, d);
            if rows > 0 {
                let x = MatRef::from_row_major_slice(&sample, rows, d);
                faer::linalg::matmul::matmul(
                    gram32.as_mut(),
                    Accum::Replace,
                    x.transpose(),
                    x,
                    1.0f32,
                    par,
                );
            }
            let gram = Mat::<f64>::from_fn(d, d, |i, j| {
                // Symmetrise (the product's halves may round differently).
                0.5 * (gram32[(i, j)] as f64 + gram32[(j, i)] as f64)
            });
            let basis = basis_from_gram(&gram, p, d);
            let bt = MatRef::from_row_major_slice(&basis, p, d).transpose();
            // The sample's tails first: a view the basis does not fit gets no rows.
            let mut y = vec![0f32; PROJECT_ROWS.max(rows) * p];
            let mut scratch = vec![0i8; WIDTH];
            let mut tails = Vec::with_capacity(entries);
            if rows > 0 {
                let x = MatRef::from_row_major_slice(&sample, rows, d);
                let dst = MatMut::from_row_major_slice_mut(&mut y[..rows * p], rows, p);
                faer::linalg::matmul::matmul(dst, Accum::Replace, x, bt, 1.0f32, par);
                for i in 0..rows {
                    let r = row_record(
                        &sample[i * d..(i + 1) * d],
                        &y[i * p..(i + 1) * p],
                        &mut scratch,
                    );
                    tails.push(r.tail as f64);
                }
            }
            tails.sort_unstable_by(|a, b| a.total_cmp(b));
            let sample_median = tails.get(tails.len() / 2).copied().unwrap_or(f64::INFINITY);
            tails.clear();
            if sample_median.is_nan() || sample_median > MAX_MEDIAN_TAIL {
                median_tail.push(f64::INFINITY);
                bases.push(basis);
                continue;
            }
            // Every row's projection and record.
            for shard in 0..memory.shards() {
                let rows = memory.block(shard, v);
                let n = block_rows(&rows, d);
                let mut codes = vec![0i8; n * WIDTH];
                let mut records = vec![PrefixRecord::zeroed(); n];
                // Runs of rows in parallel (the caller's rayon pool), one product each.
                codes
                    .par_chunks_mut(PROJECT_ROWS * WIDTH)
                    .zip(records.par_chunks_mut(PROJECT_ROWS))
                    .enumerate()
                    .for_each_init(
                        || (Vec::new(), vec![0f32; PROJECT_ROWS * p]),
                        |(buf, y), (ci, (cs, rs))| {
                            let (r0, m) = (ci * PROJECT_ROWS, rs.len());
                            widen(&rows, d, r0, m, buf);
                            let x = MatRef::from_row_major_slice(buf, m, d);
                            let dst = MatMut::from_row_major_slice_mut(&mut y[..m * p], m, p);
                            faer::linalg::matmul::matmul(
                                dst,
                                Accum::Replace,
                                x,
                                bt,
                                1.0f32,
                                Par::Seq,
                            );
                            for (i, r) in rs.iter_mut().enumerate() {
                                *r = row_record(
                                    &buf[i * d..(i + 1) * d],
                                    &y[i * p..(i + 1) * p],
                                    &mut cs[i * WIDTH..(i + 1) * WIDTH],
                                );
                            }
                        },
                    );
                tails.extend(records.iter().map(|r| r.tail as f64));
                blocks[shard * c + v] = PrefixBlock { codes, records };
            }
            tails.sort_unstable_by(|a, b| a.total_cmp(b));
            median_tail.push(tails.get(tails.len() / 2).copied().unwrap_or(f64::INFINITY));
            bases.push(basis);
        }
        PrefixTier {
            dim: d,
            views: c,
            p,
            bases,
            median_tail,
            blocks,
        }
    }

    /// `P`.
    pub fn prefix_dim(&self) -> usize {
        self.p
    }

    /// Bytes of one row of the tier (codes and record).
    pub fn row_bytes(&self) -> usize {
        WIDTH + std::mem::size_of::<PrefixRecord>()
    }

    /// Whether view `v` has prefix rows (see [`MAX_MEDIAN_TAIL`]).
    pub fn has_view(&self, v: usize) -> bool {
        self.median_tail[v].is_finite()
    }

    /// The median `t_x` of view `v`'s rows (infinite without rows).
    pub fn median_tail(&self, v: usize) -> f64 {
        self.median_tail[v]
    }

    /// Block `(shard, view)`.
    pub fn block(&self, shard: usize, view: usize) -> &PrefixBlock {
        &self.blocks[shard * self.views + view]
    }

    /// View `v`'s basis, `[P][D]`.
    pub fn basis(&self, v: usize) -> &[f32] {
        &self.bases[v]
    }

    /// Projects and quantises query view `q` (`D` f32) of view `v` into `codes` ([`WIDTH`]
    /// unsigned codes); allocates nothing.
    pub fn query(&self, v: usize, q: &[f32], codes: &mut [u8]) -> PrefixQuery {
        let (d, p) = (self.dim, self.p);
        let basis = &self.bases[v];
        let mut nq2 = 0f64;
        for &x in q {
            nq2 += x as f64 * x as f64;
        }
        if !nq2.is_finite() {
            codes.fill(compact::OFFSET as u8);
            return PrefixQuery {
                err: f64::INFINITY,
                ..PrefixQuery::default()
            };
        }
        let nq = nq2.sqrt() * (1.0 + gamma64(d + 2));
        let mut y32 = [0f32; WIDTH];
        let mut ny2 = 0f64;
        for i in 0..p {
            let mut s = 0f64;
            for (&b, &x) in basis[i * d..(i + 1) * d].iter().zip(q) {
                s += b as f64 * x as f64;
            }
            y32[i] = s as f32;
            ny2 += s * s;
        }
        // |y - B q| <= sqrt(P) gamma_D ||q|| (f64); |y32 - y| <= 2^-24 ||y||.
        let delta = (p as f64).sqrt() * gamma64(d) * nq;
        let ny = ny2.sqrt();
        let round = ny * (1.0 / (1u64 << 24) as f64) * (1.0 + 1e-6);
        let qb: QueryBound = compact::quantize_query(&y32[..p], &mut codes[..WIDTH]);
        let err = qb.err as f64 + round + delta;
        let norm = ny * (1.0 + gamma64(p + 2)) + delta;
        let lo = (ny * (1.0 - gamma64(p + 2)) - delta).max(0.0);
        let tail = ((nq * nq - lo * lo).max(0.0) + 1e-15).sqrt() * (1.0 + 1e-12);
        PrefixQuery {
            scale: qb.scale as f64,
            err,
            norm,
            tail,
            full_norm: nq,
            selective: tail * self.median_tail[v] <= MAX_TAIL_PRODUCT,
        }
    }
}

/// The record of one row `x` (exact f32 values) with its computed projection `y` (`P`), its
/// codes written to `codes` (`WIDTH`).
fn row_record(x: &[f32], y: &[f32], codes: &mut [i8]) -> PrefixRecord {
    let (d, p) = (x.len(), y.len());
    let nx2: f64 = x.iter().map(|&v| v as f64 * v as f64).sum();
    let r = compact::quantize(y, codes);
    if !nx2.is_finite() || !r.err.is_finite() {
        return PrefixRecord {
            scale: 0.0,
            err: f32::INFINITY,
            norm: f32::INFINITY,
            code_sum: 0,
            tail: f32::INFINITY,
            full_norm: f32::INFINITY,
        };
    }
    let nx = nx2.sqrt() * (1.0 + gamma64(d + 2));
    let delta = (p as f64).sqrt() * gamma32(d) * nx;
    let ny2: f64 = y.iter().map(|&v| v as f64 * v as f64).sum();
    let ny = ny2.sqrt();
    let lo = (ny * (1.0 - gamma64(p + 2)) - delta).max(0.0);
    PrefixRecord {
        scale: r.scale,
        err: up_f32(r.err as f64 + delta),
        norm: up_f32(ny * (1.0 + gamma64(p + 2)) + delta),
        code_sum: r.code_sum,
        tail: up_f32(((nx * nx - lo * lo).max(0.0) + 1e-15).sqrt()),
        full_norm: up_f32(nx),
    }
}

/// `gamma_{D+1}` of f32 for the scan's dot products of dimension `d` (the conversion from the
/// exact inner product to the scan's f32 score).
pub fn scan_gamma(d: usize) -> f64 {
    compact::f32_dot_gamma(d)
}

/// An upper bound on the f32 scan score of a row from its prefix record: `raw` is the kernel's
/// `sum (p_i + 128) q_i` over the `WIDTH` codes, `gamma` is [`scan_gamma`] of `D`.
#[inline]
pub fn upper_bound(raw: i32, row: &PrefixRecord, query: &PrefixQuery, gamma: f64) -> f64 {
    let dot = raw as i64 - compact::OFFSET as i64 * row.code_sum as i64;
    let (ex, nx) = (row.err as f64, row.norm as f64);
    let (eq, nq) = (query.err, query.norm);
    row.scale as f64 * query.scale * dot as f64
        + ex * nq
        + nx * eq
        + ex * eq
        + row.tail as f64 * query.tail
        + gamma * row.full_norm as f64 * query.full_norm
        + 1e-9
}

/// `out[r]` for the `out.len()` rows of `block` from `row0`: the kernel's raw products.
pub fn dots(isa: CompactIsa, q: &[u8], block: &PrefixBlock, row0: usize, out: &mut [i32]) {
    let n = out.len();
    compact::dots(
        isa,
        &q[..WIDTH],
        &block.codes[row0 * WIDTH..(row0 + n) * WIDTH],
        out,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::{BuildOptions, Dtype};
    use crate::synthetic;

    fn normalised(x: &[f32], d: usize) -> Vec<f32> {
        let mut out = x.to_vec();
        for row in out.chunks_exact_mut(d) {
            let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            for v in row {
                *v /= n;
            }
        }
        out
    }

    fn pooled_memory(d: usize, dtype: Dtype) -> Memory {
        let ts: Vec<_> = (0..6)
            .map(|i| {
                crate::trajectory::Trajectory::from_parts(
                    &format!("demo_{i}"),
                    Default::default(),
                    200,
                    2,
                    d,
                    1,
                    synthetic::pooled_features(7, 2, d, i, 200),
                    Some((0..200).map(|t| t as f32).collect()),
                    None,
                )
                .unwrap()
            })
            .collect();
        Memory::build(
            &ts,
            BuildOptions {
                chunk_steps: 4,
                dtype,
                shard_entries: Some(500),
                compact: false,
            },
        )
        .unwrap()
    }

    /// The certified bound of `B B^T`'s largest eigenvalue against hand values: an orthonormal
    /// pair gives 1 (plus rounding), a doubled row 4.
    #[test]
    fn the_sigma_bound_matches_hand_values() {
        let b = [1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0];
        let s = sigma_max_sq_bound(&b, 2, 3);
        assert!((1.0..1.0 + 1e-12).contains(&s), "{s}");
        let b = [2.0f32, 0.0, 0.0, 0.0, 1.0, 0.0];
        assert!((4.0..4.0 + 1e-12).contains(&sigma_max_sq_bound(&b, 2, 3)));
        // Rows (1, 1)/sqrt 2 and (1, -1)/sqrt 2 scaled by 1.1: Gershgorin 1.21.
        let h = 1.1 / 2f32.sqrt();
        let b = [h, h, h, -h];
        let s = sigma_max_sq_bound(&b, 2, 2);
        assert!((s - 1.21).abs() < 1e-6, "{s}");
        // A basis from the eigensolver is certified (scaled into sigma <= 1).
        let g = Mat::<f64>::from_fn(3, 3, |i, j| if i == j { 3.0 - i as f64 } else { 0.5 });
        let basis = basis_from_gram(&g, 2, 3);
        assert!(sigma_max_sq_bound(&basis, 2, 3) <= 1.0);
        let n0: f32 = basis[..3].iter().map(|v| v * v).sum();
        assert!((n0 - 1.0).abs() < 1e-5, "{n0}");
    }

    /// For every row and many queries (the memory's own pooled features, other
    /// demonstrations', random unit vectors, and an f64 reference of every quantity): the
    /// tier's bound is at least the f32 scan score, the record's terms bound what they claim,
    /// and on pooled features the bound is tight enough to prune.
    #[test]
    fn the_bound_caps_the_scan_score_and_is_tight_on_pooled_features() {
        let d = 256;
        for dtype in [Dtype::F16, Dtype::F32] {
            let memory = pooled_memory(d, dtype);
            let tier = PrefixTier::build(&memory, 1);
            assert_eq!(tier.prefix_dim(), WIDTH);
            let gamma = scan_gamma(d);
            let mut queries = normalised(&synthetic::pooled_features(7, 2, d, 40, 50), d);
            queries.extend(synthetic::unit_queries(20, 2, d, 3).0);
            let mut codes = vec![0u8; WIDTH];
            let mut raw = [0i32; 1];
            let mut tight = 0usize;
            let mut total = 0usize;
            let mut x = vec![0f64; d];
            for (qi, q) in queries.chunks_exact(2 * d).enumerate() {
                for v in 0..2 {
                    let qv = &q[v * d..(v + 1) * d];
                    let pq = tier.query(v, qv, &mut codes);
                    // The query's terms against f64.
                    let b = tier.basis(v);
                    let bq: Vec<f64> = (0..WIDTH)
                        .map(|i| (0..d).map(|k| b[i * d + k] as f64 * qv[k] as f64).sum())
                        .collect();
                    let nbq = bq.iter().map(|v| v * v).sum::<f64>().sqrt();
                    assert!(pq.norm >= nbq);
                    let nq2: f64 = qv.iter().map(|&v| v as f64 * v as f64).sum();
                    assert!(pq.tail * pq.tail >= nq2 - nbq * nbq - 1e-12);
                    for e in 0..memory.len() as u32 {
                        let (shard, row) = shard_row(&memory, e);
                        let block = tier.block(shard, v);
                        let rec = &block.records[row];
                        dots(CompactIsa::Scalar, &codes, block, row, &mut raw);
                        let cap = upper_bound(raw[0], rec, &pq, gamma);
                        memory.embedding_f64(e, v, &mut x);
                        let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
                        // The scan's f32 score (sequential f32 sum) and the exact one.
                        let s32: f32 = xf.iter().zip(qv).map(|(a, b)| a * b).sum();
                        let exact: f64 = x.iter().zip(qv).map(|(a, &b)| a * b as f64).sum();
                        assert!(
                            cap >= s32 as f64 && cap >= exact,
                            "q {qi} e {e}: {cap} < {s32}"
                        );
                        let bx: Vec<f64> = (0..WIDTH)
                            .map(|i| (0..d).map(|k| b[i * d + k] as f64 * x[k]).sum())
                            .collect();
                        let nbx = bx.iter().map(|v| v * v).sum::<f64>().sqrt();
                        assert!(rec.norm as f64 >= nbx);
                        assert!((rec.tail as f64).powi(2) >= 1.0 - nbx * nbx - 1e-9);
                        if qi < 50 {
                            total += 1;
                            tight += (cap - exact < 0.05) as usize;
                        }
                    }
                    if qi < 50 {
                        assert!(pq.selective, "pooled query {qi} view {v} not selective");
                    }
                }
            }
            // Pooled features: the bound is within 0.05 of the exact score for most rows
            // (the gap between same-phase and other frames is ~0.1-0.2).
            eprintln!(
                "{dtype:?}: {tight} of {total} tight; median tails {:.4} {:.4}",
                tier.median_tail(0),
                tier.median_tail(1)
            );
            assert!(tight * 10 >= total * 9, "{tight} of {total} tight");
        }
    }

    /// Random unit views (no low-rank structure): the basis sees about `P / D` of each row, so
    /// the tier keeps no rows for them; pooled features keep every view.
    #[test]
    fn random_views_get_no_prefix_rows() {
        let d = 256;
        let ts = synthetic::trajectories(&synthetic::Spec {
            trajectories: 4,
            steps: 300,
            views: 2,
            dim: d,
            noise: 1.0,
            seed: 5,
            ..Default::default()
        });
        let opts = BuildOptions {
            chunk_steps: 4,
            dtype: Dtype::F16,
            shard_entries: None,
            compact: false,
        };
        let memory = Memory::build(&ts, opts).unwrap();
        let tier = PrefixTier::build(&memory, 1);
        assert!(!tier.has_view(0) && !tier.has_view(1));
        let mut codes = vec![0u8; WIDTH];
        let q = synthetic::unit_queries(1, 2, d, 9).0;
        assert!(!tier.query(0, &q[..d], &mut codes).selective);
        let tier = PrefixTier::build(&pooled_memory(d, Dtype::F16), 1);
        assert!(tier.has_view(0) && tier.has_view(1));
    }

    /// Kernels agree with the portable one on the prefix codes.
    #[test]
    fn every_kernel_gives_the_portable_products() {
        let memory = pooled_memory(256, Dtype::F16);
        let tier = PrefixTier::build(&memory, 2);
        let q = normalised(&synthetic::pooled_features(7, 2, 256, 41, 3), 256);
        let mut codes = vec![0u8; WIDTH];
        tier.query(1, &q[256..512], &mut codes);
        let block = tier.block(0, 1);
        let n = block.records.len();
        let mut want = vec![0i32; n];
        dots(CompactIsa::Scalar, &codes, block, 0, &mut want);
        for isa in CompactIsa::all_available() {
            let mut got = vec![0i32; n];
            dots(isa, &codes, block, 0, &mut got);
            assert_eq!(got, want, "{isa}");
        }
    }
}
