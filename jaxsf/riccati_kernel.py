"""The barrier QP's Riccati recursion as one fused GPU kernel (Pallas/Triton).

Why a kernel
------------
:func:`jaxsf.solver.riccati_solve` is O(N) work but N *sequential* stages;
on a GPU each stage of a ``lax.scan`` costs several kernel launches, and the
dense alternative (:func:`jaxsf.solver.condensed_solve`: Cholesky of the
6N x 6N reduced Hessian through cuSOLVER, two cuBLAS triangular solves) is
~70 launches of O(N^3) work.  Measured on one H100 for the sweep's batch
(270 problems, N = 50): 2.3 ms (Riccati scans) and 3.0 ms (condensed) per
QP step, ~80 % of an interior-point iteration (docs/results/h100_session6).

Here the whole recursion of one problem (backward sweep, then forward
substitution) is *one* Triton program: its 12 x 12 matrices live in
registers, the stages loop inside the kernel, and the only memory traffic
is reading the stage data once and writing the gains and the step.  Under
``vmap`` the batch becomes the kernel's grid, one program per problem, so a
batched QP step is a single launch.  Measured on one H200 (jax 0.11.2,
docs/results/h200_session9): 0.83 ms per batched step (270 problems,
N = 50, 2 warps; 0.89 / 1.16 / 1.85 ms for 1 / 4 / 8), equal to
``riccati_solve`` to 2.5e-16 relative; the 270-run sweep with it 74.7 s
from an empty cache against 107-128 s with "condensed" on that card type.

Layout: Triton blocks have power-of-two shapes, so the state is padded from
12 to 16 and the input from 6 to 8 (zero dynamics, unit input weight: the
padding's gains and steps are exactly zero).  Matrix products are written
as broadcast-multiply-sum over a 3-D block (no ``tl.dot``: float64 MMA
shapes are restrictive and the blocks are tiny); the 6 x 6 solve is the
same pivot-free Gauss-Jordan elimination as :func:`jaxsf.solver.spd_solve_small`
(pivots of the LDL^T factorisation: all positive exactly when H is positive
definite; a non-positive pivot gives NaN, which the solver tests for).

Off a GPU the kernel runs in Pallas' interpreter (plain JAX ops), which is
how the CPU tests check it against :func:`jaxsf.solver.riccati_solve`; it is
slow there and only meant for checking.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from jaxsf import ocp

NU, NX = ocp.NU, ocp.NX
NUP, NXP = 8, 16  # padded sizes (powers of two)


def _matrices(dt: float, dtype):
    """A (16, 16), A^T, B (16, 8), B^T (8, 16): :func:`jaxsf.ocp.dynamics_matrices`
    zero-padded to the kernel's block sizes."""
    A, B = ocp.dynamics_matrices(dt)
    Ap = jnp.zeros((NXP, NXP), dtype).at[:NX, :NX].set(A)
    Bp = jnp.zeros((NXP, NUP), dtype).at[:NX, :NU].set(B)
    return Ap, Ap.T, Bp, Bp.T


def _mm(a, b):
    """a @ b for small blocks, as a broadcast product summed over k."""
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def _tmm(a, b):
    """a^T @ b, summing over the rows of both (no transpose needed)."""
    return jnp.sum(a[:, :, None] * b[:, None, :], axis=0)


def _mv(a, v):
    return jnp.sum(a * v[None, :], axis=1)


def _tmv(a, v):
    """a^T v."""
    return jnp.sum(a * v[:, None], axis=0)


