"""The pieces of one gradient cycle, shared by the nested and the flat loop schedules.

A cycle derives its first trial step from its start (`cycle`), tries steps along its direction, each
followed by a restoration (`attempt_restoration`, `attempt_end`), and ends with the acceptance, the new
gradient phase, the status and the history (`cycle_end`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax import lax

from ._augmented import violation
from ._batch import branch, select
from ._gradient import fallback, finite_gradient, gradient_phase
from ._restoration import Restoration, restoration_start
from ._solution import History, Status
from ._state import Attempts, Cycle, State
from ._step_rule import first_trial

if TYPE_CHECKING:
    from ._augmented import Augmented
    from ._esgra import ESGRA

__all__ = ["attempt_end", "attempt_restoration", "cycle", "cycle_end", "first_attempt", "more_attempts"]


def cycle(opts: ESGRA, lb, ub, s: State) -> Cycle:
    """What the cycle from s derives from its start."""
    gp = s.gradient
    alpha0, t_max, moved = first_trial(opts, s, lb, ub)
    return Cycle(
        alpha0=alpha0,
        t_max=t_max,
        move=moved,
        F_old=s.f + jnp.dot(gp.lam, s.g),
        probes=jnp.where(s.initial, 0, opts.step_rule.probes()),
        max_steps=jnp.where(s.initial, opts.max_initial_restoration_steps, opts.max_restoration_steps),
        max_tries=jnp.where(s.initial, 1, opts.max_restorations),
        # Inside a cycle a restoration that does not halve P is crawling and the step is better halved
        # (docs/solver.md); far from feasibility damped Gauss-Newton steps legitimately reduce P by less, so
        # the first restoration only stalls when P falls by less than 10 %.
        stall_ratio=jnp.where(s.initial, 0.9, 0.5),
    )


def first_attempt(s: State, c: Cycle) -> Attempts:
    """The cycle's attempts before its first trial."""
    zero = jnp.asarray(0)
    no = jnp.asarray(False)
    gp = s.gradient
    return Attempts(zero, c.alpha0, no, no, no, s.z, s.g, s.P, gp.jac, gp.factor, zero, zero)


def more_attempts(a: Attempts, c: Cycle):
    """Whether the cycle tries another step."""
    return ~a.accepted & (a.tries < c.probes + c.max_tries)


def attempt_restoration(s: State, c: Cycle, a: Attempts) -> Restoration:
    """The restoration of the next trial: from the gradient step of size a.alpha, with the cycle's
    linearisation (the first restoration re-linearises at its first step)."""
    gp = s.gradient
    return restoration_start(c.move(a.alpha), gp.jac, gp.factor, gp.free, s.initial)


def attempt_end(fn: Augmented, opts: ESGRA, s: State, c: Cycle, a: Attempts, rs: Restoration) -> Attempts:
    """The attempts after the restoration `rs` of the trial a.alpha."""
    gp = s.gradient
    probe = a.tries < c.probes
    # Acceptance compares F = f + lambda^T g (lambda of this cycle) rather than f: both points satisfy
    # P <= eps_P, but the residual violation shifts f by about lambda^T g, which near the optimum is as
    # large as the decrease, so an f test would accept steps that only trade feasibility (docs/solver.md).
    # For a probe, F_new is F at the unrestored trial point.
    F_new = fn.objective(rs.z) + jnp.dot(gp.lam, rs.g)
    ok = ~probe & rs.ok & jnp.isfinite(F_new) & (s.initial | (F_new < c.F_old))
    return Attempts(
        a.tries + 1,
        opts.step_rule.next_trial(gp, c.F_old, F_new, a.alpha, c.t_max, probe, ok),
        ok,
        rs.ok,
        a.restored_any | (~probe & rs.ok),
        rs.z,
        rs.g,
        rs.P,
        rs.jac,
        rs.factor,
        a.steps + rs.steps,
        a.jacobian_evaluations + rs.jacobian_evaluations,
    )


def _step_memory(s: State, c: Cycle, a: Attempts):
    """The step size that the next cycle's first trial doubles, after the accepted step a.alpha.

    A step cut short by a bound (a variable reaching it, which the next gradient phase then holds) says
    nothing of the curvature along the next direction, and a memory of that cut step (often ~1e-7) made the
    next cycles climb back by at most 10x per probe (docs/solver.md, "Step size of the gradient phase"): the
    memory keeps the last step the bounds did not cut, where there is one.
    """
    cut = (a.alpha >= c.t_max) & jnp.isfinite(s.alpha)
    return jnp.where(cut, s.alpha, a.alpha)


