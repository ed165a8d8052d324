"""Results tables, the paper's claims, and figures (Figs. 4-6, per-run traces).

Everything here works on plain run records (dicts, see
:func:`jaxsf.sweep.run_record`) and numpy arrays; figures use matplotlib's
headless Agg backend.
"""
from __future__ import annotations

import csv
import io
import math
import os
from typing import Dict, List, Optional, Sequence

import numpy as np

MODEL_LABELS = {"quadratic": "quadratic", "rbfn": "RBFN", "ground_truth": "ground truth"}
MODEL_COLORS = {"quadratic": "tab:orange", "rbfn": "tab:blue", "ground_truth": "tab:green"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


CSV_COLUMNS = ["model", "horizon", "seed", "J", "rms_e1", "rms_e2", "rms_e3", "rms_e4", "rms_e5", "max_abs_u",
               "max_abs_qd", "max_abs_q", "n_converged", "n_max_iter", "n_nonfinite", "n_infeasible_start",
               "fallbacks", "mean_iterations", "max_iterations", "max_kkt"]


def results_csv(records: Sequence[Dict]) -> str:
    """The results table as CSV text (one row per run)."""
    b = io.StringIO()
    w = csv.writer(b)
    w.writerow(CSV_COLUMNS)
    for r in records:
        w.writerow([r["model"], r["horizon"], r["seed"], repr(r["J"]), *[repr(v) for v in r["rms_e"]],
                    repr(r["max_abs_u"]), repr(r["max_abs_qd"]), repr(r["max_abs_q"]), *r["status_counts"],
                    r["fallbacks"], repr(r["mean_iterations"]), r["max_iterations"], repr(r["max_kkt"])])
    return b.getvalue()


def _table(records, models, horizons, seeds):
    """J[model][horizon] -> array over seeds (NaN where missing)."""
    idx = {(r["model"], r["horizon"], r["seed"]): r["J"] for r in records}
    return {m: {n: np.array([idx.get((m, n, s), np.nan) for s in seeds]) for n in horizons} for m in models}


def _sign_test_p(wins: int, n: int) -> float:
    """One-sided exact binomial sign-test p-value P(X >= wins), X ~ Bin(n, 1/2)."""
    if n == 0:
        return 1.0
    return sum(math.comb(n, k) for k in range(wins, n + 1)) / 2.0 ** n


def claims(records: Sequence[Dict], timing: Optional[Dict] = None, limits=(1.0, 1.0)) -> List[Dict]:
    """Check the paper's five claims (SPEC) against the data.

    Returns rows {claim, measured, holds} with ``holds`` True/False, or None
    where the data needed are missing.  ``timing``: {"mpc": {model: {N:
    {"median_ms", "p95_ms"}}}, "estimator": {model: {"median_ms", "p95_ms"}}}.
    """
    models = sorted({r["model"] for r in records})
    horizons = sorted({r["horizon"] for r in records})
    seeds = sorted({r["seed"] for r in records})
    T = _table(records, models, horizons, seeds)
    rows = []
    # 1. RBFN < quadratic (paired over surfaces and horizons, sign test).
    if "rbfn" in T and "quadratic" in T:
        a = np.concatenate([T["rbfn"][n] for n in horizons])
        b = np.concatenate([T["quadratic"][n] for n in horizons])
        ok = np.isfinite(a) & np.isfinite(b)
        wins = int(np.sum(a[ok] < b[ok]))
        p = _sign_test_p(wins, int(ok.sum()))
        ratio = float(np.median(a[ok] / b[ok]))
        rows.append({"claim": "1. RBFN gives a significantly lower J than the quadratic model",
                     "measured": f"RBFN lower in {wins}/{int(ok.sum())} pairs, median J_rbfn/J_quad = {ratio:.3g}, "
                                 f"sign-test p = {p:.2g}",
                     "holds": bool(p < 0.05 and ratio < 1.0)})
    else:
        rows.append({"claim": "1. RBFN gives a significantly lower J than the quadratic model",
                     "measured": "needs both models", "holds": None})
    # 2. Ground truth lowest.
    if "ground_truth" in T and len(models) > 1:
        others = [m for m in models if m != "ground_truth"]
        g = np.concatenate([T["ground_truth"][n] for n in horizons])
        o = np.min(np.stack([np.concatenate([T[m][n] for n in horizons]) for m in others]), axis=0)
        ok = np.isfinite(g) & np.isfinite(o)
        wins = int(np.sum(g[ok] <= o[ok]))
        rows.append({"claim": "2. The ground truth gives the lowest J",
                     "measured": f"lowest in {wins}/{int(ok.sum())} (surface, horizon) pairs",
                     "holds": bool(wins == int(ok.sum()))})
    else:
        rows.append({"claim": "2. The ground truth gives the lowest J", "measured": "needs ground truth and another model",
                     "holds": None})
    # 3. J decreases with the horizon, with diminishing returns (median over surfaces).
    if len(horizons) >= 3:
        parts, holds = [], True
        for m in models:
            med = np.array([np.nanmedian(T[m][n]) for n in horizons])
            mono = int(np.sum(np.diff(med) <= 0))
            half = len(horizons) // 2
            first = med[0] - med[half]
            second = med[half] - med[-1]
            dim = first > second
            holds &= bool(mono == len(horizons) - 1 and dim)
            parts.append(f"{MODEL_LABELS.get(m, m)}: median J non-increasing in {mono}/{len(horizons) - 1} steps, "
                         f"drop N={horizons[0]}->{horizons[half]} {first:.3g} vs N={horizons[half]}->{horizons[-1]} "
                         f"{second:.3g}")
        rows.append({"claim": "3. J decreases with the horizon, with diminishing returns", "measured": "; ".join(parts),
                     "holds": holds})
    else:
        rows.append({"claim": "3. J decreases with the horizon, with diminishing returns",
                     "measured": "needs >= 3 horizons", "holds": None})
    # 4. Every solve converges, feasible; limits never exceeded.
    n_steps = sum(sum(r["status_counts"]) for r in records)
    n_conv = sum(r["status_counts"][0] for r in records)
    u_max = max(r["max_abs_u"] for r in records)
    qd_max = max(r["max_abs_qd"] for r in records)
    fb = sum(r["fallbacks"] for r in records)
    rows.append({"claim": "4. Every MPC solve converges to a feasible solution; acceleration limits never exceeded",
                 "measured": f"{n_conv}/{n_steps} solves converged (KKT <= tol), {fb} fallbacks, max|u| = {u_max:.12g}, "
                             f"max|qd| = {qd_max:.12g}",
                 "holds": bool(n_conv == n_steps and u_max <= limits[0] + 1e-12 and qd_max <= limits[1] + 1e-12)})
    # 5. Compute times.
    if timing and timing.get("mpc"):
        worst = max(v["p95_ms"] for m in timing["mpc"].values() for v in m.values())
        est = timing.get("estimator", {})
        worst_e = max((v["p95_ms"] for v in est.values()), default=float("nan"))
        e_txt = f"worst p95 estimator {worst_e:.3g} ms" if est else "estimator not timed (sims.bench_estimator)"
        rows.append({"claim": "5. MPC time < 10 ms per step; estimator < 5 ms",
                     "measured": f"worst p95 MPC {worst:.3g} ms, {e_txt} "
                                 f"({timing.get('machine', 'this machine')})",
                     "holds": bool(worst < 10.0 and (not est or worst_e < 5.0))})
    else:
        rows.append({"claim": "5. MPC time < 10 ms per step; estimator < 5 ms",
                     "measured": f"no single-instance timing given ({BENCH_HINT})", "holds": None})
    return rows


def claims_table(rows: Sequence[Dict]) -> str:
    """Plain-text table of :func:`claims` rows."""
    out = []
    for r in rows:
        h = {True: "HOLDS", False: "DOES NOT HOLD", None: "n/a"}[r["holds"]]
        out.append(f"{h:14s} {r['claim']}\n{'':14s}   {r['measured']}")
    return "\n".join(out)


def fig5(records: Sequence[Dict], path: str) -> None:
    """Fig. 5: J against horizon for each model, median with min-max and IQR bands over surfaces."""
    plt = _plt()
    models = [m for m in ("quadratic", "rbfn", "ground_truth") if any(r["model"] == m for r in records)]
    horizons = sorted({r["horizon"] for r in records})
    seeds = sorted({r["seed"] for r in records})
    T = _table(records, models, horizons, seeds)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for m in models:
        A = np.stack([T[m][n] for n in horizons])
        med = np.nanmedian(A, 1)
        ax.fill_between(horizons, np.nanmin(A, 1), np.nanmax(A, 1), color=MODEL_COLORS[m], alpha=0.12)
        ax.fill_between(horizons, np.nanpercentile(A, 25, 1), np.nanpercentile(A, 75, 1), color=MODEL_COLORS[m],
                        alpha=0.25)
        ax.plot(horizons, med, "o-", color=MODEL_COLORS[m], label=MODEL_LABELS[m])
    ax.set_xlabel("horizon N [steps of 10 ms]")
    ax.set_ylabel("closed-loop J")
    ax.set_yscale("log")
    ax.set_title(f"J against horizon ({len(seeds)} surfaces: median, IQR, range)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# How to get the single-instance timing that Fig. 6 and claim 5 need: the
# sweep's batched programs cannot time one solve.
BENCH_HINT = "python -m sims.bench_mpc --out DIR, then the sweep again: finished runs are loaded"


def fig6(timing: Optional[Dict], path: str) -> None:
    """Fig. 6: single-instance MPC compute time per step against horizon.

    ``timing`` as :func:`claims` takes it (``sims.sweep.load_timing``); None
    or without an "mpc" table: the axes say how to measure it instead."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    if not (timing and timing.get("mpc")):
        ax.text(0.5, 0.3, "no single-instance timing given:\n" + BENCH_HINT.replace(", then", ",\nthen"),
                transform=ax.transAxes, ha="center", va="center", fontsize=8,
                bbox=dict(facecolor="white", edgecolor="0.6"))
        ax.set_xlim(0, 55)
        ax.set_ylim(0.1, 1000)
    else:
        for m, per in timing["mpc"].items():
            ns = sorted(int(n) for n in per)
            med = [per[str(n) if str(n) in per else n]["median_ms"] for n in ns]
            p95 = [per[str(n) if str(n) in per else n]["p95_ms"] for n in ns]
            ax.plot(ns, med, "o-", color=MODEL_COLORS.get(m), label=f"{MODEL_LABELS.get(m, m)} median")
            ax.plot(ns, p95, "--", color=MODEL_COLORS.get(m), alpha=0.7, label=f"{MODEL_LABELS.get(m, m)} p95")
        if timing.get("fatrop"):
            for m, per in timing["fatrop"].items():
                ns = sorted(int(n) for n in per)
                ax.plot(ns, [per[str(n) if str(n) in per else n]["median_ms"] for n in ns], "x:",
                        color=MODEL_COLORS.get(m), label=f"FATROP {MODEL_LABELS.get(m, m)}")
    ax.axhline(10.0, color="k", lw=0.8, ls="-.", label="sample time 10 ms")
    ax.set_xlabel("horizon N")
    ax.set_ylabel("MPC time per step [ms]")
    ax.set_yscale("log")
    ax.set_title("MPC compute time (single instance, warm-started, converged)"
                 + (f"\n{timing.get('machine')}" if timing and timing.get("machine") else ""), fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fig4(height, path_xy: np.ndarray, path: str, title: str = "") -> None:
    """Fig. 4: a surface (contours) with the task frame's path (surface frame).

    ``height(x, y)`` takes arrays of surface-frame coordinates [m] of one
    shape and returns s(x, y) [m] of that shape: it is called twice (the
    121 x 201 grid and the path), not once per point, because on an
    accelerator every call is a dispatch and a device-to-host copy (on one
    H200 in session 7 the per-point form sat in a 24 s gap between the runs'
    end and the command's; how much of it was this loop is not measured).
    """
    plt = _plt()
    xs = np.linspace(0.2, 1.4, 121)
    ys = np.linspace(-1.1, 1.1, 201)
    X, Y = np.meshgrid(xs, ys)
    Z = np.asarray(height(X, Y), dtype=float).reshape(X.shape)
    fig, axs = plt.subplots(1, 2, figsize=(10, 4.6), gridspec_kw={"width_ratios": [1, 1.4]})
    c = axs[0].contourf(xs, ys, Z * 1e3, levels=30, cmap="viridis")
    fig.colorbar(c, ax=axs[0], label="s(x, y) [mm]")
    axs[0].plot(path_xy[:, 0], path_xy[:, 1], "r-", lw=2, label="task-frame path")
    axs[0].set_xlabel("x [m]")
    axs[0].set_ylabel("y [m]")
    axs[0].set_aspect("equal")
    axs[0].legend(loc="lower right", fontsize=8)
    axs[0].set_title("top view")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    axs[1].remove()
    ax3.plot_surface(X, Y, Z * 1e3, cmap="viridis", alpha=0.8, linewidth=0)
    zp = np.asarray(height(path_xy[:, 0], path_xy[:, 1]), dtype=float).reshape(-1)
    ax3.plot(path_xy[:, 0], path_xy[:, 1], zp * 1e3 + 2, "r-", lw=2)
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [mm]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def trace_figure(log, path: str, title: str = "", u_max: float = 1.0, qd_max: float = 1.0, dt: float = 0.01) -> None:
    """Per-run traces: task errors, inputs and joint velocities against their limits, solver iterations."""
    plt = _plt()
    t = dt * (1 + np.arange(np.asarray(log.e).shape[0]))
    fig, axs = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    names = ["e1 distance [m]", "e2 normal [-]", "e3 r_y,x [-]", "e4 x - 0.7 [m]", "e5 speed - 0.25 [m/s]"]
    for i in range(5):
        axs[0].plot(t, np.asarray(log.e)[:, i], label=names[i])
    axs[0].set_yscale("symlog", linthresh=1e-5)
    axs[0].legend(fontsize=7, ncol=3)
    axs[0].set_ylabel("true task errors")
    axs[1].plot(t, np.asarray(log.u))
    for s in (-1, 1):
        axs[1].axhline(s * u_max, color="k", ls="--", lw=0.8)
    axs[1].set_ylabel("u = qddot_ref [rad/s^2]")
    axs[2].plot(t, np.asarray(log.x)[:, 6:])
    for s in (-1, 1):
        axs[2].axhline(s * qd_max, color="k", ls="--", lw=0.8)
    axs[2].set_ylabel("qdot [rad/s]")
    axs[3].plot(t, np.asarray(log.mpc_iterations), "k.", ms=2)
    axs[3].set_ylabel("MPC iterations")
    axs[3].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def device_memory() -> Dict[str, int]:
    """{"peak_bytes_in_use", "bytes_limit"} of the first JAX device, as its
    allocator reports them (GPU); {} where it reports none (CPU)."""
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return {k: int(stats[k]) for k in ("peak_bytes_in_use", "bytes_limit") if k in stats}


def ensure_dir(path: str) -> str:
    os.makedirs(path, exist_ok=True)
    return path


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


def fig_plants(rows: Sequence[Dict], torque_limits: Sequence[float], path: str) -> None:
    """Two panels: median J per horizon for the ideal and dynamic plants (per
    model), and the largest peak torque per joint as a fraction of its limit."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    lim = np.asarray(torque_limits, float)
    for m in MODEL_LABELS:
        rr = sorted((r for r in rows if r["model"] == m), key=lambda r: r["horizon"])
        if not rr:
            continue
        n = [r["horizon"] for r in rr]
        a1.plot(n, [r["J_ideal_median"] for r in rr], "o-", color=MODEL_COLORS[m], label=f"{MODEL_LABELS[m]} ideal")
        a1.plot(n, [r["J_dynamic_median"] for r in rr], "x--", color=MODEL_COLORS[m], label=f"{MODEL_LABELS[m]} dynamic")
    a1.set_xscale("log")
    a1.set_yscale("log")
    a1.set_xlabel("horizon N")
    a1.set_ylabel("median J over surfaces")
    a1.legend(fontsize=7)
    a1.grid(alpha=0.3)
    frac = np.nanmax(np.array([r["peak_torque"] for r in rows]), axis=0) / lim
    a2.bar(np.arange(1, len(lim) + 1), frac, color="0.5")
    a2.axhline(1.0, color="r", lw=1, label="torque limit")
    a2.set_xlabel("joint")
    a2.set_ylabel("max peak |tau| / limit (all runs)")
    a2.set_ylim(0, 1.1)
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
