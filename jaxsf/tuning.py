"""Gradient-based tuning of the MPC weights and the estimator's mu through the closed loop.

The objective is the scenario's J (Table I weights, true task errors, summed over the
run), or J_follow (the same sum from t = follow_start on), as a function of the
*MPC's own* cost weights w_1..w_5, lambda and the estimator's regularisation
mu, all log-parametrised (:class:`TuneParams`), so every value stays positive
and Adam's steps are relative changes.

    J(theta) = sum_k dt [e_true(x_{k+1})^T W_I e_true(x_{k+1}) + lam_I u_k^T u_k]

At a long horizon the MPC already minimises (nearly) this J, so there is
little to gain; tuning pays where the horizon is short and the MPC
short-sighted (N = 5, 10).

``jax.grad`` goes through the whole closed loop (:mod:`jaxsf.loop.closed_loop` with
``LoopStatic.differentiable``): the laser (fixed Newton iterations) and the
estimator (the RBFN's 10 LM trials in a fori_loop, the quadratic's QR) are
differentiated as they run; the MPC by the implicit function theorem at its
solution (:mod:`jaxsf.mpc.implicit`), never through its iterations; the MPC's
warm start carries no gradient, the estimator's warm start one truncated to
``LoopStatic.estimate_window`` steps; each step is rematerialised in the
backward pass (``jax.checkpoint``), so memory is O(steps x loop state).

Note: J is invariant to scaling w and lambda together (the MPC's minimiser
does not change), so the gradient along log w + log lambda = const is zero:
the tuner moves the *ratios*.

Tuned values are stored as plain JSON (:func:`save_weights`) and read back
validated (:func:`load_weights`); :func:`tuned_run` puts them into a run's
:class:`~jaxsf.loop.closed_loop.RunParams` for the sweep (the MPC's task and the
estimator's mu live there; ``cfg.task`` stays Table I, the evaluation weights).
"""
from __future__ import annotations

import json
import math
import time
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf import validate
from jaxsf.config import ExperimentConfig, MODEL_KINDS, TaskConfig, replica_offset
from jaxsf.loop import closed_loop as sim
from jaxsf.mpc import tasks
from jaxsf.mpc.tasks import N_TASKS
from jaxsf.surface import spline as surfaces
from jaxsf.sweep.store import atomic_write_bytes

TRAIN_SEEDS = tuple(range(100, 110))  # docs/scenario.md: tuning trains on 100..109
EVAL_SEEDS = tuple(range(10))  # ... and reports on 0..9
FORMAT = "jaxsf.tuned_weights"
VERSION = 1


class TuneParams(NamedTuple):
    """Tuned parameters, natural logs: log_w (5,), log_lam (), log_mu ()."""

    log_w: jnp.ndarray
    log_lam: jnp.ndarray
    log_mu: jnp.ndarray


def estimator_mu(cfg: ExperimentConfig, kind: str) -> float:
    """The configuration's mu of the estimator of model ``kind`` (ground truth:
    no estimator, returns the RBFN one, which is then unused)."""
    return cfg.estimator.mu_quad if kind == "quadratic" else cfg.estimator.mu_rbf


def initial_params(cfg: ExperimentConfig, kind: str) -> TuneParams:
    """theta of the configuration (Table I weights and the scenario's mu by default)."""
    f = lambda v: jnp.log(jnp.asarray(v, dtype=jnp.float64))  # noqa: E731
    return TuneParams(f(cfg.task.weights), f(cfg.task.lam), f(estimator_mu(cfg, kind)))


def apply_params(theta: TuneParams, run: sim.RunParams) -> sim.RunParams:
    """``run`` with the MPC's weights, lambda and the estimator's mu from theta."""
    task = run.task._replace(weights=jnp.exp(theta.log_w), lam=jnp.exp(theta.log_lam))
    return run._replace(task=task, est_mu=jnp.exp(theta.log_mu))


OBJECTIVES = ("J", "J_follow")  # what tuning minimises: the whole run's J, or J_follow (t >= follow_start)


