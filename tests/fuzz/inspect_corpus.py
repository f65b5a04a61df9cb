"""The fuzz corpus's ``inspect`` part: a small simulated board (a 2 x 1 pair of
512 x 512 crops, three deposits) and its program, manifest, images, camera
and options broken one at a time (:func:`inspect_cases`, called by
``corpus.build_corpus``).  Input that must be refused expects exit 2; a
program a spreadsheet writes (byte-order mark, CRLF, spaces after the
commas, extra columns) must be read (exit 0)."""

from __future__ import annotations

import copy
import json
import shutil
import signal
from pathlib import Path

import numpy as np

__all__ = ["inspect_cases", "make_board_dataset"]


def make_board_dataset(folder: Path) -> tuple[Path, Path]:
    """The board dataset and a camera.json of its true camera (the
    simulator's; one ray per pixel, ~1 s)."""
    from microcal.simulate.board import simulate_board

    folder = Path(folder)
    d = folder / "board"
    if not (d / "dataset.json").is_file():
        simulate_board(d, grid=(2, 1), image_size=(512, 512), step_mm=3.1, seed=3, volumes_nl=(5.0, 20.0),
                       defect_rate=0.0, supersample=1)
    tr = json.loads((d / "truth.json").read_text())
    c = tr["images"][0]["camera"]
    cam = folder / "camera.json"
    cam.write_text(json.dumps({"model": "pinhole", "version": 1, "image_size": c["image_size"], "K": c["K"],
                               "distortion": c["distortion"], "poses": [{"path": "true", "R": c["R"], "C": c["C"]}]}))
    return d, cam


def _clone(base: Path, dest: Path) -> Path:
    shutil.copytree(base, dest, ignore=shutil.ignore_patterns("truth*"))
    return dest


