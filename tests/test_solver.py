"""The JAX interior-point SQP (jaxsf.mpc.solver) against IPOPT, on real OCPs.

Instances (N = 20, one jit(vmap(solve)) batch per model; a "small" set of
3 x 9 by default, the "full" 3 x 40 marked slow; see SETS):

* ground truth: 20 states of the closed loop on surface 0 (acceleration
  limits active on most of steps 0..190), warm-started as the loop does; 12
  random states near the start pose of surfaces 1..9 with joints driven
  towards their velocity limit (|qd| in [0.9, 0.999]);
* quadratic and RBFN: the estimator run on the loop's laser scans, its
  estimate at 20 loop states; 12 random states with estimates fitted on
  scans of surfaces 1..4 along the path;
* loop states with the joint velocities scaled to a largest |qd| of 0.995
  and v_ref = 2 m/s (velocity bounds active at the optimum);
* per model some with lambda = 1e-4 (well conditioned: inputs comparable).

Checked, at the scenario's tolerance (1e-9 on the 1e4-scaled objective):
objective within 1e-6 relative of IPOPT's at tol 1e-10 or below it; KKT
residuals, scaled as IPOPT's, from the reference's independent CasADi
derivatives at the JAX primal-dual point, below 1e-9 and consistent with
the solver's stats; u_0 equal to IPOPT's to 1e-6 at lambda = 1e-4; a
vmapped batch equal to one-by-one solves to 1e-10; a padded horizon equal
to the unpadded OCP; safe_input's limits (hypothesis); the fallbacks and
a poisoned problem inside a batch.  Linear algebra and line search:
tests/test_riccati.py.
"""
import dataclasses

import numpy as np
import pytest

from tests.refsolvers import require_casadi

ca = require_casadi("ipopt")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as hst  # noqa: E402

from jaxsf.config import ExperimentConfig  # noqa: E402
from jaxsf.loop.closed_loop import LoopStatic, make_run  # noqa: E402
from jaxsf.mpc import ocp, solver, tasks  # noqa: E402
from jaxsf.reference import casadi_ocp as ref  # noqa: E402
from jaxsf.sensing import laser as sensor  # noqa: E402
from jaxsf.surface import spline as surfaces  # noqa: E402
from sims.closed_loop_states import SteppedLoop  # noqa: E402
from sims.fig3 import path_scans, run_estimator  # noqa: E402
from tests.stalled import stalled_ocps  # noqa: E402

N = 20
N_LOOP = 200  # closed-loop steps (covers the saturated phase, steps ~0..190 on surface 0)
KINDS = ("ground_truth", "quadratic", "rbfn")
CFG = ExperimentConfig()
FRAME = surfaces.surface_frame(CFG.surface)
TASK = tasks.task_params(CFG.task)
TASK_WC = TASK._replace(lam=jnp.asarray(1e-4))  # the well-conditioned variant
TASK_FAST = TASK._replace(v_ref=jnp.asarray(2.0))  # demands more speed than the joints have
TOL_OBJ = 1e-6  # relative, against IPOPT at tol 1e-10
TOL_KKT = 1e-9  # docs/scenario.md, "Convergence"
# What a scaled-KKT tolerance of 1e-9 buys in the objective, absolute: 10 tol
# on the 1e4-scaled cost.  Only near-zero-cost OCPs reach it: "full" loop
# step 126 (J = 5.6e-8) stops 1.7e-13 .. 4.8e-13 (3e-6 relative) above IPOPT;
# at tol 1e-10 it is 4e-10 from IPOPT, at 1e-11 below it (not another minimum).
OBJ_FLOOR = 10 * TOL_KKT / CFG.mpc.obj_scale
TOL_U0 = 1e-6  # at lambda = 1e-4
TOL_BATCH = 1e-10
LOOP_STEPS = np.linspace(0, N_LOOP - 1, 20).round().astype(int)


def _st(kind, horizon=N):
    return ocp.OCPStatic(kind, horizon, CFG.mpc.dt, CFG.robot, CFG.tool)


def _tree_stack(items):
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *items)


