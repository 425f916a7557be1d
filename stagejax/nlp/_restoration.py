"""The restoration phase: minimum-norm Gauss-Newton corrections until P = |g|^2 <= eps_P.

The restoration loop holds the only constraint evaluation and the only Jacobian evaluation of the solver
(its first iteration evaluates g(z), its last re-linearises at the solution), so that each is compiled
once; the step rule's trial points are evaluated by restorations that stop after that first evaluation.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import equinox as eqx
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array

from ._batch import branch
from ._bounds import at_bounds, max_step, move
from ._gram_solver import GramFactor, factorize
from ._jacobian import BlockJacobian, rmatvec
from ._while import while_running

if TYPE_CHECKING:
    from ._augmented import Augmented
    from ._esgra import ESGRA

__all__ = [
    "Iteration",
    "Restoration",
    "iteration",
    "iteration_end",
    "more_trials",
    "relinearise",
    "relinearising",
    "restoration_start",
    "restore",
    "trial_point",
    "tried",
]

# Halvings of the restoration step before a restoration iteration counts as having failed to decrease P.
_MAX_BETA_HALVINGS = 30


class Restoration(eqx.Module):
    """State of one restoration."""

    # iterate
    z: Array
    g: Array
    P: Array
    evaluated: Array  # g, P are the constraints at z (False until the first iteration evaluates them)
    # frozen linearisation
    jac: Array | BlockJacobian
    factor: GramFactor
    free: Array
    fresh: Array  # jac was evaluated at z
    refresh: Array  # re-evaluate jac and refactor before the next correction
    # bookkeeping
    steps: Array
    stall: Array
    jacobian_evaluations: Array
    done: Array
    ok: Array


def restoration_start(z, jac, factor, free, refresh) -> Restoration:
    """A restoration from z with a given linearisation (g(z) is evaluated by its first iteration)."""
    m = jac.shape[0]
    return Restoration(
        z=z,
        g=jnp.zeros((m,), z.dtype),
        P=jnp.asarray(jnp.inf, z.dtype),
        evaluated=jnp.asarray(False),
        jac=jac,
        factor=factor,
        free=free,
        fresh=jnp.asarray(False),
        refresh=jnp.asarray(refresh),
        steps=jnp.asarray(0),
        stall=jnp.asarray(0),
        jacobian_evaluations=jnp.asarray(0),
        done=jnp.asarray(False),
        ok=jnp.asarray(False),
    )


class Iteration(eqx.Module):
    """One restoration iteration after its (re-)linearisation: the correction and its step halving."""

    # the correction
    dz: Array
    block: Array  # free variables that the correction pushes out through a bound
    t_max: Array
    j: Array
    bound_j: Array
    # what the iteration does
    stepping: Array  # g is known at z: take a correction step (else only evaluate g(z))
    finishing: Array  # P <= eps_P already: only re-linearise at the solution
    relinearising: Array
    fresh: Array
    # trial loop: beta = beta0, beta0 / 2, ... until P decreases
    k: Array
    beta: Array
    y: Array
    gy: Array
    Py: Array
    started: Array


def relinearising(s: Restoration):
    """Whether the next iteration re-evaluates the Jacobian and refactorises."""
    return s.refresh & s.evaluated


def _finishing(opts: ESGRA, s: Restoration):
    return s.evaluated & (s.P <= opts.eps_p)


def relinearise(fn: Augmented, opts: ESGRA, lb, ub, s: Restoration):
    """Jacobian at s.z and its factorisation (at the solution: over the variables not at a bound, for the
    gradient phase)."""
    lo, hi = at_bounds(s.z, lb, ub, fn.n)
    jac = fn.jacobian(s.z)
    free = jnp.where(_finishing(opts, s), ~(lo | hi), s.free)
    return jac, factorize(jac, free, opts.ridge, fn.gram, fn.structure)


def iteration(opts: ESGRA, lb, ub, s: Restoration, relinearised, compute=True, transposed=None) -> Iteration:
    """The correction dz = -A_F^T (A_F A_F^T)^{-1} g at s.z with s's linearisation (none in the iteration
    that only evaluates g: the first, and every step-rule probe); `compute` masks the cases that start an
    iteration now (a batched solve computes the correction only when some case needs it). `transposed(y)`
    computes A^T y (default: with s.jac)."""
    finishing = _finishing(opts, s)
    stepping = s.evaluated & ~finishing
    lo, hi = at_bounds(s.z, lb, ub)
    transposed = (lambda y: rmatvec(s.jac, y)) if transposed is None else transposed

    def correction():
        return -transposed(s.factor.solve(s.g)) * s.free

    dz = branch(opts.batch_axis, stepping & compute, correction, lambda: jnp.zeros_like(s.z))
    block = s.free & ((lo & (dz < 0)) | (hi & (dz > 0)))
    t_max, j, bound_j = max_step(s.z, dz, lb, ub, s.free)
    return Iteration(
        dz=dz,
        block=block,
        t_max=t_max,
        j=j,
        bound_j=bound_j,
        stepping=stepping,
        finishing=finishing,
        relinearising=relinearised,
        fresh=s.fresh | relinearised,
        k=jnp.asarray(0),
        beta=jnp.minimum(1.0, t_max),
        y=s.z,
        gy=s.g,
        Py=s.P,
        started=jnp.asarray(False),
    )


def _not_decreased(Py, P):
    return ~(jnp.isfinite(Py) & (Py < P))


def more_trials(s: Restoration, it: Iteration):
    """Whether the iteration tries (another) beta: one trial when it only evaluates g(z), none when it
    only re-linearises or its step is blocked, halvings while P does not decrease."""
    blocked = jnp.any(it.block)
    halving = it.stepping & ~blocked & (it.k < _MAX_BETA_HALVINGS) & _not_decreased(it.Py, s.P)
    return ~it.finishing & ~(blocked & it.stepping) & (~it.started | halving)


def trial_point(lb, ub, s: Restoration, it: Iteration):
    """(k, beta, y) of the next trial."""
    k = jnp.where(it.started, it.k + 1, it.k)
    beta = jnp.where(it.started, 0.5 * it.beta, it.beta)
    return k, beta, move(s.z, it.dz, beta, it.t_max, it.j, it.bound_j, lb, ub)


def tried(it: Iteration, k, beta, y, gy) -> Iteration:
    """The iteration after a trial at y = z + beta dz with constraints gy."""
    return eqx.tree_at(
        lambda i: (i.k, i.beta, i.y, i.gy, i.Py, i.started),
        it,
        (k, beta, y, gy, jnp.dot(gy, gy), jnp.asarray(True)),
    )


def iteration_end(opts: ESGRA, s: Restoration, it: Iteration, max_steps, stall_ratio, probe) -> Restoration:
    """The restoration after an iteration whose trials are over (s carries the iteration's linearisation)."""
    blocked = jnp.any(it.block)
    stepping = it.stepping
    first = ~s.evaluated  # g(z) is now known; no step was taken
    decreased = stepping & ~blocked & ~_not_decreased(it.Py, s.P)
    capped = decreased & (it.beta >= it.t_max)
    new_free = s.free & ~it.block & ~(capped & (jnp.arange(s.z.shape[0]) == it.j))
    halved = decreased & (it.Py <= stall_ratio * s.P)
    stall = jnp.where(stepping, jnp.where(halved, 0, jnp.where(blocked, s.stall, s.stall + 1)), s.stall)
    failed = stepping & ((~blocked & ~decreased & it.fresh) | (stall >= opts.stall_limit))
    new_P = jnp.where(decreased | first, it.Py, s.P)
    new_fresh = it.fresh & ~decreased
    converged = new_P <= opts.eps_p
    steps = s.steps + stepping.astype(s.steps.dtype)
    refresh = jnp.where(
        stepping,
        blocked | capped | (~decreased) | (it.Py > opts.jacobian_refresh * s.P),
        s.refresh & ~it.relinearising,
    )
    return Restoration(
        z=jnp.where(decreased, it.y, s.z),
        g=jnp.where(decreased | first, it.gy, s.g),
        P=new_P,
        evaluated=jnp.asarray(True),
        jac=s.jac,
        factor=s.factor,
        free=new_free,
        fresh=new_fresh,
        # A converged restoration re-linearises once more at its final point before it stops.
        refresh=refresh | (converged & ~new_fresh),
        steps=steps,
        stall=stall,
        jacobian_evaluations=s.jacobian_evaluations + it.relinearising.astype(s.steps.dtype),
        done=probe | jnp.where(converged, new_fresh, failed | (steps >= max_steps) | ~jnp.isfinite(new_P)),
        ok=converged & new_fresh,
    )


def restore(
    fn: Augmented, opts: ESGRA, lb, ub, start: Restoration, max_steps, stall_ratio, probe, borrowed=None
):
    """Drive P = |g|^2 below eps_P by corrections dz = -beta A_F^T (A_F A_F^T)^{-1} g, from `start`
    (`restoration_start`).

    beta starts at 1 (capped so that z stays in the box) and is halved until P decreases. Variables held by
    the caller stay held; a free variable that a correction would push out through its bound becomes held
    for the rest of this restoration. The Jacobian stays frozen while P falls at least by
    `jacobian_refresh` per step. The restoration fails when P has not fallen below `stall_ratio` P in
    `stall_limit` consecutive iterations, when P cannot be decreased even with a fresh Jacobian, or after
    `max_steps` iterations. A restoration that succeeds ends with the Jacobian evaluated at its final point
    and factorised over the variables not at a bound there, which the next gradient phase uses. With
    `probe` it stops after its first evaluation of g.

    With `borrowed` (the Jacobian of the caller's linearisation, which `start.factor` factorises),
    `start.jac` is only a buffer of the same shape for the restoration's own Jacobian: until the restoration
    first re-linearises, its corrections read `borrowed`. The caller's Jacobian is then not copied into the
    loop's state at every restoration (an m x N copy, as costly as the correction itself).
    """

    def body(s: Restoration) -> Restoration:
        now = relinearising(s)
        jac, factor = branch(
            opts.batch_axis, now, lambda: relinearise(fn, opts, lb, ub, s), lambda: (s.jac, s.factor)
        )
        s = eqx.tree_at(lambda r: (r.jac, r.factor), s, (jac, factor))
        transposed = None
        if borrowed is not None:
            own = s.jacobian_evaluations + now.astype(s.jacobian_evaluations.dtype) > 0

            def transposed(y):
                return lax.cond(own, lambda: rmatvec(s.jac, y), lambda: rmatvec(borrowed, y))

        it = iteration(opts, lb, ub, s, now, transposed=transposed)

        def trial(it):
            k, beta, y = trial_point(lb, ub, s, it)
            return tried(it, k, beta, y, fn.constraints(y))

        it = lax.while_loop(lambda it: more_trials(s, it), trial, it)
        return iteration_end(opts, s, it, max_steps, stall_ratio, probe)

    return while_running(lambda s: ~s.done, body, start, lambda s: s.steps)
