"""The independent CasADi reference (jaxsf.reference.casadi_ocp).

* its task errors equal jaxsf.mpc.tasks.task_errors (three models, non-identity
  surface frame) to 1e-12;
* FATROP (tol 1e-9) and IPOPT (tol 1e-10), cost scaled by 1e4, agree in
  objective to 1e-8 relative and both report success;
* the solutions satisfy the box limits and the dynamics to 1e-9.
"""
import numpy as np
import pytest

from tests.refsolvers import require_casadi

ca = require_casadi("fatrop", "ipopt")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from jaxsf.surface import spline as surfaces  # noqa: E402
from jaxsf.mpc import tasks
from jaxsf.config import ExperimentConfig, SurfaceConfig  # noqa: E402
from jaxsf.surface.models import QuadraticParams, RBFNParams  # noqa: E402
from jaxsf.reference import casadi_model, casadi_ocp as ref  # noqa: E402


def _rot(ax, ang):
    c, s = np.cos(ang), np.sin(ang)
    if ax == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if ax == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _frame(identity=False):
    if identity:
        return surfaces.surface_frame(SurfaceConfig())
    R = _rot("z", 0.15) @ _rot("x", 0.08) @ _rot("y", -0.05)
    cfg = SurfaceConfig(frame_rotation=tuple(R.ravel()), frame_translation=(0.03, -0.02, 0.015))
    return surfaces.surface_frame(cfg)


def _quad_fit(spline, frame, x0):
    """Least-squares quadratic fit of the true surface on a 0.2 m patch around
    the task origin of x0 (surface-frame coordinates)."""
    from jaxsf.robot import kinematics
    p = frame.to_surface_point(kinematics.task_position(jnp.asarray(x0[:6])))
    g = np.linspace(-0.1, 0.1, 9)
    X, Y = np.meshgrid(float(p[0]) + g, float(p[1]) + g)
    X, Y = X.ravel(), Y.ravel()
    Z = np.asarray(jax.vmap(lambda a, b: surfaces.bspline_height(spline, a, b))(X, Y))
    F = np.stack([np.ones_like(X), X, Y, X * X, X * Y, Y * Y], axis=1)
    return QuadraticParams(jnp.asarray(np.linalg.lstsq(F, Z, rcond=None)[0]))


def _rbfn(frame, x0):
    from jaxsf.robot import kinematics
    p = np.asarray(frame.to_surface_point(kinematics.task_position(jnp.asarray(x0[:6]))))
    c = p[:2] + np.array([[0.0, 0.0], [0.05, 0.03], [-0.04, 0.06], [0.02, -0.05], [-0.03, -0.02]])
    return RBFNParams(jnp.asarray([0.012, -0.008, 0.01, -0.005, 0.007]), jnp.full(5, 10.0), jnp.asarray(c))


@pytest.fixture(scope="module")
def setup():
    spline = surfaces.make_bspline(0)
    out = {}
    for name, ident in (("identity", True), ("rotated", False)):
        frame = _frame(ident)
        x0, res = tasks.start_state(spline, frame, ExperimentConfig())
        assert float(res) < 1e-9
        x0 = np.asarray(x0)
        out[name] = dict(frame=frame, x0=x0, params={
            "ground_truth": spline, "quadratic": _quad_fit(spline, frame, x0), "rbfn": _rbfn(frame, x0)})
    return out


@pytest.mark.parametrize("kind", ["quadratic", "rbfn", "ground_truth"])
def test_task_errors_match_jax(setup, kind):
    s = setup["rotated"]
    frame, x0, params = s["frame"], s["x0"], s["params"][kind]
    rng = np.random.default_rng(7)
    X = np.concatenate([x0[:6] + 0.05 * rng.standard_normal((50, 6)), 0.5 * rng.uniform(-1, 1, (50, 6))], axis=1)
    tp = tasks.task_params()
    e_jax = np.asarray(jax.vmap(lambda x: tasks.task_errors(x, kind, params, frame, tp))(jnp.asarray(X)))
    e_ref = casadi_model.task_errors_ref(X, kind, params, frame, tp)
    assert e_ref.shape == (50, 5)
    assert np.max(np.abs(e_jax - e_ref)) < 1e-12
    # the errors are not trivially zero (the check is meaningful)
    assert np.max(np.abs(e_ref[:, :4])) > 1e-3


