//! Probabilistic ensemble of MLPs (PETS, Chua et al. 2018; as used by MBPO, Janner et al. 2019,
//! §4 and appendix C): E members evaluated in one batched pass (weights `[E, in, out]`,
//! `baddbmm`), L hidden swish layers, each member outputting the mean and log-variance of a
//! Gaussian, the log-variance soft-bounded by learned maximum and minimum log-variances.
//!
//! Training loss (MBPO's): per member the mean over batch and outputs of
//! `(μ − y)²·exp(−log σ²) + log σ²`, summed over members, plus `0.01·(Σ max_logvar − Σ min_logvar)`;
//! L2 weight decay per layer (weights only, output layer last) is added to the gradient by Adam.
//!
//! Training steps run the forward and backward passes by hand into buffers kept between steps:
//! the same gradients as autograd (tested), without its allocation of every activation and
//! gradient and its bookkeeping on each step. On CPUs with AVX-512 or AVX2, each hidden layer's
//! bias and swish take one pass over memory ([`swish`]).

use tch::{Device, Kind, Tensor};

use super::error::{Error, Result};
use super::gemm::{gemm, Strided};
use super::params::{mlp_forward, mlp_layers, Adam, Init};
use super::rng::Rng;
use super::snapshot::AgentState;
use super::swish;
use super::tensor::KIND;

/// Coefficient of the log-variance bound regulariser (MBPO).
const LOGVAR_BOUND_COEF: f64 = 0.01;
/// Initial soft bounds of the log-variance (MBPO).
const INIT_MAX_LOGVAR: f32 = 0.5;
const INIT_MIN_LOGVAR: f32 = -10.0;

/// Shape and optimiser settings of an [`Ensemble`].
#[derive(Debug, Clone, PartialEq)]
pub struct EnsembleSpec {
    pub members: usize,
    pub in_dim: usize,
    pub out_dim: usize,
    pub hidden: usize,
    pub hidden_layers: usize,
    /// One weight decay per linear layer, output layer last (`hidden_layers + 1`).
    pub weight_decay: Vec<f64>,
    pub lr: f64,
}

/// E Gaussian MLPs trained together.
#[derive(Debug)]
pub struct Ensemble {
    spec: EnsembleSpec,
    /// `[W0, b0, W1, b1, ..]`, `W` `[E, in, out]`, `b` `[E, 1, out]`.
    layers: Vec<Tensor>,
    /// `[2, out]`: row 0 max log-variance, row 1 min log-variance (shared by all members).
    logvar_bounds: Tensor,
    adam: Adam,
    /// Gradients of `layers` (same shapes), written by every training step.
    grads: Vec<Tensor>,
    /// Activations and their gradients of the training steps (none before the first).
    work: Option<Workspace>,
    /// Whether training steps run the hidden layers' bias and swish through [`swish`] (where
    /// it is available) rather than libtorch's ops.
    fused_swish: bool,
    /// Whether those fused steps run their matrix products on [`gemm`] rather than libtorch's
    /// (`Kernels::Own`; other bits than the committed results').
    own_products: bool,
}

/// Scratch of training steps for batches of up to `capacity` rows per member: per linear layer
/// its pre-activation (for a hidden layer, its sigmoid instead where [`swish`] runs) and (hidden
/// layers) its swish output, plus two hidden-width gradient buffers; all flat, so that a smaller
/// batch uses the leading part of each (a contiguous view).
#[derive(Debug)]
struct Workspace {
    capacity: i64,
    members: i64,
    /// Output width of each linear layer.
    widths: Vec<i64>,
    pre: Vec<Tensor>,
    post: Vec<Tensor>,
    d_post: Tensor,
    d_pre: Tensor,
}

/// A [`Workspace`]'s buffers as `[members, batch, width]` views for one batch.
struct StepViews {
    pre: Vec<Tensor>,
    post: Vec<Tensor>,
    d_post: Tensor,
    d_pre: Tensor,
}

impl Workspace {
    fn new(members: i64, capacity: i64, widths: Vec<i64>, device: Device) -> Self {
        let buffer = |width: i64| Tensor::empty([members * capacity * width], (KIND, device));
        let hidden = widths[0];
        Workspace {
            capacity,
            members,
            pre: widths.iter().map(|&w| buffer(w)).collect(),
            post: widths[..widths.len() - 1].iter().map(|&w| buffer(w)).collect(),
            d_post: buffer(hidden),
            d_pre: buffer(hidden),
            widths,
        }
    }

