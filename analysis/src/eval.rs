//! Evaluation (`docs/algorithm.md`, "Evaluation"): the agent of a phase, from the fixed starts and from random
//! starts, with per-subtask mean returns, the top subtask's violations and the success count.
//! Runs in the coordinator's process on the nets of the checkpoint that ended the phase.
//!
//! Every episode is kept whole ([`EpisodeRecord`], written to `eval/<phase>.jsonl`): its start,
//! every state and action, per-subtask returns, violation steps and the step of the first
//! violation. The aggregates of [`EvalResult`] are computed from those records and nothing else,
//! and [`replay_record`] re-runs a record's actions in a fresh environment, so a stored episode can
//! be checked against the summary and a failure looked at step by step.

use anyhow::{Context, Result, bail};
use psqd_actors::env::{Env, make_task_env};
use psqd_core::acting::episode_rng;
use psqd_core::policy::ArbiterPolicy;
use psqd_core::weights::WeightsSnapshot;
use psqd_run::RunConfig;
use psqd_run::RunDir;
use psqd_run::acting::{Slack, recipe};
pub use psqd_run::records::{
    EpisodeRecord, EvalResult, Fallback, FixedStartResult, Named, StartKind,
};
use std::path::{Path, PathBuf};

/// An evaluation: the aggregates and every episode they came from.
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub result: EvalResult,
    pub episodes: Vec<EpisodeRecord>,
}

/// How many random starts, from which seed (defaults: the run config's `[eval]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EvalOptions {
    pub random_starts: usize,
    pub seed: u64,
}

impl EvalOptions {
    pub fn from_config(cfg: &RunConfig) -> Self {
        Self {
            random_starts: cfg.file.eval.random_starts,
            seed: cfg.file.eval.seed,
        }
    }
}

/// Whether a step ends an evaluation episode: truncation, the environment's own end, or the
/// highest-priority terminal (in evaluation the top terminal ends the episode).
fn episode_ends(env: &dyn Env, truncated: bool, top_terminal: bool) -> bool {
    truncated || top_terminal || env.is_over()
}

/// Takes one step with `action` and writes it into `rec` (action, state, violation) and
/// `returns`; says whether the episode ends there. Evaluation and replay share it.
fn record_step(
    cfg: &RunConfig,
    env: &mut dyn Env,
    action: &[f32],
    rec: &mut EpisodeRecord,
    returns: &mut [f64],
) -> Result<bool> {
    let step = env.step(action)?;
    for (i, r) in cfg.task.rewards.iter().enumerate() {
        returns[i] += f64::from(r.of(step.rewards));
    }
    let (truncated, top_terminal, violation) = (
        step.truncated,
        cfg.task.rewards[0].terminal(step.terminals),
        step.violation,
    );
    rec.states.push(step.obs.to_vec());
    rec.actions.push(action.to_vec());
    if violation {
        rec.violation_steps += 1;
        rec.first_violation_step.get_or_insert(env.t());
    }
    Ok(episode_ends(env, truncated, top_terminal))
}

/// Evaluates the arbiter over subtasks `0..level` of `weights` with the run's `[eval]` settings.
pub fn evaluate(
    cfg: &RunConfig,
    weights: &WeightsSnapshot,
    level: usize,
    phase: &str,
) -> Result<Evaluation> {
    evaluate_with(cfg, weights, level, phase, EvalOptions::from_config(cfg))
}

/// Evaluates the arbiter over subtasks `0..level` of `weights`: the fixed starts, then
/// `opts.random_starts` episodes whose starts `reset` draws from seeds `opts.seed + 1, + 2, …`.
/// Each episode acts with [`episode_rng`]`(opts.seed, level, episode)`, so the same options replay the
/// same episodes, and any one episode can be replayed alone.
pub fn evaluate_with(
    cfg: &RunConfig,
    weights: &WeightsSnapshot,
    level: usize,
    phase: &str,
    opts: EvalOptions,
) -> Result<Evaluation> {
    let levels: Vec<usize> = (0..level).collect();
    let mut policy = recipe(cfg, Slack::Agent).build(weights, &levels)?;
    evaluate_policy(cfg, &mut policy, level, phase, opts, weights.version)
}

