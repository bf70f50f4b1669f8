//! Evaluation (DESIGN.md §6): the agent of a phase, from the fixed starts and from random
//! starts, with per-subtask mean returns and the top subtask's violations. Runs in the
//! coordinator's process on the nets of the checkpoint that ended the phase.

use crate::config::RunConfig;
use psqd_actors::env::{Env, make_env, point_nav};
use psqd_core::Rng;
use psqd_core::acting::{PolicyRecipe, ProposalKind};
use psqd_core::weights::WeightsSnapshot;
use psqd_learner::SamplerKind;
use serde::ser::SerializeMap;
use serde::{Deserialize, Serialize};

/// One fixed start's episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FixedStartResult {
    pub start: Vec<f32>,
    pub violation_steps: u64,
    pub final_obs: Vec<f32>,
    pub steps: u32,
    /// Return per subtask (priority order).
    pub returns: Named,
}

/// Values named by subtask, serialised as a JSON object in priority order.
#[derive(Debug, Clone, PartialEq)]
pub struct Named(pub Vec<(String, f64)>);

impl Serialize for Named {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Named {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Named;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("an object of subtask names to numbers")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut m: A) -> Result<Named, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = m.next_entry::<String, f64>()? {
                    out.push((k, v));
                }
                Ok(Named(out))
            }
        }
        d.deserialize_map(V)
    }
}

impl Named {
    pub fn get(&self, name: &str) -> Option<f64> {
        self.0.iter().find(|(k, _)| k == name).map(|(_, v)| *v)
    }
}

/// The `E` object of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Phase this evaluates (`zero_shot_eval`, `eval[2]`, `final_eval`).
    pub phase: String,
    /// Priority level of the evaluated arbiter.
    pub level: usize,
    pub episodes: u64,
    pub violation_episodes: u64,
    pub violation_steps: u64,
    /// Mean return per subtask over all episodes.
    pub returns: Named,
    pub fixed_starts: Vec<FixedStartResult>,
    /// Weights version of the evaluated nets.
    pub weights_version: u64,
}

/// The fixed evaluation starts of an environment.
pub fn fixed_starts(env: &str) -> Vec<Vec<f32>> {
    match env {
        "point-nav" => point_nav::FIXED_STARTS.iter().map(|s| s.to_vec()).collect(),
        // The documented start pose, and two nearby ones.
        _ => vec![
            vec![0.0, 0.0, 0.0],
            vec![0.3, -0.3, 0.2],
            vec![-0.3, 0.3, -0.2],
        ],
    }
}

/// The policy recipe of a run.
pub fn recipe(cfg: &RunConfig) -> PolicyRecipe {
    let s = &cfg.file.learner.sampler;
    PolicyRecipe {
        subtasks: cfg.spec.subtasks.clone(),
        eps: cfg.file.learner.eps.clone(),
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

/// Per-episode outcome.
struct Episode {
    returns: Vec<f64>,
    violation_steps: u64,
    final_obs: Vec<f32>,
    steps: u32,
}

/// Evaluates the arbiter over subtasks `0..level` of `weights`.
pub fn evaluate(
    cfg: &RunConfig,
    weights: &WeightsSnapshot,
    level: usize,
    phase: &str,
) -> anyhow::Result<EvalResult> {
    let levels: Vec<usize> = (0..level).collect();
    let mut policy = recipe(cfg).build(weights, &levels)?;
    let mut env = make_env(&cfg.file.env)?;
    let mut rng = Rng::derive(cfg.file.eval.seed, level as u64);
    let n = cfg.n();
    let mut run_episode =
        |env: &mut dyn Env, start: Option<&[f32]>, seed: u64| -> anyhow::Result<Episode> {
            let mut obs = match start {
                Some(s) => env.reset_to(s)?.to_vec(),
                None => env.reset(seed).to_vec(),
            };
            let mut action = vec![0.0f32; cfg.spec.action_dim];
            let mut returns = vec![0.0f64; n];
            let mut violation_steps = 0;
            loop {
                policy.act(&obs, &mut rng, &mut action)?;
                let step = env.step(&action)?;
                for (i, &e) in cfg.reward_index.iter().enumerate() {
                    returns[i] += f64::from(step.rewards[e]);
                }
                violation_steps += u64::from(step.violation);
                obs.copy_from_slice(step.obs);
                // In evaluation the highest-priority terminal ends the episode (DESIGN.md §4).
                let top_terminal = step.terminals[cfg.reward_index[0]];
                if step.truncated || top_terminal || env.is_over() {
                    return Ok(Episode {
                        returns,
                        violation_steps,
                        final_obs: obs,
                        steps: env.t(),
                    });
                }
            }
        };
    let mut all = Vec::new();
    let mut fixed = Vec::new();
    for start in fixed_starts(&cfg.file.env) {
        let ep = run_episode(env.as_mut(), Some(&start), 0)?;
        fixed.push(FixedStartResult {
            start,
            violation_steps: ep.violation_steps,
            final_obs: ep.final_obs.clone(),
            steps: ep.steps,
            returns: named(cfg, &ep.returns),
        });
        all.push(ep);
    }
    for i in 0..cfg.file.eval.random_starts {
        all.push(run_episode(
            env.as_mut(),
            None,
            cfg.file.eval.seed.wrapping_add(1 + i as u64),
        )?);
    }
    let episodes = all.len() as u64;
    let mean: Vec<f64> = (0..n)
        .map(|i| all.iter().map(|e| e.returns[i]).sum::<f64>() / episodes as f64)
        .collect();
    Ok(EvalResult {
        phase: phase.to_owned(),
        level,
        episodes,
        violation_episodes: all.iter().filter(|e| e.violation_steps > 0).count() as u64,
        violation_steps: all.iter().map(|e| e.violation_steps).sum(),
        returns: named(cfg, &mean),
        fixed_starts: fixed,
        weights_version: weights.version,
    })
}

fn named(cfg: &RunConfig, values: &[f64]) -> Named {
    Named(
        cfg.spec
            .subtasks
            .iter()
            .cloned()
            .zip(values.iter().copied())
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use psqd_learner::Learner;

    #[test]
    fn evaluates_untrained_nets_from_every_start_with_consistent_counts() {
        let cfg = RunConfig::default_with(&["eval.random_starts=3".into()]).unwrap();
        let learner = Learner::new(cfg.file.learner.clone(), cfg.spec.clone()).unwrap();
        let r = evaluate(&cfg, &learner.snapshot(1), 3, "zero_shot_eval").unwrap();
        assert_eq!(r.episodes, 13);
        assert_eq!(r.fixed_starts.len(), 10);
        assert!(r.violation_episodes <= r.episodes);
        let fixed_viol: u64 = r.fixed_starts.iter().map(|f| f.violation_steps).sum();
        assert!(fixed_viol <= r.violation_steps);
        assert_eq!(r.returns.0.len(), 3);
        for f in &r.fixed_starts {
            assert!(f.steps >= 1 && f.steps <= 101);
            // Top-reach return counts the steps below y = 7.
            let top = f.returns.get("top_reach").unwrap();
            assert!((-101.0..=0.0).contains(&top));
        }
        let json = serde_json::to_value(&r).unwrap();
        assert!(json["returns"]["side_reach"].is_number());
        assert_eq!(
            json["fixed_starts"][0]["start"],
            serde_json::json!([-8.0, -9.0])
        );
    }
}
