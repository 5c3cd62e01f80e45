"""Key poses to joint trajectories: the leg-swap-periodic C2 cubic spline.

A gait cycle (one step, period T) is sampled at ``num_samples`` instants
t_k = k T / Ns, k = 0 .. Ns - 1.  K key poses sit at samples
``key_pose_samples`` (paper: K = 3, the 1st, 16th and 18th sample, i.e. 0,
15, 17): key pose 1 = the rear foot lifts, 2 = the swing foot at its
highest point, 3 = heel strike.  With more key poses
(``GaitSpec.apex_key_pose`` and ``strike_key_pose`` say which are the apex
and the heel strike; docs/model.md) the others are knots of the spline with
no event of their own: a mid-swing or a mid-double-support pose.  Between
key poses every joint follows a cubic spline of
class C2 (paper section II-B) that closes on itself up to the leg swap:
q(T) = S q(0), q'(T) = S q'(0), q''(T) = S q''(0), with S the permutation
that relabels stance and swing leg.  For fixed timing the map from key poses
to (q, q', q'') at the samples is linear; ``spline_operator`` precomputes it
once and a gait is one matmul.

``GaitSpec.trajectory = "closed_chain"`` changes the spline where a foot
must stand still: in double support both legs follow the inverse
kinematics that holds the front sole flat where it lands, and the swing
leg blends into and out of the held poses (``edaq_jax.biped.closed_chain``,
docs/model.md); the map is then nonlinear and needs the robot's lengths.

One concept, so one module over 500 lines: the gait's specification
(``GaitSpec``: timing, samples, the trajectory it selects) and the maps from
key poses to trajectories that read it, side by side.
"""

from __future__ import annotations

import dataclasses
import functools
import types
from typing import Any

import jax.numpy as jnp
import numpy as np

from edaq_jax._checks import FieldTypeError, check_count
from edaq_jax._pytree import pytree_dataclass, static_field
from edaq_jax.biped import closed_chain
from edaq_jax.biped._linalg import TRIG
from edaq_jax.biped.model import (
    NUM_JOINTS,
    FieldTable,
    _check_finite,
    _check_leaf_types,
    _from_dict,
    _is_concrete,
)

NUM_KEY_POSES = 3  # the paper's Nm; GaitSpec.num_key_poses is a gait's own

# Stance <-> swing relabelling of the joint vector (JOINT_NAMES order is
# symmetric: ankle, knee, hip of the stance leg, then hip, knee, ankle of the
# swing leg), so the leg swap reverses it.
LEG_SWAP = (5, 4, 3, 2, 1, 0)


