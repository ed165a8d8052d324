"""Per-step estimator time (docs/scenario.md, "What is measured": estimator compute time).

``python -m sims.bench_estimator [--seed S] [--steps K]`` prints, for each
model, the median and 95th percentile of the wall time of one jitted
``estimator_step`` (single instance, float64, CPU, ``block_until_ready``),
warm-started along a real scan sequence (IK along the ideal path of surface
``S``, no MPC), after a warm-up pass that also compiles.  The paper's bar is
5 ms; the target for the RBFN is 0.5 ms.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.config import ExperimentConfig
from jaxsf.sensing import estimator as E
from jaxsf.surface import spline as surfaces
from sims.fig3 import path_scans, run_estimator


def time_model(kind: str, scans, ec, repeats: int = 3):
    """Per-step times [s] over ``repeats`` passes of the scan sequence
    (the first pass, compile included, is discarded)."""
    step = jax.jit(lambda s, sc: E.estimator_step(kind, s, sc, ec))
    n = scans.valid.shape[0]
    seq = [jax.tree.map(lambda v, i=i: v[i], scans) for i in range(n)]
    times = []
    for rep in range(repeats + 1):
        state = jax.block_until_ready(E.estimator_init(kind, seq[0], ec))
        for sc in seq[1:]:
            t0 = time.perf_counter()
            state = jax.block_until_ready(step(state, sc))
            if rep:
                times.append(time.perf_counter() - t0)
    return np.asarray(times), state


def main(argv=None):
    from jaxsf import runtime

    runtime.setup()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args(argv)
    cfg = ExperimentConfig()
    frame = surfaces.surface_frame(cfg.surface)
    ys = cfg.sim.start_xy[1] + cfg.task.v_ref * cfg.sim.dt * jnp.arange(args.steps)
    scans = path_scans(surfaces.make_bspline(args.seed), frame, ys, cfg).scans
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"{platform.platform()}, jax {jax.__version__} on {jax.devices()[0].platform}")
    print(f"surface {args.seed}, {args.steps - 1} steps along the path, L = {cfg.estimator.buffer_len}, "
          f"max_iter = {cfg.estimator.max_iter}")
    print(f"{'model':<24}{'median [ms]':>12}{'p95 [ms]':>10}{'max [ms]':>10}{'mean iters':>11}")
    variants = [("quadratic", "quadratic", cfg.estimator),
                ("rbfn", "rbfn", cfg.estimator),
                ("rbfn (no cold restart)", "rbfn", dataclasses.replace(cfg.estimator, rbfn_restart=False))]
    for label, kind, ec in variants:
        t, _ = time_model(kind, scans, ec)
        _, hist = run_estimator(kind, scans, ec)
        it = float(np.mean(np.asarray(hist.iterations)[1:]))
        print(f"{label:<24}{1e3 * np.median(t):>12.3f}{1e3 * np.percentile(t, 95):>10.3f}"
              f"{1e3 * np.max(t):>10.3f}{it:>11.1f}")


if __name__ == "__main__":
    main()
