//! `[env_server]`: an environment served by another process (`proto/psqd/v1/env.proto`), in any
//! language. Each process that steps the environment (every actor, the coordinator's evaluation,
//! `actor rollout`) starts a server of its own from `command`, or reaches one at `address`.
//! `spec` is what the server said it serves; `coordinator up` asks it and writes it into the
//! run's resolved config, so the learner sizes its nets without a server, and every later
//! connection is checked against it.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};
use std::net::ToSocketAddrs;

/// Most values of an observation or an action vector a served environment may declare.
pub const MAX_DIM: usize = 1024;
/// Most instances one server steps per round trip.
pub const MAX_NUM_ENVS: u32 = 256;
/// Longest path of a Unix socket (`sockaddr_un` holds 108 bytes with the terminating NUL).
pub const MAX_SOCKET_PATH: usize = 107;

/// How the calls of `psqd.v1.EnvServer` reach the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvProtocol {
    /// gRPC over TCP: any host, any language with a gRPC library.
    #[default]
    Grpc,
    /// The same messages, each framed by its length, over a Unix socket on this host
    /// (`docs/your-own-task.md`, "The local socket"): no HTTP/2 stack on either side.
    Unix,
}

/// How to reach the served environment, and what it serves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvServerConfig {
    /// The command that starts a server, as argv (e.g. `["python3", "python/serve.py", "--env",
    /// "MountainCarContinuous-v0"]`), run in the coordinator's working directory; psqd appends
    /// `--listen 127.0.0.1:0 --num-envs N` and reads the bound address from its stdout. Each
    /// process gets a server of its own, restarted if it dies or hangs.
    pub command: Vec<String>,
    /// The address of a server that is already running, instead of `command`: every process
    /// connects to it. `HOST:PORT` for gRPC, which beyond loopback needs `insecure = true` (the
    /// protocol runs without TLS); the socket's absolute path for `protocol = "unix"`.
    pub address: String,
    /// `grpc`, or `unix`: the same calls over a Unix socket, for a server on this host
    /// (`python/serve.py` speaks both). A started server is then asked to listen with
    /// `--listen unix:PATH`, on a fresh socket in a directory of its own.
    pub protocol: EnvProtocol,
    /// Instances one server steps in lockstep for an actor (one round trip steps them all).
    /// Evaluation steps one.
    pub num_envs: u32,
    /// A reset or step that takes longer than this means the server hangs: it is killed and
    /// started again (a server at `address` is reconnected to).
    pub timeout_ms: u64,
    /// How long a started server may take to print its address.
    pub start_timeout_ms: u64,
    /// Restarts of its server one process makes before it gives up with the server's error.
    pub max_restarts: u32,
    /// Steps after which psqd truncates an episode when the server truncates none (its
    /// `horizon` is 0); 0: the server's own horizon.
    pub horizon: u32,
    /// What the server serves, as it said. Written by `coordinator up`; leave it out.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub spec: Option<ServedSpec>,
}

impl Default for EnvServerConfig {
    fn default() -> Self {
        Self {
            command: Vec::new(),
            address: String::new(),
            protocol: EnvProtocol::Grpc,
            num_envs: 8,
            timeout_ms: 10_000,
            start_timeout_ms: 60_000,
            max_restarts: 3,
            horizon: 0,
            spec: None,
        }
    }
}

/// The spec a server declared (its `GetSpec`), with the horizon psqd truncates at.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServedSpec {
    /// The server's name for its environment (e.g. a Gymnasium id).
    pub name: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// The reward vector's component names, in its order.
    pub rewards: Vec<String>,
    /// Further per-step values (costs, `info` entries), in the order they are sent.
    #[serde(default)]
    pub signals: Vec<String>,
    /// Episodes are truncated after this many steps.
    pub horizon: u32,
    /// Length of a start state evaluation can reset to; 0: none.
    #[serde(default)]
    pub state_dim: usize,
    /// The server draws exploring starts uniformly over the state space.
    #[serde(default)]
    pub uniform_reset: bool,
    /// Evaluation's fixed starts, `state_dim` values each.
    #[serde(default)]
    pub fixed_starts: Vec<Vec<f32>>,
    /// The env's own action box, for the record (psqd acts in [-1, 1]).
    #[serde(default)]
    pub action_low: Vec<f32>,
    #[serde(default)]
    pub action_high: Vec<f32>,
}

impl ServedSpec {
    /// Index of a reward component by name.
    pub fn reward_index(&self, name: &str) -> Option<usize> {
        self.rewards.iter().position(|r| r == name)
    }

    /// Index of a signal by name.
    pub fn signal_index(&self, name: &str) -> Option<usize> {
        self.signals.iter().position(|s| s == name)
    }

