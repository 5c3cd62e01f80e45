"""MJCF (MuJoCo XML) of the planar biped, for cross-checks and gait replay.

The chain is the one of docs/model.md: 7 rigid bodies (stance foot, stance
shank, stance thigh, torso, swing thigh, swing shank, swing foot), each
a MuJoCo ``<body>`` with an explicit ``<inertial>``; foot plate and ankle
block are welded into one body.  Every hinge has axis ``0 1 0`` and every
body frame is unrotated at qpos = 0, so a MuJoCo hinge coordinate is the
difference of absolute angles along the chain, u_b = theta_b - theta_parent
(u = E theta), and the six hinges are the six joints of ``JOINT_NAMES`` up to
sign: u = P q with P = diag(``MUJOCO_JOINT_SIGN``) (knee and hip flexion are
measured against the chain direction on alternate joints).

Frames (x forward, z up): the stance foot's frame is at its sole point
(0, 0, 0), below the ankle; the stance shank's at the ankle (0, 0, l2), the
stance thigh's at the knee, the torso's at the hip.  The swing thigh hangs
from the hip (its frame at the hip, the knee at (0, 0, -l4) in it), the
swing shank's frame is at the swing knee and the swing foot's at the swing
ankle, its sole point at (0, 0, -l2).

With ``floating_base=True`` the stance foot is not welded to the world but
carries three planar joints at its frame origin (the sole point): slide x,
slide z, hinge y (``BASE_JOINT_NAMES``).  With the base held (qpos = qvel =
qacc = 0 there) ``mj_inverse``'s ``qfrc_inverse`` on them is the ground
wrench on the robot: (Fx, Fz, My about +y through the sole point).

Inertia: MuJoCo's ``diaginertia`` is about the body's centre of mass in the
body frame axes.  Its y component is the pitch inertia of docs/model.md (rod
inertia m L^2 / 12 per link, plus parallel-axis terms for the welded foot
about the combined centre).  The x and z components do not enter planar
motion about a principal y axis (the gyroscopic term w x I w vanishes for
w along y), so they are set equal to the y component: positive, and an
isotropic inertia satisfies MuJoCo's triangle inequality A + B >= C.
``inertiafromgeom="false"`` makes the visual geoms massless by construction;
they do not collide (contype = conaffinity = 0, contacts disabled).  Joint
limits are not written (an active limit would add constraint forces to
``mj_inverse``); they live in ``BipedModel``.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from edaq_jax.biped.ground import Ground
from edaq_jax.biped.model import JOINT_NAMES, NUM_JOINTS, BipedModel

BODY_NAMES = (
    "stance_foot",
    "stance_shank",
    "stance_thigh",
    "torso",
    "swing_thigh",
    "swing_shank",
    "swing_foot",
)
BASE_JOINT_NAMES = ("base_x", "base_z", "base_pitch")
NUM_BASE_DOF = len(BASE_JOINT_NAMES)

# u_j = sign_j q_j: the MuJoCo hinge of joint j (named JOINT_NAMES[j]) turns the
# body below it in the chain about +y relative to its parent, which is q_j for
# the stance ankle, stance hip and swing knee and -q_j for the others.
MUJOCO_JOINT_SIGN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)

# Visual sizes (m): they do not enter the dynamics.
_LIMB_RADIUS_M = 0.008
_PLATE_HALF_THICKNESS_M = 0.003

# What a keyframe name may hold (an XML attribute, and a name a user types).
_KEY_NAME = re.compile(r"[A-Za-z0-9_.-]+")

# The geometry, the masses and gravity: every positive field of the model
# except the servo's ratings and the friction, which need no check here.
_NOT_GEOMETRY = ("torque_limit_nm", "joint_speed_limit_rad_s", "friction_coefficient")
_USED_FIELDS = tuple(f for f in BipedModel._POSITIVE if f not in _NOT_GEOMETRY)


def theta_to_mujoco_matrix() -> np.ndarray:
    """E (6, 6): MuJoCo hinge coordinates u = E theta (u_b = theta_b - theta_parent).

    theta are the absolute angles of bodies 1..6 (docs/model.md); the parent
    of the swing thigh is the torso, and theta_0 = 0 for the stance foot.
    """
    e = np.eye(NUM_JOINTS)
    for b in range(1, NUM_JOINTS):
        e[b, b - 1] = -1.0
    return e


def joint_to_mujoco_matrix() -> np.ndarray:
    """P (6, 6) = diag(MUJOCO_JOINT_SIGN): MuJoCo hinge coordinates u = P q."""
    return np.diag(np.asarray(MUJOCO_JOINT_SIGN, dtype=np.float64))


def _base_dofs(floating_base: bool) -> int:
    return NUM_BASE_DOF if floating_base else 0


def _joint_vector(name: str, x: Any) -> np.ndarray:
    """``x`` as float64 of shape (..., 6); ValueError naming ``name`` otherwise."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1:] != (NUM_JOINTS,):
        raise ValueError(f"{name}: expected shape (..., {NUM_JOINTS}), got {x.shape}")
    return x