def _check_solution(r, x0, N):
    assert r["success"], r["status"]
    x, u = r["x"], r["u"]
    assert x.shape == (N + 1, 12) and u.shape == (N, 6)
    assert np.array_equal(x[0], x0)
    A, B = casadi_model.dynamics_matrices(0.01)
    assert np.max(np.abs(x[1:] - (x[:-1] @ A.T + u @ B.T))) < 1e-9
    tol = 1e-9
    assert np.all(np.abs(u) <= 1.0 + tol)
    assert np.all(np.abs(x[1:, 6:]) <= 1.0 + tol)
    assert np.all(np.abs(x[1:, :6]) <= 2 * np.pi + tol)
    assert r["kkt"]["primal"] < 1e-9


@pytest.mark.parametrize("kind,N,frame_name", [("ground_truth", 10, "identity"), ("rbfn", 10, "rotated"),
                                               ("ground_truth", 20, "rotated"), ("rbfn", 20, "identity")])
def test_fatrop_ipopt_agree(setup, kind, N, frame_name):
    s = setup[frame_name]
    x0, frame, params = s["x0"], s["frame"], s["params"][kind]
    rf = ref.solve(x0, kind, params, frame, horizon=N, solver="fatrop")
    ri = ref.solve(x0, kind, params, frame, horizon=N, solver="ipopt")
    for r in (rf, ri):
        _check_solution(r, x0, N)
    assert abs(rf["obj"] - ri["obj"]) <= 1e-8 * abs(ri["obj"])
    # the objective the solver reports is the scenario's cost of its trajectory
    ocp = ref.get_solver(kind, N, casadi_model.shape_of(kind, params), "ipopt")
    assert abs(ocp.objective(ri["x"], ri["u"], ri["P"]) - ri["obj"]) < 1e-15
    # start at rest: the acceleration limits are active on the first stages
    assert np.max(np.abs(ri["u"][0])) > 1.0 - 1e-6


def test_warm_start_and_quadratic(setup):
    """A shifted warm start of a closed-loop-like step converges (quadratic model),
    agrees with a cold solve, and the cached solver is reused."""
    s = setup["rotated"]
    x0, frame, params = s["x0"], s["frame"], s["params"]["quadratic"]
    N = 10
    r0 = ref.solve(x0, "quadratic", params, frame, horizon=N)
    _check_solution(r0, x0, N)
    x1 = r0["x"][1]
    cold = ref.solve(x1, "quadratic", params, frame, horizon=N)
    warm = ref.solve(x1, "quadratic", params, frame, horizon=N, warm=ref.shift_warm(r0))
    _check_solution(warm, x1, N)
    assert abs(warm["obj"] - cold["obj"]) <= 1e-8 * abs(cold["obj"])
    assert warm["iterations"] <= cold["iterations"]
    assert ref.get_solver("quadratic", N, (), "fatrop") is ref.get_solver("quadratic", N, (), "fatrop")
    # well-conditioned variant: the inputs themselves agree across solvers
    rf = ref.solve(x1, "quadratic", params, frame, horizon=N, lam=1e-4)
    ri = ref.solve(x1, "quadratic", params, frame, horizon=N, lam=1e-4, solver="ipopt")
    assert np.max(np.abs(rf["u"][0] - ri["u"][0])) < 1e-5


def test_compiled_fatrop_equals_the_virtual_machine_and_is_cached(setup, tmp_path, monkeypatch):
    """FATROP with its functions compiled (``jit``) solves the OCP the virtual
    machine does (objective to 1e-8 relative, inputs to 1e-6), and a second
    build of the same OCP takes its object from the compiler cache
    (jaxsf.reference.cc_cache) instead of compiling again."""
    monkeypatch.setenv("JAXSF_CC_CACHE", str(tmp_path / "cc"))
    monkeypatch.setenv("JAXSF_CC_CACHE_LOG", str(tmp_path / "log"))
    s = setup["rotated"]
    x0, frame, params = s["x0"], s["frame"], s["params"]["quadratic"]
    N = 2
    vm = ref.ReferenceOCP("quadratic", N, ())
    first = ref.ReferenceOCP("quadratic", N, (), jit=True)
    again = ref.ReferenceOCP("quadratic", N, (), jit=True)
    log = (tmp_path / "log").read_text().split("\n")
    assert [line.split()[0] for line in log if line] == ["miss", "hit"], log
    r_vm = vm.solve(x0, params, frame)
    for ocp in (first, again):
        r = ocp.solve(x0, params, frame)
        _check_solution(r, x0, N)
        assert abs(r["obj"] - r_vm["obj"]) <= 1e-8 * abs(r_vm["obj"])
        assert np.max(np.abs(r["u"] - r_vm["u"])) <= 1e-6
