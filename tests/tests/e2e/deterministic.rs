//! `deterministic = true`: a run is a function of its config and its seed. Reruns with the
//! same config, seed and actor count write byte-identical evaluations, phase checkpoints and
//! exported policies, over shared memory and over gRPC alike (the schedule, not the transport,
//! fixes the order in which transitions are taken in), with a built-in environment and with a
//! served one stepping several instances per actor, over gRPC and the local socket alike. Another seed writes other bytes, so the
//! comparison sees a difference where there is one.

use crate::harness::*;
use crate::served_env::{rail_sets, repo};
use psqd_core::weights::fnv1a64;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// What a finished run's results are, file by file: every evaluated episode, every phase-end
/// checkpoint's files (named by their tag: periodic checkpoints come at the timer's pace, so
/// the sequence numbers may differ), every exported policy.
fn results(run: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for sub in ["eval", "policy"] {
        for e in std::fs::read_dir(run.join(sub)).expect(sub).flatten() {
            let name = format!("{sub}/{}", e.file_name().to_string_lossy());
            out.insert(name, std::fs::read(e.path()).unwrap());
        }
    }
    for e in std::fs::read_dir(checkpoints(run)).unwrap().flatten() {
        let dir = e.file_name().to_string_lossy().into_owned();
        let Some((_, tag)) = dir.split_once('-') else {
            continue;
        };
        if !e.path().is_dir() || tag == "periodic" || dir.starts_with('.') {
            continue;
        }
        for f in std::fs::read_dir(e.path()).unwrap().flatten() {
            let name = format!("checkpoints/{tag}/{}", f.file_name().to_string_lossy());
            out.insert(name, std::fs::read(f.path()).unwrap());
        }
    }
    out
}

/// One digest of all of them, for the log.
fn digest(files: &BTreeMap<String, Vec<u8>>) -> String {
    let mut all = Vec::new();
    for (name, bytes) in files {
        all.extend_from_slice(name.as_bytes());
        all.extend_from_slice(bytes);
    }
    format!("{:016x}", fnv1a64(&all))
}

fn run(root: &Path, name: &str, args: &[&str], sets: &[String]) -> BTreeMap<String, Vec<u8>> {
    let dir = root.join(name);
    let c = Coordinator::up(&dir, args, sets);
    let (ok, log) = c.finish(Duration::from_secs(300));
    assert!(ok, "{name}: {}", log.join("\n"));
    let files = results(&dir);
    for want in [
        "eval/final_eval.jsonl",
        "checkpoints/pretrain/weights.psqw",
        "checkpoints/pretrain/replay.bin",
        "checkpoints/pretrain/learner_state.bin",
        "policy/final_eval.safetensors",
    ] {
        assert!(
            files.contains_key(want),
            "{name} wrote no {want}: {:?}",
            files.keys()
        );
    }
    eprintln!("{name}: {} files, digest {}", files.len(), digest(&files));
    files
}

/// The files that differ between two runs' results (or that only one has).
fn differing(a: &BTreeMap<String, Vec<u8>>, b: &BTreeMap<String, Vec<u8>>) -> Vec<String> {
    let names: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    names
        .into_iter()
        .filter(|n| a.get(*n) != b.get(*n))
        .cloned()
        .collect()
}

#[test]
fn deterministic_runs_repeat_byte_for_byte_over_shm_and_grpc() {
    let tmp = TempDir::new("deterministic");
    // Three actors and batches of 20: the budgets split unevenly, and the last rounds are short.
    let sets = |extra: &[&str]| {
        let mut v = vec!["deterministic=true", "actors=3", "actor.batch_size=20"];
        v.extend_from_slice(extra);
        tiny(&v)
    };
    let shm = run(tmp.0.as_path(), "shm-1", &[], &sets(&[]));
    let again = run(tmp.0.as_path(), "shm-2", &[], &sets(&[]));
    assert_eq!(differing(&shm, &again), Vec::<String>::new(), "shm reruns");
    let grpc_args = ["--transport", "grpc"];
    let grpc = run(tmp.0.as_path(), "grpc-1", &grpc_args, &sets(&[]));
    let grpc_again = run(tmp.0.as_path(), "grpc-2", &grpc_args, &sets(&[]));
    assert_eq!(
        differing(&grpc, &grpc_again),
        Vec::<String>::new(),
        "gRPC reruns"
    );
    assert_eq!(
        differing(&shm, &grpc),
        Vec::<String>::new(),
        "the transport does not enter the result"
    );
    let other = run(tmp.0.as_path(), "seed-1", &[], &sets(&["seed=1"]));
    let changed = differing(&shm, &other);
    assert!(
        changed.contains(&"checkpoints/pretrain/replay.bin".to_owned())
            && changed.contains(&"eval/final_eval.jsonl".to_owned()),
        "another seed must give other data and other episodes: {changed:?}"
    );
}

/// A served environment with three instances per actor: a chunk is whole vector steps, and
/// a phase takes its budget rounded up to them. The rerun reaches its servers over the local
/// socket instead of gRPC, and writes the same bytes: the protocol carries the same messages.
#[test]
fn a_deterministic_served_env_run_repeats_byte_for_byte() {
    let tmp = TempDir::new("deterministic-served");
    let config = repo().join("examples/rail.toml");
    let args = ["--config", config.to_str().unwrap()];
    let sets = rail_sets(&["deterministic=true", "env_server.num_envs=3"]);
    let a = run(tmp.0.as_path(), "rail-1", &args, &sets);
    let mut over_unix = sets.clone();
    over_unix.push("env_server.protocol=\"unix\"".into());
    let b = run(tmp.0.as_path(), "rail-2", &args, &over_unix);
    let resolved = std::fs::read_to_string(tmp.0.join("rail-2/config.toml")).unwrap();
    assert!(resolved.contains("protocol = \"unix\""), "{resolved}");
    assert_eq!(differing(&a, &b), Vec::<String>::new());
    let state: serde_json::Value =
        serde_json::from_slice(&a["checkpoints/pretrain/state.json"]).unwrap();
    // 1,500 transitions are 500 vector steps of 3: exactly the budget.
    assert_eq!(state["phase_env_steps"], 1500, "{state}");
    assert_eq!(
        state["unix_ms"], 0,
        "no wall clock in a deterministic checkpoint"
    );
    // 400 are 133⅓: the phase takes 134 vector steps, 402 transitions.
    let state: serde_json::Value =
        serde_json::from_slice(&a["checkpoints/adapt[2]/state.json"]).unwrap();
    assert_eq!(state["phase_env_steps"], 402, "{state}");
}
