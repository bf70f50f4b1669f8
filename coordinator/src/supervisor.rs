//! The coordinator's children: the learner and the actors as real processes. A child that
//! dies is started again after a backoff that doubles per restart (the learner resumes from
//! the run's latest checkpoint); one that keeps dying fails the run. Every child gets
//! `PR_SET_PDEATHSIG`, so none outlives the coordinator even when it is killed with SIGKILL.

use anyhow::{Context, Result, bail};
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
    restarts: u32,
    /// When a dead child may be started again.
    restart_at: Option<Instant>,
}

/// What happened to the children since the last poll.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChildEvent {
    Died { role: Role, status: String },
    Restarted { role: Role, restarts: u32, pid: u32 },
}

/// How to start children.
#[derive(Debug, Clone)]
pub struct SpawnSpec {
    pub bin_dir: PathBuf,
    pub coordinator: String,
    pub run_id: String,
    pub token: String,
    pub run_dir: PathBuf,
    pub max_restarts: u32,
    pub backoff: Duration,
}

/// The set of children of one run.
#[derive(Debug)]
pub struct Supervisor {
    spec: SpawnSpec,
    slots: Vec<Slot>,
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
        })
    }

    fn command(&self, role: Role) -> Command {
        let s = &self.spec;
        let mut cmd = match role {
            Role::Learner => {
                let mut c = Command::new(s.bin_dir.join("learner"));
                c.arg("run")
                    .arg("--checkpoint-dir")
                    .arg(s.run_dir.join("checkpoints"));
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
        // The token travels in the environment, not on the command line other users can read.
        cmd.env("PSQD_TOKEN", &s.token);
        let log = s.run_dir.join("logs").join(match role {
            Role::Learner => "learner.log".to_owned(),
            Role::Actor(id) => format!("actor-{id}.log"),
        });
        let stderr = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .map(Stdio::from)
            .unwrap_or_else(|_| Stdio::null());
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr);
        // Own process group: a Ctrl-C at the terminal reaches the coordinator, which drains the
        // children in order, instead of killing them all mid-write.
        cmd.process_group(0);
        // SAFETY: prctl is async-signal-safe and touches no memory of the parent.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent may have died between fork and prctl.
                if libc::getppid() == 1 {
                    return Err(std::io::Error::other("coordinator already gone"));
                }
                Ok(())
            });
        }
        cmd
    }

    /// Starts a child for `role`.
    pub fn start(&mut self, role: Role) -> Result<u32> {
        std::fs::create_dir_all(self.spec.run_dir.join("logs"))
            .context("creating the logs directory")?;
        let child = self
            .command(role)
            .spawn()
            .with_context(|| format!("starting the {role}"))?;
        let pid = child.id();
        match self.slots.iter_mut().find(|s| s.role == role) {
            Some(slot) => {
                slot.child = Some(child);
                slot.restart_at = None;
            }
            None => self.slots.push(Slot {
                role,
                child: Some(child),
                restarts: 0,
                restart_at: None,
            }),
        }
        tracing::info!(%role, pid, "started");
        Ok(pid)
    }

    /// Notices dead children and restarts them when their backoff has passed. A child that
    /// died more than `max_restarts` times fails the run.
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
                    events.push(ChildEvent::Died {
                        role: slot.role,
                        status: status.to_string(),
                    });
                    if slot.restarts >= self.spec.max_restarts {
                        bail!(
                            "the {} died {} times (last: {status}); giving up",
                            slot.role,
                            slot.restarts + 1
                        );
                    }
                    let delay = self.spec.backoff * 2u32.saturating_pow(slot.restarts.min(8));
                    slot.restart_at = Some(Instant::now() + delay);
                    tracing::warn!(role = %slot.role, %status, ?delay, "child died; restarting");
                }
            } else if !stopping && slot.restart_at.is_some_and(|t| Instant::now() >= t) {
                slot.restarts += 1;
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
    }
}
