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
    #[error("{0}")]
    ClearText(String),
}

/// Connects to the coordinator and settles the run to join: `run_id`, or else the
/// coordinator's current run (a process started by hand on another host). Clear text beyond
/// loopback is refused before anything is sent, unless `insecure`
/// ([`crate::clear_text::refuse_clear_text`]).
pub async fn join_run(
    addr: &str,
    tls: Option<&ClientTls>,
    insecure: bool,
    run_id: Option<&str>,
    timeout: Duration,
) -> Result<(CoordinatorClient<Channel>, String), JoinError> {
    crate::clear_text::refuse_clear_text("the coordinator", addr, tls.is_some(), insecure)
        .map_err(JoinError::ClearText)?;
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

pub use psqd_run::config::advertised;

#[cfg(test)]
mod tests {
    use super::*;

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
