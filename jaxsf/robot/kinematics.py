"""UR10 kinematics from the standard DH table of docs/scenario.md, "Robot".

All functions are pure, unbatched and differentiable; batch with ``jax.vmap``.
Robot and tool configurations are static (hashable dataclasses); only ``q``,
``qd`` and target poses are traced.  Poses are 4x4 homogeneous matrices in
the world (= UR10 base) frame.

Frames: ``ee`` is the DH flange frame, ``task`` = ee translated by
``tool.task_offset`` along the flange z axis (same orientation), the laser
beams start at ``(beam_x[i], beam_y, beam_z)`` in task coordinates and point
along task +z.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.config import RobotConfig, ToolConfig


def dh_transform(theta, d, a, alpha):
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack([
        jnp.stack([ct, -st * ca, st * sa, a * ct]),
        jnp.stack([st, ct * ca, -ct * sa, a * st]),
        jnp.stack([zero, sa * one, ca * one, d * one]),
        jnp.stack([zero, zero, zero, one]),
    ])


def small_matmul(a, b):
    """a @ b for tiny matrices as a broadcast multiply-and-sum.

    XLA:CPU runs batched tiny dot products (what ``vmap`` makes of 4x4
    matmuls) far slower than the equivalent fused elementwise loop."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def link_poses(q, robot: RobotConfig = RobotConfig()):
    """World poses of the six DH frames, (6, 4, 4); the last is the flange (ee)."""
    T = dh_transform(q[0], robot.d[0], robot.a[0], robot.alpha[0])
    out = [T]
    for i in range(1, 6):
        T = small_matmul(T, dh_transform(q[i], robot.d[i], robot.a[i], robot.alpha[i]))
        out.append(T)
    return jnp.stack(out)


def ee_pose(q, robot: RobotConfig = RobotConfig()):
    """World pose (4, 4) of the UR10 flange frame."""
    return link_poses(q, robot)[-1]


def task_offset_transform(tool: ToolConfig = ToolConfig()):
    return jnp.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, tool.task_offset], [0, 0, 0, 1.0]])


