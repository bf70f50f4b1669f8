//! The figures of a run directory: reads what the run wrote (its config, `eval/<phase>.jsonl`,
//! the phase-end checkpoints, `metrics.jsonl`), draws every figure that applies to its
//! environment into `OUT/plots/`, and lists what was drawn and what could not be in
//! `OUT/plots/index.json`, which `report.md`'s "Figures" section is written from.
//!
//! A figure that cannot be drawn never stops the others, and drawing never touches the run's
//! results: callers write `summary.json` and `report.md` first, then draw.

use super::arm::draw_arm_poses;
use super::curves::{Curves, draw_learning_curves};
use super::heatmaps::{QGrid, RESOLUTION, draw_q_heatmap, file_name};
use super::trajectories::{Panel, draw_trajectories};
use crate::eval::{EpisodeRecord, StartKind, read_records, records_path};
use anyhow::{Context, Result};
use psqd_run::Phase;
use psqd_run::RunConfig;
use psqd_run::RunDir;
use psqd_run::phase::successor;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The folder of a results directory that holds the figures.
pub use psqd_run::run_dir::PLOTS_DIR;
/// What was drawn, in [`PLOTS_DIR`].
pub const INDEX: &str = "index.json";

/// The point-nav states of the heat maps: two of the fixed starts — (−2, 0) inside the U and
/// (0, −9) below it, where the way round the U begins — and (2.95, −3.6), 0.05 from the inner
/// face of the right leg, where most actions would enter the obstacle.
pub const HEATMAP_STATES: [[f32; 2]; 3] = [[-2.0, 0.0], [0.0, -9.0], [2.95, -3.6]];

/// The arm figure draws every this many states' pose.
pub const ARM_POSE_EVERY: usize = 5;

/// One drawn figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Figure {
    /// Its path relative to the results directory (`plots/trajectories.png`).
    pub path: String,
    /// What it shows, in a few words.
    pub caption: String,
}

/// What [`draw_run`] drew, and what it could not draw and why.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Drawn {
    pub figures: Vec<Figure>,
    /// One line per figure (or group of figures) that could not be drawn.
    pub errors: Vec<String>,
}

