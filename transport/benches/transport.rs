//! Transport benchmarks, shared memory and gRPC side by side in one run, one JSON line each:
//!
//! - `transitions`: N actor *processes* (the test helper) send batches to a learner in this
//!   process, as fast as backpressure lets them (`saturated`, 1024 per batch) and paced at one
//!   batch per millisecond per actor on average (`paced`, 1024, 64 and 32 per batch; Poisson
//!   arrivals, so independent actors collide by chance only); transitions/s and the
//!   batch latency from just before the actor's `send` to the learner's `recv` returning with
//!   it (p50/p99; saturated latency is mostly queueing behind the other batches). `alone_*`:
//!   the batches a `recv` returned by themselves, i.e. whose wake-up no other batch shared.
//! - `shm_path`: the shared-memory data path alone (send, wake-up event, receive, both checks
//!   and copies) on one thread: the transport's own cost without any scheduling delay.
//! - `weights`: snapshots of 300 KB and 3 MB published to 1 and 8 subscriber processes (200
//!   and 100 versions); latency from `publish` to the payload being in the subscriber's hands.
//!
//! `cargo bench -p psqd-transport --bench transport [-- FILTER]` (FILTER matches the line's
//! name, e.g. `weights` or `shm`).

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use psqd_core::EnvSpec;
use psqd_transport::{TransportConfig, TransportKind, open_learner};
use psqd_transport_testkit as testing;
use serde_json::json;

const HELPER: &str = env!("CARGO_BIN_EXE_psqd-transport-helper");
const BATCH: usize = 1024;
const SECONDS: u64 = 3;

