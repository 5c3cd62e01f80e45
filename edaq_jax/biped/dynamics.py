"""Kinematics and dynamics of the planar biped (paper section II-A, III).

Pure functions of one sample: absolute body angles ``theta`` (6,) of bodies
1..6 (stance shank, stance thigh, torso, swing thigh, swing shank, swing
foot; the stance foot, body 0, is flat on the ground, theta_0 = 0) and their
rates.  Conventions are in docs/model.md.  Every link centre is a linear
combination p_i = sum_b A_ib e(theta_b) + B_ib f(theta_b) of the bodies' up
and forward directions e = (sin, cos), f = (cos, -sin), so positions,
accelerations and Jacobians share one sin/cos per body.

One concept in two forms, so one module over 500 lines: the per-sample
vector form (``forward_kinematics``, ``inverse_dynamics``, ``impact_map``)
and the row form the fused cost runs elementwise over samples
(``chain_rows``, ``double_support_rows``, ``impact_rows``) share the link
tables, and a change to the robot must change both, which the tests check
against each other (tests/test_dynamics_forms.py).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from edaq_jax.biped._linalg import cho_factor_rows, cho_solve_rows, cho_solve_spd, fusible
from edaq_jax.biped.model import BipedModel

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


def _link_mass_values(model: BipedModel) -> tuple:
    """The nine link masses (kg) as the model holds them, link order 0..8."""
    return (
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


def _link_length_values(model: BipedModel) -> tuple:
    """The nine link lengths (m) that set the rod inertias, link order 0..8."""
    la, lb, l2, l3, l4, l5 = _lengths(model)
    return (la + lb, l2, l3, l4, l5, l4, l3, l2, la + lb)


def link_masses(model: BipedModel, dtype=jnp.float32):
    """(9,) link masses in kg."""
    return jnp.stack([jnp.asarray(x, dtype) for x in _link_mass_values(model)])


def link_inertias(model: BipedModel, dtype=jnp.float32):
    """(9,) rod inertias m L^2 / 12 about each link centre (pitch axis), kg m^2."""
    lengths = jnp.stack([jnp.asarray(x, dtype) for x in _link_length_values(model)])
    return link_masses(model, dtype) * lengths**2 / 12.0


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


def absolute_rows(q):
    """Joint rows q (list of 6 arrays) -> absolute body rows theta; also for rates.

    theta = q @ ABSOLUTE_FROM_JOINT.T, written as the recurrence
    theta_b = theta_{b-1} + ABSOLUTE_FROM_JOINT[b, b] q_b (module check below).
    """
    theta = [q[0] * float(ABSOLUTE_FROM_JOINT[0, 0])]
    for b in range(1, len(q)):
        step = q[b] if ABSOLUTE_FROM_JOINT[b, b] > 0 else -q[b]
        theta.append(theta[-1] + step)
    return theta


# absolute_rows relies on each row of ABSOLUTE_FROM_JOINT extending the one
# before it by a single +-1 entry.
assert (
    all(
        np.array_equal(ABSOLUTE_FROM_JOINT[b, :b], ABSOLUTE_FROM_JOINT[b - 1, :b])
        and abs(ABSOLUTE_FROM_JOINT[b, b]) == 1.0
        and not ABSOLUTE_FROM_JOINT[b, b + 1 :].any()
        for b in range(1, 6)
    )
    and ABSOLUTE_FROM_JOINT[0, 0] == 1.0
)


class ChainRows(NamedTuple):
    """Open-chain inverse dynamics of samples, one array per scalar quantity.

    Every array has the sample shape of the inputs (for example (Ns,)).
    Points are (x, z) pairs of arrays.
    """

    marks: dict  # landmark name -> (x, z): hip, torso_top, knees, swing ankle/sole/heel/toe
    link_x: list  # nine link-centre x, m
    link_z: list  # nine link-centre z, m
    generalized: list  # six Q_theta, N m
    tau: list  # six single-support joint torques, N m
    fx: jnp.ndarray  # total ground reaction, N
    fz: jnp.ndarray
    zmp_numerator: jnp.ndarray  # x_zmp * Fz, N m
    zmp_x: jnp.ndarray  # m


class ChainDynamics(NamedTuple):
    """``ChainRows`` stacked into arrays with the sample shape ``...`` in front."""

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
      ankle, plate, block: the stance ankle, plate centre and block centre
        (None for accelerations: the stance foot does not move).

    Returns:
      (landmark name -> coordinate, list of the nine link-centre coordinates).
    """
    l2, l3, l4, l5, off = lens
    knee_s = l3 * u[0] if ankle is None else ankle + l3 * u[0]
    hip = knee_s + l4 * u[1]
    knee_w = hip - l4 * u[3]
    ankle_w = knee_w - l3 * u[4]
    sole_w = ankle_w - l2 * u[5]
    zero = jnp.zeros_like(u[0])
    centres = [
        zero + plate if plate is not None else zero,
        zero + block if block is not None else zero,
        l3 / 2 * u[0] if ankle is None else ankle + l3 / 2 * u[0],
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


def _chain_masses(model: BipedModel):
    """Link masses and rod inertias as scalars (not stacked), for the row form."""
    m = _link_mass_values(model)
    lengths = _link_length_values(model)
    inertia = [mi * li**2 / 12.0 for mi, li in zip(m, lengths, strict=True)]
    return m, inertia


def chain_rows(model: BipedModel, sin, cos, dtheta, ddtheta) -> ChainRows:
    """Inverse dynamics, ground reaction and ZMP of any number of samples.

    Same physics as ``generalized_forces`` / ``ground_wrench`` (d'Alembert
    over the nine links), with the chain sums written out so that every
    quantity is one elementwise expression over the samples: no small
    matrix products, and the caller's one sin and cos per body.  This is the
    hot path of the cost: XLA fuses it into a single loop.  Tests check it
    against the matrix form and MuJoCo.

    Args:
      sin, cos: lists of six arrays, sin and cos of the absolute angles of
        bodies 1..6; dtheta, ddtheta: lists of six arrays, their rates.
    """
    la, lb, l2, l3, l4, l5 = _lengths(model)
    g = model.gravity_m_s2
    off = (lb - la) / 2.0
    s, c, dd = sin, cos, ddtheta
    w2 = [w * w for w in dtheta]
    # per body b = 1..6 (index b-1): e = (s, c), f = (c, -s),
    # e'' = th'' f - th'^2 e, f'' = -th'' e - th'^2 f
    eax = [dd[k] * c[k] - w2[k] * s[k] for k in range(6)]
    eaz = [-dd[k] * s[k] - w2[k] * c[k] for k in range(6)]
    fax5 = eaz[5]
    faz5 = -dd[5] * c[5] + w2[5] * s[5]
    lens = (l2, l3, l4, l5, off)
    # Positions: the stance ankle at (0, l2), plate and block centres fixed.
    pos_x, px = _chain_points(lens, s, c[5], None, off, None)
    pos_z, pz = _chain_points(lens, c, -s[5], l2, None, l2 / 2)
    # Accelerations: the same linear map applied to e'' and f'', no constants.
    _, ax = _chain_points(lens, eax, fax5, None, None, None)
    _, az = _chain_points(lens, eaz, faz5, None, None, None)
    m, inertia = _chain_masses(model)
    gx = [mi * a for mi, a in zip(m, ax, strict=True)]  # m_i w_i, x
    gz = [mi * (a + g) for mi, a in zip(m, az, strict=True)]  # m_i w_i, z

    def dot_f(k, vx, vz):
        return c[k] * vx - s[k] * vz

    # Suffix sums of m_i w_i along the chain (the torso, link 4, is a branch).
    sw_x, sw_z = gx[8], gz[8]
    s7x, s7z = gx[7] + sw_x, gz[7] + sw_z  # swing foot body
    s6x, s6z = gx[6] + s7x, gz[6] + s7z
    s5x, s5z = gx[5] + s6x, gz[5] + s6z  # whole swing leg
    s3x, s3z = gx[3] + gx[4] + s5x, gz[3] + gz[4] + s5z
    i_body = (inertia[2], inertia[3], inertia[4], inertia[5], inertia[6], inertia[7] + inertia[8])
    q1 = dot_f(0, l3 / 2 * gx[2] + l3 * s3x, l3 / 2 * gz[2] + l3 * s3z)
    q2 = dot_f(1, l4 / 2 * gx[3] + l4 * (gx[4] + s5x), l4 / 2 * gz[3] + l4 * (gz[4] + s5z))
    q3 = dot_f(2, l5 / 2 * gx[4], l5 / 2 * gz[4])
    q4 = -dot_f(3, l4 / 2 * gx[5] + l4 * s6x, l4 / 2 * gz[5] + l4 * s6z)
    q5 = -dot_f(4, l3 / 2 * gx[6] + l3 * s7x, l3 / 2 * gz[6] + l3 * s7z)
    q6 = -dot_f(5, l2 / 2 * gx[7] + l2 * sw_x, l2 / 2 * gz[7] + l2 * sw_z) - off * (
        s[5] * sw_x + c[5] * sw_z
    )
    generalized = [
        q + i_b * d for q, i_b, d in zip((q1, q2, q3, q4, q5, q6), i_body, dd, strict=True)
    ]
    # tau = D^-T Q: tau_j = sign_j * sum_{b >= j} Q_b, sign = (+, -, +, -, +, -).
    suffix = [None] * 6
    acc = None
    for b in reversed(range(6)):
        acc = generalized[b] if acc is None else generalized[b] + acc
        suffix[b] = acc
    tau = [suffix[j] if j % 2 == 0 else -suffix[j] for j in range(6)]

    fx_tot = sum(gx[1:], gx[0])
    fz_tot = sum(gz[1:], gz[0])
    ang = sum((i_b * d for i_b, d in zip(i_body[1:], dd[1:], strict=True)), i_body[0] * dd[0])
    num = sum((gz[i] * px[i] - gx[i] * pz[i] for i in range(1, 9)), gz[0] * px[0] - gx[0] * pz[0])
    num = num - ang  # paper eq. (8), planar
    sole_x, sole_z = pos_x["swing_sole"], pos_z["swing_sole"]
    marks = {name: (pos_x[name], pos_z[name]) for name in pos_x}
    marks["swing_heel"] = (sole_x - la * c[5], sole_z + la * s[5])
    marks["swing_toe"] = (sole_x + lb * c[5], sole_z - lb * s[5])
    return ChainRows(
        marks=marks,
        link_x=px,
        link_z=pz,
        generalized=generalized,
        tau=tau,
        fx=fx_tot,
        fz=fz_tot,
        zmp_numerator=num,
        zmp_x=fusible(num / _zmp_denominator(model, fz_tot)),
    )


def _rows(x):
    return [x[..., k] for k in range(x.shape[-1])]


def _stack(rows):
    return jnp.stack(rows, axis=-1)


def kinematics_from_rows(chain: ChainRows) -> Kinematics:
    """The landmarks and link centres of ``chain_rows`` as (..., 2) / (..., 9, 2) arrays."""
    link_pos = jnp.stack([_stack(chain.link_x), _stack(chain.link_z)], -1)
    return Kinematics(link_pos=link_pos, **{k: _stack(v) for k, v in chain.marks.items()})


def chain_dynamics(model: BipedModel, theta, dtheta, ddtheta) -> ChainDynamics:
    """``chain_rows`` on arrays: theta, dtheta, ddtheta (..., 6) -> stacked results."""
    s, c = jnp.sin(theta), jnp.cos(theta)
    ch = chain_rows(model, _rows(s), _rows(c), _rows(dtheta), _rows(ddtheta))
    return ChainDynamics(
        kinematics=kinematics_from_rows(ch),
        generalized=_stack(ch.generalized),
        tau=_stack(ch.tau),
        force=jnp.stack([ch.fx, ch.fz], -1),
        zmp_numerator=ch.zmp_numerator,
        zmp_x=ch.zmp_x,
        sin=s,
        cos=c,
    )


_TORQUE_SIGN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)


