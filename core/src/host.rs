//! The machine a measurement ran on, as every benchmark names it: the CPU's model name, its
//! family and model numbers (which tell, say, Zen 1 from Zen 5 when the name is only "AMD
//! EPYC"), its widest vector extension and the number of CPUs.

/// `"AMD EPYC (family 26, model 2; avx512f; 2 CPUs)"`, from `/proc/cpuinfo`; `"unknown CPU"`
/// where there is none.
pub fn cpu() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    describe(
        &info,
        std::thread::available_parallelism().map_or(0, |n| n.get()),
    )
}

/// [`cpu`] of a `/proc/cpuinfo` text with `cpus` CPUs.
fn describe(info: &str, cpus: usize) -> String {
    let field = |name: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_owned())
    };
    let Some(name) = field("model name") else {
        return format!("unknown CPU; {cpus} CPUs");
    };
    let flags = field("flags").unwrap_or_default();
    let has = |f: &str| flags.split_whitespace().any(|x| x == f);
    let vector = ["avx512f", "avx2", "avx", "sse4_2"]
        .into_iter()
        .find(|f| has(f))
        .unwrap_or("no AVX");
    match (field("cpu family"), field("model")) {
        (Some(family), Some(model)) => {
            format!("{name} (family {family}, model {model}; {vector}; {cpus} CPUs)")
        }
        _ => format!("{name} ({vector}; {cpus} CPUs)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ZEN5: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\n\
        model\t\t: 2\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx avx2 fma avx512f avx512bw\n\n\
        processor\t: 1\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n";

    #[test]
    fn names_the_family_model_and_the_widest_vector_extension() {
        assert_eq!(
            describe(ZEN5, 2),
            "AMD EPYC (family 26, model 2; avx512f; 2 CPUs)"
        );
        let avx2 = ZEN5.replace(" avx512f avx512bw", "");
        assert_eq!(
            describe(&avx2, 2),
            "AMD EPYC (family 26, model 2; avx2; 2 CPUs)"
        );
    }

    #[test]
    fn a_cpuinfo_without_numbers_or_at_all_still_says_what_it_knows() {
        assert_eq!(
            describe("model name\t: Some CPU\nflags\t: avx\n", 4),
            "Some CPU (avx; 4 CPUs)"
        );
        assert_eq!(describe("", 1), "unknown CPU; 1 CPUs");
    }
}
