"""The paper's five claims judged on sweep records (docs/scenario.md, "The paper's claims").

Claims 1-3 are judged per horizon and per metric (J and J_follow) from
paired per-surface ratios: for each surface the replicas of a run are
pooled by their median, the ratio of two models (or two horizons) is taken
surface by surface, and the median of those ratios gets a bootstrap 95 %
interval (:data:`N_BOOT` resamples of the surfaces, a fresh
``numpy.random.default_rng(0)`` per interval).  An interval wholly below 1
decides for the claim, wholly above 1 against it; one that contains 1
decides nothing, so a rise of a median inside its interval never flips a
claim.

    claim 1  J_rbfn / J_quad                below 1: holds; above 1: reversed
    claim 2  J_gt / J_quad and J_gt / J_rbfn  both below 1: holds; either above 1: reversed
    claim 3  J(N_k+1) / J(N_k), per model     above 1: J rose (reversed); below 1: fell;
             diminishing returns: median over surfaces of
             (J(N_a) - J(N_m)) - (J(N_m) - J(N_b)) > 0 with (N_a, N_m, N_b) = (1, 15, 50)
    claim 4  every solve converged, no fallback, |u| and |qdot| within their limits
    claim 5  worst p95 MPC time < 10 ms, worst p95 estimator time < 5 ms

Everything here is numpy on plain record dicts (fields ``model``,
``horizon``, ``seed``, ``replica`` (0 if absent), ``J``, ``J_follow``,
``status_counts``, ``fallbacks``, ``max_abs_u``, ``max_abs_qd``).
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

METRICS = ("J", "J_follow")
N_BOOT = 10_000
LEVEL = 0.95
LABELS = {"quadratic": "quadratic", "rbfn": "RBFN", "ground_truth": "ground truth"}

HOLDS, REVERSED, UNDECIDED = "holds", "reversed", "undecided"


def pooled(records: Sequence[Dict], metric: str) -> Dict[Tuple[str, int], Dict[int, float]]:
    """{(model, horizon): {seed: median over the replicas of ``metric``}}."""
    acc: Dict[Tuple[str, int], Dict[int, List[float]]] = {}
    for r in records:
        acc.setdefault((r["model"], int(r["horizon"])), {}).setdefault(int(r["seed"]), []).append(float(r[metric]))
    return {k: {s: float(np.median(v)) for s, v in per.items()} for k, per in acc.items()}


def bootstrap_median(values, n_boot: int = N_BOOT, level: float = LEVEL) -> Tuple[float, float, float]:
    """(median, lo, hi): the median of ``values`` (1-D, finite) and the
    percentile bootstrap interval of the median at ``level`` (resampling
    the values with replacement ``n_boot`` times, rng = default_rng(0))."""
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"bootstrap_median needs a non-empty 1-D array, got shape {v.shape}")
    rng = np.random.default_rng(0)
    meds = np.median(v[rng.integers(0, v.size, size=(n_boot, v.size))], axis=1)
    a = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(meds, [a, 100.0 - a])
    return float(np.median(v)), float(lo), float(hi)


def below_one(lo: float, hi: float) -> str:
    """The verdict on "ratio < 1" of an interval [lo, hi]."""
    if hi < 1.0:
        return HOLDS
    if lo > 1.0:
        return REVERSED
    return UNDECIDED


def paired(table, num: Tuple[str, int], den: Tuple[str, int]) -> np.ndarray:
    """Per-surface ratios table[num][s] / table[den][s] over the surfaces both
    hold with finite values and a positive denominator (sorted by seed)."""
    a, b = table.get(num, {}), table.get(den, {})
    seeds = sorted(s for s in a if s in b and np.isfinite(a[s]) and np.isfinite(b[s]) and b[s] > 0)
    return np.array([a[s] / b[s] for s in seeds])


def ratio_entry(ratios: np.ndarray) -> Dict:
    """{n_surfaces, median, lo, hi, verdict} of a set of paired ratios."""
    if ratios.size == 0:
        return {"n_surfaces": 0, "median": None, "lo": None, "hi": None, "verdict": UNDECIDED}
    med, lo, hi = bootstrap_median(ratios)
    return {"n_surfaces": int(ratios.size), "median": med, "lo": lo, "hi": hi, "verdict": below_one(lo, hi)}


def _summary(verdicts: Sequence[str]) -> str:
    """HOLDS / REVERSED / UNDECIDED when every verdict agrees, MIXED otherwise."""
    v = set(verdicts)
    if len(v) == 1:
        return {HOLDS: "HOLDS", REVERSED: "REVERSED", UNDECIDED: "UNDECIDED"}[v.pop()]
    return "MIXED" if v else "n/a"


def _lists(entries: Sequence[Dict], key: str = "N") -> Dict[str, list]:
    return {w: [e[key] for e in entries if e["verdict"] == w] for w in (HOLDS, REVERSED, UNDECIDED)}


def claim1(table, horizons, metric: str) -> Dict:
    entries = [dict(N=n, **ratio_entry(paired(table, ("rbfn", n), ("quadratic", n)))) for n in horizons]
    return {"claim": 1, "text": "RBFN gives a lower J than the quadratic model", "metric": metric,
            "ratio": "J_rbfn / J_quad", "per_horizon": entries, **_lists(entries),
            "verdict": _summary([e["verdict"] for e in entries])}


def claim2(table, horizons, metric: str) -> Dict:
    entries = []
    for n in horizons:
        q = ratio_entry(paired(table, ("ground_truth", n), ("quadratic", n)))
        r = ratio_entry(paired(table, ("ground_truth", n), ("rbfn", n)))
        vs = {q["verdict"], r["verdict"]}
        v = REVERSED if REVERSED in vs else HOLDS if vs == {HOLDS} else UNDECIDED
        entries.append({"N": n, "gt_over_quad": q, "gt_over_rbfn": r, "verdict": v})
    return {"claim": 2, "text": "the ground truth gives the lowest J", "metric": metric,
            "ratio": "J_gt / J_quad and J_gt / J_rbfn", "per_horizon": entries, **_lists(entries),
            "verdict": _summary([e["verdict"] for e in entries])}


def _diminishing(table, model: str, horizons) -> Optional[Dict]:
    """Bootstrap of the median per-surface (J(N_a) - J(N_m)) - (J(N_m) - J(N_b)):
    N_a the shortest horizon, N_b the longest, N_m = 15 if swept, else the
    middle one.  None with fewer than 3 horizons."""
    if len(horizons) < 3:
        return None
    na, nb = horizons[0], horizons[-1]
    nm = 15 if 15 in horizons[1:-1] else horizons[len(horizons) // 2]
    a, m, b = (table.get((model, n), {}) for n in (na, nm, nb))
    seeds = sorted(s for s in a if s in m and s in b)
    d = np.array([(a[s] - m[s]) - (m[s] - b[s]) for s in seeds])
    d = d[np.isfinite(d)]
    if d.size == 0:
        return None
    med, lo, hi = bootstrap_median(d)
    v = HOLDS if lo > 0 else REVERSED if hi < 0 else UNDECIDED
    return {"N": [na, nm, nb], "median": med, "lo": lo, "hi": hi, "verdict": v}


def claim3(table, model: str, horizons, metric: str) -> Dict:
    steps = []
    for n0, n1 in zip(horizons[:-1], horizons[1:]):
        e = ratio_entry(paired(table, (model, n1), (model, n0)))
        # "ratio < 1" holding means J fell; reversed means it rose.
        steps.append({"step": f"{n0}->{n1}", **e})
    dim = _diminishing(table, model, horizons)
    rose = [s["step"] for s in steps if s["verdict"] == REVERSED]
    if rose or (dim is not None and dim["verdict"] == REVERSED):
        verdict = "DOES NOT HOLD"
    elif dim is not None and dim["verdict"] == HOLDS:
        verdict = "HOLDS"
    else:
        verdict = "UNDECIDED"
    return {"claim": 3, "text": f"J decreases with the horizon, with diminishing returns ({LABELS.get(model, model)})",
            "metric": metric, "model": model, "ratio": "J(N_k+1) / J(N_k)", "steps": steps,
            "falls": [s["step"] for s in steps if s["verdict"] == HOLDS], "rises": rose,
            "flat": [s["step"] for s in steps if s["verdict"] == UNDECIDED], "diminishing": dim, "verdict": verdict}


def claim4(records: Sequence[Dict], limits: Tuple[float, float]) -> Dict:
    n_steps = sum(sum(r["status_counts"]) for r in records)
    n_conv = sum(r["status_counts"][0] for r in records)
    u_max = max(r["max_abs_u"] for r in records)
    qd_max = max(r["max_abs_qd"] for r in records)
    fb = sum(r["fallbacks"] for r in records)
    ok = n_conv == n_steps and fb == 0 and u_max <= limits[0] + 1e-12 and qd_max <= limits[1] + 1e-12
    return {"claim": 4, "text": "every MPC solve converges to a feasible solution; the limits are never exceeded",
            "metric": None, "solves": n_steps, "converged": n_conv, "fallbacks": fb, "max_abs_u": u_max,
            "max_abs_qd": qd_max, "u_max": limits[0], "qd_max": limits[1], "verdict": "HOLDS" if ok else "DOES NOT HOLD"}


def claim5(timing: Optional[Dict]) -> Dict:
    """``timing``: {"mpc": {model: {N: {"median_ms", "p95_ms"}}}, "estimator":
    {model: {"median_ms", "p95_ms"}}, "machine": str}."""
    row = {"claim": 5, "text": "MPC time < 10 ms per step; estimator < 5 ms", "metric": None}
    if not (timing and timing.get("mpc")):
        return {**row, "verdict": "n/a", "measured": "no single-instance timing"}
    worst = max(v["p95_ms"] for m in timing["mpc"].values() for v in m.values())
    est = timing.get("estimator") or {}
    worst_e = max((v["p95_ms"] for v in est.values()), default=None)
    ok = worst < 10.0 and (worst_e is None or worst_e < 5.0)
    return {**row, "worst_mpc_p95_ms": worst, "worst_estimator_p95_ms": worst_e,
            "machine": timing.get("machine"), "verdict": "HOLDS" if ok else "DOES NOT HOLD"}


def judge(records: Sequence[Dict], timing: Optional[Dict] = None, limits=(1.0, 1.0)) -> List[Dict]:
    """Every claim row: claims 1-3 for each metric of :data:`METRICS` the
    records carry (claim 3 for each model), then claims 4 and 5."""
    records = [dict(r, replica=r.get("replica", 0)) for r in records]
    models = sorted({r["model"] for r in records})
    horizons = sorted({int(r["horizon"]) for r in records})
    rows = []
    for metric in [m for m in METRICS if records and all(m in r for r in records)]:
        table = pooled(records, metric)
        if {"rbfn", "quadratic"} <= set(models):
            rows.append(claim1(table, horizons, metric))
        if "ground_truth" in models and {"rbfn", "quadratic"} <= set(models):
            rows.append(claim2(table, horizons, metric))
        for m in models:
            if len(horizons) >= 2:
                rows.append(claim3(table, m, horizons, metric))
    rows.append(claim4(records, limits))
    rows.append(claim5(timing))
    return rows


def _ns(ns) -> str:
    return ",".join(str(n) for n in ns) if ns else "-"


def table(rows: Sequence[Dict]) -> str:
    """The printed claims table: one line per claim and metric, then its
    horizon lists."""
    out = []
    for r in rows:
        head = f"{r['verdict']:<14s}{r['claim']}. {r['text']}" + (f"  [{r['metric']}]" if r["metric"] else "")
        if r["claim"] in (1, 2):
            detail = f"holds at N = {_ns(r[HOLDS])}; reversed at N = {_ns(r[REVERSED])}; undecided at N = {_ns(r[UNDECIDED])}"
        elif r["claim"] == 3:
            d = r["diminishing"]
            dim = "n/a" if d is None else (f"{d['verdict']} (median {d['median']:.3g}, 95 % [{d['lo']:.3g}, "
                                            f"{d['hi']:.3g}])")
            detail = (f"falls {_ns(r['falls'])}; rises {_ns(r['rises'])}; undecided {_ns(r['flat'])}; "
                      f"diminishing returns {dim}")
        elif r["claim"] == 4:
            detail = (f"{r['converged']}/{r['solves']} solves converged, {r['fallbacks']} fallbacks, "
                      f"max|u| = {r['max_abs_u']:.12g}, max|qdot| = {r['max_abs_qd']:.12g}")
        elif r["verdict"] == "n/a":
            detail = r["measured"]
        else:
            e = r["worst_estimator_p95_ms"]
            detail = (f"worst p95 MPC {r['worst_mpc_p95_ms']:.3g} ms, estimator "
                      + ("not timed" if e is None else f"{e:.3g} ms") + f" ({r.get('machine') or 'this machine'})")
        out.append(f"{head}\n{'':14s}   {detail}")
    return "\n".join(out)


def replica_spread(records: Sequence[Dict], tol: float = 0.05) -> List[Dict]:
    """Per (model, horizon) and metric, the spread of the replicas of each
    surface: d_s = max_r |J_r / median_r J - 1| (replicas 0..K together).
    Rows {model, horizon, metric, n_surfaces, replicas, median, max,
    within_tol} with within_tol the fraction of runs (surface x replica)
    within ``tol`` of their surface's replica median.  Empty without replicas."""
    acc: Dict[Tuple[str, int, str], Dict[int, List[float]]] = {}
    for r in records:
        for m in METRICS:
            if m in r:
                acc.setdefault((r["model"], int(r["horizon"]), m), {}).setdefault(int(r["seed"]), []).append(r[m])
    rows = []
    for (model, n, metric), per in sorted(acc.items()):
        k = max(len(v) for v in per.values())
        if k < 2:
            continue
        dev = [np.abs(np.asarray(v) / np.median(v) - 1.0) for v in per.values()]
        spread = np.array([d.max() for d in dev])
        allv = np.concatenate(dev)
        rows.append({"model": model, "horizon": n, "metric": metric, "n_surfaces": len(per), "replicas": k,
                     "median": float(np.median(spread)), "max": float(spread.max()),
                     "within_tol": float(np.mean(allv <= tol)), "tol": tol})
    return rows


