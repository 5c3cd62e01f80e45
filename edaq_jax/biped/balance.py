"""The replay's balance controller: changes to a gait's servo targets from what the robot measures.

``simulate`` plays a gait's joint spline through position servos; open loop
nothing brings a disturbed robot back.  ``Balance`` adds three terms, each
from the legged-robot literature and each off by default
(docs/walking.md, "The balance controller"):

- **Torso pitch** (the stance-hip feedback of SIMBICON, Yin, Loken and van
  de Panne 2007, here on a position servo): the stance hip's target is
  lowered by ``pitch_feedback`` x (torso pitch error) +
  ``pitch_rate_feedback`` x (its rate error).
- **Ankle strategy, bounded by the sole** (the ankle strategy of Horak and
  Nashner 1986; the CoP bound of ZMP-based ankle control, e.g. Kajita et al.
  2010): in single support the stance ankle's target is moved so that the
  servo's torque tau = kp (target - q) - kv dq keeps the centre of pressure
  ``ankle_cop_margin_m`` inside the sole.  The foot's moment balance about
  the ankle (its mass left out) gives the CoP p = -(tau + l2 Fx) / Fz from
  the sole point, with Fz, Fx the measured ground force, so tau is clamped
  to [-(lb - m) Fz - l2 Fx, (la - m) Fz - l2 Fx].  Where the position servo
  would tip the foot onto its heel or toe (the open-loop replays rock 8-18
  degrees), the body gives instead.  Faded in over the first tenth of the
  step and out over double support (both feet carry the robot there).
- **Foot placement** (Raibert 1986; the capture point of Pratt et al. 2006;
  as a swing-hip offset, SIMBICON): the swing foot lands ``foot_placement_gain``
  x (the capture-point error beyond a deadband) ahead of its planned
  foothold.  The capture-point error is xi_err = (x - x_plan) + (v - v_plan)
  / omega: x, v the centre of mass's horizontal position (from the stance
  sole point) and velocity, omega = sqrt(g / z) at the plan's mean
  centre-of-mass height.  The deadband ``foot_placement_deadband_m``: the
  unpushed walk's xi_err already swings by about +-5 cm within a step (the
  position servos lag and the foot rocks), and a step that answers that
  noise falls (docs/walking.md); only a larger error (a push) moves the
  foot.  The offset dx, clamped to +-``foot_placement_max_m``, becomes a
  rotation dx / (l3 + l4) of the swing leg about the hip (swing hip up by
  it, swing ankle down by it, so the foot keeps its planned angle), blended
  in with a smoothstep over single support and frozen at heel strike.  The
  landed leg is the next step's stance leg: the same rotation carries over
  to its ankle and hip and is blended out over that step's single support,
  so the targets stay continuous across the leg swap.

Two step re-timing options and an asymmetric ankle bound (issue 13's
0.8 N s push; docs/walking.md, "Re-timing the step"; the replay's default
since the second re-timing try: the gait clock at 10 /m and the toe margin
-5 cm, the touchdown reset off):

- **Asymmetric ankle bound**: ``ankle_toe_margin_m`` replaces the margin on
  the toe side only (negative: the bound lets the CoP past the toe, i.e.
  the foot may tip forward, as the plain servo does).
- **Gait clock** (``GaitClock``; phase dynamics in the spirit of Nakanishi
  et al. 2004 and Morimoto et al. 2008): the spline is played at a gait
  time tau instead of the wall clock, dtau/dt = 1 + ``retime_gain`` x
  (capture-point error beyond ``retime_deadband_m``), clamped to
  [1 / ``retime_max_rate``, ``retime_max_rate``], in single support only:
  after a forward push the swing runs ahead and the foot lands early, after
  a backward one the step slows (``retime_forward_only``: the clamp is
  [1, ``retime_max_rate``], so the step never slows).  ``touchdown_reset``: the swing foot
  landing (normal force above TOUCHDOWN_WEIGHT_FRACTION of the robot's
  weight: a scuff is not a landing) in the second half of single support
  jumps tau to heel strike (phase resetting).

Pure Python/NumPy: ``simulate`` measures, this computes the targets.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # type names only: this module imports no JAX and no MuJoCo
    from edaq_jax.biped.gait import GaitSpec
    from edaq_jax.biped.model import BipedModel

__all__ = [
    "ANKLE_FADE_IN",
    "TOUCHDOWN_WEIGHT_FRACTION",
    "Balance",
    "GaitClock",
    "lip_omega",
    "smoothstep",
]

# Joint indices (JOINT_NAMES order).
_ST_ANKLE, _ST_HIP, _SW_HIP, _SW_ANKLE = 0, 2, 3, 5
# Fraction of the period over which the ankle bound fades in at a step's
# start: the new stance foot has just landed and carries little yet.
ANKLE_FADE_IN = 0.1
# The swing foot has landed (touchdown reset) once it carries this share of the weight.
TOUCHDOWN_WEIGHT_FRACTION = 0.25


def smoothstep(u: float) -> float:
    """3u^2 - 2u^3 on [0, 1] (0 below, 1 above): a C1 blend from 0 to 1."""
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def lip_omega(gravity_m_s2: float, com_height_m: float) -> float:
    """omega = sqrt(g / z) of the linear inverted pendulum (1/s)."""
    return math.sqrt(gravity_m_s2 / com_height_m)


class Balance:
    """The servo targets of one replay's ticks (stance/swing labelled, rad).

    Stateful (the swing offset frozen at strike is carried to the next
    step's stance leg): one instance per replay, called once a servo tick in
    time order.  ``ankle_cop_margin_m`` None leaves the ankle alone; gains 0
    leave their terms out.
    """

    def __init__(
        self,
        *,
        pitch_feedback: float,
        pitch_rate_feedback: float,
        ankle_cop_margin_m: float | None,
        foot_placement_gain: float,
        foot_placement_deadband_m: float,
        foot_placement_max_m: float,
        omega: float,
        ankle_height_m: float,
        leg_length_m: float,
        heel_m: float,
        toe_m: float,
        kp_nm_rad: float,
        kv_nm_s_rad: float,
        strike_phase: float,
        ankle_toe_margin_m: float | None = None,
    ) -> None:
        self.kp_pitch, self.kd_pitch = pitch_feedback, pitch_rate_feedback
        self.cop_margin = ankle_cop_margin_m
        self.toe_margin = ankle_cop_margin_m if ankle_toe_margin_m is None else ankle_toe_margin_m
        self.kfp, self.fp_dead, self.fp_max = (
            foot_placement_gain,
            foot_placement_deadband_m,
            foot_placement_max_m,
        )
        self.omega, self.l2, self.leg = omega, ankle_height_m, leg_length_m
        self.heel, self.toe = heel_m, toe_m
        self.kp, self.kv = kp_nm_rad, kv_nm_s_rad
        self.strike = strike_phase
        self.step = 0
        self.swing = 0.0  # rad: the swing leg's rotation about the hip (+: foot forward)
        self.landing = 0.0  # rad: last step's swing rotation at strike, now on the stance leg

    @staticmethod
    def check_config(model: BipedModel, config: Any) -> None:
        """The checks of a replay's controller settings that need the robot (its sole):
        ``ValueError`` naming the field; run before a replay starts (the tools check
        all input before they print or write anything)."""
        la, lb = float(model.heel_length_m), float(model.toe_length_m)
        if config.ankle_cop_margin_m is not None and config.ankle_cop_margin_m >= min(la, lb):
            raise ValueError(
                f"ReplayConfig.ankle_cop_margin_m = {config.ankle_cop_margin_m!r}: must be "
                f"below the sole's shorter half, {min(la, lb):g} m"
            )
        toe = config.ankle_toe_margin_m
        if toe is not None and toe >= lb:
            raise ValueError(
                f"ReplayConfig.ankle_toe_margin_m = {toe!r}: must be below the sole's "
                f"toe half, {lb:g} m"
            )

    @classmethod
    def for_replay(
        cls, model: BipedModel, gait: GaitSpec, config: Any, com_height_m: float
    ) -> Balance | None:
        """The controller of a replay (``config``: a ``simulate.ReplayConfig``), or
        None when all its terms are off (the replay plays open loop)."""
        if not (
            config.pitch_feedback > 0.0
            or config.pitch_rate_feedback > 0.0
            or config.foot_placement_gain > 0.0
            or config.ankle_cop_margin_m is not None
        ):
            return None
        cls.check_config(model, config)
        la, lb = float(model.heel_length_m), float(model.toe_length_m)
        return cls(
            pitch_feedback=config.pitch_feedback,
            pitch_rate_feedback=config.pitch_rate_feedback,
            ankle_cop_margin_m=config.ankle_cop_margin_m,
            foot_placement_gain=config.foot_placement_gain,
            foot_placement_deadband_m=config.foot_placement_deadband_m,
            foot_placement_max_m=config.foot_placement_max_m,
            omega=lip_omega(float(model.gravity_m_s2), com_height_m),
            ankle_height_m=float(model.ankle_height_m),
            leg_length_m=float(model.shank_length_m + model.thigh_length_m),
            heel_m=la,
            toe_m=lb,
            kp_nm_rad=config.kp_nm_rad,
            kv_nm_s_rad=config.kv_nm_s_rad,
            strike_phase=gait.strike_sample / gait.num_samples,
            ankle_toe_margin_m=config.ankle_toe_margin_m,
        )

    def capture_error(self, dx_m: float, dv_m_s: float) -> float:
        """xi_err = position error + velocity error / omega (m)."""
        return dx_m + dv_m_s / self.omega

    def targets(
        self,
        q_plan: np.ndarray,
        step: int,
        phase: float,
        *,
        xi_err_m: float,
        pitch_err_rad: float,
        pitch_rate_err_rad_s: float,
        ankle_q_rad: float,
        ankle_dq_rad_s: float,
        fz_n: float,
        fx_n: float,
    ) -> np.ndarray:
        """This tick's six servo targets from the planned ``q_plan`` and the
        measurements (the stance ankle's angle and rate, the ground force of
        the last tick)."""
        if step != self.step:  # the leg swap: the landed leg is the stance leg now
            self.landing, self.swing, self.step = self.swing, 0.0, step
        target = np.array(q_plan, dtype=np.float64)
        u = phase / self.strike
        if self.kfp > 0.0:
            if phase < self.strike:  # frozen from heel strike on
                e = math.copysign(max(abs(xi_err_m) - self.fp_dead, 0.0), xi_err_m)
                dx = min(max(self.kfp * e, -self.fp_max), self.fp_max)
                self.swing = smoothstep(u) * dx / self.leg
            target[_SW_HIP] += self.swing
            target[_SW_ANKLE] -= self.swing
        stance = self.landing * (1.0 - smoothstep(u))
        target[_ST_HIP] += stance
        target[_ST_ANKLE] -= stance
        target[_ST_HIP] -= self.kp_pitch * pitch_err_rad + self.kd_pitch * pitch_rate_err_rad_s
        if self.cop_margin is not None:
            target[_ST_ANKLE] = self._bounded_ankle(
                target[_ST_ANKLE], ankle_q_rad, ankle_dq_rad_s, fz_n, fx_n, phase
            )
        return target

    def ankle_weight(self, phase: float) -> float:
        """1 in single support, faded in over ANKLE_FADE_IN and out over double support."""
        fade_out = smoothstep((phase - self.strike) / max(1.0 - self.strike, 1e-9))
        return smoothstep(phase / ANKLE_FADE_IN) * (1.0 - fade_out)

    def _bounded_ankle(
        self, target: float, q: float, dq: float, fz_n: float, fx_n: float, phase: float
    ) -> float:
        w = self.ankle_weight(phase)
        if w <= 0.0 or not fz_n > 0.0:  # the foot in the air (or no reading yet)
            return target
        tau = self.kp * (target - q) - self.kv * dq
        m = self.cop_margin
        lo = -(self.toe - self.toe_margin) * fz_n - self.l2 * fx_n
        hi = (self.heel - m) * fz_n - self.l2 * fx_n
        tau_bounded = min(max(tau, lo), hi)
        return target + w * (tau_bounded - tau) / self.kp


class GaitClock:
    """The gait time tau at which the spline is played (s); tau = t when off.

    ``advance`` once a servo tick: dtau = dt x rate, rate = 1 + gain x (the
    capture-point error beyond the deadband), clamped to [1 / max_rate,
    max_rate] ([1, max_rate] with ``forward_only``: a step is sped up after a
    forward push, never slowed), in single support (phase < strike) only; ``touchdown`` jumps
    tau to this step's heel strike when the swing foot lands in the second
    half of single support (``reset`` on).
    """

    def __init__(
        self,
        *,
        gain_per_m: float,
        deadband_m: float,
        max_rate: float,
        reset: bool,
        period_s: float,
        strike_phase: float,
        touchdown_force_n: float = 0.0,
        forward_only: bool = False,
    ) -> None:
        self.touchdown_n = touchdown_force_n
        self.min_rate = 1.0 if forward_only else 1.0 / max_rate
        self.gain, self.dead, self.max_rate, self.reset = gain_per_m, deadband_m, max_rate, reset
        self.period, self.strike = period_s, strike_phase
        self.tau = 0.0

    @classmethod
    def for_replay(cls, model: BipedModel, gait: GaitSpec, config: Any) -> GaitClock | None:
        """The clock of a replay, or None when re-timing is off (tau = t)."""
        if not (config.retime_gain > 0.0 or config.touchdown_reset):
            return None
        return cls(
            gain_per_m=config.retime_gain,
            deadband_m=config.retime_deadband_m,
            max_rate=config.retime_max_rate,
            reset=config.touchdown_reset,
            period_s=float(gait.period_s),
            strike_phase=gait.strike_sample / gait.num_samples,
            touchdown_force_n=TOUCHDOWN_WEIGHT_FRACTION
            * float(model.total_mass_kg)
            * float(model.gravity_m_s2),
            forward_only=config.retime_forward_only,
        )

    def step_phase(self) -> tuple[int, float]:
        """(step, phase in [0, 1)) of tau."""
        tau_p = self.tau / self.period
        s = int(math.floor(tau_p + 1e-9))
        return s, max(tau_p - s, 0.0)

    def rate(self, xi_err_m: float, phase: float) -> float:
        if phase >= self.strike or self.gain == 0.0:
            return 1.0
        e = math.copysign(max(abs(xi_err_m) - self.dead, 0.0), xi_err_m)
        return min(max(1.0 + self.gain * e, self.min_rate), self.max_rate)

    def advance(self, dt_s: float, xi_err_m: float, swing_fz_n: float) -> None:
        step, phase = self.step_phase()
        late = 0.5 * self.strike <= phase < self.strike
        if self.reset and late and swing_fz_n > self.touchdown_n:
            self.tau = (step + self.strike) * self.period
            return
        self.tau += dt_s * self.rate(xi_err_m, phase)
