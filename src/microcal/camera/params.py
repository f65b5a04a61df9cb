"""The one packing layer: the layout of the optimiser's flat parameter vector.

Every solver of :mod:`microcal.calibrate` sees a single flat vector.  This
module alone knows where each named group lives in it:

``intrinsics``  ``fx, fy, cx, cy, s`` (principal distances, principal point,
                skew; px; H Eq. 3),
``distortion``  ``k1 .. kn`` and optionally ``t1, t2`` (OpenCV forward
                convention, normalised coordinates, see docs/conventions.md),
``poses``       per image ``r0, r1, r2`` (Rodrigues vector of ``R_cam_world``)
                and ``C0, C1, C2`` (projection centre in world mm), or, in
                stage mode, one rotation and one centre shared by all images
                whose centres differ by the recorded x-y stage moves,
``points``      optional field points ``X, Y, Z`` (mm) refined with the
                cameras (MCCo-joint).

Nothing else indexes the vector by hand: use :meth:`ParamLayout.pack`,
:meth:`ParamLayout.unpack`, :meth:`ParamLayout.index` and
:meth:`ParamLayout.slice_of`.  Frozen parameters stay in the full vector
but are not seen by the optimiser (:meth:`ParamLayout.free_mask`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from microcal.errors import InputError

__all__ = [
    "LENS_MODELS",
    "INTRINSIC_NAMES",
    "lens_spec",
    "CameraState",
    "ParamLayout",
]

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "s")

#: lens model name -> (number of radial terms, tangential terms?) (H Fig. 10)
LENS_MODELS: dict[str, tuple[int, bool]] = {
    "none": (0, False),
    "k1": (1, False),
    "k1-k2": (2, False),
    "k1-k3": (3, False),
    "k1-k4": (4, False),
    "k1-k4-t1-t2": (4, True),
    # OpenCV's default five-coefficient model (k1, k2, p1, p2, k3)
    "opencv": (3, True),
    "k1-k2-t1-t2": (2, True),
}


def lens_spec(lens: str) -> tuple[int, bool]:
    """Number of radial coefficients and whether t1, t2 are used.

    Raises
    ------
    InputError
        If ``lens`` is not one of :data:`LENS_MODELS`.
    """
    try:
        return LENS_MODELS[lens]
    except KeyError:
        raise InputError(
            f"lens: unknown lens model {lens!r}; expected one of {sorted(LENS_MODELS)}"
        ) from None


@dataclass
class CameraState:
    """Unpacked parameters of a multi-image pinhole calibration.

    Attributes
    ----------
    intrinsics : (5,) ndarray
        ``[fx, fy, cx, cy, s]`` in px.
    k : (n_k,) ndarray
        Radial coefficients (OpenCV forward convention, normalised).
    t : (2,) ndarray
        Tangential ``(p1, p2)``; zeros when the lens model has none.
    rvecs : (M, 3) ndarray
        Rodrigues vectors of ``R_cam_world`` per image.
    C : (M, 3) ndarray
        Projection centres in world mm per image.
    points : (P, 3) ndarray or None
        Field points (mm) when they are parameters.
    """

    intrinsics: np.ndarray
    k: np.ndarray
    t: np.ndarray
    rvecs: np.ndarray
    C: np.ndarray
    points: np.ndarray | None = None

    @property
    def K(self) -> np.ndarray:
        """Calibration matrix (H Eq. 3)."""
        fx, fy, cx, cy, s = self.intrinsics
        return np.array([[fx, s, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def R(self, j: int) -> np.ndarray:
        """Rotation ``R_cam_world`` of image ``j``."""
        return Rotation.from_rotvec(self.rvecs[j]).as_matrix()

    def copy(self) -> "CameraState":
        return CameraState(
            self.intrinsics.copy(), self.k.copy(), self.t.copy(), self.rvecs.copy(),
            self.C.copy(), None if self.points is None else self.points.copy(),
        )


@dataclass(frozen=True)
class ParamLayout:
    """Layout of the flat vector: named groups, index helpers, frozen set.

    Parameters
    ----------
    n_images : int
        Number of images (cameras) M.
    lens : str
        Lens model name, one of :data:`LENS_MODELS`.
    n_points : int
        Number of field points that are parameters (0: points fixed).
    stage_xy_mm : (M, 2) array or None
        Recorded stage moves; when given the poses group holds one rotation
        and one centre ``C_ref`` and image ``j`` has
        ``C_j = C_ref + (dx_j, dy_j, 0)``.
    frozen : tuple of str
        Names of frozen parameters or groups (see :meth:`freeze`).
    """

    n_images: int
    lens: str = "k1-k2"
    n_points: int = 0
    stage_xy_mm: tuple | None = None
    frozen: frozenset = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        if self.n_images < 1:
            raise InputError(f"n_images: need at least one image, got {self.n_images}")
        lens_spec(self.lens)
        if self.stage_xy_mm is not None:
            st = np.asarray(self.stage_xy_mm, float)
            if st.shape != (self.n_images, 2) or not np.all(np.isfinite(st)):
                raise InputError(
                    f"stage_xy_mm: expected ({self.n_images}, 2) finite moves, got shape {st.shape}"
                )
            object.__setattr__(self, "stage_xy_mm", tuple(map(tuple, st.tolist())))
        object.__setattr__(self, "frozen", frozenset(self.frozen))
        unknown = [f for f in self.frozen if f not in self._name_set and f not in self.groups]
        if unknown:
            raise InputError(f"frozen: unknown parameter or group names {unknown}")

    # ------------------------------------------------------------------ sizes
    @property
    def n_k(self) -> int:
        return lens_spec(self.lens)[0]

    @property
    def tangential(self) -> bool:
        return lens_spec(self.lens)[1]

    @property
    def n_dist(self) -> int:
        return self.n_k + (2 if self.tangential else 0)

    @property
    def stage_mode(self) -> bool:
        return self.stage_xy_mm is not None

    @property
    def n_pose_blocks(self) -> int:
        return 1 if self.stage_mode else self.n_images

    @property
    def groups(self) -> dict[str, slice]:
        """Group name -> slice of the full vector."""
        o = 0
        out = {}
        for name, size in (
            ("intrinsics", 5),
            ("distortion", self.n_dist),
            ("poses", 6 * self.n_pose_blocks),
            ("points", 3 * self.n_points),
        ):
            out[name] = slice(o, o + size)
            o += size
        return out

    @property
    def size(self) -> int:
        return self.groups["points"].stop

    @property
    def names(self) -> list[str]:
        """Names of every entry of the full vector, in order."""
        n = list(INTRINSIC_NAMES)
        n += [f"k{i + 1}" for i in range(self.n_k)]
        if self.tangential:
            n += ["t1", "t2"]
        for j in range(self.n_pose_blocks):
            tag = "stage" if self.stage_mode else f"pose{j}"
            n += [f"{tag}.r0", f"{tag}.r1", f"{tag}.r2", f"{tag}.C0", f"{tag}.C1", f"{tag}.C2"]
        for p in range(self.n_points):
            n += [f"point{p}.X", f"point{p}.Y", f"point{p}.Z"]
        return n

    @property
    def _name_set(self) -> set:
        return set(self.names)

    # ----------------------------------------------------------------- indices
    def index(self, name: str) -> int:
        """Index of one named parameter in the full vector."""
        g = self.groups
        if name in INTRINSIC_NAMES:
            return INTRINSIC_NAMES.index(name)
        if name.startswith(("k", "t")) and name[1:].isdigit():
            dn = [f"k{i + 1}" for i in range(self.n_k)] + (["t1", "t2"] if self.tangential else [])
            if name in dn:
                return g["distortion"].start + dn.index(name)
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"parameter: no parameter named {name!r} in this layout") from None

    def slice_of(self, group: str) -> slice:
        """Slice of a group (``intrinsics``, ``distortion``, ``poses``, ``points``)."""
        try:
            return self.groups[group]
        except KeyError:
            raise InputError(f"group: unknown group {group!r}; expected one of {list(self.groups)}") from None

    def pose_columns(self, j: int) -> np.ndarray:
        """The 6 full-vector indices of the pose used by image ``j``."""
        b = 0 if self.stage_mode else j
        s = self.groups["poses"].start + 6 * b
        return np.arange(s, s + 6)

    def point_columns(self, p: int) -> np.ndarray:
        """The 3 full-vector indices of field point ``p``."""
        s = self.groups["points"].start + 3 * p
        return np.arange(s, s + 3)

    def distortion_columns(self) -> np.ndarray:
        """Full-vector indices of the distortion group, ordered as
        ``[k1..k4, t1, t2]`` slots: -1 where the lens model lacks the term."""
        s = self.groups["distortion"].start
        cols = -np.ones(6, int)
        cols[: self.n_k] = s + np.arange(self.n_k)
        if self.tangential:
            cols[4:6] = s + self.n_k + np.arange(2)
        return cols

    # ---------------------------------------------------------------- freezing
    def freeze(self, *names: str) -> "ParamLayout":
        """A layout with more frozen parameters or whole groups."""
        return replace(self, frozen=self.frozen | frozenset(names))

    def thaw(self, *names: str) -> "ParamLayout":
        """A layout with some frozen names made free again."""
        return replace(self, frozen=self.frozen - frozenset(names))

    def free_mask(self) -> np.ndarray:
        """Boolean mask over the full vector: True where the optimiser moves it."""
        m = np.ones(self.size, bool)
        for f in self.frozen:
            if f in self.groups:
                m[self.groups[f]] = False
            else:
                m[self.index(f)] = False
        return m

    def free_index_map(self) -> np.ndarray:
        """Full index -> free index (-1 for frozen entries)."""
        m = self.free_mask()
        out = -np.ones(self.size, int)
        out[m] = np.arange(int(m.sum()))
        return out

    def free_names(self) -> list[str]:
        m = self.free_mask()
        return [n for n, f in zip(self.names, m) if f]

    # ------------------------------------------------------------ pack/unpack
    def stage_offsets(self) -> np.ndarray:
        """(M, 3) centre offsets ``(dx, dy, 0)`` of the images (stage mode)."""
        st = np.zeros((self.n_images, 3))
        if self.stage_mode:
            st[:, :2] = np.asarray(self.stage_xy_mm, float)
        return st

    def pack(self, state: CameraState) -> np.ndarray:
        """Full vector from a :class:`CameraState`.

        In stage mode the rotation of image 0 and ``C_0 - stage_0`` are
        packed (the state is assumed consistent with the stage moves).
        """
        x = np.zeros(self.size)
        g = self.groups
        x[g["intrinsics"]] = np.asarray(state.intrinsics, float)
        d = np.zeros(self.n_dist)
        k = np.asarray(state.k, float)
        d[: min(self.n_k, k.size)] = k[: self.n_k]
        if self.tangential:
            d[self.n_k :] = np.asarray(state.t, float)[:2]
        x[g["distortion"]] = d
        rv = np.asarray(state.rvecs, float).reshape(-1, 3)
        C = np.asarray(state.C, float).reshape(-1, 3)
        if self.stage_mode:
            blocks = np.concatenate([rv[0], C[0] - self.stage_offsets()[0]])[None]
        else:
            if rv.shape[0] != self.n_images:
                raise InputError(f"state: expected {self.n_images} poses, got {rv.shape[0]}")
            blocks = np.concatenate([rv, C], axis=1)
        x[g["poses"]] = blocks.ravel()
        if self.n_points:
            if state.points is None or np.asarray(state.points).shape != (self.n_points, 3):
                raise InputError(f"state: expected {self.n_points} field points")
            x[g["points"]] = np.asarray(state.points, float).ravel()
        return x

    def unpack(self, x: np.ndarray) -> CameraState:
        """:class:`CameraState` from a full vector (poses expanded per image)."""
        x = np.asarray(x, float)
        if x.shape != (self.size,):
            raise InputError(f"x: expected a vector of {self.size} parameters, got shape {x.shape}")
        g = self.groups
        d = x[g["distortion"]]
        k = d[: self.n_k].copy()
        t = d[self.n_k :].copy() if self.tangential else np.zeros(2)
        blocks = x[g["poses"]].reshape(-1, 6)
        if self.stage_mode:
            rvecs = np.repeat(blocks[:1, :3], self.n_images, axis=0)
            C = blocks[0, 3:][None] + self.stage_offsets()
        else:
            rvecs = blocks[:, :3].copy()
            C = blocks[:, 3:].copy()
        pts = x[g["points"]].reshape(-1, 3).copy() if self.n_points else None
        return CameraState(x[g["intrinsics"]].copy(), k, t, rvecs, C, pts)

    def to_free(self, x_full: np.ndarray) -> np.ndarray:
        return np.asarray(x_full, float)[self.free_mask()]

    def from_free(self, x_free: np.ndarray, x_base: np.ndarray) -> np.ndarray:
        """Full vector: ``x_base`` with the free entries replaced."""
        x = np.array(x_base, float, copy=True)
        x[self.free_mask()] = x_free
        return x
