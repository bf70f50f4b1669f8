//! Env steps per second per actor through the env bridge (`psqd.v1.EnvServer`): psqd's client
//! (`ServedEnvs`, what an actor steps) against `python/serve.py`, for the null env (the
//! bridge's own cost), the Python point-nav port and Gymnasium's Box2D lunar lander (an env
//! whose step costs what physics does), each of the last two also stepped in a plain Python
//! loop (`python/bench_env.py`, the limit), all measured in the same run, over gRPC and over
//! the local socket (`env_server.protocol = "unix"`).
//!
//! `cargo bench -p psqd-actors --bench served_env` prints one JSON object per line. Set
//! `PSQD_PYTHON` to a Python with the packages of `python/README.md` (default `python3`).

use psqd_actors::env::served::{ServedEnvs, fetch_spec};
use psqd_actors::env::vec_env::{Start, VecEnv};
use psqd_core::Rng;
use psqd_run::config::{EnvProtocol, EnvServerConfig};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// Gymnasium's continuous lunar lander (Box2D), the physics of `examples/lunar-lander.toml`.
const LANDER: &str = "LunarLanderContinuous-v3";

fn python() -> String {
    std::env::var("PSQD_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn repo() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// Steps `num_envs` served instances of `env_id` with random actions for `budget`, resetting
/// each instance whose episode ends; steps per second (all instances together).
fn served(protocol: EnvProtocol, env_id: &str, num_envs: u32, budget: Duration) -> f64 {
    let mut cfg = EnvServerConfig {
        command: vec![
            python(),
            repo().join("python/serve.py").display().to_string(),
            "--env".into(),
            env_id.into(),
        ],
        num_envs,
        protocol,
        ..Default::default()
    };
    cfg.spec = Some(fetch_spec(&cfg).expect("the env server answers"));
    let mut envs = ServedEnvs::connect(&cfg, env_id, num_envs).expect("the env server starts");
    let (n, a) = (envs.num_envs(), envs.spec().action_dim);
    let mut rng = Rng::new(3);
    let mut seed = 0;
    for i in 0..n {
        envs.reset(i, Start::Seed(seed)).unwrap();
        seed += 1;
    }
    let mut actions = vec![0.0f32; n * a];
    let mut starts = Vec::with_capacity(n);
    let start = Instant::now();
    let mut steps = 0u64;
    while start.elapsed() < budget {
        actions
            .iter_mut()
            .for_each(|x| *x = rng.uniform_range(-1.0, 1.0));
        envs.step(&actions).unwrap();
        steps += n as u64;
        // The ended episodes restart in one call, as an actor restarts them: those the server
        // says are over (truncated, or every component terminated), as the plain loop restarts
        // its instances, so both sides step the same episodes.
        starts.clear();
        for i in 0..n {
            if envs.is_over(i) {
                starts.push((i, Start::Seed(seed)));
                seed += 1;
            }
        }
        if !starts.is_empty() {
            envs.reset_many(&starts, &mut |_, _| {}).unwrap();
        }
    }
    steps as f64 / start.elapsed().as_secs_f64()
}

/// The plain Python loop's steps per second from `python/bench_env.py`.
fn plain_loop(env_id: &str, num_envs: u32, seconds: f64) -> f64 {
    let out = Command::new(python())
        .arg(repo().join("python/bench_env.py"))
        .args([
            "--seconds",
            &seconds.to_string(),
            "--num-envs",
            &num_envs.to_string(),
        ])
        .args(["--envs", env_id, "--local-only"])
        .output()
        .expect("python runs bench_env.py");
    let text = String::from_utf8_lossy(&out.stdout);
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v["bench"] == format!("{env_id}/local"))
        .and_then(|v| v["steps_per_s"].as_f64())
        .unwrap_or_else(|| panic!("bench_env.py printed no local figure:\n{text}"))
}

fn main() {
    let budget = Duration::from_secs(4);
    let cpu = psqd_core::host::cpu();
    for num_envs in [16u32, 64, 256] {
        let limit = plain_loop("psqd/PointNav-v0", num_envs, budget.as_secs_f64());
        // An env whose step costs what a physics step does: Gymnasium's Box2D lander.
        let lander_limit = plain_loop(LANDER, num_envs, budget.as_secs_f64());
        for protocol in [EnvProtocol::Grpc, EnvProtocol::Unix] {
            let null_env = served(protocol, "psqd/Null-v0", num_envs, budget);
            let port = served(protocol, "psqd/PointNav-v0", num_envs, budget);
            let lander = served(protocol, LANDER, num_envs, budget);
            println!(
                "{}",
                serde_json::json!({
                    "bench": "served_env",
                    "protocol": format!("{protocol:?}").to_lowercase(),
                    "num_envs": num_envs,
                    "null_steps_per_s": null_env.round(),
                    "point_nav_port_steps_per_s": port.round(),
                    "point_nav_plain_python_loop_steps_per_s": limit.round(),
                    "bridge_overhead": (limit / port - 1.0),
                    "lander_steps_per_s": lander.round(),
                    "lander_plain_python_loop_steps_per_s": lander_limit.round(),
                    "lander_bridge_overhead": (lander_limit / lander - 1.0),
                    "cpu": cpu,
                })
            );
        }
    }
}
