"""Independent plain-NumPy reference of the whole gait cost for one gait.

A test oracle for the JAX implementation, written only from docs/model.md, the
``BipedModel`` field names (edaq_jax/biped/model.py) and the ``GaitSpec`` field
names (edaq_jax/biped/gait.py).  It deliberately takes other routes than the
vectorised JAX code:

- the leg-swap-periodic C2 cubic spline is one dense linear system in the
  polynomial coefficients of every interval and joint (solved for the actual
  period, no unit-period operator);
- the inverse dynamics are the Lagrangian closed form
  ``M(theta) theta'' + h(theta, theta') + G(theta)`` with coefficients
  ``A_bc cos(theta_b - theta_c) + B_bc sin(theta_b - theta_c)`` assembled from
  how each link centre depends on each body angle (a per-link table);
- link accelerations for the ZMP come from a point-by-point recursion along
  the chain (a second, separate kinematics route);
- the contact Jacobian of the swing sole point is differentiated by hand;
- the double-support wrench is a least-squares solve (``numpy.linalg.lstsq``),
  the impact a block solve (``numpy.linalg.solve``).

Everything is float64 numpy with Python loops; no JAX.

Conventions (docs/model.md): x forward, z up, angles about +y, positive when
the upper end of a body tilts forward.  ``e(t) = (sin t, cos t)``,
``f(t) = (cos t, -sin t)``.  Bodies 0..6 = stance foot (fixed, angle 0),
stance shank, stance thigh, torso, swing thigh, swing shank, swing foot; the
arrays ``theta`` hold bodies 1..6.  Links 0..8 = stance plate, stance ankle
block, stance shank, stance thigh, torso, swing thigh, swing shank, swing
ankle block, swing plate.

One module over 500 lines on purpose: an oracle must stand alone, importing
nothing of the JAX implementation it checks (only field names), so it is not
split into pieces that other modules could start to share.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

ZMP_FORCE_FLOOR_FRACTION = 0.01  # an independent copy of the documented constant

NJ = 6  # joints = moving bodies
NL = 9  # links
LEG_SWAP_REF = (5, 4, 3, 2, 1, 0)
CONSTRAINTS = ("GC1", "GC2", "FC1", "FC2", "VC", "TC", "ZC")
# Checked on the dense grid only (docs/model.md, "Feasibility between samples").
DENSE_ONLY = ("ZM", "GND", "SOLE", "TP")
GROUND_ROUNDING_REF_M = 1e-6  # an independent copy of the documented allowance

DEFAULT_WEIGHTS = {
    "w_f": 0.5,
    "w_g": 0.5,
    "penalty": {name: 100.0 for name in CONSTRAINTS + DENSE_ONLY},
    "impact": 0.0,
}

# Body (0..6) that carries each link 0..8.
LINK_BODY = (0, 0, 1, 2, 3, 4, 5, 6, 6)


# --------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------


def _f(x: Any) -> float:
    return float(np.asarray(x, dtype=np.float64))


class _Params:
    """Plain floats read from a BipedModel and a GaitSpec."""

    def __init__(self, model: Any, gait: Any = None) -> None:
        self.la = _f(model.heel_length_m)
        self.lb = _f(model.toe_length_m)
        self.l1 = self.la + self.lb
        self.l2 = _f(model.ankle_height_m)
        self.l3 = _f(model.shank_length_m)
        self.l4 = _f(model.thigh_length_m)
        self.l5 = _f(model.torso_length_m)
        self.m1 = _f(model.foot_mass_kg)
        self.m2 = _f(model.ankle_mass_kg)
        self.m3 = _f(model.shank_mass_kg)
        self.m4 = _f(model.thigh_mass_kg)
        self.m5 = _f(model.torso_mass_kg)
        self.g = _f(model.gravity_m_s2)
        self.torque_limit = _f(model.torque_limit_nm)
        self.speed_limit = _f(model.joint_speed_limit_rad_s)
        self.mu = _f(model.friction_coefficient)
        lo = {k: _f(getattr(model, f"{k}_lower_rad")) for k in ("ankle", "knee", "hip")}
        hi = {k: _f(getattr(model, f"{k}_upper_rad")) for k in ("ankle", "knee", "hip")}
        kinds = ("ankle", "knee", "hip", "hip", "knee", "ankle")
        self.q_lower = np.array([lo[k] for k in kinds])
        self.q_upper = np.array([hi[k] for k in kinds])
        self.mass = np.array(
            [self.m1, self.m2, self.m3, self.m4, self.m5, self.m4, self.m3, self.m2, self.m1]
        )
        lengths = [self.l1, self.l2, self.l3, self.l4, self.l5, self.l4, self.l3, self.l2, self.l1]
        self.inertia = np.array([m * L * L / 12.0 for m, L in zip(self.mass, lengths, strict=True)])
        self.m_total = float(sum(self.mass))
        self.leg_length = self.l2 + self.l3 + self.l4
        # Offset of a foot plate centre ahead of its sole point.
        self.plate_offset = 0.5 * (self.lb - self.la)
        if gait is not None:
            self.T = _f(gait.period_s)
            self.step = _f(gait.step_length_m)
            self.Dh = _f(gait.swing_height_m)
            self.tol = _f(gait.foothold_tolerance_m)
            self.tol_h = _f(gait.swing_height_tolerance_m)
            self.Ns = int(gait.num_samples)
            self.key_samples = tuple(int(k) for k in gait.key_pose_samples)
            self.zmp_margin = _f(gait.zmp_margin_m)
            self.sole_tol = _f(gait.sole_tolerance_m)
            self.torso_limit = _f(gait.torso_pitch_limit_rad)


def _e(t: float) -> np.ndarray:
    return np.array([math.sin(t), math.cos(t)])


def _fw(t: float) -> np.ndarray:
    return np.array([math.cos(t), -math.sin(t)])


# --------------------------------------------------------------------------
# Spline: one dense system in the polynomial coefficients
# --------------------------------------------------------------------------


def spline_knots(gait: Any) -> np.ndarray:
    """Knot times (s): the key-pose instants and T."""
    p = _gait_params(gait)
    return np.array([k * p["T"] / p["Ns"] for k in p["keys"]] + [p["T"]])


def _gait_params(gait: Any) -> dict:
    return {
        "T": _f(gait.period_s),
        "Ns": int(gait.num_samples),
        "keys": tuple(int(k) for k in gait.key_pose_samples),
    }


def spline_coefficients(key_poses: np.ndarray, gait: Any) -> np.ndarray:
    """Coefficients (n_int, 6, 4): q_j(t) = a + b s + c s^2 + d s^3, s = t - t_start.

    Unknown vector index: ((interval * 6) + joint) * 4 + power.
    """
    kp = np.asarray(key_poses, dtype=np.float64)
    knots = spline_knots(gait)
    n_int = len(knots) - 1
    if kp.shape != (n_int, NJ):
        raise ValueError(f"key_poses must have shape ({n_int}, {NJ}), got {kp.shape}")
    n_unk = n_int * NJ * 4

    def idx(i: int, j: int, p: int) -> int:
        return (i * NJ + j) * 4 + p

    def basis(s: float, deriv: int) -> list[float]:
        # d^deriv/ds^deriv of (1, s, s^2, s^3)
        if deriv == 0:
            return [1.0, s, s * s, s * s * s]
        if deriv == 1:
            return [0.0, 1.0, 2.0 * s, 3.0 * s * s]
        return [0.0, 0.0, 2.0, 6.0 * s]

    rows: list[np.ndarray] = []
    rhs: list[float] = []
    for i in range(n_int):
        h = knots[i + 1] - knots[i]
        for j in range(NJ):
            # interpolation at the start of each interval
            r = np.zeros(n_unk)
            for p, v in enumerate(basis(0.0, 0)):
                r[idx(i, j, p)] = v
            rows.append(r)
            rhs.append(kp[i, j])
            if i + 1 < n_int:
                # interpolation at the end of an inner interval
                r = np.zeros(n_unk)
                for p, v in enumerate(basis(h, 0)):
                    r[idx(i, j, p)] = v
                rows.append(r)
                rhs.append(kp[i + 1, j])
                # C1 and C2 at the internal knot
                for d in (1, 2):
                    r = np.zeros(n_unk)
                    for p, v in enumerate(basis(h, d)):
                        r[idx(i, j, p)] += v
                    for p, v in enumerate(basis(0.0, d)):
                        r[idx(i + 1, j, p)] -= v
                    rows.append(r)
                    rhs.append(0.0)
            else:
                # wrap: q^(d)(T)_j = q^(d)(0)_{S(j)}, d = 0, 1, 2 (couples the joints)
                js = LEG_SWAP_REF[j]
                for d in (0, 1, 2):
                    r = np.zeros(n_unk)
                    for p, v in enumerate(basis(h, d)):
                        r[idx(i, j, p)] += v
                    for p, v in enumerate(basis(0.0, d)):
                        r[idx(0, js, p)] -= v
                    rows.append(r)
                    rhs.append(0.0)
    A = np.array(rows)
    b = np.array(rhs)
    assert A.shape == (n_unk, n_unk)
    x = np.linalg.solve(A, b)
    return x.reshape(n_int, NJ, 4)


def spline_eval_at(coeffs: np.ndarray, knots: np.ndarray, t: float) -> tuple:
    """(q, dq, ddq), each (6,), at time t in [0, T]."""
    n_int = coeffs.shape[0]
    i = 0
    while i + 1 < n_int and t >= knots[i + 1]:
        i += 1
    s = t - knots[i]
    q = np.zeros(NJ)
    dq = np.zeros(NJ)
    ddq = np.zeros(NJ)
    for j in range(NJ):
        a, b, c, d = coeffs[i, j]
        q[j] = a + b * s + c * s * s + d * s * s * s
        dq[j] = b + 2.0 * c * s + 3.0 * d * s * s
        ddq[j] = 2.0 * c + 6.0 * d * s
    return q, dq, ddq


def sample_times(gait: Any) -> np.ndarray:
    p = _gait_params(gait)
    return np.array([k * p["T"] / p["Ns"] for k in range(p["Ns"])])


# --------------------------------------------------------------------------
# Joint <-> absolute angles
# --------------------------------------------------------------------------


def joint_to_absolute(q: np.ndarray) -> np.ndarray:
    """theta_1..6 from q by forward substitution (docs: q = D theta)."""
    th = np.zeros(NJ)
    th[0] = q[0]  # q1 = th1
    th[1] = th[0] - q[1]  # q2 = th1 - th2
    th[2] = q[2] + th[1]  # q3 = th3 - th2
    th[3] = th[2] - q[3]  # q4 = th3 - th4
    th[4] = q[4] + th[3]  # q5 = th5 - th4
    th[5] = th[4] - q[5]  # q6 = th5 - th6
    return th


def d_matrix() -> np.ndarray:
    """D with q = D theta (theta = bodies 1..6)."""
    D = np.zeros((NJ, NJ))
    D[0, 0] = 1.0
    D[1, 0], D[1, 1] = 1.0, -1.0
    D[2, 2], D[2, 1] = 1.0, -1.0
    D[3, 2], D[3, 3] = 1.0, -1.0
    D[4, 4], D[4, 3] = 1.0, -1.0
    D[5, 4], D[5, 5] = 1.0, -1.0
    return D


# --------------------------------------------------------------------------
# Link table: p_i = p_i0 + sum_b (u_ib f(theta_b) + w_ib e(theta_b))
# --------------------------------------------------------------------------


def link_table(model: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p0 (9,2), u (9,6), w (9,6)): each link centre as a sum over moving bodies.

    Column b-1 of u/w belongs to body b (1..6).  Written link by link from the
    chain in docs/model.md.
    """
    P = _Params(model)
    p0 = np.zeros((NL, 2))
    u = np.zeros((NL, NJ))
    w = np.zeros((NL, NJ))
    # stance ankle A_s = (0, l2) is fixed (stance foot flat, theta_0 = 0).
    p0[0] = (P.plate_offset, 0.0)  # stance plate: sole point (0,0) + offset forward
    p0[1] = (0.0, 0.5 * P.l2)  # stance ankle block
    for i in range(2, NL):
        p0[i] = (0.0, P.l2)
    # chain contributions: (link, body, coefficient along e)
    w[2, 0] = 0.5 * P.l3
    w[3, 0], w[3, 1] = P.l3, 0.5 * P.l4
    w[4, 0], w[4, 1], w[4, 2] = P.l3, P.l4, 0.5 * P.l5
    for i in (5, 6, 7, 8):  # the swing leg hangs from the hip H
        w[i, 0], w[i, 1] = P.l3, P.l4
    w[5, 3] = -0.5 * P.l4
    w[6, 3], w[6, 4] = -P.l4, -0.5 * P.l3
    w[7, 3], w[7, 4], w[7, 5] = -P.l4, -P.l3, -0.5 * P.l2
    w[8, 3], w[8, 4], w[8, 5] = -P.l4, -P.l3, -P.l2
    u[8, 5] = P.plate_offset  # swing plate centre: C_w + offset f(theta_6)
    return p0, u, w


