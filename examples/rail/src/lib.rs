//! A cart on a rail, as a user would write an environment of their own: psqd does not compile
//! it in; `rail-env` serves it over psqd's env protocol.
//!
//! The cart is at `x ∈ [−1, 1]` and moves by its action, `x ← x + 0.1·a` with `a ∈ [−1, 1]`.
//! The rail ends at `x = 1`; the goal is just short of it, at `x ≥ 0.8`. Three subtasks in
//! priority order, safety ≻ goal ≻ economy:
//! - `end`: `−10` when the cart reaches the end (`x ≥ 1`), terminal; else `0`;
//! - `goal`: `−1` per step while `x < 0.8`, else `0`;
//! - `effort`: `−a²`, the energy a step spends.
//!
//! Episodes start uniformly in `[−1, 0.5]` and are truncated after 40 steps. The fastest way
//! to the goal, full speed, overshoots into the end from some starts; the constraint keeps the
//! cart short of it, and economy asks for the smallest push that still arrives.

use psqd_actors::env::{Env, EnvError, EnvSpec, Step};
use psqd_core::Rng;

pub const HORIZON: u32 = 40;
pub const GOAL: f32 = 0.8;
pub const SPEED: f32 = 0.1;

/// The rail.
#[derive(Debug, Clone)]
pub struct Rail {
    spec: EnvSpec,
    x: [f32; 1],
    rewards: [f32; 3],
    terminals: [bool; 3],
    t: u32,
    ended: bool,
}

impl Default for Rail {
    fn default() -> Self {
        Self::new()
    }
}

impl Rail {
    pub fn new() -> Self {
        Self {
            spec: EnvSpec {
                name: "rail".into(),
                obs_dim: 1,
                action_dim: 1,
                subtasks: vec!["end".into(), "goal".into(), "effort".into()],
                horizon: HORIZON,
            },
            x: [0.0],
            rewards: [0.0; 3],
            terminals: [false; 3],
            t: 0,
            ended: false,
        }
    }

    fn start(&mut self, x: f32) -> &[f32] {
        self.x = [x];
        self.t = 0;
        self.ended = false;
        &self.x
    }
}

impl Env for Rail {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        let x = Rng::new(seed).uniform_range(-1.0, 0.5);
        Ok(self.start(x))
    }

    fn reset_uniform(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        let x = Rng::new(seed).uniform_range(-1.0, 0.99);
        Ok(self.start(x))
    }

    fn reset_to(&mut self, start: &[f32]) -> Result<&[f32], EnvError> {
        match start {
            [x] if (-1.0..1.0).contains(x) => Ok(self.start(*x)),
            _ => Err(EnvError::InvalidStart {
                start: start.to_vec(),
                reason: "a start is one position in [-1, 1)".into(),
            }),
        }
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        let a = match action {
            [a] if a.is_finite() => a.clamp(-1.0, 1.0),
            [a] => {
                return Err(EnvError::NonFiniteAction {
                    index: 0,
                    value: *a,
                });
            }
            _ => {
                return Err(EnvError::ActionLength {
                    expected: 1,
                    got: action.len(),
                });
            }
        };
        if self.ended || self.t >= HORIZON {
            return Err(EnvError::EpisodeOver);
        }
        let x = (self.x[0] + SPEED * a).clamp(-1.0, 1.0);
        self.x = [x];
        self.ended = x >= 1.0;
        self.rewards = [
            if self.ended { -10.0 } else { 0.0 },
            if x < GOAL { -1.0 } else { 0.0 },
            -a * a,
        ];
        self.terminals = [self.ended, false, false];
        self.t += 1;
        Ok(Step {
            obs: &self.x,
            rewards: &self.rewards,
            terminals: &self.terminals,
            truncated: self.t >= HORIZON,
            violation: self.ended,
            signals: &[],
        })
    }

    fn t(&self) -> u32 {
        self.t
    }

    fn is_over(&self) -> bool {
        self.t >= HORIZON
    }

    /// At the goal from level 2 on; level 1 has nothing to reach.
    fn success(&self, level: usize) -> bool {
        level < 2 || self.x[0] >= GOAL
    }

    fn state_dim(&self) -> usize {
        1
    }

    fn fixed_starts(&self) -> Vec<Vec<f32>> {
        [-0.9, -0.5, 0.0, 0.4, 0.7]
            .iter()
            .map(|&x| vec![x])
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_speed_reaches_the_goal_and_then_the_end() {
        let mut env = Rail::new();
        env.reset_to(&[0.65]).unwrap();
        let s = env.step(&[1.0]).unwrap();
        assert!((s.obs[0] - 0.75).abs() < 1e-6);
        assert_eq!(s.rewards, [0.0, -1.0, -1.0]);
        let s = env.step(&[2.0]).unwrap(); // clamped to 1
        assert!((s.obs[0] - 0.85).abs() < 1e-6);
        assert_eq!(s.rewards, [0.0, 0.0, -1.0]);
        env.step(&[1.0]).unwrap();
        let s = env.step(&[1.0]).unwrap();
        assert_eq!((s.obs[0], s.rewards[0], s.terminals[0]), (1.0, -10.0, true));
        assert!(s.violation && env.success(3));
        assert_eq!(env.step(&[0.0]).unwrap_err(), EnvError::EpisodeOver);
    }

    #[test]
    fn bad_actions_and_starts_are_refused() {
        let mut env = Rail::new();
        env.reset(1).unwrap();
        assert!(matches!(
            env.step(&[f32::NAN]),
            Err(EnvError::NonFiniteAction { .. })
        ));
        assert!(matches!(
            env.step(&[0.0, 0.0]),
            Err(EnvError::ActionLength { .. })
        ));
        assert!(env.reset_to(&[1.0]).is_err() && env.reset_to(&[0.0, 0.0]).is_err());
        assert_eq!(env.t(), 0);
    }
}
