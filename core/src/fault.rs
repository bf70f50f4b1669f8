//! Fault points, for tests that kill a process at an exact step (between two file writes of a
//! checkpoint, say) and check what survives. `PSQD_FAULT=NAME@ARM` makes the process kill
//! itself with SIGKILL when it reaches [`point`] `NAME` while the file `ARM` exists; the file
//! is removed first, so the process restarted after it passes the point. Unset (as in every
//! real run), a point costs one comparison with a value read once.

use std::sync::OnceLock;

/// The fault asked for, as (point, arm file).
fn wanted() -> Option<&'static (String, std::path::PathBuf)> {
    static WANTED: OnceLock<Option<(String, std::path::PathBuf)>> = OnceLock::new();
    WANTED
        .get_or_init(|| {
            let spec = std::env::var("PSQD_FAULT").ok()?;
            let (name, arm) = spec.split_once('@')?;
            Some((name.to_owned(), arm.into()))
        })
        .as_ref()
}

/// Fault point `name`: here the process dies of SIGKILL if `PSQD_FAULT` names this point and
/// its arm file exists (see the module's comment).
pub fn point(name: &str) {
    if let Some((wanted, arm)) = wanted()
        && wanted == name
        && std::fs::remove_file(arm).is_ok()
    {
        // SAFETY: kill on the process's own pid; nothing after it runs.
        unsafe {
            libc::kill(libc::getpid(), libc::SIGKILL);
        }
    }
}