def objective_start(cfg: ExperimentConfig, objective: str, n_steps: int) -> int:
    """First step summed by ``objective`` over a run of ``n_steps``: 0 for J,
    ``cfg.sim.follow_step`` for J_follow (which must leave at least one step)."""
    validate.one_of("objective", objective, OBJECTIVES)
    if objective == "J":
        return 0
    start = cfg.sim.follow_step
    if not start < n_steps:
        raise ValueError(f"objective J_follow sums the steps from {start} (t >= {cfg.sim.follow_start} s) on: "
                         f"steps must be > {start}, got {n_steps}")
    return start


def closed_loop_cost(static: sim.LoopStatic, run: sim.RunParams, theta: TuneParams, n_steps: int,
                     start: int = 0):
    """The stage costs of one run, summed over steps start..n_steps-1 (static):
    J for start = 0, J_follow for start = follow_step; the MPC tuned by theta.

    ``static.differentiable`` must be True for reverse-mode (jax.grad); its
    value is the same either way."""
    _, log = sim.closed_loop(static, apply_params(theta, run), n_steps)
    return jnp.sum(log.cost[start:])


def make_runs(seeds: Sequence[int], cfg: ExperimentConfig, horizon: int, replicas: int = 1) -> sim.RunParams:
    """RunParams batched over ``seeds`` x replicas 0..replicas-1 (leading axis,
    seed-major), true surfaces of those seeds; replica r starts from
    q_0 + d_r (:func:`jaxsf.config.replica_offset`, replica 0 unperturbed)."""
    validate.int_in("replicas", replicas, 1)
    frame = surfaces.surface_frame(cfg.surface)
    runs = [sim.make_run(surfaces.make_bspline(int(s), cfg.surface), frame, cfg, horizon, seed=int(s),
                         q0_offset=None if replicas == 1 else replica_offset(int(s), r))
            for s in seeds for r in range(replicas)]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *runs)


def _over_devices(fn, in_specs, out_specs):
    """``fn`` run by every device of the default backend on its share of the
    runs (leading axis "runs", split evenly; one device: the whole batch).
    XLA:CPU devices run their shares on their own cores, so a CPU host with
    ``jaxsf.runtime.setup(cpu_devices=K)`` runs K runs at a time."""
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("runs",))
    mapped = jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)

    def call(theta, runs):
        b, n = jax.tree.leaves(runs)[0].shape[0], mesh.size
        if b % n:
            raise ValueError(f"runs: {b} runs do not split evenly over {n} devices; use a device count "
                             f"that divides the number of runs")
        return mapped(theta, runs)
    return call


_P = jax.sharding.PartitionSpec


def batch_costs_fn(static: sim.LoopStatic, n_steps: int) -> Callable:
    """jit((theta, runs) -> (J (B,), J_follow (B,))) of the batch of runs
    (B split over the devices, :func:`_over_devices`)."""
    start = static.cfg.sim.follow_step

    def local(theta, runs):
        def one(r):
            _, log = sim.closed_loop(static, apply_params(theta, r), n_steps)
            return jnp.sum(log.cost), jnp.sum(log.cost[start:])
        return jax.vmap(one)(runs)
    return jax.jit(_over_devices(local, (_P(), _P("runs")), (_P("runs"), _P("runs"))))


def batch_value_and_grad_fn(static: sim.LoopStatic, n_steps: int, start: int = 0) -> Callable:
    """jit((theta, runs) -> (mean cost, d mean cost / d theta, per-run cost))
    of the cost from step ``start`` (B runs split over the devices,
    :func:`_over_devices`; each device differentiates its share's sum).
    ``static`` is made differentiable here."""
    static = static._replace(differentiable=True)

    def local(theta, runs):
        def total(th):
            J = jax.vmap(lambda r: closed_loop_cost(static, r, th, n_steps, start))(runs)
            return jnp.sum(J), J
        (s, J), g = jax.value_and_grad(total, has_aux=True)(theta)
        return jax.lax.psum(s, "runs"), jax.lax.psum(g, "runs"), J

    vg = _over_devices(local, (_P(), _P("runs")), (_P(), _P(), _P("runs")))

    @jax.jit
    def f(theta, runs):
        s, g, J = vg(theta, runs)
        b = J.shape[0]
        return s / b, jax.tree.map(lambda x: x / b, g), J
    return f