/// Evaluates any acting policy as the level-`level` agent of `cfg`'s task: the same starts,
/// acting streams, returns (the run's subtasks), violations and success test as
/// [`evaluate_with`]. The baselines are evaluated through it, so that they and PSQD meet
/// exactly the same episodes.
pub fn evaluate_policy(
    cfg: &RunConfig,
    policy: &mut ArbiterPolicy,
    level: usize,
    phase: &str,
    opts: EvalOptions,
    weights_version: u64,
) -> Result<Evaluation> {
    let mut env = make_task_env(cfg)?;
    let n = cfg.n();
    let mut run_episode = |env: &mut dyn Env,
                           episode: usize,
                           start: Option<&[f32]>,
                           seed: u64|
     -> Result<EpisodeRecord> {
        let obs = match start {
            Some(s) => env.reset_to(s)?.to_vec(),
            None => env.reset(seed)?.to_vec(),
        };
        let mut rec = EpisodeRecord {
            phase: phase.to_owned(),
            level,
            episode,
            start_kind: if start.is_some() {
                StartKind::Fixed
            } else {
                StartKind::Random
            },
            reset_seed: start.is_none().then_some(seed),
            ..EpisodeRecord::unplayed(obs)
        };
        let mut rng = episode_rng(opts.seed, level, episode);
        let mut action = vec![0.0f32; cfg.spec.action_dim];
        let mut returns = vec![0.0f64; n];
        let levels = policy.levels();
        loop {
            let obs = rec.states.last().expect("the start is recorded");
            let acted = policy.act(obs, &mut rng, &mut action)?;
            if acted.level < levels {
                rec.fallbacks.push(Fallback {
                    step: rec.actions.len() as u32,
                    level: acted.level,
                });
            }
            if record_step(cfg, env, &action, &mut rec, &mut returns)? {
                rec.steps = env.t();
                rec.returns = named(cfg, &returns);
                rec.success = env.success(level);
                return Ok(rec);
            }
        }
    };
    let mut episodes = Vec::new();
    for start in cfg.fixed_starts() {
        let i = episodes.len();
        episodes.push(run_episode(env.as_mut(), i, Some(&start), 0)?);
    }
    for i in 0..opts.random_starts {
        let e = episodes.len();
        episodes.push(run_episode(
            env.as_mut(),
            e,
            None,
            opts.seed.wrapping_add(1 + i as u64),
        )?);
    }
    let result = summarize(cfg, phase, level, weights_version, opts, &episodes);
    Ok(Evaluation { result, episodes })
}

/// The aggregates of `summary.json` from the episode records alone.
pub fn summarize(
    cfg: &RunConfig,
    phase: &str,
    level: usize,
    weights_version: u64,
    opts: EvalOptions,
    episodes: &[EpisodeRecord],
) -> EvalResult {
    let n = cfg.n();
    let count = episodes.len().max(1) as f64;
    let mut fallback_levels = vec![0u64; level.saturating_sub(1)];
    for f in episodes.iter().flat_map(|e| &e.fallbacks) {
        if let Some(c) = f
            .level
            .checked_sub(1)
            .and_then(|k| fallback_levels.get_mut(k))
        {
            *c += 1;
        }
    }
    let mean: Vec<f64> = (0..n)
        .map(|i| episodes.iter().map(|e| e.returns.0[i].1).sum::<f64>() / count)
        .collect();
    EvalResult {
        phase: phase.to_owned(),
        level,
        episodes: episodes.len() as u64,
        violation_episodes: episodes.iter().filter(|e| e.violation_steps > 0).count() as u64,
        success_episodes: episodes.iter().filter(|e| e.success).count() as u64,
        violation_steps: episodes.iter().map(|e| e.violation_steps).sum(),
        returns: named(cfg, &mean),
        fixed_starts: episodes
            .iter()
            .filter(|e| e.start_kind == StartKind::Fixed)
            .map(|e| FixedStartResult {
                start: e.start.clone(),
                violation_steps: e.violation_steps,
                final_obs: e.states.last().cloned().unwrap_or_default(),
                steps: e.steps,
                returns: e.returns.clone(),
                success: e.success,
            })
            .collect(),
        weights_version,
        random_starts: opts.random_starts,
        seed: opts.seed,
        fallback_steps: episodes.iter().map(|e| e.fallbacks.len() as u64).sum(),
        fallback_episodes: episodes.iter().filter(|e| !e.fallbacks.is_empty()).count() as u64,
        fallback_levels,
    }
}