def _sole_jacobian_rows(model: BipedModel, sin, cos):
    """Rows of J_c = d(C_w,x, C_w,z, theta_6)/d theta as lists of six arrays.

    The sole point moves with coefficient (l3, l4, 0, -l4, -l3, -l2) along
    each body's forward direction f = (cos, -sin); the foot angle is theta_6.
    Entries that are structurally zero or one are Python floats.
    """
    _, _, l2, l3, l4, _ = _lengths(model)
    coef = (l3, l4, 0.0, -l4, -l3, -l2)
    jx = [coef[b] * cos[b] if b != 2 else 0.0 for b in range(6)]
    jz = [-coef[b] * sin[b] if b != 2 else 0.0 for b in range(6)]
    ja = [0.0] * 5 + [1.0]
    return jx, jz, ja


def _contact_torque_rows(model: BipedModel, sin, cos):
    """Columns of A = D^-T J_c^T: joint torques per unit front-foot wrench.

    Returns three lists (one per wrench component Fx, Fz, My) of six entries.
    """
    cols = []
    for row in _sole_jacobian_rows(model, sin, cos):
        acc, out = None, [None] * 6
        for b in reversed(range(6)):
            acc = row[b] if acc is None else acc + row[b]
            out[b] = _TORQUE_SIGN[b] * acc
        cols.append(out)
    return cols


