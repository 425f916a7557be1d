"""Loop schedules of ESGRA: the gradient cycles as nested loops, or as one flat loop for batches.

Both run the same pieces of the algorithm in the same order (`_cycle.py`, `_restoration.py`), so they give
the same iterates; only the schedule differs. Under vmap the nested loops (cycles, trials, restoration
iterations, step halvings) run in lockstep: each runs as long as its slowest case, and the Jacobian is
evaluated for the whole batch whenever one case needs it. The flat loop runs the algorithm as one loop in
which every case does at most one constraint evaluation per iteration, whatever stage it is at, and the
re-linearisations are deferred until every active case waits for one, so that one batched Jacobian serves
them all.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import TYPE_CHECKING

import equinox as eqx
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from ._batch import branch, deferred, select
from ._cycle import attempt_end, attempt_restoration, cycle, cycle_end, first_attempt, more_attempts
from ._gram_solver import GramFactor
from ._restoration import (
    Iteration,
    Restoration,
    iteration,
    iteration_end,
    more_trials,
    relinearise,
    relinearising,
    trial_point,
    tried,
)
from ._state import Attempts, State
from ._while import while_running

if TYPE_CHECKING:
    from ._augmented import Augmented
    from ._esgra import ESGRA

__all__ = ["AbstractLoop", "Flat", "Nested"]


class AbstractLoop(eqx.Module):
    """How ESGRA schedules its gradient cycles inside one `lax.while_loop`.

    Arguments:
        batch_axis: the name of the vmap axis when the solve runs vmapped with `axis_name=batch_axis`
            (`stagejax.sweep` sets it). Under vmap a branch on a per-case condition becomes a select
            that computes both sides for every case; with the axis named, the restoration re-evaluates
            the Jacobian (and refactorises), and computes its correction, only at the iterations where
            some case of the batch needs it, and each case keeps its own. None (default): an unbatched solve.

    Raises:
        ValueError: when `batch_axis` is neither None nor a non-empty string.
    """

    batch_axis: str | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.batch_axis is not None and not (isinstance(self.batch_axis, str) and self.batch_axis):
            raise ValueError(
                f"{type(self).__name__}(batch_axis={self.batch_axis!r}) must be None or the name of a vmap "
                "axis (a non-empty string)."
            )

    @abc.abstractmethod
    def run(self, solver: ESGRA, fn: Augmented, lb, ub, state: State) -> State:
        """The final state of the solve from `state` (`ESGRA.init`).

        Arguments:
            solver: the solver, whose `step` and `terminate` the schedule drives.
            fn: the slack-augmented problem.
            lb, ub: the bounds of z.
            state: the initial state.

        Returns:
            The state at which `solver.terminate` says the solve is done.
        """


class Nested(AbstractLoop):
    """The cycles, trial steps, restoration iterations and step halvings as nested loops: the fastest
    schedule for one solve."""

    def run(self, solver, fn, lb, ub, state):
        return while_running(
            lambda s: ~solver.terminate(s)[0], lambda s: solver.step(fn, lb, ub, s), state, lambda s: s.cycle
        )


class Flat(AbstractLoop):
    """One loop in which the solve does at most one constraint evaluation per iteration, whatever stage it
    is at; the same iterates as `Nested`. Under vmap with `batch_axis` named it keeps the cases out of each
    other's way and defers every re-linearisation until each running case waits for one, so that one
    batched Jacobian serves them all; `stagejax.sweep` uses it."""

    def run(self, solver, fn, lb, ub, state):
        axis = self.batch_axis

        def running(q: _Lane):
            done, _ = solver.terminate(q.s)
            # In a batch the loop runs while some case does, on a predicate shared by the batch: a per-case
            # predicate would make vmap select the whole state (Jacobians included) at every iteration,
            # and a finished case is a fixed point of the body anyway.
            if axis is None:
                return ~done
            return lax.psum((~done).astype(jnp.int32), axis) > 0

        body, start = lambda q: _flat_body(fn, solver, lb, ub, q), _flat_start(solver, lb, ub, state)
        # A batch's condition (a psum over the cases) already stops XLA's trip-count analysis, and a
        # per-case counter in it would make the loop's predicate batched (`_while.py`).
        if axis is None:
            lane = while_running(running, body, start, lambda q: q.s.cycle)
        else:
            lane = lax.while_loop(running, body, start)
        return lane.s


class _Lane(eqx.Module):
    """The flat loop's state of one solve."""

    s: State
    a: Attempts  # without jac and factor (the restoration's are the last restoration's)
    r: Restoration
    it: Iteration
    trying: Array  # inside the trial loop of a restoration iteration (else at the start of one)


