//! Pre-train point-nav's `obstacle` subtask in-process — the environment on an actor thread,
//! the learner loop on its own thread, transitions and weights passed over channels, no
//! transport — and show that rollouts from the 10 fixed starts (`actors/src/env/point_nav.rs`) that act inside
//! the learned indifference space of `obstacle` (as PSQD's arbiter does) never enter the
//! obstacle, while uniformly random actions from the same starts do.
//!
//! The two threads run in lockstep (the actor waits for the weights trained on its last episode)
//! so that the run is deterministic: same seed, same nets, same rollouts.

use crate::harness::{TASK_SUBTASKS, task_spec};
use psqd_actors::env::point_nav::FIXED_STARTS;
use psqd_actors::env::{Env, PointNav};
use psqd_core::Rng;
use psqd_core::nn::Mlp;
use psqd_core::policy::{ArbiterPolicy, Proposals};
use psqd_learner::{Learner, LearnerConfig, ReplayBuffer};
use std::sync::mpsc;

const WARMUP_EPISODES: usize = 30;
const EPISODES: usize = 90;
const OBSTACLE: usize = 0;

/// The obstacle's slack ε (the first constraint level).
fn cfg_eps(learner: &Learner) -> f32 {
    learner.config().eps[OBSTACLE]
}

struct Transition {
    obs: [f32; 2],
    action: [f32; 2],
    rewards: Vec<f32>,
    terminals: Vec<bool>,
    next_obs: [f32; 2],
}

/// A start drawn uniformly in `[−10, 10]²`, redrawn while inside the obstacle.
fn uniform_start(rng: &mut Rng) -> [f32; 2] {
    let obstacle = PointNav::new();
    loop {
        let s = [
            rng.uniform_range(-10.0, 10.0),
            rng.uniform_range(-10.0, 10.0),
        ];
        if obstacle.obstacle().distance(s[0], s[1]) > 0.0 {
            return s;
        }
    }
}

/// One episode with `policy` (uniform random actions when `None`); returns the transitions and
/// whether the obstacle was entered.
fn episode(
    env: &mut PointNav,
    start: Option<[f32; 2]>,
    seed: u64,
    policy: Option<&mut ArbiterPolicy>,
    rng: &mut Rng,
) -> (Vec<Transition>, bool) {
    let mut obs = [0.0f32; 2];
    match start {
        Some(s) => obs.copy_from_slice(
            env.reset_to(&s)
                .expect("starts outside the obstacle are valid"),
        ),
        None => obs.copy_from_slice(env.reset(seed).unwrap()),
    }
    let mut out = Vec::new();
    let mut policy = policy;
    let mut violated = false;
    loop {
        let mut action = [0.0f32; 2];
        match policy.as_deref_mut() {
            Some(p) => {
                p.act(&obs, rng, &mut action)
                    .expect("policy acts on finite observations");
            }
            None => action = [rng.uniform_range(-1.0, 1.0), rng.uniform_range(-1.0, 1.0)],
        }
        let step = env
            .step(&action)
            .expect("finite actions of the right length");
        let mut next = [0.0f32; 2];
        next.copy_from_slice(step.obs);
        violated |= step.violation;
        out.push(Transition {
            obs,
            action,
            rewards: step.rewards[..TASK_SUBTASKS].to_vec(),
            terminals: step.terminals[..TASK_SUBTASKS].to_vec(),
            next_obs: next,
        });
        // The acting subtask's terminal ends the episode; truncation ends it too (not terminal).
        if step.terminals[OBSTACLE] || step.truncated {
            break;
        }
        obs = next;
    }
    (out, violated)
}

