"""The closed loop (docs/scenario.md, "Closed loop") as a ``lax.scan`` over control steps.

Each 10 ms step: scan the true surface with the laser, update the estimate
(rolling buffer + fit), solve the MPC warm-started from the shifted previous
solution, apply the safe u_0 to the plant, and log the true task errors.

    loop_init(static, run)          -> LoopState
    loop_advance(static, run, s, n) -> (LoopState, StepLog stacked over n steps)
    closed_loop(static, run)        -> (LoopState, StepLog over all steps)

``static`` (:class:`LoopStatic`) holds everything that shapes the program
(model kind, padded horizon, configuration, plant); ``run``
(:class:`RunParams`) holds the arrays of one run (true surface, frame, MPC
task parameters, active horizon, noise key).  Functions are unbatched; the
sweep vmaps them.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsf import runtime
from jaxsf.config import ExperimentConfig
from jaxsf.loop import clock
from jaxsf.mpc import implicit, solver, tasks
from jaxsf.mpc.ocp import OCPStatic, make_data
from jaxsf.robot import plants
from jaxsf.sensing import estimator as estimation, laser as sensor
from jaxsf.surface import models
from jaxsf.surface.spline import BSpline, SurfaceFrame


class LoopStatic(NamedTuple):
    """Static structure of a closed loop (hashable)."""

    # surface model used by the MPC: "quadratic" | "rbfn" | "ground_truth", or
    # "mixed": the model is RunParams.model (one program serves all three)
    kind: str
    horizon: int  # padded MPC horizon N (the active one is RunParams.horizon <= N)
    cfg: ExperimentConfig
    plant: str = "double_integrator"
    # "exact" (B-spline intersection) or a name from jaxsf.mjx.sensor.register_scene
    sensor: str = "exact"
    # Reverse-mode path (gradient-based tuning): the MPC differentiated
    # implicitly (jaxsf.mpc.implicit), warm starts without gradient, the RBFN fit
    # in fixed iterations (fori_loop), each step rematerialised (jax.checkpoint)
    # so memory stays O(steps x state).  Same values as the default path.
    differentiable: bool = False
    # With differentiable: truncated backpropagation through the estimator's
    # warm start (the previous estimate).  The gradient through it is cut at
    # every step k with k % estimate_window == 0, so a step's cost reaches
    # back through at most estimate_window - 1 earlier estimates (blocks of
    # estimate_window steps); it always flows through the buffer and mu.
    # 0: never cut (the exact gradient); 1: cut at every step.  The RBFN's
    # warm-started LM chain has derivatives that grow exponentially with the
    # steps (~1e25 after 30), so its exact gradient is useless for tuning.
    estimate_window: int = 0
    # Read the wall clock around the estimator update and the MPC solve
    # (jaxsf.loop.clock), logged as StepLog.est_time / mpc_time.  Single-instance
    # times where the loop runs unbatched (the CPU sweep runs run by run).
    timed: bool = False

    @property
    def ocp(self) -> OCPStatic:
        return OCPStatic(self.kind, self.horizon, self.cfg.mpc.dt, self.cfg.robot, self.cfg.tool)


class RunParams(NamedTuple):
    """Traced parameters of one run.

    spline: the ground-truth surface (BSpline); frame: its SurfaceFrame;
    task: the MPC's TaskParams (the evaluation always uses cfg.task);
    horizon: () int, active horizon (<= LoopStatic.horizon);
    key: PRNG key for sensor noise; plant: plant parameters (None for the
    double integrator); sensor: sensor parameters (None for the exact sensor,
    the run's surface index in the scene for an mjx-ray sensor);
    faults: sensor faults (jaxsf.loop.faults.FaultParams; None: no faults, and
    the loop is the fault-free program); est_mu: optional () estimator
    regularisation mu replacing cfg.estimator's mu_quad / mu_rbf (traced,
    so it can be tuned); model: () int32 index of the run's surface model in
    :data:`jaxsf.surface.models.KINDS`, for LoopStatic.kind "mixed" (None otherwise);
    q0_offset: optional (6,) [rad] added to the start pose's joint angles
    (a replica's d_r, :func:`jaxsf.config.replica_offset`; None: none).
    """

    spline: BSpline
    frame: SurfaceFrame
    task: tasks.TaskParams
    horizon: jnp.ndarray
    key: jnp.ndarray
    plant: object = None
    sensor: object = None
    faults: object = None
    est_mu: object = None
    model: object = None
    q0_offset: object = None


class LoopState(NamedTuple):
    x: jnp.ndarray  # (12,) plant state
    est: estimation.EstimatorState
    sol: solver.Solution  # last MPC solution (warm start of the next step)
    key: jnp.ndarray
    k: jnp.ndarray  # () step counter
    ik_residual: jnp.ndarray  # () start-pose IK residual
    pstate: object = None  # plant internal state (plants.plant_init); None for the double integrator


class StepLog(NamedTuple):
    """Per-step record (stacked over steps by the scan)."""

    x: jnp.ndarray  # (12,) state x_{k+1} after the step
    u: jnp.ndarray  # (6,) applied input u_k
    e: jnp.ndarray  # (5,) true task errors e_true(x_{k+1})
    cost: jnp.ndarray  # () dt [e^T W e + lam u^T u], Table I weights
    mpc_status: jnp.ndarray  # () solver status (a SolveStatus value)
    mpc_iterations: jnp.ndarray  # ()
    mpc_kkt: jnp.ndarray  # ()
    mpc_objective: jnp.ndarray  # () the MPC's own (predicted) objective
    fallback: jnp.ndarray  # () bool, the applied input came from the fallback
    est_status: jnp.ndarray  # ()
    est_iterations: jnp.ndarray  # ()
    n_valid: jnp.ndarray  # () valid laser points this step
    tau_peak: jnp.ndarray = None  # (6,) peak |joint torque| in the step [N m], NaN without a torque model
    fault: jnp.ndarray = None  # () int32 jaxsf.loop.faults.FAULT_* bits injected into this step's scan (0: none)
    n_gated: jnp.ndarray = None  # () int32 scan points the estimator's outlier gate rejected
    est_time: jnp.ndarray = None  # () s, wall time of the estimator update (LoopStatic.timed; NaN otherwise)
    mpc_time: jnp.ndarray = None  # () s, wall time of the MPC solve (LoopStatic.timed; NaN otherwise)


def _scan(static: LoopStatic, run: RunParams, x, key):
    cfg = static.cfg
    noisy = cfg.tool.noise_sigma > 0.0
    if static.sensor != "exact":
        from jaxsf.mjx import sensor as mjx_sensor  # lazy: MJX only when asked for

        return mjx_sensor.scan(static.sensor, run.sensor, x[:6], run.frame, cfg.robot, cfg.tool,
                               key if noisy else None)
    return sensor.scan(x[:6], "ground_truth", run.spline, run.frame, cfg.robot, cfg.tool,
                       key if noisy else None)


def _faulty_scan(static: LoopStatic, run: RunParams, x, key, k):
    """_scan with ``run.faults`` applied at step ``k``: (Scan, () int32 FAULT_* bits)."""
    if run.faults is None:
        return _scan(static, run, x, key), jnp.int32(0)
    from jaxsf.loop import faults

    return faults.faulty_scan(static, run, x, key, k, _scan)


def loop_init(static: LoopStatic, run: RunParams) -> LoopState:
    """Start state (docs/scenario.md): at rest on the true surface by IK, the buffer filled
    with the first scan repeated, the first estimate, a cold MPC start."""
    runtime.require_x64()
    cfg = static.cfg
    x0, ik_res = tasks.start_state(run.spline, run.frame, cfg)
    if run.q0_offset is not None:
        x0 = x0.at[:6].add(run.q0_offset)
    key, sk = jax.random.split(run.key)
    sc, _ = _faulty_scan(static, run, x0, sk, jnp.asarray(0))
    if static.kind == models.MIXED:
        if run.model is None:
            raise ValueError("a 'mixed' loop needs RunParams.model (make_run(..., model=...))")
        gt = models.mixed_params(run.model, run.spline, cfg.estimator.n_rbf)
    else:
        gt = run.spline if static.kind == "ground_truth" else None
    est = estimation.estimator_init(static.kind, sc, cfg.estimator, params=gt, mu=run.est_mu,
                                    fixed_iter=static.differentiable)
    return LoopState(x0, est, solver.cold_solution(static.horizon), key, jnp.asarray(0), ik_res,
                     plants.plant_init(static.plant, run.plant, x0))


class Prepared(NamedTuple):
    """What a control step poses before its MPC solve (:func:`loop_prepare`)."""

    est: estimation.EstimatorState  # the estimate the MPC uses this step
    data: object  # jaxsf.mpc.ocp.OCPData of this step's OCP
    warm: solver.Solution  # its warm start: the previous solution, shifted
    key: jnp.ndarray  # the loop's PRNG key after this step's split
    n_valid: jnp.ndarray  # () valid laser points of this step's scan
    fault: jnp.ndarray  # () int32 FAULT_* bits injected into the scan
    est_time: jnp.ndarray  # () s, the estimator update's wall time (LoopStatic.timed), else NaN


def loop_prepare(static: LoopStatic, run: RunParams, s: LoopState) -> Prepared:
    """The first part of a control step: scan, estimator update and the OCP
    (measured state, estimate, warm start)."""
    cfg = static.cfg
    key, sk = jax.random.split(s.key)
    # The named scopes (sf_*) label the HLO ops by stage for profiles
    # (sims.profile_gpu trace); they change no numbers.
    with jax.named_scope("sf_sensor"):
        sc, fault = _faulty_scan(static, run, s.x, sk, s.k)
    with jax.named_scope("sf_estimate"):
        # Step 0 uses the estimate of loop_init (buffer = first scan repeated).
        prev = s.est
        if static.differentiable and static.estimate_window > 0:
            cut = s.k % static.estimate_window == 0
            prev = prev._replace(params=jax.tree.map(lambda p: jnp.where(cut, jax.lax.stop_gradient(p), p),
                                                     prev.params))

        def update(prev, sc):
            return estimation.estimator_step(static.kind, prev, sc, cfg.estimator, mu=run.est_mu,
                                             fixed_iter=static.differentiable)

        stepped, est_time = clock.timed(update, prev, sc) if static.timed else (update(prev, sc), jnp.nan)
        est = jax.tree.map(lambda a, b: jnp.where(s.k == 0, a, b), s.est, stepped)
    with jax.named_scope("sf_mpc"):
        data = make_data(s.x, est.params, run.frame, run.task, static.horizon, run.horizon)
        warm = solver.shift(s.sol, run.horizon)
        if static.differentiable:
            warm = jax.lax.stop_gradient(warm)
    return Prepared(est, data, warm, key, jnp.sum(sc.valid), fault, jnp.asarray(est_time, jnp.float64))


def loop_solve(static: LoopStatic, data, warm: solver.Solution):
    """The MPC solve of a step: (solution, status, stats, wall time [s] or
    NaN when the loop is not timed).  :func:`jaxsf.mpc.solver.solve`, or its
    implicitly differentiated form for a differentiable loop."""
    st, cfg = static.ocp, static.cfg
    with jax.named_scope("sf_mpc"):
        if static.differentiable:
            return (*implicit.solve(st, cfg.mpc, data, warm), jnp.float64(jnp.nan))

        def mpc(data, warm):
            return solver.solve(st, cfg.mpc, data, warm)

        if not static.timed:
            return (*mpc(data, warm), jnp.float64(jnp.nan))
        # The solve starts from x0 (every iterate is its rollout) and the loop
        # goes on from the solution's inputs: those two carry the clock reads.
        (sol, status, stats), t = clock.timed(
            mpc, data, warm, tie_in=lambda a, t: (a[0]._replace(x0=clock.after(t, a[0].x0)), a[1]),
            tie_out=lambda o, t: (o[0]._replace(U=clock.after(t, o[0].U)), *o[1:]))
        return sol, status, stats, jnp.asarray(t, jnp.float64)


def loop_finish(static: LoopStatic, run: RunParams, s: LoopState, p: Prepared, sol, status, stats, mpc_time):
    """The last part of a control step: the safe input, the plant and the
    step's record against the true surface; returns (next state, StepLog)."""
    cfg = static.cfg
    st = static.ocp
    with jax.named_scope("sf_mpc"):
        u, fb = solver.safe_input(st, s.x, sol, status, p.warm.U[0])
        # A failed solve is not a warm start: keep the shifted previous plan.
        sol = jax.tree.map(lambda a, b: jnp.where(fb, a, b), p.warm, sol)
    with jax.named_scope("sf_plant"):
        x_next, pstate = plants.plant_advance(static.plant, run.plant, s.pstate, s.x, u, cfg.sim.dt)
        ev = tasks.task_params(cfg.task)
        e = tasks.task_errors(x_next, "ground_truth", run.spline, run.frame, ev, cfg.robot, cfg.tool)
        if run.faults is not None:  # a surface step is part of the true surface
            from jaxsf.loop import faults

            e = faults.true_errors(run.faults, e, x_next, run.frame, cfg)
        cost = cfg.sim.dt * tasks.stage_cost(e, u, ev)
    est = p.est
    log = StepLog(x_next, u, e, cost, status, stats.iterations, stats.kkt, stats.objective, fb,
                  est.status, est.iterations, p.n_valid, plants.peak_torque(static.plant, pstate),
                  p.fault, est.n_gated, p.est_time, mpc_time)
    return LoopState(x_next, est, sol, p.key, s.k + 1, s.ik_residual, pstate), log


def loop_step(static: LoopStatic, run: RunParams, s: LoopState):
    """One control step, :func:`loop_prepare`, :func:`loop_solve` and
    :func:`loop_finish` in turn; returns (next state, StepLog)."""
    p = loop_prepare(static, run, s)
    sol, status, stats, mpc_time = loop_solve(static, p.data, p.warm)
    return loop_finish(static, run, s, p, sol, status, stats, mpc_time)


def loop_advance(static: LoopStatic, run: RunParams, s: LoopState, n_steps: int):
    """Advance ``n_steps`` (static) control steps; logs stacked on axis 0."""
    step = lambda c, _: loop_step(static, run, c)  # noqa: E731
    if static.differentiable:
        # Rematerialised in the backward pass, except the MPC's solution: the
        # implicit VJP needs only the solution, and solving again would
        # repeat the step's costliest part.
        step = jax.checkpoint(step, policy=jax.checkpoint_policies.save_only_these_names(implicit.SOLUTION_NAME))
    return jax.lax.scan(step, s, None, length=n_steps)


def closed_loop(static: LoopStatic, run: RunParams, n_steps: int | None = None):
    """A whole run: (final LoopState, StepLog with a leading axis of n_steps)."""
    n = static.cfg.sim.n_steps if n_steps is None else n_steps
    return loop_advance(static, run, loop_init(static, run), n)


def make_run(spline: BSpline, frame: SurfaceFrame, cfg: ExperimentConfig, horizon: int, seed: int = 0,
             task: tasks.TaskParams | None = None, plant=None, sensor=None, faults=None,
             model: str | None = None, q0_offset=None) -> RunParams:
    """RunParams for one run with the configuration's task parameters
    (``faults``: a jaxsf.loop.faults.FaultParams, or None for none; ``model``:
    the run's surface model for a "mixed" loop, None otherwise;
    ``q0_offset``: (6,) start offset [rad] of a replica, None for none)."""
    return RunParams(spline, frame, tasks.task_params(cfg.task) if task is None else task,
                     jnp.asarray(horizon), jax.random.PRNGKey(seed), plant, sensor, faults,
                     model=None if model is None else jnp.asarray(models.kind_index(model), jnp.int32),
                     q0_offset=None if q0_offset is None else jnp.asarray(q0_offset, jnp.float64))


class RunSummary(NamedTuple):
    """Per-run metrics of docs/scenario.md, "What is measured per run"."""

    J: jnp.ndarray  # () closed-loop objective, sum over all steps of dt [e^T W e + lam u^T u]
    J_follow: jnp.ndarray  # () the same sum over the steps k >= follow_step (t_k >= follow_start)
    rms_e: jnp.ndarray  # (5,) RMS of each true task error
    max_abs_u: jnp.ndarray  # ()
    max_abs_qd: jnp.ndarray  # ()
    max_abs_q: jnp.ndarray  # ()
    status_counts: jnp.ndarray  # (4,) steps per solver status, indexed by SolveStatus value
    fallbacks: jnp.ndarray  # () steps that applied the fallback input
    mean_iterations: jnp.ndarray  # ()
    max_iterations: jnp.ndarray  # ()
    max_kkt: jnp.ndarray  # ()
    peak_torque: jnp.ndarray  # (6,) peak |joint torque| over the run [N m] (NaN without a torque model)
    # Per-step wall times [ms] of LoopStatic.timed loops (NaN when not timed):
    # median, 95th percentile and maximum over the run's steps.
    mpc_ms: jnp.ndarray  # (3,) MPC solve
    est_ms: jnp.ndarray  # (3,) estimator update


def summarize(log: StepLog, follow_step: int) -> RunSummary:
    """Metrics from a StepLog with a leading step axis; ``follow_step``
    (static, :attr:`jaxsf.config.SimConfig.follow_step`) is the first step
    counted in J_follow."""
    codes = jnp.arange(len(solver.SolveStatus))
    return RunSummary(
        J=jnp.sum(log.cost),
        J_follow=jnp.sum(log.cost[follow_step:]),
        rms_e=jnp.sqrt(jnp.mean(log.e ** 2, axis=0)),
        max_abs_u=jnp.max(jnp.abs(log.u)),
        max_abs_qd=jnp.max(jnp.abs(log.x[:, 6:])),
        max_abs_q=jnp.max(jnp.abs(log.x[:, :6])),
        status_counts=jnp.sum(log.mpc_status[:, None] == codes[None, :], axis=0),
        fallbacks=jnp.sum(log.fallback),
        mean_iterations=jnp.mean(log.mpc_iterations.astype(jnp.float64)),
        max_iterations=jnp.max(log.mpc_iterations),
        max_kkt=jnp.max(log.mpc_kkt),
        peak_torque=(jnp.full(6, jnp.nan) if log.tau_peak is None else jnp.max(log.tau_peak, axis=0)),
        mpc_ms=_time_stats(log.mpc_time),
        est_ms=_time_stats(log.est_time),
    )


def _time_stats(t):
    """(median, p95, max) [ms] of per-step times ``t`` [s]; NaN when absent."""
    if t is None:
        return jnp.full(3, jnp.nan)
    ms = 1e3 * t
    return jnp.stack([jnp.median(ms), jnp.percentile(ms, 95.0), jnp.max(ms)])
