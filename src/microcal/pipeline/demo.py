"""``microcal demo``: both systems end to end on built-in simulated data, with tables and an HTML report.

:func:`run_demo` simulates a perspective dataset (the 10 mm lens with the
5.9 mm spacer, H's best setup) and a telecentric two-camera dataset (Q
Sec. IV), runs every pipeline on them (detection, distortion pre-correction,
SC, MC, MCCo and Zhang calibration with the evaluation on the glass field;
telecentric DOF, intrinsics, image offsets, rotation, Jacobians and the
vector measurement), prints a table like H Table 2 and one like Q Table I,
and writes the datasets, ``results.json`` and ``report.html`` into a fresh
folder.  A stage that is missing or fails is recorded as skipped/failed
with its reason; the others still run.
"""

from __future__ import annotations

import sys
import math
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from microcal.camera.pinhole import PinholeCamera
from microcal.errors import InputError, MicrocalError
from microcal.io import load_dataset, write_json
from microcal.pipeline.correspond import correspond_dataset
from microcal.pipeline.perspective import calibrate_dataset, evaluate_dataset
from microcal.pipeline.telecentric import run_telecentric
from microcal.report import write_report
from microcal.report.html import q_table1_rows, render_section
from microcal.simulate.scenes import simulate_perspective
from microcal.simulate.telecentric import simulate_telecentric

__all__ = ["run_demo", "DEMO_PRESET", "DEMO_METHODS", "DEMO_LENS", "new_output_folder", "h_table_rows",
           "q_table_rows", "print_tables"]

#: H's best setup (H Table 2: MCCo 2.27 um with the 10 mm lens and the 5.9 mm spacer).
DEMO_PRESET = "10mm-5.9"
#: The methods the demo compares (H Table 2 rows with a stepped-field calibration, plus Zhang).
DEMO_METHODS = ("sc", "mc", "mcco", "zhang")
#: Two radial coefficients (H Sec. 3.4: "we consider two parameters as sufficient").
DEMO_LENS = "k1-k2"


#: H Table 2, 10 mm lens: the paper's best reconstruction error per method (um), for reference beside ours.
H_TABLE2_10MM_UM = {"mcco": 2.27, "mc": 14.0, "scco": 183.0, "sc": 203.0, "sc2d": 1172.3, "zhang": 221.2}
#: Q Table I: the paper's length errors e_l (um) of the eight vectors with the two-ball calibration.
Q_TABLE1_E_L_UM = (-0.7, 1.7, 0.5, -4.7, 4.2, 4.0, 4.1, 7.3)


def new_output_folder(out_dir=None, *, prefix: str = "microcal-demo") -> Path:
    """A new, empty output folder: ``out_dir`` if it does not exist or is empty, else an InputError.

    With ``out_dir=None``: ``./<prefix>-<UTC timestamp>/`` (a ``-2``, ``-3``
    ... suffix when that exists already).  Nothing is ever overwritten.
    """
    if out_dir is not None:
        p = Path(out_dir)
        if p.exists() and (not p.is_dir() or any(p.iterdir())):
            raise InputError(f"{p}: exists and is not empty; give a new folder (nothing was overwritten)")
        p.mkdir(parents=True, exist_ok=True)
        return p
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = Path.cwd() / f"{prefix}-{stamp}"
    p, n = base, 1
    while True:
        try:
            p.mkdir(parents=True, exist_ok=False)
            return p
        except FileExistsError:
            n += 1
            p = base.with_name(f"{base.name}-{n}")


