//! The psqd coordinator: drives a run through its phases (pure logic in [`phase`]), supervises
//! the learner and actor processes, evaluates, and serves the status API.

pub mod config;
pub mod phase;
