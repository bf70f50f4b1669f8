//! Soft Q-learning with importance sampling over the jittered grid (`docs/algorithm.md`), written out
//! step by step; constrained by higher-priority nets when adapting (PSQD).
//!
//! One update, for a batch `(s, a, r, s', done)`:
//! 1. fresh jittered grid `a'_1..a'_K` (shared by the whole batch): `side` points for 1-D
//!    actions, `side²` for 2-D ones (the grid runs in no more,
//!    [`GRID_MAX_DIM`](psqd_core::policy::GRID_MAX_DIM));
//! 2. for every next state: `Q_target(s', a'_j)` and each constraint's `Q_i(s', a'_j)` through the
//!    split first layer; the state's priority mask `C(s', ·)` at its level;
//! 3. `V(s')` by the configured estimator (quadrature over the grid, or the reference's samples
//!    from the masked Boltzmann policy of the online Q);
//! 4. `y = reward_scale·r_k + γ(1 − done_k)V(s')` — truncation is not a terminal, and `done_k` is
//!    this subtask's own flag;
//! 5. MSE on the online `Q(s, a)`, Adam on `Q_k` only;
//! 6. target update: polyak after every step, hard copy every `hard_update_every` steps.

use crate::replay::Batch;
use crate::split::StateSplit;
use psqd_core::Rng;
use psqd_core::nn::{Adam, AdamConfig, Mlp, MlpCache, MlpError, MlpSpec};
use psqd_core::policy::GridSpec;
use psqd_core::priority::{
    LN_ZERO, cap_at, logmeanexp, logsumexp, masked_log_weights, priority_mask,
    sample_log_categorical_n,
};
use psqd_run::config::learner::{LearnerConfig, ValueEstimator};
use std::sync::Arc;

/// A frozen higher-priority soft Q-net and its slack ε (its own target: it no longer changes).
#[derive(Debug, Clone)]
pub struct Constraint {
    pub q: Arc<Mlp>,
    pub eps: f32,
    /// The largest value the constraint's true Q can take ([`value_ceiling`]); its Q is read
    /// as `min(Q, ceiling)` wherever it forms a mask. `f32::INFINITY`: not capped.
    pub ceiling: f32,
}

impl Constraint {
    /// A constraint whose Q is not capped.
    pub fn uncapped(q: Arc<Mlp>, eps: f32) -> Self {
        Self {
            q,
            eps,
            ceiling: f32::INFINITY,
        }
    }
}

/// The largest return a subtask's rewards allow, `(c·r_max + log_volume) / (1 − γ)`: an upper
/// bound of its true soft (or hard) value and Q. `None` when it is not known (no reward seen
/// yet, or `γ ≥ 1`).
pub fn value_ceiling(r_max: f32, reward_scale: f32, gamma: f32, log_volume: f32) -> Option<f32> {
    if !r_max.is_finite() || gamma.is_nan() || gamma >= 1.0 {
        return None;
    }
    Some((reward_scale * r_max + log_volume) / (1.0 - gamma)).filter(|c| c.is_finite())
}

/// An update that must not be applied, with what was not finite.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UpdateError {
    #[error("non-finite {what} ({value}) at step {step}")]
    NonFinite {
        what: &'static str,
        value: f32,
        step: u64,
    },
}

/// A trained soft Q-function: online net, target net, optimiser state.
#[derive(Debug, Clone)]
pub struct QNets {
    pub q: Mlp,
    pub target: Mlp,
    pub adam: Adam,
    pub grads: Vec<f32>,
    /// Gradient steps applied so far.
    pub steps: u64,
}

impl QNets {
    /// A fresh Q net `[s ‖ a] → hidden → 1` and its target copy.
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        cfg: &LearnerConfig,
        rng: &mut Rng,
    ) -> Result<Self, MlpError> {
        let spec = MlpSpec {
            input_dim: obs_dim + action_dim,
            hidden: cfg.hidden.clone(),
            output_dim: 1,
            activation: cfg.activation,
        };
        let q = Mlp::new(spec, rng)?;
        let n = q.params().len();
        Ok(Self {
            target: q.clone(),
            q,
            adam: Adam::new(AdamConfig::with_lr(cfg.q_lr), n),
            grads: vec![0.0; n],
            steps: 0,
        })
    }

    /// Online regression step on `x = [s ‖ a]` rows towards `y`: returns the MSE before the step.
    /// Nothing is applied if the loss or any gradient is not finite.
    pub fn regress(
        &mut self,
        x: &[f32],
        y: &[f32],
        cache: &mut MlpCache,
        d_out: &mut Vec<f32>,
    ) -> Result<f32, UpdateError> {
        let b = y.len();
        let q = self.q.forward(x, b, cache);
        d_out.clear();
        let mut loss = 0.0f64;
        for (&qi, &yi) in q.iter().zip(y) {
            let e = qi - yi;
            loss += (e as f64) * (e as f64);
            // ∂/∂q of (1/B)Σ(q − y)².
            d_out.push(2.0 * e / b as f32);
        }
        let loss = (loss / b as f64) as f32;
        let step = self.steps + 1;
        if !loss.is_finite() {
            return Err(UpdateError::NonFinite {
                what: "q loss",
                value: loss,
                step,
            });
        }
        self.q
            .backward(x, b, cache, d_out, Some(&mut self.grads), None);
        if let Some(&g) = self.grads.iter().find(|g| !g.is_finite()) {
            return Err(UpdateError::NonFinite {
                what: "q gradient",
                value: g,
                step,
            });
        }
        self.adam.step(self.q.params_mut(), &self.grads);
        self.steps = step;
        Ok(loss)
    }

    /// Target update after a step: polyak with `tau` (if > 0), hard copy every `hard_every`.
    pub fn update_target(&mut self, tau: f32, hard_every: u64) {
        if tau > 0.0 {
            self.target.polyak_from(&self.q, tau);
        }
        if hard_every > 0 && self.steps.is_multiple_of(hard_every) {
            self.target.copy_from(&self.q);
        }
    }
}

/// What one update measured.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UpdateStats {
    /// MSE of the online Q against the TD target, before the step.
    pub q_loss: f32,
    /// Mean soft value `V(s')` over the batch.
    pub mean_value: f32,
    /// Mean priority level of the next states (1-based; 1 when unconstrained).
    pub mean_level: f32,
    /// Sampler surrogate (ASVGD only): mean `‖φ‖²` per particle.
    pub sampler_loss: f32,
}

