//! The run's phases and their names: `pretrain → zero_shot_eval → adapt[2] → eval[2] → … →
//! adapt[n] → final_eval → done`. The text form (logs, checkpoints, run-dir files, the
//! status's `phase_name`) and the proto form (`psqd.v1.Phase` with a level) are made and read
//! here and nowhere else.

use psqd_proto::v1 as pb;
use serde::{Deserialize, Serialize};
use std::fmt;

/// A phase of the run. `Adapt(k)` / `Eval(k)` carry the priority level `k ∈ 2..=n`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Phase {
    Pretrain,
    ZeroShotEval,
    Adapt(usize),
    Eval(usize),
    FinalEval,
    Done,
}

impl Phase {
    /// Position in the run's order, for "only moves forward" checks.
    pub fn ordinal(self) -> usize {
        match self {
            Phase::Pretrain => 0,
            Phase::ZeroShotEval => 1,
            Phase::Adapt(k) => 2 * k - 2,
            Phase::Eval(k) => 2 * k - 1,
            // Placed after every level; `usize::MAX / 2` keeps room for any n.
            Phase::FinalEval => usize::MAX / 2,
            Phase::Done => usize::MAX / 2 + 1,
        }
    }

    /// Whether the learner trains in this phase.
    pub fn is_training(self) -> bool {
        matches!(self, Phase::Pretrain | Phase::Adapt(_))
    }

    /// Whether the coordinator evaluates in this phase.
    pub fn is_eval(self) -> bool {
        matches!(
            self,
            Phase::ZeroShotEval | Phase::Eval(_) | Phase::FinalEval
        )
    }

    /// The priority level whose arbiter acts in this phase (1 = pre-training's own policies).
    pub fn level(self, n: usize) -> usize {
        match self {
            Phase::Pretrain => 1,
            Phase::Adapt(k) | Phase::Eval(k) => k,
            Phase::ZeroShotEval | Phase::FinalEval | Phase::Done => n,
        }
    }

    /// For an evaluation, the training phase whose checkpoint it evaluates: `pretrain` for the
    /// zero-shot agent, `adapt[k]` for the level-k one (`n` for the final evaluation).
    pub fn trained_before(self, n: usize) -> Option<Phase> {
        match self {
            Phase::ZeroShotEval => Some(Phase::Pretrain),
            Phase::Eval(k) => Some(Phase::Adapt(k)),
            Phase::FinalEval => Some(Phase::Adapt(n)),
            _ => None,
        }
    }

    /// The name used in logs, checkpoints and the status API (`adapt[2]`).
    pub fn name(self) -> String {
        self.to_string()
    }

    /// Parses [`name`](Self::name).
    pub fn parse(s: &str) -> Option<Phase> {
        let level = |prefix: &str| {
            s.strip_prefix(prefix)?
                .strip_suffix(']')?
                .parse::<usize>()
                .ok()
                .filter(|&k| k >= 2)
        };
        match s {
            "pretrain" => Some(Phase::Pretrain),
            "zero_shot_eval" => Some(Phase::ZeroShotEval),
            "final_eval" => Some(Phase::FinalEval),
            "done" => Some(Phase::Done),
            _ => level("adapt[")
                .map(Phase::Adapt)
                .or_else(|| level("eval[").map(Phase::Eval)),
        }
    }
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Phase::Pretrain => f.write_str("pretrain"),
            Phase::ZeroShotEval => f.write_str("zero_shot_eval"),
            Phase::Adapt(k) => write!(f, "adapt[{k}]"),
            Phase::Eval(k) => write!(f, "eval[{k}]"),
            Phase::FinalEval => f.write_str("final_eval"),
            Phase::Done => f.write_str("done"),
        }
    }
}

impl Phase {
    /// The proto form: the phase and its level (2..=n for `adapt`/`eval`, 0 otherwise).
    pub fn to_pb(self) -> (pb::Phase, u32) {
        match self {
            Phase::Pretrain => (pb::Phase::Pretrain, 0),
            Phase::ZeroShotEval => (pb::Phase::ZeroShotEval, 0),
            Phase::Adapt(k) => (pb::Phase::Adapt, k as u32),
            Phase::Eval(k) => (pb::Phase::Eval, k as u32),
            Phase::FinalEval => (pb::Phase::FinalEval, 0),
            Phase::Done => (pb::Phase::Done, 0),
        }
    }

    /// Reads the proto form back; `None` for `unspecified`, `starting`, `failed`, an unknown
    /// value, or a level below 2 for `adapt`/`eval`.
    pub fn from_pb(phase: i32, level: u32) -> Option<Phase> {
        let k = level as usize;
        match pb::Phase::try_from(phase).ok()? {
            pb::Phase::Pretrain => Some(Phase::Pretrain),
            pb::Phase::ZeroShotEval => Some(Phase::ZeroShotEval),
            pb::Phase::Adapt if k >= 2 => Some(Phase::Adapt(k)),
            pb::Phase::Eval if k >= 2 => Some(Phase::Eval(k)),
            pb::Phase::FinalEval => Some(Phase::FinalEval),
            pb::Phase::Done => Some(Phase::Done),
            _ => None,
        }
    }
}

/// The phase after `phase` in a run of `n` subtasks.
pub fn successor(phase: Phase, n: usize) -> Phase {
    match phase {
        Phase::Pretrain => Phase::ZeroShotEval,
        // One subtask is plain soft Q-learning: nothing to adapt.
        Phase::ZeroShotEval if n <= 1 => Phase::Done,
        Phase::ZeroShotEval => Phase::Adapt(2),
        Phase::Adapt(k) if k >= n => Phase::FinalEval,
        Phase::Adapt(k) => Phase::Eval(k),
        Phase::Eval(k) => Phase::Adapt(k + 1),
        Phase::FinalEval | Phase::Done => Phase::Done,
    }
}

/// The last evaluation of a run of `n` subtasks (`final_eval`, or `zero_shot_eval` for one).
pub fn last_eval(n: usize) -> Phase {
    if n <= 1 {
        Phase::ZeroShotEval
    } else {
        Phase::FinalEval
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn happy_path(n: usize) -> Vec<Phase> {
        let mut p = vec![Phase::Pretrain];
        while *p.last().unwrap() != Phase::Done {
            p.push(successor(*p.last().unwrap(), n));
        }
        p
    }

    #[test]
    fn names_round_trip() {
        for p in happy_path(5) {
            assert_eq!(Phase::parse(&p.name()), Some(p));
        }
        assert_eq!(Phase::parse("adapt[1]"), None, "level 1 is never adapted");
        assert_eq!(Phase::parse("adapt[x]"), None);
    }

    #[test]
    fn proto_forms_round_trip() {
        for n in 1..6 {
            for p in happy_path(n) {
                let (phase, level) = p.to_pb();
                assert_eq!(Phase::from_pb(phase as i32, level), Some(p));
            }
        }
        assert_eq!(Phase::from_pb(pb::Phase::Adapt as i32, 1), None);
        assert_eq!(Phase::from_pb(pb::Phase::Failed as i32, 0), None);
        assert_eq!(Phase::from_pb(99, 0), None);
        assert_eq!(last_eval(1).name(), "zero_shot_eval");
        assert_eq!(last_eval(3).name(), "final_eval");
    }
}
