"""Ground-truth B-spline surfaces."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxsf.config import SurfaceConfig
from jaxsf.surface import models, spline as S

CFG = SurfaceConfig()
H, X0, Y0 = 0.2, 0.1, -1.2

height = jax.jit(S.bspline_height)
gradient = jax.jit(S.bspline_gradient)
hessian = jax.jit(S.bspline_hessian)
third_x = jax.jit(jax.grad(lambda sp, x, y: S.bspline_hessian(sp, x, y)[0, 0], argnums=1))


def np_basis(t):
    """The scenario's B(t), in numpy, independently of jaxsf."""
    at = np.abs(t)
    return np.where(at < 1, 2 / 3 - t**2 + at**3 / 2, np.where(at < 2, (2 - np.minimum(at, 2)) ** 3 / 6, 0.0))


def np_height(C, x, y):
    bx = np_basis((x - X0 - H * np.arange(C.shape[0])) / H)
    by = np_basis((y - Y0 - H * np.arange(C.shape[1])) / H)
    return bx @ C @ by


@pytest.mark.parametrize("seed", [0, 1, 9, 100, 109, 2**40])
def test_coefficients_bit_for_bit(seed):
    ref = np.random.default_rng(seed).uniform(-0.05, 0.05, size=(8, 13))
    assert np.array_equal(S.coefficients(seed), ref)
    assert np.array_equal(np.asarray(S.make_bspline(seed).coef), ref)
    cfg = SurfaceConfig(amplitude=0.1)
    ref2 = np.random.default_rng(seed).uniform(-0.1, 0.1, size=(8, 13))
    assert np.array_equal(S.coefficients(seed, cfg), ref2)
    assert np.array_equal(np.asarray(S.make_bspline(seed, cfg).coef), ref2)
    assert not np.array_equal(ref, ref2)


@pytest.mark.parametrize("bad", [-1, 1.5, "0", True, None])
def test_bad_seed(bad):
    with pytest.raises(ValueError, match="seed"):
        S.coefficients(bad)


def test_height_matches_formula():
    rng = np.random.default_rng(0)
    sp = S.make_bspline(0)
    C = S.coefficients(0)
    for x, y in rng.uniform([-0.5, -1.8], [2.0, 1.8], size=(50, 2)):
        assert abs(float(height(sp, x, y)) - np_height(C, x, y)) < 1e-15


def test_gradient_hessian_vs_fd():
    rng = np.random.default_rng(1)
    sp = S.make_bspline(3)
    h = 1e-5
    for x, y in rng.uniform([0.2, -1.1], [1.4, 1.1], size=(20, 2)):
        f = lambda a, b: float(height(sp, a, b))  # noqa: E731
        g_fd = [(f(x + h, y) - f(x - h, y)) / (2 * h), (f(x, y + h) - f(x, y - h)) / (2 * h)]
        np.testing.assert_allclose(gradient(sp, x, y), g_fd, rtol=0, atol=1e-8)
        gx = lambda a, b: np.asarray(gradient(sp, a, b))  # noqa: E731
        H_fd = np.stack([(gx(x + h, y) - gx(x - h, y)) / (2 * h), (gx(x, y + h) - gx(x, y - h)) / (2 * h)], axis=1)
        Hs = np.asarray(hessian(sp, x, y))
        np.testing.assert_allclose(Hs, H_fd, rtol=0, atol=1e-6)
        np.testing.assert_allclose(Hs, Hs.T, rtol=0, atol=1e-14)
        np.testing.assert_allclose(models.gradient("ground_truth", sp, x, y), gx(x, y), rtol=0, atol=1e-15)


def test_c2_across_knot_lines():
    """Left/right limits at every interior knot line x = X0 + m h (and y = Y0 + m h):
    with eps = 1e-7 a continuous quantity changes by at most 2 eps max|next derivative|
    (<= 2e-7 * 1e3 here), while a jump of the value, gradient or Hessian of this
    surface would be of order |C|/h^k >~ 1e-3; tolerance 2e-4 in between.  The
    third derivative must jump somewhere (we are really at knots)."""
    sp = S.make_bspline(0)
    eps, tol = 1e-7, 2e-4
    ys = np.linspace(-1.05, 1.05, 7)
    max_jump3 = 0.0
    for m in range(-1, 10):
        xk = X0 + m * H
        for y in ys:
            for fn in (height, gradient, hessian):
                left, right = np.asarray(fn(sp, xk - eps, y)), np.asarray(fn(sp, xk + eps, y))
                assert np.max(np.abs(left - right)) < tol, (fn, xk, y)
            max_jump3 = max(max_jump3, abs(float(third_x(sp, xk - eps, y) - third_x(sp, xk + eps, y))))
    assert max_jump3 > 1.0  # s_xxx is discontinuous at the knots: the C2 check is at the right place
    xs = np.linspace(0.25, 1.35, 7)
    for m in range(-1, 15):
        yk = Y0 + m * H
        for x in xs:
            for fn in (height, gradient, hessian):
                left, right = np.asarray(fn(sp, x, yk - eps)), np.asarray(fn(sp, x, yk + eps))
                assert np.max(np.abs(left - right)) < tol, (fn, x, yk)


