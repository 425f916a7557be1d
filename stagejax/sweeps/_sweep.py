"""Sweeps: full-factorial grids over the named parameters of a problem family, solved batch by batch.

Every case is a full optimization of the family's problem at the case's values, started from the nominal
optimum (or a given point). A batch is solved by one of two runners: "vmap", one jitted, vmapped ESGRA
solve whose batch axis is sharded over all JAX devices, or "threads", the single-case program (the one
the nominal solve compiled) run on each case by a pool of threads, one per core, each thread taking the
next case of the grid as soon as its last one is done. On a CPU with one JAX device the threads are the
default: no batch program to compile, and no case waits for the slowest one of a batch
(benchmarks/results/2026-12-17-sweep-threads.md). Each finished batch is written atomically under the
output folder, keyed by a hash of the arguments, so an interrupted sweep resumes where it stopped and a
rerun with the same arguments recomputes nothing. Failed cases are kept and flagged, never dropped.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import itertools
import json
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from .._cache import fingerprint, submit_traced
from ..nlp import ESGRA, Status, status_code, status_message
from ._batches import CaseQueue, Store, default_workers, flatten_result, load, write_atomic
from ._distributed import Exchange
from ._engine import compile_batch, compile_case, gather
from ._family import AbstractFamily, as_family
from ._table import OUTPUT, case_table, table_columns, write_tables

_FORMAT = 2  # bump when the stored batch layout changes: it enters the key, so old checkpoints are ignored
WARM_STARTS = ("auto", "nominal", "chain", "guess")
RUNNERS = ("auto", "vmap", "threads")
# A threads-runner sweep of at most this many cases gets its case program on the quick tier (LLVM level 0,
# stagejax/_upgrade.py): on VLM-1 the quick compile saves several seconds and costs about half a second
# per case, on two threads (benchmarks/results/2026-12-24-quick-tier.md).
QUICK_CASES = 16


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """A finished sweep.

    Attributes:
        label: the family's label.
        names: the grid parameter names, in grid order.
        axes: one array of values per name (the full factorial is their product, last name fastest).
        values: (N, len(names)) the parameter values of each case.
        columns: the table's column names, in CSV order.
        table: column name -> (N,) array (see `table_columns`).
        z: (N, n) the returned decision vectors.
        status_codes: (N,) `Status` codes.
        nominal: the nominal solve's objective and output columns (empty when the warm start was not
            the nominal optimum).
        key: hash of the arguments (the checkpoint folder name).
        computed_batches: ids of the batches solved by this call (empty on a complete resume).
        files: paths written (CSV, NPZ, figures).
        compile_s, solve_s: compile time (summed over the programs: a case's two, and a batch's two,
            compile side by side, so it can exceed the wall time) and the time spent solving batches in
            this call [s].
        runner: "vmap" or "threads", the runner that solved the batches.
        batch: cases per batch.
        cases_solved: cases solved by this call (the padding of a vmapped batch not counted).
    """

    label: str
    names: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    values: np.ndarray
    columns: tuple[str, ...]
    table: dict[str, np.ndarray]
    z: np.ndarray
    status_codes: np.ndarray
    nominal: dict[str, float]
    key: str
    computed_batches: tuple[int, ...]
    files: tuple[Path, ...]
    compile_s: float
    solve_s: float
    runner: str = "vmap"
    batch: int = 0
    cases_solved: int = 0

    @property
    def shape(self) -> tuple[int, ...]:
        """The grid shape, one entry per name."""
        return tuple(len(a) for a in self.axes)

    @property
    def converged(self) -> np.ndarray:
        """(N,) whether each case converged."""
        return self.table["converged"]

    def grid(self, column: str) -> np.ndarray:
        """A column reshaped to the grid (`shape`)."""
        return np.asarray(self.table[column]).reshape(self.shape)


def full_factorial(
    grid: Mapping[str, Sequence[float]],
) -> tuple[tuple[str, ...], tuple[np.ndarray, ...], np.ndarray]:
    """(names, axes, (N, len(names)) cases) of a grid, the last name varying fastest.

    Raises:
        ValueError: for an empty grid or an empty or non-finite axis.
    """
    if not grid:
        raise ValueError("sweep(grid=...) is empty; give e.g. {'r2': [0.12, 0.136, 0.15]}.")
    names = tuple(grid)
    axes = []
    for name in names:
        axis = np.atleast_1d(np.asarray(grid[name], dtype=float))
        if axis.ndim != 1 or axis.size == 0 or not np.all(np.isfinite(axis)):
            raise ValueError(
                f"sweep grid {name!r}: expected a non-empty 1-D list of finite values; got {axis}."
            )
        axes.append(axis)
    cases = np.array(list(itertools.product(*axes)), dtype=float).reshape(-1, len(names))
    return names, tuple(axes), cases


def family_fingerprint(family: AbstractFamily) -> str:
    """A hash of the family's structure, code and array values (part of the checkpoint key)."""
    h = hashlib.sha256()
    structure = fingerprint("sweep_family", type(family).build, (family,), None)
    # A family holding objects of unknown type gets no structural key; its repr is the best there is.
    h.update((structure or repr(family)).encode())
    for leaf in jax.tree_util.tree_leaves(family):
        if eqx.is_array(leaf):
            h.update(np.ascontiguousarray(np.asarray(leaf, dtype=float)).tobytes())
    return h.hexdigest()


