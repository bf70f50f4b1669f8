//! Soft Q-learning with an amortised SVGD sampler (`docs/algorithm.md`), for actions of any
//! dimension (the planar arm's are 3-D, past what the grid runs in). One update = one sampler
//! step and one Q step, both from the same batch.
//!
//! Sampler `a = tanh(f_φ(s, ζ))`, `ζ ~ N(0, I)`. Per state: `2N` draws, the first `N` "fixed"
//! `x_i` (constants), the last `N` "updated" `y_j`;
//! `log p(x) = Q_k(s,x) + Σ_i ln c̃_i(s,x) + Σ_d ln(1 − x_d² + 1e−6)` with the smooth indicator
//! `c̃_i = ½ + arctan(100·(d_i + ε_i))/π`, `d_i = Q_i(s,x) − max Q_i` over the fixed particles;
//! `g_i = ∇_x log p(x_i)`; RBF kernel `κ_ij = exp(−‖x_i − y_j‖²/h)`,
//! `h = max(median ‖x_i − y_j‖² / ln N, 1e−3)`; Stein direction
//! `φ(y_j) = (1/N) Σ_i [κ_ij g_i + ∇_{x_i} κ_ij]`; the sampler's gradient is
//! `−Σ_{b,j} (∂y_j/∂φ)ᵀ φ(y_j)`, a vector–Jacobian product through `tanh` and the net.
//!
//! Q step: as in [`crate::sql`], with `N` proposals per next state drawn from the sampler
//! (`value_estimator = "sampled"`: `V = logmeanexp(Q_target + ln C)`) or uniformly in
//! `[−1,1]^D` (`"grid"`: the same `logmeanexp`, a Monte-Carlo quadrature, the continuous
//! analogue of the grid; `"expected"`: the uniform draws self-normalised under the masked
//! Boltzmann policy of the target Q, `V = ln Σ_j π_j exp Q_target`), always with the hard mask.

use crate::replay::Batch;
use crate::split::StateSplit;
use crate::sql::{Constraint, QNets, UpdateError, UpdateStats};
use psqd_core::Rng;
use psqd_core::nn::{Adam, AdamConfig, Mlp, MlpCache, MlpError, MlpSpec, tanh_inplace};
use psqd_core::priority::{LN_ZERO, cap_at, logmeanexp, masked_log_weights, priority_mask};
use psqd_run::config::learner::{LearnerConfig, ValueEstimator};

/// The sampler net and its optimiser.
#[derive(Debug, Clone)]
pub struct SamplerNets {
    pub net: Mlp,
    pub adam: Adam,
    pub grads: Vec<f32>,
}

impl SamplerNets {
    /// `[s ‖ ζ] → hidden → action_dim` (squashed by `tanh` outside the net).
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        cfg: &LearnerConfig,
        rng: &mut Rng,
    ) -> Result<Self, MlpError> {
        let spec = MlpSpec {
            input_dim: obs_dim + action_dim,
            hidden: cfg.sampler.hidden.clone(),
            output_dim: action_dim,
            activation: cfg.activation,
        };
        let net = Mlp::new(spec, rng)?;
        let n = net.params().len();
        Ok(Self {
            net,
            adam: Adam::new(AdamConfig::with_lr(cfg.sampler.lr), n),
            grads: vec![0.0; n],
        })
    }

    /// Draws `n` actions for `state` into `out` (`n × action_dim`); `inputs` is scratch.
    pub fn sample(
        &self,
        state: &[f32],
        n: usize,
        rng: &mut Rng,
        inputs: &mut Vec<f32>,
        cache: &mut MlpCache,
        out: &mut Vec<f32>,
    ) {
        let (ds, da) = (state.len(), self.net.output_dim());
        inputs.resize(n * (ds + da), 0.0);
        for row in inputs.chunks_exact_mut(ds + da) {
            row[..ds].copy_from_slice(state);
            rng.fill_normal(&mut row[ds..]);
        }
        out.clear();
        out.extend_from_slice(self.net.forward(inputs, n, cache));
        tanh_inplace(out);
    }
}

