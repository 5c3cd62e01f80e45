"""The population cost's time by operation kind: ``python experiments/cost_breakdown.py``.

In one process, float32, the paper problem, the bench's gaits
(``cli/bench_tool._gaits``) at one population (4,096; ``--quick``: 256):

- **ablations**: the population cost as the bench times it
  (``GaitProblem.population_cost``'s compiled program: cost and input check)
  beside variants with one part replaced by a cheap stand-in of the same
  shapes, and XLA's sin+cos kernel (the floor's), all called round-robin
  (``--repeats`` rounds, medians).  A part's share is (t(full) -
  t(variant)) / t(full).  Caveat: XLA compiles each variant anew and may
  fuse it differently, so the shares need not add up to 1;
- **XLA's accounting** of each compiled program (``cost_analysis()``:
  flops, transcendentals, bytes per gait) and the histogram of the HLO
  operations in the full program's loop over samples and gaits, by kind;
- **the profiler**: ``jax.profiler`` per-op times of the full program
  (each instruction's wall time per call), by HLO instruction.

The parts (``--parts``, default all): ``sincos`` (the bodies' sin and cos
replaced by a cubic and a quadratic: no libm call), ``spline`` (the joint
rows from one product each instead of the spline's 6 per row),
``chain`` (the open-chain kinematics, inverse dynamics and ZMP from one
add each), ``solve`` (the double-support least-force solve: open-chain
torques and a scaled wrench), ``constraints`` (the seven violations
replaced by one subtraction each; the penalties stay), ``check`` (the
input range check left out); and one option, not an ablation:
``vector-sincos`` (sin and cos by the vectorised polynomial of
``GaitSpec.trig = "polynomial"``, ``_linalg.poly_sincos``, instead of libm;
its costs are not bitwise the default's, and the table says how far they
move).  Load average at the start and the end is
recorded beside the numbers.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _cli  # noqa: E402

PARTS = ("sincos", "spline", "chain", "solve", "constraints", "check", "vector-sincos")
PART_TEXT = {
    "sincos": "the bodies' sin and cos (12 per sample; libm sincosf)",
    "spline": "the spline rows (key poses -> q, dq, ddq)",
    "chain": "the open chain: kinematics, inverse dynamics, ZMP",
    "solve": "the double-support solve (A^T A, 3 x 3 Cholesky, torques)",
    "constraints": "the constraint violations (GC1 ... ZC)",
    "check": "the input range check",
    "vector-sincos": 'not an ablation: GaitSpec.trig = "polynomial" (poly_sincos, within 1e-7)',
}
# HLO opcodes by kind, for the histogram of the fused operations.
KINDS = {
    "transcendental": {"sine", "cosine", "sqrt", "rsqrt", "divide", "exponential", "log", "power"},
    "arithmetic": {"multiply", "add", "subtract", "negate", "abs"},
    "compare and select": {"compare", "select", "maximum", "minimum", "and", "or", "not", "xor"},
    "reduction": {"reduce", "reduce-window"},
    "data movement": {
        "broadcast",
        "reshape",
        "slice",
        "concatenate",
        "transpose",
        "pad",
        "dynamic-slice",
        "dynamic-update-slice",
        "copy",
        "bitcast",
        "iota",
    },
}
_NOT_COUNTED = {"parameter", "constant", "tuple", "get-tuple-element", "fusion", "conditional"}


def _poly_sincos(t):
    """Stand-in for (sin t, cos t): a cubic and a quadratic, plain vector arithmetic."""
    t2 = t * t
    return t - t * t2 * (1.0 / 6.0), 1.0 - 0.5 * t2


def _cheap_rows(key_poses, gait, at=None, samples=None, dense=False, model=None):
    """Stand-in for ``joint_rows``: each row one product of a key pose and a per-sample number."""
    import jax.numpy as jnp
    import numpy as np

    n = gait.num_samples if samples is None else len(samples)
    shape = (n,) + (1,) * (key_poses.ndim - 2)
    u = np.linspace(0.5, 1.0, n)
    coef = jnp.asarray(u[at] if at is not None else u.reshape(shape), key_poses.dtype)
    return tuple([coef * key_poses[d, j] for j in range(6)] for d in range(3))


def _cheap_chain(model, sin, cos, dtheta, ddtheta):
    """Stand-in for ``dynamics.chain_rows``: every field one add of its inputs."""
    from edaq_jax.biped import dynamics as dyn

    v = [s + d for s, d in zip(sin, ddtheta, strict=True)]
    w = [c + d for c, d in zip(cos, dtheta, strict=True)]
    names = (
        "hip",
        "torso_top",
        "stance_knee",
        "swing_knee",
        "swing_ankle",
        "swing_sole",
        "swing_heel",
        "swing_toe",
    )
    marks = {n: (v[i % 6], w[i % 6]) for i, n in enumerate(names)}
    return dyn.ChainRows(
        marks=marks,
        link_x=[v[i % 6] for i in range(9)],
        link_z=[w[i % 6] for i in range(9)],
        generalized=v,
        tau=w,
        fx=v[0],
        fz=w[1],
        zmp_numerator=v[2],
        zmp_x=w[2],
    )


def _cheap_solve(model, tau_open, sin, cos):
    """Stand-in for ``dynamics.double_support_rows``: open-chain torques, a scaled wrench."""
    return list(tau_open), tuple(0.01 * t for t in tau_open[:3])


def _cheap_constraints(original, *args, **kwargs):
    """``gait_terms`` with each violation replaced by one subtraction (the same keys)."""
    t = original(*args, **kwargs)
    violations = {k: t.dq[i % 6] - 30.0 for i, k in enumerate(t.violations)}
    return t._replace(violations=violations)


@contextlib.contextmanager
def _patched(part: str):
    """Module functions the population cost calls, swapped for a stand-in while it is traced."""
    from edaq_jax.biped import cost
    from edaq_jax.biped import dynamics as dyn
    from edaq_jax.biped._linalg import poly_sincos

    original = cost.gait_terms
    swaps = {
        "sincos": (cost, "gait_terms", functools.partial(original, sincos=_poly_sincos)),
        # What GaitSpec.trig = "polynomial" does to the population pass.
        "vector-sincos": (cost, "gait_terms", functools.partial(original, sincos=poly_sincos)),
        "spline": (cost, "joint_rows", _cheap_rows),
        "chain": (dyn, "chain_rows", _cheap_chain),
        "solve": (dyn, "double_support_rows", _cheap_solve),
        "constraints": (cost, "gait_terms", functools.partial(_cheap_constraints, original)),
    }
    if part not in swaps:
        yield
        return
    module, name, stand_in = swaps[part]
    before = getattr(module, name)
    setattr(module, name, stand_in)
    try:
        yield
    finally:
        setattr(module, name, before)


def _program(part: str | None):
    """The jitted function timed for ``part`` (None: the full cost, as the bench times it)."""
    import jax

    from edaq_jax.biped import problem as problem_module

    if part is None:
        return problem_module._population_cost
    if part == "check":
        return jax.jit(lambda p, x: problem_module.population_cost_and_aux(p, x)[0])
    return jax.jit(
        lambda p, x: (problem_module.population_cost_and_aux(p, x)[0], problem_module._in_range(x))
    )


def _analysis(compiled, population: int) -> dict:
    a = compiled.cost_analysis()
    a = a[0] if isinstance(a, list) else a
    return {
        "flops_per_gait": float(a.get("flops", 0.0)) / population,
        "transcendentals_per_gait": float(a.get("transcendentals", 0.0)) / population,
        "bytes_per_gait": float(a.get("bytes accessed", 0.0)) / population,
    }


def hlo_histogram(hlo_text: str) -> dict:
    """HLO opcode -> count of operations in the largest fused computation of ``hlo_text``.

    The largest fusion is the cost's one loop over samples and gaits (XLA's
    CPU backend runs its body once per element of its output); the fusions
    of the impact's branch, which does not run at the paper's weight 0, are
    left out with every other.
    """
    per_computation: dict[str, collections.Counter] = {}
    name = None
    for line in hlo_text.splitlines():
        if line.startswith("%fused") or line.startswith("%wrapped"):
            name = line.split()[0]
            per_computation[name] = collections.Counter()
            continue
        if line.startswith("}"):
            name = None
            continue
        match = re.match(r"\s+(?:ROOT )?%\S+ = \S+ ([a-z][a-z\-]*)\(", line)
        if name is not None and match and match.group(1) not in _NOT_COUNTED:
            per_computation[name][match.group(1)] += 1
    if not per_computation:
        return {}
    largest = max(per_computation.values(), key=lambda c: sum(c.values()))
    return dict(largest.most_common())


def histogram_by_kind(histogram: dict) -> dict:
    """The opcode histogram summed into ``KINDS`` (and "other")."""
    out = collections.Counter({k: 0 for k in KINDS})
    for op, n in histogram.items():
        out[next((k for k, ops in KINDS.items() if op in ops), "other")] += n
    return dict(out)


def profile_ops(fn, args, calls: int) -> dict:
    """HLO instruction -> microseconds per call (wall time of its thunk), ``jax.profiler``."""
    import jax

    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(calls):
                jax.block_until_ready(fn(*args))
        (path,) = glob.glob(os.path.join(d, "**", "perfetto_trace.json.gz"), recursive=True)
        with gzip.open(path) as f:
            trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    totals: collections.Counter = collections.Counter()
    for e in events:
        name = e.get("name", "")
        # HLO instructions are XLA's names (no '$' Python frames, no runtime calls).
        if e.get("ph") == "X" and re.fullmatch(r"[a-z][\w\-]*(\.\d+)*(\.clone)?", name):
            totals[name] += float(e.get("dur", 0.0))
    return {k: v / calls for k, v in totals.most_common()}


def measure(
    population: int = 4096,
    repeats: int = 15,
    parts: tuple[str, ...] = PARTS,
    profile_calls: int = 10,
    progress: bool = False,
) -> dict:
    """The breakdown as a dict (``markdown`` renders it); see the module docstring."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from edaq_jax.biped import problem as problem_module
    from edaq_jax.biped.problem import GaitProblem
    from edaq_jax.cli.bench_tool import _gaits, gait_transcendentals
    from edaq_jax.io.results import git_commit

    load_start = os.getloadavg()
    problem = GaitProblem.paper()
    on_device = problem_module._on_device(problem)
    x = _gaits(problem, population, jnp.float32)
    bar = _cli.bar(len(parts) + 3, "cost_breakdown", quiet=not progress, unit="step")
    programs = {}
    rows = []
    for part in (None, *parts):
        bar.set_postfix_str(f"compile: {part or 'full'}")
        with _patched(part):
            compiled = _program(part).lower(on_device, x).compile()
        programs[part] = compiled
        if part is None:
            full_hlo = compiled.as_text()
        costs = np.asarray(jax.block_until_ready(compiled(on_device, x))[0], np.float64)
        if part is None:
            full_costs = costs
        change = np.abs(costs - full_costs) / np.maximum(np.abs(full_costs), 1e-30)
        rows.append(
            {
                "part": part or "full",
                "what": PART_TEXT.get(part, "the population cost, as the bench times it"),
                # How far the stand-in moves the costs (only the candidate's is meaningful).
                "cost_max_relative_change": float(np.nanmax(change)),
                "costs_bitwise_equal": bool(np.array_equal(costs, full_costs, equal_nan=True)),
                **_analysis(compiled, population),
            }
        )
        bar.update(1)
    v = jnp.linspace(-3.0, 3.0, 1 << 22, dtype=jnp.float32)
    sincos = jax.jit(lambda v: jnp.sin(v) + jnp.cos(v)).lower(v).compile()
    jax.block_until_ready(sincos(v))
    bar.set_postfix_str("timing")
    calls = [functools.partial(programs[p], on_device, x) for p in (None, *parts)]
    calls.append(lambda: sincos(v))
    times: list[list[float]] = [[] for _ in calls]
    for r in range(repeats):
        # Round-robin, so that a change of load hits every program alike, each
        # round starting one program later, so that none always follows the
        # sin+cos kernel (which sweeps 32 MB through the caches).
        for i in (np.arange(len(calls)) + r) % len(calls):
            t = time.perf_counter()
            jax.block_until_ready(calls[i]())
            times[i].append(time.perf_counter() - t)
    medians = [float(np.median(t)) for t in times]
    bar.update(1)
    t_full, t_sincos = medians[0], medians[-1]
    # The floor as the bench defines it (cli/bench_tool.bench_floor).
    floor_transcendentals = gait_transcendentals(problem)
    sincos_per_s = 2 * v.size / t_sincos
    floor = sincos_per_s / floor_transcendentals
    for row, t in zip(rows, medians[:-1], strict=True):
        row["time_s"] = t
        row["gaits_per_s"] = population / t
        row["share"] = 0.0 if row["part"] == "full" else (t_full - t) / t_full
        row["floor_fraction"] = population / t / floor
    bar.set_postfix_str("profile")
    op_us = profile_ops(programs[None], (on_device, x), profile_calls)
    bar.update(1)
    histogram = hlo_histogram(full_hlo)
    # sincosf calls in the cost: one per body and sample (sin and cos of one angle).
    sincos_calls = 6 * problem.gait.num_samples * population
    by_part = {r["part"]: r for r in rows}
    sincos_in_loop = (
        (t_full - by_part["sincos"]["time_s"]) / sincos_calls if "sincos" in by_part else None
    )
    bar.update(1)
    bar.close()
    total_us = sum(op_us.values())
    return {
        "population": population,
        "repeats": repeats,
        "commit": git_commit(_cli.REPO) or "unknown",
        "jax": jax.__version__,
        "load_start": list(load_start),
        "load_end": list(os.getloadavg()),
        "rows": rows,
        "sincos_per_s": sincos_per_s,
        "floor_transcendentals_per_gait": floor_transcendentals,
        "floor_evals_per_s": floor,
        "floor_fraction": population / t_full / floor,
        # Seconds per sincosf call: in XLA's sin+cos kernel, and as the ablation prices it
        # inside the cost's loop.
        "sincos_call_s_kernel": t_sincos / v.size,
        "sincos_call_s_in_cost": sincos_in_loop,
        "profile_us_per_call": op_us,
        "profile_share": {k: u / total_us for k, u in op_us.items()} if total_us else {},
        "hlo_histogram": histogram,
        "hlo_by_kind": histogram_by_kind(histogram),
    }


