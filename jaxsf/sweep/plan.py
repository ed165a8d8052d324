"""The sweep's plan: which runs there are and which program holds each.

A run is a :class:`RunKey` (surface seed, model, horizon, replica).  The
runs are grouped into programs (:class:`Group`: one static loop structure
and the runs it holds), in one of two layouts that follow the backend:

* ``vmap`` (accelerators): one program for every run, each run's OCP padded
  to the largest horizon (stages beyond a run's own horizon are masked: no
  cost, no bounds, zero inputs; :func:`jaxsf.mpc.ocp.make_data`).  A vmapped
  batch costs about as much as one run, and one program is one kernel
  sequence.
* run by run (CPUs): one program per horizon bucket (:data:`BUCKET_BOUNDS`:
  the short horizons share a padded program, the long ones, where padding
  would cost most, run unpadded), each run the unbatched program in turn.

A padded run equals the unpadded one to round-off (the warm start repeats
the last active stage, :func:`jaxsf.mpc.solver.shift`).  With several
models a program holds all of them: LoopStatic.kind is "mixed" and each
run's model is data (RunParams.model, dispatched by ``lax.switch``), so the
loop is traced and compiled once per horizon set, not once per model.  Run
by run only the run's own model executes; vmapped, every model's estimator
runs for every run and is selected.
"""
from __future__ import annotations

import dataclasses
from typing import Dict, List, NamedTuple, Sequence, Tuple

from jaxsf.config import ExperimentConfig, SurfaceConfig, SweepConfig
from jaxsf.loop import closed_loop as sim
from jaxsf.surface import models as models_mod
from jaxsf.surface.spline import make_bspline

# Upper bounds of the run-by-run layout's horizon buckets: every horizon
# <= 5 shares one program (padded to the largest of them in the sweep),
# every horizon in (5, 20] another, longer horizons get one each.  On a CPU
# a program costs about as much to compile as padding N = 1 to 5 or N = 10
# to 20 adds in run time over a sweep, while padding N = 40 to 50 would cost
# more (docs/benchmarks.md).
BUCKET_BOUNDS = (5, 20)
SENSORS = ("exact", "mjx_ray")


class RunKey(NamedTuple):
    """One run: surface ``seed``, surface ``model``, MPC ``horizon`` and
    ``replica`` (0: the unperturbed run; r >= 1 starts from q_0 + d_r,
    :func:`jaxsf.config.replica_offset`)."""

    seed: int
    model: str
    horizon: int
    replica: int = 0

    @property
    def name(self) -> str:
        base = f"{self.model}_N{self.horizon:02d}_s{self.seed}"
        return base if self.replica == 0 else f"{base}_r{self.replica}"


class Group(NamedTuple):
    """One program: a static loop structure and the runs it holds."""

    static: sim.LoopStatic
    keys: Tuple[RunKey, ...]


def all_keys(sweep: SweepConfig) -> List[RunKey]:
    """Every run of the sweep, ordered by model, horizon, seed, replica."""
    return [RunKey(s, m, n, r) for m in sweep.models for n in sweep.horizons for s in sweep.seeds
            for r in range(sweep.replicas + 1)]


def horizon_buckets(horizons: Sequence[int], vmap: bool) -> List[Tuple[int, ...]]:
    """The horizons of each program, in increasing order: all in one for the
    vmapped layout; else by :data:`BUCKET_BOUNDS` (each horizon with the
    others below the same smallest bound >= it, horizons above every bound
    alone)."""
    hs = sorted(set(int(h) for h in horizons))
    if vmap:
        return [tuple(hs)] if hs else []
    out: Dict[int, List[int]] = {}
    for h in hs:
        b = min((b for b in BUCKET_BOUNDS if h <= b), default=None)
        out.setdefault(h if b is None else -b, []).append(h)
    return sorted((tuple(v) for v in out.values()), key=lambda t: t[-1])


def sensor_name(sensor: str, sweep: SweepConfig, cfg: ExperimentConfig) -> str:
    """The LoopStatic sensor name: "exact", or a registered MJX ray scene that
    holds one mesh per surface seed of the sweep (built on first use)."""
    if sensor not in SENSORS:
        raise ValueError(f"sensor must be one of {SENSORS}, got {sensor!r}")
    if sensor == "exact":
        return "exact"
    from jaxsf.mjx import sensor as mjx_sensor  # MJX only when asked for

    return mjx_sensor.register_scene(mjx_sensor.ray_scene([make_bspline(s, cfg.surface) for s in sweep.seeds]))


