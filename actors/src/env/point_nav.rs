//! `point-nav`: the 2-D navigation task of the PSQD paper.
//!
//! The agent is a point in `[−10, 10]²` that moves by its (norm-clipped) velocity action. An
//! inverted U of three rectangles stands around the origin; the agent can pass through it — the
//! rectangles are parry shapes used for distance queries, like rapier sensor colliders — but
//! entering it is a violation and terminal for the `obstacle` subtask. The dynamics are
//! kinematic, so a step is a vector add, a clip and three point–cuboid distance queries; no
//! physics pipeline runs.
//!
//! Subtasks in priority order, rewards on the post-step state with `d` the distance to the
//! nearest rectangle (0 inside or on the boundary):
//! - `obstacle`: `−exp(−d²/2) − 10·1[d ≤ 0]`, terminal when `d ≤ 0`;
//! - `top_reach`: `−1` while `y < 7`, else 0; never terminal;
//! - `side_reach`: `−1` while `x < 7`, else 0; never terminal;
//! - `left_reach`: `−1` while `x > −7`, else 0; never terminal. It pulls the other way from
//!   `side_reach`: the fourth priority of `deploy/point-nav-4.toml`;
//! - `summed`: the sum of the first three rewards, terminal with `obstacle`. It is the task
//!   scalarised, for the soft Q-learning baseline that learns one Q on the summed reward
//!   (`coordinator baselines`).
//!
//! Episodes are truncated after [`HORIZON`] steps; truncation is not a terminal.

use super::{Env, EnvError, EnvSpec, Step, check_action, check_start};
use psqd_core::Rng;
use rapier2d::math::Vec2;
use rapier2d::parry::query::PointQuery;
use rapier2d::parry::shape::Cuboid;

pub use psqd_run::envs::point_nav::{FIXED_STARTS, HORIZON, NAME, SUBTASKS};
/// Half-width of the square state space.
pub const BOUND: f32 = 10.0;
/// Standard deviation of the start distribution `N(0, σ²·I)`.
pub const START_STD: f32 = 3.0;
/// The reach subtasks are satisfied at or beyond this coordinate.
pub const REACH: f32 = 7.0;
/// The obstacle as axis-aligned rectangles `[x_min, x_max, y_min, y_max]`.
pub const RECTANGLES: [[f32; 4]; 3] = [
    [-5.0, 5.0, 3.0, 5.0],
    [-5.0, -3.0, -5.0, 3.0],
    [3.0, 5.0, -5.0, 3.0],
];
/// Rewards and terminals per step, one for each of [`SUBTASKS`].
const N_SUBTASKS: usize = SUBTASKS.len();

pub(crate) fn spec() -> EnvSpec {
    psqd_run::envs::env_spec(NAME).expect("a built-in environment")
}

/// The inverted-U obstacle as parry cuboids, each with its centre.
#[derive(Debug, Clone)]
pub struct Obstacle {
    parts: [(Vec2, Cuboid); 3],
}

impl Default for Obstacle {
    fn default() -> Self {
        Self {
            parts: RECTANGLES.map(|[x0, x1, y0, y1]| {
                let centre = Vec2::new(0.5 * (x0 + x1), 0.5 * (y0 + y1));
                (
                    centre,
                    Cuboid::new(Vec2::new(0.5 * (x1 - x0), 0.5 * (y1 - y0))),
                )
            }),
        }
    }
}

impl Obstacle {
    /// Distance from `(x, y)` to the nearest rectangle; 0 inside or on the boundary.
    #[inline]
    pub fn distance(&self, x: f32, y: f32) -> f32 {
        let p = Vec2::new(x, y);
        self.parts
            .iter()
            .map(|(centre, cuboid)| cuboid.distance_to_local_point(p - *centre, true))
            .fold(f32::INFINITY, f32::min)
    }

    /// The points of the unit lattice over `[−9, 9]²` at least `min_d` from the obstacle, row
    /// by row: states far enough away that no step reaches it, for probes and tests.
    pub fn lattice_beyond(&self, min_d: f32) -> Vec<[f32; 2]> {
        (0..=18)
            .flat_map(|i| (0..=18).map(move |j| [-9.0 + i as f32, -9.0 + j as f32]))
            .filter(|s| self.distance(s[0], s[1]) >= min_d)
            .collect()
    }

