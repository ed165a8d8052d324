"""The sweep's files: atomic writes, the run store, the record schema and
the checkpoints.

Everything is written atomically (a temporary file in the same folder, then
``os.replace``), so a killed sweep leaves either the old file or the new
one.  A finished run is one JSON record (:func:`run_record`, checked by
:func:`validate_record` when read back) and one NPZ trace under
``root/runs``; a sweep in progress keeps its loop states and logs so far in
a checkpoint (:func:`save_checkpoint`).  Nothing is pickled.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tempfile
from typing import Dict, List

import jax
import jax.numpy as jnp
import numpy as np

from jaxsf.config import MODEL_KINDS, ExperimentConfig
from jaxsf.loop import closed_loop as sim
from jaxsf.sweep.plan import RunKey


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
# with another setting recomputes nothing.
_SPEED_ONLY = ("ls_batch",)


def config_fingerprint(cfg: ExperimentConfig, plant: str, extra: str = "") -> str:
    """Hash of everything that determines a run's result (the run key aside)."""
    text = repr(cfg)
    for f in _SPEED_ONLY:
        text = re.sub(rf", {f}=[^,)]*", "", text)
    return hashlib.sha256((text + plant + extra).encode()).hexdigest()[:16]


def sweep_fingerprint(cfg: ExperimentConfig, plant: str, sensor: str) -> str:
    """The fingerprint of a sweep's run records: the configuration, the
    plant and, for a sensor other than the exact one, its name."""
    return config_fingerprint(cfg, plant, "" if sensor == "exact" else sensor)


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


# Record fields that hold wall times, not results: they differ from run to run
# of the same computation.
TIMING_FIELDS = ("mpc_ms", "est_ms")


def without_timing(rec: Dict) -> Dict:
    """A run record without its wall-time fields (:data:`TIMING_FIELDS`):
    what two runs of the same computation must agree on."""
    return {k: v for k, v in rec.items() if k not in TIMING_FIELDS}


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


def resume_checkpoint(path: str, fp: str, states, logs_shape, steps_done: int):
    """(steps_done, (states, logs), None) reloaded from a checkpoint whose log
    leaves have ``steps_done`` steps (``logs_shape``: the shapes of one
    chunk's logs), or (0, None, problem) when it cannot be used."""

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
