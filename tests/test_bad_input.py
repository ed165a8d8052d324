"""Bad configuration and bad files.

Random garbage into every configuration dataclass and every file loader:
the answer is a ValueError naming what is wrong (configurations), or a
reported-and-recomputed file (run store, checkpoint), never another
exception from deep inside numpy/JSON/JAX.  And a sweep killed with SIGKILL
mid-way resumes to identical results.
"""
import dataclasses
import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxsf import config as C
from jaxsf.loop import faults as F
from jaxsf.report import tables
from jaxsf import sweep as sw
from jaxsf.sweep import store

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CONFIGS = [C.RobotConfig, C.ToolConfig, C.SurfaceConfig, C.TaskConfig, C.MPCConfig, C.EstimatorConfig,
           C.SimConfig, C.ExperimentConfig, C.SweepConfig, F.FaultConfig]

# Garbage: wrong types, non-finite and huge numbers, strings, containers,
# arrays, and plausible-but-wrong numbers around the valid ranges.
GARBAGE = st.one_of(
    st.none(), st.booleans(), st.integers(-10**30, 10**30), st.just(10**400),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-300, -1.0, 0.5, 2.0, 1e308]),
    st.text(max_size=6), st.binary(max_size=6), st.sampled_from(["rbfn", "exact", "ground_truth", "1.0"]),
    st.lists(st.one_of(st.floats(allow_nan=True), st.integers(-5, 5), st.text(max_size=2)), max_size=12),
    st.tuples(st.floats(-2, 2), st.floats(-2, 2)), st.dictionaries(st.text(max_size=3), st.integers(), max_size=3),
    st.just(object()), st.just(np.array([1.0, 2.0])), st.just(np.float64("nan")), st.just(np.int64(3)),
    st.just(complex(1, 1)), st.just(C.RobotConfig()), st.just(C.SimConfig()))


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_config_garbage_gives_a_clear_value_error(cls, data):
    """One or more fields set to garbage: either a valid, hashable (jit-static)
    configuration, or a ValueError whose message names a field that was set."""
    names = [f.name for f in dataclasses.fields(cls)]
    chosen = data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=3, unique=True))
    kw = {n: data.draw(GARBAGE, label=n) for n in chosen}
    try:
        obj = cls(**kw)
    except ValueError as exc:
        msg = str(exc)
        assert any(n in msg for n in chosen) or (cls is C.ExperimentConfig and "dt" in msg), (kw, msg)
        return
    hash(obj)  # usable as a static argument of jit
    assert obj == cls(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(cls)})  # re-validates
    if cls is F.FaultConfig:
        p = obj.params()
        assert all(np.all(np.isfinite(np.asarray(v))) for k, v in p._asdict().items() if k not in ("hole_lo", "hole_hi"))


# ---------------------------------------------------------------- run records

GOOD = {"seed": 0, "model": "rbfn", "horizon": 1, "replica": 0, "fingerprint": "x", "J": 1.0, "J_follow": 0.5,
        "rms_e": [0.0] * 5, "max_abs_u": 0.5, "max_abs_qd": 0.5, "max_abs_q": 1.0, "status_counts": [1, 0, 0, 0],
        "fallbacks": 0, "mean_iterations": 1.0, "max_iterations": 1, "max_kkt": 0.0,
        "peak_torque": [None] * 6, "mpc_ms": [None] * 3, "est_ms": [None] * 3}

JSON = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), st.just(10**400),
              st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5)),
    lambda inner: st.one_of(st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=4), inner, max_size=4)),
    max_leaves=12)


SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.just(10**400), st.just(-(10**400)),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=3),
                    st.sampled_from(["rbfn", "quadratic", "ground_truth", "x"]))
FLAT = st.one_of(SCALARS, st.lists(SCALARS, max_size=6), st.dictionaries(st.text(max_size=2), SCALARS, max_size=2))


def test_good_record_has_the_fields_run_record_writes():
    """GOOD is the base of the record tests below: a valid record with every
    field jaxsf.sweep.store.run_record writes, so a bad field is the only fault."""
    assert set(GOOD) == {"seed", "model", "horizon", "replica", "fingerprint", *store.SUMMARY_FIELDS}
    assert sw.validate_record(dict(GOOD)) == GOOD


