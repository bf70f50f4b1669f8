//! Actors on other hosts: three Linux network namespaces made by the test (as root), joined by
//! veth pairs — the coordinator and its learner in one, an actor in each of the other two — and
//! a tiny full run over TLS between them. On the way: the actors' token cannot make learner
//! calls or stop the run, clear text is not served, one actor host's link goes down and comes
//! back (the run goes on, the coordinator marks that actor lost, then live again), and the
//! learner is killed with SIGKILL (both remote actors reconnect to its successor, and everything
//! they sent on the new connections is taken in: their sinks close only when it was).

use crate::harness::*;
use psqd_proto::v1 as pb;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The coordinator's host address (on its loopback; each actor host routes to it through its
/// own link).
const HOST_C: &str = "10.213.0.1";

/// Runs `ip ARGS`, which must succeed.
fn ip(args: &[&str]) {
    let out = Command::new("ip")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run `ip` (iproute2 is needed, as root): {e}"));
    assert!(
        out.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Three namespaces: `c` (coordinator) and `a1`, `a2` (actor hosts), with `c`–`a1` and `c`–`a2`
/// veth links on their own subnets. Removed (with their links) on drop.
struct Hosts {
    c: String,
    a: [String; 2],
    /// The coordinator host's ends of the actor hosts' links (for cutting one: a link set down
    /// loses the routes through it on its own side, so the actor hosts' ends stay up and keep
    /// their route to the coordinator, as a cable pulled elsewhere would leave them).
    c_if: [String; 2],
}

impl Hosts {
    fn create() -> Self {
        // SAFETY: a plain syscall.
        assert_eq!(
            unsafe { libc::geteuid() },
            0,
            "this test makes network namespaces and veth pairs: run it as root (CI does)"
        );
        let n = std::process::id() % 100_000;
        let hosts = Self {
            c: format!("psqd-c-{n}"),
            a: [format!("psqd-a1-{n}"), format!("psqd-a2-{n}")],
            c_if: [format!("psc1-{n}"), format!("psc2-{n}")],
        };
        for ns in std::iter::once(&hosts.c).chain(&hosts.a) {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
            ip(&["netns", "add", ns]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        ip(&[
            "-n",
            &hosts.c,
            "addr",
            "add",
            &format!("{HOST_C}/32"),
            "dev",
            "lo",
        ]);
        for (i, (ns, c_if)) in hosts.a.iter().zip(&hosts.c_if).enumerate() {
            let a_if = &format!("psa{}-{n}", i + 1);
            let subnet = i + 1;
            ip(&[
                "link", "add", c_if, "netns", &hosts.c, "type", "veth", "peer", "name", a_if,
                "netns", ns,
            ]);
            ip(&[
                "-n",
                &hosts.c,
                "addr",
                "add",
                &format!("10.213.{subnet}.1/24"),
                "dev",
                c_if,
            ]);
            ip(&["-n", &hosts.c, "link", "set", c_if, "up"]);
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("10.213.{subnet}.2/24"),
                "dev",
                a_if,
            ]);
            ip(&["-n", ns, "link", "set", a_if, "up"]);
            ip(&[
                "-n",
                ns,
                "route",
                "add",
                &format!("{HOST_C}/32"),
                "via",
                &format!("10.213.{subnet}.1"),
            ]);
        }
        hosts
    }

    /// `cmd` run inside namespace `ns`.
    fn exec(ns: &str, program: &Path) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", ns]).arg(program);
        cmd
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in std::iter::once(&self.c).chain(&self.a) {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
        }
    }
}

/// A remote actor process, its stderr in a file.
struct RemoteActor {
    child: Child,
    log: PathBuf,
}

impl RemoteActor {
    fn start(ns: &str, dir: &Path, name: &str) -> Self {
        let log = dir.join(format!("{name}.log"));
        let mut cmd = Hosts::exec(ns, &bin("actor"));
        cmd.args(["run", "--coordinator", &format!("{HOST_C}:50051")])
            .arg("--token-file")
            .arg(dir.join("actor.token"))
            .arg("--ca")
            .arg(dir.join("tls/ca.pem"))
            .args(["--coordinator-timeout-s", "60"])
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).expect("actor log"));
        Self {
            child: cmd.spawn().expect("remote actor starts"),
            log,
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for RemoteActor {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `coordinator status --json` asked from inside the coordinator's host (the address in
/// endpoint.json is that host's, and the CA comes from the run).
fn status_in(ns: &str, run_dir: &Path) -> serde_json::Value {
    let out = Hosts::exec(ns, &bin("coordinator"))
        .args(["status", "--json", "--run-dir"])
        .arg(run_dir)
        .output()
        .expect("coordinator status runs");
    assert!(
        out.status.success(),
        "status: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("status json")
}

/// The status entry of the actor process `pid`, if the coordinator lists it.
fn actor_entry(status: &serde_json::Value, pid: u32) -> Option<serde_json::Value> {
    status["actors"]
        .as_array()?
        .iter()
        .find(|a| a["pid"].as_u64() == Some(u64::from(pid)))
        .cloned()
}

/// Runs `f` on a thread inside network namespace `ns` (`setns` moves only the calling thread),
/// with a tokio runtime there.
fn in_netns<T: Send + 'static>(
    ns: &str,
    f: impl FnOnce(&tokio::runtime::Runtime) -> T + Send + 'static,
) -> T {
    let path = format!("/var/run/netns/{ns}");
    std::thread::spawn(move || {
        let file = std::fs::File::open(&path).expect("the namespace's file");
        // SAFETY: setns on a file descriptor this thread holds open; it moves this thread only.
        let rc = unsafe { libc::setns(std::os::fd::AsRawFd::as_raw_fd(&file), libc::CLONE_NEWNET) };
        assert_eq!(rc, 0, "setns: {}", std::io::Error::last_os_error());
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        f(&rt)
    })
    .join()
    .expect("the thread in the namespace")
}

#[test]
fn remote_actor_hosts_over_tls_survive_a_cut_link_and_a_killed_learner() {
    let hosts = Hosts::create();
    let tmp = TempDir::new("remote-hosts");
    let dir = tmp.0.clone();
    let run_dir = dir.join("run");
    let ok = Command::new(bin("coordinator"))
        .args(["certs", "--host", HOST_C, "--out"])
        .arg(dir.join("tls"))
        .status()
        .expect("coordinator certs");
    assert!(ok.success());
    let ok = Command::new(bin("coordinator"))
        .args(["token", "--out"])
        .arg(dir.join("actor.token"))
        .status()
        .expect("coordinator token");
    assert!(ok.success());
    let token = std::fs::read_to_string(dir.join("actor.token"))
        .unwrap()
        .trim()
        .to_owned();
    let tls = |f: &str| dir.join("tls").join(f).display().to_string();
    let sets = fault(&[
        "transport=\"grpc\"",
        "actors=0",
        &format!("listen=\"{HOST_C}:50051\""),
        &format!("learner_listen=\"{HOST_C}:50052\""),
        &format!("tls.cert=\"{}\"", tls("server.pem")),
        &format!("tls.key=\"{}\"", tls("server.key")),
        &format!("tls.ca=\"{}\"", tls("ca.pem")),
        &format!("actor_token_file=\"{}\"", dir.join("actor.token").display()),
        // Long enough a pre-training for the faults below; they wait on what they see, and
        // fail, saying so, if the phase ended first.
        "budgets.pretrain_env_steps=250000",
        "supervision.heartbeat_timeout_ms=1500",
    ]);
    let mut cmd = Hosts::exec(&hosts.c, &bin("coordinator"));
    cmd.arg("up")
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--progress", "lines"]);
    for s in &sets {
        cmd.arg("--set").arg(s);
    }
    let coordinator = Coordinator::spawn(cmd);
    assert_eq!(coordinator.addr, format!("{HOST_C}:50051"));
    let coordinator_pid = coordinator.child.id();
    let actors = [
        RemoteActor::start(&hosts.a[0], &dir, "actor-a1"),
        RemoteActor::start(&hosts.a[1], &dir, "actor-a2"),
    ];
    let pids = [actors[0].child.id(), actors[1].child.id()];
    let steps_of = |i: usize| -> u64 {
        actor_entry(&status_in(&hosts.c, &run_dir), pids[i])
            .and_then(|a| a["env_steps"].as_u64())
            .unwrap_or(0)
    };
    let in_pretrain = |what: &str| {
        let s = status_in(&hosts.c, &run_dir);
        assert!(
            s["phase"]
                .as_str()
                .is_some_and(|p| p.starts_with("pretrain")),
            "pre-training ended before {what} ({}): raise budgets.pretrain_env_steps",
            s["phase"]
        );
    };
    wait_until(
        "both remote actors streaming",
        Duration::from_secs(60),
        || steps_of(0) > 0 && steps_of(1) > 0,
    );

    // The actors' token is for actors only; a wrong one for nothing; clear text is not served.
    let (run_id, c_ns) = (
        status_in(&hosts.c, &run_dir)["run_id"]
            .as_str()
            .unwrap()
            .to_owned(),
        hosts.a[0].clone(),
    );
    let ca = PathBuf::from(tls("ca.pem"));
    let (tok, rid) = (token.clone(), run_id.clone());
    let codes = in_netns(&c_ns, move |rt| {
        let tls = psqd_transport::tls::ClientTls::read(&ca).unwrap();
        let addr = format!("{HOST_C}:50051");
        let mut client = rt
            .block_on(psqd_transport::control::connect_coordinator(
                &addr,
                Some(&tls),
                Duration::from_secs(10),
            ))
            .expect("the coordinator over TLS from an actor host");
        let mut codes = Vec::new();
        for token in [tok.as_str(), "0123456789abcdef0123456789abcdef"] {
            let stop = rt.block_on(client.stop_run(pb::StopRunRequest {
                run_id: rid.clone(),
                token: token.into(),
            }));
            let beat = rt.block_on(client.learner_heartbeat(pb::LearnerReport {
                run_id: rid.clone(),
                token: token.into(),
                ..Default::default()
            }));
            let register = rt.block_on(client.register_learner(pb::RegisterLearnerRequest {
                run_id: rid.clone(),
                token: token.into(),
                pid: 1,
                listen_addr: "10.213.1.2:9".into(),
                ..Default::default()
            }));
            codes.push([
                stop.err().map(|e| e.code()),
                beat.err().map(|e| e.code()),
                register.err().map(|e| e.code()),
            ]);
        }
        let plain = rt.block_on(async {
            let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
                .unwrap()
                .connect_timeout(Duration::from_secs(5))
                .timeout(Duration::from_secs(5))
                .connect()
                .await;
            match channel {
                Err(_) => true,
                Ok(ch) => psqd_proto::v1::coordinator_client::CoordinatorClient::new(ch)
                    .get_status(pb::GetStatusRequest {})
                    .await
                    .is_err(),
            }
        });
        (codes, plain)
    });
    let denied = Some(tonic::Code::PermissionDenied);
    let unauth = Some(tonic::Code::Unauthenticated);
    assert_eq!(
        codes.0[0], [denied; 3],
        "the actors' token on learner calls"
    );
    assert_eq!(codes.0[1], [unauth; 3], "a wrong token on learner calls");
    assert!(
        codes.1,
        "a clear-text client got an answer from the TLS server"
    );
    in_pretrain("the token checks");
    let s = status_in(&hosts.c, &run_dir);
    assert!(
        s["actors"].as_array().unwrap().len() == 2,
        "the refused calls changed the run: {s}"
    );

    // Actor host 2's link goes down: the run goes on with actor 1; the coordinator marks actor
    // 2 lost, and live again once the link is back.
    ip(&["-n", &hosts.c, "link", "set", &hosts.c_if[1], "down"]);
    let cut_at = Instant::now();
    wait_until(
        "the coordinator to mark the cut actor lost",
        Duration::from_secs(20),
        || {
            actor_entry(&status_in(&hosts.c, &run_dir), pids[1])
                .is_some_and(|a| a["alive"] == serde_json::Value::Bool(false))
        },
    );
    let before = steps_of(0);
    wait_until(
        "the other actor to go on meanwhile",
        Duration::from_secs(20),
        || steps_of(0) > before,
    );
    in_pretrain("the link came back");
    ip(&["-n", &hosts.c, "link", "set", &hosts.c_if[1], "up"]);
    let cut_for = cut_at.elapsed();
    let cut_steps = steps_of(1);
    wait_until(
        "the cut actor to be live again and stepping",
        Duration::from_secs(30),
        || {
            let s = status_in(&hosts.c, &run_dir);
            actor_entry(&s, pids[1]).is_some_and(|a| {
                a["alive"] == serde_json::Value::Bool(true)
                    && a["env_steps"].as_u64().unwrap_or(0) > cut_steps
            })
        },
    );
    in_pretrain("the cut actor was back");

    // The learner is killed: both remote actors reconnect to the one the coordinator restarts.
    let out = Hosts::exec(&hosts.c, Path::new("pgrep"))
        .args(["-P", &coordinator_pid.to_string(), "-x", "learner"])
        .output()
        .expect("pgrep");
    let learner: u32 = String::from_utf8_lossy(&out.stdout)
        .trim()
        .parse()
        .unwrap_or_else(|_| panic!("no learner child of {coordinator_pid}: {out:?}"));
    signal(learner, libc::SIGKILL);
    wait_until(
        "both remote actors to reconnect to the restarted learner",
        Duration::from_secs(60),
        || {
            actors
                .iter()
                .all(|a| a.log().contains("reconnected to the learner"))
        },
    );

    let status_text = status_in(&hosts.c, &run_dir).to_string();
    let (ok, log) = coordinator.finish(Duration::from_secs(240));
    assert!(ok, "the run failed:\n{}", log.join("\n"));
    assert!(
        log.iter().any(|l| l.contains("learner restarted")),
        "the learner was not restarted:\n{}",
        log.join("\n")
    );
    let summary = summary(&run_dir);
    assert_eq!(
        eval_phases(&summary),
        ["zero_shot_eval", "eval[2]", "final_eval"]
    );
    for (i, mut a) in actors.into_iter().enumerate() {
        let deadline = Instant::now() + Duration::from_secs(30);
        let status = loop {
            if let Some(s) = a.child.try_wait().expect("wait") {
                break s;
            }
            assert!(Instant::now() < deadline, "remote actor {i} did not stop");
            std::thread::sleep(Duration::from_millis(100));
        };
        let text = a.log();
        assert!(status.success(), "remote actor {i} failed:\n{text}");
        let stopped = text
            .lines()
            .find(|l| l.contains("actor stopped"))
            .unwrap_or_else(|| panic!("remote actor {i} did not report stopping:\n{text}"));
        // Its sink closed only after the learner confirmed every transition of the last
        // connection; the line counts the reconnects.
        assert!(
            stopped.contains("undelivered=0") && !stopped.contains("reconnects=0"),
            "remote actor {i}: {stopped}"
        );
    }
    // No token in any log, in the status, or in the config the run wrote.
    let control = std::fs::read_to_string(run_dir.join("control.token")).unwrap();
    let mut texts = vec![
        ("the coordinator's log".to_owned(), log.join("\n")),
        ("the status".to_owned(), status_text),
        (
            "config.toml".to_owned(),
            std::fs::read_to_string(run_dir.join("config.toml")).unwrap(),
        ),
    ];
    for entry in std::fs::read_dir(run_dir.join("logs")).unwrap() {
        let path = entry.unwrap().path();
        texts.push((
            path.display().to_string(),
            std::fs::read_to_string(&path).unwrap(),
        ));
    }
    for name in ["actor-a1.log", "actor-a2.log"] {
        texts.push((
            name.into(),
            std::fs::read_to_string(dir.join(name)).unwrap(),
        ));
    }
    for (what, text) in &texts {
        for secret in [token.as_str(), control.trim()] {
            assert!(!text.contains(secret), "a token in {what}");
        }
    }
    eprintln!("link cut for {cut_for:?}; learner {learner} killed and replaced");
}
