"""A cheap stand-in for GaitProblem with the same interface, for strategy tests.

Key poses x (3, 6) in a joint-limit box; d = (x - target) / (upper - lower)
is the scaled distance to a target inside the box (off the 20-level grid).
"Torques" couple each pose to the previous one, tau_i = k (d_i - c d_{i-1}),
the "ZMP error" of a pose is the RMS of its d, and the cost is

    cost = 0.5 * mean((tau / k)^2) + 0.5 * mean((f / s)^2),

a positive-definite quadratic (separable plus coupled) with minimum 0 at the
target. The cost is written for one gait and vmapped at one place.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

NUM_KEY_POSES = 3
NUM_JOINTS = 6


def _default_lower() -> np.ndarray:
    # Knees (joints 1 and 4) bend one way, as in the gait problem.
    row = np.array([-0.6, 0.0, -0.8, -0.8, 0.0, -0.6])
    return np.tile(row, (NUM_KEY_POSES, 1))


def _default_upper() -> np.ndarray:
    row = np.array([0.6, 1.5, 0.8, 0.8, 1.5, 0.6])
    return np.tile(row, (NUM_KEY_POSES, 1))


def _default_target_fraction() -> np.ndarray:
    # Fractions of each joint's range, spread over [0.2, 0.8], mostly between levels.
    k = np.arange(NUM_KEY_POSES * NUM_JOINTS)
    frac = 0.2 + 0.6 * ((7 * k) % 17) / 16.0 + 0.013
    return np.clip(frac, 0.0, 1.0).reshape(NUM_KEY_POSES, NUM_JOINTS)


class ToyProblem:
    """Quadratic toy problem with the GaitProblem interface.

    Attributes:
      lower, upper: (3, 6) numpy joint limits in radians.
      target: (3, 6) numpy optimum in radians.
      coupling: c, how much a pose's "torque" depends on the previous pose.
      torque_scale_nm: k, torque per unit scaled distance.
      zmp_scale_m: s, ZMP error per unit scaled RMS distance.
      torque_limit_nm, zmp_limit_m: feasibility thresholds.
    """

    def __init__(
        self,
        coupling: float = 0.5,
        torque_scale_nm: float = 2.0,
        zmp_scale_m: float = 0.05,
        torque_limit_nm: float = 0.6,
        zmp_limit_m: float = 0.015,
    ) -> None:
        self.lower = _default_lower()
        self.upper = _default_upper()
        self.target = self.lower + (self.upper - self.lower) * _default_target_fraction()
        self.coupling = float(coupling)
        self.torque_scale_nm = float(torque_scale_nm)
        self.zmp_scale_m = float(zmp_scale_m)
        self.torque_limit_nm = float(torque_limit_nm)
        self.zmp_limit_m = float(zmp_limit_m)

    def cost_and_aux(self, key_poses: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Cost of one gait (3, 6) and its aux (torques (3, 6), ZMP errors (3,))."""
        dtype = key_poses.dtype
        lower = jnp.asarray(self.lower, dtype=dtype)
        width = jnp.asarray(self.upper - self.lower, dtype=dtype)
        target = jnp.asarray(self.target, dtype=dtype)
        d = (key_poses - target) / width
        previous = jnp.concatenate([jnp.zeros_like(d[:1]), d[:-1]], axis=0)
        torque = self.torque_scale_nm * (d - self.coupling * previous)
        zmp_error = self.zmp_scale_m * jnp.sqrt(jnp.mean(d**2, axis=-1))
        cost = 0.5 * jnp.mean((torque / self.torque_scale_nm) ** 2) + 0.5 * jnp.mean(
            (zmp_error / self.zmp_scale_m) ** 2
        )
        inside = jnp.all((key_poses >= lower) & (key_poses <= lower + width))
        feasible = (
            inside
            & jnp.all(jnp.abs(torque) <= self.torque_limit_nm)
            & jnp.all(zmp_error <= self.zmp_limit_m)
        )
        aux = {
            "key_pose_torque_nm": torque,
            "key_pose_zmp_error_m": zmp_error,
            "feasible": feasible,
        }
        return cost, aux

    def population_cost_and_aux(self, batch: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
        """batch (N, 3, 6) -> (cost (N,), aux with leading axis N)."""
        return jax.vmap(self.cost_and_aux)(jnp.asarray(batch))

    def population_cost(self, batch: jax.Array) -> jax.Array:
        """batch (N, 3, 6) -> cost (N,)."""
        return self.population_cost_and_aux(batch)[0]

    def evaluate(self, key_poses: jax.Array) -> dict[str, jax.Array]:
        """Report for one gait: the cost and its aux."""
        cost, aux = self.cost_and_aux(jnp.asarray(key_poses))
        return {"cost": cost, **aux}
