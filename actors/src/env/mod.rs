//! The environment interface shared by every psqd task, and the registry of environments.
//!
//! An environment owns its buffers: `reset` and `step` return views into them, so stepping
//! allocates nothing. Every reward and terminal vector has one entry per subtask, in the
//! environment's priority order (`spec().subtasks`).

pub mod planar_arm;
pub mod point_nav;
pub mod served;
pub mod task_env;
pub mod vec_env;

pub use planar_arm::PlanarArm;
pub use point_nav::PointNav;
pub use psqd_core::EnvSpec;

pub use psqd_run::envs::ENV_NAMES;

/// Why an environment refused a call; nothing about the environment changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvError {
    #[error("unknown environment {0:?} (known: point-nav, planar-arm)")]
    UnknownEnv(String),
    #[error("action has {got} values, expected {expected}")]
    ActionLength { expected: usize, got: usize },
    #[error("action value {value} at index {index} is not finite")]
    NonFiniteAction { index: usize, value: f32 },
    #[error("start state has {got} values, expected {expected}")]
    StartLength { expected: usize, got: usize },
    #[error("start state value {value} at index {index} is not finite")]
    NonFiniteStart { index: usize, value: f32 },
    #[error("invalid start state {start:?}: {reason}")]
    InvalidStart { start: Vec<f32>, reason: String },
    #[error("the episode is over (terminal or truncated); call reset first")]
    EpisodeOver,
    #[error("the environment cannot {0}")]
    Unsupported(&'static str),
    /// The env server died or hung and was started (or reached) again: every episode in
    /// flight is over, and each instance must be reset. Nothing of the failed call happened.
    #[error("the env server was lost and started again ({0}); every episode starts afresh")]
    Restarted(String),
    /// The env server cannot go on: it failed to start, or died more often than allowed.
    #[error("env server: {0}")]
    Server(String),
    /// The env server answered with something that is not a valid step (wrong sizes,
    /// non-finite values); the answer was dropped whole.
    #[error("the env server sent an invalid answer: {0}")]
    BadReply(String),
}

/// The outcome of one environment step, borrowed from the environment's own buffers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step<'a> {
    /// Observation after the step.
    pub obs: &'a [f32],
    /// One reward per subtask, priority order.
    pub rewards: &'a [f32],
    /// One terminal flag per subtask: the subtask's episode ends here (bootstrap with 0).
    pub terminals: &'a [bool],
    /// The horizon was reached; *not* a terminal (bootstrap as usual).
    pub truncated: bool,
    /// The highest-priority constraint was violated in this step (obstacle entered, zone overlapped).
    pub violation: bool,
    /// The environment's named per-step signals (costs, `info` entries), in its spec's order;
    /// empty for the built-in environments.
    pub signals: &'a [f32],
}

/// A deterministic, seedable environment with vector rewards.
pub trait Env: Send {
    /// Dimensions, subtask names (priority order) and horizon.
    fn spec(&self) -> &EnvSpec;

    /// Starts an episode from the environment's start distribution; same seed → same episode.
    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError>;

    /// Starts an episode from a state drawn uniformly over the whole state space outside the
    /// obstacle or zone (training's exploring starts); same seed → same state.
    fn reset_uniform(&mut self, seed: u64) -> Result<&[f32], EnvError>;

    /// Starts an episode from a given state (point position or joint angles).
    fn reset_to(&mut self, start: &[f32]) -> Result<&[f32], EnvError>;

    /// Applies one action. Errors leave the environment unchanged.
    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError>;

    /// Steps taken in the current episode.
    fn t(&self) -> u32;

    /// The episode cannot continue (truncated, or ended by the environment); reset next.
    fn is_over(&self) -> bool;

    /// Whether the current state achieves what the arbiter over the first `level` subtasks is
    /// after (evaluation's success count). Point-nav: `y ≥ 7` at level 2, `x, y ≥ 7` from level
    /// 3 on; planar arm: the target reached, from level 2 on. Level 1 (the top constraint
    /// alone) has no goal besides avoiding violations, which are counted separately: `true`.
    fn success(&self, level: usize) -> bool;

    /// Length of a start state [`Env::reset_to`] takes; 0: it takes none.
    fn state_dim(&self) -> usize {
        0
    }

    /// Evaluation's fixed starts, [`Env::state_dim`] values each; none by default.
    fn fixed_starts(&self) -> Vec<Vec<f32>> {
        Vec::new()
    }

    /// Names of the per-step signals every [`Step`] carries (`Step::signals`); none by default.
    fn signal_names(&self) -> Vec<String> {
        Vec::new()
    }
}

/// Builds the run's environment: a built-in one by name, or a connection to its own server for
/// a served one (`[env_server]`), wrapped so that its steps count the task's violations and its
/// episodes the task's goals.
pub fn make_task_env(cfg: &psqd_run::RunConfig) -> Result<Box<dyn Env>, EnvError> {
    let env: Box<dyn Env> = if cfg.file.env_server.is_served() {
        Box::new(served::ServedEnv::connect(
            &cfg.file.env_server,
            &cfg.file.env,
            1,
        )?)
    } else {
        make_env(&cfg.file.env)?
    };
    Ok(Box::new(task_env::TaskEnv::new(env, cfg.task.clone())))
}

/// Builds a built-in environment by its CLI/config name.
pub fn make_env(name: &str) -> Result<Box<dyn Env>, EnvError> {
    match name {
        point_nav::NAME => Ok(Box::new(PointNav::new())),
        planar_arm::NAME => Ok(Box::new(PlanarArm::new())),
        other => Err(EnvError::UnknownEnv(other.to_owned())),
    }
}

