"""Learning curves of the medium-data runs: on halfcheetah-medium sparse (256 per epoch) and dense
(2500 / 10000 per epoch) synthetic rollouts, on hopper-medium the dense runs and MOPO at H 20 for
500 epochs: D4RL-normalised score of the in-training evaluation (10 episodes, seed 10000) against
SAC updates (200 per epoch).

Mode `s18`: session 18's halfcheetah-medium runs of every algorithm at 300 epochs (60k updates),
epoch CSVs in ../s18_e300/ (AMD machine, data made again in session 17).

Mode `s19`: session 19's hopper-random runs at today's defaults (20k updates), with session 20's
seeds and MOPO with an elite drawn per step, the mean over the seeds of each algorithm, epoch CSVs
in ../s19_hopper_random/.

usage: python3 curves.py [halfcheetah|hopper|s18|s19]   (writes curves.png / curves_hopper.png
beside it, ../s18_e300/curves.png for s18, ../s19_hopper_random/curves.png for s19; needs
matplotlib: the redm venv's python)
"""
import csv, glob, json, os, subprocess, sys, tempfile

here = os.path.dirname(os.path.abspath(__file__))
task = sys.argv[1] if len(sys.argv) > 1 else 'halfcheetah'
runs = [('mopo_sparse', 'MOPO, H 20, 256 starts / epoch'), ('mopo_h5_sparse', 'MOPO, H 5, 256'),
        ('mopo_h20_dense', 'MOPO, H 20, 2500'), ('mopo_dense', 'MOPO, H 5, 2500 (default)'),
        ('mopo_dense500', 'MOPO, H 5, 10000 (500 epochs)'), ('maple_sparse', 'MAPLE, H 20, 256'),
        ('maple_dense', 'MAPLE, H 20, 2500 (default)'), ('redmo_sparse', 'ReDM-o, H 20, 256'), ('redmo_dense', 'ReDM-o, H 20, 2500 (default)')]
if task == 'hopper':
    runs = [('mopo_dense', 'MOPO, H 5, 2500 (default)'), ('mopo_h20_500ep', 'MOPO, H 20, 2500 (500 epochs)'),
            ('maple_dense', 'MAPLE, H 20, 2500 (default)'), ('redmo_dense', 'ReDM-o, H 20, 2500 (default)')]
folder, title, png = here, f'{task}-medium (200k, redm collect), seed 0', os.path.join(here, 'curves.png' if task == 'halfcheetah' else f'curves_{task}.png')
if task == 's18':
    runs = [('redmo_e300', 'ReDM-o'), ('maple_e300', 'MAPLE'), ('mopo_e300', 'MOPO (H 5)'), ('td3bc_e300', 'TD3+BC')]
    folder = os.path.join(here, '..', 's18_e300')
    title, png = 'halfcheetah-medium (200k, made again in session 17), seed 0, defaults, 300 epochs', os.path.join(folder, 'curves.png')
# Each run tag names one epoch CSV, or (s19) a glob over the seeds whose curves are averaged.
files = lambda tag: [os.path.join(folder, f"{'hopper' if task == 'hopper' else 'hc'}_medium_{tag}.epoch.csv")]
if task == 's19':
    runs = [('redmo', 'ReDM-o'), ('maple', 'MAPLE'), ('mopo', 'MOPO (H 5)'), ('mopoperstep', 'MOPO (H 5), elite per step (session 20)'), ('td3bc', 'TD3+BC')]
    folder = os.path.join(here, '..', 's19_hopper_random')
    title, png = 'hopper-random (200k, redm collect), defaults, mean over seeds', os.path.join(folder, 'curves.png')
    files = lambda tag: sorted(glob.glob(os.path.join(folder, f'hopper_random_{tag}_s*.epoch.csv')))
series = []
for tag, label in runs:
    curves = [[r for r in csv.DictReader(open(p)) if r['normalized_score']] for p in files(tag) if os.path.exists(p)]
    if not curves:
        continue
    n = min(len(c) for c in curves)
    y = [sum(float(c[i]['normalized_score']) for c in curves) / len(curves) for i in range(n)]
    series.append({'label': label + (f' ({len(curves)} seeds)' if task == 's19' else ''), 'x': [200 * int(curves[0][i]['epoch']) for i in range(n)], 'y': y})
spec = {'size': [9, 5.5], 'title': title, 'xlabel': 'SAC updates', 'ylabel': 'D4RL-normalised score', 'series': series}
with tempfile.NamedTemporaryFile('w', suffix='.json', delete=False) as f:
    json.dump(spec, f)
subprocess.run([sys.executable, os.path.join(here, '..', '..', '..', 'scripts', 'plot.py'), f.name, png], check=True)
os.unlink(f.name)
