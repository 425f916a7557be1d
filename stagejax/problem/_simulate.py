"""Forward simulation of a multi-phase problem under its control laws, with diffrax.

This is used twice: to build the initial guess of a transcription from the laws' guessed parameters, and
to re-simulate an optimum with a tight-tolerance integrator, independently of the transcription's mesh.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from ._controls import controls_at_points, controls_of_phase
from ._problem import Boundary, Problem


class PhaseHistory(eqx.Module):
    """Time history of one phase: times t (k,), states x (k, n) and controls u (k, m), physical units."""

    name: str = eqx.field(static=True)
    t: Array
    x: Array
    u: Array


# The forward-simulated guess and the re-simulation of an optimum share one compiled program: the same
# integrator and step limit, and a grid of saved points of one length (`save_grid`: the union of the
# points asked for, padded to SAVED_POINTS with repeats of the last point). Saved points are read from the
# integrator's dense output and cost no steps, so the re-simulation saves many: its largest dynamic
# pressure, a peak on a kink of the trajectory, is then sampled to a few Pa.
# MAX_STEPS is the step limit of one phase's integration and the length of its dense-output buffer
# (one step's interpolation data: a few hundred floats for Dopri8 and seven states).
# (diffrax is imported where a program is traced, not with stagejax: a run whose programs all come from
# the cache never needs it.)
MAX_STEPS = 4096
SAVED_POINTS = 1001


def save_grid(save_taus) -> np.ndarray:
    """The sorted union of every phase's `save_taus`, padded with 1.0 to at least SAVED_POINTS entries.

    Arguments:
        save_taus: per phase, the normalised times wanted (0 first, 1 last).
    """
    grid = np.unique(np.concatenate([np.asarray(t, dtype=float) for t in save_taus]))
    return np.concatenate([grid, np.ones(max(SAVED_POINTS - len(grid), 0))])


def simulate_phases(
    problem: Problem,
    durations: Array,
    law_params,
    p: dict,
    x0: Array,
    save_taus: tuple[Array, ...],
    rtol: float = 1e-9,
    atol: float = 1e-11,
    solver=None,
    max_steps: int = MAX_STEPS,
) -> tuple[list[PhaseHistory], Array]:
    """Integrate all phases in order from x0 under the control laws.

    Called with concrete arrays it runs one compiled program for all phases (kept in the cache, see
    `stagejax._cache`); called inside a trace (jit, vmap) it becomes part of the caller's program.

    Arguments:
        problem: the problem.
        durations: (P,) phase durations [s].
        law_params: per phase, per channel, the law parameter arrays.
        p: the parameter dict.
        x0: initial state (physical units).
        save_taus: per phase, the normalised times in [0, 1] at which to save (0 first, 1 last).
        rtol, atol: tolerances of the adaptive step control (on scaled states); runtime values.
        solver: diffrax solver; default (None) `diffrax.Dopri8()`.
        max_steps: step limit of each phase's integration (a phase that needs more fails, `ok` False).

    Returns:
        The per-phase histories, and (P,) booleans: whether each phase integrated successfully.
    """
    grid = save_grid(save_taus)
    ts, xs, us, ok = _run(problem, durations, law_params, p, x0, grid, rtol, atol, solver, max_steps)
    if not isinstance(ts, jax.core.Tracer):
        # Picked on the host: eager JAX would compile a program for every slice.
        ts, xs, us = np.asarray(ts), np.asarray(xs), np.asarray(us)
    hist = []
    for i, (ph, taus) in enumerate(zip(problem.phases, save_taus, strict=True)):
        index = np.searchsorted(grid, np.asarray(taus, dtype=float))
        hist.append(PhaseHistory(ph.name, ts[i, index], xs[i, index], us[i, index]))
    return hist, ok


def _run(problem, durations, law_params, p, x0, grid, rtol, atol, solver, max_steps):
    leaves = jax.tree.leaves((durations, law_params, p, x0, rtol, atol))
    if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        tol = (jnp.asarray(rtol, float), jnp.asarray(atol, float))
        return integrate_phases(problem, durations, law_params, p, x0, grid, *tol, solver, max_steps)
    from .._cache import compile_program

    args = (problem, _as_arrays(durations), _as_arrays(law_params), _as_arrays(p), _as_arrays(x0), grid)
    args += (np.asarray(rtol, dtype=float), np.asarray(atol, dtype=float), solver, max_steps)
    return compile_program("simulate", integrate_phases, *args)(*args)


def _as_arrays(tree):
    # One structure for every caller (NumPy or JAX arrays, Python floats): float64 NumPy arrays.
    return jax.tree.map(lambda a: np.asarray(a, dtype=float), tree)


def integrate_phases(problem, durations, law_params, p, x0, grid, rtol, atol, solver, max_steps):
    """Integrate every phase under its control laws, saving at the normalised times `grid` (traceable).

    One adaptive diffrax solve per phase, in a scan over the phases; the saved points are read from the
    solver's own dense output (`SaveAt(dense=True)`), so the save grid costs no steps. The phase index
    selects the phase's control laws (a switch) and its dynamics (stacked by structure, as in the
    transcriptions). So the program holds one integrator whatever the number of phases, and the grid, the
    tolerances and every number of the problem are runtime inputs. (Saving with `SaveAt(ts=...)` instead
    would put host callbacks, diffrax's checks of the times, into the program, and a program with callbacks
    cannot be stored.)

    Arguments:
        grid: (K,) non-decreasing normalised save times, from 0 to 1.
        rtol, atol: scalar tolerances.
        solver: a diffrax solver, or None for Dopri8.
        Other arguments as in `simulate_phases`.

    Returns:
        ts (P, K), xs (P, K, n), us (P, K, m), ok (P,).
    """
    import diffrax

    from ._problem import call_member, member_at, phase_groups, stack_members

    solver = diffrax.Dopri8() if solver is None else solver
    scale = problem.state_scale
    P = len(problem.phases)
    groups = phase_groups(problem)
    group_of, member_of = np.zeros(P, int), np.zeros(P, int)
    for g, group in enumerate(groups):
        for j, i in enumerate(group):
            group_of[i], member_of[i] = g, j
    stacked = [stack_members([problem.phases[i].dynamics for i in group]) for group in groups]
    branches = [lambda j, t, x, u, s=s: member_at(s, j)(t, x, u, p) for s in stacked]

    def dynamics(i, t, x, u):
        return call_member(branches, group_of, member_of, i, t, x, u)

    controls = controls_of_phase(problem, law_params, p)

    def field(s, y, args):
        # Normalised phase time s in [0, 1] and scaled states: one tolerance fits every component and a
        # free duration enters only as a factor.
        i, t_start, duration = args
        t = t_start + duration * s
        x = y * scale
        return duration * dynamics(i, t, x, controls(i, s, t, x)) / scale

    durations = jnp.asarray(durations, dtype=float)
    grid = jnp.asarray(grid, dtype=float)
    term = diffrax.ODETerm(field)
    controller = diffrax.PIDController(rtol=rtol, atol=atol)

    def enter(i, y):
        # A phase's link (a mass drop, a jettison) maps the previous phase's final state to its first one.
        def branch(k):
            link = problem.phases[k].link
            return (lambda y: y) if link is None else (lambda y, link=link: link(y * scale, p) / scale)

        return lax.switch(i, [branch(k) for k in range(P)], y)

    linked = any(ph.link is not None for ph in problem.phases)

    def phase(carry, i):
        y, t_start = carry
        if linked:
            y = enter(i, y)
        args = (i, t_start, durations[i])

        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0=0.0,
            t1=1.0,
            dt0=None,
            y0=y,
            args=args,
            saveat=diffrax.SaveAt(t1=True, dense=True),
            stepsize_controller=controller,
            max_steps=max_steps,
            throw=False,
        )
        y_end = sol.ys[-1]
        xs = jax.vmap(sol.evaluate)(grid) * scale
        ts = t_start + durations[i] * grid
        us = jax.vmap(lambda s, t, x: controls(i, s, t, x))(grid, ts, xs)
        return (y_end, t_start + durations[i]), (ts, xs, us, sol.result == diffrax.RESULTS.successful)

    start = (jnp.asarray(x0, dtype=float) / scale, jnp.asarray(problem.t0, dtype=float))
    _, (ts, xs, us, ok) = lax.scan(phase, start, jnp.arange(P))
    return ts, xs, us, ok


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
    # The start and end of every phase in one evaluation of the laws: two points per phase.
    taus = [jnp.array([0.0, 1.0])] * len(problem.phases)
    ts = list(jnp.stack([t_start, t_end], axis=1))  # per phase (2,)
    xs = list(jnp.stack([x_start, x_end], axis=1))  # per phase (2, n)
    us = jnp.stack(controls_at_points(problem, law_params, taus, ts, xs, p))  # (P, 2, m)
    return Boundary(t_start, t_end, x_start, x_end, us[:, 0], us[:, 1], p)
