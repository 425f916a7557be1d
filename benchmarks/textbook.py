"""Textbook optimal control problems against their published optima: one table.

Problems (stagejax/scenarios/textbook): the brachistochrone (1.8016 s), Goddard's rocket in COPS form
(h(t_f) = 1.01283), Betts' Delta III with mass drops at staging and |u| = 1 (m(t_f) = 7529.71 kg at
t_f = 924.14 s), the Shuttle reentry for maximum crossrange without and with the heating limit (34.1412
deg, 30.6255 deg). Each is solved with both transcriptions on the meshes below; columns: objective (in
the published quantity's units), published optimum, relative error, ESGRA status and gradient cycles,
compile time (trace, lower and compile of the solve, or its load from the cache) and warm solve time (a
second `solve` of the same problem, whose compiled program is then in memory).

ESGRA runs with its defaults except where the table's `solver` column says otherwise (Goddard: the
default quasi-Newton metric stops with 'gradient step failed' at 1e-3 from the optimum, the plain
conjugate-gradient direction converges; both are run).

Run:  python benchmarks/textbook.py [--quick] [--markdown results.md]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

# Solve times are of the fully optimised code: without this, a structure's first solve in a process runs
# on the quick tier (stagejax/_upgrade.py), and so does a second solve until the background upgrade lands.
os.environ.setdefault("STAGEJAX_QUICK_COMPILE", "off")


def cases(quick: bool):
    from stagejax.nlp import FletcherReeves
    from stagejax.scenarios.textbook import brachistochrone as B
    from stagejax.scenarios.textbook import delta3 as D
    from stagejax.scenarios.textbook import goddard as G
    from stagejax.scenarios.textbook import shuttle as S

    def final_time(sol):
        return float(sol.trajectory.durations[0])

    def height(sol):
        return float(sol.trajectory.phases[0].x[-1, 0])

    def final_mass(sol):
        return float(sol.trajectory.phases[-1].x[-1, 6])

    def latitude(sol):
        return math.degrees(float(sol.trajectory.phases[0].x[-1, 2]))

    fine = 1 if quick else 2
    out = [
        ("brachistochrone", B.brachistochrone_problem, None, 20, {}, final_time, B.PUBLISHED_TIME),
        ("goddard", G.goddard_problem, None, 25 * fine, {}, height, G.PUBLISHED_HEIGHT),
        (
            "goddard",
            G.goddard_problem,
            None,
            25 * fine,
            {"direction": FletcherReeves()},
            height,
            G.PUBLISHED_HEIGHT,
        ),
        ("delta3", D.delta3_problem, None, 10, {}, final_mass, D.PUBLISHED_FINAL_MASS),
        ("delta3", D.delta3_problem, None, 20, {}, final_mass, D.PUBLISHED_FINAL_MASS),
        (
            "shuttle",
            lambda: S.shuttle_problem(False),
            S.shuttle_guess,
            20 * fine,
            {},
            latitude,
            S.PUBLISHED_CROSSRANGE_DEG,
        ),
        (
            "shuttle-heating",
            lambda: S.shuttle_problem(True),
            S.shuttle_guess,
            20 * fine,
            {},
            latitude,
            S.PUBLISHED_CROSSRANGE_HEATING_DEG,
        ),
    ]
    return out


def problem_for(name, build, kind):
    """The problem of a case; Delta III under multiple shooting has controls without midpoint values."""
    if name == "delta3" and kind == "MS":
        from stagejax.scenarios.textbook import delta3 as D

        return D.delta3_problem(midpoints=False)
    return build()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="coarser meshes (half the segments)")
    parser.add_argument("--markdown", help="also write the table to this file")
    parser.add_argument("--problems", help="comma-separated problem names to run (default: all)")
    parser.add_argument("--transcriptions", default="HS,MS", help="comma-separated: HS, MS (default both)")
    args = parser.parse_args(argv)
    only = None if args.problems is None else set(args.problems.split(","))
    kinds = tuple(k.strip() for k in args.transcriptions.split(",") if k.strip())

    import stagejax as sj
    from stagejax.transcription import transcribe

    header = (
        "| problem | transcription | segments | solver | objective | published | rel. error | status | "
        "cycles | compile s | warm solve s |"
    )
    lines = [header, "|" + "---|" * 11]
    notes = []
    print(header, flush=True)
    for name, build, guess_fn, segs, opts, measure, published in cases(args.quick):
        if only is not None and name not in only:
            continue
        for kind in kinds:
            method = sj.HermiteSimpson(segments=segs) if kind == "HS" else sj.MultipleShooting(segments=segs)
            problem = problem_for(name, build, kind)
            solver = sj.ESGRA(max_cycles=500, **opts)
            guess = None if guess_fn is None else guess_fn(transcribe(problem, method))
            if name == "shuttle-heating" and segs > 20:
                # Mesh refinement: from the straight-line guess the 40-segment solve does not restore
                # feasibility; the 20-segment optimum, interpolated (guess_from), starts it.
                coarse_method = type(method)(segments=20)
                coarse = sj.solve(
                    problem, coarse_method, solver, guess=guess_fn(transcribe(problem, coarse_method))
                )
                guess = transcribe(problem, method).guess_from(coarse.trajectory)
            t = time.perf_counter()
            sol = sj.solve(problem, method, solver, guess=guess)
            first_s = time.perf_counter() - t
            warm = sj.solve(problem, method, solver, guess=guess)
            value = measure(sol)
            status = sol.result.message.split(":")[0]
            solver_text = ", ".join(f"{k}={v}" for k, v in opts.items()) or "default"
            line = (
                f"| {name} | {kind} | {segs} | {solver_text} | {value:.6f} | {published} | "
                f"{value / published - 1:+.2e} | {status} | {sol.cycles} | {sol.compile_s:.1f} | "
                f"{warm.solve_s:.3f} |"
            )
            lines.append(line)
            print(line, f"(first solve call {first_s:.1f} s)", flush=True)
            if name == "delta3":
                tf = float(sol.trajectory.phases[-1].t[-1])
                note = (
                    f"delta3 {kind}: t_f = {tf:.4f} s, published 924.14 s, rel. error {tf / 924.14 - 1:+.2e}"
                )
                notes.append(note)
                print(note, flush=True)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(f"Machine: {platform.machine()}, Python {sys.version.split()[0]}\n\n")
            f.write("\n".join(lines) + "\n\n" + "\n".join(notes) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