    /// Whether a server that now declares `other` still serves what this run was set up for:
    /// the same dimensions, components and signals (its horizon may come from psqd).
    pub fn mismatch(&self, other: &ServedSpec) -> Option<String> {
        let mut diffs = Vec::new();
        if self.obs_dim != other.obs_dim {
            diffs.push(format!("obs_dim {} ≠ {}", other.obs_dim, self.obs_dim));
        }
        if self.action_dim != other.action_dim {
            diffs.push(format!(
                "action_dim {} ≠ {}",
                other.action_dim, self.action_dim
            ));
        }
        if self.rewards != other.rewards {
            diffs.push(format!("rewards {:?} ≠ {:?}", other.rewards, self.rewards));
        }
        if self.signals != other.signals {
            diffs.push(format!("signals {:?} ≠ {:?}", other.signals, self.signals));
        }
        if self.state_dim != other.state_dim {
            diffs.push(format!(
                "state_dim {} ≠ {}",
                other.state_dim, self.state_dim
            ));
        }
        (!diffs.is_empty()).then(|| {
            format!(
                "the server now serves another environment than the run's ({}; now ≠ run's)",
                diffs.join(", ")
            )
        })
    }

    /// Every size within bounds, names unique, starts of the declared length and finite.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let key = |k: &str| format!("env_server.spec.{k}");
        for (k, d) in [("obs_dim", self.obs_dim), ("action_dim", self.action_dim)] {
            if !(1..=MAX_DIM).contains(&d) {
                return Err(invalid(key(k), format!("{d} is not in 1..={MAX_DIM}")));
            }
        }
        if self.rewards.is_empty() {
            return Err(invalid(
                key("rewards"),
                "the server declares no reward component; it needs at least one",
            ));
        }
        for (k, names) in [("rewards", &self.rewards), ("signals", &self.signals)] {
            for (i, n) in names.iter().enumerate() {
                if n.is_empty() || names[..i].contains(n) {
                    return Err(invalid(
                        key(k),
                        format!("{n:?} is empty or named twice ({names:?})"),
                    ));
                }
            }
        }
        if self.horizon == 0 {
            return Err(invalid(
                "env_server.horizon",
                "the server truncates no episode (its horizon is 0): set env_server.horizon to \
                 the steps after which psqd ends one",
            ));
        }
        for (i, s) in self.fixed_starts.iter().enumerate() {
            if s.len() != self.state_dim || s.iter().any(|v| !v.is_finite()) {
                return Err(invalid(
                    key("fixed_starts"),
                    format!(
                        "start {i} {s:?} is not {} finite values (the server's state_dim)",
                        self.state_dim
                    ),
                ));
            }
        }
        let box_len = [self.action_low.len(), self.action_high.len()];
        if box_len != [0, 0] && box_len != [self.action_dim; 2] {
            return Err(invalid(
                key("action_low"),
                format!(
                    "the action box has {box_len:?} bounds for {} actions",
                    self.action_dim
                ),
            ));
        }
        Ok(())
    }
}

impl EnvServerConfig {
    /// The run's environment is served by another process.
    pub fn is_served(&self) -> bool {
        !self.command.is_empty() || !self.address.is_empty()
    }

