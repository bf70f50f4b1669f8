//! `planar-arm`: a 3-link arm that must reach around a forbidden zone — the 2-D counterpart of
//! the PSQD paper's Franka Panda experiment.
//!
//! ## Geometry (world units, radians)
//! - Fixed base at the origin, no gravity (the arm lies on a table, seen from above).
//! - Links of lengths [`LINK_LENGTHS`] = 1.0, 0.8, 0.6 and half-width [`LINK_HALF_WIDTH`] = 0.05,
//!   each a rapier2d cuboid collider on a dynamic body; the bodies form one rapier multibody
//!   chained by revolute joints (joint `i` at the distal end of link `i − 1`).
//! - Joint ranges [`JOINT_RANGES`]: shoulder `[−π, π]`, elbow and wrist `[−2.8, 2.8]`.
//! - Actions `a ∈ [−1, 1]³` (clamped) set each joint motor's target angle relative to the
//!   joint's angle at the start of the step: `clamp(angle + COMMAND_STEP · a, lo, hi)`, with
//!   [`COMMAND_STEP`] = 0.3 rad, so `a = 0` holds the pose; the motors are position servos with a
//!   speed limit of [`MAX_JOINT_SPEED`] = 3 rad/s. One env step is [`SUBSTEPS`] = 4 physics
//!   steps of [`PHYSICS_DT`] = 0.025 s (0.1 s in all). Relative rather than absolute targets:
//!   with absolute ones a uniform action moves a folded joint back towards the middle of its
//!   range nineteen times in twenty, and the soft policies, measured against uniform actions,
//!   could not hold the fold the detour needs (docs/notes, "The planar arm").
//! - Forbidden zone [`ZONE`]: the square `x, y ∈ [1.2, 1.6]`, across the straight arm's sweep
//!   from the start pose to the target, at a radius (≥ 1.69) that a folded arm never reaches.
//! - Start pose: every joint uniform over its range, redrawn until no link overlaps the zone
//!   (so about half of the starts have the zone between them and the target); at rest.
//!   Evaluation adds the ten documented poses of [`FIXED_STARTS`].
//! - Target: the end effector of the pose [`TARGET_POSE`] = (π/2, 0.3, 0.3), i.e. about
//!   (−0.575, 2.259), reached within [`REACH_TOLERANCE`] = 0.15.
//!
//! Straight joint-space motion from the start to the target pose sweeps the wrist and last link
//! through the zone; the detour "fold the wrist, fold the elbow, swing the shoulder, unfold" does
//! not. The tests drive both through the real physics.
//!
//! ## Subtasks (priority order)
//! - `avoid`: −10 for every env step in which any link collider overlaps the zone (checked after
//!   every physics sub-step, so a fast swing cannot tunnel through); never terminal.
//! - `reach`: −1 per step; +100 and terminal when the end effector is within tolerance; plus
//!   the potential-based shaping `γ_s·Φ(s') − Φ(s)` with `Φ = −REACH_SHAPING · distance to the
//!   target` ([`REACH_SHAPING`] = 1, `γ_s` = [`SHAPING_GAMMA`] = 0.99, `Φ = 0` once reached).
//!   A shaping of this form leaves the optimal policies unchanged at discount `γ_s` (it shifts
//!   every `Q(s, ·)` by `−Φ(s)`, which no Boltzmann policy over the actions of `s` sees, under
//!   any mask); it tells the learner from the first step which way the target lies.
//! - `summed`: the sum of the two, terminal with `reach`: the task scalarised, for the soft
//!   Q-learning baseline on the summed reward (`coordinator baselines`).
//!
//! Observation: the three joint angles, then the three joint angular velocities.

use super::{Env, EnvError, EnvSpec, Step, check_action, check_start};
use psqd_core::Rng;
use rapier2d::math::{Pose, Vec2};
use rapier2d::parry::query::details::intersection_test_cuboid_cuboid;
use rapier2d::parry::shape::Cuboid;
use rapier2d::prelude::{
    ColliderBuilder, ColliderHandle, InteractionGroups, JointAxis, MultibodyJointHandle,
    MultibodyLink, PhysicsWorld, RevoluteJointBuilder, RigidBodyBuilder,
};
#[cfg(test)]
use std::f32::consts::FRAC_PI_4;
use std::f32::consts::{FRAC_PI_2, PI};

