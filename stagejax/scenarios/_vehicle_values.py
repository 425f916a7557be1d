"""Technology levels as array leaves: named sweep parameters and their substitution throughout a problem.

A sweep case differs from the nominal problem only in the values of some `Vehicle` array leaves (ms0, r,
isp, thrust_vac, mp_ref of the stages). Those leaves sit in several places of the problem pytree (each
phase's `AscentDynamics`, the VLM-1 boundary constraints' `VehicleData`); `set_vehicle_values` replaces
every `Vehicle` it finds, so a case is the same pytree with other leaf values and one jitted, vmapped solve
serves all cases without retracing.

Parameter names are the field and the 1-based stage number, as on the command line: ms01, ms02 (ms0 of
stage k, kg), r1, r2 (structural ratio, -), isp1.. (vacuum specific impulse, s), thrust1.. (vacuum thrust,
N), mp_ref1.. (reference propellant, kg), and mp12_scale, a factor on mp_ref of stages 1 and 2 together
(1 = nominal).
"""

from __future__ import annotations

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..physics.vehicle import Vehicle
from .vehicle_data import VehicleData

_FIELDS = {"ms0": "ms0", "r": "r", "isp": "isp", "thrust": "thrust_vac", "mp_ref": "mp_ref"}
_NAME = re.compile(r"^(ms0|r|isp|thrust|mp_ref)(\d+)$")
SCALE_NAME = "mp12_scale"


class VehicleValues(eqx.Module):
    """The sweepable values of a vehicle, each (S,): ms0 [kg], r [-], isp [s], thrust_vac [N], mp_ref [kg]."""

    ms0: Array
    r: Array
    isp: Array
    thrust_vac: Array
    mp_ref: Array

    @classmethod
    def of(cls, vehicle: Vehicle) -> VehicleValues:
        """The values of `vehicle`."""
        return cls(vehicle.ms0, vehicle.r, vehicle.isp, vehicle.thrust_vac, vehicle.mp_ref)


def _find_first(tree, cls, message: str):
    for leaf in jax.tree_util.tree_leaves(tree, is_leaf=lambda x: isinstance(x, cls)):
        if isinstance(leaf, cls):
            return leaf
    raise ValueError(message)


def find_vehicle(tree) -> Vehicle:
    """The first `Vehicle` inside a pytree (a Problem, a TranscribedProblem, ...).

    Raises:
        ValueError: if there is none.
    """
    return _find_first(
        tree, Vehicle, "the problem holds no Vehicle: sweep parameters need a vehicle-based problem."
    )


def find_vehicle_data(tree) -> VehicleData:
    """The first `VehicleData` inside a pytree (VLM-1: the boundary constraints' data).

    Raises:
        ValueError: if there is none.
    """
    return _find_first(
        tree, VehicleData, "the problem holds no VehicleData (it is needed for the target orbit)."
    )


def set_vehicle_values(tree, values: VehicleValues):
    """A copy of `tree` in which every `Vehicle` carries `values` (works under jit, vmap and grad)."""

    def replace(x):
        if isinstance(x, Vehicle):
            return eqx.tree_at(
                lambda v: (v.ms0, v.r, v.isp, v.thrust_vac, v.mp_ref),
                x,
                (values.ms0, values.r, values.isp, values.thrust_vac, values.mp_ref),
            )
        return x

    return jax.tree_util.tree_map(replace, tree, is_leaf=lambda x: isinstance(x, Vehicle))


def parse_name(name: str, n_stages: int) -> tuple[str, int | None]:
    """(VehicleValues field, 0-based stage) of a parameter name; ("mp12_scale", None) for the scale.

    Raises:
        ValueError: for an unknown name or a stage number outside 1..n_stages.
    """
    if name == SCALE_NAME:
        if n_stages < 2:
            raise ValueError(f"{SCALE_NAME} needs at least 2 stages; the vehicle has {n_stages}.")
        return SCALE_NAME, None
    match = _NAME.match(name)
    if match is None:
        raise ValueError(
            f"unknown sweep parameter {name!r}; use ms0<k>, r<k>, isp<k>, thrust<k> or mp_ref<k> with k the "
            f"1-based stage number (e.g. ms02, r2), or {SCALE_NAME}."
        )
    k = int(match.group(2))
    if not 1 <= k <= n_stages:
        raise ValueError(f"sweep parameter {name!r}: stage {k} does not exist; the vehicle has {n_stages}.")
    return _FIELDS[match.group(1)], k - 1


def values_for(base: VehicleValues, names: tuple[str, ...], row) -> VehicleValues:
    """`base` with the named parameters set to `row` (one value per name; traceable)."""
    n_stages = base.ms0.shape[-1]
    fields = {f: getattr(base, f) for f in ("ms0", "r", "isp", "thrust_vac", "mp_ref")}
    for j, name in enumerate(names):
        field, k = parse_name(name, n_stages)
        if field == SCALE_NAME:
            factor = jnp.ones(n_stages).at[:2].set(row[j])
            fields["mp_ref"] = fields["mp_ref"] * factor
        else:
            fields[field] = fields[field].at[k].set(row[j])
    return VehicleValues(**fields)


def named_derivatives(base: VehicleValues, grads: VehicleValues, names: tuple[str, ...]) -> Array:
    """Derivatives with respect to the named parameters from derivatives with respect to the leaves.

    Arguments:
        base: the nominal values (mp12_scale scales them: d/ds = sum_{k=1,2} mp_ref_k(nominal) d/dmp_ref_k).
        grads: d(.)/d(leaf), same structure as `base` (may carry leading batch axes).
        names: the parameter names.

    Returns:
        (..., len(names)) derivatives.
    """
    n_stages = base.ms0.shape[-1]
    out = []
    for name in names:
        field, k = parse_name(name, n_stages)
        if field == SCALE_NAME:
            out.append(
                grads.mp_ref[..., 0] * base.mp_ref[..., 0] + grads.mp_ref[..., 1] * base.mp_ref[..., 1]
            )
        else:
            out.append(getattr(grads, field)[..., k])
    return jnp.stack(out, axis=-1)


def nominal_value(base: VehicleValues, name: str) -> float:
    """The nominal value of one named parameter (1.0 for mp12_scale)."""
    field, k = parse_name(name, base.ms0.shape[-1])
    if field == SCALE_NAME:
        return 1.0
    return float(np.asarray(getattr(base, field))[k])
