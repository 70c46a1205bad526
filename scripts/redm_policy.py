"""Load a policy exported by `redm export` (TorchScript) and act with it in a gymnasium env.

    import sys; sys.path.insert(0, "scripts")
    from redm_policy import RedmPolicy
    policy = RedmPolicy("runs/.../export")          # folder with policy.pt and policy.json
    policy.reset()
    action = policy.act(obs)                         # keeps the rolling context window itself

Command line (used by redm's parity test): `python scripts/redm_policy.py EXPORT_DIR INPUTS.json OUT.json`
evaluates the module on the obs/window/valid arrays in INPUTS.json and writes its outputs.
"""

import json
import os
import sys

import numpy as np
import torch


class RedmPolicy:
    def __init__(self, export_dir):
        with open(os.path.join(export_dir, "policy.json")) as f:
            self.spec = json.load(f)
        self.module = torch.jit.load(os.path.join(export_dir, "policy.pt"))
        self.k = max(1, self.spec["context_len"])
        self.feature_dim = self.spec["inputs"]["window"]["shape"][2]
        self.act_dim = self.spec["output"]["shape"][1] // 3
        self.reset()

    def reset(self):
        """Starts an episode: empties the context window."""
        self.window = np.zeros((self.k, self.feature_dim), dtype=np.float32)
        self.valid = np.zeros(self.k, dtype=np.float32)
        self.last = None

    def act(self, obs):
        """Deterministic action for `obs`; the previous (obs, action, obs) enters the window."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        if self.last is not None:
            s, a = self.last
            feat = np.concatenate([s, a, obs - s])
            self.window = np.concatenate([self.window[1:], feat[None]], 0)
            self.valid = np.concatenate([self.valid[1:], [1.0]]).astype(np.float32)
        with torch.no_grad():
            out = self.module(torch.from_numpy(obs[None]), torch.from_numpy(self.window[None]), torch.from_numpy(self.valid[None]))
        action = out[0, : self.act_dim].numpy()
        self.last = (obs, action)
        return action


def main():
    export_dir, inputs_path, out_path = sys.argv[1:4]
    module = torch.jit.load(os.path.join(export_dir, "policy.pt"))
    with open(inputs_path) as f:
        x = json.load(f)
    t = lambda k: torch.tensor(np.asarray(x[k], dtype=np.float32))
    with torch.no_grad():
        out = module(t("obs"), t("window"), t("valid"))
    with open(out_path, "w") as f:
        json.dump({"output": out.tolist()}, f)


if __name__ == "__main__":
    main()
