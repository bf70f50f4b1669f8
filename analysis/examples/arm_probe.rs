//! Analysis probe: why an arm run's arbiter lets the arm into the forbidden zone.
//!
//! For every episode of an evaluation record (`RUN_DIR/eval/<PHASE>.jsonl`) that touched the
//! zone, it goes to the state `BACK` steps before the first violating step (replaying the
//! recorded actions from the start: the environment is deterministic), draws the level-2
//! arbiter's candidates there `DRAWS` times, and tries each candidate in the real environment:
//! one step of it, then up to `BRAKE` steps that command the pose the arm is in (the servo's
//! way to stop). It prints, per episode, how many candidates end up overlapping the zone that
//! way, how many of those `A_avoid(s)` admitted, and `Q_avoid` of the admitted overlapping ones
//! against the best candidate's; and for the recorded action, `Q_avoid(s, a)` and what it does.
//!
//! `cargo run --release -p psqd-analysis --example arm_probe -- RUN_DIR PHASE CHECKPOINT
//! [DRAWS] [BACK] [BRAKE]` (PHASE: `final_eval`, `zero_shot_eval`, … or the path of a `.jsonl`
//! record, such as a re-evaluation's; CHECKPOINT: a tag under
//! RUN_DIR/checkpoints such as `pretrain` or `adapt[2]`, or a checkpoint directory's name;
//! defaults 4, 1, 0).
use anyhow::{Context, Result, bail};
use psqd_actors::env::{Env, make_env};
use psqd_analysis::baselines::phase_weights;
use psqd_analysis::eval::{read_records, records_named};
use psqd_core::Rng;
use psqd_core::priority::LN_ZERO;
use psqd_run::acting::{Slack, recipe};
use psqd_run::config::RunConfig;

/// The environment after `actions` from `start`.
fn replayed(env_name: &str, start: &[f32], actions: &[Vec<f32>]) -> Result<Box<dyn Env>> {
    let mut env = make_env(env_name)?;
    env.reset_to(start)?;
    for a in actions {
        env.step(a)?;
    }
    Ok(env)
}

/// Whether one step of `a` after `prefix`, followed by up to `brake` steps that command the
/// pose the arm is in (the servo's way to stop), overlaps the zone.
fn overlaps(
    env_name: &str,
    start: &[f32],
    prefix: &[Vec<f32>],
    a: &[f32],
    brake: usize,
) -> Result<bool> {
    let mut env = replayed(env_name, start, prefix)?;
    let step = env.step(a)?;
    let mut hit = step.violation;
    for _ in 0..brake {
        if hit || env.is_over() {
            break;
        }
        // The zero action commands the pose the arm is in.
        hit = env.step(&[0.0; 3])?.violation;
    }
    Ok(hit)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        bail!("usage: arm_probe RUN_DIR PHASE CHECKPOINT [DRAWS] [BACK] [BRAKE]");
    }
    let run = std::path::PathBuf::from(&args[1]);
    // Draws per state, steps before the first violation to look at, braking steps to try.
    let arg = |i: usize, default: usize| -> Result<usize> {
        args.get(i)
            .map_or(Ok(default), |s| s.parse().with_context(|| format!("{s:?}")))
    };
    let (draws, back, brake) = (arg(4, 4)?, arg(5, 1)?, arg(6, 0)?);
    let cfg = RunConfig::load(&run)?;
    if cfg.file.env != "planar-arm" || cfg.n() < 2 {
        bail!("arm_probe reads planar-arm runs with at least two subtasks");
    }
    let (_, w) = phase_weights(&run, &args[3])?;
    let mut level2 = recipe(&cfg, Slack::Agent).build(&w, &[0, 1])?;
    let q_avoid = w
        .get(&format!("q/{}", cfg.spec.subtasks[0]))
        .context("the checkpoint has no q net for the top subtask")?
        .clone();
    let records = read_records(&records_named(&run, &args[2]))?;
    let da = cfg.spec.action_dim;
    let mut rng = Rng::new(7);
    let mut a = vec![0.0f32; da];
    let mut cache = psqd_core::nn::MlpCache::default();
    println!(
        "episode | t | level | cands | overlapping (1 step + {brake} braking) | admitted of those | admitted Q_avoid (min..max) | best Q_avoid | recorded a: Q_avoid, overlaps"
    );
    for rec in records.iter().filter(|r| r.first_violation_step.is_some()) {
        let Some(t) = (rec.first_violation_step.expect("filtered") as usize).checked_sub(back)
        else {
            continue;
        };
        let s = &rec.states[t];
        let prefix = &rec.actions[..t];
        let (mut cands, mut hit, mut hit_admitted) = (0usize, 0usize, 0usize);
        let (mut lo, mut hi, mut best) = (f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY);
        let mut input = Vec::with_capacity(s.len() + da);
        for _ in 0..draws {
            level2.act(s, &mut rng, &mut a)?;
            let (cs, logw) = level2.last_candidates();
            for (c, &l) in cs.chunks_exact(da).zip(logw) {
                input.clear();
                input.extend_from_slice(s);
                input.extend_from_slice(c);
                let q = q_avoid.forward(&input, 1, &mut cache)[0];
                best = best.max(q);
                cands += 1;
                if overlaps(&cfg.file.env, &rec.start, prefix, c, brake)? {
                    hit += 1;
                    if l > LN_ZERO {
                        hit_admitted += 1;
                        lo = lo.min(q);
                        hi = hi.max(q);
                    }
                }
            }
        }
        input.clear();
        input.extend_from_slice(s);
        input.extend_from_slice(&rec.actions[t]);
        let q_rec = q_avoid.forward(&input, 1, &mut cache)[0];
        let rec_hit = overlaps(&cfg.file.env, &rec.start, prefix, &rec.actions[t], brake)?;
        println!(
            "{} | {} | {} | {cands} | {hit} | {hit_admitted} | {lo:.2}..{hi:.2} | {best:.2} | {q_rec:.2}, {rec_hit}",
            rec.episode, t, rec.level
        );
        println!("    s = {s:.2?}  a = {:.2?}", rec.actions[t]);
    }
    Ok(())
}
