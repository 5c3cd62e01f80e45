"""One sweep over many processes (jax.distributed): shares, parts and the merge.

Every process runs the same command. It computes its share of every group
(``sweeps.process_runs`` of the group's table) chunk by chunk into
parts/processIIII/, each chunk file written atomically; process 0 merges the
parts after a barrier into the files one process writes. docs/sweeps.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from edaq_jax.cli.common import check_stop
from edaq_jax.cli.sweep_folder import (
    LAYOUT_FILE,
    PARTS_DIR,
    PLAN_FILE,
    check_out,
    chunk_mismatch,
    chunk_provenance,
    clear_recorded,
    per_run,
    record,
    report_cleared,
    write_atomic,
)
from edaq_jax.cli.sweep_outputs import format_summary, summary, write_outputs
from edaq_jax.cli.sweep_spec import (
    PLAN_SEAL_KEY,
    Group,
    SweepInputError,
    SweepSpec,
    build_groups,
    load_config_file,
    parse_int,
    resolve_request,
)
from edaq_jax.io.config import NO_VALUE

__all__ = [
    "PROCESS_FLAGS",
    "PartsMissing",
    "ProcessOptions",
    "is_split",
    "main_processes",
    "merge_parts",
    "part_files",
    "process_options",
    "process_share",
    "run_part",
]

PROG = "edaq_jax.sweep"

PROCESS_FLAGS = (
    "coordinator",
    "num_processes",
    "process_id",
    "distributed",
    "init_timeout",
    "heartbeat_timeout",
)

INIT_TIMEOUT_S = 300  # jax.distributed.initialize's default

HEARTBEAT_TIMEOUT_S = 100  # likewise


@dataclasses.dataclass(frozen=True)
class ProcessOptions:
    """The jax.distributed flags; None where left to the cluster launcher (--distributed)."""

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    init_timeout_s: int
    heartbeat_timeout_s: int


class PartsMissing(RuntimeError):
    """The merge found a process's part missing or incomplete; the message names them."""


def process_options(values: dict[str, Any]) -> ProcessOptions | None:
    """Pop the many-process flags from ``values`` and check them; None if none is given."""
    given = {k: values.pop(k) for k in PROCESS_FLAGS if k in values}
    if not given:
        return None
    detect = bool(given.pop("distributed", False))
    names = ("coordinator", "num_processes", "process_id")
    explicit = [k for k in names if k in given]
    flag = lambda k: "--" + k.replace("_", "-")  # noqa: E731
    if not detect and len(explicit) < len(names):
        missing = ", ".join(flag(k) for k in names if k not in given)
        shown = ", ".join(flag(k) for k in given) or "none of the three"
        raise SweepInputError(
            shown,
            NO_VALUE,
            "--coordinator, --num-processes and --process-id together, or --distributed "
            "to detect them from the cluster launcher",
            reason=f"given without {missing}",
        )
    coordinator = given.get("coordinator")
    if coordinator is not None:
        host, sep, port = coordinator.rpartition(":")
        if not (sep and host and port.isdigit() and 1 <= int(port) <= 65535):
            raise SweepInputError("coordinator", coordinator, "HOST:PORT with a port in 1..65535")
    count = parse_int("num_processes", given["num_processes"]) if "num_processes" in given else None
    index = parse_int("process_id", given["process_id"], 0) if "process_id" in given else None
    if count is not None and index is not None and index >= count:
        raise SweepInputError("process_id", index, f"an integer in [0, num_processes = {count})")
    return ProcessOptions(
        coordinator=coordinator,
        num_processes=count,
        process_id=index,
        init_timeout_s=parse_int("init_timeout", given.get("init_timeout", INIT_TIMEOUT_S)),
        heartbeat_timeout_s=parse_int(
            "heartbeat_timeout", given.get("heartbeat_timeout", HEARTBEAT_TIMEOUT_S)
        ),
    )


def _part_path(out: Path, process: int, group: int, chunk: int) -> Path:
    return out / PARTS_DIR / f"process{process:04d}" / f"group{group:03d}-chunk{chunk:05d}.npz"


def is_split(out: Path) -> bool:
    return (out / PARTS_DIR / LAYOUT_FILE).exists()


