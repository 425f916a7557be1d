"""Hermite-Simpson collocation (Hargraves and Paris 1987; Enright and Conway 1992).

On each segment of width h with end states x0, x1 and derivatives f0, f1 the Hermite cubic gives the
midpoint state xm = (x0 + x1) / 2 + h (f0 - f1) / 8, and Simpson's rule gives the defect
x1 - x0 - h (f0 + 4 fm + f1) / 6 = 0, fm the derivative at the midpoint. The method is fourth-order
accurate in h. Controls at midpoints follow the phase's laws (free controls: the mean of the two nodes).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..problem._controls import controls_at_points
from ._base import AbstractTranscription, eval_dynamics, state_path_states
from ._path import PathPoints


class HermiteSimpson(AbstractTranscription):
    """Hermite-Simpson collocation with `segments` segments per phase.

    Arguments:
        segments: segments per phase (an integer, or one per phase).
        compressed: True (default) keeps only node states as unknowns and computes midpoints from the
            Hermite interpolant (n defects per segment); False also makes the midpoint states unknowns
            (separated form, 2n defects per segment: Simpson and Hermite).
    """

    compressed: bool = eqx.field(static=True, default=True)

    def num_points(self, segments):
        return segments + 1 if self.compressed else 2 * segments + 1

    def segment_points(self, segments, k):
        return [k, k + 1] if self.compressed else [2 * k, 2 * k + 1, 2 * k + 2]

    def rows_per_segment(self, n):
        return n if self.compressed else 2 * n

    def defects(self, problem, groups, d):
        P = len(problem.phases)
        scale = problem.state_scale
        X = d.states
        segs = [(x.shape[0] - 1) if self.compressed else (x.shape[0] - 1) // 2 for x in X]
        h = [d.durations[i] / segs[i] for i in range(P)]
        taus, ts, us, F = _at_state_points(problem, groups, d)
        if not self.compressed:
            out = []
            for i in range(P):
                x0, xm, x1 = X[i][0:-1:2], X[i][1::2], X[i][2::2]
                f0, fm, f1 = F[i][0:-1:2], F[i][1::2], F[i][2::2]
                simpson = (x1 - x0 - h[i] / 6.0 * (f0 + 4.0 * fm + f1)) / scale
                hermite = (xm - 0.5 * (x0 + x1) - h[i] / 8.0 * (f0 - f1)) / scale
                out.append(jnp.concatenate([simpson, hermite], axis=1))
            return out
        t_m, xm, u_m = _midpoints(problem, d, taus, F)
        Fm = eval_dynamics(problem, groups, t_m, xm, u_m, d.p)
        return [
            (X[i][1:] - X[i][:-1] - h[i] / 6.0 * (F[i][:-1] + 4.0 * Fm[i] + F[i][1:])) / scale
            for i in range(P)
        ]

    def path_points(self, segments):
        # Nodes and midpoints in time order; a compressed midpoint's state is the Hermite interpolant of
        # its segment's two nodes.
        K = 2 * segments + 1
        states = [(q // 2,) if q % 2 == 0 else (q // 2, q // 2 + 1) for q in range(K)]
        if not self.compressed:
            states = [(q,) for q in range(K)]
        return PathPoints(
            tuple(float(t) for t in np.linspace(0.0, 1.0, K)),
            tuple(states),
            tuple(min(q // 2, segments - 1) for q in range(K)),
        )

    def path_states(self, problem, groups, d):
        if not self.compressed:
            return state_path_states(problem, d)
        taus, ts, us, F = _at_state_points(problem, groups, d)
        t_m, xm, u_m = _midpoints(problem, d, taus, F)
        X = d.states
        return [
            tuple(_interleave(a, b) for a, b in ((ts[i], t_m[i]), (X[i], xm[i]), (us[i], u_m[i])))
            for i in range(len(X))
        ]


def _at_state_points(problem, groups, d):
    """Per phase, the normalised times, times, controls and state derivatives at its state points."""
    P = len(problem.phases)
    taus = [jnp.linspace(0.0, 1.0, d.states[i].shape[0]) for i in range(P)]
    ts = [d.t_start[i] + d.durations[i] * taus[i] for i in range(P)]
    us = controls_at_points(problem, d.law_params, taus, ts, d.states, d.p)
    return taus, ts, us, eval_dynamics(problem, groups, ts, d.states, us, d.p)


def _midpoints(problem, d, taus, F):
    """Compressed form: per phase, the segment midpoints' times, Hermite-interpolated states (the module
    docstring's xm) and controls, from the nodes' normalised times and derivatives F."""
    P = len(problem.phases)
    X = d.states
    h = [d.durations[i] / (X[i].shape[0] - 1) for i in range(P)]
    xm = [0.5 * (X[i][:-1] + X[i][1:]) + h[i] / 8.0 * (F[i][:-1] - F[i][1:]) for i in range(P)]
    tau_m = [0.5 * (taus[i][:-1] + taus[i][1:]) for i in range(P)]
    t_m = [d.t_start[i] + d.durations[i] * tau_m[i] for i in range(P)]
    return t_m, xm, controls_at_points(problem, d.law_params, tau_m, t_m, xm, d.p)


def _interleave(nodes, mids):
    """Node values (s + 1, ...) and midpoint values (s, ...) in time order (2 s + 1, ...)."""
    both = jnp.stack([nodes[:-1], mids], axis=1).reshape((-1,) + nodes.shape[1:])
    return jnp.concatenate([both, nodes[-1:]])
