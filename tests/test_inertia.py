"""The Newton step's inertia correction (jaxsf.mpc.barrier.newton_step): a
step that falls back to the Gauss-Newton Hessian counts as corrected, so
the barrier parameter does not fall after it (jaxsf.mpc.barrier.update_mu).

The data is a recorded OCP of tests/data/stalled_ocps.npz
(tests/stalled.py), whose exact Hessian is indefinite on a rough surface.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsf.mpc import barrier, ocp
from tests.stalled import CFG, stalled_ocps


def _state(pb, warm, S_scale=1.0):
    """An IPState at the warm start (what newton_step reads: sol, E, J, S,
    delta), its residual curvature S scaled by ``S_scale``."""
    E, J, S = barrier.derivatives(pb, warm.X)
    z = jnp.asarray(0.0)
    return barrier.IPState(warm._replace(mu=jnp.asarray(CFG.mpc.mu_init)), E, J, S_scale * S, z, z, z,
                           jnp.asarray(0), jnp.asarray(0), jnp.asarray(False), z)


@pytest.fixture(scope="module")
def problem():
    _, kind, horizon, (data, warm) = stalled_ocps()[0]
    st = ocp.OCPStatic(kind, horizon, CFG.mpc.dt, CFG.robot, CFG.tool)
    return barrier.problem(st, CFG.mpc, data), warm


def test_plain_step_is_corrected_exactly_when_shifted(problem):
    pb, warm = problem
    nt = jax.jit(lambda: barrier.newton_step(pb, _state(pb, warm)))()
    assert bool(nt.ok) and bool(nt.corrected) == bool(nt.delta > 0)


@pytest.mark.parametrize("kkt_solver", ["riccati", "fused"])
@pytest.mark.parametrize("vmapped", [False, True])
def test_gauss_newton_fallback(problem, vmapped, kkt_solver):
    """Where no shift makes the Hessian positive definite (the residual
    curvature S scaled by -1e30, beyond every shift of the
    _DELTA_TRIES), the step is the Gauss-Newton Hessian's,
    taken with delta 0 and counted as corrected: bit for bit the step at
    S = 0, whose exact Hessian is the Gauss-Newton one (not corrected).
    Vmapped beside a problem that needs no fallback, each gets its own step;
    both forms of the fallback (a branch after the correction loop; its
    last try under "fused") alike."""
    pb, warm = problem
    pb = pb._replace(cfg=dataclasses.replace(pb.cfg, kkt_solver=kkt_solver))
    states = [_state(pb, warm, a) for a in (-1e30, 0.0)]
    if vmapped:
        stacked = jax.tree.map(lambda *x: jnp.stack(x), *states)
        both = jax.jit(jax.vmap(lambda s: barrier.newton_step(pb, s)))(stacked)
        fall, gn = (jax.tree.map(lambda x, i=i: x[i], both) for i in range(2))
    else:
        fall, gn = (jax.jit(lambda s: barrier.newton_step(pb, s))(s) for s in states)
    assert bool(gn.ok) and not bool(gn.corrected) and float(gn.delta) == 0.0
    assert bool(fall.ok) and bool(fall.corrected) and float(fall.delta) == 0.0
    np.testing.assert_array_equal(np.asarray(fall.dU), np.asarray(gn.dU))
    np.testing.assert_array_equal(np.asarray(fall.dX), np.asarray(gn.dX))
    assert np.all(np.isfinite(np.asarray(fall.dU))) and np.any(np.asarray(fall.dU) != 0.0)