# ---------------------------------------------------------------- Adam (Kingma & Ba 2015), by hand

class AdamState(NamedTuple):
    m: TuneParams  # first-moment estimate
    v: TuneParams  # second-moment estimate
    t: int  # steps taken


def adam_init(theta: TuneParams) -> AdamState:
    z = jax.tree.map(jnp.zeros_like, theta)
    return AdamState(z, z, 0)


def adam_step(theta: TuneParams, grad: TuneParams, state: AdamState, lr: float,
              b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8):
    """One Adam update with bias correction; returns (theta, state)."""
    t = state.t + 1
    m = jax.tree.map(lambda m_, g: b1 * m_ + (1.0 - b1) * g, state.m, grad)
    v = jax.tree.map(lambda v_, g: b2 * v_ + (1.0 - b2) * g * g, state.v, grad)
    c1, c2 = 1.0 - b1 ** t, 1.0 - b2 ** t
    theta = jax.tree.map(lambda p, m_, v_: p - lr * (m_ / c1) / (jnp.sqrt(v_ / c2) + eps), theta, m, v)
    return theta, AdamState(m, v, t)


class TuneResult(NamedTuple):
    theta: TuneParams  # the best iterate (lowest training objective)
    history: list  # per evaluation: dict(iter, J, J_per_run, accepted, lr, theta, grad, grad_norm, seconds, ...)
    wall_s: float  # total wall time of the tuning loop [s]
    train_s: float  # of which the training evaluations (value and gradient) [s]


def tune(vg: Callable, runs: sim.RunParams, theta0: TuneParams, iters: int, lr: float = 0.1,
         shrink: float = 0.5, progress: bool = True, desc: str = "tune", held_out: Callable | None = None,
         callback: Callable | None = None, max_seconds: float | None = None) -> TuneResult:
    """Adam with a backtracking step on the mean training objective, ``iters``
    evaluations after the one at theta0.

    ``vg``: (theta, runs) -> (mean objective, gradient, per-run objective), as
    :func:`batch_value_and_grad_fn` makes it.  Each iteration proposes one Adam
    step from the best iterate so far and evaluates the objective and its
    gradient there.  A proposal that lowers the objective is accepted (theta,
    the Adam moments and the gradient move on); one that does not is
    rejected and the step length is multiplied by ``shrink`` (0 < shrink < 1)
    for the next proposal, which starts from the same point with the same
    moments.  So the returned theta is always the best evaluated one and the
    objective never rises unnoticed: the history records every proposal.

    The loss Adam sees is J / J(theta0), which leaves the steps unchanged
    (Adam is invariant to a constant scale) but makes eps meaningful.
    ``held_out(theta) -> dict`` (e.g. held-out J and J_follow per seed) is
    recorded for theta0 and every accepted iterate.  ``progress``: a tqdm bar
    (when tqdm is installed).  ``callback(record)`` after each evaluation.
    ``max_seconds``: no new iteration starts after this much wall time."""
    validate.int_in("iters", iters, 0)
    validate.finite("lr", lr, lower=0.0, strict=True)
    if not 0.0 < shrink < 1.0:
        raise ValueError(f"shrink must be in (0, 1), got {shrink}")
    t_start = time.perf_counter()
    bar = _bar(progress, iters + 1, desc)
    history, train_s = [], 0.0
    best = state = g_best = J0 = None
    best_J, step = math.inf, lr
    for it in range(iters + 1):
        if it == 0:
            theta, cand_state = theta0, adam_init(theta0)
        else:
            theta, cand_state = adam_step(best, jax.tree.map(lambda x: x / J0, g_best), state, step)
        t0 = time.perf_counter()
        val, g, J = vg(theta, runs)
        val = float(val)
        dt = time.perf_counter() - t0
        train_s += dt
        if not (math.isfinite(val) and all(bool(jnp.all(jnp.isfinite(x))) for x in g)):
            raise FloatingPointError(f"non-finite objective or gradient at iteration {it}: {val}")
        accepted = val < best_J
        rec = dict(iter=it, J=val, J_per_run=[float(x) for x in J], accepted=accepted, lr=0.0 if it == 0 else step,
                   theta=_theta_dict(theta), grad=_theta_dict(g),
                   grad_norm=float(jnp.sqrt(sum(jnp.sum(x * x) for x in g))), seconds=dt)
        if accepted:
            best, best_J, state, g_best = theta, val, cand_state, g
            J0 = val if J0 is None else J0
            if held_out is not None:
                rec["held_out"] = held_out(theta)
        else:
            step *= shrink
        history.append(rec)
        if callback is not None:
            callback(rec)
        if bar is not None:
            bar.set_postfix(J=f"{val:.4e}", rel=f"{best_J / J0:.4f}", step=f"{step:.3g}")
            bar.update(1)
        if max_seconds is not None and time.perf_counter() - t_start > max_seconds:
            break
    if bar is not None:
        bar.close()
    return TuneResult(best, history, time.perf_counter() - t_start, train_s)


