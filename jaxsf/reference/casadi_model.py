"""The CasADi symbolic model of the MPC OCP (eq. 19): kinematics, surfaces, task errors.

This is the *independent reference* for :mod:`jaxsf.mpc.tasks`.  It does not
import the JAX kinematics, models or task code: the UR10 standard-DH forward
kinematics, the task-frame offset, the three surface models (quadratic,
RBFN, bicubic B-spline with its piecewise basis written with ``if_else``),
the surface-frame transform and the task errors e_1..e_5 are all re-derived
from ``docs/scenario.md`` in CasADi SX.  :mod:`jaxsf.reference.casadi_ocp`
builds the NLP from them.

NLP parameter vector P (:func:`param_vector`): the surface-model parameters
(layout of :func:`surface_param_vector`, :func:`n_surface_params` entries),
then ``N_COMMON`` entries: the surface frame's R (9, row-major; p_world =
R p_surface + t) and t (3), the weights (5), x_ref [m], v_ref [m/s] and lam.

States x (12,) = (q [rad], qd [rad/s]); inputs u (6,) = qdd_ref [rad/s^2].
"""
from __future__ import annotations

import math
from typing import Any, Dict, Tuple

import casadi as ca
import numpy as np

from jaxsf.config import RobotConfig, TaskConfig, ToolConfig

NX, NU, NE = 12, 6, 5
KINDS = ("quadratic", "rbfn", "ground_truth")


# ---------------------------------------------------------------------------
# Kinematics (docs/scenario.md, "Robot", standard DH), CasADi SX
# ---------------------------------------------------------------------------

def _dh_sx(theta, d, a, alpha):
    """Standard DH: Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = ca.cos(theta), ca.sin(theta)
    ca_, sa = math.cos(alpha), math.sin(alpha)
    T = ca.SX.zeros(4, 4)
    T[0, 0], T[0, 1], T[0, 2], T[0, 3] = ct, -st * ca_, st * sa, a * ct
    T[1, 0], T[1, 1], T[1, 2], T[1, 3] = st, ct * ca_, -ct * sa, a * st
    T[2, 1], T[2, 2], T[2, 3] = sa, ca_, d
    T[3, 3] = 1.0
    return T


def _task_pose_sx(q, robot: RobotConfig, tool: ToolConfig):
    """World rotation (3x3) and origin (3,) of the task frame: the flange frame
    translated by ``tool.task_offset`` along its own z axis."""
    T = ca.SX.eye(4)
    for i in range(6):
        T = ca.mtimes(T, _dh_sx(q[i], robot.d[i], robot.a[i], robot.alpha[i]))
    R = T[:3, :3]
    p = T[:3, 3] + tool.task_offset * R[:, 2]
    return R, p


# ---------------------------------------------------------------------------
# Surface models, CasADi SX
# ---------------------------------------------------------------------------

def _bspline_basis_sx(t):
    """Centred cardinal cubic B-spline, piecewise via if_else."""
    at = ca.fabs(t)
    inner = 2.0 / 3.0 - t * t + 0.5 * at ** 3
    outer = (2.0 - at) ** 3 / 6.0
    return ca.if_else(at < 1.0, inner, ca.if_else(at < 2.0, outer, 0.0))


def shape_of(kind: str, surf_params) -> Tuple[int, ...]:
    """Static shape of a model's parameters: () quadratic, (n,) rbfn, (nx, ny) B-spline."""
    if kind == "quadratic":
        theta = np.asarray(surf_params.theta if hasattr(surf_params, "theta") else surf_params)
        if theta.shape != (6,):
            raise ValueError(f"quadratic theta must have shape (6,), got {theta.shape}")
        return ()
    if kind == "rbfn":
        n = int(np.asarray(surf_params.a).shape[0])
        if np.asarray(surf_params.eps).shape != (n,) or np.asarray(surf_params.c).shape != (n, 2):
            raise ValueError("rbfn parameters must be a (n,), eps (n,), c (n, 2)")
        return (n,)
    if kind == "ground_truth":
        return tuple(int(s) for s in np.asarray(surf_params.coef).shape)
    raise ValueError(f"model kind must be one of {KINDS}, got {kind!r}")


def n_surface_params(kind: str, shape) -> int:
    """Length of a model's block of the NLP parameter vector (see :func:`surface_param_vector`)."""
    if kind == "quadratic":
        return 6
    if kind == "rbfn":
        return 4 * shape[0]
    return shape[0] * shape[1] + 3


