"""One pydantic schema per file format microcal reads (manifest, target file,
markers, correspondences, camera model, telecentric system, study spec), and
the one function that turns a validation failure into a key-named error.

Numbers are strict: a string, a boolean or ``NaN`` / ``Infinity`` where a
number belongs is an error, never coerced.  Unknown keys are kept (formats
grow: "more keys may be added"), known keys are checked for type, range and
the cross-field rules the readers rely on.  ``python -m microcal.schemas``
prints the published JSON Schemas (docs/schemas.md).

Examples
--------
>>> validate("manifest", {"kind": "perspective", "images": [{"path": "a.png",
...          "stage_xy_mm": [True, False]}]}, where="dataset.json")
Traceback (most recent call last):
...
microcal.errors.InputError: dataset.json: images[0].stage_xy_mm[0]: expected a number, got True (and 1 more problem)
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Literal, Optional, Union

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from microcal.errors import InputError
from microcal import limits

__all__ = [
    "SCHEMAS",
    "CAMERA_SCHEMAS",
    "Manifest",
    "ImageEntry",
    "BoardBlock",
    "ProgramFile",
    "FiducialsFile",
    "TargetFile",
    "MarkersFile",
    "CorrespondencesFile",
    "PinholeCameraV1",
    "PinholeCameraV2",
    "TelecentricCameraV1",
    "TelecentricSystemV1",
    "StudySpec",
    "validate",
    "format_error",
    "json_schemas",
    "markdown",
]

# ----------------------------------------------------------------- field types
Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PosFinite = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
NonNegFinite = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]
#: A length or coordinate in mm or um: finite and within +-1e6 (a kilometre in mm)
Length = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-1e6, le=1e6)]
PosLength = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0, le=1e6)]
Int = Annotated[int, Field(strict=True, ge=-(2**31), le=2**31 - 1)]
PosInt = Annotated[int, Field(strict=True, gt=0, le=2**31 - 1)]
NonNegInt = Annotated[int, Field(strict=True, ge=0, le=2**31 - 1)]
Bool = Annotated[bool, Field(strict=True)]
Name = Annotated[str, Field(strict=True, min_length=1, max_length=1024)]
#: A file name as written in a manifest (the OS limit of 255 bytes per part is checked on use).
PathStr = Annotated[str, Field(strict=True, min_length=1, max_length=4096)]
Vec2 = tuple[Finite, Finite]
Vec3 = tuple[Finite, Finite, Finite]
Mat3 = tuple[Vec3, Vec3, Vec3]
LVec2 = tuple[Length, Length]
LVec3 = tuple[Length, Length, Length]
Size = tuple[PosInt, PosInt]


def _file_name(v):
    if not (isinstance(v, str) and v.strip()):
        raise ValueError(f"expected a file name, got {_short(v)}")
    return v


#: A file name: a string, not empty or blank (``"  "`` names no file).
FileName = Annotated[PathStr, BeforeValidator(_file_name)]


class _Open(BaseModel):
    """Known keys checked, unknown keys kept (formats grow)."""

    model_config = ConfigDict(extra="allow", populate_by_name=True)


#: The marker kinds a target file may name (``microcal.targets.dots.KINDS``).
MARKER_KINDS = ("dot", "square", "triangle", "cross")


# ----------------------------------------------------------------- dataset manifest
ROLES_PERSPECTIVE = ("calibration", "evaluation", "zhang", "inspection", "other")
ROLES_TELECENTRIC = ("focus-sweep", "offset-sweep", "intrinsics", "two-ball", "measure", "plate", "other")


class CameraBlock(_Open):
    """The manifest's ``camera`` block: what is known about the sensor."""

    pixel_pitch_um: Optional[PosLength] = None
    image_size: Optional[Size] = Field(None, description="[width, height] in px")
    magnification: Optional[PosLength] = None
    focal_length_mm: Optional[PosLength] = Field(None, description="the lens's focal length (checks the principal distance)")
    bit_depth: Optional[Annotated[int, Field(strict=True, ge=8, le=16)]] = Field(
        None, description="bits per grey level of the sensor (12-bit data in 16-bit files: 12)")


