//! The transport conformance suite: every property is written once, generic over the
//! transport, and instantiated for shared memory and for gRPC (`conformance!` at the bottom).
//! Each test uses its own run id (so its own iceoryx2 prefix) and port 0.

use std::collections::HashMap;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use psqd_core::EnvSpec;
use psqd_core::wire::{Transition, WireDims};
use psqd_transport::{
    LearnerPorts, TransitionSource, TransportConfig, TransportError, TransportKind, open_learner,
    open_sink, open_weights_subscriber,
};
use psqd_transport_testkit as testing;

const HELPER: &str = env!("CARGO_BIN_EXE_psqd-transport-helper");
const RECV_TIMEOUT: Duration = Duration::from_millis(200);
/// A `recv` limit that takes whatever arrived.
const ALL: usize = usize::MAX;
/// A test that has not seen everything after this long has lost data.
const DEADLINE: Duration = Duration::from_secs(60);

fn spec() -> EnvSpec {
    EnvSpec {
        name: "point-nav".into(),
        obs_dim: 2,
        action_dim: 2,
        subtasks: vec!["obstacle".into(), "top_reach".into(), "side_reach".into()],
        horizon: 101,
    }
}

fn dims() -> WireDims {
    WireDims::from_spec(&spec()).unwrap()
}

/// A run of its own for one test.
fn run_config(kind: TransportKind, test: &str) -> TransportConfig {
    static SEQ: AtomicU32 = AtomicU32::new(0);
    let run_id = format!(
        "c{}-{}-{}-{}",
        std::process::id(),
        SEQ.fetch_add(1, Ordering::Relaxed),
        test,
        kind
    );
    let mut cfg = TransportConfig::new(&run_id, &spec(), kind).unwrap();
    cfg.shm.ready_timeout = Duration::from_secs(20);
    cfg.grpc.connect_timeout = Duration::from_secs(20);
    cfg
}

/// Starts the learner's ports and points the actors' config at them.
fn learner(cfg: &mut TransportConfig) -> LearnerPorts {
    let ports = open_learner(cfg).unwrap();
    if let Some(addr) = ports.grpc_addr {
        cfg.grpc.learner_addr = format!("http://{addr}");
    }
    ports
}

/// Receives until `expected` transitions arrived and `done()` (the senders have finished,
/// which over shm needs the learner to keep receiving to confirm their close), then a little
/// more to catch duplicates; optionally sleeps after each receive (a slow learner).
fn collect(
    source: &mut dyn TransitionSource,
    expected: usize,
    slow: Option<Duration>,
    done: impl Fn() -> bool,
) -> Vec<Transition> {
    let mut out = Vec::new();
    let started = Instant::now();
    while (out.len() < expected || !done()) && started.elapsed() < DEADLINE {
        source
            .recv(&mut out, ALL, RECV_TIMEOUT.min(Duration::from_millis(20)))
            .unwrap();
        if let Some(pause) = slow {
            std::thread::sleep(pause);
        }
    }
    // Anything beyond `expected` is a duplicate; give it a chance to show up.
    source
        .recv(&mut out, ALL, Duration::from_millis(50))
        .unwrap();
    out
}

type ActorThread = std::thread::JoinHandle<Result<psqd_transport::SinkStats, TransportError>>;

fn all_finished(threads: &[ActorThread]) -> impl Fn() -> bool + '_ {
    || threads.iter().all(|t| t.is_finished())
}

/// Each actor's transitions arrived exactly once, in order, bit for bit as sent.
/// `received` is exactly actor 0's records `indices` (generation 0), in order.
fn assert_records_of_actor_0(received: &[Transition], indices: std::ops::Range<u64>) {
    let expected: Vec<Transition> = indices
        .clone()
        .map(|i| testing::numbered(dims(), 0, 0, i))
        .collect();
    assert!(
        received == expected,
        "got {} records starting at index {:?}, expected {indices:?}",
        received.len(),
        received.first().map(testing::index_of)
    );
}

fn assert_exact(received: &[Transition], actors: u32, per_actor: u64, generation: u64) {
    let mut next: HashMap<u32, u64> = HashMap::new();
    for t in received {
        let index = next.entry(t.actor_id).or_insert(0);
        assert_eq!(
            *t,
            testing::numbered(dims(), t.actor_id, generation, *index),
            "actor {} record {} is lost, duplicated, reordered or corrupt",
            t.actor_id,
            index
        );
        *index += 1;
    }
    for actor in 0..actors {
        assert_eq!(
            next.get(&actor).copied().unwrap_or(0),
            per_actor,
            "actor {actor}: wrong count"
        );
    }
    assert_eq!(received.len() as u64, u64::from(actors) * per_actor);
}

/// Sends `batches` numbered batches from `actor` on its own thread.
fn spawn_actor(cfg: &TransportConfig, actor: u32, batches: u64, batch_size: usize) -> ActorThread {
    let cfg = cfg.clone();
    std::thread::spawn(move || {
        let mut sink = open_sink(&cfg, actor)?;
        let mut batch = Vec::new();
        for b in 0..batches {
            testing::fill_batch(
                dims(),
                actor,
                0,
                b * batch_size as u64,
                batch_size,
                &mut batch,
            );
            sink.send(&batch)?;
        }
        sink.close()
    })
}

/// No file of this run is left in shared memory or iceoryx2's directory.
fn assert_no_leftovers(cfg: &TransportConfig) {
    if cfg.kind != TransportKind::Shm {
        return;
    }
    psqd_transport::shm::remove_run_domain(&cfg.run_id).unwrap();
    let prefix = psqd_transport::shm::run_prefix(&cfg.run_id);
    let mut left = Vec::new();
    for dir in ["/dev/shm", "/tmp/iceoryx2"] {
        walk(std::path::Path::new(dir), &prefix, &mut left);
    }
    assert!(
        left.is_empty(),
        "run {} left files behind: {left:?}",
        cfg.run_id
    );
}

