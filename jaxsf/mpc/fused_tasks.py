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
and the chain rule of ``task_derivatives`` are elementwise code on (block,)
vectors, with nothing to reduce across lanes.  Under ``vmap`` the batch
joins the stage blocks in the kernel's grid, so the derivatives of a whole
batch are one launch.

A program's size is what its compilation costs, once per call site in
every compiled program of a sweep, so the per-joint work is bounded loops:
over the six DH links, the six joints, the 36 joint pairs (and the joint
of the third derivative inside), the RBF network's Gaussians and the
spline's coefficient columns.  What a later loop reads of an earlier one
(per joint: the axes, dp/dq_j, dr/dq_j, dn/dq_j, dv/dq_j, ...) goes through
a scratch output, one column per scalar.  Unrolled, the whole derivatives
of the mixed model are about 5,000 floating-point operations in one
straight-line program; with the loops about 760.

The arithmetic is that of ``task_derivatives`` (same formulas, written per
component), so the results agree with it to rounding; the surface jets
(:func:`jaxsf.surface.models.height_jet`, nested AD there) are written out
in closed form per model.  Every term of the symmetric Hessian block is
written in the sorted joint pair, so it is symmetric to the bit.

Off a GPU the kernel runs in Pallas' interpreter (plain JAX ops), which is
how the CPU tests check it against ``task_derivatives``.

The solver calls it under ``MPCConfig.kkt_solver="fused"``
(:func:`jaxsf.mpc.barrier.derivatives` and :func:`jaxsf.mpc.barrier.errors`);
``python -m sims.profile_gpu tasks`` measures it against XLA (compilation
and run time), docs/benchmarks.md has the figures.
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
BLOCK = 16  # stages per Triton program (a power of two)


# Per-component algebra on (block,) vectors: a 3-vector is a tuple of three.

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


# Surface jets: s, g (2), H (2, 2), T (2, 2, 2) as tuples of vectors.

def _jet_quadratic(th, x, y):
    t0, t1, t2, t3, t4, t5 = th
    s = t0 + t1 * x + t2 * y + t3 * x * x + t4 * x * y + t5 * y * y
    g = (t1 + 2.0 * t3 * x + t4 * y, t2 + t4 * x + 2.0 * t5 * y)
    z = jnp.zeros_like(x)
    H = ((2.0 * t3 + z, t4 + z), (t4 + z, 2.0 * t5 + z))
    T = (((z, z), (z, z)), ((z, z), (z, z)))
    return s, g, H, T


def _jet_rbfn(gauss, n: int, x, y):
    """Sum of a_i exp(-k_i r_i^2), k_i = eps_i^2, and its derivatives; one
    bounded loop over the n Gaussians, ``gauss(i)`` giving (a_i, eps_i,
    cx_i, cy_i) of a traced i."""
    def one(i, acc):
        s, g0, g1, h00, h01, h11, t000, t001, t011, t111 = acc
        ai, ei, cxi, cyi = gauss(i)
        k = ei * ei
        dx, dy = x - cxi, y - cyi
        phi = ai * jnp.exp(-k * (dx * dx + dy * dy))
        ux, uy = -2.0 * k * dx, -2.0 * k * dy  # d log phi / dx, dy
        return (s + phi, g0 + ux * phi, g1 + uy * phi, h00 + (ux * ux - 2.0 * k) * phi, h01 + ux * uy * phi,
                h11 + (uy * uy - 2.0 * k) * phi, t000 + (ux * ux - 6.0 * k) * ux * phi,
                t001 + (ux * ux - 2.0 * k) * uy * phi, t011 + (uy * uy - 2.0 * k) * ux * phi,
                t111 + (uy * uy - 6.0 * k) * uy * phi)

    s, g0, g1, h00, h01, h11, t000, t001, t011, t111 = jax.lax.fori_loop(
        0, n, one, tuple(jnp.zeros_like(x) for _ in range(10)))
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


