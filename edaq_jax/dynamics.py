"""Kinematics and dynamics of the planar biped (paper section II-A, III).

Pure functions of one sample: absolute body angles ``theta`` (6,) of bodies
1..6 (stance shank, stance thigh, torso, swing thigh, swing shank, swing
foot; the stance foot, body 0, is flat on the ground, theta_0 = 0) and their
rates.  Conventions are in docs/model.md.  Every link centre is a linear
combination p_i = sum_b A_ib e(theta_b) + B_ib f(theta_b) of the bodies' up
and forward directions e = (sin, cos), f = (cos, -sin), so positions,
accelerations and Jacobians share one sin/cos per body.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax._linalg import cho_solve_spd
from edaq_jax.model import BipedModel

NUM_LINKS = 9
# The ZMP divides by the total normal force Fz, floored at this fraction of
# the robot's weight.  Below it the feet are all but unloaded (FC1 reports a
# lift-off when Fz < 0) and the true ZMP runs off towards infinity, which
# would make the cost ill-conditioned (float32 loses every digit) and its
# gradient explode; with the floor x_zmp stays finite and N / Fz well
# conditioned.  Realistic gaits have Fz near the weight and never reach it.
ZMP_FORCE_FLOOR_FRACTION = 0.01
NUM_BODIES = 7
# Body of each link: plates and ankle blocks are welded to their feet.
LINK_BODY = (0, 0, 1, 2, 3, 4, 5, 6, 6)
LINK_NAMES = (
    "stance_foot",
    "stance_ankle_block",
    "stance_shank",
    "stance_thigh",
    "torso",
    "swing_thigh",
    "swing_shank",
    "swing_ankle_block",
    "swing_foot",
)

# q = D theta (docs/model.md, "Joint angles").
JOINT_FROM_ABSOLUTE = np.array(
    [
        [1, 0, 0, 0, 0, 0],
        [1, -1, 0, 0, 0, 0],
        [0, -1, 1, 0, 0, 0],
        [0, 0, 1, -1, 0, 0],
        [0, 0, 0, -1, 1, 0],
        [0, 0, 0, 0, 1, -1],
    ],
    dtype=np.float64,
)
ABSOLUTE_FROM_JOINT = np.linalg.inv(JOINT_FROM_ABSOLUTE)
# tau = D^-T Q_theta.
TORQUE_FROM_GENERALIZED = np.linalg.inv(JOINT_FROM_ABSOLUTE).T


def joint_to_absolute(q):
    """Joint angles q (..., 6) -> absolute body angles theta (..., 6); also for rates."""
    return q @ jnp.asarray(ABSOLUTE_FROM_JOINT.T, dtype=q.dtype)


def absolute_to_joint(theta):
    """Absolute body angles theta (..., 6) -> joint angles q (..., 6); also for rates."""
    return theta @ jnp.asarray(JOINT_FROM_ABSOLUTE.T, dtype=theta.dtype)


def _lengths(model: BipedModel):
    return (
        model.heel_length_m,
        model.toe_length_m,
        model.ankle_height_m,
        model.shank_length_m,
        model.thigh_length_m,
        model.torso_length_m,
    )


def link_coefficients(model: BipedModel, dtype=jnp.float32):
    """(A, B), each (9, 7): link centre i = sum_b A_ib e(theta_b) + B_ib f(theta_b)."""
    la, lb, l2, l3, l4, l5 = _lengths(model)
    z = jnp.zeros((), dtype)
    off = (lb - la) / 2.0 + z  # plate midpoint ahead of the sole point
    a_rows = [
        [z, z, z, z, z, z, z],
        [l2 / 2 + z, z, z, z, z, z, z],
        [l2 + z, l3 / 2 + z, z, z, z, z, z],
        [l2 + z, l3 + z, l4 / 2 + z, z, z, z, z],
        [l2 + z, l3 + z, l4 + z, l5 / 2 + z, z, z, z],
        [l2 + z, l3 + z, l4 + z, z, -l4 / 2 + z, z, z],
        [l2 + z, l3 + z, l4 + z, z, -l4 + z, -l3 / 2 + z, z],
        [l2 + z, l3 + z, l4 + z, z, -l4 + z, -l3 + z, -l2 / 2 + z],
        [l2 + z, l3 + z, l4 + z, z, -l4 + z, -l3 + z, -l2 + z],
    ]
    b_rows = [[z] * 7 for _ in range(9)]
    b_rows[0][0] = off
    b_rows[8][6] = off
    a = jnp.stack([jnp.stack(r) for r in a_rows])
    b = jnp.stack([jnp.stack(r) for r in b_rows])
    return a, b


def link_masses(model: BipedModel, dtype=jnp.float32):
    """(9,) link masses in kg."""
    m = (
        model.foot_mass_kg,
        model.ankle_mass_kg,
        model.shank_mass_kg,
        model.thigh_mass_kg,
        model.torso_mass_kg,
        model.thigh_mass_kg,
        model.shank_mass_kg,
        model.ankle_mass_kg,
        model.foot_mass_kg,
    )
    return jnp.stack([jnp.asarray(x, dtype) for x in m])


def link_inertias(model: BipedModel, dtype=jnp.float32):
    """(9,) rod inertias m L^2 / 12 about each link centre (pitch axis), kg m^2."""
    la, lb, l2, l3, l4, l5 = _lengths(model)
    lengths = (la + lb, l2, l3, l4, l5, l4, l3, l2, la + lb)
    m = link_masses(model, dtype)
    return m * jnp.stack([jnp.asarray(x, dtype) for x in lengths]) ** 2 / 12.0


def _with_base(x):
    """Prepend body 0 (the stance foot: angle, rate and acceleration 0)."""
    return jnp.concatenate([jnp.zeros((1,), x.dtype), x])


class Kinematics(NamedTuple):
    """Positions (m) of one configuration, all (2,) as (x, z) unless noted."""

    link_pos: jnp.ndarray  # (9, 2) link centres
    hip: jnp.ndarray
    torso_top: jnp.ndarray
    stance_knee: jnp.ndarray
    swing_knee: jnp.ndarray
    swing_ankle: jnp.ndarray
    swing_sole: jnp.ndarray  # sole point below the swing ankle, C_w
    swing_heel: jnp.ndarray
    swing_toe: jnp.ndarray


def _directions(theta_all):
    s, c = jnp.sin(theta_all), jnp.cos(theta_all)
    e = jnp.stack([s, c], axis=-1)  # up
    f = jnp.stack([c, -s], axis=-1)  # forward
    return e, f


def landmarks(model: BipedModel, e, f, link_pos) -> Kinematics:
    """Joint and foot landmarks from the bodies' directions e, f (7, 2)."""
    la, lb, l2, l3, l4, l5 = _lengths(model)
    ankle_s = l2 * e[0]
    knee_s = ankle_s + l3 * e[1]
    hip = knee_s + l4 * e[2]
    knee_w = hip - l4 * e[4]
    ankle_w = knee_w - l3 * e[5]
    sole_w = ankle_w - l2 * e[6]
    return Kinematics(
        link_pos=link_pos,
        hip=hip,
        torso_top=hip + l5 * e[3],
        stance_knee=knee_s,
        swing_knee=knee_w,
        swing_ankle=ankle_w,
        swing_sole=sole_w,
        swing_heel=sole_w - la * f[6],
        swing_toe=sole_w + lb * f[6],
    )


