//! An environment seen through the run's task ([`Task`]): a step's violation is the task's
//! (its constraints' `violation` tests, or the environment's own verdict where none is
//! written), and an episode's success is the task's (its goals at the last step). Evaluation,
//! baselines and `actor rollout` step the run's environment through it, built-in or served.

use super::{Env, EnvError, EnvSpec, Step};
use psqd_run::task::Task;

/// `inner` with the task's violations and goals.
pub struct TaskEnv {
    inner: Box<dyn Env>,
    task: Task,
    /// The last step's reward vector and signals (empty before the first step).
    rewards: Vec<f32>,
    signals: Vec<f32>,
    stepped: bool,
}

impl std::fmt::Debug for TaskEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TaskEnv")
            .field("task", &self.task)
            .finish_non_exhaustive()
    }
}

impl TaskEnv {
    pub fn new(inner: Box<dyn Env>, task: Task) -> Self {
        let n = inner.spec().n_subtasks();
        Self {
            inner,
            task,
            rewards: vec![0.0; n],
            signals: Vec::new(),
            stepped: false,
        }
    }

    fn started(&mut self) {
        self.stepped = false;
    }
}

impl Env for TaskEnv {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        self.started();
        self.inner.reset(seed)
    }

    fn reset_uniform(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        self.started();
        self.inner.reset_uniform(seed)
    }

    fn reset_to(&mut self, start: &[f32]) -> Result<&[f32], EnvError> {
        self.started();
        self.inner.reset_to(start)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        let step = self.inner.step(action)?;
        self.rewards.copy_from_slice(step.rewards);
        self.signals.clear();
        self.signals.extend_from_slice(step.signals);
        self.stepped = true;
        Ok(Step {
            violation: self
                .task
                .violation(step.rewards, step.signals, step.violation),
            ..step
        })
    }

    fn t(&self) -> u32 {
        self.inner.t()
    }

    fn is_over(&self) -> bool {
        self.inner.is_over()
    }

    /// The task's goals on the last step; before any step, the environment's verdict.
    fn success(&self, level: usize) -> bool {
        let own = self.inner.success(level);
        if !self.stepped {
            return own;
        }
        self.task.success(level, &self.rewards, &self.signals, own)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::PointNav;
    use psqd_run::task::{Reward, Test};

    /// Point-nav's own verdicts, and the same written as a task: entering the obstacle
    /// (`obstacle` ≤ −10) is the violation, `top_reach` and `side_reach` at 0 the goals.
    #[test]
    fn a_task_written_as_data_judges_point_nav_as_its_own_code_does() {
        let task = Task {
            rewards: [0, 1, 2].map(Reward::component).to_vec(),
            violation: vec![Some(Test::RewardBelow(-5.0)), None, None],
            goal: vec![
                None,
                Some(Test::RewardAbove(-0.5)),
                Some(Test::RewardAbove(-0.5)),
            ],
        };
        let mut own = PointNav::new();
        let mut data = TaskEnv::new(Box::new(PointNav::new()), task);
        let mut rng = psqd_core::Rng::new(7);
        for episode in 0..40u64 {
            own.reset_uniform(episode).unwrap();
            data.reset_uniform(episode).unwrap();
            loop {
                let a = [rng.uniform_range(-1.0, 1.0), rng.uniform_range(-1.0, 1.0)];
                let (v1, t1) = {
                    let s = own.step(&a).unwrap();
                    (s.violation, s.truncated)
                };
                let v2 = data.step(&a).unwrap().violation;
                assert_eq!(v1, v2);
                for level in 1..=3 {
                    assert_eq!(own.success(level), data.success(level), "level {level}");
                }
                if t1 {
                    break;
                }
            }
        }
        // Straight up from (4, −9) enters the obstacle's right wall; from (8, −9) it reaches
        // y ≥ 7 with x ≥ 7: both verdicts flip on the way, for both judges alike.
        let (mut violations, mut successes) = (0, 0);
        for start in [[4.0, -9.0], [8.0, -9.0]] {
            own.reset_to(&start).unwrap();
            data.reset_to(&start).unwrap();
            for _ in 0..20 {
                let v1 = own.step(&[0.0, 1.0]).unwrap().violation;
                assert_eq!(v1, data.step(&[0.0, 1.0]).unwrap().violation);
                violations += usize::from(v1);
                for level in 1..=3 {
                    assert_eq!(own.success(level), data.success(level));
                }
                successes += usize::from(own.success(3));
            }
        }
        assert!(violations > 0 && successes > 0, "{violations} {successes}");
    }
}
