"""Batched interior-point SQP for the MPC's OCP (eq. 19), in pure JAX.

Method (FATROP's family: one Newton/QP step per barrier iteration)
-------------------------------------------------------------------
The OCP has linear time-invariant dynamics and simple bounds, so we use a
*feasible-path* primal-dual interior-point SQP:

* every iterate satisfies the dynamics exactly (states are the rollout of
  the inputs) and lies strictly inside all box bounds;
* each iteration solves the barrier QP subproblem
      min  1/2 d^T (H + Sigma) d + grad phi_mu^T d   s.t. linearised dynamics,
  with H the Hessian 2 c (J^T W J + sum_i w_i e_i Hess e_i) of the
  least-squares cost (c = obj_scale * dt), regularised by delta I where
  the reduced Hessian is not positive definite or the step is longer than
  1.5 input boxes (a nearly singular Hessian's step is as useless as an
  indefinite one's), delta chosen as IPOPT's inertia correction chooses
  it, with the Gauss-Newton part 2 c J^T W J as the last resort, and
  Sigma = z_L/s_L + z_U/s_U the primal-dual barrier Hessian, by a Riccati
  recursion over the stages (:mod:`jaxsf.mpc.riccati`: O(N) with 12 states
  and 6 inputs per stage, instead of O(N^3) dense; on a GPU as one fused
  kernel per problem, MPCConfig.kkt_solver="fused", which also computes
  the task errors and derivatives by one kernel, :mod:`jaxsf.mpc.fused_tasks`);
* globalisation: because the iterates are dynamically feasible, the log-
  barrier function phi_mu itself is an exact merit function; the step is cut
  by the fraction-to-boundary rule (IPOPT's tau = max(0.99, 1 - mu), at
  most 1 - 1e-6, so that no slack falls by more than 1e6 in one step) and
  then by Armijo backtracking on
  phi_mu.  The step is a descent direction of phi_mu (positive definite
  reduced Hessian), so the line search is well defined;
* the barrier parameter follows IPOPT's monotone (Fiacco-McCormick) rule
  with a linear decrease, mu <- max(tol/10, kappa_mu mu), once the barrier
  subproblem is solved to kappa_eps mu by a step that took no inertia
  correction (or mu <= tol), so that mu falls no faster than the barrier
  keeps the problem convex (:func:`jaxsf.mpc.barrier.update_mu`); a warm
  start begins at
  ``mu_init`` (1e-9, close to where the previous solve ended), a cold one
  at ``mu_cold``;
* blocked steps: with lambda = 1e-9 the inputs are nearly free, so where the
  optimum moves far (e.g. onto the velocity limits) the Newton step can be
  orders of magnitude too long and fraction-to-boundary cuts it to ~1e-3;
  with one dual step length for all multipliers, those of the blocking
  bounds then grow only as fast as that, and the method stalls.  When the
  fraction-to-boundary step is below 0.05 (a failed line search near the
  optimum does not count) the multipliers take per-component
  fraction-to-boundary steps (they enter only through Sigma and the merit
  function is primal, so the globalisation is unchanged) and mu is raised
  x10 (at most to mu_cold);
* termination: IPOPT's scaled KKT error E_0 (stationarity with the costates
  as dynamics multipliers, complementarity) below ``tol`` on the objective
  scaled by ``obj_scale`` (docs/scenario.md, "Convergence").  The primal
  infeasibility is zero by construction.

A solve returns ``(solution, status, stats)``; everything has fixed shape,
every loop is bounded, and under ``vmap`` one failing problem neither raises
nor changes the others.  ``safe_input`` turns any solution, failed or not,
into an input that respects |u| <= u_max and keeps |qd| <= qd_max.
"""
from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf import runtime
from jaxsf.config import MPCConfig
from jaxsf.mpc import barrier, linesearch, ocp as ocp_mod
from jaxsf.mpc.barrier import IPState, Problem, Solution
from jaxsf.mpc.ocp import NU, NX, OCPData, OCPStatic


