//! Host-wide cleanup of shared memory: the files a run leaves once its processes are gone,
//! the node a coordinator holds to mark its run alive ([`RunDomain`]), and the removal of runs
//! whose every process died ([`remove_dead_runs`]).

use iceoryx2::config::Config;
use iceoryx2::node::{DeadNodeView, Node, NodeBuilder};
use iceoryx2::prelude::*;

use super::service::{Svc, run_config, run_prefix};
use crate::{TransportError, validate_run_id};

/// Where POSIX shared memory lives on Linux (iceoryx2's segments are files there).
const SHM_DIR: &str = "/dev/shm";

/// Nodes of a run's domain: how many are alive (or cannot be judged), and the dead ones.
fn nodes_of(config: &Config) -> Result<(usize, Vec<DeadNodeView<Svc>>), TransportError> {
    let mut alive = 0usize;
    let mut dead = Vec::new();
    Node::<Svc>::list(config, |state| {
        match state {
            NodeState::Dead(view) => dead.push(view),
            // Inaccessible or half-created: someone may be using it; count it as alive.
            NodeState::Alive(_) | NodeState::Inaccessible(_) | NodeState::Undefined(_) => {
                alive += 1
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| TransportError::shm("list nodes", e))?;
    Ok((alive, dead))
}

/// The run's files in shared memory (`/dev/shm/psqd_<run>_<rest>`) whose `<rest>` passes
/// `rest_is`; the test keeps a run whose id extends this one (`<run>_x`) from matching.
fn run_shm_files(run_id: &str, rest_is: impl Fn(&str) -> bool) -> Vec<std::path::PathBuf> {
    let prefix = run_prefix(run_id);
    let Ok(rd) = std::fs::read_dir(SHM_DIR) else {
        return Vec::new();
    };
    rd.flatten()
        .filter(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            name.strip_prefix(&prefix).is_some_and(&rest_is)
        })
        .map(|e| e.path())
        .collect()
}

/// iceoryx2's per-domain node counter segment(s) of a run (`/dev/shm/psqd_<run>_…_node…
/// .global_mgmt`): the one file that outlives every node on purpose.
fn node_counter_files(config: &Config, run_id: &str) -> Vec<std::path::PathBuf> {
    let suffix = config.global.node.global_mgmt_suffix.to_string();
    // `<hash>_node.<version><suffix>`: the hash has no `_`, so a run whose id extends this
    // one (`<run>_x`) never matches.
    run_shm_files(run_id, |rest| {
        rest.split_once("_node.").is_some_and(|(hash, tail)| {
            hash.bytes().all(|b| b.is_ascii_hexdigit()) && tail.ends_with(&suffix)
        })
    })
}

/// Cleans the stale resources of a run's dead nodes, then, when no node is left, the node
/// counter. Returns whether the domain is gone.
fn clean_domain(config: &Config, run_id: &str) -> Result<bool, TransportError> {
    let (alive, dead) = nodes_of(config)?;
    if alive > 0 {
        return Ok(false);
    }
    for view in dead {
        view.try_remove_stale_resources()
            .map_err(|e| TransportError::shm("remove stale node", e))?;
    }
    // Look again: a process of the run may have started meanwhile.
    let (alive, dead) = nodes_of(config)?;
    if alive > 0 || !dead.is_empty() {
        return Ok(false);
    }
    // No node of the domain exists, so no process uses the counter; one that starts later
    // creates it anew (node ids carry the pid and the time, so a fresh count is harmless).
    for file in node_counter_files(config, run_id) {
        remove_if_present(&file, "remove node counter")?;
    }
    for file in orphan_node_files(config, run_id) {
        remove_if_present(&file, "remove orphaned node file")?;
        if let Some(dir) = file.parent() {
            // The node's own directory goes once it is empty; a non-empty one is left.
            let _ = std::fs::remove_dir(dir);
        }
    }
    for file in orphan_service_files(run_id) {
        remove_if_present(&file, "remove orphaned service segment")?;
    }
    Ok(true)
}

/// Segments of the run's services left in shared memory once no node of the run exists
/// (`/dev/shm/psqd_<run>_<service hash>_<id>.event_mgmt`, say): a process killed while it
/// was creating a port has made the segment but not yet recorded it where its node's cleanup
/// looks. With no node left, no process of the run can be using them. The service hash (40 hex
/// digits) keeps a run whose id extends this one (`<run>_x`) from matching.
fn orphan_service_files(run_id: &str) -> Vec<std::path::PathBuf> {
    run_shm_files(run_id, |rest| {
        rest.split_once(['_', '.']).is_some_and(|(hash, _)| {
            hash.len() == 40 && hash.bytes().all(|b| b.is_ascii_hexdigit())
        })
    })
}

/// Removes `file`; one that is already gone is fine.
fn remove_if_present(file: &std::path::Path, what: &'static str) -> Result<(), TransportError> {
    match std::fs::remove_file(file) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(TransportError::shm(what, e)),
    }
}

/// Files of the run's nodes that iceoryx2 no longer lists: a node's directory under the node
/// directory (`<node dir>/<node id>/psqd_<run>_node.details`) whose monitor is gone, as when a
/// process is killed between writing its details and its monitor, or while its dead node was
/// being cleaned. `Node::list` finds nodes by their monitors, so nothing else removes these.
fn orphan_node_files(config: &Config, run_id: &str) -> Vec<std::path::PathBuf> {
    let prefix = run_prefix(run_id);
    let Ok(rd) = std::fs::read_dir(config.global.node_dir().to_string()) else {
        return Vec::new();
    };
    rd.flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter_map(|e| std::fs::read_dir(e.path()).ok())
        .flat_map(|files| files.flatten())
        .filter(|f| f.file_name().to_string_lossy().starts_with(&prefix))
        .map(|f| f.path())
        .collect()
}

/// Removes the last files a run leaves in shared memory (the resources of its dead nodes and
/// iceoryx2's per-domain node counter). Refuses while any process of the run is alive; the
/// coordinator calls it when the run is over.
pub fn remove_run_domain(run_id: &str) -> Result<(), TransportError> {
    let config = run_config(run_id)?;
    if clean_domain(&config, run_id)? {
        return Ok(());
    }
    let (alive, _) = nodes_of(&config)?;
    Err(TransportError::Shm {
        what: "remove run domain",
        detail: format!("{alive} nodes of run {run_id:?} are still in use"),
    })
}

/// How long [`RunDomain::release`] keeps looking at a domain that is not yet clean.
pub const RELEASE_PATIENCE: std::time::Duration = std::time::Duration::from_secs(2);

/// A node a coordinator holds in its run's domain for as long as the run lasts: it marks the
/// run as alive to every other psqd process ([`remove_dead_runs`] leaves a domain with a live
/// node alone), and iceoryx2 sees it dead as soon as the coordinator dies, however it dies.
pub struct RunDomain {
    node: Option<Node<Svc>>,
    run_id: String,
}

impl std::fmt::Debug for RunDomain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunDomain")
            .field("run_id", &self.run_id)
            .finish_non_exhaustive()
    }
}

