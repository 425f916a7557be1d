"""ESGRA: Miele's sequential gradient-restoration algorithm, extended to simple bounds and inequalities.

The algorithm alternates a gradient phase (a step along the projection of grad f onto the tangent space of
the constraints, sized by quadratic interpolation of the augmented function F = f + lambda^T c) and a
restoration phase (minimum-norm Gauss-Newton corrections dx = -beta A^T (A A^T)^{-1} c until
P = |c|^2 <= eps_P). Simple bounds are honoured by scaling every step so that the iterate stays in the box
and by an active set of variables held at their bounds; inequalities d(x) <= 0 become d(x) + s = 0 with
slacks s >= 0 (da Silveira and da Silva Fernandes 2023, "SGRA and its extension" in the staging paper; Miele,
Huang and Heideman 1969 for SGRA). The practical choices, and why they were made, are in
docs/solver.md.

Everything is one `lax.while_loop` over gradient cycles (init / step / terminate / postprocess), with
nested loops for the trial steps of a cycle, the restoration iterations and the restoration step halving,
so the solve is jittable and vmappable over batches of NLPs whose callables are PyTrees. For batches the
same pieces also run as one flat loop (`ESGRA(loop="flat")`, at the end of this file).

Compile time is dominated by the copies of the constraint function and its Jacobian that the program
holds (each a full copy of the dynamics), so each appears once, in the restoration loop: its first
iteration evaluates the constraints at its start (the step rule's trial points are restorations that stop
there), its last re-linearises at its solution for the next gradient phase.
"""

import dataclasses
import functools
from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array

from ._adjoint import ImplicitAdjoint
from ._compile import compiler_options
from ._gram import GramStructure, StructuredGram, augment, structured_gram
from ._linalg import cho_solve, cholesky
from ._nlp import NLP
from ._solution import History, Multipliers, Solution, Status

__all__ = ["ESGRA", "GradientFallback", "minimize"]

# Halvings of the restoration step before a restoration iteration counts as having failed to decrease P.
_MAX_BETA_HALVINGS = 30


class GradientFallback(eqx.Module):
    """The safeguard of a cycle along whose direction no trial step was accepted: before the solve stops,
    the cycle is retried once from the same point along the projected gradient (the conjugate-gradient
    restart), the quasi-Newton metric dropped, with a step estimate of its own.

    The first trial step of the retry is the scale gamma = s^T y / y^T y of the newest curvature pair (the
    initial inverse Hessian of the L-BFGS recursion, a Barzilai-Borwein step) or, without a usable pair,
    the first-cycle rule (a first-order decrease of f of `ESGRA.first_step_fraction` |f|). The rule of the
    other cycles, twice the last accepted step, is what fails here: a step accepted along the
    quasi-Newton direction is in the metric's units, and a run of tiny steps along the gradient (each
    capped by a variable close to its bound) has shrunk it far below what the gradient allows. Only when
    the retry fails too does the solve stop, with `Status.step_failed` (restored, F not lower) or
    `Status.step_restoration_failed` (no restoration succeeded); a cycle that does not fail never meets
    the safeguard, so it changes no solve that converges without it.
    """


