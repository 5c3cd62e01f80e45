"""Self-checks of the NumPy reference (tests/reference_numpy.py) on physical identities.

Independent of the JAX code: the reference is compared with itself through
routes that share no formula (direct sums of gravity moments, energy balance
along the gait, finite differences of positions, the spline conditions).
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import edaq_jax.biped.reference_numpy as ref  # noqa: E402
from edaq_jax.biped.gait import GaitSpec  # noqa: E402
from edaq_jax.biped.model import BipedModel  # noqa: E402

# Spline identities are exact up to the dense 72 x 72 solve: a few hundred ulps
# of the O(1) key poses and their (1/h, 1/h^2)-scaled derivatives.
SPLINE_ATOL = 1e-9
# Static torques: two exact float64 routes (Lagrangian G vs direct moment sums),
# values O(0.1..1) N m; only rounding separates them.
STATIC_TORQUE_ATOL = 1e-12
# Static ZMP vs centre of mass: same, lengths O(0.1) m.
STATIC_ZMP_ATOL = 1e-13
# Energy balance with central differences in time, step ENERGY_DT: truncation
# error ~ dt^2 * (third time derivative) ~ 1e-10 of the power scale, rounding
# ~ eps * E / dt ~ 1e-12; 1e-6 of the power scale leaves a wide margin.
ENERGY_DT = 1e-5
ENERGY_RTOL = 1e-6
# Finite-difference Jacobians (central, step FD_STEP rad): truncation
# ~ step^2 * L ~ 1e-13 m, rounding ~ eps * L / step ~ 1e-11 m; lengths O(0.1) m.
FD_STEP = 1e-6
FD_ATOL = 1e-8
# Identities of linear solves (impact, double-support wrench): rounding only,
# relative to the size of the terms.
SOLVE_RTOL = 1e-10

MODEL = BipedModel.paper()
# An asymmetric foot exercises the plate offset (lb - la)/2 along f(theta_6).
MODEL_ASYM = BipedModel.from_dict({"heel_length_m": 0.03, "toe_length_m": 0.08})
GAIT = GaitSpec.paper()
MODELS = [pytest.param(MODEL, id="paper"), pytest.param(MODEL_ASYM, id="asym_foot")]


def random_key_poses(seed: int, model=MODEL) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = model.joint_lower_rad, model.joint_upper_rad
    return rng.uniform(lo, hi, size=(3, 6)) * 0.6 + 0.2 * (lo + hi)


def random_state(seed: int, scale_rate: float = 1.0):
    rng = np.random.default_rng(seed)
    th = rng.uniform(-0.6, 0.6, 6)
    dth = rng.uniform(-2.0, 2.0, 6) * scale_rate
    ddth = rng.uniform(-10.0, 10.0, 6) * scale_rate
    return th, dth, ddth


# ----------------------------------------------------------------- spline


@pytest.mark.parametrize("period", [1.0, 0.7])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_spline_interpolates_and_is_leg_swap_periodic(period, seed):
    gait = GaitSpec.from_dict({"period_s": period})
    kp = random_key_poses(seed)
    c = ref.spline_coefficients(kp, gait)
    knots = ref.spline_knots(gait)
    np.testing.assert_allclose(knots, [0.0, 0.75 * period, 0.85 * period, period])
    S = np.zeros((6, 6))
    S[np.arange(6), ref.LEG_SWAP_REF] = 1.0
    for i in range(3):
        q, _, _ = ref.spline_eval_at(c, knots, knots[i])
        np.testing.assert_allclose(q, kp[i], atol=SPLINE_ATOL)
    q0, dq0, ddq0 = ref.spline_eval_at(c, knots, 0.0)
    qT, dqT, ddqT = ref.spline_eval_at(c, knots, period)
    np.testing.assert_allclose(qT, S @ q0, atol=SPLINE_ATOL)
    np.testing.assert_allclose(dqT, S @ dq0, atol=SPLINE_ATOL)
    np.testing.assert_allclose(ddqT, S @ ddq0, atol=SPLINE_ATOL)
    # C0, C1, C2 at the internal knots: polynomial of the left interval at its end
    for i in (1, 2):
        h = knots[i] - knots[i - 1]
        a, b, cc, d = np.moveaxis(c[i - 1], -1, 0)
        left = (a + b * h + cc * h**2 + d * h**3, b + 2 * cc * h + 3 * d * h**2, 2 * cc + 6 * d * h)
        right = ref.spline_eval_at(c, knots, knots[i])
        for lv, rv in zip(left, right, strict=True):
            np.testing.assert_allclose(lv, rv, atol=SPLINE_ATOL)


def test_evaluate_samples_hit_key_poses():
    kp = random_key_poses(3)
    out = ref.reference_evaluate(kp, MODEL, GAIT)
    for i, k in enumerate(GAIT.key_pose_samples):
        np.testing.assert_allclose(out["q"][k], kp[i], atol=SPLINE_ATOL)
    assert out["double_support"].tolist() == [k >= 17 for k in range(20)]


def test_spline_keeps_a_leg_swap_symmetric_constant_pose():
    # A constant pose that is leg-swap symmetric (S q = q) is reproduced exactly.
    q = np.array([0.1, 0.3, -0.2, -0.2, 0.3, 0.1])
    kp = np.tile(q, (3, 1))
    c = ref.spline_coefficients(kp, GAIT)
    knots = ref.spline_knots(GAIT)
    for t in np.linspace(0.0, 1.0, 11):
        qq, dq, ddq = ref.spline_eval_at(c, knots, t)
        np.testing.assert_allclose(qq, q, atol=SPLINE_ATOL)
        np.testing.assert_allclose(dq, 0.0, atol=SPLINE_ATOL)
        np.testing.assert_allclose(ddq, 0.0, atol=SPLINE_ATOL)


# ----------------------------------------------------------------- angles


def test_joint_to_absolute_inverts_d():
    rng = np.random.default_rng(5)
    q = rng.normal(size=6)
    th = ref.joint_to_absolute(q)
    np.testing.assert_allclose(ref.d_matrix() @ th, q, atol=1e-15)


# ----------------------------------------------------------------- kinematics


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_link_table_matches_chain_positions(model, seed):
    th, _, _ = random_state(seed)
    kin = ref.chain_kinematics(model, th, np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(
        ref.link_positions_from_table(model, th), kin["link_pos"], atol=1e-15
    )
    # landmarks against docs/model.md: sole, heel, toe of the swing foot
    f6 = np.array([np.cos(th[5]), -np.sin(th[5])])
    np.testing.assert_allclose(kin["heel_w"], kin["sole_w"] - model.heel_length_m * f6, atol=1e-15)
    np.testing.assert_allclose(kin["toe_w"], kin["sole_w"] + model.toe_length_m * f6, atol=1e-15)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1])
def test_swing_sole_jacobian_matches_finite_difference(model, seed):
    th, _, _ = random_state(seed)
    J = ref.swing_sole_jacobian(model, th)
    Jfd = np.zeros((3, 6))
    for b in range(6):
        d = np.zeros(6)
        d[b] = FD_STEP
        kp = ref.chain_kinematics(model, th + d, np.zeros(6), np.zeros(6))
        km = ref.chain_kinematics(model, th - d, np.zeros(6), np.zeros(6))
        Jfd[:2, b] = (kp["sole_w"] - km["sole_w"]) / (2 * FD_STEP)
        Jfd[2, b] = 1.0 if b == 5 else 0.0  # the third row is theta_6 itself
    np.testing.assert_allclose(J, Jfd, atol=FD_ATOL)


def _link_jacobians_fd(model, th):
    """(9, 2, 6) d p_i / d theta by central differences of the chain positions."""
    out = np.zeros((9, 2, 6))
    for b in range(6):
        d = np.zeros(6)
        d[b] = FD_STEP
        pp = ref.chain_kinematics(model, th + d, np.zeros(6), np.zeros(6))["link_pos"]
        pm = ref.chain_kinematics(model, th - d, np.zeros(6), np.zeros(6))["link_pos"]
        out[:, :, b] = (pp - pm) / (2 * FD_STEP)
    return out


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lagrangian_equals_dalembert(model, seed):
    """Q_b = sum_i m_i dp_i/dtheta_b . (a_i + g z) + I_b theta''_b (docs/model.md)."""
    P = ref._Params(model)
    th, dth, ddth = random_state(seed)
    Jl = _link_jacobians_fd(model, th)
    kin = ref.chain_kinematics(model, th, dth, ddth)
    w = kin["link_acc"] + np.array([0.0, P.g])
    Q = ref.body_inertias(model) * ddth
    for i in range(9):
        Q = Q + P.mass[i] * (Jl[i].T @ w[i])
    Q_lag = ref.generalized_forces(model, th, dth, ddth)
    scale = np.max(np.abs(Q))
    np.testing.assert_allclose(Q_lag, Q, atol=FD_ATOL * 100 * scale)
    # mass matrix = sum m J^T J + diag(I)
    M = np.diag(ref.body_inertias(model))
    for i in range(9):
        M = M + P.mass[i] * Jl[i].T @ Jl[i]
    np.testing.assert_allclose(ref.mass_matrix(model, th), M, atol=FD_ATOL)


# ----------------------------------------------------------------- static pose


def _static_torques_direct(model, th):
    """Holding torque of each joint from the gravity moment of the links beyond it.

    The gravity moment about +y of the links beyond joint point J is
    g sum m_i (x_i - J_x); the holding torque on them is its negative.  The sign
    of tau_j is + when raising q_j (proximal part held) turns the distal part
    about +y, - when it turns it the other way (q2, q4, q6 = proximal - distal).
    """
    P = ref._Params(model)
    kin = ref.chain_kinematics(model, th, np.zeros(6), np.zeros(6))
    x = kin["link_pos"][:, 0]
    joints = [
        (kin["ankle_s"], range(2, 9), +1.0),  # q1 = th1: distal turns +
        (kin["knee_s"], range(3, 9), -1.0),  # q2 = th1 - th2: distal turns -
        (kin["hip"], range(4, 9), +1.0),  # q3 = th3 - th2: torso + swing leg turn +
        (kin["hip"], range(5, 9), -1.0),  # q4 = th3 - th4
        (kin["knee_w"], range(6, 9), +1.0),  # q5 = th5 - th4
        (kin["ankle_w"], range(7, 9), -1.0),  # q6 = th5 - th6
    ]
    tau = np.zeros(6)
    for j, (pt, links, sign) in enumerate(joints):
        moment = P.g * sum(P.mass[i] * (x[i] - pt[0]) for i in links)
        tau[j] = sign * (-moment)
    return tau


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_static_pose_torques_and_zmp(model, seed):
    P = ref._Params(model)
    q = random_key_poses(seed, model)[0]
    th = ref.joint_to_absolute(q)
    z = np.zeros(6)
    Q = ref.generalized_forces(model, th, z, z)
    tau = np.linalg.solve(ref.d_matrix().T, Q)
    np.testing.assert_allclose(tau, _static_torques_direct(model, th), atol=STATIC_TORQUE_ATOL)
    kin = ref.chain_kinematics(model, th, z, z)
    x_zmp, F, _ = ref.zmp_and_force(model, kin)
    com_x = float(P.mass @ kin["link_pos"][:, 0]) / P.m_total
    assert abs(x_zmp - com_x) < STATIC_ZMP_ATOL
    np.testing.assert_allclose(F, [0.0, P.m_total * P.g], atol=1e-12)


# ----------------------------------------------------------------- energy


def _state_at(coeffs, knots, t):
    q, dq, ddq = ref.spline_eval_at(coeffs, knots, t)
    return ref.joint_to_absolute(q), ref.joint_to_absolute(dq), ref.joint_to_absolute(ddq), dq


def _kinetic_direct(model, th, dth):
    """KE from link velocities (the chain acceleration formula with rates 0, theta'' = theta')."""
    P = ref._Params(model)
    v = ref.chain_kinematics(model, th, np.zeros(6), dth)["link_acc"]
    Ib = ref.body_inertias(model)
    return 0.5 * float(sum(P.mass[i] * v[i] @ v[i] for i in range(9))) + 0.5 * float(Ib @ dth**2)


def _potential_direct(model, th):
    P = ref._Params(model)
    z = ref.chain_kinematics(model, th, np.zeros(6), np.zeros(6))["link_pos"][:, 1]
    return P.g * float(P.mass @ z)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_energy_balance_single_support(model, seed):
    kp = random_key_poses(seed, model)
    coeffs = ref.spline_coefficients(kp, GAIT)
    knots = ref.spline_knots(GAIT)
    D = ref.d_matrix()
    for t in (0.11, 0.37, 0.62, 0.8):  # inside the single-support intervals
        th, dth, ddth, dq = _state_at(coeffs, knots, t)
        tau = np.linalg.solve(D.T, ref.generalized_forces(model, th, dth, ddth))
        thp, dthp, _, _ = _state_at(coeffs, knots, t + ENERGY_DT)
        thm, dthm, _, _ = _state_at(coeffs, knots, t - ENERGY_DT)
        dKE = (_kinetic_direct(model, thp, dthp) - _kinetic_direct(model, thm, dthm)) / (
            2 * ENERGY_DT
        )
        dV = (_potential_direct(model, thp) - _potential_direct(model, thm)) / (2 * ENERGY_DT)
        power = float(tau @ dq)
        scale = abs(power) + abs(dV) + abs(dKE)
        assert abs(dKE - (power - dV)) < ENERGY_RTOL * scale, (t, dKE, power, dV)
        # the Lagrangian kinetic energy equals the direct one
        assert abs(ref.kinetic_energy(model, th, dth) - _kinetic_direct(model, th, dth)) < 1e-14


@pytest.mark.parametrize("model", MODELS)
def test_energy_balance_double_support_with_contact_power(model):
    """In double support the servo power plus the front-contact power balances."""
    kp = random_key_poses(7, model)
    coeffs = ref.spline_coefficients(kp, GAIT)
    knots = ref.spline_knots(GAIT)
    out = ref.reference_evaluate(kp, model, GAIT)
    for k in (17, 18, 19):
        t = out["t"][k] + 0.013  # off the knot, still in double support
        th, dth, ddth, dq = _state_at(coeffs, knots, t)
        Q = ref.generalized_forces(model, th, dth, ddth)
        Jc = ref.swing_sole_jacobian(model, th)
        b = np.linalg.solve(ref.d_matrix().T, Q)
        A = np.linalg.solve(ref.d_matrix().T, Jc.T)
        lam = np.linalg.lstsq(A, b, rcond=None)[0]
        tau = b - A @ lam
        thp, dthp, _, _ = _state_at(coeffs, knots, t + ENERGY_DT)
        thm, dthm, _, _ = _state_at(coeffs, knots, t - ENERGY_DT)
        dKE = (_kinetic_direct(model, thp, dthp) - _kinetic_direct(model, thm, dthm)) / (
            2 * ENERGY_DT
        )
        dV = (_potential_direct(model, thp) - _potential_direct(model, thm)) / (2 * ENERGY_DT)
        power = float(tau @ dq) + float(lam @ (Jc @ dth))
        scale = abs(power) + abs(dV) + abs(dKE)
        assert abs(dKE - (power - dV)) < ENERGY_RTOL * scale


def _momenta_direct(model, th, dth):
    """(linear momentum (2,), angular momentum about the origin, about +y)."""
    P = ref._Params(model)
    kin = ref.chain_kinematics(model, th, np.zeros(6), dth)
    v, r = kin["link_acc"], kin["link_pos"]  # link_acc here is the velocity
    p = sum(P.mass[i] * v[i] for i in range(9))
    # (r x v)_y = z v_x - x v_z; a body turning about +y has omega = theta'
    L = sum(P.mass[i] * (r[i, 1] * v[i, 0] - r[i, 0] * v[i, 1]) for i in range(9))
    L += float(ref.body_inertias(model) @ dth)
    return p, L


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1])
def test_zmp_and_force_from_momentum_balance(model, seed):
    """F = dp/dt + m g z; its moment about the origin, -x_zmp F_z, equals dL/dt - g sum m x."""
    P = ref._Params(model)
    kp = random_key_poses(seed, model)
    coeffs = ref.spline_coefficients(kp, GAIT)
    knots = ref.spline_knots(GAIT)
    for t in (0.11, 0.5, 0.8, 0.9):
        th, dth, ddth, _ = _state_at(coeffs, knots, t)
        kin = ref.chain_kinematics(model, th, dth, ddth)
        x_zmp, F, _ = ref.zmp_and_force(model, kin)
        thp, dthp, _, _ = _state_at(coeffs, knots, t + ENERGY_DT)
        thm, dthm, _, _ = _state_at(coeffs, knots, t - ENERGY_DT)
        pp, Lp = _momenta_direct(model, thp, dthp)
        pm, Lm = _momenta_direct(model, thm, dthm)
        dp = (pp - pm) / (2 * ENERGY_DT)
        dL = (Lp - Lm) / (2 * ENERGY_DT)
        F_direct = dp + np.array([0.0, P.m_total * P.g])
        np.testing.assert_allclose(F, F_direct, atol=ENERGY_RTOL * np.max(np.abs(F)))
        g_moment = P.g * float(P.mass @ kin["link_pos"][:, 0])
        x_direct = (g_moment - dL) / F[1]
        assert abs(x_zmp - x_direct) < ENERGY_RTOL * (abs(g_moment) + abs(dL)) / abs(F[1])