class ImageEntry(_Open):
    """One image of a manifest (telecentric keys apply to telecentric sets)."""

    path: PathStr
    role: Optional[Name] = None
    target: Optional[Union[Name, Annotated[dict, Field(min_length=1)]]] = None
    stage_xy_mm: Optional[LVec2] = None
    focus_um: Optional[Length] = None
    camera_id: Optional[Int] = None
    aperture: Optional[Union[Name, Int]] = None
    ball: Optional[Name] = None
    attitude: Optional[Int] = None
    move_set: Optional[Name] = None
    position: Optional[Int] = None
    move_um: Optional[LVec3] = None
    roi_px: Optional[tuple[NonNegInt, NonNegInt]] = Field(None, description="top-left corner [u, v] of a sensor window")


class BallSpec(_Open):
    """A ball object of a telecentric manifest (radii in um)."""

    model: Name
    version: Optional[PosInt] = None
    radius_um: Optional[PosLength] = None
    r1_um: Optional[PosLength] = None
    r2_um: Optional[PosLength] = None
    L_b_um: Optional[PosLength] = None


#: Keys a telecentric image of a role must carry (the calibration reads them).
_TELECENTRIC_NEEDS = {
    "focus-sweep": ("camera_id", "focus_um"),
    "offset-sweep": ("camera_id", "focus_um"),
    "intrinsics": ("camera_id", "focus_um"),
    "two-ball": ("camera_id", "focus_um", "attitude", "ball"),
    "measure": ("camera_id", "focus_um"),
    "plate": ("camera_id", "focus_um", "attitude"),
}


#: The largest stage repeatability (um per axis, exclusive) the inspection
#: takes, from the manifest (``board.stage_repeat_um``) or its option: a
#: stage a millimetre off at every move is no stage to inspect with.
STAGE_REPEAT_MAX_UM = 1000


class BoardBlock(_Open):
    """The manifest's ``board`` object: what ``microcal inspect`` is told of
    the board (its options override these keys)."""

    program: Optional[FileName] = Field(None, description="the print program (CSV or JSON), in the dataset folder")
    fiducials: Optional[FileName] = Field(None, description="the board's fiducials (CSV or JSON)")
    origin_stage_xy_mm: Optional[LVec2] = Field(None, description="[x, y] of the board origin in the stage frame")
    stage_repeat_um: Optional[Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, lt=STAGE_REPEAT_MAX_UM)]] = Field(
        None, description="the stage's stated repeatability, um per axis (else measured)")


class Manifest(_Open):
    """``dataset.json``: a folder of images and what they show."""

    version: Optional[PosInt] = None
    kind: Literal["perspective", "telecentric"]
    target: Optional[Union[Name, dict]] = None
    camera: Optional[CameraBlock] = None
    images: list[ImageEntry] = Field(min_length=1)
    allow_outside: Bool = Field(False, description="allow image paths outside the dataset folder")
    evaluation_field_sd_um: Optional[NonNegFinite] = None
    esw_threshold_px: Optional[PosLength] = None
    balls: Optional[dict[str, BallSpec]] = None
    lens: Optional[Name] = None
    simulated: Optional[Bool] = None
    board: Optional[BoardBlock] = None

    @model_validator(mode="after")
    def _roles_and_keys(self):
        roles = ROLES_PERSPECTIVE if self.kind == "perspective" else ROLES_TELECENTRIC
        seen: dict[str, int] = {}
        for n, im in enumerate(self.images):
            role = im.role or ("calibration" if self.kind == "perspective" else None)
            if role not in roles:
                raise ValueError(f"images[{n}].role: expected one of {roles} for a {self.kind} dataset, got {im.role!r}")
            if self.kind == "telecentric":
                for k in _TELECENTRIC_NEEDS.get(role, ()):
                    if getattr(im, k) is None:
                        raise ValueError(f"images[{n}]: a {role!r} image needs key {k!r}")
            if im.path in seen:
                raise ValueError(f"images[{n}].path: {im.path!r} is listed already as images[{seen[im.path]}]")
            seen[im.path] = n
        return self