/// Per-thread scratch for the per-state part of the update.
#[derive(Debug, Clone, Default)]
struct StateScratch {
    state_part: Vec<f32>,
    q_target: Vec<f32>,
    q_cons: Vec<Vec<f32>>,
    q_policy: Vec<f32>,
    allowed: Vec<bool>,
    logw: Vec<f32>,
    idx: Vec<usize>,
    cdf: Vec<f64>,
    vals: Vec<f32>,
    cache: MlpCache,
}

/// Preallocated workspace of the IS update (one per trained subtask).
#[derive(Debug, Clone)]
pub struct GridUpdater {
    obs_dim: usize,
    action_dim: usize,
    grid: GridSpec,
    estimator: ValueEstimator,
    batch_mixing: bool,
    value_particles: usize,
    gamma: f32,
    reward_scale: f32,
    bound_values: bool,
    tau: f32,
    hard_every: u64,
    split: StateSplit,
    candidates: Vec<f32>,
    /// Per-action first-layer parts: `[target, online, constraint…]`, each `K × width`.
    parts: Vec<Vec<f32>>,
    values: Vec<f32>,
    levels: Vec<u32>,
    eps: Vec<f32>,
    seeds: Vec<u64>,
    scratch: Vec<StateScratch>,
    x: Vec<f32>,
    y: Vec<f32>,
    d_out: Vec<f32>,
    cache: MlpCache,
    mix_logw: Vec<f32>,
    mix_allowed: Vec<bool>,
}

/// Caps every bootstrapped value at the largest return subtask `k`'s rewards allow:
/// `(c·r_max + log_volume) / (1 − γ)`, with `r_max` the largest reward of the subtask in the
/// buffer the batch came from and `log_volume` what the estimator adds per step (the log volume
/// of the action box for `integral`, else 0). A true soft or hard value never exceeds it, so the
/// cap only removes the upward drift that max-like estimators (`max`, `expected`, `sampled`)
/// build up by bootstrapping their own positive errors. Nothing happens when the batch does not
/// know its rewards' maximum.
pub(crate) fn cap_values(
    values: &mut [f32],
    batch: &Batch,
    k: usize,
    reward_scale: f32,
    gamma: f32,
    log_volume: f32,
) {
    let Some(&r_max) = batch.max_rewards.get(k) else {
        return;
    };
    if let Some(ceiling) = value_ceiling(r_max, reward_scale, gamma, log_volume) {
        cap_at(values, ceiling);
    }
}

/// The columns of a batch the update reads for subtask `k`.
fn td_target(
    cfg_scale: f32,
    gamma: f32,
    batch: &Batch,
    k: usize,
    n_sub: usize,
    values: &[f32],
    y: &mut Vec<f32>,
) {
    y.clear();
    for (b, &v) in values.iter().enumerate().take(batch.size) {
        let r = batch.rewards[b * n_sub + k];
        let done = batch.terminals[b * n_sub + k];
        y.push(cfg_scale * r + gamma * (1.0 - done) * v);
    }
}

impl GridUpdater {
    /// The workspace for `action_dim`-dimensional actions, which the grid must run in
    /// ([`GridSpec::runs_in`]; `LearnerConfig::validate_for` refuses any other).
    pub fn new(obs_dim: usize, action_dim: usize, cfg: &LearnerConfig) -> Self {
        let s = &cfg.sampler;
        Self {
            obs_dim,
            action_dim,
            grid: s.grid,
            estimator: cfg.value_estimator,
            batch_mixing: s.batch_mixing,
            value_particles: s.value_particles,
            gamma: cfg.gamma,
            reward_scale: cfg.reward_scale,
            bound_values: cfg.bound_values,
            tau: cfg.tau,
            hard_every: cfg.hard_update_every,
            split: StateSplit::new(cfg.threads_per_update),
            candidates: vec![0.0; action_dim * s.grid.points(action_dim)],
            parts: Vec::new(),
            values: Vec::new(),
            levels: Vec::new(),
            eps: Vec::new(),
            seeds: Vec::new(),
            scratch: vec![StateScratch::default(); cfg.threads_per_update.max(1)],
            x: Vec::new(),
            y: Vec::new(),
            d_out: Vec::new(),
            cache: MlpCache::default(),
            mix_logw: Vec::new(),
            mix_allowed: Vec::new(),
        }
    }

    /// Sets the number of threads used inside one update.
    pub fn set_threads(&mut self, threads: usize) {
        self.split.set_threads(threads);
        self.scratch
            .resize(self.split.threads(), StateScratch::default());
    }

