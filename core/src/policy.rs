//! Acting with PSQD's arbiter (`docs/algorithm.md`), in `core` so that actors can run the policy
//! without linking the learner.
//!
//! A policy holds one soft Q-net per priority level (`qs[0]` = highest priority), the slack
//! `ε_i` of every constraint level, and the proposal mechanism:
//! - **grid** (importance sampling): `side` points over `[−1,1]` for 1-D actions, a
//!   `side × side` grid over `[−1,1]²` for 2-D ones, with fresh N(0, σ²) jitter per call; the
//!   arbiter's categorical over its points;
//! - **ASVGD**: one sampler net per level, `a = tanh(f_φ(s, ζ))`; N candidates from each with the
//!   same ζ, resampled by the arbiter weights. Any action dimension.
//!
//! With one level the policy is that subtask's plain Boltzmann policy `π(a|s) ∝ exp Q(s,a)`
//! (pre-training exploration).

use crate::Rng;
use crate::nn::{Mlp, MlpCache};
use crate::priority::{cap_at, masked_log_weights, priority_mask, sample_log_categorical};
use serde::{Deserialize, Serialize};

/// Most action dimensions the grid runs in: `side` candidates in 1-D, `side²` in 2-D. In
/// `d` dimensions it would need `side^d` candidates per state (1,000 for the default side of 10
/// in 3-D, 10,000 in 4-D), every one through every Q net of every next state of a batch; higher
/// dimensions take the ASVGD sampler instead.
pub const GRID_MAX_DIM: usize = 2;

/// The jittered uniform grid of candidate actions (1-D and 2-D actions, [`GRID_MAX_DIM`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridSpec {
    /// Points per side (20 → 400 candidates in 2-D, 20 in 1-D).
    pub side: usize,
    /// Standard deviation of the fresh Gaussian jitter added to every point on every call.
    pub jitter_std: f32,
}

impl Default for GridSpec {
    fn default() -> Self {
        Self {
            side: 20,
            jitter_std: 0.1,
        }
    }
}

impl GridSpec {
    /// Whether the grid runs with `action_dim`-dimensional actions: 1 ..= [`GRID_MAX_DIM`].
    pub fn runs_in(action_dim: usize) -> bool {
        (1..=GRID_MAX_DIM).contains(&action_dim)
    }

    /// Number of candidates with `action_dim`-dimensional actions: `side^action_dim`.
    pub fn points(&self, action_dim: usize) -> usize {
        (0..action_dim).map(|_| self.side).product()
    }

    pub fn is_empty(&self) -> bool {
        self.side == 0
    }

    /// Writes the `side^d` jittered points (`K × d`, row-major, `d = action_dim`) into `out`,
    /// every one inside the action box `[−1, 1]^d`: a jittered coordinate past an edge is
    /// reflected back across it.
    ///
    /// The points of a side are `g_i = −1 + i · 2/(side − 1)`, `i = 0 … side − 1`, both ends
    /// included. In 1-D, candidate `i` is `g_i`; in 2-D, candidate `k = i·side + j` is
    /// `(g_i, g_j)`. Every coordinate draws its own jitter, candidate by candidate and the first
    /// coordinate first.
    ///
    /// The edge points sit on the box's boundary, so without the reflection half of their
    /// jittered copies (36 of the 100 candidates of a 10 × 10 grid) would lie outside it. There a
    /// Q-net has no data and extrapolates, and the environment does not execute the action it
    /// was scored for: point-nav clips a step to norm 1. The arbiter then admitted entering steps
    /// that the net rated as staying out, and the `max` backup took its maximum over
    /// extrapolated values (`docs/algorithm.md`, "Candidates inside the action box").
    ///
    /// # Panics
    /// When the grid does not run in `action_dim` ([`GridSpec::runs_in`]); the policy and the
    /// learner's config refuse such a grid before anything fills one.
    pub fn fill(&self, action_dim: usize, rng: &mut Rng, out: &mut [f32]) {
        debug_assert_eq!(out.len(), action_dim * self.points(action_dim));
        let step = if self.side > 1 {
            2.0 / (self.side - 1) as f32
        } else {
            0.0
        };
        let jittered = |i: usize, rng: &mut Rng| {
            reflect_into_box(-1.0 + step * i as f32 + self.jitter_std * rng.normal_f32())
        };
        match action_dim {
            1 => {
                for (i, x) in out.iter_mut().enumerate().take(self.side) {
                    *x = jittered(i, rng);
                }
            }
            2 => {
                let mut k = 0;
                for i in 0..self.side {
                    for j in 0..self.side {
                        out[k] = jittered(i, rng);
                        out[k + 1] = jittered(j, rng);
                        k += 2;
                    }
                }
            }
            d => panic!("the grid runs in 1-d and 2-d actions, not in {d}-d"),
        }
    }
}

