//! How a live run stops, as pure logic: `step(stage, event) → (stage, action)`. The live loop
//! feeds it what it observes and carries out the actions; nothing here touches processes.
//!
//! ```text
//! Running ──asked──▶ Requested ──tick: nothing to save──────────────────▶ Draining ──▶ Done
//!    │                   └──tick: training──▶ Checkpointing ──written──▶ Draining
//!    └──the run finished────────────────────────────────────────────────▶ Draining
//! ```
//!
//! A stop the user asked for (the first Ctrl-C, `StopRun`) writes an `interrupted` checkpoint
//! when the learner is training, saves where the run is, and drains the children: the run is
//! resumable. An evaluation in flight is abandoned (a resume runs that evaluation again). A
//! second Ctrl-C never reaches this machine: its signal handler exits at once.

use std::time::{Duration, Instant};

/// Where the run is in stopping.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopStage {
    /// Not stopping.
    Running,
    /// A stop was asked for; the next tick decides whether a checkpoint comes first.
    Requested,
    /// The learner was asked for an `interrupted` checkpoint; actors are paused.
    Checkpointing,
    /// Actors were told to stop (since `since`); waiting for them to flush and leave.
    Draining { since: Instant, completed: bool },
    /// The learner was told to stop: the session is over (`completed`: the run reached `done`).
    Done { completed: bool },
}

/// What the live loop saw at a tick, as far as stopping needs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Observed {
    pub now: Instant,
    /// The current phase trains (an interrupted checkpoint is worth writing).
    pub training: bool,
    /// The learner reported the `interrupted` checkpoint written.
    pub interrupted_written: bool,
    /// No actor runs or is live any more.
    pub actors_gone: bool,
}

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopEvent {
    /// The user asked to stop (a first signal, `StopRun`).
    Asked,
    /// The phase machine finished the run at `now`.
    Finished { now: Instant },
    /// The periodic tick, with what was observed.
    Tick(Observed),
}

/// What the live loop must do now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopAction {
    /// Say that the run is stopping (and that a second Ctrl-C exits at once).
    Announce,
    /// Ask the learner for a checkpoint tagged `interrupted`.
    RequestCheckpoint,
    /// Save where the run is (`run_state.json`) and tell the actors to stop.
    SaveAndStopActors,
    /// Tell the actors to stop (the run's state is already saved).
    StopActors,
    /// Tell the learner to stop; the session ends.
    StopLearner,
}

/// The tag of the checkpoint a user's stop writes.
pub const INTERRUPTED: &str = "interrupted";

impl StopStage {
    /// Whether the run still goes on as usual: phases advance, evaluations count.
    pub fn running(self) -> bool {
        self == StopStage::Running
    }

    /// Whether the children are still supervised (killed when stalled, restarted when dead).
    pub fn supervising(self) -> bool {
        matches!(
            self,
            StopStage::Running | StopStage::Requested | StopStage::Checkpointing
        )
    }

    /// The session's outcome once it is over (`Some(completed)`), else `None`.
    pub fn outcome(self) -> Option<bool> {
        match self {
            StopStage::Done { completed } => Some(completed),
            _ => None,
        }
    }
}

