//! A small multilayer perceptron in f32 with Adam, for the baselines' learned parts
//! (LazyDAgger's safety classifier, RND's target and predictor).
//!
//! Layers are `nn.Linear` with ReLU between them and no activation after the last (the
//! classifier applies its sigmoid in the loss, as `BCEWithLogits`, which equals PyTorch's
//! `Sigmoid` + `BCELoss` of the original but is stable for large logits). Initialisation is
//! PyTorch's default for `nn.Linear` (weights and biases uniform in `+-1/sqrt(fan_in)`), drawn
//! from the engine's seeded [`Rng`] in layer order (weights row by row, then biases), so a seed
//! gives the same network on every machine. Matrix products are faer's on one thread
//! (`Par::Seq`): the result is the same bits on every run.

use faer::{Accum, MatMut, MatRef, Par};

use crate::synthetic::Rng;

/// One dense layer: `y = x W^T + b`, `W` is `[out][in]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    /// Inputs.
    pub inputs: usize,
    /// Outputs.
    pub outputs: usize,
    /// `[outputs][inputs]`.
    pub weight: Vec<f32>,
    /// `[outputs]`.
    pub bias: Vec<f32>,
}

/// A ReLU MLP (no activation on the output layer).
#[derive(Clone, PartialEq)]
pub struct Mlp {
    /// The layers, input first.
    pub layers: Vec<Linear>,
}

impl std::fmt::Debug for Mlp {
    /// Layer widths and parameter count, not the weights (a monitor's `Debug` stays short).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let params: usize = self
            .layers
            .iter()
            .map(|l| l.weight.len() + l.bias.len())
            .sum();
        f.debug_struct("Mlp")
            .field("sizes", &self.sizes())
            .field("parameters", &params)
            .finish()
    }
}

/// Forward activations of a batch, kept for the backward pass.
#[derive(Debug, Default)]
pub struct Trace {
    /// `acts[0]` is the input, `acts[l + 1]` the output of layer `l` (after ReLU for hidden
    /// layers); each `[n][width]`.
    acts: Vec<Vec<f32>>,
}

impl Trace {
    /// The network's output `[n][out]`.
    pub fn output(&self) -> &[f32] {
        self.acts.last().map(|v| v.as_slice()).unwrap_or(&[])
    }
}

fn matmul(dst: MatMut<'_, f32>, lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) {
    faer::linalg::matmul::matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
}

impl Mlp {
    /// A network of layer widths `sizes` (`[in, hidden.., out]`, at least two) with PyTorch's
    /// default initialisation from `rng`.
    pub fn new(sizes: &[usize], rng: &mut Rng) -> Self {
        assert!(
            sizes.len() >= 2,
            "an MLP needs an input and an output width"
        );
        let layers = sizes
            .windows(2)
            .map(|w| {
                let (i, o) = (w[0], w[1]);
                let bound = 1.0 / (i as f32).sqrt();
                let weight = (0..i * o).map(|_| rng.symmetric() * bound).collect();
                let bias = (0..o).map(|_| rng.symmetric() * bound).collect();
                Linear {
                    inputs: i,
                    outputs: o,
                    weight,
                    bias,
                }
            })
            .collect();
        Self { layers }
    }

    /// Input width.
    pub fn inputs(&self) -> usize {
        self.layers[0].inputs
    }

    /// Output width.
    pub fn outputs(&self) -> usize {
        self.layers.last().expect("at least one layer").outputs
    }

    /// Layer widths `[in, hidden.., out]`.
    pub fn sizes(&self) -> Vec<usize> {
        let mut s = vec![self.inputs()];
        s.extend(self.layers.iter().map(|l| l.outputs));
        s
    }

    /// Forward pass of `n` rows `x` (`[n][in]`) into `trace`.
    pub fn forward(&self, x: &[f32], n: usize, trace: &mut Trace) {
        self.forward_with(x, n, None, trace);
    }