impl RunDomain {
    /// Joins (or creates) the run's domain with a node of this process.
    pub fn hold(run_id: &str) -> Result<Self, TransportError> {
        validate_run_id(run_id)?;
        let config = run_config(run_id)?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| TransportError::shm("create node", e))?;
        Ok(Self {
            node: Some(node),
            run_id: run_id.to_owned(),
        })
    }

    /// Lets go of the domain and removes what is left of it (call it once every process of
    /// the run has exited). Another psqd process on the host may be cleaning the same dead
    /// nodes at that moment (`remove_dead_runs` at its start), and a node it is half-way
    /// through removing reads as in use; so a domain that is not yet clean is looked at again
    /// for up to [`RELEASE_PATIENCE`] before this gives up and says why.
    pub fn release(mut self) -> Result<(), TransportError> {
        drop(self.node.take());
        let deadline = std::time::Instant::now() + RELEASE_PATIENCE;
        loop {
            match remove_run_domain(&self.run_id) {
                Ok(()) => return Ok(()),
                Err(e) if std::time::Instant::now() >= deadline => return Err(e),
                Err(_) => std::thread::sleep(std::time::Duration::from_millis(25)),
            }
        }
    }
}

/// What [`remove_dead_runs`] found and did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeadRunCleanup {
    /// Runs whose every process was dead, now removed.
    pub removed: Vec<String>,
    /// Runs with a live process, left alone.
    pub alive: Vec<String>,
    /// Runs that could not be cleaned, with why.
    pub failed: Vec<(String, String)>,
}

/// The run of a service segment, from its name after `psqd_` (`<run>_<service hash>` and then
/// `_…` or `.…`): the longest such prefix, since a run id may hold `_` and hex digits but what
/// follows the service hash holds no 40 of them in a row.
fn service_segment_run(rest: &str) -> Option<&str> {
    let b = rest.as_bytes();
    (1..b.len()).rev().filter(|&i| b[i] == b'_').find_map(|i| {
        let hash = b.get(i + 1..i + 41)?;
        let next = *b.get(i + 41)?;
        (hash.iter().all(u8::is_ascii_hexdigit) && matches!(next, b'_' | b'.')).then(|| &rest[..i])
    })
}

