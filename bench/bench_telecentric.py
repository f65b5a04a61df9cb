"""Telecentric system end to end on the full simulated bench (Q Sec. IV): every calibration figure against truth, Table I for the ball-calibrated system beside the active-motion baseline and the planar-plate route.

Usage::

    PYTHONPATH=src python bench/bench_telecentric.py            # full set, seed 0 (simulates into a temp dir)
    PYTHONPATH=src python bench/bench_telecentric.py --data DIR # reuse a dataset written by `microcal simulate telecentric`
    PYTHONPATH=src python bench/bench_telecentric.py --quick    # the quick set the tests use
    PYTHONPATH=src python bench/bench_telecentric.py --json out.json
    PYTHONPATH=src python bench/bench_telecentric.py --quick --ideal --wobble-um 0.2   # sensitivity on the ideal bench: Q-like stage wobble
    PYTHONPATH=src python bench/bench_telecentric.py --quick --ideal --gap-um 2        # sensitivity on the ideal bench: 2 um glue gap
    PYTHONPATH=src python bench/bench_telecentric.py --quick --ideal           # the earlier bench, without the named error sources
    PYTHONPATH=src python bench/bench_telecentric.py --quick --no-plate        # skip the planar-plate route

Peer runs in the same process, on the same simulated bench and its error
sources: the active-motion baseline (Q IV.E) on the same images, and the
planar-plate route (plate intrinsics, distortion and offsets, Q's two-ball
rotation, the same Table I images); the side-by-side Table I prints the
ratios balls / active motion and plate / balls.  The cameras related
through one plate both see (no balls at all) are printed beside Q's
two-ball rotation, with the ratio of the rotation errors.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from microcal.pipeline.telecentric import run_telecentric  # noqa: E402
from microcal.simulate.telecentric import simulate_telecentric  # noqa: E402


def _rows(a, res, n_img, t_sim, t_run):
    """The figure rows (name, measured, target, status) of the ball route and its active-motion peer."""
    c = res["truth_comparison"]
    rows = []

    def row(name, value, target, ok):
        rows.append((name, value, target, "met" if ok else "MISSED"))

    ideal = a.ideal
    # the accuracy targets of the calibration steps hold on the ideal bench; on the default bench they are figures
    tgt = (lambda t: t) if ideal else (lambda t: "(info; ideal: " + t + ")")
    okk = (lambda ok: ok) if ideal else (lambda ok: True)
    for cam in ("1", "2"):
        row(f"alpha cam{cam} rel. error", f"{c[f'alpha_rel_error_cam{cam}']:+.2e}", tgt("|.| <= 1e-4"), okk(abs(c[f"alpha_rel_error_cam{cam}"]) <= 1e-4))
        row(f"beta cam{cam} rel. error", f"{c[f'beta_rel_error_cam{cam}']:+.2e}", tgt("|.| <= 1e-4"), okk(abs(c[f"beta_rel_error_cam{cam}"]) <= 1e-4))
        row(f"gamma cam{cam} abs. error px/um", f"{c[f'gamma_abs_error_cam{cam}']:+.2e}", tgt("|.| <= 1e-5"), okk(abs(c[f"gamma_abs_error_cam{cam}"]) <= 1e-5))
    for k, v in res["dof"].items():
        row(f"DOF {k} fit / Q-count / true um", f"{v['dof_fit_um']:.1f} / {v['dof_um']:.0f} / {v['true_dof_um']:.0f}", "within 50 um", abs(v["dof_fit_um"] - v["true_dof_um"]) <= 50)
        row(f"best focus {k} error um", f"{v['best_focus_um'] - v['true_best_focus_um']:+.2f}", "(info)", True)
    for cam in ("1", "2"):
        o = res["offset"][cam]
        row(f"offset cam{cam} rel. error", f"{100 * c[f'offset_rel_error_cam{cam}']:.2f} % (est {o['offset_px_per_um'][0]:.6g}, {o['offset_px_per_um'][1]:.6g}; RMS {o['rms_px'][0]:.4f}, {o['rms_px'][1]:.4f} px)", tgt("<= 2 %"), okk(c[f"offset_rel_error_cam{cam}"] <= 0.02))
    r = res["rotation"]
    row("rotation error deg (vector LM)", f"{c['rotation_error_deg']:.4f} (1-sigma {r['angle_std_deg']:.4f})", tgt("<= 0.05"), okk(c["rotation_error_deg"] <= 0.05))
    row("rotation error deg (Kabsch)", f"{c['rotation_error_deg_kabsch']:.4f}", tgt("<= 0.05"), okk(c["rotation_error_deg_kabsch"] <= 0.05))
    row("rotation error deg (Q LM, Eqs. 21-22)", f"{c['rotation_error_deg_q_lm']:.4f}", "(info)", True)
    row("euler deg omega, phi, kappa", ", ".join(f"{x:.4f}" for x in r["euler_deg"]), "Q: 91.0107, -0.167998, -90.6705", True)
    row("E (Q Eq. 21)", f"{r['E']:.2e}", "Q: 9.0e-9", True)
    m = res["measure"]
    if ideal:
        row("Table I max |e_l| um, ball-calibrated (vs actual moves)", f"{m['max_abs_e_l_um']:.3f}", "<= 2", m["max_abs_e_l_um"] <= 2)
        row("Table I max |e_psi| deg, ball-calibrated (vs actual)", f"{m['max_abs_e_psi_deg']:.4f}", "<= 0.06", m["max_abs_e_psi_deg"] <= 0.06)
    else:
        row("Table I max |e_l| um, ball-calibrated (vs actual moves)", f"{m['max_abs_e_l_um']:.3f}", "(info: the method's own error)", True)
        row("Table I max |e_psi| deg, ball-calibrated (vs actual)", f"{m['max_abs_e_psi_deg']:.4f}", "(info)", True)
    row("Table I max |e_l| um, active-motion peer (vs actual)", f"{m['baseline_max_abs_e_l_um']:.3f}", "(peer)", True)
    row("Table I max |e_psi| deg, active-motion peer (vs actual)", f"{m['baseline_max_abs_e_psi_deg']:.4f}", "(peer)", True)
    # Q Table I's reference: the commanded moves
    cl, cp = m["commanded_max_abs_e_l_um"], m["commanded_max_abs_e_psi_deg"]
    bl, bp = m["commanded_baseline_max_abs_e_l_um"], m["commanded_baseline_max_abs_e_psi_deg"]
    if ideal:
        row("Q Table I max |e_l| um, balls (vs commanded)", f"{cl:.3f}", "(info; Q: 7.3)", True)
        row("Q Table I max |e_psi| deg, balls (vs commanded)", f"{cp:.4f}", "(info; Q: 0.27)", True)
        row("Q Table I max |e_l| um, active motion (vs commanded)", f"{bl:.3f}", "(info; Q: 2.2)", True)
        row("Q Table I max |e_psi| deg, active motion (vs cmd.)", f"{bp:.4f}", "(info; Q: 0.06)", True)
    else:
        row("Q Table I max |e_l| um, balls (vs commanded)", f"{cl:.3f}", "Q's range 1..10 (Q: 7.3)", 1.0 <= cl <= 10.0)
        row("Q Table I max |e_psi| deg, balls (vs commanded)", f"{cp:.4f}", "Q's range 0.03..0.5 (Q: 0.27)", 0.03 <= cp <= 0.5)
        row("Q Table I max |e_l| um, active motion (vs commanded)", f"{bl:.3f}", "about 2: 1..4 (Q: 2.2)", 1.0 <= bl <= 4.0)
        row("Q Table I max |e_psi| deg, active motion (vs cmd.)", f"{bp:.4f}", "Q's range 0.01..0.2 (Q: 0.06)", 0.01 <= bp <= 0.2)
    row("ratio balls / active motion, max |e_l| (vs commanded)", f"{cl / bl:.3f}", "(info; Q: 3.3)", True)
    row("ratio balls / active motion, max |e_psi| (vs commanded)", f"{cp / bp:.3f}", "(info; Q: 4.5)", True)
    row("images", str(n_img), "", True)
    row("simulate s / run s / run s per image", f"{t_sim:.1f} / {t_run:.1f} / {t_run / n_img:.2f}", "(info)", True)
    return rows


def _print_balls(a, rows, m):
    """The figure rows and Table I of the ball route."""
    ideal = a.ideal
    w = max(len(x[0]) for x in rows)
    w2 = max(len(x[1]) for x in rows)
    bench = "ideal bench (no named error sources)" if ideal else "default bench (error sources on)"
    print(f"\nTelecentric system, {'quick' if a.quick else 'full'} simulated set, seed {a.seed}, {bench}, wobble override {a.wobble_um} um, two-ball gap override {a.gap_um} um")
    print(f"{'figure':<{w}}  {'measured':<{w2}}  {'target':<32} status")
    for n, v, t, s in rows:
        print(f"{n:<{w}}  {v:<{w2}}  {t:<32} {s}")
    print("\nQ Table I: 3D vectors (reference: " + m["reference"] + ")")
    print(f"{'true um':>28} {'measured (ball) um':>30} {'e_l':>7} {'e_psi':>8} | {'e_l peer':>8} {'e_psi peer':>10} | vs commanded: {'e_l':>7} {'e_l peer':>8}")
    for v in m["vectors"]:
        f = lambda x: "[" + ", ".join(f"{y:7.1f}" for y in x) + "]"  # noqa: E731
        ep = "-" if v["e_psi_deg"] is None else f"{v['e_psi_deg']:+.4f}"
        epb = "-" if v.get("baseline_e_psi_deg") is None else f"{v['baseline_e_psi_deg']:+.4f}"
        print(f"{f(v['true_um']):>28} {f(v['measured_um']):>30} {v['e_l_um']:+7.3f} {ep:>8} | {v['baseline_e_l_um']:+8.3f} {epb:>10} | {'':14}{v['commanded_e_l_um']:+7.3f} {v['commanded_baseline_e_l_um']:+8.3f}")


def _plate_section(a, data, m, c):
    """The planar-plate route on the same dataset, side by side with the balls and active motion (None if skipped)."""
    cl, cp = m["commanded_max_abs_e_l_um"], m["commanded_max_abs_e_psi_deg"]
    bl, bp = m["commanded_baseline_max_abs_e_l_um"], m["commanded_baseline_max_abs_e_psi_deg"]
    pl = None
    has_plate = any(im.get("role") == "plate" for im in json.loads((Path(data) / "dataset.json").read_text())["images"])
    if has_plate and not a.no_plate:
        from microcal.pipeline.telecentric_plate import run_plate_route

        t0 = time.perf_counter()
        pl = run_plate_route(data, progress=lambda s: print("  plate:", s, file=sys.stderr))
        t_pl = time.perf_counter() - t0
        pc = pl["truth_comparison"]
        pm = pl["measure"]
        prow = []
        for cam in ("1", "2"):
            prow.append((f"plate cam{cam} alpha / beta rel., gamma / alpha", f"{pc[f'alpha_rel_error_cam{cam}']:+.2e} / {pc[f'beta_rel_error_cam{cam}']:+.2e}, {pc[f'gamma_rel_alpha_error_cam{cam}']:+.2e}"))
            prow.append((f"plate cam{cam} k1 error (in sd)", f"{pc[f'k1_error_cam{cam}']:+.2e} ({pc[f'k1_error_sd_cam{cam}']:+.2f} sd)"))
            prow.append((f"plate cam{cam} offset rel. error", f"{100 * pc[f'offset_rel_error_cam{cam}']:.2f} %"))
            prow.append((f"plate cam{cam} tilt signs right / poses, max pose error deg", f"{pc[f'tilt_signs_correct_cam{cam}']} / {pc[f'tilt_signs_total_cam{cam}']}, {pc[f'pose_error_deg_max_cam{cam}']:.4f}"))
        prow.append(("plate route rotation error deg (Q's two-ball object)", f"{pc['rotation_error_deg']:.4f}"))
        sh = pl.get("shared_plate")
        if sh is not None:
            prow.append(("shared plate rotation error deg (one plate seen by both)", f"{pc['shared_plate_rotation_error_deg']:.4f} (pose scatter {sh['angle_rms_deg']:.4f}, {sh['n_poses']} poses)"))
            prow.append(("ratio rotation error shared plate / two-ball (plate intrinsics)", f"{pc['shared_plate_rotation_error_deg'] / max(pc['rotation_error_deg'], 1e-12):.3f}"))
            prow.append(("ratio rotation error shared plate / two-ball (ball route)", f"{pc['shared_plate_rotation_error_deg'] / max(c['rotation_error_deg'], 1e-12):.3f}"))
            prow.append(("shared plate translation error um: common axis / cam1 depth / cam2 depth",
                         f"{pc['shared_plate_t_error_um_common']:+.3f} / {pc['shared_plate_t_error_um_camera_1s_depth']:+.2f} / {pc['shared_plate_t_error_um_camera_2s_depth']:+.2f} (depths: from focus only)"))
        prow.append(("plate route s", f"{t_pl:.1f}"))
        print("\nPlanar plate route (same bench, same two-ball and Table I images)")
        ww = max(len(x[0]) for x in prow)
        for n, v in prow:
            print(f"{n:<{ww}}  {v}")
        print("\nSide by side, Q Table I against the commanded moves (Q's reference); in brackets against the actual moves")
        print(f"{'commanded um':>26} | {'e_l balls':>9} {'e_l plate':>9} {'e_l active':>10} | {'e_psi balls':>11} {'e_psi plate':>11} {'e_psi active':>12}")
        for v, q in zip(m["vectors"], pm["vectors"]):
            f = lambda x: "[" + ", ".join(f"{y:6.0f}" for y in x) + "]"  # noqa: E731
            g = lambda x: "-" if x is None else f"{x:+.4f}"  # noqa: E731
            print(f"{f(v['commanded_um']):>26} | {v['commanded_e_l_um']:+9.3f} {q['commanded_e_l_um']:+9.3f} {v['commanded_baseline_e_l_um']:+10.3f} | "
                  f"{g(v['commanded_e_psi_deg']):>11} {g(q['commanded_e_psi_deg']):>11} {g(v['commanded_baseline_e_psi_deg']):>12}")
        print(f"{'max |.|':>26} | {cl:9.3f} {pm['commanded_max_abs_e_l_um']:9.3f} {bl:10.3f} | {cp:11.4f} {pm['commanded_max_abs_e_psi_deg']:11.4f} {bp:12.4f}")
        print(f"{'(vs actual moves)':>26} | {m['max_abs_e_l_um']:9.3f} {pm['max_abs_e_l_um']:9.3f} {m['baseline_max_abs_e_l_um']:10.3f} | "
              f"{m['max_abs_e_psi_deg']:11.4f} {pm['max_abs_e_psi_deg']:11.4f} {m['baseline_max_abs_e_psi_deg']:12.4f}")
        ps = pl.get("measure_shared_plate")
        if ps is not None:
            print(f"{'shared plate (all from plates)':>26} | e_l max {ps['commanded_max_abs_e_l_um']:.3f} (vs actual {ps['max_abs_e_l_um']:.3f}) um, "
                  f"e_psi max {ps['commanded_max_abs_e_psi_deg']:.4f} (vs actual {ps['max_abs_e_psi_deg']:.4f}) deg; "
                  f"ratio to plate + two-ball, max |e_l| vs actual {ps['max_abs_e_l_um'] / pm['max_abs_e_l_um']:.3f}")
        print(f"ratios, max |e_l| vs commanded: plate / balls {pm['commanded_max_abs_e_l_um'] / cl:.3f}, balls / active {cl / bl:.3f}, plate / active {pm['commanded_max_abs_e_l_um'] / bl:.3f}")
        print(f"ratios, max |e_l| vs actual:    plate / balls {pm['max_abs_e_l_um'] / m['max_abs_e_l_um']:.3f}, balls / active {m['max_abs_e_l_um'] / m['baseline_max_abs_e_l_um']:.3f}, "
              f"plate / active {pm['max_abs_e_l_um'] / m['baseline_max_abs_e_l_um']:.3f}")
    return pl


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--ideal", action="store_true", help="the earlier bench without the named error sources")
    ap.add_argument("--no-plate", action="store_true", help="skip the planar-plate route")
    ap.add_argument("--gap-um", type=float, default=None, help="override the glue gap between the two balls (sensitivity run)")
    ap.add_argument("--wobble-um", type=float, default=None, help="override the lateral focus-stage error (sensitivity run)")
    a = ap.parse_args(argv)
    tmp = None
    t0 = time.perf_counter()
    if a.data is None:
        tmp = tempfile.TemporaryDirectory()
        data = simulate_telecentric(Path(tmp.name) / "tele", seed=a.seed, quick=a.quick, ideal=a.ideal, stage_wobble_um=a.wobble_um, two_ball_gap_um=a.gap_um, plate=not a.no_plate, progress=lambda s: print("  sim:", s, file=sys.stderr))
    else:
        data = a.data
    t_sim = time.perf_counter() - t0
    n_img = len(json.loads((Path(data) / "dataset.json").read_text())["images"])
    t0 = time.perf_counter()
    res = run_telecentric(data, progress=lambda s: print("  run:", s, file=sys.stderr))
    t_run = time.perf_counter() - t0
    c = res["truth_comparison"]
    rows = _rows(a, res, n_img, t_sim, t_run)
    m = res["measure"]
    _print_balls(a, rows, m)
    pl = _plate_section(a, data, m, c)
    missed = [x for x in rows if x[3] == "MISSED"]
    print(f"\n{len(rows) - len(missed)} of {len(rows)} rows met; missed: {', '.join(x[0] for x in missed) or 'none'}")
    if a.json:
        a.json.write_text(json.dumps({"balls": res, "plate": pl}))
    if tmp is not None:
        tmp.cleanup()
    return 0 if not missed else 1


if __name__ == "__main__":
    sys.exit(main())
