"""A problem transcribed into an NLP: the NLP functions of the decision vector, its Jacobians and guesses.

`transcribe` puts together the index maps (transcription/_grid.py: where each unknown and each row
lives), the Jacobian's sparsity and colouring and the Gram structure (transcription/_colouring.py), and
the transcription's defects (the method's `defects`).

Equality constraints: per phase, per segment, the transcription's defects (scaled by state_scale); the
path equalities; then state continuity between phases, control continuity (Eq. 23), and the problem's
equalities. Inequalities: the problem's inequalities, then the path inequalities (<= 0).
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .._cache import memoized
from .._checks import clipped_law_params
from ..nlp._gram import GramStructure
from ..problem._controls import controls_at_points
from ..problem._problem import Boundary, Problem, control_links, fixed_point_guess, phase_groups
from ..problem._simulate import MAX_STEPS, PhaseHistory, guess_parameters, simulate_phases
from ._base import AbstractTranscription
from ._colouring import ColoredJacobian, band_structure, color_pattern, row_patterns
from ._grid import Decoded, Grid, Layout, boundary_of, decision_bounds, decode, encode, grid
from ._path import PathLayout, check_finite_at, path_eq, path_ineq, split_path_rows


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
    # Per column of z, its position in boundary_cols, or -1 (put a vector over them into z by a gather).
    boundary_position: Array
    num_eq: int = eqx.field(static=True)
    num_ineq: int = eqx.field(static=True)
    groups: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    structure: GramStructure | None = None
    path: PathLayout | None = eqx.field(static=True, default=None)
    ineq_pattern: ColoredJacobian | None = None
    # Where each block of constraint rows lives (`layout`, `path` and the row counts are its fields too).
    grid: Grid | None = eqx.field(static=True, default=None)

    # -- decoding ---------------------------------------------------------------------------------
    def decode(self, z: Array) -> Decoded:
        """The decision vector in physical units."""
        return decode(self.problem, self.layout, z)

    def boundary(self, d: Decoded) -> Boundary:
        """Times, states and controls at both ends of every phase."""
        return boundary_of(self.problem, d)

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
        pos = self.boundary_position
        small = self._boundary_forward(fun, z)
        return jnp.where(pos >= 0, small[:, jnp.maximum(pos, 0)], 0.0)

    def _boundary_forward(self, fun, z: Array) -> Array:
        """(rows, len(boundary_cols)): the Jacobian of boundary rows on the only columns they read."""
        pos = self.boundary_position

        def at(zb):  # z with its boundary columns set to zb
            return jnp.where(pos >= 0, zb[jnp.maximum(pos, 0)], z)

        return jax.jacfwd(lambda zb: fun(at(zb)))(z[self.boundary_cols])

    def jacobian_entries(self, z: Array):
        """Entries of the Jacobian of (eq, ineq) at z, without the dense array: a function of index arrays
        (r, c) that broadcast (r < num_eq + num_ineq, rows of eq then of ineq; c < n) giving those entries.

        The coloured products and the boundary rows' forward mode are evaluated here, once; the function
        reads them. ESGRA gathers the blocks of its Gram structure this way (`NLP.jac_entries`).
        """
        position = self.boundary_position
        pieces = []  # (first row, number of rows, entries of its rows)

        def small(fun):
            s = self._boundary_forward(fun, z)

            def get(r, c):
                p = position[c]
                return jnp.where(p >= 0, s[r, jnp.maximum(p, 0)], 0.0)

            return s.shape[0], get

        def coloured(pattern, fun):
            compressed = pattern.compressed(fun, z)
            return pattern.num_rows, lambda r, c: pattern.entries(compressed, r, c)

        row = 0
        eq_parts = [coloured(self.eq_pattern, self.local_eq), small(self.boundary_eq)]
        ineq_parts = []
        if self.num_ineq:
            ineq_parts.append(small(self.boundary_ineq))
            if self.path is not None and self.path.num_ineq:
                ineq_parts.append(coloured(self.ineq_pattern, self.path_ineq))
        for rows, get in eq_parts + ineq_parts:
            if rows:
                pieces.append((row, rows, get))
            row += rows

        def entries(r, c):
            out = jnp.zeros(jnp.broadcast_shapes(jnp.shape(r), jnp.shape(c)), z.dtype)
            for first, rows, get in pieces:
                local = jnp.clip(r - first, 0, rows - 1)
                out = jnp.where((r >= first) & (r < first + rows), get(local, c), out)
            return out

        return entries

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
            jac_entries=self.jacobian_entries,
            sizes=(self.num_eq, self.num_ineq),
        )

    def automatic_state_scale(self, z0: Array) -> Array:
        """Each state's largest magnitude over the state points of the guess z0 (all phases), never
        below 1: the state scale that automatic scaling solves with (`Problem.automatic_scale`).

        Traceable (a sweep computes it inside its compiled batch) and not differentiated: the optimum
        does not depend on the scale it is computed in.
        """
        lay = self.layout
        z0 = jax.lax.stop_gradient(jnp.asarray(z0))
        states = jnp.concatenate([z0[s : s + k].reshape(-1, lay.n) for s, k in lay.states])
        magnitude = jnp.max(jnp.abs(states * self.problem.state_scale), axis=0)
        return jnp.maximum(jnp.where(jnp.isfinite(magnitude), magnitude, 1.0), 1.0)

    def with_state_scale(self, scale: Array) -> tuple[TranscribedProblem, Array, Array]:
        """This problem with another state scale, and the factors between the two.

        Arguments:
            scale: (n,) the new state scale.

        Returns:
            (tp, z_factors, eq_factors): the rescaled problem (its `Problem.state_scale` and its bounds),
            z_new = z * z_factors for every decision vector, and eq_new = eq * eq_factors for the
            equality rows (the defects and the state continuity or links, which are divided by the state
            scale; the other rows do not depend on it). Multipliers go the other way:
            eq multipliers = new ones * eq_factors, bound multipliers = new ones * z_factors.
        """
        n = self.layout.n
        per_state = self.problem.state_scale / scale

        def factors(size, blocks):
            # Ones, and the per-state factors over each block of state-ordered entries.
            out = jnp.ones(size, per_state.dtype)
            for start, k in blocks:
                out = out.at[start : start + k].set(jnp.tile(per_state, k // n))
            return out

        g = self.grid
        z_factors = factors(self.layout.size, self.layout.states)
        eq_factors = factors(self.num_eq, (*g.defects, g.continuity))
        tp = eqx.tree_at(
            lambda t: (t.problem.state_scale, t.lower, t.upper),
            self,
            (jnp.asarray(scale, per_state.dtype), self.lower * z_factors, self.upper * z_factors),
        )
        return tp, z_factors, eq_factors

    # -- conversions ------------------------------------------------------------------------------
    def encode(self, durations, p: dict, law_params, states) -> Array:
        """The decision vector of a trajectory given in physical units (inverse of `decode`).

        With concrete inputs it is computed in NumPy (no eager JAX on the path to a solve).
        """
        return encode(self.problem, self.layout, durations, p, law_params, states)

    def unpack(self, z: Array) -> Trajectory:
        """The trajectory (times, states, controls per phase) in physical units."""
        prob = self.problem
        d = self.decode(z)
        P = len(prob.phases)
        taus = [jnp.asarray(self.method.point_taus(self.layout.segments[i])) for i in range(P)]
        ts = [d.t_start[i] + d.durations[i] * taus[i] for i in range(P)]
        us = controls_at_points(prob, d.law_params, taus, ts, d.states, d.p)
        phases = [PhaseTrajectory(ph.name, ts[i], d.states[i], us[i]) for i, ph in enumerate(prob.phases)]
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
            return simulate_phases(prob, durations, params, p, prob.x0, taus)

        for _ in range(passes):
            hist, _ = run(law_params)
            u_start = np.stack([np.asarray(h.u[0]) for h in hist])
            u_end = np.stack([np.asarray(h.u[-1]) for h in hist])
            law_params = fixed_point_guess(prob, law_params, lambda _, a=u_start, b=u_end: (a, b))
            law_params = clipped_law_params(prob, law_params, nodes)
        hist, ok = run(law_params)
        failed = [ph.name for ph, good in zip(prob.phases, np.asarray(ok), strict=True) if not good]
        if failed:
            warnings.warn(
                f"the forward simulation of the guess did not integrate phase(s) {failed} (more than "
                f"{MAX_STEPS} steps, or dynamics that are not finite): from there on their guessed states "
                f"are not a simulation of the guessed controls.",
                RuntimeWarning,
                stacklevel=2,
            )
        z = self.encode(durations, p, law_params, [h.x for h in hist])
        check_finite_at(self, z)
        return z

    def perturbed_guess(self, rng, spread: float = 0.1, passes: int = 6) -> Array:
        """The forward-simulated guess from the problem's guessed values, each times a random factor.

        Every free phase duration, free static parameter and control-law parameter of the default guess
        is multiplied by its own factor, uniform in [1 - spread, 1 + spread] (durations and parameters
        then clipped to their bounds); the guess is then built from these values as `guess` builds it.
        For robustness studies (benchmarks/robustness.py).

        Arguments:
            rng: a `numpy.random.Generator`, or an integer seed for `numpy.random.default_rng`.
            spread: half-width of the factors' interval.
            passes: as `guess`.

        Returns:
            The decision vector.
        """
        rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
        prob, lay = self.problem, self.layout

        def factor(shape=()):
            return rng.uniform(1.0 - spread, 1.0 + spread, size=shape)

        durations, law_params, p = guess_parameters(prob, [s + 1 for s in lay.segments])
        durations = np.array(durations, dtype=float)
        for i in lay.free_durations:
            lo, hi = prob.phases[i].duration_bounds
            durations[i] = np.clip(durations[i] * factor(), lo, hi)
        p = dict(p)
        for par in prob.parameters:
            if par.free:
                p[par.name] = np.clip(float(p[par.name]) * factor(), par.lower, par.upper)
        law_params = [[np.asarray(a, dtype=float) * factor(np.shape(a)) for a in per] for per in law_params]
        return np.asarray(self.guess(passes, start=(durations, law_params, p)))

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
    structure = memoized("structure", _structure, problem, transcription)
    g, boundary_rows, eq_pattern, band, ineq_pattern = structure
    lower, upper = decision_bounds(problem, g.layout)
    return TranscribedProblem(
        problem,
        transcription,
        g.layout,
        jnp.asarray(lower),
        jnp.asarray(upper),
        eq_pattern,
        jnp.asarray(boundary_rows),
        jnp.asarray(_positions(boundary_rows, g.layout.size)),
        g.num_eq,
        g.num_ineq,
        phase_groups(problem),
        band,
        path=g.path,
        ineq_pattern=ineq_pattern,
        grid=g,
    )


def _positions(cols: np.ndarray, n: int) -> np.ndarray:
    """(n,) the position of each of 0..n-1 in `cols` (distinct), -1 where absent."""
    position = np.full(n, -1, dtype=np.int32)
    position[cols] = np.arange(len(cols), dtype=np.int32)
    return position


def _structure(problem: Problem, transcription: AbstractTranscription):
    # What `transcribe` derives from the problem's structure (index maps, sparsity, colourings): the same
    # for every run of one problem, so it is kept in the cache (`stagejax._cache.memoized`).
    g = grid(problem, transcription)
    rows = row_patterns(problem, transcription, g)
    has_path_ineq = g.path is not None and g.path.num_ineq > 0
    return (
        g,
        rows.boundary.astype(np.int32),
        color_pattern(rows.defects + rows.path_eq, g.layout.size),
        # Defect, path and state continuity rows in mesh order are block tridiagonal once the global
        # columns are held out; the other boundary rows form the border (ESGRA's structured
        # factorisation).
        band_structure(problem, g, rows),
        color_pattern(rows.path_ineq, g.layout.size) if has_path_ineq else None,
    )
