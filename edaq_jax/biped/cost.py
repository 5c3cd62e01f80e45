"""ZMP, support region, constraints and the cost of one gait (paper III, IV).

``gait_terms`` is the single source of the physics: key poses -> spline ->
dynamics -> ZMP -> constraint violations per sample, written elementwise so
that it takes one gait or, with a trailing batch axis, a whole population.
``evaluate_gait`` turns it into the full report of one gait and the cost of
eq. (10) with the normalisation and penalties of docs/model.md;
``population_cost_and_aux`` turns it into the costs of a population in one
fused pass (equal to ``jax.vmap`` of the per-gait cost, tested).

One concept, so one module over 500 lines: the single source of the cost and
its two readers (the report of one gait, the fused pass over a population)
share the private per-sample terms, and a change to a constraint touches all
three, side by side.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax._pytree import pytree_dataclass
from edaq_jax.biped import dynamics as dyn
from edaq_jax.biped._linalg import stored_with_zero_row, trig_sincos
from edaq_jax.biped.gait import GaitSpec, joint_rows
from edaq_jax.biped.model import (
    JOINT_KIND,
    BipedModel,
    FieldTable,
    _check_finite,
    _check_leaf_types,
    _is_concrete,
)

CONSTRAINTS = ("GC1", "GC2", "FC1", "FC2", "VC", "TC", "ZC")
# The dense check adds: ZM, the ZMP at least GaitSpec.zmp_margin_m inside the
# support interval; GND, the swing foot's heel and toe never below the ground;
# SOLE, in double support the front sole flat on the ground and not sliding
# (docs/model.md, "Feasibility between samples"); TP, the torso within
# GaitSpec.torso_pitch_limit_rad of upright.
DENSE_CONSTRAINTS = CONSTRAINTS + ("ZM", "GND", "SOLE", "TP")
# GND allows this much below the ground: float32 rounding of a foot height
# computed from a 0.3 m chain is about 3e-8 m, so a foot placed exactly on the
# ground reads as slightly below it; 1 um is far below anything physical.
GROUND_ROUNDING_M = 1e-6


@pytree_dataclass
class CostWeights(FieldTable):
    """Weights of the cost terms: paper eq. (10) plus constraint penalties."""

    w_f: float = 0.5  # ZMP error term
    w_g: float = 0.5  # torque term
    # penalty weights, one per constraint: the field is the constraint's name in
    # lower case (``penalty``), so DENSE_CONSTRAINTS and these fields stay in step
    gc1: float = 100.0  # geometry: footholds, swing height, torso above hip
    gc2: float = 100.0  # joint limits
    fc1: float = 100.0  # ground force: unilateral, inside the friction cone
    fc2: float = 100.0  # double support: each foot's centre of pressure on its sole
    vc: float = 100.0  # joint speed
    tc: float = 100.0  # joint torque
    zc: float = 100.0  # ZMP inside the support
    zm: float = 100.0  # the dense check's constraints (used by the dense cost only)
    gnd: float = 100.0
    sole: float = 100.0
    tp: float = 100.0
    impact: float = 0.0  # kinetic energy lost at heel strike; 0 in the paper preset

    def __post_init__(self) -> None:
        values = {k: getattr(self, k) for k in self.__dataclass_fields__}
        _check_leaf_types("CostWeights", values)
        if not all(_is_concrete(v) and jnp.ndim(v) == 0 for v in values.values()):
            return
        for k, v in values.items():
            x = _check_finite("CostWeights", k, v)
            if x < 0.0:
                raise ValueError(f"CostWeights.{k} = {x!r}: must be >= 0")

    def penalty(self, name: str) -> float:
        return getattr(self, name.lower())


class GaitReport(NamedTuple):
    """Everything about one evaluated gait; per-sample arrays have leading axis Ns."""

    times_s: jax.Array  # (Ns,)
    q: jax.Array  # (Ns, 6) joint angles, rad
    dq: jax.Array  # (Ns, 6) rad/s
    ddq: jax.Array  # (Ns, 6) rad/s^2
    theta: jax.Array  # (Ns, 6) absolute body angles, rad
    dtheta: jax.Array  # (Ns, 6)
    ddtheta: jax.Array  # (Ns, 6)
    link_pos: jax.Array  # (Ns, 9, 2) link centres, m
    hip: jax.Array  # (Ns, 2)
    torso_top: jax.Array  # (Ns, 2)
    swing_ankle: jax.Array  # (Ns, 2)
    swing_sole: jax.Array  # (Ns, 2)
    swing_heel: jax.Array  # (Ns, 2)
    swing_toe: jax.Array  # (Ns, 2)
    tau: jax.Array  # (Ns, 6) joint torques, N m
    zmp_x: jax.Array  # (Ns,) m
    zmp_desired_x: jax.Array  # (Ns,) middle of the support interval
    support_lo: jax.Array  # (Ns,)
    support_hi: jax.Array  # (Ns,)
    double_support: jax.Array  # (Ns,) bool
    foot_force: jax.Array  # (Ns, 2, 2): [stance, swing] x (Fx, Fz), N
    foot_cop_x: jax.Array  # (Ns, 2): centre of pressure of each loaded foot, m
    front_wrench: jax.Array  # (Ns, 3): (Fx, Fz, My) on the front foot; 0 in single support
    impact_dtheta_plus: jax.Array  # (6,)
    impact_impulse: jax.Array  # (3,) N s, N s, N m s
    impact_energy_loss_j: jax.Array  # ()
    violations: dict  # name -> (Ns,) violation per sample
    max_violation: dict  # name -> ()
    satisfied: dict  # name -> () bool
    feasible: jax.Array  # () bool
    zmp_term: jax.Array  # () w_f-weighted normalised ZMP error
    torque_term: jax.Array  # () w_g-weighted normalised torque
    penalty_terms: dict  # name -> () weighted penalty
    impact_term: jax.Array  # ()
    cost: jax.Array  # ()
    zmp_margin_m: jax.Array  # (Ns,) distance from the ZMP to the nearer support edge (< 0 outside)
    # The dense check: the constraints at the M = GaitSpec.check_points_per_step
    # points t = m T / M, plus ZM, GND and SOLE (DENSE_CONSTRAINTS).
    dense_times_s: jax.Array  # (M,)
    dense_zmp_x: jax.Array  # (M,) m
    dense_zmp_margin_m: jax.Array  # (M,) m, < 0 outside the support interval
    dense_violations: dict  # name -> (M,)
    dense_max_violation: dict  # name -> ()
    dense_satisfied: dict  # name -> () bool
    dense_feasible: jax.Array  # () bool: every DENSE_CONSTRAINTS entry satisfied
    dense_zmp_margin_min_m: jax.Array  # () worst ZMP margin over the check points
    dense_foot_height_min_m: jax.Array  # () lowest swing heel or toe height (< 0: below ground)
    dense_front_sole_lift_m: jax.Array  # () double support: highest front heel or toe
    dense_front_sole_sink_m: jax.Array  # () double support: deepest front heel or toe (>= 0)
    dense_front_sole_slide_m: jax.Array  # () double support: largest |x - x at heel strike|


def _hinge(x):
    return jnp.maximum(x, 0.0)


def _safe(x):
    return dyn._safe_denominator(x)


class GaitTerms(NamedTuple):
    """Per-sample quantities of one gait or of a batch of gaits.

    Arrays have the sample axis first, (Ns,) + batch; lists hold one array
    per joint or body.
    """

    q: list
    dq: list
    ddq: list
    theta: list
    dtheta: list
    ddtheta: list
    chain: dyn.ChainRows
    tau: list  # six joint torques (double support: minimum norm), N m
    stance_f: tuple  # (Fx, Fz) on the stance foot, N
    front_wrench: tuple  # (Fx, Fz, My) on the front foot; 0 in single support
    x_stance: jnp.ndarray  # x_cop * Fz of the stance foot, N m
    x_front: jnp.ndarray  # x_cop * Fz of the front foot, N m
    cop_front: jnp.ndarray  # m; 0 in single support
    impact: dyn.Impact | None
    double_support: jnp.ndarray  # (Ns,) + (1,) * batch_ndim, bool
    support_lo: jnp.ndarray
    support_hi: jnp.ndarray
    violations: dict  # name -> per-sample violation
    front_sole_slide: jnp.ndarray | None  # dense only: sole x minus its x at heel strike, m


def strike_impact(model: BipedModel, gait: GaitSpec, key_poses, sincos=None) -> dyn.Impact:
    """The heel-strike impact, from the spline evaluated at the strike sample alone.

    (Not a slice of the per-sample arrays: a separate small computation.)
    ``sincos`` as in ``gait_terms``.
    """
    sincos = trig_sincos(gait.trig) if sincos is None else sincos
    q, dq, _ = joint_rows(key_poses, gait, at=gait.strike_sample, model=model)
    theta, dtheta = dyn.absolute_rows(q), dyn.absolute_rows(dq)
    sin, cos = zip(*(sincos(x) for x in theta), strict=True)
    return dyn.impact_rows(model, list(sin), list(cos), dtheta)


def strike_sole_x(model: BipedModel, gait: GaitSpec, key_poses, sincos=None):
    """x of the swing sole point at heel strike (key pose 3), m; shape batch.

    A separate one-sample computation (slicing it out of the per-sample
    arrays would cut XLA's loop in two).  ``sincos`` as in ``gait_terms``.
    """
    sincos = trig_sincos(gait.trig) if sincos is None else sincos
    q, _, _ = joint_rows(key_poses, gait, at=gait.strike_sample, model=model)
    sin = [sincos(t)[0] for t in dyn.absolute_rows(q)]
    _, _, l2, l3, l4, _ = dyn._lengths(model)
    return l3 * sin[0] + l4 * sin[1] - l4 * sin[3] - l3 * sin[4] - l2 * sin[5]


def gait_terms(
    model: BipedModel,
    gait: GaitSpec,
    key_poses,
    with_impact: bool = True,
    samples: tuple[int, ...] | None = None,
    dense: bool = False,
    rows: tuple[list, list, list] | None = None,
    sincos=None,
) -> GaitTerms:
    """Trajectory, dynamics, ZMP, support and constraint violations per sample.

    Args:
      key_poses: (K, 6) + batch joint angles in radians at the key poses; a
        trailing batch shape evaluates many gaits elementwise at once.
      with_impact: False leaves ``impact`` None (``strike_impact`` gives it).
      samples: only these sample indices (in this order) instead of all Ns;
        the arrays then have shape (len(samples),) + batch.
      dense: at the M = ``gait.check_points_per_step`` check points instead of
        the Ns samples (``samples`` then indexes check points), with the
        dense check's constraints ZM, GND and SOLE added to the violations.
      rows: ``joint_rows(key_poses, gait, samples=samples, dense=dense, model=model)``
        computed by the caller (the fused gradient differentiates in them).
      sincos: ``t -> (sin t, cos t)`` of the bodies' angles; None, the
        gait's (``GaitSpec.trig``: ``_linalg.trig_sincos``).  The fused
        gradient passes the stored variant (computed once and stored
        instead of copied into each loop of its reverse pass).
    """
    sincos = trig_sincos(gait.trig) if sincos is None else sincos
    dtype = key_poses.dtype
    # On the dense grid sample k is check point k * per; every index below
    # counts points of the grid in use.
    per = gait.checks_per_sample if dense else 1
    ns, ks = gait.num_samples * per, gait.strike_sample * per
    batch = key_poses.shape[2:]
    index = np.arange(ns) if samples is None else np.asarray(samples, dtype=int)
    sample_shape = (index.size,)
    # Everything per sample is a list of arrays (Ns,) + batch, one per joint
    # or body, so that XLA can fuse the whole computation into one loop
    # (docs/performance.md says what breaks that and what it costs).
    if rows is None:
        rows = joint_rows(key_poses, gait, samples=samples, dense=dense, model=model)
    q, dq, ddq = rows
    theta, dtheta, ddtheta = (dyn.absolute_rows(x) for x in (q, dq, ddq))
    sin, cos = (list(v) for v in zip(*(sincos(t) for t in theta), strict=True))

    chain = dyn.chain_rows(model, sin, cos, dtheta, ddtheta)

    def per_sample(values):
        return jnp.reshape(values, sample_shape + (1,) * len(batch))

    ds = per_sample(index >= ks)
    # Single support (samples before heel strike): open chain on the stance foot.
    # Double support: least internal force, FC2 (docs/model.md).  The solve
    # runs at every sample and a mask picks it: slicing out the double-support
    # samples and concatenating would cut XLA's loop in two.
    tau_ds, front = dyn.double_support_rows(model, chain.tau, sin, cos)
    zero = jnp.zeros((), dtype)
    tau = [jnp.where(ds, b, a) for a, b in zip(chain.tau, tau_ds, strict=True)]
    front = tuple(jnp.where(ds, f, zero) for f in front)
    front_fx, front_fz, front_my = front
    stance_fx, stance_fz = chain.fx - front_fx, chain.fz - front_fz
    marks = chain.marks
    sole_x, sole_z = marks["swing_sole"]
    x_front = sole_x * front_fz - (front_my + sole_z * front_fx)
    x_stance = chain.zmp_numerator - x_front  # x_cop * Fz of the stance foot

    cop_front = jnp.where(ds, x_front / _safe(front_fz), jnp.zeros((), dtype))

    impact = strike_impact(model, gait, key_poses, sincos) if with_impact else None

    # Support interval and desired ZMP (its middle line).
    la, lb = model.heel_length_m, model.toe_length_m
    heel_x, heel_z = marks["swing_heel"]
    toe_x, toe_z = marks["swing_toe"]
    lo = jnp.where(ds, jnp.minimum(-la, heel_x), -la + jnp.zeros((), dtype))
    hi = jnp.where(ds, jnp.maximum(lb, toe_x), lb + jnp.zeros((), dtype))
    x_zmp = chain.zmp_x

    # Constraint violations per sample.
    tol = gait.foothold_tolerance_m
    low_z = jnp.minimum(heel_z, toe_z)
    target_x = jnp.where(ds, gait.step_length_m, -gait.step_length_m)
    foothold = (
        _hinge(jnp.abs(sole_x - target_x) - tol)
        + _hinge(jnp.abs(heel_z) - tol)
        + _hinge(jnp.abs(toe_z) - tol)
    )
    apex = _hinge(jnp.abs(low_z - gait.swing_height_m) - gait.swing_height_tolerance_m)
    above = _hinge(-low_z)
    first = per_sample(index == 0)
    at_apex = per_sample(index == gait.apex_sample * per)
    gc1 = jnp.where(ds | first, foothold, jnp.where(at_apex, apex, above)) + _hinge(
        marks["hip"][1] - marks["torso_top"][1]
    )
    gc2 = sum(
        _hinge(getattr(model, f"{kind}_lower_rad") - qj)
        + _hinge(qj - getattr(model, f"{kind}_upper_rad"))
        for kind, qj in zip(JOINT_KIND, q, strict=True)
    )
    mu = model.friction_coefficient

    def cone(fx, fz):
        return _hinge(-fz) + _hinge(jnp.abs(fx) - mu * fz)

    fc1 = cone(stance_fx, stance_fz) + jnp.where(ds, cone(front_fx, front_fz), 0.0)
    fc2 = jnp.where(
        ds,
        _hinge(-la * stance_fz - x_stance)
        + _hinge(x_stance - lb * stance_fz)
        + _hinge(heel_x * front_fz - x_front)
        + _hinge(x_front - toe_x * front_fz),
        0.0,
    )
    vc = sum(_hinge(jnp.abs(v) - model.joint_speed_limit_rad_s) for v in dq)
    tc = sum(_hinge(jnp.abs(t) - model.torque_limit_nm) for t in tau)
    zc = _hinge(lo - x_zmp) + _hinge(x_zmp - hi)
    violations = dict(GC1=gc1, GC2=gc2, FC1=fc1, FC2=fc2, VC=vc, TC=tc, ZC=zc)
    slide = None
    if dense:
        # ZM: the margin is required on both sides (the nearer edge counts).
        margin = gait.zmp_margin_m
        violations["ZM"] = _hinge(lo + margin - x_zmp) + _hinge(x_zmp - (hi - margin))
        # GND: the stance foot is the base, flat on the ground by construction;
        # the swing foot's heel and toe must never go below it.
        violations["GND"] = _hinge(-heel_z - GROUND_ROUNDING_M) + _hinge(-toe_z - GROUND_ROUNDING_M)
        # SOLE: in double support the front sole stays on the ground (heel
        # and toe at most sole_tolerance_m above it; below it is GND) and
        # where it landed (sole point within sole_tolerance_m of its x at
        # heel strike).
        sole_tol = gait.sole_tolerance_m
        slide = sole_x - strike_sole_x(model, gait, key_poses, sincos)
        lift = _hinge(heel_z - sole_tol) + _hinge(toe_z - sole_tol)
        violations["SOLE"] = jnp.where(ds, lift + _hinge(jnp.abs(slide) - sole_tol), 0.0)
        # TP: the torso (body 2) within the limit of upright, both ways.
        violations["TP"] = _hinge(jnp.abs(theta[2]) - gait.torso_pitch_limit_rad)
    return GaitTerms(
        q=q,
        dq=dq,
        ddq=ddq,
        theta=theta,
        dtheta=dtheta,
        ddtheta=ddtheta,
        chain=chain,
        tau=tau,
        stance_f=(stance_fx, stance_fz),
        front_wrench=front,
        x_stance=x_stance,
        x_front=x_front,
        cop_front=cop_front,
        impact=impact,
        double_support=ds,
        support_lo=lo,
        support_hi=hi,
        violations=violations,
        front_sole_slide=slide,
    )


def constraint_margins(model: BipedModel, gait: GaitSpec, t: GaitTerms, key_poses) -> dict:
    """The dense check's constraints in signed form: margin >= 0 where satisfied.

    The same constraints as the violations of ``gait_terms(..., dense=True)``,
    each one-sided inequality as its own row, so that a constrained solver
    (``edaq_jax.search.polish``) sees a smooth function and its gradient instead of
    a hinge that is flat where the constraint holds.  At every point a
    constraint's violation is 0 exactly where all its rows are >= 0, and its
    largest row deficit max(-margin) never exceeds the violation
    (tests/test_polish.py keeps the two definitions in step); rows that do
    not apply at a point (the foothold box outside double support, the front
    foot's forces in single support) are +inf there.

    Args:
      t: ``gait_terms(model, gait, key_poses, dense=True)``.

    Returns:
      name -> list of arrays (M,) + batch, in the constraint's own unit (m,
      rad, N, N m, rad/s), in DENSE_CONSTRAINTS order.
    """
    if t.front_sole_slide is None:
        raise ValueError("constraint_margins: needs gait_terms(..., dense=True)")
    per = gait.checks_per_sample
    ns = gait.num_samples * per
    batch = key_poses.shape[2:]
    index = np.arange(ns)

    def per_sample(values):
        return jnp.reshape(values, (ns,) + (1,) * len(batch))

    ds = t.double_support
    inf = jnp.asarray(jnp.inf, key_poses.dtype)

    def only(mask, rows):
        return [jnp.where(mask, r, inf) for r in rows]

    def box(value, half_width):  # |value| <= half_width as two rows
        return [half_width - value, half_width + value]

    marks = t.chain.marks
    sole_x, _ = marks["swing_sole"]
    heel_x, heel_z = marks["swing_heel"]
    toe_x, toe_z = marks["swing_toe"]
    tol = gait.foothold_tolerance_m
    target_x = jnp.where(ds, gait.step_length_m, -gait.step_length_m)
    low_z = jnp.minimum(heel_z, toe_z)
    first = per_sample(index == 0)
    at_apex = per_sample(index == gait.apex_sample * per)
    other = ~(ds | first | at_apex)
    gc1 = (
        only(ds | first, box(sole_x - target_x, tol) + box(heel_z, tol) + box(toe_z, tol))
        + only(at_apex, box(low_z - gait.swing_height_m, gait.swing_height_tolerance_m))
        + only(other, [heel_z, toe_z])
        + [marks["torso_top"][1] - marks["hip"][1]]
    )
    gc2 = []
    for kind, qj in zip(JOINT_KIND, t.q, strict=True):
        gc2 += [qj - getattr(model, f"{kind}_lower_rad"), getattr(model, f"{kind}_upper_rad") - qj]
    mu = model.friction_coefficient
    stance_fx, stance_fz = t.stance_f
    front_fx, front_fz, _ = t.front_wrench
    fc1 = [stance_fz] + box(stance_fx, mu * stance_fz)
    fc1 += only(ds, [front_fz] + box(front_fx, mu * front_fz))
    la, lb = model.heel_length_m, model.toe_length_m
    fc2 = only(
        ds,
        [
            t.x_stance + la * stance_fz,
            lb * stance_fz - t.x_stance,
            t.x_front - heel_x * front_fz,
            toe_x * front_fz - t.x_front,
        ],
    )
    vc = [r for v in t.dq for r in box(v, model.joint_speed_limit_rad_s)]
    tc = [r for v in t.tau for r in box(v, model.torque_limit_nm)]
    x_zmp = t.chain.zmp_x
    zc = [x_zmp - t.support_lo, t.support_hi - x_zmp]
    margin = gait.zmp_margin_m
    zm = [x_zmp - t.support_lo - margin, t.support_hi - margin - x_zmp]
    gnd = [heel_z + GROUND_ROUNDING_M, toe_z + GROUND_ROUNDING_M]
    sole_tol = gait.sole_tolerance_m
    sole = only(ds, [sole_tol - heel_z, sole_tol - toe_z] + box(t.front_sole_slide, sole_tol))
    tp = box(t.theta[2], gait.torso_pitch_limit_rad)
    return dict(
        GC1=gc1, GC2=gc2, FC1=fc1, FC2=fc2, VC=vc, TC=tc, ZC=zc, ZM=zm, GND=gnd, SOLE=sole, TP=tp
    )


class CostTerms(NamedTuple):
    zmp_term: jnp.ndarray  # w_f-weighted normalised ZMP error, eq. (10) f_i
    torque_term: jnp.ndarray  # w_g-weighted normalised torque, eq. (10) g_i
    penalty_terms: dict  # name -> weighted penalty
    impact_term: jnp.ndarray
    cost: jnp.ndarray  # Phi of docs/model.md


def violation_scales(model: BipedModel, gait: GaitSpec) -> dict:
    """The scale each constraint's violation is divided by (docs/model.md).

    A violation of one scale is "as bad" for every constraint: the foothold
    tolerance for positions (GC1), 0.1 rad for joint limits (GC2), the
    robot's weight for forces (FC1) and weight x foot length for the double
    support moment (FC2), the speed and torque limits (VC, TC) and half a
    foot length for the ZMP (ZC); the dense check's ZMP margin (ZM) as ZC, its
    foot positions (GND, SOLE) as GC1, its torso pitch (TP) as GC2. The
    penalties of eq. (10) and the total normalised violation of
    feasibility-first selection both use them.
    """
    weight_n = model.total_mass_kg * model.gravity_m_s2
    return dict(
        GC1=gait.foothold_tolerance_m,
        GC2=0.1,
        FC1=weight_n,
        FC2=weight_n * model.foot_length_m,
        VC=model.joint_speed_limit_rad_s,
        TC=model.torque_limit_nm,
        ZC=model.foot_length_m / 2.0,
        ZM=model.foot_length_m / 2.0,
        GND=gait.foothold_tolerance_m,
        SOLE=gait.foothold_tolerance_m,
        TP=0.1,
    )


def normalized_violation(model: BipedModel, gait: GaitSpec, violations: dict) -> jnp.ndarray:
    """Total normalised violation per sample: sum of max(v, 0) / scale (NaN stays NaN)."""
    scales = violation_scales(model, gait)
    return sum(jnp.maximum(v, 0.0) / scales[k] for k, v in violations.items())


def _per_sample_cost(model: BipedModel, gait: GaitSpec, weights: CostWeights, t: GaitTerms):
    """Per-sample summands of eq. (10) and the penalties; Phi is their mean + impact.

    Returns (total, zmp, torque, penalties by name), each (Ns,) + batch.
    """
    weight_n = model.total_mass_kg * model.gravity_m_s2
    scales = violation_scales(model, gait)
    penalties = {k: weights.penalty(k) * (v / scales[k]) ** 2 for k, v in t.violations.items()}
    ref = weight_n * model.leg_length_m  # tau_ref (N m)
    mid, half = (t.support_lo + t.support_hi) / 2.0, (t.support_hi - t.support_lo) / 2.0
    zmp = weights.w_f * (jnp.abs(t.chain.zmp_x - mid) / half)  # eq. (10), f_i
    torque = weights.w_g * (sum(jnp.abs(x) for x in t.tau) / ref)  # g_i
    total = zmp + torque + sum(penalties.values())
    return total, zmp, torque, penalties


def _impact_term(model: BipedModel, weights: CostWeights, impact: dyn.Impact):
    ref = model.total_mass_kg * model.gravity_m_s2 * model.leg_length_m  # E_ref (J)
    return weights.impact * impact.energy_loss_j / ref


def cost_terms(model: BipedModel, gait: GaitSpec, weights: CostWeights, t: GaitTerms) -> CostTerms:
    """Eq. (10) plus penalties from the per-sample terms: means over the sample axis."""
    total, zmp, torque, penalties = _per_sample_cost(model, gait, weights, t)
    impact_term = _impact_term(model, weights, t.impact)
    return CostTerms(
        zmp_term=jnp.mean(zmp, axis=0),
        torque_term=jnp.mean(torque, axis=0),
        penalty_terms={k: jnp.mean(v, axis=0) for k, v in penalties.items()},
        impact_term=impact_term,
        cost=jnp.mean(total, axis=0) + impact_term,
    )


def evaluate_gait(model: BipedModel, gait: GaitSpec, weights: CostWeights, key_poses) -> GaitReport:
    """Evaluate one gait.

    Args:
      key_poses: (3, 6) joint angles in radians at the key poses.

    Returns:
      A ``GaitReport``; ``report.cost`` is Phi of docs/model.md (paper eq. 10).
    """
    dtype = key_poses.dtype
    t = gait_terms(model, gait, key_poses)
    d = gait_terms(model, gait, key_poses, with_impact=False, dense=True)
    # The cost on the grid the problem optimises on (GaitSpec.dense_cost).
    c = cost_terms(model, gait, weights, d._replace(impact=t.impact) if gait.dense_cost else t)

    def stack(rows):
        return jnp.stack(rows, axis=-1)

    kin = dyn.kinematics_from_rows(t.chain)
    stance_fx, stance_fz = t.stance_f
    front_fx, front_fz, _ = t.front_wrench
    lo, hi = t.support_lo, t.support_hi
    x_zmp = t.chain.zmp_x
    max_violation = {k: jnp.max(v) for k, v in t.violations.items()}
    satisfied = {k: v <= 0.0 for k, v in max_violation.items()}
    feasible = jnp.all(jnp.stack(list(satisfied.values())))
    dense_max = {k: jnp.max(v) for k, v in d.violations.items()}
    dense_satisfied = {k: v <= 0.0 for k, v in dense_max.items()}
    dense_margin = jnp.minimum(d.chain.zmp_x - d.support_lo, d.support_hi - d.chain.zmp_x)
    (_, heel_z), (_, toe_z) = d.chain.marks["swing_heel"], d.chain.marks["swing_toe"]
    low_z, high_z = jnp.minimum(heel_z, toe_z), jnp.maximum(heel_z, toe_z)
    ds = d.double_support
    # Keyword by keyword, as every report built from named fields reads.
    return GaitReport(
        times_s=gait.sample_times().astype(dtype),
        q=stack(t.q),
        dq=stack(t.dq),
        ddq=stack(t.ddq),
        theta=stack(t.theta),
        dtheta=stack(t.dtheta),
        ddtheta=stack(t.ddtheta),
        link_pos=kin.link_pos,
        hip=kin.hip,
        torso_top=kin.torso_top,
        swing_ankle=kin.swing_ankle,
        swing_sole=kin.swing_sole,
        swing_heel=kin.swing_heel,
        swing_toe=kin.swing_toe,
        tau=stack(t.tau),
        zmp_x=x_zmp,
        zmp_desired_x=(lo + hi) / 2.0,
        support_lo=lo,
        support_hi=hi,
        double_support=t.double_support,
        foot_force=jnp.stack(
            [jnp.stack([stance_fx, stance_fz], -1), jnp.stack([front_fx, front_fz], -1)], axis=1
        ),
        foot_cop_x=jnp.stack([t.x_stance / _safe(stance_fz), t.cop_front], axis=1),
        front_wrench=stack(list(t.front_wrench)),
        impact_dtheta_plus=t.impact.dtheta_plus,
        impact_impulse=t.impact.impulse,
        impact_energy_loss_j=t.impact.energy_loss_j,
        violations=t.violations,
        max_violation=max_violation,
        satisfied=satisfied,
        feasible=feasible,
        zmp_term=c.zmp_term,
        torque_term=c.torque_term,
        penalty_terms=c.penalty_terms,
        impact_term=c.impact_term,
        cost=c.cost,
        zmp_margin_m=jnp.minimum(x_zmp - lo, hi - x_zmp),
        dense_times_s=gait.check_times().astype(dtype),
        dense_zmp_x=d.chain.zmp_x,
        dense_zmp_margin_m=dense_margin,
        dense_violations=d.violations,
        dense_max_violation=dense_max,
        dense_satisfied=dense_satisfied,
        dense_feasible=jnp.all(jnp.stack(list(dense_satisfied.values()))),
        dense_zmp_margin_min_m=jnp.min(dense_margin),
        dense_foot_height_min_m=jnp.min(low_z),
        dense_front_sole_lift_m=jnp.max(jnp.where(ds, high_z, -jnp.inf)),
        dense_front_sole_sink_m=jnp.maximum(jnp.max(jnp.where(ds, -low_z, -jnp.inf)), 0.0),
        dense_front_sole_slide_m=jnp.max(jnp.where(ds, jnp.abs(d.front_sole_slide), -jnp.inf)),
    )


def population_cost_and_aux(model: BipedModel, gait: GaitSpec, weights: CostWeights, batch):
    """Costs (N,) and EDA_Q's aux of a batch (N, 3, 6) of gaits, in one pass.

    The same ``gait_terms`` and per-sample cost as ``evaluate_gait``, with
    the population as the trailing axis of every per-sample array, so each
    elementwise loop runs over the population.  The whole per-sample
    computation is one elementwise loop with one stored output (the cost
    summand, its sign bit marking violated constraints), reduced to the cost
    and the feasibility flag; the key-pose torques and ZMP errors come from
    the same terms at the three key-pose samples.  Tests check it against
    ``jax.vmap(evaluate_gait)``.
    """
    leaves, treedef = jax.tree_util.tree_flatten((model, gait, weights))
    return _population_flat(treedef, tuple(leaves), batch)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _population_flat(treedef, leaves, batch):
    # Flat leaves, so that derivatives never rebuild a model out of tangents.
    model, gait, weights = jax.tree_util.tree_unflatten(treedef, leaves)
    return _population_fused(model, gait, weights, batch)


def _population_fused(model: BipedModel, gait: GaitSpec, weights: CostWeights, batch):
    dtype = batch.dtype
    dense = gait.dense_cost
    ns = gait.check_points_per_step if dense else gait.num_samples
    key_poses = jnp.transpose(batch, (1, 2, 0))
    t = gait_terms(model, gait, key_poses, with_impact=False, dense=dense)
    total, _, _, _ = _per_sample_cost(model, gait, weights, t)
    worst = functools.reduce(jnp.maximum, t.violations.values())
    # One stored array per sample and gait, computed by one elementwise loop
    # that XLA vectorises over the population: the cost summand (>= 0), its
    # sign bit set where a constraint is violated (-0.0 included) and NaN
    # where a violation is NaN.  Two small reductions of it give the cost and
    # the feasibility flag.  (A reduction that takes the per-sample work into
    # its own loop, as this pass did before, runs that work unvectorised.)
    nan = jnp.asarray(jnp.nan, dtype)
    signed = jnp.where(worst > 0.0, -total, jnp.where(worst <= 0.0, total, nan))
    signed = jnp.broadcast_to(signed, (ns,) + batch.shape[:1])
    # Stored once (with a zero row that adds nothing to either reduction):
    # otherwise XLA computes it again in each of the two reductions.
    stored = stored_with_zero_row(signed)
    summed = jnp.sum(jnp.abs(stored), axis=0)
    feasible = ~jnp.any(jnp.signbit(stored) | jnp.isnan(stored), axis=0)
    # The key-pose torques and ZMP errors (EDA_Q's rewards) from the same
    # terms evaluated at the key-pose samples alone, taken out as masked sums
    # of one variadic reduction over those samples: XLA then computes them in
    # one loop (as separate outputs, each would recompute the chain; as a
    # slice of the loop above, a second loop would recompute that loop).
    keys = gait.key_pose_samples
    nk = len(keys)
    k = gait_terms(model, gait, key_poses, with_impact=False, samples=keys)
    zmp_error = jnp.abs(k.chain.zmp_x - (k.support_lo + k.support_hi) / 2.0)
    zero = jnp.zeros((), dtype)
    picked = []
    for i in range(nk):
        mask = np.reshape(np.arange(nk) == i, (nk, 1))
        picked += [jnp.where(mask, x, zero) for x in (*k.tau, zmp_error)]
    picked = tuple(jnp.broadcast_to(x, (nk,) + batch.shape[:1]) for x in picked)
    sums = jax.lax.reduce(
        picked,
        (zero,) * len(picked),
        lambda a, b: tuple(x + y for x, y in zip(a, b, strict=True)),
        (0,),
    )
    per_key = jnp.stack(sums).reshape(nk, 7, -1)  # (key pose, 6 torques + ZMP error, N)
    # The impact term only when it is weighted (the paper's weight is 0): XLA
    # splits the 6 x 6 impact solve into many small loops, each recomputing
    # its inputs, which would cost about as much as everything else.
    impact = jax.lax.cond(
        weights.impact != 0.0,
        lambda k: _impact_term(model, weights, strike_impact(model, gait, k)),
        lambda k: jnp.zeros(k.shape[2:], dtype),
        key_poses,
    )
    # Feasibility-first selection's measure; XLA drops it when no strategy reads it.
    violation = jnp.mean(normalized_violation(model, gait, t.violations), axis=0)
    aux = {
        "key_pose_torque_nm": per_key[:, :6].transpose(2, 0, 1),
        "key_pose_zmp_error_m": per_key[:, 6].T,
        "feasible": feasible,
        "violation": jnp.broadcast_to(violation, batch.shape[:1]),
    }
    return summed / ns + impact, aux


def gait_cost_and_aux(model: BipedModel, gait: GaitSpec, weights: CostWeights, key_poses):
    """(cost, aux) of one gait from its report; aux as ``population_cost_and_aux``'s."""
    report = evaluate_gait(model, gait, weights, key_poses)
    aux = key_pose_aux(report, gait)
    violations = report.dense_violations if gait.dense_cost else report.violations
    aux["violation"] = jnp.mean(normalized_violation(model, gait, violations))
    return report.cost, aux


def _vmapped_cost_and_aux(model, gait, weights, batch):
    return jax.vmap(gait_cost_and_aux, in_axes=(None, None, None, 0))(model, gait, weights, batch)


@_population_flat.defjvp
def _population_flat_jvp(treedef, primals, tangents):
    # The key-pose values' variadic reduction has no derivative rule (and the
    # cost's sign-bit encoding none worth having); the derivative is that of
    # the same cost written per gait and vmapped (equal values, tested).
    def reference(leaves, batch):
        return _vmapped_cost_and_aux(*jax.tree_util.tree_unflatten(treedef, leaves), batch)

    _, tangent_out = jax.jvp(reference, primals, tangents)
    return _population_flat(treedef, *primals), tangent_out


def constraint_summary(max_violation: dict, satisfied: dict, names: tuple[str, ...]) -> dict:
    """name -> {"max_violation": float, "satisfied": bool} (result.json's constraint tables)."""
    return {
        name: {"max_violation": float(max_violation[name]), "satisfied": bool(satisfied[name])}
        for name in names
    }


def dense_summary(report: GaitReport) -> dict:
    """The dense check of one report as plain Python numbers (for result.json and tables)."""
    return {
        "check_points_per_step": int(np.shape(report.dense_times_s)[0]),
        "feasible": bool(report.dense_feasible),
        "constraints": constraint_summary(
            report.dense_max_violation, report.dense_satisfied, DENSE_CONSTRAINTS
        ),
        "zmp_margin_min_m": float(report.dense_zmp_margin_min_m),
        "foot_height_min_m": float(report.dense_foot_height_min_m),
        "front_sole_lift_m": float(report.dense_front_sole_lift_m),
        "front_sole_sink_m": float(report.dense_front_sole_sink_m),
        "front_sole_slide_m": float(report.dense_front_sole_slide_m),
    }


def key_pose_aux(report: GaitReport, gait: GaitSpec) -> dict:
    """What EDA_Q's rewards need (eq. 16-17) and the feasibility flag."""
    ks = np.asarray(gait.key_pose_samples)
    return {
        "key_pose_torque_nm": report.tau[ks],
        "key_pose_zmp_error_m": jnp.abs(report.zmp_x[ks] - report.zmp_desired_x[ks]),
        # Feasibility by the check the cost optimises against.
        "feasible": report.dense_feasible if gait.dense_cost else report.feasible,
    }
