//! Seeds and sweeps (`coordinator sweep`): one `coordinator up` per (value, seed), one after
//! another, each in its own run directory `OUT/<key>=<value>/seed<N>` (or `OUT/seed<N>` without
//! a key), then the aggregates over seeds per value: mean ± std of each subtask's return and of
//! the violation episodes, per-seed violation and success counts. The runner is I/O; [`aggregate`]
//! is pure.

pub mod rows;
pub use rows::{MeanStd, ValueRow};

use crate::eval::EvalResult;
use crate::summary::is_complete;
use anyhow::{Context, Result, bail};
use psqd_run::Phase;
use psqd_run::RunDir;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSpec {
    /// The config file of every run (`None`: the embedded default).
    pub config: Option<PathBuf>,
    pub seeds: Vec<u64>,
    /// The swept key and its values (`None`: the config as it is, over seeds only).
    pub key: Option<String>,
    pub values: Vec<String>,
    /// `--set` overrides every run gets.
    pub set: Vec<String>,
    pub out: PathBuf,
}

impl SweepSpec {
    /// Parses `--values KEY=V1,V2,…`.
    pub fn parse_values(arg: &str) -> Result<(String, Vec<String>)> {
        let Some((key, values)) = arg.split_once('=') else {
            bail!(
                "--values {arg:?}: expected KEY=V1,V2,… (e.g. subtasks.obstacle.epsilon=0,0.5,1)"
            );
        };
        let values: Vec<String> = values
            .split(',')
            .map(str::trim)
            .filter(|v| !v.is_empty())
            .map(str::to_owned)
            .collect();
        if key.trim().is_empty() || values.is_empty() {
            bail!("--values {arg:?}: needs a key and at least one value");
        }
        Ok((key.trim().to_owned(), values))
    }

    /// Every run: (value or `None`, seed, run directory), values outermost.
    pub fn runs(&self) -> Vec<(Option<String>, u64, PathBuf)> {
        let values: Vec<Option<String>> = match &self.key {
            Some(_) => self.values.iter().cloned().map(Some).collect(),
            None => vec![None],
        };
        let mut out = Vec::new();
        for v in values {
            for &seed in &self.seeds {
                let mut dir = self.out.clone();
                if let (Some(k), Some(v)) = (&self.key, &v) {
                    dir.push(format!("{k}={v}"));
                }
                dir.push(format!("seed{seed}"));
                out.push((v.clone(), seed, dir));
            }
        }
        out
    }
}

/// One finished run as the sweep reads it back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunOutcome {
    pub value: Option<String>,
    pub seed: u64,
    pub run_dir: PathBuf,
    pub wall_seconds: f64,
    /// Every evaluation of the run (`summary.json`'s `evals`).
    pub evals: Vec<EvalResult>,
}

/// Aggregates the runs of each value over seeds for `phase` (e.g. `final_eval`); values keep
/// the order they first appear in. Runs without that phase are left out of its row.
pub fn aggregate(runs: &[RunOutcome], phase: &str) -> Vec<ValueRow> {
    let mut values: Vec<Option<String>> = Vec::new();
    for r in runs {
        if !values.contains(&r.value) {
            values.push(r.value.clone());
        }
    }
    values
        .into_iter()
        .map(|v| {
            let of_v: Vec<(&RunOutcome, &EvalResult)> = runs
                .iter()
                .filter(|r| r.value == v)
                .filter_map(|r| r.evals.iter().find(|e| e.phase == phase).map(|e| (r, e)))
                .collect();
            let names: Vec<String> = of_v
                .first()
                .map(|(_, e)| e.returns.0.iter().map(|(k, _)| k.clone()).collect())
                .unwrap_or_default();
            let viol: Vec<u64> = of_v.iter().map(|(_, e)| e.violation_episodes).collect();
            ValueRow {
                value: v,
                phase: phase.to_owned(),
                seeds: of_v.iter().map(|(r, _)| r.seed).collect(),
                success_episodes: of_v.iter().map(|(_, e)| e.success_episodes).collect(),
                episodes: of_v.iter().map(|(_, e)| e.episodes).collect(),
                wall_seconds: of_v.iter().map(|(r, _)| r.wall_seconds).collect(),
                violation_episodes_stats: MeanStd::of(
                    &viol.iter().map(|&x| x as f64).collect::<Vec<_>>(),
                ),
                violation_episodes: viol,
                returns: names
                    .iter()
                    .map(|name| {
                        let xs: Vec<f64> = of_v
                            .iter()
                            .filter_map(|(_, e)| e.returns.get(name))
                            .collect();
                        (name.clone(), MeanStd::of(&xs))
                    })
                    .collect(),
            }
        })
        .collect()
}

