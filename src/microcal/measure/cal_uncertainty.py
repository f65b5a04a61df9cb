"""The calibration's share of a deposit's uncertainty (a Type B term in
the GUM's sense: it comes from the camera model, not from the board's
images, and it is the same error for every deposit of a run).

The inspection's cameras are the calibrated intrinsics and distortion and
pose 0's orientation and centre, moved by the stage.  An error of those
parameters moves every height the stereo reads, most of all through the
principal distance and the camera's height together (the normal case's
weak mode: their ratio, the pixel's footprint, is held by the plate's
lateral scale; the height scale is not).  Here the camera covariance of
camera.json (the block of those parameters) is propagated to each
deposit's volume and height: the deposit's top, its base circle and the
board ring around it are projected into the views with the calibrated
cameras, triangulated again with cameras moved along each principal
direction of the covariance (+- one standard deviation; central
differences), and the cap's volume and height recomputed from the moved
points.  The sum of squares over the directions is the variance.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from microcal.camera.distortion import Distortion
from microcal.camera.params import CameraState, ParamLayout
from microcal.camera.triangulate import triangulate

__all__ = ["camera_block", "calibration_uncertainty"]

#: One camera with every distortion term there is: the names (and their
#: meaning) of the calibration's parameters this module may move.
_LAYOUT = ParamLayout(n_images=1, lens="k1-k4-t1-t2")


def camera_block(covariance: dict | None) -> tuple[list, np.ndarray] | None:
    """The names and covariance of the parameters the inspection's cameras
    depend on (intrinsics, distortion, pose 0 or the stage-mode pose),
    or None when camera.json
    has no covariance or it holds none of them."""
    if not covariance:
        return None
    names = list(covariance.get("names") or [])
    M = np.asarray(covariance.get("matrix"), dtype=float)
    known = set(_LAYOUT.names)
    idx = [i for i, n in enumerate(names) if _as_pose0(n) in known]
    if not idx or M.shape != (len(names), len(names)):
        return None
    B = M[np.ix_(idx, idx)]
    if not np.all(np.isfinite(B)):
        return None
    return [names[i] for i in idx], 0.5 * (B + B.T)


def _as_pose0(name: str) -> str:
    """A stage-mode pose parameter (``stage.r0``...) is pose 0's."""
    return "pose0." + name[6:] if name.startswith("stage.") else name


def _moved_camera(cam, names, delta):
    """``cam`` with the named parameters (the calibration's names,
    :class:`~microcal.camera.params.ParamLayout`) moved by ``delta``."""
    k = np.asarray(cam.distortion.k, float)
    state = CameraState(np.array([cam.fx, cam.fy, cam.cx, cam.cy, cam.s]), k,
                        np.asarray(cam.distortion.t, float),
                        Rotation.from_matrix(cam.R).as_rotvec()[None], np.asarray(cam.C, float)[None])
    x = _LAYOUT.pack(state)
    for n, d in zip(names, delta):
        x[_LAYOUT.index(_as_pose0(n))] += d
    st = _LAYOUT.unpack(x)
    c = cam.with_intrinsics(st.intrinsics)
    # (the layout's k4 slots beyond the camera's own stay 0 and are dropped)
    nk = max(len(k), max((int(n[1:]) for n in names if n[0] == "k" and n[1:].isdigit()), default=0))
    c = c.with_distortion(Distortion(k=tuple(st.k[:nk]), t=tuple(st.t), convention=cam.distortion.convention))
    return c.with_pose(st.R(0), st.C[0])


def _deposit_points(xy, a, h, z_board, n_ring: int = 8):
    """Per deposit: its top, ``n_ring`` base points and ``n_ring`` board
    points at 1.5 a, (n, 1 + 2 n_ring, 3)."""
    th = 2 * np.pi * np.arange(n_ring) / n_ring
    ring = np.c_[np.cos(th), np.sin(th)]
    n = len(xy)
    P = np.empty((n, 1 + 2 * n_ring, 3))
    P[:, 0, :2], P[:, 0, 2] = xy, z_board + h
    P[:, 1:1 + n_ring, :2] = xy[:, None] + a[:, None, None] * ring[None]
    P[:, 1 + n_ring:, :2] = xy[:, None] + 1.5 * a[:, None, None] * ring[None]
    P[:, 1:, 2] = z_board
    return P


def _cap_figures(X, n_ring: int = 8):
    """Volume (mm^3) and height (mm) of caps from their moved points."""
    top, base, board = X[:, 0], X[:, 1:1 + n_ring], X[:, 1 + n_ring:]
    # the board plane through the ring, at the top's xy
    A = np.concatenate([np.ones(board.shape[:2] + (1,)), board[..., :2] - top[:, None, :2]], axis=2)
    coef = np.linalg.solve(np.einsum("nki,nkj->nij", A, A), np.einsum("nki,nk->ni", A, board[..., 2])[..., None])[..., 0]
    h = top[:, 2] - coef[:, 0]
    a = np.mean(np.linalg.norm(base[..., :2] - top[:, None, :2], axis=2), axis=1)
    return np.pi * h * (3 * a * a + h * h) / 6.0, h


