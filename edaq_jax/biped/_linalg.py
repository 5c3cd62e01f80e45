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


def _sincos_rule(fn):
    """``fn`` (t -> (sin t, cos t)) as a ``custom_jvp`` whose derivative reads
    ``fn``'s own values: d sin = cos dt, d cos = -sin dt."""
    fn = jax.custom_jvp(fn)

    @fn.defjvp
    def _jvp(primals, tangents):
        (t,), (dt,) = primals, tangents
        s, c = fn(t)
        return (s, c), (c * dt, -s * dt)

    return fn


@_sincos_rule
def stored_sincos(t):
    """``(sin t, cos t)``, each stored once (``stored``); derivatives reuse the stored pair.

    The derivative rule reads the same stored values (``jnp.sin``'s rule
    would make a fresh cos that XLA copies into every loop of a reverse
    pass).
    """
    return stored(jnp.sin(t)), stored(jnp.cos(t))


def plain_sincos(t):
    """``(sin t, cos t)`` as two plain ops (the default of ``cost.gait_terms``)."""
    return jnp.sin(t), jnp.cos(t)


# GaitSpec.trig: how the cost computes the sines and cosines of the bodies' angles.
# "libm", XLA's sin and cos (on the CPU a scalar libm sincosf per value: most of
# the population cost's time); "polynomial", ``poly_sincos`` (docs/model.md,
# "Fast trigonometry").
TRIG = ("libm", "polynomial")

# Cody-Waite reduction: pi/2 in three float32 parts, the first two of 8 and 11
# significant bits, so that k * part is exact in float32 for |k| < 2**13 (|t|
# below about 12,000 rad; the bodies' angles stay within 40).
_PIO2_PARTS = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
# Cephes sinf / cosf minimax polynomials on [-pi/4, pi/4].
_SIN_COEFS = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS_COEFS = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _cephes_sincos(t):
    """(sin t, cos t) of float32 ``t`` in plain vector arithmetic (no libm call)."""
    k = jnp.round(t * (2.0 / 3.141592653589793))
    r = t - k * _PIO2_PARTS[0] - k * _PIO2_PARTS[1] - k * _PIO2_PARTS[2]
    r2 = r * r
    s1, s2, s3 = _SIN_COEFS
    c1, c2, c3 = _COS_COEFS
    s = r + r * r2 * (s1 + r2 * (s2 + r2 * s3))
    c = 1.0 - 0.5 * r2 + r2 * r2 * (c1 + r2 * (c2 + r2 * c3))
    # Quadrant q = k mod 4: sin t = (s, c, -s, -c)[q], cos t = (c, -s, -c, s)[q].
    q = k.astype(jnp.int32)
    swap = (q & 1) == 1
    sin, cos = jnp.where(swap, c, s), jnp.where(swap, s, c)
    return jnp.where((q & 2) == 2, -sin, sin), jnp.where(((q + 1) & 2) == 2, -cos, cos)


_poly_sincos_f32 = _sincos_rule(_cephes_sincos)


@_sincos_rule
def _stored_poly_sincos_f32(t):
    s, c = _cephes_sincos(t)
    return stored(s), stored(c)


def _is_float32(t) -> bool:
    return jnp.result_type(t) == jnp.float32


def poly_sincos(t):
    """``(sin t, cos t)`` by a vectorisable polynomial in float32; libm otherwise.

    Cody-Waite reduction by pi/2 and Cephes' sinf/cosf minimax polynomials:
    within 1e-7 absolute of the exact values for |t| <= 40 rad (libm's
    sincosf: 3e-8; tests/test_fast_trig.py).  XLA's CPU backend calls libm
    once per value inside its vectorised loops; this is plain arithmetic
    that the loop vectorises.  Derivatives: d sin = cos dt, d cos = -sin dt
    from the same polynomial values, so a gradient of the polynomial mode's
    cost is the gradient of that cost.  In any dtype but float32 (float64)
    it is ``plain_sincos``: its 1e-7 would throw away float64's digits, and
    float64 runs are reference computations, not the ones that need speed.

    Args:
      t: angles, rad, any shape.

    Returns:
      ``(sin t, cos t)``, each of t's shape and dtype.
    """
    return _poly_sincos_f32(t) if _is_float32(t) else plain_sincos(t)


def stored_poly_sincos(t):
    """``poly_sincos`` with each value stored once (``stored_sincos``'s role); float64: that."""
    return _stored_poly_sincos_f32(t) if _is_float32(t) else stored_sincos(t)


def trig_sincos(trig: str, stored_values: bool = False):
    """The ``t -> (sin t, cos t)`` of ``GaitSpec.trig``; ``stored_values``: the stored variant.

    "libm": ``plain_sincos`` (``stored_sincos``); "polynomial": ``poly_sincos``
    (``stored_poly_sincos``).
    """
    if trig == "libm":
        return stored_sincos if stored_values else plain_sincos
    if trig == "polynomial":
        return stored_poly_sincos if stored_values else poly_sincos
    raise ValueError(f"GaitSpec.trig = {trig!r}: must be one of {', '.join(TRIG)}")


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
