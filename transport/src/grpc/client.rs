//! The actor's end of the gRPC transport: [`GrpcSink`], a credit-paced stream of packed batches
//! that reconnects and sends again what a lost stream had not confirmed, and
//! [`GrpcWeightsSubscriber`], whose background task keeps the newest snapshot.

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use psqd_core::wire::{self, Transition, WireDims};
use psqd_proto::v1;
use psqd_proto::v1::learner_client::LearnerClient;
use tokio::runtime::Runtime;
use tokio::sync::mpsc;
use tonic::transport::Channel;
use tonic::{Response, Streaming};

use super::credit::{SharedCredit, follow_credit, spend_credit, wait_credit};
use super::options::{max_batch_message, max_weights_message};
use super::runtime;
use super::token::with_token;
use crate::{
    SinkStats, TransitionSink, TransportConfig, TransportError, WeightsSnapshot, WeightsSubscriber,
    check_weights, validate_batch,
};

/// Connects to the learner, retrying until `connect_timeout` (the learner may start later).
async fn connect(cfg: &TransportConfig) -> Result<LearnerClient<Channel>, TransportError> {
    let endpoint = crate::tls::endpoint(&cfg.grpc.learner_addr, cfg.grpc.client_tls.as_ref())
        .map_err(|e| TransportError::Config {
            key: "grpc.learner_addr",
            detail: format!("{:?}: {e}", cfg.grpc.learner_addr),
        })?
        .tcp_nodelay(true)
        .connect_timeout(Duration::from_secs(2))
        // A link cut mid-stream fails the stream within the keepalive timeout instead of
        // leaving a send waiting forever.
        .http2_keep_alive_interval(crate::serve::KEEPALIVE_INTERVAL)
        .keep_alive_timeout(crate::serve::KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true)
        .initial_stream_window_size(cfg.grpc.window_bytes)
        .initial_connection_window_size(cfg.grpc.window_bytes.saturating_mul(4));
    let started = Instant::now();
    let mut backoff = Duration::from_millis(5);
    let channel = loop {
        match endpoint.connect().await {
            Ok(channel) => break channel,
            Err(err) if let Some(why) = crate::tls::refused_certificate(&err) => {
                return Err(TransportError::Certificate {
                    addr: cfg.grpc.learner_addr.clone(),
                    why,
                });
            }
            Err(err) if started.elapsed() < cfg.grpc.connect_timeout => {
                tracing::debug!(%err, "learner not reachable yet");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_millis(200));
            }
            Err(_) => {
                return Err(TransportError::NotReady {
                    what: "learner gRPC server",
                    waited_ms: started.elapsed().as_millis(),
                });
            }
        }
    };
    Ok(LearnerClient::new(channel)
        .max_encoding_message_size(max_batch_message(cfg))
        .max_decoding_message_size(max_weights_message(cfg)))
}

/// One stream to the learner: its queue, its credit, and what was sent on it.
#[derive(Debug)]
struct SinkStream {
    queue: mpsc::Sender<v1::TransitionBatch>,
    credit: SharedCredit,
    /// Batches and transitions sent on this stream (its `batch_seq` counts from 0).
    batches: u64,
    transitions: u64,
}

/// Actor side: a credit-paced stream of packed batches to the learner. When the connection is
/// lost (the learner restarted, a link went down), it connects again with backoff for up to
/// `reconnect_timeout` and sends again what the lost stream had not confirmed, oldest first,
/// before anything new: nothing is lost across a reconnect. Every batch carries the sink's id
/// and its index over the sink's life (`sink_id`, `sink_seq`), so a learner that took a batch
/// whose confirmation the lost stream never delivered confirms the copy without taking it twice.
#[derive(Debug)]
pub struct GrpcSink {
    /// Drives the stream and the credit task; dropped (and they with it) with the sink.
    runtime: Runtime,
    cfg: TransportConfig,
    stream: Option<SinkStream>,
    /// Batches sent on the current stream that the learner has not yet confirmed taking,
    /// oldest first, with their transition counts.
    unconfirmed: std::collections::VecDeque<(v1::TransitionBatch, u64)>,
    /// Of the current stream's batches, how many were confirmed (dropped from `unconfirmed`).
    confirmed: u64,
    closed: bool,
    run_id: String,
    dims: WireDims,
    actor_id: u32,
    /// This sink's id in every batch (random, nonzero).
    sink_id: u64,
    max_batch: usize,
    stats: SinkStats,
}

