//! What a finished run tells people: its result files (`summary.json`, `report.md`).

use crate::eval::EvalResult;
use crate::summary::eval_table;
use anyhow::{Context, Result};
use psqd_run::{Phase, RunConfig, RunDir};
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::Path;

/// One line summarising an evaluation.
pub fn eval_line(e: &EvalResult) -> String {
    let returns: Vec<String> = e
        .returns
        .0
        .iter()
        .map(|(k, v)| format!("{k} {v:.1}"))
        .collect();
    format!(
        "psqd: {} (level {}): {} episodes, {} with violations ({} steps), {} successful, {} fallback steps; mean returns: {}",
        e.phase,
        e.level,
        e.episodes,
        e.violation_episodes,
        e.violation_steps,
        e.success_episodes,
        e.fallback_steps,
        returns.join(", ")
    )
}

/// Writes `summary.json` and `report.md`.
pub fn write_results(
    dir: &Path,
    cfg: &RunConfig,
    run_id: &str,
    wall_seconds: f64,
    evals: &[EvalResult],
    completed: bool,
) -> Result<()> {
    let find = |phase: &str| evals.iter().find(|e| e.phase == phase);
    let summary = json!({
        "run_id": run_id,
        "env": cfg.file.env,
        "subtasks": cfg.spec.subtasks,
        "epsilon": cfg.agent_eps(),
        "adapt_epsilon": cfg.file.learner.eps,
        "completed": completed,
        "wall_seconds": wall_seconds,
        "zero_shot_eval": find(&Phase::ZeroShotEval.name()),
        // A run of one subtask has one evaluation, which is also its last.
        "final_eval": find(&psqd_run::phase::last_eval(cfg.n()).name()),
        "evals": evals,
        "budgets": {
            "pretrain_env_steps": cfg.file.budgets.pretrain_env_steps,
            "adapt_env_steps": cfg.file.budgets.adapt_env_steps,
            "adapt_offline": cfg.file.budgets.adapt_offline,
            "adapt_gradient_steps": cfg.file.budgets.adapt_gradient_steps,
        },
    });
    psqd_core::durable::write_atomic(
        &RunDir::new(dir).summary(),
        &serde_json::to_vec_pretty(&summary)?,
    )
    .with_context(|| format!("writing {}/summary.json", dir.display()))?;
    let mut md = markdown(cfg, run_id, wall_seconds, evals, completed);
    // `metrics.jsonl` is the run's own record of when each phase ran; a run directory
    // without it (copied without its metrics) gets a report without the table. What each
    // training phase took in is the learner's own count, from the checkpoint that ended it.
    if let Ok(lines) = psqd_run::metrics::read(&RunDir::new(dir).metrics()) {
        let mut rows = phase_steps(&lines);
        learner_counts(&RunDir::new(dir).checkpoints(), &mut rows);
        md.push_str(&phases_section(&rows));
    }
    md.push_str(&fallback_section(dir, cfg, evals));
    md.push_str(&crate::baselines::report_section(dir, cfg, evals)?);
    // The figures a previous drawing left (`plots::draw_and_report` replaces this section).
    if let Some(drawn) = crate::plots::Drawn::read(dir) {
        md.push_str(&figures_section(&drawn));
    }
    psqd_core::durable::write_atomic(&RunDir::new(dir).report(), md.as_bytes())
        .with_context(|| format!("writing {}/report.md", dir.display()))?;
    Ok(())
}

/// Writes `summary.json` and `report.md` of the run in `dir` again from its own files (after
/// its baselines or figures were added).
pub fn rewrite(dir: &Path) -> Result<()> {
    let cfg = RunConfig::load(dir)?;
    let path = RunDir::new(dir).summary();
    let summary: Value = serde_json::from_slice(
        &std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))?;
    let evals: Vec<EvalResult> = serde_json::from_value(summary["evals"].clone())
        .with_context(|| format!("{}: evals", path.display()))?;
    write_results(
        dir,
        &cfg,
        summary["run_id"].as_str().unwrap_or_default(),
        summary["wall_seconds"].as_f64().unwrap_or_default(),
        &evals,
        summary["completed"].as_bool().unwrap_or_default(),
    )
}

