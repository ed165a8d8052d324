"""Gradient-based tuning: implicit MPC derivatives, the closed-loop
gradient against finite differences, Adam, and the tuned-weights JSON.

The closed-loop finite-difference checks compile the reverse-mode closed
loop (minutes on a shared CPU) and are marked slow.
"""
from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from jaxsf import tuning
from jaxsf.config import ExperimentConfig, TaskConfig
from jaxsf.loop import closed_loop as sim
from jaxsf.mpc import barrier, implicit, ocp, solver, tasks
from jaxsf.surface import spline as surfaces

jax.config.update("jax_enable_x64", True)

CFG = ExperimentConfig()
N_OCP = 4


# --------------------------------------------------------------- single OCPs

def _ocp_case(name):
    sp = surfaces.make_bspline(3, CFG.surface)
    fr = surfaces.surface_frame(CFG.surface)
    x0, _ = tasks.start_state(sp, fr, CFG)
    if name == "fast":  # joints near the velocity limit: state bounds active along the horizon
        x0 = x0.at[6:].set(jnp.array([0.9, -0.9, 0.5, 0.3, -0.2, 0.95]))
    st = ocp.OCPStatic("ground_truth", N_OCP, CFG.mpc.dt, CFG.robot, CFG.tool)
    return st, ocp.make_data(x0, sp, fr, tasks.task_params(CFG.task), N_OCP)


def _unrolled_newton(st, data, sol, iters):
    """Reference: the condensed barrier problem in U alone (X = rollout(x0, U)),
    dense exact Hessian by autodiff, `iters` unrolled Newton steps from the
    solver's solution (its value held constant) and differentiated through.
    Each bound keeps the complementarity product z s of the solution as its
    barrier weight, the system the implicit derivative linearises.

    At the solver's solution the barrier gradient g is ~0, so the derivative
    of one step, d/dp [u - H^-1 g] = -H^-1 dg/dp - (dH^-1/dp) g, is the
    implicit-function derivative of this condensed problem up to O(|g|), and
    later steps add only O(|g|) more: measured on the "rest" case, 3 steps
    against 1 differ by 7.1e-10 absolute (1.3e-11 of the largest entry, 54.6),
    far inside the test's 1e-6, while each step is a third-order AD trace
    (1 step: 52 s to compile on the 2-core CPU, 3 steps: 105 s)."""
    c = CFG.mpc.obj_scale * st.dt
    bnds = ocp.bounds(st.robot)
    sl = barrier.slacks(sol.U, sol.X, bnds, data.mask)
    mus = [jax.lax.stop_gradient(z * s) for z, s in zip((sol.zl_u, sol.zu_u, sol.zl_x, sol.zu_x), sl)]

    def phi(u):
        U = u.reshape(sol.U.shape)
        X = ocp.rollout(data.x0, U, st.dt)
        s = barrier.slacks(U, X, bnds, data.mask)
        return c * ocp.objective(st, data, U, X) / st.dt - sum(jnp.sum(m * jnp.log(si)) for m, si in zip(mus, s))

    u = jax.lax.stop_gradient(sol.U.reshape(-1))
    for _ in range(iters):
        u = u - jnp.linalg.solve(jax.hessian(phi)(u), jax.grad(phi)(u))
    U = u.reshape(sol.U.shape)
    return U, ocp.rollout(data.x0, U, st.dt)