/// Re-runs a record's actions from its start in a fresh environment and returns the episode
/// the environment produces (states, returns, violations, success recomputed). A record whose
/// stored states differ from the re-run's is an error naming the first differing step.
pub fn replay_record(cfg: &RunConfig, rec: &EpisodeRecord) -> Result<EpisodeRecord> {
    let mut env = make_task_env(cfg)?;
    let n = cfg.n();
    let mut out = EpisodeRecord {
        phase: rec.phase.clone(),
        level: rec.level,
        episode: rec.episode,
        start_kind: rec.start_kind,
        reset_seed: rec.reset_seed,
        start: rec.start.clone(),
        ..EpisodeRecord::unplayed(env.reset_to(&rec.start)?.to_vec())
    };
    let mut returns = vec![0.0f64; n];
    for (t, a) in rec.actions.iter().enumerate() {
        let ends = record_step(cfg, env.as_mut(), a, &mut out, &mut returns)?;
        if rec.states.get(t + 1) != out.states.last() {
            bail!(
                "episode {} of {}: step {} reaches {:?}, the record says {:?}",
                rec.episode,
                rec.phase,
                t + 1,
                out.states.last(),
                rec.states.get(t + 1)
            );
        }
        if ends {
            if t + 1 != rec.actions.len() {
                bail!(
                    "episode {} of {}: it ends at step {} but the record has {} actions",
                    rec.episode,
                    rec.phase,
                    t + 1,
                    rec.actions.len()
                );
            }
            break;
        }
    }
    out.steps = env.t();
    out.returns = named(cfg, &returns);
    out.success = env.success(rec.level);
    // Where the arbiter fell back is the policy's, which a replay of the actions does not run.
    out.fallbacks = rec.fallbacks.clone();
    Ok(out)
}

/// `DIR/eval/<phase>.jsonl`.
pub fn records_path(dir: &Path, phase: &str) -> PathBuf {
    RunDir::new(dir).eval_records_named(phase)
}

/// The record a tool is pointed at: a phase's own (`final_eval`, …, under `dir`), or any
/// `.jsonl` record by its path, such as a re-evaluation's (`coordinator eval --out`).
pub fn records_named(dir: &Path, phase_or_file: &str) -> PathBuf {
    if phase_or_file.ends_with(".jsonl") {
        PathBuf::from(phase_or_file)
    } else {
        records_path(dir, phase_or_file)
    }
}

