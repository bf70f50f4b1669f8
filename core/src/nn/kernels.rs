//! Which vector kernels this process runs: by default the widest the CPU has (AVX-512, AVX2
//! with FMA, or the portable loops), or a narrower one that `PSQD_KERNELS` names
//! (`avx512`, `avx2` or `portable`), so that one machine can run, measure and test each path.
//! A value the CPU cannot honour, or one that is not a kernel's name, is an error, never a
//! silent fallback. The dense layers' and `tanh`'s kernels compute each output by the portable
//! loops' operations in their order, and `sgemm_order` by sgemm's (tests hold each to those
//! bits), so the choice changes speed, not results, except for the wide layers (at least 128
//! outputs, a multiple of 16), whose AVX-512 kernels sum in another order than sgemm.
//!
//! The cap reaches psqd's own kernels, not matrixmultiply's: sgemm, which the portable path
//! calls for its products (and every path for a `beta` other than 0 or 1), picks its kernels by
//! the CPU. The portable loops are for CPUs without AVX2 and for testing: they multiply-add
//! with `f32::mul_add`, which compiled for x86-64 without FMA is a call to libm's `fmaf` per
//! element, not a vector instruction, so there they run the learner tens of times slower.

use std::sync::OnceLock;

/// The environment variable that caps the kernels.
pub const ENV: &str = "PSQD_KERNELS";

/// A set of kernels, narrowest first (so `a < b` when `b` needs more of the CPU).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kernels {
    Portable,
    Avx2,
    Avx512,
}

impl Kernels {
    /// The name `PSQD_KERNELS` takes.
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Portable => "portable",
            Kernels::Avx2 => "avx2",
            Kernels::Avx512 => "avx512",
        }
    }

    /// The widest this CPU runs: AVX-512F (with AVX2 and FMA, which the AVX-512 kernels' edges
    /// use), AVX2 with FMA, or none.
    pub fn of_cpu() -> Kernels {
        #[cfg(target_arch = "x86_64")]
        {
            let fma = std::is_x86_feature_detected!("fma");
            let avx2 = std::is_x86_feature_detected!("avx2");
            if std::is_x86_feature_detected!("avx512f") && avx2 && fma {
                return Kernels::Avx512;
            }
            if avx2 && fma {
                return Kernels::Avx2;
            }
        }
        Kernels::Portable
    }

    /// The kernels for `cap` (the value of `PSQD_KERNELS`, if set) on a CPU that runs up to
    /// `cpu`.
    pub fn capped(cap: Option<&str>, cpu: Kernels) -> Result<Kernels, String> {
        let Some(cap) = cap else { return Ok(cpu) };
        let wanted = [Kernels::Portable, Kernels::Avx2, Kernels::Avx512]
            .into_iter()
            .find(|k| k.name() == cap.trim())
            .ok_or_else(|| {
                format!("{ENV}={cap:?} is not one of \"avx512\", \"avx2\" or \"portable\"")
            })?;
        if wanted > cpu {
            return Err(format!(
                "{ENV}={cap:?} asks for kernels this CPU cannot run (it runs up to {:?})",
                cpu.name()
            ));
        }
        Ok(wanted)
    }

    /// The kernels `PSQD_KERNELS` selects on this CPU, or why it cannot. A binary calls this
    /// first, so that a bad value stops it before it has done anything.
    pub fn from_env() -> Result<Kernels, String> {
        let cap = match std::env::var(ENV) {
            Ok(v) => Some(v),
            Err(std::env::VarError::NotPresent) => None,
            Err(std::env::VarError::NotUnicode(v)) => {
                return Err(format!(
                    "{ENV}={v:?} is not one of \"avx512\", \"avx2\" or \"portable\""
                ));
            }
        };
        Kernels::capped(cap.as_deref(), Kernels::of_cpu())
    }
}

/// The kernels this process runs, read once. Panics on a `PSQD_KERNELS` that
/// [`Kernels::from_env`] refuses; the binaries call that first and stop with its message.
pub fn selected() -> Kernels {
    static SELECTED: OnceLock<Kernels> = OnceLock::new();
    *SELECTED.get_or_init(|| Kernels::from_env().unwrap_or_else(|e| panic!("{e}")))
}

/// Whether the AVX-512 kernels run (the CPU has AVX-512F and FMA, and nothing caps them).
#[inline]
pub(super) fn avx512() -> bool {
    selected() == Kernels::Avx512
}

/// Whether the AVX2+FMA kernels (or wider) run.
#[inline]
pub(super) fn avx2() -> bool {
    selected() >= Kernels::Avx2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_cap_is_the_cpu() {
        for cpu in [Kernels::Portable, Kernels::Avx2, Kernels::Avx512] {
            assert_eq!(Kernels::capped(None, cpu), Ok(cpu));
        }
    }

    #[test]
    fn a_cap_narrows_and_never_widens() {
        assert_eq!(
            Kernels::capped(Some("avx2"), Kernels::Avx512),
            Ok(Kernels::Avx2)
        );
        assert_eq!(
            Kernels::capped(Some("portable"), Kernels::Avx2),
            Ok(Kernels::Portable)
        );
        assert_eq!(
            Kernels::capped(Some(" avx512\n"), Kernels::Avx512),
            Ok(Kernels::Avx512)
        );
        let e = Kernels::capped(Some("avx512"), Kernels::Avx2).unwrap_err();
        assert!(e.contains("cannot run") && e.contains("\"avx2\""), "{e}");
    }

    #[test]
    fn an_unknown_name_is_refused() {
        for bad in ["", "AVX2", "sse", "avx-512"] {
            let e = Kernels::capped(Some(bad), Kernels::Avx512).unwrap_err();
            assert!(e.contains("is not one of"), "{bad:?}: {e}");
        }
    }

    #[test]
    fn the_cpu_runs_what_it_detects() {
        let cpu = Kernels::of_cpu();
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            cpu >= Kernels::Avx2,
            std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
        );
        assert!(selected() <= cpu);
    }

    /// The CI runs the tests again under each narrower cap: they must run what it names.
    #[test]
    fn the_cap_in_the_environment_is_what_runs() {
        match std::env::var(ENV) {
            Ok(cap) => assert_eq!(selected().name(), cap.trim()),
            Err(_) => assert_eq!(selected(), Kernels::of_cpu()),
        }
    }
}
