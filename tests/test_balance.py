"""The replay's balance controller (edaq_jax.biped.balance) on its own: no MuJoCo.

What it must do: the swing offset follows the capture-point error beyond the
deadband, clamped, blended in over single support and frozen at heel strike;
across the leg swap the landed leg's offset carries over to the stance leg,
so no target jumps; the ankle bound clamps the servo torque to the sole's
CoP range in single support and leaves double support alone.
"""

from __future__ import annotations

import numpy as np
import pytest

from edaq_jax.biped.balance import ANKLE_FADE_IN, Balance, GaitClock, smoothstep
from edaq_jax.biped.gait import GaitSpec
from edaq_jax.biped.model import BipedModel

MODEL = BipedModel.paper()
GAIT = GaitSpec.paper()
STRIKE = GAIT.strike_sample / GAIT.num_samples
LEG = MODEL.shank_length_m + MODEL.thigh_length_m
Q_PLAN = np.array([0.1, 0.2, -0.1, 0.05, 0.3, -0.2])


def _balance(**changes):
    kwargs = dict(
        pitch_feedback=0.0,
        pitch_rate_feedback=0.0,
        ankle_cop_margin_m=None,
        foot_placement_gain=1.0,
        foot_placement_deadband_m=0.0,
        foot_placement_max_m=0.05,
        omega=6.0,
        ankle_height_m=MODEL.ankle_height_m,
        leg_length_m=LEG,
        heel_m=MODEL.heel_length_m,
        toe_m=MODEL.toe_length_m,
        kp_nm_rad=30.0,
        kv_nm_s_rad=0.1,
        strike_phase=STRIKE,
    )
    kwargs.update(changes)
    return Balance(**kwargs)


def _call(b, step, phase, xi=0.0, **meas):
    values = dict(
        xi_err_m=xi,
        pitch_err_rad=0.0,
        pitch_rate_err_rad_s=0.0,
        ankle_q_rad=Q_PLAN[0],
        ankle_dq_rad_s=0.0,
        fz_n=20.0,
        fx_n=0.0,
    )
    values.update(meas)
    return b.targets(Q_PLAN, step, phase, **values) - Q_PLAN


def test_smoothstep():
    assert smoothstep(-1.0) == 0.0 and smoothstep(0.0) == 0.0
    assert smoothstep(0.5) == 0.5 and smoothstep(1.0) == 1.0 and smoothstep(2.0) == 1.0


def test_foot_placement_blends_in_freezes_at_strike_and_carries_over_the_swap():
    b = _balance()
    phases = np.arange(0, 100) / 100
    xi = 0.03  # 3 cm ahead of the plan: land 3 cm further
    step0 = np.array([_call(b, 0, p, xi) for p in phases])
    rot = xi / LEG
    # Swing hip up and swing ankle down by the same rotation; none at the start.
    np.testing.assert_allclose(step0[:, 3], -step0[:, 5], rtol=0, atol=1e-15)
    assert step0[0, 3] == 0.0
    at_strike = step0[phases >= STRIKE]
    np.testing.assert_allclose(at_strike[:, 3], at_strike[0, 3], rtol=0, atol=0)
    assert at_strike[0, 3] == pytest.approx(rot * smoothstep(0.84 / STRIKE))
    # The error changing after strike changes nothing (frozen).
    late = _call(b, 0, 0.95, xi=-0.04)
    assert late[3] == at_strike[0, 3]
    # The leg swap: the stance leg takes the landed offset (hip up, ankle down),
    # the new swing leg starts from none; no target jumps.
    first = _call(b, 1, 0.0, xi)
    assert first[2] == pytest.approx(at_strike[0, 3]) and first[0] == pytest.approx(-first[2])
    assert first[3] == 0.0 and first[5] == 0.0
    step1 = np.array([_call(b, 1, p, xi) for p in phases])
    assert np.max(np.abs(np.diff(step1, axis=0))) < 0.1 * rot
    assert np.all(step1[phases >= STRIKE][:, [0, 2]] == 0.0)  # blended out by strike


def test_foot_placement_deadband_and_clamp():
    b = _balance(foot_placement_deadband_m=0.05)
    assert np.all(_call(b, 0, 0.5, xi=0.049) == 0.0)
    b = _balance(foot_placement_deadband_m=0.05)
    assert _call(b, 0, STRIKE - 1e-9, xi=0.07)[3] == pytest.approx(0.02 / LEG)
    b = _balance(foot_placement_max_m=0.01)
    assert _call(b, 0, STRIKE - 1e-9, xi=-0.5)[3] == pytest.approx(-0.01 / LEG)


def test_torso_pitch_feedback_lowers_the_stance_hip():
    b = _balance(foot_placement_gain=0.0, pitch_feedback=0.5, pitch_rate_feedback=0.03)
    out = _call(b, 0, 0.5, pitch_err_rad=0.2, pitch_rate_err_rad_s=-1.0)
    np.testing.assert_allclose(out, [0, 0, -(0.5 * 0.2 - 0.03), 0, 0, 0], rtol=0, atol=1e-15)


