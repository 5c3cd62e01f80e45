"""Synthetic objectives on the gait's (3, 6) key-pose box, for testing EDA_Q.

Each is a problem in the shape the strategies and ``optimize`` need
(``lower``, ``upper``, ``population_cost_and_aux``): variables x[i, j] in
[0, 1], i the "pose" (the axis EDA_Q's chain runs along), j the variable.
Two are separable (a transition model should not hurt), three couple each
pose to the one before it (a transition model should help), one of them
deceptively: the best next value is a non-monotone function of the previous
one, so no ordering of levels carries it. They also supply the documented
EDA_Q reward inputs (``local_cost`` (N, 3, 6) and ``global_cost`` (N, 3)),
each a term of the objective, as the gait's torques and ZMP errors are.

The protocol that uses them is in docs/results.md ("EDA_Q readings").

``COUPLED_PROBLEMS`` are two continuous problems of the comparison against
CMA-ES (docs/results.md, issue 28), whose coupling no per-variable chain
carries: ``chain-rosenbrock``, each pose a Rosenbrock step from the one
before (y = 4 x - 2, optimum y = 1, x = 0.75, inside the box), and
``chain-ellipsoid``, the change between consecutive poses under a fixed
rotation of the six variables and a conditioning of 1e4 (optimum at the
targets).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.strategies.base import float_dtype

SHAPE = (3, 6)
# Weight of the anchor term that makes a chain problem's optimum unique.
_ANCHOR = 0.05


def _targets() -> np.ndarray:
    """(3, 6) off-grid targets in [0.1, 0.9] (golden-ratio sequence)."""
    k = np.arange(1, SHAPE[0] * SHAPE[1] + 1, dtype=np.float64)
    return (0.1 + 0.8 * np.mod(k * 0.6180339887498949, 1.0)).reshape(SHAPE)


def _link(name: str, prev: jax.Array) -> jax.Array:
    """The best x[i] given x[i - 1] for each chain problem."""
    if name == "chain-shift":
        return prev + 0.3 - jnp.where(prev > 0.7, 1.0, 0.0)  # wraps into [0, 1)
    if name == "chain-mirror":
        return 1.0 - prev
    # chain-deceptive: two periods of a sine, non-monotone in prev.
    return 0.5 + 0.4 * jnp.sin(4.0 * math.pi * prev)


# A fixed rotation of a pose's variables for chain-ellipsoid (QR of a seeded
# Gaussian matrix) and its per-direction curvatures, 1 to 1e4.
_ROTATION = np.linalg.qr(np.random.default_rng(2028).standard_normal((SHAPE[1], SHAPE[1])))[0]
_CURVATURE = np.logspace(0.0, 4.0, SHAPE[1])


def _coupled_local_costs(name: str, x: jax.Array) -> jax.Array:
    """(..., 3, 6) terms of a coupled problem, >= 0, summing to the objective."""
    if name == "chain-rosenbrock":
        y = 4.0 * x - 2.0
        first = (1.0 - y[..., :1, :]) ** 2
        rest = 100.0 * (y[..., 1:, :] - y[..., :-1, :] ** 2) ** 2
        return jnp.concatenate([first, rest], axis=-2)
    d = x - jnp.asarray(_targets(), dtype=x.dtype)
    step = jnp.concatenate([d[..., :1, :], d[..., 1:, :] - d[..., :-1, :]], axis=-2)
    rotated = jnp.einsum("kj,...ij->...ik", jnp.asarray(_ROTATION, dtype=x.dtype), step)
    return jnp.asarray(_CURVATURE, dtype=x.dtype) * rotated**2


@dataclasses.dataclass(frozen=True)
class SyntheticProblem:
    """One synthetic objective (minimised), see the module docstring.

    Attributes:
      name: one of ``SYNTHETIC_PROBLEMS`` or ``COUPLED_PROBLEMS``.
    """

    name: str

    def __post_init__(self) -> None:
        if self.name not in SYNTHETIC_PROBLEMS + COUPLED_PROBLEMS:
            raise ValueError(
                f"SyntheticProblem.name = {self.name!r}: must be one of "
                f"{', '.join(SYNTHETIC_PROBLEMS + COUPLED_PROBLEMS)}"
            )

    @property
    def lower(self) -> np.ndarray:
        return np.zeros(SHAPE)

    @property
    def upper(self) -> np.ndarray:
        return np.ones(SHAPE)

    @property
    def separable(self) -> bool:
        return self.name.startswith("separable")

    def local_costs(self, x: jax.Array) -> jax.Array:
        """(..., 3, 6) per-variable terms, >= 0; the objective is their sum."""
        if self.name in COUPLED_PROBLEMS:
            return _coupled_local_costs(self.name, x)
        c = jnp.asarray(_targets(), dtype=x.dtype)
        if self.name == "separable-sphere":
            return (x - c) ** 2
        if self.name == "separable-rastrigin":
            d = x - c
            return 0.1 * (1.0 - jnp.cos(6.0 * math.pi * d)) + d**2
        first = _ANCHOR * (x[..., :1, :] - c[:1]) ** 2
        rest = (x[..., 1:, :] - _link(self.name, x[..., :-1, :])) ** 2
        return jnp.concatenate([first, rest], axis=-2)

    def cost(self, x: jax.Array) -> jax.Array:
        return jnp.sum(self.local_costs(x), axis=(-2, -1))

    def population_cost_and_aux(self, batch: jax.Array) -> tuple[jax.Array, dict]:
        """(N, 3, 6) -> fitness (N,) and the EDA_Q reward inputs."""
        x = jnp.asarray(batch).astype(float_dtype())
        local = self.local_costs(x)
        aux = {"local_cost": local, "global_cost": jnp.sum(local, axis=-1)}
        return jnp.sum(local, axis=(-2, -1)), aux

    def population_cost(self, batch: jax.Array) -> jax.Array:
        return self.population_cost_and_aux(batch)[0]

    def evaluate(self, key_poses: jax.Array) -> dict:
        """The cost of one point, for ``optimize``'s report."""
        return {"cost": float(self.cost(jnp.asarray(key_poses, dtype=float_dtype())))}


