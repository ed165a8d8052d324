"""OCPs of the rough-surface sweep where an interior-point SQP without the
safeguards below stops at its iteration limit, solved and compared with IPOPT.

tests/data/stalled_ocps.npz holds nine OCPs (state, surface or estimate,
warm start) recorded from the closed loop of ``python -m sims.sweep
--amplitude 0.10`` at the steps where such a solver takes all ``max_iter``
= 60 iterations: ground truth at N = 20 (surfaces 1 and 9), N = 30 (surface 8,
three steps) and N = 50 (surfaces 3 and 8), the quadratic model at N = 50
(surface 8) and the RBFN at N = 30 (surface 6).  At these states the exact
Hessian is indefinite near the optimum and one input sits against its
bound with a vanishing multiplier, the two cases the solver's inertia
correction and multiplier safeguard are for.  At the N = 50 one the warm
start's Newton step is positive definite but ~100 times longer than the
input box (the case for growing the correction until the step fits the
box); at surface 9's, with that growth alone, a step was blocked where
E_0 was already 1e-5 of the start's, and mu then rose ten-fold per
iteration to mu_cold (the case for the fraction to boundary's 1 - 1e-6
cap).  At surface 3's, mu went from 3e-8, where the exact Hessian is
positive definite, to 1e-10, where it is not, in one step, and the inputs
of the nearly flat redundant direction then bounced between their bounds
(the case for mu's linear decrease, only after uncorrected steps).
Each is solved from its recorded warm start as the loop solves it,
and must converge (scaled KKT error below tol, within max_iter) to IPOPT's
objective (tol 1e-10, the same warm start) within 1e-6 relative.
"""
import numpy as np
import pytest

from tests.refsolvers import require_casadi

ca = require_casadi("ipopt")

import jax  # noqa: E402

from jaxsf.config import ExperimentConfig, SurfaceConfig  # noqa: E402
from jaxsf.mpc import ocp, solver  # noqa: E402
from jaxsf.reference import casadi_ocp as ref  # noqa: E402
from tests.stalled import stalled_ocps  # noqa: E402

CFG = ExperimentConfig(surface=SurfaceConfig(amplitude=0.10))
TOL_OBJ = 1e-6  # relative, against IPOPT at tol 1e-10 (as tests/test_solver.py)


@pytest.mark.parametrize("kind,horizon,case", [pytest.param(k, n, c, id=tag) for tag, k, n, c in stalled_ocps()])
def test_stalled_ocp_converges_to_ipopt(kind, horizon, case):
    data, warm = case
    st = ocp.OCPStatic(kind, horizon, CFG.mpc.dt, CFG.robot, CFG.tool)
    sol, status, stats = jax.jit(lambda d, w: solver.solve(st, CFG.mpc, d, w))(data, warm)
    it = int(stats.iterations)
    assert solver.SolveStatus(int(status)) == solver.SolveStatus.CONVERGED, \
        f"status {solver.SolveStatus(int(status)).label} after {it} iterations, kkt {float(stats.kkt):.3e}"
    assert float(stats.kkt) <= CFG.mpc.tol and it < CFG.mpc.max_iter

    x0 = np.asarray(data.x0)
    o = ref.get_solver(kind, horizon, ref.shape_of(kind, data.surf), "ipopt", obj_scale=CFG.mpc.obj_scale)
    r = o.solve(x0, data.surf, data.frame, data.task,
                warm=(np.vstack([x0, np.asarray(warm.X)]), np.asarray(warm.U)))
    assert r["success"]
    obj, obj_ref = float(stats.objective), float(r["obj"])
    assert abs(obj - obj_ref) <= TOL_OBJ * abs(obj_ref), (obj, obj_ref)