def task_pose(q, robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """World pose (4, 4) of the task frame: ee translated along its z axis."""
    T = ee_pose(q, robot)
    # Translation along the flange z axis (cheaper than a 4x4 product).
    return T.at[:3, 3].add(tool.task_offset * T[:3, 2])


def joint_axes(q, robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """Task pose and the joint axes, all in the world frame.

    Returns (T (4, 4), z (6, 3), o (6, 3)): T the task pose (as
    :func:`task_pose`), z_j the unit axis and o_j a point of revolute joint j
    (the z axis and origin of DH frame j - 1; frame 0 is the base).
    Joint j turns everything after it about the line (o_j, z_j), which is
    what :func:`point_derivatives` and :func:`direction_derivatives` use.
    """
    Ts = link_poses(q, robot)
    T = Ts[-1].at[:3, 3].add(tool.task_offset * Ts[-1][:3, 2])
    prev = jnp.concatenate([jnp.eye(4)[None], Ts[:-1]], axis=0)  # frames 0..5
    return T, prev[:, :3, 2], prev[:, :3, 3]


N_JOINTS = 6  # the UR10's revolute joints: q, qd and the input u each have this many entries

# Index grids that sort a pair / triple of joint indices (static).
_IJ = np.indices((6, 6))
_LO2, _HI2 = _IJ.min(axis=0), _IJ.max(axis=0)
_IJK = np.sort(np.indices((6, 6, 6)), axis=0)


def _sym2(M):
    """M[min(i, j), max(i, j)] for M (6, 6, ...): the upper triangle mirrored."""
    return M[_LO2, _HI2]


def direction_derivatives(z, r):
    """First and second q-derivatives of a unit vector r (3,) fixed in the last link.

    Joint j rotates r about z_j, so dr/dq_j = z_j x r, and since every joint
    axis z_b (b >= a) is itself turned by joint a,
        d^2 r / dq_a dq_b = z_a x (z_b x r)        (a <= b).
    Args: z (6, 3) joint axes (:func:`joint_axes`).  Returns D1 (6, 3) with
    D1[j] = dr/dq_j and D2 (6, 6, 3), symmetric in its first two axes.
    """
    D1 = jnp.cross(z, r[None, :])
    D2 = jnp.cross(z[:, None, :], D1[None, :, :])  # valid for a <= b
    return D1, _sym2(D2)


def point_derivatives(z, w, order: int = 3):
    """q-derivatives up to ``order`` (2 or 3) of a point P fixed in the last link.

    With w_j = P - o_j (o_j on joint axis j), dP/dq_j = z_j x w_j, and every
    further derivative by joint a rotates the previous vector (all its parts
    sit after joint a when a is the smallest index), so for sorted indices
        d^2 P / dq_a dq_b        = z_a x (z_b x w_b)              (a <= b),
        d^3 P / dq_a dq_b dq_c   = z_a x (z_b x (z_c x w_c))      (a <= b <= c).
    Args: z (6, 3) joint axes, w (6, 3) P - o_j.  Returns D1 (6, 3), D2
    (6, 6, 3), and for order 3 also L2 (6, 6, 3): z_a x (z_b x w_b) for all
    (a, b) unsymmetrised, from which :func:`third_derivative_contracted`
    forms D3 contracted with a vector.
    """
    D1 = jnp.cross(z, w)
    L2 = jnp.cross(z[:, None, :], D1[None, :, :])
    if order == 2:
        return D1, _sym2(L2)
    return D1, _sym2(L2), L2


def third_derivative_contracted(z, L2, g, qd):
    """sum_j qd_j g . d^3 P / dq_i dq_j dq_k, (6, 6), from L2 of
    :func:`point_derivatives`; g (3,), qd (6,).

    Uses g . (z_a x X) = (g x z_a) . X, so the (6, 6, 6) tensor of scalars
    M[a, b, c] = (g x z_a) . L2[b, c] is formed without the (6, 6, 6, 3) one,
    then read at the sorted index triple.
    """
    gz = jnp.cross(g[None, :], z)  # (6, 3)
    M = jnp.sum(gz[:, None, None, :] * L2[None, :, :, :], axis=-1)  # (6, 6, 6), valid for a <= b <= c
    D3g = M[_IJK[0], _IJK[1], _IJK[2]]
    return jnp.sum(D3g * qd[None, :, None], axis=1)


def beam_origins_task(tool: ToolConfig = ToolConfig()):
    """Beam origins in task coordinates, (n_beams, 3)."""
    xs = jnp.asarray(tool.beam_x)
    return jnp.stack([xs, jnp.full_like(xs, tool.beam_y), jnp.full_like(xs, tool.beam_z)], axis=-1)


def laser_pose(q, robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """World pose (4, 4) of the laser frame: origin at the centre of the beam
    line (0, beam_y, beam_z) in task coordinates, axes those of the task frame."""
    off = jnp.eye(4).at[1, 3].set(tool.beam_y).at[2, 3].set(tool.beam_z)
    return task_pose(q, robot, tool) @ off


def laser_beams(q, robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """World beam origins (n_beams, 3) and the common unit direction (3,) (task +z)."""
    T = task_pose(q, robot, tool)
    o = beam_origins_task(tool) @ T[:3, :3].T + T[:3, 3]
    return o, T[:3, 2]


def task_position(q, robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    return task_pose(q, robot, tool)[:3, 3]


def task_velocity(q, qd, robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """Linear velocity (3,) of the task-frame origin in the world, J_p(q) qd [m/s]."""
    return jax.jvp(lambda qq: task_position(qq, robot, tool), (q,), (qd,))[1]


def pose_jacobian(q, robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """Geometric Jacobian (6, 6) of the task frame in the world:
    rows 0-2 linear velocity of the origin, rows 3-5 angular velocity, so that
    (v, omega) = J(q) qd.  Computed by forward-mode AD of the pose: the angular
    part is vee(dR/dq_i R^T)."""
    T = task_pose(q, robot, tool)
    dT = jax.jacfwd(lambda qq: task_pose(qq, robot, tool))(q)  # (4, 4, 6)
    Jv = dT[:3, 3, :]
    W = jnp.einsum("ijk,lj->ilk", dT[:3, :3, :], T[:3, :3])  # dR R^T per joint, (3, 3, 6)
    Jw = jnp.stack([W[2, 1], W[0, 2], W[1, 0]])
    return jnp.concatenate([Jv, Jw], axis=0)


def rotation_error(R, R_target):
    """Orientation error vector (3,) with R_target = R exp([e]x) to first order:
    vee of the skew part of R^T R_target, expressed in the world frame."""
    E = R.T @ R_target
    v = 0.5 * jnp.stack([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    return R @ v


class IKResult(NamedTuple):
    q: jnp.ndarray  # (6,)
    residual: jnp.ndarray  # () max-norm of the pose error
    iterations: jnp.ndarray


def inverse_kinematics(T_target, q_seed, robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig(),
                       iters: int = 60, damping: float = 1e-10) -> IKResult:
    """Task-frame inverse kinematics by damped Gauss-Newton from ``q_seed``.

    Fixed iteration count (``lax.fori_loop``), so it jits and vmaps; the
    result stays on the seed's branch.  Returns the joint angles and the
    max-norm pose residual (position [m] and rotation-error components).
    """

    def err(q):
        T = task_pose(q, robot, tool)
        return jnp.concatenate([T_target[:3, 3] - T[:3, 3], rotation_error(T[:3, :3], T_target[:3, :3])])

    def body(_, q):
        e = err(q)
        J = pose_jacobian(q, robot, tool)
        dq = jnp.linalg.solve(J.T @ J + damping * jnp.eye(6), J.T @ e)
        # Limit the step so a far seed does not jump branches.
        scale = jnp.minimum(1.0, 0.5 / (jnp.max(jnp.abs(dq)) + 1e-300))
        return q + scale * dq

    q = jax.lax.fori_loop(0, iters, body, jnp.asarray(q_seed, dtype=jnp.float64))
    return IKResult(q, jnp.max(jnp.abs(err(q))), jnp.asarray(iters))