def forward_kinematics(model: BipedModel, theta) -> Kinematics:
    """Link centres and landmarks of one configuration; theta (6,) rad."""
    e, f = _directions(_with_base(theta))
    a, b = link_coefficients(model, theta.dtype)
    return landmarks(model, e, f, a @ e + b @ f)


class LinkMotion(NamedTuple):
    """Second-order kinematics of one sample."""

    pos: jnp.ndarray  # (9, 2) link centres
    acc: jnp.ndarray  # (9, 2) link-centre accelerations
    theta_all: jnp.ndarray  # (7,) absolute body angles incl. the stance foot
    ddtheta_all: jnp.ndarray  # (7,)
    e: jnp.ndarray  # (7, 2) body up directions
    f: jnp.ndarray  # (7, 2) body forward directions


def link_motion(model: BipedModel, theta, dtheta, ddtheta) -> LinkMotion:
    """Link-centre positions and accelerations (m, m/s^2) of one sample."""
    th, dth, ddth = _with_base(theta), _with_base(dtheta), _with_base(ddtheta)
    e, f = _directions(th)
    a, b = link_coefficients(model, theta.dtype)
    # d2/dt2 e = th'' f - th'^2 e ;  d2/dt2 f = -th'' e - th'^2 f
    w2 = (dth**2)[:, None]
    dde = ddth[:, None] * f - w2 * e
    ddf = -ddth[:, None] * e - w2 * f
    return LinkMotion(a @ e + b @ f, a @ dde + b @ ddf, th, ddth, e, f)


