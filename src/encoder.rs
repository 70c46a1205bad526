//! Context encoders φ (paper Eq. 1: z_t = φ(c_t)) over the last K transitions (s, a, s' - s) seen
//! before acting at step t. A Transformer encoder (default) and a MAPLE-style GRU.
//!
//! Both read a right-aligned window `[N, K, f]` with a validity mask `[N, K]`: at the start of an
//! episode (t < K) the left slots are padding and are masked out, so they cannot influence z.
//! Training and run time use the same windows, so what the policy sees when it acts is exactly
//! what it was trained on.

use serde::{Deserialize, Serialize};
use crate::nn::{linear, LinearInit};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    Transformer,
    Gru,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    pub kind: EncoderKind,
    /// K: transitions in the context window.
    pub context_len: i64,
    /// Dimension of z (MAPLE: 16).
    pub z_dim: i64,
    /// Transformer width, heads and blocks.
    pub d_model: i64,
    pub heads: i64,
    pub layers: i64,
    /// GRU hidden size (MAPLE: 128).
    pub gru_hidden: i64,
    /// Standardise each feature of (s, a, s' - s) by a mean and std fitted once on the first
    /// rehearsal (or offline) data and saved with the policy. Without it the features enter in
    /// the task's units, where MountainCar's Δv (~1e-3) is invisible next to x (~1).
    pub standardize_inputs: bool,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig { kind: EncoderKind::Transformer, context_len: 10, z_dim: 16, d_model: 32, heads: 2, layers: 1, gru_hidden: 128, standardize_inputs: false }
    }
}

/// Features of one transition: [s, a, s' - s].
pub fn transition_features(s: &Tensor, a: &Tensor, s_next: &Tensor) -> Tensor {
    Tensor::cat(&[s, a, &(s_next - s)], -1)
}

/// For every step t of segments `[B, T, f]`, the window of transitions t-K .. t-1 (those seen
/// before acting at t), right-aligned: windows `[B*T, K, f]` and validity `[B*T, K]`.
pub fn segment_windows(features: &Tensor, k: i64) -> (Tensor, Tensor) {
    let (b, t, f) = features.size3().expect("features must be [B, T, f]");
    let padded = features.constant_pad_nd([0, 0, k, 0]);
    // unfold: [B, T + 1, f, K]; window t spans padded t .. t+K-1 = original t-K .. t-1.
    let windows = padded.unfold(1, k, 1).narrow(1, 0, t).permute([0, 1, 3, 2]).reshape([b * t, k, f]);
    let steps = Tensor::arange(t, (Kind::Int64, features.device())).view([t, 1]);
    let slot = Tensor::arange(k, (Kind::Int64, features.device())).view([1, k]);
    let valid = slot.ge_tensor(&(-steps + k)).unsqueeze(0).expand([b, t, k], false).reshape([b * t, k]);
    (windows, valid)
}

/// Rolling per-trajectory windows of the last K transitions (s, a, s' - s), right-aligned, as the
/// policy sees them while acting (rehearsal rollouts and real environments alike).
pub struct ContextWindow {
    pub window: Tensor,
    pub valid: Tensor,
}

impl ContextWindow {
    /// `n` empty windows of `k` slots (at least one).
    pub fn new(n: i64, k: i64, feature_dim: i64, device: Device) -> ContextWindow {
        ContextWindow { window: Tensor::zeros([n, k.max(1), feature_dim], (Kind::Float, device)), valid: Tensor::zeros([n, k.max(1)], (Kind::Bool, device)) }
    }

    /// Appends one transition per trajectory (the oldest drops out).
    pub fn push(&mut self, feat: &Tensor) {
        let k = self.window.size()[1];
        self.window = Tensor::cat(&[self.window.narrow(1, 1, k - 1), feat.unsqueeze(1)], 1);
        let ones = Tensor::ones([feat.size()[0], 1], (Kind::Bool, feat.device()));
        self.valid = Tensor::cat(&[self.valid.narrow(1, 1, k - 1), ones], 1);
    }
}

#[derive(Debug)]
struct Block {
    ln1: nn::LayerNorm,
    qkv: nn::Linear,
    proj: nn::Linear,
    ln2: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    heads: i64,
}