def markdown(result: dict, argv: list[str]) -> str:
    load = ", ".join(f"{a:.1f}" for a in result["load_start"][:1] + result["load_end"][:1])
    lines = [
        f"`{_cli.command_line('cost_breakdown.py', argv)}` (commit {result['commit']}, "
        f"population {result['population']:,}, float32, medians of {result['repeats']} "
        f"round-robin rounds, load average {load} at start and end):",
        "",
        "| program | what is replaced | ms | gaits/s | share of the full cost's time "
        "| floor fraction | flops / gait | transc. / gait |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        share = "-" if r["part"] == "full" else f"{r['share']:.0%}"
        lines.append(
            f"| {r['part']} | {r['what']} | {1e3 * r['time_s']:.2f} | {r['gaits_per_s']:,.0f} "
            f"| {share} | {r['floor_fraction']:.0%} | {r['flops_per_gait']:,.0f} "
            f"| {r['transcendentals_per_gait']:.0f} |"
        )
    candidate = [r for r in result["rows"] if r["part"] == "vector-sincos"]
    if candidate:
        lines += [
            "",
            "vector-sincos moves the costs by at most "
            f"{candidate[0]['cost_max_relative_change']:.1e} relative "
            f"(bitwise equal: {'yes' if candidate[0]['costs_bitwise_equal'] else 'no'}).",
        ]
    lines += [
        "",
        f"Floor (as the bench): sin+cos {result['sincos_per_s']:.3g}/s, "
        f"{result['floor_transcendentals_per_gait']:.0f} transcendentals per gait, "
        f"{result['floor_evals_per_s']:,.0f} gaits/s; **fraction reached "
        f"{result['floor_fraction']:.1%}**.",
    ]
    if result["sincos_call_s_in_cost"] is not None:
        lines.append(
            f"One sincosf call: {1e9 * result['sincos_call_s_kernel']:.1f} ns in XLA's sin+cos "
            f"kernel, {1e9 * result['sincos_call_s_in_cost']:.1f} ns inside the cost's loop "
            "(the sincos ablation's difference over its calls)."
        )
    top = list(result["profile_us_per_call"].items())[:5]
    lines += [
        "",
        "Profiler (`jax.profiler`), us per call of the full program's HLO instructions "
        "(share of their total):",
        "",
    ]
    lines += ["| HLO instruction | us | share |", "|---|---|---|"]
    lines += [f"| {k} | {u:,.0f} | {result['profile_share'][k]:.1%} |" for k, u in top]
    kinds = result["hlo_by_kind"]
    lines += [
        "",
        "HLO operations in the full program's largest fusion (the loop over samples "
        "and gaits), by kind: " + ", ".join(f"{k} {n}" for k, n in kinds.items()) + ".",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = _cli.parser("cost_breakdown.py", __doc__.split("\n\n")[0], None)
    p.add_argument("--population", type=_cli.positive_int, default=None, help="(4096)")
    p.add_argument("--repeats", type=_cli.positive_int, default=None, help="(15)")
    p.add_argument(
        "--parts",
        type=_cli.name_list("parts", PARTS),
        default=list(PARTS),
        help=f"comma list from {', '.join(PARTS)} (all)",
    )
    p.add_argument("--profile-calls", type=_cli.positive_int, default=10, help="(10)")
    p.add_argument("--quick", action="store_true", help="population 256, 5 repeats")
    args = p.parse_args(argv)
    out = _cli.check_out(p, args.out)
    population = args.population or (256 if args.quick else 4096)
    repeats = args.repeats or (5 if args.quick else 15)
    result = measure(
        population, repeats, tuple(args.parts), args.profile_calls, progress=not args.quiet
    )
    text = markdown(result, argv)
    if out is not None:
        rows = [{k: v for k, v in r.items()} for r in result["rows"]]
        _cli.write_table_outputs(Path(out), "cost_breakdown", result, rows, text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