    /// Forward pass of `n` rows `x`, standardised by `input` first (when given).
    pub fn forward_with(
        &self,
        x: &[f32],
        n: usize,
        input: Option<&Standardizer>,
        trace: &mut Trace,
    ) {
        debug_assert_eq!(x.len(), n * self.inputs());
        trace.acts.resize_with(self.layers.len() + 1, Vec::new);
        trace.acts[0].clear();
        match input {
            None => trace.acts[0].extend_from_slice(x),
            Some(s) => {
                trace.acts[0].resize(x.len(), 0.0);
                s.apply(x, &mut trace.acts[0]);
            }
        }
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let (head, tail) = trace.acts.split_at_mut(l + 1);
            let input = &head[l];
            let out = &mut tail[0];
            out.clear();
            out.resize(n * layer.outputs, 0.0);
            matmul(
                MatMut::from_row_major_slice_mut(out, n, layer.outputs),
                MatRef::from_row_major_slice(input, n, layer.inputs),
                MatRef::from_row_major_slice(&layer.weight, layer.outputs, layer.inputs)
                    .transpose(),
            );
            for row in out.chunks_exact_mut(layer.outputs) {
                for (y, b) in row.iter_mut().zip(&layer.bias) {
                    *y += b;
                    if l < last && *y < 0.0 {
                        *y = 0.0;
                    }
                }
            }
        }
    }

    /// The output for one input row, `[out]`.
    pub fn predict(&self, x: &[f32], trace: &mut Trace) -> Vec<f32> {
        self.forward(x, 1, trace);
        trace.output().to_vec()
    }

    /// Backward pass: given `d loss / d output` (`[n][out]`) of the batch in `trace`, the
    /// gradients of every weight and bias, in the layout of [`Grads`] (per layer, as [`Mlp::layers`]).
    pub fn backward(&self, trace: &Trace, grad_out: &[f32], n: usize, grads: &mut Grads) {
        grads.resize_for(self);
        let mut delta = grad_out.to_vec();
        let mut next = Vec::new();
        for l in (0..self.layers.len()).rev() {
            let layer = &self.layers[l];
            let input = &trace.acts[l];
            // dW = delta^T x, db = column sums of delta.
            matmul(
                MatMut::from_row_major_slice_mut(&mut grads.weight[l], layer.outputs, layer.inputs),
                MatRef::from_row_major_slice(&delta, n, layer.outputs).transpose(),
                MatRef::from_row_major_slice(input, n, layer.inputs),
            );
            let db = &mut grads.bias[l];
            db.iter_mut().for_each(|v| *v = 0.0);
            for row in delta.chunks_exact(layer.outputs) {
                for (g, d) in db.iter_mut().zip(row) {
                    *g += d;
                }
            }
            if l == 0 {
                break;
            }
            // d input = delta W, through the ReLU of the layer below.
            next.clear();
            next.resize(n * layer.inputs, 0.0);
            matmul(
                MatMut::from_row_major_slice_mut(&mut next, n, layer.inputs),
                MatRef::from_row_major_slice(&delta, n, layer.outputs),
                MatRef::from_row_major_slice(&layer.weight, layer.outputs, layer.inputs),
            );
            for (g, a) in next.iter_mut().zip(input) {
                if *a <= 0.0 {
                    *g = 0.0;
                }
            }
            std::mem::swap(&mut delta, &mut next);
        }
    }

    /// Whether every parameter is finite.
    pub fn is_finite(&self) -> bool {
        self.layers
            .iter()
            .all(|l| l.weight.iter().chain(&l.bias).all(|v| v.is_finite()))
    }
}

/// Per-dimension standardisation of a network's input, `(x - mean) / std`, optionally
/// clipped to `[-clip, clip]` (RND's observation normalisation); statistics from the training
/// rows (population standard deviation; a dimension that does not vary gets `std = 1`).
#[derive(Debug, Clone, PartialEq)]
pub struct Standardizer {
    /// Per-dimension mean.
    pub mean: Vec<f32>,
    /// Per-dimension standard deviation (> 0).
    pub std: Vec<f32>,
    /// Clip bound after standardising.
    pub clip: Option<f32>,
}

