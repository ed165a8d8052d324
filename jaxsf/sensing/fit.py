"""The fits of eq. 6 on a buffer of laser points (docs/scenario.md, "Estimator").

A local model s_theta is fitted to the L points of a :class:`Buffer`
(surface-frame coordinates [m]) by

    min_theta  sum_j w_j (s_theta(x_j, y_j) - z_j)^2 + mu ||theta_reg||^2      (eq. 6)

with w_j = 1 for a valid point and 0 otherwise.  ``theta_reg`` is every
parameter for the quadratic (eq. 2) and only the weights ``a`` for the RBFN
(eqs. 3-4).  :mod:`jaxsf.sensing.estimator` rolls the buffer and calls these
fits every control step.

Quadratic: exact solve of the regularised linear least-squares problem by a
Householder QR of the stacked system [sqrt(w) Phi, sqrt(w) z; sqrt(mu) I, 0].
The coordinates are absolute (x ~ 0.7 m, y ~ -0.75 m) over a patch of about
10 cm x 5 cm, so the regressors 1, x, y, x^2, xy, y^2 are nearly collinear;
cond([sqrt(w) Phi; sqrt(mu) I]) is up to ~1e4, the normal equations would
square that (~1e8, i.e. ~1e-8 relative error), QR keeps it (~1e-12).

RBFN: projected Levenberg-Marquardt (see :func:`rbfn_fit`) with box bounds

* eps_i in [cfg.eps_min, cfg.eps_max] (default [1, 50] 1/m: Gaussians from
  about 1 m wide, nearly a plane over the buffer, down to 2 cm, comparable
  with the 2.5 cm beam spacing; narrower ones would only fit noise);
* c_i in the axis-aligned box of the valid buffer points' xy grown by
  ``cfg.centre_margin`` (default 0.15 m, more than the 12.5 cm that the MPC
  extrapolates ahead, so a Gaussian may sit ahead of the data);
* a unbounded.

The warm start is projected onto the current bounds before the iterations,
since the buffer box moves with the robot.

Round-off sensitivity and ``cfg.lm_scale_floor``: the LM damping is
lam * diag(J^T J) floored at ``lm_scale_floor * max diag(J^T J)``.  With the
default floor (1e-12) a Gaussian whose weight a_i is small has nearly zero
eps_i and c_i columns and so nearly zero damping in them: the scaled step
moves its shape by O(1) on a gradient of round-off size.  The 10 trials never
converge on this rank-deficient problem (cond(J^T J) > 1e20, hundreds of
trials to the tolerance), each step starts from the last one, and the closed
loop feeds the estimate back into the data, so a 1e-9 rad change of the
start pose can change the run's J_follow by a factor of several (the
scenario's "Sensitivity of a run to round-off").  A floor of 1e-3 damps the
weak directions by at least 1e-3 of the strongest one, so round-off moves a
single 10-trial fit far less and replicas of a closed-loop run agree better.
It mitigates, it does not remove: the warm-started chain still amplifies.
The floor changes the path of the iterations, not the minimiser of eq. 6.
"""
from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve, solve_triangular

from jaxsf.config import EstimatorConfig
from jaxsf.sensing.laser import Scan
from jaxsf.surface import models
from jaxsf.surface.models import QuadraticParams, RBFNParams


class EstimatorStatus(enum.IntEnum):
    """Outcome of a fit or an estimator update (``FitResult.status``,
    ``EstimatorState.status``).

    Under jit a status is a () int32 array holding a member's value;
    ``EstimatorStatus(int(s))`` is the member.  ``label`` is the member's
    short name in records and tables; ``message`` says what happened.  A fit
    reports OK or MAX_ITER; the estimator update adds the others.
    """

    OK = 0, "ok", "fitted and converged (quadratic: always, the solve is exact)"
    MAX_ITER = 1, "max_iter", "RBFN: iteration cap hit before the convergence test; estimate improved, usable"
    EMPTY_SCAN = 2, "empty_scan", "no valid point in the scan: previous estimate and buffer kept"
    NONFINITE = 3, "nonfinite", "the fit came out non-finite: previous estimate kept"
    GROUND_TRUTH = 4, "ground_truth", "ground-truth model: no estimation, params passed through"

    def __new__(cls, value: int, label: str, message: str):
        member = int.__new__(cls, value)
        member._value_ = value
        member.label = label
        member.message = message
        return member



