//! Adam over one flat buffer. tch's `nn::Optimizer` wraps LibTorch's C++ `torch::optim::Adam`,
//! which steps every parameter tensor on its own: eight kernels per tensor, each a pass over
//! memory, and Adam on SAC's 256x256 critics is bound by that traffic. Here each optimiser's
//! variables are moved into one contiguous buffer, each variable becoming a view of its slice
//! (PyTorch's `p.data = flat[a:b].view_as(p)`); on the CPU a step is one pass over p, g, m, v (what
//! `torch._fused_adam_` does), elsewhere a handful of kernels over the whole buffer, and Polyak
//! averaging is one `lerp_`. Measured (session 27, `redm bench sac --threads 1`, both with
//! `run.flush_denormals`): 69.6 / 71.4 updates/s with tch's Adam, 74.5 / 82.7 with this one.
//!
//! The update is `torch::optim::Adam`'s (Kingma & Ba, bias-corrected, no weight decay):
//! m ← β₁m + (1-β₁)g, v ← β₂v + (1-β₂)g², p ← p - (lr / (1-β₁ᵗ)) m / (√v / √(1-β₂ᵗ) + ε),
//! equal to LibTorch's up to float rounding (a unit test compares 20 steps).

use anyhow::{bail, Result};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// Slices start at multiples of 16 floats (64 bytes, a cache line and an AVX-512 vector), so
/// every weight keeps the alignment LibTorch's allocator gives a tensor of its own.
const ALIGN: i64 = 16;

/// A set of variables that live in one contiguous buffer, in the order given, each at an aligned
/// offset (the gaps hold zeros and get zero gradients).
pub struct FlatParams {
    vars: Vec<Tensor>,
    /// Zeros filling the gap after each variable (empty where there is none).
    gaps: Vec<Tensor>,
    /// All variables' values, concatenated; writing it writes them.
    pub flat: Tensor,
}

impl FlatParams {
    /// Moves `vars` (same kind and device) into one buffer; their values are kept.
    pub fn new(vars: Vec<Tensor>) -> Result<FlatParams> {
        let Some(first) = vars.first() else { bail!("no variables to optimise") };
        let (kind, device) = (first.kind(), first.device());
        if let Some(v) = vars.iter().find(|v| v.kind() != kind || v.device() != device) {
            bail!("variables of one optimiser must share kind and device: {:?} on {:?} beside {kind:?} on {device:?}", v.kind(), v.device());
        }
        let gaps: Vec<Tensor> = vars.iter().map(|v| Tensor::zeros([(ALIGN - v.numel() as i64 % ALIGN) % ALIGN], (kind, device))).collect();
        let flat = tch::no_grad(|| Tensor::cat(&Self::interleave(vars.iter().map(|v| v.detach().reshape([-1])), &gaps), 0));
        let mut vars = vars;
        let mut offset = 0;
        for (v, gap) in vars.iter_mut().zip(&gaps) {
            let n = v.numel() as i64;
            v.set_data(&flat.narrow(0, offset, n).view(v.size().as_slice()));
            offset += n + gap.numel() as i64;
        }
        Ok(FlatParams { vars, gaps, flat })
    }

    /// `parts[0], gaps[0], parts[1], gaps[1], ...`
    fn interleave(parts: impl Iterator<Item = Tensor>, gaps: &[Tensor]) -> Vec<Tensor> {
        parts.zip(gaps).flat_map(|(p, g)| [p, g.shallow_clone()]).collect()
    }

    /// The trainable variables of the stores, each store's ordered by name (so two stores of one
    /// architecture line up slice by slice).
    pub fn of_stores(stores: &[&VarStore]) -> Result<FlatParams> {
        let mut vars = Vec::new();
        for vs in stores {
            let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
            named.sort_by(|a, b| a.0.cmp(&b.0));
            vars.extend(named.into_iter().map(|(_, t)| t));
        }
        FlatParams::new(vars)
    }

