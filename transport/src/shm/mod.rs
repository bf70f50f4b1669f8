//! The same-host transport: iceoryx2 shared memory.
//!
//! Every run lives under its own iceoryx2 file prefix (`psqd_<run_id>_`), so two runs on one host
//! never see each other's services and cleaning one up never touches another. Per run:
//!
//! | service                       | pattern            | purpose                                   |
//! |-------------------------------|--------------------|-------------------------------------------|
//! | `psqd/<run>/transitions`      | pub-sub `[Transition]` + [`BatchHeader`] | batches, zero copy, no overflow |
//! | `psqd/<run>/transitions.ready`| event              | wakes the learner when a batch was sent   |
//! | `psqd/<run>/transitions.acks` | event (id = actor) | the learner got a sink's hello / close marker |
//! | `psqd/<run>/weights`          | pub-sub `[u8]` + [`WeightsHeader`], history 1 | latest weights       |
//! | `psqd/<run>/weights.joined`   | event              | a new subscriber asks for the latest      |
//! | `psqd/<run>/weights.published`| event              | wakes actors waiting for new weights      |
//!
//! The run's dimensions are service attributes: a process built for other dimensions fails to
//! open the service (checked on connect), and the record type name pins the layout.
//!
//! Guarantees and how they are met:
//! - no silent drops, bounded in flight: transitions use `enable_safe_overflow(false)` and the
//!   publishers `RetryUntilDelivered`: a full learner queue blocks the actor (backpressure,
//!   adaptive yield/sleep, no spinning). Each actor has `buffer_batches` batches in flight at
//!   most: the subscriber queues all but one, and the last is a batch that `recv` returned only
//!   part of (it asks for at most `max`), whose sample the source holds until all of it is
//!   taken;
//! - nothing lost at start-up: a sink only returns from `open` once the learner has received
//!   its hello marker, i.e. is attached to the sink's connection (before that iceoryx2 drops
//!   samples: with no subscriber at all, and beyond a full queue the subscriber has not yet
//!   attached to); the learner must therefore be calling `recv` while actors open;
//! - a learner that restarts: a batch that reaches no subscriber is counted
//!   ([`SinkStats::undelivered`](crate::SinkStats::undelivered)) and logged, never dropped
//!   silently, and once a learner subscribes again the sink hand-shakes anew before its next
//!   batch. A learner killed with SIGKILL cannot detach: the actor fills its queue and waits
//!   there until the next learner's start clears the dead one; what the dead learner had queued
//!   (at most `buffer_batches` per actor) died with it and is not in `undelivered` (tested with
//!   a real killed process);
//! - latest value: weights keep a history of one; a joining subscriber notifies `weights.joined`
//!   and a small thread in the publisher hands it the history at once;
//! - stale resources: every port opens with `try_cleanup_dead_nodes`, which frees what killed
//!   processes left (publisher slots, segments, node files); a run whose every process died
//!   (its coordinator killed with SIGKILL) is removed whole by [`remove_dead_runs`] when the
//!   next coordinator starts, while a live run is never touched: its coordinator holds a node
//!   of the run's domain ([`RunDomain`]) for as long as it lives;
//! - hostile input: every batch is checked on the learner's private copy (each record read out
//!   of shared memory once), and a marker naming an actor id beyond [`MAX_SHM_ACTOR_ID`] is
//!   refused and counted like a bad batch, never fatal to the learner.

//!
//! The code, by concept: `service.rs` (the services of the table above, their headers and
//! capacities), `sink.rs` ([`ShmSink`], actor), `source.rs` ([`ShmSource`], learner),
//! `weights.rs` ([`ShmWeightsPublisher`], [`ShmWeightsSubscriber`]) and `cleanup.rs` (a run's
//! domain and host-wide removal of dead runs).

mod cleanup;
mod service;
mod sink;
mod source;
mod weights;

pub use cleanup::{
    DeadRunCleanup, RELEASE_PATIENCE, RunDomain, remove_dead_runs, remove_run_domain,
};
pub(crate) use service::subscriber_queue;
pub use service::{
    BatchHeader, MAX_SHM_ACTOR_ID, ServiceNames, ShmOptions, WeightsHeader, open_node, run_config,
    run_prefix,
};
pub use sink::ShmSink;
pub use source::ShmSource;
pub use weights::{ShmWeightsPublisher, ShmWeightsSubscriber};
