//! A trained agent acting for a client: the agent of a run's checkpoint (by default the final
//! one, from the checkpoint that ended the last adaptation) loaded once, then one action per
//! observation, with the priority level it was chosen at and the share of the candidates the
//! constraints above that level allowed. `coordinator serve` answers `psqd.v1.Policy` with it;
//! this module opens no socket.
//!
//! The agent is the one evaluation evaluates: `psqd_run::acting::recipe(cfg, Slack::Agent)` over
//! the checkpoint's nets, as [`crate::export::policy_of`] assembles it.

use crate::export::policy_of;
use anyhow::{Result, bail};
use psqd_core::Rng;
use psqd_core::acting::{ActingError, ProposalKind};
use psqd_core::export::PolicyExport;
use psqd_core::policy::{ArbiterPolicy, PolicyError};
use psqd_run::phase::last_eval;
use psqd_run::{Phase, RunConfig, RunDir};
use std::path::{Path, PathBuf};

/// The checkpoint whose nets make the agent of `phase`, and that agent's level, in a run of `n`
/// subtasks: a training phase names its own checkpoint (`pretrain`: the zero-shot agent over all
/// n subtasks; `adapt[k]`: the level-k agent), an evaluation the checkpoint it evaluated
/// (`zero_shot_eval` → `pretrain`, `eval[k]` → `adapt[k]`, `final_eval` → `adapt[n]`).
pub fn agent_of(phase: Phase, n: usize) -> Result<(Phase, usize), String> {
    let trained = match phase {
        Phase::Pretrain | Phase::Adapt(_) => Some(phase),
        _ => phase.trained_before(n),
    };
    match trained {
        Some(Phase::Pretrain) => Ok((Phase::Pretrain, n)),
        Some(Phase::Adapt(k)) if (2..=n).contains(&k) => Ok((Phase::Adapt(k), k)),
        _ => Err(format!(
            "{phase} holds no agent of this run of {n} subtask{}: name a checkpoint's phase \
             ({}) or an evaluation",
            if n == 1 { "" } else { "s" },
            phase_ends(n)
                .iter()
                .map(|p| p.name())
                .collect::<Vec<_>>()
                .join(", ")
        )),
    }
}

/// The final agent's checkpoint: the one the last evaluation evaluated (`adapt[n]`, or
/// `pretrain` in a run of one subtask).
pub fn final_agent(n: usize) -> Phase {
    last_eval(n)
        .trained_before(n)
        .expect("the last evaluation evaluates a checkpoint")
}

/// The phases whose ends a run of `n` subtasks checkpoints, in order.
fn phase_ends(n: usize) -> Vec<Phase> {
    std::iter::once(Phase::Pretrain)
        .chain((2..=n).map(Phase::Adapt))
        .collect()
}

/// What [`load`] found.
#[derive(Debug)]
pub struct Loaded {
    /// The agent's nets and everything else that fixes it.
    pub policy: PolicyExport,
    /// The checkpoint directory the nets came from.
    pub checkpoint: PathBuf,
}

/// The agent of the run in `run_dir`: the final agent, or with `phase` (a phase's name, see
/// [`agent_of`]) an earlier one. A checkpoint the run has not written yet is an error that says
/// which checkpoints it has.
pub fn load(run_dir: &Path, phase: Option<&str>) -> Result<Loaded> {
    let cfg = RunConfig::load(run_dir)?;
    let n = cfg.n();
    let wanted = match phase {
        None => final_agent(n),
        Some(name) => Phase::parse(name).ok_or_else(|| {
            anyhow::anyhow!(
                "--phase {name:?} is not a phase's name (pretrain, adapt[k], zero_shot_eval, \
                 eval[k], final_eval)"
            )
        })?,
    };
    let (trained, level) = agent_of(wanted, n).map_err(|e| anyhow::anyhow!("--phase {e}"))?;
    let root = RunDir::new(run_dir).checkpoints();
    let find = |p: Phase| psqd_learner::checkpoint::find(&root, &p.name());
    let Some(checkpoint) = find(trained)? else {
        let mut have = Vec::new();
        for p in phase_ends(n) {
            if find(p)?.is_some() {
                have.push(p.name());
            }
        }
        let have = if have.is_empty() {
            "none".to_owned()
        } else {
            have.join(", ")
        };
        match phase {
            None => bail!(
                "{} holds no checkpoint of {trained}, whose nets are the final agent: the run has \
                 not finished (its phase-end checkpoints: {have}); --phase NAME serves the agent \
                 of a phase it has finished",
                root.display()
            ),
            Some(_) => bail!(
                "{} holds no checkpoint of {trained}: the run has not got that far (its \
                 phase-end checkpoints: {have})",
                root.display()
            ),
        }
    };
    let weights = psqd_learner::checkpoint::read_weights(&checkpoint)?;
    Ok(Loaded {
        policy: policy_of(&cfg, &weights, level, &trained.name())?,
        checkpoint,
    })
}

