//! The coordinator's children: the learner and the actors as real processes. A child that
//! dies — or that the coordinator kills because it stopped making progress
//! ([`Supervisor::kill`]) — is started again after a backoff that doubles per restart (the
//! learner resumes from the run's latest checkpoint); one that keeps dying fails the run, and
//! one that ran for `stable_after` before dying gets its restart budget back. Every child gets
//! `PR_SET_PDEATHSIG`, so none outlives the coordinator even when it is killed with SIGKILL.

use crate::child_log::{MAX_LOG_BYTES, RotatingLog};
use anyhow::{Context, Result, bail};
use psqd_run::RunDir;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Which child.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Learner,
    Actor(u32),
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Role::Learner => f.write_str("learner"),
            Role::Actor(id) => write!(f, "actor {id}"),
        }
    }
}

#[derive(Debug)]
struct Slot {
    role: Role,
    child: Option<Child>,
    /// Restarts in all (shown in the status).
    restarts: u32,
    /// Restarts since the child last ran for `stable_after` (limited by `max_restarts`).
    recent_restarts: u32,
    /// When the current (or last) process started.
    started_at: Instant,
    /// When a dead child may be started again.
    restart_at: Option<Instant>,
    /// Why the supervisor killed the running process, for the report of its death.
    killed_for: Option<String>,
}

/// What happened to the children since the last poll.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChildEvent {
    Died { role: Role, status: String },
    Restarted { role: Role, restarts: u32, pid: u32 },
}

/// How to start children. The tokens are the run directory's files, which children read.
#[derive(Debug, Clone)]
pub struct SpawnSpec {
    pub bin_dir: PathBuf,
    pub coordinator: String,
    pub run_id: String,
    /// Each actor started gets a new ticket for its slot (in `RUN_DIR/tickets/`), which the
    /// hub then asks of whoever registers for that slot.
    pub tickets: std::sync::Arc<crate::tickets::SpawnTickets>,
    pub run_dir: PathBuf,
    /// The run's CA, when its servers serve TLS: children verify the coordinator (and actors
    /// the learner) with it.
    pub tls_ca: Option<PathBuf>,
    /// The run accepts clear text beyond loopback (`insecure = true`): children are told so
    /// (`--insecure`), since without a CA they otherwise refuse an address beyond loopback.
    pub insecure: bool,
    pub max_restarts: u32,
    pub backoff: Duration,
    /// A child that ran this long before dying had recovered: its restart budget starts over.
    pub stable_after: Duration,
}

/// The set of children of one run.
#[derive(Debug)]
pub struct Supervisor {
    spec: SpawnSpec,
    slots: Vec<Slot>,
    /// The threads copying the children's stderr into their logs; waited for (briefly) at
    /// the end, so a child's last lines are in its log.
    logs: Vec<std::thread::JoinHandle<()>>,
}

/// Where the `actor` and `learner` binaries are: `PSQD_BIN_DIR`, else next to this executable.
pub fn default_bin_dir() -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("PSQD_BIN_DIR") {
        return Ok(dir.into());
    }
    let exe = std::env::current_exe().context("locating the coordinator executable")?;
    Ok(exe
        .parent()
        .context("the executable has no directory")?
        .to_owned())
}

fn check_bin(dir: &Path, name: &str) -> Result<PathBuf> {
    let path = dir.join(name);
    if !path.is_file() {
        bail!(
            "cannot find the {name} binary at {} (build the workspace, or set PSQD_BIN_DIR)",
            path.display()
        );
    }
    Ok(path)
}

impl Supervisor {
    /// Checks that the binaries exist; starts nothing.
    pub fn new(spec: SpawnSpec) -> Result<Self> {
        check_bin(&spec.bin_dir, "actor")?;
        check_bin(&spec.bin_dir, "learner")?;
        Ok(Self {
            spec,
            slots: Vec::new(),
            logs: Vec::new(),
        })
    }