#[derive(Debug, Clone, Default)]
struct Scratch {
    inputs: Vec<f32>,
    terms: Vec<f32>,
    z_inputs: Vec<f32>,
    actions: Vec<f32>,
    q: Vec<f32>,
    q_cons: Vec<Vec<f32>>,
    allowed: Vec<bool>,
    logw: Vec<f32>,
    cache: MlpCache,
    cache_y: MlpCache,
    y_inputs: Vec<f32>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    g: Vec<f32>,
    dq: Vec<f32>,
    ones: Vec<f32>,
    d2: Vec<f32>,
    sorted: Vec<f32>,
    phi: Vec<f32>,
    d_out: Vec<f32>,
    grads_tmp: Vec<f32>,
    grads: Vec<f32>,
    eps: Vec<f32>,
    phi_sq: f64,
}

/// Preallocated workspace of the ASVGD update.
#[derive(Debug, Clone)]
pub struct AsvgdUpdater {
    obs_dim: usize,
    action_dim: usize,
    estimator: ValueEstimator,
    value_particles: usize,
    svgd_particles: usize,
    gamma: f32,
    reward_scale: f32,
    bound_values: bool,
    tau: f32,
    hard_every: u64,
    split: StateSplit,
    values: Vec<f32>,
    levels: Vec<u32>,
    seeds: Vec<u64>,
    scratch: Vec<Scratch>,
    x: Vec<f32>,
    y: Vec<f32>,
    d_out: Vec<f32>,
    cache: MlpCache,
}

/// Smooth indicator `c̃ = ½ + arctan(z)/π` with `z = 100(d + ε)` and `d ln c̃/dd`, in f64 and in
/// the form that keeps precision for very negative `z` (`c̃ = arctan(−1/z)/π` there).
fn smooth_indicator(d: f32, eps: f32) -> (f64, f64) {
    let z = 100.0 * (d as f64 + eps as f64);
    let c = if z < -1.0 {
        (-1.0 / z).atan() / std::f64::consts::PI
    } else {
        0.5 + z.atan() / std::f64::consts::PI
    };
    let dc = 100.0 / (std::f64::consts::PI * (1.0 + z * z));
    (c, dc / c)
}

struct Shared<'a> {
    ds: usize,
    da: usize,
    q: &'a Mlp,
    target: &'a Mlp,
    sampler: &'a Mlp,
    cons: &'a [Constraint],
    obs: &'a [f32],
    next_obs: &'a [f32],
    estimator: ValueEstimator,
    value_particles: usize,
    svgd_particles: usize,
}

fn fill_rows(state: &[f32], actions: &[f32], da: usize, out: &mut Vec<f32>) {
    out.clear();
    for a in actions.chunks_exact(da) {
        out.extend_from_slice(state);
        out.extend_from_slice(a);
    }
}

