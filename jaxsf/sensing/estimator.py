"""Online surface estimation: rolling buffer and the fits of eq. 6 (docs/scenario.md, "Estimator").

Every control step the newest laser scan is rolled into a fixed-shape buffer
of the last ``L`` points (surface-frame coordinates [m]) and a local model
s_theta is refitted by

    min_theta  sum_j w_j (s_theta(x_j, y_j) - z_j)^2 + mu ||theta_reg||^2      (eq. 6)

with w_j = 1 for a valid point and 0 otherwise.  ``theta_reg`` is every
parameter for the quadratic (eq. 2) and only the weights ``a`` for the RBFN
(eqs. 3-4).  The same API serves the three models of :mod:`jaxsf.surface.models`
(static ``kind``):

* ``estimator_init(kind, scan, cfg[, params])`` at t = 0: fills the buffer
  with the first scan repeated (docs/scenario.md), sets the initial estimate and performs
  the t = 0 update, so the MPC can use ``state.params`` straight away;
* ``estimator_step(kind, state, scan, cfg)`` at every later step.

Kind ``"mixed"`` (:class:`jaxsf.surface.models.MixedParams`, the kind as data)
runs the run's own model's update by ``lax.switch`` and writes its result
into that model's slot of the params.

Both are jitted with ``kind`` and ``cfg`` static, vmap over states and scans
(a batch of buffers), and never return NaN: invalid points (mask False or a
non-finite coordinate) carry zero weight and are zeroed in the buffer, a scan
without a valid point keeps the previous estimate *and buffer*
(``STATUS_EMPTY_SCAN``), and a fit that comes out non-finite keeps the
previous estimate (``STATUS_NONFINITE``).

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
start pose changes the run's J_follow by up to a factor of several.  A floor
of 1e-3 damps the weak directions by at least 1e-3 of the strongest one, so
1e-12 m of noise moves a single 10-trial fit by ~1e-11 instead of ~1e-8, and
replicas of a closed-loop run agree to a few % instead of tens of % (the scenario
"Sensitivity of a run to round-off"; numbers at the config field).  It
mitigates, it does not remove: the warm-started chain still amplifies, by
about 10x less.  The floor changes the path of the iterations, not the
minimiser of eq. 6.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve, solve_triangular

from jaxsf.config import EstimatorConfig, ExperimentConfig
from jaxsf.mpc import tasks
from jaxsf.robot import kinematics
from jaxsf.sensing import laser as sensor
from jaxsf.sensing.laser import Scan
from jaxsf.surface import models
from jaxsf.surface.models import QuadraticParams, RBFNParams

# Status codes (``EstimatorState.status``, int32).
STATUS_OK = 0  # fitted and converged (quadratic: always, the solve is exact)
STATUS_MAX_ITER = 1  # RBFN: iteration cap hit before the convergence test; estimate improved, usable
STATUS_EMPTY_SCAN = 2  # no valid point in the scan: previous estimate and buffer kept
STATUS_NONFINITE = 3  # the fit came out non-finite: previous estimate kept
STATUS_GROUND_TRUTH = 4  # ground-truth model: no estimation, params passed through
STATUS_NAMES = {STATUS_OK: "ok", STATUS_MAX_ITER: "max_iter", STATUS_EMPTY_SCAN: "empty_scan",
                STATUS_NONFINITE: "nonfinite", STATUS_GROUND_TRUTH: "ground_truth"}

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


class EstimatorState(NamedTuple):
    """Fixed-shape estimator state (a pytree; vmap over a leading batch axis).

    params: QuadraticParams, RBFNParams or BSpline (ground truth), per ``kind``.
    buffer: :class:`Buffer` the estimate was fitted to.
    status: () int32, one of the ``STATUS_*`` codes of the last update.
    iterations: () int32, solver iterations of the last update (RBFN: LM
        trials, accepted or not; quadratic: 1; otherwise 0).
    cost: () float, the eq. 6 objective at ``params`` over ``buffer``
        (sum of squares, no factor 1/2; 0 for the ground truth) [m^2].
    n_gated: () int32, points of the last scan the outlier gate kept out of
        the buffer (0 with ``cfg.outlier_gate`` off); set by
        :func:`estimator_init` / :func:`estimator_step`.
    """

    params: object
    buffer: Buffer
    status: jnp.ndarray
    iterations: jnp.ndarray
    cost: jnp.ndarray
    n_gated: jnp.ndarray = None


class FitResult(NamedTuple):
    params: object
    status: jnp.ndarray  # () int32
    iterations: jnp.ndarray  # () int32
    cost: jnp.ndarray  # () eq. 6 objective [m^2]


# ---------------------------------------------------------------- buffer

def clean_points(points, valid):
    """Zero the invalid rows: returns (points (n, 3), valid (n,)) with valid
    False wherever the mask was False or a coordinate is non-finite."""
    ok = jnp.asarray(valid, bool) & jnp.all(jnp.isfinite(points), axis=-1)
    return jnp.where(ok[:, None], points, 0.0), ok


def init_buffer(scan: Scan, L: int) -> Buffer:
    """Buffer of length ``L`` (static) filled with the scan repeated (the scenario:
    5 points x 20).  If L is not a multiple of the beam count, the oldest
    copy is truncated; the last n rows are the scan in beam order."""
    pts, ok = clean_points(scan.points, scan.valid)
    reps = -(-L // pts.shape[0])
    return Buffer(jnp.tile(pts, (reps, 1))[-L:], jnp.tile(ok, reps)[-L:])


def push(buffer: Buffer, scan: Scan) -> Buffer:
    """Roll a scan (n beams) into the buffer: the oldest n points drop out at
    the front, the scan enters at the back (newest last), invalid beams as
    zero rows with valid False."""
    pts, ok = clean_points(scan.points, scan.valid)
    n, L = pts.shape[0], buffer.points.shape[0]
    if n >= L:
        return Buffer(pts[-L:], ok[-L:])
    return Buffer(jnp.concatenate([buffer.points[n:], pts]), jnp.concatenate([buffer.valid[n:], ok]))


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
    non-finite theta, reported as STATUS_NONFINITE by the callers."""
    A, b = quadratic_system(buffer, mu)
    R = jnp.linalg.qr(jnp.concatenate([A, b[:, None]], axis=1), mode="r")
    theta = solve_triangular(R[:6, :6], R[:6, 6], lower=False)
    return FitResult(QuadraticParams(theta), jnp.int32(STATUS_OK), jnp.int32(1), R[6, 6] ** 2)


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


