"""Walking in MuJoCo (biped.simulate, edaq_jax.replay, walking_mjcf): physics checks, replays.

The two gaits of tests/fixtures/replay_gaits.json come from real runs (the
command is stored with them): one feasible at the 20 samples of a step (UMDA
1024 x 200 then 200 refinement steps, seed 0), one the paper preset's
infeasible best gait (seed 0).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import mujoco  # a main dependency: the physics tests never skip
import numpy as np
import pytest

from edaq_jax import replay, run
from edaq_jax.biped import planned
from edaq_jax.biped import simulate as sim
from edaq_jax.biped.gait import GaitSpec, joint_trajectory
from edaq_jax.biped.ground import Ground
from edaq_jax.biped.mjcf import SERVO_NAMES, walking_mjcf
from edaq_jax.biped.model import JOINT_NAMES, BipedModel
from edaq_jax.cli import replay_tool
from edaq_jax.io import export
from edaq_jax.io.results import _fields

FIXTURES = json.loads((Path(__file__).parent / "fixtures" / "replay_gaits.json").read_text())
WALKS = np.asarray(FIXTURES["walks"]["key_poses_rad"])
FALLS = np.asarray(FIXTURES["falls"]["key_poses_rad"])
MODEL = BipedModel.paper()
GAIT = GaitSpec.paper()

# Spline derivatives: both sides are the same cubic in float64; 1e-9 rad (and
# per s, per s^2) is round-off on values O(1-100).
_SPLINE_ATOL = 1e-9
# Central differences of step h = 1e-5 s on a cubic: truncation h^2 q''' / 6
# with q''' O(1e3) rad/s^3 -> 1e-8; round-off 1e-16 / h -> 1e-11.  So 1e-6.
_FD_ATOL = 1e-6
# Standing still: after 1 s the servo and contact transients have died out
# (time constants ~10 ms); the residual is the soft contact's creep.  0.5 %
# of the weight and 1 mm of CoP leave room for that and nothing more.
_WEIGHT_RTOL = 5e-3
_COP_ATOL = 1e-3  # m


def _result_dir(tmp_path: Path, key_poses: np.ndarray, name: str = "run") -> Path:
    """A run folder holding the result.json fields that replay reads."""
    out = tmp_path / name
    out.mkdir()
    export.write_json_atomic(
        out / "result.json",
        {
            "model": _fields(MODEL),
            "gait": _fields(GAIT),
            "best_key_poses_rad": key_poses,
            "feasible": True,
            "seed": 0,
            "config": {"servo_hz": 100.0},
        },
    )
    return out


def test_fixture_gaits_are_what_they_say():
    assert FIXTURES["walks"]["feasible"] and not FIXTURES["falls"]["feasible"]
    assert WALKS.shape == FALLS.shape == (3, 6)


def test_spline_derivatives_match_joint_trajectory(x64):
    times = np.arange(GAIT.num_samples) * GAIT.period_s / GAIT.num_samples
    q, dq, ddq = planned.spline_derivatives(WALKS, GAIT, times)
    ref = [np.asarray(a) for a in joint_trajectory(np.asarray(WALKS, np.float64), GAIT)]
    for mine, theirs in zip((q, dq, ddq), ref, strict=True):
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=_SPLINE_ATOL)
    # dq and ddq are the derivatives of q (and dq) at arbitrary instants.
    t = np.linspace(0.013, 0.987, 37)
    h = 1e-5
    qp, dqp, _ = planned.spline_derivatives(WALKS, GAIT, t + h)
    qm, dqm, _ = planned.spline_derivatives(WALKS, GAIT, t - h)
    _, dq_t, ddq_t = planned.spline_derivatives(WALKS, GAIT, t)
    np.testing.assert_allclose((qp - qm) / (2 * h), dq_t, rtol=0, atol=_FD_ATOL)
    np.testing.assert_allclose((dqp - dqm) / (2 * h), ddq_t, rtol=0, atol=_FD_ATOL * 1e2)


def test_swing_foot_points_match_forward_kinematics(x64):
    import jax.numpy as jnp

    from edaq_jax.biped import dynamics

    q, _, _ = planned.spline_derivatives(WALKS, GAIT, np.linspace(0.0, 0.99, 12))
    mine = planned.swing_foot_points(MODEL, q)
    for k in range(q.shape[0]):
        fk = dynamics.forward_kinematics(MODEL, jnp.asarray(q[k] @ planned._THETA_FROM_Q.T))
        for name, ref in (("sole", fk.swing_sole), ("heel", fk.swing_heel), ("toe", fk.swing_toe)):
            np.testing.assert_allclose(mine[name][k], np.asarray(ref), rtol=0, atol=1e-12)


def test_gait_diagnostics_of_the_fixtures():
    walks = planned.gait_diagnostics(MODEL, GAIT, WALKS)
    falls = planned.gait_diagnostics(MODEL, GAIT, FALLS)
    # The walking gait lands nearly flat a few mm up; the falling one lands
    # on its heel with the toe 5 cm up, and its ZMP leaves the sole by 5 cm.
    assert abs(walks["strike_foot_angle_deg"]) < 5.0 < abs(falls["strike_foot_angle_deg"])
    assert walks["single_support_zmp_margin_min_m"] > 0.0 > falls["single_support_zmp_margin_min_m"]
    assert walks["double_support_front_foot_lowest_m"] < 0.0  # the foothold box lets it sink
    with pytest.raises(ValueError, match="points_per_step"):
        planned.gait_diagnostics(MODEL, GAIT, WALKS, points_per_step=3)


def test_walking_mjcf_masses_servos_and_bad_input():
    m = mujoco.MjModel.from_xml_string(walking_mjcf(MODEL))
    assert (m.nq, m.nv, m.nu) == (9, 9, 6)
    np.testing.assert_allclose(mujoco.mj_getTotalmass(m), MODEL.total_mass_kg, rtol=1e-14)
    for j, (servo, joint) in enumerate(zip(SERVO_NAMES, JOINT_NAMES, strict=True)):
        a = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, servo)
        jid = m.actuator_trnid[a, 0]
        assert jid == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
        assert m.jnt_dofadr[jid] == 3 + j  # after the base's slide x, slide z, pitch
        np.testing.assert_allclose(
            m.actuator_forcerange[a], [-MODEL.torque_limit_nm, MODEL.torque_limit_nm]
        )
        assert m.actuator_gainprm[a, 0] == 30.0  # kp, N m/rad
    ground = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    assert m.geom_friction[ground, 0] == MODEL.friction_coefficient
    heavy = dataclasses.replace(MODEL, torso_mass_kg=1.2 * MODEL.torso_mass_kg)
    mh = mujoco.MjModel.from_xml_string(walking_mjcf(heavy, friction=0.4))
    np.testing.assert_allclose(mujoco.mj_getTotalmass(mh) - MODEL.total_mass_kg, 0.2, rtol=1e-12)
    assert mh.geom_friction[ground, 0] == 0.4
    for kwargs, field in [
        (dict(kp_nm_rad=0.0), "kp_nm_rad"),
        (dict(kv_nm_s_rad=-1.0), "kv_nm_s_rad"),
        (dict(friction=float("nan")), "friction"),
        (dict(timestep_s=0.0), "timestep_s"),
    ]:
        with pytest.raises(ValueError, match=field):
            walking_mjcf(MODEL, **kwargs)


def test_standing_robot_carries_its_weight_at_its_centre_of_mass():
    """Straight legs, feet side by side, servos holding 0: the ground carries
    m g, at the centre of mass (the contact read-out the replay uses)."""
    m = mujoco.MjModel.from_xml_string(walking_mjcf(MODEL))
    d = mujoco.MjData(m)
    d.ctrl[:] = 0.0
    for _ in range(1000):
        mujoco.mj_step(m, d)
    ids = sim._Ids(mujoco, m)
    fz, moment, other, fx, _ = sim._ground_contacts(mujoco, m, d, ids, np.zeros(6))
    assert other is None
    assert abs(fx) < _WEIGHT_RTOL * MODEL.total_mass_kg * MODEL.gravity_m_s2  # standing: no push
    weight = MODEL.total_mass_kg * MODEL.gravity_m_s2
    np.testing.assert_allclose(fz, weight, rtol=_WEIGHT_RTOL)
    com_x = d.subtree_com[1][0]  # body 1 is the base: its subtree is the robot
    np.testing.assert_allclose(moment / fz, com_x, rtol=0, atol=_COP_ATOL)


# The ground options (ReplayConfig.ground, docs/walking.md "Longer walks and harder
# ground").  Ray casts against the MJCF's geoms: exact geometry, so 1e-9 m is
# float round-off on the XML's 17-digit numbers.
_GROUND_ATOL_M = 1e-9
_STANDING = np.zeros((3, 6))  # straight legs, feet side by side: a robot standing still


def _ground_height(m, d, x: float) -> float:
    """z of the first geom a ray straight down at x meets (the ground under x),
    at y = 0.5 m, beside the robot (its feet are 2 cm wide; the ground 2 m)."""
    geom = np.zeros((1, 1), np.int32)
    top = 1.0
    dist = mujoco.mj_ray(
        m, d, np.array([x, 0.5, top]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geom
    )
    assert dist >= 0.0, f"no ground under x = {x}"
    return top - dist


@pytest.mark.parametrize("slope_deg", [2.0, -2.0, 10.0])
def test_slope_ground_is_the_tilted_plane(slope_deg: float):
    ground = Ground.from_text(f"slope:{slope_deg:g}")
    m = mujoco.MjModel.from_xml_string(walking_mjcf(MODEL, ground=ground))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    a = np.radians(slope_deg)
    for x in (-0.4, -0.05, 0.0, 0.1, 0.75, 3.0):
        np.testing.assert_allclose(_ground_height(m, d, x), x * np.tan(a), atol=_GROUND_ATOL_M)
        np.testing.assert_allclose(ground.height_at(x), x * np.tan(a), atol=_GROUND_ATOL_M)
    # The plane's normal leans back uphill: (-sin a, 0, cos a).
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    normal = d.geom_xmat[g].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(normal, [-np.sin(a), 0.0, np.cos(a)], atol=1e-12)
    # A foot flat on it: the base's pitch turns the sole onto the plane.
    d.qpos[2] = ground.foot_pitch_rad
    mujoco.mj_forward(m, d)
    foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "stance_foot")
    np.testing.assert_allclose(
        d.xmat[foot].reshape(3, 3)[:, 0], [np.cos(a), 0, np.sin(a)], atol=1e-12
    )


@pytest.mark.parametrize("height_m", [0.01, -0.01])
def test_steps_ground_has_a_riser_half_way_between_footholds(height_m: float):
    tread = float(GAIT.step_length_m)
    ground = Ground.from_text(f"steps:{height_m:g}", tread_m=tread, num_treads=4)
    m = mujoco.MjModel.from_xml_string(walking_mjcf(MODEL, ground=ground))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    edge = 1e-4  # m either side of a riser
    for i in range(5):  # the planned footholds i x step, and either side of the risers
        for x, level in (
            (i * tread, i),
            ((i + 0.5) * tread - edge, i),
            ((i + 0.5) * tread + edge, min(i + 1, 4)),
        ):
            np.testing.assert_allclose(
                _ground_height(m, d, x), level * height_m, atol=_GROUND_ATOL_M
            )
            np.testing.assert_allclose(ground.height_at(x), level * height_m, atol=_GROUND_ATOL_M)
    # Behind the start and beyond the last tread: flat, at the first and last levels.
    for x, level in ((-2.0, 0), (-0.3, 0), (6.0, 4), (20.0, 4)):
        np.testing.assert_allclose(_ground_height(m, d, x), level * height_m, atol=_GROUND_ATOL_M)
    # The replay's staircase: a tread a step, for the walk and 5 steps more.
    assert sim.ground_of(sim.ReplayConfig(num_steps=3, ground="steps:0.01"), GAIT) == Ground(
        "steps", step_height_m=0.01, tread_m=tread, num_treads=8
    )


# A standing robot on a slope: the soft contact's creep in 2 s, 1 mm at most.
_CREEP_M = 1e-3
# The frictionless slide against its closed form: MuJoCo's soft contact and its
# 0.5 ms step against the exact 0.66 m; measured 0.03 %.
_SLIDE_RTOL = 2e-3


def test_a_robot_standing_on_a_slope_holds_with_friction_and_slides_without():
    """Servos holding straight legs on a 2 deg slope: friction 0.6 (> tan 2 deg)
    holds it; friction 0.001 lets it slide downhill as a block slides,
    x(t) = -g (sin a - mu cos a) cos a t^2 / 2, and the slip measure reads the slide."""
    a = np.radians(2.0)
    cfg = sim.ReplayConfig(num_steps=2, ground="slope:2", **sim.OPEN_LOOP)
    held = sim.simulate(MODEL, GAIT, _STANDING, cfg)
    mt = held["metrics"]
    assert not mt["fell"] and mt["ground"] == {"kind": "slope", "slope_deg": 2.0}
    assert abs(mt["distance_m"]) < _CREEP_M and mt["foot_slip_max_m"] < _CREEP_M
    # It stands tilted with its feet, flat on the slope: torso pitch -2 deg, no rock.
    np.testing.assert_allclose(held["series"]["torso_pitch_rad"][0], -a, atol=1e-12)
    assert mt["stance_foot_rock_max_deg"] < 0.1
    # Standing still is not walking.
    assert not mt["walked"] and mt["walk_shortfalls"][0].startswith("distance ")
    mu, g, t_end = 0.001, float(MODEL.gravity_m_s2), 2.0 * float(GAIT.period_s)
    accel = g * (np.sin(a) - mu * np.cos(a)) * np.cos(a)
    for sign in (+1.0, -1.0):  # uphill to +x: it slides back; downhill: forward
        slid = sim.simulate(
            MODEL,
            GAIT,
            _STANDING,
            dataclasses.replace(cfg, ground=f"slope:{2 * sign:g}", friction=mu),
        )["metrics"]
        assert not slid["fell"]
        np.testing.assert_allclose(
            slid["distance_m"], -sign * accel * t_end**2 / 2, rtol=_SLIDE_RTOL
        )
        # The slip of foot B's contact span: from its planned heel strike in step 0
        # to the last servo tick's start, where the replay reads the feet last.
        t_strike = GAIT.strike_sample / GAIT.num_samples * float(GAIT.period_s)
        t_last = t_end - 1.0 / cfg.servo_hz
        slip = accel * (t_last**2 - t_strike**2) / 2
        np.testing.assert_allclose(slid["foot_slip_max_m"], slip, rtol=_SLIDE_RTOL)
        assert not slid["walked"] and any("foot slip" in r for r in slid["walk_shortfalls"])


def test_walked_means_no_fall_the_distance_and_no_slip():
    """issue 29: walking is no fall, >= 80 % of the planned distance and no
    stance foot sliding over 2 cm; each shortfall is named."""
    assert sim.WALK_MIN_DISTANCE_RATIO == 0.8 and sim.WALK_MAX_FOOT_SLIP_M == 0.02
    assert sim.walk_shortfalls(None, 0.8, 0.02) == []
    assert sim.walk_shortfalls(None, 0.79, 0.0) == ["distance 0.79 of planned (< 0.8)"]
    assert sim.walk_shortfalls(None, 1.0, 0.021) == ["foot slip 2.1 cm (> 2 cm)"]
    assert sim.walk_shortfalls(None, float("nan"), 0.0) == ["distance nan of planned (< 0.8)"]
    assert sim.walk_shortfalls("torso pitch 50 deg", 0.3, 0.05) == [
        "fell (torso pitch 50 deg)",
        "distance 0.30 of planned (< 0.8)",
        "foot slip 5.0 cm (> 2 cm)",
    ]
    # A robot that stays up but stands still (0 of the planned distance) does not walk.
    mt = sim.simulate(MODEL, GAIT, _STANDING, sim.ReplayConfig(num_steps=1))["metrics"]
    assert not mt["fell"] and mt["steps_completed"] == 1
    assert abs(mt["distance_ratio"]) < 0.01 and mt["foot_slip_max_m"] < _CREEP_M
    (why,) = mt["walk_shortfalls"]
    assert not mt["walked"] and why.startswith("distance ") and why.endswith(" (< 0.8)")
    report = {**mt, "config": {"num_steps": 1, "ground": "flat"}}
    assert replay_tool.summary_line(report).startswith(
        f"stayed up 1 steps but did not walk ({why}): "
    )


def test_the_gait_on_harder_ground_is_another_walk():
    """The ground is wired into the walk: each option changes it, and a staircase
    whose risers are 0 is the flat walk."""
    base = sim.ReplayConfig(num_steps=2, **sim.OPEN_LOOP)
    ref = sim.simulate(MODEL, GAIT, WALKS, base)
    for ground in ("slope:2", "slope:-2", "steps:0.01", "steps:-0.01"):
        out = sim.simulate(MODEL, GAIT, WALKS, dataclasses.replace(base, ground=ground))
        a, b = out["series"]["torso_pitch_rad"], ref["series"]["torso_pitch_rad"]
        assert a.shape != b.shape or not np.array_equal(a, b, equal_nan=True), ground
    zero = sim.simulate(MODEL, GAIT, WALKS, dataclasses.replace(base, ground="steps:0"))
    assert zero["metrics"]["distance_m"] == pytest.approx(ref["metrics"]["distance_m"], abs=1e-3)


# The replay's default (the balance controller, docs/walking.md) and open loop.
_REPLAYS = {"default": {}, "open_loop": sim.OPEN_LOOP}
# Every term of the controller on, harder than the default: it must still not
# rescue the infeasible gait, and it must be deterministic.
_EVERY_TERM = dict(
    pitch_feedback=1.0,
    pitch_rate_feedback=0.03,
    ankle_cop_margin_m=0.005,
    foot_placement_gain=1.0,
    foot_placement_deadband_m=0.02,
)


@pytest.mark.parametrize("replay", sorted(_REPLAYS))
def test_feasible_gait_stays_up_ten_steps(replay: str):
    out = sim.simulate(MODEL, GAIT, WALKS, sim.ReplayConfig(**_REPLAYS[replay]))
    mt = out["metrics"]
    assert not mt["fell"], mt["fall_reason"]
    assert mt["steps_completed"] == 10
    # It advances: at least half the planned 1.5 m (docs/walking.md has
    # the distances of the default's 30-seed evaluation).
    assert mt["distance_ratio"] > 0.5
    # Walking is more than staying up: this gait (not dense feasible) slides a
    # stance foot 3.2 cm open loop and 6.7 cm in a stumble at step 6 with the
    # controller, so it stays up without walking (docs/walking.md).
    assert mt["walked"] == (
        mt["distance_ratio"] >= sim.WALK_MIN_DISTANCE_RATIO
        and mt["foot_slip_max_m"] <= sim.WALK_MAX_FOOT_SLIP_M
    )
    assert mt["walked"] == (mt["walk_shortfalls"] == [])
    assert 0.0 < mt["second_half_distance_ratio"] < 1.5
    assert 0.0 < mt["second_half_speed_m_s"] < 1.5 * mt["planned_speed_m_s"]
    assert mt["peak_torque_nm"] <= MODEL.torque_limit_nm * (1 + 1e-9)
    assert 0.0 < mt["tracking_rms_deg"] < 5.0
    s = out["series"]
    # 1000 ticks on the wall clock; the default's gait clock takes as many as
    # its 10 steps of gait time took (rate clamped to [1/1.5, 1.5]).
    n = len(s["t_s"])
    assert s["cop_x_m"].shape == (n,) and 1000 / 1.5 <= n <= 1000 * 1.5 + 1
    assert n == 1000 or _REPLAYS[replay].get("retime_gain", sim.ReplayConfig().retime_gain) > 0
    assert np.all(np.isfinite(s["torso_pitch_rad"]))


@pytest.mark.parametrize("replay", [*sorted(_REPLAYS), "every_term"])
def test_infeasible_gait_falls_within_three_steps(replay: str):
    """The controller steadies a feasible gait; it does not make garbage walk."""
    fields = _EVERY_TERM if replay == "every_term" else _REPLAYS[replay]
    mt = sim.simulate(MODEL, GAIT, FALLS, sim.ReplayConfig(num_steps=3, **fields))["metrics"]
    assert mt["fell"] and not mt["walked"]
    assert mt["steps_completed"] < 3
    assert mt["fall_reason"]


@pytest.mark.parametrize("fields", [{}, _EVERY_TERM], ids=["default", "every_term"])
def test_replay_is_deterministic(fields: dict):
    cfg = sim.ReplayConfig(num_steps=2, **fields)
    a = sim.simulate(MODEL, GAIT, WALKS, cfg)
    b = sim.simulate(MODEL, GAIT, WALKS, cfg)
    assert a["metrics"] == b["metrics"]
    for name, values in a["series"].items():
        np.testing.assert_array_equal(values, b["series"][name], err_msg=name)


def test_the_controller_acts_and_open_loop_is_the_plain_spline():
    """Each term changes the walk (a term wired to nothing would not); with all
    of them off the replay is the spline alone, whatever the other fields say."""
    base = sim.ReplayConfig(num_steps=2, **sim.OPEN_LOOP)
    ref = sim.simulate(MODEL, GAIT, WALKS, base)["series"]["torso_pitch_rad"]
    for field, value in [
        ("pitch_feedback", 0.5),
        ("pitch_rate_feedback", 0.03),
        ("ankle_cop_margin_m", 0.01),
        ("foot_placement_gain", 1.0),
    ]:
        changes = {field: value}
        if field == "foot_placement_gain":
            changes["foot_placement_deadband_m"] = 0.0
        cfg = dataclasses.replace(base, **changes)
        pitch = sim.simulate(MODEL, GAIT, WALKS, cfg)["series"]["torso_pitch_rad"]
        assert not np.array_equal(pitch, ref), field
    other = dataclasses.replace(base, foot_placement_deadband_m=0.0, foot_placement_max_m=0.2)
    same = sim.simulate(MODEL, GAIT, WALKS, other)["series"]["torso_pitch_rad"]
    np.testing.assert_array_equal(same, ref)


# The re-timing options (docs/walking.md, "Re-timing the step"), each on its own
# over the default controller, harder than the tuned candidates.
_RETIMING = {
    "retime_gain": dict(retime_gain=10.0, retime_deadband_m=0.0),
    "touchdown_reset": dict(touchdown_reset=True),
    "ankle_toe_margin_m": dict(ankle_toe_margin_m=-0.03),
}


def test_each_retiming_option_changes_a_pushed_walk():
    """A forward push in step 1: each option alters the walk (an option wired
    to nothing would not); off, the replay is the default controller's."""
    base = sim.ReplayConfig(
        num_steps=3, push_step=1, push_impulse_ns=0.6, retime_gain=0.0, ankle_toe_margin_m=None
    )
    ref = sim.simulate(MODEL, GAIT, WALKS, base)
    for name, fields in _RETIMING.items():
        out = sim.simulate(MODEL, GAIT, WALKS, dataclasses.replace(base, **fields))
        a, b = out["series"]["torso_pitch_rad"], ref["series"]["torso_pitch_rad"]
        assert a.shape != b.shape or not np.array_equal(a, b, equal_nan=True), name
        assert set(out["series"]) == set(ref["series"])
        assert all(len(v) == len(out["series"]["t_s"]) for v in out["series"].values())
    off = dataclasses.replace(
        base, retime_deadband_m=0.0, retime_max_rate=2.0, retime_forward_only=True
    )
    same = sim.simulate(MODEL, GAIT, WALKS, off)["series"]["torso_pitch_rad"]
    np.testing.assert_array_equal(same, ref["series"]["torso_pitch_rad"])


