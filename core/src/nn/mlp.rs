//! A plain f32 multi-layer perceptron with hand-written backward passes.
//!
//! Layout: layer `l` maps `fan_in → fan_out` with `W_l` stored row-major `fan_in × fan_out`
//! followed by the bias `b_l`; all layers live in one flat parameter vector so that Adam,
//! polyak averaging, checksums and the weights format treat a net as one slice. Rows of a batch
//! are row-major too: `y = act(x·W + b)` is one sgemm per layer.
//!
//! Two passes no autograd framework is needed for:
//! - `backward` gives parameter gradients and/or the input gradient (∂Q/∂a for ASVGD, the
//!   vector–Jacobian product of the sampler net);
//! - the *split first layer* (`state_part` + `action_part` + `forward_split`): for `Q(s, a)` on
//!   `[s‖a]` over K candidates shared by many states, `x·W₀ = s·W₀[s-rows] + a·W₀[a-rows]`, so the
//!   per-action part is computed once per update and the per-state part once per state.

use super::gemm::{Epilogue, dense_with, gemm_nn, gemm_nt, gemm_tn, row_times};
use super::tanh::{tanh_inplace, tanh_of_sums};
use crate::Rng;
use serde::{Deserialize, Serialize};

/// Hidden-layer non-linearity (the output layer is always linear).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Tanh,
    Relu,
}

impl Activation {
    /// The name used in configs and in the weights header.
    pub fn name(self) -> &'static str {
        match self {
            Activation::Tanh => "tanh",
            Activation::Relu => "relu",
        }
    }

    fn apply(self, xs: &mut [f32]) {
        match self {
            Activation::Tanh => tanh_inplace(xs),
            Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
        }
    }

    /// `delta ⊙= act'(z)`, written through the activation's output `h = act(z)`.
    fn backprop(self, h: &[f32], delta: &mut [f32]) {
        match self {
            Activation::Tanh => delta
                .iter_mut()
                .zip(h)
                .for_each(|(d, &h)| *d *= 1.0 - h * h),
            Activation::Relu => delta
                .iter_mut()
                .zip(h)
                .for_each(|(d, &h)| *d = if h > 0.0 { *d } else { 0.0 }),
        }
    }
}

/// Shape of a net: `input_dim → hidden[0] → … → output_dim`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpSpec {
    pub input_dim: usize,
    pub hidden: Vec<usize>,
    pub output_dim: usize,
    pub activation: Activation,
}

/// Errors building a net from a spec or from outside parameters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MlpError {
    #[error("layer widths must be positive, got {0:?}")]
    ZeroWidth(Vec<usize>),
    #[error("net has {expected} parameters but {got} were given")]
    ParamCount { expected: usize, got: usize },
    #[error("parameter {index} is not finite ({value})")]
    NonFinite { index: usize, value: f32 },
}

impl MlpSpec {
    /// `[input_dim, hidden…, output_dim]`.
    pub fn widths(&self) -> Vec<usize> {
        let mut w = Vec::with_capacity(self.hidden.len() + 2);
        w.push(self.input_dim);
        w.extend(&self.hidden);
        w.push(self.output_dim);
        w
    }

    /// Total number of weights and biases.
    pub fn param_count(&self) -> usize {
        self.widths().windows(2).map(|p| p[0] * p[1] + p[1]).sum()
    }

    /// Multiply-adds of one forward row (for FLOP accounting: ×2 for FLOPs).
    pub fn macs_per_row(&self) -> usize {
        self.widths().windows(2).map(|p| p[0] * p[1]).sum()
    }

