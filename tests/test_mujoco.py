"""The JAX dynamics against MuJoCo on the same planar chain (edaq_jax.biped.mjcf).

Coordinates (docs/model.md): theta (6,) absolute angles of bodies 1..6 (stance
shank, stance thigh, torso, swing thigh, swing shank, swing foot), joint
angles q = D theta, torques tau = D^-T Q_theta.  MuJoCo's hinge coordinates
are relative angles along the chain, u = E theta (u_b = theta_b - theta_parent,
the swing thigh's parent being the torso), so MuJoCo's generalised forces map
as Q_theta = E^T Q_u and its mass matrix as M_theta = E^T M_u E.  D and E are
written out below from docs/model.md, not imported, so the tests also check
the maps the library uses.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from edaq_jax.biped import dynamics
from edaq_jax.biped.mjcf import (
    BASE_JOINT_NAMES,
    BODY_NAMES,
    joint_to_mujoco_matrix,
    joint_to_qpos,
    qpos_to_joint,
    qpos_to_theta,
    theta_to_mujoco_matrix,
    theta_to_qpos,
    to_mjcf,
)
from edaq_jax.biped.model import JOINT_NAMES, BipedModel

mujoco = pytest.importorskip("mujoco")

# Float64 round-off over a 6-link chain (both sides are exact rigid-body
# dynamics of one model; torques are O(1) N m, so 1e-9 leaves 6 orders of margin).
_TORQUE_ATOL = 1e-9  # N m
# Same for generalised forces and the mass matrix (entries O(1e-3) kg m^2).
_FORCE_ATOL = 1e-9  # N m
_MASS_ATOL = 1e-12  # kg m^2
# ZMP: compared as x_zmp * Fz (the wrench moment, N m), since Fz can pass near
# zero under the random accelerations and the quotient then amplifies round-off.
_ZMP_MOMENT_ATOL = 1e-9  # N m
_GROUND_FORCE_ATOL = 1e-9  # N, round-off on forces O(10) N
# Positions: float64 round-off on lengths O(0.1) m.
_POSITION_ATOL = 1e-12  # m
# Masses pass through the XML at 17 significant digits: exact up to one ulp.
_MASS_RTOL = 1e-14

_NUM_STATES = 50
_SEED = 20060101
_THETA_MAX = 0.8  # rad
_DTHETA_MAX = 3.0  # rad/s
_DDTHETA_MAX = 30.0  # rad/s^2

# q = D theta (docs/model.md, "Joint angles").
_D = np.array(
    [
        [1, 0, 0, 0, 0, 0],  # stance ankle = theta_1
        [1, -1, 0, 0, 0, 0],  # stance knee = theta_1 - theta_2
        [0, -1, 1, 0, 0, 0],  # stance hip = theta_3 - theta_2
        [0, 0, 1, -1, 0, 0],  # swing hip = theta_3 - theta_4
        [0, 0, 0, -1, 1, 0],  # swing knee = theta_5 - theta_4
        [0, 0, 0, 0, 1, -1],  # swing ankle = theta_5 - theta_6
    ],
    dtype=np.float64,
)
# u = E theta: each MuJoCo hinge measures its body against its parent.
_E = np.array(
    [
        [1, 0, 0, 0, 0, 0],  # stance shank vs stance foot (theta_0 = 0)
        [-1, 1, 0, 0, 0, 0],  # stance thigh vs stance shank
        [0, -1, 1, 0, 0, 0],  # torso vs stance thigh
        [0, 0, -1, 1, 0, 0],  # swing thigh vs torso
        [0, 0, 0, -1, 1, 0],  # swing shank vs swing thigh
        [0, 0, 0, 0, -1, 1],  # swing foot vs swing shank
    ],
    dtype=np.float64,
)

# Not the paper's robot: longer thigh, heavier torso, a foot longer ahead of
# the ankle than behind it (plate centre off the ankle), other gravity.
_OTHER_MODEL = dict(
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
_MODELS = {
    "paper": BipedModel.paper(),
    "other": BipedModel.from_dict(_OTHER_MODEL),
}
_MODEL_PARAMS = pytest.mark.parametrize("model", list(_MODELS.values()), ids=list(_MODELS))


def _random_states(n: int = _NUM_STATES, seed: int = _SEED):
    """(n, 6) each: theta (rad), dtheta (rad/s), ddtheta (rad/s^2), uniform."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-_THETA_MAX, _THETA_MAX, (n, 6))
    dtheta = rng.uniform(-_DTHETA_MAX, _DTHETA_MAX, (n, 6))
    ddtheta = rng.uniform(-_DDTHETA_MAX, _DDTHETA_MAX, (n, 6))
    return theta, dtheta, ddtheta