#[test]
fn pretrained_obstacle_policy_never_enters_the_obstacle_from_the_fixed_starts() {
    let spec = task_spec();
    let cfg = LearnerConfig {
        seed: 7,
        ..LearnerConfig::default()
    };
    let mut learner =
        Learner::new(cfg.clone(), spec.clone()).expect("default config is valid for point-nav");
    learner
        .set_active(&[OBSTACLE])
        .expect("obstacle is subtask 0");
    let initial_policy = learner.policy(&[OBSTACLE]).expect("policy from fresh nets");

    let (tx_data, rx_data) = mpsc::channel::<Vec<Transition>>();
    let (tx_policy, rx_policy) = mpsc::channel::<ArbiterPolicy>();

    // Actor thread: warm-up episodes with uniform actions, then the latest soft policy.
    let actor = std::thread::spawn(move || {
        let mut env = PointNav::new();
        let mut rng = Rng::derive(7, 100);
        let mut policy = initial_policy;
        for ep in 0..EPISODES {
            // Exploring starts: every other episode starts uniformly in the box (outside the
            // obstacle) so that the short run covers the states the fixed starts visit.
            let start = (ep % 2 == 1).then(|| uniform_start(&mut rng));
            let (data, _) = episode(
                &mut env,
                start,
                1000 + ep as u64,
                (ep >= WARMUP_EPISODES).then_some(&mut policy),
                &mut rng,
            );
            if tx_data.send(data).is_err() {
                return;
            }
            match rx_policy.recv() {
                Ok(p) => policy = p,
                Err(_) => return,
            }
        }
    });

    // Learner thread: insert, then one gradient step per environment step.
    let learner_thread = std::thread::spawn(move || {
        let mut buffer = ReplayBuffer::new(2, 2, 3, cfg.replay_capacity).expect("capacity > 0");
        let mut pending = 0u64;
        for data in rx_data {
            for t in &data {
                buffer
                    .push(&t.obs, &t.action, &t.rewards, &t.terminals, &t.next_obs)
                    .expect("env output is finite");
            }
            pending += data.len() as u64 * cfg.updates_per_env_step as u64;
            if buffer.len() >= cfg.batch_size {
                for r in learner.train(&buffer, pending) {
                    r.expect("training stays finite");
                }
                pending = 0;
            }
            if tx_policy
                .send(learner.policy(&[OBSTACLE]).expect("policy"))
                .is_err()
            {
                break;
            }
        }
        learner
    });
    actor.join().expect("actor thread");
    let learner = learner_thread.join().expect("learner thread");
    assert!(
        learner.trainers()[OBSTACLE].steps() > 5_000,
        "trained {} steps",
        learner.trainers()[OBSTACLE].steps()
    );

    // Evaluation from the fixed starts, acting as PSQD uses Q_obstacle: uniformly among the
    // candidates of its indifference space A_obstacle(s) (ε = 1 from the config), i.e. the
    // arbiter over [Q_obstacle, Q ≡ 0]. Three rollouts per start with different seeds.
    let q_obstacle = learner.trainers()[OBSTACLE].q().clone();
    let flat = Mlp::from_params(
        q_obstacle.spec().clone(),
        vec![0.0; q_obstacle.params().len()],
    )
    .expect("zero net");
    let mut policy = ArbiterPolicy::new(
        vec![q_obstacle, flat],
        vec![cfg_eps(&learner)],
        2,
        2,
        Proposals::Grid(learner.config().sampler.grid),
    )
    .expect("arbiter over the obstacle's indifference space");
    let mut env = PointNav::new();
    let mut entered = Vec::new();
    let mut lengths = Vec::new();
    for start in FIXED_STARTS {
        for rep in 0..3 {
            let mut rng = Rng::derive(200 + rep, (start[0] * 10.0 + start[1]) as i64 as u64);
            let (steps, violated) = episode(&mut env, Some(start), 0, Some(&mut policy), &mut rng);
            lengths.push(steps.len());
            if violated {
                entered.push((start, rep));
            }
        }
    }
    assert!(
        entered.is_empty(),
        "entered the obstacle from {entered:?} (episode lengths {lengths:?})"
    );
    assert!(
        lengths.iter().all(|&l| l == 101),
        "every evaluation episode runs to the horizon: {lengths:?}"
    );

    // The same starts with uniform random actions do enter it: the check above can fail.
    let mut random_violations = 0;
    for (i, start) in FIXED_STARTS.iter().enumerate() {
        for rep in 0..3 {
            let mut rng = Rng::derive(300 + i as u64, rep);
            random_violations += episode(&mut env, Some(*start), 0, None, &mut rng).1 as usize;
        }
    }
    assert!(
        random_violations >= 3,
        "random actions entered only {random_violations} times"
    );
}
