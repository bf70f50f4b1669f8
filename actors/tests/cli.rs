//! The `actor` binary as people and scripts use it.

use std::io::Write;
use std::process::{Command, Output, Stdio};

fn actor(args: &[&str], stdin: &str) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_actor"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("actor binary starts");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

fn json_lines(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn env_info_prints_the_spec() {
    let out = actor(&["env-info", "--env", "point-nav"], "");
    assert!(out.status.success());
    let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        info,
        serde_json::json!({"obs_dim": 2, "action_dim": 2,
            "subtasks": ["obstacle", "top_reach", "side_reach", "left_reach", "summed"],
            "horizon": 101})
    );
    let out = actor(&["env-info", "--env", "planar-arm"], "");
    let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        info["subtasks"],
        serde_json::json!(["avoid", "reach", "summed"])
    );
    assert_eq!(info["obs_dim"], 6);
}

#[test]
fn rollout_from_stdin_truncates_at_the_horizon() {
    let actions = "[0.0, 0.0]\n".repeat(120);
    let out = actor(
        &[
            "rollout",
            "--env",
            "point-nav",
            "--start",
            "-8,-9",
            "--actions",
            "-",
        ],
        &actions,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines = json_lines(&out);
    assert_eq!(lines.len(), 101);
    assert!(lines[..100].iter().all(|l| l["truncated"] == false));
    assert_eq!(lines[100]["t"], 101);
    assert_eq!(lines[100]["truncated"], true);
    assert_eq!(lines[100]["obs"], serde_json::json!([-8.0, -9.0]));
    assert!(String::from_utf8_lossy(&out.stderr).contains("remaining action lines were not used"));
}

#[test]
fn rollout_reads_actions_from_a_file_and_is_deterministic_per_seed() {
    let dir = std::env::temp_dir().join(format!("psqd-actor-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("actions.jsonl");
    std::fs::write(&file, "[0.5, 0.5, 0.5]\n[-0.5, 0.2, 0.9]\n").unwrap();
    let path = file.to_str().unwrap();
    let a = actor(
        &[
            "rollout",
            "--env",
            "planar-arm",
            "--seed",
            "3",
            "--actions",
            path,
        ],
        "",
    );
    let b = actor(
        &[
            "rollout",
            "--env",
            "planar-arm",
            "--seed",
            "3",
            "--actions",
            path,
        ],
        "",
    );
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    assert_eq!(a.stdout, b.stdout, "same seed, same bytes");
    assert_eq!(json_lines(&a).len(), 2);
}

#[test]
fn invalid_input_is_a_clear_error() {
    let cases: [(&[&str], &str, &str); 5] = [
        (
            &[
                "rollout",
                "--env",
                "point-nav",
                "--start",
                "0,4",
                "--actions",
                "-",
            ],
            "",
            "inside the obstacle",
        ),
        (
            &[
                "rollout",
                "--env",
                "planar-arm",
                "--start",
                "0.785,0,0",
                "--actions",
                "-",
            ],
            "",
            "forbidden zone",
        ),
        (
            &["rollout", "--env", "point-nav", "--actions", "-"],
            "[1, 2, 3]\n",
            "action has 3 values, expected 2",
        ),
        (
            &[
                "rollout",
                "--env",
                "point-nav",
                "--actions",
                "/nonexistent/actions",
            ],
            "",
            "cannot open the actions file",
        ),
        (
            &["env-info", "--env", "mujoco"],
            "",
            "unknown environment \"mujoco\"",
        ),
    ];
    for (args, stdin, message) in cases {
        let out = actor(args, stdin);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} must fail");
        assert!(stderr.contains(message), "{args:?}: {stderr}");
    }
}

/// A token file everyone can read, one without a token, and a CA file that is not one are
/// refused before the actor dials anything (the coordinator address is unreachable on purpose).
#[test]
fn bad_credentials_files_are_refused_before_joining() {
    use std::os::unix::fs::PermissionsExt;
    let dir = std::env::temp_dir().join(format!("psqd-actor-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let token = dir.join("token");
    std::fs::write(&token, "0123456789abcdef0123456789abcdef\n").unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec![
            "run",
            "--coordinator",
            "127.0.0.1:1",
            "--coordinator-timeout-s",
            "1",
        ];
        args.extend_from_slice(extra);
        let out = actor(&args, "");
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let t = token.to_str().unwrap();
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o644)).unwrap();
    let e = run(&["--token-file", t]);
    assert!(e.contains("readable or writable by every user"), "{e}");
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).unwrap();
    std::fs::write(&token, "not a token\n").unwrap();
    let e = run(&["--token-file", t]);
    assert!(e.contains("does not hold a token"), "{e}");
    std::fs::write(&token, "0123456789abcdef0123456789abcdef\n").unwrap();
    let ca = dir.join("ca.pem");
    std::fs::write(&ca, "no certificate here\n").unwrap();
    let e = run(&["--token-file", t, "--ca", ca.to_str().unwrap()]);
    assert!(e.contains("holds no PEM certificate"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// No silent clear text: without a CA, a coordinator beyond loopback is refused before
/// anything is sent (a TEST-NET address that would otherwise time out), unless `--insecure`;
/// with a CA, an `http://` address is refused even on loopback.
#[test]
fn clear_text_beyond_loopback_and_http_with_a_ca_are_refused_before_dialling() {
    let run = |extra: &[&str]| {
        let mut args = vec!["run", "--coordinator-timeout-s", "1"];
        args.extend_from_slice(extra);
        let started = std::time::Instant::now();
        let out = actor(&args, "");
        assert!(!out.status.success(), "{args:?} must fail");
        (
            String::from_utf8_lossy(&out.stderr).into_owned(),
            started.elapsed(),
        )
    };
    let (e, took) = run(&["--coordinator", "192.0.2.1:50051"]);
    assert!(
        e.contains("the coordinator 192.0.2.1:50051 is not a loopback address")
            && e.contains("--insecure"),
        "{e}"
    );
    assert!(
        took < std::time::Duration::from_secs(1),
        "refused before dialling: {took:?}"
    );
    // With --insecure it dials (and gives up, since nothing answers there).
    let (e, _) = run(&["--coordinator", "192.0.2.1:50051", "--insecure"]);
    assert!(
        !e.contains("not a loopback address") && e.contains("cannot reach the coordinator"),
        "{e}"
    );
    let dir = std::env::temp_dir().join(format!("psqd-actor-cli-ca-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ca = dir.join("ca.pem");
    // Any certificate will do: the address is refused before the CA is used.
    let certs = psqd_transport::certs::make(&[]).unwrap();
    std::fs::write(&ca, certs.ca_pem).unwrap();
    let ca = ca.to_str().unwrap();
    for insecure in [&[][..], &["--insecure"][..]] {
        let mut args = vec!["--coordinator", "http://127.0.0.1:1", "--ca", ca];
        args.extend_from_slice(insecure);
        let (e, _) = run(&args);
        assert!(
            e.contains("http:// address, but a CA (--ca)"),
            "{insecure:?}: {e}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Tokens come from files only: one on the command line (which every user of the host can
/// read in `ps`) or in the environment (which reaches every child) is refused, saying how to
/// pass it, before anything is dialled.
#[test]
fn a_token_on_the_command_line_or_in_the_environment_is_refused() {
    let out = actor(
        &[
            "run",
            "--coordinator-timeout-s",
            "1",
            "--token",
            "0123456789abcdef0123456789abcdef",
        ],
        "",
    );
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        e.contains("--token is not taken") && e.contains("--token-file"),
        "{e}"
    );
    assert!(
        !e.contains("0123456789abcdef"),
        "the token is not echoed: {e}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_actor"))
        .args(["run", "--coordinator-timeout-s", "1"])
        .env("PSQD_TOKEN", "0123456789abcdef0123456789abcdef")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        e.contains("PSQD_TOKEN is set, and tokens are not read from the environment"),
        "{e}"
    );
}