def _take(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


_BATCH_FNS = {}


def batch_solve(kind, horizon=N, cfg=CFG.mpc):
    key = (kind, horizon, cfg)
    if key not in _BATCH_FNS:
        st = _st(kind, horizon)
        _BATCH_FNS[key] = jax.jit(jax.vmap(lambda d, w: solver.solve(st, cfg, d, w)))
    return _BATCH_FNS[key]


def _random_state(rng, q_centre):
    """Near a pose, with one or two joints close to their velocity limit."""
    q = np.asarray(q_centre) + 0.03 * rng.standard_normal(6)
    qd = rng.uniform(-0.4, 0.4, 6)
    for j in rng.choice(6, size=rng.integers(1, 3), replace=False):
        qd[j] = rng.choice([-1.0, 1.0]) * rng.uniform(0.9, 0.999)
    return np.concatenate([q, qd])


@pytest.fixture(scope="module")
def loop():
    """The ground-truth closed loop of surface 0 at N = 20 (the scenario's defaults)."""
    spline = surfaces.make_bspline(0)
    sl = SteppedLoop(LoopStatic("ground_truth", N, CFG), make_run(spline, FRAME, CFG, N))
    recs = sl.run_steps(N_LOOP, warmup=False)
    return sl, recs


# Instance sets: (loop states, random states, velocity-pushed loop states, lambda = 1e-4 loop states)
# per model.  "full" (3 x 36 = 108 OCPs) is slow: IPOPT at tol 1e-10 and the
# batches take minutes on a shared 2-core CPU; "small" (3 x 9) runs by default.
SETS = {"small": (np.array([0, 40, 95, 150]), 2, (30, 120), (60,)),  # 9 per model
        "full": (LOOP_STEPS, 12, (20, 45, 70, 130), (5, 60, 150, 190))}  # 40 per model
SET_PARAMS = ["small", pytest.param("full", marks=pytest.mark.slow)]
_SETS = {}


def _velocity_pushed(x):
    """The loop's joint velocities scaled so the fastest joint runs at 0.995;
    with TASK_FAST (v_ref = 2 m/s) the optimum then runs into the velocity limit."""
    x = np.array(x)
    x[6:] *= 0.995 / np.max(np.abs(x[6:]))
    return x


def _build(loop, name):
    if name in _SETS:
        return _SETS[name]
    loop_idx, n_random, push_idx, wc_idx = SETS[name]
    sl, recs = loop
    rng = np.random.default_rng(4)
    xs = np.stack([np.asarray(r.data.x0) for r in recs])
    cold = solver.cold_solution(N)
    # Estimates of the closed loop's own scans (RBFN warm-started step to step).
    scans = jax.vmap(lambda q: sensor.scan(q, "ground_truth", recs[0].data.surf, FRAME, CFG.robot, CFG.tool))(
        jnp.asarray(xs[:, :6]))
    fits = {k: run_estimator(k, scans, CFG.estimator)[1].params for k in ("quadratic", "rbfn")}
    # Estimates on other surfaces, along the ideal path near the start.
    ys = CFG.sim.start_xy[1] + 0.0025 * jnp.arange(40)
    other = {}
    for seed in range(1, 1 + min(4, n_random)):
        ps = path_scans(surfaces.make_bspline(seed), FRAME, ys, CFG)
        other[seed] = (np.asarray(ps.q[-1]), {k: _take(run_estimator(k, ps.scans, CFG.estimator)[1].params, -1)
                                               for k in ("quadratic", "rbfn")})
    out = {}
    for kind in KINDS:
        data, warm, label = [], [], []

        def surf_at(k):
            return recs[k].data.surf if kind == "ground_truth" else _take(fits[kind], k)

        for k in loop_idx:
            data.append(ocp.make_data(xs[k], surf_at(k), FRAME, TASK, N))
            warm.append(recs[k].warm)
            label.append(f"loop step {k}")
        for i in range(n_random):
            if kind == "ground_truth":
                seed = 1 + i % 9
                spline = surfaces.make_bspline(seed)
                q_c = np.asarray(tasks.start_state(spline, FRAME, CFG)[0][:6])
                surf = spline
            else:
                seed = 1 + i % len(other)
                q_c, fit = other[seed]
                surf = fit[kind]
            data.append(ocp.make_data(_random_state(rng, q_c), surf, FRAME, TASK, N))
            warm.append(cold)
            label.append(f"random, surface {seed}")
        for k in push_idx:
            data.append(ocp.make_data(_velocity_pushed(xs[k]), surf_at(k), FRAME, TASK_FAST, N))
            warm.append(recs[k].warm)
            label.append(f"velocity-pushed, loop step {k}")
        for k in wc_idx:  # well-conditioned variant on loop states
            data.append(ocp.make_data(xs[k], surf_at(k), FRAME, TASK_WC, N))
            warm.append(recs[k].warm)
            label.append(f"lambda 1e-4, loop step {k}")
        inst = dict(data=_tree_stack(data), warm=_tree_stack(warm), label=label)
        sol, status, stats = jax.block_until_ready(batch_solve(kind)(inst["data"], inst["warm"]))
        ip = []
        for i in range(len(label)):
            d = _take(inst["data"], i)
            ip.append(ref.solve(np.asarray(d.x0), kind, d.surf, FRAME, horizon=N, solver="ipopt", task=d.task))
        out[kind] = (inst, dict(sol=sol, status=np.asarray(status), stats=stats, ipopt=ip))
    _SETS[name] = out
    return out


@pytest.fixture(scope="module")
def small(loop):
    return _build(loop, "small")


@pytest.fixture(params=SET_PARAMS)
def iset(request, loop):
    """(instances, solved) per model for the parametrized instance set."""
    return _build(loop, request.param)


@pytest.mark.parametrize("name", SET_PARAMS)
def test_instance_set_is_meaningful(loop, name):
    sets = _build(loop, name)
    n = sum(len(inst["label"]) for inst, _ in sets.values())
    assert n >= (100 if name == "full" else 27)
    u0_sat = qd_sat = 0
    for kind in KINDS:
        for r in sets[kind][1]["ipopt"]:
            assert r["success"], r["status"]
            u0_sat += np.max(np.abs(r["u"][0])) > 1.0 - 1e-6
            qd_sat += np.max(np.abs(r["x"][1:, 6:])) > 1.0 - 1e-6
    # both kinds of limit are active at the optimum in a good share of instances
    assert u0_sat >= n // 4 and qd_sat >= (4 if name == "full" else 2), (u0_sat, qd_sat)


PUSHED = "velocity-pushed"


def _select(inst, pushed):
    return [i for i, lbl in enumerate(inst["label"]) if lbl.startswith(PUSHED) == pushed]


def _check_objective(inst, s, kind, idx):
    bad = [(inst["label"][i], solver.SolveStatus(int(s["status"][i])).label) for i in idx if s["status"][i] != 0]
    assert not bad, bad
    ocp_ip = ref.get_solver(kind, N, ref.shape_of(kind, _take(inst["data"].surf, 0)), "ipopt")
    for i in idx:
        r = s["ipopt"][i]
        U, X = np.asarray(s["sol"].U[i]), np.asarray(s["sol"].X[i])
        x0 = np.asarray(inst["data"].x0[i])
        xt = np.vstack([x0, X])
        j_jax = float(s["stats"].objective[i])
        # the solver's reported objective is the scenario's cost of its trajectory (independent CasADi code)
        assert abs(ocp_ip.objective(xt, U, r["P"]) - j_jax) <= 1e-10 * j_jax
        assert j_jax <= r["obj"] * (1.0 + TOL_OBJ) + OBJ_FLOOR, (inst["label"][i], j_jax, r["obj"])
        # feasible: the box limits hold exactly (interior-point iterates are strictly inside)
        assert np.all(np.abs(U) < CFG.robot.u_max) and np.all(np.abs(X[:, 6:]) < CFG.robot.qd_max)


def _casadi_multipliers(st, data, sol):
    """The JAX primal-dual point in CasADi's convention (L = f + lam_g'g + lam_x'w,
    g_k = x_{k+1} - A x_k - B u_k, objective scaled by obj_scale): lam_g = minus
    the costates of the Lagrangian, lam_x = z_U - z_L, x_0 closed by its bound
    multiplier.  Gradients by autodiff of ocp.objective, not by the solver."""
    f = lambda U, X: CFG.mpc.obj_scale * ocp.objective(st, data, U, X)  # noqa: E731
    gu, gx = jax.grad(f, argnums=(0, 1))(sol.U, sol.X)
    gx = np.asarray(gx - sol.zl_x + sol.zu_x)
    A, _ = ocp.dynamics_matrices(st.dt)
    A = np.asarray(A)
    lam = np.zeros_like(gx)
    nxt = np.zeros(gx.shape[1])
    for k in range(gx.shape[0] - 1, -1, -1):
        lam[k] = gx[k] + A.T @ nxt
        nxt = lam[k]
    lam_g = -lam
    lxx = [A.T @ lam_g[0]] + [np.asarray(sol.zu_x[k] - sol.zl_x[k]) for k in range(gx.shape[0])]
    lxu = [np.asarray(sol.zu_u[k] - sol.zl_u[k]) for k in range(gx.shape[0])]
    parts = []
    for k in range(gx.shape[0]):
        parts += [lxx[k], lxu[k]]
    parts.append(lxx[-1])
    return lam_g.ravel(), np.concatenate(parts), np.asarray(gu)


def _check_kkt(inst, s, kind, idx):
    st = _st(kind)
    for i in idx:
        r = s["ipopt"][i]
        d, sol = _take(inst["data"], i), _take(s["sol"], i)
        lam_g, lam_x, gu = _casadi_multipliers(st, d, sol)
        x0 = np.asarray(d.x0)
        res = ref.kkt_residuals(dict(x=np.vstack([x0, np.asarray(sol.X)]), u=np.asarray(sol.U), lam_g=lam_g,
                                     lam_x=lam_x, P=r["P"]), kind, d.surf, x0=x0, solver="ipopt")
        lbl = inst["label"][i]
        assert res["ipopt_scaled"] < TOL_KKT, (lbl, res)
        assert res["primal"] < 1e-12, (lbl, res)
        assert float(s["stats"].kkt[i]) < TOL_KKT
        # Same meaning as the solver's own stats: the state rows vanish by the
        # costate construction, so the stationarity is the solver's reduced
        # gradient; lam_x = z_U - z_L can only lower the complementarity.
        # Round-off floor: the reference sums terms of size |lam| (costates of
        # the 1e4-scaled objective) in another order, so near-zero
        # stationarities agree only to ~N eps |lam|.
        floor = 4 * lam_g.size * np.finfo(float).eps * max(np.max(np.abs(lam_g)), np.max(np.abs(gu)), 1.0)
        assert abs(res["stationarity"] - float(s["stats"].stationarity[i])) <= (
            1e-6 * float(s["stats"].stationarity[i]) + floor), (lbl, res, s["stats"].stationarity[i], floor)
        assert res["complementarity"] <= float(s["stats"].complementarity[i]) * (1 + 1e-9) + 1e-16


@pytest.mark.parametrize("kind", KINDS)
def test_objective_matches_ipopt(iset, kind):
    inst, s = iset[kind]
    _check_objective(inst, s, kind, _select(inst, pushed=False))


@pytest.mark.parametrize("kind", KINDS)
def test_kkt_residuals_ipopt_scaled(iset, kind):
    inst, s = iset[kind]
    _check_kkt(inst, s, kind, _select(inst, pushed=False))


@pytest.mark.parametrize("kind", KINDS)
def test_active_velocity_limits(small, kind):
    inst, s = small[kind]
    idx = _select(inst, pushed=True)
    assert idx
    _check_objective(inst, s, kind, idx)
    _check_kkt(inst, s, kind, idx)


@pytest.mark.parametrize("kind", KINDS)
def test_u0_matches_ipopt_when_well_conditioned(iset, kind):
    inst, s = iset[kind]
    idx = [i for i, lbl in enumerate(inst["label"]) if lbl.startswith("lambda")]
    assert len(idx) >= 1
    for i in idx:
        du = np.max(np.abs(np.asarray(s["sol"].U[i, 0]) - s["ipopt"][i]["u"][0]))
        assert du < TOL_U0, (inst["label"][i], du)


def test_batch_equals_one_by_one(loop, small):
    sl, _ = loop
    inst, s = small["ground_truth"]
    for i in range(len(inst["label"])):  # loop states (saturated and not), random, pushed, lambda 1e-4
        sol1, status1, stats1 = sl.solve(_take(inst["data"], i), _take(inst["warm"], i))
        assert int(status1) == int(s["status"][i])
        assert int(stats1.iterations) == int(s["stats"].iterations[i])
        for a, b in zip(jax.tree.leaves(sol1), jax.tree.leaves(_take(s["sol"], i))):
            assert np.max(np.abs(np.asarray(a) - np.asarray(b))) <= TOL_BATCH * max(1.0, np.max(np.abs(b)))
        assert abs(float(stats1.objective) - float(s["stats"].objective[i])) <= TOL_BATCH * float(stats1.objective)


def test_padded_horizon_equals_unpadded(small):
    """Horizon 10 solved as a 20-stage problem with a stage mask equals the
    10-stage problem (objective to 1e-9 relative, inputs to 1e-7, padding inputs 0)."""
    inst, _ = small["ground_truth"]
    idx = np.array([0, 2, 4, 6])
    d = _take(inst["data"], idx)
    d10 = d._replace(mask=jnp.ones((len(idx), 10)))
    padded = d._replace(mask=jnp.broadcast_to((jnp.arange(N) < 10).astype(jnp.float64), (len(idx), N)))
    w20 = solver.cold_solution(N)
    w20 = jax.tree.map(lambda a: jnp.broadcast_to(a, (len(idx),) + a.shape), w20)
    w10 = jax.tree.map(lambda a: a if a.ndim == 1 else a[:, :10], w20)
    sp, cp, tp = batch_solve("ground_truth")(padded, w20)
    su, cu, tu = batch_solve("ground_truth", 10)(d10, w10)
    assert np.all(np.asarray(cp) == solver.SolveStatus.CONVERGED)
    assert np.all(np.asarray(cu) == solver.SolveStatus.CONVERGED)
    assert np.all(np.asarray(sp.U[:, 10:]) == 0.0)
    jp, ju = np.asarray(tp.objective), np.asarray(tu.objective)
    assert np.max(np.abs(jp - ju) / ju) < 1e-9, (jp, ju)
    assert np.max(np.abs(np.asarray(sp.U[:, :10]) - np.asarray(su.U))) < 1e-7


def test_poisoned_problem_leaves_batch_bit_identical(small):
    """NaN surface parameters -> NONFINITE, |qd_0| > qd_max + dt u_max ->
    INFEASIBLE_START; the other problems of the batch are bit-identical, and
    every applied input is finite and within the limits."""
    inst, s = small["ground_truth"]
    data, warm = inst["data"], inst["warm"]
    coef = data.surf.coef.at[0].set(jnp.nan)
    x0 = data.x0.at[1, 6].set(1.5)
    bad = data._replace(x0=x0, surf=data.surf._replace(coef=coef))
    sol, status, stats = batch_solve("ground_truth")(bad, warm)
    status = np.asarray(status)
    assert status[0] == solver.SolveStatus.NONFINITE and status[1] == solver.SolveStatus.INFEASIBLE_START
    for a, b in zip(jax.tree.leaves((sol, stats)), jax.tree.leaves((s["sol"], s["stats"]))):
        assert np.array_equal(np.asarray(a)[2:], np.asarray(b)[2:])
    assert np.array_equal(status[2:], s["status"][2:])
    st = _st("ground_truth")
    for i in (0, 1):
        u, fb = solver.safe_input(st, x0[i], _take(sol, i), status[i], warm.U[i, 0])
        u = np.asarray(u)
        assert bool(fb) and np.all(np.isfinite(u)) and np.all(np.abs(u) <= CFG.robot.u_max)
    qd0 = np.asarray(x0[0, 6:])
    u0, _ = solver.safe_input(st, x0[0], _take(sol, 0), status[0], warm.U[0, 0])
    assert np.all(np.abs(qd0 + CFG.mpc.dt * np.asarray(u0)) <= CFG.robot.qd_max + 1e-12)
    u1, _ = solver.safe_input(st, x0[1], _take(sol, 1), status[1], warm.U[1, 0])
    assert float(u1[0]) == -CFG.robot.u_max  # brakes the joint that is too fast as hard as allowed


def test_max_iter_gives_feasible_iterate(small):
    """With max_iter = 1 a cold solve stops at MAX_ITER on a strictly feasible
    iterate, and its u_0 is applied (no fallback), within the limits."""
    inst, _ = small["ground_truth"]
    idx = np.array([0, 2, 4, 5, 6])
    d = _take(inst["data"], idx)
    w = jax.tree.map(lambda a: jnp.broadcast_to(a, (len(idx),) + a.shape), solver.cold_solution(N))
    cfg1 = dataclasses.replace(CFG.mpc, max_iter=1)
    sol, status, stats = batch_solve("ground_truth", N, cfg1)(d, w)
    assert np.all(np.asarray(status) == solver.SolveStatus.MAX_ITER)
    assert np.all(np.asarray(stats.iterations) == 1)
    assert np.all(np.asarray(stats.kkt) > CFG.mpc.tol)
    st = _st("ground_truth")
    X, U = np.asarray(sol.X), np.asarray(sol.U)
    assert np.all(np.abs(U) < 1.0) and np.all(np.abs(X[..., 6:]) < 1.0) and np.all(np.abs(X[..., :6]) < 2 * np.pi)
    for i in range(len(idx)):
        u, fb = solver.safe_input(st, d.x0[i], _take(sol, i), status[i], w.U[i, 0])
        assert not bool(fb)
        assert np.array_equal(np.asarray(u), U[i, 0])


_SAFE = jax.jit(lambda x0, U0, status, fb: solver.safe_input(
    _st("ground_truth"), x0, solver.cold_solution(N)._replace(U=jnp.zeros((N, 6)).at[0].set(U0)), status, fb))

_f = hst.one_of(hst.floats(-3.0, 3.0), hst.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1.0, 1.0]))


