"""jaxsf: differentiable JAX pipeline for contactless surface following with MPC.

Importing the package enables float64 (``jax_enable_x64``): the OCP is solved
to a KKT tolerance of 1e-9 on a cost scaled by 1e4 (SPEC "Convergence"), which
float32 cannot resolve.

It also sets two XLA:CPU flags (``XLA_FLAGS``), each unless ``XLA_FLAGS``
already names it or ``JAXSF_KEEP_XLA_FLAGS`` is set; they take effect only
if no JAX backend has been initialised yet, and are applied only for jaxlib
versions known to have them (XLA aborts on unknown flags).  Both measured on
a 2-core x86_64 CPU, jax 0.10.2:

* ``--xla_cpu_experimental_ynn_fusion_type=`` (YNNPACK fusions off).  50
  closed-loop steps x 10 runs: N = 50 quadratic 7.4 -> 3.5 s, RBFN 7.1 ->
  3.7 s, ground truth 7.9 -> 6.0 s; N <= 30 unchanged.  YNNPACK takes the
  small batched dots and reductions over the horizon (arrays of >= 4096
  elements), where its call overhead exceeds the work.
* ``--xla_cpu_use_fusion_emitters=false`` (XLA:CPU's elemental IR emitter
  instead of its MLIR fusion emitters).  Compiling a sweep program (one
  core, 50 steps of 4 runs, ``lower().compile()``): ground truth N = 50
  13.0 -> 8.6 s, RBFN N = 50 16.5 -> 10.3 s, quadratic N = 10..20 11.1 ->
  6.5 s, and its 50 steps run 6-14 % faster (1.27 -> 1.09 s, 1.22 -> 1.09 s,
  1.15 -> 1.08 s).  Compilation is a third of a cold CPU sweep.  Results
  change at round-off level (different fused kernels).  Not everywhere
  faster: single solves with one XLA thread (``sims.bench_mpc``) take a
  median 1.13x as long (0.83-1.67x over 27 model/horizon rows;
  docs/results/cpu_bench_mpc_latency_v5).
"""
import os as _os


def _cpu_xla_flags() -> None:
    from importlib import metadata

    if _os.environ.get("JAXSF_KEEP_XLA_FLAGS"):
        return
    try:
        ver = tuple(int(v) for v in metadata.version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001  (no metadata: leave the flags alone)
        return
    if ver not in _CPU_FLAGS_JAXLIB:
        return
    flags = _os.environ.get("XLA_FLAGS", "")
    for name, value in _CPU_FLAGS:
        if name not in flags:
            flags = f"{flags} --{name}={value}".strip()
    _os.environ["XLA_FLAGS"] = flags


# The flags (name, value) and the jaxlib (major, minor) versions checked to know them.
_CPU_FLAGS = (("xla_cpu_experimental_ynn_fusion_type", ""), ("xla_cpu_use_fusion_emitters", "false"))
_CPU_FLAGS_JAXLIB = {(0, 10)}
_cpu_xla_flags()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxsf.config import (  # noqa: E402
    EstimatorConfig,
    ExperimentConfig,
    MPCConfig,
    RobotConfig,
    SimConfig,
    SurfaceConfig,
    SweepConfig,
    TaskConfig,
    ToolConfig,
    default_config,
    default_sweep,
)

__all__ = [
    "EstimatorConfig", "ExperimentConfig", "MPCConfig", "RobotConfig", "SimConfig",
    "SurfaceConfig", "SweepConfig", "TaskConfig", "ToolConfig", "default_config", "default_sweep",
]
__version__ = "0.1.0"