@pytest.mark.parametrize("case", ["rest", "fast"])
def test_implicit_matches_unrolled_newton(case):
    """dU/d(x0, weights, lambda, refs, surface) of the implicit VJP equals that
    of an unrolled Newton step from the converged solution (see
    _unrolled_newton), with active input ("rest": the
    start accelerates at |u| = u_max) and state ("fast": |qd| near qd_max)
    bounds.  Needs the true Hessian: the convexified or Gauss-Newton one
    would not match."""
    st, data = _ocp_case(case)
    sol, status, _ = solver.solve(st, CFG.mpc, data, solver.cold_solution(N_OCP))
    assert int(status) == solver.SolveStatus.CONVERGED
    assert float(jnp.max(jnp.abs(sol.U))) > 0.999 * CFG.robot.u_max  # an input bound is active
    rU = jax.random.normal(jax.random.PRNGKey(0), sol.U.shape)
    rX = jax.random.normal(jax.random.PRNGKey(1), sol.X.shape)

    def f_imp(d):
        s, _, _ = implicit.solve(st, CFG.mpc, d, solver.cold_solution(N_OCP))
        return jnp.sum(rU * s.U) + jnp.sum(rX * s.X)

    def f_ref(d):
        U, X = _unrolled_newton(st, d, sol, 1)
        return jnp.sum(rU * U) + jnp.sum(rX * X)

    g_imp, g_ref = jax.jit(jax.grad(f_imp))(data), jax.jit(jax.grad(f_ref))(data)
    for a, b in [(g_imp.x0, g_ref.x0), (g_imp.surf.coef, g_ref.surf.coef), (g_imp.task.weights, g_ref.task.weights),
                 (g_imp.task.lam, g_ref.task.lam), (g_imp.task.x_ref, g_ref.task.x_ref),
                 (g_imp.task.v_ref, g_ref.task.v_ref)]:
        a, b = np.asarray(a), np.asarray(b)
        assert np.all(np.isfinite(a))
        # Elementwise, relative to the largest entry of the block (some weights'
        # entries are ~1e-17 of the others, i.e. zero).
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * np.max(np.abs(b)))


def test_implicit_values_and_constants():
    """Forward values are the solver's; the warm start gets no gradient."""
    st, data = _ocp_case("rest")
    warm = solver.cold_solution(N_OCP)
    sol, status, _ = solver.solve(st, CFG.mpc, data, warm)
    sol2, status2, _ = implicit.solve(st, CFG.mpc, data, warm)
    np.testing.assert_array_equal(np.asarray(sol.U), np.asarray(sol2.U))
    assert int(status) == int(status2)
    gw = jax.grad(lambda w: jnp.sum(implicit.solve(st, CFG.mpc, data, w)[0].U))(warm)
    assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(gw))


# --------------------------------------------------------------- closed loop vs finite differences

def _fd_check(kind, n_steps=30, horizon=5, h=1e-3, tol=1e-12, lam=None):
    """Central differences in the log-parameters, step h, vs jax.grad of J.

    The MPC is converged to ``tol`` = 1e-12 (docs/scenario.md: 1e-9) on the 1e4-scaled
    cost: at 1e-9 the solver's stopping noise in J (~1e-13 absolute) is of the
    size of h times the smallest gradient entries (log w_2: 2e-9), measured
    1.1e-3 relative there against 1.3e-6 at 1e-12.  h = 1e-3 keeps the
    truncation error (h^2 times the third derivative) far below 1e-4 relative;
    larger h crosses active-set changes of the loop (h = 1e-2: log w_1 off by
    3 %).  ``lam`` overrides lambda in both the MPC and J (Table I: 1e-9)."""
    cfg = CFG.replace(mpc=dataclasses.replace(CFG.mpc, tol=tol, max_iter=100))
    if lam is not None:
        cfg = cfg.replace(task=dataclasses.replace(cfg.task, lam=lam))
    static = sim.LoopStatic(kind, horizon, cfg)
    runs = tuning.make_runs([100], cfg, horizon)
    th0 = tuning.initial_params(cfg, kind)
    val, g, _ = tuning.batch_value_and_grad_fn(static, n_steps)(th0, runs)
    costs = tuning.batch_costs_fn(static, n_steps)
    f = lambda theta, r: costs(theta, r)[0]  # noqa: E731  (J of each run)
    flat, unravel = ravel_pytree(th0)
    gflat, _ = ravel_pytree(g)
    assert np.all(np.isfinite(np.asarray(gflat)))
    fd = np.array([(float(f(unravel(flat + h * e), runs)[0]) - float(f(unravel(flat - h * e), runs)[0])) / (2 * h)
                   for e in np.eye(flat.size)])
    assert float(val) == pytest.approx(float(f(th0, runs)[0]), rel=1e-12)
    return np.asarray(gflat), fd


# Order of the flattened TuneParams: log w_1..w_5, log lambda, log mu.
_LOG_LAM = 5
_ALL_BUT_LAMBDA = [0, 1, 2, 3, 4, 6]


