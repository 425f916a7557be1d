"""The brachistochrone: the curve of fastest descent from (0, 10) to (10, 5) m under g = 9.80665 m/s^2.

States (x, y, v), control theta (angle of the velocity from the downward vertical): x' = v sin theta,
y' = -v cos theta, v' = g cos theta. The initial state is fixed by `x0_bounds` (a constraint, not a guess)
and the end point by an equality. Minimum time 1.8016 s (the cycloid through both points; Betts 2010,
Example 4.10 and the dymos and GPOPS-II examples).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ...problem import Free, Phase, Problem

G = 9.80665
PUBLISHED_TIME = 1.8016
X0 = (0.0, 10.0, 0.0)
END = (10.0, 5.0)


class BrachistochroneDynamics(eqx.Module):
    """Frictionless slide along a curve: (x, y, v)' for the velocity angle theta from the vertical."""

    g: float = G

    def __call__(self, t, x, u, p):
        v = x[2]
        return jnp.stack([v * jnp.sin(u[0]), -v * jnp.cos(u[0]), self.g * jnp.cos(u[0])])


class EndPoint(eqx.Module):
    """The end point (x, y) as a non-dimensional equality (10 m reference length)."""

    def __call__(self, b):
        return (b.x_end[0, :2] - jnp.asarray(END)) / 10.0


def brachistochrone_problem() -> Problem:
    """The brachistochrone as a one-phase, free-time problem (objective: the final time).

    Returns:
        The Problem; its published optimum is `PUBLISHED_TIME`.
    """
    phase = Phase(
        "slide",
        BrachistochroneDynamics(),
        (Free(guess=lambda s: np.deg2rad(5.0 + 95.0 * s), lower=0.0, upper=np.pi),),
        duration=2.0,
        duration_bounds=(0.5, 10.0),
    )
    return Problem(
        (phase,),
        ("x", "y", "v"),
        ("theta",),
        x0=jnp.asarray(X0),
        objective=lambda b: b.t_end[0],
        equality=EndPoint(),
        state_scale=jnp.array([10.0, 10.0, 10.0]),
        x0_bounds=(X0, X0),
    )
