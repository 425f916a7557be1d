"""What every transcription shares: the decision-vector layout, the NLP functions, the sparse Jacobian.

Decision vector (non-dimensional), in this order:
    free phase durations / time_scale | free parameters / scale | control-law parameters (radians as
    given) per phase and channel | state points per phase, (points, n) / state_scale.

Equality constraints: per phase, per segment, the transcription's defects (scaled by state_scale);
then state continuity between phases, control continuity (Eq. 23), and the problem's equalities.
Inequalities: the problem's inequalities (<= 0).

Sparsity exploited. A segment's defect rows depend only on the state points of that segment, the free
control nodes at its two ends, the control-law parameters of its phase, the durations and the static
parameters. From this pattern (built by index bookkeeping, not by probing) the columns are coloured
greedily so that no two columns of one colour share a row; the defect Jacobian is then K forward-mode
products (K = number of colours, about 2n plus the few global columns, instead of all ~ P (N + 1) n
columns) and is scattered back into a dense array. Boundary rows (continuity, boundary conditions,
inequalities) depend only on the first and last state point of each phase and on those same global
columns: their Jacobian is forward mode over that short list of columns alone.
"""

from __future__ import annotations

import abc
import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._checks import clipped_law_params
from ..nlp._gram import GramStructure, gram_structure
from ..problem._laws import Free
from ..problem._problem import Boundary, Problem, control_links, fixed_point_guess, phase_groups
from ..problem._simulate import PhaseHistory, control_values, guess_parameters, make_boundary, simulate_phases
from ._path import (
    PathLayout,
    PathPoints,
    check_finite_at,
    path_eq,
    path_ineq,
    path_layout,
    path_row_patterns,
    split_path_rows,
)