/// `v` reflected into `[−1, 1]` across the edge it passed (`1.2 → 0.8`, `−1.05 → −0.95`); a
/// value past both edges' reach (a jitter over two box widths) is clamped.
#[inline]
pub fn reflect_into_box(v: f32) -> f32 {
    let r = if v > 1.0 {
        2.0 - v
    } else if v < -1.0 {
        -2.0 - v
    } else {
        v
    };
    r.clamp(-1.0, 1.0)
}

/// Errors building a policy from outside nets.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolicyError {
    #[error("a policy needs at least one q-net")]
    NoNets,
    #[error("{levels} priority levels need {} slacks, got {got}", levels - 1)]
    EpsCount { levels: usize, got: usize },
    #[error("slack {0} is negative or not finite")]
    BadEps(f32),
    #[error("q-net {index} takes {got} inputs, expected obs_dim + action_dim = {expected}")]
    QShape {
        index: usize,
        expected: usize,
        got: usize,
    },
    #[error(
        "sampler net {index} has shape {got_in} → {got_out}, expected {expected_in} → {expected_out}"
    )]
    SamplerShape {
        index: usize,
        expected_in: usize,
        expected_out: usize,
        got_in: usize,
        got_out: usize,
    },
    #[error("{qs} q-nets but {samplers} sampler nets")]
    SamplerCount { qs: usize, samplers: usize },
    #[error(
        "the grid sampler runs with 1-d and 2-d actions, not {0}-d ones; use the asvgd sampler"
    )]
    GridDims(usize),
    #[error("observation has {got} values, expected {expected}")]
    ObsDim { expected: usize, got: usize },
    #[error("observation contains a non-finite value ({0})")]
    ObsNotFinite(f32),
    #[error("need at least one particle")]
    NoParticles,
    #[error("{levels} priority levels need {levels} Q ceilings, got {got}")]
    CeilingCount { levels: usize, got: usize },
    #[error("Q ceiling {0} is NaN")]
    BadCeiling(f32),
}

/// How candidate actions are proposed.
#[derive(Debug, Clone)]
pub enum Proposals {
    Grid(GridSpec),
    /// One sampler net per level and the number of particles drawn from each.
    Asvgd {
        samplers: Vec<Mlp>,
        particles: usize,
    },
}

/// What one action choice looked like (for logging, serving and tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActInfo {
    /// The state's priority level, 1-based (`n` when every constraint prefix was satisfiable).
    pub level: usize,
    /// Index of the chosen candidate.
    pub candidate: usize,
    /// Candidates proposed in this call.
    pub candidates: usize,
    /// Of them, those inside the indifference spaces of every constraint above `level` (all
    /// of them at level 1, and under [`Combine::Sum`], which has no masks).
    pub allowed: usize,
}

impl ActInfo {
    /// The share of this call's candidates that the constraints above the level allowed, in
    /// `(0, 1]` (the best candidate of the top constraint is always allowed).
    pub fn allowed_fraction(&self) -> f32 {
        self.allowed as f32 / self.candidates as f32
    }
}

/// How a policy weighs its candidates from the Q-values of its levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Combine {
    /// PSQD's arbiter: the Q of the state's priority level, masked by the indifference spaces
    /// above it.
    #[default]
    Priority,
    /// Soft Q composition without priorities: `exp Σ_i Q_i(s,a)` over every candidate, no
    /// masks (the baseline that trades the subtasks off against each other).
    Sum,
}

/// The arbiter policy `π_≻(a|s) ∝ 1[a ∈ ∩A_i(s)]·exp Q_level(s,a)` over proposed candidates.
#[derive(Debug, Clone)]
pub struct ArbiterPolicy {
    qs: Vec<Mlp>,
    eps: Vec<f32>,
    /// Per level, the largest value its Q can truly take (`f32::INFINITY`: none known); the
    /// constraint levels' Q-values are capped at it before their masks are formed.
    ceilings: Vec<f32>,
    combine: Combine,
    obs_dim: usize,
    action_dim: usize,
    proposals: Proposals,
    // Scratch reused between calls.
    candidates: Vec<f32>,
    inputs: Vec<f32>,
    q_values: Vec<Vec<f32>>,
    allowed: Vec<bool>,
    logw: Vec<f32>,
    state_part: Vec<f32>,
    action_part: Vec<f32>,
    cache: MlpCache,
}