impl Standardizer {
    /// Statistics of the rows of `x` (`[n][width]`), accumulated in f64.
    pub fn fit(x: &[f32], width: usize, clip: Option<f32>) -> Self {
        let n = (x.len() / width).max(1) as f64;
        let mut sum = vec![0.0f64; width];
        for row in x.chunks_exact(width) {
            for (s, v) in sum.iter_mut().zip(row) {
                *s += *v as f64;
            }
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let mut var = vec![0.0f64; width];
        for row in x.chunks_exact(width) {
            for ((q, v), m) in var.iter_mut().zip(row).zip(&mean) {
                let d = *v as f64 - m;
                *q += d * d;
            }
        }
        let std = var
            .iter()
            .map(|q| {
                let s = (q / n).sqrt() as f32;
                if s > 1e-6 {
                    s
                } else {
                    1.0
                }
            })
            .collect();
        Self {
            mean: mean.iter().map(|m| *m as f32).collect(),
            std,
            clip,
        }
    }

    /// Standardises `x` (any number of rows) into `out` (same length).
    pub fn apply(&self, x: &[f32], out: &mut [f32]) {
        let w = self.mean.len();
        for (orow, row) in out.chunks_exact_mut(w).zip(x.chunks_exact(w)) {
            for (((o, v), m), s) in orow.iter_mut().zip(row).zip(&self.mean).zip(&self.std) {
                let z = (v - m) / s;
                *o = match self.clip {
                    Some(c) => z.clamp(-c, c),
                    None => z,
                };
            }
        }
    }
}

/// Gradients (or Adam moments) shaped like an [`Mlp`]'s parameters.
#[derive(Debug, Clone, Default)]
pub struct Grads {
    /// Per layer, `[out][in]`.
    pub weight: Vec<Vec<f32>>,
    /// Per layer, `[out]`.
    pub bias: Vec<Vec<f32>>,
}

impl Grads {
    fn resize_for(&mut self, mlp: &Mlp) {
        self.weight.resize_with(mlp.layers.len(), Vec::new);
        self.bias.resize_with(mlp.layers.len(), Vec::new);
        for (l, layer) in mlp.layers.iter().enumerate() {
            self.weight[l].resize(layer.inputs * layer.outputs, 0.0);
            self.bias[l].resize(layer.outputs, 0.0);
        }
    }
}

/// Adam (PyTorch's `torch.optim.Adam` defaults: betas 0.9, 0.999, eps 1e-8, no weight decay).
#[derive(Debug, Clone)]
pub struct Adam {
    lr: f32,
    step: i32,
    m: Grads,
    v: Grads,
}

impl Adam {
    /// An optimiser for `mlp` with learning rate `lr`.
    pub fn new(mlp: &Mlp, lr: f32) -> Self {
        let mut m = Grads::default();
        m.resize_for(mlp);
        let v = m.clone();
        Self { lr, step: 0, m, v }
    }

