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
//!   ([`SinkStats::undelivered`]) and logged, never dropped silently, and once a learner
//!   subscribes again the sink hand-shakes anew before its next batch. A learner killed with
//!   SIGKILL cannot detach: the actor fills its queue and waits there until the next learner's
//!   start clears the dead one; what the dead learner had queued (at most `buffer_batches` per
//!   actor) died with it and is not in `undelivered` (tested with a real killed process);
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

use std::mem::MaybeUninit;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::node::{DeadNodeView, Node, NodeBuilder};
use iceoryx2::port::ReceiveError;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use psqd_core::wire::{Transition, ValueLimits, WireDims};

use crate::{
    SinkStats, SourceStats, TransitionSink, TransitionSource, TransportConfig, TransportError,
    WeightsPublisher, WeightsSnapshot, WeightsSubscriber, check_weights, validate_copy,
    validate_run_id,
};

/// Thread-safe iceoryx2 ports, so sinks and sources can move to the thread that uses them.
type Svc = ipc_threadsafe::Service;

/// A loaned, not yet written transition batch.
type BatchSlot = SampleMutUninit<Svc, [MaybeUninit<Transition>], BatchHeader>;

/// Per-sample header of a transition batch.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BatchHeader {
    /// Per-actor batch counter, from 0.
    pub batch_seq: u64,
    pub actor_id: u32,
    /// Number of transitions in the slice (must equal the slice length).
    pub count: u32,
    /// [`BatchHeader::HELLO`] / [`BatchHeader::CLOSE`] on a sink's empty marker samples.
    pub flags: u32,
    pub reserved: u32,
}

impl BatchHeader {
    /// The sender is closing: the learner acknowledges on `transitions.acks` once it got here.
    pub const CLOSE: u32 = 1;
    /// The sender is new: the learner acknowledges once it is connected to the sender.
    pub const HELLO: u32 = 2;
}

// SAFETY: `#[repr(C)]`, plain integers, no padding (8 + 4 + 4 + 4 + 4 bytes).
unsafe impl ZeroCopySend for BatchHeader {
    unsafe fn type_name() -> &'static str {
        "psqd.BatchHeader.v1"
    }
}

/// Per-sample header of a weights snapshot.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WeightsHeader {
    pub version: u64,
    pub level: u32,
    pub reserved: u32,
}

// SAFETY: `#[repr(C)]`, plain integers, no padding (8 + 4 + 4 bytes).
unsafe impl ZeroCopySend for WeightsHeader {
    unsafe fn type_name() -> &'static str {
        "psqd.WeightsHeader.v1"
    }
}

/// Capacities of the shared-memory services; every process of a run must use the same.
#[derive(Debug, Clone, PartialEq)]
pub struct ShmOptions {
    /// Batches of each actor in flight (sent, not yet wholly taken by the learner's `recv`)
    /// before its `send` blocks; at least 2 (see [`subscriber_queue`]).
    pub buffer_batches: usize,
    /// How long a sink waits for the learner's subscriber before giving up.
    pub ready_timeout: Duration,
}

impl Default for ShmOptions {
    fn default() -> Self {
        Self {
            buffer_batches: 16,
            ready_timeout: Duration::from_secs(30),
        }
    }
}

/// The learner's queue per actor: `buffer_batches` less the one batch a `recv` may hold
/// partly taken (the source keeps its sample borrowed, outside the queue, until it is all taken).
pub(crate) fn subscriber_queue(opts: &ShmOptions) -> usize {
    opts.buffer_batches.saturating_sub(1).max(1)
}

/// The iceoryx2 file prefix of a run: everything the run creates starts with it.
pub fn run_prefix(run_id: &str) -> String {
    format!("psqd_{run_id}_")
}

/// Names of the run's services.
#[derive(Debug, Clone)]
pub struct ServiceNames {
    pub transitions: String,
    pub transitions_ready: String,
    pub transitions_acks: String,
    pub weights: String,
    pub weights_joined: String,
    pub weights_published: String,
}

impl ServiceNames {
    pub fn for_run(run_id: &str) -> Self {
        let base = format!("psqd/{run_id}");
        Self {
            transitions: format!("{base}/transitions"),
            transitions_ready: format!("{base}/transitions.ready"),
            transitions_acks: format!("{base}/transitions.acks"),
            weights: format!("{base}/weights"),
            weights_joined: format!("{base}/weights.joined"),
            weights_published: format!("{base}/weights.published"),
        }
    }
}

/// Largest actor id over shm: close acknowledgements are event ids.
pub const MAX_SHM_ACTOR_ID: u32 = 4095;

/// Publisher slots beyond `max_actors`: a restarted actor may connect before the slot of the
/// killed one is reclaimed.
const SPARE_PORTS: usize = 4;

/// The iceoryx2 config of a run: the default one with the run's prefix.
pub fn run_config(run_id: &str) -> Result<Config, TransportError> {
    let mut config = Config::default();
    config.global.prefix = FileName::new(run_prefix(run_id).as_bytes())
        .map_err(|e| TransportError::shm("run prefix", e))?;
    Ok(config)
}

/// A node of this run, after removing what dead processes of the run left behind.
pub fn open_node(cfg: &TransportConfig) -> Result<Node<Svc>, TransportError> {
    let config = run_config(&cfg.run_id)?;
    let node = NodeBuilder::new()
        .config(&config)
        // Signals belong to the process (the binaries' shutdown handling), not to a library.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| TransportError::shm("create node", e))?;
    let cleanup = node.try_cleanup_dead_nodes();
    if cleanup.cleanups > 0 || cleanup.failed_cleanups > 0 {
        tracing::info!(
            run_id = cfg.run_id,
            cleaned = cleanup.cleanups,
            failed = cleanup.failed_cleanups,
            "removed stale shared-memory resources of dead processes"
        );
    }
    Ok(node)
}

fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(|e| TransportError::shm("service name", e))
}

/// The run's dimensions as service attributes (checked by every process that opens).
fn dims_attributes(dims: WireDims) -> Result<AttributeVerifier, TransportError> {
    let pairs = [
        ("psqd.obs_dim", dims.obs_dim()),
        ("psqd.action_dim", dims.action_dim()),
        ("psqd.n_subtasks", dims.n_subtasks()),
    ];
    let mut verifier = AttributeVerifier::new();
    for (key, value) in pairs {
        let key = key
            .try_into()
            .map_err(|e| TransportError::shm("attribute key", e))?;
        let value = value
            .to_string()
            .as_str()
            .try_into()
            .map_err(|e| TransportError::shm("attribute value", e))?;
        verifier = verifier
            .require(&key, &value)
            .map_err(|e| TransportError::shm("attribute", e))?;
    }
    Ok(verifier)
}

fn transitions_service(
    node: &Node<Svc>,
    cfg: &TransportConfig,
) -> Result<PubSubFactory<Svc, [Transition], BatchHeader>, TransportError> {
    let names = ServiceNames::for_run(&cfg.run_id);
    node.service_builder(&service_name(&names.transitions)?)
        .publish_subscribe::<[Transition]>()
        .user_header::<BatchHeader>()
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(subscriber_queue(&cfg.shm))
        // One per publisher: what makes `ShmSource::drain` fair across actors (and what holds
        // a partly taken batch's place in its actor's flight).
        .subscriber_max_borrowed_samples(1)
        .max_publishers(cfg.limits.max_actors + SPARE_PORTS)
        // One learner; a second slot for a restarted learner whose predecessor is being cleaned.
        .max_subscribers(2)
        .max_nodes(cfg.limits.max_actors + SPARE_PORTS + 2)
        .open_or_create_with_attributes(&dims_attributes(cfg.dims)?)
        .map_err(|e| dims_or_shm_error(cfg, "open transitions service", e))
}

/// Attribute mismatches are the run's dimensions disagreeing: say so plainly.
fn dims_or_shm_error(
    cfg: &TransportConfig,
    what: &'static str,
    err: impl std::fmt::Debug,
) -> TransportError {
    let detail = format!("{err:?}");
    if detail.contains("IncompatibleAttributes") {
        TransportError::Shm {
            what,
            detail: format!(
                "the run's service has other dimensions than obs_dim {} action_dim {} n_subtasks {}",
                cfg.dims.obs_dim(),
                cfg.dims.action_dim(),
                cfg.dims.n_subtasks()
            ),
        }
    } else {
        TransportError::Shm { what, detail }
    }
}

/// Event ids of the wake-up services: one is enough. Every wait resets the listener's whole id
/// range (one atomic per id), so a large range costs on every `recv`.
const WAKE_EVENT_IDS: usize = 1;

fn event_service(
    node: &Node<Svc>,
    name: &str,
    cfg: &TransportConfig,
    max_event_id: usize,
) -> Result<EventFactory<Svc>, TransportError> {
    let ports = cfg.limits.max_actors + SPARE_PORTS + 2;
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(ports)
        .max_listeners(ports)
        .max_nodes(ports + 2)
        .event_id_max_value(max_event_id)
        .open_or_create()
        .map_err(|e| TransportError::shm("open event service", e))
}

fn weights_service(
    node: &Node<Svc>,
    cfg: &TransportConfig,
) -> Result<PubSubFactory<Svc, [u8], WeightsHeader>, TransportError> {
    let names = ServiceNames::for_run(&cfg.run_id);
    node.service_builder(&service_name(&names.weights)?)
        .publish_subscribe::<[u8]>()
        .user_header::<WeightsHeader>()
        // Latest-value channel: a superseded snapshot may be overwritten in a slow actor's
        // queue (that is the point); transitions never are.
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .max_publishers(2)
        .max_subscribers(cfg.limits.max_actors + SPARE_PORTS)
        .max_nodes(cfg.limits.max_actors + SPARE_PORTS + 2)
        .open_or_create()
        .map_err(|e| TransportError::shm("open weights service", e))
}

/// Actor side: sends transition batches into the learner's queue.
pub struct ShmSink {
    publisher: Publisher<Svc, [Transition], BatchHeader>,
    /// A slot loaned after the previous send, for the next batch of the same length: loaning
    /// costs about 2 µs (the returned-chunk queues live in the learner's cache), which this
    /// moves from the latency path to the time the learner is waking up anyway.
    next: Option<BatchSlot>,
    notifier: Notifier<Svc>,
    acks: Listener<Svc>,
    ack_timeout: Duration,
    dims: WireDims,
    values: ValueLimits,
    actor_id: u32,
    max_batch: usize,
    stats: SinkStats,
    /// The last batch found no learner: re-handshake with the next one before sending.
    learner_gone: bool,
    ready_timeout: Duration,
    service: PubSubFactory<Svc, [Transition], BatchHeader>,
    // Ports borrow nothing from these, but they must outlive the ports.
    _event: EventFactory<Svc>,
    _acks_event: EventFactory<Svc>,
    _node: Node<Svc>,
}