    /// Writes the gradient of `loss` with respect to the variables into `out` (laid out like
    /// `flat`; zeros for a variable the loss does not reach). Autograd visits only the paths to
    /// these variables, and no `.grad` is accumulated anywhere.
    pub fn gradient(&self, loss: &Tensor, out: &Tensor) {
        let grads = Tensor::run_backward(&[loss], &self.vars, false, false);
        let parts = grads.iter().zip(&self.vars).map(|(g, v)| if g.defined() { g.reshape([-1]) } else { v.detach().zeros_like().reshape([-1]) });
        let _ = Tensor::cat_out(out, &Self::interleave(parts, &self.gaps), 0);
    }
}

/// Polyak averaging `target ← τ·source + (1-τ)·target` (SAC's and TD3's target networks), in
/// place and without autograd; the two sets must line up (e.g. [`FlatParams::of_stores`] of two
/// stores of one architecture).
pub fn polyak_update(target: &mut FlatParams, source: &FlatParams, tau: f64) {
    assert_eq!(target.flat.size(), source.flat.size(), "Polyak averaging needs parameter sets of one shape");
    tch::no_grad(|| {
        let _ = target.flat.lerp_(&source.flat, tau);
    });
}

/// Adam hyperparameters (`torch.optim.Adam`'s defaults; PPO uses ε = 1e-5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl AdamConfig {
    pub fn lr(lr: f64) -> AdamConfig {
        AdamConfig { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }

    pub fn eps(self, eps: f64) -> AdamConfig {
        AdamConfig { eps, ..self }
    }
}

/// The scalars of step t.
struct StepCoefs {
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// lr / (1 - β₁ᵗ) and √(1 - β₂ᵗ).
    step_size: f64,
    bias2_sqrt: f64,
}

impl StepCoefs {
    fn new(cfg: &AdamConfig, t: i32) -> StepCoefs {
        StepCoefs { beta1: cfg.beta1, beta2: cfg.beta2, eps: cfg.eps, step_size: cfg.lr / (1.0 - cfg.beta1.powi(t)), bias2_sqrt: (1.0 - cfg.beta2.powi(t)).sqrt() }
    }
}

/// The whole step in one pass over p, g, m, v (what `torch._fused_adam_` does; the tensor-op
/// version reads and writes the buffer eleven times, and Adam on SAC's critics is bound by memory
/// traffic, not arithmetic).
fn fused_step(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &StepCoefs) {
    let (b1, b2, eps) = (c.beta1 as f32, c.beta2 as f32, c.eps as f32);
    let (a1, a2) = ((1.0 - c.beta1) as f32, (1.0 - c.beta2) as f32);
    let (step, bias2_sqrt) = (c.step_size as f32, c.bias2_sqrt as f32);
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        *m = *m * b1 + a1 * g;
        *v = *v * b2 + a2 * g * g;
        *p -= step * *m / (v.sqrt() / bias2_sqrt + eps);
    }
}

/// # Safety
/// `t` must be a contiguous f32 CPU tensor that nothing else accesses while the slice lives.
unsafe fn slice_mut<'a>(t: &Tensor) -> &'a mut [f32] {
    debug_assert!(t.is_contiguous() && t.kind() == Kind::Float && t.device() == Device::Cpu);
    std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, t.numel())
}

pub struct Adam {
    pub params: FlatParams,
    cfg: AdamConfig,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    /// Where [`Adam::backward`] writes the gradient (one allocation for the optimiser's life).
    grad: Tensor,
    /// `grad` holds a gradient that [`Adam::step`] has not used yet.
    pending: bool,
    steps: i32,
}

impl Adam {
    pub fn new(params: FlatParams, cfg: AdamConfig) -> Adam {
        let exp_avg = params.flat.zeros_like();
        let exp_avg_sq = params.flat.zeros_like();
        let grad = params.flat.zeros_like();
        Adam { params, cfg, exp_avg, exp_avg_sq, grad, pending: false, steps: 0 }
    }

