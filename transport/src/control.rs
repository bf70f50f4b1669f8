//! Joining a run's control plane: actors and the learner reach the coordinator the same way,
//! retrying while it starts up.

use crate::tls::ClientTls;
use psqd_proto::v1::coordinator_client::CoordinatorClient;
use std::time::{Duration, Instant};
use tonic::transport::Channel;

/// Connects to the coordinator at `addr` (over TLS with `tls`), retrying every 100 ms for up to
/// `timeout`.
pub async fn connect_coordinator(
    addr: &str,
    tls: Option<&ClientTls>,
    timeout: Duration,
) -> Result<CoordinatorClient<Channel>, tonic::transport::Error> {
    let endpoint = crate::tls::endpoint(addr, tls)?
        .connect_timeout(Duration::from_secs(2))
        // A vanished coordinator fails the calls within the keepalive timeout.
        .http2_keep_alive_interval(crate::serve::KEEPALIVE_INTERVAL)
        .keep_alive_timeout(crate::serve::KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true);
    let start = Instant::now();
    loop {
        match endpoint.connect().await {
            Ok(channel) => return Ok(CoordinatorClient::new(channel)),
            Err(e) if start.elapsed() > timeout => return Err(e),
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

/// Why joining a run's control plane failed.
#[derive(Debug, thiserror::Error)]
pub enum JoinError {
    #[error("cannot reach the coordinator at {addr}: {source}")]
    Connect {
        addr: String,
        source: tonic::transport::Error,
    },
    #[error("the coordinator at {addr} did not tell its run id: {source}")]
    RunId { addr: String, source: tonic::Status },
}

/// Connects to the coordinator and settles the run to join: `run_id`, or else the
/// coordinator's current run (a process started by hand on another host).
pub async fn join_run(
    addr: &str,
    tls: Option<&ClientTls>,
    run_id: Option<&str>,
    timeout: Duration,
) -> Result<(CoordinatorClient<Channel>, String), JoinError> {
    let mut client = connect_coordinator(addr, tls, timeout)
        .await
        .map_err(|source| JoinError::Connect {
            addr: addr.to_owned(),
            source,
        })?;
    let run_id = match run_id {
        Some(id) => id.to_owned(),
        None => {
            client
                .get_status(psqd_proto::v1::GetStatusRequest {})
                .await
                .map_err(|source| JoinError::RunId {
                    addr: addr.to_owned(),
                    source,
                })?
                .into_inner()
                .run_id
        }
    };
    Ok((client, run_id))
}

/// The address the learner registers for actors from its `learner_advertise` setting and the
/// port it bound: `HOST:PORT` as given, or `HOST` with the bound port. The host must not be
/// empty; a port, if given, must be a number.
pub fn advertised(advertise: &str, bound_port: u16) -> Result<String, String> {
    let brackets =
        || format!("{advertise:?}: write an IPv6 address in brackets, e.g. \"[::1]:7000\"");
    let (host, port) = if let Some(rest) = advertise.strip_prefix('[') {
        // `[v6]` or `[v6]:port`.
        let end = rest.find(']').ok_or_else(brackets)?;
        let host = &advertise[..end + 2];
        match &rest[end + 1..] {
            "" => (host, None),
            tail => (host, Some(tail.strip_prefix(':').ok_or_else(brackets)?)),
        }
    } else {
        match advertise.rsplit_once(':') {
            Some((h, p)) if !h.contains(':') => (h, Some(p)),
            Some(_) => return Err(brackets()),
            None => (advertise, None),
        }
    };
    if host.is_empty() {
        return Err(format!("{advertise:?} names no host"));
    }
    match port {
        Some(p) => p
            .parse::<u16>()
            .map(|_| advertise.to_owned())
            .map_err(|e| format!("{advertise:?}: port {p:?}: {e}")),
        None => Ok(format!("{host}:{bound_port}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn endpoints_get_a_scheme_once() {
        assert_eq!(
            crate::tls::url("127.0.0.1:50051", false),
            "http://127.0.0.1:50051"
        );
        assert_eq!(
            crate::tls::url("127.0.0.1:50051", true),
            "https://127.0.0.1:50051"
        );
        assert_eq!(crate::tls::url("https://h:1", false), "https://h:1");
    }

    #[test]
    fn connecting_to_nothing_gives_up_after_the_timeout() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let t0 = Instant::now();
        assert!(
            rt.block_on(connect_coordinator(
                "127.0.0.1:1",
                None,
                Duration::from_millis(300)
            ))
            .is_err()
        );
        assert!(t0.elapsed() >= Duration::from_millis(300));
    }
}
