"""The paper's experiment as a chunked, checkpointed run: ``run_experiment``.

A run is a sequence of chunks of ``checkpoint_every`` generations (the last
one shorter when the budget is not a multiple), each one jitted
``lax.scan`` compiled once per chunk length and reused. Chunk boundaries are
the multiples of ``checkpoint_every``; a resumed run takes the same chunks
from its checkpoint on, and the key schedule of ``edaq_jax.search.fused``
makes the result bit-identical to an uninterrupted run (and to
``edaq_jax.optimize`` with the same key). ``execute`` carries out a plan of
``edaq_jax.search.preflight.prepare_run``: the folder, the run, the outputs::

    plan = prepare_run({"generations": 20}, out="runs/demo")   # validates, writes nothing
    result = execute(plan)                                      # run, checkpoints, outputs
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.io.checkpoints import (
    CHECKPOINT_FORMAT,
    Checkpointer,
    check_numerics,
    latest_checkpoint,
    numerics,
    package_version,
    restore_newest,
)
from edaq_jax.io.config import ConfigError
from edaq_jax.io.progress import phase
from edaq_jax.io.results import ExperimentResult, RunOutcome, numpy_report, write_outputs
from edaq_jax.io.run_settings import COMPARE_STRATEGY, STRATEGY_NAMES, RunConfig
from edaq_jax.io.rundir import CHECKPOINT_SUBDIR, MANIFEST_FILE, lock_out_dir, remove_recorded
from edaq_jax.io.stop import check_stop
from edaq_jax.search.finishing import polish_phase, refine_phase
from edaq_jax.search.fused import RunCarry, _ByIdentity, init_run, step
from edaq_jax.search.preflight import RunPlan
from edaq_jax.search.strategy_setup import RunSetup, build_runs, strategy_settings

logger = logging.getLogger(__name__)

__all__ = ["ASYNC_CHECKPOINTS", "chunk_lengths", "execute", "run_experiment"]

# Orbax writes checkpoints in a background thread while the next chunk runs
# (docs/performance.md: measured against synchronous saves).
ASYNC_CHECKPOINTS = True


def chunk_lengths(start: int, generations: int, checkpoint_every: int) -> list[int]:
    """Chunks from generation ``start`` to ``generations``, ending on multiples of
    ``checkpoint_every`` (and at ``generations``)."""
    lengths, g = [], start
    while g < generations:
        nxt = min((g // checkpoint_every + 1) * checkpoint_every, generations)
        lengths.append(nxt - g)
        g = nxt
    return lengths


@functools.partial(jax.jit, static_argnames=("strategy", "problem_ref", "num"))
def _chunk(
    strategy: Any, problem_ref: _ByIdentity, carry: RunCarry, params: Any, num: int
) -> tuple[RunCarry, tuple[dict[str, jax.Array], jax.Array]]:
    """``optimization.run_generations`` that also records the best-so-far key
    poses after each generation (the first of them is generation 1's best)."""

    def body(c: RunCarry, _: None) -> tuple[RunCarry, tuple[dict[str, jax.Array], jax.Array]]:
        c, metrics = step(strategy, problem_ref.value, c, params)
        return c, (metrics, c.state.best_key_poses)

    return jax.lax.scan(body, carry, None, length=num)


@functools.partial(jax.jit, static_argnames=("strategy", "problem_ref"))
def _init_run(strategy: Any, problem_ref: _ByIdentity, key: jax.Array, params: Any) -> RunCarry:
    """``optimization.init_run`` as one compiled program (one entry of the persistent
    cache instead of dozens of op-by-op compilations); bit-identical to it."""
    return init_run(strategy, problem_ref.value, key, params)


class _Runner:
    """One run's compiled chunks: one executable per chunk length, compiled once."""

    def __init__(self, setup: RunSetup, carry: RunCarry, first_length: int) -> None:
        self.setup = setup
        self.ref = _ByIdentity(setup.problem)
        t0 = time.perf_counter()
        self.lowered = {first_length: self._lower(first_length, carry)}
        self.compiled: dict[int, Any] = {}
        self.compile_time_s = time.perf_counter() - t0  # tracing and lowering count
        self.run_time_s = 0.0
        self.metric_shapes = self.lowered[first_length].out_info[1][0]

    def _lower(self, num: int, carry: RunCarry) -> Any:
        s = self.setup
        return _chunk.lower(s.strategy, self.ref, carry, s.params, num=num)

    def compile(self, num: int, carry: RunCarry) -> None:
        """Compile the chunk of ``num`` generations unless done."""
        if num not in self.compiled:
            t0 = time.perf_counter()
            lowered = self.lowered.pop(num, None) or self._lower(num, carry)
            self.compiled[num] = lowered.compile()
            self.compile_time_s += time.perf_counter() - t0

    def run(self, carry: RunCarry, num: int) -> tuple[RunCarry, dict[str, np.ndarray], np.ndarray]:
        """``num`` generations: (carry, metrics (num,), best key poses (num, 3, 6))."""
        self.compile(num, carry)
        t0 = time.perf_counter()
        carry, (metrics, best_key_poses) = self.compiled[num](carry, self.setup.params)
        metrics = {k: np.asarray(v) for k, v in metrics.items()}
        best_key_poses = np.asarray(best_key_poses)
        self.run_time_s += time.perf_counter() - t0
        return carry, metrics, best_key_poses


def _checkpoint_tree(
    carries: Mapping[str, RunCarry],
    histories: Mapping[str, Mapping[str, np.ndarray]],
    first_best: Mapping[str, np.ndarray],
) -> dict[str, Any]:
    return {
        name: {
            "state": carries[name].state,
            "key_data": jax.random.key_data(carries[name].key),
            "history": dict(histories[name]),
            "first_best_key_poses": first_best[name],
        }
        for name in carries
    }


def _abstract(tree: Any) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), tree)


