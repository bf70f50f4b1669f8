//! The baselines a PSQD run is compared with (`docs/operations.md`, "Baselines"), on the same
//! budget and the very same evaluation episodes:
//!
//! - `sql_summed`: soft Q-learning of one Q on the summed reward (the environment's `summed`
//!   subtask), trained by a run of its own for as many environment steps as the PSQD run took
//!   in all (pre-training and every online adaptation);
//! - `sql_weighted`: the same on a weighted sum of the subtasks' rewards, `Σ_i w_i r_i`, with
//!   the weights of `[baselines] weights` (or `coordinator baselines --weights`): the
//!   constrained baseline a practitioner tunes, the constraint's weight raised until it is kept;
//! - `sql_composition`: the PSQD run's pre-trained Qs summed, `π ∝ exp Σ_i Q_i`, no masks;
//! - `lowest_alone`: the lowest-priority subtask's pre-trained Q alone, its Boltzmann policy.
//!
//! Each is evaluated as the level-`n` agent of the PSQD run's task ([`evaluate_policy`]), so the
//! starts, the acting random streams, the returns of every subtask, the violations and the
//! success test are exactly those of PSQD's own zero-shot and final evaluations.

use crate::eval::{EpisodeRecord, EvalOptions, EvalResult, evaluate_policy, write_records};
use crate::plots::trajectories::{Panel, draw_trajectories};
use anyhow::{Context, Result, bail};
use psqd_core::acting::PolicyRecipe;
use psqd_core::policy::{ArbiterPolicy, Combine};
use psqd_core::weights::WeightsSnapshot;
use psqd_run::acting::{Slack, recipe};
use psqd_run::config::{RewardRef, RunConfig, RunConfigFile, SubtaskConfig};
use psqd_run::{Phase, RunDir};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// The environment subtask whose reward is the task's rewards summed.
pub const SUMMED: &str = "summed";
/// The subtask of the weighted-sum run.
pub const WEIGHTED: &str = "weighted";

/// One baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    SqlSummed,
    SqlWeighted,
    SqlComposition,
    LowestAlone,
}

impl Baseline {
    /// Every baseline, in the order of the report's table.
    pub const ALL: [Baseline; 4] = [
        Baseline::SqlSummed,
        Baseline::SqlWeighted,
        Baseline::SqlComposition,
        Baseline::LowestAlone,
    ];

    /// Its name in file names, `summary.json` and the report.
    pub fn name(self) -> &'static str {
        match self {
            Baseline::SqlSummed => "sql_summed",
            Baseline::SqlWeighted => "sql_weighted",
            Baseline::SqlComposition => "sql_composition",
            Baseline::LowestAlone => "lowest_alone",
        }
    }

    /// One line saying what it is.
    pub fn describe(self) -> &'static str {
        match self {
            Baseline::SqlSummed => "SQL on the summed reward, same env-step budget",
            Baseline::SqlWeighted => "SQL on a weighted sum of the rewards, same env-step budget",
            Baseline::SqlComposition => "sum of the pre-trained Qs, no masks",
            Baseline::LowestAlone => "the lowest-priority subtask's pre-trained Q alone",
        }
    }
}

/// A baseline's evaluation and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineResult {
    pub name: String,
    pub description: String,
    /// Environment steps its nets were trained on.
    pub env_steps: u64,
    /// The checkpoint its nets came from.
    pub checkpoint: PathBuf,
    pub eval: EvalResult,
}

/// `RUN_DIR/baselines`.
pub fn dir(run_dir: &Path) -> PathBuf {
    RunDir::new(run_dir).baselines()
}

/// Environment steps the PSQD run trained on in all: pre-training and, when online, every
/// adapted level.
pub fn psqd_env_steps(cfg: &RunConfig) -> u64 {
    let b = &cfg.file.budgets;
    let adapt = if b.adapt_offline {
        0
    } else {
        b.adapt_env_steps * (cfg.n() as u64 - 1)
    };
    b.pretrain_env_steps + adapt
}

