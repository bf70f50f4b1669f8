//! Every hyper-parameter of the learner in one documented struct, defaults written once
//! (point-nav's from the paper's archived runs). The coordinator embeds
//! [`LearnerConfig`] in its TOML config as a table; unknown keys are rejected.

use psqd_core::nn::Activation;
use psqd_core::policy::GridSpec;
use psqd_core::priority::adaptation_slack;
use serde::{Deserialize, Serialize};

/// How the soft value `V(s')` of the TD target is estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ValueEstimator {
    /// Quadrature: `logmeanexp` of the masked target Q over all proposal points (the jittered
    /// grid for IS, uniform draws in `[−1,1]^D` for ASVGD). One pass; the textbook soft value at
    /// temperature 1. The default. Its fixed point makes entering point-nav's obstacle
    /// ε-optimal from just inside the U (docs/algorithm.md, "The value estimator").
    Grid,
    /// The soft value of the continuous action box: `V(s') = ln ∫_{[−1,1]^D} exp Q_target(s', a)
    /// da`, the grid quadrature plus `D · ln 2` (the box's log volume), as in soft Q-learning
    /// with uniform proposals. Relative to `grid` it adds the same constant to every step that
    /// is not terminal, so it changes nothing but the trade against terminal steps: with it,
    /// living is worth up to `D · ln 2` per step more than ending the episode, where `grid`
    /// charges every living step the entropy it falls short of uniform. Values are larger by
    /// up to `D · ln 2 / (1 − γ)` (docs/algorithm.md, "The value estimator").
    Integral,
    /// The reference's estimator: proposals drawn from the (masked) Boltzmann policy of the
    /// online Q (IS) or from the sampler net (ASVGD), then `logmeanexp` of the masked target Q at
    /// them. Two passes for IS (the second over `value_particles` rows), noisy, biased upwards.
    Sampled,
    /// The sampled estimator's expectation, computed exactly over the proposal points:
    /// `V(s') = ln Σ_j π_j exp Q_target(s', a'_j)` with `π` the masked Boltzmann policy of the
    /// target Q over the same points, i.e. `ln Σ C e^{2Q} − ln Σ C e^{Q}`. The fixed point of
    /// `sampled` with many particles, without its noise and in one pass like `grid`. Its fixed
    /// point keeps every entering action out of the obstacle's indifference space, but adapted
    /// agents reach the goals less reliably within the horizon (docs/notes).
    Expected,
    /// The hard value: `V(s') = max_j [Q_target(s', a'_j) + ln C(s', a'_j)]` over the same
    /// proposal points, the zero-temperature limit of `grid`. For a constraint it is the return
    /// of the best continuation, so its indifference space keeps actions that give up at most
    /// `ε` of the *return*: no per-step entropy charge makes ending the episode look cheap, and
    /// the values stay on the reward's own scale. One pass, no `exp`. Meant for constraint
    /// subtasks; the policy that acts on a subtask stays the Boltzmann policy of its Q.
    Max,
}

impl ValueEstimator {
    /// What the estimator adds to the quadrature in every step: the log volume of the action
    /// box `[−1, 1]^D` (`D · ln 2`) for `integral`, nothing for the others.
    pub fn log_volume(self, action_dim: usize) -> f32 {
        if self == Self::Integral {
            action_dim as f32 * std::f32::consts::LN_2
        } else {
            0.0
        }
    }
}

/// Which proposal mechanism (`docs/algorithm.md`) a subtask uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SamplerKind {
    /// Importance sampling over the jittered grid: 1-D and 2-D actions (`side` and `side²`
    /// candidates per state), no more.
    Grid,
    /// Amortised SVGD sampler network: any action dimension.
    Asvgd,
}

/// The `[sampler]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplerConfig {
    pub kind: SamplerKind,
    /// The IS grid: points per side and jitter std (20 × 20 in 2-D, 20 in 1-D; N(0, 0.1²)).
    pub grid: GridSpec,
    /// Parity with the reference code: draw the sampled estimator's proposals from ONE
    /// categorical over the whole batch (mixing states) instead of one per state. Off by default;
    /// only meaningful with `value_estimator = "sampled"` and the grid sampler.
    pub batch_mixing: bool,
    /// Proposals per next state for the TD target when they are drawn (sampled estimator,
    /// ASVGD); the grid estimator with IS always uses every grid point.
    pub value_particles: usize,
    /// ASVGD: particles per state in the sampler update (`N` fixed and `N` updated).
    pub svgd_particles: usize,
    /// ASVGD sampler net hidden widths (input `[s ‖ ζ]`, output `action_dim`, `tanh` squash).
    pub hidden: Vec<usize>,
    /// ASVGD sampler learning rate.
    pub lr: f32,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            kind: SamplerKind::Grid,
            grid: GridSpec::default(),
            batch_mixing: false,
            value_particles: 400,
            svgd_particles: 32,
            hidden: vec![256, 256],
            lr: 1e-4,
        }
    }
}