def double_support_rows(model: BipedModel, tau_open, sin, cos):
    """Minimum-norm torques and front-foot wrench from open-chain torques (FC2).

    tau = tau_open - A lambda with A = D^-T J_c^T and lambda minimising |tau|^2,
    i.e. lambda = (A^T A)^-1 A^T tau_open.  All arguments and results are
    lists of arrays (six torques, six sin and cos; three wrench components).
    """
    a = _contact_torque_rows(model, sin, cos)  # a[k][j]: column k, joint j

    def dot(u, v):
        return sum((x * y for x, y in zip(u[1:], v[1:], strict=True)), u[0] * v[0])

    ata = [[dot(a[i], a[j]) for j in range(3)] for i in range(3)]
    atb = [dot(a[i], tau_open) for i in range(3)]
    lam = cho_solve_rows(cho_factor_rows(ata), atb)
    tau = [tau_open[j] - (a[0][j] * lam[0] + a[1][j] * lam[1] + a[2][j] * lam[2]) for j in range(6)]
    return tau, lam


def double_support_from_chain(model: BipedModel, tau_open, sin, cos):
    """``double_support_rows`` on arrays: (..., 6) each -> tau (..., 6), wrench (..., 3)."""
    tau, lam = double_support_rows(model, _rows(tau_open), _rows(sin), _rows(cos))
    return _stack(tau), _stack(lam)


