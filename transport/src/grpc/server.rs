//! The learner's end of the gRPC transport: the `psqd.v1.Learner` server ([`open_learner`]),
//! which checks and decodes every actor's batches into the learner's queue, the
//! [`GrpcSource`] that takes them from it, and the [`GrpcWeightsPublisher`] whose latest
//! snapshot every watching actor is streamed.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::bytes::Bytes;
use psqd_core::wire::{self, Transition, WireDims};
use psqd_proto::v1;
use psqd_proto::v1::learner_server::{Learner, LearnerServer};
use tokio::runtime::Runtime;
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::budget::IngestBudget;
use super::credit::{StreamCredit, grant_credit};
use super::options::{max_batch_message, max_weights_message};
use super::runtime;
use super::token::check_token;
use crate::error::decode_status_to_invalid;
use crate::{
    SourceStats, TransitionSource, TransportConfig, TransportError, WeightsPublisher, check_weights,
};
use psqd_core::credential::{Credentials, Issued};

/// How long a connection to the learner may go without a call that passes the token check
/// before it is closed: a client cannot hold a connection slot without the run's token.
pub const AUTH_DEADLINE: Duration = Duration::from_secs(10);

/// The learner's latest weights, as the server streams them.
type Latest = Option<Arc<v1::WeightsSnapshot>>;

/// A decoded batch on its way to the learner, with the credit it returns once taken; or, with
/// no records, the copy of `copy_of` transitions of a batch already queued, confirmed when
/// `recv` reaches it (after the original, so the actor forgets nothing not yet taken).
#[derive(Debug)]
struct Queued {
    records: Vec<Transition>,
    credit: Arc<StreamCredit>,
    /// Its slot of the ingest budget, given back when the batch is dropped (taken, or left
    /// with a failed stream).
    _budget: tokio::sync::OwnedSemaphorePermit,
    copy_of: usize,
}

/// What the server's stream handlers share: the run's checks and the learner's queue.
struct Ingest {
    run_id: String,
    dims: WireDims,
    values: wire::ValueLimits,
    max_batch: usize,
    /// Credit window of every stream, in batches.
    window: usize,
    /// The ingest budget's batch slots, shared by every stream ([`IngestBudget`]).
    budget: Arc<tokio::sync::Semaphore>,
    batches: mpsc::Sender<Queued>,
    rejected: Arc<Mutex<SourceStats>>,
    /// One log line per kind of rejection per interval: a peer that sends nothing but bad
    /// batches or wrong tokens must not fill the disk.
    log: crate::log_limit::SharedLogLimit<std::mem::Discriminant<TransportError>>,
    /// Per actor and sink (`sink_id`), the `sink_seq` of the next batch not yet taken in, over
    /// all of that sink's streams: a batch below it is one sent again after a reconnect.
    next_sink_seq: Mutex<HashMap<(u32, u64), u64>>,
    /// Which actor each stream is (set when the run keys actors' credentials).
    identities: Option<Arc<super::identity::Identities>>,
}

impl Ingest {
    /// Checks one batch completely and decodes it; nothing of a bad batch is kept.
    fn decode(
        &self,
        batch: &v1::TransitionBatch,
        next_seq: &mut HashMap<u32, u64>,
    ) -> Result<Vec<Transition>, TransportError> {
        if batch.run_id != self.run_id {
            return Err(TransportError::UnknownRun {
                expected: self.run_id.clone(),
                found: batch.run_id.clone(),
            });
        }
        let layout = batch
            .layout
            .as_ref()
            .ok_or(TransportError::MissingField("layout"))?;
        if layout.layout_version != wire::PACKED_LAYOUT_VERSION {
            return Err(wire::WireError::UnknownLayout(layout.layout_version).into());
        }
        let claimed = WireDims::new(
            layout.obs_dim as usize,
            layout.action_dim as usize,
            layout.n_subtasks as usize,
        )?;
        self.dims.expect_equal(&claimed)?;
        let count = batch.count as usize;
        if count == 0 {
            return Err(TransportError::EmptyBatch);
        }
        if count > self.max_batch {
            return Err(TransportError::BatchTooLarge {
                max: self.max_batch,
                found: count,
            });
        }
        let expected_seq = next_seq.get(&batch.actor_id).copied().unwrap_or(0);
        if batch.batch_seq != expected_seq {
            return Err(TransportError::OutOfOrder {
                actor: batch.actor_id,
                expected: expected_seq,
                found: batch.batch_seq,
            });
        }
        let mut records = Vec::with_capacity(count);
        wire::decode_packed(
            self.dims,
            layout.record_bytes as usize,
            count,
            &batch.records,
            &mut records,
        )?;
        // `decode_packed` checked every record against the run; what is left is the sender,
        // and the run's bounds on values (checked on the decoded, private records).
        if let Some(t) = records.iter().find(|t| t.actor_id != batch.actor_id) {
            return Err(TransportError::ActorMismatch {
                batch: batch.actor_id,
                record: t.actor_id,
            });
        }
        wire::validate_all(self.dims, self.values, &records)?;
        next_seq.insert(batch.actor_id, expected_seq + 1);
        Ok(records)
    }

