"""Path constraints, bounds and phase links of a problem: their checks and their per-point functions.

A phase may carry path equalities g(t, x, u, p) = 0 and inequalities h(t, x, u, p) <= 0 (enforced by the
transcription at its collocation points or shooting nodes), bounds on its states and controls, and a link
x_start = link(x_end of the previous phase, p). Bounds on the controls of a `Free` law are bounds of its
node values; on any other law they become path inequalities (`lower - u <= 0`, `u - upper <= 0` on the
channels with a finite bound), appended after the phase's own `path_ineq` rows.

The checks here run when the Problem is built, by shape evaluation only (nothing is compiled): they name
the phase and the function at fault.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array


def bounded_channels(phase) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Channels of a phase whose control bound becomes a path inequality: (finite lower, finite upper).

    Only channels of laws that are not nodal are listed (a nodal law's values, `Free`'s, are bounded
    directly).
    """
    if phase.control_bounds is None:
        return (), ()
    lo, hi = phase.control_bounds
    parametric = [c for c, law in enumerate(phase.controls) if not law.nodal]
    return (
        tuple(c for c in parametric if math.isfinite(lo[c])),
        tuple(c for c in parametric if math.isfinite(hi[c])),
    )


def has_path_eq(phase) -> bool:
    """Whether the phase has path equality rows."""
    return phase.path_eq is not None


def has_path_ineq(phase) -> bool:
    """Whether the phase has path inequality rows (its own, or from control bounds)."""
    lo, hi = bounded_channels(phase)
    return phase.path_ineq is not None or bool(lo) or bool(hi)


class PathRows(eqx.Module):
    """What the path rows of a phase at one point need of the phase: its path functions and the bounds of
    the channels whose control bounds are path inequalities (`bounded_channels`).

    Phases whose PathRows have one structure (`structure_key`: e.g. the same kind of limit on several
    phases of an ascent) are evaluated together, their arrays stacked, by one vmapped call
    (transcription/_path.py): a compiled program then holds one copy of each kind of path function instead
    of one per phase.

    Fields:
        path_eq, path_ineq: the phase's path functions (t, x, u, p) -> rows, or None.
        lower, upper: the finite control bounds of the channels `lower_channels` and `upper_channels`.
    """

    path_eq: Callable | None
    path_ineq: Callable | None
    lower: Array
    upper: Array
    lower_channels: tuple[int, ...] = eqx.field(static=True)
    upper_channels: tuple[int, ...] = eqx.field(static=True)

    def eq(self, t, x, u, p):
        """The path equality residuals (k,) at one point."""
        return jnp.atleast_1d(self.path_eq(t, x, u, p))

    def ineq(self, t, x, u, p):
        """The path inequality residuals (k,) at one point: the phase's `path_ineq`, then control bounds."""
        parts = []
        if self.path_ineq is not None:
            parts.append(jnp.atleast_1d(self.path_ineq(t, x, u, p)))
        if self.lower_channels:
            parts.append(self.lower - jnp.stack([u[c] for c in self.lower_channels]))
        if self.upper_channels:
            parts.append(jnp.stack([u[c] for c in self.upper_channels]) - self.upper)
        return jnp.concatenate(parts)


def path_rows(phase) -> PathRows:
    """The `PathRows` of a phase."""
    lo_c, hi_c = bounded_channels(phase)
    lo, hi = phase.control_bounds if phase.control_bounds is not None else ((), ())
    return PathRows(
        phase.path_eq,
        phase.path_ineq,
        jnp.asarray([lo[c] for c in lo_c], dtype=float),
        jnp.asarray([hi[c] for c in hi_c], dtype=float),
        lo_c,
        hi_c,
    )


def path_eq_values(phase, t, x, u, p):
    """The path equality residuals (k,) of a phase at one point."""
    return path_rows(phase).eq(t, x, u, p)


def path_ineq_values(phase, t, x, u, p):
    """The path inequality residuals (k,) of a phase at one point: its `path_ineq`, then control bounds."""
    return path_rows(phase).ineq(t, x, u, p)


