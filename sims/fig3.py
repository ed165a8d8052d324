"""The paper's Fig. 3: the local quadratic and RBFN fits over the true surface.

``python -m sims.fig3 --out DIR [--seed S] [--steps K]`` moves the task frame
kinematically (IK, no MPC) along the ideal path x = 0.7 m from y = -0.75 m at
0.25 m/s for K control steps, runs both estimators on the scans, and writes
DIR/fig3.png: (a) the cross-section along y through the task frame, with the
buffer points and the region ahead the MPC extrapolates into (up to
0.5 s x 0.25 m/s = 12.5 cm past the task frame); (b) the cross-section along
x through the task frame; (c, d) maps of each fit's error against the truth
around the task frame, with the buffer points.
"""
from __future__ import annotations

import argparse
import os

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxsf.sensing import estimator as E  # noqa: E402
from jaxsf.surface import models  # noqa: E402
from jaxsf.surface import spline as surfaces
from jaxsf.config import ExperimentConfig  # noqa: E402

AHEAD = 0.125  # m, longest MPC horizon 0.5 s x 0.25 m/s


def heights(kind, params, X, Y):
    f = jax.vmap(lambda x, y: models.height(kind, params, x, y))
    return np.asarray(f(jnp.ravel(X), jnp.ravel(Y))).reshape(np.shape(X))


def main(argv=None):
    from jaxsf import runtime

    runtime.setup()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args(argv)
    cfg = ExperimentConfig()
    frame = surfaces.surface_frame(cfg.surface)
    spline = surfaces.make_bspline(args.seed)
    dy = cfg.task.v_ref * cfg.sim.dt
    ys = cfg.sim.start_xy[1] + dy * jnp.arange(args.steps)
    scans = E.path_scans(spline, frame, ys, cfg).scans
    fits = {k: E.run_estimator(k, scans, cfg.estimator)[0] for k in ("quadratic", "rbfn")}
    xt, yt = cfg.task.x_ref, float(ys[-1])
    buf = fits["rbfn"].buffer
    P = np.asarray(buf.points)[np.asarray(buf.valid)]
    style = {"ground_truth": ("k", "true surface"), "quadratic": ("tab:orange", "quadratic fit (eq. 2)"),
             "rbfn": ("tab:blue", "RBFN fit (eqs. 3-4)")}
    params = {"ground_truth": spline, **{k: s.params for k, s in fits.items()}}

    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    yy = np.linspace(yt - 0.1, yt + AHEAD + 0.05, 300)
    xx = np.linspace(xt - 0.12, xt + 0.12, 300)
    for kind, p in params.items():
        c, lab = style[kind]
        ax[0, 0].plot(yy, 1e3 * heights(kind, p, np.full_like(yy, xt), yy), color=c, label=lab)
        ax[0, 1].plot(xx, 1e3 * heights(kind, p, xx, np.full_like(xx, yt)), color=c, label=lab)
    mid = np.abs(P[:, 0] - xt) < 0.005  # the centre beam's points lie in this section
    ax[0, 0].plot(P[mid, 1], 1e3 * P[mid, 2], ".", color="gray", ms=4, label="buffer points (centre beam)")
    ax[0, 0].axvspan(yt, yt + AHEAD, color="tab:green", alpha=0.1, label="MPC look-ahead (12.5 cm)")
    ax[0, 0].axvline(yt, color="tab:green", lw=1)
    ax[0, 0].set(xlabel="y [m] (x = %.2f m)" % xt, ylabel="z [mm]",
                 title=f"(a) along the path, task frame at y = {yt:.3f} m")
    ax[0, 1].axvline(xt, color="tab:green", lw=1)
    ax[0, 1].axvspan(P[:, 0].min(), P[:, 0].max(), color="gray", alpha=0.1, label="buffer x extent")
    ax[0, 1].set(xlabel=f"x [m] (y = {yt:.3f} m)", ylabel="z [mm]", title="(b) across the path at the task frame")
    for a in ax[0]:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    Xg, Yg = np.meshgrid(np.linspace(xt - 0.1, xt + 0.1, 81), np.linspace(yt - 0.05, yt + AHEAD + 0.025, 81))
    truth = heights("ground_truth", spline, Xg, Yg)
    errs = {k: 1e3 * (heights(k, params[k], Xg, Yg) - truth) for k in fits}
    lim = max(np.percentile(np.abs(e), 99) for e in errs.values())
    for a, (kind, e) in zip(ax[1], errs.items()):
        cs = a.contourf(Xg, Yg, e, levels=np.linspace(-lim, lim, 21), cmap="RdBu_r", extend="both")
        a.plot(P[:, 0], P[:, 1], ".", color="k", ms=2)
        a.plot([xt], [yt], "g*", ms=12, label="task frame")
        a.axhline(yt + AHEAD, color="tab:green", ls="--", lw=1, label="12.5 cm ahead")
        a.set(xlabel="x [m]", ylabel="y [m]", title=f"({'cd'[list(errs).index(kind)]}) {style[kind][1]}: "
              f"error vs truth [mm]", aspect="equal")
        a.legend(fontsize=8, loc="lower right")
        fig.colorbar(cs, ax=a)
    fig.suptitle(f"Fig. 3: local surface fits after {args.steps} steps (surface {args.seed}, kinematic path)")
    fig.tight_layout()
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "fig3.png")
    fig.savefig(path, dpi=120)
    print(path)


if __name__ == "__main__":
    main()
