//! Transitions (actors → learner) and weight snapshots (learner → actors), behind one interface
//! with two implementations chosen by config ([`TransportKind`]):
//!
//! - [`shm`]: iceoryx2 shared memory, zero copy, for processes on one host;
//! - [`grpc`]: tonic streams with packed batches, for processes on other hosts.
//!
//! The traits are synchronous: actors and the learner call them from plain threads in their
//! hot loops; the gRPC implementation runs its own small tokio runtime inside.
//!
//! # Pacing
//!
//! Both implementations hold the same contract, so a run paces the same over either:
//!
//! - **Bounded in flight.** What an actor has sent and the learner has not yet taken is at most
//!   [`TransportConfig::in_flight_batches`] batches per actor (a few); past that the actor's
//!   [`TransitionSink::send`] blocks until the learner takes more. Over shm that is the
//!   subscriber's queue; over gRPC it is credit the learner grants per stream (HTTP/2's own
//!   windows would hold tens of thousands of transitions).
//! - **The learner asks.** [`TransitionSource::recv`] returns at most the `max` transitions it
//!   was asked for, splitting a batch if need be (the rest comes with the next `recv`, in order;
//!   a batch counts as taken, and frees its place in flight, once all of it was returned). A
//!   learner that takes only what its update ratio and budget allow therefore holds the actors
//!   at its own pace, and one that stops reading holds every actor within its bound.
//! - **Nothing dropped.** Data the learner does not take waits; what it refuses (during an
//!   evaluation, past a budget) is the learner's choice, written down in `psqd_learner::pacing`.
//!
//! ```no_run
//! # use psqd_transport::*;
//! # fn main() -> Result<(), TransportError> {
//! # let spec = psqd_core::EnvSpec { name: "point-nav".into(), obs_dim: 2, action_dim: 2,
//! #     subtasks: vec!["a".into(), "b".into(), "c".into()], horizon: 101 };
//! let cfg = TransportConfig::new("run1", &spec, TransportKind::Shm)?;
//! let mut learner = open_learner(&cfg)?; // in the learner process, which then keeps calling
//!                                        // `learner.source.recv(..)` on its ingest thread
//! let mut actor = open_actor(&cfg, 0)?; // in each actor process (returns once the learner
//!                                       // has acknowledged it)
//! # Ok(()) }
//! ```

pub mod admission;
pub mod certs;
pub mod clear_text;
pub mod control;
pub mod error;
pub mod grpc;
pub mod log_limit;
pub mod serve;
pub mod shm;
pub mod tls;

use std::net::SocketAddr;
use std::time::Duration;

use psqd_core::EnvSpec;
use psqd_core::wire::{RecordCheck, Transition, ValueLimits, WireDims};

pub use error::TransportError;
pub use grpc::GrpcOptions;
pub use serve::add_health_and_reflection;
pub use shm::ShmOptions;

/// Sends one actor's transitions to the learner.
pub trait TransitionSink: Send + std::fmt::Debug {
    /// Sends one batch (at most `Limits::max_batch` transitions, all of this actor and the
    /// run's dimensions, finite). Blocks while the learner is behind (backpressure); never drops.
    fn send(&mut self, batch: &[Transition]) -> Result<(), TransportError>;

    /// Waits until the learner has accepted everything sent, then disconnects.
    fn close(self: Box<Self>) -> Result<SinkStats, TransportError>;
}

/// The learner's end of every actor's transitions.
pub trait TransitionSource: Send + std::fmt::Debug {
    /// Appends at most `max` of the transitions that arrived to `out` (each actor's in order;
    /// a batch that does not fit is split and its rest returned first by the next call),
    /// waiting up to `timeout` for the first one without spinning. Returns how many it appended;
    /// 0 means the timeout passed (or `max` is 0). Malformed batches are dropped whole and
    /// counted in [`stats`]. What is not taken stays queued and holds its actor (see the
    /// crate's pacing contract).
    ///
    /// [`stats`]: TransitionSource::stats
    fn recv(
        &mut self,
        out: &mut Vec<Transition>,
        max: usize,
        timeout: Duration,
    ) -> Result<usize, TransportError>;

    fn stats(&self) -> SourceStats;
}

