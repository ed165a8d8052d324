"""The exact line laser: geometry, validity, frames, MuJoCo/MJX rays, noise."""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxsf.config import ExperimentConfig, SurfaceConfig, ToolConfig
from jaxsf.mjx import scene as mjx_scene
from jaxsf.mpc import tasks
from jaxsf.robot import kinematics as K
from jaxsf.sensing import laser as sensor
from jaxsf.surface import spline as S

CFG = ExperimentConfig()
IDENTITY = S.surface_frame(SurfaceConfig())


def rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


# A non-identity surface frame: tilted 0.2 rad about (1, 2, 0.5), shifted (0.05, -0.03, 0.08) m.
FRAME = S.SurfaceFrame(jnp.asarray(rot([1.0, 2.0, 0.5], 0.2)), jnp.asarray([0.05, -0.03, 0.08]))


@functools.partial(jax.jit, static_argnames=("tool",))
def scan(q, spline, frame, key=None, tool=ToolConfig()):
    return sensor.scan(q, "ground_truth", spline, frame, CFG.robot, tool, key)


start = jax.jit(lambda sp, fr: tasks.start_state(sp, fr, CFG))
beams = jax.jit(K.laser_beams)
height = jax.jit(S.bspline_height)


def check_geometry(q, spline, frame, sc, tol=1e-9):
    """Every valid point on the surface and on its beam (surface frame), to tol; no NaN."""
    assert np.all(np.isfinite(np.asarray(sc.points))) and np.all(np.isfinite(np.asarray(sc.ranges)))
    o_w, d_w = (np.asarray(a) for a in beams(q))
    R, t = np.asarray(frame.R), np.asarray(frame.t)
    o_s, d_s = (o_w - t) @ R, R.T @ d_w
    pts, valid = np.asarray(sc.points), np.asarray(sc.valid)
    for i in np.flatnonzero(valid):
        p = pts[i]
        assert abs(p[2] - float(height(spline, p[0], p[1]))) < tol
        rel = p - o_s[i]
        assert np.linalg.norm(rel - (rel @ d_s) * d_s) < tol  # distance from the beam line
        assert abs(rel @ d_s - float(sc.ranges[i])) < tol
        assert 0.0 <= float(sc.ranges[i]) <= 0.40
        # and in the world: on the world beam line
        pw = R @ p + t
        relw = pw - o_w[i]
        assert np.linalg.norm(relw - (relw @ d_w) * d_w) < tol
    assert np.all(pts[~valid] == 0.0)
    assert np.all(np.asarray(sc.ranges)[~valid] == 0.40)


@pytest.fixture(scope="module")
def seed0():
    sp = S.make_bspline(0)
    x0, res = start(sp, IDENTITY)
    assert float(res) < 1e-12
    return sp, x0[:6]


def test_scan_at_start_on_surface_and_beam(seed0):
    sp, q0 = seed0
    sc = scan(q0, sp, IDENTITY)
    assert np.all(np.asarray(sc.valid))
    check_geometry(q0, sp, IDENTITY, sc)
    # The task frame is on the surface, the line starts 0.10 m above it: ranges ~0.10.
    np.testing.assert_allclose(sc.ranges, 0.10, atol=0.01)


def test_beam_pointing_away_is_invalid(seed0):
    sp, q0 = seed0
    q_up = q0.at[4].add(np.pi)  # wrist 2 by pi: the tool looks up
    _, d_w = beams(q_up)
    assert float(d_w[2]) > 0.9
    sc = scan(q_up, sp, IDENTITY)
    assert not np.any(np.asarray(sc.valid))
    check_geometry(q_up, sp, IDENTITY, sc)


def test_origin_below_surface_is_invalid(seed0):
    sp, q0 = seed0
    below = S.SurfaceFrame(IDENTITY.R, jnp.array([0.0, 0.0, 0.2]))  # surface lifted above the emitters
    sc = scan(q0, sp, below)
    assert not np.any(np.asarray(sc.valid))
    check_geometry(q0, sp, below, sc)


