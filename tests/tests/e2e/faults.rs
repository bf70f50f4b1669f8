//! Fault injection with real processes: what a crash, a hang, a second owner, a taken port or a
//! hostile peer does to a run. Each test asserts that the run completes (or stops with a clear
//! message), that no data is lost or silently replaced, and — with scans that first saw the
//! live run — that nothing is left in shared memory, iceoryx2's directory or the process table.

use crate::harness::*;
use psqd_learner::checkpoint;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::time::Duration;

const RUN: Duration = Duration::from_secs(300);

/// The run completed every phase, with its phase-end checkpoints intact.
fn assert_completed(dir: &Path) {
    let s = summary(dir);
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(eval_phases(&s), ["zero_shot_eval", "eval[2]", "final_eval"]);
    for tag in ["pretrain", "adapt[2]", "adapt[3]"] {
        let ck = checkpoint_of(dir, tag).unwrap_or_else(|| panic!("no {tag} checkpoint"));
        checkpoint::verify(&ck).unwrap();
    }
}

/// Waits for `c` to finish; the run must have completed, intact, leaving nothing behind.
/// Returns its log.
fn completes(c: Coordinator, dir: &Path, seen: &SeenLive) -> String {
    let (ok, log) = c.finish(RUN);
    let log = log.join("\n");
    assert!(ok, "{log}");
    assert_completed(dir);
    assert_clean(seen);
    log
}

/// A fault run in a fresh directory `<tag>/run`: the coordinator, once the scans see it live.
fn live_run(tag: &str, args: &[&str], sets: &[&str]) -> (TempDir, PathBuf, Coordinator, SeenLive) {
    let tmp = TempDir::new(tag);
    let dir = tmp.0.join("run");
    let c = Coordinator::up(&dir, args, &fault(sets));
    let seen = prove_scans_see(&dir);
    (tmp, dir, c, seen)
}

/// The pid of the child the supervisor started for `role` (`role=learner`, `actor 1`).
fn child_pid(c: &mut Coordinator, role: &str) -> u32 {
    pid_of(&c.wait_for(
        |l| l.contains("started") && l.contains(role),
        Duration::from_secs(30),
    ))
}

/// A pre-training budget that a run stopped after its first periodic checkpoint is still
/// inside, however fast the machine: the fault config's learner takes in over 20,000
/// transitions a second. Runs stopped there resume with a small budget (`resume_completes`),
/// so its size costs nothing.
const MID_PRETRAIN: &str = "budgets.pretrain_env_steps=400000";

/// Resumes the stopped run in `dir` with a small pre-training budget; it must complete.
/// Returns its log.
fn resume_completes(dir: &Path) -> String {
    let c = resume(dir, &["budgets.pretrain_env_steps=3000".into()]);
    let seen = prove_scans_see(dir);
    completes(c, dir, &seen)
}

/// Waits until the actors have stepped the environment.
fn wait_for_steps(c: &mut Coordinator) {
    c.wait_for(
        |l| l.contains("env") && !l.contains("env        0"),
        Duration::from_secs(60),
    );
}

/// The checkpoint `LATEST` names, verified.
fn latest_verified(dir: &Path) -> (PathBuf, checkpoint::CheckpointState) {
    let latest = checkpoint::latest(&checkpoints(dir)).expect("LATEST names a checkpoint");
    let state = checkpoint::verify(&latest).expect("LATEST is sound");
    (latest, state)
}

fn name_of(p: &Path) -> String {
    p.file_name()
        .expect("a name")
        .to_string_lossy()
        .into_owned()
}

/// The learner's log says it resumed from `ck` (not from fresh nets).
fn assert_resumed_from(dir: &Path, ck: &str) {
    let log = std::fs::read_to_string(dir.join("logs/learner.log")).expect("learner log");
    assert!(
        log.lines()
            .any(|l| l.contains("learner resumed") && l.contains(ck)),
        "the learner did not resume from {ck}:\n{log}"
    );
}

/// Starts a run and stops it with Ctrl-C mid pre-training, once it has written at least one
/// periodic checkpoint (so a mid-phase fallback exists), leaving a resumable run directory.
fn stopped_run(tag: &str) -> (TempDir, PathBuf) {
    let (tmp, dir, mut c, seen) = live_run(tag, &[], &[MID_PRETRAIN]);
    wait_until("a periodic checkpoint", Duration::from_secs(90), || {
        checkpoint_of(&dir, "periodic").is_some()
    });
    c.wait_for(|l| l.contains("env"), Duration::from_secs(30));
    signal(c.child.id(), libc::SIGINT);
    let (ok, log) = c.finish(Duration::from_secs(60));
    assert!(ok, "{}", log.join("\n"));
    assert_clean(&seen);
    (tmp, dir)
}

