//! `coordinator up` with tiny budgets, as real processes: complete runs over shared memory and
//! over gRPC, the status API during a run (our CLI and a stock client through reflection),
//! recovery from `kill -9` of an actor and of the learner, and a bad config that starts nothing.
//! Every run must leave no process and no shared-memory file behind (checked by scans that first
//! see the live run).

use crate::harness::*;
use std::process::Command;
use std::time::Duration;

const SUBTASKS: [&str; 3] = ["obstacle", "top_reach", "side_reach"];

/// The key paths of a JSON value: `a.b` for a nested key, `a[]` for an array's elements.
fn key_paths(v: &serde_json::Value, prefix: &str, out: &mut std::collections::BTreeSet<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let path = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                out.insert(path.clone());
                key_paths(x, &path, out);
            }
        }
        serde_json::Value::Array(a) => {
            for x in a {
                key_paths(x, &format!("{prefix}[]"), out);
            }
        }
        _ => {}
    }
}

/// `summary.json` has exactly the keys the code before the run-contract crate wrote
/// (`tests/fixtures/summary_keys.txt`): outside readers rely on them.
fn assert_summary_keys(s: &serde_json::Value) {
    let want: std::collections::BTreeSet<String> = include_str!("../../fixtures/summary_keys.txt")
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(str::to_owned)
        .collect();
    let mut got = std::collections::BTreeSet::new();
    key_paths(s, "", &mut got);
    let missing: Vec<_> = want.difference(&got).collect();
    let extra: Vec<_> = got.difference(&want).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "summary.json keys changed: missing {missing:?}, new {extra:?}"
    );
}

fn assert_complete_run(dir: &std::path::Path) {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(dir).unwrap().permissions().mode() & 0o777;
    assert_eq!(
        mode, 0o700,
        "the run directory it created is its owner's alone: {mode:o}"
    );
    let s = summary(dir);
    assert_eq!(s["completed"], true, "{s}");
    assert_summary_keys(&s);
    assert!(s["wall_seconds"].as_f64().unwrap() > 0.0);
    assert_eval_shape(&s["zero_shot_eval"], &SUBTASKS, 10);
    assert_eval_shape(&s["final_eval"], &SUBTASKS, 10);
    assert_eq!(eval_phases(&s), ["zero_shot_eval", "eval[2]", "final_eval"]);
    for ck in ["pretrain", "adapt[2]", "adapt[3]"] {
        let path = checkpoint_of(dir, ck).unwrap_or_else(|| panic!("no checkpoint {ck}"));
        let state = psqd_learner::checkpoint::verify(&path).unwrap();
        // The report's "Phases" table shows what the learner took in: its checkpoint's count
        // and its own "phase finished" line, also in `adapt[3]`, where only the lowest level
        // trains and the largest per-subtask count stands still.
        let taken = learner_phase_transitions(dir, ck);
        assert_eq!(report_env_steps(dir, ck), taken, "{ck}");
        assert_eq!(state.phase_env_steps, taken, "{ck}");
    }
    assert!(dir.join("report.md").is_file() && dir.join("config.toml").is_file());
    let metrics = metrics_of(dir);
    assert!(!metrics.is_empty());
    // The actors' training returns are in the status lines, one per subtask.
    let returns_of_every_subtask = |a: &serde_json::Value| {
        a["recent_returns"]
            .as_array()
            .is_some_and(|r| r.len() == SUBTASKS.len())
    };
    assert!(
        metrics.iter().any(|l| l["actors"]
            .as_array()
            .is_some_and(|actors| actors.iter().any(returns_of_every_subtask))),
        "no status line carries an actor's recent returns"
    );
    assert_figures(dir);
}

