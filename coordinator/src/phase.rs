//! The run's phase machine (`docs/architecture.md`, "Run phases") as pure logic: `next(state, event) → (state, decision)`.
//! The coordinator feeds it events from the learner, the evaluator and the user, and carries
//! out the decisions; nothing here touches processes, files or the network.
//!
//! `pretrain → zero_shot_eval → adapt[2] → eval[2] → … → adapt[n] → final_eval → done`
//!
//! Every training phase ends in two steps: its budget is reached → the learner is asked for a
//! checkpoint tagged with the phase → once written, the next phase starts. Evaluations read
//! that checkpoint, so what is evaluated is exactly what was saved.

use psqd_run::Phase;
use psqd_run::phase::successor;
use serde::{Deserialize, Serialize};

/// Budgets that end the training phases.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PhaseBudgets {
    /// Number of subtasks `n` (1: plain soft Q-learning, pre-training and its evaluation).
    pub subtasks: usize,
    /// Environment steps of pre-training (all actors together).
    pub pretrain_env_steps: u64,
    /// Per level: environment steps of online adaptation, or gradient steps when offline.
    pub adapt_steps: u64,
    pub adapt_offline: bool,
}

/// Where the run is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunState {
    pub phase: Phase,
    /// The budget of the (training) phase is spent and its checkpoint was requested.
    pub awaiting_checkpoint: bool,
}

impl RunState {
    pub fn start() -> Self {
        Self {
            phase: Phase::Pretrain,
            awaiting_checkpoint: false,
        }
    }

    /// Where a resumed run continues after the checkpoint that ended `phase` was written.
    pub fn resume_after(phase: Phase, n: usize) -> Self {
        Self {
            phase: successor(phase, n),
            awaiting_checkpoint: false,
        }
    }
}

/// What happened.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// Progress of the current training phase, counted from the phase's start.
    Progress { env_steps: u64, updates: u64 },
    /// The learner wrote the checkpoint tagged with `phase`.
    CheckpointWritten { phase: Phase },
    /// The evaluation of `phase` finished.
    EvalFinished { phase: Phase },
}

/// What the coordinator must do now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decision {
    /// Keep going.
    Continue,
    /// Ask the learner for a checkpoint tagged with this (ending) phase; actors pause.
    Checkpoint(Phase),
    /// Start this phase (tell learner and actors, or run the evaluation).
    Enter(Phase),
    /// The run is complete.
    Finish,
}

