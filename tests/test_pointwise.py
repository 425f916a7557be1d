"""Tests of `point_value` (stagejax/problem/_pointwise.py): a point function differentiated through its own
Jacobian gives the derivatives of JAX's plain differentiation of the same function, in every mode.

The function is the VLM-1 ascent dynamics in the atmosphere, thrust on (drag, the US 1976 atmosphere and
J2 gravity all active), at states spread over the ascent envelope.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from stagejax.physics import AscentDynamics
from stagejax.problem._pointwise import MIN_OPERATIONS, _operations, point_value, pointwise
from stagejax.scenarios.vehicle_data import load_vehicle_data

DATA = load_vehicle_data()
DYN = AscentDynamics(
    earth=DATA.earth,
    vehicle=DATA.vehicle,
    attached=jnp.ones(3),
    burning=jnp.array([1.0, 0.0, 0.0]),
    aero_on=jnp.asarray(1.0),
)
P = {"k1": jnp.asarray(1.02), "k2": jnp.asarray(0.7), "kc": jnp.asarray(1.1)}


def _points(n=5, seed=0):
    rng = np.random.default_rng(seed)
    radius = float(DATA.earth.radius)
    mp = np.asarray(DATA.vehicle.mp_ref)
    x = np.column_stack(
        [
            radius + rng.uniform(1e3, 80e3, n),
            rng.uniform(-0.1, 0.1, n),
            rng.uniform(-0.2, 0.2, n),
            rng.uniform(100.0, 900.0, n),
            rng.uniform(300.0, 2500.0, n),
            rng.uniform(-100.0, 100.0, n),
            rng.uniform(0.05, 0.9, (n, 3)) * mp,
        ]
    )
    u = np.column_stack([rng.uniform(0.2, 1.3, n), rng.uniform(-0.3, 0.3, n)])
    t = rng.uniform(0.0, 60.0, n)
    return jnp.asarray(t), jnp.asarray(x), jnp.asarray(u)


def _plain(dyn, t, x, u, p):
    return jax.vmap(lambda t, x, u: dyn(t, x, u, p))(t, x, u)


def _ruled(dyn, t, x, u, p):
    return jax.vmap(lambda t, x, u: point_value(dyn, t, x, u, p))(t, x, u)


def _tangents(seed=1):
    rng = np.random.default_rng(seed)
    t, x, u = _points()
    dt = jnp.asarray(rng.normal(size=t.shape))
    dx = jnp.asarray(rng.normal(size=x.shape) * np.abs(np.asarray(x)) * 1e-3)
    du = jnp.asarray(rng.normal(size=u.shape) * 1e-2)
    dp = {k: jnp.asarray(rng.normal() * 1e-2) for k in P}
    return (t, x, u, P), (dt, dx, du, dp)


def _close(a, b, rtol=1e-12):
    a, b = np.asarray(a), np.asarray(b)
    scale = np.maximum(np.abs(b), np.max(np.abs(b)) * 1e-6)
    assert np.all(np.abs(a - b) <= rtol * scale), float(np.max(np.abs(a - b) / scale))


def test_value_and_forward_mode_match_plain_jvp():
    primals, tangents = _tangents()
    value, tangent = jax.jit(lambda *a: jax.jvp(lambda *b: _ruled(DYN, *b), a, tangents))(*primals)
    value0, tangent0 = jax.jit(lambda *a: jax.jvp(lambda *b: _plain(DYN, *b), a, tangents))(*primals)
    np.testing.assert_array_equal(np.asarray(value), np.asarray(value0))
    assert float(jnp.max(jnp.abs(tangent0))) > 0
    _close(tangent, tangent0)


def test_coloured_products_under_linearize_and_vmap_match():
    # What a coloured Jacobian does: linearise once, then push a batch of tangents (the colours' seeds).
    (t, x, u, p), _ = _tangents()
    flat = jnp.concatenate([x.ravel(), u.ravel()])
    seeds = jnp.asarray(np.random.default_rng(2).normal(size=(7, flat.shape[0])))

    def split(v):
        return v[: x.size].reshape(x.shape), v[x.size :].reshape(u.shape)

    def products(fun):
        _, lin = jax.linearize(lambda v: fun(DYN, t, *split(v), p), flat)
        return jax.vmap(lin)(seeds)

    _close(jax.jit(lambda: products(_ruled))(), jax.jit(lambda: products(_plain))())


def test_tangent_in_the_vehicle_numbers_matches():
    # The implicit adjoint and the sweep sensitivities differentiate in the dynamics' own arrays.
    (t, x, u, p), _ = _tangents()
    arrays, static = eqx.partition(DYN, eqx.is_inexact_array)
    t_arrays = jax.tree.map(lambda a: 1e-3 * a * jnp.cos(jnp.arange(a.size).reshape(a.shape)), arrays)

    def tangent(fun):
        return jax.jvp(lambda a: fun(eqx.combine(a, static), t, x, u, p), (arrays,), (t_arrays,))[1]

    _close(jax.jit(lambda: tangent(_ruled))(), jax.jit(lambda: tangent(_plain))())


def test_reverse_mode_and_hessian_vector_products_match():
    (t, x, u, p), (_, dx, _, _) = _tangents()
    weights = jnp.asarray(np.random.default_rng(3).normal(size=x.shape))

    def scalar(fun, x, arrays):
        dyn = eqx.combine(arrays, eqx.filter(DYN, eqx.is_inexact_array, inverse=True))
        return jnp.sum(weights * fun(dyn, t, x, u, p) / jnp.abs(x))

    arrays = eqx.filter(DYN, eqx.is_inexact_array)
    grads = [
        jax.jit(jax.grad(lambda x, a, f=f: scalar(f, x, a), argnums=(0, 1)))(x, arrays)
        for f in (_ruled, _plain)
    ]
    for ruled, plain in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1]), strict=True):
        _close(ruled, plain)
    # Forward over reverse, as the implicit adjoint forms the Hessian of the Lagrangian.
    hvps = [
        jax.jit(lambda x, f=f: jax.jvp(jax.grad(lambda y: scalar(f, y, arrays)), (x,), (dx,))[1])(x)
        for f in (_ruled, _plain)
    ]
    _close(hvps[0], hvps[1], rtol=1e-10)


def _calls_rule(fun, *args) -> bool:
    """Whether the program of `fun(*args)` goes through a custom derivative rule."""
    return any("custom_jvp" in e.primitive.name for e in jax.make_jaxpr(fun)(*args).jaxpr.eqns)


def test_pointwise_uses_the_rule_only_for_large_functions():
    (t, x, u, p), _ = _tangents()
    # The ascent dynamics hide most of their operations in nested programs (jit): the count sees them.
    outer = jax.make_jaxpr(lambda *a: DYN(*a))(t[0], x[0], u[0], p).jaxpr
    assert len(outer.eqns) < MIN_OPERATIONS <= _operations(outer)
    assert _calls_rule(lambda *a: pointwise(DYN, *a), t[0], x[0], u[0], p)

    def small(t, x, u, p):
        return jnp.atleast_1d(jnp.dot(u, u) - 1.0)

    assert not _calls_rule(lambda *a: pointwise(small, *a), t[0], x[0], u[0], p)
    # Either way the value and the derivative are those of the function.
    tangent = jax.jvp(lambda v: pointwise(DYN, t[0], v, u[0], p), (x[0],), (x[0] * 1e-3,))[1]
    _close(tangent, jax.jvp(lambda v: DYN(t[0], v, u[0], p), (x[0],), (x[0] * 1e-3,))[1])


def test_a_closure_over_traced_values_is_evaluated_plainly():
    # A Python closure hides its traced values from the PyTree the rule differentiates; differentiating in
    # them must still work (the closure is evaluated without the rule).
    (t, x, u, p), _ = _tangents()

    def payload(scale, rule):
        def f(t, x, u, p):
            return DYN(t, x * scale, u, p)

        return jnp.sum((pointwise(f, t[0], x[0], u[0], p) if rule else f(t[0], x[0], u[0], p)) / x[0])

    grads = [jax.jit(jax.grad(lambda s, r=r: payload(s, r)))(1.0001) for r in (True, False)]
    assert np.isfinite(float(grads[1])) and float(grads[1]) != 0.0
    _close(grads[0], grads[1])
