"""The README's figures come out of the commands next to them: the "Your
own data" walk on the BoofCV hexagonal views, the quick worked example
(seed 3) and, under ``-m slow``, the seed-1 worked example, each compared
with the figures the README prints; the telecentric manifest example of
docs/telecentric.md passes ``microcal init --check``; the docs stand alone."""

import json
import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest

from microcal.cli import main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _section(title: str) -> str:
    i = README.index(f"## {title}")
    j = README.find("\n## ", i + 3)
    return README[i:j if j > 0 else None]


def _commands(block_text: str) -> list[list[str]]:
    """The ``microcal ...`` lines of the first code block of a text (comments cut)."""
    code = block_text.split("```")[1]
    out = []
    for line in code.splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("microcal "):
            out.append(shlex.split(line)[1:])
    return out


def _run(args, capsys):
    assert main(args) == 0, (args, capsys.readouterr().err)
    return capsys.readouterr().err


def test_your_own_data_walk(real_data, tmp_path, monkeypatch, capsys):
    sec = _section("Your own data")
    code = sec.split("```")[1]
    assert "cp -r tests/data/real/boofcv-circle-hexagonal hex" in code
    shutil.copytree(real_data / "boofcv-circle-hexagonal", tmp_path / "hex")
    monkeypatch.chdir(tmp_path)
    err = "".join(_run(a, capsys) for a in _commands(sec))
    printed = sec.split("```")[3]  # the output the README shows
    for line in printed.splitlines():
        line = line.strip()
        if line and line != "...":
            assert line in err, f"README line not printed: {line!r}"
    assert Path("hex/dataset.json").is_file() and Path("hex/camera.cameramodel").is_file()
    import cv2

    fs = cv2.FileStorage("hex/camera.yml", cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    fs.release()
    assert f"fx {K[0, 0]:.3f}" in printed and f"cy {K[1, 2]:.3f}" in printed
    # the mrcal file projects as the calibrated camera does
    from microcal.export import read_model

    cam, back = read_model("hex/camera.json"), read_model("hex/camera.cameramodel")
    rng = np.random.default_rng(0)
    o, dirs = cam.backproject(rng.uniform([10, 10], [630, 470], (40, 2)))
    X = o + dirs * rng.uniform(20, 60, (40, 1))
    assert np.abs(back.project(X) - cam.project(X)).max() < 1e-9


def _table(sec: str) -> dict:
    """``{method: (rms, mean, xy, z)}`` of the worked example's table (None where blank)."""
    rows = {}
    for line in sec.splitlines():
        m = re.match(r"\| `([a-z0-9-]+)( --conic)?` \| ([\d.]+) \| ([\d.]*) \| ([\d.]+) / ([\d.]+) \|", line)
        if m:
            name = m.group(1) + (m.group(2) or "")
            rows[name] = tuple(float(v) if v else None for v in m.group(3, 4, 5, 6))
    return rows


def _evaluate(d, method, capsys, tmp_path):
    args = method.split()
    cam = tmp_path / f"cam_{args[0]}.json"
    _run(["calibrate", str(d), "--method", *args, "--lens", "k1-k2", "--correspondences",
          str(d / "corr.json"), "--out", str(cam)], capsys)
    assert main(["evaluate", str(d), "--camera", str(cam), "--correspondences", str(d / "corr.json"),
                 "--json"]) == 0
    return json.loads(capsys.readouterr().out)["recon_error_um"]


def test_quick_worked_example(tmp_path, capsys):
    sec = _section("The perspective system (H): calibrating a normal-case camera")
    m = re.search(r"`microcal simulate perspective --quick --seed 3 --out q10`\s+gives `mcco` ([\d.]+) um RMS "
                  r"\(mean ([\d.]+)\) and `mc` ([\d.]+) um RMS \(mean ([\d.]+)\)", " ".join(sec.split()))
    assert m, "the README's quick worked example sentence changed"
    q10 = tmp_path / "q10"
    _run(["simulate", "perspective", "--quick", "--seed", "3", "--out", str(q10)], capsys)
    _run(["correspond", str(q10), "--out", str(q10 / "corr.json")], capsys)
    for method, (rms, mean) in (("mcco", m.group(1, 2)), ("mc", m.group(3, 4))):
        e = _evaluate(q10, method, capsys, tmp_path)
        assert f"{e['rms']:.3f}" == rms and f"{e['mean']:.3f}" == mean, (method, e)


@pytest.mark.slow
def test_seed1_worked_example(tmp_path, monkeypatch, capsys):
    sec = _section("The perspective system (H): calibrating a normal-case camera")
    cmds = _commands(sec[sec.index("**Worked example**"):])
    assert cmds[0][:2] == ["simulate", "perspective"] and "--seed" in cmds[0]
    monkeypatch.chdir(tmp_path)
    for a in cmds:  # the README's commands as printed
        _run(a, capsys)
    table = _table(sec)
    assert set(table) == {"mcco", "mc", "sc", "zhang", "mcco-joint --conic"}
    d = tmp_path / "sim10"
    _run(["correspond", str(d), "--out", str(d / "corr.json")], capsys)
    for method, (rms, mean, xy, z) in table.items():
        e = _evaluate(d, method, capsys, tmp_path)
        got = (e["rms"], e["mean"], e["xy"], e["z"])
        for want, have in zip((rms, mean, xy, z), got):
            if want is not None:
                assert abs(have - want) < 0.0006, (method, got, (rms, mean, xy, z))


def test_telecentric_manifest_example_passes_init_check(tmp_path, capsys):
    from microcal.io import write_image
    from microcal.pipeline.init import check_dataset

    doc = (ROOT / "docs" / "telecentric.md").read_text(encoding="utf-8")
    sec = doc[doc.index("## A full manifest"):]
    m = json.loads(sec.split("```json")[1].split("```")[0])
    for im in m["images"]:
        write_image(tmp_path / im["path"], np.zeros(m["camera"]["image_size"][::-1], np.uint8))
    (tmp_path / "dataset.json").write_text(json.dumps(m))
    rep = check_dataset(tmp_path)
    assert rep["ok"], rep["problems"]
    assert {r["role"] for r in rep["images"]} == {"focus-sweep", "offset-sweep", "intrinsics", "two-ball", "measure"}


def test_docs_stand_alone():
    """No docs page, docstring or message points at files a user does not have."""
    bad = re.compile(r"DESIGN\.md|STYLE\.md|papers/|\.\./shared|/work/|[Ii]ssue \d+|issue #\d+")
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "src").rglob("*.py"))]
    hits = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}" for p in files
            for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if bad.search(line)]
    assert not hits, "\n".join(hits)


def test_every_real_data_path_honours_the_override():
    """Tests and benches that read the real photographs take MICROCAL_REAL_DATA."""
    files = [p for p in [*(ROOT / "tests").rglob("*.py"), *(ROOT / "bench").glob("*.py")]
             if p.name != "test_readme.py"]
    for p in files:
        text = p.read_text(encoding="utf-8")
        for line in text.splitlines():
            if re.search(r"^\s*REAL\s*=", line):
                assert "MICROCAL_REAL_DATA" in line, f"{p.relative_to(ROOT)}: {line.strip()}"
        assert "shared/data/real" not in text and '"shared"' not in text, p


def test_slow_marker_is_true():
    """`python -m pytest -m slow`, as the README says, selects at least one test."""
    assert "python -m pytest -m slow" in README
    marked = [p for p in (ROOT / "tests").rglob("test_*.py") if "@pytest.mark.slow" in p.read_text(encoding="utf-8")]
    assert marked