fn markdown(
    cfg: &RunConfig,
    run_id: &str,
    wall: f64,
    evals: &[EvalResult],
    completed: bool,
) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# psqd run {run_id}\n");
    let order: Vec<String> = cfg
        .file
        .subtasks
        .iter()
        .map(|s| match (s.epsilon, s.adapt_epsilon) {
            (Some(e), Some(a)) => format!("`{}` (ε = {e}, adapting under {a})", s.name),
            (Some(e), None) => format!("`{}` (ε = {e})", s.name),
            (None, _) => format!("`{}`", s.name),
        })
        .collect();
    let _ = writeln!(
        md,
        "Environment `{}`, priorities {}.",
        cfg.file.env,
        order.join(" ≻ ")
    );
    let _ = writeln!(
        md,
        "{} in {wall:.0} s; pre-training {} env steps, adaptation {} per level{}.\n",
        if completed {
            "Completed"
        } else {
            "Stopped (resumable)"
        },
        cfg.file.budgets.pretrain_env_steps,
        if cfg.file.budgets.adapt_offline {
            cfg.file.budgets.adapt_gradient_steps
        } else {
            cfg.file.budgets.adapt_env_steps
        },
        if cfg.file.budgets.adapt_offline {
            " gradient steps (offline)"
        } else {
            " env steps (online)"
        },
    );
    let _ = writeln!(md, "## Evaluations\n");
    let rows: Vec<(Vec<String>, &EvalResult)> = evals
        .iter()
        .map(|e| (vec![e.phase.clone(), e.level.to_string()], e))
        .collect();
    md.push_str(&eval_table(&cfg.spec.subtasks, &["phase", "level"], &rows));
    if let Some(last) = evals.last() {
        let _ = writeln!(md, "\n## Fixed starts ({})\n", last.phase);
        let _ = writeln!(
            md,
            "| start | steps | violation steps | success | final observation |\n|---|---|---|---|---|"
        );
        for f in &last.fixed_starts {
            let fmt = |v: &[f32]| {
                v.iter()
                    .map(|x| format!("{x:.2}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let _ = writeln!(
                md,
                "| ({}) | {} | {} | {} | ({}) |",
                fmt(&f.start),
                f.steps,
                f.violation_steps,
                if f.success { "yes" } else { "no" },
                fmt(&f.final_obs)
            );
        }
    }
    md
}

/// States listed per evaluation in the report's fallback section.
const FALLBACK_STATES: usize = 5;

/// `## Fallbacks`: per evaluation with any, the steps at which the constraints' indifference
/// spaces had no action in common, by the level the arbiter acted at instead, and the first
/// states where it did (all of them are in `eval/<phase>.jsonl`, and ringed in the trajectory
/// figure); one line saying there were none otherwise.
fn fallback_section(dir: &Path, cfg: &RunConfig, evals: &[EvalResult]) -> String {
    let mut md = String::from("\n## Fallbacks\n\n");
    if evals.iter().all(|e| e.fallback_steps == 0) {
        md.push_str(
            "In no evaluation step did the constraints' indifference spaces lack a common \
             action: the arbiter always acted at the evaluated level.\n",
        );
        return md;
    }
    let _ = writeln!(
        md,
        "Steps at which the indifference spaces of the constraints above the evaluated level \
         had no action in common, so that the arbiter acted at a lower level (the deepest \
         prefix of constraints it could meet, following that level's subtask; docs/algorithm.md, \
         \"When the constraints cannot all be met\").\n"
    );
    let _ = writeln!(
        md,
        "| phase | level | episodes with any | fallback steps | acted at instead | first states |\n|---|---|---|---|---|---|"
    );
    for e in evals.iter().filter(|e| e.fallback_steps > 0) {
        let levels: Vec<String> = e
            .fallback_levels
            .iter()
            .enumerate()
            .filter(|&(_, &steps)| steps > 0)
            .map(|(k, steps)| format!("level {} (`{}`): {steps}", k + 1, cfg.spec.subtasks[k]))
            .collect();
        let states = crate::eval::read_records(&crate::eval::records_path(dir, &e.phase))
            .map(|records| {
                records
                    .iter()
                    .flat_map(|r| {
                        r.fallbacks
                            .iter()
                            .filter_map(|f| r.states.get(f.step as usize))
                    })
                    .take(FALLBACK_STATES)
                    .map(|s| {
                        let v: Vec<String> = s.iter().map(|x| format!("{x:.2}")).collect();
                        format!("({})", v.join(", "))
                    })
                    .collect::<Vec<_>>()
                    .join(" ")
            })
            .unwrap_or_else(|_| "(no records)".into());
        let _ = writeln!(
            md,
            "| {} | {} | {} of {} | {} | {} | {states} |",
            e.phase,
            e.level,
            e.fallback_episodes,
            e.episodes,
            e.fallback_steps,
            levels.join("; ")
        );
    }
    md
}

/// What one phase took, from `metrics.jsonl`: the env steps the learner received during it
/// (the largest per-subtask count, until [`learner_counts`] replaces it with the learner's
/// own) and its wall seconds. The change between two lines counts
/// for the phase of the later one, except at a phase's first line (written as the phase
/// starts), where it is the end of the phase before. A phase that comes back after a resume is
/// a row of its own.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseSteps {
    pub phase: String,
    pub env_steps: u64,
    pub wall_seconds: f64,
}

