//! `[[subtasks]]`: the task's subtasks in priority order, each with its slack and its own
//! learner settings.

use super::learner::{SubtaskSettings, ValueEstimator};
use super::{ConfigError, invalid};
use crate::task::{Condition, Reward, Task};
use psqd_core::EnvSpec;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A component of the environment's reward vector, by name or by index, or a weighted sum of
/// components by name (`{ obstacle = 4.0, top_reach = 1.0 }`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RewardRef {
    Index(usize),
    Name(String),
    Weighted(BTreeMap<String, f32>),
}

/// One subtask of the task, in priority order (the first is the most important).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubtaskConfig {
    /// The subtask's name; it is also the reward component it learns from unless `reward`
    /// names another (`actor env-info` lists a built-in environment's components).
    pub name: String,
    /// The reward component this subtask learns from, by name or by index, or a weighted sum
    /// of components, e.g. `{ obstacle = 4.0, top_reach = 1.0 }`, terminal where any of them
    /// is (absent: `name`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward: Option<RewardRef>,
    /// What counts as this constraint's violation in evaluation and the status, e.g.
    /// `{ reward_below = -5.0 }` or `{ signal = "cost", above = 0.0 }` (absent: the
    /// environment's own verdict; a served environment has none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub violation: Option<Condition>,
    /// What counts as reaching this subtask's goal at an episode's last step, e.g.
    /// `{ reward_above = -0.5 }`: evaluation's success of an agent is every goal of its levels
    /// reached (absent everywhere: the environment's own verdict).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<Condition>,
    /// Slack ε of this subtask as a constraint; required for all but the last subtask.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epsilon: Option<f32>,
    /// Slack of this constraint while the levels below it adapt, in place of `epsilon` (absent:
    /// `epsilon`): the learner filters the retained replay and backs the adapted level's value
    /// up under it, and the actors' arbiter acts under it. The agent is `epsilon`'s: every
    /// evaluation, the exported policies and the report use it. Wider than `epsilon`, it lets
    /// the adapted level learn paths along the constraint's edge that the agent then keeps
    /// further from (`docs/algorithm.md`, "Adapting under a wider slack").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapt_epsilon: Option<f32>,
    /// The value estimator of this subtask's TD target, replacing `learner.value_estimator`
    /// for it (`docs/algorithm.md`, "The value estimator").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_estimator: Option<ValueEstimator>,
    /// The reward scale (inverse temperature) of this subtask's TD target, replacing
    /// `learner.reward_scale` for it; its `epsilon` is in the units of the scaled Q.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward_scale: Option<f32>,
}

impl SubtaskConfig {
    /// What the learner takes of this subtask.
    pub fn settings(&self) -> SubtaskSettings {
        SubtaskSettings {
            epsilon: self.epsilon,
            adapt_epsilon: self.adapt_epsilon,
            value_estimator: self.value_estimator,
            reward_scale: self.reward_scale,
        }
    }
}

