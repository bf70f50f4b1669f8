//! The run's network keys: which transport carries the data, where the servers listen, what
//! address the learner advertises, and the rule that nothing beyond loopback speaks clear text
//! unless the config says so.

use super::{ConfigError, RunConfigFile, invalid};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::str::FromStr;

/// Where the coordinator's status API listens unless `listen` says otherwise, and where the
/// CLIs (`coordinator status`, `actor run`, `learner run`) look for it by default.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50051";

/// Which implementation carries a run's data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// iceoryx2 shared memory (all processes on one host).
    Shm,
    /// gRPC to the learner's `psqd.v1.Learner` service.
    Grpc,
}

impl FromStr for TransportKind {
    type Err = ConfigError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "shm" => Ok(Self::Shm),
            "grpc" => Ok(Self::Grpc),
            other => Err(invalid(
                "transport",
                format!("{other:?} is neither \"shm\" nor \"grpc\""),
            )),
        }
    }
}

impl std::fmt::Display for TransportKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Shm => "shm",
            Self::Grpc => "grpc",
        })
    }
}

/// TLS of the run's gRPC servers (PEM files). All three or none: with them the coordinator
/// and the learner serve TLS only (loopback too), and every client of the run verifies them
/// against `ca`. Relative paths are from the directory `coordinator up` starts in.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TlsConfig {
    /// The servers' certificate chain; it must name every host clients dial (and loopback, for
    /// the children and probes on the coordinator's host): `coordinator certs` makes one.
    pub cert: String,
    /// The certificate's private key.
    pub key: String,
    /// The CA clients verify the servers with.
    pub ca: String,
}

impl TlsConfig {
    /// Whether the run serves TLS.
    pub fn enabled(&self) -> bool {
        !self.cert.is_empty()
    }

    /// All three files or none.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let set = [&self.cert, &self.key, &self.ca]
            .iter()
            .filter(|p| !p.is_empty())
            .count();
        if set != 0 && set != 3 {
            return Err(invalid(
                "tls",
                "set all of tls.cert, tls.key and tls.ca (PEM files; `coordinator certs` makes \
                 them), or none",
            ));
        }
        Ok(())
    }
}

/// `HOST[:PORT]` split into its host (an IPv6 host keeps its brackets) and its port, if given,
/// unparsed. `Err` says what is malformed: an IPv6 address without brackets, or no host.
pub fn split_host_port(addr: &str) -> Result<(&str, Option<&str>), String> {
    let brackets = || format!("{addr:?}: write an IPv6 address in brackets, e.g. \"[::1]:7000\"");
    let (host, port) = if let Some(rest) = addr.strip_prefix('[') {
        // `[v6]` or `[v6]:port`.
        let end = rest.find(']').ok_or_else(brackets)?;
        let host = &addr[..end + 2];
        match &rest[end + 1..] {
            "" => (host, None),
            tail => (host, Some(tail.strip_prefix(':').ok_or_else(brackets)?)),
        }
    } else {
        match addr.rsplit_once(':') {
            Some((h, p)) if !h.contains(':') => (h, Some(p)),
            Some(_) => return Err(brackets()),
            None => (addr, None),
        }
    };
    if host.is_empty() {
        return Err(format!("{addr:?} names no host"));
    }
    Ok((host, port))
}

/// The address the learner registers for actors from its `learner_advertise` setting and the
/// port it bound: `HOST:PORT` as given, or `HOST` with the bound port. The host must not be
/// empty; a port, if given, must be a number.
pub fn advertised(advertise: &str, bound_port: u16) -> Result<String, String> {
    match split_host_port(advertise)? {
        (_, Some(p)) => p
            .parse::<u16>()
            .map(|_| advertise.to_owned())
            .map_err(|e| format!("{advertise:?}: port {p:?}: {e}")),
        (host, None) => Ok(format!("{host}:{bound_port}")),
    }
}

