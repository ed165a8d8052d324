"""Estimator (eq. 6, docs/scenario.md, "Estimator"): buffer, quadratic and RBFN fits."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from jaxsf.config import ExperimentConfig
from jaxsf.sensing import estimator as E, fit as Fit
from jaxsf.sensing.fit import EstimatorStatus
from jaxsf.sensing.laser import Scan
from jaxsf.surface import models, spline as surfaces
from jaxsf.surface.models import RBFNParams
from sims.fig3 import path_scans, run_estimator

CFG = ExperimentConfig()
EC = CFG.estimator
N = EC.n_rbf
K = 160  # steps along the path, 2.5 mm apart (0.25 m/s x 10 ms)
SEEDS = tuple(range(10))


@pytest.fixture(scope="module")
def path():
    """Scans along the ideal path of surfaces 0..9 (IK, no MPC) and the RBFN
    estimator's states along them (vmapped over the surfaces)."""
    frame = surfaces.surface_frame(CFG.surface)
    ys = -0.75 + 0.0025 * jnp.arange(K)
    splines = surfaces.stack_bsplines([surfaces.make_bspline(s) for s in SEEDS])
    ps = jax.jit(jax.vmap(lambda sp: path_scans(sp, frame, ys, CFG)))(splines)
    assert float(jnp.max(ps.ik_residual)) < 1e-10
    assert bool(jnp.all(ps.scans.valid))
    hist = jax.jit(jax.vmap(lambda sc: run_estimator("rbfn", sc, EC)[1]))(ps.scans)
    return ps, hist


@pytest.fixture(scope="module")
def samples(path):
    """50 (warm start, buffer) pairs: 5 random steps on each of 10 surfaces;
    the warm start is the previous estimate re-seeded as the step does."""
    ps, hist = path
    rng = np.random.default_rng(0)
    si = np.repeat(np.arange(len(SEEDS)), 5)
    kk = rng.integers(10, K, size=si.size)
    prev = jax.tree.map(lambda v: v[si, kk - 1], hist.params)
    bufs = jax.tree.map(lambda v: v[si, kk], hist.buffer)
    scans = jax.tree.map(lambda v: v[si, kk], ps.scans)
    prev = jax.vmap(lambda p, b, sc: Fit.rbfn_reseed(p, b, sc, EC))(prev, bufs, scans)
    return prev, bufs


def _take(tree, i):
    return jax.tree.map(lambda v: v[i], tree)


def _scan(points, valid=None):
    points = jnp.asarray(points, jnp.float64)
    valid = jnp.ones(points.shape[0], bool) if valid is None else jnp.asarray(valid)
    return Scan(points, valid, jnp.zeros(points.shape[0]))


def _first_scan(path, i=0):
    ps, _ = path
    return jax.tree.map(lambda v: v[i, 0], ps.scans)


def test_status_labels_and_dtype(path):
    """The labels are the strings records carry; under jit a status is int32."""
    assert {int(s): s.label for s in EstimatorStatus} == {
        0: "ok", 1: "max_iter", 2: "empty_scan", 3: "nonfinite", 4: "ground_truth"}
    assert all(s.message for s in EstimatorStatus)
    state = E.estimator_init("quadratic", _first_scan(path), EC)
    assert state.status.dtype == jnp.int32 and EstimatorStatus(int(state.status)) is EstimatorStatus.OK


# ---------------------------------------------------------------- buffer

def test_init_buffer_repeats_first_scan_and_push_rolls_newest_last():
    pts = np.arange(15.0).reshape(5, 3)
    b = E.init_buffer(_scan(pts), 100)
    assert b.points.shape == (100, 3) and b.valid.shape == (100,)
    np.testing.assert_array_equal(np.asarray(b.points), np.tile(pts, (20, 1)))
    assert bool(jnp.all(b.valid))
    new = pts + 100.0
    new[2, 1] = np.nan
    b2 = E.push(b, _scan(new, [True, False, True, True, True]))
    np.testing.assert_array_equal(np.asarray(b2.points[:95]), np.tile(pts, (19, 1)))
    assert list(np.asarray(b2.valid[95:])) == [True, False, False, True, True]
    assert np.all(np.asarray(b2.points[96:98]) == 0.0)  # invalid rows zeroed, never NaN
    np.testing.assert_array_equal(np.asarray(b2.points)[[95, 98, 99]], new[[0, 3, 4]])