    /// Adam over the trainable variables of the stores, which then live in one buffer.
    pub fn for_stores(stores: &[&VarStore], cfg: AdamConfig) -> Result<Adam> {
        Ok(Adam::new(FlatParams::of_stores(stores)?, cfg))
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    pub fn current_lr(&self) -> f64 {
        self.cfg.lr
    }

    /// Computes and keeps the gradient of `loss`.
    pub fn backward(&mut self, loss: &Tensor) {
        self.params.gradient(loss, &self.grad);
        self.pending = true;
    }

    /// Scales the kept gradient so its L2 norm is at most `max`; returns the norm before.
    pub fn clip_grad_norm(&mut self, max: f64) -> f64 {
        if !self.pending {
            return 0.0;
        }
        let norm = f64::try_from(self.grad.norm()).unwrap_or(f64::NAN);
        let scale = max / (norm + 1e-6);
        if scale < 1.0 {
            let _ = self.grad.g_mul_scalar_(scale);
        }
        norm
    }

    /// One Adam step with the kept gradient (none kept: nothing happens).
    pub fn step(&mut self) {
        if !std::mem::take(&mut self.pending) {
            return;
        }
        self.steps += 1;
        let c = StepCoefs::new(&self.cfg, self.steps);
        tch::no_grad(|| {
            if self.params.flat.device() == Device::Cpu && self.params.flat.kind() == Kind::Float {
                // SAFETY: four distinct contiguous f32 CPU buffers of one length (`new` and
                // `gradient` build them so), and no other reference reads them during the loop.
                let (p, g, m, v) = unsafe { (slice_mut(&self.params.flat), slice_mut(&self.grad), slice_mut(&self.exp_avg), slice_mut(&self.exp_avg_sq)) };
                fused_step(p, g, m, v, &c);
            } else {
                self.step_with_tensor_ops(&c);
            }
        });
    }

    /// The same step as LibTorch ops (CUDA, or other kinds): eleven passes over the buffer.
    fn step_with_tensor_ops(&mut self, c: &StepCoefs) {
        let g = &self.grad;
        let _ = self.exp_avg.g_mul_scalar_(c.beta1).g_add_(&(g * (1.0 - c.beta1)));
        let _ = self.exp_avg_sq.g_mul_scalar_(c.beta2).addcmul_(&(g * (1.0 - c.beta2)), g);
        let denom = (self.exp_avg_sq.sqrt() / c.bias2_sqrt).g_add_scalar_(c.eps);
        let _ = self.params.flat.addcdiv_(&(&self.exp_avg * -c.step_size), &denom);
    }

    pub fn backward_step(&mut self, loss: &Tensor) {
        self.backward(loss);
        self.step();
    }

    /// Checkpoint entries `{role}.exp_avg`, `{role}.exp_avg_sq` (the moments themselves, so a
    /// checkpoint load fills them in place) and `{role}.steps` (a copy of the step count, which
    /// [`Adam::restore_steps`] takes back after a load).
    fn state_entries(&self, role: &str) -> [(String, Tensor); 3] {
        [
            (format!("{role}.exp_avg"), self.exp_avg.shallow_clone()),
            (format!("{role}.exp_avg_sq"), self.exp_avg_sq.shallow_clone()),
            (format!("{role}.steps"), Tensor::from_slice(&[self.steps as i64])),
        ]
    }

    /// Sets the step count (bias correction) from entries of [`Adam::state_entries`] that a
    /// checkpoint load has filled.
    fn restore_steps(&mut self, entries: &[(String, Tensor); 3]) -> Result<()> {
        let steps = i64::try_from(&entries[2].1)?;
        self.steps = i32::try_from(steps).map_err(|_| anyhow::anyhow!("`{}` = {steps}: not a step count", entries[2].0))?;
        Ok(())
    }
}

/// Several optimisers' [`Adam::state_entries`], saved and loaded beside a learner's networks.
pub struct OptimState(Vec<[(String, Tensor); 3]>);

impl OptimState {
    pub fn of(opts: &[(&str, &Adam)]) -> OptimState {
        OptimState(opts.iter().map(|(role, o)| o.state_entries(role)).collect())
    }