    /// One SQL/PSQD gradient step of `nets` (subtask column `k` of an `n_sub`-subtask batch).
    pub fn update(
        &mut self,
        nets: &mut QNets,
        cons: &[Constraint],
        batch: &Batch,
        k: usize,
        n_sub: usize,
        rng: &mut Rng,
    ) -> Result<UpdateStats, UpdateError> {
        let (ds, bsz) = (self.obs_dim, batch.size);
        let kk = self.grid.points(self.action_dim);
        // 1. One jittered grid for the whole batch.
        self.grid.fill(self.action_dim, rng, &mut self.candidates);
        // 2. Per-action parts of the first layer, once per update: [target, online, constraints…].
        let sampled = self.estimator == ValueEstimator::Sampled;
        let needs_policy = sampled;
        self.parts.resize(2 + cons.len(), Vec::new());
        for (i, part) in self.parts.iter_mut().enumerate() {
            let net: &Mlp = match i {
                0 => &nets.target,
                1 if !needs_policy => continue,
                1 => &nets.q,
                _ => &cons[i - 2].q,
            };
            part.resize(kk * net.first_width(), 0.0);
            net.action_part(&self.candidates, kk, part);
        }
        self.values.resize(bsz, 0.0);
        self.levels.resize(bsz, 1);
        self.eps.clear();
        self.eps.extend(cons.iter().map(|c| c.eps));
        let job = StateJob {
            ds,
            kk,
            da: self.action_dim,
            target: &nets.target,
            online: &nets.q,
            cons,
            eps: &self.eps,
            parts: &self.parts,
            next_obs: &batch.next_obs,
            estimator: self.estimator,
            value_particles: self.value_particles,
        };
        if self.batch_mixing && sampled {
            batch_mixed_values(
                &job,
                &mut self.scratch[0],
                &mut self.mix_logw,
                &mut self.mix_allowed,
                &mut self.values,
                &mut self.levels,
                rng,
            );
        } else {
            // 3. Soft values, states split over threads. Only the sampled estimator draws: each
            //    chunk has its own derived RNG, so its result depends on the seed and the thread
            //    count; every other estimator's result is the same for any thread count.
            let (threads, chunk) = self.split.chunks(bsz);
            self.seeds.clear();
            if sampled {
                self.seeds.extend((0..threads).map(|_| rng.next_u64()));
            } else {
                self.seeds.resize(threads, 0);
            }
            self.split.run(
                &mut self.values,
                &mut self.levels,
                &mut self.scratch,
                &self.seeds,
                |t, vals, lv, scr, seed| job.run(t * chunk, vals, lv, scr, &mut Rng::new(seed)),
            );
        }
        if let Some(&v) = self
            .values
            .iter()
            .find(|v| !v.is_finite() || **v <= LN_ZERO)
        {
            return Err(UpdateError::NonFinite {
                what: "soft value",
                value: v,
                step: nets.steps + 1,
            });
        }
        if self.bound_values {
            cap_values(
                &mut self.values,
                batch,
                k,
                self.reward_scale,
                self.gamma,
                self.estimator.log_volume(self.action_dim),
            );
        }
        // 4. TD target.
        td_target(
            self.reward_scale,
            self.gamma,
            batch,
            k,
            n_sub,
            &self.values,
            &mut self.y,
        );
        // 5. Regression of the online Q at (s, a).
        self.x.clear();
        let da = batch.actions.len() / bsz.max(1);
        for b in 0..bsz {
            self.x.extend_from_slice(&batch.obs[b * ds..(b + 1) * ds]);
            self.x
                .extend_from_slice(&batch.actions[b * da..(b + 1) * da]);
        }
        let q_loss = nets.regress(&self.x, &self.y, &mut self.cache, &mut self.d_out)?;
        // 6. Target network.
        nets.update_target(self.tau, self.hard_every);
        let mean_value = (self.values.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64) as f32;
        let mean_level = (self.levels.iter().map(|&l| l as f64).sum::<f64>() / bsz as f64) as f32;
        Ok(UpdateStats {
            q_loss,
            mean_value,
            mean_level,
            sampler_loss: 0.0,
        })
    }
}

/// Read-only inputs of the per-state soft-value computation.
struct StateJob<'a> {
    ds: usize,
    kk: usize,
    /// The action dimension (the grid's).
    da: usize,
    target: &'a Mlp,
    online: &'a Mlp,
    cons: &'a [Constraint],
    eps: &'a [f32],
    parts: &'a [Vec<f32>],
    next_obs: &'a [f32],
    estimator: ValueEstimator,
    value_particles: usize,
}

impl StateJob<'_> {
    /// Evaluates Q at every grid point for next state `b` into `scr` and returns its priority
    /// level (1-based); leaves the mask in `scr.allowed`.
    fn grid_q(
        &self,
        b: usize,
        scr: &mut StateScratch,
        need_target: bool,
        need_policy: bool,
    ) -> u32 {
        let s = &self.next_obs[b * self.ds..(b + 1) * self.ds];
        let kk = self.kk;
        scr.q_cons.resize(self.cons.len(), Vec::new());
        scr.allowed.resize(kk, true);
        let eval = |net: &Mlp,
                    part: &[f32],
                    out: &mut Vec<f32>,
                    scr_sp: &mut Vec<f32>,
                    cache: &mut MlpCache| {
            scr_sp.resize(net.first_width(), 0.0);
            net.state_part(s, scr_sp);
            out.clear();
            out.extend_from_slice(net.forward_split(scr_sp, part, None, cache));
        };
        if need_target {
            eval(
                self.target,
                &self.parts[0],
                &mut scr.q_target,
                &mut scr.state_part,
                &mut scr.cache,
            );
        }
        if need_policy {
            eval(
                self.online,
                &self.parts[1],
                &mut scr.q_policy,
                &mut scr.state_part,
                &mut scr.cache,
            );
        }
        for (i, c) in self.cons.iter().enumerate() {
            eval(
                &c.q,
                &self.parts[2 + i],
                &mut scr.q_cons[i],
                &mut scr.state_part,
                &mut scr.cache,
            );
            cap_at(&mut scr.q_cons[i], c.ceiling);
        }
        priority_mask(&scr.q_cons, self.eps, &mut scr.allowed) as u32 + 1
    }

    /// Target Q of next state `b` at the grid rows `scr.idx`, plus `ln C`, into `scr.vals`.
    fn sampled_target(&self, b: usize, scr: &mut StateScratch) {
        let s = &self.next_obs[b * self.ds..(b + 1) * self.ds];
        scr.state_part.resize(self.target.first_width(), 0.0);
        self.target.state_part(s, &mut scr.state_part);
        let q = self.target.forward_split(
            &scr.state_part,
            &self.parts[0],
            Some(&scr.idx),
            &mut scr.cache,
        );
        scr.vals.clear();
        scr.vals.extend(
            q.iter()
                .zip(&scr.idx)
                .map(|(&q, &j)| if scr.allowed[j] { q } else { LN_ZERO }),
        );
    }

    fn run(
        &self,
        first: usize,
        values: &mut [f32],
        levels: &mut [u32],
        scr: &mut StateScratch,
        rng: &mut Rng,
    ) {
        for (i, (v, lv)) in values.iter_mut().zip(levels.iter_mut()).enumerate() {
            let b = first + i;
            match self.estimator {
                ValueEstimator::Grid | ValueEstimator::Integral | ValueEstimator::Max => {
                    *lv = self.grid_q(b, scr, true, false);
                    // Over w_j = Q_target(s', a'_j) + ln C(s', a'_j) at all K points:
                    // V(s') = max_j w_j for `max`, else logmeanexp_j w_j, plus the log volume
                    // of the action box [−1, 1]^d for `integral` (d ln 2).
                    scr.logw.resize(self.kk, 0.0);
                    masked_log_weights(&scr.q_target, &scr.allowed, &mut scr.logw);
                    *v = if self.estimator == ValueEstimator::Max {
                        max_of(&scr.logw)
                    } else {
                        logmeanexp(&scr.logw) + self.estimator.log_volume(self.da)
                    };
                }
                ValueEstimator::Sampled => {
                    *lv = self.grid_q(b, scr, false, true);
                    // Proposals from this state's masked Boltzmann policy of the online Q …
                    scr.logw.resize(self.kk, 0.0);
                    masked_log_weights(&scr.q_policy, &scr.allowed, &mut scr.logw);
                    sample_log_categorical_n(
                        &scr.logw,
                        self.value_particles,
                        rng,
                        &mut scr.cdf,
                        &mut scr.idx,
                    );
                    // … then the masked target Q at them (second pass), V = logmeanexp.
                    self.sampled_target(b, scr);
                    *v = logmeanexp(&scr.vals);
                }
                ValueEstimator::Expected => {
                    *lv = self.grid_q(b, scr, true, false);
                    // π_j ∝ C(s', a'_j)·exp Q_target(s', a'_j), then
                    // V(s') = ln Σ_j π_j exp(Q_target(s', a'_j) + ln C(s', a'_j)): one pass.
                    scr.logw.resize(self.kk, 0.0);
                    masked_log_weights(&scr.q_target, &scr.allowed, &mut scr.logw);
                    *v = policy_weighted_value(
                        &scr.logw,
                        &scr.q_target,
                        &scr.allowed,
                        &mut scr.vals,
                    );
                }
            }
        }
    }
}

