"""scipy SLSQP on stagejax's VLM-1 NLP: the same functions, Jacobians, bounds and guess as ESGRA.

The objective, its gradient (jax.grad), the equalities and their structured Jacobian (tp.eq_jac), the
inequalities and their Jacobian (tp.ineq_jac) are each compiled ahead of time (`eqx.filter_jit(...)
.lower(tp, z0).compile()`); scipy calls them from Python with NumPy arrays. stagejax writes inequalities
as d(z) <= 0, scipy as fun(z) >= 0: the sign is flipped here. Bounds are tp.lower / tp.upper (with inf).
The SLSQP subproblem is dense, O(n^3) per iteration in the number of variables. The record splits the
solve time into the time spent in the JAX callbacks and the rest (SLSQP itself).

Run:  python benchmarks/peers/scipy_slsqp.py --scenario 1 --segments 10
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np


def compile_functions(tp, z0):
    """AOT-compiled objective, gradient, eq, eq_jac, ineq, ineq_jac of a TranscribedProblem; and the time."""
    import equinox as eqx
    import jax

    fns = {
        "objective": lambda tp, z: tp.objective(z),
        "gradient": lambda tp, z: jax.grad(tp.objective)(z),
        "eq": lambda tp, z: tp.eq(z),
        "eq_jac": lambda tp, z: tp.eq_jac(z),
        "ineq": lambda tp, z: tp.ineq(z),
        "ineq_jac": lambda tp, z: tp.ineq_jac(z),
    }
    t = time.perf_counter()
    compiled = {name: eqx.filter_jit(fn).lower(tp, z0).compile() for name, fn in fns.items()}
    compile_s = time.perf_counter() - t
    return compiled, compile_s


def solve(tp, z0, compiled, maxiter: int = 1000, ftol: float = 1e-12):
    """One SLSQP solve from z0; returns the scipy OptimizeResult and the wall time."""
    import scipy.optimize as so

    spent = {"callbacks_s": 0.0, "calls": 0}

    def call(name, z, sign=1.0):
        t = time.perf_counter()
        out = sign * np.asarray(compiled[name](tp, np.asarray(z, dtype=np.float64)), dtype=np.float64)
        spent["callbacks_s"] += time.perf_counter() - t
        spent["calls"] += 1
        return out

    constraints = [
        {"type": "eq", "fun": lambda z: call("eq", z), "jac": lambda z: call("eq_jac", z)},
    ]
    if tp.num_ineq:
        constraints.append(
            {
                "type": "ineq",
                "fun": lambda z: call("ineq", z, -1.0),
                "jac": lambda z: call("ineq_jac", z, -1.0),
            }
        )
    lower = np.asarray(tp.lower, dtype=np.float64)
    upper = np.asarray(tp.upper, dtype=np.float64)
    t = time.perf_counter()
    res = so.minimize(
        lambda z: float(call("objective", z)),
        np.asarray(z0, dtype=np.float64),
        jac=lambda z: call("gradient", z),
        method="SLSQP",
        bounds=so.Bounds(lower, upper),
        constraints=constraints,
        options={"maxiter": maxiter, "ftol": ftol},
    )
    res.callbacks_s, res.calls = spent["callbacks_s"], spent["calls"]
    return res, time.perf_counter() - t


def run(scenario="1", transcription="collocation", segments=10, repeats=1, maxiter=1000, ftol=1e-12):
    """Transcribe, guess, compile, solve `repeats` times; a JSON-ready record."""
    import jax

    from stagejax.scenarios.vlm1 import vlm1_problem, vlm1_transcription
    from stagejax.transcription import transcribe

    t = time.perf_counter()
    tp = transcribe(vlm1_problem(scenario), vlm1_transcription(transcription, segments))
    z0 = jax.block_until_ready(tp.guess())
    guess_s = time.perf_counter() - t
    compiled, compile_s = compile_functions(tp, z0)
    times, res = [], None
    for _ in range(repeats):
        res, dt = solve(tp, z0, compiled, maxiter, ftol)
        times.append(dt)
    traj = tp.unpack(res.x)
    vehicle = tp.problem.phases[0].dynamics.vehicle
    eq = np.asarray(compiled["eq"](tp, res.x))
    ineq = np.asarray(compiled["ineq"](tp, res.x)) if tp.num_ineq else np.zeros(0)
    return {
        "payload_kg": float(traj.p["kc"]) * float(vehicle.mc_ref),
        "mp1_kg": float(traj.p.get("k1", 1.0)) * float(vehicle.mp_ref[0]),
        "mp2_kg": float(traj.p.get("k2", 1.0)) * float(vehicle.mp_ref[1]),
        "iterations": int(res.nit),
        "function_evaluations": int(res.nfev),
        "jacobian_evaluations": int(res.njev),
        "callbacks_s": float(res.callbacks_s),
        "callback_calls": int(res.calls),
        "status": f"{res.status}: {res.message}",
        "success": bool(res.success),
        "violation": float(max(np.max(np.abs(eq), initial=0.0), np.max(ineq, initial=0.0))),
        "n_variables": int(z0.shape[0]),
        "guess_s": guess_s,
        "compile_s": compile_s,
        "solve_s": statistics.median(times),
        "solve_s_min": min(times),
        "solve_s_max": max(times),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description="scipy SLSQP on stagejax's VLM-1 NLP")
    ap.add_argument("--scenario", default="1", choices=["nominal", "1", "2"])
    ap.add_argument("--transcription", default="collocation", choices=["collocation", "shooting"])
    ap.add_argument("--segments", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--maxiter", type=int, default=1000)
    ap.add_argument("--ftol", type=float, default=1e-12)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    out = run(args.scenario, args.transcription, args.segments, args.repeats, args.maxiter, args.ftol)
    print(
        f"scipy SLSQP, scenario {args.scenario}, {args.transcription}, {args.segments} segments/phase, "
        f"n={out['n_variables']}\n  payload {out['payload_kg']:.3f} kg  mp2 {out['mp2_kg']:.1f} kg  "
        f"iterations {out['iterations']}  violation {out['violation']:.1e}  status {out['status']}\n"
        f"  compile {out['compile_s']:.1f} s  solve median {out['solve_s']:.2f} s "
        f"(min {out['solve_s_min']:.2f}, max {out['solve_s_max']:.2f}, {args.repeats} runs); of the last "
        f"run, {out['callbacks_s']:.2f} s in {out['callback_calls']} calls of the JAX functions"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out | vars(args), f, indent=2)


if __name__ == "__main__":
    main()
