//! `[actor]` and `[supervision]`: how the run's processes report and are supervised.

use super::{ConfigError, invalid};
use serde::{Deserialize, Serialize};

/// Actor process settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Transitions per batch sent to the learner.
    pub batch_size: usize,
    /// Period of the actor's heartbeat to the coordinator, in milliseconds.
    pub heartbeat_ms: u64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            batch_size: 32,
            heartbeat_ms: 200,
        }
    }
}

/// How children are supervised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisionConfig {
    /// Restarts of one child before the run fails.
    pub max_restarts: u32,
    /// First restart delay; doubles with each restart of the same child.
    pub backoff_ms: u64,
    /// A child silent, or whose loop counter has not moved, for this long is killed and
    /// restarted (an actor only while the learner is healthy: it waits on the learner).
    pub heartbeat_timeout_ms: u64,
    /// Seconds between the learner's periodic mid-phase checkpoints (0 = only at phase ends).
    pub checkpoint_every_s: u64,
    /// A child that ran this long before dying had recovered: its restart budget starts over.
    pub stable_after_s: u64,
}

impl Default for SupervisionConfig {
    fn default() -> Self {
        Self {
            max_restarts: 5,
            backoff_ms: 250,
            heartbeat_timeout_ms: 10_000,
            checkpoint_every_s: 30,
            stable_after_s: 60,
        }
    }
}

impl ActorConfig {
    /// A batch fits the wire's limit; the heartbeat is neither a busy loop nor asleep.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=1024).contains(&self.batch_size) {
            return Err(invalid(
                "actor.batch_size",
                format!("{} is not in 1..=1024", self.batch_size),
            ));
        }
        if !(10..=10_000).contains(&self.heartbeat_ms) {
            return Err(invalid(
                "actor.heartbeat_ms",
                format!("{} is not in 10..=10000", self.heartbeat_ms),
            ));
        }
        Ok(())
    }
}

impl SupervisionConfig {
    /// A child gets at least four heartbeats before it counts as silent.
    pub fn validate(&self, actor: &ActorConfig) -> Result<(), ConfigError> {
        if self.heartbeat_timeout_ms < 4 * actor.heartbeat_ms {
            return Err(invalid(
                "supervision.heartbeat_timeout_ms",
                "must be at least 4 × actor.heartbeat_ms",
            ));
        }
        Ok(())
    }
}
