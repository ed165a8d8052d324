"""The MPC OCP of eq. 19 built in CasADi and solved with FATROP or IPOPT.

This is the *independent reference* for the JAX SQP solver.  The task
errors and everything under them come from the CasADi model of
:mod:`jaxsf.reference.casadi_model`, re-derived from ``docs/scenario.md``
without the JAX code.

The NLP (one per model kind, horizon, surface-parameter shape, solver and
solver settings; compiled once and cached, see :func:`get_solver`)::

    w = (x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N)       (stage-wise)
    minimise    obj_scale * sum_{k=0}^{N-1} dt [e(x_{k+1})^T W e(x_{k+1}) + lam u_k^T u_k]
    subject to  x_{k+1} - (A x_k + B u_k) = 0            (gap-closing form, k = 0..N-1)
                x_0 = measured state                     (lbx = ubx)
                q_k in [q_min, q_max], qd_k in [-qd_max, qd_max]   (k = 1..N)
                u_k in [-u_max, u_max]                   (k = 0..N-1)

with the exact zero-order-hold double integrator A = [[I, dt I], [0, I]],
B = [[dt^2/2 I], [dt I]].  Everything that changes between closed-loop steps
or surfaces is an NLP *parameter* (surface-model parameters, surface frame,
weights, x_ref, v_ref, lam), so one compiled solver serves a whole sweep of a
model kind and horizon.  The objective passed to the solver is multiplied by
``obj_scale`` (1e4, docs/scenario.md, "Convergence"); reported objectives are unscaled.
Multipliers (``lam_g``, ``lam_x``) are those of the *scaled* problem.

Solvers
-------
``fatrop`` (the paper's solver): ``structure_detection='auto'`` (the
stage-wise ordering and the gap-closing form above are what it needs; every
g is an equality, passed as ``equality``), exact Lagrangian Hessian, ``tol``
1e-9 by default, ``acceptable_iter`` = 10^9 so it never stops at the looser
"acceptable" level (FATROP's ``acceptable_iter = 0`` means *stop at the first
acceptable iterate*, with return status 1 and ``success = False``; IPOPT's 0
means *never*).

``ipopt``: exact Hessian, ``tol`` 1e-10 by default, ``mu_strategy =
'adaptive'`` (meant for warm-started MPC solves; the converged point is the
same to tolerance, which the tests check against FATROP), ``acceptable_iter = 0``, ``bound_relax_factor = 0`` so the
returned point satisfies the box limits exactly rather than to 1e-8 relaxed
bounds, and the default gradient-based NLP scaling.

FATROP widens every finite bound by 1e-8 max(1, |b|) internally (there is
no option to turn that off), so the bounds handed to it are tightened by that
amount: the box it enforces is the scenario's box to rounding (see
``ReferenceOCP.solver_bounds``).  IPOPT runs with ``bound_relax_factor = 0``.

By default the whole NLP is one SX graph (``expand = True``), evaluated by
CasADi's virtual machine: it builds in seconds.  ``jit=True`` instead builds
an MX graph that calls one SX stage-cost function and compiles the solver's
functions with the system C compiler (``gcc -O2``, CasADi's ``shell``
compiler): each evaluation is several times faster.  A build compiles for
minutes the first time; the objects are kept on disk
(:mod:`jaxsf.reference.cc_cache`), so later builds of the same OCP, in any
process, take seconds (and builds are cached per process as well).  Fully expanded SX *plus* jit is not offered:
the generated C file would hold every stage's Hessian inline, whose
compilation costs far more than it saves.

``solve_time_s`` is IPOPT's ``t_wall_total``; the FATROP interface reports
no total, so for FATROP it is the wall time measured around the call.
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import casadi as ca
import numpy as np

from jaxsf.config import RobotConfig, ToolConfig
from jaxsf.reference import cc_cache
from jaxsf.reference.casadi_model import (
    KINDS,
    N_COMMON,
    NU,
    NX,
    dynamics_matrices,
    n_surface_params,
    param_vector,
    rollout,
    shape_of,
    split_params,
    task_errors_sx,
)

SOLVERS = ("fatrop", "ipopt")
DEFAULT_TOL = {"fatrop": 1e-9, "ipopt": 1e-10}
OBJ_SCALE = 1e4
FATROP_BOUND_RELAX = 1e-8  # FATROP's fixed internal bound relaxation (see ReferenceOCP.solver_bounds)


# ---------------------------------------------------------------------------
# The OCP solver
# ---------------------------------------------------------------------------

@contextlib.contextmanager
def _in_fresh_dir():
    """Run in a new temporary working directory (CasADi's jit writes its C
    files there), then return to the previous one and remove it (the
    shared library is loaded by then)."""
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="jaxsf_jit_") as d:
        os.chdir(d)
        try:
            yield
        finally:
            os.chdir(cwd)


@contextlib.contextmanager
def _quiet_fd(enabled=True):
    """Silence C-level stdout (FATROP prints its banner/iterations on fd 1)."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    fd = sys.stdout.fileno() if hasattr(sys.stdout, "fileno") else 1
    try:
        saved = os.dup(1)
    except OSError:  # pragma: no cover
        yield
        return
    del fd
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        try:
            sys.stdout.flush()
        except Exception:  # pragma: no cover
            pass
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


