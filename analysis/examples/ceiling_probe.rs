//! Analysis probe: what capping `Q_obstacle` at its ceiling changes in the top constraint's
//! indifference space, for the pre-trained nets of one or more point-nav runs.
//!
//! Per run it reads the `pretrain` checkpoint and reports
//! - the ceiling the learner stamped on `q/obstacle`;
//! - at the states of a 1-unit lattice at least 3.5 from the obstacle (where every action's
//!   true value is within a few hundredths of 0): the largest `Q_obstacle` over the arbiter's
//!   candidates, and the share of candidates outside `A_obstacle`, read capped and uncapped;
//! - at states 0.02–0.3 from every face of the U: the share of jittered grids whose
//!   `A_obstacle` holds a candidate that enters the obstacle, capped and uncapped.
//!
//! `cargo run --release -p psqd-analysis --example ceiling_probe -- RUN_DIR… [--draws N]`
use anyhow::{Context, Result, bail};
use psqd_actors::env::{Env, PointNav};
use psqd_core::Rng;
use psqd_core::policy::ArbiterPolicy;
use psqd_core::priority::LN_ZERO;
use psqd_run::acting::{Slack, recipe};
use psqd_run::config::RunConfig;
use std::path::Path;

/// States a distance `d` from each face of the U, 9 along each face.
fn wall_states(d: f32) -> Vec<[f32; 2]> {
    let mut out = Vec::new();
    for i in 0..=8 {
        let f = i as f32 / 8.0;
        out.push([-2.9 + 5.8 * f, 3.0 - d]);
        out.push([-3.0 + d, -4.9 + 7.8 * f]);
        out.push([3.0 - d, -4.9 + 7.8 * f]);
        out.push([-5.0 - d, -4.9 + 7.8 * f]);
        out.push([5.0 + d, -4.9 + 7.8 * f]);
        out.push([-4.9 + 9.8 * f, 5.0 + d]);
        out.push([-4.9 + 1.8 * f, -5.0 - d]);
        out.push([3.1 + 1.8 * f, -5.0 - d]);
    }
    out
}

fn enters(env: &mut PointNav, s: [f32; 2], a: &[f32]) -> Result<bool> {
    env.reset_to(&s)?;
    Ok(env.step(a)?.violation)
}

/// (largest `Q_obstacle` of a candidate as the mask reads it, candidates outside the mask,
/// candidates) at `states`.
fn far(
    policy: &mut ArbiterPolicy,
    states: &[[f32; 2]],
    draws: usize,
) -> Result<(f32, usize, usize)> {
    let mut rng = Rng::new(11);
    let mut a = [0.0f32; 2];
    let (mut top, mut out, mut all) = (f32::NEG_INFINITY, 0, 0);
    for s in states {
        for _ in 0..draws {
            policy.act(s, &mut rng, &mut a)?;
            let (_, logw) = policy.last_candidates();
            out += logw.iter().filter(|&&l| l == LN_ZERO).count();
            all += logw.len();
            top = top.max(
                policy
                    .last_q(0)
                    .iter()
                    .copied()
                    .fold(f32::NEG_INFINITY, f32::max),
            );
        }
    }
    Ok((top, out, all))
}

/// (grids whose mask holds an entering candidate, grids) at the wall states.
fn walls(policy: &mut ArbiterPolicy, env: &mut PointNav, draws: usize) -> Result<(usize, usize)> {
    let mut rng = Rng::new(13);
    let mut a = [0.0f32; 2];
    let (mut bad, mut all) = (0, 0);
    for d in [0.02f32, 0.05, 0.1, 0.2, 0.3] {
        for s in wall_states(d) {
            for _ in 0..draws {
                policy.act(&s, &mut rng, &mut a)?;
                let (cands, logw) = policy.last_candidates();
                let mut admitted = false;
                for (c, &l) in cands.chunks_exact(2).zip(logw) {
                    admitted |= l > LN_ZERO && enters(env, s, c)?;
                }
                bad += usize::from(admitted);
                all += 1;
            }
        }
    }
    Ok((bad, all))
}

fn probe(run: &Path, draws: usize) -> Result<()> {
    let text = std::fs::read_to_string(psqd_run::RunDir::new(run).config())
        .with_context(|| format!("{} is not a run directory", run.display()))?;
    let cfg = RunConfig::from_toml(&text, &[])?;
    if cfg.file.env != "point-nav" {
        bail!("{}: ceiling_probe reads point-nav runs", run.display());
    }
    let root = psqd_run::RunDir::new(run).checkpoints();
    let dir = psqd_learner::checkpoint::find(&root, &psqd_run::Phase::Pretrain.name())?
        .with_context(|| format!("{} has no pretrain checkpoint", run.display()))?;
    let w = psqd_learner::checkpoint::read_weights(&dir)?;
    let mut bare = w.clone();
    bare.ceilings.clear();
    let mut capped = recipe(&cfg, Slack::Agent).build(&w, &[0, 1])?;
    let mut uncapped = recipe(&cfg, Slack::Agent).build(&bare, &[0, 1])?;
    let mut env = PointNav::new();
    let states = env.obstacle().lattice_beyond(3.5);
    let (_, out_c, all) = far(&mut capped, &states, draws)?;
    let (top, out_u, _) = far(&mut uncapped, &states, draws)?;
    let (wall_c, grids) = walls(&mut capped, &mut env, draws)?;
    let (wall_u, _) = walls(&mut uncapped, &mut env, draws)?;
    let pct = |k: usize, n: usize| 100.0 * k as f64 / n.max(1) as f64;
    println!(
        "{} | {:.2e} | {top:.2} | {:.1}% | {:.1}% | {:.2}% | {:.2}%",
        run.display(),
        w.ceiling("q/obstacle"),
        pct(out_c, all),
        pct(out_u, all),
        pct(wall_c, grids),
        pct(wall_u, grids),
    );
    Ok(())
}

fn main() -> Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let mut draws = 4;
    if let Some(i) = args.iter().position(|a| a == "--draws") {
        let v = args.get(i + 1).context("--draws needs a number")?;
        draws = v.parse().with_context(|| format!("--draws {v:?}"))?;
        args.drain(i..i + 2);
    }
    if args.is_empty() {
        bail!("usage: ceiling_probe RUN_DIR… [--draws N]");
    }
    println!(
        "run | ceiling of q/obstacle | largest Q_obstacle far away | far candidates excluded, capped | uncapped | wall grids admitting an entering action, capped | uncapped"
    );
    for run in &args {
        probe(Path::new(run), draws)?;
    }
    Ok(())
}
