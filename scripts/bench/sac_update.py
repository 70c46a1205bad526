"""Reference for `redm bench sac`: one CleanRL-style SAC update in eager PyTorch, same sizes.

Actor: 256x256 ReLU trunk, mean and log-std heads (log-std squashed into [-5, 2]); twin Q 256x256;
Adam (q lr 1e-3, policy lr 3e-4, alpha lr 1e-3); policy delay 2; Polyak 0.005 on the targets.
As CleanRL, the actor step also computes the critics' weight gradients (redm skips them).
Prints one JSON line: {"updates_per_s": [...one per repeat...], "matmul_gflops": [...], "gemm_ms": ms of
matrix products per update}.
"""

import argparse
import json
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_util import gemm_ms, matmul_gflops, rates, setup  # noqa: E402


class Actor(nn.Module):
    def __init__(self, o, a, h):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(o, h), nn.Linear(h, h)
        self.mean, self.log_std = nn.Linear(h, a), nn.Linear(h, a)

    def sample(self, x):
        x = F.relu(self.fc2(F.relu(self.fc1(x))))
        mean = self.mean(x)
        log_std = torch.tanh(self.log_std(x))
        log_std = -5 + 0.5 * (2 - -5) * (log_std + 1)
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)
        y = torch.tanh(u)
        lp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.9189385332046727) - torch.log(1 - y.pow(2) + 1e-6)
        return y, lp.sum(-1)


def q_net(o, a, h):
    return nn.Sequential(nn.Linear(o + a, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--obs", type=int, default=17)
    ap.add_argument("--act", type=int, default=6)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--updates", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    setup(args.threads)
    o, a, h, b = args.obs, args.act, args.hidden, args.batch
    actor, q1, q2 = Actor(o, a, h), q_net(o, a, h), q_net(o, a, h)
    q1t, q2t = q_net(o, a, h), q_net(o, a, h)
    q1t.load_state_dict(q1.state_dict())
    q2t.load_state_dict(q2.state_dict())
    q_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=1e-3)
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    log_alpha = torch.zeros(1, requires_grad=True)
    al_opt = torch.optim.Adam([log_alpha], lr=1e-3)
    n = 10000
    data = dict(obs=torch.randn(n, o), act=torch.rand(n, a) * 2 - 1, rew=torch.randn(n), nxt=torch.randn(n, o), term=torch.zeros(n))

    def update(step):
        idx = torch.randint(n, (b,))
        obs, act, rew, nxt, term = (data[k][idx] for k in ("obs", "act", "rew", "nxt", "term"))
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            na, nlp = actor.sample(nxt)
            x = torch.cat([nxt, na], 1)
            tq = torch.min(q1t(x), q2t(x)).view(-1) - alpha * nlp
            y = rew + (1 - term) * 0.99 * tq
        x = torch.cat([obs, act], 1)
        loss = F.mse_loss(q1(x).view(-1), y) + F.mse_loss(q2(x).view(-1), y)
        q_opt.zero_grad()
        loss.backward()
        q_opt.step()
        if step % 2 == 0:
            for _ in range(2):
                pa, lp = actor.sample(obs)
                x = torch.cat([obs, pa], 1)
                al = (log_alpha.exp().detach() * lp - torch.min(q1(x), q2(x)).view(-1)).mean()
                a_opt.zero_grad()
                al.backward()
                a_opt.step()
                with torch.no_grad():
                    _, lp = actor.sample(obs)
                alpha_loss = (-log_alpha.exp() * (lp + (-a))).mean()
                al_opt.zero_grad()
                alpha_loss.backward()
                al_opt.step()
        with torch.no_grad():
            for net, tgt in ((q1, q1t), (q2, q2t)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.data.mul_(0.995).add_(0.005 * p.data)

    out = {"updates_per_s": rates(update, 1, args.updates, args.repeats, warmup=min(50, args.updates)), "matmul_gflops": matmul_gflops(args.repeats)}
    out["gemm_ms"] = gemm_ms(update, min(50, args.updates))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
