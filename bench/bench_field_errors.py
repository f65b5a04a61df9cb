"""Which field errors does the glass-field evaluation (H Sec. 2.6) see?

Projects the stepped field through the simulator's true cameras of the
10 mm / 5.9 mm bench (no rendering: 0.01 px noise on exact projections),
with (a) iid 5 um deviations and (b) systematic step-height errors, and
prints the principal distance and the glass-field reconstruction error of
SC, MC and MCCo calibrated on the nominal field. It shows that a 1.5 %
principal-distance bias from systematic step heights leaves the
reconstruction error of a planar glass field, aligned rigidly, below 1 um:
the evaluation is blind to the c / working-distance trade-off.

Run: python bench/bench_field_errors.py
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _synth import project_views  # noqa: E402
from bench_calibrate import dataset  # noqa: E402
from microcal.calibrate import calibrate
from microcal.measure.evaluate import evaluate_reconstruction
d, _ = dataset('10mm-5.9')
tr = json.load(open(Path(d) / 'truth.json'))
ids = np.array(tr['field_nominal']['ids']); nom = np.array(tr['field_nominal']['xyz'])
gids = np.array(tr['glass_true']['ids']); gtrue = np.array(tr['glass_true']['xyz'])
cal_ims = [im for im in tr['images'] if im['role'] == 'calibration']
ev_ims = [im for im in tr['images'] if im['role'] == 'evaluation']
rng = np.random.default_rng(5)
levels = np.round(nom[:, 2], 3)
for label, dev in [
    ("iid 5 um", rng.normal(0, 0.005, nom.shape)),
    ("level offsets (0.5 mm level +8 um, 1.0 mm level +15 um) + iid 2 um",
     np.where(levels[:, None] == 0.5, [0, 0, 0.008], 0) + np.where(levels[:, None] == 1.0, [0, 0, 0.015], 0)
     + rng.normal(0, 0.002, nom.shape)),
]:
    true = nom + dev
    cv = project_views(cal_ims, ids, true, nom, 0.01, rng)
    ev = project_views(ev_ims, gids, gtrue, gtrue, 0.01, rng)
    row = []
    for m in ("sc", "mc", "mcco"):
        r = calibrate(cv, m, "k1-k2", (2048, 2048))
        e = evaluate_reconstruction(r, ev, gids, gtrue, predict=False)
        row.append(f"{m} {e['recon_error_um']['rms']:.2f} um (repro {r.repro_error_px['rms']:.3f} px, cx {r.K[0,0]:.1f})")
    print(label, "|", "; ".join(row))
print("true cx", tr['images'][0]['camera']['K'][0][0])