# Levenberg-Marquardt constants (not configuration: they change the path to
# the minimiser, not the minimiser).
LM_LAMBDA0 = 1e-3  # initial damping, relative to diag(J^T J); reset every control step
LM_LAMBDA_MAX = 1e16  # damping beyond which no decrease is representable: converged
RBF_DEAD_TOL = 1e-6  # a Gaussian below this everywhere on the buffer is re-seeded
RBF_DUP_TOL = 1e-6  # two Gaussians this close (eps relative, centre in m) are one
LM_GTOL = 1e-10  # scaled projected-gradient tolerance, relative to 1 + |theta_k|


class Buffer(NamedTuple):
    """Rolling buffer of laser points, newest LAST.

    points: (L, 3) surface-frame coordinates [m]; zero where not valid.
    valid: (L,) bool; False for a missing hit or a non-finite coordinate.
    """

    points: jnp.ndarray
    valid: jnp.ndarray


class FitResult(NamedTuple):
    """One fit of eq. 6.

    params: QuadraticParams or RBFNParams.
    status: () int32, :attr:`EstimatorStatus.OK` or :attr:`EstimatorStatus.MAX_ITER`.
    iterations: () int32, RBFN: LM trials, accepted or not; quadratic: 1.
    cost: () the eq. 6 objective at ``params`` (sum of squares, no factor 1/2) [m^2].
    """

    params: object
    status: jnp.ndarray
    iterations: jnp.ndarray
    cost: jnp.ndarray


# ---------------------------------------------------------------- points

def clean_points(points, valid):
    """Zero the invalid rows: returns (points (n, 3), valid (n,)) with valid
    False wherever the mask was False or a coordinate is non-finite."""
    ok = jnp.asarray(valid, bool) & jnp.all(jnp.isfinite(points), axis=-1)
    return jnp.where(ok[:, None], points, 0.0), ok