@settings(max_examples=300, deadline=None)
@given(q=hst.lists(hst.one_of(hst.floats(-6.3, 6.3), hst.sampled_from([2 * np.pi, -2 * np.pi + 1e-4, np.nan])),
                   min_size=6, max_size=6),
       qd=hst.lists(_f, min_size=6, max_size=6), u0=hst.lists(_f, min_size=6, max_size=6),
       fb=hst.lists(_f, min_size=6, max_size=6), status=hst.integers(0, 3))
def test_safe_input_limits(q, qd, u0, fb, status):
    q, qd, u0, fb = (np.asarray(v, dtype=np.float64) for v in (q, qd, u0, fb))
    r, dt = CFG.robot, CFG.mpc.dt
    u, used_fb = _SAFE(jnp.asarray(np.concatenate([q, qd])), jnp.asarray(u0), status, jnp.asarray(fb))
    u = np.asarray(u)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= r.u_max)
    use_sol = status in (solver.SolveStatus.CONVERGED, solver.SolveStatus.MAX_ITER) and np.all(np.isfinite(u0))
    assert bool(used_fb) == (not use_sol)
    with np.errstate(invalid="ignore"):
        reach = np.isfinite(qd) & (np.abs(qd) <= r.qd_max + dt * r.u_max)
        # velocity limit whenever it can be kept; otherwise the hardest braking
        assert np.all(np.abs(qd + dt * u)[reach] <= r.qd_max + 1e-12)
        fast = np.isfinite(qd) & (np.abs(qd) > r.qd_max + dt * r.u_max)
        assert np.all(u[fast] == -np.sign(qd[fast]) * r.u_max)
        # position limit where it is compatible with the velocity limit
        lo_v, hi_v = np.maximum(-r.u_max, (-r.qd_max - qd) / dt), np.minimum(r.u_max, (r.qd_max - qd) / dt)
        lo_q = (r.q_min - q - dt * qd) / (0.5 * dt * dt)
        hi_q = (r.q_max - q - dt * qd) / (0.5 * dt * dt)
        both = reach & np.isfinite(q) & (np.maximum(lo_v, lo_q) <= np.minimum(hi_v, hi_q))
        qn = q + dt * qd + 0.5 * dt * dt * u
        assert np.all((qn >= r.q_min - 1e-12)[both]) and np.all((qn <= r.q_max + 1e-12)[both])
        # an admissible solution input passes through unchanged
        if use_sol:
            ok = both & (np.abs(u0) <= r.u_max) & (lo_q <= u0) & (u0 <= hi_q) & (np.abs(qd + dt * u0) <= r.qd_max)
            assert np.all(np.abs(u[ok] - u0[ok]) <= 1e-9)


