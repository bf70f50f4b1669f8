//! AVX-512 kernels: `dense` for the narrow layers whose width is a multiple of 16, `dot_rows`
//! for the 1-wide output layer, and `tanh`, also applied by the dense kernels to their outputs
//! in the registers, before the store, and by `tanh_of_sums` to a split first layer's rows.
//!
//! The portable kernel of `gemm.rs`, compiled for AVX2, holds 2 rows of a 32-wide layer's
//! accumulators in AVX2's 16 registers. Here a block of `R` rows keeps `R × L` 16-lane
//! accumulators in AVX-512's 32 registers: each row of `w` is loaded once per block and each
//! `a[r][i]` broadcast once, so the loop issues more multiply-adds per load. `tanh` is the
//! rational approximation of `rational.rs` on 16 lanes (LLVM keeps the portable loop at 8 lanes
//! even where AVX-512 is enabled). Each computes every output by the same operations in the
//! same order as the portable code, so the two agree to the bit.
//!
//! Below them, `sgemm_order`, the 16-lane form of `avx2.rs`'s kernel of the same name, which
//! keeps sgemm's order and takes every other product of the nets, the wide layers' included
//! (with their bias and `tanh`), so those too have the same bits under either kernel set.
//! Callers check that the AVX-512 kernels are selected (`kernels.rs`).

use super::avx2::{Meet, SGEMM_KC, Start};
use std::arch::x86_64::*;

/// `c (m×N) = a (m×k) · w (k×N) + bias`, `N = 16·L`, in blocks of `R` rows, then the rows
/// left in blocks of 4, 2 and 1 (a lone row's chain of multiply-adds waits on itself, so the
/// four rows left of 100 cost as much one by one as 28 in blocks); with `T`, `tanh` applied in
/// the registers before the store.
///
/// # Safety
/// The CPU supports AVX-512F, `R ≤ 8`, `a.len() ≥ m·k`, `w.len() ≥ k·16L`, `bias.len() ≥ 16L`
/// and `c.len() ≥ m·16L`.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn dense<const L: usize, const R: usize, const T: bool>(
    m: usize,
    k: usize,
    a: &[f32],
    w: &[f32],
    bias: &[f32],
    c: &mut [f32],
) {
    let n = 16 * L;
    debug_assert!(a.len() >= m * k && w.len() >= k * n && bias.len() >= n && c.len() >= m * n);
    debug_assert!(R <= 8);
    let (a, w, c) = (a.as_ptr(), w.as_ptr(), c.as_mut_ptr());
    // SAFETY (every pointer below): offsets stay under the lengths the caller guarantees.
    let mut b = [_mm512_setzero_ps(); L];
    for (j, v) in b.iter_mut().enumerate() {
        *v = unsafe { _mm512_loadu_ps(bias.as_ptr().add(16 * j)) };
    }
    let full = m - m % R;
    let mut r = 0;
    while r < full {
        unsafe { rows::<L, R, T>(k, a.add(r * k), w, &b, c.add(r * n)) };
        r += R;
    }
    let left = m - full;
    if R > 4 && left & 4 != 0 {
        unsafe { rows::<L, 4, T>(k, a.add(r * k), w, &b, c.add(r * n)) };
        r += 4;
    }
    if R > 2 && left & 2 != 0 {
        unsafe { rows::<L, 2, T>(k, a.add(r * k), w, &b, c.add(r * n)) };
        r += 2;
    }
    if R > 1 && left & 1 != 0 {
        unsafe { rows::<L, 1, T>(k, a.add(r * k), w, &b, c.add(r * n)) };
    }
}

