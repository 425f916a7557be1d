"""Where every unknown and every constraint row of a transcribed problem lives: the index maps.

The maps follow from the problem's phases, the transcription's point and row counts and the control
laws' parameter counts alone; `grid` computes them directly. The only traces are shape evaluations of
the user's functions whose lengths nothing else gives: the problem's `equality` and `inequality` and
the phases' path constraints.

Decision vector z (non-dimensional), in this order; `Layout` holds each group as a (start, size) pair:
    durations          (start, len(free_durations)): the free phase durations / time_scale, in phase order;
                       `free_durations` lists their phases.
    parameters         (start, len(free_parameters)): the free static parameters / their scale, in the
                       problem's order; `free_parameters` lists their names.
    laws[i][c]         (start, law.num_params(segments[i] + 1)): the parameters of control channel c's law
                       in phase i (as given: radians for angles), phase by phase, channel by channel.
    states[i]          (start, points[i] * n): the state points of phase i, (points[i], n) / state_scale
                       row-major: state point j is z[start + j n : start + (j + 1) n].

Equality rows (`eq`), in this order; `Grid` holds each block as a (start, size) pair:
    defects[i]         (start, segments[i] * rows_per_segment): phase i's defects, segment k's rows at
                       start + k rows_per_segment.
    path equalities    `PathLayout.eq_start`, `PathLayout.num_eq` (transcription/_path.py): phase by
                       phase, path point by path point.
    continuity         (start, (P - 1) n): state continuity, or the phase's link, at junction i (between
                       phases i and i + 1) in rows start + i n ... start + (i + 1) n.
    control_links      (start, len(control_links(problem))): control continuity, one row per link.
    equalities         (start, k): the problem's `equality`.
Inequality rows (`ineq`, <= 0):
    inequalities       (0, k): the problem's `inequality`.
    path inequalities  `PathLayout.ineq_start`, `PathLayout.num_ineq`: as the path equalities.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..problem._problem import Problem, control_links
from ..problem._simulate import make_boundary
from ._path import PathLayout, path_layout


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each group of unknowns lives in the decision vector (all slices are (start, size)).

    Fields (see the module docstring for the order of the groups):
        n, m: states and controls per point.
        segments, points: per phase, the segment count and the number of state points.
        free_durations: the phases whose duration is an unknown.
        durations: (start, size) of the free durations.
        free_parameters: names of the free static parameters.
        parameters: (start, size) of the free parameters.
        laws: per phase, per control channel, (start, size) of the law's parameters.
        states: per phase, (start, points * n) of its state points.
        size: length of z.
    """

    n: int
    m: int
    segments: tuple[int, ...]
    points: tuple[int, ...]
    free_durations: tuple[int, ...]
    durations: tuple[int, int]
    free_parameters: tuple[str, ...]
    parameters: tuple[int, int]
    laws: tuple[tuple[tuple[int, int], ...], ...]
    states: tuple[tuple[int, int], ...]
    size: int

    def named_slices(self) -> dict[str, slice]:
        """The decision vector's groups as slices: times, parameters, controls, states."""
        first_law = (
            self.laws[0][0][0] if self.laws and self.laws[0] else self.parameters[0] + self.parameters[1]
        )
        return {
            "times": slice(self.durations[0], self.durations[0] + self.durations[1]),
            "parameters": slice(self.parameters[0], self.parameters[0] + self.parameters[1]),
            "controls": slice(first_law, self.states[0][0]),
            "states": slice(self.states[0][0], self.size),
        }

    def point_cols(self, i: int, j: int) -> list[int]:
        """Columns of state point j of phase i."""
        s0 = self.states[i][0] + j * self.n
        return list(range(s0, s0 + self.n))

    def global_cols(self) -> list[int]:
        """Columns every row may read: the free durations and the free parameters."""
        return list(range(self.parameters[0] + self.parameters[1]))


@dataclasses.dataclass(frozen=True)
class Grid:
    """The decision vector's layout and where each block of constraint rows lives.

    Fields (see the module docstring for the order of the blocks; all (start, size) pairs):
        layout: the decision vector's Layout.
        rows_per_segment: defect rows of one segment.
        defects: per phase, its defect rows in `eq`.
        path: the path rows' PathLayout, or None when no phase has path constraints.
        continuity, control_links, equalities: blocks of `eq`.
        inequalities: the problem's inequalities in `ineq`.
        num_eq, num_ineq: the number of equality and inequality rows.
    """

    layout: Layout
    rows_per_segment: int
    defects: tuple[tuple[int, int], ...]
    path: PathLayout | None
    continuity: tuple[int, int]
    control_links: tuple[int, int]
    equalities: tuple[int, int]
    inequalities: tuple[int, int]
    num_eq: int
    num_ineq: int