def _gravity_vector(model: BipedModel, dtype):
    return jnp.stack([jnp.zeros((), dtype), jnp.asarray(model.gravity_m_s2, dtype)])


def body_inertias(model: BipedModel, dtype=jnp.float32):
    """(7,) pitch inertia of each body about its link centres, summed over its links."""
    i_link = link_inertias(model, dtype)
    onehot = jnp.asarray(np.eye(NUM_BODIES)[list(LINK_BODY)], dtype)  # (9, 7)
    return i_link @ onehot


def generalized_forces_from_motion(model: BipedModel, motion: LinkMotion):
    """Q_theta (6,) for bodies 1..6 given the link motion (d'Alembert)."""
    dtype = motion.acc.dtype
    a, b = link_coefficients(model, dtype)
    m = link_masses(model, dtype)
    mw = m[:, None] * (motion.acc + _gravity_vector(model, dtype))  # (9, 2)
    # dp_i/dtheta_b = A_ib f_b - B_ib e_b
    q = jnp.sum(motion.f * (a.T @ mw), axis=-1) - jnp.sum(motion.e * (b.T @ mw), axis=-1)
    q = q + body_inertias(model, dtype) * motion.ddtheta_all
    return q[1:]


def generalized_forces(model: BipedModel, theta, dtheta, ddtheta):
    """Q_theta (6,) = M theta'' + C theta' + G in absolute coordinates, N m."""
    return generalized_forces_from_motion(model, link_motion(model, theta, dtheta, ddtheta))


def inverse_dynamics(model: BipedModel, theta, dtheta, ddtheta):
    """Joint torques tau (6,) in N m, single support (stance foot fixed)."""
    q = generalized_forces(model, theta, dtheta, ddtheta)
    return q @ jnp.asarray(TORQUE_FROM_GENERALIZED.T, q.dtype)


def link_jacobians(model: BipedModel, theta):
    """(9, 7, 2): d p_i / d theta_b for the link centres (body 0 included)."""
    e, f = _directions(_with_base(theta))
    a, b = link_coefficients(model, theta.dtype)
    return a[:, :, None] * f[None] - b[:, :, None] * e[None]


def mass_matrix(model: BipedModel, theta):
    """(6, 6) mass matrix in absolute coordinates (bodies 1..6), kg m^2."""
    jac = link_jacobians(model, theta)[:, 1:]  # (9, 6, 2)
    m = link_masses(model, theta.dtype)
    mm = jnp.einsum("i,ibk,ick->bc", m, jac, jac)
    return mm + jnp.diag(body_inertias(model, theta.dtype)[1:])


def swing_sole_jacobian(model: BipedModel, theta):
    """(3, 6): d(C_w,x, C_w,z, theta_6) / d theta, the front-foot contact Jacobian."""
    _, _, l2, l3, l4, _ = _lengths(model)
    _, f = _directions(_with_base(theta))
    dt = theta.dtype
    z = jnp.zeros((), dt)
    coef = jnp.stack([jnp.asarray(x, dt) for x in (l3, l4, z, -l4, -l3, -l2)])
    pos_rows = (coef[:, None] * f[1:]).T  # (2, 6)
    angle_row = jnp.asarray([[0, 0, 0, 0, 0, 1]], dt)
    return jnp.concatenate([pos_rows, angle_row], axis=0)


