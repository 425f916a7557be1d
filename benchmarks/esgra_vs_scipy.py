"""ESGRA against scipy SLSQP on the Hock-Schittkowski set of tests/hock_schittkowski.py.

ESGRA is jitted: the first call (compile + run) and the mean of warm calls are reported separately, each
ended with `block_until_ready`. SLSQP uses the same functions with jitted jax gradients and Jacobians
(warmed up once, so its time is the solve alone, Python loop included).

Run from the repository root:  .venv/bin/python benchmarks/esgra_vs_scipy.py [--plain] [--repeat N]
"""

import argparse
import pathlib
import sys
import time

import equinox as eqx
import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

from hock_schittkowski import PROBLEMS, slsqp  # noqa: E402

from stagejax.nlp import ESGRA, NLP, minimize  # noqa: E402


def _ok(f, f_star):
    return abs(f) <= 1e-8 if f_star == 0 else abs(f - f_star) <= 1e-6 * abs(f_star)


def main():
    """Print the comparison table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--plain", action="store_true", help="ordinary gradient instead of conjugate gradient"
    )
    parser.add_argument("--repeat", type=int, default=20, help="warm ESGRA calls to average")
    args = parser.parse_args()
    solver = ESGRA(eps_q=1e-12, max_cycles=500, conjugate_gradient=not args.plain)
    solve = eqx.filter_jit(lambda nlp, x0: minimize(nlp, x0, solver, throw=False))

    header = (
        f"{'problem':8s} {'kind':10s} {'f*':>14s} | {'ESGRA ok':8s} {'f':>14s} {'cyc':>4s} {'compile s':>9s} "
        f"{'warm ms':>8s} | {'SLSQP ok':8s} {'f':>14s} {'it':>4s} {'ms':>7s}"
    )
    print(f"ESGRA {'plain gradient' if args.plain else 'conjugate gradient'}, {solver.step_rule} step rule")
    print(header)
    print("-" * len(header))
    for p in PROBLEMS:
        x0, lower, upper = p.nlp_arrays()
        nlp = NLP(p.objective, eq=p.eq, ineq=p.ineq, lower=lower, upper=upper)
        t = time.perf_counter()
        sol = jax.block_until_ready(solve(nlp, x0))
        first = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(args.repeat):
            sol = jax.block_until_ready(solve(nlp, x0))
        warm = (time.perf_counter() - t) / args.repeat
        f = float(sol.objective)

        slsqp(p, tol=1e-10)  # warm-up: compiles the jitted jax derivatives
        t = time.perf_counter()
        ref = slsqp(p, tol=1e-10)
        t_ref = time.perf_counter() - t

        print(
            f"{p.name:8s} {p.kind:10s} {p.f_star:14.8f} | "
            f"{str(bool(sol.success) and _ok(f, p.f_star)):8s} {f:14.8f} {int(sol.iterations):4d} "
            f"{first - warm:9.2f} {1e3 * warm:8.2f} | "
            f"{str(bool(ref.success) and _ok(ref.fun, p.f_star)):8s} {ref.fun:14.8f} {ref.nit:4d} "
            f"{1e3 * t_ref:7.2f}"
        )


if __name__ == "__main__":
    main()