impl std::fmt::Debug for ShmSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmSink")
            .field("actor_id", &self.actor_id)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl ShmSink {
    /// Connects to the run's transition service and returns once the learner is connected to
    /// this sink (the ready-handshake, see [`ShmSink::handshake`]).
    pub fn open(cfg: &TransportConfig, actor_id: u32) -> Result<Self, TransportError> {
        if actor_id > MAX_SHM_ACTOR_ID {
            return Err(TransportError::Config {
                key: "actor_id",
                detail: format!("{actor_id} exceeds the shared-memory maximum {MAX_SHM_ACTOR_ID}"),
            });
        }
        let node = open_node(cfg)?;
        let service = transitions_service(&node, cfg)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(cfg.limits.max_batch)
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            // The slot loaned ahead for the next batch, and one for a batch of another length
            // or a marker.
            .max_loaned_samples(2)
            .create()
            .map_err(|e| TransportError::shm("create publisher", e))?;
        let names = ServiceNames::for_run(&cfg.run_id);
        let event = event_service(&node, &names.transitions_ready, cfg, WAKE_EVENT_IDS)?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| TransportError::shm("create notifier", e))?;
        let acks_event = event_service(
            &node,
            &names.transitions_acks,
            cfg,
            MAX_SHM_ACTOR_ID as usize,
        )?;
        let acks = acks_event
            .listener_builder()
            .create()
            .map_err(|e| TransportError::shm("create ack listener", e))?;
        let started = Instant::now();
        while service.dynamic_config().number_of_subscribers() == 0 {
            if started.elapsed() > cfg.shm.ready_timeout {
                return Err(TransportError::NotReady {
                    what: "learner subscriber",
                    waited_ms: started.elapsed().as_millis(),
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        publisher
            .update_connections()
            .map_err(|e| TransportError::shm("connect to learner", e))?;
        let sink = Self {
            publisher,
            next: None,
            notifier,
            acks,
            ack_timeout: cfg.shm.ready_timeout.saturating_sub(started.elapsed()),
            dims: cfg.dims,
            values: cfg.limits.values,
            actor_id,
            max_batch: cfg.limits.max_batch,
            stats: SinkStats::default(),
            learner_gone: false,
            ready_timeout: cfg.shm.ready_timeout,
            service,
            _event: event,
            _acks_event: acks_event,
            _node: node,
        };
        sink.handshake(sink.ack_timeout)?;
        Ok(sink)
    }

    fn learner_connected(&self) -> bool {
        self.service.dynamic_config().number_of_subscribers() > 0
    }

    /// After batches found no learner (it was restarting): once a learner subscribes again,
    /// connect and hand-shake as on open, so its first batches are not dropped either.
    fn rejoin(&mut self) -> Result<(), TransportError> {
        self.publisher
            .update_connections()
            .map_err(|e| TransportError::shm("connect to learner", e))?;
        self.handshake(self.ready_timeout)?;
        self.learner_gone = false;
        tracing::info!(
            actor_id = self.actor_id,
            undelivered = self.stats.undelivered,
            "a learner is connected again"
        );
        Ok(())
    }

    /// iceoryx2 silently discards a sample that finds the subscriber's queue full while the
    /// subscriber has not yet attached to this publisher's connection (it attaches on its next
    /// `receive`). So before the first batch: send a hello marker and wait until the learner
    /// has received it; from then on a full queue blocks instead (backpressure).
    fn handshake(&self, timeout: Duration) -> Result<(), TransportError> {
        let started = Instant::now();
        loop {
            self.send_marker(BatchHeader::HELLO)?;
            if self.wait_ack(Duration::from_millis(200))? {
                return Ok(());
            }
            if started.elapsed() >= timeout {
                return Err(TransportError::NotReady {
                    what: "learner hello acknowledgement",
                    waited_ms: started.elapsed().as_millis(),
                });
            }
        }
    }

    /// An empty sample carrying only `flags`, for the learner to acknowledge.
    fn send_marker(&self, flags: u32) -> Result<(), TransportError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(0)
            .map_err(|e| TransportError::shm("loan marker", e))?;
        *sample.user_header_mut() = BatchHeader {
            batch_seq: self.stats.batches,
            actor_id: self.actor_id,
            count: 0,
            flags,
            reserved: 0,
        };
        sample
            .write_from_slice(&[])
            .send()
            .map_err(|e| TransportError::shm("send marker", e))?;
        self.notifier
            .notify()
            .map_err(|e| TransportError::shm("notify learner", e))?;
        Ok(())
    }

    /// Waits up to `timeout` for the learner's acknowledgement of this actor's marker.
    fn wait_ack(&self, timeout: Duration) -> Result<bool, TransportError> {
        let started = Instant::now();
        let mut acked = false;
        while !acked && started.elapsed() < timeout {
            self.acks
                .timed_wait(
                    |event| acked |= event.id.as_value() == self.actor_id as usize,
                    timeout.saturating_sub(started.elapsed()),
                )
                .map_err(|e| TransportError::shm("wait for acknowledgement", e))?;
        }
        Ok(acked)
    }
}

impl TransitionSink for ShmSink {
    fn send(&mut self, batch: &[Transition]) -> Result<(), TransportError> {
        // Checked before the loan so an oversized batch never asks for more than a slot holds.
        if batch.len() > self.max_batch {
            return Err(TransportError::BatchTooLarge {
                max: self.max_batch,
                found: batch.len(),
            });
        }
        if self.learner_gone && self.learner_connected() {
            self.rejoin()?;
        }
        let mut sample = match self.next.take() {
            Some(slot) if slot.payload().len() == batch.len() => slot,
            _ => self
                .publisher
                .loan_slice_uninit(batch.len())
                .map_err(|e| TransportError::shm("loan batch", e))?,
        };
        *sample.user_header_mut() = BatchHeader {
            batch_seq: self.stats.batches,
            actor_id: self.actor_id,
            count: batch.len() as u32,
            flags: 0,
            reserved: 0,
        };
        // Checked while copying into shared memory (one pass); a refused batch is never sent:
        // the loan goes back to the pool when `sample` drops.
        validate_copy(
            self.dims,
            self.values,
            self.actor_id,
            self.max_batch,
            batch,
            sample.payload_mut(),
        )?;
        // SAFETY: `validate_copy` wrote every element of the payload.
        let sample = unsafe { sample.assume_init() };
        let delivered = sample
            .send()
            .map_err(|e| TransportError::shm("send batch", e))?;
        self.notifier
            .notify()
            .map_err(|e| TransportError::shm("notify learner", e))?;
        self.stats.batches += 1;
        self.stats.transitions += batch.len() as u64;
        if delivered == 0 {
            if !self.learner_gone {
                tracing::warn!(
                    actor_id = self.actor_id,
                    "no learner is connected; transitions are dropped (and counted) until one is"
                );
                self.learner_gone = true;
            }
            self.stats.undelivered += batch.len() as u64;
        }
        // Actors send batches of one length: have its slot ready. A failed loan is not this
        // batch's error; the next send loans again and reports it.
        self.next = self.publisher.loan_slice_uninit(batch.len()).ok();
        Ok(())
    }

    fn close(mut self: Box<Self>) -> Result<SinkStats, TransportError> {
        self.next = None;
        if self.learner_gone && !self.learner_connected() {
            // Nothing is queued anywhere, and no learner would acknowledge.
            return Ok(self.stats);
        }
        // What a publisher has queued is discarded when it goes away before the learner
        // attached to it: send a close marker and stay until the learner has received it.
        self.send_marker(BatchHeader::CLOSE)?;
        if !self.wait_ack(self.ack_timeout)? {
            return Err(TransportError::NotReady {
                what: "learner close acknowledgement",
                waited_ms: self.ack_timeout.as_millis(),
            });
        }
        Ok(self.stats)
    }
}

/// Learner side: receives every actor's batches, woken by events (no busy polling).
pub struct ShmSource {
    subscriber: Subscriber<Svc, [Transition], BatchHeader>,
    listener: Listener<Svc>,
    /// The listener's socket, polled directly (see [`ShmSource::recv`]).
    listener_fd: i32,
    /// Reused by [`ShmSource::drain`].
    held: Vec<Sample<Svc, [Transition], BatchHeader>>,
    /// The batch a `recv` returned only part of: its checked copy is `partial_buf`.
    partial: Option<PartialBatch>,
    partial_buf: Vec<Transition>,
    acks: Notifier<Svc>,
    dims: WireDims,
    values: ValueLimits,
    max_batch: usize,
    stats: SourceStats,
    _service: PubSubFactory<Svc, [Transition], BatchHeader>,
    _event: EventFactory<Svc>,
    _acks_event: EventFactory<Svc>,
    _node: Node<Svc>,
}

/// A batch split by `recv`'s `max`: the rest of its checked copy is returned first by the next
/// `recv`. The sample stays borrowed until then, so the batch keeps its place in flight.
struct PartialBatch {
    _sample: Sample<Svc, [Transition], BatchHeader>,
    /// Transitions of `partial_buf` already returned.
    offset: usize,
}

impl std::fmt::Debug for ShmSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmSource")
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl ShmSource {
    pub fn open(cfg: &TransportConfig) -> Result<Self, TransportError> {
        let node = open_node(cfg)?;
        let service = transitions_service(&node, cfg)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(subscriber_queue(&cfg.shm))
            .create()
            .map_err(|e| TransportError::shm("create subscriber", e))?;
        let names = ServiceNames::for_run(&cfg.run_id);
        let event = event_service(&node, &names.transitions_ready, cfg, WAKE_EVENT_IDS)?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| TransportError::shm("create listener", e))?;
        let acks_event = event_service(
            &node,
            &names.transitions_acks,
            cfg,
            MAX_SHM_ACTOR_ID as usize,
        )?;
        let acks = acks_event
            .notifier_builder()
            .create()
            .map_err(|e| TransportError::shm("create ack notifier", e))?;
        // SAFETY: the descriptor is only polled, never closed or read here; it stays valid as
        // long as the listener, which the source owns.
        let listener_fd = unsafe { listener.file_descriptor().native_handle() };
        Ok(Self {
            subscriber,
            listener,
            listener_fd,
            held: Vec::with_capacity(cfg.limits.max_actors + SPARE_PORTS),
            partial: None,
            partial_buf: Vec::with_capacity(cfg.limits.max_batch),
            acks,
            dims: cfg.dims,
            values: cfg.limits.values,
            max_batch: cfg.limits.max_batch,
            stats: SourceStats::default(),
            _service: service,
            _event: event,
            _acks_event: acks_event,
            _node: node,
        })
    }

    /// Moves up to `max` queued transitions into `out`, fairly across actors; a malformed batch
    /// is counted and dropped whole.
    ///
    /// iceoryx2's `receive` always serves the first publisher that has data, which lets one
    /// fast actor starve the others while the learner is saturated. Each subscriber may borrow
    /// only one sample per publisher, so holding the samples of a round makes `receive` move
    /// on to the next publisher: every round takes at most one batch from each actor. A round
    /// receives only while what it holds may still fit in `max`, so only its last batch can be
    /// split.
    fn drain(&mut self, out: &mut Vec<Transition>, max: usize) -> Result<usize, TransportError> {
        let mut received = self.take_partial(out, max);
        // The samples of one round; the vector is kept between calls (no allocation per recv).
        let mut held = std::mem::take(&mut self.held);
        for _round in 0..MAX_ROUNDS_PER_RECV {
            let mut offered = received;
            while offered < max {
                match self.subscriber.receive() {
                    Ok(Some(sample)) => {
                        offered += sample.payload().len();
                        held.push(sample);
                    }
                    Ok(None) | Err(ReceiveError::ExceedsMaxBorrows) => break,
                    Err(e) => return Err(TransportError::shm("receive batch", e)),
                }
            }
            if held.is_empty() {
                break;
            }
            for sample in held.drain(..) {
                received += self.accept(sample, out, max - received)?;
            }
            if received >= max {
                break;
            }
        }
        self.held = held;
        Ok(received)
    }

    /// Returns up to `room` more of the partly taken batch; once all of it is out, its sample
    /// goes back (and its place in the actor's flight with it).
    fn take_partial(&mut self, out: &mut Vec<Transition>, room: usize) -> usize {
        let Some(partial) = &mut self.partial else {
            return 0;
        };
        let end = self
            .partial_buf
            .len()
            .min(partial.offset.saturating_add(room));
        out.extend_from_slice(&self.partial_buf[partial.offset..end]);
        let taken = end - partial.offset;
        partial.offset = end;
        self.stats.transitions += taken as u64;
        if end == self.partial_buf.len() {
            self.partial = None;
            self.stats.batches += 1;
        }
        taken
    }

    /// Validates one batch and appends up to `room` of it (or acknowledges a sink's hello /
    /// close marker); a batch longer than `room` is kept, checked whole, for the next `recv`.
    fn accept(
        &mut self,
        sample: Sample<Svc, [Transition], BatchHeader>,
        out: &mut Vec<Transition>,
        room: usize,
    ) -> Result<usize, TransportError> {
        let header = *sample.user_header();
        let records = sample.payload();
        let marker = header.flags & (BatchHeader::HELLO | BatchHeader::CLOSE) != 0;
        if marker && records.is_empty() && header.actor_id <= MAX_SHM_ACTOR_ID {
            // Hello: the subscriber is attached to this sink now. Close: everything the actor
            // sent before is in `out` (per-publisher order).
            self.acks
                .notify_with_custom_event_id(EventId::new(header.actor_id as usize))
                .map_err(|e| TransportError::shm("acknowledge marker", e))?;
            return Ok(0);
        }
        let split = records.len() > room;
        let checked = if marker && records.is_empty() {
            // No sink of ours sends it (they refuse such ids on open): a forged marker, refused
            // like a bad batch, never fatal to the learner.
            Err(TransportError::ActorOutOfRange {
                actor: header.actor_id,
                max: MAX_SHM_ACTOR_ID,
            })
        } else if header.count as usize != records.len() {
            Err(TransportError::CountMismatch {
                header: header.count as usize,
                payload: records.len(),
            })
        } else if records.len() > self.max_batch {
            Err(TransportError::BatchTooLarge {
                max: self.max_batch,
                found: records.len(),
            })
        } else {
            // Checked while copying out of shared memory (one pass over the data), into `out`
            // or, when it does not fit, whole into the partial copy.
            let dst = if split {
                debug_assert!(self.partial.is_none(), "one split batch at a time");
                self.partial_buf.clear();
                &mut self.partial_buf
            } else {
                &mut *out
            };
            dst.reserve(records.len());
            let spare = &mut dst.spare_capacity_mut()[..records.len()];
            validate_copy(
                self.dims,
                self.values,
                header.actor_id,
                self.max_batch,
                records,
                spare,
            )
            .map(|()| {
                // SAFETY: `validate_copy` wrote the `records.len()` slots past the old length
                // (reserved above); on an error the length stays and the slots are ignored.
                unsafe { dst.set_len(dst.len() + records.len()) }
            })
        };
        match checked {
            Ok(()) if split => {
                self.partial = Some(PartialBatch {
                    _sample: sample,
                    offset: 0,
                });
                Ok(self.take_partial(out, room))
            }
            Ok(()) => {
                self.stats.batches += 1;
                self.stats.transitions += records.len() as u64;
                Ok(records.len())
            }
            Err(err) => {
                tracing::warn!(actor_id = header.actor_id, %err, "rejected a transition batch");
                self.stats.rejected_batches += 1;
                self.stats.last_rejection = Some(err.to_string());
                Ok(0)
            }
        }
    }
}

/// Rounds (one batch per actor each) one `recv` takes at most, so it returns while actors keep
/// sending.
const MAX_ROUNDS_PER_RECV: usize = 8;

impl TransitionSource for ShmSource {
    /// Returns what is queued at once; only when nothing is does it consume the pending
    /// wake-ups and block until a sink notifies (or `timeout` passes).
    ///
    /// The blocking is a `poll` on the listener's socket, which leaves the wake-up datagram
    /// unread: between a sink's notification and this returning its batch there is no system
    /// call but `poll` itself (iceoryx2's own wait reads and drains the socket first, three
    /// more). The datagram is consumed by the next call that finds the queue empty, off the
    /// latency path; while data keeps coming it stays unread, and sinks skip their `sendto`.
    fn recv(
        &mut self,
        out: &mut Vec<Transition>,
        max: usize,
        timeout: Duration,
    ) -> Result<usize, TransportError> {
        if max == 0 {
            return Ok(0);
        }
        let deadline = Instant::now() + timeout;
        loop {
            let received = self.drain(out, max)?;
            if received > 0 {
                return Ok(received);
            }
            // Consume the notifications of what was already drained, then look again: a
            // batch published in between may have notified before the consumption.
            self.listener
                .try_wait(|_| {})
                .map_err(|e| TransportError::shm("listener", e))?;
            let received = self.drain(out, max)?;
            if received > 0 {
                return Ok(received);
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(0);
            }
            // Anything published from here on notifies the emptied socket, which wakes this.
            wait_readable(self.listener_fd, deadline - now)?;
        }
    }

    fn stats(&self) -> SourceStats {
        self.stats.clone()
    }
}

/// Blocks until `fd` is readable or `timeout` passed (whichever first); retries on signals.
/// Spurious returns are fine: every caller looks again and loops.
fn wait_readable(fd: i32, timeout: Duration) -> Result<(), TransportError> {
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        // Round up: a 0 ms poll for a 300 µs remainder would spin.
        let ms = left.as_micros().div_ceil(1000).min(i32::MAX as u128) as i32;
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid `pollfd` for the duration of the call; callers pass the socket of
        // a listener they own, open for as long as it lives.
        let rc = unsafe { libc::poll(&mut pfd, 1, ms) };
        if rc >= 0 {
            if pfd.revents & (libc::POLLERR | libc::POLLNVAL) != 0 {
                // Would return at once forever: fail instead of spinning until the deadline.
                return Err(TransportError::Shm {
                    what: "wait for wake-up",
                    detail: format!(
                        "listener socket in error state (revents {:#x})",
                        pfd.revents
                    ),
                });
            }
            return Ok(());
        }
        let err = std::io::Error::last_os_error();
        if err.kind() != std::io::ErrorKind::Interrupted {
            return Err(TransportError::shm("wait for wake-up", err));
        }
    }
}

