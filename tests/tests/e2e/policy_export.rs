//! A trained policy leaves its run: `coordinator export` writes the arbiter to a safetensors
//! file that the Python example (`docs/examples/psqd_policy.py`, safetensors + NumPy) reads and
//! agrees with to 1e-5, and `actor rollout --policy` acts with the run's evaluated agents and
//! replays the evaluation's episodes step for step.

use crate::harness::*;
use psqd_core::export::{PolicyExport, decode};
use psqd_core::nn::MlpCache;
use psqd_core::priority::{cap_at, priority_mask};
use std::path::Path;
use std::process::{Command, Output};

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn read_policy(path: &Path) -> PolicyExport {
    decode(&std::fs::read(path).unwrap()).unwrap()
}

/// `Q_i(s, a)` of every subtask of `p` at `state` for every action, by psqd's own nets.
fn q_values(p: &PolicyExport, state: &[f32], actions: &[[f32; 2]]) -> Vec<Vec<f32>> {
    let mut rows = Vec::new();
    for a in actions {
        rows.extend_from_slice(state);
        rows.extend_from_slice(a);
    }
    let mut cache = MlpCache::default();
    p.recipe
        .subtasks
        .iter()
        .map(|s| {
            let net = p.snapshot.get(&format!("q/{s}")).unwrap();
            net.forward(&rows, actions.len(), &mut cache).to_vec()
        })
        .collect()
}

/// Called by the shared-memory full-run test with its finished run directory.
pub fn the_trained_policy_leaves_its_run(dir: &Path, python: &str) {
    let file = dir.join("exported.safetensors");
    let out = run(Command::new(bin("coordinator"))
        .args(["export", "--run-dir"])
        .arg(dir)
        .arg("--out")
        .arg(&file));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("level 3"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let p = read_policy(&file);
    assert_eq!(p.recipe.subtasks, ["obstacle", "top_reach", "side_reach"]);
    assert_eq!(p.phase, "adapt[3]");
    let ck =
        psqd_learner::checkpoint::read_weights(&checkpoint_of(dir, "adapt[3]").unwrap()).unwrap();
    for (name, net) in &p.snapshot.nets {
        assert_eq!(Some(net), ck.get(name), "{name} is the checkpoint's net");
        assert_eq!(
            p.snapshot.ceiling(name),
            ck.ceiling(name),
            "{name}'s ceiling"
        );
    }
    // The obstacle's rewards are at most 0, so is its ceiling (γ < 1, the `grid` estimator).
    let top = p.snapshot.ceiling("q/obstacle");
    assert!((-1e-3..=0.0).contains(&top), "obstacle's ceiling {top}");
    // The agent the final evaluation used, kept in the run directory, is the same policy.
    assert_eq!(
        read_policy(&dir.join("policy").join("final_eval.safetensors")),
        p
    );

    // Python, from the file alone, agrees with psqd on Q and on the allowed set.
    let states: Vec<Vec<f32>> = psqd_actors::env::point_nav::FIXED_STARTS
        .iter()
        .map(|s| s.to_vec())
        .chain([vec![0.0, -8.0], vec![-4.0, -5.0], vec![6.0, 6.0]])
        .collect();
    let mut actions = Vec::new();
    for i in 0..11 {
        for j in 0..11 {
            actions.push([-1.0 + 0.2 * i as f32, -1.0 + 0.2 * j as f32]);
        }
    }
    let query = dir.join("query.json");
    std::fs::write(
        &query,
        serde_json::json!({"states": states, "actions": actions}).to_string(),
    )
    .unwrap();
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/examples/psqd_policy.py"
    );
    let out = run(Command::new(python)
        .arg(script)
        .arg(&file)
        .arg("--query")
        .arg(&query));
    let answer: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(answer.len(), states.len());
    let mut worst = 0.0f64;
    let mut allowed_somewhere = 0;
    for (s, a) in states.iter().zip(&answer) {
        let q = q_values(&p, s, &actions);
        for (i, name) in p.recipe.subtasks.iter().enumerate() {
            let py = a["q"][name].as_array().unwrap();
            assert_eq!(py.len(), actions.len());
            for (r, v) in q[i].iter().zip(py) {
                let r = f64::from(*r);
                let err = (r - v.as_f64().unwrap()).abs() / r.abs().max(1.0);
                worst = worst.max(err);
            }
        }
        // The masks read each constraint's Q capped at its ceiling.
        let q: Vec<Vec<f32>> = q
            .into_iter()
            .zip(&p.recipe.subtasks)
            .map(|(mut q, s)| {
                cap_at(&mut q, p.snapshot.ceiling(&format!("q/{s}")));
                q
            })
            .collect();
        let mut allowed = vec![false; actions.len()];
        let level = priority_mask(&q[..2], &p.recipe.eps, &mut allowed) + 1;
        assert_eq!(a["level"].as_u64(), Some(level as u64), "state {s:?}");
        let py: Vec<bool> = serde_json::from_value(a["allowed"].clone()).unwrap();
        for (j, (r, py)) in allowed.iter().zip(&py).enumerate() {
            if r != py {
                // Only an action within rounding of a threshold may fall on either side.
                let near = (0..2).any(|i| {
                    let best = q[i].iter().copied().fold(f32::MIN, f32::max);
                    (q[i][j] - (best - p.recipe.eps[i])).abs() < 1e-4
                });
                assert!(
                    near,
                    "state {s:?}, action {:?}: psqd {r}, Python {py}",
                    actions[j]
                );
            }
        }
        allowed_somewhere += allowed.iter().filter(|&&ok| ok).count();
    }
    assert!(
        worst <= 1e-5,
        "Python's Q is {worst:e} (relative) from psqd's"
    );
    assert!(allowed_somewhere > 0);

    // `actor rollout --policy` replays evaluation episodes: a fixed start of the final
    // evaluation, and a random start of the level-2 evaluation.
    for (phase, level, episode) in [("final_eval", None, 0usize), ("eval[2]", Some(2), 11)] {
        let rec = &jsonl(&dir.join("eval").join(format!("{phase}.jsonl")))[episode];
        let start: Vec<String> = rec["start"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.to_string())
            .collect();
        let mut cmd = Command::new(bin("actor"));
        cmd.args(["rollout", "--policy"])
            .arg(dir)
            .arg(format!("--start={}", start.join(",")))
            .args(["--episode", &episode.to_string()]);
        if let Some(k) = level {
            cmd.args(["--level", &k.to_string()]);
        }
        let out = run(&mut cmd);
        let steps: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let states = rec["states"].as_array().unwrap();
        assert_eq!(steps.len(), states.len() - 1, "{phase} episode {episode}");
        for (t, line) in steps.iter().enumerate() {
            assert_eq!(
                line["obs"],
                states[t + 1],
                "{phase} episode {episode}, step {}",
                t + 1
            );
        }
    }

    // Bad requests say what is wrong.
    let out = Command::new(bin("actor"))
        .args(["rollout", "--policy"])
        .arg(&file)
        .args(["--level", "5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--level 5") && err.contains("levels 1..=3"),
        "{err}"
    );
    let out = Command::new(bin("coordinator"))
        .args(["export", "--level", "0", "--run-dir"])
        .arg(dir)
        .arg("--out")
        .arg(dir.join("x.safetensors"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("levels 1..=3"));
    assert!(!dir.join("x.safetensors").exists());
}