def _number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _usable(rec):
    """A record that passed validation has the types run_record writes, and
    the report consumes it without error."""
    tables.results_csv([rec])
    for f in ("J", "J_follow"):
        assert _number(rec[f]) and math.isfinite(rec[f]) and rec[f] >= 0, f
    for f in ("seed", "horizon", "replica", "fallbacks", "max_iterations"):
        assert isinstance(rec[f], int) and not isinstance(rec[f], bool) and rec[f] >= 0, f
    for f in ("max_abs_u", "max_abs_qd", "max_abs_q", "mean_iterations", "max_kkt"):
        assert _number(rec[f]), f
    assert len(rec["rms_e"]) == 5 and all(map(_number, rec["rms_e"]))
    for f, n in (("peak_torque", 6), ("mpc_ms", 3), ("est_ms", 3)):
        assert len(rec[f]) == n and all(v is None or _number(v) for v in rec[f]), f
    assert len(rec["status_counts"]) == 4 and all(isinstance(c, int) and not isinstance(c, bool) and c >= 0
                                                  for c in rec["status_counts"])
    assert rec["model"] in C.MODEL_KINDS and isinstance(rec["fingerprint"], str)


@settings(max_examples=300, deadline=None)
@given(rec=st.one_of(JSON, st.dictionaries(st.sampled_from(sorted(GOOD)), JSON, max_size=len(GOOD))))
def test_validate_record_rejects_random_json(rec):
    try:
        out = sw.validate_record(rec)
    except ValueError:
        return
    _usable(out)


@settings(max_examples=600, deadline=None)
@given(field=st.sampled_from(sorted(GOOD)), value=st.one_of(FLAT, JSON))
def test_validate_record_rejects_one_bad_field(field, value):
    rec = {**GOOD, field: value}
    try:
        out = sw.validate_record(rec)
    except ValueError as exc:
        assert field in str(exc), (field, value, str(exc))
        return
    _usable(out)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.one_of(
    st.binary(max_size=200),
    st.builds(lambda n: n, st.integers(0, len(json.dumps(GOOD)))).map(lambda n: json.dumps(GOOD)[:n].encode()),
    JSON.map(lambda v: json.dumps(v).encode()),
    st.sampled_from([b"[" * 100000, b"{\"J\": NaN}", b"\xff\xfe", json.dumps({**GOOD, "J": "1"}).encode(),
                     json.dumps({**GOOD, "seed": 1}).encode(), json.dumps({**GOOD, "fingerprint": "other"}).encode()])))
def test_run_store_reports_and_recomputes_bad_files(tmp_path_factory, blob):
    root = str(tmp_path_factory.mktemp("h9_store"))
    store = sw.RunStore(root, "x")
    key = sw.RunKey(0, "rbfn", 1)
    with open(store.path(key), "wb") as f:
        f.write(blob)
    rec = store.load(key)
    if rec is None:
        assert len(store.problems) == 1 and "recomputing" in store.problems[0]
    else:
        assert store.problems == [] and rec == GOOD  # only the good record itself may pass
    store.save(key, GOOD)
    assert store.load(key) == GOOD


# ---------------------------------------------------------------- checkpoints

LIKE = ({"x": np.zeros((2, 3)), "k": np.zeros((2,), np.int64)}, [np.ones(4)])


def _npz(arrays):
    b = io.BytesIO()
    np.savez(b, **arrays)
    return b.getvalue()


def _meta(obj):
    return np.frombuffer(json.dumps(obj).encode(), dtype=np.uint8)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["bytes", "truncated", "meta", "leaves"]), junk=st.binary(max_size=100), meta=JSON,
       cut=st.integers(0, 10000), shape=st.lists(st.integers(0, 3), max_size=3))
def test_checkpoint_garbage_is_reported_never_raised(tmp_path_factory, kind, junk, meta, cut, shape):
    path = os.path.join(str(tmp_path_factory.mktemp("h9_ck")), "checkpoint.npz")
    store.save_checkpoint(path, "fp", 7, LIKE)
    good = open(path, "rb").read()
    if kind == "bytes":
        blob = junk
    elif kind == "truncated":
        blob = good[:cut % len(good)]
    elif kind == "meta":  # a readable npz whose metadata is any JSON value
        blob = _npz({"meta": _meta(meta), "a0": np.zeros((2, 3)), "a1": np.zeros(2, np.int64), "a2": np.ones(4)})
    else:  # the right metadata, leaves of the wrong shape
        blob = _npz({"meta": _meta({"fingerprint": "fp", "steps_done": 7, "n": 3}), "a0": np.zeros(shape),
                     "a1": np.zeros(2, np.int64), "a2": np.ones(4)})
    with open(path, "wb") as f:
        f.write(blob)
    n, tree, msg = store.load_checkpoint(path, "fp", LIKE)
    if tree is None:
        assert n == 0 and isinstance(msg, str) and "starting over" in msg
    else:  # only a checkpoint that is really this one loads
        assert msg is None and n == 7
        assert all(np.shape(a) == np.shape(b) for a, b in zip(jax_leaves(tree), jax_leaves(LIKE)))
    m = sw.peek_checkpoint(path)
    assert isinstance(m, dict)


