//! Building an acting policy from a weights snapshot, the same way everywhere: actors act with
//! it, the coordinator evaluates with it.
//!
//! A snapshot names its nets `q/<subtask>` and `sampler/<subtask>`; `levels` picks the subtasks
//! (priority indices, highest first) whose nets the arbiter uses: `[j]` is subtask `j`'s own
//! Boltzmann policy (pre-training exploration), `[0, 1, …, k−1]` the level-k arbiter.

use crate::Rng;
use crate::policy::{ArbiterPolicy, GridSpec, PolicyError, Proposals};
use crate::weights::WeightsSnapshot;

/// The acting RNG of evaluation episode `episode` of the level-`level` arbiter under seed
/// `seed`. Each episode has its own stream, so any one episode can be replayed alone (`actor
/// rollout --policy … --seed S --episode E`) and gets the same actions as in the evaluation.
pub fn episode_rng(seed: u64, level: usize, episode: usize) -> Rng {
    let mut per_level = Rng::derive(seed, level as u64);
    Rng::derive(per_level.next_u64(), episode as u64)
}

/// How the policy proposes candidate actions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ProposalKind {
    /// The jittered grid (1-D and 2-D actions).
    Grid(GridSpec),
    /// The ASVGD sampler nets, `particles` candidates from each level's sampler.
    Asvgd { particles: usize },
}

/// What a snapshot lacks or gets wrong for the requested policy.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ActingError {
    #[error("level index {index} is not a subtask (the run has {n})")]
    NoSubtask { index: usize, n: usize },
    #[error("weights version {version} lack net {name:?}")]
    MissingNet { version: u64, name: String },
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// Everything besides the nets that fixes a run's policies.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyRecipe {
    /// Subtask names in priority order.
    pub subtasks: Vec<String>,
    /// Slack of each constraint (`n − 1` values).
    pub eps: Vec<f32>,
    pub proposals: ProposalKind,
    pub obs_dim: usize,
    pub action_dim: usize,
}

impl PolicyRecipe {
    /// The arbiter over `levels` with the nets of `snap`.
    pub fn build(
        &self,
        snap: &WeightsSnapshot,
        levels: &[usize],
    ) -> Result<ArbiterPolicy, ActingError> {
        let n = self.subtasks.len();
        let net = |prefix: &str, l: usize| {
            let name = format!("{prefix}/{}", self.subtasks[l]);
            snap.get(&name).cloned().ok_or(ActingError::MissingNet {
                version: snap.version,
                name,
            })
        };
        if let Some(&index) = levels.iter().find(|&&l| l >= n) {
            return Err(ActingError::NoSubtask { index, n });
        }
        let qs = levels
            .iter()
            .map(|&l| net("q", l))
            .collect::<Result<Vec<_>, _>>()?;
        let eps = levels[..levels.len().saturating_sub(1)]
            .iter()
            .map(|&l| self.eps[l])
            .collect();
        let proposals = match self.proposals {
            ProposalKind::Grid(grid) => Proposals::Grid(grid),
            ProposalKind::Asvgd { particles } => Proposals::Asvgd {
                samplers: levels
                    .iter()
                    .map(|&l| net("sampler", l))
                    .collect::<Result<Vec<_>, _>>()?,
                particles,
            },
        };
        let ceilings = levels
            .iter()
            .map(|&l| snap.ceiling(&format!("q/{}", self.subtasks[l])))
            .collect();
        Ok(
            ArbiterPolicy::new(qs, eps, self.obs_dim, self.action_dim, proposals)?
                .with_ceilings(ceilings)?,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{Activation, Mlp, MlpSpec};

    fn snapshot() -> WeightsSnapshot {
        let mut rng = Rng::new(1);
        let spec = MlpSpec {
            input_dim: 4,
            hidden: vec![8],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        let q = |rng: &mut Rng| Mlp::new(spec.clone(), rng).unwrap();
        WeightsSnapshot::of_nets(
            7,
            vec![
                ("q/a".into(), q(&mut rng)),
                ("q/b".into(), q(&mut rng)),
                ("q/c".into(), q(&mut rng)),
            ],
        )
    }

    fn recipe() -> PolicyRecipe {
        PolicyRecipe {
            subtasks: vec!["a".into(), "b".into(), "c".into()],
            eps: vec![1.0, 0.5],
            proposals: ProposalKind::Grid(GridSpec::default()),
            obs_dim: 2,
            action_dim: 2,
        }
    }

    #[test]
    fn builds_single_subtask_and_arbiter_policies_that_act_in_bounds() {
        let snap = snapshot();
        for levels in [vec![1], vec![0, 1], vec![0, 1, 2]] {
            let mut p = recipe().build(&snap, &levels).unwrap();
            assert_eq!(p.levels(), levels.len());
            let mut a = [0.0; 2];
            p.act(&[1.0, -2.0], &mut Rng::new(3), &mut a).unwrap();
            assert!(a.iter().all(|v| v.is_finite() && v.abs() <= 1.5), "{a:?}");
        }
    }

    #[test]
    fn missing_nets_and_levels_are_errors() {
        let mut snap = snapshot();
        snap.nets.remove(1);
        assert_eq!(
            recipe().build(&snap, &[0, 1]).unwrap_err(),
            ActingError::MissingNet {
                version: 7,
                name: "q/b".into()
            }
        );
        assert_eq!(
            recipe().build(&snapshot(), &[3]).unwrap_err(),
            ActingError::NoSubtask { index: 3, n: 3 }
        );
    }
}
