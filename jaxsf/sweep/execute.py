"""The sweep: many closed loops (surfaces x models x horizons) in one call.

Recipe::

    groups = plan(sweep_cfg, strategy)          # batches: per model ("pad"), per model and horizon
                                                # ("group") or horizon bucket ("bucket")
    runs   = build_runs(group, cfg)             # stacked RunParams per group
    states, advance = _programs(groups, runs)   # one init + one advance program per group
    for chunk in time chunks:                   # progress bar + atomic checkpoint
        states, logs = advance(runs, states)
    results = summaries(logs)                   # per-run metrics -> CSV / JSON

Horizons: ``strategy="pad"`` solves every run of a model as an N_max-stage
OCP whose stages beyond its own horizon are masked (no cost, no bounds, zero
inputs; see :func:`jaxsf.mpc.ocp.make_data`), so one batch holds all nine
horizons and one program is compiled per model: the choice for a GPU, where
a vmapped batch costs about as much as one run and fewer programs mean fewer
sequential kernel chains.  ``strategy="group"`` compiles one program per
(model, horizon): no padded flops, but 27 compilations.  ``strategy="bucket"``
(the CPU default, :func:`default_strategy`) is in between: short horizons
share a padded program (:data:`BUCKET_BOUNDS`), long ones, where padding
would cost most, get their own.  A padded run equals the unpadded one to
round-off (the warm start repeats the last active stage,
:func:`jaxsf.mpc.solver.shift`).

Models: with ``mixed`` (the default for several models, :func:`default_mixed`)
a group holds the runs of all three models, its LoopStatic kind is "mixed"
and each run's model is data (RunParams.model; :mod:`jaxsf.surface.models` and
:mod:`jaxsf.sensing.estimator` dispatch by ``lax.switch``), so the solver and the
loop are traced and compiled once per horizon set instead of once per model
and horizon set.  Run by run (``lanes=1``, CPU) the switch index is
unbatched and only the run's own model executes: the cold sweep on a 2-core
x86_64 CPU compiles 5 programs, not 15 (384.4 -> 286.7 s with the elemental
emitter of jaxsf/__init__.py).  Vmapped (GPU) every model's estimator and
surface run for every run and are selected, but the one 270-run program
still beats three 90-run ones: on one NVIDIA H200 82.9 s against 142.5 s
(wider batches cost little more per kernel, and one program compiles).

Inside a group the runs are either vmapped (``lanes=0``, GPU) or mapped one
after another with ``lax.map`` (``lanes=1``, CPU: a vmapped solver loop runs
until its slowest lane converges and its batched ops vectorise poorly); see
:func:`batched`.  Each group's batch is split over ``jax.devices()`` with
``shard_map`` (every device runs its own runs and its own solver loops, so
results do not depend on how the runs are split); several processes can
share one output folder, each running a share of the groups
(:func:`sweep_tasks`, the ``--workers`` option of :mod:`sims.sweep`).
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
import tempfile
from concurrent.futures import ThreadPoolExecutor
from typing import Dict, List, NamedTuple, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.config import ExperimentConfig, SweepConfig, replica_offset
from jaxsf.loop import closed_loop as sim
from jaxsf.mpc import solver
from jaxsf.surface import models as models_mod
from jaxsf.surface.spline import make_bspline, surface_frame

STRATEGIES = ("pad", "group", "bucket")

# Upper bounds of the horizon buckets of strategy "bucket": every horizon
# <= 5 shares one program (padded to the largest of them in the sweep),
# every horizon in (5, 20] another; longer horizons get one each.  Measured
# on a 2-core x86_64 CPU, a program costs 13-20 s to compile, about what
# padding N = 10 to 20 or N = 1 to 5 adds in run time over 10 runs, while
# padding N = 40 to 50 would add ~25 s (docstring of sims.sweep).
BUCKET_BOUNDS = (5, 20)


def default_strategy() -> str:
    """"bucket" on a CPU (short horizons share a padded program: fewer
    compilations; long ones run alone at their own horizon: padding costs
    flops there), "pad" on accelerators (one vmapped program per model:
    fewer sequential programs)."""
    return "bucket" if jax.default_backend() == "cpu" else "pad"


def horizon_buckets(horizons: Sequence[int], strategy: str) -> List[Tuple[int, ...]]:
    """The horizons of each program of a model, in increasing order:
    "pad" all in one, "group" one each, "bucket" by :data:`BUCKET_BOUNDS`
    (each horizon goes with the others below the same smallest bound >= it;
    horizons above every bound alone)."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    hs = sorted(set(int(h) for h in horizons))
    if strategy == "pad":
        return [tuple(hs)] if hs else []
    if strategy == "group":
        return [(h,) for h in hs]
    out: Dict[int, List[int]] = {}
    for h in hs:
        b = min((b for b in BUCKET_BOUNDS if h <= b), default=None)
        out.setdefault(h if b is None else -b, []).append(h)
    return sorted((tuple(v) for v in out.values()), key=lambda t: t[-1])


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
    """One batch: a static loop structure and the runs it holds."""

    static: sim.LoopStatic
    keys: Tuple[RunKey, ...]