def jax_leaves(t):
    import jax
    return jax.tree.leaves(t)


def test_checkpoint_roundtrip_and_mismatch(tmp_path):
    path = str(tmp_path / "checkpoint.npz")
    store.save_checkpoint(path, "fp", 7, LIKE)
    n, tree, msg = store.load_checkpoint(path, "fp", LIKE)
    assert n == 7 and msg is None
    assert all(np.array_equal(a, b) for a, b in zip(jax_leaves(tree), jax_leaves(LIKE)))
    assert store.load_checkpoint(path, "other", LIKE)[2].endswith("starting over")
    assert store.load_checkpoint(str(tmp_path / "absent.npz"), "fp", LIKE) == (0, None, None)


# ---------------------------------------------------------------- tuned weights (once jaxsf.tuning exists)

# Every message of jaxsf.tuning.load_weights starts "tuned weights:" and then
# says what was expected: valid JSON, a JSON object, the format tag, or a
# named field and its allowed values.
WEIGHTS_MESSAGE = (r"^tuned weights: (.*: not valid JSON \(|expected a JSON object, got |expected format "
                   r"'jaxsf\.tuned_weights' version 1, got |'(model|horizon|weights|weights\[\d\]|lam|estimator_mu"
                   r"|x_ref|v_ref)' must be )")


def _write(tmp_path_factory, blob):
    path = os.path.join(str(tmp_path_factory.mktemp("h9_w")), "weights.json")
    with open(path, "wb") as f:
        f.write(blob)
    return path


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.one_of(st.text(max_size=100).map(str.encode), JSON.map(lambda v: json.dumps(v).encode())))
def test_load_weights_garbage_gives_value_error(tmp_path_factory, blob):
    """Text that is not a weights file (no random text or JSON value carries
    the format tag): a ValueError that says what was expected."""
    from jaxsf import tuning

    with pytest.raises(ValueError, match=WEIGHTS_MESSAGE):
        tuning.load_weights(_write(tmp_path_factory, blob))


@pytest.mark.parametrize("blob", [b"\xff\xfe", b'{"model": "rbfn\xe9"}', b"\x80" * 10])
def test_load_weights_non_utf8_file_gives_a_named_value_error(tmp_path_factory, blob):
    """A file that is not UTF-8 text is not valid JSON either: the same
    "tuned weights: PATH: not valid JSON" message, not the bare codec error."""
    from jaxsf import tuning

    with pytest.raises(ValueError, match=WEIGHTS_MESSAGE):
        tuning.load_weights(_write(tmp_path_factory, blob))


GOOD_WEIGHTS = {"format": "jaxsf.tuned_weights", "version": 1, "model": "rbfn", "horizon": 20,
                "weights": [25.0, 5.0, 5.0, 25.0, 1.0], "lam": 1e-9, "estimator_mu": 0.1, "x_ref": 0.7, "v_ref": 0.25}


WEIGHTS_CASES = [
    ("model", "cubic", "'model' must be one of ('quadratic', 'rbfn', 'ground_truth'), got 'cubic'"),
    ("horizon", 0, "'horizon' must be an integer >= 1, got 0"),
    ("horizon", 2.0, "'horizon' must be an integer >= 1, got 2.0"),
    ("weights", [1.0] * 4, "'weights' must be a list of 5 numbers, got [1.0, 1.0, 1.0, 1.0]"),
    ("weights", [1.0, 1.0, -2.0, 1.0, 1.0], "'weights[2]' must be a finite number >= 0, got -2.0"),
    ("weights", [1.0, 1.0, 1.0, 1.0, 2e12], "weights[4] must be in [0, 1000000000000.0], got 2000000000000.0"),
    ("lam", -1e-9, "'lam' must be a finite number >= 0, got -1e-09"),
    ("lam", 2e6, "lam must be in [0, 1000000.0], got 2000000.0"),
    ("estimator_mu", 0.0, "'estimator_mu' must be a finite number > 0, got 0.0"),
    ("x_ref", "0.7", "'x_ref' must be a finite number, got '0.7'"),
    ("version", 2, "expected format 'jaxsf.tuned_weights' version 1, got 'jaxsf.tuned_weights' version 2"),
]


