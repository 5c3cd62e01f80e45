"""The planned gait in float64 NumPy at any instant, and what it asks of a free robot.

``spline_derivatives`` evaluates the gait's C2 cubic (the same spline as
``gait.joint_trajectory``) and its derivatives at arbitrary times;
``planned_zmp_x`` the paper's eq. (8) ZMP of those states;
``swing_foot_points`` the swing foot's sole point, heel and toe; and
``gait_diagnostics`` the heights and velocities at heel strike, the front
foot in double support and the ZMP margin on a dense grid of one step.  The
MuJoCo replay (``edaq_jax.biped.simulate``) plays the same spline.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from edaq_jax.biped.dynamics import ABSOLUTE_FROM_JOINT
from edaq_jax.biped.gait import GaitSpec, trajectory_eval
from edaq_jax.biped.model import BipedModel

__all__ = ["gait_diagnostics", "planned_zmp_x", "spline_derivatives", "swing_foot_points"]

# theta = D^-1 q (docs/model.md): absolute angles of the stance chain.
_THETA_FROM_Q = ABSOLUTE_FROM_JOINT


def spline_derivatives(
    key_poses: Any, gait: GaitSpec, times_s: Any, model: BipedModel | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, dq/dt, d2q/dt2 (len(times), 6) of the gait's trajectory at any instants, float64.

    Times are taken modulo the period (one step, stance/swing labelling).
    ``gait.trajectory_eval``: the C2 spline of ``gait.joint_trajectory``
    (tests check the two agree at the samples), or the closed chain of
    ``GaitSpec.trajectory = "closed_chain"``, which needs ``model``.
    """
    return trajectory_eval(key_poses, gait, times_s, model)


def planned_zmp_x(model: BipedModel, q: Any, dq: Any, ddq: Any) -> np.ndarray:
    """(n,) planned ZMP x (m, from the stance sole point) of states (n, 6), paper eq. (8)."""
    import jax
    import jax.numpy as jnp

    from edaq_jax.biped import dynamics

    th = np.asarray(q) @ _THETA_FROM_Q.T
    dth = np.asarray(dq) @ _THETA_FROM_Q.T
    ddth = np.asarray(ddq) @ _THETA_FROM_Q.T
    f = jax.jit(jax.vmap(lambda a, b, c: dynamics.zmp_x(model, a, b, c)))
    return np.asarray(
        f(
            jnp.asarray(th, jnp.float32),
            jnp.asarray(dth, jnp.float32),
            jnp.asarray(ddth, jnp.float32),
        ),
        dtype=np.float64,
    )


def swing_foot_points(model: BipedModel, q: Any) -> dict[str, np.ndarray]:
    """Planned swing sole point, heel and toe (n, 2) (x, z in m, stance sole at 0)
    and the swing foot angle (n,) rad, of joint angles q (n, 6); docs/model.md."""
    th = np.asarray(q, dtype=np.float64) @ _THETA_FROM_Q.T

    def e(a):  # a body's up direction
        return np.stack([np.sin(a), np.cos(a)], axis=-1)

    def f(a):  # its forward direction
        return np.stack([np.cos(a), -np.sin(a)], axis=-1)

    la, lb = float(model.heel_length_m), float(model.toe_length_m)
    l2, l3, l4 = (
        float(model.ankle_height_m),
        float(model.shank_length_m),
        float(model.thigh_length_m),
    )
    hip = np.array([0.0, l2]) + l3 * e(th[:, 0]) + l4 * e(th[:, 1])
    sole = hip - l4 * e(th[:, 3]) - l3 * e(th[:, 4]) - l2 * e(th[:, 5])
    return {
        "sole": sole,
        "heel": sole - la * f(th[:, 5]),
        "toe": sole + lb * f(th[:, 5]),
        "angle": th[:, 5],
    }


def gait_diagnostics(
    model: BipedModel, gait: GaitSpec, key_poses: Any, points_per_step: int = 1000
) -> dict[str, float]:
    """What the planned gait asks of a free robot, on a dense grid of one step.

    Returns (m, m/s, deg): the swing heel's and toe's heights and the swing
    sole point's velocity at heel strike (key pose 3); the lowest heel or toe
    of the front foot in double support (< 0: into the floor); the rear
    foot's lowest point when it lifts at t = 0 (after the leg swap relabels
    the feet, > 0: the gait does not start where the last step ended); the
    smallest distance of the planned ZMP to the sole's edges in single support.
    """
    n = int(points_per_step)
    if n < 10:
        raise ValueError(f"points_per_step = {points_per_step!r}: must be an integer >= 10")
    period = float(gait.period_s)
    strike_t = gait.strike_sample / gait.num_samples * period
    t = np.arange(n) / n * period
    q, dq, ddq = spline_derivatives(key_poses, gait, t, model)
    feet = swing_foot_points(model, q)
    qs, dqs, _ = spline_derivatives(key_poses, gait, np.array([strike_t]), model)
    h = 1e-6
    ahead = swing_foot_points(model, spline_derivatives(key_poses, gait, [strike_t + h], model)[0])
    behind = swing_foot_points(model, spline_derivatives(key_poses, gait, [strike_t - h], model)[0])
    at_strike = swing_foot_points(model, qs)
    velocity = (ahead["sole"][0] - behind["sole"][0]) / (2 * h)
    double = t >= strike_t
    lowest = np.minimum(feet["heel"][:, 1], feet["toe"][:, 1])
    zmp = planned_zmp_x(model, q, dq, ddq)
    single = ~double
    la, lb = float(model.heel_length_m), float(model.toe_length_m)
    margin = np.minimum(zmp[single] + la, lb - zmp[single])
    return {
        "strike_heel_height_m": float(at_strike["heel"][0, 1]),
        "strike_toe_height_m": float(at_strike["toe"][0, 1]),
        "strike_sole_velocity_x_m_s": float(velocity[0]),
        "strike_sole_velocity_z_m_s": float(velocity[1]),
        "strike_foot_angle_deg": float(np.degrees(at_strike["angle"][0])),
        "double_support_front_foot_lowest_m": float(lowest[double].min()),
        "lift_off_rear_foot_lowest_m": float(lowest[0]),
        "single_support_zmp_margin_min_m": float(margin.min()),
        "points_per_step": n,
    }