def _jet_bspline(col, ny: int, nxp: int, h, x0, y0, x, y):
    """The bicubic B-spline's jet; ``col(j)`` loads column j (traced) of the
    coefficients, (nxp,) padded with zeros; x, y (block,).  One bounded loop
    over the ny columns."""
    i = jax.lax.broadcasted_iota(jnp.int32, (x.shape[0], nxp), 1).astype(x.dtype)
    bx = _basis((x[:, None] - x0 - h * i) / h)

    def column(j, cy):  # cy[b][:, i] = sum_j C[i, j] B^(b)_j(y): (block, nxp)
        by = _basis((y - y0 - h * j.astype(x.dtype)) / h)
        c = col(j)
        return tuple(cy[b] + by[b][:, None] * c[None, :] for b in range(4))

    cy = jax.lax.fori_loop(0, ny, column, tuple(jnp.zeros((x.shape[0], nxp), x.dtype) for _ in range(4)))

    def d(a_, b_):  # d^(a+b) s / dx^a dy^b
        return jnp.sum(bx[a_] * cy[b_], axis=1) / h ** (a_ + b_)

    d11, d21, d12 = d(1, 1), d(2, 1), d(1, 2)
    return (d(0, 0), (d(1, 0), d(0, 1)), ((d(2, 0), d11), (d11, d(0, 2))),
            (((d(3, 0), d21), (d21, d12)), ((d21, d12), (d12, d(0, 3)))))


# --------------------------------------------------------------------------
# The stage computation: bounded loops over links, joints and joint pairs,
# whose per-joint results go through a scratch output (one column per
# scalar), so that the program stays small whatever it unrolls
# --------------------------------------------------------------------------

# Per-joint scratch columns: the world joint axis z_j and point o_j, then in
# the surface frame z_j, dp/dq_j, dr_y/dq_j, dr_z/dq_j, dn/dq_j, dv/dq_j, and
# for the curvature Jxy_j Hxy and gv x z_j.
_ZW, _OW, _Z, _JP, _JRY, _JRZ, _DN, _JV, _JXYH, _GZ = 0, 3, 6, 9, 12, 15, 18, 21, 24, 26
_PER_JOINT = 29


def _kinematics(io, prm):
    """The task pose (R, p) in the world and, per joint (stored), z_j, o_j
    (:func:`jaxsf.robot.kinematics.joint_axes`), by a bounded loop over the
    six DH links; then per joint, in the surface frame, z_j, dp/dq_j,
    dr_y/dq_j, dr_z/dq_j (stored) and v = sum_j qd_j dp/dq_j.  Returns
    (p, r_y, r_z, v) in the surface frame."""
    zero = jnp.zeros((io.block,), io.refs["X"].dtype)
    one = zero + 1.0

    def link(i, c):
        R, p = c
        io.set_w(i, _ZW, (R[0][2], R[1][2], R[2][2]))
        io.set_w(i, _OW, p)
        a, d, ca, sa = (prm["dh"](i, k) for k in range(4))
        ct, st = jnp.cos(io.load("X", i)), jnp.sin(io.load("X", i))
        A = ((ct, -st * ca, st * sa), (st, ct * ca, -ct * sa), (zero, sa * one, ca * one))
        t = (a * ct, a * st, d * one)
        p = tuple(R[r][0] * t[0] + R[r][1] * t[1] + R[r][2] * t[2] + p[r] for r in range(3))
        R = tuple(tuple(R[r][0] * A[0][c_] + R[r][1] * A[1][c_] + R[r][2] * A[2][c_] for c_ in range(3))
                  for r in range(3))
        return R, p

    eye = ((one, zero, zero), (zero, one, zero), (zero, zero, one))
    Rw, pw = jax.lax.fori_loop(0, N_JOINTS, link, (eye, (zero, zero, zero)))
    pw = tuple(pw[r] + prm["task_offset"] * Rw[r][2] for r in range(3))
    Rf, tf = prm["Rf"], prm["t"]
    p = _rt_mul(Rf, tuple(pw[m] - tf[m] for m in range(3)))
    ry = _rt_mul(Rf, (Rw[0][1], Rw[1][1], Rw[2][1]))
    rz = _rt_mul(Rf, (Rw[0][2], Rw[1][2], Rw[2][2]))
    io.barrier()

    def joint(j, v):
        ow = io.w(j, _OW)
        z = _rt_mul(Rf, io.w(j, _ZW))
        Jp = _cross(z, _rt_mul(Rf, tuple(pw[m] - ow[m] for m in range(3))))
        io.set_w(j, _Z, z)
        io.set_w(j, _JP, Jp)
        io.set_w(j, _JRY, _cross(z, ry))
        io.set_w(j, _JRZ, _cross(z, rz))
        return _axpy(io.qd(j), Jp, v)

    v = jax.lax.fori_loop(0, N_JOINTS, joint, (zero, zero, zero))
    io.barrier()
    return p, ry, rz, v


