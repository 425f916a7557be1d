"""Betts' Delta III launch to a geosynchronous transfer orbit (Betts 2010, Example 6.15; the GPOPS-II
'launch' example uses the same data).

Four phases (0-75.2 s: six solid boosters and the first stage; 75.2-150.4 s: three boosters and the first
stage; 150.4-261 s: the first stage; then the second stage, for at most 700 s), each with constant thrust
and mass flow. States: position r (3) and velocity v (3) in the Earth-centred inertial frame, mass m;
controls: the thrust direction u (3) with |u| = 1 (a path equality) and |r| >= R_E (a path inequality):

    r' = v,   v' = -mu r / |r|^3 + (T u + D) / m,   m' = -mdot,
    D = -(1/2) C_D S rho(h) |v_rel| v_rel,  v_rel = v - omega x r,  rho = rho_0 exp(-h / H),  h = |r| - R_E.

At each staging the spent hardware is dropped (phase links): six boosters' dry mass (13 680 kg), then
three (6 840 kg), then the first stage's (8 830 kg). The launch site is at 28.5 deg latitude on the
rotating Earth; the final state lies on the orbit a = 24 361.14 km, e = 0.7308, i = 28.5 deg,
Omega = 269.8 deg, omega = 130.5 deg (true anomaly free). Maximise the final mass: 7529.71 kg, reached at
t_f = 924.14 s (Betts 2010).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from ...problem import Free, Phase, Problem

MU = 3.986012e14  # m^3/s^2
R_E = 6378145.0  # m
OMEGA_E = 7.29211585e-5  # rad/s
RHO_0, SCALE_HEIGHT = 1.225, 7200.0  # kg/m^3, m
C_D, AREA = 0.5, 4.0 * math.pi  # -, m^2
LATITUDE = math.radians(28.5)

# Masses [kg], thrusts [N] and burn times [s] of the solid boosters, the first and the second stage.
SRB_TOTAL, SRB_PROP, SRB_THRUST, SRB_BURN = 19290.0, 17010.0, 628500.0, 75.2
FIRST_TOTAL, FIRST_PROP, FIRST_THRUST, FIRST_BURN = 104380.0, 95550.0, 1083100.0, 261.0
SECOND_TOTAL, SECOND_PROP, SECOND_THRUST, SECOND_BURN = 19300.0, 16820.0, 110094.0, 700.0
PAYLOAD = 4164.0
M0 = PAYLOAD + SECOND_TOTAL + FIRST_TOTAL + 9 * SRB_TOTAL

TARGET = {"a": 24361140.0, "e": 0.7308, "i": math.radians(28.5), "raan": math.radians(269.8)}
TARGET["argp"] = math.radians(130.5)
PUBLISHED_FINAL_MASS = 7529.71
PUBLISHED_FINAL_TIME = 924.14

LENGTH = R_E
SPEED = math.sqrt(MU / R_E)
TIME = LENGTH / SPEED


class DeltaDynamics(eqx.Module):
    """(r, v, m)' of one phase: constant thrust [N] and mass flow [kg/s].

    With `normalize` the thrust acts along u / |u| (the direction of the control), else along u.
    """

    thrust: Array
    mdot: Array
    normalize: bool = eqx.field(static=True, default=False)

    def __call__(self, t, x, u, p):
        if self.normalize:
            u = u / jnp.sqrt(jnp.dot(u, u))
        r, v, m = x[:3], x[3:6], x[6]
        rn = jnp.sqrt(jnp.dot(r, r))
        omega = jnp.array([0.0, 0.0, OMEGA_E])
        v_rel = v - jnp.cross(omega, r)
        rho = RHO_0 * jnp.exp(-(rn - R_E) / SCALE_HEIGHT)
        # |v_rel| v_rel is smooth with zero derivative at v_rel = 0 (the launch pad), where the derivative
        # of the square root is not: the double `where` keeps that point out of the square root.
        speed2 = jnp.dot(v_rel, v_rel)
        speed = jnp.where(speed2 > 0, jnp.sqrt(jnp.where(speed2 > 0, speed2, 1.0)), 0.0)
        drag = -0.5 * C_D * AREA * rho * speed * v_rel
        accel = -MU * r / rn**3 + (self.thrust * u + drag) / m
        return jnp.concatenate([v, accel, -self.mdot[None]])


class DropMass(eqx.Module):
    """Phase link: the state carries over, less `mass` [kg] of spent hardware."""

    mass: Array

    def __call__(self, x_end, p):
        return x_end.at[6].add(-self.mass)


def unit_direction(t, x, u, p):
    """Path equality |u|^2 - 1 = 0 (the thrust direction is a unit vector)."""
    return jnp.atleast_1d(jnp.dot(u, u) - 1.0)


def above_ground(t, x, u, p):
    """Path inequality 1 - |r| / R_E <= 0."""
    return jnp.atleast_1d(1.0 - jnp.sqrt(jnp.dot(x[:3], x[:3])) / R_E)


def orbital_elements(r, v):
    """(a, e, i, Omega, omega) of the osculating orbit of (r, v) (omega from atan2, smooth for i > 0)."""
    rn = jnp.sqrt(jnp.dot(r, r))
    h = jnp.cross(r, v)
    hn = jnp.sqrt(jnp.dot(h, h))
    e_vec = ((jnp.dot(v, v) - MU / rn) * r - jnp.dot(r, v) * v) / MU
    a = 1.0 / (2.0 / rn - jnp.dot(v, v) / MU)
    e = jnp.sqrt(jnp.dot(e_vec, e_vec))
    inc = jnp.arccos(h[2] / hn)
    node = jnp.array([-h[1], h[0], 0.0])
    raan = jnp.arctan2(h[0], -h[1])
    argp = jnp.arctan2(e_vec[2] / jnp.sin(inc), jnp.dot(e_vec, node) / jnp.sqrt(jnp.dot(node, node)))
    return a, e, inc, raan, argp


def _wrap(angle):
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


class TargetOrbit(eqx.Module):
    """The final state on the target orbit: five non-dimensional residuals (a / R_E, e, angles in rad)."""

    def __call__(self, b):
        a, e, inc, raan, argp = orbital_elements(b.x_end[-1, :3], b.x_end[-1, 3:6])
        return jnp.stack(
            [
                (a - TARGET["a"]) / R_E,
                e - TARGET["e"],
                inc - TARGET["i"],
                _wrap(raan - TARGET["raan"]),
                _wrap(argp - TARGET["argp"]),
            ]
        )


def launch_state() -> np.ndarray:
    """Position and velocity of the launch site on the rotating Earth, and the lift-off mass."""
    r0 = R_E * np.array([math.cos(LATITUDE), 0.0, math.sin(LATITUDE)])
    v0 = np.cross([0.0, 0.0, OMEGA_E], r0)
    return np.concatenate([r0, v0, [M0]])


def _direction_guess(start_deg, end_deg, midpoints):
    # Thrust in the launch meridian's vertical plane, tilting from `start_deg` to `end_deg` from the
    # local vertical towards east (the guess only; the optimum is found by the solver).
    up = np.array([math.cos(LATITUDE), 0.0, math.sin(LATITUDE)])
    east = np.array([0.0, 1.0, 0.0])

    def component(c):
        def guess(s):
            tilt = math.radians(start_deg + (end_deg - start_deg) * s)
            return float((math.cos(tilt) * up + math.sin(tilt) * east)[c])

        return guess

    return tuple(Free(guess=component(c), midpoints=midpoints) for c in range(3))


GUESS_TILTS = ((0.0, 56.4), (56.4, 71.9), (71.9, 78.1), (79.2, 134.9))


def delta3_problem(tilts=GUESS_TILTS, second_duration: float = 663.0, midpoints: bool = True) -> Problem:
    """Betts' Delta III problem: four phases, mass drops at staging, |u| = 1, |r| >= R_E.

    The thrust direction's components are `Free` controls. With Hermite-Simpson they need a value at
    every midpoint (`midpoints=True`), where |u| = 1 is enforced too. With multiple shooting, whose path
    points are the nodes only, give `midpoints=False`: a midpoint value would then be unconstrained. The
    control is then linear between unit node values, so |u| < 1 between nodes; the thrust acts along
    u / |u| there (`DeltaDynamics(normalize=True)`), a unit vector everywhere, and |u| = 1 at the nodes
    fixes the scale of u. (Along u itself the thrust would lose a part of order h^2 between nodes and
    the optimum would be approached only at second order in the segment length.)

    Arguments:
        tilts: per phase, the guessed thrust direction's tilt from the launch vertical towards east
            [deg] at the phase's start and end (the guess is the forward simulation of these).
        second_duration: guess of the second stage's burn [s].
        midpoints: whether the Free controls have a value at each segment midpoint (see above).

    Returns:
        The Problem (objective: -m(t_f) / M0); published optimum `PUBLISHED_FINAL_MASS` at
        `PUBLISHED_FINAL_TIME`.
    """
    srb_mdot = SRB_PROP / SRB_BURN
    first_mdot = FIRST_PROP / FIRST_BURN
    second_mdot = SECOND_PROP / SECOND_BURN
    srb_dry = SRB_TOTAL - SRB_PROP
    # The guessed tilts come from a forward simulation whose final orbit is close to the target in
    # a, e and omega (a Nelder-Mead search over these five angles, done once, offline).
    stages = [
        ("boost6", 6 * SRB_THRUST + FIRST_THRUST, 6 * srb_mdot + first_mdot, 75.2, None, tilts[0]),
        ("boost3", 3 * SRB_THRUST + FIRST_THRUST, 3 * srb_mdot + first_mdot, 75.2, 6 * srb_dry, tilts[1]),
        ("first", FIRST_THRUST, first_mdot, 110.6, 3 * srb_dry, tilts[2]),
        ("second", SECOND_THRUST, second_mdot, second_duration, FIRST_TOTAL - FIRST_PROP, tilts[3]),
    ]
    phases = []
    for name, thrust, mdot, duration, drop, tilt in stages:
        phases.append(
            Phase(
                name,
                DeltaDynamics(jnp.asarray(thrust), jnp.asarray(mdot), normalize=not midpoints),
                _direction_guess(*tilt, midpoints),
                duration=duration,
                duration_bounds=(1.0, SECOND_BURN) if name == "second" else None,
                path_eq=unit_direction,
                path_ineq=above_ground,
                link=None if drop is None else DropMass(jnp.asarray(drop)),
            )
        )
    x0 = launch_state()
    return Problem(
        tuple(phases),
        ("rx", "ry", "rz", "vx", "vy", "vz", "m"),
        ("ux", "uy", "uz"),
        x0=x0,
        objective=lambda b: -b.x_end[-1, 6] / M0,
        equality=TargetOrbit(),
        state_scale=np.array([LENGTH] * 3 + [SPEED] * 3 + [M0]),
        time_scale=TIME,
        control_continuity=False,
        x0_bounds=(x0, x0),
    )
