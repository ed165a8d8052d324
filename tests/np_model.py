"""The scenario's task errors and stage cost in plain numpy, typed in from
docs/scenario.md independently of jaxsf (standard DH chain, the bicubic
B-spline and its gradient, the geometric Jacobian of the task origin).
Identity surface frame only."""
import math

import numpy as np

DH = [(0.1273, 0.0, math.pi / 2), (0.0, -0.612, 0.0), (0.0, -0.5723, 0.0),
      (0.163941, 0.0, math.pi / 2), (0.1157, 0.0, -math.pi / 2), (0.0922, 0.0, 0.0)]
TOOL_Z = 0.20
H, X0, Y0 = 0.2, 0.1, -1.2
WEIGHTS = np.array([25.0, 5.0, 5.0, 25.0, 1.0])
LAM = 1e-9
X_REF, V_REF = 0.7, 0.25


def coefficients(seed: int, amplitude: float = 0.05) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-amplitude, amplitude, size=(8, 13))


def basis(t):
    at = np.abs(t)
    return np.where(at < 1, 2 / 3 - t**2 + at**3 / 2, np.where(at < 2, (2 - np.minimum(at, 2)) ** 3 / 6, 0.0))


def dbasis(t):
    at = np.abs(t)
    return np.where(at < 1, -2 * t + 1.5 * t * at, np.where(at < 2, -0.5 * np.sign(t) * (2 - np.minimum(at, 2)) ** 2,
                                                            0.0))


def surface(C, x, y):
    """(s, ds/dx, ds/dy) at one point."""
    tx = (x - X0 - H * np.arange(C.shape[0])) / H
    ty = (y - Y0 - H * np.arange(C.shape[1])) / H
    bx, by, dbx, dby = basis(tx), basis(ty), dbasis(tx) / H, dbasis(ty) / H
    return bx @ C @ by, dbx @ C @ by, bx @ C @ dby


def chain(q):
    """Flange pose (4, 4) and the frames 0..5 (z axes and origins of the joints)."""
    T = np.eye(4)
    frames = [T]
    for qi, (d, a, al) in zip(q, DH):
        c, s, ca, sa = np.cos(qi), np.sin(qi), np.cos(al), np.sin(al)
        A = np.array([[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0, sa, ca, d], [0, 0, 0, 1]])
        T = T @ A
        frames.append(T)
    return T, frames


def task_errors(x, C):
    """e (5,) of state x (12,) against the surface of coefficients C."""
    q, qd = x[:6], x[6:]
    T, frames = chain(q)
    R = T[:3, :3]
    p = T[:3, 3] + TOOL_Z * R[:, 2]
    v = sum(np.cross(F[:3, 2], p - F[:3, 3]) * qd[i] for i, F in enumerate(frames[:6]))
    s, sx, sy = surface(C, p[0], p[1])
    n = np.array([sx, sy, -1.0])
    return np.array([s - p[2], n @ R[:, 2] / np.linalg.norm(n) - 1.0, R[0, 1], p[0] - X_REF, (R.T @ v)[1] - V_REF])


def stage_costs(xs, us, C, dt: float = 0.01):
    """dt [e(x_k+1)^T W e(x_k+1) + lam u_k^T u_k] per step, from the states
    after each step (n, 12) and the applied inputs (n, 6)."""
    out = []
    for x, u in zip(xs, us):
        e = task_errors(np.asarray(x), C)
        out.append(dt * (e @ (WEIGHTS * e) + LAM * u @ u))
    return np.array(out)
