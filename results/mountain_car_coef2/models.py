"""Candidate models of a MountainCar run at the real env's starts (session 32): for each exported
model (`export/models/model_*.pt`, mean prediction: zero noise), the mean Δv over starts x in
[-0.6, -0.4], v = 0 under a = 0.5 / 0.75 / 1.0, against the real Δv at coefs 2.0 and 3.0, and where
a constant push of 0.75 leaves the car after 150 steps (a stall like coef 2.0's stays near -0.55).

    python results/mountain_car_coef2/models.py RUN_DIR/export/models > results/mountain_car_coef2/models.md
"""
import glob
import sys

import numpy as np
import torch

d = sys.argv[1]
x = torch.linspace(-0.6, -0.4, 21)
obs = torch.stack([x, torch.zeros_like(x)], 1)
pushes = (0.5, 0.75, 1.0)


def real(coef, a):
    return float(np.mean(a * 0.0015 - 0.0025 * np.cos(coef * x.numpy()))) * 1e3


print("| model | Δv·1e3 at a = 0.5 / 0.75 / 1.0 | x after 150 steps of a = 0.75 |")
print("|---|---|---|")
for c in (2.0, 3.0):
    print(f"| real, coef {c} | " + " / ".join(f"{real(c, a):.2f}" for a in pushes) + " | — |")
for f in sorted(glob.glob(d + "/model_*.pt")):
    m = torch.jit.load(f)
    with torch.no_grad():
        dv = [float((m(obs, torch.full((21, 1), a), torch.zeros(21, 2))[:, 1] - obs[:, 1]).mean()) * 1e3 for a in pushes]
        s = obs.clone()
        for _ in range(150):
            s = m(s, torch.full((21, 1), 0.75), torch.zeros(21, 2))[:, :2]
    print(f"| {f.split('/')[-1]} | " + " / ".join(f"{v:.2f}" for v in dv) + f" | {float(s[:, 0].mean()):.2f} |")
