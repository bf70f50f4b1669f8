//! `coordinator up --baselines` with tiny budgets, as real processes: the PSQD run, then the
//! summed-reward and the weighted-sum SQL runs through their own phases, then all four
//! baselines evaluated on PSQD's own episodes, with their records, summary, trajectories figure
//! and the report's table.

use crate::harness::*;
use std::time::Duration;

const SUBTASKS: [&str; 3] = ["obstacle", "top_reach", "side_reach"];

/// The rows of the first markdown table after `heading` in `md`, split into trimmed cells.
fn table_after(md: &str, heading: &str) -> Vec<Vec<String>> {
    let at = md
        .find(heading)
        .unwrap_or_else(|| panic!("{heading} not in\n{md}"));
    md[at..]
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            l.trim_matches('|')
                .split('|')
                .map(|c| c.trim().to_owned())
                .collect()
        })
        .collect()
}

#[test]
fn baselines_train_and_meet_psqds_episodes() {
    let tmp = TempDir::new("baselines");
    let dir = tmp.0.join("run");
    let sets = fault(&["eval.random_starts=3", "baselines.weights=[4.0, 1.0, 0.5]"]);
    let c = Coordinator::up(&dir, &["--baselines"], &sets);
    let seen = prove_scans_see(&dir);
    let (ok, log) = c.finish(Duration::from_secs(300));
    assert!(ok, "{}", log.join("\n"));
    assert_clean(&seen);

    // The summed-reward run is a run of its own with one subtask: pretrain, its evaluation,
    // done, on the PSQD run's whole env-step budget (1500 + 2 × 400).
    let summed = dir.join("baselines/sql_summed");
    let s = summary(&summed);
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["subtasks"], serde_json::json!(["summed"]));
    assert_eq!(eval_phases(&s), ["zero_shot_eval"]);
    assert_eq!(
        s["final_eval"], s["zero_shot_eval"],
        "a run of one subtask's last evaluation is its zero-shot one"
    );
    assert_eq!(s["budgets"]["pretrain_env_steps"], 2300);
    let ck = checkpoint_of(&summed, "pretrain").expect("the summed run's checkpoint");
    psqd_learner::checkpoint::verify(&ck).unwrap();
    assert!(checkpoint_of(&summed, "adapt[2]").is_none());

    // The weighted run learns 4·obstacle + top_reach + 0.5·side_reach on the same budget.
    let weighted = dir.join("baselines/sql_weighted");
    let w = summary(&weighted);
    assert_eq!(w["completed"], true, "{w}");
    assert_eq!(w["subtasks"], serde_json::json!(["weighted"]));
    assert_eq!(w["budgets"]["pretrain_env_steps"], 2300);
    let resolved = std::fs::read_to_string(weighted.join("config.toml")).unwrap();
    let cfg: toml::Table = toml::from_str(&resolved).unwrap();
    assert_eq!(
        cfg["subtasks"][0]["reward"],
        toml::from_str::<toml::Value>("obstacle = 4.0\nside_reach = 0.5\ntop_reach = 1.0").unwrap(),
        "{resolved}"
    );
    assert!(!resolved.contains("[baselines]"), "{resolved}");

    // Every baseline met the PSQD run's final-evaluation episodes: the same starts, in order.
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("baselines/summary.json")).unwrap())
            .unwrap();
    let results = results.as_array().unwrap();
    let names: Vec<&str> = results
        .iter()
        .map(|b| b["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "sql_summed",
            "sql_weighted",
            "sql_composition",
            "lowest_alone"
        ]
    );
    assert_eq!(
        results[1]["description"],
        "SQL on 4·obstacle + 1·top_reach + 0.5·side_reach, same env-step budget"
    );
    let psqd = jsonl(&dir.join("eval/final_eval.jsonl"));
    for b in results {
        let name = b["name"].as_str().unwrap();
        assert_eval_shape(&b["eval"], &SUBTASKS, 10);
        assert_eq!(b["eval"]["level"], 3, "{name}");
        let records = jsonl(&dir.join(format!("baselines/eval/{name}.jsonl")));
        assert_eq!(records.len(), 13, "{name}: 10 fixed + 3 random starts");
        for (r, p) in records.iter().zip(&psqd) {
            assert_eq!(r["start"], p["start"], "{name}: episode {}", r["episode"]);
        }
        let violating = records
            .iter()
            .filter(|r| r["violation_steps"].as_u64().unwrap() > 0)
            .count() as u64;
        assert_eq!(b["eval"]["violation_episodes"].as_u64(), Some(violating));
    }
    let pre = checkpoint_of(&dir, "pretrain").unwrap();
    for b in &results[2..] {
        assert_eq!(
            std::path::Path::new(b["checkpoint"].as_str().unwrap()),
            pre,
            "the compositions use PSQD's pre-trained nets"
        );
    }

    // The report's table: PSQD zero-shot, PSQD adapted and each baseline, numbers as in the
    // summaries.
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    let rows = table_after(&md, "## Baselines");
    assert_eq!(rows.len(), 2 + 2 + 4, "header, rule, 6 agents:\n{md}");
    assert_eq!(rows[0][0], "agent");
    assert_eq!(rows[0].len(), 5 + SUBTASKS.len());
    let psqd_summary = summary(&dir);
    let expect = [
        ("PSQD zero-shot", &psqd_summary["zero_shot_eval"]),
        ("PSQD adapted", &psqd_summary["final_eval"]),
        ("sql_summed", &results[0]["eval"]),
        ("sql_weighted", &results[1]["eval"]),
        ("sql_composition", &results[2]["eval"]),
        ("lowest_alone", &results[3]["eval"]),
    ];
    for (row, (agent, e)) in rows[2..].iter().zip(expect) {
        assert!(row[0].starts_with(agent), "{row:?}");
        assert_eq!(row.len(), rows[0].len(), "{row:?}");
        assert_eq!(row[1], e["episodes"].to_string());
        assert_eq!(row[2], e["violation_episodes"].to_string());
        assert_eq!(row[4], e["success_episodes"].to_string());
        for (i, s) in SUBTASKS.iter().enumerate() {
            let v: f64 = row[5 + i].parse().unwrap();
            assert!(
                (v - e["returns"][s].as_f64().unwrap()).abs() < 0.006,
                "{row:?}"
            );
        }
    }
    assert!(md.contains("](baselines/trajectories.png)"), "{md}");
    let png = std::fs::read(dir.join("baselines/trajectories.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    // Other weights are refused rather than the trained run reused, and nothing is lost;
    // the same weights reuse both trained runs.
    let before = std::fs::read(dir.join("baselines/summary.json")).unwrap();
    let again = |weights: &str| {
        std::process::Command::new(bin("coordinator"))
            .args([
                "baselines",
                "--progress",
                "off",
                "--weights",
                weights,
                "--run-dir",
            ])
            .arg(&dir)
            .output()
            .unwrap()
    };
    let out = again("2,1,1");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("was trained on another reward") && err.contains("2·obstacle"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(dir.join("baselines/summary.json")).unwrap(),
        before
    );
    let out = again("4,1,0.5");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert_eq!(
        err.matches("is complete; reusing its nets").count(),
        2,
        "{err}"
    );
    let bad = again("1,1");
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("2 weights for 3 subtasks"),
        "{err}"
    );
}
