//! `[budgets]`: when each training phase ends, and how training episodes start.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// When each training phase ends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BudgetConfig {
    /// Episodes of uniform random actions each actor plays at the start of pre-training.
    pub warmup_episodes: u64,
    /// The fraction of training episodes (pre-training and online adaptation) that start from a
    /// state drawn uniformly over the whole free state space instead of the task's start
    /// distribution (exploring starts); evaluation always uses the task's starts.
    pub exploring_starts: f64,
    /// The fraction of pre-training episodes after the warm-up that actors play with the
    /// level-`n` arbiter over the nets being pre-trained (the zero-shot agent) instead of one
    /// subtask's Boltzmann policy. The replay then holds the constrained agent's own ways along
    /// the constraints, which offline adaptation has no other source for; 0: none.
    pub pretrain_arbiter_share: f64,
    /// Training episodes end (truncated, not terminal) after this many steps, so that more of
    /// them start, from the task's or the exploring starts; 0: at the environment's horizon.
    /// Evaluation always runs to the horizon.
    pub train_episode_steps: u32,
    /// Environment steps of pre-training, all actors together.
    pub pretrain_env_steps: u64,
    /// Environment steps of online adaptation per priority level.
    pub adapt_env_steps: u64,
    /// Adapt offline: from the retained replay only (filtered), no new interaction.
    pub adapt_offline: bool,
    /// Gradient steps of offline adaptation per priority level.
    pub adapt_gradient_steps: u64,
}

impl Default for BudgetConfig {
    fn default() -> Self {
        Self {
            warmup_episodes: 40,
            exploring_starts: 0.5,
            pretrain_arbiter_share: 0.0,
            train_episode_steps: 0,
            pretrain_env_steps: 30_000,
            adapt_env_steps: 15_000,
            adapt_offline: false,
            adapt_gradient_steps: 15_000,
        }
    }
}

impl BudgetConfig {
    /// Shares in [0, 1]; every phase that runs has a budget.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(0.0..=1.0).contains(&self.exploring_starts) {
            return Err(invalid(
                "budgets.exploring_starts",
                format!("{} is not in [0, 1]", self.exploring_starts),
            ));
        }
        if !(0.0..=1.0).contains(&self.pretrain_arbiter_share) {
            return Err(invalid(
                "budgets.pretrain_arbiter_share",
                format!("{} is not in [0, 1]", self.pretrain_arbiter_share),
            ));
        }
        if self.pretrain_env_steps == 0 {
            return Err(invalid("budgets.pretrain_env_steps", "must be > 0"));
        }
        if !self.adapt_offline && self.adapt_env_steps == 0 {
            return Err(invalid(
                "budgets.adapt_env_steps",
                "must be > 0 for online adaptation",
            ));
        }
        if self.adapt_offline && self.adapt_gradient_steps == 0 {
            return Err(invalid(
                "budgets.adapt_gradient_steps",
                "must be > 0 for offline adaptation",
            ));
        }
        Ok(())
    }
}