@pytree_dataclass
class GaitSpec(FieldTable):
    """Timing and geometry of one step (paper section II-B, VI).

    ``num_samples``, ``key_pose_samples`` (K >= 3 of them) and the indices
    ``apex_key_pose`` and ``strike_key_pose`` into it are static: they fix
    array shapes and the spline operator.  The apex and strike default to
    the last two key poses (the paper's 2 and 3 of 3); -1 asks for the
    default.
    """

    period_s: float = 1.0
    step_length_m: float = 0.15  # half the paper's Ds = 30 cm, read as the stride
    swing_height_m: float = 0.03  # Dh
    foothold_tolerance_m: float = 0.01
    swing_height_tolerance_m: float = 0.01
    # The dense feasibility check (docs/model.md, "Feasibility between samples").
    zmp_margin_m: float = 0.01  # ZMP at least this far inside the support interval
    sole_tolerance_m: float = 0.002  # front sole in double support: lift and slide
    torso_pitch_limit_rad: float = 0.35  # |torso pitch| at most this (docs/model.md)
    num_samples: int = static_field(default=20)
    key_pose_samples: tuple[int, ...] = static_field(default=(0, 15, 17))
    apex_key_pose: int = static_field(default=-1)  # swing foot at Dh; -1: strike_key_pose - 1
    strike_key_pose: int = static_field(default=-1)  # heel strike; -1: the last key pose
    checks_per_sample: int = static_field(default=10)  # dense check points per sample interval
    dense_cost: bool = static_field(default=False)  # optimise against the dense check
    # How key poses become joint angles: "spline", the paper's joint spline;
    # "closed_chain", the spline with the feet held by inverse kinematics in
    # double support and blended in and out over closed_chain_blend of the
    # period before heel strike and after lift-off (edaq_jax.closed_chain).
    trajectory: str = static_field(default="spline")
    closed_chain_blend: float = static_field(default=0.1)  # fraction of the period
    # How the cost computes the bodies' sines and cosines (_linalg.TRIG): "libm",
    # XLA's; "polynomial", a float32 polynomial, faster, whose costs differ
    # by rounding (docs/model.md, "Fast trigonometry").  Static: a switch
    # compiles a new program.
    trig: str = static_field(default="libm")

    _POSITIVE = (
        "period_s",
        "step_length_m",
        "swing_height_m",
        "foothold_tolerance_m",
        "swing_height_tolerance_m",
        "sole_tolerance_m",
        "torso_pitch_limit_rad",
    )

    def __post_init__(self) -> None:
        name = type(self).__name__
        ns = check_count(f"{name}.num_samples", self.num_samples, 4)
        what = "3 or more integer sample indices"
        try:
            ks = tuple(self.key_pose_samples)
        except TypeError:  # None, a number: not a sequence
            raise FieldTypeError(
                f"{name}.key_pose_samples = {self.key_pose_samples!r}: must be a sequence of {what}"
            ) from None
        if not all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) for k in ks):
            raise FieldTypeError(f"{name}.key_pose_samples = {ks!r}: must be {what}")
        if len(ks) < NUM_KEY_POSES:
            raise ValueError(
                f"{name}.key_pose_samples = {ks!r}: must be {what} (lift-off, apex, heel strike)"
            )
        increasing = all(a < b for a, b in zip(ks[:-1], ks[1:], strict=True))
        if ks[0] != 0 or not increasing or ks[-1] >= ns:
            raise ValueError(
                f"{name}.key_pose_samples = {ks!r}: must start at 0 (the cycle starts "
                f"at key pose 1), increase strictly and stay below num_samples = {ns}"
            )
        object.__setattr__(self, "key_pose_samples", tuple(int(k) for k in ks))
        self._resolve_events(name, len(ks))
        # dense check points per sample interval; 1 checks at the samples only
        cs = check_count(f"{name}.checks_per_sample", self.checks_per_sample, 1)
        object.__setattr__(self, "checks_per_sample", cs)
        if not isinstance(self.dense_cost, (bool, np.bool_)):
            raise FieldTypeError(f"{name}.dense_cost = {self.dense_cost!r}: must be true or false")
        object.__setattr__(self, "dense_cost", bool(self.dense_cost))
        if not isinstance(self.trajectory, str) or self.trajectory not in closed_chain.TRAJECTORIES:
            raise ValueError(
                f"{name}.trajectory = {self.trajectory!r}: must be one of "
                f"{', '.join(closed_chain.TRAJECTORIES)}"
            )
        if not isinstance(self.trig, str) or self.trig not in TRIG:
            raise ValueError(f"{name}.trig = {self.trig!r}: must be one of {', '.join(TRIG)}")
        blend = self.closed_chain_blend
        # The blends' bound matters only where they are used: a spline gait with
        # many samples (a late strike sample of a fine grid) keeps the default.
        limit = self.strike_sample / ns / 2.0 if self.trajectory == "closed_chain" else 0.5
        if (
            isinstance(blend, bool)
            or not isinstance(blend, (int, float, np.integer, np.floating))
            or not (0.0 < blend <= limit)
        ):
            raise ValueError(
                f"{name}.closed_chain_blend = {blend!r}: must be a number in (0, {limit:g}] "
                "(a fraction of the period; the lift-off and landing blends must not overlap)"
            )
        object.__setattr__(self, "closed_chain_blend", float(blend))
        values = {f: getattr(self, f) for f in (*self._POSITIVE, "zmp_margin_m")}
        _check_leaf_types(name, values)
        if all(_is_concrete(v) and np.ndim(v) == 0 for v in values.values()):
            for field, value in values.items():
                v = _check_finite(name, field, value)
                if field == "zmp_margin_m":
                    if not v >= 0.0:
                        raise ValueError(f"{name}.{field} = {v!r}: must be >= 0")
                elif not v > 0.0:
                    raise ValueError(f"{name}.{field} = {v!r}: must be > 0")

    def _resolve_events(self, name: str, nk: int) -> None:
        """Check and store ``strike_key_pose`` and ``apex_key_pose`` (-1: their defaults)."""
        values = {}
        for field in ("strike_key_pose", "apex_key_pose"):
            v = getattr(self, field)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise FieldTypeError(f"{name}.{field} = {v!r}: must be an integer")
            values[field] = int(v)
        strike = nk - 1 if values["strike_key_pose"] == -1 else values["strike_key_pose"]
        if not 2 <= strike < nk:
            raise ValueError(
                f"{name}.strike_key_pose = {values['strike_key_pose']!r}: must be -1 (the last "
                f"key pose) or an index in [2, {nk - 1}] of key_pose_samples (key pose 0 is "
                "the lift-off, and the apex comes between)"
            )
        apex = strike - 1 if values["apex_key_pose"] == -1 else values["apex_key_pose"]
        if not 1 <= apex < strike:
            raise ValueError(
                f"{name}.apex_key_pose = {values['apex_key_pose']!r}: must be -1 (the key pose "
                f"before the strike) or an index in [1, {strike - 1}] of key_pose_samples "
                f"(after the lift-off, before strike_key_pose = {strike})"
            )
        # Stored as given (-1 stays -1), so that dataclasses.replace of the
        # key poses alone keeps the defaults following them.
        object.__setattr__(self, "strike_key_pose", values["strike_key_pose"])
        object.__setattr__(self, "apex_key_pose", values["apex_key_pose"])

    @property
    def strike_pose(self) -> int:
        """Index into ``key_pose_samples`` of the heel strike (-1 resolved)."""
        k = self.strike_key_pose
        return self.num_key_poses - 1 if k == -1 else k

    @property
    def apex_pose(self) -> int:
        """Index into ``key_pose_samples`` of the apex (-1 resolved)."""
        k = self.apex_key_pose
        return self.strike_pose - 1 if k == -1 else k

    @property
    def num_key_poses(self) -> int:
        """K, the number of key poses: ``len(key_pose_samples)`` (the paper's Nm = 3)."""
        return len(self.key_pose_samples)

    @classmethod
    def from_dict(cls, fields: dict[str, Any]) -> GaitSpec:
        if not isinstance(fields, dict):  # as _from_dict does for the other tables
            raise ValueError(
                f"{cls.__name__}: expected a table of fields, got {type(fields).__name__}"
            )
        fields = dict(fields)
        static = {}
        for key in ("num_samples", "key_pose_samples", "apex_key_pose", "strike_key_pose"):
            if key in fields:
                static[key] = fields.pop(key)
        base = cls.paper()
        if static:
            ks = static.get("key_pose_samples", base.key_pose_samples)
            if isinstance(ks, list):
                ks = tuple(ks)
            # The event indices follow the key poses unless given (-1: the defaults).
            base = dataclasses.replace(
                base,
                num_samples=static.get("num_samples", base.num_samples),
                key_pose_samples=ks,
                apex_key_pose=static.get("apex_key_pose", -1),
                strike_key_pose=static.get("strike_key_pose", -1),
            )
        return _from_dict(cls, base, fields)

    @property
    def strike_sample(self) -> int:
        """First double-support sample: heel strike (the paper's key pose 3)."""
        return self.key_pose_samples[self.strike_pose]

    @property
    def apex_sample(self) -> int:
        """Swing foot at its highest point (the paper's key pose 2)."""
        return self.key_pose_samples[self.apex_pose]

    @property
    def check_points_per_step(self) -> int:
        """Points of the dense feasibility check in one step: Ns x checks_per_sample.

        Point m is at t = m T / M; every sample is a check point (sample k is
        point k x checks_per_sample), so are the key poses.
        """
        return self.num_samples * self.checks_per_sample

    def check_times(self, period_s: Any = None) -> Any:
        """(M,) instants of the dense check points in seconds."""
        period = self.period_s if period_s is None else period_s
        m = self.check_points_per_step
        return jnp.arange(m) * (period / m)

    @property
    def stride_length_m(self) -> float:
        """Distance the swing foot travels in one step: the paper's Ds."""
        return 2.0 * self.step_length_m

    def double_support(self) -> np.ndarray:
        """(Ns,) bool: True where both feet are on the ground."""
        return np.arange(self.num_samples) >= self.strike_sample

    def sample_times(self, period_s: Any = None) -> Any:
        """(Ns,) sample instants in seconds."""
        period = self.period_s if period_s is None else period_s
        return jnp.arange(self.num_samples) * (period / self.num_samples)