class _Runner:
    """Runs named steps with one rich progress display on stderr; records what ran, was skipped or failed."""

    def __init__(self, progress: bool, total: int, console=None):
        self.steps: list[dict] = []
        self.progress = None
        self.console = console
        if progress:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

            self.console = console or Console(stderr=True)
            from rich.table import Column

            # step names fold onto a second line instead of being cut at 80 columns
            self.progress = Progress(SpinnerColumn(), TextColumn("[bold]{task.description}",
                                                                 table_column=Column(overflow="fold")), BarColumn(),
                                     MofNCompleteColumn(), TimeElapsedColumn(), console=self.console,
                                     transient=False)
            self.progress.start()
            self.overall = self.progress.add_task("microcal demo", total=total)
            self.current = None

    def sub(self, text: str) -> None:
        """Update the running step's line (used as a pipeline's progress callback)."""
        if self.progress is not None and self.current is not None:
            self.progress.update(self.current, description=text)

    def run(self, name: str, fn: Callable[[], Any], *, needs: str | None = None) -> Any:
        """Run ``fn``; ``needs`` names a missing prerequisite (the step is skipped)."""
        if needs:
            self.steps.append({"name": name, "status": "skipped", "time_s": 0.0, "detail": needs})
            self._advance()
            return None
        if self.progress is not None:
            self.current = self.progress.add_task(name, total=None)
        t0 = time.perf_counter()
        out = None
        try:
            out = fn()
            rec = {"name": name, "status": "ran", "time_s": time.perf_counter() - t0, "detail": ""}
        except Exception as exc:  # noqa: BLE001 - the demo reports a failing stage and goes on
            rec = {"name": name, "status": "failed", "time_s": time.perf_counter() - t0, "detail": _err(exc)}
        self.steps.append(rec)
        if self.progress is not None and self.current is not None:
            mark = {"ran": "[green]done[/green]", "skipped": "[yellow]skipped[/yellow]", "failed": "[red]failed[/red]"}
            self.progress.update(self.current, description=f"{name}: {mark[rec['status']]} ({rec['time_s']:.1f} s)",
                                 total=1, completed=1)
            self.current = None
        self._advance()
        return out

    def _advance(self):
        if self.progress is not None:
            self.progress.advance(self.overall)

    def close(self):
        if self.progress is not None:
            self.progress.stop()


class _QueueRunner(_Runner):
    """The runner of a child process: sends its steps' start, progress and end to the parent's queue."""

    def __init__(self, queue):
        super().__init__(False, 0)
        self.queue = queue

    def sub(self, text: str) -> None:
        self.queue.put(("sub", text))

    def run(self, name, fn, *, needs=None):
        self.queue.put(("start", name))
        out = super().run(name, fn, needs=needs)
        self.queue.put(("end", self.steps[-1]))
        return out


def _telecentric_child(root: str, quick: bool, queue) -> None:
    """Entry of the telecentric branch in its own process (the two systems run side by side on 2 cores)."""
    run = _QueueRunner(queue)
    try:
        out = _telecentric(run, Path(root), quick)
        queue.put(("result", out, run.steps))
    except BaseException as exc:  # noqa: BLE001 - the parent records it
        queue.put(("result", {}, run.steps + [{"name": "telecentric branch", "status": "failed", "time_s": 0.0,
                                                "detail": _err(exc)}]))


class _Branch:
    """The telecentric branch in a spawned process, mirrored into the parent's progress display."""

    def __init__(self, run: _Runner, root: Path, quick: bool):
        import multiprocessing as mp
        import threading

        ctx = mp.get_context("spawn")
        self.queue = ctx.Queue()
        self.proc = ctx.Process(target=_telecentric_child, args=(str(root), quick, self.queue), daemon=True)
        self.run = run
        self.result: tuple | None = None
        self.proc.start()
        self.thread = threading.Thread(target=self._listen, daemon=True)
        self.thread.start()

    def _listen(self):
        import queue as _q

        prog = self.run.progress
        task = None
        while True:
            try:
                msg = self.queue.get(timeout=0.5)
            except _q.Empty:
                if not self.proc.is_alive():
                    try:
                        msg = self.queue.get(timeout=2.0)
                    except _q.Empty:
                        return
                else:
                    continue
            kind = msg[0]
            if kind == "result":
                self.result = (msg[1], msg[2])
                return
            if prog is None:
                continue
            if kind == "start":
                task = prog.add_task(msg[1], total=None)  # the step names say "telecentric" themselves
            elif kind == "sub" and task is not None:
                prog.update(task, description=f"telecentric: {msg[1]}")
            elif kind == "end" and task is not None:
                rec = msg[1]
                mark = {"ran": "[green]done[/green]", "skipped": "[yellow]skipped[/yellow]",
                        "failed": "[red]failed[/red]"}[rec["status"]]
                prog.update(task, description=f"{rec['name']}: {mark} ({rec['time_s']:.1f} s)",
                            total=1, completed=1)
                prog.advance(self.run.overall)
                task = None

    def stop(self) -> None:
        """End the telecentric process now (an interruption of the parent)."""
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=5)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(timeout=5)

    def join(self) -> tuple[dict, list]:
        self.thread.join()
        self.proc.join(timeout=30)
        if self.result is None:
            code = self.proc.exitcode
            return {}, [{"name": "telecentric branch", "status": "failed", "time_s": 0.0,
                         "detail": f"the telecentric process ended without a result (exit code {code})"}]
        return self.result


