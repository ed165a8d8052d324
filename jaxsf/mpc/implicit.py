"""The MPC solve, differentiated implicitly at its solution (for gradient-based tuning).

``solve(st, cfg, data, warm)`` returns exactly what :func:`jaxsf.mpc.solver.solve`
returns, and its U and X carry reverse-mode gradients with respect to every
array of ``data`` (x0, the surface-model parameters, the task parameters,
the frame).  The warm start and the multipliers carry none.  The solver's
iterations are never differentiated: a ``jax.custom_vjp`` attaches the
derivative given by the implicit function theorem at the returned point.

Which optimality conditions
---------------------------
The interior-point solver stops at a point of the primal-dual barrier
system (scaled cost c F, c = obj_scale dt; w = (U, X); s the bound slacks):

    c grad_w F(w, theta) - z_l + z_u + G^T nu = 0,   G w = A_0 x0,
    z_i s_i(w) = mu_i                                  (every bound i)

with mu_i the complementarity products at the solution (~ the final barrier
parameter, 1e-10).  Holding each mu_i fixed and eliminating the z gives the
smooth system  R(y, p) = 0, y = (w, nu), whose Jacobian is the KKT matrix

    [K  G^T]    K = c Hess_ww F + Sigma,   Sigma = diag(z/s)   (primal-dual),
    [G   0 ]

K is block diagonal over stages (the cost is a sum of stage terms, no cross
terms between u_k and x_{k+1}), G is the LTI dynamics, so the adjoint
system  R_y^T a = (w_bar, 0)  is one equality-constrained LQ problem,

    min_v 1/2 v^T K v - w_bar^T v   s.t.  v_{k+1} = A v_k + B v_u,k,  v_0 = 0,

solved by :func:`jaxsf.mpc.riccati.riccati_solve`; nu is its costate.  Then
p_bar = -R_p^T a:  theta_bar = -grad_theta( v . c grad_w F(w, theta) )
(a Hessian-vector product) and  x0_bar = A^T nu_0  (x0 enters only x_1 = A x0 + B u_0).

Strongly active bounds get Sigma ~ z^2/mu >> the cost curvature, so their
component of v is ~0: the active-set derivative, without choosing a set.
Weakly active bounds (z and s both tiny) get the barrier-smoothed derivative
of the solver's own central-path point, which is what the solver returns.

Which Hessian
-------------
K uses the *true* Hessian of the Lagrangian, c Hess_x sum_k m_k e^T W e
(Gauss-Newton part plus the residual curvature, by ``jax.hessian``), not the
solver's convexified or Gauss-Newton model: the implicit function theorem
needs the true Hessian, and only then is the gradient exact (the tests
compare it with a converged unrolled Newton solve).  At a strict local
minimum the reduced Hessian is positive definite, which is exactly the
condition for every Riccati pivot to be positive.  If a pivot is
not (a saddle, a degenerate point), the adjoint falls back to the
Gauss-Newton Hessian, always positive definite: the gradient is then an
approximation, but finite.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from jaxsf.config import MPCConfig
from jaxsf.mpc import barrier, ocp as ocp_mod, riccati, solver, tasks
from jaxsf.mpc.ocp import OCPData, OCPStatic


# The name of :func:`solve`'s (solution, status, stats) for checkpoint policies.
SOLUTION_NAME = "jaxsf_mpc_solution"


def _scaled_cost(st: OCPStatic, c, data: OCPData, U, X):
    """c F(U, X; data): the solver's scaled objective, X a free variable."""
    E = ocp_mod.stage_errors(st, data, X)
    m = data.mask[:, None]
    return c * (jnp.sum(m * data.task.weights * E * E) + data.task.lam * jnp.sum(m * U * U))


