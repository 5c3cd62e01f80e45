"""Search strategies: EDA_Q (the paper's method, discrete and continuous), its
baselines and its peers (CMA-ES, SNES).

All share the evosax-style functional shape ``init / ask / tell`` on
immutable configuration (see ``base.Strategy``).
"""

from edaq_jax.strategies.base import METRIC_NAMES, Strategy
from edaq_jax.strategies.cmaes import CMAES, CMAESParams, CMAESState
from edaq_jax.strategies.edaq import (
    EDAQ,
    READINGS,
    EDAQParams,
    EDAQReading,
    EDAQState,
    edaq_rewards,
    propagate_marginals,
)
from edaq_jax.strategies.edaq_chain import EDAQChain, EDAQChainParams, EDAQChainState
from edaq_jax.strategies.gaussian import GaussianEDA, GaussianEDAParams, GaussianEDAState
from edaq_jax.strategies.random_search import (
    RandomSearch,
    RandomSearchParams,
    RandomSearchState,
)
from edaq_jax.strategies.snes import SNES, SNESParams, SNESState
from edaq_jax.strategies.umda import UMDA, UMDAParams, UMDAState

__all__ = [
    "CMAES",
    "CMAESParams",
    "CMAESState",
    "EDAQ",
    "EDAQChain",
    "EDAQChainParams",
    "EDAQChainState",
    "EDAQParams",
    "EDAQState",
    "GaussianEDA",
    "GaussianEDAParams",
    "GaussianEDAState",
    "METRIC_NAMES",
    "RandomSearch",
    "RandomSearchParams",
    "RandomSearchState",
    "SNES",
    "SNESParams",
    "SNESState",
    "Strategy",
    "UMDA",
    "UMDAParams",
    "UMDAState",
    "EDAQReading",
    "READINGS",
    "edaq_rewards",
    "propagate_marginals",
]