SYNTHETIC_PROBLEMS = (
    "separable-sphere",
    "separable-rastrigin",
    "chain-shift",
    "chain-mirror",
    "chain-deceptive",
)
COUPLED_PROBLEMS = ("chain-rosenbrock", "chain-ellipsoid")


def grid_optimum(name: str, num_levels: int = 20) -> float:
    """The lowest cost on the level grid (exact: dynamic programming per variable).

    Every problem is a sum over variables j of a chain along i, so the grid
    minimum is a shortest path per j over num_levels states (so
    ``SYNTHETIC_PROBLEMS`` only: the coupled problems mix the variables).
    """
    if name not in SYNTHETIC_PROBLEMS:
        raise ValueError(
            f"grid_optimum: name = {name!r}: must be one of {', '.join(SYNTHETIC_PROBLEMS)}"
        )
    problem = SyntheticProblem(name)
    levels = np.linspace(0.0, 1.0, num_levels)
    total = 0.0
    for j in range(SHAPE[1]):
        best = np.zeros(num_levels)  # cheapest chain ending at each level
        for i in range(SHAPE[0]):
            x = np.zeros((num_levels, num_levels, *SHAPE))
            # evaluate the (prev, cur) pair's term by placing them in a point
            x[:, :, i, j] = levels[None, :]
            if i > 0:
                x[:, :, i - 1, j] = levels[:, None]
            terms = np.asarray(problem.local_costs(jnp.asarray(x, dtype=jnp.float32)))[..., i, j]
            best = terms[0] if i == 0 else np.min(best[:, None] + terms, axis=0)
        total += float(np.min(best))
    return total