def quadratic_cost(params: QuadraticParams, buffer: Buffer, mu: float):
    """eq. 6 objective for the quadratic, sum_j w_j e_j^2 + mu ||theta||^2 [m^2]."""
    A, b = quadratic_system(buffer, 0.0)
    e = A @ params.theta - b
    return e @ e + mu * params.theta @ params.theta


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
        # while_loop: measured as fast as a fixed fori_loop with frozen trials and
        # faster than an unrolled one (CPU, 10 trials), and it stops on convergence.
        st = jax.lax.while_loop(lambda s: (s.k < max_iter) & ~s.done,
                                lambda s: _lm_iteration(s, evaluate, lo, hi, cfg.lm_scale_floor), st)
    status = jnp.where(st.done, STATUS_OK, STATUS_MAX_ITER).astype(jnp.int32)
    return FitResult(rbfn_unpack(st.theta, cfg.n_rbf), status, st.k, st.cost)


@functools.partial(jax.jit, static_argnames=("cfg", "max_iter"))
def rbfn_converge(params: RBFNParams, buffer: Buffer, cfg: EstimatorConfig, max_iter: int = 1000) -> FitResult:
    """Convergence mode (tests, reference): :func:`rbfn_fit` with a large
    static iteration cap; status OK means the convergence test was met."""
    return rbfn_fit(params, buffer, cfg, max_iter)


@functools.partial(jax.jit, static_argnames=("cfg", "n_iter"))
def rbfn_cost_history(params: RBFNParams, buffer: Buffer, cfg: EstimatorConfig, n_iter: int):
    """Costs (n_iter + 1,) after 0..n_iter LM trials (trials after convergence
    repeat the last cost), for the monotonicity test; and the final theta."""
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


