//! A trained agent from outside a running system: a policy file written by `coordinator export`,
//! or the policies a run directory keeps (`RUN_DIR/policy/<phase>.safetensors`, one per
//! evaluation), turned back into the arbiter that was evaluated.

use anyhow::{Context, Result, bail};
use psqd_core::export::{PolicyExport, decode};
use psqd_core::policy::ArbiterPolicy;
use psqd_run::{Phase, RunDir};
use std::path::{Path, PathBuf};

/// Reads the level-`level` policy at `path`: a `.safetensors` policy file, or a run directory.
/// In a run directory, level K < n is the agent of `eval[K]`, and level n (the default) the
/// final agent, or the zero-shot one when the run has not got that far. A file of level L
/// serves any level K ≤ L (the arbiter over its first K subtasks).
pub fn load(path: &Path, level: Option<usize>) -> Result<PolicyExport> {
    let (file, mut policy) = if path.is_dir() {
        in_run_dir(path, level)?
    } else {
        (path.to_path_buf(), read(path)?)
    };
    if let Some(k) = level {
        let have = policy.level();
        if !(1..=have).contains(&k) {
            bail!(
                "--level {k}: {} holds the level-{have} arbiter ({}), which serves levels 1..={have}",
                file.display(),
                policy.recipe.subtasks.join(" ≻ ")
            );
        }
        policy.recipe.subtasks.truncate(k);
        policy.recipe.eps.truncate(k - 1);
        let keep = policy.net_names();
        policy.snapshot.nets.retain(|(n, _)| keep.contains(n));
    }
    Ok(policy)
}

fn read(file: &Path) -> Result<PolicyExport> {
    let bytes = std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
    decode(&bytes).with_context(|| format!("{}", file.display()))
}

/// The run directory's policy file for `level` and its policy, each file read once.
fn in_run_dir(dir: &Path, level: Option<usize>) -> Result<(PathBuf, PolicyExport)> {
    let run = RunDir::new(dir);
    let policies = run.policies();
    let mut candidates = Vec::new();
    if let Some(k) = level.filter(|&k| k >= 2) {
        candidates.push(run.policy(Phase::Eval(k)));
    }
    candidates.push(run.policy(Phase::FinalEval));
    candidates.push(run.policy(Phase::ZeroShotEval));
    for file in candidates {
        if !file.is_file() {
            continue;
        }
        match level {
            // Without a level the first file there is the answer, and a bad one an error.
            None => {
                let policy = read(&file)?;
                return Ok((file, policy));
            }
            Some(k) => {
                if let Ok(policy) = read(&file)
                    && policy.level() == k
                {
                    return Ok((file, policy));
                }
            }
        }
    }
    let mut have: Vec<String> = std::fs::read_dir(&policies)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    have.sort();
    bail!(
        "{} holds no evaluated policy{} (it has: {}); `coordinator export --run-dir {} --out FILE` \
         writes one from the checkpoints",
        policies.display(),
        level.map_or(String::new(), |k| format!(" of level {k}")),
        if have.is_empty() {
            "nothing".to_owned()
        } else {
            have.join(", ")
        },
        dir.display()
    )
}

/// The arbiter of `policy` over all its levels.
pub fn arbiter(policy: &PolicyExport) -> Result<ArbiterPolicy> {
    let levels: Vec<usize> = (0..policy.level()).collect();
    Ok(policy.recipe.build(&policy.snapshot, &levels)?)
}