def test_ankle_bound_keeps_the_cop_inside_the_sole():
    margin, fz, fx = 0.01, 20.0, 2.0
    b = _balance(foot_placement_gain=0.0, ankle_cop_margin_m=margin)
    kp, kv, l2 = 30.0, 0.1, MODEL.ankle_height_m
    hi = (MODEL.heel_length_m - margin) * fz - l2 * fx
    lo = -(MODEL.toe_length_m - margin) * fz - l2 * fx

    def torque(q, dq, phase):
        target = (
            Q_PLAN[0] + _call(b, 0, phase, ankle_q_rad=q, ankle_dq_rad_s=dq, fz_n=fz, fx_n=fx)[0]
        )
        return kp * (target - q) - kv * dq

    # Single support: a servo that would press the heel (or toe) harder than
    # the sole carries is clamped to the bound; a moderate one is left alone.
    assert torque(Q_PLAN[0] - 0.2, 0.0, 0.5) == pytest.approx(hi)
    assert torque(Q_PLAN[0] + 0.2, 0.5, 0.5) == pytest.approx(lo)
    assert torque(Q_PLAN[0] - 0.001, 0.0, 0.5) == pytest.approx(kp * 0.001)
    # Faded in at the step's start, off at the end of double support and in the air.
    assert torque(Q_PLAN[0] - 0.2, 0.0, 0.0) == pytest.approx(kp * 0.2)
    half = smoothstep(0.5)
    assert torque(Q_PLAN[0] - 0.2, 0.0, ANKLE_FADE_IN / 2) == pytest.approx(
        kp * 0.2 + half * (hi - kp * 0.2)
    )
    assert torque(Q_PLAN[0] - 0.2, 0.0, 0.999999) == pytest.approx(kp * 0.2, rel=1e-6)
    target = _call(b, 0, 0.5, ankle_q_rad=Q_PLAN[0] - 0.2, fz_n=0.0)[0]
    assert target == 0.0


def _clock(**changes):
    kwargs = dict(
        gain_per_m=10.0,
        deadband_m=0.02,
        max_rate=1.5,
        reset=False,
        period_s=GAIT.period_s,
        strike_phase=STRIKE,
    )
    kwargs.update(changes)
    return GaitClock(**kwargs)


def test_gait_clock_rate_follows_the_capture_error_beyond_the_deadband_clamped():
    c = _clock()
    assert c.rate(0.019, 0.3) == 1.0 and c.rate(-0.019, 0.3) == 1.0  # inside the deadband
    assert c.rate(0.05, 0.3) == pytest.approx(1.0 + 10.0 * 0.03)  # ahead: the swing runs early
    assert c.rate(-0.04, 0.3) == pytest.approx(1.0 - 10.0 * 0.02)  # behind: the step slows
    assert c.rate(1.0, 0.3) == 1.5 and c.rate(-1.0, 0.3) == pytest.approx(1 / 1.5)
    assert c.rate(1.0, STRIKE) == 1.0  # double support keeps the clock
    dt = 0.01
    c.advance(dt, 0.05, swing_fz_n=50.0)  # no reset asked: touchdown ignored
    assert c.tau == pytest.approx(dt * 1.3)
    assert c.step_phase() == (0, pytest.approx(dt * 1.3 / GAIT.period_s))


def test_touchdown_resets_the_phase_to_strike_only_late_in_single_support():
    period = GAIT.period_s
    c = _clock(gain_per_m=0.0, reset=True)
    c.tau = 0.3 * STRIKE * period  # early in the swing: a scuff is not a landing
    c.advance(0.01, 0.0, swing_fz_n=5.0)
    assert c.tau == pytest.approx((0.3 * STRIKE) * period + 0.01)
    c.tau = 0.6 * STRIKE * period
    c.advance(0.01, 0.0, swing_fz_n=0.0)  # in the air: the clock runs on
    assert c.tau == pytest.approx(0.6 * STRIKE * period + 0.01)
    c.advance(0.01, 0.0, swing_fz_n=5.0)
    assert c.step_phase() == (0, pytest.approx(STRIKE))
    c.tau = (3 + 0.7 * STRIKE) * period
    c.advance(0.01, 0.0, swing_fz_n=5.0)
    assert c.step_phase() == (3, pytest.approx(STRIKE))


def test_toe_margin_moves_only_the_toe_side_bound():
    margin, fz = 0.01, 20.0
    b = _balance(foot_placement_gain=0.0, ankle_cop_margin_m=margin, ankle_toe_margin_m=-0.02)
    kp = 30.0

    def torque(q):
        return kp * (Q_PLAN[0] + _call(b, 0, 0.5, ankle_q_rad=q, fz_n=fz, fx_n=0.0)[0] - q)

    assert torque(Q_PLAN[0] - 0.2) == pytest.approx((MODEL.heel_length_m - margin) * fz)
    assert torque(Q_PLAN[0] + 0.2) == pytest.approx(-(MODEL.toe_length_m + 0.02) * fz)


def test_a_scuff_below_the_touchdown_force_is_not_a_landing():
    period = GAIT.period_s
    c = _clock(gain_per_m=0.0, reset=True, touchdown_force_n=5.0)
    c.tau = 0.8 * STRIKE * period
    c.advance(0.01, 0.0, swing_fz_n=4.9)
    assert c.tau == pytest.approx(0.8 * STRIKE * period + 0.01)
    c.advance(0.01, 0.0, swing_fz_n=5.1)
    assert c.step_phase() == (0, pytest.approx(STRIKE))
