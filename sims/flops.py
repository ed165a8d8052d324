"""Floating-point work of the interior-point iteration, for roofline-style
rates (``python -m sims.profile_gpu flops``, and the ``trace`` part's
TFLOP/s), and the batch of mixed-model OCP data the GPU profiles share.

The counts are XLA's cost analysis of the XLA forms of the iteration's
stages, which the fused GPU kernels compute as well: they are the work the
algorithm asks for, not what a kernel's padding or a vmapped switch's
unused branches add.
"""
from __future__ import annotations

from typing import Dict

import numpy as np


def _stack(items):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)


def task_batch(batch: int, N: int):
    """A batch of mixed-model OCP data (a third of each model, surfaces with
    structure) and states near the start pose, (data, X (batch, N, 12))."""
    import jax.numpy as jnp

    from jaxsf import config
    from jaxsf.mpc import ocp, tasks
    from jaxsf.surface import models, spline

    cfg = config.default_config()
    rng = np.random.default_rng(0)
    frame = spline.surface_frame(cfg.surface)
    x0, _ = tasks.start_state(spline.make_bspline(0, cfg.surface), frame, cfg)
    X = np.concatenate([np.asarray(x0[:6]) + rng.uniform(-0.1, 0.1, (batch, N, 6)),
                        rng.uniform(-1.0, 1.0, (batch, N, 6))], axis=-1)
    p = np.asarray(frame.to_surface_point(jnp.asarray(X[0, 0, :3])))  # near the surface point under the tool
    surfs = []
    for b in range(batch):
        m = models.mixed_params(b % 3, spline.make_bspline(b % 10, cfg.surface), cfg.estimator.n_rbf)
        m = m._replace(quadratic=models.QuadraticParams(jnp.asarray(rng.uniform(-0.5, 0.5, 6))),
                       rbfn=models.RBFNParams(jnp.asarray(rng.uniform(-0.05, 0.05, 5)),
                                              jnp.asarray(rng.uniform(3.0, 10.0, 5)),
                                              jnp.asarray(p[:2] + rng.uniform(-0.1, 0.1, (5, 2)))))
        surfs.append(m)
    surf = _stack(surfs)
    data = ocp.OCPData(jnp.asarray(X[:, 0]), surf, _stack([frame] * batch),
                       _stack([tasks.task_params(cfg.task)] * batch), jnp.ones((batch, N)))
    return cfg, data, jnp.asarray(X)


def iteration_flops(N: int = 50, ls_batch: int = 4) -> Dict[str, Dict[str, float]]:
    """{model: {"derivatives", "errors", "riccati", "total"}}: flop of one
    interior-point iteration of one N-stage problem at its least work, by
    XLA's cost analysis of the XLA forms (what the fused kernels compute):
    the task derivatives once, the task errors 1 + ``ls_batch`` times (the
    iterate and one line-search trip), the Riccati recursion once.  The
    analysis counts a loop's body once, so the recursion is N times its
    per-stage count (the bodies of a short solve, checked against a longer
    one).  Corrections and further trips add Riccati solves and errors."""
    import jax
    import jax.numpy as jnp

    from jaxsf import config
    from jaxsf.mpc import ocp, riccati

    def count(f, *args):
        c = jax.jit(f).lower(*args).compile().cost_analysis()
        return float((c[0] if isinstance(c, list) else c)["flops"])

    cfg, data, X = task_batch(1, N)
    d0, x = jax.tree.map(lambda a: a[0], data), X[0]

    def qp(n):
        return (jnp.broadcast_to(jnp.eye(12), (n, 12, 12)), jnp.ones((n, 12)), jnp.ones((n, 6)), jnp.ones((n, 6)))

    f4, f8 = (count(lambda *a: riccati.riccati_solve(cfg.sim.dt, *a), *qp(n)) for n in (4, 8))
    per_stage = f4 if f4 == f8 else (f8 - f4) / 4.0  # the loops unrolled: the difference is 4 stages
    out = {}
    for kind in config.MODEL_KINDS:
        st = ocp.OCPStatic(kind, N, cfg.sim.dt, cfg.robot, cfg.tool)
        dk = d0._replace(surf=getattr(d0.surf, kind))
        parts = {"derivatives": count(lambda d, x_: ocp.stage_derivatives(st, d, x_), dk, x),
                 "errors": (1 + ls_batch) * count(lambda d, x_: ocp.stage_errors(st, d, x_), dk, x),
                 "riccati": N * per_stage}
        parts["total"] = sum(parts.values())
        out[kind] = parts
    return out


def flops(ls_batch: int, N: int = 50):
    """Print :func:`iteration_flops` per model and their mean (MFLOP)."""
    per = iteration_flops(N, ls_batch)
    for kind, parts in per.items():
        print(f"flops {kind} N={N} ls{ls_batch}: " + ", ".join(f"{k} {v / 1e6:.3f}" for k, v in parts.items())
              + " MFLOP per iteration", flush=True)
    print(f"flops mean {np.mean([p['total'] for p in per.values()]) / 1e6:.3f} MFLOP per problem and iteration",
          flush=True)
    return per
