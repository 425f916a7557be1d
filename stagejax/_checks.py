"""Checks of a transcribed problem's guess before it is solved: bounds and finiteness.

A guess that is not finite cannot be restored; inside the solve that shows only as the status
`Status.nonfinite_guess`, after the solve has been compiled. Most such guesses can be seen before:
the forward simulation that builds the default guess overflows (the mass of a guessed full-thrust burn
reaches zero within the guessed duration) and writes NaN or inf into the states of a phase.
`check_guess` looks at the decision vector itself (NumPy, no compilation) and names the phase and the
group of unknowns; with `evaluate=True` it also evaluates the objective and the constraints at the guess
in one jitted call and names the phase whose defects, or the boundary rows, are not finite.

`check_data` looks for NaN in the problem's numbers (vehicle data, scales, guesses): a forward simulation
through NaN data does not fail fast, since the integrator rejects every step until its step limit.

`clipped_law_params` moves guessed control-law parameters into their bounds before the forward
simulation, so that the simulated states belong to the controls the solver starts from (the solver clips
its start to the bounds as well).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["check_data", "check_guess", "clipped_law_params", "nonfinite_parts"]


def clipped_law_params(problem, law_params, nodes) -> list[list[np.ndarray]]:
    """Control-law parameters of a guess clipped to the laws' bounds.

    Arguments:
        problem: the Problem whose phases hold the laws.
        law_params: per phase, per channel, the parameter arrays (NumPy).
        nodes: number of control nodes of each phase's mesh.

    Returns:
        The parameters, each within `law.param_bounds(nodes)` of its law.
    """
    out = []
    for ph, per, k in zip(problem.phases, law_params, nodes, strict=True):
        clipped = []
        for law, a in zip(ph.controls, per, strict=True):
            lo, hi = law.param_bounds(k)
            clipped.append(np.clip(np.asarray(a, dtype=float), lo, hi) if np.size(a) else np.asarray(a))
        out.append(clipped)
    return out


def check_data(problem) -> None:
    """Raise a ValueError naming the field when a number of the problem is NaN.

    Infinite values are allowed (they are how bounds say "none").

    Arguments:
        problem: the Problem (any PyTree).

    Raises:
        ValueError: when an array or float leaf holds NaN, with its path in the problem.
    """
    leaves, _ = jax.tree_util.tree_flatten_with_path(problem)
    bad = []
    for path, leaf in leaves:
        if isinstance(leaf, jax.core.Tracer) or not isinstance(leaf, float | np.ndarray | jax.Array):
            continue
        values = np.asarray(leaf)
        if np.issubdtype(values.dtype, np.floating) and np.any(np.isnan(values)):
            bad.append(f"problem{jax.tree_util.keystr(path)}")
    if bad:
        raise ValueError(f"the problem's data holds NaN at {', '.join(bad)}; give finite values there.")


def _groups(tp) -> list[tuple[str, slice]]:
    """(description, slice) of every group of unknowns in the decision vector of a TranscribedProblem."""
    lay, prob = tp.layout, tp.problem
    d0, dn = lay.durations
    groups = [
        (f"the duration of phase '{prob.phases[i].name}'", slice(d0 + j, d0 + j + 1))
        for j, i in enumerate(lay.free_durations)
    ]
    p0 = lay.parameters[0]
    groups += [
        (f"the parameter '{name}'", slice(p0 + j, p0 + j + 1)) for j, name in enumerate(lay.free_parameters)
    ]
    for i, per in enumerate(lay.laws):
        for c, (s, k) in enumerate(per):
            name = f"the law parameters of control '{prob.control_names[c]}' in phase '{prob.phases[i].name}'"
            groups.append((name, slice(s, s + k)))
    for i, (s, k) in enumerate(lay.states):
        groups.append((f"the states of phase '{prob.phases[i].name}'", slice(s, s + k)))
    return groups


def _state_detail(tp, i: int, values: np.ndarray) -> str:
    """Where the first non-finite state of phase i is: its point, normalised time and state names."""
    lay, prob = tp.layout, tp.problem
    X = values.reshape(lay.points[i], lay.n)
    bad = ~np.isfinite(X)
    point = int(np.argmax(np.any(bad, axis=1)))
    tau = float(tp.method.point_taus(lay.segments[i])[point])
    names = [prob.state_names[j] for j in np.flatnonzero(bad[point])]
    return (
        f" (from point {point} of {lay.points[i]}, tau = {tau:.3g} of the phase, in {', '.join(names)}; "
        f"{int(np.sum(np.any(bad, axis=1)))} points in all)"
    )


def _bad_entries(values: np.ndarray) -> str:
    kinds = [k for k, m in (("NaN", np.isnan(values)), ("inf", np.isinf(values))) if np.any(m)]
    return " and ".join(kinds)


@eqx.filter_jit
def _parts(tp, z):
    defects = tp.method.defects(tp.problem, tp.groups, tp.decode(z))
    return tp.objective(z), [jnp.ravel(D) for D in defects], tp.boundary_eq(z), tp.ineq(z)


def nonfinite_parts(tp, z) -> list[str]:
    """The parts of the transcribed NLP that are not finite at z (evaluated in one jitted call).

    Arguments:
        tp: the TranscribedProblem.
        z: the decision vector.

    Returns:
        Descriptions of the non-finite parts (the objective, the defects of a named phase, the boundary
        rows, the inequalities), empty when every value is finite.
    """
    objective, defects, boundary, ineq = jax.device_get(_parts(tp, jnp.asarray(z, dtype=float)))
    out = []
    if not np.isfinite(objective):
        out.append(f"the objective ({float(objective)})")
    for ph, D in zip(tp.problem.phases, defects, strict=True):
        if not np.all(np.isfinite(D)):
            count = int(np.sum(~np.isfinite(D)))
            out.append(f"the defects of phase '{ph.name}' ({count} of {D.size} rows {_bad_entries(D)})")
    if not np.all(np.isfinite(boundary)):
        out.append(f"the boundary rows (continuity, the problem's equalities: {_bad_entries(boundary)})")
    if not np.all(np.isfinite(ineq)):
        out.append(f"the problem's inequalities ({_bad_entries(ineq)})")
    return out


def check_guess(tp, z0, evaluate: bool = False) -> None:
    """Raise a ValueError that names the phase when a guess is not finite.

    Arguments:
        tp: the TranscribedProblem.
        z0: the guess (decision vector).
        evaluate: also evaluate the objective and the constraints at z0 (one jitted call: it compiles the
            NLP's functions once); otherwise only z0's own entries are checked (NumPy).

    Raises:
        ValueError: when z0 holds NaN or inf (naming the groups of unknowns and, for states, the first
            point), or, with `evaluate`, when the objective or some constraints are not finite at z0.
    """
    z0 = np.asarray(z0, dtype=float)
    if z0.shape != (tp.layout.size,):
        raise ValueError(
            f"the guess has shape {z0.shape}; the transcribed problem has {tp.layout.size} unknowns."
        )
    if not np.all(np.isfinite(z0)):
        found = []
        for name, where in _groups(tp):
            values = z0[where]
            if np.all(np.isfinite(values)):
                continue
            text = f"{name} ({_bad_entries(values)})"
            if name.startswith("the states of phase"):
                i = [s for s, _ in tp.layout.states].index(where.start)
                text += _state_detail(tp, i, values)
            found.append(text)
        raise ValueError(
            "the guess is not finite: " + "; ".join(found) + ". A forward-simulated guess overflows when the "
            "guessed controls and durations are impossible (e.g. a burn that empties the mass within the "
            "guessed duration): change the control laws' guesses or the phase durations, or pass guess=..."
        )
    if evaluate:
        bad = nonfinite_parts(tp, z0)
        if bad:
            raise ValueError(
                "the objective or the constraints are not finite at the guess: " + "; ".join(bad) + ". "
                "Check the problem data and the model there (overflow, division by zero, a square root or "
                "logarithm of a negative number)."
            )
