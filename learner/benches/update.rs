//! Learner update throughput, JSON lines on stdout:
//! (a) point-nav pre-training update — batch 64, 400 IS particles, 32-32-32 tanh;
//! (b) the constrained update of level 3 — target Q_3 plus two frozen constraint nets over the grid;
//! (c) the planar-arm ASVGD update — 256-256 tanh nets, batch 32, 100 particles;
//! each with 1 and 2 threads, and in the same run the PyTorch CPU equivalent
//! (`bench/pytorch_update.py`, same shapes, same thread count) for the ratio, plus achieved GFLOP/s
//! against this CPU's peak.
//!
//! `cargo bench -p psqd-learner --bench update [-- --seconds S --python PATH]`; the Python
//! interpreter defaults to `$PSQD_TORCH_PYTHON`, then `<workspace>/.venv/bin/python`.

use psqd_core::Rng;
use psqd_core::nn::MlpSpec;
use psqd_learner::asvgd::{AsvgdUpdater, SamplerNets};
use psqd_learner::sql::GridUpdater;
use psqd_learner::{Batch, Constraint, LearnerConfig, QNets, ReplayBuffer, ValueEstimator};
use std::path::PathBuf;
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
            let k = case.cfg.sampler.grid.len() as f64;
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

fn measure(case: &Case, threads: usize, seconds: f64) -> (f64, f64) {
    let mut cfg = case.cfg.clone();
    cfg.threads_per_update = threads;
    let mut rng = Rng::new(1);
    let n_sub = 1 + case.constraints;
    let buf = fill_buffer(case, n_sub, &mut rng);
    let mut nets = QNets::new(case.obs_dim, case.action_dim, &cfg, &mut rng).expect("nets");
    let cons: Vec<Constraint> = (0..case.constraints)
        .map(|_| Constraint {
            q: Arc::new(
                QNets::new(case.obs_dim, case.action_dim, &cfg, &mut rng)
                    .expect("nets")
                    .q,
            ),
            eps: 1.0,
        })
        .collect();
    let (mut batch, mut idx) = (Batch::default(), Vec::new());
    let k = case.constraints;
    let spec = nets.q.spec().clone();
    let (mut step, sampler_spec): (UpdateFn, Option<MlpSpec>) = if case.name == "c" {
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
        let mut u = GridUpdater::new(case.obs_dim, &cfg);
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
    // Warm-up (buffers grow to size, caches fill), then timed updates.
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < 0.3 * seconds {
        step(&mut rng);
    }
    let t0 = Instant::now();
    let mut n = 0u64;
    while t0.elapsed().as_secs_f64() < seconds {
        step(&mut rng);
        n += 1;
    }
    let ups = n as f64 / t0.elapsed().as_secs_f64();
    (ups, ups * flops(case, &spec, sampler_spec.as_ref()) / 1e9)
}

/// Peak f32 FLOP/s of one core: Zen 1 issues two 128-bit FMAs per cycle (2 × 4 lanes × 2 FLOPs),
/// at the clock `/proc/cpuinfo` reports.
fn peak_gflops_per_core() -> (f64, f64, String) {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let mhz = info
        .lines()
        .find(|l| l.starts_with("cpu MHz"))
        .and_then(|l| l.split(':').nth(1))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .unwrap_or(2000.0);
    let model = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .unwrap_or("?")
        .trim()
        .to_string();
    (16.0 * mhz / 1000.0, mhz, model)
}

fn torch_results(python: &PathBuf, seconds: f64) -> Vec<serde_json::Value> {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../bench/pytorch_update.py");
    let out = std::process::Command::new(python)
        .arg(&script)
        .args([
            "--threads",
            "1,2",
            "--cases",
            "a,b,c",
            "--seconds",
            &seconds.to_string(),
        ])
        .output();
    match out {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout)
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect(),
        Ok(o) => {
            eprintln!(
                "pytorch bench failed: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            Vec::new()
        }
        Err(e) => {
            eprintln!("cannot run {}: {e}", python.display());
            Vec::new()
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let seconds: f64 = arg("--seconds").and_then(|s| s.parse().ok()).unwrap_or(4.0);
    let python = arg("--python")
        .or_else(|| std::env::var("PSQD_TORCH_PYTHON").ok())
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"));
    let only: Option<String> = arg("--cases");
    let (peak, mhz, model) = peak_gflops_per_core();
    println!(
        "{}",
        serde_json::json!({"cpu": model, "mhz": mhz, "peak_gflops_per_core": peak})
    );
    let mut rust = Vec::new();
    for case in cases() {
        if only
            .as_ref()
            .is_some_and(|o| !o.split(',').any(|c| c == case.name))
        {
            continue;
        }
        for threads in [1usize, 2] {
            let (ups, gflops) = measure(&case, threads, seconds);
            rust.push((case.name, threads, ups));
            println!(
                "{}",
                serde_json::json!({"impl": "psqd", "case": case.name, "what": case.what, "threads": threads,
                    "updates_per_s": ups, "gflops": gflops, "fraction_of_peak": gflops / (peak * threads as f64)})
            );
        }
    }
    if args.iter().any(|a| a == "--no-torch") {
        return;
    }
    for t in torch_results(&python, seconds) {
        let case = t["case"].as_str().unwrap_or("").to_string();
        let threads = t["threads"].as_u64().unwrap_or(0) as usize;
        let tups = t["updates_per_s"].as_f64().unwrap_or(f64::NAN);
        let ours = rust
            .iter()
            .find(|(c, th, _)| *c == case && *th == threads)
            .map(|r| r.2);
        println!("{t}");
        if let Some(ours) = ours {
            println!(
                "{}",
                serde_json::json!({"ratio": case, "threads": threads, "psqd_over_pytorch": ours / tups})
            );
        }
    }
}