def _triangulate_points(cams, uv, seen):
    """Points from their pixels ``uv`` (views, points, 2) in the views that
    see them, with the cameras ``cams``."""
    nv, npt = seen.shape
    img, pt, xy = [], [], []
    for i, cam in enumerate(cams):
        s = seen[i]
        if not s.any():
            continue
        xn = cam.distortion.undistort(cam.pixel_to_normalised(uv[i, s]), on_fail="nan")
        img.append(np.full(int(s.sum()), i))
        pt.append(np.nonzero(s)[0])
        xy.append(xn)
    X, _ = triangulate(np.stack([c.R for c in cams]), np.stack([c.C for c in cams]),
                       np.concatenate(img), np.concatenate(pt), np.concatenate(xy), npt)
    return X


def _placement_change(F, dF, X, scale: bool = False):
    """The change at ``X`` (N, 2) of the placement fitted to points ``F``
    (n, 2) when they move by ``dF`` (:func:`microcal.targets.board.fit_placement`
    of the moved points on the points as they were)."""
    from microcal.targets.board import fit_placement

    pl = fit_placement(F, F + dF, scale=scale)
    t = np.radians(pl.rotation_deg)
    R = pl.scale * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return pl.origin_mm + X @ R.T - X


def calibration_uncertainty(cams, block, xy_mm, a_mm, h_mm, z_board_mm: float, with_centre: bool = False,
                            fiducials_mm=None, fiducial_scale: bool = False):
    """Standard uncertainties of each deposit's volume (relative) and
    height (mm) from the camera covariance ``block`` (:func:`camera_block`)
    (module docstring).  ``cams``: the board images' cameras (pose 0's
    orientation, centres moved by the stage); ``xy_mm, a_mm, h_mm``: the
    deposits' centres (world), base radii and heights.  NaN for a deposit
    fewer than two views see.

    ``with_centre``: also the radial standard uncertainty of the cap's
    centre (mm; ``sqrt(u_x^2 + u_y^2)``, as the fit's own): the moved
    cameras' triangulated top.  Unlike the volume and height it holds the
    common shift of the cameras, which moves every deposit against the
    programmed positions alike (pose 0 places the board frame).
    ``fiducials_mm``: ``(n_f, 3)`` points the board was placed on (rigid
    fit; ``fiducial_scale``: with the board's scale), triangulated with the
    same cameras: the centre's share is then the move against the placement
    the moved cameras would give, in which a common shift cancels."""
    names, S = block
    xy = np.asarray(xy_mm, float).reshape(-1, 2)
    a = np.asarray(a_mm, float).ravel()
    h = np.asarray(h_mm, float).ravel()
    n = len(xy)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    P = _deposit_points(xy, a, h, float(z_board_mm))
    W, H = cams[0].image_size

    def seen_in(points):
        uv = np.stack([c.project(points, on_fail="nan") for c in cams])
        return uv, np.all(np.isfinite(uv), axis=2) & (uv[..., 0] >= 0) & (uv[..., 1] >= 0) & \
            (uv[..., 0] <= W - 1) & (uv[..., 1] <= H - 1)

    nf = 0
    if fiducials_mm is not None:
        # the fiducials two or more views see ride along as extra "deposits"
        # (all their points at the fiducial's centre)
        Fp = np.asarray(fiducials_mm, float).reshape(-1, 3)
        Fp = Fp[seen_in(Fp)[1].sum(axis=0) >= 2]
        nf = len(Fp)
        P = np.concatenate([P, np.repeat(Fp[:, None], P.shape[1], axis=1)], axis=0)
    uv, seen = seen_in(P.reshape(-1, 3))
    # a deposit counts in the views that see all its points
    per = seen.reshape(len(cams), n + nf, -1).all(axis=2)
    if not (per[:, :n].sum(axis=0) >= 2).any():
        out = (np.full(n, np.nan), np.full(n, np.nan))
        return out + (np.full(n, np.nan),) if with_centre else out
    seen = np.repeat(per, P.shape[1], axis=1)
    lam, V = np.linalg.eigh(S)
    keep = lam > lam.max() * 1e-12
    dirs = (V[:, keep] * np.sqrt(lam[keep])).T
    cam0 = cams[0]
    offs = [np.asarray(c.C, float) - np.asarray(cam0.C, float) for c in cams]
    v0, h0 = _cap_figures(_triangulate_points(cams, uv, seen).reshape(P.shape)[:n])
    var_v, var_h, var_c = np.zeros(n), np.zeros(n), np.zeros(n)
    for d in dirs:
        out, tops = [], []
        for sgn in (1.0, -1.0):
            c0 = _moved_camera(cam0, names, sgn * d)
            moved = [c0.with_pose(c0.R, c0.C + o) for o in offs]
            X = _triangulate_points(moved, uv, seen).reshape(P.shape)
            out.append(_cap_figures(X[:n]))
            tops.append(X[:, 0, :2])
        dtop = 0.5 * (tops[0] - tops[1])
        var_v += (0.5 * (out[0][0] - out[1][0]) / v0) ** 2
        var_h += (0.5 * (out[0][1] - out[1][1])) ** 2
        dc = dtop[:n]
        if nf:
            dc = dc - _placement_change(Fp[:, :2], dtop[n:], xy, fiducial_scale)
        var_c += np.sum(dc ** 2, axis=1)
    bad = per[:, :n].sum(axis=0) < 2
    u_v, u_h, u_c = np.sqrt(var_v), np.sqrt(var_h), np.sqrt(var_c)
    for u in (u_v, u_h, u_c):
        u[bad] = np.nan
    return (u_v, u_h, u_c) if with_centre else (u_v, u_h)
