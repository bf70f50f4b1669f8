//! The acting policy's recipe from a run's config, once: the subtasks, the constraints' slack
//! and how candidates are proposed. Actors build their training policies from it, evaluation,
//! export and `actor rollout --policy` their agent.

use crate::config::{RunConfig, SamplerKind};
use psqd_core::acting::{PolicyRecipe, ProposalKind};

/// Which slack the constraints act under.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slack {
    /// The agent's: each constraint's `epsilon` (every evaluation, export, the report).
    Agent,
    /// Training's: a constraint's `adapt_epsilon` where it has one, else its `epsilon` (the
    /// actors' arbiter in adaptation and in pre-training's arbiter episodes).
    Training,
}

/// The recipe of the run's policies under `slack`.
pub fn recipe(cfg: &RunConfig, slack: Slack) -> PolicyRecipe {
    let s = &cfg.file.learner.sampler;
    let eps = match slack {
        Slack::Agent => cfg.agent_eps(),
        // The learner's `eps` is the adaptation slack, derived once in `set_subtasks`.
        Slack::Training => cfg.file.learner.eps.clone(),
    };
    PolicyRecipe {
        subtasks: cfg.spec.subtasks.clone(),
        eps,
        proposals: match s.kind {
            SamplerKind::Grid => ProposalKind::Grid(s.grid),
            SamplerKind::Asvgd => ProposalKind::Asvgd {
                particles: s.value_particles,
            },
        },
        obs_dim: cfg.spec.obs_dim,
        action_dim: cfg.spec.action_dim,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_agent_keeps_epsilon_and_training_takes_the_adaptation_slack() {
        let cfg =
            RunConfig::default_with(&["subtasks.obstacle.adapt_epsilon=0.75".into()]).unwrap();
        assert_eq!(recipe(&cfg, Slack::Agent).eps, [0.5, 1.5]);
        assert_eq!(recipe(&cfg, Slack::Training).eps, [0.75, 1.5]);
        let r = recipe(&cfg, Slack::Agent);
        assert_eq!(r.subtasks, ["obstacle", "top_reach", "side_reach"]);
        assert_eq!((r.obs_dim, r.action_dim), (2, 2));
        assert!(matches!(r.proposals, ProposalKind::Grid(g) if g.side == 10));
        let arm = RunConfig::from_toml(include_str!("../../deploy/planar-arm.toml"), &[]).unwrap();
        assert!(matches!(
            recipe(&arm, Slack::Agent).proposals,
            ProposalKind::Asvgd { .. }
        ));
    }
}
