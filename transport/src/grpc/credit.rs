//! The credit protocol of `StreamTransitions`, both halves side by side: what the learner's
//! server grants, and what an actor's sink waits for and spends.
//!
//! Pacing is application-level credit, not HTTP/2 flow control, whose windows hold tens of
//! thousands of transitions. Each actor's stream has a window of `queue_batches` batches:
//!
//! 1. The first message the server sends on the stream grants the whole window; the sink's
//!    `open` returns once it has it (the ready-handshake).
//! 2. A sink's `send` waits for a credit and spends it, so what an actor has sent and the
//!    learner has not taken is at most `queue_batches` batches, wherever they are buffered (the
//!    sink's queue, HTTP/2, the server).
//! 3. The server spends one batch of its own window before it reads each batch, so it reads a
//!    stream only while the stream is within its window: a client that ignores its credit is
//!    held by HTTP/2 flow control, and the learner's memory stays bounded either way. The
//!    legacy `PushTransitions` (client streaming, no credit) is read the same way.
//! 4. Each batch the learner's `recv` has wholly taken returns one credit to the server's
//!    window, which the server passes on to the sink with the running totals of batches and
//!    transitions taken (the sink forgets what those confirm).
//! 5. Once the actor has closed its side and the learner has taken everything read, the server
//!    ends the stream with OK; a failed read ends it with that status. The sink's `close` waits
//!    for that end and checks the totals against what it sent.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use psqd_proto::v1;
use tokio::sync::{Notify, Semaphore, mpsc};
use tonic::{Status, Streaming};

use crate::TransportError;

// ---- The server's half: the window it reads within, and the credit it grants. ----

/// One actor stream's credit: the batches it may have in flight, and what the learner took.
#[derive(Debug)]
pub(super) struct StreamCredit {
    /// Batches the server may still read from the stream; one is spent per batch read and
    /// returned when the learner has wholly taken it.
    window: Semaphore,
    taken_batches: AtomicU64,
    taken_transitions: AtomicU64,
    /// Wakes the task that passes returned credit on to the actor.
    returned: Notify,
}

impl StreamCredit {
    /// A stream's credit: a whole window of `window` batches, nothing taken yet.
    pub(super) fn new(window: usize) -> Self {
        Self {
            window: Semaphore::new(window),
            taken_batches: AtomicU64::new(0),
            taken_transitions: AtomicU64::new(0),
            returned: Notify::new(),
        }
    }

    /// The learner has wholly taken a batch of `transitions`: its credit goes back.
    pub(super) fn taken(&self, transitions: usize) {
        self.taken_transitions
            .fetch_add(transitions as u64, Ordering::Relaxed);
        self.taken_batches.fetch_add(1, Ordering::Release);
        self.window.add_permits(1);
        self.returned.notify_one();
    }

    /// Spends one batch of the window before the server reads the stream's next batch: waits
    /// while the stream is a whole window ahead of the learner. Meanwhile nothing is read from
    /// the stream: HTTP/2 holds a client that sends without credit.
    pub(super) async fn spend(&self) -> Result<(), Status> {
        self.window
            .acquire()
            .await
            .map_err(|_| Status::internal("credit window closed"))?
            .forget();
        Ok(())
    }
}

/// Passes the credit the learner returns on to the actor, until the actor has closed its side
/// and the learner has taken everything read (then the stream ends with OK), or reading failed
/// (then it ends with that status).
pub(super) async fn grant_credit(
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

// ---- The client's half: the credit a sink has, waits for and spends. ----

/// What a sink knows of its stream's credit, kept by the task that reads the learner's answers.
#[derive(Debug, Default)]
pub(super) struct CreditState {
    /// Batches the sink may send now.
    pub(super) available: u64,
    /// Batches and transitions the learner has taken in.
    pub(super) taken_batches: u64,
    pub(super) taken_transitions: u64,
    /// The learner ended the stream: with an error, or (after the sink closed) all taken.
    pub(super) ended: bool,
    pub(super) error: Option<Status>,
}

/// A sink's credit state, shared by the task that follows the learner's answers and the sink.
pub(super) type SharedCredit = Arc<(Mutex<CreditState>, Condvar)>;

/// Follows the learner's credit messages until the stream ends.
pub(super) async fn follow_credit(
    mut stream: Streaming<v1::TransitionCredit>,
    credit: SharedCredit,
) {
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

/// Waits until `ready` holds for the credit state (or the stream failed, or `timeout` passed);
/// returns the state locked.
pub(super) fn wait_credit(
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

/// Waits for a credit and spends it on the batch the sink sends next.
pub(super) fn spend_credit(credit: &SharedCredit) -> Result<(), TransportError> {
    wait_credit(credit, None, |s| s.available > 0)?.available -= 1;
    Ok(())
}
