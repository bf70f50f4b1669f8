//! AVX-512 kernels: `dense` for the narrow layers whose width is a multiple of 16, and `tanh`.
//!
//! The portable kernel of `gemm.rs`, compiled for AVX2, holds 2 rows of a 32-wide layer's
//! accumulators in AVX2's 16 registers. Here a block of `R` rows keeps `R × L` 16-lane
//! accumulators in AVX-512's 32 registers: each row of `w` is loaded once per block and each
//! `a[r][i]` broadcast once, so the loop issues more multiply-adds per load. `tanh` is the
//! rational approximation of `tanh.rs` on 16 lanes (LLVM keeps the portable loop at 8 lanes
//! even where AVX-512 is enabled). Each computes every output by the same operations in the
//! same order as the portable code, so the two agree to the bit. Callers check `avx512f` at
//! run time.

use std::arch::x86_64::*;

/// `c (m×N) = a (m×k) · w (k×N) + bias`, `N = 16·L`, in blocks of `R` rows.
///
/// # Safety
/// The CPU supports AVX-512F, `a.len() ≥ m·k`, `w.len() ≥ k·16L`, `bias.len() ≥ 16L` and
/// `c.len() ≥ m·16L`.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn dense<const L: usize, const R: usize>(
    m: usize,
    k: usize,
    a: &[f32],
    w: &[f32],
    bias: &[f32],
    c: &mut [f32],
) {
    let n = 16 * L;
    debug_assert!(a.len() >= m * k && w.len() >= k * n && bias.len() >= n && c.len() >= m * n);
    let (a, w, c) = (a.as_ptr(), w.as_ptr(), c.as_mut_ptr());
    // SAFETY (every pointer below): offsets stay under the lengths the caller guarantees.
    let mut b = [_mm512_setzero_ps(); L];
    for (j, v) in b.iter_mut().enumerate() {
        *v = unsafe { _mm512_loadu_ps(bias.as_ptr().add(16 * j)) };
    }
    let full = m - m % R;
    let mut r = 0;
    while r < full {
        let mut acc = [b; R];
        for i in 0..k {
            let mut wi = [_mm512_setzero_ps(); L];
            for (j, v) in wi.iter_mut().enumerate() {
                *v = unsafe { _mm512_loadu_ps(w.add(i * n + 16 * j)) };
            }
            for (rr, acc_r) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(unsafe { *a.add((r + rr) * k + i) });
                for j in 0..L {
                    acc_r[j] = _mm512_fmadd_ps(x, wi[j], acc_r[j]);
                }
            }
        }
        for (rr, acc_r) in acc.iter().enumerate() {
            for (j, v) in acc_r.iter().enumerate() {
                unsafe { _mm512_storeu_ps(c.add((r + rr) * n + 16 * j), *v) };
            }
        }
        r += R;
    }
    for r in full..m {
        let mut acc = b;
        for i in 0..k {
            let x = _mm512_set1_ps(unsafe { *a.add(r * k + i) });
            for (j, acc_j) in acc.iter_mut().enumerate() {
                *acc_j =
                    _mm512_fmadd_ps(x, unsafe { _mm512_loadu_ps(w.add(i * n + 16 * j)) }, *acc_j);
            }
        }
        for (j, v) in acc.iter().enumerate() {
            unsafe { _mm512_storeu_ps(c.add(r * n + 16 * j), *v) };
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
        *x = super::tanh::tanh_f32(*x);
    }
}

/// `tanh_f32` of `tanh.rs` on 16 lanes, operation for operation.
#[inline]
#[target_feature(enable = "avx512f")]
fn tanh16(x: __m512) -> __m512 {
    use super::tanh::coef::*;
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
