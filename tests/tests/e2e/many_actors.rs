//! A run with 128 actor streams over gRPC beside its own two actors: a load client registers
//! 128 actors with the run's token (each gets its own credential) and streams batches of 1024
//! transitions on each as fast as HTTP/2 lets it, ignoring its credit. The learner's memory
//! stays within its ingest budget, pre-training takes in exactly its budget with its gradient
//! steps, the status API answers every call within a second, and the run completes.

use crate::harness::*;
use crate::pacing::checkpoint_state;
use psqd_core::wire::{Transition, TransitionParts, WireDims};
use psqd_proto::v1 as pb;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const STREAMS: u32 = 128;
/// Connections the load client spreads its streams over (the learner takes 4 streams on one).
const CHANNELS: usize = 32;
const BATCH: usize = 1024;
const BUDGET: u64 = 128 << 20;
const PRETRAIN: u64 = 200_000;

/// The resident set and its peak (VmRSS, VmHWM) of process `pid`, in bytes.
fn memory(pid: u32) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb = |key: &str| -> u64 {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap()
    };
    (kb("VmRSS:") * 1024, kb("VmHWM:") * 1024)
}

/// One batch of actor `actor`'s, number `seq`, of valid point-nav transitions.
fn batch(
    run_id: &str,
    reg: &pb::RegisterActorResponse,
    actor: u32,
    seq: u64,
) -> pb::TransitionBatch {
    let dims = WireDims::new(2, 2, 3).unwrap();
    let records: Vec<Transition> = (0..BATCH)
        .map(|i| {
            Transition::new(
                dims,
                TransitionParts {
                    obs: &[0.5, -0.5],
                    next_obs: &[0.6, -0.4],
                    action: &[0.1, -0.1],
                    rewards: &[-1.0, -1.0, -1.0],
                    terminals: &[false; 3],
                    truncated: false,
                    actor_id: actor,
                    episode_id: seq,
                    step: i as u32,
                    weights_version: 0,
                },
            )
            .unwrap()
        })
        .collect();
    let mut bytes = Vec::new();
    psqd_core::wire::encode_packed(dims, &records, &mut bytes);
    pb::TransitionBatch {
        run_id: run_id.into(),
        actor_id: actor,
        batch_seq: seq,
        layout: reg.layout,
        count: BATCH as u32,
        records: bytes.into(),
        ..Default::default()
    }
}

