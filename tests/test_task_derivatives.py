"""Analytical task derivatives (jaxsf.mpc.tasks.task_derivatives, the kinematics
joint-axis derivatives, models.height_jet) against jax AD of the plain
functions and against central finite differences.

The solver's Newton step uses e, de/dx and S = sum_i we_i Hess e_i from
``task_derivatives``; these tests pin them to the definitions: ``jax.jacfwd``
of ``tasks.task_errors`` and ``jax.hessian`` of sum_i we_i e_i(x) with we
held fixed, for every surface model kind, the identity and a rotated and
shifted surface frame, random states near the start pose.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsf.config import ExperimentConfig
from jaxsf.mpc import tasks
from jaxsf.robot import kinematics as K
from jaxsf.surface import models, spline as surfaces

CFG = ExperimentConfig()
ROBOT, TOOL = CFG.robot, CFG.tool
TASK = tasks.task_params(CFG.task)
SPLINE = surfaces.make_bspline(0)
FRAMES = {
    "identity": surfaces.surface_frame(CFG.surface),
    # A rotation by 0.3 rad about (1, 2, 3)/|.| and a shift: eq. 10 with a non-trivial transform.
    "rotated": surfaces.SurfaceFrame(
        jnp.asarray(jax.scipy.linalg.expm(0.3 * jnp.cross(jnp.eye(3), jnp.array([1.0, 2.0, 3.0]) / jnp.sqrt(14.0)))),
        jnp.array([0.05, -0.02, 0.03])),
}
KINDS = ("ground_truth", "quadratic", "rbfn")


def _start_q():
    x0, _ = tasks.start_state(SPLINE, FRAMES["identity"], CFG)
    return np.asarray(x0[:6])


def surface(kind, frame):
    """Surface parameters of ``kind`` with structure (curvature, several
    Gaussians) where the task origin is, in ``frame``'s coordinates."""
    if kind == "ground_truth":
        return SPLINE
    p = np.asarray(frame.to_surface_point(K.task_position(jnp.asarray(_start_q()), ROBOT, TOOL)))
    if kind == "quadratic":
        return models.QuadraticParams(jnp.array([p[2], 0.1, -0.2, 0.3, -0.4, 0.5]))
    rng = np.random.default_rng(3)
    c = p[:2] + rng.uniform(-0.1, 0.1, size=(5, 2))
    return models.RBFNParams(jnp.asarray(rng.uniform(-0.05, 0.05, 5)), jnp.asarray(rng.uniform(3.0, 10.0, 5)),
                             jnp.asarray(c))


def states(n=4, seed=0):
    rng = np.random.default_rng(seed)
    q = _start_q() + rng.uniform(-0.1, 0.1, size=(n, 6))
    qd = rng.uniform(-1.0, 1.0, size=(n, 6))
    return np.concatenate([q, qd], axis=1)


CASES = [(k, f) for k in KINDS for f in FRAMES]


@pytest.fixture(scope="module", params=CASES, ids=[f"{k}-{f}" for k, f in CASES])
def case(request):
    kind, fname = request.param
    frame = FRAMES[fname]
    surf = surface(kind, frame)
    wm = jnp.asarray(CFG.task.weights)

    def err(x):
        return tasks.task_errors(x, kind, surf, frame, TASK, ROBOT, TOOL)

    new = jax.jit(lambda x: tasks.task_derivatives(x, wm, kind, surf, frame, TASK, ROBOT, TOOL))
    ref_J = jax.jit(jax.jacfwd(err))

    def ref_S(x, we):
        return jax.hessian(lambda xx: jnp.sum(we * err(xx)))(x)

    return dict(kind=kind, err=jax.jit(err), new=new, ref_J=ref_J, ref_S=jax.jit(ref_S), wm=wm)


def test_errors_and_jacobian_equal_ad(case):
    for x in states():
        x = jnp.asarray(x)
        e, J, _ = case["new"](x)
        np.testing.assert_allclose(np.asarray(e), np.asarray(case["err"](x)), rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.asarray(J), np.asarray(case["ref_J"](x)), rtol=0, atol=1e-13)


def test_curvature_equals_ad_hessian(case):
    for x in states():
        x = jnp.asarray(x)
        e, _, S = case["new"](x)
        S_ref = np.asarray(case["ref_S"](x, case["wm"] * e))
        scale = max(1.0, float(np.max(np.abs(S_ref))))
        np.testing.assert_allclose(np.asarray(S), S_ref, rtol=0, atol=1e-12 * scale)
        assert np.all(np.asarray(S)[6:, 6:] == 0.0)
        np.testing.assert_array_equal(np.asarray(S), np.asarray(S).T)


