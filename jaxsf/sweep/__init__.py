"""The sweep: many closed loops in one call, resumable.

:mod:`jaxsf.sweep.plan` says which runs there are and which program holds
each, :mod:`jaxsf.sweep.execute` runs them (:func:`run_sweep`),
:mod:`jaxsf.sweep.store` keeps their records, traces and checkpoints, and
:mod:`jaxsf.sweep.programs` keeps traced programs on disk.
"""
from jaxsf.sweep.execute import (SweepResult, batched, build_runs, default_vmap, make_advance, make_init, on_host,
                                 run_sweep, summarize_on_host)
from jaxsf.sweep.plan import (Group, RunKey, all_keys, horizon_buckets, plan, sensor_name, sweep_tasks, task_cost,
                              task_name)
from jaxsf.sweep.store import (TIMING_FIELDS, RunStore, atomic_write_bytes, atomic_write_json, config_fingerprint,
                               peek_checkpoint, run_record, sweep_fingerprint, validate_record,
                               without_timing)

__all__ = ["Group", "RunKey", "RunStore", "SweepResult", "TIMING_FIELDS", "all_keys", "atomic_write_bytes",
           "atomic_write_json", "batched", "build_runs", "config_fingerprint", "default_vmap", "horizon_buckets",
           "make_advance", "make_init", "on_host", "peek_checkpoint", "plan", "run_record", "run_sweep",
           "sensor_name", "summarize_on_host", "sweep_fingerprint", "sweep_tasks", "task_cost", "task_name", "validate_record",
           "without_timing"]