def _strip(a: Attempts) -> Attempts:
    return dataclasses.replace(a, jac=None, factor=None)


def _flat_start(opts: ESGRA, lb, ub, s: State) -> _Lane:
    c = cycle(opts, lb, ub, s)
    a = first_attempt(s, c)
    r = attempt_restoration(s, c, a)
    it = iteration(opts, lb, ub, r, jnp.asarray(False), compute=False)
    return _Lane(s, _strip(a), r, it, jnp.asarray(False))


def _flat_body(fn: Augmented, opts: ESGRA, lb, ub, lane: _Lane) -> _Lane:
    s, a, r = lane.s, lane.a, lane.r
    axis = opts.batch_axis
    c = cycle(opts, lb, ub, s)
    probe = a.tries < c.probes
    active = ~s.done
    # 1. Re-linearisation at the start of a restoration iteration (deferred in a batch).
    at_start = active & ~lane.trying
    want = at_start & relinearising(r)
    now = deferred(axis, want, active)
    jac, factor = branch(axis, now, lambda: relinearise(fn, opts, lb, ub, r), lambda: (r.jac, r.factor))
    r = eqx.tree_at(lambda q: (q.jac, q.factor), r, (jac, factor))
    # 2. The iteration's correction.
    starting = at_start & (~want | now)
    it = select(starting, iteration(opts, lb, ub, r, now, compute=starting), lane.it)
    trying = lane.trying | starting
    # 3. One trial: the loop's only constraint evaluation.
    evaluating = active & trying & more_trials(r, it)
    k, beta, y = trial_point(lb, ub, r, it)
    it = select(evaluating, tried(it, k, beta, y, fn.constraints(y)), it)
    # 4. The iteration's end.
    ending = active & trying & ~more_trials(r, it)
    r = select(ending, iteration_end(opts, r, it, c.max_steps, c.stall_ratio, probe), r)
    trying = trying & ~ending
    # 5. The trial's end, and the cycle's when it was the last trial.
    restored = ending & r.done
    a = select(restored, _strip(attempt_end(fn, opts, s, c, a, r)), a)
    cycle_over = restored & ~more_attempts(a, c)
    full = eqx.tree_at(lambda q: (q.jac, q.factor), a, (r.jac, r.factor), is_leaf=lambda x: x is None)
    s = branch(axis, cycle_over, lambda: cycle_end(fn, opts, lb, ub, s, c, full, cycle_over), lambda: s)
    # 6. The next restoration: the cycle's next trial, or the next cycle's first. It starts from the cycle's
    # linearisation, whose Jacobian and factorisation the restoration still holds unless it re-linearised
    # (an accepted cycle took the restoration's as its own; its gradient phase may have added a released
    # column, the rank-one part of the factor). The dense parts are copied only when they differ.
    accepted_now = cycle_over & a.accepted
    c = cycle(opts, lb, ub, s)
    a = select(cycle_over, _strip(first_attempt(s, c)), a)
    again = restored & ~s.done
    gf = s.gradient.factor
    copy = again & (r.jacobian_evaluations > 0) & ~accepted_now
    jac, base, scale = branch(
        axis,
        copy,
        lambda: (s.gradient.jac, gf.base, gf.scale),
        lambda: (r.jac, r.factor.base, r.factor.scale),
    )
    start = attempt_restoration(s, c, a)
    gram = gf.gram
    start = eqx.tree_at(
        lambda q: (q.jac, q.factor), start, (jac, GramFactor(gram, base, scale, gf.v, gf.u, gf.denom))
    )
    held = GramFactor(gram, base, scale, r.factor.v, r.factor.u, r.factor.denom)
    r = select(again, start, eqx.tree_at(lambda q: (q.jac, q.factor), r, (jac, held)))
    return _Lane(s, a, r, it, trying)