/// Connects and opens one stream; returns once the learner has granted its first credit (the
/// ready-handshake), within `connect_timeout`.
fn open_stream(runtime: &Runtime, cfg: &TransportConfig) -> Result<SinkStream, TransportError> {
    let started = Instant::now();
    let mut client = runtime.block_on(connect(cfg))?;
    // The window the learner grants may be larger than ours: then `send` waits here too.
    let (queue, rx) = mpsc::channel(cfg.grpc.queue_batches.max(1));
    let mut request = with_token(
        tokio_stream::wrappers::ReceiverStream::new(rx),
        &cfg.grpc.token,
    )?;
    if let Some(credential) = &cfg.grpc.actor_credential {
        super::identity::show(request.metadata_mut(), credential)?;
    }
    let left = cfg.grpc.connect_timeout.saturating_sub(started.elapsed());
    let stream = runtime.block_on(async {
        match tokio::time::timeout(left, client.stream_transitions(request)).await {
            Ok(Ok(response)) => Ok(response.into_inner()),
            Ok(Err(status)) => Err(TransportError::from_status(&status)),
            Err(_) => Err(TransportError::NotReady {
                what: "learner transition stream",
                waited_ms: started.elapsed().as_millis(),
            }),
        }
    })?;
    let credit: SharedCredit = Arc::default();
    runtime.spawn(follow_credit(stream, Arc::clone(&credit)));
    let left = cfg.grpc.connect_timeout.saturating_sub(started.elapsed());
    drop(wait_credit(&credit, Some(left), |s| s.available > 0)?);
    Ok(SinkStream {
        queue,
        credit,
        batches: 0,
        transitions: 0,
    })
}

impl SinkStream {
    /// Waits for a credit, then queues `message` as this stream's next batch.
    fn send(&mut self, mut message: v1::TransitionBatch) -> Result<(), TransportError> {
        message.batch_seq = self.batches;
        let count = u64::from(message.count);
        spend_credit(&self.credit)?;
        if self.queue.blocking_send(message).is_err() {
            // The stream ended early: report why (e.g. the learner rejected a batch).
            return Err(
                wait_credit(&self.credit, Some(Duration::from_secs(1)), |s| s.ended)
                    .err()
                    .unwrap_or_else(|| {
                        TransportError::Disconnected("the learner ended the stream".into())
                    }),
            );
        }
        self.batches += 1;
        self.transitions += count;
        Ok(())
    }

    /// Batches the learner has confirmed taking.
    fn taken(&self) -> u64 {
        let (lock, _) = &*self.credit;
        lock.lock().unwrap_or_else(|p| p.into_inner()).taken_batches
    }
}

/// Refuses clear text to a learner beyond loopback ([`crate::clear_text`]): checked once, when
/// a sink or subscriber opens, not on every reconnect (a resolver's hiccup is not a reason to
/// stop reconnecting).
fn refuse_clear_text(cfg: &TransportConfig) -> Result<(), TransportError> {
    crate::clear_text::refuse_clear_text(
        "the learner",
        &cfg.grpc.learner_addr,
        cfg.grpc.client_tls.is_some(),
        cfg.grpc.insecure,
    )
    .map_err(|detail| TransportError::Config {
        key: "grpc.learner_addr",
        detail,
    })
}

