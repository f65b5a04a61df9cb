"""What `microcal calibrate` reads and how long it takes, against a peer run
in the same process that detects every image of the dataset first (what the
perspective job did when it processed every role).

On the simulated 10 mm / 5.9 mm set (3 x 3 stage grid: 9 calibration, 9
glass-field and 10 chessboard images) it prints, for ``calibrate_dataset``
with ``mcco``: the number of manifest reads, target builds and detected
images, the wall time (median of ``--runs``), and the same for the peer;
then ``evaluate_dataset`` after it, with the images it detects and how many
of them the calibration had detected already (none may be detected twice).
These in-process figures run with the on-disk detection cache off.  Then,
as a user runs them, the commands in new processes with the cache on:
``microcal calibrate``, ``microcal evaluate`` twice and ``microcal
calibrate`` again, each with its wall time and the images it detected
(the second evaluate and the second calibrate must detect none and print
the same figures).

Run:  PYTHONPATH=src python bench/bench_pipeline.py [--runs 3] [--data DIR]
(the dataset is simulated once into $MICROCAL_BENCH_DIR, default
/tmp/microcal_bench, unless --data names one).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from microcal.calibrate.methods import calibrate  # noqa: E402
from microcal.pipeline import correspond as pcorr  # noqa: E402
from microcal.pipeline import dataset as pds  # noqa: E402
from microcal.pipeline import perspective as pp  # noqa: E402

BENCH_DIR = Path(os.environ.get("MICROCAL_BENCH_DIR", "/tmp/microcal_bench"))
os.environ["MICROCAL_CACHE_DIR"] = "off"  # the in-process figures: every detection counted and timed

#: one CLI command in a new process, counting the detections it makes
_COUNTED_CLI = """
import json, sys
from microcal.pipeline import correspond as pcorr
calls = []
real = pcorr._dm.detect_markers
def counted(image, target, path=None, **kw):
    calls.append(path)
    return real(image, target, path=path, **kw)