/// The stop machine's transition function. `grace` bounds how long the drain waits for the
/// actors. Events that do not fit the stage change nothing.
pub fn step(
    stage: StopStage,
    event: StopEvent,
    grace: Duration,
) -> (StopStage, Option<StopAction>) {
    use StopAction as A;
    use StopStage as S;
    match (stage, event) {
        (S::Running, StopEvent::Asked) => (S::Requested, Some(A::Announce)),
        (S::Running, StopEvent::Finished { now }) => (
            S::Draining {
                since: now,
                completed: true,
            },
            Some(A::StopActors),
        ),
        (S::Requested | S::Checkpointing, StopEvent::Tick(o)) => {
            if !o.training || o.interrupted_written {
                (
                    S::Draining {
                        since: o.now,
                        completed: false,
                    },
                    Some(A::SaveAndStopActors),
                )
            } else if stage == S::Requested {
                (S::Checkpointing, Some(A::RequestCheckpoint))
            } else {
                (stage, None)
            }
        }
        (S::Draining { since, completed }, StopEvent::Tick(o)) => {
            if o.actors_gone || o.now.saturating_duration_since(since) > grace {
                (S::Done { completed }, Some(A::StopLearner))
            } else {
                (stage, None)
            }
        }
        _ => (stage, None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GRACE: Duration = Duration::from_secs(5);

    fn seen(now: Instant, training: bool, written: bool, gone: bool) -> StopEvent {
        StopEvent::Tick(Observed {
            now,
            training,
            interrupted_written: written,
            actors_gone: gone,
        })
    }

    /// Runs `events` from `Running`; returns the stages passed through and the actions.
    fn drive(events: &[StopEvent]) -> (Vec<StopStage>, Vec<StopAction>) {
        let mut stage = StopStage::Running;
        let (mut stages, mut actions) = (vec![stage], Vec::new());
        for &e in events {
            let (s, a) = step(stage, e, GRACE);
            if s != stage {
                stages.push(s);
            }
            actions.extend(a);
            stage = s;
        }
        (stages, actions)
    }

    #[test]
    fn a_stop_in_training_checkpoints_first_then_saves_and_drains() {
        let t0 = Instant::now();
        let (stages, actions) = drive(&[
            StopEvent::Asked,
            seen(t0, true, false, false),
            seen(t0, true, false, false),
            seen(t0 + Duration::from_secs(1), true, true, false),
            seen(t0 + Duration::from_secs(2), true, true, false),
            seen(t0 + Duration::from_secs(3), true, true, true),
        ]);
        assert_eq!(
            stages,
            [
                StopStage::Running,
                StopStage::Requested,
                StopStage::Checkpointing,
                StopStage::Draining {
                    since: t0 + Duration::from_secs(1),
                    completed: false
                },
                StopStage::Done { completed: false },
            ]
        );
        assert_eq!(
            actions,
            [
                StopAction::Announce,
                StopAction::RequestCheckpoint,
                StopAction::SaveAndStopActors,
                StopAction::StopLearner,
            ]
        );
    }

    /// In an evaluation (or any phase without training) there is nothing to checkpoint: the
    /// evaluation is abandoned and the run saved where it is, to be evaluated again on resume.
    #[test]
    fn a_stop_outside_training_saves_and_drains_at_once() {
        let t0 = Instant::now();
        let (stages, actions) = drive(&[StopEvent::Asked, seen(t0, false, false, false)]);
        assert_eq!(
            stages.last(),
            Some(&StopStage::Draining {
                since: t0,
                completed: false
            })
        );
        assert_eq!(
            actions,
            [StopAction::Announce, StopAction::SaveAndStopActors]
        );
    }

    #[test]
    fn the_drain_ends_when_the_actors_are_gone_or_after_the_grace() {
        let t0 = Instant::now();
        let draining = StopStage::Draining {
            since: t0,
            completed: true,
        };
        let later = |s| seen(t0 + Duration::from_secs(s), false, false, false);
        assert_eq!(step(draining, later(5), GRACE), (draining, None));
        assert_eq!(
            step(draining, later(6), GRACE),
            (
                StopStage::Done { completed: true },
                Some(StopAction::StopLearner)
            )
        );
        assert_eq!(
            step(draining, seen(t0, false, false, true), GRACE).0,
            StopStage::Done { completed: true }
        );
    }

    #[test]
    fn a_finished_run_drains_as_completed_and_later_asks_change_nothing() {
        let t0 = Instant::now();
        let (stages, actions) = drive(&[
            StopEvent::Finished { now: t0 },
            StopEvent::Asked,
            seen(t0, false, false, true),
            StopEvent::Asked,
        ]);
        assert_eq!(
            stages,
            [
                StopStage::Running,
                StopStage::Draining {
                    since: t0,
                    completed: true
                },
                StopStage::Done { completed: true },
            ]
        );
        assert_eq!(actions, [StopAction::StopActors, StopAction::StopLearner]);
        assert_eq!(StopStage::Done { completed: true }.outcome(), Some(true));
    }

    /// A second `StopRun` (or a signal after one) while stopping is not a second start of the
    /// sequence; ticks while running change nothing.
    #[test]
    fn repeated_asks_and_idle_ticks_are_ignored() {
        let t0 = Instant::now();
        assert_eq!(
            step(StopStage::Running, seen(t0, true, true, true), GRACE),
            (StopStage::Running, None)
        );
        for stage in [StopStage::Requested, StopStage::Checkpointing] {
            assert_eq!(step(stage, StopEvent::Asked, GRACE), (stage, None));
            assert_eq!(
                step(stage, StopEvent::Finished { now: t0 }, GRACE),
                (stage, None)
            );
            assert!(stage.supervising() && !stage.running());
        }
        let draining = StopStage::Draining {
            since: t0,
            completed: false,
        };
        assert!(!draining.supervising() && draining.outcome().is_none());
    }
}