/// The learner's end of the weights channel.
pub trait WeightsPublisher: Send + std::fmt::Debug {
    /// Makes this snapshot the latest; `version` must be greater than every earlier one.
    fn publish(&mut self, version: u64, level: u32, payload: &[u8]) -> Result<(), TransportError>;
}

/// An actor's end of the weights channel (a latest-value channel: intermediate snapshots may
/// be skipped, the newest never is).
pub trait WeightsSubscriber: Send + std::fmt::Debug {
    /// The newest snapshot not returned before, if one arrived; never blocks.
    fn try_latest(&mut self) -> Result<Option<WeightsSnapshot>, TransportError>;

    /// Like [`try_latest`](WeightsSubscriber::try_latest), waiting up to `timeout` for one.
    fn wait_newer(&mut self, timeout: Duration) -> Result<Option<WeightsSnapshot>, TransportError>;
}

/// One weights snapshot as received by an actor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WeightsSnapshot {
    pub version: u64,
    /// Priority level to act with (0 = pre-training).
    pub level: u32,
    pub payload: Vec<u8>,
}

/// What a sink sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SinkStats {
    pub batches: u64,
    pub transitions: u64,
    /// Of `transitions`, those sent while no learner was connected (shared memory, while the
    /// learner restarts): lost, and counted and logged here rather than silently. gRPC fails
    /// the send instead, so it is 0 there.
    pub undelivered: u64,
    /// New connections after the learner was lost (gRPC: it restarted, or a link went down).
    pub reconnects: u64,
    /// Batches sent again on a new connection because the lost one had not confirmed them (a
    /// learner that had taken one in already confirms the copy without taking it twice; a
    /// restarted learner takes it in).
    pub resent_batches: u64,
}

/// What a source accepted and rejected.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SourceStats {
    /// Batches wholly taken by `recv`.
    pub batches: u64,
    /// Transitions returned by `recv`.
    pub transitions: u64,
    pub rejected_batches: u64,
    /// Why the latest rejected batch was rejected.
    pub last_rejection: Option<String>,
    /// Batches sent again after a reconnect that had already been taken: confirmed, not taken
    /// twice (gRPC).
    pub duplicate_batches: u64,
}

pub use psqd_run::config::TransportKind;

/// Sizes every buffer and message is bounded by.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Most transitions in one batch.
    pub max_batch: usize,
    /// Largest weights snapshot payload in bytes.
    pub max_weights_bytes: usize,
    /// Most actors that send at the same time (`limits.max_actors`).
    pub max_actors: usize,
    /// Bytes the learner's gRPC ingest holds at most, over all streams (`limits.ingest_bytes`).
    pub ingest_bytes: u64,
    /// Bounds on the values of a record the learner accepts (default: finite only).
    pub values: ValueLimits,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_batch: 1024,
            max_weights_bytes: 8 << 20,
            max_actors: psqd_run::config::DEFAULT_MAX_ACTORS,
            ingest_bytes: psqd_run::config::DEFAULT_INGEST_BYTES,
            values: ValueLimits::FINITE,
        }
    }
}

/// Everything a process needs to open its ports of one run's data plane.
#[derive(Debug, Clone)]
pub struct TransportConfig {
    pub run_id: String,
    pub dims: WireDims,
    pub kind: TransportKind,
    pub limits: Limits,
    pub shm: ShmOptions,
    pub grpc: GrpcOptions,
}

/// Longest run id: it becomes part of file and service names.
pub const MAX_RUN_ID_LEN: usize = 48;

impl TransportConfig {
    /// The defaults for a run of this environment; the run id must be 1..=48 characters of
    /// `[A-Za-z0-9_-]` (it names files).
    pub fn new(run_id: &str, spec: &EnvSpec, kind: TransportKind) -> Result<Self, TransportError> {
        validate_run_id(run_id)?;
        Ok(Self {
            run_id: run_id.to_string(),
            dims: WireDims::from_spec(spec)?,
            kind,
            limits: Limits::default(),
            shm: ShmOptions::default(),
            grpc: GrpcOptions::default(),
        })
    }
}

impl TransportConfig {
    /// The data plane of run `run_id` as its configuration `run` sizes it: the same for the
    /// learner and every actor (the shared memory's capacities must agree on both sides).
    pub fn of_run(
        run_id: &str,
        run: &psqd_run::RunConfig,
        kind: TransportKind,
    ) -> Result<Self, TransportError> {
        let mut cfg = Self::new(run_id, &run.spec, kind)?;
        let limits = &run.file.limits;
        cfg.limits.values = limits.values();
        cfg.limits.max_actors = limits.max_actors;
        cfg.limits.ingest_bytes = limits.ingest_bytes;
        Ok(cfg)
    }

