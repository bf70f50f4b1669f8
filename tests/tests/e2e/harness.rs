//! Starting the real binaries from tests: locating them, a coordinator process with its
//! address, signals, and checks that nothing is left behind — checks that first prove, on the
//! live run, that they look where its files and processes are ([`prove_scans_see`]).

use psqd_learner::replay::{Batch, ReplayBuffer};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The directory holding the workspace's binaries of this build (the test binary lives in
/// its `deps/`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_owned();
    for name in ["coordinator", "actor", "learner"] {
        assert!(
            dir.join(name).is_file(),
            "{} missing: run the suite with `cargo test --workspace` so the binaries are built",
            dir.join(name).display()
        );
    }
    dir
}

pub fn bin(name: &str) -> PathBuf {
    bin_dir().join(name)
}

/// A fresh directory under the system temp dir, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let p = std::env::temp_dir().join(format!("psqd-e2e-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).expect("temp dir");
        Self(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A running `coordinator up`, its stderr lines collected in the background.
pub struct Coordinator {
    pub child: Child,
    pub addr: String,
    lines: mpsc::Receiver<String>,
    pub log: Vec<String>,
}

/// Tiny budgets for tests: a full run in seconds.
pub fn tiny(extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = [
        "budgets.warmup_episodes=2",
        "budgets.pretrain_env_steps=3000",
        "budgets.adapt_env_steps=1000",
        "eval.random_starts=2",
        "supervision.checkpoint_every_s=1",
        "supervision.backoff_ms=100",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

/// Budgets and nets for fault-injection runs: the smallest run that still goes through every
/// phase with real processes (what is tested is what survives a fault, not what is learned).
pub fn fault(extra: &[&str]) -> Vec<String> {
    let mut v = tiny(&[
        "budgets.pretrain_env_steps=1500",
        "budgets.adapt_env_steps=400",
        "eval.random_starts=0",
        "learner.hidden=[16, 16]",
        "learner.sampler.grid.side=5",
        "learner.batch_size=32",
    ]);
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

impl Coordinator {
    /// Starts `coordinator up` on a free port with `--set` overrides; waits for its address.
    pub fn up(run_dir: &Path, args: &[&str], sets: &[String]) -> Self {
        Self::up_with_env(run_dir, args, sets, &[])
    }

    /// [`Coordinator::up`] with `env` set for the coordinator (and so its children).
    pub fn up_with_env(
        run_dir: &Path,
        args: &[&str],
        sets: &[String],
        env: &[(&str, &std::ffi::OsStr)],
    ) -> Self {
        let mut cmd = Command::new(bin("coordinator"));
        cmd.envs(env.iter().copied());
        cmd.arg("up")
            .arg("--run-dir")
            .arg(run_dir)
            .arg("--listen")
            .arg("127.0.0.1:0")
            .arg("--progress")
            .arg("lines");
        cmd.args(args);
        for s in sets {
            cmd.arg("--set").arg(s);
        }
        Self::spawn(cmd)
    }

    pub fn spawn(mut cmd: Command) -> Self {
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        cmd.env("RUST_LOG", "info");
        let mut child = cmd.spawn().expect("coordinator starts");
        let stderr = child.stderr.take().expect("piped");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut c = Self {
            child,
            addr: String::new(),
            lines: rx,
            log: Vec::new(),
        };
        let line = c.wait_for(|l| l.contains("status API on "), Duration::from_secs(30));
        c.addr = line
            .rsplit("status API on ")
            .next()
            .expect("address")
            .trim()
            .to_owned();
        c
    }

    /// Waits for a stderr line matching `pred` (panics with the log on timeout).
    pub fn wait_for(&mut self, pred: impl Fn(&str) -> bool, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self
                .lines
                .recv_timeout(left.min(Duration::from_millis(200)))
            {
                Ok(l) => {
                    let hit = pred(&l);
                    self.log.push(l.clone());
                    if hit {
                        return l;
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) if Instant::now() < deadline => {}
                Err(_) => panic!(
                    "no matching line within {timeout:?}; log:\n{}",
                    self.log.join("\n")
                ),
            }
        }
    }

    /// Waits for the coordinator to exit; returns its success and the full log.
    pub fn finish(self, timeout: Duration) -> (bool, Vec<String>) {
        let (status, log) = self.exit_status(timeout);
        (status.success(), log)
    }

    /// Waits for the coordinator to exit; returns how it exited and the full log.
    pub fn exit_status(mut self, timeout: Duration) -> (std::process::ExitStatus, Vec<String>) {
        let deadline = Instant::now() + timeout;
        loop {
            while let Ok(l) = self.lines.try_recv() {
                self.log.push(l);
            }
            if let Some(status) = self.child.try_wait().expect("wait") {
                std::thread::sleep(Duration::from_millis(100));
                while let Ok(l) = self.lines.try_recv() {
                    self.log.push(l);
                }
                return (status, std::mem::take(&mut self.log));
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!(
                    "coordinator did not finish within {timeout:?}; log:\n{}",
                    self.log.join("\n")
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Coordinator {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Pids of live `actor`/`learner` processes whose command line names `run_id`.
pub fn processes_of(run_id: &str) -> Vec<u32> {
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in dir.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
        let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
        let zombie = stat.split(") ").nth(1).is_some_and(|s| s.starts_with('Z'));
        // The run id as a whole word: `r…-1` must not match a run `r…-12136` of the same
        // second (the id ends in the coordinator's pid).
        if !zombie
            && format!("{cmdline} ").contains(&format!(" {run_id} "))
            && (cmdline.contains("actor run") || cmdline.contains("learner run"))
        {
            out.push(pid);
        }
    }
    out
}

/// iceoryx2 files of a run left anywhere it writes.
pub fn shm_files_of(run_id: &str) -> Vec<PathBuf> {
    // Every file of the run starts with its prefix, `psqd_<run id>_`; the delimiter keeps `r…-1`
    // from matching a run `r…-12136` of the same second.
    let file_prefix = psqd_transport::shm::run_prefix(run_id);
    let mut out = Vec::new();
    for root in ["/dev/shm", "/tmp/iceoryx2"] {
        let mut stack = vec![PathBuf::from(root)];
        while let Some(d) = stack.pop() {
            let Ok(rd) = std::fs::read_dir(&d) else {
                continue;
            };
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else if p
                    .file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with(&file_prefix))
                {
                    out.push(p);
                }
            }
        }
    }
    out
}

/// Proof that the leftover scans see a live run's processes and files where they are; only
/// [`prove_scans_see`] makes one, and [`assert_clean`] wants one, so a leftover check cannot
/// pass because it looks in the wrong place.
#[derive(Debug)]
pub struct SeenLive {
    pub run_id: String,
}

/// Waits (up to 60 s) until the run in `run_dir` is live and both scans find it: its child
/// processes, and its iceoryx2 files (the coordinator holds a node of the run's domain
/// whatever the transport).
pub fn prove_scans_see(run_dir: &Path) -> SeenLive {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let id = std::fs::read(run_dir.join("run_state.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|v| v["run_id"].as_str().map(str::to_owned));
        if let Some(id) = id {
            let procs = processes_of(&id);
            let files = shm_files_of(&id);
            if !procs.is_empty() && !files.is_empty() {
                return SeenLive { run_id: id };
            }
            assert!(
                Instant::now() < deadline,
                "the scans do not see live run {id}: processes {procs:?}, files {files:?}"
            );
        }
        assert!(
            Instant::now() < deadline,
            "{} never showed a live run",
            run_dir.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Asserts that a run seen live left no processes and no shared-memory files.
pub fn assert_clean(seen: &SeenLive) {
    let id = &seen.run_id;
    let deadline = Instant::now() + Duration::from_secs(5);
    while !processes_of(id).is_empty() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(
        processes_of(id),
        Vec::<u32>::new(),
        "children of run {id} outlived the coordinator"
    );
    assert_eq!(
        shm_files_of(id),
        Vec::<PathBuf>::new(),
        "shared-memory files of run {id} left behind"
    );
}

/// Polls `ok` every 50 ms until it holds; panics naming `what` after `timeout`.
pub fn wait_until(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !ok() {
        assert!(Instant::now() < deadline, "{what}: not within {timeout:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `kill(2)`.
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: a plain syscall; the pid belongs to a process this test started.
    let rc = unsafe { libc::kill(pid as libc::pid_t, sig) };
    assert_eq!(
        rc,
        0,
        "kill({pid}, {sig}): {}",
        std::io::Error::last_os_error()
    );
}

/// The pid a supervisor log line names (`… pid=123 …`).
pub fn pid_of(log_line: &str) -> u32 {
    log_line
        .split("pid=")
        .nth(1)
        .and_then(|s| s.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no pid in {log_line:?}"))
}

/// The checkpoints directory of a run.
pub fn checkpoints(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints")
}

/// The newest checkpoint written for `tag` (a phase's end, `periodic`, `interrupted`).
pub fn checkpoint_of(run_dir: &Path, tag: &str) -> Option<PathBuf> {
    psqd_learner::checkpoint::find(&checkpoints(run_dir), tag).expect("checkpoints readable")
}

/// Every transition in the replay of `dir`'s `tag` checkpoint, with its observation width and
/// number of subtasks.
pub fn replay_of(dir: &Path, tag: &str) -> (Batch, usize, usize) {
    let ck = checkpoint_of(dir, tag).unwrap_or_else(|| panic!("no {tag} checkpoint in {dir:?}"));
    let replay = ReplayBuffer::load(&ck.join("replay.bin")).expect("the checkpoint's replay");
    let mut b = Batch::default();
    replay.gather(&(0..replay.len()).collect::<Vec<_>>(), &mut b);
    let (obs_dim, _, n) = replay.dims();
    (b, obs_dim, n)
}

/// `coordinator status --json` of the run at `addr`.
pub fn status_of(addr: &str) -> serde_json::Value {
    status_json(&["--addr", addr])
}

/// `coordinator status --json` of the run in `run_dir`, found through its `endpoint.json`.
pub fn status_of_dir(run_dir: &Path) -> serde_json::Value {
    status_json(&["--run-dir", run_dir.to_str().expect("a UTF-8 path")])
}

/// `coordinator status --json ARGS`, which must succeed.
fn status_json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(bin("coordinator"))
        .args(["status", "--json"])
        .args(args)
        .output()
        .expect("coordinator status runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("status json")
}

/// Every file under `dir` with its bytes: two equal snapshots mean nothing was changed.
pub fn snapshot(dir: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("readable dir").flatten() {
            let p = e.path();
            if p.is_dir() {
                out.insert(p.clone(), Vec::new());
                stack.push(p);
            } else {
                out.insert(p.clone(), std::fs::read(&p).expect("readable file"));
            }
        }
    }
    out
}

/// Runs `coordinator up` with `args` to its end (a start that is refused); returns success
/// and stderr.
pub fn up_refused(args: &[&std::ffi::OsStr]) -> (bool, String) {
    let out = Command::new(bin("coordinator"))
        .arg("up")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("coordinator runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `coordinator up --resume DIR` on a free port, as a running coordinator.
pub fn resume(run_dir: &Path, sets: &[String]) -> Coordinator {
    let mut cmd = Command::new(bin("coordinator"));
    cmd.arg("up").arg("--resume").arg(run_dir).args([
        "--listen",
        "127.0.0.1:0",
        "--progress",
        "lines",
    ]);
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    Coordinator::spawn(cmd)
}

pub fn summary(run_dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(run_dir.join("summary.json")).expect("summary.json"))
        .expect("summary json")
}

/// The phases of a summary's evaluations, in order.
pub fn eval_phases(summary: &serde_json::Value) -> Vec<&str> {
    summary["evals"]
        .as_array()
        .expect("evals")
        .iter()
        .map(|e| e["phase"].as_str().expect("phase"))
        .collect()
}

/// Checks the shape of an evaluation in `summary.json` (`zero_shot_eval`, `final_eval`, `evals[]`).
pub fn assert_eval_shape(e: &serde_json::Value, subtasks: &[&str], fixed: usize) {
    for k in ["episodes", "violation_episodes", "violation_steps"] {
        assert!(e[k].is_u64(), "{k} in {e}");
    }
    for s in subtasks {
        assert!(e["returns"][s].is_number(), "returns.{s} in {e}");
    }
    let f = e["fixed_starts"].as_array().expect("fixed_starts");
    assert_eq!(f.len(), fixed);
    for x in f {
        assert!(
            x["start"].is_array() && x["final_obs"].is_array() && x["violation_steps"].is_u64(),
            "{x}"
        );
    }
}

/// The Python interpreter of the Python checks, shared with the other test binaries.
pub use psqd_tests::python_env;

/// `GET /metrics` of the run in `run_dir` (its address from `endpoint.json`): the status line
/// and the body.
pub fn scrape_metrics(run_dir: &Path) -> (String, String) {
    use std::io::{Read, Write};
    let endpoint: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("endpoint.json")).unwrap()).unwrap();
    let url = endpoint["metrics"]
        .as_str()
        .expect("endpoint.json names the metrics endpoint");
    let addr = url
        .strip_prefix("http://")
        .and_then(|u| u.strip_suffix("/metrics"))
        .unwrap_or_else(|| panic!("metrics endpoint {url}"));
    let mut conn = std::net::TcpStream::connect(addr).unwrap();
    conn.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    write!(conn, "GET /metrics HTTP/1.1\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut reply = String::new();
    conn.read_to_string(&mut reply).unwrap();
    let (head, body) = reply.split_once("\r\n\r\n").expect("an HTTP reply");
    (
        head.lines().next().unwrap_or("").to_owned(),
        body.to_owned(),
    )
}

/// The JSON lines of a file (an evaluation's episodes, …).
pub fn jsonl(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Subtasks of the default point-nav task: the first three of the environment's (its
/// `left_reach` and `summed` serve the four-priority run and the baselines).
pub const TASK_SUBTASKS: usize = 3;

/// The point-nav spec with the default task's subtasks, for tests that drive a learner
/// directly; its rewards and terminals are the first [`TASK_SUBTASKS`] of each step's.
pub fn task_spec() -> psqd_core::EnvSpec {
    use psqd_actors::env::Env as _;
    let mut spec = psqd_actors::env::PointNav::new().spec().clone();
    spec.subtasks.truncate(TASK_SUBTASKS);
    spec
}

/// A client of the run's coordinator at `addr`, as an actor on another host has it: a runtime
/// to drive it, the client, and the run's actors' token (from `run_dir`).
pub fn control_client(
    addr: &str,
    run_dir: &Path,
    run_id: &str,
) -> (
    tokio::runtime::Runtime,
    psqd_proto::v1::coordinator_client::CoordinatorClient<tonic::transport::Channel>,
    String,
) {
    let token = std::fs::read_to_string(run_dir.join("token")).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (client, _) = rt
        .block_on(psqd_transport::control::join_run(
            addr,
            None,
            false,
            Some(run_id),
            Duration::from_secs(10),
        ))
        .unwrap();
    (rt, client, token)
}

/// Registers as an actor (`id`, or the next free one) with the run's token, as an actor on
/// another host would (retrying until the learner registered); returns the answer and the token.
pub fn register_as(
    addr: &str,
    run_dir: &Path,
    run_id: &str,
    id: Option<u32>,
) -> (psqd_proto::v1::RegisterActorResponse, String) {
    use psqd_proto::v1 as pb;
    let (rt, mut client, token) = control_client(addr, run_dir, run_id);
    let mut reg = None;
    wait_until("the learner to register", Duration::from_secs(30), || {
        reg = rt
            .block_on(client.register_actor(pb::RegisterActorRequest {
                run_id: run_id.into(),
                token: token.clone(),
                actor_id: id,
                pid: std::process::id(),
                host: "forger".into(),
                transports: vec![pb::TransportKind::Grpc as i32],
                actor_credential: String::new(),
            }))
            .ok()
            .map(|r| r.into_inner());
        reg.is_some()
    });
    (reg.unwrap(), token)
}
