//! Network parameters and the Adam optimiser over them.
//!
//! Small networks (SAC's) keep all their parameters in one contiguous tensor: one gradient
//! tensor, one Adam update and one soft target update per network instead of one per layer,
//! layers reading their weights as views. Large ones (the model ensemble) keep one tensor per
//! layer ([`mlp_layers`]): there the per-layer tensors stay cache-resident through Adam's passes
//! and the gradients need no concatenation.

use tch::{Device, Kind, Tensor};

use super::error::{Error, Result};
use super::rng::Rng;
use super::snapshot::AgentState;

/// Element kind of every tensor of the core.
pub(crate) const KIND: Kind = Kind::Float;

/// How a dense layer's weights are drawn.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Init {
    /// Glorot/Xavier uniform (SAC networks, as pranz24's SAC).
    XavierUniform,
    /// Normal with std 1/(2√fan_in), truncated at two deviations (MBPO's ensemble).
    TruncatedNormal,
}

/// The parameters of a stack of `lead` identical MLPs (`lead` = [] for one network,
/// [E] for an ensemble), laid out as `[lead.., total]`: per member W0 (in×out, x·W), b0, W1, b1, ...
#[derive(Debug)]
pub(crate) struct FlatParams {
    flat: Tensor,
    lead: Vec<i64>,
    shapes: Vec<Vec<i64>>,
    sizes: Vec<i64>,
}

impl FlatParams {
    /// A stack of MLPs with the given layer widths (`widths[0]` inputs, last outputs),
    /// weights drawn by `init` from `rng`, biases zero.
    pub(crate) fn mlp(lead: &[i64], widths: &[i64], init: Init, rng: &mut Rng, device: Device) -> FlatParams {
        let batched = !lead.is_empty();
        let members = lead.iter().product::<i64>().max(1) as usize;
        let mut shapes = Vec::new();
        for pair in widths.windows(2) {
            shapes.push(vec![pair[0], pair[1]]);
            shapes.push(if batched { vec![1, pair[1]] } else { vec![pair[1]] });
        }
        let sizes: Vec<i64> = shapes.iter().map(|s| s.iter().product()).collect();
        let total: i64 = sizes.iter().sum();
        let mut values = Vec::with_capacity(members * total as usize);
        for _ in 0..members {
            for pair in widths.windows(2) {
                values.extend(init_weights(init, pair[0] as usize, pair[1] as usize, rng));
                values.extend(std::iter::repeat_n(0.0, pair[1] as usize));
            }
        }
        let mut full = lead.to_vec();
        full.push(total);
        let flat = Tensor::from_slice(&values).view(full.as_slice()).to_device(device).set_requires_grad(true);
        FlatParams { flat, lead: lead.to_vec(), shapes, sizes }
    }

    /// The flat parameter tensor `[lead.., total]` (a leaf that requires grad).
    pub(crate) fn flat(&self) -> &Tensor {
        &self.flat
    }

    /// Per-layer views `[W0, b0, W1, b1, ..]` of the parameters (differentiable).
    pub(crate) fn views(&self) -> Vec<Tensor> {
        self.views_of(&self.flat)
    }

    /// The same views of another tensor with this layout (a target copy, a detached copy).
    pub(crate) fn views_of(&self, flat: &Tensor) -> Vec<Tensor> {
        flat.split_with_sizes(self.sizes.as_slice(), -1)
            .iter()
            .zip(&self.shapes)
            .map(|(piece, shape)| {
                let mut full = self.lead.clone();
                full.extend_from_slice(shape);
                piece.view(full.as_slice())
            })
            .collect()
    }

    /// Copies `source` (same layout) into the parameters, without tracking gradients.
    #[cfg(test)]
    pub(crate) fn assign(&mut self, source: &Tensor) {
        tch::no_grad(|| self.flat.copy_(source));
    }

    pub(crate) fn save_state(&self, name: &str, state: &mut AgentState) -> Result<()> {
        state.put_tensor(name.to_string(), &self.flat)
    }