def link_positions_from_table(model: Any, theta: np.ndarray) -> np.ndarray:
    p0, u, w = link_table(model)
    pos = p0.copy()
    for i in range(NL):
        for b in range(NJ):
            pos[i] += u[i, b] * _fw(theta[b]) + w[i, b] * _e(theta[b])
    return pos


# --------------------------------------------------------------------------
# Lagrangian dynamics (closed form)
# --------------------------------------------------------------------------


def body_inertias(model: Any) -> np.ndarray:
    """(6,) sum of link inertias of bodies 1..6."""
    P = _Params(model)
    out = np.zeros(NJ)
    for i in range(NL):
        b = LINK_BODY[i]
        if b > 0:
            out[b - 1] += P.inertia[i]
    return out


def _ab_coefficients(model: Any) -> tuple[np.ndarray, np.ndarray]:
    """A_bc = sum_i m_i (u_ib u_ic + w_ib w_ic), B_bc = sum_i m_i (w_ib u_ic - u_ib w_ic).

    With dp_i/dtheta_b = -u_ib e_b + w_ib f_b:
    dp_i/dtheta_b . dp_i/dtheta_c = (u u + w w) cos(b - c) + (w_b u_c - u_b w_c) sin(b - c).
    """
    P = _Params(model)
    _, u, w = link_table(model)
    A = np.zeros((NJ, NJ))
    B = np.zeros((NJ, NJ))
    for i in range(NL):
        m = P.mass[i]
        for b in range(NJ):
            for c in range(NJ):
                A[b, c] += m * (u[i, b] * u[i, c] + w[i, b] * w[i, c])
                B[b, c] += m * (w[i, b] * u[i, c] - u[i, b] * w[i, c])
    return A, B