#[test]
fn killed_coordinator_resumes_and_its_shared_memory_is_removed_by_the_next_start() {
    let (tmp, killed, mut c, seen_killed) = live_run("kill-coordinator", &[], &[MID_PRETRAIN]);
    let id = seen_killed.run_id.clone();
    wait_until("a periodic checkpoint", Duration::from_secs(90), || {
        checkpoint_of(&killed, "periodic").is_some()
    });
    c.wait_for(|l| l.contains("env"), Duration::from_secs(30));
    // A node of this test process in the run's domain keeps it alive to the starts of the
    // coordinators this suite runs side by side, so what the kill leaves stays until the test
    // lets go. The files the run's own processes made are listed before the node joins.
    let files_of_the_run = shm_files_of(&id);
    let held = psqd_transport::shm::RunDomain::hold(&id).expect("a node in the run's domain");
    signal(c.child.id(), libc::SIGKILL);
    let (ok, _) = c.finish(Duration::from_secs(10));
    assert!(!ok);
    // Its children follow it (parent-death signal).
    wait_until("the children to die", Duration::from_secs(10), || {
        processes_of(&id).is_empty()
    });
    // Its shared memory cannot clean itself.
    assert!(
        files_of_the_run.iter().any(|f| f.exists()),
        "a SIGKILLed run leaves files (of {files_of_the_run:?})"
    );
    drop(held);
    let (latest, state) = latest_verified(&killed);
    assert_eq!(state.phase, "pretrain");

    // Any next start removes a dead run's files ...
    let other = tmp.0.join("other");
    let b = Coordinator::up(&other, &[], &fault(&[]));
    let seen_other = prove_scans_see(&other);
    wait_until(
        "the dead run's files to go",
        Duration::from_secs(10),
        || shm_files_of(&id).is_empty(),
    );
    // ... and never a live one's: the resumed run starts while the other one is running.
    let a = resume(&killed, &["budgets.pretrain_env_steps=3000".into()]);
    let seen_resumed = prove_scans_see(&killed);
    assert!(
        !shm_files_of(&seen_other.run_id).is_empty(),
        "a start removed a live run's files"
    );
    completes(a, &killed, &seen_resumed);
    completes(b, &other, &seen_other);
    // No data lost: the resumed learner continued from the checkpoint LATEST named.
    assert_resumed_from(&killed, &name_of(&latest));
}

/// Every state a crash can leave between the steps of a checkpoint write, made by hand on a
/// stopped run: a temporary directory cut short, a complete checkpoint renamed into place but
/// not yet named by `LATEST`, one never completed (no manifest), a temporary `LATEST`, and a
/// torn `run_state.json` write. The resume removes the debris, sets the incomplete one aside,
/// continues from the newest complete checkpoint, and completes.
#[test]
fn crash_between_checkpoint_steps_then_resume_continues_from_the_newest_complete_one() {
    let (_tmp, dir) = stopped_run("crash-steps");
    let root = checkpoints(&dir);
    let (latest, _) = latest_verified(&dir);
    let seq: u64 = name_of(&latest)[..6].parse().expect("a sequence number");
    // Step 3 done, step 4 (LATEST) not: a complete copy under the next name.
    let renamed = root.join(format!("{:06}-periodic", seq + 1));
    copy_dir(&latest, &renamed);
    // Step 1 cut short: the newest of all, without its manifest.
    let torn = root.join(format!("{:06}-periodic", seq + 2));
    copy_dir(&latest, &torn);
    std::fs::remove_file(torn.join("MANIFEST.json")).unwrap();
    // A temporary directory of a writer that died, and temporaries of two atomic writes.
    let tmp_dir = root.join(format!(".{:06}-periodic.tmp-999999", seq + 3));
    std::fs::create_dir(&tmp_dir).unwrap();
    std::fs::write(tmp_dir.join("weights.psqw"), b"half").unwrap();
    let tmp_latest = root.join("LATEST.999999.tmp");
    std::fs::write(&tmp_latest, name_of(&torn)).unwrap();
    let tmp_state = dir.join("run_state.json.999999.tmp");
    std::fs::write(&tmp_state, b"{\"run_id\": \"r").unwrap();
    let state_before = std::fs::read(dir.join("run_state.json")).unwrap();

    let log = resume_completes(&dir);
    assert!(
        log.contains(&format!("checkpoint {} is corrupt", torn.display()))
            && log.contains("never completed"),
        "{log}"
    );
    assert!(
        log.contains("a checkpoint write that never finished"),
        "{log}"
    );
    for gone in [&tmp_dir, &tmp_latest, &tmp_state] {
        assert!(!gone.exists(), "{} was left", gone.display());
    }
    // Set aside for a look, not deleted.
    assert!(root.join(format!("{}.corrupt", name_of(&torn))).is_dir());
    assert_resumed_from(&dir, &name_of(&renamed));
    assert_ne!(
        std::fs::read(dir.join("run_state.json")).unwrap(),
        state_before
    );
}

