//! The weights over shared memory, a latest-value channel: [`ShmWeightsPublisher`] (learner)
//! keeps a history of one and hands it to each subscriber that joins; [`ShmWeightsSubscriber`]
//! (actor) takes the latest snapshot at once, then each newer one.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::service::{
    ServiceNames, Svc, WAKE_EVENT_IDS, WeightsHeader, event_service, open_node, wait_readable,
    weights_service,
};
use crate::{
    TransportConfig, TransportError, WeightsPublisher, WeightsSnapshot, WeightsSubscriber,
    check_weights,
};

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
    /// Creates the run's weights publisher and starts the thread that serves joining
    /// subscribers.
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
    /// Subscribes to the run's weights and asks the publisher for its latest snapshot.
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

    /// Like [`ShmSource`](super::ShmSource)'s `recv`: look first, consume stale wake-ups only
    /// when there is nothing, then poll the listener's socket.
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