class _cv2_threads:
    """Context: OpenCV's thread count set to ``n`` inside (None: unchanged)."""

    def __init__(self, n: int | None):
        self.n, self.old = n, None

    def __enter__(self):
        if self.n is not None:
            try:
                import cv2

                self.old = cv2.getNumThreads()
                cv2.setNumThreads(self.n)
            except Exception:  # noqa: BLE001 - an optimisation only
                self.old = None
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            import cv2

            cv2.setNumThreads(self.old)
        return False


def _err(exc: BaseException) -> str:
    msg = str(exc).splitlines()[0] if str(exc) else ""
    if isinstance(exc, MicrocalError):
        return f"{type(exc).__name__}: {msg}"
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {msg}{where}"


# ----------------------------------------------------------------------------- extraction
def _f(v: Any) -> float | None:
    if isinstance(v, dict):
        v = v.get("mean", v.get("rms"))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _precorrection_entries(corr: Any, detect: Any = None) -> list[dict]:
    """Per-image ``{"path", "angle_error_deg", "uv", "uv_corrected"}`` from correspond_dataset's output."""
    if not isinstance(corr, dict):
        return []
    images = corr.get("images") or []
    out = []
    for im in images:
        if not isinstance(im, dict):
            continue
        pre = im.get("precorrection") or im.get("pre_correction") or {}
        ang = pre.get("angle_error_deg") if isinstance(pre, dict) else None
        if ang is None:
            ang = im.get("angle_error_deg")
        pts = im.get("points") or []
        uv = uvc = None
        if isinstance(pre, dict) and pre.get("uv") is not None and pre.get("uv_corrected") is not None:
            uv, uvc = pre["uv"], pre["uv_corrected"]
        elif pts and isinstance(pts[0], dict) and ("u_corr" in pts[0] or "u_corrected" in pts[0]):
            ku, kv = ("u_corr", "v_corr") if "u_corr" in pts[0] else ("u_corrected", "v_corrected")
            uv = [[p["u"], p["v"]] for p in pts]
            uvc = [[p[ku], p[kv]] for p in pts]
        elif im.get("uv") is not None and im.get("uv_corrected") is not None:
            uv, uvc = im["uv"], im["uv_corrected"]
        if ang is None and uv is None:
            continue
        out.append({"path": im.get("path"), "angle_error_deg": list(ang or []), "uv": uv, "uv_corrected": uvc,
                    "k": pre.get("k") if isinstance(pre, dict) else None})
    return out


def _detection_summary(det: Any) -> dict:
    """Markers per image from detect_dataset's or correspond_dataset's output."""
    if not isinstance(det, dict):
        return {}
    ims = []
    for im in det.get("images") or []:
        if isinstance(im, dict):
            n = im.get("n_markers")
            if n is None:
                n = len(im.get("markers") or [])
            ims.append({"path": im.get("path"), "n_markers": n, "n_assigned": im.get("n_assigned"),
                        "role": im.get("role"), "scale": im.get("scale"),
                        "lattice_residual_px": im.get("lattice_residual_px")})
    return {"images": ims, "n_images": len(ims), "n_markers": int(sum(i["n_markers"] or 0 for i in ims)),
            "failed": det.get("failed") or [], "skipped": det.get("skipped") or []}