def leg_swap_matrix() -> np.ndarray:
    """(6, 6) permutation S with q_next_cycle(0) = S q(T)."""
    s = np.zeros((NUM_JOINTS, NUM_JOINTS))
    s[np.arange(NUM_JOINTS), LEG_SWAP] = 1.0
    return s


@functools.lru_cache(maxsize=64)
def spline_operator(
    num_samples: int, key_pose_samples: tuple[int, ...], num_points: int | None = None
) -> np.ndarray:
    """Linear map from key poses to the sampled trajectory, for period T = 1.

    Returns a float64 array of shape (3, Ns, 6, K, 6): index 0 gives q,
    1 gives dq/dt, 2 gives d2q/dt2 at the Ns samples, as a linear function
    of the (K, 6) key poses.  ``num_points`` evaluates the same spline (knots
    at the key-pose samples of the Ns grid) at the M = num_points instants
    t = m / M instead: shape (3, M, 6, K, 6).  For a period T, scale the rates by 1/T and
    1/T**2.  The spline is the C2 cubic through the key poses with
    q(1) = S q(0) and matching first and second derivatives under S.
    """
    ks = np.asarray(key_pose_samples, dtype=np.float64)
    n_key = len(ks)
    knots = np.concatenate([ks / num_samples, [1.0]])  # t_0 .. t_K, t_K = T
    h = np.diff(knots)
    n = NUM_JOINTS
    s = leg_swap_matrix()
    eye = np.eye(n)

    # Values y_k and second derivatives m_k at knot k are linear in the key
    # poses Y (K*n) and the unknown knot second derivatives Mv (K*n);
    # knot K is the leg-swapped copy of knot 0.
    def sel(k: int) -> np.ndarray:
        """(n, K*n) picking knot k's block; knot K maps to S times knot 0."""
        out = np.zeros((n, n_key * n))
        if k == n_key:
            out[:, :n] = s
        else:
            out[:, k * n : (k + 1) * n] = eye
        return out

    # Slopes at the ends of interval i, as (coefficient on Y, coefficient on Mv).
    def slope_start(i: int) -> tuple[np.ndarray, np.ndarray]:
        return (sel(i + 1) - sel(i)) / h[i], -h[i] * (2 * sel(i) + sel(i + 1)) / 6.0

    def slope_end(i: int) -> tuple[np.ndarray, np.ndarray]:
        return (sel(i + 1) - sel(i)) / h[i], h[i] * (sel(i) + 2 * sel(i + 1)) / 6.0

    rows_y, rows_m = [], []
    for i in range(n_key):
        # C1 at knot i+1 (the last one wraps: slope at T = S slope at 0).
        ey, em = slope_end(i)
        if i + 1 < n_key:
            sy, sm = slope_start(i + 1)
        else:
            sy0, sm0 = slope_start(0)
            sy, sm = s @ sy0, s @ sm0
        rows_y.append(ey - sy)
        rows_m.append(em - sm)
    a_y = np.concatenate(rows_y)  # A_y Y + A_m Mv = 0
    a_m = np.concatenate(rows_m)
    m_of_y = -np.linalg.solve(a_m, a_y)  # (K*n, K*n): Mv = m_of_y @ Y

    num_points = num_samples if num_points is None else int(num_points)
    t = np.arange(num_points) / num_points
    out = np.zeros((3, num_points, n, n_key * n))
    for k, tk in enumerate(t):
        i = int(np.searchsorted(knots, tk, side="right") - 1)
        i = min(i, n_key - 1)
        a, b = knots[i + 1] - tk, tk - knots[i]
        hi = h[i]
        y0, y1 = sel(i), sel(i + 1)
        m0, m1 = sel(i) @ m_of_y, sel(i + 1) @ m_of_y
        out[0, k] = (
            m0 * a**3 / (6 * hi)
            + m1 * b**3 / (6 * hi)
            + (y0 / hi - m0 * hi / 6) * a
            + (y1 / hi - m1 * hi / 6) * b
        )
        out[1, k] = (
            -m0 * a**2 / (2 * hi)
            + m1 * b**2 / (2 * hi)
            - (y0 / hi - m0 * hi / 6)
            + (y1 / hi - m1 * hi / 6)
        )
        out[2, k] = m0 * a / hi + m1 * b / hi
    return out.reshape(3, num_points, n, n_key, n)


