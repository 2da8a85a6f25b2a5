//! The compact scan tier: an int8 copy of a memory's embeddings with a per-row error bound
//! (issue 13, item 3), so that a scan can rule rows out after reading one byte per component
//! and rescore only the survivors from the stored f16/f32 rows.
//!
//! # Quantisation and its bound
//!
//! A stored row `x` (f16 or f32, widened exactly to f64) is kept as `x ~ a q` with the scale
//! `a = max_i |x_i| / 127` (an f32) and codes `q_i = round(x_i / a)` in `[-127, 127]`; the row
//! also keeps `r_x >= ||x - a q||_2` and `n_x >= ||x||_2` (both rounded up to f32) and
//! `sum_i q_i`. A query `y` (f32) is quantised the same way (`y ~ b p`, `r_y`, `n_y`). Then
//! `<x, y> - a b <q, p> = <e_x, y> + <x, e_y> - <e_x, e_y>` with `e_x = x - a q`,
//! `e_y = y - b p`, so by Cauchy-Schwarz
//!
//! ```text
//! |<x, y> - a b <q, p>| <= r_x n_y + n_x r_y + r_x r_y
//! ```
//!
//! `<q, p>` is an exact integer (i32 accumulation: `|<q, p>| <= 127^2 D`), and the rest is
//! evaluated in f64 from f32 inputs. A scan's f32 score of the same row lies within
//! `gamma_{D+1} n_x n_y` of `<x, y>` (Higham 3.1; the query already is f32), so
//! [`upper_bound`] bounds the score the exact scan would report: a row whose upper bound is
//! below the scan's threshold would have been dropped by that scan, and skipping it changes
//! nothing (the answer stays the full scan's, bit for bit).
//!
//! # Kernels
//!
//! `<q, p>` is computed as `sum_i (p_i + 128) q_i - 128 sum_i q_i`: the query is offset to
//! unsigned bytes, which is the operand order of AVX-512 VNNI's `vpdpbusd` (64 byte products
//! per instruction, accumulated in i32 without saturation). Rows are padded with zero codes to
//! a multiple of 64 ([`padded_dim`]); the query's padding is 128 (a zero code), so padding adds
//! nothing. Without VNNI, the AVX2 kernel splits the unsigned query bytes into their low seven
//! bits and their top bit so that `vpmaddubsw` cannot saturate, and the portable kernel
//! (vectorised by the compiler) computes the same integers. AMX tiles would only pay for
//! batches of queries (a single query against many rows is a matrix-vector product, bound by
//! memory bandwidth), and batches already take the GEMM path.

use bytemuck::{Pod, Zeroable};

/// Codes per row are padded to a multiple of this.
pub const PAD: usize = 64;
/// The query offset that makes its codes unsigned.
pub const OFFSET: i32 = 128;

/// Row width of the codes for embedding dimension `d`.
pub fn padded_dim(d: usize) -> usize {
    d.div_ceil(PAD) * PAD
}

/// Per-row quantisation record of the compact tier (16 bytes, stored beside the codes).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct RowBound {
    /// `a`: the row is `a * codes` up to `err`.
    pub scale: f32,
    /// `r_x`: an upper bound on `||x - a q||_2`.
    pub err: f32,
    /// `n_x`: an upper bound on `||x||_2`.
    pub norm: f32,
    /// `sum_i q_i`.
    pub code_sum: i32,
}

/// A quantised query view: unsigned codes `p_i + 128` (padded with 128) and its bound terms.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct QueryBound {
    /// `b`.
    pub scale: f32,
    /// `r_y`.
    pub err: f32,
    /// `n_y`.
    pub norm: f32,
}

/// Rounds a non-negative f64 up to an f32 that is at least as large.
pub(crate) fn up_f32(x: f64) -> f32 {
    let x = x * (1.0 + 1e-12);
    let f = x as f32;
    if (f as f64) < x {
        f.next_up()
    } else {
        f
    }
}

/// Quantises `x` (`codes.len() >= x.len()`; the rest is set to 0) into `codes` and returns
/// the row's record. Non-finite input gives a record whose bound is infinite (such a row is
/// never ruled out).
pub fn quantize<T: Copy + Into<f64>>(x: &[T], codes: &mut [i8]) -> RowBound {
    codes.fill(0);
    quantize_into(x, |i, q| codes[i] = q)
}