/// A fresh sink id from the OS's secure random source, never 0 (which means none).
fn sink_id() -> Result<u64, TransportError> {
    let mut bytes = [0u8; 8];
    getrandom::fill(&mut bytes)
        .map_err(|e| TransportError::Disconnected(format!("no random sink id: {e}")))?;
    Ok(u64::from_le_bytes(bytes).max(1))
}

impl GrpcSink {
    /// Connects and opens the stream; returns once the learner has granted its first credit
    /// (the ready-handshake), within `connect_timeout`.
    pub fn open(cfg: &TransportConfig, actor_id: u32) -> Result<Self, TransportError> {
        refuse_clear_text(cfg)?;
        let runtime = runtime(1, "psqd-actor-grpc")?;
        let stream = open_stream(&runtime, cfg)?;
        Ok(Self {
            runtime,
            cfg: cfg.clone(),
            stream: Some(stream),
            unconfirmed: std::collections::VecDeque::new(),
            confirmed: 0,
            closed: false,
            run_id: cfg.run_id.clone(),
            dims: cfg.dims,
            actor_id,
            sink_id: sink_id()?,
            max_batch: cfg.limits.max_batch,
            stats: SinkStats::default(),
        })
    }

    /// Forgets the batches the learner has confirmed since the last look.
    fn trim_confirmed(&mut self) {
        if let Some(stream) = &self.stream {
            let taken = stream.taken();
            while self.confirmed < taken && self.unconfirmed.pop_front().is_some() {
                self.confirmed += 1;
            }
        }
    }

    /// After `lost` broke the stream: connects again (with backoff, for up to
    /// `reconnect_timeout`) and sends the unconfirmed batches again on the new stream.
    fn reconnect(&mut self, lost: TransportError) -> Result<(), TransportError> {
        self.trim_confirmed();
        self.stream = None;
        let started = Instant::now();
        let mut backoff = Duration::from_millis(50);
        let mut last = lost;
        tracing::warn!(actor_id = self.actor_id, error = %last, unconfirmed = self.unconfirmed.len(),
            "lost the learner; reconnecting");
        loop {
            if started.elapsed() >= self.cfg.grpc.reconnect_timeout {
                return Err(TransportError::Disconnected(format!(
                    "no learner for {:?} after losing it; last error: {last}",
                    started.elapsed()
                )));
            }
            let attempt = open_stream(&self.runtime, &self.cfg).and_then(|mut stream| {
                for (message, _) in &self.unconfirmed {
                    stream.send(message.clone())?;
                }
                Ok(stream)
            });
            match attempt {
                Ok(stream) => {
                    self.stats.reconnects += 1;
                    self.stats.resent_batches += self.unconfirmed.len() as u64;
                    tracing::info!(
                        actor_id = self.actor_id,
                        resent = self.unconfirmed.len(),
                        after_ms = started.elapsed().as_millis() as u64,
                        "reconnected to the learner"
                    );
                    self.stream = Some(stream);
                    self.confirmed = 0;
                    return Ok(());
                }
                // A refused credential is retried too: after a coordinator's restart the new
                // learner knows only the new session's, which the heartbeat is fetching.
                Err(e) if e.is_connection_loss() || e.is_refused_credential() => {
                    last = e;
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
                Err(e) => return Err(e),
            }
        }
    }
}

impl TransitionSink for GrpcSink {
    /// Waits for a credit (the learner has taken enough of what this actor sent), then queues
    /// the batch for the stream; reconnects first if the learner was lost.
    fn send(&mut self, batch: &[Transition]) -> Result<(), TransportError> {
        validate_batch(self.dims, self.actor_id, self.max_batch, batch)?;
        if self.closed {
            return Err(TransportError::Disconnected("stream already closed".into()));
        }
        let mut records = Vec::with_capacity(batch.len() * self.dims.packed_record_bytes());
        wire::encode_packed(self.dims, batch, &mut records);
        let message = v1::TransitionBatch {
            run_id: self.run_id.clone(),
            actor_id: self.actor_id,
            batch_seq: 0,
            layout: Some(v1::TransitionLayout {
                layout_version: wire::PACKED_LAYOUT_VERSION,
                obs_dim: self.dims.obs_dim() as u32,
                action_dim: self.dims.action_dim() as u32,
                n_subtasks: self.dims.n_subtasks() as u32,
                record_bytes: self.dims.packed_record_bytes() as u32,
            }),
            count: batch.len() as u32,
            records: records.into(),
            sink_id: self.sink_id,
            // The batches this sink sent before this one, over all its streams.
            sink_seq: self.stats.batches,
        };
        loop {
            self.trim_confirmed();
            let sent = match self.stream.as_mut() {
                Some(stream) => stream.send(message.clone()),
                None => Err(TransportError::Disconnected("no stream".into())),
            };
            match sent {
                Ok(()) => break,
                Err(e) if e.is_connection_loss() => self.reconnect(e)?,
                Err(e) => return Err(e),
            }
        }
        self.unconfirmed.push_back((message, batch.len() as u64));
        self.stats.batches += 1;
        self.stats.transitions += batch.len() as u64;
        Ok(())
    }