    /// Whether `batch` is one its sink sent before, on a stream now lost, and that was taken in
    /// then; otherwise it is marked taken in. Batches without a sink id are never duplicates.
    fn already_taken(&self, batch: &v1::TransitionBatch) -> bool {
        if batch.sink_id == 0 {
            return false;
        }
        let mut next = self.next_sink_seq.lock().unwrap_or_else(|p| p.into_inner());
        let next = next.entry((batch.actor_id, batch.sink_id)).or_insert(0);
        if batch.sink_seq < *next {
            let mut stats = self.rejected.lock().unwrap_or_else(|p| p.into_inner());
            stats.duplicate_batches += 1;
            return true;
        }
        *next = batch.sink_seq + 1;
        false
    }

    fn reject(&self, err: TransportError) -> Status {
        if let Some(left_out) = self.log.admit(std::mem::discriminant(&err)) {
            tracing::warn!(
                %err,
                left_out,
                "rejected a transition batch (left_out: rejections like it since the last line)"
            );
        }
        let mut stats = self.rejected.lock().unwrap_or_else(|p| p.into_inner());
        stats.rejected_batches += 1;
        stats.last_rejection = Some(err.to_string());
        err.into()
    }

    /// Which actor a stream with this metadata is, claimed for as long as the stream lives
    /// (`None`: the run checks no credentials).
    fn identify(
        &self,
        metadata: &tonic::metadata::MetadataMap,
    ) -> Result<Option<super::identity::Claim>, Status> {
        match &self.identities {
            None => Ok(None),
            Some(ids) => ids.claim(metadata).map(Some).map_err(|e| self.reject(e)),
        }
    }

    /// Whether `batch` may come on the stream of `who`: its actor's, while that credential
    /// is its actor's latest.
    fn check_sender(
        &self,
        who: Option<Issued>,
        batch: &v1::TransitionBatch,
    ) -> Result<(), TransportError> {
        let (Some(who), Some(ids)) = (who, &self.identities) else {
            return Ok(());
        };
        if batch.actor_id != who.actor_id {
            return Err(TransportError::NotThisStream {
                stream: who.actor_id,
                batch: batch.actor_id,
            });
        }
        ids.current(who)
    }