def _with_base(u: np.ndarray, floating_base: bool) -> np.ndarray:
    """MuJoCo hinge coordinates u (..., 6) with the base's coordinates (at 0) in front."""
    return np.concatenate([np.zeros(u.shape[:-1] + (_base_dofs(floating_base),)), u], axis=-1)


def _hinges(qpos: Any, floating_base: bool) -> np.ndarray:
    """The six hinge coordinates of a MuJoCo qpos (..., nq), base dropped."""
    qpos = np.asarray(qpos, dtype=np.float64)
    n = _base_dofs(floating_base) + NUM_JOINTS
    if qpos.shape[-1:] != (n,):
        raise ValueError(f"qpos: expected shape (..., {n}), got {qpos.shape}")
    return qpos[..., -NUM_JOINTS:]


def joint_to_qpos(q: Any, *, floating_base: bool = False) -> np.ndarray:
    """Joint angles q (..., 6) rad -> MuJoCo qpos (..., nq), base at rest at 0.

    Also maps rates and accelerations to qvel / qacc (the map is linear and
    nq = nv for this model).
    """
    q = _joint_vector("q", q)
    return _with_base(q * np.asarray(MUJOCO_JOINT_SIGN) + 0.0, floating_base)  # no "-0" in XML


def qpos_to_joint(qpos: Any, *, floating_base: bool = False) -> np.ndarray:
    """MuJoCo qpos (..., nq) -> joint angles q (..., 6) rad (the base is dropped)."""
    return _hinges(qpos, floating_base) * np.asarray(MUJOCO_JOINT_SIGN)


def theta_to_qpos(theta: Any, *, floating_base: bool = False) -> np.ndarray:
    """Absolute angles theta (..., 6) rad -> MuJoCo qpos (..., nq); also for rates."""
    theta = _joint_vector("theta", theta)
    return _with_base(theta @ theta_to_mujoco_matrix().T, floating_base)


def qpos_to_theta(qpos: Any, *, floating_base: bool = False) -> np.ndarray:
    """MuJoCo qpos (..., nq) -> absolute angles theta (..., 6) rad (base dropped)."""
    return np.cumsum(_hinges(qpos, floating_base), axis=-1)


def _scalar_fields(model: BipedModel) -> dict[str, float]:
    """The model fields the MJCF uses, as checked positive Python floats."""
    name = type(model).__name__
    out = {}
    for field in _USED_FIELDS:
        value = getattr(model, field)
        if np.ndim(value) != 0:
            raise ValueError(
                f"{name}.{field}: to_mjcf needs one robot (a scalar), got shape {np.shape(value)}"
            )
        try:
            v = float(value)
        except Exception as err:  # a tracer: MJCF text needs concrete numbers
            raise ValueError(f"{name}.{field}: to_mjcf needs a concrete number") from err
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"{name}.{field} = {v!r}: must be a finite number > 0")
        out[field] = v
    return out


def _fmt(*xs: float) -> str:
    # 17 significant digits: the XML round-trips float64 exactly.
    return " ".join(f"{x:.17g}" for x in xs)


def _foot_inertial(p: dict[str, float], sole_z: float) -> tuple[float, float, float, float]:
    """(mass, com x, com z, pitch inertia) of a welded foot in its body frame.

    ``sole_z`` is the sole point's z in the frame (0 for the stance foot,
    whose frame is at the sole; -l2 for the swing foot, framed at its ankle).
    The ankle block lies between sole and ankle, so its centre is half way.
    """
    la, lb, l2 = p["heel_length_m"], p["toe_length_m"], p["ankle_height_m"]
    m1, m2 = p["foot_mass_kg"], p["ankle_mass_kg"]
    ankle_z = sole_z + l2
    plate = np.array([(lb - la) / 2.0, sole_z])
    block = np.array([0.0, (sole_z + ankle_z) / 2.0])
    mass = m1 + m2
    com = (m1 * plate + m2 * block) / mass
    inertia = (
        m1 * (la + lb) ** 2 / 12.0
        + m2 * l2**2 / 12.0
        + m1 * float(np.sum((plate - com) ** 2))
        + m2 * float(np.sum((block - com) ** 2))
    )
    return mass, float(com[0]), float(com[1]), inertia