    /// Closes its side of the stream and waits until the learner has taken everything sent
    /// (the learner then ends the stream); a stream lost meanwhile is reconnected and what it
    /// had not confirmed is sent again first.
    fn close(mut self: Box<Self>) -> Result<SinkStats, TransportError> {
        self.closed = true;
        loop {
            let Some(stream) = self.stream.take() else {
                return Err(TransportError::Disconnected("no stream".into()));
            };
            let SinkStream {
                queue,
                credit,
                batches,
                transitions,
            } = stream;
            drop(queue);
            let outcome = wait_credit(&credit, None, |s| s.ended)
                .map(|state| (state.taken_batches, state.taken_transitions));
            match outcome {
                Ok((taken_batches, taken_transitions)) => {
                    if taken_transitions != transitions || taken_batches != batches {
                        return Err(TransportError::Disconnected(format!(
                            "the learner took in {taken_transitions} of {transitions} \
                             transitions sent on its stream"
                        )));
                    }
                    return Ok(self.stats);
                }
                Err(e) if e.is_connection_loss() => {
                    // Put the stream back for the count of what it confirmed, then reconnect.
                    let (queue, _) = mpsc::channel(1);
                    self.stream = Some(SinkStream {
                        queue,
                        credit,
                        batches,
                        transitions,
                    });
                    self.reconnect(e)?;
                }
                Err(e) => return Err(e),
            }
        }
    }
}

/// The newest snapshot the watch task has, or why it stopped.
#[derive(Debug, Default)]
struct Slot {
    latest: Option<WeightsSnapshot>,
    error: Option<String>,
}

type SharedSlot = Arc<(Mutex<Slot>, Condvar)>;

/// Actor side: a background task keeps the newest snapshot; reconnects if the learner restarts.
#[derive(Debug)]
pub struct GrpcWeightsSubscriber {
    /// Drives the watch task; dropped (and the task with it) with the subscriber.
    _runtime: Runtime,
    slot: SharedSlot,
    last_version: Option<u64>,
    task: tokio::task::JoinHandle<()>,
}

impl GrpcWeightsSubscriber {
    /// Connects and starts watching; returns once the learner answered (ready-handshake).
    pub fn open(cfg: &TransportConfig, actor_id: u32) -> Result<Self, TransportError> {
        refuse_clear_text(cfg)?;
        let runtime = runtime(1, "psqd-weights-grpc")?;
        let stream = runtime.block_on(watch(cfg, actor_id, 0))?;
        let slot: SharedSlot = Arc::default();
        let task = runtime.spawn(follow(cfg.clone(), actor_id, stream, Arc::clone(&slot)));
        Ok(Self {
            _runtime: runtime,
            slot,
            last_version: None,
            task,
        })
    }

