"""Small reference problems with known solutions for the transcription and problem tests.

- `cubic_problem`: two phases whose exact trajectory is a cubic polynomial in time (Hermite-Simpson
  reproduces it exactly).
- `oscillator_problem`: x'' = -x on a fixed interval, exact solution cos t (for the order of accuracy).
- `two_phase_problem`: a non-autonomous, nonlinear two-phase problem that uses every kind of control law,
  a free duration, a free and a fixed parameter, equalities and inequalities (for Jacobians and shooting).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from stagejax.problem import Constant, Free, GravityTurn, Linear, Parameter, Phase, Problem

# Coefficients of the cubic trajectory q(t) = A t^3 + B t^2 + C t + D and of the chain p''' = JERK.
A, B, C, D = 0.7, -1.3, 0.4, 2.0
JERK = 1.5
# Linear-in-time controls u(t) = U0 + U1 t (one channel through Linear laws, one through Free nodes).
U0, U1 = 0.3, -0.8
W0, W1 = -0.2, 0.5
T0, T_SPLIT, T_END = 0.5, 1.25, 2.0


class CubicDynamics(eqx.Module):
    """q' = 3A t^2 + 2B t + C; p' = v, v' = a, a' = JERK; w' = u0, y' = u1 (controls linear in t)."""

    def __call__(self, t, x, u, p):
        q_dot = 3 * A * t**2 + 2 * B * t + C
        return jnp.stack([q_dot, x[2], x[3], JERK + 0.0 * t, u[0], u[1]])


def cubic_exact(t):
    """Exact states (q, p, v, a, w, y) at times t (k,) from the initial values below."""
    t = np.asarray(t, dtype=float)
    q = A * t**3 + B * t**2 + C * t + D
    # p(t) = p0 + v0 s + a0 s^2 / 2 + JERK s^3 / 6 with s = t - T0.
    s = t - T0
    p0, v0, a0 = 1.0, -0.5, 0.25
    pp = p0 + v0 * s + a0 * s**2 / 2 + JERK * s**3 / 6
    v = v0 + a0 * s + JERK * s**2 / 2
    a = a0 + JERK * s
    w = 0.1 + U0 * s + U1 * (t**2 - T0**2) / 2
    y = -0.3 + W0 * s + W1 * (t**2 - T0**2) / 2
    return np.stack([q, pp, v, a, w, y], axis=-1)


def cubic_problem() -> Problem:
    """Two fixed-duration phases on [T0, T_SPLIT] and [T_SPLIT, T_END]; controls continuous and linear."""
    x0 = cubic_exact(np.array([T0]))[0]

    def linear_law(ta, tb):
        return Linear(U0 + U1 * ta, U0 + U1 * tb)

    def free_law(ta, tb):
        return Free(guess=lambda s, ta=ta, tb=tb: W0 + W1 * (ta + (tb - ta) * s))

    phases = [
        Phase("first", CubicDynamics(), (linear_law(T0, T_SPLIT), free_law(T0, T_SPLIT)), T_SPLIT - T0),
        Phase(
            "second",
            CubicDynamics(),
            (linear_law(T_SPLIT, T_END), free_law(T_SPLIT, T_END)),
            T_END - T_SPLIT,
        ),
    ]
    return Problem(
        phases,
        ("q", "p", "v", "a", "w", "y"),
        ("u0", "u1"),
        x0=x0,
        objective=lambda b: 0.0 * b.t_end[-1],
        equality=lambda b: b.x_start[0] - jnp.asarray(x0),
        t0=T0,
        state_scale=jnp.array([2.0, 1.0, 1.0, 1.0, 1.0, 1.0]),
    )


class Oscillator(eqx.Module):
    def __call__(self, t, x, u, p):
        return jnp.stack([x[1], -x[0]])


OSCILLATOR_T = 2.0


def oscillator_problem() -> Problem:
    """x' = v, v' = -x, x(0) = 1, v(0) = 0 on [0, 2]: exact solution (cos t, -sin t).

    The one control channel is a Constant pinned to 0 by an equality, so that the collocation equations
    (defects, initial state, pinned control) form a square system.
    """
    phase = Phase("swing", Oscillator(), (Constant(0.0),), OSCILLATOR_T)
    return Problem(
        (phase,),
        ("x", "v"),
        ("unused",),
        x0=jnp.array([1.0, 0.0]),
        objective=lambda b: 0.0 * b.t_end[0],
        equality=lambda b: jnp.concatenate([b.x_start[0] - jnp.array([1.0, 0.0]), b.u_start[0, :1]]),
    )


class Forced(eqx.Module):
    """x' = v, v' = -k x - damping v + u0 + c u1 + 0.3 cos t (damping is an array: phases stack)."""

    damping: jnp.ndarray

    def __call__(self, t, x, u, p):
        acc = -p["k"] * x[0] - self.damping * x[1] + u[0] + p["c"] * u[1] + 0.3 * jnp.cos(t)
        return jnp.stack([x[1], acc])


class StateAngle(eqx.Module):
    """A state-dependent 'gravity-turn' law: u0 = 0.1 x + 0.05 v."""

    def __call__(self, t, x, p):
        return 0.1 * x[0] + 0.05 * x[1]


TWO_PHASE_T0 = 0.3
TWO_PHASE_X0 = np.array([0.2, -0.4])


def free_guess(s):
    return 0.5 * np.sin(3.0 * s)


def two_phase_problem() -> Problem:
    """A non-autonomous two-phase problem exercising Linear, Free, GravityTurn and Constant laws."""
    phases = [
        Phase(
            "push",
            Forced(jnp.asarray(0.0)),
            (Linear(0.2, -0.1), Free(guess=free_guess, lower=-2.0, upper=2.0)),
            duration=1.2,
        ),
        Phase(
            "glide",
            Forced(jnp.asarray(0.2)),
            (GravityTurn(angle=StateAngle()), Constant(0.05)),
            duration=0.8,
            duration_bounds=(0.1, 5.0),
        ),
    ]

    def equality(b):
        return jnp.concatenate(
            [b.x_start[0] - jnp.asarray(TWO_PHASE_X0), jnp.atleast_1d(b.x_end[1, 0] - 0.5)]
        )

    def inequality(b):
        return jnp.stack([b.x_end[0, 1] - 2.0, b.p["c"] * b.x_end[1, 1] - 3.0])

    return Problem(
        phases,
        ("x", "v"),
        ("u0", "u1"),
        x0=jnp.asarray(TWO_PHASE_X0),
        objective=lambda b: b.t_end[-1] + b.p["c"] ** 2 + b.x_end[-1, 1] ** 2,
        equality=equality,
        inequality=inequality,
        parameters=(Parameter("k", 1.0, free=False), Parameter("c", 0.7, 0.0, 3.0, scale=2.0)),
        t0=TWO_PHASE_T0,
        state_scale=jnp.array([1.0, 2.0]),
        time_scale=0.5,
    )
