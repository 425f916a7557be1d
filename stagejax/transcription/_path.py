"""Path constraints on a transcription's mesh: where they are enforced, their rows, their multipliers.

A phase's path equalities and inequalities (`Phase.path_eq`, `Phase.path_ineq`, and the control bounds of
its parametric laws) are enforced at the transcription's path points (`AbstractTranscription.path_points`:
Hermite-Simpson's nodes and midpoints, the shooting nodes, and with `MultipleShooting(path_substeps=True)`
the integrator's steps inside each segment too). Each point's rows depend only on the state
points and law parameters that give the state and controls there, plus the global columns (durations,
parameters): they are local to the mesh, so they join the coloured sparse Jacobian without adding colours
of their own, and in the Gram structure they sit in the band beside the defect rows of their segment
(transcription/_colouring.py builds their patterns).

Row order: phase by phase, point by point in time order, the k rows of one point together. Path
equalities follow the defects in `eq` (before the continuity rows and the problem's equalities); path
inequalities follow the problem's inequalities in `ineq`.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..problem._path import has_path_eq, has_path_ineq, path_eq_values, path_rows, path_sizes
from ..problem._pointwise import pointwise
from ..problem._problem import at_points_by_group, structure_groups


@dataclasses.dataclass(frozen=True)
class PathPoints:
    """Where a phase's path constraints are enforced, and what each point depends on.

    Fields (one entry per point, in time order):
        taus: normalised phase times.
        state_points: indices of the phase's state points the state at the point depends on.
        segment: the segment whose Gram block the point's rows join.
        since: the normalised time from which the controls shape the state at the point (None: each
            point's own time): a point inside a shooting segment depends on the controls from the
            segment's start on.
    """

    taus: tuple[float, ...]
    state_points: tuple[tuple[int, ...], ...]
    segment: tuple[int, ...]
    since: tuple[float, ...] | None = None


@dataclasses.dataclass(frozen=True)
class PathLayout:
    """Sizes and places of the path rows in the NLP.

    Fields:
        sizes: per phase, (equality rows, inequality rows) at one point.
        points: per phase, the number of path points.
        eq_start: index in `eq` of the first path equality row.
        ineq_start: index in `ineq` of the first path inequality row.
    """

    sizes: tuple[tuple[int, int], ...]
    points: tuple[int, ...]
    eq_start: int
    ineq_start: int

    @property
    def num_eq(self) -> int:
        return sum(k * K for (k, _), K in zip(self.sizes, self.points, strict=True))

    @property
    def num_ineq(self) -> int:
        return sum(k * K for (_, k), K in zip(self.sizes, self.points, strict=True))


def path_layout(problem, method, segments, eq_start: int, ineq_start: int) -> PathLayout | None:
    """The PathLayout of a transcription, or None when no phase has path constraints."""
    if not any(has_path_eq(ph) or has_path_ineq(ph) for ph in problem.phases):
        return None
    points = tuple(len(method.path_points(s).taus) for s in segments)
    return PathLayout(path_sizes(problem), points, eq_start, ineq_start)


def _values(tp, z, which: str):
    # The phases with rows of this kind, grouped by the structure of their PathRows: one vmapped call per
    # group (problem/_path.py, PathRows), the rows in phase order.
    prob = tp.problem
    has = has_path_eq if which == "eq" else has_path_ineq
    phases = [i for i, ph in enumerate(prob.phases) if has(ph)]
    if not phases:
        return jnp.zeros(0)
    d = tp.decode(z)
    states = tp.method.path_states(prob, tp.groups, d)
    members = [path_rows(ph) if i in phases else None for i, ph in enumerate(prob.phases)]
    groups = structure_groups({i: members[i] for i in phases})

    def rows(member, t, x, u):
        return pointwise(member.eq if which == "eq" else member.ineq, t, x, u, d.p)

    points = [[s[k] for s in states] for k in range(3)]
    values = at_points_by_group(prob, groups, rows, *points, members=members)
    return jnp.concatenate([values[i].ravel() for i in phases])


def path_eq(tp, z):
    """The path equality residuals of every phase at every path point, flattened (see the module)."""
    return _values(tp, z, "eq")


def path_ineq(tp, z):
    """The path inequality residuals (<= 0) of every phase at every path point, flattened."""
    return _values(tp, z, "ineq")


class PathValues(dict):
    """Per phase name, a dict with "t" (K,), "eq" (K, k_eq) and "ineq" (K, k_ineq) at the path points."""


def split_path_rows(tp, eq_rows, ineq_rows, z) -> PathValues:
    """Per-phase, per-point arrays of path rows taken from full `eq` / `ineq` length vectors.

    Arguments:
        eq_rows: (num_eq,) values on the equality rows (residuals or multipliers).
        ineq_rows: (num_ineq,) values on the inequality rows.
        z: the decision vector (for the times of the path points).

    Returns:
        PathValues; phases without path rows are left out.
    """
    lay = tp.path
    out = PathValues()
    if lay is None:
        return out
    eq_rows, ineq_rows = np.asarray(eq_rows), np.asarray(ineq_rows)
    d = tp.decode(z)
    e, q = lay.eq_start, lay.ineq_start
    for i, ph in enumerate(tp.problem.phases):
        (k_eq, k_in), K = lay.sizes[i], lay.points[i]
        if k_eq == 0 and k_in == 0:
            continue
        taus = np.asarray(tp.method.path_points(tp.layout.segments[i]).taus)
        t = float(d.t_start[i]) + float(d.durations[i]) * taus
        out[ph.name] = {
            "t": t,
            "eq": eq_rows[e : e + K * k_eq].reshape(K, k_eq),
            "ineq": ineq_rows[q : q + K * k_in].reshape(K, k_in),
        }
        e += K * k_eq
        q += K * k_in
    return out


def _phase_values(tp, z):
    # Per phase: the path equality and inequality values at its path points and its link's value.
    prob = tp.problem
    d = tp.decode(z)
    states = tp.method.path_states(prob, tp.groups, d)
    out = []
    for i, ph in enumerate(prob.phases):
        t, x, u = states[i]
        vals = {}
        if ph.path_eq is not None:
            vals["path_eq"] = jax.vmap(lambda t, x, u, ph=ph: path_eq_values(ph, t, x, u, d.p))(t, x, u)
        if ph.path_ineq is not None:
            vals["path_ineq"] = jax.vmap(lambda t, x, u, ph=ph: ph.path_ineq(t, x, u, d.p))(t, x, u)
        if ph.link is not None:
            vals["link"] = ph.link(d.states[i - 1][-1], d.p)
        out.append(vals)
    return out


_phase_values_jit = eqx.filter_jit(_phase_values)


def check_finite_at(tp, z) -> None:
    """Check that every path constraint and link is finite at z (the guess), before a solve compiles.

    Raises:
        ValueError: naming the phase, the function and the first point where it is not finite.
    """
    prob = tp.problem
    if tp.path is None and all(ph.link is None for ph in prob.phases):
        return
    values = _phase_values_jit(tp, jnp.asarray(z))
    for i, (ph, vals) in enumerate(zip(prob.phases, values, strict=True)):
        for name, v in vals.items():
            v = np.asarray(v)
            bad = ~np.isfinite(v)
            if not bad.any():
                continue
            if name == "link":
                raise ValueError(
                    f"phase '{ph.name}': link(x_end, p) is not finite at the guess (components "
                    f"{np.flatnonzero(bad).tolist()}); check the guess and the link."
                )
            q = int(np.flatnonzero(bad.reshape(v.shape[0], -1).any(axis=1))[0])
            tau = tp.method.path_points(tp.layout.segments[i]).taus[q]
            raise ValueError(
                f"phase '{ph.name}': {name}(t, x, u, p) is not finite at the guess (path point {q}, "
                f"normalised time {tau:.4g}); check the guess and the constraint (e.g. a division by a "
                f"state that is zero there)."
            )