def _inertial(mass: float, com_x: float, com_z: float, pitch_inertia: float) -> str:
    i = pitch_inertia
    return (
        f'<inertial pos="{_fmt(com_x, 0.0, com_z)}" mass="{_fmt(mass)}" '
        f'diaginertia="{_fmt(i, i, i)}"/>'
    )


def _rod(mass: float, length: float, com_z: float) -> str:
    return _inertial(mass, 0.0, com_z, mass * length**2 / 12.0)


def _capsule(name: str, z0: float, z1: float) -> str:
    return f'<geom name="{name}" type="capsule" fromto="{_fmt(0, 0, z0, 0, 0, z1)}"/>'


def _plate(name: str, p: dict[str, float], sole_z: float) -> str:
    la, lb = p["heel_length_m"], p["toe_length_m"]
    half_width = p["hip_width_m"] / 4.0
    centre = _fmt((lb - la) / 2.0, 0.0, sole_z + _PLATE_HALF_THICKNESS_M)
    size = _fmt((la + lb) / 2.0, half_width, _PLATE_HALF_THICKNESS_M)
    return f'<geom name="{name}" type="box" pos="{centre}" size="{size}"/>'


def _hinge(name: str) -> str:
    return f'<joint name="{name}" type="hinge" axis="0 1 0" limited="false"/>'