@pytest.mark.parametrize("name", sorted(_RETIMING))
def test_retiming_does_not_rescue_the_infeasible_gait_and_is_deterministic(name: str):
    cfg = sim.ReplayConfig(num_steps=3, **_RETIMING[name])
    mt = sim.simulate(MODEL, GAIT, FALLS, cfg)["metrics"]
    assert mt["fell"] and not mt["walked"] and mt["steps_completed"] < 3
    cfg = dataclasses.replace(cfg, num_steps=2)
    a = sim.simulate(MODEL, GAIT, WALKS, cfg)
    b = sim.simulate(MODEL, GAIT, WALKS, cfg)
    assert a["metrics"] == b["metrics"]
    for key, values in a["series"].items():
        np.testing.assert_array_equal(values, b["series"][key], err_msg=key)


def test_an_idle_gait_clock_plays_the_spline_as_the_wall_clock():
    """A clock that never fires (a 10 m deadband) plays the plan the wall clock
    plays: the gait time summed tick by tick lands a rounding error before a
    step's first tick, and the last step's row there (labelled for the other
    stance leg) swapped the legs' targets for a tick (tuning seed 100's walk
    then differed from the wall clock's by 0.24 rad of torso pitch)."""
    base = sim.ReplayConfig(num_steps=4, retime_gain=0.0)
    ref = sim.simulate(MODEL, GAIT, WALKS, base)["series"]
    idle = dataclasses.replace(base, retime_gain=1.0, retime_deadband_m=10.0)
    out = sim.simulate(MODEL, GAIT, WALKS, idle)["series"]
    assert len(out["t_s"]) == len(ref["t_s"])
    np.testing.assert_allclose(
        out["torso_pitch_planned_rad"], ref["torso_pitch_planned_rad"], rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(out["torso_pitch_rad"], ref["torso_pitch_rad"], rtol=0, atol=1e-6)


def test_a_slow_gait_clock_walks_all_its_steps():
    """A clock held back walks the planned steps in more time, not fewer steps."""
    cfg = sim.ReplayConfig(num_steps=2, retime_gain=20.0, retime_deadband_m=0.0)
    out = sim.simulate(MODEL, GAIT, WALKS, cfg)
    assert out["metrics"]["walked"] and out["metrics"]["steps_completed"] == 2
    # The clock lagged the wall clock (the servos trail the plan): 2.14 s, not 2.0.
    assert len(out["series"]["t_s"]) > 200
    assert np.all(np.isfinite(out["series"]["torso_pitch_planned_rad"]))
    # Forward only, the same clock never runs slower than the plan: at most the
    # nominal 200 ticks, and a different walk from the two-sided clock's.
    fwd = sim.simulate(MODEL, GAIT, WALKS, dataclasses.replace(cfg, retime_forward_only=True))
    assert fwd["metrics"]["steps_completed"] == 2
    assert len(fwd["series"]["t_s"]) <= 200
    assert len(fwd["series"]["t_s"]) != len(out["series"]["t_s"])


def test_a_hard_push_fells_it_and_robustness_fields():
    cfg = sim.ReplayConfig(num_steps=3, push_step=1)
    # 3 N s on 2.2 kg: a 1.4 m/s kick, far beyond what the 1.5 s left can absorb.
    hard = sim.largest_push(MODEL, GAIT, WALKS, cfg, -1.0, impulses_ns=(3.0,))
    assert hard == {
        "largest_survived_ns": 0.0,
        "first_fall_ns": 3.0,
        "tried": [{"impulse_ns": 3.0, "fell": True}],
    }
    rob = sim.robustness(MODEL, GAIT, WALKS, cfg, impulses_ns=(0.1,))
    for name in ("torso_mass_x1.2", "friction_0.4", "start_from_rest"):
        assert set(rob[name]) == {
            "walked",
            "fell",
            "fall_reason",
            "walk_shortfalls",
            "steps_completed",
            "distance_m",
        }
        assert rob[name]["walked"] == (rob[name]["walk_shortfalls"] == [])
    assert rob["push_forward"]["tried"][0]["impulse_ns"] == 0.1


def test_replay_config_rejects_bad_values():
    for kwargs, field in [
        (dict(num_steps=0), "num_steps"),
        (dict(servo_hz=-1.0), "servo_hz"),
        (dict(servo_hz=300.0), "servo_hz"),  # 3.33 physics steps per servo period
        (dict(kv_nm_s_rad=-0.1), "kv_nm_s_rad"),
        (dict(min_hip_height_fraction=1.0), "min_hip_height_fraction"),
        (dict(push_phase=1.0), "push_phase"),
        (dict(pitch_rate_feedback=-0.1), "pitch_rate_feedback"),
        (dict(foot_placement_gain=float("nan")), "foot_placement_gain"),
        (dict(foot_placement_deadband_m=-0.01), "foot_placement_deadband_m"),
        (dict(foot_placement_max_m=0.0), "foot_placement_max_m"),
        (dict(ankle_cop_margin_m=-0.01), "ankle_cop_margin_m"),
        (dict(ankle_cop_margin_m=True), "ankle_cop_margin_m"),
        (dict(ankle_toe_margin_m=float("inf")), "ankle_toe_margin_m"),
        (dict(retime_gain=-1.0), "retime_gain"),
        (dict(retime_deadband_m=float("nan")), "retime_deadband_m"),
        (dict(retime_max_rate=0.5), "retime_max_rate"),
        (dict(touchdown_reset=1), "touchdown_reset"),
        (dict(retime_forward_only="yes"), "retime_forward_only"),
        (dict(ground="hill"), "ground = 'hill'"),
        (dict(ground="slope:21"), "ground = 'slope:21'"),
        (dict(ground="slope:nan"), "ground"),
        (dict(ground="steps:0.06"), "ground = 'steps:0.06'"),
        (dict(ground="flat:1"), "ground"),
        (dict(ground=2.0), "ground = 2.0"),
    ]:
        with pytest.raises(ValueError, match=field):
            sim.ReplayConfig(**kwargs)
    with pytest.raises(ValueError, match="key_poses"):
        sim.simulate(MODEL, GAIT, np.zeros((3, 5)))
    # A CoP margin as wide as the half sole leaves the CoP nowhere to go.
    with pytest.raises(ValueError, match="ankle_cop_margin_m = 0.05: must be below"):
        sim.simulate(MODEL, GAIT, WALKS, sim.ReplayConfig(num_steps=1, ankle_cop_margin_m=0.05))
    with pytest.raises(ValueError, match="ankle_toe_margin_m = 0.05: must be below"):
        sim.simulate(MODEL, GAIT, WALKS, sim.ReplayConfig(num_steps=1, ankle_toe_margin_m=0.05))


def _cli_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as info:
        replay.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


def test_cli_writes_outputs_and_refuses_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    out = _result_dir(tmp_path, WALKS)
    assert replay.main([str(out), "--steps", "2", "--no-robustness", "--no-render"]) == 0
    assert "replay: walked 2 steps" in capsys.readouterr().out
    report = json.loads((out / "replay.json").read_text())
    assert report["walked"] and report["config"]["num_steps"] == 2
    assert report["animation"] is None and "robustness" not in report
    assert report["config"]["ankle_cop_margin_m"] == sim.ReplayConfig().ankle_cop_margin_m
    assert (out / "replay.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["written_by"] == replay_tool.REPLAY_TOOL
    before = (out / "replay.json").read_bytes()
    # A replay this command wrote is kept: one line in the tools' form names the way on.
    assert _cli_error([str(out), "--steps", "2"], capsys).startswith(
        f"edaq_jax.replay: error: DIR: {str(out)!r} (replay.json there was written by "
        "edaq_jax.replay, not by the run's --replay); allowed: --overwrite to replace it"
    )
    assert "num_steps" in _cli_error([str(out), "--steps", "0", "--overwrite"], capsys)
    assert "kp_nm_rad" in _cli_error([str(out), "--kp", "-3", "--overwrite"], capsys)
    # The balance controller's flags: the one error form, field as its config key.
    prefix = "edaq_jax.replay: error: "
    assert _cli_error([str(out), "--ankle-toe-margin", "x", "--overwrite"], capsys).startswith(
        prefix + "ankle_toe_margin_m: 'x'; allowed: a number (m) or same"
    )
    assert "retime_max_rate" in _cli_error(
        [str(out), "--retime-max-rate", "0.5", "--overwrite"], capsys
    )
    assert _cli_error([str(out), "--ankle-cop-margin", "x", "--overwrite"], capsys).startswith(
        prefix + "ankle_cop_margin_m: 'x'; allowed: a number >= 0 (m) or off"
    )
    assert _cli_error([str(out), "--foot-placement-gain", "-1", "--overwrite"], capsys).startswith(
        prefix + "foot_placement_gain: -1.0; allowed: a finite number >= 0"
    )
    assert _cli_error([str(out), "--ankle-cop-margin", "0.2", "--overwrite"], capsys).startswith(
        prefix + "ankle_cop_margin_m: 0.2; allowed: below the sole's shorter half, 0.05 m"
    )
    assert _cli_error(
        [str(out), "--pitch-rate-feedback", "fast", "--overwrite"], capsys
    ).startswith(prefix + "pitch_rate_feedback: 'fast'; allowed: a number")
    ground_allowed = (
        "allowed: flat, slope:DEG (|DEG| <= 20, + uphill) or steps:HEIGHT_M "
        "(|HEIGHT_M| <= 0.05, + up)"
    )
    for bad in ("slope:45", "steps:x", "hill"):
        assert _cli_error([str(out), "--ground", bad, "--overwrite"], capsys).startswith(
            f"{prefix}ground: {bad!r}; {ground_allowed}"
        )
    assert (out / "replay.json").read_bytes() == before
    # --ground: recorded in replay.json (the text, and the ground it built).
    argv = [str(out), "--steps", "1", "--no-robustness", "--no-render", "--overwrite"]
    assert replay.main([*argv, "--ground", "steps:0.01"]) == 0
    assert " on steps:0.01" in capsys.readouterr().out
    report = json.loads((out / "replay.json").read_text())
    assert report["config"]["ground"] == "steps:0.01"
    assert report["ground"] == {
        "kind": "steps",
        "step_height_m": 0.01,
        "tread_m": GAIT.step_length_m,
        "num_treads": 6,
        "first_edge_x_m": GAIT.step_length_m / 2,
    }
    assert report["walk_criteria"] == {"min_distance_ratio": 0.8, "max_foot_slip_m": 0.02}
    # --open-loop: the controller off, whatever its other flags say.
    assert replay.main([*argv, "--open-loop", "--pitch-feedback", "2"]) == 0
    config = json.loads((out / "replay.json").read_text())["config"]
    assert {k: config[k] for k in sim.OPEN_LOOP} == sim.OPEN_LOOP
    assert replay.main([*argv, "--ankle-cop-margin", "off", "--pitch-rate-feedback", "0.02"]) == 0
    config = json.loads((out / "replay.json").read_text())["config"]
    assert config["ankle_cop_margin_m"] is None and config["pitch_rate_feedback"] == 0.02
    capsys.readouterr()
    assert "result.json" in _cli_error([str(tmp_path / "nothing")], capsys)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "result.json").write_text("{}")
    assert "result.json" in _cli_error([str(bad)], capsys)


def test_run_replay_flag(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.setattr(replay_tool, "DEFAULT_PUSHES_NS", (0.2,))  # one rung: a small test
    out = tmp_path / "out"
    argv = ["--preset", "paper", "--generations", "2", "--checkpoint-every", "2"]
    argv += ["--out", str(out), "--replay"]
    assert run.main(argv) == 0
    printed = capsys.readouterr()
    report = json.loads((out / "replay.json").read_text())
    assert report["config"]["num_steps"] == 10
    # The run's replay is the replay's default: the balance controller.
    default = sim.ReplayConfig()
    assert {k: report["config"][k] for k in sim.OPEN_LOOP} == {
        k: getattr(default, k) for k in sim.OPEN_LOOP
    }
    assert default.ankle_cop_margin_m is not None and default.pitch_feedback > 0
    # run --replay leaves the robustness replays to python -m edaq_jax.replay DIR.
    assert "robustness" not in report
    assert f"replay: {replay_tool.summary_line(report)}" in printed.out
    assert report["written_by"] == replay_tool.RUN_REPLAY
    assert "replaying 10 steps in MuJoCo ..." in printed.err
    # The replay of the folder the run just wrote works first time: it replaces the
    # run's quick replay without --overwrite, saying on stderr what it is doing.
    argv = [str(out), "--steps", "1", "--no-robustness", "--no-render"]
    assert replay.main(argv) == 0
    printed = capsys.readouterr()
    assert "replay: " in printed.out and "replaying 1 steps in MuJoCo ..." in printed.err
    report = json.loads((out / "replay.json").read_text())
    assert report["written_by"] == replay_tool.REPLAY_TOOL
    assert report["config"]["num_steps"] == 1
    # --quiet: nothing on stdout or stderr.
    assert replay.main([*argv, "--overwrite", "--quiet"]) == 0
    assert capsys.readouterr() == ("", "")


def test_cli_renders_a_gif_where_headless_rendering_works(tmp_path: Path):
    out = _result_dir(tmp_path, WALKS)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    cmd = [sys.executable, "-m", "edaq_jax.replay", str(out), "--steps", "1", "--no-robustness"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    report = json.loads((out / "replay.json").read_text())
    if report["animation"] != "replay.gif":
        pytest.skip(f"no headless rendering here: {report['animation']}")
    assert (out / "replay.gif").read_bytes()[:6] == b"GIF89a"


# experiments/walk_check.py -----------------------------------------------


def _load_walk_check():
    path = Path(__file__).resolve().parents[1] / "experiments" / "walk_check.py"
    spec = importlib.util.spec_from_file_location("walk_check", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gait_spread_counts_gaits_within_the_tolerance_as_one():
    """Chains of near gaits are one gait; the spread is the largest pair's distance;
    seeds without a gait are left out."""
    wc = _load_walk_check()
    base = np.zeros((3, 6))
    near = base + 0.6e-3  # within 1e-3 of base
    chained = base + 1.2e-3  # within 1e-3 of near only: one gait through the chain
    far = base + 0.5
    spread = wc.gait_spread([base, near, chained, far, None])
    assert spread == {"gait_spread_rad": pytest.approx(0.5), "distinct_gaits": 2}
    assert wc.gait_spread([base.tolist()]) == {"gait_spread_rad": None, "distinct_gaits": 1}
    assert wc.gait_spread([base, base + 2e-3])["distinct_gaits"] == 2


def test_walk_check_at_small_size(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    wc = _load_walk_check()
    small = {"preset": "paper", "generations": 2, "checkpoint_every": 2}
    check = wc.run_walk_check(2, tmp_path / "wc", small, num_steps=2, impulses_ns=(0.2,))
    rows, summary = check["rows"], check["summary"]
    assert [r["seed"] for r in rows] == [0, 1]
    for r in rows:
        assert (tmp_path / "wc" / f"seed_{r['seed']}" / "replay.json").exists()
        assert r["run_time_s"] > 0 and r["push_both_ns"] in (0.0, 0.2)
    assert summary["num_seeds"] == 2
    assert summary["walked_share"] == sum(r["walked"] for r in rows) / 2
    assert summary["stayed_up_share"] == sum(r["stayed_up"] for r in rows) / 2
    for r in rows:  # walked: no fall, the distance and no slip (replay.json's own)
        rep = json.loads((tmp_path / "wc" / f"seed_{r['seed']}" / "replay.json").read_text())
        assert r["walked"] == rep["walked"] == (rep["walk_shortfalls"] == [])
        assert (
            r["stayed_up"] == (not rep["fell"]) and r["foot_slip_max_m"] == rep["foot_slip_max_m"]
        )
    assert summary["feasible_share"] == sum(r["feasible"] for r in rows) / 2
    a, b = (np.asarray(r["key_poses_rad"]) for r in rows)  # the runs' final gaits
    assert summary["gait_spread_rad"] == pytest.approx(float(np.max(np.abs(a - b))))
    assert summary["distinct_gaits"] == (1 if summary["gait_spread_rad"] <= 1e-3 else 2)
    stored = json.loads((tmp_path / "wc" / "walk_check.json").read_text())
    assert stored["summary"] == summary
    # A second call reuses the runs (no run time) and refuses other settings.
    again = wc.run_walk_check(1, tmp_path / "wc", small, num_steps=2, with_robustness=False)
    assert again["rows"][0]["run_time_s"] is None
    assert again["rows"][0]["walked"] == rows[0]["walked"]
    with pytest.raises(ValueError, match="generations"):
        wc.run_walk_check(1, tmp_path / "wc", {**small, "generations": 3}, num_steps=2)
    table = wc.markdown_table(check, "python experiments/walk_check.py --seeds 2")
    label = wc.balance_label(check["balance"])
    assert (
        f"| walks 2 steps in MuJoCo ({label}; no fall, >= 80% of the planned distance, "
        "foot slip <= 2 cm) |" in table
    )
    assert "| stays up 2 steps (no fall) |" in table and "--seeds 2" in table
    assert wc.docs_tag(check) == "walk_check_2_steps"
    assert check["balance"] == wc.balance_settings(sim.ReplayConfig())  # the replay's default
    assert wc.balance_label(wc.balance_settings(sim.ReplayConfig(**sim.OPEN_LOOP))) == "open loop"
    assert wc.balance_label(wc.balance_settings(sim.ReplayConfig(**_EVERY_TERM))) == (
        "balance controller: torso pitch 1 + rate 0.03 s, ankle CoP bound 0.5 cm, "
        "foot placement 1 beyond 2 cm, toe-side margin -5 cm, gait clock 10/m beyond 5 cm"
    )
    retimed = sim.ReplayConfig(retime_gain=10.0, ankle_toe_margin_m=-0.05, touchdown_reset=True)
    assert wc.balance_label(wc.balance_settings(retimed)).endswith(
        "toe-side margin -5 cm, gait clock 10/m beyond 5 cm, touchdown reset"
    )
    forward = dataclasses.replace(retimed, retime_deadband_m=0.08, retime_forward_only=True)
    assert "gait clock 10/m beyond 8 cm (forward only), " in wc.balance_label(
        wc.balance_settings(forward)
    )
    docs = tmp_path / "results.md"
    docs.write_text("# Results\n\ntext\n")
    wc.update_docs(table, docs)
    wc.update_docs(table.replace("--seeds 2", "--seeds 3"), docs)
    text = docs.read_text()
    assert text.count(wc.DOCS_BEGIN) == 1 and "--seeds 3" in text and "--seeds 2`" not in text
    assert text.startswith("# Results\n\ntext\n")
    # The open-loop table has its own markers: the default's block stays.
    wc.update_docs(table.replace("--seeds 2", "--open-loop"), docs, "walk_check_open_loop")
    text = docs.read_text()
    assert text.count("<!-- walk_check_open_loop:begin -->") == 1 and "--seeds 3" in text


def test_walk_check_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
):
    wc = _load_walk_check()
    with pytest.raises(SystemExit) as info:
        wc.main(["--help"])
    assert info.value.code == 0
    assert "--update-docs" in capsys.readouterr().out
    for argv in (
        ["--pushes", "0.4,0.2"],
        ["--seeds", "0"],
        ["--steps", "0"],
        ["--generations", "0"],
        ["--first-seed", "-1"],
        ["--ankle-cop-margin", "wide"],
        ["--ground", "slope:90"],
    ):
        with pytest.raises(SystemExit) as info:
            wc.main([*argv, "--out", str(tmp_path / "x")])
        assert info.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x").exists()
    # The docs' command at small size (--refine-steps goes through the same
    # overrides; its compile is left to tests/test_refine.py), --update-docs
    # into a copy of the docs.
    root = tmp_path / "repo"
    (root / "docs").mkdir(parents=True)
    (root / "docs" / "results.md").write_text("# Results\n")
    monkeypatch.setattr(wc, "ROOT", root)
    argv = ["--seeds", "1", "--preset", "paper", "--strategy", "umda"]
    argv += ["--population-size", "8", "--num-elites", "2"]
    argv += ["--generations", "2", "--steps", "1", "--no-robustness", "--update-docs"]
    assert wc.main([*argv, "--out", str(tmp_path / "y")]) == 0
    printed = capsys.readouterr().out
    assert "| seeds | 1 (0..0) |" in printed
    # Its own markers: a 1-step table does not replace the 10-step one.
    assert "<!-- walk_check_1_steps:begin -->" in (root / "docs" / "results.md").read_text()
    stored = json.loads((tmp_path / "y" / "seed_0" / "result.json").read_text())
    assert stored["config"]["strategy"] == "umda" and stored["config"]["population_size"] == 8
    strip = root / "docs" / "figures" / "walk_strip.png"
    if "frame strip: rendering unavailable" in printed:
        assert not strip.exists()
    else:
        assert strip.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The same runs on a slope, open loop: their own table, the ground in its row
    # and in walk_check.json; the flat walk's figure is left as it is.
    argv += ["--ground", "slope:-2", "--open-loop"]
    assert wc.main([*argv, "--out", str(tmp_path / "y")]) == 0
    printed = capsys.readouterr().out
    assert "| walks 1 steps in MuJoCo (open loop, slope:-2; no fall" in printed
    assert "frame strip: not redrawn" in printed
    text = (root / "docs" / "results.md").read_text()
    assert "<!-- walk_check_1_steps:begin -->" in text
    assert "<!-- walk_check_open_loop_1_steps_slope_-2:begin -->" in text
    stored = json.loads((tmp_path / "y" / "walk_check.json").read_text())
    assert stored["ground"] == "slope:-2"
    rep = json.loads((tmp_path / "y" / "seed_0" / "replay.json").read_text())
    assert rep["config"]["ground"] == "slope:-2" and rep["ground"]["slope_deg"] == -2.0