/// The phase machine's transition function. Events that do not fit the state (a stale
/// checkpoint, an evaluation of another phase) change nothing.
pub fn next(state: RunState, event: &Event, budgets: &PhaseBudgets) -> (RunState, Decision) {
    let n = budgets.subtasks;
    let stay = (state, Decision::Continue);
    match (*event).clone() {
        Event::Progress { env_steps, updates } => {
            if !state.phase.is_training() || state.awaiting_checkpoint {
                return stay;
            }
            let spent = match state.phase {
                Phase::Pretrain => env_steps >= budgets.pretrain_env_steps,
                _ if budgets.adapt_offline => updates >= budgets.adapt_steps,
                _ => env_steps >= budgets.adapt_steps,
            };
            if spent {
                (
                    RunState {
                        awaiting_checkpoint: true,
                        ..state
                    },
                    Decision::Checkpoint(state.phase),
                )
            } else {
                stay
            }
        }
        Event::CheckpointWritten { phase } => {
            if !state.awaiting_checkpoint || phase != state.phase {
                return stay;
            }
            let to = successor(phase, n);
            (
                RunState {
                    phase: to,
                    awaiting_checkpoint: false,
                },
                Decision::Enter(to),
            )
        }
        Event::EvalFinished { phase } => {
            if !state.phase.is_eval() || phase != state.phase {
                return stay;
            }
            let to = successor(phase, n);
            let decision = if to == Phase::Done {
                Decision::Finish
            } else {
                Decision::Enter(to)
            };
            (
                RunState {
                    phase: to,
                    awaiting_checkpoint: false,
                },
                decision,
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn budgets(n: usize) -> PhaseBudgets {
        PhaseBudgets {
            subtasks: n,
            pretrain_env_steps: 100,
            adapt_steps: 50,
            adapt_offline: false,
        }
    }

    /// Drives a run to the end with the events a healthy run produces; returns the phases.
    fn happy_path(n: usize) -> Vec<Phase> {
        let b = budgets(n);
        let mut s = RunState::start();
        let mut phases = vec![s.phase];
        for _ in 0..100 {
            let event = if s.phase.is_training() {
                if s.awaiting_checkpoint {
                    Event::CheckpointWritten { phase: s.phase }
                } else {
                    Event::Progress {
                        env_steps: 1000,
                        updates: 1000,
                    }
                }
            } else {
                Event::EvalFinished { phase: s.phase }
            };
            let (ns, d) = next(s, &event, &b);
            if ns.phase != s.phase {
                phases.push(ns.phase);
            }
            s = ns;
            if d == Decision::Finish {
                break;
            }
        }
        phases
    }

    #[test]
    fn three_subtasks_run_through_the_documented_order() {
        let names: Vec<String> = happy_path(3).into_iter().map(Phase::name).collect();
        assert_eq!(
            names,
            [
                "pretrain",
                "zero_shot_eval",
                "adapt[2]",
                "eval[2]",
                "adapt[3]",
                "final_eval",
                "done"
            ]
        );
        let names: Vec<String> = happy_path(2).into_iter().map(Phase::name).collect();
        assert_eq!(
            names,
            [
                "pretrain",
                "zero_shot_eval",
                "adapt[2]",
                "final_eval",
                "done"
            ]
        );
        // One subtask: soft Q-learning alone, evaluated once.
        let names: Vec<String> = happy_path(1).into_iter().map(Phase::name).collect();
        assert_eq!(names, ["pretrain", "zero_shot_eval", "done"]);
        assert_eq!(psqd_run::phase::last_eval(1), Phase::ZeroShotEval);
        assert_eq!(psqd_run::phase::last_eval(3), Phase::FinalEval);
    }

    #[test]
    fn budgets_end_phases_by_env_steps_or_gradient_steps() {
        let mut b = budgets(3);
        let s = RunState::start();
        let (s1, d) = next(
            s,
            &Event::Progress {
                env_steps: 99,
                updates: 10_000,
            },
            &b,
        );
        assert_eq!((s1, d), (s, Decision::Continue));
        let (s1, d) = next(
            s,
            &Event::Progress {
                env_steps: 100,
                updates: 0,
            },
            &b,
        );
        assert_eq!(d, Decision::Checkpoint(Phase::Pretrain));
        assert!(s1.awaiting_checkpoint);
        b.adapt_offline = true;
        let adapt = RunState {
            phase: Phase::Adapt(2),
            awaiting_checkpoint: false,
        };
        assert_eq!(
            next(
                adapt,
                &Event::Progress {
                    env_steps: 1_000,
                    updates: 49
                },
                &b
            )
            .1,
            Decision::Continue
        );
        assert_eq!(
            next(
                adapt,
                &Event::Progress {
                    env_steps: 0,
                    updates: 50
                },
                &b
            )
            .1,
            Decision::Checkpoint(Phase::Adapt(2))
        );
    }

    #[test]
    fn resume_lands_after_the_checkpointed_phase() {
        assert_eq!(
            RunState::resume_after(Phase::Pretrain, 3).phase,
            Phase::ZeroShotEval
        );
        assert_eq!(
            RunState::resume_after(Phase::Adapt(2), 3).phase,
            Phase::Eval(2)
        );
        assert_eq!(
            RunState::resume_after(Phase::Adapt(3), 3).phase,
            Phase::FinalEval
        );
    }

    fn arb_event() -> impl Strategy<Value = Event> {
        let phase = prop_oneof![
            Just(Phase::Pretrain),
            Just(Phase::ZeroShotEval),
            (2usize..6).prop_map(Phase::Adapt),
            (2usize..6).prop_map(Phase::Eval),
            Just(Phase::FinalEval),
        ];
        prop_oneof![
            (0u64..300, 0u64..300).prop_map(|(e, u)| Event::Progress {
                env_steps: e,
                updates: u
            }),
            phase
                .clone()
                .prop_map(|p| Event::CheckpointWritten { phase: p }),
            phase.prop_map(|p| Event::EvalFinished { phase: p }),
        ]
    }

    proptest! {
        /// Whatever arrives, in whatever order: phases only move forward, one step at a time,
        /// adaptation goes strictly up the priority order, and every training phase is left only
        /// through its own checkpoint.
        #[test]
        fn phases_only_move_forward_in_priority_order(
            n in 2usize..6,
            events in proptest::collection::vec(arb_event(), 0..200),
        ) {
            let b = budgets(n);
            let mut s = RunState::start();
            let mut adapted = Vec::new();
            for e in &events {
                let (ns, d) = next(s, e, &b);
                prop_assert!(ns.phase.ordinal() >= s.phase.ordinal());
                if ns.phase != s.phase {
                    prop_assert_eq!(ns.phase, successor(s.phase, n));
                    if s.phase.is_training() {
                        prop_assert!(s.awaiting_checkpoint);
                        prop_assert_eq!(e, &Event::CheckpointWritten { phase: s.phase });
                    }
                    if let Phase::Adapt(k) = ns.phase {
                        prop_assert!(k <= n);
                        adapted.push(k);
                    }
                    prop_assert!(matches!(d, Decision::Enter(p) if p == ns.phase) || (d == Decision::Finish && ns.phase == Phase::Done));
                }
                s = ns;
            }
            let expected: Vec<usize> = (2..2 + adapted.len()).collect();
            prop_assert_eq!(adapted, expected);
        }

        #[test]
        fn resume_after_any_phase_is_its_successor(n in 2usize..6, k in 2usize..6) {
            let k = k.min(n);
            for p in [Phase::Pretrain, Phase::Adapt(k)] {
                let r = RunState::resume_after(p, n);
                prop_assert_eq!(r.phase, successor(p, n));
                prop_assert!(r.phase.ordinal() > p.ordinal());
            }
        }
    }
}
