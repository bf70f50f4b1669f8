//! psqd's environments (rapier2d) and the actor process that steps them.

pub mod env;
pub mod rollout;
pub mod run;
pub mod trained;
