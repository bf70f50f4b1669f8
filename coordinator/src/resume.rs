//! Where a resumed run continues, as pure logic over the saved run state and the checkpoints
//! that verified (the I/O — verifying, setting corrupt ones aside — happens in `up`):
//!
//! - the newest verified checkpoint decides: a phase's end continues with the evaluation after
//!   it (or with the training phase after that, when the saved state had got there); a
//!   mid-phase checkpoint continues its own phase;
//! - when that is not where the saved state was (newer checkpoints were lost or corrupt), the
//!   run goes back to where its nets are, and says so;
//! - a run whose state says it trained but that has no verified checkpoint left is an error:
//!   never fresh nets in place of trained ones.

use crate::eval::EvalResult;
use crate::phase::{Phase, successor};
use serde::{Deserialize, Serialize};

/// Where a run is, written at every phase boundary so `--resume` can continue.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunStateFile {
    pub run_id: String,
    /// The phase to continue in.
    pub phase: String,
    /// Checkpoint the phase starts from (the last phase end).
    pub checkpoint: Option<String>,
    /// Evaluations so far, by phase name.
    pub evals: Vec<EvalResult>,
    /// Wall time spent in earlier sessions of this run.
    pub wall_seconds_before: f64,
}

/// A checkpoint that verified: where it is and what it holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Verified {
    pub path: String,
    /// The training phase it was written in.
    pub phase: Phase,
    /// Written at the phase's end (its budget spent), not mid-phase.
    pub complete: bool,
}

/// Where the run continues.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Continue {
    pub phase: Phase,
    /// The checkpoint that ended the last finished training phase (what evaluations read).
    pub phase_checkpoint: Option<String>,
    /// The checkpoint the learner starts from (`None`: fresh nets, only before any was written).
    pub resume_checkpoint: Option<String>,
    /// Set when the run does not continue where the saved state was, saying why.
    pub note: Option<String>,
}

/// Why a run cannot be resumed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ResumeError {
    #[error("the run is complete; there is nothing to resume")]
    Complete,
    #[error(
        "the run's state says it is in {phase}, but no checkpoint verifies ({corrupt} corrupt, set \
         aside): resuming would start from fresh nets instead of trained ones. Start a new run \
         (another --run-dir), or restore the checkpoints"
    )]
    NoCheckpoint { phase: Phase, corrupt: usize },
}

