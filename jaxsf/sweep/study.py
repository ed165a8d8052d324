"""The design-space study's configurations and feasibility checks
(docs/scenario.md, "The design-space study (beyond the paper)").

A :class:`StudyCase` is one configuration of the study: a full sweep with
the surface recipe (amplitude a, knot spacing h), the joint acceleration
limit and the path speed changed from the defaults.  :func:`study_cases`
lists the scenario's 13: the nine (a, h) pairs, two acceleration limits and
two speeds at the default surfaces.  A :class:`StudyConfig` is a set of
cases with the sweep each runs (seeds, models, horizons), the cases that are
run again on fresh seeds to check the fitted heuristic, and the run length.

A configuration where the robot cannot follow is a result, not an error:
:func:`start_check` finds, before anything runs, the surfaces without a
start pose (IK residual above :data:`IK_TOL`) or without a laser point at
the start; :func:`run_failures` and :func:`infeasibility` classify the runs
of a finished sweep (the laser lost the surface, a solve fell back, a limit
exceeded, a non-finite cost).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import re
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

from jaxsf import validate
from jaxsf.config import ExperimentConfig, RobotConfig, SimConfig, SurfaceConfig, SweepConfig

PATH_LENGTH = 1.5  # m along y; a case's duration is PATH_LENGTH / v_ref
AMPLITUDES = (0.025, 0.05, 0.10)  # m
SPACINGS = (0.1, 0.2, 0.5)  # m
ACCEL_LIMITS = (0.5, 2.0)  # rad/s^2, every joint
SPEEDS = (0.125, 0.375)  # m/s
PANELS = ("surface", "accel", "speed", "probe")
VALIDATION_CASES = ("a0.1_h0.1", "a0.025_h0.5", "v0.375")
VALIDATION_SEEDS = tuple(range(1000, 1010))
# Start-pose IK residual (max-norm of position [m] and rotation error) above
# which there is no start pose: a found pose is at round-off, ~1e-16.
IK_TOL = 1e-6
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def surface_grid(amplitude: float, h: float) -> SurfaceConfig:
    """The scenario's surface recipe for amplitude ``amplitude`` [m] and knot
    spacing ``h`` [m]: X0 = 0.3 - h, nx = round(1.0 / h) + 3, Y0 = -1.0 - h,
    ny = round(2.0 / h) + 3, coefficients uniform in [-a, a] (so the support
    covers x in [0.3, 1.3], y in [-1, 1]); (0.05, 0.2) is SurfaceConfig()."""
    validate.positive("h", h, upper=1.0)
    # Rounded to 1e-12 m: 0.3 - 0.2 is 0.09999999999999998 in binary, and the
    # default sweep's x0 is 0.1 (the same surfaces to the bit, same fingerprint).
    return SurfaceConfig(h=float(h), x0=round(0.3 - h, 12), nx=round(1.0 / h) + 3, y0=round(-1.0 - h, 12),
                         ny=round(2.0 / h) + 3, amplitude=amplitude)


@dataclass(frozen=True)
class StudyCase:
    """One configuration: surface amplitude [m] and knot spacing h [m],
    acceleration limit u_max [rad/s^2, every joint], path speed v_ref [m/s];
    ``panel`` says which study dimension it belongs to ("surface": the
    (a, h) grid, "accel", "speed", "probe": outside the scenario's grid).
    ``name`` is its folder name."""

    name: str
    amplitude: float = 0.05
    h: float = 0.2
    u_max: float = 1.0
    v_ref: float = 0.25
    panel: str = "surface"

    def __post_init__(self):
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise ValueError(f"name must be a folder name of letters, digits, '.', '_', '-', got {self.name!r}")
        validate.positive("amplitude", self.amplitude, upper=1.0)
        validate.positive("h", self.h, upper=1.0)
        validate.positive("u_max", self.u_max, upper=100.0)
        validate.positive("v_ref", self.v_ref, upper=10.0)
        validate.one_of("panel", self.panel, PANELS)

    @property
    def slope(self) -> float:
        """a / h: the surface's typical slope."""
        return self.amplitude / self.h

    def preview(self, horizon: int, dt: float = 0.01) -> float:
        """v_ref N dt / h: the MPC's preview along the path in knot spacings."""
        return self.v_ref * horizon * dt / self.h

    def as_dict(self) -> Dict:
        return dataclasses.asdict(self)


def study_cases() -> Tuple[StudyCase, ...]:
    """The scenario's 13 configurations: the (a, h) grid (names like
    ``a0.05_h0.2``; that one is the default sweep), then ``u0.5``, ``u2``
    (acceleration limits) and ``v0.125``, ``v0.375`` (speeds)."""
    grid = [StudyCase(f"a{a:g}_h{h:g}", amplitude=a, h=h) for a in AMPLITUDES for h in SPACINGS]
    accel = [StudyCase(f"u{u:g}", u_max=u, panel="accel") for u in ACCEL_LIMITS]
    speed = [StudyCase(f"v{v:g}", v_ref=v, panel="speed") for v in SPEEDS]
    return tuple(grid + accel + speed)


@dataclass(frozen=True)
class StudyConfig:
    """A study: ``cases`` each run as a sweep of ``sweep`` (seeds, models,
    horizons); the cases named in ``validate`` run again on
    ``validation_seeds`` (the heuristic's check).  ``duration`` [s]: every
    run's length, None for PATH_LENGTH / v_ref per case; J_follow from
    ``follow_start`` [s]."""

    cases: Tuple[StudyCase, ...] = field(default_factory=study_cases)
    validate: Tuple[str, ...] = VALIDATION_CASES
    sweep: SweepConfig = field(default_factory=SweepConfig)
    validation_seeds: Tuple[int, ...] = VALIDATION_SEEDS
    duration: Optional[float] = None
    follow_start: float = 2.0

    def __post_init__(self):
        cases = validate.seq("cases", self.cases)
        if not cases or not all(isinstance(c, StudyCase) for c in cases):
            raise ValueError("cases must be a non-empty sequence of StudyCase")
        names = [c.name for c in cases]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"cases must have distinct names, got {dup} more than once")
        object.__setattr__(self, "cases", cases)
        val = validate.seq("validate", self.validate)
        for n in val:
            validate.one_of("validate", n, tuple(names), phrase="a case name, one of")
        object.__setattr__(self, "validate", val)
        if not isinstance(self.sweep, SweepConfig):
            raise ValueError(f"sweep must be a SweepConfig, got {type(self.sweep).__name__}")
        seeds = SweepConfig(seeds=self.validation_seeds).seeds  # validated like a sweep's seeds
        object.__setattr__(self, "validation_seeds", seeds)
        if self.duration is not None:
            validate.positive("duration", self.duration, upper=3600.0)
        validate.finite("follow_start", self.follow_start, lower=0.0)
        for c in cases:
            try:
                self.experiment(c)
            except ValueError as exc:
                raise ValueError(f"case {c.name!r}: {exc}") from None

    def case(self, name: str) -> StudyCase:
        return {c.name: c for c in self.cases}[name]

    def duration_of(self, case: StudyCase, dt: float = 0.01) -> float:
        """A run's length [s]: ``duration``, or PATH_LENGTH / v_ref rounded to whole steps."""
        if self.duration is not None:
            return self.duration
        return round(PATH_LENGTH / case.v_ref / dt) * dt

    def experiment(self, case: StudyCase, base: ExperimentConfig | None = None) -> ExperimentConfig:
        """``base`` (default: the scenario's) with the case's surface recipe
        (:func:`surface_grid`), acceleration limit, speed and run length."""
        base = ExperimentConfig() if base is None else base
        return base.replace(surface=dataclasses.replace(surface_grid(case.amplitude, case.h),
                                                        frame_rotation=base.surface.frame_rotation,
                                                        frame_translation=base.surface.frame_translation),
                            robot=dataclasses.replace(base.robot, u_max=case.u_max),
                            task=dataclasses.replace(base.task, v_ref=case.v_ref),
                            sim=dataclasses.replace(base.sim, duration=self.duration_of(case, base.sim.dt),
                                                    follow_start=self.follow_start))

    def sweep_of(self, validation: bool = False) -> SweepConfig:
        """The sweep of a case: ``sweep``, or on ``validation_seeds``."""
        return dataclasses.replace(self.sweep, seeds=self.validation_seeds) if validation else self.sweep

    def select(self, names: Sequence[str]) -> "StudyConfig":
        """The study of the cases named (in the study's order); the
        validation cases among them keep their check."""
        known = tuple(c.name for c in self.cases)
        for n in names:
            validate.one_of("configs", n, known, phrase="names of the study's configurations, one of")
        keep = tuple(c for c in self.cases if c.name in set(names))
        return dataclasses.replace(self, cases=keep, validate=tuple(n for n in self.validate if n in set(names)))