def _kernel(*refs, n: int, barrier, ragged: bool):
    # Inputs A, A^T, B, B^T, Q, q, R, r (and n_active when ragged); outputs dU, dX, K, kff.
    A_ref, At_ref, B_ref, Bt_ref, Q_ref, q_ref, R_ref, r_ref = refs[:8]
    dU_ref, dX_ref, K_ref, kff_ref = refs[-4:]
    A, At, B, Bt = A_ref[...], At_ref[...], B_ref[...], Bt_ref[...]
    ru = jax.lax.broadcasted_iota(jnp.int32, (NUP, NUP), 0)
    cu = jax.lax.broadcasted_iota(jnp.int32, (NUP, NUP), 1)
    ru16 = jax.lax.broadcasted_iota(jnp.int32, (NUP, NXP), 0)
    iu = jax.lax.broadcasted_iota(jnp.int32, (NUP,), 0)
    eye_x = (jax.lax.broadcasted_iota(jnp.int32, (NXP, NXP), 0)
             == jax.lax.broadcasted_iota(jnp.int32, (NXP, NXP), 1)).astype(A.dtype)

    # na: the stages the backward sweep visits.  Ragged, only the active
    # ones: padding stages (no cost, no bounds, R = 1, r = 0) have P = 0,
    # p = 0 and zero gains exactly, so the sweep can start at the last
    # active stage with what the padded sweep reaches there (its P is the
    # symmetrised Q_{na-1}), and the result is the same to the bit.
    na = refs[8][0] if ragged else n

    def back(i, carry):
        P, p = carry
        k = na - 1 - i
        Rk, rk = R_ref[k], r_ref[k]
        BtP = _mm(Bt, P)  # (8, 16)
        H = _mm(BtP, B) + jnp.where(ru == cu, Rk[None, :], 0.0)  # B^T P B + diag(R)
        G = _mm(BtP, A)  # B^T P A
        g = rk + _mv(Bt, p)  # r + B^T p
        # Gauss-Jordan on [H | G g] over the 6 real pivots (the padding block
        # of H is the identity with zero coupling, so it is already reduced).
        G0 = G
        for j in range(NU):
            hrow = jnp.sum(jnp.where(ru == j, H, 0.0), axis=0)
            piv = jnp.sum(jnp.where(iu == j, hrow, 0.0))
            inv = jnp.where(piv > 0.0, 1.0 / piv, jnp.nan)
            hrow = hrow * inv
            grow = jnp.sum(jnp.where(ru16 == j, G, 0.0), axis=0) * inv
            gj = jnp.sum(jnp.where(iu == j, g, 0.0)) * inv
            hcol = jnp.sum(jnp.where(cu == j, H, 0.0), axis=1)
            H = jnp.where(ru == j, hrow[None, :], H - hcol[:, None] * hrow[None, :])
            G = jnp.where(ru16 == j, grow[None, :], G - hcol[:, None] * grow[None, :])
            g = jnp.where(iu == j, gj, g - hcol * gj)
        K, kff = -G, -g
        K_ref[k] = K
        kff_ref[k] = kff
        # Stage cost paired with u_k is that of x_k (none for x_0).
        km = jnp.maximum(k - 1, 0)
        Qk = jnp.where(k > 0, Q_ref[km], 0.0)
        qk = jnp.where(k > 0, q_ref[km], 0.0)
        Pn = Qk + _mm(At, _mm(P, A)) + _tmm(G0, K)
        Pn = 0.5 * (Pn + _tmm(Pn, eye_x))  # symmetrise (Pn^T = Pn^T I)
        pn = qk + _mv(At, p) + _tmv(G0, kff)
        return Pn, pn

    P0 = Q_ref[na - 1]
    if ragged:
        P0 = jnp.where(na < n, 0.5 * (P0 + _tmm(P0, eye_x)), P0)
    jax.lax.fori_loop(0, na, back, (P0, q_ref[na - 1]))
    barrier()  # the forward pass reads gains other threads wrote

    def fwd(k, dx):
        du = _mv(K_ref[k], dx) + kff_ref[k]
        if ragged:  # padding stages: no gains were written, the step is zero
            du = jnp.where(k < na, du, 0.0)
        dxn = _mv(A, dx) + _mv(B, du)
        dU_ref[k] = du
        dX_ref[k] = dxn
        return dxn

    jax.lax.fori_loop(0, n, fwd, jnp.zeros((NXP,), A.dtype))


def _on_gpu() -> bool:
    return jax.default_backend() == "gpu"


@functools.partial(jax.jit, static_argnames=("dt", "num_warps", "interpret"))
def riccati_solve_fused(dt: float, Q, q, R, r, num_warps: int = 2, interpret=None, n_active=None):
    """The barrier QP of :func:`jaxsf.solver.riccati_solve` (same arguments,
    same answer up to round-off), solved by one Pallas kernel.

    Q (N, 12, 12), q (N, 12) for x_1..x_N; R (N, 6), r (N, 6) for
    u_0..u_{N-1}.  Unbatched; under ``vmap`` the batch is the kernel grid.
    ``num_warps`` (static): Triton warps per problem (speed only).
    ``interpret`` (static): run in Pallas' interpreter; None = off a GPU.
    ``n_active``: None, or a () int in 1..N (may be traced): the stages
    k < n_active are the problem's own and the rest padding, which must be
    as :mod:`jaxsf.solver` builds it (Q = 0, q = 0, R = 1, r = 0).  The
    backward sweep then visits only the active stages (in a batch of mixed
    horizons, a program's work is its own horizon's, not the longest); the
    answer is the padded sweep's to the bit.
    Returns dU (N, 6), dX (N, 12).
    """
    N = R.shape[0]
    if interpret is None:
        interpret = not _on_gpu()
    f64 = Q.dtype
    Qp = jnp.zeros((N, NXP, NXP), f64).at[:, :NX, :NX].set(Q)
    qp = jnp.zeros((N, NXP), f64).at[:, :NX].set(q)
    Rp = jnp.ones((N, NUP), f64).at[:, :NU].set(R)
    rp = jnp.zeros((N, NUP), f64).at[:, :NU].set(r)
    mats = _matrices(dt, f64)
    if interpret:
        barrier = lambda: None  # noqa: E731  (sequential semantics)
        params = {}
    else:
        from jax.experimental.pallas import triton as pltriton

        barrier = pltriton.debug_barrier
        params = {"compiler_params": pltriton.CompilerParams(num_warps=num_warps, num_stages=1)}
    out_shape = (jax.ShapeDtypeStruct((N, NUP), f64), jax.ShapeDtypeStruct((N, NXP), f64),
                 jax.ShapeDtypeStruct((N, NUP, NXP), f64), jax.ShapeDtypeStruct((N, NUP), f64))
    ragged = n_active is not None
    extra = (jnp.clip(jnp.asarray(n_active, jnp.int32), 1, N).reshape(1),) if ragged else ()
    dU, dX, _, _ = pl.pallas_call(functools.partial(_kernel, n=N, barrier=barrier, ragged=ragged),
                                  out_shape=out_shape, interpret=interpret, name="jaxsf_riccati",
                                  **params)(*mats, Qp, qp, Rp, rp, *extra)
    return dU[:, :NU], dX[:, :NX]
