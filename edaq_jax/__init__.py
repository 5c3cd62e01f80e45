"""edaq_jax: EDA_Q biped gait generation and optimisation in JAX.

Stages, each importing only from the ones before: model -> gait -> dynamics
-> cost -> problem -> strategies -> optimization (fused runs) -> outputs.
"""

from edaq_jax._version import __version__
from edaq_jax.cost import CONSTRAINTS, DENSE_CONSTRAINTS, CostWeights, GaitReport, evaluate_gait
from edaq_jax.gait import GaitSpec
from edaq_jax.gradient import (
    Budget,
    HybridResult,
    RefineResult,
    count_budget,
    forward_value_and_grad,
    gradient_cost_ratio,
    hybrid,
    population_value_and_grad,
    refine,
)
from edaq_jax.mjcf import to_mjcf
from edaq_jax.model import JOINT_NAMES, BipedModel
from edaq_jax.optimization import OptimizeResult, optimize
from edaq_jax.problem import GaitProblem
from edaq_jax.strategies import EDAQ, UMDA, EDAQReading, GaussianEDA, RandomSearch
from edaq_jax.sweeps import SweepResult, merge_results, optimize_sweep, plan_sweep, process_runs

__all__ = [
    "CONSTRAINTS",
    "DENSE_CONSTRAINTS",
    "EDAQ",
    "EDAQReading",
    "UMDA",
    "BipedModel",
    "Budget",
    "HybridResult",
    "RefineResult",
    "CostWeights",
    "GaitProblem",
    "GaitReport",
    "GaitSpec",
    "GaussianEDA",
    "JOINT_NAMES",
    "OptimizeResult",
    "RandomSearch",
    "SweepResult",
    "count_budget",
    "evaluate_gait",
    "forward_value_and_grad",
    "gradient_cost_ratio",
    "hybrid",
    "population_value_and_grad",
    "merge_results",
    "optimize",
    "optimize_sweep",
    "plan_sweep",
    "process_runs",
    "refine",
    "to_mjcf",
    "__version__",
]
