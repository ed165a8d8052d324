"""jaxsf: differentiable JAX pipeline for contactless surface following with MPC.

Importing the package changes nothing about the process.  Call
:func:`jaxsf.runtime.setup` once before the first computation: it enables
float64, which the solver needs (docs/scenario.md, "Convergence"), and the
XLA settings the command-line tools use.

The public API, stage by stage:

* configuration: :class:`ExperimentConfig` and its sections, :class:`SweepConfig`,
  :func:`default_config`, :func:`default_sweep`;
* one closed loop: :mod:`jaxsf.loop.closed_loop` (``LoopStatic``, ``make_run``,
  ``closed_loop``, ``summarize``);
* the sweep: :func:`jaxsf.sweep.execute.run_sweep`;
* the claims: :func:`jaxsf.report.claims.judge`, :func:`jaxsf.report.claims.table`;
* the solver: :func:`jaxsf.mpc.solver.solve`.
"""
from jaxsf import runtime
from jaxsf.config import (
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
    "SurfaceConfig", "SweepConfig", "TaskConfig", "ToolConfig", "default_config", "default_sweep", "runtime",
]
__version__ = "0.1.0"