impl Drawn {
    /// The index a previous [`draw_run`] left in `results_dir`, if any.
    pub fn read(results_dir: &Path) -> Option<Self> {
        let bytes = std::fs::read(results_dir.join(PLOTS_DIR).join(INDEX)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    fn write(&self, results_dir: &Path) -> Result<()> {
        let dir = results_dir.join(PLOTS_DIR);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(INDEX);
        let bytes = serde_json::to_vec_pretty(self).expect("plain data serialises");
        psqd_core::durable::write_atomic(&path, &bytes)
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Runs `draw` for the figure `file` (under [`PLOTS_DIR`]) and records the outcome. A
    /// figure that fails (a panic in the drawing library included) is an error, and an older
    /// file of that name is removed, so that no stale picture stands in for it.
    fn figure(
        &mut self,
        out: &Path,
        file: &str,
        caption: String,
        draw: impl FnOnce(&Path) -> Result<()>,
    ) {
        let path = out.join(PLOTS_DIR).join(file);
        let drawn = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| draw(&path)))
            .unwrap_or_else(|_| Err(anyhow::anyhow!("the drawing code panicked")));
        match drawn {
            Ok(()) => self.figures.push(Figure {
                path: format!("{PLOTS_DIR}/{file}"),
                caption,
            }),
            Err(e) => {
                let _ = std::fs::remove_file(&path);
                self.errors.push(format!("{PLOTS_DIR}/{file}: {e:#}"));
            }
        }
    }
}

/// The evaluation phases of a run with `n` subtasks, in order.
pub fn eval_phases(n: usize) -> Vec<Phase> {
    let mut out = Vec::new();
    let mut p = Phase::Pretrain;
    while p != Phase::Done {
        if p.is_eval() {
            out.push(p);
        }
        p = successor(p, n);
    }
    out
}

/// The episodes of each evaluation phase that has records in `results_dir/eval/`.
fn evaluations(results_dir: &Path, n: usize) -> Result<Vec<(Phase, Vec<EpisodeRecord>)>> {
    let mut out = Vec::new();
    for phase in eval_phases(n) {
        let path = records_path(results_dir, &phase.name());
        if path.exists() {
            out.push((phase, read_records(&path)?));
        }
    }
    Ok(out)
}

/// Draws every figure of the run in `run_dir` into `results_dir/plots/` and writes its index.
/// Evaluation records come from `results_dir` (the run directory itself, or the output of
/// `coordinator eval`), config, checkpoints and metrics from `run_dir`. Never fails as a
/// whole: each figure that cannot be drawn is an entry of [`Drawn::errors`].
pub fn draw_run(run_dir: &Path, results_dir: &Path) -> Drawn {
    let mut drawn = Drawn::default();
    if let Err(e) = draw_all(run_dir, results_dir, &mut drawn) {
        drawn.errors.push(format!("{e:#}"));
    }
    if let Err(e) = drawn.write(results_dir) {
        drawn.errors.push(format!("{e:#}"));
    }
    drawn
}

fn draw_all(run_dir: &Path, out: &Path, drawn: &mut Drawn) -> Result<()> {
    let cfg = RunConfig::load(run_dir)?;
    let dir = out.join(PLOTS_DIR);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let n = cfg.n();
    let evals = evaluations(out, n);
    match cfg.file.env.as_str() {
        "point-nav" => {
            drawn.figure(
                out,
                "trajectories.png",
                "Evaluation episodes, one panel per evaluation: fixed starts in colour, random starts faint, violations in red".into(),
                |path| {
                    let panels: Vec<Panel> = evals
                        .as_ref()
                        .map_err(|e| anyhow::anyhow!("{e:#}"))?
                        .iter()
                        .map(|(p, episodes)| Panel {
                            phase: p.name(),
                            episodes: episodes.clone(),
                        })
                        .collect();
                    if panels.is_empty() {
                        anyhow::bail!("no evaluation records in {}", RunDir::new(out).evals().display());
                    }
                    draw_trajectories(&panels, path)
                },
            );
        }
        "planar-arm" => {
            drawn.figure(
                out,
                "arm_poses.png",
                format!("Poses of the fixed-start episodes of the last evaluation, every {ARM_POSE_EVERY}th state"),
                |path| {
                    let evals = evals.as_ref().map_err(|e| anyhow::anyhow!("{e:#}"))?;
                    let Some((phase, episodes)) = evals.last() else {
                        anyhow::bail!("no evaluation records in {}", RunDir::new(out).evals().display());
                    };
                    let fixed: Vec<EpisodeRecord> = episodes
                        .iter()
                        .filter(|e| e.start_kind == StartKind::Fixed)
                        .cloned()
                        .collect();
                    let title = format!(
                        "{}: poses of the fixed-start episodes (level {})",
                        phase.name(),
                        phase.level(n)
                    );
                    draw_arm_poses(&fixed, ARM_POSE_EVERY, &title, path)
                },
            );
        }
        _ => {}
    }
    let run_id = run_dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    drawn.figure(
        out,
        "learning_curves.png",
        "Training-episode returns and TD losses per subtask against environment steps; grey lines: phase starts".into(),
        |path| {
            let metrics = RunDir::new(run_dir).metrics();
            let lines = psqd_run::metrics::read(&metrics)
                .with_context(|| format!("reading {}", metrics.display()))?;
            let title = format!("run {run_id}: learning curves");
            draw_learning_curves(&Curves::from_metrics(&lines), &title, path)
        },
    );
    if cfg.file.env == "point-nav" {
        heat_maps(run_dir, out, &cfg, drawn);
    }
    Ok(())
}

/// The phase-end checkpoints of a run, oldest first: `pretrain`, `adapt[2]`, …, `adapt[n]`.
fn phase_checkpoints(run_dir: &Path, n: usize) -> Result<Vec<(Phase, PathBuf)>> {
    let root = RunDir::new(run_dir).checkpoints();
    let mut out = Vec::new();
    for phase in std::iter::once(Phase::Pretrain).chain((2..=n).map(Phase::Adapt)) {
        if let Some(dir) = psqd_learner::checkpoint::find(&root, &phase.name())? {
            out.push((phase, dir));
        }
    }
    Ok(out)
}

/// The heat maps of every [`HEATMAP_STATES`] state for every phase-end checkpoint: the newest
/// checkpoint's as `q_<x>_<y>.png`, the earlier ones' as `q_<x>_<y>_<phase>.png`
/// (`_pretrain`, `_adapt2`).
fn heat_maps(run_dir: &Path, out: &Path, cfg: &RunConfig, drawn: &mut Drawn) {
    let checkpoints = match phase_checkpoints(run_dir, cfg.n()) {
        Ok(c) if c.is_empty() => {
            drawn.errors.push(format!(
                "heat maps: no phase-end checkpoint in {}",
                RunDir::new(run_dir).checkpoints().display()
            ));
            return;
        }
        Ok(c) => c,
        Err(e) => {
            drawn.errors.push(format!("heat maps: {e:#}"));
            return;
        }
    };
    // The newest (the final agent's) first.
    let newest = checkpoints.len() - 1;
    for (i, (phase, dir)) in checkpoints.iter().enumerate().rev() {
        let weights = match psqd_learner::checkpoint::read_weights(dir) {
            Ok(w) => w,
            Err(e) => {
                drawn.errors.push(format!(
                    "heat maps of {}: {}: {e}",
                    phase.name(),
                    dir.display()
                ));
                continue;
            }
        };
        let tag = phase.name().replace(['[', ']'], "");
        for state in HEATMAP_STATES {
            let file = file_name(&state, (i != newest).then_some(tag.as_str()));
            let caption = format!(
                "Q of each subtask, the indifference spaces and the arbiter's set at s = ({}, {}), nets of {}",
                state[0],
                state[1],
                phase.name()
            );
            drawn.figure(out, &file, caption, |path| {
                let grid = QGrid::from_snapshot(
                    &weights,
                    &cfg.spec.subtasks,
                    &cfg.agent_eps(),
                    &state,
                    RESOLUTION,
                )?;
                let title = format!(
                    "s = ({}, {}): nets of {} (weights version {})",
                    state[0],
                    state[1],
                    phase.name(),
                    weights.version
                );
                draw_q_heatmap(&grid, &title, path)
            });
        }
    }
}

/// [`draw_run`], then says what could not be drawn on stderr and puts the figures (and those
/// errors) into `results_dir/report.md`'s "Figures" section, replacing an older one. The
/// results files are never lost to a figure: they are written before this is called, and a
/// report that cannot be updated is only said on stderr.
pub fn draw_and_report(run_dir: &Path, results_dir: &Path) -> Drawn {
    let drawn = draw_run(run_dir, results_dir);
    for e in &drawn.errors {
        eprintln!("psqd: a figure could not be drawn: {e}");
    }
    if let Err(e) = put_into_report(results_dir, &drawn) {
        eprintln!("psqd: the figures are not in the report: {e:#}");
    }
    drawn
}

/// Replaces the "Figures" section of `dir/report.md` (or appends one) with `drawn`'s.
fn put_into_report(dir: &Path, drawn: &Drawn) -> Result<()> {
    let path = RunDir::new(dir).report();
    let md =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut md = crate::report::without_figures_section(&md);
    md.push_str(&crate::report::figures_section(drawn));
    psqd_core::durable::write_atomic(&path, md.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{evaluate, write_records};
    use crate::plots::canvas::testing::{assert_picture, temp_dir};
    use psqd_learner::checkpoint::{CHECKPOINT_FORMAT, CheckpointState};
    use psqd_learner::{Learner, ReplayBuffer};

    /// A finished point-nav run in `dir` as far as figures care: its config, the records of
    /// its zero-shot and final evaluations (untrained nets), checkpoints of pre-training and
    /// of the last level, metrics lines and the report.
    fn fake_run(dir: &Path) -> (RunConfig, Vec<crate::eval::EvalResult>) {
        let cfg = RunConfig::default_with(&["eval.random_starts=2".into()]).unwrap();
        std::fs::write(dir.join("config.toml"), cfg.to_toml()).unwrap();
        let n = cfg.n();
        let root = dir.join("checkpoints");
        let mut evals = Vec::new();
        for (seed, trained, phase) in [
            (1, Phase::Pretrain, Phase::ZeroShotEval),
            (2, Phase::Adapt(n), Phase::FinalEval),
        ] {
            let mut learner = cfg.file.learner.clone();
            learner.seed = seed;
            let weights = Learner::new(learner, cfg.spec.clone())
                .unwrap()
                .snapshot(seed);
            let ev = evaluate(&cfg, &weights, n, &phase.name()).unwrap();
            write_records(dir, &phase.name(), &ev.episodes).unwrap();
            evals.push(ev.result);
            let state = CheckpointState {
                format: CHECKPOINT_FORMAT,
                phase: trained.name(),
                phase_complete: true,
                phase_env_steps: 10,
                phase_updates: 10,
                updates: vec![10; n],
                weights_version: seed,
                unix_ms: 1,
            };
            let replay = ReplayBuffer::new(2, 2, n, 4).unwrap();
            psqd_learner::checkpoint::write(&root, &trained.name(), &state, &weights, &replay, b"")
                .unwrap();
        }
        let mut metrics = String::new();
        for t in 0..30u64 {
            let phase = if t < 20 { "pretrain" } else { "adapt[2]" };
            let line = serde_json::json!({
                "phase": phase,
                "subtasks": cfg.spec.subtasks.iter().map(|s| serde_json::json!({"name": s, "loss": 1.0 / (t + 1) as f64})).collect::<Vec<_>>(),
                "actors": [{"env_steps": 100 * t, "recent_returns": [-1.0, -(t as f64), -50.0]}],
            });
            metrics.push_str(&format!("{line}\n"));
        }
        std::fs::write(dir.join("metrics.jsonl"), metrics).unwrap();
        crate::report::write_results(dir, &cfg, "r-test", 1.0, &evals, true).unwrap();
        (cfg, evals)
    }

    #[test]
    fn a_run_directory_gets_every_figure_and_the_report_embeds_them_once() {
        let dir = temp_dir("run");
        let (cfg, evals) = fake_run(&dir);
        let t0 = std::time::Instant::now();
        let drawn = draw_and_report(&dir, &dir);
        let seconds = t0.elapsed().as_secs_f64();
        assert!(drawn.errors.is_empty(), "{:?}", drawn.errors);
        let paths: Vec<&str> = drawn.figures.iter().map(|f| f.path.as_str()).collect();
        for p in [
            "plots/trajectories.png",
            "plots/q_-2_0.png",
            "plots/q_0_-9.png",
            "plots/q_2.95_-3.6.png",
            "plots/q_-2_0_pretrain.png",
            "plots/learning_curves.png",
        ] {
            assert!(paths.contains(&p), "{p} not in {paths:?}");
            assert_picture(&dir.join(p), (500, 300), 20);
        }
        // Eight figures (three states × two checkpoints), well under a second each.
        assert_eq!(paths.len(), 8, "{paths:?}");
        assert!(seconds < 8.0, "{seconds} s");
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert!(
            md.contains("![trajectories](plots/trajectories.png)"),
            "{md}"
        );
        assert!(
            md.contains("![learning_curves](plots/learning_curves.png)"),
            "{md}"
        );
        assert!(md.contains("(plots/q_0_-9.png)"), "{md}");
        assert_eq!(md.matches("## Figures").count(), 1, "{md}");
        // Rewriting the report from the run's results keeps the figures; drawing again too,
        // with one section.
        crate::report::write_results(&dir, &cfg, "r-test", 1.0, &evals, true).unwrap();
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert_eq!(md.matches("## Figures").count(), 1, "{md}");
        assert!(
            md.contains("![trajectories](plots/trajectories.png)"),
            "{md}"
        );
        draw_and_report(&dir, &dir);
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert_eq!(md.matches("## Figures").count(), 1, "{md}");
        assert!(
            md.contains("## Evaluations"),
            "the report's own sections stay: {md}"
        );
        // A figure that cannot be drawn is named in the report; the others still are drawn.
        std::fs::write(dir.join("metrics.jsonl"), "not json\n{}\n").unwrap();
        let drawn = draw_and_report(&dir, &dir);
        assert_eq!(drawn.errors.len(), 1, "{:?}", drawn.errors);
        assert!(
            drawn.errors[0].contains("learning_curves.png"),
            "{:?}",
            drawn.errors
        );
        assert!(
            drawn.errors[0].contains("metrics.jsonl"),
            "{:?}",
            drawn.errors
        );
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert!(md.contains("Not drawn: plots/learning_curves.png"), "{md}");
        assert!(!md.contains("![learning_curves]"), "{md}");
        assert!(
            !dir.join("plots/learning_curves.png").exists(),
            "no stale picture stands in for one that could not be drawn"
        );
        assert!(
            md.contains("![trajectories](plots/trajectories.png)"),
            "{md}"
        );
        assert_eq!(Drawn::read(&dir), Some(drawn));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_directory_without_a_run_is_one_clear_error() {
        let dir = temp_dir("norun");
        let drawn = draw_run(&dir, &dir);
        assert!(drawn.figures.is_empty());
        assert_eq!(drawn.errors.len(), 1, "{:?}", drawn.errors);
        assert!(
            drawn.errors[0].contains("not a run directory"),
            "{:?}",
            drawn.errors
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn evaluation_phases_follow_the_phase_machine() {
        let names = |n| {
            eval_phases(n)
                .into_iter()
                .map(Phase::name)
                .collect::<Vec<_>>()
        };
        assert_eq!(names(3), ["zero_shot_eval", "eval[2]", "final_eval"]);
        assert_eq!(names(2), ["zero_shot_eval", "final_eval"]);
    }
}