def surface_param_vector(kind: str, surf_params) -> np.ndarray:
    """Flatten a jaxsf surface-model NamedTuple (jax or numpy arrays) into the
    NLP's parameter layout: quadratic theta (6); rbfn (a, eps, c row-major);
    ground truth (coef row-major [i * ny + j], h, x0, y0)."""
    f = lambda v: np.asarray(v, dtype=np.float64).ravel()  # noqa: E731
    shape_of(kind, surf_params)
    if kind == "quadratic":
        return f(surf_params.theta if hasattr(surf_params, "theta") else surf_params)
    if kind == "rbfn":
        return np.concatenate([f(surf_params.a), f(surf_params.eps), f(surf_params.c)])
    return np.concatenate([f(surf_params.coef), f(surf_params.h), f(surf_params.x0), f(surf_params.y0)])


def _height_sx(kind: str, shape, ps, x, y):
    """s(x, y) for parameter symbol vector ``ps`` (layout of surface_param_vector)."""
    if kind == "quadratic":
        t = ps
        return t[0] + t[1] * x + t[2] * y + t[3] * x * x + t[4] * x * y + t[5] * y * y
    if kind == "rbfn":
        n = shape[0]
        a, eps, c = ps[0:n], ps[n:2 * n], ps[2 * n:4 * n]
        s = 0
        for i in range(n):
            r2 = (x - c[2 * i]) ** 2 + (y - c[2 * i + 1]) ** 2
            s = s + a[i] * ca.exp(-(eps[i] ** 2) * r2)
        return s
    nx, ny = shape
    coef = ps[0:nx * ny]
    h, x0, y0 = ps[nx * ny], ps[nx * ny + 1], ps[nx * ny + 2]
    bx = [_bspline_basis_sx((x - x0 - i * h) / h) for i in range(nx)]
    by = [_bspline_basis_sx((y - y0 - j * h) / h) for j in range(ny)]
    s = 0
    for i in range(nx):
        row = 0
        for j in range(ny):
            row = row + coef[i * ny + j] * by[j]
        s = s + bx[i] * row
    return s


# ---------------------------------------------------------------------------
# Task errors (docs/scenario.md, "Task"), CasADi SX
# ---------------------------------------------------------------------------

# Non-surface parameter block appended after the surface parameters:
#   R (9, row-major; p_world = R p_surface + t), t (3), weights (5), x_ref, v_ref, lam
N_COMMON = 9 + 3 + 5 + 3


def split_params(P, n_surf):
    """The blocks of an NLP parameter vector ``P`` (n_surf + N_COMMON,): (surface
    params (n_surf,), R (3, 3), t (3,), weights (5,), x_ref, v_ref, lam)."""
    ps = P[0:n_surf]
    o = n_surf
    Rf = ca.reshape(P[o:o + 9], 3, 3).T  # row-major -> matrix
    tf = P[o + 9:o + 12]
    w = P[o + 12:o + 17]
    x_ref, v_ref, lam = P[o + 17], P[o + 18], P[o + 19]
    return ps, Rf, tf, w, x_ref, v_ref, lam


def task_errors_sx(x, P, kind, shape, robot, tool):
    """Task errors e_1..e_5 (5,) of docs/scenario.md, "Task", as an SX
    expression of the state ``x`` (12,) and the NLP parameter vector ``P``
    (layout of :func:`param_vector`) for the model ``kind`` of parameter
    shape ``shape`` (:func:`shape_of`)."""
    n_surf = n_surface_params(kind, shape)
    ps, Rf, tf, _, x_ref, v_ref, _ = split_params(P, n_surf)
    q, qd = x[0:6], x[6:12]
    Rw, pw = _task_pose_sx(q, robot, tool)
    p = ca.mtimes(Rf.T, pw - tf)  # task origin in the surface frame
    Rs = ca.mtimes(Rf.T, Rw)  # task axes in the surface frame
    # surface height and gradient at (p_x, p_y), derivative w.r.t. free symbols
    xs, ys = ca.SX.sym("xs"), ca.SX.sym("ys")
    pss = ca.SX.sym("ps", n_surf)
    hs = _height_sx(kind, shape, pss, xs, ys)
    gs = ca.gradient(hs, ca.vertcat(xs, ys))
    surf = ca.Function("surf", [xs, ys, pss], [hs, gs])
    s, g = surf(p[0], p[1], ps)
    n = ca.vertcat(g[0], g[1], -1.0)
    e1 = s - p[2]
    e2 = ca.dot(n, Rs[:, 2]) / ca.norm_2(n) - 1.0
    e3 = Rs[0, 1]
    e4 = p[0] - x_ref
    v_world = ca.jtimes(pw, q, qd)  # J_p(q) qd
    v_task = ca.mtimes(Rw.T, v_world)
    e5 = v_task[1] - v_ref
    return ca.vertcat(e1, e2, e3, e4, e5)