pub use psqd_run::envs::planar_arm::{FIXED_STARTS, HORIZON, NAME, SUBTASKS};
/// Link lengths, base to tip.
pub const LINK_LENGTHS: [f32; 3] = [1.0, 0.8, 0.6];
/// Half of each link's width.
pub const LINK_HALF_WIDTH: f32 = 0.05;
/// `[lo, hi]` of each joint's target angle.
pub const JOINT_RANGES: [[f32; 2]; 3] = [[-PI, PI], [-2.8, 2.8], [-2.8, 2.8]];
/// The forbidden rectangle `[x_min, x_max, y_min, y_max]`.
pub const ZONE: [f32; 4] = [1.2, 1.6, 1.2, 1.6];
/// The pose whose end effector defines the target.
pub const TARGET_POSE: [f32; 3] = [FRAC_PI_2, 0.3, 0.3];
/// Distance of the end effector to the target that counts as reached.
pub const REACH_TOLERANCE: f32 = 0.15;
/// Physics sub-steps per env step.
pub const SUBSTEPS: usize = 4;
/// Length of one physics sub-step in seconds.
pub const PHYSICS_DT: f32 = 0.025;
/// The joints' speed limit (rad/s): a joint turns at most 0.3 rad per env step.
pub const MAX_JOINT_SPEED: f32 = 3.0;
/// The servo: before every physics sub-step each joint's motor is given the velocity
/// `clamp(SERVO_GAIN · (target − angle), ±MAX_JOINT_SPEED)`, which its velocity motor
/// (acceleration-based, factor [`SERVO_DAMPING`]) tracks within a few milliseconds. A pose
/// settles at the speed limit and then exponentially (time constant 1/`SERVO_GAIN` s), and
/// commanding the pose the arm is in stops it within one sub-step, at any speed.
const SERVO_GAIN: f32 = 10.0;
const SERVO_DAMPING: f32 = 120.0;
/// Reward of `avoid` in a step that overlaps the zone.
pub const ZONE_PENALTY: f32 = -10.0;
/// Reward of `reach` in the step that reaches the target.
pub const REACH_BONUS: f32 = 100.0;
/// Largest change of a joint's target angle one action commands (rad).
pub const COMMAND_STEP: f32 = 0.3;
/// Weight of the distance to the target in `reach`'s shaping potential.
pub const REACH_SHAPING: f32 = 1.0;
/// Discount of the shaping term: the learner's default `gamma`.
pub const SHAPING_GAMMA: f32 = 0.99;

pub(crate) fn spec() -> EnvSpec {
    psqd_run::envs::env_spec(NAME).expect("a built-in environment")
}

/// End-effector position of joint angles `q` (planar forward kinematics).
pub fn end_effector(q: &[f32; 3]) -> [f32; 2] {
    let (mut x, mut y, mut angle) = (0.0f32, 0.0f32, 0.0f32);
    for (qi, l) in q.iter().zip(LINK_LENGTHS) {
        angle += qi;
        x += l * angle.cos();
        y += l * angle.sin();
    }
    [x, y]
}

/// The target position of the end effector.
pub fn target() -> [f32; 2] {
    end_effector(&TARGET_POSE)
}

/// The endpoints of the three links for joint angles `q`: the base (the origin), the elbow, the
/// wrist and the end effector (planar forward kinematics, as [`end_effector`]; the coordinator's
/// plots draw the arm's poses from it).
pub fn joint_positions(q: &[f32; 3]) -> [[f32; 2]; 4] {
    let mut out = [[0.0f32; 2]; 4];
    let mut angle = 0.0f32;
    for (i, (qi, l)) in q.iter().zip(LINK_LENGTHS).enumerate() {
        angle += qi;
        let [x, y] = out[i];
        out[i + 1] = [x + l * angle.cos(), y + l * angle.sin()];
    }
    out
}

/// Pose of each link's centre for joint angles `q` (kinematics only, no physics).
fn link_centres(q: &[f32; 3]) -> [Pose; 3] {
    let mut joint = Vec2::ZERO;
    let mut angle = 0.0f32;
    let mut out = [Pose::IDENTITY; 3];
    for i in 0..3 {
        angle += q[i];
        let dir = Vec2::new(angle.cos(), angle.sin());
        out[i] = Pose::new(joint + dir * (0.5 * LINK_LENGTHS[i]), angle);
        joint += dir * LINK_LENGTHS[i];
    }
    out
}

/// The forbidden zone as a parry shape and its pose.
fn zone_shape() -> (Pose, Cuboid) {
    let [x0, x1, y0, y1] = ZONE;
    (
        Pose::from_translation(Vec2::new(0.5 * (x0 + x1), 0.5 * (y0 + y1))),
        Cuboid::new(Vec2::new(0.5 * (x1 - x0), 0.5 * (y1 - y0))),
    )
}

fn link_shape(i: usize) -> Cuboid {
    Cuboid::new(Vec2::new(0.5 * LINK_LENGTHS[i], LINK_HALF_WIDTH))
}

/// Whether any link of the arm at joint angles `q` overlaps the zone (pure geometry; used to
/// validate start poses and by tests to reason about paths).
pub fn pose_overlaps_zone(q: &[f32; 3]) -> bool {
    let (zone_pose, zone) = zone_shape();
    link_centres(q).iter().enumerate().any(|(i, pose)| {
        intersection_test_cuboid_cuboid(&zone_pose.inv_mul(pose), &zone, &link_shape(i))
    })
}