def centre_box(buffer: Buffer, margin: float):
    """Bounds (lo (2,), hi (2,)) [m] on the RBF centres: the xy box of the
    valid buffer points grown by ``margin``; [-margin, margin]^2 if none."""
    pts, ok = clean_points(buffer.points, buffer.valid)
    xy = pts[:, :2]
    lo = jnp.min(jnp.where(ok[:, None], xy, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(ok[:, None], xy, -jnp.inf), axis=0)
    some = jnp.any(ok)
    return jnp.where(some, lo, 0.0) - margin, jnp.where(some, hi, 0.0) + margin


# ---------------------------------------------------------------- quadratic (eq. 2)

def quadratic_system(buffer: Buffer, mu: float):
    """Stacked least-squares system (A (L+6, 6), b (L+6,)) of eq. 6 for the
    quadratic: rows sqrt(w_j) phi(x_j, y_j)^T | sqrt(w_j) z_j, then
    sqrt(mu) I | 0.  theta minimises ||A theta - b||^2."""
    pts, ok = clean_points(buffer.points, buffer.valid)
    sw = ok.astype(pts.dtype)  # sqrt(w) = w for 0/1 weights
    phi = jax.vmap(models.quadratic_features)(pts[:, 0], pts[:, 1])
    A = jnp.concatenate([sw[:, None] * phi, jnp.sqrt(mu) * jnp.eye(6, dtype=pts.dtype)])
    b = jnp.concatenate([sw * pts[:, 2], jnp.zeros(6, pts.dtype)])
    return A, b


def quadratic_fit(buffer: Buffer, mu: float) -> FitResult:
    """Exact minimiser of eq. 6 for the quadratic (all 6 parameters
    regularised by ``mu``).  One QR of [A | b]: its R factor holds R_A, Q^T b
    and, in the corner, the residual norm, so theta = R_A^{-1} (Q^T b) and the
    cost needs no second pass.  mu = 0 with a rank-deficient buffer gives a
    non-finite theta, reported as EstimatorStatus.NONFINITE by the estimator."""
    A, b = quadratic_system(buffer, mu)
    R = jnp.linalg.qr(jnp.concatenate([A, b[:, None]], axis=1), mode="r")
    theta = solve_triangular(R[:6, :6], R[:6, 6], lower=False)
    return FitResult(QuadraticParams(theta), jnp.int32(EstimatorStatus.OK), jnp.int32(1), R[6, 6] ** 2)


def quadratic_cost(params: QuadraticParams, buffer: Buffer, mu: float):
    """eq. 6 objective for the quadratic, sum_j w_j e_j^2 + mu ||theta||^2 [m^2]."""
    A, b = quadratic_system(buffer, 0.0)
    e = A @ params.theta - b
    return e @ e + mu * params.theta @ params.theta


# ---------------------------------------------------------------- RBFN (eqs. 3-4)

def rbfn_pack(p: RBFNParams):
    """theta (4n,) = [a, eps, c_x, c_y]."""
    return jnp.concatenate([p.a, p.eps, p.c[:, 0], p.c[:, 1]])


def rbfn_unpack(theta, n: int) -> RBFNParams:
    return RBFNParams(theta[:n], theta[n:2 * n], jnp.stack([theta[2 * n:3 * n], theta[3 * n:]], axis=1))


def rbfn_bounds(buffer: Buffer, cfg: EstimatorConfig):
    """Box (lo (4n,), hi (4n,)) on theta = [a, eps, c_x, c_y]; a unbounded."""
    n = cfg.n_rbf
    clo, chi = centre_box(buffer, cfg.centre_margin)
    full = lambda v: jnp.full((n,), v, dtype=jnp.float64)  # noqa: E731
    lo = jnp.concatenate([full(-jnp.inf), full(cfg.eps_min), full(clo[0]), full(clo[1])])
    hi = jnp.concatenate([full(jnp.inf), full(cfg.eps_max), full(chi[0]), full(chi[1])])
    return lo, hi


def rbfn_residual_jacobian(theta, buffer: Buffer, mu: float, n: int):
    """Residual r (L + n,) of eq. 6 and its closed-form Jacobian (L + n, 4n).

    r = [sqrt(w_j) (sum_i a_i g_ij - z_j)  for the L points;  sqrt(mu) a],
    g_ij = exp(-eps_i^2 d_ij^2), d_ij^2 = |xy_j - c_i|^2, so the cost is r^T r.
    Derivatives: dg/da = g, d/deps_i = -2 eps_i d^2 a_i g, d/dc_i = 2 eps_i^2
    (xy_j - c_i) a_i g.
    """
    pts, ok = clean_points(buffer.points, buffer.valid)
    sw = ok.astype(pts.dtype)
    a, eps, cx, cy = theta[:n], theta[n:2 * n], theta[2 * n:3 * n], theta[3 * n:]
    dx = pts[:, 0:1] - cx
    dy = pts[:, 1:2] - cy
    d2 = dx * dx + dy * dy
    e2 = eps * eps
    G = sw[:, None] * jnp.exp(-e2 * d2)  # (L, n), weight folded in
    aG = G * a
    r = jnp.concatenate([G @ a - sw * pts[:, 2], jnp.sqrt(mu) * a])
    Jd = jnp.concatenate([G, (-2.0 * eps) * d2 * aG, (2.0 * e2) * dx * aG, (2.0 * e2) * dy * aG], axis=1)
    Jr = jnp.concatenate([jnp.sqrt(mu) * jnp.eye(n, dtype=pts.dtype), jnp.zeros((n, 3 * n), pts.dtype)], axis=1)
    return r, jnp.concatenate([Jd, Jr])


def rbfn_cost(params: RBFNParams, buffer: Buffer, mu: float):
    """eq. 6 objective sum_j w_j (s(x_j, y_j) - z_j)^2 + mu ||a||^2 [m^2]."""
    pts, ok = clean_points(buffer.points, buffer.valid)
    f = jax.vmap(lambda x, y: models.rbfn_height(params, x, y))(pts[:, 0], pts[:, 1])
    e = jnp.where(ok, f - pts[:, 2], 0.0)
    return e @ e + mu * params.a @ params.a


class _LM(NamedTuple):
    theta: jnp.ndarray  # (4n,)
    cost: jnp.ndarray  # () r^T r
    grad: jnp.ndarray  # (4n,) J^T r (half the cost gradient)
    hess: jnp.ndarray  # (4n, 4n) J^T J
    lam: jnp.ndarray  # () damping
    nu: jnp.ndarray  # () damping growth factor (Nielsen)
    k: jnp.ndarray  # () iterations done
    done: jnp.ndarray  # () bool


def _lm_setup(params: RBFNParams, buffer: Buffer, cfg: EstimatorConfig, mu=None):
    n = cfg.n_rbf
    mu = cfg.mu_rbf if mu is None else mu
    lo, hi = rbfn_bounds(buffer, cfg)
    theta = jnp.clip(rbfn_pack(params), lo, hi)  # warm start projected onto the moved box

    def evaluate(th):
        r, J = rbfn_residual_jacobian(th, buffer, mu, n)
        return r @ r, J.T @ r, J.T @ J

    c, g, H = evaluate(theta)
    st = _LM(theta, c, g, H, jnp.asarray(LM_LAMBDA0), jnp.asarray(2.0), jnp.int32(0), jnp.asarray(False))
    return st._replace(done=_converged(st, lo, hi)), evaluate, lo, hi


def _scale(H, floor: float = 1e-12):
    # Marquardt scaling diag(J^T J) makes the damping invariant to the units
    # of a [m], eps [1/m] and c [m]; the floor covers columns that vanish
    # (a_i = 0 makes the eps_i and c_i columns zero).  See
    # EstimatorConfig.lm_scale_floor for why a larger floor is an option.
    d = jnp.diagonal(H)
    return jnp.maximum(d, floor * jnp.max(d) + 1e-300)


def _converged(st: _LM, lo, hi):
    """Scaled projected gradient ||P(theta - D^-1 g) - theta|| small, or the
    damping has grown past any representable decrease."""
    pg = st.theta - jnp.clip(st.theta - st.grad / _scale(st.hess), lo, hi)
    small = jnp.all(jnp.abs(pg) <= LM_GTOL * (1.0 + jnp.abs(st.theta)))
    return small | (st.lam > LM_LAMBDA_MAX)


def _lm_iteration(st: _LM, evaluate, lo, hi, floor: float = 1e-12) -> _LM:
    """One projected LM trial.  Variables at a bound whose gradient points
    outward are held (the projected-Newton active set); the damped Gauss-Newton
    system on the free ones, (H_ff + lam D_ff) delta = -g_f, is solved by
    Cholesky (PD for lam > 0) and the step projected onto the box.  The trial
    is accepted only if the cost strictly decreases (NaN never is), so the
    cost is monotone non-increasing; lam follows Nielsen's rule.  Since the
    box is separable and D diagonal, lam -> inf gives a scaled projected
    gradient step, a descent direction away from a KKT point, so a rejected
    trial is always followed by a better chance.  ``floor``: the damping
    scale's floor (:func:`_scale`, ``EstimatorConfig.lm_scale_floor``)."""
    at_lo = (st.theta <= lo) & (st.grad > 0.0)
    at_hi = (st.theta >= hi) & (st.grad < 0.0)
    free = ~(at_lo | at_hi)
    D = _scale(st.hess, floor)
    M = jnp.where(free[:, None] & free[None, :], st.hess, 0.0) + jnp.diag(jnp.where(free, st.lam * D, 1.0))
    delta = cho_solve((jnp.linalg.cholesky(M), True), jnp.where(free, -st.grad, 0.0))
    theta_t = jnp.clip(st.theta + delta, lo, hi)
    s = theta_t - st.theta
    c_t, g_t, H_t = evaluate(theta_t)
    # Accept a decrease beyond rounding only: near convergence the change is
    # round-off noise, and a bare "<" would accept or reject on that noise (a
    # batched and a single run would then take different paths).
    accept = c_t < st.cost * (1.0 - 8.0 * jnp.finfo(st.cost.dtype).eps)
    pred = -(2.0 * st.grad @ s + s @ st.hess @ s)  # decrease of the Gauss-Newton model
    rho = (st.cost - c_t) / jnp.where(pred > 0.0, pred, jnp.inf)
    lam_acc = st.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
    sel = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
    new = _LM(sel(theta_t, st.theta), sel(c_t, st.cost), sel(g_t, st.grad), sel(H_t, st.hess),
              sel(lam_acc, st.lam * st.nu), sel(2.0, 2.0 * st.nu), st.k + 1, st.done)
    return new._replace(done=_converged(new, lo, hi))


def rbfn_fit(params: RBFNParams, buffer: Buffer, cfg: EstimatorConfig, max_iter: int | None = None,
             mu=None, fixed_iter: bool = False) -> FitResult:
    """Projected LM on eq. 6 for the RBFN from ``params`` (warm start), at
    most ``max_iter`` (static; default ``cfg.max_iter``) trials, stopping
    early on convergence (status OK, else MAX_ITER).  Returns the estimate
    (within the bounds of :func:`rbfn_bounds`), the trial count and the cost.

    ``mu``: optional traced regularisation weight replacing ``cfg.mu_rbf``.
    ``fixed_iter`` (static): run exactly ``max_iter`` trials in a fori_loop,
    trials after convergence frozen (same result as the default while_loop),
    so that reverse-mode differentiation goes through the iterations.
    """
    max_iter = cfg.max_iter if max_iter is None else max_iter
    st, evaluate, lo, hi = _lm_setup(params, buffer, cfg, mu)
    if fixed_iter:
        def frozen(_, s):
            new = _lm_iteration(s, evaluate, lo, hi, cfg.lm_scale_floor)
            return jax.tree.map(lambda old, nw: jnp.where(s.done, old, nw), s, new)
        st = jax.lax.fori_loop(0, max_iter, frozen, st)
    else:
        # while_loop: it stops on convergence, and costs no more per trial than
        # a fori_loop with frozen trials (an unrolled loop costs more).
        st = jax.lax.while_loop(lambda s: (s.k < max_iter) & ~s.done,
                                lambda s: _lm_iteration(s, evaluate, lo, hi, cfg.lm_scale_floor), st)
    status = jnp.where(st.done, EstimatorStatus.OK, EstimatorStatus.MAX_ITER).astype(jnp.int32)
    return FitResult(rbfn_unpack(st.theta, cfg.n_rbf), status, st.k, st.cost)


@functools.partial(jax.jit, static_argnames=("cfg", "max_iter"))
def rbfn_converge(params: RBFNParams, buffer: Buffer, cfg: EstimatorConfig, max_iter: int = 1000) -> FitResult:
    """Convergence mode (tests, reference): :func:`rbfn_fit` with a large
    static iteration cap; status OK means the convergence test was met."""
    return rbfn_fit(params, buffer, cfg, max_iter)


@functools.partial(jax.jit, static_argnames=("cfg", "n_iter"))
def rbfn_cost_history(params: RBFNParams, buffer: Buffer, cfg: EstimatorConfig, n_iter: int):
    """Costs (n_iter + 1,) after 0..n_iter LM trials of :func:`rbfn_fit`
    (trials after convergence repeat the last cost) and the final RBFNParams:
    drives the fit's own LM trial, so its monotonicity can be checked."""
    st, evaluate, lo, hi = _lm_setup(params, buffer, cfg)

    def body(s, _):
        s2 = _lm_iteration(s, evaluate, lo, hi, cfg.lm_scale_floor)
        return s2, s2.cost

    st2, costs = jax.lax.scan(body, st, None, length=n_iter)
    return jnp.concatenate([st.cost[None], costs]), rbfn_unpack(st2.theta, cfg.n_rbf)


def rbfn_initial(scan: Scan, cfg: EstimatorConfig) -> RBFNParams:
    """The scenario's initial estimate: a = 0, eps = eps_init, centres at the xy of the
    first scan's points (n_rbf of them, evenly picked if n_beams != n_rbf);
    an invalid point is replaced by the mean of the valid ones (0 if none)."""
    pts, ok = clean_points(scan.points, scan.valid)
    w = ok.astype(pts.dtype)
    mean = (w @ pts[:, :2]) / jnp.maximum(jnp.sum(w), 1.0)
    xy = jnp.where(ok[:, None], pts[:, :2], mean)
    idx = jnp.round(jnp.linspace(0, pts.shape[0] - 1, cfg.n_rbf)).astype(jnp.int32)
    n = cfg.n_rbf
    return RBFNParams(jnp.zeros(n, pts.dtype), jnp.full((n,), cfg.eps_init, pts.dtype), xy[idx])


def rbfn_reseed(params: RBFNParams, buffer: Buffer, scan: Scan, cfg: EstimatorConfig) -> RBFNParams:
    """Re-seed the Gaussians no descent method can move, before the fit:

    * dead: largest value on the valid buffer points, max_j exp(-eps_i^2
      d_ij^2), below RBF_DEAD_TOL; its derivatives vanish (numerically);
    * duplicate: the same eps and centre as a lower-indexed unit (within
      RBF_DUP_TOL relative / m); the pair then stays on the symmetric manifold
      (a saddle), since the LM step is symmetric in them.  Its weight is added
      to that twin, so the surface does not change.

    A re-seeded unit becomes the scenario's initial unit on the newest scan (a_i = 0,
    eps_init, centre at that scan's point i).  The fitted surface changes by at
    most |a_i| RBF_DEAD_TOL on the data."""
    pts, ok = clean_points(buffer.points, buffer.valid)
    d2 = (pts[:, 0:1] - params.c[:, 0]) ** 2 + (pts[:, 1:2] - params.c[:, 1]) ** 2
    reach = jnp.max(jnp.where(ok[:, None], jnp.exp(-(params.eps ** 2) * d2), 0.0), axis=0)
    n = params.a.shape[0]
    close = ((jnp.abs(params.eps[:, None] - params.eps[None, :]) <= RBF_DUP_TOL * params.eps[None, :])
             & jnp.all(jnp.abs(params.c[:, None, :] - params.c[None, :, :]) <= RBF_DUP_TOL, axis=-1)
             & (jnp.arange(n)[:, None] < jnp.arange(n)[None, :]))  # close[i, k]: k duplicates an earlier i
    dup = jnp.any(close, axis=0) & (reach >= RBF_DEAD_TOL)
    twin = jnp.argmax(close, axis=0)  # the first earlier twin of k (itself no duplicate)
    a = params.a.at[twin].add(jnp.where(dup, params.a, 0.0))
    reset = dup | (reach < RBF_DEAD_TOL)
    fresh = rbfn_initial(scan, cfg)
    return RBFNParams(jnp.where(reset, fresh.a, a), jnp.where(reset, fresh.eps, params.eps),
                      jnp.where(reset[:, None], fresh.c, params.c))