class GroundWrench(NamedTuple):
    """Total ground reaction on the robot and the ZMP of one sample."""

    force: jnp.ndarray  # (2,) Fx, Fz in N
    zmp_x: jnp.ndarray  # () m
    zmp_numerator: jnp.ndarray  # () x_zmp * Fz, N m: defined even when Fz -> 0


def ground_wrench(model: BipedModel, motion: LinkMotion) -> GroundWrench:
    """Sum of ground reactions = momentum rate + weight; ZMP by paper eq. (8)."""
    dtype = motion.acc.dtype
    m = link_masses(model, dtype)
    w = motion.acc + _gravity_vector(model, dtype)
    mw = m[:, None] * w
    force = jnp.sum(mw, axis=0)
    i_link = link_inertias(model, dtype)
    ddth_link = motion.ddtheta_all[jnp.asarray(LINK_BODY)]
    x, z = motion.pos[:, 0], motion.pos[:, 1]
    # eq. (8), planar: sum m (z'' + g) x - sum m x'' z - sum I theta''
    num = jnp.sum(mw[:, 1] * x) - jnp.sum(mw[:, 0] * z) - jnp.sum(i_link * ddth_link)
    return GroundWrench(force, num / _zmp_denominator(model, force[1]), num)


def _zmp_denominator(model: BipedModel, fz):
    """Fz floored at ZMP_FORCE_FLOOR_FRACTION of the weight (see the constant)."""
    weight = model.gravity_m_s2 * model.total_mass_kg
    return jnp.maximum(fz, ZMP_FORCE_FLOOR_FRACTION * weight)


def _safe_denominator(x):
    """x away from 0 with its sign kept: keeps a free-falling sample finite."""
    tiny = jnp.asarray(1e-6, x.dtype)
    return jnp.where(jnp.abs(x) < tiny, jnp.where(x < 0, -tiny, tiny), x)


def zmp_x(model: BipedModel, theta, dtheta, ddtheta):
    """ZMP x (m) of one sample, paper eq. (8)."""
    return ground_wrench(model, link_motion(model, theta, dtheta, ddtheta)).zmp_x


def double_support_torques(model: BipedModel, theta, generalized):
    """Minimum-norm joint torques and front-foot wrench in double support (FC2).

    Solves D^T tau + J_c^T lambda = Q_theta for the lambda = (Fx, Fz, My) on
    the front foot at its sole point that minimises |tau|^2.

    Returns:
      tau: (6,) N m; wrench: (3,) N, N, N m.
    """
    t_from_q = jnp.asarray(TORQUE_FROM_GENERALIZED, theta.dtype)
    jc = swing_sole_jacobian(model, theta)
    a = t_from_q @ jc.T  # (6, 3)
    b = t_from_q @ generalized  # (6,)
    wrench = cho_solve_spd(a.T @ a, a.T @ b)
    return b - a @ wrench, wrench


class Impact(NamedTuple):
    """Landing impact (Grizzle, Abba, Plestan 2001) at heel strike."""

    dtheta_plus: jnp.ndarray  # (6,) post-impact absolute rates, rad/s
    impulse: jnp.ndarray  # (3,) on the front foot: N s, N s, N m s
    energy_loss_j: jnp.ndarray  # () kinetic energy lost, J (>= 0)


def impact_map(model: BipedModel, theta, dtheta_minus) -> Impact:
    """Post-impact velocity with the front foot stopped and the stance foot held.

    Solves [M, -J^T; J, 0] [theta'+; F] = [M theta'-; 0] in closed form:
    F = -(J M^-1 J^T)^-1 J theta'-, theta'+ = theta'- + M^-1 J^T F.
    """
    mm = mass_matrix(model, theta)
    jc = swing_sole_jacobian(model, theta)
    minv_jt = cho_solve_spd(mm, jc.T)  # (6, 3)
    impulse = -cho_solve_spd(jc @ minv_jt, jc @ dtheta_minus)
    dtheta_plus = dtheta_minus + minv_jt @ impulse
    ke_minus = 0.5 * dtheta_minus @ mm @ dtheta_minus
    ke_plus = 0.5 * dtheta_plus @ mm @ dtheta_plus
    return Impact(dtheta_plus, impulse, ke_minus - ke_plus)


