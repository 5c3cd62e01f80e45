"""What a sweep returns: ``SweepResult`` (numpy arrays in run order), its .npz file
with a sha256 record, ``merge_results`` of a table's slices, and the summary
of each run's best gait.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from edaq_jax.biped.problem import GaitProblem, gait_report
from edaq_jax.search.sweep_table import RunTable

__all__ = [
    "DamagedFileError",
    "SweepResult",
    "best_gait_summary",
    "merge_results",
]


@dataclasses.dataclass
class SweepResult:
    """Outcome of a sweep (or of a slice of one); numpy arrays, run order.

    Attributes:
      table: the runs (seed and hyperparameters of each).
      best_cost: (R,) best cost of each run (+inf if none was finite).
      best_key_poses: (R, Nm, Nq) radians, each run's best gait.
      feasible: (R,) bool, the best gait satisfies every constraint.
      zmp_margin_min_m: (R,) min over samples of the best gait's distance
        from the ZMP to the nearer support edge (NaN for a problem that is not
        a ``GaitProblem``).
      peak_torque_nm: (R,) max |tau| over samples and joints (NaN likewise).
      history: metric -> (R, G), each run's per-generation ``tell`` metrics
        (``best_cost`` is the best so far).
      num_generations, population_size: G and N (evaluations = N * G per run).
      provenance: what a caller recorded about where the result belongs (the
        sweep tool: its plan's sha256, group and chunk), saved with it and
        read back by ``load``; empty for a slice or a merge.
    """

    table: RunTable
    best_cost: np.ndarray
    best_key_poses: np.ndarray
    feasible: np.ndarray
    zmp_margin_min_m: np.ndarray
    peak_torque_nm: np.ndarray
    history: dict[str, np.ndarray]
    num_generations: int
    population_size: int
    provenance: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.table)

    @property
    def evaluations(self) -> int:
        """Cost evaluations per run: population size x generations."""
        return self.population_size * self.num_generations

    _ARRAYS = ("best_cost", "best_key_poses", "feasible", "zmp_margin_min_m", "peak_torque_nm")

    def take(self, index: Any) -> SweepResult:
        """The runs ``index`` (slice or integer array) of this result."""
        return dataclasses.replace(
            self,
            provenance={},
            table=self.table.take(index),
            history={k: v[index] for k, v in self.history.items()},
            **{k: getattr(self, k)[index] for k in self._ARRAYS},
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write to an .npz atomically (a temporary file, fsync, then rename).

        The file holds a sha256 of all its arrays (``integrity``), which
        ``load`` checks besides the zip format's CRC-32 of each array.
        """
        path = Path(path)
        arrays = {k: getattr(self, k) for k in self._ARRAYS}
        arrays.update({f"history/{k}": v for k, v in self.history.items()})
        arrays.update({f"values/{k}": v for k, v in self.table.values.items()})
        arrays.update(
            seeds=self.table.seeds,
            configuration=self.table.configuration,
            run_index=self.table.run_index,
        )
        meta = {
            "swept": list(self.table.swept),
            "num_generations": self.num_generations,
            "population_size": self.population_size,
            "provenance": dict(self.provenance),
        }
        arrays["meta"] = np.asarray(json.dumps(meta))
        arrays[_INTEGRITY_KEY] = np.asarray(_arrays_digest(arrays))
        from edaq_jax.io.export import write_npz_atomic

        write_npz_atomic(path, arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> SweepResult:
        """Read a result written by ``save``.

        Raises:
          DamagedFileError: the file is truncated, fails a CRC-32 or its sha256
            record, or lacks an array (``OSError`` if it cannot be read at all).
        """
        try:
            # Our own file object: np.load leaks its own when the zip is unreadable.
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
            if _INTEGRITY_KEY in data:
                recorded = str(data.pop(_INTEGRITY_KEY))
                if recorded != _arrays_digest(data):
                    raise DamagedFileError(f"{path}: arrays differ from their sha256 record")
            return cls._from_arrays(data)
        except (zipfile.BadZipFile, EOFError, KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, DamagedFileError):
                raise
            raise DamagedFileError(f"{path}: damaged ({type(exc).__name__}: {exc})") from None

    @classmethod
    def _from_arrays(cls, data: Mapping[str, np.ndarray]) -> SweepResult:
        files = list(data)
        meta = json.loads(str(data["meta"]))
        table = RunTable(
            seeds=data["seeds"],
            values={k.split("/", 1)[1]: data[k] for k in files if k.startswith("values/")},
            swept=tuple(meta["swept"]),
            configuration=data["configuration"],
            run_index=data["run_index"],
        )
        return cls(
            table=table,
            history={k.split("/", 1)[1]: data[k] for k in files if k.startswith("history/")},
            num_generations=int(meta["num_generations"]),
            population_size=int(meta["population_size"]),
            provenance=dict(meta.get("provenance", {})),
            **{k: data[k] for k in cls._ARRAYS},
        )


_INTEGRITY_KEY = "integrity"


class DamagedFileError(ValueError):
    """A sweep result file that is truncated or whose bytes changed since ``save``."""


def _arrays_digest(arrays: Mapping[str, Any]) -> str:
    """sha256 over every array's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def merge_results(parts: Sequence[SweepResult]) -> SweepResult:
    """Join results of one table's slices (chunks, processes) in run-index order."""
    if not parts:
        raise ValueError("parts = []: must hold at least one SweepResult")
    first = parts[0]
    for p in parts[1:]:
        if (p.num_generations, p.population_size, p.table.fields) != (
            first.num_generations,
            first.population_size,
            first.table.fields,
        ):
            raise ValueError("merge_results: parts come from different sweeps")
    cat = lambda xs: np.concatenate(list(xs))  # noqa: E731
    index = cat(p.table.run_index for p in parts)
    order = np.argsort(index, kind="stable")
    if np.any(np.diff(index[order]) == 0):
        raise ValueError("merge_results: a run appears in more than one part")
    table = RunTable(
        seeds=cat(p.table.seeds for p in parts)[order],
        values={k: cat(p.table.values[k] for p in parts)[order] for k in first.table.fields},
        swept=first.table.swept,
        configuration=cat(p.table.configuration for p in parts)[order],
        run_index=index[order],
    )
    return SweepResult(
        table=table,
        history={k: cat(p.history[k] for p in parts)[order] for k in first.history},
        num_generations=first.num_generations,
        population_size=first.population_size,
        **{k: cat(getattr(p, k) for p in parts)[order] for k in SweepResult._ARRAYS},
    )


# Best-gait summaries ---------------------------------------------------------

_SUMMARY_BLOCK = 256


@jax.jit
def _gait_summary(problem: GaitProblem, key_poses: jax.Array) -> dict[str, jax.Array]:
    report = jax.vmap(gait_report, in_axes=(None, 0))(problem, key_poses)
    return {
        "feasible": report.feasible,
        "zmp_margin_min_m": jnp.min(report.zmp_margin_m, axis=-1),
        "peak_torque_nm": jnp.max(jnp.abs(report.tau), axis=(-2, -1)),
    }


def best_gait_summary(problem: Any, key_poses: Any) -> dict[str, np.ndarray]:
    """Feasibility, minimum ZMP margin and peak torque of a batch of gaits.

    One jitted ``jax.vmap(gait_report)`` per block of 256 gaits (the last
    block padded, so one compilation serves any batch size).

    Args:
      key_poses: (R, Nm, Nq) radians.

    Returns:
      ``feasible`` (R,) bool, ``zmp_margin_min_m`` (R,) m, ``peak_torque_nm``
      (R,) N m. For a problem that is not a ``GaitProblem`` ``feasible`` comes
      from ``problem.population_cost_and_aux`` (False where it has none) and
      the other two are NaN.
    """
    key_poses = np.asarray(key_poses)
    r = key_poses.shape[0]
    if not isinstance(problem, GaitProblem):
        _, aux = problem.population_cost_and_aux(jnp.asarray(key_poses))
        feasible = np.asarray(aux.get("feasible", np.zeros(r, bool)), dtype=bool).reshape(r)
        nan = np.full(r, np.nan)
        return {"feasible": feasible, "zmp_margin_min_m": nan, "peak_torque_nm": nan.copy()}
    block = _SUMMARY_BLOCK
    padded = -(-r // block) * block
    x = np.concatenate([key_poses, np.repeat(key_poses[-1:], padded - r, axis=0)])
    parts = [_gait_summary(problem, jnp.asarray(x[i : i + block])) for i in range(0, padded, block)]
    return {k: np.concatenate([np.asarray(p[k]) for p in parts])[:r] for k in parts[0]}