/// With `refine_constraints`, the updates of the adapted level between two copies of the
/// refined constraint nets into its masks.
pub const REFINE_SYNC_UPDATES: u64 = 1_000;

/// Learner hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Q net hidden widths (input `[s ‖ a]`, output 1).
    pub hidden: Vec<usize>,
    /// Hidden activation of every net.
    pub activation: Activation,
    /// Adam learning rate of the Q nets.
    pub q_lr: f32,
    /// Discount γ.
    pub gamma: f32,
    /// Multiplies every reward in the TD target.
    pub reward_scale: f32,
    /// Caps each bootstrapped `V(s')` at the largest return the subtask's rewards allow,
    /// `(c·r_max + log volume)/(1 − γ)` with `r_max` the largest reward in the replay: a true
    /// value never exceeds it, and max-like estimators would otherwise drift above it.
    pub bound_values: bool,
    /// Reads each constraint's `Q(s, a)` as `min(Q, ceiling)` wherever it forms a mask (the
    /// arbiter that acts and evaluates, the masked backups, the sampler's Stein gradient and the
    /// data filter), with the same ceiling `(c·r_max + log volume)/(1 − γ)`. A net's estimate
    /// above it is error: uncapped, the mask prefers the actions with the larger error, and the
    /// subtasks below learn that false preference through their masked values. The learner
    /// stamps the ceilings into every weights snapshot, so every policy built from one caps
    /// alike.
    pub bound_masks: bool,
    pub batch_size: usize,
    /// Polyak rate τ of the target net after every step (0 disables).
    pub tau: f32,
    /// Hard target copy every this many steps (0 disables).
    pub hard_update_every: u64,
    pub replay_capacity: usize,
    /// Gradient steps per environment step per subtask.
    pub updates_per_env_step: u32,
    pub value_estimator: ValueEstimator,
    /// Per subtask in priority order, an estimator that replaces `value_estimator` for that
    /// subtask (`None`: the shared one). Empty means none is replaced. The coordinator fills it
    /// from `subtasks[].value_estimator`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub subtask_value_estimators: Vec<Option<ValueEstimator>>,
    /// Per subtask in priority order, a reward scale that replaces `reward_scale` for that
    /// subtask (`None`: the shared one). Empty means none is replaced. The coordinator fills it
    /// from `subtasks[].reward_scale`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub subtask_reward_scales: Vec<Option<f32>>,
    pub sampler: SamplerConfig,
    /// Slack ε_i of each constraint level in priority order (`n − 1` values for `n` subtasks).
    pub eps: Vec<f32>,
    /// Sampled actions per state for the data filter (offline adaptation, and online with
    /// `filter_online`).
    pub filter_particles: usize,
    /// Online adaptation of level `k` also starts by dropping the retained transitions whose
    /// action lies outside the indifference spaces of levels `1..k−1`, as offline adaptation
    /// always does. Pre-training's explorers act unconstrained (`top_reach`'s walk straight
    /// through the obstacle), and those transitions would keep teaching the adapted `Q_k` the
    /// way its own arbiter can never take.
    pub filter_online: bool,
    /// Online adaptation of level `k` keeps training the nets of levels `1..k−1` on the
    /// growing replay, each with the backup it was trained with, and the adapted level's
    /// masks follow them (a fresh copy every [`REFINE_SYNC_UPDATES`] updates). Their fixed
    /// points are unchanged; their estimates improve where the arbiter now goes, states that
    /// pre-training's explorers seldom visited. They read the replay as it was before
    /// `filter_online` dropped what lies outside their own indifference spaces, which holds
    /// nearly every transition into what they guard; level `k` reads the filtered one.
    /// Offline adaptation keeps them frozen (no new data to refine them on).
    pub refine_constraints: bool,
    /// Threads inside one update (the subtasks already run on a thread each); 0: the CPUs this
    /// process may use, shared among the subtasks that train (see [`LearnerConfig::update_threads`]).
    pub threads_per_update: usize,
    /// Seed of every net initialisation and of all sampling.
    pub seed: u64,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            hidden: vec![32, 32, 32],
            activation: Activation::Tanh,
            q_lr: 1e-3,
            gamma: 0.99,
            reward_scale: 1.0,
            bound_values: true,
            bound_masks: true,
            batch_size: 64,
            tau: 0.0,
            hard_update_every: 100,
            replay_capacity: 1_000_000,
            updates_per_env_step: 1,
            value_estimator: ValueEstimator::Grid,
            subtask_value_estimators: Vec::new(),
            subtask_reward_scales: Vec::new(),
            sampler: SamplerConfig::default(),
            eps: vec![1.0, 1.0],
            filter_particles: 32,
            filter_online: true,
            refine_constraints: false,
            threads_per_update: 0,
            seed: 0,
        }
    }
}

