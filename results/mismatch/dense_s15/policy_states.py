"""Where a trained policy goes in the real env, and what the run's models say there.

usage: python policy_states.py RUN_DIR DATA.hdf5 [--task halfcheetah|hopper] [--states N] [--seed S] [--episodes E]
       (the redm venv's python; any algorithm: the policy is the run's TorchScript `export/`)

Reads the run's exported policy (`export/policy.pt`, context window kept by `RedmPolicy`), the
supervised elites (`checkpoints/models/set_000.safetensors`) and the full ensemble
(`checkpoints/ensemble.safetensors`), then prints
1. at N data states, for the data's, the policy's (deterministic, empty context), zero and
   uniform actions: the real reward and next state (MuJoCo set to each state), the elites' mean
   prediction of both (reward by the task's x-velocity proxy), the penalty's u(s, a) = max_i ||σ_i||
   and, for Hopper, the fraction of (elite, state) pairs whose prediction is terminal against the
   real terminal rate;
2. the returns and lengths of E real episodes of the policy from reset (seeds S, S+1, …), then the
   first of them in ten equal slices: reward, body angle,
   x-velocity, the elites' one-step error, u, the distance of the states to the nearest of 20 000
   data states in units of the data's per-dimension std, (Hopper) how many elites predict a
   fall, and (plain SAC critics: MOPO) the critic's min(Q1, Q2) against the real discounted
   return-to-go;
3. the same policy from the same reset inside the elites (one random elite's mean per step, as
   MOPO / MAPLE roll out, clipped to the task's state bounds, no penalty), up to 1000 steps:
   in-model return and length.
"""
import argparse, os, sys
import h5py
import numpy as np

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(here, '..', '..', '..', 'scripts'))
sys.path.insert(0, os.path.join(here, '..', '..', 'limited_data'))
from redm_policy import RedmPolicy  # noqa: E402
from candidate_response import forward, load_model as load, predict  # noqa: E402


def hopper_terminal(s):
    """src/tasks.rs Task::Hopper terminal: not (all |obs[1:]| < 100, z > 0.7, |angle| < 0.2)."""
    ok = (np.abs(s[..., 1:]) < 100).all(-1) & (s[..., 0] > 0.7) & (np.abs(s[..., 1]) < 0.2)
    return ~ok


# env id, body-angle and x-velocity indices in obs, control-cost weight, healthy reward, terminal,
# and the state bounds redm's rollouts clip to (src/tasks.rs Task::state_bounds).
TASKS = {
    'halfcheetah': dict(env='HalfCheetah-v5', angle=1, vel=8, ctrl=0.1, healthy=0.0, terminal=None,
                        bounds=(np.array([-5.0] * 8 + [-30.0] * 9), np.array([5.0] * 8 + [30.0] * 9))),
    'hopper': dict(env='Hopper-v5', angle=1, vel=5, ctrl=1e-3, healthy=1.0, terminal=hopper_terminal,
                   bounds=(np.array([0.0, -1, -3, -3, -3] + [-10.0] * 6), np.array([2.0, 1, 3, 3, 3] + [10.0] * 6))),
}


def critic(p, obs, act):
    """min(Q1, Q2) of a plain SAC checkpoint (TwinQ over [s, a], ReLU); None for context critics."""
    if p['critic.q1.layers.0.weight'].shape[1] != obs.shape[-1] + act.shape[-1]:
        return None
    h = np.concatenate([obs, act], -1)
    out = []
    for q in ('q1', 'q2'):
        x, n = h, len([k for k in p if k.startswith(f'critic.{q}.layers.') and k.endswith('.weight')])
        for i in range(n):
            x = x @ p[f'critic.{q}.layers.{i}.weight'].T + p[f'critic.{q}.layers.{i}.bias']
            if i + 1 < n:
                x = np.maximum(x, 0)
        out.append(x[..., 0])
    return np.minimum(*out)