# ---------------------------------------------------------------- the estimator API

def _fit(kind: str, params, buffer: Buffer, scan: Scan, cfg: EstimatorConfig, mu=None,
         fixed_iter: bool = False) -> FitResult:
    if kind == "quadratic":
        return quadratic_fit(buffer, cfg.mu_quad if mu is None else mu)
    params = rbfn_reseed(params, buffer, scan, cfg)
    if not cfg.rbfn_restart:
        return rbfn_fit(params, buffer, cfg, mu=mu, fixed_iter=fixed_iter)
    # Warm start and cold start (the scenario's initial estimate on the newest scan); keep
    # the lower cost.  Two loops one after the other: on CPU measured faster
    # than vmapping the pair (batched LAPACK calls and a select-driven loop).
    warm = rbfn_fit(params, buffer, cfg, mu=mu, fixed_iter=fixed_iter)
    cold = rbfn_fit(rbfn_initial(scan, cfg), buffer, cfg, mu=mu, fixed_iter=fixed_iter)
    # A relative margin: when both reach the same minimum their costs tie to
    # rounding, and a bare "<" would pick either on round-off noise (a batch and
    # a single run would then follow different estimates).
    take_cold = cold.cost < warm.cost * (1.0 - 1e-6)  # False for NaN
    return jax.tree.map(lambda c, w: jnp.where(take_cold, c, w), cold, warm)


def _update(kind: str, state: EstimatorState, scan: Scan, cfg: EstimatorConfig, buffer: Buffer, mu=None,
            fixed_iter: bool = False) -> EstimatorState:
    """Refit on ``buffer`` unless the scan is empty or the fit is non-finite."""
    _, ok = clean_points(scan.points, scan.valid)

    def refit(_):
        fit = _fit(kind, state.params, buffer, scan, cfg, mu, fixed_iter)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(fit.params)]))
        finite = finite & jnp.isfinite(fit.cost)
        params = jax.tree.map(lambda new, old: jnp.where(finite, new, old), fit.params, state.params)
        return EstimatorState(params, buffer, jnp.where(finite, fit.status, STATUS_NONFINITE).astype(jnp.int32),
                              fit.iterations, jnp.where(finite, fit.cost, state.cost), state.n_gated)

    def keep(_):
        return state._replace(status=jnp.int32(STATUS_EMPTY_SCAN), iterations=jnp.int32(0))

    return jax.lax.cond(jnp.any(ok), refit, keep, None)


@functools.partial(jax.jit, static_argnames=("kind", "cfg", "fixed_iter"))
def estimator_init(kind: str, scan: Scan, cfg: EstimatorConfig = EstimatorConfig(), params=None, mu=None,
                   fixed_iter: bool = False) -> EstimatorState:
    """State at t = 0 (docs/scenario.md): buffer = the first scan repeated, and the t = 0
    update from the initial estimate (quadratic: the exact fit; RBFN: up to
    ``cfg.max_iter`` LM trials from a = 0, eps = eps_init, centres at the scan
    points).  ``params`` is required for ``"ground_truth"`` (e.g. the true
    BSpline) and passed through; it is ignored otherwise.  The closed loop
    calls this at step 0 and :func:`estimator_step` at every later step.
    ``mu`` (optional, traced) replaces the model's ``cfg.mu_quad``/``cfg.mu_rbf``
    and ``fixed_iter`` (static) makes the RBFN fit reverse-differentiable
    (see :func:`rbfn_fit`); both serve gradient-based tuning."""
    models.check_kind(kind)
    if kind == models.MIXED:
        if not isinstance(params, models.MixedParams):
            raise ValueError("estimator_init('mixed', ...) needs params, a MixedParams (jaxsf.surface.models.mixed_params)")
        return _mixed(params, lambda k, p: estimator_init(k, scan, cfg, params=p, mu=mu, fixed_iter=fixed_iter))
    buffer = init_buffer(scan, cfg.buffer_len)
    zero, i0 = jnp.asarray(0.0), jnp.int32(0)
    if kind == "ground_truth":
        if params is None:
            raise ValueError("estimator_init('ground_truth', ...) needs params (the true surface)")
        return EstimatorState(params, buffer, jnp.int32(STATUS_GROUND_TRUTH), i0, zero, i0)
    p0 = QuadraticParams(jnp.zeros(6)) if kind == "quadratic" else rbfn_initial(scan, cfg)
    if mu is None:
        mu = cfg.mu_quad if kind == "quadratic" else cfg.mu_rbf
    cost0 = quadratic_cost(p0, buffer, mu) if kind == "quadratic" else rbfn_cost(p0, buffer, mu)
    state = EstimatorState(p0, buffer, jnp.int32(STATUS_EMPTY_SCAN), i0, cost0, i0)
    return _update(kind, state, scan, cfg, buffer, mu, fixed_iter)


