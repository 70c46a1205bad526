"""Reference for `redm bench generation`: the data collection of one PPO epoch of ReDM's model
generation (paper Algorithm 2, redm's `rehearsal::generate_candidate` with the Eq. 3 objective) in
eager PyTorch, InvertedPendulum task knowledge.

Per epoch: rehearsal initial states (N(0, I) clipped, terminal ones redrawn); H steps of the
meta-policy (Transformer or GRU context encoder + 256x256 tanh-Gaussian actor) in a fresh E = 1
candidate (2x64 swish, Gaussian Δs with soft-clamped log-variance); at every generated state r^c
(policy branches of rc_horizon steps) and r^e (the best of N uniform-random branches of
planner_horizon steps, multi-scale when planner_min_scale < 1), all branches from a state sharing
the model's noise; the model reward -r^c + λ r^e and the candidate's PPO experience (value net,
GAE, steps before termination). A fresh candidate and value net per repeat, as
`generate_candidate` builds them; no PPO update.

--spec: JSON {"obs", "act", "bound", "lo", "hi", "redm": RedmConfig, "encoder": EncoderConfig,
"actor_hidden", "epochs", "repeats"}. Prints one JSON line: {"states_per_s": [...one per repeat...]}
(generated states = epochs x generation_rollouts x horizon).
"""

import argparse
import json
import math
import os
import sys
import time

import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from bench_util import setup  # noqa: E402
from context_sac import encoder, sample  # noqa: E402
from redm_policy import TanhGaussianActor  # noqa: E402

LOG_2PI = math.log(2 * math.pi)
# redm's `rehearsal::BRANCH_CHUNK_ROWS`: branch rows per chunk of planner work (keeps it in cache).
BRANCH_CHUNK_ROWS = 8192


class Task:
    """InvertedPendulum task knowledge (redm's `tasks.rs`)."""

    def __init__(self, spec):
        self.o, self.a, self.bound = spec["obs"], spec["act"], spec["bound"]
        self.lo, self.hi = torch.tensor(spec["lo"]), torch.tensor(spec["hi"])

    def clip(self, s):
        return s.clamp(self.lo, self.hi)

    def terminal(self, s):
        return (s[:, 1].abs() > 0.2) | ~s.isfinite().all(-1)

    def reward(self, s, a, s_next):
        return 1.0 - self.terminal(s_next).float()

    def initial_states(self, n, scale):
        draw = lambda: self.clip(self.clip(torch.randn(n, self.o)) * scale)  # noqa: E731
        s = draw()
        for _ in range(200):
            bad = self.terminal(s)
            if not bad.any():
                break
            s = torch.where(~bad[:, None], s, draw())
        return s


class Candidate(nn.Module):
    """redm's `dynamics::GaussianEnsemble` with E = 1 predicting Δs in units of the state bounds."""

    def __init__(self, task, hidden, delta_scale, max_std):
        super().__init__()
        dims = [task.o + task.a, *hidden, 2 * task.o]
        self.w = nn.ParameterList(nn.Parameter((torch.randn(1, i, o) / (2 * math.sqrt(i))).clamp(-2, 2)) for i, o in zip(dims[:-1], dims[1:]))
        self.b = nn.ParameterList(nn.Parameter(torch.zeros(1, 1, o)) for o in dims[1:])
        self.max_logvar = nn.Parameter(torch.full((1, task.o), 2 * math.log(max_std)))
        self.min_logvar = nn.Parameter(torch.full((1, task.o), -10.0))
        half = (task.hi - task.lo) / 2
        self.mu = torch.cat([(task.hi + task.lo) / 2, torch.zeros(task.a)])
        self.std = torch.cat([half, torch.full((task.a,), task.bound)])
        self.scale = half * delta_scale
        self.o = task.o

    def forward(self, s, a):
        h = (torch.cat([s, a], -1) - self.mu) / self.std
        for i, (w, b) in enumerate(zip(self.w, self.b)):
            # A shared [B, in] input is expanded for every member, as redm's `EnsembleLinear`.
            h = torch.baddbmm(b, h.expand(w.shape[0], -1, -1) if h.dim() == 2 else h, w)
            if i + 1 < len(self.w):
                h = nn.functional.silu(h)
        mean, logvar = h[..., : self.o], h[..., self.o :]
        logvar = self.max_logvar - nn.functional.softplus(self.max_logvar - logvar)
        return mean, self.min_logvar + nn.functional.softplus(logvar - self.min_logvar)

    def step_with_noise(self, s, a, eps):
        mean, logvar = self.forward(s, a)
        return (mean + (logvar * 0.5).exp() * eps) * self.scale + s