/// Learner side: the latest-value weights channel.
pub struct ShmWeightsPublisher {
    publisher: Arc<Publisher<Svc, [u8], WeightsHeader>>,
    notifier: Notifier<Svc>,
    last_version: Option<u64>,
    max_bytes: usize,
    stop: Arc<AtomicBool>,
    joiner: Option<JoinHandle<()>>,
    _service: PubSubFactory<Svc, [u8], WeightsHeader>,
    _published: EventFactory<Svc>,
    _node: Arc<Node<Svc>>,
}

impl std::fmt::Debug for ShmWeightsPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmWeightsPublisher")
            .field("last_version", &self.last_version)
            .finish_non_exhaustive()
    }
}

impl ShmWeightsPublisher {
    pub fn open(cfg: &TransportConfig) -> Result<Self, TransportError> {
        let node = Arc::new(open_node(cfg)?);
        let service = weights_service(&node, cfg)?;
        let publisher = Arc::new(
            service
                .publisher_builder()
                .initial_max_slice_len(cfg.limits.max_weights_bytes)
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(1)
                .create()
                .map_err(|e| TransportError::shm("create weights publisher", e))?,
        );
        let names = ServiceNames::for_run(&cfg.run_id);
        let published = event_service(&node, &names.weights_published, cfg, WAKE_EVENT_IDS)?;
        let notifier = published
            .notifier_builder()
            .create()
            .map_err(|e| TransportError::shm("create weights notifier", e))?;
        let joined = event_service(&node, &names.weights_joined, cfg, WAKE_EVENT_IDS)?;
        let listener = joined
            .listener_builder()
            .create()
            .map_err(|e| TransportError::shm("create join listener", e))?;
        let history_notifier = published
            .notifier_builder()
            .create()
            .map_err(|e| TransportError::shm("create weights notifier", e))?;
        let stop = Arc::new(AtomicBool::new(false));
        // Hands the history (the latest snapshot) to every subscriber as soon as it joins;
        // iceoryx2 delivers history only when the publisher updates its connections.
        let joiner = {
            let publisher = Arc::clone(&publisher);
            let stop = Arc::clone(&stop);
            std::thread::Builder::new()
                .name("psqd-weights-join".into())
                .spawn(move || {
                    let _joined = joined;
                    while !stop.load(Ordering::Acquire) {
                        match listener.timed_wait(|_| {}, Duration::from_millis(50)) {
                            Ok(0) => {}
                            Ok(_) => {
                                if let Err(e) = publisher.update_connections() {
                                    tracing::warn!(?e, "weights publisher could not connect");
                                }
                                // Wake the new subscriber: its history sample is there now.
                                if let Err(e) = history_notifier.notify() {
                                    tracing::warn!(?e, "weights notifier failed");
                                }
                            }
                            Err(e) => {
                                tracing::warn!(?e, "weights join listener failed");
                                break;
                            }
                        }
                    }
                })
                .map_err(|e| TransportError::shm("spawn join thread", e))?
        };
        Ok(Self {
            publisher,
            notifier,
            last_version: None,
            max_bytes: cfg.limits.max_weights_bytes,
            stop,
            joiner: Some(joiner),
            _service: service,
            _published: published,
            _node: node,
        })
    }
}