def run_experiment(
    config: RunConfig,
    out_dir: str | os.PathLike | None,
    *,
    resume: bool = False,
    progress: bool = True,
    async_checkpoints: bool = ASYNC_CHECKPOINTS,
) -> ExperimentResult:
    """Run the experiment in chunks, checkpointing between chunks.

    Args:
      config: what to run.
      out_dir: the run's folder; checkpoints go into ``out_dir/checkpoints``
        (the latest ``CHECKPOINTS_KEPT`` are kept), one after a chunk once
        ``config.checkpoint_seconds`` have passed since the last, and one
        after the last chunk. None: no checkpoints.
      resume: continue from the newest intact checkpoint in ``out_dir`` (its
        generation, carries, history and first-generation best); damaged
        newer steps are moved to ``out_dir/checkpoints-damaged``.
      progress: a tqdm bar over generations and the resume notes on stderr.
      async_checkpoints: let orbax write a checkpoint in a background thread
        while the next chunk runs (its integrity record is written when the
        write is joined, before the next save and at the end).

    Returns:
      ``ExperimentResult``; histories, best cost and key poses are
      bit-identical whether or not the run was interrupted and resumed.
    """
    logger.info(
        "preparing %s: %d x %d, the problem and the initial state ...",
        " and ".join(
            STRATEGY_NAMES[n] for n in [config.strategy] + [COMPARE_STRATEGY] * config.compare
        ),
        config.population_size,
        config.generations,
    )
    setups = build_runs(config)
    problem = next(iter(setups.values())).problem
    total = config.generations
    key = jax.random.key(config.seed)
    t0 = time.perf_counter()
    ref = _ByIdentity(problem)
    carries = {n: _init_run(s.strategy, ref, key, s.params) for n, s in setups.items()}
    jax.block_until_ready(carries)
    init_time_s = time.perf_counter() - t0
    check_stop()
    polish_compile = None
    if config.polish_iterations > 0:
        # The polish's compile (most of its time on a cold cache) beside the search's.
        from edaq_jax.search.polish import CompileInBackground

        dtype = np.asarray(carries[config.strategy].state.best_key_poses).dtype
        polish_compile = CompileInBackground(problem, dtype)
    first_length = min(config.checkpoint_every, total)
    tracing = f"tracing the generation loop ({first_length} generations per chunk) ..."
    with phase(tracing, "tracing", progress):
        runners = {n: _Runner(s, carries[n], first_length) for n, s in setups.items()}
    histories = {n: _empty_history(r.metric_shapes, total) for n, r in runners.items()}
    first_best = {
        n: np.full(problem.key_poses_shape, np.nan, np.asarray(c.state.best_key_poses).dtype)
        for n, c in carries.items()
    }
    generation, resume_info, checkpointer = 0, None, None
    if out_dir is not None:
        directory = Path(out_dir) / CHECKPOINT_SUBDIR
        if resume:
            generation, carries, histories, first_best, timings, resume_info = _restore(
                directory, config, setups, carries, histories, first_best
            )
            for name, (compile_s, run_s) in timings.items():
                runners[name].compile_time_s, runners[name].run_time_s = compile_s, run_s
            for note in resume_info["damaged"]:
                logger.warning(
                    "warning: checkpoint %s is damaged (%s); moved to %s",
                    note["step"],
                    note["reason"],
                    note["moved_to"],
                )
            if resume_info.get("rerun"):
                logger.warning(
                    "warning: no intact checkpoint in %s; running again from generation 0 "
                    "with its settings (the same computation)",
                    directory,
                )
            else:
                # A note, unless a damaged checkpoint made the resume start earlier.
                note = logger.warning if resume_info["damaged"] else logger.info
                note("resuming from checkpoint %d", generation)
        checkpointer = Checkpointer(directory, config.checkpoint_seconds, async_checkpoints)
    lengths = chunk_lengths(generation, total, config.checkpoint_every)
    names = " and ".join(STRATEGY_NAMES[n] for n in setups)
    compiling = (
        f"compiling {names} ({lengths[0] if lengths else 0} generations per chunk) "
        "and the gait report ..."
    )
    with phase(compiling, "compiling", progress):
        for name, runner in runners.items():
            if lengths:
                runner.compile(lengths[0], carries[name])
            check_stop()
        # Compile the full report now, not after the bar (same shapes as the best gait's).
        t0 = time.perf_counter()
        middle = ((problem.lower + problem.upper) / 2).astype(first_best[config.strategy].dtype)
        jax.block_until_ready(problem.evaluate(middle))
        report_compile_time_s = time.perf_counter() - t0
    check_stop()
    numbers = numerics(setups)
    bar = _progress_bar(config, generation) if progress else None
    try:
        for i, num in enumerate(lengths):
            for name, runner in runners.items():
                check_stop()
                carries[name], metrics, best_key_poses = runner.run(carries[name], num)
                for k, v in metrics.items():
                    histories[name][k][generation : generation + num] = v
                if generation == 0:
                    first_best[name] = best_key_poses[0]
            generation += num
            if checkpointer is not None and checkpointer.due(final=i == len(lengths) - 1):
                meta = _checkpoint_meta(generation, config, carries, runners, numbers)
                tree = _checkpoint_tree(carries, histories, first_best)
                checkpointer.save(generation, tree, meta)
            if bar is not None:
                best = ", ".join(
                    f"{n} {histories[n]['best_cost'][generation - 1]:.6g}" for n in runners
                )
                bar.set_postfix_str(f"best {best}")
                bar.update(num)
        if checkpointer is not None:
            checkpointer.finish()
        check_stop()
    finally:
        if bar is not None:
            bar.close()
        if checkpointer is not None:
            checkpointer.close()
    logger.info("evaluating the best gaits' reports ...")
    outcomes = {}
    for name, setup in setups.items():
        state = carries[name].state
        best = np.asarray(state.best_key_poses)
        outcomes[name] = RunOutcome(
            name=name,
            history=histories[name],
            best_key_poses=best,
            best_cost=float(np.asarray(state.best_cost)),
            first_best_key_poses=first_best[name],
            report=numpy_report(problem.evaluate(best)),
            first_report=numpy_report(problem.evaluate(first_best[name])),
            evaluations=setup.strategy.population_size * total,
            compile_time_s=runners[name].compile_time_s,
            run_time_s=runners[name].run_time_s,
            settings=strategy_settings(setup.strategy, setup.params),
        )
    phases = {f"{STRATEGY_NAMES[n]} chunks": r.compile_time_s for n, r in runners.items()}
    phases["initial state"] = init_time_s
    phases["gait report"] = report_compile_time_s
    if config.refine_steps > 0:
        main = config.strategy
        outcomes[main] = refine_phase(
            outcomes[main], setups[main], carries[main].state, problem, config, progress
        )
        phases["refinement (compile and run)"] = outcomes[main].refine["run_time_s"]
        phases["gradient/cost ratio (compile and measure)"] = outcomes[main].refine["ratio_time_s"]
    if config.polish_iterations > 0:
        main = config.strategy
        outcomes[main] = polish_phase(
            outcomes[main], problem, config, polish_compile, progress=progress
        )
        # The compile ran beside the search: this is what was left of it, and the solve.
        phases["polish (compile and solve)"] = outcomes[main].polish["time_s"]
    return ExperimentResult(
        config,
        problem,
        outcomes,
        None if resume_info is None else resume_info["generation"],
        0.0 if checkpointer is None else checkpointer.time_s,
        report_compile_time_s,
        compile_phases=phases,
        checkpoints_written=0 if checkpointer is None else checkpointer.saves,
        resume=resume_info,
    )