fn spec() -> EnvSpec {
    EnvSpec {
        name: "point-nav".into(),
        obs_dim: 2,
        action_dim: 2,
        subtasks: vec!["obstacle".into(), "top_reach".into(), "side_reach".into()],
        horizon: 101,
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .next()
        .unwrap_or("?")
        .to_string()
}

/// p50, p99 and max of latencies in nanoseconds, as microseconds.
fn percentiles(mut ns: Vec<u64>) -> serde_json::Value {
    if ns.is_empty() {
        return json!(null);
    }
    ns.sort_unstable();
    let at = |q: f64| ns[((ns.len() as f64 - 1.0) * q).round() as usize] as f64 / 1000.0;
    json!({"p50": at(0.5), "p99": at(0.99), "max": at(1.0), "samples": ns.len()})
}

/// Share of batches sent within `window_ns` of another one (any actor): how often batches
/// compete for the learner and the two cores.
fn crowded_share(mut sent_ns: Vec<u64>, window_ns: u64) -> f64 {
    sent_ns.sort_unstable();
    let near = |i: usize| {
        (i > 0 && sent_ns[i] - sent_ns[i - 1] < window_ns)
            || (i + 1 < sent_ns.len() && sent_ns[i + 1] - sent_ns[i] < window_ns)
    };
    let crowded = (0..sent_ns.len()).filter(|&i| near(i)).count();
    crowded as f64 / sent_ns.len().max(1) as f64
}

fn config(kind: TransportKind, name: &str) -> TransportConfig {
    let run = format!("b{}-{name}", std::process::id());
    let mut cfg = TransportConfig::new(&run, &spec(), kind).expect("bench config");
    cfg.limits.max_batch = BATCH;
    cfg.limits.max_actors = 8;
    cfg.limits.max_weights_bytes = 4_000_000;
    cfg
}

fn helper(cfg: &TransportConfig, mode: &str, extra: &[String]) -> Child {
    Command::new(HELPER)
        .args([mode, "--kind", &cfg.kind.to_string(), "--run", &cfg.run_id])
        .args(["--addr", &cfg.grpc.learner_addr])
        .args(["--max-actors", &cfg.limits.max_actors.to_string()])
        .args(["--max-batch", &cfg.limits.max_batch.to_string()])
        .args([
            "--max-weights-bytes",
            &cfg.limits.max_weights_bytes.to_string(),
        ])
        .args(extra)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the transport helper")
}

/// Waits for the helper's `ready` line, then drains the rest of its stderr in the background.
fn wait_ready(child: &mut Child) {
    let stderr = child.stderr.take().expect("piped stderr");
    let mut lines = BufReader::new(stderr).lines();
    for line in lines.by_ref() {
        match line {
            Ok(l) if l == "ready" => break,
            Ok(l) => eprintln!("helper: {l}"),
            Err(_) => break,
        }
    }
    std::thread::spawn(move || {
        for line in lines.map_while(Result::ok) {
            eprintln!("helper: {line}");
        }
    });
}

fn transitions(kind: TransportKind, actors: u32, paced: bool, batch: usize) -> serde_json::Value {
    let mode = if paced { "paced" } else { "saturated" };
    let mut cfg = config(kind, &format!("t{actors}{mode}{batch}{kind}"));
    let mut ports = open_learner(&cfg).expect("open learner");
    if let Some(addr) = ports.grpc_addr {
        cfg.grpc.learner_addr = format!("http://{addr}");
    }
    let pause = if paced { "1000" } else { "0" };
    let mut children: Vec<Child> = (0..actors)
        .map(|a| {
            let extra: Vec<String> = [
                "--actor",
                &a.to_string(),
                "--seconds",
                &SECONDS.to_string(),
                "--batch-size",
                &batch.to_string(),
                "--pause-us",
                pause,
                "--arrivals",
                "poisson",
                "--stamp",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            helper(&cfg, "actor", &extra)
        })
        .collect();
    let mut out = Vec::with_capacity(64 * BATCH);
    let (mut latencies, mut sent_at) = (Vec::new(), Vec::new());
    // Batches that were the only one a `recv` returned: no other batch shared their wake-up.
    let mut alone = Vec::new();
    let (mut total, mut first, mut last) = (0u64, None, Instant::now());
    let mut running = children.len();
    while running > 0 {
        out.clear();
        let n = ports
            .source
            .recv(&mut out, usize::MAX, Duration::from_millis(50))
            .expect("receive");
        if n > 0 {
            let now = now_ns();
            last = Instant::now();
            first.get_or_insert(last);
            total += n as u64;
            // A batch's first record carries its send time (see the helper's `--stamp`).
            let before = latencies.len();
            for t in out.iter().filter(|t| testing::index_of(t) == 0) {
                latencies.push(now.saturating_sub(t.episode_id));
                sent_at.push(t.episode_id);
            }
            if latencies.len() == before + 1 {
                alone.push(latencies[before]);
            }
        } else {
            running = 0;
            for c in &mut children {
                if c.try_wait().ok().flatten().is_none() {
                    running += 1;
                }
            }
        }
    }
    for mut c in children {
        let _ = c.wait();
    }
    let stats = ports.source.stats();
    drop(ports);
    if kind == TransportKind::Shm {
        let _ = psqd_transport::shm::remove_run_domain(&cfg.run_id);
    }
    let seconds = first.map_or(0.0, |f| (last - f).as_secs_f64());
    json!({
        "bench": "transitions", "transport": kind.to_string(), "actors": actors, "mode": mode,
        "batch": batch, "transitions": total, "seconds": seconds,
        "transitions_per_s": if seconds > 0.0 { total as f64 / seconds } else { 0.0 },
        "alone_share": alone.len() as f64 / latencies.len().max(1) as f64,
        "alone_batch_latency_us": percentiles(alone),
        "batch_latency_us": percentiles(latencies), "rejected": stats.rejected_batches,
        "sent_within_60us_of_another": crowded_share(sent_at, 60_000),
    })
}

/// The shared-memory data path alone: one thread sends a batch and receives it back, so no
/// process waits for a CPU or a wake-up; what is left is validation, copies and iceoryx2.
fn shm_path(batch: usize) -> serde_json::Value {
    let cfg = config(TransportKind::Shm, &format!("p{batch}"));
    let mut ports = open_learner(&cfg).expect("open learner");
    let opener = {
        let cfg = cfg.clone();
        std::thread::spawn(move || psqd_transport::open_sink(&cfg, 0))
    };
    let mut out = Vec::with_capacity(2 * batch);
    while !opener.is_finished() {
        ports
            .source
            .recv(&mut out, usize::MAX, Duration::from_millis(5))
            .expect("receive");
    }
    let mut sink = opener.join().expect("opener").expect("open sink");
    let mut records = Vec::new();
    testing::fill_batch(cfg.dims, 0, 0, 0, batch, &mut records);
    let iterations = (4_000_000 / batch).clamp(2_000, 100_000);
    let mut latencies = Vec::with_capacity(iterations);
    let started = Instant::now();
    for _ in 0..iterations {
        let t0 = Instant::now();
        sink.send(&records).expect("send");
        out.clear();
        while out.len() < batch {
            ports
                .source
                .recv(&mut out, usize::MAX, Duration::from_secs(1))
                .expect("receive");
        }
        latencies.push(t0.elapsed().as_nanos() as u64);
    }
    let seconds = started.elapsed().as_secs_f64();
    let closer = std::thread::spawn(move || sink.close());
    while !closer.is_finished() {
        ports
            .source
            .recv(&mut out, usize::MAX, Duration::from_millis(5))
            .expect("receive");
    }
    let _ = closer.join();
    drop(ports);
    let _ = psqd_transport::shm::remove_run_domain(&cfg.run_id);
    json!({
        "bench": "shm_path", "transport": "shm", "batch": batch, "batches": iterations,
        "transitions_per_s": (iterations * batch) as f64 / seconds,
        "batch_latency_us": percentiles(latencies),
    })
}

fn weights(kind: TransportKind, bytes: usize, subscribers: usize) -> serde_json::Value {
    let mut cfg = config(kind, &format!("w{bytes}x{subscribers}{kind}"));
    let mut ports = open_learner(&cfg).expect("open learner");
    if let Some(addr) = ports.grpc_addr {
        cfg.grpc.learner_addr = format!("http://{addr}");
    }
    // A learner publishes every few hundred updates: many versions per run, each delivered
    // while the actors are up (subscribers `--hold` until all are done, so one finishing and
    // tearing down does not compete with the others still receiving).
    let (versions, interval) = if bytes > 1_000_000 {
        (100u64, Duration::from_millis(30))
    } else {
        (200u64, Duration::from_millis(10))
    };
    let mut children: Vec<Child> = (0..subscribers)
        .map(|_| {
            helper(
                &cfg,
                "weights",
                &[
                    "--until-version".to_string(),
                    versions.to_string(),
                    "--hold".to_string(),
                ],
            )
        })
        .collect();
    for c in &mut children {
        wait_ready(c);
    }
    let mut payload = vec![0u8; bytes];
    for (i, b) in payload.iter_mut().enumerate() {
        *b = i as u8;
    }
    for version in 1..=versions {
        payload[..8].copy_from_slice(&now_ns().to_le_bytes());
        ports
            .weights
            .publish(version, 0, &payload)
            .expect("publish weights");
        std::thread::sleep(interval);
    }
    for c in &mut children {
        drop(c.stdin.take()); // releases `--hold`
    }
    let (mut latencies, mut first) = (Vec::new(), Vec::new());
    for c in children {
        let output = c.wait_with_output().expect("subscriber output");
        for line in String::from_utf8_lossy(&output.stdout).lines() {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(line)
                && let Some(ns) = v["latency_ns"].as_u64()
            {
                latencies.push(ns);
                if v["version"] == 1 {
                    first.push(ns);
                }
            }
        }
    }
    drop(ports);
    if kind == TransportKind::Shm {
        let _ = psqd_transport::shm::remove_run_domain(&cfg.run_id);
    }
    let received = latencies.len();
    json!({
        "bench": "weights", "transport": kind.to_string(), "bytes": bytes,
        "subscribers": subscribers, "published": versions, "received": received,
        "latency_us": percentiles(latencies),
        // The first snapshot, included above, also maps fresh shared-memory pages in every
        // process: its worst delivery on its own.
        "first_version_max_us": first.iter().max().map(|&ns| ns as f64 / 1000.0),
    })
}

fn main() {
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with("--"));
    let wanted = |name: &str| filter.as_deref().is_none_or(|f| name.contains(f));
    let emit = |mut line: serde_json::Value| {
        line["loadavg_1m"] = json!(loadavg());
        println!("{line}");
    };
    emit(json!({
        "bench": "machine",
        "cpus": std::thread::available_parallelism().map_or(0, |n| n.get()),
    }));
    // Saturated: throughput (latency there is queueing). Paced: latency of a lone batch.
    // 32 is what actors send by default (`[actors] batch_size`).
    let runs = [(false, BATCH), (true, BATCH), (true, 64), (true, 32)];
    for actors in [1, 4] {
        for (paced, batch) in runs {
            for kind in [TransportKind::Shm, TransportKind::Grpc] {
                let name = format!("transitions {kind} {actors}");
                if wanted(&name) {
                    emit(transitions(kind, actors, paced, batch));
                }
            }
        }
    }
    for batch in [64, 1024] {
        if wanted(&format!("shm_path {batch}")) {
            emit(shm_path(batch));
        }
    }
    for bytes in [300_000, 3_000_000] {
        for subscribers in [1, 8] {
            for kind in [TransportKind::Shm, TransportKind::Grpc] {
                let name = format!("weights {kind} {bytes} {subscribers}");
                if wanted(&name) {
                    emit(weights(kind, bytes, subscribers));
                }
            }
        }
    }
}