impl WeightsPublisher for ShmWeightsPublisher {
    fn publish(&mut self, version: u64, level: u32, payload: &[u8]) -> Result<(), TransportError> {
        check_weights(self.last_version, self.max_bytes, version, payload.len())?;
        let mut sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| TransportError::shm("loan weights", e))?;
        *sample.user_header_mut() = WeightsHeader {
            version,
            level,
            reserved: 0,
        };
        sample
            .write_from_slice(payload)
            .send()
            .map_err(|e| TransportError::shm("send weights", e))?;
        self.notifier
            .notify()
            .map_err(|e| TransportError::shm("notify weights", e))?;
        self.last_version = Some(version);
        Ok(())
    }
}

impl Drop for ShmWeightsPublisher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(joiner) = self.joiner.take() {
            let _ = joiner.join();
        }
    }
}

/// Actor side: gets the latest snapshot at once, then each newer one.
pub struct ShmWeightsSubscriber {
    subscriber: Subscriber<Svc, [u8], WeightsHeader>,
    listener: Listener<Svc>,
    listener_fd: i32,
    last_version: Option<u64>,
    max_bytes: usize,
    _service: PubSubFactory<Svc, [u8], WeightsHeader>,
    _published: EventFactory<Svc>,
    _node: Node<Svc>,
}

