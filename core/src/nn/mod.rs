//! The numeric core: an f32 MLP over sgemm, a fast `tanh`, and Adam.

pub mod adam;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod gemm;
pub mod kernels;
pub mod mlp;
mod rational;
pub mod tanh;

pub use adam::{Adam, AdamConfig};
pub use kernels::Kernels;
pub use mlp::{Activation, Mlp, MlpCache, MlpError, MlpSpec};
pub use tanh::{tanh_f32, tanh_inplace};
