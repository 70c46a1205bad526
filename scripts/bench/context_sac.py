"""Reference for `redm bench context-sac`: redm's context-SAC update (`rl/sac.rs`) in eager PyTorch.

Same architecture and update as redm: a Transformer or GRU encoder (the modules of
scripts/redm_policy.py, the GRU stepped with a GRU cell as redm does) reads the window of the K
transitions before s; actor and twin critics take [s, z]. The encoder belongs to the critic and is
trained through the critic loss; the target critics have a Polyak copy of it; the actor reads the
critic's z detached and its loss takes no critic weight gradients. The buffer sampling builds the
windows from episode starts with the same index arithmetic as `rl/buffer.rs`. Policy delay 2,
auto-tuned alpha, the per-update statistics redm returns read back as Python floats.

--spec: JSON list of {"obs", "act", "bound", "encoder": redm's EncoderConfig}, one entry per config.
Prints one JSON line: {"updates_per_s": [[...one per repeat...] per config], "gemm_ms": [ms of matrix
products per update, per config]}.
"""

import argparse
import json
import math
import os
import sys

import torch
from torch import nn
from torch.nn import functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from bench_util import gemm_ms, rates, setup  # noqa: E402
from redm_policy import Mlp, TanhGaussianActor, TransformerEncoder  # noqa: E402

LOG_2PI = math.log(2 * math.pi)


class GruCellEncoder(nn.Module):
    """redm's `encoder::GruEncoder`: a GRU cell over the K slots that keeps h through empty slots."""

    def __init__(self, feature_dim, cfg):
        super().__init__()
        self.cell = nn.GRUCell(feature_dim, cfg["gru_hidden"])
        self.head = nn.Linear(cfg["gru_hidden"], cfg["z_dim"])

    def forward(self, window, valid):
        h = window.new_zeros(window.shape[0], self.cell.hidden_size)
        for i in range(window.shape[1]):
            h = torch.where(valid[:, i : i + 1], self.cell(window[:, i], h), h)
        return torch.tanh(self.head(h))


def encoder(feature_dim, cfg):
    return TransformerEncoder(feature_dim, cfg) if cfg["kind"] == "transformer" else GruCellEncoder(feature_dim, cfg)


class Critic(nn.Module):
    """Twin Q on [s, z, a] plus the context encoder (one optimizer, as redm's critic VarStore)."""

    def __init__(self, o, a, hidden, feature_dim, cfg):
        super().__init__()
        z = cfg["z_dim"]
        self.q1, self.q2 = Mlp([o + z + a, *hidden, 1]), Mlp([o + z + a, *hidden, 1])
        self.encoder = encoder(feature_dim, cfg)

    def q(self, x, act):
        xa = torch.cat([x, act], -1)
        return self.q1(xa).squeeze(-1), self.q2(xa).squeeze(-1)


def sample(actor, x):
    """Reparameterised tanh-Gaussian sample and its log-probability (redm's `nn::TanhGaussianActor`)."""
    mean, log_std = actor(x)
    u = mean + log_std.exp() * torch.randn_like(mean)
    y = torch.tanh(u)
    gauss = -0.5 * ((u - mean) / log_std.exp()).square() - log_std - 0.5 * LOG_2PI
    jac = ((1 - y.square()) * actor.bound + 1e-6).log()
    return y * actor.bound, (gauss - jac).sum(-1)


