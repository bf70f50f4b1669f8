//! The cross-host transport: the learner serves `psqd.v1.Learner`; actors stream packed
//! transition batches to it and get credit back (`StreamTransitions`), and watch its weights
//! (server streaming).
//!
//! Pacing is application-level credit, not HTTP/2 flow control, whose windows hold tens of
//! thousands of transitions: each actor's stream has a window of `queue_batches` batches. The
//! first message the learner sends on the stream grants the whole window; each batch the
//! learner's `recv` has wholly taken returns one credit. A sink's `send` waits for a credit, so
//! what an actor has sent and the learner has not taken is at most `queue_batches` batches,
//! wherever they are buffered (the sink's queue, HTTP/2, the server). The server itself reads a
//! stream only while it is within its window, so a client that ignores its credit is held by
//! HTTP/2 flow control and the learner's memory stays bounded either way; the legacy
//! `PushTransitions` (client streaming, no credit) is read the same way. Message sizes are
//! limited explicitly on both ends.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use prost::bytes::Bytes;
use psqd_core::wire::{self, MAX_ACTION_DIM, MAX_OBS_DIM, MAX_SUBTASKS, Transition, WireDims};
use psqd_proto::v1;
use psqd_proto::v1::learner_client::LearnerClient;
use psqd_proto::v1::learner_server::{Learner, LearnerServer};
use tokio::runtime::Runtime;
use tokio::sync::{Notify, Semaphore, mpsc, oneshot, watch};
use tokio_stream::{Stream, StreamExt};
use tonic::metadata::MetadataMap;
use tonic::transport::Channel;
use tonic::{Request, Response, Status, Streaming};

use crate::error::decode_status_to_invalid;
use crate::{
    SinkStats, SourceStats, TransitionSink, TransitionSource, TransportConfig, TransportError,
    WeightsPublisher, WeightsSnapshot, WeightsSubscriber, check_weights, validate_batch,
};

/// Metadata entry that carries the run's token.
pub const TOKEN_METADATA: &str = "psqd-token";

/// gRPC endpoints and queue depths.
#[derive(Debug, Clone, PartialEq)]
pub struct GrpcOptions {
    /// Where the learner listens (port 0: any free port, reported in `LearnerPorts`).
    pub listen: SocketAddr,
    /// Where actors find the learner, e.g. `http://10.0.0.2:50052`.
    pub learner_addr: String,
    /// Shared secret of the run; `None` accepts any caller (loopback only).
    pub token: Option<String>,
    /// The learner's server serves TLS with this identity.
    pub server_tls: Option<crate::tls::ServerTls>,
    /// Actors reach the learner over TLS, trusting this CA.
    pub client_tls: Option<crate::tls::ClientTls>,
    /// Batches of each actor in flight: sent and not yet wholly taken by the learner's `recv`
    /// (the stream's credit window, granted by the learner).
    pub queue_batches: usize,
    /// How long an actor keeps retrying to reach the learner.
    pub connect_timeout: Duration,
    /// How long an actor that lost the learner (a restart, a link down) keeps reconnecting
    /// before its send fails.
    pub reconnect_timeout: Duration,
    /// HTTP/2 stream and connection window (bytes in flight per stream / connection); sizes
    /// the network's buffers only, pacing is the credit window above.
    pub window_bytes: u32,
}

impl Default for GrpcOptions {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            learner_addr: String::new(),
            token: None,
            server_tls: None,
            client_tls: None,
            queue_batches: 16,
            connect_timeout: Duration::from_secs(30),
            reconnect_timeout: Duration::from_secs(60),
            window_bytes: 4 << 20,
        }
    }
}

/// Framing headroom on top of the payload in one message.
const MESSAGE_OVERHEAD: usize = 4096;

/// Largest `TransitionBatch` message this run accepts (header + max_batch packed records).
pub fn max_batch_message(cfg: &TransportConfig) -> usize {
    let widest = WireDims::new(MAX_OBS_DIM, MAX_ACTION_DIM, MAX_SUBTASKS)
        .map(|d| d.packed_record_bytes())
        .unwrap_or(256);
    cfg.limits.max_batch * widest + MESSAGE_OVERHEAD
}

