"""Sensor faults: injection, the estimator's reaction, and the closed loop under faults.

The closed-loop tests share two compiled programs (module fixtures): the
RBFN loop at N = 5, vmapped over a batch that holds one run per fault type
plus poisoned runs (fault severities, surfaces, frames and task parameters
are all traced, so the batch is one program), and the ground-truth loop with
max_iter = 1.  Each is called twice with batches of the same shape.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsf
from jaxsf.loop import closed_loop as sim, faults as F
from jaxsf.mpc import solver, tasks
from jaxsf.sensing import estimator as E, laser as sensor
from jaxsf.surface.spline import bspline_height, make_bspline, surface_frame
from sims.fig3 import path_scans, run_estimator

CFG = jaxsf.default_config()
FRAME = surface_frame(CFG.surface)
N_STEPS = 40
HORIZON = 5
U_MAX, QD_MAX = CFG.robot.u_max, CFG.robot.qd_max

# One run per fault type (surface 0), severities well beyond a healthy sensor.
CASES = {
    "clean": F.FaultConfig(),
    "miss_hole": F.FaultConfig(miss_prob=0.3, hole=(0.66, 0.74, -0.69, -0.68)),
    "nonfinite": F.FaultConfig(nan_prob=0.2, inf_prob=0.1),
    "dropout": F.FaultConfig(dropout_start=10, dropout_len=15),
    "outlier": F.FaultConfig(outlier_frac=0.1, outlier_mag=0.05),
    "noise": F.FaultConfig(noise_sigma=0.002),
    "step": F.FaultConfig(step_height=0.01, step_y=-0.69),
    "all_nan": F.FaultConfig(nan_prob=1.0),
}
NAMES = list(CASES)
# Poisoned runs appended to the batch: NaN surface coefficients, an impossible
# start (the surface frame 10 m above the robot: no IK solution, no laser
# hit) and NaN task weights in the MPC (every solve non-finite).
POISON = ("nan_surface", "impossible_start", "nan_task")


def _run(seed=0, faults=None, **kw):
    run = sim.make_run(make_bspline(seed, CFG.surface), FRAME, CFG, HORIZON, seed=seed,
                       faults=F.no_faults() if faults is None else faults.params())
    return run._replace(**kw)


def _poisoned(name):
    base = _run(1)
    if name == "nan_surface":
        return base._replace(spline=base.spline._replace(coef=base.spline.coef.at[3, 2].set(jnp.nan)))
    if name == "impossible_start":
        return base._replace(frame=base.frame._replace(t=jnp.asarray([0.0, 0.0, 10.0])))
    return base._replace(task=base.task._replace(weights=jnp.full(5, jnp.nan)))


def _stack(runs):
    return jax.tree.map(lambda *a: jnp.stack(a), *runs)


@pytest.fixture(scope="module")
def batch_loop():
    static = sim.LoopStatic("rbfn", HORIZON, CFG)
    return jax.jit(jax.vmap(lambda r: sim.closed_loop(static, r, N_STEPS)))


@pytest.fixture(scope="module")
def faulty(batch_loop):
    """Logs of the fault batch (+ poisoned runs), and of the same batch with
    the poisoned runs replaced by a clean run."""
    runs = [_run(0, c) for c in CASES.values()]
    final, logs = batch_loop(_stack(runs + [_poisoned(p) for p in POISON]))
    _, clean = batch_loop(_stack(runs + [_run(1)] * len(POISON)))
    return {"final": final, "logs": jax.tree.map(np.asarray, logs), "clean": jax.tree.map(np.asarray, clean)}


def _case(logs, name):
    i = (NAMES + list(POISON)).index(name)
    return jax.tree.map(lambda a: a[i], logs)


def _assert_safe(log, tol=0.0):
    """Applied inputs finite and |u| <= u_max, |qd| <= qd_max at every step."""
    assert np.all(np.isfinite(log.u)), "non-finite applied input"
    assert np.max(np.abs(log.u)) <= U_MAX + tol
    qd = log.x[:, 6:]
    assert np.all(np.isfinite(qd))
    assert np.max(np.abs(qd)) <= QD_MAX + tol


# ---------------------------------------------------------------- configuration

@pytest.mark.parametrize("kw, field", [
    (dict(miss_prob=1.5), "miss_prob"), (dict(miss_prob=float("nan")), "miss_prob"),
    (dict(nan_prob=-0.1), "nan_prob"), (dict(nan_prob=0.6, inf_prob=0.6), "nan_prob \\+ inf_prob"),
    (dict(hole=(1.0, 0.0, 0.0, 1.0)), "hole"), (dict(hole=(0.0, 1.0)), "hole"), (dict(hole="abcd"), "hole"),
    (dict(dropout_start=-1), "dropout_start"), (dict(dropout_len=2.5), "dropout_len"),
    (dict(outlier_frac=2), "outlier_frac"), (dict(outlier_mag=-0.05), "outlier_mag"),
    (dict(noise_sigma=0.5), "noise_sigma"), (dict(step_height=1.0), "step_height"),
    (dict(step_y=float("inf")), "step_y"), (dict(dropout_len=True), "dropout_len"),
])
def test_fault_config_rejects_bad_values(kw, field):
    with pytest.raises(ValueError, match=field):
        F.FaultConfig(**kw)


def test_fault_params_are_traced_and_default_is_clean():
    p = F.FaultConfig(hole=(0.1, 0.2, -0.3, -0.1), dropout_start=3, dropout_len=4).params()
    assert all(isinstance(v, jax.Array) for v in p)
    np.testing.assert_array_equal(np.asarray(p.hole_lo), [0.1, -0.3])
    np.testing.assert_array_equal(np.asarray(p.hole_hi), [0.2, -0.1])
    z = F.no_faults()
    assert all(float(v) == 0.0 for k, v in z._asdict().items() if k not in ("hole_lo", "hole_hi", "outlier_mag"))
    assert F.stack_faults([F.FaultConfig(), z]).miss_prob.shape == (2,)


# ---------------------------------------------------------------- injection on one scan

Q0 = tasks.start_state(make_bspline(0, CFG.surface), FRAME, CFG)[0][:6]
CLEAN = sensor.scan(Q0, "ground_truth", make_bspline(0, CFG.surface), FRAME, CFG.robot, CFG.tool)
_CORRUPT = jax.jit(lambda fp, key, k: F.corrupt(fp, CLEAN, Q0, FRAME, CFG, key, k))


def _corrupt(cfg, k=0, seed=0):
    return _CORRUPT(cfg.params(), jax.random.PRNGKey(seed), jnp.asarray(k))


def test_zero_faults_leave_the_scan_bit_identical():
    sc, flags = _corrupt(F.FaultConfig())
    assert int(flags) == 0 and bool(jnp.all(CLEAN.valid))
    for a, b in zip(sc, CLEAN):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_each_fault_changes_the_scan_as_documented():
    n = CLEAN.valid.shape[0]
    # dropout: empty inside [start, start + len), untouched outside
    for k, empty in ((4, False), (5, True), (7, True), (8, False)):
        sc, fl = _corrupt(F.FaultConfig(dropout_start=5, dropout_len=3), k)
        assert int(jnp.sum(sc.valid)) == (0 if empty else n)
        assert (int(fl) == F.FAULT_DROPOUT) == empty and (int(fl) == 0) == (not empty)
        if empty:
            assert np.all(np.asarray(sc.points) == 0.0) and np.all(np.asarray(sc.ranges) == CFG.tool.laser_range)
    # hole: exactly the beams whose hit lies in the box
    x = np.asarray(CLEAN.points[:, 0])
    y0 = float(CLEAN.points[0, 1])
    lo, hi = min(x[1], x[3]), max(x[1], x[3])
    sc, fl = _corrupt(F.FaultConfig(hole=(lo - 1e-3, hi + 1e-3, y0 - 0.05, y0 + 0.05)))
    assert np.asarray(sc.valid).tolist() == [True, False, False, False, True] and int(fl) == F.FAULT_MISS
    # misses and non-finite readings at probability 1
    sc, fl = _corrupt(F.FaultConfig(miss_prob=1.0))
    assert not bool(jnp.any(sc.valid)) and int(fl) == F.FAULT_MISS
    sc, fl = _corrupt(F.FaultConfig(nan_prob=1.0))
    assert bool(jnp.all(sc.valid)) and bool(jnp.all(jnp.isnan(sc.points))) and int(fl) == F.FAULT_NONFINITE
    sc, fl = _corrupt(F.FaultConfig(inf_prob=1.0))
    assert bool(jnp.all(jnp.isposinf(sc.ranges))) and int(fl) == F.FAULT_NONFINITE
    # outliers: every range off by exactly +-mag, the point moved along the beam
    sc, fl = _corrupt(F.FaultConfig(outlier_frac=1.0, outlier_mag=0.05))
    dr = np.asarray(sc.ranges - CLEAN.ranges)
    np.testing.assert_allclose(np.abs(dr), 0.05, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(sc.points - CLEAN.points), axis=1), 0.05, atol=1e-12)
    assert int(fl) == F.FAULT_OUTLIER
    # noise: sample std over many keys within 10 % of sigma (1000 draws: 2.2 % std error)
    draws = jax.vmap(lambda key: _CORRUPT(F.FaultConfig(noise_sigma=0.003).params(), key, jnp.asarray(0))[0].ranges)(
        jax.random.split(jax.random.PRNGKey(1), 200))
    std = float(jnp.std(draws - CLEAN.ranges))
    assert abs(std - 0.003) < 0.1 * 0.003, std


def test_step_is_seen_by_the_sensor_and_the_evaluation():
    spline = make_bspline(0, CFG.surface)
    y_hit = float(CLEAN.points[0, 1])
    fp = F.FaultConfig(step_height=0.02, step_y=y_hit - 0.01).params()
    sc = sensor.scan(Q0, "ground_truth", spline, FRAME, CFG.robot, CFG.tool, height_fn=F.true_height_fn(fp, spline))
    pts = np.asarray(sc.points)
    z_true = np.asarray(jax.vmap(lambda x, y: bspline_height(spline, x, y))(sc.points[:, 0], sc.points[:, 1]))
    np.testing.assert_allclose(pts[:, 2], z_true + 0.02, rtol=0, atol=1e-9)  # on the raised surface
    assert np.all(np.asarray(sc.ranges) < np.asarray(CLEAN.ranges) - 0.015)  # a beam ~along -z hits 2 cm sooner
    x0 = tasks.start_state(spline, FRAME, CFG)[0]
    e = tasks.task_errors(x0, "ground_truth", spline, FRAME, tasks.task_params(CFG.task), CFG.robot, CFG.tool)
    for sy, shift in ((-0.80, 0.02), (-0.70, 0.0)):  # the task frame starts at y = -0.75
        fp2 = F.FaultConfig(step_height=0.02, step_y=sy).params()
        np.testing.assert_allclose(np.asarray(F.true_errors(fp2, e, x0, FRAME, CFG) - e), [shift, 0, 0, 0, 0],
                                   rtol=0, atol=1e-15)


# ---------------------------------------------------------------- the estimator's outlier gate

def test_outlier_gate_rejects_outliers_and_follows_a_step():
    """Along the ideal path of surface 0: (a) with 10 % outliers of +-5 cm the
    gated RBFN estimate's worst error at the task point stays within 0.5 mm of
    the clean estimate's, the ungated one's is 5 mm worse or more; (b) a 2 cm surface step that all beams cross at
    once is accepted (majority rule) and the estimate follows it."""
    K = 80
    spline = make_bspline(0, CFG.surface)
    ys = -0.75 + 0.0025 * jnp.arange(K)
    ps = path_scans(spline, FRAME, ys, CFG)
    keys = jax.random.split(jax.random.PRNGKey(3), K)
    out = F.FaultConfig(outlier_frac=0.1, outlier_mag=0.05).params()
    bad = jax.vmap(lambda q, sc, key: F.corrupt(out, sensor.Scan(*sc), q, FRAME, CFG, key, 1)[0])(
        ps.q, tuple(ps.scans), keys)
    n_out = int(jnp.sum(jnp.abs(bad.ranges - ps.scans.ranges) > 0.04))
    assert n_out > 20  # the fault is really there (expected 40 of 400)
    on = dataclasses.replace(CFG.estimator, outlier_gate=True)

    def task_err(hist):  # |estimate - truth| at the task point (the MPC's surface), last 40 steps
        y = ys[-40:] - 0.05
        zt = jax.vmap(lambda yy: bspline_height(spline, 0.7, yy))(y)
        p = jax.tree.map(lambda a: a[-40:], hist.params)
        ze = jax.vmap(lambda pp, yy: jnp.sum(pp.a * jnp.exp(-(pp.eps ** 2) * ((0.7 - pp.c[:, 0]) ** 2
                                                                             + (yy - pp.c[:, 1]) ** 2))))(p, y)
        return float(jnp.max(jnp.abs(ze - zt)))

    ref = task_err(run_estimator("rbfn", ps.scans, CFG.estimator)[1])
    plain = task_err(run_estimator("rbfn", bad, CFG.estimator)[1])
    _, hist = run_estimator("rbfn", bad, on)
    gated = task_err(hist)
    assert abs(int(jnp.sum(hist.n_gated)) - n_out) <= 1  # the outliers, and (almost) nothing else
    # Measured: ref 2.9 mm, gated 3.0 mm, plain 10.7 mm.
    assert gated < ref + 5e-4 and plain > ref + 5e-3, (ref, gated, plain)
    # Clean data: the gate rejects nothing, so the estimate is bit-identical.
    _, h_clean = run_estimator("rbfn", ps.scans, on)
    _, h_ref = run_estimator("rbfn", ps.scans, CFG.estimator)
    assert int(jnp.sum(h_clean.n_gated)) == 0
    for a, b in zip(jax.tree.leaves(h_clean.params), jax.tree.leaves(h_ref.params)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # Step: all five beams jump by 2 cm at once -> that scan is accepted whole;
    # while the fit moves across the step a few later beams may be gated
    # (measured: 4 of the 200 raised points), and 20 scans later, with the
    # buffer on the raised side, the estimate has followed the step.
    stepped = ps.scans._replace(points=ps.scans.points.at[40:, :, 2].add(0.02))
    _, h_step = run_estimator("rbfn", stepped, on)
    _, h_step0 = run_estimator("rbfn", stepped, CFG.estimator)
    n_g = np.asarray(h_step.n_gated)
    assert n_g[40] == 0 and 0 <= int(n_g.sum()) <= 10, n_g
    from jaxsf.surface import models

    def fit_err(h):  # at the newest point, last step
        z = h.buffer.points[-1, -1]
        p = jax.tree.map(lambda a: a[-1], h.params)
        return abs(float(models.rbfn_height(p, z[0], z[1]) - z[2]))

    assert fit_err(h_step) < 2e-3 and fit_err(h_step) < fit_err(h_step0) + 5e-4, (fit_err(h_step), fit_err(h_step0))


# ---------------------------------------------------------------- the closed loop under faults

@pytest.mark.parametrize("name", NAMES)
def test_fault_keeps_inputs_finite_and_within_limits(faulty, name):
    _assert_safe(_case(faulty["logs"], name))


def test_statuses_record_each_fault(faulty):
    logs = faulty["logs"]
    get = lambda n: _case(logs, n)  # noqa: E731
    assert np.all(get("clean").fault == 0) and np.all(get("clean").n_valid == 5)
    for name, bit in (("miss_hole", F.FAULT_MISS), ("nonfinite", F.FAULT_NONFINITE),
                      ("outlier", F.FAULT_OUTLIER), ("noise", F.FAULT_NOISE), ("step", F.FAULT_STEP)):
        lg = get(name)
        assert np.any(lg.fault & bit), name
        assert np.all((lg.fault & ~bit) == 0), name  # no other fault reported
    mh = get("miss_hole")
    assert np.all(mh.n_valid[(mh.fault & F.FAULT_MISS) != 0] < 5)
    d = get("dropout")
    k = np.arange(N_STEPS)
    inside = (k >= 10) & (k < 25)
    assert np.all((d.fault == F.FAULT_DROPOUT) == inside)
    assert np.all(d.n_valid[inside] == 0) and np.all(d.n_valid[~inside] == 5)
    assert np.all(d.est_status[inside] == E.EstimatorStatus.EMPTY_SCAN)
    assert not np.any(d.est_status[~inside] == E.EstimatorStatus.EMPTY_SCAN)
    # All readings NaN (flagged valid by the "driver"): every scan is empty for the estimator.
    an = get("all_nan")
    assert np.all(an.fault == F.FAULT_NONFINITE) and np.all(an.est_status[1:] == E.EstimatorStatus.EMPTY_SCAN)
    # The step enters the laser's view within the run.
    s = get("step")
    assert not s.fault[0] & F.FAULT_STEP and s.fault[-1] & F.FAULT_STEP


def test_faults_degrade_gracefully(faulty):
    """Each fault's J over 40 steps stays within 5x of the clean run's (the
    estimator keeps the last estimate; none of them throws the robot off), and
    the MPC never fails to converge on a finite estimate."""
    logs = faulty["logs"]
    j_clean = float(np.sum(_case(logs, "clean").cost))
    for name in NAMES:
        lg = _case(logs, name)
        assert float(np.sum(lg.cost)) < 5.0 * j_clean, name
        assert np.all(lg.mpc_status == solver.SolveStatus.CONVERGED), (name, lg.mpc_status)
        assert not np.any(lg.fallback), name


@pytest.mark.parametrize("name", POISON)
def test_poisoned_runs_are_safe_and_flagged(faulty, name):
    lg = _case(faulty["logs"], name)
    res = float(_case(faulty["final"], name).ik_residual)
    assert np.all(np.isfinite(lg.u)) and np.max(np.abs(lg.u)) <= U_MAX
    if name == "nan_task":  # a finite state: limits hold; every solve non-finite -> fallback
        _assert_safe(lg)
        assert np.all(lg.mpc_status == solver.SolveStatus.NONFINITE) and np.all(lg.fallback)
    elif name == "impossible_start":  # IK fails (finite), the laser sees nothing; still within limits
        _assert_safe(lg)
        assert res > 1e-3, res
        assert np.all(lg.n_valid == 0) and np.all(lg.est_status[1:] == E.EstimatorStatus.EMPTY_SCAN)
    else:  # NaN surface: no start pose (NaN IK, q NaN), no solve starts, the input held at 0, at rest
        assert np.isnan(res), res
        assert np.all(np.isin(lg.mpc_status, [solver.SolveStatus.NONFINITE, solver.SolveStatus.INFEASIBLE_START]))
        assert np.all(lg.fallback)
        assert np.all(lg.u == 0.0) and np.all(lg.x[:, 6:] == 0.0)


def test_poisoned_runs_leave_the_batch_bit_identical(faulty):
    """The fault runs of a batch holding the poisoned runs equal, bit for bit,
    those of the same batch with clean runs in their place."""
    n = len(NAMES)
    for f in sim.StepLog._fields:
        a, b = getattr(faulty["logs"], f), getattr(faulty["clean"], f)
        if a is None:
            continue
        assert np.array_equal(a[:n], b[:n], equal_nan=True), f


@pytest.mark.slow
def test_zero_faults_equal_the_fault_free_program():
    """faults = no_faults() (the injected program) gives the same closed loop
    as faults = None (the unchanged program), 20 ground-truth steps."""
    static = sim.LoopStatic("ground_truth", 2, CFG)
    f = jax.jit(lambda r: sim.closed_loop(static, r, 20)[1])
    a = f(_run(2)._replace(horizon=jnp.asarray(2)))
    b = f(_run(2)._replace(horizon=jnp.asarray(2), faults=None))
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), rtol=0, atol=1e-9)
    assert np.all(np.asarray(a.fault) == 0) and np.all(np.asarray(b.fault) == 0)


def test_solver_failure_forced_in_the_closed_loop():
    """max_iter = 1 (every solve stops at MAX_ITER on a feasible iterate, whose
    u_0 is applied) and non-finite MPC data (NaN weights: NONFINITE every
    step, the fallback applied): 30 ground-truth steps, limits at every step."""
    cfg1 = CFG.replace(mpc=dataclasses.replace(CFG.mpc, max_iter=1))
    static = sim.LoopStatic("ground_truth", HORIZON, cfg1)
    f = jax.jit(jax.vmap(lambda r: sim.closed_loop(static, r, 30)[1]))
    runs = [_run(0), _poisoned("nan_task")._replace(spline=make_bspline(0, CFG.surface))]
    logs = jax.tree.map(np.asarray, f(_stack(runs)))
    it1, nan = (jax.tree.map(lambda a, i=i: a[i], logs) for i in (0, 1))
    assert np.all(it1.mpc_status == solver.SolveStatus.MAX_ITER) and np.all(it1.mpc_iterations == 1)
    assert not np.any(it1.fallback)
    assert np.all(nan.mpc_status == solver.SolveStatus.NONFINITE) and np.all(nan.fallback)
    for lg in (it1, nan):
        _assert_safe(lg)
    # The robot still moves under max_iter = 1 (the iterate is used), and brakes/holds under NaN data.
    assert np.max(np.abs(it1.x[-1, 6:])) > 1e-3
    assert np.max(np.abs(nan.x[-1, 6:])) <= 1e-12