def camera_residuals(cam: dict, corr: dict) -> list[dict]:
    """Per-image residuals (observed - projected, px) of a camera model on its calibration correspondences.

    Recomputed here from the model's K, distortion and per-image poses (the
    model JSON has no residual arrays); the field coordinates are the
    model's corrected ones (MCCo) where it has them, else the nominal ones.
    A model with a field table was fitted to those points only (MCCo leaves
    out the points seen in one view, which it cannot correct), so only they
    are drawn.
    """

    field = cam.get("field") or {}
    fxyz = {int(i): x for i, x in zip(field.get("ids") or [], field.get("xyz") or [])}
    by_path = {str(im.get("path")): im for im in (corr or {}).get("images") or [] if isinstance(im, dict)}
    out = []
    for k, pose in enumerate(cam.get("poses") or []):
        im = by_path.get(str(pose.get("path")))
        if im is None or not im.get("points"):
            continue
        pts = [p for p in im["points"] if not fxyz or int(p["id"]) in fxyz]
        if not pts:
            continue
        uv = np.array([[p["u"], p["v"]] for p in pts], float)
        xyz = np.array([fxyz.get(int(p["id"]), (p["X"], p["Y"], p["Z"])) for p in pts], float)
        # single-image methods (SC) carry their own intrinsics and distortion per pose
        own = {kk: pose[kk] for kk in ("K", "distortion") if pose.get(kk) is not None}
        pc = PinholeCamera.from_dict(dict(cam, **own), pose=k)
        proj = pc.project(xyz, on_fail="nan")
        out.append({"path": pose.get("path"), "uv": uv.tolist(), "residual_px": (uv - proj).tolist()})
    return out


def h_table_rows(methods: list[dict]) -> list[dict]:
    """Rows of the H-Table-2-like summary: method, repro (px), recon mean/xy/z (um), time (s), status."""
    rows = []
    for m in methods:
        ev = m.get("errors") or {}
        rec = ev.get("recon_error_um") or {}
        rep = ev.get("repro_error_px") or {}
        cam = m.get("camera") or {}
        rows.append({"method": m["method"], "lens": m.get("lens"), "repro_px": _f(cam.get("repro_error_px")),
                     "repro_eval_px": _f(rep.get("mean")) if isinstance(rep, dict) else None,
                     "recon_um": _f(rec.get("mean")) if isinstance(rec, dict) else None,
                     "recon_xy_um": _f(rec.get("xy")) if isinstance(rec, dict) else None,
                     "recon_z_um": _f(rec.get("z")) if isinstance(rec, dict) else None,
                     "time_s": m.get("time_s"), "error": m.get("error")})
    return rows


def q_table_rows(tele: Any) -> list[dict]:
    """Rows of the Q-Table-I-like summary from run_telecentric's output."""

    return q_table1_rows(tele) if isinstance(tele, dict) else []


