"""Unrolled solves for the small symmetric positive-definite systems of the dynamics.

The systems are 3 x 3 (contact wrench, impact impulse) and 6 x 6 (mass
matrix).  Writing the Cholesky factorisation out element by element keeps
them as plain fused arithmetic under vmap (no LAPACK custom call per
gait), which is faster for batches of tiny matrices and avoids a
thread-pool stall we hit with batched LAPACK calls on the CPU backend.
"""

from __future__ import annotations

import jax.numpy as jnp


def cho_solve_spd(a, b):
    """Solve a x = b for symmetric positive-definite a (n, n); b (n,) or (n, k)."""
    n = a.shape[-1]
    vec = b.ndim == 1
    rhs = b[:, None] if vec else b
    lower = [[None] * n for _ in range(n)]
    eps = jnp.finfo(a.dtype).eps
    tiny = jnp.finfo(a.dtype).tiny
    for j in range(n):
        s = a[j, j] - sum((lower[j][k] ** 2 for k in range(j)), jnp.zeros((), a.dtype))
        # A pivot at round-off level means a (numerically) singular matrix, e.g.
        # the contact Jacobian losing rank with straight parallel legs: floor it
        # at eps |a_jj| so the solve stays finite.  Pivots of any matrix with a
        # condition number below 1/eps are untouched.
        d = jnp.sqrt(jnp.maximum(s, eps * jnp.abs(a[j, j]) + tiny))
        lower[j][j] = d
        inv_d = 1.0 / d
        for i in range(j + 1, n):
            t = a[i, j] - sum((lower[i][k] * lower[j][k] for k in range(j)), jnp.zeros((), a.dtype))
            lower[i][j] = t * inv_d
    # L y = b, then L^T x = y
    y = [None] * n
    for i in range(n):
        acc = rhs[i]
        for k in range(i):
            acc = acc - lower[i][k] * y[k]
        y[i] = acc / lower[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - lower[k][i] * x[k]
        x[i] = acc / lower[i][i]
    out = jnp.stack(x)
    return out[:, 0] if vec else out
