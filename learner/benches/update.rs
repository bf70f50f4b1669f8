//! Learner update throughput, JSON lines on stdout:
//! (a) point-nav pre-training update — batch 64, 400 IS particles, 32-32-32 tanh;
//! (b) the constrained update of level 3 — target Q_3 plus two frozen constraint nets over the grid;
//! (c) the planar-arm ASVGD update — 256-256 tanh nets, batch 32, 100 particles;
//! (arm) the update the arm's default run makes: `reach` under `avoid`, with the learner
//! settings of `deploy/planar-arm.toml` (64-64 nets, batch 32, 16 SVGD and 32 value particles);
//! each with 1 and 2 threads, and in the same run the PyTorch CPU equivalent
//! (`bench/pytorch_update.py`, same shapes, same thread count) for the ratio, plus achieved GFLOP/s
//! against this core's peak (an FMA loop at the widest vector width).
//!
//! The run is `R` rounds (`--rounds`, default 3). Each round measures the peak, then for every
//! case and thread count a slice of `S` seconds (`--seconds`, default 4) of psqd and one of
//! PyTorch, side by side (which goes first alternates by round), so both sides of a ratio, and
//! one thread beside two, meet the VM in the same state. Each round prints a line; the summary
//! gives every rate, fraction of the peak and ratio as the median over the rounds with their
//! span (`[min, max]`). PyTorch runs as one `--serve` process, its nets kept between slices.
//!
//! `cargo bench -p psqd-learner --bench update [-- --seconds S --rounds R --python PATH
//! --no-torch --cases a,b,c,arm]`; the Python interpreter defaults to `$PSQD_TORCH_PYTHON`,
//! then `<workspace>/.venv/bin/python`. Without PyTorch the bench stops with the reason unless
//! `--no-torch` says to measure psqd alone.

use psqd_core::Rng;
use psqd_core::nn::MlpSpec;
use psqd_learner::asvgd::{AsvgdUpdater, SamplerNets};
use psqd_learner::sql::GridUpdater;
use psqd_learner::{
    Batch, Constraint, LearnerConfig, QNets, ReplayBuffer, SamplerKind, ValueEstimator,
};
use psqd_run::config::RunConfig;
use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::Arc;
use std::time::Instant;

struct Case {
    name: &'static str,
    what: &'static str,
    obs_dim: usize,
    action_dim: usize,
    cfg: LearnerConfig,
    constraints: usize,
}

fn cases() -> Vec<Case> {
    let arm = RunConfig::from_toml(include_str!("../../deploy/planar-arm.toml"), &[])
        .expect("the arm's run config");
    let a = LearnerConfig::default();
    let mut c = LearnerConfig::planar_arm();
    c.batch_size = 32;
    c.sampler.value_particles = 100;
    c.sampler.svgd_particles = 100;
    c.value_estimator = ValueEstimator::Sampled;
    let a_expected = LearnerConfig {
        value_estimator: ValueEstimator::Expected,
        ..a.clone()
    };
    vec![
        Case {
            name: "a",
            what: "point-nav pretrain update (B=64, K=400 grid, 32-32-32 tanh)",
            obs_dim: 2,
            action_dim: 2,
            cfg: a.clone(),
            constraints: 0,
        },
        Case {
            name: "a-expected",
            what: "case (a) with the expected value estimator instead of the default grid one",
            obs_dim: 2,
            action_dim: 2,
            cfg: a_expected,
            constraints: 0,
        },
        Case {
            name: "b",
            what: "point-nav constrained update, level 3 (target + 2 constraint nets over B=64 x K=400)",
            obs_dim: 2,
            action_dim: 2,
            cfg: a,
            constraints: 2,
        },
        Case {
            name: "c",
            what: "planar-arm ASVGD update (256-256 tanh, B=32, N=100 particles)",
            obs_dim: 6,
            action_dim: 3,
            cfg: c,
            constraints: 0,
        },
        Case {
            name: "arm",
            what: "the arm's default run: reach's update under avoid (deploy/planar-arm.toml: 64-64 tanh, B=32, 16 SVGD and 32 value particles)",
            obs_dim: arm.spec.obs_dim,
            action_dim: arm.spec.action_dim,
            cfg: arm.file.learner.clone(),
            constraints: 1,
        },
    ]
}

