"""jaxsf.sweep.programs: traced programs on disk give the jitted function's
values bit for bit, skip tracing when loaded, and never fail on a bad file."""
import dataclasses
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsf
from jaxsf.loop import closed_loop as sim
from jaxsf import sweep as sw
from jaxsf.sweep import programs as ec

jax.config.update("jax_enable_x64", True)

pytestmark = pytest.mark.skipif(len(jax.devices()) != 1, reason="the disk cache serves one-device processes")


class _State(NamedTuple):
    x: jnp.ndarray
    k: jnp.ndarray
    extra: object = None


def _fn(calls):
    def fn(s, scale):
        calls.append(1)  # counts traces (Python runs only while tracing)

        def body(c, _):
            x, k = c
            return (jnp.sin(x) * scale + k, k + 1), jnp.sum(x)

        (x, k), hist = jax.lax.scan(body, (s.x, s.k), None, length=7)
        return _State(x, k), {"hist": hist, "none": None}

    return fn


def _args():
    return _State(jnp.linspace(0.0, 1.0, 5), jnp.asarray(0)), jnp.asarray(1.5)


def _equal(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert np.asarray(x).dtype == np.asarray(y).dtype


def test_cold_then_loaded_equal_jit_and_loaded_does_not_trace(tmp_path):
    calls = []
    fn = _fn(calls)
    ref = jax.jit(_fn([]))(*_args())
    cold = ec.cached_program(fn, _args(), "f", "static", str(tmp_path))
    assert not cold.hit and os.path.exists(cold.path) and cold.problem is None
    assert len(calls) == 1
    _equal(cold.call(*_args()), ref)
    warm = ec.cached_program(fn, _args(), "f", "static", str(tmp_path))
    assert warm.hit and warm.path == cold.path
    assert len(calls) == 1  # loaded, not traced
    _equal(warm.call(*_args()), ref)
    shapes = jax.eval_shape(jax.jit(fn), *_args())
    assert jax.tree.structure(warm.out_shapes) == jax.tree.structure(shapes)
    assert all((a.shape, a.dtype) == (b.shape, b.dtype)
               for a, b in zip(jax.tree.leaves(warm.out_shapes), jax.tree.leaves(shapes)))
    # The loaded program's outputs feed it again (no weak types to key on).
    out = warm.call(*_args())
    again = ec.cached_program(fn, (out[0], jnp.asarray(1.5)), "f", "static", str(tmp_path))
    assert again.hit


def test_one_compilation_for_eager_and_fed_back_inputs(tmp_path):
    """Weakly typed, uncommitted inputs (an eager start state) and the
    committed, strongly typed outputs fed back run one compiled variant."""
    p = ec.cached_program(_fn([]), _args(), "f", "static", str(tmp_path))
    s, c = _args()
    assert s.k.weak_type
    out = p.call(s, c)
    out = p.call(out[0], jnp.asarray(np.float64(1.5)))
    p.call(out[0], c)
    assert p.call.jitted._cache_size() == 1


def test_key_changes_with_shapes_static_key_and_name(tmp_path):
    fn = _fn([])
    base = ec.program_key("f", "s", _args())
    assert ec.program_key("f", "s", _args()) == base
    assert ec.program_key("g", "s", _args()) != base
    assert ec.program_key("f", "t", _args()) != base
    s, c = _args()
    assert ec.program_key("f", "s", (s._replace(x=jnp.zeros(6)), c)) != base
    assert ec.program_key("f", "s", (s._replace(k=jnp.asarray(0, jnp.int32)), c)) != base
    assert ec.program_key("f", "s", (s._replace(extra=jnp.zeros(1)), c)) != base
    a = ec.cached_program(fn, _args(), "f", "s", str(tmp_path))
    b = ec.cached_program(fn, (s._replace(x=jnp.zeros(6)), c), "f", "s", str(tmp_path))
    assert a.path != b.path and not b.hit


def test_bad_file_is_reported_and_replaced(tmp_path):
    calls = []
    fn = _fn(calls)
    p = ec.cached_program(fn, _args(), "f", "s", str(tmp_path))
    with open(p.path, "r+b") as f:
        f.truncate(40)
    q = ec.cached_program(fn, _args(), "f", "s", str(tmp_path))
    assert not q.hit and "unreadable exported program" in q.problem and len(calls) == 2
    _equal(q.call(*_args()), jax.jit(_fn([]))(*_args()))
    assert ec.cached_program(fn, _args(), "f", "s", str(tmp_path)).hit  # the replacement loads


def test_no_cache_dir_is_plain_jit_and_structure_is_checked(tmp_path):
    fn = _fn([])
    p = ec.cached_program(fn, _args(), "f", "s", None)
    assert p.path is None and not p.hit
    _equal(p.call(*_args()), jax.jit(fn)(*_args()))
    q = ec.cached_program(fn, _args(), "f", "s", str(tmp_path))
    with pytest.raises(ValueError, match="structure"):
        q.call(_args()[0]._replace(extra=jnp.zeros(1)), jnp.asarray(1.5))


def test_run_sweep_with_program_cache_equals_without_and_skips_tracing(tmp_path, monkeypatch):
    """The GPU layout (one vmapped program): records with the disk
    cache, cold and loaded, equal those without it in every field, and the
    loaded run never traces the closed loop."""
    cfg = jaxsf.default_config()
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, duration=0.1, follow_start=0.05))
    sweep = jaxsf.SweepConfig(seeds=(0,), models=("quadratic", "rbfn"), horizons=(1, 3))
    kw = dict(chunk_steps=5, progress=False, vmap=True, save_traces=False)
    ref = sw.run_sweep(sweep, cfg, str(tmp_path / "ref"), **kw)
    cache = str(tmp_path / "programs")
    cold = sw.run_sweep(sweep, cfg, str(tmp_path / "cold"), program_cache=cache, **kw)
    assert sorted(f.split("-")[0] for f in os.listdir(cache)) == ["advance", "init"]

    def no_trace(*a, **k):
        raise AssertionError("the closed loop was traced")

    monkeypatch.setattr(sim, "loop_step", no_trace)
    monkeypatch.setattr(sim, "loop_init", no_trace)
    warm = sw.run_sweep(sweep, cfg, str(tmp_path / "warm"), program_cache=cache, **kw)
    assert ref.computed == cold.computed == warm.computed == 4
    assert ref.records == cold.records == warm.records
    assert not warm.problems


