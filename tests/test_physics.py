"""Physical identities of the JAX dynamics and cost (edaq_jax.biped.dynamics, cost, problem).

Each check uses a principle, not a second copy of the code: static balance
(gravity moments of the links beyond a joint), momentum balance (ground
reactions vs the momentum rate of the link centres, differentiated by
``jax.jvp`` of the forward kinematics), the equilibrium of the stance foot,
the power balance along a spline, the plastic-impact identities, the spline's
own continuity measured from ``gait.spline_eval`` values, float32 vs float64,
finite-difference gradients and the jit cache.  Conventions: docs/model.md.
The MuJoCo oracle (tests/test_mujoco.py) and the NumPy reference
(tests/test_numpy_agreement.py) are not repeated here.
"""

from __future__ import annotations

import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

import edaq_jax.biped.problem as problem_module
from edaq_jax.biped import dynamics as dyn
from edaq_jax.biped.cost import CostWeights
from edaq_jax.biped.gait import GaitSpec, joint_trajectory, spline_eval
from edaq_jax.biped.model import BipedModel
from edaq_jax.biped.problem import GaitProblem, gait_report

# ------------------------------------------------------------- tolerances
# Each float64 tolerance is set well above the round-off measured for it
# (given in brackets) and far below the size of a modelling error (a wrong
# sign, lever arm or missing term changes these quantities at O(1e-3) or
# more of their scale).

# Static torques and the ZMP of a pose at rest: float64 sums of ~10 products
# of O(1) N and O(0.1) m terms [1.8e-15 N m, 6e-17 m].
STATIC_TORQUE_ATOL = 1e-12  # N m
STATIC_ZMP_ATOL = 1e-13  # m
STATIC_FORCE_ATOL = 1e-12  # N, the weight (~20 N) summed over 9 links
# Ground reactions and the moment x_cop * Fz vs the momentum balance from
# jax.jvp of the forward kinematics, relative to the gait's largest force
# (up to ~1e3 N under random splines) or moment [3e-16, 6e-16].  The report
# divides by Fz and we multiply back; the measured loss is nil.
FORCE_RTOL = 1e-12
MOMENT_RTOL = 1e-12
# Centre of pressure vs ZMP in single support: the same quotient [exact].
COP_RTOL = 1e-12
# Stance-ankle torque from the foot's equilibrium, relative to the largest
# |tau_1| of the gait [6e-16].
TORQUE_RTOL = 1e-12
# Energy balance: fourth-order central differences at step h = T / 2000.
# A second-order stencil has truncation h^2 |E'''| / 6 ~ 5e-5 W here (|E'''|
# ~ 1e3 W/s^2, measured, scaling as h^2); the fourth-order one is ~h^4, with
# round-off 1.5 eps |E| / h ~ 1e-12 W, against powers of 3 .. 500 W
# [7e-10 of the largest power].
ENERGY_SAMPLES = 2000
ENERGY_RTOL = 1e-8
# Impact: foot velocity after the impact relative to the state's velocity
# scale; residual of two Cholesky solves whose conditioning grows as J_c
# nears rank 2 (states with sigma_min(J_c) <= IMPACT_MIN_SINGULAR_VALUE
# skipped) [2e-15 on 300 random states; 1e-10 leaves room for the states
# hypothesis finds near that edge].
IMPACT_RTOL = 1e-10
# Energy lost vs KE- - KE+ and vs the kinetic energy of the velocity jump
# (Carnot); O(0.1) J quadratic forms [3e-16 J].
IMPACT_ENERGY_ATOL = 1e-12  # J
# The landing constraint is rank-deficient when both legs are straight and
# parallel (J_c rank 2, see test_report_finite_at_straight_parallel_legs).
# sigma_min of J_c is in m (its position rows; the angle row is 1).
IMPACT_MIN_SINGULAR_VALUE = 1e-3
# Spline values: float64 cubics of O(1) rad [1e-15].
SPLINE_ATOL = 1e-12  # rad
# Derivatives recovered from four spline_eval values at spacing
# SPLINE_FIT_STEP_S * T (the fits stay inside one piece: the shortest is
# 0.1 T) amplify round-off by ~1/step^2 = 1e4 for the second derivative;
# compared relative to the largest entry of each derivative [3e-12].
SPLINE_FIT_STEP_S = 0.01
SPLINE_RATE_RTOL = 1e-9
# spline_eval at T (1 - 1e-12) vs S q(0): |q'| 1e-12 T <= 1e-9 rad for
# |q'| <= 1e3 rad/s.
SPLINE_WRAP_ATOL = 1e-9  # rad
# float32 vs float64: the requirement, 1e-4 relative.
FLOAT32_COST_RTOL = 1e-4
# Terms that use neither x_zmp nor contact forces (GC1, GC2, VC) are a few
# float32 roundings of kinematics: their error is <= 3e-7 of the gait's cost
# (a tiny term alone can have a large relative error: a joint just past its
# limit, v = q - upper, loses eps32 |q| / v).
FLOAT32_KINEMATIC_RTOL = 1e-5
# The ZMP x = N / Fz (eq. 8) is a quotient of two sums with cancellation; its
# float32 relative error is eps32 * kappa times a small count of roundings
# (spline matmul, chain accelerations, the sums), kappa = sum|terms| / |sum|
# of N plus that of Fz.  Measured factor <= 25 for ZC (its square doubles
# the error of the violation) and <= 8 for f_k on 1000 gaits; 64 asserted.
ZMP_ROUNDING_FACTOR = 64.0
# The front-foot wrench is a 3-unknown least-squares solve with matrix
# A = D^-T J_c^T (6 x 3); its float32 error is eps32 * cond(A) times a
# measured factor <= 2.3 (cond up to ~500 at heel strike); 8 asserted.
WRENCH_ROUNDING_FACTOR = 8.0
# A gait is well conditioned when kappa <= 30 on its ZC-active samples
# (25 * eps32 * 30 = 9e-5 < 1e-4) and cond(A) <= 200 in double support;
# those must meet FLOAT32_COST_RTOL in full [4.6e-5].
ZMP_KAPPA_WELL_CONDITIONED = 30.0
WRENCH_COND_WELL_CONDITIONED = 200.0
# Finite differences: central, step 1e-6 rad.  Round-off eps |Phi| / h is
# ~1e-10 of max |grad| (|Phi| ~ 1e5, |grad| ~ 1e5 on random gaits) and
# truncation h^2 |Phi'''| / 6 is larger where the squared penalties are
# steep [1e-8 on random gaits, 3e-10 near the optimum]; 1e-6 relative to
# max |grad| is the check (a wrong term or factor is O(1e-2) or more).
FD_STEP_RAD = 1e-6
GRAD_RTOL = 1e-6