class AbstractTranscription(eqx.Module):
    """A way to turn the dynamics of each phase into algebraic defects on a mesh."""

    segments: int | tuple[int, ...] = eqx.field(static=True)

    def segments_per_phase(self, num_phases: int) -> tuple[int, ...]:
        """Segment count of every phase.

        Raises:
            ValueError: if a count is not a positive integer or the tuple has the wrong length.
        """
        segs = (self.segments,) * num_phases if isinstance(self.segments, int) else tuple(self.segments)
        if len(segs) != num_phases:
            raise ValueError(
                f"segments has {len(segs)} entries but the problem has {num_phases} phases; give one "
                f"count per phase or a single integer."
            )
        for s in segs:
            if not isinstance(s, int | np.integer) or s < 1:
                raise ValueError(f"segments must be positive integers (>= 1); got {self.segments}.")
        return segs

    @abc.abstractmethod
    def num_points(self, segments: int) -> int:
        """Number of state points of a phase with this many segments."""

    @abc.abstractmethod
    def segment_points(self, segments: int, k: int) -> list[int]:
        """Indices of the state points that the defects of segment k depend on."""

    @abc.abstractmethod
    def rows_per_segment(self, n: int) -> int:
        """Number of defect rows of one segment."""

    @abc.abstractmethod
    def defects(self, problem: Problem, groups, d: Decoded) -> list[Array]:
        """Scaled defects of every phase, each of shape (segments, rows_per_segment)."""

    def point_taus(self, segments: int) -> np.ndarray:
        """Normalised times of the state points (nodes; collocation adds midpoints)."""
        return np.linspace(0.0, 1.0, self.num_points(segments))

    def path_points(self, segments: int) -> PathPoints:
        """Where path constraints are enforced: here every state point (a control node)."""
        K = self.num_points(segments)
        return PathPoints(
            tuple(float(t) for t in self.point_taus(segments)),
            tuple((j,) for j in range(K)),
            tuple(min(j, segments - 1) for j in range(K)),
        )

    def path_states(self, problem: Problem, groups, d: Decoded) -> list[tuple[Array, Array, Array]]:
        """Per phase, the times (K,), states (K, n) and controls (K, m) at the path points."""
        out = []
        for i in range(len(problem.phases)):
            taus = jnp.linspace(0.0, 1.0, d.states[i].shape[0])
            ts = d.t_start[i] + d.durations[i] * taus
            us = controls_at(problem, i, d.law_params[i], taus, ts, d.states[i], d.p)
            out.append((ts, d.states[i], us))
        return out


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each group of unknowns lives in the decision vector (all slices are (start, size))."""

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


class ColoredJacobian(eqx.Module):
    """Seeds and sparsity pattern of a column-coloured sparse Jacobian."""

    seeds: Array  # (K, n) one row per colour
    color_of_col: Array  # (n,) colour of each column
    pattern: Array  # (num_rows, n) bool: the structurally nonzero entries
    num_rows: int = eqx.field(static=True)

    @property
    def num_colors(self) -> int:
        return self.seeds.shape[0]

    def __call__(self, fun, z: Array) -> Array:
        """Dense Jacobian of `fun` at z from K forward-mode products.

        Entry (i, j) is row i of the product for column j's colour, kept where the pattern has a
        nonzero: a gather with a fixed index per column (vectorises, also under vmap, unlike a scatter of
        the nonzeros).
        """
        _, lin = jax.linearize(fun, z)
        compressed = jax.vmap(lin)(self.seeds)  # (K, num_rows)
        return jnp.where(self.pattern, jnp.take(compressed.T, self.color_of_col, axis=1), 0.0)


def color_pattern(row_cols: list[np.ndarray], n: int) -> ColoredJacobian:
    """Greedy column colouring (largest degree first) of a sparsity pattern given row by row."""
    col_rows: list[list[int]] = [[] for _ in range(n)]
    for r, cols in enumerate(row_cols):
        for c in cols:
            col_rows[c].append(r)
    color = -np.ones(n, dtype=int)
    row_colors: list[set[int]] = [set() for _ in row_cols]
    for j in sorted(range(n), key=lambda j: -len(col_rows[j])):
        forbidden = set().union(*(row_colors[r] for r in col_rows[j])) if col_rows[j] else set()
        c = 0
        while c in forbidden:
            c += 1
        color[j] = c
        for r in col_rows[j]:
            row_colors[r].add(c)
    k = int(color.max()) + 1 if n else 0
    seeds = np.zeros((k, n))
    seeds[color, np.arange(n)] = 1.0
    rows = np.concatenate([np.full(len(c), r) for r, c in enumerate(row_cols)] + [np.zeros(0, int)])
    cols = np.concatenate([np.asarray(c, dtype=int) for c in row_cols] + [np.zeros(0, int)])
    pattern = np.zeros((len(row_cols), n), bool)
    pattern[rows, cols] = True
    return ColoredJacobian(
        jnp.asarray(seeds),
        jnp.asarray(np.asarray(color, dtype=np.int32)),
        jnp.asarray(pattern),
        len(row_cols),
    )


def eval_dynamics(problem: Problem, groups, ts: list, xs: list, us: list, p: dict) -> list:
    """Dynamics at many points of every phase: per phase, times (k,), states (k, n), controls (k, m)."""
    out: list = [None] * len(problem.phases)
    for group in groups:
        dyns = [problem.phases[i].dynamics for i in group]
        arrays = [eqx.filter(dyn, eqx.is_array) for dyn in dyns]
        static = eqx.filter(dyns[0], eqx.is_array, inverse=True)
        stacked = jax.tree.map(lambda *a: jnp.stack(a), *arrays)
        sizes = [ts[i].shape[0] for i in group]
        which = jnp.asarray(np.repeat(np.arange(len(group)), sizes))

        def one(j, t, x, u, stacked=stacked, static=static):
            dyn = eqx.combine(jax.tree.map(lambda a: a[j], stacked), static)
            return dyn(t, x, u, p)

        F = jax.vmap(one)(
            which,
            jnp.concatenate([ts[i] for i in group]),
            jnp.concatenate([xs[i] for i in group]),
            jnp.concatenate([us[i] for i in group]),
        )
        for i, Fi in zip(group, jnp.split(F, np.cumsum(sizes)[:-1]), strict=True):
            out[i] = Fi
    return out


def controls_at(problem: Problem, i: int, law_params, taus, ts, xs, p) -> Array:
    """Controls (k, m) of phase i at normalised times taus, times ts and states xs."""
    return jax.vmap(lambda tau, t, x: control_values(problem, i, law_params, tau, t, x, p))(taus, ts, xs)


class Decoded(eqx.Module):
    """The decision vector in physical units."""

    durations: Array  # (P,)
    t_start: Array  # (P,)
    p: dict
    law_params: list  # per phase, per channel
    states: list  # per phase, (points, n)


class PhaseTrajectory(eqx.Module):
    """One phase on the transcription's mesh: times t (k,), states x (k, n), controls u (k, m)."""

    name: str = eqx.field(static=True)
    t: Array
    x: Array
    u: Array