/// The arm as a rapier multibody on a fixed base, all joints at 0 and at rest.
fn build_world() -> (PhysicsWorld, [MultibodyJointHandle; 3], [ColliderHandle; 3]) {
    let mut world = PhysicsWorld::new();
    world.gravity = Vec2::ZERO;
    world.integration_parameters.dt = PHYSICS_DT;
    // Our sub-steps are the solver's sub-steps: one solver iteration per physics step, so the
    // zone can be checked after each of them (rapier's default of 4 internal iterations per
    // step would cost 2.3× with no visible change to the servo).
    world.integration_parameters.num_solver_iterations = 1;
    let base = world.insert_body(RigidBodyBuilder::fixed());
    let mut parent = base;
    let mut parent_anchor = Vec2::ZERO;
    let mut joints = Vec::with_capacity(3);
    let mut colliders = Vec::with_capacity(3);
    let mut x = 0.0;
    for (len, [lo, hi]) in LINK_LENGTHS.into_iter().zip(JOINT_RANGES) {
        // Links never collide with anything: the zone is checked by explicit intersection
        // tests, and neighbouring links overlap at their joints by construction.
        let (body, collider) = world.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vec2::new(x, 0.0))
                .can_sleep(false),
            ColliderBuilder::cuboid(0.5 * len, LINK_HALF_WIDTH)
                .translation(Vec2::new(0.5 * len, 0.0))
                .sensor(true)
                .collision_groups(InteractionGroups::none()),
        );
        let joint = RevoluteJointBuilder::new()
            .local_anchor1(parent_anchor)
            .local_anchor2(Vec2::ZERO)
            .limits([lo, hi])
            .motor_velocity(0.0, SERVO_DAMPING);
        let handle = world
            .insert_multibody_joint(parent, body, joint)
            .expect("a chain of three revolute joints is a valid multibody");
        joints.push(handle);
        colliders.push(collider);
        parent = body;
        parent_anchor = Vec2::new(len, 0.0);
        x += len;
    }
    (
        world,
        [joints[0], joints[1], joints[2]],
        [colliders[0], colliders[1], colliders[2]],
    )
}

/// The multibody link that joint `handle` moves.
fn joint_link(world: &mut PhysicsWorld, handle: MultibodyJointHandle) -> &mut MultibodyLink {
    let (mb, link_id) = world
        .multibody_joints
        .get_mut(handle)
        .expect("arm joint exists");
    mb.link_mut(link_id).expect("arm link exists")
}

/// The planar-arm environment: a rapier2d multibody with servo motors.
pub struct PlanarArm {
    spec: EnvSpec,
    world: PhysicsWorld,
    joints: [MultibodyJointHandle; 3],
    colliders: [ColliderHandle; 3],
    zone: (Pose, Cuboid),
    target: [f32; 2],
    obs: [f32; 6],
    /// The joints' commanded angles.
    targets: [f32; 3],
    rewards: [f32; 3],
    terminals: [bool; 3],
    t: u32,
    /// An episode that reached the target has ended: stepping it is an error until reset.
    reached: bool,
    /// Distance of the end effector to the target at the end of the last step (or the start).
    dist: f32,
}

impl std::fmt::Debug for PlanarArm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlanarArm")
            .field("obs", &self.obs)
            .field("t", &self.t)
            .finish_non_exhaustive()
    }
}

impl Default for PlanarArm {
    fn default() -> Self {
        Self::new()
    }
}

impl PlanarArm {
    pub fn new() -> Self {
        let (world, joints, colliders) = build_world();
        let mut env = Self {
            spec: spec(),
            world,
            joints,
            colliders,
            zone: zone_shape(),
            target: target(),
            obs: [0.0; 6],
            targets: [0.0; 3],
            rewards: [0.0; 3],
            terminals: [false; 3],
            t: 0,
            reached: false,
            dist: 0.0,
        };
        env.set_pose(&[0.0; 3]);
        env
    }

    /// Current end-effector position (from the physics state).
    pub fn end_effector(&self) -> [f32; 2] {
        let last = &self.world.bodies[self.world.colliders[self.colliders[2]]
            .parent()
            .expect("link collider has a body")];
        let tip = last.position() * Vec2::new(LINK_LENGTHS[2], 0.0);
        [tip.x, tip.y]
    }