@pytest.mark.parametrize("width", [3, CFG.mpc.max_ls])
def test_ls_batch_changes_nothing_but_speed(small, width):
    """MPCConfig.ls_batch changes only how the Armijo trials run.  With 1
    the trials' merit takes the task errors of the derivatives, with more
    those of task_errors, equal to rounding (tests/test_riccati.py has the
    backtracking to the bit), so an Armijo test at the rounding level may go
    either way: loop states, random and pushed starts and a stalled OCP
    (which backtracks: checked) end in the same status and objective (1e-9
    relative) within 2 iterations."""
    cfg = dataclasses.replace(CFG.mpc, ls_batch=width)

    def same(a, b):
        assert np.array_equal(a[1], b[1]) and np.all(np.abs(a[2].iterations - b[2].iterations) <= 2)
        np.testing.assert_allclose(np.asarray(a[2].objective), np.asarray(b[2].objective), rtol=1e-9)

    for kind in KINDS:
        inst, s = small[kind]
        same(batch_solve(kind, cfg=cfg)(inst["data"], inst["warm"]), (s["sol"], s["status"], s["stats"]))
    backtracks = 0
    for _, kind, horizon, (data, warm) in [c for c in stalled_ocps() if c[0] == "ground_truth_N30_s8_k558"]:
        one = [jax.jit(lambda d, w, c=c: solver.solve(_st(kind, horizon), c, d, w))(data, warm) for c in (CFG.mpc, cfg)]
        backtracks += int(one[0][2].backtracks)
        same(one[1], one[0])
    assert backtracks > 0


