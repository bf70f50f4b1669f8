//! Whether a child is alive *and working*, as pure logic over what the coordinator observed,
//! so the rules are tested without processes.
//!
//! Every heartbeat carries the pass counter of the child's own loop (the learner's training
//! loop, an actor's acting loop), and the hub notes when it last moved. A child is stalled when
//! - it sent no heartbeat for longer than the timeout (a stopped or frozen process), or
//! - its counter stood still that long while heartbeats kept coming (a hung loop beside a
//!   heartbeat thread that is merely alive).
//!
//! Actors wait on the learner — a full queue blocks their sends, and the hub counts a report
//! of such waiting as progress — so an actor's counter is judged only over time in which the
//! learner itself was healthy. A process that has not reported yet gets a start-up allowance.

use std::time::{Duration, Instant};

/// What the coordinator has seen of one child process.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Seen {
    /// The latest heartbeat (`None`: none yet).
    pub heartbeat_at: Option<Instant>,
    /// When its loop counter last moved (`None`: not yet).
    pub progress_at: Option<Instant>,
}

/// The stall rules of one run, and what it has seen of the learner's health.
#[derive(Debug, Clone)]
pub struct Watch {
    timeout: Duration,
    startup: Duration,
    /// Since when the learner has been making progress without a break (`None`: it is not).
    learner_ok_since: Option<Instant>,
}

fn secs(d: Duration) -> String {
    format!("{:.1} s", d.as_secs_f64())
}

impl Watch {
    /// Stalls longer than `timeout` count; a process that has not reported yet may take
    /// `max(timeout, 30 s)` to start (loading a large checkpoint, waiting for the learner).
    pub fn new(timeout: Duration) -> Self {
        Self {
            timeout,
            startup: timeout.max(Duration::from_secs(30)),
            learner_ok_since: None,
        }
    }

    /// Why the process started at `spawned` is stalled, judging its counter only from
    /// `counted_from` on (and not at all when that is `None`).
    fn judge(
        &self,
        now: Instant,
        spawned: Instant,
        seen: Seen,
        counted_from: Option<Instant>,
    ) -> Option<String> {
        let Some(heartbeat) = seen.heartbeat_at else {
            let waited = now.saturating_duration_since(spawned);
            return (waited > self.startup)
                .then(|| format!("no heartbeat {} after it started", secs(waited)));
        };
        let silent = now.saturating_duration_since(heartbeat);
        if silent > self.timeout {
            return Some(format!("no heartbeat for {}", secs(silent)));
        }
        let from = counted_from?;
        let (since, limit) = match seen.progress_at {
            Some(t) => (t, self.timeout),
            None => (spawned, self.startup),
        };
        let stuck = now.saturating_duration_since(since.max(from));
        (stuck > limit).then(|| format!("its loop made no progress for {}", secs(stuck)))
    }

    /// Judges the learner process started at `spawned`; returns why it is stalled, if it is.
    pub fn judge_learner(&mut self, now: Instant, spawned: Instant, seen: Seen) -> Option<String> {
        let recent = |t: Option<Instant>| {
            t.is_some_and(|t| now.saturating_duration_since(t) < self.timeout / 2)
        };
        if recent(seen.heartbeat_at) && recent(seen.progress_at) {
            self.learner_ok_since.get_or_insert(now);
        } else {
            self.learner_ok_since = None;
        }
        self.judge(now, spawned, seen, Some(spawned))
    }

    /// No learner process runs (it died and waits for its restart).
    pub fn learner_gone(&mut self) {
        self.learner_ok_since = None;
    }