/// `R` rows of `dense`: `a` at the block's first row (`k` apart), `c` at its first output row
/// (`16·L` apart), `b` the bias. Each output is the bias, then `k` multiply-adds in order, then
/// (`T`) `tanh`: the same operations whatever the block size.
///
/// # Safety
/// The CPU supports AVX-512F and the `R` rows of `a` and `c` and the `k` rows of `w` lie inside
/// the caller's buffers.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn rows<const L: usize, const R: usize, const T: bool>(
    k: usize,
    a: *const f32,
    w: *const f32,
    b: &[__m512; L],
    c: *mut f32,
) {
    let n = 16 * L;
    // SAFETY (every pointer below): the caller guarantees the offsets.
    let mut acc = [*b; R];
    for i in 0..k {
        let mut wi = [_mm512_setzero_ps(); L];
        for (j, v) in wi.iter_mut().enumerate() {
            *v = unsafe { _mm512_loadu_ps(w.add(i * n + 16 * j)) };
        }
        for (rr, acc_r) in acc.iter_mut().enumerate() {
            let x = _mm512_set1_ps(unsafe { *a.add(rr * k + i) });
            for j in 0..L {
                acc_r[j] = _mm512_fmadd_ps(x, wi[j], acc_r[j]);
            }
        }
    }
    for (rr, acc_r) in acc.iter().enumerate() {
        for (j, v) in acc_r.iter().enumerate() {
            let v = if T { tanh16(*v) } else { *v };
            unsafe { _mm512_storeu_ps(c.add(rr * n + 16 * j), v) };
        }
    }
}

/// `tanh` in place, 16 lanes at a time; the tail goes through the scalar `tanh_f32`.
///
/// # Safety
/// The CPU supports AVX-512F.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn tanh_inplace(xs: &mut [f32]) {
    let mut chunks = xs.chunks_exact_mut(16);
    for chunk in &mut chunks {
        // SAFETY: the chunk holds 16 floats.
        unsafe {
            let x = _mm512_loadu_ps(chunk.as_ptr());
            _mm512_storeu_ps(chunk.as_mut_ptr(), tanh16(x));
        }
    }
    for x in chunks.into_remainder() {
        *x = super::rational::tanh_f32(*x);
    }
}

