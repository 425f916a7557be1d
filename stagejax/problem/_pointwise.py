"""A function of one point of a trajectory, differentiated through its own small Jacobian.

The dynamics and the path functions of a phase are evaluated at every point of a mesh, f(t, x, u, p) with
one time, one state (n,), one control (m,) and the static parameters: a few inputs per point. A Jacobian
of the transcribed constraints by coloured forward mode pushes K tangents (one per colour of the
Jacobian's columns, K = 27 for VLM-1 by Hermite-Simpson) through every evaluation of f. `point_value`
instead computes, at each point, the Jacobian of f in its own 1 + n + m + |p| inputs (forward mode, one
tangent per input) and applies it to whatever tangents arrive: a small matrix product per point. The
chain rule through the rest of the constraints (decoding, control laws, the transcription's formulas) is
left to JAX. The values are those of plain forward mode to round-off.

The rule costs a few operations of its own per evaluation (the unit tangents, the product), so it is
used only where f is large enough for the saving to pay for them: `pointwise` applies it when f's program
holds at least `MIN_OPERATIONS` operations (counted once per structure, in its jaxpr, nested programs
included) and evaluates f plainly otherwise. The VLM-1 and the Shuttle dynamics are above the threshold;
Delta III's (a few dozen operations: there the rule makes the coloured products slower) and small path
functions are below it (benchmarks/results/2026-12-25-point-jacobians.md).

Derivatives in the numbers of f itself (the array leaves of a dynamics module, e.g. a vehicle's thrust,
as the implicit adjoint and the sensitivities of a sweep take them) are forward mode of f in those leaves,
taken only where they carry a tangent. Reverse mode and higher orders work: the rule's tangent is linear
(a matrix product, transposable), and its Jacobian is an ordinary JAX function of the point.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.extend as jex
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

__all__ = ["MIN_OPERATIONS", "point_value", "pointwise"]

MIN_OPERATIONS = 64
"""The smallest program (operations in its jaxpr) that `pointwise` differentiates through `point_value`."""

_SIZES: dict = {}


def _is_none(a) -> bool:
    return a is None


def _zeros_where_none(primals, tangents):
    """The tangents with None (a symbolic zero) replaced by zeros; None where the primal is None."""

    def fill(a, ta):
        if a is None:
            return None
        return jnp.zeros_like(a) if ta is None else ta

    return jax.tree.map(fill, primals, tangents, is_leaf=_is_none)


@eqx.filter_custom_jvp
def point_value(f, *args):
    """`f(*args)` at one point (an array), with the derivative rule of the module docstring.

    Arguments:
        f: a callable PyTree (an `eqx.Module` with `__call__`, a bound method of one, or a function).
        args: the point's inputs, e.g. (t, x, u, p): their inexact array leaves are the Jacobian's
            columns.
    """
    return f(*args)


@point_value.def_jvp
def _point_value_jvp(primals, tangents):
    f, *args = primals
    t_f, *t_args = tangents
    arrays, static = eqx.partition(tuple(args), eqx.is_inexact_array)
    flat, unravel = ravel_pytree(arrays)

    def at(v):
        return f(*eqx.combine(unravel(v), static))

    # The value and the Jacobian (outputs..., inputs) in one vmapped forward pass over the unit tangents.
    basis = jnp.eye(flat.shape[0], dtype=flat.dtype)
    value, jac = jax.vmap(lambda e: jax.jvp(at, (flat,), (e,)), out_axes=(None, -1))(basis)
    t_arrays = _zeros_where_none(arrays, eqx.filter(tuple(t_args), eqx.is_inexact_array))
    tangent = jac @ ravel_pytree(t_arrays)[0]
    if t_f is not None and any(leaf is not None for leaf in jax.tree.leaves(t_f, is_leaf=_is_none)):
        f_arrays, f_static = eqx.partition(f, eqx.is_inexact_array)
        t_numbers = _zeros_where_none(f_arrays, eqx.filter(t_f, eqx.is_inexact_array))
        _, in_numbers = jax.jvp(lambda a: eqx.combine(a, f_static)(*args), (f_arrays,), (t_numbers,))
        tangent = tangent + in_numbers
    return value, tangent


def _operations(jaxpr) -> int:
    """Operations of a jaxpr, counting those of nested programs (jit, cond, loops) instead of the call."""
    total = 0
    for eqn in jaxpr.eqns:
        inner = []
        for value in eqn.params.values():
            for item in value if isinstance(value, (tuple, list)) else (value,):
                if isinstance(item, jex.core.ClosedJaxpr):
                    inner.append(item.jaxpr)
                elif isinstance(item, jex.core.Jaxpr):
                    inner.append(item)
        total += sum(_operations(j) for j in inner) if inner else 1
    return total


def _size(f, args) -> int | None:
    """Operations of `f(*args)`, traced once per structure (the PyTree and the shapes of its arrays); None
    where f closes over traced values (they are not among its leaves, so the rule could not carry their
    tangents)."""
    arrays, static = eqx.partition((f, args), eqx.is_array)
    specs = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), arrays)
    leaves, treedef = jax.tree.flatten(specs)
    static_leaves, static_treedef = jax.tree.flatten(static)
    try:
        key = (treedef, tuple(leaves), static_treedef, tuple(static_leaves))
        return _SIZES[key]
    except TypeError:  # a static part that cannot be hashed: count without remembering
        key = None
    except KeyError:
        pass

    def call(arrays):
        g, a = eqx.combine(arrays, static)
        return g(*a)

    closed = jax.make_jaxpr(call)(specs)
    if any(isinstance(c, jax.core.Tracer) for c in closed.consts):
        return None  # not remembered: a later call of the same function may close over concrete values
    size = _operations(closed.jaxpr)
    if key is not None:
        _SIZES[key] = size
    return size


def pointwise(f, *args):
    """`f(*args)` at one point: through `point_value` where f is large (`MIN_OPERATIONS`), else plainly.

    A function that closes over traced values (a Python closure inside a jitted or differentiated
    function) is evaluated plainly: those values are not among its PyTree leaves, so the rule could not
    carry their tangents. An `eqx.Module` that holds them as fields goes through the rule.
    """
    size = _size(f, args)
    if size is not None and size >= MIN_OPERATIONS:
        return point_value(f, *args)
    return f(*args)
