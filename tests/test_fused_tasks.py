"""The fused task-derivative kernel (jaxsf.mpc.fused_tasks, Pallas; in its
interpreter off a GPU) against XLA's jaxsf.mpc.ocp.stage_derivatives, which
tests/test_task_derivatives.py pins to AD and finite differences.

Every model kind and the mixed one (each of its kinds), the identity and a
rotated surface frame, a horizon that is no multiple of the kernel's stage
block (masked loads and stores of the last block) and a stage mask with
padding stages.  Tolerances: rounding of the same formulas, E 1e-14
absolute, J 1e-13, S 1e-12 of its largest entry.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsf.mpc import ocp
from jaxsf.mpc.fused_tasks import stage_derivatives_fused
from jaxsf.surface import models
from tests.test_task_derivatives import FRAMES, KINDS, ROBOT, SPLINE, TASK, TOOL, states, surface

N = 37  # three blocks of 16, the last partly outside the horizon
BLOCK = 16
MASK = jnp.asarray((np.arange(N) < 30).astype(np.float64))


def _mixed(index, frame):
    """MixedParams of KINDS[index] whose every slot holds a surface with structure."""
    m = models.mixed_params(index, SPLINE, 5)
    return m._replace(quadratic=surface("quadratic", frame), rbfn=surface("rbfn", frame))


CASES = [(k, f, None) for k in KINDS for f in FRAMES] + [("mixed", "rotated", i) for i in range(3)]


def _case(kind, fname, index):
    frame = FRAMES[fname]
    surf = surface(kind, frame) if index is None else _mixed(models.KINDS.index(KINDS[index]), frame)
    X = jnp.asarray(states(n=N, seed=2))
    return frame, surf, X


def _reference(kind, surf, frame, X):
    st = ocp.OCPStatic(kind, N, 0.01, ROBOT, TOOL)
    return ocp.stage_derivatives(st, ocp.OCPData(X[0], surf, frame, TASK, MASK), X)


def _fused(kind, surf, frame, X, outputs="ejs", block=BLOCK):
    return stage_derivatives_fused(kind, surf, frame, TASK, MASK, X, ROBOT, TOOL, outputs=outputs, block=block)


def _close(got, ref):
    E, J, S = ref
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(E), rtol=0, atol=1e-14)
    if len(got) > 1:
        np.testing.assert_allclose(np.asarray(got[1]), np.asarray(J), rtol=0, atol=1e-13)
    if len(got) > 2:
        np.testing.assert_allclose(np.asarray(got[2]), np.asarray(S), rtol=0,
                                   atol=1e-12 * max(1.0, float(jnp.max(jnp.abs(S)))))


@pytest.mark.parametrize("kind,fname,index", CASES, ids=[f"{k}-{f}-{i}" for k, f, i in CASES])
def test_kernel_equals_stage_derivatives(kind, fname, index):
    frame, surf, X = _case(kind, fname, index)
    ref = _reference(kind, surf, frame, X)
    E, J, S = _fused(kind, surf, frame, X)
    _close((E, J, S), ref)
    S = np.asarray(S)
    np.testing.assert_array_equal(S, S.transpose(0, 2, 1))
    assert np.all(S[:, 6:, 6:] == 0.0) and np.all(S[30:] == 0.0)  # padding stages carry no curvature
    assert float(np.max(np.abs(S[:30]))) > 0.1  # a case with curvature to compare
    _close((_fused(kind, surf, frame, X, outputs="e"),), ref)
    _close(_fused(kind, surf, frame, X, outputs="ej"), ref)


def _same(u, v):
    # The interpreter compiles each block shape on its own, and XLA:CPU
    # vectorises and contracts multiply-adds by shape: equal to a few ulps
    # of the largest entry (measured: up to 6 for J).
    np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=0, atol=1e-14 * max(1.0, float(jnp.max(jnp.abs(v)))))


def test_block_sizes_and_vmap_agree():
    """The stage block is speed only; under vmap the batch joins the grid."""
    frame = FRAMES["identity"]
    surfs = [_mixed(i, frame) for i in range(3)]
    Xs = [jnp.asarray(states(n=N, seed=s)) for s in range(3)]
    one = [_fused("mixed", s, frame, x, block=64) for s, x in zip(surfs, Xs)]
    for a, b in zip(one, [_fused("mixed", s, frame, x, block=8) for s, x in zip(surfs, Xs)]):
        for u, v in zip(a, b):
            _same(u, v)
    surf = jax.tree.map(lambda *xs: jnp.stack(xs), *surfs)
    batched = jax.vmap(lambda s, x: _fused("mixed", s, frame, x))(surf, jnp.stack(Xs))
    for k in range(3):
        for u, v in zip(one[k], batched):
            _same(u, v[k])


def test_nested_vmap_as_the_gpu_sweep():
    """The GPU sweep's forms: the errors at the line search's trial points
    (inner vmap, the problem's surface and mask shared) of every problem of
    a batch (outer vmap, each problem its own surface, mask and states), and
    the whole derivatives of the batch; each equals its problem computed
    alone."""
    frame = FRAMES["identity"]
    surfs = [_mixed(i, frame) for i in range(3)]
    Xs = jnp.stack([jnp.asarray(states(n=N, seed=s)) for s in range(3)])
    dX = jnp.asarray(np.random.default_rng(5).normal(0.0, 0.05, Xs.shape))
    masks = jnp.stack([(jnp.arange(N) < n).astype(jnp.float64) for n in (30, 5, N)])
    a = jnp.asarray([1.0, 0.5, 0.25, 0.125])

    def fused(s, m, x, outputs):
        return stage_derivatives_fused("mixed", s, frame, TASK, m, x, ROBOT, TOOL, outputs=outputs, block=BLOCK)

    surf = jax.tree.map(lambda *xs: jnp.stack(xs), *surfs)
    trials = jax.vmap(lambda s, m, x, d: jax.vmap(lambda t: fused(s, m, x + t * d, "e"))(a))(surf, masks, Xs, dX)
    whole = jax.vmap(lambda s, m, x: fused(s, m, x, "ejs"))(surf, masks, Xs)
    for k in range(3):
        for t in range(len(a)):
            _same(trials[k, t], fused(surfs[k], masks[k], Xs[k] + a[t] * dX[k], "e"))
        for u, v in zip(whole, fused(surfs[k], masks[k], Xs[k], "ejs")):
            _same(u[k], v)
    assert np.all(np.asarray(whole[2][1, 5:]) == 0.0)  # the second problem's own padding stages


@pytest.mark.parametrize("kw,match", [({"outputs": "js"}, "outputs"), ({"block": 24}, "block")])
def test_bad_arguments(kw, match):
    frame, surf, X = _case("quadratic", "identity", None)
    with pytest.raises(ValueError, match=match):
        _fused("quadratic", surf, frame, X, **kw)
