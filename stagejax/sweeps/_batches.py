"""The pieces a sweep's batch loop is made of: checkpoint files, the progress line, and the queue of the
"threads" runner."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path

import jax
import numpy as np

from ._engine import CaseResult
from ._table import OUTPUT


def write_atomic(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    # np.savez on a file object (so no ".npz" is appended), fsync, then rename: a reader never sees a
    # half-written batch, and an interrupted write leaves only a stray .tmp file.
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_arrays(source) -> dict[str, np.ndarray]:
    """The arrays of an NPZ file (a path or a file object), read into memory."""
    with np.load(source) as f:
        return {k: f[k] for k in f.files}


def load(path: Path) -> dict[str, np.ndarray] | None:
    try:
        return read_arrays(path)
    except (OSError, ValueError, EOFError):
        return None  # absent or unreadable (e.g. truncated by a crash): recompute it


def flatten_result(r: CaseResult) -> dict[str, np.ndarray]:
    out = {}
    for field in dataclasses.fields(r):
        value = getattr(r, field.name)
        if field.name == "multipliers":
            for sub in ("eq", "ineq", "lower", "upper"):
                out[f"multipliers.{sub}"] = np.asarray(getattr(value, sub))
        elif field.name == "outputs":
            for sub, v in value.items():
                out[OUTPUT + sub] = np.asarray(v)
        else:
            out[field.name] = np.asarray(value)
    return out


def progress(done: int, total: int, started: float, computed: int, stream=None) -> None:
    stream = sys.stderr if stream is None else stream
    elapsed = time.perf_counter() - started
    rate = computed / elapsed if elapsed > 0 and computed else float("nan")
    eta = (total - done) / rate if rate == rate and rate > 0 else float("nan")
    eta_text = f"{eta:.0f} s" if eta == eta else "?"
    rate_text = f"{rate:.2f} cases/s" if rate == rate else "- cases/s"
    end = "\n" if done >= total else ""
    print(f"\rsweep: {done}/{total} cases, {rate_text}, ETA {eta_text}   ", end=end, file=stream, flush=True)


def default_workers() -> int:
    """Threads of the "threads" runner: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on every platform
        return max(1, os.cpu_count() or 1)


class CaseQueue:
    """The threads runner: every pending case of the sweep is queued at once, so a thread takes the next
    case (of a later batch, too) as soon as its last one is done, and a batch is collected, in order, when
    all its cases are. XLA runs a compiled program without holding the GIL, so the threads solve side by
    side.

    With `chained`, a run of consecutive cases of a batch that lie on one grid line is one task: its cases
    are solved in order, each from the optimum of the one before it when that converged (else, and for the
    first, from `z0`). Which cases chain depends on the batches only, never on the threads' timing."""

    def __init__(self, run, z0, workers: int, chained: bool = False):
        self._run, self._z0, self._chained = run, z0, chained
        self._pool = concurrent.futures.ThreadPoolExecutor(workers)
        self._pending: dict[int, list] = {}

    def _solve(self, rows) -> list[dict[str, np.ndarray]]:
        z0, out = self._z0, []
        for row in rows:
            result = jax.block_until_ready(self._run(row, z0))
            out.append(flatten_result(result))
            z0 = result.z if self._chained and bool(result.success) else self._z0
        return out

    def submit(self, b: int, rows, lines=None) -> None:
        """Queue the cases `rows` of batch b; `lines[k]` is the grid line of case k (a chain shares one;
        without `chained` or `lines` every case is a task of its own)."""
        if not self._chained or lines is None:
            lines = range(len(rows))
        cuts = [k for k in range(1, len(rows)) if lines[k] != lines[k - 1]]
        self._pending[b] = [
            self._pool.submit(self._solve, rows[lo:hi])
            for lo, hi in zip([0, *cuts], [*cuts, len(rows)], strict=True)
        ]

    def collect(self, b: int) -> dict[str, np.ndarray]:
        """The cases of batch b stacked like a vmapped batch's (waits for them)."""
        solved = [r for f in self._pending.pop(b) for r in f.result()]
        return {k: np.stack([r[k] for r in solved]) for k in solved[0]}

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class Store:
    """The batches of one sweep: read from its checkpoint folder, written there as they are solved (only
    by the process that writes), and counted on the progress line. `put` may be called from several
    threads."""

    def __init__(self, folder: Path | None, write: bool, n_cases: int, batch: int, show_progress: bool):
        self.folder, self.write, self.n_cases, self.batch = folder, write, n_cases, batch
        self.results: list[dict[str, np.ndarray] | None] = [None] * (-(-n_cases // batch))
        self._show = show_progress
        self._lock = threading.Lock()
        self.done = 0
        self._done_before, self._started = 0, time.perf_counter()

    def size(self, b: int) -> int:
        """The number of cases of batch b (the last one may be short)."""
        return min(self.batch, self.n_cases - b * self.batch)

    def load(self) -> list[int]:
        """Read the finished batches from the folder; returns the ids of those still to solve."""
        if self.folder is not None:
            for b in range(len(self.results)):
                self.results[b] = load(self.folder / f"batch_{b:05d}.npz")
        todo = [b for b, r in enumerate(self.results) if r is None]
        self.done = self._done_before = self.n_cases - sum(self.size(b) for b in todo)
        return todo

    def start(self) -> None:
        """Start the clock of the progress line's rate."""
        self._started = time.perf_counter()
        if self._show:
            progress(self.done, self.n_cases, self._started, 0)

    def put(self, b: int, arrays: dict[str, np.ndarray]) -> None:
        """Keep batch b (and write it, with a line in computed.log, when this process writes)."""
        with self._lock:
            if self.write:
                write_atomic(self.folder / f"batch_{b:05d}.npz", arrays)
                with open(self.folder / "computed.log", "a") as log:
                    log.write(f"{b}\n")
            self.results[b] = arrays
            self.done += self.size(b)
            if self._show:
                progress(self.done, self.n_cases, self._started, self.done - self._done_before)