/// The rows as a markdown table.
pub fn table(key: Option<&str>, rows: &[ValueRow]) -> String {
    let mut md = String::new();
    let names: Vec<&str> = rows
        .iter()
        .find(|r| !r.returns.is_empty())
        .map(|r| r.returns.iter().map(|(k, _)| k.as_str()).collect())
        .unwrap_or_default();
    let _ = write!(
        md,
        "| {} | seeds | violation episodes per seed | violation episodes (mean ± std) | success episodes per seed |",
        key.unwrap_or("config")
    );
    for n in &names {
        let _ = write!(md, " {n} return |");
    }
    let _ = writeln!(md);
    let _ = writeln!(md, "|---|---|---|---|---|{}", "---|".repeat(names.len()));
    let list = |xs: &[u64]| xs.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    for r in rows {
        let _ = write!(
            md,
            "| {} | {} | {} | {:.2} ± {:.2} | {} |",
            r.value.as_deref().unwrap_or("as given"),
            r.seeds.len(),
            list(&r.violation_episodes),
            r.violation_episodes_stats.mean,
            r.violation_episodes_stats.std,
            list(&r.success_episodes)
        );
        for (_, m) in &r.returns {
            let _ = write!(md, " {:.2} ± {:.2} |", m.mean, m.std);
        }
        let _ = writeln!(md);
    }
    md
}

/// Reads a finished run's outcome.
pub fn read_outcome(value: Option<String>, seed: u64, dir: &Path) -> Result<RunOutcome> {
    let path = RunDir::new(dir).summary();
    let v: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))?;
    Ok(RunOutcome {
        value,
        seed,
        run_dir: dir.to_owned(),
        wall_seconds: v["wall_seconds"].as_f64().unwrap_or(f64::NAN),
        evals: serde_json::from_value(v["evals"].clone())
            .with_context(|| format!("{}: evals", path.display()))?,
    })
}

/// Runs every (value, seed) with the `coordinator` binary `exe`, one after another; a run
/// that completed in an earlier call is read, not run again, and a stopped one is resumed.
/// `extra` goes to every `up` (e.g. `--progress lines`).
pub fn run(exe: &Path, spec: &SweepSpec, extra: &[String]) -> Result<Vec<RunOutcome>> {
    let mut outcomes = Vec::new();
    let runs = spec.runs();
    for (i, (value, seed, dir)) in runs.iter().enumerate() {
        if !is_complete(dir) {
            let mut cmd = std::process::Command::new(exe);
            cmd.arg("up");
            if RunDir::new(dir).state().exists() {
                cmd.arg("--resume").arg(dir);
            } else {
                if let Some(parent) = dir.parent() {
                    std::fs::create_dir_all(parent)
                        .with_context(|| format!("creating {}", parent.display()))?;
                }
                if let Some(c) = &spec.config {
                    cmd.arg("--config").arg(c);
                }
                cmd.arg("--run-dir").arg(dir);
                cmd.arg("--listen").arg("127.0.0.1:0");
                cmd.arg("--set").arg(format!("seed={seed}"));
                for s in &spec.set {
                    cmd.arg("--set").arg(s);
                }
                if let (Some(k), Some(v)) = (&spec.key, value) {
                    cmd.arg("--set").arg(format!("{k}={v}"));
                }
            }
            cmd.args(extra);
            eprintln!(
                "psqd sweep: run {}/{}: {}seed {seed} → {}",
                i + 1,
                runs.len(),
                match (&spec.key, value) {
                    (Some(k), Some(v)) => format!("{k}={v}, "),
                    _ => String::new(),
                },
                dir.display()
            );
            let status = cmd
                .status()
                .with_context(|| format!("starting {}", exe.display()))?;
            if !status.success() || !is_complete(dir) {
                bail!(
                    "run {} did not complete ({status}); `coordinator sweep` with the same \
                     arguments resumes it",
                    dir.display()
                );
            }
        }
        outcomes.push(read_outcome(value.clone(), *seed, dir)?);
    }
    Ok(outcomes)
}

/// The evaluated phases of the sweep's runs, in run order (`zero_shot_eval`, …, `final_eval`).
fn phases(outcomes: &[RunOutcome]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for e in outcomes.iter().flat_map(|o| &o.evals) {
        if !out.contains(&e.phase) {
            out.push(e.phase.clone());
        }
    }
    out
}

