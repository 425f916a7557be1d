"""The heating-limited Shuttle reentry (Betts 2010, Example 6.1) refined to its published optimum.

Each mesh of the chain (default 20, 40, 80, 160, 320 segments) starts from the previous mesh's optimum
(`TranscribedProblem.guess_from`), the first from `shuttle_guess`. The solver is `ESGRA(max_cycles=3000,
max_initial_restoration_steps=400, stall_limit=20)`: a guess interpolated onto a mesh twice as fine
starts a little infeasible along the active heating arc, and a restoration with the default stall
test (3 iterations) gives up on it at 320 segments. Printed per mesh: status, cycles, the final
latitude, its error relative to the published 30.6255 deg, compile and solve seconds.

Run:  python benchmarks/shuttle_refinement.py [--transcriptions HS,MS] [--meshes 20,40,80,160,320]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

# Solve times are of the fully optimised code: without this, a structure's first solve in a process runs
# on the quick tier (stagejax/_upgrade.py), and so does a second solve until the background upgrade lands.
os.environ.setdefault("STAGEJAX_QUICK_COMPILE", "off")
sys.path.insert(0, os.path.dirname(__file__))
from vlm1_solve import pin_cpus  # noqa: E402


def chain(kind: str, meshes: list[int]) -> list[dict]:
    """Solve the heating-limited Shuttle on each mesh in turn, each from the previous optimum."""
    import stagejax as sj
    from stagejax.scenarios.textbook import shuttle as S
    from stagejax.transcription import transcribe

    problem = S.shuttle_problem(True)
    solver = sj.ESGRA(max_cycles=3000, max_initial_restoration_steps=400, stall_limit=20)
    rows, previous = [], None
    for segments in meshes:
        method = (
            sj.HermiteSimpson(segments=segments) if kind == "HS" else sj.MultipleShooting(segments=segments)
        )
        tp = transcribe(problem, method)
        guess = S.shuttle_guess(tp) if previous is None else tp.guess_from(previous.trajectory)
        t = time.perf_counter()
        sol = sj.solve(problem, method, solver, guess=guess)
        wall = time.perf_counter() - t
        latitude = math.degrees(float(sol.trajectory.phases[0].x[-1, 2]))
        row = {
            "transcription": kind,
            "segments": segments,
            "status": sol.result.message.split(":")[0],
            "cycles": sol.cycles,
            "latitude_deg": latitude,
            "rel_error": latitude / S.PUBLISHED_CROSSRANGE_HEATING_DEG - 1.0,
            "compile_s": sol.compile_s,
            "solve_s": sol.solve_s,
            "wall_s": wall,
        }
        rows.append(row)
        print(
            f"| {kind} | {segments} | {row['status']} | {row['cycles']} | {latitude:.6f} | "
            f"{row['rel_error']:+.2e} | {row['compile_s']:.1f} | {row['solve_s']:.2f} |",
            flush=True,
        )
        if not sol.success:
            break  # the next mesh would start from a point that is not an optimum
        previous = sol
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transcriptions", default="HS,MS")
    parser.add_argument("--meshes", default="20,40,80,160,320")
    parser.add_argument("--cpus", type=int, default=2)
    args = parser.parse_args(argv)
    pin_cpus(args.cpus)
    meshes = [int(m) for m in args.meshes.split(",")]
    print(
        "| transcription | segments | status | cycles | latitude [deg] | rel. error | compile [s] "
        "| solve [s] |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for kind in args.transcriptions.split(","):
        chain(kind.strip(), meshes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
