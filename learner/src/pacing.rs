//! How many transitions the learner takes in next: the ingest half of the train loop, as pure
//! logic. The same contract holds over both transports, because what holds the actors is the
//! transport's bounded queue (a few batches per actor, see `psqd_transport`) and what fills it
//! is only what the learner declines to take:
//!
//! - **Ratio.** Every transition a training phase takes in buys `updates_per_env_step`
//!   gradient steps for each trained subtask; they are *owed* until spent. The learner asks
//!   the transport for no more than the owed steps leave room for ([`Pacer::room`]), so when
//!   training is the bottleneck the actors wait in the queue instead of outrunning it.
//! - **Budget.** A phase takes in at most its budget of transitions (the coordinator sends it
//!   with the phase); that count is the phase's `phase_env_steps`, so a phase ends on what
//!   training took in, not on what the actors produced.
//! - **Refused, not dropped.** Outside a training phase (evaluations, between phases), past
//!   the budget, and while a checkpoint waits for its owed steps, the learner takes nothing
//!   ([`Intake::Refuse`]): what actors send stays in the transport, at most the queue per
//!   actor, and the actors block. The next training phase takes it in and counts it (it is
//!   off-policy data like the rest of the replay).
//! - **Drain.** When the run stops, the learner takes everything, counted in no phase, so that
//!   every actor can close.
//! - **Nothing forgiven silently.** A phase's checkpoint is written once the steps its
//!   transitions bought are spent; the only steps never owed are those for the transitions a
//!   run takes before the replay holds one batch. (A learner killed mid-phase resumes from its
//!   last periodic checkpoint, which does not carry the steps then owed: about one read's
//!   worth, [`OWE_AT_MOST`].)

/// Owed gradient steps at which the learner stops taking in: it trains first.
pub const READ_BELOW: u64 = 64;

/// Owed gradient steps one read may bring the learner up to.
pub const OWE_AT_MOST: u64 = 256;

/// Transitions one read takes while the run drains.
pub const DRAIN_CHUNK: usize = 4096;

/// What the learner may take in now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Intake {
    /// A training phase with `budget_left` transitions still to take in (`None`: no budget).
    Train { budget_left: Option<u64> },
    /// Nothing: an evaluation, a spent budget, a checkpoint waiting for its owed steps.
    Refuse,
    /// Everything, counted in no phase: the actors are stopping.
    Drain,
}

impl Intake {
    /// The intake of a training phase with `budget` transitions (0: none), `taken` so far.
    pub fn train(budget: u64, taken: u64) -> Self {
        Intake::Train {
            budget_left: (budget > 0).then(|| budget.saturating_sub(taken)),
        }
    }
}

/// The gradient steps owed for what the learner took in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pacer {
    per_transition: u64,
    owed: u64,
}

impl Pacer {
    /// A pacer buying `updates_per_env_step` (≥ 1; 0 is taken as 1) steps per transition.
    pub fn new(updates_per_env_step: u32) -> Self {
        Self {
            per_transition: u64::from(updates_per_env_step.max(1)),
            owed: 0,
        }
    }

    /// Most transitions the next `recv` may return (0: do not read).
    pub fn room(&self, intake: Intake) -> usize {
        match intake {
            Intake::Refuse => 0,
            Intake::Drain => DRAIN_CHUNK,
            Intake::Train { budget_left } => {
                if self.owed >= READ_BELOW {
                    return 0;
                }
                // At least one transition, whatever the ratio, so training never stalls.
                let by_ratio = ((OWE_AT_MOST - self.owed) / self.per_transition).max(1);
                by_ratio.min(budget_left.unwrap_or(u64::MAX)) as usize
            }
        }
    }

    /// `n` transitions were taken in by a training phase.
    pub fn took(&mut self, n: usize) {
        self.owed += n as u64 * self.per_transition;
    }

    /// `steps` gradient steps (per trained subtask) were spent.
    pub fn spent(&mut self, steps: u64) {
        debug_assert!(steps <= self.owed, "spent {steps} of {} owed", self.owed);
        self.owed = self.owed.saturating_sub(steps);
    }

    /// Gradient steps still owed.
    pub fn owed(&self) -> u64 {
        self.owed
    }

    /// Clears the owed steps and returns how many there were (the caller says why).
    pub fn forgive(&mut self) -> u64 {
        std::mem::take(&mut self.owed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn refuses_while_owing_and_outside_training() {
        let mut p = Pacer::new(1);
        assert_eq!(p.room(Intake::Refuse), 0);
        assert_eq!(p.room(Intake::Drain), DRAIN_CHUNK);
        assert_eq!(p.room(Intake::train(0, 0)), OWE_AT_MOST as usize);
        p.took(200);
        assert_eq!(p.room(Intake::train(0, 200)), 0, "owes 200 ≥ {READ_BELOW}");
        p.spent(150);
        assert_eq!(p.room(Intake::train(0, 200)), (OWE_AT_MOST - 50) as usize);
    }

    #[test]
    fn never_reads_past_the_budget() {
        let p = Pacer::new(1);
        assert_eq!(p.room(Intake::train(1000, 990)), 10);
        assert_eq!(p.room(Intake::train(1000, 1000)), 0);
        assert_eq!(p.room(Intake::train(1000, 1200)), 0);
    }

    #[test]
    fn a_high_ratio_still_reads_one_transition_at_a_time() {
        let mut p = Pacer::new(1000);
        assert_eq!(p.room(Intake::train(0, 0)), 1);
        p.took(1);
        assert_eq!(p.owed(), 1000);
        assert_eq!(p.room(Intake::train(0, 1)), 0);
        assert_eq!(p.forgive(), 1000);
        assert_eq!(p.owed(), 0);
    }

    proptest! {
        /// Driven like the train loop (read what `room` allows, spend some), a phase never
        /// takes in more than its budget and never owes more than one read's worth above
        /// `OWE_AT_MOST`; spending everything owed gives exactly taken × ratio steps.
        #[test]
        fn budget_and_ratio_hold(
            ratio in 1u32..4,
            budget in 1u64..5000,
            arrivals in prop::collection::vec(0usize..600, 1..200),
            spend in prop::collection::vec(0u64..300, 1..200),
        ) {
            let mut p = Pacer::new(ratio);
            let (mut taken, mut steps) = (0u64, 0u64);
            for (i, &offered) in arrivals.iter().enumerate() {
                let room = p.room(Intake::train(budget, taken));
                let got = offered.min(room);
                p.took(got);
                taken += got as u64;
                prop_assert!(taken <= budget);
                prop_assert!(p.owed() < READ_BELOW + OWE_AT_MOST.max(u64::from(ratio)));
                let s = spend[i % spend.len()].min(p.owed());
                p.spent(s);
                steps += s;
            }
            steps += p.owed();
            p.spent(p.owed());
            prop_assert_eq!(steps, taken * u64::from(ratio));
        }
    }
}