/// What one subtask of the run's `[[subtasks]]` sets for itself, besides its name.
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize)]
pub struct SubtaskSettings {
    /// Its slack ε as a constraint (`None` for the last subtask).
    #[serde(default)]
    pub epsilon: Option<f32>,
    /// Its slack while the levels below it adapt (`None`: `epsilon`). The learner filters and
    /// backs up under this one; the run's evaluations and exported policies use `epsilon`.
    #[serde(default)]
    pub adapt_epsilon: Option<f32>,
    /// Its own value estimator (`None`: `learner.value_estimator`).
    #[serde(default)]
    pub value_estimator: Option<ValueEstimator>,
    /// Its own reward scale, the inverse of its temperature (`None`: `learner.reward_scale`).
    #[serde(default)]
    pub reward_scale: Option<f32>,
}

/// A configuration value that cannot be used, with the key and the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{key} = {value} is out of range ({expected})")]
    OutOfRange {
        key: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error(
        "sampler.batch_mixing = true needs value_estimator = \"sampled\" and sampler.kind = \"grid\""
    )]
    BatchMixing,
    #[error("eps has {got} values but the task has {subtasks} subtasks (need {})", subtasks.saturating_sub(1))]
    EpsCount { subtasks: usize, got: usize },
    #[error("subtask_value_estimators has {got} entries but the task has {subtasks} subtasks")]
    EstimatorCount { subtasks: usize, got: usize },
    #[error("subtask_reward_scales has {got} entries but the task has {subtasks} subtasks")]
    ScaleCount { subtasks: usize, got: usize },
    /// The grid sampler with actions it does not run in (more than
    /// [`GRID_MAX_DIM`](psqd_core::policy::GRID_MAX_DIM) dimensions, or none); `candidates` is what it would need per state, `side^action_dim`.
    #[error(
        "\"grid\" with {action_dim}-d actions: the grid runs with 1-d and 2-d actions only \
         (side or side × side candidates per state; side^{action_dim} = {candidates} here); use \
         \"asvgd\", which runs in any action dimension"
    )]
    GridDims { action_dim: usize, candidates: u64 },
    #[error("bad learner config: {0}")]
    Parse(String),
}

fn check(
    ok: bool,
    key: &'static str,
    value: impl std::fmt::Display,
    expected: &'static str,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            key,
            value: value.to_string(),
            expected,
        })
    }
}

impl LearnerConfig {
    /// Threads for one update when `training` subtasks train side by side: the configured
    /// number, or for 0 the `cpus` this process may use split evenly among them (at least 1).
    /// With the grid family of estimators (`grid`, `integral`, `expected`, `max`) an update's
    /// result does not depend on its thread count; the `sampled` estimator and ASVGD give each
    /// thread's share of the batch its own random stream.
    pub fn update_threads(&self, training: usize, cpus: usize) -> usize {
        match self.threads_per_update {
            0 => (cpus / training.max(1)).max(1),
            n => n,
        }
    }

    /// The learner's seed for a run with seed `run_seed`: `learner.seed` mixed with the run's, so
    /// runs that differ only in `seed` differ in their nets, minibatches and jitter too, not only
    /// in their actors' data. Run seed 0 leaves `learner.seed` as it is.
    pub fn seeded_by_run(mut self, run_seed: u64) -> Self {
        self.seed ^= run_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        self
    }

