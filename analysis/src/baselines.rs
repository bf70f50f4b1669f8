//! The baselines a PSQD run is compared with (`docs/operations.md`, "Baselines"), on the same
//! budget and the very same evaluation episodes:
//!
//! - `sql_summed`: soft Q-learning of one Q on the summed reward (the environment's `summed`
//!   subtask), trained by a run of its own for as many environment steps as the PSQD run took
//!   in all (pre-training and every online adaptation);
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
use psqd_run::config::{RunConfig, RunConfigFile, SubtaskConfig};
use psqd_run::{Phase, RunDir};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

/// The environment subtask whose reward is the task's rewards summed.
pub const SUMMED: &str = "summed";

/// One baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    SqlSummed,
    SqlComposition,
    LowestAlone,
}

impl Baseline {
    /// Every baseline, in the order of the report's table.
    pub const ALL: [Baseline; 3] = [
        Baseline::SqlSummed,
        Baseline::SqlComposition,
        Baseline::LowestAlone,
    ];

    /// Its name in file names, `summary.json` and the report.
    pub fn name(self) -> &'static str {
        match self {
            Baseline::SqlSummed => "sql_summed",
            Baseline::SqlComposition => "sql_composition",
            Baseline::LowestAlone => "lowest_alone",
        }
    }

    /// One line saying what it is.
    pub fn describe(self) -> &'static str {
        match self {
            Baseline::SqlSummed => "SQL on the summed reward, same env-step budget",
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
/// subtask `summed`, pre-trained for [`psqd_env_steps`]. Its temperature is that of the PSQD
/// run's lowest-priority subtask (the goal it must reach), its value estimator the learner's
/// default, and it listens on free loopback ports so that it can run beside anything.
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
    let last = cfg.file.subtasks.last().expect("a run has a subtask");
    let mut file = cfg.file.clone();
    file.subtasks = vec![SubtaskConfig {
        name: SUMMED.into(),
        epsilon: None,
        adapt_epsilon: None,
        value_estimator: None,
        reward_scale: last.reward_scale,
        ..Default::default()
    }];
    file.budgets.pretrain_env_steps = psqd_env_steps(cfg);
    file.listen = SocketAddr::from(([127, 0, 0, 1], 0));
    file.learner_listen = SocketAddr::from(([127, 0, 0, 1], 0));
    file.metrics_listen = SocketAddr::from(([127, 0, 0, 1], 0));
    Ok(file)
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
        Baseline::SqlSummed => PolicyRecipe {
            subtasks: vec![SUMMED.into()],
            eps: Vec::new(),
            ..recipe(cfg, Slack::Agent)
        }
        .build(weights, &[0])?,
    })
}

/// Evaluates `baseline` from `weights` on the PSQD run's final evaluation episodes, writes its
/// records to `RUN_DIR/baselines/eval/<name>.jsonl`, and returns its result and records.
pub fn evaluate(
    run_dir: &Path,
    cfg: &RunConfig,
    baseline: Baseline,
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
        description: baseline.describe().into(),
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
/// with the `coordinator` binary `exe` (in `RUN_DIR/baselines/sql_summed`, resumed or reused if
/// an earlier call got that far), evaluates all three, and writes
/// `RUN_DIR/baselines/summary.json`. The report's section follows from that file.
pub fn run(exe: &Path, run_dir: &Path, extra_up_args: &[String]) -> Result<Vec<BaselineResult>> {
    let cfg = RunConfig::load(run_dir)?;
    let opts = EvalOptions::from_config(&cfg);
    let pretrain = Phase::Pretrain.name();
    let (pre_ck, pre) = phase_weights(run_dir, &pretrain)?;
    let pre_steps = cfg.file.budgets.pretrain_env_steps;
    let summed_dir = dir(run_dir).join(Baseline::SqlSummed.name());
    train_summed(exe, &cfg, &summed_dir, extra_up_args)?;
    let (ck, w) = phase_weights(&summed_dir, &pretrain)?;
    let mut evaluated = vec![evaluate(
        run_dir,
        &cfg,
        Baseline::SqlSummed,
        ck,
        &w,
        psqd_env_steps(&cfg),
        opts,
    )?];
    for b in [Baseline::SqlComposition, Baseline::LowestAlone] {
        evaluated.push(evaluate(
            run_dir,
            &cfg,
            b,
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

/// Trains the summed-reward run in `dir` unless it is already complete: a fresh `up`, or
/// `up --resume` of one that stopped.
fn train_summed(exe: &Path, cfg: &RunConfig, dir: &Path, extra: &[String]) -> Result<()> {
    if crate::summary::is_complete(dir) {
        eprintln!("psqd: {} is complete; reusing its nets", dir.display());
        return Ok(());
    }
    let mut cmd = std::process::Command::new(exe);
    cmd.arg("up");
    if RunDir::new(dir).state().exists() {
        cmd.arg("--resume").arg(dir);
    } else {
        let file = summed_config(cfg)?;
        let summed = RunConfig::validate(file)?;
        if let Some(parent) = dir.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        let config = dir.with_extension("toml");
        psqd_core::durable::write_atomic(&config, summed.to_toml().as_bytes())
            .with_context(|| format!("writing {}", config.display()))?;
        cmd.arg("--config").arg(&config).arg("--run-dir").arg(dir);
    }
    cmd.args(extra);
    eprintln!(
        "psqd: training the summed-reward baseline ({} env steps) in {}",
        psqd_env_steps(cfg),
        dir.display()
    );
    let status = cmd
        .status()
        .with_context(|| format!("starting {}", exe.display()))?;
    if !status.success() {
        bail!(
            "the summed-reward baseline run in {} failed ({status}); `coordinator baselines` \
             resumes it",
            dir.display()
        );
    }
    Ok(())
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
        assert_eq!(summed.reward_index, [2]);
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