fn walk(dir: &std::path::Path, prefix: &str, left: &mut Vec<String>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            walk(&path, prefix, left);
        } else if entry.file_name().to_string_lossy().contains(prefix) {
            left.push(path.display().to_string());
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The properties, each generic over the transport.

fn exact_counts_and_per_actor_order(kind: TransportKind) {
    let mut cfg = run_config(kind, "exact");
    let mut ports = learner(&mut cfg);
    let (actors, batches, size) = (4u32, 40u64, 64usize);
    let threads: Vec<_> = (0..actors)
        .map(|a| spawn_actor(&cfg, a, batches, size))
        .collect();
    let expected = (actors as usize) * (batches as usize) * size;
    let received = collect(
        ports.source.as_mut(),
        expected,
        None,
        all_finished(&threads),
    );
    for t in threads {
        let stats = t.join().unwrap().unwrap();
        assert_eq!(stats.transitions, batches * size as u64);
    }
    assert_exact(&received, actors, batches * size as u64, 0);
    assert_eq!(ports.source.stats().rejected_batches, 0);
    drop(ports);
    assert_no_leftovers(&cfg);
}

fn slow_learner_applies_backpressure_without_loss(kind: TransportKind) {
    let mut cfg = run_config(kind, "slow");
    cfg.shm.buffer_batches = 2;
    cfg.grpc.queue_batches = 1;
    cfg.grpc.window_bytes = 64 * 1024;
    let mut ports = learner(&mut cfg);
    let (actors, batches, size) = (3u32, 60u64, 256usize);
    let threads: Vec<_> = (0..actors)
        .map(|a| spawn_actor(&cfg, a, batches, size))
        .collect();
    // Far slower than the actors: their queues fill up and they must wait, not drop.
    let received = collect(
        ports.source.as_mut(),
        (actors as usize) * (batches as usize) * size,
        Some(Duration::from_millis(3)),
        all_finished(&threads),
    );
    for t in threads {
        t.join().unwrap().unwrap();
    }
    assert_exact(&received, actors, batches * size as u64, 0);
    drop(ports);
    assert_no_leftovers(&cfg);
}

fn learner_starting_after_the_actors_loses_nothing(kind: TransportKind) {
    let mut cfg = run_config(kind, "late");
    if kind == TransportKind::Grpc {
        // The actors need the address before the learner exists: take a free port now.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        cfg.grpc.listen = ([127, 0, 0, 1], port).into();
        cfg.grpc.learner_addr = format!("http://127.0.0.1:{port}");
    }
    let (actors, batches, size) = (2u32, 20u64, 32usize);
    let threads: Vec<_> = (0..actors)
        .map(|a| spawn_actor(&cfg, a, batches, size))
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    let mut ports = open_learner(&cfg).unwrap();
    let expected = (actors as usize) * (batches as usize) * size;
    let received = collect(
        ports.source.as_mut(),
        expected,
        None,
        all_finished(&threads),
    );
    for t in threads {
        t.join().unwrap().unwrap();
    }
    assert_exact(&received, actors, batches * size as u64, 0);
    drop(ports);
    assert_no_leftovers(&cfg);
}

/// Regression: over shm, batches that found the learner's queue full before the learner's
/// first `receive` (its subscriber not yet attached to the actor) were silently discarded.
fn learner_slow_to_start_receiving_loses_nothing(kind: TransportKind) {
    let mut cfg = run_config(kind, "idle");
    cfg.shm.buffer_batches = 2;
    cfg.grpc.queue_batches = 1;
    let mut ports = learner(&mut cfg);
    let (batches, size) = (30u64, 64usize);
    let threads = vec![spawn_actor(&cfg, 0, batches, size)];
    std::thread::sleep(Duration::from_millis(300));
    let expected = batches as usize * size;
    let received = collect(
        ports.source.as_mut(),
        expected,
        None,
        all_finished(&threads),
    );
    for t in threads {
        t.join().unwrap().unwrap();
    }
    assert_exact(&received, 1, expected as u64, 0);
    drop(ports);
    assert_no_leftovers(&cfg);
}

fn payload(version: u64, len: usize) -> Vec<u8> {
    (0..len).map(|i| (version as usize + i) as u8).collect()
}

fn late_weights_subscriber_gets_the_latest_at_once(kind: TransportKind) {
    let mut cfg = run_config(kind, "wlate");
    let mut ports = learner(&mut cfg);
    for version in 1..=5 {
        ports
            .weights
            .publish(version, 0, &payload(version, 1000))
            .unwrap();
    }
    let mut sub = open_weights_subscriber(&cfg, 0).unwrap();
    let got = sub
        .wait_newer(Duration::from_secs(5))
        .unwrap()
        .expect("latest snapshot");
    assert_eq!(
        got.version, 5,
        "a late subscriber gets the latest, not an older one"
    );
    assert_eq!(got.payload, payload(5, 1000));
    assert_eq!(sub.try_latest().unwrap(), None, "nothing newer yet");
    ports.weights.publish(6, 2, &payload(6, 3000)).unwrap();
    let got = sub
        .wait_newer(Duration::from_secs(5))
        .unwrap()
        .expect("next snapshot");
    assert_eq!((got.version, got.level), (6, 2));
    assert_eq!(got.payload, payload(6, 3000));
    drop(sub);
    drop(ports);
    assert_no_leftovers(&cfg);
}

fn weights_versions_only_increase(kind: TransportKind) {
    let mut cfg = run_config(kind, "wver");
    let mut ports = learner(&mut cfg);
    ports.weights.publish(10, 0, b"ten").unwrap();
    let err = ports.weights.publish(10, 0, b"again").unwrap_err();
    assert!(
        matches!(
            err,
            TransportError::StaleVersion {
                last: 10,
                found: 10
            }
        ),
        "{err}"
    );
    assert!(ports.weights.publish(3, 0, b"older").is_err());
    let mut subs: Vec<_> = (0..3)
        .map(|a| open_weights_subscriber(&cfg, a).unwrap())
        .collect();
    let publisher = std::thread::spawn(move || {
        for version in 11..=200u64 {
            ports
                .weights
                .publish(version, 1, &payload(version, 64))
                .unwrap();
            if version % 20 == 0 {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        ports
    });
    for sub in &mut subs {
        let mut seen = Vec::new();
        let started = Instant::now();
        while seen.last() != Some(&200) && started.elapsed() < DEADLINE {
            if let Some(s) = sub.wait_newer(RECV_TIMEOUT).unwrap() {
                if s.version > 10 {
                    assert_eq!(s.payload, payload(s.version, 64));
                }
                seen.push(s.version);
            }
        }
        assert!(
            seen.windows(2).all(|w| w[0] < w[1]),
            "versions went back: {seen:?}"
        );
        assert_eq!(seen.last(), Some(&200), "the newest version always arrives");
    }
    let ports = publisher.join().unwrap();
    drop(subs);
    drop(ports);
    assert_no_leftovers(&cfg);
}

fn helper_actor(cfg: &TransportConfig, actor: u32, generation: u64, batches: u64) -> Child {
    Command::new(HELPER)
        .args([
            "actor",
            "--kind",
            &cfg.kind.to_string(),
            "--run",
            &cfg.run_id,
        ])
        .args(["--addr", &cfg.grpc.learner_addr])
        .args(["--max-actors", &cfg.limits.max_actors.to_string()])
        .args(["--actor", &actor.to_string()])
        .args(["--generation", &generation.to_string()])
        .args(["--batches", &batches.to_string(), "--batch-size", "32"])
        .args(["--pause-us", if batches == 0 { "500" } else { "0" }])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn killed_actor_process_rejoins_cleanly(kind: TransportKind) {
    let mut cfg = run_config(kind, "kill");
    // Few publisher slots: a kill that leaked its slot would soon lock the restarts out.
    cfg.limits.max_actors = 1;
    let mut ports = learner(&mut cfg);
    let mut received = Vec::new();
    let kills = 6u64;
    for generation in 0..kills {
        let mut child = helper_actor(&cfg, 0, generation, 0);
        // Let it deliver something, then kill it in the middle of sending.
        let started = Instant::now();
        let before = received.len();
        while received.len() < before + 200 && started.elapsed() < DEADLINE {
            ports.source.recv(&mut received, ALL, RECV_TIMEOUT).unwrap();
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
    }
    let (batches, size) = (50u64, 32u64);
    let last = helper_actor(&cfg, 0, kills, batches);
    let started = Instant::now();
    while received
        .iter()
        .filter(|t| testing::generation_of(t) == kills)
        .count()
        < (batches * size) as usize
        && started.elapsed() < DEADLINE
    {
        ports.source.recv(&mut received, ALL, RECV_TIMEOUT).unwrap();
    }
    // Keep receiving while it closes (over shm the learner confirms the close).
    let mut last = last;
    while last.try_wait().unwrap().is_none() && started.elapsed() < DEADLINE {
        ports
            .source
            .recv(&mut received, ALL, Duration::from_millis(20))
            .unwrap();
    }
    let output = last.wait_with_output().unwrap();
    assert!(
        output.status.success(),
        "restarted actor failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    ports
        .source
        .recv(&mut received, ALL, Duration::from_millis(50))
        .unwrap();
    // Every generation delivered whole batches from its start, in order, uncorrupted; the
    // last one (not killed) delivered everything.
    let mut by_generation: HashMap<u64, Vec<Transition>> = HashMap::new();
    for t in received {
        by_generation
            .entry(testing::generation_of(&t))
            .or_default()
            .push(t);
    }
    for generation in 0..=kills {
        let got = by_generation.remove(&generation).unwrap_or_default();
        assert!(!got.is_empty(), "generation {generation} delivered nothing");
        assert_eq!(
            got.len() % size as usize,
            0,
            "a torn batch from generation {generation}"
        );
        for (i, t) in got.iter().enumerate() {
            assert_eq!(*t, testing::numbered(dims(), 0, generation, i as u64));
        }
        if generation == kills {
            assert_eq!(got.len() as u64, batches * size);
        }
    }
    assert!(by_generation.is_empty());
    assert_eq!(ports.source.stats().rejected_batches, 0);
    if kind == TransportKind::Shm {
        assert_no_dead_nodes(&cfg);
    }
    drop(ports);
    assert_no_leftovers(&cfg);
}

/// The killed processes' nodes were found and cleaned by their successors.
fn assert_no_dead_nodes(cfg: &TransportConfig) {
    use iceoryx2::prelude::*;
    let config = psqd_transport::shm::run_config(&cfg.run_id).unwrap();
    let mut dead = 0;
    Node::<ipc_threadsafe::Service>::list(&config, |state| {
        if matches!(state, NodeState::Dead(_)) {
            dead += 1;
        }
        CallbackProgression::Continue
    })
    .unwrap();
    assert_eq!(dead, 0, "stale nodes of killed actors remain");
}

fn malformed_batches_are_rejected_before_sending(kind: TransportKind) {
    let mut cfg = run_config(kind, "bad");
    let mut ports = learner(&mut cfg);
    // The learner acknowledges a new sink from `recv` (the handshake): keep receiving.
    let opener = {
        let cfg = cfg.clone();
        std::thread::spawn(move || open_sink(&cfg, 1))
    };
    let nothing = collect(ports.source.as_mut(), 0, None, || opener.is_finished());
    assert!(nothing.is_empty());
    let mut sink = opener.join().unwrap().unwrap();
    let good = testing::numbered(dims(), 1, 0, 0);

    let mut nan = good;
    nan.rewards[2] = f32::NAN;
    let err = sink.send(&[good, nan]).unwrap_err();
    assert!(
        err.is_invalid_input() && err.to_string().contains("rewards[2]"),
        "{err}"
    );

    let mut other_dims = testing::numbered(WireDims::new(3, 2, 3).unwrap(), 1, 0, 0);
    other_dims.obs[2] = 0.0;
    let err = sink.send(&[other_dims]).unwrap_err();
    assert!(err.to_string().contains("obs_dim is 3"), "{err}");

    let err = sink
        .send(&[testing::numbered(dims(), 2, 0, 0)])
        .unwrap_err();
    assert!(
        matches!(
            err,
            TransportError::ActorMismatch {
                batch: 1,
                record: 2
            }
        ),
        "{err}"
    );

    let too_many = vec![good; cfg.limits.max_batch + 1];
    let err = sink.send(&too_many).unwrap_err();
    assert!(matches!(err, TransportError::BatchTooLarge { .. }), "{err}");

    // The sink still works, and only the good batch arrives.
    sink.send(&[good]).unwrap();
    let closer = std::thread::spawn(move || sink.close());
    let received = collect(ports.source.as_mut(), 1, None, || closer.is_finished());
    closer.join().unwrap().unwrap();
    assert_eq!(received, vec![good]);
    assert_eq!(ports.source.stats().rejected_batches, 0);
    drop(ports);
    assert_no_leftovers(&cfg);
}

/// Batches of changing lengths, with refused batches between them, arrive exactly: what a
/// sink prepares for the next batch (shm loans its slot ahead) never leaks into another.
fn changing_batch_lengths_and_refusals_lose_nothing(kind: TransportKind) {
    let mut cfg = run_config(kind, "lengths");
    let mut ports = learner(&mut cfg);
    let max = cfg.limits.max_batch;
    let lengths = [5, 5, 1, max, max, 3, 64, 64, 64, 2, 5];
    let sender = {
        let cfg = cfg.clone();
        std::thread::spawn(move || -> Result<u64, TransportError> {
            let mut sink = open_sink(&cfg, 0)?;
            let (mut batch, mut sent) = (Vec::new(), 0u64);
            for (i, &len) in lengths.iter().enumerate() {
                testing::fill_batch(dims(), 0, 0, sent, len, &mut batch);
                if i % 3 == 1 {
                    // The same length refused first (a NaN in the last record).
                    let mut bad = batch.clone();
                    bad[len - 1].obs[0] = f32::NAN;
                    assert!(sink.send(&bad).unwrap_err().is_invalid_input());
                }
                sink.send(&batch)?;
                sent += len as u64;
            }
            Ok(sink.close()?.transitions)
        })
    };
    let expected: usize = lengths.iter().sum();
    let received = collect(ports.source.as_mut(), expected, None, || {
        sender.is_finished()
    });
    assert_eq!(sender.join().unwrap().unwrap(), expected as u64);
    assert_exact(&received, 1, expected as u64, 0);
    assert_eq!(ports.source.stats().rejected_batches, 0);
    drop(ports);
    assert_no_leftovers(&cfg);
}

fn actor_with_other_dimensions_is_refused(kind: TransportKind) {
    let mut cfg = run_config(kind, "dims");
    let mut ports = learner(&mut cfg);
    let mut other = cfg.clone();
    other.dims = WireDims::new(6, 3, 2).unwrap();
    let attempt = std::thread::spawn(move || {
        open_sink(&other, 0).and_then(|mut sink| {
            // gRPC learns the learner's dimensions from its first answer.
            sink.send(&[testing::numbered(other.dims, 0, 0, 0)])?;
            sink.close().map(|_| ())
        })
    });
    let out = collect(ports.source.as_mut(), 0, None, || attempt.is_finished());
    let err = attempt
        .join()
        .unwrap()
        .expect_err("a sink of other dimensions must be refused");
    assert!(err.to_string().contains("obs_dim"), "{err}");
    assert!(out.is_empty());
    drop(ports);
    assert_no_leftovers(&cfg);
}

/// Values beyond the learner's bounds — a finite but absurd reward (3e38), an action outside
/// the action box — are refused by the learner whole, counted with the reason naming the bound,
/// and nothing of them is ingested; a good batch after them arrives. The sinks know no bounds
/// beyond finiteness (a forged or broken actor): the learner is where they hold.
fn values_beyond_the_learners_limits_are_refused_and_counted(kind: TransportKind) {
    use psqd_core::wire::ValueLimits;
    let mut cfg = run_config(kind, "limits");
    cfg.limits.values = ValueLimits {
        max_abs_obs: 1e4,
        max_abs_action: 2.0,
        max_abs_reward: 1e4,
    };
    let mut ports = learner(&mut cfg);
    let mut actor_cfg = cfg.clone();
    actor_cfg.limits.values = ValueLimits::FINITE;
    let good = testing::numbered(dims(), 1, 0, 0);
    let mut huge_reward = testing::numbered(dims(), 1, 0, 1);
    huge_reward.rewards[1] = 3e38;
    let mut outside_the_box = testing::numbered(dims(), 1, 0, 1);
    outside_the_box.action[0] = 5.0;
    let cases = [
        (vec![good, huge_reward], "limits.max_abs_reward"),
        (vec![outside_the_box], "limits.max_abs_action"),
        (vec![good], ""),
    ];
    let mut received = Vec::new();
    for (i, (batch, key)) in cases.into_iter().enumerate() {
        let opener = {
            let cfg = actor_cfg.clone();
            std::thread::spawn(move || open_sink(&cfg, 1))
        };
        assert!(collect(ports.source.as_mut(), 0, None, || opener.is_finished()).is_empty());
        let mut sink = opener.join().unwrap().unwrap();
        let sent = sink.send(&batch);
        let closer = std::thread::spawn(move || sink.close());
        let expected = if key.is_empty() { batch.len() } else { 0 };
        received.extend(collect(ports.source.as_mut(), expected, None, || {
            closer.is_finished()
        }));
        let closed = closer.join().unwrap();
        let stats = ports.source.stats();
        if key.is_empty() {
            sent.unwrap();
            closed.unwrap();
            continue;
        }
        assert_eq!(stats.rejected_batches, i as u64 + 1, "{stats:?}");
        let why = stats.last_rejection.unwrap_or_default();
        assert!(why.contains(key), "{why}");
        if kind == TransportKind::Grpc {
            // The sender hears why, on the send or at the latest when it closes.
            let err = sent
                .err()
                .or(closed.err())
                .expect("the learner refused the batch");
            assert!(err.to_string().contains(key), "{err}");
        }
    }
    assert_eq!(received, vec![good], "only the good batch is ingested");
    drop(ports);
    assert_no_leftovers(&cfg);
}

/// The pacing contract's bound: a learner that stops reading holds every actor within the
/// configured number of batches in flight (sent, not yet wholly taken), wherever they are
/// buffered (over gRPC: the sink, HTTP/2, the server), and loses nothing once it reads on.
fn a_learner_that_stops_reading_holds_every_actor_within_its_bound(kind: TransportKind) {
    let mut cfg = run_config(kind, "hold");
    cfg.shm.buffer_batches = 4;
    cfg.grpc.queue_batches = 3;
    let bound = cfg.in_flight_batches() as u64;
    assert_eq!(bound, if kind == TransportKind::Shm { 4 } else { 3 });
    let mut ports = learner(&mut cfg);
    let (actors, size) = (3u32, 16usize);
    let sent: Arc<Vec<AtomicU64>> = Arc::new((0..actors).map(|_| AtomicU64::new(0)).collect());
    let stop = Arc::new(AtomicBool::new(false));
    let threads: Vec<ActorThread> = (0..actors)
        .map(|a| {
            let (cfg, sent, stop) = (cfg.clone(), Arc::clone(&sent), Arc::clone(&stop));
            std::thread::spawn(move || {
                let mut sink = open_sink(&cfg, a)?;
                let mut batch = Vec::new();
                let mut b = 0u64;
                while !stop.load(Ordering::Acquire) {
                    testing::fill_batch(dims(), a, 0, b * size as u64, size, &mut batch);
                    sink.send(&batch)?;
                    b += 1;
                    sent[a as usize].store(b, Ordering::Release);
                }
                sink.close()
            })
        })
        .collect();
    // Read a while in odd-sized pieces (so batches are split), until every actor got through.
    let mut received = Vec::new();
    let started = Instant::now();
    let of_actor = |r: &[Transition], a: u32| r.iter().filter(|t| t.actor_id == a).count();
    while (0..actors).any(|a| of_actor(&received, a) < 3 * size) && started.elapsed() < DEADLINE {
        let n = ports
            .source
            .recv(&mut received, 7, Duration::from_millis(20))
            .unwrap();
        assert!(n <= 7, "recv returned {n} transitions, asked for 7 at most");
    }
    // Stop reading; wait until no actor gets anything more out.
    let counts = || -> Vec<u64> { sent.iter().map(|c| c.load(Ordering::Acquire)).collect() };
    let (mut last, mut still_since) = (counts(), Instant::now());
    while still_since.elapsed() < Duration::from_millis(500) && started.elapsed() < DEADLINE {
        std::thread::sleep(Duration::from_millis(50));
        let now = counts();
        if now != last {
            (last, still_since) = (now, Instant::now());
        }
    }
    for a in 0..actors {
        let taken_whole = (of_actor(&received, a) / size) as u64;
        let in_flight = last[a as usize].saturating_sub(taken_whole);
        assert!(
            in_flight <= bound,
            "actor {a}: {in_flight} batches in flight ({} sent, {taken_whole} taken), bound {bound}",
            last[a as usize]
        );
        assert!(
            !threads[a as usize].is_finished(),
            "actor {a} is not held but gone (its send failed?)"
        );
    }
    // Reading on releases them; nothing was lost or duplicated.
    stop.store(true, Ordering::Release);
    let rest = collect(ports.source.as_mut(), 0, None, all_finished(&threads));
    received.extend(rest);
    let mut per_actor = Vec::new();
    for t in threads {
        per_actor.push(t.join().unwrap().unwrap().transitions);
    }
    for (a, &n) in per_actor.iter().enumerate() {
        let mine: Vec<Transition> = received
            .iter()
            .filter(|t| t.actor_id == a as u32)
            .copied()
            .collect();
        assert_eq!(mine.len() as u64, n, "actor {a}");
        for (i, t) in mine.iter().enumerate() {
            assert_eq!(
                *t,
                testing::numbered(dims(), a as u32, 0, i as u64),
                "actor {a}"
            );
        }
    }
    drop(ports);
    assert_no_leftovers(&cfg);
}

/// `recv` never returns more than it was asked for: batches are split, their rest comes first
/// with the next `recv`, and every actor's transitions arrive exactly, in order.
fn recv_returns_at_most_what_was_asked_for(kind: TransportKind) {
    let mut cfg = run_config(kind, "atmost");
    let mut ports = learner(&mut cfg);
    let (actors, batches, size) = (2u32, 30u64, 64usize);
    let threads: Vec<_> = (0..actors)
        .map(|a| spawn_actor(&cfg, a, batches, size))
        .collect();
    let expected = (actors as usize) * (batches as usize) * size;
    let mut received = Vec::new();
    let started = Instant::now();
    let limits = [1usize, 7, 64, 100, 3, 200];
    let mut i = 0;
    while (received.len() < expected || !all_finished(&threads)()) && started.elapsed() < DEADLINE {
        let max = limits[i % limits.len()];
        i += 1;
        let before = received.len();
        let n = ports
            .source
            .recv(&mut received, max, Duration::from_millis(20))
            .unwrap();
        assert!(
            n <= max,
            "recv returned {n} transitions, asked for {max} at most"
        );
        assert_eq!(
            received.len(),
            before + n,
            "recv appended other than it said"
        );
    }
    assert_eq!(
        ports.source.recv(&mut received, 0, Duration::ZERO).unwrap(),
        0
    );
    for t in threads {
        t.join().unwrap().unwrap();
    }
    assert_exact(&received, actors, batches * size as u64, 0);
    let stats = ports.source.stats();
    assert_eq!(stats.transitions, expected as u64);
    assert_eq!(
        stats.batches,
        u64::from(actors) * batches,
        "batches wholly taken"
    );
    drop(ports);
    assert_no_leftovers(&cfg);
}

macro_rules! conformance {
    ($($name:ident),* $(,)?) => {
        mod shm {
            $( #[test] fn $name() { super::$name(psqd_transport::TransportKind::Shm) } )*
        }
        mod grpc {
            $( #[test] fn $name() { super::$name(psqd_transport::TransportKind::Grpc) } )*
        }
    };
}

conformance!(
    exact_counts_and_per_actor_order,
    slow_learner_applies_backpressure_without_loss,
    learner_starting_after_the_actors_loses_nothing,
    learner_slow_to_start_receiving_loses_nothing,
    late_weights_subscriber_gets_the_latest_at_once,
    weights_versions_only_increase,
    killed_actor_process_rejoins_cleanly,
    malformed_batches_are_rejected_before_sending,
    changing_batch_lengths_and_refusals_lose_nothing,
    actor_with_other_dimensions_is_refused,
    values_beyond_the_learners_limits_are_refused_and_counted,
    a_learner_that_stops_reading_holds_every_actor_within_its_bound,
    recv_returns_at_most_what_was_asked_for,
);

// ---------------------------------------------------------------------------------------------
// Checks that only make sense for one transport: input that bypasses the sink.

/// Over shm a process could write a batch without going through `ShmSink` (a bug or an old
/// build): the learner still validates and drops it whole.
#[test]
fn shm_learner_rejects_a_corrupt_batch_written_directly() {
    use psqd_transport::shm::{BatchHeader, ServiceNames};
    let mut cfg = run_config(TransportKind::Shm, "raw");
    let mut ports = learner(&mut cfg);
    {
        let node = psqd_transport::shm::open_node(&cfg).unwrap();
        let names = ServiceNames::for_run(&cfg.run_id);
        let service = node
            .service_builder(&names.transitions.as_str().try_into().unwrap())
            .publish_subscribe::<[Transition]>()
            .user_header::<BatchHeader>()
            .open()
            .unwrap();
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(4)
            .create()
            .unwrap();
        let good = testing::numbered(dims(), 3, 0, 0);
        let mut bad = good;
        bad.next_obs[1] = f32::INFINITY;
        let mut garbage_in_padding = good;
        garbage_in_padding.action[3] = 7.0;
        let batches: [(&[Transition], u32); 4] = [
            (&[good, bad], 2),
            (&[garbage_in_padding], 1),
            (&[good], 5), // header claims more than the slice holds
            (&[good, good], 2),
        ];
        for (records, count) in batches {
            let mut sample = publisher.loan_slice_uninit(records.len()).unwrap();
            *sample.user_header_mut() = BatchHeader {
                batch_seq: 0,
                actor_id: 3,
                count,
                flags: 0,
                reserved: 0,
            };
            sample.write_from_slice(records).send().unwrap();
        }
        let mut out = Vec::new();
        let started = Instant::now();
        while out.len() < 2 && started.elapsed() < DEADLINE {
            ports.source.recv(&mut out, ALL, RECV_TIMEOUT).unwrap();
        }
        assert_eq!(
            out,
            vec![good, good],
            "only the last, valid batch is ingested"
        );
    }
    let stats = ports.source.stats();
    assert_eq!(stats.rejected_batches, 3);
    assert!(
        stats
            .last_rejection
            .as_deref()
            .unwrap_or("")
            .contains("5 transitions"),
        "{stats:?}"
    );
    drop(ports);
    assert_no_leftovers(&cfg);
}

/// A learner that goes away and comes back (the supervisor restarting it): batches sent
/// while none is connected are counted as undelivered, never silently; once the new learner
/// subscribes, the sink hand-shakes again and everything after arrives exactly.
#[test]
fn shm_sink_rejoins_a_restarted_learner_and_counts_what_found_none() {
    let mut cfg = run_config(TransportKind::Shm, "rejoin");
    let mut first = learner(&mut cfg);
    let size = 16usize;
    let (to_sender, from_test) = std::sync::mpsc::channel::<&'static str>();
    let (to_test, from_sender) = std::sync::mpsc::channel::<u64>();
    let sender = {
        let cfg = cfg.clone();
        std::thread::spawn(
            move || -> Result<psqd_transport::SinkStats, TransportError> {
                let mut sink = open_sink(&cfg, 0)?;
                let mut batch = Vec::new();
                let mut index = 0u64;
                let mut send = |sink: &mut Box<dyn psqd_transport::TransitionSink>, n: usize| {
                    for _ in 0..n {
                        testing::fill_batch(dims(), 0, 0, index, size, &mut batch);
                        sink.send(&batch)?;
                        index += size as u64;
                    }
                    Ok::<u64, TransportError>(index)
                };
                to_test.send(send(&mut sink, 3)?).unwrap(); // to the first learner
                assert_eq!(from_test.recv().unwrap(), "first learner gone");
                to_test.send(send(&mut sink, 2)?).unwrap(); // to nobody
                assert_eq!(from_test.recv().unwrap(), "second learner up");
                send(&mut sink, 4)?; // to the second learner
                sink.close()
            },
        )
    };
    // The learner must be receiving for the sink's hello to be acknowledged.
    let mut out = Vec::new();
    let started = Instant::now();
    let mut sent = None;
    while sent.is_none_or(|n| (out.len() as u64) < n) && started.elapsed() < DEADLINE {
        first
            .source
            .recv(&mut out, ALL, Duration::from_millis(10))
            .unwrap();
        sent = sent.or(from_sender.try_recv().ok());
    }
    let sent = sent.expect("the sender reports its first batches");
    assert_exact(&out, 1, sent, 0);
    drop(first);
    to_sender.send("first learner gone").unwrap();
    let lost_from = from_sender.recv().unwrap();
    let mut second = learner(&mut cfg);
    to_sender.send("second learner up").unwrap();
    let received = collect(second.source.as_mut(), 4 * size, None, || {
        sender.is_finished()
    });
    let stats = sender.join().unwrap().unwrap();
    assert_eq!(stats.transitions, 9 * size as u64);
    assert_eq!(stats.undelivered, 2 * size as u64, "{stats:?}");
    // The second learner got exactly the four batches sent after it subscribed.
    assert_records_of_actor_0(&received, lost_from..lost_from + 4 * size as u64);
    drop(second);
    assert_no_leftovers(&cfg);
}

type EndlessSender =
    std::thread::JoinHandle<Result<(u64, psqd_transport::SinkStats), TransportError>>;

/// Actor 0 sending numbered batches of `size` every millisecond until told to stop, then
/// closing: the stop channel, the running count of what it sent, and its thread (which returns
/// the count and the sink's stats).
fn endless_sender(
    cfg: &TransportConfig,
    size: usize,
) -> (
    std::sync::mpsc::Sender<()>,
    std::sync::mpsc::Receiver<u64>,
    EndlessSender,
) {
    let (stop_tx, stop_rx) = std::sync::mpsc::channel::<()>();
    let (sent_tx, sent_rx) = std::sync::mpsc::channel::<u64>();
    let cfg = cfg.clone();
    let sender = std::thread::spawn(move || {
        let mut sink = open_sink(&cfg, 0)?;
        let (mut batch, mut index) = (Vec::new(), 0u64);
        while stop_rx.try_recv().is_err() {
            testing::fill_batch(dims(), 0, 0, index, size, &mut batch);
            sink.send(&batch)?;
            index += size as u64;
            let _ = sent_tx.send(index);
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok((index, sink.close()?))
    });
    (stop_tx, sent_rx, sender)
}

/// A learner *process* killed with SIGKILL (no chance to detach) and a new one started: the
/// actor neither fails nor stays stuck on the dead learner's full queue, and from the new
/// learner's first record on everything arrives exactly, in order, up to the actor's last.
/// (Batches the dead learner had queued died with it; the sink cannot see which.)
#[test]
fn shm_actor_survives_a_sigkilled_learner_and_feeds_its_successor() {
    use std::io::BufRead;
    let mut cfg = run_config(TransportKind::Shm, "learnerkill");
    cfg.shm.buffer_batches = 4;
    let mut dead = Command::new(HELPER)
        .args(["learner", "--kind", "shm", "--run", &cfg.run_id])
        .args(["--buffer-batches", &cfg.shm.buffer_batches.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(dead.stdout.take().unwrap()).lines();
    let size = 16usize;
    let (stop_tx, sent_rx, sender) = endless_sender(&cfg, size);
    // The first learner receives for a while, then dies without detaching.
    let started = Instant::now();
    for line in lines.by_ref() {
        if line
            .unwrap()
            .contains(&format!("\"received\":{}", 20 * size))
        {
            break;
        }
        assert!(
            started.elapsed() < DEADLINE,
            "the first learner never got 20 batches"
        );
    }
    dead.kill().unwrap();
    dead.wait().unwrap();
    // The actor fills the dead learner's queue and waits on it (backpressure, not an error).
    let mut sent_after_kill = sent_rx.try_iter().last().unwrap_or(0);
    std::thread::sleep(Duration::from_millis(300));
    sent_after_kill = sent_rx.try_iter().last().unwrap_or(sent_after_kill);
    assert!(
        !sender.is_finished(),
        "the actor gave up: {:?}",
        sender.join()
    );
    // A new learner cleans up after the dead one; the actor goes on into it.
    let mut second = learner(&mut cfg);
    let mut received = Vec::new();
    let resumed = Instant::now();
    while received.len() < 30 * size && resumed.elapsed() < DEADLINE {
        second
            .source
            .recv(&mut received, ALL, RECV_TIMEOUT)
            .unwrap();
    }
    assert!(
        received.len() >= 30 * size,
        "the actor did not come back: {} records after the restart (sent {sent_after_kill} before it)",
        received.len()
    );
    stop_tx.send(()).unwrap();
    let rest = collect(second.source.as_mut(), 0, None, || sender.is_finished());
    received.extend(rest);
    let (sent, stats) = sender.join().unwrap().unwrap();
    assert_eq!(stats.transitions, sent);
    // Exact from the first record the new learner saw to the actor's last.
    let first = testing::index_of(&received[0]);
    assert_eq!(first % size as u64, 0, "a torn batch: {:?}", received[0]);
    assert_records_of_actor_0(&received, first..sent);
    drop(second);
    assert_no_leftovers(&cfg);
}

#[test]
fn shm_runs_do_not_cross_talk() {
    let mut a = run_config(TransportKind::Shm, "runa");
    let mut b = run_config(TransportKind::Shm, "runb");
    let mut learner_a = learner(&mut a);
    let mut learner_b = learner(&mut b);
    let sender = spawn_actor(&a, 0, 5, 8);
    let got_a = collect(learner_a.source.as_mut(), 40, None, || sender.is_finished());
    sender.join().unwrap().unwrap();
    let mut got_b = Vec::new();
    learner_b
        .source
        .recv(&mut got_b, ALL, Duration::from_millis(100))
        .unwrap();
    assert_eq!(got_a.len(), 40);
    assert!(got_b.is_empty(), "run b received run a's data");
    drop(learner_a);
    drop(learner_b);
    assert_no_leftovers(&a);
    assert_no_leftovers(&b);
}

/// A coordinator's release of its run's domain outlasts a node that is still on its way out
/// (another process of the run exiting, or another psqd process cleaning the same dead nodes):
/// it looks again until the domain is clean, and then nothing of the run is left.
#[test]
fn shm_release_waits_for_a_node_on_its_way_out() {
    use psqd_transport::shm::{RELEASE_PATIENCE, RunDomain};
    let cfg = run_config(TransportKind::Shm, "release");
    let coordinator = RunDomain::hold(&cfg.run_id).unwrap();
    let leaving = RunDomain::hold(&cfg.run_id).unwrap();
    let linger = RELEASE_PATIENCE / 8;
    let other = std::thread::spawn(move || {
        std::thread::sleep(linger);
        drop(leaving);
    });
    coordinator
        .release()
        .expect("the domain is clean once the other node has gone");
    other.join().unwrap();
    assert_no_leftovers(&cfg);
}

/// A node directory whose monitor is gone (a process killed between writing its details and
/// its monitor, or while its dead node was being cleaned) is not in iceoryx2's node list, which
/// finds nodes by their monitors; releasing the run's domain removes it too. A run whose actor
/// was killed left one such `node.details`.
#[test]
fn shm_release_removes_a_node_directory_without_a_monitor() {
    use psqd_transport::shm::{RunDomain, run_prefix};
    let cfg = run_config(TransportKind::Shm, "orphan");
    let node_dir = std::path::PathBuf::from(
        iceoryx2::config::Config::default()
            .global
            .node_dir()
            .to_string(),
    );
    let orphan = node_dir.join(format!("9{}", std::process::id()));
    std::fs::create_dir_all(&orphan).unwrap();
    let details = orphan.join(format!("{}node.details", run_prefix(&cfg.run_id)));
    std::fs::write(&details, b"left by a killed process").unwrap();
    RunDomain::hold(&cfg.run_id).unwrap().release().unwrap();
    assert!(!details.exists(), "{} is left", details.display());
    assert!(!orphan.exists(), "{} is left", orphan.display());
    assert_no_leftovers(&cfg);
}

mod grpc_raw {
    use super::*;
    use psqd_proto::v1;
    use psqd_proto::v1::learner_client::LearnerClient;

    fn runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    fn packed(records: &[Transition]) -> Vec<u8> {
        let mut bytes = Vec::new();
        psqd_core::wire::encode_packed(dims(), records, &mut bytes);
        bytes
    }

    fn batch(run_id: &str, records: &[Transition]) -> v1::TransitionBatch {
        v1::TransitionBatch {
            run_id: run_id.to_string(),
            actor_id: 0,
            batch_seq: 0,
            layout: Some(v1::TransitionLayout {
                layout_version: 1,
                obs_dim: 2,
                action_dim: 2,
                n_subtasks: 3,
                record_bytes: dims().packed_record_bytes() as u32,
            }),
            count: records.len() as u32,
            records: packed(records).into(),
            ..Default::default()
        }
    }

    /// Pushes one batch on a fresh stream and returns the outcome.
    fn push(
        rt: &tokio::runtime::Runtime,
        addr: &str,
        message: v1::TransitionBatch,
        token: Option<&str>,
        client_limit: usize,
    ) -> Result<v1::PushTransitionsResponse, tonic::Status> {
        rt.block_on(async {
            let mut client = LearnerClient::connect(addr.to_string())
                .await
                .unwrap()
                .max_encoding_message_size(client_limit);
            let mut request = tonic::Request::new(tokio_stream::iter(vec![message]));
            if let Some(token) = token {
                request
                    .metadata_mut()
                    .insert("psqd-token", token.parse().unwrap());
            }
            client
                .push_transitions(request)
                .await
                .map(|r| r.into_inner())
        })
    }

    /// The resident set of process `pid`, in bytes.
    fn rss_bytes(pid: u32) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
        let kb: u64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap();
        kb * 1024
    }

    /// 128 streams, each sending batches of 1024 transitions as fast as HTTP/2 lets it and
    /// ignoring its credit, into a learner process that takes nothing for 8 s: the learner's
    /// memory grows by no more than its ingest budget (128 MiB; without the budget each stream
    /// would have its 16 batches and its 4 MiB HTTP/2 window). Then it takes their batches.
    #[test]
    fn many_greedy_streams_stay_within_the_learners_ingest_budget() {
        use std::io::BufRead;
        const STREAMS: u32 = 128;
        const CHANNELS: usize = 32;
        const BUDGET: u64 = 128 << 20;
        let cfg = run_config(TransportKind::Grpc, "budget");
        let mut learner = Command::new(HELPER)
            .args(["learner", "--kind", "grpc", "--run", &cfg.run_id])
            .args(["--listen", "127.0.0.1:0", "--max-actors", "128"])
            .args(["--ingest-bytes", &BUDGET.to_string(), "--hold-ms", "8000"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = std::io::BufReader::new(learner.stdout.take().unwrap()).lines();
        let mut line =
            || serde_json::from_str::<serde_json::Value>(&lines.next().unwrap().unwrap()).unwrap();
        let addr = format!("http://{}", line()["listening"].as_str().unwrap());
        let baseline = rss_bytes(learner.id());
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let run_id = cfg.run_id.clone();
        let streams = rt.block_on(async move {
            let mut channels = Vec::new();
            for _ in 0..CHANNELS {
                let channel = tonic::transport::Endpoint::from_shared(addr.clone())
                    .unwrap()
                    .connect()
                    .await
                    .unwrap();
                channels.push(channel);
            }
            let mut streams = Vec::new();
            for actor in 0..STREAMS {
                let mut client = LearnerClient::new(channels[actor as usize % CHANNELS].clone());
                let run_id = run_id.clone();
                let batches = tokio_stream::iter((0u64..).map(move |seq| {
                    let records: Vec<Transition> = (0..1024)
                        .map(|i| testing::numbered(dims(), actor, 0, seq * 1024 + i))
                        .collect();
                    v1::TransitionBatch {
                        actor_id: actor,
                        batch_seq: seq,
                        ..batch(&run_id, &records)
                    }
                }));
                // The credit is read and ignored: a dropped answer would cancel the stream.
                streams.push(tokio::spawn(async move {
                    let mut credits = client.stream_transitions(batches).await?.into_inner();
                    while credits.message().await?.is_some() {}
                    Ok::<_, tonic::Status>(())
                }));
            }
            streams
        });
        let held = line();
        let grown = held["hwm_kb"].as_u64().unwrap() * 1024 - baseline;
        // The streams did fill it, so the bound was put to the test.
        assert!(
            grown >= BUDGET / 8,
            "the learner grew by {} KiB only: the streams did not fill it",
            grown >> 10
        );
        assert!(
            grown <= BUDGET,
            "the learner grew by {} MiB with {STREAMS} streams, over its {} MiB budget",
            grown >> 20,
            BUDGET >> 20
        );
        // Then it takes what they send, many times what the budget holds at once: no stream
        // waiting for a slot blocks the others.
        let wanted = 4 * u64::from(STREAMS) * 1024;
        let started = Instant::now();
        let mut received = 0;
        while received < wanted && started.elapsed() < DEADLINE {
            received = line()["received"].as_u64().unwrap();
        }
        assert!(
            received >= wanted,
            "the learner took only {received} transitions"
        );
        let _ = learner.kill();
        let _ = learner.wait();
        for s in streams {
            s.abort();
        }
        eprintln!(
            "{STREAMS} greedy streams: the learner grew by {} KiB",
            grown >> 10
        );
    }

    #[test]
    fn grpc_learner_rejects_malformed_batches_with_invalid_argument() {
        let mut cfg = run_config(TransportKind::Grpc, "raw");
        cfg.grpc.token = Some(psqd_core::secret::Secret::new("s3cret"));
        let mut ports = learner(&mut cfg);
        let addr = cfg.grpc.learner_addr.clone();
        let rt = runtime();
        let good = testing::numbered(dims(), 0, 0, 0);
        let token = Some("s3cret");
        let big = usize::MAX;

        let status = push(&rt, &addr, batch("other-run", &[good]), token, big).unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().contains("\"other-run\""), "{status:?}");

        let mut wrong_dims = batch(&cfg.run_id, &[good]);
        wrong_dims.layout.as_mut().unwrap().obs_dim = 3;
        let status = push(&rt, &addr, wrong_dims, token, big).unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().contains("obs_dim is 3"), "{status:?}");

        let mut truncated = batch(&cfg.run_id, &[good, good]);
        truncated.records.truncate(truncated.records.len() - 3);
        let status = push(&rt, &addr, truncated, token, big).unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().contains("2 records need"), "{status:?}");

        let mut nan = good;
        nan.obs[0] = f32::NAN;
        let mut with_nan = batch(&cfg.run_id, &[good]);
        with_nan.records = packed(&[nan]).into();
        let status = push(&rt, &addr, with_nan, token, big).unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().contains("non-finite obs[0]"), "{status:?}");

        let stranger = testing::numbered(dims(), 5, 0, 1);
        let status = push(
            &rt,
            &addr,
            batch(&cfg.run_id, &[good, stranger]),
            token,
            big,
        )
        .unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(
            status
                .message()
                .contains("record of actor 5 in a batch of actor 0"),
            "{status:?}"
        );

        let mut no_layout = batch(&cfg.run_id, &[good]);
        no_layout.layout = None;
        let status = push(&rt, &addr, no_layout, token, big).unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);

        // Bigger than the server's explicit limit: refused before it is decoded.
        let oversized = vec![good; cfg.limits.max_batch * 3];
        let status = push(&rt, &addr, batch(&cfg.run_id, &oversized), token, big).unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
        assert!(status.message().contains("too large"), "{status:?}");

        // Within the message limit but more records than a batch may hold.
        let too_many = vec![good; cfg.limits.max_batch + 1];
        let status = push(&rt, &addr, batch(&cfg.run_id, &too_many), token, big).unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);

        let status = push(&rt, &addr, batch(&cfg.run_id, &[good]), Some("wrong"), big).unwrap_err();
        assert_eq!(status.code(), tonic::Code::Unauthenticated);

        // The client's own limit stops an oversized message before it leaves.
        let status = push(&rt, &addr, batch(&cfg.run_id, &[good; 8]), token, 64).unwrap_err();
        assert_ne!(status.code(), tonic::Code::Ok, "{status:?}");

        // Nothing of the above was ingested; a good batch still is.
        let ok = push(&rt, &addr, batch(&cfg.run_id, &[good]), token, big).unwrap();
        assert_eq!(ok.transitions, 1);
        let mut out = Vec::new();
        ports
            .source
            .recv(&mut out, ALL, Duration::from_secs(5))
            .unwrap();
        ports
            .source
            .recv(&mut out, ALL, Duration::from_millis(50))
            .unwrap();
        assert_eq!(out, vec![good]);
        assert_eq!(ports.source.stats().rejected_batches, 9);
    }

    /// One reflection call (v1 or v1alpha share the wire shape for `list_services`).
    fn list_services(rt: &tokio::runtime::Runtime, addr: &str, version: &str) -> Vec<String> {
        use tonic_reflection::pb::v1 as r;
        rt.block_on(async {
            let channel = tonic::transport::Endpoint::from_shared(addr.to_string())
                .unwrap()
                .connect()
                .await
                .unwrap();
            let mut grpc = tonic::client::Grpc::new(channel);
            grpc.ready().await.unwrap();
            let path = format!("/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo");
            let request = r::ServerReflectionRequest {
                host: String::new(),
                message_request: Some(r::server_reflection_request::MessageRequest::ListServices(
                    String::new(),
                )),
            };
            let codec = tonic_prost::ProstCodec::<
                r::ServerReflectionRequest,
                r::ServerReflectionResponse,
            >::default();
            let mut stream = grpc
                .streaming(
                    tonic::Request::new(tokio_stream::iter(vec![request])),
                    path.parse().unwrap(),
                    codec,
                )
                .await
                .unwrap()
                .into_inner();
            let response = stream.message().await.unwrap().unwrap();
            match response.message_response {
                Some(r::server_reflection_response::MessageResponse::ListServicesResponse(l)) => {
                    l.service.into_iter().map(|s| s.name).collect()
                }
                other => panic!("unexpected reflection answer {other:?}"),
            }
        })
    }

    #[test]
    fn grpc_learner_serves_health_and_reflection() {
        use tonic_health::pb::health_check_response::ServingStatus;
        use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
        let mut cfg = run_config(TransportKind::Grpc, "health");
        let _ports = learner(&mut cfg);
        let addr = cfg.grpc.learner_addr.clone();
        let rt = runtime();
        for service in ["", psqd_proto::LEARNER_SERVICE] {
            let status = rt.block_on(async {
                let channel = tonic::transport::Endpoint::from_shared(addr.clone())
                    .unwrap()
                    .connect()
                    .await
                    .unwrap();
                let mut client = HealthClient::new(channel);
                client
                    .check(HealthCheckRequest {
                        service: service.to_string(),
                    })
                    .await
                    .unwrap()
                    .into_inner()
                    .status
            });
            assert_eq!(
                status,
                ServingStatus::Serving as i32,
                "health of {service:?}"
            );
        }
        for version in ["v1", "v1alpha"] {
            let services = list_services(&rt, &addr, version);
            for expected in [
                "psqd.v1.Learner",
                "psqd.v1.Coordinator",
                "grpc.health.v1.Health",
            ] {
                assert!(
                    services.iter().any(|s| s == expected),
                    "reflection {version} lacks {expected}: {services:?}"
                );
            }
        }
    }
}

/// A port free right now on loopback (for a learner that must come back on the same address).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A learner that goes away (its server and every connection dropped, as a killed process's
/// are) and comes back on the same address: the gRPC sink reconnects, sends again what the lost
/// stream had not confirmed, and goes on. Between them the two learners received every
/// transition the actor sent, in order; only what was unconfirmed may have reached both.
#[test]
fn grpc_sink_reconnects_to_a_restarted_learner_and_loses_nothing() {
    let mut cfg = run_config(TransportKind::Grpc, "reconnect");
    cfg.grpc.listen = std::net::SocketAddr::from(([127, 0, 0, 1], free_port()));
    cfg.grpc.reconnect_timeout = Duration::from_secs(30);
    let mut first = learner(&mut cfg);
    let size = 8usize;
    let (stop_tx, _sent, sender) = endless_sender(&cfg, size);
    let mut before = Vec::new();
    let started = Instant::now();
    while before.len() < 40 * size && started.elapsed() < DEADLINE {
        first.source.recv(&mut before, ALL, RECV_TIMEOUT).unwrap();
    }
    assert!(
        before.len() >= 40 * size,
        "the first learner got too little"
    );
    drop(first);
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        !sender.is_finished(),
        "the actor gave up when the learner went away: {:?}",
        sender.join()
    );
    let mut second = learner(&mut cfg);
    let mut after = Vec::new();
    let resumed = Instant::now();
    while after.len() < 30 * size && resumed.elapsed() < DEADLINE {
        second.source.recv(&mut after, ALL, RECV_TIMEOUT).unwrap();
    }
    assert!(after.len() >= 30 * size, "the actor did not come back");
    stop_tx.send(()).unwrap();
    let rest = collect(second.source.as_mut(), 0, None, || sender.is_finished());
    after.extend(rest);
    let (sent, stats) = sender.join().unwrap().unwrap();
    assert_eq!(stats.reconnects, 1, "{stats:?}");
    // The first learner's records: exactly 0.. in order.
    let seen = before.len() as u64;
    assert_records_of_actor_0(&before, 0..seen);
    // The second's: exactly from where it picked up to the last sent, in order, starting at or
    // before the first record the first learner never got (so nothing was lost between).
    let picked_up = testing::index_of(&after[0]);
    assert!(
        picked_up <= seen,
        "records {seen}..{picked_up} reached neither learner ({stats:?})"
    );
    assert_records_of_actor_0(&after, picked_up..sent);
    assert!(
        stats.resent_batches >= (seen - picked_up) / size as u64,
        "{stats:?}"
    );
}

/// A TCP forwarder on loopback to `target` whose live connections [`Cut::cut`] shuts, as a
/// link that goes down does, while it keeps accepting new ones.
struct Cut {
    addr: std::net::SocketAddr,
    live: std::sync::Arc<std::sync::Mutex<Vec<std::net::TcpStream>>>,
}

impl Cut {
    fn to(target: std::net::SocketAddr) -> Self {
        use std::net::{TcpListener, TcpStream};
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let live = std::sync::Arc::new(std::sync::Mutex::new(Vec::<TcpStream>::new()));
        let conns = std::sync::Arc::clone(&live);
        std::thread::spawn(move || {
            for client in listener.incoming() {
                let Ok(client) = client else { return };
                let Ok(server) = TcpStream::connect(target) else {
                    continue;
                };
                let mut l = conns.lock().unwrap();
                l.push(client.try_clone().unwrap());
                l.push(server.try_clone().unwrap());
                drop(l);
                for (mut from, mut to) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server, client),
                ] {
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut from, &mut to);
                        let _ = to.shutdown(std::net::Shutdown::Both);
                    });
                }
            }
        });
        Self { addr, live }
    }

    fn cut(&self) {
        for c in self.live.lock().unwrap().drain(..) {
            let _ = c.shutdown(std::net::Shutdown::Both);
        }
    }
}