    /// Most batches of one actor in flight (sent, not yet wholly taken by the learner) before
    /// its `send` blocks: the bound of the pacing contract for this config's transport.
    pub fn in_flight_batches(&self) -> usize {
        match self.kind {
            TransportKind::Shm => shm::subscriber_queue(&self.shm) + 1,
            TransportKind::Grpc => self.grpc.queue_batches.max(1),
        }
    }
}

fn validate_run_id(run_id: &str) -> Result<(), TransportError> {
    let ok = !run_id.is_empty()
        && run_id.len() <= MAX_RUN_ID_LEN
        && run_id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(TransportError::Config {
            key: "run_id",
            detail: format!("{run_id:?} is not 1..={MAX_RUN_ID_LEN} characters of [A-Za-z0-9_-]"),
        })
    }
}

/// An actor's two ports.
#[derive(Debug)]
pub struct ActorPorts {
    pub sink: Box<dyn TransitionSink>,
    pub weights: Box<dyn WeightsSubscriber>,
}

/// The learner's two ports.
#[derive(Debug)]
pub struct LearnerPorts {
    pub source: Box<dyn TransitionSource>,
    pub weights: Box<dyn WeightsPublisher>,
    /// Where the gRPC `Learner` service listens (gRPC only; the real port when `listen` had 0).
    pub grpc_addr: Option<SocketAddr>,
}

/// Opens the learner's ports of a run. Over shm this creates the services (or joins them);
/// over gRPC it starts the `Learner` server on `cfg.grpc.listen`.
pub fn open_learner(cfg: &TransportConfig) -> Result<LearnerPorts, TransportError> {
    match cfg.kind {
        TransportKind::Shm => Ok(LearnerPorts {
            source: Box::new(shm::ShmSource::open(cfg)?),
            weights: Box::new(shm::ShmWeightsPublisher::open(cfg)?),
            grpc_addr: None,
        }),
        TransportKind::Grpc => {
            let (source, weights, addr) = grpc::open_learner(cfg)?;
            Ok(LearnerPorts {
                source: Box::new(source),
                weights: Box::new(weights),
                grpc_addr: Some(addr),
            })
        }
    }
}

/// Opens an actor's ports; returns once the learner is there to receive (ready-handshake:
/// over shm the learner's `recv` acknowledges the sink, so the learner must be receiving;
/// waits up to `shm.ready_timeout` / `grpc.connect_timeout`).
pub fn open_actor(cfg: &TransportConfig, actor_id: u32) -> Result<ActorPorts, TransportError> {
    Ok(ActorPorts {
        sink: open_sink(cfg, actor_id)?,
        weights: open_weights_subscriber(cfg, actor_id)?,
    })
}

/// An actor's transition sink alone.
pub fn open_sink(
    cfg: &TransportConfig,
    actor_id: u32,
) -> Result<Box<dyn TransitionSink>, TransportError> {
    Ok(match cfg.kind {
        TransportKind::Shm => Box::new(shm::ShmSink::open(cfg, actor_id)?),
        TransportKind::Grpc => Box::new(grpc::GrpcSink::open(cfg, actor_id)?),
    })
}

/// An actor's weights subscriber alone.
pub fn open_weights_subscriber(
    cfg: &TransportConfig,
    actor_id: u32,
) -> Result<Box<dyn WeightsSubscriber>, TransportError> {
    Ok(match cfg.kind {
        TransportKind::Shm => Box::new(shm::ShmWeightsSubscriber::open(cfg)?),
        TransportKind::Grpc => Box::new(grpc::GrpcWeightsSubscriber::open(cfg, actor_id)?),
    })
}

/// The check every batch passes on both ends: size, actor, dimensions, values.
pub(crate) fn validate_batch(
    dims: WireDims,
    actor_id: u32,
    max_batch: usize,
    batch: &[Transition],
) -> Result<(), TransportError> {
    check_batch_len(max_batch, batch.len())?;
    if RecordCheck::new(dims)
        .for_actor(actor_id)
        .accepts_all(batch)
    {
        return Ok(());
    }
    Err(explain_rejection(
        dims,
        ValueLimits::FINITE,
        actor_id,
        batch,
    ))
}

