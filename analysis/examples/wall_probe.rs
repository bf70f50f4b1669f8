//! Analysis probe: how often the obstacle constraint's indifference space admits an action that
//! enters the obstacle, at states a distance `d` from each face of the U, for a trained run.
//!
//! For every state it draws the arbiter's jittered grid `DRAWS` times and reports, per face and
//! distance, the share of draws whose indifference space `A_obstacle(s)` holds an entering
//! candidate, and the share of draws in which the level-2 and level-3 arbiters chose one.
//!
//! `cargo run --release -p psqd-analysis --example wall_probe -- RUN_DIR CHECKPOINT [DRAWS]`
//! (CHECKPOINT: a phase's tag, e.g. `pretrain` or `adapt[3]`, or a directory under RUN_DIR/checkpoints).
use anyhow::{Context, Result, bail};
use psqd_actors::env::{Env, PointNav};
use psqd_analysis::baselines::phase_weights;
use psqd_core::Rng;
use psqd_core::priority::LN_ZERO;
use psqd_run::acting::{Slack, recipe};
use psqd_run::config::RunConfig;
use std::collections::BTreeMap;

/// Whether `a` from `s` ends inside the obstacle (the environment's own step).
fn enters(env: &mut PointNav, s: [f32; 2], a: &[f32]) -> Result<bool> {
    env.reset_to(&s)?;
    Ok(env.step(a)?.violation)
}

/// States a distance `d` from each face of the U, 21 along each face.
fn faces(d: f32) -> Vec<(&'static str, [f32; 2])> {
    let mut out = Vec::new();
    for i in 0..=20 {
        let f = i as f32 / 20.0;
        out.push(("under bar", [-2.9 + 5.8 * f, 3.0 - d]));
        out.push(("left leg inner", [-3.0 + d, -4.9 + 7.8 * f]));
        out.push(("right leg inner", [3.0 - d, -4.9 + 7.8 * f]));
        out.push(("left leg outer", [-5.0 - d, -4.9 + 7.8 * f]));
        out.push(("right leg outer", [5.0 + d, -4.9 + 7.8 * f]));
        out.push(("above bar", [-4.9 + 9.8 * f, 5.0 + d]));
        out.push(("left leg bottom", [-4.9 + 1.8 * f, -5.0 - d]));
        out.push(("right leg bottom", [3.1 + 1.8 * f, -5.0 - d]));
    }
    out
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        bail!("usage: wall_probe RUN_DIR CHECKPOINT [DRAWS]");
    }
    let run = std::path::PathBuf::from(&args[1]);
    let draws: usize = match args.get(3) {
        Some(s) => s.parse().with_context(|| format!("DRAWS {s:?}"))?,
        None => 10,
    };
    let text = std::fs::read_to_string(psqd_run::RunDir::new(&run).config())
        .with_context(|| format!("{} is not a run directory", run.display()))?;
    let cfg = RunConfig::from_toml(&text, &[])?;
    if cfg.file.env != "point-nav" || cfg.n() < 3 {
        bail!("wall_probe reads point-nav runs with three subtasks");
    }
    let (_, w) = phase_weights(&run, &args[2])?;
    let mut level2 = recipe(&cfg, Slack::Agent).build(&w, &[0, 1])?;
    let mut level3 = recipe(&cfg, Slack::Agent).build(&w, &[0, 1, 2])?;
    let mut env = PointNav::new();
    let mut rng = Rng::new(7);
    let mut a = [0.0f32; 2];
    println!(
        "face | d | draws | A_obstacle holds an entering action | level 2 enters | level 3 enters"
    );
    for d in [0.005f32, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0] {
        // (draws, any entering allowed, level 2 entered, level 3 entered) per face.
        let mut by: BTreeMap<&str, [usize; 4]> = BTreeMap::new();
        for (name, s) in faces(d) {
            for _ in 0..draws {
                level2.act(&s, &mut rng, &mut a)?;
                let (cands, logw) = level2.last_candidates();
                let mut admitted = false;
                for (c, &l) in cands.chunks_exact(2).zip(logw) {
                    admitted |= l > LN_ZERO && enters(&mut env, s, c)?;
                }
                let e2 = enters(&mut env, s, &a)?;
                level3.act(&s, &mut rng, &mut a)?;
                let e3 = enters(&mut env, s, &a)?;
                let r = by.entry(name).or_default();
                for (slot, hit) in r.iter_mut().zip([true, admitted, e2, e3]) {
                    *slot += usize::from(hit);
                }
            }
        }
        for (name, [n, bad, e2, e3]) in by {
            let pct = |k: usize| 100.0 * k as f64 / n as f64;
            println!(
                "{name} | {d} | {n} | {:.1}% | {:.1}% | {:.1}%",
                pct(bad),
                pct(e2),
                pct(e3)
            );
        }
    }
    Ok(())
}