impl Shared<'_> {
    /// Soft value of next state `b` and its priority level.
    fn value(&self, b: usize, scr: &mut Scratch, rng: &mut Rng) -> (f32, u32) {
        let (ds, da, n) = (self.ds, self.da, self.value_particles);
        let s = &self.next_obs[b * ds..(b + 1) * ds];
        match self.estimator {
            ValueEstimator::Sampled => {
                scr.z_inputs.resize(n * (ds + da), 0.0);
                for row in scr.z_inputs.chunks_exact_mut(ds + da) {
                    row[..ds].copy_from_slice(s);
                    rng.fill_normal(&mut row[ds..]);
                }
                scr.actions.clear();
                scr.actions.extend_from_slice(self.sampler.forward(
                    &scr.z_inputs,
                    n,
                    &mut scr.cache,
                ));
                tanh_inplace(&mut scr.actions);
            }
            ValueEstimator::Grid
            | ValueEstimator::Integral
            | ValueEstimator::Expected
            | ValueEstimator::Max => {
                scr.actions.resize(n * da, 0.0);
                scr.actions
                    .iter_mut()
                    .for_each(|a| *a = rng.uniform_range(-1.0, 1.0));
            }
        }
        fill_rows(s, &scr.actions, da, &mut scr.inputs);
        scr.q.clear();
        scr.q
            .extend_from_slice(self.target.forward(&scr.inputs, n, &mut scr.cache));
        scr.q_cons.resize(self.cons.len(), Vec::new());
        for (c, out) in self.cons.iter().zip(&mut scr.q_cons) {
            out.clear();
            out.extend_from_slice(c.q.forward(&scr.inputs, n, &mut scr.cache));
            cap_at(out, c.ceiling);
        }
        scr.eps.clear();
        scr.eps.extend(self.cons.iter().map(|c| c.eps));
        scr.allowed.resize(n, true);
        let level = priority_mask(&scr.q_cons, &scr.eps, &mut scr.allowed) as u32 + 1;
        scr.logw.resize(n, 0.0);
        masked_log_weights(&scr.q, &scr.allowed, &mut scr.logw);
        if self.estimator == ValueEstimator::Expected {
            // Self-normalised importance weights of the uniform draws under the masked
            // Boltzmann policy of the target Q: V = ln Σ_j π_j exp Q_target(s', a_j).
            let v =
                crate::sql::policy_weighted_value(&scr.logw, &scr.q, &scr.allowed, &mut scr.terms);
            return (v, level);
        }
        if self.estimator == ValueEstimator::Max {
            return (crate::sql::max_of(&scr.logw), level);
        }
        (logmeanexp(&scr.logw) + self.estimator.log_volume(da), level)
    }

    /// Adds state `b`'s sampler gradient `−(∂y/∂φ)ᵀ φ(y)` into `scr.grads`.
    fn sampler_grad(&self, b: usize, scr: &mut Scratch, rng: &mut Rng) {
        let (ds, da, n) = (self.ds, self.da, self.svgd_particles);
        let s = &self.obs[b * ds..(b + 1) * ds];
        let din = ds + da;
        // Fixed particles x_i (constants) and updated particles y_j (cache kept for the VJP).
        for (buf, out, cache) in [
            (&mut scr.z_inputs, &mut scr.xs, &mut scr.cache),
            (&mut scr.y_inputs, &mut scr.ys, &mut scr.cache_y),
        ] {
            buf.resize(n * din, 0.0);
            for row in buf.chunks_exact_mut(din) {
                row[..ds].copy_from_slice(s);
                rng.fill_normal(&mut row[ds..]);
            }
            out.clear();
            out.extend_from_slice(self.sampler.forward(buf, n, cache));
            tanh_inplace(out);
        }
        // g_i = ∇_x Q_k(s, x_i) + Σ_c ∇_x ln c̃_c(s, x_i) + ∇_x Σ_d ln(1 − x_d² + 1e−6).
        fill_rows(s, &scr.xs, da, &mut scr.inputs);
        scr.ones.clear();
        scr.ones.resize(n, 1.0);
        scr.dq.resize(n * din, 0.0);
        scr.g.resize(n * da, 0.0);
        self.q.forward(&scr.inputs, n, &mut scr.cache);
        self.q.backward(
            &scr.inputs,
            n,
            &mut scr.cache,
            &scr.ones,
            None,
            Some(&mut scr.dq),
        );
        for i in 0..n {
            for d in 0..da {
                let x = scr.xs[i * da + d];
                scr.g[i * da + d] = scr.dq[i * din + ds + d] - 2.0 * x / (1.0 - x * x + 1e-6);
            }
        }
        for c in self.cons {
            scr.q.clear();
            scr.q
                .extend_from_slice(c.q.forward(&scr.inputs, n, &mut scr.cache));
            c.q.backward(
                &scr.inputs,
                n,
                &mut scr.cache,
                &scr.ones,
                None,
                Some(&mut scr.dq),
            );
            // Q read as min(Q, ceiling), as in the masks: flat (no gradient) above the ceiling.
            let best = scr
                .q
                .iter()
                .copied()
                .fold(f32::NEG_INFINITY, f32::max)
                .min(c.ceiling);
            for i in 0..n {
                if scr.q[i] >= c.ceiling {
                    continue;
                }
                let (_, dlog) = smooth_indicator(scr.q[i] - best, c.eps);
                for d in 0..da {
                    scr.g[i * da + d] += (dlog * scr.dq[i * din + ds + d] as f64) as f32;
                }
            }
        }
        // RBF kernel with the median heuristic.
        scr.d2.resize(n * n, 0.0);
        for i in 0..n {
            for j in 0..n {
                let mut acc = 0.0;
                for d in 0..da {
                    let e = scr.xs[i * da + d] - scr.ys[j * da + d];
                    acc += e * e;
                }
                scr.d2[i * n + j] = acc;
            }
        }
        scr.sorted.clear();
        scr.sorted.extend_from_slice(&scr.d2);
        let mid = scr.sorted.len() / 2;
        let (_, &mut median, _) = scr.sorted.select_nth_unstable_by(mid, f32::total_cmp);
        let h = (median / (n as f32).ln()).max(1e-3);
        // φ(y_j) = (1/N) Σ_i κ_ij [g_i − 2(x_i − y_j)/h].
        scr.phi.clear();
        scr.phi.resize(n * da, 0.0);
        for i in 0..n {
            for j in 0..n {
                let k = (-scr.d2[i * n + j] / h).exp();
                for d in 0..da {
                    let rep = -2.0 * (scr.xs[i * da + d] - scr.ys[j * da + d]) / h;
                    scr.phi[j * da + d] += k * (scr.g[i * da + d] + rep);
                }
            }
        }
        scr.d_out.resize(n * da, 0.0);
        for ((o, p), &y) in scr.d_out.iter_mut().zip(scr.phi.iter_mut()).zip(&scr.ys) {
            *p /= n as f32;
            scr.phi_sq += (*p as f64) * (*p as f64);
            // Loss −Σ yᵀφ (φ held constant): ∂/∂u = −φ ⊙ (1 − y²) through y = tanh(u).
            *o = -*p * (1.0 - y * y);
        }
        scr.grads_tmp.resize(self.sampler.params().len(), 0.0);
        self.sampler.backward(
            &scr.y_inputs,
            n,
            &mut scr.cache_y,
            &scr.d_out,
            Some(&mut scr.grads_tmp),
            None,
        );
        for (a, &g) in scr.grads.iter_mut().zip(&scr.grads_tmp) {
            *a += g;
        }
    }
}

