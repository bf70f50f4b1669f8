//! psqd end-to-end tests: one binary, one module per scenario.

mod arm_avoid;
mod baselines;
mod coordinator_up;
mod deterministic;
mod during_eval;
mod epsilon;
mod fallback;
mod faults;
mod harness;
mod layout;
mod learning_result;
mod many_actors;
mod obstacle_pretrain;
mod obstacle_walls;
mod pacing;
mod policy_export;
mod remote_hosts;
mod self_contained;
mod serve;
mod served_env;
