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
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F.
            unsafe { super::avx512::tanh_inplace(xs) };
            return;
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the features the function was compiled for.
            unsafe { tanh_loop_avx2(xs) };
            return;
        }
    }
    tanh_loop(xs)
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