def spread_table(rows: Sequence[Dict]) -> str:
    """Plain-text table of :func:`replica_spread`."""
    if not rows:
        return ""
    lines = [f"{'model':<14}{'N':>3}  {'metric':<9}{'runs':>5} {'median spread':>14} {'max spread':>11} "
             f"{'within 5 %':>11}"]
    for r in rows:
        lines.append(f"{r['model']:<14}{r['horizon']:>3}  {r['metric']:<9}{r['n_surfaces'] * r['replicas']:>5} "
                     f"{100 * r['median']:>13.2f}% {100 * r['max']:>10.2f}% {100 * r['within_tol']:>10.1f}%")
    return "\n".join(lines)


def timing_from_records(records: Sequence[Dict], machine: str = "") -> Optional[Dict]:
    """Claim 5's and Fig. 6's timing table from the records' per-run step
    times (``mpc_ms``, ``est_ms``: median, p95, max [ms], None when the run
    was not timed): {"mpc": {model: {N: {"median_ms", "p95_ms", "max_ms",
    "runs"}}}, "estimator": {model: {...}}, "machine"}, with median_ms the
    median of the runs' medians and p95_ms / max_ms the largest of the runs'
    p95 / max.  None when no record is timed."""
    def stats(rows):
        rows = [r for r in rows if r and all(v is not None for v in r)]
        if not rows:
            return None
        a = np.asarray(rows, float)
        return {"median_ms": float(np.median(a[:, 0])), "p95_ms": float(a[:, 1].max()),
                "max_ms": float(a[:, 2].max()), "runs": len(rows)}

    mpc: Dict[str, Dict[int, Dict]] = {}
    est: Dict[str, Dict] = {}
    for m in sorted({r["model"] for r in records}):
        rs = [r for r in records if r["model"] == m]
        for n in sorted({int(r["horizon"]) for r in rs}):
            s = stats([r.get("mpc_ms") for r in rs if int(r["horizon"]) == n])
            if s:
                mpc.setdefault(m, {})[n] = s
        s = stats([r.get("est_ms") for r in rs])
        if s:
            est[m] = s
    if not mpc:
        return None
    return {"mpc": mpc, "estimator": est, "machine": machine}