@functools.partial(jax.jit, static_argnames=("kind", "cfg", "fixed_iter"))
def estimator_step(kind: str, state: EstimatorState, scan: Scan, cfg: EstimatorConfig = EstimatorConfig(), mu=None,
                   fixed_iter: bool = False) -> EstimatorState:
    """One control-step update: push ``scan`` (n_beams points) into the buffer
    and refit, warm-started from ``state.params``.  Ground truth: params pass
    through unchanged (the buffer still rolls, status GROUND_TRUTH).  Same
    shapes in and out, so it composes with lax.scan and vmap.  ``mu`` and
    ``fixed_iter``: as for :func:`estimator_init`."""
    models.check_kind(kind)
    if kind == models.MIXED:
        return _mixed(state.params, lambda k, p: estimator_step(k, state._replace(params=p), scan, cfg, mu=mu,
                                                                fixed_iter=fixed_iter))
    n_gated = jnp.int32(0)
    if cfg.outlier_gate and kind != "ground_truth":
        scan, n_gated = gate_scan(kind, state, scan, cfg)
    state = state._replace(n_gated=n_gated)
    buffer = push(state.buffer, scan)
    if kind == "ground_truth":
        return state._replace(buffer=buffer, status=jnp.int32(STATUS_GROUND_TRUTH), iterations=jnp.int32(0))
    return _update(kind, state, scan, cfg, buffer, mu, fixed_iter)


def _mixed(params: models.MixedParams, update) -> EstimatorState:
    """``update(kind, params_of_kind) -> EstimatorState`` for the run's own
    kind (lax.switch), its params written back into that kind's slot."""
    def fn(k, p):
        st = update(k, p)
        return st._replace(params=params._replace(**{k: st.params}),
                           cost=jnp.asarray(st.cost, jnp.float64))
    return models.switch_kind(params, fn)


GATE_MAD_SCALE = 1.4826  # MAD -> standard deviation for Gaussian residuals