/// The configuration of the summed-reward SQL run: the PSQD run's own settings with the one
/// subtask `summed`, pre-trained for [`psqd_env_steps`] (see [`scalar_run`]).
pub fn summed_config(cfg: &RunConfig) -> Result<RunConfigFile> {
    let rewards = cfg.env_rewards();
    if !rewards.iter().any(|r| r == SUMMED) {
        bail!(
            "environment {} has no reward component {SUMMED:?} to train the summed-reward \
             baseline on (its components: {}); a served environment can declare one, e.g. \
             python/serve.py's `--sum summed=A+B+…`",
            cfg.file.env,
            rewards.join(", ")
        );
    }
    Ok(scalar_run(cfg, SUMMED, None))
}

/// The weighted sum `Σ_i weights[i] · r_i` of the run's subtasks' rewards, by environment
/// component (a subtask that is itself a weighted sum adds its own weights in); components
/// weighed 0 are left out. `weights` must pass [`check_weights`](psqd_run::config::baselines::check_weights).
pub fn weighted_reward(cfg: &RunConfig, weights: &[f32]) -> Result<BTreeMap<String, f32>> {
    psqd_run::config::baselines::check_weights(weights, cfg.n())
        .map_err(|m| anyhow::anyhow!("baseline weights {weights:?}: {m}"))?;
    if weights.is_empty() {
        bail!("the weighted-sum baseline needs weights: one per subtask, in priority order");
    }
    let names = cfg.env_rewards();
    let mut sum = BTreeMap::<String, f32>::new();
    for (reward, &w) in cfg.task.rewards.iter().zip(weights) {
        for &(c, v) in reward.terms() {
            *sum.entry(names[c].clone()).or_default() += w * v;
        }
    }
    sum.retain(|_, w| *w != 0.0);
    Ok(sum)
}

/// The configuration of the weighted-sum SQL run: the PSQD run's own settings with the one
/// subtask `weighted`, learning from [`weighted_reward`], pre-trained for [`psqd_env_steps`]
/// (see [`scalar_run`]).
pub fn weighted_config(cfg: &RunConfig, weights: &[f32]) -> Result<RunConfigFile> {
    let reward = weighted_reward(cfg, weights)?;
    Ok(scalar_run(cfg, WEIGHTED, Some(RewardRef::Weighted(reward))))
}

/// What the weighted-sum baseline is, its weights written out: "SQL on 4·obstacle + …".
pub fn weighted_description(cfg: &RunConfig, weights: &[f32]) -> String {
    let terms = weighed(weights.iter().copied().zip(cfg.spec.subtasks.iter()));
    format!("SQL on {terms}, same env-step budget")
}

/// `w1·a + w2·b + …`.
fn weighed<'a>(terms: impl Iterator<Item = (f32, &'a String)>) -> String {
    terms
        .map(|(w, name)| format!("{w}·{name}"))
        .collect::<Vec<_>>()
        .join(" + ")
}

/// A soft Q-learning run of the one subtask `name` (learning from `reward`, absent: the
/// component of that name) on the PSQD run's own settings, pre-trained for
/// [`psqd_env_steps`]. Its temperature is that of the PSQD run's lowest-priority subtask (the
/// goal it must reach), its value estimator the learner's default, and it listens on free
/// loopback ports so that it can run beside anything.
fn scalar_run(cfg: &RunConfig, name: &str, reward: Option<RewardRef>) -> RunConfigFile {
    let last = cfg.file.subtasks.last().expect("a run has a subtask");
    let mut file = cfg.file.clone();
    file.subtasks = vec![SubtaskConfig {
        name: name.into(),
        reward,
        epsilon: None,
        adapt_epsilon: None,
        value_estimator: None,
        reward_scale: last.reward_scale,
        ..Default::default()
    }];
    file.budgets.pretrain_env_steps = psqd_env_steps(cfg);
    file.baselines = Default::default();
    file.listen = SocketAddr::from(([127, 0, 0, 1], 0));
    file.learner_listen = SocketAddr::from(([127, 0, 0, 1], 0));
    file.metrics_listen = SocketAddr::from(([127, 0, 0, 1], 0));
    file
}

