"""Why the predicted reconstruction error fails on few-marker views.

A synthetic copy of the quick 10 mm preset's geometry (four 1024-px views,
~40 markers each; the simulator's true cameras project the stepped field with
5 um iid deviations and 0.02 px noise, and the glass field with 0.02 px noise;
no rendering) is calibrated with MC many times.  Printed:
- the marginal standard deviations of the estimates against MC's reported
  ones (the covariance is right);
- the glass-field reconstruction uncertainty from the linear covariance and
  from the empirical covariance of the re-calibrations, both propagated with
  the same Jacobian at the first estimate, against the measured errors.

Run:  PYTHONPATH=src python bench/bench_prediction.py [--runs 40]
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "bench"))

from _synth import project_views  # noqa: E402
from microcal.calibrate import calibrate  # noqa: E402
from microcal.calibrate.methods import as_correspondences  # noqa: E402
from microcal.calibrate.params import CameraState  # noqa: E402
from microcal.io import read_json  # noqa: E402
from microcal.measure.evaluate import (_layout_of, _obs, eval_cameras,  # noqa: E402
                                       evaluate_reconstruction, recon_jacobian, reconstruct)
from microcal.simulate.scenes import simulate_perspective, truth_calibration  # noqa: E402


def _near(rv, ref):
    """The Rodrigues vector of the same rotation nearest to ``ref`` (near pi
    two vectors describe it)."""
    th = np.linalg.norm(rv)
    alt = rv - 2 * np.pi * rv / th if th > 0 else rv
    return alt if np.linalg.norm(alt - ref) < np.linalg.norm(rv - ref) else rv


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=40)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    d = Path(tempfile.mkdtemp(prefix="microcal_pred_"))
    simulate_perspective(d, "10mm-5.9", seed=3, quick=True)  # cameras and layout only
    tr = read_json(d / "truth.json")
    ids = np.array(tr["field_nominal"]["ids"])
    nom = np.array(tr["field_nominal"]["xyz"])
    gids = np.array(tr["glass_true"]["ids"])
    gxyz = np.array(tr["glass_true"]["xyz"])
    cal_ims = [im for im in tr["images"] if im["role"] == "calibration"]
    ev_ims = [im for im in tr["images"] if im["role"] == "evaluation"]
    size = tuple(cal_ims[0]["camera"]["image_size"])

    rng = np.random.default_rng(0)
    cv = project_views(cal_ims, ids, nom + rng.normal(0, 0.005, nom.shape), nom, 0.02, rng)
    ev = project_views(ev_ims, gids, gxyz, gxyz, 0.02, rng)
    r = calibrate(cv, "mc", "k1-k2", size)
    e0 = evaluate_reconstruction(r, ev, gids, gxyz)
    lay, x, cov = _layout_of(r)
    free = np.flatnonzero(lay.free_mask())
    sd = np.sqrt(np.diag(cov))
    views = as_correspondences(ev)
    gi, img, pt, uv = _obs(views)
    X0, nv = reconstruct(eval_cameras(r, views, lay.unpack(x)), img, pt, uv, len(gi))
    ok = nv >= 2
    D = recon_jacobian(r, views, lay, x, sd, img, pt, uv, len(gi), X0, ok)

    ref = copy.deepcopy(r.state())
    est, meas = [], []
    for k in range(a.runs):
        rk = np.random.default_rng(100 + k)
        cvk = project_views(cal_ims, ids, nom + rk.normal(0, 0.005, nom.shape), nom, 0.02, rk)
        evk = project_views(ev_ims, gids, gxyz, gxyz, 0.02, rk)
        rr = calibrate(cvk, "mc", "k1-k2", size)
        st = rr.state()
        st.rvecs = np.array([_near(v, w) for v, w in zip(st.rvecs, ref.rvecs)])
        est.append(lay.pack(st)[free])
        meas.append(evaluate_reconstruction(rr, evk, gids, gxyz, predict=False)["recon_error_um"]["rms"])
    E = np.array(est)
    emp = np.cov(E.T)

    def prop(C):
        return float(np.sqrt(np.einsum("ik,kl,il->i", D, C, D).reshape(-1, 3).sum(1).mean()) * 1e3)

    # the same propagation with the Jacobian at the true cameras
    tru = truth_calibration(d).state()  # in the bench's lens model (k1-k2: no tangential terms)
    stt = CameraState(tru.intrinsics, tru.k[: len(ref.k)], ref.t,
                      np.array([_near(v, w) for v, w in zip(tru.rvecs, ref.rvecs)]), tru.C)
    xt = lay.pack(stt)
    Xt, nvt = reconstruct(eval_cameras(r, views, lay.unpack(xt)), img, pt, uv, len(gi))
    Dt = recon_jacobian(r, views, lay, xt, sd, img, pt, uv, len(gi), Xt, nvt >= 2)

    def prop_t(C):
        return float(np.sqrt(np.einsum("ik,kl,il->i", Dt, C, Dt).reshape(-1, 3).sum(1).mean()) * 1e3)

    names = lay.free_names()
    ratio = np.sqrt(np.diag(emp)) / sd
    print(f"== Predicted reconstruction error on few-marker views ({a.runs} MC re-calibrations, "
          f"{np.mean([len(v['points']) for v in cv]):.0f} markers per view, 4 views) ==")
    print(f"principal distance sd {100 * sd[names.index('fx')] / r.K[0, 0]:.2f} % of c "
          f"(flag 'reliable': {e0['predicted_um'].get('reliable')})")
    print(f"empirical / reported sd, all {len(free)} parameters: median {np.median(ratio):.2f}, "
          f"range {ratio.min():.2f}-{ratio.max():.2f}")
    print(f"calibration term of the glass reconstruction: linear covariance {prop(cov):.1f} um, "
          f"empirical covariance {prop(emp):.1f} um (same Jacobian, at the first estimate); "
          f"at the true cameras {prop_t(cov):.1f} and {prop_t(emp):.1f} um")
    print(f"measured epsilon_recon over the runs: mean {np.mean(meas):.2f} um, "
          f"max {np.max(meas):.2f} um; predicted (total) {e0['predicted_um']['rms_um']:.1f} um")
    print(f"\nbench total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