    /// The entries as `checkpoint::save`/`load` take them.
    pub fn entries(&self) -> Vec<(&str, &Tensor)> {
        self.0.iter().flatten().map(|(n, t)| (n.as_str(), t)).collect()
    }

    /// After a load that filled the entries: the step counts back into the optimisers (same order
    /// as [`OptimState::of`]).
    pub fn restore_steps(&self, opts: &mut [&mut Adam]) -> Result<()> {
        opts.iter_mut().zip(&self.0).try_for_each(|(o, e)| o.restore_steps(e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module, OptimizerConfig};

    fn net(vs: &VarStore) -> nn::Sequential {
        nn::seq().add(nn::linear(vs.root() / "a", 3, 8, Default::default())).add_fn(|x| x.tanh()).add(nn::linear(vs.root() / "b", 8, 2, Default::default()))
    }

    #[test]
    fn variables_become_views_of_the_flat_buffer_and_keep_their_values() {
        tch::manual_seed(0);
        let vs = VarStore::new(Device::Cpu);
        let _n = net(&vs);
        let before: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(k, t)| (k, t.copy())).collect();
        let mut p = FlatParams::of_stores(&[&vs]).unwrap();
        // a.bias 8 + 8 gap | a.weight 24 + 8 gap | b.bias 2 + 14 gap | b.weight 16
        assert_eq!(p.flat.numel(), 16 + 32 + 16 + 16);
        for (k, t) in &before {
            assert!(vs.variables()[k].allclose(t, 0.0, 0.0, false), "{k} changed");
        }
        // Writing the buffer writes the store's variables.
        let _ = tch::no_grad(|| p.flat.fill_(0.5));
        for (k, t) in vs.variables() {
            assert!(t.eq(0.5).all().int64_value(&[]) == 1, "{k} is not a view of the buffer");
        }
    }

    #[test]
    fn the_flat_gradient_is_the_per_variable_gradient_and_zero_where_unused() {
        tch::manual_seed(1);
        let vs = VarStore::new(Device::Cpu);
        let n = net(&vs);
        let unused = vs.root().var("unused", &[4], nn::Init::Const(1.0));
        let x = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
        let p = FlatParams::of_stores(&[&vs]).unwrap();
        let loss = n.forward(&x).square().sum(Kind::Float);
        let flat = p.flat.zeros_like();
        p.gradient(&loss, &flat);
        n.forward(&x).square().sum(Kind::Float).backward();
        let mut offset = 0;
        for v in &p.vars {
            let k = v.numel() as i64;
            let want = if v.data_ptr() == unused.data_ptr() { unused.zeros_like() } else { v.grad() };
            assert!(flat.narrow(0, offset, k).allclose(&want.reshape([-1]), 1e-6, 1e-7, false));
            // Each variable starts on a 64-byte boundary.
            assert_eq!(v.data_ptr() as usize % 64, p.flat.data_ptr() as usize % 64);
            offset = (offset + k + ALIGN - 1) / ALIGN * ALIGN;
        }
        assert_eq!(offset, flat.numel() as i64);
    }

    /// Twenty steps on a regression equal LibTorch's C++ Adam (tch `nn::Adam`) to float rounding.
    #[test]
    fn steps_match_libtorchs_adam() {
        for eps in [1e-8, 1e-5] {
            tch::manual_seed(2);
            let (vs_ref, vs) = (VarStore::new(Device::Cpu), VarStore::new(Device::Cpu));
            let (n_ref, n) = (net(&vs_ref), net(&vs));
            let mut vs = vs;
            vs.copy(&vs_ref).unwrap();
            let mut reference = nn::Adam { eps, ..Default::default() }.build(&vs_ref, 3e-2).unwrap();
            let mut ours = Adam::for_stores(&[&vs], AdamConfig::lr(3e-2).eps(eps)).unwrap();
            let x = Tensor::randn([64, 3], (Kind::Float, Device::Cpu));
            let y = Tensor::randn([64, 2], (Kind::Float, Device::Cpu));
            let init: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(k, t)| (k, t.copy())).collect();
            for _ in 0..20 {
                reference.backward_step(&(n_ref.forward(&x) - &y).square().mean(Kind::Float));
                ours.backward_step(&(n.forward(&x) - &y).square().mean(Kind::Float));
            }
            for (k, t) in vs.variables() {
                let r = &vs_ref.variables()[&k];
                let diff = f64::try_from((&t - r).abs().max()).unwrap();
                assert!(diff < 1e-5, "{k} (eps {eps}): max |ours - libtorch| = {diff}");
            }
            for (k, t) in init {
                assert!(f64::try_from((&vs.variables()[&k] - t).abs().max()).unwrap() > 1e-3, "{k} did not move");
            }
        }
    }

