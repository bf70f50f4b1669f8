//! The Python env server's own tests (`python/tests`): the server end to end over gRPC and
//! over the local socket, its launch contract, and the point-nav port against hand-derived
//! values. They run under the suite's Python ([`psqd_tests::python_env`]) and fail, never
//! skip, without its packages.

use std::process::Command;

#[test]
fn python_env_server_unit_tests_pass() {
    let python = psqd_tests::python_env();
    let root = psqd_tests::repo_root();
    let out = Command::new(&python)
        .args([
            "-m",
            "unittest",
            "discover",
            "-s",
            "python/tests",
            "-t",
            "python",
        ])
        .current_dir(&root)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {python}: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{python} -m unittest discover -s python/tests -t python failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    // unittest reports on stderr: "Ran N tests" and "OK", skips counted ("OK (skipped=1)").
    assert!(
        stderr.contains("\nOK") && !stderr.contains("skipped=") && !stderr.contains("Ran 0 tests"),
        "the Python tests must all run:\n{stderr}"
    );
}