def uncertainty(m, obs, act):
    """Penalty::uncertainty: max over members of ||σ(Δs)|| in state units (soft-clamped log-var)."""
    h = forward(m, obs, act)
    o = h.shape[-1] // 2
    hi, lo = m['max_logvar'], m['min_logvar']
    lv = hi - np.logaddexp(0, hi - h[..., o:])
    lv = lo + np.logaddexp(0, lv - lo)
    return np.sqrt(((np.exp(0.5 * lv) * m['target_scale'][:o]) ** 2).sum(-1)).max(0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('run_dir'); ap.add_argument('data')
    ap.add_argument('--task', choices=sorted(TASKS), default='halfcheetah')
    ap.add_argument('--states', type=int, default=300); ap.add_argument('--seed', type=int, default=20000)
    ap.add_argument('--episodes', type=int, default=5)
    a = ap.parse_args()
    import gymnasium as gym
    t = TASKS[a.task]
    ck = os.path.join(a.run_dir, 'checkpoints')
    policy = RedmPolicy(os.path.join(a.run_dir, 'export'))
    sac = load(os.path.join(ck, 'policy.safetensors'))
    elites, ens = load(os.path.join(ck, 'models', 'set_000.safetensors')), load(os.path.join(ck, 'ensemble.safetensors'))
    with h5py.File(a.data) as f:
        obs, act = f['observations'][:], f['actions'][:]
    rng = np.random.default_rng(0)
    idx = rng.choice(len(obs), a.states, replace=False)
    s = obs[idx]
    env = gym.make(t['env'])
    env.reset(seed=0)
    u = env.unwrapped
    nq = u.model.nq

    def reward(s2, acts):
        return t['healthy'] + s2[..., t['vel']] - t['ctrl'] * (acts ** 2).sum(-1)

    def real_step(states, actions):
        nxt, rew = [], []
        for si, ai in zip(states, actions):
            u.set_state(np.concatenate([[0.0], si[:nq - 1]]), si[nq - 1:].astype(np.float64))
            o, r, *_ = env.step(ai)
            nxt.append(o); rew.append(r)
        return np.array(nxt, np.float32), np.array(rew)

    def act_fresh(states):
        out = []
        for si in states:
            policy.reset(); out.append(policy.act(si))
        return np.array(out, np.float32)

    term = t['terminal']
    hdr = '| actions at %d data states | real r | elites\' r | elites\' error ||s\' − real s\'||² | u(s, a) | mean abs(a) |' % a.states
    print(f'{a.run_dir}\n\n{hdr}' + (' real terminal | elites terminal |' if term else '') + '\n|---|---|---|---|---|---|' + ('---|---|' if term else ''))
    for name, acts in [('data', act[idx]), ('policy', act_fresh(s)), ('zero', np.zeros_like(act[idx])), ('uniform', rng.uniform(-1, 1, act[idx].shape).astype(np.float32))]:
        s2, r = real_step(s, acts)
        pred = s + predict(elites, s, acts)
        row = f'| {name} | {r.mean():.2f} | {reward(pred, acts).mean():.2f} | {((pred - s2) ** 2).sum(-1).mean():.2f} | {uncertainty(ens, s, acts).mean():.2f} | {np.abs(acts).mean():.2f} |'
        if term:
            row += f' {term(s2).mean():.3f} | {term(pred).mean():.3f} |'
        print(row)

    def episode(seed):
        o, _ = env.reset(seed=seed)
        policy.reset()
        S, A, S2, R = [], [], [], []
        for _ in range(1000):
            ai = policy.act(o)
            o2, r, done, trunc, _ = env.step(ai)
            S.append(o); A.append(ai); S2.append(o2); R.append(r)
            o = o2
            if done or trunc:
                break
        return [np.array(x, np.float32) for x in (S, A, S2, R)]

    # One episode is a poor sample: these policies are chaotic (1e-7 action differences between the
    # numpy and TorchScript actors turned a 3714 HalfCheetah episode into 921), so all N are listed.
    eps = [episode(a.seed + i) for i in range(a.episodes)]
    print(f'\n{a.episodes} real episodes from reset (seeds {a.seed}…): returns ' + ', '.join(f'{e[3].sum():.0f}' for e in eps) +
          '; lengths ' + ', '.join(str(len(e[3])) for e in eps))
    S, A, S2, R = eps[0]
    n = len(R)
    pred = S + predict(elites, S, A)
    err = ((pred - S2) ** 2).sum(-1).mean(0)
    U = uncertainty(ens, S, A)
    mu, sd = obs.mean(0), obs.std(0) + 1e-3
    ref = (obs[rng.choice(len(obs), 20000, replace=False)] - mu) / sd
    dist = lambda x: np.sqrt(((((x - mu) / sd)[:, None, :] - ref[None]) ** 2).sum(-1)).min(1)
    D = dist(S)
    Q = critic(sac, S, A)
    G = np.zeros(n)  # the real discounted (γ 0.99) return-to-go, what Q should be on-policy
    for i in range(n - 1, -1, -1):
        G[i] = R[i] + 0.99 * (G[i + 1] if i + 1 < n else 0.0)
    print(f'\nthe first (seed {a.seed}): return {R.sum():.1f}, {n} steps' + (' (fell)' if n < 1000 else '') +
          f'\n\n| steps | real r | body angle | x-velocity | elites\' 1-step error | u(s, a) | distance to data |' + (' elites predicting a fall |' if term else '') +
          (' Q(s, a) | real discounted return-to-go |' if Q is not None else '') +
          '\n|---|---|---|---|---|---|---|' + ('---|' if term else '') + ('---|---|' if Q is not None else ''))
    edges = np.linspace(0, n, min(10, n) + 1).astype(int)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sl = slice(lo, hi)
        row = f'| {lo}–{hi - 1} | {R[sl].mean():.2f} | {S[sl, t["angle"]].mean():.2f} | {S[sl, t["vel"]].mean():.2f} | {err[sl].mean():.1f} | {U[sl].mean():.2f} | {D[sl].mean():.2f} |'
        if term:
            row += f' {term(pred[:, sl]).mean(0).sum() / (hi - lo) * pred.shape[0]:.1f} of {pred.shape[0]} |'
        if Q is not None:
            row += f' {Q[sl].mean():.0f} | {G[sl].mean():.0f} |'
        print(row)
    if term and n < 1000:
        print(f'\nat the real fall (step {n - 1}): {int(term(pred[:, -1]).sum())} of {pred.shape[0]} elites predict it; '
              f'the real last state: z {S2[-1, 0]:.2f}, angle {S2[-1, 1]:.2f}; elites\' mean z {pred[:, -1, 0].mean():.2f}, angle {pred[:, -1, 1].mean():.2f}')
    print(f'\ndata states: distance to data {dist(obs[rng.choice(len(obs), 100, replace=False)]).mean():.2f}, u with the data\'s actions {uncertainty(ens, s, act[idx]).mean():.2f}')

    # The same starts inside the elites: the policy's own model return, as its critic was taught it.
    mrng = np.random.default_rng(a.seed)

    def model_episode(o):
        ret = 0.0
        policy.reset()
        for steps in range(1, 1001):
            ai = policy.act(o)
            o = np.clip(o + predict(elites, o[None], ai[None])[mrng.integers(pred.shape[0]), 0], *t['bounds']).astype(np.float32)
            ret += float(reward(o, ai))
            if term is not None and term(o):
                break
        return ret, steps

    model = [model_episode(e[0][0]) for e in eps]
    print('in the elites from the same resets (one random elite per step): returns ' + ', '.join(f'{r:.0f}' for r, _ in model) +
          '; lengths ' + ', '.join(str(n) for _, n in model))

if __name__ == '__main__':
    main()
