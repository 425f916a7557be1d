"""Solve an optimal control problem end to end, and verify an optimum by re-simulation.

`solve` transcribes the problem, builds the forward-simulated guess, compiles and runs the NLP solver
(ESGRA by default) and unpacks the result. `simulate` re-integrates the optimal control laws from the
initial state through all phases with a tight-tolerance diffrax solver, independent of the transcription's
mesh, and reports how well the problem's constraints hold on that independent trajectory.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._cache import compile_program, program_records, record_of, recorded_programs, submit_traced
from ._checks import check_data, check_guess
from ._differentiate import solve_transcribed
from .nlp import ESGRA
from .problem import Boundary, Problem, simulate_phases
from .problem._simulate import make_boundary
from .transcription import HermiteSimpson, Trajectory, TranscribedProblem, transcribe
from .transcription._base import AbstractTranscription


class OCPSolution(eqx.Module):
    """The result of `solve`.

    Fields:
        transcribed: the TranscribedProblem (NLP functions, layout, `unpack`).
        z, z_guess: the optimal and the initial decision vectors (non-dimensional).
        result: the NLP solver's Solution (status, cycles, multipliers, history).
        trajectory, guess: the optimal and the initial trajectories in physical units.
        compile_s, solve_s: time to get the compiled solve (trace, lower and compile, or load it from
            the cache) and the solve's run time [s], on the code of the solve program's tier.
        programs: per compiled program of the solve ("simulate" for the guess, "solve"), a tuple
            (name, source, seconds, tier); source "compiled", "loaded" (from the cache), "recompiled"
            (stored program loaded, XLA executable compiled) or "memory"; tier "full", or "quick" for a
            first solve of its structure, run on quickly compiled code while the full compile is done in
            the background (see `stagejax._cache` and `stagejax._upgrade`).
    """

    transcribed: TranscribedProblem
    z: Array
    z_guess: Array
    result: object
    trajectory: Trajectory
    guess: Trajectory
    compile_s: float = eqx.field(static=True)
    solve_s: float = eqx.field(static=True)
    programs: tuple = eqx.field(static=True, default=())

    @property
    def problem(self) -> Problem:
        return self.transcribed.problem

    @property
    def success(self) -> bool:
        return bool(self.result.success)

    @property
    def status(self):
        return self.result.status

    @property
    def status_name(self) -> str:
        """The status's short name ("converged", "max_cycles", "step_failed", ...)."""
        return self.result.status_name

    @property
    def cycles(self) -> int:
        return int(self.result.iterations)


def _run(tp: TranscribedProblem, z0, solver):
    # One program: the (differentiable) solve and the unpacking of its result and of its guess.
    optimum = solve_transcribed(tp, z0, solver)
    return optimum.result, optimum.trajectory, tp.unpack(z0)


def solve(
    problem: Problem,
    transcription: AbstractTranscription | None = None,
    solver: ESGRA | None = None,
    guess: Array | None = None,
    *,
    throw: bool = False,
    meanwhile: Callable[[TranscribedProblem, np.ndarray], None] | None = None,
) -> OCPSolution:
    """Solve a multi-phase optimal control problem.

    Arguments:
        problem: the problem.
        transcription: default `HermiteSimpson(segments=20)`.
        solver: default `ESGRA()`.
        guess: initial decision vector; default the forward simulation of the laws' guesses.
        throw: raise a RuntimeError with the solver's status message when it does not converge.
        meanwhile: `meanwhile(tp, z0)` is called with the transcribed problem and the guess when the
            solve's program is being compiled (not when it is loaded from the cache), in this thread,
            once the guess is ready and before the solve runs: the time to get the programs the caller
            will run on the solution, from arrays of the same structure (the command line's tables).

    The compiled solve is not itself differentiable: for derivatives of the optimum with respect to the
    problem's numbers, call `stagejax.solve_transcribed(tp, z0)` inside `jax.grad` / `jax.jacfwd`, with
    `tp = transcribe(problem, transcription)` and `z0 = tp.guess()` built outside.

    Returns:
        OCPSolution with the trajectory, the solver result and the compile and warm solve times.

    Raises:
        ValueError: when the problem's data holds NaN, or the guess (given, or forward-simulated) NaN or
            inf; the message names the field, or the phase and the unknowns.
        RuntimeError: when `throw` and the solver did not converge.
    """
    transcription = HermiteSimpson(segments=20) if transcription is None else transcription
    solver = ESGRA() if solver is None else solver
    check_data(problem)  # NaN in the data: ValueError naming the field, before any simulation (_checks.py)
    tp = transcribe(problem, transcription)
    programs = []
    # The solve's program depends on the guess's shape only: it is got (traced and compiled, or loaded)
    # in a second thread while this one simulates the guess. XLA compiles without holding the GIL, so
    # on a cold start the guess's trace and compile overlap the solve's compile.
    stand_in = np.zeros(tp.layout.size)
    compiling = threading.Event()
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        # quick: a first solve of this structure runs on quickly compiled code while the full compile
        # is done in the background for later runs (stagejax/_upgrade.py). The guess starts once the
        # solve's program is traced or its stored program read, so that the two traces do not share the GIL.
        pending = submit_traced(
            pool,
            compile_program,
            "solve",
            _run,
            tp,
            stand_in,
            solver,
            quick=True,
            on_compile=compiling.set,
        )
        with recorded_programs(programs):
            z0 = tp.guess() if guess is None else np.asarray(guess, dtype=float)
        check_guess(tp, z0)  # a non-finite guess: ValueError naming the phase, before compiling (_checks.py)
        if meanwhile is not None and compiling.is_set() and not pending.done() and z0.shape == stand_in.shape:
            meanwhile(tp, z0)
        program = pending.result()
    programs.append(record_of(program))
    if z0.shape != stand_in.shape:
        raise ValueError(
            f"solve(guess=...) must have shape {stand_in.shape}, the decision vector's; got {z0.shape}."
        )
    t = time.perf_counter()
    result, trajectory, guess_trajectory = program(tp, z0, solver)
    jax.block_until_ready(result.x)
    solve_s = time.perf_counter() - t
    out = OCPSolution(
        tp,
        result.x,
        jnp.asarray(z0),
        result,
        trajectory,
        guess_trajectory,
        program.lower_s + program.compile_s,
        solve_s,
        tuple((r["name"], r["source"], r["seconds"], r["tier"]) for r in program_records(programs)),
    )
    if throw and not out.success:
        raise RuntimeError(f"solve did not converge: {out.status}")
    return out