    pub(crate) fn load_state(&self, name: &str, state: &AgentState) -> Result<()> {
        state.copy_into(name, &self.flat)
    }
}

fn init_weights(init: Init, fan_in: usize, fan_out: usize, rng: &mut Rng) -> Vec<f32> {
    let n = fan_in * fan_out;
    match init {
        Init::XavierUniform => {
            let bound = (6.0 / (fan_in + fan_out) as f32).sqrt();
            rng.uniform(n, -bound, bound)
        }
        Init::TruncatedNormal => rng.truncated_normal(n, 1.0 / (2.0 * (fan_in as f32).sqrt())),
    }
}

/// Per-layer leaf tensors `[W0, b0, W1, b1, ..]` of `members` stacked MLPs with the given
/// widths: `W` `[members, in, out]`, `b` `[members, 1, out]` (zero), weights drawn member by
/// member.
pub(crate) fn mlp_layers(members: usize, widths: &[i64], init: Init, rng: &mut Rng, device: Device) -> Vec<Tensor> {
    let mut weights: Vec<Vec<f32>> = vec![Vec::new(); widths.len() - 1];
    for _ in 0..members {
        for (l, pair) in widths.windows(2).enumerate() {
            weights[l].extend(init_weights(init, pair[0] as usize, pair[1] as usize, rng));
        }
    }
    let e = members as i64;
    let mut out = Vec::with_capacity(2 * weights.len());
    for (w, pair) in weights.iter().zip(widths.windows(2)) {
        out.push(Tensor::from_slice(w).view([e, pair[0], pair[1]]).to_device(device).set_requires_grad(true));
        out.push(Tensor::zeros([e, 1, pair[1]], (KIND, device)).set_requires_grad(true));
    }
    out
}

/// The values of `t` (any shape, any device) as a flat `f32` vector on the host.
pub(crate) fn to_host(t: &Tensor) -> Result<Vec<f32>, tch::TchError> {
    Vec::<f32>::try_from(t.f_reshape([-1])?.f_to_kind(KIND)?)
}

/// One linear layer per (weight, bias) pair of `views`, `activation` between layers.
/// `x` is `[B, in]` for a single network or `[lead, B, in]` for a stack.
pub(crate) fn mlp_forward(views: &[Tensor], x: &Tensor, activation: fn(&Tensor) -> Tensor) -> Tensor {
    let layers = views.len() / 2;
    let mut h = linear(&views[0], &views[1], x);
    for l in 1..layers {
        h = linear(&views[2 * l], &views[2 * l + 1], &activation(&h));
    }
    h
}

fn linear(w: &Tensor, b: &Tensor, x: &Tensor) -> Tensor {
    if w.dim() == 3 {
        b.baddbmm(x, w, 1.0, 1.0)
    } else {
        b.addmm(x, w)
    }
}

/// Adam (Kingma & Ba 2015) with L2 weight decay added to the gradient, the arithmetic of
/// `torch.optim.Adam`, all in place (moments and one scratch tensor per parameter).
#[derive(Debug)]
pub(crate) struct Adam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    steps: i32,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    scratch: Vec<Tensor>,
    /// Per parameter: its decay coefficient as a 0-d tensor, or none.
    weight_decay: Vec<Option<Tensor>>,
}