def _keyframe_block(
    keyframes: Any, key_times: Any, floating_base: bool, indent: str, key_names: Any = None
) -> list[str]:
    if keyframes is None:
        if key_times is not None:
            raise ValueError("key_times: given without keyframes")
        if key_names is not None:
            raise ValueError("key_names: given without keyframes")
        return []
    q = np.asarray(keyframes, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != NUM_JOINTS or q.shape[0] < 1:
        raise ValueError(f"keyframes: expected shape (K, {NUM_JOINTS}) with K >= 1, got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("keyframes: joint angles must be finite")
    if key_times is None:
        times = np.zeros(q.shape[0])
    else:
        times = np.asarray(key_times, dtype=np.float64)
        if times.shape != (q.shape[0],):
            raise ValueError(
                f"key_times: expected shape ({q.shape[0]},) to match keyframes, got {times.shape}"
            )
        if not np.all(np.isfinite(times)):
            raise ValueError("key_times: times must be finite")
    names = [f"key_{k}" for k in range(q.shape[0])] if key_names is None else list(key_names)
    if len(names) != q.shape[0]:
        raise ValueError(f"key_names: expected {q.shape[0]} names to match keyframes, got {names}")
    # MJCF names are XML attributes and must be unique within the keyframes.
    if len(set(names)) != len(names) or not all(
        isinstance(n, str) and _KEY_NAME.fullmatch(n) for n in names
    ):
        raise ValueError(
            f"key_names: {names!r}; allowed: distinct names of letters, digits, '_', '.', '-'"
        )
    qpos = joint_to_qpos(q, floating_base=floating_base)
    lines = [f"{indent}<keyframe>"]
    for k in range(q.shape[0]):
        lines.append(
            f'{indent}  <key name="{names[k]}" time="{_fmt(times[k])}" qpos="{_fmt(*qpos[k])}"/>'
        )
    lines.append(f"{indent}</keyframe>")
    return lines


def _base_joint_lines() -> list[str]:
    return [
        f'<joint name="{BASE_JOINT_NAMES[0]}" type="slide" axis="1 0 0" limited="false"/>',
        f'<joint name="{BASE_JOINT_NAMES[1]}" type="slide" axis="0 0 1" limited="false"/>',
        f'<joint name="{BASE_JOINT_NAMES[2]}" type="hinge" axis="0 1 0" limited="false"/>',
    ]


def _chain(p: dict[str, float], base_joints: list[str], *, walking: bool) -> list[str]:
    """The nested ``<body>`` lines of the chain, indented for ``<worldbody>``.

    ``walking``: the variant of ``walking_mjcf``: the ankle blocks (inside the
    feet) do not collide, and each sole point carries a site.
    """
    l2, l3, l4, l5 = (
        p["ankle_height_m"],
        p["shank_length_m"],
        p["thigh_length_m"],
        p["torso_length_m"],
    )
    m3, m4, m5 = p["shank_mass_kg"], p["thigh_mass_kg"], p["torso_mass_kg"]
    ankle_s, knee_s, hip_s, hip_w, knee_w, ankle_w = JOINT_NAMES
    # A capsule's end cap reaches one radius past its end: the ankle block's
    # would poke below the sole, so in the walking model it is visual only.
    block_class = ' class="visual"' if walking else ""

    def block(name: str, z0: float, z1: float) -> str:
        return _capsule(name, z0, z1).replace("<geom ", f"<geom{block_class} ", 1)

    stance_site = ['<site name="stance_foot_sole" pos="0 0 0"/>'] if walking else []
    swing_site = [f'<site name="swing_foot_sole" pos="{_fmt(0, 0, -l2)}"/>'] if walking else []
    # (opening tag, contents) per body, nested in chain order.
    chain = [
        (
            f'<body name="{BODY_NAMES[0]}" pos="0 0 0">',
            base_joints
            + [
                _inertial(*_foot_inertial(p, 0.0)),
                _plate("stance_foot_plate", p, 0.0),
                block("stance_ankle_block", 0.0, l2),
            ]
            + stance_site,
        ),
        (
            f'<body name="{BODY_NAMES[1]}" pos="{_fmt(0, 0, l2)}">',
            [_hinge(ankle_s), _rod(m3, l3, l3 / 2), _capsule("stance_shank", 0.0, l3)],
        ),
        (
            f'<body name="{BODY_NAMES[2]}" pos="{_fmt(0, 0, l3)}">',
            [_hinge(knee_s), _rod(m4, l4, l4 / 2), _capsule("stance_thigh", 0.0, l4)],
        ),
        (
            f'<body name="{BODY_NAMES[3]}" pos="{_fmt(0, 0, l4)}">',
            [_hinge(hip_s), _rod(m5, l5, l5 / 2), _capsule("torso", 0.0, l5)],
        ),
        (
            f'<body name="{BODY_NAMES[4]}" pos="0 0 0">',
            [_hinge(hip_w), _rod(m4, l4, -l4 / 2), _capsule("swing_thigh", 0.0, -l4)],
        ),
        (
            f'<body name="{BODY_NAMES[5]}" pos="{_fmt(0, 0, -l4)}">',
            [_hinge(knee_w), _rod(m3, l3, -l3 / 2), _capsule("swing_shank", 0.0, -l3)],
        ),
        (
            f'<body name="{BODY_NAMES[6]}" pos="{_fmt(0, 0, -l3)}">',
            [
                _hinge(ankle_w),
                _inertial(*_foot_inertial(p, -l2)),
                block("swing_ankle_block", 0.0, -l2),
                _plate("swing_foot_plate", p, -l2),
            ]
            + swing_site,
        ),
    ]
    lines = []
    indent = "    "
    for open_tag, contents in chain:
        lines.append(indent + open_tag)
        indent += "  "
        lines += [indent + c for c in contents]
    for _ in chain:
        indent = indent[:-2]
        lines.append(indent + "</body>")
    return lines


def to_mjcf(
    model: BipedModel,
    *,
    floating_base: bool = False,
    keyframes: Any = None,
    key_times: Any = None,
    key_names: Any = None,
) -> str:
    """MJCF text of the planar chain of ``model`` (loads with ``MjModel.from_xml_string``).

    Args:
      model: one robot (scalar fields).
      floating_base: give the stance foot planar joints (slide x, slide z,
        hinge y at the sole point) instead of welding it to the world.
      keyframes: optional (K, 6) joint angles q in rad (``JOINT_NAMES`` order),
        written as ``<key qpos=...>`` (the base, if floating, at 0).
      key_times: optional (K,) key times in s; default 0.
      key_names: optional K distinct names of the keys (letters, digits,
        ``_ . -``); default ``key_0`` .. ``key_{K-1}``.

    Returns:
      The XML text.  nq = nv = 6 (9 with the floating base, base first).
    """
    p = _scalar_fields(model)
    base_joints = _base_joint_lines() if floating_base else []
    lines = [
        '<mujoco model="edaq_biped_planar">',
        '  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>',
        f'  <option gravity="{_fmt(0.0, 0.0, -p["gravity_m_s2"])}">',
        '    <flag contact="disable"/>',
        "  </option>",
        "  <default>",
        f'    <geom contype="0" conaffinity="0" mass="0" size="{_fmt(_LIMB_RADIUS_M)}"'
        ' rgba="0.6 0.6 0.7 1"/>',
        "  </default>",
        "  <worldbody>",
        '    <geom name="ground" type="plane" size="1 1 0.01" rgba="0.9 0.9 0.9 1"/>',
    ]
    lines += _chain(p, base_joints, walking=False)
    lines.append("  </worldbody>")
    lines += _keyframe_block(keyframes, key_times, floating_base, "  ", key_names)
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"


# Walking model (edaq_jax.replay) ------------------------------------------

# Collision bits: robot geoms collide with the ground, never with each other
# (a contact needs contype of one & conaffinity of the other).
_ROBOT_CONTYPE, _ROBOT_CONAFFINITY = 2, 1
_GROUND_CONTYPE, _GROUND_CONAFFINITY = 1, 2
FOOT_GEOM_NAMES = ("stance_foot_plate", "swing_foot_plate")
# The ground's geoms are "ground" (flat, slope; a staircase's first tread) and
# "ground_<i>" (a staircase's tread i): every geom whose name starts so.
GROUND_GEOM_PREFIX = "ground"
SOLE_SITE_NAMES = ("stance_foot_sole", "swing_foot_sole")
SERVO_NAMES = tuple(f"servo_{name}" for name in JOINT_NAMES)


def _positive(field: str, value: Any) -> float:
    try:
        v = float(value)
    except Exception as err:
        raise ValueError(f"{field} = {value!r}: must be a number > 0") from err
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{field} = {v!r}: must be a finite number > 0")
    return v


# A staircase's slabs reach this far behind the start and beyond its last tread, m.
_GROUND_REACH_M = 50.0
_SLAB_THICKNESS_M = 0.05


def _ground_lines(ground: Ground, friction: str) -> list[str]:
    """The ground's geoms, in ``<worldbody>``: a plane (flat, slope) or one box a tread."""
    common = (
        f' contype="{_GROUND_CONTYPE}" conaffinity="{_GROUND_CONAFFINITY}"'
        f' friction="{friction}" rgba="0.85 0.85 0.85 1"/>'
    )
    if ground.kind == "flat":  # the plane of every replay before the ground option
        return [f'    <geom name="ground" type="plane" size="{_fmt(50.0, 1.0, 0.01)}"' + common]
    if ground.kind == "slope":
        a = math.radians(ground.slope_deg)
        # zaxis: the plane's normal; MuJoCo turns z onto it about y (the minimal rotation).
        return [
            f'    <geom name="ground" type="plane" size="{_fmt(50.0, 1.0, 0.01)}"'
            f' zaxis="{_fmt(-math.sin(a), 0.0, math.cos(a))}"' + common
        ]
    t, h, n = ground.tread_m, ground.step_height_m, ground.num_treads
    bottom = min(0.0, n * h) - _SLAB_THICKNESS_M
    lines = []
    for i in range(n + 1):
        x0 = -_GROUND_REACH_M if i == 0 else (i - 0.5) * t
        x1 = (i + 0.5) * t if i < n else (n + 0.5) * t + _GROUND_REACH_M
        top = i * h
        name = "ground" if i == 0 else f"ground_{i}"
        centre = _fmt((x0 + x1) / 2.0, 0.0, (top + bottom) / 2.0)
        size = _fmt((x1 - x0) / 2.0, 1.0, (top - bottom) / 2.0)
        lines.append(f'    <geom name="{name}" type="box" pos="{centre}" size="{size}"' + common)
    return lines


def walking_mjcf(
    model: BipedModel,
    *,
    kp_nm_rad: float = 30.0,
    kv_nm_s_rad: float = 0.1,
    timestep_s: float = 0.0005,
    friction: float | None = None,
    armature_kg_m2: float = 0.0,
    ground: Ground | None = None,
) -> str:
    """MJCF of the planar biped walking freely on the ground (default a plane).

    The chain of ``to_mjcf(model, floating_base=True)`` (slide x, slide z and
    a pitch hinge at the first foot's sole point, masses and inertias
    identical) with contacts on: the two foot plates (boxes, sole at the sole
    point) and the shanks, thighs and torso collide with the ground plane
    (so a fall shows as a non-foot contact); robot geoms never collide with
    each other.  Sliding friction ``friction`` (default the model's
    ``friction_coefficient``) on every geom, condim 3 (MuJoCo takes the
    larger of the two geoms' coefficients: both are this value).  Each
    joint has a position servo ``SERVO_NAMES[j]`` on its MuJoCo hinge
    (ctrl = the hinge angle u = sign_j q_j of ``MUJOCO_JOINT_SIGN``), torque
    kp (ctrl - u) - kv du/dt clamped at +-``model.torque_limit_nm``.  The
    implicitfast integrator keeps the servo damping stable at the step.  Sites
    ``SOLE_SITE_NAMES`` mark the sole points; camera ``side`` follows the
    robot's centre of mass.

    Args:
      model: one robot (scalar fields).
      kp_nm_rad: servo stiffness, N m/rad.  kv_nm_s_rad: servo damping, N m s/rad.
      timestep_s: physics step, s.  friction: sliding friction coefficient.
      armature_kg_m2: rotor inertia added to each joint (0: the planning model).
      ground: the ground (``Ground``; default flat, the plane z = 0); its geoms
        are named ``GROUND_GEOM_PREFIX``, ``GROUND_GEOM_PREFIX_<i>``.  The robot's
        start pose on it is the caller's (``Ground.foot_pitch_rad``).

    Returns:
      The XML text (nq = nv = 9: base x, z, pitch, then the six joints; nu = 6).
    """
    p = _scalar_fields(model)
    kp = _positive("kp_nm_rad", kp_nm_rad)
    kv = float(kv_nm_s_rad)
    if not (math.isfinite(kv) and kv >= 0.0):
        raise ValueError(f"kv_nm_s_rad = {kv_nm_s_rad!r}: must be a finite number >= 0")
    dt = _positive("timestep_s", timestep_s)
    mu = _positive("friction", model.friction_coefficient if friction is None else friction)
    armature = float(armature_kg_m2)
    if not (math.isfinite(armature) and armature >= 0.0):
        raise ValueError(f"armature_kg_m2 = {armature_kg_m2!r}: must be a finite number >= 0")
    limit = _positive(f"{type(model).__name__}.torque_limit_nm", model.torque_limit_nm)
    leg = p["ankle_height_m"] + p["shank_length_m"] + p["thigh_length_m"]
    geom_friction = _fmt(mu, 0.005, 0.0001)
    lines = [
        '<mujoco model="edaq_biped_walking">',
        '  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>',
        f'  <option timestep="{_fmt(dt)}" gravity="{_fmt(0.0, 0.0, -p["gravity_m_s2"])}"'
        ' integrator="implicitfast"/>',
        '  <visual><global offwidth="640" offheight="480"/></visual>',
        "  <default>",
        f'    <joint armature="{_fmt(armature)}"/>',
        f'    <geom contype="{_ROBOT_CONTYPE}" conaffinity="{_ROBOT_CONAFFINITY}" condim="3"'
        f' friction="{geom_friction}" mass="0" size="{_fmt(_LIMB_RADIUS_M)}"'
        ' rgba="0.6 0.6 0.7 1"/>',
        '    <site size="0.004" rgba="0.9 0.2 0.2 1"/>',
        '    <default class="visual"><geom contype="0" conaffinity="0"/></default>',
        "  </default>",
        "  <worldbody>",
        '    <light name="sun" pos="0 -1 2" dir="0 1 -2" directional="true"/>',
        *_ground_lines(ground or Ground(), geom_friction),
    ]
    chain = _chain(p, _base_joint_lines(), walking=True)
    # The tracking camera sits in the base body: trackcom follows the whole robot.
    camera = (
        f'<camera name="side" mode="trackcom" pos="{_fmt(0.0, -4.0 * leg, 0.6 * leg)}"'
        ' xyaxes="1 0 0 0 0 1"/>'
    )
    chain.insert(1, "      " + camera)
    lines += chain
    lines.append("  </worldbody>")
    lines.append("  <actuator>")
    for name, servo in zip(JOINT_NAMES, SERVO_NAMES, strict=True):
        lines.append(
            f'    <position name="{servo}" joint="{name}" kp="{_fmt(kp)}" kv="{_fmt(kv)}"'
            f' forcelimited="true" forcerange="{_fmt(-limit, limit)}"/>'
        )
    lines.append("  </actuator>")
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"