    fn views(&self, batch: i64) -> StepViews {
        let shaped = |buffer: &Tensor, width: i64| {
            buffer.narrow(0, 0, self.members * batch * width).view([self.members, batch, width])
        };
        let hidden = self.widths[0];
        StepViews {
            pre: self.pre.iter().zip(&self.widths).map(|(t, &w)| shaped(t, w)).collect(),
            post: self.post.iter().zip(&self.widths).map(|(t, &w)| shaped(t, w)).collect(),
            d_post: shaped(&self.d_post, hidden),
            d_pre: shaped(&self.d_pre, hidden),
        }
    }
}

/// Per member `out[e] = a[e]·b[e]` (`a[e]ᵀ` when `a_transposed`) by [`gemm`], for CPU tensors
/// `a [E, R, K]` (or `[E, K, R]`) of any strides (an input every member shares is an expanded
/// view), contiguous `b [E, K, N]` and `out [E, R, N]`.
fn member_products(a: &Tensor, a_transposed: bool, b: &Tensor, out: &Tensor) -> Result<()> {
    let (sa, sb, so) = (a.size(), b.size(), out.size());
    let (e, k, n) = (sb[0] as usize, sb[1] as usize, sb[2] as usize);
    let r = so[1] as usize;
    let (a_rows, a_cols) = if a_transposed { (k, r) } else { (r, k) };
    if !(b.is_contiguous() && out.is_contiguous())
        || sa[..] != [e as i64, a_rows as i64, a_cols as i64]
        || so[..] != [e as i64, r as i64, n as i64]
        || e * r * k * n == 0
    {
        return Err(Error::invalid("ensemble product", format!("{sa:?} by {sb:?} into {so:?}")));
    }
    let stride: Vec<usize> = a.stride().iter().map(|&x| x as usize).collect();
    let extent = (e - 1) * stride[0] + (a_rows - 1) * stride[1] + (a_cols - 1) * stride[2] + 1;
    // SAFETY: CPU f32 tensors (the ensemble's own, checked by their callers) of the checked
    // shapes, `a` read within its strides' extent; `out` is a buffer of its own, which nothing
    // else reads or writes while the slices live.
    let (a, b, out) = unsafe {
        (
            std::slice::from_raw_parts(a.data_ptr() as *const f32, extent),
            std::slice::from_raw_parts(b.data_ptr() as *const f32, e * k * n),
            std::slice::from_raw_parts_mut(out.data_ptr() as *mut f32, e * r * n),
        )
    };
    let (row_stride, col_stride) = if a_transposed { (stride[2], stride[1]) } else { (stride[1], stride[2]) };
    for m in 0..e {
        let am = Strided { data: &a[m * stride[0]..], rows: r, cols: k, row_stride, col_stride };
        gemm(am, &b[m * k * n..(m + 1) * k * n], n, &mut out[m * r * n..(m + 1) * r * n])?;
    }
    Ok(())
}

fn swish(x: &Tensor) -> Tensor {
    x.silu()
}

impl Ensemble {
    /// A freshly initialised ensemble (truncated-normal weights, zero biases).
    pub fn new(spec: EnsembleSpec, rng: &mut Rng, device: Device) -> Result<Self> {
        if spec.members == 0 || spec.in_dim == 0 || spec.out_dim == 0 || spec.hidden == 0 || spec.hidden_layers == 0 {
            return Err(Error::invalid("ensemble", "members, dims, hidden and hidden_layers must be at least 1"));
        }
        Error::check_dim("ensemble weight_decay", spec.hidden_layers + 1, spec.weight_decay.len())?;
        let mut widths = vec![spec.in_dim as i64];
        widths.extend(std::iter::repeat_n(spec.hidden as i64, spec.hidden_layers));
        widths.push(2 * spec.out_dim as i64);
        let layers = mlp_layers(spec.members, &widths, Init::TruncatedNormal, rng, device);
        let bounds: Vec<f32> = [vec![INIT_MAX_LOGVAR; spec.out_dim], vec![INIT_MIN_LOGVAR; spec.out_dim]].concat();
        let logvar_bounds =
            Tensor::from_slice(&bounds).view([2, spec.out_dim as i64]).to_device(device).set_requires_grad(true);
        // Weights decay at their layer's rate; biases and log-variance bounds do not (MBPO).
        let decay: Vec<f64> = spec.weight_decay.iter().flat_map(|&wd| [wd, 0.0]).collect();
        let mut params: Vec<&Tensor> = layers.iter().collect();
        params.push(&logvar_bounds);
        let adam = Adam::new(&params, spec.lr, &decay);
        let grads = layers.iter().map(|t| t.zeros_like().detach()).collect();
        let fused_swish = swish::available(device);
        Ok(Ensemble { spec, layers, logvar_bounds, adam, grads, work: None, fused_swish, own_products: false })
    }

