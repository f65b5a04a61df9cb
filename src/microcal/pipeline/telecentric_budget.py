"""The telecentric bench's error budget: each error source alone and all together, by Monte Carlo over seeds, as a GUM-style table of each source's share.

Every run simulates the whole bench (images, the simulator's error sources
of :class:`~microcal.simulate.telecentric.BenchErrors`) and runs the whole
ball calibration and the Table I measurement on it
(:func:`~microcal.pipeline.telecentric.run_telecentric`).  For each figure
``F`` (a mean square over a run: of Table I's ``e_l`` and ``e_psi`` against
the commanded moves as Q has them, of the active-motion baseline's ``e_l``,
and of the intrinsics' relative errors) the standard uncertainty a source
contributes is::

    u_i^2 = mean_seeds F(source i alone) - mean_seeds F(no source)

(the sensor noise, always on, is the floor subtracted), its share
``u_i^2 / sum_j u_j^2``.  Independent sources add in quadrature, so
``sum_i u_i^2`` should equal ``u_all^2``; the table states the difference
with its Monte Carlo standard error (over seeds; the same seeds in every
configuration, so the differences are paired).
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["FIGURES", "BudgetResult", "figures_of", "budget_from_runs", "run_budget", "budget_rows"]

#: The budget's figures: key -> (label, unit of its root).
FIGURES = {
    "e_l_um": ("Table I e_l, balls (vs commanded)", "um"),
    "e_psi_deg": ("Table I e_psi, balls (vs commanded)", "deg"),
    "active_e_l_um": ("Table I e_l, active motion (vs commanded)", "um"),
    "intrinsics_ppm": ("intrinsics alpha, beta rel. error", "ppm"),
}


def figures_of(result: dict) -> dict:
    """Mean squares of one run's figures (the budget's ``F``) from a :func:`run_telecentric` result."""
    m = result["measure"]
    el = np.array([v["commanded_e_l_um"] for v in m["vectors"]], float)
    ep = np.array([v["commanded_e_psi_deg"] for v in m["vectors"] if v.get("commanded_e_psi_deg") is not None], float)
    ea = np.array([v["commanded_baseline_e_l_um"] for v in m["vectors"]], float)
    c = result["truth_comparison"]
    intr = [1e6 * c[k] for k in c if k.startswith(("alpha_rel_error_cam", "beta_rel_error_cam"))]
    return {"e_l_um": float(np.mean(el**2)), "e_psi_deg": float(np.mean(ep**2)), "active_e_l_um": float(np.mean(ea**2)), "intrinsics_ppm": float(np.mean(np.square(intr)))}


@dataclass
class BudgetResult:
    """Per figure: ``u`` (source -> standard uncertainty), ``share`` (source -> fraction), the all-sources ``u_all``, the quadrature sum and its check."""

    sources: list
    seeds: list
    u: dict
    share: dict
    u_all: dict
    u_sum: dict
    diff: dict
    diff_se: dict
    floor: dict
    runs: dict = field(default_factory=dict)

    def dominant(self, figure: str = "e_l_um") -> str:
        return max(self.share[figure], key=self.share[figure].get)

    def to_dict(self) -> dict:
        return {
            "model": "telecentric-error-budget",
            "version": 1,
            "sources": self.sources,
            "seeds": self.seeds,
            "figures": {
                f: {
                    "label": FIGURES[f][0],
                    "unit": FIGURES[f][1],
                    "u": self.u[f],
                    "share": self.share[f],
                    "u_all": self.u_all[f],
                    "u_quadrature_sum": self.u_sum[f],
                    "variance_sum_minus_all": self.diff[f],
                    "variance_sum_minus_all_se": self.diff_se[f],
                    "adds_up_within_2_se": bool(abs(self.diff[f]) <= 2.0 * self.diff_se[f]),
                    "floor": self.floor[f],
                    "dominant": self.dominant(f),
                }
                for f in FIGURES
            },
            "runs": self.runs,
        }


def budget_from_runs(runs: dict, sources) -> BudgetResult:
    """The budget from per-run figures.

    Parameters
    ----------
    runs : dict
        ``runs[config][seed] -> figures_of(...)`` with configs ``"none"``,
        ``"all"`` and each name in ``sources``; every config holds the same
        seeds.
    sources : sequence of str
    """
    sources = list(sources)
    need = ["none", "all", *sources]
    for k in need:
        if k not in runs:
            raise InputError(f"budget runs: configuration {k!r} is missing")
    seeds = sorted(runs["none"])
    for k in need:
        if sorted(runs[k]) != seeds:
            raise InputError(f"budget runs: configuration {k!r} has seeds {sorted(runs[k])}, expected {seeds}")
    n = len(seeds)
    if n < 2:
        raise InputError("budget: need >= 2 seeds for a Monte Carlo scatter")
    u, share, u_all, u_sum, diff, diff_se, floor = {}, {}, {}, {}, {}, {}, {}
    for f in FIGURES:
        F = {k: np.array([runs[k][s][f] for s in seeds]) for k in need}
        v = {k: float(np.mean(F[k] - F["none"])) for k in sources}
        u[f] = {k: math.sqrt(max(x, 0.0)) for k, x in v.items()}
        tot = sum(max(x, 0.0) for x in v.values())
        share[f] = {k: (max(x, 0.0) / tot if tot > 0 else 0.0) for k, x in v.items()}
        va = F["all"] - F["none"]
        u_all[f] = math.sqrt(max(float(np.mean(va)), 0.0))
        u_sum[f] = math.sqrt(tot)
        d = sum(F[k] - F["none"] for k in sources) - va
        diff[f] = float(np.mean(d))
        diff_se[f] = float(np.std(d, ddof=1) / math.sqrt(n))
        floor[f] = math.sqrt(float(np.mean(F["none"])))
    return BudgetResult(sources, seeds, u, share, u_all, u_sum, diff, diff_se, floor, runs)


def run_budget(errors=None, *, sources=None, seeds=(0, 1, 2), quick: bool = True, progress=None) -> BudgetResult:
    """Monte Carlo budget of a bench: simulate and calibrate it with no source, each source alone, and all.

    Parameters
    ----------
    errors : BenchErrors, optional
        The bench whose sources are budgeted (default: the documented defaults).
    sources : sequence of str, optional
        Names of :data:`~microcal.simulate.telecentric.ERROR_SOURCES`
        (default: every source the ball route sees; the plate's own
        tolerance does not enter it).
    seeds : sequence of int
        Monte Carlo seeds (the same in every configuration).
    quick : bool
        The quick capture plan (windows, smaller balls), without DOF sweeps.
    """
    from ..simulate.telecentric import ERROR_SOURCES, BenchErrors, simulate_telecentric
    from .telecentric import run_telecentric

    E = errors if errors is not None else BenchErrors()
    sources = [s for s in ERROR_SOURCES if s != "plate tolerance"] if sources is None else list(sources)
    bad = [s for s in sources if s not in ERROR_SOURCES]
    if bad:
        raise InputError(f"budget: unknown source(s) {bad}; expected some of {sorted(ERROR_SOURCES)}")
    seeds = [int(s) for s in seeds]
    say = progress or (lambda s: None)
    configs = {"none": BenchErrors.none(), "all": E, **{s: E.only(s) for s in sources}}
    runs: dict = {k: {} for k in configs}
    with tempfile.TemporaryDirectory(prefix="microcal-budget-") as tmp:
        for k, cfg in configs.items():
            for s in seeds:
                say(f"budget: {k}, seed {s}")
                d = simulate_telecentric(Path(tmp) / f"{k.replace(' ', '_')}_{s}", seed=s, quick=quick, errors=cfg, focus_sweeps=False)
                runs[k][s] = figures_of(run_telecentric(d))
    return budget_from_runs(runs, sources)


def budget_rows(b: BudgetResult) -> list:
    """GUM-style rows: per source the standard uncertainty and share of every figure, then the sums and the check."""
    head = ["source"]
    for f, (lab, unit) in FIGURES.items():
        head += [f"u({f}) {unit}", "share %"]
    rows = [head]
    for s in b.sources:
        r = [s]
        for f in FIGURES:
            r += [b.u[f][s], 100.0 * b.share[f][s]]
        rows.append(r)
    r = ["quadrature sum"]
    for f in FIGURES:
        r += [b.u_sum[f], 100.0]
    rows.append(r)
    r = ["all sources together"]
    for f in FIGURES:
        r += [b.u_all[f], ""]
    rows.append(r)
    r = ["sum - all (variance) +- MC s.e."]
    for f in FIGURES:
        r += [f"{b.diff[f]:+.3g} +- {b.diff_se[f]:.2g}", "ok" if abs(b.diff[f]) <= 2 * b.diff_se[f] else "NOT within 2 s.e."]
    rows.append(r)
    r = ["floor (sensor noise only)"]
    for f in FIGURES:
        r += [b.floor[f], ""]
    rows.append(r)
    return rows