/// A corrupt newest checkpoint: the resume says so, sets it aside and falls back to the one
/// before. Before that, two refused starts that change nothing on disk: a resume with the port
/// taken, and a resume of a copy whose every checkpoint is corrupt (no silent fresh nets).
#[test]
fn corrupt_newest_checkpoint_falls_back_to_the_one_before_and_says_so() {
    let (tmp, dir) = stopped_run("corrupt");
    let (newest, _) = latest_verified(&dir);
    assert!(
        name_of(&newest).ends_with("-interrupted"),
        "{}",
        newest.display()
    );
    let before = checkpoint_of(&dir, "periodic").expect("a periodic checkpoint before it");

    // Refused: the port is taken. Nothing changes.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().to_string();
    let untouched = snapshot(&dir);
    let (ok, err) = up_refused(&[
        OsStr::new("--resume"),
        dir.as_os_str(),
        OsStr::new("--listen"),
        OsStr::new(&port),
    ]);
    assert!(!ok && err.contains("cannot listen on"), "{err}");
    assert_eq!(
        snapshot(&dir),
        untouched,
        "a refused start changed the run directory"
    );
    drop(taken);

    // Refused: a copy of the run with every checkpoint corrupt has no trained nets left.
    let copy = tmp.0.join("all-corrupt");
    copy_dir(&dir, &copy);
    for e in checkpoint::list(&checkpoints(&copy)).unwrap() {
        flip_a_byte(&e.dir.join("weights.psqw"));
    }
    let untouched = snapshot(&copy);
    let (ok, err) = up_refused(&[
        OsStr::new("--resume"),
        copy.as_os_str(),
        OsStr::new("--listen"),
        OsStr::new("127.0.0.1:0"),
    ]);
    assert!(!ok && err.contains("fresh nets"), "{err}");
    assert_eq!(
        snapshot(&copy),
        untouched,
        "a refused resume changed the run directory"
    );

    // The real one: the newest is corrupt, the one before is not.
    flip_a_byte(&newest.join("replay.bin"));
    let log = resume_completes(&dir);
    assert!(
        log.contains(&format!("checkpoint {} is corrupt", newest.display()))
            && log.contains("replay.bin: checksum"),
        "{log}"
    );
    assert!(root_has(&dir, &format!("{}.corrupt", name_of(&newest))));
    assert_resumed_from(&dir, &name_of(&before));
}

fn root_has(dir: &Path, name: &str) -> bool {
    checkpoints(dir).join(name).is_dir()
}

fn flip_a_byte(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x5a;
    std::fs::write(path, bytes).unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// Stops the child started for `role` with SIGSTOP once the run has a checkpoint: it sends no
/// heartbeat and makes no progress, so after the heartbeat timeout the coordinator kills it and
/// starts it again (`restarted` in its log), and the run completes. Returns the coordinator's
/// log and the learner's.
fn stopped_child_is_killed_and_restarted(
    tag: &str,
    role: &str,
    restarted: &str,
    sets: &[&str],
) -> (String, String) {
    // The stopped child must hold the run up until the stall is seen, however fast the
    // machine: with the learner stopped nothing is taken in, and the actor's case runs a
    // single actor. Pre-training is long enough that the stop lands in it.
    let sets = [
        &[
            "budgets.pretrain_env_steps=100000",
            "supervision.heartbeat_timeout_ms=3000",
        ][..],
        sets,
    ]
    .concat();
    let (_tmp, dir, mut c, seen) = live_run(tag, &[], &sets);
    let pid = child_pid(&mut c, role);
    wait_until("a checkpoint", Duration::from_secs(90), || {
        checkpoint::latest(&checkpoints(&dir)).is_some()
    });
    wait_for_steps(&mut c);
    signal(pid, libc::SIGSTOP);
    c.wait_for(|l| l.contains(restarted), Duration::from_secs(60));
    let log = completes(c, &dir, &seen);
    assert!(
        log.lines()
            .any(|l| l.contains("killing a child that makes no progress") && l.contains(role)),
        "{log}"
    );
    let learner_log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    (log, learner_log)
}

/// The learner resumes from its checkpoint; while it was stopped the actors (blocked on its
/// full queue) were not blamed.
#[test]
fn stopped_learner_is_killed_and_restarted_from_its_checkpoint() {
    let (log, learner_log) = stopped_child_is_killed_and_restarted(
        "sigstop-learner",
        "role=learner",
        "learner restarted from the latest checkpoint",
        &[],
    );
    assert!(
        !log.contains("actor restarted"),
        "an actor was blamed:\n{log}"
    );
    assert!(learner_log.contains("learner resumed"), "{learner_log}");
}

/// A deterministic run whose learner is killed mid pre-training: the restarted learner cannot
/// know what its predecessor had staged, so it runs free, its weights carry no round, every
/// actor leaves the schedule on seeing them (at a chunk or while waiting for the next phase),
/// and the run completes instead of waiting for rounds nobody sends.
#[test]
fn a_deterministic_run_whose_learner_is_killed_runs_free_and_completes() {
    let (_tmp, dir, mut c, seen) = live_run(
        "det-learner-killed",
        &[],
        &["deterministic=true", "budgets.pretrain_env_steps=20000"],
    );
    let learner = child_pid(&mut c, "role=learner");
    wait_until("a checkpoint", Duration::from_secs(90), || {
        checkpoint::latest(&checkpoints(&dir)).is_some()
    });
    wait_for_steps(&mut c);
    signal(learner, libc::SIGKILL);
    c.wait_for(|l| l.contains("learner restarted"), Duration::from_secs(60));
    let log = completes(c, &dir, &seen);
    assert!(!log.contains("actor restarted"), "{log}");
    let learner_log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert!(
        learner_log.contains("it runs free, and so will the actors"),
        "{learner_log}"
    );
    for a in 0..2 {
        let actor_log = std::fs::read_to_string(dir.join(format!("logs/actor-{a}.log"))).unwrap();
        assert!(
            actor_log.contains("this actor runs free from here on"),
            "actor {a}:\n{actor_log}"
        );
    }
}

#[test]
fn stopped_actor_is_killed_and_restarted() {
    let (log, _) = stopped_child_is_killed_and_restarted(
        "sigstop-actor",
        "actor 0",
        "actor restarted",
        &["actors=1"],
    );
    assert!(!log.contains("learner restarted"), "{log}");
}

/// One coordinator owns a run directory: a second `up` on it — resuming it, or starting a new
/// run in it — is refused with a clear message, and changes nothing there.
#[test]
fn a_second_up_on_a_live_run_directory_is_refused_and_changes_nothing() {
    let (_tmp, dir, c, seen) = live_run("two-ups", &[], &["budgets.pretrain_env_steps=4000"]);
    let files = ["config.toml", "token", "control.token", "lock"];
    let before: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(dir.join(f)).unwrap())
        .collect();
    let listen = [OsStr::new("--listen"), OsStr::new("127.0.0.1:0")];
    let (ok, err) = up_refused(&[&[OsStr::new("--resume"), dir.as_os_str()], &listen[..]].concat());
    assert!(
        !ok && err.contains("in use by another coordinator")
            && err.contains(&format!("pid {}", c.child.id())),
        "{err}"
    );
    let (ok, err) =
        up_refused(&[&[OsStr::new("--run-dir"), dir.as_os_str()], &listen[..]].concat());
    assert!(!ok && err.contains("already holds a run"), "{err}");
    let after: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(dir.join(f)).unwrap())
        .collect();
    assert_eq!(
        before, after,
        "a refused start rewrote the live run's files"
    );
    completes(c, &dir, &seen);
}

