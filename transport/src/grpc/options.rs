//! The gRPC transport's options ([`GrpcOptions`]) and the message sizes a run accepts.

use std::net::SocketAddr;
use std::time::Duration;

use psqd_core::wire::{MAX_ACTION_DIM, MAX_OBS_DIM, MAX_SUBTASKS, WireDims};

use crate::TransportConfig;

/// gRPC endpoints and queue depths.
#[derive(Debug, Clone, PartialEq)]
pub struct GrpcOptions {
    /// Where the learner listens (port 0: any free port, reported in `LearnerPorts`).
    pub listen: SocketAddr,
    /// Where actors find the learner, e.g. `http://10.0.0.2:50052`.
    pub learner_addr: String,
    /// Shared secret of the run; `None` accepts any caller (loopback only).
    pub token: Option<psqd_core::secret::Secret>,
    /// The learner's side: the run's control token, which keys the actors' credentials. Set,
    /// each stream must show a credential, and carries the batches of its actor only.
    pub credential_key: Option<psqd_core::secret::Secret>,
    /// The actor's side: the credential its stream shows (the heartbeat renews it).
    pub actor_credential: Option<super::ActorCredential>,
    /// The learner's server serves TLS with this identity.
    pub server_tls: Option<crate::tls::ServerTls>,
    /// Actors reach the learner over TLS, trusting this CA.
    pub client_tls: Option<crate::tls::ClientTls>,
    /// Without `client_tls`, actors may reach a learner beyond loopback in clear text.
    pub insecure: bool,
    /// Batches of each actor in flight: sent and not yet wholly taken by the learner's `recv`
    /// (the stream's credit window, granted by the learner).
    pub queue_batches: usize,
    /// How long an actor keeps retrying to reach the learner.
    pub connect_timeout: Duration,
    /// How long an actor that lost the learner (a restart, a link down) keeps reconnecting
    /// before its send fails.
    pub reconnect_timeout: Duration,
    /// HTTP/2 stream and connection window (bytes in flight per stream / connection); sizes
    /// the network's buffers only, pacing is the credit window above.
    pub window_bytes: u32,
}

impl Default for GrpcOptions {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            learner_addr: String::new(),
            token: None,
            credential_key: None,
            actor_credential: None,
            server_tls: None,
            client_tls: None,
            insecure: false,
            queue_batches: 16,
            connect_timeout: Duration::from_secs(30),
            reconnect_timeout: Duration::from_secs(60),
            window_bytes: 4 << 20,
        }
    }
}

/// Framing headroom on top of the payload in one message.
const MESSAGE_OVERHEAD: usize = 4096;

/// Largest `TransitionBatch` message this run accepts (header + max_batch packed records).
pub fn max_batch_message(cfg: &TransportConfig) -> usize {
    let widest = WireDims::new(MAX_OBS_DIM, MAX_ACTION_DIM, MAX_SUBTASKS)
        .map(|d| d.packed_record_bytes())
        .unwrap_or(256);
    cfg.limits.max_batch * widest + MESSAGE_OVERHEAD
}

/// Largest `WeightsSnapshot` message this run accepts.
pub fn max_weights_message(cfg: &TransportConfig) -> usize {
    cfg.limits.max_weights_bytes + MESSAGE_OVERHEAD
}

#[cfg(test)]
mod tests {
    use super::*;
    use psqd_core::secret::Secret;

    /// A transport config printed whole (a log line, an error) carries no token or key.
    #[test]
    fn its_debug_shows_no_secret() {
        let options = GrpcOptions {
            token: Some(Secret::new("token-text-0123")),
            credential_key: Some(Secret::new("control-text-0123")),
            actor_credential: Some(super::super::ActorCredential::new(Secret::new(
                "3.1.credential-text",
            ))),
            ..GrpcOptions::default()
        };
        let shown = format!("{options:?}");
        for secret in ["token-text", "control-text", "credential-text"] {
            assert!(!shown.contains(secret), "{shown}");
        }
    }
}
