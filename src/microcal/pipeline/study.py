"""Setup studies: a grid of lens x spacer x method x lens model run on dask.distributed.

One *cell* of the grid is one (dataset, method, lens model) triple; its
dataset is either simulated from a lens preset of H Table 1 and a seed
(cached per preset and seed in a work folder, simulated once and shared by
every cell that needs it) or a real dataset folder.  A cell runs
calibrate -> evaluate and gives one row of the result table (H Tables 2-3,
Figs. 8-10).  A cell that fails is recorded with its error message; the
others still finish.

The grid runs on a ``distributed.LocalCluster`` (processes, one thread
each) by default, or on an existing scheduler given by its address.

Example
-------
>>> from microcal.pipeline.study import study_cells
>>> [c["method"] for c in study_cells(["10mm-5.9"], ["sc", "mcco"], ["k1-k2"], seeds=1)]
['sc', 'mcco']
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import shutil
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Sequence

from microcal.errors import InputError, MicrocalError
from microcal.io import atomic_write, read_json, write_json
from microcal.pipeline.correspond import correspond_dataset
from microcal.pipeline.perspective import calibrate_dataset, evaluate_dataset
from microcal.report import write_report
from microcal.simulate.optics import PRESETS
from microcal.simulate.scenes import simulate_perspective

__all__ = [
    "DEFAULT_METHODS",
    "DEFAULT_LENS_MODELS",
    "CSV_COLUMNS",
    "study_cells",
    "simulate_cached",
    "run_cell",
    "run_study",
    "rows_to_csv",
    "preset_lens_spacer",
]

#: The four methods of the H study (Table 2 without SCCo/SC2D).
DEFAULT_METHODS = ("sc", "mc", "mcco", "zhang")
#: The lens model of H's best results (two radial coefficients, H Sec. 3.4).
DEFAULT_LENS_MODELS = ("k1-k2",)

CSV_COLUMNS = ("preset", "dataset", "lens_mm", "spacer_mm", "method", "lens_model", "seed", "status",
               "repro_px", "repro_eval_px", "recon_um", "recon_rms_um", "recon_xy_um", "recon_z_um",
               "n_images", "time_s", "simulate_s", "worker", "error")


def preset_lens_spacer(name: str) -> tuple[float | None, float | None]:
    """``"10mm-5.9"`` -> ``(10.0, 5.9)``; ``(None, None)`` for a name of another form."""
    try:
        lens, spacer = str(name).split("-", 1)
        return float(lens.removesuffix("mm")), float(spacer)
    except ValueError:
        return None, None


def study_cells(presets: Sequence[str] = (), methods: Sequence[str] = DEFAULT_METHODS,
                lens_models: Sequence[str] = DEFAULT_LENS_MODELS, seeds: int = 1,
                datasets: Sequence[str | os.PathLike] = ()) -> list[dict]:
    """The cells of a grid, in a stable order: preset/dataset, seed, lens model, method.

    Parameters
    ----------
    presets : names of :data:`microcal.simulate.optics.PRESETS` to simulate.
    methods, lens_models : calibration methods and lens models of each cell.
    seeds : int
        Number of simulated datasets per preset (seeds 0 .. seeds-1).
    datasets : real (or previously simulated) dataset folders, one seed each.
    """
    if int(seeds) < 1:
        raise InputError(f"seeds: expected at least 1, got {seeds}")
    if not methods:
        raise InputError("methods: expected at least one method")
    if not lens_models:
        raise InputError("lens_models: expected at least one lens model")
    if not presets and not datasets:
        raise InputError("presets/datasets: expected at least one preset or dataset folder")
    if presets:
        unknown = [p for p in presets if p not in PRESETS]
        if unknown:
            raise InputError(f"presets: unknown preset(s) {', '.join(map(str, unknown))}; "
                             f"choose from {', '.join(PRESETS)}")
    cells = []
    sources: list[dict] = []
    for p in presets:
        lens, spacer = preset_lens_spacer(p)
        for s in range(int(seeds)):
            sources.append({"preset": str(p), "dataset": None, "seed": s, "lens_mm": lens, "spacer_mm": spacer})
    for d in datasets:
        d = Path(d)
        lens = spacer = None
        try:
            cam = (read_json(d / "dataset.json") or {}).get("camera", {})
            lens, spacer = cam.get("lens_mm", cam.get("focal_mm")), cam.get("spacer_mm")
        except MicrocalError:
            pass  # the cell reports the bad folder
        sources.append({"preset": d.name, "dataset": str(d), "seed": None, "lens_mm": lens, "spacer_mm": spacer})
    for src in sources:
        for lm in lens_models:
            for m in methods:
                cells.append(dict(src, method=str(m), lens_model=str(lm)))
    return cells


def _dataset_key(preset: str, seed: int, quick: bool, simulate_opts: dict | None = None) -> str:
    extra = ""
    if simulate_opts:
        import hashlib
        import json

        extra = "-" + hashlib.sha1(json.dumps(simulate_opts, sort_keys=True, default=str).encode()).hexdigest()[:8]
    return f"{preset}-seed{seed}{'-quick' if quick else ''}{extra}"


CORR_FILE = "correspondences.json"


def _one_thread_per_worker() -> None:
    """Inside a dask worker, keep OpenCV to one thread: the cluster's workers are the parallelism."""
    try:
        from distributed import get_worker

        get_worker()
    except (ImportError, ValueError):
        return
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:  # noqa: BLE001 - an optimisation only
        pass


