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

    let s = summary(&run_dir);
    let last = &s["final_eval"];
    assert_eq!(last["level"], 4);
    let steps = last["fallback_steps"].as_u64().expect("fallback_steps");
    assert!(steps > 0, "no fallback counted: {last}");
    // One count per level below the agent's 4; none at level 1 (the top constraint alone
    // always has its best action).
    let levels: Vec<u64> = last["fallback_levels"]
        .as_array()
        .expect("fallback_levels")
        .iter()
        .map(|l| l.as_u64().unwrap())
        .collect();
    assert_eq!(levels.len(), 3, "{last}");
    assert_eq!(levels[0], 0, "{last}");
    assert_eq!(levels.iter().sum::<u64>(), steps, "{last}");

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
        md.contains("(`side_reach`)") || md.contains("(`left_reach`)"),
        "{md}"
    );
    assert!(
        md.lines().any(|l| l.starts_with("| final_eval | 4 | ")
            && l.contains(&format!("| {steps} |"))
            && l.contains("(")),
        "{md}"
    );
}
