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
from bench_calibrate import dataset  # noqa: E402
from microcal.camera import PinholeCamera
from microcal.calibrate import calibrate
from microcal.measure.evaluate import evaluate_reconstruction
d, _ = dataset('10mm-5.9')
tr = json.load(open(Path(d) / 'truth.json'))
ids = np.array(tr['field_nominal']['ids']); nom = np.array(tr['field_nominal']['xyz'])
gids = np.array(tr['glass_true']['ids']); gtrue = np.array(tr['glass_true']['xyz'])
cal_ims = [im for im in tr['images'] if im['role'] == 'calibration']
ev_ims = [im for im in tr['images'] if im['role'] == 'evaluation']
rng = np.random.default_rng(5)
def views_for(ims, pid, pts, noise):
    out = []
    for im in ims:
        cam = PinholeCamera.from_dict(im['camera'])
        uv = cam.project(pts, on_fail='nan')
        w, h = cam.image_size
        ok = np.isfinite(uv).all(1) & (uv[:, 0] > 40) & (uv[:, 0] < w - 40) & (uv[:, 1] > 40) & (uv[:, 1] < h - 40)
        uvn = uv[ok] + rng.normal(0, noise, (ok.sum(), 2))
        out.append({"path": im['path'], "stage_xy_mm": im['stage_xy_mm'],
                    "points": [{"id": int(i), "u": float(a), "v": float(b), "X": 0.0, "Y": 0.0, "Z": 0.0}
                               for i, (a, b) in zip(pid[ok], uvn)]})
    return out
def set_xyz(views, pid, xyz):
    d = dict(zip(pid.tolist(), xyz.tolist()))
    for v in views:
        for p in v['points']:
            p['X'], p['Y'], p['Z'] = d[p['id']]
    return views
levels = np.round(nom[:, 2], 3)
for label, dev in [
    ("iid 5 um", rng.normal(0, 0.005, nom.shape)),
    ("level offsets (0.5 mm level +8 um, 1.0 mm level +15 um) + iid 2 um",
     np.where(levels[:, None] == 0.5, [0, 0, 0.008], 0) + np.where(levels[:, None] == 1.0, [0, 0, 0.015], 0)
     + rng.normal(0, 0.002, nom.shape)),
]:
    true = nom + dev
    cv = set_xyz(views_for(cal_ims, ids, true, 0.01), ids, nom)
    ev = views_for(ev_ims, gids, gtrue, 0.01)
    row = []
    for m in ("sc", "mc", "mcco"):
        r = calibrate(cv, m, "k1-k2", (2048, 2048))
        e = evaluate_reconstruction(r, ev, gids, gtrue, predict=False)
        row.append(f"{m} {e['recon_error_um']['rms']:.2f} um (repro {r.repro_error_px['rms']:.3f} px, cx {r.K[0,0]:.1f})")
    print(label, "|", "; ".join(row))
print("true cx", tr['images'][0]['camera']['K'][0][0])