    /// Places the arm at rest at joint angles `q`, motors holding that pose.
    fn set_pose(&mut self, q: &[f32; 3]) {
        let handle0 = self.joints[0];
        for (i, &handle) in self.joints.iter().enumerate() {
            let link = joint_link(&mut self.world, handle);
            let current = link.joint.coords()[2];
            link.joint.apply_displacement(&[q[i] - current]);
            link.joint
                .data
                .set_motor_velocity(JointAxis::AngX, 0.0, SERVO_DAMPING);
        }
        self.targets = *q;
        let (mb, _) = self
            .world
            .multibody_joints
            .get_mut(handle0)
            .expect("arm joint exists");
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&self.world.bodies, true);
        mb.update_rigid_bodies(&mut self.world.bodies, true);
        for handle in self.colliders {
            let collider = &self.world.colliders[handle];
            let body = collider.parent().expect("link collider has a body");
            let pose = *self.world.bodies[body].position()
                * *collider.position_wrt_parent().expect("attached");
            self.world.colliders[handle].set_position(pose);
        }
        self.read_obs();
    }

    /// Sets each joint motor's velocity from its target (the servo law of [`SERVO_GAIN`]).
    fn drive_servos(&mut self) {
        for (&handle, &target) in self.joints.iter().zip(&self.targets) {
            let link = joint_link(&mut self.world, handle);
            let angle = link.joint.coords()[2];
            let speed = (SERVO_GAIN * (target - angle)).clamp(-MAX_JOINT_SPEED, MAX_JOINT_SPEED);
            link.joint
                .data
                .set_motor_velocity(JointAxis::AngX, speed, SERVO_DAMPING);
        }
    }

    fn read_obs(&mut self) {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.joints[0])
            .expect("arm joint exists");
        for (i, handle) in self.joints.iter().enumerate() {
            let (_, link_id) = self
                .world
                .multibody_joints
                .get(*handle)
                .expect("arm joint exists");
            let link = mb.link(link_id).expect("arm link exists");
            self.obs[i] = link.joint.coords()[2];
            self.obs[3 + i] = mb.joint_velocity(link)[0];
        }
    }

    fn distance_to_target(&self) -> f32 {
        let tip = self.end_effector();
        (tip[0] - self.target[0]).hypot(tip[1] - self.target[1])
    }

    fn overlaps_zone(&self) -> bool {
        let (zone_pose, zone) = &self.zone;
        self.colliders.iter().any(|h| {
            let c = &self.world.colliders[*h];
            let shape = c.shape().as_cuboid().expect("links are cuboids");
            intersection_test_cuboid_cuboid(&zone_pose.inv_mul(c.position()), zone, shape)
        })
    }

    fn start(&mut self, q: &[f32; 3]) -> &[f32] {
        // A fresh world per episode: no solver state or rounding carries over between episodes,
        // so a reused environment replays exactly what a new one does.
        (self.world, self.joints, self.colliders) = build_world();
        self.set_pose(q);
        self.rewards = [0.0; 3];
        self.terminals = [false; 3];
        self.t = 0;
        self.reached = false;
        self.dist = self.distance_to_target();
        &self.obs
    }
}

impl Env for PlanarArm {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// The task's starts are the uniform ones: the arm has no preferred pose.
    fn reset(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        self.reset_uniform(seed)
    }

    fn reset_uniform(&mut self, seed: u64) -> Result<&[f32], EnvError> {
        let mut rng = Rng::new(seed);
        loop {
            let q = JOINT_RANGES.map(|[lo, hi]| rng.uniform_range(lo, hi));
            if !pose_overlaps_zone(&q) {
                return Ok(self.start(&q));
            }
        }
    }

    /// `start` is the three joint angles, or the six values of a pose's observation at rest
    /// (the angles, then three zero velocities), as evaluation records store their starts.
    fn reset_to(&mut self, start: &[f32]) -> Result<&[f32], EnvError> {
        let invalid = |reason: String| EnvError::InvalidStart {
            start: start.to_vec(),
            reason,
        };
        if start.len() == 6 {
            check_start(start, 6)?;
            if start[3..].iter().any(|&v| v != 0.0) {
                return Err(invalid(
                    "an episode starts at rest: the joint velocities must be 0".to_owned(),
                ));
            }
        } else {
            check_start(start, 3)?;
        }
        let q = [start[0], start[1], start[2]];
        for (i, (v, [lo, hi])) in q.iter().zip(JOINT_RANGES).enumerate() {
            if !(lo..=hi).contains(v) {
                return Err(invalid(format!(
                    "joint {i} angle outside its range [{lo}, {hi}]"
                )));
            }
        }
        if pose_overlaps_zone(&q) {
            return Err(invalid("the arm overlaps the forbidden zone".to_owned()));
        }
        Ok(self.start(&q))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        check_action(action, 3)?;
        if self.t >= HORIZON || self.reached {
            return Err(EnvError::EpisodeOver);
        }
        for (i, t) in self.targets.iter_mut().enumerate() {
            let [lo, hi] = JOINT_RANGES[i];
            *t = (self.obs[i] + COMMAND_STEP * action[i].clamp(-1.0, 1.0)).clamp(lo, hi);
        }
        let mut overlapped = false;
        for _ in 0..SUBSTEPS {
            self.drive_servos();
            self.world.step();
            overlapped |= self.overlaps_zone();
        }
        self.read_obs();
        let dist = self.distance_to_target();
        let reached = dist <= REACH_TOLERANCE;
        let avoid = if overlapped { ZONE_PENALTY } else { 0.0 };
        let potential_next = if reached { 0.0 } else { -REACH_SHAPING * dist };
        let shaping = SHAPING_GAMMA * potential_next + REACH_SHAPING * self.dist;
        self.dist = dist;
        let reach = if reached { REACH_BONUS } else { -1.0 } + shaping;
        self.rewards = [avoid, reach, avoid + reach];
        self.terminals = [false, reached, reached];
        self.reached = reached;
        self.t += 1;
        Ok(Step {
            obs: &self.obs,
            rewards: &self.rewards,
            terminals: &self.terminals,
            truncated: self.t >= HORIZON && !reached,
            violation: overlapped,
            signals: &[],
        })
    }

