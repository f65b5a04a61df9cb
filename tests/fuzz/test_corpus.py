"""The fast part of the fuzz corpus, in-process: every case must end in a clean
exit (no traceback, no internal error), leave its inputs unchanged and no
partial output; ``bench/bench_fuzz.py`` runs the whole corpus in subprocesses."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from corpus import build_corpus, make_base_dataset  # noqa: E402
from _run import judge, snapshot  # noqa: E402


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    base = make_base_dataset(root / "base")
    return [c for c in build_corpus(root / "cases", base, seed=1, full=False) if c.fast]


def _ci_part(cases):
    """Every output, option and inspect case, and a seeded third of the others (CI time)."""
    import random

    pick = random.Random(7)
    return [c for c in cases if c.category in ("outputs", "options", "inspect") or pick.random() < 0.33]


def test_corpus_is_large(corpus):
    assert len(corpus) >= 500
    assert {c.category for c in corpus} >= {"manifest", "image", "target", "camera", "correspondences",
                                             "outputs", "options", "inspect"}


def test_fast_corpus_in_process(corpus, capsys, monkeypatch):
    import os

    from microcal.cli import main

    bad = []
    t0 = time.perf_counter()
    part = _ci_part(corpus)
    assert len(part) >= 300
    for case in part:
        before = snapshot(case)
        existed = {p for p in case.outputs if os.path.lexists(p)}
        if case.cwd:
            monkeypatch.chdir(case.cwd)
        code = main(list(case.argv))
        monkeypatch.undo()
        err = capsys.readouterr().err
        res = judge(case, code, err, before, existed_before=existed)
        if res["problems"] or code not in case.expect:
            bad.append((case.category, case.name, code, res["problems"], res["stderr"]))
    assert not bad, f"{len(bad)} of {len(part)} cases went wrong, e.g. {bad[:5]}"
