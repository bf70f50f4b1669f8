//! The psqd learner: one replay buffer for every subtask, soft Q-learning with both proposal
//! samplers (importance sampling over the jittered grid, amortised SVGD), and PSQD's
//! prioritised adaptation (`docs/algorithm.md`). The update is a pure function of (nets, batch, rng);
//! [`trainer::Learner`] runs one update stream per active subtask on its own thread.

pub mod asvgd;
pub mod checkpoint;
pub mod pacing;
pub mod process;
pub mod replay;
pub mod rounds;
mod split;
pub mod sql;
pub mod trainer;

pub use psqd_run::config::learner::{
    ConfigError, LearnerConfig, SamplerKind, SubtaskSettings, ValueEstimator,
};
pub use replay::{Batch, ReplayBuffer, ReplayError};
pub use sql::{Constraint, QNets, UpdateError, UpdateStats};
pub use trainer::{Learner, LearnerError, TrainReport};
