"""Running a corpus case and judging its outcome (shared by the CI test and bench/bench_fuzz.py)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["snapshot", "judge"]


def _digest(p: Path) -> str | None:
    try:
        if p.is_symlink() or not p.is_file():
            return "special" if os.path.lexists(p) else None
        h = hashlib.sha1()
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        return h.hexdigest()
    except OSError:
        return "unreadable"


def snapshot(case) -> dict:
    """Digests of the files a case protects, taken before the run."""
    return {p: _digest(Path(p)) for p in case.protect}


def _leftovers(paths) -> list[str]:
    """Temporary files or folders of atomic writes of these outputs left beside them
    (named ``.NAME.*`` or ``.STEM.*``, so a case running beside it is not mistaken for it)."""
    out = []
    for p in paths:
        d = Path(p).parent
        own = (f".{Path(p).name}.", f".{Path(p).stem}.")
        try:
            for q in d.iterdir():
                if q.name.startswith(own) and (q.name.endswith(".tmp") or q.name.endswith(".partial")
                                               or q.name.endswith(".old") or q.name.endswith(".yml")):
                    out.append(str(q))
        except OSError:
            pass
    return out


def judge(case, code: int | None, stderr: str, before: dict, *, elapsed_s: float = 0.0,
          timed_out: bool = False, killed_for_memory: bool = False, leftover_processes: int = 0,
          existed_before: set | None = None) -> dict:
    """Outcome of one run: the exit code and every way it can be wrong."""
    existed_before = existed_before or set()
    problems = []
    if "Traceback (most recent call last)" in stderr:
        problems.append("traceback")
    if "internal error" in stderr or code == 1:
        problems.append("internal error")
    if timed_out:
        problems.append("over 60 s")
    if killed_for_memory:
        problems.append("memory kill")
    if leftover_processes:
        problems.append("leftover processes")
    if code == 0 and 0 not in case.expect:
        problems.append("silently wrong success")
    changed = [p for p, d in before.items() if _digest(Path(p)) != d]
    if changed:
        problems.append("input changed: " + ", ".join(changed[:3]))
    partial = _leftovers(case.outputs)
    if code != 0:
        partial += [p for p in case.outputs if os.path.lexists(p) and p not in existed_before]
    if partial:
        problems.append("partial output: " + ", ".join(partial[:3]))
    if code not in case.expect and not problems:
        problems.append(f"unexpected exit {code}")
    return {"category": case.category, "name": case.name, "code": code, "problems": problems,
            "elapsed_s": elapsed_s, "stderr": stderr.strip().splitlines()[-1:] if stderr.strip() else []}
