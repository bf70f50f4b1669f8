//! The headline table of `RESULTS.md`, rendered from the raw lines in `results/*.jsonl`.
//!
//! Each line is one finished run (`results/README.md` documents the fields):
//!
//! ```json
//! {"env": "point-nav", "seed": 20, "eval_seed": 1020, "commit": "2454786",
//!  "machine": "AMD EPYC (Zen 3, family 25 model 1), 2 vCPU", "transport": "shm",
//!  "wall_seconds": 231.0,
//!  "zero_shot_eval": {"episodes": 110, "violation_episodes": 0, "success_episodes": 27},
//!  "final_eval": {"episodes": 110, "violation_episodes": 0, "success_episodes": 109},
//!  "baselines": [{"name": "sql_summed", "episodes": 110, "violation_episodes": 98,
//!                 "success_episodes": 6}]}
//! ```
//!
//! [`render`] pools the episodes of every run of an environment and gives the violation and
//! success rates with 95% Wilson score intervals ([`wilson`]), one row per agent. It uses
//! nothing but `serde_json` and `std`, and `coordinator results-table` prints its output.

use serde_json::Value;
use std::fmt::Write as _;
use std::path::Path;

/// The normal quantile of a two-sided 95% interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// The 95% Wilson score interval of `k` successes in `n` trials, as fractions `(low, high)`.
///
/// With `p = k / n` and `z` = [`Z95`]:
/// `(p + z²/2n ± z·sqrt(p(1 − p)/n + z²/4n²)) / (1 + z²/n)`. For `n = 0` it is `(0, 1)`.
pub fn wilson(k: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (kf, nf) = (k as f64, n as f64);
    let p = kf / nf;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = Z95 * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt() / denom;
    // Exact at the ends, where rounding would leave a few ulps.
    let low = if k == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let high = if k == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    (low, high)
}

/// Episode counts of one evaluation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    pub episodes: u64,
    pub violation_episodes: u64,
    pub success_episodes: u64,
}

impl Counts {
    fn add(&mut self, o: Self) {
        self.episodes += o.episodes;
        self.violation_episodes += o.violation_episodes;
        self.success_episodes += o.success_episodes;
    }
}

/// One line of `results/*.jsonl`: one finished run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunLine {
    pub env: String,
    pub seed: u64,
    pub eval_seed: u64,
    pub commit: String,
    /// The commit the baselines were trained and evaluated with, when not `commit`.
    pub baselines_commit: Option<String>,
    pub machine: String,
    pub transport: String,
    pub wall_seconds: f64,
    pub zero_shot_eval: Option<Counts>,
    pub final_eval: Counts,
    /// `(name, counts)` in the order of the line.
    pub baselines: Vec<(String, Counts)>,
}

fn field<'a>(v: &'a Value, key: &str) -> Result<&'a Value, String> {
    v.get(key).ok_or_else(|| format!("missing {key:?}"))
}

fn str_field(v: &Value, key: &str) -> Result<String, String> {
    field(v, key)?
        .as_str()
        .map(str::to_owned)
        .ok_or_else(|| format!("{key:?} is not a string"))
}

fn u64_field(v: &Value, key: &str) -> Result<u64, String> {
    field(v, key)?
        .as_u64()
        .ok_or_else(|| format!("{key:?} is not a non-negative integer"))
}

fn counts(v: &Value) -> Result<Counts, String> {
    let c = Counts {
        episodes: u64_field(v, "episodes")?,
        violation_episodes: u64_field(v, "violation_episodes")?,
        success_episodes: u64_field(v, "success_episodes")?,
    };
    if c.violation_episodes > c.episodes || c.success_episodes > c.episodes {
        return Err("more violation or success episodes than episodes".into());
    }
    Ok(c)
}

/// Parses one line.
pub fn parse_line(line: &str) -> Result<RunLine, String> {
    let v: Value = serde_json::from_str(line).map_err(|e| e.to_string())?;
    let zero_shot_eval = match v.get("zero_shot_eval") {
        None | Some(Value::Null) => None,
        Some(z) => Some(counts(z).map_err(|e| format!("zero_shot_eval: {e}"))?),
    };
    let final_eval = counts(field(&v, "final_eval")?).map_err(|e| format!("final_eval: {e}"))?;
    let baselines = match v.get("baselines") {
        None | Some(Value::Null) => Vec::new(),
        Some(Value::Array(list)) => list
            .iter()
            .map(|b| {
                let name = str_field(b, "name")?;
                let c = counts(b).map_err(|e| format!("baseline {name}: {e}"))?;
                Ok((name, c))
            })
            .collect::<Result<_, String>>()?,
        Some(_) => return Err("\"baselines\" is not an array".into()),
    };
    Ok(RunLine {
        env: str_field(&v, "env")?,
        seed: u64_field(&v, "seed")?,
        eval_seed: u64_field(&v, "eval_seed")?,
        commit: str_field(&v, "commit")?,
        baselines_commit: match v.get("baselines_commit") {
            None | Some(Value::Null) => None,
            Some(_) => Some(str_field(&v, "baselines_commit")?),
        },
        machine: str_field(&v, "machine")?,
        transport: str_field(&v, "transport")?,
        wall_seconds: field(&v, "wall_seconds")?
            .as_f64()
            .ok_or("\"wall_seconds\" is not a number")?,
        zero_shot_eval,
        final_eval,
        baselines,
    })
}

