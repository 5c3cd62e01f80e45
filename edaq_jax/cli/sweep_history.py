"""history.npz written chunk by chunk, and the convergence quartiles read from it.

A sweep's histories are (runs, G) per metric: at a million runs of 100
generations, 2.5 GB. They are never all in memory: each group's chunk files
(checkpoints/, or parts/ over many processes) are read one at a time, in
run order, and their rows appended to one temporary ``.npy`` file per metric
beside history.npz; the files are then copied into history.npz's zip
members (``zipfile`` streams them from disk) inside an ``atomic_file``
(temporary file, fsync, rename). The arrays are named, typed and shaped as
``np.savez`` of the concatenated histories would write them, with the same
``.npy`` bytes. Best-so-far costs also go to a file of (G, runs) layout, so
that the convergence figure's quartiles per generation are computed from
one generation's column of every run at a time (``ConvergenceCurves``),
bit for bit what ``np.nanpercentile`` over the whole (runs, G) array gives.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import zipfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edaq_jax.cli.sweep_spec import METRICS, Group
from edaq_jax.io import atomic

__all__ = ["ConvergenceCurves", "configurations", "history_metrics", "write_history"]

# Bytes copied at a time from a temporary .npy into history.npz.
_COPY_BYTES = 1 << 18


def configurations(groups: Sequence[Group], results: Sequence[Any]) -> list[dict[str, Any]]:
    """One entry per (group, grid point): the rows it covers and its labels."""
    out = []
    for g, res in zip(groups, results, strict=True):
        for c in np.unique(res.table.configuration):
            idx = np.flatnonzero(res.table.configuration == c)
            values = {f: float(res.table.values[f][idx[0]]) for f in res.table.fields}
            out.append({"group": g, "result": res, "index": idx, "hyperparameters": values})
    return out


def quartiles(history: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q25, median, q75) over runs of a (runs, ...) array of best-so-far costs;
    non-finite values are left out (NaN where none is finite)."""
    h = history.astype(np.float64)
    h = np.where(np.isfinite(h), h, np.nan)
    q25, med, q75 = np.nanpercentile(h, [25, 50, 75], axis=0)
    return q25, med, q75


class ConvergenceCurves:
    """Each configuration's quartiles of the best cost so far, per generation.

    ``curves[i]`` is (q25, median, q75), each (G,), of ``configurations(...)[i]``.
    """

    def __init__(self, curves: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]):
        self._curves = list(curves)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._curves[i]

    def __len__(self) -> int:
        return len(self._curves)

    @classmethod
    def in_memory(cls, groups: Sequence[Group], results: Sequence[Any]) -> ConvergenceCurves:
        """From the results' own ``history["best_cost"]`` (a sweep held in memory)."""
        return cls(
            [
                quartiles(c["result"].history["best_cost"][c["index"]])
                for c in configurations(groups, results)
            ]
        )

    @classmethod
    def by_generation(
        cls, columns: Iterator[np.ndarray], groups: Sequence[Group], results: Sequence[Any]
    ) -> ConvergenceCurves:
        """From ``columns``: generation g's best-so-far cost of every run of the sweep
        (history.npz's row order), one generation at a time."""
        configs = configurations(groups, results)
        first_row = {id(r): start for r, start in zip(results, _starts(results), strict=True)}
        rows = [first_row[id(c["result"])] + c["index"] for c in configs]
        per_gen = [[] for _ in configs]
        for column in columns:
            for i, r in enumerate(rows):
                per_gen[i].append(quartiles(column[r]))
        return cls([tuple(np.array(q) for q in zip(*gens, strict=True)) for gens in per_gen])


def _starts(results: Sequence[Any]) -> list[int]:
    """Each group's first row in history.npz (the groups' runs one after another)."""
    return np.cumsum([0] + [len(r) for r in results[:-1]]).tolist()


def history_metrics(found: Iterable[str]) -> list[str]:
    """history.npz's metrics: every one of ``METRICS``, then any other ``found`` sorted
    (EDA_Q's transfer_entropy: NaN in the rows of strategies without it)."""
    return list(METRICS) + sorted(set(found) - set(METRICS))


def _npy_header(dtype: np.dtype, shape: tuple[int, ...]) -> bytes:
    """The header ``np.save`` writes for a C-ordered array of ``dtype`` and ``shape``."""
    buf = io.BytesIO()
    d = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_1_0(buf, d)
    return buf.getvalue()


def _member_headers(path: Path) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    """(dtype, shape) of each ``history/<metric>`` array of a chunk file, from the
    .npy headers alone (no array is read)."""
    out = {}
    with zipfile.ZipFile(path) as zf:
        for name in zf.namelist():
            if not (name.startswith("history/") and name.endswith(".npy")):
                continue
            with zf.open(name) as f:
                version = np.lib.format.read_magic(f)
                read = (
                    np.lib.format.read_array_header_1_0
                    if version == (1, 0)
                    else np.lib.format.read_array_header_2_0
                )
                shape, _, dtype = read(f)
            out[name[len("history/") : -len(".npy")]] = (dtype, shape)
    return out


def _blocks(source: Any) -> Iterator[Any]:
    """The results of a group's history source in run order: a ``SweepResult``
    holding its history, or a sequence of chunk files read one at a time."""
    if hasattr(source, "history"):
        yield source
        return
    from edaq_jax.search.sweep_results import SweepResult

    for path in source:
        yield SweepResult.load(path)


