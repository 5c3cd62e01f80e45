"""Constrained polish: a gait that meets the dense check, by SLSQP on its constraints.

The penalty cost (eq. 10 plus squared, weighted violations) never quite
reaches feasibility: near the boundary a violation of a millimetre costs
less than the objective gains, so a gradient polish of it stops just
outside (docs/results.md, "Feasibility between samples": 0.3-2.5 mm after
200 steps).  ``polish`` instead solves the constrained problem

    minimise   f(x) = ZMP term + torque term (+ impact term) of eq. (10),
               on the dense grid of the gait's check points
    subject to every row of ``cost.constraint_margins`` >= back-off,
               the search bounds,

from a start (the best gait of the search), with SciPy's SLSQP (sequential
least squares programming, Kraft 1988) and the exact Jacobian of the
constraints from JAX.  To keep the quadratic subproblem small, each row is
reduced to one value per sample interval (its ``checks_per_sample`` dense
points) by a soft minimum, -log(sum exp(-beta g)) / beta, in units of the
constraint's scale (``cost.violation_scales``).  The soft minimum is never
above the true minimum, so a window that satisfies it satisfies every point
in it; it is below by at most log(checks_per_sample) / beta (0.012 scale
units at the defaults), a small extra back-off.  The value and all
derivatives come from one forward-mode pass (18 tangents, one per key-pose
angle), which compiles far faster here than reverse mode
(docs/performance.md).

An extension beyond the paper, used by the walking preset
(``python -m edaq_jax.run``, docs/walking.md); the search itself is unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped import cost as cost_module
from edaq_jax.biped.problem import GaitProblem, check_key_poses

DEFAULT_BACKOFF = 0.005  # each constraint >= this fraction of its scale
DEFAULT_BETA = 200.0  # soft-minimum sharpness, per scale unit
INACTIVE = 10.0  # a row where its constraint does not apply, in scale units


@dataclasses.dataclass(frozen=True)
class PolishResult:
    """What ``polish`` did to one gait.

    Attributes:
      key_poses: (K, 6) rad, the polished gait (the start if SLSQP failed to
        improve on it).
      start_key_poses: (K, 6) rad, the gait it started from.
      objective, start_objective: f above, at the end and at the start.
      min_margin: the smallest windowed constraint margin at the end, in
        scale units (>= back-off when SLSQP converged).
      dense_feasible: the dense check of ``problem.evaluate`` at the end.
      converged: SLSQP's own success flag; message: its message.
      iterations: SLSQP iterations; evaluations: calls of the compiled pass.
      seconds: wall time of the solve (not the compile).
    """

    key_poses: np.ndarray
    start_key_poses: np.ndarray
    objective: float
    start_objective: float
    min_margin: float
    dense_feasible: bool
    converged: bool
    message: str
    iterations: int
    evaluations: int
    seconds: float

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["key_poses"] = self.key_poses.tolist()
        out["start_key_poses"] = self.start_key_poses.tolist()
        return out


def _objective(problem: GaitProblem, t: cost_module.GaitTerms) -> jax.Array:
    c = cost_module.cost_terms(problem.model, problem.gait, problem.weights, t)
    return c.zmp_term + c.torque_term + c.impact_term


def _window_margins(
    problem: GaitProblem, t: cost_module.GaitTerms, key_poses: jax.Array, beta: float
) -> jax.Array:
    model, gait = problem.model, problem.gait
    rows = cost_module.constraint_margins(model, gait, t, key_poses)
    scales = cost_module.violation_scales(model, gait)
    m = gait.check_points_per_step
    scaled = [
        jnp.where(jnp.isinf(r), INACTIVE, r / scales[name])
        for name in cost_module.DENSE_CONSTRAINTS
        for r in rows[name]
    ]
    g = jnp.stack([jnp.broadcast_to(r, (m,)) for r in scaled])
    g = g.reshape(g.shape[0], gait.num_samples, gait.checks_per_sample)
    return (-jax.nn.logsumexp(-beta * g, axis=-1) / beta).reshape(-1)


def objective(problem: GaitProblem, key_poses: jax.Array) -> jax.Array:
    """Eq. (10) on the dense grid, without the penalties: what ``polish`` minimises."""
    t = cost_module.gait_terms(problem.model, problem.gait, key_poses, dense=True)
    return _objective(problem, t)


def window_margins(
    problem: GaitProblem, key_poses: jax.Array, beta: float = DEFAULT_BETA
) -> jax.Array:
    """(R,) constraint margins in scale units, one per row and sample interval.

    The soft minimum over each interval's ``checks_per_sample`` points of
    every row of ``cost.constraint_margins``, rows in DENSE_CONSTRAINTS order.
    """
    t = cost_module.gait_terms(
        problem.model, problem.gait, key_poses, with_impact=False, dense=True
    )
    return _window_margins(problem, t, key_poses, beta)


def row_names(problem: GaitProblem) -> list[str]:
    """Names of ``window_margins``' entries: 'GC1[3]@s7' = GC1's row 3, sample interval 7."""
    gait = problem.gait
    x = jnp.asarray((problem.lower + problem.upper) / 2.0)
    t = cost_module.gait_terms(problem.model, gait, x, with_impact=False, dense=True)
    rows = cost_module.constraint_margins(problem.model, gait, t, x)
    return [
        f"{name}[{i}]@s{s}"
        for name in cost_module.DENSE_CONSTRAINTS
        for i in range(len(rows[name]))
        for s in range(gait.num_samples)
    ]


@functools.partial(jax.jit, static_argnames=("beta",))
def _pass(problem: GaitProblem, x: jax.Array, beta: float):
    """f, grad f, margins, d margins / dx at flat key poses x (6 K,), forward mode."""

    def fun(y):
        kp = y.reshape(problem.key_poses_shape)
        # One pass of the physics for both: the cost and the constraints.
        # (Leaving the impact solve out where its weight is 0 shortens the
        # compile by about 5 %, but XLA then fuses differently: the polished
        # gait moves by float32 rounding and the replay's walk with it.)
        t = cost_module.gait_terms(problem.model, problem.gait, kp, dense=True)
        return _objective(problem, t), _window_margins(problem, t, kp, beta)

    basis = jnp.eye(x.size, dtype=x.dtype)

    def along(tangent):
        return jax.jvp(fun, (x,), (tangent,))

    (f, g), (df, dg) = jax.vmap(along, out_axes=((None, None), (0, 0)))(basis)
    return f, df, g, dg.T


def compile_pass(problem: GaitProblem, dtype: Any, beta: float = DEFAULT_BETA) -> None:
    """Compile ``polish``'s pass for this problem, gaits of ``dtype`` and ``beta`` (jit's cache).

    Compiling it is most of a polish's time on a cold compile cache (most
    of the walking preset's 46 s polish phase here); ``CompileInBackground`` runs
    this beside the search.  One call of the jitted pass at a zero gait: a
    later ``polish`` of the same problem finds it in jit's in-memory cache
    (and another process in the persistent cache).
    """
    x = jnp.zeros((math.prod(problem.key_poses_shape),), jnp.dtype(dtype))
    jax.block_until_ready(_pass(problem, x, float(beta)))


class CompileInBackground:
    """``compile_pass`` in a daemon thread, started at once; ``result()`` waits for it.

    XLA compiles without holding Python's GIL, so on a machine with a core
    to spare the polish's compile overlaps the search's compiles and runs
    (``search.checkpointed.run_experiment`` starts it first, ``polish(...,
    compiling=...)`` waits for it).  A daemon thread, so that an interrupted
    run exits without waiting for it; an error in the compile is raised by
    ``result()``.  The caller's float64 setting (which ``jax.enable_x64``
    may have set for its thread only) is the thread's.
    """

    def __init__(self, problem: GaitProblem, dtype: Any, beta: float = DEFAULT_BETA):
        self.beta = float(beta)
        self._error: list[BaseException] = []
        x64 = bool(jax.config.jax_enable_x64)

        def work() -> None:
            try:
                with jax.enable_x64(x64):
                    compile_pass(problem, dtype, self.beta)
            except BaseException as error:  # re-raised in the caller's thread
                self._error.append(error)

        self._thread = threading.Thread(target=work, name="polish-compile", daemon=True)
        self._thread.start()

    def result(self) -> None:
        """Wait for the compile; raise its error if it failed."""
        self._thread.join()
        if self._error:
            raise self._error[0]


def _cached_pass(problem: GaitProblem, dtype: Any, beta: float):
    """``_pass`` at float64 points for SciPy, keeping the last result: SLSQP asks
    for the value, the gradient, the constraints and their Jacobian at the same
    point in separate calls, and each would otherwise run the whole pass."""
    cache: dict[bytes, tuple] = {}
    calls = {"n": 0}

    def evaluate(x: np.ndarray) -> tuple:
        key = np.asarray(x, dtype=np.float64).tobytes()
        if key not in cache:
            cache.clear()
            calls["n"] += 1
            out = _pass(problem, jnp.asarray(x, dtype=dtype), float(beta))
            cache[key] = tuple(np.asarray(v, dtype=np.float64) for v in out)
        return cache[key]

    return evaluate, calls


def polish(
    problem: GaitProblem,
    key_poses: Any,
    *,
    backoff: float = DEFAULT_BACKOFF,
    beta: float = DEFAULT_BETA,
    max_iterations: int = 100,
    tolerance: float | None = None,
    compiling: CompileInBackground | None = None,
    callback: Callable[[], None] | None = None,
) -> PolishResult:
    """Minimise eq. (10) on the dense grid subject to the dense check's constraints.

    Args:
      problem: the gait problem (its dense check: ``GaitSpec.checks_per_sample``,
        ``zmp_margin_m``, ``sole_tolerance_m``).
      key_poses: (K, 6) rad, the start (need not be feasible).
      backoff: every windowed margin >= backoff scale units (0.005: 0.05 mm of
        foothold, 0.125 mm of ZMP), so that float rounding between the solve
        and the check cannot turn a boundary point infeasible.
      beta: soft-minimum sharpness per scale unit.
      max_iterations: SLSQP's limit.
      tolerance: SLSQP's ftol on the objective (None: 1e-6 in float32, where
        rounding stops it below that, 1e-10 in float64).
      compiling: a ``CompileInBackground`` of this problem, the start's dtype
        and ``beta``, started earlier; the polish waits for it (None: the
        pass compiles here, on its first call).
      callback: called with no argument after each SLSQP iteration
        (scipy's ``callback``; a progress bar's count), or None.

    Returns:
      A ``PolishResult``; its ``dense_feasible`` is the dense check of the
      gait it returns.
    """
    from scipy.optimize import minimize  # a dependency of jax itself

    for field, value, ok, allowed in (
        ("backoff", backoff, lambda v: 0.0 <= v < 1.0, "a number in [0, 1)"),
        ("beta", beta, lambda v: v > 0.0, "a number > 0"),
        ("tolerance", 1.0 if tolerance is None else tolerance, lambda v: v > 0.0, "a number > 0"),
    ):
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not (math.isfinite(value) and ok(value))
        ):
            raise ValueError(f"polish: {field} = {value!r}; allowed: {allowed}")
    if (
        isinstance(max_iterations, bool)
        or not isinstance(max_iterations, int)
        or max_iterations < 1
    ):
        raise ValueError(f"polish: max_iterations = {max_iterations!r}; allowed: an integer >= 1")
    start = check_key_poses(key_poses, batched=False, shape=problem.key_poses_shape)
    dtype = start.dtype
    if tolerance is None:
        tolerance = 1e-10 if dtype == jnp.float64 else 1e-6
    x0 = np.asarray(start, dtype=np.float64).reshape(-1)
    lower, upper = problem.lower.reshape(-1), problem.upper.reshape(-1)
    x0 = np.clip(x0, lower, upper)
    if compiling is not None:
        if compiling.beta != float(beta):
            raise ValueError(
                f"polish: compiling was started for beta = {compiling.beta!r}, not {beta!r}"
            )
        compiling.result()
    evaluate, calls = _cached_pass(problem, dtype, beta)
    f0, _, g0, _ = evaluate(x0)
    t0 = time.perf_counter()
    res = minimize(
        lambda x: evaluate(x)[0],
        x0,
        jac=lambda x: evaluate(x)[1],
        constraints=[
            {
                "type": "ineq",
                "fun": lambda x: evaluate(x)[2] - backoff,
                "jac": lambda x: evaluate(x)[3],
            }
        ],
        bounds=list(zip(lower, upper, strict=True)),
        method="SLSQP",
        options={"maxiter": int(max_iterations), "ftol": float(tolerance)},
        callback=None if callback is None else lambda xk: callback(),
    )
    seconds = time.perf_counter() - t0
    x = np.clip(np.asarray(res.x, dtype=np.float64), lower, upper)
    f, _, g, _ = evaluate(x)
    if not np.all(np.isfinite(g)) or (g.min() < min(g0.min(), backoff) and not res.success):
        x, f, g = x0, f0, g0  # SLSQP went somewhere worse: keep the start
    kp = x.reshape(problem.key_poses_shape)
    report = problem.evaluate(jnp.asarray(kp, dtype=dtype))
    return PolishResult(
        key_poses=kp,
        start_key_poses=x0.reshape(problem.key_poses_shape),
        objective=float(f),
        start_objective=float(f0),
        min_margin=float(g.min()),
        dense_feasible=bool(report.dense_feasible),
        converged=bool(res.success),
        message=str(res.message),
        iterations=int(getattr(res, "nit", 0)),
        evaluations=calls["n"],
        seconds=seconds,
    )


def feasible_depth(
    problem: GaitProblem,
    key_poses: Any,
    *,
    beta: float = DEFAULT_BETA,
    max_iterations: int = 200,
) -> tuple[float, np.ndarray, str]:
    """How deep the dense check's feasible set is: max over gaits of the smallest margin.

    Solves max s subject to every windowed margin >= s (SLSQP from
    ``key_poses``, a local answer): s > 0 means gaits exist that meet every
    constraint with s scale units to spare, s < 0 that none near the start
    meets them all (the constraints conflict by s).  docs/walking.md uses it
    to show how thin the set the joint-space spline leaves is.

    Returns:
      (s, the (K, 6) gait that attains it, SLSQP's message).
    """
    from scipy.optimize import minimize

    start = check_key_poses(key_poses, batched=False, shape=problem.key_poses_shape)
    dtype = start.dtype
    lower, upper = problem.lower.reshape(-1), problem.upper.reshape(-1)
    x0 = np.clip(np.asarray(start, dtype=np.float64).reshape(-1), lower, upper)
    evaluate, _ = _cached_pass(problem, dtype, beta)

    def margins(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, _, g, jac = evaluate(z[:-1])
        return g, jac

    g0, _ = margins(np.append(x0, 0.0))
    z0 = np.append(x0, g0.min())
    res = minimize(
        lambda z: -z[-1],
        z0,
        jac=lambda z: np.append(np.zeros(z.size - 1), -1.0),
        constraints=[
            {
                "type": "ineq",
                "fun": lambda z: margins(z)[0] - z[-1],
                "jac": lambda z: np.hstack([margins(z)[1], -np.ones((g0.size, 1))]),
            }
        ],
        bounds=[*zip(lower, upper, strict=True), (None, None)],
        method="SLSQP",
        options={"maxiter": int(max_iterations), "ftol": 1e-10},
    )
    z = np.clip(res.x[:-1], lower, upper)
    g, _ = margins(np.append(z, 0.0))
    return float(g.min()), z.reshape(problem.key_poses_shape), str(res.message)


__all__ = [
    "CompileInBackground",
    "PolishResult",
    "compile_pass",
    "feasible_depth",
    "objective",
    "polish",
    "row_names",
    "window_margins",
]