    /// Reads one actor's stream into the learner's queue, never more than the stream's credit
    /// window ahead of the learner; returns what it read once the actor closed its side.
    async fn read(
        &self,
        mut stream: Streaming<v1::TransitionBatch>,
        credit: Arc<StreamCredit>,
        claim: Option<super::identity::Claim>,
    ) -> Result<v1::PushTransitionsResponse, Status> {
        let who = claim.as_ref().map(|c| c.who);
        let mut next_seq = HashMap::new();
        let mut summary = v1::PushTransitionsResponse::default();
        loop {
            credit.spend().await?;
            // A slot of the run's budget too: over all streams, no more batches are held than
            // the budget has room for (FIFO, so every stream gets its turn).
            let slot = Arc::clone(&self.budget)
                .acquire_owned()
                .await
                .map_err(|_| Status::internal("ingest budget closed"))?;
            let batch = match stream.message().await {
                Ok(Some(batch)) => batch,
                Ok(None) => break,
                // A message over the size limit or not decodable: bad input, say so. (A
                // killed actor's stream ends with another code: no rejection, just gone.)
                Err(status) if crate::error::is_decode_failure(&status) => {
                    let status = decode_status_to_invalid(status);
                    let mut stats = self.rejected.lock().unwrap_or_else(|p| p.into_inner());
                    stats.rejected_batches += 1;
                    stats.last_rejection = Some(status.message().to_string());
                    return Err(status);
                }
                Err(status) => return Err(status),
            };
            self.check_sender(who, &batch).map_err(|e| self.reject(e))?;
            let records = self
                .decode(&batch, &mut next_seq)
                .map_err(|e| self.reject(e))?;
            summary.batches += 1;
            summary.transitions += records.len() as u64;
            // Taken in from the lost stream before its confirmation got through: the copy is
            // confirmed, in its turn, and taken in once only.
            let queued = if self.already_taken(&batch) {
                Queued {
                    records: Vec::new(),
                    credit: Arc::clone(&credit),
                    _budget: slot,
                    copy_of: records.len(),
                }
            } else {
                Queued {
                    records,
                    credit: Arc::clone(&credit),
                    _budget: slot,
                    copy_of: 0,
                }
            };
            self.batches
                .send(queued)
                .await
                .map_err(|_| Status::unavailable("the learner stopped receiving"))?;
        }
        Ok(summary)
    }
}

/// The learner's `Learner` service: validates, then queues for the learner thread.
struct LearnerService {
    ingest: Arc<Ingest>,
    token: Option<psqd_core::secret::Secret>,
    /// Marks the connections that made an authenticated call (the others are closed at
    /// [`AUTH_DEADLINE`]).
    authenticated: crate::admission::Authenticated,
    weights: watch::Receiver<Latest>,
}

impl LearnerService {
    fn reject(&self, err: TransportError) -> Status {
        self.ingest.reject(err)
    }
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<v1::WeightsSnapshot, Status>> + Send>>;
type CreditStream = tokio_stream::wrappers::ReceiverStream<Result<v1::TransitionCredit, Status>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn push_transitions(
        &self,
        request: Request<Streaming<v1::TransitionBatch>>,
    ) -> Result<Response<v1::PushTransitionsResponse>, Status> {
        check_token(&self.token, request.metadata()).map_err(|e| self.reject(e))?;
        let who = self.ingest.identify(request.metadata())?;
        self.authenticated.mark(request.remote_addr());
        let credit = Arc::new(StreamCredit::new(self.ingest.window));
        let summary = self.ingest.read(request.into_inner(), credit, who).await?;
        Ok(Response::new(summary))
    }

    type StreamTransitionsStream = CreditStream;

    async fn stream_transitions(
        &self,
        request: Request<Streaming<v1::TransitionBatch>>,
    ) -> Result<Response<Self::StreamTransitionsStream>, Status> {
        check_token(&self.token, request.metadata()).map_err(|e| self.reject(e))?;
        let who = self.ingest.identify(request.metadata())?;
        self.authenticated.mark(request.remote_addr());
        let window = self.ingest.window;
        let credit = Arc::new(StreamCredit::new(window));
        let reader = {
            let ingest = Arc::clone(&self.ingest);
            let credit = Arc::clone(&credit);
            let stream = request.into_inner();
            tokio::spawn(async move { ingest.read(stream, credit, who).await })
        };
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(grant_credit(reader, credit, window, tx));
        Ok(Response::new(tokio_stream::wrappers::ReceiverStream::new(
            rx,
        )))
    }

    type WatchWeightsStream = WeightsStream;

    async fn watch_weights(
        &self,
        request: Request<v1::WatchWeightsRequest>,
    ) -> Result<Response<Self::WatchWeightsStream>, Status> {
        check_token(&self.token, request.metadata())?;
        self.authenticated.mark(request.remote_addr());
        let request = request.into_inner();
        if request.run_id != self.ingest.run_id {
            return Err(TransportError::UnknownRun {
                expected: self.ingest.run_id.clone(),
                found: request.run_id,
            }
            .into());
        }
        let min_version = request.min_version;
        // The current value first, then every change (intermediate ones may be skipped).
        let stream = tokio_stream::wrappers::WatchStream::new(self.weights.clone()).filter_map(
            move |latest: Latest| {
                latest
                    .filter(|s| s.version >= min_version)
                    .map(|s| Ok((*s).clone()))
            },
        );
        Ok(Response::new(Box::pin(stream)))
    }
}

