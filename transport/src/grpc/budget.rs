//! The learner's ingest budget (`limits.ingest_bytes`): one bound, in bytes, on what its gRPC
//! server holds over all streams and connections, split between the two places bytes wait.
//!
//! - **HTTP/2 windows.** About a quarter of the budget, spread over every stream the server
//!   may hold ([`MAX_CONNECTIONS`] connections of [`STREAMS_PER_CONNECTION`] streams): what a
//!   client has sent and the server has not read is at most its stream's window, and a
//!   connection's window holds all of its streams' windows. So the bytes of a stream that waits
//!   for a slot never block the bytes of the stream being read on the same connection (with a
//!   connection window smaller than that sum, they would, and the learner would wait forever).
//! - **Batches read and not yet trained on.** The rest, counted in batches of the largest size
//!   a stream may send (the message and its decoded records). A stream reads its next batch
//!   only with a slot of this pool as well as its own credit, and the slot comes back when
//!   the learner has taken the batch. So however many streams there are, the batches they hold
//!   fit the budget; with few streams each still has its whole credit window.

use psqd_core::wire::Transition;

use super::identity::STREAMS_PER_ACTOR;
use super::options::max_batch_message;
use crate::admission::Admission;
use crate::{TransportConfig, TransportError};
#[cfg(test)]
use psqd_run::config::MIN_INGEST_BYTES;

/// Concurrent streams one connection to the learner may hold: an actor needs one (its
/// transitions; its weights, and a reconnect, come on connections of their own).
pub const STREAMS_PER_CONNECTION: u32 = 4;
/// The smallest stream window the budget sizes.
const MIN_STREAM_WINDOW: u64 = 16 << 10;
/// The largest stream window the budget sizes; more buys nothing for batches of this size.
const MAX_STREAM_WINDOW: u64 = 2 << 20;

/// How the ingest budget is spent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct IngestBudget {
    /// Bytes of one batch at its largest: the message as received and its decoded records.
    pub(super) batch_bytes: u64,
    /// Batches read and not yet taken, over all streams.
    pub(super) batches: usize,
    /// HTTP/2 receive windows of each connection and of each stream.
    pub(super) connection_window: u32,
    pub(super) stream_window: u32,
}

impl IngestBudget {
    /// The budget of `cfg`'s learner, whose server holds the connections
    /// [`Admission::for_actors`] admits.
    pub(super) fn of(cfg: &TransportConfig) -> Self {
        let total = cfg.limits.ingest_bytes;
        let connections = Self::connections(cfg);
        let streams = connections * u64::from(STREAMS_PER_CONNECTION);
        let stream_window = (total / 4 / streams)
            .clamp(MIN_STREAM_WINDOW, MAX_STREAM_WINDOW)
            .min(u64::from(cfg.grpc.window_bytes));
        let connection_window = stream_window * u64::from(STREAMS_PER_CONNECTION);
        let batch_bytes = (max_batch_message(cfg)
            + cfg.limits.max_batch * std::mem::size_of::<Transition>())
            as u64;
        let queued = total.saturating_sub(connection_window * connections);
        Self {
            batch_bytes,
            batches: (queued / batch_bytes).max(1) as usize,
            connection_window: connection_window as u32,
            stream_window: stream_window as u32,
        }
    }

    fn connections(cfg: &TransportConfig) -> u64 {
        Admission::for_actors(cfg.limits.max_actors).max as u64
    }

    /// The most bytes the server holds under this budget.
    pub(super) fn bound(&self, cfg: &TransportConfig) -> u64 {
        self.batches as u64 * self.batch_bytes
            + u64::from(self.connection_window) * Self::connections(cfg)
    }

    /// Whether every stream the run's actors may hold at once can hold a batch slot: a stream
    /// takes its slot before it reads, so with fewer slots than streams some actors' streams
    /// would wait for slots that idle streams hold.
    pub(super) fn check(&self, cfg: &TransportConfig) -> Result<(), TransportError> {
        let streams = STREAMS_PER_ACTOR * cfg.limits.max_actors;
        if self.batches < streams + 1 {
            return Err(TransportError::Config {
                key: "limits.ingest_bytes",
                detail: format!(
                    "{} bytes hold {} batches, fewer than the {} streams of limits.max_actors = \
                     {} actors and one more: raise it to at least {}",
                    cfg.limits.ingest_bytes,
                    self.batches,
                    streams,
                    cfg.limits.max_actors,
                    self.smallest_for(cfg, streams + 1)
                ),
            });
        }
        Ok(())
    }