class Decoded(eqx.Module):
    """The decision vector in physical units."""

    durations: Array  # (P,)
    t_start: Array  # (P,)
    p: dict
    law_params: list  # per phase, per channel
    states: list  # per phase, (points, n)


def _pairs(sizes: list[int], start: int) -> tuple[list[tuple[int, int]], int]:
    # Consecutive (start, size) pairs of the given sizes from `start`, and the end of the last.
    out = []
    for k in sizes:
        out.append((start, k))
        start += k
    return out, start


def layout_of(problem: Problem, segments: tuple[int, ...], points: tuple[int, ...]) -> Layout:
    """The decision vector's Layout of a problem on a mesh.

    Arguments:
        problem: the optimal control problem.
        segments: per phase, the segment count.
        points: per phase, the number of state points.

    Returns:
        The Layout.
    """
    free_durations = tuple(i for i, ph in enumerate(problem.phases) if ph.free_duration)
    free_parameters = tuple(par.name for par in problem.parameters if par.free)
    end = len(free_durations) + len(free_parameters)
    laws = []
    for ph, s in zip(problem.phases, segments, strict=True):
        per, end = _pairs([law.num_params(s + 1) for law in ph.controls], end)
        laws.append(tuple(per))
    states, end = _pairs([k * problem.num_states for k in points], end)
    return Layout(
        problem.num_states,
        problem.num_controls,
        tuple(segments),
        tuple(points),
        free_durations,
        (0, len(free_durations)),
        free_parameters,
        (len(free_durations), len(free_parameters)),
        tuple(laws),
        tuple(states),
        end,
    )


def decode(problem: Problem, layout: Layout, z: Array) -> Decoded:
    """The decision vector z in physical units (the inverse of `encode`)."""
    d0, _ = layout.durations
    free = {i: d0 + k for k, i in enumerate(layout.free_durations)}
    durations = jnp.stack(
        [
            z[free[i]] * problem.time_scale if i in free else jnp.asarray(ph.duration, dtype=float)
            for i, ph in enumerate(problem.phases)
        ]
    )
    t_start = problem.t0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum(durations)[:-1]])
    p0 = layout.parameters[0]
    p = {}
    j = 0
    for par in problem.parameters:
        if par.free:
            p[par.name] = z[p0 + j] * par.scale
            j += 1
        else:
            p[par.name] = jnp.asarray(par.value, dtype=float)
    law_params = [[z[s : s + k] for s, k in per] for per in layout.laws]
    states = [
        z[s : s + k].reshape(npts, layout.n) * problem.state_scale
        for (s, k), npts in zip(layout.states, layout.points, strict=True)
    ]
    return Decoded(durations, t_start, p, law_params, states)


def encode(problem: Problem, layout: Layout, durations, p: dict, law_params, states) -> Array:
    """The decision vector of a trajectory given in physical units (the inverse of `decode`).

    With concrete inputs it is computed in NumPy (no eager JAX on the path to a solve).

    Arguments:
        durations: (P,) phase durations; p: parameter values by name; law_params: per phase, per channel,
            the law's parameters; states: per phase, the (points, n) states at the state points.

    Returns:
        The decision vector z (non-dimensional).
    """
    traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((durations, p, law_params, states)))
    xp = jnp if traced else np
    if not traced:
        durations, p, law_params, states = jax.tree.map(np.asarray, (durations, p, law_params, states))
    time_scale, state_scale = xp.asarray(problem.time_scale), xp.asarray(problem.state_scale)
    parts = [xp.asarray([durations[i] / time_scale for i in layout.free_durations], dtype=float)]
    parts.append(
        xp.asarray(
            [p[par.name] / xp.asarray(par.scale) for par in problem.parameters if par.free], dtype=float
        )
    )
    for per in law_params:
        for a in per:
            parts.append(xp.asarray(a, dtype=float).ravel())
    for X in states:
        parts.append((xp.asarray(X) / state_scale).ravel())
    return jnp.asarray(xp.concatenate(parts))


