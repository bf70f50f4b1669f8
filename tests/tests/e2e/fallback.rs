//! Constraints that cannot all be met, end to end: `examples/point-nav-incompatible.toml` (reach
//! the right side ≻ reach the left side) through `coordinator up` on tiny budgets, its fallbacks
//! counted in the summary, located in the records and shown in the report.

use crate::harness::*;
use std::time::Duration;

#[test]
fn constraints_that_share_no_action_are_counted_as_fallbacks_where_they_happen() {
    let dir = TempDir::new("incompatible");
    let run_dir = dir.0.join("run");
    let config = psqd_tests::repo_root().join("examples/point-nav-incompatible.toml");
    // Slack this small leaves each side's indifference space its best candidates only, so that
    // the two share none wherever they pull apart, even with nets of a tiny budget.
    let sets = fault(&[
        "subtasks.1.epsilon=0.01",
        "subtasks.2.epsilon=0.01",
        "eval.random_starts=4",
    ]);
    let c = Coordinator::up(&run_dir, &["--config", config.to_str().unwrap()], &sets);
    let (ok, log) = c.finish(Duration::from_secs(300));
    assert!(ok, "the run failed:\n{}", log.join("\n"));

    let subtasks = ["obstacle", "side_reach", "left_reach", "top_reach"];
    let s = summary(&run_dir);
    let last = &s["final_eval"];
    assert_eq!(last["level"], 4);
    let steps = last["fallback_steps"].as_u64().expect("fallback_steps");
    assert!(steps > 0, "no fallback counted: {last}");
    let levels = last["fallback_levels"].as_array().expect("fallback_levels");
    let mut by_level = 0;
    for l in levels {
        let level = l["level"].as_u64().unwrap() as usize;
        assert!(
            (2..4).contains(&level),
            "acted at {level}, below the agent's 4: {l}"
        );
        assert_eq!(l["subtask"], subtasks[level - 1], "{l}");
        by_level += l["steps"].as_u64().unwrap();
    }
    assert_eq!(by_level, steps, "{last}");

    // Each fallback is in its episode's record, at a step the episode has, below its level.
    let records = jsonl(&run_dir.join("eval/final_eval.jsonl"));
    let (mut counted, mut episodes) = (0u64, 0u64);
    for r in &records {
        let Some(f) = r["fallbacks"].as_array() else {
            continue;
        };
        episodes += 1;
        for x in f {
            assert!(
                x["step"].as_u64().unwrap() < r["steps"].as_u64().unwrap(),
                "{x}"
            );
            assert!(x["level"].as_u64().unwrap() < 4, "{x}");
        }
        counted += f.len() as u64;
    }
    assert_eq!(counted, steps);
    assert_eq!(last["fallback_episodes"].as_u64(), Some(episodes));

    // The log line and the report say it too.
    assert!(
        log.iter().any(|l| l.contains("final_eval (level 4)")
            && l.contains(&format!("{steps} fallback steps"))),
        "{}",
        log.join("\n")
    );
    let md = std::fs::read_to_string(run_dir.join("report.md")).unwrap();
    assert!(md.contains("## Fallbacks"), "{md}");
    assert!(
        md.lines().any(|l| l.starts_with("| final_eval | 4 | ")
            && l.contains(&format!("| {steps} |"))
            && l.contains("(")),
        "{md}"
    );
}