@dataclass
class ReferenceOCP:
    """One compiled CasADi OCP solver for a (model kind, surface-parameter shape,
    horizon, solver, settings).  Prefer :func:`get_solver` (cached).

    ``shape``: () for quadratic, (n_rbf,) for rbfn, (nx, ny) for ground truth.
    ``options``: extra solver options merged into the plugin dict (e.g.
    ``{'max_iter': 5}``).  ``warm_duals``: also warm-start the multipliers
    (FATROP/IPOPT ``warm_start_init_point``); by default only the primal
    trajectory is warm-started.
    """

    kind: str
    horizon: int
    shape: Tuple[int, ...]
    solver: str = "fatrop"
    tol: Optional[float] = None
    max_iter: int = 500
    obj_scale: float = OBJ_SCALE
    dt: float = 0.01
    robot: RobotConfig = field(default_factory=RobotConfig)
    tool: ToolConfig = field(default_factory=ToolConfig)
    jit: bool = False
    warm_duals: bool = False
    options: Optional[Tuple[Tuple[str, Any], ...]] = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon!r}")
        if self.tol is None:
            self.tol = DEFAULT_TOL[self.solver]
        t0 = time.perf_counter()
        self._build()
        self.build_time_s = time.perf_counter() - t0

    # -- construction -------------------------------------------------------
    def _build(self):
        N, dt = self.horizon, self.dt
        n_surf = n_surface_params(self.kind, self.shape)
        # stage cost l(x_{k+1}, u_k, P) = dt [e(x_{k+1})' W e(x_{k+1}) + lam u_k' u_k], an SX Function
        xs, us = ca.SX.sym("xs", NX), ca.SX.sym("us", NU)
        Ps = ca.SX.sym("P", n_surf + N_COMMON)
        _, _, _, w, _, _, lam = split_params(Ps, n_surf)
        e = task_errors_sx(xs, Ps, self.kind, self.shape, self.robot, self.tool)
        stage = ca.Function("stage", [xs, us, Ps], [dt * (ca.dot(w, e * e) + lam * ca.sumsqr(us))])
        A, B = dynamics_matrices(dt)
        A, B = ca.DM(A), ca.DM(B)

        # SX (inlined, expanded) unless jit: then an MX graph that calls the
        # stage function, so the generated C code holds each stage derivative once.
        Sym = ca.MX if self.jit else ca.SX
        P = Sym.sym("P", n_surf + N_COMMON)
        X = [Sym.sym(f"x{k}", NX) for k in range(N + 1)]
        U = [Sym.sym(f"u{k}", NU) for k in range(N)]
        wv, g, J = [], [], 0
        for k in range(N):
            wv += [X[k], U[k]]
            J = J + stage(X[k + 1], U[k], P)
            g.append(X[k + 1] - (ca.mtimes(A, X[k]) + ca.mtimes(B, U[k])))
        wv.append(X[N])
        W = ca.vertcat(*wv)
        G = ca.vertcat(*g)
        self.n_w, self.n_g = W.numel(), G.numel()
        nlp = {"x": W, "p": P, "f": self.obj_scale * J, "g": G}
        self._J = ca.Function("J", [W, P], [J])
        # KKT helper (scaled problem, CasADi sign convention L = f + lam_g'g + lam_x'w)
        lg = Sym.sym("lg", self.n_g)
        lx = Sym.sym("lx", self.n_w)
        grad_L = ca.gradient(self.obj_scale * J + ca.dot(lg, G), W) + lx
        self._kkt = ca.Function("kkt", [W, P, lg, lx], [grad_L, G])

        opts: Dict[str, Any] = {"expand": not self.jit, "print_time": False}
        if self.jit:
            # A fixed file name, written in a private folder (_in_fresh_dir):
            # the same OCP then generates the same C source, which cc_cache
            # recognises.
            opts.update({"jit": True, "compiler": "shell", "jit_name": "jaxsf_ocp", "jit_temp_suffix": False,
                         "jit_cleanup": False,
                         "jit_options": {"compiler": cc_cache.compiler_command(), "flags": ["-O2"],
                                         "verbose": False, "cleanup": False}})
        extra = dict(self.options or ())
        if self.solver == "fatrop":
            fo = {"tol": self.tol, "max_iter": self.max_iter, "print_level": 0,
                  "acceptable_iter": 10 ** 9}
            if self.warm_duals:
                fo["warm_start_init_point"] = True
            fo.update(extra)
            opts.update({"structure_detection": "auto", "equality": [True] * self.n_g,
                         "fatrop": fo, "debug": False})
        else:
            io = {"tol": self.tol, "max_iter": self.max_iter, "print_level": 0, "sb": "yes",
                  "mu_strategy": "adaptive", "acceptable_iter": 0, "bound_relax_factor": 0.0}
            if self.warm_duals:
                io.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                           "warm_start_mult_bound_push": 1e-9})
            io.update(extra)
            opts["ipopt"] = io
        with _quiet_fd(), _in_fresh_dir():
            self._S = ca.nlpsol("ref_" + self.solver, self.solver, nlp, opts)

        # bounds
        r = self.robot
        lb_stage_x = np.r_[np.full(6, r.q_min), np.full(6, -r.qd_max)]
        ub_stage_x = np.r_[np.full(6, r.q_max), np.full(6, r.qd_max)]
        lbw, ubw = [], []
        for k in range(N + 1):
            if k == 0:
                lbw.append(np.full(NX, np.nan))  # x0 filled at solve time
                ubw.append(np.full(NX, np.nan))
            else:
                lbw.append(lb_stage_x)
                ubw.append(ub_stage_x)
            if k < N:
                lbw.append(np.full(NU, -r.u_max))
                ubw.append(np.full(NU, r.u_max))
        self._lbw, self._ubw = np.concatenate(lbw), np.concatenate(ubw)
        self._ix = np.array([k * (NX + NU) + i for k in range(N + 1) for i in range(NX)]).reshape(N + 1, NX)
        self._iu = np.array([k * (NX + NU) + NX + i for k in range(N) for i in range(NU)]).reshape(N, NU)

    # -- helpers ------------------------------------------------------------
    def pack(self, x_traj, u_traj) -> np.ndarray:
        wv = np.zeros(self.n_w)
        wv[self._ix] = np.asarray(x_traj, dtype=np.float64).reshape(self.horizon + 1, NX)
        wv[self._iu] = np.asarray(u_traj, dtype=np.float64).reshape(self.horizon, NU)
        return wv

    def unpack(self, wv):
        wv = np.asarray(wv, dtype=np.float64).ravel()
        return wv[self._ix], wv[self._iu]

    def bounds(self, x0):
        """The scenario's box (x0 fixed)."""
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[self._ix[0]] = x0
        ubw[self._ix[0]] = x0
        return lbw, ubw

    def solver_bounds(self, x0):
        """Bounds handed to the solver.  FATROP widens every (non-fixed) bound
        b by FATROP_BOUND_RELAX * max(1, |b|) internally and has no option to
        turn that off; the bounds it receives are tightened by the same amount
        so that the box it actually enforces is the scenario's box."""
        lbw, ubw = self.bounds(x0)
        if self.solver == "fatrop" and FATROP_BOUND_RELAX > 0:
            free = lbw < ubw
            lbw = np.where(free, lbw + FATROP_BOUND_RELAX * np.maximum(1.0, np.abs(lbw)), lbw)
            ubw = np.where(free, ubw - FATROP_BOUND_RELAX * np.maximum(1.0, np.abs(ubw)), ubw)
        return lbw, ubw

    def objective(self, x_traj, u_traj, P) -> float:
        """Unscaled objective of a trajectory for the NLP parameters P."""
        return float(self._J(self.pack(x_traj, u_traj), P))

    # -- solve --------------------------------------------------------------
    def solve(self, x0, surf_params, frame=None, task=None, weights=None, lam=None, warm=None,
              P=None) -> Dict[str, Any]:
        """Solve from state x0 (12,).  ``warm``: None (zero input, the state
        rollout of it), a previous solution dict (see :func:`shift_warm`), or a
        tuple (x_traj (N+1, 12), u_traj (N, 6)[, lam_g, lam_x]).  Returns a
        dict, see :func:`solve`."""
        N = self.horizon
        x0 = np.asarray(x0, dtype=np.float64).reshape(NX)
        if P is None:
            P = param_vector(self.kind, surf_params, frame, task, weights, lam)
        lam_g0 = lam_x0 = None
        if warm is None:
            u_traj = np.zeros((N, NU))
            x_traj = rollout(x0, u_traj, self.dt)
        elif isinstance(warm, dict):
            x_traj, u_traj = warm["x"], warm["u"]
            lam_g0, lam_x0 = warm.get("lam_g"), warm.get("lam_x")
        else:
            x_traj, u_traj = warm[0], warm[1]
            lam_g0 = warm[2] if len(warm) > 2 else None
            lam_x0 = warm[3] if len(warm) > 3 else None
        x_traj = np.array(x_traj, dtype=np.float64).reshape(N + 1, NX)
        x_traj[0] = x0
        w0 = self.pack(x_traj, u_traj)
        lbw, ubw = self.bounds(x0)
        slb, sub = self.solver_bounds(x0)
        args = dict(x0=w0, p=P, lbx=slb, ubx=sub, lbg=np.zeros(self.n_g), ubg=np.zeros(self.n_g))
        if lam_g0 is not None:
            args["lam_g0"] = np.asarray(lam_g0, dtype=np.float64).ravel()
        if lam_x0 is not None:
            args["lam_x0"] = np.asarray(lam_x0, dtype=np.float64).ravel()
        t0 = time.perf_counter()
        with _quiet_fd():
            out = self._S(**args)
        wall = time.perf_counter() - t0
        st = self._S.stats()
        wsol = np.asarray(out["x"]).ravel()
        xs, us = self.unpack(wsol)
        lam_g = np.asarray(out["lam_g"]).ravel()
        lam_x = np.asarray(out["lam_x"]).ravel()
        kkt = self._kkt_info(wsol, P, lam_g, lam_x, lbw, ubw)
        t_solver = st.get("t_wall_total", st.get("t_wall_solver", wall))
        return dict(
            u=us, x=xs, obj=float(np.asarray(out["f"]).ravel()[0]) / self.obj_scale,
            status=self._status(st),
            success=bool(st.get("success", False)), iterations=int(st.get("iter_count", -1)),
            solve_time_s=float(t_solver), wall_time_s=wall,
            lam_g=lam_g, lam_x=lam_x, kkt=kkt, solver=self.solver, horizon=N, P=P,
        )

    def _status(self, st) -> str:
        if self.solver == "fatrop":  # integer code; 0 = converged to tol
            return f"{st.get('unified_return_status', '')} (fatrop {st.get('return_status', '?')})"
        return str(st.get("return_status", ""))

    def _kkt_info(self, wsol, P, lam_g, lam_x, lbw, ubw):
        gradL, G = self._kkt(wsol, P, lam_g, lam_x)
        gradL, G = np.asarray(gradL).ravel(), np.asarray(G).ravel()
        # the fixed x0 block is a bound pair lbx = ubx; its multiplier closes its rows
        stat = float(np.max(np.abs(gradL)))
        bviol = np.maximum(np.maximum(lbw - wsol, wsol - ubw), 0.0)
        prim = float(max(np.max(np.abs(G)), np.max(bviol)))
        free = lbw < ubw
        comp = np.where(lam_x > 0, lam_x * (ubw - wsol), -lam_x * (wsol - lbw))
        comp = float(np.max(np.abs(comp[free]))) if np.any(free) else 0.0
        # IPOPT's scaling of the dual/complementarity residuals (s_max = 100)
        s_max = 100.0
        s_d = max(s_max, (np.sum(np.abs(lam_g)) + np.sum(np.abs(lam_x))) / (self.n_g + self.n_w)) / s_max
        return dict(stationarity=stat, primal=prim, complementarity=comp,
                    ipopt_scaled=max(stat / s_d, prim, comp / s_d))