def mass_matrix(model: Any, theta: np.ndarray) -> np.ndarray:
    A, B = _ab_coefficients(model)
    Ib = body_inertias(model)
    M = np.zeros((NJ, NJ))
    for b in range(NJ):
        for c in range(NJ):
            d = theta[b] - theta[c]
            M[b, c] = A[b, c] * math.cos(d) + B[b, c] * math.sin(d)
        M[b, b] += Ib[b]
    return M


def coriolis(model: Any, theta: np.ndarray, dtheta: np.ndarray) -> np.ndarray:
    """h_b = sum_c (A_bc sin(theta_b - theta_c) - B_bc cos(theta_b - theta_c)) theta_c'^2."""
    A, B = _ab_coefficients(model)
    h = np.zeros(NJ)
    for b in range(NJ):
        for c in range(NJ):
            d = theta[b] - theta[c]
            h[b] += (A[b, c] * math.sin(d) - B[b, c] * math.cos(d)) * dtheta[c] ** 2
    return h


def gravity(model: Any, theta: np.ndarray) -> np.ndarray:
    """G_b = dV/dtheta_b, V = g sum_i m_i z_i, z-part of u f + w e = -u sin + w cos."""
    P = _Params(model)
    _, u, w = link_table(model)
    G = np.zeros(NJ)
    for b in range(NJ):
        s = 0.0
        for i in range(NL):
            s += P.mass[i] * (-u[i, b] * math.cos(theta[b]) - w[i, b] * math.sin(theta[b]))
        G[b] = P.g * s
    return G