impl ArbiterPolicy {
    /// Builds and checks a policy; `qs[i]` takes `[obs ‖ action]`.
    pub fn new(
        qs: Vec<Mlp>,
        eps: Vec<f32>,
        obs_dim: usize,
        action_dim: usize,
        proposals: Proposals,
    ) -> Result<Self, PolicyError> {
        if qs.is_empty() {
            return Err(PolicyError::NoNets);
        }
        if eps.len() + 1 != qs.len() {
            return Err(PolicyError::EpsCount {
                levels: qs.len(),
                got: eps.len(),
            });
        }
        if let Some(&e) = eps.iter().find(|e| !(e.is_finite() && **e >= 0.0)) {
            return Err(PolicyError::BadEps(e));
        }
        for (index, q) in qs.iter().enumerate() {
            if q.input_dim() != obs_dim + action_dim || q.output_dim() != 1 {
                return Err(PolicyError::QShape {
                    index,
                    expected: obs_dim + action_dim,
                    got: q.input_dim(),
                });
            }
        }
        let k = match &proposals {
            Proposals::Grid(g) => {
                if !GridSpec::runs_in(action_dim) {
                    return Err(PolicyError::GridDims(action_dim));
                }
                if g.is_empty() {
                    return Err(PolicyError::NoParticles);
                }
                g.points(action_dim)
            }
            Proposals::Asvgd {
                samplers,
                particles,
            } => {
                if samplers.len() != qs.len() {
                    return Err(PolicyError::SamplerCount {
                        qs: qs.len(),
                        samplers: samplers.len(),
                    });
                }
                if *particles == 0 {
                    return Err(PolicyError::NoParticles);
                }
                for (index, s) in samplers.iter().enumerate() {
                    if s.input_dim() != obs_dim + action_dim || s.output_dim() != action_dim {
                        return Err(PolicyError::SamplerShape {
                            index,
                            expected_in: obs_dim + action_dim,
                            expected_out: action_dim,
                            got_in: s.input_dim(),
                            got_out: s.output_dim(),
                        });
                    }
                }
                particles * samplers.len()
            }
        };
        let levels = qs.len();
        Ok(Self {
            ceilings: vec![f32::INFINITY; qs.len()],
            qs,
            eps,
            combine: Combine::Priority,
            obs_dim,
            action_dim,
            proposals,
            candidates: vec![0.0; k * action_dim],
            inputs: Vec::new(),
            q_values: vec![vec![0.0; k]; levels],
            allowed: vec![false; k],
            logw: vec![0.0; k],
            state_part: Vec::new(),
            action_part: Vec::new(),
            cache: MlpCache::default(),
        })
    }

    /// The same nets weighed by `combine` instead (their slacks are then unused).
    pub fn with_combine(mut self, combine: Combine) -> Self {
        self.combine = combine;
        self
    }

    /// The same policy reading each constraint's Q as `min(Q, ceilings[level])` where it forms
    /// a mask (one ceiling per level; `f32::INFINITY` for none). Estimates above what a
    /// subtask's rewards allow are error, and capping them keeps that error out of the masks.
    pub fn with_ceilings(mut self, ceilings: Vec<f32>) -> Result<Self, PolicyError> {
        if ceilings.len() != self.qs.len() {
            return Err(PolicyError::CeilingCount {
                levels: self.qs.len(),
                got: ceilings.len(),
            });
        }
        if let Some(&c) = ceilings.iter().find(|c| c.is_nan()) {
            return Err(PolicyError::BadCeiling(c));
        }
        self.ceilings = ceilings;
        Ok(self)
    }

    /// Per level, the ceiling its Q is capped at in the masks (`f32::INFINITY`: none).
    pub fn ceilings(&self) -> &[f32] {
        &self.ceilings
    }

    /// How the candidates are weighed.
    pub fn combine(&self) -> Combine {
        self.combine
    }

    /// Number of priority levels.
    pub fn levels(&self) -> usize {
        self.qs.len()
    }

    /// `Q_level` at the last call's candidates, as the masks read it (capped at the level's
    /// ceiling for the constraint levels).
    pub fn last_q(&self, level: usize) -> &[f32] {
        &self.q_values[level]
    }

    /// Candidates of the last call (`K × action_dim`) and their arbiter log-weights.
    pub fn last_candidates(&self) -> (&[f32], &[f32]) {
        (&self.candidates, &self.logw)
    }