    fn take_newer(&mut self, slot: &Slot) -> Result<Option<WeightsSnapshot>, TransportError> {
        if let Some(error) = &slot.error {
            return Err(TransportError::Disconnected(error.clone()));
        }
        match &slot.latest {
            Some(s) if self.last_version.is_none_or(|last| s.version > last) => {
                self.last_version = Some(s.version);
                Ok(Some(s.clone()))
            }
            _ => Ok(None),
        }
    }
}

impl Drop for GrpcWeightsSubscriber {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Opens a weights stream that starts at `min_version`.
async fn watch(
    cfg: &TransportConfig,
    actor_id: u32,
    min_version: u64,
) -> Result<Streaming<v1::WeightsSnapshot>, TransportError> {
    let mut client = connect(cfg).await?;
    let request = with_token(
        v1::WatchWeightsRequest {
            run_id: cfg.run_id.clone(),
            actor_id,
            min_version,
        },
        &cfg.grpc.token,
    )?;
    client
        .watch_weights(request)
        .await
        .map(Response::into_inner)
        .map_err(|s| TransportError::from_status(&s))
}

/// Copies each arriving snapshot into the slot; on a broken stream reconnects and asks for
/// anything newer than what it has.
async fn follow(
    cfg: TransportConfig,
    actor_id: u32,
    mut stream: Streaming<v1::WeightsSnapshot>,
    slot: SharedSlot,
) {
    let (lock, ready) = &*slot;
    let mut last: Option<u64> = None;
    loop {
        match stream.message().await {
            Ok(Some(snapshot)) => {
                let checked = if snapshot.run_id != cfg.run_id {
                    Err(TransportError::UnknownRun {
                        expected: cfg.run_id.clone(),
                        found: snapshot.run_id.clone(),
                    })
                } else {
                    check_weights(
                        last,
                        cfg.limits.max_weights_bytes,
                        snapshot.version,
                        snapshot.payload.len(),
                    )
                };
                if let Err(err) = checked {
                    tracing::warn!(%err, "ignored a weights snapshot");
                    continue;
                }
                last = Some(snapshot.version);
                let mut guard = lock.lock().unwrap_or_else(|p| p.into_inner());
                guard.latest = Some(WeightsSnapshot {
                    version: snapshot.version,
                    level: snapshot.level,
                    payload: snapshot.payload.to_vec(),
                });
                ready.notify_all();
            }
            Ok(None) | Err(_) => {
                // The learner went away (restart, shutdown, a link down): try again, with
                // backoff, until it is back or `reconnect_timeout` has passed.
                let min_version = last.map_or(0, |v| v + 1);
                let lost = Instant::now();
                let mut backoff = Duration::from_millis(50);
                stream = loop {
                    match watch(&cfg, actor_id, min_version).await {
                        Ok(next) => break next,
                        Err(err)
                            if err.is_connection_loss()
                                && lost.elapsed() < cfg.grpc.reconnect_timeout =>
                        {
                            tokio::time::sleep(backoff).await;
                            backoff = (backoff * 2).min(Duration::from_secs(2));
                        }
                        Err(err) => {
                            let mut guard = lock.lock().unwrap_or_else(|p| p.into_inner());
                            guard.error = Some(err.to_string());
                            ready.notify_all();
                            return;
                        }
                    }
                };
            }
        }
    }
}

impl WeightsSubscriber for GrpcWeightsSubscriber {
    fn try_latest(&mut self) -> Result<Option<WeightsSnapshot>, TransportError> {
        let slot = Arc::clone(&self.slot);
        let guard = slot.0.lock().unwrap_or_else(|p| p.into_inner());
        self.take_newer(&guard)
    }

    fn wait_newer(&mut self, timeout: Duration) -> Result<Option<WeightsSnapshot>, TransportError> {
        let slot = Arc::clone(&self.slot);
        let (lock, ready) = &*slot;
        let deadline = Instant::now() + timeout;
        let mut guard = lock.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(snapshot) = self.take_newer(&guard)? {
                return Ok(Some(snapshot));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            guard = ready
                .wait_timeout(guard, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }
}
