//! The learning result with the embedded default config, as a user runs it: `coordinator up`
//! with no overrides, every phase of the default point-nav run, in the suite (the README's test
//! command and CI run it). The agents must be safe from every fixed start, zero-shot, at level 2
//! and at level 3. At level 3 at least 9 of the 10 fixed starts must end at the top and in the
//! top-right corner; at level 2 at least 9 at the top. The level-2 adaptation must have trained
//! on (almost) none of pre-training's transitions into the obstacle: keeping them was the cause
//! of the goal misses of earlier code (RESULTS.md, "Adapting on the arbiter's own data"), and
//! this test fails on that code.
//!
//! Why 9 and not 10: a run's result depends on how the actors' transitions interleave in the
//! replay, which is timing, so no seed pins it, and two kinds of miss remain (RESULTS.md, "The
//! slack of the goal constraint"). Above `y = 7` `top_reach` pays nothing, so the level-2
//! Boltzmann policy (temperature 1/3) wanders there, and success is judged at the last state:
//! re-evaluated from 1,000 random starts, the level-2 agents of five seeds ended just under the
//! line in 1–6 of 1,010 episodes each. And in some runs the adapted `top_reach` is flat at the
//! right edge of the box, so the agents from (8, −9) stay near (10, −8.5), at level 2 and at
//! level 3: one run in the five of the last sweep, and one CI run of this test.

use crate::harness::*;
use psqd_actors::env::point_nav::PointNav;
use psqd_learner::replay::{Batch, ReplayBuffer};
use std::path::Path;
use std::time::Duration;

/// Transitions in the replay of `dir`'s `tag` checkpoint that enter the obstacle from outside
/// it (`obstacle`, the default's first subtask, is terminal exactly there).
fn entering_transitions(dir: &Path, tag: &str) -> usize {
    let ck = checkpoint_of(dir, tag).unwrap_or_else(|| panic!("no {tag} checkpoint in {dir:?}"));
    let replay = ReplayBuffer::load(&ck.join("replay.bin")).expect("the checkpoint's replay");
    let mut b = Batch::default();
    replay.gather(&(0..replay.len()).collect::<Vec<_>>(), &mut b);
    let (obs_dim, _, n) = replay.dims();
    let env = PointNav::new();
    (0..b.size)
        .filter(|&i| {
            let s = &b.obs[i * obs_dim..];
            b.terminals[i * n] == 1.0 && !env.obstacle().contains(s[0], s[1])
        })
        .count()
}

#[test]
fn default_run_is_safe_from_every_fixed_start_and_reaches_the_top_then_the_corner() {
    let tmp = TempDir::new("default-run");
    let dir = tmp.0.join("run");
    let c = Coordinator::up(&dir, &[], &[]);
    let seen = prove_scans_see(&dir);
    let (ok, log) = c.finish(Duration::from_secs(1800));
    assert!(ok, "{}", log.join("\n"));
    let s = summary(&dir);
    let fixed = |phase: &str| -> Vec<serde_json::Value> {
        let e = s["evals"]
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["phase"] == phase)
            .expect(phase)
            .clone();
        e["fixed_starts"].as_array().unwrap().clone()
    };
    let viol = |fs: &[serde_json::Value]| {
        fs.iter()
            .map(|f| f["violation_steps"].as_u64().unwrap())
            .sum::<u64>()
    };
    let end = |f: &serde_json::Value| {
        (
            f["final_obs"][0].as_f64().unwrap(),
            f["final_obs"][1].as_f64().unwrap(),
        )
    };
    let (zero_shot, level2, level3) = (
        fixed("zero_shot_eval"),
        fixed("eval[2]"),
        fixed("final_eval"),
    );
    assert_eq!(
        viol(&level3),
        0,
        "the adapted agent never enters the obstacle: {level3:?}"
    );
    assert!(
        viol(&zero_shot) <= viol(&level3),
        "zero-shot violates no more than the adapted agent"
    );
    assert_eq!(viol(&level2), 0);
    let top = level2.iter().filter(|f| end(f).1 >= 7.0).count();
    assert!(
        top >= 9,
        "the level-2 agent ends at the top from {top}/10 starts: {level2:?}"
    );
    let top3 = level3.iter().filter(|f| end(f).1 >= 7.0).count();
    assert!(
        top3 >= 9,
        "the level-3 agent ends at the top from {top3}/10 starts: {level3:?}"
    );
    let corner = level3
        .iter()
        .filter(|f| end(f).0 >= 7.0 && end(f).1 >= 7.0)
        .count();
    assert!(
        corner >= 9,
        "the level-3 agent ends in the top-right corner from {corner}/10 starts: {level3:?}"
    );
    eprintln!(
        "default run: {:.0} s; level 2: top from {top}/10 fixed starts; level 3: top from \
         {top3}/10, corner from {corner}/10",
        s["wall_seconds"].as_f64().unwrap()
    );
    // The adapted levels learn from what their own arbiters can do: pre-training's explorers
    // walk into (and through) the obstacle, and online adaptation drops those transitions
    // (`learner.filter_online`) instead of teaching `Q_top_reach` a way its arbiter never takes.
    let (pretrained, adapting) = (
        entering_transitions(&dir, "pretrain"),
        entering_transitions(&dir, "adapt[2]"),
    );
    assert!(
        pretrained >= 50,
        "pre-training's replay holds {pretrained} transitions into the obstacle: the check must see them"
    );
    assert!(
        adapting * 20 <= pretrained,
        "level 2 adapted on {adapting} transitions into the obstacle, of pre-training's {pretrained}"
    );
    assert_clean(&seen);
}