def gaussian_log_prob(x, mean, log_std):
    return -0.5 * ((x - mean) / log_std.exp()).square() - log_std - 0.5 * LOG_2PI


class Window:
    """Right-aligned rolling windows of the last K transitions (redm's `encoder::ContextWindow`)."""

    def __init__(self, n, k, f, window=None, valid=None):
        self.window = torch.zeros(n, k, f) if window is None else window
        self.valid = torch.zeros(n, k, dtype=torch.bool) if valid is None else valid

    def push(self, feat):
        self.window = torch.cat([self.window[:, 1:], feat[:, None]], 1)
        self.valid = torch.cat([self.valid[:, 1:], self.valid.new_ones(feat.shape[0], 1)], 1)


def features(s, a, s_next):
    return torch.cat([s, a, s_next - s], -1)


def collect_epoch(task, cfg, policy, model, value):
    """One epoch's data collection: rollout, r^c and r^e, the model's PPO batch."""
    o, n, h = task.o, cfg["generation_rollouts"], cfg["horizon"]
    k = policy.k
    with torch.no_grad():
        # Rollout of the meta-policy in the candidate.
        s = task.initial_states(n, torch.tensor(cfg["init_scale"]))
        win = Window(n, k, policy.f)
        alive = torch.ones(n)
        r = {key: [] for key in ("obs", "act", "next", "y", "lp", "rew", "term", "alive", "win", "valid")}
        for _ in range(h):
            act = policy.act(s, win)
            mean, logvar = model(s.view(1, n, o), act.view(1, n, -1))
            log_std = logvar * 0.5
            y = mean + log_std.exp() * torch.randn_like(mean)
            lp = gaussian_log_prob(y, mean, log_std).sum(-1).view(n)
            s_next = task.clip((s.view(1, n, o) + y * model.scale).view(n, o))
            term = task.terminal(s_next)
            rew = task.reward(s, act, s_next)
            win.push(features(s, act, s_next))
            for key, v in zip(r, (s, act, s_next, y.view(n, o), lp, rew, term, alive, win.window, win.valid)):
                r[key].append(v)
            alive = alive * (1.0 - term.float())
            s = s_next
        final_action = policy.act(s, win)

        # r^c and r^e at every generated state, branches sharing the model's noise per state.
        rows = h * n
        nxt = torch.stack(r["next"]).view(rows, o)
        live = (~torch.stack(r["term"])).view(rows).float()
        noise = [torch.randn(rows, o) for _ in range(max(cfg["rc_horizon"], cfg["planner_horizon"]))]

        def branches(reps, steps, act_fn, win):
            # As redm's `branch_returns`: uniform actions (act_fn taking a row count) are drawn for
            # all rows first and only the live rows branch (a terminal row's branches return 0);
            # policy branches run from every row. The branches of BRANCH_CHUNK_ROWS rows run one
            # chunk at a time.
            if win is None:
                drawn = [act_fn(rows * reps).view(rows, reps, -1) for _ in range(steps)]
                idx = (live > 0.5).nonzero().squeeze(-1)
                drawn = [d[idx].reshape(-1, d.shape[-1]) for d in drawn]
                src, src_live, eps_all = nxt[idx], live[idx], [e[idx] for e in noise[:steps]]
            else:
                drawn, idx, src, src_live, eps_all = None, None, nxt, live, noise[:steps]
            per = max(BRANCH_CHUNK_ROWS // reps, 1)
            out = []
            for start in range(0, src.shape[0], per):
                part = lambda t: t[start : start + per].repeat_interleave(reps, 0)  # noqa: E731
                s, alive = part(src), part(src_live)
                w = None if win is None else Window(0, 0, 0, part(win[0]), part(win[1]))
                ret, disc = torch.zeros_like(alive), 1.0
                for t, eps in enumerate(eps_all):
                    act = drawn[t][start * reps : start * reps + s.shape[0]] if drawn else act_fn(s, w)
                    sn = task.clip(model.step_with_noise(s, act, part(eps))[0])
                    ret += task.reward(s, act, sn) * alive * disc
                    alive = alive * (~task.terminal(sn)).float()
                    if w is not None:
                        w.push(features(s, act, sn))
                    disc *= cfg["planner_gamma"]
                    s = sn
                out.append(ret.view(-1, reps))
            if idx is None:
                return torch.cat(out)
            returns = torch.zeros(rows, reps)
            if out:
                returns[idx] = torch.cat(out)
            return returns

        c = cfg["rc_samples"]
        rc_win = (torch.stack(r["win"]).view(rows, k, -1), torch.stack(r["valid"]).view(rows, k))
        rc = branches(c, cfg["rc_horizon"], policy.act, rc_win).mean(1)
        per_state, min_scale = cfg["planner_trajectories"], cfg["planner_min_scale"]

        def uniform(n_rows):
            # redm's multi-scale planner: row j of a state's N draws from ±bound·min_scale^(j/(N-1)).
            u = (torch.rand(n_rows, task.a) * 2 - 1) * task.bound
            if min_scale >= 1.0:
                return u
            j = torch.arange(n_rows).remainder(per_state).float() / max(per_state - 1, 1)
            return u * (j * math.log(min_scale)).exp()[:, None]

        re = branches(per_state, cfg["planner_horizon"], uniform, None).amax(1)
        reward = -rc.view(h, n) + re.view(h, n) * cfg["lambda"]

        # The candidate's PPO experience (redm's `model_experience`).
        alive_t = torch.stack(r["alive"])
        live_n = max(alive_t.sum().item(), 1.0)
        stats = [(t.view(h, n) * alive_t).sum().item() / live_n for t in (rc, re, reward)]
        tag = lambda t: torch.cat([t, torch.full_like(t[..., :1], 0.0)], -1)  # noqa: E731
        obs = tag(torch.cat([torch.stack(r["obs"]), torch.stack(r["act"])], -1))
        next_obs = tag(torch.cat([torch.stack(r["next"]), torch.stack([*r["act"][1:], final_action])], -1))
        terminated = torch.stack(r["term"]).float()
        last = torch.zeros(h, n)
        last[h - 1] = 1.0
        dones = torch.maximum(terminated, last)
        values, next_values = value(obs).squeeze(-1), value(next_obs).squeeze(-1)
        g = cfg["generator"]
        delta = reward + next_values * (1.0 - terminated) * g["gamma"] - values
        adv, carry = [], torch.zeros(n)
        for t in reversed(range(h)):
            carry = delta[t] + (1.0 - dones[t]) * (g["gamma"] * g["gae_lambda"]) * carry
            adv.append(carry)
        adv = torch.stack(adv[::-1])
        ret = adv + values
        keep = (alive_t.view(-1) > 0.5).nonzero().squeeze(-1)
        flat = lambda t: t.reshape(h * n, -1).index_select(0, keep)  # noqa: E731
        batch = [flat(obs), flat(torch.stack(r["y"])), flat(torch.stack(r["lp"])), flat(adv), flat(ret), flat(values)]
    return batch, stats


class Policy:
    """The meta-policy's acting path (redm's `Sac::act`): z from the critic's encoder, then a sample."""

    def __init__(self, task, enc_cfg, hidden):
        self.k, self.f = enc_cfg["context_len"], 2 * task.o + task.a
        self.encoder = encoder(self.f, enc_cfg)
        self.actor = TanhGaussianActor(task.o + enc_cfg["z_dim"], hidden, task.a, task.bound, -5.0, 2.0)

    def act(self, s, win):
        return sample(self.actor, torch.cat([s, self.encoder(win.window, win.valid)], -1))[0]


def value_net(i, hidden):
    dims = [i, *hidden, 1]
    layers = []
    for j, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if j + 2 < len(dims):
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", required=True)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    setup(args.threads)
    spec = json.loads(args.spec)
    task, cfg = Task(spec), spec["redm"]
    policy = Policy(task, spec["encoder"], spec["actor_hidden"])
    g = cfg["generator"]

    def run(epochs):
        model = Candidate(task, cfg["model_hidden"], cfg["delta_scale"], cfg["model_max_std"])
        value = value_net(task.o + task.a + 1, g["hidden"])
        for _ in range(epochs):
            collect_epoch(task, cfg, policy, model, value)

    run(1)
    states = spec["epochs"] * cfg["generation_rollouts"] * cfg["horizon"]
    rates = []
    for _ in range(spec["repeats"]):
        t0 = time.perf_counter()
        run(spec["epochs"])
        rates.append(states / (time.perf_counter() - t0))
    print(json.dumps({"states_per_s": rates}))


if __name__ == "__main__":
    main()
