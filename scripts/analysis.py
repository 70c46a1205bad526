"""Analysis of a ReDM run in Python, from its exports only (`redm export RUN_DIR` or the end of
`redm train`): the TorchScript policy and the TorchScript candidate models.

    python scripts/analysis.py returns EXPORT_DIR --episodes 5 --seed 0 [--param 1.0] [--out r.json]
        deterministic returns of the exported policy in the real env, seeded like `redm eval`
        (episode i is reset with seed + i), so the two can be compared
    python scripts/analysis.py figures RUN_DIR [--param 1.0] [--steps 100] [--seed 0]
        paper Figure 4 (the policy's state trajectories in the real env and in candidate models,
        from the same start) and Figure 5 (t-SNE of the policy's rollouts in ten candidates, ReDM
        vs M^random), written to RUN_DIR/plots with the numbers in RUN_DIR/plots/analysis.json
    python scripts/analysis.py eligibility RUN_DIR [--param P] [--starts 100] [--seed 0] [--out e.json]
        r^e (paper Eq. 3, redm's random-shooting planner: best discounted return of N uniform-random
        action sequences of the run's planner horizon) from rehearsal-like starts, in the real env
        and in every exported candidate on the same starts and actions: how eligible the real
        dynamics are by the criterion the generator maximises

Candidate modules step with `forward(obs, act, noise) -> [s' | r | terminal]`; the figures use the
mean model (noise 0), so the curves show each model's dynamics, not its sampled noise.
"""

import argparse
import glob
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import redm_envs  # noqa: E402
from redm_policy import RedmPolicy  # noqa: E402

# The two state dimensions drawn in Figure 4, per task.
FIGURE4_DIMS = {
    "inverted-pendulum": [(0, "cart position"), (1, "pole angle")],
    "mountain-car": [(0, "position"), (1, "velocity")],
    "acrobot": [(0, "cos theta1"), (1, "sin theta1")],
}


def make_env(spec, param):
    value = spec["param_default"] if param is None else param
    return redm_envs.make(spec["env_id"], **{spec["param_name"]: value})


def real_rollout(policy, env, seed, steps):
    """(states [T+1, o], actions [T, a], total reward) of one deterministic episode."""
    policy.reset()
    obs, _ = env.reset(seed=seed)
    states, actions, total = [np.asarray(obs, dtype=np.float32)], [], 0.0
    for _ in range(steps):
        a = policy.act(obs)
        obs, r, terminated, truncated, _ = redm_envs.step(env, a)
        total += float(r)
        states.append(np.asarray(obs, dtype=np.float32))
        actions.append(a)
        if terminated or truncated:
            break
    return np.stack(states), np.stack(actions) if actions else np.zeros((0, policy.act_dim)), total


def model_rollout(policy, model, start, steps):
    """Deterministic (mean-model) rollout of the policy in a candidate from `start`."""
    policy.reset()
    s = torch.tensor(start[None])
    states, actions = [start], []
    with torch.no_grad():
        for _ in range(steps):
            a = policy.act(s[0].numpy())
            out = model(s, torch.tensor(a[None], dtype=torch.float32), torch.zeros_like(s))
            o = s.shape[1]
            s, done = out[:, :o], out[0, o + 1].item() > 0.5
            states.append(s[0].numpy())
            actions.append(a)
            if done:
                break
    return np.stack(states), np.stack(actions)


def load_models(folder):
    paths = sorted(glob.glob(os.path.join(folder, "model_*.pt")))
    if not paths:
        sys.exit(f"analysis.py: no candidate models (model_*.pt) in {folder}; run `redm export RUN_DIR` first")
    return [torch.jit.load(p) for p in paths]


def cmd_returns(args):
    with open(os.path.join(args.export_dir, "policy.json")) as f:
        spec = json.load(f)
    policy = RedmPolicy(args.export_dir)
    env = make_env(spec, args.param)
    returns = []
    for i in range(args.episodes):
        policy.reset()
        obs, _ = env.reset(seed=args.seed + i)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _ = redm_envs.step(env, policy.act(obs))
            total += float(r)
            done = terminated or truncated
        returns.append(total)
    result = {"returns": returns, "mean": float(np.mean(returns)), "seed": args.seed, "param": args.param}
    print(json.dumps(result))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f)