def _frame_arrays(frame):
    if frame is None:
        return np.eye(3), np.zeros(3)
    R = np.asarray(frame.R if hasattr(frame, "R") else frame[0], dtype=np.float64).reshape(3, 3)
    t = np.asarray(frame.t if hasattr(frame, "t") else frame[1], dtype=np.float64).reshape(3)
    return R, t


def _task_arrays(task, weights=None, lam=None):
    """(weights (5,), x_ref, v_ref, lam) from a TaskConfig, a jaxsf TaskParams or None."""
    if task is None:
        task = TaskConfig()
    w = np.asarray(task.weights, dtype=np.float64).reshape(5)
    x_ref, v_ref, lam0 = float(task.x_ref), float(task.v_ref), float(task.lam)
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64).reshape(5)
    if lam is not None:
        lam0 = float(lam)
    return w, x_ref, v_ref, lam0


def param_vector(kind, surf_params, frame=None, task=None, weights=None, lam=None) -> np.ndarray:
    """The full NLP parameter vector (surface params, frame, weights, x_ref, v_ref, lam)."""
    R, t = _frame_arrays(frame)
    w, x_ref, v_ref, lam0 = _task_arrays(task, weights, lam)
    return np.concatenate([surface_param_vector(kind, surf_params), R.ravel(), t, w, [x_ref, v_ref, lam0]])


_ERR_CACHE: Dict[Any, ca.Function] = {}


def _error_function(kind, shape, robot, tool) -> ca.Function:
    key = (kind, shape, robot, tool)
    if key not in _ERR_CACHE:
        x = ca.SX.sym("x", NX)
        P = ca.SX.sym("P", n_surface_params(kind, shape) + N_COMMON)
        _ERR_CACHE[key] = ca.Function("task_errors_ref", [x, P], [task_errors_sx(x, P, kind, shape, robot, tool)])
    return _ERR_CACHE[key]


def task_errors_ref(x, kind: str, surf_params, frame=None, task=None,
                    robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig()) -> np.ndarray:
    """Reference task errors e(x) (5,) or (m, 5) for a batch of states (m, 12).

    ``surf_params``: the jaxsf NamedTuple (QuadraticParams / RBFNParams /
    BSpline, jax or numpy arrays); ``frame``: SurfaceFrame or (R, t) or None
    (identity); ``task``: TaskConfig or TaskParams or None (the scenario's defaults).
    """
    shape = shape_of(kind, surf_params)
    fn = _error_function(kind, shape, robot, tool)
    P = param_vector(kind, surf_params, frame, task)
    X = np.asarray(x, dtype=np.float64)
    if X.ndim == 1:
        return np.asarray(fn(X, P)).ravel()
    fm = fn.map(X.shape[0])
    return np.asarray(fm(X.T, np.tile(P[:, None], (1, X.shape[0])))).T


# ---------------------------------------------------------------------------
# Dynamics
# ---------------------------------------------------------------------------

def dynamics_matrices(dt: float = 0.01):
    """Exact ZOH double integrator: x+ = A x + B u."""
    I = np.eye(6)
    A = np.block([[I, dt * I], [np.zeros((6, 6)), I]])
    B = np.vstack([0.5 * dt * dt * I, dt * I])
    return A, B


def rollout(x0, u, dt: float = 0.01) -> np.ndarray:
    """States (N+1, 12) of the double integrator from x0 under inputs u (N, 6)."""
    A, B = dynamics_matrices(dt)
    u = np.asarray(u, dtype=np.float64).reshape(-1, NU)
    xs = [np.asarray(x0, dtype=np.float64).reshape(NX)]
    for k in range(u.shape[0]):
        xs.append(A @ xs[-1] + B @ u[k])
    return np.stack(xs)