def test_out_of_range_is_invalid(seed0):
    sp, q0 = seed0
    far = S.SurfaceFrame(IDENTITY.R, jnp.array([0.0, 0.0, -0.35]))  # surface 0.45 m below the emitters
    sc = scan(q0, sp, far)
    assert not np.any(np.asarray(sc.valid))
    check_geometry(q0, sp, far, sc)
    r = np.asarray(scan(q0, sp, IDENTITY).ranges)
    short = ToolConfig(laser_range=float(r.min()) - 1e-4)
    sc = scan(q0, sp, IDENTITY, tool=short)
    assert not np.any(np.asarray(sc.valid)) and np.all(np.asarray(sc.ranges) == short.laser_range)
    long_enough = ToolConfig(laser_range=float(r.max()) + 1e-4)
    sc = scan(q0, sp, IDENTITY, tool=long_enough)
    assert np.all(np.asarray(sc.valid))
    np.testing.assert_allclose(sc.ranges, r, rtol=0, atol=1e-12)


def test_non_identity_frame(seed0):
    sp, _ = seed0
    x0, res = start(sp, FRAME)
    assert float(res) < 1e-12
    q = x0[:6]
    sc = scan(q, sp, FRAME)
    assert np.all(np.asarray(sc.valid))
    check_geometry(q, sp, FRAME, sc)
    # Same robot pose against the identity-frame surface: a different scan (the frame matters).
    assert np.max(np.abs(np.asarray(scan(q, sp, IDENTITY).points) - np.asarray(sc.points))) > 1e-3


def chord_bound(spline, frame, x_range, y_range, res, origins_w, d_w, t_exact):
    """Per-beam bound on |t_mesh - t_exact| for a mesh of spacing <= res.

    Vertical chord error on a right triangle with legs <= res: delta <= M R^2 / 2
    with R = res / sqrt(2) the circumradius, i.e. delta <= M res^2 / 4, M = max
    spectral norm of the Hessian (sampled on a 2.5 mm grid, times 1.25 for the
    sampling).  Along a beam, g(t) = p_z(t) - s(p_xy(t)) has slope
    g' = d_z - grad s . d_xy at the hit, so the range moves by <= delta / |g'|;
    times 1.5 for the second-order term, plus 1e-9."""
    xs = np.arange(x_range[0], x_range[1] + 1e-9, 0.0025)
    ys = np.arange(y_range[0], y_range[1] + 1e-9, 0.0025)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Hs = jax.jit(jax.vmap(lambda x, y: S.bspline_hessian(spline, x, y)))(jnp.asarray(X.ravel()), jnp.asarray(Y.ravel()))
    M = 1.25 * float(np.max(np.linalg.norm(np.asarray(Hs), ord=2, axis=(1, 2))))
    delta = M * res**2 / 4
    R, t = np.asarray(frame.R), np.asarray(frame.t)
    d_s = R.T @ d_w
    bounds = []
    for o, tt in zip(origins_w, t_exact):
        p = R.T @ (o - t) + tt * d_s
        g = np.asarray(jax.jit(S.bspline_gradient)(spline, p[0], p[1]))
        slope = abs(d_s[2] - g @ d_s[:2])
        bounds.append(1.5 * delta / slope + 1e-9)
    return np.array(bounds), delta