/// FLOPs of one update counted as the plain (unfused) computation: 2 per multiply-add.
fn flops(case: &Case, q: &MlpSpec, sampler: Option<&MlpSpec>) -> f64 {
    let b = case.cfg.batch_size as f64;
    let qm = q.macs_per_row() as f64;
    // Online Q at (s, a): forward + backward (input grads of hidden layers and param grads).
    let online = 2.0 * b * qm * 3.0;
    match sampler {
        None => {
            let k = case.cfg.sampler.grid.points(case.action_dim) as f64;
            2.0 * b * k * qm * (1 + case.constraints) as f64 + online
        }
        Some(sp) => {
            let sm = sp.macs_per_row() as f64;
            let n = case.cfg.sampler.svgd_particles as f64;
            let nv = case.cfg.sampler.value_particles as f64;
            // Stein step: sampler forward for x and y, Q forward + input-backward at x,
            // sampler backward (param + hidden grads) at y.
            let stein = 2.0 * b * n * (2.0 * sm + 2.0 * qm + 2.0 * sm);
            // Value: sampler forward + target forward at N proposals per next state.
            let value = 2.0 * b * nv * (sm + qm);
            stein + value + online
        }
    }
}

/// One update of a case, owning its nets, buffer and workspace.
type UpdateFn = Box<dyn FnMut(&mut Rng)>;

fn fill_buffer(case: &Case, n_sub: usize, rng: &mut Rng) -> ReplayBuffer {
    let mut buf =
        ReplayBuffer::new(case.obs_dim, case.action_dim, n_sub, 10_000).expect("capacity");
    let mut s = vec![0.0; case.obs_dim];
    let mut a = vec![0.0; case.action_dim];
    let mut s2 = vec![0.0; case.obs_dim];
    for _ in 0..10_000 {
        rng.fill_normal(&mut s);
        rng.fill_normal(&mut s2);
        a.iter_mut().for_each(|x| *x = rng.uniform_range(-1.0, 1.0));
        let r: Vec<f32> = (0..n_sub).map(|_| -rng.uniform_f32()).collect();
        let t: Vec<bool> = (0..n_sub).map(|_| rng.uniform_f32() < 0.01).collect();
        buf.push(&s, &a, &r, &t, &s2).expect("finite");
    }
    buf
}

/// A case at one thread count, built once and measured in slices: its update, its random
/// stream and the FLOPs of one update.
struct Runner {
    step: UpdateFn,
    rng: Rng,
    flops: f64,
}

impl Runner {
    /// Updates per second over `seconds`, after a fifth as long of updates not timed.
    fn slice(&mut self, seconds: f64) -> f64 {
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < 0.2 * seconds {
            (self.step)(&mut self.rng);
        }
        let t0 = Instant::now();
        let mut n = 0u64;
        while t0.elapsed().as_secs_f64() < seconds {
            (self.step)(&mut self.rng);
            n += 1;
        }
        n as f64 / t0.elapsed().as_secs_f64()
    }
}

fn runner(case: &Case, threads: usize) -> Runner {
    let mut cfg = case.cfg.clone();
    cfg.threads_per_update = threads;
    let mut rng = Rng::new(1);
    let n_sub = 1 + case.constraints;
    let buf = fill_buffer(case, n_sub, &mut rng);
    let mut nets = QNets::new(case.obs_dim, case.action_dim, &cfg, &mut rng).expect("nets");
    let cons: Vec<Constraint> = (0..case.constraints)
        .map(|_| {
            Constraint::uncapped(
                Arc::new(
                    QNets::new(case.obs_dim, case.action_dim, &cfg, &mut rng)
                        .expect("nets")
                        .q,
                ),
                1.0,
            )
        })
        .collect();
    let (mut batch, mut idx) = (Batch::default(), Vec::new());
    let k = case.constraints;
    let spec = nets.q.spec().clone();
    let asvgd = case.cfg.sampler.kind == SamplerKind::Asvgd;
    let (mut step, sampler_spec): (UpdateFn, Option<MlpSpec>) = if asvgd {
        let mut u = AsvgdUpdater::new(case.obs_dim, case.action_dim, &cfg);
        let mut s =
            SamplerNets::new(case.obs_dim, case.action_dim, &cfg, &mut rng).expect("sampler");
        let sp = s.net.spec().clone();
        (
            Box::new(move |rng: &mut Rng| {
                buf.sample(cfg.batch_size, rng, &mut idx, &mut batch)
                    .expect("batch");
                u.update(&mut nets, &mut s, &cons, &batch, k, n_sub, rng)
                    .expect("finite update");
            }),
            Some(sp),
        )
    } else {
        let mut u = GridUpdater::new(case.obs_dim, case.action_dim, &cfg);
        (
            Box::new(move |rng: &mut Rng| {
                buf.sample(cfg.batch_size, rng, &mut idx, &mut batch)
                    .expect("batch");
                u.update(&mut nets, &cons, &batch, k, n_sub, rng)
                    .expect("finite update");
            }),
            None,
        )
    };
    // Buffers grow to size on the first updates.
    for _ in 0..3 {
        step(&mut rng);
    }
    Runner {
        step,
        rng,
        flops: flops(case, &spec, sampler_spec.as_ref()),
    }
}

