"""Technology-level sweeps of the VLM-1 staging optimization: full-factorial grids over ms0, r, Isp, thrust.

Every case is a full staging optimization (the scenario's free sizing, the trajectory and the payload),
warm-started from the nominal optimum, solved in batches by one jitted, vmapped ESGRA solve whose batch
axis is sharded over all JAX devices. Each finished batch is written atomically under the output folder,
keyed by a hash of the arguments, so an interrupted sweep resumes where it stopped and a rerun with the
same arguments recomputes nothing.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..nlp import ESGRA, Multipliers, Status
from ..scenarios.vehicle_data import VehicleData, load_vehicle_data
from ..scenarios.vlm1 import SWEEP_SEGMENTS, vlm1_problem, vlm1_transcription
from ..transcription import transcribe
from ._engine import CaseResult, compile_batch, compile_case, gather, stack_values
from ._values import VehicleValues, find_vehicle, named_derivatives, nominal_value, parse_name, values_for

_FORMAT = 1  # bump when the stored batch layout changes: it enters the key, so old checkpoints are ignored
WARM_STARTS = ("nominal", "guess")


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """A finished sweep.

    Attributes:
        scenario, transcription, segments: the configuration.
        names: the grid parameter names, in grid order.
        axes: one array of values per name (the full factorial is their product, last name fastest).
        values: (N, len(names)) the parameter values of each case.
        table: column name -> (N,) array; the CSV columns (see `COLUMNS`).
        z: (N, n) the returned decision vectors.
        status_codes: (N,) `Status` codes.
        nominal_payload_kg: payload of the base solve (NaN when the warm start was not the nominal optimum).
        key: hash of the arguments (the checkpoint folder name).
        computed_batches: ids of the batches solved by this call (empty on a complete resume).
        files: paths written (CSV, NPZ, figures).
        compile_s, solve_s: compile time and the time spent solving batches in this call [s].
    """

    scenario: str
    transcription: str
    segments: int
    names: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    values: np.ndarray
    table: dict[str, np.ndarray]
    z: np.ndarray
    status_codes: np.ndarray
    nominal_payload_kg: float
    key: str
    computed_batches: tuple[int, ...]
    files: tuple[Path, ...]
    compile_s: float
    solve_s: float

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


def columns(names: Sequence[str]) -> list[str]:
    """The CSV columns of a sweep over `names`, in order."""
    return [
        "case",
        *names,
        "payload_kg",
        "mp1_kg",
        "mp2_kg",
        "split",
        "liftoff_kg",
        *[f"dpayload_d{n}" for n in names],
        "cycles",
        "status",
        "converged",
        "altitude_err_m",
        "speed_err_m_s",
        "inclination_err_deg",
    ]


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


def _data_fingerprint(data: VehicleData) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(data):
        h.update(np.asarray(leaf, dtype=float).tobytes())
    h.update(repr((data.phases, data.stage_burn_times)).encode())
    return h.hexdigest()


def sweep_key(
    scenario, transcription, segments, names, axes, batch, warm_start, data: VehicleData, solver: ESGRA
) -> str:
    """Hash of everything a sweep's results depend on (the checkpoint folder name)."""
    if isinstance(warm_start, str):
        warm = warm_start
    else:
        warm = hashlib.sha256(np.ascontiguousarray(np.asarray(warm_start, dtype=float)).tobytes()).hexdigest()
    record = {
        "format": _FORMAT,
        "scenario": scenario,
        "transcription": transcription,
        "segments": segments,
        "grid": {n: [float(v).hex() for v in a] for n, a in zip(names, axes, strict=True)},
        "batch": batch,
        "warm_start": warm,
        "data": _data_fingerprint(data),
        "solver": repr(solver),
        "x64": bool(jax.config.jax_enable_x64),
    }
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