def boundary_of(problem: Problem, d: Decoded):
    """Times, states and controls at both ends of every phase (a `Boundary`)."""
    x_start = jnp.stack([X[0] for X in d.states])
    x_end = jnp.stack([X[-1] for X in d.states])
    return make_boundary(problem, d.t_start, d.t_start + d.durations, x_start, x_end, d.law_params, d.p)


def _state_point_bounds(problem: Problem, i: int, npts: int) -> tuple[np.ndarray, np.ndarray]:
    # Scaled bounds of phase i's state points: its `state_bounds` and, on the first point of the first
    # phase, the problem's `x0_bounds` (unbounded where neither is given).
    n = problem.num_states
    scale = np.asarray(problem.state_scale)
    lo, hi = np.full((npts, n), -np.inf), np.full((npts, n), np.inf)
    bounds = problem.phases[i].state_bounds
    if bounds is not None:
        lo[:] = np.asarray(bounds[0]) / scale
        hi[:] = np.asarray(bounds[1]) / scale
    if i == 0 and problem.x0_bounds is not None:
        lo[0] = np.maximum(lo[0], np.asarray(problem.x0_bounds[0]) / scale)
        hi[0] = np.minimum(hi[0], np.asarray(problem.x0_bounds[1]) / scale)
    return lo.ravel(), hi.ravel()


def decision_bounds(problem: Problem, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of z, in the layout's order.

    Durations and parameters are bounded by their own bounds (scaled), law parameters by the laws' bounds
    and, for a nodal law's values, by the phase's control bounds too; state points by the phase's state
    bounds and the first point of the first phase by the problem's x0 bounds.

    Returns:
        (lower, upper), each (layout.size,).
    """
    lower, upper = [], []
    for i in layout.free_durations:
        lo, hi = problem.phases[i].duration_bounds
        lower.append(lo / float(problem.time_scale))
        upper.append(hi / float(problem.time_scale))
    for par in problem.parameters:
        if par.free:
            lower.append(float(par.lower) / float(par.scale))
            upper.append(float(par.upper) / float(par.scale))
    for ph, s in zip(problem.phases, layout.segments, strict=True):
        for c, law in enumerate(ph.controls):
            lo, hi = law.param_bounds(s + 1)
            if ph.control_bounds is not None and law.nodal:
                lo = np.maximum(lo, ph.control_bounds[0][c])
                hi = np.minimum(hi, ph.control_bounds[1][c])
            lower.extend(np.asarray(lo, dtype=float))
            upper.extend(np.asarray(hi, dtype=float))
    for i, npts in enumerate(layout.points):
        lo, hi = _state_point_bounds(problem, i, npts)
        lower.extend(lo)
        upper.extend(hi)
    return np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)


def _problem_rows(problem: Problem, layout: Layout) -> tuple[int, int]:
    # The lengths of the problem's equality and inequality (shape evaluation of the user's functions).
    def rows(z):
        b = boundary_of(problem, decode(problem, layout, z))
        eq = jnp.zeros(0) if problem.equality is None else jnp.atleast_1d(problem.equality(b))
        ineq = jnp.zeros(0) if problem.inequality is None else jnp.atleast_1d(problem.inequality(b))
        return eq, ineq

    eq, ineq = jax.eval_shape(rows, jax.ShapeDtypeStruct((layout.size,), jnp.float64))
    return eq.shape[0], ineq.shape[0]


def grid(problem: Problem, method) -> Grid:
    """The index maps of a problem transcribed by a method.

    Arguments:
        problem: the optimal control problem.
        method: the transcription (`HermiteSimpson(...)`, `MultipleShooting(...)`).

    Returns:
        The Grid.

    Raises:
        ValueError: on a bad segment count.
    """
    P, n = len(problem.phases), problem.num_states
    segments = method.segments_per_phase(P)
    layout = layout_of(problem, segments, tuple(method.num_points(s) for s in segments))
    rps = method.rows_per_segment(n)
    defects, row = _pairs([s * rps for s in segments], 0)
    k_eq, k_ineq = _problem_rows(problem, layout)
    path = path_layout(problem, method, segments, row, k_ineq)
    if path is not None:
        row += path.num_eq
    (continuity, links, equalities), num_eq = _pairs([(P - 1) * n, len(control_links(problem)), k_eq], row)
    num_ineq = k_ineq + (0 if path is None else path.num_ineq)
    return Grid(
        layout, rps, tuple(defects), path, continuity, links, equalities, (0, k_ineq), num_eq, num_ineq
    )