/// The ids of psqd runs with iceoryx2 files on this host: from the node monitor files
/// (`psqd_<run>_<node id>.node_monitor…`), the node counters
/// (`psqd_<run>_<hash>_node.….global_mgmt`) and the service segments
/// (`psqd_<run>_<service hash>_….event_mgmt`, say), which a process killed while creating a
/// port may leave as the run's only file.
fn runs_on_host() -> Vec<String> {
    let config = Config::default();
    let mut ids = std::collections::BTreeSet::new();
    let monitor = config.global.node.monitor_suffix.to_string();
    let node_dir = config.global.node_dir().to_string();
    for (dir, counter) in [(node_dir.as_str(), false), (SHM_DIR, true)] {
        let Ok(rd) = std::fs::read_dir(dir) else {
            continue;
        };
        for e in rd.flatten() {
            let name = e.file_name();
            let Some(rest) = name.to_str().and_then(|n| n.strip_prefix("psqd_")) else {
                continue;
            };
            let id = if counter {
                rest.split_once("_node.")
                    .and_then(|(head, _)| head.rsplit_once('_'))
                    .filter(|(_, hash)| hash.bytes().all(|b| b.is_ascii_hexdigit()))
                    .map(|(id, _)| id)
                    .or_else(|| service_segment_run(rest))
            } else {
                rest.split_once(monitor.as_str())
                    .and_then(|(head, _)| head.rsplit_once('_'))
                    .filter(|(_, node)| {
                        !node.is_empty() && node.bytes().all(|b| b.is_ascii_digit())
                    })
                    .map(|(id, _)| id)
            };
            if let Some(id) = id.filter(|id| validate_run_id(id).is_ok()) {
                ids.insert(id.to_owned());
            }
        }
    }
    ids.into_iter().collect()
}

/// Removes the iceoryx2 resources of every psqd run on this host whose processes are all dead
/// (a coordinator killed with SIGKILL takes its children along but cannot clean up), using
/// iceoryx2's own dead-node cleanup and then its node counter. A run with any live process —
/// a running coordinator holds a node in its domain — is not touched.
pub fn remove_dead_runs() -> DeadRunCleanup {
    let mut out = DeadRunCleanup::default();
    for id in runs_on_host() {
        let cleaned = run_config(&id).and_then(|config| clean_domain(&config, &id));
        match cleaned {
            Ok(true) => out.removed.push(id),
            Ok(false) => out.alive.push(id),
            Err(e) => out.failed.push((id, e.to_string())),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A service hash as iceoryx2 writes it: 40 hex digits.
    const HASH: &str = "33c1ac61b54bf6edd0a0a8390f0c2fd7cf74d745";

    /// Where the event segment of run `run`'s service `HASH` would be.
    fn segment_of(run: &str) -> std::path::PathBuf {
        std::path::Path::new(SHM_DIR).join(format!("psqd_{run}_{HASH}_5545.event_mgmt"))
    }

    /// A service segment that no node recorded goes with the run's domain; one of a run whose
    /// id extends this one stays.
    #[test]
    fn an_orphaned_service_segment_goes_with_the_domain() {
        let run = format!("cleanup-test-{}", std::process::id());
        let orphan = segment_of(&run);
        let other = segment_of(&format!("{run}_x"));
        std::fs::write(&orphan, b"").unwrap();
        std::fs::write(&other, b"").unwrap();
        let result = remove_run_domain(&run);
        let (orphan_left, other_left) = (orphan.exists(), other.exists());
        let _ = std::fs::remove_file(&other);
        let _ = std::fs::remove_file(&orphan);
        result.unwrap();
        assert!(!orphan_left, "{} was left", orphan.display());
        assert!(other_left, "{} of another run was removed", other.display());
    }

    /// A service segment names its run: the whole prefix before the service hash, though the
    /// run id holds `_` and hex digits of its own; names without a hash name no run.
    #[test]
    fn a_service_segment_names_its_run() {
        let hash = HASH;
        for run in ["r1798164274-16908", "a_b", "x_0123", &format!("y_{hash}z")] {
            for tail in ["_5545.event_mgmt", ".static", "_node.1.global_mgmt"] {
                let rest = format!("{run}_{hash}{tail}");
                assert_eq!(service_segment_run(&rest), Some(run), "{rest}");
            }
        }
        for rest in [
            "r1_33c1ac61.event_mgmt",
            &format!("{hash}_1.event_mgmt"),
            &format!("r1_{hash}"),
            &format!("r1_{}_1.event_mgmt", &hash[1..]),
            "",
        ] {
            assert_eq!(service_segment_run(rest), None, "{rest}");
        }
    }

    /// A dead run whose only file left is a service segment is among the runs the next
    /// start's sweep ([`remove_dead_runs`]) looks at, and what the sweep does to each of them
    /// removes it. (The sweep itself is not called here: it looks at every run on the host,
    /// those of the tests running beside this one too.)
    #[test]
    fn a_run_left_with_only_a_service_segment_is_swept() {
        let run = format!("cleanup-sweep-{}", std::process::id());
        let orphan = segment_of(&run);
        std::fs::write(&orphan, b"").unwrap();
        let found = runs_on_host().contains(&run);
        let cleaned = run_config(&run).and_then(|config| clean_domain(&config, &run));
        let left = orphan.exists();
        let _ = std::fs::remove_file(&orphan);
        assert!(found, "{run} is not among the runs on the host");
        assert!(cleaned.unwrap(), "the domain of {run} reads as in use");
        assert!(!left, "{} was left", orphan.display());
    }
}
