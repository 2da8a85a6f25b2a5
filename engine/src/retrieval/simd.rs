//! Dot-product kernels for the CPU backend with runtime CPU-feature dispatch.
//!
//! The query is f32; stored rows are f32 or f16 (widened to f32 in registers); accumulation is
//! always f32 in several independent accumulators. The instruction set is detected once, when
//! a backend is built, and matched once per block of rows, so the hot loop is straight-line code.

use half::f16;

/// The instruction set a kernel uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// Portable code (the compiler's baseline vectorisation).
    Scalar,
    /// x86-64 AVX2 + FMA + F16C.
    Avx2,
    /// x86-64 AVX-512F.
    Avx512,
}

impl Isa {
    /// The best instruction set this CPU supports.
    pub fn detect() -> Isa {
        [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .find(|i| i.available())
            .unwrap_or(Isa::Scalar)
    }

    /// Whether this CPU can run the kernels of `self`.
    pub fn available(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                is_x86_feature_detected!("avx2")
                    && is_x86_feature_detected!("fma")
                    && is_x86_feature_detected!("f16c")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Every instruction set this CPU supports (for tests that compare them).
    pub fn all_available() -> Vec<Isa> {
        [Isa::Scalar, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|i| i.available())
            .collect()
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        })
    }
}

/// How a block score combines with what `out` already holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Combine {
    /// `out[r] = dot(q, row r)` (the first view).
    Set,
    /// `out[r] = min(out[r], dot(q, row r))` (every further view).
    Min,
}

/// Scores `rows` (`out.len()` rows of width `q.len()`, row-major f32) against `q`.
pub fn score_rows_f32(isa: Isa, q: &[f32], rows: &[f32], out: &mut [f32], combine: Combine) {
    let d = q.len();
    assert_eq!(rows.len(), out.len() * d, "rows and out disagree");
    match isa {
        // SAFETY: `Isa::available` was checked when the backend chose `isa`; slices are
        // length-checked above and the kernels only read within them.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::rows_f32_avx512(q, rows, out, combine) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2 => unsafe { x86::rows_f32_avx2(q, rows, out, combine) },
        _ => {
            for (o, row) in out.iter_mut().zip(rows.chunks_exact(d)) {
                apply(o, dot_f32_scalar(q, row), combine);
            }
        }
    }
}

/// Scores f16 `rows` against an f32 `q`.
pub fn score_rows_f16(isa: Isa, q: &[f32], rows: &[f16], out: &mut [f32], combine: Combine) {
    let d = q.len();
    assert_eq!(rows.len(), out.len() * d, "rows and out disagree");
    match isa {
        // SAFETY: see `score_rows_f32`.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::rows_f16_avx512(q, rows, out, combine) },
        // SAFETY: see `score_rows_f32`.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::rows_f16_avx2(q, rows, out, combine) },
        _ => {
            use half::slice::HalfFloatSliceExt as _;
            let mut buf = [0f32; 256];
            for (o, row) in out.iter_mut().zip(rows.chunks_exact(d)) {
                let mut acc = 0f32;
                for (qc, rc) in q.chunks(256).zip(row.chunks(256)) {
                    rc.convert_to_f32_slice(&mut buf[..rc.len()]);
                    acc += dot_f32_scalar(qc, &buf[..rc.len()]);
                }
                apply(o, acc, combine);
            }
        }
    }
}

#[inline(always)]
fn apply(o: &mut f32, v: f32, combine: Combine) {
    *o = match combine {
        Combine::Set => v,
        Combine::Min => o.min(v),
    };
}

/// Portable dot product with eight independent accumulators (vectorisable without fast-math).
pub fn dot_f32_scalar(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for j in 0..8 {
            acc[j] += x[j] * y[j];
        }
    }
    let mut s = (acc[0] + acc[4]) + (acc[1] + acc[5]) + (acc[2] + acc[6]) + (acc[3] + acc[7]);
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        s += x * y;
    }
    s
}