    fn validate(&self) -> Result<(), MlpError> {
        let w = self.widths();
        if w.contains(&0) {
            return Err(MlpError::ZeroWidth(w));
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Layer {
    fan_in: usize,
    fan_out: usize,
    w: usize,
    b: usize,
}

/// A net: its spec and one flat parameter vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    spec: MlpSpec,
    layers: Vec<Layer>,
    params: Vec<f32>,
}

/// Per-thread buffers for forward and backward passes, grown on first use and then reused, so
/// that the hot update allocates nothing.
#[derive(Debug, Default, Clone)]
pub struct MlpCache {
    /// Output of every layer (post-activation for hidden layers); the last is the net output.
    acts: Vec<Vec<f32>>,
    delta: [Vec<f32>; 2],
}

fn grow(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    &mut buf[..len]
}

impl MlpCache {
    /// A cache sized for `rows` rows of `mlp` (it still grows if later asked for more).
    pub fn new(mlp: &Mlp, rows: usize) -> Self {
        let mut c = Self::default();
        c.reserve(mlp, rows);
        c
    }

    fn reserve(&mut self, mlp: &Mlp, rows: usize) {
        if self.acts.len() != mlp.layers.len() {
            self.acts = vec![Vec::new(); mlp.layers.len()];
        }
        let widest = mlp
            .layers
            .iter()
            .map(|l| l.fan_in.max(l.fan_out))
            .max()
            .unwrap_or(0);
        for (a, l) in self.acts.iter_mut().zip(&mlp.layers) {
            grow(a, rows * l.fan_out);
        }
        for d in &mut self.delta {
            grow(d, rows * widest);
        }
    }

    /// Output of the last forward pass (`rows × output_dim`).
    pub fn output(&self, rows: usize, output_dim: usize) -> &[f32] {
        &self.acts[self.acts.len() - 1][..rows * output_dim]
    }
}

impl Mlp {
    /// A net with PyTorch's default `nn.Linear` initialisation: weights and biases uniform in
    /// `±1/√fan_in`.
    pub fn new(spec: MlpSpec, rng: &mut Rng) -> Result<Self, MlpError> {
        let mut net = Self::zeros(spec)?;
        for l in net.layers.clone() {
            let bound = 1.0 / (l.fan_in as f32).sqrt();
            for p in &mut net.params[l.w..l.b + l.fan_out] {
                *p = rng.uniform_range(-bound, bound);
            }
        }
        Ok(net)
    }

    /// A net with the given parameters (checked for count and finiteness).
    pub fn from_params(spec: MlpSpec, params: Vec<f32>) -> Result<Self, MlpError> {
        let (layers, count) = Self::layout(&spec)?;
        if params.len() != count {
            return Err(MlpError::ParamCount {
                expected: count,
                got: params.len(),
            });
        }
        // Branch-free over the whole vector first (it vectorises); find the index only on failure.
        if !params.iter().fold(true, |ok, p| ok & p.is_finite()) {
            let (index, &value) = params
                .iter()
                .enumerate()
                .find(|(_, p)| !p.is_finite())
                .expect("a non-finite parameter");
            return Err(MlpError::NonFinite { index, value });
        }
        Ok(Self {
            spec,
            layers,
            params,
        })
    }

    fn zeros(spec: MlpSpec) -> Result<Self, MlpError> {
        let (layers, count) = Self::layout(&spec)?;
        Ok(Self {
            spec,
            layers,
            params: vec![0.0; count],
        })
    }

    /// Where each layer's weights and bias sit in the flat parameter vector, and its length.
    fn layout(spec: &MlpSpec) -> Result<(Vec<Layer>, usize), MlpError> {
        spec.validate()?;
        let mut layers = Vec::new();
        let mut off = 0;
        for p in spec.widths().windows(2) {
            let (fan_in, fan_out) = (p[0], p[1]);
            layers.push(Layer {
                fan_in,
                fan_out,
                w: off,
                b: off + fan_in * fan_out,
            });
            off += fan_in * fan_out + fan_out;
        }
        Ok((layers, off))
    }

    pub fn spec(&self) -> &MlpSpec {
        &self.spec
    }
    pub fn input_dim(&self) -> usize {
        self.spec.input_dim
    }
    pub fn output_dim(&self) -> usize {
        self.spec.output_dim
    }
    pub fn params(&self) -> &[f32] {
        &self.params
    }
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }
    /// Width of the first hidden layer (or the output if there is none).
    pub fn first_width(&self) -> usize {
        self.layers[0].fan_out
    }

    /// Index and value of the first non-finite parameter, if any.
    pub fn first_non_finite(&self) -> Option<(usize, f32)> {
        self.params
            .iter()
            .copied()
            .enumerate()
            .find(|(_, p)| !p.is_finite())
    }

    /// Hard target update `θ' ← θ`.
    pub fn copy_from(&mut self, src: &Mlp) {
        debug_assert_eq!(self.spec, src.spec);
        self.params.copy_from_slice(&src.params);
    }

    /// Polyak target update `θ' ← τθ + (1−τ)θ'`.
    pub fn polyak_from(&mut self, src: &Mlp, tau: f32) {
        debug_assert_eq!(self.spec, src.spec);
        for (t, &s) in self.params.iter_mut().zip(&src.params) {
            *t += tau * (s - *t);
        }
    }

    /// Number of dense layers (hidden layers + the output layer).
    pub fn layer_count(&self) -> usize {
        self.layers.len()
    }

    /// Layer `l`'s weights (`fan_in × fan_out`, row-major: `y = x·W + b`) and bias
    /// (`fan_out`), as slices of the flat parameter vector.
    pub fn layer_params(&self, l: usize) -> (&[f32], &[f32]) {
        self.layer(l)
    }

    fn layer(&self, l: usize) -> (&[f32], &[f32]) {
        let ly = self.layers[l];
        (
            &self.params[ly.w..ly.b],
            &self.params[ly.b..ly.b + ly.fan_out],
        )
    }

    /// Forward pass over `rows` rows of `x` (`rows × input_dim`); returns `rows × output_dim`.
    /// The cache keeps every activation for a following `backward`.
    pub fn forward<'c>(&self, x: &[f32], rows: usize, cache: &'c mut MlpCache) -> &'c [f32] {
        debug_assert_eq!(x.len(), rows * self.spec.input_dim);
        cache.reserve(self, rows);
        let out = &mut cache.acts[0][..rows * self.layers[0].fan_out];
        self.dense_layer(0, rows, x, out);
        self.finish_forward(rows, cache)
    }

    /// Layer `l` over `rows` rows of `input`, its activation included if it is a hidden layer
    /// (`tanh` inside the dense kernel, before its outputs are stored).
    fn dense_layer(&self, l: usize, rows: usize, input: &[f32], out: &mut [f32]) {
        let ly = self.layers[l];
        let (w, b) = self.layer(l);
        let hidden = l + 1 < self.layers.len();
        let then = match self.spec.activation {
            Activation::Tanh if hidden => Epilogue::Tanh,
            _ => Epilogue::Linear,
        };
        dense_with(rows, ly.fan_in, ly.fan_out, input, w, b, out, then);
        if hidden && then == Epilogue::Linear {
            self.spec.activation.apply(out);
        }
    }

    /// Runs the layers after the first, whose activations are already in `acts[0]`.
    fn finish_forward<'c>(&self, rows: usize, cache: &'c mut MlpCache) -> &'c [f32] {
        let n = self.layers.len();
        for l in 1..n {
            let ly = self.layers[l];
            let (done, rest) = cache.acts.split_at_mut(l);
            let input = &done[l - 1][..rows * ly.fan_in];
            let out = &mut rest[0][..rows * ly.fan_out];
            self.dense_layer(l, rows, input, out);
        }
        &cache.acts[n - 1][..rows * self.spec.output_dim]
    }

    /// Per-state part of the first layer for an input `[s‖a]`: `out = s·W₀[..s_dim] + b₀`.
    pub fn state_part(&self, state: &[f32], out: &mut [f32]) {
        let l0 = self.layers[0];
        let s_dim = state.len();
        debug_assert!(s_dim <= l0.fan_in && out.len() == l0.fan_out);
        let (w, b) = self.layer(0);
        out.copy_from_slice(b);
        row_times(state, w, out);
    }

    /// Per-action part of the first layer for `k` candidates `actions` (`k × a_dim`, the last
    /// `a_dim` inputs): `out = A·W₀[s_dim..]` (`k × width`).
    pub fn action_part(&self, actions: &[f32], k: usize, out: &mut [f32]) {
        let l0 = self.layers[0];
        let a_dim = actions.len() / k.max(1);
        debug_assert!(a_dim <= l0.fan_in && out.len() >= k * l0.fan_out);
        let (w, _) = self.layer(0);
        let w_a = &w[(l0.fan_in - a_dim) * l0.fan_out..];
        gemm_nn(
            k,
            a_dim,
            l0.fan_out,
            actions,
            w_a,
            0.0,
            &mut out[..k * l0.fan_out],
        );
    }

    /// Forward pass for rows whose first-layer pre-activation is `state_part + action_part[r]`
    /// with `r` running over `rows` (indices into `action_part`), or over all its rows.
    pub fn forward_split<'c>(
        &self,
        state_part: &[f32],
        action_part: &[f32],
        rows: Option<&[usize]>,
        cache: &'c mut MlpCache,
    ) -> &'c [f32] {
        let h = self.layers[0].fan_out;
        let n = rows.map_or(action_part.len() / h, <[usize]>::len);
        cache.reserve(self, n);
        let pre = &mut cache.acts[0][..n * h];
        let hidden = self.layers.len() > 1;
        let row = |i: usize| {
            let r = rows.map_or(i, |idx| idx[i]);
            &action_part[r * h..(r + 1) * h]
        };
        if hidden && self.spec.activation == Activation::Tanh {
            // The sums and their `tanh` in one pass.
            tanh_of_sums(&state_part[..h], row, pre);
            return self.finish_forward(n, cache);
        }
        // The sums, then the activation, a few rows at a time while they are in L1.
        const ROWS: usize = 16;
        for (c, block) in pre.chunks_mut(ROWS * h).enumerate() {
            for (i, dst) in block.chunks_exact_mut(h).enumerate() {
                for ((d, &a), &s) in dst.iter_mut().zip(row(c * ROWS + i)).zip(state_part) {
                    *d = a + s;
                }
            }
            if hidden {
                self.spec.activation.apply(block);
            }
        }
        self.finish_forward(n, cache)
    }

    /// Backward pass after `forward(x, rows, cache)`, for the output cotangent `d_out`
    /// (`rows × output_dim`). Writes (overwrites) parameter gradients into `grads` and the input
    /// gradient (`rows × input_dim`) into `d_input`, each only if asked for.
    pub fn backward(
        &self,
        x: &[f32],
        rows: usize,
        cache: &mut MlpCache,
        d_out: &[f32],
        mut grads: Option<&mut [f32]>,
        d_input: Option<&mut [f32]>,
    ) {
        let n = self.layers.len();
        debug_assert_eq!(d_out.len(), rows * self.spec.output_dim);
        let MlpCache { acts, delta } = cache;
        let [d0, d1] = delta;
        // `cur` holds ∂ly/∂z_l (pre-activation gradient of layer l); it starts as d_out.
        let mut cur_is_d_out = true;
        let mut cur_buf = 0usize;
        let mut d_input = d_input;
        for l in (0..n).rev() {
            let ly = self.layers[l];
            let (cur, next): (&[f32], &mut Vec<f32>) = if cur_is_d_out {
                (d_out, &mut *d0)
            } else if cur_buf == 0 {
                (&d0[..rows * ly.fan_out], &mut *d1)
            } else {
                (&d1[..rows * ly.fan_out], &mut *d0)
            };
            let input: &[f32] = if l == 0 {
                x
            } else {
                &acts[l - 1][..rows * ly.fan_in]
            };
            if let Some(g) = grads.as_deref_mut() {
                let (gw, gb) = g[ly.w..ly.b + ly.fan_out].split_at_mut(ly.fan_in * ly.fan_out);
                gemm_tn(ly.fan_in, rows, ly.fan_out, input, cur, 0.0, gw);
                gb.fill(0.0);
                for row in cur.chunks_exact(ly.fan_out) {
                    gb.iter_mut().zip(row).for_each(|(b, &d)| *b += d);
                }
            }
            let w = &self.params[ly.w..ly.b];
            if l > 0 {
                let prev = grow(next, rows * ly.fan_in);
                gemm_nt(rows, ly.fan_out, ly.fan_in, cur, w, 0.0, prev);
                self.spec
                    .activation
                    .backprop(&acts[l - 1][..rows * ly.fan_in], prev);
                cur_buf = if cur_is_d_out { 0 } else { 1 - cur_buf };
                cur_is_d_out = false;
            } else if let Some(di) = d_input.as_deref_mut() {
                gemm_nt(
                    rows,
                    ly.fan_out,
                    ly.fan_in,
                    cur,
                    w,
                    0.0,
                    &mut di[..rows * ly.fan_in],
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net(act: Activation, seed: u64) -> Mlp {
        let spec = MlpSpec {
            input_dim: 4,
            hidden: vec![7, 5],
            output_dim: 3,
            activation: act,
        };
        Mlp::new(spec, &mut Rng::new(seed)).unwrap()
    }

    /// Float64 reference forward pass, written independently of the sgemm path.
    fn forward_f64(net: &Mlp, x: &[f64], params: &[f64]) -> Vec<f64> {
        let mut cur = x.to_vec();
        for (l, ly) in net.layers.iter().enumerate() {
            let mut out = vec![0.0; ly.fan_out];
            for (o, out_o) in out.iter_mut().enumerate() {
                let mut z = params[ly.b + o];
                for (i, &xi) in cur.iter().enumerate() {
                    z += xi * params[ly.w + i * ly.fan_out + o];
                }
                *out_o = if l + 1 < net.layers.len() {
                    match net.spec.activation {
                        Activation::Tanh => z.tanh(),
                        Activation::Relu => z.max(0.0),
                    }
                } else {
                    z
                };
            }
            cur = out;
        }
        cur
    }

    /// Loss ly = Σ_r Σ_o c[r,o]·y[r,o], so ∂ly/∂y = c and ∂ly/∂θ is the VJP `backward` computes;
    /// compared with central differences of the float64 reference (h = 1e-6).
    fn check_grads(act: Activation) {
        let net = net(act, 11);
        let rows = 6;
        let mut rng = Rng::new(3);
        let mut x = vec![0.0f32; rows * 4];
        rng.fill_normal(&mut x);
        let mut c = vec![0.0f32; rows * 3];
        rng.fill_normal(&mut c);
        let mut cache = MlpCache::new(&net, rows);
        let y = net.forward(&x, rows, &mut cache).to_vec();
        let mut grads = vec![0.0f32; net.params().len()];
        let mut dx = vec![0.0f32; rows * 4];
        net.backward(&x, rows, &mut cache, &c, Some(&mut grads), Some(&mut dx));

        let p64: Vec<f64> = net.params().iter().map(|&p| p as f64).collect();
        let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        let loss = |p: &[f64], x: &[f64]| -> f64 {
            (0..rows)
                .map(|r| {
                    let y = forward_f64(&net, &x[r * 4..r * 4 + 4], p);
                    y.iter()
                        .zip(&c[r * 3..r * 3 + 3])
                        .map(|(a, &b)| a * b as f64)
                        .sum::<f64>()
                })
                .sum()
        };
        // Forward agrees with the float64 reference.
        for r in 0..rows {
            let y64 = forward_f64(&net, &x64[r * 4..r * 4 + 4], &p64);
            for o in 0..3 {
                assert!(
                    (y[r * 3 + o] as f64 - y64[o]).abs() < 1e-5,
                    "forward mismatch"
                );
            }
        }
        let h = 1e-6;
        let scale = |g: f64| 1e-3 * (1.0 + g.abs());
        for (i, &g) in grads.iter().enumerate() {
            let (mut pp, mut pm) = (p64.clone(), p64.clone());
            pp[i] += h;
            pm[i] -= h;
            let fd = (loss(&pp, &x64) - loss(&pm, &x64)) / (2.0 * h);
            assert!(
                (fd - g as f64).abs() < scale(fd),
                "{act:?} param {i}: fd {fd} vs {g}"
            );
        }
        for (i, &g) in dx.iter().enumerate() {
            let (mut xp, mut xm) = (x64.clone(), x64.clone());
            xp[i] += h;
            xm[i] -= h;
            let fd = (loss(&p64, &xp) - loss(&p64, &xm)) / (2.0 * h);
            assert!(
                (fd - g as f64).abs() < scale(fd),
                "{act:?} input {i}: fd {fd} vs {g}"
            );
        }
    }

    #[test]
    fn tanh_gradients_match_finite_differences() {
        check_grads(Activation::Tanh);
    }

    #[test]
    fn relu_gradients_match_finite_differences() {
        check_grads(Activation::Relu);
    }

    #[test]
    fn split_first_layer_equals_plain_forward() {
        let spec = MlpSpec {
            input_dim: 5,
            hidden: vec![8, 8],
            output_dim: 1,
            activation: Activation::Tanh,
        };
        let net = Mlp::new(spec, &mut Rng::new(1)).unwrap();
        let mut rng = Rng::new(2);
        let (k, s_dim) = (13, 3);
        let mut s = vec![0.0f32; s_dim];
        let mut a = vec![0.0f32; k * 2];
        rng.fill_normal(&mut s);
        rng.fill_normal(&mut a);
        let x: Vec<f32> = (0..k)
            .flat_map(|r| s.iter().chain(&a[r * 2..r * 2 + 2]).copied())
            .collect();
        let mut cache = MlpCache::new(&net, k);
        let plain = net.forward(&x, k, &mut cache).to_vec();
        let mut sp = vec![0.0; 8];
        let mut ap = vec![0.0; k * 8];
        net.state_part(&s, &mut sp);
        net.action_part(&a, k, &mut ap);
        let split = net.forward_split(&sp, &ap, None, &mut cache).to_vec();
        let idx = [4usize, 0, 12];
        let gathered = net.forward_split(&sp, &ap, Some(&idx), &mut cache).to_vec();
        for (p, q) in plain.iter().zip(&split) {
            assert!((p - q).abs() < 1e-5);
        }
        for (j, &r) in idx.iter().enumerate() {
            assert!((plain[r] - gathered[j]).abs() < 1e-5);
        }
    }

    #[test]
    fn pytorch_init_bounds_and_determinism() {
        let a = net(Activation::Tanh, 5);
        let b = net(Activation::Tanh, 5);
        assert_eq!(a, b);
        let l0 = a.layers[0];
        assert!(
            a.params()[l0.w..l0.b + l0.fan_out]
                .iter()
                .all(|p| p.abs() <= 0.5)
        );
        assert_ne!(a, net(Activation::Tanh, 6));
        let bad = Mlp::from_params(a.spec().clone(), vec![0.0; 3]);
        assert!(matches!(bad, Err(MlpError::ParamCount { .. })));
    }
}
