"""Where ESGRA's time goes: the cost of each kernel of a cycle, times how often a solve calls it.

Each kernel is compiled on its own (AOT) and timed warm (median of --repeats calls, block_until_ready):

* eq: one evaluation of the equality constraints (defects, continuity, boundary conditions);
* ineq: one evaluation of the inequalities;
* gradient: jax.grad of the objective;
* eq_jac, ineq_jac: the NLP's dense Jacobians (coloured forward mode for the defects plus the boundary
  rows), for reference;
* jacobian: the slack-augmented Jacobian as ESGRA evaluates it (with a Gram structure: its blocks, read
  from the NLP's `jac_entries` without the dense array);
* factorize: ESGRA's factorisation of the Jacobi-scaled A_F A_F^T (A: the slack-augmented Jacobian,
  m x (n + m_i)), by the Jacobian's block structure (stagejax.nlp._gram) or, with --dense, densely
  (Gram product and Cholesky); both are printed, the one the solve uses is modelled;
* solve: one solve with that factorisation.

Then one solve gives the counts (Solution.iterations, restoration_steps, jacobian_evaluations), and the
estimate is: Jacobian evaluations x (jacobian + factorize) + restoration steps x
(eq + ineq + solve) + cycles x (gradient + 4 solves), next to the measured warm solve time; the
difference is what the estimate does not model (the trial steps' objective and constraint evaluations of
the step-size rule, the bound bookkeeping, the while-loop overhead).

Run:  python benchmarks/profile_cycle.py --scenario 1 --segments 20 [--dense]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import vlm1_solve  # noqa: E402  (pins the CPUs before JAX is imported)


def _timed(compiled, args, repeats):
    import jax

    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def kernels(tp, z, repeats):
    """Warm time [s] of each kernel at z, and the problem sizes."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from stagejax.nlp import aot_compile
    from stagejax.nlp._augmented import Augmented
    from stagejax.nlp._gram_solver import DenseGram, StructuredGram, factorize

    me, mi, n = tp.num_eq, tp.num_ineq, z.shape[0]
    fn = Augmented(tp.nlp, n, me, mi, z.dtype)
    za = jnp.concatenate([z, jnp.maximum(-fn.ineq(z), 0.0)])
    A = eqx.filter_jit(fn.jacobian)(za)
    free = jnp.ones(A.shape[1], bool)
    b = jnp.ones(A.shape[0])
    structured = factorize(A, free, 1e-14, StructuredGram(), fn.structure)
    dense = factorize(A, free, 1e-14, DenseGram())

    fns = {
        "eq": (lambda tp, z: tp.eq(z), (tp, z)),
        "ineq": (lambda tp, z: tp.ineq(z), (tp, z)),
        "gradient": (lambda tp, z: jax.grad(tp.objective)(z), (tp, z)),
        "eq_jac": (lambda tp, z: tp.eq_jac(z), (tp, z)),
        "ineq_jac": (lambda tp, z: tp.ineq_jac(z), (tp, z)),
        "jacobian": (lambda tp, za: Augmented(tp.nlp, n, me, mi, za.dtype).jacobian(za), (tp, za)),
        "factorize_structured": (
            lambda A, f: factorize(A, f, 1e-14, StructuredGram(), fn.structure),
            (A, free),
        ),
        "factorize_dense": (lambda A, f: factorize(A, f, 1e-14, DenseGram()), (A, free)),
        "solve_structured": (lambda f, b: f.solve(b), (structured, b)),
        "solve_dense": (lambda f, b: f.solve(b), (dense, b)),
    }
    if fn.structure is None:
        for name in ("factorize_structured", "solve_structured"):
            del fns[name]
    out = {}
    for name, (f, args) in fns.items():
        compiled = aot_compile(eqx.filter_jit(f), *args)
        out[name] = _timed(compiled, args, repeats)
    sizes = {"n": int(n), "m_eq": int(me), "m_ineq": int(mi), "gram": int(A.shape[0])}
    if fn.structure is not None:
        sizes["blocks"] = list(fn.structure.banded_rows.shape)
        sizes["global_cols"] = int(fn.structure.global_cols.shape[0])
        sizes["border_rows"] = int(fn.structure.border_rows.shape[0])
    return out, sizes


