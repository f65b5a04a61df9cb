"""Benchmark: the full H study (every lens preset of H Table 1 x SC, MC, MCCo, Zhang) on dask.distributed.

Prints, as a table:

1. the wall time of simulating and detecting every preset's dataset (2 workers, cold cache);
2. the wall time of the calibrate -> evaluate grid on 1 worker and on 2 workers
   over the same cached datasets, and the speed-up of 2 workers over 1 (the
   peer run in the same process);
3. the full study's wall time on 2 cores (1. + the 2-worker grid);
4. the best reconstruction error per lens and method (like H Table 2) with its spacer.

Usage::

    PYTHONPATH=src python bench/bench_study.py               # the full study (long: ~28 simulations)
    PYTHONPATH=src python bench/bench_study.py --quick       # quick datasets (1024 px crops)
    PYTHONPATH=src python bench/bench_study.py --quick --presets 10mm-4.4,10mm-5.9,16mm-10.1
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def _grid_only(presets, methods, work, quick, n_workers, out, simulate_opts):
    from microcal.pipeline.study import run_study

    res = run_study(out, presets=presets, methods=methods, lens_models=["k1-k2"], seeds=1, n_workers=n_workers,
                    quick=quick, work_dir=work, progress=True, report=False, simulate_opts=simulate_opts)
    return res, res["compute_s"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="quick (small) simulated datasets")
    ap.add_argument("--presets", default="all", help="comma-separated presets (default: all of H Table 1)")
    ap.add_argument("--methods", default="sc,mc,mcco,zhang")
    ap.add_argument("--work", default=None, help="simulation cache (default: a new temporary folder)")
    ap.add_argument("--out", default=None, help="where study.csv / report.html of the 2-worker run go")
    ap.add_argument("--cold-peer", action="store_true",
                    help="also simulate + detect everything again on 1 worker (a second, cold cache) for the "
                         "speed-up of the whole study (doubles the run time)")
    args = ap.parse_args(argv)

    from microcal.pipeline.study import run_study
    from microcal.simulate.optics import PRESETS

    presets = list(PRESETS) if args.presets == "all" else [p.strip() for p in args.presets.split(",") if p.strip()]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    work = Path(args.work or tempfile.mkdtemp(prefix="microcal-bench-study-"))
    out = Path(args.out or work / "out")
    print(f"bench_study: {len(presets)} presets x {len(methods)} methods = {len(presets) * len(methods)} cells, "
          f"quick={args.quick}, cpu_count={os.cpu_count()}, work={work}", flush=True)

    # 1. simulate + detect every dataset once (cold cache, 2 workers): a study with a method that
    #    needs nothing but the dataset (dlt is the cheapest calibration) fills the cache
    warm = run_study(work / "warm", presets=presets, methods=["dlt"], lens_models=["none"], n_workers=2,
                     quick=args.quick, work_dir=work, progress=True, report=False)
    t_sim = warm["compute_s"]
    t_sim1 = None
    if args.cold_peer:
        w1 = run_study(work / "warm1", presets=presets, methods=["dlt"], lens_models=["none"], n_workers=1,
                       quick=args.quick, work_dir=work / "cold1", progress=True, report=False)
        t_sim1 = w1["compute_s"]

    # 2. the grid over the cached datasets, 1 worker then 2 workers
    r1, t1 = _grid_only(presets, methods, work, args.quick, 1, work / "one", None)
    r2, t2 = _grid_only(presets, methods, work, args.quick, 2, out, None)
    if r2["n_failed"] or r1["n_failed"]:
        print(f"failed cells: 1 worker {r1['n_failed']}, 2 workers {r2['n_failed']}")
        for r in r2["rows"]:
            if r["status"] != "ok":
                print(f"  {r['preset']} {r['method']}: {r['error']}")
    # the report of the 2-worker run
    from microcal.io import read_json
    from microcal.report import write_report

    write_report(read_json(out / "results.json"), out / "report.html")

    cpu1 = sum(r.get("time_s") or 0 for r in r1["rows"] if isinstance(r.get("time_s"), float))
    print()
    print(f"{'figure':58s} {'value':>12s}")
    print(f"{'-' * 58} {'-' * 12}")
    print(f"{'LocalCluster start, 2 workers (s)':58s} {r2['cluster_start_s']:12.1f}")
    print(f"{'simulate + detect all datasets, 2 workers (s)':58s} {t_sim:12.1f}")
    if t_sim1 is not None:
        print(f"{'simulate + detect all datasets, 1 worker (s)':58s} {t_sim1:12.1f}")
        print(f"{'speed-up of simulate + detect, 2 workers / 1 worker':58s} {t_sim1 / t_sim:12.2f}")
    print(f"{'grid calibrate+evaluate, 1 worker (s)':58s} {t1:12.1f}")
    print(f"{'grid calibrate+evaluate, 2 workers (s)':58s} {t2:12.1f}")
    print(f"{'speed-up of the grid, 2 workers / 1 worker (peer: 1 worker)':58s} {t1 / t2:12.2f}")
    print(f"{'sum of cell times, 1 worker (s)':58s} {cpu1:12.1f}")
    print(f"{'full study on 2 cores: simulate+detect + 2-worker grid (s)':58s} {t_sim + t2:12.1f}")
    print(f"{'cells / failed':58s} {r2['n_cells']:>7d} / {r2['n_failed']:<3d}")
    print()
    best: dict = {}
    for r in r2["rows"]:
        v = r.get("recon_um")
        if r["status"] != "ok" or v is None or not math.isfinite(v):
            continue
        k = (r["lens_mm"], r["method"])
        if k not in best or v < best[k]["recon_um"]:
            best[k] = r
    print("best reconstruction error per lens and method (like H Table 2; H: MCCo 2.27 um at 10 mm / 5.9 mm)")
    print(f"{'lens (mm)':>9s} {'method':>7s} {'spacer (mm)':>11s} {'recon (um)':>11s} {'xy (um)':>9s} {'z (um)':>9s}"
          f" {'repro (px)':>10s}")
    for (lens, m), r in sorted(best.items()):
        print(f"{lens:9g} {m:>7s} {r['spacer_mm']:11g} {r['recon_um']:11.3g} {r['recon_xy_um']:9.3g} "
              f"{r['recon_z_um']:9.3g} {r['repro_px']:10.3g}")
    print(f"\nCSV: {out / 'study.csv'}  report: {out / 'report.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