impl PhaseSteps {
    fn starting(phase: &str) -> Self {
        Self {
            phase: phase.to_owned(),
            env_steps: 0,
            wall_seconds: 0.0,
        }
    }
}

/// The phases of the lines of a `metrics.jsonl` ([`psqd_run::metrics::read`]) in the order they
/// ran.
pub fn phase_steps(lines: &[Value]) -> Vec<PhaseSteps> {
    let mut out: Vec<PhaseSteps> = Vec::new();
    let (mut env_prev, mut wall_prev) = (0u64, 0.0f64);
    for v in lines {
        // A status names a phase with a note while it ends (`adapt[3] (checkpointing)`): the
        // line still belongs to that phase.
        let Some(phase) = v["phase"]
            .as_str()
            .map(|p| p.split(" (").next().unwrap_or(p))
        else {
            continue;
        };
        let env = v["subtasks"]
            .as_array()
            .and_then(|subs| subs.iter().filter_map(|s| s["env_steps"].as_u64()).max())
            .unwrap_or(env_prev);
        let wall = v["wall_seconds"].as_f64().unwrap_or(wall_prev);
        // A resumed learner may count from its checkpoint: never a negative step count.
        let (d_env, d_wall) = (env.saturating_sub(env_prev), (wall - wall_prev).max(0.0));
        (env_prev, wall_prev) = (env, wall);
        // The change up to a phase's first line is the end of the phase before.
        if out.is_empty() {
            out.push(PhaseSteps::starting(phase));
        }
        let last = out.last_mut().expect("a row once a line is read");
        last.env_steps += d_env;
        last.wall_seconds += d_wall;
        if last.phase != phase {
            out.push(PhaseSteps::starting(phase));
        }
    }
    out
}

/// Replaces the env steps of each training phase with what the learner took in during it: the
/// `phase_env_steps` of the checkpoint that ended the phase. The metrics' per-subtask counts
/// only move for the subtasks a phase trains, and the largest of them stands still while a
/// lower level catches up (`adapt[3]` of a three-subtask run). A phase split over several rows
/// by a resume keeps its earlier rows' counts and its last row takes the rest; a phase with no
/// readable end checkpoint keeps the metrics' count.
pub fn learner_counts(checkpoints: &Path, rows: &mut [PhaseSteps]) {
    let Ok(entries) = psqd_learner::checkpoint::list(checkpoints) else {
        return;
    };
    for i in 0..rows.len() {
        let Some(phase) = Phase::parse(&rows[i].phase).filter(|p| p.is_training()) else {
            continue;
        };
        let name = phase.name();
        if rows[i + 1..].iter().any(|r| r.phase == name) {
            continue; // not this phase's last row
        }
        let Some(state) = entries
            .iter()
            .rev()
            .filter(|e| e.tag == name)
            .find_map(|e| psqd_learner::checkpoint::read_state(&e.dir).ok())
            .filter(|s| s.phase_complete)
        else {
            continue;
        };
        let earlier: u64 = rows[..i]
            .iter()
            .filter(|r| r.phase == name)
            .map(|r| r.env_steps)
            .sum();
        rows[i].env_steps = state.phase_env_steps.saturating_sub(earlier);
    }
}

/// The "Phases" section of `report.md`.
fn phases_section(rows: &[PhaseSteps]) -> String {
    if rows.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "\n## Phases\n\nEnv steps the learner took in during each phase (its own count, from the checkpoint \
         that ended the phase) and the phase's wall time (from `metrics.jsonl`).\n\n\
         | phase | env steps | wall (s) |\n|---|---|---|\n",
    );
    for r in rows {
        let _ = writeln!(
            md,
            "| {} | {} | {:.0} |",
            r.phase, r.env_steps, r.wall_seconds
        );
    }
    md
}

