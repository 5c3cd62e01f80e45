"""Double support on the closed chain: the front foot held on the ground by construction.

With ``GaitSpec.trajectory = "closed_chain"`` the joint trajectory is the
paper's leg-swap-periodic C2 spline through the key poses, changed where
a foot must stand still (docs/model.md, "The closed-chain trajectory"):

- double support, t_s <= t < T (t_s the heel strike): the hip point h and
  the torso angle follow a blend of two readings of the spline: h_A, the
  hip reached from the stance foot through the spline's stance leg, and
  h_B, the hip reached from the front foot placed flat at x = +step through
  the spline's swing leg.  The weight rises from 0 at t_s to 1 at T by a
  quintic smoothstep (zero first and second derivative at both ends).  Both
  legs are then the two-link inverse kinematics from their ankles to h, so
  the front sole is flat at x = +step, z = 0 at every instant;
- late swing, t_s - d <= t < t_s (d = ``GaitSpec.closed_chain_blend`` T):
  the swing leg blends from the spline to the inverse kinematics that puts
  its foot flat at x = +step, z = 0 from the spline's hip: the foot lands
  there, flat, with zero velocity and acceleration;
- early swing, 0 <= t < d: the mirror image: the swing leg starts as the
  inverse kinematics that holds the rear foot flat at x = -step and blends
  into the spline.

Everything else is the spline.  The result is C2 in t and leg-swap
periodic: at t_s and at d and t_s - d the blend weights have zero first and
second derivatives; at T the double-support hip is h_B, which is the
spline's swing leg itself, and its mirror image is the next step's early
swing (docs/model.md gives the argument).  The knee of each inverse
kinematics bends the way the spline's knee does, so at a blend weight of
zero the inverse kinematics returns the spline exactly.

q, q' and q'' come out together: every quantity is carried as its value
and first and second time derivatives (second-order forward mode, written
out so that the same code runs on NumPy float64 for the replay and on JAX
arrays elementwise over samples and population in the cost).
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

TRAJECTORIES = ("spline", "closed_chain")
# The knee's sin is floored at sqrt(KNEE_SIN2_FLOOR): a hip out of reach of
# the foot (farther than l3 + l4) gives a straight leg pointing at it, finite
# and with zero derivative, instead of NaN (the sole check then reports the
# foot off its place).  1e-6 is a knee angle of 1 mrad.
KNEE_SIN2_FLOOR = 1e-6


class Jet:
    """A quantity and its first and second time derivatives (v, v', v'')."""

    __slots__ = ("v", "d1", "d2")

    def __init__(self, v: Any, d1: Any = 0.0, d2: Any = 0.0) -> None:
        self.v, self.d1, self.d2 = v, d1, d2

    def __add__(self, o: Any) -> Jet:
        if isinstance(o, Jet):
            return Jet(self.v + o.v, self.d1 + o.d1, self.d2 + o.d2)
        return Jet(self.v + o, self.d1, self.d2)

    __radd__ = __add__

    def __neg__(self) -> Jet:
        return Jet(-self.v, -self.d1, -self.d2)

    def __sub__(self, o: Any) -> Jet:
        return self + (-o)

    def __rsub__(self, o: Any) -> Jet:
        return (-self) + o

    def __mul__(self, o: Any) -> Jet:
        if isinstance(o, Jet):
            return Jet(
                self.v * o.v,
                self.d1 * o.v + self.v * o.d1,
                self.d2 * o.v + 2.0 * self.d1 * o.d1 + self.v * o.d2,
            )
        return Jet(self.v * o, self.d1 * o, self.d2 * o)

    __rmul__ = __mul__


def _sincos(x: Jet, xp: Any) -> tuple[Jet, Jet]:
    s, c = xp.sin(x.v), xp.cos(x.v)
    w2 = x.d1 * x.d1
    return (
        Jet(s, c * x.d1, c * x.d2 - s * w2),
        Jet(c, -s * x.d1, -s * x.d2 - c * w2),
    )


def _atan2(y: Jet, x: Jet, xp: Any) -> Jet:
    r2 = x.v * x.v + y.v * y.v
    d1 = (x.v * y.d1 - y.v * x.d1) / r2
    r2_d1 = 2.0 * (x.v * x.d1 + y.v * y.d1)
    d2 = (x.v * y.d2 - y.v * x.d2) / r2 - d1 * r2_d1 / r2
    return Jet(xp.arctan2(y.v, x.v), d1, d2)


def _sqrt_floored(x: Jet, floor: float, xp: Any) -> Jet:
    """sqrt(x), and sqrt(floor) (constant) where x <= floor."""
    ok = x.v > floor
    r = xp.sqrt(xp.maximum(x.v, floor))
    d1 = x.d1 / (2.0 * r)
    d2 = x.d2 / (2.0 * r) - x.d1 * x.d1 / (4.0 * r * r * r)
    return Jet(r, xp.where(ok, d1, 0.0), xp.where(ok, d2, 0.0))


def _where(mask: Any, a: Jet, b: Jet, xp: Any) -> Jet:
    return Jet(xp.where(mask, a.v, b.v), xp.where(mask, a.d1, b.d1), xp.where(mask, a.d2, b.d2))


def two_link_ik(
    dx: Jet, dz: Jet, l3: Any, l4: Any, knee_sign: Any, xp: Any = jnp
) -> tuple[Jet, Jet]:
    """Shank and thigh angles (from the vertical) that put a hip at (dx, dz) from its ankle.

    l3 e(shank) + l4 e(thigh) = (dx, dz), e(a) = (sin a, cos a), with the
    knee angle shank - thigh of the sign ``knee_sign`` (+1 flexed, the
    model's knees; -1 where a spline's knee is negative).  A hip out of reach
    gives the straight leg pointing at it (``KNEE_SIN2_FLOOR``).
    """
    c = (dx * dx + dz * dz - (l3 * l3 + l4 * l4)) * (1.0 / (2.0 * l3 * l4))
    s = _sqrt_floored(1.0 - c * c, KNEE_SIN2_FLOOR, xp) * knee_sign
    knee = _atan2(s, c, xp)
    beta = _atan2(s * l4, c * l4 + l3, xp)
    shank = _atan2(dx, dz, xp) + beta
    return shank, shank - knee


def smoothstep(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic 10 s^3 - 15 s^4 + 6 s^5 on [0, 1] and its first two derivatives in s.

    0 before 0, 1 after 1; first and second derivatives zero at both ends.
    """
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    b = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
    b1 = 30.0 * s * s * (1.0 - s) ** 2
    b2 = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s)
    return b, b1, b2


def phase_weights(u: np.ndarray, strike_fraction: float, blend: float) -> dict[str, np.ndarray]:
    """Per-instant weights of the closed-chain trajectory, for instants u = t / T in [0, 1).

    Returns float64 arrays of u's shape: ``swing`` (w, w_u, w_uu), the swing
    leg's weight of its inverse kinematics (1 - smoothstep in early swing,
    smoothstep in late swing, 1 in double support, else 0); ``hip`` (b, b_u,
    b_uu), the double-support hip's weight of h_B; ``ds`` (bool), double
    support; ``side`` (-1 in early swing, the rear foot; +1 elsewhere, the
    front foot).
    """
    u = np.asarray(u, dtype=np.float64)
    ds = u >= strike_fraction
    early = u < blend
    late = (u >= strike_fraction - blend) & ~ds
    be, be1, be2 = smoothstep(u / blend)
    bl, bl1, bl2 = smoothstep((u - (strike_fraction - blend)) / blend)
    hb, hb1, hb2 = smoothstep((u - strike_fraction) / (1.0 - strike_fraction))
    zero = np.zeros_like(u)
    w = np.where(ds, 1.0, np.where(early, 1.0 - be, np.where(late, bl, 0.0)))
    w1 = np.where(ds, 0.0, np.where(early, -be1 / blend, np.where(late, bl1 / blend, 0.0)))
    w2 = np.where(ds, 0.0, np.where(early, -be2 / blend**2, np.where(late, bl2 / blend**2, 0.0)))
    span = 1.0 - strike_fraction
    return {
        "swing": (w, w1, w2),
        "hip": (
            np.where(ds, hb, zero),
            np.where(ds, hb1 / span, zero),
            np.where(ds, hb2 / span**2, zero),
        ),
        "ds": ds,
        "side": np.where(early, -1.0, 1.0),
    }


def hold_rows(
    model: Any,
    step_length_m: Any,
    period_s: Any,
    rows: tuple[list, list, list],
    weights: dict[str, np.ndarray],
    xp: Any = jnp,
) -> tuple[list, list, list]:
    """The closed-chain trajectory from the spline's rows at the same instants.

    Args:
      model: the robot (``BipedModel``): ankle height, shank and thigh length.
      step_length_m, period_s: the gait's step (the front foot at +step, the
        rear at -step) and period T (the weights' rates are per period).
      rows: the spline's (q, dq, ddq), each a list of six arrays of one shape
        (instants first, then any batch), in ``JOINT_NAMES`` order.
      weights: ``phase_weights`` of the instants, reshaped to broadcast
        against the rows (instants first).
      xp: ``jax.numpy`` (the cost) or ``numpy`` (float64 replays).

    Returns:
      (q, dq, ddq) of the closed-chain trajectory, lists of six arrays.
    """
    q, dq, ddq = rows
    dtype = getattr(q[0], "dtype", None)

    def const(x):
        return xp.asarray(x, dtype) if dtype is not None else x

    inv_t = 1.0 / period_s
    ww, w1, w2 = (const(x) for x in weights["swing"])
    hb, h1, h2 = (const(x) for x in weights["hip"])
    w = Jet(ww, w1 * inv_t, w2 * inv_t * inv_t)
    b = Jet(hb, h1 * inv_t, h2 * inv_t * inv_t)
    ds = weights["ds"]
    side = const(weights["side"])
    l2, l3, l4 = model.ankle_height_m, model.shank_length_m, model.thigh_length_m
    sp = [Jet(a, v, c) for a, v, c in zip(q, dq, ddq, strict=True)]
    # The spline's stance leg from the stance foot: shank, thigh, torso.
    th1 = sp[0]
    th2 = th1 - sp[1]
    th3 = th2 + sp[2]
    s1, c1 = _sincos(th1, xp)
    s2, c2 = _sincos(th2, xp)
    hip_ax, hip_az = s1 * l3 + s2 * l4, c1 * l3 + c2 * l4 + l2
    # The spline's swing leg from the front foot, flat at (+step, 0).
    th5 = sp[5]
    th4 = th5 - sp[4]
    th3b = sp[3] + th4
    s5, c5 = _sincos(th5, xp)
    s4, c4 = _sincos(th4, xp)
    hip_bx = s5 * l3 + s4 * l4 + step_length_m
    hip_bz = c5 * l3 + c4 * l4 + l2
    # The hip and torso: h_A, blended towards h_B through double support.
    hx = hip_ax + b * (hip_bx - hip_ax)
    hz = hip_az + b * (hip_bz - hip_az)
    torso = th3 + b * (th3b - th3)
    one = const(1.0)

    def knee_sign(knee):
        return xp.where(knee.v < 0.0, -one, one)

    # Stance leg: ankle at (0, l2).
    sh, tg = two_link_ik(hx, hz - l2, l3, l4, knee_sign(sp[1]), xp)
    stance = [sh, sh - tg, torso - tg]
    # Swing leg: ankle at (side * step, l2), the foot flat.
    sh, tg = two_link_ik(hx - side * step_length_m, hz - l2, l3, l4, knee_sign(sp[4]), xp)
    swing = [torso - tg, sh - tg, sh]
    out = []
    for j in range(3):
        out.append(_where(ds, stance[j], sp[j], xp))
    for j in range(3):
        held = swing[j]
        blended = sp[3 + j] + w * (held - sp[3 + j])
        out.append(_where(ds, held, blended, xp))
    return [x.v for x in out], [x.d1 for x in out], [x.d2 for x in out]


__all__ = [
    "Jet",
    "KNEE_SIN2_FLOOR",
    "TRAJECTORIES",
    "hold_rows",
    "phase_weights",
    "smoothstep",
    "two_link_ik",
]
