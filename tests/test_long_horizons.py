"""The longest horizons: full 600-step closed loops at N = 50 for each
model (claim 4 and a physical check), and N = 30, 40, 50 OCPs posed at their
recorded states, solved against IPOPT."""
import functools

import jax
import numpy as np
import pytest

import jaxsf
from jaxsf.loop import closed_loop as sim
from jaxsf.mpc import solver, tasks
from jaxsf.mpc.ocp import OCPStatic, make_data
from jaxsf.surface import models
from jaxsf.surface.spline import make_bspline, surface_frame
from tests.refsolvers import require_casadi

require_casadi("ipopt")
from jaxsf.reference import casadi_ocp  # noqa: E402

CFG = jaxsf.default_config()
KINDS = ("quadratic", "rbfn", "ground_truth")
N_LOOP = 50
SEED = 0
TOL_OBJ = 1e-6  # relative, against IPOPT at tol 1e-10 (as for N = 20 in test_solver)
# What a scaled-KKT tolerance of 1e-9 buys in the objective, absolute: 10 tol
# on the 1e4-scaled cost (test_solver.OBJ_FLOOR).  The OCPs here are posed
# where the loop follows the surface, with objectives of 1e-10 to 1e-7.
OBJ_FLOOR = 10 * CFG.mpc.tol / CFG.mpc.obj_scale


@functools.partial(jax.jit, static_argnums=(0, 3))
def _advance(static, run, s, n):
    return sim.loop_advance(static, run, s, n)


@pytest.fixture(scope="module")
def full_runs():
    """Surface 0, N = 50, 600 steps per model through one mixed program, in
    two halves of 300 steps: {model: (StepLog over 600 steps, LoopState at
    step 300)}."""
    static = sim.LoopStatic("mixed", N_LOOP, CFG)
    sp, fr = make_bspline(SEED, CFG.surface), surface_frame(CFG.surface)
    init = jax.jit(lambda r: sim.loop_init(static, r))
    out = {}
    for m in KINDS:
        run = sim.make_run(sp, fr, CFG, N_LOOP, seed=SEED, model=m)
        s300, a = _advance(static, run, init(run), 300)
        _, b = _advance(static, run, s300, 300)
        log = jax.tree.map(lambda x, y: np.concatenate([np.asarray(x), np.asarray(y)]), a, b)
        out[m] = (log, s300)
    return out


@pytest.mark.parametrize("model", KINDS)
def test_full_run_claim4(full_runs, model):
    """Every one of the 600 solves converged, no fallback input, and the
    applied inputs and the velocities within their limits."""
    log, _ = full_runs[model]
    assert log.u.shape == (600, 6)
    assert np.all(log.mpc_status == solver.SolveStatus.CONVERGED) and not np.any(log.fallback)
    assert np.max(np.abs(log.u)) <= CFG.robot.u_max and np.max(np.abs(log.x[:, 6:])) <= CFG.robot.qd_max
    assert np.max(log.mpc_kkt) <= CFG.mpc.tol


def test_ground_truth_follows_the_surface_after_the_start(full_runs):
    """Ground truth, N = 50, once the start from rest is over (t >= 2 s):
    the tool stays within 1 mm of the true surface (e_1) and its speed along
    the path within 1 % of 0.25 m/s (e_5); before, it was not (the check
    is not vacuous)."""
    log, _ = full_runs["ground_truth"]
    k = CFG.sim.follow_step
    assert np.max(np.abs(log.e[k:, 0])) < 1e-3
    assert np.max(np.abs(log.e[k:, 4])) < 0.01 * CFG.task.v_ref
    assert np.max(np.abs(log.e[:k, 4])) > 0.5 * CFG.task.v_ref


def _own(params: models.MixedParams, kind: str):
    return getattr(params, kind)


@functools.lru_cache(maxsize=None)
def _solve(horizon: int):
    """The jitted solve of the mixed OCP (the model is the data's): one
    program for the three models."""
    st = OCPStatic(models.MIXED, horizon, CFG.mpc.dt, CFG.robot, CFG.tool)
    return jax.jit(lambda d, w: solver.solve(st, CFG.mpc, d, w))


@pytest.mark.parametrize("horizon", [pytest.param(30, marks=pytest.mark.slow),
                                     pytest.param(40, marks=pytest.mark.slow), 50])
@pytest.mark.parametrize("model", KINDS)
def test_long_ocp_at_a_recorded_state_matches_ipopt(full_runs, model, horizon):
    """The OCP of horizon ``horizon`` posed at the state and estimate the
    closed loop reached at step 300, from a cold start: jaxsf converges
    (scaled KKT <= tol) to IPOPT's objective (tol 1e-10) within 1e-6
    relative plus OBJ_FLOOR, and its iterate is strictly inside the bounds."""
    _, s = full_runs[model]
    params = _own(s.est.params, model)
    frame = surface_frame(CFG.surface)
    task = tasks.task_params(CFG.task)
    data = make_data(s.x, s.est.params, frame, task, horizon)
    sol, status, stats = _solve(horizon)(data, solver.cold_solution(horizon))
    assert int(status) == solver.SolveStatus.CONVERGED and float(stats.kkt) <= CFG.mpc.tol
    r = casadi_ocp.solve(np.asarray(s.x), model, params, frame, horizon=horizon, solver="ipopt", tol=1e-10,
                         task=CFG.task)
    assert r["success"], r.get("status")
    j = float(stats.objective)
    assert abs(j - r["obj"]) <= TOL_OBJ * r["obj"] + OBJ_FLOOR, (j, r["obj"])
    U, X = np.asarray(sol.U), np.asarray(sol.X)
    assert np.all(np.abs(U) < CFG.robot.u_max) and np.all(np.abs(X[:, 6:]) < CFG.robot.qd_max)