    /// Takes the per-subtask settings of the run, in priority order: `eps` from the constraints'
    /// adaptation slack (their `adapt_epsilon`, else their ε), `subtask_value_estimators` when any subtask names its own estimator, and
    /// `subtask_reward_scales` when any subtask names its own reward scale. The one place
    /// where the run's subtask list becomes learner settings, for the coordinator's checks and
    /// the learner alike.
    pub fn set_subtasks(&mut self, subtasks: &[SubtaskSettings]) {
        self.eps = subtasks
            .iter()
            .filter_map(|s| adaptation_slack(s.epsilon, s.adapt_epsilon))
            .collect();
        self.subtask_value_estimators = if subtasks.iter().any(|s| s.value_estimator.is_some()) {
            subtasks.iter().map(|s| s.value_estimator).collect()
        } else {
            Vec::new()
        };
        self.subtask_reward_scales = if subtasks.iter().any(|s| s.reward_scale.is_some()) {
            subtasks.iter().map(|s| s.reward_scale).collect()
        } else {
            Vec::new()
        };
    }

    /// The reward scale of subtask `index` (priority order).
    pub fn reward_scale_of(&self, index: usize) -> f32 {
        self.subtask_reward_scales
            .get(index)
            .copied()
            .flatten()
            .unwrap_or(self.reward_scale)
    }

    /// The value estimator of subtask `index` (priority order).
    pub fn value_estimator_of(&self, index: usize) -> ValueEstimator {
        self.subtask_value_estimators
            .get(index)
            .copied()
            .flatten()
            .unwrap_or(self.value_estimator)
    }

    /// This configuration as subtask `index` trains with it: its own value estimator and reward
    /// scale.
    pub fn for_subtask(&self, index: usize) -> Self {
        Self {
            value_estimator: self.value_estimator_of(index),
            reward_scale: self.reward_scale_of(index),
            ..self.clone()
        }
    }

    /// The planar-arm preset: 256×256 tanh nets, ASVGD, τ 0.005, hard copy every
    /// 10,000 steps.
    pub fn planar_arm() -> Self {
        Self {
            hidden: vec![256, 256],
            tau: 0.005,
            hard_update_every: 10_000,
            batch_size: 128,
            eps: vec![1.0],
            sampler: SamplerConfig {
                kind: SamplerKind::Asvgd,
                value_particles: 64,
                svgd_particles: 32,
                ..SamplerConfig::default()
            },
            value_estimator: ValueEstimator::Sampled,
            ..Self::default()
        }
    }