impl std::fmt::Debug for ShmWeightsSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmWeightsSubscriber")
            .field("last_version", &self.last_version)
            .finish_non_exhaustive()
    }
}

impl ShmWeightsSubscriber {
    pub fn open(cfg: &TransportConfig) -> Result<Self, TransportError> {
        let node = open_node(cfg)?;
        let service = weights_service(&node, cfg)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .history_request(1)
            .create()
            .map_err(|e| TransportError::shm("create weights subscriber", e))?;
        let names = ServiceNames::for_run(&cfg.run_id);
        let published = event_service(&node, &names.weights_published, cfg, WAKE_EVENT_IDS)?;
        let listener = published
            .listener_builder()
            .create()
            .map_err(|e| TransportError::shm("create weights listener", e))?;
        // Ask the publisher for the history now (the latest snapshot); the event service lives
        // only as long as this call needs it.
        let joined = event_service(&node, &names.weights_joined, cfg, WAKE_EVENT_IDS)?;
        let announcer = joined
            .notifier_builder()
            .create()
            .map_err(|e| TransportError::shm("create join notifier", e))?;
        announcer
            .notify()
            .map_err(|e| TransportError::shm("announce weights subscriber", e))?;
        // SAFETY: as in `ShmSource::open`: only polled, valid as long as the listener.
        let listener_fd = unsafe { listener.file_descriptor().native_handle() };
        Ok(Self {
            subscriber,
            listener,
            listener_fd,
            last_version: None,
            max_bytes: cfg.limits.max_weights_bytes,
            _service: service,
            _published: published,
            _node: node,
        })
    }
}

