"""Goddard's rocket, COPS 3.0 form (Dolan, More and Munson 2004, problem 'goddard'; Betts 2010, Ex. 4.9).

Non-dimensional units: h0 = m0 = g0 = 1. States height h, velocity v, mass m; control thrust T:

    h' = v,   v' = (T - D(h, v)) / m - g0 (h0 / h)^2,   m' = -T / c,
    D = D_c v^2 exp(-h_c (h - h0) / h0),   D_c = v_c m0 / (2 g0),   c = sqrt(g0 h0) / 2,

with T_max = 3.5 g0 m0, h_c = 500, v_c = 620, final mass m_c m0 with m_c = 0.6. Maximise h(t_f) with t_f
free, 0 <= T <= T_max, h(0) = 1, v(0) = 0, m(0) = 1 fixed. The published optimum is h(t_f) = 1.01283
(COPS 3.0, Table 7.1). The optimal thrust is bang-singular-bang, so collocation converges slowly
(first order near the switches) and meshes of 50 segments and more reach 1e-4.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp

from ...problem import Free, Phase, Problem

H0, M0, G0 = 1.0, 1.0, 1.0
T_MAX = 3.5 * G0 * M0
H_C, V_C, M_C = 500.0, 620.0, 0.6
C = 0.5 * math.sqrt(G0 * H0)
D_C = 0.5 * V_C * M0 / G0
PUBLISHED_HEIGHT = 1.01283


class GoddardDynamics(eqx.Module):
    """(h, v, m)' of the COPS Goddard rocket under thrust u[0]."""

    def __call__(self, t, x, u, p):
        h, v, m = x[0], x[1], x[2]
        drag = D_C * v**2 * jnp.exp(-H_C * (h - H0) / H0)
        return jnp.stack([v, (u[0] - drag) / m - G0 * (H0 / h) ** 2, -u[0] / C])


def goddard_problem(burn_fraction: float = 0.28) -> Problem:
    """The COPS Goddard rocket: one free-time phase, thrust a Free control bounded in [0, T_max].

    Arguments:
        burn_fraction: the guess's thrust is T_max for this fraction of the guessed 0.2 time units and
            zero after (0.28 burns 0.39 of the 0.4 of propellant, so the guess stays within the mass bound).

    Returns:
        The Problem (objective -h(t_f)); its published optimum is h(t_f) = `PUBLISHED_HEIGHT`.
    """
    x0 = (H0, 0.0, M0)
    phase = Phase(
        "flight",
        GoddardDynamics(),
        (Free(guess=lambda s: T_MAX if s < burn_fraction else 0.0),),
        duration=0.2,
        duration_bounds=(0.05, 1.0),
        # COPS also bounds m_c m0 <= m <= m0; both are implied (m' = -T / c <= 0 and m(t_f) = m_c m0),
        # and as bounds they would be active, degenerately, along the whole coast.
        state_bounds=((H0, 0.0, -math.inf), (math.inf, math.inf, math.inf)),
        control_bounds=((0.0,), (T_MAX,)),
    )
    return Problem(
        (phase,),
        ("h", "v", "m"),
        ("T",),
        x0=jnp.asarray(x0),
        objective=lambda b: -b.x_end[0, 0],
        equality=lambda b: jnp.atleast_1d(b.x_end[0, 2] - M_C * M0),
        state_scale=jnp.array([1.0, 0.1, 1.0]),
        time_scale=0.2,
        x0_bounds=(x0, x0),
    )