/// The heading of the figures section of `report.md`.
pub const FIGURES_HEADING: &str = "## Figures";

/// The "Figures" section of `report.md`: each drawn figure embedded with its caption (paths
/// relative to the report), then a line for each figure that could not be drawn.
pub fn figures_section(drawn: &crate::plots::Drawn) -> String {
    let mut md = format!("\n{FIGURES_HEADING}\n\n");
    for f in &drawn.figures {
        let name = std::path::Path::new(&f.path)
            .file_stem()
            .map_or(String::new(), |s| s.to_string_lossy().into_owned());
        let _ = writeln!(md, "![{name}]({})\n\n*{}*\n", f.path, f.caption);
    }
    if drawn.figures.is_empty() {
        let _ = writeln!(md, "No figure could be drawn.\n");
    }
    for e in &drawn.errors {
        let _ = writeln!(md, "- Not drawn: {e}");
    }
    md
}

/// `md` without its figures section (everything from the [`FIGURES_HEADING`] line to the next
/// second-level heading or the end).
pub fn without_figures_section(md: &str) -> String {
    let heading = format!("\n{FIGURES_HEADING}\n");
    let Some(start) = md.find(&heading) else {
        return md.to_owned();
    };
    let rest = &md[start + heading.len()..];
    let end = rest
        .find("\n## ")
        .map_or(md.len(), |i| start + heading.len() + i);
    let mut out = md[..start].to_owned();
    out.push_str(&md[end..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(phase: &str, wall: f64, env: [u64; 2]) -> Value {
        json!({
            "phase": phase,
            "wall_seconds": wall,
            "subtasks": [{"name": "a", "env_steps": env[0]}, {"name": "b", "env_steps": env[1]}],
        })
    }

    #[test]
    fn phases_count_the_env_steps_each_took_and_offline_adaptation_takes_none() {
        let text = [
            line("pretrain", 1.0, [100, 100]),
            line("pretrain", 9.0, [3900, 3800]),
            // Each phase's first line as it starts: the steps since the last line are the
            // phase before's.
            line("zero_shot_eval", 9.5, [4000, 4000]),
            line("zero_shot_eval", 12.0, [4000, 4000]),
            line("adapt[2]", 12.0, [4000, 4000]),
            line("adapt[2]", 40.0, [4000, 4000]),
            line("final_eval", 40.5, [4000, 4000]),
            line("final_eval", 44.5, [4000, 4000]),
        ];
        let rows = phase_steps(&text);
        let got: Vec<(&str, u64, f64)> = rows
            .iter()
            .map(|r| (r.phase.as_str(), r.env_steps, r.wall_seconds))
            .collect();
        assert_eq!(
            got,
            [
                ("pretrain", 4000, 9.5),
                ("zero_shot_eval", 0, 2.5),
                ("adapt[2]", 0, 28.5),
                ("final_eval", 0, 4.0),
            ]
        );
        let md = phases_section(&rows);
        assert!(md.contains("| adapt[2] | 0 | 28 |"), "{md}");
    }

    #[test]
    fn online_adaptation_counts_the_steps_past_pretraining() {
        let text = [
            line("pretrain", 5.0, [2000, 1990]),
            line("adapt[2]", 5.2, [2010, 2010]),
            line("adapt[2]", 20.0, [9010, 9010]),
        ];
        let rows = phase_steps(&text);
        assert_eq!((rows[0].env_steps, rows[1].env_steps), (2010, 7000));
        assert!(phases_section(&[]).is_empty());
    }

    /// The status's note on an ending phase does not make a row of its own.
    #[test]
    fn a_phase_while_it_checkpoints_is_that_phase() {
        let text = [
            line("adapt[3]", 1.0, [100, 100]),
            line("adapt[3]", 9.0, [100, 100]),
            line("adapt[3] (checkpointing)", 9.5, [100, 100]),
            line("final_eval", 10.0, [100, 100]),
        ];
        let phases: Vec<String> = phase_steps(&text).into_iter().map(|r| r.phase).collect();
        assert_eq!(phases, ["adapt[3]", "final_eval"]);
    }
}
