"""ZMP, support region, constraints and the cost of one gait (paper III, IV).

``evaluate_gait`` is the single source of truth: key poses -> spline ->
dynamics -> ZMP -> constraint violations -> the cost of eq. (10) with the
normalisation and penalties of docs/model.md.  A population is one
``jax.vmap`` of it, in problem.py.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax import dynamics as dyn
from edaq_jax._pytree import pytree_dataclass
from edaq_jax.gait import GaitSpec, joint_trajectory
from edaq_jax.model import JOINT_KIND, BipedModel, _check_finite, _from_dict, _is_concrete

CONSTRAINTS = ("GC1", "GC2", "FC1", "FC2", "VC", "TC", "ZC")


@pytree_dataclass
class CostWeights:
    """Weights of the cost terms: paper eq. (10) plus constraint penalties."""

    w_f: float = 0.5  # ZMP error term
    w_g: float = 0.5  # torque term
    gc1: float = 100.0
    gc2: float = 100.0
    fc1: float = 100.0
    fc2: float = 100.0
    vc: float = 100.0
    tc: float = 100.0
    zc: float = 100.0
    impact: float = 0.0  # kinetic energy lost at heel strike; 0 in the paper preset

    def __post_init__(self) -> None:
        values = {k: getattr(self, k) for k in self.__dataclass_fields__}
        if not all(_is_concrete(v) and jnp.ndim(v) == 0 for v in values.values()):
            return
        for k, v in values.items():
            x = _check_finite("CostWeights", k, v)
            if x < 0.0:
                raise ValueError(f"CostWeights.{k} = {x!r}: must be >= 0")

    @classmethod
    def paper(cls) -> CostWeights:
        return cls()

    @classmethod
    def from_dict(cls, fields: dict[str, Any]) -> CostWeights:
        return _from_dict(cls, cls.paper(), fields)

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


def _hinge(x):
    return jnp.maximum(x, 0.0)


def _safe(x):
    return dyn._safe_denominator(x)


def evaluate_gait(model: BipedModel, gait: GaitSpec, weights: CostWeights, key_poses) -> GaitReport:
    """Evaluate one gait.

    Args:
      key_poses: (3, 6) joint angles in radians at the key poses.

    Returns:
      A ``GaitReport``; ``report.cost`` is Phi of docs/model.md (paper eq. 10).
    """
    dtype = key_poses.dtype
    ns, ks = gait.num_samples, gait.strike_sample
    q, dq, ddq = joint_trajectory(key_poses, gait)
    theta, dtheta, ddtheta = (dyn.joint_to_absolute(x) for x in (q, dq, ddq))

    chain = dyn.chain_dynamics(model, theta, dtheta, ddtheta)
    kin = chain.kinematics
    # Single support (samples before heel strike): open chain on the stance foot.
    # Double support: least internal force, FC2 (docs/model.md).
    tau_ds, front = dyn.double_support_from_chain(
        model, chain.tau[ks:], chain.sin[ks:], chain.cos[ks:]
    )
    tau = jnp.concatenate([chain.tau[:ks], tau_ds])
    front_wrench = jnp.concatenate([jnp.zeros((ks, 3), dtype), front])
    force = chain.force  # (Ns, 2) total
    front_f = front_wrench[:, :2]
    stance_f = force - front_f
    sole = kin.swing_sole
    x_front = sole[:, 0] * front_f[:, 1] - (front_wrench[:, 2] + sole[:, 1] * front_f[:, 0])
    x_stance = chain.zmp_numerator - x_front  # x_cop * Fz of the stance foot
    foot_force = jnp.stack([stance_f, front_f], axis=1)
    cop_front = jnp.where(
        jnp.arange(ns) >= ks, x_front / _safe(front_f[:, 1]), jnp.zeros((), dtype)
    )
    foot_cop_x = jnp.stack([x_stance / _safe(stance_f[:, 1]), cop_front], axis=1)

    impact = dyn.impact_map(model, theta[ks], dtheta[ks])

    # Support interval and desired ZMP (its middle line).
    la, lb = model.heel_length_m, model.toe_length_m
    ds = jnp.arange(ns) >= ks
    heel_x, toe_x = kin.swing_heel[:, 0], kin.swing_toe[:, 0]
    lo = jnp.where(ds, jnp.minimum(-la, heel_x), -la + jnp.zeros((), dtype))
    hi = jnp.where(ds, jnp.maximum(lb, toe_x), lb + jnp.zeros((), dtype))
    mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    x_zmp = chain.zmp_x

    # Constraint violations per sample.
    tol = gait.foothold_tolerance_m
    low_z = jnp.minimum(kin.swing_heel[:, 1], kin.swing_toe[:, 1])
    target_x = jnp.where(ds, gait.step_length_m, -gait.step_length_m)
    foothold = (
        _hinge(jnp.abs(sole[:, 0] - target_x) - tol)
        + _hinge(jnp.abs(kin.swing_heel[:, 1]) - tol)
        + _hinge(jnp.abs(kin.swing_toe[:, 1]) - tol)
    )
    apex = _hinge(jnp.abs(low_z - gait.swing_height_m) - gait.swing_height_tolerance_m)
    above = _hinge(-low_z)
    idx = jnp.arange(ns)
    gc1 = jnp.where(
        ds | (idx == 0), foothold, jnp.where(idx == gait.apex_sample, apex, above)
    ) + _hinge(kin.hip[:, 1] - kin.torso_top[:, 1])
    lower = jnp.stack([jnp.asarray(getattr(model, f"{k}_lower_rad"), dtype) for k in JOINT_KIND])
    upper = jnp.stack([jnp.asarray(getattr(model, f"{k}_upper_rad"), dtype) for k in JOINT_KIND])
    gc2 = jnp.sum(_hinge(lower - q) + _hinge(q - upper), axis=-1)
    mu = model.friction_coefficient

    def cone(fx, fz):
        return _hinge(-fz) + _hinge(jnp.abs(fx) - mu * fz)

    fc1 = cone(stance_f[:, 0], stance_f[:, 1]) + jnp.where(
        ds, cone(front_f[:, 0], front_f[:, 1]), 0.0
    )
    fc2 = jnp.where(
        ds,
        _hinge(-la * stance_f[:, 1] - x_stance)
        + _hinge(x_stance - lb * stance_f[:, 1])
        + _hinge(heel_x * front_f[:, 1] - x_front)
        + _hinge(x_front - toe_x * front_f[:, 1]),
        0.0,
    )
    vc = jnp.sum(_hinge(jnp.abs(dq) - model.joint_speed_limit_rad_s), axis=-1)
    tc = jnp.sum(_hinge(jnp.abs(tau) - model.torque_limit_nm), axis=-1)
    zc = _hinge(lo - x_zmp) + _hinge(x_zmp - hi)
    violations = dict(GC1=gc1, GC2=gc2, FC1=fc1, FC2=fc2, VC=vc, TC=tc, ZC=zc)

    weight_n = model.total_mass_kg * model.gravity_m_s2
    scales = dict(
        GC1=tol,
        GC2=0.1,
        FC1=weight_n,
        FC2=weight_n * model.foot_length_m,
        VC=model.joint_speed_limit_rad_s,
        TC=model.torque_limit_nm,
        ZC=model.foot_length_m / 2.0,
    )
    penalty_terms = {
        k: weights.penalty(k) * jnp.mean((v / scales[k]) ** 2) for k, v in violations.items()
    }
    ref = weight_n * model.leg_length_m  # tau_ref (N m) and E_ref (J)
    zmp_term = weights.w_f * jnp.mean(jnp.abs(x_zmp - mid) / half)  # eq. (10), f_i
    torque_term = weights.w_g * jnp.mean(jnp.sum(jnp.abs(tau), axis=-1)) / ref  # g_i
    impact_term = weights.impact * impact.energy_loss_j / ref
    cost = zmp_term + torque_term + impact_term + sum(penalty_terms.values())

    max_violation = {k: jnp.max(v) for k, v in violations.items()}
    satisfied = {k: v <= 0.0 for k, v in max_violation.items()}
    feasible = jnp.all(jnp.stack(list(satisfied.values())))
    return GaitReport(
        times_s=gait.sample_times().astype(dtype),
        q=q,
        dq=dq,
        ddq=ddq,
        theta=theta,
        dtheta=dtheta,
        ddtheta=ddtheta,
        link_pos=kin.link_pos,
        hip=kin.hip,
        torso_top=kin.torso_top,
        swing_ankle=kin.swing_ankle,
        swing_sole=sole,
        swing_heel=kin.swing_heel,
        swing_toe=kin.swing_toe,
        tau=tau,
        zmp_x=x_zmp,
        zmp_desired_x=mid,
        support_lo=lo,
        support_hi=hi,
        double_support=ds,
        foot_force=foot_force,
        foot_cop_x=foot_cop_x,
        front_wrench=front_wrench,
        impact_dtheta_plus=impact.dtheta_plus,
        impact_impulse=impact.impulse,
        impact_energy_loss_j=impact.energy_loss_j,
        violations=violations,
        max_violation=max_violation,
        satisfied=satisfied,
        feasible=feasible,
        zmp_term=zmp_term,
        torque_term=torque_term,
        penalty_terms=penalty_terms,
        impact_term=impact_term,
        cost=cost,
        zmp_margin_m=jnp.minimum(x_zmp - lo, hi - x_zmp),
    )


def key_pose_aux(report: GaitReport, gait: GaitSpec) -> dict:
    """What EDA_Q's rewards need (eq. 16-17) and the feasibility flag."""
    ks = np.asarray(gait.key_pose_samples)
    return {
        "key_pose_torque_nm": report.tau[ks],
        "key_pose_zmp_error_m": jnp.abs(report.zmp_x[ks] - report.zmp_desired_x[ks]),
        "feasible": report.feasible,
    }
