//! Whether a child is alive *and working*, as pure logic over what the coordinator observed,
//! so the rules are tested without processes.
//!
//! Every heartbeat carries the pass counter of the child's own loop (the learner's training
//! loop, an actor's acting loop), and the hub notes when it last moved. A child whose counter
//! stood still — or that sent nothing at all, like a stopped process — for longer than the
//! timeout is stalled, even if a heartbeat thread of its own still answers. Actors wait on the
//! learner (a full queue blocks their sends), so an actor is judged only over time in which the
//! learner itself was healthy; a process that has not reported yet gets a start-up allowance.

use std::time::{Duration, Instant};

/// The stall rules of one run, and what it has seen of the learner's health.
#[derive(Debug, Clone)]
pub struct Watch {
    timeout: Duration,
    startup: Duration,
    /// Since when the learner has been making progress without a break (`None`: it is not).
    learner_ok_since: Option<Instant>,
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

    /// How long the process has shown nothing since `since` at the latest, and the limit
    /// that applies (the timeout once it reported, the start-up allowance before).
    fn silence(
        &self,
        now: Instant,
        spawned: Instant,
        progress_at: Option<Instant>,
        since: Instant,
    ) -> (Duration, Duration) {
        let (from, limit) = match progress_at {
            Some(t) => (t, self.timeout),
            None => (spawned, self.startup),
        };
        (now.saturating_duration_since(from.max(since)), limit)
    }

    /// Judges the learner process started at `spawned`, whose counter last moved at
    /// `progress_at` (`None`: not yet, it is starting). Returns how long it has been stalled
    /// when that is past the limit.
    pub fn judge_learner(
        &mut self,
        now: Instant,
        spawned: Instant,
        progress_at: Option<Instant>,
    ) -> Option<Duration> {
        let (silent, limit) = self.silence(now, spawned, progress_at, spawned);
        let healthy = progress_at.is_some() && silent < self.timeout / 2;
        if !healthy {
            self.learner_ok_since = None;
        } else if self.learner_ok_since.is_none() {
            self.learner_ok_since = Some(now);
        }
        (silent > limit).then_some(silent)
    }

    /// No learner process runs (it died and waits for its restart).
    pub fn learner_gone(&mut self) {
        self.learner_ok_since = None;
    }

    /// Judges an actor process like [`judge_learner`](Self::judge_learner), counting only
    /// the time since the learner became healthy; never while it is not.
    pub fn judge_actor(
        &self,
        now: Instant,
        spawned: Instant,
        progress_at: Option<Instant>,
    ) -> Option<Duration> {
        let ok_since = self.learner_ok_since?;
        let (silent, limit) = self.silence(now, spawned, progress_at, ok_since);
        (silent > limit).then_some(silent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: Duration = Duration::from_secs(1);

    #[test]
    fn a_learner_whose_counter_stands_still_is_stalled_after_the_timeout() {
        let t0 = Instant::now();
        let mut w = Watch::new(4 * S);
        // Heartbeats keep coming, but the counter last moved at t0 + 1 s.
        assert_eq!(w.judge_learner(t0 + 2 * S, t0, Some(t0 + S)), None);
        assert_eq!(
            w.judge_learner(t0 + 5 * S, t0, Some(t0 + S)),
            None,
            "exactly the timeout"
        );
        assert_eq!(w.judge_learner(t0 + 6 * S, t0, Some(t0 + S)), Some(5 * S));
        // Not moved yet (starting: registering, loading its checkpoint): the start-up
        // allowance (30 s) applies instead.
        assert_eq!(w.judge_learner(t0 + 20 * S, t0, None), None);
        assert_eq!(w.judge_learner(t0 + 31 * S, t0, None), Some(31 * S));
    }

    #[test]
    fn actors_are_judged_only_while_the_learner_is_healthy() {
        let t0 = Instant::now();
        let mut w = Watch::new(4 * S);
        // An actor stuck since t0 + 1 s while the learner is stopped too (it blocks on the
        // learner's full queue): not its fault.
        assert_eq!(w.judge_learner(t0 + 3 * S, t0, Some(t0 + S)), None);
        assert_eq!(w.judge_actor(t0 + 9 * S, t0, Some(t0 + S)), None);
        // The learner was restarted and makes progress from t0 + 10 s on: the actor's clock
        // starts then, and runs out 4 s later if it still does not move.
        w.learner_gone();
        assert_eq!(
            w.judge_learner(t0 + 10 * S, t0 + 9 * S, Some(t0 + 10 * S)),
            None
        );
        assert_eq!(w.judge_actor(t0 + 12 * S, t0, Some(t0 + S)), None);
        assert_eq!(
            w.judge_learner(t0 + 15 * S, t0 + 9 * S, Some(t0 + 15 * S)),
            None
        );
        assert_eq!(w.judge_actor(t0 + 15 * S, t0, Some(t0 + S)), Some(5 * S));
        // An actor that moves is fine.
        assert_eq!(w.judge_actor(t0 + 15 * S, t0, Some(t0 + 14 * S)), None);
    }

    #[test]
    fn a_silent_learner_is_not_healthy() {
        let t0 = Instant::now();
        let mut w = Watch::new(4 * S);
        assert_eq!(w.judge_learner(t0 + S, t0, Some(t0 + S)), None);
        assert!(w.learner_ok_since.is_some());
        // Half the timeout without progress: actors are no longer judged.
        assert_eq!(w.judge_learner(t0 + 3 * S + S / 2, t0, Some(t0 + S)), None);
        assert!(w.learner_ok_since.is_none());
        assert_eq!(w.judge_actor(t0 + 60 * S, t0, None), None);
    }
}
