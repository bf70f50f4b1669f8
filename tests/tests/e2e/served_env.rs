//! Environments served by another process, end to end: the Rust example env of `examples/rail/`
//! through `coordinator up --config examples/rail.toml`, and a server killed in the middle of a
//! run, which its actor starts again while the run goes on; the Python point-nav port and the
//! MO-Gymnasium lunar lander of `examples/`, served from Python.

use crate::harness::*;
use std::path::Path;
use std::time::Duration;

pub(crate) fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root")
}

/// The rail example's config with this build's server and tiny budgets.
pub(crate) fn rail_sets(extra: &[&str]) -> Vec<String> {
    let server = bin("rail-env");
    assert!(
        server.is_file(),
        "{} missing: run the suite with `cargo test --workspace`",
        server.display()
    );
    let mut sets = fault(&[
        "learner.sampler.grid.side=9",
        "env_server.num_envs=4",
        "eval.random_starts=3",
    ]);
    sets.push(format!(
        "env_server.command=[{:?}]",
        server.display().to_string()
    ));
    sets.extend(extra.iter().map(|s| s.to_string()));
    sets
}

/// The parent of process `pid`, if it still runs.
fn parent_of(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // `pid (comm) state ppid …`; comm may hold spaces, so split after its `)`.
    stat.rsplit_once(')')?
        .1
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// The `rail-env` servers that descend from process `root` (the run's coordinator).
fn rail_servers_under(root: u32) -> Vec<u32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").expect("/proc").flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        if std::fs::read_link(format!("/proc/{pid}/exe")).ok() != Some(bin("rail-env")) {
            continue;
        }
        let mut p = pid;
        while let Some(up) = parent_of(p).filter(|&u| u > 1) {
            if up == root {
                pids.push(pid);
                break;
            }
            p = up;
        }
    }
    pids
}

fn alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