@pytest.mark.parametrize("frame_name", ["identity", "tilted"])
def test_exact_sensor_agrees_with_mujoco_rays(seed0, frame_name):
    sp, _ = seed0
    frame = IDENTITY if frame_name == "identity" else FRAME
    x_range, y_range, res = (0.5, 0.9), (-0.9, -0.5), 0.01
    v, f = mjx_scene.bspline_mesh(sp, x_range, y_range, res)
    assert v.shape == (41 * 41, 3) and f.shape == (2 * 40 * 40, 3)
    xml = mjx_scene.scene_mjcf(CFG.robot, CFG.tool, [mjx_scene.SurfaceMesh(v, f, frame, "s0")])
    m, mx = mjx_scene.load_mjx(xml)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    dx = mjx_scene.mjx_kinematics(mx, jnp.zeros(6))
    ray = jax.jit(lambda o, dv: mjx_scene.ray_mjx(mx, dx, o, dv))

    q_start = start(sp, frame)[0][:6]
    rng = np.random.default_rng(11)
    worst = 0.0
    for k in range(6):
        q = q_start + (0.0 if k == 0 else rng.uniform(-0.03, 0.03, 6))
        sc = scan(q, sp, frame)
        assert np.all(np.asarray(sc.valid))
        o_w, d_w = (np.asarray(a) for a in beams(q))
        t_exact = np.asarray(sc.ranges)
        pts = np.asarray(sc.points)
        assert np.all((pts[:, 0] > x_range[0] + 0.02) & (pts[:, 0] < x_range[1] - 0.02))
        assert np.all((pts[:, 1] > y_range[0] + 0.02) & (pts[:, 1] < y_range[1] - 0.02))
        bound, delta = chord_bound(sp, frame, x_range, y_range, res, o_w, d_w, t_exact)
        assert delta < 1e-4  # the comparison is meaningful: the mesh is a 0.1 mm approximation at worst
        t_c = mjx_scene.ray_c(m, d, o_w, d_w)
        t_mjx = np.asarray(ray(jnp.asarray(o_w), jnp.asarray(d_w)))
        assert np.all(np.abs(t_c - t_exact) <= bound), (t_c - t_exact, bound)
        assert np.all(np.abs(t_mjx - t_exact) <= bound), (t_mjx - t_exact, bound)
        np.testing.assert_allclose(t_mjx, t_c, rtol=0, atol=1e-9)  # MJX and C agree on the same mesh
        worst = max(worst, float(np.max(np.abs(t_c - t_exact))))
    assert worst > 1e-9  # the mesh is really an approximation (the test can fail)


def test_noise_statistics(seed0):
    sp, q0 = seed0
    sigma = 2e-3
    tool = ToolConfig(noise_sigma=sigma)
    exact = np.asarray(scan(q0, sp, IDENTITY, tool=tool).ranges)  # no key: no noise
    np.testing.assert_allclose(exact, np.asarray(scan(q0, sp, IDENTITY).ranges), rtol=0, atol=0)
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    noisy = jax.jit(jax.vmap(lambda k: sensor.scan(q0, "ground_truth", sp, IDENTITY, CFG.robot, tool, k)))(keys)
    err = np.asarray(noisy.ranges) - exact[None, :]  # (2000, 5)
    n = err.size
    assert abs(err.mean()) < 4 * sigma / np.sqrt(n)
    assert abs(err.std() / sigma - 1.0) < 0.05  # std of the sample std ~ 1/sqrt(2n) = 0.7 %
    assert np.all(np.abs(err.mean(axis=0)) < 4 * sigma / np.sqrt(2000))
    assert np.all(np.asarray(noisy.valid))
    # noisy points stay on their beams, at the noisy range
    o_w, d_w = (np.asarray(a) for a in beams(q0))
    pts = np.asarray(noisy.points)
    np.testing.assert_allclose(pts, o_w[None] + np.asarray(noisy.ranges)[:, :, None] * d_w, rtol=0, atol=1e-12)
    # sigma = 0 with a key: exact
    np.testing.assert_allclose(scan(q0, sp, IDENTITY, key=keys[0]).ranges, exact, rtol=0, atol=0)


def test_vmap_scan_equals_loop(seed0):
    sp, q0 = seed0
    qs = q0[None] + jnp.asarray(np.random.default_rng(3).uniform(-0.05, 0.05, (4, 6)))
    batch = jax.jit(jax.vmap(lambda q: sensor.scan(q, "ground_truth", sp, FRAME)))(qs)
    for i, q in enumerate(qs):
        one = scan(q, sp, FRAME)
        np.testing.assert_allclose(batch.points[i], one.points, rtol=0, atol=1e-13)
        assert np.array_equal(np.asarray(batch.valid[i]), np.asarray(one.valid))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10**6), st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6), st.booleans())
def test_scan_properties(seed, dq, tilted):
    sp = S.make_bspline(seed)
    frame = FRAME if tilted else IDENTITY
    x0, _ = start(sp, frame)
    q = x0[:6] + jnp.asarray(dq)
    sc = scan(q, sp, frame)
    check_geometry(q, sp, frame, sc)
    assert np.any(np.asarray(sc.valid))
