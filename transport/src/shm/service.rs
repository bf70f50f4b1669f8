//! The run's iceoryx2 services: their names and prefix, the sample headers, the capacities
//! every process of a run shares, how a port opens each service, and how it waits on a
//! service's wake-up events.

use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use psqd_core::wire::{Transition, WireDims};

use crate::{TransportConfig, TransportError};

/// Thread-safe iceoryx2 ports, so sinks and sources can move to the thread that uses them.
pub(super) type Svc = ipc_threadsafe::Service;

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
    /// The names of run `run_id`'s services.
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
pub(super) const SPARE_PORTS: usize = 4;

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

/// The run's transition batches: pub-sub, no overflow, one learner.
pub(super) fn transitions_service(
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
pub(super) const WAKE_EVENT_IDS: usize = 1;

/// An event service of the run (wake-ups, acknowledgements) with ids up to `max_event_id`.
pub(super) fn event_service(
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

/// The run's weights: pub-sub, a latest-value channel with a history of one.
pub(super) fn weights_service(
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

/// Blocks until `fd` is readable or `timeout` passed (whichever first); retries on signals.
/// Spurious returns are fine: every caller looks again and loops.
pub(super) fn wait_readable(fd: i32, timeout: Duration) -> Result<(), TransportError> {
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