def default_study() -> StudyConfig:
    """The scenario's study: 13 cases x 270 runs, three of them checked on seeds 1000..1009."""
    return StudyConfig()


PROBE = StudyCase("a1_h0.2", amplitude=1.0, h=0.2, panel="probe")


def quick_study() -> StudyConfig:
    """A smoke study: two cases of one program (a = 0.05 and 0.10 m at
    h = 0.2 m), both checked on seeds 1000, 1001, and :data:`PROBE`, a 1 m
    amplitude surface on which surface 0 has no start pose (deliberately
    infeasible); 2 seeds, 2 horizons, 1 s runs, J_follow from 0.5 s."""
    cases = (StudyCase("a0.05_h0.2"), StudyCase("a0.1_h0.2", amplitude=0.1), PROBE)
    return StudyConfig(cases=cases, validate=("a0.05_h0.2", "a0.1_h0.2"),
                       sweep=SweepConfig(seeds=(0, 1), horizons=(1, 5)), validation_seeds=(1000, 1001),
                       duration=1.0, follow_start=0.5)


@functools.lru_cache(maxsize=16)
def _start_program(cfg: ExperimentConfig):
    import jax

    from jaxsf.mpc import tasks
    from jaxsf.sensing import laser

    def one(spline, frame):
        x0, res = tasks.start_state(spline, frame, cfg)
        scan = laser.scan(x0[:6], "ground_truth", spline, frame, cfg.robot, cfg.tool, None)
        return res, scan.valid.sum()

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def start_check(cfg: ExperimentConfig, seeds: Sequence[int]) -> List[Dict]:
    """Per surface seed, before any run: {seed, ik_residual (the start
    pose's IK residual, max-norm [m, rad]), laser_points (points of the
    first scan from that pose)}.  One small jitted program on the CPU for
    all seeds (its static: the robot, tool and start point only)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxsf.surface.spline import make_bspline, surface_frame
    from jaxsf.sweep.execute import on_host

    key = ExperimentConfig(robot=cfg.robot, tool=cfg.tool, sim=SimConfig(start_xy=cfg.sim.start_xy))
    with on_host():
        splines = jax.tree.map(lambda *a: jnp.stack(a), *[make_bspline(s, cfg.surface) for s in seeds])
        res, pts = _start_program(key)(splines, surface_frame(cfg.surface))
        res, pts = np.asarray(res), np.asarray(pts)
    return [{"seed": int(s), "ik_residual": float(r), "laser_points": int(p)} for s, r, p in zip(seeds, res, pts)]


def start_problem(checks: Sequence[Dict]) -> Optional[str]:
    """Why the robot cannot start on these surfaces (:func:`start_check`
    rows), or None when every one has a start pose and a laser point."""
    bad_ik = [c for c in checks if not c["ik_residual"] <= IK_TOL]
    blind = [c for c in checks if c["laser_points"] == 0 and c not in bad_ik]
    parts = []
    if bad_ik:
        worst = max(c["ik_residual"] for c in bad_ik)
        parts.append(f"no start pose on surface{'s' if len(bad_ik) > 1 else ''} "
                     f"{', '.join(str(c['seed']) for c in bad_ik)} of {len(checks)} "
                     f"(IK residual up to {worst:.2g}, limit {IK_TOL:g})")
    if blind:
        parts.append(f"laser out of range at the start on surface{'s' if len(blind) > 1 else ''} "
                     f"{', '.join(str(c['seed']) for c in blind)}")
    return "; ".join(parts) or None


FAILURES = ("laser_lost", "fallback", "not_converged", "limits", "nonfinite")
_LIMIT_SLACK = 1e-9  # rad/s^2, rad/s: the bounds hold to round-off


def run_failures(rec: Dict, robot: RobotConfig) -> List[str]:
    """The :data:`FAILURES` of one run record: the laser saw no point on
    some step (``blind_steps``), a solve fell back or did not converge, |u|
    or |qdot| beyond ``robot``'s limits, a non-finite J."""
    out = []
    if (rec.get("blind_steps") or 0) > 0:
        out.append("laser_lost")
    if rec["fallbacks"] > 0:
        out.append("fallback")
    if rec["status_counts"][0] < sum(rec["status_counts"]):
        out.append("not_converged")
    if rec["max_abs_u"] > robot.u_max + _LIMIT_SLACK or rec["max_abs_qd"] > robot.qd_max + _LIMIT_SLACK:
        out.append("limits")
    if not (math.isfinite(rec["J"]) and math.isfinite(rec["J_follow"])):
        out.append("nonfinite")
    return out


