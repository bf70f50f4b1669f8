//! Starting an env server as a child process: the user's command with `--listen 127.0.0.1:0
//! --num-envs N` appended (`--listen unix:PATH` for the local socket, PATH in a fresh
//! directory only this user can enter, removed with the handle), its bound address read from
//! the line `psqd-env-server listening on HOST:PORT` (or `unix:PATH`) on its stdout. Its stderr is passed on to ours line by line (the last lines are
//! kept for the error that reports its death). The child dies with its parent
//! (`PR_SET_PDEATHSIG`) and with this handle.

use super::super::EnvError;
use psqd_run::config::EnvProtocol;
use std::io::{BufRead, BufReader, Read};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, mpsc};
use std::time::Duration;

/// The line a server prints once it listens, followed by its address.
pub const LISTENING: &str = "psqd-env-server listening on ";
/// Lines of a server's stderr kept for the error that reports its end.
const KEPT_LINES: usize = 8;

/// A running env server.
pub struct ServerProcess {
    child: Child,
    /// Where it listens, as it said: `HOST:PORT`, or the socket's path.
    pub addr: String,
    stderr_tail: Arc<Mutex<Vec<String>>>,
    /// The directory of its socket (`unix`), removed with the handle.
    socket_dir: Option<PathBuf>,
}

