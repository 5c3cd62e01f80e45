"""The search's own work against the cost's, per strategy (issue 32).

For each strategy at population N (16) over L lanes, in one process, in
the default float, interleaved rounds (medians):

- ``whole``: G generations (ask, ``population_cost_and_aux``, tell) in one
  ``lax.scan`` per lane, vmapped over the lanes, with the history returned
  (what a sweep records);
- ``bare`` (with ``bare``): the same, returning only each lane's best
  cost (the issue's bare ``jax.vmap`` over ``optimize(...).best_cost``);
- ``search``: ask and tell alone, the cost replaced by a fixed fitness and
  aux (one real evaluation of the first population), history returned;
- ``cost``: ``population_cost_and_aux`` alone on the L * N gaits of one
  generation, one call, returning the fitness and the aux entries the
  strategy's ``tell`` reads (found by tracing it; the rest, e.g. the
  violation under penalty selection, XLA drops from ``whole`` too).

``measure`` returns each per generation, the search's share of the whole
and the rate of the whole relative to the cost alone, t(cost) / t(whole)
(the issue's goal: at least 0.5 for EDA_Q, 0.8 for UMDA); ``parts`` adds,
for each EDA_Q reading, the parts of one generation timed separately (one
vmapped call each, on a state after G generations): ask, the selection and
rewards, the table update with eq. (14), the metrics.  Used by
``experiments/search_overhead.py`` (the table in docs/performance.md) and
by ``python -m edaq_jax.bench`` (its search-work rows).
"""

from __future__ import annotations

import os
import sys
import time

import jax
import numpy as np
from tqdm import tqdm

from edaq_jax.biped.problem import GaitProblem
from edaq_jax.biped.problem import population_cost_and_aux as bare_cost_and_aux
from edaq_jax.search.fused import init_run, step
from edaq_jax.search.strategy_setup import make_strategy
from edaq_jax.strategies import base
from edaq_jax.strategies import edaq as edaq_module

__all__ = ["DEFAULT_STRATEGIES", "KINDS", "STRATEGY_NAMES", "measure"]

STRATEGY_NAMES = (
    *(f"edaq:{name}" for name in edaq_module.READINGS),
    "edaq_chain",
    "umda",
    "cmaes",
    "snes",
)
DEFAULT_STRATEGIES = ("edaq:literal", "edaq:pooled", "edaq_chain", "umda", "cmaes", "snes")
KINDS = ("whole", "bare", "search", "cost")


class _ReadKeys(dict):
    """A dict that records the keys read with ``[]``."""

    def __init__(self, *args):
        super().__init__(*args)
        self.read = set()

    def __getitem__(self, key):
        self.read.add(key)
        return super().__getitem__(key)


def _keys_read(strategy, params, carry, population, fitness, aux) -> tuple[str, ...]:
    """The aux entries ``strategy.tell`` reads (traced once, on one lane)."""
    lane = jax.tree.map(lambda x: x[0], (carry.state, carry.key, population, fitness, aux))
    state, key, pop, f, a = lane
    recorder = _ReadKeys(a)
    jax.eval_shape(lambda: strategy.tell(key, pop, f, state, params, aux=recorder))
    return tuple(sorted(recorder.read))


def _programs(strategy, problem, keys, generations: int, bare: bool, costs: dict) -> dict:
    """The jitted programs of one strategy, and their arguments (``costs``: the
    cost programs compiled so far, by the aux keys they return)."""
    params = strategy.default_params()
    carry = jax.jit(jax.vmap(lambda k: init_run(strategy, problem, k, params)))(keys)
    lanes, n = keys.shape[0], strategy.population_size
    population, _ = jax.vmap(lambda s, k: strategy.ask(k, s, params))(carry.state, keys)
    fitness, aux = jax.jit(jax.vmap(lambda x: bare_cost_and_aux(problem, x)))(population)

    def lane_scan(body, c):
        return jax.lax.scan(body, c, None, length=generations)

    def whole_body(c, _):
        return step(strategy, problem, c, params)

    def search_body(fixed):
        f, a = fixed

        def body(c, _):
            nxt, ask_key, tell_key = jax.random.split(c.key, 3)
            pop, state = strategy.ask(ask_key, c.state, params)
            state, metrics = strategy.tell(tell_key, pop, f, state, params, aux=a)
            return type(c)(state=state, key=nxt), metrics

        return body

    whole = jax.jit(jax.vmap(lambda c: lane_scan(whole_body, c)))
    search = jax.jit(jax.vmap(lambda c, f, a: lane_scan(search_body((f, a)), c)))
    read = _keys_read(strategy, params, carry, population, fitness, aux)
    if read not in costs:
        costs[read] = jax.jit(
            lambda x: (lambda f, a: (f, {k: a[k] for k in read}))(*bare_cost_and_aux(problem, x))
        )
    flat = population.reshape((lanes * n,) + population.shape[2:])
    programs = {
        "whole": (whole, (carry,)),
        "search": (search, (carry, fitness, aux)),
        "cost": (costs[read], (flat,)),
    }
    if bare:
        best = jax.jit(jax.vmap(lambda c: lane_scan(whole_body, c)[0].state.best_cost))
        programs["bare"] = (best, (carry,))
    return programs, (carry, population, fitness, aux, params)


