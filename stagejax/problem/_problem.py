"""Multi-phase optimal control problems in Mayer form (paper Eqs. 1-6 and 19-24).

A `Problem` is a chain of `Phase`s that share one state vector and one set of control channels, plus
static parameters shared by all phases (VLM-1: k1, k2, kc). Its constraints and objective are functions of
a `Boundary`: the times, states and controls at the start and end of every phase and the parameters.
Continuity of time (by construction), of states and of controls between consecutive phases (Eq. 23) is
added by the transcription.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from .._cache import memoized
from ._laws import AbstractControlLaw, GravityTurn
from ._path import validate_path


class Parameter(eqx.Module):
    """A static parameter shared by all phases.

    Arguments:
        name: name used in the parameter dict passed to dynamics and constraints.
        value: initial guess (physical units), or the value when `free=False`.
        lower, upper: bounds when free.
        free: whether the parameter is a decision variable.
        scale: reference magnitude; the decision variable is value / scale.
    """

    name: str = eqx.field(static=True)
    value: float
    lower: float = -math.inf
    upper: float = math.inf
    free: bool = eqx.field(static=True, default=True)
    scale: float = 1.0


def _optional_bounds(bounds):
    # Static (hashable) tuples of floats: bounds are structure, read when the NLP is built.
    if bounds is None:
        return None
    lower, upper = bounds
    return (
        tuple(float(v) for v in np.ravel(np.asarray(lower, dtype=float))),
        tuple(float(v) for v in np.ravel(np.asarray(upper, dtype=float))),
    )


class Phase(eqx.Module):
    """One phase of the trajectory.

    Arguments:
        name: phase name (unique within the problem).
        dynamics: `f(t, x, u, p) -> dx/dt`, x the state (n,), u the controls (m,), p the parameter dict.
        controls: one control law per control channel.
        duration: the duration [s] if fixed, else its initial guess.
        duration_bounds: `(lower, upper)` to make the duration a decision variable; None keeps it fixed.
        path_eq: `g(t, x, u, p) -> (k,)` residuals that must vanish at every collocation point (Hermite-
            Simpson: nodes and midpoints) or shooting node of the phase (non-dimensional: not rescaled);
            None for none.
        path_ineq: `h(t, x, u, p) -> (k,)` residuals that must be <= 0 at those points (non-dimensional);
            None for none.
        state_bounds: `(lower, upper)`, each (n,) in physical units (+-inf where unbounded): bounds on
            every state point of the phase (plain bounds of the NLP's variables); None for none.
        control_bounds: `(lower, upper)`, each (m,): bounds on the controls, as bounds of the node values
            of `Free` laws and as path inequalities of the other laws; None for none.
        link: `link(x_end, p) -> (n,)`, this phase's initial state from the previous phase's final state
            (a mass drop at staging, a jettison); None for continuity. Not allowed on the first phase.
    """

    name: str = eqx.field(static=True)
    dynamics: Callable
    controls: tuple[AbstractControlLaw, ...]
    duration: Array = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float))
    duration_bounds: tuple[float, float] | None = eqx.field(static=True, default=None)
    path_eq: Callable | None = None
    path_ineq: Callable | None = None
    state_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = eqx.field(
        static=True, default=None, converter=_optional_bounds
    )
    control_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = eqx.field(
        static=True, default=None, converter=_optional_bounds
    )
    link: Callable | None = None

    @property
    def free_duration(self) -> bool:
        return self.duration_bounds is not None


class Boundary(eqx.Module):
    """Times, states and controls at the start and end of every phase, and the parameters.

    Fields: t_start, t_end (P,); x_start, x_end (P, n); u_start, u_end (P, m); p, a dict name -> value.
    """

    t_start: Array
    t_end: Array
    x_start: Array
    x_end: Array
    u_start: Array
    u_end: Array
    p: dict


def _output_shape(dynamics, x0, m: int, p: dict):
    # The shape of f(t, x, u, p) (a shape evaluation, kept in the cache: stagejax._cache.memoized).
    out = jax.eval_shape(dynamics, 0.0, x0, jnp.zeros(m), p)
    return getattr(out, "shape", repr(out))


class Problem(eqx.Module):
    """A multi-phase optimal control problem in Mayer form.

    Arguments:
        phases: the phases in flight order.
        state_names: names of the n states.
        control_names: names of the m control channels.
        x0: the initial state (physical units), the start of the forward-simulated guess.
        objective: `objective(b: Boundary) -> scalar` to minimise.
        equality: `equality(b) -> (k,)` residuals that must vanish (non-dimensional: they are not
            rescaled); None for none.
        inequality: `inequality(b) -> (k,)` residuals that must be <= 0 (non-dimensional); None for none.
        parameters: the static parameters.
        t0: start time of the first phase [s].
        state_scale: reference magnitude of each state (the NLP works in x / state_scale): n values, or
            one for all. None (the default) scales automatically: `state_scale` is 1 and the solve works
            in the states divided by their largest magnitude over the guess, never below 1
            (`stagejax.minimize_transcribed`). Give `state_scale=1` to turn the scaling off.
        automatic_scale: whether the solve rescales the states by the guess's magnitudes on top of a
            given `state_scale`. None (the default): exactly when `state_scale` is None.
        time_scale: reference time [s] for free durations.
        control_continuity: whether controls are continuous between phases (Eq. 23); a link between two
            parameter-free laws (e.g. two gravity turns) is implied by state continuity and is skipped.
        x0_bounds: `(lower, upper)`, each (n,) in physical units: the initial state as a constraint,
            bounds on the first state point of the first phase (lower = upper = x0 fixes a component,
            +-inf frees it); None leaves x0 a guess only (constrain it through `equality` instead).

    Raises:
        ValueError: on a structural mistake (duplicate or unknown names, a state-count mismatch, a
            control-count mismatch, a gravity turn with no angle to follow, a path constraint or link of
            the wrong shape, a bound with lower > upper).
    """

    phases: tuple[Phase, ...]
    state_names: tuple[str, ...] = eqx.field(static=True)
    control_names: tuple[str, ...] = eqx.field(static=True)
    x0: Array
    objective: Callable
    equality: Callable | None
    inequality: Callable | None
    parameters: tuple[Parameter, ...]
    t0: float
    state_scale: Array
    time_scale: Array
    control_continuity: bool = eqx.field(static=True)
    automatic_scale: bool = eqx.field(static=True)
    x0_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = eqx.field(static=True, default=None)

    def __init__(
        self,
        phases,
        state_names,
        control_names,
        x0,
        objective,
        equality=None,
        inequality=None,
        parameters=(),
        t0=0.0,
        state_scale=None,
        time_scale=1.0,
        control_continuity=True,
        x0_bounds=None,
        automatic_scale=None,
    ):
        self.phases = tuple(phases)
        self.state_names = tuple(state_names)
        self.control_names = tuple(control_names)
        self.x0 = jnp.asarray(x0, dtype=float)
        self.objective = objective
        self.equality = equality
        self.inequality = inequality
        self.parameters = tuple(parameters)
        self.t0 = t0
        n = len(self.state_names)
        self.automatic_scale = state_scale is None if automatic_scale is None else bool(automatic_scale)
        scale = jnp.ones(n) if state_scale is None else jnp.asarray(state_scale, dtype=float)
        self.state_scale = jnp.full(n, scale) if scale.ndim == 0 else scale
        self.time_scale = jnp.asarray(time_scale, dtype=float)
        self.control_continuity = control_continuity
        self.x0_bounds = _optional_bounds(x0_bounds)
        self._validate()

    def _validate(self):
        n, m = len(self.state_names), len(self.control_names)
        if not self.phases:
            raise ValueError("Problem needs at least one phase; got phases=().")
        names = [ph.name for ph in self.phases]
        if len(set(names)) != len(names):
            raise ValueError(f"phase names must be unique; got {names}.")
        pnames = [par.name for par in self.parameters]
        if len(set(pnames)) != len(pnames):
            raise ValueError(f"parameter names must be unique; got {pnames}.")
        if self.x0.shape != (n,):
            raise ValueError(
                f"x0 has shape {self.x0.shape} but the problem has {n} states {self.state_names}; "
                f"give one initial value per state."
            )
        if self.state_scale.shape != (n,) or not np.all(np.asarray(self.state_scale) > 0):
            raise ValueError(f"state_scale must be {n} positive values; got {self.state_scale}.")
        p = self.parameter_values()
        # Phases of one group share their dynamics' structure: one shape check serves them all.
        checked = {group[0] for group in _group_phases(self.phases)}
        for i, ph in enumerate(self.phases):
            if len(ph.controls) != m:
                raise ValueError(
                    f"phase '{ph.name}' has {len(ph.controls)} control laws but the problem has {m} "
                    f"control channels {self.control_names}; give one law per channel."
                )
            for law, cname in zip(ph.controls, self.control_names, strict=True):
                if isinstance(law, GravityTurn) and law.angle is None:
                    raise ValueError(
                        f"phase '{ph.name}', control '{cname}': GravityTurn has no velocity angle to "
                        f"follow; give GravityTurn(angle=fn) with fn(t, x, p) the flight-path angle."
                    )
            if not (float(ph.duration) > 0 and math.isfinite(float(ph.duration))):
                raise ValueError(f"phase '{ph.name}': duration must be positive; got {ph.duration}.")
            if ph.duration_bounds is not None:
                lo, hi = ph.duration_bounds
                if not (0 <= lo <= float(ph.duration) <= hi):
                    raise ValueError(
                        f"phase '{ph.name}': duration guess {ph.duration} must lie in duration_bounds "
                        f"{ph.duration_bounds} with lower >= 0."
                    )
            if i not in checked:
                continue
            shape = memoized("dynamics_shape", _output_shape, ph.dynamics, self.x0, m, p)
            if shape != (n,):
                raise ValueError(
                    f"phase '{ph.name}': dynamics returns shape {shape} but the "
                    f"problem has {n} states {self.state_names}; f(t, x, u, p) must return ({n},)."
                )
        validate_path(self)

    @property
    def num_states(self) -> int:
        return len(self.state_names)

    @property
    def num_controls(self) -> int:
        return len(self.control_names)

    def phase_index(self, name: str) -> int:
        """Index of the phase called `name`.

        Raises:
            ValueError: if there is no such phase.
        """
        for i, ph in enumerate(self.phases):
            if ph.name == name:
                return i
        raise ValueError(f"unknown phase '{name}'; the phases are {[ph.name for ph in self.phases]}.")

    def parameter(self, name: str) -> Parameter:
        """The parameter called `name`.

        Raises:
            ValueError: if there is no such parameter.
        """
        for par in self.parameters:
            if par.name == name:
                return par
        raise ValueError(
            f"unknown parameter '{name}'; the parameters are {[q.name for q in self.parameters]}."
        )

    def parameter_values(self) -> dict:
        """The parameter dict at the initial guess."""
        return {par.name: jnp.asarray(par.value, dtype=float) for par in self.parameters}

    def replace_phase(self, name: str, **changes) -> Problem:
        """A copy with fields of one phase replaced (e.g. its control laws)."""
        i = self.phase_index(name)
        ph = self.phases[i]
        new = Phase(
            name=ph.name,
            dynamics=changes.pop("dynamics", ph.dynamics),
            controls=tuple(changes.pop("controls", ph.controls)),
            duration=changes.pop("duration", ph.duration),
            duration_bounds=changes.pop("duration_bounds", ph.duration_bounds),
            path_eq=changes.pop("path_eq", ph.path_eq),
            path_ineq=changes.pop("path_ineq", ph.path_ineq),
            state_bounds=changes.pop("state_bounds", ph.state_bounds),
            control_bounds=changes.pop("control_bounds", ph.control_bounds),
            link=changes.pop("link", ph.link),
        )
        if changes:
            raise ValueError(f"unknown Phase fields {sorted(changes)}.")
        return self.replace(phases=self.phases[:i] + (new,) + self.phases[i + 1 :])

    def replace(self, **changes) -> Problem:
        """A copy with arguments of the constructor replaced by name (e.g. `automatic_scale=True`),
        validated as a new problem."""
        names = [field.name for field in dataclasses.fields(self)]  # the constructor's arguments
        unknown = sorted(set(changes) - set(names))
        if unknown:
            raise ValueError(f"unknown Problem fields {unknown}; the fields are {list(names)}.")
        return Problem(**{name: changes.get(name, getattr(self, name)) for name in names})


def phase_groups(problem: Problem) -> tuple[tuple[int, ...], ...]:
    """Phases whose dynamics share one pytree structure (same static data, same array shapes).

    The dynamics of a group are stacked and evaluated in one vmapped call, so the compiled program holds
    one copy of the dynamics per group instead of one per phase (VLM-1: one instead of seven).
    """
    return _group_phases(problem.phases)


def stack_members(members: list) -> tuple:
    """PyTrees of one structure (equal `structure_key`: the dynamics of a phase group, the laws of a
    control group) as (their array leaves stacked, the first one's static part); member j is
    `member_at(stacked, j)`."""
    arrays = jax.tree.map(lambda *a: jnp.stack(a), *[eqx.filter(m, eqx.is_array) for m in members])
    return arrays, eqx.filter(members[0], eqx.is_array, inverse=True)


def member_at(stacked: tuple, j):
    """Member j (an index, possibly traced) of members stacked by `stack_members`."""
    arrays, static = stacked
    return eqx.combine(jax.tree.map(lambda a: a[j], arrays), static)


def call_member(branches: list, group_of: np.ndarray, member_of: np.ndarray, i, *args):
    """`branches[group_of[i]](member_of[i], *args)` for a possibly traced index i: a switch over the
    groups, the member index traced (a single group needs no switch)."""
    j = jnp.asarray(member_of)[i]
    if len(branches) == 1:
        return branches[0](j, *args)
    return lax.switch(jnp.asarray(group_of)[i], branches, j, *args)


def at_points_by_group(problem: Problem, groups, fn, *points, members: list | None = None) -> list:
    """`fn(dynamics, *point)` at many points of every phase, one vmapped call per group of phases.

    Arguments:
        groups: `phase_groups(problem)`, or groups of some of the phases by `structure_groups` of `members`.
        fn: a function of one phase's dynamics (or member) and of one point's arrays (e.g. t, x, u).
        points: per argument of `fn` after the dynamics, a per-phase list of (k_i, ...) arrays.
        members: per phase, what `fn` takes in place of the phase's dynamics (default the dynamics);
            only the entries of phases in `groups` are read.

    Returns:
        Per phase, the outputs of `fn` at its k_i points (a PyTree with leading axis k_i); None for a
        phase in no group.
    """
    if members is None:
        members = [ph.dynamics for ph in problem.phases]
    out: list = [None] * len(problem.phases)
    for group in groups:
        values = map_members(fn, [members[i] for i in group], *[[arg[i] for i in group] for arg in points])
        for i, v in zip(group, values, strict=True):
            out[i] = v
    return out


def map_members(fn, members: list, *points) -> list:
    """`fn(member, *point)` at the points of every member of a group, in one call.

    An outer vmap runs over the members, whose array leaves are stacked (so each member's data enter as
    a batch, not gathered point by point), an inner one over each member's points; members with fewer
    points than the most are padded with repeats of their last point, and the padding is cut off.

    Arguments:
        fn: a function of one member and of one point's arrays.
        members: PyTrees of one structure (equal `structure_key`).
        points: per argument of `fn` after the member, a per-member list of (k_g, ...) arrays, k_g >= 1.

    Returns:
        Per member, the outputs of `fn` at its k_g points (a PyTree with leading axis k_g).
    """
    arrays, static = stack_members(members)
    sizes = [jnp.shape(a)[0] for a in points[0]]
    most = max(sizes)

    def padded(a):
        a = jnp.asarray(a)
        if a.shape[0] == most:
            return a
        return jnp.concatenate([a, jnp.repeat(a[-1:], most - a.shape[0], axis=0)])

    def one(member_arrays, *member_points):
        member = eqx.combine(member_arrays, static)
        return jax.vmap(lambda *point: fn(member, *point))(*member_points)

    values = jax.vmap(one)(arrays, *[jnp.stack([padded(a) for a in arg]) for arg in points])
    return [jax.tree.map(lambda v, g=g, k=k: v[g, :k], values) for g, k in enumerate(sizes)]


def _group_phases(phases) -> tuple[tuple[int, ...], ...]:
    return structure_groups({i: ph.dynamics for i, ph in enumerate(phases)})


def structure_groups(trees: dict) -> tuple[tuple[int, ...], ...]:
    """The keys of `trees` grouped by the `structure_key` of their values, in order of first appearance:
    the trees of a group can be stacked and served by one trace (`map_members`)."""
    groups: dict = {}
    for i, tree in trees.items():
        groups.setdefault(structure_key(tree), []).append(i)
    return tuple(tuple(g) for g in groups.values())


def structure_key(tree):
    """A hashable key equal for PyTrees that one trace can serve when their arrays are stacked: the
    same structure, the same array shapes and dtypes, and equal non-array leaves."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    key_leaves = []
    for leaf in leaves:
        if eqx.is_array(leaf):
            key_leaves.append(("array", jnp.shape(leaf), jnp.result_type(leaf)))
        else:
            key_leaves.append(("value", leaf if _hashable(leaf) else id(leaf)))
    return treedef, tuple(key_leaves)


def _hashable(x) -> bool:
    try:
        hash(x)
    except TypeError:
        return False
    return True


def control_links(problem: Problem) -> list[tuple[int, int]]:
    """(phase i, channel c) pairs whose control must be continuous from phase i to phase i + 1."""
    if not problem.control_continuity:
        return []
    links = []
    for i in range(len(problem.phases) - 1):
        for c in range(problem.num_controls):
            left, right = problem.phases[i].controls[c], problem.phases[i + 1].controls[c]
            if left.num_params(2) + right.num_params(2) > 0:
                links.append((i, c))
    return links


def fixed_point_guess(problem: Problem, law_params, end_controls) -> list[list[np.ndarray]]:
    """Law parameters of a guess changed so that controls are continuous across phases.

    Arguments:
        law_params: per phase, per channel, the parameter arrays (NumPy).
        end_controls: callable (law_params) -> (start controls (P, m), end controls (P, m)) from a
            forward simulation.

    Returns:
        new law parameters: for each link the right-hand law starts where the left one ends, or, when
        the right-hand law has no parameters (gravity turn), the left-hand law ends where it starts.
    """
    params = [[np.array(a, dtype=float) for a in per] for per in law_params]
    u_start, u_end = end_controls(params)
    for i, c in control_links(problem):
        left, right = problem.phases[i].controls[c], problem.phases[i + 1].controls[c]
        if right.num_params(2) > 0:
            params[i + 1][c] = right.with_start(params[i + 1][c], float(u_end[i, c]))
        else:
            params[i][c] = left.with_end(params[i][c], float(u_start[i + 1, c]))
    return params
