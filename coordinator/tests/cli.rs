//! The `coordinator` binary's command line (also makes `cargo test` build the binary the
//! end-to-end tests start).

use std::process::Command;

fn coordinator(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_coordinator"))
        .args(args)
        .output()
        .expect("coordinator starts")
}

#[test]
fn status_without_a_coordinator_is_a_clear_error() {
    let out = coordinator(&["status", "--addr", "127.0.0.1:1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no coordinator answers at 127.0.0.1:1"),
        "{err}"
    );
}

#[test]
fn bad_overrides_and_flags_are_rejected_before_anything_starts() {
    let dir = std::env::temp_dir().join(format!("psqd-cli-{}", std::process::id()));
    let d = dir.to_str().unwrap();
    for (args, message) in [
        (
            vec![
                "up",
                "--run-dir",
                d,
                "--set",
                "budgets.pretrain_env_steps=-5",
            ],
            "pretrain_env_steps",
        ),
        (
            vec!["up", "--run-dir", d, "--set", "nonsense"],
            "expected key=value",
        ),
        (
            vec!["up", "--run-dir", d, "--transport", "carrier-pigeon"],
            "transport",
        ),
        (vec!["up", "--run-dir", d, "--actors", "0"], "actors"),
        (
            vec!["up", "--run-dir", d, "--listen", "not-an-address"],
            "listen",
        ),
        (
            vec!["up", "--run-dir", d, "--progress", "loud"],
            "--progress",
        ),
        (
            vec!["eval", "--run-dir", "/nonexistent/run"],
            "not a run directory",
        ),
    ] {
        let out = coordinator(&args);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(message), "{args:?}: {err}");
        assert!(!dir.exists(), "{args:?} created the run directory");
    }
}