# ----------------------------------------------------------------- target files
def _count_range(r) -> int:
    return int(r[1]) - int(r[0]) + 1


class SteppedFieldParams(_Open):
    pitch_mm: Optional[PosLength] = None
    line_spacing_mm: Optional[PosLength] = None
    stagger_mm: Optional[Length] = None
    heights_mm: Optional[list[Length]] = Field(None, min_length=1)
    height_offset: Optional[Int] = None
    dot_diameter_mm: Optional[PosLength] = None
    i_range: Optional[tuple[Int, Int]] = None
    j_range: Optional[tuple[Int, Int]] = None
    square_mm: Optional[PosLength] = None
    triangle: Optional[LVec2] = None
    triangle_line: Optional[Int] = None
    cross: Optional[LVec2] = None
    cross_line: Optional[Int] = None
    omit_around_square: Optional[Bool] = None
    polarity: Optional[Literal["bright", "dark"]] = None

    @model_validator(mode="after")
    def _ranges(self):
        for k in ("i_range", "j_range"):
            r = getattr(self, k)
            if r is not None and r[1] < r[0]:
                raise ValueError(f"{k}: expected [low, high] with low <= high, got {list(r)}")
        i = self.i_range or (-6, 6)
        j = self.j_range or (-24, 24)
        limits.check("max_markers", _count_range(i) * _count_range(j), what="params.i_range x j_range: markers")
        return self


class GlassFieldParams(_Open):
    diameters_mm: Optional[tuple[PosLength, PosLength, PosLength]] = None
    pitches_mm: Optional[tuple[PosLength, PosLength, PosLength]] = None
    counts: Optional[tuple[PosInt, PosInt, PosInt]] = None
    polarity: Optional[Literal["bright", "dark"]] = None

    @model_validator(mode="after")
    def _size(self):
        if self.counts is not None:
            limits.check("max_markers", sum(c * c for c in self.counts), what="params.counts: markers")
        return self


class CircleGridParams(_Open):
    rows: PosInt
    cols: PosInt
    diameter: PosLength
    spacing: PosLength
    hexagonal: Optional[Bool] = None
    polarity: Optional[Literal["bright", "dark"]] = None

    @model_validator(mode="after")
    def _size(self):
        limits.check("max_markers", self.rows * self.cols, what="params.rows x cols: markers")
        return self


class ChessboardParams(_Open):
    cols: Optional[Annotated[int, Field(strict=True, ge=2, le=2**31 - 1)]] = None
    rows: Optional[Annotated[int, Field(strict=True, ge=2, le=2**31 - 1)]] = None
    square_mm: Optional[PosLength] = None

    @model_validator(mode="after")
    def _size(self):
        limits.check("max_markers", (self.cols or 19) * (self.rows or 19), what="params.cols x rows: corners")
        return self


_PARAMS = {
    "stepped-field": SteppedFieldParams,
    "glass-field": GlassFieldParams,
    "circle-grid": CircleGridParams,
    "chessboard": ChessboardParams,
    # the plate generators check their own arguments (one-line errors naming the key)
    "two-level-plate": _Open,
    "hex-plate": _Open,
}


class MarkerEntry(_Open):
    """One marker of an explicit marker list."""

    id: Int
    xyz_mm: LVec3
    diameter_mm: PosLength
    kind: Optional[Name] = None
    lattice: Optional[tuple[Int, Int]] = None
    class_: Optional[Int] = Field(None, alias="class")

    @model_validator(mode="after")
    def _kind(self):
        if self.kind is not None and self.kind not in MARKER_KINDS:
            raise ValueError(f"kind: expected one of {MARKER_KINDS}, got {self.kind!r}")
        return self