# ---------------------------------------------------------------- quadratic

def _numpy_quadratic(buffer, mu):
    """numpy lstsq of the same regularised system, valid points only."""
    P = np.asarray(buffer.points)[np.asarray(buffer.valid)]
    x, y, z = P.T
    phi = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)
    A = np.vstack([phi, np.sqrt(mu) * np.eye(6)])
    b = np.concatenate([z, np.zeros(6)])
    theta = np.linalg.lstsq(A, b, rcond=None)[0]
    return theta, np.sum((A @ theta - b) ** 2)


def test_quadratic_equals_numpy_lstsq(samples):
    _, bufs = samples
    fit = jax.jit(jax.vmap(lambda b: Fit.quadratic_fit(b, EC.mu_quad)))(bufs)
    for i in range(bufs.points.shape[0]):
        b = _take(bufs, i)
        if i % 3 == 0:  # also with some invalid points
            b = b._replace(valid=b.valid.at[::7].set(False))
            f = Fit.quadratic_fit(b, EC.mu_quad)
            theta, cost = f.params.theta, f.cost
        else:
            theta, cost = fit.params.theta[i], fit.cost[i]
        ref, ref_cost = _numpy_quadratic(b, EC.mu_quad)
        assert np.max(np.abs(np.asarray(theta) - ref)) <= 1e-10 * max(1.0, np.max(np.abs(ref)))
        assert abs(float(cost) - ref_cost) <= 1e-10 * ref_cost


# ---------------------------------------------------------------- RBFN

def test_rbfn_jacobian_matches_autodiff(samples):
    prev, bufs = samples
    for i in (0, 17, 33):
        th = Fit.rbfn_pack(_take(prev, i))
        b = _take(bufs, i)
        r, J = Fit.rbfn_residual_jacobian(th, b, EC.mu_rbf, N)
        Jad = jax.jacfwd(lambda t: Fit.rbfn_residual_jacobian(t, b, EC.mu_rbf, N)[0])(th)
        assert np.max(np.abs(np.asarray(J - Jad))) <= 1e-10 * np.max(np.abs(np.asarray(Jad)))
        assert abs(float(r @ r) - float(Fit.rbfn_cost(_take(prev, i), b, EC.mu_rbf))) <= 1e-12 * float(r @ r)


def _scipy_fit(x0, buffer, lo, hi):
    """scipy TRF on the same residual vector (data rows and sqrt(mu) a rows),
    written independently with jnp and differentiated by autodiff."""
    P = np.asarray(buffer.points)[np.asarray(buffer.valid)]

    def res(th):
        a, eps, cx, cy = th[:N], th[N:2 * N], th[2 * N:3 * N], th[3 * N:]
        g = jnp.exp(-eps ** 2 * ((P[:, :1] - cx) ** 2 + (P[:, 1:2] - cy) ** 2))
        return jnp.concatenate([g @ a - P[:, 2], jnp.sqrt(EC.mu_rbf) * a])

    f, jac = jax.jit(res), jax.jit(jax.jacfwd(res))
    sol = least_squares(lambda t: np.asarray(f(t)), x0, jac=lambda t: np.asarray(jac(t)), bounds=(lo, hi),
                        method="trf", x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=20000)
    return 2.0 * sol.cost  # scipy's cost is half the sum of squares


