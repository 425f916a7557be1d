"""Osculating orbit of a state: the quantities that the final-orbit constraints use (paper Eqs. 21, 27)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .aero import safe_norm
from .earth import Earth


class Orbit(eqx.Module):
    """Orbit quantities of one state (point-mass Keplerian elements for e and a).

    Arguments:
        altitude: equatorial altitude R - R_E [m] (the paper's altitude).
        speed: inertial speed [m/s].
        radial_velocity: V_R [m/s].
        flight_path_angle: elevation of the inertial velocity above the local horizontal [rad].
        inclination: angle between the orbit normal and the Earth's axis [rad], in [0, pi].
        eccentricity: [-].
        semi_major_axis: [m] (negative for a hyperbola).
    """

    altitude: Array
    speed: Array
    radial_velocity: Array
    flight_path_angle: Array
    inclination: Array
    eccentricity: Array
    semi_major_axis: Array


def orbit_of(earth: Earth, x: ArrayLike) -> Orbit:
    """Osculating orbit of a state.

    The inclination is that of paper Eq. 27, cos i = V_l cos lat / sqrt(V_l^2 + V_lat^2), in the arctan2
    form i = atan2(sqrt(V_lat^2 + V_l^2 sin^2 lat), V_l cos lat), which stays accurate near i = 0 where the
    arccos form loses half the digits. The eccentricity is the norm of the eccentricity vector, written in
    the local frame, (R V_h^2 - mu, -R V_R V_l, -R V_R V_lat) / mu with V_h the horizontal speed: a sum of
    squares, so it never goes negative by cancellation for a circular orbit.

    Arguments:
        earth: the central body.
        x: state whose first six entries are (R, l, lat, V_R, V_l, V_lat).

    Returns:
        Orbit of the state.
    """
    x = jnp.asarray(x)
    R, lat, v_r, v_l, v_lat = x[0], x[2], x[3], x[4], x[5]
    mu = earth.mu
    horizontal = safe_norm(jnp.stack([v_l, v_lat]))
    speed = safe_norm(x[3:6])
    inclination = jnp.arctan2(safe_norm(jnp.stack([v_lat, v_l * jnp.sin(lat)])), v_l * jnp.cos(lat))
    ecc_vector = jnp.stack([R * (v_l**2 + v_lat**2) - mu, -R * v_r * v_l, -R * v_r * v_lat]) / mu
    flight_path_angle = jnp.arctan2(v_r, horizontal)
    return Orbit(
        altitude=R - earth.radius,
        speed=speed,
        radial_velocity=v_r,
        flight_path_angle=flight_path_angle,
        inclination=inclination,
        eccentricity=safe_norm(ecc_vector),
        semi_major_axis=1.0 / (2.0 / R - (v_r**2 + v_l**2 + v_lat**2) / mu),
    )
