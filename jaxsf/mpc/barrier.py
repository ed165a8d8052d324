"""The log-barrier subproblem of the interior-point SQP, and one iteration's steps.

:mod:`jaxsf.mpc.solver` describes the method and runs the loop; this module
holds what an iteration computes at an iterate of the scaled problem (cost
c F, c = obj_scale * dt; every iterate dynamically feasible and strictly
inside the bounds):

* measures: the bound slacks (:func:`slacks`), IPOPT's scaled KKT error
  E_mu (:func:`kkt_parts`, :func:`kkt_error`) and the merit function
  phi_mu = c F - mu sum log s (:func:`merit`);
* steps, in the order an iteration takes them: the barrier QP's Newton step
  (:func:`newton_step`, solved by :mod:`jaxsf.mpc.riccati`), the
  fraction-to-boundary step lengths (:func:`step_lengths`), Armijo
  backtracking (:mod:`jaxsf.mpc.linesearch`), the primal-dual update
  (:func:`take_step`) and the barrier-parameter rule (:func:`update_mu`).

Padding stages (mask 0) carry no cost, no bounds and no multipliers: their
slacks are 1, their steps exactly zero.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf.config import MPCConfig
from jaxsf.mpc import ocp as ocp_mod
from jaxsf.mpc.fused_tasks import stage_derivatives_fused
from jaxsf.mpc.ocp import NU, NX, OCPData, OCPStatic
from jaxsf.mpc.riccati import qp_step, reduced_gradient

class Solution(NamedTuple):
    """Primal-dual solution, fixed shape for a static horizon N.

    U (N, 6) inputs u_0..u_{N-1} [rad/s^2]; X (N, 12) states x_1..x_N
    (q [rad], qd [rad/s]); zl_u, zu_u (N, 6) and zl_x, zu_x (N, 12) bound
    multipliers of the scaled problem (>= 0, zero on padding stages);
    mu () the barrier parameter reached.
    """

    U: jnp.ndarray
    X: jnp.ndarray
    zl_u: jnp.ndarray
    zu_u: jnp.ndarray
    zl_x: jnp.ndarray
    zu_x: jnp.ndarray
    mu: jnp.ndarray


# IPOPT's constants (Wachter & Biegler 2006).
_KAPPA_EPS = 10.0
_KAPPA_MU = 0.2
_S_MAX = 100.0
# Multipliers are kept within [mu / (kappa_lo s), kappa_sigma mu / s];
# IPOPT uses 1e10 for both.  From below that lets a multiplier vanish while
# its slack collapses (an input pressed against a weakly active bound): the
# primal-dual Hessian z / s then badly underestimates the barrier's
# curvature mu / s^2, the Newton step moves the slack by a factor ~1e9 and
# Armijo rejects it at every length.  From above the multipliers of bounds
# that become active must be free to grow, so that side stays IPOPT's.
_KAPPA_SIGMA = 1e10
_KAPPA_LO = 1e4
# Blocked steps (primal step below _BLOCKED): see jaxsf.mpc.solver's docstring.
_BLOCKED = 0.05
_MU_RAISE = 10.0
# Fraction to boundary tau = max(0.99, 1 - mu) as IPOPT, but at most
# 1 - 1e-6: with tau = 1 - mu at mu ~ 1e-10 one step may move a slack from
# 1e-1 to 1e-11, onto a bound its multiplier does not know of; the safeguard
# then lifts that multiplier far above the cost gradient, and the next
# iterations undo the step.
_TAU_MAX = 1.0 - 1e-6
# A step fits when no input moves by more than _FIT times its box width: a
# saturated input swinging from one bound to the other moves by just under
# one width, legitimately, so the threshold keeps away from it (round-off
# there would decide between a Newton and a corrected step).
_FIT = 1.5
# Inertia correction (IPOPT's delta_w rule, Wachter & Biegler 2006, Alg. IC):
# the first correction, its floor, its growth (the first time, later) and
# its decrease from the last one; at most _DELTA_TRIES corrected solves.
_DELTA_FIRST = 1e-8
_DELTA_MIN = 1e-20
_DELTA_GROW_FIRST = 100.0
_DELTA_GROW = 8.0
_DELTA_DECREASE = 1.0 / 3.0
_DELTA_TRIES = 12


class Problem(NamedTuple):
    """One OCP as every step of its solve reads it.

    st, cfg: static structure and solver settings; data: the OCP's arrays;
    bnds: (x_lo (12,), x_hi (12,), u_lo (6,), u_hi (6,)) of
    :func:`jaxsf.mpc.ocp.bounds`; c: the cost scale obj_scale * dt [s];
    m (N, 1): the stage mask; act (N, 1) bool: m > 0; n_act () int32: the
    number of active stages (the mask's ones come first).
    """

    st: OCPStatic
    cfg: MPCConfig
    data: OCPData
    bnds: tuple
    c: float
    m: jnp.ndarray
    act: jnp.ndarray
    n_act: jnp.ndarray


def problem(st: OCPStatic, cfg: MPCConfig, data: OCPData) -> Problem:
    """The :class:`Problem` of (st, cfg, data)."""
    bnds = ocp_mod.bounds(st.robot)
    m = data.mask[:, None]
    act = m > 0
    return Problem(st, cfg, data, bnds, cfg.obj_scale * st.dt, m, act, jnp.sum(act).astype(jnp.int32))


class IPState(NamedTuple):
    """The interior-point loop's state (a fixed-shape pytree)."""

    sol: Solution  # the iterate
    E: jnp.ndarray  # (N, 5) task errors at sol.X
    J: jnp.ndarray  # (N, 5, 12) their Jacobians
    S: jnp.ndarray  # (N, 12, 12) residual curvature sum_i m w_i e_i Hess e_i at sol.X
    kkt: jnp.ndarray  # () E_0, as Stats.kkt
    stat: jnp.ndarray  # () as Stats.stationarity
    comp: jnp.ndarray  # () as Stats.complementarity
    it: jnp.ndarray  # () iterations taken
    backtracks: jnp.ndarray  # () Armijo halvings so far
    done: jnp.ndarray  # () bool: converged or non-finite (or an infeasible start)
    delta: jnp.ndarray  # () the last inertia correction (0: the exact Hessian was positive definite)


def derivatives(pb: Problem, X):
    """(E, J, S) of :class:`IPState` at X (N, 12), in one pass over the
    kinematics: the next iteration's QP needs all three at the same X.
    Under ``kkt_solver="fused"`` one Pallas kernel computes them
    (:mod:`jaxsf.mpc.fused_tasks`), else XLA (:func:`jaxsf.mpc.ocp.stage_derivatives`)."""
    if pb.cfg.kkt_solver == "fused":
        return _fused(pb, X, "ejs")
    return ocp_mod.stage_derivatives(pb.st, pb.data, X, curvature=True)


def errors(pb: Problem, X):
    """The task errors (N, 5) at X (N, 12), by the same means as :func:`derivatives`."""
    if pb.cfg.kkt_solver == "fused":
        return _fused(pb, X, "e")
    return ocp_mod.stage_errors(pb.st, pb.data, X)


def _fused(pb: Problem, X, outputs: str):
    d, st = pb.data, pb.st
    with jax.named_scope("sf_ip_derivatives"):
        return stage_derivatives_fused(st.kind, d.surf, d.frame, d.task, d.mask, X, st.robot, st.tool,
                                       outputs=outputs)


# --------------------------------------------------------------------------
# Measures at an iterate
# --------------------------------------------------------------------------

class Slacks(NamedTuple):
    """Bound slacks, > 0 at an interior point, in the units of U and X:
    lo_u = U - u_lo, hi_u = u_hi - U (N, 6); lo_x = X - x_lo, hi_x = x_hi - X
    (N, 12)."""

    lo_u: jnp.ndarray
    hi_u: jnp.ndarray
    lo_x: jnp.ndarray
    hi_x: jnp.ndarray


def slacks(U, X, bnds, mask) -> Slacks:
    """Bound slacks of inputs U (N, 6) and states X (N, 12).

    ``bnds``: (x_lo, x_hi, u_lo, u_hi) of :func:`jaxsf.mpc.ocp.bounds`;
    ``mask`` (N,): the stage mask of :class:`jaxsf.mpc.ocp.OCPData`.
    Padding stages (mask 0) have no bounds and get slack 1.0, so their
    log-barrier terms vanish.
    """
    x_lo, x_hi, u_lo, u_hi = bnds
    mu_, mx_ = mask[:, None] > 0, mask[:, None] > 0
    one = lambda a, keep: jnp.where(keep, a, 1.0)  # noqa: E731
    return Slacks(one(U - u_lo, mu_), one(u_hi - U, mu_), one(X - x_lo, mx_), one(x_hi - X, mx_))


def cost_gradients(data: OCPData, c, U, E, J):
    """Gradient of the scaled cost c F w.r.t. u_k (N, 6) and x_{k+1} (N, 12),
    from the task errors E (N, 5) and their Jacobians J (N, 5, 12) at X."""
    m = data.mask[:, None]
    gu = 2.0 * c * data.task.lam * m * U
    gx = 2.0 * c * jnp.einsum("nij,ni->nj", J, m * data.task.weights * E)
    return gu, gx


class KKTParts(NamedTuple):
    """The mu-independent parts of IPOPT's scaled KKT error."""

    stat: jnp.ndarray  # () inf-norm of the reduced gradient of the Lagrangian
    s_d: jnp.ndarray  # () IPOPT's dual scaling
    s_c: jnp.ndarray  # () IPOPT's complementarity scaling
    zs: jnp.ndarray  # (N, 36) products z * s (zero on padding stages)
    m: jnp.ndarray  # (N, 1) stage mask


def kkt_parts(dt, data: OCPData, c, sol: Solution, E, J, bnds) -> KKTParts:
    """The mu-independent parts of IPOPT's scaled KKT error at ``sol``
    (E, J at sol.X; ``bnds`` as :func:`slacks`).

    Stationarity is the inf-norm of the reduced gradient of the Lagrangian
    (the costates are the dynamics multipliers, so the state rows vanish
    exactly); primal infeasibility is zero by construction.  Scaling as
    IPOPT: s_d = max(s_max, (|lam|_1 + |z|_1)/(m + n))/s_max, s_c likewise.
    """
    m = data.mask[:, None]
    sl_u, su_u, sl_x, su_x = slacks(sol.U, sol.X, bnds, data.mask)
    gu, gx = cost_gradients(data, c, sol.U, E, J)
    gu = gu - sol.zl_u + sol.zu_u
    gx = gx - sol.zl_x + sol.zu_x
    red, lam = reduced_gradient(dt, gu, gx)
    stat = jnp.max(jnp.abs(red * m))
    zsum = (jnp.sum(sol.zl_u) + jnp.sum(sol.zu_u) + jnp.sum(sol.zl_x) + jnp.sum(sol.zu_x))
    n_act = jnp.maximum(jnp.sum(data.mask), 1.0)
    n_z = 2.0 * (NU + NX) * n_act
    n_all = (NU + 2 * NX) * n_act
    s_d = jnp.maximum(_S_MAX, (jnp.sum(jnp.abs(lam)) + zsum) / n_all) / _S_MAX
    s_c = jnp.maximum(_S_MAX, zsum / n_z) / _S_MAX
    zs = jnp.concatenate([sol.zl_u * sl_u, sol.zu_u * su_u, sol.zl_x * sl_x, sol.zu_x * su_x], axis=1)
    return KKTParts(stat, s_d, s_c, zs, m)


def kkt_error(p: KKTParts, mu):
    """E_mu = max(stat / s_d, max|z s - mu| / s_c) and the complementarity
    max|z s - mu|, both ()."""
    comp = jnp.max(jnp.abs(p.zs - mu) * p.m)
    return jnp.maximum(p.stat / p.s_d, comp / p.s_c), comp


def kkt(dt, data: OCPData, c, sol: Solution, E, J, mu, bnds):
    """IPOPT-scaled KKT error E_mu at ``sol``: (error, stationarity,
    complementarity), all () (arguments as :func:`kkt_parts`)."""
    p = kkt_parts(dt, data, c, sol, E, J, bnds)
    err, comp = kkt_error(p, mu)
    return err, p.stat, comp


def merit(data: OCPData, c, U, X, E, mu, bnds):
    """The scaled log-barrier objective phi_mu () at (U, X) with task errors
    E at X (the dynamics hold exactly, so it is an exact merit function)."""
    m = data.mask[:, None]
    sl_u, su_u, sl_x, su_x = slacks(U, X, bnds, data.mask)
    F = c * (jnp.sum(m * data.task.weights * E * E) + data.task.lam * jnp.sum(m * U * U))
    bar = (jnp.sum(jnp.log(sl_u)) + jnp.sum(jnp.log(su_u)) + jnp.sum(jnp.log(sl_x)) + jnp.sum(jnp.log(su_x)))
    return F - mu * bar


def _ftb_each(s, ds, tau):
    """Per component, the largest alpha in (0, 1] with s + alpha ds >= (1 - tau) s."""
    return jnp.minimum(1.0, jnp.where(ds < 0.0, -tau * s / jnp.where(ds < 0.0, ds, -1.0), jnp.inf))


def _ftb(s, ds, tau):
    """Largest alpha in (0, 1] with s + alpha ds >= (1 - tau) s for all components (fraction to boundary)."""
    return jnp.min(_ftb_each(s, ds, tau))


# --------------------------------------------------------------------------
# The steps of one iteration
# --------------------------------------------------------------------------

class Newton(NamedTuple):
    """The barrier QP's step at an iterate."""

    dU: jnp.ndarray  # (N, 6) input step (zero unless ok)
    dX: jnp.ndarray  # (N, 12) state step (zero unless ok)
    r: jnp.ndarray  # (N, 6) the QP's input gradient (barrier gradient of phi_mu)
    q: jnp.ndarray  # (N, 12) the QP's state gradient
    ok: jnp.ndarray  # () bool: the step is finite
    slacks: Slacks  # at the iterate
    delta: jnp.ndarray  # () the inertia correction the step took (0: none, or the Gauss-Newton Hessian)
    corrected: jnp.ndarray  # () bool: the Hessian was modified (delta > 0 or Gauss-Newton)


class Lengths(NamedTuple):
    """Step lengths by the fraction-to-boundary rule, and the multiplier steps."""

    tau: jnp.ndarray  # () fraction to boundary, min(_TAU_MAX, max(0.99, 1 - mu))
    a_p: jnp.ndarray  # () primal step length
    a_d: jnp.ndarray  # () dual step length
    dz: tuple  # (dzl_u, dzu_u, dzl_x, dzu_x): the multipliers' Newton steps, shaped as in Solution


def newton_step(pb: Problem, s: IPState) -> Newton:
    """The barrier QP at the iterate (primal-dual Hessian, barrier gradient),
    solved by :func:`jaxsf.mpc.riccati.qp_step`.  Padding stages get R = 1
    and no gradient, so their steps are exactly zero."""
    data, c, m, act, sol = pb.data, pb.c, pb.m, pb.act, s.sol
    sl = slacks(sol.U, sol.X, pb.bnds, data.mask)
    mu = sol.mu
    gu, gx = cost_gradients(data, c, sol.U, s.E, s.J)
    sig_u = sol.zl_u / sl.lo_u + sol.zu_u / sl.hi_u
    sig_x = sol.zl_x / sl.lo_x + sol.zu_x / sl.hi_x
    r = gu + m * (-mu / sl.lo_u + mu / sl.hi_u)
    q = gx + m * (-mu / sl.lo_x + mu / sl.hi_x)
    R = jnp.where(act, 2.0 * c * data.task.lam + sig_u, 1.0)
    Q_gn = 2.0 * c * jnp.einsum("nki,nk,nkj->nij", s.J, m * data.task.weights, s.J) + jax.vmap(jnp.diag)(sig_x)
    # Newton: add the residual curvature sum_i w_i e_i Hess(e_i).  The
    # Riccati pivots are the Schur complements of the reduced Hessian, so a
    # non-positive pivot (non-finite step) means it is not positive definite
    # (the surface bends the cost the wrong way): then the Hessian is
    # regularised by delta on every active stage's states and inputs, with
    # delta chosen as IPOPT chooses it, and where no such delta is found the
    # Gauss-Newton Hessian (always positive definite) is used.
    Q = Q_gn + 2.0 * c * s.S
    eye = m[:, :, None] * jnp.eye(Q.shape[-1])
    width = _FIT * (pb.bnds[3] - pb.bnds[2])

    def solve_with(delta, gauss_newton=None):
        """The step with the Hessian shifted by delta I (0.0: exact), or, where
        ``gauss_newton`` holds, with the Gauss-Newton Hessian; and whether it
        is usable: finite and, but for the Gauss-Newton step (the last
        resort), within the input box."""
        Qd, Rd = Q + delta * eye, R + delta * m
        if gauss_newton is not None:
            Qd, Rd = jnp.where(gauss_newton, Q_gn, Qd), jnp.where(gauss_newton, R, Rd)
        dU, dX = qp_step(pb.cfg, pb.st.dt, Qd, q, Rd, r, n_active=pb.n_act)
        fits = jnp.all(jnp.abs(dU) <= width)
        return dU, dX, jnp.all(jnp.isfinite(dU)) & jnp.all(jnp.isfinite(dX)) & (
            fits if gauss_newton is None else gauss_newton | fits)

    # A positive definite but nearly singular Hessian (the OCP is nearly
    # flat in u: lambda = 1e-9) gives steps far longer than the input box
    # (measured: up to ~100 widths), which follow the near-null direction,
    # not the optimum, and which the fraction-to-boundary rule then cuts to
    # ~1e-3 of their length: so delta grows until the step fits (_FIT), as
    # for an indefinite Hessian.
    dU, dX, ok = solve_with(0.0)
    grow = jnp.where(s.delta > 0, _DELTA_GROW, _DELTA_GROW_FIRST)
    first = jnp.where(s.delta > 0, jnp.maximum(_DELTA_MIN, _DELTA_DECREASE * s.delta), _DELTA_FIRST)
    # Tries k = 1.._DELTA_TRIES shift the Hessian.  The GPU path (vmapped
    # over the batch) makes the Gauss-Newton step try _DELTA_TRIES + 1 of
    # the loop, which a batch then solves only when one of its problems
    # needs it, where the branch after the loop below, vmapped, would cost
    # every iteration one more solve; run by run that branch costs nothing.
    in_loop = pb.cfg.kkt_solver == "fused"

    def next_try(c_):
        k, delta, _, _, _ = c_
        delta = jnp.where(k == 0, first, grow * delta)
        return (k + 1, delta) + solve_with(delta, (k == _DELTA_TRIES) if in_loop else None)

    k, delta, dU, dX, ok = jax.lax.while_loop(lambda c_: (~c_[4]) & (c_[0] < _DELTA_TRIES + in_loop), next_try,
                                              (jnp.asarray(0), jnp.asarray(0.0), dU, dX, ok))
    if in_loop:
        gauss_newton = k > _DELTA_TRIES
        delta = jnp.where(ok & ~gauss_newton, delta, 0.0)
        corrected = (delta > 0) | gauss_newton
    else:
        delta = jnp.where(ok, delta, 0.0)
        corrected = (delta > 0) | ~ok  # ~ok: the Gauss-Newton Hessian below
        dU, dX = jax.lax.cond(ok, lambda: (dU, dX),
                              lambda: qp_step(pb.cfg, pb.st.dt, Q_gn, q, R, r, n_active=pb.n_act))
        ok = jnp.all(jnp.isfinite(dU)) & jnp.all(jnp.isfinite(dX))
    return Newton(jnp.where(ok, dU, 0.0), jnp.where(ok, dX, 0.0), r, q, ok, sl, delta, corrected)


def step_lengths(pb: Problem, sol: Solution, nt: Newton) -> Lengths:
    """Fraction to boundary, primal and dual separately, active stages only."""
    act, sl, dU, dX = pb.act, nt.slacks, nt.dU, nt.dX
    mu = sol.mu
    tau = jnp.minimum(_TAU_MAX, jnp.maximum(0.99, 1.0 - mu))
    dUa, dXa = jnp.where(act, dU, 0.0), jnp.where(act, dX, 0.0)
    a_p = jnp.minimum(jnp.minimum(_ftb(sl.lo_u, dUa, tau), _ftb(sl.hi_u, -dUa, tau)),
                      jnp.minimum(_ftb(sl.lo_x, dXa, tau), _ftb(sl.hi_x, -dXa, tau)))
    m_ok = pb.m * nt.ok
    dz = (m_ok * (mu / sl.lo_u - sol.zl_u - sol.zl_u / sl.lo_u * dU),
          m_ok * (mu / sl.hi_u - sol.zu_u + sol.zu_u / sl.hi_u * dU),
          m_ok * (mu / sl.lo_x - sol.zl_x - sol.zl_x / sl.lo_x * dX),
          m_ok * (mu / sl.hi_x - sol.zu_x + sol.zu_x / sl.hi_x * dX))

    def ftb_z(z, dz):
        return _ftb(jnp.where(act, z, 1.0), dz, tau)

    a_d = jnp.minimum(jnp.minimum(ftb_z(sol.zl_u, dz[0]), ftb_z(sol.zu_u, dz[1])),
                      jnp.minimum(ftb_z(sol.zl_x, dz[2]), ftb_z(sol.zu_x, dz[3])))
    return Lengths(tau, a_p, a_d, dz)


def take_step(pb: Problem, sol: Solution, nt: Newton, ln: Lengths, alpha):
    """The next iterate after a primal step alpha () along the Newton step:
    (Solution, blocked ()).  ``blocked``: the fraction-to-boundary rule, not
    a failed line search, cut the primal step below _BLOCKED; then each
    multiplier takes its own fraction-to-boundary step, so those of the
    bounds that blocked the primal step reach their Newton values at once
    instead of creeping with a_d.  Multipliers are kept within
    [mu / (kappa_lo s), kappa_sigma mu / s] (IPOPT's safeguard, tighter
    from below; see _KAPPA_LO)."""
    act, mu, tau = pb.act, sol.mu, ln.tau
    U = sol.U + alpha * nt.dU
    X = sol.X + alpha * nt.dX
    blocked = ln.a_p < _BLOCKED
    sl = slacks(U, X, pb.bnds, pb.data.mask)

    def zsafe(z, dz, s):
        z = z + jnp.where(blocked, _ftb_each(z, dz, tau), ln.a_d) * dz
        return jnp.where(act, jnp.clip(z, mu / (_KAPPA_LO * s), _KAPPA_SIGMA * mu / s), 0.0)

    dz = ln.dz
    new = sol._replace(U=U, X=X, zl_u=zsafe(sol.zl_u, dz[0], sl.lo_u), zu_u=zsafe(sol.zu_u, dz[1], sl.hi_u),
                       zl_x=zsafe(sol.zl_x, dz[2], sl.lo_x), zu_x=zsafe(sol.zu_x, dz[3], sl.hi_x))
    return new, blocked


def update_mu(pb: Problem, new: Solution, parts: KKTParts, mu_prev, blocked, corrected) -> Solution:
    """The barrier parameter after an iteration (``parts`` of ``new``).

    IPOPT's monotone rule with a linear decrease, mu <- max(tol/10,
    kappa_mu mu), while E_mu <= kappa_eps mu, at most twice per iteration
    (IPOPT's inner loop), and only after a step with no inertia correction
    (``corrected`` (): one for an indefinite Hessian or a step that did not
    fit the box) or once mu <= tol.  So mu falls no faster than the barrier
    keeps the problem convex: on rough surfaces the exact Hessian is
    positive definite at the barrier solution of mu ~ 3e-8 and not at
    1e-10, and IPOPT's mu^1.5 went from one to the other in one step, after
    which the inputs of the nearly flat redundant direction bounced between
    their bounds for tens of iterations.  A blocked step means mu is too
    small for where the iterate is (a warm start far from the new optimum):
    then mu rises to at least min(mu_cold, 10 mu_prev), mu_prev the value
    the step was taken at.
    """
    for _ in range(2):
        e_mu, _ = kkt_error(parts, new.mu)
        solved = (e_mu <= _KAPPA_EPS * new.mu) & (~corrected | (new.mu <= pb.cfg.tol))
        mu_dec = jnp.maximum(pb.cfg.tol / 10.0, _KAPPA_MU * new.mu)
        new = new._replace(mu=jnp.where(solved, mu_dec, new.mu))
    raised = jnp.maximum(new.mu, jnp.minimum(pb.cfg.mu_cold, _MU_RAISE * mu_prev))
    return new._replace(mu=jnp.where(blocked, raised, new.mu))