impl Block {
    fn new(p: nn::Path, d: i64, heads: i64) -> Block {
        let ln = |n: &str| nn::layer_norm(&p / n, vec![d], Default::default());
        Block {
            ln1: ln("ln1"),
            qkv: linear(&p / "attn" / "qkv", d, 3 * d, LinearInit::Default),
            proj: linear(&p / "attn" / "proj", d, d, LinearInit::Default),
            ln2: ln("ln2"),
            fc1: linear(&p / "mlp" / "fc1", d, 4 * d, LinearInit::Default),
            fc2: linear(&p / "mlp" / "fc2", 4 * d, d, LinearInit::Default),
            heads,
        }
    }

    /// Pre-LN block over every slot; `allowed` is the boolean attention mask [N, 1, L, L].
    fn forward(&self, x: &Tensor, allowed: &Tensor) -> Tensor {
        // The batch size stays symbolic (-1) so a traced TorchScript export works for any batch.
        let (_, l, d) = x.size3().expect("[N, L, d]");
        let hd = d / self.heads;
        let qkv = self.qkv.forward(&self.ln1.forward(x)).view([-1, l, 3, self.heads, hd]).permute([2, 0, 3, 1, 4]);
        let att = Tensor::scaled_dot_product_attention(&qkv.get(0), &qkv.get(1), &qkv.get(2), Some(allowed), 0.0, false, None, false);
        let x = x + self.proj.forward(&att.transpose(1, 2).reshape([-1, l, d]));
        &x + self.feed_forward(&x)
    }

    /// The block's output at the last slot (the readout) alone, [N, d]: the same values as the
    /// last row of [`Block::forward`] with the mask of [`attention_mask`], for the q projection
    /// and the feed-forward of one token instead of L. The readout may attend to every valid key
    /// (`key_valid` [N, L]), and one query per head needs no attention kernel: its scores are a
    /// product summed over the head's channels, its output a weighted sum of the values over the
    /// slots (at one query over K + 1 keys the fused kernel's time is mostly set-up; the encoder
    /// is ~20 % faster this way, `results/bench.md`, session 38).
    fn forward_readout(&self, x: &Tensor, key_valid: &Tensor) -> Tensor {
        let (_, l, d) = x.size3().expect("[N, L, d]");
        let hd = d / self.heads;
        let h = self.ln1.forward(x);
        // qkv's output rows are [q | k | v].
        let project = |t: &Tensor, i: i64| t.linear(&self.qkv.ws.narrow(0, i * d, d), self.qkv.bs.as_ref().map(|b| b.narrow(0, i * d, d)));
        let q = project(&h.select(1, l - 1), 0).view([-1, 1, self.heads, hd]);
        let k = project(&h, 1).view([-1, l, self.heads, hd]);
        let v = project(&h, 2).view([-1, l, self.heads, hd]);
        // Scores [N, L, heads], softmax over the slots.
        let scores = (k * q).sum_dim_intlist(-1, false, Kind::Float) * (1.0 / (hd as f64).sqrt());
        let p = scores.masked_fill(&key_valid.logical_not().unsqueeze(-1), f64::NEG_INFINITY).softmax(1, Kind::Float);
        let att = (v * p.unsqueeze(-1)).sum_dim_intlist(1, false, Kind::Float).view([-1, d]);
        let x = x.select(1, l - 1) + self.proj.forward(&att);
        &x + self.feed_forward(&x)
    }

    fn feed_forward(&self, x: &Tensor) -> Tensor {
        self.fc2.forward(&self.fc1.forward(&self.ln2.forward(x)).gelu("none"))
    }
}

/// The boolean mask [N, 1, L, L] of a full block from the keys' validity [N, L]: causal (slot i
/// sees slots j <= i, i.e. earlier transitions) and padding (no invalid keys). The diagonal stays
/// allowed so padded query slots have a finite softmax; valid slots and the readout never attend
/// to them. The readout's row (the last) is `key_valid` itself.
fn attention_mask(key_valid: &Tensor) -> Tensor {
    let (_, l) = key_valid.size2().expect("key_valid must be [N, L]");
    let dev = key_valid.device();
    let causal = Tensor::ones([l, l], (Kind::Bool, dev)).tril(0);
    let eye = Tensor::eye(l, (Kind::Bool, dev));
    causal.unsqueeze(0).logical_and(&key_valid.unsqueeze(1)).logical_or(&eye.unsqueeze(0)).unsqueeze(1)
}

