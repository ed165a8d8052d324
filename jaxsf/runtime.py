"""Process-wide settings, in one place.

Importing jaxsf changes nothing about the process.  A program that uses it
calls :func:`setup` once, before it first uses JAX (the command-line tools
in ``sims/`` do so at the top of their ``main``; ``tests/conftest.py`` does
so for the test session):

* float64 (``jax_enable_x64``): the OCP is solved to a KKT tolerance of
  1e-9 on a cost scaled by 1e4 (docs/scenario.md, "Convergence"), which
  float32 cannot resolve.  :func:`require_x64` is the check the library
  makes where it starts a computation.
* XLA flags, each only where ``XLA_FLAGS`` does not already name it and
  only before JAX starts its backend (XLA reads them then):

  - XLA:CPU's YNNPACK fusions off (``--xla_cpu_experimental_ynn_fusion_type=``)
    and its elemental IR emitter instead of the MLIR fusion emitters
    (``--xla_cpu_use_fusion_emitters=false``), for the jaxlib versions known
    to have them (XLA aborts on an unknown flag): YNNPACK takes the small
    batched dots over the horizon, where its call overhead exceeds the work,
    and the elemental emitter compiles the sweep's programs in about 60 %
    of the time.  Measured figures: docs/benchmarks.md.
  - ``cpu_devices``: that many XLA CPU devices (``--xla_force_host_platform_device_count``,
    replacing a count ``XLA_FLAGS`` already names).
  - ``single_thread``: XLA:CPU's Eigen thread pool off
    (``--xla_cpu_multi_thread_eigen=false``), as single-instance benchmarks
    against single-threaded solvers need.
  - ``gpu``: XLA:GPU runs while loops and conditionals inside command
    buffers (a loop trip does not return to the host for its condition).

* ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` unless set (``gpu``): the sweep
  needs a fraction of a GiB, and reserving 75 % of the card costs start-up time.
* The persistent compilation cache (``compile_cache``: a folder, "" for none).
* ``cpus``: pin this process to those cores (before JAX starts threads, which
  inherit the affinity).
* ``platform``: the JAX platform to use (``jax_platforms``, e.g. "cpu" on a
  GPU host, for work the host's cores do faster than the card: the tuning's
  few long sequential closed loops, one per XLA CPU device).

``JAXSF_KEEP_XLA_FLAGS=1`` leaves ``XLA_FLAGS`` as the user set it.
"""
from __future__ import annotations

import os
from typing import Dict, Iterable, Optional

# The XLA:CPU flags (name, value) and the jaxlib (major, minor) versions checked to know them.
CPU_FLAGS = (("xla_cpu_experimental_ynn_fusion_type", ""), ("xla_cpu_use_fusion_emitters", "false"))
CPU_FLAGS_JAXLIB = {(0, 10)}
GPU_FLAGS = (("xla_gpu_enable_command_buffer", "+WHILE,+CONDITIONAL"),)
SINGLE_THREAD_FLAGS = (("xla_cpu_multi_thread_eigen", "false"),)


def _jaxlib_version():
    from importlib import metadata

    try:
        return tuple(int(v) for v in metadata.version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001  (no metadata: treat as unknown)
        return None


def add_xla_flags(flags: Iterable, replace: Iterable[str] = ()) -> None:
    """Append ``--name=value`` to ``XLA_FLAGS`` for each (name, value) that
    it does not already name, or that is in ``replace`` (its old value is
    dropped); nothing with ``JAXSF_KEEP_XLA_FLAGS`` set."""
    if os.environ.get("JAXSF_KEEP_XLA_FLAGS"):
        return
    replace = set(replace)
    cur = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                   if f.lstrip("-").split("=", 1)[0] not in replace)
    for name, value in flags:
        if name not in cur:
            cur = f"{cur} --{name}={value}".strip()
    os.environ["XLA_FLAGS"] = cur


def backend_started() -> bool:
    """Whether JAX has started a backend, after which XLA_FLAGS have no effect."""
    import jax._src.xla_bridge as xb  # no public equivalent

    return xb.backends_are_initialized()


def setup(*, cpu_devices: Optional[int] = None, single_thread: bool = False, gpu: bool = True,
          compile_cache: Optional[str] = None, cpus: Optional[Iterable[int]] = None,
          platform: Optional[str] = None) -> bool:
    """Apply the process-wide settings of the module docstring.  Returns
    whether the XLA flags can still take effect (False: a backend had
    already started, and only the other settings were applied)."""
    if cpus is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(int(c) for c in cpus))
    effective = not backend_started()
    flags = list(CPU_FLAGS) if _jaxlib_version() in CPU_FLAGS_JAXLIB else []
    if cpu_devices is not None:
        if not isinstance(cpu_devices, int) or cpu_devices < 1:
            raise ValueError(f"cpu_devices must be an integer >= 1, got {cpu_devices!r}")
        flags.append(("xla_force_host_platform_device_count", str(cpu_devices)))
    if single_thread:
        flags += list(SINGLE_THREAD_FLAGS)
    if gpu:
        flags += list(GPU_FLAGS)
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    if effective:
        # An explicit device count wins over an inherited one (a worker
        # process of a sweep that asked for one device per core).
        add_xla_flags(flags, replace=["xla_force_host_platform_device_count"] if cpu_devices is not None else [])
    import jax

    jax.config.update("jax_enable_x64", True)
    if platform is not None and effective:
        jax.config.update("jax_platforms", platform)
    if compile_cache:
        jax.config.update("jax_compilation_cache_dir", compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return effective


def require_x64() -> None:
    """Raise a ValueError unless float64 is enabled (:func:`setup`)."""
    import jax

    if not jax.config.read("jax_enable_x64"):
        raise ValueError("jaxsf computes in float64: call jaxsf.runtime.setup() (or set JAX_ENABLE_X64=1) "
                         "before the first JAX computation")


def device_memory() -> Dict[str, int]:
    """{"peak_bytes_in_use", "bytes_limit"} of the first JAX device, as its
    allocator reports them (GPU); {} where it reports none (CPU)."""
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return {k: int(stats[k]) for k in ("peak_bytes_in_use", "bytes_limit") if k in stats}
