"""The study's heuristic: which horizon and which surface model, as rules a
user can apply before running anything, fitted on the study's seeds and
checked on fresh ones.

Features of a configuration (a case result of :mod:`jaxsf.report.study`):
the preview v N dt / h (how many knot spacings of path the MPC's horizon
covers at speed v) and the slope a / h.

* Horizon rule, per model m: N_m = the shortest horizon of the study with
  v N dt >= k_m h, i.e. N = ceil(k_m h / (v dt)) rounded up to the study's
  horizons (the longest if none reaches it).  A case is a hit when the rule's
  N is the case's needed horizon (:func:`jaxsf.report.study.needed_horizon`)
  or the next longer horizon: accurate enough, at most one step wasteful.
  k_m maximises the hits on the fitted cases (ties: the smallest k_m).  The
  best fixed horizon per model, fitted the same way, is the baseline.
* Model rule: the RBFN where v N dt / h >= p and a / h >= t, else the
  quadratic model; judged on each (case, N) whose RBFN / quadratic J_follow
  interval decides (below 1: the RBFN, above: the quadratic), undecided
  ones counted apart.  (p, t) maximise the decided hits (ties: the rule
  that picks the RBFN least).

Everything is plain numbers on case dicts; nothing here runs a loop.
"""
from __future__ import annotations

import math
from typing import Dict, List, Sequence

from jaxsf.report.claims import HOLDS, LABELS, REVERSED

DT = 0.01  # s, the control period (the horizon's step)


def preview(case: Dict, n: int, dt: float = DT) -> float:
    """v N dt / h of a case at horizon ``n``: path previewed in knot spacings."""
    return case["v_ref"] * n * dt / case["h"]


def predict_horizon(case: Dict, k: float, horizons: Sequence[int], dt: float = DT) -> int:
    """The horizon rule's N: the shortest of ``horizons`` whose preview
    reaches ``k`` knot spacings, else the longest."""
    for n in sorted(horizons):
        if preview(case, n, dt) >= k * (1.0 - 1e-12):
            return n
    return max(horizons)


def horizon_hit(pred: int, needed: int, horizons: Sequence[int]) -> bool:
    """``pred`` is the needed horizon or the next longer one of ``horizons``."""
    hs = sorted(horizons)
    nxt = hs[min(hs.index(needed) + 1, len(hs) - 1)]
    return needed <= pred <= nxt


def _horizon_items(cases: Sequence[Dict], model: str):
    return [(c, c["needed_horizon"][model]) for c in cases
            if c.get("feasible") and (c.get("needed_horizon") or {}).get(model) is not None]


def fit_horizon_rules(cases: Sequence[Dict], horizons: Sequence[int], dt: float = DT) -> Dict[str, Dict]:
    """{model: {k, fixed_N, fit_hits, fit_fixed_hits, fit_cases}} on the fitted cases."""
    out = {}
    for m in LABELS:
        items = _horizon_items(cases, m)
        if not items:
            continue
        ks = sorted({preview(c, n, dt) for c, _ in items for n in horizons})

        def hits(pred):
            return sum(horizon_hit(pred(c), need, horizons) for c, need in items)

        k = max(ks, key=lambda k: (hits(lambda c: predict_horizon(c, k, horizons, dt)), -k))
        n0 = max(sorted(horizons), key=lambda n: (hits(lambda c: n), -n))
        out[m] = {"k": k, "fixed_N": n0, "fit_hits": hits(lambda c: predict_horizon(c, k, horizons, dt)),
                  "fit_fixed_hits": hits(lambda c: n0), "fit_cases": len(items)}
    return out


def _model_items(cases: Sequence[Dict]):
    """(case, N, "rbfn" | "quadratic" | "undecided") from each case's J_follow ratios."""
    out = []
    for c in cases:
        if not c.get("feasible"):
            continue
        for r in c.get("ratios") or []:
            v = r["J_follow"]["verdict"]
            out.append((c, r["N"], "rbfn" if v == HOLDS else "quadratic" if v == REVERSED else "undecided"))
    return out


def predict_model(case: Dict, n: int, p: float, t: float, dt: float = DT) -> str:
    """The model rule: "rbfn" where preview >= p and slope >= t, else "quadratic"."""
    return "rbfn" if preview(case, n, dt) >= p and case["amplitude"] / case["h"] >= t else "quadratic"