# A configuration cannot follow when more than this fraction of its runs
# failed in one way; below it the failed runs are counted per row (a few
# runs on rough surfaces that lose the laser for a step are a property of
# those surfaces, not of the configuration).
MAX_FAILED_FRACTION = 0.1
_WHY = {"laser_lost": "the laser lost the surface", "limits": "a limit was exceeded",
        "nonfinite": "the cost became non-finite"}


def failure_verdict(counts: Dict[str, int], n_runs: int) -> Optional[str]:
    """Why the robot cannot follow, from the per-failure run counts of a
    finished sweep of ``n_runs`` runs, or None: more than
    :data:`MAX_FAILED_FRACTION` of the runs lost the laser's sight of the
    surface, exceeded a limit or ended with a non-finite cost."""
    parts = [f"{_WHY[f]} in {counts.get(f, 0)} of {n_runs} runs" for f in _WHY
             if counts.get(f, 0) > MAX_FAILED_FRACTION * n_runs]
    return "; ".join(parts) or None


def infeasibility(records: Sequence[Dict], robot: RobotConfig) -> Optional[str]:
    """:func:`failure_verdict` of the run records of a finished sweep.  (A
    solve that falls back is counted per row, not a verdict: the safe input
    keeps the run going.)"""
    counts = {f: 0 for f in FAILURES}
    for r in records:
        for f in run_failures(r, robot):
            counts[f] += 1
    return failure_verdict(counts, len(records))
