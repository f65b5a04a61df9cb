"""3D relative vector measurement with n >= 2 telecentric cameras (Q Sec. II.C, Eqs. 7-8) and its errors (Q Table I)."""

from __future__ import annotations

import numpy as np

from microcal.errors import DegenerateGeometryError, InputError

__all__ = ["measure_vector", "measure_vectors", "vector_errors", "angle_deg"]


def measure_vector(jacobians, image_vectors_px, offsets=None, focus_moves_um=None) -> np.ndarray:
    """One 3D vector from its image vectors in n >= 2 cameras (Q Eqs. 7-8).

    ``dP = [J1; ...; Jn]^+ [dp1 - delta1 dl1; ...; dpn - deltan dln]``.

    Parameters
    ----------
    jacobians : sequence of (2, 3) arrays, px/um
    image_vectors_px : sequence of (2,) image vectors ``p_after - p_before``
    offsets : sequence of (2,) image offset matrices (px/um), optional
    focus_moves_um : sequence of float, the focus-stage moves ``dl``, optional

    Returns
    -------
    (3,) ndarray, um, in the Jacobians' world frame.
    """
    Js = [np.asarray(J, float) for J in jacobians]
    dps = [np.asarray(p, float).reshape(2) for p in image_vectors_px]
    if len(Js) != len(dps) or len(Js) < 1 or any(J.shape != (2, 3) for J in Js):
        raise InputError("jacobians, image_vectors_px: expected equally many (2, 3) Jacobians and (2,) image vectors")
    if offsets is not None and focus_moves_um is not None:
        dps = [p - np.asarray(d, float) * float(l) for p, d, l in zip(dps, offsets, focus_moves_um)]
    Jst = np.vstack(Js)
    if np.linalg.matrix_rank(Jst) < 3:
        raise DegenerateGeometryError("measure: the stacked Jacobians have rank < 3; need n >= 2 cameras viewing from different directions")
    return np.linalg.pinv(Jst) @ np.concatenate(dps)


def measure_vectors(jacobians, image_vectors_px, offsets=None, focus_moves_um=None) -> np.ndarray:
    """Many vectors: ``image_vectors_px`` (m, n_cam, 2), ``focus_moves_um`` (m, n_cam) -> (m, 3)."""
    V = np.asarray(image_vectors_px, float)
    if V.ndim != 3 or V.shape[2] != 2:
        raise InputError(f"image_vectors_px: expected (m, n_cameras, 2), got {V.shape}")
    L = None if focus_moves_um is None else np.asarray(focus_moves_um, float)
    return np.array([measure_vector(jacobians, V[i], offsets, None if L is None else L[i]) for i in range(len(V))])


def angle_deg(v1, v2) -> float:
    """Angle psi between two vectors in degrees (Q Sec. IV.F)."""
    a = np.asarray(v1, float)
    b = np.asarray(v2, float)
    c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    # atan2 form: accurate for small angles too
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b))) if np.isfinite(c) else float("nan")


def vector_errors(measured_um, true_um) -> tuple[np.ndarray, np.ndarray]:
    """Length and relative-orientation errors of Q Table I.

    ``e_l,i = |dP_meas,i| - |dP_i|``;
    ``e_psi,i = psi(meas_i, meas_i-1) - psi(true_i, true_i-1)`` for i >= 2
    (NaN for the first vector).
    """
    M = np.asarray(measured_um, float)
    T = np.asarray(true_um, float)
    if M.shape != T.shape or M.ndim != 2 or M.shape[1] != 3:
        raise InputError(f"measured_um, true_um: expected two (m, 3) arrays, got {M.shape}, {T.shape}")
    e_l = np.linalg.norm(M, axis=1) - np.linalg.norm(T, axis=1)
    e_psi = np.full(len(M), np.nan)
    for i in range(1, len(M)):
        e_psi[i] = angle_deg(M[i], M[i - 1]) - angle_deg(T[i], T[i - 1])
    return e_l, e_psi
