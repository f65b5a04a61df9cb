"""The telecentric bench's error budget: each error source alone and all together, by Monte Carlo over seeds, as a GUM-style table of each source's share.

Every run simulates the whole bench (images, the simulator's error sources
of :class:`~microcal.simulate.telecentric.BenchErrors`) and runs the whole
ball calibration and the Table I measurement on it
(:func:`~microcal.pipeline.telecentric.run_telecentric`).  Each figure is
the mean square of an additive error quantity ``eps`` of a run (signed, so
that the errors of independent causes add; a maximum or an unsigned angle
would not): Table I's signed ``e_l`` (8 values) and ``e_psi`` (Q's signed
difference of the angles between consecutive vectors, 7 values) against
the commanded moves, the active-motion baseline's signed ``e_l``, and the
intrinsics' signed relative errors (ppm: alpha, beta of both cameras).

The simulator draws every source on every run from its own stream and ties
the sensor noise to the pixel, so runs of one seed are paired: with
``d_k = eps(config k) - eps(no source)`` (the sensor noise's own error,
always on, cancels draw for draw)::

    u_i^2   = mean over seeds and values of d_i^2          (source i alone)
    u_all^2 = mean of d_all^2                              (all sources together)
    share_i = u_i^2 / sum_j u_j^2                          (GUM: shares of the quadrature sum)
    c_i     = mean(d_i . d_all) / u_all^2                  (covariance share)

The quadrature sum ``sum_i u_i^2`` equals ``u_all^2`` when the sources'
effects are uncorrelated; two systematic sources (e.g. the glue gap and the
lens distortion, both the same on every seed) are correlated, and the
difference ``sum_i u_i^2 - u_all^2 = -2 sum_{i<j} mean(d_i . d_j)`` is
their covariance term, which the table states.  The covariance shares add
up to 1 whenever the effects superpose (``d_all = sum_i d_i``), the
first-order behaviour of a small-error bench, whatever their correlation;
the table states the part that does not superpose,
``rms(d_all - sum_i d_i) / u_all``.  "Adds up within the Monte Carlo
scatter" means: the sum of the parts differs from ``u_all^2`` by at most
two standard errors of ``u_all^2`` (over seeds).
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microcal.errors import InputError

__all__ = ["FIGURES", "BudgetResult", "figures_of", "budget_from_runs", "run_budget", "budget_rows"]

#: The budget's figures: key -> (label, unit of its root).
FIGURES = {
    "e_l_um": ("Table I e_l, balls (vs commanded)", "um"),
    "e_psi_deg": ("Table I e_psi, balls (vs commanded)", "deg"),
    "active_e_l_um": ("Table I e_l, active motion (vs commanded)", "um"),
    "intrinsics_ppm": ("intrinsics alpha, beta rel. error", "ppm"),
}


def figures_of(result: dict) -> dict:
    """The budget's additive error quantities ``eps`` of one run (lists) from a :func:`run_telecentric` result."""
    m = result["measure"]
    el = [v["commanded_e_l_um"] for v in m["vectors"]]
    ep = [v["commanded_e_psi_deg"] for v in m["vectors"] if v.get("commanded_e_psi_deg") is not None]
    ea = [v["commanded_baseline_e_l_um"] for v in m["vectors"]]
    cmp = result["truth_comparison"]
    intr = [1e6 * cmp[k] for k in sorted(cmp) if k.startswith(("alpha_rel_error_cam", "beta_rel_error_cam"))]
    return {"e_l_um": el, "e_psi_deg": ep, "active_e_l_um": ea, "intrinsics_ppm": intr}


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
    cov_share: dict = field(default_factory=dict)
    cov_sum: dict = field(default_factory=dict)
    u_all_se: dict = field(default_factory=dict)
    nonadditive: dict = field(default_factory=dict)

    def adds_up(self, figure: str) -> dict:
        """Whether the quadrature sum and the covariance shares add up to ``u_all^2`` within 2 s.e. of it."""
        tol = 2.0 * self.u_all_se[figure]
        return {"quadrature": abs(self.diff[figure]) <= tol, "covariance": abs(self.cov_sum[figure] - 1.0) * self.u_all[figure] ** 2 <= tol}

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
                    "u_all_squared_se": self.u_all_se[f],
                    "covariance_share": self.cov_share[f],
                    "covariance_share_sum": self.cov_sum[f],
                    "nonadditive_rms_fraction": self.nonadditive[f],
                    "quadrature_adds_up_within_2_se": bool(self.adds_up(f)["quadrature"]),
                    "covariance_shares_add_up_within_2_se": bool(self.adds_up(f)["covariance"]),
                    "floor": self.floor[f],
                    "dominant": self.dominant(f),
                }
                for f in FIGURES
            },
            "runs": self.runs,
        }


