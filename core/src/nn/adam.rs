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
}