def sweep_key(family: AbstractFamily, names, axes, batch, warm_start, solver: ESGRA, runner="vmap") -> str:
    """Hash of everything a sweep's results depend on (the checkpoint folder name).

    The runner ("vmap" or "threads") enters the key: the two agree to round-off, not bit for bit, so the
    batches of one sweep all come from one of them.
    """
    if isinstance(warm_start, str):
        warm = warm_start
    else:
        warm = hashlib.sha256(np.ascontiguousarray(np.asarray(warm_start, dtype=float)).tobytes()).hexdigest()
    record = {
        "format": _FORMAT,
        "family": family_fingerprint(family),
        "grid": {n: [float(v).hex() for v in a] for n, a in zip(names, axes, strict=True)},
        "batch": batch,
        "warm_start": warm,
        "solver": repr(solver),
        "x64": bool(jax.config.jax_enable_x64),
    }
    if runner != "vmap":  # the keys of vmapped sweeps are the ones they had before there were runners
        record["runner"] = runner
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


def _lines(first: int, size: int, line: int) -> list[int]:
    """The grid line of each of the cases first, ..., first + size - 1, `line` cases to a line (the last
    name varies fastest): the cases of a batch that chain share one (`CaseQueue`)."""
    return (np.arange(first, first + size) // line).tolist()


def _chains(n_cases: int, batch: int, line: int) -> int:
    """The number of chained tasks of a sweep: per batch, the grid lines it touches."""
    starts = range(0, n_cases, batch)
    return sum(len(set(_lines(first, min(batch, n_cases - first), line))) for first in starts)


def resolve_runner(runner: str, shard: bool = True) -> str:
    """The runner a sweep uses: "auto" is "threads" on a CPU with one JAX device per process, else "vmap".

    Raises:
        ValueError: for a runner not in `RUNNERS`.
    """
    if runner not in RUNNERS:
        raise ValueError(f"sweep(runner={runner!r}): use one of {RUNNERS}.")
    if runner != "auto":
        return runner
    # One CPU device per process (several processes share the batches out, stagejax/sweeps/_distributed.py).
    one_device = jax.local_device_count() == 1 or not shard
    return "threads" if jax.default_backend() == "cpu" and one_device else "vmap"


def _base_solve(family, base, solver, folder, write, quick=False):
    stored = load(folder / "base.npz") if folder is not None else None
    seconds = 0.0
    if stored is None:
        nominal_row = family.row()
        # The case's program depends on the guess's shape only: it is got (compiled, or loaded from the
        # cache) in a second thread while this one simulates the guess (XLA releases the GIL); the guess
        # starts once the program is traced, as in `stagejax.solve`, so that the two traces do not share
        # the GIL.
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            pending = submit_traced(
                pool, compile_case, family, nominal_row, np.zeros(base.layout.size), solver, quick
            )
            guess = base.guess()
            run, seconds = pending.result()
        stored = {k: v for k, v in flatten_result(run(nominal_row, guess)).items() if "multipliers" not in k}
        if write:
            write_atomic(folder / "base.npz", stored)
        code = int(stored["status"])
        if code != status_code(Status.converged):
            print(
                "sweep: warning: the nominal solve did not converge "
                f"({status_message(code)}); warm-starting from it anyway",
                file=sys.stderr,
            )
    nominal = {"objective": float(stored["objective"])}
    nominal.update({k.removeprefix(OUTPUT): float(v) for k, v in stored.items() if k.startswith(OUTPUT)})
    return stored["z"], nominal, seconds


def _start_arrays(z_start, nominal: dict[str, float]) -> dict[str, np.ndarray]:
    # The nominal optimum and its record, as the arrays process 0 sends the others.
    return {
        "z": np.asarray(z_start),
        "names": np.array(list(nominal)),
        "values": np.array(list(nominal.values())),
    }


def sweep(
    builder: AbstractFamily | Callable,
    grid: Mapping[str, Sequence[float]],
    *,
    nominal: Mapping[str, float] | None = None,
    batch: int = 32,
    out: str | os.PathLike | None = None,
    stem: str = "sweep",
    warm_start: str | np.ndarray = "auto",
    solver: ESGRA | None = None,
    shard: bool = True,
    runner: str = "auto",
    workers: int | None = None,
    progress: bool = True,
    figures: bool = True,
) -> SweepResult:
    """Full-factorial sweep of a problem family: one optimization per grid point, batch by batch.

    Arguments:
        builder: a problem family (`AbstractFamily`, e.g. `stagejax.scenarios.VLM1Family`) or a function
            `values -> TranscribedProblem` taking a dict of every parameter (see `FunctionFamily`); the
            problems must differ in numbers only (one structure).
        grid: parameter name -> values. The cases are the full factorial, the last name varying fastest.
        nominal: with a builder function: every parameter's nominal value (the warm start's point).
        batch: cases per batch, the unit of the checkpoints (at most the number of cases; with the
            "vmap" runner rounded up to a multiple of the device count, and the last batch padded with
            the nominal case, whose results are discarded).
        out: output folder for the CSV, NPZ, figures and the checkpoints (out/checkpoints/<key>/); None
            keeps everything in memory (no resume).
        stem: file name stem of the tables and figures in `out` (the names are appended).
        warm_start: "nominal" (solve the nominal problem once from its guess and start every case from
            its optimum), "chain" (threads runner: within a batch, the cases that differ only in the
            last name are solved in order by one thread, each from the optimum of the one before it when
            that converged, the first from the nominal optimum), "guess" (every case from the nominal
            problem's guess), an (n,) decision vector, or "auto" (the default: "chain" with the threads
            runner when the batches hold two chains or more on average, else "nominal").
            A chained case starts next to its solution and needs about half the cycles; its optimum
            agrees with the nominal start's to the solver's tolerance, not to round-off.
        solver: ESGRA options (default `ESGRA()`).
        shard: shard the batch axis over all JAX devices ("vmap" runner).
        runner: "vmap" (one vmapped solve per batch), "threads" (the single-case program on each case,
            `workers` threads) or "auto" ("threads" on a CPU with one JAX device, else "vmap").
        workers: threads of the "threads" runner (default: the cores this process may run on).
        progress: print a progress line (cases done, rate, ETA) to stderr.
        figures: write the family's figures (1-D and 2-D grids) into `out`.

    Returns:
        SweepResult; its table holds, per case, the values, the family's output columns, the objective
        and its derivative with respect to each name, cycles, status and the final P and Q.

    Raises:
        ValueError: for an unknown parameter name, warm start or runner, a bad grid, a batch or a worker
            count below 1, a warm-start vector of the wrong size, or a builder function without nominal
            values.
    """
    family = as_family(builder, nominal)
    solver = ESGRA() if solver is None else solver
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"sweep(batch={batch!r}) must be a positive integer.")
    runner = resolve_runner(runner, shard)
    if workers is None:
        workers = default_workers()
    elif not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"sweep(workers={workers!r}) must be a positive integer.")
    names, axes, cases = full_factorial(grid)
    family.check(names)
    if isinstance(warm_start, str) and warm_start not in WARM_STARTS:
        raise ValueError(f"sweep(warm_start={warm_start!r}): use one of {WARM_STARTS} or a decision vector.")
    if isinstance(warm_start, str) and warm_start == "chain" and runner != "threads":
        raise ValueError(
            "sweep(warm_start='chain') solves each case after its neighbour, one at a time: it needs "
            "runner='threads'; the vmap runner solves a batch at once (use warm_start='nominal')."
        )
    n_dev = len(jax.devices()) if shard and runner == "vmap" else 1
    # Never wider than the grid: a 3-case sweep in a batch of 32 would solve 29 padding cases.
    batch = min(batch, len(cases))
    batch = -(-batch // n_dev) * n_dev
    if isinstance(warm_start, str) and warm_start == "auto":
        # Chains only where a batch has two or more on average (a one-line batch would be one chain, on
        # one thread). The rule reads the grid and the batch only, so every process of a job, whatever
        # its threads, resolves it alike (and the table is the one-process table).
        many = _chains(len(cases), batch, len(axes[-1])) >= 2 * -(-len(cases) // batch)
        warm_start = "chain" if runner == "threads" and many else "nominal"
    nominal_row = family.row()
    columns_of = [family.names().index(n) for n in names]
    key = sweep_key(family, names, axes, batch, warm_start, solver, runner)
    folder = None if out is None else Path(out) / "checkpoints" / key
    # On several hosts (jax.distributed) every process computes the same gathered results; one writes.
    write = folder is not None and jax.process_index() == 0
    if write:
        folder.mkdir(parents=True, exist_ok=True)
        arguments = {
            "family": family.label,
            "grid": {n: a.tolist() for n, a in zip(names, axes, strict=True)},
            "batch": batch,
            "warm_start": warm_start if isinstance(warm_start, str) else "vector",
            "runner": runner,
        }
        (folder / "arguments.json").write_text(json.dumps(arguments, indent=1))

    if figures and out is not None and jax.process_index() == 0:
        from ..report._draw import preload

        preload()  # matplotlib is imported while the cases are solved
    # Built once: a generic family's base() calls its builder.
    base = family.base()
    n = base.layout.size
    if not isinstance(warm_start, str):
        z_start = np.asarray(warm_start, dtype=float)
        if z_start.shape != (n,):
            raise ValueError(f"sweep(warm_start=...) must have shape ({n},); got {z_start.shape}.")
    n_cases = cases.shape[0]
    store = Store(folder, write, n_cases, batch, progress and jax.process_index() == 0)
    # In a job of several processes (jax.distributed, stagejax/sweeps/_distributed.py) process 0 reads the
    # checkpoints and tells the others what is left; the threads runner deals the batches out between the
    # processes, the vmap runner shards every batch over all of them.
    exchange = Exchange(key) if jax.process_count() > 1 else None
    if exchange is None or exchange.lead:
        todo = store.load()
    if exchange is not None:
        left = exchange.share(
            "todo", {"todo": np.isin(np.arange(len(store.results)), todo)} if exchange.lead else None
        )
        todo = [int(b) for b in np.flatnonzero(left["todo"])]
        if exchange.lead:
            for b, arrays in enumerate(store.results):
                if arrays is not None:
                    exchange.publish(b, arrays)
    mine = exchange.mine(todo) if exchange is not None and runner == "threads" else todo

    def batch_rows(b):
        rows = cases[b * batch : (b + 1) * batch]
        padded = np.tile(nominal_row, (batch, 1))
        padded[: rows.shape[0], columns_of] = rows
        return rows, padded

    def finish(b, rows, arrays):
        arrays["sensitivities"] = arrays["sensitivities"][:, columns_of]
        arrays["values"] = rows
        if exchange is not None and runner == "threads":
            exchange.publish(b, arrays)
        store.put(b, arrays)

    # The batch's programs depend on the shapes only: they are got (traced and compiled, or loaded) in a
    # second thread while this one solves the nominal case. XLA compiles without holding the GIL, so on
    # a cold start the compiles overlap. The threads runner solves with the single case's programs.
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        pending = fetched = None
        if mine and runner == "vmap":
            template = np.tile(nominal_row, (batch, 1)), np.zeros((batch, n))
            pending = pool.submit(compile_batch, family, *template, solver, shard=shard)
        run, queue, compile_s = None, None, 0.0
        if exchange is not None and not exchange.lead and mine and runner == "threads":
            # While process 0 solves the nominal case (only the start's shape enters the program).
            run, compile_s = compile_case(family, nominal_row, np.zeros(n), solver)

        nominal_record: dict[str, float] = {}
        if isinstance(warm_start, str) and warm_start in ("nominal", "chain"):
            if exchange is None or exchange.lead:
                # A sweep of a few cases on the threads runner solves them on the quick tier: its saved
                # compile outweighs their slower solves (stagejax/_upgrade.py).
                quick = runner == "threads" and n_cases <= QUICK_CASES
                z_start, nominal_record, seconds = _base_solve(family, base, solver, folder, write, quick)
                compile_s += seconds
            if exchange is not None:
                start = exchange.share(
                    "start", _start_arrays(z_start, nominal_record) if exchange.lead else None
                )
                z_start = start["z"]
                nominal_record = dict(zip(start["names"].tolist(), start["values"].tolist(), strict=True))
        elif isinstance(warm_start, str):
            z_start = np.asarray(base.guess())

        started = time.perf_counter()
        store.start()
        z0 = np.tile(z_start, (batch, 1))
        if exchange is not None and exchange.lead:
            # Process 0 writes the others' batches as they arrive, while its threads solve its own.
            own = set(mine)
            others = [b for b in todo if b not in own]
            fetched = pool.submit(lambda: [store.put(b, exchange.fetch(b)) for b in others])
        waited = 0.0  # for the batch program: not solve time
        try:
            for b in mine:
                rows, padded = batch_rows(b)
                t = time.perf_counter()
                if run is None and runner == "vmap":
                    run, seconds = pending.result()
                    compile_s += seconds
                elif run is None:
                    # The nominal solve's program (in memory by now, with that warm start).
                    run, seconds = compile_case(family, nominal_row, z_start, solver)
                    compile_s += seconds
                waited += time.perf_counter() - t
                if runner == "vmap":
                    arrays = {
                        k: v[: rows.shape[0]] for k, v in flatten_result(gather(run(padded, z0))).items()
                    }
                else:
                    if queue is None:  # every case of this process's share is queued at once
                        queue = CaseQueue(
                            run,
                            z_start,
                            workers,
                            chained=isinstance(warm_start, str) and warm_start == "chain",
                        )
                        for later in mine:
                            size = store.size(later)
                            lines = _lines(later * batch, size, len(axes[-1]))
                            queue.submit(later, batch_rows(later)[1][:size], lines)
                    arrays = queue.collect(b)
                finish(b, rows, arrays)
        finally:
            if queue is not None:
                queue.close()
        if fetched is not None:
            fetched.result()
        elif exchange is not None:  # the other processes gather every batch they did not solve
            for b in range(len(store.results)):
                if store.results[b] is None:
                    store.results[b] = exchange.fetch(b)
        solve_s = time.perf_counter() - started - waited

    results = store.results

    merged = {k2: np.concatenate([r[k2] for r in results]) for k2 in results[0]}
    table = case_table(names, cases, merged)
    derived = family.derived(names, table)
    table.update(derived)
    result = SweepResult(
        label=family.label,
        names=names,
        axes=axes,
        values=cases,
        columns=tuple(table_columns(names, merged, derived)),
        table=table,
        z=merged["z"],
        status_codes=merged["status"].astype(int),
        nominal=nominal_record,
        key=key,
        computed_batches=tuple(todo),
        files=(),
        compile_s=compile_s,
        solve_s=solve_s,
        runner=runner,
        batch=batch,
        cases_solved=sum(store.size(b) for b in todo),
    )
    if out is not None and jax.process_index() == 0:
        path = Path(out) / f"{stem}_{'_'.join(names)}"
        files = write_tables(result, path, write_atomic)
        if figures:
            from ._figures import sweep_figures

            files += sweep_figures(result, path, family.figure_columns(), family.axis_label)
        result = dataclasses.replace(result, files=tuple(files))
    return result