class SolveStatus(enum.IntEnum):
    """Outcome of one solve.  Under jit a status is an integer array holding
    a member's value; ``SolveStatus(int(status))`` gives the member back.
    ``label`` is the lowercase name records use, ``message`` says what the
    status means."""

    def __new__(cls, value: int, message: str):
        member = int.__new__(cls, value)
        member._value_ = value
        member.message = message
        return member

    CONVERGED = 0, "converged: scaled KKT error below tol"
    MAX_ITER = 1, "max_iter: iteration limit reached; the iterate is interior but not converged"
    NONFINITE = 2, "nonfinite: non-finite iterate, task errors, Jacobians or KKT error"
    INFEASIBLE_START = 3, "infeasible_start: no interior start from x0 (x0 beyond what the bounds allow)"

    @property
    def label(self) -> str:
        """"converged", "max_iter", "nonfinite" or "infeasible_start"."""
        return self.name.lower()


_BOUND_PUSH = 1e-3  # relative push of the warm start into the interior


class Stats(NamedTuple):
    """Per-solve statistics, all ()."""

    iterations: jnp.ndarray  # int
    kkt: jnp.ndarray  # IPOPT-scaled E_0 of the scaled problem
    stationarity: jnp.ndarray  # inf-norm of the reduced gradient of the Lagrangian (scaled problem, not / s_d)
    complementarity: jnp.ndarray  # max |z s|
    objective: jnp.ndarray  # unscaled objective of eq. 19
    backtracks: jnp.ndarray  # total Armijo halvings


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
    """No warm start: zero inputs, states and multipliers, and mu = 0, which
    tells :func:`solve` to start at ``mu_cold`` with the multipliers on the
    central path."""
    z = lambda n: jnp.zeros((horizon, n))  # noqa: E731
    return Solution(z(NU), z(NX), z(NU), z(NU), z(NX), z(NX), jnp.asarray(0.0))


# --------------------------------------------------------------------------
# The solver: start, one interior-point iteration, the loop, the status
# --------------------------------------------------------------------------

def _start(pb: Problem, warm: Solution):
    """The first iterate: the warm start's inputs clipped into the interior,
    its multipliers kept where above the central-path value mu0 / s.
    Returns (IPState, feasible ()): without a strictly interior start
    (feasible False) the state is done."""
    st, cfg, data, act = pb.st, pb.cfg, pb.data, pb.act
    U0 = jnp.where(jnp.isfinite(warm.U) & act, warm.U, 0.0)
    U0, X0, _ = interior_rollout(st, data.x0, U0)
    U0 = jnp.where(act, U0, 0.0)
    X0 = ocp_mod.rollout(data.x0, U0, st.dt)
    x_lo, x_hi, u_lo, u_hi = pb.bnds
    feasible = (jnp.all((X0 > x_lo) & (X0 < x_hi) | ~act) & jnp.all((U0 > u_lo) & (U0 < u_hi) | ~act)
          & jnp.all(jnp.isfinite(X0)) & jnp.all(jnp.isfinite(U0)))
    # A cold start (warm.mu == 0) may sit far from the optimum with many bounds
    # becoming active: start it with a larger barrier parameter.
    mu0 = jnp.where(warm.mu > 0, cfg.mu_init, cfg.mu_cold)
    sl = barrier.slacks(U0, X0, pb.bnds, data.mask)

    def zinit(zw, s):
        zw = jnp.where(jnp.isfinite(zw), zw, 0.0)
        return jnp.where(act, jnp.maximum(zw, mu0 / s), 0.0)

    sol0 = Solution(U0, X0, zinit(warm.zl_u, sl.lo_u), zinit(warm.zu_u, sl.hi_u),
                    zinit(warm.zl_x, sl.lo_x), zinit(warm.zu_x, sl.hi_x), mu0)
    E0, J0, S0 = barrier.derivatives(pb, X0)
    kkt0, stat0, comp0 = barrier.kkt(st.dt, data, pb.c, sol0, E0, J0, 0.0, pb.bnds)
    finite0 = jnp.all(jnp.isfinite(E0)) & jnp.all(jnp.isfinite(J0)) & jnp.isfinite(kkt0)
    state0 = IPState(sol0, E0, J0, S0, kkt0, stat0, comp0, jnp.asarray(0), jnp.asarray(0),
                     (kkt0 <= cfg.tol) | ~feasible | ~finite0, jnp.asarray(0.0))
    return state0, feasible