def _write_atomic(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    # np.savez on a file object (so no ".npz" is appended), fsync, then rename: a reader never sees a
    # half-written batch, and an interrupted write leaves only a stray .tmp file.
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _load(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError):
        return None  # absent or unreadable (e.g. truncated by a crash): recompute it


def _flatten_result(r: CaseResult) -> dict[str, np.ndarray]:
    out = {}
    for field in dataclasses.fields(r):
        value = getattr(r, field.name)
        if isinstance(value, VehicleValues):
            for sub in ("ms0", "r", "isp", "thrust_vac", "mp_ref"):
                out[f"dpayload.{sub}"] = np.asarray(getattr(value, sub))
        elif isinstance(value, Multipliers):
            for sub in ("eq", "ineq", "lower", "upper"):
                out[f"multipliers.{sub}"] = np.asarray(getattr(value, sub))
        else:
            out[field.name] = np.asarray(value)
    return out


def _progress(done: int, total: int, started: float, computed: int, stream=None) -> None:
    stream = sys.stderr if stream is None else stream
    elapsed = time.perf_counter() - started
    rate = computed / elapsed if elapsed > 0 and computed else float("nan")
    eta = (total - done) / rate if rate == rate and rate > 0 else float("nan")
    eta_text = f"{eta:.0f} s" if eta == eta else "?"
    rate_text = f"{rate:.2f} cases/s" if rate == rate else "- cases/s"
    end = "\n" if done >= total else ""
    print(f"\rsweep: {done}/{total} cases, {rate_text}, ETA {eta_text}   ", end=end, file=stream, flush=True)


def sweep(
    scenario: str,
    grid: Mapping[str, Sequence[float]],
    transcription: str = "collocation",
    segments: int = SWEEP_SEGMENTS,
    batch: int = 32,
    out: str | os.PathLike | None = None,
    warm_start: str | np.ndarray = "nominal",
    data: VehicleData | None = None,
    solver: ESGRA | None = None,
    shard: bool = True,
    progress: bool = True,
    figures: bool = True,
) -> SweepResult:
    """Full-factorial technology-level sweep of the VLM-1 staging optimization.

    Every case is the scenario's full optimization (free sizing, trajectory, payload) with the vehicle's
    array values replaced, so one jitted, vmapped solve serves all cases. Failed cases are kept and
    flagged (status message, converged = False), never dropped.

    Arguments:
        scenario: "nominal", "1" or "2" (see `stagejax.scenarios.vlm1.SCENARIOS`).
        grid: parameter name -> values; names ms0<k> [kg], r<k> [-], isp<k> [s], thrust<k> [N],
            mp_ref<k> [kg] (k the 1-based stage) or mp12_scale [-] (mp_ref of stages 1 and 2 together).
            The cases are the full factorial, the last name varying fastest.
        transcription: "collocation" (Hermite-Simpson) or "shooting".
        segments: segments per phase.
        batch: cases per vmapped solve (at most the number of cases, rounded up to a multiple of the
            device count; the last batch is padded with the nominal case, whose results are discarded).
        out: output folder for the CSV, NPZ, figures and the checkpoints (out/checkpoints/<key>/); None
            keeps everything in memory (no resume).
        warm_start: "nominal" (solve the nominal case once from the default guess and start every case from
            its optimum), "guess" (every case from the default guess) or an (n,) decision vector.
        data: vehicle data (default the packaged vlm1.toml); the nominal point of the grid.
        solver: ESGRA options (default `ESGRA()`: eps_q = 1e-10, tighter than single VLM-1 solves, so that
            batched and single solves agree to 1e-6 kg; cases that stall at the round-off floor are flagged).
        shard: shard the batch axis over all JAX devices.
        progress: print a progress line (cases done, rate, ETA) to stderr.
        figures: write the payload and propellant-split figures (2-D or 1-D grids) into `out`.

    Returns:
        SweepResult.

    Raises:
        ValueError: for an unknown scenario, transcription, parameter name or warm start, a bad grid, a
            batch below 1, or a warm-start vector of the wrong size.
    """
    data = load_vehicle_data() if data is None else data
    solver = ESGRA() if solver is None else solver
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"sweep(batch={batch!r}) must be a positive integer.")
    names, axes, cases = full_factorial(grid)
    n_stages = data.vehicle.n_stages
    for name in names:
        parse_name(name, n_stages)
    if isinstance(warm_start, str) and warm_start not in WARM_STARTS:
        raise ValueError(f"sweep(warm_start={warm_start!r}): use one of {WARM_STARTS} or a decision vector.")
    n_dev = len(jax.devices()) if shard else 1
    # Never wider than the grid: a 3-case sweep in a batch of 32 would solve 29 padding cases.
    batch = min(batch, len(cases))
    batch = -(-batch // n_dev) * n_dev
    tp = transcribe(vlm1_problem(scenario, data=data), vlm1_transcription(transcription, segments))
    base = VehicleValues.of(find_vehicle(tp))
    key = sweep_key(scenario, transcription, segments, names, axes, batch, warm_start, data, solver)
    folder = None if out is None else Path(out) / "checkpoints" / key
    # On several hosts (jax.distributed) every process computes the same gathered results; one writes.
    write = folder is not None and jax.process_index() == 0
    if write:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "arguments.json").write_text(
            json.dumps(
                {
                    "scenario": scenario,
                    "transcription": transcription,
                    "segments": segments,
                    "grid": {n: a.tolist() for n, a in zip(names, axes, strict=True)},
                    "batch": batch,
                    "warm_start": warm_start if isinstance(warm_start, str) else "vector",
                },
                indent=1,
            )
        )

    compile_s = 0.0
    nominal_payload = float("nan")
    if isinstance(warm_start, str) and warm_start == "nominal":
        stored = _load(folder / "base.npz") if folder is not None else None
        if stored is None:
            guess = tp.guess()
            run_case, seconds = compile_case(tp, base, guess, solver)
            compile_s += seconds
            r = run_case(base, guess)
            stored = {
                "z": np.asarray(r.z),
                "payload_kg": np.asarray(r.payload_kg),
                "status": np.asarray(r.status),
            }
            if write:
                _write_atomic(folder / "base.npz", stored)
            if not bool(stored["status"] == int(Status.converged._value)):
                print(
                    "sweep: warning: the nominal solve did not converge "
                    f"({Status._index_to_message[int(stored['status'])]}); warm-starting from it anyway",
                    file=sys.stderr,
                )
        z_start = stored["z"]
        nominal_payload = float(stored["payload_kg"])
    elif isinstance(warm_start, str):
        z_start = np.asarray(tp.guess())
    else:
        z_start = np.asarray(warm_start, dtype=float)
        if z_start.shape != (tp.layout.size,):
            raise ValueError(
                f"sweep(warm_start=...) must have shape ({tp.layout.size},); got {z_start.shape}."
            )

    n_cases = cases.shape[0]
    n_batches = -(-n_cases // batch)
    results: list[dict[str, np.ndarray] | None] = [None] * n_batches
    if folder is not None:
        for b in range(n_batches):
            results[b] = _load(folder / f"batch_{b:05d}.npz")
    todo = [b for b in range(n_batches) if results[b] is None]
    done = n_cases - sum(min(batch, n_cases - b * batch) for b in todo)
    done_before = done
    started = time.perf_counter()
    if progress:
        _progress(done, n_cases, started, 0)
    computed, solve_s = [], 0.0
    run = None
    for b in todo:
        rows = cases[b * batch : (b + 1) * batch]
        k = rows.shape[0]
        padded = np.concatenate([rows, np.tile([[nominal_value(base, n) for n in names]], (batch - k, 1))])
        values = stack_values([values_for(base, names, jnp.asarray(row)) for row in padded])
        z0 = jnp.tile(jnp.asarray(z_start), (batch, 1))
        if run is None:
            run, seconds = compile_batch(tp, values, z0, solver, shard=shard)
            compile_s += seconds
        t = time.perf_counter()
        r = run(values, z0)
        arrays = {k2: v[:k] for k2, v in _flatten_result(gather(r)).items()}
        solve_s += time.perf_counter() - t
        arrays["values"] = rows
        if write:
            _write_atomic(folder / f"batch_{b:05d}.npz", arrays)
            with open(folder / "computed.log", "a") as log:
                log.write(f"{b}\n")
        results[b] = arrays
        computed.append(b)
        done += k
        if progress:
            _progress(done, n_cases, started, done - done_before)

    merged = {k2: np.concatenate([r[k2] for r in results]) for k2 in results[0]}
    table = _table(names, cases, merged, base)
    files: list[Path] = []
    result = SweepResult(
        scenario=scenario,
        transcription=transcription,
        segments=segments,
        names=names,
        axes=axes,
        values=cases,
        table=table,
        z=merged["z"],
        status_codes=merged["status"].astype(int),
        nominal_payload_kg=nominal_payload,
        key=key,
        computed_batches=tuple(computed),
        files=(),
        compile_s=compile_s,
        solve_s=solve_s,
    )
    if out is not None and jax.process_index() == 0:
        stem = Path(out) / f"sweep_{scenario}_{'_'.join(names)}"
        files += write_tables(result, stem)
        if figures:
            from ._figures import sweep_figures

            files += sweep_figures(result, stem)
        result = dataclasses.replace(result, files=tuple(files))
    return result


def _table(names, cases, merged, base) -> dict[str, np.ndarray]:
    grads = VehicleValues(*(merged[f"dpayload.{f}"] for f in ("ms0", "r", "isp", "thrust_vac", "mp_ref")))
    d = np.asarray(named_derivatives(base, grads, names))
    mp = merged["mp_kg"]
    codes = merged["status"].astype(int)
    table: dict[str, np.ndarray] = {"case": np.arange(cases.shape[0])}
    for j, name in enumerate(names):
        table[name] = cases[:, j]
    table["payload_kg"] = merged["payload_kg"]
    table["mp1_kg"] = mp[:, 0]
    table["mp2_kg"] = mp[:, 1]
    table["split"] = mp[:, 1] / (mp[:, 0] + mp[:, 1])
    table["liftoff_kg"] = merged["liftoff_kg"]
    for j, name in enumerate(names):
        table[f"dpayload_d{name}"] = d[:, j]
    table["cycles"] = merged["cycles"].astype(int)
    table["status"] = np.array([Status._index_to_message[int(c)] for c in codes], dtype=object)
    table["converged"] = codes == int(Status.converged._value)
    table["altitude_err_m"] = merged["altitude_err_m"]
    table["speed_err_m_s"] = merged["speed_err_m_s"]
    table["inclination_err_deg"] = merged["inclination_err_deg"]
    return table


def write_tables(result: SweepResult, stem: Path) -> list[Path]:
    """Write the sweep table as `stem`.csv (one row per case) and `stem`.npz (columns, z, axes)."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    cols = columns(result.names)
    csv_path = stem.with_suffix(".csv")
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(cols)
        for i in range(result.values.shape[0]):
            row = []
            for c in cols:
                v = result.table[c][i]
                if isinstance(v, (bool, np.bool_)):
                    row.append(str(bool(v)))
                elif isinstance(v, (int, np.integer)):
                    row.append(int(v))
                elif isinstance(v, (float, np.floating)):
                    row.append(repr(float(v)))
                else:
                    row.append(v)
            writer.writerow(row)
    os.replace(tmp, csv_path)
    npz_path = stem.with_suffix(".npz")
    arrays = {c: np.asarray(result.table[c]) for c in cols if c != "status"}
    arrays["status"] = np.asarray(result.table["status"], dtype=str)
    arrays["status_code"] = result.status_codes
    arrays["z"] = result.z
    arrays["names"] = np.asarray(result.names)
    for name, axis in zip(result.names, result.axes, strict=True):
        arrays[f"axis_{name}"] = axis
    _write_atomic(npz_path, arrays)
    return [csv_path, npz_path]