_SOLVER_CACHE: Dict[Any, ReferenceOCP] = {}


def get_solver(kind: str, horizon: int, shape, solver: str = "fatrop", tol: Optional[float] = None,
               max_iter: int = 500, obj_scale: float = OBJ_SCALE, dt: float = 0.01,
               robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig(),
               jit: bool = False, warm_duals: bool = False, options: Optional[dict] = None) -> ReferenceOCP:
    """Cached :class:`ReferenceOCP`; one build per distinct argument set.

    The surface parameters, surface frame, weights, references and lambda are
    NLP parameters, so they are not part of the key.
    """
    shape = tuple(int(s) for s in shape)
    tol = DEFAULT_TOL[solver] if tol is None else float(tol)
    opt_items = tuple(sorted((options or {}).items()))
    key = (kind, int(horizon), shape, solver, tol, int(max_iter), float(obj_scale), float(dt), robot, tool,
           bool(jit), bool(warm_duals), opt_items)
    if key not in _SOLVER_CACHE:
        _SOLVER_CACHE[key] = ReferenceOCP(kind, int(horizon), shape, solver, tol, int(max_iter), float(obj_scale),
                                          float(dt), robot, tool, bool(jit), bool(warm_duals), opt_items or None)
    return _SOLVER_CACHE[key]


