"""Sensitivities of the optimal payload to technology levels, from the optimum's multipliers.

Envelope theorem: for J*(theta) = min_z f(z; theta) s.t. c(z; theta) = 0, d(z; theta) <= 0,
lower <= z <= upper, at a regular KKT point z* with multipliers (lambda, mu, nu_l, nu_u),

    dJ*/dtheta = d/dtheta [f + lambda^T c + mu^T d - nu_l^T (z - lower) + nu_u^T (z - upper)] at fixed z*.

ESGRA returns exactly these multipliers (`stagejax.nlp.Multipliers`: grad f + J_eq^T lambda + J_ineq^T mu
- nu_l + nu_u = 0, mu >= 0), for the NLP's own scaled functions, so the Lagrangian is evaluated with those
same functions and no rescaling is needed; the bounds of the VLM-1 NLP do not depend on the vehicle
values, so their terms drop. The VLM-1 objective is f = -kc and the payload is kc mc_ref, hence
d payload*/d theta = -mc_ref dJ*/d theta. The result is the derivative of the discretised (transcribed)
optimum, which is what finite differences of re-solves on the same mesh measure.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._values import VehicleValues, find_vehicle, named_derivatives, set_vehicle_values


def lagrangian_gradient(tp, values: VehicleValues, z, multipliers) -> VehicleValues:
    """d/d(values) of f + lambda^T c + mu^T d at fixed z (traceable; the bound terms do not depend on values).

    Arguments:
        tp: the TranscribedProblem (any vehicle values; they are replaced by `values`).
        values: the vehicle values of the case.
        z: the optimum (held fixed: no derivative flows through it).
        multipliers: the optimum's `Multipliers` (ESGRA convention).

    Returns:
        The gradient, a VehicleValues of (S,) arrays.
    """
    z = jax.lax.stop_gradient(z)
    lam = jax.lax.stop_gradient(multipliers.eq)
    mu = jax.lax.stop_gradient(multipliers.ineq)

    def lagrangian(v):
        case = set_vehicle_values(tp, v)
        value = case.objective(z) + jnp.dot(lam, case.eq(z))
        if case.num_ineq > 0:
            value = value + jnp.dot(mu, case.ineq(z))
        return value

    return jax.grad(lagrangian)(values)


def payload_gradient(tp, values: VehicleValues, z, multipliers) -> VehicleValues:
    """d payload*/d(values) [kg per unit of each value] (VLM-1: payload = -f mc_ref)."""
    mc_ref = find_vehicle(tp).mc_ref
    grads = lagrangian_gradient(tp, values, z, multipliers)
    return jax.tree.map(lambda g: -mc_ref * g, grads)


@eqx.filter_jit
def _payload_gradient(tp, z, multipliers):
    return payload_gradient(tp, VehicleValues.of(find_vehicle(tp)), z, multipliers)


def payload_sensitivities(solution, names: Sequence[str] = ("ms01", "ms02", "r1", "r2")) -> dict[str, float]:
    """d payload*/d theta of one solve, from its multipliers (envelope theorem, see the module docstring).

    Arguments:
        solution: an `OCPSolution` of a VLM-1 problem (`stagejax.solve`, `solve_vlm1`).
        names: parameter names (ms0<k> [kg], r<k> [-], isp<k> [s], thrust<k> [N], mp_ref<k> [kg],
            mp12_scale [-]; k 1-based).

    Returns:
        name -> d payload*/d theta in kg per unit of theta. Meaningful only when the solve converged.

    Raises:
        ValueError: for an unknown parameter name.
    """
    tp = solution.transcribed
    base = VehicleValues.of(find_vehicle(tp))
    names = tuple(names)
    named_derivatives(base, base, names)  # validates the names before the compile
    grads = _payload_gradient(tp, solution.z, solution.result.multipliers)
    d = np.asarray(named_derivatives(base, grads, names))
    return {name: float(v) for name, v in zip(names, d, strict=True)}