@pytest.mark.parametrize("kind", KINDS)
def test_fused_kkt_solver_matches_ipopt_and_riccati(small, kind):
    """The whole SQP with the fused Riccati kernel (in Pallas' interpreter
    here): the same acceptance checks against IPOPT as the default
    (objective, IPOPT-scaled KKT), and the same solutions as the Riccati
    solver (objective to 1e-9 relative)."""
    inst, s_ric = small[kind]
    cfg = dataclasses.replace(CFG.mpc, kkt_solver="fused")
    sol, status, stats = jax.block_until_ready(batch_solve(kind, cfg=cfg)(inst["data"], inst["warm"]))
    s = dict(sol=sol, status=np.asarray(status), stats=stats, ipopt=s_ric["ipopt"])
    idx = list(range(len(inst["label"])))
    _check_objective(inst, s, kind, idx)
    _check_kkt(inst, s, kind, idx)
    np.testing.assert_allclose(np.asarray(stats.objective), np.asarray(s_ric["stats"].objective), rtol=1e-9)


def test_shift_repeats_the_last_active_stage():
    """shift(sol, n) moves stage k+1 to k and repeats stage n-1 (the last
    active one) from n-1 on; n = N (or None) is the plain shift."""
    N = 6
    rng = np.random.default_rng(1)
    sol = solver.Solution(*(jnp.asarray(rng.standard_normal((N, d))) for d in (6, 12, 6, 6, 12, 12)),
                          jnp.asarray(1e-3))
    for sh in (solver.shift(sol), solver.shift(sol, jnp.asarray(N))):
        for a, b in zip(jax.tree.leaves(sh)[:-1], jax.tree.leaves(sol)[:-1]):
            b = np.asarray(b)
            np.testing.assert_array_equal(np.asarray(a), np.concatenate([b[1:], b[-1:]]))
    for n in (1, 2, 4):
        sh = jax.jit(solver.shift)(sol, jnp.asarray(n))
        for a, b in zip(jax.tree.leaves(sh)[:-1], jax.tree.leaves(sol)[:-1]):
            a, b = np.asarray(a), np.asarray(b)
            np.testing.assert_array_equal(a[:n - 1], b[1:n])
            np.testing.assert_array_equal(a[n - 1:], np.broadcast_to(b[n - 1], a[n - 1:].shape))
        assert float(sh.mu) == 1e-3