def program_config(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` with the fields no traced program reads set to their defaults:
    the configuration a :class:`jaxsf.loop.closed_loop.LoopStatic` holds.

    The surface enters a closed loop only as data (RunParams.spline: the
    coefficients, whose shape (nx, ny) is the program's, and h, x0, y0;
    RunParams.frame), and the run length only as the advance program's step
    count, so two sweeps that differ in the surface recipe (amplitude,
    spacing) or the duration share their programs wherever the coefficient
    shapes agree: in this process (the lru-cached programs of
    :mod:`jaxsf.sweep.execute`) and on disk (:mod:`jaxsf.sweep.programs`,
    keyed by the static).  Results do not change: records are fingerprinted
    with the full configuration (:func:`jaxsf.sweep.store.sweep_fingerprint`)."""
    # One step from t = 0: valid for every dt.
    sim = dataclasses.replace(cfg.sim, duration=cfg.sim.dt, follow_start=0.0)
    return cfg.replace(surface=SurfaceConfig(), sim=sim)


def plan(sweep: SweepConfig, cfg: ExperimentConfig, vmap: bool, plant: str = "double_integrator",
         exclude: Sequence[RunKey] = (), sensor: str = "exact", timed: bool = False) -> List[Group]:
    """The programs of the sweep's runs not in ``exclude``: one per horizon
    bucket (:func:`horizon_buckets`), each padded to the largest horizon
    among its runs, all models together (kind "mixed") when there are
    several; the statics hold :func:`program_config` of ``cfg``.  ``sensor``: "exact" or a name from :func:`sensor_name`.
    ``timed``: the loops read the wall clock around the estimator and the
    MPC (LoopStatic.timed)."""
    skip = set(exclude)
    keys = [k for k in all_keys(sweep) if k not in skip]
    cfg = program_config(cfg)
    if len(sweep.models) > 1:
        kind, kcfg = models_mod.MIXED, cfg
    else:
        kind = sweep.models[0]
        kcfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, model=kind))
    groups = []
    for hs in horizon_buckets(sweep.horizons, vmap):
        ks = [k for k in keys if k.horizon in hs]
        if ks:
            n_pad = max(k.horizon for k in ks)
            groups.append(Group(sim.LoopStatic(kind, n_pad, kcfg, plant, sensor, timed=timed), tuple(ks)))
    return groups


def sweep_tasks(sweep: SweepConfig, vmap: bool, n_steps: int = 600) -> List[SweepConfig]:
    """The sweep split into tasks of one program each (the horizons of one
    bucket, every seed and model), longest first by :func:`task_cost` of
    ``n_steps``-step runs.  Deterministic."""
    tasks = [dataclasses.replace(sweep, horizons=hs) for hs in horizon_buckets(sweep.horizons, vmap)]
    return sorted(tasks, key=lambda t: task_cost(t, n_steps), reverse=True)


def task_cost(task: SweepConfig, n_steps: int = 600) -> float:
    """Estimated cost of a task [s on one core of a CPU, roughly]: 20 s of
    compilation plus, per run, n_steps x (0.3 + 0.25 N) ms x 1.0 (quadratic)
    or 1.2 (ground truth, RBFN), + 0.5 ms per step for the RBFN's estimator,
    with N the run's own horizon (a padded run's solver iterations follow
    its active problem).  Only the order and the ratios matter."""
    def per_step_ms(model, n):
        base = 0.3 + 0.25 * n
        return {"quadratic": base, "ground_truth": 1.2 * base}.get(model, 1.2 * base + 0.5)

    runs = len(task.seeds) * (task.replicas + 1)
    return 20.0 + runs * n_steps * 1e-3 * sum(per_step_ms(m, n) for m in task.models for n in task.horizons)


def task_name(task: SweepConfig) -> str:
    """File-name id of a :func:`sweep_tasks` task, e.g. ``mixed_N10-15-20``
    (``rbfn_N10-15-20`` for a task of one model)."""
    model = task.models[0] if len(task.models) == 1 else models_mod.MIXED
    return f"{model}_N{'-'.join(str(h) for h in task.horizons)}"