# ----------------------------------------------------------------- double support, impact


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_double_support_wrench_identities(model, seed):
    kp = random_key_poses(seed, model)
    out = ref.reference_evaluate(kp, model, GAIT)
    D = ref.d_matrix()
    for k in range(20):
        tau, Q, lam = out["tau"][k], out["generalized_forces"][k], out["front_wrench"][k]
        th = out["theta"][k]
        scale = np.max(np.abs(Q)) + 1e-300
        if not out["double_support"][k]:
            assert np.all(lam == 0.0)
            np.testing.assert_allclose(D.T @ tau, Q, atol=SOLVE_RTOL * scale)
            assert out["rear_cop"][k] == out["zmp_x"][k]
            continue
        Jc = ref.swing_sole_jacobian(model, th)
        np.testing.assert_allclose(D.T @ tau + Jc.T @ lam, Q, atol=SOLVE_RTOL * scale)
        # minimum norm: tau is orthogonal to every admissible change D^-T J^T dlam
        A = np.linalg.solve(D.T, Jc.T)
        np.testing.assert_allclose(A.T @ tau, 0.0, atol=SOLVE_RTOL * scale)
        # the two feet's forces add up to the total, their cops to the zmp moment
        F = out["ground_force"][k]
        np.testing.assert_allclose(out["rear_force"][k] + lam[:2], F, rtol=1e-14)
        Fz = F[1]
        mom = out["rear_cop"][k] * out["rear_force"][k][1] + out["front_cop"][k] * lam[1]
        assert abs(mom - out["zmp_x"][k] * Fz) < SOLVE_RTOL * abs(Fz) * 10
        # the front wrench is equivalent to its force at (x_f, 0): same moment about C_w
        C = out["sole_w"][k]
        moment_of_cop_force = -C[1] * lam[0] - (out["front_cop"][k] - C[0]) * lam[1]
        assert abs(moment_of_cop_force - lam[2]) < SOLVE_RTOL * (abs(lam[2]) + 1.0)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_impact_identities(model, seed):
    kp = random_key_poses(seed, model)
    out = ref.reference_evaluate(kp, model, GAIT)
    k = GAIT.key_pose_samples[-1]
    th = out["theta"][k]
    dm, dp = out["dtheta"][k], out["impact_dtheta_plus"]
    Jc = ref.swing_sole_jacobian(model, th)
    M = ref.mass_matrix(model, th)
    scale = np.max(np.abs(M @ dm)) + 1e-300
    np.testing.assert_allclose(Jc @ dp, 0.0, atol=SOLVE_RTOL * np.max(np.abs(Jc @ dm)) + 1e-15)
    np.testing.assert_allclose(M @ (dp - dm), Jc.T @ out["impact_impulse"], atol=SOLVE_RTOL * scale)
    assert out["impact_energy_loss"] >= -1e-15
    # energy loss = the kinetic energy of the velocity jump (Carnot)
    jump = 0.5 * float((dm - dp) @ M @ (dm - dp))
    assert abs(out["impact_energy_loss"] - jump) < SOLVE_RTOL * (jump + 1e-12) * 10