/// Checks the list against the environment (its reward components are `env.subtasks`, its
/// signals `signals`) and returns the task: for each subtask its index in the environment's
/// reward vector, its violation and its goal. One subtask is a plain soft Q-learning run (the
/// baselines train such runs); every subtask but the last is a constraint and needs an
/// `epsilon`.
pub(super) fn validate(
    subtasks: &[SubtaskConfig],
    env: &EnvSpec,
    signals: &[String],
) -> Result<Task, ConfigError> {
    if subtasks.is_empty() {
        return Err(invalid(
            "subtasks",
            "need at least 1 subtask (in priority order), got none",
        ));
    }
    let mut task = Task::default();
    for (i, s) in subtasks.iter().enumerate() {
        let component = |key: String, name: &str| {
            env.subtask_index(name).ok_or_else(|| {
                invalid(
                    key,
                    format!(
                        "{name:?} is not a reward component of {} (it has {:?})",
                        env.name, env.subtasks
                    ),
                )
            })
        };
        let key = format!("subtasks[{i}].reward");
        let reward = match &s.reward {
            None => Reward::component(env.subtask_index(&s.name).ok_or_else(|| {
                invalid(
                    format!("subtasks[{i}].name"),
                    format!(
                        "{:?} is not a reward component of {} (it has {:?}); name one, or \
                         set subtasks[{i}].reward",
                        s.name, env.name, env.subtasks
                    ),
                )
            })?),
            Some(RewardRef::Name(r)) => Reward::component(component(key.clone(), r)?),
            Some(RewardRef::Index(r)) if *r < env.subtasks.len() => Reward::component(*r),
            Some(RewardRef::Index(r)) => {
                return Err(invalid(
                    key,
                    format!(
                        "{r} is beyond the reward vector of {}: it has {} components {:?}",
                        env.name,
                        env.subtasks.len(),
                        env.subtasks
                    ),
                ));
            }
            Some(RewardRef::Weighted(weights)) => {
                let terms = weights
                    .iter()
                    .map(|(name, &w)| Ok((component(format!("{key}.{name}"), name)?, w)))
                    .collect::<Result<Vec<_>, ConfigError>>()?;
                Reward::weighted(terms).map_err(|m| invalid(key.clone(), m))?
            }
        };
        if task.rewards.contains(&reward) {
            let what = match reward.single() {
                Some(c) => format!("reward component {:?}", env.subtasks[c]),
                None => "this weighted reward".into(),
            };
            let key = if s.reward.is_some() {
                key
            } else {
                format!("subtasks[{i}].name")
            };
            return Err(invalid(key, format!("{what} is learnt twice")));
        }
        if subtasks[..i].iter().any(|o| o.name == s.name) {
            return Err(invalid(
                format!("subtasks[{i}].name"),
                format!("{:?} is listed twice", s.name),
            ));
        }
        task.rewards.push(reward);
        let signal_index = |n: &str| signals.iter().position(|s| s == n);
        let resolve = |c: &Option<Condition>, k: &str| {
            c.as_ref()
                .map(|c| c.resolve(signal_index))
                .transpose()
                .map_err(|m| invalid(format!("subtasks[{i}].{k}"), m))
        };
        if s.violation.is_some() && s.epsilon.is_none() {
            return Err(invalid(
                format!("subtasks[{i}].violation"),
                "only a constraint (a subtask with an epsilon) has violations",
            ));
        }
        task.violation.push(resolve(&s.violation, "violation")?);
        task.goal.push(resolve(&s.goal, "goal")?);
        let last = i + 1 == subtasks.len();
        match (s.epsilon, last) {
            (None, false) => {
                return Err(invalid(
                    format!("subtasks[{i}].epsilon"),
                    "required for every subtask but the last",
                ));
            }
            (Some(_), true) => {
                return Err(invalid(
                    format!("subtasks[{i}].epsilon"),
                    "the last subtask is not a constraint; remove its epsilon",
                ));
            }
            (Some(e), false) if !(e.is_finite() && e >= 0.0) => {
                return Err(invalid(
                    format!("subtasks[{i}].epsilon"),
                    format!("{e} must be finite and ≥ 0"),
                ));
            }
            _ => {}
        }
        if let Some(e) = s.adapt_epsilon {
            let key = format!("subtasks[{i}].adapt_epsilon");
            if s.epsilon.is_none() {
                return Err(invalid(
                    key,
                    "only a constraint (a subtask with an epsilon) adapts under a slack",
                ));
            }
            if !(e.is_finite() && e >= 0.0) {
                return Err(invalid(key, format!("{e} must be finite and ≥ 0")));
            }
        }
        if let Some(c) = s.reward_scale
            && !(c.is_finite() && c > 0.0)
        {
            return Err(invalid(
                format!("subtasks[{i}].reward_scale"),
                format!("{c} must be finite and > 0"),
            ));
        }
    }
    Ok(task)
}