    /// The smallest total (to a batch) that gives `batches` slots: the windows grow with the
    /// total, so it is searched, from the estimate with the smallest windows upwards.
    fn smallest_for(&self, cfg: &TransportConfig, batches: usize) -> u64 {
        let mut c = cfg.clone();
        let windows =
            Self::connections(cfg) * u64::from(STREAMS_PER_CONNECTION) * MIN_STREAM_WINDOW;
        c.limits.ingest_bytes = windows + batches as u64 * self.batch_bytes;
        while Self::of(&c).batches < batches {
            c.limits.ingest_bytes += self.batch_bytes;
        }
        c.limits.ingest_bytes
    }
}

/// Whether `cfg`'s ingest budget has room for its actors' streams (see [`IngestBudget::check`]):
/// the learner refuses to start otherwise, and `coordinator up` checks it before anything
/// starts.
pub fn check_ingest_budget(cfg: &TransportConfig) -> Result<(), TransportError> {
    IngestBudget::of(cfg).check(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use psqd_core::EnvSpec;

    fn cfg(ingest_bytes: u64) -> TransportConfig {
        let spec = EnvSpec {
            name: "t".into(),
            obs_dim: 2,
            action_dim: 2,
            subtasks: vec!["a".into(), "b".into()],
            horizon: 10,
        };
        let mut cfg = TransportConfig::new("r", &spec, crate::TransportKind::Grpc).unwrap();
        cfg.limits.ingest_bytes = ingest_bytes;
        cfg
    }

    #[test]
    fn the_default_budget_splits_a_quarter_to_windows_and_the_rest_to_batches() {
        let c = cfg(256 << 20);
        let b = IngestBudget::of(&c);
        // 64 MiB over 256 connections of 4 streams: 64 KiB a stream, 256 KiB a connection.
        assert_eq!(b.stream_window, 64 << 10);
        assert_eq!(b.connection_window, 256 << 10);
        let batch = max_batch_message(&c) as u64 + 1024 * std::mem::size_of::<Transition>() as u64;
        assert_eq!(b.batch_bytes, batch);
        assert_eq!(b.batches as u64, (192 << 20) / batch);
        assert!(b.bound(&c) <= 256 << 20, "{b:?}");
    }

    #[test]
    fn a_connection_window_holds_all_of_its_streams_windows() {
        for total in [MIN_INGEST_BYTES, 256 << 20, 1 << 30, 64 << 30] {
            let b = IngestBudget::of(&cfg(total));
            assert_eq!(
                b.connection_window,
                b.stream_window * STREAMS_PER_CONNECTION,
                "{total}: {b:?}"
            );
        }
    }

    #[test]
    fn the_smallest_budget_keeps_the_smallest_windows_and_room_for_batches() {
        let c = cfg(MIN_INGEST_BYTES);
        let b = IngestBudget::of(&c);
        assert_eq!(u64::from(b.stream_window), MIN_STREAM_WINDOW);
        // 64 MiB less 256 × 4 × 16 KiB of windows.
        assert_eq!(b.batches as u64, (48 << 20) / b.batch_bytes);
        assert!(b.bound(&c) <= MIN_INGEST_BYTES);
        let tiny = IngestBudget::of(&cfg(1 << 20));
        assert_eq!(tiny.batches, 1, "never no batch at all");
    }

    #[test]
    fn a_large_budget_caps_the_windows_and_gives_the_rest_to_batches() {
        let c = cfg(64 << 30);
        let b = IngestBudget::of(&c);
        assert_eq!(u64::from(b.stream_window), MAX_STREAM_WINDOW);
        assert!(b.bound(&c) <= 64 << 30);
    }

    /// Every stream the run's actors may hold takes a slot before it reads: a budget with
    /// fewer slots is refused, naming the smallest that would do, which then passes.
    #[test]
    fn a_budget_with_fewer_slots_than_the_actors_streams_is_refused() {
        let mut c = cfg(MIN_INGEST_BYTES);
        assert!(
            check_ingest_budget(&c).is_ok(),
            "the default 16 actors fit the smallest"
        );
        c.limits.max_actors = 1000;
        let e = check_ingest_budget(&c).unwrap_err().to_string();
        assert!(
            e.contains("limits.ingest_bytes") && e.contains("2000 streams"),
            "{e}"
        );
        let at_least: u64 = e
            .rsplit("at least ")
            .next()
            .and_then(|n| n.trim().parse().ok())
            .unwrap_or_else(|| panic!("no smallest budget in {e}"));
        c.limits.ingest_bytes = at_least;
        assert!(
            check_ingest_budget(&c).is_ok(),
            "{at_least} bytes were named and do not do"
        );
    }
}