/// A link that goes down while the learner holds batches it has taken in but not yet passed
/// on (so their confirmation never reached the actor): the sink reconnects through the same
/// learner and sends them again, and the learner confirms the copies without taking them in
/// twice. Every transition arrives exactly once, in order.
#[test]
fn a_batch_sent_again_after_a_cut_link_is_taken_in_once() {
    let mut cfg = run_config(TransportKind::Grpc, "dedupe");
    cfg.grpc.reconnect_timeout = Duration::from_secs(30);
    let mut ports = learner(&mut cfg);
    let proxy = Cut::to(ports.grpc_addr.unwrap());
    cfg.grpc.learner_addr = format!("http://{}", proxy.addr);
    let size = 4usize;
    let (stop_tx, sent_rx, sender) = endless_sender(&cfg, size);
    // Well within the credit window (16 batches), so nothing waits for the learner to take.
    let mut sent = 0;
    while sent < 10 * size as u64 {
        sent = sent_rx.recv_timeout(DEADLINE).expect("the sink sends");
    }
    // The server has read them into the learner's queue; nothing is taken yet, so nothing is
    // confirmed: cut the link under them.
    std::thread::sleep(Duration::from_millis(300));
    proxy.cut();
    // The sink finds the stream lost, reconnects and sends its unconfirmed batches again.
    let resumed = Instant::now();
    while sent < 30 * size as u64 && resumed.elapsed() < DEADLINE {
        if let Ok(n) = sent_rx.recv_timeout(Duration::from_millis(100)) {
            sent = n;
        }
    }
    stop_tx.send(()).unwrap();
    let got = collect(ports.source.as_mut(), 0, None, || sender.is_finished());
    let (last, stats) = sender.join().unwrap().unwrap();
    assert_eq!(stats.reconnects, 1, "{stats:?}");
    assert!(
        stats.resent_batches >= 10,
        "the cut left batches unconfirmed: {stats:?}"
    );
    assert_records_of_actor_0(&got, 0..last);
    let source = ports.source.stats();
    assert!(
        source.duplicate_batches >= 10,
        "the copies were confirmed, not taken: {source:?}"
    );
}

