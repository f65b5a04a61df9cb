"""Print the measured figures of microcal.camera (distortion round trips, cv2 agreement, Jacobians, from_P, conversions).

Run: python bench/bench_camera.py
"""
import sys, time
import numpy as np, cv2
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "tests" / "camera"))
from test_distortion import image_points, below_10_percent, invertible
from test_pinhole import random_camera, points_in_view, central, rel_err
from microcal.camera import Distortion, PinholeCamera, convert
from microcal.geometry import rodrigues

rng = np.random.default_rng(2026)
# 1 round trips
worst = {}
for i in range(2000):
    c = [800.0, 1500.0, 2600.0, 8000.0][i % 4]
    n = int(rng.integers(0, 5))
    d = Distortion(k=tuple((rng.uniform(-0.5, 0.5, 4) * [1, 1, 1, 0.6])[:n]),
                   t=tuple(rng.uniform(-2e-3, 2e-3, 2)), convention=["opencv", "undistort"][(i // 4) % 2])
    p = image_points(int(rng.integers(1 << 31)), c_px=c)
    p = p[below_10_percent(d, p) & invertible(d, p)]
    q = d.polynomial(p)
    if d.convention == "opencv":
        e = max(np.abs(d.undistort(d.distort(p)) - p).max(initial=0), np.abs(d.distort(d.undistort(q)) - q).max(initial=0))
    else:
        e = max(np.abs(d.distort(d.undistort(p)) - p).max(initial=0), np.abs(d.undistort(d.distort(q)) - q).max(initial=0))
    worst[c] = max(worst.get(c, 0), e * c)
print("round trip max px (target <= 1e-9):", {int(k): f"{v:.2e}" for k, v in worst.items()})
# 2 cv2
w = 0
for s in range(300):
    r = np.random.default_rng(s)
    cam = random_camera(r, "opencv", skew=False, n_k=3)
    rvec = r.normal(size=3)
    cam = cam.with_pose(cv2.Rodrigues(rvec)[0], cam.C)
    X = points_in_view(cam, r, max_r=0.45)
    ref, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, cam.t_cam_world, cam.K, np.array(cam.distortion.to_opencv()))
    w = max(w, np.abs(ref.reshape(-1, 2) - cam.project(X)).max())
print(f"cv2.projectPoints max |diff| px over 300 cameras x 40 points (target <= 1e-9): {w:.2e}")
# 3 Jacobians
J_worst = {}
for conv in ("opencv", "undistort"):
    for s in range(10):
        r = np.random.default_rng(100 + s)
        cam = random_camera(r, conv)
        X = points_in_view(cam, r)
        uv, J = cam.project_jacobian(X)
        p = cam.intrinsics
        nums = {
            "intrinsics": central(lambda q: cam.with_intrinsics(q).project(X), p, 1e-5 * np.maximum(np.abs(p), 1)),
            "distortion": central(lambda q: cam.with_distortion(Distortion.from_params(q, conv)).project(X), cam.distortion.params, 1e-6),
            "pose": central(lambda q: cam.with_pose_delta(q[:3], q[3:]).project(X), np.zeros(6), 1e-6),
            "points": np.stack([central(lambda q: cam.project(q[None])[0], x, 1e-5) for x in X]),
        }
        for k, v in nums.items():
            J_worst[(conv, k)] = max(J_worst.get((conv, k), 0), rel_err(v, J[k]))
print("Jacobian rel. error vs central differences (target <= 1e-6):")
for k, v in J_worst.items():
    print(f"   {k[0]:9s} {k[1]:10s} {v:.2e}")
# 4 P round trip
eK = eR = eC = 0
for s in range(300):
    r = np.random.default_rng(1000 + s)
    cam = random_camera(r)
    b = PinholeCamera.from_P(-3.7 * cam.P, cam.image_size)
    eK = max(eK, np.abs(b.K - cam.K).max() / np.abs(cam.K).max())
    eR = max(eR, np.abs(b.R - cam.R).max())
    eC = max(eC, np.abs(b.C - cam.C).max())
print(f"from_P round trip over 300 cameras (skew, P scaled by -3.7): K rel {eK:.1e}, R {eR:.1e}, C {eC:.1e} mm")
# 5 conversions
K = np.array([[2600.0, 0, 1023.5], [0, 2600.0, 1023.5], [0, 0, 1]])
print("convert residuals (K c=2600 px, 2048x2048, 41x41 grid, max px):")
for d in [Distortion(k=(-0.05, 0.01), t=(1e-4, -1e-4), convention="undistort"),
          Distortion(k=(-0.2, 0.05), t=(3e-4, 2e-4), convention="undistort"),
          Distortion(k=(-0.2, 0.05, 0.0, 0.02), convention="opencv")]:
    for conv in ("opencv", "undistort"):
        out, res = convert(d, conv, K=K, image_size=(2048, 2048))
        print(f"   {d.convention:9s} k={d.k} -> {conv:9s}: {res:.3g} px")
# 6 speed
xy = np.random.default_rng(0).uniform(-0.4, 0.4, (2048 * 2048, 2))
for conv in ("opencv", "undistort"):
    d = Distortion(k=(-0.2, 0.05, 0.01), t=(1e-4, 2e-4), convention=conv)
    t0 = time.perf_counter(); d.distort(xy); t1 = time.perf_counter(); d.undistort(xy); t2 = time.perf_counter()
    print(f"4.2 M points, {conv:9s}: distort {t1 - t0:.2f} s, undistort {t2 - t1:.2f} s")