def _source_headers(source: Any) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    if hasattr(source, "history"):
        return {k: (v.dtype, v.shape) for k, v in source.history.items()}
    return _member_headers(Path(source[0]))


@contextlib.contextmanager
def _temp_files(target: Path, names: Sequence[str]) -> Iterator[dict[str, Any]]:
    """A temporary binary file per name beside ``target``, removed at the end.

    Named ``.<target name>.<8 characters>.tmp``, as the atomic writer's own
    temporary files, so that those a killed process left are removed when
    the folder's lock is next taken (``edaq_jax.io.rundir``: ``target`` is
    recorded in the folder's manifest before it is written).
    """
    files: dict[str, Any] = {}
    paths: list[str] = []
    try:
        for name in names:
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
            paths.append(tmp)
            files[name] = os.fdopen(fd, "w+b")
        yield files
    finally:
        for f in files.values():
            f.close()
        for tmp in paths:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


def write_history(
    path: Path,
    groups: Sequence[Group],
    results: Sequence[Any],
    sources: Sequence[Any],
    per_run: Mapping[str, np.ndarray],
) -> ConvergenceCurves:
    """Write history.npz from each group's history ``sources``; return the curves.

    Args:
      groups, results: the sweep's groups and each one's per-run results
        (their ``history`` is not read).
      sources: per group, where its histories are, in run order: a list of
        chunk files (``SweepResult.save`` files) or a ``SweepResult`` that
        holds them.
      per_run: the (runs, ...) arrays history.npz holds besides the metrics:
        ``run``, ``strategy``, ``seed`` first, ``best_key_poses`` last.

    Returns:
      The convergence figure's quartiles (``ConvergenceCurves``).

    Raises:
      DamagedFileError: a chunk file that no longer reads back intact, or
        whose runs are not the ones its group's result holds there.
    """
    from edaq_jax.search.sweep_results import DamagedFileError

    headers = [_source_headers(s) for s in sources]
    names = history_metrics(m for h in headers for m in h)
    num_runs = sum(len(r) for r in results)
    num_generations = results[0].num_generations
    dtypes = {}
    for m in names:
        # np.concatenate's dtype: a group without the metric gives float32 NaNs.
        kinds = [h[m][0] if m in h else np.dtype(np.float32) for h in headers]
        dtypes[m] = np.result_type(*kinds)
    shape = (num_runs, num_generations)
    with _temp_files(path, [*names, "best_cost.by_generation"]) as files:
        for m in names:
            files[m].write(_npy_header(dtypes[m], shape))
        by_gen = files["best_cost.by_generation"]
        by_gen_dtype = dtypes["best_cost"]
        for g, res, source, start in zip(groups, results, sources, _starts(results), strict=True):
            done = 0
            for part in _blocks(source):
                n = len(part)
                want = res.table.run_index[done : done + n]
                if not np.array_equal(part.table.run_index, want):
                    raise DamagedFileError(
                        f"a chunk file of {g.strategy_name} holds other runs than its rows"
                    )
                for m in names:
                    block = part.history.get(m)
                    if block is None:
                        block = np.full((n, num_generations), np.nan, np.float32)
                    files[m].write(np.ascontiguousarray(block, dtype=dtypes[m]).tobytes())
                best = np.asarray(part.history["best_cost"], dtype=by_gen_dtype)
                for gen in range(num_generations):
                    offset = (gen * num_runs + start + done) * by_gen_dtype.itemsize
                    os.pwrite(by_gen.fileno(), np.ascontiguousarray(best[:, gen]).tobytes(), offset)
                done += n
                del part, best
            if done != len(res):
                raise DamagedFileError(
                    f"the chunk files of group {g.strategy_name} hold {done} runs, not {len(res)}"
                )
        for f in files.values():
            f.flush()

        def columns() -> Iterator[np.ndarray]:
            size = num_runs * by_gen_dtype.itemsize
            for gen in range(num_generations):
                data = os.pread(by_gen.fileno(), size, gen * size)
                yield np.frombuffer(data, by_gen_dtype, count=num_runs)

        curves = ConvergenceCurves.by_generation(columns(), groups, results)
        first = ("run", "strategy", "seed")
        with (
            atomic.atomic_file(path) as out,
            zipfile.ZipFile(out, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf,
        ):
            for name in first:
                _write_member(zf, name, per_run[name])
            buffer = bytearray(_COPY_BYTES)
            for m in names:
                with zf.open(m + ".npy", "w", force_zip64=True) as dst:
                    files[m].seek(0)
                    _copy(files[m], dst, buffer)
            for name in per_run:
                if name not in first:
                    _write_member(zf, name, per_run[name])
    return curves


def _copy(src: Any, dst: Any, buffer: bytearray) -> None:
    """``src`` to ``dst`` through ``buffer`` (``shutil.copyfileobj`` would allocate a
    new bytes object per read, and a second while resizing it)."""
    view = memoryview(buffer)
    while n := src.readinto(buffer):
        dst.write(view[:n])


def _write_member(zf: zipfile.ZipFile, name: str, array: np.ndarray) -> None:
    """One array as ``np.savez`` writes it."""
    with zf.open(name + ".npy", "w", force_zip64=True) as dst:
        np.lib.format.write_array(dst, np.asanyarray(array), allow_pickle=True)