class Trajectory(eqx.Module):
    """A trajectory in physical units: per-phase histories, durations, parameters and law parameters."""

    phases: tuple[PhaseTrajectory, ...]
    durations: Array
    p: dict
    law_params: list

    @property
    def phase_end_times(self) -> Array:
        return jnp.stack([ph.t[-1] for ph in self.phases])


class TranscribedProblem(eqx.Module):
    """A problem transcribed into an NLP: functions of the non-dimensional decision vector z.

    Build it with `transcribe(problem, transcription)`.
    """

    problem: Problem
    method: AbstractTranscription
    layout: Layout = eqx.field(static=True)
    lower: Array
    upper: Array
    eq_pattern: ColoredJacobian
    boundary_cols: Array
    num_eq: int = eqx.field(static=True)
    num_ineq: int = eqx.field(static=True)
    groups: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    structure: GramStructure | None = None
    path: PathLayout | None = eqx.field(static=True, default=None)
    ineq_pattern: ColoredJacobian | None = None

    # -- decoding ---------------------------------------------------------------------------------
    def decode(self, z: Array) -> Decoded:
        """The decision vector in physical units."""
        lay, prob = self.layout, self.problem
        fixed = jnp.asarray([ph.duration for ph in prob.phases], dtype=float)
        d0, dn = lay.durations
        durations = fixed.at[jnp.asarray(lay.free_durations, dtype=int)].set(
            z[d0 : d0 + dn] * prob.time_scale
        )
        t_start = prob.t0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum(durations)[:-1]])
        p0 = lay.parameters[0]
        p = {}
        j = 0
        for par in prob.parameters:
            if par.free:
                p[par.name] = z[p0 + j] * par.scale
                j += 1
            else:
                p[par.name] = jnp.asarray(par.value, dtype=float)
        law_params = [[z[s : s + k] for s, k in per] for per in lay.laws]
        states = [
            z[s : s + k].reshape(npts, lay.n) * prob.state_scale
            for (s, k), npts in zip(lay.states, lay.points, strict=True)
        ]
        return Decoded(durations, t_start, p, law_params, states)

    def boundary(self, d: Decoded) -> Boundary:
        """Times, states and controls at both ends of every phase."""
        x_start = jnp.stack([X[0] for X in d.states])
        x_end = jnp.stack([X[-1] for X in d.states])
        return make_boundary(
            self.problem, d.t_start, d.t_start + d.durations, x_start, x_end, d.law_params, d.p
        )

    # -- NLP functions ----------------------------------------------------------------------------
    def objective(self, z: Array) -> Array:
        """Objective of the problem at z."""
        return self.problem.objective(self.boundary(self.decode(z)))

    def defect_eq(self, z: Array) -> Array:
        """The transcription's defects of all phases and segments, flattened (scaled)."""
        d = self.decode(z)
        return jnp.concatenate([D.ravel() for D in self.method.defects(self.problem, self.groups, d)])

    def local_eq(self, z: Array) -> Array:
        """The rows local to the mesh: the defects, then the path equalities (scaled)."""
        if self.path is None or self.path.num_eq == 0:
            return self.defect_eq(z)
        return jnp.concatenate([self.defect_eq(z), path_eq(self, z)])

    def boundary_eq(self, z: Array) -> Array:
        """State continuity (or the phases' links) and control continuity between phases, and the
        problem's equalities (scaled)."""
        prob = self.problem
        b = self.boundary(self.decode(z))
        parts = [jnp.zeros(0)]
        if any(ph.link is not None for ph in prob.phases):
            entry = jnp.stack(
                [
                    b.x_end[i - 1] if ph.link is None else ph.link(b.x_end[i - 1], b.p)
                    for i, ph in enumerate(prob.phases[1:], start=1)
                ]
            )
            parts.append(((b.x_start[1:] - entry) / prob.state_scale).ravel())
        elif len(prob.phases) > 1:
            parts.append(((b.x_start[1:] - b.x_end[:-1]) / prob.state_scale).ravel())
        links = control_links(prob)
        if links:
            parts.append(jnp.stack([b.u_start[i + 1, c] - b.u_end[i, c] for i, c in links]))
        if prob.equality is not None:
            parts.append(jnp.atleast_1d(prob.equality(b)))
        return jnp.concatenate(parts)

    def eq(self, z: Array) -> Array:
        """All equality constraints: defects, path equalities, then continuity and the problem's
        equalities."""
        return jnp.concatenate([self.local_eq(z), self.boundary_eq(z)])

    def boundary_ineq(self, z: Array) -> Array:
        """The problem's inequalities (<= 0) at z."""
        b = self.boundary(self.decode(z))
        if self.problem.inequality is None:
            return jnp.zeros(0)
        return jnp.atleast_1d(self.problem.inequality(b))

    def path_ineq(self, z: Array) -> Array:
        """The path inequalities (<= 0) of every phase at every path point."""
        return path_ineq(self, z)

    def ineq(self, z: Array) -> Array:
        """All inequalities (<= 0): the problem's, then the path inequalities."""
        if self.path is None or self.path.num_ineq == 0:
            return self.boundary_ineq(z)
        return jnp.concatenate([self.boundary_ineq(z), self.path_ineq(z)])

    def _boundary_jacobian(self, fun, z: Array) -> Array:
        # Boundary rows depend only on the few columns in boundary_cols: forward mode over those alone.
        cols = self.boundary_cols
        small = jax.jacfwd(lambda zb: fun(z.at[cols].set(zb)))(z[cols])
        return jnp.zeros((small.shape[0], z.shape[0]), z.dtype).at[:, cols].set(small)

    def eq_jac(self, z: Array) -> Array:
        """Jacobian of `eq` (dense): coloured forward mode for the defects, then the boundary rows."""
        return jnp.concatenate(
            [self.eq_pattern(self.local_eq, z), self._boundary_jacobian(self.boundary_eq, z)]
        )

    def ineq_jac(self, z: Array) -> Array:
        """Jacobian of `ineq` (dense): the boundary rows, then the path rows by coloured forward mode."""
        if self.path is None or self.path.num_ineq == 0:
            return self._boundary_jacobian(self.boundary_ineq, z)
        return jnp.concatenate(
            [self._boundary_jacobian(self.boundary_ineq, z), self.ineq_pattern(self.path_ineq, z)]
        )

    @property
    def nlp(self):
        """The NLP container for a solver (objective, constraints, bounds, structured Jacobians)."""
        from ..nlp import NLP

        has_ineq = self.num_ineq > 0
        return NLP(
            objective=self.objective,
            eq=self.eq,
            ineq=self.ineq if has_ineq else None,
            lower=self.lower,
            upper=self.upper,
            eq_jac=self.eq_jac,
            ineq_jac=self.ineq_jac if has_ineq else None,
            structure=self.structure,
        )

    # -- conversions ------------------------------------------------------------------------------
    def encode(self, durations, p: dict, law_params, states) -> Array:
        """The decision vector of a trajectory given in physical units (inverse of `decode`).

        With concrete inputs it is computed in NumPy (no eager JAX on the path to a solve).
        """
        lay, prob = self.layout, self.problem
        traced = any(
            isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((durations, p, law_params, states))
        )
        xp = jnp if traced else np
        if not traced:
            durations, p, law_params, states = jax.tree.map(np.asarray, (durations, p, law_params, states))
        time_scale, state_scale = xp.asarray(prob.time_scale), xp.asarray(prob.state_scale)
        parts = [xp.asarray([durations[i] / time_scale for i in lay.free_durations], dtype=float)]
        parts.append(
            xp.asarray(
                [p[par.name] / xp.asarray(par.scale) for par in prob.parameters if par.free], dtype=float
            )
        )
        for per in law_params:
            for a in per:
                parts.append(xp.asarray(a, dtype=float).ravel())
        for X in states:
            parts.append((xp.asarray(X) / state_scale).ravel())
        return jnp.asarray(xp.concatenate(parts))

    def unpack(self, z: Array) -> Trajectory:
        """The trajectory (times, states, controls per phase) in physical units."""
        prob = self.problem
        d = self.decode(z)
        phases = []
        for i, ph in enumerate(prob.phases):
            taus = jnp.asarray(self.method.point_taus(self.layout.segments[i]))
            ts = d.t_start[i] + d.durations[i] * taus
            us = jax.vmap(lambda tau, t, x, i=i: control_values(prob, i, d.law_params[i], tau, t, x, d.p))(
                taus, ts, d.states[i]
            )
            phases.append(PhaseTrajectory(ph.name, ts, d.states[i], us))
        return Trajectory(tuple(phases), d.durations, d.p, d.law_params)

    def guess(self, passes: int = 6, start=None) -> Array:
        """Initial guess: a forward simulation of the control laws' guessed parameters (diffrax).

        The simulation is the re-simulation's program (`simulate_phases`: Dopri8, rtol 1e-9 and atol
        1e-11 on the scaled states here), compiled once. Before the final simulation, `passes`
        fixed-point passes make the guessed controls continuous across phases (e.g. the end of a linear
        pitch-over set to the gravity-turn angle that follows).

        Arguments:
            passes: fixed-point passes.
            start: (durations, law_params, p) to start from instead of the problem's guesses (the
                layout of `stagejax.problem._simulate.guess_parameters`; e.g. perturbed guesses).
        """
        prob, lay = self.problem, self.layout
        nodes = [s + 1 for s in lay.segments]
        durations, law_params, p = guess_parameters(prob, nodes) if start is None else start
        # Guessed law parameters are clipped to their bounds before the simulation (stagejax/_checks.py).
        law_params = clipped_law_params(prob, law_params, nodes)
        taus = tuple(np.asarray(self.method.point_taus(s)) for s in lay.segments)

        def run(params):
            hist, _ = simulate_phases(prob, durations, params, p, prob.x0, taus)
            return hist

        for _ in range(passes):
            hist = run(law_params)
            u_start = np.stack([np.asarray(h.u[0]) for h in hist])
            u_end = np.stack([np.asarray(h.u[-1]) for h in hist])
            law_params = fixed_point_guess(prob, law_params, lambda _, a=u_start, b=u_end: (a, b))
            law_params = clipped_law_params(prob, law_params, nodes)
        hist = run(law_params)
        z = self.encode(durations, p, law_params, [h.x for h in hist])
        check_finite_at(self, z)
        return z

    def guess_from(self, phases, p: dict | None = None, law_params=None) -> Array:
        """A guess from a trajectory in physical units, interpolated onto this mesh.

        Arguments:
            phases: per phase, samples `t` (k,), `x` (k, n) and optionally `u` (k, m) (mappings or
                objects), or a `Trajectory` (a previous solution, e.g. on a coarser mesh).
            p: parameter values; law_params: parameters of the laws that are not `Free`
                (`transcription/_guess.py` says what the defaults are).

        Returns:
            The decision vector, for `solve(problem, transcription, guess=z)`.

        Raises:
            ValueError: on a wrong number of phases or a sample of the wrong shape.
        """
        from ._guess import guess_from_samples

        return guess_from_samples(self, phases, p=p, law_params=law_params)

    def path_values(self, z: Array) -> dict:
        """Per phase with path constraints, {"t", "eq", "ineq"}: the path residuals at the path points.

        Arguments:
            z: the decision vector.

        Returns:
            A dict phase name -> {"t": (K,), "eq": (K, k_eq), "ineq": (K, k_ineq)} (NumPy).
        """
        eq, ineq = _eq_and_ineq(self, jnp.asarray(z))
        return split_path_rows(self, eq, ineq, z)

    def path_multipliers(self, result) -> dict:
        """Per phase with path constraints, the multipliers of its path rows at the path points.

        Arguments:
            result: the NLP solver's Solution (`OCPSolution.result`), whose `multipliers` are split.

        Returns:
            A dict phase name -> {"t": (K,), "eq": (K, k_eq), "ineq": (K, k_ineq)} (NumPy; inequality
            multipliers >= 0 at a KKT point, zero where inactive).
        """
        return split_path_rows(self, result.multipliers.eq, result.multipliers.ineq, result.x)

    def guess_history(self, z: Array) -> list[PhaseHistory]:
        """Phase histories of the trajectory at z (same as `unpack`, as PhaseHistory objects)."""
        traj = self.unpack(z)
        return [PhaseHistory(ph.name, ph.t, ph.x, ph.u) for ph in traj.phases]


