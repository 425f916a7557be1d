"""`stagejax sweep vlm1 ...`: a technology-level sweep from the command line.

    stagejax sweep vlm1 --grid r2=0.12:0.15:4 --grid ms02=300,383,450 [--scenario {nominal,1,2}]
                        [--transcription {collocation,shooting}] [--segments N] [--batch B] [--out DIR]
                        [--warm-start {auto,nominal,chain,guess}] [--no-figures] [--data FILE]
                        [--max-q PA] [--max-axial-g G]
                        [--coordinator HOST:PORT --num-processes N --process-id I [--timeout S]]

A grid axis is NAME=START:STOP:COUNT (evenly spaced, both ends included) or NAME=V1,V2,...; names as
in `stagejax.scenarios.sweep_vlm1` (ms0<k>, r<k>, isp<k>, thrust<k>, mp_ref<k>, mp12_scale). Exit codes as
the other subcommands: 0 all cases converged, 1 some did not (the table still lists and flags them), 2 bad
input.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .scenarios._vlm1_cases import SCENARIOS, SWEEP_SEGMENTS, TRANSCRIPTIONS


def parse_axis(text: str) -> tuple[str, np.ndarray]:
    """One --grid value: NAME=START:STOP:COUNT or NAME=V1,V2,...

    Raises:
        argparse.ArgumentTypeError: for a malformed axis.
    """
    name, sep, spec = text.partition("=")
    name = name.strip()
    if not sep or not name or not spec:
        raise argparse.ArgumentTypeError(
            f"--grid {text!r}: expected NAME=START:STOP:COUNT or NAME=V1,V2,... (e.g. r2=0.12:0.15:4)"
        )
    try:
        if ":" in spec:
            parts = spec.split(":")
            if len(parts) != 3:
                raise ValueError
            start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
            if count < 1:
                raise ValueError
            values = np.linspace(start, stop, count)
        else:
            values = np.array([float(v) for v in spec.split(",")])
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--grid {text!r}: expected NAME=START:STOP:COUNT (COUNT >= 1) or NAME=V1,V2,... with numbers"
        ) from None
    if not np.all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"--grid {text!r}: values must be finite")
    return name, values


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer; got {text!r}")
    return value


def add_sweep_subparser(subparsers) -> argparse.ArgumentParser:
    """Add the `sweep` subcommand to the `stagejax` parser's subparsers; returns the new parser."""
    p = subparsers.add_parser(
        "sweep", help="technology-level sweep: payload, propellant split and sensitivities over a grid"
    )
    p.add_argument("problem", choices=("vlm1",), help="the problem (only VLM-1 for now)")
    p.add_argument(
        "--grid",
        type=parse_axis,
        action="append",
        required=True,
        metavar="NAME=SPEC",
        help="a grid axis, NAME=START:STOP:COUNT or NAME=V1,V2,...; repeat for a full factorial",
    )
    p.add_argument("--scenario", choices=sorted(SCENARIOS), default="2", help="sizing scenario (default 2)")
    p.add_argument("--transcription", choices=TRANSCRIPTIONS, default="collocation")
    p.add_argument(
        "--segments",
        type=_positive,
        default=SWEEP_SEGMENTS,
        help=f"segments per phase ({SWEEP_SEGMENTS})",
    )
    p.add_argument("--batch", type=_positive, default=32, help="cases per batch (checkpoint) (default 32)")
    p.add_argument(
        "--runner",
        choices=("auto", "vmap", "threads"),
        default="auto",
        help="vmap: one vmapped solve per batch; threads: single solves on a thread per core; auto "
        "(default): threads on a CPU with one JAX device, else vmap",
    )
    p.add_argument("--workers", type=_positive, default=None, help="threads of the threads runner (cores)")
    p.add_argument("--out", type=Path, default=Path("results/sweep"), help="output folder (results/sweep)")
    p.add_argument(
        "--warm-start",
        choices=("auto", "nominal", "chain", "guess"),
        default="auto",
        help="nominal: every case from the nominal optimum; chain (threads runner): along each grid line "
        "of a batch from the neighbour's optimum; guess: from the nominal guess; auto (default): chain "
        "with the threads runner where the batches hold two grid lines or more on average, else nominal",
    )
    p.add_argument("--no-figures", action="store_true", help="write the CSV and NPZ only")
    p.add_argument("--data", type=Path, default=None, help="vehicle data TOML (default: packaged vlm1.toml)")
    job = p.add_argument_group(
        "several processes (jax.distributed)",
        "run the same command in every process, each with its --process-id; process 0 listens at "
        "--coordinator and writes the files",
    )
    job.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address")
    job.add_argument("--num-processes", type=_positive, default=1, metavar="N", help="processes (1)")
    job.add_argument("--process-id", type=int, default=0, metavar="I", help="this process, 0..N-1 (0)")
    job.add_argument(
        "--timeout", type=_positive, default=120, metavar="S", help="seconds to wait for the others (120)"
    )
    from .cli import add_limit_options

    add_limit_options(p)
    p.set_defaults(handler=run_sweep_command)
    return p