/// Keeps the learner's server (and its runtime) alive while either of its ports lives.
struct ServerGuard {
    runtime: Runtime,
    shutdown: Mutex<Option<oneshot::Sender<()>>>,
}

impl Drop for ServerGuard {
    fn drop(&mut self) {
        if let Some(tx) = self
            .shutdown
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
        {
            let _ = tx.send(());
        }
    }
}

impl std::fmt::Debug for ServerGuard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerGuard").finish_non_exhaustive()
    }
}

/// Starts the `Learner` server (with health and reflection) and returns its two ports.
pub fn open_learner(
    cfg: &TransportConfig,
) -> Result<(GrpcSource, GrpcWeightsPublisher, SocketAddr), TransportError> {
    let runtime = runtime(2, "psqd-learner-grpc")?;
    let window = cfg.grpc.queue_batches.max(1);
    let budget = IngestBudget::of(cfg);
    budget.check(cfg)?;
    tracing::debug!(?budget, bound = budget.bound(cfg), "ingest budget");
    // Every batch the budget admits fits: the server never waits on this queue.
    let (batches_tx, batches_rx) = mpsc::channel(budget.batches);
    let (weights_tx, weights_rx) = watch::channel(None);
    let rejected = Arc::new(Mutex::new(SourceStats::default()));
    // The same connections the budget sized its windows for.
    let admission =
        crate::admission::Admission::for_actors(cfg.limits.max_actors).with_deadline(AUTH_DEADLINE);
    let service = LearnerService {
        ingest: Arc::new(Ingest {
            run_id: cfg.run_id.clone(),
            dims: cfg.dims,
            values: cfg.limits.values,
            max_batch: cfg.limits.max_batch,
            window,
            budget: Arc::new(tokio::sync::Semaphore::new(budget.batches)),
            batches: batches_tx,
            rejected: Arc::clone(&rejected),
            log: Default::default(),
            next_sink_seq: Mutex::default(),
            identities: cfg.grpc.credential_key.as_ref().map(|key| {
                Arc::new(super::identity::Identities::new(Credentials::new(
                    key,
                    &cfg.run_id,
                )))
            }),
        }),
        token: cfg.grpc.token.clone(),
        authenticated: admission.authenticated.clone(),
        weights: weights_rx,
    };
    let server = LearnerServer::new(service)
        .max_decoding_message_size(max_batch_message(cfg))
        .max_encoding_message_size(max_weights_message(cfg));
    let (shutdown_tx, shutdown_rx) = oneshot::channel::<()>();
    let listen = cfg.grpc.listen;
    let builder = crate::serve::limited_server(cfg.grpc.server_tls.as_ref())?;
    let addr = runtime.block_on(async move {
        let incoming = tonic::transport::server::TcpIncoming::bind(listen)
            .map_err(|e| TransportError::grpc("bind learner address", e))?
            .with_nodelay(Some(true));
        let addr = incoming
            .local_addr()
            .map_err(|e| TransportError::grpc("learner address", e))?;
        let router = builder
            .max_concurrent_streams(super::budget::STREAMS_PER_CONNECTION)
            .initial_stream_window_size(budget.stream_window)
            .initial_connection_window_size(budget.connection_window)
            .add_service(server);
        let (router, _health) =
            crate::serve::add_health_and_reflection(router, &[psqd_proto::LEARNER_SERVICE]).await?;
        tokio::spawn(async move {
            let shutdown = async {
                let _ = shutdown_rx.await;
            };
            let incoming = crate::admission::admit(incoming, admission);
            if let Err(err) = router
                .serve_with_incoming_shutdown(incoming, shutdown)
                .await
            {
                tracing::error!(%err, "learner gRPC server failed");
            }
        });
        Ok::<_, TransportError>(addr)
    })?;
    let guard = Arc::new(ServerGuard {
        runtime,
        shutdown: Mutex::new(Some(shutdown_tx)),
    });
    let source = GrpcSource {
        guard: Arc::clone(&guard),
        batches: batches_rx,
        partial: None,
        stats: SourceStats::default(),
        rejected,
    };
    let publisher = GrpcWeightsPublisher {
        _guard: guard,
        latest: weights_tx,
        last_version: None,
        max_bytes: cfg.limits.max_weights_bytes,
        run_id: cfg.run_id.clone(),
    };
    Ok((source, publisher, addr))
}

