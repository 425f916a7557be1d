"""Per-point Jacobians of the dynamics (stagejax/problem/_pointwise.py) against plain coloured forward mode.

For each case the transcription is built and its programs compiled once per mode of the rule, in one
process, then timed in alternating rounds (the machine's speed drifts; alternation shares the drift):

  off      no function through the rule (`MIN_OPERATIONS` above every program): plain forward mode;
  default  the rule where a function has at least `MIN_OPERATIONS` operations (what stagejax does);
  all      every dynamics and path function through the rule (`MIN_OPERATIONS = 0`).

Printed per case and mode: the coloured products of the rows local to the mesh (`compressed`, the bulk of
a Jacobian evaluation; minimum over the rounds, ms), the whole ESGRA solve's compile time (trace, lower,
XLA) and its warm time (minimum and median over the rounds), objective, gradient cycles and Jacobian
evaluations. Modes whose programs are the same (a case below the threshold) give the same numbers up to
the machine's noise. No cache is read or written.

Run:  python benchmarks/point_jacobians.py [--cases shuttle-HS,delta3-HS,...] [--modes off,default,all]
                                           [--rounds 10] [--kernel-rounds 200]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ["STAGEJAX_CACHE_DIR"] = "off"
sys.path.insert(0, os.path.dirname(__file__))
from vlm1_solve import pin_cpus, solve_program  # noqa: E402

CASES = (
    "brachistochrone-HS",
    "goddard-HS",
    "delta3-HS",
    "delta3-MS",
    "shuttle-HS",
    "shuttle-MS",
    "vlm1-1-collocation",
    "vlm1-1-shooting",
    "vlm1-2-collocation",
    "vlm1-2-shooting",
)
THRESHOLDS = {"off": 10**9, "all": 0}


def build(case: str, segments: int | None):
    """(transcribed problem, initial z, solver) of a case name `problem-transcription`."""
    import stagejax as sj
    from stagejax.nlp import ESGRA
    from stagejax.scenarios.textbook import brachistochrone, delta3, goddard, shuttle
    from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_solver, vlm1_transcription
    from stagejax.transcription import transcribe

    name, kind = case.rsplit("-", 1)
    if name.startswith("vlm1-"):
        tp = transcribe(vlm1_problem(name.split("-")[1]), vlm1_transcription(kind, segments or 10))
        return tp, tp.guess(), vlm1_solver()
    method = sj.HermiteSimpson if kind == "HS" else sj.MultipleShooting
    solver = ESGRA(max_cycles=500)
    if name == "shuttle":
        tp = transcribe(shuttle.shuttle_problem(False), method(segments=segments or 40))
        return tp, shuttle.shuttle_guess(tp), solver
    problems = {
        "brachistochrone": (brachistochrone.brachistochrone_problem, 20),
        "goddard": (goddard.goddard_problem, 50),
        "delta3": ((lambda: delta3.delta3_problem(midpoints=kind == "HS")), 20),
    }
    make, default_segments = problems[name]
    tp = transcribe(make(), method(segments=segments or default_segments))
    return tp, tp.guess(), solver


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--modes", default="off,default,all")
    ap.add_argument("--segments", type=int, default=None, help="segments (per phase); default per case")
    ap.add_argument("--rounds", type=int, default=10, help="alternating rounds of whole solves")
    ap.add_argument("--kernel-rounds", type=int, default=200, help="alternating rounds of the products")
    ap.add_argument("--cpus", type=int, default=2)
    args = ap.parse_args(argv)
    cpus = pin_cpus(args.cpus)

    import jax

    jax.config.update("jax_enable_x64", True)
    from stagejax.problem import _pointwise

    default = _pointwise.MIN_OPERATIONS
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    print(f"cpus {cpus}, load {os.getloadavg()[0]:.2f}, MIN_OPERATIONS {default}, jax {jax.__version__}")
    print(
        "| case | mode | products ms | compile s | warm min s | warm median s | objective | cycles | jac "
        "| success |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        programs = {}
        for mode in modes:
            _pointwise.MIN_OPERATIONS = THRESHOLDS.get(mode, default)
            jax.clear_caches()
            tp, z0, solver = build(case, args.segments)
            z0 = jax.block_until_ready(z0)
            products = jax.jit(lambda z, tp=tp: tp.eq_pattern.compressed(tp.local_eq, z))
            jax.block_until_ready(products(z0))
            t = time.perf_counter()
            solve = solve_program(tp.nlp, z0, solver)
            programs[mode] = (products, solve, tp.nlp, z0, solver, time.perf_counter() - t)
        _pointwise.MIN_OPERATIONS = default
        kernel = {m: [] for m in modes}
        for r in range(args.kernel_rounds):
            for mode in modes if r % 2 == 0 else modes[::-1]:
                products, _, _, z0, _, _ = programs[mode]
                t = time.perf_counter()
                jax.block_until_ready(products(z0))
                kernel[mode].append(time.perf_counter() - t)
        warm = {m: [] for m in modes}
        results = {}
        for r in range(args.rounds):
            for mode in modes if r % 2 == 0 else modes[::-1]:
                _, solve, nlp, z0, solver, _ = programs[mode]
                t = time.perf_counter()
                results[mode] = jax.block_until_ready(solve(nlp, z0, solver))
                warm[mode].append(time.perf_counter() - t)
        for mode in modes:
            res = results[mode]
            print(
                f"| {case} | {mode} | {min(kernel[mode]) * 1e3:.3f} | {programs[mode][5]:.1f} | "
                f"{min(warm[mode]):.3f} | {statistics.median(warm[mode]):.3f} | "
                f"{float(res.objective):.10g} | "
                f"{int(res.iterations)} | {int(res.jacobian_evaluations)} | {bool(res.success)} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