/// Largest `WeightsSnapshot` message this run accepts.
pub fn max_weights_message(cfg: &TransportConfig) -> usize {
    cfg.limits.max_weights_bytes + MESSAGE_OVERHEAD
}

fn runtime(threads: usize, name: &str) -> Result<Runtime, TransportError> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads)
        .thread_name(name)
        .enable_all()
        .build()
        .map_err(|e| TransportError::grpc("start runtime", e))
}

fn check_token(expected: &Option<String>, metadata: &MetadataMap) -> Result<(), TransportError> {
    let Some(expected) = expected else {
        return Ok(());
    };
    match metadata.get(TOKEN_METADATA).map(|v| v.to_str()) {
        Some(Ok(found)) if psqd_core::secret::ct_eq(found.as_bytes(), expected.as_bytes()) => {
            Ok(())
        }
        _ => Err(TransportError::Unauthenticated),
    }
}

fn with_token<T>(message: T, token: &Option<String>) -> Result<Request<T>, TransportError> {
    let mut request = Request::new(message);
    if let Some(token) = token {
        let value = token.parse().map_err(|_| TransportError::Config {
            key: "grpc.token",
            detail: "the token is not valid ASCII metadata".into(),
        })?;
        request.metadata_mut().insert(TOKEN_METADATA, value);
    }
    Ok(request)
}

type Latest = Option<Arc<v1::WeightsSnapshot>>;

/// One actor stream's credit: the batches it may have in flight, and what the learner took.
#[derive(Debug)]
struct StreamCredit {
    /// Batches the server may still read from the stream; one is spent per batch read and
    /// returned when the learner has wholly taken it.
    window: Semaphore,
    taken_batches: AtomicU64,
    taken_transitions: AtomicU64,
    /// Wakes the task that passes returned credit on to the actor.
    returned: Notify,
}

impl StreamCredit {
    fn new(window: usize) -> Self {
        Self {
            window: Semaphore::new(window),
            taken_batches: AtomicU64::new(0),
            taken_transitions: AtomicU64::new(0),
            returned: Notify::new(),
        }
    }

    /// The learner has wholly taken a batch of `transitions`: its credit goes back.
    fn taken(&self, transitions: usize) {
        self.taken_transitions
            .fetch_add(transitions as u64, Ordering::Relaxed);
        self.taken_batches.fetch_add(1, Ordering::Release);
        self.window.add_permits(1);
        self.returned.notify_one();
    }
}

/// A decoded batch on its way to the learner, with the credit it returns once taken.
#[derive(Debug)]
struct Queued {
    records: Vec<Transition>,
    credit: Arc<StreamCredit>,
}

/// What the server's stream handlers share: the run's checks and the learner's queue.
struct Ingest {
    run_id: String,
    dims: WireDims,
    values: wire::ValueLimits,
    max_batch: usize,
    /// Credit window of every stream, in batches.
    window: usize,
    batches: mpsc::Sender<Queued>,
    rejected: Arc<Mutex<SourceStats>>,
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

    fn reject(&self, err: TransportError) -> Status {
        tracing::warn!(%err, "rejected a transition batch");
        let mut stats = self.rejected.lock().unwrap_or_else(|p| p.into_inner());
        stats.rejected_batches += 1;
        stats.last_rejection = Some(err.to_string());
        err.into()
    }

    /// Reads one actor's stream into the learner's queue, never more than the stream's credit
    /// window ahead of the learner; returns what it read once the actor closed its side.
    async fn read(
        &self,
        mut stream: Streaming<v1::TransitionBatch>,
        credit: Arc<StreamCredit>,
    ) -> Result<v1::PushTransitionsResponse, Status> {
        let mut next_seq = HashMap::new();
        let mut summary = v1::PushTransitionsResponse::default();
        loop {
            // Meanwhile nothing is read from the stream: HTTP/2 holds a client that sends
            // without credit.
            credit
                .window
                .acquire()
                .await
                .map_err(|_| Status::internal("credit window closed"))?
                .forget();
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
            let records = self
                .decode(&batch, &mut next_seq)
                .map_err(|e| self.reject(e))?;
            summary.batches += 1;
            summary.transitions += records.len() as u64;
            let queued = Queued {
                records,
                credit: Arc::clone(&credit),
            };
            self.batches
                .send(queued)
                .await
                .map_err(|_| Status::unavailable("the learner stopped receiving"))?;
        }
        Ok(summary)
    }
}