def generalized_forces(model, theta, dtheta, ddtheta) -> np.ndarray:
    """Q_theta = M theta'' + h + G."""
    return (
        mass_matrix(model, theta) @ ddtheta + coriolis(model, theta, dtheta) + gravity(model, theta)
    )


def kinetic_energy(model: Any, theta: np.ndarray, dtheta: np.ndarray) -> float:
    return 0.5 * float(dtheta @ mass_matrix(model, theta) @ dtheta)


def potential_energy(model: Any, theta: np.ndarray) -> float:
    P = _Params(model)
    pos = link_positions_from_table(model, theta)
    return P.g * float(sum(P.mass[i] * pos[i, 1] for i in range(NL)))


# --------------------------------------------------------------------------
# Chain kinematics (second route): points, link centres, accelerations
# --------------------------------------------------------------------------


def chain_kinematics(model: Any, theta, dtheta, ddtheta) -> dict:
    """Landmarks, link centres and link-centre accelerations by point recursion.

    For P = Q + L e(t): P'' = Q'' + L (f t'' - e t'^2);
    for P = Q + L f(t): P'' = Q'' + L (-e t'' - f t'^2).
    """
    P = _Params(model)
    th, dth, ddth = theta, dtheta, ddtheta

    def along_e(Q, aQ, L, b):
        t, dt, ddt = th[b], dth[b], ddth[b]
        return Q + L * _e(t), aQ + L * (_fw(t) * ddt - _e(t) * dt * dt)

    def along_f(Q, aQ, L, b):
        t, dt, ddt = th[b], dth[b], ddth[b]
        return Q + L * _fw(t), aQ + L * (-_e(t) * ddt - _fw(t) * dt * dt)

    z = np.zeros(2)
    A_s = np.array([0.0, P.l2])
    K_s, aK_s = along_e(A_s, z, P.l3, 0)
    H, aH = along_e(K_s, aK_s, P.l4, 1)
    top, atop = along_e(H, aH, P.l5, 2)
    K_w, aK_w = along_e(H, aH, -P.l4, 3)
    A_w, aA_w = along_e(K_w, aK_w, -P.l3, 4)
    C_w, aC_w = along_e(A_w, aA_w, -P.l2, 5)
    heel_w, _ = along_f(C_w, aC_w, -P.la, 5)
    toe_w, _ = along_f(C_w, aC_w, P.lb, 5)

    pos = np.zeros((NL, 2))
    acc = np.zeros((NL, 2))
    pos[0] = (P.plate_offset, 0.0)
    pos[1] = (0.0, 0.5 * P.l2)
    pos[2], acc[2] = 0.5 * (A_s + K_s), 0.5 * (z + aK_s)
    pos[3], acc[3] = 0.5 * (K_s + H), 0.5 * (aK_s + aH)
    pos[4], acc[4] = 0.5 * (H + top), 0.5 * (aH + atop)
    pos[5], acc[5] = 0.5 * (H + K_w), 0.5 * (aH + aK_w)
    pos[6], acc[6] = 0.5 * (K_w + A_w), 0.5 * (aK_w + aA_w)
    pos[7], acc[7] = 0.5 * (A_w + C_w), 0.5 * (aA_w + aC_w)
    pos[8], acc[8] = along_f(C_w, aC_w, P.plate_offset, 5)
    # angular acceleration of each link (its body's)
    alpha = np.array([0.0 if LINK_BODY[i] == 0 else ddth[LINK_BODY[i] - 1] for i in range(NL)])
    return {
        "ankle_s": A_s,
        "knee_s": K_s,
        "hip": H,
        "torso_top": top,
        "knee_w": K_w,
        "ankle_w": A_w,
        "sole_w": C_w,
        "heel_w": heel_w,
        "toe_w": toe_w,
        "link_pos": pos,
        "link_acc": acc,
        "link_alpha": alpha,
    }