class TargetFile(_Open):
    """A target file: a generator with ``params``, an explicit ``markers`` list,
    or a BoofCV ``ConfigCalibrationTarget``."""

    target: Optional[Literal["stepped-field", "glass-field", "circle-grid", "chessboard", "two-level-plate",
                             "hex-plate"]] = None
    params: Optional[dict] = None
    markers: Optional[list[MarkerEntry]] = None
    model: Optional[Name] = None
    name: Optional[Name] = None
    polarity: Optional[Literal["bright", "dark"]] = None

    @model_validator(mode="after")
    def _form(self):
        extra = self.model_extra or {}
        if "boofcv.alg.fiducial.calib.ConfigCalibrationTarget" in extra:
            try:
                BoofCVTarget.model_validate(extra["boofcv.alg.fiducial.calib.ConfigCalibrationTarget"])
            except ValidationError as exc:
                raise ValueError(format_error(exc, "boofcv.alg.fiducial.calib.ConfigCalibrationTarget")) from None
            return self
        if self.markers is not None:
            if not self.markers:
                raise ValueError("markers: expected a non-empty list")
            limits.check("max_markers", len(self.markers), what="markers")
            seen: dict[int, int] = {}
            for n, m in enumerate(self.markers):
                if m.id in seen:
                    raise ValueError(f"markers[{n}].id: id {m.id} is used already by markers[{seen[m.id]}]")
                seen[m.id] = n
            return self
        if self.target is not None:
            if self.params is not None and not isinstance(self.params, dict):
                raise ValueError("params: expected an object")
            try:
                _PARAMS[self.target].model_validate(self.params or {})
            except ValidationError as exc:
                raise ValueError(format_error(exc, "params")) from None
            return self
        raise ValueError("expected key 'target' (a generator with 'params') or 'markers' (an explicit list)")


class BoofCVGrid(_Open):
    numRows: PosInt
    numCols: PosInt
    shapeSize: PosLength
    shapeDistance: PosLength


class BoofCVTarget(_Open):
    type: Literal["CIRCLE_GRID", "CIRCLE_HEXAGONAL", "CHESSBOARD"]
    grid: BoofCVGrid

    @model_validator(mode="after")
    def _size(self):
        limits.check("max_markers", self.grid.numRows * self.grid.numCols, what="grid: markers")
        return self


# ----------------------------------------------------------------- markers / correspondences
class Marker(_Open):
    u: Finite
    v: Finite
    kind: Optional[Name] = None
    area_px: Optional[NonNegFinite] = None
    axes_px: Optional[Vec2] = None
    angle_deg: Optional[Finite] = None


class MarkersImage(_Open):
    path: PathStr
    scale: Optional[Union[PosFinite, Name]] = None
    markers: list[Marker] = Field(default_factory=list)
    error: Optional[str] = None


class MarkersFile(_Open):
    """``microcal detect --out``: markers per image."""

    images: list[MarkersImage]


class Point(_Open):
    id: Int
    u: Finite
    v: Finite
    X: Finite
    Y: Finite
    Z: Finite
    u_corr: Optional[Finite] = None
    v_corr: Optional[Finite] = None


class CorrespondencesImage(_Open):
    path: PathStr
    role: Optional[Name] = None
    points: list[Point]

    @model_validator(mode="after")
    def _unique(self):
        seen: dict[int, int] = {}
        for n, p in enumerate(self.points):
            if p.id in seen:
                raise ValueError(f"points[{n}].id: marker {p.id} is assigned already in points[{seen[p.id]}]")
            seen[p.id] = n
        return self


class CorrespondencesFile(_Open):
    """``microcal correspond --out``: 2D-3D correspondences per image."""

    images: list[CorrespondencesImage]
    failed: Optional[list[dict]] = None


