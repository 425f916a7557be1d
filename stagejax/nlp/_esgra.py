"""ESGRA: Miele's sequential gradient-restoration algorithm, extended to simple bounds and inequalities.

The algorithm alternates a gradient phase (a step along a search direction in the tangent space of the
constraints, built from the projection of grad f onto it, sized by the step rule on the augmented function
F = f + lambda^T c) and a restoration phase (minimum-norm Gauss-Newton corrections
dx = -beta A^T (A A^T)^{-1} c until P = |c|^2 <= eps_P). Simple bounds are honoured by scaling every step
so that the iterate stays in the box and by an active set of variables held at their bounds; inequalities
d(x) <= 0 become d(x) + s = 0 with slacks s >= 0 (da Silveira and da Silva Fernandes 2023, "SGRA and its
extension" in the staging paper; Miele, Huang and Heideman 1969 for SGRA). The practical choices, and why
they were made, are in docs/solver.md.

`ESGRA` is a solver in the manner of optimistix: `init`, `step` (one gradient cycle), `terminate` and
`postprocess`, driven by a loop schedule (`Nested`, `Flat`) inside one `lax.while_loop`, so the solve is
jittable and vmappable over batches of NLPs whose callables are PyTrees. Its choices of behaviour are
strategy objects: the search direction (`_direction.py`), the step rule (`_step_rule.py`), the Gram solver
(`_gram_solver.py`) and the loop schedule (`_loop.py`).

Compile time is dominated by the copies of the constraint function and its Jacobian that the program
holds (each a full copy of the dynamics), so each appears once, in the restoration loop: its first
iteration evaluates the constraints at its start (the step rule's trial points are restorations that stop
there), its last re-linearises at its solution for the next gradient phase.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from ._augmented import Augmented, violation
from ._bounds import at_bounds
from ._continuation import TargetContinuation
from ._cycle import attempt_end, attempt_restoration, cycle, cycle_end, first_attempt, more_attempts
from ._direction import LBFGS, AbstractDirection
from ._gram_solver import AbstractGram, StructuredGram, factorize
from ._jacobian import zero_jacobian, zeros_like
from ._loop import AbstractLoop, Nested
from ._polish import check_steps
from ._restoration import restore
from ._solution import History, Multipliers, Solution, Status
from ._state import GradientPhase, State
from ._step_rule import AbstractStepRule, QuadraticStep

__all__ = ["ESGRA", "GradientFallback"]


class GradientFallback(eqx.Module):
    """The safeguard of a cycle along whose direction no trial step was accepted: before the solve stops,
    the cycle is retried once from the same point along the projected gradient (the conjugate-gradient
    restart), the direction's memory dropped, with a step estimate of its own.

    The first trial step of the retry is the direction's `fallback_step`: for `LBFGS` the scale
    gamma = s^T y / y^T y of the newest curvature pair (the initial inverse Hessian of the recursion, a
    Barzilai-Borwein step) or, without a usable pair, the first-cycle rule (a first-order decrease of f of
    `ESGRA.first_step_fraction` |f|). The rule of the other cycles, twice the last accepted step, is what
    fails here: a step accepted along the quasi-Newton direction is in the metric's units, and a run of
    tiny steps along the gradient (each capped by a variable close to its bound) has shrunk it far below
    what the gradient allows. Only when the retry fails too does the solve stop, with `Status.step_failed`
    (restored, F not lower) or `Status.step_restoration_failed` (no restoration succeeded); a cycle that
    does not fail never meets the safeguard, so it changes no solve that converges without it.
    """


def _strategy(name: str, value, kind: type, choices: str):
    if not isinstance(value, kind):
        raise ValueError(f"ESGRA({name}={value!r}): use {choices}.")


class ESGRA(eqx.Module):
    """The extended sequential gradient-restoration algorithm (options static: a change recompiles).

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
        direction: the search direction of the gradient phase: `LBFGS(memory=8)` (default; a quasi-Newton
            metric in the tangent space, beyond the paper: VLM-1 scenario 1 in 11 cycles instead of 145,
            fewer or equal cycles on 24 of 25 Hock-Schittkowski problems), `FletcherReeves()` (the paper's
            conjugate gradient) or `ProjectedGradient()`.
        step_rule: `QuadraticStep()` (default; two quadratic interpolations of F along the direction,
            docs/solver.md) or `BacktrackingStep()` (the trial step itself, halved until restoration
            succeeds with a lower F).
        ridge: ridge added to the unit-diagonal (Jacobi-scaled) matrix A_F A_F^T before its Cholesky
            factorisation; it regularises rank deficiency (rows whose free variables are all held).
        first_step_fraction: the first trial step is the one whose first-order decrease of f is this
            fraction of |f| (of 1 where f is zero to round-off), but at most 100 times the step of a
            unit-curvature model (`_step_rule.FIRST_STEP_CAP`; a warm start near an optimum needs the
            cap); later trial steps are twice the last accepted step.
        jacobian_refresh: within a restoration the Jacobian (and its factorisation) is frozen and
            re-evaluated only when a step leaves P above this fraction of its previous value (0.25: P fell by
            less than 4x), or when the free set changes.
        gram: how A_F A_F^T is factorised: `StructuredGram()` (default; by the block structure the NLP
            supplies as `NLP.structure`, O(m) instead of O(m^3), densely when it supplies none) or
            `DenseGram()`.
        loop: the loop schedule: `Nested()` (default; cycles, trial steps, restoration iterations and step
            halvings as nested loops, the fastest for one solve) or `Flat()` (one loop doing at most one
            constraint evaluation per iteration; the same iterates). Either takes `batch_axis`, the name of
            the vmap axis of a batched solve (`stagejax.sweep` uses `Flat(batch_axis=...)`).
        verbose: print one line per cycle with `jax.debug.print` (for unbatched solves).
        fallback: what a cycle does when no trial step along its direction was accepted:
            `GradientFallback()` (default) retries it once along the projected gradient; None stops the
            solve at once.
        polish: after a converged solve, up to this many Newton steps on the KKT conditions of the active
            set found, with the exact Hessian of the Lagrangian (`_polish.py`; default 0, none). ESGRA's
            Q <= eps_Q fixes the variables only to about sqrt(eps_Q) over the reduced curvature; a Newton
            step from there squares that error. It costs a dense Hessian and a dense KKT solve, O((n+m)^3)
            per step, so it suits NLPs of up to a few thousand variables; x, the objective, the
            multipliers, the violation, P and Q are then those of the polished point.
        continuation: what the solve does when its first restoration fails: `TargetContinuation()`
            (default) solves a sequence of problems whose constraint targets move from the values where
            that restoration stopped to the problem's, each from the end of the last (`_continuation.py`,
            docs/solver.md); None
            stops with `Status.restoration_failed` at once. A solve whose first restoration succeeds is
            the same either way.

    Raises:
        ValueError: for a strategy of the wrong kind, or a non-positive tolerance or count.
    """

    eps_p: float = eqx.field(static=True, default=1e-20)
    eps_q: float = eqx.field(static=True, default=1e-10)
    max_cycles: int = eqx.field(static=True, default=200)
    max_restorations: int = eqx.field(static=True, default=10)
    max_restoration_steps: int = eqx.field(static=True, default=20)
    max_initial_restoration_steps: int = eqx.field(static=True, default=100)
    stall_limit: int = eqx.field(static=True, default=3)
    direction: AbstractDirection = eqx.field(static=True, default=LBFGS())
    step_rule: AbstractStepRule = eqx.field(static=True, default=QuadraticStep())
    ridge: float = eqx.field(static=True, default=1e-14)
    first_step_fraction: float = eqx.field(static=True, default=0.01)
    jacobian_refresh: float = eqx.field(static=True, default=0.25)
    gram: AbstractGram = eqx.field(static=True, default=StructuredGram())
    loop: AbstractLoop = eqx.field(static=True, default=Nested())
    verbose: bool = eqx.field(static=True, default=False)
    fallback: GradientFallback | None = eqx.field(static=True, default=GradientFallback())
    polish: int = eqx.field(static=True, default=0)
    continuation: TargetContinuation | None = eqx.field(static=True, default=TargetContinuation())

    def __check_init__(self):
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
        _strategy(
            "direction", self.direction, AbstractDirection, "LBFGS(), FletcherReeves() or ProjectedGradient()"
        )
        _strategy("step_rule", self.step_rule, AbstractStepRule, "QuadraticStep() or BacktrackingStep()")
        _strategy("gram", self.gram, AbstractGram, "StructuredGram() or DenseGram()")
        _strategy("loop", self.loop, AbstractLoop, "Nested() or Flat(), each with an optional batch_axis")
        check_steps(self.polish, "ESGRA(polish=...)")
        if self.fallback is not None and not isinstance(self.fallback, GradientFallback):
            raise ValueError(f"ESGRA(fallback={self.fallback!r}): use GradientFallback() or None.")
        if self.continuation is not None and not isinstance(self.continuation, TargetContinuation):
            raise ValueError(f"ESGRA(continuation={self.continuation!r}): use TargetContinuation() or None.")

    @property
    def batch_axis(self) -> str | None:
        """The name of the vmap axis of a batched solve (the loop schedule's), or None."""
        return self.loop.batch_axis

    def init(self, fn: Augmented, x0, lb, ub) -> State:
        """The state before the first restoration.

        The first restoration runs through the same code as the restorations of the gradient cycles (as a
        cycle with a zero step, `State.initial`), which halves the compiled program; the gradient phase it
        starts from is a placeholder with every variable free and a zero direction.

        Arguments:
            fn: the slack-augmented problem.
            x0: (n,) the guess.
            lb, ub: (n + m_i,) the bounds of z = (x, s).

        Returns:
            The initial `State`.
        """
        x = jnp.clip(x0, lb[: fn.n], ub[: fn.n])
        # Slacks start at the inequality margin (docs/solver.md): an inactive constraint starts exactly
        # satisfied.
        z = jnp.concatenate([x, jnp.maximum(-fn.ineq(x), 0.0)])
        # The constraints at the guess are first evaluated by the first restoration (one evaluation site in
        # the compiled program fewer); until then g and P are placeholders, and lambda = 0 ignores g.
        m = fn.me + fn.mi
        g = jnp.zeros((m,), z.dtype)
        # The first restoration holds no bound a priori (a guess far from feasibility would otherwise
        # stall); the step cap still keeps it in the box and blocks the variables that it pushes outward.
        # Its Jacobian is evaluated inside the restoration (refresh at the first iteration), so the
        # compiled program holds one Jacobian fewer; the placeholder's jac and factor are never used.
        all_free = jnp.ones(z.shape, bool)
        zero = jnp.zeros((), z.dtype)
        zero_jac = zero_jacobian(fn.structure, (m, z.shape[0]), z.dtype)
        shapes = jax.eval_shape(lambda: factorize(zero_jac, all_free, self.ridge, fn.gram, fn.structure))
        placeholder = GradientPhase(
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
            memory=self.direction.init(z),
            newton=jnp.asarray(False),
            fallback=jnp.asarray(False),
            fallback_step=zero,
        )
        nan = jnp.full((self.max_cycles + 1,), jnp.nan, z.dtype)
        return State(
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
            status=Status.max_cycles,
            history=History(nan, nan, nan, nan, nan),
        )

    def step(self, fn: Augmented, lb, ub, state: State) -> State:
        """One gradient cycle: step size, trial steps, restorations, acceptance, new gradient phase.

        Arguments:
            fn: the slack-augmented problem.
            lb, ub: the bounds of z.
            state: the state at the cycle's start.

        Returns:
            The state at its end.
        """
        c = cycle(self, lb, ub, state)

        gp = state.gradient

        def attempt(a):
            probe = a.tries < c.probes
            # The restoration borrows the cycle's Jacobian and takes the last restoration's (no longer
            # needed) as the buffer for its own.
            start = eqx.tree_at(lambda r: r.jac, attempt_restoration(state, c, a), a.jac)
            rs = restore(fn, self, lb, ub, start, c.max_steps, c.stall_ratio, probe, borrowed=gp.jac)
            return attempt_end(fn, self, state, c, a, rs)

        # The attempts' Jacobian is the last restoration's; it is read only after a restoration that
        # re-linearised (an accepted trial), so it starts as an empty buffer rather than a copy of gp.jac.
        first = eqx.tree_at(lambda a: a.jac, first_attempt(state, c), zeros_like(gp.jac))
        a = lax.while_loop(lambda a: more_attempts(a, c), attempt, first)
        return cycle_end(fn, self, lb, ub, state, c, a)

    def terminate(self, state: State):
        """Whether the solve has ended, and its outcome so far.

        Arguments:
            state: the current state.

        Returns:
            (done, status): a boolean scalar and a `Status`.
        """
        return state.done, state.status

    def postprocess(self, fn: Augmented, lb, ub, state: State, stages=0, reached=None) -> Solution:
        """The `Solution` of the final state: the point, its multipliers and the counters.

        Arguments:
            fn: the slack-augmented problem.
            lb, ub: the bounds of z.
            state: the final state.
            stages, reached: the continuation's stages and the fraction of the way to the targets it
                reached (`TargetContinuation.run`); without one, 0 and 1 unless the first restoration
                failed.

        Returns:
            A `Solution`.
        """
        n, me = fn.n, fn.me
        gp = state.gradient
        lo, hi = at_bounds(state.z, lb, ub, fn.n)
        held = ~gp.free
        r = gp.residual[:n]
        _, status = self.terminate(state)
        # An inequality whose slack is free is inactive: its multiplier is zero (the least-squares estimate
        # differs from zero only by the optimality error, |lambda_i| <= sqrt(Q)).
        multipliers = Multipliers(
            eq=gp.lam[:me],
            ineq=jnp.where(held[n:], gp.lam[me:], 0.0),
            lower=jnp.where(held[:n] & lo[:n], r, 0.0),
            upper=jnp.where(held[:n] & hi[:n], -r, 0.0),
        )
        return Solution(
            x=state.z[:n],
            objective=state.f,
            success=status == Status.converged,
            status=status,
            iterations=state.cycle,
            multipliers=multipliers,
            violation=violation(fn, state.z, state.g),
            P=state.P,
            Q=gp.Q,
            history=state.history,
            restoration_steps=state.restoration_steps,
            jacobian_evaluations=state.jacobian_evaluations,
            step=state.step,
            step_limit=state.step_limit,
            fallbacks=state.fallbacks,
            stages=jnp.asarray(stages),
            reached=jnp.where(status == Status.restoration_failed, 0.0, 1.0) if reached is None else reached,
            eps_p=self.eps_p,
            eps_q=self.eps_q,
        )