def _empty_history(shapes: Mapping[str, Any], total: int) -> dict[str, np.ndarray]:
    """(total,) arrays per metric: NaN (or 0 for non-float metrics) until run."""
    out = {}
    for name, shape in shapes.items():
        dtype = np.dtype(shape.dtype)
        fill = np.nan if np.issubdtype(dtype, np.floating) else 0
        out[name] = np.full((total,), fill, dtype)
    return out


def _progress_bar(config: RunConfig, start: int) -> Any:
    from tqdm import tqdm

    names = " + ".join(
        STRATEGY_NAMES[n] for n in [config.strategy] + ([COMPARE_STRATEGY] * config.compare)
    )
    return tqdm(
        total=config.generations,
        initial=start,
        unit="gen",
        desc=names,
        file=sys.stderr,
        dynamic_ncols=True,
    )


def _checkpoint_meta(generation, config, carries, runners, numbers) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "generation": generation,
        "config": config.to_dict(),
        "key_impl": str(jax.random.key_impl(next(iter(carries.values())).key)),
        "timings": {n: [r.compile_time_s, r.run_time_s] for n, r in runners.items()},
        "edaq_jax": package_version("edaq_jax"),
        "numerics": numbers,
    }


def _restore(directory, config, setups, carries, histories, first_best):
    """The newest intact checkpoint; damaged newer steps are moved aside, never deleted.

    Returns (generation, carries, histories, first_best, timings, info), info
    being ``{"generation": g, "step_used": g, "damaged": [{"step", "reason",
    "moved_to"}, ...]}``; with no intact step, the fresh state given, generation
    0, ``step_used`` None and ``"rerun": True``.
    """
    target = _abstract(_checkpoint_tree(carries, histories, first_best))
    impl = str(jax.random.key_impl(next(iter(carries.values())).key))
    step_, restored, damaged = restore_newest(directory, target)
    if restored is None:
        # No intact step (each moved aside): the same settings from generation 0
        # are the same computation.
        info = {"generation": 0, "step_used": None, "damaged": damaged, "rerun": True}
        return 0, carries, histories, first_best, {}, info
    meta = restored["meta"]
    stored = RunConfig.from_dict(meta["config"])
    if (
        stored.replace(checkpoint_seconds=config.checkpoint_seconds) != config
        or meta.get("key_impl") != impl
    ):
        raise ConfigError(
            "resume",
            str(directory.parent),
            "a checkpoint of this configuration and PRNG implementation",
            reason=f"checkpoint {step_} differs",
        )
    check_numerics(meta.get("numerics"), numerics(setups), directory.parent, step_)
    tree = restored["state"]
    new_carries = {}
    for name, carry in carries.items():
        leaves = jax.tree.map(jnp.asarray, tree[name]["state"])
        key = jax.random.wrap_key_data(
            jnp.asarray(tree[name]["key_data"]), impl=jax.random.key_impl(carry.key)
        )
        new_carries[name] = RunCarry(state=leaves, key=key)
    hist = {n: {k: np.array(v) for k, v in tree[n]["history"].items()} for n in carries}
    fb = {n: np.array(tree[n]["first_best_key_poses"]) for n in carries}
    timings = {n: tuple(v) for n, v in meta.get("timings", {}).items()}
    generation = int(meta["generation"])
    info = {"generation": generation, "step_used": step_, "damaged": damaged}
    return generation, new_carries, hist, fb, timings, info


