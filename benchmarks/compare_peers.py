"""stagejax ESGRA against CasADi + IPOPT and scipy SLSQP on the same VLM-1 case, in one run.

* ESGRA: stagejax's solve, compiled ahead of time, warm solves timed with block_until_ready
  (benchmarks/vlm1_solve.py).
* IPOPT: the independent CasADi implementation (benchmarks/peers/casadi_vlm1.py), started from stagejax's
  guess; "compile" is its build time (symbolic graph + nlpsol), the guess is not counted.
* SLSQP: scipy on stagejax's own NLP functions, each AOT-compiled (benchmarks/peers/scipy_slsqp.py);
  "compile" is the compile time of those six functions.

Ratios are stagejax / peer: below 1 stagejax is faster, above 1 the peer is. The payload column shows
each solver's optimum; "dpayload" is peer - ESGRA. All times in seconds; the guess is timed separately.

Run:  python benchmarks/compare_peers.py --scenarios 1 --transcriptions collocation --segments 10
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import vlm1_solve  # noqa: E402  (pins the CPUs before JAX is imported: imported first on purpose)


def _esgra(scenario, transcription, segments, repeats):
    prep = vlm1_solve.prepare(scenario, transcription, segments)
    result, times = vlm1_solve.time_solves(prep, repeats)
    rec = vlm1_solve.summarize(prep, result, times)
    rec["iterations"] = rec["cycles"]
    rec["compile_label"] = "compile"
    return rec


def _ipopt(scenario, transcription, segments, repeats, hessian):
    from peers import casadi_vlm1

    built = casadi_vlm1.build(scenario, segments, transcription, hessian=hessian, guess="stagejax")
    rec = casadi_vlm1.solve(built, repeats)
    rec.pop("x")
    rec["compile_s"] = rec["build_s"]
    rec["compile_label"] = "build"
    return rec


def _slsqp(scenario, transcription, segments, repeats, maxiter):
    from peers import scipy_slsqp

    rec = scipy_slsqp.run(scenario, transcription, segments, repeats, maxiter=maxiter)
    rec["compile_label"] = "compile"
    return rec


def main(argv=None):
    ap = argparse.ArgumentParser(description="ESGRA vs CasADi+IPOPT vs scipy SLSQP on VLM-1")
    ap.add_argument("--scenarios", nargs="+", default=["1"], choices=["nominal", "1", "2"])
    ap.add_argument(
        "--transcriptions", nargs="+", default=["collocation"], choices=["collocation", "shooting"]
    )
    ap.add_argument("--segments", type=int, default=None, help="default DEFAULT_SEGMENTS")
    ap.add_argument("--repeats", type=int, default=3, help="warm solves per solver (median reported)")
    ap.add_argument("--peers", nargs="+", default=["ipopt", "slsqp"], choices=["ipopt", "slsqp"])
    ap.add_argument("--hessian", default="exact", choices=["exact", "limited-memory"], help="IPOPT Hessian")
    ap.add_argument("--slsqp-maxiter", type=int, default=1000)
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    cpus = vlm1_solve.pin_cpus(args.cpus)

    from stagejax.scenarios.vlm1 import DEFAULT_SEGMENTS

    segments = DEFAULT_SEGMENTS if args.segments is None else args.segments
    info = vlm1_solve.header(cpus)
    out = []
    for scenario in args.scenarios:
        for transcription in args.transcriptions:
            rows = {"ESGRA (stagejax)": _esgra(scenario, transcription, segments, args.repeats)}
            if "ipopt" in args.peers:
                name = f"IPOPT (CasADi, {args.hessian} Hessian)"
                rows[name] = _ipopt(scenario, transcription, segments, args.repeats, args.hessian)
            if "slsqp" in args.peers:
                rows["SLSQP (scipy)"] = _slsqp(
                    scenario, transcription, segments, args.repeats, args.slsqp_maxiter
                )
            base = rows["ESGRA (stagejax)"]
            print(
                f"\nscenario {scenario}, {transcription}, {segments} segments/phase, "
                f"{args.repeats} warm solves"
            )
            print(
                f"{'solver':<34} {'payload kg':>10} {'dpayload':>9} {'mp2 kg':>8} {'iters':>6} "
                f"{'compile/build s':>15} {'solve s (med)':>13} {'min':>7} {'max':>7} "
                f"{'ratio solve':>11} {'ratio compile':>13}  status"
            )
            for name, rec in rows.items():
                r_solve = base["solve_s"] / rec["solve_s"] if rec["solve_s"] > 0 else float("nan")
                r_comp = base["compile_s"] / rec["compile_s"] if rec["compile_s"] > 0 else float("nan")
                print(
                    f"{name:<34} {rec['payload_kg']:>10.3f} {rec['payload_kg'] - base['payload_kg']:>+9.3f} "
                    f"{rec['mp2_kg']:>8.1f} {rec['iterations']:>6} {rec['compile_s']:>15.2f} "
                    f"{rec['solve_s']:>13.3f} {rec['solve_s_min']:>7.3f} {rec['solve_s_max']:>7.3f} "
                    f"{r_solve:>11.3g} {r_comp:>13.3g}  {str(rec['status'])[:60]}",
                    flush=True,
                )
            out.append(
                {"scenario": scenario, "transcription": transcription, "segments": segments, "solvers": rows}
            )
    print("\nratios are stagejax / peer (time); dpayload = peer - ESGRA; the guess is not in any time")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": info, "repeats": args.repeats, "cases": out}, f, indent=2, default=str)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