def print_tables(results: dict, console=None) -> None:
    """Print the H-Table-2-like and Q-Table-I-like tables (rich) of a demo's results."""
    from rich.console import Console
    from rich.table import Table

    con = console or Console(width=None if sys.stdout.isatty() else 132)

    def f(v, d=4):
        return "-" if v is None else f"{v:.{d}g}"

    p = results.get("perspective") or {}
    rows = h_table_rows(p.get("methods") or [])
    if rows:
        tab = Table(title=f"Perspective, preset {p.get('preset')} (like H Tables 2-3): errors per method",
                    caption="recon: 3D reconstruction error (RMS) of the glass field (H Sec. 2.6); the last column "
                            "is the paper's value, from its real bench: H's Zhang (221 um) used a real chessboard, "
                            "the simulated one is perfect; H's SC (203 um) is 14.5 x its MC, ours about 1.3 x "
                            "(docs/calibration.md)")
        for c in ("method", "lens model", "repro cal (px)", "repro eval (px)", "recon (um)", "recon xy (um)",
                  "recon z (um)", "time (s)", "H Table 2, 10 mm (um)"):
            tab.add_column(c, justify="left" if c in ("method", "lens model") else "right",
                           no_wrap=c in ("method", "lens model"))
        for r in rows:
            ref = H_TABLE2_10MM_UM.get(r["method"].lower())
            ref = "-" if ref is None else f"{ref:g}"
            if r["error"]:
                tab.add_row(r["method"].upper(), str(r["lens"]), *(["-"] * 5), f(r["time_s"], 3), ref)
                tab.add_row("", f"[red]{r['error']}[/red]")
            else:
                tab.add_row(r["method"].upper(), str(r["lens"]), f(r["repro_px"]), f(r["repro_eval_px"]),
                            f(r["recon_um"]), f(r["recon_xy_um"]), f(r["recon_z_um"]), f(r["time_s"], 3), ref)
        con.print(tab)
    t = results.get("telecentric") or {}
    qrows = q_table_rows(t)
    if qrows:
        tab = Table(title="Telecentric (like Q Table I): 3D vector measurement",
                    caption="measured in camera 1's frame (the two-ball method's world frame, Q Sec. III.E), true "
                            "in the manipulator's: compare lengths (e_l) and angles (e_psi)")
        for c in ("i", "true vector (um)", "measured vector (um)", "e_l (um)", "e_psi (deg)",
                  "e'_l active motion (um)", "e'_psi active motion (deg)", "Q Table I e_l (um)"):
            tab.add_column(c, justify="right")
        for i, r in enumerate(qrows, 1):
            vec = lambda v: "-" if not v else "[" + ", ".join(f"{x:.0f}" for x in v) + "]"  # noqa: E731
            ref = f"{Q_TABLE1_E_L_UM[i - 1]:g}" if i <= len(Q_TABLE1_E_L_UM) else "-"
            tab.add_row(str(i), vec(r["true_um"]), vec(r["measured_um"]), f(_f(r["e_l_um"]), 3),
                        f(_f(r["e_psi_deg"]), 3), f(_f(r.get("baseline_e_l_um")), 3),
                        f(_f(r.get("baseline_e_psi_deg")), 3), ref)
        con.print(tab)
    ins = results.get("inspection") or {}
    if ins.get("deposits"):
        tab = Table(title="Solder-paste inspection of a simulated board with the MCCo camera",
                    caption="errors against the simulator's truth over the good deposits (RMS); blur: the "
                            "camera's own measurement on the plate's dot rims, at the board's depth")
        for c in ("deposits", "good", "volume error (%)", "height error (um)", "blur corrected (um)", "flagged"):
            tab.add_column(c, justify="right")
        fl = ", ".join(f"{k} {v}" for k, v in (ins.get("flags") or {}).items() if v) or "none"
        tab.add_row(str(ins["deposits"]), str(ins["good"]), f(ins.get("volume_error_rms_pct"), 3),
                    f(ins.get("height_error_rms_um"), 3), f(ins.get("blur_um"), 3), fl)
        con.print(tab)
    steps = results.get("steps") or []
    skipped = [s for s in steps if s["status"] != "ran"]
    if skipped:
        tab = Table(title="Steps not run")
        for c in ("step", "status", "reason"):
            tab.add_column(c)
        for s in skipped:
            tab.add_row(s["name"], s["status"], s.get("detail", ""))
        con.print(tab)


