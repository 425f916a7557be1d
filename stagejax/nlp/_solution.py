"""Outcome of an NLP solve: status enumeration, multipliers, per-cycle history and the solution."""

import equinox as eqx
import numpy as np
from jaxtyping import Array

__all__ = ["History", "Multipliers", "Solution", "Status"]


class Status(eqx.Enumeration):
    """Outcome of a solve; each member's value is the message shown to the user.

    Under `jit`/`vmap` a member is an array of integer codes: compare with `sol.status == Status.converged`
    and read the text with `Status[sol.status]` (or `sol.message`) once the solve has returned.
    """

    converged = "converged: P <= eps_P and Q <= eps_Q"
    max_cycles = "maximum number of cycles reached: the point is feasible (P <= eps_P) but Q > eps_Q"
    restoration_failed = (
        "restoration failed: the constraints could not be satisfied from this start; the problem may be "
        "infeasible or the guess too far from a feasible point (improve the guess, or raise "
        "max_initial_restoration_steps)"
    )
    step_failed = (
        "gradient step failed: no trial step along the descent direction, nor along the projected "
        "gradient in the cycle's retry (GradientFallback), lowered F = f + lambda^T c once restored "
        "(max_restorations halvings); the point is feasible but Q > eps_Q. If Q is close to eps_Q this is "
        "the round-off floor of the problem's scaling (raise eps_Q); if Q is far above it the problem is "
        "probably badly scaled (give states, controls, constraints and objective magnitudes of order 1)"
    )
    nonfinite = (
        "non-finite value of f, of its gradient, of the constraints or of their Jacobian at a feasible "
        "point; check the model for overflow or division by zero there"
    )
    step_restoration_failed = (
        "gradient step failed: the restoration after every trial step along the descent direction, and "
        "along the projected gradient in the cycle's retry (GradientFallback), failed, down to the smallest "
        "step (max_restorations halvings); the point is feasible but Q > eps_Q. The constraints are strongly "
        "nonlinear along the step at this scaling (rescale the problem, or raise max_restoration_steps)"
    )
    nonfinite_guess = (
        "non-finite guess: the constraints or the objective evaluate to NaN or inf at the guess (after "
        "clipping it to the bounds), so no restoration can start; check the guess (e.g. a forward "
        "simulation that overflows) and the problem data"
    )


# Printed as `stagejax.nlp.Status<message>`, the public name, not this module's.
Status.__module__ = "stagejax.nlp"


def _codes(status: Status) -> np.ndarray:
    # The member's index into `Status`: equinox offers an item's messages (`Status[item]`, one string even
    # for a batch) but no accessor for its integer code, which a batch of messages and `code` need.
    return np.asarray(status._value)


def status_code(status: Status) -> int:
    """The integer code of a `Status` member (what `Solution.code` and stored sweep batches hold)."""
    return int(_codes(status))


def status_message(code) -> str:
    """The message of a `Status` code."""
    return Status._index_to_message[int(code)]


_NAMES = {status_code(item): name for name, item in Status._name_to_item.items()}


def status_name(code) -> str:
    """The short name of a `Status` code: its member's name ("converged", "max_cycles", ...)."""
    return _NAMES[int(code)]


class Multipliers(eqx.Module):
    """Lagrange multipliers at the returned point.

    Sign convention: grad f + J_eq^T eq + J_ineq^T ineq - lower + upper = 0, with ineq >= 0, lower >= 0 and
    upper >= 0 at a KKT point, each zero where its constraint is inactive.

    Attributes:
        eq: (m_e,) multipliers of c(x) = 0.
        ineq: (m_i,) multipliers of d(x) <= 0 (>= 0 at the optimum, 0 where inactive).
        lower: (n,) multipliers of active lower bounds (>= 0 at the optimum, 0 on free variables).
        upper: (n,) multipliers of active upper bounds (>= 0 at the optimum, 0 on free variables).
    """

    eq: Array
    ineq: Array
    lower: Array
    upper: Array


class History(eqx.Module):
    """Per-cycle record; entry k is the k-th feasible point (k = 0 after the first restoration).

    Arrays have length max_cycles + 1 and are padded with NaN after the last cycle.

    Attributes:
        P: constraint error |g|^2 (equalities and slack-augmented inequalities).
        Q: optimality error |grad f + A^T lambda|^2 on the free variables.
        f: objective value.
        violation: max(|c(x)|, max(d(x), 0)), the largest constraint violation.
        alpha: step size accepted in the cycle that led to the point (NaN at k = 0).
    """

    P: Array
    Q: Array
    f: Array
    violation: Array
    alpha: Array