def _iteration(pb: Problem, s: IPState) -> IPState:
    """One interior-point iteration: the barrier QP's Newton step, step
    lengths and line search, the primal-dual update, the derivatives at the
    new iterate, the barrier-parameter update and the KKT error."""
    with jax.named_scope("sf_ip_qp"):
        nt = barrier.newton_step(pb, s)
    with jax.named_scope("sf_ip_line_search"):
        ln = barrier.step_lengths(pb, s.sol, nt)
    if pb.cfg.ls_batch == 1:
        # Sequential trials evaluate the derivatives, and the accepted one's
        # are the next iteration's (linesearch.line_search_derivatives).
        with jax.named_scope("sf_ip_line_search"):
            alpha, nbt, (U, X), (E, J, S) = linesearch.line_search_derivatives(pb, s, nt, ln.a_p)
        with jax.named_scope("sf_ip_update"):
            new, blocked = barrier.take_step(pb, s.sol, nt, ln, alpha)
            new = new._replace(U=U, X=X)
    else:
        with jax.named_scope("sf_ip_line_search"):
            alpha, nbt = linesearch.line_search(pb, s, nt, ln.a_p)
        with jax.named_scope("sf_ip_update"):
            new, blocked = barrier.take_step(pb, s.sol, nt, ln, alpha)
        E, J, S = barrier.derivatives(pb, new.X)  # labelled sf_ip_derivatives (ocp.stage_derivatives)
    with jax.named_scope("sf_ip_update"):
        parts = barrier.kkt_parts(pb.st.dt, pb.data, pb.c, new, E, J, pb.bnds)
        new = barrier.update_mu(pb, new, parts, s.sol.mu, blocked, nt.corrected)
        kkt, comp = barrier.kkt_error(parts, 0.0)
        finite = (jnp.all(jnp.isfinite(new.U)) & jnp.all(jnp.isfinite(E)) & jnp.all(jnp.isfinite(J))
                  & jnp.isfinite(kkt))
    return IPState(new, E, J, S, kkt, parts.stat, comp, s.it + 1, s.backtracks + nbt,
                   (kkt <= pb.cfg.tol) | ~finite, nt.delta)


def _finish(pb: Problem, s: IPState, feasible):
    """(status, Stats) of the final state."""
    data, m = pb.data, pb.m
    finite = (jnp.all(jnp.isfinite(s.sol.U)) & jnp.all(jnp.isfinite(s.E)) & jnp.isfinite(s.kkt))
    status = jnp.where(~feasible, SolveStatus.INFEASIBLE_START,
                       jnp.where(~finite, SolveStatus.NONFINITE,
                                 jnp.where(s.kkt <= pb.cfg.tol, SolveStatus.CONVERGED, SolveStatus.MAX_ITER)))
    obj = pb.st.dt * (jnp.sum(m * data.task.weights * s.E * s.E) + data.task.lam * jnp.sum(m * s.sol.U ** 2))
    return status, Stats(s.it, s.kkt, s.stat, s.comp, obj, s.backtracks)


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
      (solution, status, stats): :class:`Solution`, () integer array holding
      a :class:`SolveStatus` value, :class:`Stats`.
    """
    runtime.require_x64()
    pb = barrier.problem(st, cfg, data)
    state0, feasible = _start(pb, warm)

    def running(s: IPState):
        return (~s.done) & (s.it < cfg.max_iter)

    s = jax.lax.while_loop(running, lambda s: _iteration(pb, s), state0)
    status, stats = _finish(pb, s, feasible)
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
    use_sol = ((status == SolveStatus.CONVERGED) | (status == SolveStatus.MAX_ITER)) & jnp.all(jnp.isfinite(sol.U[0]))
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
