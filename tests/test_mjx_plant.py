"""MJX plants and the mjx.ray laser.

Fast tests drive the plants open loop (no MPC compile); the closed-loop ones
(each compiles the MPC for a plant, minutes on a shared CPU) are marked slow.
"""
import functools
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsf.config import ExperimentConfig, RobotConfig, TaskConfig
from jaxsf.loop import closed_loop as sim
from jaxsf.mjx import plant as mjx_plant, scene as mjx_scene, sensor as mjx_sensor
from jaxsf.mpc import tasks
from jaxsf.robot import kinematics as K, plants
from jaxsf.sensing import laser as sensor
from jaxsf.surface import spline as S
from tests.test_sensor import FRAME, IDENTITY, chord_bound

CFG = ExperimentConfig()
DT = CFG.sim.dt
N_SUB = mjx_plant.DEFAULT_N_SUB
H = DT / N_SUB


@functools.lru_cache(maxsize=None)
def _rollout(kind):
    """jitted (params, x0 (B, 12), pstate0 (batched), U (n, 6)) -> states (B, n, 12), plant states."""

    def one(params, x0, ps0, U):
        def body(c, u):
            x, ps = plants.plant_advance(kind, params, c[1], c[0], u, DT)
            return (x, ps), (x, ps)

        return jax.lax.scan(body, (x0, ps0), U)[1]

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, None)))


def rollout(kind, params, x0s, U, ps0=None):
    x0s = jnp.asarray(x0s)
    ps0 = jax.vmap(lambda x: plants.plant_init(kind, params, x))(x0s) if ps0 is None else ps0
    xs, ps = _rollout(kind)(params, x0s, ps0, jnp.asarray(U))
    return np.asarray(xs), jax.tree.map(np.asarray, ps)


def di_rollout(x0s, U):
    def one(x0):
        return jax.lax.scan(lambda x, u: (plants.double_integrator_step(None, x, u, DT),) * 2, x0, U)[1]

    return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(x0s)))


@pytest.fixture(scope="module")
def x0():
    sp = S.make_bspline(0)
    return np.asarray(tasks.start_state(sp, IDENTITY, CFG)[0])


