"""The size of the compiled solve program, piece by piece: what the compile time and the warm load scale with.

Each piece of the ESGRA solve of a VLM-1 case (the objective, the constraints, the Jacobian and its parts,
the Jacobian with the Gram factorisation) is lowered and compiled on its own, as a jitted function of the
slack-augmented variable z, with stagejax's compiler options; then the whole solve. Printed per piece:
trace-and-lower seconds, XLA compile seconds, the number of fusions (each one a kernel that LLVM compiles),
of while loops (each a thunk of its own, with its body and condition) and of instructions in the optimised
HLO. The whole solve's fusions exceed the sum of its pieces by the solver's own loop logic (the gradient
phase, the restoration, the step rule). No cache is read or written: every number is a fresh compile.

With --by-source, the whole solve's StableHLO operations are also counted by the innermost stagejax
source file in their location (the frame that created them while tracing). Operations that JAX creates
while it transforms a loop body carry only the location of the loop's call.

Run:  python benchmarks/program_size.py [--scenario 1] [--transcription collocation] [--segments 20]
                                        [--max-q PA] [--max-axial-g G] [--whole-only] [--by-source]
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from vlm1_solve import pin_cpus, solve_program  # noqa: E402


def _counts(compiled) -> tuple[int, int, int]:
    text = compiled.as_text()
    fusions = len(re.findall(r" fusion\(", text))
    loops = len(re.findall(r" while\(", text))
    return fusions, loops, len(re.findall(r"\n\s+(?:ROOT )?%\S+ = ", text))


def _by_source(lowered, top: int = 25) -> list[tuple[str, int]]:
    """(file, operations) of a lowered program's StableHLO operations by the innermost stagejax source file
    of their location, most first ("?" where the location names none)."""
    import collections

    text = lowered.compiler_ir("stablehlo").operation.get_asm(enable_debug_info=True)
    aliases = dict(re.findall(r"^(#loc\d+) = loc\((.*)\)$", text, re.M))

    def resolve(loc: str) -> str:
        for _ in range(8):
            expanded = re.sub(r"#loc\d+", lambda m: aliases.get(m.group(0), m.group(0)), loc)
            if expanded == loc:
                break
            loc = expanded
        return loc

    counts = collections.Counter()
    for line in text.splitlines():
        found = re.search(r"loc\((#loc\d+)\)\s*$", line)
        if "stablehlo." not in line or line.startswith("#loc") or not found:
            continue
        files = re.findall(r'"[^"]*/stagejax/([^"]+\.py)":\d+', resolve(aliases.get(found.group(1), "")))
        counts[files[0] if files else "?"] += 1
    return counts.most_common(top)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="1")
    parser.add_argument("--transcription", default="collocation")
    parser.add_argument("--segments", type=int, default=20)
    parser.add_argument("--cpus", type=int, default=2)
    parser.add_argument("--max-q", type=float, default=None, help="dynamic-pressure limit [Pa]")
    parser.add_argument("--max-axial-g", type=float, default=None, help="axial load-factor limit")
    parser.add_argument("--whole-only", action="store_true", help="only the whole solve")
    parser.add_argument("--by-source", action="store_true", help="the whole solve's operations by source")
    args = parser.parse_args()
    pin_cpus(args.cpus)
    os.environ["STAGEJAX_CACHE_DIR"] = "off"

    import jax
    import jax.numpy as jnp

    # Every frame in the locations, so that the innermost stagejax one is among them (--by-source).
    jax.config.update("jax_traceback_in_locations_limit", -1)

    from stagejax.nlp import ESGRA
    from stagejax.nlp._augmented import Augmented
    from stagejax.nlp._compile import compiler_options
    from stagejax.nlp._gram_solver import factorize
    from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_transcription
    from stagejax.transcription import transcribe

    problem = vlm1_problem(args.scenario, max_q=args.max_q, max_axial_g=args.max_axial_g)
    tp = transcribe(problem, vlm1_transcription(args.transcription, args.segments))
    z0 = tp.guess()
    n, me, mi = z0.shape[0], tp.num_eq, tp.num_ineq
    z = jnp.concatenate([z0, jnp.zeros(mi)])

    def augmented():
        return Augmented(tp.nlp, n, me, mi, jnp.float64)

    def factored(z):
        fn = augmented()
        jac = fn.jacobian(z)
        return factorize(jac, jnp.ones(n + mi, bool), ESGRA().ridge, fn.gram, fn.structure)

    pieces = {
        "objective": lambda z: augmented().objective(z),
        "constraints": lambda z: augmented().constraints(z),
        "jacobian": lambda z: augmented().jacobian(z),
        "jacobian + factorisation": factored,
    }
    if hasattr(tp, "eq_pattern"):
        pieces["  local rows (coloured products)"] = lambda z: tp.eq_pattern.compressed(tp.local_eq, z[:n])
        pieces["  boundary equalities (forward)"] = lambda z: tp._boundary_forward(tp.boundary_eq, z[:n])
    if args.whole_only:
        pieces = {}
    limits = "".join(
        f", {name} {value:g}"
        for name, value in (("max q", args.max_q), ("max axial g", args.max_axial_g))
        if value
    )
    print(
        f"VLM-1 scenario {args.scenario}, {args.transcription}, {args.segments} segments{limits}: n = {n}, "
        f"m_e = {me}, m_i = {mi}"
    )
    print(
        f"{'piece':34s} {'lower [s]':>9s} {'compile [s]':>11s} {'fusions':>8s} {'loops':>6s} "
        f"{'instructions':>12s}"
    )

    def report(name, lowered, t0):
        t1 = time.perf_counter()
        compiled = lowered.compile(compiler_options=compiler_options())
        t2 = time.perf_counter()
        fusions, loops, instructions = _counts(compiled)
        print(
            f"{name:34s} {t1 - t0:9.2f} {t2 - t1:11.2f} {fusions:8d} {loops:6d} {instructions:12d}",
            flush=True,
        )

    for name, fun in pieces.items():
        t0 = time.perf_counter()
        report(name, jax.jit(fun).lower(z), t0)
    t0 = time.perf_counter()
    whole = solve_program(tp.nlp, z0, ESGRA(), lower_only=True)
    report("whole solve", whole, t0)
    if args.by_source:
        rows = _by_source(whole)
        total = sum(count for _, count in rows)
        print(f"\nthe whole solve's StableHLO operations by source ({total} in the rows below)")
        for name, count in rows:
            print(f"{count:8d}  {name}")


if __name__ == "__main__":
    main()
