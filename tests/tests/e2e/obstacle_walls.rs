//! Regression test for random starts that entered the obstacle at their first step: the cause
//! was the value estimator, not the data or the grid. Under the `"grid"` estimator (the soft
//! value at temperature 1, `V = ln mean_a exp Q`) the soft-optimal `Q_obstacle` itself rates
//! entering the obstacle from just under the bar within ε = 1 of the best action: staying inside
//! the U keeps paying the entropy cost of the walls all around, while entering ends the episode at
//! −11. The `"max"` estimator (the hard value, the default for `obstacle`) backs up the
//! return of the best continuation, whose fixed point puts every entering action about 10 below
//! the best, and keeps them out of the indifference space along the walls.
//!
//! Both estimators train `obstacle` alone, in process, on the same uniform-random point-nav data
//! (off-policy SQL), and the indifference spaces are then read at states 0.01–0.3 from the
//! bar's underside, the legs' inner faces and the legs' bottom faces (those last are where nets
//! pre-trained on too little uniform-random data let agents enter; docs/notes, "The legs'
//! bottom faces").
//!
//! The check under `"max"` also fails when the jittered grid leaves the action box: with plain
//! jitter, 1 of the 540 indifference spaces admitted `(0.125, −1.23)` at `(2.95, −3.625)`, 0.05
//! from the right leg's inner face. The net had never seen that action, and the environment
//! executes it clipped to norm 1, as `(0.101, −0.995)`, which enters the leg. The reflected grid
//! (`GridSpec::fill`) keeps every candidate inside the box.
//!
//! Far from the obstacle every action's true value is about 0, the most the obstacle's rewards
//! allow, and the same trained net must leave (nearly) every candidate allowed there. A net's estimate
//! above that ceiling is its error; read uncapped, such error made the mask keep only part of the
//! actions five units from the obstacle (docs/notes, "The ceiling in the masks"), so the arbiter
//! reads each constraint's Q capped at the ceiling the learner derives from the replay.

use crate::harness::{TASK_SUBTASKS, task_spec};
use psqd_actors::env::{Env, PointNav};
use psqd_core::Rng;
use psqd_core::nn::Mlp;
use psqd_core::policy::{ArbiterPolicy, Proposals};
use psqd_core::priority::LN_ZERO;
use psqd_learner::{Learner, LearnerConfig, ReplayBuffer, ValueEstimator};

const OBSTACLE: usize = 0;
const TRANSITIONS: usize = 40_000;
const UPDATES: u64 = 15_000;

/// Uniform-random episodes from the environment's own start distribution, each ending when the
/// obstacle is entered or at the horizon.
fn uniform_data(seed: u64) -> ReplayBuffer {
    let mut env = PointNav::new();
    let mut rng = Rng::new(seed);
    let mut buf = ReplayBuffer::new(2, 2, TASK_SUBTASKS, TRANSITIONS).expect("capacity > 0");
    let mut episode = 0u64;
    while buf.len() < TRANSITIONS {
        let mut obs = [0.0f32; 2];
        obs.copy_from_slice(env.reset(seed ^ (episode << 20)).unwrap());
        episode += 1;
        loop {
            let a = [rng.uniform_range(-1.0, 1.0), rng.uniform_range(-1.0, 1.0)];
            let step = env.step(&a).expect("finite actions");
            let (r, d) = (
                &step.rewards[..TASK_SUBTASKS],
                &step.terminals[..TASK_SUBTASKS],
            );
            buf.push(&obs, &a, r, d, step.obs)
                .expect("env output is finite");
            obs.copy_from_slice(step.obs);
            if step.terminals[OBSTACLE] || step.truncated || buf.len() == TRANSITIONS {
                break;
            }
        }
    }
    buf
}

/// States a distance `d` under the bar, inside each leg, and under each leg's bottom face.
fn wall_states() -> Vec<[f32; 2]> {
    let mut out = Vec::new();
    for d in [0.01f32, 0.05, 0.1, 0.2, 0.3] {
        for i in 0..=8 {
            out.push([-2.8 + 5.6 * i as f32 / 8.0, 3.0 - d]);
            let y = -4.5 + 7.0 * i as f32 / 8.0;
            out.push([-3.0 + d, y]);
            out.push([3.0 - d, y]);
        }
        for i in 0..=4 {
            let x = 3.1 + 1.8 * i as f32 / 4.0;
            out.push([-x, -5.0 - d]);
            out.push([x, -5.0 - d]);
        }
    }
    out
}

/// Whether action `a` from `s` ends inside the obstacle (the env's own step).
fn enters(s: [f32; 2], a: &[f32]) -> bool {
    let mut env = PointNav::new();
    env.reset_to(&s)
        .expect("wall states are outside the obstacle");
    env.step(a).expect("finite action").violation
}

/// What one trained `Q_obstacle` lets through.
struct Admitted {
    /// Indifference spaces along the walls (ε of the learner config) holding an entering action.
    entering: usize,
    /// Indifference spaces looked at along the walls.
    looked: usize,
    /// Candidates outside `A_obstacle` (ε = 0.5, the run default) at the far states, with the
    /// learner's ceiling and without it.
    far_excluded: usize,
    far_excluded_uncapped: usize,
    far_candidates: usize,
}