def adjoint(st: OCPStatic, cfg: MPCConfig, data: OCPData, sol: solver.Solution, U_bar, X_bar,
            hessian: str = "exact"):
    """Solve the adjoint KKT system at ``sol`` for output cotangents
    (U_bar (N, 6), X_bar (N, 12)).

    Returns (v_U (N, 6), v_X (N, 12), nu_0 (12,), newton_ok ()): the adjoint
    direction, the costate of the dynamics x_1 = A x0 + B u_0, and whether the
    true-Hessian system was used (False: it was not positive definite on the
    dynamics' null space, and the Gauss-Newton one was used).  ``hessian``
    "gauss_newton" forces the latter (for comparisons)."""
    c = cfg.obj_scale * st.dt
    m = data.mask[:, None]
    act = m > 0
    sl_u, su_u, sl_x, su_x = barrier.slacks(sol.U, sol.X, ocp_mod.bounds(st.robot), data.mask)
    sig_u = jnp.where(act, sol.zl_u / sl_u + sol.zu_u / su_u, 0.0)
    sig_x = jnp.where(act, sol.zl_x / sl_x + sol.zu_x / su_x, 0.0)
    # Padding stages: R = 1 as in the solver (their inputs are pinned at 0).
    R = jnp.where(act, 2.0 * c * data.task.lam + sig_u, 1.0)
    E, Je = ocp_mod.stage_errors_and_jacobians(st, data, sol.X)
    w = data.task.weights
    H_gn = 2.0 * c * jnp.einsum("nki,nk,nkj->nij", Je, m * w, Je)

    def stage_hess(x, mk):
        f = lambda xx: c * mk * jnp.sum(w * tasks.task_errors(  # noqa: E731
            xx, st.kind, data.surf, data.frame, data.task, st.robot, st.tool) ** 2)
        H = jax.hessian(f)(x)
        return 0.5 * (H + H.T)

    Sig = jax.vmap(jnp.diag)(sig_x)
    Q_gn = H_gn + Sig
    dU_gn, dX_gn = riccati.riccati_solve(st.dt, Q_gn, -X_bar, R, -U_bar)
    if hessian == "exact":
        Q_ex = jax.vmap(stage_hess)(sol.X, data.mask) + Sig
        dU_ex, dX_ex = riccati.riccati_solve(st.dt, Q_ex, -X_bar, R, -U_bar)
        ok = jnp.all(jnp.isfinite(dU_ex)) & jnp.all(jnp.isfinite(dX_ex))
    elif hessian == "gauss_newton":
        Q_ex, dU_ex, dX_ex, ok = Q_gn, dU_gn, dX_gn, jnp.asarray(False)
    else:
        raise ValueError(f"hessian must be 'exact' or 'gauss_newton', got {hessian!r}")
    Q = jnp.where(ok, Q_ex, Q_gn)
    v_U = jnp.where(ok, dU_ex, dU_gn)
    v_X = jnp.where(ok, dX_ex, dX_gn)
    # Costates from the X rows of K v + G^T nu = X_bar:
    # nu_{k-1} = (X_bar - Q v_X)_k + A^T nu_k, nu_N = 0.
    _, lam = riccati.reduced_gradient(st.dt, jnp.zeros_like(U_bar), X_bar - jnp.einsum("nij,nj->ni", Q, v_X))
    return v_U, v_X, lam[0], ok


@partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _attach(st: OCPStatic, cfg: MPCConfig, data: OCPData, sol: solver.Solution):
    """Identity on (sol.U, sol.X); its VJP is the implicit one w.r.t. ``data``."""
    return sol.U, sol.X


def _attach_fwd(st, cfg, data, sol):
    """Forward pass of :func:`_attach`: its outputs, and (data, sol) as residuals."""
    return (sol.U, sol.X), (data, sol)


def _attach_bwd(st, cfg, res, ct):
    """Backward pass of :func:`_attach`: the cotangents of (data, sol) for
    cotangents ct = (U_bar (N, 6), X_bar (N, 12)); p_bar = -R_p^T a of the
    module docstring for ``data``, zero for ``sol``."""
    data, sol = res
    U_bar, X_bar = ct
    v_U, v_X, nu0, _ = adjoint(st, cfg, data, sol, U_bar, X_bar)
    c = cfg.obj_scale * st.dt

    def directional(d):
        gU, gX = jax.grad(_scaled_cost, argnums=(3, 4))(st, c, d, sol.U, sol.X)
        return jnp.sum(gU * v_U) + jnp.sum(gX * v_X)

    d_bar = jax.tree.map(jnp.negative, jax.grad(directional)(data))
    A, _ = ocp_mod.dynamics_matrices(st.dt)
    d_bar = d_bar._replace(x0=d_bar.x0 + A.T @ nu0)
    return d_bar, jax.tree.map(jnp.zeros_like, sol)


_attach.defvjp(_attach_fwd, _attach_bwd)


def solve(st: OCPStatic, cfg: MPCConfig, data: OCPData, warm: solver.Solution):
    """:func:`jaxsf.mpc.solver.solve` with implicit reverse-mode derivatives.

    Same arguments and results.  Only ``solution.U`` and ``solution.X`` are
    differentiable (w.r.t. ``data``); the multipliers, mu, status and stats,
    and anything through ``warm``, are constants.  The derivative is that of
    the exact solution of the barrier KKT system at the returned point (module
    docstring), so it is as good as the solve is converged: after a MAX_ITER
    or failed solve it is the derivative at a non-stationary point, i.e. an
    approximation.
    """
    sg = jax.lax.stop_gradient
    sol, status, stats = solver.solve(st, cfg, sg(data), sg(warm))
    # Named, so that a rematerialised step (jaxsf.loop.closed_loop) keeps the
    # solution from the forward pass rather than solving again.
    sol, status, stats = checkpoint_name(sg((sol, status, stats)), SOLUTION_NAME)
    U, X = _attach(st, cfg, data, sol)
    return sol._replace(U=U, X=X), status, stats
