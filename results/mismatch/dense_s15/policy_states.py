"""Where a MOPO policy of a halfcheetah run goes in the real env, and what the models say there.

usage: python policy_states.py RUN_DIR DATA.hdf5 [--states N]   (the redm venv's python)

Reads the run's plain-SAC actor (`checkpoints/policy.safetensors`, MOPO only: no context), its
elites (`checkpoints/models/set_000.safetensors`) and the full supervised ensemble
(`checkpoints/ensemble.safetensors`), then prints
1. at N data states, for the data's, the policy's (deterministic), zero and uniform actions: the
   real reward and next state (MuJoCo reset to each state), the elites' mean prediction of both
   (reward by the task's x-velocity proxy), and the penalty's u(s, a) = max_i ||σ_i||;
2. one real 1000-step episode of the policy from reset (seed 20000), per 100 steps: reward, body
   angle (obs 1), x-velocity (obs 8), the elites' one-step error, u, and the distance of the states
   to the nearest of 20 000 data states in units of the data's per-dimension std.
"""
import argparse, os, sys
import h5py
import numpy as np

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(here, '..', '..', '..', 'scripts'))
sys.path.insert(0, os.path.join(here, '..', '..', 'limited_data'))
from redm_policy import load_safetensors  # noqa: E402
from candidate_response import predict  # noqa: E402


def load(path):
    return {k: v.numpy() for k, v in load_safetensors(path).items()}


def actor(p, x):
    """redm's TanhGaussianActor, deterministic: tanh(mean) (HalfCheetah's bound is 1)."""
    h = x
    for i in range(len([k for k in p if k.startswith('actor.trunk.layers.') and k.endswith('.weight')])):
        h = np.maximum(h @ p[f'actor.trunk.layers.{i}.weight'].T + p[f'actor.trunk.layers.{i}.bias'], 0)
    return np.tanh(h @ p['actor.mean.weight'].T + p['actor.mean.bias']).astype(np.float32)


def uncertainty(m, obs, act):
    """Penalty::uncertainty: max over members of ||σ(Δs)|| in state units (soft-clamped log-var)."""
    mu, sd = m.get('scaler_mu', m.get('scaler.mu')), m.get('scaler_std', m.get('scaler.std'))
    h = (np.concatenate([obs, act], -1) - mu) / sd
    layers = sorted((k[:-7] for k in m if k.startswith('backbones.') and k.endswith('.weight')), key=lambda k: int(k.split('.')[1])) + ['output_layer']
    for i, name in enumerate(layers):
        h = h @ m[name + '.weight'] + m[name + '.bias']
        if i + 1 < len(layers):
            h = h / (1 + np.exp(-h))
    o = h.shape[-1] // 2
    hi, lo = m['max_logvar'], m['min_logvar']
    lv = hi - np.logaddexp(0, hi - h[..., o:])
    lv = lo + np.logaddexp(0, lv - lo)
    return np.sqrt(((np.exp(0.5 * lv) * m['target_scale'][:o]) ** 2).sum(-1)).max(0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('run_dir'); ap.add_argument('data'); ap.add_argument('--states', type=int, default=300)
    a = ap.parse_args()
    import gymnasium as gym
    ck = os.path.join(a.run_dir, 'checkpoints')
    pol, elites, ens = load(os.path.join(ck, 'policy.safetensors')), load(os.path.join(ck, 'models', 'set_000.safetensors')), load(os.path.join(ck, 'ensemble.safetensors'))
    with h5py.File(a.data) as f:
        obs, act = f['observations'][:], f['actions'][:]
    rng = np.random.default_rng(0)
    idx = rng.choice(len(obs), a.states, replace=False)
    s = obs[idx]
    env = gym.make('HalfCheetah-v5')
    env.reset(seed=0)
    u = env.unwrapped

    def real_step(states, actions):
        nxt, rew = [], []
        for si, ai in zip(states, actions):
            u.set_state(np.concatenate([[0.0], si[:8]]), si[8:].astype(np.float64))
            o, r, *_ = env.step(ai)
            nxt.append(o); rew.append(r)
        return np.array(nxt, np.float32), np.array(rew)

    print(f'{a.run_dir}\n\n| actions at {a.states} data states | real r | elites\' r | elites\' error ||s\' − real s\'||² | u(s, a) | mean abs(a) |\n|---|---|---|---|---|---|')
    for name, acts in [('data', act[idx]), ('policy', actor(pol, s)), ('zero', np.zeros_like(act[idx])), ('uniform', rng.uniform(-1, 1, act[idx].shape).astype(np.float32))]:
        s2, r = real_step(s, acts)
        pred = s + predict(elites, s, acts)
        r_model = (pred[..., 8] - 0.1 * (acts ** 2).sum(-1)).mean()
        print(f'| {name} | {r.mean():.2f} | {r_model:.2f} | {((pred - s2) ** 2).sum(-1).mean():.2f} | {uncertainty(ens, s, acts).mean():.2f} | {np.abs(acts).mean():.2f} |')

    o, _ = env.reset(seed=20000)
    S, A, S2, R = [], [], [], []
    for _ in range(1000):
        ai = actor(pol, o[None].astype(np.float32))[0]
        o2, r, *_ = env.step(ai)
        S.append(o); A.append(ai); S2.append(o2); R.append(r)
        o = o2
    S, A, S2, R = (np.array(x, np.float32) for x in (S, A, S2, R))
    err = ((S + predict(elites, S, A) - S2) ** 2).sum(-1).mean(0)
    U = uncertainty(ens, S, A)
    mu, sd = obs.mean(0), obs.std(0) + 1e-3
    ref = (obs[rng.choice(len(obs), 20000, replace=False)] - mu) / sd
    dist = lambda x: np.sqrt(((((x - mu) / sd)[:, None, :] - ref[None]) ** 2).sum(-1)).min(1)
    D = dist(S[::10])
    print(f'\nreal episode from reset (seed 20000): return {R.sum():.1f}\n\n| steps | real r | body angle | x-velocity | elites\' 1-step error | u(s, a) | distance to data |\n|---|---|---|---|---|---|---|')
    for c in range(0, 1000, 100):
        sl = slice(c, c + 100)
        print(f'| {c}–{c + 99} | {R[sl].mean():.2f} | {S[sl, 1].mean():.2f} | {S[sl, 8].mean():.2f} | {err[sl].mean():.1f} | {U[sl].mean():.2f} | {D[c // 10:(c + 100) // 10].mean():.2f} |')
    print(f'\ndata states: distance to data {dist(obs[rng.choice(len(obs), 100, replace=False)]).mean():.2f}, u with the data\'s actions {uncertainty(ens, s, act[idx]).mean():.2f}')


if __name__ == '__main__':
    main()