/// This core's peak FLOP/s, measured: independent multiply-add chains at the widest vector
/// width the kernels use (16 lanes with AVX-512, 8 with AVX2+FMA; `PSQD_KERNELS` may narrow
/// it), best of five. It counts what the
/// core really issues (one or two vector FMA units, any clock), so "of peak" means the same on
/// every machine. Also the CPU (`psqd_core::host::cpu`) and its nominal clock from /proc/cpuinfo.
fn peak_gflops_per_core() -> (f64, &'static str, f64, String) {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split(':').nth(1))
            .map(|v| v.trim().to_string())
    };
    let mhz = field("cpu MHz")
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(f64::NAN);
    let model = psqd_core::host::cpu();
    let (peak, width) = (0..5)
        .map(|_| measure_fma_peak())
        .fold((0.0, "?"), |best, m| if m.0 > best.0 { m } else { best });
    (peak, width, mhz, model)
}

fn measure_fma_peak() -> (f64, &'static str) {
    use psqd_core::nn::Kernels;
    match psqd_core::nn::kernels::selected() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: these kernels run only where the CPU supports AVX-512F.
        Kernels::Avx512 => (unsafe { fma_loop_avx512() }, "avx512f"),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: these kernels run only where the CPU supports AVX2 and FMA.
        Kernels::Avx2 => (unsafe { fma_loop_avx2() }, "avx2+fma"),
        _ => (fma_loop_portable(), "scalar"),
    }
}

const FMA_STEPS: usize = 4_000_000;

/// 12 independent chains of 16-lane multiply-adds (enough in flight to cover the FMA latency on
/// two ports), 2 FLOP per lane per step; GFLOP/s.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn fma_loop_avx512() -> f64 {
    use std::arch::x86_64::*;
    let m = _mm512_set1_ps(std::hint::black_box(0.999_999));
    let c = _mm512_set1_ps(std::hint::black_box(1e-7));
    let mut acc = [_mm512_set1_ps(1.0); 12];
    let t = Instant::now();
    for _ in 0..FMA_STEPS {
        for a in &mut acc {
            *a = _mm512_fmadd_ps(*a, m, c);
        }
    }
    let dt = t.elapsed().as_secs_f64();
    std::hint::black_box(&acc);
    (FMA_STEPS * 12 * 16 * 2) as f64 / dt / 1e9
}

/// As `fma_loop_avx512`, on 8 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_loop_avx2() -> f64 {
    use std::arch::x86_64::*;
    let m = _mm256_set1_ps(std::hint::black_box(0.999_999));
    let c = _mm256_set1_ps(std::hint::black_box(1e-7));
    let mut acc = [_mm256_set1_ps(1.0); 12];
    let t = Instant::now();
    for _ in 0..FMA_STEPS {
        for a in &mut acc {
            *a = _mm256_fmadd_ps(*a, m, c);
        }
    }
    let dt = t.elapsed().as_secs_f64();
    std::hint::black_box(&acc);
    (FMA_STEPS * 12 * 8 * 2) as f64 / dt / 1e9
}

/// Scalar multiply-adds where neither vector extension is there.
fn fma_loop_portable() -> f64 {
    let (m, c) = (
        std::hint::black_box(0.999_999f32),
        std::hint::black_box(1e-7f32),
    );
    let mut acc = [1.0f32; 12];
    let t = Instant::now();
    for _ in 0..FMA_STEPS / 4 {
        for a in &mut acc {
            *a = *a * m + c;
        }
    }
    let dt = t.elapsed().as_secs_f64();
    std::hint::black_box(&acc);
    (FMA_STEPS / 4 * 12 * 2) as f64 / dt / 1e9
}