def gate_scan(kind: str, state: EstimatorState, scan: Scan, cfg: EstimatorConfig):
    """Outlier gate on a new scan, before it enters the buffer: (scan with the
    rejected points marked invalid, () int32 number rejected).

    A valid point j is an outlier candidate when its residual against the
    current estimate, |s_theta(x_j, y_j) - z_j|, exceeds (or is NaN against)

        tau = max(cfg.gate_k * 1.4826 * MAD, cfg.gate_floor),

    MAD the median absolute residual of the current estimate on the valid
    buffer points (a robust scale of what the model already explains: sensor
    noise plus model error; 50 % breakdown).  The candidates are rejected
    unless *every* valid point of the scan is one: when the whole laser line
    disagrees with the estimate, the surface (a step across the line) or the
    estimate (stale after a dropout) has changed, and gating would lock the
    estimator onto the old surface, so the whole scan is accepted.  Independent
    outliers are rejected unless all beams of a scan are outliers at once
    (probability p^5 for outlier rate p with 5 beams).  Measured on the path
    of surface 0 with 10 % outliers of +-5 cm: a "reject only a minority" rule
    let the 3-of-5 scans through (probability ~1 % per scan) and each spoiled
    the RBFN estimate for 20 steps.  The cost of the strict rule: an edge
    that crosses the line obliquely is gated on the beams beyond it until the
    whole line is past it, and one running along the path stays gated.

    Why a gate and not a robust loss in the fit (Huber/IRLS): the gate costs
    one model evaluation on the buffer and no extra solve (IRLS would repeat
    the QR / LM, twice the estimator time per reweighting), and a rejected
    point never enters the buffer, so a 5 cm outlier has zero influence for
    its 20 steps in the buffer (Huber would still give it weight c tau/|r|).
    """
    pts, ok = clean_points(scan.points, scan.valid)
    bpts, bok = clean_points(state.buffer.points, state.buffer.valid)
    h = jax.vmap(lambda x, y: models.height(kind, state.params, x, y))
    r_new = jnp.abs(h(pts[:, 0], pts[:, 1]) - pts[:, 2])
    r_buf = jnp.abs(h(bpts[:, 0], bpts[:, 1]) - bpts[:, 2])
    mad = jnp.nanmedian(jnp.where(bok, r_buf, jnp.nan))  # NaN when the buffer is empty
    scale = jnp.where(jnp.isfinite(mad), GATE_MAD_SCALE * mad, 0.0)
    tau = jnp.maximum(cfg.gate_k * scale, cfg.gate_floor)
    cand = ok & ~(r_new <= tau)  # a NaN residual is a candidate
    n_ok, n_cand = jnp.sum(ok), jnp.sum(cand)
    reject = cand & (n_cand < n_ok)
    keep = ok & ~reject
    return Scan(jnp.where(keep[:, None], pts, 0.0), keep, scan.ranges), jnp.sum(reject).astype(jnp.int32)


# ---------------------------------------------------------------- scan sequences (tests, figures, benchmarks)

class PathScans(NamedTuple):
    q: jnp.ndarray  # (K, 6) joint angles [rad]
    scans: Scan  # leading axis K
    ik_residual: jnp.ndarray  # (K,) max-norm pose error of the IK


@functools.partial(jax.jit, static_argnames=("cfg",))
def path_scans(spline, frame, ys, cfg: ExperimentConfig = ExperimentConfig()) -> PathScans:
    """Kinematic (no MPC) scan sequence along the ideal path: for each ys[k]
    [m] the task frame is put on the target pose at (cfg.task.x_ref, ys[k])
    by IK (from the scenario's seed configuration for the first, warm-started from the previous
    solution afterwards, so it stays on the seed's branch) and scanned."""
    xr = cfg.task.x_ref

    def ik(q_prev, y, iters):
        T = tasks.target_pose(spline, frame, jnp.stack([jnp.asarray(xr, ys.dtype), y]))
        return kinematics.inverse_kinematics(T, q_prev, cfg.robot, cfg.tool, iters=iters)

    first = ik(jnp.asarray(cfg.robot.q_seed), ys[0], 60)

    def body(q_prev, y):
        res = ik(q_prev, y, 8)
        return res.q, (res.q, res.residual)

    _, (qs, resid) = jax.lax.scan(body, first.q, ys)
    scans = jax.vmap(lambda q: sensor.scan(q, "ground_truth", spline, frame, cfg.robot, cfg.tool))(qs)
    return PathScans(qs, scans, resid)


def run_estimator(kind: str, scans: Scan, cfg: EstimatorConfig = EstimatorConfig(), params=None):
    """Run the estimator over a scan sequence (leading axis K): init on the
    first, step on the rest.  Returns the final state and the stacked states
    after every step (K, ...)."""
    first = jax.tree.map(lambda v: v[0], scans)
    rest = jax.tree.map(lambda v: v[1:], scans)
    s0 = estimator_init(kind, first, cfg, params)

    def body(s, sc):
        s2 = estimator_step(kind, s, sc, cfg)
        return s2, s2

    sK, hist = jax.lax.scan(body, s0, rest)
    hist = jax.tree.map(lambda h, v: jnp.concatenate([v[None], h]), hist, s0)
    return sK, hist