class Buffer:
    """10,000 random transitions in episodes of 100, sampled with context windows as redm does."""

    def __init__(self, o, a, n=10_000, episode=100):
        self.obs, self.act, self.rew = torch.randn(n, o), torch.rand(n, a) * 2 - 1, torch.randn(n)
        self.next_obs, self.term = torch.randn(n, o), torch.zeros(n)
        self.glob = torch.arange(n)
        self.start = self.glob // episode * episode
        self.n = n

    def windows(self, idx, k, shift):
        g = self.glob.index_select(0, idx)[:, None]
        start = self.start.index_select(0, idx)[:, None]
        gw = g + torch.arange(-k + shift, shift)[None]
        oldest = 0
        valid = (gw >= start) & (gw >= oldest)
        flat = gw.clamp_min(oldest).remainder(self.n).reshape(-1)
        s = self.obs.index_select(0, flat)
        feats = torch.cat([s, self.act.index_select(0, flat), self.next_obs.index_select(0, flat) - s], -1)
        return feats.view(idx.shape[0], k, -1) * valid[..., None].float(), valid

    def sample(self, b, k):
        idx = torch.randint(self.n, (b,))
        pick = [t.index_select(0, idx) for t in (self.obs, self.act, self.rew, self.next_obs, self.term)]
        return (*pick, *self.windows(idx, k, 0), *self.windows(idx, k, 1))


def make_update(o, a, bound, cfg, hidden=(256, 256), batch=256, gamma=0.99, tau=0.005, delay=2):
    f = 2 * o + a
    z = cfg["z_dim"]
    actor = TanhGaussianActor(o + z, list(hidden), a, bound, -5.0, 2.0)
    critic, target = Critic(o, a, hidden, f, cfg), Critic(o, a, hidden, f, cfg)
    target.load_state_dict(critic.state_dict())
    for p in target.parameters():
        p.requires_grad_(False)
    log_alpha = torch.zeros(1, requires_grad=True)
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    c_opt = torch.optim.Adam(critic.parameters(), lr=1e-3)
    al_opt = torch.optim.Adam([log_alpha], lr=1e-3)
    critic_params, target_params = list(critic.parameters()), list(target.parameters())
    buf = Buffer(o, a)
    k = cfg["context_len"]

    def update(step):
        obs, act, rew, nxt, term, win, valid, nwin, nvalid = buf.sample(batch, k)
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            z_next, z_next_t = critic.encoder(nwin, nvalid), target.encoder(nwin, nvalid)
            na, nlp = sample(actor, torch.cat([nxt, z_next], -1))
            q1t, q2t = target.q(torch.cat([nxt, z_next_t], -1), na)
            y = rew + (1 - term) * gamma * (torch.minimum(q1t, q2t) - alpha * nlp)
        x = torch.cat([obs, critic.encoder(win, valid)], -1)
        q1, q2 = critic.q(x, act)
        loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        c_opt.zero_grad()
        loss.backward()
        c_opt.step()
        stats = [loss.item(), q1.mean().item(), alpha.item()]
        if step % delay == 0:
            x = x.detach()
            for p in critic_params:
                p.requires_grad_(False)
            for _ in range(delay):
                alpha = log_alpha.exp().detach()
                pa, lp = sample(actor, x)
                q1, q2 = critic.q(x, pa)
                actor_loss = (alpha * lp - torch.minimum(q1, q2)).mean()
                a_opt.zero_grad()
                actor_loss.backward()
                a_opt.step()
                stats += [actor_loss.item(), -lp.mean().item()]
                with torch.no_grad():
                    _, lp = sample(actor, x)
                alpha_loss = (-log_alpha.exp() * (lp - a)).mean()
                al_opt.zero_grad()
                alpha_loss.backward()
                al_opt.step()
            for p in critic_params:
                p.requires_grad_(True)
        with torch.no_grad():
            for tp, p in zip(target_params, critic_params):
                tp.lerp_(p, tau)
        return stats

    return update


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", required=True)
    ap.add_argument("--updates", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    setup(args.threads)
    out, gemm = [], []
    for c in json.loads(args.spec):
        update = make_update(c["obs"], c["act"], c["bound"], c["encoder"])
        out.append(rates(update, 1, args.updates, args.repeats, warmup=min(20, args.updates)))
        gemm.append(gemm_ms(update, min(50, args.updates)))
    print(json.dumps({"updates_per_s": out, "gemm_ms": gemm}))


if __name__ == "__main__":
    main()