#[test]
fn up_with_its_port_taken_is_refused_and_writes_nothing() {
    let tmp = TempDir::new("port-taken");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().to_string();
    let dir = tmp.0.join("run");
    let (ok, err) = up_refused(&[
        OsStr::new("--run-dir"),
        dir.as_os_str(),
        OsStr::new("--listen"),
        OsStr::new(&port),
    ]);
    assert!(!ok, "{err}");
    assert!(err.contains(&format!("cannot listen on {port}")), "{err}");
    assert!(!dir.exists(), "a refused start left {}", dir.display());
}

/// A client that registers as an actor with the run's token and pushes batches straight to the
/// learner over gRPC: one with a finite but absurd reward, one with an action outside the box.
#[test]
fn grpc_batches_beyond_the_value_limits_are_refused_counted_and_never_ingested() {
    use psqd_core::wire::{Transition, TransitionParts, WireDims};
    let (_tmp, dir, mut c, seen) = live_run(
        "grpc-limits",
        &["--transport", "grpc"],
        &["budgets.pretrain_env_steps=3000"],
    );
    wait_for_steps(&mut c);
    let dims = WireDims::new(2, 2, 3).unwrap();
    let record = |reward: f32, action: f32| {
        Transition::new(
            dims,
            TransitionParts {
                obs: &[0.5, -0.5],
                next_obs: &[0.6, -0.4],
                action: &[action, 0.0],
                rewards: &[-1.0, reward, -1.0],
                terminals: &[false; 3],
                truncated: false,
                actor_id: 9,
                episode_id: 0,
                step: 0,
                weights_version: 0,
            },
        )
        .unwrap()
    };
    // One actor, registered once (a second registration of its live slot would wait for the
    // heartbeat timeout): a stream for each bad batch.
    let (reg, token) = register_as(&c.addr, &dir, &seen.run_id, Some(9));
    for (t, key) in [
        (record(3e38, 0.1), "limits.max_abs_reward"),
        (record(-1.0, 5.0), "limits.max_abs_action"),
    ] {
        let mut sink = sink_as(
            &seen.run_id,
            &reg,
            token.clone(),
            Some(&reg.actor_credential),
            9,
        )
        .unwrap();
        let sent = sink.send(&[t]);
        let err = sent
            .err()
            .or(sink.close().err())
            .expect("the learner refused the batch");
        assert!(err.to_string().contains(key), "{err}");
    }
    wait_until(
        "the refusals in the status",
        Duration::from_secs(10),
        || {
            let st = status_of_dir(&dir);
            st["rejected_batches"].as_u64() >= Some(2)
                && st["last_rejection"]
                    .as_str()
                    .is_some_and(|r| r.contains("limits.max_abs_action"))
        },
    );
    let log = completes(c, &dir, &seen);
    assert!(!log.contains("learner restarted"), "{log}");
    // Nothing of the refused batches reached the replay that the checkpoints keep.
    let ck = checkpoint::read(&checkpoint_of(&dir, "adapt[3]").unwrap()).unwrap();
    let mut batch = psqd_learner::replay::Batch::default();
    let all: Vec<usize> = (0..ck.replay.len()).collect();
    ck.replay.gather(&all, &mut batch);
    assert!(batch.rewards.iter().all(|r| r.abs() <= 1e4));
    assert!(batch.actions.iter().all(|a| a.abs() <= 2.0));
}

