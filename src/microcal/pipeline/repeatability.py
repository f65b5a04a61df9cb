"""``microcal repeatability``: several ``microcal inspect`` outputs of one
board -> each deposit's spread over them and the pooled repeatability,
against the uncertainties the runs stated
(:mod:`microcal.inspect.repeatability`)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from microcal.errors import InputError

#: What ``microcal repeatability`` writes.
OUTPUT_FILES = ("repeatability.json", "repeatability.csv")


def _read_run(d) -> tuple[list, dict, dict | None]:
    p = Path(d)
    f = p / "deposits.json" if p.is_dir() else p
    if not f.is_file():
        raise InputError(f"{f}: not found; expected a folder written by `microcal inspect` (its deposits.json)")
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{f}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("model") != "inspection" or not isinstance(doc.get("deposits"), list):
        raise InputError(f"{f}: expected the deposits.json of `microcal inspect` (model 'inspection' with a "
                         "'deposits' list)")
    for n, r in enumerate(doc["deposits"]):
        for k in ("id", "volume_nominal_nl", "flags", "volume_pct", "height_max_um", "centroid_x_mm",
                  "centroid_y_mm"):
            if not isinstance(r, dict) or k not in r:
                raise InputError(f"{f}: deposits[{n}]: missing key {k!r}")
    return doc["deposits"], doc.get("thresholds") or {}, doc.get("placement")


def repeatability_study(inspections, out_dir=None) -> dict:
    """The repeatability of the inspections ``inspections`` (folders written
    by ``microcal inspect``, or their deposits.json), written to
    ``out_dir`` (:data:`OUTPUT_FILES`, never over an existing file) when
    given.  The volume window is the runs' own (their thresholds), which
    must agree."""
    from microcal.inspect.repeatability import placement_spread, repeatability
    from microcal.io import atomic_write, output_folder, write_json
    from microcal.pipeline.inspect import check_output_folder

    names = [str(d) for d in inspections]
    runs, wins, places = [], [], []
    for d in inspections:
        rows, th, pl = _read_run(d)
        runs.append(rows)
        places.append(pl)
        wins.append((float(th.get("insufficient_pct", 50.0)), float(th.get("excess_pct", 150.0))))
    if len(set(wins)) > 1:
        k = next(k for k, w in enumerate(wins) if w != wins[0])
        raise InputError(f"{names[k]}: its volume window {wins[k][0]:g}-{wins[k][1]:g} % is not that of {names[0]} "
                         f"({wins[0][0]:g}-{wins[0][1]:g} %): judge the runs alike")
    res = repeatability(runs, names, window_pct=wins[0] if wins else (50.0, 150.0))
    spread = placement_spread(places)
    if spread is not None:
        res["placement"] = spread
    if out_dir is not None:
        out = output_folder(check_output_folder(out_dir, OUTPUT_FILES))
        write_json(out / "repeatability.json", {"model": "repeatability", "version": 1, **res}, overwrite=False)
        keys = ["id", "volume_nominal_nl", "n", "mean_volume_pct", "sd_volume_pct", "u_volume_random_pct",
                "sd_height_um", "sd_centroid_um", "flags"]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(keys)
        for r in res["deposits"]:
            w.writerow([" | ".join(";".join(f) or "-" for f in r["flags"]) if k == "flags" else r[k] for k in keys])
        with atomic_write(out / "repeatability.csv", overwrite=False) as fh:
            fh.write(buf.getvalue())
    return res