def main(argv=None):
    ap = argparse.ArgumentParser(description="per-cycle time breakdown of ESGRA on VLM-1")
    ap.add_argument("--scenario", default="1", choices=["nominal", "1", "2"])
    ap.add_argument("--transcription", default="collocation", choices=["collocation", "shooting"])
    ap.add_argument("--segments", type=int, default=None, help="default DEFAULT_SEGMENTS")
    ap.add_argument("--repeats", type=int, default=20, help="calls per kernel timing (median)")
    ap.add_argument("--solve-repeats", type=int, default=2, help="warm solves (median)")
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--dense", action="store_true", help="solve with ESGRA(gram=DenseGram())")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    cpus = vlm1_solve.pin_cpus(args.cpus)

    from stagejax.scenarios.vlm1 import DEFAULT_SEGMENTS

    segments = DEFAULT_SEGMENTS if args.segments is None else args.segments
    info = vlm1_solve.header(cpus)
    from stagejax.nlp import ESGRA, DenseGram, StructuredGram

    prep = vlm1_solve.prepare(
        args.scenario,
        args.transcription,
        segments,
        ESGRA(gram=DenseGram() if args.dense else StructuredGram()),
    )
    result, times = vlm1_solve.time_solves(prep, args.solve_repeats)
    rec = vlm1_solve.summarize(prep, result, times)
    # Kernels are timed at the optimum (a representative feasible point; the guess would do as well).
    t, sizes = kernels(prep["tp"], result.x, args.repeats)

    cycles = max(rec["cycles"], 1)
    jac, rest = rec["jacobian_evaluations"], rec["restoration_steps"]
    kind = "dense" if args.dense or "solve_structured" not in t else "structured"
    factorize, solve = t[f"factorize_{kind}"], t[f"solve_{kind}"]
    parts = {
        f"Jacobian + factorisation ({kind})": jac * (t["jacobian"] + factorize),
        "restoration corrections": rest * (t["eq"] + t["ineq"] + solve),
        "gradient phase (grad f, 4 solves)": rec["cycles"] * (t["gradient"] + 4 * solve),
    }
    modelled = sum(parts.values())
    print(
        f"\nscenario {args.scenario}, {args.transcription}, {segments} segments/phase: n = {sizes['n']}, "
        f"m_eq = {sizes['m_eq']}, m_ineq = {sizes['m_ineq']}, Gram {sizes['gram']} x {sizes['gram']}"
    )
    if "blocks" in sizes:
        nb, bs = sizes["blocks"]
        print(
            f"structure: {nb} blocks of {bs} rows, {sizes['global_cols']} global columns, "
            f"{sizes['border_rows']} border rows"
        )
    print(f"{'kernel':<20} {'warm ms':>9}")
    for name, value in t.items():
        print(f"{name:<20} {1e3 * value:>9.3f}")
    print(
        f"\nsolve: compile {rec['compile_s']:.1f} s, warm {rec['solve_s']:.3f} s (median of "
        f"{args.solve_repeats}), {rec['cycles']} cycles, {rest} restoration steps, {jac} Jacobian "
        f"evaluations, status {rec['status'].split(':')[0]}, payload {rec['payload_kg']:.3f} kg"
    )
    print(f"{'part':<36} {'per solve s':>11} {'per cycle ms':>12} {'share':>6}")
    for name, value in parts.items():
        print(
            f"{name:<36} {value:>11.3f} {1e3 * value / cycles:>12.2f} {100 * value / rec['solve_s']:>5.0f}%"
        )
    other = rec["solve_s"] - modelled
    print(
        f"{'not modelled (step rule, overhead)':<36} {other:>11.3f} {1e3 * other / cycles:>12.2f} "
        f"{100 * other / rec['solve_s']:>5.0f}%"
    )
    print(f"{'measured warm solve':<36} {rec['solve_s']:>11.3f} {1e3 * rec['solve_s'] / cycles:>12.2f}  100%")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"machine": info, "kernels_s": t, "sizes": sizes, "solve": rec, "parts_s": parts}, f, indent=2
            )


if __name__ == "__main__":
    main()
