//! The pacing contract of the learner and both transports, end to end with the real binaries
//! and tiny budgets: every training phase takes in at most its budget plus one batch per actor,
//! its trained subtask(s) get at least 0.95 × transitions × `updates_per_env_step` gradient
//! steps, the evaluations take in nothing, and a healthy run restarts no actor.
//!
//! What a phase took in and the gradient steps per subtask are read where a user finds them:
//! the phase's newest checkpoint (`checkpoints/<n>-<phase>/state.json`) and the learner's log.

use crate::harness::*;
use std::path::Path;
use std::time::Duration;

const ACTORS: u64 = 2;
const BATCH: u64 = 32;
const PRETRAIN: u64 = 2000;
const ADAPT: u64 = 800;
const RATIO: u64 = 1;

pub(crate) fn checkpoint_state(dir: &Path, phase: &str) -> serde_json::Value {
    let root = dir.join("checkpoints");
    let ck = psqd_learner::checkpoint::find(&root, phase)
        .expect("the checkpoints are readable")
        .unwrap_or_else(|| panic!("no checkpoint of {phase} under {}", root.display()));
    let path = ck.join("state.json");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_slice(&bytes).expect("state.json is json")
}

/// The learner's cumulative count of transitions taken in, logged as it entered `phase`; `None`
/// if it never saw `phase`.
fn taken_on_entering(learner_log: &str, phase: &str) -> Option<u64> {
    let tag = format!("phase=\"{phase}\"");
    let line = learner_log
        .lines()
        .find(|l| l.contains("learner entered phase") && l.contains(&tag))?;
    let taken = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("transitions="))
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no transitions=N in {line:?}"));
    Some(taken)
}

fn pacing_holds(transport: &str) {
    let tmp = TempDir::new(&format!("pacing-{transport}"));
    let dir = tmp.0.join("run");
    let sets = tiny(&[
        &format!("budgets.pretrain_env_steps={PRETRAIN}"),
        &format!("budgets.adapt_env_steps={ADAPT}"),
        &format!("actor.batch_size={BATCH}"),
        &format!("learner.updates_per_env_step={RATIO}"),
    ]);
    let c = Coordinator::up(
        &dir,
        &["--actors", &ACTORS.to_string(), "--transport", transport],
        &sets,
    );
    let seen = prove_scans_see(&dir);
    // A bound on a hang, not on speed: two of these in parallel on a busy 2-core machine
    // take minutes.
    let (ok, log) = c.finish(Duration::from_secs(600));
    assert!(ok, "{}", log.join("\n"));

    // (phase, budget, subtasks it trains)
    let phases: [(&str, u64, &[usize]); 3] = [
        ("pretrain", PRETRAIN, &[0, 1, 2]),
        ("adapt[2]", ADAPT, &[1]),
        ("adapt[3]", ADAPT, &[2]),
    ];
    let mut before = vec![0u64; 3];
    let mut taken_by_training = 0;
    let mut after_training = Vec::new();
    for (phase, budget, trained) in phases {
        let st = checkpoint_state(&dir, phase);
        assert_eq!(st["phase"], phase, "{st}");
        assert_eq!(st["phase_complete"], true, "{st}");
        let taken = st["phase_env_steps"].as_u64().expect("phase_env_steps");
        assert!(
            taken >= budget && taken <= budget + ACTORS * BATCH,
            "{phase} took in {taken} transitions on a budget of {budget} ({ACTORS} actors, batches of {BATCH})"
        );
        let updates: Vec<u64> = st["updates"]
            .as_array()
            .expect("updates")
            .iter()
            .map(|u| u.as_u64().expect("a count"))
            .collect();
        for &i in trained {
            let steps = updates[i] - before[i];
            assert!(
                steps as f64 >= 0.95 * (taken * RATIO) as f64,
                "{phase}: subtask {i} got {steps} gradient steps for {taken} transitions"
            );
        }
        before = updates;
        taken_by_training += taken;
        after_training.push(taken_by_training);
    }

    // The evaluations took in nothing: what the learner had taken when it entered each phase
    // is what the training phases before it took. An evaluation can be over before the learner
    // looks at the phase again (a dozen tiny episodes on a fast machine); the entry into the
    // phase after it then shows that nothing came in during it: the next training phase, which
    // must be seen, or `done` after the final evaluation (one of the two must be seen).
    let learner_log =
        std::fs::read_to_string(dir.join("logs").join("learner.log")).expect("the learner's log");
    for (phase, expected, must_be_seen) in [
        ("zero_shot_eval", after_training[0], false),
        ("adapt[2]", after_training[0], true),
        ("eval[2]", after_training[1], false),
        ("adapt[3]", after_training[1], true),
        ("final_eval", after_training[2], false),
        ("done", after_training[2], false),
    ] {
        match taken_on_entering(&learner_log, phase) {
            Some(taken) => assert_eq!(
                taken, expected,
                "transitions taken in by the time the learner entered {phase}"
            ),
            None => assert!(
                !must_be_seen,
                "the learner never entered {phase}:\n{learner_log}"
            ),
        }
    }
    assert!(
        ["final_eval", "done"]
            .iter()
            .any(|p| taken_on_entering(&learner_log, p).is_some()),
        "the learner entered neither final_eval nor done:\n{learner_log}"
    );

    assert!(
        !log.iter().any(|l| l.contains("actor restarted")),
        "a healthy run restarted an actor:\n{}",
        log.join("\n")
    );
    assert_clean(&seen);
}

#[test]
fn pacing_holds_over_shared_memory() {
    pacing_holds("shm");
}

#[test]
fn pacing_holds_over_grpc() {
    pacing_holds("grpc");
}