def kinetic_energy(model: BipedModel, theta, dtheta):
    """Kinetic energy (J) of one configuration and rate."""
    return 0.5 * dtheta @ mass_matrix(model, theta) @ dtheta


def potential_energy(model: BipedModel, theta):
    """Gravitational potential energy (J), zero at the ground."""
    kin = forward_kinematics(model, theta)
    m = link_masses(model, theta.dtype)
    return model.gravity_m_s2 * jnp.sum(m * kin.link_pos[:, 1])


class ChainDynamics(NamedTuple):
    """Open-chain inverse dynamics of samples, written out link by link.

    Every field has the sample shape ``...`` of the inputs in front.
    """

    kinematics: Kinematics  # landmarks, link_pos (..., 9, 2)
    generalized: jnp.ndarray  # (..., 6) Q_theta, N m
    tau: jnp.ndarray  # (..., 6) single-support joint torques, N m
    force: jnp.ndarray  # (..., 2) total ground reaction (Fx, Fz), N
    zmp_numerator: jnp.ndarray  # (...,) x_zmp * Fz, N m
    zmp_x: jnp.ndarray  # (...,) m
    sin: jnp.ndarray  # (..., 6) sin theta_b, reused by the contact terms
    cos: jnp.ndarray  # (..., 6)


def _chain_points(lens, u, f6, ankle, plate, block):
    """One coordinate (x or z) of the landmarks and the nine link centres.

    Positions and accelerations are the same linear map of the bodies'
    direction components: pass that component of each body's e (and of the
    swing foot's f) with the stance foot's fixed points for positions, or
    e'' and f'' with zeros for accelerations.

    Args:
      lens: (l2, l3, l4, l5, plate offset (lb - la) / 2).
      u: six arrays, that component of each body's e (or e'').
      f6: that component of the swing foot's f (or f'').
      ankle, plate, block: the stance ankle, plate centre and block centre.

    Returns:
      (landmark name -> coordinate, list of the nine link-centre coordinates).
    """
    l2, l3, l4, l5, off = lens
    knee_s = ankle + l3 * u[0]
    hip = knee_s + l4 * u[1]
    knee_w = hip - l4 * u[3]
    ankle_w = knee_w - l3 * u[4]
    sole_w = ankle_w - l2 * u[5]
    centres = [
        plate,
        block,
        ankle + l3 / 2 * u[0],
        knee_s + l4 / 2 * u[1],
        hip + l5 / 2 * u[2],
        hip - l4 / 2 * u[3],
        knee_w - l3 / 2 * u[4],
        ankle_w - l2 / 2 * u[5],
        sole_w + off * f6,
    ]
    marks = {
        "hip": hip,
        "torso_top": hip + l5 * u[2],
        "stance_knee": knee_s,
        "swing_knee": knee_w,
        "swing_ankle": ankle_w,
        "swing_sole": sole_w,
    }
    return marks, centres