def _correspondences(folder: Path) -> Path:
    """Detect and assign a dataset once, cached as ``correspondences.json`` in the work folder."""

    path = folder / CORR_FILE
    if not path.exists():
        write_json(path, correspond_dataset(folder))
    return path


def simulate_cached(preset: str, seed: int, work_dir: str, quick: bool = False,
                    simulate_opts: dict | None = None) -> dict:
    """Simulate the dataset of one preset and seed into ``work_dir`` once and detect it once; reuse both after.

    Returns ``{"dataset": folder, "correspondences": file or None, "simulate_s":
    seconds (0 when cached), "error": None}`` or, when the simulation failed,
    ``{"dataset": None, "error": "Type: message"}`` (so the dependent cells
    record it instead of dying).  A failed detection is left to the cells
    (each reports it).
    """
    t0 = time.perf_counter()
    _one_thread_per_worker()
    final = Path(work_dir) / _dataset_key(preset, seed, quick, simulate_opts)
    if (final / "dataset.json").exists():
        return {"dataset": str(final), "simulate_s": 0.0, "error": None,
                "correspondences": _corr_or_none(final)}
    try:
        Path(work_dir).mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=work_dir))
        try:
            simulate_perspective(tmp, preset=preset, seed=seed, quick=quick, **(simulate_opts or {}))
            try:
                os.replace(tmp, final)  # atomic: a half-written dataset is never seen
            except OSError:
                if not (final / "dataset.json").exists():
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return {"dataset": str(final), "simulate_s": time.perf_counter() - t0, "error": None,
                "correspondences": _corr_or_none(final)}
    except Exception as exc:  # noqa: BLE001 - recorded in the cells
        return {"dataset": None, "simulate_s": time.perf_counter() - t0, "error": _error_text(exc)}


def _corr_or_none(folder: Path) -> str | None:
    try:
        return str(_correspondences(folder))
    except Exception:  # noqa: BLE001 - the cells run the detection again and report its error
        return None


