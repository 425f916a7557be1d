"""Hermite-Simpson collocation (Hargraves and Paris 1987; Enright and Conway 1992).

On each segment of width h with end states x0, x1 and derivatives f0, f1 the Hermite cubic gives the
midpoint state xm = (x0 + x1) / 2 + h (f0 - f1) / 8, and Simpson's rule gives the defect
x1 - x0 - h (f0 + 4 fm + f1) / 6 = 0, fm the derivative at the midpoint. The method is fourth-order
accurate in h. Controls at midpoints follow the phase's laws (free controls: the mean of the two nodes).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..problem._simulate import control_values
from ._base import AbstractTranscription


def _phase_rhs(problem, i, law_params, p):
    dynamics = problem.phases[i].dynamics

    def rhs(tau, t, x):
        u = control_values(problem, i, law_params, tau, t, x, p)
        return dynamics(t, x, u, p)

    return jax.vmap(rhs)


class HermiteSimpson(AbstractTranscription):
    """Hermite-Simpson collocation with `segments` segments per phase.

    Arguments:
        segments: segments per phase (an integer, or one per phase).
        compressed: True (default) keeps only node states as unknowns and computes midpoints from the
            Hermite interpolant (n defects per segment); False also makes the midpoint states unknowns
            (separated form, 2n defects per segment: Simpson and Hermite).
    """

    segments: int | tuple[int, ...] = eqx.field(static=True, default=20)
    compressed: bool = eqx.field(static=True, default=True)

    def num_points(self, segments):
        return segments + 1 if self.compressed else 2 * segments + 1

    def segment_points(self, segments, k):
        return [k, k + 1] if self.compressed else [2 * k, 2 * k + 1, 2 * k + 2]

    def rows_per_segment(self, n):
        return n if self.compressed else 2 * n

    def defects(self, problem, i, t_start, duration, X, law_params, p):
        rhs = _phase_rhs(problem, i, law_params, p)
        scale = problem.state_scale
        if self.compressed:
            segs = X.shape[0] - 1
            taus = jnp.linspace(0.0, 1.0, segs + 1)
            h = duration / segs
            F = rhs(taus, t_start + duration * taus, X)
            xm = 0.5 * (X[:-1] + X[1:]) + h / 8.0 * (F[:-1] - F[1:])
            tau_m = 0.5 * (taus[:-1] + taus[1:])
            Fm = rhs(tau_m, t_start + duration * tau_m, xm)
            return (X[1:] - X[:-1] - h / 6.0 * (F[:-1] + 4.0 * Fm + F[1:])) / scale
        segs = (X.shape[0] - 1) // 2
        taus = jnp.linspace(0.0, 1.0, 2 * segs + 1)
        h = duration / segs
        F = rhs(taus, t_start + duration * taus, X)
        x0, xm, x1 = X[0:-1:2], X[1::2], X[2::2]
        f0, fm, f1 = F[0:-1:2], F[1::2], F[2::2]
        simpson = (x1 - x0 - h / 6.0 * (f0 + 4.0 * fm + f1)) / scale
        hermite = (xm - 0.5 * (x0 + x1) - h / 8.0 * (f0 - f1)) / scale
        return jnp.concatenate([simpson, hermite], axis=1)

    def point_taus(self, segments):
        return np.linspace(0.0, 1.0, self.num_points(segments))