def mass_matrix_coefficients(model: BipedModel, dtype=jnp.float32):
    """(R, S, I): M_bc = R_bc cos(theta_b - theta_c) + S_bc sin(theta_b - theta_c) + I_b [b = c].

    With dp_i/dtheta_b = A_ib f_b - B_ib e_b (module docstring),
    (dp_i/dtheta_b) . (dp_i/dtheta_c) = (A_ib A_ic + B_ib B_ic) cos(theta_b - theta_c)
    + (A_ib B_ic - B_ib A_ic) sin(theta_b - theta_c); summing m_i times it over
    the links gives R and S, each (6, 6) for bodies 1..6; I (6,) are the bodies'
    pitch inertias.
    """
    a, b = link_coefficients(model, dtype)
    a, b = a[:, 1:], b[:, 1:]
    m = link_masses(model, dtype)[:, None, None]
    r = jnp.sum(m * (a[:, :, None] * a[:, None, :] + b[:, :, None] * b[:, None, :]), axis=0)
    s = jnp.sum(m * (a[:, :, None] * b[:, None, :] - b[:, :, None] * a[:, None, :]), axis=0)
    return r, s, body_inertias(model, dtype)[1:]


def mass_matrix_rows(model: BipedModel, sin, cos):
    """Lower triangle of the mass matrix, entrywise: M[b][c] for c <= b (lists of arrays).

    The closed form M_bc = R_bc cos(theta_b - theta_c) + S_bc sin(theta_b - theta_c)
    with the angle differences from the bodies' sin and cos: no new
    transcendentals.
    """
    dtype = jnp.result_type(sin[0])
    r, s, inertia = mass_matrix_coefficients(model, dtype)
    mm = [[None] * 6 for _ in range(6)]
    for i in range(6):
        mm[i][i] = r[i, i] + inertia[i]
        for j in range(i):
            cos_ij = cos[i] * cos[j] + sin[i] * sin[j]
            sin_ij = sin[i] * cos[j] - cos[i] * sin[j]
            mm[i][j] = r[i, j] * cos_ij + s[i, j] * sin_ij
            mm[j][i] = mm[i][j]
    return mm


def impact_rows(model: BipedModel, sin, cos, dtheta_minus) -> Impact:
    """``impact_map`` from one sample's sin, cos and rates given as lists of six arrays.

    Same closed form (F = -(J M^-1 J^T)^-1 J theta'-, theta'+ = theta'- +
    M^-1 J^T F), with the mass matrix from ``mass_matrix_rows``.  The Impact
    fields are stacked along the last axis.
    """
    mm = mass_matrix_rows(model, sin, cos)
    jac = _sole_jacobian_rows(model, sin, cos)
    factor = cho_factor_rows(mm)
    minv_jt = [cho_solve_rows(factor, list(row)) for row in jac]  # minv_jt[k][b]

    def dot(u, v):
        terms = [x * y for x, y in zip(u, v, strict=True) if not _is_zero(x) and not _is_zero(y)]
        return sum(terms[1:], terms[0])

    jmj = [[dot(jac[i], minv_jt[j]) for j in range(3)] for i in range(3)]
    j_dth = [dot(row, dtheta_minus) for row in jac]
    impulse = [-x for x in cho_solve_rows(cho_factor_rows(jmj), j_dth)]
    dtheta_plus = [
        dtheta_minus[b] + sum(minv_jt[k][b] * impulse[k] for k in range(3)) for b in range(6)
    ]

    def energy(w):
        total = 0.0
        for i in range(6):
            total = total + 0.5 * mm[i][i] * w[i] * w[i]
            for j in range(i):
                total = total + mm[i][j] * w[i] * w[j]
        return total

    return Impact(_stack(dtheta_plus), _stack(impulse), energy(dtheta_minus) - energy(dtheta_plus))


def _is_zero(x):
    return isinstance(x, float) and x == 0.0
