"""The sweep's tables: results CSV and the plant comparison.

Inputs are plain run records (dicts, :func:`jaxsf.sweep.store.run_record`).
"""
from __future__ import annotations

import csv
import io
from typing import Dict, List, Optional, Sequence

import numpy as np

CSV_COLUMNS = ["model", "horizon", "seed", "replica", "J", "J_follow", "rms_e1", "rms_e2", "rms_e3", "rms_e4", "rms_e5", "max_abs_u",
               "max_abs_qd", "max_abs_q", "n_converged", "n_max_iter", "n_nonfinite", "n_infeasible_start",
               "fallbacks", "mean_iterations", "max_iterations", "max_kkt"]


def results_csv(records: Sequence[Dict]) -> str:
    """The results table as CSV text (one row per run)."""
    b = io.StringIO()
    w = csv.writer(b)
    w.writerow(CSV_COLUMNS)
    for r in records:
        w.writerow([r["model"], r["horizon"], r["seed"], r.get("replica", 0), repr(r["J"]), repr(r["J_follow"]),
                    *[repr(v) for v in r["rms_e"]],
                    repr(r["max_abs_u"]), repr(r["max_abs_qd"]), repr(r["max_abs_q"]), *r["status_counts"],
                    r["fallbacks"], repr(r["mean_iterations"]), r["max_iterations"], repr(r["max_kkt"])])
    return b.getvalue()


def plant_comparison(ideal: Sequence[Dict], dynamic: Sequence[Dict], torque_limits: Sequence[float],
                     reference: Optional[Sequence[Dict]] = None) -> List[Dict]:
    """Per (model, horizon): J of the dynamic plant against the ideal one (and,
    if given, of the ideal plant against the ``reference`` plant, e.g. the
    double integrator), and the peak joint torques of the dynamic plant.

    Runs are matched by (model, horizon, seed); ratios are J_a / J_b per run.
    Returns rows with medians over the seeds, min/max ratios, the largest peak
    torque per joint over the seeds (N m, 6 values) and its largest fraction of
    the joint's limit.
    """
    key = lambda r: (r["model"], r["horizon"], r["seed"])  # noqa: E731
    idl = {key(r): r for r in ideal}
    dyn = {key(r): r for r in dynamic}
    ref = {key(r): r for r in reference} if reference is not None else {}
    lim = np.asarray(torque_limits, dtype=float)
    rows = []
    for m, n in sorted({(k[0], k[1]) for k in idl if k in dyn}, key=lambda t: (t[0], t[1])):
        seeds = sorted(k[2] for k in idl if k[:2] == (m, n) and k in dyn)
        Ji = np.array([idl[(m, n, s)]["J"] for s in seeds])
        Jd = np.array([dyn[(m, n, s)]["J"] for s in seeds])
        tau = np.array([[np.nan if v is None else v for v in dyn[(m, n, s)]["peak_torque"]] for s in seeds], float)
        # A joint without any torque record (plants that report none) stays NaN.
        peak = np.array([np.nanmax(c) if np.any(np.isfinite(c)) else np.nan for c in tau.T])
        row = dict(model=m, horizon=n, n_runs=len(seeds), J_ideal_median=float(np.median(Ji)),
                   J_dynamic_median=float(np.median(Jd)), dyn_over_ideal_median=float(np.median(Jd / Ji)),
                   dyn_over_ideal_min=float(np.min(Jd / Ji)), dyn_over_ideal_max=float(np.max(Jd / Ji)),
                   peak_torque=[float(v) for v in peak], peak_torque_fraction=float(np.nanmax(peak / lim)))
        rs = [s for s in seeds if (m, n, s) in ref]
        if rs:
            Jr = np.array([ref[(m, n, s)]["J"] for s in rs])
            Jir = np.array([idl[(m, n, s)]["J"] for s in rs])
            row.update(J_reference_median=float(np.median(Jr)), ideal_over_reference_median=float(np.median(Jir / Jr)),
                       ideal_over_reference_min=float(np.min(Jir / Jr)), ideal_over_reference_max=float(np.max(Jir / Jr)))
        rows.append(row)
    return rows


def plant_comparison_table(rows: Sequence[Dict]) -> str:
    """Plain-text table of :func:`plant_comparison` rows."""
    has_ref = any("J_reference_median" in r for r in rows)
    h = f"{'model':<13}{'N':>3} {'J ideal':>10} {'J dyn':>10} {'dyn/ideal med (min..max)':>27}"
    if has_ref:
        h += f" {'J ref':>10} {'ideal/ref med (min..max)':>26}"
    h += f"  {'peak |tau| per joint [N m]':<38} {'max tau/limit':>13}"
    lines = [h, "-" * len(h)]
    for r in rows:
        s = (f"{r['model']:<13}{r['horizon']:>3} {r['J_ideal_median']:>10.4e} {r['J_dynamic_median']:>10.4e} "
             f"{r['dyn_over_ideal_median']:>8.4f} ({r['dyn_over_ideal_min']:.3f}..{r['dyn_over_ideal_max']:.3f})")
        if has_ref:
            s += (f" {r.get('J_reference_median', float('nan')):>10.4e} {r.get('ideal_over_reference_median', float('nan')):>8.4f}"
                  f" ({r.get('ideal_over_reference_min', float('nan')):.3f}..{r.get('ideal_over_reference_max', float('nan')):.3f})")
        s += "  " + " ".join(f"{v:5.1f}" for v in r["peak_torque"]) + f" {r['peak_torque_fraction']:>13.3f}"
        lines.append(s)
    return "\n".join(lines)