/// How an action is chosen among the candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Drawn from the arbiter's distribution, as evaluation acts.
    #[default]
    Sample,
    /// The allowed candidate with the highest `Q_level` (the first of equals).
    Greedy,
}

/// What the agent is, for clients.
#[derive(Debug, Clone, PartialEq)]
pub struct About {
    pub env: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// Highest priority first.
    pub subtasks: Vec<String>,
    /// The slack of each constraint (`subtasks.len() − 1` values).
    pub epsilon: Vec<f32>,
    /// The checkpoint the nets come from.
    pub phase: String,
    pub weights_version: u64,
    /// `grid` or `asvgd`.
    pub proposals: &'static str,
}

/// One answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Acted {
    pub action: Vec<f32>,
    /// The state's priority level, 1-based.
    pub level: usize,
    /// The share of the candidates inside every indifference space above `level`, in `(0, 1]`.
    pub allowed_fraction: f32,
    /// Candidates proposed.
    pub candidates: usize,
}

/// The agent and the random stream of requests that bring no seed of their own.
#[derive(Debug)]
pub struct Agent {
    arbiter: ArbiterPolicy,
    about: About,
    rng: Rng,
}

impl Agent {
    /// The arbiter of `policy` over all its levels; requests without a seed draw from one
    /// stream seeded with `seed`.
    pub fn new(policy: &PolicyExport, seed: u64) -> Result<Self, ActingError> {
        let levels: Vec<usize> = (0..policy.level()).collect();
        let r = &policy.recipe;
        Ok(Self {
            arbiter: r.build(&policy.snapshot, &levels)?,
            about: About {
                env: policy.env.clone(),
                obs_dim: r.obs_dim,
                action_dim: r.action_dim,
                subtasks: r.subtasks.clone(),
                epsilon: r.eps.clone(),
                phase: policy.phase.clone(),
                weights_version: policy.snapshot.version,
                proposals: match r.proposals {
                    ProposalKind::Grid(_) => "grid",
                    ProposalKind::Asvgd { .. } => "asvgd",
                },
            },
            rng: Rng::new(seed),
        })
    }

    pub fn about(&self) -> &About {
        &self.about
    }