/// `c (m×1) = a (m×k) · w (k×1) + bias` for `k` a multiple of 8, 16 rows at a time, by the
/// portable kernel's operations in its order: eight partial sums, sum `j` the multiply-adds of
/// inputs `j, j + 8, …` from +0, then `(bias + zero) + (((zero + s₀) + s₁) + … + s₇)`, where
/// `zero` is the portable code's empty sum (`Sum`'s starting value, also its empty tail); with
/// `T`, `tanh` of that. Rows `p` and `p + 8` of a block share a register for the partial sums,
/// and an 8×8 transpose in each half turns them into one register per partial sum with a row
/// in each lane. Returns the rows done (the blocks of 16); the rest are the caller's.
///
/// # Safety
/// The CPU supports AVX-512F, `k` is a multiple of 8, `a.len() ≥ m·k`, `w.len() ≥ k` and
/// `c.len() ≥ m`.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn dot_rows<const T: bool>(
    m: usize,
    k: usize,
    a: &[f32],
    w: &[f32],
    bias: f32,
    zero: f32,
    c: &mut [f32],
) -> usize {
    debug_assert!(k.is_multiple_of(8) && a.len() >= m * k && w.len() >= k && c.len() >= m);
    // The 128-bit blocks `lo` (0x20) or `hi` (0x31) of two registers' 256-bit halves, side by
    // side in each half: AVX's `permute2f128` on both halves at once.
    let lo = _mm512_set_epi32(27, 26, 25, 24, 11, 10, 9, 8, 19, 18, 17, 16, 3, 2, 1, 0);
    let hi = _mm512_set_epi32(31, 30, 29, 28, 15, 14, 13, 12, 23, 22, 21, 20, 7, 6, 5, 4);
    let blocks = m / 16;
    for blk in 0..blocks {
        let mut acc = [_mm512_setzero_ps(); 8];
        for chunk in (0..k).step_by(8) {
            // SAFETY: `chunk + 8 ≤ k`, and rows `16·blk + p`, `16·blk + p + 8` (`p < 8`) lie
            // inside `a` (`m ≥ 16·(blk + 1)`).
            unsafe {
                let wv = _mm512_broadcast_f64x4(_mm256_castps_pd(_mm256_loadu_ps(
                    w.as_ptr().add(chunk),
                )));
                for (p, s) in acc.iter_mut().enumerate() {
                    let row = a.as_ptr().add((16 * blk + p) * k + chunk);
                    let low = _mm512_castps_pd(_mm512_castps256_ps512(_mm256_loadu_ps(row)));
                    let high = _mm256_castps_pd(_mm256_loadu_ps(row.add(8 * k)));
                    let x = _mm512_castpd_ps(_mm512_insertf64x4::<1>(low, high));
                    *s = _mm512_fmadd_ps(x, _mm512_castpd_ps(wv), *s);
                }
            }
        }
        // The 8×8 transpose of each half: `acc[p]` holds rows p and p + 8's partial sums,
        // `col[j]` then partial sum j of rows 0 … 15.
        let u = [
            _mm512_unpacklo_ps(acc[0], acc[1]),
            _mm512_unpackhi_ps(acc[0], acc[1]),
            _mm512_unpacklo_ps(acc[2], acc[3]),
            _mm512_unpackhi_ps(acc[2], acc[3]),
            _mm512_unpacklo_ps(acc[4], acc[5]),
            _mm512_unpackhi_ps(acc[4], acc[5]),
            _mm512_unpacklo_ps(acc[6], acc[7]),
            _mm512_unpackhi_ps(acc[6], acc[7]),
        ];
        let v = [
            _mm512_shuffle_ps::<0x44>(u[0], u[2]),
            _mm512_shuffle_ps::<0xEE>(u[0], u[2]),
            _mm512_shuffle_ps::<0x44>(u[1], u[3]),
            _mm512_shuffle_ps::<0xEE>(u[1], u[3]),
            _mm512_shuffle_ps::<0x44>(u[4], u[6]),
            _mm512_shuffle_ps::<0xEE>(u[4], u[6]),
            _mm512_shuffle_ps::<0x44>(u[5], u[7]),
            _mm512_shuffle_ps::<0xEE>(u[5], u[7]),
        ];
        let col = [
            _mm512_permutex2var_ps(v[0], lo, v[4]),
            _mm512_permutex2var_ps(v[1], lo, v[5]),
            _mm512_permutex2var_ps(v[2], lo, v[6]),
            _mm512_permutex2var_ps(v[3], lo, v[7]),
            _mm512_permutex2var_ps(v[0], hi, v[4]),
            _mm512_permutex2var_ps(v[1], hi, v[5]),
            _mm512_permutex2var_ps(v[2], hi, v[6]),
            _mm512_permutex2var_ps(v[3], hi, v[7]),
        ];
        let mut sum = _mm512_set1_ps(zero);
        for s in col {
            sum = _mm512_add_ps(sum, s);
        }
        let mut out = _mm512_add_ps(
            _mm512_add_ps(_mm512_set1_ps(bias), _mm512_set1_ps(zero)),
            sum,
        );
        if T {
            out = tanh16(out);
        }
        // SAFETY: `16·blk + 16 ≤ m ≤ c.len()`.
        unsafe { _mm512_storeu_ps(c.as_mut_ptr().add(16 * blk), out) };
    }
    16 * blocks
}

