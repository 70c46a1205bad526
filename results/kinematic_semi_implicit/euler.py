"""A toy two-link candidate with only a restoring force and a torque, no network: accelerations
-G ∇h(θ) + b·a with h = -cos θ1 - cos(θ1 + θ2) (the tip height of Acrobot's terminal function) and
b = (-1, 2.7) (the real Acrobot's torque response ratio, session 47). Integrated as the kinematic
prior does, angles advance by dt times the current velocity (explicit Euler) or the next one
(semi-implicit Euler); from the hanging rest, how often does each policy reach the goal in 100 steps?

`python results/kinematic_semi_implicit/euler.py` (numpy only; prints one row per dt, G, integrator)"""
import numpy as np

rng = np.random.default_rng(0)


def run(G, dt, semi_implicit, policy, b=(-1.0, 2.7), steps=100, n=64):
    th = rng.uniform(-0.1, 0.1, size=(n, 4))
    q, w = th[:, :2].copy(), th[:, 2:].copy()
    done, first = np.zeros(n, bool), np.full(n, steps)
    for t in range(steps):
        a = policy(q, w)
        s12 = np.sin(q[:, 0] + q[:, 1])
        w_next = w + dt * np.stack([-G * (np.sin(q[:, 0]) + s12) + b[0] * a, -G * s12 + b[1] * a], 1)
        q = q + dt * (w_next if semi_implicit else w)
        w = w_next
        hit = (-np.cos(q[:, 0]) - np.cos(q[:, 0] + q[:, 1]) > 1) & ~done
        first[hit], done = t + 1, done | hit
    return done.mean(), first.mean()


POLICIES = {
    "zero": lambda q, w: np.zeros(len(q)),
    "random": lambda q, w: rng.uniform(-1, 1, len(q)),
    "const+": lambda q, w: np.ones(len(q)),
    "pump": lambda q, w: np.sign(w[:, 1]) + (w[:, 1] == 0),
}
for dt in (0.1, 0.2, 0.4):
    for G in (2.0, 5.0, 10.0):
        for semi in (False, True):
            cells = " ".join(f"{k}:{r:.2f}/{s:5.1f}" for k, p in POLICIES.items() for r, s in [run(G, dt, semi, p)])
            print(f"dt {dt} G {G:4} {'semi-implicit' if semi else 'explicit     '} {cells}")