# ----------------------------------------------------------------------------- the demo
def _perspective(run: _Runner, root: Path, quick: bool, methods, lens: str, preset: str) -> dict:
    out: dict = {"preset": preset, "lens": lens}
    ds_dir = root / "perspective"

    def simulate():
        sim = simulate_perspective
        kw = {"grid": (2, 2)} if quick else {}
        return sim(ds_dir, preset=preset, seed=0, quick=quick, **kw)

    made = run.run(f"simulate perspective dataset ({preset})", simulate)
    if made is None:
        return out
    ds = Path(made)
    ds = ds.parent if ds.name == "dataset.json" else ds
    out["dataset"] = str(ds)
    try:
        d = load_dataset(ds)
        out["image_size"] = list(d.image_size or ())
        out["n_calibration_images"] = len(d.by_role("calibration"))
        out["n_evaluation_images"] = len(d.by_role("evaluation"))
    except MicrocalError:
        pass

    def correspond():
        fn = correspond_dataset
        return fn(ds, progress=lambda i, n, name: run.sub(f"detect + pre-correct + assign: {name} ({i + 1}/{n})"))

    # correspond_dataset detects the markers itself (H Fig. 4), pre-corrects (H Eq. 15) and assigns
    corr = run.run("detect markers, pre-correct distortion (H Eq. 15), assign 2D-3D", correspond)
    out["detection"] = _detection_summary(corr)
    out["precorrection"] = _precorrection_entries(corr)
    out["methods"] = []
    for m in methods:
        rec = {"method": m, "lens": lens if m != "zhang" else lens}
        t0 = time.perf_counter()

        def calib(m=m):
            fn = calibrate_dataset
            return fn(ds, m, lens, correspondences=corr) if corr is not None else fn(ds, m, lens)

        cam = run.run(f"calibrate {m.upper()} ({lens})", calib)
        failed = run.steps[-1]
        if cam is None:
            if failed["status"] == "skipped":
                continue
            rec["error"] = failed["detail"]
            rec["time_s"] = time.perf_counter() - t0
            out["methods"].append(rec)
            continue
        rec["camera"] = cam
        rec["time_s"] = time.perf_counter() - t0
        if corr is not None and not cam.get("residuals"):
            try:
                cam = dict(cam, residuals=camera_residuals(cam, corr))
                rec["camera"] = cam
            except Exception as exc:  # noqa: BLE001 - the figure is optional
                rec["residuals_error"] = _err(exc)
        def evaluate(cam=cam):
            fn = evaluate_dataset
            return fn(ds, cam, correspondences=corr) if corr is not None else fn(ds, cam)

        ev = run.run(f"evaluate {m.upper()} on the glass field (H Sec. 2.6)", evaluate)
        if ev is None:
            rec["error"] = f"evaluation: {run.steps[-1]['detail']}"
        else:
            rec["errors"] = ev
        try:
            write_json(root / "cameras" / f"{m}.json", cam)
            rec["camera_file"] = str(root / "cameras" / f"{m}.json")
        except MicrocalError:
            pass
        out["methods"].append(rec)
    return out


def _inspection(run: _Runner, root: Path, persp: dict) -> dict:
    """A simulated board inspected with the MCCo camera, against the board's truth."""
    cam = next((m.get("camera") for m in persp.get("methods", []) if m.get("method") == "mcco"), None)
    if not cam:
        return {}

    def go():
        import numpy as np

        from microcal.io import read_json
        from microcal.pipeline.inspect import inspect_dataset
        from microcal.simulate.board import simulate_board

        d = root / "board"
        simulate_board(d, preset=persp.get("preset", DEMO_PRESET), grid=(2, 1), seed=0,
                       image_size=tuple(cam["image_size"]), volumes_nl=(5.0, 20.0, 50.0))
        res = inspect_dataset(d, cam)
        truth = {t["id"]: t for t in read_json(d / "truth.json")["deposits"]}
        good = [r for r in res["results"] if truth[r.id]["defect"] == "none" and "not-seen" not in r.flags]
        ve = [100 * (r.volume_nl / truth[r.id]["volume_nl"] - 1) for r in good]
        he = [r.height_max_um - truth[r.id]["height_um"] for r in good]
        return {"dataset": str(d), "deposits": len(res["results"]), "good": len(good),
                "blur_um": res["blur_um"], "blur_source": res["blur_source"],
                "volume_error_rms_pct": float(np.sqrt(np.mean(np.square(ve)))) if ve else None,
                "height_error_rms_um": float(np.sqrt(np.mean(np.square(he)))) if he else None,
                "flags": res["summary"]["flags"]}

    return run.run("inspect a simulated solder-paste board with the MCCo camera", go) or {}