    /// Parses a TOML table (unknown keys rejected) and validates it.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every value on its own (see [`validate_for`](Self::validate_for) for the checks
    /// against an environment).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let finite_pos = |x: f32| x.is_finite() && x > 0.0;
        check(
            !self.hidden.is_empty() && !self.hidden.contains(&0),
            "hidden",
            format!("{:?}", self.hidden),
            "non-empty, positive widths",
        )?;
        check(finite_pos(self.q_lr), "q_lr", self.q_lr, "> 0")?;
        check(
            self.gamma.is_finite() && (0.0..1.0).contains(&self.gamma),
            "gamma",
            self.gamma,
            "0 ≤ γ < 1",
        )?;
        check(
            self.reward_scale.is_finite(),
            "reward_scale",
            self.reward_scale,
            "finite",
        )?;
        if let Some(bad) = self
            .subtask_reward_scales
            .iter()
            .flatten()
            .find(|c| !finite_pos(**c))
        {
            return Err(ConfigError::OutOfRange {
                key: "subtask_reward_scales",
                value: bad.to_string(),
                expected: "> 0",
            });
        }
        check(self.batch_size >= 1, "batch_size", self.batch_size, "≥ 1")?;
        check(
            self.tau.is_finite() && (0.0..=1.0).contains(&self.tau),
            "tau",
            self.tau,
            "0 ≤ τ ≤ 1",
        )?;
        check(
            self.replay_capacity >= self.batch_size,
            "replay_capacity",
            self.replay_capacity,
            "≥ batch_size",
        )?;
        check(
            self.updates_per_env_step >= 1,
            "updates_per_env_step",
            self.updates_per_env_step,
            "≥ 1",
        )?;
        check(
            self.filter_particles >= 1,
            "filter_particles",
            self.filter_particles,
            "≥ 1",
        )?;
        check(
            self.threads_per_update <= 64,
            "threads_per_update",
            self.threads_per_update,
            "0 (auto) ..= 64",
        )?;
        for &e in &self.eps {
            check(e.is_finite() && e >= 0.0, "eps", e, "finite, ≥ 0")?;
        }
        let s = &self.sampler;
        check(
            s.grid.side >= 2 && s.grid.side <= 1000,
            "sampler.grid.side",
            s.grid.side,
            "2..=1000",
        )?;
        check(
            s.grid.jitter_std.is_finite() && s.grid.jitter_std >= 0.0,
            "sampler.grid.jitter_std",
            s.grid.jitter_std,
            "finite, ≥ 0",
        )?;
        check(
            s.value_particles >= 1,
            "sampler.value_particles",
            s.value_particles,
            "≥ 1",
        )?;
        check(
            s.svgd_particles >= 2,
            "sampler.svgd_particles",
            s.svgd_particles,
            "≥ 2 (the median heuristic divides by ln N)",
        )?;
        check(
            !s.hidden.is_empty() && !s.hidden.contains(&0),
            "sampler.hidden",
            format!("{:?}", s.hidden),
            "non-empty, positive widths",
        )?;
        check(finite_pos(s.lr), "sampler.lr", s.lr, "> 0")?;
        if s.batch_mixing
            && (self.value_estimator != ValueEstimator::Sampled || s.kind != SamplerKind::Grid)
        {
            return Err(ConfigError::BatchMixing);
        }
        Ok(())
    }

    /// [`validate`](Self::validate) plus the checks against the environment's shape.
    pub fn validate_for(&self, spec: &psqd_core::EnvSpec) -> Result<(), ConfigError> {
        self.validate()?;
        if self.eps.len() + 1 != spec.n_subtasks() {
            return Err(ConfigError::EpsCount {
                subtasks: spec.n_subtasks(),
                got: self.eps.len(),
            });
        }
        if !self.subtask_value_estimators.is_empty()
            && self.subtask_value_estimators.len() != spec.n_subtasks()
        {
            return Err(ConfigError::EstimatorCount {
                subtasks: spec.n_subtasks(),
                got: self.subtask_value_estimators.len(),
            });
        }
        if !self.subtask_reward_scales.is_empty()
            && self.subtask_reward_scales.len() != spec.n_subtasks()
        {
            return Err(ConfigError::ScaleCount {
                subtasks: spec.n_subtasks(),
                got: self.subtask_reward_scales.len(),
            });
        }
        if self.sampler.kind == SamplerKind::Grid && !GridSpec::runs_in(spec.action_dim) {
            return Err(ConfigError::GridDims {
                action_dim: spec.action_dim,
                candidates: (self.sampler.grid.side as u64)
                    .saturating_pow(u32::try_from(spec.action_dim).unwrap_or(u32::MAX)),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn auto_threads_share_the_cpus_among_the_training_subtasks() {
        let auto = LearnerConfig::default();
        assert_eq!(auto.threads_per_update, 0);
        assert_eq!(auto.update_threads(1, 2), 2);
        assert_eq!(auto.update_threads(3, 2), 1);
        assert_eq!(auto.update_threads(2, 8), 4);
        assert_eq!(auto.update_threads(0, 1), 1);
        let fixed = LearnerConfig {
            threads_per_update: 3,
            ..LearnerConfig::default()
        };
        assert_eq!(fixed.update_threads(1, 2), 3);
        assert!(
            LearnerConfig {
                threads_per_update: 65,
                ..LearnerConfig::default()
            }
            .validate()
            .is_err()
        );
    }

    #[test]
    fn the_run_seed_reaches_the_learner_seed() {
        let base = super::LearnerConfig::default();
        assert_eq!(base.clone().seeded_by_run(0).seed, base.seed);
        let seeds: std::collections::BTreeSet<u64> =
            (0..5).map(|s| base.clone().seeded_by_run(s).seed).collect();
        assert_eq!(seeds.len(), 5, "run seeds 0..5 give five learner seeds");
        let other = super::LearnerConfig {
            seed: 7,
            ..base.clone()
        };
        assert_ne!(other.seeded_by_run(1).seed, base.seeded_by_run(1).seed);
    }

    use super::*;

    #[test]
    fn defaults_are_the_design_values_and_valid() {
        let c = LearnerConfig::default();
        assert_eq!(c.hidden, vec![32, 32, 32]);
        assert_eq!(
            (c.q_lr, c.gamma, c.batch_size, c.tau, c.hard_update_every),
            (1e-3, 0.99, 64, 0.0, 100)
        );
        assert_eq!(
            (
                c.sampler.grid.side,
                c.sampler.grid.jitter_std,
                c.sampler.batch_mixing
            ),
            (20, 0.1, false)
        );
        c.validate().unwrap();
        LearnerConfig::planar_arm().validate().unwrap();
    }

    #[test]
    fn environment_checks_name_the_mismatch() {
        let spec = |action_dim, n: usize| psqd_core::EnvSpec {
            name: "x".into(),
            obs_dim: 2,
            action_dim,
            subtasks: (0..n).map(|i| i.to_string()).collect(),
            horizon: 10,
        };
        let c = LearnerConfig::default();
        c.validate_for(&spec(2, 3)).unwrap();
        assert_eq!(
            c.validate_for(&spec(2, 2)).unwrap_err(),
            ConfigError::EpsCount {
                subtasks: 2,
                got: 2
            }
        );
        LearnerConfig::planar_arm()
            .validate_for(&spec(3, 2))
            .unwrap();
        let partial = LearnerConfig::from_toml("[sampler.grid]\nside = 10\n").unwrap();
        assert_eq!(
            (partial.sampler.grid.side, partial.sampler.grid.jitter_std),
            (10, 0.1)
        );
    }

    /// The grid runs with 1-d and 2-d actions; from 3-d on it is refused with what it would
    /// cost (`side^d` candidates per state: 20³ = 8,000 for the default side) and what to use
    /// instead, while ASVGD takes every dimension.
    #[test]
    fn the_grid_runs_in_one_and_two_dimensions_and_asvgd_in_any() {
        let spec = |action_dim| psqd_core::EnvSpec {
            name: "x".into(),
            obs_dim: 3,
            action_dim,
            subtasks: vec!["a".into(), "b".into()],
            horizon: 10,
        };
        let grid = LearnerConfig {
            eps: vec![1.0],
            ..LearnerConfig::default()
        };
        let asvgd = LearnerConfig {
            sampler: SamplerConfig {
                kind: SamplerKind::Asvgd,
                ..SamplerConfig::default()
            },
            ..grid.clone()
        };
        for d in [1, 2] {
            grid.validate_for(&spec(d)).unwrap();
        }
        for (d, candidates) in [(3, 8_000), (4, 160_000), (5, 3_200_000)] {
            let err = grid.validate_for(&spec(d)).unwrap_err();
            assert_eq!(
                err,
                ConfigError::GridDims {
                    action_dim: d,
                    candidates
                }
            );
        }
        assert_eq!(
            grid.validate_for(&spec(3)).unwrap_err().to_string(),
            "\"grid\" with 3-d actions: the grid runs with 1-d and 2-d actions only (side or \
             side × side candidates per state; side^3 = 8000 here); use \"asvgd\", which runs \
             in any action dimension"
        );
        for d in [1, 2, 3, 5, 40] {
            asvgd.validate_for(&spec(d)).unwrap();
        }
        // A side no u64 holds the power of is reported saturated, not wrapped.
        let mut wide = grid.clone();
        wide.sampler.grid.side = 1000;
        assert!(matches!(
            wide.validate_for(&spec(9)).unwrap_err(),
            ConfigError::GridDims {
                candidates: u64::MAX,
                ..
            }
        ));
    }

    #[test]
    fn toml_roundtrip_and_unknown_keys() {
        let c = LearnerConfig::from_toml(
            "gamma = 0.9\nvalue_estimator = \"sampled\"\n[sampler]\nbatch_mixing = true\n",
        )
        .unwrap();
        assert_eq!(c.gamma, 0.9);
        assert!(c.sampler.batch_mixing);
        let text = toml::to_string(&LearnerConfig::default()).unwrap();
        assert_eq!(
            LearnerConfig::from_toml(&text).unwrap(),
            LearnerConfig::default()
        );
        let err = LearnerConfig::from_toml("gamam = 0.9").unwrap_err();
        assert!(err.to_string().contains("gamam"), "{err}");
        let err = LearnerConfig::from_toml("[sampler]\nbatch_mixing = true").unwrap_err();
        assert_eq!(err, ConfigError::BatchMixing);
        let err = LearnerConfig::from_toml("gamma = 1.5").unwrap_err();
        assert!(err.to_string().contains("gamma = 1.5"), "{err}");
        let err = LearnerConfig::from_toml("value_estimator = \"exact\"").unwrap_err();
        assert!(err.to_string().contains("exact"), "{err}");
    }
}