def _other_split(count: int, out: Path, stored: int) -> SweepInputError:
    return SweepInputError(
        "num_processes",
        count,
        f"{stored} (or --resume {out} alone, in one process)",
        reason=f"{out} was split over {stored} processes",
    )


def _read_layout(out: Path) -> dict[str, Any]:
    path = out / PARTS_DIR / LAYOUT_FILE
    try:
        layout = json.loads(path.read_text())
        parse_int("num_processes", layout["num_processes"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SweepInputError(
            "resume",
            str(out),
            f"the folder of a sweep over many processes, holding {PARTS_DIR}/{LAYOUT_FILE} "
            "(resume a one-process sweep without the process flags)",
            reason=f"no readable {PARTS_DIR}/{LAYOUT_FILE}: {exc}",
        ) from None
    return layout


def process_share(groups: Sequence[Group], process: int, count: int) -> list[tuple[int, Any]]:
    """(group index, plan of the process's runs) for each group where it has runs."""
    from edaq_jax.search import sweeps

    share = []
    for gi, g in enumerate(groups):
        runs = sweeps.process_runs(g.plan.num_runs, process, count)
        if runs.stop > runs.start:
            share.append((gi, dataclasses.replace(g.plan, table=g.plan.table.take(runs))))
    return share


def _load_part(path: Path, group: Group, gi: int, plan: Any, chunk: int, process: int) -> Any:
    """The chunk file's result if it is readable and this sweep's chunk (its record:
    plan, group, chunk, process; its runs: exactly the chunk's); else None."""
    from edaq_jax.search import sweeps

    try:
        part = sweeps.SweepResult.load(path)
    except Exception:  # absent, truncated, not an npz, missing arrays: all incomplete
        return None
    provenance = chunk_provenance(group, gi, chunk, process=process)
    return None if chunk_mismatch(part, plan, chunk, provenance) else part


def run_part(
    out: Path, groups: Sequence[Group], process: int, count: int, quiet: bool = True
) -> int:
    """Compute the process's chunks missing or incomplete in parts/; how many it ran."""
    from tqdm import tqdm

    share = process_share(groups, process, count)
    todo = [
        (gi, plan, ci)
        for gi, plan in share
        for ci in range(plan.num_chunks)
        if _load_part(_part_path(out, process, gi, ci), groups[gi], gi, plan, ci, process) is None
    ]
    total = sum(plan.num_chunks for _, plan in share)
    _part_path(out, process, 0, 0).parent.mkdir(parents=True, exist_ok=True)
    bar = tqdm(
        total=total,
        initial=total - len(todo),
        unit="chunk",
        desc=f"process {process}/{count}",
        file=sys.stderr,
        disable=quiet,
        dynamic_ncols=True,
    )
    with bar:
        for gi, plan, ci in todo:
            check_stop()  # a safe point: between chunks
            part = plan.run_chunk(ci)
            part.provenance = chunk_provenance(groups[gi], gi, ci, process=process)
            part.save(_part_path(out, process, gi, ci))
            bar.update(1)
    return len(todo)


def part_files(out: Path, groups: Sequence[Group], count: int) -> list[list[Path]]:
    """Each group's chunk files over ``count`` processes, in run order (process
    shares are contiguous and in process order)."""
    files: list[list[Path]] = [[] for _ in groups]
    for process in range(count):
        for gi, plan in process_share(groups, process, count):
            files[gi] += [_part_path(out, process, gi, ci) for ci in range(plan.num_chunks)]
    return files


def merge_parts(out: Path, groups: Sequence[Group], count: int) -> list[Any]:
    """Each group's per-run results joined from the parts of ``count`` processes.

    Without histories, as ``sweep_tool.run_sweep``'s: they stay in the part
    files (``part_files``), read one at a time by ``write_outputs``.

    Raises:
      PartsMissing: naming every process whose part has a chunk missing,
        unreadable or holding other runs than its share.
    """
    from edaq_jax.search import sweeps

    pieces: list[list[Any]] = [[] for _ in groups]
    missing: dict[int, list[int]] = {}
    for process in range(count):
        share = process_share(groups, process, count)
        chunks = sum(plan.num_chunks for _, plan in share)
        for gi, plan in share:
            for ci in range(plan.num_chunks):
                path = _part_path(out, process, gi, ci)
                part = _load_part(path, groups[gi], gi, plan, ci, process)
                if part is None:
                    missing.setdefault(process, [0, chunks])[0] += 1
                else:
                    pieces[gi].append(per_run(part))
                del part
    if missing:
        names = ", ".join(str(p) for p in sorted(missing))
        detail = "; ".join(
            f"process {p}: {k} of {n} chunks" for p, (k, n) in sorted(missing.items())
        )
        raise PartsMissing(
            f"{PARTS_DIR}: the part of process(es) {names} of {count} is missing or incomplete "
            f"({detail}); nothing merged; rerun with --resume {out}"
        )
    return [sweeps.merge_results(p) for p in pieces]


def _set_up_parts(
    out: Path, spec: SweepSpec, count: int, resume: str | None, overwrite: bool
) -> str:
    """Process 0, before anyone computes: plan.json and parts/layout.json; returns its nonce.

    The nonce lets the other processes check that they see the same folder.
    """
    import secrets

    if resume is None:
        if overwrite:
            report_cleared(out, clear_recorded(out))
        out.mkdir(parents=True, exist_ok=True)
        record(out, out / PLAN_FILE)
        write_atomic(out / PLAN_FILE, json.dumps(spec.to_json(), indent=2) + "\n")
    else:
        stored = _read_layout(out)["num_processes"]
        if stored != count:
            raise _other_split(count, out, stored)
    (out / PARTS_DIR).mkdir(exist_ok=True)
    # Each process writes only into its own folder: recorded whole, by process 0.
    record(
        out, out / PARTS_DIR / LAYOUT_FILE, *(_part_path(out, i, 0, 0).parent for i in range(count))
    )
    nonce = secrets.token_hex(8)
    layout = {"num_processes": count, "nonce": nonce}
    write_atomic(out / PARTS_DIR / LAYOUT_FILE, json.dumps(layout, indent=2) + "\n")
    return nonce


def _request_mismatch(requests: Sequence[Mapping[str, Any]]) -> str | None:
    """A one-line error when the processes were not started alike (or one failed to plan)."""
    for i, r in enumerate(requests):
        if r["error"]:
            return f"process {i}: {r['error']}"
    first = requests[0]
    differ = {}
    for i, r in enumerate(requests[1:], start=1):
        # The plan's own seal differs whenever a field does: name the fields.
        fields = [
            k
            for k in first["sweep"]
            if k != PLAN_SEAL_KEY and r["sweep"].get(k) != first["sweep"][k]
        ]
        if not fields and r["sweep"] != first["sweep"]:
            fields = [PLAN_SEAL_KEY]
        fields += [k for k in ("out", "num_processes", "resume") if r[k] != first[k]]
        if fields:
            differ[i] = fields
    if not differ:
        return None
    what = "; ".join(f"process {i} in {', '.join(fs)}" for i, fs in differ.items())
    return (
        f"the processes were started with different sweeps: {what} differ from process 0; "
        "start every process with the same flags"
    )


def _finish_here(spec: SweepSpec, groups: Sequence[Group], out: Path, quiet: bool) -> int:
    """--resume DIR of a split sweep in this one process: every missing part, then the merge."""
    count = _read_layout(out)["num_processes"]
    try:
        for process in range(count):
            run_part(out, groups, process, count, quiet)
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted; continue with: python -m {PROG} --resume {out}", file=sys.stderr
        )
        return 130
    results = merge_parts(out, groups, count)
    _report(out, spec, groups, results, quiet, count)
    return 0


def _report(
    out: Path,
    spec: SweepSpec,
    groups: Sequence[Group],
    results: Sequence[Any],
    quiet: bool,
    count: int,
) -> None:
    write_outputs(out, spec, groups, results, history=part_files(out, groups, count))
    if not quiet:
        print(format_summary(summary(spec, groups, results), list(spec.grid)))
        print(f"outputs in {out}")


def main_processes(
    parser: argparse.ArgumentParser,
    values: dict[str, Any],
    config_file: str | None,
    resume: str | None,
    overwrite: bool,
    options: ProcessOptions | None,
) -> int:
    """The sweep in one of many processes (or, with ``options`` None, a split sweep's resume)."""
    try:
        if options is not None and resume is None and "out" not in values:
            if config_file is None or "out" not in load_config_file(config_file):
                raise SweepInputError(
                    "out",
                    NO_VALUE,
                    "--out DIR, a folder every process shares",
                    reason="required with many processes: each would pick its own "
                    "sweeps/<UTC timestamp>/",
                )
        spec, out, quiet = resolve_request(values, config_file, resume)
        if resume is None:
            check_out(out, overwrite)
        else:
            stored = _read_layout(out)["num_processes"]
            wanted = None if options is None else options.num_processes
            if wanted is not None and wanted != stored:
                raise _other_split(wanted, out, stored)
        if options is None:
            groups = build_groups(spec)
    except ValueError as exc:
        parser.error(str(exc))
    if options is None:
        return _finish_here(spec, groups, out, quiet)

    from jax.errors import JaxRuntimeError

    from edaq_jax.search import processes

    def timed_out(message: str) -> None:
        print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)
        os._exit(2)

    try:
        group = processes.start(
            options.coordinator,
            options.num_processes,
            options.process_id,
            init_timeout_s=options.init_timeout_s,
            heartbeat_timeout_s=options.heartbeat_timeout_s,
            on_timeout=timed_out,
        )
    except ValueError as exc:
        if options.coordinator is None:
            parser.error(
                str(
                    SweepInputError(
                        "distributed",
                        True,
                        "--coordinator HOST:PORT, --num-processes and --process-id",
                        reason="no cluster launcher detected (SLURM, Open MPI, ...) that "
                        f"gives the coordinator: {exc}",
                    )
                )
            )
        parser.error(str(exc))
    me, count = group.process_id, group.num_processes
    groups, error = [], None
    try:
        groups = build_groups(spec)
    except ValueError as exc:
        error = str(exc)
    request = {
        "sweep": spec.to_json(),
        "out": str(out.resolve()),
        "num_processes": count,
        "resume": resume is not None,
        "error": error,
    }
    try:
        requests = [json.loads(r) for r in group.exchange("request", json.dumps(request))]
        problem = _request_mismatch(requests)
        if problem is None and group.is_leader:
            try:
                setup = {"nonce": _set_up_parts(out, spec, count, resume, overwrite)}
            except (OSError, ValueError) as exc:
                setup = {"error": str(exc)}
            group.publish("setup", json.dumps(setup))
        elif problem is None:
            setup = json.loads(group.wait_for("setup"))
    except JaxRuntimeError as exc:
        text = " ".join(str(exc).split())[:300]
        print(
            f"{PROG}: error: process {me}: lost the other processes while setting up ({text})",
            file=sys.stderr,
        )
        return 1
    if problem is None and "error" in setup:
        problem = setup["error"]
    if problem is not None:
        group.close()
        parser.error(problem)

    failure = None
    try:
        layout = json.loads((out / PARTS_DIR / LAYOUT_FILE).read_text())
    except (OSError, ValueError):
        layout = {}
    if layout.get("nonce") != setup["nonce"]:
        failure = str(
            SweepInputError(
                "out",
                str(out),
                "a folder every process shares",
                reason=f"process {me} does not see process 0's {PARTS_DIR}/{LAYOUT_FILE} there",
            )
        )
    else:
        try:
            run_part(out, groups, me, count, quiet)
        except KeyboardInterrupt:
            failure = "interrupted"
        except Exception as exc:  # reported after the barrier; the merge names the part
            failure = f"process {me}: {type(exc).__name__}: {' '.join(str(exc).split())}"
    group.barrier()
    outcome: dict[str, Any] = {}
    if group.is_leader:
        try:
            results = merge_parts(out, groups, count)
            _report(out, spec, groups, results, quiet, count)
        except Exception as exc:  # tell the others before leaving
            outcome = {"error": " ".join(str(exc).split())}
        group.publish("finished", json.dumps(outcome))
    else:
        outcome = json.loads(group.wait_for_merge("finished"))
    group.close()
    if failure is not None:
        print(f"{PROG}: error: {failure}; continue with --resume {out}", file=sys.stderr)
        return 130 if failure == "interrupted" else 1
    if "error" in outcome:
        who = "" if group.is_leader else "process 0: "
        print(f"{PROG}: error: {who}{outcome['error']}", file=sys.stderr)
        return 1
    return 0
