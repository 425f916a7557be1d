"""Multiple shooting (Bock and Plitt 1984): each segment integrated with diffrax, all segments at once.

The unknowns are the states at the segment boundaries; each segment is integrated from its start state
with a fixed-step explicit diffrax solver (controls from the phase's laws, free controls piecewise linear
between nodes), and the defect is the integrated end state minus the next segment's start state.
Forward-mode differentiation through the integrator (`diffrax.ForwardMode`) feeds the Jacobian.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from ..problem._simulate import control_values
from ._base import AbstractTranscription


class MultipleShooting(AbstractTranscription):
    """Multiple shooting with `segments` segments per phase, each integrated with `substeps` steps.

    Arguments:
        segments: segments per phase (an integer, or one per phase).
        solver: a diffrax solver (explicit Runge-Kutta; default Tsit5, fifth order).
        substeps: fixed integration steps per segment.
    """

    segments: int | tuple[int, ...] = eqx.field(static=True, default=20)
    solver: diffrax.AbstractSolver = diffrax.Tsit5()
    substeps: int = eqx.field(static=True, default=4)

    def __check_init__(self):
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer; got {self.substeps}.")

    def num_points(self, segments):
        return segments + 1

    def segment_points(self, segments, k):
        return [k, k + 1]

    def rows_per_segment(self, n):
        return n

    def defects(self, problem, i, t_start, duration, X, law_params, p):
        segs = X.shape[0] - 1
        scale = problem.state_scale
        dynamics = problem.phases[i].dynamics
        h = duration / segs

        def field(s, y, args):
            tau0, t0 = args
            t = t0 + h * s
            x = y * scale
            u = control_values(problem, i, law_params, tau0 + s / segs, t, x, p)
            return h * dynamics(t, x, u, p) / scale

        def integrate(tau0, t0, x0):
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(field),
                self.solver,
                t0=0.0,
                t1=1.0,
                dt0=1.0 / self.substeps,
                y0=x0 / scale,
                args=(tau0, t0),
                stepsize_controller=diffrax.ConstantStepSize(),
                adjoint=diffrax.ForwardMode(),
                max_steps=self.substeps + 1,
            )
            return sol.ys[-1]

        taus = jnp.linspace(0.0, 1.0, segs + 1)
        ends = jax.vmap(integrate)(taus[:-1], t_start + duration * taus[:-1], X[:-1])
        return ends - X[1:] / scale