def _connect(scheduler: str):
    """A Client of an existing scheduler within ``scheduler_timeout_s`` of wall
    time, also when the address accepts connections and never answers."""
    import dask
    from distributed import Client

    from microcal import limits
    from microcal.errors import LimitError

    t = float(limits.get("scheduler_timeout_s"))
    with dask.config.set({"distributed.comm.timeouts.connect": f"{t}s"}):
        try:
            with _wall_clock(t + 2.0, f"scheduler {scheduler}: no answer within {t:g} s (limit scheduler_timeout_s)"):
                client = Client(scheduler, timeout=f"{t}s")
                client.scheduler_info()
        except LimitError:
            raise
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise InputError(f"scheduler {scheduler}: cannot connect ({exc.__class__.__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    return client


class _WallClock(BaseException):
    pass


@contextlib.contextmanager
def _wall_clock(seconds: float, message: str):
    """Raise LimitError(message) when the block runs longer than ``seconds``
    (SIGALRM; a no-op outside the main thread)."""
    import signal
    import threading

    from microcal.errors import LimitError

    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
        yield
        return

    def ring(signum, frame):
        raise _WallClock()

    old = signal.signal(signal.SIGALRM, ring)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    except _WallClock:
        raise LimitError(message) from None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@contextlib.contextmanager
def _signals_deferred():
    """Hold SIGINT / SIGTERM back while the block runs, then deliver them.

    Dask cannot stop a LocalCluster half started (its workers are left in
    state ``init`` and its exit hook prints a traceback), so an interruption
    while the cluster starts waits until the cluster is up (seconds) and is
    then raised, and the caller's ``finally`` shuts the cluster down.  A
    second signal is delivered at once.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    old = {}

    def hold(signum, frame):
        if held:  # the second one: the user insists
            restore()
            signal.raise_signal(signum)
        held.append(signum)

    def restore():
        for sig, handler in old.items():
            signal.signal(sig, handler)
        old.clear()

    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, hold)
    try:
        yield
    finally:
        restore()
    if held:
        signal.raise_signal(held[0])


def _forget_half_started_cluster() -> None:
    """A LocalCluster whose start was interrupted (a second signal) cannot be
    closed (dask asserts on its workers' state, and its exit hook prints the
    traceback): drop the hook; the command stops the worker processes."""
    import atexit

    try:
        from distributed.deploy.spec import SpecCluster, close_clusters
    except ImportError:  # pragma: no cover - another distributed layout
        return
    if any(getattr(c, "status", None) is not None and c.status.name != "closed" for c in SpecCluster._instances):
        atexit.unregister(close_clusters)


def _error_text(exc: BaseException) -> str:
    msg = str(exc).splitlines()[0] if str(exc) else ""
    where = ""
    if not isinstance(exc, MicrocalError):
        tb = traceback.extract_tb(exc.__traceback__)
        if tb:
            where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})"
    return f"{type(exc).__name__}: {msg}{where}"


def _f(v: Any) -> float:
    if isinstance(v, dict):
        v = v.get("mean", v.get("rms"))
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def run_cell(cell: dict, sim: dict | None = None, calibrate_opts: dict | None = None) -> dict:
    """Run one cell: calibrate its dataset with its method and lens model, then evaluate.

    Never raises: a failure gives a row with ``status = "failed"`` and the
    error message.  ``sim`` is the output of :func:`simulate_cached` for a
    simulated cell (None for a real dataset).
    """
    t0 = time.perf_counter()
    _one_thread_per_worker()
    row = {k: cell.get(k) for k in ("preset", "dataset", "lens_mm", "spacer_mm", "method", "lens_model", "seed")}
    row.update(status="ok", error=None, simulate_s=(sim or {}).get("simulate_s", 0.0))
    try:
        from distributed import get_worker

        row["worker"] = get_worker().address
    except (ImportError, ValueError):
        row["worker"] = "local"
    try:
        if sim is not None and sim.get("error"):
            row.update(status="failed", error=f"simulate: {sim['error']}", time_s=time.perf_counter() - t0)
            for k in ("repro_px", "repro_eval_px", "recon_um", "recon_rms_um", "recon_xy_um", "recon_z_um"):
                row[k] = float("nan")
            row["n_images"] = 0
            return row
        if sim is not None:
            row["dataset"] = sim["dataset"]
        if not row["dataset"]:
            raise InputError(f"cell {row['preset']}: no dataset")

        kw = {}
        cfile = (sim or {}).get("correspondences")
        if cfile:
            kw["correspondences"] = read_json(cfile)
        cam = calibrate_dataset(row["dataset"], row["method"], row["lens_model"], **kw, **(calibrate_opts or {}))
        ev = evaluate_dataset(row["dataset"], cam, **kw)
        rec = ev.get("recon_error_um") or {}
        rep = ev.get("repro_error_px") or {}
        row.update(repro_px=_f(cam.get("repro_error_px")), repro_eval_px=_f(rep.get("mean")),
                   recon_um=_f(rec.get("mean")), recon_rms_um=_f(rec.get("rms")), recon_xy_um=_f(rec.get("xy")),
                   recon_z_um=_f(rec.get("z")), n_images=len(cam.get("poses") or []))
    except Exception as exc:  # noqa: BLE001 - one bad cell must not stop the grid
        row.update(status="failed", error=_error_text(exc))
    for k in ("repro_px", "repro_eval_px", "recon_um", "recon_rms_um", "recon_xy_um", "recon_z_um"):
        row.setdefault(k, float("nan"))
    row.setdefault("n_images", 0)
    row["time_s"] = time.perf_counter() - t0
    return row


def rows_to_csv(rows: Sequence[dict]) -> str:
    """The rows as CSV text with :data:`CSV_COLUMNS` (NaN as empty)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(CSV_COLUMNS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        out = {}
        for k in CSV_COLUMNS:
            v = r.get(k)
            if isinstance(v, float) and not math.isfinite(v):
                v = ""
            elif isinstance(v, float):
                v = f"{v:.6g}"
            out[k] = "" if v is None else v
        w.writerow(out)
    return buf.getvalue()


def _progress_iter(futures, total: int, progress: bool, label: str):
    from distributed import as_completed

    if not progress:
        yield from as_completed(futures)
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task(label, total=total)
        for fut in as_completed(futures):
            yield fut
            bar.advance(task)


def run_study(out_dir, presets: Sequence[str] | None = None, methods: Sequence[str] = DEFAULT_METHODS,
              lens_models: Sequence[str] = DEFAULT_LENS_MODELS, seeds: int = 1,
              datasets: Sequence[str | os.PathLike] = (), n_workers: int = 2, scheduler: str | None = None,
              quick: bool = False, work_dir=None, progress: bool = True, report: bool = True,
              calibrate_opts: dict | None = None, simulate_opts: dict | None = None,
              on_row: Callable[[dict], None] | None = None) -> dict:
    """Run a study grid on dask.distributed and write ``study.csv``, ``results.json`` and ``report.html``.

    Parameters
    ----------
    out_dir : folder
        Where the outputs go (created; existing files of the same names are
        replaced atomically).
    presets, methods, lens_models, seeds, datasets
        The grid (see :func:`study_cells`); ``presets=None`` means
        ``["10mm-5.9"]`` without ``datasets`` and none with them.
    n_workers : int
        Worker processes of the LocalCluster (one thread each); ignored with ``scheduler``.
    scheduler : str, optional
        Address of an existing dask scheduler (``tcp://host:8786``).
    quick : bool
        Smaller simulated datasets (``simulate_perspective(quick=True)``).
    work_dir : folder, optional
        The simulation cache; ``out_dir/datasets`` by default.
    calibrate_opts, simulate_opts : dict, optional
        Passed to ``calibrate_dataset`` / ``simulate_perspective`` (e.g.
        ``{"grid": (2, 2), "zhang_views": 4}``); the cache key includes them.

    Returns
    -------
    dict
        ``{"rows", "csv", "wall_s", "compute_s" (submission to last result, no
        cluster start), "cluster_start_s", "n_workers", "scheduler", "n_cells",
        "n_failed", "work_dir"}``.
    """
    from distributed import Client, LocalCluster

    if int(n_workers) < 1:
        raise InputError(f"n_workers: expected at least 1, got {n_workers}")
    if presets is None:
        presets = [] if datasets else ["10mm-5.9"]
    cells = study_cells(presets, methods, lens_models, seeds, datasets)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(work_dir) if work_dir is not None else out / "datasets"
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cluster = None
    client = None
    rows: list[dict] = []
    try:
        # inside the try: an interruption while the cluster starts still shuts its workers down
        if scheduler:
            client = _connect(scheduler)
        else:
            # no fixed dashboard port (":0" picks a free one); worker shutdown chatter is not the user's business:
            # every cell's error is in its row
            with _signals_deferred():  # a signal while the cluster starts: shut it down once it is up
                cluster = LocalCluster(n_workers=int(n_workers), threads_per_worker=1, processes=True,
                                       dashboard_address=":0", silence_logs=50)
                client = Client(cluster)
        t_ready = time.perf_counter()
        n_used = len(client.scheduler_info().get("workers", {}))
        sims: dict[tuple, Any] = {}
        futures = []
        for i, c in enumerate(cells):
            sim = None
            if c["dataset"] is None:
                key = (c["preset"], c["seed"])
                if key not in sims:
                    sims[key] = client.submit(
                        simulate_cached, c["preset"], c["seed"], str(work), quick, simulate_opts,
                        key=f"simulate-{_dataset_key(c['preset'], c['seed'], quick, simulate_opts)}-{os.getpid()}-{t0}",
                        pure=False)
                sim = sims[key]
            futures.append(client.submit(run_cell, c, sim, calibrate_opts, key=f"cell-{i}-{os.getpid()}-{t0}",
                                         pure=False))
        index = {f.key: i for i, f in enumerate(futures)}
        done: dict[int, dict] = {}
        for fut in _progress_iter(futures, len(futures), progress, f"study: {len(cells)} cells"):
            i = index[fut.key]
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - a worker died: still a recorded row
                c = cells[i]
                row = {k: c.get(k) for k in ("preset", "dataset", "lens_mm", "spacer_mm", "method", "lens_model",
                                             "seed")}
                row.update(status="failed", error=_error_text(exc), time_s=float("nan"))
            done[i] = row
            if on_row is not None:
                on_row(row)
        rows = [done[i] for i in range(len(cells))]
        t_done = time.perf_counter()
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        elif not scheduler:
            _forget_half_started_cluster()
    wall = time.perf_counter() - t0
    csv_path = out / "study.csv"
    with atomic_write(csv_path, "w") as fh:
        fh.write(rows_to_csv(rows))
    study = {"rows": rows, "csv": str(csv_path), "wall_s": wall, "compute_s": t_done - t_ready,
             "cluster_start_s": t_ready - t0, "n_workers": n_used,
             "scheduler": scheduler or "LocalCluster", "n_cells": len(rows),
             "n_failed": sum(r.get("status") != "ok" for r in rows), "work_dir": str(work)}
    from datetime import datetime, timezone

    results = {"microcal_results": 1, "title": "microcal study",
               "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"), "study": study}
    write_json(out / "results.json", results)
    if report:
        write_report(results, out / "report.html")
        study["report"] = str(out / "report.html")
    return study
