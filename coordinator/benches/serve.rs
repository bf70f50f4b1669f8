//! `Act` round trips over loopback, one JSON line per measurement (p50, p99 and max in µs):
//!
//! - `act_in_process`: the agent's own `act`, no transport (what every round trip includes);
//! - `act_round_trip`: a tonic client calling `psqd.v1.Policy/Act` one request after another on
//!   one connection, against the server of `coordinator serve` (`serve_on`, health and
//!   reflection included) in this process on 127.0.0.1; seeded (a stream per request) and
//!   unseeded (the server's stream).
//!
//! The agent is the default point-nav one (`deploy/point-nav.toml`: three Q-nets
//! 4 → 32 → 32 → 32 → 1, a 10 × 10 grid of candidates) with untrained nets, which cost what
//! trained ones of the same shapes do; `--run-dir D` serves the final agent of the run in D.
//!
//! `cargo bench -p psqd-coordinator --bench serve [-- --calls N] [-- --run-dir D]`

use psqd_analysis::serve::{Agent, Mode};
use psqd_coordinator::policy_service::PolicyService;
use psqd_core::Rng;
use psqd_core::export::PolicyExport;
use psqd_proto::v1 as pb;
use psqd_proto::v1::policy_client::PolicyClient;
use psqd_run::RunConfig;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// p50, p99 and max of latencies in nanoseconds, as microseconds.
fn percentiles(mut ns: Vec<u64>) -> serde_json::Value {
    ns.sort_unstable();
    let at = |q: f64| ns[((ns.len() as f64 - 1.0) * q).round() as usize] as f64 / 1000.0;
    let mean = ns.iter().sum::<u64>() as f64 / ns.len() as f64 / 1000.0;
    json!({"p50_us": at(0.5), "p99_us": at(0.99), "max_us": at(1.0), "mean_us": mean,
        "calls": ns.len()})
}

/// The default point-nav agent with untrained nets of its shapes.
fn default_agent() -> PolicyExport {
    let cfg = RunConfig::default_with(&[]).expect("the default config");
    psqd_analysis::export::untrained(&cfg, 1).expect("the default agent")
}

/// Candidates the agent proposes per observation.
fn candidates(p: &PolicyExport) -> usize {
    match p.recipe.proposals {
        psqd_core::acting::ProposalKind::Grid(g) => g.points(p.recipe.action_dim),
        psqd_core::acting::ProposalKind::Asvgd { particles } => particles * p.level(),
    }
}

/// Observations spread over point-nav's domain, the same each run.
fn observations(n: usize) -> Vec<[f32; 2]> {
    let mut rng = Rng::new(9);
    (0..n)
        .map(|_| {
            [
                rng.uniform_range(-10.0, 10.0),
                rng.uniform_range(-10.0, 10.0),
            ]
        })
        .collect()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let calls: usize = arg("--calls")
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_000);
    let run_dir = arg("--run-dir").map(PathBuf::from);
    let (policy, agent_name) = match &run_dir {
        Some(d) => (
            psqd_analysis::serve::load(d, None)
                .expect("the run's final agent")
                .policy,
            d.display().to_string(),
        ),
        None => (default_agent(), "default point-nav, untrained".into()),
    };
    println!(
        "{}",
        json!({"cpu": psqd_core::host::cpu(), "cores": std::thread::available_parallelism().map_or(0, |n| n.get()),
            "agent": agent_name, "levels": policy.level(),
            "candidates": candidates(&policy)})
    );
    let obs = observations(calls);

    // The agent alone.
    let mut agent = Agent::new(&policy, 7).expect("the agent");
    for o in obs.iter().take(1000) {
        agent.act(o, Mode::Sample, None).unwrap();
    }
    let mut ns = Vec::with_capacity(calls);
    for o in &obs {
        let t = Instant::now();
        std::hint::black_box(agent.act(o, Mode::Sample, None).unwrap());
        ns.push(t.elapsed().as_nanos() as u64);
    }
    println!(
        "{}",
        json!({"name": "act_in_process", "latency": percentiles(ns)})
    );

    // The server, as `coordinator serve` runs it (two worker threads), and one client.
    let server_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let listener = server_rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let addr = listener.local_addr().unwrap();
    let service = PolicyService::new(
        Agent::new(&policy, 7).unwrap(),
        run_dir.as_deref().unwrap_or(Path::new("bench")),
    );
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = server_rt.spawn(psqd_coordinator::serve::serve_on(
        listener,
        service,
        None,
        async {
            let _ = stopped.await;
        },
    ));
    let client_rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    client_rt.block_on(async {
        let mut client = PolicyClient::connect(format!("http://{addr}"))
            .await
            .expect("the server takes connections");
        for (seeded, name) in [(true, "seeded"), (false, "unseeded")] {
            let request = |i: usize, o: &[f32; 2]| pb::ActRequest {
                observation: o.to_vec(),
                mode: pb::ActMode::Sample as i32,
                seed: seeded.then_some(i as u64),
            };
            for (i, o) in obs.iter().enumerate().take(1000) {
                client.act(request(i, o)).await.unwrap();
            }
            let mut ns = Vec::with_capacity(calls);
            let started = Instant::now();
            for (i, o) in obs.iter().enumerate() {
                let t = Instant::now();
                std::hint::black_box(client.act(request(i, o)).await.unwrap());
                ns.push(t.elapsed().as_nanos() as u64);
            }
            let per_s = calls as f64 / started.elapsed().as_secs_f64();
            println!(
                "{}",
                json!({"name": "act_round_trip", "requests": name, "calls_per_s": per_s,
                    "latency": percentiles(ns)})
            );
        }
    });
    let _ = stop.send(());
    server_rt.block_on(server).unwrap().unwrap();
}
