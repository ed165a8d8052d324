"""Independent reference implementation of the MPC OCP (eq. 19) in CasADi.

Nothing here imports the JAX task/kinematics code: the kinematics, surface
models and task errors are re-derived from ``docs/scenario.md`` in CasADi SX
(:mod:`jaxsf.reference.casadi_model`) so that :mod:`jaxsf.mpc.tasks` and the
JAX solver can be checked against it; :mod:`jaxsf.reference.casadi_ocp`
builds and solves the OCP with FATROP or IPOPT.
"""
from jaxsf.reference.casadi_model import (  # noqa: F401
    rollout,
    shape_of,
    surface_param_vector,
    task_errors_ref,
)
from jaxsf.reference.casadi_ocp import (  # noqa: F401
    OCPSolution,
    ReferenceOCP,
    get_solver,
    kkt_residuals,
    shift_warm,
    solve,
)
