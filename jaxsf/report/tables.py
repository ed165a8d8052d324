"""Results tables, the paper's claims, and figures (Figs. 4-6, per-run traces).

Everything here works on plain run records (dicts, see
:func:`jaxsf.sweep.store.run_record`) and numpy arrays; figures use matplotlib's
headless Agg backend.
"""
from __future__ import annotations

import csv
import io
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


def _table(records, models, horizons, seeds, metric="J"):
    """metric[model][horizon] -> array over seeds, the median over each
    run's replicas (NaN where missing)."""
    from jaxsf.report.claims import pooled

    t = pooled(records, metric)
    return {m: {n: np.array([t.get((m, n), {}).get(s, np.nan) for s in seeds]) for n in horizons} for m in models}


def fig5(records: Sequence[Dict], path: str, follow_start: float = 2.0) -> None:
    """Fig. 5: J (left) and J_follow (right) against the horizon for each
    model: median over surfaces with IQR and min-max bands (each surface's
    replicas pooled by their median)."""
    plt = _plt()
    models = [m for m in ("quadratic", "rbfn", "ground_truth") if any(r["model"] == m for r in records)]
    horizons = sorted({r["horizon"] for r in records})
    seeds = sorted({r["seed"] for r in records})
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric, label in ((axs[0], "J", "closed-loop J"),
                              (axs[1], "J_follow", f"J_follow (t >= {follow_start:g} s)")):
        T = _table(records, models, horizons, seeds, metric)
        for m in models:
            A = np.stack([T[m][n] for n in horizons])
            ax.fill_between(horizons, np.nanmin(A, 1), np.nanmax(A, 1), color=MODEL_COLORS[m], alpha=0.12)
            ax.fill_between(horizons, np.nanpercentile(A, 25, 1), np.nanpercentile(A, 75, 1),
                            color=MODEL_COLORS[m], alpha=0.25)
            ax.plot(horizons, np.nanmedian(A, 1), "o-", color=MODEL_COLORS[m], label=MODEL_LABELS[m])
        ax.set_xlabel("horizon N [steps of 10 ms]")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(f"J and J_follow against the horizon ({len(seeds)} surfaces: median, IQR, range)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fig6(timing: Optional[Dict], path: str) -> None:
    """Fig. 6: single-instance compute time per control step against the
    horizon, MPC solve (median and worst p95 over the runs) and estimator
    update (median, dashed level per model), against the 10 ms sample time.

    ``timing``: :func:`jaxsf.report.claims.timing_from_records`, optionally with a
    "fatrop" table {model: {N: {"median_ms"}}} drawn beside it; None: the
    axes say that the sweep was not timed (a vmapped, batched sweep)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    if not (timing and timing.get("mpc")):
        ax.text(0.5, 0.3, "no single-instance timing: the sweep ran its runs batched\n"
                "(claim 5 and Fig. 6 come from a run-by-run sweep, --lanes 1)",
                transform=ax.transAxes, ha="center", va="center", fontsize=8,
                bbox=dict(facecolor="white", edgecolor="0.6"))
        ax.set_xlim(0, 55)
        ax.set_ylim(0.01, 100)
    else:
        def rows(per):
            ns = sorted(int(n) for n in per)
            return ns, [per[str(n) if str(n) in per else n] for n in ns]

        for m, per in timing["mpc"].items():
            ns, rs = rows(per)
            ax.plot(ns, [r["median_ms"] for r in rs], "o-", color=MODEL_COLORS.get(m),
                    label=f"MPC {MODEL_LABELS.get(m, m)} median")
            ax.plot(ns, [r["p95_ms"] for r in rs], "--", color=MODEL_COLORS.get(m), alpha=0.7,
                    label=f"MPC {MODEL_LABELS.get(m, m)} worst p95")
        for m, r in (timing.get("estimator") or {}).items():
            ax.axhline(r["median_ms"], color=MODEL_COLORS.get(m), ls=":", lw=1.2,
                       label=f"estimator {MODEL_LABELS.get(m, m)} median")
        for m, per in (timing.get("fatrop") or {}).items():
            ns, rs = rows(per)
            ax.plot(ns, [r["median_ms"] for r in rs], "x:", color=MODEL_COLORS.get(m),
                    label=f"FATROP {MODEL_LABELS.get(m, m)} median")
    ax.axhline(10.0, color="k", lw=0.8, ls="-.", label="sample time 10 ms")
    ax.set_xlabel("horizon N")
    ax.set_ylabel("compute time per control step [ms]")
    ax.set_yscale("log")
    ax.set_title("compute time per step (single instance, warm-started, converged)"
                 + (f"\n{timing.get('machine')}" if timing and timing.get("machine") else ""), fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def fig4(height, path_xy: np.ndarray, path: str, title: str = "") -> None:
    """Fig. 4: a surface (contours) with the task frame's path (surface frame).

    ``height(x, y)`` takes arrays of surface-frame coordinates [m] of one
    shape and returns s(x, y) [m] of that shape: it is called twice (the
    121 x 201 grid and the path), not once per point, because on an
    accelerator every call is a dispatch and a device-to-host copy.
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


def trace_figure(log, path: str, title: str = "", u_max: float = 1.0, qd_max: float = 1.0, dt: float = 0.01,
                 follow_start: float = 2.0) -> None:
    """Per-run traces: task errors, inputs and joint velocities against their
    limits, solver iterations; a dotted line at ``follow_start`` [s] marks
    where J_follow begins."""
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
    for ax in axs:
        ax.axvline(follow_start, color="0.4", ls=":", lw=1.0)
    axs[0].text(follow_start, 1.0, " J_follow from here", transform=axs[0].get_xaxis_transform(), fontsize=7,
                va="bottom", color="0.3")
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
