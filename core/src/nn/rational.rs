//! The rational approximation of `tanh` for f32: its constants and the scalar kernel, shared by
//! the portable loop of `tanh.rs` and the 16-lane copy of `avx512.rs`.
//!
//! `x·P(x²)/Q(x²)` on `[−7.9988, 7.9988]` (outside it `tanh` is ±1 to f32 precision) is the
//! one Eigen and XNNPACK use; its maximum absolute error against the float64 `tanh` is a few
//! 1e-7 (tested in `tanh.rs`). It has no branches, so LLVM vectorises a loop over it.

/// The approximation's constants, shared with the AVX-512 copy.
pub(super) mod coef {
    pub const CLAMP: f32 = 7.998_811_7;
    pub const A1: f32 = 4.893_524_5e-3;
    pub const A3: f32 = 6.372_619_3e-4;
    pub const A5: f32 = 1.485_722_4e-5;
    pub const A7: f32 = 5.122_297e-8;
    pub const A9: f32 = -8.604_672e-11;
    pub const A11: f32 = 2.000_188e-13;
    pub const A13: f32 = -2.760_768_5e-16;
    pub const B0: f32 = 4.893_525e-3;
    pub const B2: f32 = 2.268_434_6e-3;
    pub const B4: f32 = 1.185_347e-4;
    pub const B6: f32 = 1.198_258_4e-6;
}
use coef::*;

/// `tanh(x)` by the rational approximation (NaN in, NaN out).
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = x2.mul_add(A13, A11);
    p = x2.mul_add(p, A9);
    p = x2.mul_add(p, A7);
    p = x2.mul_add(p, A5);
    p = x2.mul_add(p, A3);
    p = x2.mul_add(p, A1);
    p *= x;
    let mut q = x2.mul_add(B6, B4);
    q = x2.mul_add(q, B2);
    q = x2.mul_add(q, B0);
    p / q
}