def _bar(progress: bool, total: int, desc: str):
    """A tqdm progress bar, or None (not asked for, or tqdm not installed)."""
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit="it")


def _theta_dict(theta: TuneParams) -> dict:
    return {k: np.asarray(v).tolist() for k, v in theta._asdict().items()}


# ---------------------------------------------------------------- JSON

class TunedWeights(NamedTuple):
    """Validated content of a tuned-weights file.

    task: the MPC's TaskConfig (tuned weights and lambda, the file's refs);
    estimator_mu: tuned mu of the model's estimator, or None (not tuned);
    model, horizon: what it was tuned for; meta: the remaining fields."""

    task: TaskConfig
    estimator_mu: float | None
    model: str
    horizon: int
    meta: dict


def weights_record(theta: TuneParams, model: str, horizon: int, base: TaskConfig = TaskConfig(),
                   **meta) -> dict:
    """The JSON-able dict of :func:`save_weights` (values exp(theta))."""
    return dict(format=FORMAT, version=VERSION, model=model, horizon=int(horizon),
                weights=[float(v) for v in np.exp(np.asarray(theta.log_w))],
                lam=float(np.exp(theta.log_lam)), estimator_mu=float(np.exp(theta.log_mu)),
                x_ref=float(base.x_ref), v_ref=float(base.v_ref), **meta)


def save_weights(path, theta: TuneParams, model: str, horizon: int, base: TaskConfig = TaskConfig(),
                 **meta) -> dict:
    """Write tuned values as plain JSON (atomically); ``meta`` (JSON-able) is stored alongside.
    Returns the record written."""
    rec = weights_record(theta, model, horizon, base, **meta)
    atomic_write_bytes(str(path), json.dumps(rec, indent=1, allow_nan=False).encode())
    return rec


def _field(key: str) -> str:
    """A record key's name in the validation messages."""
    return f"tuned weights: {key!r}"


def parse_weights(rec) -> TunedWeights:
    """Validate a decoded record (see :func:`load_weights`)."""
    if not isinstance(rec, dict):
        raise ValueError(f"tuned weights: expected a JSON object, got {type(rec).__name__}")
    if rec.get("format") != FORMAT or rec.get("version") != VERSION:
        raise ValueError(f"tuned weights: expected format {FORMAT!r} version {VERSION}, "
                         f"got {rec.get('format')!r} version {rec.get('version')!r}")
    model = validate.one_of(_field("model"), rec.get("model"), MODEL_KINDS)
    horizon = validate.int_in(_field("horizon"), rec.get("horizon"), 1)
    w = rec.get("weights")
    if not isinstance(w, list) or len(w) != N_TASKS:
        raise ValueError(f"tuned weights: 'weights' must be a list of {N_TASKS} numbers, got {w!r}")
    weights = tuple(validate.finite(_field(f"weights[{i}]"), x, lower=0.0) for i, x in enumerate(w))
    lam = validate.finite(_field("lam"), rec.get("lam"), lower=0.0)
    mu = rec.get("estimator_mu")
    mu = None if mu is None else validate.finite(_field("estimator_mu"), mu, lower=0.0, strict=True)
    base = TaskConfig()
    x_ref = base.x_ref if rec.get("x_ref") is None else validate.finite(_field("x_ref"), rec["x_ref"])
    v_ref = base.v_ref if rec.get("v_ref") is None else validate.finite(_field("v_ref"), rec["v_ref"])
    known = {"format", "version", "model", "horizon", "weights", "lam", "estimator_mu", "x_ref", "v_ref"}
    try:
        task = TaskConfig(weights=weights, lam=lam, x_ref=x_ref, v_ref=v_ref)
    except ValueError as e:
        raise ValueError(f"tuned weights: {e}") from e
    return TunedWeights(task, mu, model, horizon, {k: v for k, v in rec.items() if k not in known})