/// `bench/pytorch_update.py --serve`, at the vector width of psqd's kernels.
struct Torch {
    child: Child,
    requests: ChildStdin,
    replies: BufReader<ChildStdout>,
}

impl Torch {
    fn start(python: &PathBuf) -> Result<Torch, String> {
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../bench/pytorch_update.py");
        // PyTorch's vector kernels, MKL's and oneDNN's at the same width as psqd's.
        let isa: &[(&str, &str)] = match psqd_core::nn::kernels::selected() {
            psqd_core::nn::Kernels::Avx512 => &[],
            psqd_core::nn::Kernels::Avx2 => &[
                ("ATEN_CPU_CAPABILITY", "avx2"),
                ("MKL_ENABLE_INSTRUCTIONS", "AVX2"),
                ("DNNL_MAX_CPU_ISA", "AVX2"),
            ],
            psqd_core::nn::Kernels::Portable => &[
                ("ATEN_CPU_CAPABILITY", "default"),
                ("MKL_ENABLE_INSTRUCTIONS", "SSE4_2"),
                ("DNNL_MAX_CPU_ISA", "SSE41"),
            ],
        };
        let mut child = Command::new(python)
            .envs(isa.iter().copied())
            .arg(&script)
            .arg("--serve")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
        let requests = child.stdin.take().expect("piped stdin");
        let replies = BufReader::new(child.stdout.take().expect("piped stdout"));
        Ok(Torch {
            child,
            requests,
            replies,
        })
    }

    /// One slice of `case` at `threads` threads: PyTorch's reply line.
    fn slice(
        &mut self,
        case: &str,
        threads: usize,
        seconds: f64,
    ) -> Result<serde_json::Value, String> {
        writeln!(self.requests, "{case} {threads} {seconds}")
            .and_then(|()| self.requests.flush())
            .map_err(|e| format!("PyTorch stopped taking requests: {e}"))?;
        let mut line = String::new();
        let n = self
            .replies
            .read_line(&mut line)
            .map_err(|e| format!("PyTorch's reply: {e}"))?;
        if n == 0 {
            let status = self.child.wait().map(|s| s.to_string()).unwrap_or_default();
            return Err(format!(
                "PyTorch exited ({status}) before it replied; its error is above"
            ));
        }
        let v: serde_json::Value =
            serde_json::from_str(&line).map_err(|e| format!("PyTorch's reply {line:?}: {e}"))?;
        match v.get("error") {
            Some(e) => Err(format!("PyTorch refused the request: {e}")),
            None if v["updates_per_s"].is_f64() => Ok(v),
            None => Err(format!("PyTorch's reply has no rate: {line:?}")),
        }
    }
}

/// The median and the span of `xs` (not empty).
fn spread(xs: &[f64]) -> (f64, [f64; 2]) {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let median = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    (median, [v[0], v[n - 1]])
}

/// What one case at one thread count gave in each round.
struct Measured {
    case: &'static str,
    what: &'static str,
    threads: usize,
    psqd: Vec<f64>,
    of_peak: Vec<f64>,
    pytorch: Vec<f64>,
    torch_info: Option<serde_json::Value>,
}

