"""How much network drift can a restoring-field candidate carry and stay Acrobot-like? The toy of
`euler.py` (semi-implicit Euler, accelerations -G ∇h(θ) + b·a, h the tip height of the terminal
function, b the real torque ratio) plus a random network's acceleration σ·f(θ, θ̇, a): f a fresh
2x64 tanh MLP on (cos θ1, sin θ1, cos θ2, sin θ2, θ̇1/4π, θ̇2/9π, a) (the state bounds' scales),
scaled to unit RMS per output over uniform states, one net per candidate. A candidate is
"real-like" when, from the hanging rest, random and constant torque reach the goal from at most
10 % of 64 starts in 100 steps and the pump a = sign θ̇2 from at least half.

`python results/kinematic_semi_implicit/drift.py` (numpy only; one row per dt, G, σ: the fraction
of 20 candidates that are real-like, and the median reach of each policy)"""
import numpy as np

B = (-1.0, 2.7)


def make_net(rng):
    ws = [rng.normal(0, 1 / np.sqrt(i), size=(i, o)) for i, o in ((7, 64), (64, 64), (64, 2))]
    f = lambda x: np.tanh(np.tanh(x @ ws[0]) @ ws[1]) @ ws[2]
    th = rng.uniform(-np.pi, np.pi, size=(4096, 2))
    x = feats(th, rng.uniform(-1, 1, size=(4096, 2)) * [4 * np.pi, 9 * np.pi], rng.uniform(-1, 1, 4096))
    rms = np.sqrt((f(x) ** 2).mean(0))
    return lambda x: f(x) / rms


def feats(q, w, a):
    return np.stack([np.cos(q[:, 0]), np.sin(q[:, 0]), np.cos(q[:, 1]), np.sin(q[:, 1]), w[:, 0] / (4 * np.pi), w[:, 1] / (9 * np.pi), a], 1)


def run(G, dt, sigma, net, policy, rng, steps=100, n=64):
    th = rng.uniform(-0.1, 0.1, size=(n, 4))
    q, w = th[:, :2].copy(), th[:, 2:].copy()
    done = np.zeros(n, bool)
    for _ in range(steps):
        a = policy(q, w, rng)
        s12 = np.sin(q[:, 0] + q[:, 1])
        acc = np.stack([-G * (np.sin(q[:, 0]) + s12) + B[0] * a, -G * s12 + B[1] * a], 1) + sigma * net(feats(q, w, a))
        w = np.clip(w + dt * acc, [-4 * np.pi, -9 * np.pi], [4 * np.pi, 9 * np.pi])
        q = q + dt * w
        done |= -np.cos(q[:, 0]) - np.cos(q[:, 0] + q[:, 1]) > 1
    return done.mean()


POLICIES = {
    "random": lambda q, w, r: r.uniform(-1, 1, len(q)),
    "const+": lambda q, w, r: np.ones(len(q)),
    "pump": lambda q, w, r: np.sign(w[:, 1]) + (w[:, 1] == 0),
}
for dt in (0.15, 0.2, 0.3):
    for G in (5.0, 10.0, 20.0):
        for sigma in (0.0, 0.5, 1.0, 2.0, 5.0):
            rng = np.random.default_rng(0)
            reach = np.array([[run(G, dt, sigma, net, p, rng) for p in POLICIES.values()] for net in [make_net(rng) for _ in range(20)]])
            like = ((reach[:, 0] <= 0.1) & (reach[:, 1] <= 0.1) & (reach[:, 2] >= 0.5)).mean()
            med = " ".join(f"{k}:{m:.2f}" for k, m in zip(POLICIES, np.median(reach, 0)))
            print(f"dt {dt:4} G {G:4} sigma {sigma:3}  real-like {like:.2f}  median reach {med}", flush=True)
