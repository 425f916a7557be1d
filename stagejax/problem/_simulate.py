"""Forward simulation of a multi-phase problem under its control laws, with diffrax.

This is used twice: to build the initial guess of a transcription from the laws' guessed parameters, and
to re-simulate an optimum with a tight-tolerance integrator, independently of the transcription's mesh.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._problem import Boundary, Problem


class PhaseHistory(eqx.Module):
    """Time history of one phase: times t (k,), states x (k, n) and controls u (k, m), physical units."""

    name: str = eqx.field(static=True)
    t: Array
    x: Array
    u: Array


def control_values(problem: Problem, i: int, law_params, tau, t, x, p) -> Array:
    """Controls (m,) of phase i at normalised time tau, time t and state x."""
    laws = problem.phases[i].controls
    if not laws:
        return jnp.zeros(0)
    return jnp.stack([law.value(law_params[c], tau, t, x, p) for c, law in enumerate(laws)])


def _phase_vector_field(problem: Problem, i: int):
    dynamics = problem.phases[i].dynamics
    scale = problem.state_scale

    def field(s, y, args):
        # Integration runs in normalised phase time s in [0, 1] and in scaled states, so one tolerance
        # fits every component and a free duration enters only as a factor.
        t_start, duration, law_params, p = args
        t = t_start + duration * s
        x = y * scale
        u = control_values(problem, i, law_params, s, t, x, p)
        return duration * dynamics(t, x, u, p) / scale

    return field


@eqx.filter_jit
def simulate_phases(
    problem: Problem,
    durations: Array,
    law_params,
    p: dict,
    x0: Array,
    save_taus: tuple[Array, ...],
    rtol: float = 1e-9,
    atol: float = 1e-11,
    solver: diffrax.AbstractSolver | None = None,
    max_steps: int = 20_000,
) -> tuple[list[PhaseHistory], Array]:
    """Integrate all phases in order from x0 under the control laws.

    Arguments:
        problem: the problem.
        durations: (P,) phase durations [s].
        law_params: per phase, per channel, the law parameter arrays.
        p: the parameter dict.
        x0: initial state (physical units).
        save_taus: per phase, the normalised times in [0, 1] at which to save (must include 1 last).
        rtol, atol: tolerances of the adaptive step control (on scaled states).
        solver: diffrax solver; default Tsit5.
        max_steps: step limit per phase.

    Returns:
        The per-phase histories, and (P,) booleans: whether each phase integrated successfully.
    """
    solver = diffrax.Tsit5() if solver is None else solver
    histories, codes = [], []
    t_start = jnp.asarray(problem.t0, dtype=float)
    y = x0 / problem.state_scale
    for i, ph in enumerate(problem.phases):
        taus = jnp.asarray(save_taus[i], dtype=float)
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(_phase_vector_field(problem, i)),
            solver,
            t0=0.0,
            t1=1.0,
            dt0=None,
            y0=y,
            args=(t_start, durations[i], law_params[i], p),
            saveat=diffrax.SaveAt(ts=taus),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
            max_steps=max_steps,
            throw=False,
        )
        xs = sol.ys * problem.state_scale
        ts = t_start + durations[i] * taus
        us = jax.vmap(lambda tau, t, x, i=i: control_values(problem, i, law_params[i], tau, t, x, p))(
            taus, ts, xs
        )
        histories.append(PhaseHistory(ph.name, ts, xs, us))
        codes.append(sol.result == diffrax.RESULTS.successful)
        y = sol.ys[-1]
        t_start = t_start + durations[i]
    return histories, jnp.stack(codes)


def guess_parameters(problem: Problem, nodes: list[int]):
    """Durations (P,), law parameters (NumPy, per phase per channel) and parameter dict of the guess.

    Arguments:
        nodes: number of control nodes of each phase's mesh (used by free controls).
    """
    durations = np.array([ph.duration for ph in problem.phases], dtype=float)
    law_params = [
        [law.initial_params(k) for law in ph.controls] for ph, k in zip(problem.phases, nodes, strict=True)
    ]
    return durations, law_params, problem.parameter_values()


def make_boundary(problem: Problem, t_start, t_end, x_start, x_end, law_params, p) -> Boundary:
    """The Boundary of a trajectory from its phase-end times and states (controls from the laws)."""
    phases = range(len(problem.phases))
    u_start = jnp.stack(
        [control_values(problem, i, law_params[i], 0.0, t_start[i], x_start[i], p) for i in phases]
    )
    u_end = jnp.stack([control_values(problem, i, law_params[i], 1.0, t_end[i], x_end[i], p) for i in phases])
    return Boundary(t_start, t_end, x_start, x_end, u_start, u_end, p)