/// The figures of a finished run (or of `coordinator eval`'s output) are PNGs of a sensible
/// size that are not one flat colour, and `report.md` embeds them.
fn assert_figures(dir: &std::path::Path) {
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(md.contains("## Figures"), "{md}");
    assert!(!md.contains("Not drawn"), "{md}");
    for file in [
        "trajectories.png",
        "learning_curves.png",
        "q_-2_0.png",
        "q_0_-9.png",
        "q_2.95_-3.6_pretrain.png",
    ] {
        let path = dir.join("plots").join(file);
        let (w, h, colours) = png_summary(&path);
        assert!(w >= 600 && h >= 400, "{}: {w}×{h}", path.display());
        assert!(colours >= 20, "{}: {colours} colours", path.display());
        assert!(
            md.contains(&format!("](plots/{file})")),
            "{file} not in\n{md}"
        );
    }
}

/// Width, height and the number of distinct colours of the PNG at `path`.
fn png_summary(path: &std::path::Path) -> (u32, u32, usize) {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .unwrap_or_else(|e| panic!("{} is not a PNG: {e}", path.display()));
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let mut px: Vec<&[u8]> = buf[..info.buffer_size()]
        .chunks(info.color_type.samples())
        .collect();
    px.sort_unstable();
    px.dedup();
    (info.width, info.height, px.len())
}

/// The metrics lines of a run, read as a reader must (a torn last line skipped).
fn metrics_of(dir: &std::path::Path) -> Vec<serde_json::Value> {
    psqd_run::metrics::read(&dir.join("metrics.jsonl")).unwrap()
}

#[test]
fn full_run_over_shared_memory_with_two_actors_and_status_queries() {
    // Before the run starts: making the stock client's environment may take a while.
    let python = python_env();
    let tmp = TempDir::new("shm");
    let dir = tmp.0.join("run");
    let mut c = Coordinator::up(&dir, &["--actors", "2", "--transport", "shm"], &tiny(&[]));
    let seen = prove_scans_see(&dir);
    // Our CLI, while the run trains.
    c.wait_for(|l| l.contains("pretrain"), Duration::from_secs(60));
    let out = Command::new(bin("coordinator"))
        .args(["status", "--json", "--addr", &c.addr])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let st: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(st["subtasks"].as_array().unwrap().len(), 3);
    assert_eq!(st["subtasks"][0]["name"], "obstacle");
    assert!(st["run_id"].as_str().unwrap().starts_with('r'));
    let table = Command::new(bin("coordinator"))
        .args(["status", "--addr", &c.addr])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&table.stdout).contains("top_reach"));
    // A stock client: Python grpcio resolving the service through server reflection.
    let reply = stock_client_get_status(&python, &c.addr);
    assert!(
        reply.contains("runId") || reply.contains("run_id"),
        "{reply}"
    );
    assert!(reply.contains("obstacle"), "{reply}");
    // Prometheus scrapes the run while it trains.
    let (status, text) = scrape_metrics(&dir);
    assert_eq!(status, "HTTP/1.1 200 OK", "{text}");
    for series in [
        "psqd_run_info{",
        "psqd_subtask_updates_total{subtask=\"obstacle\"",
        "psqd_subtask_env_steps_total{",
        "psqd_weights_version ",
        "psqd_actor_weights_lag{actor=",
        "psqd_transport_rejected_batches_total 0",
    ] {
        assert!(text.contains(series), "{series} missing from\n{text}");
    }
    // And the evaluations, once there is one.
    c.wait_for(
        |l| l.starts_with("psqd: zero_shot_eval"),
        Duration::from_secs(120),
    );
    let (_, text) = scrape_metrics(&dir);
    assert!(
        text.contains("psqd_eval_violation_episodes{phase=\"zero_shot_eval\"}")
            && text.contains("psqd_eval_return{phase=\"zero_shot_eval\",subtask=\"side_reach\"}"),
        "{text}"
    );
    let (ok, log) = c.finish(Duration::from_secs(240));
    assert!(ok, "{}", log.join("\n"));
    assert_complete_run(&dir);
    assert_clean(&seen);
    reevaluating_a_finished_run_replays_its_episodes(&dir);
    crate::policy_export::the_trained_policy_leaves_its_run(&dir, &python);
    crate::epsilon::choosing_epsilon_reads_the_pretrained_nets(&dir);
    crate::serve::the_trained_policy_is_served(&dir, &python);
}