impl WeightsSubscriber for ShmWeightsSubscriber {
    fn try_latest(&mut self) -> Result<Option<WeightsSnapshot>, TransportError> {
        let mut newest = None;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| TransportError::shm("receive weights", e))?
        {
            let header = *sample.user_header();
            if let Err(err) = check_weights(
                self.last_version,
                self.max_bytes,
                header.version,
                sample.payload().len(),
            ) {
                tracing::warn!(%err, "ignored a weights snapshot");
                continue;
            }
            self.last_version = Some(header.version);
            newest = Some(WeightsSnapshot {
                version: header.version,
                level: header.level,
                payload: sample.payload().to_vec(),
            });
        }
        Ok(newest)
    }

    /// Like [`ShmSource::recv`]: look first, consume stale wake-ups only when there is
    /// nothing, then poll the listener's socket.
    fn wait_newer(&mut self, timeout: Duration) -> Result<Option<WeightsSnapshot>, TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(snapshot) = self.try_latest()? {
                return Ok(Some(snapshot));
            }
            self.listener
                .try_wait(|_| {})
                .map_err(|e| TransportError::shm("weights listener", e))?;
            if let Some(snapshot) = self.try_latest()? {
                return Ok(Some(snapshot));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            wait_readable(self.listener_fd, deadline - now)?;
        }
    }
}

/// Where POSIX shared memory lives on Linux (iceoryx2's segments are files there).
const SHM_DIR: &str = "/dev/shm";

/// Nodes of a run's domain: how many are alive (or cannot be judged), and the dead ones.
fn nodes_of(config: &Config) -> Result<(usize, Vec<DeadNodeView<Svc>>), TransportError> {
    let mut alive = 0usize;
    let mut dead = Vec::new();
    Node::<Svc>::list(config, |state| {
        match state {
            NodeState::Dead(view) => dead.push(view),
            // Inaccessible or half-created: someone may be using it; count it as alive.
            NodeState::Alive(_) | NodeState::Inaccessible(_) | NodeState::Undefined(_) => {
                alive += 1
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| TransportError::shm("list nodes", e))?;
    Ok((alive, dead))
}

/// iceoryx2's per-domain node counter segment(s) of a run (`/dev/shm/psqd_<run>_…_node…
/// .global_mgmt`): the one file that outlives every node on purpose.
fn node_counter_files(config: &Config, run_id: &str) -> Vec<std::path::PathBuf> {
    let prefix = run_prefix(run_id);
    let suffix = config.global.node.global_mgmt_suffix.to_string();
    let Ok(rd) = std::fs::read_dir(SHM_DIR) else {
        return Vec::new();
    };
    rd.flatten()
        .filter(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            name.strip_prefix(&prefix).is_some_and(|rest| {
                // `<hash>_node.<version><suffix>`: the hash has no `_`, so a run whose id
                // extends this one (`<run>_x`) never matches.
                rest.split_once("_node.").is_some_and(|(hash, tail)| {
                    hash.bytes().all(|b| b.is_ascii_hexdigit()) && tail.ends_with(&suffix)
                })
            })
        })
        .map(|e| e.path())
        .collect()
}

/// Cleans the stale resources of a run's dead nodes, then, when no node is left, the node
/// counter. Returns whether the domain is gone.
fn clean_domain(config: &Config, run_id: &str) -> Result<bool, TransportError> {
    let (alive, dead) = nodes_of(config)?;
    if alive > 0 {
        return Ok(false);
    }
    for view in dead {
        view.try_remove_stale_resources()
            .map_err(|e| TransportError::shm("remove stale node", e))?;
    }
    // Look again: a process of the run may have started meanwhile.
    let (alive, dead) = nodes_of(config)?;
    if alive > 0 || !dead.is_empty() {
        return Ok(false);
    }
    // No node of the domain exists, so no process uses the counter; one that starts later
    // creates it anew (node ids carry the pid and the time, so a fresh count is harmless).
    for file in node_counter_files(config, run_id) {
        remove_if_present(&file, "remove node counter")?;
    }
    for file in orphan_node_files(config, run_id) {
        remove_if_present(&file, "remove orphaned node file")?;
        if let Some(dir) = file.parent() {
            // The node's own directory goes once it is empty; a non-empty one is left.
            let _ = std::fs::remove_dir(dir);
        }
    }
    Ok(true)
}

/// Removes `file`; one that is already gone is fine.
fn remove_if_present(file: &std::path::Path, what: &'static str) -> Result<(), TransportError> {
    match std::fs::remove_file(file) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(TransportError::shm(what, e)),
    }
}

/// Files of the run's nodes that iceoryx2 no longer lists: a node's directory under the node
/// directory (`<node dir>/<node id>/psqd_<run>_node.details`) whose monitor is gone, as when a
/// process is killed between writing its details and its monitor, or while its dead node was
/// being cleaned. `Node::list` finds nodes by their monitors, so nothing else removes these.
fn orphan_node_files(config: &Config, run_id: &str) -> Vec<std::path::PathBuf> {
    let prefix = run_prefix(run_id);
    let Ok(rd) = std::fs::read_dir(config.global.node_dir().to_string()) else {
        return Vec::new();
    };
    rd.flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter_map(|e| std::fs::read_dir(e.path()).ok())
        .flat_map(|files| files.flatten())
        .filter(|f| f.file_name().to_string_lossy().starts_with(&prefix))
        .map(|f| f.path())
        .collect()
}

/// Removes the last files a run leaves in shared memory (the resources of its dead nodes and
/// iceoryx2's per-domain node counter). Refuses while any process of the run is alive; the
/// coordinator calls it when the run is over.
pub fn remove_run_domain(run_id: &str) -> Result<(), TransportError> {
    let config = run_config(run_id)?;
    if clean_domain(&config, run_id)? {
        return Ok(());
    }
    let (alive, _) = nodes_of(&config)?;
    Err(TransportError::Shm {
        what: "remove run domain",
        detail: format!("{alive} nodes of run {run_id:?} are still in use"),
    })
}

/// How long [`RunDomain::release`] keeps looking at a domain that is not yet clean.
pub const RELEASE_PATIENCE: std::time::Duration = std::time::Duration::from_secs(2);

/// A node a coordinator holds in its run's domain for as long as the run lasts: it marks the
/// run as alive to every other psqd process ([`remove_dead_runs`] leaves a domain with a live
/// node alone), and iceoryx2 sees it dead as soon as the coordinator dies, however it dies.
pub struct RunDomain {
    node: Option<Node<Svc>>,
    run_id: String,
}

impl std::fmt::Debug for RunDomain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunDomain")
            .field("run_id", &self.run_id)
            .finish_non_exhaustive()
    }
}