/// Passes the credit the learner returns on to the actor, until the actor has closed its side
/// and the learner has taken everything read (then the stream ends with OK), or reading failed
/// (then it ends with that status).
async fn grant_credit(
    reader: tokio::task::JoinHandle<Result<v1::PushTransitionsResponse, Status>>,
    credit: Arc<StreamCredit>,
    window: usize,
    tx: mpsc::Sender<Result<v1::TransitionCredit, Status>>,
) {
    let opening = v1::TransitionCredit {
        batches: window as u32,
        taken_batches: 0,
        taken_transitions: 0,
    };
    if tx.send(Ok(opening)).await.is_err() {
        return;
    }
    let mut reader = Some(reader);
    let mut read_in_all: Option<u64> = None;
    let mut reported = 0u64;
    loop {
        let taken = credit.taken_batches.load(Ordering::Acquire);
        if taken > reported {
            let message = v1::TransitionCredit {
                batches: (taken - reported) as u32,
                taken_batches: taken,
                taken_transitions: credit.taken_transitions.load(Ordering::Relaxed),
            };
            if tx.send(Ok(message)).await.is_err() {
                return; // the actor went away
            }
            reported = taken;
        }
        if read_in_all == Some(reported) {
            return;
        }
        match reader.as_mut() {
            Some(handle) => tokio::select! {
                _ = credit.returned.notified() => {}
                outcome = handle => {
                    reader = None;
                    match outcome {
                        Ok(Ok(summary)) => read_in_all = Some(summary.batches),
                        Ok(Err(status)) => {
                            let _ = tx.send(Err(status)).await;
                            return;
                        }
                        Err(join) => {
                            let _ = tx.send(Err(Status::internal(join.to_string()))).await;
                            return;
                        }
                    }
                }
            },
            None => credit.returned.notified().await,
        }
    }
}