def bang_bang(n, seed):
    """Inputs in [-1, 1] like the MPC's: saturated runs with random switches."""
    rng = np.random.default_rng(seed)
    U = np.sign(rng.standard_normal((n // 10, 6))).repeat(10, axis=0)
    return np.clip(U + 0.3 * rng.standard_normal(U.shape), -1, 1)


def test_registered_lazily():
    code = ("import sys, jaxsf, jaxsf.loop.closed_loop; assert 'mujoco.mjx' not in sys.modules; "
            "from jaxsf.robot import plants; plants.get_plant('mjx_ideal'); assert 'mujoco.mjx' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert plants.plant_init("double_integrator", None, jnp.zeros(12)) is None
    with pytest.raises(ValueError, match="internal state"):
        plants.plant_step("mjx_dynamic", None, jnp.zeros(12), jnp.zeros(6), DT)
    with pytest.raises(ValueError, match="plant must be one of"):
        plants.get_plant("nope")


def test_ideal_plant_is_euler_of_eq7(x0):
    """qdd = u exactly (M u + c through MJX forward dynamics), so from any
    (q, qd): qd+ is the ZOH qd+ and q+ leads the ZOH q+ by dt^2 u / (2 n_sub);
    over 100 steps the lead is h/2 (qd_k - qd_0) (<= h = 2e-3 rad), to 1e-11."""
    rng = np.random.default_rng(0)
    x0s = np.tile(x0, (2, 1))  # batch of 2 like the dynamic tests: one compile of the ideal rollout
    x0s[1, :6] += rng.uniform(-0.3, 0.3, 6)
    x0s[1, 6:] = rng.uniform(-0.5, 0.5, 6)  # Coriolis terms at work
    U = bang_bang(100, 0)
    xs, ps = rollout("mjx_ideal", None, x0s, U)
    xd = di_rollout(x0s, U)
    np.testing.assert_allclose(xs[:, 0, :6] - xd[:, 0, :6], np.tile(DT * DT * U[0] / (2 * N_SUB), (2, 1)),
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(xs[..., 6:], xd[..., 6:], rtol=0, atol=1e-11)
    np.testing.assert_allclose(xs[..., :6] - xd[..., :6], 0.5 * H * (xd[..., 6:] - x0s[:, None, 6:]),
                               rtol=0, atol=1e-11)
    np.testing.assert_allclose(ps.q_ref, xs[..., :6], rtol=0, atol=1e-12)  # its reference, exactly
    assert np.all(ps.tau_peak[..., 1] > 50.0)  # the shoulder holds the arm against gravity
    assert np.all(ps.n_clipped == 0)


def _dynamic_starts(x0, offset):
    """Two runs: on the reference, and with q_ref offset by ``offset`` rad."""
    x0s = np.tile(x0, (2, 1))
    ps0 = jax.vmap(lambda x: plants.plant_init("mjx_dynamic", None, x))(jnp.asarray(x0s))
    return x0s, ps0._replace(q_ref=ps0.q_ref.at[1].add(offset))


def test_dynamic_plant_stiff_unlimited_tracks_reference(x0):
    """Infinite torque limits, omega = 100 rad/s: on its reference the arm
    realises u to 1e-8 rad/s^2 every step (|q - q_ref| < 1e-10 rad) and
    matches the ideal plant; from a 1e-3 rad offset the error decays below
    1e-6 rad within 0.5 s (slowest mode omega sqrt(0.49) = 70 rad/s)."""
    params = mjx_plant.default_params(omega=100.0, torque_limits=np.inf)
    U = bang_bang(100, 1)
    x0s, ps0 = _dynamic_starts(x0, 1e-3)
    xs, ps = rollout("mjx_dynamic", params, x0s, U, ps0)
    acc = np.diff(np.concatenate([x0s[:, None, 6:], xs[..., 6:]], axis=1), axis=1) / DT
    assert np.max(np.abs(acc[0] - U)) < 1e-8
    assert np.max(np.abs(xs[0, :, :6] - ps.q_ref[0])) < 1e-10
    xi, _ = rollout("mjx_ideal", None, x0s, U)
    assert np.max(np.abs(xs[0] - xi[0])) < 1e-10
    err = np.abs(xs[1, :, :6] - ps.q_ref[1]).max(axis=1)
    assert err[0] > 1e-4 and np.max(err[50:]) < 1e-6, err[[0, 10, 50]]
    assert np.all(ps.n_clipped == 0)


def test_dynamic_plant_default_gains_and_torque_limits(x0):
    """Default gains: the 1e-3 rad offset decays below 1e-5 rad within 0.5 s
    and the torques stay within the scenario's limits; a shoulder limit below its
    gravity load clips at every substep (peak = limit) and the arm falls."""
    U = bang_bang(100, 2)
    x0s, ps0 = _dynamic_starts(x0, 1e-3)
    xs, ps = rollout("mjx_dynamic", mjx_plant.default_params(), x0s, U, ps0)
    assert np.max(np.abs(xs[:, 50:, :6] - ps.q_ref[:, 50:])) < 1e-5
    assert np.all(ps.tau_peak <= np.asarray(RobotConfig().torque_limits))
    low = mjx_plant.default_params(torque_limits=(330.0, 20.0, 150.0, 56.0, 56.0, 56.0))
    xs, ps = rollout("mjx_dynamic", low, x0s, U, ps0)
    assert np.max(ps.tau_peak[..., 1]) == pytest.approx(20.0, abs=1e-12)
    assert np.all(ps.n_clipped == N_SUB)
    assert np.max(np.abs(xs[:, :, 1] - ps.q_ref[:, :, 1])) > 1e-2


# --- the plant's rigid-body model against independent computations ----------
#
# The tests above compare the plants with MJX's own M(q) and bias forces, so
# qdd = u would hold for any inertia.  Here the model itself is checked.

SPEC_MASSES = (7.1, 12.7, 4.27, 2.0, 2.0, 0.365)  # kg, docs/scenario.md, "Robot"
SPEC_DH = dict(d=(0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922), a=(0.0, -0.612, -0.5723, 0.0, 0.0, 0.0),
               alpha=(np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0))  # docs/scenario.md, "Robot", standard DH
GRAVITY = 9.81  # m/s^2 along -z of the world (the base frame)


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _newton_euler(q, qd, qdd):
    """Joint torques (6,) of the DH chain of docs/scenario.md by the recursive Newton-Euler
    algorithm (world-frame vectors, gravity as a base acceleration of +g z).
    Link i is the inertial model jaxsf.mjx.scene documents: a solid cylinder
    of the scenario's mass, radius LINK_RADIUS, on the segment from joint i's axis
    point to joint i+1's, (a_i, 0, d_i) in the frame rotated by q_i about
    the previous frame's z (standard DH: Rz(q) Tz(d) Tx(a) Rx(alpha))."""
    r = mjx_scene.LINK_RADIUS
    R, p = np.eye(3), np.zeros(3)  # frame i-1
    w, wd, a = np.zeros(3), np.zeros(3), np.array([0.0, 0.0, GRAVITY])  # of frame i-1's origin
    links = []
    for i in range(6):
        z = R[:, 2]  # joint i's axis
        Ri = R @ _rot_z(q[i])  # rotated by the joint, before Tz(d) Tx(a) Rx(alpha)
        seg = Ri @ np.array([SPEC_DH["a"][i], 0.0, SPEC_DH["d"][i]])  # to the next joint's origin
        w_new = w + z * qd[i]
        wd = wd + z * qdd[i] + np.cross(w, z * qd[i])
        w = w_new  # the origin is on the joint axis: a carries over from frame i-1
        m, L = SPEC_MASSES[i], np.linalg.norm(seg)
        u = seg / L
        I = m * (3 * r * r + L * L) / 12.0 * (np.eye(3) - np.outer(u, u)) + m * r * r / 2.0 * np.outer(u, u)
        rc = seg / 2.0  # centre of mass from the link's origin
        ac = a + np.cross(wd, rc) + np.cross(w, np.cross(w, rc))
        links.append((z, rc, seg, m * ac, I @ wd + np.cross(w, I @ w)))
        a = a + np.cross(wd, seg) + np.cross(w, np.cross(w, seg))
        R, p = Ri @ _rot_x(SPEC_DH["alpha"][i]), p + seg
    tau, f, n = np.zeros(6), np.zeros(3), np.zeros(3)  # force and moment from link i+1 onto link i
    for i in reversed(range(6)):
        z, rc, seg, F, N = links[i]
        n = N + n + np.cross(rc, F) + np.cross(seg, f)  # about link i's origin
        f = F + f
        tau[i] = z @ n
    return tau


def _ne_mass_and_bias(q, qd):
    """M(q) (6, 6) column by column (unit accelerations, no velocity, no
    gravity's share: differences of two passes) and c(q, qd) (6,)."""
    c = _newton_euler(q, qd, np.zeros(6))
    g = _newton_euler(q, np.zeros(6), np.zeros(6))
    M = np.stack([_newton_euler(q, np.zeros(6), e) - g for e in np.eye(6)], axis=1)
    return M, c


def _c_mujoco(m, q, qd, qdd):
    """M, bias forces and inverse-dynamics torque of C MuJoCo on MjModel m."""
    import mujoco

    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, qd
    mujoco.mj_forward(m, d)
    M = np.zeros((6, 6))
    mujoco.mj_fullM(m, d, M)
    bias = d.qfrc_bias.copy()
    d.qacc[:] = qdd
    mujoco.mj_inverse(m, d)
    return M, bias, d.qfrc_inverse.copy()


@functools.lru_cache(maxsize=None)
def _mjx_dynamics():
    """jitted (q, qd, qdd) -> (M, qfrc_bias, qfrc_passive, mjx_plant.inverse_dynamics) of the MJX plant model."""
    from mujoco import mjx

    robot = RobotConfig()
    _, mx = mjx_plant.plant_model(robot, H)

    def f(q, qd, qdd):
        d = mjx.fwd_velocity(mx, mjx.fwd_position(mx, mjx.make_data(mx).replace(qpos=q, qvel=qd)))
        return mjx.full_m(mx, d), d.qfrc_bias, d.qfrc_passive, mjx_plant.inverse_dynamics(robot, q, qd, qdd)

    return jax.jit(jax.vmap(f))


def _dynamics_states(x0):
    """The start pose at rest and in motion, and random poses over +-pi with
    |qd| up to the 1 rad/s limit and |qdd| up to 1 rad/s^2."""
    rng = np.random.default_rng(11)
    q = np.concatenate([x0[None, :6], x0[None, :6], rng.uniform(-np.pi, np.pi, (6, 6))])
    qd = np.concatenate([np.zeros((1, 6)), rng.uniform(-1, 1, (7, 6))])
    qdd = rng.uniform(-1, 1, (8, 6))
    return q, qd, qdd


# Tolerances [N m or kg m^2], absolute; |M| <= 11 kg m^2, |c|, |tau| <= 1.2e2
# N m on these states.  MJX and C MuJoCo run the same algorithms in float64
# on the same MjModel: round-off, measured <= 2.2e-14; bound 1e-12.  The
# Newton-Euler above against MJX: the same physics by other arithmetic (each
# cylinder's axis is along a body axis, so MuJoCo's principal-axis inertia
# is the cylinder's exactly); measured <= 4.3e-14; bound 1e-11.  A wrong
# mass, length or inertia moves entries by >= 1e-4 (the smallest inertia,
# wrist 3 about its axis, is 3.7e-4 kg m^2), far outside either bound.
TOL_MJX_C, TOL_NE = 1e-12, 1e-11


def test_mjx_mass_matrix_and_bias_agree_with_c_mujoco(x0):
    """M(q), qfrc_bias = c(q, qd) (Coriolis, centrifugal, gravity) and
    mjx_plant.inverse_dynamics of the MJX plant model equal C MuJoCo's
    mj_fullM, qfrc_bias and mj_inverse on the MjModel it was put from; no
    passive forces; mjx_plant.mass_matrix is the same M."""
    m, _ = mjx_plant.plant_model(RobotConfig(), H)
    q, qd, qdd = _dynamics_states(x0)
    M, bias, passive, tau = (np.asarray(v) for v in _mjx_dynamics()(q, qd, qdd))
    assert np.all(passive == 0)
    for k in range(len(q)):
        Mc, bc, tc = _c_mujoco(m, q[k], qd[k], qdd[k])
        np.testing.assert_allclose(M[k], Mc, rtol=0, atol=TOL_MJX_C)
        np.testing.assert_allclose(bias[k], bc, rtol=0, atol=TOL_MJX_C)
        np.testing.assert_allclose(tau[k], tc, rtol=0, atol=TOL_MJX_C)
        np.testing.assert_allclose(mjx_plant.mass_matrix(RobotConfig(), q[k]), Mc, rtol=0, atol=0)


def test_mjx_dynamics_agree_with_newton_euler_on_spec_masses(x0):
    """The MJX plant model's M(q), c(q, qd) and inverse dynamics equal the
    recursive Newton-Euler of the scenario DH table and link masses (the
    cylinder inertias of jaxsf.mjx.scene), to TOL_NE; the shoulder's gravity
    torque at the start pose is tens of N m, so the check is not vacuous."""
    q, qd, qdd = _dynamics_states(x0)
    M, bias, _, tau = (np.asarray(v) for v in _mjx_dynamics()(q, qd, qdd))
    for k in range(len(q)):
        Mn, cn = _ne_mass_and_bias(q[k], qd[k])
        np.testing.assert_allclose(M[k], Mn, rtol=0, atol=TOL_NE)
        np.testing.assert_allclose(bias[k], cn, rtol=0, atol=TOL_NE)
        np.testing.assert_allclose(tau[k], _newton_euler(q[k], qd[k], qdd[k]), rtol=0, atol=TOL_NE)
    assert abs(bias[0, 1]) > 50.0 and np.max(np.abs(M[0] - np.diag(np.diag(M[0])))) > 0.1


@pytest.mark.parametrize("mode", ["ideal", "dynamic"])
def test_plant_applies_newton_euler_torque_on_its_reference(x0, mode):
    """One substep (n_sub = 1) from a state on the controller's reference,
    torque limits off: the two registered plants' torque laws (the ideal
    M u + c, the dynamic plant's default "reference" feedforward ID(q, qd, u),
    whose PD terms vanish here) command tau = M(q) u + c(q, qd) of the
    Newton-Euler model, seen as the logged peak |tau| of the step.  The
    "measured" law uses the ideal law's M u + c, so it is left out (a
    compile each, ~15 s)."""
    advance, init, peak = mjx_plant.make_plant(mode, RobotConfig(), n_sub=1)
    params = mjx_plant.default_params(torque_limits=np.inf)
    q, qd, u = _dynamics_states(x0)
    x = np.concatenate([q, qd], axis=1)
    step = jax.jit(jax.vmap(lambda x, u: peak(advance(params, init(params, x), x, u, H)[1])))
    got = np.asarray(step(jnp.asarray(x), jnp.asarray(u)))
    want = np.abs(np.stack([_newton_euler(q[k], qd[k], u[k]) for k in range(len(q))]))
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL_NE)


# --- mjx.ray laser -----------------------------------------------------------

X_RANGE, Y_RANGE, RES = (0.6, 0.8), (-0.85, -0.6), 0.01


@pytest.fixture(scope="module")
def ray3():
    """A scene of three surfaces over a small rectangle around the start."""
    sps = [S.make_bspline(s) for s in (0, 1, 2)]
    scene = mjx_sensor.ray_scene(sps, RES, X_RANGE, Y_RANGE)
    return sps, mjx_sensor.register_scene(scene), scene


@functools.lru_cache(maxsize=None)
def _mjx_scan(name):
    return jax.jit(jax.vmap(lambda i, q, R, t: mjx_sensor.scan(name, i, q, S.SurfaceFrame(R, t))))


@pytest.mark.parametrize("frame_name", ["identity", "tilted"])
def test_mjx_ray_agrees_with_exact_within_chord_error(ray3, frame_name):
    sps, name, scene = ray3
    frame = IDENTITY if frame_name == "identity" else FRAME
    assert scene.n_triangles == 2 * 20 * 25
    q0 = np.asarray(tasks.start_state(sps[0], frame, CFG)[0][:6])
    qs = q0 + np.random.default_rng(5).uniform(-0.03, 0.03, (6, 6)) * (np.arange(6) > 0)[:, None]
    n = len(qs)
    got = _mjx_scan(name)(jnp.zeros(n, int), jnp.asarray(qs), jnp.tile(frame.R, (n, 1, 1)),
                          jnp.tile(frame.t, (n, 1)))
    worst = 0.0
    for k, q in enumerate(qs):
        ex = sensor.scan(jnp.asarray(q), "ground_truth", sps[0], frame)
        assert np.all(np.asarray(ex.valid)) and np.all(np.asarray(got.valid[k]))
        o_w, d_w = (np.asarray(a) for a in K.laser_beams(jnp.asarray(q)))
        bound, delta = chord_bound(sps[0], frame, X_RANGE, Y_RANGE, RES, o_w, d_w, np.asarray(ex.ranges))
        err = np.abs(np.asarray(got.ranges[k]) - np.asarray(ex.ranges))
        assert np.all(err <= bound), (err, bound)
        # Points follow from the ranges along the same beams.
        np.testing.assert_allclose(np.asarray(got.points[k]) - np.asarray(ex.points),
                                   (np.asarray(got.ranges[k]) - np.asarray(ex.ranges))[:, None]
                                   * np.asarray(frame.to_surface_vector(jnp.asarray(d_w)))[None], atol=1e-12)
        worst = max(worst, float(err.max()))
    assert worst > 1e-9  # a real approximation: the test can fail


def test_batch_of_surfaces_sees_its_own(ray3):
    """Three runs of one vmapped call, each with its own surface index and
    frame: each agrees with the exact scan of its own surface and not with
    the others'; a beam beyond the mesh returns no point."""
    sps, name, _ = ray3
    frames = [IDENTITY, FRAME, S.SurfaceFrame(jnp.eye(3), jnp.asarray([0.0, 0.0, -0.03]))]
    qs = np.stack([np.asarray(tasks.start_state(sp, fr, CFG)[0][:6]) for sp, fr in zip(sps, frames)])
    # Runs 3..5: run 0 again with its frame shifted 1 m along y, off the mesh.
    far = IDENTITY._replace(t=jnp.asarray([0.0, 1.0, 0.0]))
    batch = frames + [far] * 3
    got = _mjx_scan(name)(jnp.asarray([0, 1, 2, 0, 0, 0]), jnp.asarray(np.concatenate([qs, qs[:1].repeat(3, 0)])),
                          jnp.stack([f.R for f in batch]), jnp.stack([f.t for f in batch]))
    for i in range(3):
        own = [np.asarray(sensor.scan(jnp.asarray(qs[i]), "ground_truth", sps[j], frames[i]).ranges) for j in range(3)]
        err = [np.max(np.abs(np.asarray(got.ranges[i]) - r)) for r in own]
        assert err[i] < 2e-4, err
        assert min(err[j] for j in range(3) if j != i) > 10 * err[i], err
    assert not np.any(np.asarray(got.valid[3:])) and np.all(np.asarray(got.points[3:]) == 0)


# --- closed loop (slow: one MPC compile per plant) ---------------------------

def _closed_loop(plant, cfg, n=100, sensor_name="exact", sensor_param=None, horizon=2, params=None):
    st = sim.LoopStatic("ground_truth", horizon, cfg, plant, sensor_name)
    run = sim.make_run(S.make_bspline(0), IDENTITY, cfg, horizon, plant=params, sensor=sensor_param)
    return jax.jit(lambda r: sim.closed_loop(st, r, n))(run)


@pytest.mark.slow
def test_closed_loop_mjx_ideal_follows_double_integrator():
    """100 closed-loop steps (ground truth, N = 2, lambda = 1e-4: well-conditioned,
    docs/scenario.md, "Conditioning"): every step of the MJX run is the ZOH step plus the
    Euler lead dt^2 u / (2 n_sub); J within 1 % of the double integrator's."""
    cfg = CFG.replace(task=TaskConfig(lam=1e-4))
    _, ld = _closed_loop("double_integrator", cfg)
    s, lm = _closed_loop("mjx_ideal", cfg)
    x = np.asarray(lm.x)
    x_prev = np.concatenate([[np.asarray(tasks.start_state(S.make_bspline(0), IDENTITY, cfg)[0])], x[:-1]])
    u = np.asarray(lm.u)
    zoh = np.asarray(jax.vmap(lambda x, u: plants.double_integrator_step(None, x, u, DT))(x_prev, u))
    np.testing.assert_allclose(x[:, 6:], zoh[:, 6:], rtol=0, atol=1e-11)
    np.testing.assert_allclose(x[:, :6] - zoh[:, :6], DT * DT * u / (2 * N_SUB), rtol=0, atol=1e-11)
    Jd, Jm = float(np.sum(ld.cost)), float(np.sum(lm.cost))
    assert abs(Jm - Jd) < 1e-2 * Jd, (Jm, Jd)
    assert np.all(np.isfinite(np.asarray(lm.tau_peak))) and np.all(np.isnan(np.asarray(ld.tau_peak)))
    assert isinstance(s.pstate, mjx_plant.MjxPlantState)


@pytest.mark.slow
def test_closed_loop_mjx_dynamic_with_mjx_ray_sensor():
    """The whole MJX loop: dynamic plant and mjx.ray laser; every scan sees its
    five points and the torques stay within the limits."""
    scene = mjx_sensor.ray_scene([S.make_bspline(0)], 0.01, (0.6, 0.8), (-0.8, -0.4))
    name = mjx_sensor.register_scene(scene)
    s, log = _closed_loop("mjx_dynamic", CFG, n=100, sensor_name=name, sensor_param=jnp.asarray(0))
    assert np.all(np.asarray(log.n_valid) == 5)
    assert np.all(np.asarray(log.tau_peak) <= np.asarray(RobotConfig().torque_limits))
    assert np.all(np.isfinite(np.asarray(log.cost)))
