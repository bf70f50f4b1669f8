//! `[[subtasks]]`: the task's subtasks in priority order, each with its slack and its own
//! learner settings.

use super::learner::{SubtaskSettings, ValueEstimator};
use super::{ConfigError, invalid};
use psqd_core::EnvSpec;
use serde::{Deserialize, Serialize};

/// One subtask of the task, in priority order (the first is the most important).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubtaskConfig {
    /// A subtask of the environment (`actor env-info` lists them).
    pub name: String,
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

/// Checks the list against the environment and returns, for each subtask, its index in the
/// environment's reward vector. One subtask is a plain soft Q-learning run (the baselines
/// train such runs); every subtask but the last is a constraint and needs an `epsilon`.
pub(super) fn validate(
    subtasks: &[SubtaskConfig],
    env: &EnvSpec,
) -> Result<Vec<usize>, ConfigError> {
    if subtasks.is_empty() {
        return Err(invalid(
            "subtasks",
            "need at least 1 subtask (in priority order), got none",
        ));
    }
    let mut reward_index = Vec::new();
    for (i, s) in subtasks.iter().enumerate() {
        let key = format!("subtasks[{i}].name");
        let idx = env.subtask_index(&s.name).ok_or_else(|| {
            invalid(
                &key,
                format!(
                    "{:?} is not a subtask of {} (it has {:?})",
                    s.name, env.name, env.subtasks
                ),
            )
        })?;
        if reward_index.contains(&idx) {
            return Err(invalid(key, format!("{:?} is listed twice", s.name)));
        }
        reward_index.push(idx);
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
    Ok(reward_index)
}