/// The largest of `xs` (masked points sit at [`LN_ZERO`], so the best allowed one wins).
pub(crate) fn max_of(xs: &[f32]) -> f32 {
    xs.iter().copied().fold(LN_ZERO, f32::max)
}

/// `ln Σ_j π_j exp q_j` over the allowed points, with `π = softmax(logw)` (`logw` at
/// [`LN_ZERO`] for masked points): the expectation of the sampled estimator under its policy.
pub(crate) fn policy_weighted_value(
    logw: &[f32],
    q_target: &[f32],
    allowed: &[bool],
    terms: &mut Vec<f32>,
) -> f32 {
    let z = logsumexp(logw);
    terms.clear();
    terms.extend(
        logw.iter()
            .zip(q_target)
            .zip(allowed)
            .map(|((&lw, &q), &ok)| if ok { (lw - z) + q } else { LN_ZERO }),
    );
    logsumexp(terms)
}

/// The reference's sampled estimator: ONE categorical over all `B × K` (state, grid point)
/// pairs, so a state's proposals come from other states' policies. Parity experiments only.
fn batch_mixed_values(
    job: &StateJob<'_>,
    scr: &mut StateScratch,
    logw: &mut Vec<f32>,
    allowed: &mut Vec<bool>,
    values: &mut [f32],
    levels: &mut [u32],
    rng: &mut Rng,
) {
    let (kk, bsz) = (job.kk, values.len());
    logw.resize(bsz * kk, 0.0);
    allowed.resize(bsz * kk, false);
    for b in 0..bsz {
        levels[b] = job.grid_q(b, scr, false, true);
        masked_log_weights(&scr.q_policy, &scr.allowed, &mut logw[b * kk..(b + 1) * kk]);
        allowed[b * kk..(b + 1) * kk].copy_from_slice(&scr.allowed);
    }
    let n = job.value_particles;
    let mut all = Vec::new();
    sample_log_categorical_n(logw, bsz * n, rng, &mut scr.cdf, &mut all);
    for b in 0..bsz {
        // Draw g of the flat categorical goes to state b = g / N; only its grid point is kept.
        scr.idx.clear();
        scr.idx
            .extend(all[b * n..(b + 1) * n].iter().map(|&flat| flat % kk));
        scr.allowed.clear();
        scr.allowed
            .extend_from_slice(&allowed[b * kk..(b + 1) * kk]);
        job.sampled_target(b, scr);
        values[b] = logmeanexp(&scr.vals);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::ReplayBuffer;
    use psqd_core::nn::{Activation, MlpSpec};

    /// Q(s, a) = c·a as a net with no hidden layer.
    fn linear_q(c: [f32; 2]) -> Mlp {
        let spec = MlpSpec {
            input_dim: 4,
            hidden: vec![],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        Mlp::from_params(spec, vec![0.0, 0.0, c[0], c[1], 0.0]).unwrap()
    }

    fn qnets(q: Mlp) -> QNets {
        let n = q.params().len();
        QNets {
            target: q.clone(),
            q,
            adam: Adam::new(AdamConfig::with_lr(1e-3), n),
            grads: vec![0.0; n],
            steps: 0,
        }
    }

    fn batch_at(next: [f32; 2], size: usize) -> Batch {
        Batch {
            size,
            obs: next.repeat(size),
            actions: vec![0.0; 2 * size],
            rewards: vec![0.0; size],
            next_obs: next.repeat(size),
            terminals: vec![0.0; size],
            max_rewards: Vec::new(),
        }
    }

    /// The cap by hand: r_max = −0.5, c = 2, γ = 0.9 give (2·(−0.5))/(1 − 0.9) = −10; with the
    /// log volume 0.2 it is (−1 + 0.2)/0.1 = −8. Values below stay as they are; without a known
    /// maximum nothing changes.
    #[test]
    fn values_are_capped_at_the_largest_return_the_rewards_allow() {
        let batch = Batch {
            max_rewards: vec![3.0, -0.5],
            ..Batch::default()
        };
        let mut v = [-20.0f32, 5.0, -10.0, -9.0];
        cap_values(&mut v, &batch, 1, 2.0, 0.9, 0.0);
        let want = [-20.0f32, -10.0, -10.0, -10.0];
        assert!(
            v.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-4),
            "{v:?}"
        );
        let mut v = [-20.0f32, 5.0];
        cap_values(&mut v, &batch, 1, 2.0, 0.9, 0.2);
        assert!((v[1] + 8.0).abs() < 1e-4 && v[0] == -20.0, "{v:?}");
        let mut v = [5.0f32];
        cap_values(&mut v, &Batch::default(), 1, 2.0, 0.9, 0.0);
        assert_eq!(v, [5.0]);
    }

    /// In an update: Q(s,a) = a₀ + a₁ has the hard value 2 at the grid's corner, but with every
    /// reward of the replay at most −0.05 and γ = 0.99 no return exceeds −5, so the `max`
    /// estimator's value is −5 with `bound_values` and 2 without.
    #[test]
    fn the_update_uses_the_capped_value() {
        for (bound, expected) in [(true, -5.0f32), (false, 2.0)] {
            let mut c = cfg(0.0);
            c.value_estimator = ValueEstimator::Max;
            c.bound_values = bound;
            let mut u = GridUpdater::new(2, 2, &c);
            let mut batch = batch_at([0.0, 0.0], 2);
            batch.max_rewards = vec![-0.05];
            let stats = u
                .update(
                    &mut qnets(linear_q([1.0, 1.0])),
                    &[],
                    &batch,
                    0,
                    1,
                    &mut Rng::new(1),
                )
                .unwrap();
            assert!(
                (stats.mean_value - expected).abs() < 1e-4,
                "bound {bound}: {} vs {expected}",
                stats.mean_value
            );
        }
    }

    /// With the grid family of estimators the next states' values need no random numbers, so
    /// splitting the batch over 1, 2 or 3 threads gives the same nets to the bit, through
    /// updates with a constraint (the frozen net masks), jitter and a target copy; `sampled`
    /// still runs on every thread count.
    #[test]
    fn the_grid_family_update_does_not_depend_on_the_thread_count() {
        let spec = MlpSpec {
            input_dim: 4,
            hidden: vec![32, 32],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        let mut init = Rng::new(7);
        let q0 = Mlp::new(spec.clone(), &mut init).unwrap();
        let cons = [Constraint::uncapped(
            Arc::new(Mlp::new(spec, &mut init).unwrap()),
            0.5,
        )];
        let size = 13;
        let mut batch = batch_at([0.0, 0.0], size);
        init.fill_normal(&mut batch.obs);
        init.fill_normal(&mut batch.next_obs);
        batch
            .actions
            .iter_mut()
            .for_each(|a| *a = init.uniform_range(-1.0, 1.0));
        batch
            .rewards
            .iter_mut()
            .for_each(|r| *r = -init.uniform_f32());
        for estimator in [
            ValueEstimator::Grid,
            ValueEstimator::Integral,
            ValueEstimator::Expected,
            ValueEstimator::Max,
            ValueEstimator::Sampled,
        ] {
            let run = |threads: usize| {
                let mut c = cfg(0.1);
                c.value_estimator = estimator;
                c.hard_update_every = 2;
                let mut u = GridUpdater::new(2, 2, &c);
                u.set_threads(threads);
                let mut nets = qnets(q0.clone());
                let mut rng = Rng::new(3);
                for _ in 0..5 {
                    u.update(&mut nets, &cons, &batch, 0, 1, &mut rng).unwrap();
                }
                (nets.q.params().to_vec(), rng.next_u64())
            };
            let one = run(1);
            for threads in [2, 3] {
                let other = run(threads);
                if estimator == ValueEstimator::Sampled {
                    assert!(other.0.iter().all(|p| p.is_finite()));
                } else {
                    assert_eq!(one, other, "{estimator:?} with {threads} threads");
                }
            }
        }
    }

    /// (1/n) Σ_i exp(c·g_i) over g_i = −1 + 2i/(n−1): a geometric series.
    fn grid_mean_exp(c: f64, n: usize) -> f64 {
        let r = (2.0 * c / (n - 1) as f64).exp();
        (-c).exp() * (1.0 - r.powi(n as i32)) / (n as f64 * (1.0 - r))
    }

    fn cfg(jitter: f32) -> LearnerConfig {
        let mut cfg = LearnerConfig {
            hard_update_every: 0,
            value_estimator: ValueEstimator::Grid,
            ..LearnerConfig::default()
        };
        cfg.sampler.grid.jitter_std = jitter;
        cfg
    }

    /// For Q(s,a) = c·a the grid soft value factorises: V = Σ_d ln[(1/n) Σ_i exp(c_d g_i)], and
    /// tends to the continuous ln Π_d sinh(c_d)/c_d. With N(0, σ²) jitter each point's
    /// `exp` gains the factor exp(c_d² σ²/2) in expectation.
    #[test]
    fn grid_soft_value_matches_the_closed_form() {
        let c = [1.5f32, -0.7];
        let exact: f64 = c.iter().map(|&cd| grid_mean_exp(cd as f64, 20).ln()).sum();
        let continuous: f64 = c
            .iter()
            .map(|&cd| ((cd as f64).sinh() / cd as f64).ln())
            .sum();
        // The grid includes both ends of each side (weight 1/n instead of 1/(2(n−1))), an O(1/n)
        // quadrature error: about 0.04 here.
        assert!(
            (exact - continuous).abs() < 0.05,
            "grid {exact} vs integral {continuous}"
        );
        let mut rng = Rng::new(0);
        let mut u = GridUpdater::new(2, 2, &cfg(0.0));
        let stats = u
            .update(
                &mut qnets(linear_q(c)),
                &[],
                &batch_at([0.3, 0.1], 4),
                0,
                1,
                &mut rng,
            )
            .unwrap();
        assert!(
            (stats.mean_value as f64 - exact).abs() < 1e-5,
            "{} vs {exact}",
            stats.mean_value
        );
        assert_eq!(stats.mean_level, 1.0);

        // With jitter, an interior point's `exp` gains exp(c_d² σ²/2) in expectation. A point
        // near an edge is reflected back into the box when its jitter passes the edge, so its
        // expectation is E_z exp(c_d · r(g_i + σz)) with r(v) = 2 − v past 1 and −2 − v past −1,
        // integrated here by the midpoint rule over z ∈ [−8, 8].
        let sigma = 0.1f64;
        let expected_exp = |cd: f64, g: f64| -> f64 {
            let (m, lo, hi) = (16_000, -8.0f64, 8.0f64);
            let dz = (hi - lo) / m as f64;
            (0..m)
                .map(|k| {
                    let z = lo + (k as f64 + 0.5) * dz;
                    let v = g + sigma * z;
                    let r = if v > 1.0 {
                        2.0 - v
                    } else if v < -1.0 {
                        -2.0 - v
                    } else {
                        v
                    };
                    (cd * r).exp() * (-0.5 * z * z).exp() * dz
                })
                .sum::<f64>()
                / (2.0 * std::f64::consts::PI).sqrt()
        };
        let jittered: f64 = c
            .iter()
            .map(|&cd| {
                let n = 20;
                let mean = (0..n)
                    .map(|i| expected_exp(cd as f64, -1.0 + 2.0 * i as f64 / (n - 1) as f64))
                    .sum::<f64>()
                    / n as f64;
                mean.ln()
            })
            .sum();
        // The reflection matters: without it the expectation would be this much higher.
        let unreflected = exact
            + c.iter()
                .map(|&cd| (cd as f64).powi(2) * sigma * sigma / 2.0)
                .sum::<f64>();
        assert!(unreflected - jittered > 5e-3, "{unreflected} vs {jittered}");
        let mut u = GridUpdater::new(2, 2, &cfg(sigma as f32));
        let mut sum = 0.0;
        for _ in 0..200 {
            sum += u
                .update(
                    &mut qnets(linear_q(c)),
                    &[],
                    &batch_at([0.3, 0.1], 4),
                    0,
                    1,
                    &mut rng,
                )
                .unwrap()
                .mean_value as f64;
        }
        assert!(
            (sum / 200.0 - jittered).abs() < 5e-3,
            "{} vs {jittered}",
            sum / 200.0
        );
    }

    /// Q(s, a) = c·a for 1-d actions (two state inputs, as `linear_q`).
    fn linear_q_1d(c: f32) -> Mlp {
        let spec = MlpSpec {
            input_dim: 3,
            hidden: vec![],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        Mlp::from_params(spec, vec![0.0, 0.0, c, 0.0]).unwrap()
    }

    /// The 1-d grid of side 5 without jitter is `g = (−1, −½, 0, ½, 1)`, so for Q = 2a:
    /// `grid` is ln[(e⁻² + e⁻¹ + 1 + e + e²)/5] ≈ 0.8425, `integral` that plus ln 2 (the
    /// interval's length, not the square's area), `max` Q(1) = 2, `expected`
    /// ln[Σ e^{2q}/Σ e^{q}]; under the constraint Q₁ = 4a with ε = 1 only a = 1 is allowed
    /// (4g ≥ 3) and Q = −a gives ln(e⁻¹/5) = −1 − ln 5, the masked points counted in K.
    #[test]
    fn the_1d_grid_values_by_hand() {
        let e = |x: f64| x.exp();
        let sum_q = e(-2.0) + e(-1.0) + 1.0 + e(1.0) + e(2.0);
        let sum_2q = e(-4.0) + e(-2.0) + 1.0 + e(2.0) + e(4.0);
        let grid = (sum_q / 5.0).ln();
        assert!((grid - 0.8425).abs() < 1e-4, "{grid}");
        for (estimator, expected) in [
            (ValueEstimator::Grid, grid),
            (ValueEstimator::Integral, grid + std::f64::consts::LN_2),
            (ValueEstimator::Max, 2.0),
            (ValueEstimator::Expected, (sum_2q / sum_q).ln()),
        ] {
            let mut c = cfg(0.0);
            c.sampler.grid.side = 5;
            c.value_estimator = estimator;
            let mut u = GridUpdater::new(2, 1, &c);
            let mut batch = batch_at([0.3, -0.2], 3);
            batch.actions = vec![0.5; 3];
            let stats = u
                .update(
                    &mut qnets(linear_q_1d(2.0)),
                    &[],
                    &batch,
                    0,
                    1,
                    &mut Rng::new(1),
                )
                .unwrap();
            assert!(
                (stats.mean_value as f64 - expected).abs() < 1e-5,
                "{estimator:?}: {} vs {expected}",
                stats.mean_value
            );
        }
        let mut c = cfg(0.0);
        c.sampler.grid.side = 5;
        let cons = [Constraint::uncapped(Arc::new(linear_q_1d(4.0)), 1.0)];
        let mut u = GridUpdater::new(2, 1, &c);
        let mut batch = batch_at([0.0, 0.0], 2);
        batch.actions = vec![0.0; 2];
        let stats = u
            .update(
                &mut qnets(linear_q_1d(-1.0)),
                &cons,
                &batch,
                0,
                1,
                &mut Rng::new(1),
            )
            .unwrap();
        let expected = -1.0 - 5f64.ln();
        assert_eq!(stats.mean_level, 2.0);
        assert!(
            (stats.mean_value as f64 - expected).abs() < 1e-5,
            "{} vs {expected}",
            stats.mean_value
        );
    }

    /// Constrained target: with Q₁(s,a) = 4a₀ and ε = 1, the mask keeps grid points with
    /// 4a₀ ≥ 4 − 1, i.e. a₀ ≥ 0.75 (the last 3 of 20 columns); V = ln[(1/K) Σ_allowed exp Q₂].
    #[test]
    fn constrained_soft_value_masks_and_counts_every_particle() {
        let q2 = [0.5f32, 1.0];
        let cons = [Constraint::uncapped(Arc::new(linear_q([4.0, 0.0])), 1.0)];
        for estimator in [
            ValueEstimator::Grid,
            ValueEstimator::Integral,
            ValueEstimator::Sampled,
            ValueEstimator::Expected,
            ValueEstimator::Max,
        ] {
            let mut c = cfg(0.0);
            c.value_estimator = estimator;
            let mut u = GridUpdater::new(2, 2, &c);
            let mut rng = Rng::new(1);
            let stats = u
                .update(
                    &mut qnets(linear_q(q2)),
                    &cons,
                    &batch_at([0.0, 0.0], 2),
                    0,
                    1,
                    &mut rng,
                )
                .unwrap();
            assert_eq!(stats.mean_level, 2.0);
            let g = |i: usize| -1.0 + 2.0 * i as f64 / 19.0;
            let (mut sum, mut sum2, mut best) = (0.0, 0.0, f64::NEG_INFINITY);
            for i in 0..20 {
                for j in 0..20 {
                    if 4.0 * g(i) >= 4.0 * g(19) - 1.0 {
                        let q = q2[0] as f64 * g(i) + q2[1] as f64 * g(j);
                        sum += q.exp();
                        sum2 += (2.0 * q).exp();
                        best = best.max(q);
                    }
                }
            }
            match estimator {
                ValueEstimator::Grid => {
                    let expected = (sum / 400.0).ln();
                    assert!(
                        (stats.mean_value as f64 - expected).abs() < 1e-5,
                        "{} vs {expected}",
                        stats.mean_value
                    );
                }
                ValueEstimator::Integral => {
                    // ∫ over the square of area 4, by the same 400-point quadrature.
                    let expected = (4.0 * sum / 400.0).ln();
                    assert!(
                        (stats.mean_value as f64 - expected).abs() < 1e-5,
                        "{} vs {expected}",
                        stats.mean_value
                    );
                }
                ValueEstimator::Expected => {
                    // V = ln Σ_allowed (e^Q / Σ_allowed e^Q)·e^Q with the target Q.
                    let expected = (sum2 / sum).ln();
                    assert!(
                        (stats.mean_value as f64 - expected).abs() < 1e-5,
                        "{} vs {expected}",
                        stats.mean_value
                    );
                }
                ValueEstimator::Max => {
                    // The best allowed grid point: the corner (1, 1), Q = 0.5 + 1.0.
                    assert!((best - 1.5).abs() < 1e-9);
                    assert!(
                        (stats.mean_value as f64 - best).abs() < 1e-5,
                        "{} vs {best}",
                        stats.mean_value
                    );
                }
                ValueEstimator::Sampled => {
                    // Samples come from the masked policy, so every one is allowed and the
                    // estimate lies between the masked quadrature and the allowed maximum.
                    let max = q2[0] as f64 + q2[1] as f64;
                    assert!(
                        stats.mean_value as f64 > (sum / 400.0).ln()
                            && (stats.mean_value as f64) <= max + 1e-5
                    );
                }
            }
        }
    }

    /// A constraint capped at its ceiling: Q₁(s,a) = 4a₀ read as min(4a₀, 2) has its best at 2,
    /// so ε = 1 keeps 4a₀ ≥ 1, a₀ ≥ 0.25: 8 of the 20 columns (i ≥ 12) instead of the 3 that
    /// the uncapped net's best of 4 leaves. The values above 2 were the net's error, and the
    /// mask no longer prefers among them.
    #[test]
    fn a_capped_constraint_masks_by_its_ceiling_not_by_its_error() {
        let q2 = [0.5f32, 1.0];
        let g = |i: usize| -1.0 + 2.0 * i as f64 / 19.0;
        for (ceiling, first_column) in [(2.0f32, 12usize), (f32::INFINITY, 17), (40.0, 17)] {
            let cons = [Constraint {
                q: Arc::new(linear_q([4.0, 0.0])),
                eps: 1.0,
                ceiling,
            }];
            let mut u = GridUpdater::new(2, 2, &cfg(0.0));
            let stats = u
                .update(
                    &mut qnets(linear_q(q2)),
                    &cons,
                    &batch_at([0.0, 0.0], 2),
                    0,
                    1,
                    &mut Rng::new(1),
                )
                .unwrap();
            let sum: f64 = (first_column..20)
                .flat_map(|i| (0..20).map(move |j| (i, j)))
                .map(|(i, j)| (q2[0] as f64 * g(i) + q2[1] as f64 * g(j)).exp())
                .sum();
            let expected = (sum / 400.0).ln();
            assert!(
                (stats.mean_value as f64 - expected).abs() < 1e-5,
                "ceiling {ceiling}: {} vs {expected}",
                stats.mean_value
            );
        }
        assert!((value_ceiling(-0.5, 2.0, 0.9, 0.0).unwrap() + 10.0).abs() < 1e-5);
        assert_eq!(value_ceiling(f32::NEG_INFINITY, 1.0, 0.9, 0.0), None);
        assert_eq!(value_ceiling(0.0, 1.0, 1.0, 0.0), None);
    }

    /// `sampler.batch_mixing` draws the sampled estimator's proposals from one categorical over
    /// all (state, grid point) pairs. With Q(s,a) = 4·s₀·a₀ the policies of the next states
    /// s₀ = +1 and s₀ = −1 favour opposite edges, so per-state sampling finds each state's
    /// high-Q edge (V near the max) while mixing hands each state about half of the other
    /// state's proposals (V clearly lower); both are deterministic for a seed.
    #[test]
    fn batch_mixing_mixes_proposals_across_states() {
        // Four relu units: Q = relu(4s₀+4a₀−4) + relu(−4s₀−4a₀−4) − relu(4s₀−4a₀−4)
        // − relu(−4s₀+4a₀−4), which is 4a₀ at s₀ = 1 and −4a₀ at s₀ = −1 for |a₀| < 2.
        let spec = MlpSpec {
            input_dim: 4,
            hidden: vec![4],
            output_dim: 1,
            activation: Activation::Relu,
        };
        #[rustfmt::skip]
        let w0 = [
            4.0, -4.0, 4.0, -4.0,   // s0
            0.0, 0.0, 0.0, 0.0,     // s1
            4.0, -4.0, -4.0, 4.0,   // a0
            0.0, 0.0, 0.0, 0.0,     // a1
        ];
        let mut params = w0.to_vec();
        params.extend([-4.0, -4.0, -4.0, -4.0]);
        params.extend([1.0, 1.0, -1.0, -1.0, 0.0]);
        let q = Mlp::from_params(spec, params).unwrap();
        let mut batch = batch_at([1.0, 0.0], 2);
        batch.next_obs = vec![1.0, 0.0, -1.0, 0.0];
        let run = |mixing: bool, seed: u64| {
            let mut c = cfg(0.1);
            c.value_estimator = ValueEstimator::Sampled;
            c.sampler.batch_mixing = mixing;
            let mut u = GridUpdater::new(2, 2, &c);
            u.update(
                &mut qnets(q.clone()),
                &[],
                &batch,
                0,
                1,
                &mut Rng::new(seed),
            )
            .unwrap()
            .mean_value
        };
        let (per_state, mixed) = (run(false, 3), run(true, 3));
        assert_eq!(mixed, run(true, 3));
        assert!(mixed.is_finite() && per_state.is_finite());
        assert!(
            per_state > mixed + 0.5,
            "per-state {per_state} vs mixed {mixed}"
        );
    }

    /// A repeated continuous bandit: one state that returns to itself, r(a) = −‖a − a*‖²,
    /// γ = 0.5. With Q = r + c the grid value is V = c + L, L = E[logmeanexp_j r(a'_j)] over the
    /// jittered grid, so the soft Bellman fixed point is Q*(a) = r(a) + γL/(1 − γ).
    #[test]
    fn sql_converges_to_the_analytic_soft_optimal_q_on_a_bandit() {
        let (worst, offset, c) = bandit(ValueEstimator::Grid, logmeanexp);
        assert!(
            worst < 0.12 && offset.abs() < 0.05,
            "max |Q − Q*| = {worst}, mean Q − Q* = {offset} (c = {c})"
        );
    }

    /// The same bandit with the reference's sampled estimator: proposals from π ∝ exp Q give
    /// V ≈ ln(E_u[e^{2r}]/E_u[e^{r}]) + c, above the soft value by Jensen's inequality, so the
    /// learned Q sits above the grid's Q* by γ/(1 − γ) times that gap.
    #[test]
    fn sampled_estimator_overestimates_the_soft_value_on_the_bandit() {
        let (_, offset, c) = bandit(ValueEstimator::Sampled, logmeanexp);
        assert!(offset > 0.2, "mean Q − Q* = {offset} (c = {c})");
    }

    /// The expected estimator is the sampled one's mean, computed exactly: with Q = r + c its
    /// value is V = c + L₂, L₂ = E[ln(Σ_j e^{2r_j} / Σ_j e^{r_j})] over the jittered grid, so SQL
    /// converges to Q(a) = r(a) + γL₂/(1 − γ) — and that fixed point sits above the grid one.
    #[test]
    fn expected_estimator_converges_to_its_own_analytic_fixed_point_on_the_bandit() {
        let l2 = |rs: &[f32]| {
            let doubled: Vec<f32> = rs.iter().map(|r| 2.0 * r).collect();
            logsumexp(&doubled) - logsumexp(rs)
        };
        let (worst, offset, c) = bandit(ValueEstimator::Expected, l2);
        assert!(
            worst < 0.12 && offset.abs() < 0.05,
            "max |Q − Q*| = {worst}, mean Q − Q* = {offset} (c = {c})"
        );
        let c_grid = bandit_c(&bandit_cfg(ValueEstimator::Grid), logmeanexp);
        assert!(
            c > c_grid + 0.2,
            "expected fixed point {c} vs grid {c_grid}"
        );
    }

    /// `ln Σ π_j e^{q_j}` by hand: π = (1/4, 3/4, 0) from log-weights (0, ln 3, masked) and
    /// q = (ln 2, ln 4, 9): V = ln(2/4 + 3·4/4) = ln 3.5; the masked point counts for nothing.
    #[test]
    fn policy_weighted_value_by_hand() {
        let logw = [0.0, 3.0f32.ln(), LN_ZERO];
        let q = [2.0f32.ln(), 4.0f32.ln(), 9.0];
        let v = policy_weighted_value(&logw, &q, &[true, true, false], &mut Vec::new());
        assert!((v - 3.5f32.ln()).abs() < 1e-6, "{v}");
        // It is the mean of e^q under π, so the sampled estimator's average tends to it.
        let mut rng = Rng::new(9);
        let (mut cdf, mut idx) = (Vec::new(), Vec::new());
        sample_log_categorical_n(&logw, 200_000, &mut rng, &mut cdf, &mut idx);
        let mean: f64 = idx.iter().map(|&j| (q[j] as f64).exp()).sum::<f64>() / idx.len() as f64;
        assert!((mean.ln() as f32 - v).abs() < 1e-2, "{} vs {v}", mean.ln());
    }

    const BANDIT_STAR: [f32; 2] = [0.4, -0.3];

    fn bandit_reward(a: &[f32]) -> f32 {
        -((a[0] - BANDIT_STAR[0]).powi(2) + (a[1] - BANDIT_STAR[1]).powi(2))
    }

    fn bandit_cfg(estimator: ValueEstimator) -> LearnerConfig {
        LearnerConfig {
            gamma: 0.5,
            hard_update_every: 20,
            batch_size: 64,
            q_lr: 3e-3,
            hidden: vec![32, 32],
            value_estimator: estimator,
            ..LearnerConfig::default()
        }
    }

    /// `c = γL/(1 − γ)` with `L` the mean of `value(r over the jittered grid)` (Monte Carlo).
    fn bandit_c(cfg: &LearnerConfig, value: fn(&[f32]) -> f32) -> f64 {
        let mut rng = Rng::new(11);
        let grid = cfg.sampler.grid;
        let mut pts = vec![0.0; 2 * grid.points(2)];
        let mut l_sum = 0.0;
        for _ in 0..2000 {
            grid.fill(2, &mut rng, &mut pts);
            let rs: Vec<f32> = pts.chunks_exact(2).map(bandit_reward).collect();
            l_sum += value(&rs) as f64;
        }
        let l = l_sum / 2000.0;
        cfg.gamma as f64 * l / (1.0 - cfg.gamma as f64)
    }

    /// Trains the repeated bandit with `estimator`; returns (max |Q − Q*|, mean (Q − Q*), c) for
    /// the fixed point `Q* = r + c` of the backup whose per-grid value of `r` is `value`.
    fn bandit(estimator: ValueEstimator, value: fn(&[f32]) -> f32) -> (f64, f64, f64) {
        let cfg = bandit_cfg(estimator);
        let c = bandit_c(&cfg, value);
        let mut rng = Rng::new(5);
        let mut buf = ReplayBuffer::new(2, 2, 1, 10_000).unwrap();
        for _ in 0..4000 {
            let a = [rng.uniform_range(-1.0, 1.0), rng.uniform_range(-1.0, 1.0)];
            buf.push(&[0.0, 0.0], &a, &[bandit_reward(&a)], &[false], &[0.0, 0.0])
                .unwrap();
        }
        let mut nets = QNets::new(2, 2, &cfg, &mut rng).unwrap();
        let mut u = GridUpdater::new(2, 2, &cfg);
        let (mut batch, mut idx) = (Batch::default(), Vec::new());
        for _ in 0..900 {
            buf.sample(cfg.batch_size, &mut rng, &mut idx, &mut batch)
                .unwrap();
            u.update(&mut nets, &[], &batch, 0, 1, &mut rng).unwrap();
        }
        let mut cache = MlpCache::default();
        let (mut worst, mut sum, mut n) = (0.0f64, 0.0f64, 0.0f64);
        for a0 in [-0.8f32, -0.3, 0.0, 0.4, 0.7] {
            for a1 in [-0.8f32, -0.3, 0.2, 0.6] {
                let q = nets.q.forward(&[0.0, 0.0, a0, a1], 1, &mut cache)[0] as f64;
                let e = q - (bandit_reward(&[a0, a1]) as f64 + c);
                worst = worst.max(e.abs());
                sum += e;
                n += 1.0;
            }
        }
        (worst, sum / n, c)
    }
}