/// A client with a wrong token calls the learner's data service as fast as it can: every call
/// is refused and counted, and the learner's log gets one line for the lot (one per kind of
/// rejection per 10 s), not one per call, so such a client cannot fill the run's disk.
#[test]
fn a_flood_of_wrong_tokens_is_refused_counted_and_logged_once() {
    use psqd_proto::v1 as pb;
    const CALLS: u64 = 300;
    let (_tmp, dir, mut c, seen) = live_run(
        "token-flood",
        &["--transport", "grpc"],
        &["budgets.pretrain_env_steps=3000"],
    );
    wait_for_steps(&mut c);
    let (reg, _) = register_as(&c.addr, &dir, &seen.run_id, Some(9));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let refused = rt.block_on(async {
        let mut client =
            pb::learner_client::LearnerClient::connect(format!("http://{}", reg.learner_addr))
                .await
                .unwrap();
        let mut refused = 0u64;
        for _ in 0..CALLS {
            let batches = tokio_stream::iter(vec![pb::TransitionBatch::default()]);
            let mut req = tonic::Request::new(batches);
            req.metadata_mut().insert(
                psqd_transport::grpc::TOKEN_METADATA,
                "0123456789abcdef0123456789abcdef".parse().unwrap(),
            );
            match client.push_transitions(req).await {
                Err(s) if s.code() == tonic::Code::Unauthenticated => refused += 1,
                other => panic!("a wrong token was not refused: {other:?}"),
            }
        }
        refused
    });
    assert_eq!(refused, CALLS);
    wait_until(
        "the refusals in the status",
        Duration::from_secs(10),
        || status_of(&c.addr)["rejected_batches"].as_u64() >= Some(CALLS),
    );
    let log = std::fs::read_to_string(dir.join("logs").join("learner.log")).unwrap();
    let lines = log.matches("rejected a transition batch").count();
    assert!(
        (1..=2).contains(&lines),
        "{lines} log lines for {CALLS} refused calls:\n{log}"
    );
    completes(c, &dir, &seen);
}

/// A gRPC sink to the learner `reg` names, showing `credential` (or none) and sending as
/// actor `id`.
fn sink_as(
    run_id: &str,
    reg: &psqd_proto::v1::RegisterActorResponse,
    token: String,
    credential: Option<&str>,
    id: u32,
) -> Result<Box<dyn psqd_transport::TransitionSink>, psqd_transport::TransportError> {
    let env = reg.env.clone().unwrap();
    let spec = psqd_core::EnvSpec {
        name: env.name,
        obs_dim: env.obs_dim as usize,
        action_dim: env.action_dim as usize,
        subtasks: env.subtasks,
        horizon: env.horizon,
    };
    let mut cfg =
        psqd_transport::TransportConfig::new(run_id, &spec, psqd_transport::TransportKind::Grpc)
            .unwrap();
    cfg.grpc.learner_addr = reg.learner_addr.clone();
    cfg.grpc.token = Some(psqd_core::secret::Secret::new(token.trim()));
    cfg.grpc.actor_credential = credential
        .map(|c| psqd_transport::grpc::ActorCredential::new(psqd_core::secret::Secret::new(c)));
    psqd_transport::open_sink(&cfg, id)
}