class Resimulation(eqx.Module):
    """An optimum re-integrated with a tight-tolerance solver from the initial state.

    Fields:
        phases: per-phase histories (times, states, controls) of the re-simulation.
        boundary: its phase-boundary values.
        equality: the problem's equality residuals on it (non-dimensional).
        inequality: the problem's inequality residuals on it (<= 0 satisfied).
        end_state_error: (P, n) re-simulated minus transcribed end state of each phase, physical units.
        integrated: (P,) whether each phase integrated successfully.
    """

    phases: list
    boundary: Boundary
    equality: Array
    inequality: Array
    end_state_error: Array
    integrated: Array


def simulate(
    problem: Problem,
    solution: OCPSolution | Trajectory,
    rtol: float = 1e-11,
    atol: float = 1e-12,
    points: int = 1001,
) -> Resimulation:
    """Re-integrate the control laws of a solution with diffrax (Dopri8), independent of the mesh.

    Traceable (the sweeps call it inside their vmapped solve); called on concrete values it runs two
    compiled programs from the cache: the integration, shared with the forward-simulated guess of the
    same mesh, and the constraint residuals.

    Arguments:
        problem: the problem.
        solution: an OCPSolution or a Trajectory (its durations, parameters and law parameters are used;
            the integration starts from its initial state).
        rtol, atol: tolerances on the scaled states.
        points: saved points per phase.

    Returns:
        Resimulation with the constraint residuals on the re-simulated trajectory.
    """
    traj = solution.trajectory if isinstance(solution, OCPSolution) else solution
    taus = tuple(np.linspace(0.0, 1.0, points) for _ in problem.phases)
    hist, ok = simulate_phases(
        problem,
        traj.durations,
        traj.law_params,
        traj.p,
        traj.phases[0].x[0],
        taus,
        rtol=rtol,
        atol=atol,
    )
    traced = isinstance(hist[0].t, jax.core.Tracer)
    xp = jnp if traced else np
    ends = [xp.stack([h.t[0] for h in hist]), xp.stack([h.t[-1] for h in hist])]
    ends += [xp.stack([h.x[0] for h in hist]), xp.stack([h.x[-1] for h in hist])]
    args = (problem, *ends, traj.law_params, traj.p)
    check = _constraints if traced else compile_program("resimulation_constraints", _constraints, *args)
    b, eq, ineq = check(*args)
    err = xp.stack([h.x[-1] - xp.asarray(ph.x[-1]) for h, ph in zip(hist, traj.phases, strict=True)])
    return Resimulation(hist, b, eq, ineq, err, ok)


def _constraints(problem: Problem, t_start, t_end, x_start, x_end, law_params, p):
    """The Boundary of a re-simulated trajectory and the problem's equality and inequality residuals."""
    b = make_boundary(problem, t_start, t_end, x_start, x_end, law_params, p)
    eq = jnp.atleast_1d(problem.equality(b)) if problem.equality is not None else jnp.zeros(0)
    ineq = jnp.atleast_1d(problem.inequality(b)) if problem.inequality is not None else jnp.zeros(0)
    return b, eq, ineq


def history_arrays(result) -> dict[str, np.ndarray]:
    """The solver's per-cycle history (P, Q, f) with the padding removed."""
    out = {}
    for key in ("P", "Q", "f"):
        a = np.asarray(getattr(result.history, key))
        out[key] = a[np.isfinite(a)]
    return out