/// Over TLS: a learner with the run's certificate takes transitions from a sink that trusts the
/// run's CA; a sink without TLS, or trusting another CA, is not served.
#[test]
fn grpc_over_tls_serves_only_clients_that_trust_the_runs_ca() {
    use psqd_transport::tls::{ClientTls, ServerTls};
    let dir = std::env::temp_dir().join(format!("psqd-tls-conformance-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let make = |sub: &str| {
        let certs = psqd_transport::certs::make(&[]).unwrap();
        psqd_transport::certs::write(&dir.join(sub), &certs).unwrap();
        dir.join(sub)
    };
    let (run, other) = (make("run"), make("other"));
    let mut cfg = run_config(TransportKind::Grpc, "tls");
    cfg.grpc.connect_timeout = Duration::from_secs(2);
    cfg.grpc.server_tls =
        Some(ServerTls::read(&run.join("server.pem"), &run.join("server.key")).unwrap());
    let mut ports = open_learner(&cfg).unwrap();
    let addr = ports.grpc_addr.unwrap();
    cfg.grpc.learner_addr = addr.to_string();
    cfg.grpc.client_tls = Some(ClientTls::read(&run.join("ca.pem")).unwrap());
    let actor = spawn_actor(&cfg, 0, 5, 4);
    let received = collect(ports.source.as_mut(), 20, None, all_finished(&[]));
    let stats = actor.join().unwrap().unwrap();
    assert_eq!((stats.transitions, received.len()), (20, 20));
    assert_records_of_actor_0(&received, 0..20);

    let mut plain = cfg.clone();
    plain.grpc.client_tls = None;
    let mut strange = cfg.clone();
    strange.grpc.client_tls = Some(ClientTls::read(&other.join("ca.pem")).unwrap());
    for (what, c) in [("without TLS", plain), ("trusting another CA", strange)] {
        assert!(open_sink(&c, 1).is_err(), "a sink {what} was served");
    }
    // Nothing of theirs arrived.
    let mut none = Vec::new();
    ports
        .source
        .recv(&mut none, ALL, Duration::from_millis(100))
        .unwrap();
    assert!(none.is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Over TLS the learner's certificate must name the host the sink dialled: a learner at
/// 127.0.0.2 whose certificate names only localhost, 127.0.0.1 and ::1 is refused by a sink
/// that trusts its CA, and one whose certificate also names 127.0.0.2 is served.
#[test]
fn grpc_over_tls_refuses_a_certificate_for_another_host() {
    use psqd_transport::tls::{ClientTls, ServerTls};
    let dir = std::env::temp_dir().join(format!("psqd-tls-hostname-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let served = |hosts: &[String], sub: &str| {
        let certs = psqd_transport::certs::make(hosts).unwrap();
        let at = dir.join(sub);
        psqd_transport::certs::write(&at, &certs).unwrap();
        let mut cfg = run_config(TransportKind::Grpc, "tls-host");
        cfg.grpc.connect_timeout = Duration::from_secs(2);
        cfg.grpc.listen = "127.0.0.2:0".parse().unwrap();
        cfg.grpc.server_tls =
            Some(ServerTls::read(&at.join("server.pem"), &at.join("server.key")).unwrap());
        let ports = open_learner(&cfg).unwrap();
        cfg.grpc.learner_addr = ports.grpc_addr.unwrap().to_string();
        cfg.grpc.client_tls = Some(ClientTls::read(&at.join("ca.pem")).unwrap());
        (cfg, ports)
    };
    let (cfg, _ports) = served(&[], "loopback-names");
    assert!(cfg.grpc.learner_addr.starts_with("127.0.0.2:"));
    let started = std::time::Instant::now();
    let Err(e) = open_sink(&cfg, 0) else {
        panic!("served under another host's certificate");
    };
    let text = e.to_string();
    assert!(
        text.contains("refuses (NotValidForName") && text.contains("127.0.0.2"),
        "not refused for the certificate's names: {text}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "a refused certificate is not retried until the connect timeout"
    );
    let (cfg, mut ports) = served(&["127.0.0.2".to_owned()], "named");
    let actor = spawn_actor(&cfg, 0, 5, 4);
    let received = collect(ports.source.as_mut(), 20, None, all_finished(&[]));
    assert_eq!(
        (actor.join().unwrap().unwrap().transitions, received.len()),
        (20, 20)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