def swing_sole_jacobian(model: Any, theta: np.ndarray) -> np.ndarray:
    """J_c = d(C_w,x, C_w,z, theta_6)/d theta (3 x 6), by hand.

    C_w = A_s + l3 e1 + l4 e2 - l4 e4 - l3 e5 - l2 e6 and de/dt = f.
    """
    P = _Params(model)
    coef = (P.l3, P.l4, 0.0, -P.l4, -P.l3, -P.l2)
    J = np.zeros((3, NJ))
    for b in range(NJ):
        J[0:2, b] = coef[b] * _fw(theta[b])
    J[2, 5] = 1.0
    return J


def zmp_and_force(model: Any, kin: dict) -> tuple[float, np.ndarray, float]:
    """(x_zmp, F, x_zmp numerator) from paper eq. 8 and F = sum m_i (a_i + g z)."""
    P = _Params(model)
    num = 0.0
    den = 0.0
    F = np.zeros(2)
    for i in range(NL):
        m = P.mass[i]
        x, zz = kin["link_pos"][i]
        wx = kin["link_acc"][i, 0]
        wz = kin["link_acc"][i, 1] + P.g
        num += m * x * wz - m * zz * wx - P.inertia[i] * kin["link_alpha"][i]
        den += m * wz
        F += m * np.array([wx, wz])
    # docs/model.md: the ZMP divides by Fz floored at 1 % of the robot's weight.
    weight = P.g * float(np.sum(P.mass))
    return num / max(den, ZMP_FORCE_FLOOR_FRACTION * weight), F, num