def _load(model: BipedModel, floating_base: bool = False):
    mj_model = mujoco.MjModel.from_xml_string(to_mjcf(model, floating_base=floating_base))
    return mj_model, mujoco.MjData(mj_model)


def _mujoco_inverse(mj_model, data, theta, dtheta, ddtheta, base_dofs: int = 0) -> np.ndarray:
    """qfrc_inverse (nv,) at the state; the floating base, if any, held at 0."""
    zeros = np.zeros(base_dofs)
    data.qpos[:] = np.concatenate([zeros, _E @ theta])
    data.qvel[:] = np.concatenate([zeros, _E @ dtheta])
    data.qacc[:] = np.concatenate([zeros, _E @ ddtheta])
    mujoco.mj_inverse(mj_model, data)
    return data.qfrc_inverse.copy()


def _f64(x) -> jnp.ndarray:
    return jnp.asarray(x, dtype=jnp.float64)


# Coordinate maps ---------------------------------------------------------


def test_joint_maps_match_docs(x64):
    theta, _, _ = _random_states(8)
    np.testing.assert_allclose(np.asarray(dynamics.absolute_to_joint(_f64(theta))), theta @ _D.T)
    q = theta @ _D.T
    np.testing.assert_allclose(
        np.asarray(dynamics.joint_to_absolute(_f64(q))), theta, atol=_POSITION_ATOL
    )
    np.testing.assert_array_equal(theta_to_mujoco_matrix(), _E)
    np.testing.assert_allclose(joint_to_mujoco_matrix(), _E @ np.linalg.inv(_D), atol=1e-15)


@pytest.mark.parametrize("floating_base", [False, True])
def test_qpos_helpers_roundtrip(floating_base):
    theta, _, _ = _random_states(8)
    q = theta @ _D.T
    base = 3 if floating_base else 0
    qpos = joint_to_qpos(q, floating_base=floating_base)
    assert qpos.shape == (8, base + 6)
    np.testing.assert_array_equal(qpos[:, :base], 0.0)
    np.testing.assert_allclose(qpos[:, base:], theta @ _E.T, atol=1e-15)
    np.testing.assert_allclose(theta_to_qpos(theta, floating_base=floating_base), qpos, atol=1e-15)
    np.testing.assert_allclose(qpos_to_joint(qpos, floating_base=floating_base), q, atol=1e-15)
    np.testing.assert_allclose(qpos_to_theta(qpos, floating_base=floating_base), theta, atol=1e-15)


# The MJCF itself ---------------------------------------------------------


@_MODEL_PARAMS
@pytest.mark.parametrize("floating_base", [False, True])
def test_mjcf_loads_with_total_mass(model, floating_base):
    mj_model, _ = _load(model, floating_base)
    assert mj_model.nq == mj_model.nv == 6 + (3 if floating_base else 0)
    assert mj_model.nbody == 1 + len(BODY_NAMES)
    np.testing.assert_allclose(
        mujoco.mj_getTotalmass(mj_model), model.total_mass_kg, rtol=_MASS_RTOL
    )
    for name in JOINT_NAMES + (BASE_JOINT_NAMES if floating_base else ()):
        assert mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name) >= 0, name
    if not floating_base:
        for name in BASE_JOINT_NAMES:
            assert mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name) == -1
    # The hinge of each joint, in JOINT_NAMES order, is dof base + j.
    base = 3 if floating_base else 0
    for j, name in enumerate(JOINT_NAMES):
        jid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert mj_model.jnt_dofadr[jid] == base + j
        np.testing.assert_array_equal(mj_model.jnt_axis[jid], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(mj_model.opt.gravity, [0.0, 0.0, -model.gravity_m_s2])


@_MODEL_PARAMS
def test_body_centres_match_link_centres(model, x64):
    """MuJoCo's body centres of mass are the mass-weighted JAX link centres."""
    mj_model, data = _load(model)
    theta, _, _ = _random_states(10)
    masses = np.asarray(dynamics.link_masses(model, jnp.float64))
    link_body = np.asarray(dynamics.LINK_BODY)
    for th in theta:
        data.qpos[:] = _E @ th
        mujoco.mj_kinematics(mj_model, data)
        pos = np.asarray(dynamics.forward_kinematics(model, _f64(th)).link_pos)  # (9, 2)
        for b, name in enumerate(BODY_NAMES):
            links = link_body == b
            com = masses[links] @ pos[links] / masses[links].sum()
            bid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
            np.testing.assert_allclose(data.xipos[bid][[0, 2]], com, atol=_POSITION_ATOL)
            assert abs(data.xipos[bid][1]) <= _POSITION_ATOL  # planar


@pytest.mark.parametrize("floating_base", [False, True])
def test_keyframes_roundtrip(floating_base):
    theta, _, _ = _random_states(5)
    q = theta @ _D.T
    times = np.linspace(0.0, 0.8, 5)
    xml = to_mjcf(_MODELS["paper"], floating_base=floating_base, keyframes=q, key_times=times)
    mj_model = mujoco.MjModel.from_xml_string(xml)
    assert mj_model.nkey == 5
    np.testing.assert_allclose(mj_model.key_time, times)
    np.testing.assert_allclose(
        qpos_to_joint(mj_model.key_qpos, floating_base=floating_base), q, atol=1e-15
    )
    np.testing.assert_allclose(mj_model.key_qpos[:, 3 if floating_base else 0 :], theta @ _E.T)
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, 2)
    np.testing.assert_allclose(qpos_to_joint(data.qpos, floating_base=floating_base), q[2])


