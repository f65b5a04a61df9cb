"""The whole fuzz corpus through the ``microcal`` command, one subprocess per case.

Builds a small simulated perspective dataset (and, unless ``--no-tele``, a
telecentric one with its system.json), generates the seeded corpus of
tests/fuzz/corpus.py from them, and runs every case with a 60 s wall-clock
bound and a 4 GiB address-space limit, in its own process group.  A process
of that group still there when the command has returned (no grace period,
zombies included) is a leftover.  Prints
per category the count of exit codes 0 / 2 / 130 / 143 / other, and the
count of each way a run can go wrong: tracebacks, internal errors, runs
over 60 s, memory kills, leftover processes, partial outputs, changed
inputs, silently wrong successes (an exit 0 where the case demands a
refusal).  The peer of the comparison is the case's own declared outcome.

Usage::

    python bench/bench_fuzz.py [--jobs 2] [--seed 0] [--no-tele] [--only CATEGORY] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "fuzz"))

from corpus import build_corpus  # noqa: E402
from _run import judge, snapshot  # noqa: E402

TIMEOUT_S = 60.0
MEMORY_BYTES = 4 << 30


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("MICROCAL_DEBUG", None)
    env["OMP_NUM_THREADS"] = "1"
    return env


def _limit_memory():  # pragma: no cover - runs in the child
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_BYTES, MEMORY_BYTES))


def _cli(argv, cwd=None, **kw):
    return subprocess.run([sys.executable, "-m", "microcal.cli", *argv], cwd=cwd, env=_env(),
                          capture_output=True, text=True, **kw)


def _group_alive(pgid: int) -> int:
    """Processes left in the case's process group, zombies included (0 when none)."""
    try:
        out = subprocess.run(["ps", "-o", "pid=", "-g", str(pgid)], capture_output=True, text=True).stdout
        return len([x for x in out.split() if x.strip()])
    except OSError:
        return 0


def run_case(case) -> dict:
    before = snapshot(case)
    existed = {p for p in case.outputs if os.path.lexists(p)}
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "microcal.cli", *case.argv], cwd=case.cwd, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_limit_memory)
    timed_out = False
    try:
        if case.signal is not None:
            sig, delay = case.signal
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                proc.send_signal(sig)
        out, err = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        timed_out = True
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
    elapsed = time.perf_counter() - t0
    # no grace: a process of the case's group (zombies included) still there when the command has
    # returned is a leftover; how long it stays (up to 5 s) is recorded for the report
    left = _group_alive(proc.pid)
    t_left = time.perf_counter()
    while _group_alive(proc.pid) and time.perf_counter() - t_left < 5.0:
        time.sleep(0.1)
    lingered_s = time.perf_counter() - t_left if left else 0.0
    if _group_alive(proc.pid):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    code = proc.returncode
    memory = code in (-signal.SIGKILL, -signal.SIGSEGV) and not timed_out or "MemoryError" in err \
        or "out of memory" in err
    res = judge(case, code, err, before, elapsed_s=elapsed, timed_out=timed_out, killed_for_memory=memory,
                leftover_processes=left, existed_before=existed)
    res["leftover_lingered_s"] = lingered_s
    return res


def _bases(work: Path, tele: bool):
    """The simulated datasets and good files the corpus mutates."""
    base = work / "base"
    r = _cli(["simulate", "perspective", "--quick", "--grid", "2x2", "--zhang-views", "2", "--out", str(base)])
    if r.returncode != 0:
        raise SystemExit(f"simulate failed: {r.stderr}")
    r = _cli(["calibrate", str(base), "--out", str(work / "camera.json")])
    camera = json.loads((work / "camera.json").read_text()) if r.returncode == 0 else None
    r = _cli(["correspond", str(base), "--out", str(work / "corr.json")])
    corr = json.loads((work / "corr.json").read_text()) if r.returncode == 0 else None
    tdir = system = None
    if tele:
        tdir = work / "tele"
        r = _cli(["simulate", "telecentric", "--quick", "--out", str(tdir)])
        if r.returncode == 0:
            r = _cli(["telecentric", "calibrate", str(tdir), "--out", str(work / "system.json")])
            system = json.loads((work / "system.json").read_text()) if r.returncode == 0 else None
        if system is None:
            print("warning: no telecentric system; the system cases are left out", file=sys.stderr)
    return base, camera, corr, tdir, system


