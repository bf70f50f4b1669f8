//! `[eval]`: how agents are evaluated between phases.

use serde::{Deserialize, Serialize};

/// How agents are evaluated between phases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes from random starts, in addition to the fixed starts (point-nav's ten).
    pub random_starts: usize,
    /// Seed of the random starts and of the policy's sampling.
    pub seed: u64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            random_starts: 20,
            seed: 12345,
        }
    }
}