class ESGRA(eqx.Module):
    """Options of the extended sequential gradient-restoration algorithm (static: a change recompiles).

    P = |c(x)|^2 (with slack-augmented inequalities) measures infeasibility and
    Q = |grad f + A^T lambda|^2 over the free variables measures optimality; both are absolute, so they
    presume a problem scaled to O(1) (non-dimensional units).

    Arguments:
        eps_p: feasibility tolerance on P. Keep it tight (docs/solver.md, Tolerances: with 1e-14 the
            gradient phase exploits the allowed violation and stalls; 1e-20 does not).
        eps_q: optimality tolerance on Q.
        max_cycles: maximum number of gradient cycles.
        max_restorations: maximum number of trial steps per cycle; each failed trial (restoration failed, or
            F = f + lambda^T c with this cycle's lambda did not decrease) halves the gradient step size.
        max_restoration_steps: maximum iterations of one restoration inside a cycle.
        max_initial_restoration_steps: maximum iterations of the first restoration from the guess.
        stall_limit: a restoration fails when P has not halved in this many consecutive iterations (in the
            first restoration: when P has not fallen by 10 %).
        conjugate_gradient: use the conjugate-gradient direction (Fletcher-Reeves gamma = Q / Q_prev, kept
            tangent, restarted when the free set changes or it is not a descent direction).
        quasi_newton: when positive, the number of (step, gradient change) pairs of a limited-memory BFGS
            metric in the tangent space, which then replaces the conjugate-gradient direction: the
            direction is H times the projected gradient, projected back onto the tangent space, and the
            first trial step is alpha = 1. The pairs are the steps of the accepted cycles (gradient step
            and restoration together) and the changes of the Lagrangian gradient grad f + A^T lambda with
            the new lambda; the memory is emptied when the free set changes. Beyond the paper's SGRA
            (its direction is the plain or conjugate gradient); it turns the slow linear tail of an
            ill-conditioned problem into a superlinear one (VLM-1 scenario 1: 11 cycles instead of 145;
            Hock-Schittkowski set: fewer or equal cycles on 24 of 25 problems). Default 8; 0: off.
        step_rule: "quadratic" (two quadratic interpolations of F along the direction; docs/solver.md) or
            "backtracking" (the trial step itself, halved until restoration succeeds with a lower F).
        ridge: ridge added to the unit-diagonal (Jacobi-scaled) matrix A_F A_F^T before its Cholesky
            factorisation; it regularises rank deficiency (rows whose free variables are all held).
        first_step_fraction: the first trial step is the one whose first-order decrease of f is this
            fraction of |f|; later trial steps are twice the last accepted step.
        jacobian_refresh: within a restoration the Jacobian (and its factorisation) is frozen and
            re-evaluated only when a step leaves P above this fraction of its previous value (0.25: P fell by
            less than 4x), or when the free set changes.
        structured: factorise A_F A_F^T by the block structure the NLP supplies (`NLP.structure`: block-
            tridiagonal defect rows, a few global columns, a short border of other rows) instead of
            densely; ignored when the NLP supplies none. Same linear algebra, O(m) instead of O(m^3).
        verbose: print one line per cycle with `jax.debug.print`.
        batch_axis: the name of the `vmap` axis when the solve runs vmapped with `axis_name=batch_axis`
            (`stagejax.sweep` sets it). Under vmap a branch on a per-case condition becomes a select
            that computes both sides for every case; with the axis named, the restoration re-evaluates
            the Jacobian (and refactorises), and computes its correction, only at the iterations where
            some case of the batch needs it, and each case keeps its own. None (default): an unbatched solve.
        loop: "nested" (default): the cycles, trial steps, restoration iterations and step halvings are
            nested loops, the fastest schedule for one solve. "flat": one loop in which the solve does at
            most one constraint evaluation per iteration, whatever stage it is at; the same iterates (the
            same pieces in the same order). Under vmap with `batch_axis` named it keeps the cases out of
            each other's way (nested loops run in lockstep, each as long as its slowest case) and defers
            every re-linearisation until each running case waits for one, so that one batched Jacobian
            serves them all; `stagejax.sweep` uses it. `verbose` printing is for unbatched solves.
        fallback: what a cycle does when no trial step along its direction was accepted:
            `GradientFallback()` (default) retries it once along the projected gradient; None stops the
            solve at once.

    Raises:
        ValueError: for an unknown step rule or loop, or a non-positive tolerance or count.
    """

    eps_p: float = eqx.field(static=True, default=1e-20)
    eps_q: float = eqx.field(static=True, default=1e-10)
    max_cycles: int = eqx.field(static=True, default=200)
    max_restorations: int = eqx.field(static=True, default=10)
    max_restoration_steps: int = eqx.field(static=True, default=20)
    max_initial_restoration_steps: int = eqx.field(static=True, default=100)
    stall_limit: int = eqx.field(static=True, default=3)
    conjugate_gradient: bool = eqx.field(static=True, default=True)
    quasi_newton: int = eqx.field(static=True, default=8)
    step_rule: Literal["quadratic", "backtracking"] = eqx.field(static=True, default="quadratic")
    ridge: float = eqx.field(static=True, default=1e-14)
    first_step_fraction: float = eqx.field(static=True, default=0.01)
    jacobian_refresh: float = eqx.field(static=True, default=0.25)
    structured: bool = eqx.field(static=True, default=True)
    verbose: bool = eqx.field(static=True, default=False)
    batch_axis: str | None = eqx.field(static=True, default=None)
    loop: Literal["nested", "flat"] = eqx.field(static=True, default="nested")
    fallback: GradientFallback | None = eqx.field(static=True, default=GradientFallback())

    def __check_init__(self):
        if self.step_rule not in ("quadratic", "backtracking"):
            raise ValueError(f"ESGRA(step_rule={self.step_rule!r}): use 'quadratic' or 'backtracking'.")
        for name in ("eps_p", "eps_q", "ridge", "first_step_fraction", "jacobian_refresh"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ESGRA({name}={getattr(self, name)!r}) must be positive.")
        for name in (
            "max_cycles",
            "max_restorations",
            "max_restoration_steps",
            "max_initial_restoration_steps",
            "stall_limit",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ESGRA({name}={value!r}) must be a positive integer.")
        if self.loop not in ("nested", "flat"):
            raise ValueError(f"ESGRA(loop={self.loop!r}): use 'nested' or 'flat'.")
        if self.batch_axis is not None and not (isinstance(self.batch_axis, str) and self.batch_axis):
            raise ValueError(
                f"ESGRA(batch_axis={self.batch_axis!r}) must be None or the name of a vmap axis (a string)."
            )
        if self.fallback is not None and not isinstance(self.fallback, GradientFallback):
            raise ValueError(f"ESGRA(fallback={self.fallback!r}): use GradientFallback() or None.")
        if not isinstance(self.quasi_newton, int) or self.quasi_newton < 0:
            raise ValueError(
                f"ESGRA(quasi_newton={self.quasi_newton!r}) must be a non-negative integer (0: off)."
            )


# --------------------------------------------------------------------------------------------------------
# The augmented problem in z = (x, s): minimise f(x) s.t. g(z) = (c(x), d(x) + s) = 0, lb <= z <= ub.


class _Functions:
    """Closures over an NLP in the augmented variable z = (x, s); built inside the trace."""

    def __init__(self, nlp: NLP, n: int, me: int, mi: int, dtype, structured: bool = True):
        self.n, self.me, self.mi, self.dtype = n, me, mi, dtype
        self.nlp = nlp
        # Block structure of the slack-augmented Jacobian, when the NLP supplies one.
        self.structure = None
        if structured and nlp.structure is not None and me > 0:
            self.structure = augment(nlp.structure, me, mi)

    def x_of(self, z):
        return z[: self.n]

    def objective(self, z):
        return jnp.asarray(self.nlp.objective(self.x_of(z)), self.dtype)

    def eq(self, x):
        if self.me == 0:
            return jnp.zeros((0,), self.dtype)
        return jnp.asarray(self.nlp.eq(x), self.dtype)

    def ineq(self, x):
        if self.mi == 0:
            return jnp.zeros((0,), self.dtype)
        return jnp.asarray(self.nlp.ineq(x), self.dtype)

    def constraints(self, z):
        x = self.x_of(z)
        return jnp.concatenate([self.eq(x), self.ineq(x) + z[self.n :]])

    def gradient(self, z):
        return jax.grad(self.objective)(z)

    def jacobian(self, z):
        x = self.x_of(z)
        n, me, mi = self.n, self.me, self.mi
        if me == 0:
            je = jnp.zeros((0, n), self.dtype)
        elif self.nlp.eq_jac is not None:
            je = _checked_jacobian("eq_jac", self.nlp.eq_jac(x), (me, n), self.dtype)
        else:
            je = jax.jacfwd(self.eq)(x)
        if mi == 0:
            ji = jnp.zeros((0, n), self.dtype)
        elif self.nlp.ineq_jac is not None:
            ji = _checked_jacobian("ineq_jac", self.nlp.ineq_jac(x), (mi, n), self.dtype)
        else:
            ji = jax.jacfwd(self.ineq)(x)
        top = jnp.concatenate([je, jnp.zeros((me, mi), self.dtype)], axis=1)
        bottom = jnp.concatenate([ji, jnp.eye(mi, dtype=self.dtype)], axis=1)
        return jnp.concatenate([top, bottom], axis=0)


def _checked_jacobian(name: str, jac, shape: tuple[int, int], dtype):
    # Checked where the solve's own trace first meets it (a separate trace for the check alone would cost
    # as much as tracing the Jacobian again).
    if jnp.shape(jac) != shape:
        kind = "m_e" if name == "eq_jac" else "m_i"
        raise ValueError(f"NLP.{name} must return shape ({kind}, n) = {shape}; it returned {jnp.shape(jac)}.")
    return jnp.asarray(jac, dtype)


def _at_bounds(z, lb, ub):
    """Masks of the variables sitting at their lower / upper bounds (to a few ulps, never looser)."""
    tiny = 4 * jnp.finfo(z.dtype).eps
    lo = jnp.isfinite(lb) & (z <= lb + tiny * jnp.maximum(1.0, jnp.abs(jnp.where(jnp.isfinite(lb), lb, 0))))
    hi = jnp.isfinite(ub) & (z >= ub - tiny * jnp.maximum(1.0, jnp.abs(jnp.where(jnp.isfinite(ub), ub, 0))))
    return lo, hi


def _max_step(z, dz, lb, ub, free):
    """Largest t >= 0 with lb <= z + t dz <= ub on the free variables, the blocking index and its bound."""
    down = free & (dz < 0)
    up = free & (dz > 0)
    safe = jnp.where(down | up, dz, 1.0)
    t = jnp.where(down, (lb - z) / safe, jnp.where(up, (ub - z) / safe, jnp.inf))
    t = jnp.maximum(t, 0.0)
    j = jnp.argmin(t)
    return t[j], j, jnp.where(dz[j] < 0, lb[j], ub[j])


def _move(z, dz, t, t_max, j, bound_j, lb, ub):
    """z + t dz with t <= t_max; at t = t_max the blocking variable lands exactly on its bound.

    Scaling the whole step (rather than clipping components) keeps its direction (docs/solver.md:
    clipping one by one blew up); the final clip only removes round-off.
    """
    y = z + t * dz
    y = jnp.where((t >= t_max) & (jnp.arange(z.shape[0]) == j), bound_j, y)
    return jnp.clip(y, lb, ub)


# --------------------------------------------------------------------------------------------------------
# Linear algebra: Cholesky of the Jacobi-scaled A_F A_F^T, with an optional rank-one update.


class _DenseGram(eqx.Module):
    """Solver for a dense SPD matrix from its lower Cholesky factor."""

    chol: Array

    def solve(self, b):
        return cho_solve(self.chol, b)


class _Factor(eqx.Module):
    """Solver for (A_F A_F^T + a a^T) y = b from one factorisation (Sherman-Morrison for a a^T).

    The matrix is scaled to unit diagonal, D M D, before factorisation: equivalent to normalising the rows
    of A, which lowers its condition number (docs/solver.md). The scaled matrix is factorised densely
    (`_DenseGram`) or, when the NLP supplies its Jacobian's block structure, by that structure
    (`StructuredGram`).
    """

    base: _DenseGram | StructuredGram
    scale: Array
    v: Array
    u: Array
    denom: Array

    def solve(self, b):
        """M^{-1} b for b of shape (m,) or (m, q)."""
        if b.shape[0] == 0:
            return b
        vector = b.ndim == 1
        b = b[:, None] if vector else b
        y = self.base.solve(self.scale[:, None] * b)
        y = y - self.u[:, None] * ((self.v @ y) / self.denom)[None, :]
        y = self.scale[:, None] * y
        return y[:, 0] if vector else y

    def add_column_solve(self, a, b):
        """(factor of M + a a^T, its solve of b), with one solve of this factorisation for both (valid on a
        factor without an update)."""
        if a.shape[0] == 0:
            return self, b
        v = self.scale * a
        both = self.base.solve(jnp.stack([v, self.scale * b], axis=1))
        u, y = both[:, 0], both[:, 1]
        updated = _Factor(self.base, self.scale, v, u, 1.0 + jnp.dot(v, u))
        return updated, self.scale * (y - u * (jnp.dot(v, y) / updated.denom))


def _factorize(jac, free, ridge, structure: GramStructure | None = None):
    """Factor of A_F A_F^T, A_F being the Jacobian columns of the free variables."""
    m = jac.shape[0]
    dtype = jac.dtype
    if m == 0:
        e = jnp.zeros((0,), dtype)
        return _Factor(_DenseGram(jnp.zeros((0, 0), dtype)), e, e, e, jnp.ones((), dtype))
    af = jac * free[None, :]
    diag = jnp.sum(af * af, axis=1)
    # A row whose free columns are all zero (every variable in it held) keeps scale 1 and then only the
    # ridge on its diagonal: its correction is irrelevant since A_F^T sigma has no entry from that row.
    scale = jnp.where(diag > 0, 1.0 / jnp.sqrt(jnp.where(diag > 0, diag, 1.0)), 1.0)
    if structure is not None:
        scaled_jac = scale[:, None] * af

        def factor(r):
            return structured_gram(scaled_jac, structure, r)

        def finite(f):
            parts = (f.Li, f.c_chol, f.s_chol)
            return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in parts]))
    else:
        gram = af @ af.T
        scaled = scale[:, None] * gram * scale[None, :]
        eye = jnp.eye(m, dtype=dtype)

        def factor(r):
            return _DenseGram(cholesky(scaled + r * eye))

        def finite(f):
            return jnp.all(jnp.isfinite(f.chol))

    # A numerically singular Gram matrix can still break the factorisation: retry with a stronger ridge.
    # (A loop of at most two passes rather than a cond, so that the program holds one factorisation.)
    def attempt(c):
        k, _ = c
        return k + 1, factor(jnp.where(k == 0, ridge, np.sqrt(ridge)))

    shapes = jax.eval_shape(factor, ridge)
    start = (jnp.asarray(0), jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes))
    _, base = lax.while_loop(lambda c: (c[0] == 0) | ((c[0] == 1) & ~finite(c[1])), attempt, start)
    zero = jnp.zeros((m,), dtype)
    return _Factor(base, scale, zero, zero, jnp.ones((), dtype))