impl std::fmt::Debug for ServerProcess {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerProcess")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

impl ServerProcess {
    /// Starts `command` serving `num_envs` instances over `protocol` and waits up to
    /// `start_timeout` for its address. A server that exits first, says nothing in time, or
    /// listens elsewhere than asked is an error that quotes the end of its stderr.
    pub fn start(
        command: &[String],
        num_envs: u32,
        protocol: EnvProtocol,
        start_timeout: Duration,
    ) -> Result<Self, EnvError> {
        let (program, args) = command
            .split_first()
            .ok_or_else(|| EnvError::Server("env_server.command is empty".into()))?;
        let (listen, socket_dir) = match protocol {
            EnvProtocol::Grpc => ("127.0.0.1:0".to_owned(), None),
            EnvProtocol::Unix => {
                let dir = socket_dir()?;
                (
                    format!("unix:{}", dir.join("env.sock").display()),
                    Some(dir),
                )
            }
        };
        let mut cmd = Command::new(program);
        cmd.args(args)
            .args(["--listen", &listen, "--num-envs", &num_envs.to_string()])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            // Out of the terminal's process group: a Ctrl-C reaches psqd, which stops the
            // server itself once it has stopped stepping.
            .process_group(0);
        // SAFETY: prctl is async-signal-safe and touches only the child's own state.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        let remove_dir = || {
            if let Some(d) = &socket_dir {
                let _ = std::fs::remove_dir_all(d);
            }
        };
        let mut child = cmd.spawn().map_err(|e| {
            remove_dir();
            EnvError::Server(format!("cannot start env server {command:?}: {e}"))
        })?;
        let stderr_tail = Arc::new(Mutex::new(Vec::new()));
        forward_stderr(child.stderr.take().expect("piped"), stderr_tail.clone());
        let (tx, rx) = mpsc::channel();
        let stdout = child.stdout.take().expect("piped");
        std::thread::Builder::new()
            .name("env-server-stdout".into())
            .spawn(move || {
                let mut told = false;
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    if !told && let Some(addr) = line.strip_prefix(LISTENING) {
                        told = true;
                        let _ = tx.send(addr.trim().to_owned());
                    } else {
                        tracing::info!(target: "env_server", "{line}");
                    }
                }
            })
            .map_err(|e| EnvError::Server(format!("cannot read the env server's stdout: {e}")))?;
        let mut server = Self {
            child,
            addr: String::new(),
            stderr_tail,
            socket_dir,
        };
        match rx.recv_timeout(start_timeout) {
            Ok(addr) => match (protocol, addr.strip_prefix("unix:")) {
                (EnvProtocol::Grpc, None) => {
                    server.addr = addr;
                    Ok(server)
                }
                (EnvProtocol::Unix, Some(path)) if addr == listen => {
                    server.addr = path.to_owned();
                    Ok(server)
                }
                _ => Err(EnvError::Server(format!(
                    "env server {command:?} was asked to listen on {listen} \
                     (env_server.protocol = {protocol:?}) and listens on {addr}: does it speak \
                     that protocol?{}",
                    server.tail()
                ))),
            },
            Err(mpsc::RecvTimeoutError::Timeout) => Err(EnvError::Server(format!(
                "env server {command:?} did not print `{LISTENING}HOST:PORT` within {start_timeout:?}{}",
                server.tail()
            ))),
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                // It closed its stdout: it is exiting (or is made to).
                let mut status = None;
                for _ in 0..100 {
                    status = server.exited();
                    if status.is_some() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
                // Its stderr thread may still be passing on the last lines.
                std::thread::sleep(Duration::from_millis(50));
                Err(EnvError::Server(format!(
                    "env server {command:?} exited ({}) before it listened{}",
                    status.map_or("unknown status".into(), |s| s.to_string()),
                    server.tail()
                )))
            }
        }
    }

    /// The end of the server's stderr, as a suffix for an error message.
    pub fn tail(&self) -> String {
        let lines = self.stderr_tail.lock().expect("stderr tail");
        if lines.is_empty() {
            String::new()
        } else {
            format!("; its stderr ended with:\n  {}", lines.join("\n  "))
        }
    }

    /// The server's exit status, if it has exited.
    pub fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        if let Some(d) = &self.socket_dir {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// A fresh directory for one server's socket, which only this user can enter.
fn socket_dir() -> Result<PathBuf, EnvError> {
    use std::os::unix::fs::DirBuilderExt;
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let base = std::env::temp_dir();
    for _ in 0..100 {
        let dir = base.join(format!(
            "psqd-env-{}-{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::Relaxed)
        ));
        match std::fs::DirBuilder::new().mode(0o700).create(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => {
                return Err(EnvError::Server(format!(
                    "cannot make a directory for the env server's socket in {}: {e}",
                    base.display()
                )));
            }
        }
    }
    Err(EnvError::Server(format!(
        "cannot make a directory for the env server's socket in {}: every name was taken",
        base.display()
    )))
}

/// Passes the server's stderr on to ours, keeping the last lines.
fn forward_stderr(stderr: impl Read + Send + 'static, tail: Arc<Mutex<Vec<String>>>) {
    let _ = std::thread::Builder::new()
        .name("env-server-stderr".into())
        .spawn(move || {
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                eprintln!("env server: {line}");
                let mut t = tail.lock().expect("stderr tail");
                if t.len() == KEPT_LINES {
                    t.remove(0);
                }
                t.push(line);
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(script: &str) -> Vec<String> {
        vec!["sh".into(), "-c".into(), script.into(), "sh".into()]
    }

    #[test]
    fn the_address_comes_from_the_listening_line_and_the_flags_are_appended() {
        // `$@` is what psqd appends.
        let s = ServerProcess::start(
            &sh("echo starting; echo \"psqd-env-server listening on 127.0.0.1:4242 $*\"; sleep 5"),
            3,
            EnvProtocol::Grpc,
            Duration::from_secs(5),
        )
        .unwrap();
        assert_eq!(s.addr, "127.0.0.1:4242 --listen 127.0.0.1:0 --num-envs 3");
    }

    #[test]
    fn a_server_that_exits_or_stays_silent_is_an_error_quoting_its_stderr() {
        let e = ServerProcess::start(
            &sh("echo 'psqd-env-server: error: the action space Discrete(2) is not a Box' >&2; exit 2"),
            1,
            EnvProtocol::Grpc,
            Duration::from_secs(5),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("exited") && e.contains("is not a Box"), "{e}");
        let e = ServerProcess::start(
            &sh("sleep 5"),
            1,
            EnvProtocol::Grpc,
            Duration::from_millis(200),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("did not print"), "{e}");
        let e = ServerProcess::start(
            &["/no/such/server".into()],
            1,
            EnvProtocol::Grpc,
            Duration::from_secs(1),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("cannot start"), "{e}");
    }

    #[test]
    fn dropping_the_handle_ends_the_server() {
        let s = ServerProcess::start(
            &sh("echo 'psqd-env-server listening on 127.0.0.1:1'; exec sleep 30"),
            1,
            EnvProtocol::Grpc,
            Duration::from_secs(5),
        )
        .unwrap();
        let pid = s.pid() as i32;
        drop(s);
        // SAFETY: signal 0 only checks that the process exists.
        assert_ne!(
            unsafe { libc::kill(pid, 0) },
            0,
            "the server outlived its handle"
        );
    }

    /// The local socket: the server is asked for `unix:PATH` in a fresh private directory,
    /// which goes with the handle; one that listens elsewhere is refused.
    #[test]
    fn a_unix_server_gets_a_private_socket_path_and_must_listen_there() {
        use std::os::unix::fs::PermissionsExt;
        // `$2` is the listen argument psqd appends.
        let s = ServerProcess::start(
            &sh("echo \"psqd-env-server listening on $2\"; exec sleep 30"),
            1,
            EnvProtocol::Unix,
            Duration::from_secs(5),
        )
        .unwrap();
        let path = std::path::PathBuf::from(&s.addr);
        assert_eq!(path.file_name().unwrap(), "env.sock");
        let dir = path.parent().unwrap().to_owned();
        let mode = std::fs::metadata(&dir).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o700, "{}", dir.display());
        drop(s);
        assert!(!dir.exists(), "{} outlived its server", dir.display());
        let e = ServerProcess::start(
            &sh("echo 'psqd-env-server listening on 127.0.0.1:9'; exec sleep 30"),
            1,
            EnvProtocol::Unix,
            Duration::from_secs(5),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains("listens on 127.0.0.1:9") && e.contains("unix:"),
            "{e}"
        );
    }
}
