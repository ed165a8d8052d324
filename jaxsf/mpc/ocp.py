"""The MPC's optimal control problem (eq. 19), as data and pure functions.

    minimise   sum_{k=0}^{N-1} dt [ e(x_{k+1})^T W e(x_{k+1}) + lambda u_k^T u_k ]
    subject to x_0 = measured state,  x_{k+1} = A x_k + B u_k,
               q_min <= q_k <= q_max, |qd_k| <= qd_max (k = 1..N),
               |u_k| <= u_max (k = 0..N-1).

Joint-space double integrator (eq. 7), exact zero-order hold:
q+ = q + dt qd + dt^2/2 u, qd+ = qd + dt u.  The dynamics are linear and
time-invariant and decoupled per joint, so rollouts are two cumulative sums.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf.config import RobotConfig, ToolConfig
from jaxsf.mpc import tasks
from jaxsf.robot.kinematics import N_JOINTS
from jaxsf.surface.spline import SurfaceFrame

NX, NU = 2 * N_JOINTS, N_JOINTS  # state (q, qd), input qddot_ref


class OCPData(NamedTuple):
    """Traced data of one OCP instance.

    x0: (12,) measured state.  surf: surface-model parameter pytree (the
    estimate, or the ground-truth BSpline).  frame: surface frame.
    task: :class:`jaxsf.mpc.tasks.TaskParams` (weights, lambda, references).
    mask: (N,) 1.0 for the stages of the actual horizon, 0.0 for padding
      stages (a horizon n <= N is solved as an N-stage problem whose stages
      k >= n carry no cost and no bounds; their inputs stay exactly zero, so
      the first n stages solve the n-stage OCP).
    """

    x0: jnp.ndarray
    surf: object
    frame: SurfaceFrame
    task: tasks.TaskParams
    mask: jnp.ndarray


def make_data(x0, surf, frame: SurfaceFrame, task: tasks.TaskParams, padded_horizon: int,
              horizon=None) -> OCPData:
    """OCPData with a mask for ``horizon`` active stages out of ``padded_horizon``
    (``horizon`` may be traced; None means all)."""
    k = jnp.arange(padded_horizon)
    mask = jnp.ones(padded_horizon) if horizon is None else (k < horizon).astype(jnp.float64)
    return OCPData(jnp.asarray(x0), surf, frame, task, mask)


class OCPStatic(NamedTuple):
    """Static structure of the OCP (hashable)."""

    kind: str
    horizon: int
    dt: float
    robot: RobotConfig
    tool: ToolConfig


def dynamics_matrices(dt: float):
    """A (12, 12), B (12, 6) of the exact ZOH double integrator (eq. 7)."""
    I = jnp.eye(NU)
    Z = jnp.zeros((NU, NU))
    A = jnp.block([[I, dt * I], [Z, I]])
    B = jnp.concatenate([0.5 * dt * dt * I, dt * I], axis=0)
    return A, B


def rollout(x0, U, dt: float):
    """States x_1..x_N (N, 12) from x_0 (12,) and inputs U (N, 6).

    Closed form by cumulative sums (parallel in time):
    qd_{k+1} = qd_0 + dt sum_{j<=k} u_j,
    q_{k+1} = q_0 + dt sum_{j<=k} qd_j + dt^2/2 sum_{j<=k} u_j.
    """
    q0, qd0 = x0[:NU], x0[NU:]
    qd_next = qd0 + dt * jnp.cumsum(U, axis=0)
    qd_all = jnp.concatenate([qd0[None], qd_next[:-1]], axis=0)  # qd_0..qd_{N-1}
    q_next = q0 + dt * jnp.cumsum(qd_all, axis=0) + 0.5 * dt * dt * jnp.cumsum(U, axis=0)
    return jnp.concatenate([q_next, qd_next], axis=1)


def bounds(robot: RobotConfig):
    """Box bounds of a state (12,) and an input (6,): (x_lo, x_hi, u_lo, u_hi)."""
    x_lo = jnp.concatenate([jnp.full(NU, robot.q_min), jnp.full(NU, -robot.qd_max)])
    x_hi = jnp.concatenate([jnp.full(NU, robot.q_max), jnp.full(NU, robot.qd_max)])
    return x_lo, x_hi, jnp.full(NU, -robot.u_max), jnp.full(NU, robot.u_max)


def stage_errors(st: OCPStatic, data: OCPData, X):
    """Task errors e(x_k) for every row of X (N, 12) -> (N, 5)."""
    f = lambda x: tasks.task_errors(x, st.kind, data.surf, data.frame, data.task, st.robot, st.tool)  # noqa: E731
    return jax.vmap(f)(X)


def stage_errors_and_jacobians(st: OCPStatic, data: OCPData, X):
    """e(x_k) (N, 5) and de/dx (N, 5, 12) for every row of X."""
    E, J, _ = stage_derivatives(st, data, X, curvature=False)
    return E, J


def stage_derivatives(st: OCPStatic, data: OCPData, X, curvature: bool = True):
    """e(x_k) (N, 5), de/dx (N, 5, 12) and, with ``curvature``, the residual
    curvature S_k = sum_i m_k w_i e_i Hess e_i(x_k) (N, 12, 12) (None without),
    the second-order part of the Hessian of the stage cost / 2 (zero on
    padding stages, mask m_k = 0).  Profiles label it sf_ip_derivatives
    (sims.profile_gpu), wherever the solver calls it."""
    def f(x, mk):
        return tasks.task_derivatives(x, mk * data.task.weights, st.kind, data.surf, data.frame, data.task,
                                      st.robot, st.tool, curvature=curvature)
    with jax.named_scope("sf_ip_derivatives"):
        return jax.vmap(f)(X, data.mask)


def objective(st: OCPStatic, data: OCPData, U, X=None):
    """Unscaled objective of eq. 19 for inputs U (N, 6) (X from the rollout if not given)."""
    if X is None:
        X = rollout(data.x0, U, st.dt)
    E = stage_errors(st, data, X)
    m = data.mask[:, None]
    return st.dt * (jnp.sum(m * data.task.weights * E * E) + data.task.lam * jnp.sum(m * U * U))