    /// Judges an actor process like [`judge_learner`](Self::judge_learner); its counter
    /// counts only since the learner became healthy, and not while it is not.
    pub fn judge_actor(&self, now: Instant, spawned: Instant, seen: Seen) -> Option<String> {
        self.judge(now, spawned, seen, self.learner_ok_since)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: Duration = Duration::from_secs(1);

    fn seen(heartbeat: Instant, progress: Instant) -> Seen {
        Seen {
            heartbeat_at: Some(heartbeat),
            progress_at: Some(progress),
        }
    }

    #[test]
    fn a_learner_whose_counter_stands_still_is_stalled_though_its_heartbeats_go_on() {
        let t0 = Instant::now();
        let mut w = Watch::new(4 * S);
        let at = |t: Duration| t0 + t;
        // Heartbeats keep coming, but the counter last moved at t0 + 1 s.
        assert_eq!(w.judge_learner(at(2 * S), t0, seen(at(2 * S), at(S))), None);
        assert_eq!(
            w.judge_learner(at(5 * S), t0, seen(at(5 * S), at(S))),
            None,
            "exactly the timeout"
        );
        let why = w
            .judge_learner(at(6 * S), t0, seen(at(6 * S), at(S)))
            .unwrap();
        assert!(why.contains("no progress for 5.0 s"), "{why}");
        // A stopped process: no heartbeat at all.
        let why = w.judge_learner(at(6 * S), t0, seen(at(S), at(S))).unwrap();
        assert!(why.contains("no heartbeat for 5.0 s"), "{why}");
        // Not reported yet (registering, loading its checkpoint): the start-up allowance.
        assert_eq!(w.judge_learner(at(20 * S), t0, Seen::default()), None);
        let why = w.judge_learner(at(31 * S), t0, Seen::default()).unwrap();
        assert!(
            why.contains("no heartbeat 31.0 s after it started"),
            "{why}"
        );
    }

    #[test]
    fn actors_counters_are_judged_only_while_the_learner_is_healthy() {
        let t0 = Instant::now();
        let mut w = Watch::new(4 * S);
        let at = |t: Duration| t0 + t;
        // The learner is stopped (no heartbeat since t0 + 1 s); an actor's counter stands
        // still since t0 + 1 s, its heartbeats go on: not its fault.
        w.judge_learner(at(3 * S), t0, seen(at(S), at(S)));
        assert_eq!(w.judge_actor(at(9 * S), t0, seen(at(9 * S), at(S))), None);
        // The learner was restarted and makes progress from t0 + 10 s on: the actor's clock
        // starts then, and runs out 4 s later if it still does not move.
        w.learner_gone();
        assert_eq!(
            w.judge_learner(at(10 * S), at(9 * S), seen(at(10 * S), at(10 * S))),
            None
        );
        assert_eq!(w.judge_actor(at(12 * S), t0, seen(at(12 * S), at(S))), None);
        w.judge_learner(at(15 * S), at(9 * S), seen(at(15 * S), at(15 * S)));
        let why = w
            .judge_actor(at(15 * S), t0, seen(at(15 * S), at(S)))
            .unwrap();
        assert!(why.contains("no progress for 5.0 s"), "{why}");
        // An actor that moves is fine; one that sends no heartbeat is stalled whatever the
        // learner does.
        assert_eq!(
            w.judge_actor(at(15 * S), t0, seen(at(15 * S), at(14 * S))),
            None
        );
        w.learner_gone();
        let why = w
            .judge_actor(at(15 * S), t0, seen(at(10 * S), at(10 * S)))
            .unwrap();
        assert!(why.contains("no heartbeat for 5.0 s"), "{why}");
    }

    #[test]
    fn a_learner_without_progress_for_half_the_timeout_is_not_healthy() {
        let t0 = Instant::now();
        let mut w = Watch::new(4 * S);
        w.judge_learner(t0 + S, t0, seen(t0 + S, t0 + S));
        assert!(w.learner_ok_since.is_some());
        w.judge_learner(t0 + 3 * S + S / 2, t0, seen(t0 + 3 * S, t0 + S));
        assert!(w.learner_ok_since.is_none());
        assert_eq!(w.judge_actor(t0 + 60 * S, t0, seen(t0 + 60 * S, t0)), None);
    }
}