# --------------------------------------------------------------------------
# One gait
# --------------------------------------------------------------------------


def _weights(weights: Any) -> dict:
    if weights is None:
        return {
            "w_f": DEFAULT_WEIGHTS["w_f"],
            "w_g": DEFAULT_WEIGHTS["w_g"],
            "penalty": dict(DEFAULT_WEIGHTS["penalty"]),
            "impact": DEFAULT_WEIGHTS["impact"],
        }
    return weights


def reference_evaluate(
    key_poses: Any, model: Any, gait: Any, weights: Any = None, points_per_step: int | None = None
) -> dict:
    """Every per-sample quantity and the cost terms of one gait (see module doc).

    ``points_per_step`` = M evaluates at the M instants t_m = m T / M instead
    of the Ns samples (the dense check of docs/model.md) and adds its
    constraints ZM, GND and SOLE; M must be a multiple of Ns, so that the key
    poses are among the instants.  The arrays then have M rows and the cost
    is the mean over the M instants.
    """
    W = _weights(weights)
    P = _Params(model, gait)
    kp = np.asarray(key_poses, dtype=np.float64)
    dense = points_per_step is not None
    if dense and (points_per_step < P.Ns or points_per_step % P.Ns):
        raise ValueError(f"points_per_step = {points_per_step}: must be a multiple of Ns = {P.Ns}")
    Ns = points_per_step if dense else P.Ns
    per = Ns // P.Ns  # instants per sample interval
    k_apex = P.key_samples[1] * per
    k_strike = P.key_samples[-1] * per
    names = CONSTRAINTS + (DENSE_ONLY if dense else ())
    coeffs = spline_coefficients(kp, gait)
    knots = spline_knots(gait)
    times = np.array([m * P.T / Ns for m in range(Ns)]) if dense else sample_times(gait)
    D = d_matrix()

    out: dict[str, Any] = {
        "t": times,
        "q": np.zeros((Ns, NJ)),
        "dq": np.zeros((Ns, NJ)),
        "ddq": np.zeros((Ns, NJ)),
        "theta": np.zeros((Ns, NJ)),
        "dtheta": np.zeros((Ns, NJ)),
        "ddtheta": np.zeros((Ns, NJ)),
        "link_pos": np.zeros((Ns, NL, 2)),
        "generalized_forces": np.zeros((Ns, NJ)),
        "tau": np.zeros((Ns, NJ)),
        "zmp_x": np.zeros(Ns),
        "ground_force": np.zeros((Ns, 2)),
        "support_lo": np.zeros(Ns),
        "support_hi": np.zeros(Ns),
        "front_wrench": np.zeros((Ns, 3)),
        "front_force": np.zeros((Ns, 2)),
        "front_cop": np.zeros(Ns),
        "rear_force": np.zeros((Ns, 2)),
        "rear_cop": np.zeros(Ns),
        "double_support": np.zeros(Ns, dtype=bool),
        "sole_w": np.zeros((Ns, 2)),
        "heel_w": np.zeros((Ns, 2)),
        "toe_w": np.zeros((Ns, 2)),
        "violations": {c: np.zeros(Ns) for c in names},
    }
    viol = out["violations"]
    if dense:
        # Where the front sole lands: the swing sole at the heel-strike instant.
        q, _, _ = spline_eval_at(coeffs, knots, times[k_strike])
        zeros = np.zeros(NJ)
        strike_x = chain_kinematics(model, joint_to_absolute(q), zeros, zeros)["sole_w"][0]

    for k in range(Ns):
        q, dq, ddq = spline_eval_at(coeffs, knots, times[k])
        th = joint_to_absolute(q)
        dth = joint_to_absolute(dq)
        ddth = joint_to_absolute(ddq)
        kin = chain_kinematics(model, th, dth, ddth)
        Q = generalized_forces(model, th, dth, ddth)
        x_zmp, F, num = zmp_and_force(model, kin)
        ds = k >= k_strike
        heel, toe, sole = kin["heel_w"], kin["toe_w"], kin["sole_w"]

        if ds:
            Jc = swing_sole_jacobian(model, th)
            # tau = D^-T (Q - Jc^T lam); minimise |tau|: least squares in lam.
            b = np.linalg.solve(D.T, Q)
            Amat = np.linalg.solve(D.T, Jc.T)
            lam = np.linalg.lstsq(Amat, b, rcond=None)[0]
            tau = b - Amat @ lam
            Ff = lam[:2]
            x_f = sole[0] - (lam[2] + sole[1] * lam[0]) / lam[1]
            Fr = F - Ff
            x_r = (num - x_f * Ff[1]) / Fr[1]
            X_f = sole[0] * Ff[1] - (lam[2] + sole[1] * lam[0])  # x_f Fz_f, no division
            X_r = num - X_f  # x_r Fz_r
            lo = min(-P.la, heel[0])
            hi = max(P.lb, toe[0])
            out["front_wrench"][k] = lam
            out["front_force"][k] = Ff
            out["front_cop"][k] = x_f
        else:
            tau = np.linalg.solve(D.T, Q)
            Fr = F
            x_r = num / Fr[1]  # the true centre of pressure (x_zmp floors Fz)
            lo, hi = -P.la, P.lb

        # --- constraints
        gc1 = 0.0
        if k == 0 or ds:
            x_t = -P.step if k == 0 else P.step
            gc1 += max(0.0, abs(sole[0] - x_t) - P.tol)
            gc1 += max(0.0, abs(heel[1]) - P.tol) + max(0.0, abs(toe[1]) - P.tol)
        elif k == k_apex:
            gc1 += max(0.0, abs(min(heel[1], toe[1]) - P.Dh) - P.tol_h)
        else:
            gc1 += max(0.0, -min(heel[1], toe[1]))
        gc1 += max(0.0, -(kin["torso_top"][1] - kin["hip"][1]))
        viol["GC1"][k] = gc1

        gc2 = 0.0
        for j in range(NJ):
            gc2 += max(0.0, P.q_lower[j] - q[j]) + max(0.0, q[j] - P.q_upper[j])
        viol["GC2"][k] = gc2

        def fc1(force):
            return max(0.0, -force[1]) + max(0.0, abs(force[0]) - P.mu * force[1])

        if ds:
            viol["FC1"][k] = fc1(Fr) + fc1(Ff)
            fc2 = max(0.0, -P.la * Fr[1] - X_r) + max(0.0, X_r - P.lb * Fr[1])
            fc2 += max(0.0, heel[0] * Ff[1] - X_f) + max(0.0, X_f - toe[0] * Ff[1])
            viol["FC2"][k] = fc2
        else:
            viol["FC1"][k] = fc1(F)
            viol["FC2"][k] = 0.0

        viol["VC"][k] = sum(max(0.0, abs(dq[j]) - P.speed_limit) for j in range(NJ))
        viol["TC"][k] = sum(max(0.0, abs(tau[j]) - P.torque_limit) for j in range(NJ))
        viol["ZC"][k] = max(0.0, lo - x_zmp) + max(0.0, x_zmp - hi)
        if dense:
            # ZMP at least the margin from the nearer edge of the support.
            viol["ZM"][k] = max(0.0, P.zmp_margin - min(x_zmp - lo, hi - x_zmp))
            # swing heel and toe not below the ground (rounding allowance)
            viol["GND"][k] = sum(max(0.0, -z - GROUND_ROUNDING_REF_M) for z in (heel[1], toe[1]))
            if ds:  # front sole: at most sole_tol up, at most sole_tol from its landing x
                lift = max(0.0, heel[1] - P.sole_tol) + max(0.0, toe[1] - P.sole_tol)
                viol["SOLE"][k] = lift + max(0.0, abs(sole[0] - strike_x) - P.sole_tol)
            viol["TP"][k] = max(0.0, abs(th[2]) - P.torso_limit)  # torso's absolute angle

        out["q"][k], out["dq"][k], out["ddq"][k] = q, dq, ddq
        out["theta"][k], out["dtheta"][k], out["ddtheta"][k] = th, dth, ddth
        out["link_pos"][k] = kin["link_pos"]
        out["generalized_forces"][k] = Q
        out["tau"][k] = tau
        out["zmp_x"][k] = x_zmp
        out["ground_force"][k] = F
        out["support_lo"][k] = lo
        out["support_hi"][k] = hi
        out["rear_force"][k] = Fr
        out["rear_cop"][k] = x_r
        out["double_support"][k] = ds
        out["sole_w"][k], out["heel_w"][k], out["toe_w"][k] = sole, heel, toe

    # stance foot = rear foot (same force and cop in single support)
    out["stance_force"] = out["rear_force"]
    out["stance_cop"] = out["rear_cop"]

    # --- impact at heel strike
    th = out["theta"][k_strike]
    dth_minus = out["dtheta"][k_strike]
    M = mass_matrix(model, th)
    Jc = swing_sole_jacobian(model, th)
    blk = np.zeros((NJ + 3, NJ + 3))
    blk[:NJ, :NJ] = M
    blk[:NJ, NJ:] = -Jc.T
    blk[NJ:, :NJ] = Jc
    rhs = np.concatenate([M @ dth_minus, np.zeros(3)])
    sol = np.linalg.solve(blk, rhs)
    dth_plus = sol[:NJ]
    out["impact_impulse"] = sol[NJ:]
    out["impact_dtheta_plus"] = dth_plus
    out["impact_energy_loss"] = 0.5 * float(dth_minus @ M @ dth_minus) - 0.5 * float(
        dth_plus @ M @ dth_plus
    )

    # --- cost
    tau_ref = P.m_total * P.g * P.leg_length
    E_ref = P.m_total * P.g * P.leg_length
    scales = {
        "GC1": P.tol,
        "GC2": 0.1,
        "FC1": P.m_total * P.g,
        "FC2": P.m_total * P.g * P.l1,
        "VC": P.speed_limit,
        "TC": P.torque_limit,
        "ZC": 0.5 * P.l1,
        "ZM": 0.5 * P.l1,
        "GND": P.tol,
        "SOLE": P.tol,
        "TP": 0.1,
    }
    f_sum = 0.0
    g_sum = 0.0
    for k in range(Ns):
        d = 0.5 * (out["support_lo"][k] + out["support_hi"][k])
        Hk = 0.5 * (out["support_hi"][k] - out["support_lo"][k])
        f_sum += abs(out["zmp_x"][k] - d) / Hk
        g_sum += sum(abs(out["tau"][k, j]) for j in range(NJ)) / tau_ref
    zmp_term = float(W["w_f"]) * f_sum / Ns
    torque_term = float(W["w_g"]) * g_sum / Ns
    penalty_by = {}
    for c in names:
        s = sum((viol[c][k] / scales[c]) ** 2 for k in range(Ns))
        penalty_by[c] = float(W["penalty"][c]) * s / Ns
    penalty_term = float(sum(penalty_by.values()))
    impact_term = float(W["impact"]) * out["impact_energy_loss"] / E_ref
    out["constraint_scales"] = scales
    out["penalty_by_constraint"] = penalty_by
    out["zmp_term"] = zmp_term
    out["torque_term"] = torque_term
    out["penalty_term"] = penalty_term
    out["impact_term"] = impact_term
    out["total"] = zmp_term + torque_term + penalty_term + impact_term
    return out


def reference_cost(key_poses: Any, model: Any, gait: Any, weights: Any = None) -> float:
    """The scalar cost Phi of one gait (key poses (3, 6))."""
    return float(reference_evaluate(key_poses, model, gait, weights)["total"])