def _errors(io, prm, jet):
    """e (5) of one stage per lane and the quantities the derivatives reuse (dict)."""
    p, ry, rz, v = _kinematics(io, prm)
    s, g, Hs, Ts = jet(p[0], p[1])
    rho = jnp.sqrt(1.0 + (g[0] * g[0] + g[1] * g[1]))
    n = (g[0] / rho, g[1] / rho, -1.0 / rho)
    e = [s - p[2], _dot(n, rz) - 1.0, ry[0], p[0] - prm["x_ref"], _dot(ry, v) - prm["v_ref"]]
    return e, dict(ry=ry, rz=rz, v=v, g=g, Hs=Hs, Ts=Ts, rho=rho, n=n)


def _curvature_terms(e, wm, k):
    """dn/dp_xy (3 x 2) and, with weights ``wm`` (None: not needed), the
    first- and second-order coefficients of phi(y) in
    :func:`jaxsf.mpc.tasks.task_derivatives` (we = wm e): Hxy (2 x 2) and
    the 3-vectors gp, gry, grz, gv."""
    g, Hs, Ts, rho, n, rz, ry, v = (k[key] for key in ("g", "Hs", "Ts", "rho", "n", "rz", "ry", "v"))
    r3 = rho * rho * rho
    dn_dg = [[(1.0 if m == l else 0.0) / rho - g[m] * g[l] / r3 for l in range(2)] for m in range(2)]
    dn_dg.append([g[0] / r3, g[1] / r3])
    Dn = [[dn_dg[m][0] * Hs[0][l] + dn_dg[m][1] * Hs[1][l] for l in range(2)] for m in range(3)]
    out = dict(Dn=Dn)
    if wm is None:
        return out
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
    gn = [Dn[0][l] * rz[0] + Dn[1][l] * rz[1] + Dn[2][l] * rz[2] for l in range(2)]
    out.update(we=we, Hxy=[[we[0] * Hs[m][l] + we[1] * Hn[m][l] for l in range(2)] for m in range(2)],
               gp=(we[0] * g[0] + we[1] * gn[0] + we[3], we[0] * g[1] + we[1] * gn[1], -we[0]),
               gry=(we[4] * v[0] + we[2], we[4] * v[1], we[4] * v[2]),
               grz=tuple(we[1] * nm for nm in n), gv=tuple(we[4] * rm for rm in ry))
    return out


def _joint_loop(io, k, c, curvature: bool):
    """Per joint i (a bounded loop): dv/dq_i (a loop over j), dn/dq_i, the
    columns i and 6 + i of de/dx (stored), and the scratch the pair loop reads."""
    ry, rz, n, v, g = k["ry"], k["rz"], k["n"], k["v"], k["g"]
    Dn = c["Dn"]

    def joint(i, carry):
        Jpi, Jryi, Jrzi = io.w(i, _JP), io.w(i, _JRY), io.w(i, _JRZ)
        if curvature:
            io.set_w(i, _GZ, _cross(c["gv"], io.w(i, _Z)))

        def jv(j, acc):  # sum_j qd_j d^2 p / dq_i dq_j, the pair sorted
            L = _cross(io.w(jnp.minimum(i, j), _Z), io.w(jnp.maximum(i, j), _JP))
            return _axpy(io.qd(j), L, acc)

        Jvi = jax.lax.fori_loop(0, N_JOINTS, jv, tuple(jnp.zeros_like(ry[0]) for _ in range(3)))
        dni = tuple(Jpi[0] * Dn[m][0] + Jpi[1] * Dn[m][1] for m in range(3))
        col = [Jpi[0] * g[0] + Jpi[1] * g[1] - Jpi[2], _dot(dni, rz) + _dot(Jrzi, n), Jryi[0], Jpi[0],
               _dot(Jryi, v) + _dot(Jvi, ry)]
        for r in range(N_TASKS):
            io.out("J", col[r], r, i)
            io.out("J", _dot(Jpi, ry) if r == N_TASKS - 1 else 0.0, r, N_JOINTS + i)
        io.set_w(i, _DN, dni)
        io.set_w(i, _JV, Jvi)
        if curvature:
            H = c["Hxy"]
            io.set_w(i, _JXYH, (Jpi[0] * H[0][0] + Jpi[1] * H[1][0], Jpi[0] * H[0][1] + Jpi[1] * H[1][1]))
        return carry

    jax.lax.fori_loop(0, N_JOINTS, joint, 0)