def fit_model_rule(cases: Sequence[Dict], dt: float = DT) -> Dict:
    """{p, t, fit_hits, fit_decided, fit_undecided} on the fitted cases (p
    None: never the RBFN)."""
    items = _model_items(cases)
    decided = [(c, n, v) for c, n, v in items if v != "undecided"]
    ps = [math.inf] + sorted({preview(c, n, dt) for c, n, _ in items}, reverse=True)
    ts = sorted({c["amplitude"] / c["h"] for c, _, _ in items} | {0.0}, reverse=True)

    def hits(p, t):
        return sum(predict_model(c, n, p, t, dt) == v for c, n, v in decided)

    best = (math.inf, 0.0)
    for p in ps:  # in order of preference: never the RBFN, then the rules that pick it least
        for t in ts:
            if hits(p, t) > hits(*best):
                best = (p, t)
    # p = None: the rule never picks the RBFN (JSON has no infinity).
    return {"p": None if math.isinf(best[0]) else best[0], "t": best[1], "fit_hits": hits(*best),
            "fit_decided": len(decided),
            "fit_undecided": len(items) - len(decided)}


def check(rules: Dict, cases: Sequence[Dict], horizons: Sequence[int], dt: float = DT) -> Dict:
    """Both rules on ``cases`` (the check seeds): per case and model the
    predicted and needed horizon and the hit; the hit rates."""
    per_case: List[Dict] = []
    h_hits = h_fixed = h_n = 0
    for m, r in rules["horizon"].items():
        for c, need in _horizon_items(cases, m):
            pred = predict_horizon(c, r["k"], horizons, dt)
            hit = horizon_hit(pred, need, horizons)
            fixed = horizon_hit(r["fixed_N"], need, horizons)
            h_hits, h_fixed, h_n = h_hits + hit, h_fixed + fixed, h_n + 1
            per_case.append({"config": c["name"], "model": m, "predicted_N": pred, "needed_N": need, "hit": hit,
                             "fixed_hit": fixed})
    mr = rules["model"]
    p = math.inf if mr["p"] is None else mr["p"]
    items = _model_items(cases)
    decided = [(c, n, v) for c, n, v in items if v != "undecided"]
    m_hits = sum(predict_model(c, n, p, mr["t"], dt) == v for c, n, v in decided)
    rate = lambda a, b: a / b if b else None  # noqa: E731
    return {"cases": per_case, "horizon_hits": h_hits, "horizon_cases": h_n, "horizon_hit_rate": rate(h_hits, h_n),
            "fixed_hits": h_fixed, "fixed_hit_rate": rate(h_fixed, h_n), "model_hits": m_hits,
            "model_decided": len(decided), "model_undecided": len(items) - len(decided),
            "model_hit_rate": rate(m_hits, len(decided)), "configs": sorted({c["name"] for c in cases})}


def heuristic(fit_cases: Sequence[Dict], check_cases: Sequence[Dict], horizons: Sequence[int],
              dt: float = DT) -> Dict:
    """The fitted rules, their check and the rule in words (``text``)."""
    rules = {"horizon": fit_horizon_rules(fit_cases, horizons, dt), "model": fit_model_rule(fit_cases, dt)}
    res = check(rules, check_cases, horizons, dt)
    return {"rules": rules, "check": res, "horizons": list(horizons), "dt": dt,
            "fit_configs": sorted({c["name"] for c in fit_cases if c.get("feasible")}),
            "text": describe(rules, res, horizons)}


def _pct(a, b) -> str:
    return f"{a} of {b} ({100.0 * a / b:.0f} %)" if b else "no cases"


def describe(rules: Dict, res: Dict, horizons: Sequence[int]) -> str:
    """The two rules as two sentences, with their hit rates on the check seeds."""
    hr = rules["horizon"]
    ks = ", ".join(f"{hr[m]['k']:.2g} ({LABELS[m]})" for m in hr)
    s1 = (f"Horizon: choose N so that the preview v N dt covers k knot spacings, N = ceil(k h / (v dt)) with "
          f"k = {ks}, rounded up to the horizons {', '.join(map(str, sorted(horizons)))}; on the check seeds this "
          f"gives the shortest horizon within 10 % of the long-horizon J_follow, or the next longer one, in "
          f"{_pct(res['horizon_hits'], res['horizon_cases'])} of the (configuration, model) cases, against "
          f"{_pct(res['fixed_hits'], res['horizon_cases'])} for the best fixed horizon.")
    mr = rules["model"]
    if mr["p"] is None:
        head = ("Model: use the quadratic model everywhere (no preview or slope threshold makes the RBFN the "
                "better choice on the fitted cases)")
    else:
        head = (f"Model: use the RBFN where the preview v N dt / h is at least {mr['p']:.2g} knot spacings"
                + (f" and the slope a / h at least {mr['t']:.2g}" if mr["t"] > 0 else "")
                + ", the quadratic model elsewhere")
    s2 = (f"{head}; this matches {_pct(res['model_hits'], res['model_decided'])} of the check cases whose "
          f"RBFN / quadratic J_follow interval decides ({res['model_undecided']} undecided).")
    return s1 + " " + s2