    /// Draws an action for `obs` into `action`.
    pub fn act(
        &mut self,
        obs: &[f32],
        rng: &mut Rng,
        action: &mut [f32],
    ) -> Result<ActInfo, PolicyError> {
        if obs.len() != self.obs_dim {
            return Err(PolicyError::ObsDim {
                expected: self.obs_dim,
                got: obs.len(),
            });
        }
        if let Some(&v) = obs.iter().find(|v| !v.is_finite()) {
            return Err(PolicyError::ObsNotFinite(v));
        }
        let (da, ds) = (self.action_dim, self.obs_dim);
        let k = self.allowed.len();
        match &self.proposals {
            Proposals::Grid(g) => {
                g.fill(da, rng, &mut self.candidates);
                for (q, out) in self.qs.iter().zip(&mut self.q_values) {
                    let h = q.first_width();
                    self.state_part.resize(h, 0.0);
                    self.action_part.resize(k * h, 0.0);
                    q.state_part(obs, &mut self.state_part);
                    q.action_part(&self.candidates, k, &mut self.action_part);
                    out.copy_from_slice(q.forward_split(
                        &self.state_part,
                        &self.action_part,
                        None,
                        &mut self.cache,
                    ));
                }
            }
            Proposals::Asvgd {
                samplers,
                particles,
            } => {
                let n = *particles;
                // Same ζ for every level's sampler.
                self.inputs.resize(n * (ds + da), 0.0);
                for row in self.inputs.chunks_exact_mut(ds + da) {
                    row[..ds].copy_from_slice(obs);
                    rng.fill_normal(&mut row[ds..]);
                }
                for (l, s) in samplers.iter().enumerate() {
                    let out = s.forward(&self.inputs, n, &mut self.cache);
                    let dst = &mut self.candidates[l * n * da..(l + 1) * n * da];
                    for (d, &o) in dst.iter_mut().zip(out) {
                        *d = crate::nn::tanh_f32(o);
                    }
                }
                self.inputs.resize(k * (ds + da), 0.0);
                for (row, a) in self
                    .inputs
                    .chunks_exact_mut(ds + da)
                    .zip(self.candidates.chunks_exact(da))
                {
                    row[..ds].copy_from_slice(obs);
                    row[ds..].copy_from_slice(a);
                }
                for (q, out) in self.qs.iter().zip(&mut self.q_values) {
                    out.copy_from_slice(q.forward(&self.inputs, k, &mut self.cache));
                }
            }
        }
        let levels = self.qs.len();
        let (m, allowed) = match self.combine {
            Combine::Priority => {
                for (q, &c) in self.q_values[..levels - 1].iter_mut().zip(&self.ceilings) {
                    cap_at(q, c);
                }
                let m = priority_mask(&self.q_values[..levels - 1], &self.eps, &mut self.allowed);
                masked_log_weights(&self.q_values[m], &self.allowed, &mut self.logw);
                (m, self.allowed.iter().filter(|&&ok| ok).count())
            }
            Combine::Sum => {
                self.logw.copy_from_slice(&self.q_values[0]);
                for q in &self.q_values[1..] {
                    for (w, &v) in self.logw.iter_mut().zip(q) {
                        *w += v;
                    }
                }
                (levels - 1, k)
            }
        };
        let j = sample_log_categorical(&self.logw, rng);
        action.copy_from_slice(&self.candidates[j * da..(j + 1) * da]);
        Ok(ActInfo {
            level: m + 1,
            candidate: j,
            candidates: k,
            allowed,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{Activation, MlpSpec};

    fn q(seed: u64, input: usize) -> Mlp {
        let spec = MlpSpec {
            input_dim: input,
            hidden: vec![16, 16],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        Mlp::new(spec, &mut Rng::new(seed)).unwrap()
    }

    #[test]
    fn reflection_folds_a_coordinate_back_across_the_edge_it_passed() {
        assert_eq!(reflect_into_box(0.3), 0.3);
        assert_eq!(reflect_into_box(1.0), 1.0);
        assert_eq!(reflect_into_box(-1.0), -1.0);
        assert!((reflect_into_box(1.2) - 0.8).abs() < 1e-6);
        assert!((reflect_into_box(-1.05) + 0.95).abs() < 1e-6);
        assert_eq!(reflect_into_box(3.5), -1.0);
        assert_eq!(reflect_into_box(-4.0), 1.0);
    }

    #[test]
    fn every_jittered_grid_point_is_inside_the_action_box() {
        // A jitter as wide as the box still stays inside it; without the reflection about
        // half the edge points' copies would fall outside.
        for std in [0.1f32, 0.5, 2.0] {
            let g = GridSpec {
                side: 10,
                jitter_std: std,
            };
            let mut pts = vec![0.0; 2 * g.points(2)];
            let mut rng = Rng::new(3);
            for _ in 0..50 {
                g.fill(2, &mut rng, &mut pts);
                assert!(pts.iter().all(|v| (-1.0..=1.0).contains(v)), "{pts:?}");
            }
        }
    }

    /// The 1-D grid of side 5 without jitter: `−1 + i·2/4`, both ends included, as each side of
    /// the 2-D grid is; with jitter, one normal per point and every point inside `[−1, 1]`.
    #[test]
    fn the_1d_grid_has_side_points_over_the_action_interval() {
        let mut g = GridSpec {
            side: 5,
            jitter_std: 0.0,
        };
        assert!(GridSpec::runs_in(1) && GridSpec::runs_in(2));
        assert!(!GridSpec::runs_in(0) && !GridSpec::runs_in(3));
        assert_eq!((g.points(1), g.points(2)), (5, 25));
        let mut pts = vec![9.0; g.points(1)];
        g.fill(1, &mut Rng::new(0), &mut pts);
        assert_eq!(pts, [-1.0, -0.5, 0.0, 0.5, 1.0]);
        g.jitter_std = 0.1;
        let mut rng = Rng::new(4);
        let mut draws = Rng::new(4);
        g.fill(1, &mut rng, &mut pts);
        for (i, &p) in pts.iter().enumerate() {
            let z = draws.normal_f32();
            assert_eq!(
                p,
                reflect_into_box(-1.0 + 0.5 * i as f32 + 0.1 * z),
                "point {i}"
            );
        }
        assert_eq!(rng.next_u64(), draws.next_u64(), "one draw per point");
        // The 2-D grid's first coordinate runs over the same points, row by row.
        g.jitter_std = 0.0;
        let mut flat = vec![0.0; 2 * g.points(2)];
        g.fill(2, &mut Rng::new(0), &mut flat);
        let firsts: Vec<f32> = flat.chunks_exact(2).step_by(5).map(|p| p[0]).collect();
        assert_eq!(firsts, [-1.0, -0.5, 0.0, 0.5, 1.0]);
    }

    /// The 2-D grid as the default run has always drawn it: candidate `k = i·side + j` at
    /// `(g_i, g_j)`, the jitter of `x` drawn before that of `y`, point by point. Without jitter
    /// the side-3 grid by hand; with it, the 10 × 10 grid of the default run against that
    /// rule written out, to the bit, and the first candidates' values pinned.
    #[test]
    fn the_2d_grid_keeps_its_candidates_and_their_order() {
        let g = GridSpec {
            side: 3,
            jitter_std: 0.0,
        };
        let mut pts = vec![0.0; 2 * g.points(2)];
        g.fill(2, &mut Rng::new(0), &mut pts);
        #[rustfmt::skip]
        let by_hand = [
            -1.0, -1.0,   -1.0, 0.0,   -1.0, 1.0,
             0.0, -1.0,    0.0, 0.0,    0.0, 1.0,
             1.0, -1.0,    1.0, 0.0,    1.0, 1.0,
        ];
        assert_eq!(pts, by_hand);

        let g = GridSpec {
            side: 10,
            jitter_std: 0.1,
        };
        let mut rng = Rng::new(42);
        let mut reference_rng = Rng::new(42);
        let mut pts = vec![0.0; 2 * g.points(2)];
        let mut reference = vec![0.0; 200];
        for _ in 0..3 {
            g.fill(2, &mut rng, &mut pts);
            let step = 2.0 / 9.0f32;
            let mut k = 0;
            for i in 0..10 {
                for j in 0..10 {
                    reference[k] =
                        reflect_into_box(-1.0 + step * i as f32 + 0.1 * reference_rng.normal_f32());
                    reference[k + 1] =
                        reflect_into_box(-1.0 + step * j as f32 + 0.1 * reference_rng.normal_f32());
                    k += 2;
                }
            }
            assert_eq!(pts, reference);
        }
        assert_eq!(rng.next_u64(), reference_rng.next_u64());
        let mut pts = vec![0.0; 200];
        g.fill(2, &mut Rng::new(0), &mut pts);
        assert_eq!(pts[..6], PINNED_2D_GRID_START);
    }

    /// The first three candidates of the jittered 10 × 10 grid, σ = 0.1, from `Rng::new(0)`,
    /// as the 2-D-only grid drew them before the grid ran in 1-D too.
    const PINNED_2D_GRID_START: [f32; 6] = [
        -0.934_573_53,
        -0.940_270_25,
        -0.905_831_63,
        -0.770_988_1,
        -0.884_036_3,
        -0.540_487_35,
    ];

    #[test]
    fn a_reflected_edge_point_keeps_the_folded_normal_mean() {
        // The corner point (1, 1) with N(0, σ²) jitter, reflected: 1 − σ|z| in each coordinate,
        // whose mean is 1 − σ·sqrt(2/π).
        let g = GridSpec {
            side: 2,
            jitter_std: 0.1,
        };
        let mut pts = vec![0.0; 2 * g.points(2)];
        let mut rng = Rng::new(11);
        let n = 40_000;
        let mut sum = 0.0f64;
        for _ in 0..n {
            g.fill(2, &mut rng, &mut pts);
            sum += f64::from(pts[6]) + f64::from(pts[7]);
        }
        let mean = sum / (2 * n) as f64;
        let expected = 1.0 - 0.1 * (2.0 / std::f64::consts::PI).sqrt();
        // Standard error: 0.1 · sqrt(1 − 2/π) / sqrt(2n) ≈ 2e-4.
        assert!((mean - expected).abs() < 1.5e-3, "{mean} vs {expected}");
    }

    proptest::proptest! {
        #[test]
        fn reflection_lands_in_the_box_and_is_the_identity_inside(v in -3.0f32..3.0) {
            let r = reflect_into_box(v);
            proptest::prop_assert!((-1.0..=1.0).contains(&r));
            if (-1.0..=1.0).contains(&v) {
                proptest::prop_assert_eq!(r, v);
            } else {
                // One fold (|v| < 3): the distance past the edge equals the distance inside it.
                let edge = v.signum();
                proptest::prop_assert!(((edge - r).abs() - (v - edge).abs()).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn grid_policy_respects_masks_and_is_deterministic() {
        let qs = vec![q(1, 4), q(2, 4), q(3, 4)];
        let mut p = ArbiterPolicy::new(
            qs.clone(),
            vec![0.05, 0.05],
            2,
            2,
            Proposals::Grid(GridSpec::default()),
        )
        .unwrap();
        let mut p2 = p.clone();
        let (mut r1, mut r2) = (Rng::new(7), Rng::new(7));
        let (mut a1, mut a2) = ([0.0; 2], [0.0; 2]);
        for t in 0..20 {
            let obs = [t as f32 * 0.3 - 3.0, 1.0];
            let info = p.act(&obs, &mut r1, &mut a1).unwrap();
            p2.act(&obs, &mut r2, &mut a2).unwrap();
            assert_eq!(a1, a2);
            assert!(p.allowed[info.candidate]);
            assert!((2..=3).contains(&info.level));
            // The chosen candidate is within ε of Q₁'s best over this call's candidates.
            let best = p.q_values[0]
                .iter()
                .copied()
                .fold(f32::NEG_INFINITY, f32::max);
            assert!(p.q_values[0][info.candidate] >= best - 0.05);
        }
        assert!(matches!(
            p.act(&[0.0], &mut r1, &mut a1),
            Err(PolicyError::ObsDim { .. })
        ));
        assert!(matches!(
            p.act(&[f32::NAN, 0.0], &mut r1, &mut a1),
            Err(PolicyError::ObsNotFinite(_))
        ));
        assert!(matches!(
            ArbiterPolicy::new(qs, vec![0.1], 2, 2, Proposals::Grid(GridSpec::default())),
            Err(PolicyError::EpsCount { .. })
        ));
    }

    /// The arbiter acts in every action dimension its proposals run in: the grid in 1-d (side
    /// candidates) and 2-d (side²); ASVGD in 1, 2, 3 and 5; the grid refuses 3-d and 0-d.
    #[test]
    fn the_arbiter_acts_in_every_dimension_its_proposals_run_in() {
        let sampler = |seed, ds, da| {
            let spec = MlpSpec {
                input_dim: ds + da,
                hidden: vec![8],
                output_dim: da,
                activation: Activation::Tanh,
            };
            Mlp::new(spec, &mut Rng::new(seed)).unwrap()
        };
        let grid = GridSpec {
            side: 7,
            jitter_std: 0.1,
        };
        let cases = [(true, 3, 1), (true, 1, 2), (false, 1, 1), (false, 2, 2)];
        let cases = cases.into_iter().chain([(false, 6, 3), (false, 4, 5)]);
        for (on_grid, ds, da) in cases {
            let qs = vec![q(1, ds + da), q(2, ds + da), q(3, ds + da)];
            let (proposals, k) = if on_grid {
                (Proposals::Grid(grid), grid.points(da))
            } else {
                let samplers = (0..3).map(|i| sampler(10 + i, ds, da)).collect();
                let proposals = Proposals::Asvgd {
                    samplers,
                    particles: 5,
                };
                (proposals, 15)
            };
            let mut p = ArbiterPolicy::new(qs, vec![0.5, 0.5], ds, da, proposals).unwrap();
            let mut rng = Rng::new(8);
            let mut a = vec![0.0; da];
            for t in 0..10 {
                let obs: Vec<f32> = (0..ds).map(|i| (t + i) as f32 * 0.2 - 1.0).collect();
                let info = p.act(&obs, &mut rng, &mut a).unwrap();
                let (candidates, logw) = p.last_candidates();
                assert_eq!((candidates.len(), logw.len()), (k * da, k), "{ds} → {da}");
                assert_eq!(
                    a,
                    candidates[info.candidate * da..(info.candidate + 1) * da]
                );
                assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)), "{a:?}");
                assert!(p.allowed[info.candidate] && (1..=3).contains(&info.level));
            }
        }
        assert_eq!((grid.points(1), grid.points(2)), (7, 49));
        for da in [0, 3] {
            let err = ArbiterPolicy::new(vec![q(1, 2 + da)], vec![], 2, da, Proposals::Grid(grid))
                .unwrap_err();
            assert_eq!(err, PolicyError::GridDims(da));
        }
        assert_eq!(
            PolicyError::GridDims(3).to_string(),
            "the grid sampler runs with 1-d and 2-d actions, not 3-d ones; use the asvgd sampler"
        );
    }

    #[test]
    fn the_sum_composition_weighs_every_candidate_by_the_summed_q() {
        // ε = 0 lets the priority arbiter take only Q₁'s best candidate; the composition
        // ignores the masks and weighs each candidate by Q₁ + Q₂.
        let qs = vec![q(1, 4), q(2, 4)];
        let grid = Proposals::Grid(GridSpec::default());
        let mut sum = ArbiterPolicy::new(qs.clone(), vec![0.0], 2, 2, grid.clone())
            .unwrap()
            .with_combine(Combine::Sum);
        let mut prio = ArbiterPolicy::new(qs, vec![0.0], 2, 2, grid).unwrap();
        assert_eq!(sum.combine(), Combine::Sum);
        let mut a = [0.0; 2];
        let mut chosen = std::collections::HashSet::new();
        for t in 0..40u64 {
            let obs = [0.5, -1.0];
            let info = sum.act(&obs, &mut Rng::new(t), &mut a).unwrap();
            assert_eq!(info.level, 2);
            chosen.insert(info.candidate);
            let (_, logw) = sum.last_candidates();
            for (j, &w) in logw.iter().enumerate() {
                let expected = sum.q_values[0][j] + sum.q_values[1][j];
                assert!((w - expected).abs() < 1e-5, "{w} vs {expected}");
            }
            let info = prio.act(&obs, &mut Rng::new(t), &mut a).unwrap();
            let best = prio.q_values[0].iter().copied().fold(f32::MIN, f32::max);
            assert_eq!(prio.q_values[0][info.candidate], best);
        }
        // Random nets give Q-values of order 1: the composition spreads over many candidates.
        assert!(chosen.len() > 5, "{chosen:?}");
    }

    #[test]
    fn asvgd_policy_draws_squashed_candidates() {
        let (ds, da) = (6, 3);
        let sampler = |seed| {
            let spec = MlpSpec {
                input_dim: ds + da,
                hidden: vec![8],
                output_dim: da,
                activation: Activation::Relu,
            };
            Mlp::new(spec, &mut Rng::new(seed)).unwrap()
        };
        let mut p = ArbiterPolicy::new(
            vec![q(1, ds + da), q(2, ds + da)],
            vec![0.5],
            ds,
            da,
            Proposals::Asvgd {
                samplers: vec![sampler(5), sampler(6)],
                particles: 10,
            },
        )
        .unwrap();
        let mut rng = Rng::new(3);
        let mut a = [0.0; 3];
        let info = p.act(&[0.1; 6], &mut rng, &mut a).unwrap();
        assert!(a.iter().all(|x| x.abs() <= 1.0));
        assert!(info.candidate < 20 && info.level == 2);
    }

    /// A linear Q-net over `[s ‖ a]` (2-d state, 2-d action): `Q = c · a`.
    fn linear(c: [f32; 2]) -> Mlp {
        let spec = MlpSpec {
            input_dim: 4,
            hidden: vec![],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        Mlp::from_params(spec, vec![0.0, 0.0, c[0], c[1], 0.0]).unwrap()
    }

    /// On an unjittered 5 × 5 grid (coordinates −1, −0.5, 0, 0.5, 1), `Q₁ = a_x` with ε = 0.6
    /// keeps the columns `a_x ≥ 0.4`: 10 of 25 candidates. `Q₂ = a_y` with ε = 0.6 keeps the
    /// rows `a_y ≥ 0.4` of those: 4 of 25, at level 3. `Q₂ = −a_x` with ε = 0.1 instead keeps
    /// only `a_x = −1`, which Q₁ excluded: the state is at level 2 with Q₁'s 10 candidates.
    #[test]
    fn the_allowed_fraction_counts_the_candidates_inside_the_masks_above_the_level() {
        let grid = Proposals::Grid(GridSpec {
            side: 5,
            jitter_std: 0.0,
        });
        let act = |qs: Vec<Mlp>, eps: Vec<f32>| {
            let mut p = ArbiterPolicy::new(qs, eps, 2, 2, grid.clone()).unwrap();
            let mut a = [0.0f32; 2];
            let info = p.act(&[0.3, -0.7], &mut Rng::new(1), &mut a).unwrap();
            (info, a)
        };
        let (info, a) = act(
            vec![linear([1.0, 0.0]), linear([0.0, 1.0]), linear([1.0, 1.0])],
            vec![0.6, 0.6],
        );
        assert_eq!((info.level, info.allowed, info.candidates), (3, 4, 25));
        assert_eq!(info.allowed_fraction(), 0.16);
        assert!(a[0] >= 0.5 && a[1] >= 0.5, "{a:?} outside both masks");
        let (info, a) = act(
            vec![linear([1.0, 0.0]), linear([-1.0, 0.0]), linear([0.0, -1.0])],
            vec![0.6, 0.1],
        );
        assert_eq!((info.level, info.allowed), (2, 10));
        assert_eq!(info.allowed_fraction(), 0.4);
        assert!(a[0] >= 0.5, "{a:?} outside Q₁'s mask");
        // One level: no constraint, every candidate allowed.
        let (info, _) = act(vec![linear([1.0, 0.0])], vec![]);
        assert_eq!((info.level, info.allowed_fraction()), (1, 1.0));
        // The composition has no masks.
        let mut sum = ArbiterPolicy::new(
            vec![linear([1.0, 0.0]), linear([0.0, 1.0])],
            vec![0.0],
            2,
            2,
            grid.clone(),
        )
        .unwrap()
        .with_combine(Combine::Sum);
        let info = sum
            .act(&[0.0, 0.0], &mut Rng::new(1), &mut [0.0; 2])
            .unwrap();
        assert_eq!(info.allowed_fraction(), 1.0);
    }

    /// A constraint net `Q₁ = 0.4·a_x` whose rewards allow at most 0: everything above 0 is
    /// its error. Uncapped, its best is about 0.4 and ε = 0.5 keeps `0.4·a_x ≥ −0.1`, so the
    /// level-2 Q (which wants `a_x` small) never gets `a_x < −0.25`; capped at 0, the best is 0
    /// and every candidate (`0.4·a_x ≥ −0.4 > −0.5`) is allowed, and the agent goes left.
    #[test]
    fn a_ceiling_keeps_a_constraints_error_above_it_out_of_the_mask() {
        let build = || {
            ArbiterPolicy::new(
                vec![linear([0.4, 0.0]), linear([-5.0, 0.0])],
                vec![0.5],
                2,
                2,
                Proposals::Grid(GridSpec::default()),
            )
            .unwrap()
        };
        let left_share = |p: &mut ArbiterPolicy| {
            let mut rng = Rng::new(5);
            let mut a = [0.0f32; 2];
            let mut left = 0;
            for _ in 0..400 {
                p.act(&[0.0, 0.0], &mut rng, &mut a).unwrap();
                left += usize::from(a[0] < -0.3);
            }
            left as f64 / 400.0
        };
        assert_eq!(left_share(&mut build()), 0.0, "uncapped: the error's mask");
        let mut capped = build().with_ceilings(vec![0.0, f32::INFINITY]).unwrap();
        assert_eq!(capped.ceilings(), [0.0, f32::INFINITY]);
        assert!(
            left_share(&mut capped) > 0.9,
            "capped: every candidate allowed"
        );
        // A ceiling above every value changes nothing.
        let mut high = build().with_ceilings(vec![1.0, 1.0]).unwrap();
        assert_eq!(left_share(&mut high), 0.0);
        assert!(matches!(
            build().with_ceilings(vec![0.0]),
            Err(PolicyError::CeilingCount { levels: 2, got: 1 })
        ));
        assert!(matches!(
            build().with_ceilings(vec![f32::NAN, 0.0]),
            Err(PolicyError::BadCeiling(_))
        ));
    }
}
