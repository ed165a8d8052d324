"""The barrier QP's Riccati recursion as one fused GPU kernel (Pallas/Triton).

Why a kernel
------------
:func:`jaxsf.mpc.riccati.riccati_solve` is O(N) work but N *sequential* stages;
on a GPU each stage of a ``lax.scan`` costs several kernel launches.  Here
the whole recursion of one problem (backward sweep, then forward
substitution) is *one* Triton program: its blocks live in registers, the
stages loop inside the kernel, and the only memory traffic is reading the
stage data once and writing the gains and the step.  Under ``vmap`` the
batch becomes the kernel's grid, one program per problem, so a batched QP
step is a single launch.  Measured figures: docs/benchmarks.md.

Layout: the state is split into its position and velocity halves, each 6
padded to 8, and the input 6 padded to 8 (Triton blocks have power-of-two
shapes; zero dynamics and unit input weight on the padding, so its gains
and steps are exactly zero).  The double integrator's A = [[I, dt I],
[0, I]] and B = [[h I], [dt I]] are applied as block sums, so the only
matrix products left are G^T K, written as broadcast-multiply-sum over a
3-D block (no ``tl.dot``: float64 MMA shapes are restrictive and the blocks
are tiny); the 6 x 6 solve is the same pivot-free Gauss-Jordan elimination
as :func:`jaxsf.mpc.riccati.spd_solve_small` (pivots of the LDL^T factorisation:
all positive exactly when H is positive definite; a non-positive pivot
gives NaN, which the solver tests for).

Off a GPU the kernel runs in Pallas' interpreter (plain JAX ops), which is
how the CPU tests check it against :func:`jaxsf.mpc.riccati.riccati_solve`; it is
slow there and only meant for checking.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from jaxsf.mpc import ocp

NU, NX = ocp.NU, ocp.NX
NUP = 8  # padded block size (a power of two)


def _tmm(a, b):
    """a^T @ b, summing over the rows of both (no transpose needed)."""
    return jnp.sum(a[:, :, None] * b[:, None, :], axis=0)


def _mv(a, v):
    return jnp.sum(a * v[None, :], axis=1)


def _tmv(a, v):
    """a^T v."""
    return jnp.sum(a * v[:, None], axis=0)


def _gauss_jordan(H, Gs, g):
    """Pivot-free Gauss-Jordan elimination of [H | Gs... | g] over the 6 real
    pivots (the padding block of H is the identity with zero coupling, so it
    is already reduced): returns (H^-1 G for G in Gs, H^-1 g).  H (8, 8);
    each G (8, m); g (8,).  A non-positive pivot gives NaN (H not positive
    definite).  Rows and columns are picked with iota masks and sums, as
    Triton blocks have no dynamic indexing."""
    ru = jax.lax.broadcasted_iota(jnp.int32, H.shape, 0)
    cu = jax.lax.broadcasted_iota(jnp.int32, H.shape, 1)
    iu = jax.lax.broadcasted_iota(jnp.int32, g.shape, 0)
    rg = [jax.lax.broadcasted_iota(jnp.int32, G.shape, 0) for G in Gs]
    Gs = list(Gs)
    for j in range(NU):
        hrow = jnp.sum(jnp.where(ru == j, H, 0.0), axis=0)
        piv = jnp.sum(jnp.where(iu == j, hrow, 0.0))
        inv = jnp.where(piv > 0.0, 1.0 / piv, jnp.nan)
        hrow = hrow * inv
        rows = [jnp.sum(jnp.where(r == j, G, 0.0), axis=0) * inv for r, G in zip(rg, Gs)]
        gj = jnp.sum(jnp.where(iu == j, g, 0.0)) * inv
        hcol = jnp.sum(jnp.where(cu == j, H, 0.0), axis=1)
        H = jnp.where(ru == j, hrow[None, :], H - hcol[:, None] * hrow[None, :])
        Gs = [jnp.where(r == j, row[None, :], G - hcol[:, None] * row[None, :]) for r, G, row in zip(rg, Gs, rows)]
        g = jnp.where(iu == j, gj, g - hcol * gj)
    return Gs, g


def _tr(M, eye):
    """M^T of a square block, as M^T I summed over rows."""
    return _tmm(M, eye)


def _kernel(*refs, n: int, dt: float, barrier, ragged: bool):
    """The Riccati recursion of one problem on 8 x 8 blocks (position and
    velocity halves of the state, each 6 padded to 8; the input 6 padded to
    8), with A and B applied as the block sums of
    :func:`jaxsf.mpc.riccati.riccati_solve`: the only products left are G^T K
    (four 8 x 8 x 8).

    Q (N, 4, 8, 8) holds the blocks (qq, qv, vq, vv) of Q_k, q (N, 2, 8) the
    halves of q_k; outputs dU (N, 8), dX (N, 2, 8), K (N, 2, 8, 8) the
    gains' column blocks (on q and on qd), kff (N, 8).
    """
    Q_ref, q_ref, R_ref, r_ref = refs[:4]
    dU_ref, dX_ref, K_ref, kff_ref = refs[-4:]
    h = 0.5 * dt * dt
    ru = jax.lax.broadcasted_iota(jnp.int32, (NUP, NUP), 0)
    cu = jax.lax.broadcasted_iota(jnp.int32, (NUP, NUP), 1)
    eye = (ru == cu).astype(Q_ref.dtype)

    def sym(Pqq, Pqv, Pvq, Pvv):  # 0.5 (P + P^T) blockwise; the vq block is exactly the qv block's transpose
        Sqv = 0.5 * (Pqv + _tr(Pvq, eye))
        return 0.5 * (Pqq + _tr(Pqq, eye)), Sqv, _tr(Sqv, eye), 0.5 * (Pvv + _tr(Pvv, eye))

    # na: the stages the backward sweep visits.  Ragged, only the active
    # ones: padding stages (no cost, no bounds, R = 1, r = 0) have P = 0,
    # p = 0 and zero gains exactly, so the sweep can start at the last
    # active stage with what the padded sweep reaches there (its P is the
    # symmetrised Q_{na-1}), and the result is the same to the bit.
    na = refs[4][0] if ragged else n

    def back(i, carry):
        (Pqq, Pqv, Pvq, Pvv), (pq, pv) = carry
        k = na - 1 - i
        Rk, rk = R_ref[k], r_ref[k]
        km = jnp.maximum(k - 1, 0)  # the stage cost paired with u_k is that of x_k (none for x_0)
        Qs = [jnp.where(k > 0, Q_ref[km, b], 0.0) for b in range(4)]
        qq, qv = (jnp.where(k > 0, q_ref[km, b], 0.0) for b in range(2))
        Bq = h * Pqq + dt * Pvq  # B^T P, column blocks on q and qd
        Bv = h * Pqv + dt * Pvv
        H = h * Bq + dt * Bv + jnp.where(ru == cu, Rk[None, :], 0.0)  # B^T P B + diag(R)
        Gq, Gv = Bq, dt * Bq + Bv  # B^T P A
        g = rk + h * pq + dt * pv  # r + B^T p
        Gq0, Gv0 = Gq, Gv
        (Gq, Gv), g = _gauss_jordan(H, (Gq, Gv), g)  # H^-1 [B^T P A (both column blocks) | r + B^T p]
        Kq, Kv, kff = -Gq, -Gv, -g
        K_ref[k, 0] = Kq
        K_ref[k, 1] = Kv
        kff_ref[k] = kff
        # Q + A^T P A + G^T K, A^T P A by blocks (A^T P: rows [P_q, dt P_q + P_v]; then
        # columns likewise).
        Mvq = dt * Pqq + Pvq
        Mvv = dt * Pqv + Pvv
        Pn = sym(Qs[0] + Pqq + _tmm(Gq0, Kq), Qs[1] + (dt * Pqq + Pqv) + _tmm(Gq0, Kv),
                 Qs[2] + Mvq + _tmm(Gv0, Kq), Qs[3] + (dt * Mvq + Mvv) + _tmm(Gv0, Kv))
        pn = (qq + pq + _tmv(Gq0, kff), qv + (dt * pq + pv) + _tmv(Gv0, kff))  # q + A^T p + G^T kff
        return Pn, pn

    P0 = tuple(Q_ref[na - 1, b] for b in range(4))
    if ragged:  # the padded sweep reaches the last active stage with P symmetrised
        S0 = sym(*P0)
        P0 = tuple(jnp.where(na < n, s, p) for s, p in zip(S0, P0))
    jax.lax.fori_loop(0, na, back, (P0, (q_ref[na - 1, 0], q_ref[na - 1, 1])))
    barrier()  # the forward pass reads gains other threads wrote

    def fwd(k, dx):
        dq, dv = dx
        du = _mv(K_ref[k, 0], dq) + _mv(K_ref[k, 1], dv) + kff_ref[k]
        if ragged:  # padding stages: no gains were written, the step is zero
            du = jnp.where(k < na, du, 0.0)
        dqn = dq + dt * dv + h * du  # A dx + B du
        dvn = dv + dt * du
        dU_ref[k] = du
        dX_ref[k, 0] = dqn
        dX_ref[k, 1] = dvn
        return dqn, dvn

    z = jnp.zeros((NUP,), Q_ref.dtype)
    jax.lax.fori_loop(0, n, fwd, (z, z))


def _blocks(Q, q, R, r):
    """The blocked kernel's inputs: Q (N, 12, 12) -> (N, 4, 8, 8) blocks
    (qq, qv, vq, vv), q (N, 12) -> (N, 2, 8), R and r padded to 8 (R = 1,
    r = 0 on the padding: its gains and steps are exactly zero)."""
    N = R.shape[0]
    Q5 = Q.reshape(N, 2, NU, 2, NU)
    Qb = jnp.pad(Q5, ((0, 0), (0, 0), (0, NUP - NU), (0, 0), (0, NUP - NU))).transpose(0, 1, 3, 2, 4)
    qb = jnp.pad(q.reshape(N, 2, NU), ((0, 0), (0, 0), (0, NUP - NU)))
    Rp = jnp.pad(R, ((0, 0), (0, NUP - NU)), constant_values=1.0)
    rp = jnp.pad(r, ((0, 0), (0, NUP - NU)))
    return Qb.reshape(N, 4, NUP, NUP), qb, Rp, rp


def _on_gpu() -> bool:
    return jax.default_backend() == "gpu"


@functools.partial(jax.jit, static_argnames=("dt", "num_warps", "interpret"))
def riccati_solve_fused(dt: float, Q, q, R, r, num_warps: int = 2, interpret=None, n_active=None):
    """The barrier QP of :func:`jaxsf.mpc.riccati.riccati_solve` (same arguments,
    same answer up to round-off), solved by one Pallas kernel.

    Q (N, 12, 12), q (N, 12) for x_1..x_N; R (N, 6), r (N, 6) for
    u_0..u_{N-1}.  Unbatched; under ``vmap`` the batch is the kernel grid.
    ``num_warps`` (static): Triton warps per problem (speed only).
    ``interpret`` (static): run in Pallas' interpreter; None = off a GPU.
    ``n_active``: None, or a () int in 1..N (may be traced): the stages
    k < n_active are the problem's own and the rest padding, which must be
    as :func:`jaxsf.mpc.barrier.newton_step` builds it (Q = 0, q = 0, R = 1,
    r = 0).  The backward sweep then visits only the active stages (in a batch of mixed
    horizons, a program's work is its own horizon's, not the longest); the
    answer is the padded sweep's to the bit.
    Returns dU (N, 6), dX (N, 12).
    """
    N = R.shape[0]
    if interpret is None:
        interpret = not _on_gpu()
    f64 = Q.dtype
    if interpret:
        barrier = lambda: None  # noqa: E731  (sequential semantics)
        params = {}
    else:
        from jax.experimental.pallas import triton as pltriton

        barrier = pltriton.debug_barrier
        params = {"compiler_params": pltriton.CompilerParams(num_warps=num_warps, num_stages=1)}
    ragged = n_active is not None
    extra = (jnp.clip(jnp.asarray(n_active, jnp.int32), 1, N).reshape(1),) if ragged else ()
    out_shape = (jax.ShapeDtypeStruct((N, NUP), f64), jax.ShapeDtypeStruct((N, 2, NUP), f64),
                 jax.ShapeDtypeStruct((N, 2, NUP, NUP), f64), jax.ShapeDtypeStruct((N, NUP), f64))
    dU, dX, _, _ = pl.pallas_call(functools.partial(_kernel, n=N, dt=dt, barrier=barrier, ragged=ragged),
                                  out_shape=out_shape, interpret=interpret, name="jaxsf_riccati",
                                  **params)(*_blocks(Q, q, R, r), *extra)
    return dU[:, :NU], dX[:, :, :NU].reshape(N, NX)
