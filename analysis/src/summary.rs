//! A finished run's `summary.json` as its readers use it: whether the run completed, and
//! evaluations as a markdown table (the report's, the baselines' and the sweeps').

use crate::eval::EvalResult;
use psqd_run::RunDir;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::Path;

/// A markdown table of evaluations, one row each: the leading columns `lead` (each row brings
/// its cells), then the episodes, violation episodes, violation steps, success episodes and
/// each subtask's mean return.
pub fn eval_table(
    subtasks: &[String],
    lead: &[&str],
    rows: &[(Vec<String>, &EvalResult)],
) -> String {
    let mut md = String::new();
    let mut header = String::from("|");
    for c in lead.iter().chain(&[
        "episodes",
        "violation episodes",
        "violation steps",
        "success episodes",
    ]) {
        let _ = write!(header, " {c} |");
    }
    for s in subtasks {
        let _ = write!(header, " {s} return |");
    }
    let columns = lead.len() + 4 + subtasks.len();
    let _ = writeln!(md, "{header}\n|{}", "---|".repeat(columns));
    for (cells, e) in rows {
        let _ = write!(md, "|");
        for c in cells {
            let _ = write!(md, " {c} |");
        }
        let _ = write!(
            md,
            " {} | {} | {} | {} |",
            e.episodes, e.violation_episodes, e.violation_steps, e.success_episodes
        );
        for (_, v) in &e.returns.0 {
            let _ = write!(md, " {v:.2} |");
        }
        let _ = writeln!(md);
    }
    md
}

/// Whether the run in `dir` completed (its `summary.json` says so).
pub fn is_complete(dir: &Path) -> bool {
    std::fs::read(RunDir::new(dir).summary())
        .ok()
        .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
        .is_some_and(|v| v["completed"] == true)
}