    /// Whether the fused training steps' matrix products run on the worker's own [`gemm`].
    pub fn set_own_products(&mut self, on: bool) {
        self.own_products = on;
    }

    /// Whether the optimiser's CPU pass treats subnormal numbers as zero (see `params::Adam`).
    pub fn set_flush_subnormals(&mut self, on: bool) {
        self.adam.set_flush_subnormals(on);
    }

    pub fn spec(&self) -> &EnsembleSpec {
        &self.spec
    }

    pub fn device(&self) -> Device {
        self.logvar_bounds.device()
    }

    /// Mean and bounded log-variance `[E, B, out]` of every member for inputs `[E, B, in]`.
    pub fn forward(&self, x: &Tensor) -> (Tensor, Tensor) {
        let out = mlp_forward(&self.layers, x, swish);
        self.split_output(&out)
    }

    /// Mean and log-variance `[B, out]` of member `member` alone for inputs `[B, in]`.
    pub fn forward_member(&self, member: usize, x: &Tensor) -> (Tensor, Tensor) {
        let views: Vec<Tensor> = self.layers.iter().map(|v| v.select(0, member as i64)).collect();
        let out = mlp_forward(&views, x, swish);
        self.split_output(&out)
    }

    fn split_output(&self, out: &Tensor) -> (Tensor, Tensor) {
        let d = self.spec.out_dim as i64;
        let mean = out.narrow(-1, 0, d);
        let raw = out.narrow(-1, d, d);
        let max = self.logvar_bounds.get(0);
        let min = self.logvar_bounds.get(1);
        let logvar = &max - (&max - raw).softplus();
        let logvar = &min + (logvar - &min).softplus();
        (mean, logvar)
    }

    /// MBPO's training loss for inputs `[E, B, in]` and targets `[E, B, out]` (without decay).
    pub fn nll_loss(&self, x: &Tensor, y: &Tensor) -> Tensor {
        let out = mlp_forward(&self.layers, x, swish);
        self.nll_of_output(&out, y)
    }

    /// The loss of [`Ensemble::nll_loss`] from the last layer's output `[E, B, 2·out]`.
    fn nll_of_output(&self, out: &Tensor, y: &Tensor) -> Tensor {
        let (mean, logvar) = self.split_output(out);
        let per_member = ((mean - y).square() * (-&logvar).exp() + logvar).mean_dim([1i64, 2].as_slice(), false, KIND);
        let bounds = self.logvar_bounds.get(0).sum(KIND) - self.logvar_bounds.get(1).sum(KIND);
        per_member.sum(KIND) + bounds * LOGVAR_BOUND_COEF
    }

