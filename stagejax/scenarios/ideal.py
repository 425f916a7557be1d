"""Ideal staging: stages in series in free space (no gravity, no drag), the rocket-equation limit.

With ms_k = r mp_k, equal exhaust speed c = g0 Isp and a fixed lift-off mass M0, the payload that reaches
a velocity gain dv is largest when every stage has the same mass ratio R = exp(dv / (S c)) (the classical
optimal-staging result for equal structural coefficients, e.g. Cornelisse, Schoyer and Wakker 1979,
cited by the paper). Each stage then leaves 1 - (1 + r)(1 - 1/R) of its initial mass to the next, so
payload* = M0 [1 - (1 + r)(1 - 1/R)]^S. This module poses the same question as a multi-phase optimal
control problem, so the general machinery can be checked against that closed form.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..physics.aero import AxialAerodynamics
from ..physics.vehicle import Vehicle
from ..problem import Parameter, Phase, Problem


class IdealStageDynamics(eqx.Module):
    """Free-space flight along the thrust: x = (v, dmp_1..dmp_S); dv/dt = T / m, dmp_k/dt = T_k/(g0 Isp_k)."""

    vehicle: Vehicle
    g0: jnp.ndarray
    attached: jnp.ndarray
    burning: jnp.ndarray

    def __call__(self, t, x, u, p):
        dmp = x[1:]
        mass = self.vehicle.mass(dmp, self.vehicle.sizing_from(p), p["kc"], self.attached)
        thrust = jnp.sum(self.burning * self.vehicle.thrust_vac)
        return jnp.concatenate([jnp.atleast_1d(thrust / mass), self.vehicle.mass_flow(self.g0, self.burning)])


class IdealConstraints(eqx.Module):
    """Start at rest with nothing burnt, reach dv, keep the lift-off mass, burn no more than loaded."""

    vehicle: Vehicle
    dv: jnp.ndarray
    liftoff: jnp.ndarray
    c_ref: jnp.ndarray

    def equality(self, b):
        sizing = self.vehicle.sizing_from(b.p)
        m0 = self.vehicle.liftoff_mass(sizing, b.p["kc"])
        start = b.x_start[0] / jnp.concatenate(
            [jnp.atleast_1d(self.c_ref), jnp.full(b.x_start.shape[1] - 1, self.liftoff)]
        )
        return jnp.concatenate(
            [start, jnp.stack([(b.x_end[-1, 0] - self.dv) / self.c_ref, (m0 - self.liftoff) / self.liftoff])]
        )

    def inequality(self, b):
        mp = self.vehicle.propellant_mass(self.vehicle.sizing_from(b.p))
        return jnp.stack([(b.x_end[k, 1 + k] - mp[k]) / self.liftoff for k in range(mp.shape[0])])


def ideal_staging_problem(
    stages: int = 2,
    isp: float = 300.0,
    r: float = 0.1,
    dv: float = 6000.0,
    liftoff: float = 10_000.0,
    thrust_to_weight: float = 2.0,
    g0: float = 9.80665,
) -> Problem:
    """Maximise the payload of an S-stage vehicle of fixed lift-off mass that must gain dv in free space.

    Arguments:
        stages: number of stages S.
        isp: specific impulse of every stage [s].
        r: structural mass per unit propellant of every stage (ms = r mp).
        dv: velocity gain to reach [m/s].
        liftoff: lift-off mass M0 [kg].
        thrust_to_weight: thrust of every stage over M0 g0 (it sets the burn times, not the optimum).
        g0: standard gravity [m/s^2].

    Returns:
        The Problem; its optimum is `ideal_payload(...)` with the same arguments.
    """
    mp_ref = liftoff / (stages * (1.0 + r)) * np.ones(stages) * 0.9
    thrust = thrust_to_weight * liftoff * g0 * np.ones(stages)
    vehicle = Vehicle(
        thrust_vac=thrust,
        isp=np.full(stages, isp),
        mp_ref=mp_ref,
        ms0=np.zeros(stages),
        r=np.full(stages, r),
        mc_ref=100.0,
        aero=AxialAerodynamics(mach=[0.0, 1.0], ca=[0.0, 0.0], sref=0.0),
    )
    c = g0 * isp
    phases = []
    for k in range(stages):
        attached = np.array([1.0 if j >= k else 0.0 for j in range(stages)])
        burning = np.eye(stages)[k]
        burn = float(mp_ref[k] * c / thrust[k])
        phases.append(
            Phase(
                f"stage-{k + 1} burn",
                IdealStageDynamics(vehicle, jnp.asarray(g0), jnp.asarray(attached), jnp.asarray(burning)),
                (),
                duration=burn,
                duration_bounds=(0.01 * burn, 10.0 * burn),
            )
        )
    kc_guess = 0.05 * liftoff / 100.0
    constraints = IdealConstraints(vehicle, jnp.asarray(dv), jnp.asarray(liftoff), jnp.asarray(c))
    parameters = [Parameter(f"k{k + 1}", 1.0, 0.05, 5.0) for k in range(stages)]
    parameters.append(Parameter("kc", kc_guess, 0.0, liftoff / 100.0))
    return Problem(
        phases,
        ("v",) + tuple(f"dmp{k + 1}" for k in range(stages)),
        (),
        x0=np.zeros(stages + 1),
        objective=lambda b: -b.p["kc"],
        equality=constraints.equality,
        inequality=constraints.inequality,
        parameters=parameters,
        state_scale=np.concatenate([[c], np.full(stages, liftoff)]),
        time_scale=float(np.mean([float(ph.duration) for ph in phases])),
    )


def ideal_payload(
    stages: int = 2,
    isp: float = 300.0,
    r: float = 0.1,
    dv: float = 6000.0,
    liftoff: float = 10_000.0,
    g0: float = 9.80665,
) -> float:
    """Closed-form optimal payload [kg]: equal stage mass ratios R = exp(dv / (S g0 Isp))."""
    ratio = math.exp(dv / (stages * g0 * isp))
    return liftoff * (1.0 - (1.0 + r) * (1.0 - 1.0 / ratio)) ** stages