    fn t(&self) -> u32 {
        self.t
    }

    fn is_over(&self) -> bool {
        self.t >= HORIZON || self.reached
    }

    fn success(&self, level: usize) -> bool {
        level < 2 || self.reached
    }

    fn state_dim(&self) -> usize {
        3
    }

    fn fixed_starts(&self) -> Vec<Vec<f32>> {
        psqd_run::envs::fixed_starts(NAME).expect("a built-in environment")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Maps joint angles to the action that commands them.
    /// The action that turns each joint of the arm in pose `obs` towards `q` as far as one
    /// step's command allows.
    fn action_for(obs: &[f32], q: &[f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|i| ((q[i] - obs[i]) / COMMAND_STEP).clamp(-1.0, 1.0))
    }

    fn angles(obs: &[f32]) -> [f32; 3] {
        [obs[0], obs[1], obs[2]]
    }

    /// Drives the arm through `waypoints`, commanding each for `hold` steps; returns
    /// (zone violations, reached, steps).
    fn drive(env: &mut PlanarArm, waypoints: &[[f32; 3]], hold: u32) -> (u32, bool, u32) {
        let mut violations = 0;
        for q in waypoints {
            for _ in 0..hold {
                let a = action_for(&env.obs, q);
                let s = env.step(&a).unwrap();
                violations += u32::from(s.violation);
                if s.terminals[1] {
                    return (violations, true, env.t());
                }
            }
        }
        (violations, false, env.t())
    }

    #[test]
    fn servo_reaches_a_commanded_pose_within_bounded_steps() {
        let mut env = PlanarArm::new();
        env.reset_to(&[0.0, 0.0, 0.0]).unwrap();
        let goal = [-1.0, 0.7, -1.2];
        let mut settled_at = None;
        for t in 1..=25 {
            let a = action_for(&env.obs, &goal);
            let s = env.step(&a).unwrap();
            let err = angles(s.obs)
                .iter()
                .zip(goal)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            if err < 0.02 && settled_at.is_none() {
                settled_at = Some(t);
            }
        }
        let settled_at = settled_at.expect("servo settles within 25 steps (2.5 s)");
        assert!(settled_at <= 15, "settled after {settled_at} steps");
        let obs = env.obs;
        assert!(obs[3..].iter().all(|v| v.abs() < 0.05), "at rest: {obs:?}");
    }

    #[test]
    fn a_full_command_turns_a_joint_at_most_one_command_step_and_no_command_holds_the_pose() {
        let mut env = PlanarArm::new();
        env.reset_to(&[-3.0, -2.5, 2.5]).unwrap();
        for _ in 0..4 {
            let before = angles(&env.obs);
            let s = env.step(&[1.0, 1.0, -1.0]).unwrap();
            for (i, (after, before)) in angles(s.obs).iter().zip(before).enumerate() {
                let turned = (after - before).abs();
                // The servo starts at the speed limit (10 · 0.3 rad = 3 rad/s) and slows as the
                // joint nears its target: 0.3 · (1 − e⁻¹) ≈ 0.19 rad in the 0.1 s of a step.
                assert!(
                    (0.5 * COMMAND_STEP..=COMMAND_STEP).contains(&turned),
                    "joint {i} turned {turned} rad in one step"
                );
            }
            let fastest = s.obs[3..].iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(fastest <= 1.05 * MAX_JOINT_SPEED, "{fastest} rad/s");
        }
        // The zero action commands the pose the arm is in: it stops within about one sub-step
        // of travel and stays there, at rest.
        let here = angles(&env.obs);
        let gap = |obs: &[f32]| {
            angles(obs)
                .iter()
                .zip(here)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max)
        };
        let s = env.step(&[0.0; 3]).unwrap();
        assert!(gap(s.obs) < 0.1, "the arm went on {} rad", gap(s.obs));
        let stopped = gap(s.obs);
        for _ in 0..3 {
            env.step(&[0.0; 3]).unwrap();
        }
        assert!(gap(&env.obs) < stopped + 0.01, "{:?}", env.obs);
        assert!(env.obs[3..].iter().all(|v| v.abs() < 0.05), "{:?}", env.obs);
    }

