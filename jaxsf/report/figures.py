"""The sweep's figures: Figs. 4-6 of the paper, per-run traces, the plant comparison.

Figures use matplotlib's headless Agg backend, imported on first use.
Inputs are plain run records (:func:`jaxsf.sweep.store.run_record`) and
numpy arrays.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence

import numpy as np

from jaxsf.report.claims import pooled

MODEL_LABELS = {"quadratic": "quadratic", "rbfn": "RBFN", "ground_truth": "ground truth"}
MODEL_COLORS = {"quadratic": "tab:orange", "rbfn": "tab:blue", "ground_truth": "tab:green"}


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _table(records, models, horizons, seeds, metric="J"):
    """metric[model][horizon] -> array over seeds, the median over each
    run's replicas (NaN where missing)."""
    t = pooled(records, metric)
    return {m: {n: np.array([t.get((m, n), {}).get(s, np.nan) for s in seeds]) for n in horizons} for m in models}

def fig5(records: Sequence[Dict], path: str, follow_start: float = 2.0) -> None:
    """Fig. 5: J (left) and J_follow (right) against the horizon for each
    model: median over surfaces with IQR and min-max bands (each surface's
    replicas pooled by their median)."""
    plt = pyplot()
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
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    if not (timing and timing.get("mpc")):
        ax.text(0.5, 0.3, "no single-instance timing: the sweep ran its runs batched\n"
                "(claim 5 and Fig. 6 come from a run-by-run sweep, the CPU layout)",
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
    plt = pyplot()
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
    plt = pyplot()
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


def fig_plants(rows: Sequence[Dict], torque_limits: Sequence[float], path: str) -> None:
    """Two panels: median J per horizon for the ideal and dynamic plants (per
    model), and the largest peak torque per joint as a fraction of its limit."""
    plt = pyplot()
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
