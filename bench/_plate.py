"""The two-level plate scenes for bench_detect and bench_correspond: the
simulator's 7-plane datasets (frontal, oblique and steep camera, and a plate
with a different pitch per level) and the truth's fully visible markers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from microcal.simulate.scenes import SCENE_CAMERA, simulate_scene

SCENES = ("plate-frontal", "plate-oblique")
#: printed after SCENES (so the rows above stay comparable with earlier runs):
#: the plate at 45 deg and the plate with a different pitch per level
MORE_SCENES = ("plate-steep", "pitches-frontal", "pitches-oblique")


def dataset(root: Path, scene: str, *, artefacts: bool, seed: int = 3) -> tuple[Path, dict]:
    out = Path(root) / f"{scene}-{'dirty' if artefacts else 'clean'}-{seed}"
    if not (out / "truth.json").is_file():
        simulate_scene(out, scene, seed=seed, artefacts=artefacts)
    return out, json.loads((out / "truth.json").read_text())


def fully_visible(m, margin_px: float = 2.0) -> bool:
    """Outline at least ``margin_px`` inside the image (the blur reaches ~2 px beyond it)."""
    w, h = SCENE_CAMERA["image_size"]
    r = 1.25 * np.sqrt(m["area_px"] / np.pi) + margin_px
    return bool(m["visible"] and r <= m["u"] <= w - 1 - r and r <= m["v"] <= h - 1 - r)