/// Decides where a run saved in `saved` (with `saved_checkpoint` as its phase checkpoint)
/// continues, given the checkpoints that verified, newest first, and how many were corrupt.
pub fn decide(
    saved: Phase,
    saved_checkpoint: Option<&str>,
    verified: &[Verified],
    corrupt: usize,
    n: usize,
) -> Result<Continue, ResumeError> {
    if saved == Phase::Done {
        return Err(ResumeError::Complete);
    }
    let Some(newest) = verified.first() else {
        if saved == Phase::Pretrain && saved_checkpoint.is_none() && corrupt == 0 {
            return Ok(Continue {
                phase: Phase::Pretrain,
                phase_checkpoint: None,
                resume_checkpoint: None,
                note: Some("no checkpoint had been written yet: pre-training starts over".into()),
            });
        }
        return Err(ResumeError::NoCheckpoint {
            phase: saved,
            corrupt,
        });
    };
    let (phase, phase_checkpoint) = if newest.complete {
        // The phase's end: its evaluation next — or the training phase after that evaluation,
        // when the saved state had already moved into it.
        let eval = successor(newest.phase, n);
        let after = successor(eval, n);
        let phase = if after.is_training() && saved == after {
            after
        } else {
            eval
        };
        (phase, Some(newest.path.clone()))
    } else {
        // Mid-phase: that phase again, from where it was; evaluations after it read the end of
        // the phase before, the newest of which is the phase checkpoint.
        let before = verified
            .iter()
            .find(|v| v.complete && v.phase.ordinal() < newest.phase.ordinal())
            .map(|v| v.path.clone());
        (newest.phase, before)
    };
    let note = (phase != saved).then(|| {
        if phase.ordinal() < saved.ordinal() {
            format!(
                "the run continues at {phase}, not at {saved}: the checkpoints after {} were \
                 lost",
                newest.path
            )
        } else {
            format!(
                "the run continues at {phase}: checkpoint {} had ended {} before the state was saved",
                newest.path, newest.phase
            )
        }
    });
    Ok(Continue {
        phase,
        phase_checkpoint,
        resume_checkpoint: Some(newest.path.clone()),
        note,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(path: &str, phase: Phase, complete: bool) -> Verified {
        Verified {
            path: path.into(),
            phase,
            complete,
        }
    }

    #[test]
    fn a_run_continues_where_its_newest_checkpoint_is() {
        let pre = v("1-pretrain", Phase::Pretrain, true);
        let mid = v("2-periodic", Phase::Adapt(2), false);
        // Mid-phase: the same phase, from the periodic checkpoint; evaluations read pretrain's.
        let c = decide(
            Phase::Adapt(2),
            Some("1-pretrain"),
            &[mid.clone(), pre.clone()],
            0,
            3,
        )
        .unwrap();
        assert_eq!(
            c,
            Continue {
                phase: Phase::Adapt(2),
                phase_checkpoint: Some("1-pretrain".into()),
                resume_checkpoint: Some("2-periodic".into()),
                note: None
            }
        );
        // The zero-shot evaluation was done: adaptation starts from pretrain's end.
        let only_pre = std::slice::from_ref(&pre);
        let c = decide(Phase::Adapt(2), Some("1-pretrain"), only_pre, 0, 3).unwrap();
        assert_eq!((c.phase, c.note), (Phase::Adapt(2), None));
        // Saved in the evaluation: it runs again.
        let c = decide(Phase::ZeroShotEval, Some("1-pretrain"), only_pre, 0, 3).unwrap();
        assert_eq!(
            (c.phase, c.phase_checkpoint.as_deref()),
            (Phase::ZeroShotEval, Some("1-pretrain"))
        );
        // Killed before the first checkpoint: pre-training starts over, and says so.
        let c = decide(Phase::Pretrain, None, &[], 0, 3).unwrap();
        assert_eq!((c.phase, c.resume_checkpoint), (Phase::Pretrain, None));
        assert!(c.note.unwrap().contains("starts over"));
    }

    #[test]
    fn a_phase_end_written_before_the_state_was_saved_moves_the_run_on() {
        let end = v("3-adapt[2]", Phase::Adapt(2), true);
        let c = decide(Phase::Adapt(2), Some("1-pretrain"), &[end], 0, 3).unwrap();
        assert_eq!(c.phase, Phase::Eval(2));
        assert_eq!(c.phase_checkpoint.as_deref(), Some("3-adapt[2]"));
        assert!(c.note.unwrap().contains("before the state was saved"));
        let last = v("5-adapt[3]", Phase::Adapt(3), true);
        assert_eq!(
            decide(Phase::Adapt(3), None, &[last], 0, 3).unwrap().phase,
            Phase::FinalEval
        );
    }

    #[test]
    fn lost_newer_checkpoints_send_the_run_back_and_say_so() {
        // eval[2] needs adapt[2]'s end; it was corrupt, the newest left is a periodic one of
        // adapt[2]: adaptation runs on from there.
        let pre = v("1-pretrain", Phase::Pretrain, true);
        let mid = v("2-periodic", Phase::Adapt(2), false);
        let c = decide(
            Phase::Eval(2),
            Some("4-adapt[2]"),
            &[mid, pre.clone()],
            1,
            3,
        )
        .unwrap();
        assert_eq!(c.phase, Phase::Adapt(2));
        assert_eq!(c.phase_checkpoint.as_deref(), Some("1-pretrain"));
        assert!(c.note.unwrap().contains("not at eval[2]"));
        // Only pretrain's end is left of a run in adapt[3]: the zero-shot evaluation again.
        let c = decide(Phase::Adapt(3), Some("6-adapt[2]"), &[pre], 2, 3).unwrap();
        assert_eq!(c.phase, Phase::ZeroShotEval);
    }

    #[test]
    fn trained_nets_are_never_replaced_by_fresh_ones() {
        assert_eq!(
            decide(Phase::Adapt(2), Some("1-pretrain"), &[], 1, 3),
            Err(ResumeError::NoCheckpoint {
                phase: Phase::Adapt(2),
                corrupt: 1
            })
        );
        // Pre-training with only corrupt checkpoints: they held trained nets, so no silent
        // start over either.
        let e = decide(Phase::Pretrain, None, &[], 2, 3).unwrap_err();
        assert!(e.to_string().contains("fresh nets"), "{e}");
        assert_eq!(
            decide(Phase::Done, None, &[], 0, 3),
            Err(ResumeError::Complete)
        );
    }
}