def test_unexportable_function_runs_as_jit_and_says_why(tmp_path):
    """A host callback cannot be exported: the program is plain jit, the
    reason is in ``problem``, nothing is written."""
    def fn(x):
        return jax.pure_callback(lambda a: np.sin(a), jax.ShapeDtypeStruct(x.shape, x.dtype), x) + 1.0

    x = jnp.linspace(0.0, 1.0, 4)
    p = ec.cached_program(fn, (x,), "cb", "s", str(tmp_path))
    assert p.path is None and not p.hit and "not exportable" in p.problem
    np.testing.assert_array_equal(np.asarray(p.call(x)), np.sin(np.asarray(x)) + 1.0)
    assert os.listdir(tmp_path) == []


def test_a_program_is_loaded_once_per_process(tmp_path):
    """A second sweep with the same program (another configuration of the
    same shapes) gets the same jitted function, compiled once; a file that
    changed since is read again."""
    calls = []
    fn = _fn(calls)
    a = ec.cached_program(fn, _args(), "f", "s", str(tmp_path))
    b = ec.cached_program(fn, _args(), "f", "s", str(tmp_path))
    assert b.hit and b.call is a.call and b.problem is None and len(calls) == 1
    a.call(*_args())
    b.call(*_args())
    assert b.call.jitted._cache_size() == 1
    with open(a.path, "ab") as f:
        f.write(b"")
    os.utime(a.path, ns=(1, 1))
    c = ec.cached_program(fn, _args(), "f", "s", str(tmp_path))
    assert c.hit and c.call is not a.call
