"""Space Shuttle reentry for maximum crossrange (Betts 2010, Example 6.1), with or without a heating limit.

Betts' units (ft, s, slug, lb, BTU): states altitude h, longitude phi, latitude theta, speed v, flight-path
angle gamma, azimuth psi; controls angle of attack alpha and bank angle beta (rad):

    h' = v sin gamma,   phi' = v cos gamma sin psi / (r cos theta),   theta' = v cos gamma cos psi / r,
    v' = -D / m - g sin gamma,   gamma' = L cos beta / (m v) + cos gamma (v / r - g / v),
    psi' = L sin beta / (m v cos gamma) + v cos gamma sin psi sin theta / (r cos theta),

with r = R_E + h, g = mu / r^2, rho = rho_0 exp(-h / h_r), L = (1/2) C_L S rho v^2, D = (1/2) C_D S rho v^2,
C_L = a_0 + a_1 alpha_deg, C_D = b_0 + b_1 alpha_deg + b_2 alpha_deg^2. From h = 260 000 ft, v = 25 600
ft/s, gamma = -1 deg, psi = 90 deg at the equator to the terminal area (h = 80 000 ft, v = 2 500 ft/s,
gamma = -5 deg) at a free final time, maximise the final latitude: 34.1412 deg. With the heating rate
q = q_a(alpha) q_r <= 70 BTU/ft^2/s, q_r = 17 700 sqrt(rho) (1e-4 v)^3.07 and q_a a cubic in alpha_deg,
the optimum is 30.6255 deg.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp

from ...problem import Free, Phase, Problem

R_E = 20902900.0  # ft
MU = 0.14076539e17  # ft^3/s^2
RHO_0, H_R = 0.002378, 23800.0  # slug/ft^3, ft
AREA = 2690.0  # ft^2
MASS = 203000.0 / 32.174  # slug
A0, A1 = -0.20704, 0.029244
B0, B1, B2 = 0.07854, -0.61592e-2, 0.621408e-3
C0, C1, C2, C3 = 1.0672181, -0.19213774e-1, 0.21286289e-3, -0.10117249e-5
Q_MAX = 70.0  # BTU/ft^2/s
DEG = math.pi / 180.0

START = (260000.0, 0.0, 0.0, 25600.0, -1.0 * DEG, 90.0 * DEG)
END = (80000.0, 2500.0, -5.0 * DEG)
PUBLISHED_CROSSRANGE_DEG = 34.1412
PUBLISHED_CROSSRANGE_HEATING_DEG = 30.6255


class ShuttleDynamics(eqx.Module):
    """Betts' reentry equations of motion (module docstring), controls (alpha, beta) in radians."""

    def __call__(self, t, x, u, p):
        h, _, theta, v, gamma, psi = x[0], x[1], x[2], x[3], x[4], x[5]
        alpha, beta = u[0] / DEG, u[1]
        r = R_E + h
        g = MU / r**2
        rho = RHO_0 * jnp.exp(-h / H_R)
        qdyn = 0.5 * rho * v**2 * AREA
        lift = qdyn * (A0 + A1 * alpha)
        drag = qdyn * (B0 + B1 * alpha + B2 * alpha**2)
        return jnp.stack(
            [
                v * jnp.sin(gamma),
                v * jnp.cos(gamma) * jnp.sin(psi) / (r * jnp.cos(theta)),
                v * jnp.cos(gamma) * jnp.cos(psi) / r,
                -drag / MASS - g * jnp.sin(gamma),
                lift * jnp.cos(beta) / (MASS * v) + jnp.cos(gamma) * (v / r - g / v),
                lift * jnp.sin(beta) / (MASS * v * jnp.cos(gamma))
                + v * jnp.cos(gamma) * jnp.sin(psi) * jnp.sin(theta) / (r * jnp.cos(theta)),
            ]
        )


def heating_rate(x, u):
    """Heating rate q [BTU/ft^2/s] at the wing leading edge (Betts 2010, Example 6.1)."""
    alpha = u[0] / DEG
    rho = RHO_0 * jnp.exp(-x[0] / H_R)
    q_a = C0 + C1 * alpha + C2 * alpha**2 + C3 * alpha**3
    q_r = 17700.0 * jnp.sqrt(rho) * (1e-4 * x[3]) ** 3.07
    return q_a * q_r


class HeatingLimit(eqx.Module):
    """Path inequality (q - q_max) / q_max <= 0."""

    q_max: float = Q_MAX

    def __call__(self, t, x, u, p):
        return jnp.atleast_1d((heating_rate(x, u) - self.q_max) / self.q_max)


class TerminalArea(eqx.Module):
    """Final h, v and gamma of the terminal area, non-dimensional (1e5 ft, 1e4 ft/s, rad)."""

    def __call__(self, b):
        x = b.x_end[0]
        return jnp.stack([(x[0] - END[0]) / 1e5, (x[3] - END[1]) / 1e4, x[4] - END[2]])


def shuttle_problem(heating: bool = False, alpha_deg: float = 17.0, beta_deg: float = -75.0) -> Problem:
    """The maximum-crossrange reentry, optionally with the heating limit as a path inequality.

    Arguments:
        heating: add q <= 70 BTU/ft^2/s at every path point.
        alpha_deg, beta_deg: the guess's constant angle of attack and bank angle [deg].

    Returns:
        The Problem (objective: -theta(t_f)); published optima `PUBLISHED_CROSSRANGE_DEG` and
        `PUBLISHED_CROSSRANGE_HEATING_DEG`.
    """
    inf = math.inf
    phase = Phase(
        "reentry",
        ShuttleDynamics(),
        (
            Free(guess=alpha_deg * DEG, lower=-90.0 * DEG, upper=90.0 * DEG),
            Free(guess=beta_deg * DEG, lower=-89.0 * DEG, upper=1.0 * DEG),
        ),
        duration=2000.0,
        duration_bounds=(500.0, 4000.0),
        path_ineq=HeatingLimit() if heating else None,
        state_bounds=(
            (0.0, -inf, -89.0 * DEG, 1.0, -89.0 * DEG, -inf),
            (inf, inf, 89.0 * DEG, inf, 89.0 * DEG, inf),
        ),
    )
    return Problem(
        (phase,),
        ("h", "phi", "theta", "v", "gamma", "psi"),
        ("alpha", "beta"),
        x0=jnp.asarray(START),
        objective=lambda b: -b.x_end[0, 2],
        equality=TerminalArea(),
        state_scale=jnp.array([1e5, 1.0, 1.0, 1e4, 1.0, 1.0]),
        time_scale=1000.0,
        x0_bounds=(START, START),
    )


def shuttle_guess(tp, alpha_deg: float = 17.0, beta_deg: float = -75.0, duration: float = 2000.0):
    """A guess in physical units: states linear in time from the entry state to the terminal area.

    The longitude, latitude and azimuth run linearly to 70 deg, 30 deg and 10 deg (the guess only);
    the controls are constant.

    Arguments:
        tp: the transcribed `shuttle_problem`.
        alpha_deg, beta_deg: the constant angle of attack and bank angle [deg].
        duration: the guessed final time [s].

    Returns:
        The decision vector, for `solve(..., guess=...)`.
    """
    import numpy as np

    s = np.linspace(0.0, 1.0, 11)[:, None]
    end = np.array([END[0], 70.0 * DEG, 30.0 * DEG, END[1], END[2], 10.0 * DEG])
    x = (1 - s) * np.asarray(START) + s * end
    u = np.tile([alpha_deg * DEG, beta_deg * DEG], (11, 1))
    return tp.guess_from([{"t": duration * s[:, 0], "x": x, "u": u}])