def load_weights(path) -> TunedWeights:
    """Read and validate a file of :func:`save_weights`.

    Raises ValueError (never KeyError/TypeError/JSONDecodeError) for a file
    that is not valid JSON, has the wrong format tag or version, an unknown
    model, a non-integer horizon, not exactly 5 weights, or a weight, lambda
    or mu that is negative, non-finite or not a number (mu must be > 0 or
    null).  OSError for a missing file passes through."""
    with open(path, "rb") as f:
        data = f.read()
    try:
        rec = json.loads(data.decode("utf-8"), parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    except ValueError as e:  # JSONDecodeError is a ValueError; NaN/Infinity literals too
        raise ValueError(f"tuned weights: {path}: not valid JSON ({e})") from e
    return parse_weights(rec)


def params_from_weights(tuned: TunedWeights, cfg: ExperimentConfig) -> TuneParams:
    """theta of a tuned file (mu: the configuration's when not tuned)."""
    mu = estimator_mu(cfg, tuned.model) if tuned.estimator_mu is None else tuned.estimator_mu
    f = lambda v: jnp.log(jnp.asarray(v, dtype=jnp.float64))  # noqa: E731
    return TuneParams(f(tuned.task.weights), f(tuned.task.lam), f(mu))


def tuned_run(run: sim.RunParams, tuned: TunedWeights, cfg: ExperimentConfig) -> sim.RunParams:
    """``run`` with the MPC (task weights, lambda, references) and the
    estimator's mu from a tuned file: how the sweep uses tuned weights.

    The tuned values go into RunParams (what the MPC uses), never into
    ``cfg.task``, which stays Table I because the closed loop evaluates J with it."""
    run = run._replace(task=tasks.task_params(tuned.task))
    return run._replace(est_mu=jnp.exp(params_from_weights(tuned, cfg).log_mu))


def evaluate(static: sim.LoopStatic, seeds: Sequence[int], thetas: Sequence[TuneParams],
             n_steps: int | None = None):
    """(J, J_follow), each (len(thetas), len(seeds)), of full closed loops (the
    fast, non-differentiable path) with the MPC tuned by each theta, against
    the true surfaces with Table I weights (``static.cfg.task`` must be Table
    I: that is the evaluation J of :mod:`jaxsf.loop.closed_loop`)."""
    f = held_out_fn(static, seeds, n_steps)
    out = [f(th) for th in thetas]
    return tuple(np.stack([np.asarray(o[k]) for o in out]) for k in ("J", "J_follow"))


def held_out_fn(static: sim.LoopStatic, seeds: Sequence[int], n_steps: int | None = None) -> Callable:
    """theta -> dict(J=[per seed], J_follow=[per seed]) of full closed loops on
    ``seeds`` (see :func:`evaluate`); the runs are built once."""
    n = static.cfg.sim.n_steps if n_steps is None else n_steps
    static = static._replace(differentiable=False)
    runs = make_runs(seeds, static.cfg, static.horizon)
    f = batch_costs_fn(static, n)

    def held_out(theta):
        J, Jf = f(theta, runs)
        return dict(J=[float(x) for x in J], J_follow=[float(x) for x in Jf])
    return held_out
