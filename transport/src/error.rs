//! `TransportError`, and the one place that maps it to and from `tonic::Status`.

use psqd_core::wire::WireError;

/// Everything that can go wrong moving transitions and weights; messages carry the value.
/// How a refused actor credential's message starts (its `Display` and the check of it).
pub const NOT_THIS_ACTOR: &str = "not this actor";

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("invalid transition: {0}")]
    Wire(#[from] WireError),
    #[error(
        "unknown run id {}, this endpoint serves {expected:?}",
        psqd_core::peer_text::shown(found)
    )]
    UnknownRun { expected: String, found: String },
    #[error("batch of {found} transitions exceeds the limit of {max}")]
    BatchTooLarge { max: usize, found: usize },
    #[error("empty transition batch")]
    EmptyBatch,
    #[error("message of {found} bytes exceeds the limit of {max}")]
    MessageTooLarge { max: usize, found: usize },
    #[error("batch header says {header} transitions, the payload holds {payload}")]
    CountMismatch { header: usize, payload: usize },
    #[error("actor id {actor} exceeds the maximum {max}")]
    ActorOutOfRange { actor: u32, max: u32 },
    #[error("record of actor {record} in a batch of actor {batch}")]
    ActorMismatch { batch: u32, record: u32 },
    #[error("batch sequence {found} from actor {actor}, expected {expected}")]
    OutOfOrder {
        actor: u32,
        expected: u64,
        found: u64,
    },
    #[error("missing field {0}")]
    MissingField(&'static str),
    #[error("weights version {found} does not increase past {last}")]
    StaleVersion { last: u64, found: u64 },
    #[error("weights snapshot of {found} bytes exceeds the limit of {max}")]
    WeightsTooLarge { max: usize, found: usize },
    #[error("the run's token is missing or wrong")]
    Unauthenticated,
    #[error(
        "the server at {addr} presented a certificate this client refuses ({why}): it must name \
         the host dialled and be signed by the run's CA"
    )]
    Certificate { addr: String, why: String },
    #[error("not this actor: {0}")]
    Credential(String),
    #[error("a batch of actor {batch} on actor {stream}'s stream")]
    NotThisStream { stream: u32, batch: u32 },
    #[error("no {what} appeared within {waited_ms} ms")]
    NotReady { what: &'static str, waited_ms: u128 },
    #[error("the peer went away: {0}")]
    Disconnected(String),
    #[error("shared memory ({what}): {detail}")]
    Shm { what: &'static str, detail: String },
    #[error("grpc ({what}): {detail}")]
    Grpc { what: &'static str, detail: String },
    #[error("rejected by the learner ({code:?}): {message}")]
    Rejected { code: tonic::Code, message: String },
    #[error("invalid transport option {key}: {detail}")]
    Config { key: &'static str, detail: String },
}

impl TransportError {
    /// Wraps an iceoryx2 error (they are plain enums with `Debug`) with what was being done.
    pub(crate) fn shm(what: &'static str, err: impl std::fmt::Debug) -> Self {
        Self::Shm {
            what,
            detail: format!("{err:?}"),
        }
    }

    pub(crate) fn grpc(what: &'static str, err: impl std::fmt::Display) -> Self {
        Self::Grpc {
            what,
            detail: err.to_string(),
        }
    }

    /// True for errors that mean the input was bad (nothing was ingested), as opposed to a
    /// transport failure.
    pub fn is_invalid_input(&self) -> bool {
        matches!(self.code(), tonic::Code::InvalidArgument)
    }

    /// True for errors that mean the connection was lost (the peer restarted, a link went
    /// down, the call broke in transit) rather than a refusal: trying again on a new connection
    /// may succeed.
    /// Whether the learner refused this actor's credential at a stream's opening: after a
    /// coordinator's restart the credential is the old session's until the actor has joined
    /// the new one (its heartbeat does that), so a reconnect retries it.
    pub fn is_refused_credential(&self) -> bool {
        match self {
            Self::Credential(_) => true,
            Self::Rejected { code, message } => {
                *code == tonic::Code::PermissionDenied && message.starts_with(NOT_THIS_ACTOR)
            }
            _ => false,
        }
    }

    pub fn is_connection_loss(&self) -> bool {
        match self {
            Self::Disconnected(_) | Self::NotReady { .. } => true,
            Self::Rejected { code, .. } => matches!(
                code,
                tonic::Code::Unknown | tonic::Code::Unavailable | tonic::Code::Cancelled
            ),
            _ => false,
        }
    }

    /// The gRPC code for this error: bad input is `INVALID_ARGUMENT`.
    pub fn code(&self) -> tonic::Code {
        use TransportError::*;
        match self {
            Wire(_)
            | UnknownRun { .. }
            | BatchTooLarge { .. }
            | EmptyBatch
            | MessageTooLarge { .. }
            | CountMismatch { .. }
            | ActorMismatch { .. }
            | ActorOutOfRange { .. }
            | OutOfOrder { .. }
            | MissingField(_)
            | StaleVersion { .. }
            | WeightsTooLarge { .. } => tonic::Code::InvalidArgument,
            Unauthenticated => tonic::Code::Unauthenticated,
            Credential(_) | NotThisStream { .. } => tonic::Code::PermissionDenied,
            NotReady { .. } | Disconnected(_) => tonic::Code::Unavailable,
            Rejected { code, .. } => *code,
            Config { .. } | Certificate { .. } => tonic::Code::FailedPrecondition,
            Shm { .. } | Grpc { .. } => tonic::Code::Internal,
        }
    }

    /// A status received from the other end, as the error a caller of the sink/subscriber sees.
    pub(crate) fn from_status(status: &tonic::Status) -> Self {
        match status.code() {
            tonic::Code::Unavailable | tonic::Code::Cancelled => {
                Self::Disconnected(status.message().to_string())
            }
            code => Self::Rejected {
                code,
                message: status.message().to_string(),
            },
        }
    }
}

impl From<TransportError> for tonic::Status {
    fn from(err: TransportError) -> Self {
        tonic::Status::new(err.code(), err.to_string())
    }
}

/// Whether tonic produced this status because a request message was malformed (too large or
/// not decodable), as opposed to the connection breaking.
pub(crate) fn is_decode_failure(status: &tonic::Status) -> bool {
    match status.code() {
        tonic::Code::OutOfRange | tonic::Code::ResourceExhausted | tonic::Code::InvalidArgument => {
            true
        }
        // tonic's protobuf decode error; a broken HTTP/2 stream is `Internal` too, but is the
        // connection going away (e.g. a killed actor), not bad input.
        tonic::Code::Internal => status.message().starts_with("failed to decode"),
        _ => false,
    }
}

/// A status produced by tonic itself while decoding a request (e.g. a message over the size
/// limit is `OUT_OF_RANGE` there): bad input from the peer, reported as `INVALID_ARGUMENT`.
pub(crate) fn decode_status_to_invalid(status: tonic::Status) -> tonic::Status {
    match status.code() {
        tonic::Code::OutOfRange | tonic::Code::ResourceExhausted | tonic::Code::Internal => {
            tonic::Status::invalid_argument(format!("malformed request: {}", status.message()))
        }
        _ => status,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_input_maps_to_invalid_argument() {
        let status: tonic::Status = TransportError::UnknownRun {
            expected: "a".into(),
            found: "b".into(),
        }
        .into();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().contains("\"b\""), "{}", status.message());
        let status: tonic::Status = TransportError::Unauthenticated.into();
        assert_eq!(status.code(), tonic::Code::Unauthenticated);
        // A refused credential, as the actor's sink sees it come back: retried on reconnect.
        let status: tonic::Status = TransportError::Credential("replaced".into()).into();
        assert!(status.message().starts_with(NOT_THIS_ACTOR), "{status:?}");
        let back = TransportError::from_status(&status);
        assert!(back.is_refused_credential(), "{back:?}");
        assert!(!TransportError::Unauthenticated.is_refused_credential());
    }
}