@pytest.mark.slow
@pytest.mark.parametrize("kind, h", [("quadratic", 2e-3), ("ground_truth", 1e-3)])
def test_closed_loop_gradient_matches_finite_differences(kind, h):
    """Every tuned parameter but lambda (log w_1..w_5, log mu) on a 30-step
    loop with Table I's lambda = 1e-9, each to 1e-4 relative, no floor (mu has
    no effect for the ground truth: both exactly 0).  lambda itself is checked
    where J resolves it (next test): at 1e-9 its entry is 1e-7 of the largest
    (1e-11 absolute), below what differences of J can resolve (measured 4 %).

    The step h sits between rounding and the loop's active-set changes, which
    make J piecewise smooth: the quadratic's log w_2 entry (2e-9) scatters by
    up to 3e-4 relative at h = 1e-3 with the solver's path (rounding of J,
    ~3e-16 absolute), by 7e-5 at 2e-3; the ground truth's log w_4 meets a
    change within 2e-3 (9 % off there, exact to 1e-4 at 1e-3)."""
    g, fd = _fd_check(kind, h=h)
    for i in _ALL_BUT_LAMBDA:
        assert abs(g[i] - fd[i]) <= 1e-4 * abs(fd[i]) or g[i] == fd[i] == 0.0, (i, g[i], fd[i])


@pytest.mark.slow
def test_closed_loop_gradient_in_lambda_matches_finite_differences():
    """log lambda to 1e-4 relative on the 30-step quadratic loop at lambda =
    1e-4, where the input penalty shapes the loop (measured 1.0e-6)."""
    g, fd = _fd_check("quadratic", lam=1e-4)
    assert abs(g[_LOG_LAM] - fd[_LOG_LAM]) <= 1e-4 * abs(fd[_LOG_LAM]), (g[_LOG_LAM], fd[_LOG_LAM])


def _replica_fd_cosine(window, n_steps, horizon, replicas, h):
    """Cosine between the RBFN loop's gradient with the estimator's warm start
    truncated to ``window`` steps and central differences (step h in the
    log-parameters) of J averaged over ``replicas`` replicas of surface 100."""
    static = sim.LoopStatic("rbfn", horizon, CFG, estimate_window=window)
    runs = tuning.make_runs([100], CFG, horizon, replicas=replicas)
    th0 = tuning.initial_params(CFG, "rbfn")
    vg = tuning.batch_value_and_grad_fn(static, n_steps)
    _, g, _ = vg(th0, runs)
    # The differences use the values of the same program (one compilation,
    # not two): its value is the forward loop's.
    f = lambda th: float(vg(th, runs)[0])  # noqa: E731
    flat, unravel = ravel_pytree(th0)
    g = np.asarray(ravel_pytree(g)[0])
    fd = np.array([(f(unravel(flat + h * e)) - f(unravel(flat - h * e))) / (2 * h) for e in np.eye(flat.size)])
    return float(g @ fd / (np.linalg.norm(g) * np.linalg.norm(fd)))


@pytest.mark.slow
def test_rbfn_windowed_gradient_matches_replica_averaged_finite_differences():
    """The RBFN gradient through a 2-step window of the estimator's warm
    start, averaged over 16 replicas, points along the finite-difference
    gradient of the replica-averaged J (docs/scenario.md, "Sensitivity"; 30
    steps, N = 5): cosine >= 0.9.  h = 1e-2 smooths the loop's
    round-off-sensitive J (at 1e-3 the differences themselves are noise).
    A single replica's windowed gradient is one draw: its log mu entry
    scatters by 100x with the rounding of the program, so 4 replicas gave
    cosines of 0.745 and 0.979 under two XLA:CPU thread settings; 16 gave
    0.969 and 0.991, 32 gave 0.989 (measured).  Most of its time is the
    reverse-mode compilation."""
    assert _replica_fd_cosine(2, 30, 5, 16, 1e-2) >= 0.9


def test_estimate_window_cuts_the_warm_start_gradient():
    """d estimate_k / d estimate_{k-1} of the RBFN (warm-started LM) is cut
    exactly at the steps k with k % window == 0: zero there, nonzero at the
    others and without a cut (window 0)."""
    run = jax.tree.map(lambda x: x[0], tuning.make_runs([100], CFG, 2))
    plain = sim.LoopStatic("rbfn", 2, CFG)
    # After 10 steps the warm-started fit wins over the cold restart (at step
    # 2 it does not, and the derivative is 0 for every window).
    s = jax.jit(lambda r: sim.loop_advance(plain, r, sim.loop_init(plain, r), 10)[0])(run)

    def dep(window, k):
        static = plain._replace(differentiable=True, estimate_window=window)

        def est_of(params):
            s2 = s._replace(est=s.est._replace(params=params), k=jnp.asarray(k))
            return sim.loop_prepare(static, run, s2).est.params
        J = jax.jacobian(est_of)(s.est.params)
        return float(jnp.max(jnp.abs(ravel_pytree(J)[0])))

    assert dep(3, 3) == 0.0 and dep(1, 4) == 0.0
    assert dep(3, 4) > 0.0 and dep(0, 3) > 0.0