/// A holder of the actors' token tries to be actor 0 of a live gRPC run, as it could at
/// first: register under its id with the pid and host the status showed, say it finished,
/// and stream transitions in its name. Each is refused; a stranger's status shows no pid or
/// host; and the run completes with one actor-0 process from start to end.
#[test]
fn an_actors_token_cannot_act_as_another_actor() {
    use psqd_core::wire::{Transition, TransitionParts, WireDims};
    use psqd_proto::v1 as pb;
    let (_tmp, dir, mut c, seen) = live_run(
        "impersonation",
        &["--transport", "grpc"],
        &["budgets.pretrain_env_steps=3000"],
    );
    let actor0 = child_pid(&mut c, "actor 0");
    wait_for_steps(&mut c);
    // The run's owner sees the pids and hosts; a stranger does not.
    let owner = status_of_dir(&dir);
    let a0 = owner["actors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["actor_id"] == 0)
        .unwrap()
        .clone();
    assert_eq!(a0["pid"].as_u64(), Some(u64::from(actor0)), "{owner}");
    let stranger = status_of(&c.addr);
    for a in stranger["actors"].as_array().unwrap() {
        assert_eq!(a["pid"].as_u64(), Some(0), "{stranger}");
        assert_eq!(a["host"].as_str(), Some(""), "{stranger}");
    }
    assert_eq!(stranger["run_dir"].as_str(), Some(""), "{stranger}");

    let (rt, mut client, token) = control_client(&c.addr, &dir, &seen.run_id);
    let as_actor0 = pb::RegisterActorRequest {
        run_id: seen.run_id.clone(),
        token: token.clone(),
        actor_id: Some(0),
        pid: a0["pid"].as_u64().unwrap() as u32,
        host: a0["host"].as_str().unwrap().to_owned(),
        transports: vec![pb::TransportKind::Grpc as i32],
        actor_credential: String::new(),
    };
    let e = rt
        .block_on(client.register_actor(as_actor0))
        .expect_err("registered as actor 0 with its pid and host");
    // Its slot is held; and were it free (its actor restarting), it is a spawned slot, which
    // takes only the supervisor's process (the hub's tests show that).
    assert_eq!(e.code(), tonic::Code::AlreadyExists, "{e:?}");
    let forged_finish = pb::ActorReport {
        run_id: seen.run_id.clone(),
        token: token.clone(),
        actor_id: 0,
        finished: true,
        ..Default::default()
    };
    let e = rt
        .block_on(client.actor_heartbeat(forged_finish))
        .expect_err("a finished for actor 0 was taken");
    assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");

    // As actor 9 (what the token rightly gets), streaming in actor 0's name, or with no
    // credential at all.
    let (reg, token) = register_as(&c.addr, &dir, &seen.run_id, Some(9));
    let dims = WireDims::new(2, 2, 3).unwrap();
    let record = |actor_id| {
        Transition::new(
            dims,
            TransitionParts {
                obs: &[0.5, -0.5],
                next_obs: &[0.6, -0.4],
                action: &[0.1, 0.0],
                rewards: &[-1.0, -1.0, -1.0],
                terminals: &[false; 3],
                truncated: false,
                actor_id,
                episode_id: 0,
                step: 0,
                weights_version: 0,
            },
        )
        .unwrap()
    };
    for (credential, id, says) in [
        (
            Some(reg.actor_credential.as_str()),
            0,
            "a batch of actor 0 on actor 9's stream",
        ),
        (None, 9, "no actor credential"),
    ] {
        // Refused at the stream's opening (no credential) or at its first batch.
        let err = match sink_as(&seen.run_id, &reg, token.clone(), credential, id) {
            Err(e) => e,
            Ok(mut sink) => {
                let sent = sink.send(&[record(id)]);
                sent.err()
                    .or(sink.close().err())
                    .expect("the learner took a batch in another actor's name")
            }
        };
        assert!(err.to_string().contains(says), "{err}");
    }
    let mut own = sink_as(&seen.run_id, &reg, token, Some(&reg.actor_credential), 9).unwrap();
    own.send(&[record(9)]).expect("actor 9's own batch");
    own.close().expect("actor 9's own stream closes");
    let log = completes(c, &dir, &seen);
    assert!(
        log.lines()
            .filter(|l| l.contains("started") && l.contains("actor 0"))
            .all(|l| pid_of(l) == actor0),
        "actor 0 was restarted: {log}"
    );
}

/// A process that joins the run's shared memory and sends a hello marker for actor 5000 (no
/// sink of ours can: the limit is 4095). The learner refuses it, counts it, and trains on.
#[test]
fn forged_shm_hello_is_refused_and_the_learner_trains_on() {
    let (_tmp, dir, mut c, seen) =
        live_run("forged-hello", &[], &["budgets.pretrain_env_steps=3000"]);
    let learner = child_pid(&mut c, "role=learner");
    wait_for_steps(&mut c);
    {
        let _forger = forge_shm_hello(&seen.run_id, 5000);
        wait_until("the refusal in the status", Duration::from_secs(20), || {
            status_of_dir(&dir)["last_rejection"]
                .as_str()
                .is_some_and(|r| r.contains("actor id 5000"))
        });
        // The forger leaves the run's shared memory before the run ends.
    }
    let log = completes(c, &dir, &seen);
    assert!(!log.contains("learner restarted"), "{log}");
    let learner_log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert!(
        learner_log.contains("rejected a transition batch"),
        "{learner_log}"
    );
    // One learner process from start to end.
    assert!(
        log.lines()
            .filter(|l| l.contains("started") && l.contains("role=learner"))
            .all(|l| pid_of(l) == learner),
        "{log}"
    );
}

type Svc = iceoryx2::prelude::ipc_threadsafe::Service;
type Record = [psqd_core::Transition];
type Header = psqd_transport::shm::BatchHeader;

/// The ports of a forged marker; they must outlive its delivery (the publisher first).
type Forger = (
    iceoryx2::port::publisher::Publisher<Svc, Record, Header>,
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, Record, Header>,
    iceoryx2::node::Node<Svc>,
);

fn forge_shm_hello(run_id: &str, actor_id: u32) -> Forger {
    use iceoryx2::port::update_connections::UpdateConnections;
    use iceoryx2::prelude::*;
    use psqd_transport::shm::{ServiceNames, run_config};
    let config = run_config(run_id).unwrap();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .unwrap();
    let names = ServiceNames::for_run(run_id);
    let service = node
        .service_builder(&ServiceName::new(&names.transitions).unwrap())
        .publish_subscribe::<Record>()
        .user_header::<Header>()
        .open()
        .unwrap();
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(1)
        .create()
        .unwrap();
    publisher.update_connections().unwrap();
    let mut sample = publisher.loan_slice_uninit(0).unwrap();
    *sample.user_header_mut() = Header {
        batch_seq: 0,
        actor_id,
        count: 0,
        flags: Header::HELLO,
        reserved: 0,
    };
    let delivered = sample.write_from_slice(&[]).send().unwrap();
    assert!(delivered >= 1, "the learner's subscriber got the marker");
    let ready = node
        .service_builder(&ServiceName::new(&names.transitions_ready).unwrap())
        .event()
        .open()
        .unwrap();
    ready.notifier_builder().create().unwrap().notify().unwrap();
    (publisher, service, node)
}

/// As PID 1 of its own PID namespace (a container's init), every child's parent is PID 1: the
/// parent-death check must compare with the parent's pid, not with 1.
#[test]
fn a_run_completes_with_the_coordinator_as_pid_1() {
    let tmp = TempDir::new("pid1");
    let dir = tmp.0.join("run");
    let mut cmd = std::process::Command::new("unshare");
    cmd.args(["-fp", "--mount-proc"])
        .arg(bin("coordinator"))
        .arg("up")
        .arg("--run-dir")
        .arg(&dir)
        .args(["--listen", "127.0.0.1:0", "--progress", "lines"]);
    for s in fault(&[]) {
        cmd.arg("--set").arg(s);
    }
    // `unshare` needs CAP_SYS_ADMIN (CI runs as root): without it the run cannot start, and the
    // test fails rather than passing untested.
    let c = Coordinator::spawn(cmd);
    let seen = prove_scans_see(&dir);
    completes(c, &dir, &seen);
}

/// A second Ctrl-C while the coordinator waits for its checkpoint exits at once; the last
/// complete checkpoint stays, and the run resumes from it and completes.
#[test]
fn second_sigint_exits_at_once_and_the_last_good_checkpoint_stays() {
    let (_tmp, dir, mut c, seen) = live_run("second-sigint", &[], &[MID_PRETRAIN]);
    wait_until("a checkpoint", Duration::from_secs(90), || {
        checkpoint::latest(&checkpoints(&dir)).is_some()
    });
    c.wait_for(|l| l.contains("env"), Duration::from_secs(30));
    signal(c.child.id(), libc::SIGINT);
    std::thread::sleep(Duration::from_millis(20));
    signal(c.child.id(), libc::SIGINT);
    let (status, log) = c.exit_status(Duration::from_secs(10));
    let log = log.join("\n");
    assert_eq!(status.code(), Some(130), "{log}");
    assert!(log.contains("second signal: exiting now"), "{log}");
    wait_until("the children to die", Duration::from_secs(10), || {
        processes_of(&seen.run_id).is_empty()
    });
    // The newest complete checkpoint (LATEST, or one the killed learner had just renamed into
    // place) is what the run continues from.
    latest_verified(&dir);
    let newest = checkpoint::newest_valid(&checkpoints(&dir), |e| checkpoint::verify(&e.dir))
        .unwrap()
        .chosen
        .expect("a complete checkpoint")
        .0;
    resume_completes(&dir);
    assert_resumed_from(&dir, &name_of(&newest));
}

/// The learner is killed with SIGKILL in the middle of writing a checkpoint, between two of
/// its files (fault point `checkpoint:wrote:replay.bin`: the weights, the learner's state and
/// the replay are on disk, the state and the manifest are not). Its supervisor restarts it;
/// it resumes from the newest complete checkpoint, the torn one never becomes `LATEST` and is
/// cleared away, and the run completes.
#[test]
fn learner_killed_mid_checkpoint_write_resumes_from_the_last_complete_one() {
    let tmp = TempDir::new("kill-mid-checkpoint");
    let dir = tmp.0.join("run");
    let arm = tmp.0.join("arm");
    let fault_spec = format!("checkpoint:wrote:replay.bin@{}", arm.display());
    let mut c = Coordinator::up_with_env(
        &dir,
        &[],
        &fault(&["budgets.pretrain_env_steps=30000"]),
        &[("PSQD_FAULT", OsStr::new(&fault_spec))],
    );
    let seen = prove_scans_see(&dir);
    let learner = child_pid(&mut c, "role=learner");
    // A checkpoint's directory appears a moment before LATEST names it.
    let mut latest = None;
    wait_until(
        "LATEST naming a complete checkpoint",
        Duration::from_secs(90),
        || {
            latest =
                checkpoint::latest(&checkpoints(&dir)).filter(|l| checkpoint::verify(l).is_ok());
            latest.is_some()
        },
    );
    let latest = latest.unwrap();
    // Armed: the next checkpoint the learner writes is its last. What LATEST names now is
    // complete, so the restarted learner resumes from it or a newer one.
    std::fs::write(&arm, b"").unwrap();
    let died = c.wait_for(
        |l| l.contains("child died") && l.contains("role=learner"),
        Duration::from_secs(60),
    );
    assert!(died.contains("signal: 9"), "{died}");
    assert!(!arm.exists(), "the fault point was not reached");
    let restarted = pid_of(&c.wait_for(
        |l| l.contains("started") && l.contains("role=learner"),
        Duration::from_secs(60),
    ));
    assert_ne!(restarted, learner);
    let log = completes(c, &dir, &seen);
    assert!(log.contains("learner"), "{log}");
    // The restarted learner resumed from a checkpoint no older than the complete one LATEST
    // named when the fault was armed (the torn one was never named).
    let learner_log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    let resumed = learner_log
        .lines()
        .rfind(|l| l.contains("learner resumed"))
        .unwrap_or_else(|| panic!("the learner never resumed:\n{learner_log}"));
    let name = name_of(&latest);
    let seq = |n: &str| n[..6].parse::<u64>().unwrap();
    let from = resumed
        .split(|c: char| c == '/' || c.is_whitespace() || c == '"')
        .find(|w| {
            w.len() > 7 && w[..6].bytes().all(|b| b.is_ascii_digit()) && w.as_bytes()[6] == b'-'
        })
        .unwrap_or_else(|| panic!("no checkpoint name in {resumed:?}"));
    assert!(
        seq(from) >= seq(&name),
        "resumed from {from}, older than {name}"
    );
    let debris: Vec<_> = std::fs::read_dir(checkpoints(&dir))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .map(|e| e.path())
        .collect();
    assert!(debris.is_empty(), "the torn checkpoint is left: {debris:?}");
}

/// The checkpoints live on a 32 MiB tmpfs that a ballast file fills before the run starts.
/// Through pre-training every periodic checkpoint hits ENOSPC and is skipped with a warning
/// while the learner trains on. At the phase's end the learner waits, retrying, for room for
/// the `pretrain` checkpoint instead of dying; once the ballast is gone it is written, and the
/// run completes without a learner restart.
#[test]
fn a_full_disk_skips_periodic_checkpoints_and_the_run_completes() {
    let tmp = TempDir::new("enospc");
    let dir = tmp.0.join("run");
    let ck = checkpoints(&dir);
    std::fs::create_dir_all(&ck).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=32m", "psqd-e2e-enospc"])
        .arg(&ck)
        .status()
        .expect("mount runs");
    assert!(
        mounted.success(),
        "mounting a tmpfs needs root (this test never skips)"
    );
    struct Unmount(PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount")
                .arg("-l")
                .arg(&self.0)
                .status();
        }
    }
    let _unmount = Unmount(ck.clone());
    // Fill the file system: what is left is too little for any checkpoint.
    let ballast = ck.join("ballast");
    let filled = std::process::Command::new("dd")
        .arg("if=/dev/zero")
        .arg(format!("of={}", ballast.display()))
        .arg("bs=64k")
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(!filled.success(), "dd stops only when the tmpfs is full");
    assert!(ballast.metadata().unwrap().len() > 30 << 20);
    // Pre-training lasts seconds, several periodic checkpoints' worth.
    let mut c = Coordinator::up(&dir, &[], &fault(&["budgets.pretrain_env_steps=60000"]));
    let seen = prove_scans_see(&dir);
    let learner = child_pid(&mut c, "role=learner");
    let learner_log = dir.join("logs/learner.log");
    let log_has =
        |what: &str| std::fs::read_to_string(&learner_log).is_ok_and(|l| l.contains(what));
    wait_until(
        "the pretrain checkpoint waiting for space",
        Duration::from_secs(180),
        || log_has("no space for a checkpoint: waiting for space"),
    );
    let text = std::fs::read_to_string(&learner_log).unwrap();
    let skipped = text
        .find("no space for a periodic checkpoint: skipped")
        .unwrap_or_else(|| panic!("no periodic checkpoint was skipped:\n{text}"));
    let waiting = text.find("no space for a checkpoint: waiting").unwrap();
    assert!(skipped < waiting, "{text}");
    assert!(
        text[waiting..]
            .lines()
            .next()
            .unwrap()
            .contains("tag=\"pretrain\""),
        "{text}"
    );
    // It waits, retrying, rather than dying or being killed as stalled.
    std::thread::sleep(Duration::from_secs(3));
    assert!(checkpoint_of(&dir, "pretrain").is_none());
    std::fs::remove_file(&ballast).unwrap();
    let log = completes(c, &dir, &seen);
    assert!(
        log_has("space again: the checkpoint waited for is written"),
        "{}",
        std::fs::read_to_string(&learner_log).unwrap_or_default()
    );
    assert!(
        !log.lines()
            .any(|l| l.contains("child died") && l.contains("role=learner")),
        "the learner died of the full disk:\n{log}"
    );
    assert!(
        log.lines()
            .filter(|l| l.contains("started") && l.contains("role=learner"))
            .all(|l| pid_of(l) == learner),
        "{log}"
    );
    for phase in ["pretrain", "adapt[2]", "adapt[3]"] {
        assert!(
            checkpoint_of(&dir, phase).is_some(),
            "no {phase} checkpoint"
        );
    }
}