# One compiled evaluation instead of op-by-op JAX (path_values is called on concrete z).
_eq_and_ineq = eqx.filter_jit(lambda tp, z: (tp.eq(z), tp.ineq(z)))


def free_span(num_values: int, segments: int, k: int) -> slice:
    """The values of a Free law (num_values on a uniform grid) that segment k of `segments` interpolates:
    its two nodes (segments + 1 values), or its nodes and midpoint (`Free(midpoints=True)`)."""
    per = (num_values - 1) // segments
    return slice(k * per, (k + 1) * per + 1)


def state_point_bounds(problem: Problem, i: int, npts: int) -> tuple[np.ndarray, np.ndarray]:
    """Scaled lower and upper bounds of phase i's npts state points: its `state_bounds` and, on the first
    point of the first phase, the problem's `x0_bounds` (unbounded where neither is given)."""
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


def transcribe(problem: Problem, transcription: AbstractTranscription) -> TranscribedProblem:
    """Transcribe a problem into an NLP with the given method.

    Arguments:
        problem: the optimal control problem.
        transcription: `HermiteSimpson(...)` or `MultipleShooting(...)`.

    Returns:
        The TranscribedProblem: NLP functions of z, bounds, the structured Jacobian, `unpack`, `guess`.

    Raises:
        ValueError: on a bad segment count.
    """
    P = len(problem.phases)
    n, m = problem.num_states, problem.num_controls
    segs = transcription.segments_per_phase(P)
    points = tuple(transcription.num_points(s) for s in segs)
    lower, upper = [], []

    free_durations = tuple(i for i, ph in enumerate(problem.phases) if ph.free_duration)
    for i in free_durations:
        lo, hi = problem.phases[i].duration_bounds
        lower.append(lo / float(problem.time_scale))
        upper.append(hi / float(problem.time_scale))
    offset = len(free_durations)
    durations_slice = (0, offset)

    free_params = tuple(par.name for par in problem.parameters if par.free)
    for par in problem.parameters:
        if par.free:
            lower.append(float(par.lower) / float(par.scale))
            upper.append(float(par.upper) / float(par.scale))
    params_slice = (offset, len(free_params))
    offset += len(free_params)

    laws = []
    for ph, s in zip(problem.phases, segs, strict=True):
        per = []
        for c, law in enumerate(ph.controls):
            k = law.num_params(s + 1)
            lo, hi = law.param_bounds(s + 1)
            if ph.control_bounds is not None and isinstance(law, Free):
                lo = np.maximum(lo, ph.control_bounds[0][c])
                hi = np.minimum(hi, ph.control_bounds[1][c])
            lower.extend(np.asarray(lo, dtype=float))
            upper.extend(np.asarray(hi, dtype=float))
            per.append((offset, k))
            offset += k
        laws.append(tuple(per))

    states = []
    for i, npts in enumerate(points):
        states.append((offset, npts * n))
        lo, hi = state_point_bounds(problem, i, npts)
        lower.extend(lo)
        upper.extend(hi)
        offset += npts * n

    layout = Layout(
        n,
        m,
        segs,
        points,
        free_durations,
        durations_slice,
        free_params,
        params_slice,
        tuple(laws),
        tuple(states),
        offset,
    )

    # Sparsity pattern, by index bookkeeping (see the module docstring).
    global_cols = list(range(params_slice[0] + params_slice[1]))
    phase_law_cols, free_nodes = [], []
    for i, ph in enumerate(problem.phases):
        cols, nodes = [], []
        for law, (s0, k) in zip(ph.controls, laws[i], strict=True):
            if isinstance(law, Free):
                nodes.append(np.arange(s0, s0 + k))
            else:
                cols.extend(range(s0, s0 + k))
        phase_law_cols.append(cols)
        free_nodes.append(nodes)

    def point_cols(i, j):
        s0 = states[i][0] + j * n
        return list(range(s0, s0 + n))

    rps = transcription.rows_per_segment(n)
    eq_rows: list[np.ndarray] = []
    for i, s in enumerate(segs):
        for k in range(s):
            cols = global_cols + phase_law_cols[i]
            for nodes in free_nodes[i]:
                cols += [int(c) for c in nodes[free_span(len(nodes), s, k)]]
            for j in transcription.segment_points(s, k):
                cols += point_cols(i, j)
            row = np.unique(np.asarray(cols, dtype=int))
            eq_rows.extend([row] * rps)
    num_defects = len(eq_rows)
    # Path rows (transcription/_path.py) follow the defects among the coloured rows.
    path = path_layout(problem, transcription, segs, num_defects, 0)
    path_ineq_rows, path_segment, ineq_segment = [], [], []
    if path is not None:
        base = [global_cols + phase_law_cols[i] for i in range(P)]
        path_eq_rows, path_segment, path_ineq_rows, ineq_segment = path_row_patterns(
            problem, transcription, segs, path, point_cols, base, free_nodes
        )
        eq_rows.extend(path_eq_rows)

    # The band of the Gram structure, in mesh order: each phase's defect rows, then the state continuity
    # rows of its junction with the next phase (boundary_eq's first P - 1 blocks of n rows, each reading one
    # state of the phase's last point and of the next phase's first point), which couple only neighbouring
    # segments. The other boundary rows (control links, the problem's equalities) form the border.
    # A path row joins the block of its segment (transcription/_path.py), after its defect rows: the
    # equalities, then the inequalities (entered as -(r + 1) for path inequality r, numbered in the
    # slack-augmented Jacobian once the inequality count is known, below).
    band_cols, band_index, band_sizes = [], [], []
    row = 0
    path_row = num_defects
    ineq_row = 0
    for i, s in enumerate(segs):
        k_path = 0 if path is None else path.sizes[i][0] * path.points[i]
        k_in = 0 if path is None else path.sizes[i][1] * path.points[i]
        if k_path or k_in:
            mine = path_segment[path_row - num_defects : path_row - num_defects + k_path]
            mine_in = ineq_segment[ineq_row : ineq_row + k_in]
            for k in range(s):
                extra = [path_row + r for r in range(k_path) if mine[r] == k]
                extra_in = [ineq_row + r for r in range(k_in) if mine_in[r] == k]
                band_cols += eq_rows[row + k * rps : row + (k + 1) * rps] + [eq_rows[r] for r in extra]
                band_cols += [path_ineq_rows[r] for r in extra_in]
                band_index += list(range(row + k * rps, row + (k + 1) * rps)) + extra
                band_index += [-(r + 1) for r in extra_in]
                band_sizes.append(rps + len(extra) + len(extra_in))
            path_row += k_path
            ineq_row += k_in
        else:
            band_cols += eq_rows[row : row + s * rps]
            band_index += list(range(row, row + s * rps))
            band_sizes += [rps] * s
        row += s * rps
        if i < P - 1:
            last, first = point_cols(i, points[i] - 1), point_cols(i + 1, 0)
            if problem.phases[i + 1].link is None:
                band_cols += [np.asarray(sorted((last[c], first[c])), dtype=int) for c in range(n)]
            else:
                # A link's row c reads every state of the previous phase's last point.
                band_cols += [np.unique(np.asarray(last + [first[c]], dtype=int)) for c in range(n)]
            start = len(eq_rows) + i * n
            band_index += list(range(start, start + n))
            band_sizes.append(n)

    bcols = list(global_cols)
    for i in range(P):
        bcols += phase_law_cols[i]
        for nodes in free_nodes[i]:
            bcols += [int(nodes[0]), int(nodes[-1])]
        bcols += point_cols(i, 0) + point_cols(i, points[i] - 1)
    brow = np.unique(np.asarray(bcols, dtype=int))

    draft = TranscribedProblem(
        problem,
        transcription,
        layout,
        jnp.asarray(np.asarray(lower, dtype=float)),
        jnp.asarray(np.asarray(upper, dtype=float)),
        color_pattern(eq_rows, offset),
        jnp.asarray(brow.astype(np.int32)),
        0,
        0,
        phase_groups(problem),
        path=path,
    )
    # The defect rows are counted above; only the boundary rows' count needs the (cheap) boundary trace.
    z = jax.ShapeDtypeStruct((offset,), jnp.float64)
    num_eq = len(eq_rows) + jax.eval_shape(draft.boundary_eq, z).shape[0]
    num_ineq = jax.eval_shape(draft.ineq, z).shape[0]
    banded_ineq = 0
    if path is not None:
        path = dataclasses.replace(path, ineq_start=jax.eval_shape(draft.boundary_ineq, z).shape[0])
        for j, r in enumerate(band_index):
            if r < 0:
                # Path inequality -r - 1: row num_eq + its index in `ineq`, and its own slack column.
                k = path.ineq_start - r - 1
                band_index[j] = num_eq + k
                band_cols[j] = np.append(band_cols[j], offset + k)
                banded_ineq += 1
    return TranscribedProblem(
        problem,
        transcription,
        layout,
        draft.lower,
        draft.upper,
        draft.eq_pattern,
        draft.boundary_cols,
        num_eq,
        num_ineq,
        draft.groups,
        # Defect, path equality and state continuity rows in mesh order are block tridiagonal once the
        # global columns are held out; the other boundary rows form the border (ESGRA's structured
        # factorisation).
        gram_structure(
            band_cols,
            band_sizes,
            num_eq,
            offset,
            np.asarray(global_cols + [c for cols in phase_law_cols for c in cols], dtype=int),
            brow,
            row_index=np.asarray(band_index, dtype=int),
            # With path inequalities in the band, the structure is of the slack-augmented Jacobian.
            num_ineq=num_ineq if banded_ineq else 0,
        ),
        path=path,
        ineq_pattern=None if path is None or path.num_ineq == 0 else color_pattern(path_ineq_rows, offset),
    )