fn eval_cmd(args: &[&str]) -> std::process::Output {
    Command::new(bin("coordinator"))
        .arg("eval")
        .args(args)
        .output()
        .unwrap()
}

/// Every evaluated episode is on record, and `coordinator eval` re-runs a finished run's
/// evaluations from its checkpoints: with the run's own options it reproduces each record
/// exactly; with others it writes beside the run's results, never over them.
fn reevaluating_a_finished_run_replays_its_episodes(dir: &std::path::Path) {
    let d = dir.to_str().unwrap();
    let phases = ["zero_shot_eval", "eval[2]", "final_eval"];
    let s = summary(dir);
    for (i, phase) in phases.iter().enumerate() {
        let records = jsonl(&dir.join("eval").join(format!("{phase}.jsonl")));
        // 10 fixed + 2 random starts (the tiny config).
        assert_eq!(records.len(), 12, "{phase}");
        let e = &s["evals"][i];
        let violating = records
            .iter()
            .filter(|r| r["violation_steps"].as_u64().unwrap() > 0)
            .count() as u64;
        assert_eq!(e["violation_episodes"].as_u64(), Some(violating), "{phase}");
        let succeeded = records.iter().filter(|r| r["success"] == true).count() as u64;
        assert_eq!(e["success_episodes"].as_u64(), Some(succeeded), "{phase}");
        for r in &records {
            let steps = r["steps"].as_u64().unwrap() as usize;
            assert_eq!(r["actions"].as_array().unwrap().len(), steps);
            assert_eq!(r["states"].as_array().unwrap().len(), steps + 1);
        }
    }

    let same = dir.join("same");
    let out = eval_cmd(&["--run-dir", d, "--out", same.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for phase in phases {
        let file = format!("{phase}.jsonl");
        assert_eq!(
            jsonl(&same.join("eval").join(&file)),
            jsonl(&dir.join("eval").join(&file)),
            "{phase}: a re-evaluation with the run's options replays every episode"
        );
    }
    assert!(same.join("summary.json").is_file() && same.join("report.md").is_file());
    // `coordinator eval` redraws the figures into its output.
    assert_figures(&same);

    let before = std::fs::read(dir.join("summary.json")).unwrap();
    let out = eval_cmd(&[
        "--run-dir",
        d,
        "--episodes",
        "3",
        "--seed",
        "9",
        "--level",
        "2",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let other = dir.join("reeval").join("seed9-episodes3-level2");
    let records = jsonl(&other.join("eval").join("eval[2].jsonl"));
    assert_eq!(records.len(), 13, "10 fixed + 3 random starts");
    assert!(records.iter().all(|r| r["level"] == 2));
    assert!(!other.join("eval").join("final_eval.jsonl").exists());
    assert_eq!(std::fs::read(dir.join("summary.json")).unwrap(), before);

    let out = eval_cmd(&["--run-dir", d, "--level", "7"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--level 7") && err.contains("2..=3"), "{err}");
    let out = eval_cmd(&["--run-dir", dir.join("nope").to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a run directory"));
}

/// GetStatus through reflection with Python's grpcio, the way a stock client does it.
fn stock_client_get_status(python: &str, addr: &str) -> String {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../bench/grpc_reflection_client.py"
    );
    let out = Command::new(python)
        .arg(script)
        .arg(addr)
        .output()
        .unwrap_or_else(|e| panic!("the stock-client check cannot run {python}: {e}"));
    assert!(
        out.status.code() != Some(3),
        "the stock-client check needs grpcio in {python}: {}",
        String::from_utf8_lossy(&out.stderr).trim()
    );
    assert!(
        out.status.success(),
        "stock client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Over gRPC, with the learner advertising a host of its own (the port: the one it bound), which
/// the actors reach it at.
#[test]
fn full_run_over_grpc_on_loopback() {
    let tmp = TempDir::new("grpc");
    let dir = tmp.0.join("run");
    let c = Coordinator::up(
        &dir,
        &["--actors", "2", "--transport", "grpc"],
        &tiny(&["learner_advertise=\"127.0.0.1\""]),
    );
    let seen = prove_scans_see(&dir);
    let (ok, log) = c.finish(Duration::from_secs(240));
    assert!(ok, "{}", log.join("\n"));
    assert_complete_run(&dir);
    assert_clean(&seen);
}

/// The arm's run config (`deploy/planar-arm.toml`, ASVGD) at tiny budgets: every phase, with
/// its own ten fixed starts, success counts, checkpoints, records and pictures.
#[test]
fn full_arm_run_over_shared_memory() {
    let tmp = TempDir::new("arm");
    let dir = tmp.0.join("run");
    let c = arm_up(&dir, &["budgets.adapt_env_steps=500"]);
    let seen = prove_scans_see(&dir);
    let (ok, log) = c.finish(Duration::from_secs(240));
    assert!(ok, "{}", log.join("\n"));
    let s = summary(&dir);
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(s["env"], "planar-arm");
    assert_eq!(eval_phases(&s), ["zero_shot_eval", "final_eval"]);
    for e in [&s["zero_shot_eval"], &s["final_eval"]] {
        assert_eval_shape(e, &["avoid", "reach"], 10);
        assert_eq!(e["episodes"], 12, "{e}");
        assert!(e["success_episodes"].as_u64().unwrap() <= 12, "{e}");
        let starts: Vec<&serde_json::Value> = e["fixed_starts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| &f["start"])
            .collect();
        assert_eq!(
            starts[0].as_array().unwrap().len(),
            6,
            "angles and velocities"
        );
    }
    for ck in ["pretrain", "adapt[2]"] {
        let path = checkpoint_of(&dir, ck).unwrap_or_else(|| panic!("no checkpoint {ck}"));
        psqd_learner::checkpoint::verify(&path).unwrap();
    }
    // `avoid` adapts under a wider slack than the agent's: the learner trained under it, and
    // the evaluated and exported agent keeps `epsilon`.
    assert_eq!(s["epsilon"], serde_json::json!([1.0]), "{s}");
    assert_eq!(s["adapt_epsilon"], serde_json::json!([1.5]), "{s}");
    let learner_log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert!(
        learner_log.contains("adapt_epsilon=Some(1.5)"),
        "{learner_log}"
    );
    for phase in ["zero_shot_eval", "final_eval"] {
        let file = dir.join(format!("policy/{phase}.safetensors"));
        let policy = psqd_core::export::decode(&std::fs::read(&file).unwrap()).unwrap();
        assert_eq!(policy.recipe.eps, [1.0], "{}", file.display());
    }
    // The config refines `avoid` during adaptation: on the replay before the filter, which
    // the adaptation checkpoint holds next to the filtered one, both grown by adaptation.
    let read =
        |ck: &str| psqd_learner::checkpoint::read(&checkpoint_of(&dir, ck).unwrap()).unwrap();
    let (pre, adapt) = (read("pretrain"), read("adapt[2]"));
    let unfiltered = adapt
        .unfiltered_replay
        .as_ref()
        .expect("a refining adaptation keeps the unfiltered replay");
    assert!(
        unfiltered.len() >= pre.replay.len() + adapt.state.phase_env_steps as usize,
        "{} < {} + {}",
        unfiltered.len(),
        pre.replay.len(),
        adapt.state.phase_env_steps
    );
    assert!(adapt.replay.len() <= unfiltered.len());
    assert!(adapt.replay.len() >= adapt.state.phase_env_steps as usize);
    for phase in ["zero_shot_eval", "final_eval"] {
        let path = psqd_analysis::eval::records_path(&dir, phase);
        assert_eq!(jsonl(&path).len(), 12, "{}", path.display());
    }
    assert!(dir.join("plots/arm_poses.png").is_file());
    assert!(report_env_steps(&dir, "pretrain") >= 1500);
    assert!(report_env_steps(&dir, "adapt[2]") >= 500);
    assert_clean(&seen);
}

/// Offline adaptation of the arm: `reach` adapts from the retained replay only, and the
/// report's "Phases" table shows that adaptation took no env steps. Pre-training's episodes
/// after the warm-up are the zero-shot agent's (`budgets.pretrain_arbiter_share = 1`), and the
/// actors count them.
#[test]
fn offline_arm_adaptation_takes_no_env_steps() {
    let tmp = TempDir::new("arm-offline");
    let dir = tmp.0.join("run");
    let c = arm_up(
        &dir,
        &[
            "budgets.adapt_offline=true",
            "budgets.adapt_gradient_steps=300",
            "budgets.pretrain_arbiter_share=1.0",
        ],
    );
    let (ok, log) = c.finish(Duration::from_secs(240));
    assert!(ok, "{}", log.join("\n"));
    let s = summary(&dir);
    assert_eq!(s["completed"], true, "{s}");
    assert_eq!(eval_phases(&s), ["zero_shot_eval", "final_eval"]);
    assert!(report_env_steps(&dir, "pretrain") >= 1500);
    assert_eq!(report_env_steps(&dir, "adapt[2]"), 0);
    // Offline, the constraints stay frozen: no unfiltered replay is kept for them.
    let adapt = psqd_learner::checkpoint::read(&checkpoint_of(&dir, "adapt[2]").unwrap()).unwrap();
    assert!(adapt.unfiltered_replay.is_none());
    let arbiter_episodes: u64 = (0..2)
        .map(|i| {
            let path = dir.join(format!("logs/actor-{i}.log"));
            let log = std::fs::read_to_string(&path).unwrap();
            let line = log
                .lines()
                .find(|l| l.contains("actor stopped"))
                .unwrap_or_else(|| panic!("{} never says it stopped:\n{log}", path.display()));
            let count = line
                .split_once("pretrain_arbiter_episodes=")
                .unwrap_or_else(|| panic!("no arbiter episodes in: {line}"))
                .1;
            count
                .split_whitespace()
                .next()
                .unwrap()
                .parse::<u64>()
                .unwrap()
        })
        .sum();
    assert!(
        arbiter_episodes > 0,
        "no pre-training episode was the arbiter's"
    );
}

/// `coordinator up` of the arm's run config at tiny budgets (1,500 pre-training steps) and `sets`.
fn arm_up(dir: &std::path::Path, sets: &[&str]) -> Coordinator {
    let config = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/planar-arm.toml");
    let mut all = vec!["budgets.pretrain_env_steps=1500"];
    all.extend_from_slice(sets);
    Coordinator::up(dir, &["--config", config.to_str().unwrap()], &tiny(&all))
}

/// The transitions the learner says it took in during `phase` (its "phase finished" line).
fn learner_phase_transitions(dir: &std::path::Path, phase: &str) -> u64 {
    let log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    let field = |line: &str, key: &str| -> Option<String> {
        let rest = line.split_once(&format!(" {key}="))?.1;
        let value = rest.split_whitespace().next()?;
        Some(value.trim_matches('"').to_owned())
    };
    log.lines()
        .filter(|l| l.contains("phase finished"))
        .filter(|l| field(l, "phase").as_deref() == Some(phase))
        .filter_map(|l| field(l, "transitions")?.parse().ok())
        .next_back()
        .unwrap_or_else(|| panic!("the learner never finished {phase}:\n{log}"))
}

/// The env steps of `phase` in the "Phases" table of the run's `report.md`.
fn report_env_steps(dir: &std::path::Path, phase: &str) -> u64 {
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    let start = md
        .find("## Phases")
        .unwrap_or_else(|| panic!("no Phases table:\n{md}"));
    md[start..]
        .lines()
        .find_map(|l| {
            let cells: Vec<&str> = l.split('|').map(str::trim).collect();
            (cells.len() > 3 && cells[1] == phase).then(|| cells[2].parse().unwrap())
        })
        .unwrap_or_else(|| panic!("no row for {phase} in:\n{}", &md[start..]))
}

#[test]
fn killed_actor_is_restarted_and_the_run_completes() {
    let tmp = TempDir::new("kill-actor");
    let dir = tmp.0.join("run");
    let mut c = Coordinator::up(
        &dir,
        &["--actors", "2"],
        &fault(&["budgets.pretrain_env_steps=6000"]),
    );
    let line = c.wait_for(
        |l| l.contains("started") && l.contains("actor 1"),
        Duration::from_secs(30),
    );
    let pid = pid_of(&line);
    let seen = prove_scans_see(&dir);
    c.wait_for(
        |l| l.contains("env") && l.contains("steps") && !l.contains("env        0"),
        Duration::from_secs(60),
    );
    signal(pid, libc::SIGKILL);
    c.wait_for(|l| l.contains("actor restarted"), Duration::from_secs(30));
    let (ok, log) = c.finish(Duration::from_secs(240));
    assert!(ok, "{}", log.join("\n"));
    assert_complete_run(&dir);
    assert_clean(&seen);
}

#[test]
fn killed_learner_resumes_from_its_checkpoint_and_the_run_completes() {
    let tmp = TempDir::new("kill-learner");
    let dir = tmp.0.join("run");
    let mut c = Coordinator::up(
        &dir,
        &["--actors", "2"],
        &fault(&["budgets.pretrain_env_steps=8000"]),
    );
    let line = c.wait_for(
        |l| l.contains("started") && l.contains("role=learner"),
        Duration::from_secs(30),
    );
    let pid = pid_of(&line);
    let seen = prove_scans_see(&dir);
    // Let it write a periodic checkpoint first.
    wait_until("a checkpoint", Duration::from_secs(60), || {
        dir.join("checkpoints/LATEST").exists()
    });
    signal(pid, libc::SIGKILL);
    c.wait_for(
        |l| l.contains("learner restarted from the latest checkpoint"),
        Duration::from_secs(30),
    );
    let (ok, log) = c.finish(Duration::from_secs(240));
    assert!(ok, "{}", log.join("\n"));
    let learner_log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert!(learner_log.contains("learner resumed"), "{learner_log}");
    assert_complete_run(&dir);
    assert_clean(&seen);
}

#[test]
fn invalid_config_names_the_key_and_starts_nothing() {
    let tmp = TempDir::new("bad-config");
    let cfg = tmp.0.join("bad.toml");
    std::fs::write(
        &cfg,
        "env = \"point-nav\"\n[budgets]\npretrain_env_stepz = 5\n",
    )
    .unwrap();
    let dir = tmp.0.join("run");
    let out = Command::new(bin("coordinator"))
        .args(["up", "--config"])
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&dir)
        .args(["--listen", "127.0.0.1:0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("pretrain_env_stepz"), "{err}");
    assert!(
        !dir.exists(),
        "nothing may be started or written for a bad config"
    );
    let out = Command::new(bin("coordinator"))
        .args([
            "up",
            "--set",
            "subtasks=[]",
            "--listen",
            "127.0.0.1:0",
            "--run-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("subtasks"));
    assert!(!dir.exists());
}

#[test]
fn sigint_checkpoints_and_exits_zero_and_resume_completes_the_run() {
    let tmp = TempDir::new("resume");
    let dir = tmp.0.join("run");
    // Pre-training that the stop lands in however fast the machine; the resume then asks
    // for a few thousand steps beyond where the stop left it.
    let mut c = Coordinator::up(
        &dir,
        &["--actors", "2"],
        &fault(&["budgets.pretrain_env_steps=400000"]),
    );
    let seen = prove_scans_see(&dir);
    c.wait_for(
        |l| l.contains("pretrain") && l.contains("env") && !l.contains("env        0"),
        Duration::from_secs(60),
    );
    signal(c.child.id(), libc::SIGINT);
    let (ok, log) = c.finish(Duration::from_secs(60));
    assert!(
        ok,
        "Ctrl-C must exit 0 after checkpointing:\n{}",
        log.join("\n")
    );
    assert!(
        log.iter().any(|l| l.contains("--resume")),
        "{}",
        log.join("\n")
    );
    let interrupted = checkpoint_of(&dir, "interrupted").expect("an interrupted checkpoint");
    let stopped_at = psqd_learner::checkpoint::verify(&interrupted)
        .unwrap()
        .phase_env_steps;
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("run_state.json")).unwrap()).unwrap();
    assert_eq!(state["phase"], "pretrain", "stopped mid pre-training");
    assert_eq!(summary(&dir)["completed"], false);
    assert_clean(&seen);

    let c = resume(
        &dir,
        &[format!("budgets.pretrain_env_steps={}", stopped_at + 4000)],
    );
    let seen = prove_scans_see(&dir);
    let (ok, log) = c.finish(Duration::from_secs(240));
    assert!(ok, "{}", log.join("\n"));
    let learner_log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert!(learner_log.contains("learner resumed"), "{learner_log}");
    let pretrain = checkpoint_of(&dir, "pretrain").expect("a pretrain checkpoint");
    assert!(
        psqd_learner::checkpoint::verify(&pretrain)
            .unwrap()
            .phase_env_steps
            >= stopped_at + 4000,
        "the resumed pre-training did not go on from where it stopped"
    );
    assert_complete_run(&dir);
    assert_clean(&seen);
}

/// `up --print-config` shows what a run would use — `--seed`, `--set` by a subtask's name or
/// index — and starts and writes nothing.
#[test]
fn print_config_resolves_flags_and_overrides_without_starting_anything() {
    let dir = std::env::temp_dir().join(format!("psqd-print-config-{}", std::process::id()));
    let out = Command::new(bin("coordinator"))
        .args(["up", "--print-config", "--seed", "7", "--transport", "grpc"])
        .args(["--run-dir", dir.to_str().unwrap()])
        .args(["--set", "subtasks.obstacle.epsilon=0.75"])
        .args(["--set", "subtasks.1.value_estimator=expected"])
        .output()
        .expect("coordinator runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cfg: toml::Value =
        toml::from_str(&String::from_utf8_lossy(&out.stdout)).expect("--print-config prints TOML");
    assert_eq!(cfg["seed"].as_integer(), Some(7));
    assert_eq!(cfg["transport"].as_str(), Some("grpc"));
    let subtasks = cfg["subtasks"].as_array().unwrap();
    assert_eq!(subtasks[0]["epsilon"].as_float(), Some(0.75));
    assert_eq!(
        subtasks[0]["value_estimator"].as_str(),
        Some("max"),
        "the default's"
    );
    assert_eq!(
        subtasks[1]["epsilon"].as_float(),
        Some(1.5),
        "the default's"
    );
    assert_eq!(subtasks[1]["value_estimator"].as_str(), Some("expected"));
    assert!(subtasks[2].get("value_estimator").is_none());
    assert!(!dir.exists(), "--print-config created {}", dir.display());
    // A bad override names its key, and nothing starts either.
    let out = Command::new(bin("coordinator"))
        .args(["up", "--print-config", "--set", "subtasks.fly.epsilon=1"])
        .output()
        .expect("coordinator runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("subtasks.fly.epsilon"),
        "{err}"
    );
    // `--help` lists the choices of the enum flags.
    let help = Command::new(bin("coordinator"))
        .args(["up", "--help"])
        .output()
        .expect("coordinator runs");
    let help = String::from_utf8_lossy(&help.stdout);
    for choice in [
        "shm",
        "grpc",
        "auto",
        "terminal",
        "lines",
        "off",
        "--seed",
        "--print-config",
    ] {
        assert!(help.contains(choice), "--help lacks {choice}:\n{help}");
    }
}

/// Two runs side by side on one machine, each on a port of its own (`--listen 127.0.0.1:0`),
/// each found by `coordinator status --run-dir` through the `endpoint.json` it wrote; `status
/// --watch` streams one of them.
#[test]
fn two_runs_side_by_side_are_each_found_by_their_run_directory() {
    let tmp = TempDir::new("side-by-side");
    let sets = fault(&[]);
    let dirs = [tmp.0.join("a"), tmp.0.join("b")];
    let mut runs: Vec<Coordinator> = dirs
        .iter()
        .map(|d| Coordinator::up(d, &["--actors", "1"], &sets))
        .collect();
    assert_ne!(runs[0].addr, runs[1].addr);
    let mut ids = Vec::new();
    for (c, d) in runs.iter_mut().zip(&dirs) {
        c.wait_for(|l| l.contains("pretrain"), Duration::from_secs(60));
        let endpoint: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("endpoint.json")).unwrap())
                .unwrap();
        assert_eq!(endpoint["status_api"].as_str(), Some(c.addr.as_str()));
        let st = status_of_dir(d);
        assert_eq!(st["run_id"], endpoint["run_id"], "{st}");
        assert_eq!(st["run_dir"].as_str(), Some(d.to_str().unwrap()), "{st}");
        ids.push(st["run_id"].as_str().unwrap().to_owned());
    }
    assert_ne!(ids[0], ids[1]);
    // `--watch` streams the status: JSON lines of the same run, more than one.
    let mut watch = Command::new(bin("coordinator"))
        .args(["status", "--watch", "--json", "--interval-ms", "100"])
        .args(["--run-dir", dirs[0].to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines =
        std::io::BufRead::lines(std::io::BufReader::new(watch.stdout.take().expect("piped")));
    for _ in 0..3 {
        let line = lines.next().expect("a status line").unwrap();
        let st: serde_json::Value = serde_json::from_str(&line).expect("one JSON object per line");
        assert_eq!(st["run_id"].as_str(), Some(ids[0].as_str()), "{st}");
    }
    watch.kill().unwrap();
    watch.wait().unwrap();
    for c in runs {
        let (ok, log) = c.finish(Duration::from_secs(240));
        assert!(ok, "{}", log.join("\n"));
    }
    // A directory without a run says so, and names the file it looked for.
    let out = Command::new(bin("coordinator"))
        .args(["status", "--run-dir", tmp.0.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("endpoint.json"),
        "{err}"
    );
}

/// `budgets.train_episode_steps` cuts every training episode at that many steps: with one
/// actor the replay holds its transitions in order, and an episode is a chain of rows in which
/// each row's next state is the following row's state.
#[test]
fn training_episodes_end_after_train_episode_steps() {
    let tmp = TempDir::new("episode-steps");
    let dir = tmp.0.join("run");
    let c = Coordinator::up(
        &dir,
        &["--actors", "1"],
        &fault(&["budgets.train_episode_steps=10"]),
    );
    let (ok, log) = c.finish(Duration::from_secs(240));
    assert!(ok, "{}", log.join("\n"));
    let (b, obs_dim, _) = replay_of(&dir, "pretrain");
    let row = |i: usize| &b.obs[i * obs_dim..(i + 1) * obs_dim];
    let next = |i: usize| &b.next_obs[i * obs_dim..(i + 1) * obs_dim];
    let mut chains = vec![1usize];
    for i in 1..b.size {
        if next(i - 1) == row(i) {
            *chains.last_mut().expect("one chain at least") += 1;
        } else {
            chains.push(1);
        }
    }
    let longest = chains.iter().copied().max().expect("one chain at least");
    assert!(
        longest <= 10,
        "an episode of {longest} steps in a run cut at 10"
    );
    assert!(
        chains.len() * 10 >= b.size,
        "{} episodes in {} transitions",
        chains.len(),
        b.size
    );
}
