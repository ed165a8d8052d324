"""The solver's linear algebra and line search, against independent references.

* the Armijo backtracking with trials side by side takes the sequential step;
* the small SPD solve against numpy; the Riccati recursion against the dense
  condensed solve of the barrier QP (tests/kkt_oracles.py); the fused
  Pallas kernel (interpreted on a CPU) against the Riccati recursion, ragged
  horizons included, and its lowering for CUDA to one Triton call.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from jaxsf.config import ExperimentConfig
from jaxsf.mpc import linesearch, riccati
from tests import kkt_oracles

CFG = ExperimentConfig()


def _sequential_backtrack(phi, a_p, phi0, dphi, slack, max_ls):
    """The textbook loop (Python floats): halve until Armijo holds, at most max_ls times."""
    a, k = a_p, 0
    while k < max_ls and not (phi(a) <= phi0 + 1e-4 * a * dphi + slack):
        a, k = 0.5 * a, k + 1
    return a, k


@settings(max_examples=100, deadline=None)
@given(max_ls=hst.integers(1, 14), width=hst.integers(1, 14), k_ok=hst.integers(0, 20),
       a_p=hst.floats(1e-6, 1.0), skip=hst.booleans(), noise=hst.booleans())
def test_blocked_backtracking_takes_the_sequential_step(max_ls, width, k_ok, a_p, skip, noise):
    """linesearch.backtrack with any block width picks the same (alpha, k) as
    the sequential loop, exactly (alpha = a_p 2^-k), on merit functions whose
    first acceptable trial is k_ok (beyond max_ls: none), with or without
    NaN/inf trials before it; a skipped problem gets k = max_ls."""
    width = min(width, max_ls)
    bad = np.nan if noise else 1.0  # a rejected trial: NaN, or an increase

    def phi(a):  # accept exactly from trial k_ok on (a <= a_p 2^-k_ok)
        return jnp.where(a <= a_p * 0.5 ** k_ok, -1.0, bad)

    got_a, got_k = jax.jit(lambda a: linesearch.backtrack(phi, a, 0.0, -1e-300, 0.0, max_ls, width, jnp.asarray(skip)))(
        a_p)
    want_a, want_k = _sequential_backtrack(lambda a: float(phi(a)), a_p, 0.0, -1e-300, 0.0, max_ls)
    if skip:
        want_k, want_a = max_ls, a_p * 0.5 ** max_ls
    assert int(got_k) == want_k and float(got_a) == want_a


@settings(max_examples=40, deadline=None)
@given(n=hst.integers(1, 8), m=hst.integers(1, 14), seed=hst.integers(0, 2**31 - 1),
       log_cond=hst.floats(0.0, 8.0))
def test_spd_solve_small_matches_numpy(n, m, seed, log_cond):
    """The Riccati pivot solve (Gauss-Jordan without pivoting) against
    numpy.linalg.solve on random SPD matrices with condition numbers up to
    1e8: relative error below 1e-15 * cond * 1e3 (backward stable); the
    solution of an indefinite matrix (a negative pivot) is all NaN."""
    rng = np.random.default_rng(seed)
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    H = (V * np.logspace(0.0, -log_cond, n)) @ V.T
    H = 0.5 * (H + H.T)
    rhs = rng.normal(size=(n, m))
    x = np.asarray(jax.jit(riccati.spd_solve_small)(jnp.asarray(H), jnp.asarray(rhs)))
    ref = np.linalg.solve(H, rhs)
    assert np.max(np.abs(x - ref)) <= 1e3 * 1e-16 * 10.0 ** log_cond * np.max(np.abs(ref))
    if n >= 2:
        Hi = H - 2.0 * np.max(np.linalg.eigvalsh(H)) * np.outer(V[:, 0], V[:, 0])  # one negative eigenvalue
        xi = np.asarray(riccati.spd_solve_small(jnp.asarray(Hi), jnp.asarray(rhs)))
        assert np.all(np.isnan(xi))


def _random_lq(rng, n, indefinite=False):
    G = rng.normal(size=(n, 12, 12))
    Q = np.einsum("nij,nkj->nik", G, G) + 1e-3 * np.eye(12)
    if indefinite:
        Q = Q - 1e6 * np.eye(12)  # reduced Hessian far from positive definite
    return (jnp.asarray(Q), jnp.asarray(rng.normal(size=(n, 12))), jnp.asarray(rng.uniform(1e-6, 1.0, (n, 6))),
            jnp.asarray(rng.normal(size=(n, 6))))


@pytest.mark.parametrize("n", [1, 2, 9, 50])
def test_riccati_equals_the_dense_condensed_solve(n):
    """The Riccati recursion and an independent dense solve of the same
    barrier QP (tests/kkt_oracles.py: states condensed out, Cholesky of the
    6N x 6N reduced Hessian) give steps equal to 1e-10 relative on random
    SPD LQ problems; the oracle's own residual against a numpy dense solve
    is 1e-9; both give a non-finite step when the reduced Hessian is
    indefinite (the solver's Gauss-Newton fallback test)."""
    rng = np.random.default_rng(11 + n)
    dU1, dX1 = jax.jit(riccati.riccati_solve, static_argnums=0)(0.01, *_random_lq(rng, n))
    rng = np.random.default_rng(11 + n)
    dU2, dX2 = jax.jit(kkt_oracles.condensed_solve, static_argnums=0)(0.01, *_random_lq(rng, n))
    for a, b in ((dU1, dU2), (dX1, dX2)):
        assert np.max(np.abs(np.asarray(a) - np.asarray(b))) <= 1e-10 * np.max(np.abs(np.asarray(a)))
    # the residual of the condensed system itself, against a numpy dense solve
    rng = np.random.default_rng(11 + n)
    Q, q, R, r = (np.asarray(a) for a in _random_lq(rng, n))
    C = kkt_oracles.condensing_matrix(0.01, n)
    G = np.zeros((n, 12, n, 6))
    for k in range(n):
        for i in range(n):
            G[k, :6, i] = C[k, i, 0] * np.eye(6)
            G[k, 6:, i] = C[k, i, 1] * np.eye(6)
    G = G.reshape(12 * n, 6 * n)
    H = G.T @ _blockdiag(Q) @ G + np.diag(R.ravel())
    ref_dU = np.linalg.solve(H, -(r.ravel() + G.T @ q.ravel()))
    assert np.max(np.abs(ref_dU - np.asarray(dU2).ravel())) <= 1e-9 * np.max(np.abs(ref_dU))
    assert np.max(np.abs(G @ ref_dU - np.asarray(dX2).ravel())) <= 1e-9 * np.max(np.abs(G @ ref_dU))
    rng = np.random.default_rng(3)
    bad = _random_lq(rng, n, indefinite=True)
    assert not np.all(np.isfinite(np.asarray(riccati.riccati_solve(0.01, *bad)[0])))
    assert not np.all(np.isfinite(np.asarray(kkt_oracles.condensed_solve(0.01, *bad)[0])))


@pytest.mark.parametrize("n", [1, 2, 9, 50])
def test_fused_riccati_kernel_equals_riccati(n):
    """The fused Riccati kernel (jaxsf.mpc.fused, Pallas; interpreted off
    a GPU), vmapped over a batch of 3 as the sweep runs it,
    gives the steps of riccati_solve to 1e-10 relative on random SPD LQ
    problems, and a non-finite step when the reduced Hessian is indefinite."""
    from jaxsf.mpc.fused import riccati_solve_fused

    rng = np.random.default_rng(23 + n)
    probs = [_random_lq(rng, n) for _ in range(3)]
    Q, q, R, r = (jnp.stack(a) for a in zip(*probs))
    ref = jax.jit(jax.vmap(lambda *a: riccati.riccati_solve(0.01, *a)))(Q, q, R, r)
    got = jax.jit(jax.vmap(lambda *a: riccati_solve_fused(0.01, *a)))(Q, q, R, r)
    for a, b in zip(ref, got):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape
        assert np.max(np.abs(a - b)) <= 1e-10 * np.max(np.abs(a))
    bad = _random_lq(np.random.default_rng(3), n, indefinite=True)
    assert not np.all(np.isfinite(np.asarray(riccati_solve_fused(0.01, *bad)[0])))


def _padded_lq(rng, n, N):
    """A random n-stage SPD LQ problem padded to N stages as jaxsf.mpc.solver pads
    (Q = 0, q = 0, R = 1, r = 0 on the padding)."""
    Q, q, R, r = (np.asarray(a) for a in _random_lq(rng, n))
    pad = lambda a, v: np.concatenate([a, np.full((N - n,) + a.shape[1:], v)], 0)  # noqa: E731
    return (pad(Q, 0.0), pad(q, 0.0), pad(R, 1.0), pad(r, 0.0)), (Q, q, R, r)


def test_fused_riccati_kernel_ragged_equals_padded():
    """With n_active the fused kernel sweeps only the active stages of each
    problem of a mixed-horizon batch (n = 1, 7, 50 of N = 50): dU and dX are
    those of the padded sweep to the bit, and the active part equals
    riccati_solve of the unpadded problem to 1e-10 relative."""
    from jaxsf.mpc.fused import riccati_solve_fused

    rng = np.random.default_rng(5)
    N, ns = 50, (1, 7, 50)
    probs = [_padded_lq(rng, n, N) for n in ns]
    Q, q, R, r = (jnp.stack(a) for a in zip(*[p for p, _ in probs]))
    nact = jnp.asarray(ns)
    padded = jax.jit(jax.vmap(lambda *a: riccati_solve_fused(0.01, *a)))(Q, q, R, r)
    ragged = jax.jit(jax.vmap(lambda *a: riccati_solve_fused(0.01, *a[:4], n_active=a[4])))(
        Q, q, R, r, nact)
    for a, b in zip(padded, ragged):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for i, (n, (_, own)) in enumerate(zip(ns, probs)):
        ref = riccati.riccati_solve(0.01, *(jnp.asarray(a) for a in own))
        for a, b in zip(ref, ragged):
            a, b = np.asarray(a), np.asarray(b)[i, :n]
            assert np.max(np.abs(a - b)) <= 1e-10 * np.max(np.abs(a))
        assert np.all(np.asarray(ragged[0])[i, n:] == 0.0)


@pytest.mark.parametrize("ragged", [False, True])
def test_fused_riccati_kernel_lowers_to_one_triton_call_for_cuda(ragged):
    """Without a GPU: the vmapped kernel, padded or ragged (n_active), lowers for CUDA (Pallas -> Triton IR,
    where unsupported ops or non-power-of-two blocks fail) to exactly one
    Triton custom call whose grid is the batch.  Compiling that IR to PTX
    needs the GPU machine (sims.profile_gpu fused)."""
    import re

    from jaxsf.mpc.fused import riccati_solve_fused

    B, N = 4, 50
    args = (jnp.zeros((B, N, 12, 12)), jnp.zeros((B, N, 12)), jnp.ones((B, N, 6)), jnp.zeros((B, N, 6)),
            jnp.asarray([1, 2, 30, 50]))
    f = jax.jit(jax.vmap(lambda *a: riccati_solve_fused(0.01, *a[:4], num_warps=2, interpret=False,
                                                        n_active=a[4] if ragged else None)))
    txt = f.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    calls = re.findall(r"custom_call @__gpu\$xla\.gpu\.triton", txt)
    assert len(calls) == 1, txt[:2000]
    assert re.search(r"grid_x = 4 : i32, grid_y = 1 : i32, grid_z = 1 : i32", txt)


def _blockdiag(Q):
    n = Q.shape[0]
    out = np.zeros((12 * n, 12 * n))
    for k in range(n):
        out[12 * k:12 * k + 12, 12 * k:12 * k + 12] = Q[k]
    return out
