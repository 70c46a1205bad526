"""How strongly the real Acrobot and a run's candidate models respond to the torque and to the state.

From `--starts` rehearsal starts (the run's `init_scale`, drawn as `rehearsal::initial_states` does),
one step of the real env at each dt of the zero-data table and of every exported candidate (mean
model, eps = 0), with a = -1, 0, +1. Per observation dim (cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2):
- "action": mean |Δs(+1) - Δs(-1)| / 2, the change of the step per unit torque;
- "free": mean |Δs(0)|, the step without torque (what the state alone does).
Prints one row per source and writes them as JSON (`--out`).

`python results/acrobot_gain_and_schedule/response.py RUN_DIR [RUN_DIR ...] --out F.json`"""
import argparse, glob, json, os, sys, tomllib
import numpy as np, torch
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import redm_envs
from analysis import real_batch_step, rehearsal_starts

DIMS = ["cos1", "sin1", "cos2", "sin2", "w1", "w2"]


def summary(step, starts):
    d = {a: step(starts, np.full((len(starts), 1), a, dtype=np.float32)) - starts for a in (-1.0, 0.0, 1.0)}
    return {"action": (np.abs(d[1.0] - d[-1.0]) / 2).mean(0).tolist(), "free": np.abs(d[0.0]).mean(0).tolist()}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("runs", nargs="+")
    p.add_argument("--starts", type=int, default=200)
    p.add_argument("--out")
    args = p.parse_args()
    with open(os.path.join(args.runs[0], "config.toml"), "rb") as f:
        redm = tomllib.load(f)["redm"]
    with open(os.path.join(args.runs[0], "export", "models", "models.json")) as f:
        bounds = json.load(f)["state_bounds"]
    starts = rehearsal_starts("acrobot", redm, bounds, args.starts, np.random.default_rng(0))
    rows = []
    for dt in (0.15, 0.2, 0.25, 0.3, 0.4):
        env = redm_envs.make("redm/AcrobotContinuous-v1", dt=dt)
        env.reset(seed=0)

        def real(s, a):
            return real_batch_step(env, "acrobot", s, a)[0]
        rows.append({"source": f"real dt {dt}", **summary(real, starts)})
    for run in args.runs:
        with open(os.path.join(run, "config.toml"), "rb") as f:
            cfg = tomllib.load(f)
        label = f"gain {'-'.join(f'{g:g}' for g in cfg['redm']['model_gain'])} seed {cfg['run']['seed']}"
        for path in sorted(glob.glob(os.path.join(run, "export", "models", "model_*.pt"))):
            m = torch.jit.load(path)

            def model(s, a):
                with torch.no_grad():
                    st = torch.tensor(s)
                    return m(st, torch.tensor(a), torch.zeros_like(st))[:, : s.shape[1]].numpy()
            rows.append({"source": f"{label} {os.path.basename(path)}", **summary(model, starts)})
        mine = [r for r in rows if r["source"].startswith(label + " model_")]
        rows.append({"source": f"{label} median", **{k: np.median([r[k] for r in mine], 0).tolist() for k in ("action", "free")}})
    print(f"{'source':<40} " + " ".join(f"act_{d:>5}" for d in DIMS) + "  " + " ".join(f"free_{d:>4}" for d in DIMS))
    for r in rows:
        print(f"{r['source']:<40} " + " ".join(f"{v:9.3f}" for v in r["action"]) + "  " + " ".join(f"{v:9.3f}" for v in r["free"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"starts": args.starts, "runs": args.runs, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
