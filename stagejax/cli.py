"""The `stagejax` command line: solve, calibrate and report the VLM-1 staging optimization.

    stagejax solve vlm1 [--scenario {nominal,1,2}] [--transcription {collocation,shooting}] [--segments N]
                        [--out DIR] [--json FILE] [--free-attitude] [--data FILE]
                        [--max-q PA] [--max-axial-g G]
    stagejax calibrate vlm1 [--transcription ...] [--segments N] [--target-payload KG] [--dry-run]
                            [--data FILE]
    stagejax report vlm1 [--out DIR] [--segments N] [--data FILE]

Exit codes: 0 success, 1 a solve did not converge (its status message is printed and its results are
still written), 2 bad input (a one-line message, never a traceback).
"""

from __future__ import annotations

import argparse
import datetime
import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path

# Only the names of the cases here: the solver is imported once a command needs it (`_cmd_solve` starts
# loading its stored executables first).
from .scenarios._vlm1_cases import DEFAULT_SEGMENTS, SCENARIOS, TRANSCRIPTIONS

PROBLEMS = ("vlm1",)
SCENARIO_ORDER = ("nominal", "1", "2")


class _UsageError(Exception):
    """Bad input found after parsing (e.g. an invalid data file): printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # One line, no usage block: the message says what is wrong, --help says the rest.
        message = re.sub(r"^argument (\S+): (?=\1 )", "", message)
        raise _UsageError(f"{message} (see '{self.prog} --help')")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"--segments must be a positive integer; got {text!r}")
    return value


def _limit(option: str, unit: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or value <= 0.0:
            raise argparse.ArgumentTypeError(
                f"{option} must be a positive finite number [{unit}]; got {text!r}. Give the limit in "
                f"{unit}, or leave {option} out for no limit"
            )
        return value

    return parse


def add_limit_options(p: argparse.ArgumentParser) -> None:
    """The structural-limit options of a VLM-1 solve or sweep: --max-q PA and --max-axial-g G."""
    for option, unit, metavar, what in (
        ("--max-q", "Pa", "PA", "the dynamic pressure 1/2 rho |V_air|^2 [Pa] in the atmospheric phases"),
        ("--max-axial-g", "g0", "G", "the axial load factor (thrust - drag) / (m g0) in the burning phases"),
    ):
        p.add_argument(
            option,
            type=_limit(option, unit),
            default=None,
            metavar=metavar,
            help=f"limit {what} (default none)",
        )


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("problem", choices=PROBLEMS, help="the problem (only VLM-1 for now)")
    p.add_argument(
        "--segments",
        type=_positive_int,
        default=DEFAULT_SEGMENTS,
        help=f"segments per phase (default {DEFAULT_SEGMENTS})",
    )
    p.add_argument(
        "--data", type=Path, default=None, help="vehicle data TOML (default: the packaged vlm1.toml)"
    )


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="stagejax", description="JAX-native launch-vehicle staging and trajectory optimizer."
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    solve = sub.add_parser("solve", help="solve one case: print the tables, write the figures and a JSON")
    _add_common(solve)
    solve.add_argument(
        "--scenario", choices=sorted(SCENARIOS), default="1", help="sizing scenario (default 1)"
    )
    solve.add_argument(
        "--transcription", choices=TRANSCRIPTIONS, default="collocation", help="default collocation"
    )
    solve.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results)")
    solve.add_argument(
        "--json", type=Path, default=None, help="JSON file (default OUT/vlm1_<scenario>_<transcription>.json)"
    )
    solve.add_argument(
        "--free-attitude",
        action="store_true",
        help="free piecewise-linear pitch and yaw in the exo-atmospheric phases",
    )
    add_limit_options(solve)

    cal = sub.add_parser(
        "calibrate", help="calibrate ms3 so that the nominal optimum payload is the paper's 129.0 kg"
    )
    _add_common(cal)
    cal.add_argument("--transcription", choices=TRANSCRIPTIONS, default="collocation")
    cal.add_argument(
        "--target-payload", type=float, default=129.0, help="nominal payload to match [kg] (default 129.0)"
    )
    cal.add_argument("--dry-run", action="store_true", help="print the calibrated ms3; write nothing")

    rep = sub.add_parser("report", help="all six cases: tables, figures, results.json and results.md")
    _add_common(rep)
    rep.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results)")

    from ._sweep_cli import add_sweep_subparser

    add_sweep_subparser(sub)
    return parser


def _load_data(path: Path | None):
    from .scenarios.vehicle_data import load_vehicle_data

    try:
        return load_vehicle_data(path)
    except (ValueError, OSError) as err:
        raise _UsageError(f"data file: {err}") from err


def _solve_case(scenario, transcription, segments, data, free_attitude=False, max_q=None, max_axial_g=None):
    from . import _cache
    from ._solve import simulate
    from .report import summarize
    from .report.json_io import compile_summary_programs
    from .scenarios.vlm1 import solve_vlm1, vlm1_problem

    programs: list = []
    with _cache.recorded_programs(programs):
        try:
            # Building the problem is cheap and is where inconsistent data (e.g. a stage count) is refused.
            problem = vlm1_problem(
                scenario, data=data, free_attitude=free_attitude, max_q=max_q, max_axial_g=max_axial_g
            )
        except ValueError as err:
            raise _UsageError(f"data file: {err}") from err
        named = (("max q [Pa]", max_q), ("max axial g", max_axial_g))
        limits = [f"{name} {value:g}" for name, value in named if value is not None]
        print(
            f"solving VLM-1 {scenario} / {transcription}, {segments} segments per phase"
            f"{', ' + ', '.join(limits) if limits else ''} ...",
            flush=True,
        )
        # While the solve's program compiles, the summary's programs are compiled on the guess.
        solution = solve_vlm1(
            scenario,
            transcription,
            segments,
            data=data,
            free_attitude=free_attitude,
            problem=problem,
            meanwhile=lambda tp, z: compile_summary_programs(tp, z, data),
        )
        resim = simulate(solution.problem, solution)
        summary = summarize(solution, scenario, transcription, data=data, resim=resim)
    summary["programs"] = _cache.program_records(programs)
    return solution, resim, summary


def _invocation_index(args) -> Path | None:
    """Where the executables a `solve` with these arguments read are remembered (stagejax/_executables.py:
    `remember`, `preload`): one file per scenario, transcription, mesh, options and data file contents, in
    the cache directory; None without the cache."""
    import hashlib

    from . import _cache
    from ._fingerprint import _environment_digest

    root = _cache.enable_cache()
    if root is None:
        return None
    h = hashlib.sha256(_environment_digest().encode())
    options = (
        args.scenario,
        args.transcription,
        args.segments,
        args.free_attitude,
        args.max_q,
        args.max_axial_g,
    )
    h.update(repr(options).encode())
    if args.data is not None:
        try:
            h.update(Path(args.data).read_bytes())
        except OSError:
            return None  # the data file's own error is reported where it is loaded
    return root / "invocations" / f"solve-{h.hexdigest()[:32]}.json"


def _cmd_solve(args) -> int:
    from . import _executables

    # A warm run reads the executables the last run of the same command read: they are loaded in the
    # background from now on, while the rest of stagejax is imported and the data and the problem built.
    index = _invocation_index(args)
    if index is not None:
        _executables.preload(_executables.remembered(index))

    from .report import case_figures, case_report, write_json
    from .report._draw import preload
    from .report.figures import FigureWorker

    # Half the figures are drawn by a second process, started now: it imports matplotlib on the other
    # core while this one solves.
    worker = FigureWorker()
    preload()
    try:
        data = _load_data(args.data)
        solution, resim, summary = _solve_case(
            args.scenario,
            args.transcription,
            args.segments,
            data,
            args.free_attitude,
            max_q=args.max_q,
            max_axial_g=args.max_axial_g,
        )
        print()
        print(case_report(summary))
        figures = case_figures(solution, summary, args.out, resim=resim, worker=worker)
    finally:
        worker.close()
    if index is not None:
        _executables.remember(index)
    path = args.json or args.out / f"vlm1_{args.scenario}_{args.transcription}.json"
    write_json(summary, path)
    print()
    print(f"wrote {path}")
    for fig in figures:
        print(f"wrote {fig}")
    if not summary["converged"]:
        print(f"stagejax: the solve did not converge: {summary['status']}", file=sys.stderr)
        return 1
    return 0


def _cmd_calibrate(args) -> int:
    data = _load_data(args.data)
    if args.target_payload <= 0.0:
        raise _UsageError(f"--target-payload must be positive; got {args.target_payload}")
    _, _, summary = _solve_case("nominal", args.transcription, args.segments, data)
    together = summary["payload_kg"] + summary["ms3_kg"]
    ms3 = together - args.target_payload
    print(
        f"nominal optimum: payload {summary['payload_kg']:.3f} kg with ms3 {summary['ms3_kg']:.3f} kg "
        f"(payload + ms3 = {together:.3f} kg); {summary['cycles']} cycles"
    )
    if not summary["converged"]:
        print(
            f"stagejax: the nominal solve did not converge: {summary['status']}; nothing written",
            file=sys.stderr,
        )
        return 1
    if ms3 <= 0.0:
        print(
            f"stagejax: calibrated ms3 = {ms3:.3f} kg is not positive: the vehicle cannot carry "
            f"{args.target_payload} kg to the target; nothing written",
            file=sys.stderr,
        )
        return 1
    print(f"calibrated ms3 = ({together:.3f} - {args.target_payload:.3f}) kg = {ms3:.3f} kg")
    if args.dry_run:
        print("dry run: nothing written")
        return 0
    note = (
        f"calibrated {datetime.date.today().isoformat()} by `stagejax calibrate vlm1`: nominal optimum "
        f"payload + ms3 = {together:.6f} kg ({args.transcription}, {args.segments} segments per phase); "
        f"ms3 = that sum - {args.target_payload} kg (docs/model.md, Calibration)"
    )
    from .scenarios.vlm1 import write_calibrated_ms3

    path = write_calibrated_ms3(ms3, note, path=args.data)
    print(f"wrote ms3 = {ms3:.6f} kg into {path}")
    _, _, check = _solve_case("nominal", args.transcription, args.segments, _load_data(args.data))
    print(
        f"check: nominal payload {check['payload_kg']:.3f} kg with ms3 {check['ms3_kg']:.3f} kg "
        f"(target {args.target_payload:.3f} kg; {'converged' if check['converged'] else 'NOT converged'})"
    )
    if not check["converged"]:
        print(f"stagejax: the check solve did not converge: {check['status']}", file=sys.stderr)
        return 1
    return 0


def _cmd_report(args) -> int:
    import jax

    from .report import (
        case_figures,
        combined_table,
        convergence_figures,
        markdown_table,
        propellant_figure,
        write_json,
    )

    data = _load_data(args.data)
    summaries, figures = [], []
    for scenario in SCENARIO_ORDER:
        for transcription in TRANSCRIPTIONS:
            # The cases share no compiled program, and XLA compiles slower in a process that keeps the
            # caches of earlier compiles (benchmarks/vlm1_solve.py measures it): each starts from empty ones.
            jax.clear_caches()
            solution, resim, summary = _solve_case(scenario, transcription, args.segments, data)
            summaries.append(summary)
            figures += case_figures(solution, summary, args.out, resim=resim)
            status = "converged" if summary["converged"] else f"NOT converged: {summary['status']}"
            print(
                f"  payload {summary['payload_kg']:.2f} kg, {summary['cycles']} cycles, {status}", flush=True
            )
    for scenario in SCENARIO_ORDER:
        figures += convergence_figures(
            [s for s in summaries if s["scenario"] == scenario], args.out, f"vlm1_{scenario}"
        )
    figures += propellant_figure(summaries, args.out)
    print()
    print(combined_table(summaries))
    json_path = write_json(summaries, args.out / "results.json")
    md_path = args.out / "results.md"
    md_path.write_text(markdown_table(summaries))
    print()
    for path in [json_path, md_path, *figures]:
        print(f"wrote {path}")
    failed = [f"{s['scenario']}/{s['transcription']}" for s in summaries if not s["converged"]]
    if failed:
        print(f"stagejax: did not converge: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


_COMMANDS = {"solve": _cmd_solve, "calibrate": _cmd_calibrate, "report": _cmd_report}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 not converged, 2 bad input).

    Arguments:
        argv: the arguments without the program name; default sys.argv[1:].
    """
    try:
        args = _parser().parse_args(argv)
        if args.command == "sweep":
            return args.handler(args)
        return _COMMANDS[args.command](args)
    except _UsageError as err:
        print(f"stagejax: error: {err}", file=sys.stderr)
        return 2
    except SystemExit as err:  # --help and --version exit through argparse
        return err.code if isinstance(err.code, int) else 0


def run() -> None:
    """The program `stagejax` (and `python -m stagejax`): `main`, then exit without tearing down.

    Once the command is done and its output flushed, the process ends at once (`os._exit`): tearing
    down the loaded XLA executables, JAX's caches and the interpreter takes a sizeable part of a second
    and writes nothing.
    """
    import logging
    import os

    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(code)