def _record(history: History, k, P, Q, f, violation, alpha) -> History:
    # Dynamic updates of one entry (an `.at[k].set` is a scatter, which XLA's CPU backend makes a loop).
    def put(a, v):
        return lax.dynamic_update_index_in_dim(a, jnp.asarray(v, a.dtype), k, 0)

    return History(
        P=put(history.P, P),
        Q=put(history.Q, Q),
        f=put(history.f, f),
        violation=put(history.violation, violation),
        alpha=put(history.alpha, alpha),
    )


def _status(s: State, a: Attempts, accepted, retry, finite, converged) -> Status:
    # The first restoration evaluates the constraints at the guess first and never accepts a point
    # whose P is not below that value, so a non-finite P where it failed is the guess's own.
    guess_nonfinite = ~jnp.isfinite(a.P) | ~jnp.isfinite(s.f)
    first_failed = Status.where(
        a.restored,
        Status.nonfinite,
        Status.where(guess_nonfinite, Status.nonfinite_guess, Status.restoration_failed),
    )
    step_failed = Status.where(a.restored_any, Status.step_failed, Status.step_restoration_failed)
    running = Status.where(converged, Status.converged, Status.max_cycles)
    return Status.where(
        ~accepted & ~retry,
        Status.where(s.initial, first_failed, step_failed),
        Status.where(~finite, Status.nonfinite, running),
    )


def cycle_end(fn: Augmented, opts: ESGRA, lb, ub, s: State, c: Cycle, a: Attempts, compute=True) -> State:
    """The state after a cycle's last trial: acceptance, the new gradient phase, status and history.
    `compute` masks the cases that end a cycle now (a batched solve computes the gradient phase only when
    some case needs it)."""
    gp = s.gradient
    tries = a.tries - c.probes
    accepted = a.accepted
    # A failed first restoration reports where it got to (the guess itself has never been evaluated).
    moved = accepted | s.initial
    z = jnp.where(moved, a.z, s.z)
    g = jnp.where(moved, a.g, s.g)
    P = jnp.where(moved, a.P, s.P)
    f = fn.objective(z)
    # The accepted restoration ended with the Jacobian at z and its factorisation; a rejected cycle keeps
    # the old gradient phase (below), so only an accepted one needs the new.
    # A direction along which no step was accepted is not yet a failure: the cycle is retried once from
    # the same point along the projected gradient (`fallback`); only when that fails too does the solve stop.
    retry = ~accepted & ~s.initial & ~gp.fallback & (opts.fallback is not None)
    # The choice between the two is the branch's alone (a select after it would pass over the Jacobian
    # again); a case of a batch that is accepted but masked by `compute` keeps gp, as retry is False for it.
    new_gp = branch(
        opts.batch_axis,
        accepted & compute,
        lambda: gradient_phase(fn, opts, z, a.jac, a.factor, lb, ub, gp),
        lambda: select(retry, fallback(opts, gp), gp),
    )

    cycle = s.cycle + (accepted & ~s.initial).astype(s.cycle.dtype)
    finite = jnp.isfinite(f) & finite_gradient(new_gp)
    converged = (P <= opts.eps_p) & (new_gp.Q <= opts.eps_q) & ~new_gp.released
    status = _status(s, a, accepted, retry, finite, converged)
    done = (~accepted & ~retry) | ~finite | converged | (cycle >= opts.max_cycles)
    recorded = _record(
        s.history, cycle, P, new_gp.Q, f, violation(fn, z, g), jnp.where(s.initial, jnp.nan, a.alpha)
    )
    history = select(accepted, recorded, s.history)
    if opts.verbose:
        jax.debug.print(
            "ESGRA cycle {k}: f = {f:.12e}  P = {P:.3e}  Q = {Q:.3e}  alpha = {al:.3e}  tries = {t}  "
            "restoration steps = {r}  free = {nf}",
            k=cycle,
            f=f,
            P=P,
            Q=new_gp.Q,
            al=a.alpha,
            t=tries,
            r=a.steps,
            nf=jnp.sum(new_gp.free),
            ordered=True,
        )
    return State(
        z=z,
        f=f,
        g=g,
        P=P,
        gradient=new_gp,
        alpha=jnp.where(accepted & ~s.initial, _step_memory(s, c, a), s.alpha),
        initial=jnp.asarray(False),
        cycle=cycle,
        restoration_steps=s.restoration_steps + a.steps,
        jacobian_evaluations=s.jacobian_evaluations + a.jacobian_evaluations,
        fallbacks=s.fallbacks + retry.astype(s.fallbacks.dtype),
        # A rejected trial halved alpha for the next one: the last tried was twice the final value.
        step=jnp.where(s.initial, jnp.nan, jnp.where(accepted, a.alpha, 2.0 * a.alpha)),
        step_limit=jnp.where(s.initial, jnp.nan, c.t_max),
        done=done,
        status=status,
        history=history,
    )