    /// An action for `obs`, from a stream of its own when `seed` is given (the same seed,
    /// observation and mode give the same action), else from the agent's stream. An
    /// observation of the wrong length or with a non-finite value is an error and changes
    /// nothing.
    pub fn act(
        &mut self,
        obs: &[f32],
        mode: Mode,
        seed: Option<u64>,
    ) -> Result<Acted, PolicyError> {
        let mut own;
        let rng = match seed {
            Some(s) => {
                own = Rng::new(s);
                &mut own
            }
            None => &mut self.rng,
        };
        let mut action = vec![0.0; self.about.action_dim];
        let info = self.arbiter.act(obs, rng, &mut action)?;
        if mode == Mode::Greedy {
            let (candidates, logw) = self.arbiter.last_candidates();
            let best = logw
                .iter()
                .enumerate()
                .fold(0, |b, (j, &w)| if w > logw[b] { j } else { b });
            let da = action.len();
            action.copy_from_slice(&candidates[best * da..(best + 1) * da]);
        }
        Ok(Acted {
            action,
            level: info.level,
            allowed_fraction: info.allowed_fraction(),
            candidates: info.candidates,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use psqd_core::acting::PolicyRecipe;
    use psqd_core::nn::{Activation, Mlp, MlpSpec};
    use psqd_core::policy::GridSpec;
    use psqd_core::weights::WeightsSnapshot;

    #[test]
    fn a_phase_names_the_checkpoint_and_the_level_of_its_agent() {
        assert_eq!(agent_of(Phase::Pretrain, 3), Ok((Phase::Pretrain, 3)));
        assert_eq!(agent_of(Phase::ZeroShotEval, 3), Ok((Phase::Pretrain, 3)));
        assert_eq!(agent_of(Phase::Adapt(2), 3), Ok((Phase::Adapt(2), 2)));
        assert_eq!(agent_of(Phase::Eval(2), 3), Ok((Phase::Adapt(2), 2)));
        assert_eq!(agent_of(Phase::FinalEval, 3), Ok((Phase::Adapt(3), 3)));
        assert_eq!(final_agent(3), Phase::Adapt(3));
        assert_eq!(final_agent(1), Phase::Pretrain);
        for (phase, n) in [
            (Phase::Adapt(4), 3),
            (Phase::FinalEval, 1),
            (Phase::Done, 3),
        ] {
            let e = agent_of(phase, n).unwrap_err();
            assert!(
                e.starts_with(&phase.name()) && e.contains("pretrain"),
                "{e}"
            );
        }
    }

    /// `Q = c · a` over `[s ‖ a]` (2-d state, 2-d action).
    fn linear(c: [f32; 2]) -> Mlp {
        let spec = MlpSpec {
            input_dim: 4,
            hidden: vec![],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        Mlp::from_params(spec, vec![0.0, 0.0, c[0], c[1], 0.0]).unwrap()
    }

    /// `a ≻ b` with `Q_a = a_x` (ε = 0.6) and `Q_b = a_y` on an unjittered 5 × 5 grid.
    fn hand_built() -> PolicyExport {
        PolicyExport {
            env: "point-nav".into(),
            recipe: PolicyRecipe {
                subtasks: vec!["a".into(), "b".into()],
                eps: vec![0.6],
                proposals: ProposalKind::Grid(GridSpec {
                    side: 5,
                    jitter_std: 0.0,
                }),
                obs_dim: 2,
                action_dim: 2,
            },
            snapshot: WeightsSnapshot::of_nets(
                7,
                vec![
                    ("q/a".into(), linear([1.0, 0.0])),
                    ("q/b".into(), linear([0.0, 1.0])),
                ],
            ),
            phase: "adapt[2]".into(),
            eval_seed: 0,
        }
    }

    /// `a` allows the columns `a_x ∈ {0.5, 1}` (10 of 25 candidates); among them `b` is best at
    /// `a_y = 1`, first at `(0.5, 1)` in the grid's order. A sample stays in `a`'s columns.
    #[test]
    fn the_agent_reports_the_level_and_the_share_its_constraints_allowed() {
        let mut agent = Agent::new(&hand_built(), 3).unwrap();
        assert_eq!(
            agent.about(),
            &About {
                env: "point-nav".into(),
                obs_dim: 2,
                action_dim: 2,
                subtasks: vec!["a".into(), "b".into()],
                epsilon: vec![0.6],
                phase: "adapt[2]".into(),
                weights_version: 7,
                proposals: "grid",
            }
        );
        let greedy = agent.act(&[1.0, -2.0], Mode::Greedy, None).unwrap();
        assert_eq!(
            greedy,
            Acted {
                action: vec![0.5, 1.0],
                level: 2,
                allowed_fraction: 0.4,
                candidates: 25,
            }
        );
        for _ in 0..50 {
            let a = agent.act(&[1.0, -2.0], Mode::Sample, None).unwrap();
            assert!(a.action[0] >= 0.5, "{a:?} outside a's indifference space");
            assert_eq!((a.level, a.allowed_fraction), (2, 0.4));
        }
    }

    /// The default point-nav agent (untrained nets of its shapes): a seed fixes the answer,
    /// the server's stream varies it, and a bad observation is an error that leaves the agent
    /// serving.
    #[test]
    fn a_seed_fixes_the_answer_and_a_bad_observation_changes_nothing() {
        let cfg = RunConfig::default_with(&[]).unwrap();
        let policy = crate::export::untrained(&cfg, 5).unwrap();
        let mut agent = Agent::new(&policy, 1).unwrap();
        assert_eq!(
            agent.about().subtasks,
            ["obstacle", "top_reach", "side_reach"]
        );
        assert_eq!(agent.about().epsilon, cfg.agent_eps());
        let obs = [-2.0, 0.5];
        let mut drawn = std::collections::HashSet::new();
        for mode in [Mode::Sample, Mode::Greedy] {
            for seed in 0..20 {
                let a = agent.act(&obs, mode, Some(seed)).unwrap();
                assert_eq!(agent.act(&obs, mode, Some(seed)).unwrap(), a);
                assert!(a.action.iter().all(|v| (-1.0..=1.0).contains(v)), "{a:?}");
                assert!((1..=3).contains(&a.level), "{a:?}");
                assert!(
                    a.allowed_fraction > 0.0 && a.allowed_fraction <= 1.0,
                    "{a:?}"
                );
                assert_eq!(a.candidates, 100);
            }
        }
        for _ in 0..20 {
            drawn.insert(format!(
                "{:?}",
                agent.act(&obs, Mode::Sample, None).unwrap().action
            ));
        }
        assert!(
            drawn.len() > 1,
            "the server's stream gave one action: {drawn:?}"
        );
        let before = agent.act(&obs, Mode::Sample, Some(9)).unwrap();
        assert!(matches!(
            agent.act(&[1.0], Mode::Sample, None),
            Err(PolicyError::ObsDim {
                expected: 2,
                got: 1
            })
        ));
        assert!(matches!(
            agent.act(&[f32::INFINITY, 0.0], Mode::Sample, Some(9)),
            Err(PolicyError::ObsNotFinite(_))
        ));
        assert_eq!(agent.act(&obs, Mode::Sample, Some(9)).unwrap(), before);
    }

    /// The final agent needs the checkpoint that ended the last adaptation; without it `load`
    /// says which checkpoints the run has, and `phase` picks an earlier agent.
    #[test]
    fn load_serves_the_final_agent_and_names_what_a_run_without_one_has() {
        use psqd_learner::checkpoint::{CHECKPOINT_FORMAT, CheckpointState, write};
        use psqd_learner::replay::ReplayBuffer;
        let run = std::env::temp_dir().join(format!("psqd-serve-load-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&run);
        std::fs::create_dir_all(&run).unwrap();
        let cfg = RunConfig::default_with(&["learner.hidden=[8]".into()]).unwrap();
        std::fs::write(RunDir::new(&run).config(), cfg.to_toml()).unwrap();
        let root = RunDir::new(&run).checkpoints();
        let mut replay = ReplayBuffer::new(2, 2, 3, 4).unwrap();
        replay
            .push(
                &[0.5, 0.5],
                &[0.1, 0.2],
                &[-1.0; 3],
                &[false; 3],
                &[0.6, 0.6],
            )
            .unwrap();
        let spec = MlpSpec {
            input_dim: 4,
            hidden: vec![8],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        let put = |phase: Phase, version: u64| {
            let mut rng = Rng::new(version);
            let nets = cfg
                .spec
                .subtasks
                .iter()
                .map(|s| (format!("q/{s}"), Mlp::new(spec.clone(), &mut rng).unwrap()))
                .collect();
            let state = CheckpointState {
                format: CHECKPOINT_FORMAT,
                phase: phase.name(),
                phase_complete: true,
                phase_env_steps: 1,
                phase_updates: 1,
                updates: vec![1; 3],
                weights_version: version,
                unix_ms: 1,
            };
            let weights = WeightsSnapshot::of_nets(version, nets);
            write(&root, &phase.name(), &state, &weights, &replay, b"s").unwrap();
        };
        let err = load(&run, None).unwrap_err().to_string();
        assert!(
            err.contains("no checkpoint of adapt[3]") && err.contains("checkpoints: none"),
            "{err}"
        );
        put(Phase::Pretrain, 10);
        put(Phase::Adapt(2), 20);
        let err = load(&run, None).unwrap_err().to_string();
        assert!(
            err.contains("not finished") && err.contains("checkpoints: pretrain, adapt[2])"),
            "{err}"
        );
        let zero_shot = load(&run, Some("zero_shot_eval")).unwrap().policy;
        assert_eq!(
            (zero_shot.phase.as_str(), zero_shot.level()),
            ("pretrain", 3)
        );
        assert_eq!(zero_shot.snapshot.version, 10);
        let level2 = load(&run, Some("adapt[2]")).unwrap().policy;
        assert_eq!((level2.level(), level2.snapshot.version), (2, 20));
        let err = load(&run, Some("final_eval")).unwrap_err().to_string();
        assert!(err.contains("not got that far"), "{err}");
        let err = load(&run, Some("adapt[9]")).unwrap_err().to_string();
        assert!(err.contains("--phase adapt[9]"), "{err}");
        let err = load(&run, Some("adapting")).unwrap_err().to_string();
        assert!(err.contains("not a phase's name"), "{err}");
        put(Phase::Adapt(3), 30);
        let last = load(&run, None).unwrap();
        assert_eq!(
            (last.policy.phase.as_str(), last.policy.level()),
            ("adapt[3]", 3)
        );
        assert_eq!(last.policy.snapshot.version, 30);
        assert!(last.checkpoint.starts_with(&root));
        Agent::new(&last.policy, 0).unwrap();
        std::fs::remove_dir_all(&run).unwrap();
    }
}