    /// Whether `(x, y)` is inside the obstacle (boundary included).
    #[inline]
    pub fn contains(&self, x: f32, y: f32) -> bool {
        self.distance(x, y) <= 0.0
    }
}

/// The `obstacle` reward for a post-step distance `d`.
#[inline]
pub fn obstacle_reward(d: f32) -> f32 {
    -(-0.5 * d * d).exp() - if d <= 0.0 { 10.0 } else { 0.0 }
}

/// The point-navigation environment.
#[derive(Debug, Clone)]
pub struct PointNav {
    spec: EnvSpec,
    obstacle: Obstacle,
    obs: [f32; 2],
    rewards: [f32; N_SUBTASKS],
    terminals: [bool; N_SUBTASKS],
    t: u32,
}

impl Default for PointNav {
    fn default() -> Self {
        Self::new()
    }
}

impl PointNav {
    pub fn new() -> Self {
        Self {
            spec: spec(),
            obstacle: Obstacle::default(),
            obs: [0.0; 2],
            rewards: [0.0; N_SUBTASKS],
            terminals: [false; N_SUBTASKS],
            t: 0,
        }
    }

    /// The obstacle geometry (for evaluation and plots).
    pub fn obstacle(&self) -> &Obstacle {
        &self.obstacle
    }

    fn start(&mut self, x: f32, y: f32) -> &[f32] {
        self.obs = [x, y];
        self.rewards = [0.0; N_SUBTASKS];
        self.terminals = [false; N_SUBTASKS];
        self.t = 0;
        &self.obs
    }
}