def _edaq_parts(strategy, fixed) -> dict:
    """One generation of EDA_Q in parts, each a vmapped function of fixed inputs."""
    carry, population, fitness, aux, params = fixed
    reading = strategy.reading
    nd = strategy.num_levels

    def ask(state, key):
        return strategy.ask(key, state, params)[0]

    def select_and_reward(state, f, a):
        f, finite = base.sanitize_fitness(f, strategy.population_size)
        elite, valid = base.select_elites(f, finite, strategy.num_elites)
        local, glob = edaq_module._reward_inputs(a, *state.levels.shape)
        levels = state.levels[elite]
        reward = edaq_module.edaq_rewards(
            local[elite],
            glob[elite],
            valid,
            params,
            fitness=f[elite],
            reading=reading,
            shape=levels.shape,
        )
        return levels, reward, valid

    def update(state, levels, reward, valid):
        dtype = reward.dtype
        alpha, gamma = params.alpha.astype(dtype), params.gamma.astype(dtype)
        first = edaq_module._pbil_step(
            state.first_pose_marginal, levels[:, 0], reward[:, 0], valid, alpha, nd
        )
        first = base.normalize_distribution(first, params.epsilon)
        s, a = levels[:, :-1], levels[:, 1:]
        target = reward[:, 1:] + gamma * edaq_module._bootstrap_value(state, a, reading.bootstrap)
        if reading.update == "entry":
            t = edaq_module._entry_update(state.transfer_table, s, a, target, valid, alpha)
            t = base.normalize_distribution(t, params.epsilon, sanitize=False)
        else:  # "pooled" ("independent" has no table update: no such part is timed)
            t = edaq_module._pooled_update(
                state.transfer_table, s, a, target, valid, alpha, reading.prior
            )
            t = base.normalize_distribution(t, params.epsilon)
        return first, t, edaq_module.propagate_marginals(first, t)

    def metrics(state, pop, f, a):
        f, finite = base.sanitize_fitness(f, strategy.population_size)
        _, m = base.finish_generation(state, pop, f, finite, a, base.mean_entropy(state.marginals))
        m["transfer_entropy"] = base.conditional_entropy(state.marginals, state.transfer_table)
        return m

    state = carry.state
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(carry.key)
    levels, reward, valid = jax.jit(jax.vmap(select_and_reward))(state, fitness, aux)
    parts = {
        "ask": (jax.jit(jax.vmap(ask)), (state, keys)),
        "select + rewards": (jax.jit(jax.vmap(select_and_reward)), (state, fitness, aux)),
        "metrics": (jax.jit(jax.vmap(metrics)), (state, population, fitness, aux)),
        "tell (all)": (
            jax.jit(jax.vmap(lambda s, p, f, a: strategy.tell(None, p, f, s, params, aux=a))),
            (state, population, fitness, aux),
        ),
    }
    if reading.update != "independent":
        parts["table update + eq. (14)"] = (
            jax.jit(jax.vmap(update)),
            (state, levels, reward, valid),
        )
    return parts


def _time(fn, args) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def measure(
    strategies=DEFAULT_STRATEGIES,
    lanes: int = 10_000,
    population: int = 16,
    generations: int = 4,
    repeats: int = 5,
    parts: bool = False,
    bare: bool = False,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """Per strategy: the median seconds per generation of each of ``KINDS`` (and,
    with ``parts``, of each EDA_Q part), measured in interleaved rounds."""
    problem = GaitProblem.paper()
    keys = jax.random.split(jax.random.key(seed), lanes)
    programs, part_programs, costs = {}, {}, {}
    bar = tqdm(
        total=len(strategies) + repeats,
        desc="search_overhead",
        unit="step",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    for name in strategies:
        bar.set_postfix_str(f"compile: {name}")
        strategy = make_strategy(name, problem, population, min(4, population - 1))
        progs, fixed = _programs(strategy, problem, keys, generations, bare, costs)
        programs[name] = progs
        if parts and name.startswith("edaq:"):
            part_programs[name] = _edaq_parts(strategy, fixed)
        for fn, args in [*progs.values(), *part_programs.get(name, {}).values()]:
            jax.block_until_ready(fn(*args))  # compile and warm
        bar.update(1)
    times = {name: {kind: [] for kind in programs[name]} for name in strategies}
    part_times = {name: {p: [] for p in ps} for name, ps in part_programs.items()}
    bar.set_postfix_str("timing")
    for _ in range(repeats):  # interleaved: load changes hit every program alike
        for name in strategies:
            for kind, (fn, args) in programs[name].items():
                per = 1 if kind == "cost" else generations
                times[name][kind].append(_time(fn, args) / per)
            for part, (fn, args) in part_programs.get(name, {}).items():
                part_times[name][part].append(_time(fn, args))
        bar.update(1)
    bar.close()
    med = lambda ts: float(np.median(ts))  # noqa: E731
    rows = []
    for name in strategies:
        t = {kind: med(ts) for kind, ts in times[name].items()}
        rows.append(
            {
                "strategy": name,
                **{f"{kind}_s": v for kind, v in t.items()},
                "search_share": 1.0 - t["cost"] / t["whole"],
                "rate_vs_cost": t["cost"] / t["whole"],
                "bare_rate_vs_cost": t["cost"] / t["bare"] if "bare" in t else None,
                "parts_s": {p: med(ts) for p, ts in part_times.get(name, {}).items()},
            }
        )
    return {
        "lanes": lanes,
        "population": population,
        "generations": generations,
        "repeats": repeats,
        "load": os.getloadavg(),
        "rows": rows,
    }
