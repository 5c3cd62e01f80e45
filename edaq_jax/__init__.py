"""edaq_jax: EDA_Q biped gait generation and optimisation in JAX."""

from edaq_jax.cost import CONSTRAINTS, CostWeights, GaitReport, evaluate_gait
from edaq_jax.gait import GaitSpec
from edaq_jax.model import JOINT_NAMES, BipedModel
from edaq_jax.problem import GaitProblem

__all__ = [
    "CONSTRAINTS",
    "BipedModel",
    "CostWeights",
    "GaitProblem",
    "GaitReport",
    "GaitSpec",
    "JOINT_NAMES",
    "evaluate_gait",
]
