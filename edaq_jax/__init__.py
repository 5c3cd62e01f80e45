"""edaq_jax: EDA_Q biped gait generation and optimisation in JAX.

Stages, each importing only from the ones before: model -> gait -> dynamics
-> cost -> problem -> strategies -> optimization (fused runs) -> outputs.

The names below are imported on first use (PEP 562), so ``import edaq_jax``
does not import JAX: a command line (``python -m edaq_jax.run``) can take
SIGINT and SIGTERM before the seconds JAX takes to import.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

# name -> the submodule that defines it (the version too: reading the installed
# metadata takes a moment)
_LAZY = {
    "__version__": "_version",
    "CONSTRAINTS": "biped.cost",
    "DENSE_CONSTRAINTS": "biped.cost",
    "CostWeights": "biped.cost",
    "GaitReport": "biped.cost",
    "evaluate_gait": "biped.cost",
    "GaitSpec": "biped.gait",
    "Budget": "search.hybrid",
    "HybridResult": "search.hybrid",
    "RefineResult": "search.refine",
    "count_budget": "search.hybrid",
    "forward_value_and_grad": "search.gradient",
    "gradient_cost_ratio": "search.hybrid",
    "hybrid": "search.hybrid",
    "population_value_and_grad": "search.gradient",
    "refine": "search.refine",
    "to_mjcf": "biped.mjcf",
    "JOINT_NAMES": "biped.model",
    "BipedModel": "biped.model",
    "OptimizeResult": "search.fused",
    "optimize": "search.fused",
    "GaitProblem": "biped.problem",
    "CMAES": "strategies",
    "EDAQ": "strategies",
    "EDAQChain": "strategies",
    "UMDA": "strategies",
    "EDAQReading": "strategies",
    "GaussianEDA": "strategies",
    "RandomSearch": "strategies",
    "SNES": "strategies",
    "SweepResult": "search.sweeps",
    "merge_results": "search.sweeps",
    "optimize_sweep": "search.sweeps",
    "plan_sweep": "search.sweeps",
    "process_runs": "search.sweeps",
    "enable_compile_cache": "io.compile_cache",
}

if TYPE_CHECKING:  # what static tools see: the eager imports
    from edaq_jax._version import __version__
    from edaq_jax.biped.cost import (
        CONSTRAINTS,
        DENSE_CONSTRAINTS,
        CostWeights,
        GaitReport,
        evaluate_gait,
    )
    from edaq_jax.biped.gait import GaitSpec
    from edaq_jax.biped.mjcf import to_mjcf
    from edaq_jax.biped.model import JOINT_NAMES, BipedModel
    from edaq_jax.biped.problem import GaitProblem
    from edaq_jax.io.compile_cache import enable_compile_cache
    from edaq_jax.search.fused import OptimizeResult, optimize
    from edaq_jax.search.gradient import forward_value_and_grad, population_value_and_grad
    from edaq_jax.search.hybrid import (
        Budget,
        HybridResult,
        count_budget,
        gradient_cost_ratio,
        hybrid,
    )
    from edaq_jax.search.refine import RefineResult, refine
    from edaq_jax.search.sweeps import (
        SweepResult,
        merge_results,
        optimize_sweep,
        plan_sweep,
        process_runs,
    )
    from edaq_jax.strategies import (
        CMAES,
        EDAQ,
        SNES,
        UMDA,
        EDAQChain,
        EDAQReading,
        GaussianEDA,
        RandomSearch,
    )


#: XLA:CPU's multi-output fusion, asked for in ``XLA_FLAGS`` (below).
_XLA_CPU_MULTI_OUTPUT_FUSION = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion"


def _xla_cpu_flags(environ: Any = os.environ) -> None:
    """Ask XLA:CPU for multi-output fusion where ``EDAQ_JAX_XLA_FLAGS=1``, before JAX starts.

    Without it, XLA's CPU fusion copies each shared intermediate of the
    fused gradient's reverse pass into every loop that reads it, or stores
    it (about 85 loops); with it, the whole per-sample reverse pass is one
    loop that computes each value once: the gradient's program compiles in
    about half the time and runs about twice as fast at population 4,096,
    while the population cost's single loop runs as before
    (docs/performance.md, "Multi-output fusion").

    Opt-in: it changes every XLA:CPU program of the process (the user's
    too) at float32 rounding, the documented results were measured
    without it, and XLA (jax 0.10.2) aborts the process compiling some
    programs with it: a vmapped ``optax.scale_by_lbfgs`` in a loop fails a
    check in its indexing analysis (docs/performance.md; ``refine`` avoids
    that form, a user's own program may not).  XLA reads ``XLA_FLAGS``
    when JAX first starts a backend, so this takes effect only where
    ``edaq_jax`` is imported before any JAX computation ran.  Left alone
    where ``XLA_FLAGS`` already sets ``xla_backend_extra_options`` (XLA
    keeps one value for it).
    """
    flags = environ.get("XLA_FLAGS", "")
    if environ.get("EDAQ_JAX_XLA_FLAGS", "0") != "1" or "xla_backend_extra_options" in flags:
        return
    environ["XLA_FLAGS"] = f"{flags} {_XLA_CPU_MULTI_OUTPUT_FUSION}".strip()


_xla_cpu_flags()


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f"edaq_jax.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    try:  # a submodule: edaq_jax.search after a bare ``import edaq_jax``
        return importlib.import_module(f"edaq_jax.{name}")
    except ModuleNotFoundError as exc:
        if exc.name != f"edaq_jax.{name}":
            raise
        raise AttributeError(f"module 'edaq_jax' has no attribute {name!r}") from None


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "CONSTRAINTS",
    "DENSE_CONSTRAINTS",
    "CMAES",
    "EDAQ",
    "EDAQChain",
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
    "SNES",
    "SweepResult",
    "count_budget",
    "enable_compile_cache",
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
