"""jaxsf: differentiable JAX pipeline for contactless surface following with MPC.

Importing the package enables float64 (``jax_enable_x64``): the OCP is solved
to a KKT tolerance of 1e-9 on a cost scaled by 1e4 (SPEC "Convergence"), which
float32 cannot resolve.

It also switches off XLA:CPU's YNNPACK fusions (``XLA_FLAGS``
``--xla_cpu_experimental_ynn_fusion_type=``) unless ``XLA_FLAGS`` already
sets that flag or ``JAXSF_KEEP_XLA_FLAGS`` is set; this takes effect only if
no JAX backend has been initialised yet.  Measured on a 2-core x86_64 CPU
(jax 0.10.2), 50 closed-loop steps x 10 runs: N = 50 quadratic 7.4 -> 3.5 s,
RBFN 7.1 -> 3.7 s, ground truth 7.9 -> 6.0 s; N <= 30 unchanged.  YNNPACK
takes the small batched dots and reductions over the horizon (arrays of
>= 4096 elements), where its call overhead exceeds the work.  Applied only
for jaxlib versions known to have the flag (XLA aborts on unknown flags).
"""
import os as _os


def _cpu_xla_flags() -> None:
    from importlib import metadata

    if _os.environ.get("JAXSF_KEEP_XLA_FLAGS"):
        return
    flags = _os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        return
    try:
        ver = tuple(int(v) for v in metadata.version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001  (no metadata: leave the flags alone)
        return
    if ver in _YNN_FLAG_JAXLIB:
        _os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_experimental_ynn_fusion_type=".strip()


# jaxlib (major, minor) versions checked to know --xla_cpu_experimental_ynn_fusion_type.
_YNN_FLAG_JAXLIB = {(0, 10)}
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