/// Checks an action's length and finiteness (shared by every environment).
pub(crate) fn check_action(action: &[f32], expected: usize) -> Result<(), EnvError> {
    if action.len() != expected {
        return Err(EnvError::ActionLength {
            expected,
            got: action.len(),
        });
    }
    match action.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::NonFiniteAction {
            index,
            value: action[index],
        }),
        None => Ok(()),
    }
}

/// Checks a start state's length and finiteness (shared by every environment).
pub(crate) fn check_start(start: &[f32], expected: usize) -> Result<(), EnvError> {
    if start.len() != expected {
        return Err(EnvError::StartLength {
            expected,
            got: start.len(),
        });
    }
    match start.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::NonFiniteStart {
            index,
            value: start[index],
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registry_builds_every_named_env_with_matching_spec() {
        for name in ENV_NAMES {
            let env = make_env(name).unwrap();
            assert_eq!(env.spec(), &psqd_run::envs::env_spec(name).unwrap());
            assert_eq!(env.spec().name, name);
        }
        assert_eq!(
            make_env("cart-pole").err(),
            Some(EnvError::UnknownEnv("cart-pole".into()))
        );
    }

    #[test]
    fn bad_actions_are_errors_and_change_nothing() {
        for name in ENV_NAMES {
            let mut env = make_env(name).unwrap();
            let obs0 = env.reset(1).unwrap().to_vec();
            let dim = env.spec().action_dim;
            assert!(matches!(
                env.step(&vec![0.0; dim + 1]),
                Err(EnvError::ActionLength { .. })
            ));
            let mut nan = vec![0.0; dim];
            nan[dim - 1] = f32::NAN;
            assert!(matches!(
                env.step(&nan),
                Err(EnvError::NonFiniteAction { .. })
            ));
            nan[dim - 1] = f32::INFINITY;
            assert!(matches!(
                env.step(&nan),
                Err(EnvError::NonFiniteAction { .. })
            ));
            assert_eq!(env.t(), 0);
            let step = env.step(&vec![0.0; dim]).unwrap();
            assert_eq!(step.obs.len(), obs0.len());
        }
    }
}

/// Counts heap allocations per thread, so tests can show that `step` allocates nothing.
#[cfg(test)]
pub(crate) mod alloc_count {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! { static COUNT: Cell<u64> = const { Cell::new(0) }; }

    struct Counting;

    // SAFETY: forwards every call to the system allocator unchanged.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            let _ = COUNT.try_with(|c| c.set(c.get() + 1));
            // SAFETY: same contract as our caller's.
            unsafe { System.alloc(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: same contract as our caller's.
            unsafe { System.dealloc(ptr, layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            let _ = COUNT.try_with(|c| c.set(c.get() + 1));
            // SAFETY: same contract as our caller's.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }

    #[global_allocator]
    static GLOBAL: Counting = Counting;

    /// Allocations made by this thread while running `f`.
    pub(crate) fn allocations(f: impl FnOnce()) -> u64 {
        let before = COUNT.with(Cell::get);
        f();
        COUNT.with(Cell::get) - before
    }
}

#[cfg(test)]
mod alloc_tests {
    use super::*;

    /// point-nav's step is ours end to end. planar-arm's own code is allocation-free too, but
    /// rapier's `PhysicsPipeline::step` allocates about ten small buffers per physics step, so
    /// it is not asserted here (BENCHMARKS.md has the cost).
    #[test]
    fn point_nav_step_allocates_nothing() {
        for name in [point_nav::NAME] {
            let mut env = make_env(name).unwrap();
            env.reset(3).unwrap();
            let dim = env.spec().action_dim;
            // Warm up: the physics engine sizes its work buffers on the first steps.
            for _ in 0..5 {
                env.step(&vec![0.3; dim]).unwrap();
            }
            let action = vec![-0.2; dim];
            let n = alloc_count::allocations(|| {
                for _ in 0..50 {
                    std::hint::black_box(env.step(&action).unwrap());
                }
            });
            assert_eq!(n, 0, "{name}: {n} allocations in 50 steps");
        }
    }

    /// Acting, the other half of an actor's step: once its buffers have grown, the arbiter
    /// chooses actions over the candidate grid (point-nav's, at the default nets' widths)
    /// without touching the heap. (With sampler proposals, on a CPU without AVX-512, the
    /// samplers' output layer, a few actions wide, still goes through sgemm, which allocates
    /// its packing buffer per call.)
    #[test]
    fn acting_allocates_nothing() {
        use psqd_core::Rng;
        use psqd_core::nn::{Activation, Mlp, MlpSpec};
        use psqd_core::policy::{ArbiterPolicy, GridSpec, Proposals};
        let (ds, da) = (2, 2);
        let net = |seed| {
            let spec = MlpSpec {
                input_dim: ds + da,
                hidden: vec![32, 32, 32],
                output_dim: 1,
                activation: Activation::Tanh,
            };
            Mlp::new(spec, &mut Rng::new(seed)).unwrap()
        };
        for side in [10, 20] {
            let proposals = Proposals::Grid(GridSpec {
                side,
                ..GridSpec::default()
            });
            let qs = (0..3).map(net).collect();
            let mut policy = ArbiterPolicy::new(qs, vec![0.5, 0.5], ds, da, proposals).unwrap();
            let (mut rng, mut action) = (Rng::new(4), vec![0.0; da]);
            policy.act(&[0.1, -0.2], &mut rng, &mut action).unwrap();
            let n = alloc_count::allocations(|| {
                for t in 0..50 {
                    let obs = [t as f32 * 0.03 - 0.7, 0.4 - t as f32 * 0.01];
                    std::hint::black_box(policy.act(&obs, &mut rng, &mut action).unwrap());
                }
            });
            assert_eq!(
                n, 0,
                "a {side} × {side} grid: {n} allocations in 50 actions"
            );
        }
    }
}
