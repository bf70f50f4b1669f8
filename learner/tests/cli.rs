//! The `learner` binary's command line (also makes `cargo test` build the binary the
//! end-to-end tests start).

use std::process::Command;

fn learner(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(args)
        .output()
        .expect("learner starts")
}

#[test]
fn check_config_names_the_bad_key() {
    let path = std::env::temp_dir().join(format!("psqd-learner-cli-{}.toml", std::process::id()));
    std::fs::write(&path, "gamma = 0.99\nbatch_sise = 64\n").unwrap();
    let out = learner(&["check-config", "--config", path.to_str().unwrap()]);
    std::fs::remove_file(&path).unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("batch_sise"), "{err}");
}

#[test]
fn run_without_a_coordinator_gives_up_with_a_clear_error() {
    let out = learner(&[
        "run",
        "--coordinator",
        "127.0.0.1:1",
        "--coordinator-timeout-s",
        "1",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cannot reach the coordinator"), "{err}");
}
