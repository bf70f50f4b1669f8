//! The task as data: which reward component each subtask learns from (or which weighted sum of
//! components), and what counts as a constraint's violation and as a subtask's goal, so that evaluation counts violations and
//! successes for any environment. Pure logic: the actors and evaluation apply it to each step.

use serde::{Deserialize, Serialize};

/// A test of one step, on the subtask's own reward or on a named signal of the environment:
/// `{ reward_below = -5.0 }`, `{ reward_above = -0.5 }`, `{ signal = "cost", above = 0.0 }` or
/// `{ signal = "x", below = 1.0 }`. Comparisons are strict.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Condition {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward_below: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward_above: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signal: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub above: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub below: Option<f32>,
}

/// A [`Condition`] resolved against the environment: what to compare, and with what.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Test {
    RewardBelow(f32),
    RewardAbove(f32),
    SignalAbove { signal: usize, threshold: f32 },
    SignalBelow { signal: usize, threshold: f32 },
}

impl Condition {
    /// The test this condition means, with `signal_index` naming the environment's signals;
    /// `Err` says what is wrong with it.
    pub fn resolve(&self, signal_index: impl Fn(&str) -> Option<usize>) -> Result<Test, String> {
        let finite = |v: f32| {
            if v.is_finite() {
                Ok(v)
            } else {
                Err(format!("{v} must be finite"))
            }
        };
        match (
            self.reward_below,
            self.reward_above,
            &self.signal,
            self.above,
            self.below,
        ) {
            (Some(t), None, None, None, None) => Ok(Test::RewardBelow(finite(t)?)),
            (None, Some(t), None, None, None) => Ok(Test::RewardAbove(finite(t)?)),
            (None, None, Some(name), above, below) => {
                let signal = signal_index(name)
                    .ok_or_else(|| format!("signal {name:?} is not one the environment sends"))?;
                match (above, below) {
                    (Some(t), None) => Ok(Test::SignalAbove {
                        signal,
                        threshold: finite(t)?,
                    }),
                    (None, Some(t)) => Ok(Test::SignalBelow {
                        signal,
                        threshold: finite(t)?,
                    }),
                    _ => Err(format!(
                        "give signal {name:?} one of above = x or below = x"
                    )),
                }
            }
            _ => Err("write one of { reward_below = x }, { reward_above = x }, \
                 { signal = \"name\", above = x } or { signal = \"name\", below = x }"
                .into()),
        }
    }
}

impl Test {
    /// Whether a step whose subtask reward is `reward` and whose signals are `signals` passes.
    #[inline]
    pub fn holds(self, reward: f32, signals: &[f32]) -> bool {
        match self {
            Test::RewardBelow(t) => reward < t,
            Test::RewardAbove(t) => reward > t,
            Test::SignalAbove { signal, threshold } => signals[signal] > threshold,
            Test::SignalBelow { signal, threshold } => signals[signal] < threshold,
        }
    }
}

/// What a subtask learns from: one component of the environment's reward vector, or a weighted
/// sum of several (the weighted-sum baseline's scalarised task). Its step is terminal when the
/// step is terminal for any component it weighs.
#[derive(Debug, Clone, PartialEq)]
pub struct Reward {
    /// `(component, weight)`, never empty; one component is weighed 1.
    terms: Vec<(usize, f32)>,
}

impl Reward {
    /// Component `index` as it is.
    pub fn component(index: usize) -> Self {
        Self {
            terms: vec![(index, 1.0)],
        }
    }

    /// `Σ weight · rewards[component]` over `terms`; `Err` if it is empty, names a component
    /// twice, or has a weight that is not finite or is zero (leave such a component out).
    pub fn weighted(terms: Vec<(usize, f32)>) -> Result<Self, String> {
        if terms.is_empty() {
            return Err("a weighted reward needs at least one component".into());
        }
        for (k, &(c, w)) in terms.iter().enumerate() {
            if !(w.is_finite() && w != 0.0) {
                return Err(format!(
                    "weight {w} of component {c} must be finite and ≠ 0"
                ));
            }
            if terms[..k].iter().any(|&(o, _)| o == c) {
                return Err(format!("component {c} is weighed twice"));
            }
        }
        Ok(Self { terms })
    }

