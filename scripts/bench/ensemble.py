"""Reference for `redm bench ensemble`: one NLL training step of a Gaussian dynamics ensemble
(OfflineRL-Kit's, as redm's `dynamics.rs`) in eager PyTorch.

E members of EnsembleLinear layers (weight [E, in, out], bias [E, 1, out], batched with baddbmm),
swish between them, outputs mean and log-variance of [Δs, r] with the log-variance soft-clamped
between learnable bounds. Loss: Σ_e mean((μ - y)² e^{-logvar}) + Σ_e mean(logvar)
+ 0.01 Σ max_logvar - 0.01 Σ min_logvar + per-layer L2; Adam. Each step draws E x B rows of a
50,000-transition dataset (index_select, as redm's fit) and reads the loss back as a float.

Prints one JSON line: {"samples_per_s": [...], "matmul_gflops": [...], "gemm_ms": ms of matrix products
per step}; a sample is one row of the batch, seen by every member (as `redm experiment dynamics-fit`
counts).
"""

import argparse
import json
import math
import os
import sys

import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_util import gemm_ms, matmul_gflops, rates, setup  # noqa: E402


class Ensemble(nn.Module):
    def __init__(self, members, inp, hidden, out, weight_decay):
        super().__init__()
        dims = [inp, *hidden, 2 * out]
        self.w = nn.ParameterList(nn.Parameter((torch.randn(members, i, o) / (2 * math.sqrt(i))).clamp(-2, 2)) for i, o in zip(dims[:-1], dims[1:]))
        self.b = nn.ParameterList(nn.Parameter(torch.zeros(members, 1, o)) for o in dims[1:])
        self.max_logvar = nn.Parameter(torch.full((1, out), 0.5))
        self.min_logvar = nn.Parameter(torch.full((1, out), -10.0))
        self.mu, self.std = torch.zeros(inp), torch.ones(inp)
        self.out, self.weight_decay = out, weight_decay

    def forward(self, obs, act):
        h = (torch.cat([obs, act], -1) - self.mu) / self.std
        for i, (w, b) in enumerate(zip(self.w, self.b)):
            h = torch.baddbmm(b, h, w)
            if i + 1 < len(self.w):
                h = nn.functional.silu(h)
        mean, logvar = h[..., : self.out], h[..., self.out :]
        logvar = self.max_logvar - nn.functional.softplus(self.max_logvar - logvar)
        return mean, self.min_logvar + nn.functional.softplus(logvar - self.min_logvar)

    def nll_loss(self, obs, act, target):
        mean, logvar = self.forward(obs, act)
        mse_inv = ((mean - target).square() * (-logvar).exp()).mean((1, 2))
        loss = mse_inv.sum() + logvar.mean((1, 2)).sum() + 0.01 * self.max_logvar.sum() - 0.01 * self.min_logvar.sum()
        for w, wd in zip(self.w, self.weight_decay):
            loss = loss + 0.5 * wd * w.square().sum()
        return loss


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--obs", type=int, default=17)
    ap.add_argument("--act", type=int, default=6)
    ap.add_argument("--members", type=int, default=7)
    ap.add_argument("--hidden", type=int, nargs="+", default=[200, 200, 200, 200])
    ap.add_argument("--weight-decay", type=float, nargs="+", default=[2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    setup(args.threads)
    o, a, e, b, n = args.obs, args.act, args.members, args.batch, 50_000
    model = Ensemble(e, o + a, args.hidden, o + 1, args.weight_decay)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    obs, act, target = torch.randn(n, o), torch.rand(n, a) * 2 - 1, torch.randn(n, o + 1)

    def step(_):
        idx = torch.randint(n, (e * b,))
        shape = lambda t: t.index_select(0, idx).view(e, b, -1)  # noqa: E731
        loss = model.nll_loss(shape(obs), shape(act), shape(target))
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    out = {"samples_per_s": rates(step, b, args.steps, args.repeats, warmup=min(10, args.steps)), "matmul_gflops": matmul_gflops(args.repeats)}
    out["gemm_ms"] = gemm_ms(step, min(50, args.steps))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