/// The nets of checkpoint `tag` of the run in `run_dir`: the newest checkpoint that phase `tag`
/// wrote (`pretrain`, `adapt[2]`), or else the checkpoint directory of that name
/// (`000012-periodic`).
pub fn phase_weights(run_dir: &Path, tag: &str) -> Result<(PathBuf, WeightsSnapshot)> {
    let root = RunDir::new(run_dir).checkpoints();
    let ck = match psqd_learner::checkpoint::find(&root, tag)? {
        Some(ck) => ck,
        None if !tag.is_empty() && root.join(tag).join("MANIFEST.json").is_file() => root.join(tag),
        None => bail!(
            "{} has no checkpoint of phase {tag}: has that run finished it?",
            root.display()
        ),
    };
    let w = psqd_learner::checkpoint::read_weights(&ck)
        .with_context(|| format!("reading {}", ck.display()))?;
    Ok((ck, w))
}

/// The acting policy of `baseline` from its nets: `pretrained` are the PSQD run's pre-trained
/// nets, `summed` the summed-reward run's.
pub fn policy(
    cfg: &RunConfig,
    baseline: Baseline,
    weights: &WeightsSnapshot,
) -> Result<ArbiterPolicy> {
    let n = cfg.n();
    Ok(match baseline {
        Baseline::SqlComposition => recipe(cfg, Slack::Agent)
            .build(weights, &(0..n).collect::<Vec<_>>())?
            .with_combine(Combine::Sum),
        Baseline::LowestAlone => recipe(cfg, Slack::Agent).build(weights, &[n - 1])?,
        Baseline::SqlSummed | Baseline::SqlWeighted => PolicyRecipe {
            subtasks: vec![scalar_subtask(baseline).into()],
            eps: Vec::new(),
            ..recipe(cfg, Slack::Agent)
        }
        .build(weights, &[0])?,
    })
}

/// The subtask a baseline trained by a run of its own learns.
fn scalar_subtask(baseline: Baseline) -> &'static str {
    match baseline {
        Baseline::SqlWeighted => WEIGHTED,
        _ => SUMMED,
    }
}

/// Evaluates `baseline` from `weights` on the PSQD run's final evaluation episodes, writes its
/// records to `RUN_DIR/baselines/eval/<name>.jsonl`, and returns its result and records.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    run_dir: &Path,
    cfg: &RunConfig,
    baseline: Baseline,
    description: String,
    checkpoint: PathBuf,
    weights: &WeightsSnapshot,
    env_steps: u64,
    opts: EvalOptions,
) -> Result<(BaselineResult, Vec<EpisodeRecord>)> {
    let mut p = policy(cfg, baseline, weights)?;
    let ev = evaluate_policy(cfg, &mut p, cfg.n(), baseline.name(), opts, weights.version)?;
    write_records(&dir(run_dir), baseline.name(), &ev.episodes)?;
    let result = BaselineResult {
        name: baseline.name().into(),
        description,
        env_steps,
        checkpoint,
        eval: ev.result,
    };
    Ok((result, ev.episodes))
}

/// `RUN_DIR/baselines/trajectories.png` (point-nav): PSQD's final agent and every baseline,
/// one panel each, on the same episodes.
pub const TRAJECTORIES: &str = "trajectories.png";

/// `RUN_DIR/baselines/summary.json`: every baseline's result.
pub fn summary_path(run_dir: &Path) -> PathBuf {
    RunDir::new(dir(run_dir)).summary()
}

/// Writes the baselines' results (atomically).
pub fn write_summary(run_dir: &Path, results: &[BaselineResult]) -> Result<()> {
    let path = summary_path(run_dir);
    std::fs::create_dir_all(dir(run_dir))?;
    psqd_core::durable::write_atomic(&path, &serde_json::to_vec_pretty(results)?)
        .with_context(|| format!("writing {}", path.display()))
}