/// Learner side: batches the server accepted, in arrival order.
#[derive(Debug)]
pub struct GrpcSource {
    guard: Arc<ServerGuard>,
    batches: mpsc::Receiver<Queued>,
    /// A batch a `recv` took only part of, and how much: its credit returns once it is all taken.
    partial: Option<(Queued, usize)>,
    stats: SourceStats,
    rejected: Arc<Mutex<SourceStats>>,
}

impl GrpcSource {
    /// Moves up to `max` queued transitions into `out` without waiting; returns how many.
    fn take_queued(&mut self, out: &mut Vec<Transition>, max: usize) -> usize {
        let mut taken = 0;
        while taken < max {
            let (queued, offset) = match self.partial.take() {
                Some(partial) => partial,
                None => match self.batches.try_recv() {
                    Ok(queued) => (queued, 0),
                    Err(_) => break,
                },
            };
            taken += self.take_from(queued, offset, out, max - taken);
        }
        taken
    }

    /// Takes up to `room` transitions of `queued` from `offset` on; keeps the rest for the next
    /// `recv`, or returns the batch's credit once it is all taken.
    fn take_from(
        &mut self,
        queued: Queued,
        offset: usize,
        out: &mut Vec<Transition>,
        room: usize,
    ) -> usize {
        if queued.copy_of > 0 {
            queued.credit.taken(queued.copy_of);
            return 0;
        }
        let len = queued.records.len();
        let end = len.min(offset.saturating_add(room));
        out.extend_from_slice(&queued.records[offset..end]);
        self.stats.transitions += (end - offset) as u64;
        if end == len {
            self.stats.batches += 1;
            queued.credit.taken(len);
        } else {
            self.partial = Some((queued, end));
        }
        end - offset
    }
}

impl TransitionSource for GrpcSource {
    fn recv(
        &mut self,
        out: &mut Vec<Transition>,
        max: usize,
        timeout: Duration,
    ) -> Result<usize, TransportError> {
        if max == 0 {
            return Ok(0);
        }
        let taken = self.take_queued(out, max);
        if taken > 0 {
            return Ok(taken);
        }
        let waited = self
            .guard
            .runtime
            .block_on(async { tokio::time::timeout(timeout, self.batches.recv()).await });
        match waited {
            Ok(Some(queued)) => {
                let taken = self.take_from(queued, 0, out, max);
                Ok(taken + self.take_queued(out, max - taken))
            }
            Ok(None) => Err(TransportError::Disconnected("learner server".into())),
            Err(_elapsed) => Ok(0),
        }
    }

    fn stats(&self) -> SourceStats {
        let rejected = self.rejected.lock().unwrap_or_else(|p| p.into_inner());
        SourceStats {
            rejected_batches: rejected.rejected_batches,
            last_rejection: rejected.last_rejection.clone(),
            duplicate_batches: rejected.duplicate_batches,
            ..self.stats.clone()
        }
    }
}

/// Learner side: the latest snapshot, streamed to every watching actor.
#[derive(Debug)]
pub struct GrpcWeightsPublisher {
    _guard: Arc<ServerGuard>,
    latest: watch::Sender<Latest>,
    last_version: Option<u64>,
    max_bytes: usize,
    run_id: String,
}

impl WeightsPublisher for GrpcWeightsPublisher {
    fn publish(&mut self, version: u64, level: u32, payload: &[u8]) -> Result<(), TransportError> {
        check_weights(self.last_version, self.max_bytes, version, payload.len())?;
        self.latest.send_replace(Some(Arc::new(v1::WeightsSnapshot {
            run_id: self.run_id.clone(),
            version,
            level,
            payload: Bytes::copy_from_slice(payload),
        })));
        self.last_version = Some(version);
        Ok(())
    }
}