def cmd_figures(args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    export = os.path.join(args.run_dir, "export")
    with open(os.path.join(export, "policy.json")) as f:
        spec = json.load(f)
    task = spec["task"]
    policy = RedmPolicy(export)
    env = make_env(spec, args.param)
    generated = load_models(os.path.join(export, "models"))
    random_models = load_models(os.path.join(export, "random_models"))
    out_dir = os.path.join(args.run_dir, "plots")
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(args.seed)

    # Figure 4: the real trajectory, the candidate closest to it and two others, same start.
    real, _, real_return = real_rollout(policy, env, args.seed, args.steps)
    trajs = [model_rollout(policy, m, real[0], args.steps)[0] for m in generated]

    def error(t):
        n = min(len(t), len(real))
        return float(np.mean(np.sum((t[:n] - real[:n]) ** 2, -1)))

    errors = [error(t) for t in trajs]
    best = int(np.argmin(errors))
    others = [i for i in rng.permutation(len(generated)).tolist() if i != best][:2]
    dims = FIGURE4_DIMS.get(task, [(0, "state[0]"), (1, "state[1]")])
    fig, axes = plt.subplots(1, len(dims), figsize=(6 * len(dims), 4))
    for ax, (d, name) in zip(np.atleast_1d(axes), dims):
        ax.plot(real[:, d], label="real env", color="tab:blue", lw=2)
        ax.plot(trajs[best][:, d], label=f"model {best} (closest)", color="tab:red")
        for i in others:
            ax.plot(trajs[i][:, d], label=f"model {i}", alpha=0.7)
        ax.set_xlabel("time step")
        ax.set_ylabel(name)
        ax.legend()
    fig.suptitle(f"Figure 4: {spec['env_id']} ({spec['param_name']} = {args.param if args.param is not None else spec['param_default']})")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "figure4_rollouts.png"), dpi=120)
    plt.close(fig)

    # Figure 5: t-SNE of (s, a, s') from the policy's rollouts in up to ten candidates of each set.
    starts = [real_rollout(policy, env, args.seed + 100 + i, 1)[0][0] for i in range(5)]

    def transitions(models):
        rows, labels = [], []
        for i, m in enumerate(models[:10]):
            for s0 in starts:
                s, a = model_rollout(policy, m, s0, args.steps)
                if len(a):
                    rows.append(np.concatenate([s[:-1], a, s[1:]], -1))
                    labels.extend([i] * len(a))
        return np.concatenate(rows), np.asarray(labels)

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, (title, models) in zip(axes, [("(a) ReDM candidates", generated), ("(b) M^random", random_models)]):
        x, labels = transitions(models)
        x = (x - x.mean(0)) / (x.std(0) + 1e-8)
        emb = TSNE(n_components=2, perplexity=min(30.0, max(2.0, (len(x) - 1) / 3)), random_state=args.seed, init="pca").fit_transform(x)
        for i in np.unique(labels):
            ax.scatter(*emb[labels == i].T, s=4, label=f"model {i}")
        ax.set_title(title)
        ax.legend(markerscale=3, fontsize=7)
    fig.suptitle("Figure 5: t-SNE of the policy's rollouts per candidate")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "figure5_tsne.png"), dpi=120)
    plt.close(fig)
    summary = {"real_return": real_return, "real_steps": len(real) - 1, "trajectory_error_per_model": errors, "closest_model": best, "steps": args.steps, "seed": args.seed}
    with open(os.path.join(out_dir, "analysis.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(json.dumps(summary))



def set_real_state(env, task, obs):
    """Puts the real env in the state observed as `obs` (classic tasks: the observation is the state)."""
    u = env.unwrapped
    if task == "acrobot":
        u.state = np.array([np.arctan2(obs[1], obs[0]), np.arctan2(obs[3], obs[2]), obs[4], obs[5]])
    elif task == "mountain-car":
        u.state = np.array(obs, dtype=np.float64)
    elif task == "inverted-pendulum":
        u.set_state(np.array(obs[:2], dtype=np.float64), np.array(obs[2:], dtype=np.float64))
    else:
        sys.exit(f"analysis.py eligibility: setting the state of {task} from its observation is not supported")


def real_batch_step(env, task, s, a):
    """One real step from each of a batch of observed states `s` [n, o] with actions `a` [n, act]:
    (s', r, terminated), the env put in each state by `set_real_state`."""
    nxt, rew, dn = np.zeros_like(s), np.zeros(len(s)), np.zeros(len(s), dtype=bool)
    for i in range(len(s)):
        set_real_state(env, task, s[i])
        obs, r, terminated, _, _ = redm_envs.step(env, a[i])
        nxt[i], rew[i], dn[i] = obs, r, terminated
    return nxt, rew, dn


def rehearsal_starts(task, redm_cfg, bounds, n, rng):
    """Starts like redm's `rehearsal::initial_states`: N(0, diag(init_scale^2)) over the state,
    angles observed as cos/sin drawn as angles, clipped to the state bounds, not terminal."""
    low, high = np.array(bounds["low"]), np.array(bounds["high"])
    o = len(low)
    scale = np.broadcast_to(np.array(redm_cfg.get("init_scale", [1.0]), dtype=np.float64), (o,))
    angles = [(0, 1), (2, 3)] if task == "acrobot" else []
    out = []
    while len(out) < n:
        z = rng.standard_normal(o)
        s = np.clip(np.clip(z, low, high) * scale, low, high)
        for c, si in angles:
            s[c], s[si] = np.cos(z[c] * scale[c]), np.sin(z[c] * scale[c])
        if not is_terminal(task, s):
            out.append(s.astype(np.float32))
    return np.stack(out)


def is_terminal(task, s):
    """The task's terminal function (`Task::terminal`) on one state [o] or a batch [..., o]."""
    c = lambda i: s[..., i]
    if task == "acrobot":
        return -c(0) - (c(0) * c(2) - c(1) * c(3)) > 1.0
    if task == "mountain-car":
        return (c(0) >= 0.45) & (c(1) >= 0.0)
    if task == "inverted-pendulum":
        return np.abs(c(1)) > 0.2
    return np.zeros(np.shape(s)[:-1], dtype=bool)


def cmd_eligibility(args):
    import tomllib

    with open(os.path.join(args.run_dir, "config.toml"), "rb") as f:
        cfg = tomllib.load(f)
    export = os.path.join(args.run_dir, "export")
    with open(os.path.join(export, "policy.json")) as f:
        spec = json.load(f)
    with open(os.path.join(export, "models", "models.json")) as f:
        models_spec = json.load(f)
    task, redm = spec["task"], cfg["redm"]
    horizon, n_traj, gamma = redm["planner_horizon"], redm["planner_trajectories"], redm["planner_gamma"]
    min_scale = redm.get("planner_min_scale", 1.0)
    bound = spec["action_bound"] if "action_bound" in spec else 1.0
    models = load_models(os.path.join(export, "models"))
    rng = np.random.default_rng(args.seed)
    starts = rehearsal_starts(task, redm, models_spec["state_bounds"], args.starts, rng)
    n, o = starts.shape
    a_dim = spec["output"]["shape"][1] // 3
    # Branch j of every start draws from +-bound * min_scale^(j / (N - 1)), as redm's planner does.
    ranges = bound * min_scale ** (np.arange(n_traj) / max(1, n_traj - 1))
    actions = rng.uniform(-1.0, 1.0, size=(n, n_traj, horizon, a_dim)) * ranges[None, :, None, None]
    noise = rng.standard_normal((n, horizon, o)).astype(np.float32)  # shared by a start's branches

    def best_returns(step):
        """step(s [B, o], a [B, a], t) -> (s', r, done) over all n * N branches at once."""
        s = np.repeat(starts, n_traj, axis=0)
        ret, alive, reached = np.zeros(n * n_traj), np.ones(n * n_traj, dtype=bool), np.zeros(n * n_traj, dtype=bool)
        for t in range(horizon):
            s, r, done = step(s, actions[:, :, t].reshape(n * n_traj, a_dim), t)
            ret += alive * gamma**t * r
            reached |= alive & done
            alive &= ~done
        best = ret.reshape(n, n_traj).max(1)
        return float(best.mean()), float(reached.reshape(n, n_traj).any(1).mean())

    env = make_env(spec, args.param)
    env.reset(seed=args.seed)

    def real_step(s, a, t):
        return real_batch_step(env, task, s, a)

    def model_step(model):
        def step(s, a, t):
            with torch.no_grad():
                eps = torch.tensor(np.repeat(noise[:, t], n_traj, axis=0))
                out = model(torch.tensor(s, dtype=torch.float32), torch.tensor(a, dtype=torch.float32), eps).numpy()
            return out[:, :o], out[:, o], out[:, o + 1] > 0.5
        return step

    real = best_returns(real_step)
    cands = [best_returns(model_step(m)) for m in models]
    result = {
        "task": task, "param": args.param, "starts": int(n), "planner_horizon": horizon, "planner_trajectories": n_traj, "seed": args.seed,
        "real": {"re_mean": real[0], "reach_fraction": real[1]},
        "candidates": [{"re_mean": c[0], "reach_fraction": c[1]} for c in cands],
        "candidates_re_mean": float(np.mean([c[0] for c in cands])),
        "candidates_reach_fraction": float(np.mean([c[1] for c in cands])),
    }
    print(f"{task} param {args.param}: r^e real {real[0]:.2f} (a branch terminates from {real[1]:.0%} of starts); "
          f"candidates mean {result['candidates_re_mean']:.2f} ({result['candidates_reach_fraction']:.0%}), "
          f"range {min(c[0] for c in cands):.2f} .. {max(c[0] for c in cands):.2f} over {len(cands)}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("returns", help="returns of the exported policy in the real env")
    r.add_argument("export_dir")
    r.add_argument("--episodes", type=int, default=5)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--param", type=float, default=None)
    r.add_argument("--out")
    f = sub.add_parser("figures", help="paper Figures 4 and 5 for a run directory")
    f.add_argument("run_dir")
    f.add_argument("--param", type=float, default=None)
    f.add_argument("--steps", type=int, default=100)
    f.add_argument("--seed", type=int, default=0)
    e = sub.add_parser("eligibility", help="r^e of the real env and of the candidates from rehearsal starts")
    e.add_argument("run_dir")
    e.add_argument("--param", type=float, default=None)
    e.add_argument("--starts", type=int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out")
    args = parser.parse_args()
    {"returns": cmd_returns, "figures": cmd_figures, "eligibility": cmd_eligibility}[args.cmd](args)


if __name__ == "__main__":
    main()
