"""jaxsf: differentiable JAX pipeline for contactless surface following with MPC.

Importing the package changes nothing about the process.  Call
:func:`jaxsf.runtime.setup` once before the first computation: it enables
float64, which the solver needs (docs/scenario.md, "Convergence"), and the
XLA settings the command-line tools use.

The pipeline, stage by stage (each a package; the names below are its
public entry points):

* :mod:`jaxsf.robot`: UR10 kinematics and the plants;
* :mod:`jaxsf.surface`: the B-spline ground truth and the surface models;
* :mod:`jaxsf.sensing`: the line laser and the estimator;
* :mod:`jaxsf.mpc`: the OCP and the interior-point SQP solver, :func:`solve`;
* :mod:`jaxsf.loop`: one closed loop, :func:`closed_loop` of a
  :class:`LoopStatic` and :class:`RunParams` (:func:`make_run`),
  :func:`summarize`;
* :mod:`jaxsf.sweep`: many closed loops, resumable, :func:`run_sweep`;
* :mod:`jaxsf.report`: the paper's claims (:func:`judge`, :func:`claims_table`),
  tables and figures;
* :mod:`jaxsf.tuning`: gradient-based tuning through the closed loop;
* :mod:`jaxsf.mjx` (MuJoCo MJX plant and ray-cast laser) and
  :mod:`jaxsf.reference` (CasADi + FATROP/IPOPT), imported on demand.

Configuration: :class:`ExperimentConfig` and its sections with the
defaults of docs/scenario.md, :class:`SweepConfig`.
"""
from jaxsf import runtime
from jaxsf.config import (EstimatorConfig, ExperimentConfig, MPCConfig, RobotConfig, SimConfig, SurfaceConfig,
                          SweepConfig, TaskConfig, ToolConfig, default_config, default_sweep)
from jaxsf.loop.closed_loop import LoopStatic, RunParams, RunSummary, StepLog, closed_loop, make_run, summarize
from jaxsf.mpc.solver import Solution, Stats, solve
from jaxsf.report.claims import judge, table as claims_table
from jaxsf.sweep import RunKey, SweepResult, run_sweep

__all__ = [
    "EstimatorConfig", "ExperimentConfig", "LoopStatic", "MPCConfig", "RobotConfig", "RunKey", "RunParams",
    "RunSummary", "SimConfig", "Solution", "Stats", "StepLog", "SurfaceConfig", "SweepConfig", "SweepResult",
    "TaskConfig", "ToolConfig", "claims_table", "closed_loop", "default_config", "default_sweep", "judge",
    "make_run", "run_sweep", "runtime", "solve", "summarize",
]
__version__ = "0.1.0"
