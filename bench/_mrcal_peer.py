"""mrcal peer solve (run with Debian's system python, which has python3-mrcal):
surveyed-points calibration, all points fixed, one intrinsics set, a pose per
image.  Reads an .npz written by bench_calibrate.py, writes a JSON result."""

import json
import sys
import time

import numpy as np
import mrcal

d = np.load(sys.argv[1])
uv, img, pt, P = d["uv"], d["img"].astype(np.int32), d["pt"].astype(np.int32), d["points"]
K0, size = d["K0"], d["size"]
rt0 = d["rt0"]  # (M, 6) rvec, t of the start
M = rt0.shape[0]
intr = np.array([[K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2], 0, 0, 0, 0, 0]], float)
extr = rt0.astype(float).copy()
pts = P.astype(float).copy()
obs = np.c_[uv, np.ones(len(uv))]
idx = np.c_[pt, np.zeros(len(pt), np.int32), img].astype(np.int32)
t = time.perf_counter()
stats = mrcal.optimize(intr, extr, None, pts, None, None, obs, idx, "LENSMODEL_OPENCV5",
                       np.array([size], np.int32), Npoints_fixed=len(pts),
                       do_optimize_frames=False, point_min_range=1.0, point_max_range=1000.0,
                       do_apply_outlier_rejection=False, do_apply_regularization=False,
                       verbose=False)
dt = time.perf_counter() - t
x = stats["x"]
r = np.asarray(x)[: 2 * len(uv)]
json.dump({"time_s": dt, "intrinsics": intr[0].tolist(), "rt": extr.tolist(),
           "rms_px": float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2)),
           "version": getattr(mrcal, "__version__", "?")}, open(sys.argv[2], "w"))