/// `out`'s row `r` (rows of `b.len()`) = `tanh(a(r) + b)`, 16 lanes at a time; each row's
/// tail through the scalar `tanh_f32`.
///
/// # Safety
/// The CPU supports AVX-512F.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn tanh_of_sums<'a>(b: &[f32], a: impl Fn(usize) -> &'a [f32], out: &mut [f32]) {
    let h = b.len();
    let body = h - h % 16;
    for (r, dst) in out.chunks_exact_mut(h).enumerate() {
        let src = &a(r)[..h];
        for j in (0..body).step_by(16) {
            // SAFETY: `j + 16 ≤ body ≤ h`, the length of `src`, `b` and `dst`.
            unsafe {
                let x = _mm512_add_ps(
                    _mm512_loadu_ps(src.as_ptr().add(j)),
                    _mm512_loadu_ps(b.as_ptr().add(j)),
                );
                _mm512_storeu_ps(dst.as_mut_ptr().add(j), tanh16(x));
            }
        }
        for ((d, &x), &y) in dst[body..].iter_mut().zip(&src[body..]).zip(&b[body..]) {
            *d = super::rational::tanh_f32(x + y);
        }
    }
}

/// `tanh_f32` of `rational.rs` on 16 lanes, operation for operation.
#[inline]
#[target_feature(enable = "avx512f")]
fn tanh16(x: __m512) -> __m512 {
    use super::rational::coef::*;
    // `clamp`: NaN stays NaN (`max`/`min` return their second operand when either is NaN).
    let x = _mm512_min_ps(
        _mm512_set1_ps(CLAMP),
        _mm512_max_ps(_mm512_set1_ps(-CLAMP), x),
    );
    let x2 = _mm512_mul_ps(x, x);
    let mut p = _mm512_fmadd_ps(x2, _mm512_set1_ps(A13), _mm512_set1_ps(A11));
    for c in [A9, A7, A5, A3, A1] {
        p = _mm512_fmadd_ps(x2, p, _mm512_set1_ps(c));
    }
    p = _mm512_mul_ps(p, x);
    let mut q = _mm512_fmadd_ps(x2, _mm512_set1_ps(B6), _mm512_set1_ps(B4));
    q = _mm512_fmadd_ps(x2, q, _mm512_set1_ps(B2));
    q = _mm512_fmadd_ps(x2, q, _mm512_set1_ps(B0));
    _mm512_div_ps(p, q)
}

/// `R` rows by `16·L` columns of one k-block of [`sgemm_order`]: the `kb` products of each
/// output multiply-added in order from +0, then met with the output as `meet` says, then
/// (`tanh`, on the last block) [`tanh16`], the last register's lanes outside `mask` neither
/// read nor written.
///
/// # Safety
/// The CPU supports AVX-512F and every offset the strides reach for `r < R`, `i < kb` and the
/// masked columns lies inside the caller's buffers.
#[inline]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)] // a GEMM block: three operands with their strides
unsafe fn sgemm_block<const L: usize, const R: usize>(
    kb: usize,
    a: *const f32,
    (ars, acs): (usize, usize),
    b: *const f32,
    ldb: usize,
    mask: __mmask16,
    (meet, tanh): (Meet, bool),
    c: *mut f32,
    ldc: usize,
) {
    let lane_mask = |j: usize| if j + 1 == L { mask } else { 0xFFFF };
    // SAFETY (every pointer below): the caller guarantees the offsets; masked lanes are not
    // touched.
    let mut acc = [[_mm512_setzero_ps(); L]; R];
    for i in 0..kb {
        let mut bi = [_mm512_setzero_ps(); L];
        for (j, v) in bi.iter_mut().enumerate() {
            *v = unsafe { _mm512_maskz_loadu_ps(lane_mask(j), b.add(i * ldb + 16 * j)) };
        }
        for (rr, acc_r) in acc.iter_mut().enumerate() {
            let x = _mm512_set1_ps(unsafe { *a.add(rr * ars + i * acs) });
            for j in 0..L {
                acc_r[j] = _mm512_fmadd_ps(x, bi[j], acc_r[j]);
            }
        }
    }
    for (rr, acc_r) in acc.iter().enumerate() {
        for (j, &v) in acc_r.iter().enumerate() {
            let m = lane_mask(j);
            let p = unsafe { c.add(rr * ldc + 16 * j) };
            let v = match meet {
                Meet::Store => v,
                Meet::AddC => _mm512_add_ps(v, unsafe { _mm512_maskz_loadu_ps(m, p) }),
                Meet::AddRow(row) => {
                    _mm512_add_ps(v, unsafe { _mm512_maskz_loadu_ps(m, row.add(16 * j)) })
                }
            };
            let v = if tanh { tanh16(v) } else { v };
            unsafe { _mm512_mask_storeu_ps(p, m, v) };
        }
    }
}

