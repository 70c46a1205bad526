"""Load a policy exported by `redm export` (TorchScript) and act with it in a gymnasium env.

    import sys; sys.path.insert(0, "scripts")
    from redm_policy import RedmPolicy
    policy = RedmPolicy("runs/.../export")          # folder with policy.pt and policy.json
    policy.reset()
    action = policy.act(obs)                         # keeps the rolling context window itself

To train further in Python, `RedmActor` is the same policy as a plain `torch.nn.Module` whose
`state_dict()` keys are the names in `policy_weights.safetensors` (the traced module holds its
weights as constants):

    from redm_policy import RedmActor
    actor = RedmActor.from_export("runs/.../export")  # trainable parameters, same outputs as policy.pt

Command line (used by redm's parity tests):
`python scripts/redm_policy.py EXPORT_DIR INPUTS.json OUT.json [--nn-module]` evaluates policy.pt on
the obs/window/valid arrays in INPUTS.json and writes its outputs as "output"; with `--nn-module`
also those of `RedmActor` loaded from the safetensors weights, as "nn_module_output".
"""

import argparse
import json
import math
import os
import sys

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class RedmPolicy:
    def __init__(self, export_dir):
        with open(os.path.join(export_dir, "policy.json")) as f:
            self.spec = json.load(f)
        self.module = torch.jit.load(os.path.join(export_dir, "policy.pt"))
        self.k = max(1, self.spec["context_len"])
        self.feature_dim = self.spec["inputs"]["window"]["shape"][2]
        self.act_dim = self.spec["output"]["shape"][1] // 3
        self.reset()

    def reset(self):
        """Starts an episode: empties the context window."""
        self.window = np.zeros((self.k, self.feature_dim), dtype=np.float32)
        self.valid = np.zeros(self.k, dtype=np.float32)
        self.last = None

    def observe(self, obs):
        """`obs` as float32 after the previous step's transition (s, a, obs - s) enters the window."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        if self.last is not None:
            s, a = self.last
            feat = np.concatenate([s, a, obs - s])
            self.window = np.concatenate([self.window[1:], feat[None]], 0)
            self.valid = np.concatenate([self.valid[1:], [1.0]]).astype(np.float32)
        return obs

    def act(self, obs):
        """Deterministic action for `obs`; the previous (obs, action, obs) enters the window."""
        obs = self.observe(obs)
        with torch.no_grad():
            out = self.module(torch.from_numpy(obs[None]), torch.from_numpy(self.window[None]), torch.from_numpy(self.valid[None]))
        action = out[0, : self.act_dim].numpy()
        self.last = (obs, action)
        return action


# safetensors dtypes as little-endian numpy dtypes.
_DTYPES = {"F64": "<f8", "F32": "<f4", "F16": "<f2", "I64": "<i8", "I32": "<i4", "I16": "<i2", "I8": "i1", "U8": "u1", "BOOL": "?"}


def load_safetensors(path):
    """Tensors of a safetensors file by name (no `safetensors` package needed): an 8-byte
    little-endian header length, a JSON header {name: {dtype, shape, data_offsets}} with offsets
    into the bytes after the header, then those bytes."""
    with open(path, "rb") as f:
        raw = f.read()

    def bad(why):
        return ValueError(f"{path}: not a readable safetensors file ({why}); truncated, or not written by redm export?")

    if len(raw) < 8:
        raise bad(f"{len(raw)} bytes, shorter than the 8-byte header length")
    n = int.from_bytes(raw[:8], "little")
    if 8 + n > len(raw):
        raise bad(f"header of {n} bytes but only {len(raw) - 8} follow")
    try:
        header = json.loads(raw[8 : 8 + n])
    except ValueError as e:
        raise bad(f"header is not JSON: {e}") from None
    data = memoryview(raw)[8 + n :]
    tensors = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype = np.dtype(_DTYPES[info["dtype"]])
            shape = [int(d) for d in info["shape"]]
            start, end = (int(o) for o in info["data_offsets"])
        except (KeyError, TypeError, ValueError) as e:
            raise bad(f"tensor {name}: bad header entry {info!r} ({e!r})") from None
        if not 0 <= start <= end <= len(data) or end - start != math.prod(shape) * dtype.itemsize:
            raise bad(f"tensor {name} of shape {shape} ({info['dtype']}) claims bytes {start}..{end} of {len(data)}")
        # A native-order copy: frombuffer's view is read-only and may be byte-swapped.
        array = np.frombuffer(data[start:end], dtype=dtype).astype(dtype.newbyteorder("="))
        tensors[name] = torch.from_numpy(array.reshape(shape))
    return tensors


class Mlp(nn.Module):
    """redm's `nn::Mlp` with ReLU: `layers.0 .. layers.n`, no activation after the last."""

    def __init__(self, dims):
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(dims[:-1], dims[1:]))

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i + 1 < len(self.layers):
                x = torch.relu(x)
        return x