impl AsvgdUpdater {
    pub fn new(obs_dim: usize, action_dim: usize, cfg: &LearnerConfig) -> Self {
        Self {
            obs_dim,
            action_dim,
            estimator: cfg.value_estimator,
            value_particles: cfg.sampler.value_particles,
            svgd_particles: cfg.sampler.svgd_particles,
            gamma: cfg.gamma,
            reward_scale: cfg.reward_scale,
            bound_values: cfg.bound_values,
            tau: cfg.tau,
            hard_every: cfg.hard_update_every,
            split: StateSplit::new(cfg.threads_per_update),
            values: Vec::new(),
            levels: Vec::new(),
            seeds: Vec::new(),
            scratch: vec![Scratch::default(); cfg.threads_per_update.max(1)],
            x: Vec::new(),
            y: Vec::new(),
            d_out: Vec::new(),
            cache: MlpCache::default(),
        }
    }

    /// Sets the number of threads used inside one update.
    pub fn set_threads(&mut self, threads: usize) {
        self.split.set_threads(threads);
        self.scratch
            .resize(self.split.threads(), Scratch::default());
    }

    /// Runs `f(b, scratch, rng)` for every state `b` of the batch, split over the threads; each
    /// chunk gets its own derived RNG (results depend on seed and thread count only).
    fn for_states<F>(&mut self, bsz: usize, rng: &mut Rng, f: F)
    where
        F: Fn(usize, &mut Scratch, &mut Rng) -> (f32, u32) + Sync,
    {
        let (threads, chunk) = self.split.chunks(bsz);
        self.seeds.clear();
        self.seeds.extend((0..threads).map(|_| rng.next_u64()));
        self.values.resize(bsz, 0.0);
        self.levels.resize(bsz, 1);
        let seeds = std::mem::take(&mut self.seeds);
        self.split.run(
            &mut self.values,
            &mut self.levels,
            &mut self.scratch,
            &seeds,
            |t, vals, lv, scr, seed| {
                let mut rng = Rng::new(seed);
                for (i, (v, l)) in vals.iter_mut().zip(lv.iter_mut()).enumerate() {
                    (*v, *l) = f(t * chunk + i, scr, &mut rng);
                }
            },
        );
        // Hand the buffer back so the next update reuses its allocation.
        self.seeds = seeds;
    }

