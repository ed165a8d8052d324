"""UR10 kinematics against the DH table, finite differences, C MuJoCo and MJX."""
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxsf.config import RobotConfig, ToolConfig
from jaxsf.mjx import scene as mjx_scene
from jaxsf.robot import kinematics as K

ROBOT, TOOL = RobotConfig(), ToolConfig()
# The DH table of docs/scenario.md, "Robot", typed in again (not read from jaxsf).
DH = [(0.1273, 0.0, math.pi / 2), (0.0, -0.612, 0.0), (0.0, -0.5723, 0.0),
      (0.163941, 0.0, math.pi / 2), (0.1157, 0.0, -math.pi / 2), (0.0922, 0.0, 0.0)]

ee_pose = jax.jit(K.ee_pose)
task_pose = jax.jit(K.task_pose)
laser_pose = jax.jit(K.laser_pose)
pose_jacobian = jax.jit(K.pose_jacobian)
task_velocity = jax.jit(K.task_velocity)
jac_position = jax.jit(jax.jacfwd(K.task_position))


def np_dh_chain(q):
    """Flange pose by the numpy product of Rz(q) Tz(d) Tx(a) Rx(alpha), independent of jaxsf."""
    T = np.eye(4)
    frames = [T]
    for qi, (d, a, al) in zip(q, DH):
        Rz = np.array([[np.cos(qi), -np.sin(qi), 0, 0], [np.sin(qi), np.cos(qi), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        Tz = np.eye(4); Tz[2, 3] = d  # noqa: E702
        Tx = np.eye(4); Tx[0, 3] = a  # noqa: E702
        Rx = np.array([[1, 0, 0, 0], [0, np.cos(al), -np.sin(al), 0], [0, np.sin(al), np.cos(al), 0], [0, 0, 0, 1]])
        T = T @ Rz @ Tz @ Tx @ Rx
        frames.append(T)
    return T, frames


def offset(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def random_q(n, seed):
    return np.random.default_rng(seed).uniform(-2 * np.pi, 2 * np.pi, size=(n, 6))


def test_fk_zero_by_hand():
    # q = 0: every Rz = I.  Worked by hand from the table: joint 1 lifts 0.1273 and
    # turns the frame by Rx(pi/2) (z -> -y_world); a2 + a3 = -1.1843 along x; d4 =
    # 0.163941 along -y; Rx(pi/2) again (z -> -z_world); d5 = 0.1157 down; Rx(-pi/2)
    # (z -> -y_world); d6 = 0.0922 along -y.
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    expected_ee = np.eye(4)
    expected_ee[:3, :3] = R
    expected_ee[:3, 3] = (-1.1843, -0.256141, 0.0116)
    np.testing.assert_allclose(ee_pose(jnp.zeros(6)), expected_ee, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np_dh_chain(np.zeros(6))[0], expected_ee, rtol=0, atol=1e-12)
    # task: 0.2 along the flange z = -y_world; laser: task + 0.05 along task y (= +z_world)
    # and -0.10 along task z (= +0.10 y_world).
    expected_task = expected_ee.copy()
    expected_task[:3, 3] = (-1.1843, -0.456141, 0.0116)
    expected_laser = expected_ee.copy()
    expected_laser[:3, 3] = (-1.1843, -0.356141, 0.0616)
    np.testing.assert_allclose(task_pose(jnp.zeros(6)), expected_task, rtol=0, atol=1e-12)
    np.testing.assert_allclose(laser_pose(jnp.zeros(6)), expected_laser, rtol=0, atol=1e-12)
    o, d = K.laser_beams(jnp.zeros(6))
    np.testing.assert_allclose(d, [0.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(o[:, 0], -1.1843 + np.linspace(-0.05, 0.05, 5), atol=1e-12)
    np.testing.assert_allclose(o[:, 1:], np.tile([-0.356141, 0.0616], (5, 1)), atol=1e-12)


def test_fk_matches_numpy_dh_product():
    for q in random_q(20, 1):
        T, _ = np_dh_chain(q)
        np.testing.assert_allclose(ee_pose(jnp.asarray(q)), T, rtol=0, atol=1e-12)
        np.testing.assert_allclose(task_pose(jnp.asarray(q)), T @ offset(0, 0, 0.2), rtol=0, atol=1e-12)
        np.testing.assert_allclose(laser_pose(jnp.asarray(q)), T @ offset(0, 0.05, 0.1), rtol=0, atol=1e-12)


def geometric_jacobian_classic(q):
    """J_i = [z_{i-1} x (p - o_{i-1}); z_{i-1}] from the numpy DH frames."""
    T, frames = np_dh_chain(q)
    p = (T @ offset(0, 0, 0.2))[:3, 3]
    cols = []
    for F in frames[:6]:
        z, o = F[:3, 2], F[:3, 3]
        cols.append(np.concatenate([np.cross(z, p - o), z]))
    return np.stack(cols, axis=1)


def fd_pose_jacobian(q, h=1e-5):
    cols = []
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        Tp, Tm = np.asarray(task_pose(jnp.asarray(q + e))), np.asarray(task_pose(jnp.asarray(q - e)))
        v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ np.asarray(task_pose(jnp.asarray(q)))[:3, :3].T
        cols.append(np.concatenate([v, [W[2, 1], W[0, 2], W[1, 0]]]))
    return np.stack(cols, axis=1)


def test_pose_jacobian_vs_jacfwd_and_fd():
    for q in random_q(10, 2):
        J = np.asarray(pose_jacobian(jnp.asarray(q)))
        Jv_ad = np.asarray(jac_position(jnp.asarray(q)))
        np.testing.assert_allclose(J[:3], Jv_ad, rtol=0, atol=1e-12)
        np.testing.assert_allclose(J, geometric_jacobian_classic(q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(J, fd_pose_jacobian(q), rtol=0, atol=1e-7)


def test_task_velocity_vs_fd():
    rng = np.random.default_rng(3)
    h = 1e-6
    for q in random_q(10, 4):
        qd = rng.uniform(-1, 1, 6)
        v = np.asarray(task_velocity(jnp.asarray(q), jnp.asarray(qd)))
        p = lambda qq: np.asarray(task_pose(jnp.asarray(qq)))[:3, 3]  # noqa: E731
        np.testing.assert_allclose(v, (p(q + h * qd) - p(q - h * qd)) / (2 * h), rtol=0, atol=1e-8)
        np.testing.assert_allclose(v, np.asarray(pose_jacobian(jnp.asarray(q)))[:3] @ qd, rtol=0, atol=1e-12)


def test_vmap_equals_loop():
    qs = jnp.asarray(random_q(8, 5))
    qds = jnp.asarray(np.random.default_rng(6).uniform(-1, 1, (8, 6)))
    for f in (K.task_pose, K.laser_pose, K.pose_jacobian):
        np.testing.assert_allclose(jax.jit(jax.vmap(f))(qs), np.stack([jax.jit(f)(q) for q in qs]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(jax.jit(jax.vmap(K.task_velocity))(qs, qds),
                               np.stack([task_velocity(q, qd) for q, qd in zip(qs, qds)]), rtol=0, atol=1e-13)
    beams = jax.jit(K.laser_beams)
    o_v, d_v = jax.jit(jax.vmap(K.laser_beams))(qs)
    for i, q in enumerate(qs):
        o, d = beams(q)
        np.testing.assert_allclose(o_v[i], o, rtol=0, atol=1e-13)
        np.testing.assert_allclose(d_v[i], d, rtol=0, atol=1e-13)


_Q = st.lists(st.floats(-2 * np.pi, 2 * np.pi, allow_nan=False), min_size=6, max_size=6).map(np.array)


@settings(max_examples=40, deadline=None)
@given(_Q)
def test_fk_properties(q):
    T = np.asarray(task_pose(jnp.asarray(q)))
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    np.testing.assert_allclose(T[3], [0, 0, 0, 1], atol=0)
    E = np.asarray(ee_pose(jnp.asarray(q)))
    np.testing.assert_allclose(T[:3, 3] - E[:3, 3], 0.2 * E[:3, 2], atol=1e-12)
    np.testing.assert_allclose(T, np_dh_chain(q)[0] @ offset(0, 0, 0.2), atol=1e-12)
    # joint 1 only rotates about the base z axis: the height and the distance from
    # the base axis do not depend on q_1.
    q2 = q.copy()
    q2[0] += 1.0
    T2 = np.asarray(task_pose(jnp.asarray(q2)))
    assert abs(T2[2, 3] - T[2, 3]) < 1e-12
    assert abs(np.hypot(*T2[:2, 3]) - np.hypot(*T[:2, 3])) < 1e-12
    np.testing.assert_allclose(np.asarray(pose_jacobian(jnp.asarray(q))), geometric_jacobian_classic(q), atol=1e-12)


@pytest.fixture(scope="module")
def robot_models():
    return mjx_scene.load_mjx(mjx_scene.robot_mjcf(ROBOT, TOOL))


def jax_site_poses(q):
    return jnp.stack([K.ee_pose(q), K.task_pose(q), K.laser_pose(q)])


def test_mjcf_structure(robot_models):
    m, _ = robot_models
    assert (m.nq, m.nv, m.njnt, m.nu) == (6, 6, 6, 6)
    assert [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(m.nsite)] == list(mjx_scene.SITE_NAMES)
    for i in range(6):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i + 1}")
        assert abs(m.body_mass[b] - ROBOT.masses[i]) < 1e-12
        assert np.all(m.body_inertia[b] > 0)
    assert np.allclose(m.jnt_range, [[-2 * np.pi, 2 * np.pi]] * 6, atol=1e-12)
    assert np.allclose(m.actuator_ctrlrange[:, 1], ROBOT.torque_limits, atol=1e-12)
    assert np.all(m.geom_matid >= 0)  # mjx.ray needs a material on every geom
    assert abs(m.body_mass.sum() - sum(ROBOT.masses)) < 1e-12


def test_c_mujoco_sites_equal_jax_fk(robot_models):
    m, _ = robot_models
    qs = random_q(100, 7)
    expected = np.asarray(jax.jit(jax.vmap(jax_site_poses))(jnp.asarray(qs)))
    data = mujoco.MjData(m)
    got = np.stack([mjx_scene.site_poses_c(m, q, data) for q in qs])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


def test_mjx_sites_equal_jax_fk(robot_models):
    _, mx = robot_models
    qs = jnp.asarray(random_q(100, 8))
    got = jax.jit(jax.vmap(lambda q: mjx_scene.site_poses_mjx(mx, q)))(qs)
    assert got.dtype == jnp.float64
    expected = jax.jit(jax.vmap(jax_site_poses))(qs)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
