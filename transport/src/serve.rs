//! What every psqd gRPC server carries besides its own service: `grpc.health.v1` and server
//! reflection (v1 and v1alpha), so stock clients (grpcurl, grpc_health_probe, Python grpcio)
//! work against the learner and the coordinator alike.

use tonic::transport::server::Router;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::TransportError;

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