    /// One Stein step of the sampler for the states `obs` (`B × obs_dim`) against the online
    /// `q` and the constraints. Returns the mean `‖φ‖²` per particle. Nothing is applied if a
    /// gradient is not finite.
    pub fn sampler_step(
        &mut self,
        q: &Mlp,
        sampler: &mut SamplerNets,
        cons: &[Constraint],
        obs: &[f32],
        rng: &mut Rng,
        step: u64,
    ) -> Result<f32, UpdateError> {
        let (ds, da) = (self.obs_dim, self.action_dim);
        let bsz = obs.len() / ds;
        let n_params = sampler.net.params().len();
        for s in &mut self.scratch {
            s.grads.clear();
            s.grads.resize(n_params, 0.0);
            s.phi_sq = 0.0;
        }
        let shared = Shared {
            ds,
            da,
            q,
            target: q,
            sampler: &sampler.net,
            cons,
            obs,
            next_obs: obs,
            estimator: self.estimator,
            value_particles: self.value_particles,
            svgd_particles: self.svgd_particles,
        };
        self.for_states(bsz, rng, |b, scr, rng| {
            shared.sampler_grad(b, scr, rng);
            (0.0, 1)
        });
        sampler.grads.fill(0.0);
        let mut phi_sq = 0.0;
        for s in &self.scratch {
            for (a, &g) in sampler.grads.iter_mut().zip(&s.grads) {
                *a += g;
            }
            phi_sq += s.phi_sq;
        }
        if let Some(&g) = sampler.grads.iter().find(|g| !g.is_finite()) {
            return Err(UpdateError::NonFinite {
                what: "sampler gradient",
                value: g,
                step,
            });
        }
        sampler.adam.step(sampler.net.params_mut(), &sampler.grads);
        Ok((phi_sq / (bsz * self.svgd_particles) as f64) as f32)
    }

