//! The shape of an environment, shared by actors, learner and transport so that dimensions
//! are checked in one vocabulary everywhere.

use serde::{Deserialize, Serialize};

/// Dimensions and subtask names of an environment; fixed for a whole run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Environment name as used on the CLI and in configs (`point-nav`, `planar-arm`).
    pub name: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// Subtask names in the environment's default priority order (index 0 = highest priority).
    pub subtasks: Vec<String>,
    /// Steps after which an episode is truncated (not terminated).
    pub horizon: u32,
}

impl EnvSpec {
    /// Number of subtasks, i.e. the length of every reward and terminal vector.
    pub fn n_subtasks(&self) -> usize {
        self.subtasks.len()
    }

    /// Index of a subtask by name, if the environment has it.
    pub fn subtask_index(&self, name: &str) -> Option<usize> {
        self.subtasks.iter().position(|s| s == name)
    }
}
