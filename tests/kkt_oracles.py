"""A dense KKT solve of the barrier QP, the tests' oracle for the Riccati
recursion (jaxsf.mpc.riccati.riccati_solve) and its fused kernel."""
import jax
import jax.numpy as jnp

from jaxsf.mpc.ocp import NU, NX


def condensing_matrix(dt: float, N: int):
    """Coefficients of the condensed double integrator: with dx_0 = 0,

        dx_{k+1} = sum_{i<=k} A^{k-i} B du_i,   A^m B = [[dt^2 (m + 1/2) I], [dt I]],

    so every block is a multiple of the 6 x 6 identity.  Returns C (N, N, 2)
    float64 numpy array: C[k, i] = (dt^2 (k - i + 1/2), dt) for i <= k, else 0
    (position and velocity rows of dx_{k+1} per unit du_i).
    """
    import numpy as np

    k = np.arange(N)[:, None]
    i = np.arange(N)[None, :]
    low = i <= k
    return np.stack([np.where(low, dt * dt * (k - i + 0.5), 0.0), np.where(low, dt, 0.0)], axis=-1)


def condensed_solve(dt: float, Q, q, R, r):
    """The barrier QP of :func:`jaxsf.mpc.riccati.riccati_solve` (same arguments, same answer),
    solved by condensing the states out and factorising the dense reduced
    Hessian (6N x 6N):

        H = C^T blkdiag(Q) C + diag(R),  g = r + C^T q,  H dU = -g,  dX = C dU,

    with C of :func:`condensing_matrix`: an independent dense solve of the
    same QP, the tests' reference for the Riccati recursion and its fused
    kernel.  H is the Riccati pivots' parent matrix (they are its successive
    Schur complements), so it is positive definite exactly when every pivot
    is; a failed factorisation gives a non-finite step, as the Riccati
    recursion does.  Returns dU (N, 6), dX (N, 12).
    """
    N = R.shape[0]
    C = jnp.asarray(condensing_matrix(dt, N))
    Q5 = Q.reshape(N, 2, NU, 2, NU)  # [k, s, a, t, b]: row block s, column block t of Q_{k+1}
    CQ = jnp.einsum("kis,ksatb->kiatb", C, Q5)
    H = jnp.einsum("kiatb,kjt->iajb", CQ, C).reshape(N * NU, N * NU)
    H = 0.5 * (H + H.T) + jnp.diag(R.reshape(-1))
    g = r + jnp.einsum("kis,ksa->ia", C, q.reshape(N, 2, NU))
    L = jnp.linalg.cholesky(H)
    y = jax.scipy.linalg.solve_triangular(L, -g.reshape(-1), lower=True)
    dU = jax.scipy.linalg.solve_triangular(L, y, lower=True, trans="T").reshape(N, NU)
    dX = jnp.einsum("kis,ia->ksa", C, dU).reshape(N, NX)
    return dU, dX