/// Quantises an f32 query view into unsigned codes (`codes.len()` = [`padded_dim`], padding
/// 128, a zero code) and returns its bound terms. Allocates nothing.
pub fn quantize_query(y: &[f32], codes: &mut [u8]) -> QueryBound {
    codes.fill(OFFSET as u8);
    let r = quantize_into(y, |i, q| codes[i] = (q as i32 + OFFSET) as u8);
    QueryBound {
        scale: r.scale,
        err: r.err,
        norm: r.norm,
    }
}

fn quantize_into<T: Copy + Into<f64>>(x: &[T], mut put: impl FnMut(usize, i8)) -> RowBound {
    let max = x.iter().fold(0f64, |m, &v| m.max(v.into().abs()));
    if !max.is_finite() {
        return RowBound {
            scale: 0.0,
            err: f32::INFINITY,
            norm: f32::INFINITY,
            code_sum: 0,
        };
    }
    let scale = (max / 127.0) as f32;
    let a = scale as f64;
    let (mut e2, mut n2, mut sum) = (0f64, 0f64, 0i32);
    for (i, &v) in x.iter().enumerate() {
        let v: f64 = v.into();
        let q = if a > 0.0 {
            (v / a).round().clamp(-127.0, 127.0)
        } else {
            0.0
        };
        put(i, q as i8);
        sum += q as i32;
        let e = v - a * q;
        e2 += e * e;
        n2 += v * v;
    }
    RowBound {
        scale,
        err: up_f32(e2.sqrt()),
        norm: up_f32(n2.sqrt()),
        code_sum: sum,
    }
}

/// `gamma_{d+1} = (d + 1) u / (1 - (d + 1) u)` for f32's unit roundoff `u = 2^-24`: the
/// relative error of an f32 dot product of length `d` (any order, fused or not), against
/// `sum |q_i x_i| <= ||q|| ||x||`.
pub fn f32_dot_gamma(d: usize) -> f64 {
    let u = f64::powi(2.0, -24);
    let n = d as f64 + 1.0;
    n * u / (1.0 - n * u)
}

/// An upper bound on the f32 scan score of a row from its compact record: `raw` is the kernel's
/// `sum (p_i + 128) q_i`, `gamma` is [`f32_dot_gamma`] of the dimension.
#[inline]
pub fn upper_bound(raw: i32, row: &RowBound, query: &QueryBound, gamma: f64) -> f64 {
    let dot = raw as i64 - OFFSET as i64 * row.code_sum as i64;
    let (rx, nx) = (row.err as f64, row.norm as f64);
    let (ry, ny) = (query.err as f64, query.norm as f64);
    row.scale as f64 * query.scale as f64 * dot as f64
        + rx * ny
        + nx * ry
        + rx * ry
        + gamma * nx * ny
        + 1e-9
}

/// Which kernel computes the integer products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CompactIsa {
    /// Portable code.
    Scalar,
    /// AVX2 (`vpmaddubsw` on the query split in two halves, `vpmaddwd`).
    Avx2,
    /// AVX-512 VNNI (`vpdpbusd`).
    Vnni,
}

impl CompactIsa {
    /// The best kernel this CPU supports.
    pub fn detect() -> CompactIsa {
        [CompactIsa::Vnni, CompactIsa::Avx2]
            .into_iter()
            .find(|i| i.available())
            .unwrap_or(CompactIsa::Scalar)
    }

    /// Whether this CPU runs `self`.
    pub fn available(self) -> bool {
        match self {
            CompactIsa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            CompactIsa::Avx2 => is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            CompactIsa::Vnni => {
                is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx512bw")
                    && is_x86_feature_detected!("avx512vnni")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Every kernel this CPU runs.
    pub fn all_available() -> Vec<CompactIsa> {
        [CompactIsa::Scalar, CompactIsa::Avx2, CompactIsa::Vnni]
            .into_iter()
            .filter(|i| i.available())
            .collect()
    }
}

impl std::fmt::Display for CompactIsa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            CompactIsa::Scalar => "scalar",
            CompactIsa::Avx2 => "avx2",
            CompactIsa::Vnni => "avx512-vnni",
        })
    }
}