#[test]
fn the_rust_example_env_runs_the_whole_pipeline_through_coordinator_up() {
    let dir = TempDir::new("rail");
    let run_dir = dir.0.join("run");
    let config = repo().join("examples/rail.toml");
    let mut c = Coordinator::up(
        &run_dir,
        &["--config", config.to_str().unwrap()],
        &rail_sets(&[]),
    );
    c.wait_for(
        |l| l.contains("started") && l.contains("actor 1"),
        Duration::from_secs(60),
    );
    let root = c.child.id();
    let mut servers = Vec::new();
    wait_until(
        "both actors' env servers run",
        Duration::from_secs(30),
        || {
            servers = rail_servers_under(root);
            servers.len() >= 2
        },
    );
    let (ok, log) = c.finish(Duration::from_secs(300));
    assert!(ok, "the run failed:\n{}", log.join("\n"));
    // The server's spec went into the resolved config; the learner sized its nets from it.
    let resolved: toml::Table =
        toml::from_str(&std::fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
    let spec = &resolved["env_server"]["spec"];
    assert_eq!(spec["obs_dim"].as_integer(), Some(1), "{spec}");
    assert_eq!(spec["action_dim"].as_integer(), Some(1));
    assert_eq!(spec["fixed_starts"].as_array().map(Vec::len), Some(5));
    let s = summary(&run_dir);
    let last = s["final_eval"].clone();
    assert_eval_shape(&last, &["end", "goal", "effort"], 5);
    // No server outlives its run.
    let left: Vec<u32> = servers.into_iter().filter(|&p| alive(p)).collect();
    assert!(left.is_empty(), "env servers left behind: {left:?}");
}

#[test]
fn a_server_killed_mid_run_is_started_again_and_the_run_completes() {
    for protocol in ["grpc", "unix"] {
        killed_mid_run(protocol);
    }
}

/// The actor's server SIGKILLed mid-run, reached over `protocol`.
fn killed_mid_run(protocol: &str) {
    let dir = TempDir::new(&format!("rail-kill-{protocol}"));
    let run_dir = dir.0.join("run");
    let config = repo().join("examples/rail.toml");
    let protocol_set = format!("env_server.protocol={protocol:?}");
    let mut c = Coordinator::up(
        &run_dir,
        &["--config", config.to_str().unwrap()],
        &rail_sets(&["budgets.pretrain_env_steps=6000", "actors=1", &protocol_set]),
    );
    c.wait_for(
        |l| l.contains("started") && l.contains("actor 0"),
        Duration::from_secs(60),
    );
    let root = c.child.id();
    let mut servers = Vec::new();
    wait_until(
        "the actor's env server runs",
        Duration::from_secs(30),
        || {
            servers = rail_servers_under(root);
            !servers.is_empty()
        },
    );
    std::thread::sleep(Duration::from_millis(300));
    for pid in &servers {
        signal(*pid, libc::SIGKILL);
    }
    let (ok, log) = c.finish(Duration::from_secs(300));
    assert!(ok, "{protocol}: the run failed:\n{}", log.join("\n"));
    let actor_log = std::fs::read_to_string(run_dir.join("logs/actor-0.log")).unwrap();
    assert!(
        actor_log.contains("env server lost; starting it again"),
        "{protocol}: {actor_log}"
    );
    let s = summary(&run_dir);
    assert_eval_shape(&s["final_eval"], &["end", "goal", "effort"], 5);
}

/// `--set` overrides that serve the Python point-nav port with this suite's Python.
fn python_port_sets(env_id: &str, extra: &[&str]) -> Vec<String> {
    let python = python_env();
    let serve = repo().join("python/serve.py");
    let mut sets = fault(&["env_server.num_envs=2", "eval.random_starts=2"]);
    sets.push(format!(
        "env_server.command=[{python:?}, {:?}, \"--env\", {env_id:?}]",
        serve.display().to_string()
    ));
    sets.extend(extra.iter().map(|s| s.to_string()));
    sets
}

/// Over the local socket (the lander's test below reaches its servers over gRPC).
#[test]
fn the_python_point_nav_port_runs_the_whole_pipeline_through_coordinator_up() {
    let dir = TempDir::new("py-nav");
    let run_dir = dir.0.join("run");
    let config = repo().join("examples/point-nav-py.toml");
    let c = Coordinator::up(
        &run_dir,
        &["--config", config.to_str().unwrap()],
        &python_port_sets("psqd/PointNav-v0", &["env_server.protocol=\"unix\""]),
    );
    let (ok, log) = c.finish(Duration::from_secs(300));
    assert!(ok, "the run failed:\n{}", log.join("\n"));
    let s = summary(&run_dir);
    assert_eval_shape(
        &s["final_eval"],
        &["obstacle", "top_reach", "side_reach"],
        10,
    );
    // Evaluation reached the port's fixed starts through the server, exactly.
    let first = &s["final_eval"]["fixed_starts"][0]["start"];
    assert_eq!(first, &serde_json::json!([-8.0, -9.0]), "{first}");
}

#[test]
fn what_a_server_cannot_serve_stops_up_before_the_run_with_a_clear_error() {
    let config = repo().join("examples/point-nav-py.toml");
    let dir = TempDir::new("py-refused");
    let refused = |sets: Vec<String>| {
        let mut args: Vec<std::ffi::OsString> = vec![
            "--config".into(),
            config.clone().into(),
            "--run-dir".into(),
            dir.0.join("run").into(),
        ];
        for s in sets {
            args.push("--set".into());
            args.push(s.into());
        }
        let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        let (ok, err) = up_refused(&args);
        assert!(!ok, "up went ahead");
        err
    };
    // A discrete action space: the server's own error, quoted.
    let err = refused(python_port_sets("CartPole-v1", &[]));
    assert!(
        err.contains("env server")
            && err.contains("psqd-env-server: error:")
            && err.contains("Box"),
        "{err}"
    );
    // A reward component the server does not have.
    let err = refused(python_port_sets(
        "psqd/PointNav-v0",
        &["subtasks.2.reward=7"],
    ));
    assert!(
        err.contains("subtasks[2].reward") && err.contains("5 components"),
        "{err}"
    );
    let err = refused(python_port_sets(
        "psqd/PointNav-v0",
        &["subtasks.2.reward=\"speed\""],
    ));
    assert!(
        err.contains("subtasks[2].reward") && err.contains("\"speed\""),
        "{err}"
    );
    // Nothing was started: no run directory.
    assert!(!dir.0.join("run").exists());
}

/// The MO-Gymnasium lunar lander of `examples/lunar-lander.toml`, as written (its `python3` the
/// suite's Python, first on PATH, run from the repository's root), through `coordinator up
/// --baselines` on tiny budgets: the server's reward vector with its two sums in the resolved
/// config, the evaluation by the example's rules, and the summed-reward baseline trained on the
/// server's `summed` and evaluated on PSQD's episodes.
#[test]
fn the_lunar_lander_example_runs_the_pipeline_and_its_summed_baseline() {
    let dir = TempDir::new("lander");
    let run_dir = dir.0.join("run");
    let python = std::path::PathBuf::from(python_env());
    let path = format!(
        "{}:{}",
        python.parent().expect("the venv's bin").display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let mut cmd = std::process::Command::new(bin("coordinator"));
    cmd.current_dir(repo()).env("PATH", path).args([
        "up",
        "--config",
        "examples/lunar-lander.toml",
        "--baselines",
        "--listen",
        "127.0.0.1:0",
        "--progress",
        "lines",
        "--run-dir",
    ]);
    cmd.arg(&run_dir);
    for s in fault(&[
        "env_server.num_envs=2",
        "eval.random_starts=2",
        "budgets.warmup_episodes=1",
    ]) {
        cmd.arg("--set").arg(s);
    }
    let (ok, log) = Coordinator::spawn(cmd).finish(Duration::from_secs(600));
    assert!(ok, "the run failed:\n{}", log.join("\n"));

    let config: toml::Value =
        toml::from_str(&std::fs::read_to_string(run_dir.join("config.toml")).unwrap()).unwrap();
    let spec = &config["env_server"]["spec"];
    assert_eq!(spec["name"].as_str(), Some("mo-lunar-lander-continuous-v3"));
    let rewards: Vec<&str> = spec["rewards"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_str().unwrap())
        .collect();
    assert_eq!(
        rewards,
        [
            "outcome",
            "shaping",
            "main_fuel",
            "side_fuel",
            "fuel",
            "summed"
        ]
    );
    assert_eq!(
        (
            spec["obs_dim"].as_integer(),
            spec["action_dim"].as_integer()
        ),
        (Some(8), Some(2))
    );
    let s = summary(&run_dir);
    assert_eq!(s["completed"], true, "{s}");
    assert_eval_shape(&s["final_eval"], &["outcome", "shaping", "fuel"], 0);
    assert_eq!(s["final_eval"]["episodes"], 2);

    let summed = summary(&run_dir.join("baselines/sql_summed"));
    assert_eq!(summed["subtasks"], serde_json::json!(["summed"]));
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("baselines/summary.json")).unwrap())
            .unwrap();
    for b in results.as_array().unwrap() {
        assert_eval_shape(&b["eval"], &["outcome", "shaping", "fuel"], 0);
        assert_eq!(b["eval"]["episodes"], 2, "{}", b["name"]);
    }
}