/// Transformer encoder: transition embedding + learned positional embedding, a learned readout
/// token after the K slots, pre-LN blocks with causal + padding masks, z = tanh(head(readout)).
#[derive(Debug)]
pub struct TransformerEncoder {
    embed: nn::Linear,
    pos_emb: Tensor,
    readout: Tensor,
    blocks: Vec<Block>,
    ln_f: nn::LayerNorm,
    head: nn::Linear,
}

impl TransformerEncoder {
    pub fn new(p: nn::Path, feature_dim: i64, cfg: &EncoderConfig) -> TransformerEncoder {
        let d = cfg.d_model;
        TransformerEncoder {
            embed: linear(&p / "embed", feature_dim, d, LinearInit::Default),
            pos_emb: p.var("pos_emb", &[cfg.context_len + 1, d], nn::Init::Randn { mean: 0.0, stdev: 0.02 }),
            readout: p.var("readout", &[1, 1, d], nn::Init::Randn { mean: 0.0, stdev: 0.02 }),
            blocks: (0..cfg.layers).map(|i| Block::new(&p / "blocks" / i, d, cfg.heads)).collect(),
            ln_f: nn::layer_norm(&p / "ln_f", vec![d], Default::default()),
            head: linear(&p / "head", d, cfg.z_dim, LinearInit::Default),
        }
    }

    pub fn forward(&self, window: &Tensor, valid: &Tensor) -> Tensor {
        let embedded = self.embed.forward(window);
        // Broadcasting (not sizes read here) gives the batch dimension, so tracing keeps it symbolic.
        let readout = embedded.narrow(1, 0, 1).zeros_like() + &self.readout;
        let mut h = Tensor::cat(&[embedded, readout], 1) + &self.pos_emb;
        let key_valid = Tensor::cat(&[valid.shallow_clone(), valid.narrow(1, 0, 1).ones_like()], 1);
        // Every block but the last runs on all slots; the last computes the readout row alone.
        let Some((last, full)) = self.blocks.split_last() else {
            return self.readout_z(&h.select(1, -1));
        };
        if !full.is_empty() {
            let allowed = attention_mask(&key_valid);
            for b in full {
                h = b.forward(&h, &allowed);
            }
        }
        self.readout_z(&last.forward_readout(&h, &key_valid))
    }

    /// z = tanh(head(ln_f(readout))) from the readout row [N, d].
    fn readout_z(&self, readout: &Tensor) -> Tensor {
        self.head.forward(&self.ln_f.forward(readout)).tanh()
    }
}

/// MAPLE-style GRU over the window (PyTorch `nn.GRU` parameter names), padded slots skipped by
/// keeping the hidden state, z = tanh(head(h_K)).
#[derive(Debug)]
pub struct GruEncoder {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    head: nn::Linear,
    hidden: i64,
}

impl GruEncoder {
    pub fn new(p: nn::Path, feature_dim: i64, cfg: &EncoderConfig) -> GruEncoder {
        let h = cfg.gru_hidden;
        let bound = 1.0 / (h as f64).sqrt();
        let init = nn::Init::Uniform { lo: -bound, up: bound };
        let g = &p / "gru";
        GruEncoder {
            w_ih: g.var("weight_ih_l0", &[3 * h, feature_dim], init),
            w_hh: g.var("weight_hh_l0", &[3 * h, h], init),
            b_ih: g.var("bias_ih_l0", &[3 * h], init),
            b_hh: g.var("bias_hh_l0", &[3 * h], init),
            head: linear(&p / "head", h, cfg.z_dim, LinearInit::Default),
            hidden: h,
        }
    }

    pub fn forward(&self, window: &Tensor, valid: &Tensor) -> Tensor {
        let (_, k, _) = window.size3().expect("window must be [N, K, f]");
        let mut h = window.select(1, 0).narrow(-1, 0, 1).zeros_like().repeat([1, self.hidden]);
        for i in 0..k {
            let next = window.select(1, i).gru_cell(&h, &self.w_ih, &self.w_hh, Some(&self.b_ih), Some(&self.b_hh));
            h = next.where_self(&valid.select(1, i).unsqueeze(1), &h);
        }
        self.head.forward(&h).tanh()
    }
}

/// The configured encoder network.
#[derive(Debug)]
pub enum EncoderNet {
    Transformer(TransformerEncoder),
    Gru(GruEncoder),
}

/// The configured context encoder, with the optional feature standardisation in front of it.
#[derive(Debug)]
pub struct ContextEncoder {
    net: EncoderNet,
    /// (mean, std) of the transition features (`input_mean`, `input_std`, not trained).
    scaler: Option<(Tensor, Tensor)>,
}