/// Whether `addr`, an address a learner registers for actors to dial, is one: `HOST:PORT`
/// with a port > 0 and a host that is not a wildcard (`0.0.0.0`, `[::]` reach nobody).
pub fn check_dial_addr(addr: &str) -> Result<(), String> {
    let (host, port) = split_host_port(addr)?;
    match port.map(|p| {
        p.parse::<u16>()
            .map_err(|e| format!("{addr:?}: port {p:?}: {e}"))
    }) {
        None | Some(Ok(0)) => {
            return Err(format!(
                "{addr:?} has no port: an address to dial is HOST:PORT"
            ));
        }
        Some(Err(e)) => return Err(e),
        Some(Ok(_)) => {}
    }
    let ip = host.trim_start_matches('[').trim_end_matches(']');
    if ip
        .parse::<std::net::IpAddr>()
        .is_ok_and(|ip| ip.is_unspecified())
    {
        return Err(format!(
            "{addr:?} is a wildcard address, which reaches nobody"
        ));
    }
    Ok(())
}

/// Whether the run may bind `addr` (named `key` in the error): loopback, or with TLS, or
/// with `insecure = true`. Every server address of a run passes this, the learner's
/// `--listen` too.
pub fn check_bind(file: &RunConfigFile, key: &str, addr: SocketAddr) -> Result<(), ConfigError> {
    if addr.ip().is_loopback() || file.insecure || file.tls.enabled() {
        return Ok(());
    }
    Err(invalid(
        key,
        format!(
            "{addr} is not a loopback address, and the run has no TLS: its tokens and data \
             would cross the network in clear text. Set [tls] cert, key and ca (`coordinator \
             certs` makes them), or bind loopback and tunnel the port, or set insecure = true \
             to accept clear text"
        ),
    ))
}

/// Checks the addresses against the run's TLS and `insecure`: nothing beyond loopback speaks
/// clear text unless the config says so, and a wildcard learner address needs an advertised one.
pub(super) fn validate(file: &RunConfigFile) -> Result<(), ConfigError> {
    file.tls.validate()?;
    let beyond_loopback = |key: &str, addr: SocketAddr| check_bind(file, key, addr);
    beyond_loopback("listen", file.listen)?;
    beyond_loopback("metrics_listen", file.metrics_listen)?;
    if file.transport == TransportKind::Grpc {
        let learner_listen = file.learner_listen;
        beyond_loopback("learner_listen", learner_listen)?;
        if learner_listen.ip().is_unspecified() && file.learner_advertise.is_empty() {
            return Err(invalid(
                "learner_listen",
                format!(
                    "{learner_listen} binds every interface but reaches nobody as an \
                     address: set learner_advertise to the host (or host:port) actors \
                     reach the learner at"
                ),
            ));
        }
    }
    if !file.learner_advertise.is_empty() {
        advertised(&file.learner_advertise, 1).map_err(|e| invalid("learner_advertise", e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dial_address_is_host_and_port_and_not_a_wildcard() {
        for ok in ["127.0.0.1:5", "learner.internal:7000", "[fd00::5]:9000"] {
            assert_eq!(check_dial_addr(ok), Ok(()), "{ok}");
        }
        for (bad, says) in [
            ("127.0.0.1", "no port"),
            ("learner:0", "no port"),
            ("0.0.0.0:50052", "wildcard"),
            ("[::]:50052", "wildcard"),
            (":50052", "no host"),
            ("h:x", "port"),
            ("::1:5", "brackets"),
        ] {
            let e = check_dial_addr(bad).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn the_advertised_learner_address_keeps_a_given_port_or_takes_the_bound_one() {
        assert_eq!(
            advertised("learner.internal", 7000).unwrap(),
            "learner.internal:7000"
        );
        assert_eq!(advertised("10.0.0.5:9000", 7000).unwrap(), "10.0.0.5:9000");
        assert_eq!(advertised("[fd00::5]", 7000).unwrap(), "[fd00::5]:7000");
        assert_eq!(
            advertised("[fd00::5]:9000", 7000).unwrap(),
            "[fd00::5]:9000"
        );
        for bad in [
            "",
            ":9000",
            "fd00::5",
            "[fd00::5",
            "[fd00::5]x",
            "host:port",
            "h:70000",
        ] {
            assert!(advertised(bad, 7000).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn transport_kind_parses_its_two_names_only() {
        assert_eq!("shm".parse::<TransportKind>().unwrap(), TransportKind::Shm);
        assert_eq!(
            "grpc".parse::<TransportKind>().unwrap(),
            TransportKind::Grpc
        );
        let err = "tcp".parse::<TransportKind>().unwrap_err();
        assert!(err.to_string().contains("\"tcp\""), "{err}");
    }
}