def rates(cases: int, solve_s: float, command_s: float) -> str:
    """The summary's throughput: cases per minute of solving, and of the whole command since it started
    (after Python's start-up: compiling or loading the programs, the nominal solve, the files and the
    figures included)."""
    if cases <= 0 or solve_s <= 0:
        return ""
    return (
        f", {60.0 * cases / solve_s:.0f} cases per minute of solving, "
        f"{60.0 * cases / command_s:.0f} per minute for the whole command"
    )


def run_sweep_command(args) -> int:
    """Handler of `stagejax sweep vlm1`: run the sweep, print a summary, return the exit code."""
    started = time.perf_counter()
    if args.num_processes > 1 or args.coordinator is not None:
        from .sweeps import initialize_distributed

        if args.coordinator is None:
            print("stagejax: error: --num-processes > 1 needs --coordinator HOST:PORT", file=sys.stderr)
            return 2
        try:  # before anything runs on JAX
            initialize_distributed(args.coordinator, args.num_processes, args.process_id, args.timeout)
        except (ValueError, RuntimeError) as err:
            print(f"stagejax: error: {err}", file=sys.stderr)
            return 2
    from .scenarios.vehicle_data import load_vehicle_data
    from .scenarios.vlm1_sweep import sweep_vlm1

    grid = {}
    for name, values in args.grid:
        if name in grid:
            print(f"stagejax: error: --grid {name} given twice", file=sys.stderr)
            return 2
        grid[name] = values
    try:
        data = load_vehicle_data(args.data)
    except (ValueError, OSError) as err:
        print(f"stagejax: error: data file: {err}", file=sys.stderr)
        return 2
    n_cases = int(np.prod([len(v) for v in grid.values()]))
    job = f", process {args.process_id} of {args.num_processes}" if args.num_processes > 1 else ""
    print(
        f"sweeping VLM-1 scenario {args.scenario} / {args.transcription}, {args.segments} segments per "
        f"phase: "
        f"{n_cases} cases over {', '.join(grid)} in batches of {min(args.batch, n_cases)} "
        f"(runner {args.runner}{job}) ...",
        flush=True,
    )
    try:
        result = sweep_vlm1(
            args.scenario,
            grid,
            transcription=args.transcription,
            segments=args.segments,
            batch=args.batch,
            out=args.out,
            warm_start=args.warm_start,
            data=data,
            figures=not args.no_figures,
            runner=args.runner,
            workers=args.workers,
            max_q=args.max_q,
            max_axial_g=args.max_axial_g,
        )
    except ValueError as err:
        print(f"stagejax: error: {err}", file=sys.stderr)
        return 2
    converged = np.asarray(result.converged, dtype=bool)
    payload = np.asarray(result.table["payload_kg"], dtype=float)
    rate = rates(result.cases_solved, result.solve_s, time.perf_counter() - started)
    print(
        f"{converged.sum()}/{converged.size} cases converged; payload {np.nanmin(payload):.2f} .. "
        f"{np.nanmax(payload):.2f} kg (nominal {result.nominal.get('payload_kg', float('nan')):.2f} kg); "
        f"{len(result.computed_batches)} batches computed, compile {result.compile_s:.1f} s (summed over "
        f"programs compiled side by side), "
        f"solve {result.solve_s:.1f} s{rate}"
    )
    for path in result.files:
        print(f"wrote {path}")
    if not converged.all():
        for i in np.flatnonzero(~converged):
            point = ", ".join(f"{n}={result.values[i, j]:g}" for j, n in enumerate(result.names))
            print(
                f"stagejax: case {i} ({point}) did not converge: {result.table['status'][i]}", file=sys.stderr
            )
        return 1
    return 0
