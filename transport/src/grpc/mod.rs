//! The cross-host transport: the learner serves `psqd.v1.Learner`; actors stream packed
//! transition batches to it and get credit back (`StreamTransitions`), and watch its weights
//! (server streaming).
//!
//! Pacing is application-level credit per stream, stated once with both its halves in
//! `credit.rs`; what the learner holds over all streams is bounded by `budget.rs`. Message
//! sizes are limited explicitly on both ends ([`max_batch_message`], [`max_weights_message`]).
//!
//! The code, by concept: `options.rs` ([`GrpcOptions`], the message limits), `token.rs` (the
//! run's token on each call), `identity.rs` (which actor a stream is), `budget.rs` (the
//! ingest budget), `server.rs` (the learner: [`open_learner`], [`GrpcSource`],
//! [`GrpcWeightsPublisher`]), `client.rs` (the actor: [`GrpcSink`], [`GrpcWeightsSubscriber`])
//! and `credit.rs`.

mod budget;
mod client;
mod credit;
mod identity;
mod options;
mod server;
mod token;

use tokio::runtime::Runtime;

use crate::TransportError;

pub use budget::check_ingest_budget;
pub use client::{GrpcSink, GrpcWeightsSubscriber};
pub use identity::{ActorCredential, CREDENTIAL_METADATA};
pub use options::{GrpcOptions, max_batch_message, max_weights_message};
pub use server::{GrpcSource, GrpcWeightsPublisher, open_learner};
pub use token::{TOKEN_METADATA, with_token};

/// A multi-threaded tokio runtime with `threads` workers named `name`, for the ports' own use.
fn runtime(threads: usize, name: &str) -> Result<Runtime, TransportError> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads)
        .thread_name(name)
        .enable_all()
        .build()
        .map_err(|e| TransportError::grpc("start runtime", e))
}