def path_sizes(problem) -> tuple[tuple[int, int], ...]:
    """Per phase, the number of path equality and inequality rows at one point (shape evaluation)."""
    m = problem.num_controls
    args = (problem.t0, problem.x0, jnp.zeros(m), problem.parameter_values())
    out = []
    for ph in problem.phases:
        k_eq = k_in = 0
        if has_path_eq(ph):
            k_eq = jax.eval_shape(lambda t, x, u, p, ph=ph: path_eq_values(ph, t, x, u, p), *args).shape[0]
        if has_path_ineq(ph):
            k_in = jax.eval_shape(lambda t, x, u, p, ph=ph: path_ineq_values(ph, t, x, u, p), *args).shape[0]
        out.append((k_eq, k_in))
    return tuple(out)


def _check_bounds(where: str, what: str, bounds, size: int, names) -> None:
    if bounds is None:
        return
    lo, hi = bounds
    if len(lo) != size or len(hi) != size:
        raise ValueError(
            f"{where}: {what} needs (lower, upper) with {size} values each, one per {names}; got "
            f"{len(lo)} and {len(hi)} values."
        )
    bad = [i for i in range(size) if lo[i] > hi[i] or math.isnan(lo[i]) or math.isnan(hi[i])]
    if bad:
        i = bad[0]
        raise ValueError(
            f"{where}: {what} has lower > upper (or NaN) for '{names[i]}': lower {lo[i]}, upper {hi[i]}."
        )


def validate_path(problem) -> None:
    """Check the path constraints, bounds and links of every phase and the initial-state bounds.

    Raises:
        ValueError: naming the phase and the function: a path constraint that does not return a vector,
            a link that does not return (n,), a link on the first phase, a bound of the wrong length or
            with lower > upper, an x0 outside `x0_bounds`.
    """
    n, m = problem.num_states, problem.num_controls
    p = problem.parameter_values()
    t, x, u = problem.t0, problem.x0, jnp.zeros(m)
    for i, ph in enumerate(problem.phases):
        where = f"phase '{ph.name}'"
        _check_bounds(where, "state_bounds", ph.state_bounds, n, problem.state_names)
        _check_bounds(where, "control_bounds", ph.control_bounds, m, problem.control_names)
        for name in ("path_eq", "path_ineq"):
            fn = getattr(ph, name)
            if fn is None:
                continue
            try:
                out = jax.eval_shape(fn, t, x, u, p)
            except Exception as err:
                raise ValueError(f"{where}: {name}(t, x, u, p) cannot be evaluated: {err}") from err
            shape = getattr(out, "shape", None)
            if shape is None or len(shape) > 1:
                raise ValueError(
                    f"{where}: {name}(t, x, u, p) must return a vector (k,) of residuals; got shape "
                    f"{getattr(out, 'shape', out)}."
                )
        if ph.link is not None:
            if i == 0:
                raise ValueError(
                    f"{where}: a link maps the previous phase's final state to this phase's initial state, "
                    f"and the first phase has no previous phase; constrain the initial state with "
                    f"x0_bounds or equality instead."
                )
            try:
                out = jax.eval_shape(ph.link, x, p)
            except Exception as err:
                raise ValueError(f"{where}: link(x_end, p) cannot be evaluated: {err}") from err
            if getattr(out, "shape", None) != (n,):
                raise ValueError(
                    f"{where}: link(x_end, p) returns shape {getattr(out, 'shape', out)} but the problem "
                    f"has {n} states {problem.state_names}; it must return ({n},)."
                )
    if problem.x0_bounds is not None:
        _check_bounds("Problem", "x0_bounds", problem.x0_bounds, n, problem.state_names)
        lo, hi = (np.asarray(b) for b in problem.x0_bounds)
        x0 = np.asarray(problem.x0)
        outside = np.flatnonzero((x0 < lo) | (x0 > hi))
        if outside.size:
            j = int(outside[0])
            raise ValueError(
                f"Problem: x0 '{problem.state_names[j]}' = {x0[j]} lies outside x0_bounds "
                f"[{lo[j]}, {hi[j]}]; the guess starts at x0, so x0 must satisfy its bounds."
            )
