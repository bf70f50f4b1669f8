//! The psqd coordinator: drives a run through its phases (pure logic in [`phase`]), supervises
//! the learner and actor processes ([`supervisor`]), evaluates ([`eval`]), and serves the status
//! API ([`service`] over the shared [`hub`]). [`up`] puts it together.

pub mod baselines;
pub mod config;
pub mod eval;
pub mod export;
pub mod headline;
pub mod health;
pub mod hub;
pub mod metrics;
pub mod phase;
pub mod plots;
pub mod progress;
pub mod prometheus;
pub mod report;
pub mod resume;
pub mod service;
pub mod status;
pub mod supervisor;
pub mod sweep;
pub mod up;