SENSORS = ("exact", "mjx_ray")


def sensor_name(sensor: str, sweep: SweepConfig, cfg: ExperimentConfig) -> str:
    """The LoopStatic sensor name: "exact", or a registered MJX ray scene that
    holds one mesh per surface seed of the sweep (built on first use)."""
    if sensor not in SENSORS:
        raise ValueError(f"sensor must be one of {SENSORS}, got {sensor!r}")
    if sensor == "exact":
        return "exact"
    from jaxsf.mjx import sensor as mjx_sensor  # lazy: MJX only when asked for

    return mjx_sensor.register_scene(mjx_sensor.ray_scene([make_bspline(s, cfg.surface) for s in sweep.seeds]))


def plan(sweep: SweepConfig, cfg: ExperimentConfig, strategy: str = "pad", plant: str = "double_integrator",
         exclude: Sequence[RunKey] = (), sensor: str = "exact", mixed: bool = False,
         timed: bool = False) -> List[Group]:
    """Split the sweep into batches ("pad": one per model; "group": one per
    model and horizon; "bucket": one per model and horizon bucket, see
    :func:`horizon_buckets`), each padded to the largest horizon among its
    unfinished runs.  ``sensor``: "exact" or a name from :func:`sensor_name`.
    ``mixed``: the models share their batches (one per horizon set, with
    LoopStatic.kind "mixed", each run's model as data, see
    :mod:`jaxsf.surface.models`): a third of the programs to compile.  ``timed``:
    the loops read the wall clock around the estimator and the MPC
    (LoopStatic.timed)."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    skip = set(exclude)
    groups = []
    for models in ([sweep.models] if mixed else [(m,) for m in sweep.models]):
        keys = [k for k in all_keys(sweep) if k.model in models and k not in skip]
        if not keys:
            continue
        buckets = {}
        for hs in horizon_buckets(sweep.horizons, strategy):
            ks = [k for k in keys if k.horizon in hs]
            if ks:
                buckets[max(k.horizon for k in ks)] = ks
        for n_pad, ks in sorted(buckets.items()):
            if mixed:
                static = sim.LoopStatic(models_mod.MIXED, n_pad, cfg, plant, sensor, timed=timed)
            else:
                est = dataclasses.replace(cfg.estimator, model=models[0])
                static = sim.LoopStatic(models[0], n_pad, cfg.replace(estimator=est), plant, sensor, timed=timed)
            groups.append(Group(static, tuple(ks)))
    return groups


def _n_devices() -> int:
    return len(jax.devices())


def build_runs(group: Group, cfg: ExperimentConfig, n_pad_to: int | None = None,
               seeds: Sequence[int] | None = None) -> sim.RunParams:
    """Stacked RunParams of a group, padded (by repeating the last run) to a
    multiple of the device count so the batch splits evenly.  With an MJX ray
    sensor each run gets the index of its surface in ``seeds`` (the scene's
    order)."""
    ray = group.static.sensor != "exact"
    if ray and seeds is None:
        raise ValueError("build_runs needs the scene's seeds for an mjx_ray sensor")
    mixed = group.static.kind == models_mod.MIXED
    # Built eagerly on the CPU and moved to the default device once: on a GPU
    # the hundreds of small eager ops per run would each compile and run as
    # their own kernel, and this way every backend runs on the same surfaces
    # to the bit.
    with on_host():
        frame = surface_frame(cfg.surface)
        runs = [sim.make_run(make_bspline(k.seed, cfg.surface), frame, cfg, k.horizon, seed=k.seed,
                             sensor=jnp.asarray(list(seeds).index(k.seed)) if ray else None,
                             model=k.model if mixed else None, q0_offset=replica_offset(k.seed, k.replica))
                for k in group.keys]
        mult = n_pad_to or _n_devices()
        while len(runs) % mult:
            runs.append(runs[-1])
        stacked = jax.tree.map(lambda *a: np.stack(a), *runs)
    return jax.device_put(stacked)


def on_host():
    """Context in which eager JAX ops and jit calls run on the CPU: small
    host-side work (building runs, summaries, figures) that on a GPU would
    be many tiny kernels, each compiled on its own."""
    return jax.default_device(jax.devices("cpu")[0])


def _sharded(fn):
    """Apply a batched fn over the leading axis, split across all devices."""
    devs = jax.devices()
    if len(devs) == 1:
        return fn
    mesh = jax.sharding.Mesh(np.array(devs), ("runs",))
    spec = jax.sharding.PartitionSpec("runs")
    return jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)


def batched(fn, lanes: int = 0):
    """Batch an unbatched ``fn`` over the leading axis of every argument.

    ``lanes`` = 0: one ``vmap`` over the whole batch (a GPU: every run's
    solver loop in one vectorised kernel sequence).  ``lanes`` = k >= 1:
    ``lax.map`` over the runs, k of them vmapped side by side (k = 1: one
    run after another, each the unbatched program).  On a CPU the
    sequential form is the fast one: a vmapped while loop runs until the
    slowest lane converges and the batched ops vectorise poorly (measured
    in the module docstring of :mod:`sims.sweep`).
    """
    if not lanes:
        return jax.vmap(fn)

    def mapped(*xs):
        return jax.lax.map(lambda a: fn(*a), xs, batch_size=lanes if lanes > 1 else None)

    return mapped


def default_lanes() -> int:
    """0 (vmap the whole batch) on accelerators, 1 (run by run) on CPUs."""
    return 1 if jax.default_backend() == "cpu" else 0


@functools.lru_cache(maxsize=16)
def _init_one(static: sim.LoopStatic):
    """jitted unbatched loop_init of one run, for a static whose horizon is 1
    (loop_init depends on the horizon only through the cold MPC start)."""
    return jax.jit(lambda r: sim.loop_init(static, r))


@functools.lru_cache(maxsize=16)
def make_init(groups: Tuple[Group, ...], lanes: int = 0):
    """(runs per group) -> (LoopState per group), all groups in one call.

    ``lanes`` = 0: one jitted, vmapped program per call (an accelerator).
    ``lanes`` >= 1: run by run, by one unbatched jitted program per model
    kind, configuration and plant that serves every horizon and batch size
    (a CPU: the sweep's 5 horizon buckets compile one start program, not 5;
    a start is a few ms, the per-run calls cost nothing worth a compile).
    """
    statics = tuple(g.static for g in groups)
    if not lanes:
        def init(runs):
            return tuple(_sharded(batched(lambda r, st=st: sim.loop_init(st, r), 0))(rs)
                         for st, rs in zip(statics, runs))

        return jax.jit(init)

    def init_mapped(runs):
        out = []
        for st, rs in zip(statics, runs):
            f = _init_one(st._replace(horizon=1))
            n = jax.tree.leaves(rs)[0].shape[0]
            ss = [f(jax.tree.map(lambda a, i=i: a[i], rs)) for i in range(n)]
            ss = [s._replace(sol=solver.cold_solution(st.horizon)) for s in ss]
            out.append(jax.tree.map(lambda *a: jnp.stack(a), *ss))
        return tuple(out)

    return init_mapped


@functools.lru_cache(maxsize=16)
def make_advance(groups: Tuple[Group, ...], n_steps: int, lanes: int = 0):
    """jitted (runs, states) -> (states, logs), ``n_steps`` steps for every
    run of every group; ``lanes`` as in :func:`batched`."""
    statics = tuple(g.static for g in groups)

    def advance(runs, states):
        out = []
        for st, rs, ss in zip(statics, runs, states):
            f = _sharded(batched(lambda r, s, st=st: sim.loop_advance(st, r, s, n_steps), lanes))
            # The scan stacks steps on axis 1 (after the batch axis).
            out.append(f(rs, ss))
        return tuple(o[0] for o in out), tuple(o[1] for o in out)

    return jax.jit(advance)


# --------------------------------------------------------------------------
# Results: atomic files, checkpoints, summaries
# --------------------------------------------------------------------------

def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write a file atomically (temp file in the same folder + os.replace)."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_", suffix=os.path.basename(path))
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp's 0600 would make results unreadable to others
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Read once, at import: os.umask can only be read by setting it, which is not
# safe while the record-writing threads create files.
_UMASK = _read_umask()


def atomic_write_json(path: str, obj) -> None:
    atomic_write_bytes(path, json.dumps(obj, indent=1, sort_keys=True).encode())


# MPCConfig fields that change the speed and not one bit of a result (tests/
# test_solver.py checks it): left out of the fingerprint, so a sweep resumed
# with another setting recomputes nothing (and fingerprints of sweeps from
# before the field existed still match).
_SPEED_ONLY = ("ls_batch",)


def config_fingerprint(cfg: ExperimentConfig, plant: str, extra: str = "") -> str:
    """Hash of everything that determines a run's result (the run key aside)."""
    text = repr(cfg)
    for f in _SPEED_ONLY:
        text = re.sub(rf", {f}=[^,)]*", "", text)
    return hashlib.sha256((text + plant + extra).encode()).hexdigest()[:16]