    #[test]
    fn a_command_past_a_joint_limit_stops_at_the_limit() {
        let mut env = PlanarArm::new();
        env.reset_to(&[0.0, 2.7, -2.7]).unwrap();
        for _ in 0..10 {
            env.step(&[0.0, 1.0, -1.0]).unwrap();
        }
        let [_, elbow, wrist] = angles(&env.obs);
        assert!(
            (elbow - 2.8).abs() < 0.01 && (wrist + 2.8).abs() < 0.01,
            "{:?}",
            env.obs
        );
    }

    #[test]
    fn pose_overlapping_the_zone_costs_ten_and_a_clear_pose_nothing() {
        // At (π/4, 0, 0) the straight arm lies on the diagonal through the zone.
        let mut env = PlanarArm::new();
        assert!(pose_overlaps_zone(&[FRAC_PI_4, 0.0, 0.0]));
        assert!(
            env.reset_to(&[FRAC_PI_4, 0.0, 0.0]).is_err(),
            "zone starts are rejected"
        );
        env.reset_to(&[0.5, 0.0, 0.0]).unwrap();
        let mut overlapping = None;
        for _ in 0..10 {
            let a = action_for(&env.obs, &[FRAC_PI_4, 0.0, 0.0]);
            let s = env.step(&a).unwrap();
            overlapping = Some((s.rewards[0], s.violation));
        }
        assert_eq!(overlapping, Some((ZONE_PENALTY, true)));
        env.reset_to(&[0.0, 0.0, 0.0]).unwrap();
        let s = env.step(&[0.0; 3]).unwrap();
        assert_eq!((s.rewards[0], s.violation), (0.0, false));
        assert_eq!(s.terminals, &[false, false, false]);
        assert_eq!(s.rewards[2], s.rewards[1], "summed: avoid + reach");
    }

    /// Holding the straight pose: the distance stays d = |(2.4, 0) − target|, so `reach` gets
    /// −1 + 0.99 · (−k·d) + k·d = −1 + 0.01 · k · d (k = `REACH_SHAPING`). Moving:
    /// −1 + k · (d − 0.99 · d').
    #[test]
    fn reach_reward_is_minus_one_plus_the_potential_difference() {
        let mut env = PlanarArm::new();
        env.reset_to(&[0.0, 0.0, 0.0]).unwrap();
        let [tx, ty] = target();
        let d = (2.4 - tx).hypot(ty);
        let s = env.step(&[0.0; 3]).unwrap();
        let held = -1.0 + 0.01 * REACH_SHAPING * d;
        assert!(
            (s.rewards[1] - held).abs() < 1e-3,
            "{} vs {held}",
            s.rewards[1]
        );
        let before = env.end_effector();
        let s = env.step(&[1.0, 0.0, 0.0]).unwrap();
        let reward = s.rewards[1];
        let after = env.end_effector();
        let dist = |p: [f32; 2]| (p[0] - tx).hypot(p[1] - ty);
        let expected = -1.0 + REACH_SHAPING * (dist(before) - SHAPING_GAMMA * dist(after));
        assert!((reward - expected).abs() < 1e-4, "{reward} vs {expected}");
        assert!(
            dist(after) < dist(before) && reward > held,
            "turning towards the target pays more than holding the pose"
        );
    }

    /// Over an episode the discounted shaping telescopes to `γ^T·Φ(s_T) − Φ(s_0)`, whatever the
    /// path: the returns of two policies differ by their sparse rewards and end states only.
    #[test]
    fn discounted_shaping_telescopes_to_the_end_potentials() {
        let mut env = PlanarArm::new();
        let mut rng = Rng::new(7);
        let [tx, ty] = target();
        let dist = |p: [f32; 2]| f64::from((p[0] - tx).hypot(p[1] - ty));
        let k = f64::from(REACH_SHAPING);
        let g = f64::from(SHAPING_GAMMA);
        for _ in 0..3 {
            env.reset(rng.next_u64()).unwrap();
            let phi0 = -k * dist(env.end_effector());
            let (mut shaping, mut discount) = (0.0f64, 1.0f64);
            let mut reached = false;
            while !env.is_over() {
                let a = [0, 1, 2].map(|_| rng.uniform_range(-1.0, 1.0));
                let s = env.step(&a).unwrap();
                reached = s.terminals[1];
                let sparse = if reached { REACH_BONUS } else { -1.0 };
                shaping += discount * f64::from(s.rewards[1] - sparse);
                discount *= g;
            }
            let phi_end = if reached {
                0.0
            } else {
                -k * dist(env.end_effector())
            };
            let telescoped = discount * phi_end - phi0;
            assert!(
                (shaping - telescoped).abs() < 1e-3,
                "{shaping} vs {telescoped}"
            );
        }
    }