def solve(x0, kind: str, surf_params, frame=None, horizon: int = 20, solver: str = "fatrop",
          tol: Optional[float] = None, lam: Optional[float] = None, weights=None, task=None, warm=None,
          max_iter: int = 500, obj_scale: float = OBJ_SCALE, dt: float = 0.01,
          robot: RobotConfig = RobotConfig(), tool: ToolConfig = ToolConfig(), jit: bool = False,
          warm_duals: bool = False, options: Optional[dict] = None) -> Dict[str, Any]:
    """Solve the eq. 19 OCP once with FATROP or IPOPT.

    Args:
      x0: measured state (12,) = (q, qd).
      kind: 'quadratic' | 'rbfn' | 'ground_truth'.
      surf_params: the jaxsf parameter NamedTuple (QuadraticParams, RBFNParams,
        BSpline), jax or numpy arrays.
      frame: SurfaceFrame (or (R, t)); None = identity.
      horizon: N intervals of dt.
      solver: 'fatrop' | 'ipopt'.  tol: solver tolerance on the 1e4-scaled
        problem (default 1e-9 FATROP, 1e-10 IPOPT).
      lam, weights, task: task parameters (TaskConfig/TaskParams, overrides).
      warm: None (zero input), a previous result (``shift_warm``), or
        (x_traj (N+1, 12), u_traj (N, 6)[, lam_g, lam_x]).

    Returns dict with u (N, 6), x (N+1, 12), obj (unscaled), status (str),
    success (bool), iterations (int), solve_time_s (the solver's
    ``t_wall_total``), wall_time_s (measured around the call), lam_g, lam_x
    (multipliers of the scaled problem), kkt (dict: stationarity, primal,
    complementarity, ipopt_scaled; all on the scaled problem), P (the NLP
    parameter vector).
    """
    shape = shape_of(kind, surf_params)
    ocp = get_solver(kind, horizon, shape, solver, tol, max_iter, obj_scale, dt, robot, tool, jit,
                     warm_duals, options)
    return ocp.solve(x0, surf_params, frame, task, weights, lam, warm)