def test_objective_start():
    assert tuning.objective_start(CFG, "J", 30) == 0
    assert tuning.objective_start(CFG, "J_follow", 600) == CFG.sim.follow_step == 200
    with pytest.raises(ValueError, match="steps must be > 200, got 200"):
        tuning.objective_start(CFG, "J_follow", 200)
    with pytest.raises(ValueError, match="objective"):
        tuning.objective_start(CFG, "J_max", 600)


def test_backtracking_keeps_the_best_iterate():
    """Too long a step on a quadratic bowl: every rise is rejected and halves
    the step, every accepted value is below all before it, and the result is
    the best evaluated theta."""
    target = tuning.TuneParams(jnp.full(5, 0.3), jnp.asarray(-0.2), jnp.asarray(0.1))

    def vg(theta, runs):
        J = 1.0 + sum(jnp.sum((a - b) ** 2) for a, b in zip(theta, target))
        return J, jax.grad(lambda th: sum(jnp.sum((a - b) ** 2) for a, b in zip(th, target)))(theta), J[None]

    th0 = tuning.TuneParams(jnp.zeros(5), jnp.asarray(0.0), jnp.asarray(0.0))
    res = tuning.tune(vg, None, th0, 30, lr=2.0, progress=False)
    hist = res.history
    assert any(not h["accepted"] for h in hist) and sum(h["accepted"] for h in hist) > 3
    best = np.inf
    for prev, h in zip([None] + hist[:-1], hist):
        assert h["accepted"] == (h["J"] < best), h
        if prev is not None:
            assert h["lr"] == (prev["lr"] or 2.0) * (1.0 if prev["accepted"] else 0.5)
        best = min(best, h["J"])
    i = int(np.argmin([h["J"] for h in hist]))
    assert np.allclose(ravel_pytree(res.theta)[0], ravel_pytree(tuning.TuneParams(
        *(jnp.asarray(v) for v in hist[i]["theta"].values())))[0])
    assert hist[i]["J"] < 0.1 * (hist[0]["J"] - 1.0) + 1.0


# --------------------------------------------------------------- Adam

def test_adam_minimises_a_quadratic():
    target = tuning.TuneParams(jnp.arange(5.0), jnp.asarray(-2.0), jnp.asarray(3.0))
    loss = lambda th: sum(jnp.sum((a - b) ** 2) for a, b in zip(th, target))  # noqa: E731
    th = tuning.TuneParams(jnp.zeros(5), jnp.asarray(0.0), jnp.asarray(0.0))
    state = tuning.adam_init(th)
    for _ in range(400):
        th, state = tuning.adam_step(th, jax.grad(loss)(th), state, lr=0.05)
    assert float(loss(th)) < 1e-4
    # The first step moves every coordinate by lr (bias-corrected Adam), for a
    # gradient well above eps = 1e-8.
    th1, _ = tuning.adam_step(th, jax.tree.map(lambda x: 1e-3 * jnp.ones_like(x), th), tuning.adam_init(th), lr=0.1)
    np.testing.assert_allclose(np.asarray(th.log_w - th1.log_w), 0.1, rtol=1e-4)


# --------------------------------------------------------------- JSON

def _theta():
    return tuning.TuneParams(jnp.log(jnp.array([20.0, 6.0, 4.0, 30.0, 1.5])), jnp.log(jnp.asarray(2e-9)),
                             jnp.log(jnp.asarray(0.05)))