    /// [`Ensemble::nll_loss`] and its gradients: the layers' into `self.grads`, the
    /// log-variance bounds' returned.
    fn loss_and_gradients(&mut self, x: &Tensor, y: &Tensor) -> Result<(Tensor, Tensor)> {
        let size = x.size();
        let [e, b, in_dim] = size[..] else {
            return Err(Error::invalid("ensemble batch", format!("inputs of shape {size:?}, not [E, B, in]")));
        };
        Error::check_dim("ensemble batch members", self.spec.members, e as usize)?;
        Error::check_dim("ensemble batch inputs", self.spec.in_dim, in_dim as usize)?;
        let layers = self.layers.len() / 2;
        let StepViews { pre, post, d_post, d_pre } = self.workspace(b, x.device()).views(b);
        let fused = self.runs_fused(x.device());
        let own = fused && self.own_products;
        let (loss, bounds_grad) = tch::no_grad(|| -> Result<(Tensor, Tensor)> {
            self.forward_into(x, &pre, &post, fused)?;
            let (loss, mut d, bounds_grad) = self.head_gradients(&pre[layers - 1], y)?;
            for l in (0..layers).rev() {
                let input = if l == 0 { x } else { &post[l - 1] };
                if own {
                    member_products(input, true, &d, &self.grads[2 * l])?;
                } else {
                    let _ = input.f_transpose(1, 2)?.f_bmm_out(&self.grads[2 * l], &d)?;
                }
                // A hidden layer's bias gradient came out of the fused swish pass below.
                if !fused || l + 1 == layers {
                    let _ = d.f_sum_intlist_out(&self.grads[2 * l + 1], [1i64].as_slice(), true, KIND)?;
                }
                if l > 0 {
                    let w_t = self.layers[2 * l].f_transpose(1, 2)?;
                    if fused {
                        // In place, so the two buffers take turns: the one `d` is not in.
                        let grad = if l % 2 == 0 { &d_pre } else { &d_post };
                        if own {
                            member_products(&d, false, &w_t.contiguous(), grad)?;
                        } else {
                            let _ = d.f_bmm_out(grad, &w_t)?;
                        }
                        swish::swish_backward(&pre[l - 1], &post[l - 1], grad, &self.grads[2 * l - 1])?;
                        d = grad.shallow_clone();
                    } else {
                        let _ = d.f_bmm_out(&d_post, &w_t)?;
                        let _ = pre[l - 1].f_silu_backward_grad_input(&d_pre, &d_post)?;
                        d = d_pre.shallow_clone();
                    }
                }
            }
            Ok((loss, bounds_grad))
        })?;
        Ok((loss, bounds_grad))
    }

    /// Whether passes over tensors on `device` run the hidden layers through [`swish`].
    fn runs_fused(&self, device: Device) -> bool {
        self.fused_swish && swish::available(device)
    }

    /// The step workspace, grown to hold batches of `rows` rows per member.
    fn workspace(&mut self, rows: i64, device: Device) -> &Workspace {
        if self.work.as_ref().is_none_or(|w| w.capacity < rows) {
            let layers = self.layers.len() / 2;
            let widths = (0..layers).map(|l| self.layers[2 * l].size()[2]).collect();
            self.work = Some(Workspace::new(self.spec.members as i64, rows, widths, device));
        }
        self.work.as_ref().expect("made above")
    }

    /// The forward pass of inputs `[E, B, in]` into a workspace's views: the output `[E, B,
    /// 2·out]` in the last `pre`, the hidden layers' swish outputs in `post` and, per hidden
    /// layer, its pre-activation in `pre` or, when `fused`, its sigmoid ([`swish::bias_swish`]).
    fn forward_into(&self, x: &Tensor, pre: &[Tensor], post: &[Tensor], fused: bool) -> Result<()> {
        let layers = self.layers.len() / 2;
        let mut input = x.shallow_clone();
        for l in 0..layers {
            let (w, bias) = (&self.layers[2 * l], &self.layers[2 * l + 1]);
            if l + 1 == layers {
                if fused && self.own_products {
                    member_products(&input, false, w, &pre[l])?;
                    let _ = pre[l].shallow_clone().f_add_(bias)?;
                } else {
                    let _ = bias.f_baddbmm_out(&pre[l], &input, w)?;
                }
                break;
            }
            if fused && self.own_products {
                member_products(&input, false, w, &pre[l])?;
                swish::bias_swish(&pre[l], bias, &post[l])?;
            } else if fused {
                let _ = input.f_bmm_out(&pre[l], w)?;
                swish::bias_swish(&pre[l], bias, &post[l])?;
            } else {
                let _ = bias.f_baddbmm_out(&pre[l], &input, w)?;
                let _ = pre[l].f_silu_out(&post[l])?;
            }
            input = post[l].shallow_clone();
        }
        Ok(())
    }