def inspect_cases(root: Path, Case, bad_values: dict, label, set_key, full: bool = True) -> list:
    """Every case's files under ``root``, and the cases (``Case``,
    ``bad_values``, ``label`` and ``set_key`` are the corpus's own)."""
    import cv2

    root = Path(root)
    base, cam = make_board_dataset(root)
    cases, n = [], [0]

    def case(name, d, *extra, camera=cam, expect=(2,), fast=True, sig=None):
        n[0] += 1
        out = str(root / f"out-{n[0]:04d}")
        cases.append(Case("inspect", name, ["inspect", str(d), "--camera", str(camera), "--out", out, *extra],
                          expect=expect, outputs=[out], protect=[str(Path(d) / "dataset.json")], fast=fast,
                          signal=sig))

    def clone(tag):
        n[0] += 1
        return _clone(base, root / f"{tag}-{n[0]:04d}")

    # ---- the program as CSV text
    good = (base / "deposits.csv").read_text()
    head, *rows = good.strip().splitlines()
    first = rows[0].split(",")
    texts = {"empty": "", "header only": head + "\n", "a column missing": "id,x_mm,y_mm,volume_nl\n1,0,0,5\n",
             "NaN position": head + "\n1,nan,0,5,330\n", "inf position": head + "\n1,0,inf,5,330\n",
             "negative volume": head + "\n" + ",".join(first[:3] + ["-5", first[4]]) + "\n",
             "zero diameter": head + "\n" + ",".join(first[:4] + ["0"]) + "\n",
             "text for a number": head + "\n1,abc,0,5,330\n", "an id twice": head + "\n" + rows[0] + "\n" + rows[0] + "\n",
             "one deposit listed twice": head + "\n" + rows[0] + "\n99," + ",".join(first[1:]) + "\n",
             "semicolons": good.replace(",", ";"), "binary": "\x00\x01garbage\xff",
             "positions in um": head + "\n" + "\n".join(",".join([r.split(",")[0]] + [str(1000 * float(v)) for v in
                                                                   r.split(",")[1:3]] + r.split(",")[3:]) for r in rows)}
    for name, text in texts.items():
        d = clone("program")
        (d / "deposits.csv").write_text(text, encoding="utf-8")
        case(f"program CSV: {name}", d)
    benign = {"byte-order mark": "\ufeff" + good, "CRLF": good.replace("\n", "\r\n"),
              "spaces after the commas": good.replace(",", ", "),
              "an extra column": "\n".join([head + ",note"] + [r + ",x" for r in rows]) + "\n"}
    for name, text in benign.items():
        d = clone("program")
        (d / "deposits.csv").write_text(text, encoding="utf-8")
        case(f"program CSV: {name} (read)", d, expect=(0,), fast=False)
    # ---- the program as JSON: every bad value at every key
    prog = {"deposits": [dict(zip(head.split(","), [int(r.split(",")[0])] + [float(v) for v in r.split(",")[1:]]))
                         for r in rows], "board_origin_mm": [0.0, 0.0]}
    benign_json = {("deposits", 0, "id"): {"zero", "negative"}, ("deposits", 0, "x_mm"): {"zero", "negative"},
                   ("deposits", 0, "y_mm"): {"zero", "negative"}, ("board_origin_mm", 0): {"zero", "negative"}}
    def every_bad_value(doc, keys, benign, name, tag, file, *extra):
        # each bad value at each key of the JSON ``doc``, written as ``file``
        # of a clone (a success is honest where ``benign`` says so)
        for key in keys:
            for vname, value in bad_values.items():
                d = clone(tag)
                m = copy.deepcopy(doc)
                set_key(m, key, copy.deepcopy(value))
                (d / file).write_text(json.dumps(m, allow_nan=True))
                ok = vname in benign.get(key, set())
                case(f"{name} {label(key)}={vname}", d, *[str(d / e) if e == file else e for e in extra],
                     expect=(0, 2) if ok else (2,), fast=not ok)

    every_bad_value(prog, [("deposits",), ("deposits", 0), ("deposits", 0, "id"), ("deposits", 0, "x_mm"),
                           ("deposits", 0, "y_mm"), ("deposits", 0, "volume_nl"), ("deposits", 0, "diameter_um"),
                           ("board_origin_mm",), ("board_origin_mm", 0)], benign_json, "program JSON",
                    "program-json", "deposits.json", "--program", "deposits.json")
    # ---- the manifest's board keys and stage positions
    man = json.loads((base / "dataset.json").read_text())
    # (null: not given; no stage error is a stage's to claim)
    benign_man = {("board", "origin_stage_xy_mm"): {"null"}, ("board", "origin_stage_xy_mm", 0): {"zero", "negative"},
                  ("board", "fiducials"): {"null"}, ("board", "stage_repeat_um"): {"null", "zero"},
                  ("camera", "bit_depth"): {"null"}, ("images", 1, "stage_xy_mm", 1): {"zero"}}
    every_bad_value(man, [("board",), ("board", "program"), ("board", "origin_stage_xy_mm"),
                          ("board", "origin_stage_xy_mm", 0), ("board", "fiducials"), ("board", "stage_repeat_um"),
                          ("camera", "bit_depth"), ("images", 1, "stage_xy_mm"), ("images", 1, "stage_xy_mm", 1)],
                    benign_man, "board manifest", "manifest", "dataset.json")
    for name, mut in {"two images at one stage position":
                      lambda m: m["images"][1].__setitem__("stage_xy_mm", m["images"][0]["stage_xy_mm"]),
                      "one board image": lambda m: m.__setitem__("images", m["images"][:1]),
                      "an image listed twice": lambda m: m["images"].append(dict(m["images"][0])),
                      "the stage read the other way":
                      lambda m: [im.__setitem__("stage_xy_mm", [-v for v in im["stage_xy_mm"]]) for im in m["images"]]
                      }.items():
        d = clone("manifest")
        m = copy.deepcopy(man)
        mut(m)
        (d / "dataset.json").write_text(json.dumps(m))
        case(f"board manifest: {name}", d)
    # ---- the images (each caught before the reconstruction; one of them
    # mirrored top to bottom is not: on this pair along x the rows through
    # the middle of the overlap read alike either way, and it is inspected
    # with every deposit flagged)
    im1 = cv2.imread(str(base / "board_01.png"), cv2.IMREAD_UNCHANGED)
    rng = np.random.default_rng(0)
    for name, img in {"black": np.zeros_like(im1), "white": np.full_like(im1, 255),
                      "noise": rng.integers(0, 256, im1.shape).astype(np.uint8),
                      "rotated 180 deg": np.ascontiguousarray(im1[::-1, ::-1]),
                      "mirrored left to right": np.ascontiguousarray(im1[:, ::-1]),
                      "the other image's copy": cv2.imread(str(base / "board_00.png"), cv2.IMREAD_UNCHANGED),
                      "another size": im1[:500]}.items():
        d = clone("image")
        cv2.imwrite(str(d / "board_01.png"), img)
        case(f"board image: {name}", d)
    d = clone("image")
    (d / "board_01.png").write_bytes((base / "board_01.png").read_bytes()[:3000])
    case("board image: truncated", d)
    # ---- the camera
    c = json.loads(cam.read_text())
    for name, obj in {"of another image size": dict(c, image_size=[1024, 1024]),
                      "of another lens (f / 20)": dict(c, K=[[c["K"][0][0] / 20, 0, 256], [0, c["K"][1][1] / 20, 256],
                                                             [0, 0, 1]]),
                      "telecentric": {"model": "telecentric", "version": 1}, "no poses": {**c, "poses": []}}.items():
        n[0] += 1
        p = root / f"camera-{n[0]:04d}.json"
        p.write_text(json.dumps(obj))
        case(f"camera {name}", base, camera=p)
    # ---- options
    for opt in (["--glare-highpass-um", "shiny"], ["--glare-highpass-um", "-1"], ["--blur-um", "1e9"],
                ["--bit-depth", "7"], ["--tile-mm", "-2"], ["--board-origin", "1"], ["--cell-um", "0"],
                ["--program", str(root / "none.csv")], ["--fiducials", str(base / "deposits.csv"), "--no-fiducials"]):
        case(f"inspect {' '.join(o if not o.startswith('/') else Path(o).name for o in opt)}", base, *opt)
    # ---- a signal mid-run: exit 130 / 143, no output folder left
    if full:
        for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
            for delay in (1.5, 3.0):
                case(f"inspect {signal.Signals(sig).name} at {delay} s", base, expect=(code, 0), fast=False,
                     sig=(int(sig), delay))
    return cases
