"""The start state of docs/scenario.md, "Closed loop" and the regular IK branch along the path."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsf.config import ExperimentConfig, SurfaceConfig
from jaxsf.mpc import tasks
from jaxsf.robot import kinematics as K
from jaxsf.surface import spline as S

CFG = ExperimentConfig()
IDENTITY = S.surface_frame(SurfaceConfig())
_c, _s = np.cos(0.3), np.sin(0.3)
# Non-identity frame: 0.3 rad about z then 0.1 rad about x, shifted (0.04, 0.02, 0.06) m.
_R = np.array([[_c, -_s, 0], [_s, _c, 0], [0, 0, 1]]) @ np.array(
    [[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)], [0, np.sin(0.1), np.cos(0.1)]])
FRAME = S.SurfaceFrame(jnp.asarray(_R), jnp.asarray([0.04, 0.02, 0.06]))
TP = tasks.task_params(CFG.task)

start = jax.jit(lambda sp, fr: tasks.start_state(sp, fr, CFG))
errors = jax.jit(lambda x, sp, fr: tasks.task_errors(x, "ground_truth", sp, fr, TP, CFG.robot, CFG.tool))


@pytest.mark.parametrize("frame_name", ["identity", "rotated"])
@pytest.mark.parametrize("seed", range(10))
def test_start_state(seed, frame_name):
    frame = IDENTITY if frame_name == "identity" else FRAME
    sp = S.make_bspline(seed)
    x0, res = start(sp, frame)
    x0 = np.asarray(x0)
    assert x0.shape == (12,)
    assert float(res) < 1e-12
    e = np.asarray(errors(jnp.asarray(x0), sp, frame))
    assert abs(e[0]) < 1e-9  # on the surface
    assert abs(e[1]) < 1e-9  # z along the normal
    assert abs(e[2]) < 1e-9  # y in the x = const plane
    assert abs(e[3]) < 1e-9  # p_x = 0.7
    assert np.all(x0[6:] == 0.0)  # at rest
    assert abs(e[4] + 0.25) < 1e-15  # so the task-frame velocity is zero
    T = np.asarray(K.task_pose(jnp.asarray(x0[:6])))
    p_s = np.asarray(frame.R).T @ (T[:3, 3] - np.asarray(frame.t))
    np.testing.assert_allclose(p_s[:2], [0.7, -0.75], rtol=0, atol=1e-9)
    y_s = np.asarray(frame.R).T @ T[:3, 1]
    assert y_s[1] > 0.9  # y points towards +y
    assert np.all(np.abs(x0[:6]) <= 2 * np.pi)
    assert np.max(np.abs(x0[:6] - np.asarray(CFG.robot.q_seed))) < 0.5  # the seed's branch


@jax.jit
def continuation(spline, frame, ys):
    """IK along (0.7, y), each solve seeded by the previous solution."""

    def step(q, y):
        T = tasks.target_pose(spline, frame, jnp.stack([jnp.asarray(0.7), y]))
        r = K.inverse_kinematics(T, q, CFG.robot, CFG.tool)
        sv = jnp.linalg.svd(K.pose_jacobian(r.q, CFG.robot, CFG.tool), compute_uv=False)
        return r.q, (r.q, r.residual, sv[-1])

    q0 = jnp.asarray(CFG.robot.q_seed)
    return jax.lax.scan(step, q0, ys)[1]


@pytest.mark.parametrize("frame_name", ["identity", "rotated"])
def test_branch_stays_regular_along_path(frame_name):
    frame = IDENTITY if frame_name == "identity" else FRAME
    sp = S.make_bspline(0)
    ys = jnp.linspace(-0.75, 0.75, 61)
    qs, res, smin = (np.asarray(a) for a in continuation(sp, frame, ys))
    assert np.all(res < 1e-10)
    assert np.max(np.abs(np.diff(qs, axis=0))) < 0.2  # no branch jump between 2.5 cm steps
    assert np.all(np.abs(qs) <= 2 * np.pi)
    assert smin.min() > 0.2, smin.min()
    if frame_name == "identity":
        # docs/scenario.md: "smallest singular value of the pose Jacobian about 0.28"
        assert 0.2 < smin.min() < 0.4
        np.testing.assert_allclose(qs[0], np.asarray(start(sp, frame)[0][:6]), rtol=0, atol=1e-9)