class Solution(eqx.Module):
    """The result of `minimize`.

    Attributes:
        x: (n,) the returned point.
        objective: f(x).
        success: True when the solve converged.
        status: a `Status` member (an integer code array under jit/vmap).
        iterations: number of gradient cycles performed (over every continuation stage).
        multipliers: `Multipliers` at x.
        violation: largest constraint violation at x.
        P: constraint error |g|^2 at x.
        Q: optimality error at x.
        history: `History` of P, Q, f and violation per cycle.
        restoration_steps: total number of restoration iterations (all trial steps included).
        jacobian_evaluations: total number of constraint-Jacobian evaluations.
        step: the last gradient step size alpha tried in the final cycle (accepted or not; NaN when the
            solve ended in the first restoration).
        step_limit: the largest step size that the bounds allowed along that cycle's direction (a free
            variable close to its bound caps every trial step there).
        fallbacks: number of cycles in which no step along the quasi-Newton direction was accepted and
            the cycle was retried along the projected gradient.
        stages: number of continuation stages after a failed first restoration (0 when there was none;
            `stagejax.nlp.TargetContinuation`). The counters above sum over them; `history` is the last
            stage's.
        reached: the fraction of the way to the constraint targets, from where the first restoration
            stopped, that the solve reached feasibly: 1 for a solve that restored (directly or by
            continuation), less when the continuation stopped on the way, 0 when none ran.
        eps_p, eps_q: the solver's tolerances on P and Q (for `summary`).
    """

    x: Array
    objective: Array
    success: Array
    status: Status
    iterations: Array
    multipliers: Multipliers
    violation: Array
    P: Array
    Q: Array
    history: History
    restoration_steps: Array
    jacobian_evaluations: Array
    step: Array
    step_limit: Array
    fallbacks: Array
    stages: Array
    reached: Array
    eps_p: float = eqx.field(static=True, default=float("nan"))
    eps_q: float = eqx.field(static=True, default=float("nan"))

    @property
    def summary(self) -> str | np.ndarray:
        """The status message with the numbers behind it (P against eps_P, Q against eps_Q, the cycles,
        the last step tried, the quasi-Newton fallbacks); an array of them for a batch; only outside jit."""
        codes = _codes(self.status)
        fields = (self.P, self.Q, self.iterations, self.step, self.step_limit, self.fallbacks)
        numbers = [np.asarray(a) for a in fields + (self.stages, self.reached)]

        def one(index):
            P, Q, cycles, step, limit, fallbacks, stages, reached = (float(a[index]) for a in numbers)
            continued = ""
            if stages > 0:
                continued = f", {int(stages)} continuation stages (targets reached {reached:.3g} of the way)"
            return (
                f"{Status._index_to_message[int(codes[index])]} [P = {P:.3g} (eps_P = {self.eps_p:.3g}), "
                f"Q = {Q:.3g} (eps_Q = {self.eps_q:.3g}), {int(cycles)} cycles, last step tried "
                f"alpha = {step:.3g} (bounds allow {limit:.3g}), {int(fallbacks)} fallbacks to the "
                f"projected gradient{continued}]"
            )

        if codes.ndim == 0:
            return one(())
        return np.array([one(i) for i in np.ndindex(codes.shape)], dtype=object).reshape(codes.shape)

    @property
    def message(self) -> str | np.ndarray:
        """The status message (an array of messages for a batch); only outside jit."""
        codes = _codes(self.status)
        if codes.ndim == 0:
            return Status._index_to_message[int(codes)]
        return np.vectorize(lambda c: Status._index_to_message[int(c)])(codes)

    @property
    def status_name(self) -> str | np.ndarray:
        """The status's short name, its member's name ("converged", "step_failed", ...); an array of
        them for a batch; only outside jit."""
        codes = _codes(self.status)
        if codes.ndim == 0:
            return status_name(codes)
        return np.vectorize(status_name, otypes=[object])(codes)

    @property
    def code(self) -> Array:
        """The status as an integer code (index of the member in `Status`)."""
        return self.status._value
