"""Translational equations of motion in the rotating-longitude, local-frame form of paper Eq. 7."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from .earth import Earth


def local_frame_rates(earth: Earth, pos_vel: ArrayLike, accel: ArrayLike) -> Array:
    """Time derivatives of position and inertial velocity in the local frame, paper Eq. 7.

    The longitude is Earth-fixed, hence the -Omega_E in its rate; the velocity is inertial, written along
    the local (up, east, north) axes, hence the transport terms (V^2/R, ...) of the rotating local frame.
    Singular at the poles (cos lat = 0), like the paper's formulation.

    Arguments:
        earth: the central body (only its rotation rate is used).
        pos_vel: (6,) = (R [m], l [rad], lat [rad], V_R, V_l, V_lat [m/s]).
        accel: (3,) specific force F/m [m/s^2] along (up, east, north), gravity included.

    Returns:
        (6,) = (R', l', lat', V_R', V_l', V_lat').
    """
    R, _, lat, v_r, v_l, v_lat = jnp.asarray(pos_vel)
    f_x, f_y, f_z = jnp.asarray(accel)
    tan_lat = jnp.tan(lat)
    return jnp.stack(
        [
            v_r,
            v_l / (R * jnp.cos(lat)) - earth.omega,
            v_lat / R,
            f_x + (v_lat**2 + v_l**2) / R,
            f_y + (v_l / R) * (v_lat * tan_lat - v_r),
            f_z - (v_l**2 * tan_lat + v_r * v_lat) / R,
        ]
    )