def test_keyframes_carry_their_names():
    """Named keys (the gait library's key poses) load and are found by name."""
    names = ["step_0.150m_lift_off", "step_0.150m_apex", "step_0.150m_heel_strike"]
    xml = to_mjcf(_MODELS["paper"], keyframes=np.zeros((3, 6)), key_names=names)
    mj_model = mujoco.MjModel.from_xml_string(xml)
    assert [mj_model.key(k).name for k in range(mj_model.nkey)] == names
    assert mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_KEY, names[2]) == 2
    default = mujoco.MjModel.from_xml_string(to_mjcf(_MODELS["paper"], keyframes=np.zeros((2, 6))))
    assert [default.key(k).name for k in range(2)] == ["key_0", "key_1"]


def test_to_mjcf_rejects_bad_input():
    model = _MODELS["paper"]
    for bad in (["a", "a", "b"], ["a", "b"], ["a", 'b"/>', "c"], ["a", "", "c"]):
        with pytest.raises(ValueError, match="key_names"):
            to_mjcf(model, keyframes=np.zeros((3, 6)), key_names=bad)
    with pytest.raises(ValueError, match="key_names"):
        to_mjcf(model, key_names=["a"])
    with pytest.raises(ValueError, match="keyframes"):
        to_mjcf(model, keyframes=np.zeros((3, 5)))
    with pytest.raises(ValueError, match="key_times"):
        to_mjcf(model, keyframes=np.zeros((3, 6)), key_times=np.zeros(2))
    with pytest.raises(ValueError, match="key_times"):
        to_mjcf(model, key_times=np.zeros(2))
    with pytest.raises(ValueError, match="keyframes"):
        to_mjcf(model, keyframes=np.full((1, 6), np.nan))
    batched = BipedModel(thigh_length_m=np.array([0.08, 0.1]))  # a sweep: not one robot
    with pytest.raises(ValueError, match="thigh_length_m"):
        to_mjcf(batched)
    with pytest.raises(ValueError, match="torso_mass_kg"):
        BipedModel.from_dict({"torso_mass_kg": -1.0})


# Dynamics against MuJoCo -------------------------------------------------


@_MODEL_PARAMS
def test_inverse_dynamics_matches_mj_inverse(model, x64):
    mj_model, data = _load(model)
    d_inv_t = np.linalg.inv(_D).T
    for th, dth, ddth in zip(*_random_states(), strict=True):
        q_u = _mujoco_inverse(mj_model, data, th, dth, ddth)
        tau_mujoco = d_inv_t @ (_E.T @ q_u)  # Q_theta = E^T Q_u, tau = D^-T Q_theta
        tau = np.asarray(dynamics.inverse_dynamics(model, _f64(th), _f64(dth), _f64(ddth)))
        assert tau.dtype == np.float64
        np.testing.assert_allclose(tau, tau_mujoco, rtol=0, atol=_TORQUE_ATOL)


@_MODEL_PARAMS
def test_generalized_forces_match_mj_inverse(model, x64):
    mj_model, data = _load(model)
    for th, dth, ddth in zip(*_random_states(), strict=True):
        q_theta_mujoco = _E.T @ _mujoco_inverse(mj_model, data, th, dth, ddth)
        q_theta = np.asarray(dynamics.generalized_forces(model, _f64(th), _f64(dth), _f64(ddth)))
        np.testing.assert_allclose(q_theta, q_theta_mujoco, rtol=0, atol=_FORCE_ATOL)


