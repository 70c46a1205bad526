"""The first check (session 57), before sac.mirror_policy existed: exported policies played in the
real environment as they are (`plain`) and symmetrised by hand (`sym`), the action averaged with
the mirrored policy's mirrored action, a = (pi(o, W) + M_a pi(M_o o, M W)) / 2 (redm's option
averages the pre-tanh mean instead: `Sac::deployed_dist`). Episode i of seed S is seeded
20000 + S + i; prints per seed and parameter the mean return, for InvertedPendulum how many
episodes end at the rail, and the mean action over the episodes' steps.

    python posthoc.py 'RUNS/runs_s{S}/inverted-pendulum/*/*/export' 0,1,2 ip 0.5,1.0,1.5 5
    python posthoc.py 'RUNS/runs_s{S}/acrobot/*/*/export' 0,1,2 acro 0.15,0.2,0.25,0.3,0.4 5
"""
import glob, os, sys
import numpy as np, torch
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import redm_envs
from analysis import real_rollout
from redm_policy import RedmPolicy

TASKS = {"ip": ("redm/InvertedPendulum-v5", "gravity_scale", [-1.0] * 4, [-1.0]),
         "acro": ("redm/AcrobotContinuous-v1", "dt", [1, -1, 1, -1, -1, -1], [-1.0])}

class Sym(RedmPolicy):
    def __init__(self, d, mo, ma):
        super().__init__(d)
        self.mo = np.array(mo, np.float32); self.ma = np.array(ma, np.float32)
        self.mw = np.concatenate([self.mo, self.ma, self.mo])
    def act(self, obs):
        obs = self.observe(obs)
        with torch.no_grad():
            o = torch.from_numpy(np.stack([obs, obs * self.mo]))
            w = torch.from_numpy(np.stack([self.window, self.window * self.mw]))
            v = torch.from_numpy(np.stack([self.valid, self.valid]))
            out = self.module(o, w, v).numpy()
        action = (out[0, : self.act_dim] + self.ma * out[1, : self.act_dim]) / 2
        self.last = (obs, action)
        return action

pat, seeds, task = sys.argv[1], [int(s) for s in sys.argv[2].split(",")], sys.argv[3]
gs = [float(g) for g in sys.argv[4].split(",")]; eps = int(sys.argv[5])
env_id, key, mo, ma = TASKS[task]
envs = {g: redm_envs.make(env_id, **{key: g}) for g in gs}
for s in seeds:
    exp = glob.glob(pat.replace("{S}", str(s)))[0]
    for name, p in (("plain", RedmPolicy(exp)), ("sym", Sym(exp, mo, ma))):
        res = []
        for g in gs:
            T = []; rail = 0; acts = []
            for ep in range(eps):
                st, ac, tot = real_rollout(p, envs[g], 20000 + s + ep, 1000)
                T.append(tot); acts.append(ac)
                rail += int(task == "ip" and np.abs(st[:, 0]).max() > 0.99 and len(ac) < 1000)
            res.append(f"g{g}: {np.mean(T):7.1f} rail {rail}/{eps} mean_a {np.concatenate(acts).mean():+.3f}")
        print(f"seed {s} {name:5s}", " | ".join(res), flush=True)
