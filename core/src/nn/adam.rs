//! Adam (Kingma & Ba), written as PyTorch's `torch.optim.Adam` computes it so that the two
//! implementations can be compared step by step.

use serde::{Deserialize, Serialize};

/// Adam hyper-parameters (PyTorch defaults except the learning rate, which the caller sets).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    pub lr: f32,
    #[serde(default = "default_beta1")]
    pub beta1: f32,
    #[serde(default = "default_beta2")]
    pub beta2: f32,
    #[serde(default = "default_eps")]
    pub eps: f32,
}

fn default_beta1() -> f32 {
    0.9
}
fn default_beta2() -> f32 {
    0.999
}
fn default_eps() -> f32 {
    1e-8
}

impl AdamConfig {
    /// PyTorch's defaults with learning rate `lr`.
    pub fn with_lr(lr: f32) -> Self {
        Self {
            lr,
            beta1: default_beta1(),
            beta2: default_beta2(),
            eps: default_eps(),
        }
    }
}

/// Adam's moments and step count, exported for checkpoints so a restarted learner continues
/// with the same optimiser trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamState {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    pub t: u64,
}

/// Why an [`AdamState`] cannot be restored; nothing is changed when this is returned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdamStateError {
    #[error("adam {what} has {got} values, the parameters have {expected}")]
    Length {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("adam {what}[{index}] is {value}, not a valid moment (m finite, v finite and >= 0)")]
    BadValue {
        what: &'static str,
        index: usize,
        value: f32,
    },
}

/// Adam state for one flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    pub cfg: AdamConfig,
    m: Vec<f32>,
    v: Vec<f32>,
    t: u64,
}

impl Adam {
    pub fn new(cfg: AdamConfig, n_params: usize) -> Self {
        Self {
            cfg,
            m: vec![0.0; n_params],
            v: vec![0.0; n_params],
            t: 0,
        }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// A copy of the moments and step count (see [`restore`](Self::restore)).
    pub fn state(&self) -> AdamState {
        AdamState {
            m: self.m.clone(),
            v: self.v.clone(),
            t: self.t,
        }
    }

    /// Replaces the moments and step count with `state`, after checking that both moments have
    /// one value per parameter, `m` is finite and `v` finite and non-negative. The config
    /// (learning rate, betas) is kept.
    pub fn restore(&mut self, state: AdamState) -> Result<(), AdamStateError> {
        let n = self.m.len();
        for (what, vals) in [("m", &state.m), ("v", &state.v)] {
            if vals.len() != n {
                return Err(AdamStateError::Length {
                    what,
                    expected: n,
                    got: vals.len(),
                });
            }
            if let Some((index, &value)) = vals
                .iter()
                .enumerate()
                .find(|(_, x)| !x.is_finite() || (what == "v" && **x < 0.0))
            {
                return Err(AdamStateError::BadValue { what, index, value });
            }
        }
        self.m = state.m;
        self.v = state.v;
        self.t = state.t;
        Ok(())
    }

    /// One step: `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
    /// `θ ← θ − (lr/(1−β₁ᵗ))·m/(√v/√(1−β₂ᵗ) + eps)`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        debug_assert!(params.len() == self.m.len() && grads.len() == self.m.len());
        self.t += 1;
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.cfg;
        let bc1 = 1.0 - (beta1 as f64).powi(self.t.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - (beta2 as f64).powi(self.t.min(i32::MAX as u64) as i32);
        let step = (lr as f64 / bc1) as f32;
        let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            *m = beta1 * *m + (1.0 - beta1) * g;
            *v = beta2 * *v + (1.0 - beta2) * g * g;
            *p -= step * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two steps on θ = [1, −2] with g₁ = [0.5, −1], g₂ = [−0.2, 0.4], lr = 0.1, computed by hand:
    /// step 1: m = 0.1g, v = 0.001g², m̂ = g, v̂ = g², θ −= 0.1·g/(|g| + 1e-8) → θ = [0.9, −1.9].
    /// step 2 (element 0): m = 0.09·0.5 + 0.1·(−0.2) = 0.025, v = 0.999·0.00025 + 0.001·0.04
    /// = 0.00028975; m̂ = 0.025/0.19, v̂ = 0.00028975/0.001999;
    /// θ = 0.9 − 0.1·m̂/(√v̂ + 1e-8).
    #[test]
    fn adam_matches_hand_computed_steps() {
        let mut p = vec![1.0f32, -2.0];
        let mut adam = Adam::new(AdamConfig::with_lr(0.1), 2);
        adam.step(&mut p, &[0.5, -1.0]);
        assert!(
            (p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6,
            "{p:?}"
        );
        adam.step(&mut p, &[-0.2, 0.4]);
        let hand = |g1: f64, g2: f64, p1: f64| {
            let m = 0.9 * 0.1 * g1 + 0.1 * g2;
            let v = 0.999 * 0.001 * g1 * g1 + 0.001 * g2 * g2;
            let mh = m / (1.0 - 0.81);
            let vh = v / (1.0 - 0.999f64 * 0.999);
            p1 - 0.1 * mh / (vh.sqrt() + 1e-8)
        };
        assert!(
            (p[0] as f64 - hand(0.5, -0.2, 0.9)).abs() < 1e-6,
            "{}",
            p[0]
        );
        assert!(
            (p[1] as f64 - hand(-1.0, 0.4, -1.9)).abs() < 1e-6,
            "{}",
            p[1]
        );
        assert_eq!(adam.steps(), 2);
    }

    /// Saving after two steps and restoring into a fresh optimiser gives bit-identical third and
    /// fourth steps; bad states are refused and leave the optimiser unchanged.
    #[test]
    fn state_round_trip_continues_identically_and_bad_states_are_refused() {
        let grads = [
            [0.5f32, -1.0, 0.3],
            [-0.2, 0.4, 0.1],
            [0.7, 0.0, -0.9],
            [0.1, 0.2, 0.3],
        ];
        let mut p = vec![1.0f32, -2.0, 0.5];
        let mut a = Adam::new(AdamConfig::with_lr(0.01), 3);
        a.step(&mut p, &grads[0]);
        a.step(&mut p, &grads[1]);
        let mut b = Adam::new(AdamConfig::with_lr(0.01), 3);
        b.restore(a.state()).unwrap();
        assert_eq!(a, b);
        let mut q = p.clone();
        for g in &grads[2..] {
            a.step(&mut p, g);
            b.step(&mut q, g);
        }
        assert_eq!(
            p.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            q.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(b.steps(), 4);

        let fresh = Adam::new(AdamConfig::with_lr(0.01), 3);
        let mut c = fresh.clone();
        let mut short = a.state();
        short.v.pop();
        let err = c.restore(short).unwrap_err();
        assert!(err.to_string().contains("v has 2 values"), "{err}");
        let mut nan = a.state();
        nan.m[1] = f32::NAN;
        assert!(matches!(
            c.restore(nan),
            Err(AdamStateError::BadValue {
                what: "m",
                index: 1,
                ..
            })
        ));
        let mut neg = a.state();
        neg.v[2] = -1.0;
        assert!(matches!(
            c.restore(neg),
            Err(AdamStateError::BadValue {
                what: "v",
                index: 2,
                ..
            })
        ));
        assert_eq!(c, fresh);
    }
}