# ----------------------------------------------------------------- cost assembly


def test_cost_terms_add_up_and_weights_scale():
    kp = random_key_poses(4)
    out = ref.reference_evaluate(kp, MODEL, GAIT)
    total = out["zmp_term"] + out["torque_term"] + out["penalty_term"] + out["impact_term"]
    assert out["total"] == pytest.approx(total, rel=1e-15)
    assert ref.reference_cost(kp, MODEL, GAIT) == out["total"]
    w = {"w_f": 1.0, "w_g": 0.0, "penalty": {c: 0.0 for c in ref.CONSTRAINTS}, "impact": 2.0}
    out2 = ref.reference_evaluate(kp, MODEL, GAIT, w)
    assert out2["zmp_term"] == pytest.approx(2 * out["zmp_term"], rel=1e-14)
    assert out2["torque_term"] == 0.0 and out2["penalty_term"] == 0.0
    P = ref._Params(MODEL)
    e_ref = P.m_total * P.g * P.leg_length
    assert out2["impact_term"] == pytest.approx(2.0 * out["impact_energy_loss"] / e_ref)
    for name in ref.CONSTRAINTS:
        v = out["violations"][name]
        assert v.shape == (20,) and np.all(v >= 0.0)
    assert np.all(out["violations"]["FC2"][:17] == 0.0)


def test_single_support_interval_and_torso_check():
    kp = random_key_poses(6)
    out = ref.reference_evaluate(kp, MODEL, GAIT)
    np.testing.assert_allclose(out["support_lo"][:17], -MODEL.heel_length_m)
    np.testing.assert_allclose(out["support_hi"][:17], MODEL.toe_length_m)
    assert np.all(out["support_lo"][17:] <= -MODEL.heel_length_m)
    assert np.all(out["support_hi"][17:] >= MODEL.toe_length_m)
