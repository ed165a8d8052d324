"""The design-space study's tables: per configuration, model and horizon,
the median J and J_follow with their intervals, failures and limit margins,
the RBFN / quadratic ratio and the horizon a user needs.

A *case result* is a plain dict per configuration (written by
``sims.study`` into study.json): the case's fields (name, panel, amplitude,
h, u_max, v_ref, slope), ``validation`` (run on the check seeds),
``feasible``, ``status`` ("done", "infeasible" or "error"), ``reason``
(None when feasible), and, for a configuration that ran, what
:func:`summarize_case` adds.  Intervals follow docs/scenario.md, "The
paper's claims": each surface's replicas pooled by their median, bootstrap
95 % intervals of the median over the surfaces (:mod:`jaxsf.report.claims`).
"""
from __future__ import annotations

import csv
import io
import math
from typing import Dict, List, Optional, Sequence

import numpy as np

from jaxsf.report.claims import LABELS, bootstrap_median, paired, pooled, ratio_entry

# The needed horizon: the shortest N whose median J_follow is within NEED_TOL
# of the model's value at REF_HORIZON (or the longest horizon run, if shorter).
NEED_TOL = 0.10
REF_HORIZON = 50
HEAT_HORIZONS = (10, 20, 50)


def _interval(values) -> Dict:
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if v.size == 0:
        return {"median": None, "lo": None, "hi": None}
    med, lo, hi = bootstrap_median(v)
    return {"median": med, "lo": lo, "hi": hi}


def ref_horizon(horizons: Sequence[int]) -> int:
    """The horizon the needed horizon is measured against: REF_HORIZON, or the longest run if shorter."""
    return REF_HORIZON if REF_HORIZON in horizons else max(horizons)


def needed_horizon(medians: Dict[int, float], tol: float = NEED_TOL) -> Optional[int]:
    """The shortest horizon N of ``medians`` ({N: median J_follow}) with
    median J_follow(N) <= (1 + tol) J_follow(ref), ref = :func:`ref_horizon`;
    None when the reference is missing or not finite."""
    hs = sorted(medians)
    if not hs:
        return None
    ref = medians.get(ref_horizon(hs))
    if ref is None or not math.isfinite(ref):
        return None
    # The reference itself always qualifies (J_follow >= 0).
    return min(n for n in hs if math.isfinite(medians[n]) and medians[n] <= (1.0 + tol) * ref)


def summarize_case(records: Sequence[Dict], u_max: float, qd_max: float, q_max: float,
                   failures) -> Dict:
    """What one finished configuration adds to its case result: ``rows``
    (per model and horizon: runs, J and J_follow {median, lo, hi} over the
    surfaces, failures and their kinds, the smallest limit margins
    u_max - max|u|, qd_max - max|qdot|, q_max - max|q| over the runs),
    ``ratios`` (per horizon, median J_rbfn / J_quad and J_follow ratio with
    their intervals and verdicts), ``needed_horizon`` ({model: N},
    :func:`needed_horizon`) and ``failures`` (runs per kind).
    ``failures(rec)`` lists a run's failure kinds
    (:func:`jaxsf.sweep.study.run_failures`)."""
    records = [dict(r, replica=r.get("replica", 0)) for r in records]
    models = [m for m in LABELS if any(r["model"] == m for r in records)]
    horizons = sorted({int(r["horizon"]) for r in records})
    tables = {m: pooled(records, m) for m in ("J", "J_follow")}
    rows, kinds_all = [], {}
    for m in models:
        for n in horizons:
            rs = [r for r in records if r["model"] == m and int(r["horizon"]) == n]
            kinds: Dict[str, int] = {}
            for r in rs:
                for f in failures(r):
                    kinds[f] = kinds.get(f, 0) + 1
                    kinds_all[f] = kinds_all.get(f, 0) + 1
            rows.append({"model": m, "horizon": n, "runs": len(rs),
                         "J": _interval(list(tables["J"].get((m, n), {}).values())),
                         "J_follow": _interval(list(tables["J_follow"].get((m, n), {}).values())),
                         "failures": sum(1 for r in rs if failures(r)), "failure_kinds": kinds,
                         "u_margin": u_max - max(r["max_abs_u"] for r in rs),
                         "qd_margin": qd_max - max(r["max_abs_qd"] for r in rs),
                         "q_margin": q_max - max(r["max_abs_q"] for r in rs)})
    ratios = []
    if {"rbfn", "quadratic"} <= set(models):
        for n in horizons:
            ratios.append({"N": n, **{m: ratio_entry(paired(tables[m], ("rbfn", n), ("quadratic", n)))
                                      for m in ("J", "J_follow")}})
    med = {m: {r["horizon"]: (np.nan if r["J_follow"]["median"] is None else r["J_follow"]["median"])
               for r in rows if r["model"] == m} for m in models}
    return {"rows": rows, "ratios": ratios, "needed_horizon": {m: needed_horizon(med[m]) for m in models},
            "ref_horizon": ref_horizon(horizons), "failures": kinds_all}


