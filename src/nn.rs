//! Network modules built from `nn::Path`. VarStore paths are named like the attributes of a
//! PyTorch module (`layers.0.weight`, `mean.bias`, ...), so saved weights load one-to-one into a
//! mirrored `torch.nn.Module`.

use serde::{Deserialize, Serialize};
use tch::nn::init::{FanInOut, NonLinearity, NormalOrUniform};
use tch::nn::{self, Init, Module};
use tch::{Kind, Tensor};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    /// SiLU, a.k.a. swish (OfflineRL-Kit's dynamics models).
    Silu,
    Tanh,
}

impl Activation {
    pub fn apply(self, x: &Tensor) -> Tensor {
        match self {
            Activation::Relu => x.relu(),
            Activation::Silu => x.silu(),
            Activation::Tanh => x.tanh(),
        }
    }
}

/// Weight initialisation of linear layers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LinearInit {
    /// PyTorch's `nn.Linear` default (Kaiming-uniform weights, uniform bias).
    Default,
    /// Orthogonal weights with `gain`, zero bias (CleanRL's PPO `layer_init`).
    Orthogonal { gain: f64 },
}

pub fn linear(p: nn::Path, input: i64, output: i64, init: LinearInit) -> nn::Linear {
    let config = match init {
        // tch's own default is Kaiming-uniform with the ReLU gain (bound sqrt(6 / fan_in)); PyTorch's
        // nn.Linear uses bound 1 / sqrt(fan_in), i.e. gain 1/sqrt(3). The bias default already matches.
        LinearInit::Default => nn::LinearConfig {
            ws_init: Init::Kaiming { dist: NormalOrUniform::Uniform, fan: FanInOut::FanIn, non_linearity: NonLinearity::ExplicitGain(1.0 / 3f64.sqrt()) },
            ..Default::default()
        },
        LinearInit::Orthogonal { gain } => {
            nn::LinearConfig { ws_init: Init::Orthogonal { gain }, bs_init: Some(Init::Const(0.0)), bias: true }
        }
    };
    nn::linear(p, input, output, config)
}

/// A multi-layer perceptron: `layers.0 .. layers.n`, the activation between layers, none after the
/// last one (PyTorch: `self.layers = nn.ModuleList([...])`).
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
    activation: Activation,
}

impl Mlp {
    /// `hidden` widths between `input` and `output`; `last_init` initialises the output layer (PPO
    /// uses a small gain there).
    pub fn new(p: nn::Path, input: i64, hidden: &[i64], output: i64, activation: Activation, init: LinearInit, last_init: LinearInit) -> Mlp {
        let p = p / "layers";
        let mut dims = vec![input];
        dims.extend_from_slice(hidden);
        dims.push(output);
        let n = dims.len() - 1;
        let layers = (0..n)
            .map(|i| linear(&p / i, dims[i], dims[i + 1], if i + 1 == n { last_init } else { init }))
            .collect();
        Mlp { layers, activation }
    }

    pub fn output_dim(&self) -> i64 {
        self.layers.last().map(|l| l.ws.size()[0]).unwrap_or(0)
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            if i + 1 < self.layers.len() {
                h = self.activation.apply(&h);
            }
        }
        h
    }
}

/// SAC's tanh-squashed diagonal Gaussian actor (CleanRL `sac_continuous_action.py`): a trunk MLP,
/// `mean` and `log_std` heads, log-std squashed into [LOG_STD_MIN, LOG_STD_MAX], actions rescaled
/// from (-1, 1) to [-bound, bound].
#[derive(Debug)]
pub struct TanhGaussianActor {
    trunk: Mlp,
    mean: nn::Linear,
    log_std: nn::Linear,
    bound: f64,
}

pub const LOG_STD_MIN: f64 = -5.0;
pub const LOG_STD_MAX: f64 = 2.0;

/// An action sample with the quantities SAC needs.
pub struct ActorSample {
    /// Action in the env's bounds, [B, A].
    pub action: Tensor,
    /// log π(action | input) including the tanh and rescaling Jacobians, [B].
    pub log_prob: Tensor,
    /// Deterministic action `bound * tanh(mean)`, [B, A].
    pub mean_action: Tensor,
}

impl TanhGaussianActor {
    pub fn new(p: nn::Path, input: i64, hidden: &[i64], act_dim: i64, bound: f64) -> TanhGaussianActor {
        let last = *hidden.last().expect("actor needs at least one hidden layer");
        let trunk_hidden = &hidden[..hidden.len() - 1];
        TanhGaussianActor {
            trunk: Mlp::new(&p / "trunk", input, trunk_hidden, last, Activation::Relu, LinearInit::Default, LinearInit::Default),
            mean: linear(&p / "mean", last, act_dim, LinearInit::Default),
            log_std: linear(&p / "log_std", last, act_dim, LinearInit::Default),
            bound,
        }
    }

