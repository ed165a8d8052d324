"""Traced programs kept on disk (``jax.export``), so a rerun skips tracing.

Why
---
JAX's persistent compilation cache skips XLA's compilation, not the Python
tracing and lowering that come before it.  For the sweep's advance program
(600-step closed loop, vmapped solver and estimator loops) that is most of a
warm first call: on a 2-core x86_64 CPU 4.6 s tracing and 0.7 s lowering of
the 50-step program, 1.3 s + 0.4 s for the start program, against 0.7 s and
0.2 s to load both compiled programs from the cache.

:func:`cached_program` exports a jitted function once per input signature
and code version (``jax.export``: StableHLO, serialised), and on a later
call in any process deserialises it instead of tracing.  The program that
runs is always the exported one, ``jax.jit(exported.call)``, first time or
not, so a cold and a warm run execute the same module (and the compilation
cache serves the second).

What keys a program: the caller's ``name`` and ``static_key`` (the static
structure, e.g. ``repr`` of the loop's static config), the flattened input
structure with every leaf's shape and dtype (weak types are dropped:
deserialisation drops them, so every program is exported for strongly
typed inputs), the jax / jaxlib /
mujoco-mjx versions, the x64 flag, the backend, device kind and count, and a
hash of the source of every module of this package (a code change
re-exports).  Anything else a traced function closes over must be in
``static_key``.

Limits: one device, one process (with several the program is sharded and is
traced as usual); a function ``jax.export`` refuses (e.g. with callbacks)
is traced as usual, with the reason reported.  The
fused Riccati kernel is a Triton custom call, which ``jax.export`` refuses
by default because Triton IR is not stable across versions; here the key
holds the exact versions, so the check is disabled for it.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.util
import io
import os
import pickle
from typing import Any, Callable, List, NamedTuple, Optional

import jax
import numpy as np

from jaxsf.sweep.store import atomic_write_bytes

_MAGIC = b"jaxsf-export-1\n"
_TRITON = "__gpu$xla.gpu.triton"


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """sha256 of every ``.py`` file of the jaxsf package (path and bytes)."""
    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for d, dirs, files in os.walk(root):
        dirs.sort()
        for f in sorted(files):
            if f.endswith(".py"):
                p = os.path.join(d, f)
                h.update(os.path.relpath(p, root).encode() + b"\0")
                with open(p, "rb") as fh:
                    h.update(fh.read())
    return h.hexdigest()


def _versions() -> str:
    from importlib import metadata

    out = []
    for dist in ("jax", "jaxlib", "mujoco-mjx"):
        try:
            out.append(f"{dist}={metadata.version(dist)}")
        except metadata.PackageNotFoundError:
            out.append(f"{dist}=none")
    return ",".join(out)


def _leaf_spec(x) -> jax.ShapeDtypeStruct:
    # Strongly typed: a deserialised Exported has no weak types, so a fresh
    # export must not have them either (its outputs, the next program's
    # inputs, would key differently from a loaded one's).
    return jax.ShapeDtypeStruct(np.shape(x), jax.dtypes.result_type(x))


def program_key(name: str, static_key: str, args) -> str:
    """The hex key of :func:`cached_program` (see the module docstring)."""
    leaves, tree = jax.tree.flatten(args)
    specs = [(tuple(s.shape), str(s.dtype)) for s in map(_leaf_spec, leaves)]
    dev = jax.devices()
    parts = (name, static_key, str(tree), repr(specs), _versions(), bool(jax.config.jax_enable_x64),
             jax.default_backend(), dev[0].device_kind, len(dev), jax.process_count(), source_hash())
    return hashlib.sha256(repr(parts).encode()).hexdigest()


class Program(NamedTuple):
    """A program of :func:`cached_program`.

    call: ``call(*args) -> out`` with the pytree structures of the traced
    function; out_shapes: the output pytree of ShapeDtypeStructs (no trace
    needed); hit: whether it was loaded from disk; path: its file (None when
    not cached); problem: None, or why the disk cache was not used as is (an
    unreadable file replaced, an unexportable function, no flatbuffers).
    """

    call: Callable
    out_shapes: Any
    hit: bool
    path: Optional[str]
    problem: Optional[str]


def _wrap(exported, in_tree, out_tree) -> Callable:
    run = jax.jit(exported.call)
    device = jax.devices()[0]

    def call(*args):
        leaves, tree = jax.tree.flatten(args)
        if tree != in_tree:
            raise ValueError(f"cached program called with inputs of structure {tree}, exported for {in_tree}")
        # The program was exported for strongly typed inputs; a weakly typed
        # one (e.g. an eager start state's step counter) would make jit
        # compile a second variant beside the one the outputs feed back
        # (measured on the CPU sweep: a second compilation per program).
        leaves = [jax.lax.convert_element_type(x, x.dtype) if getattr(x, "weak_type", False) else x for x in leaves]
        # Likewise uncommitted inputs (eager or host arrays) against the
        # committed outputs of a previous call: jit(exported.call) compiles one
        # variant per input placement (the CPU sweep compiled each program twice).
        leaves = jax.device_put(leaves, device)
        return jax.tree.unflatten(out_tree, run(*leaves))

    call.jitted = run  # for tests: one compiled variant per program
    return call


def _export(fn, args):
    """(exported, in_tree, out_tree) of ``fn(*args)`` over flat leaves."""
    leaves, in_tree = jax.tree.flatten(args)
    box: List = []

    def flat(*xs):
        out_leaves, out_tree = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, list(xs))))
        box.append(out_tree)
        return out_leaves

    exp = jax.export.export(jax.jit(flat), disabled_checks=[jax.export.DisabledSafetyCheck.custom_call(_TRITON)])(
        *map(_leaf_spec, leaves))
    return exp, in_tree, box[-1]


def _read(path: str):
    with open(path, "rb") as f:
        blob = f.read()
    if not blob.startswith(_MAGIC):
        raise ValueError("not a jaxsf export file")
    buf = io.BytesIO(blob[len(_MAGIC):])
    in_tree, out_tree = pickle.load(buf)
    return jax.export.deserialize(bytearray(buf.read())), in_tree, out_tree


def _write(path: str, exported, in_tree, out_tree) -> None:
    buf = io.BytesIO()
    buf.write(_MAGIC)
    pickle.dump((in_tree, out_tree), buf)
    buf.write(exported.serialize())
    atomic_write_bytes(path, buf.getvalue())


def cached_program(fn: Callable, args: tuple, name: str, static_key: str, cache_dir: Optional[str]) -> Program:
    """``fn`` (jittable, pure) as a :class:`Program` for inputs like ``args``
    (a tuple of positional arguments; pytrees of arrays).

    ``cache_dir``: folder of the exported programs (created if missing);
    None or "": plain ``jax.jit(fn)``, traced as usual (``hit`` False,
    ``path`` None), as also with several devices or processes.
    A file that cannot be read or deserialised is replaced and reported in
    ``problem``, and a function ``jax.export`` refuses (e.g. one with
    callbacks) runs as plain ``jax.jit(fn)`` with the reason in ``problem``:
    neither fails the call.
    """
    problem = None
    if cache_dir and importlib.util.find_spec("flatbuffers") is None:
        problem, cache_dir = "flatbuffers is not installed (jax.export needs it): programs are traced every time", None
    if not cache_dir or len(jax.devices()) > 1 or jax.process_count() > 1:
        return _plain(fn, args, problem)
    os.makedirs(cache_dir, exist_ok=True)
    path = os.path.join(cache_dir, f"{name}-{program_key(name, static_key, args)[:40]}.jaxexport")
    kept = _LOADED.get(path)
    if kept is not None and kept[0] == _stamp(path):
        return kept[1]
    if os.path.exists(path):
        try:
            exp, in_tree, out_tree = _read(path)
            return _keep(path, Program(_wrap(exp, in_tree, out_tree), _out_shapes(exp, out_tree), True, path, None))
        except Exception as exc:  # noqa: BLE001  (a stale or truncated file: export again)
            problem = f"{path}: unreadable exported program ({type(exc).__name__}: {str(exc)[:200]}); re-exported"
    try:
        exp, in_tree, out_tree = _export(fn, args)
    except Exception as exc:  # noqa: BLE001  (something jax.export refuses: trace as usual, say why)
        return _plain(fn, args, f"{name}: not exportable ({type(exc).__name__}: {str(exc)[:200]}); traced every time")
    _write(path, exp, in_tree, out_tree)
    # Run what a later process will load (no weak types), not the in-memory export.
    exp = jax.export.deserialize(exp.serialize())
    return _keep(path, Program(_wrap(exp, in_tree, out_tree), _out_shapes(exp, out_tree), False, path, problem))


# Programs this process has loaded or exported, by file and the file's
# (mtime, size): a second sweep with the same program (another configuration
# of the same shapes) calls the same jitted function, compiled once, instead
# of deserialising, lowering and loading it from the compilation cache
# again; a file changed since is read again.
_LOADED: dict = {}


def _stamp(path: str):
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size


def _keep(path: str, program: Program) -> Program:
    _LOADED[path] = (_stamp(path), program._replace(hit=True, problem=None))
    return program


def _plain(fn, args, problem) -> Program:
    # An already jitted fn is used as it is: a new jit around it would not
    # share its trace cache (e.g. make_advance's lru-cached programs).
    f = fn if hasattr(fn, "lower") else jax.jit(fn)
    return Program(f, jax.eval_shape(f, *args), False, None, problem)


def _out_shapes(exported, out_tree):
    return jax.tree.unflatten(out_tree, [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exported.out_avals])