/// `c (m×n) = start + A·B` by sgemm's arithmetic, without its packing: `A` (`m×k`) read
/// through the strides `(ars, acs)`, `B` row-major with rows `ldb` apart, `c` row-major `m×n`.
///
/// matrixmultiply's FMA sgemm sums `k` in blocks of 256: within a block each output's
/// products are multiply-added in order from +0; the first block's sum is the output (or is
/// added to what `c` holds, one rounding, when the start is `c`) and each later block's sum is
/// added to it. Here every output takes the same operations in the same order, so the two
/// agree to the bit (tested against sgemm in `gemm.rs`); with `tanh`, [`tanh16`] of each
/// output after its last block, before the store. Small products were dominated by sgemm
/// packing its operands, and allocating a buffer for them, on every call. Panels of 64
/// columns (6 rows × 4 registers), then of 16, the last of them masked.
///
/// # Safety
/// The CPU supports AVX-512F; `k > 0`; `A` holds every `a[r·ars + i·acs]` for `r < m`,
/// `i < k`; `b` every `b[i·ldb + j]` for `i < k`, `j < n`; `c.len() ≥ m·n`; a start row has
/// `n` values.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)] // the shape, three operands and their strides
pub(super) unsafe fn sgemm_order(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    strides: (usize, usize),
    b: &[f32],
    ldb: usize,
    start: Start<'_>,
    tanh: bool,
    c: &mut [f32],
) {
    debug_assert!(k > 0 && c.len() >= m * n);
    debug_assert!(!matches!(start, Start::Row(row) if row.len() < n));
    if m == 0 || n == 0 {
        return;
    }
    let (ars, acs) = strides;
    let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let mut k0 = 0;
    // SAFETY (every call): offsets stay inside the buffers as the contract above states.
    while k0 < k {
        let kb = SGEMM_KC.min(k - k0);
        let last = tanh && k0 + kb == k;
        let (ak, bk) = unsafe { (ap.add(k0 * acs), bp.add(k0 * ldb)) };
        let mut j = 0;
        while j < n {
            let meet = (Meet::of(k0, start, j), last);
            let (bj, left) = (unsafe { bk.add(j) }, n - j);
            let wide = left >= 64;
            let width = if wide { 64 } else { left.min(16) };
            let mask: __mmask16 = if width >= 16 {
                0xFFFF
            } else {
                (1u16 << width) - 1
            };
            let mut r = 0;
            while r < m {
                let (ar, cr) = unsafe { (ak.add(r * ars), cp.add(r * n + j)) };
                let s = (ars, acs);
                let rows = match (wide, m - r) {
                    (true, 6..) => {
                        unsafe { sgemm_block::<4, 6>(kb, ar, s, bj, ldb, mask, meet, cr, n) };
                        6
                    }
                    (true, _) => {
                        unsafe { sgemm_block::<4, 1>(kb, ar, s, bj, ldb, mask, meet, cr, n) };
                        1
                    }
                    (false, 8..) => {
                        unsafe { sgemm_block::<1, 8>(kb, ar, s, bj, ldb, mask, meet, cr, n) };
                        8
                    }
                    (false, _) => {
                        unsafe { sgemm_block::<1, 1>(kb, ar, s, bj, ldb, mask, meet, cr, n) };
                        1
                    }
                };
                r += rows;
            }
            j += width;
        }
        k0 += kb;
    }
}