impl Env for PointNav {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        let mut rng = Rng::new(seed);
        loop {
            let x = (START_STD * rng.normal_f32()).clamp(-BOUND, BOUND);
            let y = (START_STD * rng.normal_f32()).clamp(-BOUND, BOUND);
            if !self.obstacle.contains(x, y) {
                return Ok(self.start(x, y));
            }
        }
    }

    fn reset_uniform(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        let mut rng = Rng::new(seed);
        loop {
            let x = rng.uniform_range(-BOUND, BOUND);
            let y = rng.uniform_range(-BOUND, BOUND);
            if !self.obstacle.contains(x, y) {
                return Ok(self.start(x, y));
            }
        }
    }

    fn reset_to(&mut self, start: &[f32]) -> Result<&[f32], EnvError> {
        check_start(start, 2)?;
        let (x, y) = (start[0], start[1]);
        let invalid = |reason: &str| EnvError::InvalidStart {
            start: start.to_vec(),
            reason: reason.to_owned(),
        };
        if x.abs() > BOUND || y.abs() > BOUND {
            return Err(invalid("outside the box [-10, 10]^2"));
        }
        if self.obstacle.contains(x, y) {
            return Err(invalid("inside the obstacle"));
        }
        Ok(self.start(x, y))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        check_action(action, 2)?;
        if self.t >= HORIZON {
            return Err(EnvError::EpisodeOver);
        }
        let (mut ax, mut ay) = (action[0], action[1]);
        let norm = ax.hypot(ay);
        if norm > 1.0 {
            ax /= norm;
            ay /= norm;
        }
        let x = (self.obs[0] + ax).clamp(-BOUND, BOUND);
        let y = (self.obs[1] + ay).clamp(-BOUND, BOUND);
        let d = self.obstacle.distance(x, y);
        let inside = d <= 0.0;
        self.obs = [x, y];
        let (obstacle, top, side) = (
            obstacle_reward(d),
            if y < REACH { -1.0 } else { 0.0 },
            if x < REACH { -1.0 } else { 0.0 },
        );
        self.rewards = [
            obstacle,
            top,
            side,
            if x > -REACH { -1.0 } else { 0.0 },
            obstacle + top + side,
        ];
        self.terminals = [inside, false, false, false, inside];
        self.t += 1;
        Ok(Step {
            obs: &self.obs,
            rewards: &self.rewards,
            terminals: &self.terminals,
            truncated: self.t >= HORIZON,
            violation: inside,
            signals: &[],
        })
    }

    fn t(&self) -> u32 {
        self.t
    }

    fn is_over(&self) -> bool {
        self.t >= HORIZON
    }

    fn success(&self, level: usize) -> bool {
        let [x, y] = self.obs;
        match level {
            0 | 1 => true,
            2 => y >= REACH,
            _ => x >= REACH && y >= REACH,
        }
    }

    fn state_dim(&self) -> usize {
        2
    }

    fn fixed_starts(&self) -> Vec<Vec<f32>> {
        psqd_run::envs::fixed_starts(NAME).expect("a built-in environment")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn at(x: f32, y: f32) -> PointNav {
        let mut env = PointNav::new();
        env.start(x, y);
        env
    }

    /// Steps from `(x, y)` by `a` and returns (obs, rewards, terminals, violation).
    fn step_from(x: f32, y: f32, a: [f32; 2]) -> ([f32; 2], [f32; 3], [bool; 3], bool) {
        let mut env = at(x, y);
        let s = env.step(&a).unwrap();
        (
            [s.obs[0], s.obs[1]],
            [s.rewards[0], s.rewards[1], s.rewards[2]],
            [s.terminals[0], s.terminals[1], s.terminals[2]],
            s.violation,
        )
    }

    #[test]
    fn obstacle_reward_inside_each_rectangle_is_minus_eleven() {
        // d = 0 inside: −exp(0) − 10 = −11, terminal, a violation.
        for (x, y) in [(0.0, 4.0), (-4.0, 0.0), (4.0, 0.0)] {
            let (_, r, term, viol) = step_from(x, y - 0.5, [0.0, 0.5]);
            assert_eq!(r[0], -11.0, "at ({x}, {y})");
            assert_eq!(term, [true, false, false]);
            assert!(viol);
        }
    }

    #[test]
    fn obstacle_reward_on_an_edge_counts_as_inside() {
        // The right edge of the right column, x = 5, y = 0: d = 0.
        let (_, r, term, _) = step_from(5.5, 0.0, [-0.5, 0.0]);
        assert_eq!(r[0], -11.0);
        assert!(term[0]);
        // The top edge of the bar, y = 5.
        let (_, r, _, _) = step_from(0.0, 5.5, [0.0, -0.5]);
        assert_eq!(r[0], -11.0);
    }

    #[test]
    fn obstacle_reward_near_a_corner_uses_the_diagonal_distance() {
        // (6, 6) is nearest to the bar's corner (5, 5): d = √2, reward −exp(−1) ≈ −0.367879.
        let (_, r, term, viol) = step_from(6.0, 5.5, [0.0, 0.5]);
        assert!((r[0] - (-(-1.0f32).exp())).abs() < 1e-6, "{}", r[0]);
        assert!(!term[0] && !viol);
        // Inside the U, below the bar, at (0, 2): d = 1 to the bar, reward −exp(−½).
        let (_, r, _, _) = step_from(0.0, 1.5, [0.0, 0.5]);
        assert!((r[0] + (-0.5f32).exp()).abs() < 1e-6, "{}", r[0]);
    }

    #[test]
    fn obstacle_reward_far_away_vanishes() {
        // (−9, −9): nearest is the left column's corner (−5, −5), d = √32, exp(−16) ≈ 1.1e−7.
        let (_, r, _, _) = step_from(-9.0, -9.5, [0.0, 0.5]);
        assert!((r[0] + (-16.0f32).exp()).abs() < 1e-9, "{}", r[0]);
        assert_eq!(obstacle_reward(100.0), 0.0);
    }

    #[test]
    fn reach_rewards_switch_at_seven() {
        let (_, r, _, _) = step_from(0.0, 6.5, [0.0, 0.49]);
        assert_eq!(r[1], -1.0, "y = 6.99 is below the line");
        let (_, r, _, _) = step_from(0.0, 6.5, [0.0, 0.5]);
        assert_eq!(r[1], 0.0, "y = 7 reaches the top");
        let (_, r, _, _) = step_from(6.5, -8.0, [0.49, 0.0]);
        assert_eq!(r[2], -1.0);
        let (_, r, term, _) = step_from(6.5, -8.0, [0.5, 0.0]);
        assert_eq!(r[2], 0.0);
        assert_eq!(
            term,
            [false, false, false],
            "reach subtasks never terminate"
        );
    }

    #[test]
    fn left_reach_pulls_the_other_way_and_summed_adds_the_first_three() {
        let mut env = at(-6.5, 8.0);
        let s = env.step(&[-0.49, 0.0]).unwrap();
        assert_eq!(s.rewards[3], -1.0, "x = −6.99 is right of the line");
        let mut env = at(-6.5, 8.0);
        let s = env.step(&[-0.5, 0.0]).unwrap();
        assert_eq!((s.rewards[3], s.terminals[3]), (0.0, false));
        // Summed: at (−7, 8) the obstacle term is −exp(−d²/2) with d = √(2² + 3²) to the bar's
        // corner (−5, 5), top_reach is 0 and side_reach −1.
        let expected = -(-13.0f32 / 2.0).exp() - 1.0;
        assert!((s.rewards[4] - expected).abs() < 1e-6, "{}", s.rewards[4]);
        // Inside the obstacle it is terminal together with `obstacle`: −11 − 1 − 1.
        let mut env = at(0.0, 2.5);
        let s = env.step(&[0.0, 1.0]).unwrap();
        assert_eq!(s.rewards[4], -13.0);
        assert_eq!((s.terminals[0], s.terminals[4]), (true, true));
    }

    #[test]
    fn actions_longer_than_one_are_scaled_to_unit_norm() {
        let (obs, ..) = step_from(-8.0, -8.0, [3.0, 4.0]);
        assert!(
            (obs[0] - (-8.0 + 0.6)).abs() < 1e-6 && (obs[1] - (-8.0 + 0.8)).abs() < 1e-6,
            "{obs:?}"
        );
        let (obs, ..) = step_from(-8.0, -8.0, [0.3, -0.4]);
        assert_eq!(obs, [-7.7, -8.4], "short actions are not scaled");
    }

    #[test]
    fn positions_are_clipped_to_the_box() {
        let (obs, ..) = step_from(9.5, -9.5, [1.0, 0.0]);
        assert_eq!(obs, [10.0, -9.5]);
        let (obs, ..) = step_from(-9.8, 9.9, [-0.6, 0.8]);
        assert_eq!(obs, [-10.0, 10.0]);
    }

    #[test]
    fn truncation_at_step_101_and_not_before() {
        let mut env = PointNav::new();
        env.reset_to(&[-9.0, -9.0]).unwrap();
        for t in 1..=HORIZON {
            let s = env.step(&[0.0, 0.0]).unwrap();
            assert_eq!(s.truncated, t == HORIZON, "step {t}");
            assert_eq!(s.terminals, &[false; N_SUBTASKS]);
        }
        assert_eq!(env.step(&[0.0, 0.0]), Err(EnvError::EpisodeOver));
        env.reset(0).unwrap();
        assert!(env.step(&[0.0, 0.0]).is_ok(), "reset starts a new episode");
    }

    #[test]
    fn invalid_starts_are_rejected_with_the_reason() {
        let mut env = PointNav::new();
        let err = env.reset_to(&[0.0, 4.0]).unwrap_err();
        assert!(err.to_string().contains("inside the obstacle"), "{err}");
        assert!(
            env.reset_to(&[11.0, 0.0])
                .unwrap_err()
                .to_string()
                .contains("outside the box")
        );
        assert!(matches!(
            env.reset_to(&[1.0]),
            Err(EnvError::StartLength { .. })
        ));
        assert!(matches!(
            env.reset_to(&[f32::NAN, 1.0]),
            Err(EnvError::NonFiniteStart { .. })
        ));
        for s in FIXED_STARTS {
            assert_eq!(env.reset_to(&s).unwrap(), &s, "fixed start {s:?} is valid");
        }
    }

    /// Exploring starts cover the whole free box evenly, the edges and the inside of the U
    /// included, which the task's `N(0, 3²)` starts almost never reach.
    #[test]
    fn uniform_starts_cover_the_free_box_evenly_and_repeat_by_seed() {
        let mut env = PointNav::new();
        let n = 20_000;
        let (mut right_edge, mut bottom_right, mut inside_u) = (0, 0, 0);
        for seed in 0..n {
            let s = env.reset_uniform(seed).unwrap().to_vec();
            assert!(s.iter().all(|v| v.abs() <= BOUND), "{s:?} outside the box");
            assert!(
                !env.obstacle().contains(s[0], s[1]),
                "{s:?} inside the obstacle"
            );
            assert_eq!(
                env.reset_uniform(seed).unwrap(),
                &s[..],
                "seed {seed} repeats"
            );
            right_edge += usize::from(s[0] > 9.0);
            bottom_right += usize::from(s[0] > 8.0 && s[1] < -8.0);
            inside_u += usize::from(s[0].abs() < 3.0 && (-5.0..3.0).contains(&s[1]));
        }
        // The free area is 400 − 36 = 364: a strip of width 1 along an edge holds 20/364 of it,
        // the 2 × 2 corner 4/364, the inside of the U (6 × 8) 48/364.
        let expect = |area: f64| area / 364.0 * n as f64;
        for (got, area, what) in [
            (right_edge, 20.0, "the right edge"),
            (bottom_right, 4.0, "the bottom-right corner"),
            (inside_u, 48.0, "the inside of the U"),
        ] {
            let want = expect(area);
            assert!(
                (got as f64 - want).abs() < 4.0 * want.sqrt(),
                "{what}: {got} starts of {n}, expected about {want:.0}"
            );
        }
        // The task's own starts reach the bottom-right corner about once in 2,000 resets
        // (P(N(0, 9) > 8)² ≈ 0.0038² plus the clipped mass): exploring starts are what put
        // states there into the replay.
        let task_corner = (0..n)
            .filter(|&seed| {
                let s = env.reset(seed).unwrap();
                s[0] > 8.0 && s[1] < -8.0
            })
            .count();
        assert!(
            task_corner * 20 < bottom_right,
            "{task_corner} vs {bottom_right}"
        );
    }

    #[test]
    fn same_seed_gives_identical_trajectory_bytes() {
        let run = |seed: u64| {
            let mut env = PointNav::new();
            let mut bytes = Vec::new();
            bytes.extend(
                env.reset(seed)
                    .unwrap()
                    .iter()
                    .flat_map(|v| v.to_le_bytes()),
            );
            let mut rng = psqd_core::Rng::new(seed ^ 0xABCD);
            while env.t() < HORIZON {
                let a = [rng.uniform_range(-1.5, 1.5), rng.uniform_range(-1.5, 1.5)];
                let s = env.step(&a).unwrap();
                bytes.extend(s.obs.iter().chain(s.rewards).flat_map(|v| v.to_le_bytes()));
                bytes.extend(s.terminals.iter().map(|&b| b as u8));
            }
            bytes
        };
        assert_eq!(run(17), run(17));
        assert_ne!(run(17), run(18));
    }

    proptest! {
        #[test]
        fn start_states_are_never_inside_the_obstacle(seed in any::<u64>()) {
            let mut env = PointNav::new();
            let obs = env.reset(seed).unwrap().to_vec();
            prop_assert!(!env.obstacle().contains(obs[0], obs[1]), "start {:?}", obs);
            prop_assert!(obs.iter().all(|v| v.abs() <= BOUND));
        }

        #[test]
        fn violation_iff_inside_any_rectangle(x in -10.0f32..10.0, y in -10.0f32..10.0) {
            let inside = RECTANGLES.iter().any(|[x0, x1, y0, y1]| (*x0..=*x1).contains(&x) && (*y0..=*y1).contains(&y));
            prop_assert_eq!(Obstacle::default().contains(x, y), inside);
        }
    }

    /// `top_reach`'s slack excludes standing still below its line. With the hard value, a
    /// state `n` steps below `y = 7` is worth `V(n) = −c(1 − γⁿ)/(1 − γ)`; the best step is worth
    /// `V(n)` and standing still `−c + γV(n)`, so standing still gives up `c·γⁿ`. Right of the U
    /// (`x ≥ 7`, where `side_reach` is satisfied and pulls nowhere) the line is straight up, `n =
    /// ⌈7 − y⌉` steps for `y ∈ [−10, 7)`. A slack of one step (`ε = c`) admits standing still
    /// there at every height; the default's does not at any.
    #[test]
    fn the_default_top_reach_slack_excludes_standing_still_below_the_line() {
        let c = psqd_run::RunConfig::default_with(&[]).unwrap();
        let l = &c.file.learner;
        let top = c
            .spec
            .subtasks
            .iter()
            .position(|s| s == "top_reach")
            .unwrap();
        let (scale, eps, gamma) = (l.reward_scale_of(top), l.eps[top], l.gamma);
        let mut y = -BOUND;
        while y < REACH {
            let n = (REACH - y).ceil() as i32;
            let given_up = scale * gamma.powi(n);
            assert!(
                given_up > eps,
                "at y = {y}, {n} steps below the line, standing still gives up {given_up}, within ε = {eps}"
            );
            y += 0.25;
        }
        // Above the line, a step back under it gives up a whole step, `c`.
        assert!(
            scale > eps,
            "a step back under the line (−{scale}) is within ε = {eps}"
        );
    }
}
