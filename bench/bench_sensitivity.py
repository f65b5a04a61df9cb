"""What the glass-field evaluation (H Sec. 2.6) can see: the simulator's true
camera, perturbed one way at a time, judged by epsilon_recon.

Each intrinsic error is applied twice:
- "resected": the poses of the calibration stage positions are then solved
  on the stepped field with the perturbed intrinsics held (what the Zhang
  baseline of the pipeline does, and what every calibration does implicitly:
  its poses are consistent with its intrinsics);
- "poses kept": the true poses are kept (an inconsistent camera, as when
  intrinsics from one calibration are combined with poses from elsewhere).

The stage rows scale or perturb the camera positions (the baseline of the
triangulation).  The glass field lies in the focus plane, inside the
calibrated volume, as it must under a sub-millimetre depth of field.

Run:  PYTHONPATH=src python bench/bench_sensitivity.py [--quick]
(uses the datasets of bench_calibrate.py, cached in $MICROCAL_BENCH_DIR).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "bench"))

from bench_calibrate import dataset  # noqa: E402
from microcal.calibrate.methods import CalibrationResult, resect  # noqa: E402
from microcal.measure.evaluate import evaluate_reconstruction  # noqa: E402
from microcal.pipeline.dataset import open_dataset  # noqa: E402
from microcal.pipeline.perspective import calibration_views, evaluation_views  # noqa: E402
from microcal.simulate.scenes import truth_calibration  # noqa: E402


def perturbed(cal: CalibrationResult, *, dc=0.0, dh=(0.0, 0.0), dk1=0.0, dt=(0.0, 0.0),
              baseline=0.0, jitter_um=0.0, rng=None) -> CalibrationResult:
    K = np.array(cal.K, float)
    K[0, 0] *= 1 + dc
    K[1, 1] *= 1 + dc
    K[0, 2] += dh[0]
    K[1, 2] += dh[1]
    k = list(cal.k)
    k[0] = k[0] * (1 + dk1)
    t = (cal.t[0] + dt[0], cal.t[1] + dt[1])
    C = [np.array(c, float) for c in cal.C]
    c0 = np.mean(C, axis=0)
    C = [c0 + (c - c0) * np.array([1 + baseline, 1 + baseline, 1.0]) for c in C]
    if jitter_um:
        C = [c + np.r_[rng.normal(0, jitter_um * 1e-3, 2), 0.0] for c in C]
    out = CalibrationResult.from_dict(dict(cal.to_dict(), K=K.tolist(),
                                           distortion={"convention": "opencv", "k": k, "t": list(t)}))
    return dataclasses.replace(out, R=[np.array(r) for r in cal.R], C=C, lens=cal.lens)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--preset", default="10mm-5.9")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    d, corr = dataset(a.preset, quick=a.quick)
    ds = open_dataset(d)
    gt = ds.target_of(ds.by_role("evaluation")[0])
    ev_views = evaluation_views(d, corr)
    cal_views = calibration_views(d, corr)
    truth = truth_calibration(d)
    c_true = truth.K[0, 0]
    print(f"== What epsilon_recon sees: {a.preset}, true camera perturbed (c = {c_true:.1f} px) ==")

    def recon(cal):
        e = evaluate_reconstruction(cal, ev_views, gt.ids, gt.xyz, predict=False)["recon_error_um"]
        return e["rms"], e["xy"], e["z"]

    def row(name, cal_kept, resected=True):
        r1 = recon(cal_kept)
        s = f"{name:<34s} {r1[0]:10.2f} {r1[1]:8.2f} {r1[2]:8.2f}"
        if resected:
            rs = dataclasses.replace(resect(cal_kept, cal_views), stage_xy_mm=truth.stage_xy_mm)
            r2 = recon(rs)
            dz = float(np.mean([c[2] for c in rs.C]) - np.mean([c[2] for c in truth.C]))
            s += f" {r2[0]:10.2f} {r2[1]:8.2f} {r2[2]:8.2f} {dz * 1000:10.0f}"
        print(s, flush=True)

    print(f"{'perturbation':<34s} {'kept RMS':>10s} {'xy':>8s} {'z':>8s} {'resect RMS':>10s} "
          f"{'xy':>8s} {'z':>8s} {'dZcam um':>10s}")
    row("none (true camera)", truth)
    for dc in (0.005, 0.02, 0.05, 0.20):
        row(f"principal distance {dc * 100:+.1f} %", perturbed(truth, dc=dc))
    for dh in (5.0, 20.0):
        row(f"principal point hx {dh:+.0f} px", perturbed(truth, dh=(dh, 0.0)))
    for dk in (0.01, 0.05):
        row(f"k1 {dk * 100:+.0f} % ({truth.k[0] * dk:+.4f})", perturbed(truth, dk1=dk))
    row("tangential p1 +1e-4", perturbed(truth, dt=(1e-4, 0.0)))
    for b in (0.001, 0.01):
        row(f"stage baseline scale {b * 100:+.1f} %", perturbed(truth, baseline=b), resected=False)
    rng = np.random.default_rng(0)
    for j in (1.0, 5.0):
        row(f"stage position noise {j:.0f} um", perturbed(truth, jitter_um=j, rng=rng), resected=False)
    print("   kept: intrinsics perturbed, true poses; resect: poses re-solved on the stepped field "
          "with the perturbed intrinsics held; dZcam: mean camera height change of the resection")
    print(f"\nbench total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