# ----------------------------------------------------------------- print program
def _integral(v):
    # a JSON writer's 3.0 is the id 3; 3.5, 1e300 and inf stay floats (refused)
    return int(v) if isinstance(v, float) and v.is_integer() and abs(v) < 2**63 else v


#: A deposit id: an integer (int64; an integral float such as 3.0 is read as one).
DepositId = Annotated[int, BeforeValidator(_integral), Field(strict=True, ge=-(2**63), le=2**63 - 1)]


class FiducialEntry(_Open):
    """One fiducial mark of the board (board frame)."""

    id: Union[Name, Int] = Field(description="any name")
    x_mm: Finite
    y_mm: Finite
    diameter_um: PosFinite


class DepositEntry(_Open):
    """One deposit of a print program (board frame)."""

    id: DepositId
    x_mm: Finite
    y_mm: Finite
    volume_nl: PosFinite
    diameter_um: PosFinite


class ProgramFile(_Open):
    """A print program as JSON (``microcal.targets.board``; its CSV form
    ``id,x_mm,y_mm,volume_nl,diameter_um`` is read as text)."""

    model: Optional[Literal["print-program"]] = None
    version: Optional[Annotated[int, Field(strict=True, ge=1, le=1)]] = None
    deposits: list[DepositEntry] = Field(min_length=1)
    board_origin_mm: Vec2 = Field((0.0, 0.0), description="the board origin in the stage frame (mm)")
    rotation_deg: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-180, le=180)] = 0.0
    scale: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.95, le=1.05)] = 1.0
    fiducials: Optional[list[FiducialEntry]] = Field(None, min_length=1)


class FiducialsFile(_Open):
    """The board's fiducials as JSON: ``{"fiducials": [...]}`` (a program's
    key; a bare list is read as this key's value)."""

    fiducials: list[FiducialEntry] = Field(min_length=1)


# ----------------------------------------------------------------- camera models
class Distortion(_Open):
    convention: Literal["opencv"] = "opencv"
    k: list[Finite] = Field(default_factory=list, max_length=6)
    t: Vec2 = (0.0, 0.0)


class _PoseCommon(_Open):
    """What a camera.json pose holds besides its rotation and centre."""

    path: Optional[PathStr] = None
    stage_xy_mm: Optional[Vec2] = None
    rms_px: Optional[Finite] = None
    K: Optional[Mat3] = None
    distortion: Optional[Distortion] = None


class Pose(_PoseCommon):
    R: Mat3
    C: Vec3


class Covariance(_Open):
    names: list[Name]
    matrix: list[list[Optional[Finite]]]

    @model_validator(mode="after")
    def _square(self):
        n = len(self.names)
        if len(self.matrix) != n or any(len(r) != n for r in self.matrix):
            shape = f"{len(self.matrix)} x {len(self.matrix[0]) if self.matrix else 0}"
            raise ValueError(f"matrix: expected {n} x {n} (one row and column per name), got {shape}")
        return self


class BlurTable(_Open):
    """camera.json ``blur``: the imaging blur measured on the calibration
    images' dot rims by camera depth (microcal.pipeline.blur)."""

    method: Optional[Name] = None
    depth_mm: Annotated[list[PosFinite], Field(min_length=1)]
    sigma_px: list[PosFinite]
    u_sigma_px: Optional[list[Annotated[float, Field(ge=0, allow_inf_nan=False)]]] = None
    n_dots: Optional[list[NonNegInt]] = None

    @model_validator(mode="after")
    def _lengths(self):
        n = len(self.depth_mm)
        for key in ("sigma_px", "u_sigma_px", "n_dots"):
            v = getattr(self, key)
            if v is not None and len(v) != n:
                raise ValueError(f"{key}: expected {n} values (one per depth_mm), got {len(v)}")
        if any(b <= a for a, b in zip(self.depth_mm, self.depth_mm[1:])):
            raise ValueError("depth_mm: expected increasing depths")
        return self