    /// The loss of [`Ensemble::nll_of_output`] with its gradients with respect to the output
    /// `[E, B, 2·out]` and the log-variance bounds `[2, out]`, by hand: with `u = max − raw`,
    /// `lv₁ = max − softplus(u)`, `w = lv₁ − min`, `lv = min + softplus(w)` and `N = B·out`,
    /// `∂/∂μ = 2(μ − y)e^{−lv}/N`, `∂/∂lv = (1 − (μ − y)²e^{−lv})/N`, `∂/∂lv₁ = ∂/∂lv·σ(w)`,
    /// `∂/∂raw = ∂/∂lv₁·σ(u)`, `∂/∂max = Σ(∂/∂lv₁ − ∂/∂raw) + c`, `∂/∂min = Σ(∂/∂lv − ∂/∂lv₁) − c`.
    fn head_gradients(&self, out: &Tensor, y: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let size = out.size();
        let d = self.spec.out_dim as i64;
        Error::check_dim("ensemble targets", (size[0] * size[1] * d) as usize, y.numel())?;
        let n = (size[1] * d) as f64;
        let mean = out.narrow(-1, 0, d);
        let raw = out.narrow(-1, d, d);
        let max = self.logvar_bounds.get(0);
        let min = self.logvar_bounds.get(1);
        let u = &max - raw;
        let w = &max - u.f_softplus()? - &min;
        let logvar = &min + w.f_softplus()?;
        let inv_var = (-&logvar).exp();
        let diff = mean - y;
        let scaled_sq = diff.square() * &inv_var;
        let per_member = (&scaled_sq + &logvar).mean_dim([1i64, 2].as_slice(), false, KIND);
        let bounds = max.sum(KIND) - min.sum(KIND);
        let loss = per_member.sum(KIND) + bounds * LOGVAR_BOUND_COEF;
        let d_mean = diff * inv_var * (2.0 / n);
        let d_logvar = (1.0 - scaled_sq) / n;
        let d_logvar1 = &d_logvar * w.sigmoid();
        let d_raw = &d_logvar1 * u.sigmoid();
        let over_rows = [0i64, 1].as_slice();
        let d_max = (&d_logvar1 - &d_raw).sum_dim_intlist(over_rows, false, KIND) + LOGVAR_BOUND_COEF;
        let d_min = (d_logvar - d_logvar1).sum_dim_intlist(over_rows, false, KIND) - LOGVAR_BOUND_COEF;
        Ok((loss, Tensor::f_cat(&[d_mean, d_raw], -1)?, Tensor::f_stack(&[d_max, d_min], 0)?))
    }

    /// One Adam step on [`Ensemble::nll_loss`]; returns the loss before the step.
    pub fn train_step(&mut self, x: &Tensor, y: &Tensor) -> Result<f64> {
        let (loss, bounds_grad) = self.loss_and_gradients(x, y)?;
        let mut params: Vec<Tensor> = self.layers.iter().map(Tensor::shallow_clone).collect();
        params.push(self.logvar_bounds.shallow_clone());
        let mut grads: Vec<Tensor> = self.grads.iter().map(Tensor::shallow_clone).collect();
        grads.push(bounds_grad);
        self.adam.step(&mut params.iter_mut().collect::<Vec<_>>(), &mut grads);
        Ok(f64::try_from(&loss)?)
    }

    /// Per-member mean squared error of the means on inputs `[N, in]` and targets `[N, out]`
    /// shared by all members, evaluated `chunk` rows at a time through the training steps'
    /// workspace (no activations allocated per chunk); `[E]` on the CPU.
    pub fn mse(&mut self, x: &Tensor, y: &Tensor, chunk: i64) -> Result<Vec<f64>> {
        let n = x.size()[0];
        if n == 0 {
            return Err(Error::NotEnoughData { what: "ensemble evaluation", needed: 1, have: 0 });
        }
        let (e, d) = (self.spec.members as i64, self.spec.out_dim as i64);
        let chunk = chunk.clamp(1, n);
        let device = x.device();
        let fused = self.runs_fused(device);
        self.workspace(chunk, device);
        let work = self.work.as_ref().expect("made above");
        let total = tch::no_grad(|| -> Result<Tensor> {
            let mut total = Tensor::zeros([e], (Kind::Double, device));
            let mut start = 0;
            while start < n {
                let len = chunk.min(n - start);
                let StepViews { pre, post, .. } = work.views(len);
                let xs = x.narrow(0, start, len).unsqueeze(0).expand([e, len, -1], false);
                self.forward_into(&xs, &pre, &post, fused)?;
                let mean = pre[pre.len() - 1].narrow(-1, 0, d);
                let err = (mean - y.narrow(0, start, len).unsqueeze(0)).square().sum_dim_intlist(
                    [1i64, 2].as_slice(),
                    false,
                    Kind::Double,
                );
                total += err;
                start += len;
            }
            Ok(total / (n * d) as f64)
        })?;
        Ok(Vec::<f64>::try_from(total.to_device(Device::Cpu))?)
    }

