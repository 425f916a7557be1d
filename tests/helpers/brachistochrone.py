"""The brachistochrone as a one-phase problem with a free control (reference problem for the tests).

From (0, 10) to (10, 5) under g = 9.80665 m/s^2 the minimum time is 1.8016 s (e.g. the dymos and GPOPS
brachistochrone examples; it follows from the cycloid through both points).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from stagejax.problem import Free, Phase, Problem

G = 9.80665
T_MIN = 1.8016


class Brachistochrone(eqx.Module):
    g: float = G

    def __call__(self, t, x, u, p):
        v = x[2]
        return jnp.stack([v * jnp.sin(u[0]), -v * jnp.cos(u[0]), self.g * jnp.cos(u[0])])


def start_and_end(b):
    return jnp.concatenate(
        [b.x_start[0] - jnp.array([0.0, 10.0, 0.0]), b.x_end[0, :2] - jnp.array([10.0, 5.0])]
    )


def brachistochrone_problem() -> Problem:
    phase = Phase(
        "slide",
        Brachistochrone(),
        (Free(guess=lambda s: np.deg2rad(5.0 + 95.0 * s), lower=0.0, upper=np.pi),),
        duration=2.0,
        duration_bounds=(0.5, 10.0),
    )
    return Problem(
        (phase,),
        ("x", "y", "v"),
        ("theta",),
        x0=jnp.array([0.0, 10.0, 0.0]),
        objective=lambda b: b.t_end[0],
        equality=start_and_end,
        state_scale=jnp.array([10.0, 10.0, 10.0]),
        time_scale=1.0,
    )
