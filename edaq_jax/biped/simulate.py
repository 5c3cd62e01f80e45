"""A gait played on a floating-base MuJoCo biped, and the walk measured.

``simulate`` builds ``mjcf.walking_mjcf`` of the robot (free in the plane,
contacts against the ground: a plane, a slope or a staircase,
``ReplayConfig.ground``; position servos clamped at the model's
torque limit) and plays the gait through the balance controller of
``biped.balance`` (by default torso-pitch feedback, the sole-bounded
ankle with its toe side released and the gait clock; ``OPEN_LOOP`` plays
it open loop) for N steps with the legs
alternating, from the gait's first pose and joint velocities;
``largest_push`` and ``robustness`` replay it perturbed.  No
files: ``edaq_jax.io.replay_files`` writes the plots and the command is
``python -m edaq_jax.replay``.  MuJoCo is imported on the first simulation;
it is the ``replay`` extra (``pip install 'edaq_jax[replay]'``), and without
it a simulation raises ``ImportError`` naming the extra (``MUJOCO_MISSING``).
docs/walking.md describes the model, the servo choices and the measurements.

This module is over 500 lines, kept whole: one concept, the replay loop, with the
config that parametrises it and the measurements it takes inside the loop
(the balance controller's and gait clock's arithmetic is in ``biped.balance``).

Leg labelling: MuJoCo's chain runs foot A -> leg A -> torso -> leg B -> foot
B.  The gait's joint vector q is labelled stance/swing; in step k (k = 0, 1,
...) leg A is the stance leg for even k, so the servo targets of legs A, B
are q for even k and S q (``gait.LEG_SWAP``) for odd k.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from edaq_jax._json import to_strict_json
from edaq_jax.biped.balance import Balance, GaitClock, lip_omega
from edaq_jax.biped.gait import LEG_SWAP, GaitSpec
from edaq_jax.biped.ground import Ground, parse_ground
from edaq_jax.biped.mjcf import (
    BASE_JOINT_NAMES,
    BODY_NAMES,
    FOOT_GEOM_NAMES,
    GROUND_GEOM_PREFIX,
    MUJOCO_JOINT_SIGN,
    SOLE_SITE_NAMES,
    walking_mjcf,
)
from edaq_jax.biped.model import NUM_JOINTS, BipedModel
from edaq_jax.biped.planned import _THETA_FROM_Q, planned_zmp_x, spline_derivatives

__all__ = [
    "DEFAULT_PUSHES_NS",
    "OPEN_LOOP",
    "WALK_MAX_FOOT_SLIP_M",
    "WALK_MIN_DISTANCE_RATIO",
    "ReplayConfig",
    "ground_of",
    "largest_push",
    "robustness",
    "simulate",
    "walk_shortfalls",
]

_NB = len(BASE_JOINT_NAMES)
_SIGN = np.asarray(MUJOCO_JOINT_SIGN)
_SWAP = np.asarray(LEG_SWAP)
_ROBOT = 1  # MuJoCo body id of foot A, the chain's root: its subtree is the robot

# What "walked" means (issue 29): no fall, at least this share of the planned
# distance, and no stance foot sliding more than this while on the ground.
WALK_MIN_DISTANCE_RATIO = 0.8
WALK_MAX_FOOT_SLIP_M = 0.02
# A staircase has treads for this many steps beyond the walk's (then it is flat
# at the top): a gait that walks further than planned stays on the stairs' last
# level, not past a ledge.
_EXTRA_TREADS = 5


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """How a gait is played and when the robot counts as fallen.

    Attributes:
      num_steps: steps to walk (legs alternating), >= 1.
      servo_hz: rate at which the servo targets change (zero-order hold), Hz.
      kp_nm_rad, kv_nm_s_rad: position-servo stiffness and damping.
      timestep_s: physics step (a whole number of them per servo period).
      armature_kg_m2: rotor inertia per joint (0: the planning model has none).
      pitch_feedback: gain (rad of stance hip per rad of torso pitch error)
        of the torso-pitch feedback on the stance hip (default 0.5).
      pitch_rate_feedback: its rate term (rad of stance hip per rad/s of
        torso pitch rate error, i.e. s).
      ankle_cop_margin_m: a number m (default 0.01): in single support the
        stance ankle servo's torque is bounded so the centre of pressure
        stays m inside the sole (the ankle strategy); None: the plain servo.
      foot_placement_gain: the swing foot lands this times the capture-point
        error beyond foot_placement_deadband_m (m) ahead of its planned
        foothold, clamped to +-foot_placement_max_m.
        Gains 0 and ankle_cop_margin_m None (``OPEN_LOOP``) play the gait
        open loop; ``biped.balance`` and docs/walking.md, "The balance
        controller".
      ankle_toe_margin_m: the ankle bound's margin on the toe side only
        (None: ankle_cop_margin_m; negative: the CoP may pass the toe).
      retime_gain: 1/m; > 0 plays the spline at a gait time whose rate is
        1 + retime_gain x (capture-point error beyond retime_deadband_m),
        clamped to [1/retime_max_rate, retime_max_rate], in single support.
      retime_forward_only: the clamp is [1, retime_max_rate] (the clock only
        runs ahead, after a forward push; never slower than the plan).
      touchdown_reset: the swing foot touching down in the second half of
        single support jumps the gait time to heel strike (``GaitClock``;
        docs/walking.md, "Re-timing the step").
      max_torso_pitch_rad: fallen once |torso pitch| exceeds it.
      min_hip_height_fraction: fallen once the hip is lower than this
        fraction of the leg length l2 + l3 + l4.
      start_from_rest: start with zero joint velocities instead of the gait's.
      friction: sliding friction (None: the model's friction_coefficient).
      torque_limit_nm: servo torque clamp (None: the model's torque_limit_nm;
        a larger one is a diagnostic, not the robot).
      torso_mass_scale: the simulated torso's mass over the model's (the gait
        is unchanged: a model-mismatch check).
      push_impulse_ns: horizontal impulse on the torso (N s, + forward),
        applied as a constant force over push_duration_s from
        push_step + push_phase of a period.
      ground: "flat" (default), "slope:DEG" (a plane rising DEG degrees in +x;
        negative: downhill) or "steps:HEIGHT_M" (a staircase, a riser of
        HEIGHT_M half way between the planned footholds; negative: down);
        ``ground.Ground``, built by ``ground_of``.
    """

    num_steps: int = 10
    # The servos and the physics step.  (A field list like RunConfig's: each
    # config is its own table, alike in shape only.)
    servo_hz: float = 100.0
    kp_nm_rad: float = 30.0
    kv_nm_s_rad: float = 0.1
    timestep_s: float = 0.0005
    armature_kg_m2: float = 0.0
    # The balance controller (biped.balance), and when the robot counts as fallen.
    # Default: the controller tuned on seeds 100-104 (docs/walking.md; the gait clock and
    # the toe-side margin since the second re-timing try); OPEN_LOOP: off.
    pitch_feedback: float = 0.5
    pitch_rate_feedback: float = 0.0
    ankle_cop_margin_m: float | None = 0.01
    foot_placement_gain: float = 0.0
    foot_placement_deadband_m: float = 0.05
    foot_placement_max_m: float = 0.05
    ankle_toe_margin_m: float | None = -0.05
    retime_gain: float = 10.0
    retime_deadband_m: float = 0.05
    retime_max_rate: float = 1.5
    retime_forward_only: bool = False
    touchdown_reset: bool = False
    max_torso_pitch_rad: float = 0.8
    min_hip_height_fraction: float = 0.5
    # The robustness variants: start, friction, servo clamp, torso mass, push.
    start_from_rest: bool = False
    friction: float | None = None
    torque_limit_nm: float | None = None
    torso_mass_scale: float = 1.0
    push_impulse_ns: float = 0.0
    push_step: int = 2
    push_phase: float = 0.3
    push_duration_s: float = 0.05
    ground: str = "flat"

    def __post_init__(self) -> None:
        name = type(self).__name__
        n = self.num_steps
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"{name}.num_steps = {n!r}: must be an integer >= 1")
        for field in ("servo_hz", "kp_nm_rad", "timestep_s", "torso_mass_scale"):
            _positive(name, field, getattr(self, field))
        _positive(name, "push_duration_s", self.push_duration_s)
        _positive(name, "foot_placement_max_m", self.foot_placement_max_m)
        nonnegative = ("kv_nm_s_rad", "armature_kg_m2", "pitch_feedback", "pitch_rate_feedback")
        for field in (*nonnegative, "foot_placement_gain", "foot_placement_deadband_m"):
            v = getattr(self, field)
            ok = isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
            if not (ok and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}.{field} = {v!r}: must be a finite number >= 0")
        if self.ankle_cop_margin_m is not None:
            v = self.ankle_cop_margin_m
            ok = isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
            if not (ok and math.isfinite(v) and v >= 0.0):
                raise ValueError(
                    f"{name}.ankle_cop_margin_m = {v!r}: must be None or a finite number >= 0"
                )
        for field in ("retime_gain", "retime_deadband_m"):
            v = getattr(self, field)
            ok = isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
            if not (ok and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}.{field} = {v!r}: must be a finite number >= 0")
        r = self.retime_max_rate
        ok = isinstance(r, (int, float, np.floating)) and not isinstance(r, bool)
        if not (ok and math.isfinite(r) and 1.0 <= r <= 4.0):
            raise ValueError(f"{name}.retime_max_rate = {r!r}: must be a number in [1, 4]")
        for field in ("touchdown_reset", "retime_forward_only"):
            if not isinstance(getattr(self, field), bool):
                raise ValueError(f"{name}.{field} = {getattr(self, field)!r}: must be a bool")
        v = self.ankle_toe_margin_m
        if v is not None:
            ok = isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
            if not (ok and math.isfinite(v)):
                raise ValueError(
                    f"{name}.ankle_toe_margin_m = {v!r}: must be None or a finite number (m)"
                )
        _positive(name, "max_torso_pitch_rad", self.max_torso_pitch_rad)
        f = self.min_hip_height_fraction
        if not (isinstance(f, (int, float)) and 0.0 <= f < 1.0):
            raise ValueError(f"{name}.min_hip_height_fraction = {f!r}: must be in [0, 1)")
        if self.friction is not None:
            _positive(name, "friction", self.friction)
        if self.torque_limit_nm is not None:
            _positive(name, "torque_limit_nm", self.torque_limit_nm)
        if not (
            isinstance(self.push_impulse_ns, (int, float)) and math.isfinite(self.push_impulse_ns)
        ):
            raise ValueError(f"{name}.push_impulse_ns = {self.push_impulse_ns!r}: must be finite")
        if not 0.0 <= self.push_phase < 1.0:
            raise ValueError(f"{name}.push_phase = {self.push_phase!r}: must be in [0, 1)")
        ps = self.push_step
        if isinstance(ps, bool) or not isinstance(ps, (int, np.integer)) or ps < 0:
            raise ValueError(f"{name}.push_step = {ps!r}: must be an integer >= 0")
        try:
            parse_ground(self.ground)
        except ValueError as exc:
            raise ValueError(f"{name}.{exc}") from None
        ticks = 1.0 / (self.servo_hz * self.timestep_s)
        if abs(ticks - round(ticks)) > 1e-6 or round(ticks) < 1:
            raise ValueError(
                f"{name}.servo_hz = {self.servo_hz!r} with timestep_s = {self.timestep_s!r}: "
                "a servo period must be a whole number (>= 1) of physics steps"
            )

    @property
    def physics_steps_per_tick(self) -> int:
        return int(round(1.0 / (self.servo_hz * self.timestep_s)))


# The balance controller's fields set to off: ReplayConfig(**OPEN_LOOP) plays the spline alone.
OPEN_LOOP = {
    "pitch_feedback": 0.0,
    "pitch_rate_feedback": 0.0,
    "ankle_cop_margin_m": None,
    "ankle_toe_margin_m": None,
    "foot_placement_gain": 0.0,
    "retime_gain": 0.0,
    "touchdown_reset": False,
}


def _positive(cls: str, field: str, value: Any) -> None:
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and value > 0.0):
        raise ValueError(f"{cls}.{field} = {value!r}: must be a finite number > 0")


class _Ids:
    """MuJoCo ids the replay reads."""

    def __init__(self, mujoco: Any, m: Any) -> None:
        def obj(kind, name):
            i = mujoco.mj_name2id(m, kind, name)
            if i < 0:  # pragma: no cover - the MJCF defines them
                raise RuntimeError(f"walking MJCF lacks {name}")
            return i

        self.torso = obj(mujoco.mjtObj.mjOBJ_BODY, BODY_NAMES[3])
        obj(mujoco.mjtObj.mjOBJ_GEOM, GROUND_GEOM_PREFIX)  # every ground has this one
        names = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom))
        self.ground = frozenset(
            g
            for g, name in enumerate(names)
            if name == GROUND_GEOM_PREFIX or name.startswith(GROUND_GEOM_PREFIX + "_")
        )
        self.feet = tuple(obj(mujoco.mjtObj.mjOBJ_GEOM, g) for g in FOOT_GEOM_NAMES)
        self.soles = tuple(obj(mujoco.mjtObj.mjOBJ_SITE, s) for s in SOLE_SITE_NAMES)


def _ground_contacts(mujoco: Any, m: Any, d: Any, ids: _Ids, buf: np.ndarray):
    """(sum of normal forces N, their moment sum(Fn x) N m, name of a non-foot geom
    touching the ground or None, sum of the horizontal forces N, the normal
    force on each foot (foot A's plate, foot B's) N) of the ground contacts now."""
    fz_sum, moment, other, fx_sum, fz_feet = 0.0, 0.0, None, 0.0, [0.0, 0.0]
    for c in range(d.ncon):
        con = d.contact[c]
        g1, g2 = int(con.geom1), int(con.geom2)
        if g1 in ids.ground:
            g = g2
        elif g2 in ids.ground:
            g = g1
        else:
            continue
        if g not in ids.feet:
            other = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
            continue
        mujoco.mj_contactForce(m, d, c, buf)
        # The contact frame's first axis is the normal (on a slope, tilted with it:
        # cos 2 deg = 0.9994 of the vertical force).
        fz_sum += buf[0]
        fz_feet[ids.feet.index(g)] += buf[0]
        moment += buf[0] * float(con.pos[0])
        fx_sum += float(con.frame[0] * buf[0] + con.frame[3] * buf[1] + con.frame[6] * buf[2])
    return fz_sum, moment, other, fx_sum, fz_feet


#: Why a replay cannot run without MuJoCo, and the fix: it is the ``replay``
#: extra, so a user who only optimises does not install it.
MUJOCO_MISSING = "mujoco is not installed; pip install 'edaq_jax[replay]'"


def mujoco_available() -> bool:
    """Whether ``import mujoco`` would find MuJoCo, without importing it (the
    tools check before anything runs, and before ``MUJOCO_GL`` is final)."""
    if "mujoco" in sys.modules:
        return sys.modules["mujoco"] is not None
    return importlib.util.find_spec("mujoco") is not None


def import_mujoco() -> Any:
    """The ``mujoco`` module, or an ``ImportError`` saying which extra has it."""
    try:
        import mujoco
    except ImportError as exc:
        raise ImportError(f"edaq_jax replay: {MUJOCO_MISSING}", name="mujoco") from exc
    return mujoco


def ground_of(config: ReplayConfig, gait: GaitSpec) -> Ground:
    """The ground ``config.ground`` names, its treads (a staircase's) one step of
    ``gait`` long, enough of them for the walk."""
    return Ground.from_text(
        config.ground,
        tread_m=float(gait.step_length_m),
        num_treads=config.num_steps + _EXTRA_TREADS,
    )


def _build(model: BipedModel, config: ReplayConfig, ground: Ground) -> tuple[Any, Any, Any]:
    mujoco = import_mujoco()

    sim_model = model
    if config.torso_mass_scale != 1.0:
        sim_model = dataclasses.replace(
            sim_model, torso_mass_kg=float(model.torso_mass_kg) * config.torso_mass_scale
        )
    if config.torque_limit_nm is not None:
        sim_model = dataclasses.replace(sim_model, torque_limit_nm=float(config.torque_limit_nm))
    xml = walking_mjcf(
        sim_model,
        kp_nm_rad=config.kp_nm_rad,
        kv_nm_s_rad=config.kv_nm_s_rad,
        timestep_s=config.timestep_s,
        friction=config.friction,
        armature_kg_m2=config.armature_kg_m2,
        ground=ground,
    )
    m = mujoco.MjModel.from_xml_string(xml)
    return mujoco, m, mujoco.MjData(m)


def _planned_com(mujoco: Any, m: Any, q_plan: np.ndarray, dq_plan: np.ndarray) -> np.ndarray:
    """(ticks, 3): the plan's centre of mass x from the stance sole point, its x
    velocity and its height, on the walking model with the stance foot flat
    at the origin (the plan's fixed foot)."""
    d = mujoco.MjData(m)
    out = np.zeros((len(q_plan), 3))
    for k in range(len(q_plan)):
        d.qpos[:] = 0.0
        d.qvel[:] = 0.0
        d.qpos[_NB:] = _SIGN * q_plan[k]
        d.qvel[_NB:] = _SIGN * dq_plan[k]
        mujoco.mj_forward(m, d)
        mujoco.mj_subtreeVel(m, d)
        out[k] = d.subtree_com[_ROBOT][0], d.subtree_linvel[_ROBOT][0], d.subtree_com[_ROBOT][2]
    return out


def _plan_at(plan: np.ndarray, plan_step: np.ndarray, index: float, step: int) -> np.ndarray:
    """The plan's row at a fractional tick index (linear within a step; the
    leg swap between steps is a jump, so held there), taken from the clock's
    ``step``: the gait time summed tick by tick lands a rounding error either
    side of a step's first tick, and a row of the other step, labelled for
    the other stance leg, would swap the legs' targets for a tick."""
    i0 = min(int(math.floor(index + 1e-6)), len(plan) - 1)
    while i0 > 0 and plan_step[i0] > step:
        i0 -= 1
    while i0 < len(plan) - 1 and plan_step[i0] < step:
        i0 += 1
    i1 = min(i0 + 1, len(plan) - 1)
    f = index - i0
    if f <= 0.0 or plan_step[i1] != plan_step[i0]:
        return plan[i0].copy()
    return plan[i0] * (1.0 - f) + plan[i1] * f


def _to_legs(q_stance: np.ndarray, step: int) -> np.ndarray:
    """Stance/swing-labelled joint vector -> legs A, B (A stance on even steps)."""
    return q_stance if step % 2 == 0 else q_stance[_SWAP]


def simulate(
    model: BipedModel,
    gait: GaitSpec,
    key_poses: Any,
    config: ReplayConfig | None = None,
    *,
    frame_callback: Any = None,
    frame_hz: float = 25.0,
    step_callback: Any = None,
) -> dict[str, Any]:
    """Play the gait on the walking MJCF; the measurements and per-tick series.

    Args:
      model, gait: the robot and the step timing of the optimisation.
      key_poses: (K, 6) key poses in rad (``JOINT_NAMES`` order), K = ``gait.num_key_poses``.
      config: how to play it (default ``ReplayConfig()``).
      frame_callback: optional f(mujoco, m, data) called at ``frame_hz``
        (rendering).
      step_callback: optional f(step) called as each step of the walk begins
        (0 .. num_steps - 1; a progress bar's count).

    Returns:
      A dict: ``metrics`` (JSON-ready numbers, see docs/walking.md) and
      ``series`` (NumPy arrays per servo tick: t_s, torso_pitch_rad and
      planned, hip_height_m and planned, cop_x_m and zmp_x_m in the stance
      sole's frame, normal_force_n).
    """
    config = config or ReplayConfig()
    key_poses = np.asarray(key_poses, dtype=np.float64)
    want = (gait.num_key_poses, NUM_JOINTS)
    if key_poses.shape != want or not np.all(np.isfinite(key_poses)):
        raise ValueError(
            f"key_poses: expected finite {want} rad (the gait's key poses x joints), "
            f"got {key_poses.shape}"
        )
    ground = ground_of(config, gait)
    mujoco, m, d = _build(model, config, ground)
    ids = _Ids(mujoco, m)
    period = float(gait.period_s)
    step_length = float(gait.step_length_m)
    strike_phase = gait.strike_sample / gait.num_samples  # double support from here
    per_tick = config.physics_steps_per_tick
    dt_tick = per_tick * float(m.opt.timestep)
    num_ticks = int(round(config.num_steps * period / dt_tick))
    t_ticks = np.arange(num_ticks) * dt_tick
    q_plan, dq_plan, ddq_plan = spline_derivatives(key_poses, gait, t_ticks, model)
    # The planned ZMP at mid-tick: the measured CoP is the mean over the tick.
    zmp_plan = planned_zmp_x(
        model, *spline_derivatives(key_poses, gait, t_ticks + dt_tick / 2, model)
    )
    theta_plan = q_plan @ _THETA_FROM_Q.T
    pitch_rate_plan = (dq_plan @ _THETA_FROM_Q.T)[:, 2]
    com_plan = _planned_com(mujoco, m, q_plan, dq_plan)
    balance = Balance.for_replay(model, gait, config, float(np.mean(com_plan[:, 2])))
    clock = GaitClock.for_replay(model, gait, config)
    omega = lip_omega(float(model.gravity_m_s2), float(np.mean(com_plan[:, 2])))
    l2, l3, l4 = (
        float(model.ankle_height_m),
        float(model.shank_length_m),
        float(model.thigh_length_m),
    )
    hip_plan = l2 + l3 * np.cos(theta_plan[:, 0]) + l4 * np.cos(theta_plan[:, 1])
    # The plan per nominal tick: q (6), torso pitch and rate, CoM x and v, hip height, ZMP.
    plan = np.column_stack([q_plan, theta_plan[:, 2], pitch_rate_plan, com_plan[:, :2]])
    plan = np.column_stack([plan, hip_plan, zmp_plan])
    plan_step = np.floor(t_ticks / period + 1e-9)
    if clock is not None:  # the gait time may run slow: room for the longer walk
        n_max = int(math.ceil(num_ticks * config.retime_max_rate)) + 1
        t_ticks = np.arange(n_max) * dt_tick
    leg_length = l2 + l3 + l4
    limit = float(
        model.torque_limit_nm if config.torque_limit_nm is None else config.torque_limit_nm
    )

    # Start: foot A flat on the ground with its sole point at the origin, the
    # gait's first pose (on a slope the whole robot tilted with the foot).
    q0, dq0, _ = spline_derivatives(key_poses, gait, np.zeros(1), model)
    d.qpos[:] = 0.0
    d.qvel[:] = 0.0
    d.qpos[2] = ground.foot_pitch_rad
    d.qpos[_NB:] = _SIGN * q0[0]
    if not config.start_from_rest:
        d.qvel[_NB:] = _SIGN * dq0[0]
    mujoco.mj_forward(m, d)
    hip_x0 = float(d.xpos[ids.torso][0])

    push_force = config.push_impulse_ns / config.push_duration_s
    push_t0 = (config.push_step + config.push_phase) * period
    push_t1 = push_t0 + config.push_duration_s

    n = len(t_ticks)
    played = plan[:n].copy() if clock is None else np.full((n, plan.shape[1]), np.nan)
    phases = np.mod((t_ticks + dt_tick / 2) / period, 1.0)
    series = {
        "t_s": t_ticks,
        "torso_pitch_rad": np.full(n, np.nan),
        "torso_pitch_planned_rad": played[:, 6],
        "hip_height_m": np.full(n, np.nan),
        "hip_height_planned_m": played[:, 10],
        "cop_x_m": np.full(n, np.nan),
        "zmp_x_m": played[:, 11],
        "normal_force_n": np.full(n, np.nan),
    }
    tracking = np.full((n, NUM_JOINTS), np.nan)
    slip = np.zeros(config.num_steps)
    rock = np.zeros(config.num_steps)
    # Foot slip (per foot): from touchdown to lift-off (from the planned heel
    # strike that lands it, through the step it stands, to that step's end), the
    # heel's, sole point's and toe's horizontal travel since the foot's first
    # tick on the ground, over the ticks it is on the ground; its slip is the
    # least of the three (a foot rolling on its heel or toe keeps that point still).
    la, lb = float(model.heel_length_m), float(model.toe_length_m)
    foot_span = [False, False]  # each foot within its planned contact now
    foot_x0: list[np.ndarray | None] = [None, None]
    foot_travel = [np.zeros(3), np.zeros(3)]
    step_start_x = np.full(config.num_steps + 1, np.nan)  # hip x as each step begins
    step_start_t = np.full(config.num_steps + 1, np.nan)
    peak_torque = 0.0
    saturated_steps = 0
    physics_steps = 0
    fell, fall_reason, fall_time = False, None, None
    frame_every = max(1, int(round(1.0 / (frame_hz * dt_tick))))
    contact_force = np.zeros(6)
    fz_last = fx_last = 0.0  # the last tick's ground force (none before the first)
    # Which feet touch the ground (a normal force within the last tick): at the
    # start foot A, placed on it (foot B, lifting, is not yet within its contact).
    foot_contact = [True, False]
    other_contact = None
    ticks_run = 0
    begun = -1  # the last step step_callback was told of

    for k in range(n):
        t = t_ticks[k]
        if clock is None:
            step = min(int(math.floor(t / period + 1e-9)), config.num_steps - 1)
            phase = t / period - step
            row = plan[k]
        else:
            step, phase = clock.step_phase()
            if step >= config.num_steps:
                break
            played[k] = row = _plan_at(plan, plan_step, clock.tau / dt_tick, step)
            phases[k] = phase
        ticks_run = k + 1
        if step > begun:
            begun = step
            step_start_x[step] = float(d.xpos[ids.torso][0])
            step_start_t[step] = float(t)
            if step_callback is not None:
                step_callback(step)
        q_plan_k = row[:NUM_JOINTS]
        stance = step % 2  # 0: foot A, 1: foot B
        qpos = d.qpos
        u = np.asarray(qpos[_NB:])
        legs = _SIGN * u  # joint angles of legs A, B
        q_meas = _to_legs(legs, step)  # stance/swing labelled (the swap is its own inverse)
        base_pitch = float(qpos[2])
        chain = base_pitch + np.cumsum(u)
        torso_pitch = float(chain[2])
        hip_x = float(d.xpos[ids.torso][0])
        hip_z = float(d.xpos[ids.torso][2]) - ground.height_at(hip_x)  # above the ground
        feet_pitch = (base_pitch, float(chain[5]))
        foot_pitch = feet_pitch[stance]
        sole_x = float(d.site_xpos[ids.soles[stance]][0])
        for f in (0, 1):
            planned_down = f == stance or phase >= strike_phase
            if planned_down and not foot_span[f]:  # a new touchdown-to-lift-off span
                foot_x0[f], foot_travel[f] = None, np.zeros(3)
            foot_span[f] = planned_down
            if planned_down and foot_contact[f]:
                c = math.cos(feet_pitch[f])
                x = float(d.site_xpos[ids.soles[f]][0]) + np.array([-la * c, 0.0, lb * c])
                if foot_x0[f] is None:
                    foot_x0[f] = x
                foot_travel[f] = np.maximum(foot_travel[f], np.abs(x - foot_x0[f]))
                slip[step] = max(slip[step], float(foot_travel[f].min()))
        if phase < strike_phase:
            rock[step] = max(rock[step], abs(foot_pitch - ground.foot_pitch_rad))
        tracking[k] = q_meas - q_plan_k
        series["torso_pitch_rad"][k] = torso_pitch
        series["hip_height_m"][k] = hip_z

        if abs(torso_pitch) > config.max_torso_pitch_rad:
            fell, fall_reason = True, f"torso pitch {math.degrees(torso_pitch):.0f} deg"
        elif hip_z < config.min_hip_height_fraction * leg_length:
            fell, fall_reason = True, f"hip height {hip_z * 100:.1f} cm"
        elif other_contact is not None:
            fell, fall_reason = True, f"{other_contact} touched the ground"
        if fell:
            fall_time = float(t)
            break

        if frame_callback is not None and k % frame_every == 0:
            frame_callback(mujoco, m, d)

        # Servo targets for this tick (zero-order hold over the servo period).
        target = q_plan_k.copy()
        xi_err = 0.0
        if balance is not None or clock is not None:
            mujoco.mj_subtreeVel(m, d)
            xi_err = (float(d.subtree_com[_ROBOT][0]) - sole_x - row[8]) + (
                float(d.subtree_linvel[_ROBOT][0]) - row[9]
            ) / omega
        if balance is not None:
            dq_meas = _to_legs(_SIGN * np.asarray(d.qvel[_NB:]), step)
            target = balance.targets(
                q_plan_k,
                step,
                phase,
                xi_err_m=xi_err,
                pitch_err_rad=torso_pitch - row[6],
                # The torso's pitch rate: the base's plus the chain's up to it.
                pitch_rate_err_rad_s=float(d.qvel[2] + np.sum(d.qvel[_NB : _NB + 3])) - row[7],
                ankle_q_rad=float(q_meas[0]),
                ankle_dq_rad_s=float(dq_meas[0]),
                fz_n=fz_last,
                fx_n=fx_last,
            )
        d.ctrl[:] = _SIGN * _to_legs(target, step)
        fz_sum, moment, fx_tick, fz_swing = 0.0, 0.0, 0.0, 0.0
        fz_feet_tick = [0.0, 0.0]
        for _ in range(per_tick):
            t_now = float(d.time)
            if push_force != 0.0 and push_t0 <= t_now < push_t1:
                d.xfrc_applied[ids.torso, 0] = push_force
            else:
                d.xfrc_applied[ids.torso, 0] = 0.0
            mujoco.mj_step(m, d)
            force = np.abs(d.actuator_force)
            peak = float(force.max())
            peak_torque = max(peak_torque, peak)
            saturated_steps += int(peak >= limit * (1.0 - 1e-9))
            physics_steps += 1
            fz, mom, other, fx, fz_feet = _ground_contacts(mujoco, m, d, ids, contact_force)
            fx_tick += fx
            fz_swing += fz_feet[1 - stance]
            fz_feet_tick[0] += fz_feet[0]
            fz_feet_tick[1] += fz_feet[1]
            fz_sum += fz
            moment += mom
            other_contact = other_contact or other
        # The tick's CoP: force-weighted over its physics steps (a force plate
        # read at the servo rate), from the stance sole point at the tick start.
        series["normal_force_n"][k] = fz_last = fz_sum / per_tick
        fx_last = fx_tick / per_tick  # the horizontal ground force, for the next tick
        foot_contact = [f > 0.0 for f in fz_feet_tick]  # on the ground within the tick
        if fz_sum > 1e-6:
            series["cop_x_m"][k] = moment / fz_sum - sole_x
        if clock is not None:
            clock.advance(dt_tick, xi_err, fz_swing / per_tick)

    end_time = fall_time if fell else float(ticks_run * dt_tick)
    if not fell:
        mujoco.mj_forward(m, d)
    hip_x_end = float(d.xpos[ids.torso][0])
    steps_done = int(math.floor(end_time / period + 1e-9))
    if clock is not None:  # the walk's length in the gait's steps; the ticks run
        steps_done = clock.step_phase()[0]
        series = {name: v[:ticks_run] for name, v in series.items()}
        tracking, phases, t_ticks = tracking[:ticks_run], phases[:ticks_run], t_ticks[:ticks_run]
    done = np.isfinite(tracking[:, 0])
    planned_distance = config.num_steps * step_length
    distance = hip_x_end - hip_x0
    cop_err = series["cop_x_m"] - series["zmp_x_m"]
    cop_ok = np.isfinite(cop_err)
    pitch_err = series["torso_pitch_rad"] - series["torso_pitch_planned_rad"]
    single = cop_ok & (phases < strike_phase)
    foot_slip = float(slip[: max(steps_done, 1)].max())
    ratio = distance / planned_distance
    shortfalls = walk_shortfalls(fall_reason if fell else None, ratio, foot_slip)
    # The steady state: the walk's second half (steps N // 2 .. N - 1), unless it fell.
    half = config.num_steps // 2
    steady_ratio = steady_speed = None
    if not fell and np.isfinite(step_start_x[half]):
        steady_ratio = (hip_x_end - step_start_x[half]) / ((config.num_steps - half) * step_length)
        steady_speed = (hip_x_end - step_start_x[half]) / (end_time - step_start_t[half])
    metrics = {
        "fell": bool(fell),
        "fall_reason": fall_reason,
        "fall_time_s": fall_time,
        "steps_completed": steps_done if fell else config.num_steps,
        "walked": not shortfalls,
        "walk_shortfalls": shortfalls,
        "ground": ground.as_dict(),
        "distance_m": distance,
        "planned_distance_m": planned_distance,
        "distance_ratio": distance / planned_distance,
        "second_half_from_step": half,
        "second_half_distance_ratio": steady_ratio,
        "second_half_speed_m_s": steady_speed,
        "planned_speed_m_s": step_length / period,
        "tracking_rms_deg": float(np.degrees(np.sqrt(np.mean(tracking[done] ** 2)))),
        "tracking_max_deg": float(np.degrees(np.max(np.abs(tracking[done])))),
        "peak_torque_nm": peak_torque,
        "torque_limit_nm": limit,
        "saturated_fraction": saturated_steps / max(physics_steps, 1),
        "foot_slip_max_m": foot_slip,
        "stance_foot_rock_max_deg": float(np.degrees(rock[: max(steps_done, 1)].max())),
        "torso_pitch_error_max_deg": float(np.degrees(np.nanmax(np.abs(pitch_err)))),
        "cop_vs_zmp_rms_m": float(np.sqrt(np.mean(cop_err[cop_ok] ** 2))) if cop_ok.any() else None,
        "cop_vs_zmp_max_m": float(np.max(np.abs(cop_err[cop_ok]))) if cop_ok.any() else None,
        "cop_vs_zmp_single_support_rms_m": (
            float(np.sqrt(np.mean(cop_err[single] ** 2))) if single.any() else None
        ),
    }
    return {"metrics": to_strict_json(metrics), "series": series}


def walk_shortfalls(
    fall_reason: str | None, distance_ratio: float, foot_slip_max_m: float
) -> list[str]:
    """Why a replay did not walk, one phrase a reason (empty: it walked).

    Walking (issue 29) is no fall (``fall_reason`` None), at least
    ``WALK_MIN_DISTANCE_RATIO`` of the planned distance and no stance foot
    sliding more than ``WALK_MAX_FOOT_SLIP_M`` while on the ground.
    """
    out = []
    if fall_reason is not None:
        out.append(f"fell ({fall_reason})")
    if not distance_ratio >= WALK_MIN_DISTANCE_RATIO:  # NaN is short too
        out.append(f"distance {distance_ratio:.2f} of planned (< {WALK_MIN_DISTANCE_RATIO:g})")
    if not foot_slip_max_m <= WALK_MAX_FOOT_SLIP_M:
        out.append(
            f"foot slip {foot_slip_max_m * 100:.1f} cm (> {WALK_MAX_FOOT_SLIP_M * 100:g} cm)"
        )
    return out


# N s, increasing: 0.1 steps to 1 N s (the 0.8 N s is a rung), then 0.2 steps.
DEFAULT_PUSHES_NS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0)


def largest_push(
    model: BipedModel,
    gait: GaitSpec,
    key_poses: Any,
    config: ReplayConfig,
    direction: float,
    impulses_ns: Sequence[float] = DEFAULT_PUSHES_NS,
    step_callback: Any = None,
) -> dict[str, Any]:
    """Largest impulse of the increasing ladder survived before the first fall.

    ``direction`` +1 pushes forward, -1 backward.  Returns ``largest_survived_ns``
    (0 if the first rung fells it), ``first_fall_ns`` (None if none did) and
    the rungs tried.  ``step_callback``: ``simulate``'s, for every walk.
    """
    survived, first_fall, tried = 0.0, None, []
    for impulse in impulses_ns:
        cfg = dataclasses.replace(config, push_impulse_ns=direction * float(impulse))
        fell = simulate(model, gait, key_poses, cfg, step_callback=step_callback)["metrics"]["fell"]
        tried.append({"impulse_ns": float(impulse), "fell": fell})
        if fell:
            first_fall = float(impulse)
            break
        survived = float(impulse)
    return {"largest_survived_ns": survived, "first_fall_ns": first_fall, "tried": tried}


# largest_push's arguments without the direction: robustness runs the ladder both ways.
def robustness(
    model: BipedModel,
    gait: GaitSpec,
    key_poses: Any,
    config: ReplayConfig,
    impulses_ns: Sequence[float] = DEFAULT_PUSHES_NS,
    step_callback: Any = None,
) -> dict[str, Any]:
    """The replay with the torso 20 % heavier, friction 0.4, from rest, and pushes.

    ``step_callback``: ``simulate``'s, passed to every walk (a progress count of
    steps walked; the push ladders stop at the first fall, so the total is not
    known ahead).
    """

    def variant(**changes: Any) -> dict[str, Any]:
        cfg = dataclasses.replace(config, **changes)
        mt = simulate(model, gait, key_poses, cfg, step_callback=step_callback)["metrics"]
        keys = ("walked", "fell", "fall_reason", "walk_shortfalls", "steps_completed", "distance_m")
        return {k: mt[k] for k in keys}

    def ladder(direction: float) -> dict[str, Any]:
        return largest_push(model, gait, key_poses, config, direction, impulses_ns, step_callback)

    return {
        "torso_mass_x1.2": variant(torso_mass_scale=1.2 * config.torso_mass_scale),
        "friction_0.4": variant(friction=0.4),
        "start_from_rest": variant(start_from_rest=True),
        "push_forward": ladder(+1.0),
        "push_backward": ladder(-1.0),
        "push": {
            "step": config.push_step,
            "phase": config.push_phase,
            "duration_s": config.push_duration_s,
            "body": BODY_NAMES[3],
        },
    }
