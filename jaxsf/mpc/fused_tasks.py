"""The task errors and their derivatives over a horizon, as one fused GPU kernel (Pallas/Triton).

Why a kernel
------------
:func:`jaxsf.mpc.ocp.stage_derivatives` maps
:func:`jaxsf.mpc.tasks.task_derivatives` over the stages.  XLA:GPU splits
that into some sixty small kernels (every sum over a 3-vector or a joint
axis, every gather of a sorted index pair, ends one), and a GPU pays a few
microseconds per kernel whatever its size.  The stages are independent, so
here a Triton program takes a block of stages, one stage per lane, and
writes out every quantity as a scalar per stage: the joint axes, the point
and direction derivatives of :mod:`jaxsf.robot.kinematics`, the surface jet
and the chain rule of ``task_derivatives`` are straight-line elementwise
code on (block,) vectors, with nothing to reduce across lanes.  Under
``vmap`` the batch joins the stage blocks in the kernel's grid, so the
derivatives of a whole batch are one launch.

The arithmetic is that of ``task_derivatives`` (same formulas, written per
component), so the results agree with it to rounding; the surface jets
(:func:`jaxsf.surface.models.height_jet`, nested AD there) are written out
in closed form per model.  Only the upper triangle of the symmetric Hessian
blocks is computed and mirrored.

Off a GPU the kernel runs in Pallas' interpreter (plain JAX ops), which is
how the CPU tests check it against ``task_derivatives``.

The solver does not call it.  On the sweep's batch the errors alone
(``outputs="e"``) take a third of XLA's time, but the whole derivatives
are one straight-line Triton program of about 5,700 operations, and the
compilation of the three or four such calls in each of the sweep's
programs more than doubles a cold GPU sweep (docs/benchmarks.md;
``python -m sims.profile_gpu tasks`` measures the kernel against XLA).
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from jaxsf.config import RobotConfig, ToolConfig
from jaxsf.surface import models

N_JOINTS = 6
N_TASKS = 5
BLOCK = 32  # stages per Triton program (a power of two)


# --------------------------------------------------------------------------
# Per-component algebra on (block,) vectors: a 3-vector is a tuple of three
# --------------------------------------------------------------------------

def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _axpy(s, a, b):
    """s a + b, s a scalar (vector)."""
    return tuple(s * ai + bi for ai, bi in zip(a, b))


def _rt_mul(Rf, v):
    """Rf^T v for Rf a 3 x 3 of scalars (rows), v a 3-vector."""
    return tuple(Rf[0][m] * v[0] + Rf[1][m] * v[1] + Rf[2][m] * v[2] for m in range(3))


def _sorted(*idx):
    return tuple(sorted(idx))


# --------------------------------------------------------------------------
# Surface jets: s, g (2), H (2, 2), T (2, 2, 2) as tuples of vectors
# --------------------------------------------------------------------------

def _jet_quadratic(th, x, y):
    t0, t1, t2, t3, t4, t5 = th
    s = t0 + t1 * x + t2 * y + t3 * x * x + t4 * x * y + t5 * y * y
    g = (t1 + 2.0 * t3 * x + t4 * y, t2 + t4 * x + 2.0 * t5 * y)
    z = jnp.zeros_like(x)
    H = ((2.0 * t3 + z, t4 + z), (t4 + z, 2.0 * t5 + z))
    T = (((z, z), (z, z)), ((z, z), (z, z)))
    return s, g, H, T


def _jet_rbfn(a, eps, cx, cy, x, y):
    """Sum of a_i exp(-k_i r_i^2), k_i = eps_i^2, and its derivatives."""
    s = g0 = g1 = h00 = h01 = h11 = t000 = t001 = t011 = t111 = 0.0
    for ai, ei, cxi, cyi in zip(a, eps, cx, cy):
        k = ei * ei
        dx, dy = x - cxi, y - cyi
        phi = ai * jnp.exp(-k * (dx * dx + dy * dy))
        ux, uy = -2.0 * k * dx, -2.0 * k * dy  # d log phi / dx, dy
        s = s + phi
        g0, g1 = g0 + ux * phi, g1 + uy * phi
        h00 = h00 + (ux * ux - 2.0 * k) * phi
        h01 = h01 + ux * uy * phi
        h11 = h11 + (uy * uy - 2.0 * k) * phi
        t000 = t000 + (ux * ux - 6.0 * k) * ux * phi
        t001 = t001 + (ux * ux - 2.0 * k) * uy * phi
        t011 = t011 + (uy * uy - 2.0 * k) * ux * phi
        t111 = t111 + (uy * uy - 6.0 * k) * uy * phi
    return s, (g0, g1), ((h00, h01), (h01, h11)), (((t000, t001), (t001, t011)), ((t001, t011), (t011, t111)))


def _basis(t):
    """The centred cubic B-spline and its first three derivatives at t
    (:func:`jaxsf.surface.spline.cubic_bspline_basis`)."""
    at = jnp.abs(t)
    sg = jnp.sign(t)
    inner = at < 1.0
    outer = at < 2.0
    u = 2.0 - jnp.minimum(at, 2.0)
    b0 = jnp.where(inner, 2.0 / 3.0 - t * t + 0.5 * at * at * at, jnp.where(outer, u * u * u / 6.0, 0.0))
    b1 = jnp.where(inner, -2.0 * t + 1.5 * t * at, jnp.where(outer, -0.5 * u * u * sg, 0.0))
    b2 = jnp.where(inner, -2.0 + 3.0 * at, jnp.where(outer, u, 0.0))
    b3 = jnp.where(inner, 3.0 * sg, jnp.where(outer, -sg, 0.0))
    return b0, b1, b2, b3


def _jet_bspline(coef_cols, h, x0, y0, x, y):
    """The bicubic B-spline's jet; ``coef_cols[j]`` is column j of the
    coefficients, (nxp,) padded with zeros; x, y (block,)."""
    nxp = coef_cols[0].shape[0]
    i = jax.lax.broadcasted_iota(jnp.int32, (x.shape[0], nxp), 1).astype(x.dtype)
    bx = _basis((x[:, None] - x0 - h * i) / h)
    cy = [0.0] * 4  # cy[b][:, i] = sum_j C[i, j] B^(b)_j(y): (block, nxp)
    for j, col in enumerate(coef_cols):
        by = _basis((y - y0 - h * j) / h)
        cy = [c + by[b][:, None] * col[None, :] for b, c in enumerate(cy)]

    def d(a_, b_):  # d^(a+b) s / dx^a dy^b
        return jnp.sum(bx[a_] * cy[b_], axis=1) / h ** (a_ + b_)

    d11, d21, d12 = d(1, 1), d(2, 1), d(1, 2)
    return (d(0, 0), (d(1, 0), d(0, 1)), ((d(2, 0), d11), (d11, d(0, 2))),
            (((d(3, 0), d21), (d21, d12)), ((d21, d12), (d12, d(0, 3)))))


# --------------------------------------------------------------------------
# The stage computation
# --------------------------------------------------------------------------

def _joint_axes(q, robot: RobotConfig, tool: ToolConfig):
    """World joint axes z_j, points o_j (j = 0..5) and the task pose (R, p)
    (:func:`jaxsf.robot.kinematics.joint_axes`), per component."""
    one = jnp.ones_like(q[0])
    zero = jnp.zeros_like(q[0])
    R = ((one, zero, zero), (zero, one, zero), (zero, zero, one))
    p = (zero, zero, zero)
    z, o = [], []
    for i in range(N_JOINTS):
        z.append((R[0][2], R[1][2], R[2][2]))
        o.append(p)
        ct, st = jnp.cos(q[i]), jnp.sin(q[i])
        ca, sa = math.cos(robot.alpha[i]), math.sin(robot.alpha[i])
        A = ((ct, -st * ca, st * sa), (st, ct * ca, -ct * sa), (zero, sa * one, ca * one))
        t = (robot.a[i] * ct, robot.a[i] * st, robot.d[i] * one)
        p = tuple(R[r][0] * t[0] + R[r][1] * t[1] + R[r][2] * t[2] + p[r] for r in range(3))
        R = tuple(tuple(R[r][0] * A[0][c] + R[r][1] * A[1][c] + R[r][2] * A[2][c] for c in range(3))
                  for r in range(3))
    p = tuple(p[r] + tool.task_offset * R[r][2] for r in range(3))
    return z, o, R, p


def _stage(x, wm, prm, jet, robot, tool, curvature: bool):
    """e (5), de/dq (5 x 6), de_5/dqd (6) and, with ``curvature``, the
    upper triangle of Hqq and C (dicts keyed by (i, j)) of
    :func:`jaxsf.mpc.tasks.task_derivatives`, one stage per lane."""
    q, qd = x[:6], x[6:]
    Rf, tf = prm["Rf"], prm["t"]
    z_w, o_w, Rw, pw = _joint_axes(q, robot, tool)
    z = [_rt_mul(Rf, zj) for zj in z_w]
    w = [_rt_mul(Rf, tuple(pw[m] - oj[m] for m in range(3))) for oj in o_w]
    p = _rt_mul(Rf, tuple(pw[m] - tf[m] for m in range(3)))
    ry = _rt_mul(Rf, (Rw[0][1], Rw[1][1], Rw[2][1]))
    rz = _rt_mul(Rf, (Rw[0][2], Rw[1][2], Rw[2][2]))
    J6 = range(N_JOINTS)
    Jp = [_cross(z[j], w[j]) for j in J6]
    L2 = {(a, b): _cross(z[a], Jp[b]) for a in J6 for b in J6 if a <= b}  # sorted pairs: D2p
    Jry = [_cross(z[j], ry) for j in J6]
    Jrz = [_cross(z[j], rz) for j in J6]
    v = tuple(sum(qd[j] * Jp[j][m] for j in J6) for m in range(3))
    Jv = [tuple(sum(qd[j] * L2[_sorted(i, j)][m] for j in J6) for m in range(3)) for i in J6]

    s, g, Hs, Ts = jet(p[0], p[1])
    rho = jnp.sqrt(1.0 + (g[0] * g[0] + g[1] * g[1]))
    n = (g[0] / rho, g[1] / rho, -1.0 / rho)
    r3 = rho * rho * rho
    dn_dg = [[(1.0 if m == k else 0.0) / rho - g[m] * g[k] / r3 for k in range(2)] for m in range(2)]
    dn_dg.append([g[0] / r3, g[1] / r3])
    Dn = [[dn_dg[m][0] * Hs[0][l] + dn_dg[m][1] * Hs[1][l] for l in range(2)] for m in range(3)]

    e = [s - p[2], _dot(n, rz) - 1.0, ry[0], p[0] - prm["x_ref"], _dot(ry, v) - prm["v_ref"]]
    dn = [tuple(Jp[j][0] * Dn[m][0] + Jp[j][1] * Dn[m][1] for m in range(3)) for j in J6]
    de_dq = [[Jp[j][0] * g[0] + Jp[j][1] * g[1] - Jp[j][2] for j in J6],
             [_dot(dn[j], rz) + _dot(Jrz[j], n) for j in J6],
             [Jry[j][0] for j in J6],
             [Jp[j][0] for j in J6],
             [_dot(Jry[j], v) + _dot(Jv[j], ry) for j in J6]]
    de5_dqd = [_dot(Jp[j], ry) for j in J6]
    if not curvature:
        return e, de_dq, de5_dqd, None, None

    we = [wm[i] * e[i] for i in range(N_TASKS)]
    r2 = (rz[0], rz[1])
    a = g[0] * r2[0] + g[1] * r2[1] - rz[2]
    r5 = r3 * rho * rho
    h_g = [r2[m] / rho - a * g[m] / r3 for m in range(2)]
    h_gg = [[-(r2[m] * g[l] + r2[l] * g[m]) / r3 - (a / r3 if m == l else 0.0) + 3.0 * a * g[m] * g[l] / r5
             for l in range(2)] for m in range(2)]
    HsG = [[Hs[m][0] * h_gg[0][l] + Hs[m][1] * h_gg[1][l] for l in range(2)] for m in range(2)]
    Hn = [[HsG[m][0] * Hs[0][l] + HsG[m][1] * Hs[1][l] + h_g[0] * Ts[0][m][l] + h_g[1] * Ts[1][m][l]
           for l in range(2)] for m in range(2)]
    Hxy = [[we[0] * Hs[m][l] + we[1] * Hn[m][l] for l in range(2)] for m in range(2)]
    gn = [Dn[0][l] * rz[0] + Dn[1][l] * rz[1] + Dn[2][l] * rz[2] for l in range(2)]
    gp = (we[0] * g[0] + we[1] * gn[0] + we[3], we[0] * g[1] + we[1] * gn[1], -we[0])
    gry = (we[4] * v[0] + we[2], we[4] * v[1], we[4] * v[2])
    grz = tuple(we[1] * nm for nm in n)
    gv = tuple(we[4] * rm for rm in ry)
    gz = [_cross(gv, z[a_]) for a_ in J6]
    M = {}  # M[a, b, c] = (gv x z_a) . L2[b, c], sorted triples

    def m3(i, j, k):
        key = _sorted(i, j, k)
        if key not in M:
            M[key] = _dot(gz[key[0]], L2[key[1:]])
        return M[key]

    JxyH = [[Jp[j][0] * Hxy[0][l] + Jp[j][1] * Hxy[1][l] for l in range(2)] for j in J6]
    Hqq = {}
    for i in J6:
        for k in J6:
            if i > k:
                continue
            ik = (i, k)
            Hqq[ik] = (_dot(L2[ik], gp) + _dot(_cross(z[i], Jry[k]), gry) + _dot(_cross(z[i], Jrz[k]), grz)
                       + sum(m3(i, j, k) * qd[j] for j in J6)
                       + (JxyH[i][0] * Jp[k][0] + JxyH[i][1] * Jp[k][1])
                       + we[1] * (_dot(dn[i], Jrz[k]) + _dot(dn[k], Jrz[i]))
                       + we[4] * (_dot(Jry[i], Jv[k]) + _dot(Jry[k], Jv[i])))
    C = {(i, j): we[4] * (_dot(Jry[i], Jp[j]) + _dot(L2[_sorted(i, j)], ry)) for i in J6 for j in J6}
    return e, de_dq, de5_dqd, Hqq, C


# --------------------------------------------------------------------------
# Surface parameters as kernel inputs
# --------------------------------------------------------------------------

def _surface_inputs(kind: str, surf):
    """(scalars (k,), coefficient matrix or None, static layout) of a surface
    model: the kernel reads the scalars by static index."""
    if kind == models.MIXED:
        parts, coef, lay = [jnp.asarray(surf.kind, jnp.float64).reshape(1)], None, {}
        off = 1
        for k in models.KINDS:
            v, c, l_ = _surface_inputs(k, getattr(surf, k))
            parts.append(v)
            coef = c if c is not None else coef
            lay[k] = (off, l_)
            off += v.shape[0]
        return jnp.concatenate(parts), coef, ("mixed", tuple(lay.items()))
    if kind == "quadratic":
        return surf.theta, None, ("quadratic",)
    if kind == "rbfn":
        n = surf.a.shape[0]
        return jnp.concatenate([surf.a, surf.eps, surf.c[:, 0], surf.c[:, 1]]), None, ("rbfn", n)
    nx, ny = surf.coef.shape
    return jnp.stack([surf.h, surf.x0, surf.y0]), surf.coef, ("ground_truth", nx, ny)


def _jet_fn(layout, sc, cols, off: int = 0):
    """The jet (x, y) -> (s, g, H, T) of the surface that ``layout`` describes,
    reading scalars ``sc(i)`` from offset ``off`` and coefficient columns ``cols``."""
    kind = layout[0]
    if kind == "quadratic":
        th = [sc(off + i) for i in range(6)]
        return lambda x, y: _jet_quadratic(th, x, y)
    if kind == "rbfn":
        n = layout[1]
        a, eps, cx, cy = ([sc(off + b * n + i) for i in range(n)] for b in range(4))
        return lambda x, y: _jet_rbfn(a, eps, cx, cy, x, y)
    if kind == "ground_truth":
        h, x0, y0 = sc(off), sc(off + 1), sc(off + 2)
        return lambda x, y: _jet_bspline(cols(), h, x0, y0, x, y)
    fns = [(_jet_fn(l_, sc, cols, off + o), models.KINDS.index(k)) for k, (o, l_) in layout[1]]
    idx = sc(off)

    def mixed(x, y):
        # As vmap of lax.switch: every kind evaluated, the run's selected.
        out = fns[0][0](x, y)
        for fn, i in fns[1:]:
            out = jax.tree.map(lambda a_, b_: jnp.where(idx == i, b_, a_), out, fn(x, y))
        return out

    return mixed


# --------------------------------------------------------------------------
# The kernel and its wrapper
# --------------------------------------------------------------------------

_FRAME = 19  # scalars before the surface's: Rf (9), t (3), weights (5), x_ref, v_ref


def _kernel(*refs, n: int, block: int, layout, nx: int, robot, tool, curvature: bool, has_coef: bool):
    if has_coef:
        X_ref, m_ref, P_ref, C_ref = refs[:4]
        outs = refs[4:]
    else:
        X_ref, m_ref, P_ref = refs[:3]
        C_ref, outs = None, refs[3:]
    rows = pl.program_id(0) * block + jax.lax.broadcasted_iota(jnp.int32, (block,), 0)
    live = rows < n
    rs = pl.ds(pl.program_id(0) * block, block)
    from jax.experimental.pallas import triton as pltriton

    def load(ref, *idx):
        return pltriton.load(ref.at[(rs,) + tuple(jnp.int32(i) for i in idx)], mask=live, other=0.0)

    def store(ref, val, *idx):
        val = jnp.broadcast_to(jnp.asarray(val, X_ref.dtype), (block,))
        pltriton.store(ref.at[(rs,) + tuple(jnp.int32(i) for i in idx)], val, mask=live)

    def sc(i):
        return P_ref[i]

    def cols():
        nxp = pl.next_power_of_2(nx)
        ii = jax.lax.broadcasted_iota(jnp.int32, (nxp,), 0)
        return [pltriton.load(C_ref.at[pl.ds(jnp.int32(0), nxp), jnp.int32(j)], mask=ii < nx, other=0.0)
                for j in range(C_ref.shape[1])]

    x = [load(X_ref, i) for i in range(12)]
    mk = pltriton.load(m_ref.at[rs], mask=live, other=0.0)
    prm = {"Rf": [[sc(3 * r + c) for c in range(3)] for r in range(3)], "t": [sc(9 + i) for i in range(3)],
           "x_ref": sc(17), "v_ref": sc(18)}
    wm = [mk * sc(12 + i) for i in range(N_TASKS)]
    e, de_dq, de5_dqd, Hqq, C = _stage(x, wm, prm, _jet_fn(layout, sc, cols, _FRAME), robot, tool, curvature)
    E_ref = outs[0]
    for i in range(N_TASKS):
        store(E_ref, e[i], i)
    if len(outs) == 1:
        return
    J_ref = outs[1]
    for i in range(N_TASKS):
        for j in range(12):
            val = de_dq[i][j] if j < 6 else (de5_dqd[j - 6] if i == 4 else 0.0)
            store(J_ref, val, i, j)
    if not curvature:
        return
    S_ref = outs[2]
    for i in range(12):
        for j in range(12):
            if i < 6 and j < 6:
                val = Hqq[(min(i, j), max(i, j))]
            elif i < 6:
                val = C[(i, j - 6)]
            elif j < 6:
                val = C[(j, i - 6)]
            else:
                val = 0.0
            store(S_ref, val, i, j)


def _on_gpu() -> bool:
    return jax.default_backend() == "gpu"


@functools.partial(jax.jit, static_argnames=("kind", "robot", "tool", "outputs", "block", "num_warps",
                                             "interpret"))
def stage_derivatives_fused(kind: str, surf, frame, task, mask, X, robot: RobotConfig, tool: ToolConfig,
                            outputs: str = "ejs", block: int = BLOCK, num_warps: int = 1, interpret=None):
    """:func:`jaxsf.mpc.ocp.stage_derivatives` (the same quantities, to
    rounding) by one Pallas kernel.

    Args: the model ``kind`` (static) and its parameters ``surf``; the
    :class:`jaxsf.surface.spline.SurfaceFrame`; :class:`jaxsf.mpc.tasks.TaskParams`;
    the stage mask (N,); states X (N, 12).  ``outputs`` (static): "e" for
    the errors E (N, 5) alone, "ej" for (E, J (N, 5, 12)), "ejs" for
    (E, J, S (N, 12, 12)) with S the residual curvature of
    ``stage_derivatives``.  ``block`` (static): stages per program (a power
    of two); ``num_warps``: Triton warps per program (speed only);
    ``interpret``: Pallas' interpreter (None: off a GPU).  Unbatched; under
    ``vmap`` the batch joins the grid.
    """
    if outputs not in ("e", "ej", "ejs"):
        raise ValueError(f"outputs must be 'e', 'ej' or 'ejs', got {outputs!r}")
    if block < 1 or block & (block - 1):
        raise ValueError(f"block must be a power of two, got {block}")
    if interpret is None:
        interpret = not _on_gpu()
    N = X.shape[0]
    f64 = X.dtype
    vec, coef, layout = _surface_inputs(kind, surf)
    P = jnp.concatenate([frame.R.reshape(9), frame.t, task.weights, task.x_ref.reshape(1),
                         task.v_ref.reshape(1), vec]).astype(f64)
    shapes = [(N, N_TASKS), (N, N_TASKS, 12), (N, 12, 12)][:len(outputs)]
    params = {}
    if not interpret:
        from jax.experimental.pallas import triton as pltriton

        params = {"compiler_params": pltriton.CompilerParams(num_warps=num_warps, num_stages=1)}
    args = (X, mask.astype(f64), P) + ((coef,) if coef is not None else ())
    kern = functools.partial(_kernel, n=N, block=block, layout=layout, nx=0 if coef is None else coef.shape[0],
                             robot=robot, tool=tool, curvature=outputs == "ejs", has_coef=coef is not None)
    out = pl.pallas_call(kern, out_shape=tuple(jax.ShapeDtypeStruct(s, f64) for s in shapes),
                         grid=(pl.cdiv(N, block),), interpret=interpret, name="jaxsf_tasks", **params)(*args)
    return out[0] if outputs == "e" else tuple(out)