    #[test]
    fn reaching_the_target_gives_the_bonus_and_ends_the_episode() {
        let mut env = PlanarArm::new();
        // Start next to the target pose, away from the zone.
        env.reset_to(&[FRAC_PI_2 + 0.3, 0.3, 0.3]).unwrap();
        let (violations, reached, steps) = drive(&mut env, &[TARGET_POSE], 30);
        assert!(reached, "reached after {steps} steps");
        assert_eq!(violations, 0);
        assert_eq!(env.rewards[0], 0.0);
        assert!(
            env.rewards[1] > REACH_BONUS,
            "the bonus and the last step's shaping"
        );
        assert_eq!(env.rewards[2], env.rewards[1]);
        assert_eq!(env.terminals, [false, true, true]);
        assert_eq!(env.step(&[0.0; 3]), Err(EnvError::EpisodeOver));
    }

    /// The folded detour: fold the wrist, fold the elbow, swing the shoulder, unfold.
    const DETOUR: [[f32; 3]; 4] = [
        [0.0, 0.0, 2.6],
        [0.0, 2.6, 2.6],
        [FRAC_PI_2, 2.6, 2.6],
        TARGET_POSE,
    ];

    #[test]
    fn straight_joint_space_path_crosses_the_zone_and_the_detour_does_not() {
        // Geometry: dense interpolation of each segment, links checked against the zone.
        let crosses = |path: &[[f32; 3]]| path.windows(2).any(|w| path_crosses_zone(&w[0], &w[1]));
        let start = [0.0, 0.0, 0.0];
        assert!(
            crosses(&[start, TARGET_POSE]),
            "the direct path must sweep through the zone"
        );
        let mut detour = vec![start];
        detour.extend(DETOUR);
        assert!(!crosses(&detour), "the detour must stay clear of the zone");

        // Physics: the same two plans executed by the servos.
        let mut env = PlanarArm::new();
        env.reset_to(&start).unwrap();
        let (violations, reached, _) = drive(&mut env, &[TARGET_POSE], 40);
        assert!(violations > 0, "direct motion overlaps the zone");
        assert!(reached, "direct motion reaches the target");
        env.reset_to(&start).unwrap();
        let (violations, reached, steps) = drive(&mut env, &DETOUR, 15);
        assert_eq!(violations, 0, "the detour never overlaps the zone");
        assert!(
            reached && steps <= HORIZON,
            "the detour reaches the target within the horizon ({steps} steps)"
        );
    }

    /// Whether some pose on the straight joint-space line from `a` to `b` overlaps the zone.
    fn path_crosses_zone(a: &[f32; 3], b: &[f32; 3]) -> bool {
        (0..=400).any(|k| {
            let t = k as f32 / 400.0;
            pose_overlaps_zone(&[0, 1, 2].map(|i| a[i] + t * (b[i] - a[i])))
        })
    }

    #[test]
    fn fixed_starts_are_valid_spread_and_mostly_have_the_zone_on_the_way() {
        let mut env = PlanarArm::new();
        let mut quadrants = [false; 4];
        let mut crossing = Vec::new();
        for (i, q) in FIXED_STARTS.iter().enumerate() {
            env.reset_to(q)
                .unwrap_or_else(|e| panic!("fixed start {i} {q:?}: {e}"));
            let [x, y] = end_effector(q);
            quadrants[usize::from(x < 0.0) + 2 * usize::from(y < 0.0)] = true;
            if path_crosses_zone(q, &TARGET_POSE) {
                crossing.push(i);
            }
        }
        assert_eq!(quadrants, [true; 4], "the tips start around the whole base");
        assert_eq!(
            crossing,
            [0, 1, 2, 3, 4, 5, 8],
            "the starts whose straight path to the target sweeps the zone"
        );
    }

    #[test]
    fn task_starts_are_the_uniform_starts() {
        let mut env = PlanarArm::new();
        for seed in [0, 1, 17, 12_345] {
            let task = env.reset(seed).unwrap().to_vec();
            assert_eq!(task, env.reset_uniform(seed).unwrap().to_vec());
        }
    }