@functools.lru_cache(maxsize=32)
def spline_pairs(
    num_samples: int, key_pose_samples: tuple[int, ...], num_points: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The spline operator's nonzero columns: each joint's own and its partner's.

    A joint's trajectory depends only on its own key-pose values and, through
    the leg-swap wrap q(T) = S q(0), on those of the joint S maps it to.  So
    ``spline_operator(...)[d, s, j, k, l]`` is zero unless l is j or
    ``LEG_SWAP[j]``, and a trajectory row is six multiply-adds per sample.

    Returns:
      (own, partner), each (3, Ns, 6, K) (or (3, num_points, 6, K)):
      derivative order, sample, joint, key pose.
    """
    op = spline_operator(num_samples, key_pose_samples, num_points)
    joints = np.arange(NUM_JOINTS)
    swap = np.asarray(LEG_SWAP)
    own = op[:, :, joints, :, joints].transpose(1, 2, 0, 3)
    partner = op[:, :, joints, :, swap].transpose(1, 2, 0, 3)
    rest = op.copy()
    rest[:, :, joints, :, joints] = 0.0
    rest[:, :, joints, :, swap] = 0.0
    if np.abs(rest).max() > 1e-12 * max(np.abs(op).max(), 1.0):
        raise AssertionError("spline operator couples joints other than leg-swap partners")
    own.setflags(write=False)
    partner.setflags(write=False)
    return own, partner


def _points(gait: GaitSpec, dense: bool, at: int | None, samples: tuple[int, ...] | None):
    """Instants u = t / T of the points ``joint_rows`` evaluates, (P,) or () for ``at``."""
    n = gait.check_points_per_step if dense else gait.num_samples
    u = np.arange(n) / n
    if at is not None:
        return np.asarray(u[at])
    if samples is not None:
        return u[[int(i) for i in samples]]
    return u


def spline_rows(
    key_poses: Any,
    gait: GaitSpec,
    at: int | None = None,
    samples: tuple[int, ...] | None = None,
    dense: bool = False,
) -> tuple[list, list, list]:
    """The joint spline's angles, velocities and accelerations, one array per joint.

    Arguments and result as ``joint_rows``; always the spline (linear in the
    key poses), whatever ``gait.trajectory`` says.
    """
    points = gait.check_points_per_step if dense else None
    own, partner = spline_pairs(gait.num_samples, gait.key_pose_samples, points)
    sample_shape = (own.shape[1],)
    if at is not None:
        own, partner, sample_shape = own[:, at : at + 1], partner[:, at : at + 1], ()
    elif samples is not None:
        idx = [int(i) for i in samples]
        own, partner, sample_shape = own[:, idx], partner[:, idx], (len(idx),)
    dtype = key_poses.dtype
    # Coefficients vary along the samples; a trailing batch shape of
    # key_poses broadcasts behind them.
    shape = sample_shape + (1,) * (key_poses.ndim - 2)

    def coef(c):
        return jnp.asarray(np.reshape(c, shape), dtype)

    inv_t = 1.0 / gait.period_s
    scale = (1.0, inv_t, inv_t**2)
    out = []
    for d in range(3):
        rows = []
        for j in range(NUM_JOINTS):
            acc = None
            for k in range(own.shape[-1]):
                term = (
                    coef(own[d, :, j, k]) * key_poses[k, j]
                    + coef(partner[d, :, j, k]) * key_poses[k, LEG_SWAP[j]]
                )
                acc = term if acc is None else acc + term
            rows.append(acc if d == 0 else acc * scale[d])
        out.append(rows)
    return out[0], out[1], out[2]


def closed_chain_weights(gait: GaitSpec, u: np.ndarray, batch_ndim: int = 0) -> dict:
    """``closed_chain.phase_weights`` of instants u = t / T, shaped to broadcast over a batch."""
    w = closed_chain.phase_weights(
        u, gait.strike_sample / gait.num_samples, gait.closed_chain_blend
    )
    shape = np.shape(u) + (1,) * batch_ndim

    def fit(x):
        return np.reshape(x, shape)

    return {
        "swing": tuple(fit(x) for x in w["swing"]),
        "hip": tuple(fit(x) for x in w["hip"]),
        "ds": fit(w["ds"]),
        "side": fit(w["side"]),
    }


def hold_feet(
    model: Any, gait: GaitSpec, rows: tuple[list, list, list], u: np.ndarray, batch_ndim: int = 0
) -> tuple[list, list, list]:
    """``closed_chain.hold_rows`` from spline rows at the instants u = t / T."""
    if model is None:
        raise ValueError(
            'GaitSpec.trajectory = "closed_chain": the joint trajectory needs the robot '
            "(pass model=BipedModel)"
        )
    weights = closed_chain_weights(gait, u, batch_ndim)
    return closed_chain.hold_rows(model, gait.step_length_m, gait.period_s, rows, weights)


# spline_rows' arguments and the robot: joint_rows picks the spline or the closed chain.
def joint_rows(
    key_poses: Any,
    gait: GaitSpec,
    at: int | None = None,
    samples: tuple[int, ...] | None = None,
    dense: bool = False,
    model: Any = None,
) -> tuple[list, list, list]:
    """Joint angles, velocities and accelerations at the samples, one array per joint.

    Args:
      key_poses: (K, 6) joint angles in radians at the K key poses, or
        (K, 6) + batch for many gaits at once.
      gait: timing; ``gait.trajectory`` says spline or closed chain.
      at: one sample index instead of all Ns: the arrays then have shape batch.
      samples: sample indices instead of all Ns: the arrays then have shape
        (len(samples),) + batch.
      dense: at the M = ``gait.check_points_per_step`` check points instead
        of the Ns samples (``at`` and ``samples`` then index check points).
      model: the robot (``BipedModel``); needed by the closed chain (its
        inverse kinematics uses the leg lengths), ignored by the spline.

    Returns:
      q, dq, ddq: each a list of 6 arrays (Ns,) + batch (or as ``at`` and
      ``samples`` say), in rad, rad/s, rad/s^2.
    """
    rows = spline_rows(key_poses, gait, at=at, samples=samples, dense=dense)
    if gait.trajectory == "spline":
        return rows
    u = _points(gait, dense, at, samples)
    return hold_feet(model, gait, rows, u, key_poses.ndim - 2)


def joint_trajectory(key_poses: Any, gait: GaitSpec, model: Any = None) -> tuple[Any, Any, Any]:
    """Joint angles, velocities and accelerations at the samples.

    Args:
      key_poses: (K, 6) joint angles in radians at the key poses.
      gait: timing.
      model: the robot, for ``gait.trajectory = "closed_chain"``.

    Returns:
      q, dq, ddq: each (Ns, 6), in rad, rad/s, rad/s^2.
    """
    return tuple(jnp.stack(rows, axis=-1) for rows in joint_rows(key_poses, gait, model=model))


def trajectory_eval(
    key_poses: Any, gait: GaitSpec, times_s: Any, model: Any = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, dq/dt, d2q/dt2 (len(times), 6) of the gait's trajectory at any instants, NumPy float64.

    Times are taken modulo the period (one step, stance/swing labelling).
    The same trajectory as ``joint_trajectory`` (the spline, or with
    ``gait.trajectory = "closed_chain"`` the closed chain, which needs
    ``model``); used for servo-rate targets and replays.
    """
    ks = np.asarray(gait.key_pose_samples, dtype=np.float64)
    period = float(gait.period_s)
    knots = np.concatenate([ks / gait.num_samples, [1.0]]) * period
    op = spline_operator(gait.num_samples, gait.key_pose_samples)
    y = np.asarray(key_poses, dtype=np.float64)
    acc = np.einsum("sjkl,kl->sj", op[2], y) / period**2
    m = acc[list(gait.key_pose_samples)]  # knot second derivatives
    s = leg_swap_matrix()
    ys = np.concatenate([y, (s @ y[0])[None]])
    ms = np.concatenate([m, (s @ m[0])[None]])
    h = np.diff(knots)
    tk = np.mod(np.asarray(times_s, dtype=np.float64).reshape(-1), period)
    i = np.minimum(np.searchsorted(knots, tk, side="right") - 1, len(ks) - 1)
    a = (knots[i + 1] - tk)[:, None]
    b = (tk - knots[i])[:, None]
    hi = h[i][:, None]
    y0, y1, m0, m1 = ys[i], ys[i + 1], ms[i], ms[i + 1]
    c0 = y0 / hi - m0 * hi / 6
    c1 = y1 / hi - m1 * hi / 6
    q = m0 * a**3 / (6 * hi) + m1 * b**3 / (6 * hi) + c0 * a + c1 * b
    dq = -m0 * a**2 / (2 * hi) + m1 * b**2 / (2 * hi) - c0 + c1
    ddq = m0 * a / hi + m1 * b / hi
    if gait.trajectory == "spline":
        return q, dq, ddq
    if model is None:
        hold_feet(None, gait, (q, dq, ddq), tk)  # raises: the robot is needed
    lengths = ("ankle_height_m", "shank_length_m", "thigh_length_m")
    concrete = types.SimpleNamespace(**{f: float(np.asarray(getattr(model, f))) for f in lengths})
    weights = closed_chain_weights(gait, tk / period)
    rows = tuple([x[:, j] for j in range(NUM_JOINTS)] for x in (q, dq, ddq))
    out = closed_chain.hold_rows(concrete, float(gait.step_length_m), period, rows, weights, xp=np)
    return tuple(np.stack(r, axis=-1) for r in out)


def spline_eval(
    key_poses: np.ndarray, gait: GaitSpec, times_s: np.ndarray, model: Any = None
) -> np.ndarray:
    """Joint angles (len(times), 6) at arbitrary instants in [0, T), NumPy float64.

    Used for servo-rate trajectories and smooth plots; ``trajectory_eval``'s
    angles (the same elementwise float64 arithmetic as the loop this was, so
    the same bits; the closed chain needs ``model``).
    """
    return trajectory_eval(key_poses, gait, times_s, model)[0]


__all__ = [
    "GaitSpec",
    "LEG_SWAP",
    "closed_chain_weights",
    "hold_feet",
    "NUM_KEY_POSES",
    "joint_rows",
    "joint_trajectory",
    "leg_swap_matrix",
    "spline_eval",
    "spline_operator",
    "spline_pairs",
    "spline_rows",
    "trajectory_eval",
]
