//! psqd's end-to-end tests live in the integration-test binary `tests/e2e/` (a module per
//! scenario, so that the suite links once), the deployment files' checks in `tests/deploy.rs`
//! and the Python env server's tests in `tests/python_env_server.rs`. This library holds what
//! more than one of them needs: the Python interpreter of the Python checks.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The Python packages the suite's Python checks need: the stock gRPC client (grpcio,
/// grpcio-reflection, protobuf), the policy-export example (safetensors, numpy) and the env
/// server under `python/` (grpcio-tools, which generates its stubs, gymnasium and mo-gymnasium,
/// and Box2D for the lunar lander of `examples/lunar-lander.toml`).
pub const PYTHON_PACKAGES: [&str; 9] = [
    "grpcio",
    "grpcio-reflection",
    "grpcio-tools",
    "protobuf",
    "safetensors",
    "numpy",
    "gymnasium",
    "mo-gymnasium",
    "box2d",
];

/// The imports that prove [`PYTHON_PACKAGES`] are installed.
const PYTHON_IMPORTS: &str = "import grpc, grpc_reflection, grpc_tools, google.protobuf, safetensors, numpy, gymnasium, mo_gymnasium, Box2D";

/// The repository's root (the tests crate's parent directory).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate lives in the repository")
        .to_owned()
}

/// A Python interpreter with [`PYTHON_PACKAGES`]: `$PSQD_PYTHON` when set (`.ci/run` sets it),
/// else a virtual environment made once in the build's directory (`target/<profile>/test-venv`)
/// and installed into. Without one the calling test fails, with the reason; it never skips.
pub fn python_env() -> String {
    if let Ok(python) = std::env::var("PSQD_PYTHON") {
        return python;
    }
    let exe = std::env::current_exe().expect("test executable path");
    let venv = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .join("test-venv");
    let python = venv.join("bin").join("python");
    let imports = |py: &Path| {
        Command::new(py)
            .args(["-c", PYTHON_IMPORTS])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if !imports(&python) {
        let made = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&venv)
            .status()
            .unwrap_or_else(|e| panic!("the Python checks need python3 ({e}), or PSQD_PYTHON"));
        assert!(
            made.success(),
            "python3 -m venv {} failed (is python3-venv installed?)",
            venv.display()
        );
        let installed = Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
            ])
            .args(PYTHON_PACKAGES)
            .status()
            .expect("the virtual environment's python runs");
        assert!(
            installed.success() && imports(&python),
            "cannot install {} into {}; set PSQD_PYTHON to a Python that has them",
            PYTHON_PACKAGES.join(", "),
            venv.display()
        );
    }
    python.display().to_string()
}
