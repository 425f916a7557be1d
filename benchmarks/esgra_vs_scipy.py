"""ESGRA against scipy SLSQP on the Hock-Schittkowski set of tests/hock_schittkowski.py.

ESGRA is jitted: the first call (compile + run) and the mean of warm calls are reported separately, each
ended with `block_until_ready`. SLSQP uses the same functions with jitted jax gradients and Jacobians
(warmed up once, so its time is the solve alone, Python loop included).

`--large N` adds a synthetic problem of the size of the real transcription (N variables, N - 10 equality
constraints in a chain like the shooting defects, a few global parameters, two bounds, dense Jacobian
supplied), to show the cost of a gradient cycle at that size.

Run from the repository root:
    .venv/bin/python benchmarks/esgra_vs_scipy.py [--direction {quasi-newton,conjugate,plain}]
    [--repeat N] [--large 1340]
"""

import argparse
import os
import pathlib
import sys
import time

# LAPACK (OpenBLAS) threads wait for cores instead of working when the cores are shared, which makes
# small factorisations orders of magnitude slower (benchmarks/results/2026-12-14-openblas-threads.md).
# Set before jax loads LAPACK.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

from hock_schittkowski import PROBLEMS, slsqp  # noqa: E402

from stagejax.nlp import ESGRA, NLP, FletcherReeves, ProjectedGradient, minimize  # noqa: E402


def _ok(f, f_star):
    return abs(f) <= 1e-8 if f_star == 0 else abs(f - f_star) <= 1e-6 * abs(f_star)


class _Chain(eqx.Module):
    """c(x) = B x + 0.05 sin(x[:m]) - b with B bidiagonal plus 5 dense parameter columns."""

    B: jax.Array
    b: jax.Array

    def __call__(self, x):
        return self.B @ x + 0.05 * jnp.sin(x[: self.b.shape[0]]) - self.b


class _ChainJacobian(eqx.Module):
    B: jax.Array

    def __call__(self, x):
        m = self.B.shape[0]
        return self.B.at[jnp.arange(m), jnp.arange(m)].add(0.05 * jnp.cos(x[:m]))


class _Objective(eqx.Module):
    q: jax.Array

    def __call__(self, x):
        return self.q @ x + 0.5 * jnp.sum((x - 1.0) ** 2) / x.shape[0]


def _large(n, solver):
    m = n - 10
    rng = np.random.default_rng(0)
    B = np.zeros((m, n))
    for i in range(m):
        B[i, i] = 1.0
        B[i, i + 1] = -1.0 + 0.1 * rng.standard_normal()
        B[i, n - 5 :] = 0.05 * rng.standard_normal(5)
    B = jnp.asarray(B)
    nlp = NLP(
        _Objective(jnp.zeros(n).at[-1].set(-1.0)),
        eq=_Chain(B, jnp.asarray(rng.standard_normal(m))),
        eq_jac=_ChainJacobian(B),
        lower=jnp.full(n, -jnp.inf).at[n - 3].set(0.0),
        upper=jnp.full(n, jnp.inf).at[n - 2].set(0.5),
    )
    solve = eqx.filter_jit(lambda nlp, x0: minimize(nlp, x0, solver, throw=False))
    x0 = jnp.zeros(n)
    t = time.perf_counter()
    sol = jax.block_until_ready(solve(nlp, x0))
    first = time.perf_counter() - t
    t = time.perf_counter()
    sol = jax.block_until_ready(solve(nlp, x0))
    warm = time.perf_counter() - t
    print(
        f"\nsynthetic chain n = {n}, m = {m}: {sol.message}\n"
        f"  cycles {int(sol.iterations)}, restoration steps {int(sol.restoration_steps)}, "
        f"Jacobian evaluations {int(sol.jacobian_evaluations)}, "
        f"compile {first - warm:.1f} s, warm solve {warm:.2f} s "
        f"({warm / max(int(sol.iterations), 1):.3f} s per cycle)"
    )


_DIRECTIONS = {
    "quasi-newton": {},
    "conjugate": dict(direction=FletcherReeves()),
    "plain": dict(direction=ProjectedGradient()),
}


def main():
    """Print the comparison table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--direction",
        choices=("quasi-newton", "conjugate", "plain"),
        default="quasi-newton",
        help="search direction: ESGRA's default quasi-Newton metric, Fletcher-Reeves conjugate gradient, "
        "or the ordinary gradient",
    )
    parser.add_argument("--repeat", type=int, default=20, help="warm ESGRA calls to average")
    parser.add_argument("--large", type=int, default=0, help="also solve a synthetic problem of this size")
    args = parser.parse_args()
    direction = _DIRECTIONS[args.direction]
    solver = ESGRA(eps_q=1e-12, max_cycles=500, **direction)
    solve = eqx.filter_jit(lambda nlp, x0: minimize(nlp, x0, solver, throw=False))

    header = (
        f"{'problem':8s} {'kind':10s} {'f*':>14s} | {'ESGRA ok':8s} {'f':>14s} {'cyc':>4s} {'compile s':>9s} "
        f"{'warm ms':>8s} | {'SLSQP ok':8s} {'f':>14s} {'it':>4s} {'ms':>7s}"
    )
    print(f"ESGRA {args.direction} direction, {type(solver.step_rule).__name__} step rule")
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

    if args.large:
        _large(args.large, ESGRA(eps_q=1e-10, max_cycles=30, **direction))


if __name__ == "__main__":
    main()