def budget_from_runs(runs: dict, sources) -> BudgetResult:
    """The budget from per-run error quantities.

    Parameters
    ----------
    runs : dict
        ``runs[config][seed] -> figures_of(...)`` with configs ``"none"``,
        ``"all"`` and each name in ``sources``; every config holds the same
        seeds, and one seed's runs are paired (the same draws).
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
    out = {q: {} for q in ("u", "share", "u_all", "u_sum", "diff", "diff_se", "floor", "cov_share", "cov_sum", "u_all_se", "nonadditive")}
    for f in FIGURES:
        eps = {k: np.array([np.asarray(runs[k][s][f], float) for s in seeds]) for k in need}  # (seeds, values)
        if any(e.shape != eps["none"].shape for e in eps.values()):
            raise InputError(f"budget runs: figure {f!r} has a different number of values in some run")
        d = {k: eps[k] - eps["none"] for k in ["all", *sources]}
        ms = {k: np.mean(d[k] ** 2, axis=1) for k in d}  # per seed
        v = {k: float(np.mean(ms[k])) for k in sources}
        tot = sum(v.values())
        va = float(np.mean(ms["all"]))
        out["u"][f] = {k: math.sqrt(x) for k, x in v.items()}
        out["share"][f] = {k: (x / tot if tot > 0 else 0.0) for k, x in v.items()}
        out["u_all"][f] = math.sqrt(va)
        out["u_sum"][f] = math.sqrt(tot)
        per = sum(ms[k] for k in sources) - ms["all"]
        out["diff"][f] = float(np.mean(per))
        out["diff_se"][f] = float(np.std(per, ddof=1) / math.sqrt(n))
        out["u_all_se"][f] = float(np.std(ms["all"], ddof=1) / math.sqrt(n))
        out["floor"][f] = math.sqrt(float(np.mean(eps["none"] ** 2)))
        cov = {k: float(np.mean(d[k] * d["all"])) for k in sources}
        out["cov_share"][f] = {k: (x / va if va > 0 else 0.0) for k, x in cov.items()}
        out["cov_sum"][f] = float(sum(out["cov_share"][f].values()))
        resid = d["all"] - sum(d[k] for k in sources)
        out["nonadditive"][f] = float(math.sqrt(np.mean(resid**2) / va)) if va > 0 else 0.0
    o = out
    return BudgetResult(sources, seeds, o["u"], o["share"], o["u_all"], o["u_sum"], o["diff"], o["diff_se"], o["floor"], runs,
                        o["cov_share"], o["cov_sum"], o["u_all_se"], o["nonadditive"])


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
    from microcal.simulate.telecentric import ERROR_SOURCES, BenchErrors, simulate_telecentric
    from microcal.pipeline.telecentric import run_telecentric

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
    """GUM-style rows: per source the standard uncertainty, its share of the quadrature sum and its covariance share, then the sums and the checks."""
    head = ["source"]
    for f, (lab, unit) in FIGURES.items():
        head += [f"u({f}) {unit}", "share %", "cov. share %"]
    rows = [head]
    for s in b.sources:
        r = [s]
        for f in FIGURES:
            r += [b.u[f][s], 100.0 * b.share[f][s], 100.0 * b.cov_share[f][s]]
        rows.append(r)
    r = ["quadrature sum / covariance shares' sum"]
    for f in FIGURES:
        r += [b.u_sum[f], 100.0, 100.0 * b.cov_sum[f]]
    rows.append(r)
    r = ["all sources together"]
    for f in FIGURES:
        r += [b.u_all[f], "", ""]
    rows.append(r)
    r = ["sum - all (variance), 2 s.e. of all"]
    for f in FIGURES:
        ok = b.adds_up(f)
        tol = 2 * b.u_all_se[f]
        r += [f"{b.diff[f]:+.3g} / {(b.cov_sum[f] - 1) * b.u_all[f] ** 2:+.3g} (2 s.e. {tol:.2g})", "ok" if ok["quadrature"] else "NOT within", "ok" if ok["covariance"] else "NOT within"]
    rows.append(r)
    r = ["not superposing, rms / u_all"]
    for f in FIGURES:
        r += [b.nonadditive[f], "", ""]
    rows.append(r)
    r = ["floor (sensor noise only)"]
    for f in FIGURES:
        r += [b.floor[f], "", ""]
    rows.append(r)
    return rows
