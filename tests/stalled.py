"""The recorded OCPs of tests/data/stalled_ocps.npz (see tests/test_solver_stalls.py)."""
import os

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.config import ExperimentConfig, SurfaceConfig
from jaxsf.mpc import ocp, solver, tasks
from jaxsf.surface import models
from jaxsf.surface import spline as surfaces

DATA = os.path.join(os.path.dirname(__file__), "data", "stalled_ocps.npz")
CFG = ExperimentConfig(surface=SurfaceConfig(amplitude=0.10))


def template(kind: str, horizon: int):
    """An (OCPData, Solution) of the right structure (values unused)."""
    surf = {"ground_truth": lambda: surfaces.make_bspline(0, CFG.surface),
            "quadratic": lambda: models.QuadraticParams(jnp.zeros(6)),
            "rbfn": lambda: models.RBFNParams(jnp.zeros(5), jnp.zeros(5), jnp.zeros((5, 2)))}[kind]()
    data = ocp.make_data(jnp.zeros(12), surf, surfaces.surface_frame(CFG.surface), tasks.task_params(CFG.task),
                         horizon)
    z = lambda *s: jnp.zeros(s)  # noqa: E731
    warm = solver.Solution(z(horizon, 6), z(horizon, 12), z(horizon, 6), z(horizon, 6), z(horizon, 12),
                           z(horizon, 12), z())
    return data, warm


def stalled_ocps():
    """[(tag, kind, horizon, (OCPData, warm Solution))] of the recorded OCPs."""
    with np.load(DATA) as f:
        arrays = {k: f[k] for k in f.files}
    tags = sorted({k.split("/")[0] for k in arrays})
    cases = []
    for tag in tags:
        kind, rest = tag.split("_N")
        horizon = int(rest.split("_")[0])
        leaves = [jnp.asarray(arrays[f"{tag}/{j}"]) for j in range(sum(k.startswith(tag + "/") for k in arrays))]
        treedef = jax.tree.structure(template(kind, horizon))
        assert treedef.num_leaves == len(leaves), tag
        cases.append((tag, kind, horizon, jax.tree.unflatten(treedef, leaves)))
    return cases
