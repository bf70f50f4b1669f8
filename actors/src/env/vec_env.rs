//! Several instances of the run's environment, stepped in lockstep: an actor acts for each
//! instance, then steps them all at once. A served environment steps them in one round trip
//! (`served::ServedEnvs`); the built-in ones are a list stepped one by one ([`Local`]).

use super::{Env, EnvError, EnvSpec, Step};

/// How an instance starts its next episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Start {
    /// The environment's start distribution, seeded.
    Seed(u64),
    /// Uniform over the state space (exploring starts), seeded.
    Uniform(u64),
}

/// `num_envs` instances of one environment.
pub trait VecEnv: Send {
    fn spec(&self) -> &EnvSpec;

    fn num_envs(&self) -> usize;

    /// Starts a new episode in instance `i` and returns its first observation.
    fn reset(&mut self, i: usize, start: Start) -> Result<&[f32], EnvError>;

    /// Starts a new episode in each instance of `starts` (distinct instances), calling
    /// `first(i, obs)` with each one's first observation, in `starts`' order. A served
    /// environment resets them in one round trip per kind of start. On an error the instances
    /// of `starts` must all be reset again.
    fn reset_many(
        &mut self,
        starts: &[(usize, Start)],
        first: &mut dyn FnMut(usize, &[f32]),
    ) -> Result<(), EnvError> {
        for &(i, start) in starts {
            first(i, self.reset(i, start)?);
        }
        Ok(())
    }

    /// Steps every instance, instance `i` with `actions[i·d..(i+1)·d]`. Every instance must be
    /// in an episode. An error changes nothing, except [`EnvError::Restarted`], after which
    /// every instance must be reset.
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError>;

    /// Instance `i`'s outcome of the last step.
    fn outcome(&self, i: usize) -> Step<'_>;

    /// Steps taken in instance `i`'s episode, before the last step.
    fn t_before(&self, i: usize) -> u32;

    /// Instance `i`'s episode cannot go on; reset it next.
    fn is_over(&self, i: usize) -> bool;
}

/// Built-in environments stepped one after the other, their outcomes copied side by side.
pub struct Local {
    envs: Vec<Box<dyn Env>>,
    action_dim: usize,
    obs: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<bool>,
    truncated: Vec<bool>,
    violation: Vec<bool>,
    t_before: Vec<u32>,
}

impl std::fmt::Debug for Local {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Local")
            .field("action_dim", &self.action_dim)
            .finish_non_exhaustive()
    }
}

impl Local {
    /// `n` fresh instances made by `make` (`n ≥ 1`).
    pub fn new(
        n: usize,
        mut make: impl FnMut() -> Result<Box<dyn Env>, EnvError>,
    ) -> Result<Self, EnvError> {
        let envs = (0..n.max(1))
            .map(|_| make())
            .collect::<Result<Vec<_>, _>>()?;
        let spec = envs[0].spec();
        let (o, a, k) = (spec.obs_dim, spec.action_dim, spec.n_subtasks());
        let n = envs.len();
        Ok(Self {
            envs,
            action_dim: a,
            obs: vec![0.0; n * o],
            rewards: vec![0.0; n * k],
            terminals: vec![false; n * k],
            truncated: vec![false; n],
            violation: vec![false; n],
            t_before: vec![0; n],
        })
    }
}

impl VecEnv for Local {
    fn spec(&self) -> &EnvSpec {
        self.envs[0].spec()
    }

    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    fn reset(&mut self, i: usize, start: Start) -> Result<&[f32], EnvError> {
        let env = &mut self.envs[i];
        match start {
            Start::Seed(s) => env.reset(s),
            Start::Uniform(s) => env.reset_uniform(s),
        }
    }

    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        let n = self.envs.len();
        if actions.len() != n * self.action_dim {
            return Err(EnvError::ActionLength {
                expected: n * self.action_dim,
                got: actions.len(),
            });
        }
        // Every action checked before any instance steps, so a bad one changes nothing.
        for chunk in actions.chunks(self.action_dim) {
            super::check_action(chunk, self.action_dim)?;
        }
        let (o, k) = (self.spec().obs_dim, self.spec().n_subtasks());
        for (i, env) in self.envs.iter_mut().enumerate() {
            self.t_before[i] = env.t();
            let s = env.step(&actions[i * self.action_dim..(i + 1) * self.action_dim])?;
            self.obs[i * o..(i + 1) * o].copy_from_slice(s.obs);
            self.rewards[i * k..(i + 1) * k].copy_from_slice(s.rewards);
            self.terminals[i * k..(i + 1) * k].copy_from_slice(s.terminals);
            self.truncated[i] = s.truncated;
            self.violation[i] = s.violation;
        }
        Ok(())
    }

    fn outcome(&self, i: usize) -> Step<'_> {
        let (o, k) = (self.spec().obs_dim, self.spec().n_subtasks());
        Step {
            obs: &self.obs[i * o..(i + 1) * o],
            rewards: &self.rewards[i * k..(i + 1) * k],
            terminals: &self.terminals[i * k..(i + 1) * k],
            truncated: self.truncated[i],
            violation: self.violation[i],
            signals: &[],
        }
    }

    fn t_before(&self, i: usize) -> u32 {
        self.t_before[i]
    }

    fn is_over(&self, i: usize) -> bool {
        self.envs[i].is_over()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{PointNav, make_env};

    /// Two instances stepped in lockstep are two environments stepped alone.
    #[test]
    fn lockstep_instances_step_as_separate_environments_do() {
        let mut vec = Local::new(2, || make_env("point-nav")).unwrap();
        let (mut a, mut b) = (PointNav::new(), PointNav::new());
        assert_eq!(vec.reset(0, Start::Seed(3)).unwrap(), a.reset(3).unwrap());
        assert_eq!(
            vec.reset(1, Start::Uniform(4)).unwrap(),
            b.reset_uniform(4).unwrap()
        );
        for t in 0..5 {
            let actions = [0.3, -0.1 * t as f32, -0.5, 0.2];
            vec.step(&actions).unwrap();
            let sa = a.step(&actions[..2]).unwrap();
            assert_eq!(vec.outcome(0), sa);
            let sb = b.step(&actions[2..]).unwrap();
            assert_eq!(vec.outcome(1), sb);
            assert_eq!(vec.t_before(1), t);
        }
        assert!(matches!(
            vec.step(&[0.0; 3]),
            Err(EnvError::ActionLength {
                expected: 4,
                got: 3
            })
        ));
    }
}
