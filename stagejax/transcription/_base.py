"""What a transcription declares, and the pieces every transcription shares.

A transcription says how many state points a phase of s segments has (`num_points`), which of them the
defects of a segment read (`segment_points`), how many defect rows a segment has (`rows_per_segment`),
the defects themselves, and where path constraints are enforced (`path_points`, `path_states`). The
decision vector and row layout built from these is transcription/_grid.py; the Jacobian's sparsity,
transcription/_colouring.py; the NLP, transcription/_transcribed.py.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..problem._controls import controls_at_points
from ..problem._pointwise import pointwise
from ..problem._problem import Problem, at_points_by_group
from ._grid import Decoded
from ._path import PathPoints


class AbstractTranscription(eqx.Module):
    """A way to turn the dynamics of each phase into algebraic defects on a mesh.

    Arguments:
        segments: segments per phase (an integer, or one per phase).
    """

    segments: int | tuple[int, ...] = eqx.field(static=True, default=20)
    # Whether the defects can be differentiated in reverse mode (jax.grad, jax.vjp): what the envelope
    # sensitivities (stagejax.sweeps.lagrangian_gradient, which then uses forward mode) and the implicit
    # adjoint (which needs it) ask.
    reverse_differentiable: ClassVar[bool] = True

    def segments_per_phase(self, num_phases: int) -> tuple[int, ...]:
        """Segment count of every phase.

        Raises:
            ValueError: if a count is not a positive integer or the tuple has the wrong length.
        """
        segs = (self.segments,) * num_phases if isinstance(self.segments, int) else tuple(self.segments)
        if len(segs) != num_phases:
            raise ValueError(
                f"segments has {len(segs)} entries but the problem has {num_phases} phases; give one "
                f"count per phase or a single integer."
            )
        for s in segs:
            if not isinstance(s, int | np.integer) or s < 1:
                raise ValueError(f"segments must be positive integers (>= 1); got {self.segments}.")
        return segs

    def point_taus(self, segments: int) -> np.ndarray:
        """Normalised times of the state points: uniform on [0, 1] (nodes; separated collocation adds the
        midpoints, which are uniform too)."""
        return np.linspace(0.0, 1.0, self.num_points(segments))

    @abc.abstractmethod
    def num_points(self, segments: int) -> int:
        """Number of state points of a phase with this many segments."""

    @abc.abstractmethod
    def segment_points(self, segments: int, k: int) -> list[int]:
        """Indices of the state points that the defects of segment k depend on."""

    @abc.abstractmethod
    def rows_per_segment(self, n: int) -> int:
        """Number of defect rows of one segment."""

    @abc.abstractmethod
    def defects(self, problem: Problem, groups, d: Decoded) -> list[Array]:
        """Scaled defects of every phase, each of shape (segments, rows_per_segment)."""

    @abc.abstractmethod
    def path_points(self, segments: int) -> PathPoints:
        """Where a phase's path constraints are enforced, and what each point depends on."""

    @abc.abstractmethod
    def path_states(self, problem: Problem, groups, d: Decoded) -> list[tuple[Array, Array, Array]]:
        """Per phase, the times (K,), states (K, n) and controls (K, m) at the path points."""


def state_path_states(problem: Problem, d: Decoded) -> list[tuple[Array, Array, Array]]:
    """Per phase, the times (K,), states (K, n) and controls (K, m) at every one of its K state points."""
    P = len(problem.phases)
    taus = [jnp.linspace(0.0, 1.0, d.states[i].shape[0]) for i in range(P)]
    ts = [d.t_start[i] + d.durations[i] * taus[i] for i in range(P)]
    us = controls_at_points(problem, d.law_params, taus, ts, d.states, d.p)
    return [(ts[i], d.states[i], us[i]) for i in range(P)]


def eval_dynamics(problem: Problem, groups, ts: list, xs: list, us: list, p: dict) -> list:
    """Dynamics at many points of every phase: per phase, times (k,), states (k, n), controls (k, m).

    Large dynamics are differentiated point by point (`stagejax.problem._pointwise.pointwise`)."""
    return at_points_by_group(problem, groups, lambda dyn, t, x, u: pointwise(dyn, t, x, u, p), ts, xs, us)
