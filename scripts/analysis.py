"""Analysis of a ReDM run in Python, from its exports only (`redm export RUN_DIR` or the end of
`redm train`): the TorchScript policy and the TorchScript candidate models.

    python scripts/analysis.py returns EXPORT_DIR --episodes 5 --seed 0 [--param 1.0] [--out r.json]
        deterministic returns of the exported policy in the real env, seeded like `redm eval`
        (episode i is reset with seed + i), so the two can be compared
    python scripts/analysis.py figures RUN_DIR [--param 1.0] [--steps 100] [--seed 0]
        paper Figure 4 (the policy's state trajectories in the real env and in candidate models,
        from the same start) and Figure 5 (t-SNE of the policy's rollouts in ten candidates, ReDM
        vs M^random), written to RUN_DIR/plots with the numbers in RUN_DIR/plots/analysis.json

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
    args = parser.parse_args()
    {"returns": cmd_returns, "figures": cmd_figures}[args.cmd](args)


if __name__ == "__main__":
    main()
