//! The actor's end of the transitions over shared memory: [`ShmSink`], which sends batches into
//! the learner's queue after a hello handshake and waits for the learner's acknowledgement of
//! its close marker.

use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use psqd_core::wire::{Transition, ValueLimits, WireDims};

use super::service::{
    BatchHeader, MAX_SHM_ACTOR_ID, ServiceNames, Svc, WAKE_EVENT_IDS, event_service, open_node,
    transitions_service,
};
use crate::{SinkStats, TransitionSink, TransportConfig, TransportError, validate_copy};

/// A loaned, not yet written transition batch.
type BatchSlot = SampleMutUninit<Svc, [MaybeUninit<Transition>], BatchHeader>;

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

/// While the learner's queue is full, a send waits here between its retries: a few quick
/// ones, then sleeps that double from 20 µs to 1.28 ms. Left to itself, iceoryx2's wait yields
/// 10,000 times before it sleeps at all, and on a machine of few cores those yields take the
/// CPU from the learner the actor waits for.
fn wait_for_room(info: &BackpressureInfo) -> BackpressureAction {
    const QUICK_RETRIES: u64 = 8;
    if info.retries >= QUICK_RETRIES {
        let doublings = (info.retries - QUICK_RETRIES).min(6);
        std::thread::sleep(Duration::from_micros(20 << doublings));
    }
    BackpressureAction::Retry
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
            .set_backpressure_handler(wait_for_room)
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