def test_weights_round_trip(tmp_path):
    p = tmp_path / "tuned_weights.json"
    tuning.save_weights(p, _theta(), "rbfn", 20, TaskConfig(), train_seeds=[100, 101])
    t = tuning.load_weights(p)
    np.testing.assert_allclose(t.task.weights, [20.0, 6.0, 4.0, 30.0, 1.5], rtol=1e-14)
    assert t.task.lam == pytest.approx(2e-9, rel=1e-14)
    assert t.estimator_mu == pytest.approx(0.05, rel=1e-14)
    assert (t.model, t.horizon, t.meta["train_seeds"]) == ("rbfn", 20, [100, 101])
    th = tuning.params_from_weights(t, CFG)
    for a, b in zip(th, _theta()):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    run = tuning.tuned_run(tuning.make_runs([0], CFG, 20), t, CFG)
    np.testing.assert_allclose(np.asarray(run.task.weights), [20.0, 6.0, 4.0, 30.0, 1.5])
    assert float(run.est_mu) == pytest.approx(0.05)


def _good():
    return tuning.weights_record(_theta(), "quadratic", 20)


@pytest.mark.parametrize("edit", [
    lambda r: r.pop("weights"),
    lambda r: r.update(weights=[1.0, 2.0, 3.0]),
    lambda r: r.update(weights=[1.0, 2.0, "3", 4.0, 5.0]),
    lambda r: r.update(weights=[1.0, 2.0, -3.0, 4.0, 5.0]),
    lambda r: r.update(weights=[1.0, 2.0, True, 4.0, 5.0]),
    lambda r: r.update(lam=-1.0),
    lambda r: r.update(lam=None),
    lambda r: r.update(estimator_mu=0.0),
    lambda r: r.update(model="cubic"),
    lambda r: r.update(horizon=2.5),
    lambda r: r.update(horizon=0),
    lambda r: r.update(format="something else"),
    lambda r: r.update(version=2),
    lambda r: r.update(x_ref="0.7"),
])
def test_malformed_weights_raise_value_error(tmp_path, edit):
    rec = _good()
    edit(rec)
    p = tmp_path / "w.json"
    p.write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="tuned weights"):
        tuning.load_weights(p)


@pytest.mark.parametrize("text", ["", "{", "[1, 2]", "null", '{"weights": NaN}',
                                  json.dumps(_good()).replace("0.05", "Infinity")])
def test_non_json_or_wrong_type_raises_value_error(tmp_path, text):
    p = tmp_path / "w.json"
    p.write_text(text)
    with pytest.raises(ValueError, match="tuned weights"):
        tuning.load_weights(p)


# --------------------------------------------------------------- CLI

@pytest.mark.parametrize("args, message", [
    (["--horizon", "0"], "--horizon must be an integer >= 1, got 0"),
    (["--iters", "-1"], "--iters must be an integer >= 0, got -1"),
    (["--steps", "0"], "--steps must be an integer >= 1, got 0"),
    (["--estimator-window", "-2"], "--estimator-window must be an integer >= 0, got -2"),
    (["--eval-steps", "0"], "--eval-steps must be an integer >= 1, got 0"),
    (["--lr", "0"], "--lr must be a finite number > 0, got 0.0"),
    (["--lr", "nan"], "--lr must be a finite number > 0, got nan"),
    (["--shrink", "1"], "--shrink must be in (0, 1), got 1.0"),
    (["--max-minutes", "0"], "--max-minutes must be > 0, got 0.0"),
    (["--objective", "J_follow", "--steps", "150"], "--steps: objective J_follow sums the steps from 200"),
    (["--cpu-devices", "0"], "--cpu-devices must be an integer >= 1, got 0"),
    (["--cpu-devices", "3"], "--cpu-devices 3 must divide the number of surfaces (10, 10)"),
    (["--cpu-devices", "5", "--eval-seeds", "0", "1"], "--cpu-devices 5 must divide the number of surfaces (10, 2)"),
])
def test_tune_cli_names_the_bad_option_and_its_range(capsys, args, message):
    from sims import tune

    with pytest.raises(SystemExit) as e:
        tune.parse_args(args)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_tune_cli_defaults():
    from sims import tune

    a = tune.parse_args([])
    assert (a.horizon, a.objective, a.estimator_window, a.iters, a.steps) == (10, "J", 1, 20, 600)
    assert (a.seeds, a.eval_seeds) == (list(range(100, 110)), list(range(10)))


def test_sweep_refuses_a_missing_weights_file(capsys, tmp_path):
    from sims import sweep

    with pytest.raises(SystemExit):
        sweep.parse(["--weights", str(tmp_path / "none.json")])
    assert f"--weights {tmp_path / 'none.json'}: no such file" in capsys.readouterr().err


