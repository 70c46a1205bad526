"""How strongly each model of a ReDM-o / MAPLE run answers the action, against the real env.

usage: python candidate_response.py RUN_DIR DATA.hdf5 [--real]   (the redm venv's python)

Reads `RUN_DIR/checkpoints/models/set_*.safetensors` (set_000: the supervised elites; set_001…:
the generated candidates, in the order they joined) with scripts/redm_policy.py's reader, and prints per model, on the
data's states and actions:
- gain: sum_j |d v'/d a_j|, the next-step forward velocity (obs index `--velocity`, 8 for
  HalfCheetah) per unit of each action coordinate at a = 0 (finite differences of 0.1);
- |mean Δs|: the mean absolute predicted state change, and mse: the mean squared error of the
  predicted next state on the data (in-sample: the candidates' Eq. 4 term sees every row).
`--real` measures the same gain in the real env (`--env`, stock HalfCheetah-v5) from 100 states of
a uniform-random run, by resetting MuJoCo to each state.
"""
import argparse, glob, os, sys
import h5py
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', '..', 'scripts'))
from redm_policy import load_safetensors  # noqa: E402


def load_model(path):
    return {k: v.numpy() for k, v in load_safetensors(path).items()}


def forward(m, obs, act):
    """redm's GaussianEnsemble network (no kinematic prior): raw outputs [E, B, 2o], the mean of
    the standardised Δs then the unclamped log-variance."""
    mu, sd = m.get('scaler_mu', m.get('scaler.mu')), m.get('scaler_std', m.get('scaler.std'))
    h = (np.concatenate([obs, act], -1) - mu) / sd
    layers = sorted((k[:-7] for k in m if k.startswith('backbones.') and k.endswith('.weight')), key=lambda k: int(k.split('.')[1])) + ['output_layer']
    if h.ndim == 2:
        h = np.broadcast_to(h, (m[layers[0] + '.weight'].shape[0],) + h.shape)
    for i, name in enumerate(layers):
        h = h @ m[name + '.weight'] + m[name + '.bias']
        if i + 1 < len(layers):
            h = h / (1 + np.exp(-h))
    return h


def predict(m, obs, act):
    """Mean Δs [E, B, o] in state units."""
    h = forward(m, obs, act)
    return h[..., :h.shape[-1] // 2] * m['target_scale']


def model_gain(m, obs, v):
    zero = np.zeros((obs.shape[0], m['backbones.0.weight'].shape[1] - obs.shape[1]), np.float32)
    base = predict(m, obs, zero)[..., v]
    g = [(predict(m, obs, zero + 0.1 * np.eye(zero.shape[1], dtype=np.float32)[j])[..., v] - base) / 0.1 for j in range(zero.shape[1])]
    return np.abs(np.stack(g, -1)).sum(-1).mean(-1)


def real_gain(env_id, v, states=100, seed=0):
    import gymnasium as gym
    env = gym.make(env_id)
    u, rng = env.unwrapped, np.random.default_rng(seed)
    env.reset(seed=seed)
    act_dim = env.action_space.shape[0]
    gains = []
    for t in range(4 * states):
        if t % 4 == 0:
            qp, qv = u.data.qpos.copy(), u.data.qvel.copy()

            def v_next(a):
                u.set_state(qp, qv)
                return env.step(a)[0][v]
            base = v_next(np.zeros(act_dim))
            gains.append(sum(abs(v_next(0.1 * np.eye(act_dim)[j]) - base) / 0.1 for j in range(act_dim)))
            u.set_state(qp, qv)
        env.step(rng.uniform(-1, 1, act_dim))
    return float(np.mean(gains))


if __name__ == '__main__':
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('run_dir'); ap.add_argument('data')
    ap.add_argument('--velocity', type=int, default=8)
    ap.add_argument('--real', action='store_true'); ap.add_argument('--env', default='HalfCheetah-v5')
    a = ap.parse_args()
    with h5py.File(a.data) as f:
        obs, act, nxt = f['observations'][:], f['actions'][:], f['next_observations'][:]
    print('| model | member | gain | abs(mean Δs) | mse |\n|---|---|---|---|---|')
    for path in sorted(glob.glob(os.path.join(a.run_dir, 'checkpoints', 'models', 'set_*.safetensors'))):
        m = load_model(path)
        d = predict(m, obs, act)
        for e, (g, ad, mse) in enumerate(zip(model_gain(m, obs, a.velocity), np.abs(d).mean((1, 2)), ((d + obs - nxt) ** 2).mean((1, 2)))):
            print(f'| {os.path.basename(path)[:-12]} | {e} | {g:.2f} | {ad:.3f} | {mse:.2f} |')
    delta = nxt - obs
    print(f'\ndata: mse of s\' = s {np.mean(delta ** 2):.2f}, of s\' = s + mean Δs {np.mean((delta - delta.mean(0)) ** 2):.2f}')
    if a.real:
        print(f'real {a.env}: gain {real_gain(a.env, a.velocity):.2f}')
