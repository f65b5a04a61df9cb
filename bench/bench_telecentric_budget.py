"""Error budget of the simulated telecentric bench (Q Sec. IV.A's class): each error source alone and all together, Monte Carlo over seeds, GUM-style table.

Usage::

    PYTHONPATH=src python bench/bench_telecentric_budget.py                 # quick plan, seeds 0-2 (about 10 CPU-minutes)
    PYTHONPATH=src python bench/bench_telecentric_budget.py --seeds 5 --json budget.json

Peer in the same run: the active-motion baseline's e_l (Q IV.E) on the same
images, and the all-sources run against the sum of its parts (the
quadrature sum of the single sources and the covariance shares), within two
Monte Carlo standard errors of the all-sources figure (the budget's own
consistency check; pipeline/telecentric_budget.py defines it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from microcal.pipeline.telecentric_budget import FIGURES, budget_rows, run_budget  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    b = run_budget(seeds=range(a.seeds), quick=True, progress=lambda s: print("  ", s, file=sys.stderr))
    wall = time.perf_counter() - t0
    rows = budget_rows(b)
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    cells = [[fmt(v) for v in r] for r in rows]
    w = [max(len(r[i]) for r in cells) for i in range(len(cells[0]))]
    print(f"\nTelecentric error budget, quick plan without DOF sweeps, default bench, seeds {b.seeds} ({wall:.0f} s)")
    for r in cells:
        print("  ".join(c.ljust(w[i]) for i, c in enumerate(r)))
    print()
    for f, (lab, unit) in FIGURES.items():
        ok = b.adds_up(f)
        tol = 2 * b.u_all_se[f]
        print(f"{lab}: dominant source {b.dominant(f)!r} ({100 * b.share[f][b.dominant(f)]:.0f} % of the quadrature sum, covariance share "
              f"{100 * b.cov_share[f][b.dominant(f)]:.0f} %); all together u = {b.u_all[f]:.4g} {unit}; quadrature sum {b.u_sum[f]:.4g} (ratio "
              f"{b.u_sum[f] / max(b.u_all[f], 1e-300):.3f}), variance difference {b.diff[f]:+.3g} (covariance term; 2 s.e. of u_all^2: {tol:.2g}): "
              f"{'adds up' if ok['quadrature'] else 'does NOT add up'}; covariance shares sum {b.cov_sum[f]:.3f}: {'adds up' if ok['covariance'] else 'does NOT add up'} "
              f"within 2 s.e.; not superposing: {100 * b.nonadditive[f]:.1f} % rms of u_all")
    print(f"ratio balls / active motion, RMS e_l all sources: {b.u_all['e_l_um'] / max(b.u_all['active_e_l_um'], 1e-300):.3f}")
    if a.json:
        a.json.write_text(json.dumps(b.to_dict()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
