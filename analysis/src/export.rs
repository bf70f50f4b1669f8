//! Taking a trained policy out of its run: the level-K arbiter of a run as a safetensors file
//! (the format is [`psqd_core::export`]'s). `coordinator export` writes one from a run
//! directory's checkpoints; every evaluation of `coordinator up` also leaves the agent it
//! evaluated in `RUN_DIR/policy/<phase>.safetensors`, which `actor rollout --policy RUN_DIR`
//! reads.

use anyhow::{Context, Result, bail};
use psqd_core::durable;
use psqd_core::export::{PolicyExport, encode};
use psqd_core::weights::WeightsSnapshot;
use psqd_run::acting::{Slack, recipe};
use psqd_run::{Phase, RunConfig, RunDir};
use std::path::{Path, PathBuf};

/// The run's level-`n` agent before any training: every subtask's Q net of the learner's shape
/// (`learner.hidden`, `learner.activation`), freshly initialised from `seed`, as version 0 of
/// phase `untrained`. What a run would act with at its first step; tests and benchmarks of the
/// acting path use it where no trained run is at hand.
pub fn untrained(cfg: &RunConfig, seed: u64) -> Result<PolicyExport> {
    let l = &cfg.file.learner;
    let spec = psqd_core::nn::MlpSpec {
        input_dim: cfg.spec.obs_dim + cfg.spec.action_dim,
        hidden: l.hidden.clone(),
        output_dim: 1,
        activation: l.activation,
    };
    let mut rng = psqd_core::Rng::new(seed);
    let nets = cfg
        .spec
        .subtasks
        .iter()
        .map(|s| {
            Ok((
                format!("q/{s}"),
                psqd_core::nn::Mlp::new(spec.clone(), &mut rng)?,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    policy_of(
        cfg,
        &WeightsSnapshot::of_nets(0, nets),
        cfg.n(),
        "untrained",
    )
}

/// The level-`level` policy of a run with the nets of `weights`, taken from checkpoint `phase`.
pub fn policy_of(
    cfg: &RunConfig,
    weights: &WeightsSnapshot,
    level: usize,
    phase: &str,
) -> Result<PolicyExport> {
    let n = cfg.n();
    if !(1..=n).contains(&level) {
        bail!("level {level}: this run has levels 1..={n}");
    }
    let mut recipe = recipe(cfg, Slack::Agent);
    recipe.subtasks.truncate(level);
    recipe.eps.truncate(level - 1);
    let mut policy = PolicyExport {
        env: cfg.file.env.clone(),
        recipe,
        snapshot: WeightsSnapshot::of_nets(weights.version, Vec::new()),
        phase: phase.to_owned(),
        eval_seed: cfg.file.eval.seed,
    };
    // Only the nets the level uses go into the file.
    for name in policy.net_names() {
        let net = weights
            .get(&name)
            .with_context(|| format!("checkpoint {phase} has no net {name:?}"))?;
        if let Some(&c) = weights.ceilings.get(&name) {
            policy.snapshot.ceilings.insert(name.clone(), c);
        }
        policy.snapshot.nets.push((name, net.clone()));
    }
    Ok(policy)
}

/// Writes `policy` to `out` (atomically: a reader sees the old file or the whole new one).
pub fn write(policy: &PolicyExport, out: &Path) -> Result<()> {
    let bytes = encode(policy)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    durable::write_atomic(out, &bytes).with_context(|| format!("cannot write {}", out.display()))
}

/// What `coordinator export` wrote.
#[derive(Debug)]
pub struct Exported {
    pub level: usize,
    /// The checkpoint directory the nets came from.
    pub checkpoint: PathBuf,
    pub policy: PolicyExport,
}

/// The level-`level` policy of the run in `run_dir` (default: level n, the final agent): the
/// nets of the checkpoint that ended `adapt[level]`, or of pre-training when that phase has not
/// ended (then the policy is the zero-shot arbiter, and `Exported::policy.phase` says so).
pub fn export_run(run_dir: &Path, level: Option<usize>) -> Result<Exported> {
    let cfg = RunConfig::load(run_dir)?;
    let n = cfg.n();
    let level = level.unwrap_or(n);
    if !(1..=n).contains(&level) {
        bail!("--level {level}: this run has levels 1..={n}");
    }
    let root = RunDir::new(run_dir).checkpoints();
    // The level's adapted nets, else (level 1, or a run stopped before adapting) pre-training's.
    let mut chosen = None;
    let candidates = (level >= 2).then_some(Phase::Adapt(level)).into_iter();
    for phase in candidates.chain([Phase::Pretrain]) {
        if let Some(dir) = psqd_learner::checkpoint::find(&root, &phase.name())? {
            chosen = Some((phase, dir));
            break;
        }
    }
    let Some((tag, dir)) = chosen else {
        bail!(
            "{} holds no phase-end checkpoint yet (neither {} nor {})",
            root.display(),
            Phase::Adapt(level.max(2)),
            Phase::Pretrain
        );
    };
    let weights = psqd_learner::checkpoint::read_weights(&dir)?;
    Ok(Exported {
        level,
        policy: policy_of(&cfg, &weights, level, &tag.name())?,
        checkpoint: dir,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use psqd_core::Rng;
    use psqd_core::export::decode;
    use psqd_core::nn::{Activation, Mlp, MlpSpec};

    fn weights(cfg: &RunConfig) -> WeightsSnapshot {
        let spec = MlpSpec {
            input_dim: cfg.spec.obs_dim + cfg.spec.action_dim,
            hidden: vec![8],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        let mut rng = Rng::new(3);
        WeightsSnapshot::of_nets(
            9,
            cfg.spec
                .subtasks
                .iter()
                .map(|s| (format!("q/{s}"), Mlp::new(spec.clone(), &mut rng).unwrap()))
                .collect(),
        )
    }

    #[test]
    fn a_level_holds_its_subtasks_their_slacks_and_only_their_nets() {
        let cfg = RunConfig::default_with(&[]).unwrap();
        let w = weights(&cfg);
        let p = policy_of(&cfg, &w, 2, "adapt[2]").unwrap();
        assert_eq!(p.recipe.subtasks, ["obstacle", "top_reach"]);
        assert_eq!(p.recipe.eps, [cfg.agent_eps()[0]]);
        assert_eq!(p.snapshot.nets.len(), 2);
        let back = decode(&encode(&p).unwrap()).unwrap();
        assert_eq!(back, p);
        assert_eq!(back.eval_seed, cfg.file.eval.seed);
        let err = policy_of(&cfg, &w, 4, "adapt[4]").unwrap_err().to_string();
        assert!(err.contains("levels 1..=3"), "{err}");
    }
}
