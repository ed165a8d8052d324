"""Task errors e_1..e_5 (eqs. 13-18), the stage cost (eq. 20) and the start pose.

State x = (q, qd) in R^12 [rad, rad/s].  With p the task-frame origin and
r_x, r_y, r_z its axes, all in the surface frame, and n = (ds/dx, ds/dy, -1):

    e_1 = s(p_x, p_y) - p_z              surface distance        (eq. 13)
    e_2 = n^T r_z / |n| - 1              normal alignment        (eq. 14)
    e_3 = r_y[x]                         y axis in x = const     (eq. 15)
    e_4 = p_x - x_ref                    fixed x                 (eq. 16)
    e_5 = (R^T v)[y] - v_ref             speed along task y      (eqs. 17-18)

where v = J_p(q) qd is the origin's velocity and R the task rotation, so
R^T v is the velocity expressed in the task frame.  The surface s is any
model of :mod:`jaxsf.models` (static ``kind``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf import kinematics, models
from jaxsf.config import ExperimentConfig, RobotConfig, TaskConfig, ToolConfig
from jaxsf.surfaces import BSpline, SurfaceFrame

N_TASKS = 5


class TaskParams(NamedTuple):
    """Traced task parameters (tunable): weights (5,), lam (), x_ref (), v_ref ()."""

    weights: jnp.ndarray
    lam: jnp.ndarray
    x_ref: jnp.ndarray
    v_ref: jnp.ndarray


def task_params(cfg: TaskConfig = TaskConfig()) -> TaskParams:
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return TaskParams(f(cfg.weights), f(cfg.lam), f(cfg.x_ref), f(cfg.v_ref))


def task_errors(x, kind: str, surf_params, frame: SurfaceFrame, task: TaskParams,
                robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """e(x), (5,), against the surface model (``kind``, ``surf_params``)."""
    q, qd = x[:6], x[6:]
    T = kinematics.task_pose(q, robot, tool)
    p = frame.to_surface_point(T[:3, 3])
    R = frame.R.T @ T[:3, :3]
    s = models.height(kind, surf_params, p[0], p[1])
    n = models.normal(kind, surf_params, p[0], p[1])
    v_task = T[:3, :3].T @ kinematics.task_velocity(q, qd, robot, tool)
    return jnp.stack([
        s - p[2],
        n @ R[:, 2] - 1.0,
        R[0, 1],
        p[0] - task.x_ref,
        v_task[1] - task.v_ref,
    ])


def stage_cost(e, u, task: TaskParams):
    """l(x, u) = e^T W e + lam u^T u (eq. 20), without the dt factor."""
    return jnp.sum(task.weights * e * e) + task.lam * jnp.sum(u * u)


def target_pose(spline: BSpline, frame: SurfaceFrame, xy):
    """World pose (4, 4) of the start task frame: origin on the true surface at
    surface-frame ``xy``, z along the normal into the surface, y in the
    x = const plane towards +y, x = y cross z."""
    x, y = xy[0], xy[1]
    z = models.height("ground_truth", spline, x, y)
    rz = models.normal("ground_truth", spline, x, y)
    ry = jnp.cross(jnp.array([1.0, 0.0, 0.0]), rz)
    ry = ry / jnp.linalg.norm(ry)
    rx = jnp.cross(ry, rz)
    R = frame.R @ jnp.stack([rx, ry, rz], axis=1)
    p = frame.to_world_point(jnp.stack([x, y, z]))
    return jnp.eye(4).at[:3, :3].set(R).at[:3, 3].set(p)


def start_state(spline: BSpline, frame: SurfaceFrame, cfg: ExperimentConfig = ExperimentConfig()):
    """Start state x0 (12,) at rest on the target pose (SPEC "Closed loop"),
    by IK from the seed configuration, and the IK residual."""
    T = target_pose(spline, frame, jnp.asarray(cfg.sim.start_xy))
    res = kinematics.inverse_kinematics(T, jnp.asarray(cfg.robot.q_seed), cfg.robot, cfg.tool)
    return jnp.concatenate([res.q, jnp.zeros(6)]), res.residual


def task_errors_and_jacobian(x, kind: str, surf_params, frame: SurfaceFrame, task: TaskParams,
                             robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """e(x) (5,) and de/dx (5, 12), equal to ``jax.jacfwd(task_errors)`` but cheaper.

    e_1..e_4 depend on q only, and e_5 = r_y(q)^T J_p(q) qd - v_ref is linear in
    qd, so one forward-mode pass with 6 tangents (over q) suffices:
    de_5/dqd = r_y^T J_p, de_5/dq = d/dq (r_y^T J_p qd).
    """
    q, qd = x[:6], x[6:]

    def g(qq):
        T = kinematics.task_pose(qq, robot, tool)
        p = frame.to_surface_point(T[:3, 3])
        R = frame.R.T @ T[:3, :3]
        s = models.height(kind, surf_params, p[0], p[1])
        n = models.normal(kind, surf_params, p[0], p[1])
        ry_w = T[:3, 1]
        v_w = kinematics.task_velocity(qq, qd, robot, tool)
        e = jnp.stack([s - p[2], n @ R[:, 2] - 1.0, R[0, 1], p[0] - task.x_ref, ry_w @ v_w - task.v_ref])
        return (e, T[:3, 3]), (e, ry_w)

    (Je, Jp), (e, ry_w) = jax.jacfwd(g, has_aux=True)(q)
    de5_dqd = ry_w @ Jp
    J = jnp.concatenate([Je, jnp.zeros((5, 6)).at[4].set(de5_dqd)], axis=1)
    return e, J


def task_residual_curvature(x, we, kind: str, surf_params, frame: SurfaceFrame, task: TaskParams,
                            robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()):
    """S = sum_i we_i Hess_x e_i(x), (12, 12), the second-order part of the
    Hessian of sum_i w_i e_i^2 / 2 when ``we = w * e`` (held fixed).

    Uses the structure of the errors: e_1..e_4 depend on q only and e_5 is
    linear in qd, so the qd-qd block is zero, the q-q block is the Hessian of
    psi(q) = sum_i we_i e_i(q, qd) and the q-qd block is d/dq (we_5 r_y^T J_p).
    """
    q, qd = x[:6], x[6:]

    def psi(qq):
        return jnp.sum(we * task_errors(jnp.concatenate([qq, qd]), kind, surf_params, frame, task, robot, tool))

    Hqq = jax.jacfwd(jax.grad(psi))(q)

    def de5_dqd(qq):
        T = kinematics.task_pose(qq, robot, tool)
        Jp = jax.jacfwd(lambda q3: kinematics.task_position(q3, robot, tool))(qq)
        return we[4] * (T[:3, 1] @ Jp)

    C = jax.jacfwd(de5_dqd)(q)  # C[j, i] = d/dq_i (we_5 de_5/dqd_j)
    Z = jnp.zeros((6, 6))
    return jnp.block([[0.5 * (Hqq + Hqq.T), C.T], [C, Z]])