impl Adam {
    /// Adam over `params` (betas 0.9, 0.999, eps 1e-8); `weight_decay[i]` is parameter i's L2
    /// coefficient (missing or 0: none).
    pub(crate) fn new(params: &[&Tensor], lr: f64, weight_decay: &[f64]) -> Adam {
        let zeros = |p: &&Tensor| p.zeros_like().detach();
        let weight_decay = (0..params.len())
            .map(|i| {
                let wd = weight_decay.get(i).copied().unwrap_or(0.0);
                (wd != 0.0).then(|| Tensor::from(wd as f32).to_device(params[i].device()))
            })
            .collect();
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            steps: 0,
            exp_avg: params.iter().map(zeros).collect(),
            exp_avg_sq: params.iter().map(zeros).collect(),
            scratch: params.iter().map(zeros).collect(),
            weight_decay,
        }
    }

    /// Step count and moments under `prefix`.
    pub(crate) fn save_state(&self, prefix: &str, state: &mut AgentState) -> Result<()> {
        state.put_int(format!("{prefix}.steps"), self.steps as i64);
        for (i, (m, v)) in self.exp_avg.iter().zip(&self.exp_avg_sq).enumerate() {
            state.put_tensor(format!("{prefix}.exp_avg.{i}"), m)?;
            state.put_tensor(format!("{prefix}.exp_avg_sq.{i}"), v)?;
        }
        Ok(())
    }

    pub(crate) fn load_state(&mut self, prefix: &str, state: &AgentState) -> Result<()> {
        let steps = state.int(&format!("{prefix}.steps"))?;
        self.steps =
            i32::try_from(steps).map_err(|_| Error::invalid("snapshot", format!("{prefix}.steps is {steps}")))?;
        for (i, (m, v)) in self.exp_avg.iter().zip(&self.exp_avg_sq).enumerate() {
            state.copy_into(&format!("{prefix}.exp_avg.{i}"), m)?;
            state.copy_into(&format!("{prefix}.exp_avg_sq.{i}"), v)?;
        }
        Ok(())
    }

    /// One update of `params` with their gradients `grads` (same order as at construction;
    /// the gradients are used as scratch space).
    pub(crate) fn step(&mut self, params: &mut [&mut Tensor], grads: &mut [Tensor]) {
        self.steps += 1;
        let bias1 = 1.0 - self.beta1.powi(self.steps);
        let bias2_sqrt = (1.0 - self.beta2.powi(self.steps)).sqrt();
        let step_size = self.lr / bias1;
        tch::no_grad(|| {
            for (i, (p, g)) in params.iter_mut().zip(grads.iter_mut()).enumerate() {
                if let Some(wd) = &self.weight_decay[i] {
                    let _ = g.addcmul_(p, wd);
                }
                let _ = self.exp_avg[i].lerp_(g, 1.0 - self.beta1);
                let t = &mut self.scratch[i];
                let _ = g.mul_out(t, g);
                let _ = self.exp_avg_sq[i].lerp_(t, 1.0 - self.beta2);
                // t = (√v / √(1 − β2^t) + eps) · (−1/step), so that p + m / t = p − step · m / (√v̂ + eps)
                let _ = self.exp_avg_sq[i].sqrt_out(t);
                let _ = t.g_mul_scalar_(-1.0 / (bias2_sqrt * step_size)).g_add_scalar_(-self.eps / step_size);
                let _ = p.addcdiv_(&self.exp_avg[i], t);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn views_share_storage_and_shapes() {
        let mut rng = Rng::new(0);
        let p = FlatParams::mlp(&[3], &[4, 5, 2], Init::TruncatedNormal, &mut rng, Device::Cpu);
        assert_eq!(p.flat().size(), vec![3, 4 * 5 + 5 + 5 * 2 + 2]);
        let v = p.views();
        assert_eq!(v[0].size(), vec![3, 4, 5]);
        assert_eq!(v[1].size(), vec![3, 1, 5]);
        assert_eq!(v[2].size(), vec![3, 5, 2]);
        let y = mlp_forward(&v, &Tensor::ones([3, 7, 4], (KIND, Device::Cpu)), |h| h.silu());
        assert_eq!(y.size(), vec![3, 7, 2]);
        let layers = mlp_layers(3, &[4, 5, 2], Init::TruncatedNormal, &mut rng, Device::Cpu);
        let shapes: Vec<Vec<i64>> = layers.iter().map(|t| t.size()).collect();
        assert_eq!(shapes, vec![vec![3, 4, 5], vec![3, 1, 5], vec![3, 5, 2], vec![3, 1, 2]]);
        assert!(f64::try_from(layers[0].abs().max()).unwrap() <= 2.0 / (2.0 * 2.0) + 1e-6);
    }
}