/// Every line of every `*.jsonl` file in `dir`, files in name order; blank lines are skipped.
pub fn read_dir(dir: &Path) -> Result<Vec<RunLine>, String> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| format!("reading {}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
        .collect();
    files.sort();
    let mut lines = Vec::new();
    for f in files {
        let text =
            std::fs::read_to_string(&f).map_err(|e| format!("reading {}: {e}", f.display()))?;
        for (i, l) in text.lines().enumerate() {
            if l.trim().is_empty() {
                continue;
            }
            lines.push(parse_line(l).map_err(|e| format!("{}:{}: {e}", f.display(), i + 1))?);
        }
    }
    Ok(lines)
}

/// Seeds as a reader writes them: runs of consecutive seeds as `a–b`, the rest listed.
pub fn seed_list(seeds: &[u64]) -> String {
    let mut s: Vec<u64> = seeds.to_vec();
    s.sort_unstable();
    s.dedup();
    let mut parts = Vec::new();
    let mut i = 0;
    while i < s.len() {
        let mut j = i;
        while j + 1 < s.len() && s[j + 1] == s[j] + 1 {
            j += 1;
        }
        parts.push(match j - i {
            0 => s[i].to_string(),
            1 => format!("{}, {}", s[i], s[j]),
            _ => format!("{}–{}", s[i], s[j]),
        });
        i = j + 1;
    }
    parts.join(", ")
}

/// `k / n`, the rate in percent and its 95% Wilson interval: `2 / 110: 1.8% [0.5, 6.4]`.
pub fn rate_cell(k: u64, n: u64) -> String {
    let (lo, hi) = wilson(k, n);
    let p = if n == 0 { 0.0 } else { k as f64 / n as f64 };
    format!(
        "{k} / {n}: {:.1}% [{:.1}, {:.1}]",
        100.0 * p,
        100.0 * lo,
        100.0 * hi
    )
}

fn distinct(values: impl Iterator<Item = String>) -> String {
    let mut seen: Vec<String> = Vec::new();
    for v in values {
        if !seen.contains(&v) {
            seen.push(v);
        }
    }
    seen.join("; ")
}

/// The headline table: per environment (in the order of its first line), a line naming its seeds, machine and
/// commit, then a table with one row for PSQD's final agent, one for its zero-shot agent where
/// the lines have it, and one per baseline (in the order of the first line that names it),
/// each pooled over every run of the environment. An agent evaluated on fewer seeds than the
/// environment has names its own.
pub fn render(lines: &[RunLine]) -> String {
    let mut by_env: Vec<(&str, Vec<&RunLine>)> = Vec::new();
    for l in lines {
        match by_env.iter_mut().find(|(env, _)| *env == l.env) {
            Some((_, runs)) => runs.push(l),
            None => by_env.push((l.env.as_str(), vec![l])),
        }
    }
    let mut out = String::new();
    for (env, runs) in by_env {
        let seeds = seed_list(&runs.iter().map(|r| r.seed).collect::<Vec<_>>());
        let machine = distinct(runs.iter().map(|r| r.machine.clone()));
        let mut commit = distinct(runs.iter().map(|r| r.commit.clone()));
        let baselines_at = distinct(runs.iter().filter_map(|r| r.baselines_commit.clone()));
        if !baselines_at.is_empty() {
            commit = format!("{commit} (baselines: commit {baselines_at})");
        }
        let mut agents: Vec<(String, Counts, Vec<u64>)> = Vec::new();
        let mut add = |name: &str, c: Counts, seed: u64| {
            if let Some(a) = agents.iter_mut().find(|a| a.0 == name) {
                a.1.add(c);
                a.2.push(seed);
            } else {
                agents.push((name.to_owned(), c, vec![seed]));
            }
        };
        for r in &runs {
            add("PSQD, final", r.final_eval, r.seed);
        }
        for r in &runs {
            if let Some(z) = r.zero_shot_eval {
                add("PSQD, zero-shot", z, r.seed);
            }
        }
        for r in &runs {
            for (name, c) in &r.baselines {
                add(&format!("`{name}`"), *c, r.seed);
            }
        }
        if !out.is_empty() {
            out.push('\n');
        }
        let n = runs.len();
        let plural = if n == 1 { "" } else { "s" };
        writeln!(
            out,
            "**{env}**: seeds {seeds} ({n} run{plural}), {machine}, commit {commit}.\n\n\
             | agent | violation episodes: rate [95% CI] | success episodes: rate [95% CI] |\n\
             |---|---|---|"
        )
        .expect("writing to a String");
        for (name, c, agent_seeds) in agents {
            let agent_seeds = seed_list(&agent_seeds);
            let name = if agent_seeds == seeds {
                name
            } else {
                format!("{name} (seeds {agent_seeds})")
            };
            writeln!(
                out,
                "| {name} | {} | {} |",
                rate_cell(c.violation_episodes, c.episodes),
                rate_cell(c.success_episodes, c.episodes),
            )
            .expect("writing to a String");
        }
    }
    out
}