/// Writes the records of one evaluation, one JSON object per line, to a new file that then
/// replaces `eval/<phase>.jsonl` (a crash leaves the old file or the new one, never half).
pub fn write_records(dir: &Path, phase: &str, episodes: &[EpisodeRecord]) -> Result<PathBuf> {
    let path = records_path(dir, phase);
    let parent = path.parent().expect("records_path has a parent");
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let mut text = Vec::new();
    for e in episodes {
        serde_json::to_writer(&mut text, e).expect("plain data serialises");
        text.push(b'\n');
    }
    // Like every file a run replaces whole: a fresh temporary name, fsynced, renamed, and the
    // directory fsynced.
    psqd_core::durable::write_atomic(&path, &text)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// Reads `eval/<phase>.jsonl` back; a torn last line (a crash mid-write of an older format) is
/// skipped, any other bad line is an error naming it.
pub fn read_records(path: &Path) -> Result<Vec<EpisodeRecord>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        match serde_json::from_str(line) {
            Ok(r) => out.push(r),
            Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => break,
            Err(e) => bail!("{} line {}: {e}", path.display(), i + 1),
        }
    }
    Ok(out)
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
    fn a_record_is_named_by_its_phase_or_by_its_path() {
        let run = Path::new("runs/arm0");
        assert_eq!(
            records_named(run, "final_eval"),
            run.join("eval").join("final_eval.jsonl")
        );
        let other = "runs/arm0/reeval/seed99-episodes1000-level2/eval/final_eval.jsonl";
        assert_eq!(records_named(run, other), PathBuf::from(other));
    }

    fn untrained(cfg: &RunConfig) -> WeightsSnapshot {
        Learner::new(cfg.file.learner.clone(), cfg.spec.clone())
            .unwrap()
            .snapshot(1)
    }

    #[test]
    fn evaluates_untrained_nets_from_every_start_with_consistent_counts() {
        let cfg = RunConfig::default_with(&["eval.random_starts=3".into()]).unwrap();
        let ev = evaluate(&cfg, &untrained(&cfg), 3, "zero_shot_eval").unwrap();
        let r = &ev.result;
        assert_eq!(r.episodes, 13);
        assert_eq!(ev.episodes.len(), 13);
        assert_eq!(r.fixed_starts.len(), 10);
        assert!(r.violation_episodes <= r.episodes);
        assert!(r.success_episodes <= r.episodes);
        let fixed_viol: u64 = r.fixed_starts.iter().map(|f| f.violation_steps).sum();
        assert!(fixed_viol <= r.violation_steps);
        assert_eq!(r.returns.0.len(), 3);
        for f in &r.fixed_starts {
            assert!(f.steps >= 1 && f.steps <= 101);
            // Top-reach return counts the steps below y = 7.
            let top = f.returns.get("top_reach").unwrap();
            assert!((-101.0..=0.0).contains(&top));
            let [x, y] = [f.final_obs[0], f.final_obs[1]];
            assert_eq!(f.success, x >= 7.0 && y >= 7.0);
        }
        let json = serde_json::to_value(r).unwrap();
        assert!(json["returns"]["side_reach"].is_number());
        assert!(json["success_episodes"].is_number());
        assert_eq!(
            json["fixed_starts"][0]["start"],
            serde_json::json!([-8.0, -9.0])
        );
    }

    /// A record holds the whole episode: the start, a state after every step, an action per
    /// step, and the first violation names the state inside the obstacle.
    #[test]
    fn records_hold_every_state_and_action_and_the_first_violation() {
        let cfg = RunConfig::default_with(&["eval.random_starts=20".into()]).unwrap();
        let ev = evaluate(&cfg, &untrained(&cfg), 2, "eval[2]").unwrap();
        let obstacle = psqd_actors::env::point_nav::Obstacle::default();
        let mut violating = 0;
        for (i, e) in ev.episodes.iter().enumerate() {
            assert_eq!(e.episode, i);
            assert_eq!(e.states.len(), e.steps as usize + 1);
            assert_eq!(e.actions.len(), e.steps as usize);
            assert_eq!(e.states[0], e.start);
            assert_eq!(e.start_kind == StartKind::Fixed, i < 10);
            let inside: Vec<usize> = (1..e.states.len())
                .filter(|&t| obstacle.contains(e.states[t][0], e.states[t][1]))
                .collect();
            assert_eq!(e.violation_steps, inside.len() as u64);
            assert_eq!(
                e.first_violation_step.map(|t| t as usize),
                inside.first().copied()
            );
            if let Some(t) = e.first_violation_step {
                // The top terminal ends an evaluation episode at its first violation.
                assert_eq!(t, e.steps);
                violating += 1;
            }
            let last = e.states.last().unwrap();
            assert_eq!(e.success, last[1] >= 7.0, "level 2: the top reached");
        }
        assert_eq!(violating as u64, ev.result.violation_episodes);
    }

    /// Re-running every stored episode's actions in a fresh environment reproduces its states,
    /// and the aggregates recomputed from the re-runs equal the summary's.
    #[test]
    fn records_recomputed_from_their_actions_agree_with_the_summary() {
        let cfg = RunConfig::default_with(&["eval.random_starts=15".into()]).unwrap();
        let ev = evaluate(&cfg, &untrained(&cfg), 3, "final_eval").unwrap();
        let dir = std::env::temp_dir().join(format!("psqd-eval-records-{}", std::process::id()));
        let path = write_records(&dir, "final_eval", &ev.episodes).unwrap();
        let back = read_records(&path).unwrap();
        assert_eq!(back, ev.episodes);
        let rerun: Vec<EpisodeRecord> = back
            .iter()
            .map(|r| replay_record(&cfg, r).unwrap())
            .collect();
        assert_eq!(rerun, ev.episodes);
        let opts = EvalOptions::from_config(&cfg);
        let again = summarize(
            &cfg,
            "final_eval",
            3,
            ev.result.weights_version,
            opts,
            &rerun,
        );
        assert_eq!(again, ev.result);
        // A tampered record is caught at the step it was changed.
        let mut bad = back[0].clone();
        bad.states[3][0] += 0.5;
        let err = replay_record(&cfg, &bad).unwrap_err().to_string();
        assert!(err.contains("step 3"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The arm's records store each start as the pose's observation at rest; they replay too.
    #[test]
    fn arm_records_replay_from_their_stored_starts() {
        let cfg = RunConfig::from_toml(
            "env = \"planar-arm\"\n[[subtasks]]\nname = \"avoid\"\nepsilon = 1.0\n[[subtasks]]\nname = \"reach\"\n\
             [learner]\nhidden = [16]\n[learner.sampler]\nkind = \"asvgd\"\nhidden = [16]\n\
             value_particles = 4\n[eval]\nrandom_starts = 2\n",
            &[],
        )
        .unwrap();
        let ev = evaluate(&cfg, &untrained(&cfg), 2, "final_eval").unwrap();
        assert_eq!(ev.episodes.len(), 12);
        for r in &ev.episodes {
            assert_eq!(r.start.len(), 6);
            assert_eq!(replay_record(&cfg, r).unwrap(), *r);
        }
    }

    #[test]
    fn same_options_replay_the_same_episodes_and_another_seed_other_starts() {
        let cfg = RunConfig::default_with(&[]).unwrap();
        let w = untrained(&cfg);
        let opts = EvalOptions {
            random_starts: 4,
            seed: 99,
        };
        let a = evaluate_with(&cfg, &w, 3, "final_eval", opts).unwrap();
        let b = evaluate_with(&cfg, &w, 3, "final_eval", opts).unwrap();
        assert_eq!(a.episodes, b.episodes);
        let c =
            evaluate_with(&cfg, &w, 3, "final_eval", EvalOptions { seed: 100, ..opts }).unwrap();
        assert_ne!(a.episodes[10].start, c.episodes[10].start);
        assert_eq!(a.result.seed, 99);
        assert_eq!(a.result.random_starts, 4);
    }

    #[test]
    fn a_torn_last_line_is_skipped_and_a_bad_middle_line_is_an_error() {
        let cfg = RunConfig::default_with(&["eval.random_starts=1".into()]).unwrap();
        let ev = evaluate(&cfg, &untrained(&cfg), 3, "final_eval").unwrap();
        let dir = std::env::temp_dir().join(format!("psqd-eval-torn-{}", std::process::id()));
        let path = write_records(&dir, "final_eval", &ev.episodes[..3]).unwrap();
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("{\"phase\": \"final_ev");
        std::fs::write(&path, &text).unwrap();
        assert_eq!(read_records(&path).unwrap().len(), 3);
        let broken = text.replacen("{", "[", 1);
        std::fs::write(&path, broken).unwrap();
        assert!(
            read_records(&path)
                .unwrap_err()
                .to_string()
                .contains("line 1")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