def test_rbfn_converged_cost_matches_scipy(samples):
    """Run to convergence from the same (projected) warm start as scipy: the
    costs agree within 1e-6 relative or JAX is lower, on at least 45 of 50
    buffers (both are local methods on a non-convex problem: a Gaussian that
    dies, eps at its bound and a -> 0, is a stationary point either may settle
    in); and on all 50 JAX's point is stationary: scipy restarted there gains
    less than 1e-6 relative."""
    prev, bufs = samples
    fits = jax.jit(jax.vmap(lambda p, b: Fit.rbfn_fit(p, b, EC, 5000)))(prev, bufs)
    rel, lower, agree = [], 0, 0
    for i in range(bufs.points.shape[0]):
        b = _take(bufs, i)
        lo, hi = map(np.asarray, Fit.rbfn_bounds(b, EC))
        c_jax = float(fits.cost[i])
        c_ref = _scipy_fit(np.clip(np.asarray(Fit.rbfn_pack(_take(prev, i))), lo, hi), b, lo, hi)
        r = (c_jax - c_ref) / c_ref
        rel.append(r)
        agree += abs(r) <= 1e-6
        lower += r < -1e-6
        c_restart = _scipy_fit(np.asarray(Fit.rbfn_pack(_take(fits.params, i))), b, lo, hi)
        assert c_restart >= c_jax * (1.0 - 1e-6), (i, c_jax, c_restart)
        assert np.isfinite(c_jax) and int(fits.status[i]) in (EstimatorStatus.OK, EstimatorStatus.MAX_ITER)
    print(f"\nRBFN vs scipy: {agree} agree to 1e-6, {lower} lower, worst rel {max(rel):.2e}")
    assert agree + lower >= 45, sorted(rel)[-8:]


def test_rbfn_cost_never_increases(samples):
    prev, bufs = samples
    costs, final = jax.jit(jax.vmap(lambda p, b: Fit.rbfn_cost_history(p, b, EC, 40)))(prev, bufs)
    c = np.asarray(costs)
    assert np.all(np.isfinite(c))
    assert np.all(np.diff(c, axis=1) <= 0.0)
    # ... and the reported cost is the cost of the reported parameters.
    direct = jax.vmap(lambda p, b: Fit.rbfn_cost(p, b, EC.mu_rbf))(final, bufs)
    np.testing.assert_allclose(np.asarray(direct), c[:, -1], rtol=1e-12)


def test_rbfn_initial_estimate_is_spec(path):
    scan = _first_scan(path)
    st0 = E.estimator_init("rbfn", scan, EC)
    p0 = Fit.rbfn_initial(scan, EC)
    np.testing.assert_array_equal(np.asarray(p0.a), 0.0)
    np.testing.assert_array_equal(np.asarray(p0.eps), EC.eps_init)
    np.testing.assert_array_equal(np.asarray(p0.c), np.asarray(scan.points[:, :2]))
    assert int(st0.iterations) <= EC.max_iter
    assert float(st0.cost) < float(Fit.rbfn_cost(p0, st0.buffer, EC.mu_rbf))


def _bounds_hold(params, buffer, cfg):
    lo, hi = Fit.centre_box(buffer, cfg.centre_margin)
    return (bool(jnp.all((params.eps >= cfg.eps_min) & (params.eps <= cfg.eps_max)))
            and bool(jnp.all((params.c >= lo) & (params.c <= hi))))


_step_rbfn = jax.jit(lambda s, sc: E.estimator_step("rbfn", s, sc, EC))

_coord = st.floats(-0.06, 0.06, allow_nan=False)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), eps=st.lists(st.floats(0.01, 500.0), min_size=N, max_size=N),
       a=st.lists(st.floats(-1.0, 1.0), min_size=N, max_size=N), shift=st.tuples(_coord, _coord),
       n_invalid=st.integers(0, 100), nan_rows=st.integers(0, 10))