def chain_dynamics(model: BipedModel, theta, dtheta, ddtheta) -> ChainDynamics:
    """Inverse dynamics, ground reaction and ZMP of any number of samples.

    Same physics as ``generalized_forces`` / ``ground_wrench`` (d'Alembert
    over the nine links), but with the chain sums written out so that each
    quantity is one elementwise expression over the samples: no small
    matrix products, one sin and cos per body.  This is the hot path of the
    cost; tests check it against the matrix form and MuJoCo.

    Args:
      theta, dtheta, ddtheta: (..., 6) absolute angles of bodies 1..6 and rates.
    """
    la, lb, l2, l3, l4, l5 = _lengths(model)
    g = model.gravity_m_s2
    off = (lb - la) / 2.0
    s, c = jnp.sin(theta), jnp.cos(theta)
    w2 = dtheta**2
    # per body b = 1..6 (index b-1): e = (s, c), f = (c, -s),
    # e'' = th'' f - th'^2 e, f'' = -th'' e - th'^2 f
    ex, ez = s, c
    fx, fz = c, -s
    eax = ddtheta * c - w2 * s
    eaz = -ddtheta * s - w2 * c
    fax = -ddtheta * s - w2 * c
    faz = -ddtheta * c + w2 * s

    def comp(x):
        return [x[..., k] for k in range(6)]

    zero = jnp.zeros_like(theta[..., 0])
    lens = (l2, l3, l4, l5, off)
    # Positions: the stance ankle at (0, l2), plate and block centres fixed.
    pos_x, px = _chain_points(lens, comp(ex), fx[..., 5], zero, zero + off, zero)
    pos_z, pz = _chain_points(lens, comp(ez), fz[..., 5], zero + l2, zero, zero + l2 / 2)
    # Accelerations: the same linear map applied to e'' and f'', no constants.
    _, ax = _chain_points(lens, comp(eax), fax[..., 5], zero, zero, zero)
    _, az = _chain_points(lens, comp(eaz), faz[..., 5], zero, zero, zero)
    e6x, e6z = ex[..., 5], ez[..., 5]
    f6x, f6z = fx[..., 5], fz[..., 5]
    m = (
        model.foot_mass_kg,
        model.ankle_mass_kg,
        model.shank_mass_kg,
        model.thigh_mass_kg,
        model.torso_mass_kg,
        model.thigh_mass_kg,
        model.shank_mass_kg,
        model.ankle_mass_kg,
        model.foot_mass_kg,
    )
    lengths = (la + lb, l2, l3, l4, l5, l4, l3, l2, la + lb)
    inertia = [mi * li**2 / 12.0 for mi, li in zip(m, lengths, strict=True)]
    gx = [mi * a for mi, a in zip(m, ax, strict=True)]  # m_i w_i, x
    gz = [mi * (a + g) for mi, a in zip(m, az, strict=True)]  # m_i w_i, z

    def dot_f(k, vx, vz):
        return fx[..., k] * vx + fz[..., k] * vz

    # Suffix sums of m_i w_i along the chain (the torso, link 4, is a branch).
    sw_x, sw_z = gx[8], gz[8]
    s7x, s7z = gx[7] + sw_x, gz[7] + sw_z  # swing foot body
    s6x, s6z = gx[6] + s7x, gz[6] + s7z
    s5x, s5z = gx[5] + s6x, gz[5] + s6z  # whole swing leg
    s3x, s3z = gx[3] + gx[4] + s5x, gz[3] + gz[4] + s5z
    dd = ddtheta
    q1 = dot_f(0, l3 / 2 * gx[2] + l3 * s3x, l3 / 2 * gz[2] + l3 * s3z) + inertia[2] * dd[..., 0]
    q2 = (
        dot_f(1, l4 / 2 * gx[3] + l4 * (gx[4] + s5x), l4 / 2 * gz[3] + l4 * (gz[4] + s5z))
        + inertia[3] * dd[..., 1]
    )
    q3 = dot_f(2, l5 / 2 * gx[4], l5 / 2 * gz[4]) + inertia[4] * dd[..., 2]
    q4 = -dot_f(3, l4 / 2 * gx[5] + l4 * s6x, l4 / 2 * gz[5] + l4 * s6z) + inertia[5] * dd[..., 3]
    q5 = -dot_f(4, l3 / 2 * gx[6] + l3 * s7x, l3 / 2 * gz[6] + l3 * s7z) + inertia[6] * dd[..., 4]
    q6 = (
        -dot_f(5, l2 / 2 * gx[7] + l2 * sw_x, l2 / 2 * gz[7] + l2 * sw_z)
        - off * (e6x * sw_x + e6z * sw_z)
        + (inertia[7] + inertia[8]) * dd[..., 5]
    )
    generalized = jnp.stack([q1, q2, q3, q4, q5, q6], axis=-1)
    # tau = D^-T Q: tau_j = sign_j * sum_{b >= j} Q_b, sign = (+, -, +, -, +, -).
    t6 = q6
    t5 = q5 + t6
    t4 = q4 + t5
    t3 = q3 + t4
    t2 = q2 + t3
    t1 = q1 + t2
    tau = jnp.stack([t1, -t2, t3, -t4, t5, -t6], axis=-1)

    fx_tot = sum(gx[1:], gx[0])
    fz_tot = sum(gz[1:], gz[0])
    ang = (
        inertia[2] * dd[..., 0]
        + inertia[3] * dd[..., 1]
        + inertia[4] * dd[..., 2]
        + inertia[5] * dd[..., 3]
        + inertia[6] * dd[..., 4]
        + (inertia[7] + inertia[8]) * dd[..., 5]
    )
    num = sum((gz[i] * px[i] - gx[i] * pz[i] for i in range(1, 9)), gz[0] * px[0] - gx[0] * pz[0])
    num = num - ang  # paper eq. (8), planar
    link_pos = jnp.stack([jnp.stack(px, -1), jnp.stack(pz, -1)], -1)

    def pt(x, z):
        return jnp.stack([x, z], -1)

    cw_x, cw_z = pos_x["swing_sole"], pos_z["swing_sole"]
    kin = Kinematics(
        link_pos=link_pos,
        **{name: pt(pos_x[name], pos_z[name]) for name in pos_x},
        swing_heel=pt(cw_x - la * f6x, cw_z - la * f6z),
        swing_toe=pt(cw_x + lb * f6x, cw_z + lb * f6z),
    )
    return ChainDynamics(
        kinematics=kin,
        generalized=generalized,
        tau=tau,
        force=jnp.stack([fx_tot, fz_tot], -1),
        zmp_numerator=num,
        zmp_x=num / _zmp_denominator(model, fz_tot),
        sin=s,
        cos=c,
    )