    /// Mean and (squashed) log-std of the pre-tanh Gaussian.
    pub fn dist(&self, x: &Tensor) -> (Tensor, Tensor) {
        let h = self.trunk.forward(x).relu();
        let mean = self.mean.forward(&h);
        let log_std = self.log_std.forward(&h).tanh();
        let log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1.0);
        (mean, log_std)
    }

    /// Reparameterised sample.
    pub fn sample(&self, x: &Tensor) -> ActorSample {
        let (mean, log_std) = self.dist(x);
        let std = log_std.exp();
        let u = &mean + &std * mean.randn_like();
        let log_prob = self.log_prob_pre_tanh(&u, &mean, &log_std);
        ActorSample { action: self.squash(&u), log_prob, mean_action: self.squash(&mean) }
    }

    /// The action of a pre-tanh value (the deterministic action of a mean): bound · tanh(u).
    pub fn squash(&self, u: &Tensor) -> Tensor {
        u.tanh() * self.bound
    }

    /// log π(action | x) of a given in-bounds action (clamped away from ±bound).
    pub fn log_prob(&self, x: &Tensor, action: &Tensor) -> Tensor {
        let (mean, log_std) = self.dist(x);
        let y = (action / self.bound).clamp(-1.0 + 1e-6, 1.0 - 1e-6);
        let u: Tensor = y.atanh();
        self.log_prob_pre_tanh(&u, &mean, &log_std)
    }

    /// Gaussian log-density of u minus log|d(bound·tanh u)/du| (with CleanRL's 1e-6 guard).
    fn log_prob_pre_tanh(&self, u: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
        let gauss = gaussian_log_prob(u, mean, log_std);
        let y = u.tanh();
        let jac = (y.square().neg() + 1.0).g_mul_scalar(self.bound).g_add_scalar(1e-6).log();
        (gauss - jac).sum_dim_intlist(-1, false, Kind::Float)
    }
}

/// Per-column mean and std of `inputs` `[N, f]` (population std), a std below `floor` replaced
/// by 1 so that a constant column passes unscaled: the input standardisation of the dynamics
/// models and of the context encoder.
pub fn mean_std(inputs: &Tensor, floor: f64) -> (Tensor, Tensor) {
    let std = inputs.std_dim(0, false, false);
    (inputs.mean_dim(0, false, Kind::Float), std.where_self(&std.ge(floor), &std.ones_like()))
}

/// Elementwise log N(x; mean, exp(log_std)^2).
pub fn gaussian_log_prob(x: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
    let z = (x - mean) / log_std.exp();
    -0.5 * z.square() - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()
}

/// Twin Q critics Q1, Q2 (`q1.layers.*`, `q2.layers.*`) on concat(input, action).
#[derive(Debug)]
pub struct TwinQ {
    pub q1: Mlp,
    pub q2: Mlp,
}

impl TwinQ {
    pub fn new(p: nn::Path, input: i64, act_dim: i64, hidden: &[i64]) -> TwinQ {
        let mk = |name: &str| Mlp::new(&p / name, input + act_dim, hidden, 1, Activation::Relu, LinearInit::Default, LinearInit::Default);
        TwinQ { q1: mk("q1"), q2: mk("q2") }
    }

    /// Both critics' values, each [B].
    pub fn forward(&self, x: &Tensor, action: &Tensor) -> (Tensor, Tensor) {
        let xa = Tensor::cat(&[x, action], -1);
        (self.q1.forward(&xa).squeeze_dim(-1), self.q2.forward(&xa).squeeze_dim(-1))
    }
}

/// `E` independent linear layers in one batched matmul (OfflineRL-Kit `EnsembleLinear`): weight
/// `[E, in, out]`, bias `[E, 1, out]`, input `[E, B, in]` (or `[B, in]`, broadcast to every member).
#[derive(Debug)]
pub struct EnsembleLinear {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl EnsembleLinear {
    /// Weights as OfflineRL-Kit's `trunc_normal_(std=1/(2 sqrt(in)))`, whose default cut-offs are
    /// the absolute values ±2 (far outside ±σ here), zero bias.
    pub fn new(p: nn::Path, members: i64, input: i64, output: i64) -> EnsembleLinear {
        let std = 1.0 / (2.0 * (input as f64).sqrt());
        let weight = p.var("weight", &[members, input, output], Init::Randn { mean: 0.0, stdev: std });
        tch::no_grad(|| {
            let _ = weight.shallow_clone().clamp_(-2.0, 2.0);
        });
        let bias = p.var("bias", &[members, 1, output], Init::Const(0.0));
        EnsembleLinear { weight, bias }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        // A shared [B, in] input is expanded (a view) rather than broadcast by `matmul`, which
        // copies it per member and adds the bias in a second pass (2x slower for a planner batch).
        let x = if x.dim() == 2 { x.expand([self.weight.size()[0], -1, -1], false) } else { x.shallow_clone() };
        self.bias.baddbmm(&x, &self.weight, 1.0, 1.0)
    }

