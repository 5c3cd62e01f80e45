"""Unrolled solves for the small symmetric positive-definite systems of the dynamics.

The systems are 3 x 3 (contact wrench, impact impulse) and 6 x 6 (mass
matrix).  Writing the Cholesky factorisation out element by element keeps
them as plain fused arithmetic under vmap (no LAPACK custom call per
gait), which is faster for batches of tiny matrices and avoids a
thread-pool stall we hit with batched LAPACK calls on the CPU backend.

Two interfaces share one factorisation: ``cho_solve_spd`` on arrays
(n, n), and ``cho_factor_rows`` / ``cho_solve_rows`` on nested lists of
same-shaped arrays, where every matrix entry is an array over samples.
The list form is what the cost's hot path uses: each entry stays its own
elementwise expression, which XLA fuses into one loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def fusible(x):
    """Identity that lets XLA fuse an expensive result into all of its users.

    XLA's CPU fusion refuses to fuse a divide or square root that has more
    than one user (it would not duplicate an expensive op), so such a value
    becomes its own loop, and everything it depends on is recomputed in
    every other loop that needs it.  Routing the value through one cheap op
    gives the expensive op a single user; a reduce-precision to the type's
    own precision is an exact identity (NaN and infinities included) that
    XLA keeps and fuses.  Measured effect: docs/performance.md.
    """
    info = jnp.finfo(x.dtype)
    return lax.reduce_precision(x, exponent_bits=info.nexp, mantissa_bits=info.nmant)


def stored(x):
    """Identity that XLA computes once and stores, however many loops read it.

    XLA's CPU fusion copies a cheap elementwise producer (sin and cos
    included) into every loop that reads it, and stores only the result of
    an op it deems expensive (a divide, square root or exponential) that has
    several users.  ``x / 1``, with the 1 computed at run time from ``x`` so
    that XLA cannot fold it, is such an op and an exact identity (NaN,
    infinities and -0.0 included).  Used where a value is read by many
    loops, e.g. the sin and cos of the fused gradient's reverse pass
    (``stored_sincos``); measured effect: docs/performance.md.
    """
    one = 1.0 + 0.0 * (x != x).astype(x.dtype)  # 1 everywhere, not a constant to XLA
    return x / one


@jax.custom_jvp
def stored_sincos(t):
    """``(sin t, cos t)``, each stored once (``stored``); derivatives reuse the stored pair.

    The derivative rule reads the same stored values (``jnp.sin``'s rule
    would make a fresh cos that XLA copies into every loop of a reverse
    pass).
    """
    return stored(jnp.sin(t)), stored(jnp.cos(t))


@stored_sincos.defjvp
def _stored_sincos_jvp(primals, tangents):
    (t,), (dt,) = primals, tangents
    s, c = stored_sincos(t)
    return (s, c), (c * dt, -s * dt)


def plain_sincos(t):
    """``(sin t, cos t)`` as two plain ops (the default of ``cost.gait_terms``)."""
    return jnp.sin(t), jnp.cos(t)


def stored_with_zero_row(x):
    """``x`` with one row of zeros appended along axis 0, computed once and stored.

    XLA's CPU fusion copies an elementwise computation into every loop that
    reads it.  Written in place into a zero buffer one row longer (XLA turns
    this into a pad), a value read by several reductions is computed by one
    vectorised loop and stored; reductions for which 0 is neutral (sums, any
    of a sign or NaN test) then read it.  (A value read by one lone sum gains
    nothing: the pad is fused into the library kernel that XLA hands such a
    sum to.)  Measured effect: docs/performance.md.
    """
    buf = jnp.zeros((x.shape[0] + 1,) + x.shape[1:], x.dtype)
    return lax.dynamic_update_slice(buf, x, (0,) * x.ndim)


def cho_factor_rows(a):
    """Lower Cholesky factor of a symmetric positive-definite matrix given entrywise.

    Args:
      a: n x n nested list; ``a[i][j]`` for j <= i is read (the lower
        triangle), each an array of the same shape (or a scalar).

    Returns:
      ``(lower, inv_diag)``: ``lower[i][j]`` for j <= i, and 1 / lower[i][i].
    """
    n = len(a)
    dtype = jnp.result_type(a[0][0])
    eps = jnp.finfo(dtype).eps
    tiny = jnp.finfo(dtype).tiny
    lower = [[None] * n for _ in range(n)]
    inv_diag = [None] * n
    for j in range(n):
        s = a[j][j]
        for k in range(j):
            s = s - lower[j][k] ** 2
        # A pivot at round-off level means a (numerically) singular matrix, e.g.
        # the contact Jacobian losing rank with straight parallel legs: floor it
        # at eps |a_jj| so the solve stays finite.  Pivots of any matrix with a
        # condition number below 1/eps are untouched.
        d = fusible(jnp.sqrt(jnp.maximum(s, eps * jnp.abs(a[j][j]) + tiny)))
        lower[j][j] = d
        inv_diag[j] = fusible(1.0 / d)
        for i in range(j + 1, n):
            t = a[i][j]
            for k in range(j):
                t = t - lower[i][k] * lower[j][k]
            lower[i][j] = t * inv_diag[j]
    return lower, inv_diag


def cho_solve_rows(factor, b):
    """Solve a x = b with ``factor = cho_factor_rows(a)``; b and x are lists of n arrays."""
    lower, inv_diag = factor
    n = len(b)
    y = [None] * n
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc = acc - lower[i][k] * y[k]
        y[i] = acc * inv_diag[i]
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - lower[k][i] * x[k]
        x[i] = acc * inv_diag[i]
    return x


def cho_solve_spd(a, b):
    """Solve a x = b for symmetric positive-definite a (n, n); b (n,) or (n, k)."""
    n = a.shape[-1]
    factor = cho_factor_rows([[a[i, j] for j in range(n)] for i in range(n)])
    if b.ndim == 1:
        return jnp.stack(cho_solve_rows(factor, [b[i] for i in range(n)]))
    cols = [cho_solve_rows(factor, [b[i, k] for i in range(n)]) for k in range(b.shape[1])]
    return jnp.stack([jnp.stack(c) for c in cols], axis=1)