    /// Its keys, for a run with a served environment; `insecure` lets `address` leave loopback.
    pub(super) fn validate(&self, insecure: bool) -> Result<(), ConfigError> {
        if !self.command.is_empty() && !self.address.is_empty() {
            return Err(invalid(
                "env_server",
                "set command (psqd starts the server) or address (a server already running), \
                 not both",
            ));
        }
        if self.command.first().is_some_and(|c| c.is_empty()) {
            return Err(invalid("env_server.command", "the program name is empty"));
        }
        if !self.address.is_empty() && self.protocol == EnvProtocol::Unix {
            if !self.address.starts_with('/') || self.address.len() > MAX_SOCKET_PATH {
                return Err(invalid(
                    "env_server.address",
                    format!(
                        "{:?} is not the absolute path of a Unix socket of at most \
                         {MAX_SOCKET_PATH} bytes (protocol = \"unix\")",
                        self.address
                    ),
                ));
            }
        } else if !self.address.is_empty() {
            let addrs: Vec<_> = self
                .address
                .to_socket_addrs()
                .map_err(|e| {
                    invalid(
                        "env_server.address",
                        format!("{:?} is not HOST:PORT ({e})", self.address),
                    )
                })?
                .collect();
            if !insecure && addrs.iter().any(|a| !a.ip().is_loopback()) {
                return Err(invalid(
                    "env_server.address",
                    format!(
                        "{} is not a loopback address, and the env protocol has no TLS: \
                         observations and actions would cross the network in clear text. \
                         Tunnel the port to loopback, or set insecure = true",
                        self.address
                    ),
                ));
            }
        }
        if !(1..=MAX_NUM_ENVS).contains(&self.num_envs) {
            return Err(invalid(
                "env_server.num_envs",
                format!("{} is not in 1..={MAX_NUM_ENVS}", self.num_envs),
            ));
        }
        for (k, v) in [
            ("timeout_ms", self.timeout_ms),
            ("start_timeout_ms", self.start_timeout_ms),
        ] {
            if v == 0 {
                return Err(invalid(format!("env_server.{k}"), "must be > 0"));
            }
        }
        match &self.spec {
            Some(spec) => spec.validate(),
            None => Err(invalid(
                "env_server.spec",
                "missing: `coordinator up` asks the server for it before the run starts",
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> ServedSpec {
        ServedSpec {
            name: "Thing-v0".into(),
            obs_dim: 3,
            action_dim: 1,
            rewards: vec!["goal".into(), "fuel".into()],
            signals: vec!["cost".into()],
            horizon: 200,
            state_dim: 0,
            uniform_reset: false,
            fixed_starts: vec![],
            action_low: vec![-2.0],
            action_high: vec![2.0],
        }
    }

    fn served() -> EnvServerConfig {
        EnvServerConfig {
            command: vec!["python3".into(), "serve.py".into()],
            spec: Some(spec()),
            ..Default::default()
        }
    }

    #[test]
    fn a_served_spec_is_checked_key_by_key() {
        served().validate(false).unwrap();
        let err = |f: &dyn Fn(&mut EnvServerConfig)| {
            let mut c = served();
            f(&mut c);
            c.validate(false).unwrap_err().to_string()
        };
        let e = err(&|c| c.address = "127.0.0.1:9".into());
        assert!(e.contains("not both"), "{e}");
        let unix = |address: &str| {
            let mut c = served();
            c.command.clear();
            c.protocol = EnvProtocol::Unix;
            c.address = address.into();
            c.validate(false).map_err(|e| e.to_string())
        };
        assert_eq!(unix("/run/env.sock"), Ok(()));
        for bad in ["127.0.0.1:9", "env.sock", &format!("/{}", "a".repeat(107))] {
            let e = unix(bad).unwrap_err();
            assert!(
                e.contains("env_server.address") && e.contains("absolute path"),
                "{e}"
            );
        }
        let e = err(&|c| c.spec.as_mut().unwrap().obs_dim = 0);
        assert!(
            e.contains("env_server.spec.obs_dim") && e.contains("1..=1024"),
            "{e}"
        );
        let e = err(&|c| c.spec.as_mut().unwrap().rewards.clear());
        assert!(e.contains("no reward component"), "{e}");
        let e = err(&|c| c.spec.as_mut().unwrap().rewards[1] = "goal".into());
        assert!(e.contains("named twice"), "{e}");
        let e = err(&|c| c.spec.as_mut().unwrap().horizon = 0);
        assert!(e.contains("env_server.horizon"), "{e}");
        let e = err(&|c| {
            let s = c.spec.as_mut().unwrap();
            s.state_dim = 2;
            s.fixed_starts = vec![vec![0.0, 1.0], vec![f32::NAN, 0.0]];
        });
        assert!(e.contains("start 1"), "{e}");
        let e = err(&|c| c.num_envs = 0);
        assert!(e.contains("env_server.num_envs"), "{e}");
        let e = err(&|c| c.spec = None);
        assert!(
            e.contains("env_server.spec") && e.contains("missing"),
            "{e}"
        );
        let e = err(&|c| c.command = vec![String::new()]);
        assert!(e.contains("program name"), "{e}");
    }

    #[test]
    fn an_address_beyond_loopback_needs_insecure() {
        let mut c = EnvServerConfig {
            command: vec![],
            address: "10.1.2.3:7000".into(),
            ..served()
        };
        let e = c.validate(false).unwrap_err().to_string();
        assert!(e.contains("clear text") && e.contains("insecure"), "{e}");
        c.validate(true).unwrap();
        c.address = "127.0.0.1:7000".into();
        c.validate(false).unwrap();
        c.address = "no-port".into();
        let e = c.validate(false).unwrap_err().to_string();
        assert!(e.contains("HOST:PORT"), "{e}");
    }

    #[test]
    fn a_changed_server_is_named_by_what_changed() {
        let run = spec();
        assert_eq!(run.mismatch(&spec()), None);
        let mut now = spec();
        now.obs_dim = 4;
        now.rewards.pop();
        let m = run.mismatch(&now).unwrap();
        assert!(m.contains("obs_dim 4 ≠ 3") && m.contains("rewards"), "{m}");
    }
}