def _pair_loop(io, k, c):
    """Hqq and C of :func:`jaxsf.mpc.tasks.task_derivatives` per joint pair
    (i, k) (bounded loops), stored as the blocks of S.  Every term of Hqq is
    written in the sorted pair (a, b), so S is symmetric to the bit."""
    we, gp, gry, grz, ry = c["we"], c["gp"], c["gry"], c["grz"], k["ry"]

    def row(i, carry):
        def entry(kk, carry):
            a, b = jnp.minimum(i, kk), jnp.maximum(i, kk)
            za, Jpb, Jryb, Jrzb = io.w(a, _Z), io.w(b, _JP), io.w(b, _JRY), io.w(b, _JRZ)
            L2 = _cross(za, Jpb)

            def third(j, acc):  # (gv x z_x) . (z_y x dp/dq_w), (x, y, w) the sorted (a, j, b)
                x, w = jnp.minimum(a, j), jnp.maximum(b, j)
                y = a + j + b - x - w
                return acc + io.qd(j) * _dot(io.w(x, _GZ), _cross(io.w(y, _Z), io.w(w, _JP)))

            t3 = jax.lax.fori_loop(0, N_JOINTS, third, jnp.zeros_like(ry[0]))
            JxyHa, dna, dnb, Jrya, Jrza = io.w(a, _JXYH, 2), io.w(a, _DN), io.w(b, _DN), io.w(a, _JRY), io.w(a, _JRZ)
            hqq = (_dot(L2, gp) + _dot(_cross(za, Jryb), gry) + _dot(_cross(za, Jrzb), grz) + t3
                   + (JxyHa[0] * Jpb[0] + JxyHa[1] * Jpb[1])
                   + we[1] * (_dot(dna, Jrzb) + _dot(dnb, Jrza))
                   + we[4] * (_dot(Jrya, io.w(b, _JV)) + _dot(Jryb, io.w(a, _JV))))
            cik = we[4] * (_dot(io.w(i, _JRY), io.w(kk, _JP)) + _dot(L2, ry))
            io.out("S", hqq, i, kk)
            io.out("S", cik, i, N_JOINTS + kk)
            io.out("S", cik, N_JOINTS + kk, i)
            io.out("S", 0.0, N_JOINTS + i, N_JOINTS + kk)
            return carry

        return jax.lax.fori_loop(0, N_JOINTS, entry, carry)

    jax.lax.fori_loop(0, N_JOINTS, row, 0)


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


def _jet_fn(layout, sc, col, coef_shape, off: int):
    """The jet (x, y) -> (s, g, H, T) of the surface that ``layout`` describes,
    reading scalars ``sc(i)`` (i static or traced) from offset ``off`` and
    coefficient columns ``col(j)`` of a (nx, ny) = ``coef_shape`` matrix."""
    kind = layout[0]
    if kind == "quadratic":
        th = [sc(off + i) for i in range(6)]
        return lambda x, y: _jet_quadratic(th, x, y)
    if kind == "rbfn":
        n = layout[1]
        return lambda x, y: _jet_rbfn(lambda i: tuple(sc(off + b * n + i) for b in range(4)), n, x, y)
    if kind == "ground_truth":
        h, x0, y0 = sc(off), sc(off + 1), sc(off + 2)
        nx, ny = coef_shape
        return lambda x, y: _jet_bspline(col, ny, pl.next_power_of_2(nx), h, x0, y0, x, y)
    fns = [(_jet_fn(l_, sc, col, coef_shape, off + o), models.KINDS.index(k)) for k, (o, l_) in layout[1]]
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

# The scalars before the surface's: Rf (9), t (3), weights (5), x_ref, v_ref,
# task_offset, then per DH link a, d, cos alpha, sin alpha (6 each).
_DH = 20
_FRAME = _DH + 4 * N_JOINTS


def _scalars(frame, task, robot: RobotConfig, tool: ToolConfig, vec):
    consts = [tool.task_offset] + list(robot.a) + list(robot.d) + [math.cos(a) for a in robot.alpha] + [
        math.sin(a) for a in robot.alpha]
    return jnp.concatenate([frame.R.reshape(9), frame.t, task.weights, task.x_ref.reshape(1), task.v_ref.reshape(1),
                            jnp.asarray(consts), vec])


