//! A vectorisable `tanh` for f32 (scalar `tanhf` costs ~20 ns and dominated
//! every framework on this machine), and the choice of its kernel.
//!
//! The function is the rational approximation of `rational.rs` ([`tanh_f32`]); its maximum
//! absolute error against the float64 `tanh` is a few 1e-7 (tested below). [`tanh_inplace`]
//! runs it over a slice: on x86-64 an AVX2+FMA copy of the portable loop, or the 16-lane one
//! of `avx512.rs`, is selected at run time.

pub use super::rational::tanh_f32;

#[inline(always)]
fn tanh_loop(xs: &mut [f32]) {
    for x in xs {
        *x = tanh_f32(*x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn tanh_loop_avx2(xs: &mut [f32]) {
    tanh_loop(xs)
}

/// Applies `tanh` to every element in place.
pub fn tanh_inplace(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if super::kernels::avx512() {
            // SAFETY: the CPU supports AVX-512F.
            unsafe { super::avx512::tanh_inplace(xs) };
            return;
        }
        if super::kernels::avx2() {
            // SAFETY: the CPU supports the features the function was compiled for.
            unsafe { tanh_loop_avx2(xs) };
            return;
        }
    }
    tanh_loop(xs)
}

#[inline(always)]
fn sums_loop<'a>(b: &[f32], a: impl Fn(usize) -> &'a [f32], out: &mut [f32]) {
    for (r, dst) in out.chunks_exact_mut(b.len()).enumerate() {
        for ((d, &x), &y) in dst.iter_mut().zip(&a(r)[..b.len()]).zip(b) {
            *d = tanh_f32(x + y);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn sums_loop_avx2<'a>(b: &[f32], a: impl Fn(usize) -> &'a [f32], out: &mut [f32]) {
    sums_loop(b, a, out)
}

/// `tanh` of sums of rows: row `r` of `out` (rows of `b.len()`) is `tanh(a(r) + b)`, each
/// element's sum rounded once and its `tanh` by [`tanh_f32`], so the result is the sums'
/// [`tanh_inplace`] to the bit, in one pass over the rows. A first layer split into a
/// per-action and a per-state part puts its rows together this way.
pub fn tanh_of_sums<'a>(b: &[f32], a: impl Fn(usize) -> &'a [f32], out: &mut [f32]) {
    assert!(
        !b.is_empty() && out.len().is_multiple_of(b.len()),
        "tanh_of_sums: rows of {} in {} outputs",
        b.len(),
        out.len()
    );
    #[cfg(target_arch = "x86_64")]
    {
        if super::kernels::avx512() {
            // SAFETY: the CPU supports AVX-512F.
            unsafe { super::avx512::tanh_of_sums(b, a, out) };
            return;
        }
        if super::kernels::avx2() {
            // SAFETY: the CPU supports the features the function was compiled for.
            unsafe { sums_loop_avx2(b, a, out) };
            return;
        }
    }
    sums_loop(b, a, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn max_error_against_f64_tanh_is_below_5e7() {
        let mut worst = 0.0f64;
        let n = 400_000;
        let mut xs: Vec<f32> = (0..=n)
            .map(|i| -10.0 + 20.0 * i as f32 / n as f32)
            .collect();
        xs.extend([
            0.0,
            -0.0,
            1e-30,
            -1e-30,
            1e-4,
            50.0,
            -50.0,
            f32::MAX,
            f32::MIN,
        ]);
        let reference: Vec<f64> = xs.iter().map(|&x| (x as f64).tanh()).collect();
        tanh_inplace(&mut xs);
        for (y, r) in xs.iter().zip(&reference) {
            worst = worst.max((*y as f64 - r).abs());
            assert!(y.abs() <= 1.0, "tanh out of range: {y}");
        }
        assert!(worst < 5e-7, "max abs error {worst:e}");
    }

    /// The vector copy the CPU selects computes exactly the scalar function, tails included.
    #[test]
    fn the_selected_loop_matches_the_scalar_function_to_the_bit() {
        let xs: Vec<f32> = (0..=4003)
            .map(|i| -9.0 + 18.0 * i as f32 / 4003.0)
            .chain([0.0, -0.0, 1e-30, f32::MAX, f32::MIN, f32::INFINITY])
            .collect();
        for len in [xs.len(), 17, 15, 1] {
            let mut ys = xs[..len].to_vec();
            tanh_inplace(&mut ys);
            for (x, y) in xs.iter().zip(&ys) {
                assert_eq!(y.to_bits(), tanh_f32(*x).to_bits(), "tanh({x})");
            }
        }
    }

    /// Each row's `tanh(a + b)` is the sum's `tanh_f32`, whatever the width (vector body and
    /// tail) and wherever the rows come from.
    #[test]
    fn tanh_of_sums_is_the_sums_tanh_to_the_bit() {
        let mut rng = crate::Rng::new(5);
        for h in [1usize, 3, 16, 17, 32, 48, 100] {
            let rows = 9;
            let mut a = vec![0.0f32; rows * h];
            let mut b = vec![0.0f32; h];
            rng.fill_normal(&mut a);
            rng.fill_normal(&mut b);
            a.iter_mut().for_each(|x| *x *= 4.0);
            a[0] = f32::NAN;
            let order = [4usize, 0, 8, 8, 1];
            let mut out = vec![0.0f32; order.len() * h];
            tanh_of_sums(&b, |r| &a[order[r] * h..(order[r] + 1) * h], &mut out);
            for (r, &src) in order.iter().enumerate() {
                for j in 0..h {
                    let want = tanh_f32(a[src * h + j] + b[j]);
                    let got = out[r * h + j];
                    assert!(
                        got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                        "h {h}, row {r}, column {j}: {got} against {want}"
                    );
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "rows of 3 in 7 outputs")]
    fn tanh_of_sums_refuses_a_ragged_output() {
        let b = [0.0f32; 3];
        let a = [0.0f32; 3];
        tanh_of_sums(&b, |_| &a, &mut [0.0; 7]);
    }

    #[test]
    fn odd_and_nan_preserving() {
        for x in [0.1f32, 0.7, 2.5, 6.0] {
            assert_eq!(tanh_f32(-x), -tanh_f32(x));
        }
        let mut v = [f32::NAN];
        tanh_inplace(&mut v);
        assert!(v[0].is_nan());
    }
}
