"""Sensor faults injected into the closed loop.

A run's faults are a *traced* pytree :class:`FaultParams` (an optional last
field ``faults`` of :class:`jaxsf.loop.closed_loop.RunParams`), so one compiled
closed loop serves every fault type and severity, and a vmapped batch mixes
them.  :class:`FaultConfig` is the validated, hashable recipe that builds it.

The faults act on every laser scan of the loop (the one of ``loop_init`` and
the one of each ``loop_step``), keyed by the step counter ``k`` and a PRNG key
derived from the run's sensor key, in this order:

1. surface step: the true surface is ``s(x, y) + step_height * [y >= step_y]``
   (surface frame).  The *exact* sensor sees it (the beams are intersected
   with the stepped surface) and the evaluation uses it: e_1 of the logged
   true errors, hence J, is measured against the stepped surface (the normal,
   e_2, is that of s except on the edge line itself, a null set).  The MPC's
   ground-truth model and the start pose use the nominal B-spline: the step
   is unmodelled and must be picked up by the estimator.  The MJX-ray sensor
   sees its fixed scene, without the step;
2. Gaussian range noise of sigma ``noise_sigma`` on every valid beam;
3. outliers: each valid beam with probability ``outlier_frac`` is off by
   +-``outlier_mag`` along the beam (random sign);
4. non-finite readings: each valid beam with probability ``nan_prob``
   becomes NaN, with probability ``inf_prob`` +inf (point and range), and
   *stays flagged valid*, as a faulty driver would report it: the estimator
   must catch it (:func:`jaxsf.sensing.fit.clean_points`);
5. misses: each valid beam with probability ``miss_prob``, and every beam
   whose true hit lies in the ``hole`` box (x_min, x_max, y_min, y_max),
   returns no point (valid False, zero point, range = laser range);
6. dropout: the scans of steps ``dropout_start .. dropout_start +
   dropout_len - 1`` are empty (no valid beam).  The scan of ``loop_init``
   counts as step 0.

With every severity zero the faulty scan equals the clean one exactly (each
perturbation is added as +0.0 or selected away).  Each step's
:data:`FAULT_*` bitmask (``StepLog.fault``) says which faults changed that
step's scan.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp

from jaxsf import validate
from jaxsf.config import ExperimentConfig
from jaxsf.robot import kinematics
from jaxsf.sensing import laser as sensor
from jaxsf.sensing.laser import Scan
from jaxsf.surface.spline import BSpline, SurfaceFrame, bspline_height

# Bits of StepLog.fault: which injected faults changed this step's scan.
FAULT_MISS = 1  # at least one beam removed (miss probability or hole)
FAULT_NONFINITE = 2  # at least one NaN/inf reading
FAULT_DROPOUT = 4  # the whole scan dropped
FAULT_OUTLIER = 8  # at least one outlier
FAULT_NOISE = 16  # noise sigma > 0 on at least one valid beam
FAULT_STEP = 32  # at least one valid beam hit the raised (y >= step_y) side of a non-zero step
FAULT_NAMES = {FAULT_MISS: "miss", FAULT_NONFINITE: "nonfinite", FAULT_DROPOUT: "dropout",
               FAULT_OUTLIER: "outlier", FAULT_NOISE: "noise", FAULT_STEP: "step"}

_FOLD = 0x9E17  # folds the sensor key into the fault key: faults never change the noise stream


class FaultParams(NamedTuple):
    """Traced fault severities of one run (all arrays; vmap over a leading axis)."""

    miss_prob: jnp.ndarray  # () per-beam probability of no return
    hole_lo: jnp.ndarray  # (2,) xy lower corner of the no-return box [m]; empty box: lo > hi
    hole_hi: jnp.ndarray  # (2,)
    nan_prob: jnp.ndarray  # () per-beam probability of a NaN reading
    inf_prob: jnp.ndarray  # () per-beam probability of a +inf reading
    dropout_start: jnp.ndarray  # () int, first dropped step
    dropout_len: jnp.ndarray  # () int, dropped steps (0: none)
    outlier_frac: jnp.ndarray  # () per-beam outlier probability
    outlier_mag: jnp.ndarray  # () [m] outlier offset along the beam
    noise_sigma: jnp.ndarray  # () [m] Gaussian range noise
    step_height: jnp.ndarray  # () [m] surface step (0: none)
    step_y: jnp.ndarray  # () [m] surface-frame y of the step edge


@dataclass(frozen=True)
class FaultConfig:
    """Validated recipe of a run's sensor faults (defaults: none).

    Every field is checked at construction; a bad value raises a ValueError
    naming the field.  :meth:`params` gives the traced :class:`FaultParams`.
    """

    miss_prob: float = 0.0
    hole: Optional[Tuple[float, ...]] = None  # (x_min, x_max, y_min, y_max) [m], surface frame
    nan_prob: float = 0.0
    inf_prob: float = 0.0
    dropout_start: int = 0  # step
    dropout_len: int = 0  # steps
    outlier_frac: float = 0.0
    outlier_mag: float = 0.05  # m
    noise_sigma: float = 0.0  # m
    step_height: float = 0.0  # m
    step_y: float = 0.0  # m

    def __post_init__(self):
        validate.probability("miss_prob", self.miss_prob)
        if self.hole is not None:
            h = validate.tuple_of("hole", self.hole, 4)
            if not (h[0] <= h[1] and h[2] <= h[3]):
                raise ValueError(f"hole must be (x_min, x_max, y_min, y_max) with min <= max, got {h}")
            object.__setattr__(self, "hole", h)
        validate.probability("nan_prob", self.nan_prob)
        validate.probability("inf_prob", self.inf_prob)
        if self.nan_prob + self.inf_prob > 1.0:
            raise ValueError(f"nan_prob + inf_prob must be <= 1, got {self.nan_prob} + {self.inf_prob}")
        validate.int_in("dropout_start", self.dropout_start, 0, 10**9)
        validate.int_in("dropout_len", self.dropout_len, 0, 10**9)
        validate.probability("outlier_frac", self.outlier_frac)
        validate.positive("outlier_mag", self.outlier_mag, strict=False, upper=1.0)
        validate.positive("noise_sigma", self.noise_sigma, strict=False, upper=0.1)
        validate.finite("step_height", self.step_height)
        if not abs(self.step_height) <= 0.2:
            raise ValueError(f"step_height must be in [-0.2, 0.2] m, got {self.step_height!r}")
        validate.finite("step_y", self.step_y)

    def params(self) -> FaultParams:
        """The traced FaultParams of this recipe (float64 / int32 arrays)."""
        f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
        if self.hole is None:
            lo, hi = (math.inf, math.inf), (-math.inf, -math.inf)  # empty: no point is inside
        else:
            lo, hi = (self.hole[0], self.hole[2]), (self.hole[1], self.hole[3])
        return FaultParams(f(self.miss_prob), f(lo), f(hi), f(self.nan_prob), f(self.inf_prob),
                           jnp.asarray(self.dropout_start, jnp.int32), jnp.asarray(self.dropout_len, jnp.int32),
                           f(self.outlier_frac), f(self.outlier_mag), f(self.noise_sigma), f(self.step_height),
                           f(self.step_y))


def no_faults() -> FaultParams:
    """FaultParams of a clean run (what :class:`FaultConfig` () gives)."""
    return FaultConfig().params()


def stack_faults(faults) -> FaultParams:
    """Stack a sequence of FaultParams (or FaultConfig) into one batched pytree."""
    ps = [f.params() if isinstance(f, FaultConfig) else f for f in faults]
    return jax.tree.map(lambda *a: jnp.stack(a), *ps)


def step_offset(fp: FaultParams, y):
    """Height the step adds to the true surface at surface-frame y [m]."""
    return jnp.where(y >= fp.step_y, fp.step_height, 0.0)


def true_height_fn(fp: FaultParams, spline: BSpline):
    """The true (stepped) surface z(x, y) the sensor and the evaluation see."""
    return lambda x, y: bspline_height(spline, x, y) + step_offset(fp, y)


def true_errors(fp: FaultParams, e, x, frame: SurfaceFrame, cfg: ExperimentConfig):
    """True task errors against the stepped surface from those against the
    B-spline, ``e`` (5,) at state ``x``: e_1 = s(p) - p_z gains the step; the
    other errors are unchanged (the step is flat off its edge)."""
    p = frame.to_surface_point(kinematics.task_position(x[:6], cfg.robot, cfg.tool))
    return e.at[0].add(step_offset(fp, p[1]))


def faulty_scan(static, run, x, key, k, clean_scan):
    """The scan of the closed loop with ``run.faults`` applied: (Scan, ()
    int32 FAULT_* bitmask).  ``static``/``run``: the loop's LoopStatic and
    RunParams; ``clean_scan(static, run, x, key)``: the loop's fault-free
    sensor, used as is for a non-exact (MJX-ray) sensor; the exact sensor is
    intersected with the stepped true surface instead, keeping the
    configuration's own noise (``tool.noise_sigma``, same key)."""
    fp, cfg = run.faults, static.cfg
    if static.sensor == "exact":
        noisy = cfg.tool.noise_sigma > 0.0
        sc = sensor.scan(x[:6], "ground_truth", run.spline, run.frame, cfg.robot, cfg.tool,
                         key if noisy else None, height_fn=true_height_fn(fp, run.spline))
    else:
        sc = clean_scan(static, run, x, key)
    return corrupt(fp, sc, x[:6], run.frame, cfg, key, k)