/// Writes `OUT/sweep.md` (first in the returned list), `OUT/sweep.json` and, when every value is
/// a number, `OUT/sweep.png`: the final evaluation's violation episodes and lower-priority
/// returns against the value.
pub fn write_results(spec: &SweepSpec, outcomes: &[RunOutcome]) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(&spec.out)
        .with_context(|| format!("creating {}", spec.out.display()))?;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# psqd sweep\n\n{} runs: seeds {:?}{}.\n",
        outcomes.len(),
        spec.seeds,
        spec.key.as_ref().map_or(String::new(), |k| format!(
            ", `{k}` over {}",
            spec.values.join(", ")
        ))
    );
    let walls: Vec<f64> = outcomes.iter().map(|o| o.wall_seconds).collect();
    let w = MeanStd::of(&walls);
    let _ = writeln!(md, "Wall time per run: {:.0} ± {:.0} s.\n", w.mean, w.std);
    let mut all = serde_json::Map::new();
    for phase in phases(outcomes) {
        let rows = aggregate(outcomes, &phase);
        let _ = writeln!(md, "## {phase}\n\n{}", table(spec.key.as_deref(), &rows));
        all.insert(phase, serde_json::to_value(&rows)?);
    }
    let md_path = spec.out.join("sweep.md");
    psqd_core::durable::write_atomic(&md_path, md.as_bytes())
        .with_context(|| format!("writing {}", md_path.display()))?;
    let json_path = spec.out.join("sweep.json");
    let json = serde_json::json!({
        "key": spec.key,
        "values": spec.values,
        "seeds": spec.seeds,
        "runs": outcomes,
        "aggregates": all,
    });
    psqd_core::durable::write_atomic(&json_path, &serde_json::to_vec_pretty(&json)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    let mut written = vec![md_path, json_path];
    let numeric: Option<Vec<f64>> = spec.values.iter().map(|v| v.parse().ok()).collect();
    if let (Some(key), Some(xs)) = (&spec.key, numeric) {
        let rows = aggregate(outcomes, &Phase::FinalEval.name());
        let png = spec.out.join("sweep.png");
        crate::plots::sweep::draw(&png, key, &xs, &rows)?;
        written.push(png);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Named;

    fn outcome(value: &str, seed: u64, viol: u64, side: f64) -> RunOutcome {
        RunOutcome {
            value: Some(value.into()),
            seed,
            run_dir: PathBuf::from(format!("r/{value}/{seed}")),
            wall_seconds: 90.0,
            evals: vec![EvalResult {
                phase: "final_eval".into(),
                level: 3,
                episodes: 110,
                violation_episodes: viol,
                success_episodes: 100 - viol,
                violation_steps: viol,
                returns: Named(vec![("obstacle".into(), -1.0), ("side_reach".into(), side)]),
                fixed_starts: Vec::new(),
                weights_version: 1,
                random_starts: 100,
                seed: 12345,
                fallback_steps: 0,
                fallback_episodes: 0,
                fallback_levels: Vec::new(),
            }],
        }
    }

    #[test]
    fn aggregates_each_value_over_its_seeds_in_order() {
        let runs = [
            outcome("0.5", 0, 0, -20.0),
            outcome("0.5", 1, 2, -30.0),
            outcome("4", 0, 6, -10.0),
        ];
        let rows = aggregate(&runs, "final_eval");
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].value.as_deref(), Some("0.5"));
        assert_eq!(rows[0].seeds, [0, 1]);
        assert_eq!(rows[0].violation_episodes, [0, 2]);
        assert_eq!(rows[0].violation_episodes_stats.mean, 1.0);
        assert_eq!(rows[0].returns[1].0, "side_reach");
        assert_eq!(rows[0].returns[1].1.mean, -25.0);
        assert!((rows[0].returns[1].1.std - 50f64.sqrt()).abs() < 1e-12);
        assert_eq!(rows[1].violation_episodes, [6]);
        assert!(
            aggregate(&runs, "eval[2]")
                .iter()
                .all(|r| r.seeds.is_empty())
        );
        let t = table(Some("subtasks.obstacle.epsilon"), &rows);
        assert!(
            t.contains("| 0.5 | 2 | 0, 2 | 1.00 ± 1.41 | 100, 98 | -1.00 ± 0.00 | -25.00 ± 7.07 |"),
            "{t}"
        );
    }

    #[test]
    fn values_parse_and_runs_are_laid_out_value_by_seed() {
        let (k, v) = SweepSpec::parse_values("subtasks.obstacle.epsilon=0, 0.1,10").unwrap();
        assert_eq!(
            (k.as_str(), v.clone()),
            (
                "subtasks.obstacle.epsilon",
                vec!["0".into(), "0.1".into(), "10".into()]
            )
        );
        assert!(SweepSpec::parse_values("no-equals").is_err());
        assert!(SweepSpec::parse_values("k=").is_err());
        let spec = SweepSpec {
            config: None,
            seeds: vec![0, 1],
            key: Some(k),
            values: v,
            set: Vec::new(),
            out: "out".into(),
        };
        let runs = spec.runs();
        assert_eq!(runs.len(), 6);
        assert_eq!(
            runs[1].2,
            PathBuf::from("out/subtasks.obstacle.epsilon=0/seed1")
        );
        assert_eq!(runs[2].0.as_deref(), Some("0.1"));
        let seeds_only = SweepSpec {
            key: None,
            values: Vec::new(),
            ..spec
        };
        assert_eq!(seeds_only.runs()[1].2, PathBuf::from("out/seed1"));
    }
}