# --------------------------------------------------------------------------------------------------------
# Gradient phase.


class _Gradient(eqx.Module):
    """Gradient-phase quantities at a feasible point."""

    jac: Array
    factor: _Factor
    free: Array
    lam: Array
    residual: Array  # grad f + A^T lambda on every variable (bound multipliers on held ones)
    Q: Array
    released: Array
    direction: Array  # the step is -alpha * direction
    slope: Array  # dF/dalpha at alpha = 0 (negative for a descent direction)
    # quasi-Newton memory (empty arrays when opts.quasi_newton == 0)
    point: Array  # z where this gradient phase was evaluated
    objective_gradient: Array  # grad f there
    pairs_s: Array  # (m, N) steps, newest at index (count - 1) % m
    pairs_y: Array  # (m, N) changes of the Lagrangian gradient
    count: Array  # pairs stored so far (those older than m are overwritten)
    newton: Array  # the direction is quasi-Newton scaled (first trial step alpha = 1)
    # fallback: this cycle retries, along the projected gradient, a quasi-Newton direction that failed;
    # its first trial step is fallback_step (the metric's own scale of the gradient, `_fallback`)
    fallback: Array
    fallback_step: Array


def _empty_memory(opts: ESGRA, z):
    m = opts.quasi_newton
    zeros = jnp.zeros((m, z.shape[0]), z.dtype)
    return zeros, zeros, jnp.asarray(0), jnp.asarray(False)


def _two_loop(pairs_s, pairs_y, count, g):
    """H g for the limited-memory BFGS inverse Hessian of the stored pairs (Nocedal's two-loop recursion)."""
    m = pairs_s.shape[0]
    used = jnp.minimum(count, m)
    order = [(count - 1 - i) % m for i in range(m)]  # newest first
    valid = [i < used for i in range(m)]
    rho = [1.0 / jnp.dot(pairs_y[k], pairs_s[k]) for k in order]
    q = g
    coef = []
    for k, ok, r in zip(order, valid, rho, strict=True):
        a = jnp.where(ok, r * jnp.dot(pairs_s[k], q), 0.0)
        q = q - a * pairs_y[k]
        coef.append(a)
    newest = order[0]
    yy = jnp.dot(pairs_y[newest], pairs_y[newest])
    gamma = jnp.where(used > 0, jnp.dot(pairs_s[newest], pairs_y[newest]) / yy, 1.0)
    out = gamma * q
    for k, ok, r, a in reversed(list(zip(order, valid, rho, coef, strict=True))):
        b = jnp.where(ok, r * jnp.dot(pairs_y[k], out), 0.0)
        out = out + jnp.where(ok, a - b, 0.0) * pairs_s[k]
    return out