    /// One sampler step (with the Q before this update's Q step) and one Q step.
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &mut self,
        nets: &mut QNets,
        sampler: &mut SamplerNets,
        cons: &[Constraint],
        batch: &Batch,
        k: usize,
        n_sub: usize,
        rng: &mut Rng,
    ) -> Result<UpdateStats, UpdateError> {
        let bsz = batch.size;
        let (ds, da) = (self.obs_dim, self.action_dim);
        let step = nets.steps + 1;
        let sampler_loss = self.sampler_step(&nets.q, sampler, cons, &batch.obs, rng, step)?;
        // Q step: soft values of the next states, TD target, regression at (s, a).
        let shared = Shared {
            ds,
            da,
            q: &nets.q,
            target: &nets.target,
            sampler: &sampler.net,
            cons,
            obs: &batch.obs,
            next_obs: &batch.next_obs,
            estimator: self.estimator,
            value_particles: self.value_particles,
            svgd_particles: self.svgd_particles,
        };
        self.for_states(bsz, rng, |b, scr, rng| shared.value(b, scr, rng));
        if let Some(&v) = self
            .values
            .iter()
            .find(|v| !v.is_finite() || **v <= LN_ZERO)
        {
            return Err(UpdateError::NonFinite {
                what: "soft value",
                value: v,
                step,
            });
        }
        if self.bound_values {
            crate::sql::cap_values(
                &mut self.values,
                batch,
                k,
                self.reward_scale,
                self.gamma,
                self.estimator.log_volume(da),
            );
        }
        self.y.clear();
        for b in 0..bsz {
            let r = batch.rewards[b * n_sub + k];
            // Per-subtask terminal; truncation never reaches the buffer as a terminal.
            let done = batch.terminals[b * n_sub + k];
            self.y
                .push(self.reward_scale * r + self.gamma * (1.0 - done) * self.values[b]);
        }
        self.x.clear();
        for b in 0..bsz {
            self.x.extend_from_slice(&batch.obs[b * ds..(b + 1) * ds]);
            self.x
                .extend_from_slice(&batch.actions[b * da..(b + 1) * da]);
        }
        let q_loss = nets.regress(&self.x, &self.y, &mut self.cache, &mut self.d_out)?;
        nets.update_target(self.tau, self.hard_every);
        let mean_value = (self.values.iter().map(|&v| v as f64).sum::<f64>() / bsz as f64) as f32;
        let mean_level = (self.levels.iter().map(|&l| l as f64).sum::<f64>() / bsz as f64) as f32;
        Ok(UpdateStats {
            q_loss,
            mean_value,
            mean_level,
            sampler_loss,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smooth_indicator_is_accurate_in_both_tails() {
        let (c, dlog) = smooth_indicator(0.0, 1.0);
        assert!((c - (0.5 + 100f64.atan() / std::f64::consts::PI)).abs() < 1e-12);
        assert!(dlog > 0.0);
        let (c, _) = smooth_indicator(-1.0, 1.0);
        assert!((c - 0.5).abs() < 1e-9);
        // Far outside the indifference space: c̃ ≈ 1/(π|z|), positive and finite.
        let (c, dlog) = smooth_indicator(-1e4, 1.0);
        let z = 100.0 * (-1e4 + 1.0);
        assert!(
            (c / (1.0 / (std::f64::consts::PI * -z)) - 1.0).abs() < 1e-6,
            "{c}"
        );
        assert!(dlog.is_finite() && dlog > 0.0);
    }

    /// The sampler learns a known 2-D density: Q(a) fitted to a correlated Gaussian log-density,
    /// target p(a) ∝ exp Q(a)·Π_d(1 − a_d² + 1e−6) (the squash correction), whose mean and
    /// covariance are computed by quadrature on a 200 × 200 grid with the fitted net itself.
    #[test]
    fn asvgd_sampler_learns_a_known_2d_density() {
        let mu = [0.2f32, -0.3];
        let (sxx, sxy, syy) = (0.09f32, 0.03f32, 0.04f32);
        let det = sxx * syy - sxy * sxy;
        let logp = |a: &[f32]| {
            let (dx, dy) = (a[0] - mu[0], a[1] - mu[1]);
            -0.5 * (syy * dx * dx - 2.0 * sxy * dx * dy + sxx * dy * dy) / det
        };
        let mut cfg = LearnerConfig {
            hidden: vec![64, 64],
            q_lr: 3e-3,
            ..LearnerConfig::default()
        };
        cfg.sampler.hidden = vec![64, 64];
        cfg.sampler.lr = 2e-3;
        cfg.sampler.svgd_particles = 32;
        let mut rng = Rng::new(21);
        // Fit Q(s = 0, a) ≈ logp(a) by regression.
        let mut nets = QNets::new(1, 2, &cfg, &mut rng).unwrap();
        let (mut x, mut y, mut cache, mut d_out) =
            (Vec::new(), Vec::new(), MlpCache::default(), Vec::new());
        for _ in 0..3000 {
            x.clear();
            y.clear();
            for _ in 0..128 {
                let a = [rng.uniform_range(-1.0, 1.0), rng.uniform_range(-1.0, 1.0)];
                x.extend_from_slice(&[0.0, a[0], a[1]]);
                y.push(logp(&a));
            }
            nets.regress(&x, &y, &mut cache, &mut d_out).unwrap();
        }
        // Reference moments of the target by quadrature with the fitted net.
        let n = 200;
        let mut pts = Vec::with_capacity(3 * n * n);
        for i in 0..n {
            for j in 0..n {
                let f = |k: usize| -1.0 + (2.0 * k as f32 + 1.0) / n as f32;
                pts.extend_from_slice(&[0.0, f(i), f(j)]);
            }
        }
        let q = nets.q.forward(&pts, n * n, &mut cache).to_vec();
        let qmax = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let (mut z, mut m, mut c) = (0.0f64, [0.0f64; 2], [0.0f64; 3]);
        for (r, &qr) in pts.chunks_exact(3).zip(&q) {
            let (a0, a1) = (r[1] as f64, r[2] as f64);
            let w = ((qr - qmax) as f64).exp() * (1.0 - a0 * a0 + 1e-6) * (1.0 - a1 * a1 + 1e-6);
            z += w;
            m[0] += w * a0;
            m[1] += w * a1;
            c[0] += w * a0 * a0;
            c[1] += w * a0 * a1;
            c[2] += w * a1 * a1;
        }
        let mean = [m[0] / z, m[1] / z];
        let cov = [
            c[0] / z - mean[0] * mean[0],
            c[1] / z - mean[0] * mean[1],
            c[2] / z - mean[1] * mean[1],
        ];
        // Train the sampler alone against the fitted Q.
        let mut sampler = SamplerNets::new(1, 2, &cfg, &mut rng).unwrap();
        let mut u = AsvgdUpdater::new(1, 2, &cfg);
        let obs = vec![0.0f32; 8];
        for step in 1..=1500 {
            u.sampler_step(&nets.q, &mut sampler, &[], &obs, &mut rng, step)
                .unwrap();
        }
        let (mut inputs, mut out) = (Vec::new(), Vec::new());
        sampler.sample(&[0.0], 20_000, &mut rng, &mut inputs, &mut cache, &mut out);
        let k = out.len() as f64 / 2.0;
        let sm = [
            out.iter().step_by(2).map(|&v| v as f64).sum::<f64>() / k,
            out.iter()
                .skip(1)
                .step_by(2)
                .map(|&v| v as f64)
                .sum::<f64>()
                / k,
        ];
        let (mut sc0, mut sc1, mut sc2) = (0.0, 0.0, 0.0);
        for a in out.chunks_exact(2) {
            let (d0, d1) = (a[0] as f64 - sm[0], a[1] as f64 - sm[1]);
            sc0 += d0 * d0 / k;
            sc1 += d0 * d1 / k;
            sc2 += d1 * d1 / k;
        }
        let msg = format!(
            "sampler mean {sm:?} cov [{sc0:.4}, {sc1:.4}, {sc2:.4}] vs target mean {mean:?} cov {cov:?}"
        );
        assert!(
            (sm[0] - mean[0]).abs() < 0.05 && (sm[1] - mean[1]).abs() < 0.05,
            "{msg}"
        );
        for (got, want) in [sc0, sc1, sc2].iter().zip(cov) {
            assert!((got - want).abs() < 0.3 * cov[0].max(cov[2]), "{msg}");
        }
    }
}
