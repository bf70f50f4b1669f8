//! Environment steps per second per core, with the NumPy point-nav baseline
//! (bench/point_nav_numpy.py) run in the same invocation for the ratio.
//!
//! `cargo bench -p psqd-actors` prints one JSON object per line. Set `PSQD_PYTHON` to choose the
//! interpreter for the baseline (default: `.venv/bin/python` if present, else `python3`).

use psqd_actors::env::{Env, PlanarArm, PointNav};
use psqd_core::Rng;
use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Steps `env` with a cycled table of random actions for about `budget`, resetting at episode
/// ends; returns steps per second of the best of `rounds` rounds.
fn measure(env: &mut dyn Env, action_scale: f32, budget: Duration, rounds: usize) -> (f64, u64) {
    let dim = env.spec().action_dim;
    let mut rng = Rng::new(7);
    let actions: Vec<f32> = (0..4096 * dim)
        .map(|_| rng.uniform_range(-action_scale, action_scale))
        .collect();
    let mut best = 0.0f64;
    let mut total = 0u64;
    let mut seed = 0;
    env.reset(seed).unwrap();
    for _ in 0..rounds {
        let start = Instant::now();
        let mut steps = 0u64;
        while start.elapsed() < budget {
            for a in actions.chunks_exact(dim).take(1024) {
                let s = env.step(black_box(a)).expect("valid action");
                let done = s.truncated || s.terminals.iter().any(|&t| t);
                black_box(s.rewards);
                if done {
                    seed += 1;
                    env.reset(seed).unwrap();
                }
            }
            steps += 1024;
        }
        best = best.max(steps as f64 / start.elapsed().as_secs_f64());
        total += steps;
    }
    (best, total)
}

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("PSQD_PYTHON") {
        return p.into();
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    if venv.exists() {
        venv
    } else {
        "python3".into()
    }
}

fn main() {
    // `cargo bench` passes `--bench`; a filter argument is accepted and ignored.
    let cpu = psqd_core::host::cpu();
    let (point_nav, n) = measure(&mut PointNav::new(), 1.5, Duration::from_millis(700), 5);
    println!(
        r#"{{"bench":"point-nav/rust","steps":{n},"steps_per_s":{point_nav:.0},"threads":1,"cpu":"{cpu}"}}"#
    );
    let (arm, n) = measure(&mut PlanarArm::new(), 1.0, Duration::from_millis(700), 3);
    println!(r#"{{"bench":"planar-arm/rust","steps":{n},"steps_per_s":{arm:.0},"threads":1}}"#);

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../bench/point_nav_numpy.py");
    let out = Command::new(python())
        .arg(&script)
        .args(["--seconds", "2"])
        .output();
    match out {
        Ok(out) if out.status.success() => {
            for line in String::from_utf8_lossy(&out.stdout).lines() {
                println!("{line}");
                let single = line.contains("numpy-single");
                if let Some(rate) = line
                    .split("\"steps_per_s\": ")
                    .nth(1)
                    .and_then(|r| r.split([',', '}']).next())
                    .and_then(|r| r.trim().parse::<f64>().ok())
                {
                    let name = if single { "single" } else { "batched" };
                    println!(
                        r#"{{"bench":"point-nav/ratio-rust-vs-numpy-{name}","ratio":{:.1}}}"#,
                        point_nav / rate
                    );
                }
            }
        }
        Ok(out) => println!(
            r#"{{"bench":"point-nav/numpy","skipped":"baseline failed: {}"}}"#,
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
                .replace('"', "'")
        ),
        Err(e) => println!(r#"{{"bench":"point-nav/numpy","skipped":"cannot start python: {e}"}}"#),
    }
}
