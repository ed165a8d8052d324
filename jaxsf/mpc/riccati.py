"""Linear algebra of the MPC's OCP (eq. 19): the barrier QP and the costates.

The OCP's dynamics are the exact zero-order-hold double integrator of eq. 7,

    x_{k+1} = A x_k + B u_k,   A = [[I, dt I], [0, I]],   B = [[h I], [dt I]],
    h = dt^2 / 2,

with the state x = (q, qd) split into its position and velocity halves (6
each) and the input u (6,).  Two solves over the stages of such a problem
are needed, both O(N):

* :func:`riccati_solve`: the equality-constrained LQ problem (the barrier QP
  of one interior-point iteration, and the implicit-differentiation adjoint
  of :mod:`jaxsf.mpc.implicit`) by a backward Riccati sweep and a forward
  substitution; each stage factorises a 6 x 6 SPD matrix with
  :func:`spd_solve_small`.  :func:`qp_step` picks this or its fused GPU
  kernel (:mod:`jaxsf.mpc.fused`) by ``MPCConfig.kkt_solver``.
* :func:`reduced_gradient`: the gradient of a function of (U, X(U)) with
  respect to the inputs alone, by the costate (adjoint) recursion of the
  dynamics; the costates are the dynamics multipliers of the KKT system.

Products with A and B are written as block sums of the position and
velocity halves: a dot of a 12 x 12 matrix costs more than the fused slices
and adds, and the recursions are sequential, so those dots would be most of
their time.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsf.config import MPCConfig
from jaxsf.mpc.ocp import NU, NX


def spd_solve_small(H, rhs):
    """Solve H X = rhs for a small SPD H (n, n), n static, and rhs (n, m).

    Gauss-Jordan elimination without pivoting, written as n rank-one updates
    of the augmented matrix [H | rhs].  Under ``vmap`` this vectorises over
    the batch, where LAPACK's potrf would run once per problem (and per
    stage); each elimination is one fused whole-matrix update, so it costs
    fewer and larger kernels than an elementwise Cholesky.  The pivots are
    those of the LDL^T factorisation of H, so they are all positive exactly
    when H is positive definite, and without pivoting elimination is stable
    for SPD H.  A non-positive pivot yields NaN, which callers test for.
    Returns X (n, m).
    """
    n = H.shape[0]
    M = jnp.concatenate([H, rhs], axis=1)
    for j in range(n):
        piv = M[j, j]
        row = M[j] / jnp.where(piv > 0.0, piv, jnp.nan)
        M = (M - M[:, j:j + 1] * row[None, :]).at[j].set(row)
    return M[:, n:]


def riccati_solve(dt: float, Q, q, R, r):
    """Solve the LQ problem

        min  sum_{k=0}^{N-1} 1/2 du_k^T diag(R_k) du_k + r_k^T du_k
           + sum_{k=1}^{N}   1/2 dx_k^T Q_k dx_k + q_k^T dx_k
        s.t. dx_{k+1} = A dx_k + B du_k,  dx_0 = 0

    for the double integrator of time step ``dt`` [s] (module docstring).
    The backward sweep gives the feedback dU_k = K_k dx_k + k_k from the
    cost-to-go 1/2 dx^T P dx + p^T dx, with (B^T P = h P_q + dt P_qd for the
    row blocks P_q, P_qd of P, M A = [M_q, dt M_q + M_qd] for the column
    blocks of M, A^T M likewise on rows)

        H = B^T P B + diag(R),  G = B^T P A,  g = r + B^T p,
        K = -H^-1 G,  k = -H^-1 g,
        P <- Q + A^T P A + G^T K,  p <- q + A^T p + G^T k.

    H is the Schur complement of the reduced Hessian at each stage, so every
    pivot is positive exactly when the reduced Hessian of the problem is
    positive definite; otherwise the step is NaN (:func:`spd_solve_small`).

    Args:
      Q (N, 12, 12), q (N, 12): state curvature and gradient for x_1..x_N.
      R (N, 6) (diagonal), r (N, 6): input curvature and gradient for
        u_0..u_{N-1}.
    Returns:
      dU (N, 6), dX (N, 12): the minimiser (inputs u_0..u_{N-1}, states
      x_1..x_N).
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
    """:func:`riccati_solve` (same arguments and results) by the linear solver
    that ``cfg.kkt_solver`` names: "riccati" (this module) or "fused" (one
    Pallas kernel per problem, :func:`jaxsf.mpc.fused.riccati_solve_fused`).

    ``n_active``: None or the () number of active stages of a padded
    problem (padding as :func:`jaxsf.mpc.barrier.newton_step` builds it:
    Q = 0, q = 0, R = 1, r = 0); only the fused kernel uses it, to skip the
    padding's backward sweep (same result).  Profiles label it sf_ip_riccati
    (sims.profile_gpu).
    """
    with jax.named_scope("sf_ip_riccati"):
        if cfg.kkt_solver == "fused":
            from jaxsf.mpc.fused import riccati_solve_fused

            return riccati_solve_fused(dt, Q, q, R, r, num_warps=cfg.num_warps, n_active=n_active)
        return riccati_solve(dt, Q, q, R, r)


def reduced_gradient(dt: float, gu, gx):
    """Gradient of F(U, X(U)) with respect to the inputs alone, X(U) the
    rollout of the dynamics (time step ``dt`` [s]) from a fixed x_0.

    The costates follow the adjoint recursion lam_k = gx_k + A^T lam_{k+1},
    lam_{N+1} = 0, written with reverse cumulative sums (A^T = [[I, 0],
    [dt I, I]]), and dF/du_k = gu_k + B^T lam_{k+1}.

    Args:
      gu (N, 6): partial derivatives dF/du_k, k = 0..N-1.
      gx (N, 12): partial derivatives dF/dx_k, k = 1..N.
    Returns:
      (grad (N, 6), costates (N, 12)): row k holds dF/du_k and lam_{k+1},
      the costate of x_{k+1}, i.e. the multiplier of the dynamics
      constraint x_{k+1} = A x_k + B u_k (units of F per unit state).
    """
    gq, gqd = gx[:, :NU], gx[:, NU:]
    rc = lambda a: jnp.flip(jnp.cumsum(jnp.flip(a, 0), 0), 0)  # noqa: E731  sum_{j>=k}
    lq = rc(gq)  # lam^q_k for states x_1..x_N (index k-1)
    lq_next = jnp.concatenate([lq[1:], jnp.zeros((1, NU))], 0)  # lam^q_{k+1}
    lqd = rc(gqd + dt * lq_next)
    red = gu + 0.5 * dt * dt * lq + dt * lqd
    return red, jnp.concatenate([lq, lqd], axis=1)