def test_decays_to_zero_outside_and_partition_of_unity():
    sp = S.make_bspline(5)
    # Support of the basis: x in (X0 - 2h, X0 + 9h) = (-0.3, 1.9), y in (-1.6, 1.6).
    for x, y in [(-0.31, 0.0), (-1.0, 0.5), (1.91, 0.0), (3.0, -2.0), (0.7, -1.61), (0.7, 1.61), (0.7, 5.0)]:
        assert float(height(sp, x, y)) == 0.0
        assert np.all(np.asarray(gradient(sp, x, y)) == 0.0)
    for x, y in [(-0.3, 0.0), (1.9, 0.0), (0.7, -1.6), (0.7, 1.6)]:  # on the boundary: zero up to rounding
        assert abs(float(height(sp, x, y))) < 1e-30
    assert abs(float(height(sp, 0.7, -1.55))) > 1e-8  # just inside the support
    # Coefficients all one: s = 1 exactly on the fully supported region [0.3, 1.3] x [-1, 1].
    ones = S.make_bspline(np.ones((8, 13)))
    for x, y in np.random.default_rng(2).uniform([0.3, -1.0], [1.3, 1.0], size=(30, 2)):
        assert abs(float(height(ones, x, y)) - 1.0) < 1e-14
    assert float(height(ones, 0.2, 0.0)) < 1.0 - 1e-3  # and not outside it


def test_vmap_over_surfaces():
    seeds = [0, 1, 2, 3, 4]
    batch = S.stack_bsplines([S.make_bspline(s) for s in seeds])
    assert batch.coef.shape == (5, 8, 13)
    xy = jnp.array([0.7, -0.3])
    hv = jax.jit(jax.vmap(S.bspline_height, in_axes=(0, None, None)))(batch, xy[0], xy[1])
    gv = jax.jit(jax.vmap(S.bspline_gradient, in_axes=(0, None, None)))(batch, xy[0], xy[1])
    Hv = jax.jit(jax.vmap(S.bspline_hessian, in_axes=(0, None, None)))(batch, xy[0], xy[1])
    for k, s in enumerate(seeds):
        sp = S.make_bspline(s)
        assert abs(float(hv[k] - height(sp, xy[0], xy[1]))) < 1e-15
        np.testing.assert_allclose(gv[k], gradient(sp, xy[0], xy[1]), rtol=0, atol=1e-15)
        np.testing.assert_allclose(Hv[k], hessian(sp, xy[0], xy[1]), rtol=0, atol=1e-13)
    assert len(set(np.asarray(hv).tolist())) == 5


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32), st.floats(-0.5, 2.0), st.floats(-1.8, 1.8))
def test_surface_properties(seed, x, y):
    sp = S.make_bspline(seed)
    C = S.coefficients(seed)
    s = float(height(sp, x, y))
    assert abs(s - np_height(C, x, y)) < 1e-15
    assert abs(s) <= np.max(np.abs(C)) + 1e-15  # convex combination of the coefficients
    h = 1e-5
    g_fd = [(float(height(sp, x + h, y)) - float(height(sp, x - h, y))) / (2 * h),
            (float(height(sp, x, y + h)) - float(height(sp, x, y - h))) / (2 * h)]
    np.testing.assert_allclose(gradient(sp, x, y), g_fd, rtol=0, atol=1e-8)
    n = np.asarray(models.normal("ground_truth", sp, x, y))
    assert abs(np.linalg.norm(n) - 1) < 1e-14 and n[2] < 0


@pytest.mark.parametrize("kind", models.KINDS)
def test_mixed_model_equals_its_kind(kind):
    """models.height / gradient / height_jet / normal of kind "mixed" equal
    those of the run's own kind to 1e-14 of each array's magnitude (rounding:
    the branch is compiled inside a conditional, the reference runs op by op;
    measured up to 6e-16), unbatched and under vmap over a batched kind index (where every
    branch runs and the results are selected)."""
    sp = S.make_bspline(2)
    rng = np.random.default_rng(1)
    p = {"quadratic": models.QuadraticParams(jnp.asarray(rng.normal(size=6) * 0.1)),
         "rbfn": models.RBFNParams(jnp.asarray(rng.normal(size=5) * 0.01), jnp.asarray(rng.uniform(5, 20, 5)),
                                   jnp.asarray(rng.uniform(-0.8, 0.8, (5, 2)))),
         "ground_truth": sp}
    mp = models.MixedParams(jnp.int32(models.kind_index(kind)), p["quadratic"], p["rbfn"], sp)
    x, y = jnp.asarray(0.71), jnp.asarray(-0.73)
    for fn in (models.height, models.gradient, models.height_jet, models.normal):
        ref = fn(kind, p[kind], x, y)
        got = fn("mixed", mp, x, y)
        batch = jax.tree.map(lambda *a: jnp.stack(a), mp, mp._replace(kind=jnp.int32(2 - mp.kind)))
        vm = jax.vmap(lambda q: fn("mixed", q, x, y))(batch)
        for u, v, w in zip(jax.tree.leaves(ref), jax.tree.leaves(got), jax.tree.leaves(vm)):
            tol = 1e-14 * max(1.0, float(np.max(np.abs(np.asarray(u)))))
            np.testing.assert_allclose(np.asarray(v), np.asarray(u), rtol=0, atol=tol)
            np.testing.assert_allclose(np.asarray(w)[0], np.asarray(u), rtol=0, atol=tol)
    with pytest.raises(ValueError, match="model kind"):
        models.kind_index("mixed")
    with pytest.raises(ValueError, match="model kind"):
        models.height("cubic", p["quadratic"], x, y)
