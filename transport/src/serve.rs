//! What every psqd gRPC server carries besides its own service: `grpc.health.v1` and server
//! reflection (v1 and v1alpha), so stock clients (grpcurl, grpc_health_probe, Python grpcio)
//! work against the learner and the coordinator alike.

use std::time::Duration;
use tonic::transport::Server;
use tonic::transport::server::Router;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::TransportError;
use crate::tls::ServerTls;

/// Concurrent HTTP/2 streams one connection may hold open on a psqd server.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 64;
/// How often a server pings an idle connection, and how long it waits for the answer before
/// it drops the connection: a peer behind a cut link is let go within this, not held forever.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);
/// How long a new connection may take to finish its TLS handshake.
pub const TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// A server builder with the limits every psqd gRPC server runs under: at most
/// [`MAX_STREAMS_PER_CONNECTION`] streams per connection, HTTP/2 keepalive pings
/// ([`KEEPALIVE_INTERVAL`], [`KEEPALIVE_TIMEOUT`]) and TCP keepalive, so a stuck or vanished
/// peer cannot hold a server's resources, serving TLS with `tls`. Message sizes are set per
/// service.
pub fn limited_server(tls: Option<&ServerTls>) -> Result<Server, TransportError> {
    let server = Server::builder()
        .max_concurrent_streams(MAX_STREAMS_PER_CONNECTION)
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .tcp_keepalive(Some(KEEPALIVE_INTERVAL));
    match tls {
        // A connection that opens and never finishes its handshake is dropped.
        Some(tls) => server
            .tls_config(tls.config().timeout(TLS_HANDSHAKE_TIMEOUT))
            .map_err(|e| TransportError::grpc("server TLS", e)),
        None => Ok(server),
    }
}

/// Adds health and reflection to `router` and marks the server (`""`) and each of `serving`
/// (full gRPC names, e.g. [`psqd_proto::LEARNER_SERVICE`]) as `SERVING`. Keep the reporter to
/// flip them to `NOT_SERVING` while draining.
pub async fn add_health_and_reflection(
    router: Router,
    serving: &[&str],
) -> Result<(Router, HealthReporter), TransportError> {
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_service_status("", ServingStatus::Serving)
        .await;
    for name in serving {
        reporter
            .set_service_status(*name, ServingStatus::Serving)
            .await;
    }
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(psqd_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let v1 = reflection()
        .build_v1()
        .map_err(|e| TransportError::grpc("reflection v1", e))?;
    let v1alpha = reflection()
        .build_v1alpha()
        .map_err(|e| TransportError::grpc("reflection v1alpha", e))?;
    let router = router
        .add_service(health)
        .add_service(v1)
        .add_service(v1alpha);
    Ok((router, reporter))
}

/// Asks the `grpc.health.v1` service at `addr` (over TLS with `tls`) about `service` (`""`: the
/// server as a whole) and returns the answer's name, e.g. `SERVING` or `NOT_SERVING`.
pub fn check_health(
    addr: &str,
    tls: Option<&crate::tls::ClientTls>,
    service: &str,
    timeout: Duration,
) -> Result<String, TransportError> {
    use tonic_health::pb::HealthCheckRequest;
    use tonic_health::pb::health_check_response::ServingStatus as Answer;
    use tonic_health::pb::health_client::HealthClient;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| TransportError::grpc("start runtime", e))?;
    // A health check carries no token: only http:// with a CA is refused.
    crate::clear_text::refuse_clear_text("the server", addr, tls.is_some(), true).map_err(
        |detail| TransportError::Config {
            key: "addr",
            detail,
        },
    )?;
    rt.block_on(async {
        let channel = crate::tls::endpoint(addr, tls)
            .map_err(|e| TransportError::Config {
                key: "addr",
                detail: format!("{addr:?}: {e}"),
            })?
            .connect_timeout(timeout)
            .timeout(timeout)
            .connect()
            .await
            .map_err(|e| TransportError::grpc("connect", crate::tls::chain(&e)))?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest {
                service: service.to_owned(),
            })
            .await
            .map_err(|s| match s.code() {
                tonic::Code::NotFound => TransportError::grpc(
                    "health check",
                    format!("the server does not know the service {service:?}"),
                ),
                _ => TransportError::grpc("health check", s.message()),
            })?
            .into_inner();
        Ok(Answer::try_from(reply.status).map_or_else(
            |_| format!("UNKNOWN({})", reply.status),
            |a| a.as_str_name().to_owned(),
        ))
    })
}

pub use crate::admission::{
    Admission, Authenticated, Limited, MAX_CONNECTIONS, MAX_CONNECTIONS_PER_PEER, admit,
    limit_connections,
};