impl RunDomain {
    /// Joins (or creates) the run's domain with a node of this process.
    pub fn hold(run_id: &str) -> Result<Self, TransportError> {
        validate_run_id(run_id)?;
        let config = run_config(run_id)?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| TransportError::shm("create node", e))?;
        Ok(Self {
            node: Some(node),
            run_id: run_id.to_owned(),
        })
    }

    /// Lets go of the domain and removes what is left of it (call it once every process of
    /// the run has exited). Another psqd process on the host may be cleaning the same dead
    /// nodes at that moment (`remove_dead_runs` at its start), and a node it is half-way
    /// through removing reads as in use; so a domain that is not yet clean is looked at again
    /// for up to [`RELEASE_PATIENCE`] before this gives up and says why.
    pub fn release(mut self) -> Result<(), TransportError> {
        drop(self.node.take());
        let deadline = std::time::Instant::now() + RELEASE_PATIENCE;
        loop {
            match remove_run_domain(&self.run_id) {
                Ok(()) => return Ok(()),
                Err(e) if std::time::Instant::now() >= deadline => return Err(e),
                Err(_) => std::thread::sleep(std::time::Duration::from_millis(25)),
            }
        }
    }
}

/// What [`remove_dead_runs`] found and did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeadRunCleanup {
    /// Runs whose every process was dead, now removed.
    pub removed: Vec<String>,
    /// Runs with a live process, left alone.
    pub alive: Vec<String>,
    /// Runs that could not be cleaned, with why.
    pub failed: Vec<(String, String)>,
}

/// The ids of psqd runs with iceoryx2 files on this host: from the node monitor files
/// (`psqd_<run>_<node id>.node_monitor…`) and the node counters
/// (`psqd_<run>_<hash>_node.….global_mgmt`).
fn runs_on_host() -> Vec<String> {
    let config = Config::default();
    let mut ids = std::collections::BTreeSet::new();
    let monitor = config.global.node.monitor_suffix.to_string();
    let node_dir = config.global.node_dir().to_string();
    for (dir, counter) in [(node_dir.as_str(), false), (SHM_DIR, true)] {
        let Ok(rd) = std::fs::read_dir(dir) else {
            continue;
        };
        for e in rd.flatten() {
            let name = e.file_name();
            let Some(rest) = name.to_str().and_then(|n| n.strip_prefix("psqd_")) else {
                continue;
            };
            let id = if counter {
                rest.split_once("_node.")
                    .and_then(|(head, _)| head.rsplit_once('_'))
                    .filter(|(_, hash)| hash.bytes().all(|b| b.is_ascii_hexdigit()))
                    .map(|(id, _)| id)
            } else {
                rest.split_once(monitor.as_str())
                    .and_then(|(head, _)| head.rsplit_once('_'))
                    .filter(|(_, node)| {
                        !node.is_empty() && node.bytes().all(|b| b.is_ascii_digit())
                    })
                    .map(|(id, _)| id)
            };
            if let Some(id) = id.filter(|id| validate_run_id(id).is_ok()) {
                ids.insert(id.to_owned());
            }
        }
    }
    ids.into_iter().collect()
}

/// Removes the iceoryx2 resources of every psqd run on this host whose processes are all dead
/// (a coordinator killed with SIGKILL takes its children along but cannot clean up), using
/// iceoryx2's own dead-node cleanup and then its node counter. A run with any live process —
/// a running coordinator holds a node in its domain — is not touched.
pub fn remove_dead_runs() -> DeadRunCleanup {
    let mut out = DeadRunCleanup::default();
    for id in runs_on_host() {
        let cleaned = run_config(&id).and_then(|config| clean_domain(&config, &id));
        match cleaned {
            Ok(true) => out.removed.push(id),
            Ok(false) => out.alive.push(id),
            Err(e) => out.failed.push((id, e.to_string())),
        }
    }
    out
}
