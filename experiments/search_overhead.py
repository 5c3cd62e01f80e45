"""The search's own work against the cost's: ``python experiments/search_overhead.py``.

For each strategy at population N (16) over L lanes (10,000), in one
process, float32: the whole generation, ask and tell alone, and the cost
alone, as ``edaq_jax.search.overhead`` describes them (``--bare`` adds the
run that returns only each lane's best cost).

The table gives each per generation, the search's share of the whole and
the rate of the whole relative to the cost alone, t(cost) / t(whole) (the
issue's goal: at least 0.5 for EDA_Q, 0.8 for UMDA).  ``--parts`` adds, for
each EDA_Q reading, the parts of one generation timed separately (one
vmapped call each, on a state after G generations): ask, the selection and
rewards, the table update with eq. (14), the metrics.  The measurement is
``edaq_jax.search.overhead.measure`` (the bench's search-work rows use it too).
"""

from __future__ import annotations

import os
import sys

from edaq_jax.search.overhead import DEFAULT_STRATEGIES, STRATEGY_NAMES, measure

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _cli  # noqa: E402


def markdown(result: dict, argv: list[str]) -> str:
    load = ", ".join(f"{x:.1f}" for x in result["load"])
    gaits = result["lanes"] * result["population"]
    lines = [
        f"`{_cli.command_line('search_overhead.py', argv)}` "
        f"(load average {load} at the end; ms per generation of {result['lanes']:,} lanes "
        f"x {result['population']}, medians of {result['repeats']}):",
        "",
        "| strategy | whole | search alone | cost alone | search share | "
        "rate / cost alone | gaits/s (whole) | bare | bare rate / cost alone |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        ms = {k: f"{1e3 * r[k]:.1f}" for k in ("whole_s", "search_s", "cost_s", "bare_s") if k in r}
        bare = r["bare_rate_vs_cost"]
        lines.append(
            f"| {r['strategy']} | {ms['whole_s']} | {ms['search_s']} | {ms['cost_s']} | "
            f"{r['search_share']:.0%} | {r['rate_vs_cost']:.2f} | "
            f"{gaits / r['whole_s']:,.0f} | {ms.get('bare_s', '-')} | "
            f"{'-' if bare is None else f'{bare:.2f}'} |"
        )
    with_parts = [r for r in result["rows"] if r["parts_s"]]
    if with_parts:
        names = list(with_parts[0]["parts_s"])
        lines += ["", "EDA_Q's parts, ms per generation (one vmapped call each):", ""]
        lines += ["| reading | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
        for r in with_parts:
            cells = (f"{1e3 * r['parts_s'][p]:.1f}" if p in r["parts_s"] else "-" for p in names)
            lines.append(f"| {r['strategy']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = _cli.parser("search_overhead.py", __doc__.split("\n\n")[0], None)
    p.add_argument(
        "--strategies",
        type=_cli.name_list("strategies", STRATEGY_NAMES),
        default=list(DEFAULT_STRATEGIES),
        help=f"comma list from {', '.join(STRATEGY_NAMES)} ({','.join(DEFAULT_STRATEGIES)})",
    )
    p.add_argument("--lanes", type=_cli.positive_int, default=10_000, help="(10000)")
    p.add_argument("--population", type=_cli.positive_int, default=16, help="(16)")
    p.add_argument("--generations", type=_cli.positive_int, default=4, help="per scan (4)")
    p.add_argument("--repeats", type=_cli.positive_int, default=5, help="(5)")
    p.add_argument("--bare", action="store_true", help="also time the run without history")
    p.add_argument("--parts", action="store_true", help="EDA_Q's parts timed separately")
    args = p.parse_args(argv)
    out = _cli.check_out(p, args.out)
    if args.population < 2:
        p.error(f"--population = {args.population}: must be >= 2")
    result = measure(
        args.strategies,
        args.lanes,
        args.population,
        args.generations,
        args.repeats,
        parts=args.parts,
        bare=args.bare,
        progress=not args.quiet,
    )
    text = markdown(result, argv)
    if out is not None:
        _cli.write_table_outputs(
            out,
            "search_overhead",
            result,
            [{k: v for k, v in r.items() if k != "parts_s"} for r in result["rows"]],
            text,
        )
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