#[test]
fn many_actor_streams_keep_the_budget_pacing_and_a_responsive_status_api() {
    let tmp = TempDir::new("many-actors");
    let dir = tmp.0.join("run");
    let sets = fault(&[
        &format!("budgets.pretrain_env_steps={PRETRAIN}"),
        &format!("limits.max_actors={}", STREAMS + 2),
        &format!("limits.ingest_bytes={BUDGET}"),
        "learner.updates_per_env_step=1",
        // A small ring, so that what grows is the ingest and not the replay.
        "learner.replay_capacity=20000",
    ]);
    let mut c = Coordinator::up(&dir, &["--transport", "grpc"], &sets);
    let seen = prove_scans_see(&dir);
    let learner = pid_of(&c.wait_for(
        |l| l.contains("started") && l.contains("role=learner"),
        Duration::from_secs(30),
    ));
    let regs: Vec<(pb::RegisterActorResponse, String)> = (0..STREAMS)
        .map(|_| register_as(&c.addr, &dir, &seen.run_id, None))
        .collect();
    let (before, _) = memory(learner);

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let learner_addr = format!("http://{}", regs[0].0.learner_addr);
    let run_id = seen.run_id.clone();
    let streams = rt.block_on(async {
        let mut channels = Vec::new();
        for _ in 0..CHANNELS {
            channels.push(
                tonic::transport::Endpoint::from_shared(learner_addr.clone())
                    .unwrap()
                    .connect()
                    .await
                    .unwrap(),
            );
        }
        let mut streams = Vec::new();
        for (i, (reg, token)) in regs.iter().enumerate() {
            let mut client = pb::learner_client::LearnerClient::new(channels[i % CHANNELS].clone());
            let (reg, run_id) = (reg.clone(), run_id.clone());
            let actor = reg.actor_id;
            let batches =
                tokio_stream::iter((0u64..).map(move |seq| batch(&run_id, &reg, actor, seq)));
            let mut request = tonic::Request::new(batches);
            let md = request.metadata_mut();
            md.insert(
                psqd_transport::grpc::TOKEN_METADATA,
                token.trim().parse().unwrap(),
            );
            md.insert(
                psqd_transport::grpc::CREDENTIAL_METADATA,
                regs[i].0.actor_credential.parse().unwrap(),
            );
            // The credit the learner grants is read and ignored: the stream stays open (a
            // dropped answer would cancel it) and sends as fast as HTTP/2 lets it.
            streams.push(tokio::spawn(async move {
                let mut credits = client.stream_transitions(request).await?.into_inner();
                while credits.message().await?.is_some() {}
                Ok::<_, tonic::Status>(())
            }));
        }
        streams
    });

    // The status API, asked every 100 ms with a 1 s deadline while the load runs.
    let stop = Arc::new(AtomicBool::new(false));
    let poller = {
        let (addr, stop) = (c.addr.clone(), stop.clone());
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async {
                let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
                    .unwrap()
                    .timeout(Duration::from_secs(1))
                    .connect()
                    .await
                    .unwrap();
                let mut client = pb::coordinator_client::CoordinatorClient::new(channel);
                let (mut calls, mut slowest) = (0u32, Duration::ZERO);
                while !stop.load(Ordering::Relaxed) {
                    let asked = Instant::now();
                    client
                        .get_status(pb::GetStatusRequest {})
                        .await
                        .expect("GetStatus answered within 1 s");
                    slowest = slowest.max(asked.elapsed());
                    calls += 1;
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                (calls, slowest)
            })
        })
    };
    c.wait_for(|l| l.contains("zero_shot_eval"), Duration::from_secs(300));
    let (_, peak) = memory(learner);
    stop.store(true, Ordering::Relaxed);
    let (calls, slowest) = poller.join().expect("the status API answered every call");
    let open = streams.iter().filter(|s| !s.is_finished()).count();
    for s in &streams {
        s.abort();
    }
    let ended: Vec<String> = rt.block_on(async {
        let mut out = Vec::new();
        for s in streams {
            if let Ok(outcome) = s.await {
                out.push(format!("{outcome:?}"));
            }
        }
        out
    });
    drop(rt);
    let grown = peak.saturating_sub(before);
    eprintln!(
        "{STREAMS} streams: the learner grew by {} KiB (budget {} KiB); {calls} GetStatus calls, \
         the slowest {slowest:?}; {open} streams still open at the end of pre-training",
        grown >> 10,
        BUDGET >> 10
    );
    // The replay's 20,000 transitions are under 1 MiB of it.
    assert!(
        grown <= BUDGET + (8 << 20),
        "the learner grew by {} MiB with {STREAMS} streams, over its {} MiB budget",
        grown >> 20,
        BUDGET >> 20
    );
    assert!(calls >= 10, "only {calls} status calls during the load");
    assert!(
        open > STREAMS as usize / 2,
        "the load streams had ended: {open} open; {:?}",
        &ended[..ended.len().min(3)]
    );

    let (ok, log) = c.finish(Duration::from_secs(600));
    assert!(ok, "{}", log.join("\n"));
    let st = checkpoint_state(&dir, "pretrain");
    let taken = st["phase_env_steps"].as_u64().unwrap();
    assert!(
        (PRETRAIN..=PRETRAIN + BATCH as u64).contains(&taken),
        "pre-training took in {taken} on a budget of {PRETRAIN}"
    );
    for u in st["updates"].as_array().unwrap() {
        let u = u.as_u64().unwrap();
        assert!(
            u as f64 >= 0.95 * taken as f64,
            "{u} gradient steps for {taken} transitions"
        );
    }
    assert_clean(&seen);
}
