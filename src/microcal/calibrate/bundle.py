"""The least-squares solver of every perspective calibration: residuals, the
sparse Jacobian assembled from the camera layer's projection blocks
(:func:`microcal.camera.projection.project_state`), the Levenberg-Marquardt
and trust-region solves and the result object with its covariance.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import least_squares

from microcal.camera.params import CameraState, ParamLayout
from microcal.camera.projection import _skew, project_state, rotation_and_jr
from microcal.errors import InputError

__all__ = [
    "rotation_and_jr",
    "project_state",
    "Observations",
    "BundleResult",
    "solve_bundle",
    "inner_constraint_basis",
]


def inner_constraint_basis(X0: np.ndarray) -> np.ndarray:
    """(3P, 7) basis of the similarity modes (translation, rotation, scale)
    of a point set, for the free-network datum of a joint adjustment."""
    X0 = np.asarray(X0, float)
    P = X0.shape[0]
    Xc = X0 - X0.mean(0)
    sc = np.sqrt((Xc**2).sum() / P)
    Xc = Xc / max(sc, 1e-12)
    B = np.zeros((P, 3, 7))
    B[:, :, :3] = np.eye(3)[None]
    B[:, :, 3:6] = -_skew(Xc)  # d(w x X)/dw = -[X]x
    B[:, :, 6] = Xc
    B = B.reshape(3 * P, 7)
    q, _ = np.linalg.qr(B)
    return q


@dataclass
class Observations:
    """2D observations of field points.

    Attributes
    ----------
    img : (n,) int
        Image (camera) index.
    pt : (n,) int
        Index into the point table.
    uv : (n, 2) float
        Observed image points (px).
    points : (P, 3) float
        Field coordinates (mm): fixed, or the start of refined points.
    rho : (P,) float or None
        Circle radius (mm) per point for the conic model (0 = plain point).
    weight : (n,) float or None
        Weight of each observation (1/sigma).
    """

    img: np.ndarray
    pt: np.ndarray
    uv: np.ndarray
    points: np.ndarray
    rho: np.ndarray | None = None
    weight: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.img = np.asarray(self.img, int)
        self.pt = np.asarray(self.pt, int)
        self.uv = np.asarray(self.uv, float).reshape(-1, 2)
        self.points = np.asarray(self.points, float).reshape(-1, 3)
        n = self.uv.shape[0]
        if self.img.shape != (n,) or self.pt.shape != (n,):
            raise InputError("observations: img, pt and uv must have the same length")
        if n and (self.pt.max() >= self.points.shape[0] or self.pt.min() < 0):
            raise InputError("observations: point index out of range")
        if not np.all(np.isfinite(self.uv)):
            raise InputError("observations: uv contains NaN or inf")

    @property
    def n(self) -> int:
        return self.uv.shape[0]


@dataclass
class BundleResult:
    """Result of :func:`solve_bundle` (scipy ``least_squares`` style).

    Attributes
    ----------
    x : ndarray
        Full parameter vector at the solution (frozen entries included).
    state : CameraState
        The unpacked solution.
    layout : ParamLayout
    residuals_px : (n, 2) ndarray
        Projected minus observed, unweighted, px.
    cost : float
        Half the sum of squared weighted residuals.
    sigma0 : float
        Residual standard deviation (a-posteriori, px per coordinate).
    covariance : (n_free, n_free) ndarray
        ``sigma0^2 (J^T J)^-1`` over the free parameters; with
        ``noise="images"`` ``sigma_img^2 (J^T J)^-1``.
    sigma_img : float
        Image-noise estimate (px per coordinate): the image residuals' sum
        of squares over their own redundancy ``2n - tr(N^-1 J_img^T J_img)``
        (Helmert's variance component of the image group).  Equal to
        ``sigma0`` without prior or datum rows.
    std : dict
        Name -> standard deviation of every free parameter.
    log : list of dict
        One entry per residual evaluation: ``{"nfev", "cost", "t_s"}``.
    status, message, success, nfev, njev, time_s
        From scipy, plus wall time of the solve.
    """

    x: np.ndarray
    state: CameraState
    layout: ParamLayout
    residuals_px: np.ndarray
    cost: float
    sigma0: float
    covariance: np.ndarray | None
    std: dict
    log: list = field(default_factory=list)
    status: int = 0
    message: str = ""
    success: bool = False
    nfev: int = 0
    njev: int = 0
    time_s: float = 0.0
    jacobian: object = None
    _jacobian_fn: object = field(default=None, repr=False)
    sigma_img: float = float("nan")
    redundancy_img: float = float("nan")

    def weighted_jacobian(self):
        """The weighted Jacobian (sparse CSR) of the residuals at the solution
        (``jacobian`` holds it already when the solve built it)."""
        if self.jacobian is None and self._jacobian_fn is not None:
            self.jacobian = self._jacobian_fn()
        return self.jacobian

    @property
    def rms_px(self) -> float:
        """RMS of the residual vector length (px)."""
        r = self.residuals_px
        return float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) if r.size else float("nan")

    @property
    def mean_px(self) -> float:
        r = self.residuals_px
        return float(np.mean(np.linalg.norm(r, axis=1))) if r.size else float("nan")

    def per_image_rms_px(self, img: np.ndarray) -> np.ndarray:
        out = np.full(self.layout.n_images, np.nan)
        d2 = np.sum(self.residuals_px**2, axis=1)
        for j in range(self.layout.n_images):
            m = img == j
            if m.any():
                out[j] = np.sqrt(d2[m].mean())
        return out


def _lm(fun, normal, x0, *, max_nfev, ftol, xtol, gtol):
    """Levenberg-Marquardt on the normal equations ``normal(x, r) -> (J^T J,
    J^T r)`` (dense array or sparse CSC), Jacobian-scaled damping as scipy's
    ``x_scale="jac"``, Nielsen's damping update.

    Returns a namespace like scipy's OptimizeResult.
    """
    x = np.array(x0, float)
    r = fun(x)
    cost = 0.5 * float(r @ r)
    A, g = normal(x, r)
    nfev, njev = 1, 1
    lam = None
    nu = 2.0
    D2 = None
    status, message = 0, "maximum number of function evaluations exceeded"
    n = x.size
    while nfev < max_nfev:
        big = sp.issparse(A)
        d2 = np.clip(A.diagonal(), 1e-300, None)
        D2 = d2 if D2 is None else np.maximum(D2, d2)
        if np.max(np.abs(g) / np.sqrt(D2)) < gtol * max(np.sqrt(2 * cost), 1e-300):
            status, message = 1, "gtol: the scaled gradient vanished"
            break
        if lam is None:
            lam = 1e-9 * float(np.max(d2 / D2))
        while True:
            try:
                if big:
                    dx = -spla.spsolve(A + sp.diags(lam * D2, format="csc"), g)
                    if not np.all(np.isfinite(dx)):
                        raise np.linalg.LinAlgError("singular")
                else:
                    dx = -np.linalg.solve(A + np.diag(lam * D2), g)
            except (np.linalg.LinAlgError, RuntimeError):
                lam *= nu
                nu *= 2
                continue
            x_new = x + dx
            r_new = fun(x_new)
            nfev += 1
            cost_new = 0.5 * float(r_new @ r_new)
            pred = -(g @ dx) - 0.5 * float(dx @ (A @ dx))
            rho = (cost - cost_new) / pred if pred > 0 else -1.0
            if np.isfinite(cost_new) and rho > 0:
                break
            lam *= nu
            nu *= 2
            if nfev >= max_nfev or lam > 1e30:
                break
        if not (np.isfinite(cost_new) and rho > 0):
            if lam > 1e30:
                status, message = 2, "ftol: no decrease possible (damping exhausted)"
            break
        step = np.sqrt(np.sum(D2 * dx**2))
        xn = np.sqrt(np.sum(D2 * x**2))
        dcost = cost - cost_new
        x, r, cost = x_new, r_new, cost_new
        A, g = normal(x, r)
        njev += 1
        lam *= max(1.0 / 3.0, 1 - (2 * rho - 1) ** 3)
        nu = 2.0
        if dcost < ftol * cost:
            status, message = 2, "ftol: the relative cost decrease fell below ftol"
            break
        if step < xtol * (xtol + xn):
            status, message = 3, "xtol: the scaled step fell below xtol"
            break
    return SimpleNamespace(x=x, cost=cost, fun=r, status=status, message=message,
                           success=status > 0, nfev=nfev, njev=njev)


def _field_sandwich(J, obs, w, fcols, keep, n_free, Ninv, rw, sd_mm):
    """Covariance of a fixed-field solution with the field's deviations as
    shared errors (see ``solve_bundle(point_sd_mm=...)``); ``J`` the
    projection Jacobian blocks at the solution."""
    n = obs.n
    vals = np.concatenate([J["intrinsics"], J["distortion"], J["pose"]], axis=2) * w[:, None, None]
    Jx = J["points"] * w[:, None, None]  # (n, 2, 3)
    P = obs.points.shape[0]
    # G = J^T J_X, accumulated per observation: (n_free, 3P)
    G = np.zeros((n_free, 3 * P))
    for a in range(17):
        m = keep[:, a]
        if not m.any():
            continue
        # contribution of column slot a: sum over the 2 rows of vals[:, r, a] * Jx[:, r, :]
        contrib = np.einsum("nr,nrk->nk", vals[m, :, a], Jx[m])  # (m, 3)
        np.add.at(G, (fcols[m, a][:, None], 3 * obs.pt[m][:, None] + np.arange(3)[None]), contrib)
    F = float((Jx**2).sum())
    NG = Ninv @ G
    T = float(np.einsum("ij,ij->", NG, G))
    dof = max(2 * n - n_free, 1)
    ss = float(rw[: 2 * n] @ rw[: 2 * n])
    s2 = (ss - sd_mm**2 * (F - T)) / dof
    s2 = max(s2, 1e-4 * ss / dof)  # the stated tolerance explains all residuals
    cov = s2 * Ninv + sd_mm**2 * NG @ NG.T
    return cov, float(np.sqrt(s2)), float(dof)


class _Problem:
    """The assembled least-squares problem of one bundle: the residual rows
    (image points, datum, prior), the sparse Jacobian's pattern, and the
    normal equations, with one cached projection per parameter vector."""

    def __init__(self, layout: ParamLayout, x0: np.ndarray, obs: Observations, *, conic: bool,
                 datum_weight: float, prior_weight: float, dense_limit: int):
        self.layout, self.x0, self.obs = layout, x0, obs
        self.datum_weight, self.prior_weight = datum_weight, prior_weight
        fmap = layout.free_index_map()
        self.n_free = int(layout.free_mask().sum())
        self.n = obs.n
        if self.n_free == 0:
            raise InputError("layout: every parameter is frozen")
        self.w = np.ones(self.n) if obs.weight is None else np.asarray(obs.weight, float)
        self.rho_obs = obs.rho[obs.pt] if conic else None
        self.refine_pts = layout.n_points > 0
        if self.refine_pts and layout.n_points != obs.points.shape[0]:
            raise InputError("layout: n_points differs from the observation point table")
        self._image_pattern(fmap)
        self._datum_rows(fmap)
        self._prior_rows(fmap)
        self.m_rows = 2 * self.n + (7 if self.datum_B is not None else 0) + self.n_prior
        self.use_dense = self.n_free <= dense_limit
        self._normal_groups()
        self.log: list = []
        self.t0 = time.perf_counter()
        self._cache: dict = {}

    def _image_pattern(self, fmap):
        """Column pattern of each observation: 5 intr + 6 dist slots + 6 pose + 3 pts."""
        layout, obs, n = self.layout, self.obs, self.n
        dcols = layout.distortion_columns()
        cols = np.empty((n, 20), int)
        cols[:, :5] = np.arange(5)[None]
        cols[:, 5:11] = dcols[None]
        pose_start = layout.slice_of("poses").start
        blk = np.zeros(n, int) if layout.stage_mode else obs.img
        cols[:, 11:17] = pose_start + 6 * blk[:, None] + np.arange(6)[None]
        if self.refine_pts:
            cols[:, 17:20] = layout.slice_of("points").start + 3 * obs.pt[:, None] + np.arange(3)[None]
        else:
            cols[:, 17:20] = -1
        self.fcols = np.where(cols >= 0, fmap[np.clip(cols, 0, None)], -1)
        self.keep = self.fcols >= 0  # (n, 20)
        rows2 = np.stack([2 * np.arange(n), 2 * np.arange(n) + 1], 1)  # (n,2)
        rr = np.broadcast_to(rows2[:, :, None], (n, 2, 20))
        cc = np.broadcast_to(self.fcols[:, None, :], (n, 2, 20))
        self.kk = np.broadcast_to(self.keep[:, None, :], (n, 2, 20))
        self.J_rows = rr[self.kk]
        self.J_cols = cc[self.kk]

    def _datum_rows(self, fmap):
        """Seven inner-constraint rows on the free points (free-network datum)."""
        self.datum_B = None
        if not (self.refine_pts and self.datum_weight > 0):
            return
        self.pcols_all = fmap[self.layout.slice_of("points")].reshape(-1, 3)
        self.dpts = np.flatnonzero(np.all(self.pcols_all >= 0, axis=1))  # points with all 3 free
        if len(self.dpts) < 3:
            raise InputError("datum: inner constraints need at least three free points")
        self.datum_B = inner_constraint_basis(self.obs.points[self.dpts])  # (3P', 7)
        pcols = self.pcols_all[self.dpts].ravel()
        drow = 2 * self.n + np.repeat(np.arange(7), 3 * len(self.dpts))
        dcol = np.tile(pcols, 7)
        self.J_rows = np.concatenate([self.J_rows, drow])
        self.J_cols = np.concatenate([self.J_cols, dcol])

    def _prior_rows(self, fmap):
        """One row per free point coordinate tying it to its nominal value."""
        self.n_prior = 0
        if not (self.refine_pts and self.prior_weight > 0):
            return
        pc = fmap[self.layout.slice_of("points")]
        self.prior_cols = pc[pc >= 0]
        self.prior_idx = np.flatnonzero(pc >= 0)  # index into the flattened point table
        self.n_prior = len(self.prior_cols)
        base = 2 * self.n + (7 if self.datum_B is not None else 0)
        self.J_rows = np.concatenate([self.J_rows, base + np.arange(self.n_prior)])
        self.J_cols = np.concatenate([self.J_cols, self.prior_cols])

    def _normal_groups(self):
        self.dense_normal = (not self.refine_pts) and self.n_free <= 300
        if not self.dense_normal:
            return
        # without field points every observation of image j has the same
        # column pattern: J^T J = sum_j scatter(V_j^T V_j), V_j (2 n_j, 20)
        self.groups = []
        for j in np.unique(self.obs.img):
            rows_j = np.flatnonzero(self.obs.img == j)
            cj = self.fcols[rows_j[0]]
            kj = cj >= 0
            self.groups.append((rows_j, np.flatnonzero(kj), cj[kj]))

    def evaluate(self, xf):
        """(full vector, state, projections, Jacobian blocks) at free vector ``xf``."""
        key = xf.tobytes()
        if self._cache.get("key") == key:
            return self._cache["val"]
        xfull = self.layout.from_free(xf, self.x0)
        st = self.layout.unpack(xfull)
        P = st.points if self.refine_pts else self.obs.points
        uv, J = project_state(st, self.obs.img, P[self.obs.pt], self.rho_obs, jac=True)
        self._cache["key"] = key
        self._cache["val"] = (xfull, st, uv, J)
        return self._cache["val"]

    def fun(self, xf):
        """Weighted residual vector (image rows, then datum and prior rows)."""
        obs = self.obs
        xfull, st, uv, _ = self.evaluate(xf)
        r = ((uv - obs.uv) * self.w[:, None]).ravel()
        if self.datum_B is not None:
            dp = (st.points[self.dpts] - obs.points[self.dpts]).ravel()
            r = np.concatenate([r, self.datum_weight * (self.datum_B.T @ dp)])
        if self.n_prior:
            r = np.concatenate([r, self.prior_weight * (st.points - obs.points).ravel()[self.prior_idx]])
        self.log.append({"nfev": len(self.log) + 1, "cost": float(0.5 * r @ r),
                         "t_s": time.perf_counter() - self.t0})
        return r

    def jac(self, xf):
        M = self.jac_sparse(xf)
        return M.toarray() if self.use_dense else M

    def jac_sparse(self, xf):
        """Weighted Jacobian of :meth:`fun` (CSR)."""
        n = self.n
        _, _, _, J = self.evaluate(xf)
        vals = np.concatenate(
            [J["intrinsics"], J["distortion"], J["pose"],
             J["points"] if self.refine_pts else np.zeros((n, 2, 3))], axis=2
        ) * self.w[:, None, None]
        v = vals[self.kk]
        if self.datum_B is not None:
            v = np.concatenate([v, self.datum_weight * self.datum_B.T.ravel()])
        if self.n_prior:
            v = np.concatenate([v, np.full(self.n_prior, self.prior_weight)])
        return sp.coo_matrix((v, (self.J_rows, self.J_cols)), shape=(self.m_rows, self.n_free)).tocsr()

    def normal(self, xf, r):
        """J^T J and J^T r: per-image blocks (small products) when there are
        no field points, else the sparse product."""
        if not self.dense_normal:
            Js = self.jac_sparse(xf)
            return (Js.T @ Js).tocsc(), Js.T @ r
        n, n_free = self.n, self.n_free
        _, _, _, J = self.evaluate(xf)
        vals = np.concatenate([J["intrinsics"], J["distortion"], J["pose"]], axis=2) \
            * self.w[:, None, None]
        rr2 = r[: 2 * n].reshape(n, 2)
        N = np.zeros((n_free, n_free))
        gg = np.zeros(n_free)
        for rows_j, kidx, cj in self.groups:
            V = vals[rows_j][:, :, kidx].reshape(-1, len(kidx))
            N[np.ix_(cj, cj)] += V.T @ V
            gg[cj] += V.T @ rr2[rows_j].ravel()
        return N, gg


def _minimise(pb: _Problem, solver: str, *, max_nfev, ftol, xtol, gtol):
    """LM on the normal equations or scipy's TRF, from the layout's start."""
    xf0 = pb.layout.to_free(pb.x0)
    if solver == "trf":
        return least_squares(
            pb.fun, xf0, jac=pb.jac, method="trf", x_scale="jac", max_nfev=max_nfev,
            ftol=ftol, xtol=xtol, gtol=gtol, tr_solver="exact" if pb.use_dense else "lsmr",
        )
    if solver == "lm":
        return _lm(pb.fun, pb.normal, xf0, max_nfev=max_nfev, ftol=ftol, xtol=xtol, gtol=gtol)
    raise InputError(f"solver: expected 'lm' or 'trf', got {solver!r}")


def _inverse_normal(JtJ: np.ndarray) -> np.ndarray:
    """N^-1 with diagonal scaling for conditioning (LU; pinv when singular)."""
    dsc = np.sqrt(np.clip(np.diag(JtJ), 1e-300, None))
    Ns = JtJ / dsc[:, None] / dsc[None, :]
    # LU inverse (np.linalg.inv): SVD/eigh-based pinv is 1000x slower
    # when BLAS threads compete; fall back to pinv when singular
    try:
        Ni = np.linalg.inv(Ns)
        if not np.all(np.isfinite(Ni)) or np.abs(Ni @ Ns - np.eye(len(Ns))).max() > 1e-6:
            raise np.linalg.LinAlgError("ill-conditioned")
    except np.linalg.LinAlgError:
        Ni = np.linalg.pinv(Ns, rcond=1e-13)
    return Ni / dsc[:, None] / dsc[None, :]


def _covariance(pb: _Problem, xf, Jm, rw, sigma0, *, noise, point_sd_mm):
    """(covariance, std by name, sigma_img, image redundancy) at the solution."""
    n, n_free = pb.n, pb.n_free
    if pb.dense_normal:
        JtJ = pb.normal(xf, rw)[0]
    else:
        Js = sp.csr_matrix(Jm)
        JtJ = (Js.T @ Js).toarray()  # sparse product: no threaded BLAS on a busy machine
    Ninv = _inverse_normal(JtJ)
    # redundancy of the image rows: 2n - tr(N^-1 J_img^T J_img), the
    # prior and datum rows' shares subtracted from n_free
    tr_other = 0.0
    if pb.n_prior:
        tr_other += pb.prior_weight**2 * float(np.diag(Ninv)[pb.prior_cols].sum())
    if pb.datum_B is not None:
        pcf = pb.pcols_all[pb.dpts].ravel()
        Bp = pb.datum_B
        tr_other += pb.datum_weight**2 * float(np.einsum("ik,ij,jk->", Bp, Ninv[np.ix_(pcf, pcf)], Bp))
    r_img = 2 * n - (n_free - tr_other)
    ss_img = float(rw[: 2 * n] @ rw[: 2 * n])
    sigma_img = float(np.sqrt(ss_img / r_img)) if r_img > 0.5 else float("nan")
    red_img = float(r_img)
    scale = sigma0
    if noise == "images" and np.isfinite(sigma_img):
        scale = sigma_img
    elif noise not in ("all", "images"):
        raise InputError(f"noise: expected 'all' or 'images', got {noise!r}")
    cov = Ninv * scale**2
    if point_sd_mm and not pb.refine_pts:
        cov, sigma_img, red_img = _field_sandwich(
            pb.evaluate(xf)[3], pb.obs, pb.w, pb.fcols, pb.keep, n_free, Ninv, rw, float(point_sd_mm))
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    return cov, dict(zip(pb.layout.free_names(), sd.tolist())), sigma_img, red_img


def solve_bundle(
    layout: ParamLayout,
    x0: np.ndarray,
    obs: Observations,
    *,
    conic: bool = False,
    datum_weight: float = 0.0,
    prior_weight: float = 0.0,
    max_nfev: int = 200,
    ftol: float = 1e-10,
    xtol: float = 1e-10,
    gtol: float = 1e-12,
    dense_limit: int = 400,
    covariance: bool = True,
    solver: str = "lm",
    noise: str = "all",
    point_sd_mm: float | None = None,
) -> BundleResult:
    """Minimise the reprojection error (H Eqs. 18/19) over the free parameters.

    Parameters
    ----------
    layout : ParamLayout
        Layout of the vector; frozen entries of ``x0`` are kept.
    x0 : ndarray
        Full start vector (``layout.pack(state)``).
    obs : Observations
    conic : bool
        Compare with the centre of the projected circle outline (needs
        ``obs.rho``).
    datum_weight : float
        When field points are parameters: weight (px per mm) of the seven
        inner constraints (no net translation, rotation, scale of the points
        against ``obs.points``) that fix the datum of a free network.  0
        means the datum comes from frozen point coordinates instead.
    prior_weight : float
        When field points are parameters: weight (px per mm) of a prior
        tying each point to its nominal coordinates (``sigma_px /
        sigma_field_mm``: the manufacturing tolerance as knowledge).
    max_nfev : int
        Limit of residual evaluations; reaching it is a status, not an error.
    dense_limit : int
        ``solver="trf"``: up to this many free parameters the Jacobian is
        passed dense and the trust-region subproblem solved exactly; above
        it, sparse with LSMR.
    solver : {"lm", "trf"}
        ``"lm"``: Levenberg-Marquardt on the sparse normal equations (the
        default: no large dense factorisation per step, which matters on a
        machine whose BLAS threads compete); ``"trf"``: scipy's
        ``least_squares(method="trf", x_scale="jac")`` with the same
        analytic Jacobian.
    noise : {"all", "images"}
        Scale of the covariance: ``"all"`` the a-posteriori ``sigma0`` of
        every row; ``"images"`` the image group's own variance component
        ``sigma_img`` (use it when the prior rows are weighted with a known
        tolerance: their residuals then say nothing about the image noise).
    point_sd_mm : float, optional
        With fixed field points: their manufacturing tolerance (mm, per
        coordinate).  The covariance then counts the field's deviations as
        what they are, errors shared by every image that sees a point:
        ``N^-1 (s^2 N + sd^2 G G^T) N^-1`` with ``G = J^T J_X`` (``J_X`` the
        Jacobian of the image points by the field points) and the image noise
        ``s^2 = (SS - sd^2 (|J_X|^2 - tr(N^-1 G G^T))) / (2n - n_free)``;
        ``sigma_img`` is that ``s``.  Without it the residuals are taken as
        independent, which understates the uncertainty by a factor ~3 when
        the field deviations dominate them (tests/calibrate).

    Returns
    -------
    BundleResult
    """
    x0 = np.asarray(x0, float)
    if x0.shape != (layout.size,):
        raise InputError(f"x0: expected {layout.size} parameters, got shape {x0.shape}")
    if conic and obs.rho is None:
        raise InputError("conic: the conic model needs marker radii (obs.rho)")
    pb = _Problem(layout, x0, obs, conic=conic, datum_weight=datum_weight, prior_weight=prior_weight,
                  dense_limit=dense_limit)
    res = _minimise(pb, solver, max_nfev=max_nfev, ftol=ftol, xtol=xtol, gtol=gtol)
    elapsed = time.perf_counter() - pb.t0
    xfull = layout.from_free(res.x, x0)
    st = layout.unpack(xfull)
    P = st.points if pb.refine_pts else obs.points
    uv = project_state(st, obs.img, P[obs.pt], pb.rho_obs, jac=False)
    resid = uv - obs.uv
    rw = (resid * pb.w[:, None]).ravel()
    dof = max(2 * pb.n - pb.n_free + (7 if pb.datum_B is not None else 0) + pb.n_prior, 1)
    sigma0 = float(np.sqrt(rw @ rw / dof))
    cov = None
    std: dict = {}
    sigma_img = red_img = float("nan")
    if not (pb.n_prior or pb.datum_B is not None):
        sigma_img, red_img = sigma0, float(dof)
    # the weighted Jacobian at the solution is built only when it is needed
    # (the per-image normal blocks give J^T J directly in the dense case)
    Jm = None if pb.dense_normal else pb.jac_sparse(res.x)
    if covariance:
        try:
            cov, std, sigma_img, red_img = _covariance(pb, res.x, Jm, rw, sigma0, noise=noise,
                                                       point_sd_mm=point_sd_mm)
        except np.linalg.LinAlgError:
            cov = None
    return BundleResult(
        x=xfull, state=st, layout=layout, residuals_px=resid, cost=float(res.cost),
        sigma0=sigma0, covariance=cov, std=std, log=pb.log, status=int(res.status),
        message=str(res.message), success=bool(res.success), nfev=int(res.nfev),
        njev=int(res.njev or 0), time_s=elapsed, jacobian=Jm,
        _jacobian_fn=(lambda: pb.jac_sparse(res.x)),
        sigma_img=sigma_img, redundancy_img=red_img,
    )
