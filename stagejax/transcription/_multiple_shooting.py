"""Multiple shooting (Bock and Plitt 1984): each segment integrated with diffrax, all segments at once.

The unknowns are the states at the segment boundaries; each segment is integrated from its start state
with a fixed-step explicit diffrax solver (controls from the phase's laws, free controls piecewise linear
between nodes), and the defect is the integrated end state minus the next segment's start state.
Forward-mode differentiation through the integrator (`diffrax.ForwardMode`) feeds the Jacobian.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..problem._controls import controls_at_points
from ._base import AbstractTranscription, eval_dynamics, state_path_states
from ._path import PathPoints


class MultipleShooting(AbstractTranscription):
    """Multiple shooting with `segments` segments per phase, each integrated with `substeps` steps.

    Arguments:
        segments: segments per phase (an integer, or one per phase).
        solver: a diffrax solver (explicit Runge-Kutta; default None: `diffrax.Tsit5()`, fifth order).
        substeps: fixed integration steps per segment.
        path_substeps: enforce the phases' path constraints at the end of every integration step inside
            a segment as well as at the shooting nodes (default False: at the nodes only, where a limit
            can be exceeded in between). The states there come from the same fixed-step integration as
            the defects, so each path row depends on its segment's start state and controls only.
    """

    # The integrals are differentiated in forward mode (diffrax.ForwardMode: the Jacobian's columns are
    # JVPs); diffrax's loop has no reverse-mode rule then.
    reverse_differentiable: ClassVar[bool] = False
    # None rather than a Tsit5 instance: diffrax is imported where the defects are traced, not with stagejax.
    solver: object = None
    substeps: int = eqx.field(static=True, default=4)
    path_substeps: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer; got {self.substeps}.")
        if not isinstance(self.path_substeps, bool):
            raise ValueError(f"path_substeps must be True or False; got {self.path_substeps!r}.")

    def num_points(self, segments):
        return segments + 1

    def segment_points(self, segments, k):
        return [k, k + 1]

    def rows_per_segment(self, n):
        return n

    def path_points(self, segments):
        # The shooting nodes (the last one joins the last segment's block); with path_substeps, the
        # ends of the integration steps inside each segment too, which depend on the segment's start.
        if not self.path_substeps:
            K = self.num_points(segments)
            return PathPoints(
                tuple(float(t) for t in self.point_taus(segments)),
                tuple((j,) for j in range(K)),
                tuple(min(j, segments - 1) for j in range(K)),
            )
        # Point q reads the state at node q // S (its own node, or its segment's start) and the controls
        # from that node's time on.
        S = self.substeps
        K = segments * S + 1
        return PathPoints(
            tuple(q / (segments * S) for q in range(K)),
            tuple((q // S,) for q in range(K)),
            tuple(min(q // S, segments - 1) for q in range(K)),
            tuple((q // S) / segments for q in range(K)),
        )

    def path_states(self, problem, groups, d):
        if not self.path_substeps:
            return state_path_states(problem, d)
        S = self.substeps
        steps = self._integrate(problem, groups, d, every_step=True)  # per phase (S, segments, n)
        taus, ts, xs = [], [], []
        for i in range(len(problem.phases)):
            X = d.states[i]
            segs = X.shape[0] - 1
            inside = jnp.swapaxes(steps[i][: S - 1], 0, 1) * problem.state_scale  # (segments, S - 1, n)
            steps_and_nodes = jnp.concatenate([X[:-1, None], inside], axis=1).reshape(-1, X.shape[1])
            xs.append(jnp.concatenate([steps_and_nodes, X[-1:]]))
            taus.append(jnp.linspace(0.0, 1.0, segs * S + 1))
            ts.append(d.t_start[i] + d.durations[i] * taus[-1])
        us = controls_at_points(problem, d.law_params, taus, ts, xs, d.p)
        return list(zip(ts, xs, us, strict=True))

    def defects(self, problem, groups, d):
        ends = self._integrate(problem, groups, d, every_step=False)
        return [ends[i][-1] - d.states[i][1:] / problem.state_scale for i in range(len(ends))]

    def _integrate(self, problem, groups, d, every_step: bool):
        """Per phase, (steps, segments, n): every segment's scaled state (x / state_scale) at the end of
        each integration step (`every_step`, for the path points) or of the last one only (the defects),
        all segments of every phase integrated by one diffrax solve."""
        # One diffrax solve integrates every segment of every phase at once, in segment-local time
        # s in [0, 1]: the vector field evaluates the controls phase by phase and the dynamics of all
        # segments in one stacked call.
        P = len(problem.phases)
        scale = problem.state_scale
        X = d.states
        segs = [x.shape[0] - 1 for x in X]
        h = [d.durations[i] / segs[i] for i in range(P)]
        tau0 = [jnp.linspace(0.0, 1.0, segs[i] + 1)[:-1] for i in range(P)]
        t0 = [d.t_start[i] + d.durations[i] * tau0[i] for i in range(P)]
        sizes = np.cumsum(segs)[:-1]

        def field(s, y, args):
            xs = jnp.split(y * scale, sizes)
            taus = [tau0[i] + s / segs[i] for i in range(P)]
            ts = [t0[i] + h[i] * s for i in range(P)]
            us = controls_at_points(problem, d.law_params, taus, ts, xs, d.p)
            F = eval_dynamics(problem, groups, ts, xs, us, d.p)
            return jnp.concatenate([h[i] * F[i] for i in range(P)]) / scale

        import diffrax

        y0 = jnp.concatenate([X[i][:-1] for i in range(P)]) / scale
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(field),
            diffrax.Tsit5() if self.solver is None else self.solver,
            t0=0.0,
            t1=1.0,
            dt0=1.0 / self.substeps,
            y0=y0,
            saveat=diffrax.SaveAt(steps=True) if every_step else diffrax.SaveAt(t1=True),
            stepsize_controller=diffrax.ConstantStepSize(),
            adjoint=diffrax.ForwardMode(),
            max_steps=self.substeps + 1,
            throw=False,
        )
        ys = sol.ys[: self.substeps] if every_step else sol.ys
        # An integration diffrax did not complete gives NaN defects, which ESGRA reports as a non-finite
        # evaluation (throw=True would put a host callback into the program, which then cannot be stored).
        ys = ys + jnp.where(sol.result == diffrax.RESULTS.successful, 0.0, jnp.nan)
        return jnp.split(ys, sizes, axis=1)
