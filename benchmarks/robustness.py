"""How far from the default guess the VLM-1 solves still converge: a perturbed-guess study (issue 21).

For VLM-1 scenarios 1 and 2 and both transcriptions, the default guess is perturbed `--n` times: every
control-law parameter, every free static parameter (k1, k2, kc) and every free phase duration of the
guess is multiplied by its own random factor, uniform in [0.9, 1.1] (fixed seeds: case i uses
numpy.random.default_rng(seed + i), the same factors for every scenario and transcription that have the
same unknowns). Durations and parameters stay within their bounds (clipped). The perturbed guess is then
built as the default one is (`TranscribedProblem.perturbed_guess`, then as `TranscribedProblem.guess`:
fixed-point passes that make the controls continuous, then a forward simulation) and solved with
`vlm1_solver()` by the one compiled solve of each case. Reported per case: how many converged, the
payload of each (and its spread about the unperturbed optimum) and the cycles; every run that does not
converge is listed with its status summary.

Run:  python benchmarks/robustness.py --n 20 --segments 20 [--scenarios 1 2]
      [--transcriptions collocation shooting] [--seed 0] [--json out.json]
      python benchmarks/robustness.py --textbook --n 20   (the textbook problems, benchmarks/textbook.py)
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def study(scenario: str, transcription: str, n: int, segments: int, seed: int) -> dict:
    """The unperturbed solve and n perturbed ones of one VLM-1 case.

    Returns:
        dict with the reference payload and cycles and, per run, payload, cycles, status and summary.
    """
    import stagejax as sj
    from stagejax.scenarios.vehicle_data import load_vehicle_data
    from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_solver, vlm1_transcription

    problem = vlm1_problem(scenario)
    transcription_ = vlm1_transcription(transcription, segments)
    solver = vlm1_solver()
    mc_ref = float(load_vehicle_data().vehicle.mc_ref)  # payload = kc mc_ref (paper Eq. 17)
    tp = sj.transcribe(problem, transcription_)

    def payload(sol):
        return float(sol.trajectory.p["kc"]) * mc_ref

    t = time.perf_counter()
    ref = sj.solve(problem, transcription_, solver)
    out = {
        "scenario": scenario,
        "transcription": transcription,
        "segments": segments,
        "reference": {"payload_kg": payload(ref), "cycles": ref.cycles, "converged": ref.success},
        "compile_s": ref.compile_s,
        "runs": [],
    }
    print(
        f"scenario {scenario} {transcription}: unperturbed payload {payload(ref):.6f} kg in {ref.cycles} "
        f"cycles ({ref.result.message[:9]}), compile {ref.compile_s:.1f} s",
        flush=True,
    )
    for i in range(n):
        z0 = tp.perturbed_guess(seed + i)
        sol = sj.solve(problem, transcription_, solver, guess=z0)
        run = {
            "seed": seed + i,
            "converged": sol.success,
            "payload_kg": payload(sol),
            "cycles": sol.cycles,
            "fallbacks": int(sol.result.fallbacks),
            "summary": str(sol.result.summary),
        }
        out["runs"].append(run)
        print(
            f"  seed {seed + i}: {'converged' if sol.success else 'NOT converged'}, payload "
            f"{run['payload_kg']:.6f} kg, {run['cycles']} cycles, {run['fallbacks']} fallbacks",
            flush=True,
        )
    out["wall_s"] = time.perf_counter() - t
    return out


def textbook_study(n: int, seed: int, transcriptions, rtol: float) -> list[dict]:
    """The same study on the textbook problems of benchmarks/textbook.py whose default guess is a forward
    simulation (the brachistochrone, Goddard's rocket, Delta III; the shuttle's guess is a straight line),
    at the `--quick` meshes, default ESGRA with max_cycles=500 as there.

    Returns:
        per problem and transcription, the unperturbed value and per run the value, cycles and status.
    """
    from textbook import cases, problem_for

    import stagejax as sj

    out, seen = [], set()
    for name, build, guess_fn, segs, opts, measure, published in cases(quick=True):
        if guess_fn is not None or opts or name in seen:
            continue
        seen.add(name)
        for kind in transcriptions:
            method = (
                sj.HermiteSimpson(segments=segs)
                if kind == "collocation"
                else sj.MultipleShooting(segments=segs)
            )
            problem = problem_for(name, build, "HS" if kind == "collocation" else "MS")
            solver = sj.ESGRA(max_cycles=500)
            tp = sj.transcribe(problem, method)
            ref = sj.solve(problem, method, solver)
            row = {"problem": name, "transcription": kind, "segments": segs, "published": published}
            row["reference"] = {"value": measure(ref), "cycles": ref.cycles, "converged": ref.success}
            row["runs"] = []
            for i in range(n):
                sol = sj.solve(problem, method, solver, guess=tp.perturbed_guess(seed + i))
                row["runs"].append(
                    {
                        "seed": seed + i,
                        "converged": sol.success,
                        "value": measure(sol),
                        "cycles": sol.cycles,
                        "stages": int(sol.result.stages),
                        "summary": str(sol.result.summary),
                    }
                )
            ok = [r for r in row["runs"] if r["converged"]]
            close = [r for r in ok if abs(r["value"] / row["reference"]["value"] - 1) <= rtol]
            print(
                f"{name} {kind} {segs} segments: unperturbed {row['reference']['value']:.6f} "
                f"({ref.cycles} cycles); perturbed: {len(ok)}/{n} converged, {len(close)}/{n} within "
                f"{rtol:g} relative, {sum(r['stages'] > 0 for r in row['runs'])} continued",
                flush=True,
            )
            out.append(row)
    return out


def textbook_table(rows: list[dict], rtol: float) -> str:
    """A markdown table of `textbook_study`."""
    lines = [
        "| problem | transcription | segments | unperturbed (cycles) | published | converged | "
        f"within {rtol:g} rel. | continued | cycles min / median / max |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        runs, ref = r["runs"], r["reference"]
        ok = [x for x in runs if x["converged"]]
        close = [x for x in ok if abs(x["value"] / ref["value"] - 1) <= rtol]
        cyc = [x["cycles"] for x in ok]
        cycles = f"{min(cyc)} / {int(np.median(cyc))} / {max(cyc)}" if cyc else "-"
        lines.append(
            f"| {r['problem']} | {r['transcription']} | {r['segments']} | {ref['value']:.6f} "
            f"({ref['cycles']}) | {r['published']} | {len(ok)}/{len(runs)} | {len(close)}/{len(runs)} | "
            f"{sum(x['stages'] > 0 for x in runs)} | {cycles} |"
        )
    for r in rows:
        for x in r["runs"]:
            if not x["converged"]:
                lines.append(f"\n{r['problem']} {r['transcription']} seed {x['seed']}: {x['summary']}")
    return "\n".join(lines)


def table(results: list[dict], tolerance: float) -> str:
    """A markdown table: converged runs, runs within `tolerance` kg of the unperturbed payload, payload
    spread and cycles."""
    lines = [
        "| scenario | transcription | segments | unperturbed payload [kg] (cycles) | converged | "
        f"within {tolerance} kg | payload min / max [kg] | cycles min / median / max |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        runs = r["runs"]
        ok = [x for x in runs if x["converged"]]
        ref = r["reference"]["payload_kg"]
        close = [x for x in ok if abs(x["payload_kg"] - ref) <= tolerance]
        pay = [x["payload_kg"] for x in ok]
        cyc = [x["cycles"] for x in ok]
        spread = f"{min(pay):.4f} / {max(pay):.4f}" if pay else "-"
        cycles = f"{min(cyc)} / {int(np.median(cyc))} / {max(cyc)}" if cyc else "-"
        lines.append(
            f"| {r['scenario']} | {r['transcription']} | {r['segments']} | {ref:.4f} "
            f"({r['reference']['cycles']}) | {len(ok)}/{len(runs)} | {len(close)}/{len(runs)} | {spread} | "
            f"{cycles} |"
        )
    failed = [(r, x) for r in results for x in r["runs"] if not x["converged"]]
    for r, x in failed:
        lines.append(f"\nscenario {r['scenario']} {r['transcription']} seed {x['seed']}: {x['summary']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20, help="perturbed guesses per case (default 20)")
    parser.add_argument("--segments", type=int, default=20, help="segments per phase (default 20)")
    parser.add_argument("--scenarios", nargs="+", default=["1", "2"])
    parser.add_argument("--transcriptions", nargs="+", default=["collocation", "shooting"])
    parser.add_argument("--seed", type=int, default=0, help="seed of the first perturbation (default 0)")
    parser.add_argument("--tolerance", type=float, default=0.01, help="payload tolerance [kg] (0.01)")
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    parser.add_argument(
        "--textbook",
        action="store_true",
        help="the textbook problems instead of VLM-1 (relative tolerance 1e-4)",
    )
    args = parser.parse_args(argv)
    if args.textbook:
        rows = textbook_study(args.n, args.seed, args.transcriptions, 1e-4)
        print()
        print(textbook_table(rows, 1e-4))
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)
        return 0
    results = []
    for scenario in args.scenarios:
        for transcription in args.transcriptions:
            results.append(study(scenario, transcription, args.n, args.segments, args.seed))
    print()
    print(table(results, args.tolerance))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