/// [`validate_batch`] with the value bounds `values`, while copying the batch to `dst` (as
/// long as `batch`), in one pass over the data. Every record is read once and what is checked
/// is the copy, so a sender rewriting shared memory meanwhile cannot slip a value past the
/// check; a refused batch is explained from the copy too. On an error `dst` holds records the
/// caller must not use.
pub(crate) fn validate_copy(
    dims: WireDims,
    values: ValueLimits,
    actor_id: u32,
    max_batch: usize,
    batch: &[Transition],
    dst: &mut [std::mem::MaybeUninit<Transition>],
) -> Result<(), TransportError> {
    check_batch_len(max_batch, batch.len())?;
    if RecordCheck::with_limits(dims, values)
        .for_actor(actor_id)
        .copy_checked(batch, dst)
    {
        return Ok(());
    }
    // SAFETY: `copy_checked` wrote every element of `dst`, accepted or not.
    let copy =
        unsafe { &*(dst as *const [std::mem::MaybeUninit<Transition>] as *const [Transition]) };
    Err(explain_rejection(dims, values, actor_id, copy))
}

fn check_batch_len(max_batch: usize, len: usize) -> Result<(), TransportError> {
    if len == 0 {
        return Err(TransportError::EmptyBatch);
    }
    if len > max_batch {
        return Err(TransportError::BatchTooLarge {
            max: max_batch,
            found: len,
        });
    }
    Ok(())
}

/// The slow path of a refused batch: names the first offending record's problem.
#[cold]
#[inline(never)]
fn explain_rejection(
    dims: WireDims,
    values: ValueLimits,
    actor_id: u32,
    batch: &[Transition],
) -> TransportError {
    for t in batch {
        if t.actor_id != actor_id {
            return TransportError::ActorMismatch {
                batch: actor_id,
                record: t.actor_id,
            };
        }
        if let Err(err) = t.validate_within(dims, values) {
            return err.into();
        }
    }
    // The fast check and the explaining one agree (a property test holds them to it), and
    // both looked at the same private records; reaching here is a bug, not bad input.
    debug_assert!(
        false,
        "the fast check refused a batch the explaining one accepts"
    );
    TransportError::Shm {
        what: "record check",
        detail: "a batch was refused without a reason".into(),
    }
}

/// The check every weights snapshot passes on both ends: size and increasing version.
pub(crate) fn check_weights(
    last: Option<u64>,
    max_bytes: usize,
    version: u64,
    len: usize,
) -> Result<(), TransportError> {
    if len > max_bytes {
        return Err(TransportError::WeightsTooLarge {
            max: max_bytes,
            found: len,
        });
    }
    match last {
        Some(last) if version <= last => Err(TransportError::StaleVersion {
            last,
            found: version,
        }),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_that_cannot_name_files_are_rejected() {
        for bad in ["", "a/b", "with space", &"x".repeat(MAX_RUN_ID_LEN + 1)] {
            assert!(validate_run_id(bad).is_err(), "{bad:?}");
        }
        validate_run_id("run-2024_01").unwrap();
    }

    #[test]
    fn both_transports_bound_an_actor_to_the_same_batches_in_flight_by_default() {
        let spec = EnvSpec {
            name: "point-nav".into(),
            obs_dim: 2,
            action_dim: 2,
            subtasks: vec!["a".into(), "b".into()],
            horizon: 101,
        };
        let shm = TransportConfig::new("r", &spec, TransportKind::Shm).unwrap();
        let grpc = TransportConfig::new("r", &spec, TransportKind::Grpc).unwrap();
        assert_eq!(shm.in_flight_batches(), 16);
        assert_eq!(grpc.in_flight_batches(), 16);
    }

    #[test]
    fn weights_versions_must_increase() {
        check_weights(None, 10, 0, 10).unwrap();
        check_weights(Some(3), 10, 4, 1).unwrap();
        assert!(matches!(
            check_weights(Some(3), 10, 3, 1),
            Err(TransportError::StaleVersion { last: 3, found: 3 })
        ));
        assert!(matches!(
            check_weights(None, 10, 1, 11),
            Err(TransportError::WeightsTooLarge { max: 10, found: 11 })
        ));
    }
}