@_MODEL_PARAMS
def test_mass_matrix_matches_mj_full_m(model, x64):
    mj_model, data = _load(model)
    full = np.zeros((mj_model.nv, mj_model.nv))
    theta, _, _ = _random_states()
    for th in theta:
        data.qpos[:] = _E @ th
        mujoco.mj_forward(mj_model, data)
        mujoco.mj_fullM(mj_model, data, full)
        m_theta_mujoco = _E.T @ full @ _E
        m_theta = np.asarray(dynamics.mass_matrix(model, _f64(th)))
        np.testing.assert_allclose(m_theta, m_theta_mujoco, rtol=0, atol=_MASS_ATOL)


@_MODEL_PARAMS
def test_floating_base_chain_forces_match_fixed_base(model):
    """With the base held, the floating MJCF's joint forces are the fixed one's."""
    fixed, fixed_data = _load(model)
    floating, floating_data = _load(model, floating_base=True)
    for th, dth, ddth in zip(*_random_states(10), strict=True):
        q_fixed = _mujoco_inverse(fixed, fixed_data, th, dth, ddth)
        q_floating = _mujoco_inverse(floating, floating_data, th, dth, ddth, base_dofs=3)
        np.testing.assert_allclose(q_floating[3:], q_fixed, rtol=0, atol=_FORCE_ATOL)


def _ground_wrench_mujoco(mj_model, data, th, dth, ddth):
    """(Fx, Fz, My) of the ground on the robot, My about +y through the sole point.

    The base joints (slide x, slide z, hinge y) sit at the stance foot's frame
    origin, the sole point (0, 0, 0); the base is held, so the generalised
    force mj_inverse needs on them is what the ground supplies.
    """
    return _mujoco_inverse(mj_model, data, th, dth, ddth, base_dofs=3)[:3]


@_MODEL_PARAMS
def test_zmp_matches_floating_base_wrench(model, x64):
    """x_zmp: the point (x, 0) where the ground wrench has no moment about y.

    Moving the moment from the origin to (x, 0, 0): M_y(x) = M_y(0) - (r x F)_y
    with (r x F)_y = r_z F_x - r_x F_z = -x F_z, so M_y(x) = M_y + x F_z = 0 at
    x_zmp = -M_y / F_z.  Compared as x_zmp F_z = -M_y (see _ZMP_MOMENT_ATOL).
    """
    mj_model, data = _load(model, floating_base=True)
    for th, dth, ddth in zip(*_random_states(), strict=True):
        _, fz, my = _ground_wrench_mujoco(mj_model, data, th, dth, ddth)
        x_zmp = float(dynamics.zmp_x(model, _f64(th), _f64(dth), _f64(ddth)))
        np.testing.assert_allclose(x_zmp * fz, -my, rtol=0, atol=_ZMP_MOMENT_ATOL)


@_MODEL_PARAMS
def test_ground_force_matches_floating_base(model, x64):
    mj_model, data = _load(model, floating_base=True)
    for th, dth, ddth in zip(*_random_states(), strict=True):
        fx, fz, _ = _ground_wrench_mujoco(mj_model, data, th, dth, ddth)
        motion = dynamics.link_motion(model, _f64(th), _f64(dth), _f64(ddth))
        force = np.asarray(dynamics.ground_wrench(model, motion).force)
        np.testing.assert_allclose(force, [fx, fz], rtol=0, atol=_GROUND_FORCE_ATOL)


def test_static_pose_ground_force_is_weight():
    """A check of the floating MJCF alone: at rest the ground carries the weight."""
    model = _MODELS["other"]
    mj_model, data = _load(model, floating_base=True)
    theta, _, _ = _random_states(3)
    for th in theta:
        fx, fz, my = _ground_wrench_mujoco(mj_model, data, th, np.zeros(6), np.zeros(6))
        com_x = data.xipos[:, 0] @ mj_model.body_mass / mj_model.body_mass.sum()
        weight = model.total_mass_kg * model.gravity_m_s2
        np.testing.assert_allclose([fx, fz], [0.0, weight], rtol=0, atol=_GROUND_FORCE_ATOL)
        np.testing.assert_allclose(-my / fz, com_x, rtol=0, atol=_POSITION_ATOL)
