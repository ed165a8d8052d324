"""jaxsf: differentiable JAX pipeline for contactless surface following with MPC.

Importing the package enables float64 (``jax_enable_x64``): the OCP is solved
to a KKT tolerance of 1e-9 on a cost scaled by 1e4 (SPEC "Convergence"), which
float32 cannot resolve.
"""
import jax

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