    /// The component it is, when it is one component as it is.
    pub fn single(&self) -> Option<usize> {
        match self.terms[..] {
            [(c, 1.0)] => Some(c),
            _ => None,
        }
    }

    /// `(component, weight)` of every component it weighs.
    pub fn terms(&self) -> &[(usize, f32)] {
        &self.terms
    }

    /// Its value on a step whose reward vector is `rewards`. One component weighed 1 is that
    /// component exactly; a sum adds in the order the terms were given.
    #[inline]
    pub fn of(&self, rewards: &[f32]) -> f32 {
        if let [(c, w)] = self.terms[..]
            && w == 1.0
        {
            return rewards[c];
        }
        self.terms.iter().map(|&(c, w)| w * rewards[c]).sum()
    }

    /// Whether a step whose terminals are `terminals` is terminal for it.
    #[inline]
    pub fn terminal(&self, terminals: &[bool]) -> bool {
        self.terms.iter().any(|&(c, _)| terminals[c])
    }
}

/// The run's subtasks as the environment sees them, in priority order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Task {
    /// For each subtask, what it learns from the environment's reward vector.
    pub rewards: Vec<Reward>,
    /// For each subtask, what counts as its violation (constraints only).
    pub violation: Vec<Option<Test>>,
    /// For each subtask, what counts as reaching its goal.
    pub goal: Vec<Option<Test>>,
}

impl Task {
    /// Whether a step violates the task: any constraint's violation test holds on it; with no
    /// test written, the environment's own verdict (the built-in environments' obstacle and
    /// zone).
    pub fn violation(&self, env_rewards: &[f32], signals: &[f32], env_violation: bool) -> bool {
        if self.violation.iter().all(Option::is_none) {
            return env_violation;
        }
        self.violation
            .iter()
            .zip(&self.rewards)
            .any(|(t, r)| t.is_some_and(|t| t.holds(r.of(env_rewards), signals)))
    }