def _telecentric(run: _Runner, root: Path, quick: bool) -> dict:
    out: dict = {}
    ds_dir = root / "telecentric"

    def simulate():
        sim = simulate_telecentric
        return sim(ds_dir, seed=0, quick=quick, progress=run.sub)

    made = run.run(f"simulate telecentric dataset (two cameras, ball objects{', windowed' if quick else ''})",
                   simulate)
    if made is None:
        return out
    ds = Path(made)
    ds = ds.parent if ds.name == "dataset.json" else ds

    def tele():
        fn = run_telecentric
        return fn(ds, progress=run.sub)

    res = run.run("telecentric: DOF, intrinsics, offsets, rotation, Jacobians, measurement", tele)
    if isinstance(res, dict):
        out.update(res)
    out["dataset"] = str(ds)
    return out


def run_demo(out_dir=None, quick: bool = False, *, progress: bool = True, print_results: bool = True,
             methods=DEMO_METHODS, lens: str = DEMO_LENS, preset: str = DEMO_PRESET, console=None,
             parallel: bool = True, full_telecentric: bool = False) -> dict:
    """Simulate both systems, run every pipeline, print the tables, write datasets, results.json and report.html.

    Parameters
    ----------
    out_dir : folder, optional
        A new (or empty) folder; default ``./microcal-demo-<UTC timestamp>/``.
        An existing non-empty folder is an InputError (nothing is overwritten).
    quick : bool
        Smaller datasets (``quick=True`` of both simulators, a 2 x 2 stage grid).
    progress : bool
        A rich progress display on stderr.
    print_results : bool
        Print the H-Table-2-like and Q-Table-I-like tables on stdout.
    parallel : bool
        Run the telecentric branch in a second process beside the
        perspective one (2 cores); False runs them one after the other.
    full_telecentric : bool
        Simulate full 2456 x 2058 telecentric frames.  By default the
        telecentric dataset is ``simulate_telecentric(quick=True)`` (the same
        cameras, optics, noise and moves, read out in windows around
        smaller balls): the full frames take about four CPU-minutes to
        render, which alone would break the demo's 3-minute budget.

    Returns
    -------
    dict
        The results (as written to ``results.json``) plus ``"out_dir"``,
        ``"report"`` and ``"wall_s"``.
    """
    t0 = time.perf_counter()
    root = new_output_folder(out_dir)
    n_steps = 2 + 2 * len(methods) + 2 + 1 + 1 + (1 if parallel else 0)
    run = _Runner(progress, n_steps, console)
    results: dict = {"microcal_results": 1, "title": f"microcal demo{' (quick)' if quick else ''}",
                     "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
                     "quick": bool(quick), "out_dir": str(root)}
    branch = None
    try:
        tquick = quick or not full_telecentric
        results["telecentric_quick"] = tquick
        branch = _Branch(run, root, tquick) if parallel else None
        sections: dict = {}
        with _cv2_threads(1 if parallel else None):  # leave the second core to the telecentric branch
            results["perspective"] = _perspective(run, root, quick, list(methods), lens, preset)
            results["inspection"] = _inspection(run, root, results["perspective"])
        if branch is not None:
            # draw the perspective figures while the telecentric branch is still running
            def draw():
                sections["perspective"] = render_section(results, "perspective")

            run.run("draw the perspective figures", draw)
            tele, tsteps = branch.join()
            results["telecentric"] = tele
            run.steps.extend(tsteps)
        else:
            results["telecentric"] = _telecentric(run, root, tquick)
        results["steps"] = run.steps

        def report():
            results["wall_s"] = time.perf_counter() - t0
            write_json(root / "results.json", results)
            return write_report(results, root / "report.html", sections=sections)

        rep = run.run("write results.json and report.html", report)
    except BaseException:
        # interrupted or broken: stop the telecentric process, leave no partial folder behind
        if branch is not None:
            branch.stop()
        import shutil

        shutil.rmtree(root, ignore_errors=True)
        raise
    finally:
        run.close()
    results["steps"] = run.steps
    results["report"] = str(rep) if rep else None
    results["wall_s"] = time.perf_counter() - t0
    try:  # the final step list and wall time, so `microcal report` redraws exactly this

        write_json(root / "results.json", results)
    except MicrocalError:
        pass
    if print_results:
        print_tables(results)
    return results