    /// Forward of one member only (for tests and single-model rollouts).
    pub fn forward_member(&self, x: &Tensor, member: i64) -> Tensor {
        x.matmul(&self.weight.get(member)) + self.bias.get(member)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn mlp_names_match_a_pytorch_module_list() {
        let vs = nn::VarStore::new(Device::Cpu);
        let m = Mlp::new(vs.root() / "net", 3, &[8, 8], 2, Activation::Tanh, LinearInit::Orthogonal { gain: 2f64.sqrt() }, LinearInit::Orthogonal { gain: 0.01 });
        let mut names: Vec<_> = vs.variables().keys().cloned().collect();
        names.sort();
        assert_eq!(names, ["net.layers.0.bias", "net.layers.0.weight", "net.layers.1.bias", "net.layers.1.weight", "net.layers.2.bias", "net.layers.2.weight"]);
        assert_eq!(vs.variables()["net.layers.0.weight"].size(), [8, 3]);
        assert_eq!(m.forward(&Tensor::zeros([5, 3], (Kind::Float, Device::Cpu))).size(), [5, 2]);
        // Orthogonal init: W W^T = gain^2 I for the square hidden layer.
        let w = &vs.variables()["net.layers.1.weight"];
        let eye = Tensor::eye(8, (Kind::Float, Device::Cpu)) * 2.0;
        assert!(bool::try_from(w.matmul(&w.tr()).allclose(&eye, 1e-4, 1e-4, false)).unwrap());
    }

    /// log π(y) against a numerical density: the probability of [y, y+h] from the Gaussian CDF of
    /// atanh(y / bound), divided by h.
    #[test]
    fn tanh_gaussian_log_prob_matches_numerical_density() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let bound = 3.0;
        let actor = TanhGaussianActor::new(vs.root(), 2, &[16, 16], 1, bound);
        let x = Tensor::from_slice(&[0.3f32, -0.7]).view([1, 2]);
        let (mean, log_std) = actor.dist(&x);
        let (mu, sigma) = (f64::try_from(mean).unwrap(), f64::try_from(log_std.exp()).unwrap());
        let cdf = |y: f64| {
            let u = (y / bound).atanh();
            0.5 * (1.0 + erf((u - mu) / (sigma * 2f64.sqrt())))
        };
        let h = 1e-4;
        for &y in &[-2.5, -1.0, -0.1, 0.0, 0.4, 1.7, 2.8] {
            let numeric = ((cdf(y + h / 2.0) - cdf(y - h / 2.0)) / h).ln();
            let a = Tensor::from_slice(&[y as f32]).view([1, 1]);
            let lp = f64::try_from(actor.log_prob(&x, &a)).unwrap();
            assert!((lp - numeric).abs() < 2e-3, "y={y}: log_prob {lp} numeric {numeric}");
        }
        // Samples are in bounds and their returned log-prob equals log_prob() of the same action.
        let xs = x.repeat([256, 1]);
        let s = actor.sample(&xs);
        assert!(bool::try_from(s.action.abs().le(bound).all()).unwrap());
        let again = actor.log_prob(&xs, &s.action);
        let ok = s.log_prob.isclose(&again, 1e-2, 1e-2, false).to_kind(Kind::Float).mean(Kind::Float);
        assert!(f64::try_from(ok).unwrap() > 0.97);
    }

    /// erf by Simpson's rule on exp(-t^2): ~1e-12 accurate here, no special-function crate needed.
    fn erf(x: f64) -> f64 {
        let n = 2000;
        let h = x / n as f64;
        let f = |t: f64| (-t * t).exp();
        let mut s = f(0.0) + f(x);
        for i in 1..n {
            s += f(i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
        }
        s * h / 3.0 * 2.0 / std::f64::consts::PI.sqrt()
    }

    #[test]
    fn ensemble_linear_batched_forward_equals_per_member_forward() {
        let vs = nn::VarStore::new(Device::Cpu);
        let l = EnsembleLinear::new(vs.root() / "l", 5, 3, 4);
        let x = Tensor::randn([5, 7, 3], (Kind::Float, Device::Cpu));
        let y = l.forward(&x);
        for e in 0..5 {
            let ye = l.forward_member(&x.get(e), e);
            assert!(bool::try_from(y.get(e).allclose(&ye, 1e-5, 1e-6, false)).unwrap());
        }
        // A [B, in] input goes to every member.
        let x2 = Tensor::randn([7, 3], (Kind::Float, Device::Cpu));
        let y2 = l.forward(&x2);
        assert_eq!(y2.size(), [5, 7, 4]);
        assert!(bool::try_from(y2.get(2).allclose(&l.forward_member(&x2, 2), 1e-5, 1e-6, false)).unwrap());
    }
}
