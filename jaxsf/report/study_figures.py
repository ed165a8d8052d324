"""The design-space study's figures, from its case results
(:mod:`jaxsf.report.study`):

* :func:`heatmaps`: median J_follow(RBFN) / J_follow(quadratic) over
  (amplitude, spacing) at N = 10, 20 and 50, undecided cells marked "?",
  configurations where the robot cannot follow grey and marked;
* :func:`needed_horizons`: per configuration and model, the shortest
  horizon within 10 % of the model's N = 50 J_follow;
* :func:`limit_speed_panels`: median J_follow against the horizon at the
  acceleration limits and at the speeds, beside the default.
"""
from __future__ import annotations

import math
from typing import Dict, Sequence

import numpy as np

from jaxsf.report.figures import MODEL_COLORS, MODEL_LABELS, pyplot
from jaxsf.report.study import NEED_TOL, REF_HORIZON, heat_horizons, ratio_at



def _mark(case: Dict) -> str:
    """The text of a configuration with no result: the robot cannot follow, or its sweep failed."""
    return "cannot\nfollow" if case["status"] == "infeasible" else "error"


def heatmaps(cases: Sequence[Dict], path: str) -> None:
    """One panel per heat-map horizon: rows amplitude, columns spacing, the
    colour log2 of the median ratio (blue: the RBFN lower), each cell's
    median and interval written in it."""
    plt = pyplot()
    grid = [c for c in cases if c["panel"] in ("surface", "probe")]
    amps = sorted({c["amplitude"] for c in grid})
    hs_ = sorted({c["h"] for c in grid})
    horizons = heat_horizons(cases) or [REF_HORIZON]
    fig, axs = plt.subplots(1, len(horizons), figsize=(4.2 * len(horizons) + 1.5, 0.9 * len(amps) + 2.4),
                            squeeze=False, layout="constrained")
    norm = plt.Normalize(-2.0, 2.0)
    for ax, n in zip(axs[0], horizons):
        img = np.full((len(amps), len(hs_)), np.nan)
        for c in grid:
            i, j = amps.index(c["amplitude"]), hs_.index(c["h"])
            e = ratio_at(c, n)
            if not c["feasible"]:
                ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, color="0.75", hatch="//", fill=True))
                ax.text(j, i, _mark(c), ha="center", va="center", fontsize=8)
                continue
            if not e or e["median"] is None:
                ax.text(j, i, "-", ha="center", va="center")
                continue
            img[i, j] = math.log2(e["median"])
            mark = " ?" if e["verdict"] == "undecided" else ""
            ax.text(j, i, f"{e['median']:.2f}{mark}\n[{e['lo']:.2f}, {e['hi']:.2f}]", ha="center", va="center",
                    fontsize=8)
        im = ax.imshow(img, cmap="RdBu_r", norm=norm, origin="lower", aspect="auto")
        ax.set_xticks(range(len(hs_)), [f"{h:g}" for h in hs_])
        ax.set_yticks(range(len(amps)), [f"{a:g}" for a in amps])
        ax.set_xlim(-0.5, len(hs_) - 0.5)
        ax.set_ylim(-0.5, len(amps) - 0.5)
        ax.set_xlabel("knot spacing h [m]")
        ax.set_ylabel("amplitude a [m]")
        ax.set_title(f"N = {n}")
    fig.colorbar(im, ax=list(axs[0]), label="log2 median J_follow(RBFN) / J_follow(quadratic)")
    fig.suptitle("median J_follow(RBFN) / J_follow(quadratic) [95 % interval]; ?: undecided")
    fig.savefig(path, dpi=130)
    plt.close(fig)


def needed_horizons(cases: Sequence[Dict], path: str) -> None:
    """Grouped bars: per configuration (x) and model, the needed horizon;
    a configuration where the robot cannot follow is marked instead."""
    plt = pyplot()
    models = [m for m in MODEL_LABELS if any(m in (c.get("needed_horizon") or {}) for c in cases)]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.75 * len(cases) + 2.0), 4.2))
    w = 0.8 / max(len(models), 1)
    for j, m in enumerate(models):
        xs = [i for i, c in enumerate(cases) if (c.get("needed_horizon") or {}).get(m) is not None]
        ys = [cases[i]["needed_horizon"][m] for i in xs]
        ax.bar([x + (j - (len(models) - 1) / 2) * w for x in xs], ys, w, color=MODEL_COLORS[m], label=MODEL_LABELS[m])
    top = max([n for c in cases for n in (c.get("needed_horizon") or {}).values() if n is not None] + [REF_HORIZON])
    for i, c in enumerate(cases):
        if not c["feasible"]:
            ax.text(i, 0.05 * top, _mark(c), ha="center", va="bottom", fontsize=8, color="tab:red")
    ax.set_xticks(range(len(cases)), [c["name"] for c in cases], rotation=45, ha="right")
    ax.set_ylabel("needed horizon N [steps of 10 ms]")
    ref = max([c["ref_horizon"] for c in cases if c.get("ref_horizon")] or [REF_HORIZON])
    ax.set_title(f"needed horizon: shortest N within {100 * NEED_TOL:g} % of the model's J_follow at N = {ref}",
                 fontsize=10)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _default(cases: Sequence[Dict]):
    for c in cases:
        if (c["panel"] == "surface" and c["amplitude"] == 0.05 and c["h"] == 0.2 and c["u_max"] == 1.0
                and c["v_ref"] == 0.25):
            return c
    return None


def limit_speed_panels(cases: Sequence[Dict], path: str) -> None:
    """Left: median J_follow against N per model at each acceleration
    limit; right: at each speed; the default configuration in both (line
    style per configuration, colour per model)."""
    plt = pyplot()
    base = _default(cases)
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = ["-", "--", ":", "-."]
    for ax, panel, field, unit in ((axs[0], "accel", "u_max", "rad/s^2"), (axs[1], "speed", "v_ref", "m/s")):
        group = sorted([c for c in cases if c["panel"] == panel] + ([base] if base else []), key=lambda c: c[field])
        for k, c in enumerate(group):
            tag = f"{field} = {c[field]:g} {unit}" + ("" if c["feasible"] else " (cannot follow)")
            for m in MODEL_LABELS:
                rows = [r for r in c.get("rows") or [] if r["model"] == m and r["J_follow"]["median"] is not None]
                if rows:
                    ax.plot([r["horizon"] for r in rows], [r["J_follow"]["median"] for r in rows],
                            styles[k % len(styles)], marker="o", ms=3, color=MODEL_COLORS[m],
                            label=f"{MODEL_LABELS[m]}, {tag}")
            if not c.get("rows"):
                ax.plot([], [], styles[k % len(styles)], color="0.5", label=tag)
        ax.set_xlabel("horizon N [steps of 10 ms]")
        ax.set_ylabel("median J_follow")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title({"accel": "acceleration limit", "speed": "path speed"}[panel])
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def study_figures(cases: Sequence[Dict], out: str) -> Dict[str, str]:
    """Draw the three figures of the study's (fitted) cases into ``out``;
    returns {name: path}."""
    import os

    paths = {"heatmaps": os.path.join(out, "heatmaps.png"), "needed_horizon": os.path.join(out, "needed_horizon.png"),
             "limits_speed": os.path.join(out, "limits_speed.png")}
    heatmaps(cases, paths["heatmaps"])
    needed_horizons(cases, paths["needed_horizon"])
    limit_speed_panels(cases, paths["limits_speed"])
    return paths