class TanhGaussianActor(nn.Module):
    """redm's `nn::TanhGaussianActor`: ReLU trunk, `mean` and `log_std` heads, the log-std squashed
    by tanh into [log_std_min, log_std_max]; actions are bound * tanh(mean)."""

    def __init__(self, input_dim, hidden, act_dim, bound, log_std_min, log_std_max):
        super().__init__()
        self.trunk = Mlp([input_dim, *hidden])
        self.mean = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)
        self.bound, self.log_std_min, self.log_std_max = bound, log_std_min, log_std_max

    def forward(self, x):
        """Mean and log-std of the pre-tanh Gaussian."""
        h = torch.relu(self.trunk(x))
        log_std = torch.tanh(self.log_std(h))
        return self.mean(h), self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (log_std + 1.0)


class SelfAttention(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.heads = heads

    def forward(self, x, allowed):
        n, l, d = x.shape
        # The 3d outputs of qkv are [q | k | v], each split into heads.
        q, k, v = self.qkv(x).view(n, l, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
        return self.proj(att.transpose(1, 2).reshape(n, l, d))

    def forward_readout(self, x, key_valid):
        """The last slot's row alone, [N, d] (redm's `Block::forward_readout`): one query per head,
        its scores a product summed over the head's channels, softmax over the valid slots."""
        n, l, d = x.shape
        hd = d // self.heads
        wq, wk, wv = self.qkv.weight.split(d)
        bq, bk, bv = self.qkv.bias.split(d)
        q = F.linear(x[:, -1], wq, bq).view(n, 1, self.heads, hd)
        k = F.linear(x, wk, bk).view(n, l, self.heads, hd)
        v = F.linear(x, wv, bv).view(n, l, self.heads, hd)
        scores = (k * q).sum(-1) / math.sqrt(hd)
        p = scores.masked_fill(~key_valid[..., None], float("-inf")).softmax(1)
        return self.proj((v * p[..., None]).sum(1).view(n, d))


class FeedForward(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.fc1 = nn.Linear(d, 4 * d)
        self.fc2 = nn.Linear(4 * d, d)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """Pre-LN transformer block (LayerNorm eps 1e-5, exact GELU)."""

    def __init__(self, d, heads):
        super().__init__()
        self.ln1 = nn.LayerNorm(d, eps=1e-5)
        self.attn = SelfAttention(d, heads)
        self.ln2 = nn.LayerNorm(d, eps=1e-5)
        self.mlp = FeedForward(d)

    def forward(self, x, allowed):
        x = x + self.attn(self.ln1(x), allowed)
        return x + self.mlp(self.ln2(x))

    def forward_readout(self, x, key_valid):
        """The last slot's output alone, [N, d]: the full block's last row for a third of the
        query projections and a feed-forward on one token."""
        x = x[:, -1] + self.attn.forward_readout(self.ln1(x), key_valid)
        return x + self.mlp(self.ln2(x))


class ContextEncoder(nn.Module):
    """What both encoders share: redm's `encoder.standardize_inputs`, (feature - input_mean) /
    input_std before the network (buffers fitted by redm, loaded from the weights)."""

    def __init__(self, feature_dim, cfg):
        super().__init__()
        self.standardize = bool(cfg.get("standardize_inputs", False))
        if self.standardize:
            self.register_buffer("input_mean", torch.zeros(feature_dim))
            self.register_buffer("input_std", torch.ones(feature_dim))

    def scale(self, window):
        return (window - self.input_mean) / self.input_std if self.standardize else window


class TransformerEncoder(ContextEncoder):
    """redm's `encoder::TransformerEncoder`: embedded transitions and a learned readout token after
    the K slots, plus positional embeddings; causal attention that never attends to empty slots
    (each slot still sees itself, so empty query slots stay finite); z = tanh(head(readout))."""

    def __init__(self, feature_dim, cfg):
        super().__init__(feature_dim, cfg)
        d = cfg["d_model"]
        self.embed = nn.Linear(feature_dim, d)
        self.pos_emb = nn.Parameter(torch.randn(cfg["context_len"] + 1, d) * 0.02)
        self.readout = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.blocks = nn.ModuleList(Block(d, cfg["heads"]) for _ in range(cfg["layers"]))
        self.ln_f = nn.LayerNorm(d, eps=1e-5)
        self.head = nn.Linear(d, cfg["z_dim"])

    def forward(self, window, valid):
        n, k, _ = window.shape
        tokens = torch.cat([self.embed(self.scale(window)), self.readout.expand(n, 1, -1)], 1) + self.pos_emb
        key_valid = torch.cat([valid, valid.new_ones(n, 1)], 1)
        h = tokens
        if len(self.blocks) > 1:
            causal = torch.ones(k + 1, k + 1, dtype=torch.bool, device=window.device).tril()
            eye = torch.eye(k + 1, dtype=torch.bool, device=window.device)
            allowed = ((causal[None] & key_valid[:, None, :]) | eye[None])[:, None]
            for block in self.blocks[:-1]:
                h = block(h, allowed)
        h = self.blocks[-1].forward_readout(h, key_valid) if len(self.blocks) else h[:, -1]
        return torch.tanh(self.head(self.ln_f(h)))


class GruEncoder(ContextEncoder):
    """redm's `encoder::GruEncoder`: a GRU over the window that keeps its hidden state through
    empty slots, z = tanh(head(h_K))."""

    def __init__(self, feature_dim, cfg):
        super().__init__(feature_dim, cfg)
        self.gru = nn.GRU(feature_dim, cfg["gru_hidden"], batch_first=True)
        self.head = nn.Linear(cfg["gru_hidden"], cfg["z_dim"])

    def forward(self, window, valid):
        window = self.scale(window)
        h = window.new_zeros(1, window.shape[0], self.gru.hidden_size)
        for i in range(window.shape[1]):
            _, step = self.gru(window[:, i : i + 1], h)
            h = torch.where(valid[None, :, i : i + 1], step, h)
        return torch.tanh(self.head(h[0]))


class RedmActor(nn.Module):
    """The exported policy (context encoder + actor) as a trainable module, rebuilt from
    policy.json's `architecture`: `forward(obs, window, valid)` returns what policy.pt returns,
    [B, 3a] = [action | mean | log_std], and `state_dict()` keys are the safetensors names."""

    def __init__(self, spec):
        super().__init__()
        arch = spec["architecture"]
        obs_dim = spec["inputs"]["obs"]["shape"][1]
        feature_dim = spec["inputs"]["window"]["shape"][2]
        act_dim = spec["output"]["shape"][1] // 3
        enc = arch["encoder"]
        if enc is None:
            self.encoder, z_dim = None, 0
        elif enc["kind"] in ("transformer", "gru"):
            self.encoder = (TransformerEncoder if enc["kind"] == "transformer" else GruEncoder)(feature_dim, enc)
            z_dim = enc["z_dim"]
        else:
            raise ValueError(f"unknown encoder kind {enc['kind']!r} in policy.json")
        a = arch["actor"]
        self.actor = TanhGaussianActor(obs_dim + z_dim, a["hidden"], act_dim, spec["action_bound"], a["log_std_min"], a["log_std_max"])
        # `sac.mirror_policy`: the deployed policy is the mirror-symmetric part (redm's
        # `Sac::deployed_dist`); signs of obs and action, the window's (s, a, s' - s) from them.
        mirror = spec.get("mirror")
        self.mirror = None
        if mirror is not None:
            obs_s, act_s = torch.tensor(mirror["obs"], dtype=torch.float32), torch.tensor(mirror["act"], dtype=torch.float32)
            self.mirror = (obs_s, act_s, torch.cat([obs_s, act_s, obs_s]))

    @classmethod
    def from_export(cls, export_dir):
        """The module of `redm export`'s folder with its weights loaded (every name must match)."""
        with open(os.path.join(export_dir, "policy.json")) as f:
            spec = json.load(f)
        module = cls(spec)
        module.load_state_dict(load_safetensors(os.path.join(export_dir, spec["weights"])), strict=True)
        return module

    def dist(self, obs, window, valid):
        """The actor's pre-tanh (mean, log-std) at obs with its context window."""
        x = obs
        if self.encoder is not None:
            x = torch.cat([obs, self.encoder(window, valid > 0.5)], -1)
        return self.actor(x)

    def forward(self, obs, window, valid):
        """valid: float 0/1 (as policy.pt takes it) or bool."""
        mean, log_std = self.dist(obs, window, valid)
        if self.mirror is not None:
            obs_s, act_s, feat_s = self.mirror
            mean_m, log_std_m = self.dist(obs * obs_s, window * feat_s, valid)
            mean, log_std = 0.5 * (mean + act_s * mean_m), 0.5 * (log_std + log_std_m)
        return torch.cat([self.actor.bound * torch.tanh(mean), mean, log_std], -1)


def main():
    parser = argparse.ArgumentParser(description="Evaluate an exported redm policy on given inputs.")
    parser.add_argument("export_dir")
    parser.add_argument("inputs", help="JSON with obs [B, o], window [B, K, f] and valid [B, K]")
    parser.add_argument("out", help="JSON written with the outputs [B, 3a]")
    parser.add_argument("--nn-module", action="store_true", help="also evaluate RedmActor loaded from the safetensors weights")
    args = parser.parse_args()
    with open(args.inputs) as f:
        x = json.load(f)
    inputs = [torch.tensor(np.asarray(x[k], dtype=np.float32)) for k in ("obs", "window", "valid")]
    modules = {"output": torch.jit.load(os.path.join(args.export_dir, "policy.pt"))}
    if args.nn_module:
        try:
            modules["nn_module_output"] = RedmActor.from_export(args.export_dir)
        except (OSError, ValueError, RuntimeError) as e:
            sys.exit(f"redm_policy.py: {e}")
    with torch.no_grad():
        result = {key: module(*inputs).tolist() for key, module in modules.items()}
    with open(args.out, "w") as f:
        json.dump(result, f)


if __name__ == "__main__":
    main()