SUMMARY_FIELDS = ("J", "J_follow", "rms_e", "max_abs_u", "max_abs_qd", "max_abs_q", "status_counts", "fallbacks",
                  "mean_iterations", "max_iterations", "max_kkt", "peak_torque", "mpc_ms", "est_ms")


def run_record(key: RunKey, summary: sim.RunSummary, fingerprint: str, extra: Dict | None = None) -> Dict:
    """A JSON-ready record of one finished run."""
    rec = {"seed": key.seed, "model": key.model, "horizon": key.horizon, "replica": key.replica,
           "fingerprint": fingerprint}
    for f in SUMMARY_FIELDS:
        v = np.asarray(getattr(summary, f))
        rec[f] = v.tolist() if v.ndim else v.item()
    # No torque model or no timing: null, not NaN (NaN is not JSON and NaN != NaN).
    for f in ("peak_torque", "mpc_ms", "est_ms"):
        rec[f] = [None if not np.isfinite(t) else t for t in rec[f]]
    if extra:
        rec.update(extra)
    return rec


def _number(v) -> bool:
    """A JSON number (int or float, not bool); NaN/inf allowed (a poisoned run's metrics)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def validate_record(rec) -> Dict:
    """Check a loaded run record; raise ValueError naming what is wrong.

    Every field must have the type run_record writes: seed, horizon,
    fallbacks, max_iterations and the status counts non-negative integers,
    model one of the model kinds, fingerprint a string, J a finite
    non-negative number, peak_torque 6 numbers or nulls, the other metrics
    numbers (NaN/inf allowed)."""
    from jaxsf.config import MODEL_KINDS

    if not isinstance(rec, dict):
        raise ValueError(f"run record must be a JSON object, got {type(rec).__name__}")
    for f in ("seed", "model", "horizon", "replica", "fingerprint") + SUMMARY_FIELDS:
        if f not in rec:
            raise ValueError(f"run record lacks field {f!r}")
    for f in ("J", "J_follow"):
        j = rec[f]
        try:
            j_ok = _number(j) and np.isfinite(float(j)) and j >= 0
        except OverflowError:  # an integer beyond the float range
            j_ok = False
        if not j_ok:
            raise ValueError(f"run record field {f!r} must be a finite non-negative number, got {j!r}")
    if not isinstance(rec["rms_e"], list) or len(rec["rms_e"]) != 5 or not all(map(_number, rec["rms_e"])):
        raise ValueError("run record field 'rms_e' must be a list of 5 numbers")
    for f, n, why in (("peak_torque", 6, "no torque model"), ("mpc_ms", 3, "not timed"), ("est_ms", 3, "not timed")):
        v = rec[f]
        if not isinstance(v, list) or len(v) != n or not all(x is None or _number(x) for x in v):
            raise ValueError(f"run record field {f!r} must be a list of {n} numbers or nulls ({why})")
    if not isinstance(rec["status_counts"], list) or len(rec["status_counts"]) != 4 or not all(
            map(_count, rec["status_counts"])):
        raise ValueError("run record field 'status_counts' must be a list of 4 integers")
    for f in ("seed", "horizon", "replica", "fallbacks", "max_iterations"):
        if not _count(rec[f]):
            raise ValueError(f"run record field {f!r} must be a non-negative integer, got {rec[f]!r}")
    for f in ("max_abs_u", "max_abs_qd", "max_abs_q", "mean_iterations", "max_kkt"):
        if not _number(rec[f]):
            raise ValueError(f"run record field {f!r} must be a number, got {rec[f]!r}")
    if not isinstance(rec["model"], str) or rec["model"] not in MODEL_KINDS:
        raise ValueError(f"run record field 'model' must be one of {MODEL_KINDS}, got {rec['model']!r}")
    if not isinstance(rec["fingerprint"], str):
        raise ValueError(f"run record field 'fingerprint' must be a string, got {rec['fingerprint']!r}")
    return rec


class RunStore:
    """Finished runs, one JSON file each (written atomically) under ``root/runs``.

    A file that is missing, unreadable, truncated, malformed or from another
    configuration (fingerprint) does not count as finished: it is reported
    through ``problems`` and the run is recomputed.  Nothing is pickled.
    """

    def __init__(self, root: str, fingerprint: str):
        self.dir = os.path.join(root, "runs")
        self.fingerprint = fingerprint
        self.problems: List[str] = []
        os.makedirs(self.dir, exist_ok=True)

    def path(self, key: RunKey) -> str:
        return os.path.join(self.dir, key.name + ".json")

    def load(self, key: RunKey):
        p = self.path(key)
        if not os.path.exists(p):
            return None
        try:
            with open(p, "rb") as f:
                rec = validate_record(json.loads(f.read().decode()))
        except (ValueError, UnicodeDecodeError, OSError, RecursionError) as exc:  # RecursionError: deep nesting
            self.problems.append(f"{p}: {type(exc).__name__}: {str(exc)[:200]}; recomputing")
            return None
        if rec["fingerprint"] != self.fingerprint:
            self.problems.append(f"{p}: from another configuration; recomputing")
            return None
        if (rec["seed"], rec["model"], rec["horizon"], rec["replica"]) != tuple(key):
            self.problems.append(f"{p}: holds another run; recomputing")
            return None
        return rec

    def save(self, key: RunKey, rec: Dict) -> None:
        atomic_write_json(self.path(key), rec)

    def save_trace(self, key: RunKey, log) -> None:
        buf = _npz_bytes({f: np.asarray(getattr(log, f)) for f in log._fields if getattr(log, f) is not None})
        atomic_write_bytes(os.path.join(self.dir, key.name + ".npz"), buf)

    def load_trace(self, key: RunKey):
        p = os.path.join(self.dir, key.name + ".npz")
        if not os.path.exists(p):
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                return sim.StepLog(**{f: (z[f] if f in z.files else None) for f in sim.StepLog._fields})
        except Exception as exc:  # noqa: BLE001  (a corrupt file is reported, never used)
            self.problems.append(f"{p}: {exc}; ignored")
            return None


def _npz_bytes(arrays: Dict[str, np.ndarray]) -> bytes:
    import io
    b = io.BytesIO()
    np.savez(b, **arrays)
    return b.getvalue()


def save_checkpoint(path: str, fingerprint: str, steps_done: int, tree) -> None:
    """Atomically save a pytree of arrays (loop states + logs so far)."""
    leaves = jax.tree.leaves(tree)
    arrays = {f"a{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["meta"] = np.frombuffer(json.dumps({"fingerprint": fingerprint, "steps_done": steps_done,
                                               "n": len(leaves)}).encode(), dtype=np.uint8)
    atomic_write_bytes(path, _npz_bytes(arrays))


def load_checkpoint(path: str, fingerprint: str, like):
    """(steps_done, tree, problem) from a checkpoint that matches ``fingerprint``
    and the structure of ``like``; (0, None, message) when absent, corrupt or
    mismatched."""
    if not os.path.exists(path):
        return 0, None, None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            leaves = [z[f"a{i}"] for i in range(meta["n"])]
    except Exception as exc:  # noqa: BLE001
        return 0, None, f"{path}: unreadable checkpoint ({exc}); starting over"
    if meta.get("fingerprint") != fingerprint:
        return 0, None, f"{path}: checkpoint from another configuration; starting over"
    steps = meta.get("steps_done")
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
        return 0, None, f"{path}: checkpoint metadata steps_done={steps!r} is not a step count; starting over"
    like_leaves, treedef = jax.tree.flatten(like)
    if len(leaves) != len(like_leaves) or any(a.shape != np.shape(b) for a, b in zip(leaves, like_leaves)):
        return 0, None, f"{path}: checkpoint does not match this sweep; starting over"
    return steps, jax.tree.unflatten(treedef, [jnp.asarray(a) for a in leaves]), None


# --------------------------------------------------------------------------
# The orchestrator
# --------------------------------------------------------------------------

class SweepResult(NamedTuple):
    records: List[Dict]  # one per run, in plan order (model, horizon, seed)
    computed: int  # runs computed in this call (the rest came from the store)
    wall_s: float  # wall time of this call's computation (compile included)
    compile_s: float  # time of the first (compiling) call
    problems: List[str]  # store/checkpoint files that were rejected
    records_s: float = 0.0  # of wall_s: summarising and writing the records and traces at the end
    # Wall time from one chunk's completion to the next's, chunks 2.. (the
    # first is in compile_s): the device's time per chunk unless the host's
    # copying and checkpointing falls behind it.
    chunk_s: Tuple[float, ...] = ()
    resumed_from: int = 0  # control steps restored from the checkpoint (0: started from the start)
    chunks: int = 0  # chunks of control steps computed in this call


# Record fields that hold wall times, not results: they differ from run to run
# of the same computation.
TIMING_FIELDS = ("mpc_ms", "est_ms")


def without_timing(rec: Dict) -> Dict:
    """A run record without its wall-time fields (:data:`TIMING_FIELDS`):
    what two runs of the same computation must agree on."""
    return {k: v for k, v in rec.items() if k not in TIMING_FIELDS}


def all_keys(sweep: SweepConfig) -> List[RunKey]:
    """Every run of the sweep, ordered by model, horizon, seed, replica."""
    return [RunKey(s, m, n, r) for m in sweep.models for n in sweep.horizons for s in sweep.seeds
            for r in range(sweep.replicas + 1)]


def sweep_tasks(sweep: SweepConfig, strategy: str, n_steps: int = 600, mixed: bool = False) -> List[SweepConfig]:
    """The sweep's tasks, longest first.

    A task is a SweepConfig with all seeds of one model (``mixed``: of all
    models) and the horizons of one of its programs (:func:`horizon_buckets`):
    one program to compile and its runs.  Worker processes take them in this
    order, each the next one not yet taken (``sims.sweep``), so the order
    only has to put long tasks first.  Estimated cost: 20 s compilation plus,
    per run, n_steps x (0.3 + 0.25 N) ms x 1.0 (quadratic) or 1.2 (ground
    truth, RBFN), + 0.5 ms per step for the RBFN's estimator, with N the
    run's own (active) horizon: a padded run costs about what its active
    horizon does, since the solver iterations follow the active problem.
    These are the CPU's per-step times in relative terms, roughly.
    Deterministic.
    """
    groups = [sweep.models] if mixed else [(m,) for m in sweep.models]
    tasks = [SweepConfig(seeds=sweep.seeds, models=ms, horizons=hs, replicas=sweep.replicas) for ms in groups
             for hs in horizon_buckets(sweep.horizons, strategy)]

    return sorted(tasks, key=lambda t: task_cost(t, n_steps), reverse=True)


def task_cost(task: SweepConfig, n_steps: int = 600) -> float:
    """Estimated cost of a task [relative seconds] (see :func:`sweep_tasks`)."""
    def per_step_ms(model, n):
        base = 0.3 + 0.25 * n
        return {"quadratic": base, "ground_truth": 1.2 * base}.get(model, 1.2 * base + 0.5)

    return 20.0 + len(task.seeds) * (task.replicas + 1) * n_steps * 1e-3 * sum(per_step_ms(m, n) for m in task.models
                                                         for n in task.horizons)


def pick_task(remaining: Dict[str, float], now: float, others_free: Sequence[float],
              max_search: int = 20000) -> str:
    """The task a worker that is free at ``now`` should take next.

    ``remaining``: name -> estimated duration of the tasks no worker has
    taken; ``others_free``: when each other worker is predicted to be free
    (same time unit).  Returns the task whose choice now allows the smallest
    makespan when the rest are then split optimally over all workers (brute
    force over the assignments: static sums per worker, a lower bound of
    what list scheduling achieves), ties broken longest first.  Where the
    search would exceed ``max_search`` assignments, the longest task (list
    scheduling, longest first).

    Why: with 5 tasks on 2 workers, longest-first puts the N = 50, N = 30
    and N <= 5 buckets on one worker where {50, 40} and {10-20, 30, <= 5}
    split evenly.  Deterministic.
    """
    import itertools

    if not remaining:
        raise ValueError("pick_task needs at least one remaining task")
    names = sorted(remaining, key=lambda n: (-remaining[n], n))
    rest_n = len(names) - 1
    n_workers = 1 + len(others_free)
    if n_workers ** rest_n * len(names) > max_search:
        return names[0]
    base = [max(now, float(f)) for f in others_free]
    best, best_span = names[0], float("inf")
    for c in names:
        rest = [remaining[n] for n in names if n != c]
        loads0 = [now + remaining[c]] + base
        span = float("inf")
        for assign in itertools.product(range(n_workers), repeat=len(rest)):
            loads = list(loads0)
            for w, d in zip(assign, rest):
                loads[w] += d
            span = min(span, max(loads))
        if span < best_span * (1.0 - 1e-12):
            best, best_span = c, span
    return best


def task_name(task: SweepConfig) -> str:
    """File-name id of a :func:`sweep_tasks` task, e.g. ``rbfn_N10-15-20``
    (``mixed_N10-15-20`` for a task of several models)."""
    model = task.models[0] if len(task.models) == 1 else models_mod.MIXED
    return f"{model}_N{'-'.join(str(h) for h in task.horizons)}"


def default_mixed(n_models: int = 3) -> bool:
    """Whether the sweep mixes its ``n_models`` models in one program per
    horizon set: yes when there are several, on every backend.  On a CPU
    (run by run) only each run's own model executes and a third of the
    programs compile.  On a GPU (vmapped) every model's estimator and
    surface run for every run and are selected, yet one 270-run program
    beats three 90-run ones."""
    return n_models > 1


def run_sweep(sweep: SweepConfig, cfg: ExperimentConfig, out_dir: str, strategy: str = "pad",
              chunk_steps: int = 50, plant: str = "double_integrator", progress: bool = True,
              save_traces: bool = True, max_chunks: int | None = None, sensor: str = "exact",
              lanes: int | None = None, checkpoint: str = "checkpoint.npz",
              mixed: bool | None = None, program_cache: str | None = None,
              timed: bool | None = None) -> SweepResult:
    """Run every run of ``sweep`` not already finished under ``out_dir``.

    All unfinished runs advance together, ``chunk_steps`` control steps per
    jitted call; after every call the loop states and logs so far are saved
    atomically to ``out_dir/checkpoint.npz``, so a killed sweep resumes where
    it stopped, and finished runs are stored one file each under
    ``out_dir/runs`` (never recomputed).  Returns the records of all runs.
    ``max_chunks`` stops after that many chunks (leaving the checkpoint), as
    an interruption would; the records of unfinished runs are then absent.
    ``lanes``: runs vmapped side by side per device (see :func:`batched`);
    None: :func:`default_lanes` (1 on a CPU, all on an accelerator).
    ``checkpoint``: the checkpoint's file name under ``out_dir`` (worker
    processes sharing an ``out_dir`` each use their own).  ``mixed``: one
    program for all models per horizon set (see :func:`plan`); None:
    :func:`default_mixed`.  Results do not depend on it beyond round-off.
    ``program_cache``: folder of exported (traced) programs, see
    :func:`jaxsf.sweep.programs.cached_program`; None: trace every time.
    ``timed``: log the single-instance estimator and MPC times of every
    step (LoopStatic.timed; records' ``est_ms``/``mpc_ms``); None: when the
    runs go one by one (``lanes`` = 1), where a step's time is one run's.
    """
    import time

    from tqdm.auto import tqdm

    n_steps = cfg.sim.n_steps
    if not isinstance(chunk_steps, int) or chunk_steps < 1:
        raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
    lanes = default_lanes() if lanes is None else lanes
    mixed = default_mixed(len(sweep.models)) if mixed is None else mixed
    if not isinstance(mixed, bool):
        raise ValueError(f"mixed must be True, False or None, got {mixed!r}")
    if not isinstance(lanes, int) or isinstance(lanes, bool) or lanes < 0:
        raise ValueError(f"lanes must be an integer >= 0 (0: vmap all runs), got {lanes!r}")
    timed = lanes == 1 if timed is None else timed
    if not isinstance(timed, bool):
        raise ValueError(f"timed must be True, False or None, got {timed!r}")
    chunk = min(chunk_steps, n_steps)
    while n_steps % chunk:
        chunk -= 1
    fp = config_fingerprint(cfg, plant, "" if sensor == "exact" else sensor)
    store = RunStore(out_dir, fp)
    keys = all_keys(sweep)
    done = {}
    for k in keys:
        rec = store.load(k)
        if rec is not None:
            done[k] = rec
    groups = plan(sweep, cfg, strategy, plant, exclude=list(done), sensor=sensor_name(sensor, sweep, cfg),
                  mixed=mixed, timed=timed) if len(done) < len(keys) else []
    t0 = time.perf_counter()
    compile_s = records_s = 0.0
    chunk_s = []
    computed = resumed = n_chunks = 0
    if groups:
        runs = tuple(build_runs(g, cfg, seeds=sweep.seeds) for g in groups)
        ck_path = os.path.join(out_dir, checkpoint)
        ck_fp = config_fingerprint(cfg, plant, repr([g.keys for g in groups]) + strategy + str(chunk)
                                   + f"lanes{lanes}mixed{mixed}")
        t_c = time.perf_counter()
        states, adv_fn, logs_shape, notes = _programs(tuple(groups), runs, chunk, lanes, program_cache)
        store.problems.extend(notes)
        logs = None
        steps_done = 0
        meta = peek_checkpoint(ck_path)
        sd = meta.get("steps_done") if meta else None
        if meta and meta.get("fingerprint") == ck_fp and type(sd) is int and 0 < sd < n_steps:
            steps_done, tree, msg = _load_full_checkpoint(ck_path, ck_fp, states, logs_shape,
                                                          int(meta["steps_done"]))
            if tree is not None:
                states, logs = tree
            else:
                store.problems.append(msg)
        elif meta is not None:
            store.problems.append(f"{ck_path}: checkpoint from another sweep or unreadable; starting over")
        resumed = steps_done
        bar = tqdm(total=n_steps, initial=steps_done, desc=f"sweep ({sum(len(g.keys) for g in groups)} runs)",
                   unit="step", disable=not progress)
        n_chunks = 0
        n_todo = (n_steps - steps_done) // chunk
        if max_chunks is not None:
            n_todo = min(n_todo, max_chunks)
        # Chunk k + 1 is dispatched before chunk k's logs are copied and
        # checkpointed (JAX dispatches asynchronously), so the host's work
        # overlaps the device's instead of idling it between chunks.
        pending = adv_fn(runs, states) if n_todo else None
        while steps_done < n_steps:
            if n_chunks >= n_todo:
                bar.close()
                return SweepResult([done[k] for k in keys if k in done], 0, time.perf_counter() - t0, compile_s,
                                   store.problems, 0.0, tuple(chunk_s), resumed, n_chunks)
            n_chunks += 1
            states, new_logs = pending
            jax.block_until_ready(new_logs)
            t_done = time.perf_counter()
            if n_chunks == 1:
                compile_s = t_done - t_c
            else:
                chunk_s.append(t_done - t_last)
            t_last = t_done
            if n_chunks < n_todo:
                pending = adv_fn(runs, states)
            new_logs = jax.tree.map(np.asarray, new_logs)
            logs = new_logs if logs is None else jax.tree.map(lambda a, b: np.concatenate([a, b], axis=1), logs,
                                                               new_logs)
            steps_done += chunk
            if steps_done < n_steps:
                save_checkpoint(ck_path, ck_fp, steps_done, (states, logs))
            bar.update(chunk)
        bar.close()
        t_rec = time.perf_counter()

        def write(k, rec, log_i):
            # The trace first: a record on disk means its run is finished.
            if log_i is not None:
                store.save_trace(k, log_i)
            store.save(k, rec)

        # Threads: each file is written and fsync'ed on its own, which waits
        # on the disk, not the GIL (540 files of a 270-run sweep).
        with ThreadPoolExecutor(max_workers=8) as pool:
            writes = []
            for g, glog in zip(groups, logs):
                summaries = summarize_on_host(glog, cfg.sim.follow_step)
                for i, k in enumerate(g.keys):
                    rec = run_record(k, jax.tree.map(lambda a: a[i], summaries), fp)
                    log_i = jax.tree.map(lambda a: a[i], glog) if save_traces else None
                    writes.append(pool.submit(write, k, rec, log_i))
                    done[k] = rec
            for w in writes:
                w.result()  # a failed write raises here, after the others finished
        computed += len(writes)
        if os.path.exists(ck_path):
            os.unlink(ck_path)
        records_s = time.perf_counter() - t_rec
    return SweepResult([done[k] for k in keys], computed, time.perf_counter() - t0, compile_s, store.problems,
                       records_s, tuple(chunk_s), resumed, n_chunks)


@functools.partial(jax.jit, static_argnums=1)
def _summarize_batch(logs, follow_step: int):
    return jax.vmap(lambda lg: sim.summarize(lg, follow_step))(logs)


def summarize_on_host(logs, follow_step: int) -> sim.RunSummary:
    """:func:`jaxsf.loop.closed_loop.summarize` of every run of a batch of host
    (numpy) logs with a leading run axis, as one jitted call on the CPU.

    Returns a RunSummary of numpy arrays with a leading run axis.  On a GPU
    the logs are already on the host; summarising them run by run there
    would dispatch ~10 eager device ops per run with their transfers; on
    the CPU in one call it is one small program.
    """
    with on_host():
        return jax.tree.map(np.asarray, _summarize_batch(logs, follow_step))


def _programs(groups: Tuple[Group, ...], runs, chunk: int, lanes: int, program_cache: str | None = None):
    """One program per group (init and advance), each jitted on its own.

    Returns (initial states per group, advance(runs, states) -> (states,
    logs) over all groups, shapes of one chunk's logs, problems: a list of
    notes).  Groups are
    independent, so separate programs give the same results as one program
    holding all of them, without one large module to compile (27 groups in
    one module: XLA:CPU warned "very slow compile").  Compilation happens at
    each program's first call.  ``program_cache``: a folder of exported
    programs (:func:`jaxsf.sweep.programs.cached_program`): traced once, later
    loaded instead of traced; None: traced every time.  The start programs
    go through it when they are one jitted program (``lanes`` = 0).
    """
    from jaxsf.sweep.programs import cached_program

    problems = []

    def program(fn, args, name, g):
        p = cached_program(fn, args, name, repr((g.static, chunk, lanes)), program_cache)
        problems.extend([p.problem] if p.problem else [])
        return p

    # lanes >= 1 starts run by run (not one program): nothing to export.
    inits = [program(make_init((g,), lanes), ((r,),), "init", g).call if not lanes else make_init((g,), lanes)
             for g, r in zip(groups, runs)]
    states = tuple(f((r,))[0] for f, r in zip(inits, runs))
    # A timed loop holds host callbacks, which jax.export refuses: traced as usual.
    advs = [cached_program(make_advance((g,), chunk, lanes), ((r,), (s,)), "advance", "", None) if g.static.timed
            else program(make_advance((g,), chunk, lanes), ((r,), (s,)), "advance", g)
            for g, r, s in zip(groups, runs, states)]
    logs_shape = [p.out_shapes[1][0] for p in advs]
    advs = [p.call for p in advs]

    def advance(runs, states):
        out = [f((r,), (s,)) for f, r, s in zip(advs, runs, states)]
        return tuple(o[0][0] for o in out), tuple(o[1][0] for o in out)

    jax.block_until_ready(states)
    return states, advance, tuple(logs_shape), problems


def peek_checkpoint(path: str):
    """The metadata of a checkpoint, {} if unreadable, None if absent."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
    except Exception:  # noqa: BLE001
        return {}
    return meta if isinstance(meta, dict) else {}


def _load_full_checkpoint(path, fp, states, logs_shape, steps_done):
    """Reload (states, logs) whose log leaves have ``steps_done`` steps
    (``logs_shape``: the shapes of one chunk's logs)."""

    def grow(sds):
        shape = list(sds.shape)
        shape[1] = steps_done
        return np.zeros(shape, sds.dtype)

    like = (states, jax.tree.map(grow, logs_shape))
    n, tree, msg = load_checkpoint(path, fp, like)
    if tree is None:
        return 0, None, msg
    st, lg = tree
    return n, (st, jax.tree.map(np.asarray, lg)), None