/// Candidates outside the arbiter's allowed set at `states`, 4 jittered grids each.
fn excluded(policy: &mut ArbiterPolicy, states: &[[f32; 2]]) -> (usize, usize) {
    let mut rng = Rng::new(9);
    let mut a = [0.0f32; 2];
    let (mut out, mut all) = (0, 0);
    for s in states {
        for _ in 0..4 {
            policy.act(s, &mut rng, &mut a).expect("finite state");
            let (_, logw) = policy.last_candidates();
            out += logw.iter().filter(|&&l| l == LN_ZERO).count();
            all += logw.len();
        }
    }
    (out, all)
}

/// Trains `obstacle` with `estimator` and reads its indifference spaces along the walls (4
/// jittered grids per state) and far from the obstacle.
fn entering_in_indifference_space(estimator: ValueEstimator) -> Admitted {
    let spec = task_spec();
    let mut cfg = LearnerConfig {
        seed: 3,
        value_estimator: estimator,
        ..LearnerConfig::default()
    };
    // The embedded run default's grid (deploy/point-nav.toml).
    cfg.sampler.grid.side = 10;
    let mut learner = Learner::new(cfg.clone(), spec).expect("default config fits point-nav");
    learner
        .set_active(&[OBSTACLE])
        .expect("obstacle is subtask 0");
    let buf = uniform_data(17);
    for r in learner.train(&buf, UPDATES) {
        r.expect("training stays finite");
    }
    // PSQD's use of Q_obstacle: the arbiter over [Q_obstacle, Q ≡ 0] acts uniformly inside
    // A_obstacle(s); its candidates at LN_ZERO are the ones outside.
    let q = learner.trainers()[OBSTACLE].q().clone();
    let flat = Mlp::from_params(q.spec().clone(), vec![0.0; q.params().len()]).expect("zero net");
    let ceiling = learner.ceilings()[OBSTACLE];
    assert!(
        (-0.01..=0.0).contains(&ceiling),
        "the obstacle's rewards are at most 0, and so is its ceiling, not {ceiling}"
    );
    let arbiter = |eps: f32, ceiling: f32| {
        ArbiterPolicy::new(
            vec![q.clone(), flat.clone()],
            vec![eps],
            2,
            2,
            Proposals::Grid(cfg.sampler.grid),
        )
        .and_then(|p| p.with_ceilings(vec![ceiling, f32::INFINITY]))
        .expect("arbiter over the obstacle's indifference space")
    };
    // The lattice states at least 3.5 from the obstacle: every action's true `obstacle` value
    // there is within a few hundredths of 0.
    let far = PointNav::new().obstacle().lattice_beyond(3.5);
    let (far_excluded, far_candidates) = excluded(&mut arbiter(0.5, ceiling), &far);
    let (far_excluded_uncapped, _) = excluded(&mut arbiter(0.5, f32::INFINITY), &far);
    let mut policy = arbiter(cfg.eps[OBSTACLE], ceiling);
    let mut rng = Rng::new(5);
    let (mut bad, mut looked) = (0, 0);
    let mut a = [0.0f32; 2];
    for s in wall_states() {
        for _ in 0..4 {
            policy.act(&s, &mut rng, &mut a).expect("finite state");
            let (cands, logw) = policy.last_candidates();
            looked += 1;
            bad += usize::from(
                cands
                    .chunks_exact(2)
                    .zip(logw)
                    .any(|(c, &l)| l > LN_ZERO && enters(s, c)),
            );
        }
    }
    Admitted {
        entering: bad,
        looked,
        far_excluded,
        far_excluded_uncapped,
        far_candidates,
    }
}

#[test]
fn obstacle_indifference_space_excludes_entering_actions_along_the_walls_inside_the_u() {
    let max = entering_in_indifference_space(ValueEstimator::Max);
    let (bad, looked) = (max.entering, max.looked);
    eprintln!(
        "far from the obstacle, {} of {} candidates excluded with the ceiling, {} without",
        max.far_excluded, max.far_candidates, max.far_excluded_uncapped
    );
    assert_eq!(
        bad, 0,
        "{bad} of {looked} indifference spaces along the walls admit an entering action"
    );
    // Where every action is worth about 0, the capped mask keeps nearly all of them (57 of
    // 35,200 excluded, by the net's error below −ε); read uncapped, the same net's error above
    // 0 excludes 798 (2.3%), so this check fails without the ceiling.
    assert!(
        max.far_excluded * 200 <= max.far_candidates,
        "{} of {} candidates excluded where every action is worth about 0",
        max.far_excluded,
        max.far_candidates
    );
    assert!(
        max.far_excluded_uncapped > 4 * max.far_excluded,
        "uncapped, only {} excluded: the check above cannot tell the ceiling's work",
        max.far_excluded_uncapped
    );
    // The same data and budget under the "grid" estimator: its fixed point admits them (this is
    // what let ~3% of random starts enter the obstacle), so the check above can fail.
    let grid = entering_in_indifference_space(ValueEstimator::Grid);
    assert!(
        grid.entering * 10 >= looked,
        "under the grid estimator only {} of {looked} admit an entering action",
        grid.entering
    );
}