    fn command(&self, role: Role) -> Command {
        let s = &self.spec;
        let mut cmd = match role {
            Role::Learner => {
                let mut c = Command::new(s.bin_dir.join("learner"));
                c.arg("run")
                    .arg("--checkpoint-dir")
                    .arg(RunDir::new(&s.run_dir).checkpoints());
                c
            }
            Role::Actor(id) => {
                let mut c = Command::new(s.bin_dir.join("actor"));
                c.arg("run").arg("--actor-id").arg(id.to_string());
                c
            }
        };
        cmd.arg("--coordinator")
            .arg(&s.coordinator)
            .arg("--run-id")
            .arg(&s.run_id);
        if let Some(ca) = &s.tls_ca {
            cmd.arg("--ca").arg(ca);
        }
        if s.insecure {
            cmd.arg("--insecure");
        }
        // Tokens travel in the run's files (0600 in a 0700 directory), never on the command
        // line other users can read nor in the environment. The learner speaks to the
        // coordinator with the control token and takes the actors' transitions with theirs;
        // actors only ever hold theirs, and each its slot's ticket.
        let dir = RunDir::new(&s.run_dir);
        match role {
            Role::Learner => {
                cmd.arg("--token-file").arg(dir.control_token());
                cmd.arg("--actor-token-file").arg(dir.token());
            }
            Role::Actor(id) => {
                cmd.arg("--token-file").arg(dir.token());
                cmd.arg("--ticket-file").arg(dir.ticket(id));
            }
        }
        cmd.env_remove("PSQD_TOKEN").env_remove("PSQD_ACTOR_TOKEN");
        // Its stderr comes through a pipe to its log file, which is bounded (`child_log.rs`).
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        // Own process group: a Ctrl-C at the terminal reaches the coordinator, which drains the
        // children in order, instead of killing them all mid-write.
        cmd.process_group(0);
        // Captured before the fork: the child compares its parent with this, not with 1, so the
        // check holds when the coordinator is PID 1 (a container) and under a subreaper.
        let parent = std::process::id() as libc::pid_t;
        // SAFETY: prctl and getppid are async-signal-safe; the closure touches only a copied
        // integer, no memory of the parent.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent may have died between fork and prctl (the child was reparented).
                if libc::getppid() != parent {
                    return Err(std::io::Error::other("coordinator already gone"));
                }
                Ok(())
            });
        }
        cmd
    }

    /// Starts a child for `role`.
    pub fn start(&mut self, role: Role) -> Result<u32> {
        std::fs::create_dir_all(RunDir::new(&self.spec.run_dir).logs())
            .context("creating the logs directory")?;
        if let Role::Actor(id) = role {
            self.write_ticket(id)?;
        }
        let path = RunDir::new(&self.spec.run_dir).log(&match role {
            Role::Learner => "learner".to_owned(),
            Role::Actor(id) => format!("actor-{id}"),
        });
        // Opened before the child starts: a log that cannot be opened leaves the child without
        // one (its stderr goes nowhere), as before, rather than failing the run.
        let log = RotatingLog::open(&path, MAX_LOG_BYTES)
            .inspect_err(|e| tracing::warn!(%role, path = %path.display(), error = %e, "no log for the child"))
            .ok();
        let mut cmd = self.command(role);
        if log.is_none() {
            cmd.stderr(Stdio::null());
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting the {role}"))?;
        let pid = child.id();
        if let (Some(stderr), Some(log)) = (child.stderr.take(), log) {
            self.logs.retain(|t| !t.is_finished());
            self.logs.push(
                crate::child_log::copy_in_background(stderr, log)
                    .context("starting the thread of a child's log")?,
            );
        }
        let now = Instant::now();
        match self.slots.iter_mut().find(|s| s.role == role) {
            Some(slot) => {
                slot.child = Some(child);
                slot.restart_at = None;
                slot.started_at = now;
                slot.killed_for = None;
            }
            None => self.slots.push(Slot {
                role,
                child: Some(child),
                restarts: 0,
                recent_restarts: 0,
                started_at: now,
                restart_at: None,
                killed_for: None,
            }),
        }
        tracing::info!(%role, pid, "started");
        Ok(pid)
    }

    /// A new ticket for spawned actor `id`, in its file (0600, in a 0700 directory) for the
    /// process about to start: the ticket of the one before no longer admits anyone.
    fn write_ticket(&self, id: u32) -> Result<()> {
        use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
        let dir = RunDir::new(&self.spec.run_dir);
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir.tickets())
            .context("creating the tickets directory")?;
        std::fs::set_permissions(dir.tickets(), std::fs::Permissions::from_mode(0o700))
            .context("making the tickets directory private")?;
        let ticket = self.spec.tickets.renew(id)?;
        psqd_core::durable::write_atomic_with_mode(
            &dir.ticket(id),
            ticket.expose().as_bytes(),
            0o600,
        )
        .with_context(|| format!("writing actor {id}'s ticket"))
    }

    /// Notices dead children and restarts them when their backoff has passed. A child that
    /// died more than `max_restarts` times without running for `stable_after` in between
    /// fails the run.
    pub fn poll(&mut self, stopping: bool) -> Result<Vec<ChildEvent>> {
        let mut events = Vec::new();
        let mut to_start = Vec::new();
        for slot in &mut self.slots {
            if let Some(child) = &mut slot.child {
                if let Some(status) = child.try_wait().context("waiting for a child")? {
                    slot.child = None;
                    if stopping {
                        continue;
                    }
                    let status = match slot.killed_for.take() {
                        Some(why) => format!("{status}, killed: {why}"),
                        None => status.to_string(),
                    };
                    let ran = slot.started_at.elapsed();
                    if ran >= self.spec.stable_after && slot.recent_restarts > 0 {
                        tracing::info!(role = %slot.role, ran_s = ran.as_secs_f64(), "the child had recovered; its restart budget starts over");
                        slot.recent_restarts = 0;
                    }
                    events.push(ChildEvent::Died {
                        role: slot.role,
                        status: status.clone(),
                    });
                    if slot.recent_restarts >= self.spec.max_restarts {
                        bail!(
                            "the {} died {} times in a row (last: {status}); giving up",
                            slot.role,
                            slot.recent_restarts + 1
                        );
                    }
                    let delay =
                        self.spec.backoff * 2u32.saturating_pow(slot.recent_restarts.min(8));
                    slot.restart_at = Some(Instant::now() + delay);
                    tracing::warn!(role = %slot.role, %status, ?delay, "child died; restarting");
                }
            } else if !stopping && slot.restart_at.is_some_and(|t| Instant::now() >= t) {
                slot.restarts += 1;
                slot.recent_restarts += 1;
                to_start.push((slot.role, slot.restarts));
            }
        }
        for (role, restarts) in to_start {
            let pid = self.start(role)?;
            events.push(ChildEvent::Restarted {
                role,
                restarts,
                pid,
            });
        }
        Ok(events)
    }

    /// Kills the running child for `role` with SIGKILL (it stopped making progress; a stopped
    /// process dies of it too); the next [`poll`](Self::poll) reports it dead, with `why`, and
    /// restarts it like any other death.
    pub fn kill(&mut self, role: Role, why: String) {
        if let Some(slot) = self.slots.iter_mut().find(|s| s.role == role)
            && let Some(child) = &mut slot.child
            && slot.killed_for.is_none()
        {
            tracing::warn!(%role, pid = child.id(), why, "killing a child that makes no progress");
            let _ = child.kill();
            slot.killed_for = Some(why);
        }
    }

    /// The running children not already being killed: role, pid, and when each started.
    pub fn running(&self) -> Vec<(Role, u32, Instant)> {
        self.slots
            .iter()
            .filter(|s| s.killed_for.is_none())
            .filter_map(|s| Some((s.role, s.child.as_ref()?.id(), s.started_at)))
            .collect()
    }

    /// Pid of the running child for `role`.
    pub fn pid(&self, role: Role) -> Option<u32> {
        self.slots
            .iter()
            .find(|s| s.role == role)?
            .child
            .as_ref()
            .map(Child::id)
    }

    /// Whether any actor child is still running.
    pub fn actors_running(&mut self) -> bool {
        self.slots
            .iter_mut()
            .filter(|s| matches!(s.role, Role::Actor(_)))
            .any(|s| match &mut s.child {
                Some(c) => matches!(c.try_wait(), Ok(None)),
                None => false,
            })
    }

    /// Restarts so far per role.
    pub fn restarts(&self, role: Role) -> u32 {
        self.slots
            .iter()
            .find(|s| s.role == role)
            .map_or(0, |s| s.restarts)
    }

    /// Waits up to `grace` for every child to exit on its own (they were told to stop), then
    /// sends SIGTERM, then SIGKILL. Returns only when no child is left.
    pub fn shutdown(&mut self, grace: Duration) {
        let deadline = Instant::now() + grace;
        let mut termed = false;
        loop {
            let mut alive = 0;
            for slot in &mut self.slots {
                if let Some(child) = &mut slot.child {
                    match child.try_wait() {
                        Ok(Some(_)) | Err(_) => slot.child = None,
                        Ok(None) => alive += 1,
                    }
                }
            }
            if alive == 0 {
                return;
            }
            let now = Instant::now();
            if now >= deadline + Duration::from_secs(3) {
                for slot in &mut self.slots {
                    if let Some(mut child) = slot.child.take() {
                        let _ = child.kill();
                        let _ = child.wait();
                    }
                }
                return;
            }
            if now >= deadline && !termed {
                for slot in &self.slots {
                    if let Some(child) = &slot.child {
                        // SAFETY: plain syscall on a pid we own (not yet reaped).
                        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
                    }
                }
                termed = true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        for slot in &mut self.slots {
            if let Some(mut child) = slot.child.take() {
                let _ = child.kill();
                let _ = child.wait();
            }
        }
        // The children are gone, so their pipes end; what they wrote last reaches their logs.
        // (A grandchild that still holds a pipe is not waited for past 2 s.)
        let until = Instant::now() + Duration::from_secs(2);
        while self.logs.iter().any(|t| !t.is_finished()) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bin dir whose `actor` and `learner` are shell scripts with the given bodies.
    fn fake_bins(tag: &str, actor: &str, learner: &str) -> PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("psqd-sup-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        for (name, body) in [("actor", actor), ("learner", learner)] {
            let path = dir.join(name);
            std::fs::write(&path, format!("#!/bin/sh\n{body}\n")).unwrap();
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
        dir
    }

    fn supervisor(bins: &Path, stable_after: Duration) -> Supervisor {
        Supervisor::new(SpawnSpec {
            tls_ca: None,
            insecure: false,
            bin_dir: bins.to_owned(),
            coordinator: "127.0.0.1:1".into(),
            run_id: "r-test".into(),
            tickets: Default::default(),
            run_dir: bins.join("run"),
            max_restarts: 2,
            backoff: Duration::from_millis(1),
            stable_after,
        })
        .unwrap()
    }

    /// Polls for `d`, returning the events or the error that ended the polling.
    fn poll_for(sup: &mut Supervisor, d: Duration) -> (Vec<ChildEvent>, Option<String>) {
        let end = Instant::now() + d;
        let mut events = Vec::new();
        while Instant::now() < end {
            match sup.poll(false) {
                Ok(e) => events.extend(e),
                Err(e) => return (events, Some(e.to_string())),
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        (events, None)
    }

    #[test]
    fn a_child_that_keeps_dying_fails_the_run_but_one_that_ran_stably_gets_its_budget_back() {
        let bins = fake_bins("budget", "sleep 0.25", "exit 3");
        let mut sup = supervisor(&bins, Duration::from_millis(150));
        sup.start(Role::Learner).unwrap();
        let (_, err) = poll_for(&mut sup, Duration::from_secs(5));
        let err = err.expect("a learner that dies at once fails the run");
        assert!(err.contains("the learner died 3 times in a row"), "{err}");
        drop(sup);
        // Each actor process runs longer than `stable_after`: far more restarts than the
        // budget of 2, and the run goes on.
        let mut sup = supervisor(&bins, Duration::from_millis(150));
        sup.start(Role::Actor(0)).unwrap();
        let (_, err) = poll_for(&mut sup, Duration::from_millis(1500));
        assert_eq!(err, None);
        assert!(
            sup.restarts(Role::Actor(0)) > 2,
            "{}",
            sup.restarts(Role::Actor(0))
        );
        std::fs::remove_dir_all(&bins).unwrap();
    }

    #[test]
    fn a_killed_child_is_reported_with_why_and_restarted() {
        let bins = fake_bins("kill", "sleep 30", "sleep 30");
        let mut sup = supervisor(&bins, Duration::from_secs(60));
        let pid = sup.start(Role::Actor(1)).unwrap();
        assert_eq!(sup.running().len(), 1);
        sup.kill(Role::Actor(1), "no progress for 3.0 s".into());
        assert!(
            sup.running().is_empty(),
            "a child being killed is not judged again"
        );
        let (events, err) = poll_for(&mut sup, Duration::from_millis(300));
        assert_eq!(err, None);
        assert!(
            events.iter().any(|e| matches!(e, ChildEvent::Died { status, .. } if status.contains("killed: no progress for 3.0 s"))),
            "{events:?}"
        );
        assert!(
            events
                .iter()
                .any(|e| matches!(e, ChildEvent::Restarted { restarts: 1, .. }))
        );
        assert_ne!(sup.pid(Role::Actor(1)), Some(pid));
        sup.shutdown(Duration::from_millis(10));
        std::fs::remove_dir_all(&bins).unwrap();
    }
}
