"""The Goddard rocket in Betts' dimensional data (feet, slugs, seconds, thrust in lbf as the control).

Maximise the final altitude of a vertically ascending rocket with drag D = D0 v^2 exp(-h / h0) and a mass
flow T / c, from rest with 3 slug to a burnout mass of 1 slug (J. T. Betts, Practical Methods for Optimal
Control, 2nd ed., SIAM 2010, the Goddard rocket example). The optimal final altitude is 18 550.872 ft
(Betts; also the GPOPS-II and dymos examples with the same data). Thrust is bang-singular-bang; a
transcription without a path constraint on the singular arc reaches the optimum to a few feet at 40
segments. Nothing is scaled: the states are in ft, ft/s and slug, the control in lbf, the objective in ft.
"""

import equinox as eqx
import jax.numpy as jnp

from stagejax.problem import Free, Phase, Problem

G = 32.174  # ft/s^2
M0 = 3.0  # slug
M_FINAL = 1.0  # slug
T_MAX = 2.0 * M0 * G  # 193.044 lbf
C = 1580.9425  # effective exhaust speed, ft/s
D0 = 5.49153485e-5  # slug/ft
H0 = 23800.0  # density scale height, ft
H_FINAL_OPT = 18550.872  # ft (Betts)


class Goddard(eqx.Module):
    """dh/dt = v, dv/dt = (T - D) / m - g, dm/dt = -T / c, with the thrust T [lbf] as the control."""

    def __call__(self, t, x, u, p):
        h, v, m = x[0], x[1], x[2]
        drag = D0 * v**2 * jnp.exp(-h / H0)
        return jnp.stack([v, (u[0] - drag) / m - G, -u[0] / C])


def goddard_problem(
    thrust_guess: float = 0.5 * T_MAX, duration_guess: float = 40.0, state_scale=None, objective_scale=1.0
) -> Problem:
    """The Goddard problem, by default unscaled: state_scale 1, time_scale 1, objective -h(tf) in feet.

    Arguments:
        thrust_guess: constant guess of the thrust [lbf] (clipped to [0, T_MAX] by the guess).
        duration_guess: guess of the free final time [s].
        state_scale: the problem's state scales (default 1: ft, ft/s, slug).
        objective_scale: the objective is -h(tf) / objective_scale.

    Returns:
        The Problem.
    """
    phase = Phase(
        "ascent",
        Goddard(),
        (Free(guess=thrust_guess, lower=0.0, upper=T_MAX),),
        duration=duration_guess,
        duration_bounds=(1.0, 100.0),
    )
    return Problem(
        (phase,),
        ("h", "v", "m"),
        ("T",),
        x0=jnp.array([0.0, 0.0, M0]),
        objective=lambda b: -b.x_end[0, 0] / objective_scale,
        equality=lambda b: jnp.concatenate(
            [b.x_start[0] - jnp.array([0.0, 0.0, M0]), jnp.atleast_1d(b.x_end[0, 2] - M_FINAL)]
        ),
        state_scale=state_scale,
    )