/// The text between `<!-- headline:begin -->\n` and `<!-- headline:end -->` in `doc`.
pub fn marked_block(doc: &str) -> Option<&str> {
    const BEGIN: &str = "<!-- headline:begin -->\n";
    const END: &str = "<!-- headline:end -->";
    let start = doc.find(BEGIN)? + BEGIN.len();
    let len = doc[start..].find(END)?;
    Some(&doc[start..start + len])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn wilson_of_none_in_a_hundred() {
        // k = 0: p = 0, so the interval is [0, (z²/n) / (1 + z²/n)] = [0, 0.038415/1.038415]
        // = [0, 0.036994]: the "rule of three" 3/n = 3% is the cruder version of this.
        let (lo, hi) = wilson(0, 100);
        assert_eq!(lo, 0.0);
        assert!(close(hi, 0.036994, 5e-6), "{hi}");
        assert_eq!(rate_cell(0, 100), "0 / 100: 0.0% [0.0, 3.7]");
    }

    #[test]
    fn wilson_of_ten_in_a_hundred_by_hand() {
        // n = 100, k = 10, p = 0.1, z² = 3.841459:
        //   1 + z²/n              = 1.0384146
        //   p + z²/2n             = 0.1 + 0.0192073        = 0.1192073
        //   centre                = 0.1192073 / 1.0384146  = 0.1147974
        //   p(1 − p)/n + z²/4n²   = 0.0009 + 0.0000960365  = 0.0009960365
        //   z·sqrt(that)          = 1.959964 · 0.0315601   = 0.0618566
        //   half-width            = 0.0618566 / 1.0384146  = 0.0595683
        //   interval              = [0.0552292, 0.1743658]
        let (lo, hi) = wilson(10, 100);
        assert!(close(lo, 0.0552292, 2e-6), "{lo}");
        assert!(close(hi, 0.1743658, 2e-6), "{hi}");
        assert_eq!(rate_cell(10, 100), "10 / 100: 10.0% [5.5, 17.4]");
    }

    #[test]
    fn wilson_is_symmetric_and_bounded() {
        for n in [1u64, 7, 30, 110, 1100] {
            for k in 0..=n.min(40) {
                let (lo, hi) = wilson(k, n);
                let (lo2, hi2) = wilson(n - k, n);
                assert!(close(lo, 1.0 - hi2, 1e-12) && close(hi, 1.0 - lo2, 1e-12));
                let p = k as f64 / n as f64;
                assert!((0.0..=p).contains(&lo) && (p..=1.0).contains(&hi));
            }
        }
        let (lo, hi) = wilson(110, 110);
        assert!(close(lo, 1.0 - 0.033744, 5e-6) && hi == 1.0, "{lo} {hi}");
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }

    #[test]
    fn seeds_are_written_as_ranges() {
        assert_eq!(seed_list(&[22, 20, 21, 23]), "20–23");
        assert_eq!(seed_list(&[10, 11]), "10, 11");
        assert_eq!(seed_list(&[10, 11, 12, 14, 20, 21, 22]), "10–12, 14, 20–22");
        assert_eq!(seed_list(&[5]), "5");
    }

    const A: &str = r#"{"env":"point-nav","seed":20,"eval_seed":1020,"commit":"abc","machine":"M","transport":"shm","wall_seconds":100.5,"zero_shot_eval":{"episodes":110,"violation_episodes":0,"success_episodes":27},"final_eval":{"episodes":110,"violation_episodes":0,"success_episodes":109},"baselines":[{"name":"sql_summed","episodes":110,"violation_episodes":98,"success_episodes":6},{"name":"lowest_alone","episodes":110,"violation_episodes":80,"success_episodes":2}]}"#;
    const B: &str = r#"{"env":"point-nav","seed":21,"eval_seed":1021,"commit":"abc","machine":"M","transport":"shm","wall_seconds":90,"zero_shot_eval":{"episodes":110,"violation_episodes":1,"success_episodes":30},"final_eval":{"episodes":110,"violation_episodes":0,"success_episodes":110},"baselines":[{"name":"sql_summed","episodes":110,"violation_episodes":100,"success_episodes":4},{"name":"lowest_alone","episodes":110,"violation_episodes":82,"success_episodes":3}]}"#;
    const C: &str = r#"{"env":"planar-arm","seed":10,"eval_seed":1010,"commit":"abc","machine":"M","transport":"shm","wall_seconds":500,"final_eval":{"episodes":30,"violation_episodes":0,"success_episodes":30}}"#;

    #[test]
    fn a_line_parses() {
        let l = parse_line(A).unwrap();
        assert_eq!(
            (l.env.as_str(), l.seed, l.eval_seed),
            ("point-nav", 20, 1020)
        );
        assert_eq!(l.final_eval.success_episodes, 109);
        assert_eq!(l.baselines.len(), 2);
        assert_eq!(l.baselines[0].0, "sql_summed");
        assert!(parse_line(C).unwrap().baselines.is_empty());
        assert!(parse_line(&A.replace("\"seed\":20", "\"seed\":-1")).is_err());
        assert!(
            parse_line(&A.replace("\"success_episodes\":109", "\"success_episodes\":111")).is_err()
        );
    }

    #[test]
    fn the_table_pools_runs_per_environment() {
        let lines: Vec<RunLine> = [C, A, B].iter().map(|l| parse_line(l).unwrap()).collect();
        let t = render(&lines);
        let want = format!(
            "**planar-arm**: seeds 10 (1 run), M, commit abc.\n\n\
             | agent | violation episodes: rate [95% CI] | success episodes: rate [95% CI] |\n\
             |---|---|---|\n\
             | PSQD, final | 0 / 30: 0.0% [0.0, 11.4] | 30 / 30: 100.0% [88.6, 100.0] |\n\
             \n\
             **point-nav**: seeds 20, 21 (2 runs), M, commit abc.\n\n\
             | agent | violation episodes: rate [95% CI] | success episodes: rate [95% CI] |\n\
             |---|---|---|\n\
             | PSQD, final | {} | {} |\n\
             | PSQD, zero-shot | {} | {} |\n\
             | `sql_summed` | {} | {} |\n\
             | `lowest_alone` | {} | {} |\n",
            rate_cell(0, 220),
            rate_cell(219, 220),
            rate_cell(1, 220),
            rate_cell(57, 220),
            rate_cell(198, 220),
            rate_cell(10, 220),
            rate_cell(162, 220),
            rate_cell(5, 220),
        );
        assert_eq!(t, want);
        // Environments come in the order of their first line.
        let lines: Vec<RunLine> = [A, C, B].iter().map(|l| parse_line(l).unwrap()).collect();
        assert!(render(&lines).starts_with("**point-nav**: seeds 20, 21 (2 runs)"));
        // Baselines trained at another commit say which.
        let later = A.replace(",\"machine\"", ",\"baselines_commit\":\"def\",\"machine\"");
        let lines: Vec<RunLine> = [&later, B].iter().map(|l| parse_line(l).unwrap()).collect();
        assert_eq!(
            parse_line(&later).unwrap().baselines_commit.as_deref(),
            Some("def")
        );
        assert!(
            render(&lines).starts_with(
                "**point-nav**: seeds 20, 21 (2 runs), M, commit abc (baselines: commit def)."
            ),
            "{}",
            render(&lines)
        );
        // A baseline on fewer seeds than its environment names its own.
        let short = B.replace(",\"baselines\":[", ",\"other\":[");
        let lines: Vec<RunLine> = [A, &short].iter().map(|l| parse_line(l).unwrap()).collect();
        assert!(
            render(&lines).contains("| `sql_summed` (seeds 20) | 98 / 110:"),
            "{}",
            render(&lines)
        );
    }

    #[test]
    fn the_marked_block_is_what_lies_between_the_markers() {
        let doc = "x\n<!-- headline:begin -->\n| a |\n<!-- headline:end -->\ny";
        assert_eq!(marked_block(doc), Some("| a |\n"));
        assert_eq!(marked_block("no markers"), None);
    }
}