def _unusual(base: Path, work: Path) -> list[dict]:
    """Detection on good-but-unusual versions of one image against the clean image, same run."""
    import cv2
    import numpy as np

    man = json.loads((base / "dataset.json").read_text())
    cal0 = next(im for im in man["images"] if im.get("role") == "calibration")
    img = cv2.imread(str(base / cal0["path"]), cv2.IMREAD_UNCHANGED)
    rng = np.random.default_rng(0)
    variants = {
        "clean": (".png", img),
        "RGB": (".png", cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)),
        "16-bit": (".png", img.astype(np.uint16) * 257),
        "rotated 180": (".png", img[::-1, ::-1].copy()),
        "mirrored": (".png", img[:, ::-1].copy()),
        "JPEG q5": (".jpg", img),
        "heavy noise": (".png", np.clip(img + rng.normal(0, 25, img.shape), 0, 255).astype(np.uint8)),
        "blurred": (".png", cv2.GaussianBlur(img, (0, 0), 2.0)),
    }
    rows = []
    for name, (suffix, im) in variants.items():
        d = work / "unusual" / name.replace(" ", "_")
        d.mkdir(parents=True)
        p = d / f"cal{suffix}"
        params = [cv2.IMWRITE_JPEG_QUALITY, 5] if suffix == ".jpg" else []
        cv2.imwrite(str(p), im, params)
        r = _cli(["detect", str(p), "--target", man.get("target", "stepped-field"), "--json"])
        n = None
        if r.returncode == 0:
            n = len(json.loads(r.stdout)["images"][0].get("markers", []))
        rows.append({"variant": name, "code": r.returncode, "markers": n})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-tele", action="store_true")
    ap.add_argument("--only", default=None, help="run these categories (comma separated)")
    ap.add_argument("--json", default=None, help="write every case's outcome here")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="microcal-fuzz-"))
    t0 = time.perf_counter()
    try:
        base, camera, corr, tdir, system = _bases(work, not args.no_tele)
        cases = build_corpus(work / "cases", base, seed=args.seed, tele=tdir, system=system, camera=camera,
                             correspondences=corr, full=True)
        if args.only:
            cases = [c for c in cases if c.category in args.only.split(",")]
        print(f"{len(cases)} cases (seed {args.seed}), {args.jobs} at a time", file=sys.stderr)
        slow = [c for c in cases if c.signal is not None]
        rest = [c for c in cases if c.signal is None]
        results = []
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            for i, r in enumerate(pool.map(run_case, rest)):
                results.append(r)
                if (i + 1) % 100 == 0:
                    print(f"  {i + 1} / {len(rest)}", file=sys.stderr)
        for c in slow:  # signals one at a time: their delays assume an idle machine
            results.append(run_case(c))
        unusual = _unusual(base, work)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"work folder: {work}", file=sys.stderr)
    by_cat = defaultdict(Counter)
    probs = defaultdict(Counter)
    for r in results:
        c = r["code"]
        by_cat[r["category"]][c if c in (0, 2, 130, 143) else "other"] += 1
        for p in r["problems"]:
            probs[r["category"]][p.split(":")[0]] += 1
    kinds = ["traceback", "internal error", "over 60 s", "memory kill", "leftover processes", "partial output",
             "input changed", "silently wrong success", "unexpected exit"]
    print(f"\nfuzz corpus: {len(results)} cases in {time.perf_counter() - t0:.0f} s")
    print(f"{'category':16s} {'cases':>5s} {'exit 0':>6s} {'exit 2':>6s} {'130':>4s} {'143':>4s} {'other':>5s}   "
          + "  ".join(k for k in kinds))
    tot = Counter()
    ptot = Counter()
    for cat in sorted(by_cat):
        n = sum(by_cat[cat].values())
        tot.update(by_cat[cat])
        ptot.update(probs[cat])
        print(f"{cat:16s} {n:5d} {by_cat[cat][0]:6d} {by_cat[cat][2]:6d} {by_cat[cat][130]:4d} {by_cat[cat][143]:4d} "
              f"{by_cat[cat]['other']:5d}   " + "  ".join(f"{probs[cat][k]:{len(k)}d}" for k in kinds))
    print(f"{'total':16s} {sum(tot.values()):5d} {tot[0]:6d} {tot[2]:6d} {tot[130]:4d} {tot[143]:4d} "
          f"{tot['other']:5d}   " + "  ".join(f"{ptot[k]:{len(k)}d}" for k in kinds))
    bad = [r for r in results if r["problems"]]
    for r in bad[:40]:
        print(f"  {r['category']}/{r['name']}: exit {r['code']}: {'; '.join(r['problems'])} {r['stderr']}")
    cb = [r for r in results if r["category"] == "chessboard"]
    if cb:
        print("\nchessboard searches (bounded by the limit chessboard_timeout_s, whole command):")
        for r in cb:
            print(f"  {r['name']:70s} exit {r['code']}  {r['elapsed_s']:5.1f} s  {' '.join(r['stderr'])[:110]}")
    lingered = [r for r in results if r.get("leftover_lingered_s")]
    if lingered:
        print(f"\nleftover processes stayed up to {max(r['leftover_lingered_s'] for r in lingered):.1f} s "
              "after their command returned")
    clean = next((u for u in unusual if u["variant"] == "clean"), None)
    print("\ngood-but-unusual images (detect, markers vs the clean image in the same run):")
    for u in unusual:
        ratio = (f"{u['markers'] / clean['markers']:.3f}" if clean and clean["markers"] and u["markers"] is not None
                 else "-")
        print(f"  {u['variant']:12s} exit {u['code']}  markers {u['markers']}  ratio {ratio}")
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "unusual": unusual}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