def markdown(rows: Sequence[Dict]) -> str:
    """The claims as a Markdown table: claim, metric, verdict, and the
    horizons (claim 3: the horizon steps) where it holds, is reversed, or
    is undecided."""
    out = ["| claim | metric | verdict | holds | reversed | undecided |", "|---|---|---|---|---|---|"]
    for r in rows:
        if r["claim"] in (1, 2):
            cells = [_ns(r[HOLDS]), _ns(r[REVERSED]), _ns(r[UNDECIDED])]
        elif r["claim"] == 3:
            d = r["diminishing"]
            dim = "" if d is None else f"; diminishing returns {d['verdict']}"
            cells = [_ns(r["falls"]), _ns(r["rises"]), _ns(r["flat"]) + dim]
        elif r["claim"] == 4:
            cells = [f"{r['converged']}/{r['solves']} converged, {r['fallbacks']} fallbacks", "", ""]
        elif r["verdict"] == "n/a":
            cells = [r["measured"], "", ""]
        else:
            e = r["worst_estimator_p95_ms"]
            cells = [f"worst p95: MPC {r['worst_mpc_p95_ms']:.3g} ms, estimator "
                     + ("-" if e is None else f"{e:.3g} ms"), "", ""]
        out.append(f"| {r['claim']}. {r['text']} | {r['metric'] or ''} | {r['verdict']} | " + " | ".join(cells) + " |")
    return "\n".join(out)