def shift_warm(sol: Dict[str, Any], dt: float = 0.01) -> Dict[str, Any]:
    """Warm start for the next closed-loop step from a solution: inputs shifted
    by one stage with the last input repeated, states shifted with the final
    state propagated under that input; multipliers shifted by one stage
    (last stage's repeated).  Pass as ``warm=`` (the x0 entry is replaced by
    the new measured state)."""
    u = np.asarray(sol["u"])
    x = np.asarray(sol["x"])
    N = u.shape[0]
    A, B = dynamics_matrices(dt)
    u_new = np.vstack([u[1:], u[-1:]])
    x_new = np.vstack([x[1:], (A @ x[-1] + B @ u[-1])[None]])
    out = dict(x=x_new, u=u_new)
    if sol.get("lam_g") is not None:
        lg = np.asarray(sol["lam_g"]).reshape(N, NX)
        out["lam_g"] = np.vstack([lg[1:], lg[-1:]]).ravel()
    if sol.get("lam_x") is not None:
        lx = np.asarray(sol["lam_x"]).ravel()
        lxx = np.stack([lx[k * (NX + NU):k * (NX + NU) + NX] for k in range(N + 1)])
        lxu = np.stack([lx[k * (NX + NU) + NX:(k + 1) * (NX + NU)] for k in range(N)])
        lxx = np.vstack([lxx[1:], lxx[-1:]])
        lxx[0] = 0.0  # x0 is fixed; its multiplier is not meaningful for the next step
        lxu = np.vstack([lxu[1:], lxu[-1:]])
        parts = []
        for k in range(N):
            parts += [lxx[k], lxu[k]]
        parts.append(lxx[N])
        out["lam_x"] = np.concatenate(parts)
    return out


def kkt_residuals(sol: Dict[str, Any], kind: str, surf_params, x0=None, **solver_kw) -> Dict[str, float]:
    """KKT residuals (scaled problem) of any solution dict with x, u, lam_g,
    lam_x, P for the OCP selected by kind/horizon/solver_kw (e.g. to score a
    JAX solution with IPOPT's measure; multipliers must follow CasADi's sign
    convention L = f + lam_g'g + lam_x'w on the 1e4-scaled objective)."""
    shape = shape_of(kind, surf_params)
    N = np.asarray(sol["u"]).shape[0]
    ocp = get_solver(kind, N, shape, **solver_kw)
    wv = ocp.pack(sol["x"], sol["u"])
    x0 = np.asarray(sol["x"])[0] if x0 is None else x0
    lbw, ubw = ocp.bounds(np.asarray(x0, dtype=np.float64))
    return ocp._kkt_info(wv, sol["P"], np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel(),
                         lbw, ubw)


OCPSolution = dict  # the result type of solve(); keys documented there
