"""The paper's Fig. 3: the local quadratic and RBFN fits over the true surface.

``python -m sims.fig3 --out DIR [--seed S] [--steps K]`` moves the task frame
kinematically (IK, no MPC) along the ideal path x = 0.7 m from y = -0.75 m at
0.25 m/s for K control steps, runs both estimators on the scans, and writes
DIR/fig3.png: (a) the cross-section along y through the task frame, with the
buffer points and the region ahead the MPC extrapolates into (up to
0.5 s x 0.25 m/s = 12.5 cm past the task frame); (b) the cross-section along
x through the task frame; (c, d) maps of each fit's error against the truth
around the task frame, with the buffer points.

:func:`path_scans` and :func:`run_estimator` (the scan sequence and the
estimator run over it) also serve the estimator's tests and
``sims.bench_estimator``.
"""
from __future__ import annotations

import argparse
import functools
import os
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxsf.config import EstimatorConfig, ExperimentConfig  # noqa: E402
from jaxsf.mpc import tasks  # noqa: E402
from jaxsf.robot import kinematics  # noqa: E402
from jaxsf.sensing import estimator as E, laser as sensor  # noqa: E402
from jaxsf.sensing.laser import Scan  # noqa: E402
from jaxsf.surface import models  # noqa: E402
from jaxsf.surface import spline as surfaces  # noqa: E402

AHEAD = 0.125  # m, longest MPC horizon 0.5 s x 0.25 m/s


# ---------------------------------------------------------------- scan sequences (this figure, tests, benchmarks)

class PathScans(NamedTuple):
    """A kinematic scan sequence of K steps (:func:`path_scans`)."""

    q: jnp.ndarray  # (K, 6) joint angles [rad]
    scans: Scan  # leading axis K
    ik_residual: jnp.ndarray  # (K,) max-norm pose error of the IK


@functools.partial(jax.jit, static_argnames=("cfg",))
def path_scans(spline, frame, ys, cfg: ExperimentConfig = ExperimentConfig()) -> PathScans:
    """Kinematic (no MPC) scan sequence along the ideal path: for each ys[k]
    [m] the task frame is put on the target pose at (cfg.task.x_ref, ys[k])
    by IK (from the scenario's seed configuration for the first, warm-started from the previous
    solution afterwards, so it stays on the seed's branch) and scanned."""
    xr = cfg.task.x_ref

    def ik(q_prev, y, iters):
        T = tasks.target_pose(spline, frame, jnp.stack([jnp.asarray(xr, ys.dtype), y]))
        return kinematics.inverse_kinematics(T, q_prev, cfg.robot, cfg.tool, iters=iters)

    first = ik(jnp.asarray(cfg.robot.q_seed), ys[0], 60)

    def body(q_prev, y):
        res = ik(q_prev, y, 8)
        return res.q, (res.q, res.residual)

    _, (qs, resid) = jax.lax.scan(body, first.q, ys)
    scans = jax.vmap(lambda q: sensor.scan(q, "ground_truth", spline, frame, cfg.robot, cfg.tool))(qs)
    return PathScans(qs, scans, resid)


def run_estimator(kind: str, scans: Scan, cfg: EstimatorConfig = EstimatorConfig(), params=None):
    """Run the estimator over a scan sequence (leading axis K): init on the
    first, step on the rest.  Returns the final state and the stacked states
    after every step (K, ...)."""
    first = jax.tree.map(lambda v: v[0], scans)
    rest = jax.tree.map(lambda v: v[1:], scans)
    s0 = E.estimator_init(kind, first, cfg, params)

    def body(s, sc):
        s2 = E.estimator_step(kind, s, sc, cfg)
        return s2, s2

    sK, hist = jax.lax.scan(body, s0, rest)
    hist = jax.tree.map(lambda h, v: jnp.concatenate([v[None], h]), hist, s0)
    return sK, hist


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
    scans = path_scans(spline, frame, ys, cfg).scans
    fits = {k: run_estimator(k, scans, cfg.estimator)[0] for k in ("quadratic", "rbfn")}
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