def execute(plan: RunPlan) -> ExperimentResult:
    """Carry out a validated plan: create the folder, run, write every output.

    With ``plan.overwrite`` an earlier run's result.json goes first (and, for
    a fresh run, its checkpoints), so a crash cannot leave old results beside
    new checkpoints.
    """
    out = plan.out_dir
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _execute_locked(plan, out)
    except KeyboardInterrupt:
        if created and latest_checkpoint(out) is None:
            _remove_empty_run(out)
        raise


def _remove_empty_run(out: Path) -> None:
    """Undo the folder of a run stopped before its first checkpoint: what it
    recorded writing (orbax's temporary step folders), then the folders if empty."""
    remove_recorded(out, checkpoints=True)
    with contextlib.suppress(FileNotFoundError):
        (out / MANIFEST_FILE).unlink()
    for folder in (out / CHECKPOINT_SUBDIR, out):
        with contextlib.suppress(OSError):
            folder.rmdir()  # only if empty: nothing of anyone else's goes


def _execute_locked(plan: RunPlan, out: Path) -> ExperimentResult:
    with lock_out_dir(out):
        if plan.overwrite:
            # Only what earlier runs recorded writing (MANIFEST_FILE); for a resume,
            # the outputs but not the checkpoints it continues from.
            removed = remove_recorded(out, checkpoints=not plan.resume)
            if removed:
                logger.warning("--overwrite removed from %s: %s", out, ", ".join(removed))
        result = run_experiment(plan.config, out, resume=plan.resume, progress=not plan.quiet)
        check_stop()
        write_outputs(out, result)
    return result
