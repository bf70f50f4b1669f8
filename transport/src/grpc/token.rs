//! The run's token on every gRPC call: the client sets it in the request's metadata, the server
//! checks it in constant time.

use psqd_core::secret::Secret;
use tonic::Request;
use tonic::metadata::MetadataMap;

use crate::TransportError;

/// Metadata entry that carries the run's token.
pub const TOKEN_METADATA: &str = "psqd-token";

/// Checks the caller's token against the run's (`None`: any caller is accepted).
pub(super) fn check_token(
    expected: &Option<Secret>,
    metadata: &MetadataMap,
) -> Result<(), TransportError> {
    let Some(expected) = expected else {
        return Ok(());
    };
    match metadata.get(TOKEN_METADATA).map(|v| v.to_str()) {
        Some(Ok(found)) if expected.matches(found) => Ok(()),
        _ => Err(TransportError::Unauthenticated),
    }
}

/// `message` as a request that carries the run's token, if it has one.
pub fn with_token<T>(message: T, token: &Option<Secret>) -> Result<Request<T>, TransportError> {
    let mut request = Request::new(message);
    if let Some(token) = token {
        let value = token.expose().parse().map_err(|_| TransportError::Config {
            key: "grpc.token",
            detail: "the token is not valid ASCII metadata".into(),
        })?;
        request.metadata_mut().insert(TOKEN_METADATA, value);
    }
    Ok(request)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_is_checked_when_the_run_has_one() {
        let mut md = MetadataMap::new();
        assert!(check_token(&None, &md).is_ok());
        assert!(matches!(
            check_token(&Some(Secret::new("s3cret")), &md),
            Err(TransportError::Unauthenticated)
        ));
        md.insert(TOKEN_METADATA, "s3cret".parse().unwrap());
        assert!(check_token(&Some(Secret::new("s3cret")), &md).is_ok());
    }
}
