"""Compile time and warm solve time of the VLM-1 cases with stagejax's ESGRA, on 2 CPU cores.

For each case (nominal, 1, 2) and transcription (collocation, shooting): the NLP solve is lowered and
compiled ahead of time over the NLP's distinct arrays (`solve_program`, as `stagejax.solve` does),
then the compiled solve is run `--repeats` times from the same guess, each followed by
`jax.block_until_ready`. The guess (a diffrax forward simulation, itself jitted) is built before and is
timed on its own line. Reported: compile time; warm solve time median, min, max; gradient cycles; payload;
status.

Threads: JAX on CPU uses every core it may run on. `--cpus 2` (default) pins this process to the first
two cores of its affinity mask with os.sched_setaffinity *before* JAX is imported (the same effect as
`taskset -c 0,1`); `--cpus 0` leaves the mask alone. Setting
XLA_FLAGS="--xla_cpu_multi_thread_eigen=false" in addition makes XLA's Eigen kernels single-threaded.

Run:  python benchmarks/vlm1_solve.py --cases nominal 1 2 --transcriptions collocation shooting \\
          --segments 10 --repeats 5 --json vlm1_solve.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time


def pin_cpus(count: int) -> list[int]:
    """Restrict this process to `count` CPUs of its current mask (0: leave it); returns the mask."""
    if count > 0 and hasattr(os, "sched_setaffinity"):
        allowed = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(allowed[:count]))
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def _run(nlp, z0, solver):
    from stagejax.nlp import minimize

    return minimize(nlp, z0, solver=solver, throw=False)


def _run_distinct(arrays, aliases, z0, solver):
    return _run(aliases.rebuild(arrays), z0, solver)


def solve_program(nlp, z0, solver, lower_only: bool = False):
    """The AOT-compiled solve of `nlp`, called as `program(nlp, z0, solver)` (or its lowering).

    The jitted function takes the NLP's distinct arrays, each once, as `minimize` and the command line's
    programs do (stagejax/_shared_leaves.py): jitting `_run` over the NLP itself would make each of the
    copies of the problem that its bound methods hold a separate input, and time a larger program than a
    user runs.
    """
    import equinox as eqx

    from stagejax._shared_leaves import distinct_arrays
    from stagejax.nlp import aot_compile

    arrays, aliases = distinct_arrays(nlp)
    if lower_only:
        return eqx.filter_jit(_run_distinct).lower(arrays, aliases, z0, solver).lowered
    compiled = aot_compile(eqx.filter_jit(_run_distinct), arrays, aliases, z0, solver)

    given = nlp

    def program(nlp, z0, solver):
        # The NLP it was compiled for is not flattened again (repeated timing runs call it with that one).
        return compiled(arrays if nlp is given else distinct_arrays(nlp)[0], aliases, z0, solver)

    return program


def prepare(scenario: str, transcription: str, segments: int, solver=None):
    """Transcribe one case, build its guess and compile its solve (AOT).

    Returns:
        dict with tp, nlp, z0, solver, compiled, guess_s and compile_s.
    """
    import jax

    from stagejax.nlp import ESGRA
    from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_transcription
    from stagejax.transcription import transcribe

    solver = ESGRA() if solver is None else solver
    # Every case starts from empty JAX caches: in a process that keeps the caches of earlier compiles,
    # XLA compiles the same program more slowly each time, which would charge later cases for earlier
    # ones (benchmarks/results/2026-12-15-single-solves.md). The callers drop their previous case's
    # executable before preparing the next.
    jax.clear_caches()
    t = time.perf_counter()
    tp = transcribe(vlm1_problem(scenario), vlm1_transcription(transcription, segments))
    z0 = jax.block_until_ready(tp.guess())
    guess_s = time.perf_counter() - t
    nlp = tp.nlp
    t = time.perf_counter()
    compiled = solve_program(nlp, z0, solver)
    compile_s = time.perf_counter() - t
    return {
        "tp": tp,
        "nlp": nlp,
        "z0": z0,
        "solver": solver,
        "compiled": compiled,
        "guess_s": guess_s,
        "compile_s": compile_s,
    }


def time_solves(prep: dict, repeats: int):
    """Run the compiled solve `repeats` times; returns (result of the last run, list of wall times)."""
    import jax

    times, result = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        result = prep["compiled"](prep["nlp"], prep["z0"], prep["solver"])
        jax.block_until_ready(result)
        times.append(time.perf_counter() - t)
    return result, times


def summarize(prep: dict, result, times: list[float]) -> dict:
    """JSON-ready record of one case."""
    traj = prep["tp"].unpack(result.x)
    p = traj.p
    vehicle = prep["tp"].problem.phases[0].dynamics.vehicle
    mp_ref = vehicle.mp_ref
    return {
        "payload_kg": float(p["kc"]) * float(vehicle.mc_ref),
        "mp1_kg": float(p.get("k1", 1.0)) * float(mp_ref[0]),
        "mp2_kg": float(p.get("k2", 1.0)) * float(mp_ref[1]),
        "cycles": int(result.iterations),
        "restoration_steps": int(result.restoration_steps),
        "jacobian_evaluations": int(result.jacobian_evaluations),
        "status": result.message,
        "success": bool(result.success),
        "violation": float(result.violation),
        "n_variables": int(prep["z0"].shape[0]),
        "n_eq": int(prep["tp"].num_eq),
        "n_ineq": int(prep["tp"].num_ineq),
        "guess_s": prep["guess_s"],
        "compile_s": prep["compile_s"],
        "solve_s": statistics.median(times),
        "solve_s_min": min(times),
        "solve_s_max": max(times),
        "solve_s_all": times,
    }


def header(cpus: list[int]) -> dict:
    import jax

    import stagejax

    info = {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "stagejax": getattr(stagejax, "__version__", "?"),
        "device": str(jax.devices()[0]),
        "cpus": cpus,
        "os_cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    print(
        f"# jax {info['jax']} on {info['device']}, pinned to CPUs {cpus} of {info['os_cpu_count']}, "
        f"load average {info['load_average']}, XLA_FLAGS={info['xla_flags']!r}"
    )
    if info["load_average"] and info["load_average"][0] > len(cpus or [1]):
        print("# note: the machine is loaded; timings are noisy (rerun on an idle machine)")
    return info


def main(argv=None):
    ap = argparse.ArgumentParser(description="VLM-1 compile and warm solve times with ESGRA")
    ap.add_argument("--cases", nargs="+", default=["nominal", "1", "2"], choices=["nominal", "1", "2"])
    ap.add_argument(
        "--transcriptions",
        nargs="+",
        default=["collocation", "shooting"],
        choices=["collocation", "shooting"],
    )
    ap.add_argument(
        "--segments", type=int, default=None, help="segments per phase (default DEFAULT_SEGMENTS)"
    )
    ap.add_argument("--repeats", type=int, default=5, help="warm solves per case (median, min, max)")
    ap.add_argument("--cpus", type=int, default=2, help="pin to this many CPUs before importing JAX (0: no)")
    ap.add_argument("--json", help="write the records to this file")
    args = ap.parse_args(argv)
    cpus = pin_cpus(args.cpus)

    from stagejax.scenarios.vlm1 import DEFAULT_SEGMENTS

    segments = DEFAULT_SEGMENTS if args.segments is None else args.segments
    info = header(cpus)
    records = []
    cols = (
        f"{'case':>7} {'transcr.':>11} {'seg':>3} {'n':>5} {'guess s':>8} {'compile s':>9} "
        f"{'solve med s':>11} {'min':>7} {'max':>7} {'cycles':>6} {'payload kg':>10}  status"
    )
    print(cols)
    for case in args.cases:
        for transcription in args.transcriptions:
            prep = prepare(case, transcription, segments)
            result, times = time_solves(prep, args.repeats)
            rec = {"case": case, "transcription": transcription, "segments": segments}
            rec.update(summarize(prep, result, times))
            records.append(rec)
            print(
                f"{case:>7} {transcription:>11} {segments:>3} {rec['n_variables']:>5} {rec['guess_s']:>8.1f} "
                f"{rec['compile_s']:>9.1f} {rec['solve_s']:>11.3f} {rec['solve_s_min']:>7.3f} "
                f"{rec['solve_s_max']:>7.3f} {rec['cycles']:>6} {rec['payload_kg']:>10.3f}  "
                f"{rec['status'].split(':')[0]}",
                flush=True,
            )
            del prep, result
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": info, "repeats": args.repeats, "records": records}, f, indent=2)
        print(f"# wrote {args.json}")
    return records


if __name__ == "__main__":
    sys.exit(0 if main() is not None else 1)
