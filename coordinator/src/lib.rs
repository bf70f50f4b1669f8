//! The psqd coordinator: the live run. It drives a run through its phases (pure logic in
//! [`phase`]), supervises the learner and actor processes ([`supervisor`]), serves the status
//! API ([`service`] over the shared [`hub`]), and hands finished phases to `psqd-analysis` for
//! evaluation and the report. [`up`] puts it together. [`serve`] answers with a finished run's
//! agent ([`policy_service`]).

pub mod child_log;
pub mod health;
pub mod hub;
pub mod live;
pub mod phase;
pub mod policy_service;
pub mod progress;
pub mod prometheus;
pub mod resume;
pub mod serve;
pub mod service;
pub mod status;
pub mod stop;
pub mod supervisor;
pub mod tickets;
pub mod up;