    /// Whether the last step of an episode reached what the agent over the first `level`
    /// subtasks is after: every goal among them holds on it; with no goal written among them,
    /// the environment's own verdict.
    pub fn success(
        &self,
        level: usize,
        env_rewards: &[f32],
        signals: &[f32],
        env_success: bool,
    ) -> bool {
        let goals = self.goal.iter().zip(&self.rewards).take(level);
        if goals.clone().all(|(g, _)| g.is_none()) {
            return env_success;
        }
        goals
            .filter_map(|(g, r)| g.map(|g| (g, r)))
            .all(|(g, r)| g.holds(r.of(env_rewards), signals))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signals(name: &str) -> Option<usize> {
        ["cost", "speed"].iter().position(|s| *s == name)
    }

    #[test]
    fn conditions_resolve_to_tests_or_say_what_is_wrong() {
        let c = |s: &str| toml::from_str::<Condition>(s).unwrap().resolve(signals);
        assert_eq!(c("reward_below = -5.0"), Ok(Test::RewardBelow(-5.0)));
        assert_eq!(c("reward_above = -0.5"), Ok(Test::RewardAbove(-0.5)));
        assert_eq!(
            c("signal = \"speed\"\nbelow = 2.0"),
            Ok(Test::SignalBelow {
                signal: 1,
                threshold: 2.0
            })
        );
        assert!(
            c("signal = \"heat\"\nabove = 0.0")
                .unwrap_err()
                .contains("\"heat\"")
        );
        assert!(c("signal = \"cost\"").unwrap_err().contains("one of above"));
        assert!(
            c("reward_below = 1.0\nreward_above = 0.0")
                .unwrap_err()
                .contains("one of")
        );
        assert!(c("reward_below = inf").unwrap_err().contains("finite"));
        assert!(toml::from_str::<Condition>("reward_under = 1.0").is_err());
    }

    #[test]
    fn tests_compare_strictly() {
        assert!(Test::RewardBelow(-5.0).holds(-5.1, &[]));
        assert!(!Test::RewardBelow(-5.0).holds(-5.0, &[]));
        assert!(Test::RewardAbove(-0.5).holds(0.0, &[]));
        let s = Test::SignalAbove {
            signal: 1,
            threshold: 0.0,
        };
        assert!(s.holds(-100.0, &[0.0, 0.5]) && !s.holds(0.0, &[9.0, 0.0]));
    }

    /// A task of three subtasks learning from components 2, 0 and 1 of the env's rewards.
    fn task() -> Task {
        Task {
            rewards: [2, 0, 1].map(Reward::component).to_vec(),
            violation: vec![Some(Test::RewardBelow(-5.0)), None, None],
            goal: vec![
                None,
                Some(Test::RewardAbove(-0.5)),
                Some(Test::RewardAbove(-0.5)),
            ],
        }
    }

    #[test]
    fn a_violation_is_a_constraint_test_holding_else_the_envs_verdict() {
        let t = task();
        // Component 2 is the constraint's reward.
        assert!(t.violation(&[0.0, 0.0, -10.0], &[], false));
        assert!(!t.violation(&[-10.0, -10.0, -1.0], &[], true));
        let untested = Task {
            violation: vec![None; 3],
            ..task()
        };
        assert!(untested.violation(&[0.0; 3], &[], true));
        assert!(!untested.violation(&[-99.0; 3], &[], false));
    }

    #[test]
    fn success_needs_every_goal_of_the_levels_acting() {
        let t = task();
        // Level 1 has no goal: the env's verdict.
        assert!(t.success(1, &[-1.0, -1.0, 0.0], &[], true));
        assert!(!t.success(1, &[-1.0, -1.0, 0.0], &[], false));
        // Level 2: subtask 1 (component 0) at its goal.
        assert!(t.success(2, &[0.0, -1.0, 0.0], &[], false));
        assert!(!t.success(2, &[-1.0, 0.0, 0.0], &[], true));
        // Level 3: both goals.
        assert!(!t.success(3, &[0.0, -1.0, 0.0], &[], true));
        assert!(t.success(3, &[0.0, 0.0, -3.0], &[], false));
    }

    #[test]
    fn a_weighted_reward_sums_its_components_and_ends_with_any_of_them() {
        let r = Reward::weighted(vec![(0, 4.0), (2, 0.5)]).unwrap();
        // 4 · (−11) + 0.5 · (−1) by hand.
        assert_eq!(r.of(&[-11.0, 7.0, -1.0]), -44.5);
        assert!(r.terminal(&[true, false, false]) && r.terminal(&[false, false, true]));
        assert!(!r.terminal(&[false, true, false]));
        assert_eq!(r.single(), None);
        // One component weighed 1 is that component, bit for bit (−0.0 stays −0.0).
        let one = Reward::component(1);
        assert_eq!(one.single(), Some(1));
        assert_eq!(one.of(&[0.0, -0.0]).to_bits(), (-0.0f32).to_bits());
        assert_eq!(Reward::weighted(vec![(1, 1.0)]).unwrap(), one);
        for (bad, says) in [
            (vec![], "at least one"),
            (vec![(0, 1.0), (0, 2.0)], "twice"),
            (vec![(0, 0.0)], "≠ 0"),
            (vec![(0, f32::NAN)], "finite"),
        ] {
            let err = Reward::weighted(bad.clone()).unwrap_err();
            assert!(err.contains(says), "{bad:?}: {err}");
        }
    }

    #[test]
    fn tests_read_a_weighted_subtasks_sum() {
        let t = Task {
            rewards: vec![Reward::weighted(vec![(0, 2.0), (1, 1.0)]).unwrap()],
            violation: vec![Some(Test::RewardBelow(-5.0))],
            goal: vec![None],
        };
        // 2 · (−2) + (−1) = −5 is not below −5; 2 · (−2) + (−1.5) is.
        assert!(!t.violation(&[-2.0, -1.0], &[], false));
        assert!(t.violation(&[-2.0, -1.5], &[], false));
    }
}