    #[test]
    fn polyak_update_moves_targets_by_tau() {
        use crate::nn::TwinQ;
        let src = VarStore::new(Device::Cpu);
        let mut tgt = VarStore::new(Device::Cpu);
        let _a = TwinQ::new(src.root(), 3, 1, &[4]);
        let _b = TwinQ::new(tgt.root(), 3, 1, &[4]);
        tgt.copy(&src).unwrap();
        let before = tgt.variables()["q1.layers.0.weight"].copy();
        let (source, mut target) = (FlatParams::of_stores(&[&src]).unwrap(), FlatParams::of_stores(&[&tgt]).unwrap());
        tch::no_grad(|| { let _ = src.variables()["q1.layers.0.weight"].shallow_clone().fill_(1.0); });
        polyak_update(&mut target, &source, 0.25);
        let expected = &before * 0.75 + 0.25;
        assert!(tgt.variables()["q1.layers.0.weight"].allclose(&expected, 1e-6, 1e-6, false));
        // The other variables were equal, and stay so.
        assert!(tgt.variables()["q2.layers.1.bias"].allclose(&src.variables()["q2.layers.1.bias"], 1e-6, 1e-7, false));
    }

    /// The one-pass CPU step and the tensor-op step (CUDA's) agree.
    #[test]
    fn fused_and_tensor_op_steps_agree() {
        tch::manual_seed(4);
        let (vs_a, mut vs_b) = (VarStore::new(Device::Cpu), VarStore::new(Device::Cpu));
        let (n_a, n_b) = (net(&vs_a), net(&vs_b));
        vs_b.copy(&vs_a).unwrap();
        let mut a = Adam::for_stores(&[&vs_a], AdamConfig::lr(1e-2)).unwrap();
        let mut b = Adam::for_stores(&[&vs_b], AdamConfig::lr(1e-2)).unwrap();
        let x = Tensor::randn([32, 3], (Kind::Float, Device::Cpu));
        for _ in 0..10 {
            a.backward_step(&n_a.forward(&x).square().mean(Kind::Float));
            b.backward(&n_b.forward(&x).square().mean(Kind::Float));
            b.pending = false;
            b.steps += 1;
            let c = StepCoefs::new(&b.cfg, b.steps);
            tch::no_grad(|| b.step_with_tensor_ops(&c));
        }
        let diff = f64::try_from((&a.params.flat - &b.params.flat).abs().max()).unwrap();
        assert!(diff < 1e-6, "max |fused - tensor ops| = {diff}");
        assert!(f64::try_from(a.exp_avg.abs().max()).unwrap() > 0.0);
    }

    #[test]
    fn clipping_bounds_the_gradient_norm() {
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().var("w", &[3], nn::Init::Const(0.0));
        let mut opt = Adam::for_stores(&[&vs], AdamConfig::lr(1e-3)).unwrap();
        let target = Tensor::from_slice(&[3.0f32, 4.0, 0.0]);
        opt.backward(&(&w * &target).sum(Kind::Float));
        let before = opt.clip_grad_norm(1.0);
        assert!((before - 5.0).abs() < 1e-5);
        let after = f64::try_from(opt.grad.norm()).unwrap();
        assert!((after - 1.0).abs() < 1e-5, "clipped norm {after}");
    }
}