def _gradient_phase(fn, opts: ESGRA, z, jac, factor0, lb, ub, previous: _Gradient | None):
    """Multipliers, optimality error Q and search direction at the feasible point z.

    jac is A at z and factor0 the factorisation of A_F A_F^T over the variables not at a bound (both from
    the restoration that ended at z).

    Every variable at a bound is held; the held one whose bound multiplier has the wrong sign most strongly
    (largest |r_j| with -r_j pointing into the box) is released, one per cycle, and only when the
    direction recomputed with it free still moves it inward (docs/solver.md).
    """
    grad = fn.gradient(z)
    lo, hi = _at_bounds(z, lb, ub)
    free0 = ~(lo | hi)
    lam0 = -factor0.solve(jac @ (grad * free0))
    r0 = grad + jac.T @ lam0

    inward = ((lo & (r0 < 0)) | (hi & (r0 > 0))) & ~(lo & hi)
    score = jnp.where(inward, r0**2, 0.0)
    j = jnp.argmax(score)
    wanted = score[j] > opts.eps_q
    free1 = free0.at[j].set(True)
    factor1, lam1 = factor0.add_column_solve(jac[:, j], jac @ (grad * free1))
    lam1 = -lam1
    r1 = grad + jac.T @ lam1
    released = wanted & jnp.where(lo[j], r1[j] < 0, r1[j] > 0)

    factor, free, lam, r = jax.tree.map(
        lambda a, b: jnp.where(released, a, b), (factor1, free1, lam1, r1), (factor0, free0, lam0, r0)
    )
    pg = r * free
    Q = jnp.dot(pg, pg)

    direction = pg
    pairs_s, pairs_y, count, newton = _empty_memory(opts, z)
    if opts.quasi_newton > 0 and previous is not None:
        # New pair: the accepted step and the change of the Lagrangian gradient at this cycle's lambda.
        restart = released | jnp.any(free != previous.free) | ~(previous.Q > 0)

        # Both taken in the current tangent space: the metric acts on tangent directions only, and the
        # restoration's normal correction would otherwise pollute the curvature pairs.
        def tangent(v):  # v: (N,) or (N, q)
            mask = free[:, None] if v.ndim == 2 else free
            fv = v * mask
            return fv - mask * (jac.T @ factor.solve(jac @ fv))

        raw_change = grad + jac.T @ lam - previous.objective_gradient - previous.jac.T @ lam
        pair = tangent(jnp.stack([z - previous.point, raw_change], axis=1))
        step, change = pair[:, 0], pair[:, 1]
        sy = jnp.dot(step, change)
        curved = sy > 1e-12 * jnp.linalg.norm(step) * jnp.linalg.norm(change)
        keep = ~restart & curved
        slot = previous.count % opts.quasi_newton
        pairs_s = jnp.where(keep, previous.pairs_s.at[slot].set(step), previous.pairs_s)
        pairs_y = jnp.where(keep, previous.pairs_y.at[slot].set(change), previous.pairs_y)
        count = jnp.where(restart, 0, previous.count + keep.astype(previous.count.dtype))
        pairs_s = jnp.where(restart, jnp.zeros_like(pairs_s), pairs_s)
        pairs_y = jnp.where(restart, jnp.zeros_like(pairs_y), pairs_y)
        # Back onto the tangent space (round-off and the pairs' residual normal parts).
        hg = tangent(_two_loop(pairs_s, pairs_y, count, pg))
        usable = (count > 0) & (jnp.dot(pg, hg) > 0) & jnp.all(jnp.isfinite(hg))
        direction = jnp.where(usable, hg, pg)
        newton = usable
    elif opts.conjugate_gradient and previous is not None:
        # Project the previous direction onto the current tangent space so that the new one stays tangent.
        prev = previous.direction * free
        prev = prev - free * (jac.T @ factor.solve(jac @ prev))
        gamma = Q / previous.Q
        candidate = pg + gamma * prev
        restart = (
            released
            | jnp.any(free != previous.free)
            | ~(jnp.dot(pg, candidate) > 0)
            | ~jnp.isfinite(gamma)
            | ~(previous.Q > 0)
        )
        direction = jnp.where(restart, pg, candidate)
    slope = -jnp.dot(pg, direction)
    no = jnp.asarray(False)
    return _Gradient(
        jac,
        factor,
        free,
        lam,
        r,
        Q,
        released,
        direction,
        slope,
        z,
        grad,
        pairs_s,
        pairs_y,
        count,
        newton,
        no,
        jnp.zeros((), z.dtype),
    )


def _fallback(opts: ESGRA, gp: _Gradient) -> _Gradient:
    """The gradient phase of a cycle that retries, from the same point, a direction (quasi-Newton,
    conjugate or projected gradient) along which no step was accepted (`GradientFallback`): the
    projected gradient, the metric dropped, and the first trial step gamma (or 0: the first-cycle rule,
    `_step_size`)."""
    pg = gp.residual * gp.free
    if opts.quasi_newton > 0:
        newest = (gp.count - 1) % opts.quasi_newton
        s_new, y_new = gp.pairs_s[newest], gp.pairs_y[newest]
        gamma = jnp.dot(s_new, y_new) / jnp.dot(y_new, y_new)
        gamma = jnp.where((gp.count > 0) & jnp.isfinite(gamma) & (gamma > 0), gamma, 0.0)
    else:
        gamma = jnp.zeros_like(gp.Q)
    return eqx.tree_at(
        lambda q: (
            q.direction,
            q.slope,
            q.newton,
            q.count,
            q.pairs_s,
            q.pairs_y,
            q.fallback,
            q.fallback_step,
        ),
        gp,
        (
            pg,
            -gp.Q,
            jnp.asarray(False),
            jnp.zeros_like(gp.count),
            jnp.zeros_like(gp.pairs_s),
            jnp.zeros_like(gp.pairs_y),
            jnp.asarray(True),
            gamma,
        ),
    )


# --------------------------------------------------------------------------------------------------------
# Restoration phase.


class _Restoration(eqx.Module):
    """State of one restoration."""

    # iterate
    z: Array
    g: Array
    P: Array
    evaluated: Array  # g, P are the constraints at z (False until the first iteration evaluates them)
    # frozen linearisation
    jac: Array
    factor: _Factor
    free: Array
    fresh: Array  # jac was evaluated at z
    refresh: Array  # re-evaluate jac and refactor before the next correction
    # bookkeeping
    steps: Array
    stall: Array
    jacobian_evaluations: Array
    done: Array
    ok: Array


def _branch(opts: ESGRA, pred, true_fn, false_fn):
    """`lax.cond(pred, true_fn, false_fn)`, kept a branch in a batched solve (ESGRA.batch_axis).

    Under vmap a cond on a per-case predicate becomes a select that runs both sides for every case. With
    the batch axis named, the branch runs when the predicate holds for some case of the batch (the count
    over the axis is the same for every case, so the cond stays a cond) and each case selects its own.
    """
    if opts.batch_axis is None:
        return lax.cond(pred, true_fn, false_fn)
    some = lax.psum(pred.astype(jnp.int32), opts.batch_axis) > 0

    def chosen():  # the select too runs only when some case takes the branch
        return jax.tree.map(lambda a, b: jnp.where(pred, a, b), true_fn(), false_fn())

    return lax.cond(some, chosen, false_fn)


