"""Continuation on the constraint targets: what a solve does when its first restoration fails.

Far from feasibility, the first restoration's minimum-norm corrections can run variables onto their bounds
and stall there, at a point z1 where P is stationary over the variables left free (docs/solver.md,
Continuation). The continuation then solves a sequence of problems whose constraints are

    g_w(z) = g(z) - (1 - w) g1 = 0,    g1 = g(z1) where the first restoration stopped,

for fractions w of the way from there (w = 0, which z1 satisfies) to the problem itself (w = 1). Each
stage is a whole ESGRA solve, restoration and gradient cycles, started from the end of the last stage
that reached a feasible point. The gradient cycles move every stage to (or toward) the optimum of its
own targets, so the path followed is one of optima with the targets moving, not the minimum-norm flow
toward the final targets, and variables that the first restoration ran onto a bound (a payload at zero)
leave it again where the objective asks. The fraction grows by `first` at the start, doubles after each
stage that reaches a feasible point and halves after each that does not.

A solve whose first restoration succeeds never enters the continuation: its iterates are those of the
solve without it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from ._batch import select
from ._solution import Status
from ._state import State
from ._while import while_running

if TYPE_CHECKING:
    from ._augmented import Augmented
    from ._esgra import ESGRA

__all__ = ["TargetContinuation"]


class TargetContinuation(eqx.Module):
    """Continuation on the constraint targets after a failed first restoration (`_continuation.py`).

    Arguments:
        first: the first fraction of the way to the targets, from the constraint values where the first
            restoration stopped.
        smallest: the continuation gives up when a stage that did not reach a feasible point would need a
            step below this fraction.
        max_stages: at most this many continuation stages (each a whole solve).

    Raises:
        ValueError: unless 0 < smallest <= first <= 1 and max_stages is a positive integer.
    """

    first: float = eqx.field(static=True, default=0.25)
    smallest: float = eqx.field(static=True, default=1.0 / 64.0)
    max_stages: int = eqx.field(static=True, default=32)

    def __check_init__(self):
        if not (0.0 < self.smallest <= self.first <= 1.0):
            raise ValueError(
                f"TargetContinuation(first={self.first!r}, smallest={self.smallest!r}): need "
                "0 < smallest <= first <= 1."
            )
        if not isinstance(self.max_stages, int) or self.max_stages < 1:
            raise ValueError(
                f"TargetContinuation(max_stages={self.max_stages!r}) must be a positive integer."
            )

    def run(self, solver: ESGRA, fn: Augmented, x0, lb, ub) -> tuple[State, Array, Array]:
        """The final state of the solve from x0, continued when the first restoration fails.

        Arguments:
            solver: the ESGRA options.
            fn: the slack-augmented problem.
            x0: (n,) the guess.
            lb, ub: the bounds of z.

        Returns:
            (state, stages, reached): the final state, with counters summed over every stage; the number
            of continuation stages; the fraction of the way from where the first restoration stopped to
            the targets that was reached (1 when the solve needed no continuation or completed it).
        """
        n, axis = fn.n, solver.batch_axis
        start = jnp.clip(x0, lb[:n], ub[:n])

        def stage(shift, x, skip):
            shifted = fn.shifted(shift)
            s = solver.init(shifted, x, lb, ub)
            # A case of a batch that has finished starts done, so that the loops leave it as it is.
            s = eqx.tree_at(lambda s: s.done, s, skip | s.done)
            return solver.loop.run(solver, shifted, lb, ub, s)

        def body(c: _Stages) -> _Stages:
            w_try = jnp.where(c.homotopy, jnp.minimum(1.0, c.w + c.step), 1.0)
            shift = jnp.where(w_try < 1.0, (1.0 - w_try) * c.g0, 0.0)
            s = stage(shift, c.x, c.done)
            ran = ~c.done
            first_failed = ran & ~c.homotopy & (s.status == Status.restoration_failed)
            feasible = ran & c.homotopy & (s.P <= solver.eps_p) & jnp.isfinite(s.f)
            finished = feasible & (w_try >= 1.0)
            halved = 0.5 * c.step
            step = jnp.where(
                first_failed,
                self.first,
                jnp.where(feasible, jnp.minimum(2.0 * c.step, 1.0), jnp.where(c.homotopy, halved, c.step)),
            )
            stages = c.stages + (ran & c.homotopy).astype(c.stages.dtype)
            gave_up = (
                ran
                & c.homotopy
                & ~finished
                & ((~feasible & (halved < self.smallest)) | (stages >= self.max_stages))
            )
            return _Stages(
                # A failed first restoration ends at its lowest P, with g there: the continuation's start.
                x=jnp.where(feasible | first_failed, s.z[:n], c.x),
                w=jnp.where(feasible, w_try, c.w),
                step=step,
                homotopy=c.homotopy | first_failed,
                g0=jnp.where(first_failed, s.g, c.g0),
                # The result is the direct solve's, or the continuation's last stage on the problem itself;
                # a continuation that gives up reports the direct solve's failed first restoration.
                state=select(ran & (~c.homotopy | finished), s, c.state),
                counts=tuple(t + jnp.where(ran, v, 0) for t, v in zip(c.counts, _counters(s), strict=True)),
                stages=stages,
                done=c.done | (ran & ~c.homotopy & ~first_failed) | finished | gave_up,
            )

        shapes = jax.eval_shape(lambda: solver.init(fn, start, lb, ub))
        zero = jnp.asarray(0)
        init = _Stages(
            x=start,
            w=jnp.zeros((), start.dtype),
            step=jnp.ones((), start.dtype),
            homotopy=jnp.asarray(False),
            g0=jnp.zeros((fn.me + fn.mi,), start.dtype),
            state=jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes),
            counts=(zero,) * 4,
            stages=zero,
            done=jnp.asarray(False),
        )
        if axis is None:
            out = while_running(lambda c: ~c.done, body, init, lambda c: c.stages)
        else:
            # A predicate shared by the batch (as the flat loop's): a finished case is a fixed point.
            out = lax.while_loop(lambda c: lax.psum((~c.done).astype(jnp.int32), axis) > 0, body, init)
        state = eqx.tree_at(_counters, out.state, out.counts)
        # Without continuation stages the direct solve restored (a failed first restoration starts them).
        return state, out.stages, jnp.where(out.homotopy, out.w, 1.0).astype(start.dtype)


def _counters(s: State):
    # The counters of a stage's state that the continuation sums over its stages.
    return s.cycle, s.restoration_steps, s.jacobian_evaluations, s.fallbacks


class _Stages(eqx.Module):
    """The continuation's loop state."""

    x: Array  # start of the next stage
    w: Array  # the fraction of the way to the targets that the last feasible stage reached
    step: Array  # the next stage's increment of w
    homotopy: Array  # the direct solve's first restoration failed: the stages are continuation stages
    g0: Array  # g where the direct solve's first restoration stopped
    state: State  # the result so far
    counts: tuple  # `_counters` summed over the stages run
    stages: Array
    done: Array