def test_bounds_always_hold_and_estimates_finite(seed, eps, a, shift, n_invalid, nan_rows):
    rng = np.random.default_rng(seed)
    L = EC.buffer_len
    pts = np.column_stack([0.7 + 0.05 * rng.standard_normal(L), -0.75 + 0.03 * rng.standard_normal(L),
                           0.02 * rng.standard_normal(L)])
    valid = np.ones(L, bool)
    valid[rng.choice(L, size=n_invalid, replace=False)] = False
    pts[rng.choice(L, size=nan_rows, replace=False), rng.integers(0, 3)] = np.nan
    buf = Fit.Buffer(jnp.asarray(pts), jnp.asarray(valid))
    # A warm start anywhere, in or out of the bounds.
    params = RBFNParams(jnp.asarray(a), jnp.asarray(eps), jnp.asarray(pts[:N, :2] + np.asarray(shift)))
    params = params._replace(c=jnp.nan_to_num(params.c, nan=0.7))
    state = E.EstimatorState(params, buf, jnp.int32(0), jnp.int32(0), jnp.asarray(1.0))
    scan = _scan(pts[-5:] + [0.0, 0.0025, 0.0], valid[-5:])
    out = _step_rbfn(state, scan)
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(out.params))
    assert np.isfinite(float(out.cost))
    if int(out.status) in (EstimatorStatus.OK, EstimatorStatus.MAX_ITER):
        assert _bounds_hold(out.params, out.buffer, EC)
        assert int(out.iterations) <= EC.max_iter


@pytest.mark.parametrize("kind", ["quadratic", "rbfn"])
@pytest.mark.parametrize("case", ["identical", "nan_invalid", "flat"])
def test_degenerate_buffers_give_finite_estimates(kind, case):
    rng = np.random.default_rng(1)
    if case == "identical":
        pts = np.tile([[0.7, -0.75, 0.01]], (5, 1))
        valid = np.ones(5, bool)
    elif case == "nan_invalid":
        pts = np.column_stack([0.7 + 0.02 * rng.standard_normal(5), np.full(5, -0.75), np.full(5, 0.01)])
        pts[1, 2], pts[3, 0] = np.nan, np.inf
        valid = np.array([True, True, False, True, True])
    else:
        pts = np.column_stack([np.linspace(0.65, 0.75, 5), np.full(5, -0.7), np.zeros(5)])
        valid = np.ones(5, bool)
    state = E.estimator_init(kind, _scan(pts, valid), EC)
    for k in range(5):
        moved = pts + [0.0, 0.0025 * (k + 1), 0.0] if case == "flat" else pts
        state = E.estimator_step(kind, state, _scan(moved, valid), EC)
        leaves = jax.tree.leaves(state.params) + [state.cost]
        assert all(bool(jnp.all(jnp.isfinite(v))) for v in leaves), (kind, case, k)
        assert int(state.status) in (EstimatorStatus.OK, EstimatorStatus.MAX_ITER)
        val = models.height(kind, state.params, 0.7, -0.7)
        assert np.isfinite(float(val))
    if case == "flat":
        assert abs(float(models.height(kind, state.params, 0.7, -0.69))) < 1e-3