def contact_torque_map(model: BipedModel, sin, cos):
    """(..., 6, 3): A = D^-T J_c^T, joint torques per unit front-foot wrench.

    J_c = d(C_w,x, C_w,z, theta_6)/d theta: the sole point moves with
    coefficient (l3, l4, 0, -l4, -l3, -l2) along each body's forward
    direction f = (cos, -sin); the foot angle is theta_6.
    """
    _, _, l2, l3, l4, _ = _lengths(model)
    coef = (l3, l4, 0.0, -l4, -l3, -l2)
    jx = [coef[b] * cos[..., b] for b in range(6)]
    jz = [-coef[b] * sin[..., b] for b in range(6)]
    ja = [jnp.zeros_like(sin[..., 0])] * 5 + [jnp.ones_like(sin[..., 0])]
    sign = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)

    def torques(row):
        acc, out = None, [None] * 6
        for b in reversed(range(6)):
            acc = row[b] if acc is None else acc + row[b]
            out[b] = sign[b] * acc
        return jnp.stack(out, -1)

    return jnp.stack([torques(jx), torques(jz), torques(ja)], -1)


def double_support_from_chain(model: BipedModel, tau_open, sin, cos):
    """Minimum-norm torques and front-foot wrench from open-chain torques (FC2).

    tau = tau_open - A lambda with A = D^-T J_c^T and lambda minimising |tau|^2.
    Shapes: tau_open (..., 6), sin/cos (..., 6) -> tau (..., 6), wrench (..., 3).
    """
    a = contact_torque_map(model, sin, cos)
    ata = jnp.einsum("...jk,...jl->...kl", a, a)
    atb = jnp.einsum("...jk,...j->...k", a, tau_open)
    flat = ata.reshape((-1, 3, 3))
    rhs = atb.reshape((-1, 3))
    lam = jax.vmap(cho_solve_spd)(flat, rhs).reshape(atb.shape)
    return tau_open - jnp.einsum("...jk,...k->...j", a, lam), lam
