"""The benchmark's measurements and outputs; the command is ``python -m edaq_jax.bench``.

Measures in one process, after warm-up, as medians of repeats (the list is
``edaq_jax.bench``'s help): population-cost throughput, the sin/cos floor,
the NumPy reference, a fused paper-size run, value-and-gradient, sweeps, the
sweep command against the bare vmap (the command in child processes, as a
user starts it), and EDA_Q's ask + tell against evosax CMA-ES.  ``run_bench`` returns the
bench.json dictionary; ``write_outputs`` writes bench.json, bench.md and
throughput.png.  Speed is shown, never asserted in tests.

One concept (the bench: each measurement beside the bench.json row it fills,
with the memory and size bounds checked before any of them runs), so one
module over 500 lines.
"""

from __future__ import annotations

import functools
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "POPULATIONS_FULL",
    "POPULATIONS_QUICK",
    "MAX_REPEATS",
    "SWEEP_BATCH",
    "SEARCH_WORK_FULL",
    "SEARCH_WORK_QUICK",
    "SEARCH_WORK_QUICK_STRATEGIES",
    "SWEEP_PHASES",
    "bench_search_work",
    "bench_sweep_command",
    "check_sizes",
    "machine",
    "markdown_table",
    "plot_throughput",
    "run_bench",
    "write_outputs",
]

POPULATIONS_FULL = (16, 256, 4096, 65536)
POPULATIONS_QUICK = (16, 256, 4096)
# Lanes vmapped together in the sweep measurement (optimize_sweep's
# batch_size): about 2x faster than one lane at a time on this CPU and
# no faster beyond (docs/performance.md).
SWEEP_BATCH = 100
# --repeats above this is refused: a row's time is its median over the repeats,
# whose error shrinks as 1/sqrt(repeats) (at 100 it is within ~10% of the run
# to run noise docs/performance.md reports), while the bench's time grows with
# them: the full bench's 7 repeats take about 20 minutes on a CPU.
MAX_REPEATS = 100
# The search-work rows' sizes (lanes of population 16, generations per scan):
# the full bench's are docs/performance.md's table's; --quick keeps them cheap,
# and measures the three (EDA_Q's default reading, UMDA, CMA-ES), as
# each strategy's programs take tens of seconds to compile.
SEARCH_WORK_FULL = (2000, 4)
SEARCH_WORK_QUICK = (256, 2)
SEARCH_WORK_QUICK_STRATEGIES = ("edaq:pooled", "umda", "cmaes")


def _median_loop_check() -> None:
    from edaq_jax.cli.common import check_stop

    check_stop()  # a safe point: between two timed calls, never inside JAX


def _median_time(fn: Callable[[], Any], repeats: int, min_time_s: float = 0.0) -> float:
    """Median wall time of ``fn()`` (which must block) over ``repeats`` calls."""
    times = []
    start = time.perf_counter()
    while len(times) < repeats or (time.perf_counter() - start < min_time_s and len(times) < 50):
        _median_loop_check()
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _gaits(problem, n: int, dtype, seed: int = 0):
    import jax

    return jax.random.uniform(
        jax.random.key(seed), (n, 3, 6), dtype=dtype, minval=problem.lower, maxval=problem.upper
    )


