"""Online surface estimation: rolling buffer, outlier gate and update (docs/scenario.md, "Estimator").

Every control step the newest laser scan is rolled into a fixed-shape buffer
of the last ``L`` points (surface-frame coordinates [m]) and a local model
s_theta is refitted to it by eq. 6 (the fits are in :mod:`jaxsf.sensing.fit`).
The same API serves the three models of :mod:`jaxsf.surface.models` (static
``kind``):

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
(``EstimatorStatus.EMPTY_SCAN``), and a fit that comes out non-finite keeps the
previous estimate (``EstimatorStatus.NONFINITE``).  With ``cfg.outlier_gate``
a new scan passes :func:`gate_scan` before it enters the buffer.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf.config import EstimatorConfig
from jaxsf.sensing.fit import (
    Buffer,
    EstimatorStatus,
    FitResult,
    clean_points,
    quadratic_cost,
    quadratic_fit,
    rbfn_cost,
    rbfn_fit,
    rbfn_initial,
    rbfn_reseed,
)
from jaxsf.sensing.laser import Scan
from jaxsf.surface import models
from jaxsf.surface.models import QuadraticParams


class EstimatorState(NamedTuple):
    """Fixed-shape estimator state (a pytree; vmap over a leading batch axis).

    params: QuadraticParams, RBFNParams or BSpline (ground truth), per ``kind``.
    buffer: :class:`Buffer` the estimate was fitted to.
    status: () int32, the :class:`EstimatorStatus` of the last update.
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


# ---------------------------------------------------------------- buffer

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


# ---------------------------------------------------------------- the estimator API

def _fit(kind: str, params, buffer: Buffer, scan: Scan, cfg: EstimatorConfig, mu=None,
         fixed_iter: bool = False) -> FitResult:
    if kind == "quadratic":
        return quadratic_fit(buffer, cfg.mu_quad if mu is None else mu)
    params = rbfn_reseed(params, buffer, scan, cfg)
    if not cfg.rbfn_restart:
        return rbfn_fit(params, buffer, cfg, mu=mu, fixed_iter=fixed_iter)
    # Warm start and cold start (the scenario's initial estimate on the newest scan); keep
    # the lower cost.  Two loops one after the other, not the pair vmapped: a
    # vmapped pair becomes batched LAPACK calls and a select-driven loop that
    # runs until both have stopped, slower on a CPU.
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
        status = jnp.where(finite, fit.status, EstimatorStatus.NONFINITE).astype(jnp.int32)
        return EstimatorState(params, buffer, status, fit.iterations, jnp.where(finite, fit.cost, state.cost),
                              state.n_gated)

    def keep(_):
        return state._replace(status=jnp.int32(EstimatorStatus.EMPTY_SCAN), iterations=jnp.int32(0))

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
    (see :func:`jaxsf.sensing.fit.rbfn_fit`); both serve gradient-based tuning."""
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
        return EstimatorState(params, buffer, jnp.int32(EstimatorStatus.GROUND_TRUTH), i0, zero, i0)
    p0 = QuadraticParams(jnp.zeros(6)) if kind == "quadratic" else rbfn_initial(scan, cfg)
    if mu is None:
        mu = cfg.mu_quad if kind == "quadratic" else cfg.mu_rbf
    cost0 = quadratic_cost(p0, buffer, mu) if kind == "quadratic" else rbfn_cost(p0, buffer, mu)
    state = EstimatorState(p0, buffer, jnp.int32(EstimatorStatus.EMPTY_SCAN), i0, cost0, i0)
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
        return state._replace(buffer=buffer, status=jnp.int32(EstimatorStatus.GROUND_TRUTH), iterations=jnp.int32(0))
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
    (probability p^5 for outlier rate p with 5 beams).  A "reject only a
    minority" rule would let every scan with 3 outliers of 5 through, and one
    such scan spoils the RBFN estimate for the 20 steps its points stay in the
    buffer.  The cost of the strict rule: an edge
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
