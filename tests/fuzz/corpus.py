"""The fuzz corpus: broken, exotic and hostile inputs to the ``microcal`` command,
generated from a seed (nothing big is committed).

:func:`build_corpus` writes every case's files under a folder and returns
the cases; ``tests/fuzz/test_corpus.py`` runs a fast part of them in-process,
``bench/bench_fuzz.py`` runs all of them in subprocesses.  A case says which
exit codes are right for it: ``(2,)`` for input that must be refused,
``(0, 2)`` where refusing or succeeding are both honest (a degraded but
usable image), ``(0,)`` for good-but-unusual input, ``(130,)`` / ``(143,)``
for a signal.  An exit 0 outside the allowed codes is a silently wrong
success.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Case", "build_corpus", "make_base_dataset", "png_bytes", "png_claiming"]


@dataclass
class Case:
    """One run of the command: its arguments and what a correct run looks like."""

    category: str
    name: str
    argv: list[str]
    expect: tuple[int, ...] = (2,)
    #: files or folders that must be whole or absent after the run (absent when the exit is not 0)
    outputs: list[str] = field(default_factory=list)
    #: files that must be unchanged after the run
    protect: list[str] = field(default_factory=list)
    #: (signal number, seconds after the start) to send, or None
    signal: tuple[int, float] | None = None
    #: runs without the image pipeline (validation, guards): suitable for CI
    fast: bool = True
    cwd: str | None = None


# ----------------------------------------------------------------- image bytes
def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bytes(img: np.ndarray) -> bytes:
    """A grey 8-bit PNG written by hand (independent of the reader under test)."""
    h, w = img.shape
    raw = b"".join(b"\x00" + img[r].astype(np.uint8).tobytes() for r in range(h))
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b""))


def png_claiming(w: int, h: int, payload: bytes = b"\x00" * 64) -> bytes:
    """A PNG whose header claims ``w x h`` pixels, with a tiny data stream."""
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + _chunk(b"IDAT", zlib.compress(payload)) + _chunk(b"IEND", b""))


def png_bomb(side: int) -> bytes:
    """A valid PNG of ``side x side`` black pixels that compresses to little."""
    row = b"\x00" * (side + 1)
    comp = zlib.compressobj(9)
    parts = [comp.compress(row) for _ in range(side)]
    parts.append(comp.flush())
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0))
            + _chunk(b"IDAT", b"".join(parts)) + _chunk(b"IEND", b""))


# ----------------------------------------------------------------- JSON with hostile values
_BIGINT = "__FUZZ_BIGINT__"
_DEEP = "__FUZZ_DEEP__"


def dumps(obj) -> str:
    """JSON text that may hold NaN, Infinity, a 5000-digit integer or deep nesting."""
    text = json.dumps(obj, allow_nan=True)
    text = text.replace(f'"{_BIGINT}"', "1" * 5000)
    text = text.replace(f'"{_DEEP}"', "[" * 100000 + "]" * 100000)
    return text


#: Values that are wrong for (nearly) every key, by name.
BAD_VALUES = {
    "str-number": "1.5",
    "bool-true": True,
    "bool-false": False,
    "null": None,
    "nan": float("nan"),
    "inf": float("inf"),
    "-inf": float("-inf"),
    "negative": -1,
    "zero": 0,
    "bigint": _BIGINT,
    "huge-float": 1e300,
    "empty-list": [],
    "empty-object": {},
    "deep": _DEEP,
    "list3": [1, 2, 3],
    "inhomogeneous": [[1, 2], [3]],
    "bools": [True, False],
    "long-string": "x" * 300,
    "abs-path": "/etc/passwd",
    "dotdot": "../../../../etc/hosts",
    "unicode": "\u00fc\U0001f642",
}


def _set(obj, path, value):
    """Set a value at a key path ("images", 0, "stage_xy_mm"); ``...`` deletes."""
    o = obj
    for k in path[:-1]:
        o = o[k]
    if value is Ellipsis:
        if isinstance(o, dict):
            o.pop(path[-1], None)
        else:
            del o[path[-1]]
    else:
        o[path[-1]] = value


def _label(path) -> str:
    return ".".join(str(p) for p in path)


# ----------------------------------------------------------------- base dataset
def make_base_dataset(folder: Path, *, seed: int = 0, size: int = 96, n: int = 3) -> Path:
    """A tiny perspective dataset (random-dot PNGs written by hand): enough for
    every check before the image pipeline; the pipeline itself fails on it."""
    rng = np.random.default_rng(seed)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    images = []
    for i in range(n):
        img = (rng.random((size, size)) * 60).astype(np.uint8)
        (folder / f"cal_{i:02d}.png").write_bytes(png_bytes(img))
        images.append({"path": f"cal_{i:02d}.png", "role": "calibration", "stage_xy_mm": [float(i), 0.0]})
    (folder / "eval_00.png").write_bytes(png_bytes((rng.random((size, size)) * 60).astype(np.uint8)))
    images.append({"path": "eval_00.png", "role": "evaluation", "target": "glass-field", "stage_xy_mm": [0.0, 0.0]})
    man = {"kind": "perspective", "target": "stepped-field",
           "camera": {"pixel_pitch_um": 5.5, "image_size": [size, size]}, "images": images}
    (folder / "dataset.json").write_text(json.dumps(man))
    return folder


def _clone(base: Path, dest: Path, *, copy_images: bool = False) -> Path:
    """A copy of a dataset folder: images hard-linked (or copied), JSON copied."""
    dest.mkdir(parents=True, exist_ok=True)
    for p in base.iterdir():
        q = dest / p.name
        if p.is_dir():
            continue
        if p.suffix == ".json" or copy_images:
            shutil.copyfile(p, q)
        else:
            try:
                os.link(p, q)
            except OSError:
                shutil.copyfile(p, q)
    return dest


def _manifest(ds: Path) -> dict:
    return json.loads((ds / "dataset.json").read_text())


def _camera_for(ds: Path) -> dict:
    """A plausible camera.json of the dataset's size, written from scratch."""
    m = _manifest(ds)
    w, h = m["camera"]["image_size"]
    poses = [{"path": im["path"], "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "C": [0.0, 0.0, -40.0], "rms_px": 0.02}
             for im in m["images"] if im.get("role", "calibration") == "calibration"]
    return {"model": "pinhole", "version": 1, "method": "mcco", "lens": "k1-k2", "image_size": [w, h],
            "K": [[2600.0, 0.0, w / 2], [0.0, 2600.0, h / 2], [0.0, 0.0, 1.0]],
            "distortion": {"convention": "opencv", "k": [0.01, -0.001], "t": [0.0, 0.0]},
            "poses": poses, "repro_error_px": {"mean": 0.02, "rms": 0.03}, "std": {},
            "covariance": {"names": ["cx", "cy"], "matrix": [[1e-4, 0.0], [0.0, 1e-4]]},
            "solver": {"status": 2, "message": "ftol", "success": True}}


def _correspondences_for(ds: Path) -> dict:
    m = _manifest(ds)
    rng = np.random.default_rng(3)
    out = []
    for im in m["images"]:
        pts = [{"id": int(i), "u": float(rng.uniform(0, 90)), "v": float(rng.uniform(0, 90)),
                "X": float(i % 5), "Y": float(i // 5), "Z": 0.0} for i in range(12)]
        out.append({"path": im["path"], "role": im.get("role", "calibration"), "points": pts})
    return {"images": out, "failed": []}


def _target_file() -> dict:
    return {"target": "stepped-field", "params": {"pitch_mm": 2.5, "heights_mm": [0.0, 0.5],
                                                  "dot_diameter_mm": 0.8, "i_range": [-3, 3], "j_range": [-4, 4]}}


def _marker_list() -> dict:
    ms = [{"id": i, "xyz_mm": [float(i % 4), float(i // 4), 0.0], "diameter_mm": 0.5, "kind": "dot",
           "lattice": [i % 4, i // 4]} for i in range(16)]
    return {"model": "dot-target", "name": "fuzz", "markers": ms}


def _stepped_heights() -> list[float]:
    """The built-in stepped field's heights_mm (the default of its generator)."""
    import inspect

    from microcal.targets.dots import stepped_field

    return list(inspect.signature(stepped_field).parameters["heights_mm"].default)


# ----------------------------------------------------------------- the corpus
def build_corpus(root: Path, base: Path, *, seed: int = 0, tele: Path | None = None,
                 system: dict | None = None, camera: dict | None = None,
                 correspondences: dict | None = None, full: bool = True) -> list[Case]:
    """Write every case's files under ``root`` and return the cases.

    Parameters
    ----------
    base : Path
        A perspective dataset folder to mutate (the bench: a simulated one;
        CI: :func:`make_base_dataset`).
    tele : Path, optional
        A telecentric dataset (system.json and telecentric cases).
    system, camera, correspondences : dict, optional
        Good files to mutate (default: written from scratch for ``base``).
    full : bool
        Also the slow cases (signals, simulations, every image mutation).
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    cases: list[Case] = []
    n = [0]

    def new_dir(prefix: str) -> Path:
        n[0] += 1
        d = root / f"{prefix}-{n[0]:04d}"
        d.mkdir(parents=True)
        return d

    base_man = _manifest(base)
    cal0 = next(im["path"] for im in base_man["images"] if im.get("role", "calibration") == "calibration")

    # ---- manifests: every bad value at every key, deletions, structure
    keys = [("kind",), ("target",), ("camera",), ("camera", "pixel_pitch_um"), ("camera", "image_size"),
            ("camera", "image_size", 0), ("images",), ("images", 0), ("images", 0, "path"), ("images", 0, "role"),
            ("images", 0, "stage_xy_mm"), ("images", 0, "stage_xy_mm", 0), ("images", 0, "target"),
            ("allow_outside",), ("evaluation_field_sd_um",)]
    #: (key, value) pairs where a success is honest (the value is valid, or the key unused by calibrate)
    benign = {("camera", "pixel_pitch_um"): {"huge-float", "null"}, ("images", 0, "role"): {"null"}, ("evaluation_field_sd_um",): set(BAD_VALUES),
              ("images", 0, "target"): {"null"}, ("images", 0, "stage_xy_mm"): {"null"},
              ("camera", "image_size"): {"null"}, ("camera",): {"null", "empty-object"},
              ("allow_outside",): {"bool-true", "bool-false"}}
    for key in keys:
        for vname, value in BAD_VALUES.items():
            if key == ("evaluation_field_sd_um",) and vname not in ("nan", "str-number", "deep", "bigint"):
                continue
            ds = _clone(base, new_dir("manifest"))
            m = copy.deepcopy(base_man)
            _set(m, key, copy.deepcopy(value))
            (ds / "dataset.json").write_text(dumps(m))
            ok = vname in benign.get(key, set())
            if key == ("images", 0, "stage_xy_mm", 0) and vname in ("negative", "zero"):
                ok = True  # a valid stage position (only wrong when the stage moves are used)
            out = str(ds / "out" / "camera.json")
            cases.append(Case("manifest", f"{_label(key)}={vname}", ["calibrate", str(ds), "--out", out],
                              expect=(0, 2) if ok else (2,), outputs=[out], protect=[str(ds / "dataset.json")],
                              fast=not ok))
        if key != ("images", 0) and len(key) > 1 or key in (("target",), ("camera",), ("allow_outside",)):
            ds = _clone(base, new_dir("manifest"))
            m = copy.deepcopy(base_man)
            _set(m, key, ...)
            (ds / "dataset.json").write_text(dumps(m))
            optional = key in (("target",), ("camera",), ("camera", "pixel_pitch_um"), ("camera", "image_size"),
                               ("images", 0, "role"), ("images", 0, "stage_xy_mm"), ("images", 0, "target"),
                               ("allow_outside",), ("evaluation_field_sd_um",))
            out = str(ds / "out" / "camera.json")
            cases.append(Case("manifest", f"{_label(key)} deleted", ["calibrate", str(ds), "--out", out],
                              expect=(0, 2) if optional else (2,), outputs=[out], fast=not optional))
    structural = {
        "empty file": "", "whitespace": "  \n", "not JSON": "kind: perspective", "truncated": json.dumps(base_man)[:40],
        "top-level list": "[]", "top-level string": '"dataset"', "top-level number": "42", "null": "null",
        "deep nesting": "[" * 100000 + "]" * 100000, "deep object": '{"a":' * 50000 + "1" + "}" * 50000,
        "bigint": "1" * 5000, "BOM": "\ufeff" + json.dumps(base_man), "NaN kind": '{"kind": NaN, "images": []}',
        "binary": "\x00\x01\x02\xff", "duplicate images": json.dumps({**base_man, "images": base_man["images"] * 2}),
        "image missing": json.dumps({**base_man, "images": base_man["images"] + [{"path": "nope.png"}]}),
        "wrong kind roles": json.dumps({**base_man, "kind": "telecentric"}),
        "image_size contradicts": json.dumps({**base_man, "camera": {"image_size": [4096, 3000]}}),
        "image_size zero": json.dumps({**base_man, "camera": {"image_size": [0, 0]}}),
        "stage booleans": json.dumps({**base_man, "images": [{**im, "stage_xy_mm": [True, False]}
                                                             for im in base_man["images"]]}),
        "outside absolute": json.dumps({**base_man, "images": [{"path": str((base / cal0).resolve())}]}),
        "outside dotdot": json.dumps({**base_man, "images": [{"path": f"../{base.name}/{cal0}"}]}),
        "too many images": json.dumps({**base_man, "images": [{"path": f"i{i}.png"} for i in range(100001)]}),
    }
    for name, text in structural.items():
        ds = _clone(base, new_dir("manifest"))
        (ds / "dataset.json").write_text(text, encoding="utf-8", errors="surrogateescape")
        out = str(ds / "out" / "camera.json")
        cases.append(Case("manifest", f"structure: {name}", ["calibrate", str(ds), "--out", out], outputs=[out]))
    # a target file whose heights contradict the images (x 5 and / 5): the calibration must not succeed
    if base_man.get("simulated") and not isinstance(base_man.get("target"), dict):
        for name, factor in (("x 5", 5.0), ("/ 5", 0.2)):
            ds = _clone(base, new_dir("manifest"))
            heights = [factor * h for h in _stepped_heights()]
            (ds / "target.json").write_text(json.dumps({"target": "stepped-field", "params": {"heights_mm": heights}}))
            (ds / "dataset.json").write_text(json.dumps({**base_man, "target": "target.json"}))
            out = str(ds / "out" / "camera.json")
            cases.append(Case("manifest", f"target heights {name} (must not succeed)",
                              ["calibrate", str(ds), "--out", out], outputs=[out], fast=False))
    # a symlink that points out of the folder; a sparse 300 MB manifest
    ds = _clone(base, new_dir("manifest"))
    os.unlink(ds / cal0)
    os.symlink((base / cal0).resolve(), ds / cal0)
    cases.append(Case("manifest", "image symlink pointing outside", ["detect", str(ds), "--json"]))
    ds = _clone(base, new_dir("manifest"))
    with open(ds / "dataset.json", "r+b") as fh:
        fh.truncate(300 << 20)
    cases.append(Case("manifest", "sparse 300 MB manifest", ["detect", str(ds), "--json"]))
    ds = _clone(base, new_dir("manifest"))
    (ds / "dataset.json").unlink()
    os.mkfifo(ds / "dataset.json")
    cases.append(Case("manifest", "manifest is a FIFO", ["detect", str(ds), "--json"]))

    # ---- images: broken and exotic bytes in place of the first calibration image
    good = (base / cal0).read_bytes()
    image_cases: dict[str, tuple[bytes | None, tuple[int, ...]]] = {
        "empty": (b"", (2,)), "text": (b"hello, not an image\n", (2,)),
        "png signature only": (b"\x89PNG\r\n\x1a\n", (2,)),
        "claims 100000x100000": (png_claiming(100000, 100000), (2,)),
        "claims 70000x10": (png_claiming(70000, 10), (2,)),
        "claims 0x0": (png_claiming(0, 0), (2,)),
        "claims 1x1 of garbage": (png_claiming(1, 1, b"\xff" * 3), (2,)),
        "1x1 black": (png_bytes(np.zeros((1, 1), np.uint8)), (2,)),
        "4x4 white": (png_bytes(np.full((4, 4), 255, np.uint8)), (2,)),
    }
    if full:
        image_cases["bomb 20000x20000"] = (png_bomb(20000), (2,))
    for k in range(8 if full else 3):
        cut = int(rng.integers(9, max(10, len(good) - 1)))
        image_cases[f"truncated at {cut}"] = (good[:cut], (2,))
        b = bytearray(good)
        for _ in range(int(rng.integers(1, 50))):
            b[int(rng.integers(33, len(b)))] = int(rng.integers(0, 256))
        image_cases[f"bytes flipped #{k}"] = (bytes(b), (0, 2))
        image_cases[f"random bytes #{k}"] = (rng.integers(0, 256, int(rng.integers(10, 5000)), dtype=np.uint8).tobytes(), (2,))
        image_cases[f"png header + random #{k}"] = (good[:33] + rng.integers(0, 256, 2000, dtype=np.uint8).tobytes(), (2,))
    for name, (data, expect) in image_cases.items():
        ds = _clone(base, new_dir("image"))
        os.unlink(ds / cal0)
        (ds / cal0).write_bytes(data)
        cases.append(Case("image", name, ["detect", str(ds), "--json"], expect=expect, fast=True))
    special = new_dir("image")
    for name in ("folder", "fifo", "sparse 8 GiB", "symlink loop", "dangling symlink", "wrong suffix", "no suffix"):
        ds = _clone(base, special / name.replace(" ", "_"))
        p = ds / cal0
        os.unlink(p)
        if name == "folder":
            p.mkdir()
        elif name == "fifo":
            os.mkfifo(p)
        elif name == "sparse 8 GiB":
            with open(p, "wb") as fh:
                fh.truncate(8 << 30)
        elif name == "symlink loop":
            os.symlink(p.name, p)
        elif name == "dangling symlink":
            os.symlink("nowhere.png", p)
        else:
            q = ds / ("cal.gif" if name == "wrong suffix" else "cal")
            q.write_bytes(good)
            m = _manifest(ds)
            m["images"][0]["path"] = q.name
            (ds / "dataset.json").write_text(json.dumps(m))
        cases.append(Case("image", name, ["detect", str(ds), "--json"]))

    # ---- target files
    tdir = new_dir("target")
    img = str(base / cal0)
    tkeys = [("params", "pitch_mm"), ("params", "heights_mm"), ("params", "heights_mm", 0), ("params", "i_range"),
             ("params", "dot_diameter_mm"), ("target",), ("params",)]
    for key in tkeys:
        for vname, value in BAD_VALUES.items():
            t = _target_file()
            _set(t, key, copy.deepcopy(value))
            p = tdir / f"t{len(cases)}.json"
            p.write_text(dumps(t))
            ok_t = (key == ("params",) and vname in ("null", "empty-object")) or (
                key[:2] == ("params", "heights_mm") and vname in ("list3", "negative", "zero"))  # valid heights
            cases.append(Case("target", f"{_label(key)}={vname}", ["detect", img, "--target", str(p), "--json"],
                              expect=(0, 2) if ok_t else (2,)))
    for key in (("markers", 0, "xyz_mm"), ("markers", 0, "id"), ("markers", 0, "diameter_mm"),
                ("markers", 0, "kind"), ("markers", 0, "lattice"), ("markers",)):
        for vname in ("str-number", "bool-true", "nan", "inf", "bigint", "inhomogeneous", "empty-list", "null",
                      "negative", "list3"):
            t = _marker_list()
            _set(t, key, copy.deepcopy(BAD_VALUES[vname]))
            p = tdir / f"t{len(cases)}.json"
            p.write_text(dumps(t))
            benign_t = (key == ("markers", 0, "id") and vname == "negative") or (
                key == ("markers", 0, "xyz_mm") and vname == "list3")
            cases.append(Case("target", f"{_label(key)}={vname}", ["detect", img, "--target", str(p), "--json"],
                              expect=(0, 2) if benign_t else (2,)))
    for name, t in {"huge lattice": {"target": "stepped-field", "params": {"i_range": [-100000, 100000],
                                                                            "j_range": [-100000, 100000]}},
                    "huge chessboard": {"target": "chessboard", "params": {"cols": 100000, "rows": 100000}},
                    "huge glass field": {"target": "glass-field", "params": {"counts": [100000, 10, 10]}},
                    "huge circle grid": {"target": "circle-grid", "params": {"rows": 100000, "cols": 100000,
                                                                              "diameter": 1.0, "spacing": 2.0}},
                    "duplicate ids": {"markers": _marker_list()["markers"] * 2},
                    "unknown generator": {"target": "moon"}, "range reversed": {"target": "stepped-field",
                                                                                  "params": {"i_range": [5, -5]}},
                    "boofcv broken": {"boofcv.alg.fiducial.calib.ConfigCalibrationTarget": {"type": "CIRCLE_GRID",
                                                                                             "grid": {"numRows": "x"}}}}.items():
        p = tdir / f"t{len(cases)}.json"
        p.write_text(json.dumps(t))
        cases.append(Case("target", name, ["detect", img, "--target", str(p), "--json"]))
    for spec in ("chessboard:100000x100000:1", "chessboard:0x5:1", "chessboard:axb:1", "chessboard:5x5:-1",
                 "chessboard:5x5:nan"):
        cases.append(Case("target", spec, ["detect", img, "--target", spec, "--json"]))
    p = tdir / "deep.yaml"
    p.write_text("a: " + "[" * 5000 + "]" * 5000 + "\n")
    cases.append(Case("target", "deep YAML", ["detect", img, "--target", str(p), "--json"]))

    # ---- camera.json for evaluate
    cam = camera or _camera_for(base)
    cdir = new_dir("camera")
    rkey, ckey = ("R_cam_world", "C_world") if "R_cam_world" in (cam.get("poses") or [{}])[0] else ("R", "C")
    ckeys = [("K",), ("K", 0, 0), ("K", 1), ("image_size",), ("image_size", 0), ("distortion",), ("distortion", "k"),
             ("distortion", "k", 0), ("distortion", "t"), ("poses",), ("poses", 0, rkey), ("poses", 0, ckey, 2),
             ("covariance", "matrix"), ("model",), ("version",)]
    for key in ckeys:
        for vname, value in BAD_VALUES.items():
            c = copy.deepcopy(cam)
            _set(c, key, copy.deepcopy(value))
            p = cdir / f"c{len(cases)}.json"
            p.write_text(dumps(c))
            ok_c = (key == ("distortion",) and vname == "empty-object") or (
                key == ("distortion", "k") and vname == "empty-list") or (
                key == ("distortion", "k", 0) and vname == "zero")  # no distortion is a valid model
            cases.append(Case("camera", f"{_label(key)}={vname}", ["evaluate", str(base), "--camera", str(p), "--json"],
                              expect=(0, 2) if ok_c else (2,)))
    for name, mut in {"other image size": lambda c: c.update(image_size=[c["image_size"][0] * 2, c["image_size"][1]]),
                      "covariance 3x2": lambda c: c.update(covariance={"names": ["a", "b", "c"],
                                                                       "matrix": [[1, 0], [0, 1], [0, 0]]}),
                      "K negative": lambda c: c["K"][0].__setitem__(0, -100.0),
                      "telecentric model": lambda c: c.update(model="telecentric")}.items():
        c = copy.deepcopy(cam)
        mut(c)
        p = cdir / f"c{len(cases)}.json"
        p.write_text(json.dumps(c))
        cases.append(Case("camera", name, ["evaluate", str(base), "--camera", str(p), "--json"]))

    # ---- correspondences for calibrate
    corr = correspondences or _correspondences_for(base)
    kdir = new_dir("correspondences")
    kkeys = [("images",), ("images", 0, "points"), ("images", 0, "points", 0, "u"), ("images", 0, "points", 0, "id"),
             ("images", 0, "points", 0, "Z"), ("images", 0, "path")]
    for key in kkeys:
        for vname in ("str-number", "bool-true", "nan", "inf", "null", "bigint", "deep", "inhomogeneous",
                      "empty-object", "long-string"):
            k = copy.deepcopy(corr)
            _set(k, key, copy.deepcopy(BAD_VALUES[vname]))
            p = kdir / f"k{len(cases)}.json"
            p.write_text(dumps(k))
            out = str(kdir / f"out{len(cases)}.json")
            cases.append(Case("correspondences", f"{_label(key)}={vname}",
                              ["calibrate", str(base), "--correspondences", str(p), "--out", out],
                              outputs=[out], protect=[str(p)]))

    # ---- system.json for telecentric measure
    if tele is not None and system is not None:
        sdir = new_dir("system")
        skeys = [("cameras",), ("cameras", "1", "alpha"), ("cameras", "1", "R"), ("rotation", "R_c2_c1"),
                 ("jacobians",), ("model",)]
        for key in skeys:
            for vname in ("str-number", "bool-true", "nan", "null", "negative", "inhomogeneous", "empty-object"):
                s = copy.deepcopy(system)
                _set(s, key, copy.deepcopy(BAD_VALUES[vname]))
                p = sdir / f"s{len(cases)}.json"
                p.write_text(dumps(s))
                benign_s = key == ("cameras", "1", "alpha") and False
                cases.append(Case("system", f"{_label(key)}={vname}",
                                  ["telecentric", "measure", str(tele), "--system", str(p), "--json"],
                                  expect=(0, 2) if benign_s else (2,), fast=False))

    # ---- outputs: data loss and special files
    odir = new_dir("outputs")
    ds = _clone(base, odir / "ds", copy_images=True)
    prot = [str(ds / "dataset.json")] + [str(ds / im["path"]) for im in base_man["images"]]
    existing = odir / "existing.json"
    existing.write_text('{"mine": 1}\n')
    cfile = odir / "c.json"
    cfile.write_text(json.dumps(corr))
    fifo = odir / "fifo"
    os.mkfifo(fifo)
    results = odir / "res"
    results.mkdir()
    (results / "results.json").write_text(json.dumps({"microcal_results": 1, "title": "x", "steps": []}))
    long = odir / ("n" * 300 + ".json")
    outs = {
        "calibrate --out dataset.json": ["calibrate", str(ds), "--out", str(ds / "dataset.json")],
        "calibrate --out an image": ["calibrate", str(ds), "--out", str(ds / cal0)],
        "calibrate --opencv-yaml dataset.json": ["calibrate", str(ds), "--out", str(odir / "o1.json"),
                                                 "--opencv-yaml", str(ds / "dataset.json")],
        "calibrate --out = --opencv-yaml": ["calibrate", str(ds), "--out", str(odir / "o2.json"),
                                            "--opencv-yaml", str(odir / "o2.json")],
        "calibrate --correspondences c --out c": ["calibrate", str(ds), "--correspondences", str(cfile),
                                                  "--out", str(cfile)],
        "calibrate --out existing": ["calibrate", str(ds), "--out", str(existing)],
        "calibrate --out FIFO": ["calibrate", str(ds), "--out", str(fifo)],
        "calibrate --out /dev/null": ["calibrate", str(ds), "--out", "/dev/null"],
        "calibrate --out folder": ["calibrate", str(ds), "--out", str(odir)],
        "calibrate --out long name": ["calibrate", str(ds), "--out", str(long)],
        "correspond --out dataset.json": ["correspond", str(ds), "--out", str(ds / "dataset.json")],
        "detect --out dataset.json": ["detect", str(ds), "--out", str(ds / "dataset.json")],
        "detect --out an image": ["detect", str(ds), "--out", str(ds / cal0)],
        "detect --overlay the dataset": ["detect", str(ds), "--overlay", str(ds)],
        "detect --overlay . inside": ["detect", ".", "--overlay", "."],
        "detect --out existing": ["detect", str(ds), "--out", str(existing)],
        "simulate into a dataset": ["simulate", "perspective", "--quick", "--out", str(ds)],
        "simulate telecentric into a dataset": ["simulate", "telecentric", "--quick", "--out", str(ds)],
        "report --out results.json": ["report", str(results), "--out", str(results / "results.json")],
        "report --out existing": ["report", str(results), "--out", str(existing)],
        "study into results": ["study", "--out", str(results), "--quick"],
        "demo into a dataset": ["demo", "--quick", "--out", str(ds)],
        "telecentric calibrate --out dataset.json": ["telecentric", "calibrate", str(ds), "--out",
                                                     str(ds / "dataset.json")],
    }
    for name, argv in outs.items():
        cases.append(Case("outputs", name, argv, protect=prot + [str(existing), str(cfile), str(results / "results.json")],
                          cwd=str(ds) if "inside" in name else None))

    # ---- options
    sim_out = str(odir / "sim-never")
    opts = {
        "--zhang-views 100000": ["simulate", "perspective", "--zhang-views", "100000", "--out", sim_out],
        "--zhang-views -1": ["simulate", "perspective", "--zhang-views", "-1", "--out", sim_out],
        "--grid 1000x1000": ["simulate", "perspective", "--grid", "1000x1000", "--out", sim_out],
        "--grid 0x3": ["simulate", "perspective", "--grid", "0x3", "--out", sim_out],
        "--grid abc": ["simulate", "perspective", "--grid", "abc", "--out", sim_out],
        "--preset bogus": ["simulate", "perspective", "--preset", "bogus", "--quick", "--out", sim_out],
        "--limit unknown": ["--limit", "foo=1", "info"],
        "--limit negative": ["--limit", "max_markers=-1", "info"],
        "--limit text": ["--limit", "max_markers=abc", "info"],
        "--limit max_image_pixels=10": ["--limit", "max_image_pixels=10", "detect", str(base), "--json"],
        "--limit max_markers=10": ["--limit", "max_markers=10", "detect", img, "--target", str(tdir / "t0.json")],
        "--limit max_json_bytes=10": ["--limit", "max_json_bytes=10", "detect", str(base), "--json"],
        "--method bogus": ["calibrate", str(base), "--method", "bogus", "--out", str(odir / "m.json")],
        "--lens bogus": ["calibrate", str(base), "--lens", "bogus", "--out", str(odir / "m.json")],
        "--field-sd-um -1": ["calibrate", str(base), "--field-sd-um", "-1", "--out", str(odir / "m.json")],
        "detect --method bad": ["detect", str(base), "--method", "bad"],
        "study --workers 0": ["study", "--out", str(odir / "st"), "--workers", "0"],
        "study --seeds 0": ["study", "--out", str(odir / "st"), "--seeds", "0"],
        "study --scheduler not-an-address": ["study", "--out", str(odir / "st"), "--scheduler", "not an address"],
        "study --methods bogus": ["study", "--out", str(odir / "st"), "--methods", "bogus"],
        "study --presets bogus": ["study", "--out", str(odir / "st"), "--presets", "bogus"],
        "evaluate --camera missing": ["evaluate", str(base), "--camera", str(odir / "missing.json")],
        "evaluate --camera a folder": ["evaluate", str(base), "--camera", str(odir)],
        "calibrate a missing folder": ["calibrate", str(odir / "missing"), "--out", str(odir / "m.json")],
        "calibrate a file": ["calibrate", str(existing), "--out", str(odir / "m.json")],
        "calibrate a long path": ["calibrate", str(odir / ("d" * 300)), "--out", str(odir / "m.json")],
        "detect no such image": ["detect", str(odir / "nope.png"), "--target", "stepped-field"],
        "telecentric dof on perspective": ["telecentric", "dof", str(base), "--json"],
        "unknown command": ["frobnicate"],
        "unknown option": ["calibrate", "--frobnicate"],
    }
    for k, (name, argv) in enumerate(opts.items()):
        # each case its own output names: a case running beside it must not look like its partial output
        own = {sim_out: f"{sim_out}-{k}", str(odir / "m.json"): str(odir / f"m-{k}.json"),
               str(odir / "st"): str(odir / f"st-{k}")}
        argv = [own.get(a, a) for a in argv]
        cases.append(Case("options", name, argv, outputs=[own[sim_out], own[str(odir / "m.json")]],
                          protect=[str(existing)]))

    # ---- chessboard searches that cv2.checkChessboard does not screen out (slow: the search is bounded by
    # the limit chessboard_timeout_s, 30 s by default)
    ev0 = next((im["path"] for im in base_man["images"] if im.get("role") == "evaluation"), None)
    if full and ev0 is not None and base_man.get("simulated"):
        import cv2

        cdir = new_dir("chessboard")
        glass = cv2.imread(str(base / ev0), cv2.IMREAD_GRAYSCALE)
        tiled = np.tile(glass, (2, 2))  # a dot texture that passes cv2.checkChessboard
        cv2.imwrite(str(cdir / "tiled_glass.png"), tiled)
        noise = np.random.default_rng(seed).integers(0, 256, glass.shape, dtype=np.uint8)
        cv2.imwrite(str(cdir / "noise.png"), noise)
        board = "chessboard:15x15:0.6"
        for name, path in (("tiled glass field", cdir / "tiled_glass.png"), ("noise", cdir / "noise.png"),
                           ("stepped field", base / cal0)):
            cases.append(Case("chessboard", f"detect {name} as a 15x15 chessboard",
                              ["detect", str(path), "--target", board, "--json"], fast=False))
        ds = _clone(base, new_dir("chessboard"))
        (ds / "dataset.json").write_text(json.dumps({**base_man, "target": board}))
        out = str(ds / "camera.json")
        # the screen skips them (named as not used); the real chessboard images still calibrate: 0 is honest
        cases.append(Case("chessboard", "calibrate --method zhang: stepped-field images labelled as a chessboard",
                          ["calibrate", str(ds), "--method", "zhang", "--out", out], expect=(0, 2), outputs=[out],
                          fast=False))
        ds = _clone(base, new_dir("chessboard"))
        z0 = next((im["path"] for im in base_man["images"] if im.get("role") == "zhang"), None)
        if z0 is not None:  # one chessboard image replaced by a dot texture of its size that passes the screen
            os.unlink(ds / z0)
            half = cv2.resize(glass, (glass.shape[1] // 2, glass.shape[0] // 2), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(ds / z0), np.tile(half, (2, 2)))
            out = str(ds / "camera.json")
            cases.append(Case("chessboard", "calibrate --method zhang: a chessboard image replaced by a dot texture",
                              ["calibrate", str(ds), "--method", "zhang", "--out", out], outputs=[out], fast=False))

    # ---- signals (slow: subprocesses only)
    if full:
        for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
            for delay in (0.3, 1.0, 2.0, 3.0, 5.0):
                sdir = new_dir("signal")
                out = str(sdir / "sim")
                cases.append(Case("signals", f"simulate {signal.Signals(sig).name} at {delay} s",
                                  ["simulate", "perspective", "--quick", "--out", out], expect=(code, 0),
                                  outputs=[out], signal=(int(sig), delay), fast=False))
            for delay in (1.0, 2.0):
                sdir = new_dir("signal")
                out = str(sdir / "camera.json")
                cases.append(Case("signals", f"calibrate {signal.Signals(sig).name} at {delay} s",
                                  ["calibrate", str(base), "--out", out], expect=(code, 0, 2), outputs=[out],
                                  signal=(int(sig), delay), fast=False))
            for delay in (2.0, 4.0, 6.0, 9.0):  # before, while and after its LocalCluster starts
                sdir = new_dir("signal")
                cases.append(Case("signals", f"study {signal.Signals(sig).name} at {delay:g} s",
                                  ["study", "--out", str(sdir / "st"), "--quick", "--methods", "sc", "--workers", "2"],
                                  expect=(code, 0), outputs=[str(sdir / "st" / "results.json")],
                                  signal=(int(sig), delay), fast=False))
            sdir = new_dir("signal")
            cases.append(Case("signals", f"demo {signal.Signals(sig).name} at 8 s",
                              ["demo", "--quick", "--out", str(sdir / "demo")], expect=(code, 0),
                              outputs=[str(sdir / "demo")], signal=(int(sig), 8.0), fast=False))
    # ---- microcal inspect: a small simulated board, broken one input at a time
    from inspect_corpus import inspect_cases

    cases += inspect_cases(root / "inspect", Case, BAD_VALUES, _label, _set, full=full)
    return cases
