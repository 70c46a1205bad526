"""From the real Acrobot's start states (hanging at rest, uniform +-0.1), how often and how fast do
fixed policies reach the goal, in the real env at each dt and in each exported candidate of a run?

Policies: `random` (uniform torque), `const+` / `const-` / `zero` (torque +1 / -1 / 0; the last two
since session 50), `pump2+/-` (a = +-sign θ̇2) and
`pump1+/-` (a = +-sign θ̇1). Candidates step as their mean model (eps = 0), clipped to the state
bounds as rehearsal does. Prints "reached fraction / mean steps to the goal (T if never)" per
policy; `--out` writes the rows as JSON.

`--gravity G` (a probe, not a redm option) adds a restoring term to every candidate's step,
Δθ̇ += -dt G ∇h(θ) with h = -cos θ1 - cos(θ1 + θ2) the tip height of the terminal function and dt
the candidate's own kinematic step (read from its checkpoint), and turns the angle pairs by dt
times that Δθ̇ as well (semi-implicit; meant for runs with `redm.kinematic_semi_implicit`).

`python results/kinematic_semi_implicit/swing.py [--real] [--steps 100] [--gravity G] [RUN_DIR ...] --out F.json`"""
import argparse, glob, json, os, sys
import numpy as np, torch
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import redm_envs
from analysis import is_terminal, real_batch_step
from redm_policy import load_safetensors

sign = lambda x: np.sign(x) + (x == 0)
POLICIES = {
    "random": lambda s, r: r.uniform(-1, 1, size=(len(s), 1)),
    "const+": lambda s, r: np.ones((len(s), 1)),
    "const-": lambda s, r: -np.ones((len(s), 1)),
    "zero": lambda s, r: np.zeros((len(s), 1)),
    "pump2+": lambda s, r: sign(s[:, 5:6]),
    "pump2-": lambda s, r: -sign(s[:, 5:6]),
    "pump1+": lambda s, r: sign(s[:, 4:5]),
    "pump1-": lambda s, r: -sign(s[:, 4:5]),
}


def turn(c, s, phi):
    return c * np.cos(phi) - s * np.sin(phi), s * np.cos(phi) + c * np.sin(phi)


def rollout(step, policy, starts, steps):
    r = np.random.default_rng(1)
    s, alive, first = starts.copy(), np.ones(len(starts), bool), np.full(len(starts), steps)
    for t in range(steps):
        s = step(s, policy(s, r).astype(np.float32))
        hit = is_terminal("acrobot", s) & alive
        first[hit], alive = t + 1, alive & ~hit
        if not alive.any():
            break
    return {"reached": float((~alive).mean()), "steps": float(first.mean())}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("runs", nargs="*")
    p.add_argument("--real", action="store_true", help="also the real env at dt 0.15, 0.2, 0.3, 0.4")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--starts", type=int, default=64)
    p.add_argument("--gravity", type=float, default=0.0)
    p.add_argument("--out")
    args = p.parse_args()
    th = np.random.default_rng(0).uniform(-0.1, 0.1, size=(args.starts, 4))
    starts = np.stack([np.cos(th[:, 0]), np.sin(th[:, 0]), np.cos(th[:, 1]), np.sin(th[:, 1]), th[:, 2], th[:, 3]], 1).astype(np.float32)
    rows = []

    def report(source, step):
        row = {"source": source, **{k: rollout(step, pol, starts, args.steps) for k, pol in POLICIES.items()}}
        rows.append(row)
        print(f"{source:<44}", " ".join(f"{k}:{row[k]['reached']:.2f}/{row[k]['steps']:5.1f}" for k in POLICIES), flush=True)

    for dt in (0.15, 0.2, 0.3, 0.4) if args.real else ():
        env = redm_envs.make("redm/AcrobotContinuous-v1", dt=dt)
        env.reset(seed=0)

        def real(s, a):
            return real_batch_step(env, "acrobot", s, a)[0]
        report(f"real dt {dt}", real)
    for run in args.runs:
        meta = json.load(open(os.path.join(run, "export", "models", "models.json")))
        lo, hi = (np.array(meta["state_bounds"][k], np.float32) for k in ("low", "high"))
        for path in sorted(glob.glob(os.path.join(run, "export", "models", "model_*.pt"))):
            m = torch.jit.load(path)
            name = os.path.basename(path)[:-3]
            # kinematic_rotation [1, 2, o, o]: rates dt at (cos θ1 row, θ̇1 column).
            dt = float(load_safetensors(os.path.join(run, "checkpoints", "models", name + ".safetensors"))["kinematic_rotation"][0, 0, 0, 4]) if args.gravity else 0.0

            def model(s, a):
                with torch.no_grad():
                    st = torch.tensor(s)
                    out = m(st, torch.tensor(a), torch.zeros_like(st))[:, : s.shape[1]].numpy().copy()
                if args.gravity:
                    s12 = s[:, 1] * s[:, 2] + s[:, 0] * s[:, 3]
                    dw1, dw2 = -dt * args.gravity * (s[:, 1] + s12), -dt * args.gravity * s12
                    out[:, 4] += dw1
                    out[:, 5] += dw2
                    out[:, 0], out[:, 1] = turn(out[:, 0], out[:, 1], dt * dw1)
                    out[:, 2], out[:, 3] = turn(out[:, 2], out[:, 3], dt * dw2)
                return np.clip(out, lo, hi)
            report(f"{run.rstrip('/').split('/')[-1]} {name}" + (f" dt {dt:.3f} G {args.gravity:g}" if args.gravity else ""), model)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"steps": args.steps, "starts": args.starts, "gravity": args.gravity, "runs": args.runs, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