def _restoration_start(z, jac, factor, free, refresh) -> _Restoration:
    """A restoration from z with a given linearisation (g(z) is evaluated by its first iteration)."""
    m = jac.shape[0]
    return _Restoration(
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


class _Iteration(eqx.Module):
    """One restoration iteration after its (re-)linearisation: the correction and its step halving."""

    dz: Array
    block: Array  # free variables that the correction pushes out through a bound
    t_max: Array
    j: Array
    bound_j: Array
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


def _relinearising(s: _Restoration):
    return s.refresh & s.evaluated


def _finishing(opts: ESGRA, s: _Restoration):
    return s.evaluated & (s.P <= opts.eps_p)


def _relinearise(fn, opts: ESGRA, lb, ub, s: _Restoration):
    """Jacobian at s.z and its factorisation (at the solution: over the variables not at a bound, for the
    gradient phase)."""
    lo, hi = _at_bounds(s.z, lb, ub)
    jac = fn.jacobian(s.z)
    free = jnp.where(_finishing(opts, s), ~(lo | hi), s.free)
    return jac, _factorize(jac, free, opts.ridge, fn.structure)


def _iteration(opts: ESGRA, lb, ub, s: _Restoration, relinearising, compute=True) -> _Iteration:
    """The correction dz = -A_F^T (A_F A_F^T)^{-1} g at s.z with s's linearisation (none in the iteration
    that only evaluates g: the first, and every step-rule probe); `compute` masks the cases that start an
    iteration now (a batched solve computes the correction only when some case needs it)."""
    finishing = _finishing(opts, s)
    stepping = s.evaluated & ~finishing
    lo, hi = _at_bounds(s.z, lb, ub)

    def correction():
        return -(s.jac.T @ s.factor.solve(s.g)) * s.free

    dz = _branch(opts, stepping & compute, correction, lambda: jnp.zeros_like(s.z))
    block = s.free & ((lo & (dz < 0)) | (hi & (dz > 0)))
    t_max, j, bound_j = _max_step(s.z, dz, lb, ub, s.free)
    return _Iteration(
        dz=dz,
        block=block,
        t_max=t_max,
        j=j,
        bound_j=bound_j,
        stepping=stepping,
        finishing=finishing,
        relinearising=relinearising,
        fresh=s.fresh | relinearising,
        k=jnp.asarray(0),
        beta=jnp.minimum(1.0, t_max),
        y=s.z,
        gy=s.g,
        Py=s.P,
        started=jnp.asarray(False),
    )


def _not_decreased(Py, P):
    return ~(jnp.isfinite(Py) & (Py < P))


def _more_trials(s: _Restoration, it: _Iteration):
    """Whether the iteration tries (another) beta: one trial when it only evaluates g(z), none when it
    only re-linearises or its step is blocked, halvings while P does not decrease."""
    blocked = jnp.any(it.block)
    halving = it.stepping & ~blocked & (it.k < _MAX_BETA_HALVINGS) & _not_decreased(it.Py, s.P)
    return ~it.finishing & ~(blocked & it.stepping) & (~it.started | halving)


def _trial_point(lb, ub, s: _Restoration, it: _Iteration):
    """(k, beta, y) of the next trial."""
    k = jnp.where(it.started, it.k + 1, it.k)
    beta = jnp.where(it.started, 0.5 * it.beta, it.beta)
    return k, beta, _move(s.z, it.dz, beta, it.t_max, it.j, it.bound_j, lb, ub)


def _tried(it: _Iteration, k, beta, y, gy) -> _Iteration:
    return eqx.tree_at(
        lambda i: (i.k, i.beta, i.y, i.gy, i.Py, i.started),
        it,
        (k, beta, y, gy, jnp.dot(gy, gy), jnp.asarray(True)),
    )


def _iteration_end(opts: ESGRA, s: _Restoration, it: _Iteration, max_steps, stall_ratio, probe):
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
    return _Restoration(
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


def _restore(fn, opts: ESGRA, lb, ub, start: _Restoration, max_steps, stall_ratio, probe):
    """Drive P = |g|^2 below eps_P by corrections dz = -beta A_F^T (A_F A_F^T)^{-1} g, from `start`
    (`_restoration_start`).

    beta starts at 1 (capped so that z stays in the box) and is halved until P decreases. Variables held by
    the caller stay held; a free variable that a correction would push out through its bound becomes held
    for the rest of this restoration. The Jacobian stays frozen while P falls at least by
    `jacobian_refresh` per step. The restoration fails when P has not fallen below `stall_ratio` P in
    `stall_limit` consecutive iterations, when P cannot be decreased even with a fresh Jacobian, or after
    `max_steps` iterations. A restoration that succeeds ends with the Jacobian evaluated at its final point
    and factorised over the variables not at a bound there, which the next gradient phase uses.

    The loop holds the only constraint evaluation and the only Jacobian evaluation of the solver (its
    first iteration evaluates g(z), its last re-linearises at the solution), so that each is compiled once.
    With `probe` it stops after that first evaluation: the step rule's trial points are evaluated here.
    """

    def body(s: _Restoration) -> _Restoration:
        relinearising = _relinearising(s)
        jac, factor = _branch(
            opts, relinearising, lambda: _relinearise(fn, opts, lb, ub, s), lambda: (s.jac, s.factor)
        )
        s = eqx.tree_at(lambda r: (r.jac, r.factor), s, (jac, factor))
        it = _iteration(opts, lb, ub, s, relinearising)

        def trial(it):
            k, beta, y = _trial_point(lb, ub, s, it)
            return _tried(it, k, beta, y, fn.constraints(y))

        it = lax.while_loop(lambda it: _more_trials(s, it), trial, it)
        return _iteration_end(opts, s, it, max_steps, stall_ratio, probe)

    return lax.while_loop(lambda s: ~s.done, body, start)


# --------------------------------------------------------------------------------------------------------
# The gradient-cycle loop.


class _State(eqx.Module):
    """State of the ESGRA loop, carried from one gradient cycle to the next."""

    # current feasible point
    z: Array
    f: Array
    g: Array
    P: Array
    # gradient phase at z
    gradient: _Gradient
    # step-size memory
    alpha: Array
    initial: Array  # the next cycle is the first restoration (from the guess)
    # counters
    cycle: Array
    restoration_steps: Array
    jacobian_evaluations: Array
    fallbacks: Array
    # outcome
    step: Array  # the last step tried (the accepted one, or the smallest of a failed cycle)
    step_limit: Array  # the largest step that the bounds allowed along that cycle's direction
    done: Array
    status: Array
    history: History


def _code(member) -> int:
    return int(member._value)


def _record(history: History, k, P, Q, f, violation, alpha) -> History:
    return History(
        P=history.P.at[k].set(P),
        Q=history.Q.at[k].set(Q),
        f=history.f.at[k].set(f),
        violation=history.violation.at[k].set(violation),
        alpha=history.alpha.at[k].set(alpha),
    )


def _violation(fn, z, g):
    c = g[: fn.me]
    d = g[fn.me :] - z[fn.n :]
    return jnp.maximum(jnp.max(jnp.abs(c), initial=0.0), jnp.max(d, initial=0.0))


def _finite_gradient(gp: _Gradient):
    return jnp.isfinite(gp.Q) & jnp.all(jnp.isfinite(gp.lam)) & jnp.isfinite(gp.slope)


def _init(fn, opts: ESGRA, x0, lb, ub) -> _State:
    """State before the first restoration.

    The first restoration runs through the same code as the restorations of the gradient cycles (as a
    cycle with a zero step, `_State.initial`), which halves the compiled program; the gradient phase it
    starts from is a placeholder with every variable free and a zero direction.
    """
    x = jnp.clip(x0, lb[: fn.n], ub[: fn.n])
    # Slacks start at the inequality margin (docs/solver.md): an inactive constraint starts exactly satisfied.
    z = jnp.concatenate([x, jnp.maximum(-fn.ineq(x), 0.0)])
    # The constraints at the guess are first evaluated by the first restoration (one evaluation site in
    # the compiled program fewer); until then g and P are placeholders, and lambda = 0 ignores g.
    m = fn.me + fn.mi
    g = jnp.zeros((m,), z.dtype)
    # The first restoration holds no bound a priori (a guess far from feasibility would otherwise stall);
    # the step cap still keeps it in the box and blocks the variables that it pushes outward. Its
    # Jacobian is evaluated inside the restoration (refresh at the first iteration), so the compiled
    # program holds one Jacobian fewer; the placeholder's jac and factor are never used.
    all_free = jnp.ones(z.shape, bool)
    zero = jnp.zeros((), z.dtype)
    pairs_s, pairs_y, count, newton = _empty_memory(opts, z)
    zero_jac = jnp.zeros((m, z.shape[0]), z.dtype)
    shapes = jax.eval_shape(lambda: _factorize(zero_jac, all_free, opts.ridge, fn.structure))
    placeholder = _Gradient(
        jac=zero_jac,
        factor=jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes),
        free=all_free,
        lam=jnp.zeros(g.shape, z.dtype),
        residual=jnp.zeros(z.shape, z.dtype),
        Q=zero,
        released=jnp.asarray(False),
        direction=jnp.zeros(z.shape, z.dtype),
        slope=zero,
        point=z,
        objective_gradient=jnp.zeros(z.shape, z.dtype),
        pairs_s=pairs_s,
        pairs_y=pairs_y,
        count=count,
        newton=newton,
        fallback=jnp.asarray(False),
        fallback_step=zero,
    )
    nan = jnp.full((opts.max_cycles + 1,), jnp.nan, z.dtype)
    return _State(
        z=z,
        f=fn.objective(z),
        g=g,
        P=jnp.asarray(jnp.inf, z.dtype),
        gradient=placeholder,
        alpha=jnp.asarray(jnp.nan, z.dtype),
        initial=jnp.asarray(True),
        cycle=jnp.asarray(0),
        restoration_steps=jnp.asarray(0),
        jacobian_evaluations=jnp.asarray(0),
        fallbacks=jnp.asarray(0),
        step=jnp.asarray(jnp.nan, z.dtype),
        step_limit=jnp.asarray(jnp.nan, z.dtype),
        done=jnp.asarray(False),
        status=jnp.asarray(_code(Status.max_cycles), jnp.int32),
        history=History(nan, nan, nan, nan, nan),
    )


def _step_size(opts: ESGRA, s: _State, lb, ub):
    """First trial step size of the gradient phase and the move it defines.

    See docs/solver.md, "Step size of the gradient phase".
    """
    gp = s.gradient
    t_max, j, bound_j = _max_step(s.z, -gp.direction, lb, ub, gp.free)

    def move(alpha):
        return _move(s.z, -gp.direction, alpha, t_max, j, bound_j, lb, ub)

    decrease_rate = -gp.slope
    first = opts.first_step_fraction * jnp.maximum(jnp.abs(s.f), jnp.finfo(s.z.dtype).eps) / decrease_rate
    alpha = jnp.where(s.cycle == 0, first, 2.0 * s.alpha)
    alpha = jnp.where(gp.newton, 1.0, alpha)
    alpha = jnp.where(gp.fallback, jnp.where(gp.fallback_step > 0, gp.fallback_step, first), alpha)
    alpha = jnp.minimum(alpha, t_max)
    # The first restoration is a cycle with a zero step.
    return jnp.where(s.initial, 0.0, alpha), t_max, move


def _interpolated(gp: _Gradient, F0, Ft, alpha, t_max):
    """The minimiser of the quadratic through F(0), F'(0) and F(alpha), kept within [0.1, 10] alpha."""
    curvature = Ft - F0 - gp.slope * alpha
    new = jnp.where(curvature > 0, -gp.slope * alpha**2 / (2 * curvature), 4.0 * alpha)
    new = jnp.clip(new, 0.1 * alpha, 10.0 * alpha)
    new = jnp.where(jnp.isfinite(Ft), new, 0.1 * alpha)
    return jnp.minimum(new, t_max)


class _Attempts(eqx.Module):
    """The trial steps of a gradient cycle so far: the step rule's probes, then restorations."""

    tries: Array
    alpha: Array  # the step size of the next trial
    accepted: Array
    restored: Array  # the last restoration succeeded
    restored_any: Array  # some trial's restoration (probes aside) succeeded: its F did not decrease
    # where the last restoration ended, with its linearisation
    z: Array
    g: Array
    P: Array
    jac: Array
    factor: _Factor
    steps: Array
    jacobian_evaluations: Array


class _Cycle(eqx.Module):
    """What a gradient cycle derives from its start (a pure function of the state; recomputed freely)."""

    alpha0: Array
    t_max: Array
    move: Callable = eqx.field(static=True)
    F_old: Array
    probes: Array
    max_steps: Array
    max_tries: Array
    stall_ratio: Array


def _cycle(opts: ESGRA, lb, ub, s: _State) -> _Cycle:
    gp = s.gradient
    alpha0, t_max, move = _step_size(opts, s, lb, ub)
    return _Cycle(
        alpha0=alpha0,
        t_max=t_max,
        move=move,
        F_old=s.f + jnp.dot(gp.lam, s.g),
        # The quadratic step rule first evaluates F = f + lambda^T g (lambda frozen) at two trial steps,
        # each the minimiser of the quadratic fitted to the previous one; these probes go through the
        # restoration's own constraint evaluation (a restoration that stops after evaluating g), so that
        # the program holds one copy of the constraints.
        probes=jnp.where(s.initial | (opts.step_rule != "quadratic"), 0, 2),
        max_steps=jnp.where(s.initial, opts.max_initial_restoration_steps, opts.max_restoration_steps),
        max_tries=jnp.where(s.initial, 1, opts.max_restorations),
        # Inside a cycle a restoration that does not halve P is crawling and the step is better halved
        # (docs/solver.md); far from feasibility damped Gauss-Newton steps legitimately reduce P by less, so
        # the first restoration only stalls when P falls by less than 10 %.
        stall_ratio=jnp.where(s.initial, 0.9, 0.5),
    )


def _first_attempt(s: _State, c: _Cycle) -> _Attempts:
    zero = jnp.asarray(0)
    no = jnp.asarray(False)
    gp = s.gradient
    return _Attempts(zero, c.alpha0, no, no, no, s.z, s.g, s.P, gp.jac, gp.factor, zero, zero)


def _more_attempts(a: _Attempts, c: _Cycle):
    return ~a.accepted & (a.tries < c.probes + c.max_tries)


def _attempt_restoration(s: _State, c: _Cycle, a: _Attempts) -> _Restoration:
    """The restoration of the next trial: from the gradient step of size a.alpha, with the cycle's
    linearisation (the first restoration re-linearises at its first step)."""
    gp = s.gradient
    return _restoration_start(c.move(a.alpha), gp.jac, gp.factor, gp.free, s.initial)


def _attempt_end(fn, s: _State, c: _Cycle, a: _Attempts, rs: _Restoration) -> _Attempts:
    gp = s.gradient
    probe = a.tries < c.probes
    # Acceptance compares F = f + lambda^T g (lambda of this cycle) rather than f: both points satisfy
    # P <= eps_P, but the residual violation shifts f by about lambda^T g, which near the optimum is as
    # large as the decrease, so an f test would accept steps that only trade feasibility (docs/solver.md).
    # For a probe, F_new is F at the unrestored trial point.
    F_new = fn.objective(rs.z) + jnp.dot(gp.lam, rs.g)
    ok = ~probe & rs.ok & jnp.isfinite(F_new) & (s.initial | (F_new < c.F_old))
    next_alpha = jnp.where(
        probe, _interpolated(gp, c.F_old, F_new, a.alpha, c.t_max), jnp.where(ok, a.alpha, 0.5 * a.alpha)
    )
    return _Attempts(
        a.tries + 1,
        next_alpha,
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


def _cycle_end(fn, opts: ESGRA, lb, ub, s: _State, c: _Cycle, a: _Attempts, compute=True) -> _State:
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
    new_gp = _branch(
        opts,
        accepted & compute,
        lambda: _gradient_phase(fn, opts, z, a.jac, a.factor, lb, ub, gp),
        lambda: gp,
    )
    # A direction along which no step was accepted is not yet a failure: the cycle is retried once from
    # the same point along the projected gradient, with a step estimate of its own and the quasi-Newton
    # metric dropped (`_fallback`); only when that fails too does the solve stop.
    retry = ~accepted & ~s.initial & ~gp.fallback & (opts.fallback is not None)
    kept = jax.tree.map(lambda p, q: jnp.where(retry, p, q), _fallback(opts, gp), gp)
    new_gp = jax.tree.map(lambda p, q: jnp.where(accepted, p, q), new_gp, kept)

    cycle = s.cycle + (accepted & ~s.initial).astype(s.cycle.dtype)
    finite = jnp.isfinite(f) & _finite_gradient(new_gp)
    converged = (P <= opts.eps_p) & (new_gp.Q <= opts.eps_q) & ~new_gp.released
    # The first restoration evaluates the constraints at the guess first and never accepts a point
    # whose P is not below that value, so a non-finite P where it failed is the guess's own.
    guess_nonfinite = ~jnp.isfinite(a.P) | ~jnp.isfinite(s.f)
    failure = jnp.where(
        s.initial,
        jnp.where(
            a.restored,
            _code(Status.nonfinite),
            jnp.where(guess_nonfinite, _code(Status.nonfinite_guess), _code(Status.restoration_failed)),
        ),
        jnp.where(a.restored_any, _code(Status.step_failed), _code(Status.step_restoration_failed)),
    )
    status = jnp.where(
        ~accepted & ~retry,
        failure,
        jnp.where(
            ~finite,
            _code(Status.nonfinite),
            jnp.where(converged, _code(Status.converged), _code(Status.max_cycles)),
        ),
    ).astype(jnp.int32)
    done = (~accepted & ~retry) | ~finite | converged | (cycle >= opts.max_cycles)
    recorded = _record(
        s.history, cycle, P, new_gp.Q, f, _violation(fn, z, g), jnp.where(s.initial, jnp.nan, a.alpha)
    )
    history = jax.tree.map(lambda p, q: jnp.where(accepted, p, q), recorded, s.history)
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
    return _State(
        z=z,
        f=f,
        g=g,
        P=P,
        gradient=new_gp,
        alpha=jnp.where(accepted & ~s.initial, a.alpha, s.alpha),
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


def _step(fn, opts: ESGRA, lb, ub, s: _State) -> _State:
    """One gradient cycle: step size, trial steps, restorations, acceptance, new gradient phase."""
    c = _cycle(opts, lb, ub, s)

    def attempt(a: _Attempts) -> _Attempts:
        probe = a.tries < c.probes
        rs = _restore(fn, opts, lb, ub, _attempt_restoration(s, c, a), c.max_steps, c.stall_ratio, probe)
        return _attempt_end(fn, s, c, a, rs)

    a = lax.while_loop(lambda a: _more_attempts(a, c), attempt, _first_attempt(s, c))
    return _cycle_end(fn, opts, lb, ub, s, c, a)


# --------------------------------------------------------------------------------------------------------
# The flat loop for batches.
#
# Under vmap the nested loops above (cycles, trials, restoration iterations, step halvings) run in lockstep:
# each runs as long as its slowest case, and the Jacobian is evaluated for the whole batch whenever one case
# needs it. The flat loop runs the same algorithm as one loop in which every case does at most one
# constraint evaluation per iteration, whatever stage it is at, and the re-linearisations are deferred
# until every active case waits for one, so that one batched Jacobian serves them all. Its iterates are the
# nested loop's (the same pieces in the same order); only the schedule differs.


class _Lane(eqx.Module):
    """The flat loop's state of one solve."""

    s: _State
    a: _Attempts  # without jac and factor (the restoration's are the last restoration's)
    r: _Restoration
    it: _Iteration
    trying: Array  # inside the trial loop of a restoration iteration (else at the start of one)


def _where(pred, new, old):
    """Per-case select of two PyTrees; leaves that are the same array are kept without a select."""
    return jax.tree.map(lambda n, o: o if n is o else jnp.where(pred, n, o), new, old)


def _strip(a: _Attempts) -> _Attempts:
    return dataclasses.replace(a, jac=None, factor=None)


def _deferred(opts: ESGRA, want, active):
    """Re-linearise now? At once in an unbatched solve; in a batch, once every active case waits."""
    if opts.batch_axis is None:
        return want
    waiting = lax.psum(want.astype(jnp.int32), opts.batch_axis)
    running = lax.psum(active.astype(jnp.int32), opts.batch_axis)
    return want & (waiting == running)


def _flat_start(fn, opts: ESGRA, lb, ub, s: _State) -> _Lane:
    c = _cycle(opts, lb, ub, s)
    a = _first_attempt(s, c)
    r = _attempt_restoration(s, c, a)
    it = _iteration(opts, lb, ub, r, jnp.asarray(False), compute=False)
    return _Lane(s, _strip(a), r, it, jnp.asarray(False))


def _flat_body(fn, opts: ESGRA, lb, ub, lane: _Lane) -> _Lane:
    s, a, r = lane.s, lane.a, lane.r
    c = _cycle(opts, lb, ub, s)
    probe = a.tries < c.probes
    active = ~s.done
    # 1. Re-linearisation at the start of a restoration iteration (deferred in a batch).
    at_start = active & ~lane.trying
    want = at_start & _relinearising(r)
    relinearising = _deferred(opts, want, active)
    jac, factor = _branch(
        opts, relinearising, lambda: _relinearise(fn, opts, lb, ub, r), lambda: (r.jac, r.factor)
    )
    r = eqx.tree_at(lambda q: (q.jac, q.factor), r, (jac, factor))
    # 2. The iteration's correction.
    starting = at_start & (~want | relinearising)
    it = _where(starting, _iteration(opts, lb, ub, r, relinearising, compute=starting), lane.it)
    trying = lane.trying | starting
    # 3. One trial: the loop's only constraint evaluation.
    evaluating = active & trying & _more_trials(r, it)
    k, beta, y = _trial_point(lb, ub, r, it)
    it = _where(evaluating, _tried(it, k, beta, y, fn.constraints(y)), it)
    # 4. The iteration's end.
    ending = active & trying & ~_more_trials(r, it)
    r = _where(ending, _iteration_end(opts, r, it, c.max_steps, c.stall_ratio, probe), r)
    trying = trying & ~ending
    # 5. The trial's end, and the cycle's when it was the last trial.
    restored = ending & r.done
    a = _where(restored, _strip(_attempt_end(fn, s, c, a, r)), a)
    cycle_over = restored & ~_more_attempts(a, c)
    full = eqx.tree_at(lambda q: (q.jac, q.factor), a, (r.jac, r.factor), is_leaf=lambda x: x is None)
    s = _branch(opts, cycle_over, lambda: _cycle_end(fn, opts, lb, ub, s, c, full, cycle_over), lambda: s)
    # 6. The next restoration: the cycle's next trial, or the next cycle's first. It starts from the cycle's
    # linearisation, whose Jacobian and factorisation the restoration still holds unless it re-linearised
    # (an accepted cycle took the restoration's as its own; its gradient phase may have added a released
    # column, the rank-one part of the factor). The dense parts are copied only when they differ.
    accepted_now = cycle_over & a.accepted
    c = _cycle(opts, lb, ub, s)
    a = _where(cycle_over, _strip(_first_attempt(s, c)), a)
    again = restored & ~s.done
    gf = s.gradient.factor
    copy = again & (r.jacobian_evaluations > 0) & ~accepted_now
    jac, base, scale = _branch(
        opts,
        copy,
        lambda: (s.gradient.jac, gf.base, gf.scale),
        lambda: (r.jac, r.factor.base, r.factor.scale),
    )
    start = _attempt_restoration(s, c, a)
    start = eqx.tree_at(lambda q: (q.jac, q.factor), start, (jac, _Factor(base, scale, gf.v, gf.u, gf.denom)))
    held = _Factor(base, scale, r.factor.v, r.factor.u, r.factor.denom)
    r = _where(again, start, eqx.tree_at(lambda q: (q.jac, q.factor), r, (jac, held)))
    return _Lane(s, a, r, it, trying)


def _flat(fn, opts: ESGRA, lb, ub, s: _State) -> _State:
    lane = _flat_start(fn, opts, lb, ub, s)

    def running(q: _Lane):
        # In a batch the loop runs while some case does, on a predicate shared by the batch: a per-case
        # predicate would make vmap select the whole state (Jacobians included) at every iteration, and a
        # finished case is a fixed point of the body anyway.
        if opts.batch_axis is None:
            return ~q.s.done
        return lax.psum((~q.s.done).astype(jnp.int32), opts.batch_axis) > 0

    lane = lax.while_loop(running, lambda q: _flat_body(fn, opts, lb, ub, q), lane)
    return lane.s


def _postprocess(fn, opts: ESGRA, s: _State, lb, ub) -> Solution:
    n, me = fn.n, fn.me
    gp = s.gradient
    lo, hi = _at_bounds(s.z, lb, ub)
    held = ~gp.free
    r = gp.residual[:n]
    # An inequality whose slack is free is inactive: its multiplier is zero (the least-squares estimate
    # differs from zero only by the optimality error, |lambda_i| <= sqrt(Q)).
    multipliers = Multipliers(
        eq=gp.lam[:me],
        ineq=jnp.where(held[n:], gp.lam[me:], 0.0),
        lower=jnp.where(held[:n] & lo[:n], r, 0.0),
        upper=jnp.where(held[:n] & hi[:n], -r, 0.0),
    )
    status = Status.converged  # a template item; its code is replaced by the run's
    status = eqx.tree_at(lambda e: e._value, status, s.status)
    return Solution(
        x=s.z[:n],
        objective=s.f,
        success=s.status == _code(Status.converged),
        status=status,
        iterations=s.cycle,
        multipliers=multipliers,
        violation=_violation(fn, s.z, s.g),
        P=s.P,
        Q=gp.Q,
        history=s.history,
        restoration_steps=s.restoration_steps,
        jacobian_evaluations=s.jacobian_evaluations,
        step=s.step,
        step_limit=s.step_limit,
        fallbacks=s.fallbacks,
        eps_p=opts.eps_p,
        eps_q=opts.eps_q,
    )


def _solve(nlp: NLP, x0, solver: ESGRA, n: int, me: int, mi: int) -> Solution:
    dtype = x0.dtype
    fn = _Functions(nlp, n, me, mi, dtype, solver.structured)
    lower = jnp.full((n,), -jnp.inf, dtype) if nlp.lower is None else jnp.asarray(nlp.lower, dtype)
    upper = jnp.full((n,), jnp.inf, dtype) if nlp.upper is None else jnp.asarray(nlp.upper, dtype)
    lb = jnp.concatenate([lower, jnp.zeros((mi,), dtype)])
    ub = jnp.concatenate([upper, jnp.full((mi,), jnp.inf, dtype)])
    state = _init(fn, solver, x0, lb, ub)
    if solver.loop == "flat":
        state = _flat(fn, solver, lb, ub, state)
    else:
        state = lax.while_loop(lambda s: ~s.done, lambda s: _step(fn, solver, lb, ub, s), state)
    return _postprocess(fn, solver, state, lb, ub)


@functools.cache
def _jitted_solve(options: tuple) -> Callable:
    # Built on first use, with the compiler options of the backend then in use (_compile.py).
    return eqx.filter_jit(_solve, compiler_options=dict(options) or None)


def _output_shape(name: str, func: Callable | None, x0, expected_ndim: int) -> tuple[int, ...]:
    if func is None:
        return (0,) * expected_ndim
    try:
        out = jax.eval_shape(func, x0)
    except Exception as e:
        raise ValueError(f"NLP.{name} could not be evaluated on x0 of shape {x0.shape}: {e}") from e
    if not hasattr(out, "shape") or len(out.shape) != expected_ndim:
        kind = {0: "a scalar", 1: "a 1-D array", 2: "a 2-D (dense Jacobian) array"}[expected_ndim]
        raise ValueError(f"NLP.{name} must return {kind}; it returned {out}.")
    return tuple(out.shape)


def _run(nlp: NLP, x0, solver: ESGRA, n: int, me: int, mi: int) -> Solution:
    """The jitted solve, with stagejax's compiler options when called outside any trace."""
    # Compiler options belong to the outermost jit: only a call at top level (no traced input) sets them;
    # a call inside a jit on untraced data is told so by JAX and compiles with its caller's options.
    # Decided here, inside the differentiable wrapper, so that the primal solve of a top-level jax.grad
    # (whose primal inputs are concrete there) runs the same program as a plain call.
    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((nlp, x0)))
    options = () if traced else tuple(sorted((compiler_options() or {}).items()))
    try:
        return _jitted_solve(options)(nlp, x0, solver, n, me, mi)
    except ValueError as e:
        if not options or "compiler_options" not in str(e):
            raise
        return _jitted_solve(())(nlp, x0, solver, n, me, mi)


def minimize(
    nlp: NLP,
    x0,
    solver: ESGRA | None = None,
    throw: bool = True,
    adjoint: ImplicitAdjoint | None = None,
) -> Solution:
    """Minimise an NLP from the guess x0.

    The guess is first moved into the bounds (clipped) and restored to feasibility; slacks start at the
    inequality margins. Works under `jax.jit` and `eqx.filter_vmap` (use `throw=False` there and read the
    per-case `success`/`status`), and under `jax.grad`, `jax.jvp` and `jax.jacfwd` with respect to the
    NLP's array leaves (see `adjoint`); the iterates do not depend on whether the solve is differentiated.

    Arguments:
        nlp: the problem.
        x0: (n,) initial guess.
        solver: the ESGRA options (default `ESGRA()`).
        throw: raise when the solve does not converge, or, when differentiated, where the derivative of
            the optimum does not exist; when False, never raise, report through `Solution.success` and
            `Solution.status`, and give NaN derivatives where they do not exist.
        adjoint: how the optimum is differentiated (default `ImplicitAdjoint()`: the implicit function
            theorem on the KKT conditions at the returned point; x0 gets a zero derivative).

    Returns:
        A `Solution`.

    Raises:
        ValueError: at trace time, when x0 is not a 1-D array or the NLP's functions or bounds have shapes
            inconsistent with it.
        EquinoxRuntimeError: at run time, with throw=True, when the solve fails (the message is the
            `Status` message) or its derivative does not exist (the message says why).
    """
    if not isinstance(nlp, NLP):
        raise ValueError(f"minimize(nlp=...) expects an NLP, got {type(nlp).__name__}.")
    if solver is None:
        solver = ESGRA()
    if not isinstance(solver, ESGRA):
        raise ValueError(f"minimize(solver=...) expects ESGRA options, got {type(solver).__name__}.")
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        x0 = x0.astype(float)
    if x0.ndim != 1:
        raise ValueError(f"minimize(x0=...) must be a 1-D array of decision variables, got shape {x0.shape}.")
    n = x0.shape[0]
    _output_shape("objective", nlp.objective, x0, 0)
    (me,) = _output_shape("eq", nlp.eq, x0, 1)
    (mi,) = _output_shape("ineq", nlp.ineq, x0, 1)
    for name in ("lower", "upper"):
        bound = getattr(nlp, name)
        if bound is not None and jnp.shape(bound) != (n,):
            raise ValueError(f"NLP.{name} must have shape (n,) = ({n},) like x0, got {jnp.shape(bound)}.")
    if nlp.lower is not None and nlp.upper is not None:
        lower, upper = nlp.lower, nlp.upper
        if not isinstance(lower, jax.core.Tracer) and not isinstance(upper, jax.core.Tracer):
            if np.any(np.asarray(lower) > np.asarray(upper)):
                raise ValueError("NLP.lower must not exceed NLP.upper: the bounds are empty.")
    if adjoint is None:
        adjoint = ImplicitAdjoint()
    if not isinstance(adjoint, ImplicitAdjoint):
        raise ValueError(f"minimize(adjoint=...) expects an ImplicitAdjoint, got {type(adjoint).__name__}.")
    sol = adjoint.solve(lambda nlp, x0: _run(nlp, x0, solver, n, me, mi), nlp, x0, throw)
    if throw:
        # Thread the check through every output, so that it runs whichever field a jitted caller uses.
        sol = sol.status.error_if(sol, ~sol.success)
    return sol
