"""Solve an optimal control problem end to end, and verify an optimum by re-simulation.

`solve` transcribes the problem, builds the forward-simulated guess, compiles and runs the NLP solver
(ESGRA by default) and unpacks the result. `simulate` re-integrates the optimal control laws from the
initial state through all phases with a tight-tolerance diffrax solver, independent of the transcription's
mesh, and reports how well the problem's constraints hold on that independent trajectory.
"""

from __future__ import annotations

import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .nlp import ESGRA, aot_compile, minimize
from .problem import Boundary, PhaseHistory, Problem, simulate_phases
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
        compile_s, solve_s: compile time and warm solve time [s].
    """

    transcribed: TranscribedProblem
    z: Array
    z_guess: Array
    result: object
    trajectory: Trajectory
    guess: Trajectory
    compile_s: float = eqx.field(static=True)
    solve_s: float = eqx.field(static=True)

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
    def cycles(self) -> int:
        return int(self.result.iterations)


def _run(nlp, z0, solver):
    return minimize(nlp, z0, solver=solver, throw=False)


def solve(
    problem: Problem,
    transcription: AbstractTranscription | None = None,
    solver: ESGRA | None = None,
    guess: Array | None = None,
    throw: bool = False,
) -> OCPSolution:
    """Solve a multi-phase optimal control problem.

    Arguments:
        problem: the problem.
        transcription: default `HermiteSimpson(segments=20)`.
        solver: default `ESGRA()`.
        guess: initial decision vector; default the forward simulation of the laws' guesses.
        throw: raise a RuntimeError with the solver's status message when it does not converge.

    Returns:
        OCPSolution with the trajectory, the solver result and the compile and warm solve times.

    Raises:
        RuntimeError: when `throw` and the solver did not converge.
    """
    transcription = HermiteSimpson(segments=20) if transcription is None else transcription
    solver = ESGRA() if solver is None else solver
    tp = transcribe(problem, transcription)
    z0 = tp.guess() if guess is None else jnp.asarray(guess, dtype=float)
    nlp = tp.nlp
    t = time.perf_counter()
    compiled = aot_compile(eqx.filter_jit(_run), nlp, z0, solver)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    result = compiled(nlp, z0, solver)
    jax.block_until_ready(result.x)
    solve_s = time.perf_counter() - t
    out = OCPSolution(tp, result.x, z0, result, tp.unpack(result.x), tp.unpack(z0), compile_s, solve_s)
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
    points: int = 201,
) -> Resimulation:
    """Re-integrate the control laws of a solution with diffrax (Dopri8), independent of the mesh.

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
    taus = tuple(jnp.linspace(0.0, 1.0, points) for _ in problem.phases)
    hist, ok = simulate_phases(
        problem,
        traj.durations,
        traj.law_params,
        traj.p,
        traj.phases[0].x[0],
        taus,
        rtol=rtol,
        atol=atol,
        solver=diffrax.Dopri8(),
        max_steps=100_000,
    )
    b = _boundary(problem, hist, traj)
    eq = jnp.atleast_1d(problem.equality(b)) if problem.equality is not None else jnp.zeros(0)
    ineq = jnp.atleast_1d(problem.inequality(b)) if problem.inequality is not None else jnp.zeros(0)
    err = jnp.stack([h.x[-1] - ph.x[-1] for h, ph in zip(hist, traj.phases, strict=True)])
    return Resimulation(hist, b, eq, ineq, err, ok)


def _boundary(problem: Problem, hist: list[PhaseHistory], traj: Trajectory) -> Boundary:
    return make_boundary(
        problem,
        jnp.stack([h.t[0] for h in hist]),
        jnp.stack([h.t[-1] for h in hist]),
        jnp.stack([h.x[0] for h in hist]),
        jnp.stack([h.x[-1] for h in hist]),
        traj.law_params,
        traj.p,
    )


def history_arrays(result) -> dict[str, np.ndarray]:
    """The solver's per-cycle history (P, Q, f) with the padding removed."""
    out = {}
    for key in ("P", "Q", "f"):
        a = np.asarray(getattr(result.history, key))
        out[key] = a[np.isfinite(a)]
    return out