    /// One update of `mlp` by `grads`.
    pub fn step(&mut self, mlp: &mut Mlp, grads: &Grads) {
        const B1: f32 = 0.9;
        const B2: f32 = 0.999;
        const EPS: f32 = 1e-8;
        self.step += 1;
        let c1 = 1.0 - B1.powi(self.step);
        let c2 = 1.0 - B2.powi(self.step);
        let lr = self.lr;
        let update = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
            for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = B1 * *m + (1.0 - B1) * g;
                *v = B2 * *v + (1.0 - B2) * g * g;
                let mh = *m / c1;
                let vh = *v / c2;
                *p -= lr * mh / (vh.sqrt() + EPS);
            }
        };
        for (l, layer) in mlp.layers.iter_mut().enumerate() {
            update(
                &mut layer.weight,
                &grads.weight[l],
                &mut self.m.weight[l],
                &mut self.v.weight[l],
            );
            update(
                &mut layer.bias,
                &grads.bias[l],
                &mut self.m.bias[l],
                &mut self.v.bias[l],
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Naive forward for one row, straight from the definition.
    fn naive(mlp: &Mlp, x: &[f32]) -> Vec<f64> {
        let mut a: Vec<f64> = x.iter().map(|v| *v as f64).collect();
        for (l, layer) in mlp.layers.iter().enumerate() {
            let mut y = vec![0.0f64; layer.outputs];
            for (o, yo) in y.iter_mut().enumerate() {
                let mut s = layer.bias[o] as f64;
                for (i, ai) in a.iter().enumerate() {
                    s += layer.weight[o * layer.inputs + i] as f64 * ai;
                }
                *yo = if l + 1 < mlp.layers.len() {
                    s.max(0.0)
                } else {
                    s
                };
            }
            a = y;
        }
        a
    }

    #[test]
    fn forward_matches_the_definition_and_backward_matches_finite_differences() {
        let mut rng = Rng::new(3);
        let mlp = Mlp::new(&[5, 7, 4, 2], &mut rng);
        let n = 3;
        let x: Vec<f32> = (0..n * 5).map(|_| rng.symmetric()).collect();
        let mut trace = Trace::default();
        mlp.forward(&x, n, &mut trace);
        for r in 0..n {
            let want = naive(&mlp, &x[r * 5..(r + 1) * 5]);
            for (o, w) in want.iter().enumerate() {
                assert!((trace.output()[r * 2 + o] as f64 - w).abs() < 1e-5);
            }
        }
        // Loss = sum of outputs times fixed weights; gradient checked against central
        // differences in f64 on the naive forward.
        let c = [0.7f32, -1.3];
        let grad_out: Vec<f32> = (0..n).flat_map(|_| c).collect();
        let mut grads = Grads::default();
        mlp.backward(&trace, &grad_out, n, &mut grads);
        let loss = |m: &Mlp| -> f64 {
            (0..n)
                .map(|r| {
                    let y = naive(m, &x[r * 5..(r + 1) * 5]);
                    y[0] * c[0] as f64 + y[1] * c[1] as f64
                })
                .sum()
        };
        for l in 0..3 {
            for idx in [0usize, 3, mlp.layers[l].weight.len() - 1] {
                let h = 1e-2f32;
                let mut p = mlp.clone();
                p.layers[l].weight[idx] += h;
                let mut q = mlp.clone();
                q.layers[l].weight[idx] -= h;
                let fd = (loss(&p) - loss(&q)) / (2.0 * h as f64);
                let g = grads.weight[l][idx] as f64;
                assert!(
                    (fd - g).abs() < 2e-3 * (1.0 + g.abs()),
                    "layer {l} w{idx}: {fd} vs {g}"
                );
            }
            let mut p = mlp.clone();
            p.layers[l].bias[0] += 1e-2;
            let mut q = mlp.clone();
            q.layers[l].bias[0] -= 1e-2;
            let fd = (loss(&p) - loss(&q)) / 2e-2;
            let g = grads.bias[l][0] as f64;
            assert!(
                (fd - g).abs() < 2e-3 * (1.0 + g.abs()),
                "layer {l} b0: {fd} vs {g}"
            );
        }
    }

    #[test]
    fn adam_first_step_moves_each_parameter_by_lr() {
        // With bias correction, Adam's first step is lr * g / (|g| + eps) = lr * sign(g).
        let mut rng = Rng::new(1);
        let mut mlp = Mlp::new(&[2, 1], &mut rng);
        let before = mlp.clone();
        let grads = Grads {
            weight: vec![vec![0.5, -2.0]],
            bias: vec![vec![1e-3]],
        };
        let mut adam = Adam::new(&mlp, 0.01);
        adam.step(&mut mlp, &grads);
        let dw: Vec<f32> = mlp.layers[0]
            .weight
            .iter()
            .zip(&before.layers[0].weight)
            .map(|(a, b)| a - b)
            .collect();
        assert!(
            (dw[0] + 0.01).abs() < 1e-6 && (dw[1] - 0.01).abs() < 1e-6,
            "{dw:?}"
        );
        let db = mlp.layers[0].bias[0] - before.layers[0].bias[0];
        assert!((db + 0.01).abs() < 1e-5, "{db}");
    }
}