@pytest.mark.parametrize("kind", ["quadratic", "rbfn"])
def test_vmap_equals_loop(path, kind):
    ps, _ = path
    first = jax.tree.map(lambda v: v[:4, 0], ps.scans)
    nxt = jax.tree.map(lambda v: v[:4, 1], ps.scans)
    init = jax.vmap(lambda sc: E.estimator_init(kind, sc, EC))(first)
    batched = jax.vmap(lambda s, sc: E.estimator_step(kind, s, sc, EC))(init, nxt)
    for i in range(4):
        single = E.estimator_step(kind, E.estimator_init(kind, _take(first, i), EC), _take(nxt, i), EC)
        for u, v in zip(jax.tree.leaves(single), jax.tree.leaves(_take(batched, i))):
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("kind", ["quadratic", "rbfn"])
def test_empty_scan_keeps_estimate_and_buffer(path, kind):
    state = E.estimator_init(kind, _first_scan(path), EC)
    empty = Scan(jnp.full((5, 3), jnp.nan), jnp.zeros(5, bool), jnp.full(5, 0.4))
    out = E.estimator_step(kind, state, empty, EC)
    assert int(out.status) == EstimatorStatus.EMPTY_SCAN and int(out.iterations) == 0
    for u, v in zip(jax.tree.leaves(state.params) + jax.tree.leaves(state.buffer),
                    jax.tree.leaves(out.params) + jax.tree.leaves(out.buffer)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_ground_truth_passes_params_through(path):
    spline = surfaces.make_bspline(0)
    scan = _first_scan(path)
    state = E.estimator_init("ground_truth", scan, EC, spline)
    out = E.estimator_step("ground_truth", state, scan, EC)
    assert int(out.status) == EstimatorStatus.GROUND_TRUTH
    for u, v in zip(jax.tree.leaves(spline), jax.tree.leaves(out.params)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    with pytest.raises(ValueError):
        E.estimator_init("ground_truth", scan, EC)


def test_estimator_tracks_the_surface(path):
    """Along the path, both fits stay within 2 mm of the true height at the
    task frame (the buffer is 5-10 cm ahead of it) after the first 10 steps."""
    ps, hist = path
    spline = surfaces.make_bspline(0)
    ys = -0.75 + 0.0025 * np.arange(K)
    _, qh = run_estimator("quadratic", jax.tree.map(lambda v: v[0], ps.scans), EC)
    for kind, h in (("quadratic", qh), ("rbfn", _take(hist, 0))):
        est = jax.vmap(lambda p, y: models.height(kind, p, 0.7, y))(h.params, jnp.asarray(ys))
        true = jax.vmap(lambda y: models.height("ground_truth", spline, 0.7, y))(jnp.asarray(ys))
        assert np.max(np.abs(np.asarray(est - true))[10:]) < 2e-3, kind


def test_no_restart_config_also_bounded(samples):
    cfg = dataclasses.replace(EC, rbfn_restart=False)
    prev, bufs = samples
    b = _take(bufs, 5)
    fit = Fit.rbfn_fit(Fit.rbfn_reseed(_take(prev, 5), b, Scan(b.points[-5:], b.valid[-5:], None), cfg), b, cfg)
    assert _bounds_hold(fit.params, b, cfg) and int(fit.iterations) <= cfg.max_iter


# ---------------------------------------------------------------- mixed kind (the model as data)


@pytest.mark.parametrize("kind", models.KINDS)
def test_mixed_estimator_equals_its_kind(path, kind):
    """Kind "mixed" runs the run's own model's update (lax.switch) and writes
    it into that model's slot: init + 3 steps equal the plain kind's to
    rtol 1e-9 / atol 1e-14, the bound of test_vmap_equals_loop (another
    compiled program of the same updates; measured: the RBFN's weights 2e-12
    relative, 4e-15 absolute, after 3 LM fits), the other
    slots keep their placeholders, unbatched and under vmap (a batched index:
    every branch runs, the results are selected)."""
    ps, _ = path
    spline = surfaces.make_bspline(0)
    scans = [jax.tree.map(lambda v, k=k: v[0, k], ps.scans) for k in range(4)]
    gt = spline if kind == "ground_truth" else None
    ref = E.estimator_init(kind, scans[0], EC, gt)
    mp = models.mixed_params(models.kind_index(kind), spline, EC.n_rbf)
    mix = E.estimator_init("mixed", scans[0], EC, mp)
    for sc in scans[1:]:
        ref = E.estimator_step(kind, ref, sc, EC)
        mix = E.estimator_step("mixed", mix, sc, EC)
    stack = lambda *t: jax.tree.map(lambda *a: jnp.stack(a), *t)  # noqa: E731
    other = models.mixed_params((models.kind_index(kind) + 1) % 3, spline, EC.n_rbf)
    vm = jax.vmap(lambda p, *scs: _run_mixed(p, scs))(stack(mp, other), *[stack(s, s) for s in scans])
    for got in (mix, _take(vm, 0)):
        assert int(got.status) == int(ref.status) and int(got.iterations) == int(ref.iterations)
        for u, v in zip(jax.tree.leaves(ref.params), jax.tree.leaves(getattr(got.params, kind))):
            np.testing.assert_allclose(np.asarray(v), np.asarray(u), rtol=1e-9, atol=1e-14)
        for u, v in zip(jax.tree.leaves(ref.buffer), jax.tree.leaves(got.buffer)):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
        for k in models.KINDS:
            if k != kind:
                for u, v in zip(jax.tree.leaves(getattr(mp, k)), jax.tree.leaves(getattr(got.params, k))):
                    np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    with pytest.raises(ValueError, match="MixedParams"):
        E.estimator_init("mixed", scans[0], EC, spline)


def _run_mixed(p, scans):
    s = E.estimator_init("mixed", scans[0], EC, p)
    for sc in scans[1:]:
        s = E.estimator_step("mixed", s, sc, EC)
    return s


# ---------------------------------------------------------------- round-off (EstimatorConfig.lm_scale_floor)


def _weak_unit_samples(samples, n=20):
    """Warm starts of the ``samples`` pairs with unit 0's weight scaled to
    1e-9 of its value: its eps and centre columns of J are then ~1e-9 of the
    others (a Gaussian that fits nothing), the case the damping floor is for."""
    prev, bufs = samples
    prev = jax.tree.map(lambda v: v[:n], prev)
    bufs = jax.tree.map(lambda v: v[:n], bufs)
    return prev._replace(a=prev.a.at[:, 0].multiply(1e-9)), bufs


def _perturbed_fits(cfg, prev, bufs, scale=1e-12):
    """10-trial fits (the estimator's) on each buffer and on it plus N(0,
    scale) m noise on every coordinate; returns the two theta (b, 4n)."""
    noise = np.random.default_rng(1).normal(0.0, scale, bufs.points.shape)
    fit = jax.jit(jax.vmap(lambda p, b: Fit.rbfn_pack(Fit.rbfn_fit(p, b, cfg).params)))
    return np.asarray(fit(prev, bufs)), np.asarray(fit(prev, bufs._replace(points=bufs.points + noise)))


def test_lm_scale_floor_keeps_a_weak_unit_insensitive_to_round_off(samples):
    """lm_scale_floor = 1e-3 (EstimatorConfig): an LM fit whose warm start
    holds a Gaussian of negligible weight moves that Gaussian's eps and centre
    only as far as the data make it, so 1e-12 m of noise on the buffer changes
    the 10-trial estimate's eps (relative) and c [m] by less than 1e-9.
    Measured on these 20 samples: 3.9e-12 and 7.0e-11 with the floor 1e-3;
    4.4e-8 and 1.7e-8 with the pure Marquardt scaling (the default floor
    1e-12), where the weak unit's shape takes O(1) scaled steps on a gradient
    of round-off size."""
    cfg = dataclasses.replace(EC, lm_scale_floor=1e-3)
    prev, bufs = _weak_unit_samples(samples)
    t0, t1 = _perturbed_fits(cfg, prev, bufs)
    eps_rel = np.abs(t1[:, N:2 * N] - t0[:, N:2 * N]) / t0[:, N:2 * N]
    dc = np.abs(t1[:, 2 * N:] - t0[:, 2 * N:])
    assert eps_rel.max() < 1e-9 and dc.max() < 1e-9, (eps_rel.max(), dc.max())
    assert _bounds_hold(Fit.rbfn_unpack(jnp.asarray(t0[0]), N), _take(bufs, 0), cfg)


def test_lm_scale_floor_validated():
    for bad in (0.0, -1e-3, 2.0, float("nan")):
        with pytest.raises(ValueError):
            dataclasses.replace(EC, lm_scale_floor=bad)
    assert EC.lm_scale_floor == 1e-12  # the paper's method (pure Marquardt scaling) stays the default
