//! Analysis probe: what the arbiter sees where an arm run's episode failed to reach the target.
//!
//! For the first `EPISODES` unsuccessful episodes of an evaluation record
//! (`RUN_DIR/eval/<PHASE>.jsonl`) it takes the state halfway through and the last state, draws
//! the level-2 arbiter's candidates there once, and prints every fourth candidate with
//! `Q_avoid`, `Q_reach` and whether `A_avoid(s)` admits it, how many of all were admitted, and
//! both Q-values of a few fixed commands (turn the shoulder on with the fold held, hold the
//! pose, turn it back, …). Where `Q_avoid` rates a motion that keeps the arm clear of the zone
//! more than ε below the best candidate, the mask is what stalls the arm.
//!
//! `cargo run --release -p psqd-analysis --example arm_stall_probe -- RUN_DIR PHASE
//! CHECKPOINT [EPISODES]` (PHASE: `final_eval`, … or the path of a `.jsonl` record; CHECKPOINT:
//! a tag under RUN_DIR/checkpoints such as `adapt[2]`, or a checkpoint directory's name;
//! default 6 episodes).
use anyhow::{Context, Result, bail};
use psqd_analysis::baselines::phase_weights;
use psqd_analysis::eval::{read_records, records_named};
use psqd_core::Rng;
use psqd_core::nn::{Mlp, MlpCache};
use psqd_core::priority::LN_ZERO;
use psqd_run::acting::{Slack, recipe};
use psqd_run::config::RunConfig;

/// Commands tried at every probed state: shoulder on (fold held), shoulder on and the wrist
/// folding, the elbow unfolding and the wrist folding, no command, the shoulder back.
const COMMANDS: [[f32; 3]; 5] = [
    [1.0, 0.0, 0.0],
    [1.0, 0.0, -1.0],
    [0.0, 1.0, -1.0],
    [0.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
];

fn q_at(net: &Mlp, s: &[f32], a: &[f32], input: &mut Vec<f32>, cache: &mut MlpCache) -> f32 {
    input.clear();
    input.extend_from_slice(s);
    input.extend_from_slice(a);
    net.forward(input, 1, cache)[0]
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        bail!("usage: arm_stall_probe RUN_DIR PHASE CHECKPOINT [EPISODES]");
    }
    let run = std::path::PathBuf::from(&args[1]);
    let episodes = match args.get(4) {
        Some(s) => s.parse().with_context(|| format!("{s:?}"))?,
        None => 6,
    };
    let cfg = RunConfig::load(&run)?;
    if cfg.file.env != "planar-arm" || cfg.n() != 2 {
        bail!("arm_stall_probe reads planar-arm runs with two subtasks");
    }
    let (_, w) = phase_weights(&run, &args[3])?;
    let mut level2 = recipe(&cfg, Slack::Agent).build(&w, &[0, 1])?;
    let net = |i: usize| {
        w.get(&format!("q/{}", cfg.spec.subtasks[i]))
            .with_context(|| format!("the checkpoint has no q net for subtask {i}"))
            .cloned()
    };
    let (q_avoid, q_reach) = (net(0)?, net(1)?);
    let records = read_records(&records_named(&run, &args[2]))?;
    let mut rng = Rng::new(7);
    let mut a = vec![0.0f32; cfg.spec.action_dim];
    let (mut input, mut cache) = (Vec::new(), MlpCache::default());
    for rec in records.iter().filter(|r| !r.success).take(episodes) {
        for t in [rec.states.len() / 2, rec.states.len() - 1] {
            let s = &rec.states[t];
            println!("episode {} t {t}: s = {s:.2?}", rec.episode);
            level2.act(s, &mut rng, &mut a)?;
            let (cands, logw) = level2.last_candidates();
            let (mut admitted, mut best) = (0usize, f32::NEG_INFINITY);
            for (i, (c, &l)) in cands.chunks_exact(a.len()).zip(logw).enumerate() {
                let qa = q_at(&q_avoid, s, c, &mut input, &mut cache);
                best = best.max(qa);
                admitted += usize::from(l > LN_ZERO);
                if i % 4 == 0 {
                    let qr = q_at(&q_reach, s, c, &mut input, &mut cache);
                    let mark = if l > LN_ZERO { "admitted" } else { "masked" };
                    println!("  candidate {c:+.2?}  Q_avoid {qa:+.2}  Q_reach {qr:+.2}  {mark}");
                }
            }
            println!(
                "  admitted {admitted} of {}, best Q_avoid {best:.2}",
                logw.len()
            );
            for c in COMMANDS {
                let qa = q_at(&q_avoid, s, &c, &mut input, &mut cache);
                let qr = q_at(&q_reach, s, &c, &mut input, &mut cache);
                println!("  command {c:+.1?}  Q_avoid {qa:+.2}  Q_reach {qr:+.2}");
            }
        }
    }
    Ok(())
}
