"""Batched interior-point SQP for the MPC's OCP (eq. 19), in pure JAX.

Method (FATROP's family: one Newton/QP step per barrier iteration)
-------------------------------------------------------------------
The OCP has linear time-invariant dynamics and simple bounds, so we use a
*feasible-path* primal-dual interior-point SQP:

* every iterate satisfies the dynamics exactly (states are the rollout of
  the inputs) and lies strictly inside all box bounds;
* each iteration solves the barrier QP subproblem
      min  1/2 d^T (H_GN + Sigma) d + grad phi_mu^T d   s.t. linearised dynamics,
  with H_GN the Gauss-Newton Hessian 2 c J^T W J of the least-squares cost
  (c = obj_scale * dt) and Sigma = z_L/s_L + z_U/s_U the primal-dual barrier
  Hessian, by a Riccati recursion over the stages (O(N) with 12 states and 6
  inputs per stage, instead of O(N^3) dense; on a GPU as one fused kernel
  per problem, MPCConfig.kkt_solver="fused");
* globalisation: because the iterates are dynamically feasible, the log-
  barrier function phi_mu itself is an exact merit function; the step is cut
  by the fraction-to-boundary rule and then by Armijo backtracking on
  phi_mu.  The GN direction is a descent direction of phi_mu (positive
  definite reduced Hessian), so the line search is well defined;
* the barrier parameter follows IPOPT's monotone (Fiacco-McCormick) rule
  mu <- max(tol/10, min(kappa_mu mu, mu^theta_mu)) once the barrier
  subproblem is solved to kappa_eps mu;
* blocked steps: with lambda = 1e-9 the inputs are nearly free, so where the
  optimum moves far (e.g. onto the velocity limits) the Newton step can be
  orders of magnitude too long and fraction-to-boundary cuts it to ~1e-3;
  with one dual step length for all multipliers, those of the blocking
  bounds then grow only as fast as that, and the method stalls (measured:
  KKT stuck at ~13 for 60 iterations).  When the fraction-to-boundary step
  is below 0.05 (a failed line search near the optimum does not count) the
  multipliers take per-component fraction-to-boundary steps (they enter
  only through Sigma and the merit function is primal, so the globalisation
  is unchanged) and mu is raised x10 (at most to mu_cold);
* termination: IPOPT's scaled KKT error E_0 (stationarity with the costates
  as dynamics multipliers, complementarity) below ``tol`` on the objective
  scaled by ``obj_scale`` (docs/scenario.md, "Convergence").  The primal infeasibility is
  zero by construction.

A solve returns ``(solution, status, stats)``; everything has fixed shape,
every loop is bounded, and under ``vmap`` one failing problem neither raises
nor changes the others.  ``safe_input`` turns any solution, failed or not,
into an input that respects |u| <= u_max and keeps |qd| <= qd_max.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf import runtime
from jaxsf.config import MPCConfig
from jaxsf.mpc import ocp as ocp_mod
from jaxsf.mpc.ocp import NU, NX, OCPData, OCPStatic

# Status codes (per problem).
CONVERGED = 0
MAX_ITER = 1
NONFINITE = 2
INFEASIBLE_START = 3
STATUS_NAMES = {CONVERGED: "converged", MAX_ITER: "max_iter", NONFINITE: "nonfinite",
                INFEASIBLE_START: "infeasible_start"}

# IPOPT's constants (Wachter & Biegler 2006).
_KAPPA_EPS = 10.0
_KAPPA_MU = 0.2
_THETA_MU = 1.5
_S_MAX = 100.0
_KAPPA_SIGMA = 1e10
_ARMIJO = 1e-4
_BOUND_PUSH = 1e-3  # relative push of the warm start into the interior
# Blocked steps (primal step length below _BLOCKED): the iterate runs into
# bounds the barrier did not anticipate; see the module docstring.
_BLOCKED = 0.05
_MU_RAISE = 10.0


class Solution(NamedTuple):
    """Primal-dual solution, fixed shape for a static horizon N.

    U (N, 6) inputs u_0..u_{N-1}; X (N, 12) states x_1..x_N;
    zl_u, zu_u (N, 6) and zl_x, zu_x (N, 12) bound multipliers (>= 0);
    mu () the barrier parameter reached.
    """

    U: jnp.ndarray
    X: jnp.ndarray
    zl_u: jnp.ndarray
    zu_u: jnp.ndarray
    zl_x: jnp.ndarray
    zu_x: jnp.ndarray
    mu: jnp.ndarray


class Stats(NamedTuple):
    iterations: jnp.ndarray  # () int
    kkt: jnp.ndarray  # () IPOPT-scaled E_0 of the scaled problem
    stationarity: jnp.ndarray  # () unscaled-by-s_d inf-norm of the reduced gradient (scaled problem)
    complementarity: jnp.ndarray  # () max |z s|
    objective: jnp.ndarray  # () unscaled objective
    backtracks: jnp.ndarray  # () total Armijo halvings


class _IPState(NamedTuple):
    sol: Solution
    E: jnp.ndarray  # (N, 5) task errors at X
    J: jnp.ndarray  # (N, 5, 12) their Jacobians
    S: jnp.ndarray  # (N, 12, 12) residual curvature sum_i m w_i e_i Hess e_i at X (zeros for Gauss-Newton)
    kkt: jnp.ndarray
    stat: jnp.ndarray
    comp: jnp.ndarray
    it: jnp.ndarray
    backtracks: jnp.ndarray
    done: jnp.ndarray
    use_gn: jnp.ndarray  # () bool: take a Gauss-Newton step (the last Newton system was not PD)


# --------------------------------------------------------------------------
# Warm start and feasibility
# --------------------------------------------------------------------------

def interior_rollout(st: OCPStatic, x0, U, push: float = _BOUND_PUSH):
    """Clip inputs so that the rollout from x0 lies strictly inside the bounds.

    Inputs are clipped to (1 - push) u_max and, stage by stage, to keep
    |qd_{k+1}| <= (1 - push) qd_max.  Returns (U (N, 6), X (N, 12), ok) where
    ``ok`` says whether the result is strictly interior (it is not when x0
    itself is too far outside the limits, e.g. |qd_0| > qd_max + dt u_max).
    """
    r = st.robot
    dt = st.dt
    umax = (1.0 - push) * r.u_max
    vmax = (1.0 - push) * r.qd_max

    def step(x, u):
        q, qd = x[:NU], x[NU:]
        lo = jnp.maximum(-umax, (-vmax - qd) / dt)
        hi = jnp.minimum(umax, (vmax - qd) / dt)
        u = jnp.clip(u, lo, jnp.maximum(lo, hi))
        xn = jnp.concatenate([q + dt * qd + 0.5 * dt * dt * u, qd + dt * u])
        return xn, u

    _, U = jax.lax.scan(step, x0, U)
    X = ocp_mod.rollout(x0, U, dt)
    x_lo, x_hi, u_lo, u_hi = ocp_mod.bounds(r)
    ok = (jnp.all(X > x_lo) & jnp.all(X < x_hi) & jnp.all(U > u_lo) & jnp.all(U < u_hi)
          & jnp.all(jnp.isfinite(X)) & jnp.all(jnp.isfinite(U)))
    return U, X, ok


def shift(sol: Solution, horizon=None) -> Solution:
    """Shift a solution one stage ahead (drop stage 0, repeat the last).

    ``horizon``: the active horizon n <= N of a padded problem (may be
    traced; None: n = N).  Stage k takes stage min(k + 1, n - 1), so the
    last *active* stage is repeated, as the unpadded n-stage problem does
    (padding stages get copies; the solver masks them).  Without it a padded
    run's last active stage would be warm-started from a padding stage
    (zero input, zero multipliers).
    """
    N = sol.U.shape[0]
    n = N if horizon is None else jnp.clip(horizon, 1, N)
    idx = jnp.minimum(jnp.arange(N) + 1, n - 1)

    def sh(a):
        return a[idx]

    return Solution(sh(sol.U), sh(sol.X), sh(sol.zl_u), sh(sol.zu_u), sh(sol.zl_x), sh(sol.zu_x), sol.mu)


def cold_solution(horizon: int) -> Solution:
    """Zero inputs and unit... zero multipliers (filled on the central path at solve time)."""
    z = lambda n: jnp.zeros((horizon, n))  # noqa: E731
    return Solution(z(NU), z(NX), z(NU), z(NU), z(NX), z(NX), jnp.asarray(0.0))


# --------------------------------------------------------------------------
# Riccati recursion for the barrier QP
# --------------------------------------------------------------------------

def spd_solve_small(H, rhs):
    """Solve H X = rhs for a small SPD H (n x n, n static; rhs n x m) by
    Gauss-Jordan elimination without pivoting, written as n rank-one updates
    of the augmented matrix [H | rhs].

    Under ``vmap`` this vectorises over the batch, where LAPACK's potrf would
    run once per problem (and per stage).  Each elimination is one fused
    whole-matrix update, so it costs fewer and larger kernels than an
    elementwise Cholesky (the Riccati solve at N = 50 ~18 % faster on a
    2-core x86_64 CPU: 275 vs 336 us median).  The pivots are those of the
    LDL^T factorisation of H, so they are all positive exactly when H is
    positive definite, and without pivoting elimination is stable for SPD H.
    A non-positive pivot yields NaN, which callers test for.
    """
    n = H.shape[0]
    M = jnp.concatenate([H, rhs], axis=1)
    for j in range(n):
        piv = M[j, j]
        row = M[j] / jnp.where(piv > 0.0, piv, jnp.nan)
        M = (M - M[:, j:j + 1] * row[None, :]).at[j].set(row)
    return M[:, n:]


def riccati_solve(dt: float, Q, q, R, r):
    """Solve min sum_k 1/2 du_k^T diag(R_k) du_k + r_k^T du_k
                + sum_{k=1}^N 1/2 dx_k^T Q_k dx_k + q_k^T dx_k
    s.t. dx_{k+1} = A dx_k + B du_k, dx_0 = 0,

    for the double integrator of :func:`jaxsf.mpc.ocp.dynamics_matrices`,
    A = [[I, dt I], [0, I]], B = [[h I], [dt I]] with h = dt^2/2.  The
    products with A and B are written as block sums (B^T P = h P_q + dt P_qd
    for the row blocks P_q, P_qd of P, M A = [M_q, dt M_q + M_qd] for the
    column blocks of M, A^T M likewise on rows): on the CPU a dot of a
    12 x 12 matrix costs more than the fused slices and adds, and the
    Riccati recursion is sequential, so these dots were most of its time.

    Q (N, 12, 12), q (N, 12) for x_1..x_N; R (N, 6) diagonal, r (N, 6) for
    u_0..u_{N-1}.  Returns dU (N, 6), dX (N, 12).
    """
    h = 0.5 * dt * dt
    Qprev = jnp.concatenate([jnp.zeros((1, NX, NX)), Q[:-1]], axis=0)  # Q_{k} paired with u_k
    qprev = jnp.concatenate([jnp.zeros((1, NX)), q[:-1]], axis=0)

    def right_A(M):  # M A, M (m, 12)
        return jnp.concatenate([M[:, :NU], dt * M[:, :NU] + M[:, NU:]], axis=1)

    def left_At(M):  # A^T M, M (12, ...)
        return jnp.concatenate([M[:NU], dt * M[:NU] + M[NU:]], axis=0)

    def back(carry, xs):
        P, p = carry
        Rk, rk, Qk, qk = xs
        BtP = h * P[:NU] + dt * P[NU:]  # (6, 12)
        H = h * BtP[:, :NU] + dt * BtP[:, NU:] + jnp.diag(Rk)  # B^T P B + R
        G = right_A(BtP)  # B^T P A
        g = rk + h * p[:NU] + dt * p[NU:]  # r + B^T p
        sol = spd_solve_small(H, jnp.concatenate([G, g[:, None]], axis=1))
        K, kff = -sol[:, :NX], -sol[:, NX]
        P_new = Qk + right_A(left_At(P)) + G.T @ K
        P_new = 0.5 * (P_new + P_new.T)
        p_new = qk + left_At(p) + G.T @ kff
        return (P_new, p_new), (K, kff)

    _, (K, kff) = jax.lax.scan(back, (Q[-1], q[-1]), (R, r, Qprev, qprev), reverse=True)

    def fwd(dx, xs):
        Kk, kk = xs
        du = Kk @ dx + kk
        dxn = jnp.concatenate([dx[:NU] + dt * dx[NU:] + h * du, dx[NU:] + dt * du])  # A dx + B du
        return dxn, (du, dxn)

    _, (dU, dX) = jax.lax.scan(fwd, jnp.zeros(NX), (K, kff))
    return dU, dX


def qp_step(cfg: MPCConfig, dt: float, Q, q, R, r, n_active=None):
    """The barrier QP step by the linear solver ``cfg.kkt_solver`` names.

    ``n_active``: None or the () number of active stages of a padded
    problem (padding as :func:`solve` builds it); only the fused kernel
    uses it, to skip the padding's backward sweep (same result).
    """
    if cfg.kkt_solver == "fused":
        from jaxsf.mpc.fused import riccati_solve_fused

        return riccati_solve_fused(dt, Q, q, R, r, num_warps=cfg.num_warps, n_active=n_active)
    return riccati_solve(dt, Q, q, R, r)


# --------------------------------------------------------------------------
# KKT quantities (padding stages, mask 0, carry no cost, no bounds, no duals)
# --------------------------------------------------------------------------

def _slacks(U, X, bnds, m):
    """Bound slacks (s_l_u, s_u_u, s_l_x, s_u_x); 1.0 on padding stages."""
    x_lo, x_hi, u_lo, u_hi = bnds
    mu_, mx_ = m[:, None] > 0, m[:, None] > 0
    one = lambda a, keep: jnp.where(keep, a, 1.0)  # noqa: E731
    return one(U - u_lo, mu_), one(u_hi - U, mu_), one(X - x_lo, mx_), one(x_hi - X, mx_)


def _cost_gradients(data: OCPData, c, U, E, J):
    """Gradient of the scaled cost w.r.t. u_k (N, 6) and x_{k+1} (N, 12)."""
    m = data.mask[:, None]
    gu = 2.0 * c * data.task.lam * m * U
    gx = 2.0 * c * jnp.einsum("nij,ni->nj", J, m * data.task.weights * E)
    return gu, gx


def _reduced_gradient(dt, gu, gx):
    """Reduced gradient dF/du_k (N, 6) of a function of (U, X(U)) by the
    costate (adjoint) recursion lam_k = gx_k + A^T lam_{k+1}, written with
    reverse cumulative sums (A^T = [[I, 0], [dt I, I]]).  Returns (grad, costates)."""
    gq, gqd = gx[:, :NU], gx[:, NU:]
    rc = lambda a: jnp.flip(jnp.cumsum(jnp.flip(a, 0), 0), 0)  # noqa: E731  sum_{j>=k}
    lq = rc(gq)  # lam^q_k for states x_1..x_N (index k-1)
    lq_next = jnp.concatenate([lq[1:], jnp.zeros((1, NU))], 0)  # lam^q_{k+1}
    lqd = rc(gqd + dt * lq_next)
    red = gu + 0.5 * dt * dt * lq + dt * lqd
    return red, jnp.concatenate([lq, lqd], axis=1)


class _KKTParts(NamedTuple):
    stat: jnp.ndarray  # () inf-norm of the reduced gradient of the Lagrangian
    s_d: jnp.ndarray  # () IPOPT's dual scaling
    s_c: jnp.ndarray  # () IPOPT's complementarity scaling
    zs: jnp.ndarray  # (N, 36) products z * s (zero on padding stages)
    m: jnp.ndarray  # (N, 1) stage mask


def _kkt_parts(dt, data: OCPData, c, sol: Solution, E, J, bnds) -> _KKTParts:
    """The mu-independent parts of IPOPT's scaled KKT error.

    Stationarity is the inf-norm of the reduced gradient of the Lagrangian
    (the costates are the dynamics multipliers, so the state rows vanish
    exactly); primal infeasibility is zero by construction.  Scaling as
    IPOPT: s_d = max(s_max, (|lam|_1 + |z|_1)/(m + n))/s_max, s_c likewise.
    """
    m = data.mask[:, None]
    sl_u, su_u, sl_x, su_x = _slacks(sol.U, sol.X, bnds, data.mask)
    gu, gx = _cost_gradients(data, c, sol.U, E, J)
    gu = gu - sol.zl_u + sol.zu_u
    gx = gx - sol.zl_x + sol.zu_x
    red, lam = _reduced_gradient(dt, gu, gx)
    stat = jnp.max(jnp.abs(red * m))
    zsum = (jnp.sum(sol.zl_u) + jnp.sum(sol.zu_u) + jnp.sum(sol.zl_x) + jnp.sum(sol.zu_x))
    n_act = jnp.maximum(jnp.sum(data.mask), 1.0)
    n_z = 2.0 * (NU + NX) * n_act
    n_all = (NU + 2 * NX) * n_act
    s_d = jnp.maximum(_S_MAX, (jnp.sum(jnp.abs(lam)) + zsum) / n_all) / _S_MAX
    s_c = jnp.maximum(_S_MAX, zsum / n_z) / _S_MAX
    zs = jnp.concatenate([sol.zl_u * sl_u, sol.zu_u * su_u, sol.zl_x * sl_x, sol.zu_x * su_x], axis=1)
    return _KKTParts(stat, s_d, s_c, zs, m)


def _kkt_error(p: _KKTParts, mu):
    """E_mu = max(stat / s_d, max|z s - mu| / s_c) and the complementarity."""
    comp = jnp.max(jnp.abs(p.zs - mu) * p.m)
    return jnp.maximum(p.stat / p.s_d, comp / p.s_c), comp


def _kkt(dt, data: OCPData, c, sol: Solution, E, J, mu, bnds):
    """IPOPT-scaled KKT error E_mu: (error, stationarity, complementarity)."""
    p = _kkt_parts(dt, data, c, sol, E, J, bnds)
    err, comp = _kkt_error(p, mu)
    return err, p.stat, comp


def _merit(data, c, U, X, E, mu, bnds):
    """Scaled log-barrier objective phi_mu (dynamics hold exactly)."""
    m = data.mask[:, None]
    sl_u, su_u, sl_x, su_x = _slacks(U, X, bnds, data.mask)
    F = c * (jnp.sum(m * data.task.weights * E * E) + data.task.lam * jnp.sum(m * U * U))
    bar = (jnp.sum(jnp.log(sl_u)) + jnp.sum(jnp.log(su_u)) + jnp.sum(jnp.log(sl_x)) + jnp.sum(jnp.log(su_x)))
    return F - mu * bar


def _ftb_each(s, ds, tau):
    """Per component, the largest alpha in (0, 1] with s + alpha ds >= (1 - tau) s."""
    return jnp.minimum(1.0, jnp.where(ds < 0.0, -tau * s / jnp.where(ds < 0.0, ds, -1.0), jnp.inf))


def _ftb(s, ds, tau):
    """Largest alpha in (0, 1] with s + alpha ds >= (1 - tau) s for all components (fraction to boundary)."""
    return jnp.min(_ftb_each(s, ds, tau))


def _backtrack(trial, a_p, phi0, dphi, slack, max_ls: int, width: int, skip):
    """Armijo backtracking on the merit function: (alpha, k).

    alpha = a_p 2^-k for the first k in 0..max_ls - 1 with
    trial(alpha) <= phi0 + 1e-4 alpha dphi + slack, else k = max_ls (the
    step is taken anyway: the fraction-to-boundary rule keeps it interior).
    ``width`` (static) trials are evaluated side by side per loop iteration
    (vmapped), so the result does not depend on it; a power-of-two scale
    makes alpha exact; ``width == max_ls`` is one pass and no loop.
    ``skip``: a problem whose step is discarded (it has finished and is in
    the loop only for its batch) evaluates no trial.
    """
    scale = jnp.asarray([0.5 ** k for k in range(max_ls + width)])
    offsets = jnp.arange(width)

    def cond(ls):
        b, k, found = ls
        return ~found & (b < max_ls)

    def body(ls):
        b, _, _ = ls
        ks = b + offsets
        a = a_p * scale[ks]
        # width 1 calls the trial unbatched: the same program as the plain
        # loop, whose round-off the single-run tests pin down.
        phi = trial(a[0])[None] if width == 1 else jax.vmap(trial)(a)
        ok = (phi <= phi0 + _ARMIJO * a * dphi + slack) & (ks < max_ls)
        found = jnp.any(ok)
        return b + width, jnp.where(found, b + jnp.argmax(ok), max_ls), found

    if width >= max_ls:
        # One pass holds every trial: no loop, so on a GPU no loop-condition
        # round trip to the host (a skipped problem's trials are discarded).
        _, k, _ = body((jnp.asarray(0), jnp.asarray(max_ls), skip))
        k = jnp.where(skip, max_ls, k)
    else:
        # k stays max_ls unless a trial is accepted (a skipped problem runs none).
        _, k, _ = jax.lax.while_loop(cond, body, (jnp.asarray(0), jnp.asarray(max_ls), skip))
    return a_p * scale[k], k


# --------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------

def solve(st: OCPStatic, cfg: MPCConfig, data: OCPData, warm: Solution):
    """Solve one OCP from a warm start.  Pure, unbatched; jit/vmap it.

    Args:
      st: static structure (model kind, horizon N, dt, robot, tool).
      cfg: solver settings (tol on the cost scaled by obj_scale, max_iter, ...).
      data: :class:`OCPData` (x0, surface parameters, frame, task parameters,
        stage mask for padded horizons).
      warm: a :class:`Solution` of horizon N (e.g. ``shift(previous)``; use
        :func:`cold_solution` for none).  Its inputs are clipped into the
        interior; its multipliers are kept where above the central-path value.
    Returns:
      (solution, status, stats): :class:`Solution`, int status code
      (CONVERGED, MAX_ITER, NONFINITE, INFEASIBLE_START), :class:`Stats`.
    """
    runtime.require_x64()
    bnds = ocp_mod.bounds(st.robot)
    c = cfg.obj_scale * st.dt
    tol = cfg.tol
    m = data.mask[:, None]
    act = m > 0
    n_act = jnp.sum(act).astype(jnp.int32)  # active stages (the mask's ones come first)
    U0 = jnp.where(jnp.isfinite(warm.U) & act, warm.U, 0.0)
    U0, X0, _ = interior_rollout(st, data.x0, U0)
    U0 = jnp.where(act, U0, 0.0)
    X0 = ocp_mod.rollout(data.x0, U0, st.dt)
    x_lo, x_hi, u_lo, u_hi = bnds
    ok = (jnp.all((X0 > x_lo) & (X0 < x_hi) | ~act) & jnp.all((U0 > u_lo) & (U0 < u_hi) | ~act)
          & jnp.all(jnp.isfinite(X0)) & jnp.all(jnp.isfinite(U0)))
    # A cold start (warm.mu == 0) may sit far from the optimum with many bounds
    # becoming active: start it with a larger barrier parameter.
    mu0 = jnp.where(warm.mu > 0, cfg.mu_init, cfg.mu_cold)
    sl_u, su_u, sl_x, su_x = _slacks(U0, X0, bnds, data.mask)

    def zinit(zw, s):
        # Warm-started multipliers, never below the central-path value mu0/s.
        zw = jnp.where(jnp.isfinite(zw), zw, 0.0)
        return jnp.where(act, jnp.maximum(zw, mu0 / s), 0.0)

    sol0 = Solution(U0, X0, zinit(warm.zl_u, sl_u), zinit(warm.zu_u, su_u),
                    zinit(warm.zl_x, sl_x), zinit(warm.zu_x, su_x), mu0)

    def derivatives(X):
        # Errors, Jacobians and the residual curvature (Newton) in one pass
        # over the kinematics, at every new iterate: the next iteration's QP
        # needs all three at the same X.
        return ocp_mod.stage_derivatives(st, data, X, curvature=True)

    E0, J0, S0 = derivatives(X0)
    kkt0, stat0, comp0 = _kkt(st.dt, data, c, sol0, E0, J0, 0.0, bnds)
    finite0 = jnp.all(jnp.isfinite(E0)) & jnp.all(jnp.isfinite(J0)) & jnp.isfinite(kkt0)
    state0 = _IPState(sol0, E0, J0, S0, kkt0, stat0, comp0, jnp.asarray(0), jnp.asarray(0),
                      (kkt0 <= tol) | ~ok | ~finite0, jnp.asarray(False))

    def cond(s: _IPState):
        return (~s.done) & (s.it < cfg.max_iter)

    def body(s: _IPState):
        with jax.named_scope("sf_ip_qp"):
            sol, E, J = s.sol, s.E, s.J
            sl_u, su_u, sl_x, su_x = _slacks(sol.U, sol.X, bnds, data.mask)
            mu = sol.mu
            w = data.task.weights
            # Barrier QP data (primal-dual Hessian, barrier gradient); padding
            # stages get R = 1 and no gradient, so their steps are exactly zero.
            gu, gx = _cost_gradients(data, c, sol.U, E, J)
            sig_u = sol.zl_u / sl_u + sol.zu_u / su_u
            sig_x = sol.zl_x / sl_x + sol.zu_x / su_x
            r = gu + m * (-mu / sl_u + mu / su_u)
            q = gx + m * (-mu / sl_x + mu / su_x)
            R = jnp.where(act, 2.0 * c * data.task.lam + sig_u, 1.0)
            Q = 2.0 * c * jnp.einsum("nki,nk,nkj->nij", J, m * w, J) + jax.vmap(jnp.diag)(sig_x)
            # Newton: add the residual curvature sum_i w_i e_i Hess(e_i).  The
            # Riccati pivots are the Schur complements of the reduced Hessian,
            # so a non-positive pivot (non-finite step) means it is not positive
            # definite: then the iteration takes no step and the next one
            # uses the Gauss-Newton Hessian (always positive definite).
            Q = Q + jnp.where(s.use_gn, 0.0, 2.0 * c) * s.S
            dU, dX = qp_step(cfg, st.dt, Q, q, R, r, n_active=n_act)
            step_ok = jnp.all(jnp.isfinite(dU)) & jnp.all(jnp.isfinite(dX))
            dU, dX = jnp.where(step_ok, dU, 0.0), jnp.where(step_ok, dX, 0.0)
        with jax.named_scope("sf_ip_line_search"):
            # Fraction to boundary (primal and dual separately), active stages only.
            tau = jnp.maximum(0.99, 1.0 - mu)
            dUa, dXa = jnp.where(act, dU, 0.0), jnp.where(act, dX, 0.0)
            a_p = jnp.minimum(jnp.minimum(_ftb(sl_u, dUa, tau), _ftb(su_u, -dUa, tau)),
                              jnp.minimum(_ftb(sl_x, dXa, tau), _ftb(su_x, -dXa, tau)))
            m_ok = m * step_ok
            dzl_u = m_ok * (mu / sl_u - sol.zl_u - sol.zl_u / sl_u * dU)
            dzu_u = m_ok * (mu / su_u - sol.zu_u + sol.zu_u / su_u * dU)
            dzl_x = m_ok * (mu / sl_x - sol.zl_x - sol.zl_x / sl_x * dX)
            dzu_x = m_ok * (mu / su_x - sol.zu_x + sol.zu_x / su_x * dX)
            a_d = jnp.minimum(jnp.minimum(_ftb(jnp.where(act, sol.zl_u, 1.0), dzl_u, tau),
                                          _ftb(jnp.where(act, sol.zu_u, 1.0), dzu_u, tau)),
                              jnp.minimum(_ftb(jnp.where(act, sol.zl_x, 1.0), dzl_x, tau),
                                          _ftb(jnp.where(act, sol.zu_x, 1.0), dzu_x, tau)))
            # Armijo backtracking on the barrier merit function.
            phi0 = _merit(data, c, sol.U, sol.X, E, mu, bnds)
            dphi = jnp.sum(r * dU) + jnp.sum(q * dX)

            def ls_trial(a):
                Ut, Xt = sol.U + a * dU, sol.X + a * dX
                return _merit(data, c, Ut, Xt, ocp_mod.stage_errors(st, data, Xt), mu, bnds)

            # Near the solution the predicted decrease is below the rounding of
            # phi (cost ~ 1e1 scaled, decrease ~ 1e-14): then Armijo compares noise,
            # so allow an increase at the level of machine precision (as IPOPT).
            slack = 10.0 * jnp.finfo(jnp.float64).eps * jnp.abs(phi0)
            alpha, nbt = _backtrack(ls_trial, a_p, phi0, dphi, slack, cfg.max_ls, cfg.ls_batch,
                                    s.done | (s.it >= cfg.max_iter))
        with jax.named_scope("sf_ip_update"):
            U = sol.U + alpha * dU
            X = sol.X + alpha * dX
            blocked = a_p < _BLOCKED  # fraction to boundary, not a failed line search
            sl_u, su_u, sl_x, su_x = _slacks(U, X, bnds, data.mask)

            def zsafe(z, dz, s):
                # A blocked step: each multiplier takes its own fraction-to-boundary
                # step, so those of the bounds that blocked the primal step reach
                # their Newton values at once instead of creeping with a_d.
                z = z + jnp.where(blocked, _ftb_each(z, dz, tau), a_d) * dz
                return jnp.where(act, jnp.clip(z, mu / (_KAPPA_SIGMA * s), _KAPPA_SIGMA * mu / s), 0.0)

            new = Solution(U, X, zsafe(sol.zl_u, dzl_u, sl_u), zsafe(sol.zu_u, dzu_u, su_u),
                           zsafe(sol.zl_x, dzl_x, sl_x), zsafe(sol.zu_x, dzu_x, su_x), mu)
        with jax.named_scope("sf_ip_derivatives"):
            En, Jn, Sn = derivatives(X)
        with jax.named_scope("sf_ip_update"):
            # Barrier update (up to two decreases per iteration, as IPOPT's inner loop).
            parts = _kkt_parts(st.dt, data, c, new, En, Jn, bnds)
            for _ in range(2):
                e_mu, _ = _kkt_error(parts, new.mu)
                mu_dec = jnp.maximum(tol / 10.0, jnp.minimum(_KAPPA_MU * new.mu, new.mu ** _THETA_MU))
                new = new._replace(mu=jnp.where(e_mu <= _KAPPA_EPS * new.mu, mu_dec, new.mu))
            # A blocked step also means mu is too small for where the iterate is
            # (a warm start far from the new optimum): raise it, at most to mu_cold.
            new = new._replace(mu=jnp.where(blocked, jnp.maximum(new.mu, jnp.minimum(cfg.mu_cold, _MU_RAISE * mu)),
                                            new.mu))
            kkt, comp = _kkt_error(parts, 0.0)
            finite = (jnp.all(jnp.isfinite(U)) & jnp.all(jnp.isfinite(En)) & jnp.all(jnp.isfinite(Jn))
                      & jnp.isfinite(kkt))
        return _IPState(new, En, Jn, Sn, kkt, parts.stat, comp, s.it + 1, s.backtracks + nbt,
                        (kkt <= tol) | ~finite, ~step_ok & ~s.use_gn)

    s = jax.lax.while_loop(cond, body, state0)
    finite = (jnp.all(jnp.isfinite(s.sol.U)) & jnp.all(jnp.isfinite(s.E)) & jnp.isfinite(s.kkt))
    status = jnp.where(~ok, INFEASIBLE_START,
                       jnp.where(~finite, NONFINITE, jnp.where(s.kkt <= tol, CONVERGED, MAX_ITER)))
    obj = st.dt * (jnp.sum(m * data.task.weights * s.E * s.E) + data.task.lam * jnp.sum(m * s.sol.U ** 2))
    stats = Stats(s.it, s.kkt, s.stat, s.comp, obj, s.backtracks)
    return s.sol, status, stats


def safe_input(st: OCPStatic, x0, sol: Solution, status, fallback_u):
    """The input applied to the plant, always within its limits.

    Uses u_0 of the solution when the status is CONVERGED or MAX_ITER (every
    interior-point iterate is feasible), otherwise ``fallback_u`` (e.g. the
    shifted previous plan), and if that is non-finite a braking input
    u = -qd/dt.  The result is clipped to |u| <= u_max and to keep
    |qd + dt u| <= qd_max and q + dt qd + dt^2/2 u within [q_min, q_max]
    (where the last two conflict, velocity wins).
    Returns (u (6,), used_fallback bool).
    """
    r = st.robot
    dt = st.dt
    q, qd = x0[:NU], x0[NU:]
    use_sol = ((status == CONVERGED) | (status == MAX_ITER)) & jnp.all(jnp.isfinite(sol.U[0]))
    fb_ok = jnp.all(jnp.isfinite(fallback_u))
    brake = -qd / dt
    u = jnp.where(use_sol, sol.U[0], jnp.where(fb_ok, fallback_u, brake))
    u = jnp.where(jnp.isfinite(u), u, 0.0)
    lo = jnp.maximum(-r.u_max, (-r.qd_max - qd) / dt)
    hi = jnp.minimum(r.u_max, (r.qd_max - qd) / dt)
    lo_q = (r.q_min - q - dt * qd) / (0.5 * dt * dt)
    hi_q = (r.q_max - q - dt * qd) / (0.5 * dt * dt)
    lo2, hi2 = jnp.maximum(lo, lo_q), jnp.minimum(hi, hi_q)
    lo, hi = jnp.where(lo2 <= hi2, lo2, lo), jnp.where(lo2 <= hi2, hi2, hi)
    hi = jnp.maximum(lo, hi)
    # If even the velocity set is empty (|qd| > qd_max + dt u_max), brake as hard as allowed.
    u = jnp.clip(u, lo, hi)
    u = jnp.clip(u, -r.u_max, r.u_max)
    u = jnp.where(jnp.isfinite(u), u, 0.0)
    return u, ~use_sol