def test_curvature_central_differences(case):
    # S = d/dx (we^T de/dx) with we fixed: central differences of the Jacobian.
    h = 1e-6
    for x in states(n=2, seed=1):
        x = jnp.asarray(x)
        e, _, S = case["new"](x)
        we = case["wm"] * e
        cols = []
        for k in range(12):
            d = jnp.zeros(12).at[k].set(h)
            Jp, Jm = case["new"](x + d)[1], case["new"](x - d)[1]
            cols.append(np.asarray(we @ (Jp - Jm)) / (2 * h))
        np.testing.assert_allclose(np.asarray(S), np.stack(cols, axis=1), rtol=0, atol=1e-7)


def test_no_curvature_variant_and_zero_weights(case):
    x = jnp.asarray(states(n=1)[0])
    e, J, S = case["new"](x)
    kind = case["kind"]
    surf, frame = surface(kind, FRAMES["identity"]), FRAMES["identity"]
    e2, J2, S2 = tasks.task_derivatives(x, case["wm"], kind, surf, frame, TASK, ROBOT, TOOL, curvature=False)
    assert S2 is None
    e3, J3, _ = tasks.task_derivatives(x, case["wm"], kind, surf, frame, TASK, ROBOT, TOOL)
    np.testing.assert_allclose(np.asarray(e2), np.asarray(e3), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(J2), np.asarray(J3), rtol=0, atol=1e-15)
    # Padding stages (mask 0) carry no curvature.
    _, _, S0 = tasks.task_derivatives(x, 0.0 * case["wm"], kind, surf, frame, TASK, ROBOT, TOOL)
    assert np.all(np.asarray(S0) == 0.0)


@pytest.mark.parametrize("kind", KINDS)
def test_height_jet(kind):
    surf = surface(kind, FRAMES["identity"])
    f = lambda xy: models.height(kind, surf, xy[0], xy[1])  # noqa: E731
    jet = jax.jit(lambda x, y: models.height_jet(kind, surf, x, y))
    rng = np.random.default_rng(2)
    p = np.asarray(K.task_position(jnp.asarray(_start_q()), ROBOT, TOOL))
    for xy in p[:2] + rng.uniform(-0.1, 0.1, size=(5, 2)):
        xy = jnp.asarray(xy)
        s, g, H, T = jet(xy[0], xy[1])
        np.testing.assert_allclose(float(s), float(f(xy)), rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(f)(xy)), rtol=0, atol=1e-13)
        np.testing.assert_allclose(np.asarray(H), np.asarray(jax.hessian(f)(xy)), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(T), np.asarray(jax.jacfwd(jax.hessian(f))(xy)), rtol=0, atol=1e-10)
        # Central differences of the Hessian for the third derivative.
        h = 1e-5
        Tfd = np.stack([(np.asarray(jet(xy[0] + h * (m == 0), xy[1] + h * (m == 1))[2])
                         - np.asarray(jet(xy[0] - h * (m == 0), xy[1] - h * (m == 1))[2])) / (2 * h)
                        for m in range(2)])
        np.testing.assert_allclose(np.asarray(T), Tfd, rtol=0, atol=1e-5 * max(1.0, float(np.max(np.abs(T)))))


def test_point_and_direction_derivatives_equal_ad():
    rng = np.random.default_rng(4)
    for q in _start_q() + rng.uniform(-1.0, 1.0, size=(3, 6)):
        q = jnp.asarray(q)
        qd = jnp.asarray(rng.uniform(-1.0, 1.0, 6))
        g = jnp.asarray(rng.normal(size=3))
        T, z, o = K.joint_axes(q, ROBOT, TOOL)
        np.testing.assert_allclose(np.asarray(T), np.asarray(K.task_pose(q, ROBOT, TOOL)), rtol=0, atol=1e-15)
        p = T[:3, 3]
        D1, D2, L2 = K.point_derivatives(z, p[None, :] - o)
        pos = lambda qq: K.task_position(qq, ROBOT, TOOL)  # noqa: E731
        np.testing.assert_allclose(np.asarray(D1), np.asarray(jax.jacfwd(pos)(q)).T, rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.asarray(D2), np.asarray(jax.hessian(pos)(q)).transpose(1, 2, 0),
                                   rtol=0, atol=1e-13)
        D3 = jax.jacfwd(jax.hessian(pos))(q)  # (3, 6, 6, 6)
        np.testing.assert_allclose(np.asarray(K.third_derivative_contracted(z, L2, g, qd)),
                                   np.asarray(jnp.einsum("m,mijk,j->ik", g, D3, qd)), rtol=0, atol=1e-12)
        for col in (1, 2):
            axis = lambda qq: K.task_pose(qq, ROBOT, TOOL)[:3, col]  # noqa: E731
            R1, R2 = K.direction_derivatives(z, T[:3, col])
            np.testing.assert_allclose(np.asarray(R1), np.asarray(jax.jacfwd(axis)(q)).T, rtol=0, atol=1e-14)
            np.testing.assert_allclose(np.asarray(R2), np.asarray(jax.hessian(axis)(q)).transpose(1, 2, 0),
                                       rtol=0, atol=1e-13)