/// The baselines' results of a run, if it has any.
pub fn read_summary(run_dir: &Path) -> Result<Option<Vec<BaselineResult>>> {
    let path = summary_path(run_dir);
    match std::fs::read(&path) {
        Ok(bytes) => Ok(Some(
            serde_json::from_slice(&bytes)
                .with_context(|| format!("parsing {}", path.display()))?,
        )),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// The report's comparison table: PSQD's zero-shot and final agents, then every baseline, on
/// the same episodes. `psqd` are the run's evaluations (`summary.json`'s `evals`).
pub fn comparison_table(
    cfg: &RunConfig,
    psqd: &[EvalResult],
    baselines: &[BaselineResult],
) -> String {
    let mut agents = vec![(Phase::ZeroShotEval, "PSQD zero-shot")];
    if cfg.n() > 1 {
        agents.push((Phase::FinalEval, "PSQD adapted"));
    }
    let mut rows: Vec<(Vec<String>, &EvalResult)> = agents
        .into_iter()
        .filter_map(|(phase, agent)| {
            psqd.iter()
                .find(|e| e.phase == phase.name())
                .map(|e| (vec![agent.to_owned()], e))
        })
        .collect();
    rows.extend(
        baselines
            .iter()
            .map(|b| (vec![format!("{} ({})", b.name, b.description)], &b.eval)),
    );
    crate::summary::eval_table(&cfg.spec.subtasks, &["agent"], &rows)
}

/// The `## Baselines` section of `report.md` when the run has baseline results, else empty.
pub fn report_section(run_dir: &Path, cfg: &RunConfig, psqd: &[EvalResult]) -> Result<String> {
    let Some(results) = read_summary(run_dir)? else {
        return Ok(String::new());
    };
    let steps = results
        .iter()
        .map(|b| format!("{} {}", b.name, b.env_steps))
        .collect::<Vec<_>>()
        .join(", ");
    let mut md = format!(
        "\n## Baselines\n\nEvery agent met the same episodes (the ten fixed starts, then the same \
         random starts) as the level-{} agent; env steps trained on: PSQD {}, {steps} \
         (`coordinator baselines --run-dir DIR` made this; records in `baselines/eval/`).\n\n{}",
        cfg.n(),
        psqd_env_steps(cfg),
        comparison_table(cfg, psqd, &results)
    );
    if dir(run_dir).join(TRAJECTORIES).is_file() {
        md.push_str(&format!(
            "\n![baselines](baselines/{TRAJECTORIES})\n\n*PSQD's final agent and each baseline \
             from the same starts; violating episodes in red*\n"
        ));
    }
    Ok(md)
}

/// Runs every baseline of the finished PSQD run in `run_dir`: trains the summed-reward run
/// and, with weights (`weights`, else the run's `[baselines] weights`), the weighted-sum run
/// with the `coordinator` binary `exe` (in `RUN_DIR/baselines/sql_summed` and `sql_weighted`,
/// each resumed or reused if an earlier call got that far), evaluates them all, and writes
/// `RUN_DIR/baselines/summary.json`. The report's section follows from that file.
pub fn run(
    exe: &Path,
    run_dir: &Path,
    weights: Option<&[f32]>,
    extra_up_args: &[String],
) -> Result<Vec<BaselineResult>> {
    let cfg = RunConfig::load(run_dir)?;
    let weights = weights.unwrap_or(&cfg.file.baselines.weights).to_vec();
    // Every run to train is checked, against what its directory already holds too, before
    // anything trains.
    let mut scalar = vec![(Baseline::SqlSummed, summed_config(&cfg)?, None)];
    if !weights.is_empty() {
        let file = weighted_config(&cfg, &weights)?;
        scalar.push((
            Baseline::SqlWeighted,
            file,
            Some(weighted_description(&cfg, &weights)),
        ));
    }
    let scalar = scalar
        .into_iter()
        .map(|(b, file, description)| {
            let wanted = RunConfig::validate(file)?;
            check_reusable(&dir(run_dir).join(b.name()), &wanted, b)?;
            Ok((b, wanted, description))
        })
        .collect::<Result<Vec<_>>>()?;
    let opts = EvalOptions::from_config(&cfg);
    let pretrain = Phase::Pretrain.name();
    let (pre_ck, pre) = phase_weights(run_dir, &pretrain)?;
    let pre_steps = cfg.file.budgets.pretrain_env_steps;
    let mut evaluated = Vec::new();
    for (b, wanted, description) in scalar {
        let b_dir = dir(run_dir).join(b.name());
        train(exe, &wanted, &b_dir, b, extra_up_args)?;
        let (ck, w) = phase_weights(&b_dir, &pretrain)?;
        let description = description.unwrap_or_else(|| b.describe().into());
        evaluated.push(evaluate(
            run_dir,
            &cfg,
            b,
            description,
            ck,
            &w,
            psqd_env_steps(&cfg),
            opts,
        )?);
    }
    for b in [Baseline::SqlComposition, Baseline::LowestAlone] {
        evaluated.push(evaluate(
            run_dir,
            &cfg,
            b,
            b.describe().into(),
            pre_ck.clone(),
            &pre,
            pre_steps,
            opts,
        )?);
    }
    let (results, records): (Vec<BaselineResult>, Vec<_>) = evaluated.into_iter().unzip();
    if cfg.file.env == "point-nav" {
        let final_phase = &psqd_run::phase::last_eval(cfg.n()).name();
        let psqd = crate::eval::read_records(&crate::eval::records_path(run_dir, final_phase))?;
        let mut panels = vec![Panel {
            phase: format!("PSQD {final_phase}"),
            episodes: psqd,
        }];
        panels.extend(results.iter().zip(records).map(|(r, episodes)| Panel {
            phase: r.name.clone(),
            episodes,
        }));
        draw_trajectories(&panels, &dir(run_dir).join(TRAJECTORIES))?;
    }
    write_summary(run_dir, &results)?;
    Ok(results)
}

/// Refuses a run already in `dir` that learns from another reward (other weights) than
/// `wanted`, rather than reuse or resume it.
fn check_reusable(dir: &Path, wanted: &RunConfig, baseline: Baseline) -> Result<()> {
    if !RunDir::new(dir).config().is_file() {
        return Ok(());
    }
    let had = RunConfig::load(dir)?;
    if had.file.subtasks != wanted.file.subtasks {
        bail!(
            "{} was trained on another reward ({}); remove it to train {} on {}",
            dir.display(),
            reward_text(&had),
            baseline.name(),
            reward_text(wanted)
        );
    }
    Ok(())
}

/// Trains `baseline`'s run of `wanted` in `dir` unless it is already complete: a fresh `up`,
/// or `up --resume` of one that stopped.
fn train(
    exe: &Path,
    wanted: &RunConfig,
    dir: &Path,
    baseline: Baseline,
    extra: &[String],
) -> Result<()> {
    if crate::summary::is_complete(dir) {
        eprintln!("psqd: {} is complete; reusing its nets", dir.display());
        return Ok(());
    }
    let mut cmd = std::process::Command::new(exe);
    cmd.arg("up");
    if RunDir::new(dir).state().exists() {
        cmd.arg("--resume").arg(dir);
    } else {
        if let Some(parent) = dir.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        let config = dir.with_extension("toml");
        psqd_core::durable::write_atomic(&config, wanted.to_toml().as_bytes())
            .with_context(|| format!("writing {}", config.display()))?;
        cmd.arg("--config").arg(&config).arg("--run-dir").arg(dir);
    }
    cmd.args(extra);
    eprintln!(
        "psqd: training the {} baseline on {} ({} env steps) in {}",
        baseline.name(),
        reward_text(wanted),
        wanted.file.budgets.pretrain_env_steps,
        dir.display()
    );
    let status = cmd
        .status()
        .with_context(|| format!("starting {}", exe.display()))?;
    if !status.success() {
        bail!(
            "the {} baseline run in {} failed ({status}); `coordinator baselines` resumes it",
            baseline.name(),
            dir.display()
        );
    }
    Ok(())
}

/// What a one-subtask run learns from, as its config writes it.
fn reward_text(cfg: &RunConfig) -> String {
    let s = &cfg.file.subtasks[0];
    match &s.reward {
        None => s.name.clone(),
        Some(RewardRef::Name(n)) => n.clone(),
        Some(RewardRef::Index(i)) => format!("component {i}"),
        Some(RewardRef::Weighted(w)) => weighed(w.iter().map(|(n, &w)| (w, n))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A phase's tag finds its newest checkpoint, a directory's own name that checkpoint, and
    /// anything else is an error that names the phase.
    #[test]
    fn phase_weights_takes_a_phase_tag_or_a_checkpoint_directory() {
        use psqd_core::Rng;
        use psqd_core::nn::{Activation, Mlp, MlpSpec};
        use psqd_learner::checkpoint::{CHECKPOINT_FORMAT, CheckpointState, write};
        use psqd_learner::replay::ReplayBuffer;
        let run = std::env::temp_dir().join(format!("psqd-phase-weights-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&run);
        let root = run.join("checkpoints");
        let spec = MlpSpec {
            input_dim: 3,
            hidden: vec![4],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        let mut replay = ReplayBuffer::new(1, 2, 1, 4).unwrap();
        replay
            .push(&[0.5], &[0.1, 0.2], &[-1.0], &[false], &[0.6])
            .unwrap();
        let put = |tag: &str, version: u64| {
            let net = Mlp::new(spec.clone(), &mut Rng::new(version)).unwrap();
            let weights = WeightsSnapshot::of_nets(version, vec![("q/a".into(), net)]);
            let state = CheckpointState {
                format: CHECKPOINT_FORMAT,
                phase: "pretrain".into(),
                phase_complete: tag == "pretrain",
                phase_env_steps: 1,
                phase_updates: 1,
                updates: vec![1],
                weights_version: version,
                unix_ms: 1,
            };
            write(&root, tag, &state, &weights, &replay, b"s").unwrap()
        };
        let periodic = put("periodic", 1);
        let pretrain = put("pretrain", 2);
        let (ck, w) = phase_weights(&run, "pretrain").unwrap();
        assert_eq!((ck, w.version), (pretrain, 2));
        let name = periodic.file_name().unwrap().to_str().unwrap();
        let (ck, w) = phase_weights(&run, name).unwrap();
        assert_eq!((ck, w.version), (periodic, 1));
        for missing in ["adapt[2]", "", "000099-periodic"] {
            let err = phase_weights(&run, missing).unwrap_err().to_string();
            assert!(err.contains("no checkpoint of phase"), "{missing:?}: {err}");
        }
        std::fs::remove_dir_all(&run).unwrap();
    }

    #[test]
    fn the_summed_run_trains_one_subtask_for_the_whole_psqd_budget() {
        let cfg = RunConfig::default_with(&[]).unwrap();
        assert_eq!(psqd_env_steps(&cfg), 30_000 + 2 * 15_000);
        let file = summed_config(&cfg).unwrap();
        let summed = RunConfig::validate(file).unwrap();
        assert_eq!(summed.n(), 1);
        assert_eq!(summed.spec.subtasks, [SUMMED]);
        assert_eq!(summed.file.budgets.pretrain_env_steps, 60_000);
        assert_eq!(summed.file.subtasks[0].reward_scale, Some(3.0));
        assert_eq!(summed.file.listen.port(), 0);
        let offline = RunConfig::default_with(&["budgets.adapt_offline=true".into()]).unwrap();
        assert_eq!(
            psqd_env_steps(&offline),
            30_000,
            "offline adaptation steps no env"
        );
    }

    /// The weighted run learns `Σ_i w_i r_i` of the PSQD run's subtasks by component, with the
    /// summed run's budget and temperature; weights that cannot weigh the task are refused.
    #[test]
    fn the_weighted_run_learns_the_subtasks_rewards_weighed() {
        use psqd_run::task::Reward;
        let cfg = RunConfig::default_with(&[]).unwrap();
        let file = weighted_config(&cfg, &[4.0, 1.0, 0.0]).unwrap();
        let weighted = RunConfig::validate(file).unwrap();
        assert_eq!(weighted.spec.subtasks, [WEIGHTED]);
        // obstacle is component 0, top_reach 1; side_reach weighed 0 is left out.
        assert_eq!(
            weighted.task.rewards,
            [Reward::weighted(vec![(0, 4.0), (1, 1.0)]).unwrap()]
        );
        assert_eq!(weighted.file.budgets.pretrain_env_steps, 60_000);
        assert_eq!(weighted.file.subtasks[0].reward_scale, Some(3.0));
        assert_eq!(weighted.file.learner_listen.port(), 0);
        // Weights [1, 1, 1] are the summed reward: the same value on every step, and terminal
        // where `summed` is (with the obstacle).
        let ones = RunConfig::validate(weighted_config(&cfg, &[1.0; 3]).unwrap()).unwrap();
        let r = &ones.task.rewards[0];
        for (rewards, terminals) in [
            ([-11.0f32, -1.0, -1.0, -1.0], [true, false, false, false]),
            ([-0.25, 0.0, -1.0, 0.0], [false, false, false, false]),
        ] {
            let summed: f32 = rewards[..3].iter().sum();
            assert_eq!(r.of(&rewards), summed);
            assert_eq!(r.terminal(&terminals), terminals[0]);
        }
        assert_eq!(
            weighted_description(&cfg, &[4.0, 1.0, 1.0]),
            "SQL on 4·obstacle + 1·top_reach + 1·side_reach, same env-step budget"
        );
        for bad in [&[1.0, 1.0][..], &[0.0, 0.0, 0.0], &[]] {
            assert!(weighted_config(&cfg, bad).is_err(), "{bad:?}");
        }
    }

    /// A served environment's `summed` is a component its server declared; without one the
    /// baseline is refused, naming what the server has.
    #[test]
    fn a_served_env_trains_the_summed_baseline_on_its_declared_summed_component() {
        let text = |rewards: &str| {
            format!(
                "env = \"lander\"\n\
                 [env_server]\ncommand = [\"python3\", \"serve.py\"]\n\
                 [env_server.spec]\nname = \"Lander-v0\"\nobs_dim = 8\naction_dim = 2\n\
                 rewards = [{rewards}]\nhorizon = 1000\n\
                 action_low = [-1.0, -1.0]\naction_high = [1.0, 1.0]\n\
                 [[subtasks]]\nname = \"outcome\"\nepsilon = 1.0\n\
                 [[subtasks]]\nname = \"fuel\"\nreward_scale = 10.0\n"
            )
        };
        let cfg = |rewards: &str| {
            RunConfig::validate(RunConfig::parse(&text(rewards), &[]).unwrap()).unwrap()
        };
        let with = cfg(r#""outcome", "fuel", "summed""#);
        assert_eq!(with.env_rewards(), ["outcome", "fuel", "summed"]);
        let summed = RunConfig::validate(summed_config(&with).unwrap()).unwrap();
        assert_eq!(summed.spec.subtasks, [SUMMED]);
        assert_eq!(summed.task.rewards, [psqd_run::task::Reward::component(2)]);
        assert_eq!(summed.file.subtasks[0].reward_scale, Some(10.0));
        assert_eq!(summed.file.env_server, with.file.env_server);
        let err = summed_config(&cfg(r#""outcome", "fuel""#))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no reward component \"summed\"") && err.contains("outcome, fuel"),
            "{err}"
        );
    }

    #[test]
    fn the_table_has_psqd_and_every_baseline_in_one_row_each() {
        use crate::eval::Named;
        let cfg = RunConfig::default_with(&[]).unwrap();
        let e = |phase: &str, v: u64| EvalResult {
            phase: phase.into(),
            level: 3,
            episodes: 110,
            violation_episodes: v,
            success_episodes: 100,
            violation_steps: v * 2,
            returns: Named(vec![
                ("obstacle".into(), -1.0),
                ("top_reach".into(), -20.0),
                ("side_reach".into(), -30.0),
            ]),
            fixed_starts: Vec::new(),
            weights_version: 1,
            random_starts: 100,
            seed: 1,
            fallback_steps: 0,
            fallback_episodes: 0,
            fallback_levels: Vec::new(),
        };
        let b = BaselineResult {
            name: "sql_composition".into(),
            description: Baseline::SqlComposition.describe().into(),
            env_steps: 30_000,
            checkpoint: "c".into(),
            eval: e("sql_composition", 7),
        };
        let t = comparison_table(&cfg, &[e("zero_shot_eval", 0), e("final_eval", 1)], &[b]);
        let rows: Vec<&str> = t.lines().collect();
        assert_eq!(rows.len(), 5, "{t}");
        assert!(rows[2].starts_with("| PSQD zero-shot | 110 | 0 | 0 | 100 | -1.00 |"));
        assert!(rows[3].starts_with("| PSQD adapted | 110 | 1 | 2 |"));
        assert!(
            rows[4].starts_with("| sql_composition (sum of the pre-trained Qs"),
            "{t}"
        );
        assert!(rows[4].contains("| 7 | 14 |"));
        assert!(rows.iter().all(|r| r.matches('|').count() == 9));
    }
}