_FULL = bool(os.environ.get("EDAQ_FULL"))
NUM_FLOAT_GAITS = 1000
NUM_GRAD_GAITS = 6 if _FULL else 3
ADAM_STEPS = 300

# ------------------------------------------------------------- models

PAPER = BipedModel.paper()
# Plate centre off the sole point, so the foot's own weight has a lever arm.
ASYM_FOOT = BipedModel.from_dict({"heel_length_m": 0.03, "toe_length_m": 0.08})
# Not the paper's robot at all: other lengths, masses and gravity.
OTHER = BipedModel.from_dict(
    dict(
        heel_length_m=0.03,
        toe_length_m=0.08,
        ankle_height_m=0.05,
        shank_length_m=0.11,
        thigh_length_m=0.14,
        torso_length_m=0.25,
        foot_mass_kg=0.15,
        ankle_mass_kg=0.07,
        shank_mass_kg=0.3,
        thigh_mass_kg=0.45,
        torso_mass_kg=2.3,
        gravity_m_s2=9.7,
    )
)
MODELS = [
    pytest.param(PAPER, id="paper"),
    pytest.param(ASYM_FOOT, id="asym_foot"),
    pytest.param(OTHER, id="other"),
]

# q = D theta, written from docs/model.md (not imported): row j gives q_j.
_D = np.array(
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
_LEG_SWAP = np.eye(6)[::-1]  # stance <-> swing reverses JOINT_NAMES


def _masses(model: BipedModel) -> np.ndarray:
    """(9,) link masses in the order of docs/model.md's link table."""
    m1, m2, m3, m4, m5 = (
        model.foot_mass_kg,
        model.ankle_mass_kg,
        model.shank_mass_kg,
        model.thigh_mass_kg,
        model.torso_mass_kg,
    )
    return np.array([m1, m2, m3, m4, m5, m4, m3, m2, m1], dtype=np.float64)


def _inertias(model: BipedModel) -> np.ndarray:
    """(9,) rod inertias m L^2 / 12 (docs/model.md)."""
    l1 = model.heel_length_m + model.toe_length_m
    lengths = [
        l1,
        model.ankle_height_m,
        model.shank_length_m,
        model.thigh_length_m,
        model.torso_length_m,
        model.thigh_length_m,
        model.shank_length_m,
        model.ankle_height_m,
        l1,
    ]
    return _masses(model) * np.asarray(lengths) ** 2 / 12.0


# Body of each link (plates and ankle blocks welded to their feet).
_LINK_BODY = [0, 0, 1, 2, 3, 4, 5, 6, 6]


def _random_gaits(problem: GaitProblem, n: int, seed: int) -> np.ndarray:
    """(n, 3, 6) key poses uniform in problem.lower .. upper, rad."""
    rng = np.random.default_rng(seed)
    return rng.uniform(problem.lower, problem.upper, (n, 3, 6))


def _f64(x) -> jax.Array:
    return jnp.asarray(x, dtype=jnp.float64)


# ------------------------------------------------------------- static pose


_forward_kinematics = jax.jit(dyn.forward_kinematics)


@jax.jit
def _at_rest(model: BipedModel, theta):
    """Torques, link centres and ZMP x with all rates zero."""
    zero = jnp.zeros_like(theta)
    tau = dyn.inverse_dynamics(model, theta, zero, zero)
    return tau, dyn.forward_kinematics(model, theta).link_pos, dyn.zmp_x(model, theta, zero, zero)


def _static_torques(model: BipedModel, theta: np.ndarray) -> np.ndarray:
    """Holding torques from the gravity moments of the links beyond each joint.

    Turning everything beyond joint j about +y by dphi (the proximal part
    held) changes q_j by s_j dphi, s_j = the sign of the distal body's angle
    in q_j = D theta (+1 for q1, q3, q5; -1 for q2, q4, q6), and lowers the
    potential energy by g dphi sum_i m_i (x_i - x_J) (a point at (x, z)
    turned about +y moves by dphi (z, -x) relative to the joint).  Power
    balance tau . dq = dV then gives tau_j = -s_j g sum_i m_i (x_i - x_J).
    """
    kin = jax.tree.map(np.asarray, _forward_kinematics(model, _f64(theta)))
    x = kin.link_pos[:, 0]
    m = _masses(model)
    g = model.gravity_m_s2
    # (joint point x, first link beyond the joint, distal body) per joint.
    joints = [
        (0.0, 2, 1),  # stance ankle, at x = 0 above the stance sole point
        (float(kin.stance_knee[0]), 3, 2),
        (float(kin.hip[0]), 4, 3),  # stance hip: torso and the swing leg beyond
        (float(kin.hip[0]), 5, 4),  # swing hip: the swing leg beyond
        (float(kin.swing_knee[0]), 6, 5),
        (float(kin.swing_ankle[0]), 7, 6),
    ]
    tau = np.zeros(6)
    for j, (x_joint, first_link, distal_body) in enumerate(joints):
        s_j = _D[j, distal_body - 1]
        tau[j] = -s_j * g * float(np.sum(m[first_link:] * (x[first_link:] - x_joint)))
    return tau


@pytest.mark.parametrize("model", MODELS)
def test_static_pose_torques_are_gravity_moments_and_zmp_is_com(model, x64):
    rng = np.random.default_rng(11)
    for q in rng.uniform(model.joint_lower_rad, model.joint_upper_rad, (8, 6)):
        theta = np.linalg.solve(_D, q)
        tau, pos, zmp = jax.tree.map(np.asarray, _at_rest(model, _f64(theta)))
        np.testing.assert_allclose(tau, _static_torques(model, theta), atol=STATIC_TORQUE_ATOL)
        com_x = float(_masses(model) @ pos[:, 0]) / float(_masses(model).sum())
        assert abs(float(zmp) - com_x) < STATIC_ZMP_ATOL


@pytest.mark.parametrize("model", MODELS)
def test_standing_gait_reports_static_torques(model, x64):
    """A constant leg-swap-symmetric pose (S q = q) is a gait at rest: every
    report sample is the static pose, so tau and ZMP are the static ones."""
    problem = GaitProblem.paper().replace(model=model)
    pose = np.array([0.1, 0.3, -0.2, -0.2, 0.3, 0.1])
    rep = problem.evaluate(_f64(np.tile(pose, (3, 1))))
    np.testing.assert_allclose(np.asarray(rep.dq), 0.0, atol=SPLINE_ATOL)
    np.testing.assert_allclose(np.asarray(rep.ddq), 0.0, atol=SPLINE_ATOL)
    theta = np.linalg.solve(_D, pose)
    want = _static_torques(model, theta)
    ks = problem.gait.strike_sample
    np.testing.assert_allclose(
        np.asarray(rep.tau)[:ks], np.tile(want, (ks, 1)), atol=STATIC_TORQUE_ATOL
    )
    pos = np.asarray(rep.link_pos)[0]
    com_x = float(_masses(model) @ pos[:, 0]) / float(_masses(model).sum())
    np.testing.assert_allclose(np.asarray(rep.zmp_x), com_x, atol=STATIC_ZMP_ATOL)
    weight = model.total_mass_kg * model.gravity_m_s2
    total = np.asarray(rep.foot_force).sum(axis=1)
    np.testing.assert_allclose(total, np.tile([0.0, weight], (20, 1)), atol=STATIC_FORCE_ATOL)


# ------------------------------------------------------------- ZMP = centre of pressure


@jax.jit
def _link_accelerations(model: BipedModel, theta, dtheta, ddtheta):
    """(Ns, 9, 2) link-centre accelerations: d2/dt2 of the forward kinematics
    along theta(t) = theta + t theta' + t^2/2 theta'', by nested jax.jvp (not
    dynamics.link_motion's closed form); theta etc. (Ns, 6)."""

    def one(th, dth, ddth):
        def path(t):
            return dyn.forward_kinematics(model, th + t * dth + 0.5 * t**2 * ddth).link_pos

        def velocity(t):
            return jax.jvp(path, (t,), (jnp.ones_like(t),))[1]

        t0 = jnp.zeros((), th.dtype)
        return jax.jvp(velocity, (t0,), (jnp.ones_like(t0),))[1]

    return jax.vmap(one)(theta, dtheta, ddtheta)


def _momentum_balance(model: BipedModel, rep):
    """(Ns, 2) ground force (Fx, Fz) and (Ns,) x_cop * Fz from the momentum balance.

    Force: sum_i m_i (a_i + g z_hat).  Moment about +y at the origin:
    M_ground + g sum m_i x_i = dL/dt, L = sum m_i (z v_x - x v_z) + I theta',
    and a force (Fx, Fz) at (x_cop, 0) has moment -x_cop Fz.
    """
    acc = np.asarray(_link_accelerations(model, rep.theta, rep.dtheta, rep.ddtheta))
    pos = np.asarray(rep.link_pos)
    m, inertia = _masses(model), _inertias(model)
    g = model.gravity_m_s2
    force = (m[:, None] * (acc + np.array([0.0, g]))).sum(axis=1)
    ddth = np.asarray(rep.ddtheta)
    ddth_link = np.concatenate([np.zeros((len(ddth), 1)), ddth], axis=1)[:, _LINK_BODY]
    dl_dt = np.sum(m * (pos[..., 1] * acc[..., 0] - pos[..., 0] * acc[..., 1]), axis=1)
    dl_dt = dl_dt + ddth_link @ inertia
    return force, g * (pos[..., 0] @ m) - dl_dt


@pytest.mark.parametrize(
    "model", [pytest.param(PAPER, id="paper"), pytest.param(OTHER, id="other")]
)
def test_zmp_is_centre_of_pressure_of_the_ground_reactions(model, x64):
    problem = GaitProblem.paper().replace(model=model)
    ks = problem.gait.strike_sample
    for x in _random_gaits(problem, 4, seed=21):
        rep = problem.evaluate(_f64(x))
        forces = np.asarray(rep.foot_force)  # (Ns, 2 feet, (Fx, Fz))
        cop = np.asarray(rep.foot_cop_x)
        zmp = np.asarray(rep.zmp_x)
        # Single support: the stance foot carries everything at the ZMP.
        np.testing.assert_array_equal(forces[:ks, 1], 0.0)
        # Where Fz is below the documented floor (ZMP_FORCE_FLOOR_FRACTION of
        # the weight) x_zmp is the floored quotient, not the centre of pressure.
        floor = dyn.ZMP_FORCE_FLOOR_FRACTION * model.gravity_m_s2 * model.total_mass_kg
        loaded = forces[:ks, 0, 1] > floor
        np.testing.assert_allclose(cop[:ks, 0][loaded], zmp[:ks][loaded], rtol=COP_RTOL)
        want_force, want_moment = _momentum_balance(model, rep)
        f_scale = np.abs(want_force).max()
        np.testing.assert_allclose(
            forces.sum(axis=1), want_force, rtol=0, atol=FORCE_RTOL * f_scale
        )
        # x_zmp Fz = cop_stance Fz_stance + cop_front Fz_front (front 0 in single support)
        # = the moment balance.
        fz = forces[:, :, 1]
        m_scale = np.abs(want_moment).max()
        split = cop[:, 0] * fz[:, 0] + cop[:, 1] * fz[:, 1]
        ok = fz.sum(axis=1) > floor  # x_zmp is N / Fz only above the floor
        np.testing.assert_allclose(
            (zmp * fz.sum(axis=1))[ok], split[ok], rtol=0, atol=MOMENT_RTOL * m_scale
        )
        np.testing.assert_allclose(split, want_moment, rtol=0, atol=MOMENT_RTOL * m_scale)


# ------------------------------------------------------------- stance ankle


@pytest.mark.parametrize("model", MODELS)
def test_stance_ankle_torque_balances_the_stance_foot(model, x64):
    """The stance foot (plate + ankle block) is at rest; about the ankle
    A = (0, l2) its moments (about +y) are: ground force (Fx, Fz) at
    (x_cop, 0): -l2 Fx - x_cop Fz; the plate's weight at x = (lb - la)/2:
    + m1 g (lb - la)/2 (the block's weight acts through A); the servo's
    reaction -tau_1 (tau_1 turns the shank about +y, docs/model.md).  So
    tau_1 = -x_cop Fz - l2 Fx + m1 g (lb - la)/2.  In double support the
    stance foot's own share of the ground reaction enters."""
    problem = GaitProblem.paper().replace(model=model)
    offset = (model.toe_length_m - model.heel_length_m) / 2.0
    for x in _random_gaits(problem, 4, seed=31):
        rep = problem.evaluate(_f64(x))
        fx, fz = np.asarray(rep.foot_force)[:, 0, 0], np.asarray(rep.foot_force)[:, 0, 1]
        cop = np.asarray(rep.foot_cop_x)[:, 0]
        want = (
            -cop * fz - model.ankle_height_m * fx + model.foot_mass_kg * model.gravity_m_s2 * offset
        )
        tau1 = np.asarray(rep.tau)[:, 0]
        np.testing.assert_allclose(tau1, want, rtol=0, atol=TORQUE_RTOL * np.abs(tau1).max())


# ------------------------------------------------------------- energy


@jax.jit
def _energy_and_power(model: BipedModel, gait: GaitSpec, key_poses):
    """Per sample of the spline: E = KE + V (J), the torques' power tau . dq
    in single support (inverse_dynamics) and in double support
    (double_support_torques), and the front foot's contact power
    lambda . J_c theta' (W).  One compile for every model and period (both
    are pytree leaves)."""
    q, dq, ddq = joint_trajectory(key_poses, gait)
    theta, dtheta, ddtheta = (dyn.joint_to_absolute(a) for a in (q, dq, ddq))

    def one(th, dth, ddth, dq_k):
        tau_ss = dyn.inverse_dynamics(model, th, dth, ddth)
        tau_ds, wrench = dyn.double_support_torques(
            model, th, dyn.generalized_forces(model, th, dth, ddth)
        )
        energy = dyn.kinetic_energy(model, th, dth) + dyn.potential_energy(model, th)
        contact = wrench @ (dyn.swing_sole_jacobian(model, th) @ dth)
        return energy, tau_ss @ dq_k, tau_ds @ dq_k, contact

    return jax.vmap(one)(theta, dtheta, ddtheta, dq)


def _energy_balance(model: BipedModel, key_poses: np.ndarray, period_s: float):
    """Along a finely sampled spline: dE/dt by central differences, the powers
    (single support, double support torques, contact), and the samples whose
    stencil stays inside one spline piece."""
    n = ENERGY_SAMPLES
    ks = (0, n * 15 // 20, n * 17 // 20)  # the paper's knots 0, 0.75 T, 0.85 T
    gait = GaitSpec.from_dict({"period_s": period_s, "num_samples": n, "key_pose_samples": ks})
    energy, p_ss, p_ds, p_contact = (
        np.asarray(a) for a in _energy_and_power(model, gait, _f64(key_poses))
    )
    h = period_s / n
    de_dt = np.full(n, np.nan)  # fourth-order central difference
    de_dt[2:-2] = (energy[:-4] - 8.0 * energy[1:-3] + 8.0 * energy[3:-1] - energy[4:]) / (12.0 * h)
    # Stencils reaching across a knot (q''' jumps there) or the wrap are dropped.
    idx = np.arange(n)
    near_knot = np.min(np.abs(idx[:, None] - np.array([*ks, n])[None]), axis=1) <= 1
    keep = ~near_knot & (idx >= 2) & (idx < n - 2)
    single = idx < ks[-1]
    return de_dt, np.where(single, p_ss, p_ds), p_contact, single, keep


@pytest.mark.parametrize("model", MODELS)
def test_energy_balance_along_a_spline(model, x64):
    """d/dt (KE + V) = tau . dq/dt in single support (the stance foot does no
    work); in double support the front foot's wrench adds lambda . J_c theta'
    (D^T tau + J_c^T lambda = Q_theta)."""
    problem = GaitProblem.paper().replace(model=model)
    mid = 0.5 * (problem.lower + problem.upper)
    rng = np.random.default_rng(41)
    for period, spread in ((1.0, 0.3), (0.8, 0.3), (1.0, 1.0)):
        # Gaits in the middle of the bounds +- 30 % (powers of a few W) and
        # one anywhere in bounds (powers up to ~500 W).
        x = mid + spread * (rng.uniform(problem.lower, problem.upper) - mid)
        de_dt, p_tau, p_contact, single, keep = _energy_balance(model, x, period)
        scale = np.abs(p_tau[keep]).max()
        ss, ds = keep & single, keep & ~single
        np.testing.assert_allclose(de_dt[ss], p_tau[ss], rtol=0, atol=ENERGY_RTOL * scale)
        np.testing.assert_allclose(
            de_dt[ds], p_tau[ds] + p_contact[ds], rtol=0, atol=ENERGY_RTOL * scale
        )
        # The contact power is not negligible, so the double-support check bites.
        assert np.abs(p_contact[ds]).max() > 1e3 * ENERGY_RTOL * scale


# ------------------------------------------------------------- impact


_angle = st.floats(-0.8, 0.8, allow_nan=False)
_rate = st.floats(-3.0, 3.0, allow_nan=False)


@jax.jit
def _impact_check(model: BipedModel, theta, dtheta_minus):
    """impact_map plus what the test measures: the sole point's velocity (by
    jvp of the forward kinematics, not J_c) before and after, J_c, M."""
    out = dyn.impact_map(model, theta, dtheta_minus)

    def sole(th):
        return dyn.forward_kinematics(model, th).swing_sole

    v_minus = jax.jvp(sole, (theta,), (dtheta_minus,))[1]
    v_plus = jax.jvp(sole, (theta,), (out.dtheta_plus,))[1]
    jc = dyn.swing_sole_jacobian(model, theta)
    return out, v_minus, v_plus, jc, dyn.mass_matrix(model, theta)


@given(
    theta=st.lists(_angle, min_size=6, max_size=6),
    dtheta=st.lists(_rate, min_size=6, max_size=6),
    model_index=st.integers(0, 2),
)
def test_impact_stops_the_landing_foot_and_loses_energy(theta, dtheta, model_index, x64):
    model = (PAPER, ASYM_FOOT, OTHER)[model_index]
    out, v_minus, v_plus, jc, mass = jax.tree.map(
        np.asarray, _impact_check(model, _f64(theta), _f64(dtheta))
    )
    assume(np.linalg.svd(jc, compute_uv=False)[-1] > IMPACT_MIN_SINGULAR_VALUE)
    dth_minus, dth_plus = np.asarray(dtheta), out.dtheta_plus
    # Sole point and foot angle at rest after the impact.
    foot_minus = np.concatenate([v_minus, dth_minus[5:]])
    foot_plus = np.concatenate([v_plus, dth_plus[5:]])
    scale = max(float(np.abs(foot_minus).max()), float(np.abs(dth_minus).max()), 1e-3)
    np.testing.assert_allclose(foot_plus, 0.0, atol=IMPACT_RTOL * scale)

    ke_minus = 0.5 * dth_minus @ mass @ dth_minus
    ke_plus = 0.5 * dth_plus @ mass @ dth_plus
    jump = dth_minus - dth_plus
    assert ke_plus <= ke_minus + IMPACT_ENERGY_ATOL
    assert float(out.energy_loss_j) == pytest.approx(ke_minus - ke_plus, abs=IMPACT_ENERGY_ATOL)
    # Carnot: a plastic impact loses exactly the kinetic energy of the jump.
    assert float(out.energy_loss_j) == pytest.approx(
        0.5 * jump @ mass @ jump, abs=IMPACT_ENERGY_ATOL
    )
    # The impulse acts through the contact: M (theta'+ - theta'-) = J_c^T F.
    np.testing.assert_allclose(
        mass @ -jump, jc.T @ out.impulse, atol=IMPACT_RTOL * max(np.abs(mass @ jump).max(), 1e-9)
    )


# ------------------------------------------------------------- spline


SPLINE_GAITS = [
    pytest.param(GaitSpec.paper(), id="paper"),
    pytest.param(GaitSpec.from_dict({"period_s": 0.8}), id="T0.8"),
    pytest.param(GaitSpec.from_dict({"key_pose_samples": (0, 12, 16)}), id="ks0_12_16"),
    pytest.param(
        GaitSpec.from_dict({"num_samples": 30, "key_pose_samples": (0, 20, 27), "period_s": 1.3}),
        id="ns30",
    ),
]


def _one_sided_derivatives(key_poses, gait, t0: float, side: int) -> np.ndarray:
    """(3, 6): q, q', q'' at t0 from one side, by the cubic through four
    spline_eval values on that side (exact for a cubic piece).

    side = -1 uses t0 - d, t0 - 2d, t0 - 3d, t0 - 4d; side = +1 uses t0 .. t0 + 3d.
    """
    d = SPLINE_FIT_STEP_S * gait.period_s
    offsets = -d * np.arange(1, 5) if side < 0 else d * np.arange(4)
    q = spline_eval(key_poses, gait, t0 + offsets)  # (4, 6)
    vander = np.vander(offsets, 4, increasing=True)  # q(t0 + s) = c0 + c1 s + c2 s^2 + c3 s^3
    c = np.linalg.solve(vander, q)
    return np.stack([c[0], c[1], 2.0 * c[2]])


def _assert_rows_close(got: np.ndarray, want: np.ndarray) -> None:
    """(3, 6) q, q', q'' compared row by row, each relative to its largest entry."""
    for order, (a, b) in enumerate(zip(got, want, strict=True)):
        atol = SPLINE_RATE_RTOL * max(float(np.abs(b).max()), 1.0)
        np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=f"derivative {order}")


@pytest.mark.parametrize("gait", SPLINE_GAITS)
def test_spline_passes_through_key_poses(gait, x64):
    problem = GaitProblem.paper().replace(gait=gait)
    for x in _random_gaits(problem, 3, seed=51):
        q, _, _ = joint_trajectory(_f64(x), gait)
        np.testing.assert_allclose(np.asarray(q)[list(gait.key_pose_samples)], x, atol=SPLINE_ATOL)
        times = np.asarray(gait.key_pose_samples) * gait.period_s / gait.num_samples
        np.testing.assert_allclose(spline_eval(x, gait, times), x, atol=SPLINE_ATOL)
        if gait == GaitSpec.paper():  # the report's q is the operator's (one compile)
            rep = problem.evaluate(_f64(x))
            np.testing.assert_allclose(np.asarray(rep.q), np.asarray(q), atol=SPLINE_ATOL)


@pytest.mark.parametrize("gait", SPLINE_GAITS)
def test_spline_is_c2_across_knots_and_the_leg_swap_wrap(gait, x64):
    period = gait.period_s
    knots = np.asarray(gait.key_pose_samples[1:]) * period / gait.num_samples
    for x in _random_gaits(GaitProblem.paper().replace(gait=gait), 3, seed=52):
        for t_knot in knots:
            left = _one_sided_derivatives(x, gait, t_knot, -1)
            right = _one_sided_derivatives(x, gait, t_knot, +1)
            _assert_rows_close(left, right)
        # Wrap: q(T-) = S q(0+), and the same for q', q'' (the legs swap roles).
        end = _one_sided_derivatives(x, gait, period, -1)
        start = _one_sided_derivatives(x, gait, 0.0, +1)
        _assert_rows_close(end, start @ _LEG_SWAP.T)
        np.testing.assert_allclose(end[0], _LEG_SWAP @ x[0], atol=SPLINE_ATOL)
        # spline_eval itself just before T.
        q_before_t = spline_eval(x, gait, np.array([period * (1.0 - 1e-12)]))[0]
        np.testing.assert_allclose(q_before_t, _LEG_SWAP @ x[0], atol=SPLINE_WRAP_ATOL)


@pytest.mark.parametrize("gait", SPLINE_GAITS)
def test_spline_operator_rates_are_the_spline_derivatives(gait, x64):
    """The operator's dq, ddq rows at every sample equal the derivatives of
    spline_eval's curve (right-sided at a knot: the sample opens a piece)."""
    times = np.arange(gait.num_samples) * gait.period_s / gait.num_samples
    for x in _random_gaits(GaitProblem.paper().replace(gait=gait), 2, seed=53):
        q, dq, ddq = (np.asarray(a) for a in joint_trajectory(_f64(x), gait))
        want = np.stack([_one_sided_derivatives(x, gait, t, +1) for t in times], axis=1)
        for got, ref in zip((q, dq, ddq), want, strict=True):
            np.testing.assert_allclose(got, ref, rtol=0, atol=SPLINE_RATE_RTOL * np.abs(ref).max())


def test_fine_operator_is_the_same_spline(x64):
    """A GaitSpec with 10x the samples and the same knot instants gives the
    same curve (every 10th sample) and agrees with spline_eval."""
    coarse = GaitSpec.paper()
    fine = GaitSpec.from_dict({"num_samples": 200, "key_pose_samples": (0, 150, 170)})
    for x in _random_gaits(GaitProblem.paper(), 3, seed=54):
        qc = np.stack([np.asarray(a) for a in joint_trajectory(_f64(x), coarse)])
        qf = np.stack([np.asarray(a) for a in joint_trajectory(_f64(x), fine)])
        np.testing.assert_allclose(
            qf[:, ::10], qc, rtol=0, atol=SPLINE_RATE_RTOL * np.abs(qc).max()
        )
        times = np.arange(200) / 200.0
        np.testing.assert_allclose(qf[0], spline_eval(x, fine, times), atol=SPLINE_ATOL)


# ------------------------------------------------------------- float32 vs float64


@functools.lru_cache(maxsize=4)
def _population_reports(dtype_name: str):
    """Reports of NUM_FLOAT_GAITS random in-bounds gaits in one dtype (cached:
    the float32/float64 tests share one compile per dtype)."""
    problem = GaitProblem.paper()
    x = _random_gaits(problem, NUM_FLOAT_GAITS, seed=61).astype(dtype_name)
    evaluate = jax.jit(jax.vmap(lambda k: gait_report(problem, k)))
    return jax.tree.map(np.asarray, evaluate(jnp.asarray(x)))


def _reports_f32():
    """float32 as users get it (x64 off), whatever the test's config."""
    if jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", False)
        try:
            return _population_reports("float32")
        finally:
            jax.config.update("jax_enable_x64", True)
    return _population_reports("float32")


def _zmp_condition_numbers(rep64) -> np.ndarray:
    """(N, Ns) condition of x_zmp = N / Fz (eq. 8): sum|terms| / |sum| of the
    numerator plus that of Fz, from the float64 report."""
    model = PAPER
    motion = jax.vmap(jax.vmap(lambda a, b, c: dyn.link_motion(model, a, b, c)))(
        _f64(rep64.theta), _f64(rep64.dtheta), _f64(rep64.ddtheta)
    )
    acc, pos = np.asarray(motion.acc), np.asarray(motion.pos)
    m, inertia = _masses(model), _inertias(model)
    wz = acc[..., 1] + model.gravity_m_s2
    ddth_link = np.asarray(motion.ddtheta_all)[..., _LINK_BODY]
    fz_terms = m * wz
    num_terms = np.concatenate(
        [m * wz * pos[..., 0], -m * acc[..., 0] * pos[..., 1], -inertia * ddth_link], axis=-1
    )

    def cond(terms):
        return np.abs(terms).sum(-1) / np.abs(terms.sum(-1))

    return cond(fz_terms) + cond(num_terms)


def _rel(a32, a64):
    a32, a64 = np.asarray(a32, np.float64), np.asarray(a64, np.float64)
    return np.abs(a32 - a64) / np.abs(a64)


def test_float32_cost_agrees_with_float64_on_1000_gaits(x64):
    c64 = _population_reports("float64").cost
    c32 = _reports_f32().cost
    rel = _rel(c32, c64)
    assert rel.max() <= FLOAT32_COST_RTOL, (int((rel > FLOAT32_COST_RTOL).sum()), rel.max())


def _wrench_condition_numbers(rep64) -> np.ndarray:
    """(N, Ns - ks) cond(A), A = D^-T J_c^T, at the double-support samples."""
    ks = GaitSpec.paper().strike_sample
    theta = _f64(rep64.theta[:, ks:])
    jc = np.asarray(jax.vmap(jax.vmap(lambda t: dyn.swing_sole_jacobian(PAPER, t)))(theta))
    a = np.einsum("ij,nkcj->nkic", np.linalg.inv(_D).T, jc)
    s = np.linalg.svd(a, compute_uv=False)
    return s[..., 0] / s[..., -1]


def test_float32_cost_error_is_explained_by_conditioning(x64):
    """Where the 1e-4 requirement fails, and why.  float32 loses digits in two
    ill-conditioned steps: x_zmp = N / Fz (used by ZC and f_k) and the
    double-support wrench solve (used by FC1, FC2, TC).  Asserted: the
    kinematic terms' errors are tiny; the ZMP terms' and the wrench's errors
    are within a rounding factor of eps32 times their condition numbers; every
    well-conditioned gait meets FLOAT32_COST_RTOL; every gait that misses it
    has an ill-conditioned ZMP."""
    r64 = _population_reports("float64")
    r32 = _reports_f32()
    assert r32.cost.dtype == np.float32
    eps32 = float(np.finfo(np.float32).eps)
    for name in ("GC1", "GC2", "VC"):  # their share of the cost error
        err = np.abs(np.asarray(r32.penalty_terms[name], np.float64) - r64.penalty_terms[name])
        assert np.all(err <= FLOAT32_KINEMATIC_RTOL * r64.cost), name

    kappa = _zmp_condition_numbers(r64)  # (N, Ns)
    kappa_zc = np.where(r64.violations["ZC"] > 0, kappa, 0.0).max(axis=1)
    has_zc = r64.penalty_terms["ZC"] > 0
    rel_zc = _rel(r32.penalty_terms["ZC"][has_zc], r64.penalty_terms["ZC"][has_zc])
    # The squared penalty doubles the relative error of the violation.
    assert np.all(rel_zc <= 2.0 * ZMP_ROUNDING_FACTOR * eps32 * kappa_zc[has_zc])
    rel_f = _rel(r32.zmp_term, r64.zmp_term)
    assert np.all(rel_f <= ZMP_ROUNDING_FACTOR * eps32 * kappa.max(axis=1))

    ks = GaitSpec.paper().strike_sample
    cond = _wrench_condition_numbers(r64)  # (N, 3)
    w64, w32 = r64.front_wrench[:, ks:], np.asarray(r32.front_wrench[:, ks:], np.float64)
    wrench_err = np.abs(w32 - w64).max(axis=-1) / np.abs(w64).max(axis=-1)
    assert np.all(wrench_err <= WRENCH_ROUNDING_FACTOR * eps32 * cond)

    rel = _rel(r32.cost, r64.cost)
    well = (kappa_zc <= ZMP_KAPPA_WELL_CONDITIONED) & (
        cond.max(axis=1) <= WRENCH_COND_WELL_CONDITIONED
    )
    assert well.sum() >= 0.8 * NUM_FLOAT_GAITS  # most random gaits
    assert rel[well].max() <= FLOAT32_COST_RTOL
    # The gaits that miss 1e-4 all have an ill-conditioned ZMP.
    assert np.all(kappa_zc[rel > FLOAT32_COST_RTOL] > ZMP_KAPPA_WELL_CONDITIONED)


def test_float32_reports_are_finite(x64):
    rep = _reports_f32()
    for path, leaf in jax.tree_util.tree_leaves_with_path(rep):
        leaf = np.asarray(leaf)
        if leaf.dtype.kind == "f":
            assert np.isfinite(leaf).all(), jax.tree_util.keystr(path)


def _straight_parallel_legs_gaits() -> dict:
    """In-bounds gaits whose heel-strike pose has both knees straight (q2 =
    q5 = 0, the knee lower limit) and equal hips (q3 = q4): the legs are
    parallel, and J_c = d(C_w,x, C_w,z, theta_6)/d theta has rank 2 (its
    position rows are cos and sin multiples of one vector plus the theta_6
    column, which the angle row spans too), whatever the ankles."""
    lo, hi = PAPER.joint_lower_rad, PAPER.joint_upper_rad
    levels = np.linspace(lo, hi, 20)  # EDA_Q's grid with the paper's Nd = 20
    ankle, knee, hip = levels[:, 0], levels[:, 1], levels[:, 2]
    return {
        "hand_picked": np.array(
            [
                [0.1, 0.3, 0.2, -0.2, 0.3, 0.1],
                [0.1, 0.3, 0.2, -0.2, 0.3, 0.1],
                [0.1, 0.0, 0.3, 0.3, 0.0, 0.0],
            ]
        ),
        "edaq_grid_nd20": np.array(
            [
                [ankle[12], knee[5], hip[11], hip[8], knee[6], ankle[9]],
                [ankle[12], knee[8], hip[12], hip[6], knee[9], ankle[11]],
                [ankle[11], knee[0], hip[6], hip[6], knee[0], ankle[12]],
            ]
        ),
    }


@pytest.mark.parametrize("name", ["hand_picked", "edaq_grid_nd20"])
def test_report_finite_at_straight_parallel_legs(name, x64):
    problem = GaitProblem.paper()
    x = _straight_parallel_legs_gaits()[name]
    assert np.all(x >= problem.lower) and np.all(x <= problem.upper)
    rep = problem.evaluate(_f64(x))
    bad = [
        jax.tree_util.keystr(path)
        for path, leaf in jax.tree_util.tree_leaves_with_path(rep)
        if np.asarray(leaf).dtype.kind == "f" and not np.isfinite(np.asarray(leaf)).all()
    ]
    assert not bad, bad
    assert math.isfinite(float(rep.cost))


# ------------------------------------------------------------- gradients


@functools.cache
def _grad_fn(problem: GaitProblem):
    return jax.jit(jax.grad(problem.cost))


def _check_gradient(problem: GaitProblem, x: np.ndarray) -> int:
    """Compare jax.grad with central differences; return how many of the 18
    coordinates were compared.  A coordinate is skipped when an absolute
    value of eq. (10) (|tau_kj| or |x_zmp - d|) changes sign inside the step:
    there the cost has a kink and a central difference is not a derivative."""
    grad = np.asarray(_grad_fn(problem)(_f64(x)))
    assert np.isfinite(grad).all()
    base = problem.evaluate(_f64(x))

    def kink_signs(rep):
        return np.concatenate(
            [
                np.sign(np.asarray(rep.tau)).ravel(),
                np.sign(np.asarray(rep.zmp_x - rep.zmp_desired_x)),
            ]
        )

    signs0 = kink_signs(base)
    fd = np.full(18, np.nan)
    for j in range(18):
        step = np.zeros(18)
        step[j] = FD_STEP_RAD
        step = step.reshape(3, 6)
        rp, rm = problem.evaluate(_f64(x + step)), problem.evaluate(_f64(x - step))
        if np.array_equal(kink_signs(rp), signs0) and np.array_equal(kink_signs(rm), signs0):
            fd[j] = (float(rp.cost) - float(rm.cost)) / (2.0 * FD_STEP_RAD)
    compared = np.isfinite(fd)
    g = grad.ravel()
    np.testing.assert_allclose(g[compared], fd[compared], rtol=0, atol=GRAD_RTOL * np.abs(g).max())
    return int(compared.sum())


def test_gradient_matches_finite_differences_on_random_gaits(x64):
    problem = GaitProblem.paper()
    for x in _random_gaits(problem, NUM_GRAD_GAITS, seed=71):
        assert _check_gradient(problem, x) >= 16


def test_gradient_matches_finite_differences_near_the_optimum(x64):
    """After ADAM_STEPS Adam steps (projected on the bounds) from near the
    middle of the bounds: the cost has dropped by orders of magnitude, the
    gradient is small and kinks are close, and jax.grad still agrees."""
    problem = GaitProblem.paper()
    lo, hi = problem.lower, problem.upper
    mid = 0.5 * (lo + hi)
    rng = np.random.default_rng(72)
    x = mid + 0.1 * (rng.uniform(lo, hi) - mid)
    start = float(problem.evaluate(_f64(x)).cost)
    grad_fn = _grad_fn(problem)
    m1, m2 = np.zeros_like(x), np.zeros_like(x)
    lr, b1, b2 = 0.01, 0.9, 0.999
    for k in range(1, ADAM_STEPS + 1):
        g = np.asarray(grad_fn(_f64(x)))
        m1, m2 = b1 * m1 + (1 - b1) * g, b2 * m2 + (1 - b2) * g**2
        x = np.clip(x - lr * (m1 / (1 - b1**k)) / (np.sqrt(m2 / (1 - b2**k)) + 1e-8), lo, hi)
    end = float(problem.evaluate(_f64(x)).cost)
    assert end < 1e-2 * start, (start, end)
    assert _check_gradient(problem, x) >= 14


# ------------------------------------------------------------- no recompilation


def test_population_cost_does_not_recompile():
    problem = GaitProblem.paper()
    cache = problem_module._population_cost
    x = jnp.asarray(_random_gaits(problem, 13, seed=81), jnp.float32)
    before = cache._cache_size()
    problem.population_cost(x).block_until_ready()
    size = cache._cache_size()
    assert size in (before, before + 1)  # + 1 unless an earlier test used this shape
    # Same shape; new gaits; a new, equal problem; other weights (leaves, not
    # static structure): no new compilation.
    problem.population_cost(x + 0.01).block_until_ready()
    GaitProblem.paper().population_cost(x).block_until_ready()
    reweighted = problem.replace(weights=CostWeights.from_dict({"w_f": 0.7, "zc": 10.0}))
    reweighted.population_cost(x).block_until_ready()
    assert cache._cache_size() == size
