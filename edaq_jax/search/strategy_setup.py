"""The strategies of a run, built from its ``RunConfig``, and the settings they use.

``make_strategy`` is the one constructor of a strategy by name (the run, the
sweep and the experiments use it); ``build_runs`` gives the main strategy
and, with ``compare``, UMDA, all on one problem object; ``strategy_settings``
lists every setting a strategy runs with (result.json records it);
``check_settings_used`` refuses a setting given explicitly that no strategy
of the run uses.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from edaq_jax.biped.problem import GaitProblem
from edaq_jax.io.config import ConfigError
from edaq_jax.io.run_settings import COMPARE_STRATEGY, STRATEGIES, RunConfig, build_problem
from edaq_jax.strategies import CMAES, EDAQ, SNES, UMDA, EDAQChain, GaussianEDA, RandomSearch

__all__ = [
    "STRATEGY_SETTINGS",
    "RunSetup",
    "build_runs",
    "build_strategy",
    "make_strategy",
    "check_settings_used",
    "strategy_settings",
    "static_settings",
]


def make_strategy(
    name: str,
    problem: Any,
    population_size: int = 16,
    num_elites: int = 4,
    num_levels: int = 20,
    *,
    variant: str | None = None,
    constraint_handling: str | None = None,
    regrid_every: int | None = None,
) -> Any:
    """The strategy ``name`` (one of ``STRATEGIES``, or ``"edaq:<variant>"``): the
    one constructor behind the run, the sweep and the experiments.

    Sizes and settings a strategy does not have are ignored (random search,
    CMA-ES and SNES: elites and levels; the Gaussian EDA and EDAQChain:
    levels; random search: constraint handling; only EDA_Q and UMDA regrid).
    None leaves a setting at the strategy's default.

    Raises:
      ValueError: an unknown name, or sizes the strategy refuses.
    """
    base, colon, named = name.partition(":")
    if colon and base != "edaq":
        raise ValueError(f"strategy = {name!r}: must be one of {', '.join(STRATEGIES)}")
    handling = {} if constraint_handling is None else {"constraint_handling": constraint_handling}
    grid = {} if regrid_every is None else {"regrid_every": regrid_every}
    n, nb, nd = population_size, num_elites, num_levels
    if base == "edaq":
        reading = named if colon else variant
        reading = {} if reading is None else {"variant": reading}
        return EDAQ.from_problem(problem, n, nb, nd, **reading, **handling, **grid)
    if base == "umda":
        return UMDA.from_problem(problem, n, nb, nd, **handling, **grid)
    if base == "gaussian":
        return GaussianEDA.from_problem(problem, n, nb, **handling)
    if base == "random":
        return RandomSearch.from_problem(problem, n)
    if base == "edaq_chain":
        return EDAQChain.from_problem(problem, n, nb, **handling)
    if base == "cmaes":
        return CMAES.from_problem(problem, n, **handling)
    if base == "snes":
        return SNES.from_problem(problem, n, **handling)
    raise ValueError(f"strategy = {name!r}: must be one of {', '.join(STRATEGIES)}")


def build_strategy(name: str, problem: GaitProblem, config: RunConfig) -> tuple[Any, Any]:
    """(strategy, params) for ``name`` with the config's sizes and hyperparameters
    (``make_strategy``; a refusal as the ``ConfigError`` of the field ``strategy``).

    ``alpha`` sets every strategy's learning rate that has one; ``gamma``,
    ``w_f`` and ``w_g`` are EDA_Q's.
    """
    if name not in STRATEGIES:
        raise ConfigError("strategy", name, f"one of {', '.join(STRATEGIES)}")
    try:
        strategy = make_strategy(
            name,
            problem,
            config.population_size,
            config.num_elites,
            config.num_levels,
            variant=config.edaq_variant,
            constraint_handling=config.constraint_handling,
            regrid_every=config.regrid_every,
        )
    except ValueError as exc:
        raise ConfigError("strategy", name, "valid sizes", reason=str(exc)) from None
    params = strategy.default_params()
    changes = {}
    for field in ("alpha", "gamma", "w_f", "w_g"):
        if hasattr(params, field):
            old = getattr(params, field)
            changes[field] = jnp.asarray(getattr(config, field), dtype=jnp.asarray(old).dtype)
    return strategy, dataclasses.replace(params, **changes) if changes else params


# RunConfig fields that only some strategies use: Params fields (alpha, gamma,
# w_f, w_g) or static settings (num_elites, num_levels, EDA_Q's variant).
STRATEGY_SETTINGS = (
    "num_elites",
    "num_levels",
    "alpha",
    "gamma",
    "w_f",
    "w_g",
    "edaq_variant",
    "constraint_handling",
    "regrid_every",
)

# A RunConfig field named differently on the strategy.
_STRATEGY_FIELD = {"edaq_variant": "variant"}


def strategy_settings(strategy: Any, params: Any) -> dict[str, Any]:
    """Every setting a strategy runs with: its static settings and every Params field.

    Returns ``{"settings": {name: int or str}, "parameters": {name: float}}``
    (sizes, constraint handling, EDA_Q's variant; the bounds are the problem's
    and are left out), and for EDA_Q and EDA_Q chain ``"reading"``: the
    reading's fields (``EDAQReading``, docs/edaq.md); EDA_Q's epsilon and the Gaussian EDA's
    init_std and std_floor appear here although no flag sets them.
    """
    parameters = {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(params)}
    static = static_settings(strategy)
    out = {"settings": static.pop("settings"), "parameters": parameters}
    return out | static


def static_settings(strategy: Any) -> dict[str, Any]:
    """``strategy_settings`` without the Params: ``{"settings": ...}`` and, for EDA_Q
    and EDA_Q chain, ``"reading"``. Plain Python, no JAX computation, so a sweep can
    record it before ``jax.distributed.initialize`` (which must come first)."""
    settings = {
        f.name: getattr(strategy, f.name)
        for f in dataclasses.fields(strategy)
        if isinstance(getattr(strategy, f.name), (bool, int, float, str))
    }
    out: dict[str, Any] = {"settings": settings}
    reading = getattr(strategy, "reading", None)
    if dataclasses.is_dataclass(reading):
        # EDA_Q's reading by name is in settings; its four choices spelled out here,
        # so an output says what it ran even where the name's meaning changes.
        out["reading"] = dataclasses.asdict(reading)
    return out


def check_settings_used(config: RunConfig, explicit: set[str]) -> None:
    """Refuse a setting given explicitly that no strategy of the run uses.

    ``--strategy gaussian --gamma 0.5`` would otherwise be accepted and ignored
    (the sweep command line refuses the same, docs/sweeps.md).
    """
    given = [f for f in STRATEGY_SETTINGS if f in explicit]
    if not given:
        return
    problem = build_problem(config)
    names = [config.strategy] + ([COMPARE_STRATEGY] if config.compare else [])
    uses = {}
    for name in STRATEGIES:
        settings = strategy_settings(*build_strategy(name, problem, config))
        uses[name] = set(settings["settings"]) | set(settings["parameters"])
    for field in given:
        attribute = _STRATEGY_FIELD.get(field, field)
        if any(attribute in uses[name] for name in names):
            continue
        have = [name for name in STRATEGIES if attribute in uses[name]]
        run = " and ".join(names)
        raise ConfigError(
            field,
            getattr(config, field),
            f"omit it, or a strategy that uses it ({', '.join(have)})",
            reason=f"strategy {run} does not use {field}",
        )


@dataclasses.dataclass(frozen=True)
class RunSetup:
    """One strategy run of an experiment: what ``run_experiment`` iterates.

    Attributes:
      name: the strategy's key in ``STRATEGIES``.
      strategy, params: from ``build_strategy``.
      problem: shared by all runs of the experiment.
    """

    name: str
    strategy: Any
    params: Any
    problem: GaitProblem


def build_runs(config: RunConfig) -> dict[str, RunSetup]:
    """The main run and, with ``compare``, the UMDA run; all on one problem object."""
    problem = build_problem(config)
    names = [config.strategy] + ([COMPARE_STRATEGY] if config.compare else [])
    return {name: RunSetup(name, *build_strategy(name, problem, config), problem) for name in names}