/// `out[r] = sum_i q[i] * rows[r][i]` (unsigned query codes times signed row codes, exact i32)
/// for `out.len()` rows of width `q.len()` (a multiple of [`PAD`]).
pub fn dots(isa: CompactIsa, q: &[u8], rows: &[i8], out: &mut [i32]) {
    let dp = q.len();
    assert!(dp.is_multiple_of(PAD), "query codes are not padded");
    assert_eq!(rows.len(), out.len() * dp, "rows and out disagree");
    match isa {
        // SAFETY: `available` was checked when `isa` was chosen; lengths are checked above and
        // the kernels read only within the slices.
        #[cfg(target_arch = "x86_64")]
        CompactIsa::Vnni => unsafe { x86::dots_vnni(q, rows, out) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        CompactIsa::Avx2 => unsafe { x86::dots_avx2(q, rows, out) },
        _ => dots_portable(q, rows, out),
    }
}

#[inline(always)]
fn dots_portable(q: &[u8], rows: &[i8], out: &mut [i32]) {
    let dp = q.len();
    for (o, row) in out.iter_mut().zip(rows.chunks_exact(dp)) {
        let mut acc = [0i32; 16];
        for (qc, rc) in q.chunks_exact(16).zip(row.chunks_exact(16)) {
            for j in 0..16 {
                acc[j] += qc[j] as i16 as i32 * rc[j] as i32;
            }
        }
        *o = acc.iter().sum();
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// `u * x` for unsigned `u` and signed `x` bytes, summed in i32 lanes: `vpmaddubsw` adds
    /// pairs of products in i16 with saturation, which `u` up to 255 could reach, so `u` is
    /// split into `u & 0x7f` and `u & 0x80`. Each pair then stays within i16 (at most
    /// `2 * 127 * 128 = 32512` and `2 * 128 * 128 = 32768` in magnitude, the latter only as
    /// -32768), and `vpmaddwd` by ones widens to i32 exactly.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn madd_u8i8(lo: __m256i, hi: __m256i, x: __m256i, ones: __m256i) -> __m256i {
        _mm256_add_epi32(
            _mm256_madd_epi16(_mm256_maddubs_epi16(lo, x), ones),
            _mm256_madd_epi16(_mm256_maddubs_epi16(hi, x), ones),
        )
    }

    /// How far ahead of the current byte the AVX2 kernel prefetches (256 B to 4 KiB measured,
    /// 2-4 KiB best).
    const PREFETCH_AHEAD: usize = 2048;

    /// (A plain function, not a closure: a closure in a `target_feature` function is compiled
    /// without the feature.)
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn ld(p: *const i8) -> __m256i {
        _mm256_loadu_si256(p as *const __m256i)
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn hsum_epi32(v: __m256i) -> i32 {
        let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b01_00_11_10>(s));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b10_11_00_01>(s));
        _mm_cvtsi128_si32(s)
    }

    /// Row by row, in memory order, asking for the line [`PREFETCH_AHEAD`] bytes ahead at each
    /// step. Measured on a 2-core AMD EPYC (Zen 3) VM, 50,000 rows of 1,024 codes from DRAM on
    /// 2 threads (the loop of `engine/examples/dots_speed.rs`, which then also held the
    /// candidates): 1.80 ms, against 2.67 ms with only the next row's first lines prefetched
    /// and 3.00 ms for the portable loop compiled for AVX2, this kernel's predecessor. Four
    /// interleaved rows (the VNNI kernel's order) were slower from DRAM again.
    #[target_feature(enable = "avx2")]
    pub unsafe fn dots_avx2(q: &[u8], rows: &[i8], out: &mut [i32]) {
        let dp = q.len();
        let qp = q.as_ptr();
        let rp = rows.as_ptr();
        let m7 = _mm256_set1_epi8(0x7f);
        let m8 = _mm256_set1_epi8(0x80u8 as i8);
        let ones = _mm256_set1_epi16(1);
        for (r, o) in out.iter_mut().enumerate() {
            let base = rp.add(r * dp);
            let (mut a, mut b) = (_mm256_setzero_si256(), _mm256_setzero_si256());
            let mut i = 0;
            while i < dp {
                // A prefetch never faults, whatever the address.
                _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(i + PREFETCH_AHEAD));
                let q0 = ld(qp.add(i) as *const i8);
                let q1 = ld(qp.add(i + 32) as *const i8);
                a = _mm256_add_epi32(
                    a,
                    madd_u8i8(
                        _mm256_and_si256(q0, m7),
                        _mm256_and_si256(q0, m8),
                        ld(base.add(i)),
                        ones,
                    ),
                );
                b = _mm256_add_epi32(
                    b,
                    madd_u8i8(
                        _mm256_and_si256(q1, m7),
                        _mm256_and_si256(q1, m8),
                        ld(base.add(i + 32)),
                        ones,
                    ),
                );
                i += 64;
            }
            *o = hsum_epi32(_mm256_add_epi32(a, b));
        }
    }

    /// Four rows at a time share each 64-byte load of the query.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn dots_vnni(q: &[u8], rows: &[i8], out: &mut [i32]) {
        let dp = q.len();
        let n = out.len();
        let qp = q.as_ptr();
        let rp = rows.as_ptr();
        let mut r = 0;
        while r + 4 <= n {
            let (mut a0, mut a1, mut a2, mut a3) = (
                _mm512_setzero_si512(),
                _mm512_setzero_si512(),
                _mm512_setzero_si512(),
                _mm512_setzero_si512(),
            );
            let base = rp.add(r * dp);
            // The first lines of the next group's rows: at D = 1024 a group is one 4 KiB page,
            // where the hardware prefetchers stop (as for the f16 rows, `retrieval::simd`).
            for l in 0..4 {
                _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(4 * dp + l * dp));
                _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(4 * dp + l * dp + 64));
            }
            let mut i = 0;
            while i < dp {
                let qv = _mm512_loadu_si512(qp.add(i) as *const _);
                a0 = _mm512_dpbusd_epi32(a0, qv, _mm512_loadu_si512(base.add(i) as *const _));
                a1 = _mm512_dpbusd_epi32(a1, qv, _mm512_loadu_si512(base.add(dp + i) as *const _));
                a2 = _mm512_dpbusd_epi32(
                    a2,
                    qv,
                    _mm512_loadu_si512(base.add(2 * dp + i) as *const _),
                );
                a3 = _mm512_dpbusd_epi32(
                    a3,
                    qv,
                    _mm512_loadu_si512(base.add(3 * dp + i) as *const _),
                );
                i += 64;
            }
            out[r] = _mm512_reduce_add_epi32(a0);
            out[r + 1] = _mm512_reduce_add_epi32(a1);
            out[r + 2] = _mm512_reduce_add_epi32(a2);
            out[r + 3] = _mm512_reduce_add_epi32(a3);
            r += 4;
        }
        while r < n {
            let mut a = _mm512_setzero_si512();
            let base = rp.add(r * dp);
            let mut i = 0;
            while i < dp {
                a = _mm512_dpbusd_epi32(
                    a,
                    _mm512_loadu_si512(qp.add(i) as *const _),
                    _mm512_loadu_si512(base.add(i) as *const _),
                );
                i += 64;
            }
            out[r] = _mm512_reduce_add_epi32(a);
            r += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt as _, SeedableRng as _};

    fn unit(rng: &mut rand_chacha::ChaCha8Rng, d: usize, positive: bool) -> Vec<f64> {
        let mut v: Vec<f64> = (0..d)
            .map(|_| {
                let x: f64 = rng.random_range(-1.0..1.0);
                if positive {
                    x.abs()
                } else {
                    x
                }
            })
            .collect();
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x /= n);
        v
    }

    #[test]
    fn a_hand_worked_row() {
        // x = (0.6, -0.8): a = 0.8 / 127, q = (95.25 -> 95, -127), e = 0.6 - 95 a.
        let mut codes = [0i8; 64];
        let r = quantize(&[0.6, -0.8], &mut codes);
        assert_eq!(&codes[..3], &[95, -127, 0]);
        assert_eq!(r.code_sum, -32);
        let a = (0.8f64 / 127.0) as f32 as f64;
        let e = ((0.6 - 95.0 * a).powi(2) + (-0.8 + 127.0 * a).powi(2)).sqrt();
        assert!(r.err as f64 >= e && (r.err as f64) < e * 1.0001 + 1e-12);
        assert!(r.norm as f64 >= 1.0 && (r.norm as f64) < 1.0 + 1e-6);
        // Query (1, 0): p = (127, 0), unsigned 255, 128; raw = 255*95 - 128*127.
        let mut qc = [0u8; 64];
        let qb = quantize_query(&[1.0, 0.0], &mut qc);
        assert_eq!(&qc[..3], &[255, 128, 128]);
        let mut raw = [0i32; 1];
        dots(CompactIsa::Scalar, &qc, &codes, &mut raw);
        assert_eq!(raw[0], 255 * 95 + 128 * -127);
        // <q, p> = 127 * 95; the bound holds for the true 0.6.
        let u = upper_bound(raw[0], &r, &qb, f32_dot_gamma(2));
        let approx = r.scale as f64 * qb.scale as f64 * (127.0 * 95.0);
        assert!(u >= 0.6 && u > approx && u < 0.6 + 0.02, "{u} {approx}");
    }

    #[test]
    fn every_kernel_computes_the_exact_integers() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for dp in [64, 128, 1024] {
            let n = 13;
            let q: Vec<u8> = (0..dp).map(|_| rng.random()).collect();
            let rows: Vec<i8> = (0..n * dp).map(|_| rng.random()).collect();
            let naive: Vec<i32> = rows
                .chunks(dp)
                .map(|r| r.iter().zip(&q).map(|(&a, &b)| a as i32 * b as i32).sum())
                .collect();
            for isa in CompactIsa::all_available() {
                let mut out = vec![0; n];
                dots(isa, &q, &rows, &mut out);
                assert_eq!(out, naive, "{isa} at {dp}");
            }
        }
        // The saturation corners of `vpmaddubsw`: every pair of products at its extremes
        // (query bytes 255, 128, 127 and 0 against row codes -128, -127 and 127), over more
        // rows than a group of four.
        let dp = 64;
        let q: Vec<u8> = (0..dp)
            .map(|i| [255u8, 255, 128, 128, 127, 0][i % 6])
            .collect();
        let rows: Vec<i8> = (0..7 * dp)
            .map(|i| [-128i8, -128, 127, 127, -127, -128, 127][(i / dp + i) % 7])
            .collect();
        let naive: Vec<i32> = rows
            .chunks(dp)
            .map(|r| r.iter().zip(&q).map(|(&a, &b)| a as i32 * b as i32).sum())
            .collect();
        for isa in CompactIsa::all_available() {
            let mut out = vec![0; 7];
            dots(isa, &q, &rows, &mut out);
            assert_eq!(out, naive, "{isa} at the extremes");
        }
    }

    /// The bound holds against the f64 dot product and the f32 dot product of the same row,
    /// for random unit rows (f32 and rounded to f16), positive ones and near-duplicates, at
    /// widths with and without padding; and it is not vacuous.
    #[test]
    fn the_bound_holds_for_every_row() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for d in [5, 48, 64, 1000, 1024] {
            let dp = padded_dim(d);
            let mut worst_slack = 0f64;
            for trial in 0..200 {
                let positive = trial % 2 == 0;
                let y = unit(&mut rng, d, positive);
                let mut x = if trial % 5 == 0 {
                    // A near-duplicate of the query.
                    y.iter()
                        .map(|v| v + rng.random_range(-1e-3..1e-3))
                        .collect()
                } else {
                    unit(&mut rng, d, positive)
                };
                if trial % 3 == 0 {
                    x.iter_mut()
                        .for_each(|v| *v = half::f16::from_f64(*v).to_f64());
                }
                let mut codes = vec![0i8; dp];
                let row = quantize(&x, &mut codes);
                let y32: Vec<f32> = y.iter().map(|&v| v as f32).collect();
                let mut qc = vec![0u8; dp];
                let qb = quantize_query(&y32, &mut qc);
                let mut raw = [0i32; 1];
                dots(CompactIsa::detect(), &qc, &codes, &mut raw);
                let u = upper_bound(raw[0], &row, &qb, f32_dot_gamma(d));
                let exact: f64 = x.iter().zip(&y32).map(|(a, &b)| a * b as f64).sum();
                let f32dot: f32 = x.iter().zip(&y32).map(|(&a, &b)| a as f32 * b).sum();
                assert!(
                    u >= exact && u >= f32dot as f64,
                    "d {d} trial {trial}: {u} < {exact}"
                );
                worst_slack = worst_slack.max(u - exact);
            }
            // The bound is useful: within a few hundredths of the true score at D >= 48.
            if d >= 48 {
                assert!(worst_slack < 0.05, "d {d}: slack {worst_slack}");
            }
        }
    }
}