pcorr._dm.detect_markers = counted
from microcal.cli import main
code = main(sys.argv[1:])
print(json.dumps({"detected": calls}), file=sys.stderr)
sys.exit(code)
"""


class Counted:
    """Counts manifest reads, target builds and detections while active."""

    def __enter__(self):
        self.loads, self.targets, self.detected = 0, [], []
        self._saved = (pds.load_dataset, pds.load_target, pcorr._dm.detect_markers)
        real_ds, real_t, real_d = self._saved

        def load_dataset(folder):
            self.loads += 1
            return real_ds(folder)

        def load_target(spec, base=None):
            self.targets.append(spec)
            return real_t(spec, base=base)

        def detect_markers(image, target, path=None, **kw):
            self.detected.append(path)
            return real_d(image, target, path=path, **kw)

        pds.load_dataset, pds.load_target, pcorr._dm.detect_markers = load_dataset, load_target, detect_markers
        pp._CACHE.clear()
        return self

    def __exit__(self, *exc):
        pds.load_dataset, pds.load_target, pcorr._dm.detect_markers = self._saved
        pp._CACHE.clear()
        return False


def now(d: Path):
    """The perspective job as it is: only the calibration images are read."""
    with Counted() as c:
        t = time.perf_counter()
        cam = pp.calibrate_dataset(d, "mcco", "k1-k2")
        dt = time.perf_counter() - t
    return dt, c, cam


def peer(d: Path):
    """Every image detected first, then the same calibration on the
    calibration images (the job before it read only the roles it needs)."""
    with Counted() as c:
        t = time.perf_counter()
        job = pds.open_dataset(d)
        corr = pcorr.correspond_dataset(job)
        views = pp.calibration_views(job, corr)
        res = calibrate(views, "mcco", "k1-k2", job.image_size)
        dt = time.perf_counter() - t
    return dt, c, res


def _dataset(args) -> Path:
    if args.data:
        return Path(args.data)
    from microcal.simulate.scenes import simulate_perspective

    d = BENCH_DIR / "pipeline_10mm-5.9_3x3_s1"
    if not (d / "dataset.json").exists():
        print(f"  simulating 10mm-5.9 (3x3) into {d} ...", file=sys.stderr, flush=True)
        simulate_perspective(d, "10mm-5.9", seed=1, grid=(3, 3))
    return d


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--data", default=None, help="a perspective dataset folder (default: simulated)")
    args = ap.parse_args(argv)
    d = _dataset(args)
    t_now, t_peer = [], []
    for _ in range(args.runs):  # interleaved, so both see the same machine load
        dt, c_now, cam = now(d)
        t_now.append(dt)
        dt, c_peer, res = peer(d)
        t_peer.append(dt)
    ds = pds.open_dataset(d).dataset
    roles = {r.name: r.role for r in ds.images}
    print(f"== microcal calibrate (mcco, k1-k2) on {d.name}: {len(ds.images)} images "
          f"({sum(v == 'calibration' for v in roles.values())} calibration, "
          f"{sum(v == 'evaluation' for v in roles.values())} evaluation, "
          f"{sum(v == 'zhang' for v in roles.values())} zhang)")
    for name, c, ts in (("now ", c_now, t_now), ("peer", c_peer, t_peer)):
        det = [roles.get(p) for p in c.detected]
        print(f"  {name}: manifest read {c.loads}x, targets built {len(c.targets)} ({', '.join(c.targets)}), "
              f"images detected {len(c.detected)} (calibration {det.count('calibration')}, "
              f"evaluation {det.count('evaluation')}); wall {statistics.median(ts):.2f} s "
              f"(median of {len(ts)})")
    print(f"  ratio now / peer: {statistics.median(t_now) / statistics.median(t_peer):.2f}")
    print(f"  same camera: K equal {bool((abs(cam['K'][0][0] - res.K[0, 0]) < 1e-9))}, "
          f"repro rms {cam['repro_error_px']['rms']:.5f} vs {res.repro_error_px['rms']:.5f} px")
    cal_detected = set(c_now.detected)
    with Counted() as c:
        t = time.perf_counter()
        ev = pp.evaluate_dataset(d, cam)
        dt = time.perf_counter() - t
    again = sorted(set(c.detected) & cal_detected)
    print(f"== microcal evaluate after it: images detected {len(c.detected)} "
          f"(evaluation {sum(roles.get(p) == 'evaluation' for p in c.detected)}), "
          f"detected again {len(again)}; recon rms {ev['recon_error_um']['rms']:.3f} um; {dt:.2f} s")
    new_processes(d)


def _cli(args, cache: Path):
    """Run ``microcal ARGS`` in a new process with the cache in ``cache``:
    (wall s, images detected, stdout)."""
    env = dict(os.environ, MICROCAL_CACHE_DIR=str(cache),
               PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _COUNTED_CLI, *args], env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if r.returncode:
        raise SystemExit(f"microcal {' '.join(args)} failed: {r.stderr[-2000:]}")
    detected = json.loads(r.stderr.strip().splitlines()[-1])["detected"]
    return dt, detected, r.stdout


def new_processes(d: Path) -> None:
    """The commands as a user runs them, each in a new process, cache on."""
    with tempfile.TemporaryDirectory(prefix="microcal_bench_cache_") as tmp:
        cache, cam = Path(tmp) / "cache", Path(tmp) / "camera.json"
        cal = ["calibrate", str(d), "--method", "mcco", "--lens", "k1-k2", "--out", str(cam), "--overwrite"]
        ev = ["evaluate", str(d), "--camera", str(cam), "--json"]
        print("== the commands in new processes, on-disk detection cache on (empty at the start)")
        rows = [("calibrate", *_cli(cal, cache)), ("evaluate", *_cli(ev, cache)),
                ("evaluate again", *_cli(ev, cache)), ("calibrate again", *_cli(cal, cache))]
        n_entries = sum(1 for _ in cache.rglob("*.json"))
        recon = []
        for name, dt, detected, out in rows:
            extra = ""
            if name.startswith("evaluate"):
                rms = json.loads(out)["recon_error_um"]["rms"]
                recon.append(rms)
                extra = f", recon rms {rms:.3f} um"
            print(f"  {name:16s} images detected {len(detected):2d}; wall {dt:6.2f} s{extra}")
        print(f"  cache entries {n_entries}; second evaluate / first: wall ratio {rows[2][1] / rows[1][1]:.2f}, "
              f"same recon rms: {recon[0] == recon[1]}; second calibrate / first: "
              f"{rows[3][1] / rows[0][1]:.2f}")


if __name__ == "__main__":
    main()
