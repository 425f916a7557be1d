"""The control laws of every phase, evaluated together: one traced evaluation per group of alike laws.

A channel is one control of one phase, (phase i, control c). Channels whose laws have one structure as
`value` sees them (`AbstractControlLaw.for_value`: same class, same data, guesses and bounds aside) and
whose parameter arrays have one shape form a group. A group's laws and parameters are stacked, and its
values at the points of all its channels come from one vmapped call, so a compiled program holds one copy
of each kind of law instead of one per channel (VLM-1: three instead of fourteen).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._problem import Problem, call_member, map_members, member_at, stack_members, structure_key


def control_groups(problem: Problem, law_params) -> tuple[tuple[tuple[int, int], ...], ...]:
    """The channels (phase, control) of the problem, grouped by law structure and parameter shape.

    Arguments:
        law_params: per phase, per channel, the law parameter arrays (NumPy or traced).
    """
    groups: dict = {}
    for i, ph in enumerate(problem.phases):
        for c, law in enumerate(ph.controls):
            params = law_params[i][c]
            key = (structure_key(law.for_value()), jnp.shape(params), jnp.result_type(params))
            groups.setdefault(key, []).append((i, c))
    return tuple(tuple(g) for g in groups.values())


def _members(problem: Problem, law_params, group) -> list:
    """The group's (law as `value` sees it, parameters) pairs, one per channel."""
    return [(problem.phases[i].controls[c].for_value(), jnp.asarray(law_params[i][c])) for i, c in group]


# Jitted so that each kind of law is traced once: a transcription evaluates the laws at its nodes, its
# midpoints and the phase ends, in the constraints and in their Jacobian, and JAX re-uses the traced jaxpr
# (and its transformations) at every later call. XLA inlines the calls: the compiled program keeps its size.
@eqx.filter_jit
def _value(member, tau, t, x, p):
    law, params = member
    return law.value(params, tau, t, x, p)


def controls_at_points(problem: Problem, law_params, taus: list, ts: list, xs: list, p: dict) -> list[Array]:
    """Controls of every phase at many points.

    Arguments:
        law_params: per phase, per channel, the law parameter arrays.
        taus, ts, xs: per phase, the normalised times (k_i,), times (k_i,) and states (k_i, n) of its points.
        p: the parameter dict.

    Returns:
        Per phase, the controls (k_i, m) at its points.
    """
    values: dict = {}
    for group in control_groups(problem, law_params):
        members = _members(problem, law_params, group)
        points = [[arg[i] for i, _ in group] for arg in (taus, ts, xs)]
        out = map_members(lambda member, tau, t, x: _value(member, tau, t, x, p), members, *points)
        values.update(zip(group, out, strict=True))
    return [
        jnp.stack([values[(i, c)] for c in range(len(ph.controls))], axis=-1)
        if ph.controls
        else jnp.zeros((taus[i].shape[0], 0))
        for i, ph in enumerate(problem.phases)
    ]


def controls_of_phase(problem: Problem, law_params, p: dict):
    """A function (i, tau, t, x) -> controls (m,) of phase i, where the phase index i may be traced.

    For each control a switch over the law groups that control takes in some phase selects the group; the
    group's stacked laws give the value (every phase has the problem's m controls).
    """
    m = problem.num_controls
    groups = control_groups(problem, law_params)
    stacked = [stack_members(_members(problem, law_params, group)) for group in groups]
    branches = [lambda j, tau, t, x, s=s: _value(member_at(s, j), tau, t, x, p) for s in stacked]
    P = len(problem.phases)
    per_control = []
    for c in range(m):
        used = [g for g, group in enumerate(groups) if any(cc == c for _, cc in group)]
        group_of, member_of = np.zeros(P, int), np.zeros(P, int)
        for k, g in enumerate(used):
            for j, (i, cc) in enumerate(groups[g]):
                if cc == c:
                    group_of[i], member_of[i] = k, j
        per_control.append(([branches[g] for g in used], group_of, member_of))

    def controls(i, tau, t, x):
        if m == 0:
            return jnp.zeros(0)
        return jnp.stack([call_member(*control, i, tau, t, x) for control in per_control])

    return controls