def corrupt(fp: FaultParams, scan: Scan, q, frame: SurfaceFrame, cfg: ExperimentConfig, key, k):
    """Apply faults 2-6 of the module docstring to ``scan`` (taken at joint
    angles ``q``, step ``k``).  Returns (Scan, () int32 FAULT_* bitmask).

    Never raises and never produces NaN except the injected readings (which
    carry valid = True on purpose); points of invalid beams are zero and their
    range is the laser range, as the sensor's own convention."""
    n = scan.valid.shape[0]
    kn, ko, ks, kf, km = jax.random.split(jax.random.fold_in(key, _FOLD), 5)
    valid = scan.valid
    _, d_w = kinematics.laser_beams(q, cfg.robot, cfg.tool)
    d_s = frame.to_surface_vector(d_w)
    hit_xy = scan.points[:, :2]  # where the clean beam hit (for the hole)

    noise = fp.noise_sigma * jax.random.normal(kn, (n,), dtype=jnp.float64)
    is_out = valid & (jax.random.uniform(ko, (n,), dtype=jnp.float64) < fp.outlier_frac)
    sign = jnp.where(jax.random.bernoulli(ks, 0.5, (n,)), 1.0, -1.0)
    dt = jnp.where(valid, noise + jnp.where(is_out, sign * fp.outlier_mag, 0.0), 0.0)
    ranges = jnp.where(valid, scan.ranges + dt, scan.ranges)
    points = jnp.where(valid[:, None], scan.points + dt[:, None] * d_s[None, :], scan.points)

    uf = jax.random.uniform(kf, (n,), dtype=jnp.float64)
    is_nan = valid & (uf < fp.nan_prob)
    is_inf = valid & ~is_nan & (uf < fp.nan_prob + fp.inf_prob)
    bad = jnp.where(is_nan, jnp.nan, jnp.inf)
    points = jnp.where((is_nan | is_inf)[:, None], bad[:, None], points)
    ranges = jnp.where(is_nan | is_inf, bad, ranges)

    in_hole = jnp.all((hit_xy >= fp.hole_lo) & (hit_xy <= fp.hole_hi), axis=1)
    missed = valid & ((jax.random.uniform(km, (n,), dtype=jnp.float64) < fp.miss_prob) | in_hole)
    dropped = (k >= fp.dropout_start) & (k < fp.dropout_start + fp.dropout_len)
    gone = missed | dropped
    valid_out = valid & ~gone
    points = jnp.where(gone[:, None], 0.0, points)
    ranges = jnp.where(gone, cfg.tool.laser_range, ranges)

    raised = valid & (hit_xy[:, 1] >= fp.step_y) & (fp.step_height != 0.0)
    flags = (jnp.where(jnp.any(missed & ~dropped), FAULT_MISS, 0)
             | jnp.where(jnp.any((is_nan | is_inf) & ~gone), FAULT_NONFINITE, 0)
             | jnp.where(dropped & jnp.any(valid), FAULT_DROPOUT, 0)
             | jnp.where(jnp.any(is_out & ~gone), FAULT_OUTLIER, 0)
             | jnp.where(jnp.any(valid_out) & (fp.noise_sigma > 0.0), FAULT_NOISE, 0)
             | jnp.where(jnp.any(raised), FAULT_STEP, 0))
    return Scan(points, valid_out, ranges), flags.astype(jnp.int32)


def fault_names(flags: int) -> Tuple[str, ...]:
    """Names of the FAULT_* bits set in ``flags``."""
    return tuple(name for bit, name in FAULT_NAMES.items() if int(flags) & bit)
