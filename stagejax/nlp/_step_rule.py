"""Step rules of the gradient phase: the trial step sizes alpha of a cycle along its direction.

Every rule starts from the same first trial step (`first_trial`, docs/solver.md, "Step size of the
gradient phase"); a trial is accepted when its restoration succeeds with a lower F = f + lambda^T c.
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING

import equinox as eqx
import jax.numpy as jnp

from ._bounds import at_bounds, max_step, move
from ._state import GradientPhase, State

if TYPE_CHECKING:
    from ._esgra import ESGRA

__all__ = ["FIRST_STEP_CAP", "AbstractStepRule", "BacktrackingStep", "QuadraticStep", "first_trial"]

# The largest first trial step, in units of the step of a unit-curvature model of F (alpha = 1, the
# curvature of a problem scaled to order one): from 100, the default max_restorations = 10 halvings reach
# alpha ~ 0.1, below that step. A cap of 1 binds on ordinary starts too (Goddard's rocket: 180 cycles
# instead of 107); 100 binds only near an optimum.
FIRST_STEP_CAP = 100.0


def first_trial(opts: ESGRA, s: State, lb, ub):
    """First trial step size of the cycle from s, the largest step the bounds allow and the move it defines.

    The first cycle takes the step whose first-order decrease of f is `first_step_fraction` |f|, but at
    most `FIRST_STEP_CAP`; later cycles twice the last accepted step, a quasi-Newton scaled direction
    alpha = 1 and the retry of a failed cycle its direction's `fallback_step`; the first restoration is a
    cycle with a zero step.
    """
    gp = s.gradient
    # A free variable within the at-bound tolerance of the bound it moves toward (a slack the restoration
    # left ~1e-13 above 0: slacks are held only within a few ulps) does not cut the step: `move` clips it
    # onto that bound, a change below the tolerance (docs/solver.md, "Close counts as on").
    lo, hi = at_bounds(s.z, lb, ub)
    edge = (lo & (gp.direction > 0)) | (hi & (gp.direction < 0))
    t_max, j, bound_j = max_step(s.z, -gp.direction, lb, ub, gp.free & ~edge)

    def moved(alpha):
        return move(s.z, -gp.direction, alpha, t_max, j, bound_j, lb, ub)

    decrease_rate = -gp.slope
    # |f| sets the scale of the first step; at f = 0 (or within round-off of it) there is none, and the
    # problem's own unit (ESGRA expects magnitudes of order 1) stands in for it.
    f_scale = jnp.where(jnp.abs(s.f) > jnp.finfo(s.z.dtype).eps, jnp.abs(s.f), 1.0)
    # At most FIRST_STEP_CAP: near an optimum (a warm start) the |f| rule divides 1 % of |f| by a slope of
    # ~Q and asks for a step that grows without bound as Q -> 0 (docs/solver.md).
    first = jnp.minimum(opts.first_step_fraction * f_scale / decrease_rate, FIRST_STEP_CAP)
    alpha = jnp.where(s.cycle == 0, first, 2.0 * s.alpha)
    alpha = jnp.where(gp.newton, 1.0, alpha)
    alpha = jnp.where(gp.fallback, jnp.where(gp.fallback_step > 0, gp.fallback_step, first), alpha)
    alpha = jnp.minimum(alpha, t_max)
    return jnp.where(s.initial, 0.0, alpha), t_max, moved


class AbstractStepRule(eqx.Module):
    """How a gradient cycle chooses its trial steps after the first."""

    @abc.abstractmethod
    def probes(self) -> int:
        """The number of trial points at which F is evaluated, unrestored, before the first restoration."""

    def next_trial(self, gp: GradientPhase, F_old, F_new, alpha, t_max, probe, accepted):
        """The step size of the next trial.

        Arguments:
            gp: the cycle's gradient phase.
            F_old: F at the cycle's start.
            F_new: F at the trial (unrestored for a probe, restored otherwise).
            alpha: the trial's step size.
            t_max: the largest step the bounds allow.
            probe: whether the trial was a probe.
            accepted: whether the trial was accepted.

        Returns:
            The next step size: after a rejected trial, half the last.
        """
        return jnp.where(accepted, alpha, 0.5 * alpha)


class BacktrackingStep(AbstractStepRule):
    """The first trial step itself, halved until restoration succeeds with a lower F."""

    def probes(self) -> int:
        return 0


class QuadraticStep(AbstractStepRule):
    """Two quadratic interpolations of F along the direction before the first restoration, then halving.

    F = f + lambda^T g (lambda frozen) is evaluated at two trial steps, each the minimiser of the quadratic
    through F(0), F'(0) and F at the previous one (docs/solver.md). The probes go through the
    restoration's own constraint evaluation (a restoration that stops after evaluating g), so that the
    program holds one copy of the constraints.
    """

    def probes(self) -> int:
        return 2

    def next_trial(self, gp, F_old, F_new, alpha, t_max, probe, accepted):
        halved = super().next_trial(gp, F_old, F_new, alpha, t_max, probe, accepted)
        return jnp.where(probe, _interpolated(gp, F_old, F_new, alpha, t_max), halved)


def _interpolated(gp: GradientPhase, F0, Ft, alpha, t_max):
    """The minimiser of the quadratic through F(0), F'(0) and F(alpha), kept within [0.1, 10] alpha."""
    curvature = Ft - F0 - gp.slope * alpha
    new = jnp.where(curvature > 0, -gp.slope * alpha**2 / (2 * curvature), 4.0 * alpha)
    new = jnp.clip(new, 0.1 * alpha, 10.0 * alpha)
    new = jnp.where(jnp.isfinite(Ft), new, 0.1 * alpha)
    return jnp.minimum(new, t_max)