@pytest.mark.parametrize("field,value,message", WEIGHTS_CASES, ids=[f"{f}-{i}" for i, (f, _, _) in enumerate(WEIGHTS_CASES)])
def test_load_weights_names_the_bad_field_and_its_range(tmp_path, field, value, message):
    from jaxsf import tuning

    path = str(tmp_path / "weights.json")
    with open(path, "w") as f:
        json.dump(GOOD_WEIGHTS, f)
    assert tuning.load_weights(path).task.weights == tuple(GOOD_WEIGHTS["weights"])  # the base record loads
    with open(path, "w") as f:
        json.dump({**GOOD_WEIGHTS, field: value}, f)
    with pytest.raises(ValueError, match="^" + re.escape("tuned weights: " + message) + "$"):
        tuning.load_weights(path)


# ---------------------------------------------------------------- SIGKILL and resume

SWEEP_ARGS = ["--models", "ground_truth", "--seeds", "0", "1", "--horizons", "1", "--duration", "0.3", "--follow-start", "0.1",
              "--chunk", "5", "--no-progress"]


def _sweep(out, **kw):
    return subprocess.Popen([sys.executable, "-m", "sims.sweep", "--out", out] + SWEEP_ARGS, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def _runs(out):
    with open(os.path.join(out, "results.json")) as f:
        return json.load(f)["runs"]


@pytest.mark.slow
def test_sigkill_mid_sweep_then_resume_is_identical(tmp_path):
    """SIGKILL once DIR/checkpoint.npz exists (mid-way: 30 steps in chunks of
    5), rerun the same command: it resumes from the checkpoint (no
    "starting over") and results.json's runs equal an uninterrupted sweep's."""
    ref, out = str(tmp_path / "h9_ref"), str(tmp_path / "h9_killed")
    p_ref = _sweep(ref)
    p = _sweep(out)
    ck = os.path.join(out, "checkpoint.npz")
    t0 = time.time()
    while not os.path.exists(ck):
        assert p.poll() is None, "the sweep ended before its first checkpoint:\n" + p.stdout.read()
        assert time.time() - t0 < 900
        time.sleep(0.005)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL
    assert not os.path.exists(os.path.join(out, "results.json")), "killed too late: the sweep had finished"
    assert os.path.exists(ck)
    p2 = _sweep(out)
    log2 = p2.communicate(timeout=900)[0]
    assert p2.returncode == 0, log2
    assert "starting over" not in log2 and "computed 2 runs" in log2, log2
    assert not os.path.exists(ck)
    log_ref = p_ref.communicate(timeout=900)[0]
    assert p_ref.returncode == 0, log_ref
    assert _runs(out) == _runs(ref)


def _alive(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            return "State:\tZ" not in f.read()
    except FileNotFoundError:
        return False


def _children(pid):
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc to watch the worker processes")
def test_sigkill_with_workers_leaves_no_orphans_and_resumes(tmp_path):
    """``--workers 2``: SIGKILL the sweep once a worker has checkpointed; both
    workers exit with it (none keeps writing into the folder), and the rerun
    finishes with the records of an uninterrupted sweep."""
    args = ["--models", "ground_truth", "--seeds", "0", "--horizons", "1", "10", "--duration", "0.3", "--follow-start", "0.1",
            "--chunk", "5", "--no-progress", "--workers", "2"]

    def sweep(out):
        return subprocess.Popen([sys.executable, "-m", "sims.sweep", "--out", out] + args, cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    ref, out = str(tmp_path / "ref"), str(tmp_path / "killed")
    p_ref = sweep(ref)
    p = sweep(out)
    t0 = time.time()

    def checkpointed():
        return os.path.isdir(out) and any(f.startswith("checkpoint_") for f in os.listdir(out))

    while not checkpointed():
        assert p.poll() is None, "the sweep ended before a worker checkpoint:\n" + p.stdout.read()
        assert time.time() - t0 < 900
        time.sleep(0.01)
    pids = _children(p.pid)
    assert len(pids) >= 2  # the two workers (and multiprocessing's resource tracker)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    t0 = time.time()
    while any(_alive(q) for q in pids):
        assert time.time() - t0 < 60, "a worker outlived the killed sweep"
        time.sleep(0.1)
    assert not os.path.exists(os.path.join(out, "results.json"))
    p2 = sweep(out)
    log2 = p2.communicate(timeout=900)[0]
    assert p2.returncode == 0, log2
    log_ref = p_ref.communicate(timeout=900)[0]
    assert p_ref.returncode == 0, log_ref
    assert _runs(out) == _runs(ref)