fn fail(why: &str) -> ! {
    eprintln!("update bench: {why}");
    std::process::exit(1)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let seconds: f64 = match arg("--seconds").map(|s| s.parse::<f64>()) {
        None => 4.0,
        Some(Ok(s)) if s > 0.0 && s.is_finite() => s,
        Some(_) => fail("--seconds takes a positive number of seconds per slice"),
    };
    let rounds: usize = match arg("--rounds").map(|s| s.parse::<usize>()) {
        None => 3,
        Some(Ok(r)) if r > 0 => r,
        Some(_) => fail("--rounds takes a positive whole number"),
    };
    let python = arg("--python")
        .or_else(|| std::env::var("PSQD_TORCH_PYTHON").ok())
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"));
    let only: Option<String> = arg("--cases");
    let (peak, width, mhz, model) = peak_gflops_per_core();
    println!(
        "{}",
        serde_json::json!({"cpu": model, "mhz": mhz, "peak_gflops_per_core": peak,
            "peak_measured_with": width, "kernels": psqd_core::nn::kernels::selected().name(),
            "rounds": rounds, "seconds_per_slice": seconds})
    );
    let mut torch = if args.iter().any(|a| a == "--no-torch") {
        None
    } else {
        match Torch::start(&python) {
            Ok(t) => Some(t),
            Err(e) => fail(&format!("{e}; pass --no-torch to measure psqd alone")),
        }
    };
    let cases: Vec<Case> = cases()
        .into_iter()
        .filter(|c| {
            only.as_ref()
                .is_none_or(|o| o.split(',').any(|n| n == c.name))
        })
        .collect();
    let mut runs: Vec<(Runner, Measured)> = Vec::new();
    for case in &cases {
        for threads in [1usize, 2] {
            runs.push((
                runner(case, threads),
                Measured {
                    case: case.name,
                    what: case.what,
                    threads,
                    psqd: Vec::new(),
                    of_peak: Vec::new(),
                    pytorch: Vec::new(),
                    torch_info: None,
                },
            ));
        }
    }
    for round in 0..rounds {
        let (peak, _) = (0..3)
            .map(|_| measure_fma_peak())
            .fold((0.0, "?"), |best, m| if m.0 > best.0 { m } else { best });
        for (run, m) in &mut runs {
            let torch_case = matches!(m.case, "a" | "b" | "c");
            let mut theirs = None;
            let mut torch_slice = |torch: &mut Option<Torch>| {
                if let (Some(t), true) = (torch.as_mut(), torch_case) {
                    match t.slice(m.case, m.threads, seconds) {
                        Ok(v) => theirs = Some(v),
                        Err(e) => fail(&e),
                    }
                }
            };
            // Which side goes first alternates, so neither always meets the VM warmer.
            if round % 2 == 1 {
                torch_slice(&mut torch);
            }
            let ours = run.slice(seconds);
            if round % 2 == 0 {
                torch_slice(&mut torch);
            }
            let gflops = ours * run.flops / 1e9;
            m.psqd.push(ours);
            m.of_peak.push(gflops / (peak * m.threads as f64));
            let tups = theirs.as_ref().and_then(|v| v["updates_per_s"].as_f64());
            if let Some(t) = tups {
                m.pytorch.push(t);
            }
            if m.torch_info.is_none() {
                m.torch_info = theirs;
            }
            println!(
                "{}",
                serde_json::json!({"round": round, "case": m.case, "threads": m.threads,
                    "psqd_updates_per_s": ours, "pytorch_updates_per_s": tups,
                    "peak_gflops_per_core": peak})
            );
        }
    }
    for (run, m) in &runs {
        let (ups, ups_span) = spread(&m.psqd);
        let (of_peak, of_peak_span) = spread(&m.of_peak);
        println!(
            "{}",
            serde_json::json!({"impl": "psqd", "case": m.case, "what": m.what, "threads": m.threads,
                "updates_per_s": ups, "span": ups_span, "gflops": ups * run.flops / 1e9,
                "fraction_of_peak": of_peak, "fraction_of_peak_span": of_peak_span})
        );
        if m.threads == 2
            && let Some((_, one)) = runs
                .iter()
                .find(|(_, o)| o.case == m.case && o.threads == 1)
        {
            let per_round: Vec<f64> = m.psqd.iter().zip(&one.psqd).map(|(t, o)| t / o).collect();
            let (x, span) = spread(&per_round);
            println!(
                "{}",
                serde_json::json!({"scaling": m.case, "two_threads_over_one": x, "span": span})
            );
        }
        if !m.pytorch.is_empty() {
            let (tups, tspan) = spread(&m.pytorch);
            let info = m.torch_info.as_ref();
            println!(
                "{}",
                serde_json::json!({"impl": "pytorch", "case": m.case, "threads": m.threads,
                    "updates_per_s": tups, "span": tspan,
                    "torch": info.and_then(|v| v.get("torch")),
                    "capability": info.and_then(|v| v.get("capability"))})
            );
            let per_round: Vec<f64> = m.psqd.iter().zip(&m.pytorch).map(|(o, t)| o / t).collect();
            let (x, span) = spread(&per_round);
            println!(
                "{}",
                serde_json::json!({"ratio": m.case, "threads": m.threads,
                    "psqd_over_pytorch": x, "span": span})
            );
        }
    }
}
