"""One-step response of the real InvertedPendulum and of a run's final candidates.

Prints, at rest, d(next obs)/da per unit action (half the difference between a = +1 and a = -1),
the free change of xdot at rest (a = 0; 0 for the real pendulum, whose upright rest is an
equilibrium) and the free change of thetadot at theta = 0.1 (a = 0, minus the same at rest): the real cart
pushed right turns the pole the other way (xdot and thetadot respond with opposite signs) and a
tilt grows by itself (the upright state is unstable). Each candidate (export/models/model_*.pt,
mean step, zero noise) is marked `opp` or `same` by the signs of its xdot / thetadot response;
its action-mirrored twin (`redm.mirror_actions`) flips both, so the mark is the same for it.
A third argument `random_models` reads the run's M^random set (export/random_models/, fresh
candidates from the same prior, never generated) instead.

    python results/ip_failure_modes/response.py RUNS 0,1,2 [models|random_models]
"""
import glob
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "scripts"))
import redm_envs  # noqa: E402
from analysis import load_models  # noqa: E402

env = redm_envs.make("redm/InvertedPendulum-v5", gravity_scale=1.0).unwrapped


def real(obs, a):
    env.reset(seed=0)
    env.set_state(np.array(obs[:2], dtype=float), np.array(obs[2:], dtype=float))
    return env.step(np.array([a]))[0]


def response(step):
    rest, tilt = [0.0, 0.0, 0.0, 0.0], [0.0, 0.1, 0.0, 0.0]
    da = (step(rest, 1.0) - step(rest, -1.0)) / 2
    return da, step(tilt, 0.0)[3] - step(rest, 0.0)[3], step(rest, 0.0)[2]


def describe(da, tilt, drift):
    return f"{'opp ' if da[2] * da[3] < 0 else 'same'} (xdot {da[2]:+.2f}, thdot {da[3]:+.2f}) tilt {tilt:+.2f} drift {drift:+.2f}"


print("real:", describe(*response(real)))
root, seeds = sys.argv[1], [int(s) for s in sys.argv[2].split(",")]
folder = sys.argv[3] if len(sys.argv) > 3 else "models"
for s in seeds:
    export = glob.glob(f"{root}/runs_s{s}/inverted-pendulum/*/*/export")[0]
    marks = []
    for model in load_models(f"{export}/{folder}"):

        def step(obs, a, model=model):
            with torch.no_grad():
                out = model(torch.tensor([obs], dtype=torch.float32), torch.tensor([[a]], dtype=torch.float32), torch.zeros(1, 4))
            return out[0, :4].numpy()

        marks.append(describe(*response(step)))
    opp = sum(m.startswith("opp") for m in marks)
    print(f"seed {s}: {opp} of {len(marks)} opp; " + " | ".join(marks))
