"""Configuration: frozen dataclasses holding every default of ``docs/scenario.md``.

Every dataclass validates itself at construction and raises a ``ValueError``
that names the offending field and its allowed range.  Configuration objects
are hashable, so they can be passed as *static* arguments to jitted
functions; everything that must be traced (surface coefficients, weights,
states) lives in array pytrees built from them (e.g.
:class:`jaxsf.loop.closed_loop.RunParams`).  The field validators are in
:mod:`jaxsf.validate`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Tuple

from jaxsf import validate

MODEL_KINDS = ("quadratic", "rbfn", "ground_truth")
HORIZONS = (1, 2, 5, 10, 15, 20, 30, 40, 50)


def _set(obj, name, value):
    object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class RobotConfig:
    """UR10, standard DH (docs/scenario.md, "Robot"), limits of Table I, UR masses."""

    d: Tuple[float, ...] = (0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922)
    a: Tuple[float, ...] = (0.0, -0.612, -0.5723, 0.0, 0.0, 0.0)
    alpha: Tuple[float, ...] = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
    q_min: float = -2 * math.pi  # rad
    q_max: float = 2 * math.pi  # rad
    qd_max: float = 1.0  # rad/s, symmetric
    u_max: float = 1.0  # rad/s^2, symmetric (qddot_ref)
    masses: Tuple[float, ...] = (7.1, 12.7, 4.27, 2.0, 2.0, 0.365)  # kg
    torque_limits: Tuple[float, ...] = (330.0, 330.0, 150.0, 56.0, 56.0, 56.0)  # N m
    q_seed: Tuple[float, ...] = (-0.66, -2.30, -1.38, -1.03, 1.57, 0.91)  # rad

    def __post_init__(self):
        for name in ("d", "a", "alpha", "masses", "torque_limits", "q_seed"):
            _set(self, name, validate.tuple_of(name, getattr(self, name), 6))
        validate.finite("q_min", self.q_min)
        validate.finite("q_max", self.q_max)
        if not self.q_min < self.q_max:
            raise ValueError(f"q_min must be < q_max, got [{self.q_min}, {self.q_max}]")
        validate.positive("qd_max", self.qd_max)
        validate.positive("u_max", self.u_max)
        for i, m in enumerate(self.masses):
            validate.positive(f"masses[{i}]", m)
        for i, t in enumerate(self.torque_limits):
            validate.positive(f"torque_limits[{i}]", t)


@dataclass(frozen=True)
class ToolConfig:
    """Task frame and line laser (docs/scenario.md, "Frames")."""

    task_offset: float = 0.20  # m along the flange z axis
    beam_x: Tuple[float, ...] = (-0.05, -0.025, 0.0, 0.025, 0.05)  # m, task frame
    beam_y: float = 0.05  # m ahead of the task frame (direction of travel)
    beam_z: float = -0.10  # m, i.e. emitted 10 cm above the task frame
    laser_range: float = 0.40  # m
    noise_sigma: float = 0.0  # m, Gaussian range noise (0: none)

    def __post_init__(self):
        validate.finite("task_offset", self.task_offset)
        _set(self, "beam_x", validate.tuple_of("beam_x", self.beam_x))
        if len(self.beam_x) < 1:
            raise ValueError("beam_x must hold at least one beam")
        validate.finite("beam_y", self.beam_y)
        validate.finite("beam_z", self.beam_z)
        validate.positive("laser_range", self.laser_range, upper=10.0)
        validate.positive("noise_sigma", self.noise_sigma, strict=False, upper=1.0)

    @property
    def n_beams(self) -> int:
        return len(self.beam_x)


@dataclass(frozen=True)
class SurfaceConfig:
    """Ground-truth bicubic B-spline recipe and the surface frame (docs/scenario.md, "Surfaces").

    ``frame_rotation`` (row-major 3x3) and ``frame_translation`` give the
    surface frame in the world: p_world = R p_surface + t (eq. 10).
    """

    h: float = 0.2  # m knot spacing
    x0: float = 0.1  # m
    y0: float = -1.2  # m
    nx: int = 8
    ny: int = 13
    amplitude: float = 0.05  # m, half-range of the uniform coefficients
    frame_rotation: Tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    frame_translation: Tuple[float, ...] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        validate.positive("h", self.h, upper=10.0)
        validate.finite("x0", self.x0)
        validate.finite("y0", self.y0)
        validate.int_in("nx", self.nx, 1, 1000)
        validate.int_in("ny", self.ny, 1, 1000)
        validate.positive("amplitude", self.amplitude, strict=False, upper=1.0)
        _set(self, "frame_rotation", validate.tuple_of("frame_rotation", self.frame_rotation, 9))
        _set(self, "frame_translation", validate.tuple_of("frame_translation", self.frame_translation, 3))
        r = [self.frame_rotation[3 * i:3 * i + 3] for i in range(3)]
        for i in range(3):
            for j in range(3):
                dot = sum(r[k][i] * r[k][j] for k in range(3))
                if abs(dot - (1.0 if i == j else 0.0)) > 1e-9:
                    raise ValueError("frame_rotation must be a rotation matrix (orthonormal, det +1)")
        det = (r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
               - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
               + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]))
        if abs(det - 1.0) > 1e-9:
            raise ValueError("frame_rotation must be a rotation matrix (orthonormal, det +1)")


@dataclass(frozen=True)
class TaskConfig:
    """Task errors e_1..e_5 and stage cost (eqs. 13-18, 20)."""

    weights: Tuple[float, ...] = (25.0, 5.0, 5.0, 25.0, 1.0)
    lam: float = 1e-9  # input regularisation lambda
    x_ref: float = 0.7  # m, e_4
    v_ref: float = 0.25  # m/s, e_5

    def __post_init__(self):
        _set(self, "weights", validate.tuple_of("weights", self.weights, 5))
        for i, w in enumerate(self.weights):
            validate.positive(f"weights[{i}]", w, strict=False, upper=1e12)
        validate.positive("lam", self.lam, strict=False, upper=1e6)
        validate.finite("x_ref", self.x_ref)
        validate.finite("v_ref", self.v_ref)


KKT_SOLVERS = ("riccati", "fused")


@dataclass(frozen=True)
class MPCConfig:
    """OCP (eq. 19) and solver settings.

    ``tol`` is the KKT tolerance on the objective multiplied by ``obj_scale``
    (docs/scenario.md, "Convergence").  ``max_iter`` bounds the interior-point
    iterations.
    """

    horizon: int = 20
    dt: float = 0.01  # s
    tol: float = 1e-9
    obj_scale: float = 1e4
    max_iter: int = 60
    max_ls: int = 12  # backtracking steps per iteration
    # Initial barrier parameter of a warm start (scaled problem).  The shifted
    # previous solution lies near the central path of mu = tol / 10; a larger
    # start pulls it back into the interior, and the monotone rule then
    # spends about one barrier subproblem (2-5 iterations) per decade on the
    # way down.  A warm start far from the new optimum is caught by the
    # blocked-step rule, which raises mu (jaxsf.mpc.solver).
    mu_init: float = 1e-9
    mu_cold: float = 1e-1  # initial barrier parameter of a cold start
    # Linear solver of the barrier QP: "riccati" (the recursion as lax.scan
    # over the stages, the task derivatives by XLA; CPUs) or "fused" (the
    # same recursion as one Pallas/Triton kernel per problem,
    # jaxsf.mpc.fused, and the task errors and derivatives as one kernel,
    # jaxsf.mpc.fused_tasks; NVIDIA GPUs; elsewhere they run in Pallas'
    # interpreter, for checking).  Same step up to round-off.
    kkt_solver: str = "riccati"
    # Triton warps per problem of the fused Riccati kernel (speed only).
    num_warps: int = 2
    # Armijo trials evaluated side by side per line-search loop iteration
    # (speed only: the step taken is the same, the first of a_p 2^-k,
    # k = 0..max_ls - 1, that satisfies Armijo, else a_p 2^-max_ls).  1 is
    # sequential backtracking, the least work (a CPU's choice): its trials
    # evaluate the task derivatives, so the accepted one's serve the next
    # iteration (jaxsf.mpc.linesearch.line_search_derivatives); a GPU pays
    # per kernel and per loop trip, so the CLI's GPU default is 4
    # (sims.common.ls_batch).  max_ls is one pass with no loop.
    ls_batch: int = 1

    def __post_init__(self):
        validate.int_in("horizon", self.horizon, 1, 10000)
        validate.one_of("kkt_solver", self.kkt_solver, KKT_SOLVERS)
        validate.int_in("num_warps", self.num_warps, 1, 8)
        validate.one_of("num_warps", self.num_warps, (1, 2, 4, 8))  # Triton takes powers of two
        validate.positive("dt", self.dt, upper=10.0)
        validate.positive("tol", self.tol, upper=1.0)
        validate.positive("obj_scale", self.obj_scale, upper=1e12)
        validate.int_in("max_iter", self.max_iter, 1, 100000)
        validate.int_in("max_ls", self.max_ls, 1, 60)
        validate.int_in("ls_batch", self.ls_batch, 1, self.max_ls)
        validate.positive("mu_init", self.mu_init, upper=1e3)
        validate.positive("mu_cold", self.mu_cold, upper=1e3)


@dataclass(frozen=True)
class EstimatorConfig:
    """Rolling buffer and local surface model (eq. 6, docs/scenario.md, "Estimator")."""

    model: str = "rbfn"
    buffer_len: int = 100
    n_rbf: int = 5
    mu_quad: float = 1e-5
    mu_rbf: float = 0.1
    max_iter: int = 10
    eps_init: float = 10.0  # 1/m
    eps_min: float = 1.0  # 1/m, box bound on the RBF shape parameters
    eps_max: float = 50.0  # 1/m
    centre_margin: float = 0.15  # m, centres stay within the buffer's xy box grown by this
    # RBFN: also run the LM from the scenario's initial estimate placed on the newest
    # scan and keep the lower cost (escapes local minima the warm start gets
    # trapped in as the buffer moves); see jaxsf.sensing.estimator.
    rbfn_restart: bool = True
    # RBFN: floor of the LM damping scale, relative to the largest diagonal
    # entry of J^T J: every variable is damped by at least
    # lam * lm_scale_floor * max_j (J^T J)_jj (jaxsf.sensing.fit._scale).
    # Default 1e-12 (pure Marquardt scaling, the paper's method): a Gaussian
    # with a small weight a_i has small eps_i and c_i columns, is barely damped
    # in those units, and takes O(1) scaled steps driven by a gradient of
    # round-off size; with 10 warm-started trials per step the closed loop
    # amplifies a 1e-9 rad start difference (a replica, docs/scenario.md) into
    # J_follow differing by a factor of several.  A floor of 1e-3 damps such
    # weak directions, so replicas spread far less at the same median
    # J_follow and cost per step.  It does not remove the sensitivity (the
    # warm-started chain still amplifies), and the minimiser of eq. 6 is
    # unchanged: only the path to it, and so the 10-trial estimate, changes.
    lm_scale_floor: float = 1e-12
    # Outlier gate (jaxsf.sensing.estimator.gate_scan): a new point whose residual
    # against the current estimate exceeds max(gate_k * robust scale,
    # gate_floor) is not entered into the buffer, unless every point of its
    # scan disagrees (then the surface moved).  Off by default: eq. 6 as docs/scenario.md has it.
    outlier_gate: bool = False
    gate_k: float = 4.0  # multiples of 1.4826 * MAD of the buffer residuals
    gate_floor: float = 0.005  # m, smallest gate half-width

    def __post_init__(self):
        validate.one_of("model", self.model, MODEL_KINDS)
        validate.int_in("buffer_len", self.buffer_len, 1, 100000)
        validate.int_in("n_rbf", self.n_rbf, 1, 100)
        validate.positive("mu_quad", self.mu_quad, strict=False, upper=1e6)
        validate.positive("mu_rbf", self.mu_rbf, strict=False, upper=1e6)
        validate.int_in("max_iter", self.max_iter, 1, 1000)
        validate.positive("eps_init", self.eps_init, upper=1e4)
        validate.positive("eps_min", self.eps_min, upper=1e4)
        validate.positive("eps_max", self.eps_max, upper=1e4)
        if not self.eps_min <= self.eps_init <= self.eps_max:
            raise ValueError(
                f"eps_init must be in [eps_min, eps_max] = [{self.eps_min}, {self.eps_max}], got {self.eps_init}")
        validate.positive("centre_margin", self.centre_margin, strict=False, upper=10.0)
        validate.positive("lm_scale_floor", self.lm_scale_floor, upper=1.0)
        validate.boolean("rbfn_restart", self.rbfn_restart)
        validate.boolean("outlier_gate", self.outlier_gate)
        validate.positive("gate_k", self.gate_k, upper=1e6)
        validate.positive("gate_floor", self.gate_floor, strict=False, upper=10.0)


@dataclass(frozen=True)
class SimConfig:
    """Closed loop (docs/scenario.md, "Closed loop")."""

    duration: float = 6.0  # s
    dt: float = 0.01  # s
    start_xy: Tuple[float, ...] = (0.7, -0.75)  # m, surface frame
    # J_follow sums the stage costs of the steps with t_k >= follow_start [s]:
    # the following once the start from rest (e_5 = -v_ref at t = 0) is over.
    follow_start: float = 2.0

    def __post_init__(self):
        validate.positive("duration", self.duration, upper=3600.0)
        validate.positive("dt", self.dt, upper=10.0)
        _set(self, "start_xy", validate.tuple_of("start_xy", self.start_xy, 2))
        n = self.duration / self.dt
        if not math.isfinite(n) or abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(f"duration must be a positive multiple of dt={self.dt}, got {self.duration}")
        validate.finite("follow_start", self.follow_start)
        if not 0.0 <= self.follow_start < self.duration:
            raise ValueError(f"follow_start must be in [0, duration={self.duration}) s, got {self.follow_start}")

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    @property
    def follow_step(self) -> int:
        """First step k of J_follow: the smallest k with k dt >= follow_start."""
        return int(math.ceil(self.follow_start / self.dt - 1e-9))


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything one closed-loop run needs (one per experiment)."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    tool: ToolConfig = field(default_factory=ToolConfig)
    surface: SurfaceConfig = field(default_factory=SurfaceConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    def __post_init__(self):
        for name, typ in (("robot", RobotConfig), ("tool", ToolConfig), ("surface", SurfaceConfig),
                          ("task", TaskConfig), ("mpc", MPCConfig), ("estimator", EstimatorConfig),
                          ("sim", SimConfig)):
            if not isinstance(getattr(self, name), typ):
                raise ValueError(f"{name} must be a {typ.__name__}, got {type(getattr(self, name)).__name__}")
        if abs(self.mpc.dt - self.sim.dt) > 1e-15:
            raise ValueError(f"mpc.dt ({self.mpc.dt}) must equal sim.dt ({self.sim.dt})")

    def replace(self, **kw) -> "ExperimentConfig":
        return dataclasses.replace(self, **kw)


@dataclass(frozen=True)
class SweepConfig:
    """The 270-run sweep (docs/scenario.md, "The sweep")."""

    seeds: Tuple[int, ...] = tuple(range(10))
    models: Tuple[str, ...] = MODEL_KINDS
    horizons: Tuple[int, ...] = HORIZONS
    # Perturbed replicas per run (docs/scenario.md, "Sensitivity of a run to round-off"):
    # replica r = 1..replicas starts from q_0 + d_r, see replica_offset.
    replicas: int = 0

    def __post_init__(self):
        validate.int_in("replicas", self.replicas, 0, 1000)
        seeds = validate.seq("seeds", self.seeds)
        for i, s in enumerate(seeds):
            validate.int_in(f"seeds[{i}]", s, 0, 2**63 - 1)
        if not seeds:
            raise ValueError("seeds must not be empty")
        _set(self, "seeds", seeds)
        models = validate.seq("models", self.models)
        if not models:
            raise ValueError("models must not be empty")
        for m in models:
            validate.one_of("models", m, MODEL_KINDS, phrase="drawn from")
        _set(self, "models", models)
        horizons = validate.seq("horizons", self.horizons)
        if not horizons:
            raise ValueError("horizons must not be empty")
        for i, n in enumerate(horizons):
            validate.int_in(f"horizons[{i}]", n, 1, 10000)
        _set(self, "horizons", horizons)


REPLICA_SIGMA = 1e-9  # rad, standard deviation of a replica's start offset


def replica_offset(seed: int, replica: int):
    """d_r (6,) [rad]: replica ``replica`` of surface ``seed`` starts from
    q_0 + d_r, d_r = numpy.random.default_rng(1000 seed + r).normal(0, 1e-9, 6);
    replica 0 is the unperturbed run (zeros)."""
    import numpy as np

    if replica == 0:
        return np.zeros(6)
    return np.random.default_rng(1000 * seed + replica).normal(0.0, REPLICA_SIGMA, 6)


def default_config() -> ExperimentConfig:
    """The reference scenario of docs/scenario.md."""
    return ExperimentConfig()


def default_sweep() -> SweepConfig:
    """The 270-run sweep of docs/scenario.md (seeds 0..9 x 3 models x 9 horizons)."""
    return SweepConfig()
