//! Faults during an evaluation, with real processes: the coordinator evaluates on a thread of
//! its own, so it keeps supervising (a stopped actor is killed and restarted) and keeps
//! answering Ctrl-C (the run stops, resumable, and a resume evaluates again) while an
//! evaluation runs. Each evaluation is made long with many random starts, and each test checks
//! from the log that what it did happened inside the evaluation.

use crate::harness::*;
use psqd_learner::checkpoint;
use std::path::Path;
use std::time::Duration;

const RUN: Duration = Duration::from_secs(400);

/// Evaluations made long: many random starts, each step acting over a 10 × 10 grid of
/// candidates (four times the fault config's). An evaluation then takes about 5 s on a Zen 5
/// core and more on slower ones, well over the stall timeout below and the time a restart
/// takes; its records are about 30 MB.
const LONG_EVAL: [&str; 2] = ["eval.random_starts=8000", "learner.sampler.grid.side=10"];

/// A fault run in `<tag>/run` whose evaluations take long; returns the coordinator once its
/// children run, with the pid of actor 1.
fn long_eval_run(tag: &str, sets: &[&str]) -> (TempDir, std::path::PathBuf, Coordinator, u32) {
    let tmp = TempDir::new(tag);
    let dir = tmp.0.join("run");
    let mut all = LONG_EVAL.to_vec();
    all.extend_from_slice(sets);
    let mut c = Coordinator::up(&dir, &["--actors", "2"], &fault(&all));
    let actor = pid_of(&c.wait_for(
        |l| l.contains("started") && l.contains("actor 1"),
        Duration::from_secs(30),
    ));
    (tmp, dir, c, actor)
}

/// Waits until the zero-shot evaluation has started.
fn wait_for_zero_shot_eval(c: &mut Coordinator) {
    c.wait_for(
        |l| l.contains("phase started") && l.contains("phase=zero_shot_eval"),
        Duration::from_secs(120),
    );
}

/// The index of the first line of `log` matching `pred`, which must exist.
fn line_of(log: &[String], what: &str, pred: impl Fn(&str) -> bool) -> usize {
    log.iter()
        .position(|l| pred(l))
        .unwrap_or_else(|| panic!("no {what} line in:\n{}", log.join("\n")))
}

/// The zero-shot evaluation's result line (`psqd: zero_shot_eval (level 3): …`).
fn is_zero_shot_result(l: &str) -> bool {
    l.starts_with("psqd: zero_shot_eval (level")
}

#[test]
fn an_actor_stopped_during_an_evaluation_is_restarted_and_the_run_completes() {
    let (_tmp, dir, mut c, actor) =
        long_eval_run("eval-sigstop", &["supervision.heartbeat_timeout_ms=1500"]);
    let seen = prove_scans_see(&dir);
    wait_for_zero_shot_eval(&mut c);
    signal(actor, libc::SIGSTOP);
    c.wait_for(|l| l.contains("actor restarted"), Duration::from_secs(60));
    // The status shows the restart while the evaluation still runs.
    let st = status_of(&c.addr);
    assert_eq!(st["phase"], "zero_shot_eval", "{st}");
    let restarts = st["actors"]
        .as_array()
        .expect("actors")
        .iter()
        .find(|a| a["actor_id"] == 1)
        .map(|a| a["restarts"].as_u64())
        .unwrap_or_else(|| panic!("no actor 1 in {st}"));
    assert!(restarts >= Some(1), "{st}");

    let (ok, log) = c.finish(RUN);
    assert!(ok, "{}", log.join("\n"));
    let killed = line_of(&log, "stall", |l| {
        l.contains("killing a child that makes no progress") && l.contains("actor 1")
    });
    let restarted = line_of(&log, "restart", |l| l.contains("actor restarted"));
    let evaluated = line_of(&log, "zero-shot result", is_zero_shot_result);
    assert!(
        killed < restarted && restarted < evaluated,
        "the stall was not handled during the evaluation:\n{}",
        log.join("\n")
    );
    assert!(!log.iter().any(|l| l.contains("learner restarted")));
    let s = summary(&dir);
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(eval_phases(&s), ["zero_shot_eval", "eval[2]", "final_eval"]);
    assert_clean(&seen);
}

#[test]
fn sigint_during_an_evaluation_stops_resumably_and_the_resume_evaluates_again() {
    let (_tmp, dir, mut c, _) = long_eval_run("eval-sigint", &[]);
    let seen = prove_scans_see(&dir);
    wait_for_zero_shot_eval(&mut c);
    std::thread::sleep(Duration::from_millis(500));
    signal(c.child.id(), libc::SIGINT);
    let (status, log) = c.exit_status(Duration::from_secs(60));
    let text = log.join("\n");
    assert_eq!(status.code(), Some(0), "Ctrl-C must exit 0:\n{text}");
    assert!(text.contains("psqd: stopping"), "{text}");
    assert!(
        log.iter()
            .any(|l| l.contains("run stopped; continue it with `coordinator up --resume")),
        "{text}"
    );
    // Stopped inside the evaluation: it never finished, and nothing of it was written.
    assert!(
        !log.iter().any(|l| is_zero_shot_result(l)),
        "the evaluation finished before the stop; make it longer:\n{text}"
    );
    assert!(!dir.join("eval/zero_shot_eval.jsonl").exists());
    // The run continues in the evaluation, from pre-training's checkpoint, which is sound.
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("run_state.json")).unwrap()).unwrap();
    assert_eq!(state["phase"], "zero_shot_eval", "{state}");
    let ck = state["checkpoint"].as_str().expect("a phase checkpoint");
    assert_eq!(
        Some(Path::new(ck).to_owned()),
        checkpoint_of(&dir, "pretrain"),
        "{state}"
    );
    checkpoint::verify(Path::new(ck)).unwrap();
    assert_eq!(summary(&dir)["completed"], false);
    assert_clean(&seen);

    // The resume evaluates the zero-shot agent again (shortly now) and completes the run.
    let c = resume(&dir, &["eval.random_starts=0".into()]);
    let seen = prove_scans_see(&dir);
    let (ok, log) = c.finish(RUN);
    assert!(ok, "{}", log.join("\n"));
    assert!(
        log.iter().any(|l| is_zero_shot_result(l)),
        "{}",
        log.join("\n")
    );
    let s = summary(&dir);
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(eval_phases(&s), ["zero_shot_eval", "eval[2]", "final_eval"]);
    assert!(dir.join("eval/zero_shot_eval.jsonl").exists());
    assert_clean(&seen);
}