class _IO:
    """A program's loads and stores: its block of stages (rows of every
    stage-major ref), masked beyond the horizon; indices static or traced."""

    def __init__(self, refs, n: int, block: int, barrier):
        from jax.experimental.pallas import triton as pltriton

        self._pt = pltriton
        self.refs = refs
        self.rs = pl.ds(pl.program_id(0) * block, block)
        self.live = pl.program_id(0) * block + jax.lax.broadcasted_iota(jnp.int32, (block,), 0) < n
        self.block = block
        self.barrier = barrier

    @staticmethod
    def ix(i):
        return jnp.int32(i) if isinstance(i, int) else i.astype(jnp.int32)

    def load(self, name, *idx):
        ref = self.refs[name]
        return self._pt.load(ref.at[(self.rs,) + tuple(map(self.ix, idx))], mask=self.live, other=0.0)

    def out(self, name, val, *idx):
        ref = self.refs[name]
        val = jnp.broadcast_to(jnp.asarray(val, ref.dtype), (self.block,))
        self._pt.store(ref.at[(self.rs,) + tuple(map(self.ix, idx))], val, mask=self.live)

    def scalar(self, i):
        return self.refs["P"][self.ix(i)]

    def column(self, j, nx: int):
        """Column j of the coefficient matrix, (next power of two of nx,), zero-padded."""
        nxp = pl.next_power_of_2(nx)
        ii = jax.lax.broadcasted_iota(jnp.int32, (nxp,), 0)
        return self._pt.load(self.refs["C"].at[pl.ds(jnp.int32(0), nxp), self.ix(j)], mask=ii < nx, other=0.0)

    def qd(self, j):
        return self.load("X", N_JOINTS + j)

    def w(self, j, off, size: int = 3):
        return tuple(self.load("W", j * _PER_JOINT + off + m) for m in range(size))

    def set_w(self, j, off, vec):
        for m, val in enumerate(vec):
            self.out("W", val, j * _PER_JOINT + off + m)


def _kernel(*refs, n: int, block: int, layout, coef_shape, outputs: str, barrier):
    names = ["X", "m", "P"] + (["C"] if coef_shape else []) + ["E", "J", "S"][:len(outputs)] + ["W"]
    io = _IO(dict(zip(names, refs)), n, block, barrier)
    sc = io.scalar
    prm = {"Rf": [[sc(3 * r + c) for c in range(3)] for r in range(3)], "t": [sc(9 + i) for i in range(3)],
           "x_ref": sc(17), "v_ref": sc(18), "task_offset": sc(19),
           "dh": lambda i, k: sc(_DH + k * N_JOINTS + i)}
    jet = _jet_fn(layout, sc, lambda j: io.column(j, coef_shape[0]), coef_shape, _FRAME)
    e, k = _errors(io, prm, jet)
    for i in range(N_TASKS):
        io.out("E", e[i], i)
    if outputs == "e":
        return
    curvature = outputs == "ejs"
    mk = io.load("m")
    c = _curvature_terms(e, [mk * sc(12 + i) for i in range(N_TASKS)] if curvature else None, k)
    _joint_loop(io, k, c, curvature)
    if curvature:
        io.barrier()  # the pair loop reads what the joint loop stored
        _pair_loop(io, k, c)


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
        interpret = jax.default_backend() != "gpu"
    N = X.shape[0]
    f64 = X.dtype
    vec, coef, layout = _surface_inputs(kind, surf)
    P = _scalars(frame, task, robot, tool, vec).astype(f64)
    shapes = [(N, N_TASKS), (N, N_TASKS, 12), (N, 12, 12)][:len(outputs)]
    shapes.append((N, N_JOINTS * _PER_JOINT))  # the loops' scratch
    if interpret:
        barrier, params = (lambda: None), {}  # noqa: E731  (sequential semantics)
    else:
        from jax.experimental.pallas import triton as pltriton

        barrier = pltriton.debug_barrier
        params = {"compiler_params": pltriton.CompilerParams(num_warps=num_warps, num_stages=1)}
    args = (X, mask.astype(f64), P) + ((coef,) if coef is not None else ())
    kern = functools.partial(_kernel, n=N, block=block, layout=layout,
                             coef_shape=None if coef is None else tuple(coef.shape), outputs=outputs,
                             barrier=barrier)
    out = pl.pallas_call(kern, out_shape=tuple(jax.ShapeDtypeStruct(s_, f64) for s_ in shapes),
                         grid=(pl.cdiv(N, block),), interpret=interpret, name="jaxsf_tasks", **params)(*args)
    return out[0] if outputs == "e" else tuple(out[:len(outputs)])