class PinholeCameraV1(_Open):
    """camera.json of ``microcal calibrate`` (model ``pinhole``, version 1).

    The intrinsics are the 3 x 3 matrix ``K`` (principal distances on the
    diagonal, principal point in the last column)."""

    model: Literal["pinhole"]
    version: Annotated[int, Field(strict=True, ge=1, le=1)] = 1
    image_size: Size
    K: Mat3
    distortion: Distortion
    poses: list[Pose] = Field(min_length=1, description="one per calibration image; pose 0 places the camera")
    repro_error_px: Optional[dict[str, Optional[Finite]]] = None
    covariance: Optional[Covariance] = None
    use_stage: Optional[Bool] = None
    conic: Optional[Bool] = None
    blur: Optional[BlurTable] = None

    @model_validator(mode="after")
    def _k(self):
        K = self.K
        if not (K[0][0] > 0 and K[1][1] > 0):
            raise ValueError(f"K: principal distances K[0][0], K[1][1] must be > 0, got {K[0][0]}, {K[1][1]}")
        if K[1][0] != 0 or K[2][0] != 0 or K[2][1] != 0 or K[2][2] != 1:
            raise ValueError("K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        limits.check("max_image_side", max(self.image_size), what="image_size")
        return self


class PoseV2(_PoseCommon):
    R_cam_world: Mat3
    C_world: Vec3


class PinholeCameraV2(PinholeCameraV1):
    """camera.json of ``microcal calibrate`` (model ``pinhole``, version 2):
    as version 1, with the poses named by their frames (``R_cam_world``,
    ``C_world``) and the standard deviations named ``fx, fy, cx, cy``
    (principal distance ``fx, fy``, principal point ``cx, cy``)."""

    version: Annotated[int, Field(strict=True, ge=2, le=2)] = 2
    poses: list[PoseV2] = Field(min_length=1, description="one per calibration image; pose 0 places the camera")


class TelecentricCameraV1(_Open):
    """One telecentric camera (model ``telecentric``, version 1; px/um)."""

    model: Literal["telecentric"]
    version: Annotated[int, Field(strict=True, ge=1, le=1)] = 1
    alpha: PosFinite
    beta: PosFinite
    gamma: Finite
    u0: Finite
    v0: Finite
    R: Mat3
    offset: Vec2
    image_size: Optional[Size] = None


#: Camera model schemas by (model, version): the one place a new version is added.
CAMERA_SCHEMAS: dict[tuple[str, int], type[BaseModel]] = {
    ("pinhole", 1): PinholeCameraV1,
    ("pinhole", 2): PinholeCameraV2,
    ("telecentric", 1): TelecentricCameraV1,
}


class Rotation(_Open):
    R_c2_c1: Mat3


class TelecentricSystemV1(_Open):
    """system.json of ``microcal telecentric calibrate``."""

    model: Literal["telecentric-system"]
    version: Annotated[int, Field(strict=True, ge=1, le=1)] = 1
    cameras: dict[Annotated[str, Field(pattern=r"^[0-9]{1,6}$")], TelecentricCameraV1] = Field(min_length=1)
    rotation: Rotation
    jacobians: dict[Name, list[list[Finite]]] = Field(default_factory=dict)
    active_jacobians: dict[Name, list[list[Finite]]] = Field(default_factory=dict)
    dof: Optional[dict] = None
    report: Optional[dict] = None

    @model_validator(mode="after")
    def _one_jacobian_per_camera(self):
        for cid in self.cameras:
            if f"J{int(cid)}" not in self.jacobians:
                raise ValueError(f"jacobians: missing key 'J{int(cid)}' (one image Jacobian per camera)")
        return self


# ----------------------------------------------------------------- study spec
class StudySpec(_Open):
    """The grid of ``microcal study`` (from its options)."""

    presets: list[Name] = Field(default_factory=list, max_length=100)
    methods: list[Name] = Field(min_length=1, max_length=20)
    lens_models: list[Name] = Field(min_length=1, max_length=20)
    seeds: Annotated[int, Field(strict=True, ge=1, le=1000)] = 1
    workers: Annotated[int, Field(strict=True, ge=1, le=256)] = 2
    scheduler: Optional[Annotated[str, Field(strict=True, pattern=r"^(tcp|tls|inproc|ws|wss|ucx)://[^\s]{1,255}$")]] = None
    datasets: list[PathStr] = Field(default_factory=list, max_length=1000)

    def check_names(self, methods, presets) -> "StudySpec":
        """Raise ValueError for a method or preset name not in ``methods`` /
        ``presets`` (the known names are passed in by the caller: the schema
        layer imports no solver and no simulator)."""
        for n, m in enumerate(self.methods):
            if m not in methods:
                raise ValueError(f"methods[{n}]: expected one of {tuple(methods)}, got {m!r}")
        for n, p in enumerate(self.presets):
            if presets and p not in presets:
                raise ValueError(f"presets[{n}]: expected one of {tuple(presets)}, got {p!r}")
        return self


#: Every file format by name.
SCHEMAS: dict[str, type[BaseModel]] = {
    "manifest": Manifest,
    "target": TargetFile,
    "markers": MarkersFile,
    "correspondences": CorrespondencesFile,
    "camera": PinholeCameraV1,
    "telecentric-camera": TelecentricCameraV1,
    "system": TelecentricSystemV1,
    "study": StudySpec,
    "program": ProgramFile,
    "fiducials": FiducialsFile,
}


# ----------------------------------------------------------------- errors
# ("model" is no tag: pydantic tags a union's model member by its class name,
# and a key named "model" is a key)
_TAGS = {"str", "int", "float", "bool", "dict", "list", "tuple", "is-instance", "nullable", "none", "lax-or-strict",
         "json-or-python", "default", "chain"}


def _loc(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("function-after", "function-before", "function-wrap") or str(part).startswith(("tagged-union", "union")):
            continue
        elif "[" in str(part) or str(part) in _TAGS or str(part).startswith(("constrained-", "function-")):
            continue  # a union member's type tag, not a key
        else:
            out += ("." if out else "") + str(part)
    return out


_EXPECT = {
    "float_type": "expected a number",
    "float_parsing": "expected a number",
    "finite_number": "expected a finite number",
    "int_type": "expected an integer",
    "int_from_float": "expected an integer",
    "int_parsing": "expected an integer",
    "string_type": "expected a string",
    "bool_type": "expected true or false",
    "list_type": "expected a list",
    "tuple_type": "expected a list",
    "dict_type": "expected an object",
    "model_type": "expected an object",
    "model_attributes_type": "expected an object",
    "missing": "missing key",
}


def _length(e) -> str | None:
    """A list (or object) of too few or too many entries."""
    ctx = e.get("ctx") or {}
    if e.get("type") == "too_short":
        n = ctx.get("min_length")
        return f"expected at least {n} entr{'y' if n == 1 else 'ies'}"
    if e.get("type") == "too_long":
        n = ctx.get("max_length")
        return f"expected at most {n} entr{'y' if n == 1 else 'ies'}"
    return None


def _short(value) -> str:
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    if isinstance(value, bool):
        text = repr(value)
    if isinstance(value, float) and not math.isfinite(value):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def format_error(exc: ValidationError, where: str) -> str:
    """One line: ``where: key.path[i]: what was expected, got value``."""
    errs = exc.errors(include_url=False)
    # the most specific error of a union is the longest location
    e = max(errs, key=lambda e: len(e["loc"])) if errs else {"loc": (), "msg": str(exc), "type": ""}
    loc = _loc(e["loc"])
    typ = e.get("type", "")
    if typ == "value_error":
        msg = str(e.get("ctx", {}).get("error", e["msg"]))
        text = f"{where}: {loc + ': ' if loc else ''}{msg}"
    elif typ == "missing" and isinstance(e["loc"][-1], int):
        # a list too short for its fixed length ([x] for [x, y]): one problem
        same = [f for f in errs if f.get("type") == "missing" and f["loc"][:-1] == e["loc"][:-1]]
        parent = _loc(e["loc"][:-1])
        need = 1 + max(f["loc"][-1] for f in same if isinstance(f["loc"][-1], int))
        text = f"{where}: {parent + ': ' if parent else ''}expected {need} entries, got {_short(e.get('input'))}"
        errs = [f for f in errs if f not in same] + [e]
    elif typ == "missing":
        text = f"{where}: {loc}: missing key" if loc else f"{where}: missing key"
    else:
        raw = e["msg"].replace("Input should be", "expected").replace("Value should have", "expected")
        expected = _EXPECT.get(typ) or _length(e) or raw[0].lower() + raw[1:]
        expected = expected.replace("expected greater", "expected a value greater").replace("expected less", "expected a value less")
        text = f"{where}: {loc + ': ' if loc else ''}{expected}, got {_short(e.get('input'))}"
    more = len(errs) - 1
    return text + (f" (and {more} more problem{'s' if more > 1 else ''})" if more > 0 else "")


def validate(schema: str | type[BaseModel], data: Any, *, where: str):
    """Validate parsed JSON against a schema; InputError names ``where`` and the key.

    Returns the model instance (unknown keys kept in ``model_extra``).
    """
    from microcal.errors import LimitError

    model = SCHEMAS[schema] if isinstance(schema, str) else schema
    if isinstance(schema, str) and schema == "camera" and isinstance(data, dict):
        key = (data.get("model"), data.get("version", 1))
        model = CAMERA_SCHEMAS.get(key, PinholeCameraV1) if isinstance(key[0], str) and isinstance(key[1], int) else model
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a JSON object at the top level, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except LimitError as exc:
        raise LimitError(f"{where}: {exc}") from None
    except ValidationError as exc:
        # a limit hit inside a validator arrives wrapped; keep its own class
        for e in exc.errors(include_url=False):
            err = (e.get("ctx") or {}).get("error")
            if isinstance(err, LimitError):
                loc = _loc(e["loc"])
                raise LimitError(f"{where}: {loc + ': ' if loc else ''}{err}") from None
        raise InputError(format_error(exc, where)) from None
    except RecursionError:
        raise LimitError(f"{where}: nested too deeply") from None


# ----------------------------------------------------------------- publication
def json_schemas() -> dict[str, dict]:
    """The JSON Schema of every file format (pydantic's ``model_json_schema``)."""
    return {name: model.model_json_schema() for name, model in SCHEMAS.items()}


def markdown() -> str:
    """docs/schemas.md: each format's purpose and its JSON Schema."""
    lines = [
        "# File schemas",
        "",
        "Every file microcal reads is validated against one schema before it is used;",
        "a file that fails names the file, the key path and what was expected, and the",
        "command exits with code 2. Numbers are strict (no strings, booleans, NaN or",
        "Infinity); unknown keys are kept. Generated by `python -m microcal.schemas`;",
        "a test checks that this page is current.",
        "",
        "Resource limits (image pixels, markers, file sizes, JSON depth) are listed by",
        "`microcal.limits.DEFAULTS` and raised with `--limit NAME=VALUE` or",
        "`MICROCAL_LIMIT_<NAME>`; see docs/io.md.",
        "",
    ]
    for name, model in SCHEMAS.items():
        doc = (model.__doc__ or "").strip().splitlines()[0]
        lines += [f"## {name}", "", doc, "", "```json",
                  json.dumps(model.model_json_schema(), indent=1, sort_keys=True), "```", ""]
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    print(markdown(), end="")
