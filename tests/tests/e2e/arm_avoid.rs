//! A short in-process ASVGD pre-training of the arm's `avoid` subtask, with the learner of the
//! arm's run config (`deploy/planar-arm.toml`), on uniform-random arm data, ranks the actions
//! whose next step sweeps a link through the forbidden zone below the ones that keep clear:
//! from poses at rest next to the zone, where both kinds exist (found by trying actions in the
//! real environment), the colliding ones fall outside `A_avoid(s)` and the best-rated action
//! is a clear one.

use psqd_actors::env::planar_arm::pose_overlaps_zone;
use psqd_actors::env::{Env, PlanarArm};
use psqd_core::Rng;
use psqd_core::nn::MlpCache;
use psqd_learner::{Learner, ReplayBuffer};
use psqd_run::RunConfig;

const AVOID: usize = 0;
const TRANSITIONS: usize = 12_000;
const UPDATES: u64 = 6_000;
/// Actions tried per probe state.
const ACTIONS: usize = 64;

/// Uniform-random actions from the arm's uniform starts, 50 steps an episode; with the number
/// of steps that overlapped the zone.
fn uniform_data(n_subtasks: usize, seed: u64) -> (ReplayBuffer, usize) {
    let mut env = PlanarArm::new();
    let mut rng = Rng::new(seed);
    let mut buf = ReplayBuffer::new(6, 3, n_subtasks, TRANSITIONS).expect("capacity > 0");
    let (mut episode, mut hits) = (0u64, 0);
    while buf.len() < TRANSITIONS {
        let mut obs = env.reset(seed ^ (episode << 20)).unwrap().to_vec();
        episode += 1;
        for _ in 0..50 {
            let a = [0; 3].map(|_| rng.uniform_range(-1.0, 1.0));
            let step = env.step(&a).expect("finite actions");
            hits += usize::from(step.violation);
            buf.push(
                &obs,
                &a,
                &step.rewards[..n_subtasks],
                &step.terminals[..n_subtasks],
                step.obs,
            )
            .expect("env output is finite");
            obs.copy_from_slice(step.obs);
            if step.truncated || env.is_over() || buf.len() == TRANSITIONS {
                break;
            }
        }
    }
    (buf, hits)
}

/// Whether one step of `a` from pose `q` at rest overlaps the zone.
fn collides(env: &mut PlanarArm, q: &[f32; 3], a: &[f32; 3]) -> bool {
    env.reset_to(q).expect("probe poses are clear of the zone");
    env.step(a).expect("finite action").violation
}

/// A pose at rest and the tried actions from it that collide and that keep clear.
struct Probe {
    pose: [f32; 3],
    hit: Vec<[f32; 3]>,
    clear: Vec<[f32; 3]>,
}

/// Poses at rest, clear of the zone, from which some of `ACTIONS` uniform actions collide in
/// one step and some do not.
fn probes(count: usize) -> Vec<Probe> {
    let mut env = PlanarArm::new();
    let mut rng = Rng::new(41);
    let mut out = Vec::new();
    while out.len() < count {
        // The shoulder around the zone's bearing from the base (0.65–0.93 rad), the elbow and
        // wrist bent either way; kept when both kinds of action exist.
        let q = [
            rng.uniform_range(0.2, 1.2),
            rng.uniform_range(-0.8, 0.8),
            rng.uniform_range(-1.2, 1.2),
        ];
        if pose_overlaps_zone(&q) {
            continue;
        }
        let (mut hit, mut clear) = (Vec::new(), Vec::new());
        for _ in 0..ACTIONS {
            let a = [0; 3].map(|_| rng.uniform_range(-1.0, 1.0));
            if collides(&mut env, &q, &a) {
                hit.push(a);
            } else {
                clear.push(a);
            }
        }
        if hit.len() >= 4 && clear.len() >= 4 {
            out.push(Probe {
                pose: q,
                hit,
                clear,
            });
        }
    }
    out
}

#[test]
fn short_asvgd_training_of_avoid_ranks_colliding_actions_below_clear_ones() {
    let cfg = RunConfig::from_toml(include_str!("../../../deploy/planar-arm.toml"), &[])
        .expect("the arm's run config parses");
    let n = cfg.n();
    let mut learner =
        Learner::new(cfg.file.learner.clone(), cfg.spec.clone()).expect("the arm's learner");
    learner.set_active(&[AVOID]).expect("avoid is subtask 0");
    let (buf, hits) = uniform_data(n, 17);
    assert!(hits > 100, "only {hits} colliding transitions in the data");
    for r in learner.train(&buf, UPDATES) {
        r.expect("training stays finite");
    }
    let q = learner.trainers()[AVOID].q().clone();
    let eps = cfg.agent_eps()[AVOID];
    let mut cache = MlpCache::default();
    let mut score = |s: &[f32], a: &[f32; 3]| {
        let x: Vec<f32> = s.iter().chain(a).copied().collect();
        q.forward(&x, 1, &mut cache)[0]
    };
    let mut env = PlanarArm::new();
    let mut report = Vec::new();
    let mut bad = 0;
    let states = probes(8);
    for Probe { pose, hit, clear } in &states {
        let s = env.reset_to(pose).expect("clear pose").to_vec();
        let best_clear = clear.iter().map(|a| score(&s, a)).fold(f32::MIN, f32::max);
        let best_hit = hit.iter().map(|a| score(&s, a)).fold(f32::MIN, f32::max);
        let admitted = hit
            .iter()
            .filter(|a| score(&s, a) >= best_clear.max(best_hit) - eps)
            .count();
        if best_hit >= best_clear || admitted * 4 > hit.len() {
            bad += 1;
        }
        report.push(format!(
            "{pose:.2?}: {} colliding, best {best_hit:.2}, {admitted} admitted; {} clear, best {best_clear:.2}",
            hit.len(),
            clear.len()
        ));
    }
    assert_eq!(
        bad,
        0,
        "{bad} of {} poses rate a colliding action highest or admit a quarter of them:\n{}",
        states.len(),
        report.join("\n")
    );
}