/// The learner's `Learner` service: validates, then queues for the learner thread.
struct LearnerService {
    ingest: Arc<Ingest>,
    token: Option<String>,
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
        let credit = Arc::new(StreamCredit::new(self.ingest.window));
        let summary = self.ingest.read(request.into_inner(), credit).await?;
        Ok(Response::new(summary))
    }

    type StreamTransitionsStream = CreditStream;

    async fn stream_transitions(
        &self,
        request: Request<Streaming<v1::TransitionBatch>>,
    ) -> Result<Response<Self::StreamTransitionsStream>, Status> {
        check_token(&self.token, request.metadata()).map_err(|e| self.reject(e))?;
        let window = self.ingest.window;
        let credit = Arc::new(StreamCredit::new(window));
        let reader = {
            let ingest = Arc::clone(&self.ingest);
            let credit = Arc::clone(&credit);
            let stream = request.into_inner();
            tokio::spawn(async move { ingest.read(stream, credit).await })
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
    // Every stream's window fits: within the credit, the server never waits on this queue.
    let (batches_tx, batches_rx) = mpsc::channel(window * cfg.limits.max_actors.max(1));
    let (weights_tx, weights_rx) = watch::channel(None);
    let rejected = Arc::new(Mutex::new(SourceStats::default()));
    let service = LearnerService {
        ingest: Arc::new(Ingest {
            run_id: cfg.run_id.clone(),
            dims: cfg.dims,
            values: cfg.limits.values,
            max_batch: cfg.limits.max_batch,
            window,
            batches: batches_tx,
            rejected: Arc::clone(&rejected),
        }),
        token: cfg.grpc.token.clone(),
        weights: weights_rx,
    };
    let server = LearnerServer::new(service)
        .max_decoding_message_size(max_batch_message(cfg))
        .max_encoding_message_size(max_weights_message(cfg));
    let (shutdown_tx, shutdown_rx) = oneshot::channel::<()>();
    let window = cfg.grpc.window_bytes;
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
            .initial_stream_window_size(window)
            .initial_connection_window_size(window.saturating_mul(4))
            .add_service(server);
        let (router, _health) =
            crate::serve::add_health_and_reflection(router, &[psqd_proto::LEARNER_SERVICE]).await?;
        tokio::spawn(async move {
            let shutdown = async {
                let _ = shutdown_rx.await;
            };
            let incoming = crate::serve::limit_connections(incoming, crate::serve::MAX_CONNECTIONS);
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

/// What a sink knows of its stream's credit, kept by the task that reads the learner's answers.
#[derive(Debug, Default)]
struct CreditState {
    /// Batches the sink may send now.
    available: u64,
    /// Batches and transitions the learner has taken in.
    taken_batches: u64,
    taken_transitions: u64,
    /// The learner ended the stream: with an error, or (after the sink closed) all taken.
    ended: bool,
    error: Option<Status>,
}

type SharedCredit = Arc<(Mutex<CreditState>, Condvar)>;

/// Follows the learner's credit messages until the stream ends.
async fn follow_credit(mut stream: Streaming<v1::TransitionCredit>, credit: SharedCredit) {
    let (lock, changed) = &*credit;
    loop {
        let next = stream.message().await;
        let mut state = lock.lock().unwrap_or_else(|p| p.into_inner());
        match next {
            Ok(Some(c)) => {
                state.available += u64::from(c.batches);
                state.taken_batches = c.taken_batches;
                state.taken_transitions = c.taken_transitions;
            }
            Ok(None) => state.ended = true,
            Err(status) => {
                state.error = Some(status);
                state.ended = true;
            }
        }
        let ended = state.ended;
        drop(state);
        changed.notify_all();
        if ended {
            return;
        }
    }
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
/// before anything new: nothing is lost across a reconnect, and what was unconfirmed may
/// arrive twice.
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
    let request = with_token(
        tokio_stream::wrappers::ReceiverStream::new(rx),
        &cfg.grpc.token,
    )?;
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

/// Waits until `ready` holds for the credit state (or the stream failed, or `timeout` passed);
/// returns the state locked.
fn wait_credit(
    credit: &SharedCredit,
    timeout: Option<Duration>,
    ready: impl Fn(&CreditState) -> bool,
) -> Result<std::sync::MutexGuard<'_, CreditState>, TransportError> {
    let (lock, changed) = &**credit;
    let deadline = timeout.map(|t| Instant::now() + t);
    let mut state = lock.lock().unwrap_or_else(|p| p.into_inner());
    loop {
        if let Some(status) = &state.error {
            return Err(TransportError::from_status(status));
        }
        if ready(&state) {
            return Ok(state);
        }
        if state.ended {
            return Err(TransportError::Disconnected(
                "the learner ended the stream".into(),
            ));
        }
        state = match deadline {
            None => changed.wait(state).unwrap_or_else(|p| p.into_inner()),
            Some(deadline) => {
                let now = Instant::now();
                if now >= deadline {
                    return Err(TransportError::NotReady {
                        what: "learner credit",
                        waited_ms: timeout.unwrap_or_default().as_millis(),
                    });
                }
                changed
                    .wait_timeout(state, deadline - now)
                    .unwrap_or_else(|p| p.into_inner())
                    .0
            }
        };
    }
}

impl SinkStream {
    /// Waits for a credit, then queues `message` as this stream's next batch.
    fn send(&mut self, mut message: v1::TransitionBatch) -> Result<(), TransportError> {
        message.batch_seq = self.batches;
        let count = u64::from(message.count);
        wait_credit(&self.credit, None, |s| s.available > 0)?.available -= 1;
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

impl GrpcSink {
    /// Connects and opens the stream; returns once the learner has granted its first credit
    /// (the ready-handshake), within `connect_timeout`.
    pub fn open(cfg: &TransportConfig, actor_id: u32) -> Result<Self, TransportError> {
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
                Err(e) if e.is_connection_loss() => {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_is_checked_when_the_run_has_one() {
        let mut md = MetadataMap::new();
        assert!(check_token(&None, &md).is_ok());
        assert!(matches!(
            check_token(&Some("s3cret".into()), &md),
            Err(TransportError::Unauthenticated)
        ));
        md.insert(TOKEN_METADATA, "s3cret".parse().unwrap());
        assert!(check_token(&Some("s3cret".into()), &md).is_ok());
    }
}