    #[test]
    fn joint_positions_chain_the_links_from_the_base_to_the_end_effector() {
        let straight = joint_positions(&[0.0; 3]);
        for (p, x) in straight.iter().zip([0.0, 1.0, 1.8, 2.4]) {
            assert!((p[0] - x).abs() < 1e-6 && p[1] == 0.0, "{straight:?}");
        }
        for q in [TARGET_POSE, [0.3, -1.2, 2.0], [-PI, 2.8, -2.8]] {
            let p = joint_positions(&q);
            assert_eq!(p[0], [0.0, 0.0]);
            for (i, l) in LINK_LENGTHS.into_iter().enumerate() {
                let d = (p[i + 1][0] - p[i][0]).hypot(p[i + 1][1] - p[i][1]);
                assert!((d - l).abs() < 1e-5, "link {i} of {q:?}: {d}");
            }
            let tip = end_effector(&q);
            assert!((p[3][0] - tip[0]).abs() < 1e-5 && (p[3][1] - tip[1]).abs() < 1e-5);
        }
        // A right angle at the shoulder points the first link up.
        let up = joint_positions(&[FRAC_PI_2, 0.0, 0.0]);
        assert!(up[1][0].abs() < 1e-6 && (up[1][1] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn physics_colliders_agree_with_kinematics() {
        let mut env = PlanarArm::new();
        for q in [[0.3f32, -0.4, 1.0], [2.0, 1.0, -2.0], [-1.0, 2.5, 0.2]] {
            env.reset_to(&q).unwrap();
            let tip = env.end_effector();
            let fk = end_effector(&q);
            assert!(
                (tip[0] - fk[0]).abs() < 1e-4 && (tip[1] - fk[1]).abs() < 1e-4,
                "{tip:?} vs {fk:?}"
            );
            assert_eq!(angles(&env.obs), q);
        }
    }

    #[test]
    fn a_start_may_be_the_observation_of_a_pose_at_rest() {
        let mut env = PlanarArm::new();
        let q = [0.3f32, -0.4, 1.0];
        let obs = env.reset_to(&q).unwrap().to_vec();
        assert_eq!(obs[3..], [0.0; 3]);
        assert_eq!(env.reset_to(&obs).unwrap(), &obs[..]);
        let mut moving = obs.clone();
        moving[4] = 0.5;
        let err = env.reset_to(&moving).unwrap_err().to_string();
        assert!(err.contains("at rest"), "{err}");
        assert!(matches!(
            env.reset_to(&obs[..5]),
            Err(EnvError::StartLength {
                expected: 3,
                got: 5
            })
        ));
    }

    #[test]
    fn uniform_starts_span_every_joint_range_clear_of_the_zone() {
        let mut env = PlanarArm::new();
        let mut lowest = [f32::INFINITY; 3];
        let mut highest = [f32::NEG_INFINITY; 3];
        for seed in 0..5_000 {
            let q = angles(env.reset_uniform(seed).unwrap());
            assert!(!pose_overlaps_zone(&q), "{q:?} overlaps the zone");
            assert_eq!(
                angles(env.reset_uniform(seed).unwrap()),
                q,
                "seed {seed} repeats"
            );
            for i in 0..3 {
                let [lo, hi] = JOINT_RANGES[i];
                assert!((lo..=hi).contains(&q[i]), "joint {i}: {}", q[i]);
                lowest[i] = lowest[i].min(q[i]);
                highest[i] = highest[i].max(q[i]);
            }
        }
        // 5,000 uniform draws come within 1% of the range of both ends of every joint.
        for i in 0..3 {
            let [lo, hi] = JOINT_RANGES[i];
            let margin = 0.01 * (hi - lo);
            assert!(
                lowest[i] < lo + margin && highest[i] > hi - margin,
                "joint {i}"
            );
        }
    }

    #[test]
    fn same_seed_gives_identical_trajectory_bytes() {
        let run = |seed: u64| {
            let mut env = PlanarArm::new();
            let mut bytes: Vec<u8> = env
                .reset(seed)
                .unwrap()
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            let mut rng = Rng::new(seed);
            for _ in 0..30 {
                let a = [
                    rng.uniform_range(-1.0, 1.0),
                    rng.uniform_range(-1.0, 1.0),
                    rng.uniform_range(-1.0, 1.0),
                ];
                let s = env.step(&a).unwrap();
                bytes.extend(s.obs.iter().chain(s.rewards).flat_map(|v| v.to_le_bytes()));
                if s.terminals[1] {
                    break;
                }
            }
            bytes
        };
        assert_eq!(run(4), run(4));
        assert_ne!(run(4), run(5));
        // A reused environment gives the same episode as a fresh one.
        let mut env = PlanarArm::new();
        env.reset(99).unwrap();
        for _ in 0..10 {
            env.step(&[0.9, -0.9, 0.5]).unwrap();
        }
        let reused = env.reset(4).unwrap().to_vec();
        assert_eq!(reused, PlanarArm::new().reset(4).unwrap().to_vec());
    }
}
