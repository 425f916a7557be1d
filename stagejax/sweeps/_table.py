"""The table of a sweep: one row per case, written as CSV (for people) and NPZ (for programs)."""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..nlp import Status, status_code, status_message

OUTPUT = "outputs."  # the prefix of the family's output columns in the stored batches


def table_columns(names: tuple[str, ...], merged: dict[str, np.ndarray], derived) -> list[str]:
    """The columns of a sweep over `names` whose merged batches are `merged`, in CSV order.

    case, the swept values, the family's output columns, its `derived` columns, the NLP objective and its
    derivative with respect to each name (dobjective_d<name>), cycles, status, converged, P and Q.
    """
    outputs = [k.removeprefix(OUTPUT) for k in merged if k.startswith(OUTPUT)]
    return [
        "case",
        *names,
        *outputs,
        *derived,
        "objective",
        *[f"dobjective_d{n}" for n in names],
        "cycles",
        "status",
        "converged",
        "P",
        "Q",
    ]


def case_table(names: tuple[str, ...], cases: np.ndarray, merged: dict[str, np.ndarray]) -> dict:
    """Column name -> (N,) array of the merged batch records (see `table_columns`)."""
    codes = merged["status"].astype(int)
    converged = status_code(Status.converged)
    table: dict[str, np.ndarray] = {"case": np.arange(cases.shape[0])}
    for j, name in enumerate(names):
        table[name] = cases[:, j]
    for k, v in merged.items():
        if k.startswith(OUTPUT):
            table[k.removeprefix(OUTPUT)] = v
    table["objective"] = merged["objective"]
    for j, name in enumerate(names):
        table[f"dobjective_d{name}"] = merged["sensitivities"][:, j]
    table["cycles"] = merged["cycles"].astype(int)
    table["status"] = np.array([status_message(c) for c in codes], dtype=object)
    table["converged"] = codes == converged
    table["P"] = merged["P"]
    table["Q"] = merged["Q"]
    return table


def _cell(v):
    if isinstance(v, bool | np.bool_):
        return str(bool(v))
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return repr(float(v))
    return v


def write_tables(result, stem: Path, write_atomic: Callable) -> list[Path]:
    """Write a SweepResult's table as `stem`.csv (one row per case) and `stem`.npz (columns, z, axes)."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    cols = list(result.columns)
    csv_path = stem.with_suffix(".csv")
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(cols)
        for i in range(result.values.shape[0]):
            writer.writerow([_cell(result.table[c][i]) for c in cols])
    os.replace(tmp, csv_path)
    npz_path = stem.with_suffix(".npz")
    arrays = {c: np.asarray(result.table[c]) for c in cols if c != "status"}
    arrays["status"] = np.asarray(result.table["status"], dtype=str)
    arrays["status_code"] = result.status_codes
    arrays["z"] = result.z
    arrays["names"] = np.asarray(result.names)
    for name, axis in zip(result.names, result.axes, strict=True):
        arrays[f"axis_{name}"] = axis
    write_atomic(npz_path, arrays)
    return [csv_path, npz_path]
