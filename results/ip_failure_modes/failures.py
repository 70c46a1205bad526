"""How the rehearsed InvertedPendulum policies fail in the real environment.

For every seed's run under RUNS/runs_s{S}/ (the layout of the session-55/56 probe scripts), plays
the exported policy (export/policy.pt, `scripts/redm_policy.py`) for 5 episodes at gravity 1.0,
episode i seeded 20000 + S + i, and prints the step the episode ends at, the final state
[x, theta, xdot, thetadot], |x| after 20 steps (where the episode lasts that long) and the
largest |x| reached. The cart's rail is [-1, 1]: an episode
that ends at |x| = 1.0 ran into the rail's end, where the cart stops and the pole falls.

    python results/ip_failure_modes/failures.py RUNS 0,1,2
"""
import glob
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "scripts"))
import redm_envs  # noqa: E402
from analysis import real_rollout  # noqa: E402
from redm_policy import RedmPolicy  # noqa: E402

root, seeds = sys.argv[1], [int(s) for s in sys.argv[2].split(",")]
env = redm_envs.make("redm/InvertedPendulum-v5", gravity_scale=1.0)
for s in seeds:
    policy = RedmPolicy(glob.glob(f"{root}/runs_s{s}/inverted-pendulum/*/*/export")[0])
    for ep in range(5):
        states, actions, _ = real_rollout(policy, env, 20000 + s + ep, 1000)
        x, th, xd, thd = states[-1]
        xs = np.abs(states[1:, 0])
        rail = "rail" if xs.max() > 0.99 and len(actions) < 1000 else ""
        x20 = f"{xs[19]:.2f}" if len(xs) >= 20 else "  - "
        print(f"seed {s} ep {ep}: T {len(actions):4d}  end x {x:+.2f} th {th:+.2f} xd {xd:+.2f} thd {thd:+.2f}  |x|@20 {x20}  max|x| {xs.max():.2f} {rail}")