    /// Weights, log-variance bounds and Adam moments into `state` (prefix `model.ensemble`).
    pub fn save_state(&self, state: &mut AgentState) -> Result<()> {
        for (i, t) in self.layers.iter().enumerate() {
            state.put_tensor(format!("model.ensemble.layer.{i}"), t)?;
        }
        state.put_tensor("model.ensemble.logvar_bounds".into(), &self.logvar_bounds)?;
        self.adam.save_state("model.ensemble.adam", state)
    }

    /// The inverse of [`Ensemble::save_state`]; shapes must match.
    pub fn load_state(&mut self, state: &AgentState) -> Result<()> {
        for (i, t) in self.layers.iter().enumerate() {
            state.copy_into(&format!("model.ensemble.layer.{i}"), t)?;
        }
        state.copy_into("model.ensemble.logvar_bounds", &self.logvar_bounds)?;
        self.adam.load_state("model.ensemble.adam", state)
    }

    /// A copy of all members' weights (for [`Ensemble::restore_member`]).
    pub fn snapshot(&self) -> Vec<Tensor> {
        self.layers.iter().map(|t| t.detach().copy()).collect()
    }

    /// Stores member `member`'s current weights into `snapshot`.
    pub fn save_member(&self, snapshot: &mut [Tensor], member: usize) {
        tch::no_grad(|| {
            for (s, t) in snapshot.iter().zip(&self.layers) {
                s.get(member as i64).copy_(&t.get(member as i64));
            }
        });
    }

    /// Sets member `member`'s weights from `snapshot`.
    pub fn restore_member(&mut self, snapshot: &[Tensor], member: usize) {
        tch::no_grad(|| {
            for (s, t) in snapshot.iter().zip(&self.layers) {
                t.get(member as i64).copy_(&s.get(member as i64));
            }
        });
    }

    /// All members' weights in one `[E, P]` tensor, per member `W0 (in×out), b0, W1, b1, ..`
    /// flattened (the layout of the PyTorch fixtures).
    pub fn flat_parameters(&self) -> Tensor {
        flatten_members(&self.layers)
    }

    /// Sets all weights from the `[E, P]` layout of [`Ensemble::flat_parameters`] and the
    /// log-variance bounds `[2, out]` (max row, min row).
    pub fn set_parameters(&mut self, flat: &Tensor, logvar_bounds: &Tensor) -> Result<()> {
        let e = self.spec.members as i64;
        let sizes: Vec<i64> = self.layers.iter().map(|t| t.numel() as i64 / e).collect();
        Error::check_dim("ensemble parameters", (e * sizes.iter().sum::<i64>()) as usize, flat.numel())?;
        Error::check_dim("ensemble logvar bounds", self.logvar_bounds.numel(), logvar_bounds.numel())?;
        let pieces = flat.f_reshape([e, -1])?.f_split_with_sizes(sizes.as_slice(), 1)?;
        tch::no_grad(|| {
            for (t, piece) in self.layers.iter_mut().zip(&pieces) {
                t.copy_(&piece.reshape(t.size().as_slice()));
            }
            self.logvar_bounds.copy_(&logvar_bounds.view_as(&self.logvar_bounds));
        });
        Ok(())
    }

    /// The log-variance bounds `[2, out]` (max row, min row).
    pub fn logvar_bounds(&self) -> &Tensor {
        &self.logvar_bounds
    }

    /// The parameter tensors `[W0, b0, .., logvar_bounds]`, in the order of the gradients of
    /// [`Ensemble::nll_loss`] used by [`Ensemble::train_step`].
    pub fn parameters(&self) -> Vec<&Tensor> {
        self.layers.iter().chain(std::iter::once(&self.logvar_bounds)).collect()
    }
}

/// `[E, P]`: per member the given `[E, ..]` tensors flattened and concatenated.
pub fn flatten_members(tensors: &[impl std::borrow::Borrow<Tensor>]) -> Tensor {
    let rows: Vec<Tensor> = tensors.iter().map(|t| t.borrow().flatten(1, -1)).collect();
    Tensor::cat(&rows, 1)
}

#[cfg(test)]
mod tests;