impl ContextEncoder {
    pub fn new(p: nn::Path, feature_dim: i64, cfg: &EncoderConfig) -> ContextEncoder {
        let scaler = cfg.standardize_inputs.then(|| (p.zeros_no_train("input_mean", &[feature_dim]), p.ones_no_train("input_std", &[feature_dim])));
        let net = match cfg.kind {
            EncoderKind::Transformer => EncoderNet::Transformer(TransformerEncoder::new(p, feature_dim, cfg)),
            EncoderKind::Gru => EncoderNet::Gru(GruEncoder::new(p, feature_dim, cfg)),
        };
        ContextEncoder { net, scaler }
    }

    /// Fits the standardisation to transition features `[N, f]` (std floored at 1e-6 → 1, so a
    /// constant feature passes unscaled); a no-op without `standardize_inputs`.
    pub fn fit_scaler(&self, features: &Tensor) {
        if let Some((mean, std)) = &self.scaler {
            let (m, s) = crate::nn::mean_std(features, 1e-6);
            tch::no_grad(|| {
                let _ = mean.shallow_clone().copy_(&m);
                let _ = std.shallow_clone().copy_(&s);
            });
        }
    }

    /// z for each window: `[N, K, f]`, `[N, K]` → `[N, z_dim]`.
    pub fn forward(&self, window: &Tensor, valid: &Tensor) -> Tensor {
        let window = match &self.scaler {
            Some((mean, std)) => (window - mean) / std,
            None => window.shallow_clone(),
        };
        match &self.net {
            EncoderNet::Transformer(t) => t.forward(&window, valid),
            EncoderNet::Gru(g) => g.forward(&window, valid),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn encoders() -> Vec<(nn::VarStore, ContextEncoder)> {
        // The two-block Transformer also runs a full (every-slot) block before the last one.
        [(EncoderKind::Transformer, 1), (EncoderKind::Transformer, 2), (EncoderKind::Gru, 1)]
            .into_iter()
            .map(|(kind, layers)| {
                let vs = nn::VarStore::new(Device::Cpu);
                let cfg = EncoderConfig { kind, context_len: 4, gru_hidden: 16, d_model: 16, heads: 2, layers, ..Default::default() };
                let e = ContextEncoder::new(vs.root() / "encoder", 5, &cfg);
                (vs, e)
            })
            .collect()
    }

    /// The readout-only block (its own attention arithmetic) against the full block's fused
    /// attention kernel, with padded slots, in values and in gradients.
    #[test]
    fn the_readout_block_gives_the_full_blocks_last_row() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let block = Block::new(vs.root() / "b", 8, 2);
        let x = Tensor::randn([4, 6, 8], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let key_valid = Tensor::from_slice(&[true, true, true, true, true, true, false, false, true, true, true, true, false, false, false, false, false, true, false, true, false, true, false, true]).view([4, 6]);
        let full = block.forward(&x, &attention_mask(&key_valid));
        let last = block.forward_readout(&x, &key_valid);
        assert_eq!(last.size(), [4, 8]);
        assert!(bool::try_from(last.allclose(&full.select(1, 5), 1e-6, 1e-6, false)).unwrap());
        // The other rows differ from it (the comparison can fail).
        assert!(!bool::try_from(last.allclose(&full.select(1, 4), 1e-3, 1e-3, false)).unwrap());
        let grads = |y: &Tensor| {
            let g = Tensor::run_backward(&[(y * y).sum(Kind::Float)], &[&x], true, false);
            g[0].shallow_clone()
        };
        assert!(bool::try_from(grads(&last).allclose(&grads(&full.select(1, 5)), 1e-5, 1e-6, false)).unwrap());
        // Invalid slots get no gradient through the readout's attention.
        let gx = grads(&last);
        assert_eq!(f64::try_from(gx.get(2).narrow(0, 0, 5).abs().sum(Kind::Float)).unwrap(), 0.0);
    }

    #[test]
    fn windows_hold_exactly_the_earlier_transitions() {
        let f = Tensor::arange(6, (Kind::Float, Device::Cpu)).view([1, 6, 1]) + 1.0;
        let (w, v) = segment_windows(&f, 3);
        assert_eq!(w.size(), [6, 3, 1]);
        let w: Vec<f32> = Vec::try_from(w.reshape([-1])).unwrap();
        let v: Vec<bool> = Vec::try_from(v.reshape([-1])).unwrap();
        // t = 0: nothing seen; t = 2: transitions 0, 1; t = 5: transitions 2, 3, 4.
        assert_eq!(&v[0..3], &[false, false, false]);
        assert_eq!(&v[6..9], &[false, true, true]);
        assert_eq!(&w[7..9], &[1.0, 2.0]);
        assert_eq!(&w[15..18], &[3.0, 4.0, 5.0]);
        assert!(v[15..18].iter().all(|&b| b));
    }

    #[test]
    fn z_at_step_t_does_not_see_later_transitions() {
        tch::manual_seed(1);
        for (_vs, enc) in encoders() {
            let seg = Tensor::randn([2, 8, 5], (Kind::Float, Device::Cpu));
            let (w, v) = segment_windows(&seg, 4);
            let z = enc.forward(&w, &v).view([2, 8, -1]);
            // Change transitions 5.. : z at steps 0..=5 (which act before seeing them) is unchanged.
            let changed = seg.copy();
            let _ = changed.narrow(1, 5, 3).copy_(&Tensor::randn([2, 3, 5], (Kind::Float, Device::Cpu)));
            let (w2, v2) = segment_windows(&changed, 4);
            let z2 = enc.forward(&w2, &v2).view([2, 8, -1]);
            assert!(bool::try_from(z.narrow(1, 0, 6).allclose(&z2.narrow(1, 0, 6), 1e-6, 1e-6, false)).unwrap(), "{enc:?}");
            // ... and z at step 6 does change (the test can fail).
            assert!(!bool::try_from(z.select(1, 6).allclose(&z2.select(1, 6), 1e-4, 1e-4, false)).unwrap());
        }
    }

    #[test]
    fn padding_is_ignored_for_short_histories() {
        tch::manual_seed(2);
        for (_vs, enc) in encoders() {
            let w = Tensor::randn([3, 4, 5], (Kind::Float, Device::Cpu));
            let v = Tensor::from_slice(&[false, false, true, true, false, false, false, true, false, false, false, false]).view([3, 4]);
            let z = enc.forward(&w, &v);
            // Garbage in the padded slots changes nothing.
            let garbage = w.where_self(&v.unsqueeze(-1), &(Tensor::randn([3, 4, 5], (Kind::Float, Device::Cpu)) * 100.0));
            let z2 = enc.forward(&garbage, &v);
            assert!(bool::try_from(z.allclose(&z2, 1e-5, 1e-5, false)).unwrap(), "{enc:?}");
            assert!(bool::try_from(z.isfinite().all()).unwrap());
            // The empty window (t = 0) gives a finite z of the configured size.
            assert_eq!(z.size(), [3, 16]);
        }
    }

    /// With `standardize_inputs` a refit scaler makes z independent of each feature's units
    /// (only the scaler's variables are added); without it nothing is added and units matter.
    #[test]
    fn standardised_inputs_do_not_depend_on_the_features_units() {
        let units = Tensor::from_slice(&[1.0f32, 1e-3, 50.0, 2e-4, 1.0]);
        let offset = Tensor::from_slice(&[0.0f32, 3.0, -1.0, 0.0, 0.5]);
        for standardize in [true, false] {
            for kind in [EncoderKind::Transformer, EncoderKind::Gru] {
                tch::manual_seed(5);
                let vs = nn::VarStore::new(Device::Cpu);
                let cfg = EncoderConfig { kind, context_len: 4, gru_hidden: 16, d_model: 16, heads: 2, standardize_inputs: standardize, ..Default::default() };
                let enc = ContextEncoder::new(vs.root() / "encoder", 5, &cfg);
                let vars = vs.variables();
                assert_eq!(vars.contains_key("encoder.input_mean") && vars.contains_key("encoder.input_std"), standardize);
                let data = Tensor::randn([200, 5], (Kind::Float, Device::Cpu)) * 2.0 + 1.0;
                let w = Tensor::randn([3, 4, 5], (Kind::Float, Device::Cpu));
                let v = Tensor::ones([3, 4], (Kind::Bool, Device::Cpu));
                enc.fit_scaler(&data);
                let z = enc.forward(&w, &v);
                enc.fit_scaler(&(&data * &units + &offset));
                let z_units = enc.forward(&(&w * &units + &offset), &v);
                let same = bool::try_from(z.allclose(&z_units, 1e-4, 1e-4, false)).unwrap();
                assert_eq!(same, standardize, "{kind:?}, standardize {standardize}");
            }
        }
    }
}