def test_held_out_table_lists_both_metrics_and_ratios():
    from sims.tune import held_out_table

    t = held_out_table([0, 1], dict(J=[2.0, 4.0], J_follow=[1.0, 1.0]), dict(J=[1.0, 3.0], J_follow=[0.5, 2.0]))
    lines = t.splitlines()
    assert "0.500" in lines[1] and "0.750" in lines[2] and "2.000" in lines[2]
    assert lines[-1] == "median per-seed ratio: J 0.625, J_follow 1.250"


@pytest.mark.parametrize("args, message", [
    (["--horizon", "0"], "--horizon must be an integer >= 1, got 0"),
    (["--estimator-window", "-1"], "--estimator-window must be an integer >= 0, got -1"),
    (["--offsets", "0.2", "inf"], "--offsets must be finite numbers"),
    (["--cpu-devices", "4"], "--cpu-devices 4 must divide the number of surfaces (10, 10)"),
])
def test_landscape_cli_names_the_bad_option(capsys, args, message):
    from sims import tune_landscape

    with pytest.raises(SystemExit):
        tune_landscape.parse_args(args)
    assert message in capsys.readouterr().err


_SPLIT_CODE = """
import json, sys
from jaxsf import runtime
runtime.setup(cpu_devices=2, single_thread=True, gpu=False, platform="cpu")
import jax, numpy as np
from jax.flatten_util import ravel_pytree
from jaxsf import tuning
from jaxsf.config import ExperimentConfig
from jaxsf.loop import closed_loop as sim
cfg = ExperimentConfig()
static = sim.LoopStatic("quadratic", 3, cfg)
runs = tuning.make_runs([100, 101], cfg, 3)
th = tuning.initial_params(cfg, "quadratic")
val, g, J = tuning.batch_value_and_grad_fn(static, 20)(th, runs)
Jc, Jf = tuning.batch_costs_fn(static, 20)(th, runs)
try:
    tuning.batch_costs_fn(static, 20)(th, tuning.make_runs([100], cfg, 3))
    err = ""
except ValueError as e:
    err = str(e)
json.dump(dict(n=len(jax.devices()), val=float(val), g=[float(x) for x in ravel_pytree(g)[0]],
               J=[float(x) for x in J], Jc=[float(x) for x in Jc], err=err), sys.stdout)
"""


def test_runs_split_over_cpu_devices_give_each_run_alone():
    """Two runs split over 2 XLA CPU devices (a subprocess, the tuning
    tools' --cpu-devices 2: one run per device) give the mean cost, its
    gradient and the per-run costs of each run computed alone on this
    session's one device: costs to 1e-8 relative, the gradient to 1e-5 per
    entry.  The shares are combined by a sum and the rest is rounding: the
    subprocess runs XLA:CPU single-threaded, which rounds differently, and
    the closed loop carries that to 5.8e-10 in J and 7.7e-7 in the gradient
    (measured; its smallest entry, log lambda, is 5e-5 of the largest); a
    wrong combination is off by O(1).  An uneven split is refused, naming
    the counts."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _SPLIT_CODE], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    assert r["n"] == 2
    assert r["err"] == "runs: 1 runs do not split evenly over 2 devices; use a device count that divides the number of runs"
    static = sim.LoopStatic("quadratic", 3, CFG)
    th = tuning.initial_params(CFG, "quadratic")
    vg, costs = tuning.batch_value_and_grad_fn(static, 20), tuning.batch_costs_fn(static, 20)
    alone = [vg(th, tuning.make_runs([s], CFG, 3)) for s in (100, 101)]
    J = [float(a[2][0]) for a in alone]
    g = np.mean([np.asarray(ravel_pytree(a[1])[0]) for a in alone], axis=0)
    Jc = [float(costs(th, tuning.make_runs([s], CFG, 3))[0][0]) for s in (100, 101)]
    np.testing.assert_allclose(r["J"], J, rtol=1e-8)
    np.testing.assert_allclose(r["val"], np.mean(J), rtol=1e-8)
    np.testing.assert_allclose(r["g"], g, rtol=1e-5, atol=0)
    np.testing.assert_allclose(r["Jc"], Jc, rtol=1e-8)