/// Asks for the cache lines of `bytes` bytes from `p` (at most 32 lines): a hint for a row that
/// will be read next, when rows are read one at a time out of order (survivors of pruning),
/// where the hardware prefetchers cannot guess the address. A prefetch never faults, whatever
/// the address; elsewhere than x86-64 this does nothing.
#[inline(always)]
pub fn prefetch(p: *const u8, bytes: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        for l in 0..bytes.div_ceil(64).min(32) {
            // SAFETY: a prefetch only hints the cache; it reads nothing and never faults.
            #[allow(unused_unsafe)]
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(l * 64) as *const i8)
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (p, bytes);
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{apply, Combine};
    use half::f16;
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn dot_f32_avx512(q: *const f32, x: *const f32, d: usize) -> f32 {
        let (mut a0, mut a1, mut a2, mut a3) = (
            _mm512_setzero_ps(),
            _mm512_setzero_ps(),
            _mm512_setzero_ps(),
            _mm512_setzero_ps(),
        );
        let mut i = 0;
        while i + 64 <= d {
            a0 = _mm512_fmadd_ps(_mm512_loadu_ps(q.add(i)), _mm512_loadu_ps(x.add(i)), a0);
            a1 = _mm512_fmadd_ps(
                _mm512_loadu_ps(q.add(i + 16)),
                _mm512_loadu_ps(x.add(i + 16)),
                a1,
            );
            a2 = _mm512_fmadd_ps(
                _mm512_loadu_ps(q.add(i + 32)),
                _mm512_loadu_ps(x.add(i + 32)),
                a2,
            );
            a3 = _mm512_fmadd_ps(
                _mm512_loadu_ps(q.add(i + 48)),
                _mm512_loadu_ps(x.add(i + 48)),
                a3,
            );
            i += 64;
        }
        while i + 16 <= d {
            a0 = _mm512_fmadd_ps(_mm512_loadu_ps(q.add(i)), _mm512_loadu_ps(x.add(i)), a0);
            i += 16;
        }
        let mut s =
            _mm512_reduce_add_ps(_mm512_add_ps(_mm512_add_ps(a0, a1), _mm512_add_ps(a2, a3)));
        while i < d {
            s += *q.add(i) * *x.add(i);
            i += 1;
        }
        s
    }

    /// Lines of the next row prefetched before a row is scored.
    const PREFETCH_LINES: usize = 4;

    /// Asks for the first lines of the row after the current one. Rows are scanned in order,
    /// but at D = 1024 an f32 row is one 4 KiB page (an f16 row half of one), and the hardware
    /// prefetchers stop at page boundaries: without this hint every page starts with a
    /// full-latency miss, which dominates short scans from DRAM (policy-mode windows).
    /// A prefetch never faults, whatever the address.
    #[inline(always)]
    unsafe fn prefetch_row(p: *const u8, row_bytes: usize) {
        let lines = row_bytes.div_ceil(64).min(PREFETCH_LINES);
        for l in 0..lines {
            _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(l * 64) as *const i8);
        }
    }

    /// Sixteen f16 values widened to f32. (A plain function, not a closure: a closure inside a
    /// `target_feature` function is compiled without the feature and the intrinsic would not be
    /// inlined.)
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn load_ph16(p: *const u16) -> __m512 {
        _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i))
    }

    /// Eight f16 values widened to f32.
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn load_ph8(p: *const u16) -> __m256 {
        _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn dot_f16_avx512(q: *const f32, x: *const u16, d: usize) -> f32 {
        let (mut a0, mut a1, mut a2, mut a3) = (
            _mm512_setzero_ps(),
            _mm512_setzero_ps(),
            _mm512_setzero_ps(),
            _mm512_setzero_ps(),
        );
        let mut i = 0;
        while i + 64 <= d {
            a0 = _mm512_fmadd_ps(_mm512_loadu_ps(q.add(i)), load_ph16(x.add(i)), a0);
            a1 = _mm512_fmadd_ps(_mm512_loadu_ps(q.add(i + 16)), load_ph16(x.add(i + 16)), a1);
            a2 = _mm512_fmadd_ps(_mm512_loadu_ps(q.add(i + 32)), load_ph16(x.add(i + 32)), a2);
            a3 = _mm512_fmadd_ps(_mm512_loadu_ps(q.add(i + 48)), load_ph16(x.add(i + 48)), a3);
            i += 64;
        }
        while i + 16 <= d {
            a0 = _mm512_fmadd_ps(_mm512_loadu_ps(q.add(i)), load_ph16(x.add(i)), a0);
            i += 16;
        }
        let mut s =
            _mm512_reduce_add_ps(_mm512_add_ps(_mm512_add_ps(a0, a1), _mm512_add_ps(a2, a3)));
        while i < d {
            s += *q.add(i) * f16::from_bits(*x.add(i)).to_f32();
            i += 1;
        }
        s
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum256(v: __m256) -> f32 {
        let lo = _mm256_castps256_ps128(v);
        let hi = _mm256_extractf128_ps(v, 1);
        let s = _mm_add_ps(lo, hi);
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn dot_f32_avx2(q: *const f32, x: *const f32, d: usize) -> f32 {
        let (mut a0, mut a1, mut a2, mut a3) = (
            _mm256_setzero_ps(),
            _mm256_setzero_ps(),
            _mm256_setzero_ps(),
            _mm256_setzero_ps(),
        );
        let mut i = 0;
        while i + 32 <= d {
            a0 = _mm256_fmadd_ps(_mm256_loadu_ps(q.add(i)), _mm256_loadu_ps(x.add(i)), a0);
            a1 = _mm256_fmadd_ps(
                _mm256_loadu_ps(q.add(i + 8)),
                _mm256_loadu_ps(x.add(i + 8)),
                a1,
            );
            a2 = _mm256_fmadd_ps(
                _mm256_loadu_ps(q.add(i + 16)),
                _mm256_loadu_ps(x.add(i + 16)),
                a2,
            );
            a3 = _mm256_fmadd_ps(
                _mm256_loadu_ps(q.add(i + 24)),
                _mm256_loadu_ps(x.add(i + 24)),
                a3,
            );
            i += 32;
        }
        while i + 8 <= d {
            a0 = _mm256_fmadd_ps(_mm256_loadu_ps(q.add(i)), _mm256_loadu_ps(x.add(i)), a0);
            i += 8;
        }
        let mut s = hsum256(_mm256_add_ps(_mm256_add_ps(a0, a1), _mm256_add_ps(a2, a3)));
        while i < d {
            s += *q.add(i) * *x.add(i);
            i += 1;
        }
        s
    }

    /// How far ahead of the current byte the AVX2 f16 kernel prefetches in a run of
    /// contiguous rows (two rows at D = 1024). On a 2-core AMD EPYC (Zen 3) VM the 1M-entry full
    /// scan reached 0.80-0.86 of the read bandwidth with it, 0.65-0.74 with only the next row's
    /// first lines prefetched (BENCHMARKS.md).
    const F16_AHEAD: usize = 4096;

    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn dot_f16_avx2<const AHEAD: bool>(q: *const f32, x: *const u16, d: usize) -> f32 {
        let (mut a0, mut a1, mut a2, mut a3) = (
            _mm256_setzero_ps(),
            _mm256_setzero_ps(),
            _mm256_setzero_ps(),
            _mm256_setzero_ps(),
        );
        let mut i = 0;
        while i + 32 <= d {
            if AHEAD {
                // A prefetch never faults, whatever the address.
                _mm_prefetch::<_MM_HINT_T0>((x as *const i8).wrapping_add(2 * i + F16_AHEAD));
            }
            a0 = _mm256_fmadd_ps(_mm256_loadu_ps(q.add(i)), load_ph8(x.add(i)), a0);
            a1 = _mm256_fmadd_ps(_mm256_loadu_ps(q.add(i + 8)), load_ph8(x.add(i + 8)), a1);
            a2 = _mm256_fmadd_ps(_mm256_loadu_ps(q.add(i + 16)), load_ph8(x.add(i + 16)), a2);
            a3 = _mm256_fmadd_ps(_mm256_loadu_ps(q.add(i + 24)), load_ph8(x.add(i + 24)), a3);
            i += 32;
        }
        while i + 8 <= d {
            a0 = _mm256_fmadd_ps(_mm256_loadu_ps(q.add(i)), load_ph8(x.add(i)), a0);
            i += 8;
        }
        let mut s = hsum256(_mm256_add_ps(_mm256_add_ps(a0, a1), _mm256_add_ps(a2, a3)));
        while i < d {
            s += *q.add(i) * f16::from_bits(*x.add(i)).to_f32();
            i += 1;
        }
        s
    }

    /// # Safety
    /// The CPU supports AVX-512F; `rows.len() == out.len() * q.len()`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn rows_f32_avx512(q: &[f32], rows: &[f32], out: &mut [f32], combine: Combine) {
        let d = q.len();
        for (r, o) in out.iter_mut().enumerate() {
            let row = rows.as_ptr().add(r * d);
            prefetch_row(row.wrapping_add(d) as *const u8, d * 4);
            apply(o, dot_f32_avx512(q.as_ptr(), row, d), combine);
        }
    }

    /// # Safety
    /// The CPU supports AVX-512F; `rows.len() == out.len() * q.len()`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn rows_f16_avx512(q: &[f32], rows: &[f16], out: &mut [f32], combine: Combine) {
        let d = q.len();
        let base = rows.as_ptr() as *const u16;
        for (r, o) in out.iter_mut().enumerate() {
            let row = base.add(r * d);
            prefetch_row(row.wrapping_add(d) as *const u8, d * 2);
            apply(o, dot_f16_avx512(q.as_ptr(), row, d), combine);
        }
    }

    /// # Safety
    /// The CPU supports AVX2 and FMA; `rows.len() == out.len() * q.len()`.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn rows_f32_avx2(q: &[f32], rows: &[f32], out: &mut [f32], combine: Combine) {
        let d = q.len();
        for (r, o) in out.iter_mut().enumerate() {
            let row = rows.as_ptr().add(r * d);
            prefetch_row(row.wrapping_add(d) as *const u8, d * 4);
            apply(o, dot_f32_avx2(q.as_ptr(), row, d), combine);
        }
    }

    /// # Safety
    /// The CPU supports AVX2, FMA and F16C; `rows.len() == out.len() * q.len()`.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn rows_f16_avx2(q: &[f32], rows: &[f16], out: &mut [f32], combine: Combine) {
        let d = q.len();
        let base = rows.as_ptr() as *const u16;
        if out.len() == 1 {
            // One row (a survivor of pruning): the rows after it are most likely not wanted.
            apply(
                &mut out[0],
                dot_f16_avx2::<false>(q.as_ptr(), base, d),
                combine,
            );
            return;
        }
        for (r, o) in out.iter_mut().enumerate() {
            let row = base.add(r * d);
            prefetch_row(row.wrapping_add(d) as *const u8, d * 2);
            apply(o, dot_f16_avx2::<true>(q.as_ptr(), row, d), combine);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn naive(q: &[f32], x: &[f32]) -> f64 {
        q.iter().zip(x).map(|(a, b)| *a as f64 * *b as f64).sum()
    }

    proptest! {
        #[test]
        fn every_isa_matches_a_float64_dot(
            d in 1usize..300,
            rows in 1usize..5,
            seed in any::<u64>(),
        ) {
            use rand::{RngExt as _, SeedableRng as _};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let q: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let x: Vec<f32> = (0..d * rows).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let xh: Vec<f16> = x.iter().map(|v| f16::from_f32(*v)).collect();
            let xw: Vec<f32> = xh.iter().map(|v| v.to_f32()).collect();
            for isa in Isa::all_available() {
                let mut out = vec![0f32; rows];
                score_rows_f32(isa, &q, &x, &mut out, Combine::Set);
                let mut out16 = vec![0f32; rows];
                score_rows_f16(isa, &q, &xh, &mut out16, Combine::Set);
                for r in 0..rows {
                    // f32 accumulation of d products of magnitude <= 1.
                    let tol = 1e-6 * d as f64 + 1e-6;
                    let want = naive(&q, &x[r * d..(r + 1) * d]);
                    prop_assert!((out[r] as f64 - want).abs() <= tol, "{isa} f32 row {r}: {} vs {want}", out[r]);
                    let want16 = naive(&q, &xw[r * d..(r + 1) * d]);
                    prop_assert!((out16[r] as f64 - want16).abs() <= tol, "{isa} f16 row {r}: {} vs {want16}", out16[r]);
                }
                let mut m = vec![0.25f32; rows];
                score_rows_f32(isa, &q, &x, &mut m, Combine::Min);
                for r in 0..rows {
                    prop_assert!(m[r] <= 0.25 && (m[r] == 0.25 || (m[r] - out[r]).abs() < 1e-6));
                }
            }
        }
    }
}