def ratio_at(case: Dict, n: int, metric: str = "J_follow") -> Optional[Dict]:
    """The case's RBFN / quadratic ratio entry at horizon ``n`` (None if absent)."""
    for r in case.get("ratios") or []:
        if r["N"] == n:
            return r[metric]
    return None


def heat_horizons(cases: Sequence[Dict]) -> List[int]:
    """The heat maps' horizons: those of :data:`HEAT_HORIZONS` the cases
    ran, else the longest horizon any ran."""
    ran = sorted({r["N"] for c in cases for r in c.get("ratios") or []})
    picked = [n for n in HEAT_HORIZONS if n in ran]
    return picked or ran[-1:]


CSV_COLUMNS = ["config", "validation", "panel", "amplitude", "h", "u_max", "v_ref", "feasible", "status", "reason",
               "model", "horizon", "runs", "failures", "J_median", "J_lo", "J_hi", "J_follow_median", "J_follow_lo",
               "J_follow_hi", "rbfn_over_quad_J_follow_median", "rbfn_over_quad_J_follow_lo",
               "rbfn_over_quad_J_follow_hi", "rbfn_over_quad_J_follow_verdict", "u_margin", "qd_margin", "q_margin",
               "needed_horizon"]


def study_csv(cases: Sequence[Dict]) -> str:
    """study.csv: one row per configuration, model and horizon; one row with
    the reason for a configuration that did not run."""
    b = io.StringIO()
    w = csv.writer(b)
    w.writerow(CSV_COLUMNS)
    for c in cases:
        head = [c["name"], c["validation"], c["panel"], c["amplitude"], c["h"], c["u_max"], c["v_ref"],
                c["feasible"], c["status"], c["reason"] or ""]
        if not c.get("rows"):
            w.writerow(head + [""] * (len(CSV_COLUMNS) - len(head)))
            continue
        for r in c["rows"]:
            ratio = ratio_at(c, r["horizon"]) or {}
            w.writerow(head + [r["model"], r["horizon"], r["runs"], r["failures"],
                               *[r["J"][k] for k in ("median", "lo", "hi")],
                               *[r["J_follow"][k] for k in ("median", "lo", "hi")],
                               *[ratio.get(k) for k in ("median", "lo", "hi", "verdict")],
                               r["u_margin"], r["qd_margin"], r["q_margin"], c["needed_horizon"].get(r["model"])])
    return b.getvalue()


def _f(x, fmt=".3g") -> str:
    return "-" if x is None else format(x, fmt)


def markdown(cases: Sequence[Dict], heuristic: Optional[Dict]) -> str:
    """study.md: per configuration its verdict, time and needed horizons,
    the RBFN / quadratic ratios at the heat maps' horizons, and the rule."""
    hs = heat_horizons(cases)
    models = [m for m in LABELS if any(m in (c.get("needed_horizon") or {}) for c in cases)]
    out = ["# The design-space study", "",
           "| configuration | seeds | a [m] | h [m] | u_max | v [m/s] | follows | time [s] | "
           + " | ".join(f"needed N ({LABELS[m]})" for m in models) + " | "
           + " | ".join(f"RBFN/quad J_follow N = {n}" for n in hs) + " |",
           "|" + "---|" * (8 + len(models) + len(hs))]
    for c in cases:
        seeds = c.get("seeds") or []
        srange = f"{seeds[0]}..{seeds[-1]}" if seeds else "-"
        follows = "yes" if c["feasible"] else f"no: {c['reason']}"
        need = [str((c.get("needed_horizon") or {}).get(m, "-")) for m in models]
        rat = []
        for n in hs:
            e = ratio_at(c, n)
            rat.append("-" if not e or e["median"] is None else
                       f"{e['median']:.2f} [{e['lo']:.2f}, {e['hi']:.2f}]" + ("" if e["verdict"] != "undecided" else " ?"))
        out.append(f"| {c['name']} | {srange} | {c['amplitude']:g} | {c['h']:g} | {c['u_max']:g} | {c['v_ref']:g} | "
                   f"{follows} | {_f(c.get('compute_s'), '.1f')} | " + " | ".join(need) + " | " + " | ".join(rat) + " |")
    out += ["", "'?': the interval contains 1 (undecided).  Needed N: the shortest horizon whose median J_follow is "
            f"within {100 * NEED_TOL:g} % of the model's value at N = {REF_HORIZON} (or the longest horizon run)."]
    if heuristic:
        out += ["", "## The heuristic", "", heuristic["text"]]
    return "\n".join(out) + "\n"
