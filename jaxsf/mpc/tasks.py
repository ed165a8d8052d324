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
model of :mod:`jaxsf.surface.models` (static ``kind``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxsf.config import ExperimentConfig, RobotConfig, TaskConfig, ToolConfig
from jaxsf.robot import kinematics
from jaxsf.surface import models
from jaxsf.surface.spline import BSpline, SurfaceFrame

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
    """Start state x0 (12,) at rest on the target pose (docs/scenario.md, "Closed loop"),
    by IK from the seed configuration, and the IK residual."""
    T = target_pose(spline, frame, jnp.asarray(cfg.sim.start_xy))
    res = kinematics.inverse_kinematics(T, jnp.asarray(cfg.robot.q_seed), cfg.robot, cfg.tool)
    return jnp.concatenate([res.q, jnp.zeros(6)]), res.residual


def _mv(A, v):
    """A @ v for tiny A (..., m, n), v (n,), as multiply-and-sum (see kinematics.small_matmul)."""
    return jnp.sum(A * v, axis=-1)


def _outer_sum(a, b):
    """a b^T + b a^T for a, b (6, 3) (rows: per-joint vectors), (6, 6)."""
    ab = jnp.sum(a[:, None, :] * b[None, :, :], axis=-1)
    return ab + ab.T


def task_derivatives(x, wm, kind: str, surf_params, frame: SurfaceFrame, task: TaskParams,
                     robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig(),
                     curvature: bool = True):
    """e(x) (5,), de/dx (5, 12) and, with ``curvature``, the residual curvature
    S = sum_i we_i Hess_x e_i (12, 12) with we = wm * e(x), by the chain rule
    through the joint-axis derivatives of the kinematics (one forward
    kinematics, no nested AD over it).

    Equal (to rounding) to ``jax.jacfwd(task_errors)`` and the Hessian of
    sum_i we_i e_i with we held fixed (tests/test_task_derivatives.py), at a
    fraction of the cost of nested AD through the kinematics.

    Everything is in the surface frame: p the task origin, r_y, r_z its axes,
    v = J_p(q) qd, and with y = (p, r_y, r_z, v) the errors are a function
    phi(y) of few terms (module docstring).  Then
        de/dq   = dphi/dy . dy/dq,
        Hess_q  = sum_k dphi/dy_k Hess_q y_k + (dy/dq)^T Hess_y phi (dy/dq),
    where the q-derivatives of p, r_y, r_z (and of v, which needs the third
    derivative of p) come from :mod:`jaxsf.robot.kinematics` (``point_derivatives``,
    ``direction_derivatives``), and Hess_y phi has only the blocks
    (p_xy, p_xy) (surface curvature, through s and the normal), (p_xy, r_z)
    (normal gradient) and (r_y, v) (the product in e_5).  The qd-qd block is
    zero (e_5 is linear in qd) and the q-qd block is
    d/dq_i (we_5 r_y . dp/dq_j).
    """
    q, qd = x[:6], x[6:]
    T, z_w, o_w = kinematics.joint_axes(q, robot, tool)
    Rf = frame.R
    z = z_w @ Rf  # rows Rf^T z_j: surface-frame axes
    w = (T[:3, 3][None, :] - o_w) @ Rf  # p - o_j in the surface frame
    p = frame.to_surface_point(T[:3, 3])
    R = Rf.T @ T[:3, :3]
    ry, rz = R[:, 1], R[:, 2]
    if curvature:
        Jp, D2p, L2 = kinematics.point_derivatives(z, w, order=3)
    else:
        Jp, D2p = kinematics.point_derivatives(z, w, order=2)
    Jry, D2ry = kinematics.direction_derivatives(z, ry)
    Jrz, D2rz = kinematics.direction_derivatives(z, rz)
    v = jnp.sum(qd[:, None] * Jp, axis=0)
    Jv = jnp.sum(qd[None, :, None] * D2p, axis=1)  # (6, 3): dv/dq_i

    # Surface: height, normal n = (g, -1)/rho and dn/dg (3, 2).
    s, g, Hs, Ts = models.height_jet(kind, surf_params, p[0], p[1])
    rho = jnp.sqrt(1.0 + g @ g)
    n = jnp.concatenate([g, -jnp.ones(1)]) / rho
    dn_dg = jnp.concatenate([jnp.eye(2) / rho - jnp.outer(g, g) / rho ** 3, g[None, :] / rho ** 3], axis=0)
    Dn = jnp.sum(dn_dg[:, :, None] * Hs[None, :, :], axis=1)  # (3, 2): dn/dp_xy

    e = jnp.stack([s - p[2], n @ rz - 1.0, ry[0], p[0] - task.x_ref, ry @ v - task.v_ref])
    Jxy = Jp[:, :2]
    dn = jnp.sum(Jxy[:, None, :] * Dn[None, :, :], axis=-1)  # (6, 3): dn/dq_j
    de_dq = jnp.stack([
        _mv(Jxy, g) - Jp[:, 2],
        _mv(dn, rz) + _mv(Jrz, n),
        Jry[:, 0],
        Jp[:, 0],
        _mv(Jry, v) + _mv(Jv, ry),
    ])
    de5_dqd = _mv(Jp, ry)
    J = jnp.concatenate([de_dq, jnp.zeros((5, 6)).at[4].set(de5_dqd)], axis=1)
    if not curvature:
        return e, J, None

    we = wm * e
    # Hess_{p_xy} of n . r_z (r_z fixed): H_s h_gg H_s + sum_m h_g[m] T[m], with
    # h(g) = (g . r - r_z[2]) / rho, r = r_z[:2].
    r2 = rz[:2]
    a = g @ r2 - rz[2]
    h_g = r2 / rho - a * g / rho ** 3
    rg = jnp.outer(r2, g)
    h_gg = -(rg + rg.T) / rho ** 3 - a * jnp.eye(2) / rho ** 3 + 3.0 * a * jnp.outer(g, g) / rho ** 5
    Hn = Hs @ h_gg @ Hs + jnp.sum(h_g[:, None, None] * Ts, axis=0)
    Hxy = we[0] * Hs + we[1] * Hn  # Hess_{p_xy, p_xy} phi
    # First-order coefficients dphi/dy.
    gn = Dn.T @ rz  # d(n . r_z)/dp_xy
    gp = jnp.stack([we[0] * g[0] + we[1] * gn[0] + we[3], we[0] * g[1] + we[1] * gn[1], -we[0]])
    gry = we[4] * v + jnp.zeros(3).at[0].set(we[2])
    grz = we[1] * n
    gv = we[4] * ry
    JxyH = jnp.sum(Jxy[:, :, None] * Hxy[None, :, :], axis=1)  # (6, 2)
    Hqq = (_mv(D2p, gp) + _mv(D2ry, gry) + _mv(D2rz, grz)
           + kinematics.third_derivative_contracted(z, L2, gv, qd)
           + jnp.sum(JxyH[:, None, :] * Jxy[None, :, :], axis=-1)
           + we[1] * _outer_sum(dn, Jrz) + we[4] * _outer_sum(Jry, Jv))
    C = we[4] * (jnp.sum(Jry[:, None, :] * Jp[None, :, :], axis=-1) + _mv(D2p, ry))  # C[i, j] = d/dq_i (we_5 de5/dqd_j)
    S = jnp.block([[0.5 * (Hqq + Hqq.T), C], [C.T, jnp.zeros((6, 6))]])
    return e, J, S
