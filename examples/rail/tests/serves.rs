//! `rail-env` is a server process as psqd expects one: the listening line on stdout, and a
//! clear error with exit status 2 for flags it cannot take.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

#[test]
fn it_prints_where_it_listens_and_refuses_bad_flags() {
    let bin = env!("CARGO_BIN_EXE_rail-env");
    let mut child = Command::new(bin)
        .args(["--listen", "127.0.0.1:0", "--num-envs", "4"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    child.kill().unwrap();
    child.wait().unwrap();
    let addr = line
        .trim()
        .strip_prefix("psqd-env-server listening on 127.0.0.1:")
        .unwrap_or_else(|| panic!("{line:?}"));
    assert!(addr.parse::<u16>().unwrap() > 0, "{line}");

    let out = Command::new(bin)
        .args(["--num-envs", "0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("psqd-env-server: error: --num-envs \"0\""),
        "{err}"
    );
}