def bench_throughput(problem, populations, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    out: dict[str, dict[str, float]] = {}
    for dtype in (jnp.float32, jnp.float64):
        name = jnp.dtype(dtype).name
        out[name] = {}
        with _x64(dtype == jnp.float64):
            for n in populations:
                x = _gaits(problem, n, dtype)
                jax.block_until_ready(problem.population_cost(x))  # compile + warm-up
                t = _median_time(
                    lambda x=x: jax.block_until_ready(problem.population_cost(x)), repeats, 0.5
                )
                out[name][str(n)] = n / t
    return out


class _x64:
    """Float64 enabled inside the block (float64 on request), restored after."""

    def __init__(self, enable: bool) -> None:
        self.enable = enable

    def __enter__(self) -> None:
        import jax

        self.previous = jax.config.jax_enable_x64
        jax.config.update("jax_enable_x64", self.enable or self.previous)

    def __exit__(self, *exc: Any) -> None:
        import jax

        jax.config.update("jax_enable_x64", self.previous)


def gait_transcendentals(problem) -> float:
    """XLA's count of transcendentals in one gait's cost (float32): the floor's divisor."""
    import jax
    import jax.numpy as jnp

    from edaq_jax.biped.problem import gait_report

    one = jnp.asarray((problem.lower + problem.upper) / 2, jnp.float32)
    analysis = jax.jit(lambda k: gait_report(problem, k).cost).lower(one).cost_analysis()
    if isinstance(analysis, list):
        analysis = analysis[0]
    return float(analysis.get("transcendentals", 0.0))


def bench_floor(problem, population: int, repeats: int) -> dict:
    """sin+cos rate of XLA here, the transcendental count of one gait, and the fraction reached.

    The sin+cos kernel and the population cost (at ``population``) are
    warmed up alike and then timed alternately, and the fraction of the
    floor comes from the medians of those interleaved calls, so a change of
    the machine's load between two separate measurements cannot push it
    above what the code reaches.
    """
    import jax
    import jax.numpy as jnp

    from edaq_jax.search import hybrid

    v = jnp.linspace(-3.0, 3.0, 1 << 22, dtype=jnp.float32)
    sincos = jax.jit(lambda v: jnp.sin(v) + jnp.cos(v))
    x = _gaits(problem, population, jnp.float32)
    sincos(v).block_until_ready()
    jax.block_until_ready(problem.population_cost(x))
    t_sincos, t_cost = hybrid.interleaved_medians(
        (lambda: sincos(v), lambda: problem.population_cost(x)), repeats, min_time_s=1.0
    )
    per_s = 2 * v.size / t_sincos
    count = gait_transcendentals(problem)
    floor = per_s / count if count else float("nan")
    return {
        "sincos_per_s": per_s,
        "transcendentals_per_gait": count,
        "floor_evals_per_s": floor,
        "floor_population": int(population),
        "floor_fraction": population / t_cost / floor,
    }


def bench_gradient(problem, populations, repeats: int) -> dict:
    """Value-and-gradient of the population cost against the cost itself, per population."""
    import jax
    import jax.numpy as jnp

    from edaq_jax.search import gradient, hybrid

    out: dict[str, Any] = {
        "grad_populations": [int(n) for n in populations],
        "grad_compile_s": {},
        "grad_ratio": {},
        "grad_evals_per_s": {},
    }
    for n in populations:
        x = _gaits(problem, n, jnp.float32)
        jax.block_until_ready(problem.population_cost(x))  # the cost's compile + warm-up
        # A fresh jit: its first call compiles this population's program here.
        # The program population_value_and_grad runs for this problem
        # (without the impact branch where its weight is 0).
        fn = jax.jit(
            functools.partial(
                gradient._population_value_and_grad,
                impact_branch=gradient.impact_branch(problem),
            )
        )
        on_device = jax.tree.map(jnp.asarray, problem)
        t = time.perf_counter()
        jax.block_until_ready(fn(on_device, x))
        first = time.perf_counter() - t
        cost_s, grad_s = hybrid.interleaved_medians(
            (functools.partial(problem.population_cost, x), functools.partial(fn, on_device, x)),
            repeats,
            min_time_s=0.5,
        )
        out["grad_compile_s"][str(n)] = max(first - grad_s, 0.0)
        out["grad_ratio"][str(n)] = grad_s / cost_s
        out["grad_evals_per_s"][str(n)] = n / grad_s
    out["grad_ratio_flops"] = hybrid.gradient_cost_ratio(problem)
    return out


def bench_violation(population: int, repeats: int) -> dict:
    """Feasibility-first's price: the dense cost with its violation read, over the cost alone.

    ``GaitProblem.dense()`` at one population, float32, the two programs
    interleaved (medians); the violation is what feasibility-first selection
    reads from ``population_cost_and_aux``'s aux.
    """
    import jax
    import jax.numpy as jnp

    import edaq_jax as e
    from edaq_jax.search import hybrid

    problem = e.GaitProblem.dense()
    x = _gaits(problem, population, jnp.float32)
    cost = jax.jit(lambda x: problem.population_cost_and_aux(x)[0])
    both = jax.jit(
        lambda x: (lambda c, aux: (c, aux["violation"]))(*problem.population_cost_and_aux(x))
    )
    jax.block_until_ready((cost(x), both(x)))
    cost_s, both_s = hybrid.interleaved_medians(
        (functools.partial(cost, x), functools.partial(both, x)), repeats, min_time_s=0.5
    )
    return {
        "violation_population": int(population),
        "dense_cost_s": cost_s,
        "dense_cost_violation_s": both_s,
        "violation_ratio": both_s / cost_s,
    }


def bench_numpy(problem, jax_rate: float, num: int) -> dict:
    from edaq_jax.biped.reference_numpy import reference_cost

    x = np.asarray(_gaits(problem, num, np.float32), dtype=np.float64)
    weights = _reference_weights(problem)
    reference_cost(x[0], problem.model, problem.gait, weights)
    t = time.perf_counter()
    for g in x:
        reference_cost(g, problem.model, problem.gait, weights)
    rate = num / (time.perf_counter() - t)
    return {"numpy_evals_per_s": rate, "numpy_ratio": jax_rate / rate}


def _reference_weights(problem) -> dict:
    w = problem.weights
    from edaq_jax.biped.cost import CONSTRAINTS

    return {
        "w_f": float(w.w_f),
        "w_g": float(w.w_g),
        "penalty": {k: float(w.penalty(k)) for k in CONSTRAINTS},
        "impact": float(w.impact),
    }


def bench_paper_run(problem, repeats: int) -> dict:
    import jax

    import edaq_jax as e

    strategy = e.EDAQ.from_problem(problem)
    t = time.perf_counter()
    e.optimize(strategy, problem, jax.random.key(0)).best_cost.block_until_ready()
    first = time.perf_counter() - t
    run = _median_time(
        lambda: e.optimize(strategy, problem, jax.random.key(1)).best_cost.block_until_ready(),
        repeats,
    )
    return {"paper_run_s": run, "compile_s": max(first - run, 0.0)}


class _FreeProblem:
    """Same interface as GaitProblem with a near-free cost: isolates ask + tell."""

    def __init__(self, problem) -> None:
        self.lower, self.upper = problem.lower, problem.upper

    def population_cost_and_aux(self, batch):
        import jax.numpy as jnp

        cost = jnp.sum(batch**2, axis=(1, 2))
        aux = {
            "key_pose_torque_nm": batch,
            "key_pose_zmp_error_m": jnp.sum(batch, axis=2),
            "feasible": cost < 0.0,
        }
        return cost, aux

    def population_cost(self, batch):
        return self.population_cost_and_aux(batch)[0]


def _vmapped_runs(strategy, problem, num_runs: int, num_generations: int):
    """A function running ``num_runs`` paper-size runs in one jitted call.

    The very program ``optimize_sweep(batch_size=SWEEP_BATCH)`` compiles
    (``sweeps._local_lanes``): blocks of lanes vmapped together in a lax.map
    loop, each lane keeping its whole history of metrics.
    """
    import functools

    import jax
    import jax.numpy as jnp

    from edaq_jax.search import sweeps

    batch = math.gcd(num_runs, SWEEP_BATCH)
    body = functools.partial(sweeps._local_lanes, strategy, problem, num_generations, batch)
    params = jax.tree.map(
        lambda x: jnp.broadcast_to(x, (num_runs, *jnp.shape(x))), strategy.default_params()
    )
    seeds = jnp.arange(num_runs, dtype=jnp.uint32)
    fn = jax.jit(body)
    # Every output (best gait, whole history) is waited for, so none is dead code.
    return lambda: jax.block_until_ready(fn(seeds, params))


def bench_sweep(problem, sizes, repeats: int) -> dict:
    import edaq_jax as e

    strategy = e.EDAQ.from_problem(problem)
    out: dict[str, Any] = {}
    for n in sizes:
        runs = _vmapped_runs(strategy, problem, n, 100)
        runs()  # compile
        t = _median_time(runs, repeats)
        free = _vmapped_runs(strategy, _FreeProblem(problem), n, 100)
        free()
        tf = _median_time(free, repeats)
        out[str(n)] = {
            "seconds": t,
            "runs_per_s": n / t,
            "evals_per_s": n * 16 * 100 / t,
            "ask_tell_share": min(tf / t, 1.0),
        }
    return out


# The phases of bench_sweep_command, in the order a sweep passes through them.
SWEEP_PHASES = (
    "planning",
    "trace and compile (cache load)",
    "compiled chunks",
    "host transfer",
    "gait reports of the best gaits",
    "checkpoints",
    "merge",
    "history.npz",
    "summary.json and sweep.csv",
    "figures",
)


def bench_sweep_command(num_runs: int, num_generations: int = 100) -> dict:
    """``python -m edaq_jax.sweep --strategies edaq --seeds R`` against the bare vmap.

    The bare run, in this process: ``jax.jit(jax.vmap(lambda k:
    optimize(EDAQ.from_problem(p, 16, 4, 20), p, k, num_generations=G).best_cost))``
    on ``jax.random.split(key, R)``, timed once after its compile.  The
    command: a child process (``sweep_command_child``) compiles its chunk
    programs into the persistent compilation cache, then another runs the
    command (``--quiet``, into a temporary folder), timed whole from the
    parent (interpreter start and imports included) and per phase
    (``SWEEP_PHASES``) inside.

    Returns:
      ``sweep_command_s``, ``bare_vmap_s``, their ratio
      ``sweep_command_ratio``, ``sweep_command_runs``, the seconds of each
      phase in ``sweep_phases_s`` (``start`` before the command's main,
      ``other`` what no phase covers), ``sweep_compile_s`` (the chunk
      programs' compile, cold cache or not) and ``sweep_devices``.
    """
    import json
    import subprocess
    import tempfile

    import jax

    import edaq_jax as e
    from edaq_jax import sweep

    problem = sweep.paper_problem()

    def bare(k):
        strategy = e.EDAQ.from_problem(problem, 16, 4, 20)
        return e.optimize(strategy, problem, k, num_generations=num_generations).best_cost

    keys = jax.random.split(jax.random.key(0), num_runs)
    compiled = jax.jit(jax.vmap(bare)).lower(keys).compile()
    t = time.perf_counter()
    jax.block_until_ready(compiled(keys))
    bare_s = time.perf_counter() - t

    argv = ["--strategies", "edaq", "--seeds", str(num_runs)]
    argv += ["--generations", str(num_generations), "--quiet"]
    code = "import sys; from edaq_jax.cli import bench_tool; bench_tool.sweep_command_child()"

    def child(mode: str, out: str) -> dict:
        _median_loop_check()
        proc = subprocess.run(
            [sys.executable, "-c", code, mode, *argv, "--out", out],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            tail = " ".join(proc.stderr.split()[-40:])
            raise RuntimeError(f"the sweep command ({mode}) exited {proc.returncode}: {tail}")
        return json.loads(proc.stdout.strip().splitlines()[-1])

    with tempfile.TemporaryDirectory() as tmp:
        compiled_chunks = child("compile", os.path.join(tmp, "plan-only"))
        t = time.perf_counter()
        timed = child("time", os.path.join(tmp, "sweep"))
        command_s = time.perf_counter() - t
    phases = {"start": max(command_s - timed["main_s"], 0.0), **timed["phases"]}
    phases["other"] = max(timed["main_s"] - sum(timed["phases"].values()), 0.0)
    return {
        "sweep_command_runs": num_runs,
        "sweep_command_s": command_s,
        "bare_vmap_s": bare_s,
        "sweep_command_ratio": command_s / bare_s,
        "sweep_compile_s": compiled_chunks["compile_s"],
        "sweep_devices": timed["devices"],
        "sweep_phases_s": phases,
    }


def sweep_command_child() -> None:
    """``bench_sweep_command``'s child: ``sys.argv[1]`` is ``compile`` or ``time``,
    the rest the sweep's flags.  Prints one JSON line and leaves with
    ``os._exit`` (as ``cli.common.run_command``: no interpreter teardown)."""
    import json

    mode, argv = sys.argv[1], sys.argv[2:]
    result = _compile_sweep(argv) if mode == "compile" else _time_sweep(argv)
    print(json.dumps(result), flush=True)
    sys.stderr.flush()
    os._exit(0)


def _compile_sweep(argv: list[str]) -> dict:
    """Compile every chunk program of the sweep ``argv`` into the persistent cache."""
    from edaq_jax import sweep
    from edaq_jax.cli import sweep_tool
    from edaq_jax.io import compile_cache
    from edaq_jax.search import sweep_results

    sweep_tool.use_every_core()  # the command's devices, so the command's programs
    compile_cache.configure()
    values = vars(sweep.build_parser().parse_args(argv))
    values.pop("quiet", None)
    _, groups, _, _ = sweep_tool.prepare(values)
    t = time.perf_counter()
    for g in groups:
        for ci in range(g.plan.num_chunks):
            g.plan.lower_chunk(ci).compile()
        sweep_results.best_gait_summary(g.plan.problem, np.asarray(g.plan.problem.lower)[None])
    return {"compile_s": time.perf_counter() - t}


def _time_sweep(argv: list[str]) -> dict:
    """Run ``edaq_jax.sweep.main(argv)`` with a timer around each phase."""
    import contextlib
    from unittest import mock

    import jax

    from edaq_jax import sweep
    from edaq_jax.cli import sweep_outputs, sweep_tool
    from edaq_jax.search import sweeps

    phases = dict.fromkeys(SWEEP_PHASES, 0.0)

    def timed(owner, name, phase):
        inner = getattr(owner, name)

        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                phases[phase] += time.perf_counter() - t

        return mock.patch.object(owner, name, wrapper)

    chunk, run_chunk = sweeps._sweep_chunk, sweeps.SweepPlan.run_chunk

    def chunk_timed(*args, **kwargs):
        t = time.perf_counter()
        out = chunk(*args, **kwargs)  # returns once dispatched
        phases["trace and compile (cache load)"] += time.perf_counter() - t
        t = time.perf_counter()
        jax.block_until_ready(out)
        phases["compiled chunks"] += time.perf_counter() - t
        return out

    def run_chunk_timed(self, index):
        before = sum(phases.values())
        t = time.perf_counter()
        out = run_chunk(self, index)
        inside = sum(phases.values()) - before
        phases["host transfer"] += time.perf_counter() - t - inside
        return out

    patches = [
        timed(sweep_tool, "prepare", "planning"),
        mock.patch.object(sweeps, "_sweep_chunk", chunk_timed),
        mock.patch.object(sweeps.SweepPlan, "run_chunk", run_chunk_timed),
        timed(sweeps, "best_gait_summary", "gait reports of the best gaits"),
        timed(sweeps.SweepResult, "save", "checkpoints"),
        timed(sweep_tool, "sealed_chunk", "checkpoints"),
        timed(sweeps, "merge_results", "merge"),
        timed(sweep_outputs, "write_history", "history.npz"),
        timed(sweep_outputs, "write_csv", "summary.json and sweep.csv"),
        timed(sweep_outputs, "summary", "summary.json and sweep.csv"),
        timed(sweep_outputs, "sweep_rows", "summary.json and sweep.csv"),
        timed(sweep_outputs, "write_atomic", "summary.json and sweep.csv"),
        timed(sweep_outputs, "draw_convergence", "figures"),
        timed(sweep_outputs, "draw_heatmap", "figures"),
    ]
    with contextlib.ExitStack() as stack:
        for p in patches:
            stack.enter_context(p)
        t = time.perf_counter()
        status = sweep.main(argv)
        main_s = time.perf_counter() - t
    if status != 0:
        raise SystemExit(status)
    return {"main_s": main_s, "phases": phases, "devices": len(jax.devices())}


def _checksum(tree):
    """Sum of every float leaf: keeps all of a scanned state live (no dead-code removal)."""
    import jax
    import jax.numpy as jnp

    leaves = [
        jnp.sum(x) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return sum(leaves, jnp.zeros(()))


def bench_edaq_vs_cmaes(problem, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    import edaq_jax as e

    generations = 100
    strategy = e.EDAQ.from_problem(problem)
    params = strategy.default_params()
    fitness = jax.random.uniform(jax.random.key(5), (generations, 16))
    aux_t = jax.random.uniform(jax.random.key(6), (generations, 16, 3, 6))
    aux_z = jax.random.uniform(jax.random.key(7), (generations, 16, 3))

    @jax.jit
    def edaq_loop(key):
        state = strategy.init(key, params)

        def body(s, inp):
            k, f, t, z = inp
            ka, kt = jax.random.split(k)
            pop, s = strategy.ask(ka, s, params)
            aux = {"key_pose_torque_nm": t, "key_pose_zmp_error_m": z, "feasible": f < 0}
            s, _ = strategy.tell(kt, pop, f, s, params, aux=aux)
            return s, None

        keys = jax.random.split(key, generations)
        state, _ = jax.lax.scan(body, state, (keys, fitness, aux_t, aux_z))
        return _checksum(state)

    out = {"generations": generations, "population_size": 16, "num_dims": 18}
    edaq_loop(jax.random.key(0)).block_until_ready()
    t_edaq = _median_time(lambda: edaq_loop(jax.random.key(1)).block_until_ready(), repeats)
    out["edaq_ask_tell_s_per_gen"] = t_edaq / generations
    try:
        from evosax.algorithms import CMA_ES
    except ImportError:  # evosax is an experiments extra
        out["cmaes_ask_tell_s_per_gen"] = None
        out["edaq_vs_cmaes_overhead_ratio"] = None
        return out
    mean0 = jnp.zeros(18)
    cma = CMA_ES(population_size=16, solution=mean0)
    cparams = cma.default_params

    @jax.jit
    def cma_loop(key):
        state = cma.init(key, mean0, cparams)

        def body(s, inp):
            k, f = inp
            ka, kt = jax.random.split(k)
            pop, s = cma.ask(ka, s, cparams)
            s, _ = cma.tell(kt, pop, f, s, cparams)
            return s, None

        keys = jax.random.split(key, generations)
        state, _ = jax.lax.scan(body, state, (keys, fitness))
        return _checksum(state)

    cma_loop(jax.random.key(0)).block_until_ready()
    t_cma = _median_time(lambda: cma_loop(jax.random.key(1)).block_until_ready(), repeats)
    out["cmaes_ask_tell_s_per_gen"] = t_cma / generations
    out["edaq_vs_cmaes_overhead_ratio"] = t_edaq / t_cma
    return out


def bench_search_work(
    lanes: int, generations: int, repeats: int, strategies: Sequence[str] | None = None
) -> dict:
    """Per strategy, the search's own work against the cost's (issue 32).

    ``edaq_jax.search.overhead.measure`` at population 16 over ``lanes``
    lanes, every strategy in one process, interleaved rounds: the seconds per
    generation of the whole run (ask, cost, tell, history returned), of ask +
    tell alone and of the cost alone, and ``rate_vs_cost`` = t(cost alone) /
    t(whole), the rate of a run relative to the cost's (the goal: >= 0.5
    for EDA_Q, the continuous model and the peers, >= 0.8 for UMDA).

    Returns:
      ``search_work`` (the sizes, the load average at the end and a row per
      strategy) and ``search_rate_vs_cost`` ({strategy: rate_vs_cost}).
    """
    from edaq_jax.search import overhead

    names = tuple(strategies or overhead.STRATEGY_NAMES)
    result = overhead.measure(names, lanes, 16, generations, repeats)
    keys = ("whole_s", "search_s", "cost_s", "search_share", "rate_vs_cost")
    rows = {r["strategy"]: {k: r[k] for k in keys} for r in result["rows"]}
    return {
        "search_work": {
            "lanes": lanes,
            "population": 16,
            "generations": generations,
            "repeats": repeats,
            "load": list(result["load"]),
            "strategies": rows,
        },
        "search_rate_vs_cost": {name: row["rate_vs_cost"] for name, row in rows.items()},
    }


def machine() -> dict:
    import jax

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "python": sys.version.split()[0],
    }


# The measurements of run_bench, in order: the progress bar's cases.
BENCH_CASES = (
    "throughput (float32, float64)",
    "floor",
    "NumPy reference",
    "paper run",
    "gradient",
    "sweep",
    "sweep command against bare vmap",
    "EDA_Q against CMA-ES",
    "search work against the cost, per strategy",
    "dense cost: violation",
)


def case_counter(bar: Any, names: Sequence[str]) -> Callable[[], None]:
    """A callable to call as each measurement begins: it counts the last one on
    ``bar`` and names the new one. Counted by itself, not by asking the bar:
    a disabled tqdm (``--quiet``) has no ``postfix``."""
    cases = iter(names)
    begun = [False]

    def case() -> None:
        if begun[0]:
            bar.update(1)
        begun[0] = True
        bar.set_postfix_str(next(cases))

    return case


def run_bench(
    quick: bool = True,
    repeats: int | None = None,
    populations: tuple[int, ...] | None = None,
    sweep_sizes: tuple[int, ...] | None = None,
    grad_populations: tuple[int, ...] | None = None,
    progress: bool = False,
    search_lanes: int | None = None,
    search_strategies: Sequence[str] | None = None,
) -> dict:
    """Run every measurement; returns the bench.json dictionary.

    ``populations``, ``sweep_sizes``, ``grad_populations`` (default: the
    first three populations), ``search_lanes`` and ``search_strategies``
    (default: every strategy ``edaq_jax.search.overhead`` names, or with
    ``quick`` ``SEARCH_WORK_QUICK_STRATEGIES``) override the preset sizes
    (tests use tiny ones).
    ``progress``: a bar on stderr over the measurements (``BENCH_CASES``),
    the one running named beside it.
    """
    # Everything in the default float32 except the float64 throughput rows,
    # which switch float64 on for themselves and restore the flag.
    import sys

    from tqdm import tqdm

    import edaq_jax as e

    repeats = repeats or (3 if quick else 7)
    problem = e.GaitProblem.paper()
    pops = populations or (POPULATIONS_QUICK if quick else POPULATIONS_FULL)
    result: dict[str, Any] = {"quick": quick, "repeats": repeats, "machine": machine()}
    bar = tqdm(
        total=len(BENCH_CASES),
        unit="case",
        desc="bench",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    case = case_counter(bar, BENCH_CASES)

    with bar:
        _median_loop_check()
        case()
        result["evals_per_s"] = bench_throughput(problem, pops, repeats)
        rates = result["evals_per_s"]["float32"]
        best = max(rates, key=rates.get)  # the population of the best float32 rate
        case()
        result.update(bench_floor(problem, int(best), repeats))
        headline = rates[best]
        case()
        result.update(bench_numpy(problem, headline, 10 if quick else 50))
        case()
        result.update(bench_paper_run(problem, repeats))
        case()
        result.update(bench_gradient(problem, grad_populations or pops[:3], repeats))
        sizes = sweep_sizes or ((100,) if quick else (1000, 10000))
        case()
        sweep = bench_sweep(problem, sizes, repeats if quick else 1)
        result["sweep"] = sweep
        largest = sweep[max(sweep, key=int)]
        result["sweep_runs_per_s"] = largest["runs_per_s"]
        result["sweep_ask_tell_share"] = largest["ask_tell_share"]
        case()
        result.update(bench_sweep_command(max(sizes)))
        case()
        result.update(bench_edaq_vs_cmaes(problem, repeats))
        case()
        lanes, generations = SEARCH_WORK_QUICK if quick else SEARCH_WORK_FULL
        names = search_strategies or (SEARCH_WORK_QUICK_STRATEGIES if quick else None)
        result.update(bench_search_work(search_lanes or lanes, generations, repeats, names))
        case()
        result.update(bench_violation(256 if quick else 1024, repeats))
        bar.update(1)
        _median_loop_check()
    return result


def check_sizes(
    quick: bool,
    repeats: int | None,
    populations: tuple[int, ...] | None,
    sweep_sizes: tuple[int, ...] | None,
    search_strategies: Sequence[str] | None = None,
) -> None:
    """Refuse (``ConfigError``) sizes the bench could not measure; builds nothing.

    --search-strategies: names ``edaq_jax.search.overhead.STRATEGY_NAMES`` has.

    --repeats: at most ``MAX_REPEATS``.  --populations and --sweep-sizes: the
    memory their largest row needs, estimated from shapes as the run and the
    sweep estimate theirs (``jax.eval_shape``: the gait report of one gait,
    twice per gait for the population cost and four times for its gradient,
    in float64; a sweep row's runs and lanes as ``optimize_sweep`` counts
    them), against 3/4 of the device's memory (half the RAM on a CPU).
    """
    from edaq_jax.io.config import ConfigError

    if repeats is not None and repeats > MAX_REPEATS:
        raise ConfigError(
            "repeats",
            repeats,
            f"an integer in [1, {MAX_REPEATS}] (the median of more is no more precise)",
        )
    import jax
    import jax.numpy as jnp

    import edaq_jax as e
    from edaq_jax.search import overhead, sweeps

    for name in search_strategies or ():
        if name not in overhead.STRATEGY_NAMES:
            raise ConfigError(
                "search_strategies", name, f"one of {', '.join(overhead.STRATEGY_NAMES)}"
            )
    problem = e.GaitProblem.paper()
    limit = sweeps.default_memory_limit(jax.devices()[0])
    where = "half the RAM" if jax.devices()[0].platform == "cpu" else "3/4 of the device's memory"
    pops = populations or (POPULATIONS_QUICK if quick else POPULATIONS_FULL)
    with _x64(True):
        gait = jax.ShapeDtypeStruct((3, 6), jnp.float64)
        per_gait = sweeps._tree_bytes(jax.eval_shape(problem.evaluate, gait)) + 18 * 8
    # The gradient rows run at the first three populations, needing more.
    rows = [("populations", n, (4 if n in pops[:3] else 2) * n * per_gait) for n in pops]
    if sweep_sizes:
        estimate = sweeps.estimate_memory(e.EDAQ.from_problem(problem), problem, 100)
        rows += [
            ("sweep_sizes", n, estimate.device_bytes(n, math.gcd(n, SWEEP_BATCH)))
            for n in sweep_sizes
        ]
    for field, n, need in rows:
        if need > limit:
            raise ConfigError(
                field,
                n,
                f"a size whose row fits in {where} ({sweeps._gib(limit)} here)",
                reason=f"its row needs about {sweeps._gib(need)}",
            )


def markdown_table(result: dict) -> str:
    """The bench.json numbers as a markdown table."""
    lines = ["| measurement | value |", "|---|---|"]
    for dtype, rates in result["evals_per_s"].items():
        for n, r in rates.items():
            lines.append(f"| population_cost {dtype}, population {n} | {r:,.0f} gaits/s |")
    lines += [
        f"| XLA sin+cos throughput | {result['sincos_per_s']:,.3g} /s |",
        "| transcendentals per gait (XLA cost analysis) | "
        f"{result['transcendentals_per_gait']:.0f} |",
        f"| floor | {result['floor_evals_per_s']:,.0f} gaits/s |",
        f"| fraction of floor reached (population {result['floor_population']}, "
        f"timed interleaved with sin+cos) | {result['floor_fraction']:.1%} |",
        f"| NumPy reference | {result['numpy_evals_per_s']:,.1f} gaits/s |",
        f"| JAX / NumPy | {result['numpy_ratio']:,.0f}x |",
        f"| fused paper run (16 x 100), after compile | {result['paper_run_s'] * 1e3:.1f} ms |",
        f"| compile time of the fused run | {result['compile_s']:.2f} s |",
    ]
    for n in result["grad_populations"]:
        k = str(n)
        lines.append(
            f"| value-and-gradient, population {n} | compile {result['grad_compile_s'][k]:.1f} s, "
            f"{result['grad_evals_per_s'][k]:,.0f} gaits/s, "
            f"{result['grad_ratio'][k]:.1f}x the cost's time |"
        )
    lines.append(
        "| value-and-gradient / cost, XLA operation counts (the hybrid's budget) | "
        f"{result['grad_ratio_flops']:.2f} |"
    )
    for n, s in result["sweep"].items():
        lines.append(
            f"| sweep of {n} paper-size runs | {s['seconds']:.2f} s, "
            f"{s['runs_per_s']:,.0f} runs/s, {s['evals_per_s']:,.0f} evals/s, "
            f"ask+tell {s['ask_tell_share']:.0%} |"
        )
    if "sweep_command_ratio" in result:
        lines.append(
            f"| sweep command ({result['sweep_command_runs']} paper-size EDA_Q runs, "
            f"{result['sweep_devices']} CPU device(s), warm compile cache) / bare vmapped "
            f"optimize after compile | {result['sweep_command_s']:.2f} s / "
            f"{result['bare_vmap_s']:.2f} s = {result['sweep_command_ratio']:.2f} |"
        )
    ratio = result.get("edaq_vs_cmaes_overhead_ratio")
    lines.append(
        f"| EDA_Q ask+tell per generation | {result['edaq_ask_tell_s_per_gen'] * 1e6:.1f} us |"
    )
    if ratio is not None:
        lines.append(
            f"| CMA-ES (evosax) ask+tell per generation | "
            f"{result['cmaes_ask_tell_s_per_gen'] * 1e6:.1f} us |"
        )
        lines.append(f"| EDA_Q / CMA-ES ask+tell time | {ratio:.2f} |")
    if "search_work" in result:
        work = result["search_work"]
        for name, row in work["strategies"].items():
            lines.append(
                f"| {name}: rate of a run / the cost alone's ({work['lanes']} lanes x "
                f"{work['population']}, search share) | {row['rate_vs_cost']:.2f} "
                f"({row['search_share']:.0%}) |"
            )
    if "violation_ratio" in result:
        lines.append(
            f"| dense cost with the violation (feasibility-first) / without, population "
            f"{result['violation_population']} | {result['violation_ratio']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def plot_throughput(result: dict, path: str) -> str:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for dtype, rates in result["evals_per_s"].items():
        ns = sorted(int(n) for n in rates)
        ax.loglog(ns, [rates[str(n)] for n in ns], "o-", label=dtype)
    ax.axhline(result["floor_evals_per_s"], color="k", ls="--", label="sin/cos floor")
    ax.set_xlabel("population (gaits per call)")
    ax.set_ylabel("gait evaluations per second")
    ax.set_title("population_cost throughput")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    from edaq_jax.io.export import save_figure

    save_figure(fig, path, dpi=120)
    return path


def write_outputs(result: dict, out: str) -> None:
    """bench.json, bench.md and throughput.png, each written atomically."""
    from edaq_jax.cli.common import naming
    from edaq_jax.io.export import write_json_atomic, write_text_atomic

    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "bench.json")
    with naming(path):
        write_json_atomic(path, result)
    path = os.path.join(out, "bench.md")
    with naming(path):
        write_text_atomic(path, markdown_table(result))
    path = os.path.join(out, "throughput.png")
    with naming(path):
        plot_throughput(result, path)