/// An actor still waiting for its coordinator (nobody listens at the address) stops on SIGTERM
/// with status 0 and says so, rather than retrying until `--coordinator-timeout-s` runs out: a
/// process supervisor or a cluster stopping it gets it back at once.
#[test]
fn an_actor_waiting_for_its_coordinator_stops_on_sigterm() {
    use std::io::Read;
    use std::os::unix::fs::PermissionsExt;
    let tmp = TempDir::new("actor-sigterm");
    let token = tmp.0.join("token");
    std::fs::write(&token, "5e".repeat(20)).unwrap();
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    /// Killed if the test fails, so that nothing outlives it.
    struct Actor(std::process::Child);
    impl Drop for Actor {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut actor = Actor(
        std::process::Command::new(bin("actor"))
            .args(["run", "--coordinator", &format!("127.0.0.1:{port}")])
            .arg("--token-file")
            .arg(&token)
            .args(["--coordinator-timeout-s", "600"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("the actor starts"),
    );
    let actor = &mut actor.0;
    std::thread::sleep(Duration::from_secs(1));
    assert!(
        actor.try_wait().unwrap().is_none(),
        "the actor stopped before it was told to"
    );
    signal(actor.id(), libc::SIGTERM);
    let mut status = None;
    wait_until(
        "the actor to exit on SIGTERM",
        Duration::from_secs(10),
        || {
            status = actor.try_wait().unwrap();
            status.is_some()
        },
    );
    let mut err = String::new();
    actor
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(status.unwrap().success(), "{err}");
    assert!(
        err.contains("SIGTERM while waiting to join the run: stopping"),
        "{err}"
    );
}
