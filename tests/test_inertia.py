"""The Newton step's inertia correction (jaxsf.mpc.barrier.newton_step): a
step that falls back to the Gauss-Newton Hessian counts as corrected, so
the barrier parameter does not fall after it (jaxsf.mpc.barrier.update_mu).

The data is a recorded OCP of tests/data/stalled_ocps.npz
(tests/stalled.py), whose exact Hessian is indefinite on a rough surface.
"""
import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.mpc import barrier, ocp
from tests.stalled import CFG, stalled_ocps


def _state(pb, warm):
    """An IPState at the warm start (what newton_step reads: sol, E, J, S, delta)."""
    E, J, S = barrier.derivatives(pb, warm.X)
    z = jnp.asarray(0.0)
    return barrier.IPState(warm._replace(mu=jnp.asarray(CFG.mpc.mu_init)), E, J, S, z, z, z,
                           jnp.asarray(0), jnp.asarray(0), jnp.asarray(False), z)


def test_gauss_newton_fallback_counts_as_corrected(monkeypatch):
    """Where no delta gives a usable step, the Gauss-Newton Hessian's step is
    taken with delta 0; it must still count as corrected.  The QP solves of
    the exact and the shifted Hessians are made to fail (non-finite), the
    third traced solve (the fallback's) is the real one."""
    _, kind, horizon, (data, warm) = stalled_ocps()[0]
    st = ocp.OCPStatic(kind, horizon, CFG.mpc.dt, CFG.robot, CFG.tool)
    pb = barrier.problem(st, CFG.mpc, data)
    s = _state(pb, warm)
    plain = jax.jit(lambda: barrier.newton_step(pb, s))()
    assert bool(plain.corrected) == bool(plain.delta > 0)

    real, calls = barrier.qp_step, []

    def failing(*a, **k):
        calls.append(1)
        dU, dX = real(*a, **k)
        return (dU, dX) if len(calls) == 3 else (dU * jnp.nan, dX * jnp.nan)

    monkeypatch.setattr(barrier, "qp_step", failing)
    nt = jax.jit(lambda: barrier.newton_step(pb, s))()
    assert len(calls) == 3, "exact, shifted and Gauss-Newton solves each traced once"
    assert bool(nt.ok) and float(nt.delta) == 0.0 and np.all(np.isfinite(np.asarray(nt.dU)))
    assert bool(nt.corrected)
